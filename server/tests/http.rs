//! The HTTP API through `tower::ServiceExt::oneshot`, without a socket.

mod common;

use std::sync::Arc;

use arc_swap::ArcSwap;
use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use common::{entry, envelope, msg};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::{AppState, MapVersion, app};
use tower::ServiceExt;

/// A state whose current version holds two robots and two landmarks, plus its core.
fn state() -> (AppState, ServerCore) {
    let mut core = ServerCore::new(CoreConfig { instance_id: 0xabc, ..CoreConfig::default() });
    for (robot, seq, entries) in [
        ("r1", 0, vec![entry(1, 4.0, [1.0, 2.0]), entry(2, 1.0, [5.0, 5.0])]),
        ("r2", 3, vec![entry(1, 4.0, [3.0, 2.0])]),
    ] {
        let m = msg(&envelope(robot, 1, seq, entries));
        core.handle_message(0.5, &m.robot, &m.bytes).unwrap();
    }
    core.handle_message(0.6, "r3", b"junk").unwrap_err();
    let version = core.snapshot(1.0).unwrap();
    (AppState::new(Arc::new(ArcSwap::from_pointee(version))), core)
}

async fn get(
    state: &AppState,
    uri: &str,
    headers: &[(header::HeaderName, &str)],
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let mut request = Request::builder().uri(uri);
    for (name, value) in headers {
        request = request.header(name, *value);
    }
    let response = app(state.clone()).oneshot(request.body(Body::empty()).unwrap()).await.unwrap();
    let status = response.status();
    let headers = response.headers().clone();
    let body = axum::body::to_bytes(response.into_body(), 1 << 20).await.unwrap().to_vec();
    (status, headers, body)
}

fn json(body: &[u8]) -> serde_json::Value {
    serde_json::from_slice(body)
        .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(body)))
}

#[tokio::test]
async fn health() {
    let (state, _) = state();
    let (status, headers, body) = get(&state, "/api/v1/health", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    assert_eq!(json(&body), serde_json::json!({"status": "ok"}));
}

#[tokio::test]
async fn map_with_etag_and_304() {
    let (state, _) = state();
    let (status, headers, body) = get(&state, "/api/v1/map", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    let etag = headers[header::ETAG].to_str().unwrap().to_owned();
    assert_eq!(etag, "\"abc-1\"");
    let map = json(&body);
    assert_eq!(map["version"], 1);
    assert_eq!(map["frame"], "world");
    // Landmark 1: two robots, Λ = diag(8, 8), η = (16, 16) ⇒ (2, 2).
    assert_eq!(
        map["landmarks"][0],
        serde_json::json!({"id": "1", "x": 2.0, "y": 2.0, "cov": [0.125, 0.0, 0.125]})
    );
    assert_eq!(map["landmarks"][1]["id"], "2");
    assert_eq!(map["landmarks"].as_array().unwrap().len(), 2);
    assert_eq!(
        map["robots"],
        serde_json::json!([
            {"id": "r1", "pose": [0.0, 1.0, 0.1], "last_seq": 0, "messages": 1},
            {"id": "r2", "pose": [3.0, 1.0, 0.1], "last_seq": 3, "messages": 1},
        ])
    );

    // Conditional requests.
    for tag in [etag.as_str(), "\"other\", \"abc-1\"", "*", "W/\"abc-1\""] {
        let (status, headers, body) = get(&state, "/api/v1/map", &[(header::IF_NONE_MATCH, tag)]).await;
        assert_eq!(status, StatusCode::NOT_MODIFIED, "If-None-Match: {tag}");
        assert_eq!(headers[header::ETAG], etag.as_str());
        assert!(body.is_empty());
    }
    let (status, _, _) = get(&state, "/api/v1/map", &[(header::IF_NONE_MATCH, "\"abc-0\"")]).await;
    assert_eq!(status, StatusCode::OK);

    // A new version gets a new ETag; the old one no longer matches.
    let mut core = ServerCore::new(CoreConfig { instance_id: 0xabc, ..CoreConfig::default() });
    let m = msg(&envelope("r9", 1, 0, vec![]));
    core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
    core.build_version(0.0);
    state.map.store(Arc::new(core.build_version(0.0)));
    let (status, headers, _) = get(&state, "/api/v1/map", &[(header::IF_NONE_MATCH, &etag)]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::ETAG], "\"abc-2\"");
}

#[tokio::test]
async fn empty_map_before_any_message() {
    let state = AppState::new(Arc::new(ArcSwap::from_pointee(MapVersion::empty(1))));
    let (status, _, body) = get(&state, "/api/v1/map", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(
        json(&body),
        serde_json::json!({"version": 0, "frame": "world", "landmarks": [], "robots": []})
    );
}

#[tokio::test]
async fn robot_status_and_404() {
    let (state, _) = state();
    let (status, _, body) = get(&state, "/api/v1/robots/r2", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let r = json(&body);
    assert_eq!(r["id"], "r2");
    assert_eq!(r["epoch"], 1);
    assert_eq!(r["last_seq"], 3);
    assert_eq!(r["messages"], 1);
    assert_eq!(r["rejected"], 0);
    assert_eq!(r["landmarks_contributed"], 1);
    assert_eq!(r["pose"], serde_json::json!([3.0, 1.0, 0.1]));
    assert!(r["bytes"].as_u64().unwrap() > 50);
    assert!(r["last_message_age_s"].as_f64().unwrap() >= 0.0);

    // A robot seen only through rejected messages.
    let (status, _, body) = get(&state, "/api/v1/robots/r3", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let r = json(&body);
    assert_eq!((r["messages"].as_u64(), r["rejected"].as_u64()), (Some(0), Some(1)));
    assert!(r["last_message_age_s"].is_null());

    let (status, headers, body) = get(&state, "/api/v1/robots/nobody", &[]).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    assert_eq!(json(&body), serde_json::json!({"error": "unknown robot \"nobody\""}));
}

#[tokio::test]
async fn unknown_routes_and_methods_are_json_errors() {
    let (state, _) = state();
    for uri in ["/", "/api/v2/map", "/api/v1/robots", "/api/v1/map/extra"] {
        let (status, _, body) = get(&state, uri, &[]).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
        assert!(json(&body)["error"].as_str().unwrap().contains("no route"), "{uri}");
    }
    let request = Request::builder().method("POST").uri("/api/v1/map").body(Body::empty()).unwrap();
    let response = app(state).oneshot(request).await.unwrap();
    assert_eq!(response.status(), StatusCode::METHOD_NOT_ALLOWED);
    let body = axum::body::to_bytes(response.into_body(), 1 << 16).await.unwrap();
    assert!(json(&body)["error"].as_str().unwrap().contains("POST"));
}

#[tokio::test]
async fn stats() {
    let (state, _) = state();
    let (status, _, body) = get(&state, "/api/v1/stats", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let s = json(&body);
    assert_eq!(s["robots"], 2);
    assert_eq!(s["landmarks"], 2);
    assert_eq!(s["core"]["accepted"], 2);
    assert_eq!(s["core"]["rejected"], 1);
}
