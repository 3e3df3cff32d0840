//! The landmark sensor: range-bearing detections with noise, misses and clutter, plus the
//! ground truth of every detection.
//!
//! A landmark is *visible* when its true range is in `[min_range_m, max_range_m]`, its true
//! bearing within `±fov_deg / 2` of straight ahead, and (with `walls_occlude`) no wall crosses
//! the line of sight. Each visible landmark is detected with `detection_probability`; its
//! reported range and bearing are the true ones plus independent gaussian noise (the range
//! clamped at 0). Reported values may therefore lie a few σ outside the nominal limits.
//! Clutter: a Poisson number (mean `clutter_per_scan`) of false detections per scan, with
//! range uniform in `[min_range_m, max_range_m]` and bearing uniform in the field of view.
//! Clutter never carries an id, in either [`IdMode`]. Detections are returned in random order
//! (shuffled with the sensor's stream) so nothing can be inferred from their position.

use crate::error::{ScenarioError, check_non_negative, check_positive, invalid};
use crate::rng::{normal, uniform};
use crate::world::{Landmark, World};
use fleetmap_slam::{LandmarkId, Observation, Pose2, RangeBearing, wrap_angle};
use nalgebra::Vector2;
use rand::Rng;
use rand::seq::SliceRandom;
use rand_distr::{Distribution, Poisson};
use serde::{Deserialize, Serialize};

/// Largest accepted `clutter_per_scan`.
pub const MAX_CLUTTER_PER_SCAN: f64 = 1000.0;
/// Largest accepted `max_range_m` \[m\].
pub const MAX_SENSOR_RANGE_M: f64 = 1.0e5;

/// Whether detections carry the true landmark id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IdMode {
    /// Landmark detections carry `Some(true id)`; clutter carries `None`.
    #[default]
    KnownIds,
    /// Every detection carries `None`: the estimator must associate the data itself.
    Anonymous,
}

fn default_fov_deg() -> f64 {
    360.0
}
fn default_range_std_m() -> f64 {
    0.1
}
fn default_bearing_std_deg() -> f64 {
    1.0
}
fn default_detection_probability() -> f64 {
    1.0
}
fn default_period_steps() -> u32 {
    1
}
fn default_walls_occlude() -> bool {
    true
}

/// Landmark sensor parameters (`[sensor]`; only `max_range_m` is required).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Known ids or anonymous detections (default `known_ids`).
    #[serde(default)]
    pub mode: IdMode,
    /// Largest true range that can be detected \[m\].
    pub max_range_m: f64,
    /// Smallest true range that can be detected \[m\] (default 0).
    #[serde(default)]
    pub min_range_m: f64,
    /// Full field of view, centered straight ahead \[deg\] (default 360).
    #[serde(default = "default_fov_deg")]
    pub fov_deg: f64,
    /// Constant part of the range noise std \[m\] (default 0.1).
    #[serde(default = "default_range_std_m")]
    pub range_std_m: f64,
    /// Range noise std per metre of true range, added to `range_std_m` (default 0).
    #[serde(default)]
    pub range_std_fraction: f64,
    /// Bearing noise std \[deg\] (default 1).
    #[serde(default = "default_bearing_std_deg")]
    pub bearing_std_deg: f64,
    /// Probability that a visible landmark is detected in a scan (default 1).
    #[serde(default = "default_detection_probability")]
    pub detection_probability: f64,
    /// Mean number of false detections per scan (default 0).
    #[serde(default)]
    pub clutter_per_scan: f64,
    /// The sensor scans on every `period_steps`-th step: steps `n, 2n, ...` (default 1).
    #[serde(default = "default_period_steps")]
    pub period_steps: u32,
    /// Walls hide the landmarks behind them (default true; no effect without walls).
    #[serde(default = "default_walls_occlude")]
    pub walls_occlude: bool,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            mode: IdMode::default(),
            max_range_m: 10.0,
            min_range_m: 0.0,
            fov_deg: default_fov_deg(),
            range_std_m: default_range_std_m(),
            range_std_fraction: 0.0,
            bearing_std_deg: default_bearing_std_deg(),
            detection_probability: default_detection_probability(),
            clutter_per_scan: 0.0,
            period_steps: default_period_steps(),
            walls_occlude: default_walls_occlude(),
        }
    }
}

impl SensorConfig {
    /// Checks ranges, field of view, noise, probabilities and the period.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        check_positive("sensor.max_range_m", self.max_range_m)?;
        if self.max_range_m > MAX_SENSOR_RANGE_M {
            return Err(invalid(
                "sensor.max_range_m",
                format!("must be at most {MAX_SENSOR_RANGE_M} m, got {}", self.max_range_m),
            ));
        }
        check_non_negative("sensor.min_range_m", self.min_range_m)?;
        if self.min_range_m >= self.max_range_m {
            return Err(invalid(
                "sensor.min_range_m",
                format!("must be below max_range_m ({}), got {}", self.max_range_m, self.min_range_m),
            ));
        }
        if !(self.fov_deg > 0.0 && self.fov_deg <= 360.0) {
            return Err(invalid("sensor.fov_deg", format!("must be in (0, 360], got {}", self.fov_deg)));
        }
        check_non_negative("sensor.range_std_m", self.range_std_m)?;
        check_non_negative("sensor.range_std_fraction", self.range_std_fraction)?;
        check_non_negative("sensor.bearing_std_deg", self.bearing_std_deg)?;
        if !(0.0..=1.0).contains(&self.detection_probability) {
            return Err(invalid(
                "sensor.detection_probability",
                format!("must be in [0, 1], got {}", self.detection_probability),
            ));
        }
        check_non_negative("sensor.clutter_per_scan", self.clutter_per_scan)?;
        if self.clutter_per_scan > MAX_CLUTTER_PER_SCAN {
            return Err(invalid(
                "sensor.clutter_per_scan",
                format!("must be at most {MAX_CLUTTER_PER_SCAN}, got {}", self.clutter_per_scan),
            ));
        }
        if self.period_steps == 0 {
            return Err(invalid("sensor.period_steps", "must be at least 1"));
        }
        Ok(())
    }
}

/// What really produced one detection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DetectionTruth {
    /// A real landmark, with its noise-free measurement.
    Landmark {
        /// The true landmark id (also in anonymous mode).
        id: LandmarkId,
        /// The noise-free range and bearing.
        true_z: RangeBearing,
    },
    /// A false detection.
    Clutter,
}

impl DetectionTruth {
    /// The true landmark id, or `None` for clutter.
    pub fn landmark_id(&self) -> Option<LandmarkId> {
        match self {
            DetectionTruth::Landmark { id, .. } => Some(*id),
            DetectionTruth::Clutter => None,
        }
    }

    /// True for clutter.
    pub fn is_clutter(&self) -> bool {
        matches!(self, DetectionTruth::Clutter)
    }
}

/// The detections of one scan and, index for index, their truth.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Scan {
    /// What the robot is told.
    pub observations: Vec<Observation>,
    /// What produced each observation (same length and order).
    pub truth: Vec<DetectionTruth>,
}

/// A validated [`SensorConfig`] ready to scan.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkSensor {
    config: SensorConfig,
    half_fov_rad: f64,
    bearing_std_rad: f64,
    clutter: Option<Poisson<f64>>,
}

impl LandmarkSensor {
    /// Validates `config` and precomputes what a scan needs.
    pub fn new(config: &SensorConfig) -> Result<Self, ScenarioError> {
        config.validate()?;
        let clutter = if config.clutter_per_scan > 0.0 {
            Some(
                Poisson::new(config.clutter_per_scan)
                    .map_err(|e| invalid("sensor.clutter_per_scan", format!("not a Poisson mean: {e}")))?,
            )
        } else {
            None
        };
        Ok(Self {
            config: *config,
            half_fov_rad: config.fov_deg.to_radians() / 2.0,
            bearing_std_rad: config.bearing_std_deg.to_radians(),
            clutter,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &SensorConfig {
        &self.config
    }

    /// True when the sensor scans at the end of step number `step` (1-based).
    pub fn fires_at_step(&self, step: u64) -> bool {
        step.is_multiple_of(u64::from(self.config.period_steps))
    }

    /// Range noise std for a landmark at `true_range_m` \[m\].
    pub fn range_std_m(&self, true_range_m: f64) -> f64 {
        self.config.range_std_m + self.config.range_std_fraction * true_range_m
    }

    /// Bearing noise std \[rad\].
    pub fn bearing_std_rad(&self) -> f64 {
        self.bearing_std_rad
    }

    /// True when a measurement lies inside the range limits and the field of view.
    pub fn in_field_of_view(&self, z: &RangeBearing) -> bool {
        (self.config.min_range_m..=self.config.max_range_m).contains(&z.range_m)
            && z.bearing_rad.abs() <= self.half_fov_rad
    }

    /// The noise-free range and bearing of `landmark` from `world_from_robot`.
    pub fn true_measurement(world_from_robot: &Pose2, landmark: &Landmark) -> RangeBearing {
        let p = world_from_robot.inverse_transform_point(&Vector2::new(landmark.x_m, landmark.y_m));
        RangeBearing { range_m: p.norm(), bearing_rad: p.y.atan2(p.x) }
    }

    /// One scan from `world_from_robot`. Draws from `rng` in a fixed order: per visible
    /// landmark (in index order) one uniform and two normals, then the clutter count and two
    /// uniforms per clutter detection, then the shuffle.
    pub fn scan<R: Rng + ?Sized>(&self, world_from_robot: &Pose2, world: &World, rng: &mut R) -> Scan {
        let c = &self.config;
        let robot_m = [world_from_robot.x, world_from_robot.y];
        let occlusion = c.walls_occlude && !world.walls().is_empty();
        let known = c.mode == IdMode::KnownIds;
        let mut detections: Vec<(Observation, DetectionTruth)> = Vec::new();
        world.for_each_landmark_within(robot_m, c.max_range_m, |lm| {
            let true_z = Self::true_measurement(world_from_robot, lm);
            if !self.in_field_of_view(&true_z) || (occlusion && world.is_occluded(robot_m, lm.position_m())) {
                return;
            }
            let detected = rng.random::<f64>() < c.detection_probability;
            let range_noise_m = normal(rng, self.range_std_m(true_z.range_m));
            let bearing_noise_rad = normal(rng, self.bearing_std_rad);
            if detected {
                let z = RangeBearing {
                    range_m: (true_z.range_m + range_noise_m).max(0.0),
                    bearing_rad: wrap_angle(true_z.bearing_rad + bearing_noise_rad),
                };
                let id = known.then_some(lm.id);
                detections.push((Observation { z, id }, DetectionTruth::Landmark { id: lm.id, true_z }));
            }
        });
        if let Some(poisson) = &self.clutter {
            let count = poisson.sample(rng) as usize;
            for _ in 0..count {
                let z = RangeBearing {
                    range_m: uniform(rng, c.min_range_m, c.max_range_m),
                    bearing_rad: wrap_angle(uniform(rng, -self.half_fov_rad, self.half_fov_rad)),
                };
                detections.push((Observation { z, id: None }, DetectionTruth::Clutter));
            }
        }
        detections.shuffle(rng);
        let (observations, truth) = detections.into_iter().unzip();
        Scan { observations, truth }
    }
}
