//! Occupancy-grid and scan-matching costs at the sizes a 30-particle grid RBPF at 10 Hz needs.
//!
//! World: the test room (`tests/grid_support`), 8.5 m × 6.2 m with clutter, mapped at 5 cm from
//! four noisy 360-beam scans (8 m range); scans are taken from a pose in its free centre.
//!
//! - `grid_integrate_scan/{180,360}`: one scan into a grid that owns its tiles (the steady
//!   state: most cells already near their clamps).
//! - `grid_integrate_scan_after_clone/360`: the same into a fresh clone of the map, so every
//!   tile the scan changes is copied first (a particle's first update after resampling).
//! - `grid_scan_log_likelihood/360`: the likelihood-field weight of one particle by bounded
//!   grid search (0.3 m cap), no precomputation.
//! - `grid_likelihood_field/room`: the distance transform of the 20 m × 20 m square around the
//!   pose, after which each weight is 360 table lookups.
//! - `scanmatch/360`: one `match_scan` (correlative branch and bound + Gauss–Newton +
//!   covariance) from a prior off by (0.2 m, 0.1 m, 5°).
//!
//! Run: `cargo bench -p fleetmap-slam --bench grid`.

#[path = "../tests/grid_support/mod.rs"]
mod grid_support;

use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use fleetmap_slam::Pose2;
use fleetmap_slam::grid::{
    InverseSensorModel, LikelihoodField, LikelihoodFieldModel, NearestObstacleSearch, scan_log_likelihood,
};
use fleetmap_slam::scanmatch::{ScanMatchConfig, match_scan};
use grid_support::{LIDAR, Lidar, build_map, raycast, room, room_mapping_poses};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Duration;

fn bench(c: &mut Criterion) {
    let world = room();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let map = build_map(&world, &room_mapping_poses(), &LIDAR, &mut rng);
    let pose = Pose2::new(0.3, -0.4, 1.0);
    let model = InverseSensorModel::default();

    let mut integrate = c.benchmark_group("grid_integrate_scan");
    integrate
        .sample_size(30)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    for beams in [180, 360] {
        let scan = raycast(&world, &pose, &Lidar { beams, ..LIDAR }, &mut rng);
        let mut grid = map.clone();
        integrate.bench_with_input(BenchmarkId::from_parameter(beams), &beams, |b, _| {
            b.iter(|| grid.integrate_scan(&model, black_box(&pose), black_box(&scan)).unwrap())
        });
    }
    integrate.finish();

    let scan = raycast(&world, &pose, &LIDAR, &mut rng);
    let mut after_clone = c.benchmark_group("grid_integrate_scan_after_clone");
    after_clone
        .sample_size(30)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(2));
    after_clone.bench_function("360", |b| {
        b.iter_batched(
            || map.clone(),
            |mut grid| {
                grid.integrate_scan(&model, black_box(&pose), black_box(&scan)).unwrap();
                grid
            },
            BatchSize::SmallInput,
        )
    });
    after_clone.finish();

    let likelihood = LikelihoodFieldModel::default();
    let mut weight = c.benchmark_group("grid_scan_log_likelihood");
    weight.sample_size(30).warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(2));
    let search = NearestObstacleSearch::new(&map, 0.3, 0.0).unwrap();
    weight.bench_function("360", |b| {
        b.iter(|| scan_log_likelihood(&search, black_box(&pose), black_box(&scan), &likelihood).unwrap())
    });
    weight.finish();

    let mut field = c.benchmark_group("grid_likelihood_field");
    field.sample_size(20).warm_up_time(Duration::from_millis(300)).measurement_time(Duration::from_secs(2));
    let region = map.rect_around(&pose.translation(), 10.0).unwrap();
    field.bench_function("room", |b| {
        b.iter(|| LikelihoodField::compute(black_box(&map), region, 0.3, 0.0).unwrap())
    });
    field.finish();

    let prior = Pose2::new(pose.x + 0.2, pose.y + 0.1, pose.theta + 5f64.to_radians());
    let config = ScanMatchConfig::default();
    let found = match_scan(&map, &scan, &prior, &config).unwrap();
    println!(
        "scanmatch: error ({:.4} m, {:.4} m, {:.3}°), {} nodes scored, {} lattice poses for the covariance, {} GN iterations",
        found.world_from_sensor.x - pose.x,
        found.world_from_sensor.y - pose.y,
        (found.world_from_sensor.theta - pose.theta).to_degrees(),
        found.nodes_scored,
        found.lattice_poses,
        found.refine_iterations
    );
    let mut matching = c.benchmark_group("scanmatch");
    matching
        .sample_size(20)
        .warm_up_time(Duration::from_millis(300))
        .measurement_time(Duration::from_secs(3));
    matching.bench_function("360", |b| {
        b.iter(|| match_scan(black_box(&map), black_box(&scan), black_box(&prior), &config).unwrap())
    });
    matching.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
