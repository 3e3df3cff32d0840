//! Builds the configured local estimator for an agent.
//!
//! The landmark filters (EKF, SEIF, FastSLAM) are [`Estimator`]s run by
//! [`AgentCore`](crate::AgentCore); `grid-rbpf` is the lidar grid RBPF, run by
//! [`GridCore`](crate::grid_core::GridCore) instead ([`FilterKind::is_grid`]), which
//! [`build_estimator`] refuses.

use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::fastslam::{FastSlam, FastSlamConfig, FastSlamVariant};
use fleetmap_slam::seif::{SeifConfig, SeifSlam};
use fleetmap_slam::{Estimator, Pose2, RangeBearingModel, SlamError, VelocityMotionModel};
use rand::SeedableRng;

/// Which landmark filter an agent runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FilterKind {
    /// EKF-SLAM with a dense covariance (reference; O(N²) per update).
    Ekf,
    /// Sparse extended information filter (constant time per update for fixed k).
    Seif,
    /// FastSLAM 1.0: particles with the motion model as proposal.
    Fastslam1,
    /// FastSLAM 2.0: particles with a proposal that includes the current measurement.
    Fastslam2,
    /// Grid RBPF (GMapping-style) on lidar scans: an occupancy grid, no landmarks (run by GridCore).
    GridRbpf,
}

impl FilterKind {
    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            FilterKind::Ekf => "ekf",
            FilterKind::Seif => "seif",
            FilterKind::Fastslam1 => "fastslam1",
            FilterKind::Fastslam2 => "fastslam2",
            FilterKind::GridRbpf => "grid-rbpf",
        }
    }

    /// Whether this is the lidar grid filter (run by `GridCore`, not `AgentCore`).
    pub fn is_grid(self) -> bool {
        matches!(self, FilterKind::GridRbpf)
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
    /// FastSLAM: number of particles.
    pub particles: usize,
    /// FastSLAM: seed of the filter's own random number generator.
    pub seed: u64,
    /// FastSLAM: sensor range \[m\], to tell when a landmark should have been seen.
    pub sensor_max_range_m: f64,
    /// FastSLAM: sensor field of view, full angle \[rad\].
    pub sensor_fov_rad: f64,
}

impl FilterParams {
    /// Parameters with the given models and defaults for the filter-specific settings
    /// (k = 8, 100 particles, seed 0, a 10 m all-round sensor).
    pub fn new(motion: VelocityMotionModel, sensor: RangeBearingModel, initial_pose: Pose2) -> Self {
        Self {
            motion,
            sensor,
            initial_pose,
            seif_active_landmarks: 8,
            particles: 100,
            seed: 0,
            sensor_max_range_m: 10.0,
            sensor_fov_rad: std::f64::consts::TAU,
        }
    }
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
    let sensor_model = RangeBearingModel {
        range_std_m: range_std_m.max(1e-4),
        bearing_std_rad: sensor.bearing_std_deg.to_radians().max(1e-5),
    };
    Some(FilterParams {
        sensor_max_range_m: sensor.max_range_m,
        sensor_fov_rad: sensor.fov_deg.to_radians(),
        seed: sim.seed(),
        ..FilterParams::new(motion, sensor_model, sim.robot_start_pose(robot_index)?)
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
        FilterKind::Fastslam1 | FilterKind::Fastslam2 => {
            let config = FastSlamConfig {
                motion: params.motion,
                sensor: params.sensor,
                initial_pose: params.initial_pose,
                particles: params.particles,
                variant: if kind == FilterKind::Fastslam1 {
                    FastSlamVariant::V1
                } else {
                    FastSlamVariant::V2
                },
                sensor_max_range_m: params.sensor_max_range_m,
                sensor_fov_rad: params.sensor_fov_rad,
                ..FastSlamConfig::default()
            };
            Box::new(FastSlam::new(config, rand_chacha::ChaCha8Rng::seed_from_u64(params.seed))?)
        }
        FilterKind::GridRbpf => {
            return Err(SlamError::InvalidParameter {
                name: "filter",
                reason: "grid-rbpf maps lidar scans into a grid (GridCore), it is not a landmark estimator"
                    .into(),
            });
        }
    })
}
