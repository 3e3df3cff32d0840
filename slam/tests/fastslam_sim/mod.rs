//! Test support for the FastSLAM tests: the shared small simulator (`sim_common`) with a
//! robot steering around a 10 m circle (a loop with closures) among point
//! landmarks, a range-bearing sensor with range limit, field of view, misses and Poisson
//! clutter. The motion noise is drawn from a [`VelocityMotionModel`] — the filter's own unless
//! a test says otherwise — and the measurement noise from a [`RangeBearingModel`].

// Each test binary uses a different subset of these helpers.
#![allow(dead_code, unused_imports)]

#[path = "../sim_common/mod.rs"]
mod sim_common;
pub use sim_common::{Sim, SimConfig, Truth, gauss, scatter_landmarks};

use fleetmap_slam::{
    Estimator, Observation, Pose2, RangeBearingModel, VelocityControl, VelocityMotionModel, wrap_angle,
};
use nalgebra::Vector2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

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

impl Sim {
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
