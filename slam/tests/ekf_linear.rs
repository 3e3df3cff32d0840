//! EKF-SLAM against independently written dense Kalman-filter algebra, one step at a time.
//!
//! What is compared, honestly: range-bearing SLAM is nonlinear, so there is no exact
//! closed-form posterior to compare a whole run against. Each test instead freezes one
//! linearization — the Jacobians evaluated at the pre-step mean, exactly as an EKF does — and
//! checks that `EkfSlam`'s sparse-block, batched, in-place implementation equals the textbook
//! dense formulas on that linearized (hence linear-Gaussian) step:
//! (a) prediction `P' = G P Gᵀ + R` with the full (3+2N)² `G`;
//! (b) update `K = P Hᵀ (H P Hᵀ + Q)⁻¹`, `μ' = μ + K ν`, `P' = (I − K H) P` with a dense `H`;
//! (c) initialization: the covariance of the linearized inverse model `m = g(x, z)` pushed
//!     through a dense augmentation Jacobian, and its closed form at a known pose;
//! (d) the information-form batch solution `(Σ₀⁻¹ + Σ Hᵀ Q⁻¹ H)⁻¹` with a new landmark
//!     entering with zero information — the convention SEIF relies on.

use fleetmap_slam::association::AssociationConfig;
use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::{
    Estimator, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl, wrap_angle,
};
use nalgebra::{DMatrix, DVector, Matrix3, Vector2};

fn rb(range_m: f64, bearing_deg: f64) -> RangeBearing {
    RangeBearing { range_m, bearing_rad: bearing_deg.to_radians() }
}

fn known(id: u32, range_m: f64, bearing_deg: f64) -> Observation {
    Observation { z: rb(range_m, bearing_deg), id: Some(id) }
}

/// A filter with an uncertain start, four landmarks and a few motion/measurement steps, so
/// that the covariance is dense and full rank.
fn seasoned_filter() -> EkfSlam {
    let mut ekf = EkfSlam::new(EkfConfig {
        initial_pose: Pose2::new(1.0, -0.5, 0.3),
        initial_pose_cov: Matrix3::new(0.04, 0.01, 0.002, 0.01, 0.03, -0.001, 0.002, -0.001, 0.01),
        // These tests check the update's algebra on hand-picked measurements, some of them far
        // from their prediction: the known-id outlier gate (tested in ekf_outliers.rs) is off.
        association: AssociationConfig { known_id_gate_chi2: f64::INFINITY, ..AssociationConfig::default() },
        ..EkfConfig::default()
    })
    .unwrap();
    ekf.update(&[known(0, 4.0, 10.0), known(1, 6.0, -40.0), known(2, 3.0, 100.0), known(3, 7.5, 170.0)])
        .unwrap();
    for k in 0..5 {
        ekf.predict(&VelocityControl { v_mps: 0.8, omega_radps: 0.2 }, 0.5).unwrap();
        ekf.update(&[
            known(0, 3.7 - 0.1 * k as f64, 5.0 - 3.0 * k as f64),
            known(2, 3.1, 95.0 - 4.0 * k as f64),
        ])
        .unwrap();
    }
    ekf
}

fn snapshot(ekf: &EkfSlam) -> (DVector<f64>, DMatrix<f64>) {
    (ekf.mean().into_owned(), ekf.covariance())
}

fn pose_of(mean: &DVector<f64>) -> Pose2 {
    Pose2::new(mean[0], mean[1], mean[2])
}

#[track_caller]
fn assert_close(a: &DMatrix<f64>, b: &DMatrix<f64>, tol: f64, what: &str) {
    assert_eq!(a.shape(), b.shape(), "{what}: shapes differ");
    let scale = b.amax().max(1e-12);
    let err = (a - b).amax();
    assert!(err <= tol * scale, "{what}: max abs difference {err:e} (scale {scale:e})");
}

/// Mean difference with the heading wrapped.
fn mean_error(a: &DVector<f64>, b: &DVector<f64>) -> f64 {
    let mut d = a - b;
    d[2] = wrap_angle(d[2]);
    d.amax()
}

/// (a) one prediction equals `G P Gᵀ + R` with the full dense `G` and `R`.
#[test]
fn prediction_equals_dense_g_p_gt_plus_r() {
    let mut ekf = seasoned_filter();
    let (mu, p) = snapshot(&ekf);
    let n = mu.len();
    let u = VelocityControl { v_mps: 1.1, omega_radps: -0.4 };
    let dt = 0.7;
    let model = ekf.config().motion;
    let pose = pose_of(&mu);
    let mut g = DMatrix::identity(n, n);
    g.view_mut((0, 0), (3, 3)).copy_from(&model.jacobian_state(&pose, &u, dt));
    let mut r = DMatrix::zeros(n, n);
    r.view_mut((0, 0), (3, 3)).copy_from(&model.process_covariance(&pose, &u, dt));
    let expected = &g * &p * g.transpose() + r;

    ekf.predict(&u, dt).unwrap();
    let (mu2, p2) = snapshot(&ekf);
    assert_close(&p2, &expected, 1e-13, "predicted covariance");
    let moved = model.predict(&pose, &u, dt);
    assert!(
        mean_error(&mu2.rows(0, 3).into_owned(), &DVector::from_column_slice(moved.to_vector().as_slice()))
            < 1e-15
    );
    // The landmark block and means are untouched (the O(N) claim, bit for bit).
    assert_eq!(p2.view((3, 3), (n - 3, n - 3)), p.view((3, 3), (n - 3, n - 3)));
    assert_eq!(mu2.rows(3, n - 3), mu.rows(3, n - 3));
}

/// Dense stacked `H` (2k × n) and innovation `ν` for known-id observations of existing
/// landmarks, from the model's Jacobians at `mu`.
fn dense_h(ekf: &EkfSlam, mu: &DVector<f64>, obs: &[Observation]) -> (DMatrix<f64>, DVector<f64>) {
    let sensor = ekf.config().sensor;
    let pose = pose_of(mu);
    let n = mu.len();
    let mut h = DMatrix::zeros(2 * obs.len(), n);
    let mut nu = DVector::zeros(2 * obs.len());
    for (r, o) in obs.iter().enumerate() {
        let i = ekf.state_index(o.id.unwrap()).unwrap();
        let m = Vector2::new(mu[i], mu[i + 1]);
        let (h_x, h_m) = sensor.jacobians(&pose, &m).unwrap();
        h.view_mut((2 * r, 0), (2, 3)).copy_from(&h_x);
        h.view_mut((2 * r, i), (2, 2)).copy_from(&h_m);
        nu.rows_mut(2 * r, 2).copy_from(&sensor.innovation(&o.z, &sensor.predict(&pose, &m)));
    }
    (h, nu)
}

fn block_q(sensor: &RangeBearingModel, k: usize) -> DMatrix<f64> {
    let mut q = DMatrix::zeros(2 * k, 2 * k);
    for r in 0..k {
        q.view_mut((2 * r, 2 * r), (2, 2)).copy_from(&sensor.noise());
    }
    q
}

/// (b) the batched update equals the textbook Kalman update with a dense `H`, for one
/// observation and for several at once (including one across the ±π bearing seam).
#[test]
fn update_equals_textbook_kalman_with_dense_h() {
    let batches: [&[Observation]; 3] = [
        &[known(1, 5.2, -52.0)],
        &[known(0, 2.1, -12.0), known(1, 5.3, -50.0), known(3, 7.0, -179.5)],
        // The same landmark twice in one scan is two independent measurements.
        &[known(2, 3.3, 75.0), known(2, 3.25, 76.0)],
    ];
    for obs in batches {
        let mut ekf = seasoned_filter();
        let (mu, p) = snapshot(&ekf);
        let (h, nu) = dense_h(&ekf, &mu, obs);
        let q = block_q(&ekf.config().sensor, obs.len());
        let s = &h * &p * h.transpose() + q;
        let k = &p * h.transpose() * s.try_inverse().unwrap();
        let mut mu_expected = &mu + &k * &nu;
        mu_expected[2] = wrap_angle(mu_expected[2]);
        let p_expected = (DMatrix::identity(mu.len(), mu.len()) - &k * &h) * &p;

        let report = ekf.update(obs).unwrap();
        assert!(report.associations.iter().all(|a| matches!(a, fleetmap_slam::Association::Matched(_))));
        let (mu2, p2) = snapshot(&ekf);
        assert!(mean_error(&mu2, &mu_expected) < 1e-12, "mean differs by {}", mean_error(&mu2, &mu_expected));
        assert_close(&p2, &p_expected, 1e-10, "updated covariance");
    }
}

/// The inverse model written out here, independently of `RangeBearingModel::inverse`.
fn inverse_model(x: &[f64; 3], z: &[f64; 2]) -> [f64; 2] {
    [x[0] + z[0] * (x[2] + z[1]).cos(), x[1] + z[0] * (x[2] + z[1]).sin()]
}

/// (c) a first sighting appends `m = g(μ_x, z)` with the covariance of the linearized inverse
/// model: `[x; m_old; g(x, z)]` pushed through its dense Jacobian (by central differences
/// here) applied to `blockdiag(P, Q)`. The state's other entries are untouched.
#[test]
fn initialization_equals_linearized_inverse_model() {
    let mut ekf = seasoned_filter();
    let (mu, p) = snapshot(&ekf);
    let n = mu.len();
    let z = [4.5, 0.9];
    let x = [mu[0], mu[1], mu[2]];
    let q = ekf.config().sensor.noise();
    // J maps [state (n); z (2)] to [state (n); m (2)].
    let mut j = DMatrix::zeros(n + 2, n + 2);
    j.view_mut((0, 0), (n, n)).fill_with_identity();
    let h = 1e-6;
    for c in 0..5 {
        let (mut xp, mut xm, mut zp, mut zm) = (x, x, z, z);
        if c < 3 {
            xp[c] += h;
            xm[c] -= h;
        } else {
            zp[c - 3] += h;
            zm[c - 3] -= h;
        }
        let (gp, gm) = (inverse_model(&xp, &zp), inverse_model(&xm, &zm));
        let col = if c < 3 { c } else { n + c - 3 };
        j[(n, col)] = (gp[0] - gm[0]) / (2.0 * h);
        j[(n + 1, col)] = (gp[1] - gm[1]) / (2.0 * h);
    }
    let mut joint = DMatrix::zeros(n + 2, n + 2);
    joint.view_mut((0, 0), (n, n)).copy_from(&p);
    joint.view_mut((n, n), (2, 2)).copy_from(&q);
    let expected = &j * joint * j.transpose();

    let report = ekf
        .update(&[Observation { z: RangeBearing { range_m: z[0], bearing_rad: z[1] }, id: Some(42) }])
        .unwrap();
    assert_eq!(report.associations, vec![fleetmap_slam::Association::New(42)]);
    let (mu2, p2) = snapshot(&ekf);
    assert_eq!(ekf.state_index(42), Some(n));
    // Central differences of a smooth function: ~1e-10 accuracy.
    assert_close(&p2, &expected, 1e-8, "augmented covariance");
    assert_eq!(
        p2.view((0, 0), (n, n)),
        p.view((0, 0), (n, n)),
        "initialization must not change the old state"
    );
    assert_eq!(mu2.rows(0, n), mu.rows(0, n));
    let m = inverse_model(&x, &z);
    assert!((mu2[n] - m[0]).abs() < 1e-12 && (mu2[n + 1] - m[1]).abs() < 1e-12);
}

/// (c') at a known pose the new landmark's covariance is the closed form
/// `R(θ+φ) diag(σ_r², r²σ_φ²) R(θ+φ)ᵀ`, uncorrelated with the robot.
#[test]
fn initialization_at_known_pose_has_closed_form_covariance() {
    let theta: f64 = 0.4;
    let mut ekf =
        EkfSlam::new(EkfConfig { initial_pose: Pose2::new(2.0, 3.0, theta), ..EkfConfig::default() })
            .unwrap();
    let (r, phi) = (6.0, -0.7);
    ekf.update(&[Observation { z: RangeBearing { range_m: r, bearing_rad: phi }, id: Some(5) }]).unwrap();
    let s = ekf.config().sensor;
    let a = theta + phi;
    let rot = nalgebra::Matrix2::new(a.cos(), -a.sin(), a.sin(), a.cos());
    let expected = rot
        * nalgebra::Matrix2::new(s.range_std_m.powi(2), 0.0, 0.0, (r * s.bearing_std_rad).powi(2))
        * rot.transpose();
    let lm = ekf.landmark(5).unwrap();
    assert!((lm.cov - expected).abs().max() < 1e-15, "{} vs {}", lm.cov, expected);
    assert!((lm.mean - Vector2::new(2.0 + r * a.cos(), 3.0 + r * a.sin())).norm() < 1e-12);
    assert_eq!(ekf.covariance().view((0, 3), (3, 2)).amax(), 0.0);
}

/// (d) a mixed batch — two re-observations, one new landmark, and a second sighting of that
/// new landmark in the same scan — equals one Gauss–Newton step of the information form:
/// prior information `P⁻¹` over the old state, zero information on the new landmark, plus
/// `Σ Hᵢᵀ Q⁻¹ Hᵢ` for *all four* measurements linearized at the pre-update mean (the new
/// landmark at `g(μ_x, z₁)`): `P' = Λ'⁻¹`, `μ' = μ_lin + Λ'⁻¹ Σ Hᵢᵀ Q⁻¹ νᵢ`.
#[test]
fn batch_with_new_landmark_equals_information_form() {
    let mut ekf = seasoned_filter();
    let (mu, p) = snapshot(&ekf);
    let n = mu.len();
    let sensor = ekf.config().sensor;
    let pose = pose_of(&mu);
    let obs = [known(0, 2.2, -14.0), known(9, 5.0, 60.0), known(3, 7.1, 178.0), known(9, 5.1, 59.0)];
    let m_new = sensor.inverse(&pose, &obs[1].z);
    let mut mu_lin = DVector::zeros(n + 2);
    mu_lin.rows_mut(0, n).copy_from(&mu);
    mu_lin[n] = m_new.x;
    mu_lin[n + 1] = m_new.y;

    let mut info = DMatrix::zeros(n + 2, n + 2);
    info.view_mut((0, 0), (n, n)).copy_from(&p.clone().try_inverse().unwrap());
    let mut info_vec = DVector::zeros(n + 2);
    let q_inv = sensor.noise().try_inverse().unwrap();
    for o in &obs {
        let i = if o.id == Some(9) { n } else { ekf.state_index(o.id.unwrap()).unwrap() };
        let m = Vector2::new(mu_lin[i], mu_lin[i + 1]);
        let (h_x, h_m) = sensor.jacobians(&pose, &m).unwrap();
        let mut h = DMatrix::zeros(2, n + 2);
        h.view_mut((0, 0), (2, 3)).copy_from(&h_x);
        h.view_mut((0, i), (2, 2)).copy_from(&h_m);
        let q_inv = DMatrix::from_column_slice(2, 2, q_inv.as_slice());
        info += h.transpose() * &q_inv * &h;
        let nu = sensor.innovation(&o.z, &sensor.predict(&pose, &m));
        info_vec += h.transpose() * &q_inv * DVector::from_column_slice(nu.as_slice());
    }
    let p_expected = info.try_inverse().unwrap();
    let mut mu_expected = &mu_lin + &p_expected * info_vec;
    mu_expected[2] = wrap_angle(mu_expected[2]);

    ekf.update(&obs).unwrap();
    let (mu2, p2) = snapshot(&ekf);
    assert!(mean_error(&mu2, &mu_expected) < 1e-9, "mean differs by {}", mean_error(&mu2, &mu_expected));
    assert_close(&p2, &p_expected, 1e-8, "covariance vs information form");
}
