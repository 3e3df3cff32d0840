//! Sampling from, and evaluating, the odometry motion model `p(x_t | x_{t−1}, u_t)` for the
//! particle filters ([`GridSlam`](super::GridSlam), [`Mcl`](crate::mcl::Mcl)).
//!
//! The odometry increment arrives as an SE(2) delta in the robot frame, `prev_from_current`,
//! and is decomposed into rotation–translation–rotation ([`OdometryControl::from_poses`]).
//! Sampling follows Probabilistic Robotics Table 5.6 (`sample_motion_model_odometry`): each of
//! `rot1, trans, rot2` is perturbed by a zero-mean Gaussian of the variance
//! [`OdometryMotionModel::control_covariance`] gives, then the model's additive pose noise
//! (`pose_std`, which keeps the density full rank) is added. The density used by the improved
//! proposal is the linearized one, `N(x; g(u, x_{t−1}), R)` with
//! `R = V M Vᵀ + diag(pose_std²)` ([`OdometryMotionModel::process_covariance`]), as in
//! Grisetti et al. 2007 §IV, where the motion term only needs to be evaluated in the small
//! region around the scan-match optimum.

use crate::geometry::{Pose2, wrap_angle};
use crate::motion::{OdometryControl, OdometryMotionModel};
use nalgebra::{Matrix3, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

/// The control of an odometry delta `prev_from_current` (robot frame).
pub fn control_of_delta(odometry_delta: &Pose2) -> OdometryControl {
    OdometryControl::from_poses(&Pose2::identity(), odometry_delta)
}

/// One draw of `x_t ~ p(x_t | x_{t−1}, u_t)` (Probabilistic Robotics Table 5.6, plus the
/// model's additive pose noise).
pub fn sample_odometry_motion(
    model: &OdometryMotionModel,
    pose: &Pose2,
    control: &OdometryControl,
    rng: &mut impl Rng,
) -> Pose2 {
    let var = model.control_covariance(control);
    let mut normal = || -> f64 { StandardNormal.sample(rng) };
    let noisy = OdometryControl {
        rot1_rad: control.rot1_rad + var[(0, 0)].sqrt() * normal(),
        trans_m: control.trans_m + var[(1, 1)].sqrt() * normal(),
        rot2_rad: control.rot2_rad + var[(2, 2)].sqrt() * normal(),
    };
    let moved = model.predict(pose, &noisy);
    let [sx, sy, st] = model.pose_std;
    Pose2::new(moved.x + sx * normal(), moved.y + sy * normal(), moved.theta + st * normal())
}

/// A Gaussian over poses in `(x, y, θ)` with θ differences wrapped, for evaluating densities.
#[derive(Debug, Clone, Copy)]
pub struct PoseGaussian {
    mean: Pose2,
    information: Matrix3<f64>,
    log_normalizer: f64,
}

impl PoseGaussian {
    /// `N(mean, covariance)`; `None` unless `covariance` is positive definite.
    pub fn new(mean: Pose2, covariance: &Matrix3<f64>) -> Option<Self> {
        let cholesky = covariance.cholesky()?;
        let log_det: f64 = cholesky.l().diagonal().iter().map(|d| 2.0 * d.ln()).sum();
        let information = cholesky.inverse();
        let log_normalizer = -0.5 * (3.0 * (2.0 * std::f64::consts::PI).ln() + log_det);
        Some(Self { mean, information, log_normalizer })
    }

    /// The linearized odometry motion density `N(g(u, x_{t−1}), R)` (module docs).
    pub fn odometry_motion(
        model: &OdometryMotionModel,
        pose: &Pose2,
        control: &OdometryControl,
    ) -> Option<Self> {
        Self::new(model.predict(pose, control), &model.process_covariance(pose, control))
    }

    /// `ln N(x; mean, Σ)`.
    pub fn log_density(&self, x: &Pose2) -> f64 {
        let d = Vector3::new(x.x - self.mean.x, x.y - self.mean.y, wrap_angle(x.theta - self.mean.theta));
        self.log_normalizer - 0.5 * (d.transpose() * self.information * d)[(0, 0)]
    }
}

/// One draw from `N(mean, covariance)` over poses; `None` unless `covariance` is positive
/// definite.
pub fn sample_pose_gaussian(mean: &Pose2, covariance: &Matrix3<f64>, rng: &mut impl Rng) -> Option<Pose2> {
    let l = covariance.cholesky()?.l();
    let z = Vector3::from_fn(|_, _| StandardNormal.sample(rng));
    let d = l * z;
    Some(Pose2::new(mean.x + d[0], mean.y + d[1], mean.theta + d[2]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn samples_match_the_linearized_covariance() {
        let model = OdometryMotionModel { alpha: [0.05, 0.01, 0.05, 0.01], ..Default::default() };
        let pose = Pose2::new(1.0, -2.0, 0.7);
        let u = control_of_delta(&Pose2::new(0.5, 0.1, 0.2));
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 20_000;
        let samples: Vec<_> = (0..n).map(|_| sample_odometry_motion(&model, &pose, &u, &mut rng)).collect();
        let mean = model.predict(&pose, &u);
        let mut cov = Matrix3::zeros();
        for s in &samples {
            let d = Vector3::new(s.x - mean.x, s.y - mean.y, wrap_angle(s.theta - mean.theta));
            cov += d * d.transpose() / n as f64;
        }
        let expected = model.process_covariance(&pose, &u);
        // The sample variance of n Gaussian draws has relative std √(2/n) ≈ 1 %; the
        // linearization error of a 0.5 m step with ~0.1 rad noise is of order σ_θ² ≈ 1 %
        // as well; 10 % covers both by far.
        for i in 0..3 {
            let rel = (cov[(i, i)] - expected[(i, i)]).abs() / expected[(i, i)];
            assert!(rel < 0.1, "axis {i}: sample {} vs linearized {}", cov[(i, i)], expected[(i, i)]);
        }
        let g = PoseGaussian::odometry_motion(&model, &pose, &u).unwrap();
        assert!(g.log_density(&mean) > g.log_density(&samples[0]));
    }
}
