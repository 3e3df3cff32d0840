//! Unit tests of the undo path: an update that fails after it has been applied (injected)
//! must leave the filter exactly as it was, whatever the sparsification path taken.

use super::{SeifConfig, SeifSlam, Sparsification};
use crate::estimator::{Estimator, Observation, RangeBearing, VelocityControl};
use crate::geometry::Pose2;
use nalgebra::Vector2;

/// Noise-free observations of the ring landmarks within 3 m (ids 0..n).
fn observe(pose: &Pose2, landmarks: &[Vector2<f64>], sensor: &crate::RangeBearingModel) -> Vec<Observation> {
    landmarks
        .iter()
        .enumerate()
        .filter_map(|(id, m)| {
            let z = sensor.predict(pose, m);
            (z.range_m <= 3.0).then_some(Observation { z, id: Some(id as u32) })
        })
        .collect()
}

fn ring(n: usize) -> Vec<Vector2<f64>> {
    (0..n)
        .map(|i| {
            let a = i as f64 * std::f64::consts::TAU / n as f64;
            let r = if i % 2 == 0 { 3.0 } else { 5.0 };
            Vector2::new(r * a.cos(), r * a.sin())
        })
        .collect()
}

fn check_failed_update_changes_nothing(config: SeifConfig) {
    let landmarks = ring(24);
    let u = VelocityControl { v_mps: 0.8, omega_radps: 0.2 };
    let motion = config.motion;
    let mut truth = Pose2::new(0.0, -4.0, 0.0);
    let mut seif = SeifSlam::new(SeifConfig { initial_pose: truth, ..config }).unwrap();
    let mut failures = 0;
    // 330 steps at 0.02 rad each: a little over one lap, so every landmark is seen.
    for step in 0..330 {
        truth = motion.predict(&truth, &u, 0.1);
        seif.predict(&u, 0.1).unwrap();
        let mut observations = observe(&truth, &landmarks, &config.sensor);
        if step % 7 == 3 {
            // A failing batch that also creates a landmark must not leave it behind.
            observations.push(Observation {
                z: RangeBearing { range_m: 1.0, bearing_rad: 0.5 },
                id: Some(1000 + step),
            });
            let before = seif.clone();
            seif.fail_after_commit = true;
            assert!(seif.update(&observations).is_err());
            seif.fail_after_commit = false;
            assert_eq!(seif, before, "step {step}: a failed update left traces");
            failures += 1;
            observations.pop();
        }
        seif.update(&observations).unwrap();
    }
    assert!(failures > 40);
    assert_eq!(seif.landmark_count(), landmarks.len());
}

#[test]
fn failed_update_is_undone_with_relocation() {
    let seif = SeifSlam::new(SeifConfig { max_active_landmarks: 3, ..SeifConfig::default() }).unwrap();
    check_failed_update_changes_nothing(*seif.config());
}

#[test]
fn failed_update_is_undone_with_thrun_sparsification() {
    check_failed_update_changes_nothing(SeifConfig {
        max_active_landmarks: 2,
        sparsification: Sparsification::Thrun,
        ..SeifConfig::default()
    });
}

#[test]
fn failed_update_is_undone_with_exact_mean_recovery() {
    check_failed_update_changes_nothing(SeifConfig {
        max_active_landmarks: 3,
        exact_mean_recovery: true,
        ..SeifConfig::default()
    });
}

#[test]
fn failed_update_is_undone_without_sparsification() {
    check_failed_update_changes_nothing(SeifConfig { sparsify: false, ..SeifConfig::default() });
}
