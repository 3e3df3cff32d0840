//! Accuracy metrics shared by tests and evaluation commands: RMSE accumulators and the
//! normalized estimation error squared (NEES, Bar-Shalom et al., *Estimation with
//! Applications to Tracking and Navigation*, §5.4).

use crate::geometry::{Pose2, wrap_angle};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// Running root-mean-square of vector error norms.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rmse {
    sum_sq: f64,
    count: u64,
}

impl Rmse {
    /// Adds one squared error norm.
    pub fn add_squared(&mut self, error_sq: f64) {
        self.sum_sq += error_sq;
        self.count += 1;
    }

    /// Adds one error vector's norm.
    pub fn add(&mut self, error: f64) {
        self.add_squared(error * error);
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The RMSE, or `None` without samples.
    pub fn value(&self) -> Option<f64> {
        (self.count > 0).then(|| (self.sum_sq / self.count as f64).sqrt())
    }
}

/// Running mean.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Mean {
    sum: f64,
    count: u64,
}

impl Mean {
    /// Adds a sample.
    pub fn add(&mut self, x: f64) {
        self.sum += x;
        self.count += 1;
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// The mean, or `None` without samples.
    pub fn value(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }
}

/// Pose error `estimate − truth` as `[dx, dy, dθ]` with dθ wrapped.
pub fn pose_error(estimate: &Pose2, truth: &Pose2) -> Vector3<f64> {
    Vector3::new(estimate.x - truth.x, estimate.y - truth.y, wrap_angle(estimate.theta - truth.theta))
}

/// NEES `eᵀ P⁻¹ e` of a pose estimate (3 dof); `None` if `cov` is not invertible.
pub fn pose_nees(estimate: &Pose2, cov: &Matrix3<f64>, truth: &Pose2) -> Option<f64> {
    let e = pose_error(estimate, truth);
    let chol = cov.cholesky()?;
    Some(e.dot(&chol.solve(&e)))
}

/// NEES of a 2-D point estimate (2 dof); `None` if `cov` is not invertible.
pub fn point_nees(estimate: &Vector2<f64>, cov: &Matrix2<f64>, truth: &Vector2<f64>) -> Option<f64> {
    let e = estimate - truth;
    let chol = cov.cholesky()?;
    Some(e.dot(&chol.solve(&e)))
}

/// Two-sided 95% acceptance interval of the *average* NEES over `runs` independent runs of a
/// `dof`-dimensional state: `χ²_{dof·runs}(0.025, 0.975) / runs` (Bar-Shalom §5.4.2), using the
/// Wilson–Hilferty approximation of χ² quantiles (within 0.5% for dof·runs ≥ 30; the lower
/// tail is coarse for a handful of degrees of freedom).
pub fn nees_band_95(dof: usize, runs: usize) -> (f64, f64) {
    let k = (dof * runs) as f64;
    // z quantiles of the standard normal at 0.025 and 0.975.
    let z = 1.959_963_984_540_054;
    let quantile = |z: f64| {
        let a = 2.0 / (9.0 * k);
        k * (1.0 - a + z * a.sqrt()).powi(3)
    };
    (quantile(-z) / runs as f64, quantile(z) / runs as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rmse_and_mean() {
        let mut r = Rmse::default();
        assert_eq!(r.value(), None);
        r.add(3.0);
        r.add(4.0);
        assert!((r.value().unwrap() - 12.5f64.sqrt()).abs() < 1e-12);
        let mut m = Mean::default();
        m.add(1.0);
        m.add(2.0);
        assert_eq!(m.value(), Some(1.5));
    }

    #[test]
    fn nees_of_unit_error_is_one_over_variance() {
        let cov = Matrix3::from_diagonal(&Vector3::new(4.0, 1.0, 1.0));
        let nees = pose_nees(&Pose2::new(2.0, 0.0, 0.0), &cov, &Pose2::identity()).unwrap();
        assert!((nees - 1.0).abs() < 1e-12);
        assert!(pose_nees(&Pose2::identity(), &Matrix3::zeros(), &Pose2::identity()).is_none());
    }

    #[test]
    fn nees_band_matches_chi2_tables() {
        // χ²_3(0.025) = 0.2158, χ²_3(0.975) = 9.348; χ²_150(.025, .975) = 117.98, 185.80.
        let (lo, hi) = nees_band_95(3, 50);
        assert!((lo - 117.98 / 50.0).abs() < 0.02, "{lo}");
        assert!((hi - 185.80 / 50.0).abs() < 0.02, "{hi}");
        // χ²_30(.025, .975) = 16.791, 46.979.
        let (lo, hi) = nees_band_95(3, 10);
        assert!((lo * 10.0 - 16.791).abs() < 0.08 && (hi * 10.0 - 46.979).abs() < 0.2, "{lo} {hi}");
    }
}
