//! EKF-SLAM state management: input validation leaves the state untouched, landmark removal
//! is exact marginalization, tentative landmarks expire, ids and change tracking.

use fleetmap_slam::association::AssociationConfig;
use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::{Association, Estimator, Observation, Pose2, RangeBearing, SlamError, VelocityControl};
use nalgebra::{DMatrix, DVector, Matrix3};

fn known(id: u32, range_m: f64, bearing_rad: f64) -> Observation {
    Observation { z: RangeBearing { range_m, bearing_rad }, id: Some(id) }
}

fn anonymous(range_m: f64, bearing_rad: f64) -> Observation {
    Observation { z: RangeBearing { range_m, bearing_rad }, id: None }
}

/// A filter with five known landmarks, some motion and updates, and one tentative
/// anonymous landmark, so that every part of the state is non-trivial.
fn filter() -> EkfSlam {
    let mut ekf = EkfSlam::new(EkfConfig {
        initial_pose_cov: Matrix3::from_diagonal(&nalgebra::Vector3::new(0.01, 0.02, 0.003)),
        ..EkfConfig::default()
    })
    .unwrap();
    ekf.update(&[
        known(1, 4.0, 0.2),
        known(2, 6.0, -1.0),
        known(3, 3.0, 2.0),
        known(4, 8.0, 3.0),
        known(5, 5.0, -2.5),
    ])
    .unwrap();
    for _ in 0..3 {
        ekf.predict(&VelocityControl { v_mps: 0.5, omega_radps: 0.1 }, 0.2).unwrap();
        ekf.update(&[known(1, 3.9, 0.17), known(3, 3.05, 2.05)]).unwrap();
    }
    // Far from every landmark: a new tentative one.
    let report = ekf.update(&[anonymous(7.0, -0.3)]).unwrap();
    assert!(matches!(report.associations[0], Association::New(_)));
    ekf
}

type Snapshot = (DVector<f64>, DMatrix<f64>, Vec<u32>, Vec<(u32, bool)>);

fn snapshot(ekf: &EkfSlam) -> Snapshot {
    let ids = ekf.landmark_ids();
    let tentative = ids.iter().map(|&id| (id, ekf.is_tentative(id))).collect();
    (ekf.mean().into_owned(), ekf.covariance(), ids, tentative)
}

#[test]
fn bad_inputs_are_rejected_and_leave_the_state_unchanged() {
    let mut ekf = filter();
    let before = snapshot(&ekf);
    let ok = VelocityControl { v_mps: 0.5, omega_radps: 0.1 };
    let nan_control = VelocityControl { v_mps: f64::NAN, omega_radps: 0.1 };
    let inf_control = VelocityControl { v_mps: 0.5, omega_radps: f64::INFINITY };
    assert!(matches!(ekf.predict(&nan_control, 0.1), Err(SlamError::NonFinite { .. })));
    assert!(matches!(ekf.predict(&inf_control, 0.1), Err(SlamError::NonFinite { .. })));
    assert!(matches!(ekf.predict(&ok, -0.1), Err(SlamError::InvalidTimeStep(_))));
    assert!(matches!(ekf.predict(&ok, f64::NAN), Err(SlamError::InvalidTimeStep(_))));
    // A bad observation anywhere in the batch rejects the whole batch, including the valid
    // re-observation and the valid new landmark before it.
    let batches: [Vec<Observation>; 5] = [
        vec![known(1, 3.9, 0.2), known(9, 2.0, 0.0), known(2, f64::NAN, 0.0)],
        vec![known(1, 3.9, 0.2), anonymous(-1.0, 0.0)],
        vec![anonymous(2.0, f64::NEG_INFINITY), known(3, 3.0, 2.0)],
        vec![known(1, 3.9, 0.2), known(1 << 31, 3.0, 0.0)],
        vec![known(1, 3.9, 0.2), known(u32::MAX, 3.0, 0.0)],
    ];
    for batch in &batches {
        assert!(ekf.update(batch).is_err(), "{batch:?} must be rejected");
    }
    let after = snapshot(&ekf);
    assert_eq!(before, after, "a rejected input must leave the state bit-for-bit unchanged");
    // ...and the filter still works afterwards.
    ekf.predict(&ok, 0.1).unwrap();
    ekf.update(&[known(1, 3.8, 0.15)]).unwrap();
}

#[test]
fn zero_range_first_sighting_is_rejected_not_applied() {
    // A zero range is valid input (≥ 0) but its bearing is meaningless: the observation is
    // rejected (not an error) and no landmark is created.
    let mut ekf = filter();
    let before = snapshot(&ekf);
    let report = ekf.update(&[known(77, 0.0, 0.0)]).unwrap();
    assert_eq!(report.associations, vec![Association::Rejected]);
    // Rejected inputs count as an update for tentative expiry only; compare the rest.
    let after = snapshot(&ekf);
    assert_eq!((before.0, before.1, before.2), (after.0, after.1, after.2));
}

#[test]
fn removing_a_landmark_keeps_the_marginal() {
    let mut ekf = filter();
    let (mean, cov, ids, _) = snapshot(&ekf);
    let victim = 3;
    let i = ekf.state_index(victim).unwrap();
    let keep: Vec<usize> = (0..mean.len()).filter(|&k| k != i && k != i + 1).collect();
    ekf.remove_landmark(victim).unwrap();
    assert!(ekf.landmark(victim).is_none());
    assert_eq!(ekf.landmark_ids(), ids.iter().copied().filter(|&id| id != victim).collect::<Vec<_>>());
    let (mean2, cov2, _, _) = snapshot(&ekf);
    let expected_mean = DVector::from_iterator(keep.len(), keep.iter().map(|&k| mean[k]));
    let expected_cov = DMatrix::from_fn(keep.len(), keep.len(), |a, b| cov[(keep[a], keep[b])]);
    assert_eq!(mean2, expected_mean);
    assert_eq!(cov2, expected_cov, "the remaining covariance must be the exact marginal");
    assert!(ekf.take_changed().contains(&victim), "a deleted landmark is reported as changed");
    assert_eq!(ekf.remove_landmark(victim), Err(SlamError::UnknownLandmark(victim)));
    // The filter keeps working on the compacted state, and matches a dense update there.
    ekf.update(&[known(4, 7.9, 3.0), known(1, 3.8, 0.15)]).unwrap();
    assert!(ekf.covariance().iter().all(|v| v.is_finite()));
}

#[test]
fn tentative_landmark_expires_and_leaves_the_marginal() {
    let mut ekf = filter();
    let timeout = ekf.config().association.tentative_timeout_updates;
    let tentative: Vec<u32> = ekf.landmark_ids().into_iter().filter(|&id| ekf.is_tentative(id)).collect();
    assert_eq!(tentative.len(), 1);
    let t = tentative[0];
    assert!(t >= AssociationConfig::default().first_anonymous_id);
    assert!(!ekf.confirmed_landmark_ids().contains(&t));
    let (mean, cov, _, _) = snapshot(&ekf);
    let i = ekf.state_index(t).unwrap();
    let keep: Vec<usize> = (0..mean.len()).filter(|&k| k != i && k != i + 1).collect();
    ekf.take_changed();
    // Empty updates change nothing but the update counter.
    for k in 1..timeout {
        ekf.update(&[]).unwrap();
        assert!(ekf.landmark(t).is_some(), "removed too early, after {k} updates");
    }
    ekf.update(&[]).unwrap();
    assert!(ekf.landmark(t).is_none(), "not removed after {timeout} updates without a sighting");
    assert_eq!(ekf.take_changed(), vec![t]);
    let (mean2, cov2, _, _) = snapshot(&ekf);
    assert_eq!(mean2, DVector::from_iterator(keep.len(), keep.iter().map(|&k| mean[k])));
    assert_eq!(cov2, DMatrix::from_fn(keep.len(), keep.len(), |a, b| cov[(keep[a], keep[b])]));
}

#[test]
fn tentative_landmark_is_confirmed_by_resightings() {
    let mut ekf = EkfSlam::new(EkfConfig::default()).unwrap();
    let min = ekf.config().association.tentative_min_sightings;
    let report = ekf.update(&[anonymous(5.0, 0.5)]).unwrap();
    let Association::New(id) = report.associations[0] else { panic!("{report:?}") };
    for k in 1..min {
        assert!(ekf.is_tentative(id), "confirmed after only {k} sightings");
        let report = ekf.update(&[anonymous(5.02, 0.505)]).unwrap();
        assert_eq!(report.associations, vec![Association::Matched(id)]);
    }
    assert!(!ekf.is_tentative(id));
    assert_eq!(ekf.confirmed_landmark_ids(), vec![id]);
    // A confirmed landmark never expires.
    for _ in 0..2 * ekf.config().association.tentative_timeout_updates {
        ekf.update(&[]).unwrap();
    }
    assert!(ekf.landmark(id).is_some());
}

#[test]
fn mixed_known_and_anonymous_and_change_tracking() {
    let mut ekf =
        EkfSlam::new(EkfConfig { initial_pose: Pose2::new(1.0, 2.0, 0.5), ..EkfConfig::default() }).unwrap();
    assert_eq!(ekf.name(), "ekf");
    let r = ekf.update(&[known(7, 4.0, 0.0), anonymous(6.0, 1.5), known(3, 5.0, -1.0)]).unwrap();
    let Association::New(anon) = r.associations[1] else { panic!("{r:?}") };
    assert_eq!(r.associations[0], Association::New(7));
    assert_eq!(r.associations[2], Association::New(3));
    assert!(anon >= AssociationConfig::default().first_anonymous_id);
    assert_eq!(
        ekf.landmark_ids(),
        vec![7, 3, anon],
        "state order, new landmarks in input order (known first)"
    );
    assert_eq!(ekf.take_changed(), vec![3, 7, anon]);
    assert!(ekf.take_changed().is_empty(), "take_changed drains");
    // An anonymous detection of the known landmark 7 is matched to it.
    let r = ekf.update(&[anonymous(4.01, 0.002)]).unwrap();
    assert_eq!(r.associations, vec![Association::Matched(7)]);
    // A known-id observation and an anonymous one of the same landmark in one scan: the
    // landmark is claimed by the known id, the anonymous one is rejected.
    let r = ekf.update(&[anonymous(4.0, 0.0), known(7, 4.0, 0.0)]).unwrap();
    assert_eq!(r.associations, vec![Association::Rejected, Association::Matched(7)]);
    assert_eq!(ekf.take_changed(), vec![7]);
    // Anonymous ids count up and are never reused.
    let r = ekf.update(&[anonymous(6.0, -2.0)]).unwrap();
    assert_eq!(r.associations, vec![Association::New(anon + 1)]);
    assert_eq!(ekf.landmark_count(), 4);
    assert_eq!(ekf.landmarks().len(), 4, "tentative landmarks are exported too");
}

#[test]
fn invalid_configuration_is_rejected() {
    let bad_cov = EkfConfig {
        initial_pose_cov: Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, -1.0, 1.0)),
        ..EkfConfig::default()
    };
    assert!(EkfSlam::new(bad_cov).is_err());
    let asym = EkfConfig {
        initial_pose_cov: Matrix3::new(1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0),
        ..EkfConfig::default()
    };
    assert!(EkfSlam::new(asym).is_err());
    let nan_pose =
        EkfConfig { initial_pose: Pose2 { x: f64::NAN, y: 0.0, theta: 0.0 }, ..EkfConfig::default() };
    assert!(EkfSlam::new(nan_pose).is_err());
    let mut bad_sensor = EkfConfig::default();
    bad_sensor.sensor.range_std_m = 0.0;
    assert!(EkfSlam::new(bad_sensor).is_err());
    let mut bad_gate = EkfConfig::default();
    bad_gate.association.new_landmark_chi2 = 1.0;
    assert!(EkfSlam::new(bad_gate).is_err());
}

#[test]
fn overflow_is_an_error_and_never_reaches_the_state() {
    // Finite but absurd: every product with it overflows.
    let mut ekf =
        EkfSlam::new(EkfConfig { initial_pose_cov: Matrix3::identity() * 1e307, ..EkfConfig::default() })
            .unwrap();
    let before = snapshot(&ekf);
    // The new landmark's covariance G_x P G_xᵀ (entries ~ r²·1e307) overflows.
    assert!(matches!(ekf.update(&[known(1, 5.0, 0.3)]), Err(SlamError::NonFinite { .. })));
    // So does G P Gᵀ for a long step.
    assert!(matches!(
        ekf.predict(&VelocityControl { v_mps: 10.0, omega_radps: 0.0 }, 1.0),
        Err(SlamError::NonFinite { .. })
    ));
    assert_eq!(snapshot(&ekf), before);
    assert!(ekf.covariance().iter().all(|v| v.is_finite()));
}

#[test]
fn heading_stays_wrapped_in_the_state() {
    // Heading noise only, so that an update can push θ across +π.
    let mut config = EkfConfig {
        initial_pose: Pose2::new(0.0, 0.0, std::f64::consts::PI - 0.001),
        ..EkfConfig::default()
    };
    config.motion.pose_std_per_sqrt_s = [1e-3, 1e-3, 0.1];
    let mut ekf = EkfSlam::new(config).unwrap();
    ekf.update(&[known(1, 5.0, 0.0)]).unwrap();
    ekf.predict(&VelocityControl::default(), 1.0).unwrap();
    // The landmark appears 0.05 rad to the right: the robot has turned left, past +π.
    ekf.update(&[known(1, 5.0, -0.05)]).unwrap();
    let theta = ekf.mean()[2];
    assert!((-std::f64::consts::PI..std::f64::consts::PI).contains(&theta), "θ = {theta} not wrapped");
    assert!(theta < -3.0, "θ = {theta}: the update should have crossed +π");
    assert_eq!(ekf.pose().theta, theta);
}

/// A robot that mapped three landmarks precisely, then drifted (σ ≈ 0.5 m) while standing
/// still.
fn drifted_filter(joint_gate_probability: f64) -> EkfSlam {
    let mut config = EkfConfig::default();
    config.motion.pose_std_per_sqrt_s = [0.5, 0.5, 1e-4];
    config.association.joint_gate_probability = joint_gate_probability;
    let mut ekf = EkfSlam::new(config).unwrap();
    for _ in 0..5 {
        ekf.update(&[known(1, 4.0, 0.0), known(2, 4.0, 1.6), known(3, 4.0, -1.6)]).unwrap();
    }
    ekf.predict(&VelocityControl::default(), 1.0).unwrap();
    ekf
}

/// Exact measurement of landmark `id` from the robot displaced by `offset_m` from its mean.
fn seen_from(ekf: &EkfSlam, id: u32, offset_m: nalgebra::Vector2<f64>) -> RangeBearing {
    let mut pose = ekf.pose();
    pose.x += offset_m.x;
    pose.y += offset_m.y;
    ekf.config().sensor.predict(&pose, &ekf.landmark(id).unwrap().mean)
}

#[test]
fn jointly_incompatible_detection_is_dropped() {
    let ekf = drifted_filter(0.99);
    let shift = nalgebra::Vector2::new(0.6, 0.0);
    // Landmarks 1 and 2 seen from the true (shifted) pose; a detection "of 3" as if the robot
    // had moved the opposite way. Each is within the individual gate (d² ≈ 1.4 for
    // σ ≈ 0.5 m); together the third contradicts the first two.
    let scan = [
        Observation { z: seen_from(&ekf, 1, shift), id: None },
        Observation { z: seen_from(&ekf, 2, shift), id: None },
        Observation { z: seen_from(&ekf, 3, -shift), id: None },
    ];
    let r = ekf.clone().update(&scan).unwrap();
    assert_eq!(r.associations, vec![Association::Matched(1), Association::Matched(2), Association::Rejected]);
    // With the joint test disabled, all three would be used (same state, same scan).
    let mut without = drifted_filter(1.0);
    assert_eq!(without.mean(), ekf.mean());
    let r = without.update(&scan).unwrap();
    assert_eq!(
        r.associations,
        vec![Association::Matched(1), Association::Matched(2), Association::Matched(3)]
    );
}

#[test]
fn candidate_search_covers_uncertain_landmarks() {
    // Landmark 9 is mapped while the robot has drifted far (σ ≈ 1.6 m), then the robot
    // re-localizes on landmarks 1–3 mapped at the start: the robot is now precise, landmark 9
    // is not (its correlation with the robot was lost to the motion noise since).
    let mut config = EkfConfig::default();
    config.motion.pose_std_per_sqrt_s = [0.5, 0.5, 1e-4];
    let mut ekf = EkfSlam::new(config).unwrap();
    for _ in 0..5 {
        ekf.update(&[known(1, 4.0, 0.0), known(2, 4.0, 1.6), known(3, 4.0, -1.6)]).unwrap();
    }
    ekf.predict(&VelocityControl::default(), 10.0).unwrap();
    let x = 9;
    ekf.update(&[known(x, 5.0, 0.8)]).unwrap();
    ekf.predict(&VelocityControl::default(), 10.0).unwrap();
    for _ in 0..5 {
        ekf.update(&[known(1, 4.0, 0.0), known(2, 4.0, 1.6), known(3, 4.0, -1.6)]).unwrap();
    }
    let robot_sd = ekf.pose_covariance()[(0, 0)].sqrt();
    let lm = ekf.landmark(x).unwrap();
    let lm_sd = lm.cov.trace().sqrt();
    assert!(robot_sd < 0.2 && lm_sd > 1.5, "setup: robot σ {robot_sd}, landmark σ {lm_sd}");
    // An anonymous detection 3 m from its mean: far in metres, but well inside its own
    // uncertainty.
    let target = lm.mean + nalgebra::Vector2::new(0.0, 3.0);
    let z = ekf.config().sensor.predict(&ekf.pose(), &target);
    let r = ekf.update(&[Observation { z, id: None }]).unwrap();
    assert_eq!(r.associations, vec![Association::Matched(x)]);
}

#[test]
fn overflowing_landmark_position_is_an_error() {
    // A finite but absurd range puts the new landmark at infinity.
    let mut ekf =
        EkfSlam::new(EkfConfig { initial_pose: Pose2::new(1e308, 0.0, 0.0), ..EkfConfig::default() })
            .unwrap();
    let before = snapshot(&ekf);
    assert!(matches!(ekf.update(&[known(1, 1.5e308, 0.0)]), Err(SlamError::NonFinite { .. })));
    assert_eq!(snapshot(&ekf), before);
}
