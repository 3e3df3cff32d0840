//! A 2D scanning lidar: beams ray-cast against the world's walls, with range noise and
//! dropouts, plus the ground truth of every scan.
//!
//! Configured by the optional `[lidar]` table of a scenario ([`LidarConfig`]); without it no
//! robot carries a lidar and the run is the same, bit for bit, as before lidars existed (the
//! lidar draws from a random stream of its own).
//!
//! | field                 | meaning                                                     | default  |
//! |-----------------------|-------------------------------------------------------------|----------|
//! | `beams`               | beams per scan                                              | —        |
//! | `fov_deg`             | angular span of the scan \[deg\]                              | 360      |
//! | `angle_min_deg`       | angle of the first beam in the sensor frame \[deg\]           | −fov / 2 |
//! | `max_range_m`         | farthest wall that returns \[m\]                              | —        |
//! | `range_std_m`         | std of the gaussian range noise \[m\]                         | 0.01     |
//! | `dropout_probability` | chance that a beam which hit a wall returns nothing         | 0        |
//! | `period_steps`        | scans on steps `n, 2n, ...` (1 with `dt_s = 0.1`: 10 Hz)     | 1        |
//! | `robot_from_sensor`   | mount pose `{ x_m, y_m, theta_deg }` on the robot           | identity |
//!
//! Beam `i` points at `angle_min + i · angle_increment` in the sensor frame (counter-clockwise
//! from the sensor's x axis). A full circle (`fov_deg = 360`) spaces the beams `fov / beams`
//! apart, so the last beam does not repeat the first; a partial field of view includes both
//! of its edges, `fov / (beams − 1)` apart (a single beam looks along `angle_min`).
//!
//! A beam returns the distance to the nearest wall along it (from the sensor's origin, the
//! mount pose composed onto the true robot pose), plus gaussian noise, clamped at 0 but not at
//! `max_range_m`, so a return near the limit may exceed it by a few σ. **No return** is
//! `f32::INFINITY`, as in ROS REP 117: the beam met no wall within `max_range_m`, or it hit one
//! and dropped out. [`LidarTruth`] tells the two apart (the true range is finite only for a
//! hit). Robots are not in the world: a lidar does not see other robots, nor landmarks.
//!
//! Randomness: exactly two draws per beam, in beam order, whatever the geometry: a uniform
//! (dropout) and a standard normal (noise). The stream stays aligned when walls move.

use crate::error::{ScenarioError, check_finite, check_magnitude, check_non_negative, check_point, invalid};
use crate::rng::normal;
use crate::world::World;
use fleetmap_slam::Pose2;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Most beams per scan.
pub const MAX_LIDAR_BEAMS: u32 = 65_536;
/// Largest accepted `max_range_m` \[m\].
pub const MAX_LIDAR_RANGE_M: f64 = 10_000.0;

fn default_fov_deg() -> f64 {
    360.0
}
fn default_range_std_m() -> f64 {
    0.01
}
fn default_period_steps() -> u32 {
    1
}

/// Where the lidar sits on the robot: `robot_from_sensor` as written in a scenario
/// (`robot_from_sensor = { x_m = 0.2, y_m = 0.0, theta_deg = 0.0 }`; every field defaults to 0).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MountPose {
    /// Forward offset in the robot frame \[m\].
    #[serde(default)]
    pub x_m: f64,
    /// Leftward offset in the robot frame \[m\].
    #[serde(default)]
    pub y_m: f64,
    /// Yaw of the sensor's x axis from the robot's, counter-clockwise \[deg\].
    #[serde(default)]
    pub theta_deg: f64,
}

impl MountPose {
    /// As a `robot_from_sensor` pose.
    pub fn to_pose(&self) -> Pose2 {
        Pose2::new(self.x_m, self.y_m, self.theta_deg.to_radians())
    }
}

/// Lidar parameters (`[lidar]`; `beams` and `max_range_m` are required).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LidarConfig {
    /// Beams per scan.
    pub beams: u32,
    /// Angular span of the scan \[deg\], in `(0, 360]` (default 360).
    #[serde(default = "default_fov_deg")]
    pub fov_deg: f64,
    /// Angle of the first beam in the sensor frame \[deg\] (default `−fov_deg / 2`: the scan is
    /// centred straight ahead).
    #[serde(default)]
    pub angle_min_deg: Option<f64>,
    /// Farthest wall that returns \[m\].
    pub max_range_m: f64,
    /// Standard deviation of the gaussian range noise \[m\] (default 0.01).
    #[serde(default = "default_range_std_m")]
    pub range_std_m: f64,
    /// Probability that a beam which hit a wall returns nothing (default 0).
    #[serde(default)]
    pub dropout_probability: f64,
    /// The lidar scans on every `period_steps`-th step: steps `n, 2n, ...` (default 1).
    #[serde(default = "default_period_steps")]
    pub period_steps: u32,
    /// Mount pose on the robot (default: at the robot's origin, looking forward).
    #[serde(default)]
    pub robot_from_sensor: MountPose,
}

impl LidarConfig {
    /// Checks the beam count, angles, range, noise, dropout probability, period and mount.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        if self.beams == 0 || self.beams > MAX_LIDAR_BEAMS {
            return Err(invalid(
                "lidar.beams",
                format!("must be between 1 and {MAX_LIDAR_BEAMS}, got {}", self.beams),
            ));
        }
        if !(self.fov_deg > 0.0 && self.fov_deg <= 360.0) {
            return Err(invalid("lidar.fov_deg", format!("must be in (0, 360], got {}", self.fov_deg)));
        }
        if let Some(angle_min_deg) = self.angle_min_deg {
            check_magnitude("lidar.angle_min_deg", angle_min_deg, 360.0)?;
        }
        check_finite("lidar.max_range_m", self.max_range_m)?;
        if !(self.max_range_m > 0.0 && self.max_range_m <= MAX_LIDAR_RANGE_M) {
            return Err(invalid(
                "lidar.max_range_m",
                format!("must be in (0, {MAX_LIDAR_RANGE_M}] m, got {}", self.max_range_m),
            ));
        }
        check_non_negative("lidar.range_std_m", self.range_std_m)?;
        // Keeps every noisy range finite in f32, so INFINITY only ever means "no return".
        if self.range_std_m > self.max_range_m {
            return Err(invalid(
                "lidar.range_std_m",
                format!("must be at most max_range_m ({} m), got {}", self.max_range_m, self.range_std_m),
            ));
        }
        if !(0.0..=1.0).contains(&self.dropout_probability) {
            return Err(invalid(
                "lidar.dropout_probability",
                format!("must be in [0, 1], got {}", self.dropout_probability),
            ));
        }
        if self.period_steps == 0 {
            return Err(invalid("lidar.period_steps", "must be at least 1"));
        }
        let mount = &self.robot_from_sensor;
        check_point("lidar.robot_from_sensor", [mount.x_m, mount.y_m])?;
        check_magnitude("lidar.robot_from_sensor.theta_deg", mount.theta_deg, 1e9)
    }
}

/// One lidar scan, as the robot gets it (sensor frame).
#[derive(Debug, Clone, PartialEq)]
pub struct LidarScan {
    /// Time of the scan \[s\] (all beams are taken at once, at the end of the step).
    pub stamp_s: f64,
    /// Angle of beam 0 in the sensor frame \[rad\].
    pub angle_min_rad: f64,
    /// Angle from one beam to the next \[rad\].
    pub angle_increment_rad: f64,
    /// Measured range of every beam \[m\]; `f32::INFINITY` for no return.
    pub ranges_m: Vec<f32>,
    /// Farthest range the sensor reports a wall at \[m\] (noisy returns may exceed it by a few σ).
    pub max_range_m: f32,
}

impl LidarScan {
    /// Angle of beam `i` in the sensor frame \[rad\].
    pub fn angle_rad(&self, i: usize) -> f64 {
        self.angle_min_rad + i as f64 * self.angle_increment_rad
    }

    /// The returns as points in the sensor frame `[x, y]` \[m\], with their beam index; beams
    /// without a return are skipped.
    pub fn points_in_sensor(&self) -> impl Iterator<Item = (usize, [f64; 2])> + '_ {
        self.ranges_m.iter().enumerate().filter(|(_, r)| r.is_finite()).map(|(i, &r)| {
            let (s, c) = self.angle_rad(i).sin_cos();
            (i, [f64::from(r) * c, f64::from(r) * s])
        })
    }
}

/// What a lidar scan really saw.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarTruth {
    /// True pose of the sensor at the scan, `world_from_sensor` (the true robot pose composed
    /// with the mount).
    pub world_from_sensor: Pose2,
    /// Noise-free range of every beam to the nearest wall \[m\]; `f64::INFINITY` when no wall
    /// lies within `max_range_m`. A beam dropped out when this is finite and the measured
    /// range is infinite.
    pub ranges_m: Vec<f64>,
}

/// A validated [`LidarConfig`] ready to scan.
#[derive(Debug, Clone, PartialEq)]
pub struct Lidar {
    config: LidarConfig,
    robot_from_sensor: Pose2,
    angle_min_rad: f64,
    angle_increment_rad: f64,
    /// Unit vector of every beam in the sensor frame (rotated into the world per scan).
    beam_directions: Vec<[f64; 2]>,
}

impl Lidar {
    /// Validates `config` and precomputes the beam directions.
    pub fn new(config: &LidarConfig) -> Result<Self, ScenarioError> {
        config.validate()?;
        let fov_rad = config.fov_deg.to_radians();
        let angle_min_rad = config.angle_min_deg.map_or(-fov_rad / 2.0, f64::to_radians);
        let angle_increment_rad = if config.fov_deg == 360.0 {
            fov_rad / f64::from(config.beams)
        } else if config.beams > 1 {
            fov_rad / f64::from(config.beams - 1)
        } else {
            0.0
        };
        let beam_directions = (0..config.beams)
            .map(|i| {
                let (s, c) = (angle_min_rad + f64::from(i) * angle_increment_rad).sin_cos();
                [c, s]
            })
            .collect();
        Ok(Lidar {
            config: *config,
            robot_from_sensor: config.robot_from_sensor.to_pose(),
            angle_min_rad,
            angle_increment_rad,
            beam_directions,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &LidarConfig {
        &self.config
    }

    /// The mount pose, `robot_from_sensor`.
    pub fn robot_from_sensor(&self) -> Pose2 {
        self.robot_from_sensor
    }

    /// Angle of beam 0 in the sensor frame \[rad\].
    pub fn angle_min_rad(&self) -> f64 {
        self.angle_min_rad
    }

    /// Angle from one beam to the next \[rad\].
    pub fn angle_increment_rad(&self) -> f64 {
        self.angle_increment_rad
    }

    /// Beams per scan.
    pub fn beam_count(&self) -> usize {
        self.beam_directions.len()
    }

    /// True when the lidar scans at the end of step number `step` (1-based).
    pub fn fires_at_step(&self, step: u64) -> bool {
        step.is_multiple_of(u64::from(self.config.period_steps))
    }

    /// Noise-free range of every beam from `world_from_sensor` \[m\]; `f64::INFINITY` where no
    /// wall lies within `max_range_m`.
    pub fn true_ranges(&self, world_from_sensor: &Pose2, world: &World) -> Vec<f64> {
        let origin_m = [world_from_sensor.x, world_from_sensor.y];
        let (s, c) = world_from_sensor.theta.sin_cos();
        self.beam_directions
            .iter()
            .map(|d| {
                let direction = [c * d[0] - s * d[1], s * d[0] + c * d[1]];
                world
                    .cast_ray_along(origin_m, direction, self.config.max_range_m)
                    .map_or(f64::INFINITY, |hit| hit.range_m)
            })
            .collect()
    }

    /// One scan at `stamp_s` from the true robot pose `world_from_robot`: what the robot is
    /// told and what really was. Draws two numbers per beam from `rng` (see the module docs).
    pub fn scan<R: Rng + ?Sized>(
        &self,
        world_from_robot: &Pose2,
        world: &World,
        stamp_s: f64,
        rng: &mut R,
    ) -> (LidarScan, LidarTruth) {
        let world_from_sensor = world_from_robot.compose(&self.robot_from_sensor);
        let true_ranges_m = self.true_ranges(&world_from_sensor, world);
        let ranges_m = true_ranges_m
            .iter()
            .map(|&true_m| {
                let dropped = rng.random::<f64>() < self.config.dropout_probability;
                let noise_m = normal(rng, self.config.range_std_m);
                if true_m.is_finite() && !dropped {
                    (true_m + noise_m).max(0.0) as f32
                } else {
                    f32::INFINITY
                }
            })
            .collect();
        let scan = LidarScan {
            stamp_s,
            angle_min_rad: self.angle_min_rad,
            angle_increment_rad: self.angle_increment_rad,
            ranges_m,
            max_range_m: self.config.max_range_m as f32,
        };
        (scan, LidarTruth { world_from_sensor, ranges_m: true_ranges_m })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(beams: u32, fov_deg: f64) -> LidarConfig {
        LidarConfig {
            beams,
            fov_deg,
            angle_min_deg: None,
            max_range_m: 10.0,
            range_std_m: 0.0,
            dropout_probability: 0.0,
            period_steps: 1,
            robot_from_sensor: MountPose::default(),
        }
    }

    #[test]
    fn beam_angles_follow_the_documented_layout() {
        let full = Lidar::new(&config(360, 360.0)).unwrap();
        assert!((full.angle_min_rad() + std::f64::consts::PI).abs() < 1e-15);
        assert!((full.angle_increment_rad() - 1f64.to_radians()).abs() < 1e-15);
        let partial = Lidar::new(&config(271, 270.0)).unwrap();
        assert!((partial.angle_min_rad() + 135f64.to_radians()).abs() < 1e-15);
        let last = partial.angle_min_rad() + 270.0 * partial.angle_increment_rad();
        assert!((last - 135f64.to_radians()).abs() < 1e-12, "both edges are beams");
        let single = Lidar::new(&LidarConfig { angle_min_deg: Some(30.0), ..config(1, 90.0) }).unwrap();
        assert_eq!((single.beam_count(), single.angle_increment_rad()), (1, 0.0));
        assert!((single.angle_min_rad() - 30f64.to_radians()).abs() < 1e-15);
    }

    #[test]
    fn bad_configs_name_their_field() {
        let field = |c: LidarConfig| match c.validate() {
            Err(ScenarioError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(config(0, 360.0)), "lidar.beams");
        assert_eq!(field(config(MAX_LIDAR_BEAMS + 1, 360.0)), "lidar.beams");
        assert_eq!(field(config(10, 0.0)), "lidar.fov_deg");
        assert_eq!(field(config(10, 361.0)), "lidar.fov_deg");
        assert_eq!(
            field(LidarConfig { angle_min_deg: Some(f64::NAN), ..config(10, 90.0) }),
            "lidar.angle_min_deg"
        );
        assert_eq!(field(LidarConfig { max_range_m: 0.0, ..config(10, 90.0) }), "lidar.max_range_m");
        assert_eq!(
            field(LidarConfig { max_range_m: f64::INFINITY, ..config(10, 90.0) }),
            "lidar.max_range_m"
        );
        assert_eq!(field(LidarConfig { range_std_m: -0.1, ..config(10, 90.0) }), "lidar.range_std_m");
        assert_eq!(field(LidarConfig { range_std_m: 11.0, ..config(10, 90.0) }), "lidar.range_std_m");
        assert_eq!(
            field(LidarConfig { dropout_probability: 1.5, ..config(10, 90.0) }),
            "lidar.dropout_probability"
        );
        assert_eq!(field(LidarConfig { period_steps: 0, ..config(10, 90.0) }), "lidar.period_steps");
        let far = MountPose { x_m: 1e7, ..MountPose::default() };
        assert_eq!(
            field(LidarConfig { robot_from_sensor: far, ..config(10, 90.0) }),
            "lidar.robot_from_sensor"
        );
    }
}
