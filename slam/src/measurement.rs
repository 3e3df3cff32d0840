//! The range-bearing landmark measurement model, its Jacobians, and its inverse (landmark
//! initialization from a first sighting).
//!
//! `h(x, m) = [√q, atan2(m_y − y, m_x − x) − θ]` with `q = |m − (x, y)|²`
//! (Probabilistic Robotics eq. 10.11; the EKF-SLAM measurement step of the SLAM tutorial in
//! `../shared/seeds/000_*.txt`).

use crate::error::SlamError;
use crate::estimator::RangeBearing;
use crate::geometry::{Pose2, wrap_angle};
use nalgebra::{Matrix2, Matrix2x3, Vector2};

/// Smallest range at which the model is evaluated \[m\]: below it the bearing is undefined.
pub const MIN_RANGE_M: f64 = 1e-6;

/// A range-bearing sensor with independent Gaussian noise on range and bearing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeBearingModel {
    /// Range noise std \[m\].
    pub range_std_m: f64,
    /// Bearing noise std \[rad\].
    pub bearing_std_rad: f64,
}

impl Default for RangeBearingModel {
    fn default() -> Self {
        Self { range_std_m: 0.1, bearing_std_rad: 1f64.to_radians() }
    }
}

impl RangeBearingModel {
    /// Checks that both stds are finite and positive.
    pub fn validate(&self) -> Result<(), SlamError> {
        for (name, p) in [("range_std_m", self.range_std_m), ("bearing_std_rad", self.bearing_std_rad)] {
            if !(p.is_finite() && p > 0.0) {
                return Err(SlamError::InvalidParameter {
                    name,
                    reason: format!("{p} must be finite and > 0"),
                });
            }
        }
        Ok(())
    }

    /// Measurement noise covariance `Q = diag(σ_r², σ_φ²)`.
    pub fn noise(&self) -> Matrix2<f64> {
        Matrix2::new(self.range_std_m.powi(2), 0.0, 0.0, self.bearing_std_rad.powi(2))
    }

    /// Expected measurement `h(x, m)`.
    pub fn predict(&self, pose: &Pose2, landmark: &Vector2<f64>) -> RangeBearing {
        let d = landmark - pose.translation();
        RangeBearing { range_m: d.norm(), bearing_rad: wrap_angle(d.y.atan2(d.x) - pose.theta) }
    }

    /// Jacobians `(H_x, H_m) = (∂h/∂x, ∂h/∂m)`; `None` when the landmark sits on the robot.
    pub fn jacobians(&self, pose: &Pose2, landmark: &Vector2<f64>) -> Option<(Matrix2x3<f64>, Matrix2<f64>)> {
        let d = landmark - pose.translation();
        let q = d.norm_squared();
        let r = q.sqrt();
        if r < MIN_RANGE_M {
            return None;
        }
        let h_m = Matrix2::new(d.x / r, d.y / r, -d.y / q, d.x / q);
        let h_x = Matrix2x3::new(-d.x / r, -d.y / r, 0.0, d.y / q, -d.x / q, -1.0);
        Some((h_x, h_m))
    }

    /// Innovation `z − h`, with the bearing wrapped.
    pub fn innovation(&self, z: &RangeBearing, expected: &RangeBearing) -> Vector2<f64> {
        Vector2::new(z.range_m - expected.range_m, wrap_angle(z.bearing_rad - expected.bearing_rad))
    }

    /// Inverse model: the landmark position `m = g(x, z)` in the map frame.
    pub fn inverse(&self, pose: &Pose2, z: &RangeBearing) -> Vector2<f64> {
        let angle = pose.theta + z.bearing_rad;
        Vector2::new(pose.x + z.range_m * angle.cos(), pose.y + z.range_m * angle.sin())
    }

    /// Jacobians of the inverse model `(∂g/∂x, ∂g/∂z)`.
    pub fn inverse_jacobians(&self, pose: &Pose2, z: &RangeBearing) -> (Matrix2x3<f64>, Matrix2<f64>) {
        let (s, c) = (pose.theta + z.bearing_rad).sin_cos();
        let r = z.range_m;
        (Matrix2x3::new(1.0, 0.0, -r * s, 0.0, 1.0, r * c), Matrix2::new(c, -r * s, s, r * c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numdiff::{assert_jacobian_close, numerical_jacobian};
    use nalgebra::Vector3;

    fn wrap2(mut d: Vector2<f64>) -> Vector2<f64> {
        d[1] = wrap_angle(d[1]);
        d
    }

    fn as_vec(z: RangeBearing) -> Vector2<f64> {
        Vector2::new(z.range_m, z.bearing_rad)
    }

    #[test]
    fn jacobians_match_finite_differences() {
        let model = RangeBearingModel::default();
        let cases = [
            (Pose2::new(0.0, 0.0, 0.0), Vector2::new(3.0, 1.0)),
            (Pose2::new(1.0, -2.0, 2.5), Vector2::new(-4.0, 0.5)),
            // Landmark behind the robot: the bearing sits near the ±π seam.
            (Pose2::new(1.0, 0.0, 0.0), Vector2::new(-5.0, 1e-3)),
        ];
        for (pose, m) in cases {
            let (h_x, h_m) = model.jacobians(&pose, &m).unwrap();
            let num_x = numerical_jacobian(
                |x: &Vector3<f64>| as_vec(model.predict(&Pose2::new(x[0], x[1], x[2]), &m)),
                &pose.to_vector(),
                1e-6,
                wrap2,
            );
            assert_jacobian_close(&h_x, &num_x, 1e-7, "H_x");
            let num_m = numerical_jacobian(|l| as_vec(model.predict(&pose, l)), &m, 1e-6, wrap2);
            assert_jacobian_close(&h_m, &num_m, 1e-7, "H_m");
        }
        assert!(model.jacobians(&Pose2::identity(), &Vector2::zeros()).is_none());
    }

    #[test]
    fn inverse_inverts_and_its_jacobians_match() {
        let model = RangeBearingModel::default();
        let pose = Pose2::new(2.0, 1.0, -0.7);
        let z = RangeBearing { range_m: 4.0, bearing_rad: 0.6 };
        let m = model.inverse(&pose, &z);
        let back = model.predict(&pose, &m);
        assert!((as_vec(back) - as_vec(z)).norm() < 1e-12);
        let (g_x, g_z) = model.inverse_jacobians(&pose, &z);
        let num_x = numerical_jacobian(
            |x: &Vector3<f64>| model.inverse(&Pose2::new(x[0], x[1], x[2]), &z),
            &pose.to_vector(),
            1e-6,
            |d| d,
        );
        assert_jacobian_close(&g_x, &num_x, 1e-7, "G_x");
        let num_z = numerical_jacobian(
            |zz: &Vector2<f64>| model.inverse(&pose, &RangeBearing { range_m: zz[0], bearing_rad: zz[1] }),
            &as_vec(z),
            1e-6,
            |d| d,
        );
        assert_jacobian_close(&g_z, &num_z, 1e-7, "G_z");
    }
}
