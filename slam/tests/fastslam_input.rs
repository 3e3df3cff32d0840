//! Bad input is rejected with an error and leaves the filter unchanged — its estimate, its
//! tree, and its random number generator: a filter that saw (and rejected) bad input continues
//! bit for bit like a twin that never saw it.

use fleetmap_slam::fastslam::{FastSlam, FastSlamConfig, FastSlamVariant};
use fleetmap_slam::{
    Estimator, LandmarkEstimate, Observation, Pose2, RangeBearing, RangeBearingModel, SlamError,
    VelocityControl,
};
use nalgebra::{Matrix2, Matrix3, Vector2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn obs(range_m: f64, bearing_rad: f64, id: Option<u32>) -> Observation {
    Observation { z: RangeBearing { range_m, bearing_rad }, id }
}

const U: VelocityControl = VelocityControl { v_mps: 1.0, omega_radps: 0.2 };

/// Everything observable about a filter.
#[derive(Debug, PartialEq)]
struct Snapshot {
    pose: Pose2,
    cov: Matrix3<f64>,
    landmarks: Vec<LandmarkEstimate>,
    weights: Vec<f64>,
    particles: Vec<Pose2>,
    tree: fleetmap_slam::fastslam::TreeStats,
}

fn snapshot<R: rand::Rng + Send>(f: &FastSlam<R>) -> Snapshot {
    Snapshot {
        pose: f.pose(),
        cov: f.pose_covariance(),
        landmarks: f.landmarks(),
        weights: f.weights().to_vec(),
        particles: (0..f.particle_count()).map(|i| f.particle_pose(i).unwrap()).collect(),
        tree: f.tree_stats(),
    }
}

/// A filter with a small map and some history.
fn filter(variant: FastSlamVariant) -> FastSlam<ChaCha8Rng> {
    let config = FastSlamConfig { particles: 20, variant, ..Default::default() };
    let mut f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(5)).unwrap();
    f.update(&[obs(3.0, 0.5, Some(1)), obs(4.0, -0.5, Some(2)), obs(5.0, 1.5, None)]).unwrap();
    f.predict(&U, 0.1).unwrap();
    f.update(&[obs(2.9, 0.55, Some(1)), obs(4.1, -0.45, None)]).unwrap();
    f
}

fn good_step(f: &mut FastSlam<ChaCha8Rng>) {
    f.predict(&U, 0.1).unwrap();
    f.update(&[obs(2.8, 0.6, Some(1)), obs(3.9, -0.4, Some(2)), obs(4.6, 1.6, None)]).unwrap();
}

#[test]
fn fastslam_bad_input_is_rejected_without_side_effects() {
    let nan = f64::NAN;
    let bad_predicts: [(VelocityControl, f64); 6] = [
        (VelocityControl { v_mps: nan, omega_radps: 0.0 }, 0.1),
        (VelocityControl { v_mps: 1.0, omega_radps: f64::INFINITY }, 0.1),
        (U, -0.1),
        (U, nan),
        (U, f64::INFINITY),
        (VelocityControl { v_mps: f64::NEG_INFINITY, omega_radps: 0.0 }, 0.0),
    ];
    let bad_updates: Vec<Vec<Observation>> = vec![
        vec![obs(nan, 0.0, None)],
        vec![obs(1.0, nan, Some(1))],
        vec![obs(-1.0, 0.0, None)],
        vec![obs(f64::INFINITY, 0.0, Some(3))],
        // A known id in the estimator-assigned range.
        vec![obs(2.0, 0.0, Some(1 << 31))],
        // One bad observation spoils the whole scan: nothing of it is applied.
        vec![obs(2.8, 0.6, Some(1)), obs(4.0, 0.1, None), obs(3.0, nan, Some(7))],
    ];
    for variant in [FastSlamVariant::V1, FastSlamVariant::V2] {
        let mut f = filter(variant);
        let mut twin = filter(variant);
        let before = snapshot(&f);
        for (u, dt) in &bad_predicts {
            assert!(f.predict(u, *dt).is_err(), "{variant:?}: predict({u:?}, {dt}) accepted");
            assert_eq!(snapshot(&f), before);
        }
        for scan in &bad_updates {
            assert!(f.update(scan).is_err(), "{variant:?}: update({scan:?}) accepted");
            assert_eq!(snapshot(&f), before);
        }
        assert_eq!(f.take_changed(), twin.take_changed());
        for _ in 0..5 {
            good_step(&mut f);
            good_step(&mut twin);
        }
        assert_eq!(
            snapshot(&f),
            snapshot(&twin),
            "{variant:?}: the rejected input changed the filter's future"
        );
        f.audit().unwrap();
    }
}

#[test]
fn fastslam_invalid_configurations_are_rejected() {
    let ok = FastSlamConfig::default();
    assert!(ok.validate().is_ok());
    let bad = [
        FastSlamConfig { particles: 0, ..ok },
        FastSlamConfig { resample_threshold: 1.5, ..ok },
        FastSlamConfig { resample_threshold: f64::NAN, ..ok },
        FastSlamConfig { new_landmark_likelihood: 0.0, ..ok },
        FastSlamConfig { new_landmark_likelihood: f64::INFINITY, ..ok },
        FastSlamConfig { new_landmark_gate_chi2: -1.0, ..ok },
        FastSlamConfig { sensor_max_range_m: 0.0, ..ok },
        FastSlamConfig { sensor_max_range_m: f64::NAN, ..ok },
        FastSlamConfig { sensor_fov_rad: 7.0, ..ok },
        FastSlamConfig { sensor_fov_rad: 0.0, ..ok },
        FastSlamConfig { tentative_initial_count: -1, ..ok },
        FastSlamConfig { tentative_confirm_count: 0, ..ok },
        FastSlamConfig { tentative_timeout_updates: 0, ..ok },
        FastSlamConfig { search_slack_m: -1.0, ..ok },
        FastSlamConfig { grid_cell_m: 0.0, ..ok },
        FastSlamConfig { initial_pose: Pose2 { x: f64::NAN, y: 0.0, theta: 0.0 }, ..ok },
        FastSlamConfig { initial_pose_cov: Matrix3::from_diagonal_element(-1.0), ..ok },
        FastSlamConfig { initial_pose_cov: Matrix3::new(1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0), ..ok },
        FastSlamConfig { sensor: RangeBearingModel { range_std_m: 0.0, bearing_std_rad: 0.01 }, ..ok },
        FastSlamConfig {
            motion: fleetmap_slam::VelocityMotionModel { alpha: [-1.0, 0.0, 0.0, 0.0], ..Default::default() },
            ..ok
        },
    ];
    for config in bad {
        assert!(config.validate().is_err(), "{config:?}");
        let err = FastSlam::new(config, ChaCha8Rng::seed_from_u64(0)).unwrap_err();
        assert!(matches!(err, SlamError::InvalidParameter { .. }), "{err:?}");
    }
}

#[test]
fn fastslam_invalid_prior_maps_are_rejected() {
    let good =
        |id: u32| LandmarkEstimate { id, mean: Vector2::new(1.0, 2.0), cov: Matrix2::identity() * 0.1 };
    let config = FastSlamConfig { particles: 3, ..Default::default() };
    let make = |map: &[LandmarkEstimate]| FastSlam::with_landmarks(config, ChaCha8Rng::seed_from_u64(0), map);
    assert!(make(&[good(1), good(2)]).is_ok());
    let bad: Vec<Vec<LandmarkEstimate>> = vec![
        vec![good(1), good(1)],
        vec![good(1 << 31)],
        vec![LandmarkEstimate { mean: Vector2::new(f64::NAN, 0.0), ..good(1) }],
        vec![LandmarkEstimate { cov: Matrix2::zeros(), ..good(1) }],
        vec![LandmarkEstimate { cov: Matrix2::new(1.0, 0.5, 0.0, 1.0), ..good(1) }],
        vec![LandmarkEstimate { cov: Matrix2::new(1.0, 2.0, 2.0, 1.0), ..good(1) }],
    ];
    for map in bad {
        assert!(make(&map).is_err(), "{map:?}");
    }
}

#[test]
fn fastslam_absurd_but_finite_input_never_produces_nan() {
    // A range of 1e200 m is finite, but its landmark covariance is not: the update must fail
    // cleanly rather than store ∞ or NaN.
    let mut f = filter(FastSlamVariant::V2);
    let before = snapshot(&f);
    assert!(f.update(&[obs(1e200, 0.0, Some(9))]).is_err());
    let after = snapshot(&f);
    assert_eq!(after.landmarks, before.landmarks);
    assert_eq!(after.tree, before.tree);
    assert!(after.pose.is_finite() && after.cov.iter().all(|v| v.is_finite()));
    good_step(&mut f);
    assert!(f.pose().is_finite());
    f.audit().unwrap();
}
