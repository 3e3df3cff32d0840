//! Test support for the EKF-SLAM tests: the shared small simulator (`sim_common`) driven by a
//! fixed noisy control, and χ² quantiles for consistency bands.
//!
//! The `sim` crate is developed separately and `slam` must not depend on it, so this is a
//! deliberately small, independent world: one robot driving a fixed control among point
//! landmarks, a range-bearing sensor with range limit, and optional Poisson clutter.

// Each test binary uses a different subset of these helpers.
#![allow(dead_code, unused_imports)]

#[path = "../sim_common/mod.rs"]
mod sim_common;
pub use sim_common::{Sim, SimConfig, Truth, gauss, scatter_landmarks};

use fleetmap_slam::{Pose2, VelocityControl};
use nalgebra::{DMatrix, DVector};

impl Sim {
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
