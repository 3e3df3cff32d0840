//! The SE(2) between-edge error and its analytic Jacobians.
//!
//! An edge from vertex `i` to vertex `j` measures `i_from_j` (pose `j` in the frame of pose
//! `i`), `Z_ij`. With the estimates `X_i = world_from_i` and `X_j = world_from_j`, the error is
//! (Grisetti, Kümmerle, Stachniss, Burgard, "A tutorial on graph-based SLAM", IEEE ITS
//! Magazine 2010, Sec. IV-A, the 2D pose-graph case)
//!
//! ```text
//! e_ij = t2v(Z_ij⁻¹ (X_i⁻¹ X_j))
//!      = [ R_ij^T (R_i^T (t_j − t_i) − t_ij) ;  wrap(θ_j − θ_i − θ_ij) ]
//! ```
//!
//! and its Jacobians with respect to the additive increments of `X_i = (t_i, θ_i)` and
//! `X_j = (t_j, θ_j)` are (same source)
//!
//! ```text
//! A_ij = ∂e_ij/∂x_i = [ −R_ij^T R_i^T   R_ij^T (∂R_i^T/∂θ_i) (t_j − t_i) ]
//!                     [      0 0                     −1                  ]
//! B_ij = ∂e_ij/∂x_j = [  R_ij^T R_i^T   0 ]
//!                     [      0 0        1 ]
//! ```
//!
//! The increments are additive (`x ⊞ Δx = x + Δx`, θ wrapped), as in the tutorial's 2D case;
//! GTSAM's default `Pose2` chart differs only in how the increment is mapped, so both reach
//! the same optimum of the same cost.

use crate::geometry::{Pose2, wrap_angle};
use nalgebra::{Matrix3, Vector3};

/// `t2v(i_from_j_measured⁻¹ ∘ (world_from_i⁻¹ ∘ world_from_j))`, computed by composing poses.
///
/// The straightforward definition; [`linearize_between`] evaluates the same quantity from the
/// expanded formula together with its Jacobians.
pub fn between_error(world_from_i: &Pose2, world_from_j: &Pose2, i_from_j_measured: &Pose2) -> Vector3<f64> {
    let i_from_j_predicted = world_from_i.between(world_from_j);
    i_from_j_measured.inverse().compose(&i_from_j_predicted).to_vector()
}

/// The error of one edge and its Jacobians at the current estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BetweenLinearization {
    /// `e_ij = [e_x, e_y, e_θ]`, expressed in the measured frame `j`.
    pub error: Vector3<f64>,
    /// `A_ij = ∂e_ij / ∂(x_i, y_i, θ_i)`.
    pub d_error_d_i: Matrix3<f64>,
    /// `B_ij = ∂e_ij / ∂(x_j, y_j, θ_j)`.
    pub d_error_d_j: Matrix3<f64>,
}

/// Evaluates `e_ij`, `A_ij` and `B_ij` (formulas in the module documentation).
pub fn linearize_between(
    world_from_i: &Pose2,
    world_from_j: &Pose2,
    i_from_j_measured: &Pose2,
) -> BetweenLinearization {
    let (sin_i, cos_i) = world_from_i.theta.sin_cos();
    let (sin_z, cos_z) = i_from_j_measured.theta.sin_cos();
    let dx = world_from_j.x - world_from_i.x;
    let dy = world_from_j.y - world_from_i.y;
    // R_i^T (t_j − t_i): the predicted translation of j in frame i.
    let pred_x = cos_i * dx + sin_i * dy;
    let pred_y = -sin_i * dx + cos_i * dy;
    let ux = pred_x - i_from_j_measured.x;
    let uy = pred_y - i_from_j_measured.y;
    let error = Vector3::new(
        cos_z * ux + sin_z * uy,
        -sin_z * ux + cos_z * uy,
        wrap_angle(world_from_j.theta - world_from_i.theta - i_from_j_measured.theta),
    );
    // R_ij^T R_i^T is the rotation by −(θ_i + θ_ij); its cosine and sine from the products
    // avoids a third sin_cos call.
    let c = cos_i * cos_z - sin_i * sin_z;
    let s = sin_i * cos_z + cos_i * sin_z;
    // (∂R_i^T/∂θ_i)(t_j − t_i) = [pred_y, −pred_x], then rotated by R_ij^T.
    let d_pred_x = pred_y;
    let d_pred_y = -pred_x;
    let a13 = cos_z * d_pred_x + sin_z * d_pred_y;
    let a23 = -sin_z * d_pred_x + cos_z * d_pred_y;
    #[rustfmt::skip]
    let d_error_d_i = Matrix3::new(
        -c, -s, a13,
         s, -c, a23,
        0.0, 0.0, -1.0,
    );
    #[rustfmt::skip]
    let d_error_d_j = Matrix3::new(
         c, s, 0.0,
        -s, c, 0.0,
        0.0, 0.0, 1.0,
    );
    BetweenLinearization { error, d_error_d_i, d_error_d_j }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numdiff::{assert_jacobian_close, numerical_jacobian};
    use nalgebra::Vector3;

    fn wrap_theta(mut d: Vector3<f64>) -> Vector3<f64> {
        d[2] = wrap_angle(d[2]);
        d
    }

    /// Poses chosen to cover all quadrants, large translations and the ±π seam.
    fn cases() -> Vec<(Pose2, Pose2, Pose2)> {
        vec![
            (Pose2::new(0.0, 0.0, 0.0), Pose2::new(1.0, 0.0, 0.0), Pose2::new(1.0, 0.0, 0.0)),
            (Pose2::new(1.0, -2.0, 0.7), Pose2::new(-3.0, 4.0, -2.9), Pose2::new(0.3, 0.2, 1.1)),
            (Pose2::new(10.0, 5.0, 3.1), Pose2::new(11.0, 4.0, -3.1), Pose2::new(-0.5, 0.9, 0.05)),
            (Pose2::new(-7.0, 0.5, -1.6), Pose2::new(-7.2, 3.5, 1.6), Pose2::new(2.0, -1.0, -3.0)),
        ]
    }

    #[test]
    fn expanded_error_equals_composed_error() {
        for (xi, xj, z) in cases() {
            let lin = linearize_between(&xi, &xj, &z);
            let composed = between_error(&xi, &xj, &z);
            let diff = wrap_theta(lin.error - composed);
            assert!(diff.abs().max() < 1e-12, "{xi:?} {xj:?} {z:?}: {diff}");
        }
    }

    #[test]
    fn error_vanishes_at_the_measurement() {
        let xi = Pose2::new(2.0, -1.0, 2.5);
        let z = Pose2::new(0.7, -0.4, 1.3);
        let xj = xi.compose(&z);
        assert!(linearize_between(&xi, &xj, &z).error.abs().max() < 1e-12);
    }

    #[test]
    fn jacobians_match_finite_differences() {
        for (xi, xj, z) in cases() {
            let lin = linearize_between(&xi, &xj, &z);
            // The additive increment of the tutorial: perturb (x, y, θ) directly.
            let numeric_i = numerical_jacobian(
                |v: &Vector3<f64>| between_error(&Pose2::from_vector(v), &xj, &z),
                &xi.to_vector(),
                1e-6,
                wrap_theta,
            );
            let numeric_j = numerical_jacobian(
                |v: &Vector3<f64>| between_error(&xi, &Pose2::from_vector(v), &z),
                &xj.to_vector(),
                1e-6,
                wrap_theta,
            );
            assert_jacobian_close(&lin.d_error_d_i, &numeric_i, 1e-7, "A_ij");
            assert_jacobian_close(&lin.d_error_d_j, &numeric_j, 1e-7, "B_ij");
        }
    }
}
