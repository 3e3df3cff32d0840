//! One full SEIF step — predict, update with the ~10 landmarks in view, sparsification to
//! k = 8, amortized relaxation — on maps of N = 100, 1,000 and 10,000 landmarks. The cost
//! must not grow with N.
//!
//! World: landmarks on a 1 m grid (`nx × ny`), range-bearing sensor of 1.8 m range, robot at
//! 1 m/s and 10 Hz. The truth follows the commanded arcs exactly; measurements carry the
//! modelled noise (seeded). Setup (not timed) drives a lawnmower tour over the whole grid,
//! building the map, then goes to a small racetrack in the middle of the map. The timed steps
//! drive that racetrack (5–13 landmarks in view), which looks the same in every map: what
//! changes with N is only the size of the data structures (and the round-robin relaxation
//! walking through all of them).
//!
//! Run: `cargo bench -p fleetmap-slam --bench seif`.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use fleetmap_slam::seif::{SeifConfig, SeifSlam, Sparsification};
use fleetmap_slam::{
    Estimator, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl, VelocityMotionModel,
    wrap_angle,
};
use nalgebra::Vector2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::PI;
use std::hint::black_box;
use std::time::{Duration, Instant};

const DT_S: f64 = 0.1;
const SPEED_MPS: f64 = 1.0;
const MAX_RANGE_M: f64 = 1.8;
const K: usize = 8;

/// `steps` equal controls that cover `angle_rad` of turn and `length_m` of travel (an exact
/// arc of the velocity model; in-place rotation when `length_m = 0`).
fn segment(length_m: f64, angle_rad: f64) -> Vec<VelocityControl> {
    let steps = (length_m.max(angle_rad.abs()) / (SPEED_MPS * DT_S)).ceil().max(1.0) as usize;
    let t = steps as f64 * DT_S;
    vec![VelocityControl { v_mps: length_m / t, omega_radps: angle_rad / t }; steps]
}

/// Covers an `nx × ny` grid, starting at `(0, 0.5)` heading +x: lines 2 m apart between
/// landmark rows, joined by U-turns of 1 m radius (left at the right end, right at the left).
fn covering_tour(nx: usize, ny: usize) -> Vec<VelocityControl> {
    let lines = ny.div_ceil(2);
    let mut controls = Vec::new();
    for line in 0..lines {
        controls.extend(segment((nx - 1) as f64, 0.0));
        if line + 1 < lines {
            let turn = if line % 2 == 0 { PI } else { -PI };
            controls.extend(segment(PI, turn));
        }
    }
    controls
}

/// The racetrack in the middle of the map where steps are timed: two 4 m straights 2 m apart
/// (between landmark rows), joined by left U-turns of 1 m radius; starts at its lower-left
/// end heading +x. Far enough from the map edges (≥ 1 m beyond the sensor range even for
/// 10 × 10) that every map gives the robot the same surroundings.
fn racetrack_start(nx: usize, ny: usize) -> Pose2 {
    Pose2::new((nx / 2) as f64 - 2.0, (ny / 2) as f64 - 1.5, 0.0)
}

fn racetrack_lap() -> Vec<VelocityControl> {
    let mut controls = segment(4.0, 0.0);
    controls.extend(segment(PI, PI));
    controls.extend(segment(4.0, 0.0));
    controls.extend(segment(PI, PI));
    controls
}

/// Rotate in place towards `to`, drive there, rotate to its heading.
fn transit(from: &Pose2, to: &Pose2) -> Vec<VelocityControl> {
    let d = to.translation() - from.translation();
    let heading = d.y.atan2(d.x);
    let mut controls = segment(0.0, wrap_angle(heading - from.theta));
    controls.extend(segment(d.norm(), 0.0));
    controls.extend(segment(0.0, wrap_angle(to.theta - heading)));
    controls
}

/// The grid world with its seeded sensor noise.
struct World {
    nx: usize,
    ny: usize,
    sensor: RangeBearingModel,
    range_noise: Normal<f64>,
    bearing_noise: Normal<f64>,
    rng: ChaCha8Rng,
}

impl World {
    fn new(nx: usize, ny: usize, sensor: RangeBearingModel) -> Self {
        Self {
            nx,
            ny,
            sensor,
            range_noise: Normal::new(0.0, sensor.range_std_m).unwrap(),
            bearing_noise: Normal::new(0.0, sensor.bearing_std_rad).unwrap(),
            rng: ChaCha8Rng::seed_from_u64(42),
        }
    }

    /// Noisy observations of the grid landmarks within range, found from the grid cells
    /// around the robot (O(1), not a scan of the map). Landmark `(i, j)` has id `j·nx + i`.
    fn observe(&mut self, pose: &Pose2) -> Vec<Observation> {
        let mut out = Vec::new();
        let cells = |c: f64, n: usize| {
            ((c - MAX_RANGE_M).ceil().max(0.0) as usize)
                ..=((c + MAX_RANGE_M).floor().min(n as f64 - 1.0) as usize)
        };
        for j in cells(pose.y, self.ny) {
            for i in cells(pose.x, self.nx) {
                let m = Vector2::new(i as f64, j as f64);
                let z = self.sensor.predict(pose, &m);
                if z.range_m > MAX_RANGE_M {
                    continue;
                }
                out.push(Observation {
                    z: RangeBearing {
                        range_m: (z.range_m + self.range_noise.sample(&mut self.rng)).max(0.0),
                        bearing_rad: wrap_angle(z.bearing_rad + self.bearing_noise.sample(&mut self.rng)),
                    },
                    id: Some((j * self.nx + i) as u32),
                });
            }
        }
        out
    }
}

/// Steps to replay: the control and the observations after it.
type Steps = Vec<(VelocityControl, Vec<Observation>)>;

/// Racetrack laps with fresh measurement noise, replayed cyclically while timing.
const TIMED_LAPS: usize = 16;

/// A filter that has mapped the whole grid and sits at the racetrack start, and the laps of
/// racetrack steps to keep driving.
fn build(nx: usize, ny: usize, sparsification: Sparsification) -> (SeifSlam, Steps) {
    let motion = VelocityMotionModel::default();
    let sensor = RangeBearingModel { range_std_m: 0.05, bearing_std_rad: 0.5f64.to_radians() };
    let start = Pose2::new(0.0, 0.5, 0.0);
    let mut world = World::new(nx, ny, sensor);
    let mut truth = start;
    let mut drive = |controls: Vec<VelocityControl>, truth: &mut Pose2| -> Steps {
        controls
            .into_iter()
            .map(|u| {
                *truth = motion.predict(truth, &u, DT_S);
                (u, world.observe(truth))
            })
            .collect()
    };
    let mut setup = drive(covering_tour(nx, ny), &mut truth);
    let track = racetrack_start(nx, ny);
    setup.extend(drive(transit(&truth, &track), &mut truth));
    assert!(
        (truth.translation() - track.translation()).norm() < 1e-6 && wrap_angle(truth.theta).abs() < 1e-9
    );
    let laps: Steps = (0..TIMED_LAPS).flat_map(|_| drive(racetrack_lap(), &mut truth)).collect();
    assert!((truth.translation() - track.translation()).norm() < 1e-6, "racetrack not closed: {truth:?}");
    let mut seif = SeifSlam::new(SeifConfig {
        motion,
        sensor,
        initial_pose: start,
        max_active_landmarks: K,
        sparsification,
        ..SeifConfig::default()
    })
    .unwrap();
    for (u, observations) in setup.iter().chain(&laps) {
        seif.predict(u, DT_S).unwrap();
        seif.update(observations).unwrap();
    }
    assert_eq!(seif.landmark_count(), nx * ny, "the tour must see every landmark");
    (seif, laps)
}

fn bench_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("seif_step_k8");
    group.sample_size(40).warm_up_time(Duration::from_secs(2)).measurement_time(Duration::from_secs(4));
    for (nx, ny) in [(10, 10), (40, 25), (100, 100)] {
        let n = nx * ny;
        for sparsification in [Sparsification::Relocation, Sparsification::Thrun] {
            let t0 = Instant::now();
            let (mut seif, lap) = build(nx, ny, sparsification);
            let built_s = t0.elapsed().as_secs_f64();
            let obs_per_step = lap.iter().map(|(_, o)| o.len()).sum::<usize>() as f64 / lap.len() as f64;
            eprintln!(
                "N = {n}: {} timed steps, {obs_per_step:.1} observations/step, map built in {built_s:.2} s, \
                 {:?}, {:?}",
                lap.len(),
                seif.sparsification_counts(),
                seif.structure()
            );
            let mut cursor = 0;
            group.bench_function(BenchmarkId::new(format!("{sparsification:?}"), n), |b| {
                b.iter(|| {
                    let (u, observations) = &lap[cursor];
                    cursor = (cursor + 1) % lap.len();
                    seif.predict(u, DT_S).unwrap();
                    black_box(seif.update(black_box(observations)).unwrap());
                })
            });
            eprintln!("  after timing: {:?}, {:?}", seif.sparsification_counts(), seif.structure());
        }
    }
    group.finish();
}

criterion_group!(benches, bench_step);
criterion_main!(benches);
