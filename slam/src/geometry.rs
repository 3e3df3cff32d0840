//! SE(2) rigid transforms and angle arithmetic.
//!
//! A [`Pose2`] is read as a transform named after the two frames it connects:
//! `world_from_robot` maps a point expressed in the robot frame into the world frame, so
//! `point_in_world = world_from_robot.transform_point(point_in_robot)` and
//! `world_from_b = world_from_a.compose(&a_from_b)` read right.

use nalgebra::{Matrix3, Vector2, Vector3};
use std::f64::consts::PI;

/// Wraps an angle to the half-open interval `[-π, π)`.
pub fn wrap_angle(angle_rad: f64) -> f64 {
    // rem_euclid keeps the result well-defined for large and negative inputs.
    let wrapped = (angle_rad + PI).rem_euclid(2.0 * PI) - PI;
    // rem_euclid can round up to exactly 2π for inputs just below a multiple of 2π.
    if wrapped >= PI { wrapped - 2.0 * PI } else { wrapped }
}

/// A planar pose, equivalently an SE(2) transform `parent_from_child`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose2 {
    /// Translation along the parent x axis \[m\].
    pub x: f64,
    /// Translation along the parent y axis \[m\].
    pub y: f64,
    /// Rotation from the parent to the child frame \[rad\], kept in `[-π, π)`.
    pub theta: f64,
}

impl Pose2 {
    /// Creates a pose, wrapping `theta_rad`.
    pub fn new(x_m: f64, y_m: f64, theta_rad: f64) -> Self {
        Self { x: x_m, y: y_m, theta: wrap_angle(theta_rad) }
    }

    /// The identity transform.
    pub fn identity() -> Self {
        Self::default()
    }

    /// The pose as a column vector `[x, y, θ]`.
    pub fn to_vector(&self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.theta)
    }

    /// Builds a pose from `[x, y, θ]`, wrapping θ.
    pub fn from_vector(v: &Vector3<f64>) -> Self {
        Self::new(v[0], v[1], v[2])
    }

    /// The translation part.
    pub fn translation(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }

    /// `self ∘ other`: with `self = a_from_b` and `other = b_from_c`, returns `a_from_c`.
    pub fn compose(&self, other: &Pose2) -> Pose2 {
        let (s, c) = self.theta.sin_cos();
        Pose2::new(
            self.x + c * other.x - s * other.y,
            self.y + s * other.x + c * other.y,
            self.theta + other.theta,
        )
    }

    /// The inverse transform: `a_from_b.inverse() = b_from_a`.
    pub fn inverse(&self) -> Pose2 {
        let (s, c) = self.theta.sin_cos();
        Pose2::new(-c * self.x - s * self.y, s * self.x - c * self.y, -self.theta)
    }

    /// `self⁻¹ ∘ other`: the pose of `other` seen from `self` (both in the same parent frame).
    pub fn between(&self, other: &Pose2) -> Pose2 {
        self.inverse().compose(other)
    }

    /// Maps a point from the child frame into the parent frame.
    pub fn transform_point(&self, point_in_child: &Vector2<f64>) -> Vector2<f64> {
        let (s, c) = self.theta.sin_cos();
        Vector2::new(
            self.x + c * point_in_child.x - s * point_in_child.y,
            self.y + s * point_in_child.x + c * point_in_child.y,
        )
    }

    /// Maps a point from the parent frame into the child frame.
    pub fn inverse_transform_point(&self, point_in_parent: &Vector2<f64>) -> Vector2<f64> {
        let (s, c) = self.theta.sin_cos();
        let dx = point_in_parent.x - self.x;
        let dy = point_in_parent.y - self.y;
        Vector2::new(c * dx + s * dy, -s * dx + c * dy)
    }

    /// The 3×3 homogeneous matrix of the transform.
    pub fn to_matrix(&self) -> Matrix3<f64> {
        let (s, c) = self.theta.sin_cos();
        Matrix3::new(c, -s, self.x, s, c, self.y, 0.0, 0.0, 1.0)
    }

    /// True when every component is finite.
    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Pose2, b: &Pose2) -> bool {
        (a.x - b.x).abs() < 1e-12 && (a.y - b.y).abs() < 1e-12 && wrap_angle(a.theta - b.theta).abs() < 1e-12
    }

    #[test]
    fn wrap_angle_stays_in_range() {
        for k in -50..50 {
            let a = k as f64 * 0.37;
            let w = wrap_angle(a);
            assert!((-PI..PI).contains(&w), "{a} -> {w}");
            assert!(
                ((a - w) / (2.0 * PI)).fract().abs() < 1e-9
                    || ((a - w) / (2.0 * PI)).fract().abs() > 1.0 - 1e-9
            );
        }
        assert_eq!(wrap_angle(PI), -PI);
    }

    #[test]
    fn compose_with_inverse_is_identity() {
        let a = Pose2::new(1.0, -2.0, 0.7);
        assert!(close(&a.compose(&a.inverse()), &Pose2::identity()));
        assert!(close(&a.inverse().compose(&a), &Pose2::identity()));
    }

    #[test]
    fn compose_matches_matrix_product() {
        let a = Pose2::new(1.0, -2.0, 0.7);
        let b = Pose2::new(-0.3, 4.0, -2.9);
        let m = a.to_matrix() * b.to_matrix();
        let c = a.compose(&b);
        assert!((m - c.to_matrix()).abs().max() < 1e-12);
    }

    #[test]
    fn point_round_trip() {
        let a = Pose2::new(3.0, 1.0, -1.2);
        let p = Vector2::new(0.5, -7.0);
        let q = a.inverse_transform_point(&a.transform_point(&p));
        assert!((p - q).norm() < 1e-12);
        assert!((a.transform_point(&p) - a.inverse().inverse_transform_point(&p)).norm() < 1e-12);
    }
}
