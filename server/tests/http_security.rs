//! HTTP security through `tower::ServiceExt::oneshot`: bearer tokens (401 with
//! `WWW-Authenticate: Bearer`, 403), the admin endpoint applied through a fusion-task
//! channel, body limits (413), timeouts (408) and per-client rate limits (429).

mod common;

use std::net::SocketAddr;
use std::sync::Arc;

use arc_swap::ArcSwap;
use axum::body::Body;
use axum::extract::ConnectInfo;
use axum::http::{Method, Request, StatusCode, header};
use common::{entry, envelope, get, json, msg, send};
use fleetmap_server::AppState;
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::http_security::{HttpSecurity, HttpSecurityConfig};
use fleetmap_server::ingest::{AdminCommand, apply_admin};

const READ: &str = "read-0123456789abcdef0123456789abcdef";
const ADMIN: &str = "admin-0123456789abcdef0123456789abcdef";
const FORGET_R1: &str = "/api/v1/admin/robots/r1/forget";

/// A core with robots r1 (landmarks 1, 2) and r2 (landmark 1), and a state serving its
/// first version with `security`.
fn setup(security: HttpSecurityConfig) -> (AppState, ServerCore) {
    let mut core = ServerCore::new(CoreConfig::default());
    for m in [
        msg(&envelope("r1", 1, 0, vec![entry(1, 4.0, [1.0, 2.0]), entry(2, 1.0, [5.0, 5.0])])),
        msg(&envelope("r2", 1, 0, vec![entry(1, 4.0, [3.0, 2.0])])),
    ] {
        core.handle_message(0.5, &m.robot, &m.bytes).unwrap();
    }
    let map = Arc::new(ArcSwap::from_pointee(core.snapshot(1.0).unwrap()));
    (AppState::new(map).with_security(HttpSecurity::new(&security)), core)
}

fn tokens() -> HttpSecurityConfig {
    HttpSecurityConfig {
        read_token: Some(READ.into()),
        admin_token: Some(ADMIN.into()),
        rate_limit_per_s: 0,
        ..HttpSecurityConfig::default()
    }
}

/// Runs the fusion task's side of the admin channel on `core`: applies each command,
/// publishing the new version before the reply, as `ingest`'s fusion loop does.
fn spawn_fusion(state: &mut AppState, mut core: ServerCore) {
    let (tx, mut rx) = tokio::sync::mpsc::channel::<AdminCommand>(4);
    state.admin = Some(tx);
    let map = state.map.clone();
    tokio::spawn(async move {
        while let Some(command) = rx.recv().await {
            let reply = apply_admin(&mut core, 2.0, command);
            if let Some(version) = core.snapshot(2.0) {
                map.store(Arc::new(version));
            }
            reply.send();
        }
    });
}

fn post(uri: &str, token: Option<&str>) -> Request<Body> {
    let mut request = Request::builder().method(Method::POST).uri(uri);
    if let Some(token) = token {
        request = request.header(header::AUTHORIZATION, format!("Bearer {token}"));
    }
    request.body(Body::empty()).unwrap()
}

#[tokio::test]
async fn reads_need_the_read_token_when_one_is_configured() {
    let (open, _) = setup(HttpSecurityConfig { rate_limit_per_s: 0, ..HttpSecurityConfig::default() });
    assert_eq!(get(&open, "/api/v1/map", &[]).await.0, StatusCode::OK);

    let (state, _) = setup(tokens());
    let (status, headers, body) = get(&state, "/api/v1/map", &[]).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert_eq!(headers[header::WWW_AUTHENTICATE], "Bearer realm=\"fleetmap\"");
    assert_eq!(json(&body)["error"], "a bearer token is required");
    for wrong in ["Bearer nope", "Basic cmVhZDpyZWFk", "Bearer", &format!("Bearer {READ}x")] {
        let (status, headers, _) = get(&state, "/api/v1/stats", &[(header::AUTHORIZATION, wrong)]).await;
        assert_eq!(status, StatusCode::UNAUTHORIZED, "{wrong}");
        let challenge = headers[header::WWW_AUTHENTICATE].to_str().unwrap();
        assert!(challenge.starts_with("Bearer realm=\"fleetmap\""), "{challenge}");
    }
    let (_, headers, _) = get(&state, "/metrics", &[(header::AUTHORIZATION, "Bearer nope")]).await;
    assert_eq!(headers[header::WWW_AUTHENTICATE], "Bearer realm=\"fleetmap\", error=\"invalid_token\"");

    for token in [format!("Bearer {READ}"), format!("bearer {READ}"), format!("Bearer {ADMIN}")] {
        let (status, _, body) = get(&state, "/api/v1/map", &[(header::AUTHORIZATION, &token)]).await;
        assert_eq!(status, StatusCode::OK, "{token}");
        assert_eq!(json(&body)["version"], 1);
    }
    // Liveness, the API document and the viewer's files stay open.
    for path in ["/api/v1/health", "/api/v1/openapi.json", "/", "/viewer/main.js"] {
        assert_eq!(get(&state, path, &[]).await.0, StatusCode::OK, "{path}");
    }
}

/// The status of a `GET` on `uri` without reading the body (an event stream never ends).
async fn status_only(state: &AppState, uri: &str) -> StatusCode {
    use tower::ServiceExt;
    let request = Request::builder().uri(uri).body(Body::empty()).unwrap();
    fleetmap_server::app(state.clone()).oneshot(request).await.unwrap().status()
}

/// `EventSource` cannot send headers: the event stream also takes `?access_token=`, and no
/// other path does (the viewer sends the header there).
#[tokio::test]
async fn the_event_stream_takes_the_read_token_as_a_query_parameter_and_nothing_else_does() {
    let (state, _) = setup(tokens());
    assert_eq!(status_only(&state, "/api/v1/events").await, StatusCode::UNAUTHORIZED);
    assert_eq!(status_only(&state, &format!("/api/v1/events?access_token={READ}")).await, StatusCode::OK);
    assert_eq!(
        status_only(&state, &format!("/api/v1/events?access_token={READ}x")).await,
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        status_only(&state, &format!("/api/v1/map?access_token={READ}")).await,
        StatusCode::UNAUTHORIZED
    );
    assert_eq!(
        status_only(&state, &format!("/api/v1/stats?access_token={ADMIN}")).await,
        StatusCode::UNAUTHORIZED
    );
    let forget = Request::builder()
        .method(Method::POST)
        .uri(format!("{FORGET_R1}?access_token={ADMIN}"))
        .body(Body::empty())
        .unwrap();
    assert_eq!(send(&state, forget).await.0, StatusCode::UNAUTHORIZED);
}

#[tokio::test]
async fn forgetting_a_robot_needs_the_admin_token_and_drops_its_map() {
    let (mut state, core) = setup(tokens());
    spawn_fusion(&mut state, core);

    let (status, headers, _) = send(&state, post(FORGET_R1, None)).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert_eq!(headers[header::WWW_AUTHENTICATE], "Bearer realm=\"fleetmap\"");
    let (status, headers, _) = send(&state, post(FORGET_R1, Some("guess"))).await;
    assert_eq!(status, StatusCode::UNAUTHORIZED);
    assert!(headers[header::WWW_AUTHENTICATE].to_str().unwrap().contains("invalid_token"));
    let (status, headers, body) = send(&state, post(FORGET_R1, Some(READ))).await;
    assert_eq!(status, StatusCode::FORBIDDEN);
    assert!(headers[header::WWW_AUTHENTICATE].to_str().unwrap().contains("error=\"insufficient_scope\""));
    assert_eq!(json(&body)["error"], "this endpoint needs the admin token");
    assert_eq!(state.map.load().landmarks, 2, "nothing was forgotten yet");

    let (status, _, body) = send(&state, post(FORGET_R1, Some(ADMIN))).await;
    assert_eq!(status, StatusCode::OK, "{}", String::from_utf8_lossy(&body));
    assert_eq!(
        json(&body),
        serde_json::json!({"robot": "r1", "forgotten": {"epoch": 1, "landmarks": 2, "tiles": 0}})
    );
    let auth = format!("Bearer {ADMIN}");
    let (_, _, body) = get(&state, "/api/v1/map", &[(header::AUTHORIZATION, &auth)]).await;
    let map = json(&body);
    assert_eq!(map["landmarks"].as_array().unwrap().len(), 1, "{map}");
    assert_eq!(map["landmarks"][0]["x"], 3.0, "only r2's landmark 1 is left");

    let (status, _, _) = send(&state, post("/api/v1/admin/robots/r9/forget", Some(ADMIN))).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    let (status, _, body) = send(&state, post("/api/v1/admin/robots/a.b/forget", Some(ADMIN))).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(json(&body)["parameter"], "id");
    // Admin endpoints are POST only; any other write method is an admin request too.
    let request = Request::builder().uri(FORGET_R1).header(header::AUTHORIZATION, &auth).body(Body::empty());
    assert_eq!(send(&state, request.unwrap()).await.0, StatusCode::METHOD_NOT_ALLOWED);
    let request = Request::builder().method(Method::DELETE).uri("/api/v1/map").body(Body::empty());
    assert_eq!(send(&state, request.unwrap()).await.0, StatusCode::UNAUTHORIZED);
}

#[tokio::test]
async fn admin_endpoints_are_refused_without_an_admin_token_or_fusion_task() {
    let (state, _) = setup(HttpSecurityConfig { rate_limit_per_s: 0, ..HttpSecurityConfig::default() });
    let (status, headers, body) = send(&state, post(FORGET_R1, Some(ADMIN))).await;
    assert_eq!(status, StatusCode::FORBIDDEN);
    assert!(!headers.contains_key(header::WWW_AUTHENTICATE), "no token could help");
    assert!(json(&body)["error"].as_str().unwrap().contains("admin endpoints are disabled"));

    let (state, _) = setup(tokens());
    let (status, _, _) = send(&state, post(FORGET_R1, Some(ADMIN))).await;
    assert_eq!(status, StatusCode::SERVICE_UNAVAILABLE, "no fusion task to apply it");
}

#[tokio::test]
async fn bodies_over_the_limit_are_413() {
    let (mut state, core) = setup(HttpSecurityConfig { body_limit_bytes: 1024, ..tokens() });
    spawn_fusion(&mut state, core);
    let request = |len: usize| {
        Request::builder()
            .method(Method::POST)
            .uri(FORGET_R1)
            .header(header::AUTHORIZATION, format!("Bearer {ADMIN}"))
            .header(header::CONTENT_LENGTH, len)
            .body(Body::from(vec![b'x'; len]))
            .unwrap()
    };
    assert_eq!(send(&state, request(4096)).await.0, StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(send(&state, request(1024)).await.0, StatusCode::OK);
}

#[tokio::test]
async fn a_handler_that_does_not_answer_in_time_is_408() {
    let (mut state, _core) = setup(HttpSecurityConfig { request_timeout_ms: 50, ..tokens() });
    // A fusion task that never takes the command: the handler waits for its reply.
    let (tx, rx) = tokio::sync::mpsc::channel::<AdminCommand>(4);
    state.admin = Some(tx);
    let started = std::time::Instant::now();
    let (status, _, _) = send(&state, post(FORGET_R1, Some(ADMIN))).await;
    assert_eq!(status, StatusCode::REQUEST_TIMEOUT);
    assert!(started.elapsed() < std::time::Duration::from_secs(5));
    drop(rx);
}

#[tokio::test]
async fn each_client_has_its_own_rate_limit() {
    let (state, _) = setup(HttpSecurityConfig { rate_limit_per_s: 1, rate_limit_burst: 2, ..tokens() });
    let from = |ip: [u8; 4]| {
        let mut request = Request::builder().uri("/api/v1/health").body(Body::empty()).unwrap();
        request.extensions_mut().insert(ConnectInfo(SocketAddr::from((ip, 40_000))));
        request
    };
    assert_eq!(send(&state, from([10, 0, 0, 1])).await.0, StatusCode::OK);
    assert_eq!(send(&state, from([10, 0, 0, 1])).await.0, StatusCode::OK);
    let (status, headers, body) = send(&state, from([10, 0, 0, 1])).await;
    assert_eq!(status, StatusCode::TOO_MANY_REQUESTS);
    assert_eq!(headers[header::RETRY_AFTER], "1");
    assert!(json(&body)["error"].as_str().unwrap().contains("10.0.0.1"));
    assert_eq!(send(&state, from([10, 0, 0, 2])).await.0, StatusCode::OK, "another client");
    // Token guessing is rate limited too: the limit comes before the token check.
    let mut guess = post(FORGET_R1, Some("guess"));
    guess.extensions_mut().insert(ConnectInfo(SocketAddr::from(([10, 0, 0, 1], 40_001))));
    assert_eq!(send(&state, guess).await.0, StatusCode::TOO_MANY_REQUESTS);
}
