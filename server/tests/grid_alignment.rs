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
/// another minute.
fn serve(robots: &[(&str, Messages)]) -> ServerCore {
    let config = CoreConfig {
        start_pose: StartPoseMode::Estimate,
        anchor_robot: Some(robots[0].0.into()),
        alignment: AlignmentConfig::default(),
        ..CoreConfig::default()
    };
    let mut core = ServerCore::new(config);
    let mut all: Vec<(f64, usize, &[u8])> = robots
        .iter()
        .enumerate()
        .flat_map(|(i, (_, messages))| messages.iter().map(move |(t, bytes)| (*t, i, bytes.as_slice())))
        .collect();
    all.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    for (t, i, bytes) in &all {
        core.handle_message(*t, robots[*i].0, bytes).unwrap();
        core.snapshot(*t);
    }
    let end = all.last().map_or(0.0, |m| m.0);
    for k in 1..=60 {
        core.snapshot(end + f64::from(k));
    }
    core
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
