//! EKF-SLAM step cost versus map size.
//!
//! - `ekf_step/N`: one prediction plus one batched update with 13 re-observed landmarks
//!   (known correspondences), the O(N²) case the filter is sized for.
//! - `ekf_predict/N`: the prediction alone, which touches only the robot rows and columns and
//!   should grow linearly in N.
//!
//! The state is built untimed: N landmarks initialized from the start pose in one update,
//! followed by a few steps so the covariance is dense and the robot uncertain.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::{Estimator, Observation, RangeBearing, VelocityControl};
use std::hint::black_box;
use std::time::Duration;

const SIZES: [usize; 4] = [100, 300, 1000, 2000];
const OBSERVED: usize = 13;
const CONTROL: VelocityControl = VelocityControl { v_mps: 0.5, omega_radps: 0.05 };
const DT_S: f64 = 0.1;

/// Landmark `k` of `n` on a ring-shaped spiral around the start pose [range m, bearing rad].
fn placement(k: usize, n: usize) -> RangeBearing {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    RangeBearing {
        range_m: 5.0 + 45.0 * (k as f64 / n as f64).sqrt(),
        bearing_rad: fleetmap_slam::wrap_angle(k as f64 * golden),
    }
}

/// Exact measurements of 13 landmarks spread over the map, from the current mean.
fn observations(ekf: &EkfSlam, n: usize, round: usize) -> Vec<Observation> {
    let sensor = ekf.config().sensor;
    let pose = ekf.pose();
    (0..OBSERVED)
        .map(|j| {
            let id = ((round * 7 + j * (n / OBSERVED)) % n) as u32;
            let lm = ekf.landmark(id).expect("landmark exists");
            Observation { z: sensor.predict(&pose, &lm.mean), id: Some(id) }
        })
        .collect()
}

fn build(n: usize) -> EkfSlam {
    let mut ekf = EkfSlam::new(EkfConfig::default()).unwrap();
    let first: Vec<Observation> =
        (0..n).map(|k| Observation { z: placement(k, n), id: Some(k as u32) }).collect();
    ekf.update(&first).unwrap();
    for round in 0..3 {
        ekf.predict(&CONTROL, DT_S).unwrap();
        let obs = observations(&ekf, n, round);
        ekf.update(&obs).unwrap();
    }
    ekf
}

fn bench(c: &mut Criterion) {
    let mut step = c.benchmark_group("ekf_step");
    step.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    for n in SIZES {
        let mut ekf = build(n);
        let mut round = 0;
        step.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| {
                ekf.predict(&CONTROL, DT_S).unwrap();
                // Measurements consistent with the moving robot (13 small look-ups; negligible).
                round += 1;
                let obs = observations(&ekf, n, round);
                black_box(ekf.update(black_box(&obs)).unwrap());
            })
        });
    }
    step.finish();

    let mut predict = c.benchmark_group("ekf_predict");
    predict.sample_size(20).warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(1));
    for n in SIZES {
        let mut ekf = build(n);
        predict.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, _| {
            b.iter(|| ekf.predict(black_box(&CONTROL), DT_S).unwrap())
        });
    }
    predict.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
