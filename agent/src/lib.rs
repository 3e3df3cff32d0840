//! The fleetmap robot agent.
//!
//! - [`core`]: the sans-IO agent core (local SLAM + what to send), no `.await`, no clock.
//! - [`grid_core`]: the sans-IO occupancy-grid core (grid RBPF + which tiles to send).
//! - [`faults`]: seeded drops, duplicates and reordering on a link's send path (tests).
//! - [`filters`]: builds the configured estimator (EKF-SLAM, SEIF, FastSLAM 1.0/2.0).
//! - [`sightings`]: which other robots this robot saw, and when they are sent (a bounded ring,
//!   each sighting repeated in a few messages).
//! - [`source`]: the simulator as a robot data source.
//! - [`datasets`]: loaders for real datasets (UTIAS MR.CLAM, Victoria Park, CARMEN).
//! - [`eval`], [`eval_dataset`], [`eval_carmen`], [`report`]: offline evaluation of one robot
//!   through the same cores, on a simulated scenario or a dataset, with plots.
//! - [`progress`]: the progress bar of long offline runs (stderr, hidden for short runs).
//! - [`shell`]: the thin tokio + zenoh shell that runs a core online.
//! - [`state`]: the persisted `(robot id, epoch, seq)` of `run --state-dir`.
//! - [`status`]: the status file of `run --state-dir` (what the server last acknowledged, for
//!   `fleetmap-agent health`).
//! - [`tls`]: the fleet's certificate directory and the zenoh TLS sections made from it.
//! - [`identity`]: `run --robot-id auto`, the robot id from a container replica's name.
//! - [`outbox`]: the on-disk outbox of `run --state-dir`: what the server has not acknowledged
//!   yet, sent again first after a restart.
//! - `replay` (private, sans-IO): how the core sends a restarted agent's outbox.

pub mod core;
pub mod datasets;
pub mod eval;
pub mod eval_carmen;
pub mod eval_dataset;
pub mod faults;
pub mod filters;
pub mod grid_core;
pub mod identity;
pub mod outbox;
pub mod progress;
mod replay;
pub mod report;
pub mod shell;
pub mod sightings;
pub mod source;
pub mod state;
pub mod status;
pub mod tls;

pub use crate::core::{AgentConfig, AgentCore, AgentError};
pub use filters::FilterKind;
