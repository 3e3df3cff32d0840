//! One particle and the Gaussian algebra of its update: the 2×2 landmark EKF (FastSLAM 1.0
//! and 2.0), the sequential Gaussian pose proposal of FastSLAM 2.0, and Gaussian sampling.
//!
//! Notation (Montemerlo, Thrun, Koller, Wegbreit, "FastSLAM 2.0: An improved particle
//! filtering algorithm for simultaneous localization and mapping that provably converges",
//! IJCAI 2003, §3; Probabilistic Robotics Tables 13.1–13.3): `x` robot pose, `μ_m`, `Σ_m` a
//! landmark's Gaussian, `Q` the measurement noise, `h` the range-bearing model with Jacobians
//! `H_x = ∂h/∂x`, `H_m = ∂h/∂m`, and `Q_j = H_m Σ_m H_mᵀ + Q` the measurement covariance of
//! landmark `j` given the pose.

use super::tree::{Landmark, Root};
use crate::estimator::RangeBearing;
use crate::geometry::{Pose2, wrap_angle};
use crate::measurement::RangeBearingModel;
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector2, Vector3};
use rand::Rng;
use rand_distr::StandardNormal;

/// `ln 2π`.
const LN_2PI: f64 = 1.837_877_066_409_345_5;

/// One hypothesis of the robot's current pose and its map.
#[derive(Debug)]
pub(crate) struct Particle {
    /// FastSLAM 1.0: a sample of the pose, `map_from_robot`. FastSLAM 2.0: the mean of the
    /// motion prior accumulated since the last update (the pose is sampled in the update, from
    /// the proposal built on this prior and the measurements).
    pub pose: Pose2,
    /// Covariance of that motion prior `[x, y, θ]`; zero when `pose` is a sample.
    pub prior_cov: Matrix3<f64>,
    /// Log of the importance weight, up to a common constant (the maximum is kept at 0).
    pub log_weight: f64,
    /// This particle's version of the landmark tree.
    pub root: Root,
    /// Number of landmarks in `root`.
    pub landmarks: usize,
}

/// A measurement of one landmark linearized at one pose.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Linearized {
    /// Innovation `z − h(x, μ_m)`, bearing wrapped [m, rad].
    pub nu: Vector2<f64>,
    /// `∂h/∂x` at `(x, μ_m)`.
    pub h_x: Matrix2x3<f64>,
    /// `∂h/∂m` at `(x, μ_m)`.
    pub h_m: Matrix2<f64>,
    /// `Q_j = H_m Σ_m H_mᵀ + Q`.
    pub q_j: Matrix2<f64>,
}

/// Linearizes the measurement `z` of `landmark` at `pose`; `None` if the landmark sits on the
/// robot (bearing undefined).
pub(crate) fn linearize(
    sensor: &RangeBearingModel,
    pose: &Pose2,
    landmark: &Landmark,
    z: &RangeBearing,
) -> Option<Linearized> {
    let (h_x, h_m) = sensor.jacobians(pose, &landmark.mean)?;
    let nu = sensor.innovation(z, &sensor.predict(pose, &landmark.mean));
    let q_j = symmetric2(h_m * landmark.cov * h_m.transpose() + sensor.noise());
    Some(Linearized { nu, h_x, h_m, q_j })
}

fn symmetric2(m: Matrix2<f64>) -> Matrix2<f64> {
    0.5 * (m + m.transpose())
}

fn symmetric3(m: Matrix3<f64>) -> Matrix3<f64> {
    0.5 * (m + m.transpose())
}

/// Inverse and log-determinant of a symmetric positive definite 2×2 matrix.
fn inverse_spd2(s: &Matrix2<f64>) -> Option<(Matrix2<f64>, f64)> {
    let det = s[(0, 0)] * s[(1, 1)] - s[(0, 1)] * s[(1, 0)];
    if !(det > 0.0 && s[(0, 0)] > 0.0 && det.is_finite()) {
        return None;
    }
    let inv = Matrix2::new(s[(1, 1)], -s[(0, 1)], -s[(1, 0)], s[(0, 0)]) / det;
    Some((inv, det.ln()))
}

/// `ln N(ν; 0, S)`; `None` if `S` is not positive definite or the value is not finite.
pub(crate) fn log_gaussian2(nu: &Vector2<f64>, s: &Matrix2<f64>) -> Option<f64> {
    log_gaussian2_and_mahalanobis(nu, s).map(|(l, _)| l)
}

/// `(ln N(ν; 0, S), νᵀ S⁻¹ ν)`.
fn log_gaussian2_and_mahalanobis(nu: &Vector2<f64>, s: &Matrix2<f64>) -> Option<(f64, f64)> {
    let (inv, ln_det) = inverse_spd2(s)?;
    let d2 = nu.dot(&(inv * nu));
    let l = -0.5 * d2 - 0.5 * ln_det - LN_2PI;
    l.is_finite().then_some((l, d2))
}

/// The predictive log-likelihood of a measurement when the pose is uncertain with covariance
/// `pose_cov`: `ln N(ν; 0, H_x Σ_x H_xᵀ + Q_j)` — the FastSLAM 2.0 importance weight of
/// Montemerlo et al. 2003 (§3, with `Σ_x = R`), and with `Σ_x = 0` (a sampled pose) the
/// FastSLAM 1.0 weight `ln N(ν; 0, H_m Σ_m H_mᵀ + Q)` (Montemerlo et al. 2002, §3;
/// Probabilistic Robotics Table 13.1).
/// Also returns the squared Mahalanobis distance `νᵀ S⁻¹ ν`.
pub(crate) fn predictive_log_likelihood(lin: &Linearized, pose_cov: &Matrix3<f64>) -> Option<(f64, f64)> {
    log_gaussian2_and_mahalanobis(&lin.nu, &symmetric2(lin.h_x * pose_cov * lin.h_x.transpose() + lin.q_j))
}

/// One step of the FastSLAM 2.0 proposal: conditions the Gaussian pose belief `(μ_x, Σ_x)` on
/// one measurement and returns the measurement's predictive log-likelihood (its factor of the
/// importance weight).
///
/// Montemerlo et al. 2003 (§3, "the proposal distribution") write it in information form,
/// `Σ_x = [H_xᵀ Q_j⁻¹ H_x + R⁻¹]⁻¹`, `μ_x = Σ_x H_xᵀ Q_j⁻¹ (z − ẑ) + x̂`. This is its Kalman
/// (covariance) form, equal by the matrix inversion lemma — `K = Σ_x H_xᵀ S⁻¹` with
/// `S = H_x Σ_x H_xᵀ + Q_j`, `μ_x ← μ_x + K ν`, `Σ_x ← (I − K H_x) Σ_x (I − K H_x)ᵀ + K Q_j Kᵀ`
/// (Joseph form, which stays symmetric positive semidefinite under rounding) — but needs no
/// inverse of `Σ_x`, so a zero or singular motion prior (no motion since the last update) is
/// fine. Applied once per matched observation, each linearized at the current `μ_x`, it is the
/// sequential treatment of several observations of one scan; the weight factors
/// `N(z_j; ẑ_j, H_x Σ_x H_xᵀ + Q_j)` with the *current* `Σ_x` multiply (chain rule) to the
/// marginal likelihood of the whole scan under the linearized model — for one observation
/// exactly Montemerlo's `N(z; ẑ, H_x R H_xᵀ + H_m Σ_m H_mᵀ + Q)`.
pub(crate) fn refine_proposal(
    mean: &mut Vector3<f64>,
    cov: &mut Matrix3<f64>,
    lin: &Linearized,
) -> Option<f64> {
    let s = symmetric2(lin.h_x * *cov * lin.h_x.transpose() + lin.q_j);
    let (s_inv, ln_det) = inverse_spd2(&s)?;
    let log_l = -0.5 * lin.nu.dot(&(s_inv * lin.nu)) - 0.5 * ln_det - LN_2PI;
    let k = *cov * lin.h_x.transpose() * s_inv;
    let mut new_mean = *mean + k * lin.nu;
    new_mean[2] = wrap_angle(new_mean[2]);
    let a = Matrix3::identity() - k * lin.h_x;
    let new_cov = symmetric3(a * *cov * a.transpose() + k * lin.q_j * k.transpose());
    if !(log_l.is_finite() && new_mean.iter().chain(new_cov.iter()).all(|v| v.is_finite())) {
        return None;
    }
    *mean = new_mean;
    *cov = new_cov;
    Some(log_l)
}

/// The landmark EKF update at a known (sampled) pose: `S = H_m Σ_m H_mᵀ + Q`,
/// `K = Σ_m H_mᵀ S⁻¹`, `μ_m ← μ_m + K ν`, `Σ_m ← (I − K H_m) Σ_m (I − K H_m)ᵀ + K Q Kᵀ`
/// (Montemerlo et al. 2002, §3; Probabilistic Robotics Table 13.1; here in the Joseph form).
/// `lin` must be linearized at that pose. The existence counter is untouched.
pub(crate) fn update_landmark(landmark: &Landmark, lin: &Linearized, q: &Matrix2<f64>) -> Option<Landmark> {
    let (s_inv, _) = inverse_spd2(&lin.q_j)?;
    let k = landmark.cov * lin.h_m.transpose() * s_inv;
    let a = Matrix2::identity() - k * lin.h_m;
    let updated = Landmark {
        mean: landmark.mean + k * lin.nu,
        cov: symmetric2(a * landmark.cov * a.transpose() + k * q * k.transpose()),
        existence: landmark.existence,
    };
    updated.mean.iter().chain(updated.cov.iter()).all(|v| v.is_finite()).then_some(updated)
}

/// A new landmark from its first measurement at a known pose, by the inverse model:
/// `μ_m = g(x, z)`, `Σ_m = G_z Q G_zᵀ` (Probabilistic Robotics Table 13.1, "feature never seen
/// before", with `G_z = H_m⁻¹`).
pub(crate) fn initialize_landmark(
    sensor: &RangeBearingModel,
    pose: &Pose2,
    z: &RangeBearing,
    existence: i32,
) -> Option<Landmark> {
    let (_, g_z) = sensor.inverse_jacobians(pose, z);
    let lm = Landmark {
        mean: sensor.inverse(pose, z),
        cov: symmetric2(g_z * sensor.noise() * g_z.transpose()),
        existence,
    };
    lm.mean.iter().chain(lm.cov.iter()).all(|v| v.is_finite()).then_some(lm)
}

/// Largest eigenvalue of a symmetric 2×2 matrix.
pub(crate) fn lambda_max2(m: &Matrix2<f64>) -> f64 {
    let half_trace = 0.5 * (m[(0, 0)] + m[(1, 1)]);
    let half_diff = 0.5 * (m[(0, 0)] - m[(1, 1)]);
    half_trace + half_diff.hypot(0.5 * (m[(0, 1)] + m[(1, 0)]))
}

/// A factor `L` with `L Lᵀ = C` of a symmetric positive semidefinite 3×3 matrix: Cholesky, or
/// for a singular `C` (e.g. no heading noise) `V √Λ` from its eigen-decomposition with
/// rounding-negative eigenvalues clamped to 0.
pub(crate) fn psd_factor3(c: &Matrix3<f64>) -> Matrix3<f64> {
    if let Some(chol) = c.cholesky() {
        return chol.l();
    }
    let eig = c.symmetric_eigen();
    let sqrt = eig.eigenvalues.map(|l| l.max(0.0).sqrt());
    eig.eigenvectors * Matrix3::from_diagonal(&sqrt)
}

/// A draw of `N(0, I₃)`.
pub(crate) fn standard_normal3<R: Rng + ?Sized>(rng: &mut R) -> Vector3<f64> {
    Vector3::new(rng.sample(StandardNormal), rng.sample(StandardNormal), rng.sample(StandardNormal))
}

/// A draw of `N(mean, cov)` (`cov` positive semidefinite); exactly `mean` when `cov` is zero,
/// without consuming random numbers.
pub(crate) fn sample_gaussian3<R: Rng + ?Sized>(
    rng: &mut R,
    mean: &Vector3<f64>,
    cov: &Matrix3<f64>,
) -> Vector3<f64> {
    if cov.iter().all(|&v| v == 0.0) {
        return *mean;
    }
    mean + psd_factor3(cov) * standard_normal3(rng)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numdiff::assert_jacobian_close;

    fn setup() -> (RangeBearingModel, Pose2, Landmark, RangeBearing) {
        let sensor = RangeBearingModel { range_std_m: 0.05, bearing_std_rad: 0.01 };
        let pose = Pose2::new(1.0, 2.0, 0.3);
        let lm =
            Landmark { mean: Vector2::new(4.0, 3.0), cov: Matrix2::new(0.2, 0.05, 0.05, 0.1), existence: 1 };
        let z = RangeBearing { range_m: 3.3, bearing_rad: 0.05 };
        (sensor, pose, lm, z)
    }

    /// The Kalman-form proposal equals Montemerlo's information form.
    #[test]
    fn proposal_matches_information_form() {
        let (sensor, pose, lm, z) = setup();
        let lin = linearize(&sensor, &pose, &lm, &z).unwrap();
        let r = Matrix3::new(0.04, 0.01, 0.0, 0.01, 0.09, 0.002, 0.0, 0.002, 0.01);
        let mut mean = pose.to_vector();
        let mut cov = r;
        refine_proposal(&mut mean, &mut cov, &lin).unwrap();
        let q_inv = lin.q_j.try_inverse().unwrap();
        let info_cov =
            (lin.h_x.transpose() * q_inv * lin.h_x + r.try_inverse().unwrap()).try_inverse().unwrap();
        let info_mean = info_cov * lin.h_x.transpose() * q_inv * lin.nu + pose.to_vector();
        assert_jacobian_close(&cov, &info_cov, 1e-12, "Σ_x");
        assert!((mean - info_mean).norm() < 1e-12);
        // A zero prior leaves the pose alone and gives the FastSLAM 1.0 weight.
        let (mut m0, mut c0) = (pose.to_vector(), Matrix3::zeros());
        let l0 = refine_proposal(&mut m0, &mut c0, &lin).unwrap();
        assert_eq!(m0, pose.to_vector());
        assert!((l0 - log_gaussian2(&lin.nu, &lin.q_j).unwrap()).abs() < 1e-12);
    }

    /// The Joseph-form landmark update equals the information-form posterior.
    #[test]
    fn landmark_update_matches_information_form() {
        let (sensor, pose, lm, z) = setup();
        let lin = linearize(&sensor, &pose, &lm, &z).unwrap();
        let q = sensor.noise();
        let up = update_landmark(&lm, &lin, &q).unwrap();
        let info = lm.cov.try_inverse().unwrap() + lin.h_m.transpose() * q.try_inverse().unwrap() * lin.h_m;
        let want = info.try_inverse().unwrap();
        assert_jacobian_close(&up.cov, &want, 1e-12, "Σ_m");
        let want_mean = lm.mean + want * lin.h_m.transpose() * q.try_inverse().unwrap() * lin.nu;
        assert!((up.mean - want_mean).norm() < 1e-12);
    }

    #[test]
    fn log_gaussian_matches_closed_form() {
        let s = Matrix2::new(4.0, 0.0, 0.0, 1.0);
        let l = log_gaussian2(&Vector2::new(2.0, 0.0), &s).unwrap();
        assert!((l - (-0.5 - 0.5 * 4f64.ln() - LN_2PI)).abs() < 1e-14);
        assert!(log_gaussian2(&Vector2::zeros(), &Matrix2::zeros()).is_none());
        assert!((LN_2PI - (2.0 * std::f64::consts::PI).ln()).abs() < 1e-15);
    }

    #[test]
    fn psd_factor_handles_singular_covariances() {
        let c = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0);
        let l = psd_factor3(&c);
        assert!((l * l.transpose() - c).abs().max() < 1e-12);
    }
}
