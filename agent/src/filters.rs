//! Builds the configured local estimator for an agent.

use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::seif::{SeifConfig, SeifSlam};
use fleetmap_slam::{Estimator, Pose2, RangeBearingModel, SlamError, VelocityMotionModel};

/// Which landmark filter an agent runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FilterKind {
    /// EKF-SLAM with a dense covariance (reference; O(N²) per update).
    Ekf,
    /// Sparse extended information filter (constant time per update for fixed k).
    Seif,
}

impl FilterKind {
    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            FilterKind::Ekf => "ekf",
            FilterKind::Seif => "seif",
        }
    }
}

/// Models and start state shared by every filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FilterParams {
    /// Motion model and its noise.
    pub motion: VelocityMotionModel,
    /// Landmark sensor model.
    pub sensor: RangeBearingModel,
    /// Start pose, `world_from_robot` (known start poses for now).
    pub initial_pose: Pose2,
    /// SEIF: most active landmarks after sparsification.
    pub seif_active_landmarks: usize,
}

/// Motion and sensor models that match a simulator scenario's noise settings.
pub fn params_for_scenario(sim: &fleetmap_sim::Simulation, robot_index: usize) -> Option<FilterParams> {
    let odometry = sim.odometry_noise();
    let sensor = sim.sensor().config();
    let motion = VelocityMotionModel {
        alpha: odometry.alpha,
        min_control_std: [odometry.v_floor_mps.max(1e-4), odometry.omega_floor_radps.max(1e-4)],
        ..VelocityMotionModel::default()
    };
    // The simulator's range noise may grow with range; the filter's model is constant, so
    // take its value at mid range (a documented approximation).
    let range_std_m = sensor.range_std_m + sensor.range_std_fraction * 0.5 * sensor.max_range_m;
    Some(FilterParams {
        motion,
        sensor: RangeBearingModel {
            range_std_m: range_std_m.max(1e-4),
            bearing_std_rad: sensor.bearing_std_deg.to_radians().max(1e-5),
        },
        initial_pose: sim.robot_start_pose(robot_index)?,
        seif_active_landmarks: 8,
    })
}

/// Builds an estimator of `kind` with `params`.
pub fn build_estimator(
    kind: FilterKind,
    params: &FilterParams,
) -> Result<Box<dyn Estimator + Send>, SlamError> {
    Ok(match kind {
        FilterKind::Ekf => Box::new(EkfSlam::new(EkfConfig {
            motion: params.motion,
            sensor: params.sensor,
            initial_pose: params.initial_pose,
            ..EkfConfig::default()
        })?),
        FilterKind::Seif => Box::new(SeifSlam::new(SeifConfig {
            motion: params.motion,
            sensor: params.sensor,
            initial_pose: params.initial_pose,
            max_active_landmarks: params.seif_active_landmarks,
            ..SeifConfig::default()
        })?),
    })
}
