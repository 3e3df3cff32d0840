//! SEIF properties: block formulas against the textbook full-matrix ones, PCG marginals
//! against a dense inverse, mean recovery by relaxation, the sparsity invariant, input
//! validation, and bookkeeping.

mod seif_common;

use fleetmap_slam::seif::{SeifConfig, SeifSlam, Sparsification};
use fleetmap_slam::{
    Association, Estimator, LandmarkId, Observation, Pose2, RangeBearing, SlamError, VelocityControl,
    wrap_angle,
};
use nalgebra::{DMatrix, DVector, Matrix3, Vector2};
use seif_common::{Scenario, Truth};

fn config_for(scenario: &Scenario) -> SeifConfig {
    SeifConfig {
        motion: scenario.motion,
        sensor: scenario.sensor,
        initial_pose: scenario.start,
        ..SeifConfig::default()
    }
}

/// Runs `steps` predict/update steps of the circle scenario, calling `check` after each call.
fn drive(
    seif: &mut SeifSlam,
    scenario: &Scenario,
    truth: &mut Truth,
    steps: usize,
    mut check: impl FnMut(&SeifSlam),
) {
    for _ in 0..steps {
        truth.step(scenario, &scenario.control, scenario.dt_s);
        seif.predict(&scenario.control, scenario.dt_s).unwrap();
        check(seif);
        let observations = truth.observe(scenario);
        seif.update(&observations).unwrap();
        check(seif);
    }
}

/// State rows of the landmarks `ids` in a dense export (landmark `i` at `3 + 2i`).
fn rows_of(all: &[LandmarkId], ids: &[LandmarkId]) -> Vec<usize> {
    ids.iter()
        .flat_map(|id| {
            let i = all.iter().position(|a| a == id).unwrap();
            [3 + 2 * i, 4 + 2 * i]
        })
        .collect()
}

/// `M − M F (Fᵀ M F)⁻¹ Fᵀ M`: marginalizes the rows/columns `idx` out of the information
/// matrix `M` (they become zero), with `F` the selection of `idx`.
fn marginalize(m: &DMatrix<f64>, idx: &[usize]) -> DMatrix<f64> {
    let n = m.nrows();
    let mut f = DMatrix::zeros(n, idx.len());
    for (c, &r) in idx.iter().enumerate() {
        f[(r, c)] = 1.0;
    }
    let ftmf = f.transpose() * m * &f;
    let inv = ftmf.cholesky().expect("marginalized block must be positive definite").inverse();
    m - m * &f * inv * f.transpose() * m
}

/// Largest `|a_ij − b_ij| / √(Ω_ii Ω_jj)`: differences relative to the diagonal scale of
/// `scale` (the information matrix mixes m, rad and very different magnitudes).
fn scaled_difference(a: &DMatrix<f64>, b: &DMatrix<f64>, scale: &DMatrix<f64>) -> f64 {
    let mut worst: f64 = 0.0;
    for i in 0..a.nrows() {
        for j in 0..a.ncols() {
            let s = (scale[(i, i)] * scale[(j, j)]).sqrt();
            worst = worst.max((a[(i, j)] - b[(i, j)]).abs() / s);
        }
    }
    worst
}

/// `|a_i − b_i| / √Ω_ii`.
fn scaled_vector_difference(a: &DVector<f64>, b: &DVector<f64>, scale: &DMatrix<f64>) -> f64 {
    (0..a.len()).map(|i| (a[i] - b[i]).abs() / scale[(i, i)].sqrt()).fold(0.0, f64::max)
}

#[test]
fn thrun_sparsification_matches_the_dense_textbook_formula() {
    let scenario = Scenario::circle(16, 3);
    let mut seif = SeifSlam::new(SeifConfig { sparsify: false, ..config_for(&scenario) }).unwrap();
    let mut truth = Truth::new(&scenario, 3);
    drive(&mut seif, &scenario, &mut truth, 80, |_| {});
    seif.recover_mean_exact().unwrap();
    let active_before = seif.active_landmarks();
    assert!(active_before.len() >= 8, "need a dense robot row to sparsify, got {}", active_before.len());
    let before = seif.dense_information();
    seif.sparsify_to(3).unwrap();
    let after = seif.dense_information();
    let kept = seif.active_landmarks();
    assert_eq!(kept.len(), 3);
    let dropped: Vec<LandmarkId> = active_before.iter().copied().filter(|id| !kept.contains(id)).collect();

    // Probabilistic Robotics ch. 12, SEIF sparsification: Ω⁰ = Ω restricted to (x, m⁺, m⁰) (m⁻ = 0),
    // Ω¹ = Ω⁰ with m⁰ marginalized, Ω² = Ω⁰ with x and m⁰ marginalized, Ω³ = Ω with x
    // marginalized; Ω̃ = Ω¹ − Ω² + Ω³, ξ̃ = ξ + (Ω̃ − Ω)μ.
    let omega = &before.omega;
    let n = omega.nrows();
    let b_rows = rows_of(&before.ids, &dropped);
    let mut s_rows: Vec<usize> = vec![0, 1, 2];
    s_rows.extend(rows_of(&before.ids, &kept));
    s_rows.extend(&b_rows);
    let mut omega_s = DMatrix::zeros(n, n);
    for &i in &s_rows {
        for &j in &s_rows {
            omega_s[(i, j)] = omega[(i, j)];
        }
    }
    let omega1 = marginalize(&omega_s, &b_rows);
    let mut xb_rows = vec![0, 1, 2];
    xb_rows.extend(&b_rows);
    let omega2 = marginalize(&omega_s, &xb_rows);
    let omega3 = marginalize(omega, &[0, 1, 2]);
    let expected = &omega1 - &omega2 + &omega3;
    let expected_xi = &before.xi + (&expected - omega) * &before.mean;

    let d_omega = scaled_difference(&after.omega, &expected, omega);
    let d_xi = scaled_vector_difference(&after.xi, &expected_xi, omega);
    assert!(d_omega < 1e-9, "Ω̃ differs from the textbook formula by {d_omega:e}");
    assert!(d_xi < 1e-9, "ξ̃ differs from the textbook formula by {d_xi:e}");
    // The deactivated landmarks have no robot link left, and the mean is kept.
    for &r in &b_rows {
        for c in 0..3 {
            assert_eq!(after.omega[(r, c)], 0.0);
        }
    }
    assert_eq!(after.mean, before.mean);
    assert_eq!(seif.sparsification_counts().thrun, 1);
}

#[test]
fn motion_update_matches_thrun_psi_lambda_kappa_formula_and_touches_only_active_blocks() {
    let scenario = Scenario::circle(16, 4);
    let mut seif = SeifSlam::new(SeifConfig { max_active_landmarks: 4, ..config_for(&scenario) }).unwrap();
    let mut truth = Truth::new(&scenario, 4);
    drive(&mut seif, &scenario, &mut truth, 60, |_| {});
    // Move on until the heading is away from ±π, so that the post-step wrap does not apply.
    while seif.pose().theta.abs() > 2.5 {
        drive(&mut seif, &scenario, &mut truth, 1, |_| {});
    }
    seif.recover_mean_exact().unwrap();
    let before = seif.dense_information();
    let active = seif.active_landmarks();
    assert!(!active.is_empty() && active.len() < before.ids.len());
    let pose = seif.pose();
    let u = VelocityControl { v_mps: 0.9, omega_radps: -0.3 };
    let dt = 0.2;
    seif.predict(&u, dt).unwrap();
    let after = seif.dense_information();

    // Probabilistic Robotics ch. 12 / Thrun et al. 2004, SEIF motion update (the brief's form).
    let motion = &scenario.motion;
    let g = motion.jacobian_state(&pose, &u, dt);
    let r = motion.process_covariance(&pose, &u, dt);
    let predicted = motion.predict(&pose, &u, dt);
    let delta = nalgebra::Vector3::new(
        predicted.x - pose.x,
        predicted.y - pose.y,
        wrap_angle(predicted.theta - pose.theta),
    );
    let omega = &before.omega;
    let n = omega.nrows();
    let mut fx = DMatrix::zeros(3, n);
    for i in 0..3 {
        fx[(i, i)] = 1.0;
    }
    let small_delta = g - Matrix3::identity();
    let inner = (Matrix3::identity() + small_delta).try_inverse().unwrap() - Matrix3::identity();
    let inner = DMatrix::from_column_slice(3, 3, inner.as_slice());
    let psi = fx.transpose() * inner * &fx;
    let lambda = psi.transpose() * omega + omega * &psi + psi.transpose() * omega * &psi;
    let phi = omega + &lambda;
    let r_inv = DMatrix::from_column_slice(3, 3, r.try_inverse().unwrap().as_slice());
    let kappa =
        &phi * fx.transpose() * (r_inv + &fx * &phi * fx.transpose()).try_inverse().unwrap() * &fx * &phi;
    let omega_bar = &phi - &kappa;
    let delta_full = fx.transpose() * DVector::from_column_slice(delta.as_slice());
    let xi_bar = &before.xi + (&lambda - &kappa) * &before.mean + &omega_bar * &delta_full;
    let mean_bar = &before.mean + &delta_full;

    let d_omega = scaled_difference(&after.omega, &omega_bar, &omega_bar);
    let d_xi = scaled_vector_difference(&after.xi, &xi_bar, &omega_bar);
    let d_mean = (&after.mean - &mean_bar).amax();
    assert!(d_omega < 1e-9, "Ω̄ differs from Thrun's formula by {d_omega:e}");
    assert!(d_xi < 1e-7, "ξ̄ differs from Thrun's formula by {d_xi:e}");
    assert!(d_mean < 1e-12, "μ̄ differs by {d_mean:e}");
    // Rows of passive landmarks are bit-for-bit untouched.
    let active_rows = rows_of(&before.ids, &active);
    for i in 0..before.ids.len() {
        let row = 3 + 2 * i;
        if active_rows.contains(&row) {
            continue;
        }
        for rr in [row, row + 1] {
            for c in 0..n {
                assert_eq!(after.omega[(rr, c)], before.omega[(rr, c)], "passive row {rr} changed");
            }
            assert_eq!(after.xi[rr], before.xi[rr]);
        }
    }
}

#[test]
fn pcg_marginals_and_exact_mean_match_the_dense_inverse() {
    let scenario = Scenario::circle(18, 5);
    let mut seif = SeifSlam::new(SeifConfig { max_active_landmarks: 4, ..config_for(&scenario) }).unwrap();
    let mut truth = Truth::new(&scenario, 5);
    drive(&mut seif, &scenario, &mut truth, 150, |_| {});
    let dense = seif.dense_information();
    let cov = dense.omega.clone().cholesky().unwrap().inverse();
    let scale = |a: f64, b: f64| (a * b).sqrt();
    let pose_cov = seif.pose_covariance();
    for i in 0..3 {
        for j in 0..3 {
            let d = (pose_cov[(i, j)] - cov[(i, j)]).abs() / scale(cov[(i, i)], cov[(j, j)]);
            assert!(d < 1e-9, "pose covariance ({i},{j}) off by {d:e} (relative)");
        }
    }
    for (k, &id) in dense.ids.iter().enumerate() {
        let o = 3 + 2 * k;
        let est = seif.landmark(id).unwrap();
        for i in 0..2 {
            for j in 0..2 {
                let want = cov[(o + i, o + j)];
                let d = (est.cov[(i, j)] - want).abs() / scale(cov[(o + i, o + i)], cov[(o + j, o + j)]);
                assert!(d < 1e-9, "landmark {id} covariance ({i},{j}) off by {d:e} (relative)");
            }
        }
    }
    // The batched form (all landmarks, eight per PCG run) agrees too.
    for (k, est) in seif.landmarks().iter().enumerate() {
        assert_eq!(est.id, dense.ids[k]);
        let o = 3 + 2 * k;
        let want = cov.fixed_view::<2, 2>(o, o);
        let d = (est.cov - want).abs().max() / want.abs().max();
        assert!(d < 1e-9, "batched covariance of landmark {} off by {d:e} (relative)", est.id);
    }
    let exact_mean = dense.omega.clone().cholesky().unwrap().solve(&dense.xi);
    let report = seif.recover_mean_exact().unwrap();
    let recovered = seif.dense_information().mean;
    let d = (&recovered - &exact_mean).amax();
    assert!(d < 1e-9, "PCG mean differs from the dense solve by {d:e} ({report:?})");
}

/// ½μᵀΩμ − ξᵀμ, which block Gauss–Seidel decreases monotonically.
fn energy(seif: &SeifSlam) -> f64 {
    let d = seif.dense_information();
    0.5 * d.mean.dot(&(&d.omega * &d.mean)) - d.xi.dot(&d.mean)
}

#[test]
fn amortized_relaxation_tracks_and_converges_to_the_exact_mean() {
    let scenario = Scenario::circle(30, 6);
    let mut seif = SeifSlam::new(SeifConfig { max_active_landmarks: 4, ..config_for(&scenario) }).unwrap();
    let mut truth = Truth::new(&scenario, 6);
    // While running, the amortized robot mean lags the exact one by less than the robot's own
    // uncertainty (Mahalanobis distance < 1, checked every 10 steps on a clone): the
    // approximation error of the mean is small next to the error the filter reports. (Measured
    // on this run: ≈ 0.6 at worst, ≈ 0.1–0.3 typically; information from each update has to
    // travel along the chain of landmarks by Gauss–Seidel, which is slow on long chains.)
    let mut worst_normalized: f64 = 0.0;
    for step in 0..300 {
        drive(&mut seif, &scenario, &mut truth, 1, |_| {});
        if step % 10 == 9 {
            let mut exact = seif.clone();
            exact.recover_mean_exact().unwrap();
            let cov = exact.pose_covariance();
            let e = seif_common::pose_error(&seif.pose(), &exact.pose());
            worst_normalized =
                worst_normalized.max((e.transpose() * cov.try_inverse().unwrap() * e)[0].sqrt());
        }
    }
    println!("worst amortized-vs-exact robot mean error: {worst_normalized:.3} σ");
    assert!(worst_normalized < 1.0, "amortized robot mean is {worst_normalized} σ from the exact one");

    let mut exact = seif.clone();
    let report = exact.recover_mean_exact().unwrap();
    assert!(report.relative_residual <= fleetmap_slam::seif::SOLVE_RELATIVE_TOLERANCE, "{report:?}");
    let target = exact.dense_information().mean;
    let gap_of = |s: &SeifSlam| (&s.dense_information().mean - &target).amax();
    let initial_gap = gap_of(&seif);
    assert!(initial_gap > 1e-5, "nothing to converge: gap {initial_gap:e}");
    // Each block step minimizes the energy in its block, so the energy never rises; the gap
    // shrinks geometrically, but slowly (≈ ×0.8 per 1000 rounds here): the map's global
    // modes are only weakly constrained, which block Gauss–Seidel resolves slowly.
    let mut e_prev = energy(&seif);
    let mut rounds = 0;
    while gap_of(&seif) > 1e-7 && rounds < 300_000 {
        seif.relax(100);
        rounds += 100;
        let e = energy(&seif);
        assert!(
            e <= e_prev + 1e-12 * e_prev.abs(),
            "after {rounds} rounds: energy rose from {e_prev} to {e}"
        );
        e_prev = e;
    }
    let gap = gap_of(&seif);
    println!("relaxation: gap {initial_gap:e} → {gap:e} after {rounds} rounds");
    assert!(gap <= 1e-7, "relaxation did not converge: gap {initial_gap:e} → {gap:e} after {rounds} rounds");
}

#[test]
fn at_most_k_landmarks_are_linked_to_the_robot_after_every_call() {
    for (sparsification, k) in [
        (Sparsification::Relocation, 2),
        (Sparsification::Relocation, 3),
        (Sparsification::Thrun, 1),
        (Sparsification::Thrun, 3),
    ] {
        {
            let scenario = Scenario::circle(20, 8);
            let config = SeifConfig { max_active_landmarks: k, sparsification, ..config_for(&scenario) };
            let mut seif = SeifSlam::new(config).unwrap();
            let mut truth = Truth::new(&scenario, 8);
            let mut max_seen = 0;
            // 330 steps: a little over one lap, so every landmark is seen.
            drive(&mut seif, &scenario, &mut truth, 330, |s| {
                // Count robot–landmark blocks that are non-zero in the matrix itself.
                let d = s.dense_information();
                let linked: Vec<LandmarkId> = d
                    .ids
                    .iter()
                    .enumerate()
                    .filter(|(i, _)| (0..3).any(|r| (0..2).any(|c| d.omega[(r, 3 + 2 * i + c)] != 0.0)))
                    .map(|(_, &id)| id)
                    .collect();
                assert!(linked.len() <= k, "{sparsification:?} k={k}: {} landmarks linked", linked.len());
                let mut active = s.active_landmarks();
                active.sort_unstable();
                let mut linked = linked;
                linked.sort_unstable();
                assert_eq!(active, linked, "active list disagrees with the matrix");
                max_seen = max_seen.max(linked.len());
            });
            assert_eq!(max_seen, k, "{sparsification:?} k={k}: the bound was never reached");
            assert_eq!(seif.landmark_count(), 20);
        }
    }
}

fn snapshot(seif: &SeifSlam) -> impl PartialEq + std::fmt::Debug + use<> {
    let mut probe = seif.clone();
    (
        seif.dense_information(),
        seif.active_landmarks(),
        seif.sparsification_counts(),
        probe.take_changed(),
        seif.pose(),
    )
}

#[test]
fn bad_input_is_rejected_and_leaves_the_state_unchanged() {
    let scenario = Scenario::circle(12, 9);
    let mut seif = SeifSlam::new(SeifConfig { max_active_landmarks: 3, ..config_for(&scenario) }).unwrap();
    let mut truth = Truth::new(&scenario, 9);
    drive(&mut seif, &scenario, &mut truth, 50, |_| {});
    truth.step(&scenario, &scenario.control, scenario.dt_s);
    let good = truth.observe(&scenario);
    assert!(good.len() >= 2);
    let before = snapshot(&seif);

    let controls = [
        (VelocityControl { v_mps: f64::NAN, omega_radps: 0.1 }, 0.1),
        (VelocityControl { v_mps: 1.0, omega_radps: f64::INFINITY }, 0.1),
        (VelocityControl { v_mps: 1.0, omega_radps: 0.1 }, -0.1),
        (VelocityControl { v_mps: 1.0, omega_radps: 0.1 }, f64::NAN),
        (VelocityControl { v_mps: 1.0, omega_radps: 0.1 }, f64::INFINITY),
    ];
    for (u, dt) in controls {
        assert!(seif.predict(&u, dt).is_err(), "accepted u = {u:?}, dt = {dt}");
        assert_eq!(snapshot(&seif), before);
    }
    let z = |range_m, bearing_rad| RangeBearing { range_m, bearing_rad };
    let bad_observations = [
        Observation { z: z(f64::NAN, 0.1), id: Some(100) },
        Observation { z: z(-1.0, 0.1), id: Some(100) },
        Observation { z: z(2.0, f64::NEG_INFINITY), id: Some(100) },
        Observation { z: z(2.0, 0.1), id: None },
        // Finite but absurd: the information would overflow.
        Observation { z: z(1e300, 0.1), id: Some(999) },
    ];
    for bad in bad_observations {
        // Alone, and after valid observations in the same batch: nothing may be applied.
        let mut batch = good.clone();
        batch.push(bad);
        assert!(seif.update(&[bad]).is_err(), "accepted {bad:?}");
        assert!(seif.update(&batch).is_err(), "accepted a batch with {bad:?}");
        assert_eq!(snapshot(&seif), before);
    }
    let unknown_error = seif.update(&[Observation { z: z(2.0, 0.1), id: None }]).unwrap_err();
    assert!(
        matches!(unknown_error, SlamError::InvalidMeasurement(ref m) if m.contains("known correspondences"))
    );

    // The filter still works afterwards.
    seif.predict(&scenario.control, scenario.dt_s).unwrap();
    seif.update(&good).unwrap();
}

#[test]
fn invalid_configurations_are_rejected() {
    let base = SeifConfig::default();
    let bad = [
        SeifConfig { initial_pose_cov: Matrix3::zeros(), ..base },
        SeifConfig { initial_pose_cov: Matrix3::identity() * f64::NAN, ..base },
        SeifConfig { initial_pose_cov: Matrix3::new(1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), ..base },
        SeifConfig { max_active_landmarks: 0, ..base },
        // Relocation re-attaches the robot to >= 2 landmarks.
        SeifConfig { max_active_landmarks: 1, ..base },
        SeifConfig { relaxation_sweeps: 0, ..base },
        SeifConfig { initial_pose: Pose2 { x: f64::NAN, y: 0.0, theta: 0.0 }, ..base },
        SeifConfig {
            motion: fleetmap_slam::VelocityMotionModel {
                pose_std_per_sqrt_s: [0.0, 0.01, 0.01],
                ..base.motion
            },
            ..base
        },
        SeifConfig { sensor: fleetmap_slam::RangeBearingModel { range_std_m: 0.0, ..base.sensor }, ..base },
    ];
    for config in bad {
        assert!(SeifSlam::new(config).is_err(), "accepted {config:?}");
    }
    assert!(SeifSlam::new(SeifConfig { relaxation_sweeps: 0, exact_mean_recovery: true, ..base }).is_ok());
    assert!(
        SeifSlam::new(SeifConfig { max_active_landmarks: 1, sparsification: Sparsification::Thrun, ..base })
            .is_ok()
    );
}

#[test]
fn zero_time_step_is_the_identity() {
    let scenario = Scenario::circle(12, 10);
    let mut seif = SeifSlam::new(config_for(&scenario)).unwrap();
    let mut truth = Truth::new(&scenario, 10);
    drive(&mut seif, &scenario, &mut truth, 20, |_| {});
    let before = snapshot(&seif);
    seif.predict(&VelocityControl { v_mps: 3.0, omega_radps: 1.0 }, 0.0).unwrap();
    assert_eq!(snapshot(&seif), before);
}

#[test]
fn associations_and_changed_landmarks_are_reported() {
    let mut seif = SeifSlam::new(SeifConfig::default()).unwrap();
    let obs =
        |id, range_m, bearing_rad| Observation { z: RangeBearing { range_m, bearing_rad }, id: Some(id) };
    let report =
        seif.update(&[obs(7, 2.0, 0.3), obs(3, 1.5, -0.5), obs(7, 2.01, 0.31), obs(5, 0.0, 0.0)]).unwrap();
    assert_eq!(
        report.associations,
        vec![Association::New(7), Association::New(3), Association::Matched(7), Association::Rejected]
    );
    assert_eq!(seif.landmark_ids(), vec![7, 3]);
    assert_eq!(seif.take_changed(), vec![3, 7]);
    assert_eq!(seif.take_changed(), Vec::<LandmarkId>::new());
    seif.predict(&VelocityControl { v_mps: 0.5, omega_radps: 0.0 }, 0.1).unwrap();
    let report = seif.update(&[obs(3, 1.45, -0.52), obs(3, 1.46, -0.51)]).unwrap();
    assert_eq!(report.associations, vec![Association::Matched(3), Association::Matched(3)]);
    assert_eq!(seif.take_changed(), vec![3]);
    // Mean from the inverse model at a known start: the first sighting is reproduced.
    let lm = seif.landmark(7).unwrap();
    assert!((lm.mean - Vector2::new(2.0 * 0.3f64.cos(), 2.0 * 0.3f64.sin())).norm() < 0.02);
    assert!(seif.information_block(7).unwrap().cholesky().is_some());
    assert!(seif.information_block(99).is_none() && seif.landmark(99).is_none());
    assert_eq!(seif.name(), "seif");
}

#[test]
fn heading_stays_wrapped_over_many_turns() {
    let scenario = Scenario::circle(12, 11);
    let mut seif = SeifSlam::new(config_for(&scenario)).unwrap();
    let mut truth = Truth::new(&scenario, 11);
    // 700 steps at 0.02 rad/step ≈ 2.2 turns.
    drive(&mut seif, &scenario, &mut truth, 700, |s| {
        let theta = s.dense_information().mean[2];
        assert!((-std::f64::consts::PI..std::f64::consts::PI).contains(&theta), "θ = {theta}");
    });
    let e = seif_common::pose_error(&seif.pose(), &truth.pose);
    assert!(e.norm() < 0.5, "lost track over several turns: error {e}");
}
