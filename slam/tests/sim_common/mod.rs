//! The parts of the slam tests' small planar simulator that every filter's tests share: the
//! world and true robot state, the range-bearing scan with misses and Poisson clutter, and
//! landmark placement. Each support module (`ekf_support`, `fastslam_sim`) adds its own motion
//! (`Sim::step_motion`) on top.
//!
//! `slam` must not depend on the `sim` crate, so this stays a deliberately small, independent
//! world whose noise is drawn from the filter's own models.

// Each test binary uses a different subset of these helpers.
#![allow(dead_code)]

use fleetmap_slam::{
    LandmarkId, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl, VelocityMotionModel,
    wrap_angle,
};
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

/// What produced a detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Truth {
    /// The true landmark with this index into `Sim::landmarks`.
    Landmark(usize),
    /// A false detection.
    Clutter,
}

/// Simulation settings.
#[derive(Debug, Clone, Copy)]
pub struct SimConfig {
    /// Noise of the true motion.
    pub motion: VelocityMotionModel,
    /// Noise of the true measurements.
    pub sensor: RangeBearingModel,
    /// Commanded (or nominal) control; how it is executed is up to `Sim::step_motion`.
    pub control: VelocityControl,
    pub dt_s: f64,
    pub max_range_m: f64,
    /// Landmarks are visible within `±half_fov_rad` of straight ahead.
    pub half_fov_rad: f64,
    /// Probability that a visible landmark is detected.
    pub detection_probability: f64,
    /// Mean number of false detections per scan (uniform over the visible sector).
    pub clutter_per_scan: f64,
    /// Report landmark ids (known correspondences) or `None` (anonymous).
    pub known_ids: bool,
}

/// The simulated world and the robot's true state.
pub struct Sim {
    pub config: SimConfig,
    pub landmarks: Vec<Vector2<f64>>,
    pub pose: Pose2,
    pub rng: ChaCha8Rng,
}

/// A zero-mean normal sample with standard deviation `std` (0 draws nothing).
pub fn gauss(rng: &mut ChaCha8Rng, std: f64) -> f64 {
    if std == 0.0 { 0.0 } else { Normal::new(0.0, std).unwrap().sample(rng) }
}

impl Sim {
    pub fn new(config: SimConfig, landmarks: Vec<Vector2<f64>>, start: Pose2, seed: u64) -> Self {
        Self { config, landmarks, pose: start, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// One scan from the true pose: each visible landmark with `detection_probability`, plus
    /// clutter, shuffled so that input order carries no information.
    pub fn scan(&mut self) -> Vec<(Observation, Truth)> {
        let sensor = self.config.sensor;
        let mut out = Vec::new();
        for (j, m) in self.landmarks.iter().enumerate() {
            let z = sensor.predict(&self.pose, m);
            if z.range_m > self.config.max_range_m || z.bearing_rad.abs() > self.config.half_fov_rad {
                continue;
            }
            if self.rng.random::<f64>() >= self.config.detection_probability {
                continue;
            }
            let z = RangeBearing {
                range_m: (z.range_m + gauss(&mut self.rng, sensor.range_std_m)).max(0.0),
                bearing_rad: wrap_angle(z.bearing_rad + gauss(&mut self.rng, sensor.bearing_std_rad)),
            };
            let id = self.config.known_ids.then_some(j as LandmarkId);
            out.push((Observation { z, id }, Truth::Landmark(j)));
        }
        if self.config.clutter_per_scan > 0.0 {
            let count = Poisson::new(self.config.clutter_per_scan).unwrap().sample(&mut self.rng) as usize;
            for _ in 0..count {
                // Uniform over the visible sector (density ∝ r).
                let r = self.config.max_range_m * self.rng.random::<f64>().sqrt();
                let b = self.rng.random_range(-self.config.half_fov_rad..=self.config.half_fov_rad);
                out.push((
                    Observation { z: RangeBearing { range_m: r, bearing_rad: b }, id: None },
                    Truth::Clutter,
                ));
            }
        }
        for i in (1..out.len()).rev() {
            let k = self.rng.random_range(0..=i);
            out.swap(i, k);
        }
        out
    }
}

/// `n` landmarks uniformly in the annulus `r_min..r_max` around the origin, pairwise at least
/// `min_separation_m` apart (rejection sampling).
pub fn scatter_landmarks(
    rng: &mut ChaCha8Rng,
    n: usize,
    r_min: f64,
    r_max: f64,
    min_separation_m: f64,
) -> Vec<Vector2<f64>> {
    let mut out: Vec<Vector2<f64>> = Vec::new();
    let mut tries = 0;
    while out.len() < n {
        tries += 1;
        assert!(tries < 100_000, "cannot place {n} landmarks {min_separation_m} m apart");
        let r = rng.random_range(r_min..r_max);
        let a = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        let p = Vector2::new(r * a.cos(), r * a.sin());
        if out.iter().all(|q| (q - p).norm() >= min_separation_m) {
            out.push(p);
        }
    }
    out
}
