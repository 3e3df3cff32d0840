//! Motion models: the velocity model and the odometry (rotation-translation-rotation) model,
//! each with Jacobians with respect to the state and the control, and its noise mapping.
//!
//! Sources: Thrun, Burgard, Fox, *Probabilistic Robotics* ch. 5 (Tables 5.3 and 5.6) and the
//! EKF-SLAM motion step of Thrun's "Bayesian Approaches to Mapping" tutorial
//! (`../shared/seeds/000_*.txt`): `x' = x − v/ω sin θ + v/ω sin(θ + ωΔt)`, ...

use crate::error::SlamError;
use crate::estimator::{VelocityControl, validate_dt};
use crate::geometry::{Pose2, wrap_angle};
use nalgebra::{Matrix2, Matrix3, Matrix3x2, Vector3};

/// `sin(φ)/φ`, smooth through 0.
fn sinc(phi: f64) -> f64 {
    if phi.abs() < 1e-4 { 1.0 - phi * phi / 6.0 } else { phi.sin() / phi }
}

/// `d/dφ (sin φ / φ)`, smooth through 0.
fn sinc_derivative(phi: f64) -> f64 {
    if phi.abs() < 1e-4 {
        -phi / 3.0 + phi.powi(3) / 30.0
    } else {
        (phi * phi.cos() - phi.sin()) / (phi * phi)
    }
}

/// The velocity motion model of a differential-drive robot.
///
/// The exact arc `x' = x − r sin θ + r sin(θ + ωΔt)`, `y' = y + r cos θ − r cos(θ + ωΔt)`,
/// `θ' = θ + ωΔt` with `r = v/ω` (Probabilistic Robotics eq. 5.9) is evaluated in its
/// equivalent chord form, which has no singularity at ω = 0:
/// with `φ = ωΔt/2` and chord length `D = vΔt·sin(φ)/φ`,
/// `x' = x + D cos(θ + φ)`, `y' = y + D sin(θ + φ)`, `θ' = θ + 2φ`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityMotionModel {
    /// Control noise parameters `α₁..α₄` of Probabilistic Robotics Table 5.3:
    /// `std(v) = √(α₁v² + α₂ω²) + floor_v`, `std(ω) = √(α₃v² + α₄ω²) + floor_ω`.
    pub alpha: [f64; 4],
    /// Floor added to the control noise std, so a stopped robot is not certain:
    /// `[v m/s, ω rad/s]`.
    pub min_control_std: [f64; 2],
    /// Additive pose noise std per √s `[x m, y m, θ rad]`, keeps the process noise full rank
    /// (the information filters invert it).
    pub pose_std_per_sqrt_s: [f64; 3],
}

impl Default for VelocityMotionModel {
    fn default() -> Self {
        Self {
            alpha: [0.01, 0.001, 0.001, 0.01],
            min_control_std: [0.005, 0.002],
            pose_std_per_sqrt_s: [0.002, 0.002, 0.001],
        }
    }
}

impl VelocityMotionModel {
    /// Checks that every parameter is finite and non-negative.
    pub fn validate(&self) -> Result<(), SlamError> {
        let all = self.alpha.iter().chain(&self.min_control_std).chain(&self.pose_std_per_sqrt_s);
        for &p in all {
            if !(p.is_finite() && p >= 0.0) {
                return Err(SlamError::InvalidParameter {
                    name: "velocity motion noise",
                    reason: format!("{p} must be finite and >= 0"),
                });
            }
        }
        Ok(())
    }

    /// The predicted pose `g(u, x)`.
    pub fn predict(&self, pose: &Pose2, u: &VelocityControl, dt_s: f64) -> Pose2 {
        let phi = 0.5 * u.omega_radps * dt_s;
        let chord_m = u.v_mps * dt_s * sinc(phi);
        let heading = pose.theta + phi;
        Pose2::new(pose.x + chord_m * heading.cos(), pose.y + chord_m * heading.sin(), pose.theta + 2.0 * phi)
    }

    /// `G = ∂g/∂x` (3×3).
    pub fn jacobian_state(&self, pose: &Pose2, u: &VelocityControl, dt_s: f64) -> Matrix3<f64> {
        let phi = 0.5 * u.omega_radps * dt_s;
        let chord_m = u.v_mps * dt_s * sinc(phi);
        let (s, c) = (pose.theta + phi).sin_cos();
        Matrix3::new(1.0, 0.0, -chord_m * s, 0.0, 1.0, chord_m * c, 0.0, 0.0, 1.0)
    }

    /// `V = ∂g/∂u` (3×2, columns v and ω).
    pub fn jacobian_control(&self, pose: &Pose2, u: &VelocityControl, dt_s: f64) -> Matrix3x2<f64> {
        let phi = 0.5 * u.omega_radps * dt_s;
        let sinc_phi = sinc(phi);
        let chord_m = u.v_mps * dt_s * sinc_phi;
        let (s, c) = (pose.theta + phi).sin_cos();
        // ∂D/∂ω = vΔt·sinc'(φ)·Δt/2 and ∂(θ+φ)/∂ω = Δt/2.
        let dchord_domega = u.v_mps * dt_s * sinc_derivative(phi) * 0.5 * dt_s;
        Matrix3x2::new(
            dt_s * sinc_phi * c,
            dchord_domega * c - chord_m * s * 0.5 * dt_s,
            dt_s * sinc_phi * s,
            dchord_domega * s + chord_m * c * 0.5 * dt_s,
            0.0,
            dt_s,
        )
    }

    /// Control-space noise covariance `M` (2×2) for control `u`.
    pub fn control_covariance(&self, u: &VelocityControl) -> Matrix2<f64> {
        let [a1, a2, a3, a4] = self.alpha;
        let (v2, w2) = (u.v_mps * u.v_mps, u.omega_radps * u.omega_radps);
        let [min_v, min_w] = self.min_control_std;
        let std_v = (a1 * v2 + a2 * w2).sqrt() + min_v;
        let std_w = (a3 * v2 + a4 * w2).sqrt() + min_w;
        Matrix2::new(std_v * std_v, 0.0, 0.0, std_w * std_w)
    }

    /// State-space process noise `R = V M Vᵀ + diag(q²)Δt` (3×3).
    pub fn process_covariance(&self, pose: &Pose2, u: &VelocityControl, dt_s: f64) -> Matrix3<f64> {
        let v = self.jacobian_control(pose, u, dt_s);
        let q = Vector3::from(self.pose_std_per_sqrt_s);
        v * self.control_covariance(u) * v.transpose() + Matrix3::from_diagonal(&q.component_mul(&q)) * dt_s
    }

    /// Validates the control and time step.
    pub fn check_input(&self, u: &VelocityControl, dt_s: f64) -> Result<(), SlamError> {
        u.validate()?;
        validate_dt(dt_s)
    }
}

/// An odometry increment in the rotation-translation-rotation parametrization
/// (Probabilistic Robotics Table 5.6).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct OdometryControl {
    /// First rotation, towards the direction of travel \[rad\].
    pub rot1_rad: f64,
    /// Translation \[m\].
    pub trans_m: f64,
    /// Second rotation, to the final heading \[rad\].
    pub rot2_rad: f64,
}

impl OdometryControl {
    /// Decomposes the motion between two odometry readings (both `odom_from_robot`).
    /// For very short translations the first rotation is taken as 0 (its direction is
    /// undefined) and the whole turn goes into `rot2`.
    pub fn from_poses(previous: &Pose2, current: &Pose2) -> Self {
        let dx = current.x - previous.x;
        let dy = current.y - previous.y;
        let trans_m = dx.hypot(dy);
        let rot1_rad = if trans_m < 1e-9 { 0.0 } else { wrap_angle(dy.atan2(dx) - previous.theta) };
        let rot2_rad = wrap_angle(current.theta - previous.theta - rot1_rad);
        Self { rot1_rad, trans_m, rot2_rad }
    }

    /// Rejects non-finite components.
    pub fn validate(&self) -> Result<(), SlamError> {
        crate::error::check_finite("rot1_rad", self.rot1_rad)?;
        crate::error::check_finite("trans_m", self.trans_m)?;
        crate::error::check_finite("rot2_rad", self.rot2_rad)?;
        Ok(())
    }
}

/// The odometry motion model with its noise parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryMotionModel {
    /// `α₁..α₄` of Probabilistic Robotics Table 5.6: `var(rot1) = α₁rot1² + α₂trans²`,
    /// `var(trans) = α₃trans² + α₄(rot1² + rot2²)`, `var(rot2) = α₁rot2² + α₂trans²`.
    pub alpha: [f64; 4],
    /// Floor on each std `[rot rad, trans m]`, so that standing still is not certain.
    pub min_std: [f64; 2],
    /// Additive pose noise std per step `[x m, y m, θ rad]`: the rotation-translation-rotation
    /// Jacobian has rank 2 (no sideways slip), so this keeps `R` invertible.
    pub pose_std: [f64; 3],
}

impl Default for OdometryMotionModel {
    fn default() -> Self {
        Self { alpha: [0.01, 0.001, 0.01, 0.001], min_std: [1e-3, 1e-3], pose_std: [1e-3, 1e-3, 5e-4] }
    }
}

impl OdometryMotionModel {
    /// The predicted pose.
    pub fn predict(&self, pose: &Pose2, u: &OdometryControl) -> Pose2 {
        let heading = pose.theta + u.rot1_rad;
        Pose2::new(
            pose.x + u.trans_m * heading.cos(),
            pose.y + u.trans_m * heading.sin(),
            pose.theta + u.rot1_rad + u.rot2_rad,
        )
    }

    /// `G = ∂g/∂x` (3×3).
    pub fn jacobian_state(&self, pose: &Pose2, u: &OdometryControl) -> Matrix3<f64> {
        let (s, c) = (pose.theta + u.rot1_rad).sin_cos();
        Matrix3::new(1.0, 0.0, -u.trans_m * s, 0.0, 1.0, u.trans_m * c, 0.0, 0.0, 1.0)
    }

    /// `V = ∂g/∂u` (3×3, columns rot1, trans, rot2).
    pub fn jacobian_control(&self, pose: &Pose2, u: &OdometryControl) -> Matrix3<f64> {
        let (s, c) = (pose.theta + u.rot1_rad).sin_cos();
        Matrix3::new(-u.trans_m * s, c, 0.0, u.trans_m * c, s, 0.0, 1.0, 0.0, 1.0)
    }

    /// Control-space noise covariance `M` (3×3, diagonal).
    pub fn control_covariance(&self, u: &OdometryControl) -> Matrix3<f64> {
        let [a1, a2, a3, a4] = self.alpha;
        let [min_rot, min_trans] = self.min_std;
        let (r1, t, r2) = (u.rot1_rad * u.rot1_rad, u.trans_m * u.trans_m, u.rot2_rad * u.rot2_rad);
        Matrix3::from_diagonal(&Vector3::new(
            a1 * r1 + a2 * t + min_rot * min_rot,
            a3 * t + a4 * (r1 + r2) + min_trans * min_trans,
            a1 * r2 + a2 * t + min_rot * min_rot,
        ))
    }

    /// State-space process noise `R = V M Vᵀ + diag(pose_std²)` (3×3, full rank).
    pub fn process_covariance(&self, pose: &Pose2, u: &OdometryControl) -> Matrix3<f64> {
        let v = self.jacobian_control(pose, u);
        let q = Vector3::from(self.pose_std);
        v * self.control_covariance(u) * v.transpose() + Matrix3::from_diagonal(&q.component_mul(&q))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numdiff::{assert_jacobian_close, numerical_jacobian};
    use nalgebra::{Vector2, Vector3};

    fn wrap3(mut d: Vector3<f64>) -> Vector3<f64> {
        d[2] = wrap_angle(d[2]);
        d
    }

    const CONTROLS: [(f64, f64); 6] =
        [(1.0, 0.5), (0.7, -2.0), (1.5, 0.0), (0.3, 1e-7), (-0.4, 0.9), (0.0, 0.3)];

    #[test]
    fn velocity_model_matches_arc_formula() {
        let model = VelocityMotionModel::default();
        let pose = Pose2::new(1.0, 2.0, 0.4);
        let (v, w, dt) = (1.2, 0.8, 0.5);
        let r = v / w;
        let expected = Pose2::new(
            pose.x - r * pose.theta.sin() + r * (pose.theta + w * dt).sin(),
            pose.y + r * pose.theta.cos() - r * (pose.theta + w * dt).cos(),
            pose.theta + w * dt,
        );
        let got = model.predict(&pose, &VelocityControl { v_mps: v, omega_radps: w }, dt);
        assert!((got.to_vector() - expected.to_vector()).norm() < 1e-12);
        // Straight line when ω = 0.
        let straight = model.predict(&pose, &VelocityControl { v_mps: 2.0, omega_radps: 0.0 }, 1.5);
        let expected = Vector2::new(1.0 + 3.0 * 0.4f64.cos(), 2.0 + 3.0 * 0.4f64.sin());
        assert!((straight.translation() - expected).norm() < 1e-12);
    }

    #[test]
    fn velocity_jacobians_match_finite_differences() {
        let model = VelocityMotionModel::default();
        for &(v, w) in &CONTROLS {
            for &theta in &[0.3, -2.9, 3.1] {
                let pose = Pose2::new(0.5, -1.0, theta);
                let u = VelocityControl { v_mps: v, omega_radps: w };
                let dt = 0.3;
                let num_g = numerical_jacobian(
                    |x| model.predict(&Pose2::new(x[0], x[1], x[2]), &u, dt).to_vector(),
                    &pose.to_vector(),
                    1e-6,
                    wrap3,
                );
                assert_jacobian_close(&model.jacobian_state(&pose, &u, dt), &num_g, 1e-7, "velocity G");
                let num_v = numerical_jacobian(
                    |c| {
                        let u = VelocityControl { v_mps: c[0], omega_radps: c[1] };
                        model.predict(&pose, &u, dt).to_vector()
                    },
                    &Vector2::new(v, w),
                    1e-6,
                    wrap3,
                );
                assert_jacobian_close(&model.jacobian_control(&pose, &u, dt), &num_v, 1e-7, "velocity V");
            }
        }
    }

    #[test]
    fn velocity_process_noise_is_positive_definite() {
        let model = VelocityMotionModel::default();
        let r = model.process_covariance(&Pose2::identity(), &VelocityControl::default(), 0.1);
        assert!(r.cholesky().is_some());
        assert!(model.check_input(&VelocityControl { v_mps: f64::NAN, omega_radps: 0.0 }, 0.1).is_err());
        assert!(model.check_input(&VelocityControl::default(), -0.1).is_err());
    }

    #[test]
    fn odometry_decomposition_round_trips() {
        let model = OdometryMotionModel::default();
        let a = Pose2::new(1.0, 1.0, 0.3);
        let b = Pose2::new(2.5, 0.2, -2.8);
        let u = OdometryControl::from_poses(&a, &b);
        let got = model.predict(&a, &u);
        assert!((got.translation() - b.translation()).norm() < 1e-12);
        assert!(wrap_angle(got.theta - b.theta).abs() < 1e-12);
    }

    #[test]
    fn odometry_jacobians_match_finite_differences() {
        let model = OdometryMotionModel::default();
        let pose = Pose2::new(0.2, 0.1, 2.0);
        let u = OdometryControl { rot1_rad: 0.3, trans_m: 0.8, rot2_rad: -0.5 };
        let num_g = numerical_jacobian(
            |x| model.predict(&Pose2::new(x[0], x[1], x[2]), &u).to_vector(),
            &pose.to_vector(),
            1e-6,
            wrap3,
        );
        assert_jacobian_close(&model.jacobian_state(&pose, &u), &num_g, 1e-7, "odometry G");
        let num_v = numerical_jacobian(
            |c| {
                let u = OdometryControl { rot1_rad: c[0], trans_m: c[1], rot2_rad: c[2] };
                model.predict(&pose, &u).to_vector()
            },
            &Vector3::new(u.rot1_rad, u.trans_m, u.rot2_rad),
            1e-6,
            wrap3,
        );
        assert_jacobian_close(&model.jacobian_control(&pose, &u), &num_v, 1e-7, "odometry V");
        assert!(model.process_covariance(&pose, &OdometryControl::default()).cholesky().is_some());
    }
}
