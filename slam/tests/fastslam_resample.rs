//! Low-variance (systematic) resampling (Probabilistic Robotics Table 4.4) and its use by the
//! filter: only when the effective sample size `1 / Σ w²` falls below the threshold, with
//! log-weights that cannot underflow.

use fleetmap_slam::Estimator;
use fleetmap_slam::fastslam::resample::{effective_sample_size, normalize_log_weights, systematic_resample};
use fleetmap_slam::fastslam::{FastSlam, FastSlamConfig, FastSlamVariant};
use fleetmap_slam::{Observation, RangeBearing, RangeBearingModel, VelocityControl};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Each index is drawn ⌊M w⌋ or ⌈M w⌉ times, for known and random weights and pointers.
#[test]
fn fastslam_systematic_resampling_reproduces_expected_counts() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut cases: Vec<Vec<f64>> = vec![
        vec![0.25; 4],
        vec![0.5, 0.25, 0.125, 0.125],
        vec![0.7, 0.0, 0.3],
        vec![1.0],
        vec![0.05; 20],
        vec![
            0.9,
            0.1 / 9.0,
            0.1 / 9.0,
            0.1 / 9.0,
            0.1 / 9.0,
            0.1 / 9.0,
            0.1 / 9.0,
            0.1 / 9.0,
            0.1 / 9.0,
            0.1 / 9.0,
        ],
    ];
    for _ in 0..200 {
        let m = rng.random_range(1..60);
        let raw: Vec<f64> = (0..m).map(|_| rng.random::<f64>().powi(3)).collect();
        let sum: f64 = raw.iter().sum();
        cases.push(raw.iter().map(|w| w / sum).collect());
    }
    let mut picks = Vec::new();
    for weights in &cases {
        let m = weights.len();
        for k in 0..50 {
            // Pointers at the extremes of [0, 1/M) and in between.
            let u0 = match k {
                0 => 0.0,
                1 => (1.0 - 1e-12) / m as f64,
                _ => rng.random::<f64>() / m as f64,
            };
            systematic_resample(weights, u0, &mut picks);
            assert_eq!(picks.len(), m);
            assert!(picks.windows(2).all(|w| w[0] <= w[1]), "output sorted");
            for (i, &w) in weights.iter().enumerate() {
                let count = picks.iter().filter(|&&p| p == i).count() as f64;
                let expected = m as f64 * w;
                // Rounding of the cumulative sums may move a pointer exactly on a boundary.
                assert!(
                    count >= (expected - 1e-9).floor() && count <= (expected + 1e-9).ceil(),
                    "weights {weights:?}, u0 {u0}: index {i} drawn {count} times, expected ⌊{expected}⌋..⌈{expected}⌉"
                );
            }
        }
    }
}

#[test]
fn fastslam_effective_sample_size_and_log_weights() {
    let mut w = Vec::new();
    // exp(−2000) underflows to 0 in linear space; relative to the maximum it is fine.
    normalize_log_weights(&[-2000.0, -2000.0 + 3f64.ln(), -2000.0], &mut w).unwrap();
    assert!((w[1] - 0.6).abs() < 1e-12 && (w[0] - 0.2).abs() < 1e-12);
    assert!((effective_sample_size(&w) - 1.0 / (0.04 + 0.36 + 0.04)).abs() < 1e-9);
}

fn scan() -> Vec<Observation> {
    [(3.0, 0.3), (5.0, -0.8), (4.0, 1.9), (6.0, 2.8)]
        .iter()
        .enumerate()
        .map(|(i, &(r, b))| Observation {
            z: RangeBearing { range_m: r, bearing_rad: b },
            id: Some(i as u32),
        })
        .collect()
}

/// Resampling happens exactly when N_eff < threshold · M, and an accurate sensor's extreme
/// log-likelihood differences do not break the weights. Without resampling, FastSLAM 1.0's
/// weights collapse onto about one particle within a few updates, while the 2.0 proposal —
/// sampling where the measurements say the robot is — keeps them even (its point: "Less
/// particles are required", CSE-571 notes).
#[test]
fn fastslam_resamples_only_when_the_effective_sample_size_is_low() {
    let mut unresampled_neff = Vec::new();
    for variant in [FastSlamVariant::V1, FastSlamVariant::V2] {
        for threshold in [0.0, 0.5, 1.0] {
            let config = FastSlamConfig {
                particles: 50,
                variant,
                resample_threshold: threshold,
                sensor: RangeBearingModel { range_std_m: 0.001, bearing_std_rad: 1e-4 },
                ..Default::default()
            };
            let mut f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(3)).unwrap();
            f.update(&scan()).unwrap();
            for step in 0..30 {
                f.predict(&VelocityControl { v_mps: 0.0, omega_radps: 0.0 }, 0.1).unwrap();
                let count = f.resample_count();
                f.update(&scan()).unwrap();
                let resampled = f.resample_count() > count;
                let sum: f64 = f.weights().iter().sum();
                assert!((sum - 1.0).abs() < 1e-9 && f.weights().iter().all(|w| w.is_finite()));
                if resampled {
                    assert!(f.weights().iter().all(|&w| w == 1.0 / 50.0));
                }
                match threshold {
                    0.0 => assert!(!resampled, "{variant:?}: resampled with threshold 0"),
                    // After resampling the weights are uniform; any non-uniform update must
                    // trigger it again.
                    1.0 => assert!(resampled || f.effective_sample_size() >= 50.0 - 1e-9),
                    _ => {
                        if !resampled {
                            assert!(
                                f.effective_sample_size() >= 25.0,
                                "{variant:?} step {step}: N_eff low, no resampling"
                            );
                        }
                    }
                }
            }
            if threshold == 0.0 {
                assert!(f.pose().is_finite());
                unresampled_neff.push(f.effective_sample_size());
            }
        }
    }
    let (v1, v2) = (unresampled_neff[0], unresampled_neff[1]);
    eprintln!("N_eff after 30 updates without resampling: FastSLAM 1.0 {v1:.2}, 2.0 {v2:.2} (of 50)");
    assert!(v1 < 2.0, "FastSLAM 1.0 keeps N_eff {v1}");
    assert!(v2 > 10.0 * v1, "FastSLAM 2.0 N_eff {v2} vs 1.0 {v1}");
}
