//! Typed errors of the occupancy grid. Every operation checks its inputs before it writes, so
//! an `Err` leaves the grid exactly as it was.

use thiserror::Error;

/// What can go wrong building, updating or querying an occupancy grid.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GridError {
    /// A configuration or model parameter out of range.
    #[error("invalid parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name (e.g. "resolution_m").
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// A scan whose geometry is unusable (its readings are never rejected, only classified).
    #[error("invalid scan {field}: {reason}")]
    InvalidScan {
        /// The offending field of `Scan`.
        field: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// A point that is not finite or lies beyond the grid's addressable extent.
    #[error("{what} at ({x_m}, {y_m}) m is not finite or outside the grid's extent")]
    OutOfBounds {
        /// Which point (e.g. "world_from_sensor", "beam end point").
        what: &'static str,
        /// Its x \[m\].
        x_m: f64,
        /// Its y \[m\].
        y_m: f64,
    },
    /// A region larger than [`MAX_RASTER_CELLS`](super::MAX_RASTER_CELLS).
    #[error("{what} spans {width}×{height} cells, more than the limit of {max} cells")]
    RegionTooLarge {
        /// What needed the region (e.g. "scan footprint").
        what: &'static str,
        /// Cells per row.
        width: usize,
        /// Rows.
        height: usize,
        /// The limit.
        max: usize,
    },
    /// The grid's `u32` revision counter is exhausted (4·10⁹ writes: 13 years at 10 Hz).
    #[error("grid revision counter exhausted at {0}")]
    RevisionExhausted(u32),
}
