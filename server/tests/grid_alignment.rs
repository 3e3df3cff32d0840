//! Grid-map alignment through the real message path: real laser data (the committed excerpt
//! of the Intel lab's CARMEN log, 180 scans around one loop) cut into two robots, each
//! mapping with its own grid RBPF from its own start pose (noisy odometry), their tile
//! messages into a `ServerCore` in `Estimate` mode with nothing of the log's shared frame.

use std::path::Path;

use fleetmap_agent::datasets::carmen::{CarmenLog, OdometryNoise, noisy_odometry};
use fleetmap_agent::eval_carmen::carmen_scan;
use fleetmap_agent::grid_core::{GridCore, GridCoreConfig};
use fleetmap_proto as proto;
use fleetmap_server::alignment::{AlignmentConfig, StartPoseMode};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::eval_grid::mirrored;
use fleetmap_slam::OdometryMotionModel;
use fleetmap_slam::alignment::CandidateKind;
use fleetmap_slam::geometry::{Pose2, wrap_angle};
use fleetmap_slam::gridslam::GridSlamConfig;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Time between two scans of the replay [s].
const SCAN_S: f64 = 0.5;

/// A robot's messages: `(time, encoded bytes)`, in time order.
type Messages = Vec<(f64, Vec<u8>)>;

fn log() -> CarmenLog {
    CarmenLog::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../agent/tests/data/carmen/intel-excerpt.log"),
    )
    .unwrap()
}

/// Robot `id` replaying scans `range` of the log from its own start pose (its map frame),
/// with noisy odometry; its messages stamped `k · SCAN_S` for its `k`-th scan, then a few
/// more until every changed tile was sent.
fn robot_messages(id: &str, range: std::ops::Range<usize>, mirror: bool, seed: u64) -> Messages {
    let log = log();
    let increments = noisy_odometry(&log.scans, &OdometryNoise::default(), seed).unwrap();
    let config = GridCoreConfig {
        robot_id: id.into(),
        epoch: 1,
        publish_period_s: SCAN_S,
        ..GridCoreConfig::default()
    };
    let slam = GridSlamConfig { particles: 8, ..GridSlamConfig::default() };
    let mut core =
        GridCore::new(config, slam, Pose2::identity(), Pose2::identity(), ChaCha8Rng::seed_from_u64(seed))
            .unwrap();
    let mut out = Vec::new();
    let start = range.start;
    for k in range {
        let delta = if k == start {
            Pose2::identity()
        } else {
            let d = OdometryMotionModel::default().predict(&Pose2::identity(), &increments[k - 1]);
            if mirror { Pose2::new(d.x, -d.y, -d.theta) } else { d }
        };
        let scan = carmen_scan(&log.scans[k]);
        let t = (k - start) as f64 * SCAN_S;
        core.handle_scan(t, &delta, &if mirror { mirrored(scan) } else { scan }).unwrap();
        out.extend(core.poll_outbound(t).map(|e| (t, proto::encode(&e).unwrap())));
    }
    let mut t = out.last().map_or(0.0, |m| m.0);
    while core.dirty_count() > 0 {
        t += SCAN_S;
        out.extend(core.poll_outbound(t).map(|e| (t, proto::encode(&e).unwrap())));
    }
    out
}

/// Both robots' messages into one server in time order, polling after each; then polls for
/// another minute. The grid searches run in line.
fn serve(robots: &[(&str, Messages)]) -> ServerCore {
    serve_with(robots, |_| {}, |core, t| drop(core.snapshot(t)))
}

/// [`serve`], with `setup` applied to the new core and `poll` instead of `snapshot`.
fn serve_with(
    robots: &[(&str, Messages)],
    setup: impl FnOnce(&mut ServerCore),
    mut poll: impl FnMut(&mut ServerCore, f64),
) -> ServerCore {
    let config = CoreConfig {
        start_pose: StartPoseMode::Estimate,
        anchor_robot: Some(robots[0].0.into()),
        alignment: AlignmentConfig::default(),
        ..CoreConfig::default()
    };
    let mut core = ServerCore::new(config);
    setup(&mut core);
    let mut all: Vec<(f64, usize, &[u8])> = robots
        .iter()
        .enumerate()
        .flat_map(|(i, (_, messages))| messages.iter().map(move |(t, bytes)| (*t, i, bytes.as_slice())))
        .collect();
    all.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    for (t, i, bytes) in &all {
        core.handle_message(*t, robots[*i].0, bytes).unwrap();
        poll(&mut core, *t);
    }
    let end = all.last().map_or(0.0, |m| m.0);
    for k in 1..=60 {
        poll(&mut core, end + f64::from(k));
    }
    core
}

#[test]
fn searches_run_on_other_threads_align_as_in_line_and_stale_results_are_dropped() {
    let robots =
        [("ra", robot_messages("ra", 0..110, false, 1)), ("rb", robot_messages("rb", 70..180, false, 2))];
    let in_line = serve(&robots);
    // The shell's way: searches queued by the core, run on threads, their results handed back
    // a poll or more later (here: one poll later), as messages keep arriving.
    let mut running: Vec<std::thread::JoinHandle<_>> = Vec::new();
    let mut issued = 0;
    let mut elsewhere = serve_with(&robots, ServerCore::run_grid_alignments_elsewhere, |core, t| {
        for done in running.drain(..) {
            core.finish_grid_alignment(t, done.join().unwrap());
        }
        core.snapshot(t);
        for job in core.take_grid_alignment_jobs() {
            issued += 1;
            running.push(std::thread::spawn(move || job.run()));
        }
    });
    assert!(issued > 0);
    let end = 1000.0;
    for done in running.drain(..) {
        elsewhere.finish_grid_alignment(end, done.join().unwrap());
    }
    elsewhere.snapshot(end);
    let (a, b) = (in_line.alignment_status("rb").unwrap(), elsewhere.alignment_status("rb").unwrap());
    assert!(a.aligned && b.aligned, "in line {a:?}, elsewhere {b:?}");
    let moved = (a.world_from_robot.translation() - b.world_from_robot.translation()).norm();
    assert!(moved < 0.1, "in line {:?}, elsewhere {:?}", a.world_from_robot, b.world_from_robot);
    let counts = elsewhere.grid_alignment_counts("rb").unwrap();
    assert_eq!((counts.running, counts.stale, counts.errors), (0, 0, 0), "{counts:?}");
    assert_eq!(counts.attempts, issued, "{counts:?}");
    assert!(counts.accepted >= 3, "{counts:?}");

    // A robot that restarts while its searches run: their results are for a map frame that
    // is gone, and are dropped.
    let mut restarted = serve_with(&robots[..1], ServerCore::run_grid_alignments_elsewhere, |core, t| {
        core.snapshot(t);
    });
    let t0 = 100.0;
    for (t, bytes) in &robots[1].1 {
        restarted.handle_message(t0 + t, "rb", bytes).unwrap();
    }
    restarted.snapshot(t0 + 200.0);
    let jobs = restarted.take_grid_alignment_jobs();
    assert!(!jobs.is_empty(), "rb's grid is due for a search");
    assert!(restarted.forget_robot(t0 + 201.0, "rb").is_some());
    let n = jobs.len() as u64;
    for job in jobs {
        restarted.finish_grid_alignment(t0 + 202.0, job.run());
    }
    restarted.snapshot(t0 + 203.0);
    let counts = restarted.grid_alignment_counts("rb").unwrap();
    assert_eq!((counts.stale, counts.attempts, counts.accepted, counts.running), (n, 0, 0, 0), "{counts:?}");
    assert!(!restarted.alignment_status("rb").unwrap().aligned);
}

#[test]
fn two_robots_on_real_laser_data_are_aligned_by_their_grids_and_merged() {
    let log = log();
    let (a_range, b_range) = (0..110, 70..180);
    let truth = log.scans[a_range.start]
        .world_from_laser
        .inverse()
        .compose(&log.scans[b_range.start].world_from_laser);
    let mut core = serve(&[
        ("ra", robot_messages("ra", a_range, false, 1)),
        ("rb", robot_messages("rb", b_range, false, 2)),
    ]);

    let status = core.alignment_status("rb").unwrap();
    assert!(status.aligned, "rb not aligned: {status:?}, {:?}", core.grid_alignment_counts("rb"));
    assert_eq!(status.accepted_kind, Some(CandidateKind::Grid));
    assert!(status.tally.accepted(CandidateKind::Grid) >= 3, "{:?}", status.tally);
    let found = status.world_from_robot;
    // Where rb's start lands, and its heading: both maps carry their own filter's drift.
    let moved = (found.translation() - truth.translation()).norm();
    let turned = wrap_angle(found.theta - truth.theta).abs();
    assert!(moved < 0.3 && turned < 2f64.to_radians(), "world_from_rb {found:?}, truth {truth:?}");
    let counts = core.grid_alignment_counts("rb").unwrap();
    assert!(counts.accepted >= 3 && counts.errors == 0, "{counts:?}");

    // rb's map is in the merged grid, in the world frame: more tiles than ra's alone, and
    // its own layer is still served in its own frame.
    let grid = core.grid_snapshot();
    let (merged, ra, rb) =
        (grid.merged.tiles.len(), grid.robots["ra"].tiles.len(), grid.robots["rb"].tiles.len());
    assert!(merged > ra && rb > 0, "merged {merged} tiles, ra {ra}, rb {rb}");
}

#[test]
fn a_robot_in_a_mirror_image_building_is_never_aligned() {
    // The same scans seen in a mirror are a building no rigid transform maps onto this one.
    let mut core = serve(&[
        ("ra", robot_messages("ra", 0..110, false, 1)),
        ("rb", robot_messages("rb", 70..180, true, 2)),
    ]);
    let status = core.alignment_status("rb").unwrap();
    let counts = core.grid_alignment_counts("rb").unwrap();
    assert!(!status.aligned, "rb aligned to a mirror image: {status:?}, {counts:?}");
    assert!(counts.attempts > 0, "the grids were compared: {counts:?}");
    let grid = core.grid_snapshot();
    assert_eq!(grid.merged.tiles.len(), grid.robots["ra"].tiles.len(), "only the anchor is merged");
}
