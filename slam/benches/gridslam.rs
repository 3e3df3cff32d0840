//! Grid-RBPF cost per processed scan at the size the brief targets.
//!
//! - `gridslam_update/30x360`: one processed update of a 30-particle filter with the improved
//!   proposal (per particle: a scan match in a window sized from the motion noise, whose
//!   distance transform also serves the 27 likelihood evaluations, and one scan integration),
//!   360-beam scans at 5 cm in the 10 m × 8 m loop room, after mapping the first 8 poses of the
//!   loop. Each iteration starts from a clone of the same filter (cheap: Arc tiles), so every
//!   sample does the same work. The state benchmarked has 30 distinct particles (printed), so
//!   none of the sharing of plans between resampled copies applies here.
//!
//! - `mcl_update/1000`: one KLD-sampling MCL update (`fleetmap_slam::mcl`) from a tracked set
//!   of 1000 particles (`min_particles = max_particles = 1000`, so the KLD bound does not cut
//!   it short), a 180-beam scan (30 beams weighted, the default), in the same room against a
//!   map of the whole loop.
//!
//! Run: `cargo bench -p fleetmap-slam --bench gridslam`.

#[path = "../tests/grid_support/mod.rs"]
mod grid_support;

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use fleetmap_slam::Pose2;
use fleetmap_slam::gridslam::{GridSlam, GridSlamConfig};
use fleetmap_slam::mcl::{Mcl, MclConfig};
use grid_support::{LIDAR, Lidar, build_map, loop_path, loop_room, raycast};
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Duration;

fn bench(c: &mut Criterion) {
    let world = loop_room();
    let path = loop_path(0.25);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mount = Pose2::identity();
    let mut slam = GridSlam::new(GridSlamConfig::default(), path[0], ChaCha8Rng::seed_from_u64(2)).unwrap();
    for k in 0..8 {
        let delta = if k == 0 { Pose2::identity() } else { path[k - 1].between(&path[k]) };
        slam.update(&delta, &raycast(&world, &path[k], &LIDAR, &mut rng), &mount).unwrap();
    }
    let delta = path[7].between(&path[8]);
    let scan = raycast(&world, &path[8], &LIDAR, &mut rng);

    // Resampled copies (same pose, same tiles) share one proposal plan: say how many there are.
    let particles = slam.particles();
    let distinct = (0..particles.len())
        .filter(|&i| {
            !(0..i).any(|j| {
                particles[j].world_from_robot == particles[i].world_from_robot
                    && particles[j].map.shares_storage_with(&particles[i].map)
            })
        })
        .count();
    eprintln!("gridslam_update: {distinct} distinct particle states of {}", particles.len());

    let mut group = c.benchmark_group("gridslam_update");
    group.sample_size(10).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(4));
    group.bench_function("30x360", |b| {
        b.iter_batched(
            || slam.clone(),
            |mut s| s.update(black_box(&delta), black_box(&scan), &mount).unwrap(),
            BatchSize::LargeInput,
        )
    });
    group.finish();
}

fn bench_mcl(c: &mut Criterion) {
    let world = loop_room();
    let path = loop_path(0.25);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let map = build_map(&world, &path, &LIDAR, &mut rng);
    let config = MclConfig { min_particles: 1000, max_particles: 1000, ..Default::default() };
    let mut mcl = Mcl::new(&map, config, ChaCha8Rng::seed_from_u64(2)).unwrap();
    mcl.init_gaussian(&path[0], &Matrix3::from_diagonal(&Vector3::new(0.01, 0.01, 0.003))).unwrap();
    let lidar = Lidar { beams: 180, ..LIDAR };
    let delta = path[0].between(&path[1]);
    let scan = raycast(&world, &path[1], &lidar, &mut rng);
    let mount = Pose2::identity();

    let mut group = c.benchmark_group("mcl_update");
    group.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    group.bench_function("1000", |b| {
        b.iter_batched(
            || mcl.clone(),
            |mut m| m.update(black_box(&delta), black_box(&scan), &mount).unwrap(),
            BatchSize::LargeInput,
        )
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_group!(mcl_benches, bench_mcl);
criterion_main!(benches, mcl_benches);
