//! FastSLAM step cost versus map size, and memory per particle.
//!
//! - `fastslam2_step/N`: FastSLAM 2.0, M = 100 particles, one prediction plus one update with
//!   7 observations (known ids) of the landmarks nearest the robot, on maps of N = 500, 5,000
//!   and 50,000 landmarks. With the shared tree the cost should grow like log N (target:
//!   N = 50,000 within 3× of N = 500).
//! - `fastslam2_step_compacted/N`: the same after [`FastSlam::compact`] re-laid the arena out
//!   in depth-first order (how much the free-list scatter of reference counting costs).
//! - `fastslam1_step/N`: FastSLAM 1.0 for comparison.
//! - `fastslam2_pythonrobotics_workload`: the workload of PythonRobotics' `fast_slam2.py`
//!   (A. Sakai et al.; measured there at ~52 ms per step): 8 landmarks at its `RFID`
//!   positions, M = 100 particles, Δt = 0.1 s, v = 1 m/s, ω = 0.1 rad/s, 20 m sensing range,
//!   known ids, its filter noise (range 3 m, bearing 10°; control v 1 m/s, ω 20°) and its
//!   simulated noise on the measurements (0.3 m, 2°) and controls (0.5 m/s, 10°). The map
//!   starts empty, as there; 100 untimed steps first so every landmark is mapped.
//!
//! World: landmarks on a 2 m grid, ids row-major; the map is loaded with
//! [`FastSlam::with_landmarks`] (one tree shared by all particles, as after loading a prior
//! map), then the robot drives 300 untimed steps on a 10 m circle so the particles' trees have
//! diverged and been resampled before timing starts. Measurements are exact from the current
//! pose estimate (the particles' spread still makes their weights differ, so resampling
//! happens as in a real run). After each group the tree's memory is printed: live nodes, bytes
//! per particle, and the same for unshared per-particle maps (M · N leaves).
//!
//! Run: `cargo bench -p fleetmap-slam --bench fastslam`.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use fleetmap_slam::fastslam::{FastSlam, FastSlamConfig, FastSlamVariant, LandmarkTree};
use fleetmap_slam::{Estimator, LandmarkEstimate, Observation, Pose2, VelocityControl};
use nalgebra::{Matrix2, Vector2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::hint::black_box;
use std::time::Duration;

const SIZES: [usize; 3] = [500, 5_000, 50_000];
const PARTICLES: usize = 100;
const SPACING_M: f64 = 2.0;
const CONTROL: VelocityControl = VelocityControl { v_mps: 1.0, omega_radps: 0.1 };
const DT_S: f64 = 0.1;
/// Grid offsets of the observed landmarks from the one nearest the robot.
const OFFSETS: [(i64, i64); 7] = [(0, 0), (1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (-1, -1)];

fn side(n: usize) -> usize {
    (n as f64).sqrt().ceil() as usize
}

fn grid_landmarks(n: usize) -> Vec<LandmarkEstimate> {
    let s = side(n);
    (0..n)
        .map(|k| LandmarkEstimate {
            id: k as u32,
            mean: Vector2::new((k % s) as f64 * SPACING_M, (k / s) as f64 * SPACING_M),
            cov: Matrix2::identity() * 0.01,
        })
        .collect()
}

/// Exact measurements of the 7 landmarks around the pose estimate (the best particle's map).
fn observations<R: rand::Rng + Send>(f: &FastSlam<R>, n: usize) -> Vec<Observation> {
    let s = side(n) as i64;
    let pose = f.pose();
    let (cx, cy) = ((pose.x / SPACING_M).round() as i64, (pose.y / SPACING_M).round() as i64);
    OFFSETS
        .iter()
        .filter_map(|&(dx, dy)| {
            let (x, y) = (cx + dx, cy + dy);
            let id = (y * s + x) as u32;
            if !(0..s).contains(&x) || !(0..s).contains(&y) || id as usize >= n {
                return None;
            }
            let lm = f.landmark(id)?;
            Some(Observation { z: f.config().sensor.predict(&pose, &lm.mean), id: Some(id) })
        })
        .collect()
}

fn step<R: rand::Rng + Send>(f: &mut FastSlam<R>, n: usize) {
    f.predict(&CONTROL, DT_S).unwrap();
    let obs = observations(f, n);
    black_box(f.update(black_box(&obs)).unwrap());
}

/// The filter after the untimed warm-up, and its tree's live bytes right after loading the map.
fn build(n: usize, variant: FastSlamVariant) -> (FastSlam<ChaCha8Rng>, usize) {
    let s = side(n) as f64 * SPACING_M;
    // Start on the circle's bottom, heading +x: the circle (radius 10 m) is centred in the map.
    let config = FastSlamConfig {
        particles: PARTICLES,
        variant,
        initial_pose: Pose2::new(0.5 * s, 0.5 * s - 10.0, 0.0),
        ..Default::default()
    };
    let mut f = FastSlam::with_landmarks(config, ChaCha8Rng::seed_from_u64(7), &grid_landmarks(n)).unwrap();
    let loaded = f.tree_stats().live_bytes;
    for _ in 0..300 {
        step(&mut f, n);
    }
    (f, loaded)
}

/// Prints the tree's memory: live nodes × node size / M, the part of it added since the map
/// was loaded (the particles' own paths and landmark copies), and what unshared maps would take.
fn report_memory(label: &str, n: usize, f: &FastSlam<ChaCha8Rng>, loaded_bytes: usize) {
    let s = f.tree_stats();
    let m = f.particle_count() as f64;
    let unshared = (n * LandmarkTree::LEAF_BYTES) as f64;
    eprintln!(
        "{label}/{n}: live nodes {} ({} internal × {} B, {} leaves × {} B): {:.0} bytes/particle, \
         of which {:.0} added since the map was loaded; unshared maps: ≥ {unshared:.0} bytes/particle \
         (leaves alone); arena {} entries, {} nodes allocated in total; depth {}, {} resamplings",
        s.nodes_live,
        s.internal_live,
        LandmarkTree::INTERNAL_BYTES,
        s.leaves_live,
        LandmarkTree::LEAF_BYTES,
        f.bytes_per_particle(),
        (s.live_bytes as f64 - loaded_bytes as f64) / m,
        s.arena_len,
        s.nodes_allocated_total,
        f.tree_depth(),
        f.resample_count(),
    );
}

fn bench_variant(c: &mut Criterion, label: &str, variant: FastSlamVariant, compacted: bool) {
    let mut group = c.benchmark_group(label);
    group.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    for n in SIZES {
        let (mut f, loaded) = build(n, variant);
        if compacted {
            f.compact();
        }
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| b.iter(|| step(&mut f, n)));
        report_memory(label, n, &f, loaded);
    }
    group.finish();
}

/// PythonRobotics `fast_slam2.py`'s landmark positions (`RFID`) [m].
const PYTHONROBOTICS_LANDMARKS: [[f64; 2]; 8] = [
    [10.0, -2.0],
    [15.0, 10.0],
    [15.0, 15.0],
    [10.0, 20.0],
    [3.0, 15.0],
    [-5.0, 20.0],
    [-5.0, 5.0],
    [-10.0, 15.0],
];

/// The simulated robot of the PythonRobotics workload: the true pose and its own noise source.
struct PythonRoboticsWorld {
    truth: Pose2,
    rng: ChaCha8Rng,
}

impl PythonRoboticsWorld {
    /// One step: the true motion, the noisy control the filter gets, and noisy observations of
    /// every landmark within 20 m.
    fn step(&mut self, motion: &fleetmap_slam::VelocityMotionModel) -> (VelocityControl, Vec<Observation>) {
        use rand_distr::{Distribution, Normal};
        let unit = Normal::new(0.0, 1.0).unwrap();
        self.truth = motion.predict(&self.truth, &CONTROL, DT_S);
        let noisy = VelocityControl {
            v_mps: CONTROL.v_mps + 0.5 * unit.sample(&mut self.rng),
            omega_radps: CONTROL.omega_radps + 10f64.to_radians() * unit.sample(&mut self.rng),
        };
        let sensor = fleetmap_slam::RangeBearingModel::default();
        let observations = PYTHONROBOTICS_LANDMARKS
            .iter()
            .enumerate()
            .filter_map(|(id, &[x, y])| {
                let mut z = sensor.predict(&self.truth, &Vector2::new(x, y));
                if z.range_m > 20.0 {
                    return None;
                }
                z.range_m += 0.3 * unit.sample(&mut self.rng);
                z.bearing_rad += 2f64.to_radians() * unit.sample(&mut self.rng);
                Some(Observation { z, id: Some(id as u32) })
            })
            .collect();
        (noisy, observations)
    }
}

fn bench_pythonrobotics_workload(c: &mut Criterion) {
    let config = FastSlamConfig {
        particles: PARTICLES,
        variant: FastSlamVariant::V2,
        motion: fleetmap_slam::VelocityMotionModel {
            alpha: [0.0; 4],
            min_control_std: [1.0, 20f64.to_radians()],
            pose_std_per_sqrt_s: [1e-3, 1e-3, 1e-4],
        },
        sensor: fleetmap_slam::RangeBearingModel { range_std_m: 3.0, bearing_std_rad: 10f64.to_radians() },
        sensor_max_range_m: 20.0,
        ..Default::default()
    };
    let mut filter = FastSlam::new(config, ChaCha8Rng::seed_from_u64(11)).unwrap();
    let mut world = PythonRoboticsWorld { truth: Pose2::identity(), rng: ChaCha8Rng::seed_from_u64(12) };
    let mut step = |filter: &mut FastSlam<ChaCha8Rng>| {
        let (control, observations) = world.step(&config.motion);
        filter.predict(&control, DT_S).unwrap();
        black_box(filter.update(black_box(&observations)).unwrap());
    };
    for _ in 0..100 {
        step(&mut filter);
    }
    let mut group = c.benchmark_group("fastslam2_pythonrobotics_workload");
    group.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(3));
    group.bench_function("M=100,N=8", |b| b.iter(|| step(&mut filter)));
    group.finish();
    eprintln!("fastslam2_pythonrobotics_workload: {} landmarks mapped", filter.landmark_count());
}

fn bench(c: &mut Criterion) {
    bench_pythonrobotics_workload(c);
    bench_variant(c, "fastslam2_step", FastSlamVariant::V2, false);
    bench_variant(c, "fastslam2_step_compacted", FastSlamVariant::V2, true);
    bench_variant(c, "fastslam1_step", FastSlamVariant::V1, false);
}

criterion_group!(benches, bench);
criterion_main!(benches);
