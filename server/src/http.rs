//! The HTTP API (v1), a thin axum shell over the latest [`MapVersion`].
//!
//! | route                     | response                                                  |
//! |---------------------------|-----------------------------------------------------------|
//! | `GET /api/v1/health`      | `{"status":"ok"}`                                         |
//! | `GET /api/v1/map`         | the map (see [`crate::map`]) with `ETag`; `If-None-Match` → 304 |
//! | `GET /api/v1/robots/{id}` | [`RobotStatus`] + `last_message_age_s`, or 404            |
//! | `GET /api/v1/stats`       | core and ingest counters                                  |
//!
//! Errors are `{"error": "..."}` with a matching status code (404 for unknown routes and
//! robots, 405 for other methods). Handlers only load the current version from an
//! [`ArcSwap`]; they never wait for fusion.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use arc_swap::ArcSwap;
use axum::Router;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use serde::Serialize;

use crate::map::{MapVersion, RobotStatus};

/// The server's monotonic clock: seconds since the server started.
#[derive(Debug, Clone, Copy)]
pub struct ServerClock {
    start: Instant,
}

impl ServerClock {
    /// A clock starting now.
    pub fn start() -> Self {
        Self { start: Instant::now() }
    }

    /// Seconds since [`Self::start`].
    pub fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }
}

impl Default for ServerClock {
    fn default() -> Self {
        Self::start()
    }
}

/// Counters of the receive path, shared by the zenoh callback, the fusion task and HTTP.
#[derive(Debug, Default)]
pub struct IngestCounters {
    /// Samples the zenoh callback received.
    pub received: AtomicU64,
    /// Samples dropped because the fusion queue was full.
    pub dropped: AtomicU64,
    /// Samples the fusion task has handled (accepted or rejected), updated per batch.
    pub handled: AtomicU64,
    /// Map versions published.
    pub published: AtomicU64,
}

/// A snapshot of [`IngestCounters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct IngestStats {
    /// Samples the zenoh callback received.
    pub received: u64,
    /// Samples dropped because the fusion queue was full.
    pub dropped: u64,
    /// Samples the fusion task has handled (accepted or rejected).
    pub handled: u64,
    /// Map versions published.
    pub published: u64,
}

impl IngestCounters {
    /// Current values.
    pub fn snapshot(&self) -> IngestStats {
        IngestStats {
            received: self.received.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            handled: self.handled.load(Ordering::Relaxed),
            published: self.published.load(Ordering::Relaxed),
        }
    }
}

/// The latest map version, swapped in atomically by the fusion task.
pub type MapStore = Arc<ArcSwap<MapVersion>>;

/// What the handlers read.
#[derive(Debug, Clone)]
pub struct AppState {
    /// The latest version.
    pub map: MapStore,
    /// The server clock (for message ages).
    pub clock: ServerClock,
    /// Receive-path counters.
    pub ingest: Arc<IngestCounters>,
}

impl AppState {
    /// State over `map` with a fresh clock and counters.
    pub fn new(map: MapStore) -> Self {
        Self { map, clock: ServerClock::start(), ingest: Arc::default() }
    }
}

/// The API router; serve it with `axum::serve`, or test it with `tower::ServiceExt::oneshot`.
pub fn app(state: AppState) -> Router {
    Router::new()
        .route("/api/v1/health", get(health))
        .route("/api/v1/map", get(map))
        .route("/api/v1/robots/{id}", get(robot))
        .route("/api/v1/stats", get(stats))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .with_state(state)
}

/// `{"error": message}` with `status`.
pub fn error_response(status: StatusCode, message: impl Into<String>) -> Response {
    #[derive(Serialize)]
    struct ErrorBody {
        error: String,
    }
    (status, axum::Json(ErrorBody { error: message.into() })).into_response()
}

async fn health() -> Response {
    json_bytes(StatusCode::OK, bytes::Bytes::from_static(br#"{"status":"ok"}"#))
}

async fn map(State(state): State<AppState>, headers: HeaderMap) -> Response {
    let version = state.map.load_full();
    let etag = HeaderValue::from_str(&version.etag).expect("an ETag is ASCII");
    if let Some(tags) = headers.get(header::IF_NONE_MATCH).and_then(|v| v.to_str().ok())
        && tags
            .split(',')
            .map(str::trim)
            .any(|t| t == "*" || t == version.etag || t.strip_prefix("W/") == Some(&version.etag))
    {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response();
    }
    let mut response = json_bytes(StatusCode::OK, version.json.clone());
    let h = response.headers_mut();
    h.insert(header::ETAG, etag);
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}

async fn robot(State(state): State<AppState>, Path(id): Path<String>) -> Response {
    #[derive(Serialize)]
    struct Body<'a> {
        #[serde(flatten)]
        status: &'a RobotStatus,
        /// Seconds since the last valid message, `null` if none.
        last_message_age_s: Option<f64>,
        /// Map version the status belongs to.
        version: u64,
    }
    let version = state.map.load();
    match version.robots.get(&id) {
        Some(status) => {
            let now_s = state.clock.now_s();
            let body = Body {
                status,
                last_message_age_s: status.last_message_s.map(|t| (now_s - t).max(0.0)),
                version: version.version,
            };
            (StatusCode::OK, axum::Json(body)).into_response()
        }
        None => error_response(StatusCode::NOT_FOUND, format!("unknown robot {id:?}")),
    }
}

async fn stats(State(state): State<AppState>) -> Response {
    #[derive(Serialize)]
    struct Body {
        version: u64,
        landmarks: usize,
        robots: usize,
        core: crate::core::CoreStats,
        ingest: IngestStats,
    }
    let version = state.map.load();
    let body = Body {
        version: version.version,
        landmarks: version.landmarks,
        robots: version.robots.values().filter(|r| r.messages > 0).count(),
        core: version.stats,
        ingest: state.ingest.snapshot(),
    };
    (StatusCode::OK, axum::Json(body)).into_response()
}

async fn not_found(uri: axum::http::Uri) -> Response {
    error_response(StatusCode::NOT_FOUND, format!("no route {}", uri.path()))
}

async fn method_not_allowed(method: axum::http::Method, uri: axum::http::Uri) -> Response {
    error_response(StatusCode::METHOD_NOT_ALLOWED, format!("method {method} not allowed on {}", uri.path()))
}

fn json_bytes(status: StatusCode, body: bytes::Bytes) -> Response {
    (status, [(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))], body).into_response()
}
