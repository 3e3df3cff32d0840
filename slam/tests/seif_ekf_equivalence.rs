//! SEIF without sparsification and with exact mean recovery is the information form of
//! EKF-SLAM: same linearization points, same batched update and the same inverse-model
//! landmark initialization, so both must agree to round-off on the same data.

mod seif_common;

use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::seif::{SeifConfig, SeifSlam};
use fleetmap_slam::{Estimator, wrap_angle};
use nalgebra::Matrix3;
use seif_common::{Scenario, run};

/// Required agreement (the brief asked for 1e-6; the filters agree to ~1e-10, see the output).
const TOLERANCE: f64 = 1e-8;

/// Largest difference of pose, pose covariance, and every landmark's mean and marginal
/// covariance between two filters. Panics if their landmark sets differ.
fn max_difference(a: &dyn Estimator, b: &dyn Estimator) -> f64 {
    let (pa, pb) = (a.pose(), b.pose());
    let mut worst = (pa.x - pb.x).abs().max((pa.y - pb.y).abs()).max(wrap_angle(pa.theta - pb.theta).abs());
    worst = worst.max((a.pose_covariance() - b.pose_covariance()).abs().max());
    let mut ids_a = a.landmark_ids();
    let mut ids_b = b.landmark_ids();
    ids_a.sort_unstable();
    ids_b.sort_unstable();
    assert_eq!(ids_a, ids_b, "landmark sets differ");
    for id in ids_a {
        let (la, lb) = (a.landmark(id).unwrap(), b.landmark(id).unwrap());
        worst = worst.max((la.mean - lb.mean).abs().max()).max((la.cov - lb.cov).abs().max());
    }
    worst
}

/// Runs both filters on one seeded scenario from the same start covariance and compares them
/// every 25 steps.
fn check_equivalence(n_landmarks: usize, seed: u64, steps: usize, initial_pose_cov: Matrix3<f64>) {
    let scenario = Scenario::circle(n_landmarks, seed);
    let mut ekf = EkfSlam::new(EkfConfig {
        motion: scenario.motion,
        sensor: scenario.sensor,
        initial_pose: scenario.start,
        initial_pose_cov,
        ..EkfConfig::default()
    })
    .unwrap();
    let mut seif = SeifSlam::new(SeifConfig {
        motion: scenario.motion,
        sensor: scenario.sensor,
        initial_pose: scenario.start,
        initial_pose_cov,
        sparsify: false,
        exact_mean_recovery: true,
        ..SeifConfig::default()
    })
    .unwrap();
    let mut worst: f64 = 0.0;
    run(&scenario, seed, steps, &mut [&mut ekf, &mut seif], |step, _, filters| {
        if step % 25 == 24 || step + 1 == steps {
            let d = max_difference(&*filters[0], &*filters[1]);
            assert!(d < TOLERANCE, "step {step}: SEIF and EKF differ by {d:e}");
            worst = worst.max(d);
        }
    });
    assert_eq!(seif.landmark_count(), n_landmarks, "every landmark should have been seen");
    // The comparison is meaningful only if the filters moved away from the prior: the
    // covariances compared are of order 1e-4..1e-2.
    assert!(seif.pose_covariance()[(0, 0)] > 1e-5);
    println!("n = {n_landmarks}, seed = {seed}: max |SEIF − EKF| = {worst:e}");
}

#[test]
fn seif_without_sparsification_equals_ekf_slam_uncertain_start() {
    let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-4, 1e-4, 1e-5));
    check_equivalence(15, 1, 400, cov);
}

/// The default "known start" of SEIF (1e-9·I) given to both filters. (EKF's own default, an
/// exactly zero start covariance, differs from it by O(1e-9·distance²) ≈ 4e-7 here — the prior,
/// not the filter.)
#[test]
fn seif_without_sparsification_equals_ekf_slam_known_start() {
    check_equivalence(20, 7, 300, SeifConfig::default().initial_pose_cov);
}
