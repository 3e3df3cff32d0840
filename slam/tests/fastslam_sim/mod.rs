//! Test support for the FastSLAM tests: a small seeded planar simulator.
//!
//! `slam` must not depend on the `sim` crate, so this is a deliberately small, independent
//! world: one robot steering around a 10 m circle (a loop with closures) among point
//! landmarks, a range-bearing sensor with range limit, field of view, misses and Poisson
//! clutter. The motion noise is drawn from a [`VelocityMotionModel`] — the filter's own unless
//! a test says otherwise — and the measurement noise from a [`RangeBearingModel`].

// Each test binary uses a different subset of these helpers.
#![allow(dead_code)]

use fleetmap_slam::{
    Estimator, LandmarkId, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl,
    VelocityMotionModel, wrap_angle,
};
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

/// What produced a detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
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
    /// Nominal control: its speed is driven, its turn rate is the circle's (the robot
    /// steers to stay on the circle, see [`Sim::step_motion`]).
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

impl SimConfig {
    /// A 10 m radius circle at 1 m/s (one lap ≈ 628 steps of 0.1 s), 8 m range, ±90° view,
    /// every landmark detected, no clutter, known ids, the default models.
    pub fn circle() -> Self {
        Self {
            motion: VelocityMotionModel::default(),
            sensor: RangeBearingModel::default(),
            control: VelocityControl { v_mps: 1.0, omega_radps: 0.1 },
            dt_s: 0.1,
            max_range_m: 8.0,
            half_fov_rad: std::f64::consts::FRAC_PI_2,
            detection_probability: 1.0,
            clutter_per_scan: 0.0,
            known_ids: true,
        }
    }
}

/// Start pose of the circle: its bottom, heading +x (centre at the origin).
pub const START: Pose2 = Pose2 { x: 0.0, y: -10.0, theta: 0.0 };

/// The simulated world and the robot's true state.
pub struct Sim {
    pub config: SimConfig,
    pub landmarks: Vec<Vector2<f64>>,
    pub pose: Pose2,
    rng: ChaCha8Rng,
}

pub fn gauss(rng: &mut ChaCha8Rng, std: f64) -> f64 {
    if std == 0.0 { 0.0 } else { Normal::new(0.0, std).unwrap().sample(rng) }
}

impl Sim {
    pub fn new(config: SimConfig, landmarks: Vec<Vector2<f64>>, start: Pose2, seed: u64) -> Self {
        Self { config, landmarks, pose: start, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// Moves the true robot one step and returns the odometry the filter is given.
    ///
    /// The robot steers itself onto the 10 m circle around the origin (a feedback controller
    /// on the *true* pose, so that even large motion noise cannot carry it out of the landmark
    /// field): it executes `u_true = (v, v/10 + k_r (r − 10) − k_θ e_θ)` and moves by
    /// `x' = g(x, u_true) + η`, `η ~ N(0, diag(q²)Δt)`. Its odometry reports
    /// `u = u_true + ε`, `ε ~ N(0, M(u_true))` (diagonal): exactly the filter's model
    /// `x' = g(x, u + ε) + η` up to the sign of ε (symmetric) and `M(u)` vs `M(u_true)`.
    pub fn step_motion(&mut self) -> (VelocityControl, f64) {
        let dt = self.config.dt_s;
        let v = self.config.control.v_mps;
        let p = self.pose;
        let r = p.x.hypot(p.y);
        let heading_error = wrap_angle(p.theta - (p.y.atan2(p.x) + std::f64::consts::FRAC_PI_2));
        let u_true =
            VelocityControl { v_mps: v, omega_radps: v / 10.0 + 0.3 * (r - 10.0) - 1.0 * heading_error };
        let next = self.config.motion.predict(&p, &u_true, dt);
        let q = self.config.motion.pose_std_per_sqrt_s;
        self.pose = Pose2::new(
            next.x + gauss(&mut self.rng, q[0] * dt.sqrt()),
            next.y + gauss(&mut self.rng, q[1] * dt.sqrt()),
            next.theta + gauss(&mut self.rng, q[2] * dt.sqrt()),
        );
        let m = self.config.motion.control_covariance(&u_true);
        let odometry = VelocityControl {
            v_mps: u_true.v_mps + gauss(&mut self.rng, m[(0, 0)].sqrt()),
            omega_radps: u_true.omega_radps + gauss(&mut self.rng, m[(1, 1)].sqrt()),
        };
        (odometry, dt)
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

/// Drives `filter` through `steps` steps of `sim` (predict, then update with one scan) and
/// calls `each(step, filter, sim)` after every update.
pub fn run<E: Estimator>(filter: &mut E, sim: &mut Sim, steps: usize, mut each: impl FnMut(usize, &E, &Sim)) {
    for step in 0..steps {
        let (u, dt) = sim.step_motion();
        filter.predict(&u, dt).unwrap();
        let scan: Vec<Observation> = sim.scan().into_iter().map(|(o, _)| o).collect();
        filter.update(&scan).unwrap();
        each(step, filter, sim);
    }
}

/// `n` landmarks spread evenly along the 10 m circle the robot drives, alternating inside
/// (`10 − offset_m`) and outside (`10 + offset_m`) it, each jittered by up to `jitter_m` in
/// radius and the equivalent in angle, so that every stretch of the loop has landmarks in view.
pub fn ring_landmarks(rng: &mut ChaCha8Rng, n: usize, offset_m: f64, jitter_m: f64) -> Vec<Vector2<f64>> {
    (0..n)
        .map(|k| {
            let side = if k % 2 == 0 { -1.0 } else { 1.0 };
            let r = 10.0 + side * offset_m + rng.random_range(-jitter_m..=jitter_m);
            let a =
                std::f64::consts::TAU * k as f64 / n as f64 + rng.random_range(-jitter_m..=jitter_m) / 10.0;
            Vector2::new(r * a.cos(), r * a.sin())
        })
        .collect()
}
