//! Test support for the EKF-SLAM tests: a tiny planar simulator whose noise is drawn from
//! the very models the filter assumes, and χ² quantiles for consistency bands.
//!
//! The `sim` crate is developed separately and `slam` must not depend on it, so this is a
//! deliberately small, independent world: one robot driving a fixed control among point
//! landmarks, a range-bearing sensor with range limit, and optional Poisson clutter.

// Each test binary uses a different subset of these helpers.
#![allow(dead_code)]

use fleetmap_slam::{
    LandmarkId, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl, VelocityMotionModel,
    wrap_angle,
};
use nalgebra::{DMatrix, DVector, Vector2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

/// What produced a detection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Truth {
    /// True landmark with this index into `World::landmarks`.
    Landmark(usize),
    /// A false detection.
    Clutter,
}

/// Simulation settings.
#[derive(Debug, Clone)]
pub struct SimConfig {
    pub motion: VelocityMotionModel,
    pub sensor: RangeBearingModel,
    /// Commanded control, held every step.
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
    rng: ChaCha8Rng,
}

impl Sim {
    pub fn new(config: SimConfig, landmarks: Vec<Vector2<f64>>, start: Pose2, seed: u64) -> Self {
        Self { config, landmarks, pose: start, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// Moves the true robot by the commanded control with noise drawn from the filter's own
    /// model: `u_true = u + ε`, `ε ~ N(0, M(u))`; `x' = g(x, u_true) + η`,
    /// `η ~ N(0, diag(q²)Δt)`. Returns the (noise-free) command the filter is given.
    pub fn step_motion(&mut self) -> (VelocityControl, f64) {
        let u = self.config.control;
        let dt = self.config.dt_s;
        let m = self.config.motion.control_covariance(&u);
        let noisy = VelocityControl {
            v_mps: u.v_mps + gauss(&mut self.rng, m[(0, 0)].sqrt()),
            omega_radps: u.omega_radps + gauss(&mut self.rng, m[(1, 1)].sqrt()),
        };
        assert_eq!(m[(0, 1)], 0.0, "the simulator assumes a diagonal control covariance");
        let p = self.config.motion.predict(&self.pose, &noisy, dt);
        let q = self.config.motion.pose_std_per_sqrt_s;
        self.pose = Pose2::new(
            p.x + gauss(&mut self.rng, q[0] * dt.sqrt()),
            p.y + gauss(&mut self.rng, q[1] * dt.sqrt()),
            p.theta + gauss(&mut self.rng, q[2] * dt.sqrt()),
        );
        (u, dt)
    }

    /// One scan from the true pose: every visible landmark with probability
    /// `detection_probability`, plus clutter, shuffled so that input order carries no
    /// information.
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
        // Fisher–Yates.
        for i in (1..out.len()).rev() {
            let k = self.rng.random_range(0..=i);
            out.swap(i, k);
        }
        out
    }
}

pub fn gauss(rng: &mut ChaCha8Rng, std: f64) -> f64 {
    if std == 0.0 { 0.0 } else { Normal::new(0.0, std).unwrap().sample(rng) }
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

/// `eᵀ P⁻¹ e` via Cholesky (panics if `P` is not positive definite: a consistency test must
/// not silently skip a degenerate covariance).
pub fn nees(error: &DVector<f64>, cov: &DMatrix<f64>) -> f64 {
    let chol = cov.clone().cholesky().expect("covariance must be positive definite");
    error.dot(&chol.solve(error))
}

/// `ln Γ(x)` for `x > 0` (Lanczos, g = 7, n = 9; relative error ~1e-15).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection.
        (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x)
    } else {
        let x = x - 1.0;
        let t = x + 7.5;
        let mut a = C[0];
        for (i, c) in C.iter().enumerate().skip(1) {
            a += c / (x + i as f64);
        }
        0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
    }
}

/// Regularized lower incomplete gamma `P(a, x)` (series for `x < a + 1`, continued fraction
/// otherwise; Numerical Recipes §6.2).
fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let ln_front = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        let (mut sum, mut term, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        sum * ln_front.exp()
    } else {
        // Lentz's method for the continued fraction of Q(a, x).
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        1.0 - ln_front.exp() * h
    }
}

/// CDF of the χ² distribution with `dof` degrees of freedom.
pub fn chi2_cdf(x: f64, dof: f64) -> f64 {
    gamma_p(0.5 * dof, 0.5 * x)
}

/// Quantile of the χ² distribution (bisection on the CDF, to ~1e-12 relative).
pub fn chi2_quantile(p: f64, dof: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0);
    let (mut lo, mut hi) = (0.0, dof.max(1.0));
    while chi2_cdf(hi, dof) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi2_cdf(mid, dof) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}
