//! The HTTP API (v1), a thin axum shell over the latest [`MapVersion`].
//!
//! | route                     | response                                                  |
//! |---------------------------|-----------------------------------------------------------|
//! | `GET /api/v1/health`      | `{"status":"ok"}`                                         |
//! | `GET /api/v1/map`         | the map (see [`crate::map`]) with `ETag`; `If-None-Match` → 304 |
//! | `GET /api/v1/robots/{id}` | [`RobotStatus`] + `last_message_age_s`, or 404            |
//! | `GET /api/v1/stats`       | core and ingest counters                                  |
//! | `GET /api/v1/alignment`   | every robot's `world_from_robot` and evidence (see [`crate::map`]), with `ETag`; `If-None-Match` → 304; `?robot=ID` → that robot's entry, or 404 |
//! | `GET /api/v1/grid.png`    | the occupancy grid as a grayscale PNG, with `ETag`; `If-None-Match` → 304 |
//! | `GET /api/v1/grid.pgm`    | the same as a binary PGM for ROS `map_server`, with `ETag` |
//! | `GET /api/v1/grid.yaml`   | `map_server`'s YAML for that PGM (origin, resolution, thresholds), with `ETag` |
//! | `GET /api/v1/grid/meta`   | resolution, tile size, bounds, version, tile counts (see [`crate::grid_render::GridMeta`]) |
//! | `GET /api/v1/events`      | Server-Sent Events: new map versions, robots joining and leaving (see [`crate::events`]) |
//! | `GET /api/v1/map?since=V` | what changed after version `V` ([`crate::delta`]), 304 if nothing; `&instance=HEX` |
//! | `GET /api/v1/landmarks?bbox=x0,y0,x1,y1` | the landmarks in the box, at most [`MAX_LANDMARKS_PER_RESPONSE`](crate::export::MAX_LANDMARKS_PER_RESPONSE) |
//! | `GET /api/v1/robots/{id}/trajectory?since=T` | the robot's recorded poses after robot time `T` ([`crate::trajectory`]) |
//! | `GET /api/v1/export/landmarks.geojson` | RFC 7946 points (`application/geo+json`, see [`crate::export`]) |
//! | `GET /api/v1/export/graph.g2o` | robot frames and alignment edges as g2o text |
//! | `GET /api/v1/openapi.json` | the OpenAPI 3 document ([`crate::openapi`]) |
//! | `GET /metrics`            | Prometheus text ([`crate::metrics`]) |
//! | `GET /`, `/viewer/{name}`, `/api/docs` | the web viewer and the API docs page, embedded files from a fixed table (see [`crate::assets`]) |
//! | `POST /api/v1/admin/robots/{id}/forget` | admin token: drop the robot's map until its next epoch ([`crate::admin`]) |
//!
//! [`routes`] is the table of all of them. Every route is wrapped by these layers, innermost
//! first: a content ETag for any `200` `GET` that has none (`If-None-Match` → 304
//! everywhere), the per-route duration histogram of `/metrics`, the bearer-token check, a
//! handler timeout (408), a request body limit (413), a per-client rate limit (429; see
//! [`crate::http_security`] for all four), and gzip for clients that accept it (not PNG, SSE,
//! or bodies under [`MIN_COMPRESSED_BYTES`]). Reads are open unless the server has a read
//! token; admin and write requests always need the admin token (401 with
//! `WWW-Authenticate: Bearer` without a valid token, 403 with the read token or when the
//! server has no admin token). Query parameters go through [`crate::query`]: an
//! unknown, repeated or malformed one is a 400 naming it.
//!
//! The three grid images take `?robot=ID` (that robot's own layer instead of the merged
//! grid) and `?x0=&y0=&x1=&y1=` (a region in metres, all four or none); see
//! [`crate::grid_render`] for pixels and geometry. A bad parameter is a 400
//! `{"error": "...", "parameter": "x1"}`; an empty grid (or a robot without tiles) is a 404;
//! an image over [`MAX_GRID_PIXELS`](crate::grid_render::MAX_GRID_PIXELS) is a 400. The ETag
//! names the server instance, a hash of the covered tiles' cells, the format, the layer and
//! the cells covered: a change elsewhere in the grid keeps a region's ETag. Rendered images
//! are kept by ETag in a bounded [`RenderCache`], so a tile that many viewers poll is encoded
//! once per change.
//!
//! Errors are `{"error": "..."}` with a matching status code (404 for unknown routes and
//! robots, 405 for other methods). Handlers only load the current version from an
//! [`ArcSwap`]; they never wait for fusion. Images larger than a few tiles are rendered on the
//! blocking pool.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use arc_swap::ArcSwap;
use axum::Router;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, get, post};
use bytes::Bytes;
use serde::Serialize;
use tower_http::compression::CompressionLayer;
use tower_http::compression::predicate::{NotForContentType, Predicate, SizeAbove};

use crate::delta::MapDelta;
use crate::export;
use crate::export::LandmarksInBox;
use crate::grid_render::{self, Format, GridImageParams, GridMeta, GridQuery, Plan, QueryError, RenderError};
use crate::http_security::HttpSecurity;
use crate::ingest::AdminSender;
use crate::map::{AlignmentView, MapVersion, MapView, RobotStatus};
use crate::metrics::Metrics;
use crate::query::Params;
use crate::trajectory::TrajectoryView;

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
    /// Messages the zenoh router's access control dropped, by the sending link's certificate
    /// common name (TLS fleets; see [`crate::access::DenialCounter`]): a robot
    /// publishing or querying outside its own keys. They never reach the receive path.
    pub access_denied: std::sync::Mutex<BTreeMap<String, u64>>,
}

/// A snapshot of [`IngestCounters`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, utoipa::ToSchema)]
pub struct IngestStats {
    /// Samples the zenoh callback received.
    pub received: u64,
    /// Samples dropped because the fusion queue was full.
    pub dropped: u64,
    /// Samples the fusion task has handled (accepted or rejected).
    pub handled: u64,
    /// Map versions published.
    pub published: u64,
    /// Messages the zenoh router's access control dropped (all certificates).
    pub access_denied: u64,
}

impl IngestCounters {
    /// Current values.
    pub fn snapshot(&self) -> IngestStats {
        IngestStats {
            received: self.received.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            handled: self.handled.load(Ordering::Relaxed),
            published: self.published.load(Ordering::Relaxed),
            access_denied: self.access_denied().values().sum(),
        }
    }

    /// The access-control denials by certificate common name.
    pub fn access_denied(&self) -> BTreeMap<String, u64> {
        self.access_denied.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone()
    }

    /// Replaces the denials by certificate with the router's latest counts.
    pub fn set_access_denied(&self, denied: BTreeMap<String, u64>) {
        *self.access_denied.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = denied;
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
    /// Wakes the event streams when a new version is stored (see [`crate::events`]).
    pub events: crate::events::VersionSignal,
    /// Histograms for `GET /metrics` (see [`crate::metrics`]).
    pub metrics: Arc<Metrics>,
    /// Rendered grid images by ETag.
    pub renders: Arc<RenderCache>,
    /// Tokens and limits (see [`crate::http_security`]).
    pub security: Arc<HttpSecurity>,
    /// The fusion task's command channel, for the admin endpoints (`None`: no fusion task,
    /// they answer 503).
    pub admin: Option<AdminSender>,
    /// The robots' durably stored watermarks, as the ack queryable answers them (`None`: no
    /// store, nothing is acknowledged).
    pub acks: Option<Arc<crate::acks::AckTable>>,
}

impl AppState {
    /// State over `map` with a fresh clock and counters.
    pub fn new(map: MapStore) -> Self {
        let events = crate::events::VersionSignal::new(map.load().version);
        Self {
            map,
            clock: ServerClock::start(),
            ingest: Arc::default(),
            events,
            metrics: Arc::default(),
            renders: Arc::default(),
            security: Arc::default(),
            admin: None,
            acks: None,
        }
    }

    /// This state with `security` instead of the default (open reads, admin refused, no rate
    /// limit).
    pub fn with_security(self, security: HttpSecurity) -> Self {
        Self { security: Arc::new(security), ..self }
    }
}

/// Every route of the server, path and handlers: [`app`] is built from exactly this table, and
/// the tests check that the OpenAPI document ([`crate::openapi`]) lists the same paths.
pub fn routes() -> Vec<(&'static str, MethodRouter<AppState>)> {
    vec![
        ("/api/v1/health", get(health)),
        ("/api/v1/map", get(map)),
        ("/api/v1/robots/{id}", get(robot)),
        ("/api/v1/robots/{id}/trajectory", get(trajectory)),
        ("/api/v1/stats", get(stats)),
        ("/api/v1/alignment", get(alignment)),
        ("/api/v1/landmarks", get(landmarks)),
        ("/api/v1/grid.png", get(grid_png)),
        ("/api/v1/grid.pgm", get(grid_pgm)),
        ("/api/v1/grid.yaml", get(grid_yaml)),
        ("/api/v1/grid/meta", get(grid_meta)),
        ("/api/v1/export/landmarks.geojson", get(export_geojson)),
        ("/api/v1/export/graph.g2o", get(export_g2o)),
        ("/api/v1/events", get(crate::events::events)),
        ("/api/v1/openapi.json", get(crate::openapi::openapi_json)),
        ("/metrics", get(metrics)),
        ("/", get(crate::assets::index)),
        ("/api/docs", get(crate::assets::api_docs)),
        ("/viewer/{name}", get(crate::assets::file)),
        ("/api/v1/admin/robots/{id}/forget", post(crate::admin::forget_robot)),
    ]
}

/// The API router; serve it with `axum::serve`, or test it with `tower::ServiceExt::oneshot`.
pub fn app(state: AppState) -> Router {
    let router = routes()
        .into_iter()
        .fold(Router::new(), |router, (path, handlers)| router.route(path, handlers))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(axum::middleware::from_fn(content_etag))
        .layer(axum::middleware::from_fn_with_state(state.clone(), time_request));
    crate::http_security::apply_layers(router, &state)
        .layer(CompressionLayer::new().gzip(true).compress_when(compressible()))
        .with_state(state)
}

/// Which responses are gzipped (for clients that accept it): everything but PNG (already
/// DEFLATE-compressed), event streams (gzip would buffer them), and bodies too small to gain.
/// PGM is compressed although it is an `image/`: raw occupancy rasters shrink many times.
fn compressible() -> impl Predicate {
    SizeAbove::new(MIN_COMPRESSED_BYTES)
        .and(NotForContentType::const_new("image/png"))
        .and(NotForContentType::SSE)
}

/// Smallest body worth gzipping \[bytes\]: below it the gzip header and trailer eat the gain.
pub const MIN_COMPRESSED_BYTES: u16 = 256;

/// Largest body [`content_etag`] hashes \[bytes\]; larger ones go out without an ETag.
const MAX_HASHED_BODY_BYTES: usize = 64 << 20;

/// Gives every successful `GET` response that has no `ETag` yet one from its bytes
/// (`"c-<FNV-1a>"`) and answers a matching `If-None-Match` with 304, so conditional requests
/// work on every endpoint; endpoints that know their version set their own ETag earlier and
/// skip the rendering. Event streams are never buffered.
async fn content_etag(request: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let is_get = request.method() == axum::http::Method::GET;
    let mut conditional = HeaderMap::new();
    if let Some(tags) = request.headers().get(header::IF_NONE_MATCH) {
        conditional.insert(header::IF_NONE_MATCH, tags.clone());
    }
    let response = next.run(request).await;
    let is_stream = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|t| t.as_bytes().starts_with(b"text/event-stream"));
    if !is_get
        || response.status() != StatusCode::OK
        || response.headers().contains_key(header::ETAG)
        || is_stream
    {
        return response;
    }
    let (mut parts, body) = response.into_parts();
    let Ok(bytes) = axum::body::to_bytes(body, MAX_HASHED_BODY_BYTES).await else {
        return error_response(StatusCode::INTERNAL_SERVER_ERROR, "response body too large to hash");
    };
    let etag = format!("\"c-{:016x}\"", crate::assets::fnv1a(&bytes));
    let etag_value = HeaderValue::from_str(&etag).expect("an ETag is ASCII");
    if etag_matches(&conditional, &etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag_value)]).into_response();
    }
    parts.headers.insert(header::ETAG, etag_value);
    parts.headers.entry(header::CACHE_CONTROL).or_insert(HeaderValue::from_static("no-cache"));
    Response::from_parts(parts, axum::body::Body::from(bytes))
}

/// Observes each request's duration under its matched route (layered inside the
/// compression, so it measures the handler and ETag work, not the gzip of the body).
async fn time_request(
    State(state): State<AppState>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    let route = request
        .extensions()
        .get::<axum::extract::MatchedPath>()
        .map_or(crate::metrics::UNMATCHED_ROUTE.to_owned(), |p| p.as_str().to_owned());
    let method = request.method().clone();
    let start = Instant::now();
    let response = next.run(request).await;
    state.metrics.observe_http(&route, method.as_str(), start.elapsed());
    response
}

#[utoipa::path(get, path = "/metrics", tag = "meta", summary = "Prometheus text: per-robot counters, map version, latency histograms",
    responses((status = 200, description = "Prometheus text format 0.0.4", content_type = "text/plain; version=0.0.4")))]
pub(crate) async fn metrics(State(state): State<AppState>, pairs: QueryPairs) -> Response {
    if let Err(response) = checked_params(pairs, &[]) {
        return response;
    }
    let text =
        state.metrics.encode(&state.map.load(), state.ingest.snapshot(), &state.ingest.access_denied());
    (StatusCode::OK, [(header::CONTENT_TYPE, HeaderValue::from_static(crate::metrics::CONTENT_TYPE))], text)
        .into_response()
}

/// The pairs of a query string; a malformed one is a 400 naming `query`.
type QueryPairs = Result<Query<Vec<(String, String)>>, QueryRejection>;

/// The checked parameters of `pairs` (see [`Params::new`]), or the 400 to answer.
fn checked_params(pairs: QueryPairs, known: &[&str]) -> Result<Params, Response> {
    let Query(pairs) = pairs
        .map_err(|e| parameter_error(&QueryError { parameter: "query".into(), message: e.body_text() }))?;
    Params::new(pairs, known).map_err(|e| parameter_error(&e))
}

#[utoipa::path(get, path = "/api/v1/robots/{id}/trajectory", tag = "robots", summary = "The poses the server took from a robot",
    params(
        ("id" = String, Path, description = "Robot id"),
        ("since" = Option<f64>, Query, description = "Only points stamped after this robot time [s]"),
    ),
    responses(
        (status = 200, description = "The trajectory", body = TrajectoryView),
        (status = 400, description = "A bad parameter", body = ErrorView),
        (status = 404, description = "Unknown robot", body = ErrorView),
    ))]
pub(crate) async fn trajectory(
    State(state): State<AppState>,
    Path(id): Path<String>,
    pairs: QueryPairs,
) -> Response {
    let since_s = match checked_params(pairs, &["since"]).map(|p| p.f64("since")) {
        Ok(Ok(since_s)) => since_s,
        Ok(Err(e)) => return parameter_error(&e),
        Err(response) => return response,
    };
    let version = state.map.load_full();
    // A robot seen only through rejected messages is known, with no poses.
    let snapshot = match version.trajectories.get(&id) {
        Some(snapshot) => snapshot.clone(),
        None if version.robots.contains_key(&id) => Arc::default(),
        None => return unknown_robot(&id),
    };
    let world_from_robot =
        version.alignment.robots.iter().find(|r| r.id == id).filter(|r| r.aligned).map(|r| {
            let p = r.world_from_robot;
            fleetmap_slam::geometry::Pose2::new(p.x_m, p.y_m, p.theta_rad)
        });
    let view = TrajectoryView::new(&id, version.version, &snapshot, since_s, world_from_robot);
    (StatusCode::OK, axum::Json(view)).into_response()
}

/// The 400 for a path id that is not a robot id, or the 404 for an unknown robot.
pub(crate) fn unknown_robot(id: &str) -> Response {
    if !fleetmap_proto::keys::valid_robot_id(id) {
        let message = format!("{id:?} is not a robot id (1..=64 bytes of [A-Za-z0-9_-])");
        return parameter_error(&QueryError { parameter: "id".into(), message });
    }
    error_response(StatusCode::NOT_FOUND, format!("unknown robot {id:?}"))
}

#[utoipa::path(get, path = "/api/v1/landmarks", tag = "map", summary = "The landmarks in a bounding box",
    params(("bbox" = Option<String>, Query, description = "`x0,y0,x1,y1` in metres of the world frame, within ±1e6 m")),
    responses(
        (status = 200, description = "At most 10,000 landmarks (`truncated` beyond)", body = LandmarksInBox),
        (status = 400, description = "A bad parameter", body = ErrorView),
    ))]
pub(crate) async fn landmarks(State(state): State<AppState>, pairs: QueryPairs) -> Response {
    let bbox = match checked_params(pairs, &["bbox"]).map(|p| p.bbox("bbox")) {
        Ok(Ok(bbox)) => bbox,
        Ok(Err(e)) => return parameter_error(&e),
        Err(response) => return response,
    };
    let version = state.map.load_full();
    (StatusCode::OK, axum::Json(export::landmarks_in_box(&version, bbox))).into_response()
}

/// A body that depends only on the map version: answers 304 to a matching `If-None-Match`
/// before rendering, else renders it with its content type and the version's ETag.
fn per_version(
    headers: &HeaderMap,
    version: &MapVersion,
    name: &str,
    content_type: &'static str,
    render: impl FnOnce() -> Vec<u8>,
) -> Response {
    let etag = format!("\"{:x}-{}-{name}\"", version.instance_id, version.version);
    let etag_value = HeaderValue::from_str(&etag).expect("an ETag is ASCII");
    if etag_matches(headers, &etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag_value)]).into_response();
    }
    let headers = [
        (header::CONTENT_TYPE, HeaderValue::from_static(content_type)),
        (header::ETAG, etag_value),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ];
    (StatusCode::OK, headers, render()).into_response()
}

#[utoipa::path(get, path = "/api/v1/export/landmarks.geojson", tag = "export", summary = "The landmarks as RFC 7946 GeoJSON (metres, world frame)",
    responses(
        (status = 200, description = "A FeatureCollection of Points", content_type = "application/geo+json"),
        (status = 304, description = "Not modified"),
    ))]
pub(crate) async fn export_geojson(
    State(state): State<AppState>,
    headers: HeaderMap,
    pairs: QueryPairs,
) -> Response {
    if let Err(response) = checked_params(pairs, &[]) {
        return response;
    }
    let version = state.map.load_full();
    per_version(&headers, &version, "landmarks.geojson", "application/geo+json", || {
        export::landmarks_geojson(&version)
    })
}

#[utoipa::path(get, path = "/api/v1/export/graph.g2o", tag = "export", summary = "Robot frames and alignment constraints as a g2o pose graph",
    responses(
        (status = 200, description = "VERTEX_SE2, FIX and EDGE_SE2 lines", content_type = "text/plain"),
        (status = 304, description = "Not modified"),
    ))]
pub(crate) async fn export_g2o(
    State(state): State<AppState>,
    headers: HeaderMap,
    pairs: QueryPairs,
) -> Response {
    if let Err(response) = checked_params(pairs, &[]) {
        return response;
    }
    let version = state.map.load_full();
    per_version(&headers, &version, "graph.g2o", "text/plain; charset=utf-8", || {
        export::alignment_g2o(&version.alignment).into_bytes()
    })
}

/// The body of every error response.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct ErrorView {
    /// What went wrong.
    pub error: String,
    /// The query or path parameter at fault (400s only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub parameter: Option<String>,
}

/// `{"error": message}` with `status`.
pub fn error_response(status: StatusCode, message: impl Into<String>) -> Response {
    (status, axum::Json(ErrorView { error: message.into(), parameter: None })).into_response()
}

/// The body of `GET /api/v1/stats`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct StatsView {
    /// The map version.
    pub version: u64,
    /// Landmarks in the map.
    pub landmarks: usize,
    /// Robots with at least one valid message.
    pub robots: usize,
    /// The core's counters.
    pub core: crate::core::CoreStats,
    /// The receive path's counters.
    pub ingest: IngestStats,
    /// Messages the zenoh router's access control dropped, by the sending link's client
    /// certificate common name (`""`: no certificate); empty without TLS.
    pub access_denied: BTreeMap<String, u64>,
}

/// The body of `GET /api/v1/robots/{id}`: the robot's status, flattened, plus two fields.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RobotStatusView<'a> {
    /// The status.
    #[serde(flatten)]
    #[schema(value_type = RobotStatus)]
    pub status: &'a RobotStatus,
    /// Seconds since the last valid message, `null` if none.
    pub last_message_age_s: Option<f64>,
    /// Map version the status belongs to.
    pub version: u64,
    /// What the server has durably stored of the robot: the `(epoch, seq)` its ack queryable
    /// answers (`null`: nothing, or no store). A robot's acknowledged messages are never lost:
    /// this never goes below what was answered before, across restarts.
    pub stored: Option<StoredSeqView>,
}

/// A position in a robot's message stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct StoredSeqView {
    /// The message's epoch.
    pub epoch: u64,
    /// The message's seq.
    pub seq: u64,
}

#[utoipa::path(get, path = "/api/v1/health", tag = "meta", summary = "Liveness: `{\"status\":\"ok\"}`",
    responses((status = 200, description = "The server answers", content_type = "application/json")))]
pub(crate) async fn health() -> Response {
    json_bytes(StatusCode::OK, bytes::Bytes::from_static(br#"{"status":"ok"}"#))
}

/// Whether `If-None-Match` in `headers` matches `etag` (a quoted strong tag without commas).
pub(crate) fn etag_matches(headers: &HeaderMap, etag: &str) -> bool {
    headers.get(header::IF_NONE_MATCH).and_then(|v| v.to_str().ok()).is_some_and(|tags| {
        tags.split(',').map(str::trim).any(|t| t == "*" || t == etag || t.strip_prefix("W/") == Some(etag))
    })
}

#[utoipa::path(get, path = "/api/v1/map", tag = "map",
    summary = "The fused map, or with `since` only what changed since that version",
    params(
        ("since" = Option<u64>, Query, description = "A version this client holds: answer with a `MapDelta` (304 if nothing changed)"),
        ("instance" = Option<String>, Query, description = "With `since`: the server instance (hex) the version is from; another gets the full map"),
    ),
    responses(
        (status = 200, description = "The map; with `since`, a `MapDelta` instead", body = MapView),
        (status = 304, description = "Not modified (`If-None-Match`, or nothing changed since `since`)"),
        (status = 400, description = "A bad parameter", body = ErrorView),
    ))]
pub(crate) async fn map(State(state): State<AppState>, headers: HeaderMap, pairs: QueryPairs) -> Response {
    let params = match checked_params(pairs, &["since", "instance"]) {
        Ok(params) => params,
        Err(response) => return response,
    };
    let (since, instance) = match (params.u64("since"), params.hex_u64("instance")) {
        (Ok(since), Ok(instance)) => (since, instance),
        (Err(e), _) | (_, Err(e)) => return parameter_error(&e),
    };
    let version = state.map.load_full();
    if let Some(since) = since {
        return map_delta(&headers, &version, since, instance);
    }
    if instance.is_some() {
        let message = "instance only goes with since".to_owned();
        return parameter_error(&QueryError { parameter: "instance".into(), message });
    }
    let etag = HeaderValue::from_str(&version.etag).expect("an ETag is ASCII");
    if etag_matches(&headers, &version.etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag)]).into_response();
    }
    let mut response = json_bytes(StatusCode::OK, version.json.clone());
    let h = response.headers_mut();
    h.insert(header::ETAG, etag);
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}

/// `GET /api/v1/map?since=`: the delta (see [`crate::delta`]), 304 if nothing changed.
fn map_delta(headers: &HeaderMap, version: &MapVersion, since: u64, instance: Option<u64>) -> Response {
    let instance_tag = instance.map_or(String::new(), |i| format!("-i{i:x}"));
    let etag = format!("\"{:x}-{}-since-{since}{instance_tag}\"", version.instance_id, version.version);
    let etag_value = HeaderValue::from_str(&etag).expect("an ETag is ASCII");
    let delta = MapDelta::new(version, since, instance);
    if delta.is_empty() || etag_matches(headers, &etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag_value)]).into_response();
    }
    let body = serde_json::to_vec(&delta).expect("a delta serializes");
    let mut response = json_bytes(StatusCode::OK, body.into());
    let h = response.headers_mut();
    h.insert(header::ETAG, etag_value);
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}

#[utoipa::path(get, path = "/api/v1/robots/{id}", tag = "robots", summary = "One robot's status and counters",
    params(("id" = String, Path, description = "Robot id, `[A-Za-z0-9_-]{1,64}`")),
    responses(
        (status = 200, description = "The status", body = RobotStatusView),
        (status = 400, description = "Not a robot id", body = ErrorView),
        (status = 404, description = "Unknown robot", body = ErrorView),
    ))]
pub(crate) async fn robot(State(state): State<AppState>, Path(id): Path<String>) -> Response {
    let version = state.map.load();
    match version.robots.get(&id) {
        Some(status) => {
            let now_s = state.clock.now_s();
            let body = RobotStatusView {
                status,
                last_message_age_s: status.last_message_s.map(|t| (now_s - t).max(0.0)),
                version: version.version,
                stored: state
                    .acks
                    .as_ref()
                    .and_then(|acks| acks.stored(&id))
                    .map(|s| StoredSeqView { epoch: s.epoch, seq: s.seq }),
            };
            (StatusCode::OK, axum::Json(body)).into_response()
        }
        None => unknown_robot(&id),
    }
}

#[utoipa::path(get, path = "/api/v1/stats", tag = "meta", summary = "Core and receive-path counters",
    responses((status = 200, description = "The counters", body = StatsView)))]
pub(crate) async fn stats(State(state): State<AppState>) -> Response {
    let version = state.map.load();
    let body = StatsView {
        version: version.version,
        landmarks: version.landmarks,
        robots: version.robots.values().filter(|r| r.messages > 0).count(),
        core: version.stats,
        ingest: state.ingest.snapshot(),
        access_denied: state.ingest.access_denied(),
    };
    (StatusCode::OK, axum::Json(body)).into_response()
}

#[utoipa::path(get, path = "/api/v1/alignment", tag = "map", summary = "Every robot's `world_from_robot` and its evidence",
    params(("robot" = Option<String>, Query, description = "Only this robot's entry (a `RobotAlignmentView`)")),
    responses(
        (status = 200, description = "The alignment", body = AlignmentView),
        (status = 304, description = "Not modified"),
        (status = 400, description = "A bad parameter", body = ErrorView),
        (status = 404, description = "Unknown robot", body = ErrorView),
    ))]
pub(crate) async fn alignment(
    State(state): State<AppState>,
    headers: HeaderMap,
    params: GridParams,
) -> Response {
    let pairs = match params {
        Ok(Query(pairs)) => pairs,
        Err(e) => return parameter_error(&QueryError { parameter: "query".into(), message: e.body_text() }),
    };
    let mut robot = None;
    for (name, value) in pairs {
        match name.as_str() {
            "robot" if robot.is_none() => robot = Some(value),
            "robot" => {
                let message = "robot given twice".to_owned();
                return parameter_error(&QueryError { parameter: name, message });
            }
            _ => {
                let message = format!("unknown parameter {name:?}");
                return parameter_error(&QueryError { parameter: name, message });
            }
        }
    }
    let version = state.map.load_full();
    let body = match &robot {
        None => version.alignment_json.clone(),
        Some(id) => match version.alignment.robots.iter().find(|r| &r.id == id) {
            Some(entry) => bytes::Bytes::from(serde_json::to_vec(entry).expect("alignment view serializes")),
            None => return error_response(StatusCode::NOT_FOUND, format!("unknown robot {id:?}")),
        },
    };
    // The alignment is part of the map version: the version names it, per robot if asked.
    let etag = match &robot {
        None => format!("\"{:x}-{}-alignment\"", version.instance_id, version.version),
        Some(id) => format!("\"{:x}-{}-alignment-{id}\"", version.instance_id, version.version),
    };
    let etag_value = HeaderValue::from_str(&etag).expect("robot ids are ASCII");
    if etag_matches(&headers, &etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag_value)]).into_response();
    }
    let mut response = json_bytes(StatusCode::OK, body);
    let h = response.headers_mut();
    h.insert(header::ETAG, etag_value);
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}

/// The query of a grid request, as `(name, value)` pairs.
type GridParams = Result<Query<Vec<(String, String)>>, QueryRejection>;

#[utoipa::path(get, path = "/api/v1/grid.png", tag = "grid", summary = "The occupancy grid as a grayscale PNG",
    params(GridImageParams),
    responses(
        (status = 200, description = "occupied 0, free 254, unknown 205", content_type = "image/png"),
        (status = 304, description = "Not modified"),
        (status = 400, description = "A bad parameter, or more than 2^25 pixels", body = ErrorView),
        (status = 404, description = "No grid yet, or the robot has no tiles", body = ErrorView),
    ))]
pub(crate) async fn grid_png(state: State<AppState>, headers: HeaderMap, params: GridParams) -> Response {
    grid_image(state, headers, params, Format::Png).await
}

#[utoipa::path(get, path = "/api/v1/grid.pgm", tag = "grid", summary = "The grid as a binary PGM for ROS `map_server`",
    params(GridImageParams),
    responses(
        (status = 200, description = "P5 PGM", content_type = "image/x-portable-graymap"),
        (status = 304, description = "Not modified"),
        (status = 400, description = "A bad parameter", body = ErrorView),
        (status = 404, description = "No grid yet", body = ErrorView),
    ))]
pub(crate) async fn grid_pgm(state: State<AppState>, headers: HeaderMap, params: GridParams) -> Response {
    grid_image(state, headers, params, Format::Pgm).await
}

#[utoipa::path(get, path = "/api/v1/grid.yaml", tag = "grid", summary = "`map_server`'s YAML for the PGM",
    params(GridImageParams),
    responses(
        (status = 200, description = "origin, resolution, thresholds", content_type = "application/yaml"),
        (status = 304, description = "Not modified"),
        (status = 400, description = "A bad parameter", body = ErrorView),
        (status = 404, description = "No grid yet", body = ErrorView),
    ))]
pub(crate) async fn grid_yaml(state: State<AppState>, headers: HeaderMap, params: GridParams) -> Response {
    grid_image(state, headers, params, Format::Yaml).await
}

/// Plans the image, answers 304 if the client has it, else renders it.
async fn grid_image(
    State(state): State<AppState>,
    headers: HeaderMap,
    params: GridParams,
    format: Format,
) -> Response {
    let pairs = match params {
        Ok(Query(pairs)) => pairs,
        Err(e) => return parameter_error(&QueryError { parameter: "query".into(), message: e.body_text() }),
    };
    let query = match GridQuery::parse(&pairs) {
        Ok(query) => query,
        Err(e) => return parameter_error(&e),
    };
    let version = state.map.load_full();
    let plan = match Plan::new(&version.grid, &query) {
        Ok(plan) => plan,
        Err(e) => return render_error(&e),
    };
    let etag = plan.etag(version.instance_id, format);
    let etag_value = HeaderValue::from_str(&etag).expect("an ETag is ASCII");
    if etag_matches(&headers, &etag) {
        return (StatusCode::NOT_MODIFIED, [(header::ETAG, etag_value)]).into_response();
    }
    let body = match state.renders.get(&etag) {
        Some(body) => body,
        None => {
            let rendered = match format {
                Format::Yaml => Ok(plan.yaml().into_bytes()),
                // Small images (a viewer's tile) cost less to render than a hop to the
                // blocking pool under load; large ones must not hold a runtime worker.
                _ if plan.width() * plan.height() <= INLINE_RENDER_PIXELS => render(&plan, format),
                _ => match tokio::task::spawn_blocking(move || render(&plan, format)).await {
                    Ok(rendered) => rendered,
                    Err(e) => {
                        return error_response(
                            StatusCode::INTERNAL_SERVER_ERROR,
                            format!("rendering failed: {e}"),
                        );
                    }
                },
            };
            match rendered {
                Ok(body) => state.renders.insert(&etag, Bytes::from(body)),
                Err(e) => return render_error(&e),
            }
        }
    };
    let headers = [
        (header::CONTENT_TYPE, HeaderValue::from_static(format.content_type())),
        (header::ETAG, etag_value),
        (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
    ];
    (StatusCode::OK, headers, body).into_response()
}

/// The PNG or PGM of `plan`.
fn render(plan: &Plan, format: Format) -> Result<Vec<u8>, RenderError> {
    match format {
        Format::Png => plan.png(),
        Format::Pgm => Ok(plan.pgm()),
        Format::Yaml => Ok(plan.yaml().into_bytes()),
    }
}

/// Largest image rendered on the request's own task \[pixels\] (four 128-pixel tiles).
const INLINE_RENDER_PIXELS: u64 = 65_536;

/// Most images kept by [`RenderCache`].
const RENDER_CACHE_ENTRIES: usize = 512;
/// Most bytes kept by [`RenderCache`]; an image over a quarter of it is not kept.
const RENDER_CACHE_BYTES: usize = 64 << 20;

/// Rendered grid images by ETag, bounded in count and bytes, oldest evicted first. The ETag
/// names the content ([`Plan::etag`]), so an entry never goes stale: it is only evicted.
#[derive(Debug, Default)]
pub struct RenderCache {
    inner: std::sync::Mutex<RenderCacheInner>,
}

#[derive(Debug, Default)]
struct RenderCacheInner {
    bodies: HashMap<String, Bytes>,
    order: std::collections::VecDeque<String>,
    bytes: usize,
}

impl RenderCache {
    /// The image with ETag `etag`, if kept.
    pub fn get(&self, etag: &str) -> Option<Bytes> {
        self.lock().bodies.get(etag).cloned()
    }

    /// Keeps `body` as the image of `etag` (unless it is too large), evicting the oldest
    /// images beyond the bounds; returns `body`.
    pub fn insert(&self, etag: &str, body: Bytes) -> Bytes {
        if body.len() > RENDER_CACHE_BYTES / 4 {
            return body;
        }
        let mut inner = self.lock();
        if inner.bodies.insert(etag.to_owned(), body.clone()).is_none() {
            inner.order.push_back(etag.to_owned());
            inner.bytes += body.len();
        }
        while inner.order.len() > RENDER_CACHE_ENTRIES || inner.bytes > RENDER_CACHE_BYTES {
            let Some(oldest) = inner.order.pop_front() else { break };
            if let Some(evicted) = inner.bodies.remove(&oldest) {
                inner.bytes -= evicted.len();
            }
        }
        body
    }

    /// Images kept.
    pub fn len(&self) -> usize {
        self.lock().bodies.len()
    }

    /// Whether no image is kept.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, RenderCacheInner> {
        // The cache holds no invariant a panicking holder could break beyond a lost entry.
        self.inner.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

#[utoipa::path(get, path = "/api/v1/grid/meta", tag = "grid", summary = "Resolution, tile size, bounds, version, tile counts",
    responses((status = 200, description = "The metadata", body = GridMeta)))]
pub(crate) async fn grid_meta(State(state): State<AppState>) -> Response {
    let version = state.map.load();
    (StatusCode::OK, axum::Json(grid_render::meta(&version.grid, &version.robots))).into_response()
}

/// A 400 `{"error": ..., "parameter": ...}`.
fn parameter_error(e: &QueryError) -> Response {
    let body = ErrorView { error: e.message.clone(), parameter: Some(e.parameter.clone()) };
    (StatusCode::BAD_REQUEST, axum::Json(body)).into_response()
}

fn render_error(e: &RenderError) -> Response {
    match e {
        RenderError::EmptyGrid | RenderError::NoRobotTiles(_) => {
            error_response(StatusCode::NOT_FOUND, e.to_string())
        }
        RenderError::TooLarge { .. } => {
            parameter_error(&QueryError { parameter: "x0,y0,x1,y1".into(), message: e.to_string() })
        }
        _ => error_response(StatusCode::INTERNAL_SERVER_ERROR, e.to_string()),
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_render_cache_evicts_the_oldest_beyond_its_bounds() {
        let cache = RenderCache::default();
        for i in 0..RENDER_CACHE_ENTRIES + 10 {
            cache.insert(&format!("e{i}"), Bytes::from(vec![0u8; 10]));
        }
        assert_eq!(cache.len(), RENDER_CACHE_ENTRIES);
        assert!(cache.get("e9").is_none());
        assert!(cache.get("e10").is_some());
        // Re-inserting an entry does not count it twice.
        cache.insert("e10", Bytes::from(vec![0u8; 10]));
        assert_eq!(cache.len(), RENDER_CACHE_ENTRIES);

        // Bytes: four images of a quarter each fit, the fifth evicts the oldest.
        let cache = RenderCache::default();
        let quarter = RENDER_CACHE_BYTES / 4;
        for i in 0..5 {
            cache.insert(&format!("big{i}"), Bytes::from(vec![0u8; quarter]));
        }
        assert_eq!(cache.len(), 4);
        assert!(cache.get("big0").is_none() && cache.get("big4").is_some());
        // Larger than a quarter: served, not kept.
        let body = cache.insert("huge", Bytes::from(vec![0u8; quarter + 1]));
        assert_eq!(body.len(), quarter + 1);
        assert!(cache.get("huge").is_none());
    }
}
