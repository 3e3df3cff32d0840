//! The interface every landmark estimator implements, and the inputs it consumes.
//!
//! One scenario (simulator, dataset replay, live robot) drives EKF-SLAM, SEIF and FastSLAM
//! through [`Estimator`] alike. Inputs are plain data; nothing here knows about time sources.

use crate::error::{SlamError, check_finite};
use crate::geometry::Pose2;
use nalgebra::{Matrix2, Matrix3, Vector2};

/// Identifier of a landmark. In known-correspondence mode it is the external id (simulator
/// landmark id, MR.CLAM subject id); in unknown-correspondence mode the estimator assigns it.
pub type LandmarkId = u32;

/// A velocity command held for `dt_s` seconds (the velocity motion model of Thrun et al.).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VelocityControl {
    /// Forward speed [m/s].
    pub v_mps: f64,
    /// Turn rate, counter-clockwise positive [rad/s].
    pub omega_radps: f64,
}

impl VelocityControl {
    /// Rejects non-finite components.
    pub fn validate(&self) -> Result<(), SlamError> {
        check_finite("v_mps", self.v_mps)?;
        check_finite("omega_radps", self.omega_radps)?;
        Ok(())
    }
}

/// Checks a time step: finite and non-negative.
pub fn validate_dt(dt_s: f64) -> Result<(), SlamError> {
    if dt_s.is_finite() && dt_s >= 0.0 { Ok(()) } else { Err(SlamError::InvalidTimeStep(dt_s)) }
}

/// A range-bearing measurement in the robot frame (bearing 0 = straight ahead, CCW positive).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RangeBearing {
    /// Range to the landmark \[m\].
    pub range_m: f64,
    /// Bearing to the landmark \[rad\].
    pub bearing_rad: f64,
}

/// One landmark detection handed to an estimator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// The measurement.
    pub z: RangeBearing,
    /// The landmark's id when correspondences are known (barcodes), `None` when anonymous.
    pub id: Option<LandmarkId>,
}

impl Observation {
    /// Rejects non-finite values and negative ranges.
    pub fn validate(&self) -> Result<(), SlamError> {
        check_finite("range_m", self.z.range_m)?;
        check_finite("bearing_rad", self.z.bearing_rad)?;
        if self.z.range_m < 0.0 {
            return Err(SlamError::InvalidMeasurement(format!("negative range_m {}", self.z.range_m)));
        }
        Ok(())
    }
}

/// A landmark's estimated mean and marginal covariance, in the estimator's map frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkEstimate {
    /// The landmark's id.
    pub id: LandmarkId,
    /// Mean position \[m\].
    pub mean: Vector2<f64>,
    /// Marginal covariance \[m²\].
    pub cov: Matrix2<f64>,
}

/// What an update did with each observation, in input order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Association {
    /// Used to update an existing landmark.
    Matched(LandmarkId),
    /// Started a new (possibly tentative) landmark.
    New(LandmarkId),
    /// Not used: ambiguous, outside every gate but too close to create a landmark, or clutter.
    Rejected,
}

/// Summary of one measurement update.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateReport {
    /// One entry per input observation, in order.
    pub associations: Vec<Association>,
}

/// A recursive landmark-SLAM estimator.
///
/// Implementations validate their inputs first and leave the state untouched on error.
pub trait Estimator {
    /// A short name for reports ("ekf", "seif", ...).
    fn name(&self) -> &'static str;

    /// Motion update with a velocity control held for `dt_s` seconds.
    fn predict(&mut self, control: &VelocityControl, dt_s: f64) -> Result<(), SlamError>;

    /// Measurement update with all observations taken at one instant.
    fn update(&mut self, observations: &[Observation]) -> Result<UpdateReport, SlamError>;

    /// Current robot pose estimate (mean), `map_from_robot`.
    fn pose(&self) -> Pose2;

    /// Marginal covariance of the robot pose.
    fn pose_covariance(&self) -> Matrix3<f64>;

    /// Number of (confirmed and tentative) landmarks in the state.
    fn landmark_count(&self) -> usize;

    /// Ids of all landmarks, in a stable order.
    fn landmark_ids(&self) -> Vec<LandmarkId>;

    /// Mean and marginal covariance of one landmark, or `None` if unknown.
    fn landmark(&self, id: LandmarkId) -> Option<LandmarkEstimate>;

    /// Mean and marginal covariance of all landmarks. The default calls [`Self::landmark`].
    fn landmarks(&self) -> Vec<LandmarkEstimate> {
        self.landmark_ids().into_iter().filter_map(|id| self.landmark(id)).collect()
    }

    /// True for a landmark the estimator holds on probation (created from an anonymous
    /// detection and not yet re-observed enough to be trusted). Agents do not publish
    /// tentative landmarks. Default: no landmark is tentative.
    fn is_tentative(&self, _id: LandmarkId) -> bool {
        false
    }

    /// Ids of the landmarks touched by the most recent update(s) since the last call to
    /// [`Self::take_changed`]; agents send these first. Default: nothing tracked.
    fn take_changed(&mut self) -> Vec<LandmarkId> {
        Vec::new()
    }
}
