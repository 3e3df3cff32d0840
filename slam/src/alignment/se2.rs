//! SE(2) compounding, inversion and relative pose with their Jacobians, and first-order
//! covariance propagation through them.
//!
//! A pose's covariance is over its parameters `[x, y, θ]` with an additive perturbation
//! (`x̃ = x + δ`). With `a ⊕ b = a.compose(b)` (`a_from_c = a_from_b ∘ b_from_c`):
//!
//! ```text
//! x = a.x + cos(a.θ)·b.x − sin(a.θ)·b.y
//! y = a.y + sin(a.θ)·b.x + cos(a.θ)·b.y          J_a = ∂(a⊕b)/∂a = [1 0 −(y − a.y); 0 1 (x − a.x); 0 0 1]
//! θ = a.θ + b.θ                                  J_b = ∂(a⊕b)/∂b = [R(a.θ) 0; 0 1]
//!
//! ⊖a = a.inverse():  J_⊖ = [−c −s  s·a.x − c·a.y;  s −c  c·a.x + s·a.y;  0 0 −1]
//! ```
//!
//! Source: Smith, Self & Cheeseman, "Estimating uncertain spatial relationships in robotics"
//! (Autonomous Robot Vehicles, 1990), the compounding and inverse relationships with their
//! Jacobians `J_⊕` and `J_⊖`. The relative pose `a ⊖ b := a⁻¹ ⊕ b` chains the two (the loop
//! residual of pairwise consistency, [`super::pcm`]). All Jacobians are checked against
//! [`crate::numdiff`] in `slam/tests/alignment.rs`.

use crate::geometry::{Pose2, wrap_angle};
use nalgebra::{Matrix3, Vector3};

/// Jacobians of `a ⊕ b` with respect to `a` and to `b`.
pub fn compose_jacobians(a: &Pose2, b: &Pose2) -> (Matrix3<f64>, Matrix3<f64>) {
    let (s, c) = a.theta.sin_cos();
    // (x − a.x, y − a.y) = R(a.θ)·b_t: the lever arm that a rotation of `a` swings.
    let dx = c * b.x - s * b.y;
    let dy = s * b.x + c * b.y;
    let j_a = Matrix3::new(1.0, 0.0, -dy, 0.0, 1.0, dx, 0.0, 0.0, 1.0);
    let j_b = Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0);
    (j_a, j_b)
}

/// Jacobian of `a⁻¹` with respect to `a`.
pub fn inverse_jacobian(a: &Pose2) -> Matrix3<f64> {
    let (s, c) = a.theta.sin_cos();
    Matrix3::new(-c, -s, s * a.x - c * a.y, s, -c, c * a.x + s * a.y, 0.0, 0.0, -1.0)
}

/// Jacobians of the relative pose `a⁻¹ ⊕ b` (= `a.between(b)`) with respect to `a` and `b`.
pub fn between_jacobians(a: &Pose2, b: &Pose2) -> (Matrix3<f64>, Matrix3<f64>) {
    let a_inv = a.inverse();
    let (j_first, j_second) = compose_jacobians(&a_inv, b);
    (j_first * inverse_jacobian(a), j_second)
}

/// The relative pose `a⁻¹ ⊕ b` as a vector `[x, y, θ]`, θ wrapped: zero when `a = b`.
pub fn between_vector(a: &Pose2, b: &Pose2) -> Vector3<f64> {
    a.between(b).to_vector()
}

/// The additive parameter difference `b − a` with the angle wrapped to `[-π, π)`.
pub fn parameter_difference(a: &Pose2, b: &Pose2) -> Vector3<f64> {
    Vector3::new(b.x - a.x, b.y - a.y, wrap_angle(b.theta - a.theta))
}

/// `a ⊕ b` and its covariance for independent `a` and `b`: `J_a Σ_a J_aᵀ + J_b Σ_b J_bᵀ`.
pub fn compose_with_covariance(
    a: &Pose2,
    cov_a: &Matrix3<f64>,
    b: &Pose2,
    cov_b: &Matrix3<f64>,
) -> (Pose2, Matrix3<f64>) {
    let (j_a, j_b) = compose_jacobians(a, b);
    (a.compose(b), j_a * cov_a * j_a.transpose() + j_b * cov_b * j_b.transpose())
}

/// `a⁻¹` and its covariance `J_⊖ Σ_a J_⊖ᵀ`.
pub fn inverse_with_covariance(a: &Pose2, cov_a: &Matrix3<f64>) -> (Pose2, Matrix3<f64>) {
    let j = inverse_jacobian(a);
    (a.inverse(), j * cov_a * j.transpose())
}

/// `a⁻¹ ⊕ b` and its covariance for independent `a` and `b`.
pub fn between_with_covariance(
    a: &Pose2,
    cov_a: &Matrix3<f64>,
    b: &Pose2,
    cov_b: &Matrix3<f64>,
) -> (Pose2, Matrix3<f64>) {
    let (j_a, j_b) = between_jacobians(a, b);
    (a.between(b), j_a * cov_a * j_a.transpose() + j_b * cov_b * j_b.transpose())
}
