//! Typed errors of the estimation core.

use thiserror::Error;

/// Everything that can go wrong inside an estimator. Inputs are checked before they touch
/// the state, so an `Err` leaves the estimator exactly as it was.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum SlamError {
    /// A control, measurement or parameter contained NaN or ±∞.
    #[error("non-finite {what}: {value}")]
    NonFinite {
        /// Which input was not finite (e.g. "range_m").
        what: &'static str,
        /// The offending value.
        value: f64,
    },
    /// A time step was negative (or not finite).
    #[error("invalid time step dt_s = {0} (must be finite and >= 0)")]
    InvalidTimeStep(f64),
    /// A measurement outside its physically meaningful domain (e.g. a negative range).
    #[error("invalid measurement: {0}")]
    InvalidMeasurement(String),
    /// A configuration parameter out of range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// A matrix that must be symmetric positive definite was not (Cholesky failed).
    #[error("matrix is not positive definite: {0}")]
    NotPositiveDefinite(&'static str),
    /// A landmark id was referenced that the estimator does not know.
    #[error("unknown landmark id {0}")]
    UnknownLandmark(u32),
}

/// Returns `Err(SlamError::NonFinite)` when `value` is NaN or infinite.
pub fn check_finite(what: &'static str, value: f64) -> Result<f64, SlamError> {
    if value.is_finite() { Ok(value) } else { Err(SlamError::NonFinite { what, value }) }
}
