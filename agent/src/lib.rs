//! The fleetmap robot agent.
//!
//! - [`core`]: the sans-IO agent core (local SLAM + what to send), no `.await`, no clock.
//! - [`filters`]: builds the configured estimator (EKF-SLAM, SEIF).
//! - [`source`]: robot data sources (the simulator for now; dataset replay later).
//! - [`eval`]: offline evaluation of one robot through the same core.
//! - [`shell`]: the thin tokio + zenoh shell that runs a core online.

pub mod core;
pub mod datasets;
pub mod eval;
pub mod eval_dataset;
pub mod filters;
pub mod report;
pub mod shell;
pub mod source;

pub use crate::core::{AgentConfig, AgentCore, AgentError};
pub use filters::FilterKind;
