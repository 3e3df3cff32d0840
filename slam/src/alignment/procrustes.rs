//! The rigid transform `a_from_b` between matched points with per-point covariances, and
//! its covariance.
//!
//! Model: for matched pairs `k`, `a_k = R(θ) b_k + t + noise`, where `a_k ~ N(·, Σ_a,k)` and
//! `b_k ~ N(·, Σ_b,k)` are independent. The residual `r_k = a_k − R b_k − t` then has
//! covariance `S_k = Σ_a,k + R Σ_b,k Rᵀ`, and the maximum-likelihood transform minimizes
//! `Σ_k r_kᵀ S_k⁻¹ r_k`.
//!
//! 1. **Initial value, closed form**: weighted Procrustes with scalar weights
//!    `w_k = 2 / tr(Σ_a,k + Σ_b,k)` (the isotropic approximation of `S_k⁻¹`): with weighted
//!    centroids `ā, b̄` and centred points `a'`, `b'`,
//!    `θ = atan2(Σ w (b'ₓ a'ᵧ − b'ᵧ a'ₓ), Σ w (b'ₓ a'ₓ + b'ᵧ a'ᵧ))`, `t = ā − R b̄`
//!    (the 2-D case of Umeyama, "Least-squares estimation of transformation parameters between
//!    two point patterns", IEEE PAMI 1991, without scale).
//! 2. **Gauss–Newton** on the Mahalanobis residuals with the full, anisotropic `S_k`
//!    (re-evaluated at each iterate's `θ`): `J_k = ∂r_k/∂[t, θ] = [−I₂, −R′ b_k]`,
//!    `R′ = dR/dθ`; `δ = −(Σ J_kᵀ S_k⁻¹ J_k)⁻¹ Σ J_kᵀ S_k⁻¹ r_k`.
//! 3. **Covariance**: the inverse Fisher information at the solution,
//!    `Σ_T = (Σ_k J_kᵀ S_k⁻¹ J_k)⁻¹` — the Cramér–Rao bound that the weighted least-squares
//!    estimate attains to first order (Gauss–Markov). It is checked against the delta method
//!    (finite-difference Jacobian of the whole estimator) and Monte Carlo in the tests.

use crate::geometry::Pose2;
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Vector2, Vector3};

/// One matched pair: a point of frame `a`, the same point seen in frame `b`, and their
/// covariances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointPair {
    /// The point in frame `a` \[m\].
    pub in_a: Vector2<f64>,
    /// Its covariance \[m²\].
    pub cov_a: Matrix2<f64>,
    /// The point in frame `b` \[m\].
    pub in_b: Vector2<f64>,
    /// Its covariance \[m²\], in frame `b`.
    pub cov_b: Matrix2<f64>,
}

/// A fitted transform.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidFit {
    /// The transform mapping `b` points onto `a` points.
    pub a_from_b: Pose2,
    /// Its covariance over `[x, y, θ]`.
    pub covariance: Matrix3<f64>,
    /// `Σ_k r_kᵀ S_k⁻¹ r_k` at the solution (χ² with `2n − 3` dof when the model holds).
    pub cost: f64,
}

/// Most Gauss–Newton iterations; from the closed-form start it converges in 2–4.
const MAX_ITERATIONS: usize = 20;

/// Closed-form weighted Procrustes (step 1 above), or `None` for fewer than two pairs or
/// non-positive total weight.
pub fn weighted_procrustes(pairs: &[PointPair], weights: &[f64]) -> Option<Pose2> {
    if pairs.len() < 2 || weights.len() != pairs.len() {
        return None;
    }
    let total: f64 = weights.iter().sum();
    if !(total > 0.0 && total.is_finite()) {
        return None;
    }
    let mut a_bar = Vector2::zeros();
    let mut b_bar = Vector2::zeros();
    for (p, w) in pairs.iter().zip(weights) {
        a_bar += p.in_a * *w;
        b_bar += p.in_b * *w;
    }
    a_bar /= total;
    b_bar /= total;
    let (mut sin_sum, mut cos_sum) = (0.0, 0.0);
    for (p, w) in pairs.iter().zip(weights) {
        let a = p.in_a - a_bar;
        let b = p.in_b - b_bar;
        sin_sum += w * (b.x * a.y - b.y * a.x);
        cos_sum += w * (b.x * a.x + b.y * a.y);
    }
    let theta = sin_cos_angle(sin_sum, cos_sum)?;
    let (s, c) = theta.sin_cos();
    let t = a_bar - Vector2::new(c * b_bar.x - s * b_bar.y, s * b_bar.x + c * b_bar.y);
    Some(Pose2::new(t.x, t.y, theta))
}

fn sin_cos_angle(sin_sum: f64, cos_sum: f64) -> Option<f64> {
    // Both zero: every b' is zero (coincident points), so the rotation is undetermined.
    if sin_sum == 0.0 && cos_sum == 0.0 { None } else { Some(sin_sum.atan2(cos_sum)) }
}

/// Residual covariance `S = Σ_a + R Σ_b Rᵀ` of one pair at rotation `θ`.
pub fn residual_covariance(pair: &PointPair, theta: f64) -> Matrix2<f64> {
    let (s, c) = theta.sin_cos();
    let r = Matrix2::new(c, -s, s, c);
    pair.cov_a + r * pair.cov_b * r.transpose()
}

/// `∂(T b)/∂[x, y, θ]` at the point `b`: `[I₂, R′ b]`. The residual's Jacobian is its negative.
pub fn transform_point_jacobian(a_from_b: &Pose2, in_b: &Vector2<f64>) -> Matrix2x3<f64> {
    let (s, c) = a_from_b.theta.sin_cos();
    Matrix2x3::new(1.0, 0.0, -s * in_b.x - c * in_b.y, 0.0, 1.0, c * in_b.x - s * in_b.y)
}

/// Information `Σ J_kᵀ S_k⁻¹ J_k`, gradient `Σ J_kᵀ S_k⁻¹ r_k` and cost at `pose`.
fn normal_equations(pairs: &[PointPair], pose: &Pose2) -> Option<(Matrix3<f64>, Vector3<f64>, f64)> {
    let mut info = Matrix3::zeros();
    let mut grad = Vector3::zeros();
    let mut cost = 0.0;
    for p in pairs {
        let s_inv = residual_covariance(p, pose.theta).try_inverse()?;
        let r = p.in_a - pose.transform_point(&p.in_b);
        let j = -transform_point_jacobian(pose, &p.in_b);
        let jt_w = j.transpose() * s_inv;
        info += jt_w * j;
        grad += jt_w * r;
        cost += (r.transpose() * s_inv * r)[0];
    }
    Some((info, grad, cost))
}

/// Maximum-likelihood `a_from_b` of the pairs with its covariance (steps 1–3 above), or
/// `None` for fewer than two pairs or a degenerate configuration (all `b` points coincident,
/// singular information).
pub fn fit_rigid(pairs: &[PointPair]) -> Option<RigidFit> {
    let weights: Vec<f64> = pairs.iter().map(|p| 2.0 / (p.cov_a + p.cov_b).trace()).collect();
    let mut pose = weighted_procrustes(pairs, &weights)?;
    for _ in 0..MAX_ITERATIONS {
        let (info, grad, _) = normal_equations(pairs, &pose)?;
        let delta = -info.cholesky()?.solve(&grad);
        pose = Pose2::new(pose.x + delta[0], pose.y + delta[1], pose.theta + delta[2]);
        // Converged once the step is far below any meaningful precision (1e-10 m, 1e-10 rad).
        if delta.abs().max() < 1e-10 {
            break;
        }
    }
    let (info, _, cost) = normal_equations(pairs, &pose)?;
    let covariance = info.cholesky()?.inverse();
    Some(RigidFit { a_from_b: pose, covariance: 0.5 * (covariance + covariance.transpose()), cost })
}
