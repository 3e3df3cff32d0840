//! The grid RBPF on a simulated loop around the block of the 10 m × 8 m test room.
//!
//! Bounds, from the grid and the matcher:
//! - A wall is known to the cell it falls in, so a scan aligned to the map is biased by up to
//!   half a cell per axis (`scanmatch_room.rs`): √2·r/2 ≈ 0.7 cells against a fixed map. The
//!   map is anchored by the first scan at the true start pose and every scan is matched against
//!   the accumulated map, not chained to its predecessor, but parts of the room first seen from
//!   a biased pose inherit that bias once; so with exact odometry the bound is one cell (the
//!   measured worst is close to it: see the report printed by the test), and with noisy
//!   odometry, where the proposal also spreads by up to one lattice cell, the RMS bound is two
//!   cells (0.1 m).
//! - Dead reckoning with the simulated noise drifts by most of a metre over the 25 m loop; the
//!   filter must do better than half of it.
//! - A wall drawn twice (a loop closed with an offset) puts occupied cells a few cells off the
//!   wall line; a single wall occupies the cells its line crosses, whose centres lie within
//!   r·√2/2 ≈ 0.7 cells of the line, plus the pose and range error (≤ 1 cell together): no
//!   occupied cell within 0.5 m of a long wall (and nearer it than any other segment) may lie
//!   farther than two cells (0.1 m) from it.

mod grid_support;

use fleetmap_slam::Pose2;
use fleetmap_slam::gridslam::odometry::{control_of_delta, sample_odometry_motion};
use fleetmap_slam::gridslam::{GridSlam, GridSlamConfig, GridSlamError, UpdateOutcome};
use fleetmap_slam::motion::OdometryMotionModel;
use fleetmap_slam::wrap_angle;
use grid_support::{LIDAR, Lidar, distance_to_wall, loop_path, loop_room, loop_room_long_walls, raycast};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const CELL_M: f64 = 0.05;
const LIDAR_180: Lidar = Lidar { beams: 180, ..LIDAR };

/// The simulated odometry noise (and the filter's motion model): per 0.25 m step, σ ≈ 0.035 m
/// in translation and ≈ 0.025 rad in each rotation.
const NOISY: OdometryMotionModel = OdometryMotionModel {
    alpha: [0.02, 0.01, 0.02, 0.005],
    min_std: [2e-3, 2e-3],
    pose_std: [2e-3, 2e-3, 1e-3],
};

struct Run {
    estimates: Vec<Pose2>,
    dead_reckoning: Vec<Pose2>,
    truth: Vec<Pose2>,
    slam: GridSlam<ChaCha8Rng>,
    matched: usize,
    proposals: usize,
}

fn run(noise: Option<&OdometryMotionModel>, config: GridSlamConfig, seed: u64) -> Run {
    let world = loop_room();
    let truth = loop_path(0.25);
    let mut sim_rng = ChaCha8Rng::seed_from_u64(seed);
    let mount = Pose2::identity();
    let mut slam = GridSlam::new(config, truth[0], ChaCha8Rng::seed_from_u64(seed + 1000)).unwrap();
    let mut dead_reckoning = vec![truth[0]];
    let mut estimates = Vec::new();
    let (mut matched, mut proposals) = (0, 0);
    for (k, pose) in truth.iter().enumerate() {
        let delta = if k == 0 {
            Pose2::identity()
        } else {
            let true_delta = truth[k - 1].between(pose);
            match noise {
                Some(model) => sample_odometry_motion(
                    model,
                    &Pose2::identity(),
                    &control_of_delta(&true_delta),
                    &mut sim_rng,
                ),
                None => true_delta,
            }
        };
        if k > 0 {
            let last = *dead_reckoning.last().unwrap();
            dead_reckoning.push(last.compose(&delta));
        }
        let scan = raycast(&world, pose, &LIDAR_180, &mut sim_rng);
        match slam.update(&delta, &scan, &mount).unwrap() {
            UpdateOutcome::Processed(report) => {
                matched += report.matched;
                proposals += slam.particles().len();
                assert!(report.effective_sample_size >= 1.0 - 1e-9);
            }
            UpdateOutcome::FirstScan => assert_eq!(k, 0),
            UpdateOutcome::Skipped { .. } => panic!("step {k}: every step moves ≥ 0.1 m or turns ≥ 5°"),
        }
        estimates.push(slam.pose());
    }
    Run { estimates, dead_reckoning, truth, slam, matched, proposals }
}

fn position_errors(a: &[Pose2], b: &[Pose2]) -> Vec<f64> {
    a.iter().zip(b).map(|(p, q)| (p.x - q.x).hypot(p.y - q.y)).collect()
}

fn rms(errors: &[f64]) -> f64 {
    (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt()
}

#[test]
fn gridslam_closes_a_noisy_loop_without_doubling_walls() {
    let config = GridSlamConfig { motion: NOISY, ..Default::default() };
    let run = run(Some(&NOISY), config, 7);
    let slam_rms = rms(&position_errors(&run.estimates, &run.truth));
    let dead_reckoning_rms = rms(&position_errors(&run.dead_reckoning, &run.truth));
    eprintln!(
        "RMS error: RBPF {slam_rms:.4} m, dead reckoning {dead_reckoning_rms:.3} m; matched {}/{}",
        run.matched, run.proposals
    );
    assert!(slam_rms < 0.5 * dead_reckoning_rms, "RBPF {slam_rms} vs dead reckoning {dead_reckoning_rms}");
    assert!(slam_rms < 2.0 * CELL_M, "RBPF RMS error {slam_rms} m");
    // Nearly every proposal comes from a scan match in a room the lidar sees whole.
    assert!(run.matched * 10 >= run.proposals * 9, "matched {}/{}", run.matched, run.proposals);

    // The loop closed: every long wall of the best map is one band of cells.
    let map = run.slam.map();
    let walls = loop_room_long_walls();
    let world = loop_room();
    let mut spread: f64 = 0.0;
    let mut counted = 0;
    for wall in &walls {
        let rect = map.rect_around(&((wall.a + wall.b) / 2.0), (wall.b - wall.a).norm() / 2.0 + 0.5).unwrap();
        let occupied = map.occupancy_raster(rect, 0.0).unwrap();
        let mut on_this_wall = 0;
        for cell in rect.cells() {
            if !occupied.get(cell).unwrap() {
                continue;
            }
            let center = map.cell_center(cell);
            let (across, inside) = distance_to_wall(wall, &center, 0.5);
            // Only cells nearer this wall than any other segment of the world (the pillar and
            // the corner cut lie near outer walls; corners are excluded by the inset).
            let nearest_other = world
                .iter()
                .map(|s| distance_to_wall(s, &center, 0.0))
                .filter(|&(_, on)| on)
                .map(|(d, _)| d)
                .fold(f64::INFINITY, f64::min);
            if inside && across < 0.5 && across <= nearest_other {
                spread = spread.max(across);
                on_this_wall += 1;
            }
        }
        // The wall was seen: at least one occupied cell per cell of its length, less the insets.
        let expected = ((wall.b - wall.a).norm() - 1.0) / CELL_M;
        assert!(
            f64::from(on_this_wall) >= 0.8 * expected,
            "wall {wall:?}: {on_this_wall} cells, expected ~{expected}"
        );
        counted += on_this_wall;
    }
    eprintln!("occupied cells near long walls: {counted}, largest distance from the wall line {spread:.3} m");
    assert!(spread <= 2.0 * CELL_M, "a wall cell {spread} m off its line: a doubled wall");
}

#[test]
fn gridslam_with_exact_odometry_reproduces_the_trajectory_within_a_cell() {
    // The filter knows its odometry is exact: only the model's floors remain.
    let exact = OdometryMotionModel { alpha: [0.0; 4], ..Default::default() };
    let run = run(None, GridSlamConfig { motion: exact, ..Default::default() }, 3);
    let errors = position_errors(&run.estimates, &run.truth);
    let worst = errors.iter().copied().fold(0.0, f64::max);
    eprintln!("exact odometry: RMS position error {:.4} m", rms(&errors));
    let worst_heading = run
        .estimates
        .iter()
        .zip(&run.truth)
        .map(|(p, q)| wrap_angle(p.theta - q.theta).abs())
        .fold(0.0, f64::max);
    eprintln!(
        "exact odometry: worst position error {worst:.4} m, heading {:.3}°",
        worst_heading.to_degrees()
    );
    assert!(worst < CELL_M, "worst position error {worst} m");
    // Half a cell at the ≥ 3 m lever arm of most end points: atan(0.025 / 3) ≈ 0.5°, doubled for
    // the proposal's spread of one rotation step.
    assert!(worst_heading < 1f64.to_radians(), "worst heading error {}°", worst_heading.to_degrees());
}

#[test]
fn gridslam_skips_scans_until_the_robot_has_moved() {
    let world = loop_room();
    let start = Pose2::new(1.5, 1.25, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut slam = GridSlam::new(GridSlamConfig::default(), start, ChaCha8Rng::seed_from_u64(2)).unwrap();
    let scan = raycast(&world, &start, &LIDAR_180, &mut rng);
    let mount = Pose2::identity();
    assert_eq!(slam.update(&Pose2::identity(), &scan, &mount).unwrap(), UpdateOutcome::FirstScan);
    let revision = slam.map().revision();
    // 4 × 0.02 m = 0.08 m < 0.1 m: skipped, and the pending odometry shows in pose().
    for k in 1..=4 {
        let outcome = slam.update(&Pose2::new(0.02, 0.0, 0.0), &scan, &mount).unwrap();
        assert!(matches!(outcome, UpdateOutcome::Skipped { .. }), "step {k}: {outcome:?}");
    }
    assert_eq!(slam.map().revision(), revision);
    assert!((slam.pose().x - 1.58).abs() < 1e-12);
    let moved = Pose2::new(1.6, 1.25, 0.0);
    let scan = raycast(&world, &moved, &LIDAR_180, &mut rng);
    let outcome = slam.update(&Pose2::new(0.02, 0.0, 0.0), &scan, &mount).unwrap();
    assert!(matches!(outcome, UpdateOutcome::Processed(_)), "{outcome:?}");
    assert!(slam.map().revision() > revision);
    // A bad input is rejected by name and leaves the filter as it was.
    let before = slam.pose();
    let nan = Pose2 { x: f64::NAN, ..Pose2::identity() };
    assert!(matches!(
        slam.update(&nan, &scan, &mount),
        Err(GridSlamError::NonFinitePose { what: "odometry_delta", .. })
    ));
    assert_eq!(slam.pose(), before);
    let bad = GridSlamConfig { resample_threshold: 1.5, ..Default::default() };
    assert!(matches!(
        GridSlam::new(bad, start, ChaCha8Rng::seed_from_u64(0)),
        Err(GridSlamError::InvalidParameter { name: "resample_threshold", .. })
    ));
}

#[test]
fn gridslam_gives_the_same_particles_on_one_thread_as_on_four() {
    // The plans, weights and map writes run on rayon's pool, the draws in particle order: the
    // thread count must not change a single bit of the result.
    let config = GridSlamConfig { motion: NOISY, particles: 12, ..Default::default() };
    let on = |threads| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| run(Some(&NOISY), config, 11))
    };
    let (one, four) = (on(1), on(4));
    assert_eq!(one.estimates, four.estimates);
    assert_eq!(one.matched, four.matched);
    for (k, (a, b)) in one.slam.particles().iter().zip(four.slam.particles()).enumerate() {
        assert_eq!(a.world_from_robot, b.world_from_robot, "particle {k}");
        assert_eq!(a.log_weight, b.log_weight, "particle {k}");
        assert!(a.map.tiles().eq(b.map.tiles()), "particle {k}: maps differ");
    }
}

#[test]
fn a_scan_that_cannot_be_written_changes_no_particle() {
    // Without the improved proposal every particle draws from the motion prior, so the scan is
    // first rejected when its beams are marked, after every particle was drawn and weighed:
    // nothing may have been written by then.
    let world = loop_room();
    let start = Pose2::new(1.5, 1.25, 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let config = GridSlamConfig { improved_proposal: false, particles: 8, ..Default::default() };
    let mut slam = GridSlam::new(config, start, ChaCha8Rng::seed_from_u64(2)).unwrap();
    let mount = Pose2::identity();
    slam.update(&Pose2::identity(), &raycast(&world, &start, &LIDAR_180, &mut rng), &mount).unwrap();
    let step = Pose2::new(0.2, 0.0, 0.0);
    let moved = start.compose(&step);
    slam.update(&step, &raycast(&world, &moved, &LIDAR_180, &mut rng), &mount).unwrap();
    let before = slam.clone();

    // One beam ends 6·10⁷ m away, beyond the grid's 2³⁰ cells.
    let mut scan = raycast(&world, &moved.compose(&step), &LIDAR_180, &mut rng);
    scan.range_max_m = 1e9;
    scan.ranges_m[0] = 6e7;
    let error = slam.update(&step, &scan, &mount).unwrap_err();
    assert!(
        matches!(
            error,
            GridSlamError::Grid(fleetmap_slam::grid::GridError::OutOfBounds { what: "beam end point", .. })
        ),
        "{error:?}"
    );
    for (k, (a, b)) in slam.particles().iter().zip(before.particles()).enumerate() {
        assert_eq!(a.world_from_robot, b.world_from_robot, "particle {k}");
        assert_eq!(a.log_weight, b.log_weight, "particle {k}");
        assert!(a.map.shares_storage_with(&b.map), "particle {k}: its map was written");
    }
    assert_eq!(slam.pose(), before.pose());
}
