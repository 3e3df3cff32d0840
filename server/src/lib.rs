//! The fleetmap server: fuses every robot's landmark and occupancy-grid messages from zenoh
//! into one map and serves it over HTTP.
//!
//! A sans-IO core inside thin async shells (see `ARCHITECTURE.md`):
//!
//! - [`core`]: [`ServerCore`], all fusion logic; never awaits, never reads a clock.
//! - [`alignment`]: `world_from_robot` per robot for unknown start poses (landmark alignment,
//!   PCM) and the world-frame fusion of matched landmarks, sans-IO.
//! - [`grid`]: the fused occupancy grid (per-robot tiles, merged sum), sans-IO.
//! - [`grid_render`]: grid images (PNG, ROS `map_server` PGM + YAML) and metadata, sans-IO.
//! - [`delta`]: per-entity change versions and `map?since=` deltas, sans-IO.
//! - [`export`]: landmarks in a box, GeoJSON and g2o exports of a version, sans-IO.
//! - [`metrics`]: `GET /metrics`, Prometheus text (per-robot counters, latency histograms).
//! - [`query`]: query-string parameters, checked and parsed, errors naming the parameter.
//! - [`map`]: the immutable [`MapVersion`]s it publishes (JSON serialized once per version).
//! - [`trajectory`]: each robot's recorded poses (bounded, chunked), sans-IO.
//! - [`ingest`]: zenoh subscriber → bounded queue → fusion task → new version.
//! - [`http`]: the axum API ([`app`]), reading only the latest version.
//! - [`events`]: `GET /api/v1/events`, Server-Sent Events of map versions and robots.
//! - [`assets`]: the web viewer's embedded files, served at `/`.
//! - [`http_client`]: a minimal keep-alive HTTP/1.1 GET client (benchmark, tests).
//! - [`server`]: [`Server`], zenoh router + ingest + HTTP assembled.
//! - [`demo`]: server plus simulated robots in one process (`fleetmap-server demo`).
//! - [`eval`]: a dataset's whole fleet through agent cores and the server core, scored
//!   against ground truth (`fleetmap-server eval`).
//! - [`bench`](mod@bench): the end-to-end ingest benchmark (`fleetmap-server bench-ingest`).

pub mod alignment;
pub mod assets;
pub mod bench;
pub mod core;
pub mod delta;
pub mod demo;
pub mod eval;
pub mod events;
pub mod export;
pub mod grid;
pub mod grid_render;
pub mod http;
pub mod http_client;
pub mod ingest;
pub mod map;
pub mod metrics;
pub mod query;
pub mod server;
pub mod trajectory;

pub use crate::core::{CoreConfig, Outcome, RejectReason, Rejection, ServerCore};
pub use crate::http::{AppState, app};
pub use crate::map::MapVersion;
pub use crate::server::{Server, ServerConfig, ServerError};
