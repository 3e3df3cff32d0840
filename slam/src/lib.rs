//! Pure probabilistic SLAM estimators for fleetmap.
//!
//! No I/O, no clock, no global RNG: time steps and random number generators are passed in.
//! See `ARCHITECTURE.md` at the repository root for how this crate fits the product.
//!
//! - [`geometry`]: SE(2) poses and transforms.
//! - [`motion`], [`measurement`]: the models, with Jacobians checked against [`numdiff`].
//! - [`estimator`]: the interface shared by every filter, and its input types.
//! - [`grid`]: occupancy grid maps (log-odds tiles, ray casting, likelihood field);
//!   [`scanmatch`]: correlative + Gauss-Newton scan matching against them;
//!   [`gridslam`]: a grid Rao-Blackwellized particle filter (GMapping) on them;
//!   [`mcl`]: KLD-sampling (augmented) Monte Carlo localization against a fixed grid.
//! - [`alignment`]: inter-robot map alignment — landmark correspondence search without ids,
//!   pairwise consistency maximization over relative-pose candidates, SE(2) fusion.
//! - [`posegraph`]: SE(2) pose-graph optimization (sparse GN / LM) and g2o import/export.
//! - [`em`]: offline EM refinement of a multi-robot landmark map (E: localize each robot in
//!   the map, with re-association; M: the map from the smoothed poses).

pub mod alignment;
pub mod association;
pub mod ekf;
pub mod em;
pub mod error;
pub mod estimator;
pub mod fastslam;
pub mod geometry;
pub mod grid;
pub mod gridslam;
pub mod mcl;
pub mod measurement;
pub mod metrics;
pub mod motion;
pub mod numdiff;
pub mod posegraph;
pub mod scanmatch;
pub mod seif;

pub use error::SlamError;
pub use estimator::{
    Association, Estimator, LandmarkEstimate, LandmarkId, Observation, RangeBearing, UpdateReport,
    VelocityControl,
};
pub use geometry::{Pose2, wrap_angle};
pub use measurement::RangeBearingModel;
pub use motion::{OdometryControl, OdometryMotionModel, VelocityMotionModel};
