//! Occupancy-grid fusion in `ServerCore`: order independence, idempotence and loss tolerance
//! (proptest), stale tiles, rejected tiles, clamping, resolution and topic checks, epochs.

mod common;

use std::collections::BTreeMap;
use std::sync::Arc;

use common::{Msg, grid_envelope, msg, uniform_tile};
use fleetmap_proto::{self as proto, GRID_TILE_CELL_COUNT, TileCells, TileEncoding, TileEntry};
use fleetmap_server::core::{CoreConfig, Outcome, RejectReason, ServerCore};
use fleetmap_server::grid::GridSnapshot;
use proptest::prelude::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const ROBOTS: [&str; 3] = ["r1", "r2", "r3"];
const KEYS: [(i32, i32); 4] = [(-1, -1), (0, -1), (0, 0), (1, 0)];

fn core() -> ServerCore {
    ServerCore::new(CoreConfig::default())
}

/// Deterministic, compressible cells of `robot`'s tile `key` at `version`: one value per row,
/// in −40..=60, so three robots' sums leave the `i8` range and get clamped.
fn cells(robot: usize, key: usize, version: u32) -> TileCells {
    let seed = (robot * 1000 + key * 100) as i32 + version as i32;
    std::array::from_fn(|i| ((seed * 7 + (i / 32) as i32 * 13) % 101 - 40) as i8)
}

/// The agent side of the model: each robot's tiles with their versions.
#[derive(Debug, Clone, Default)]
struct Robots {
    versions: Vec<BTreeMap<usize, u32>>,
}

impl Robots {
    /// Turns a script into messages: per robot, per message, the tiles it carries and
    /// whether each changed first (version bump). Returns the messages of the run and a final
    /// flush carrying every robot's every tile.
    fn run(script: &[Vec<Vec<(usize, bool)>>]) -> (Self, Vec<Msg>, Vec<Msg>) {
        let mut robots = Robots { versions: vec![BTreeMap::new(); script.len()] };
        let mut run = Vec::new();
        let mut seqs = vec![0u64; script.len()];
        for (r, messages) in script.iter().enumerate() {
            for carried in messages {
                let mut tiles = Vec::new();
                for &(key, bump) in carried {
                    let version = robots.versions[r].entry(key).or_insert(0);
                    if bump || *version == 0 {
                        *version += 1;
                    }
                    if tiles.iter().all(|t: &TileEntry| (t.tile_x, t.tile_y) != KEYS[key]) {
                        tiles.push(TileEntry::from_cells(
                            KEYS[key].0,
                            KEYS[key].1,
                            *version,
                            &cells(r, key, *version),
                        ));
                    }
                }
                run.push(msg(&grid_envelope(ROBOTS[r], 1, seqs[r], 50, tiles)));
                seqs[r] += 1;
            }
        }
        let flush = (0..script.len())
            .map(|r| {
                let tiles = robots.versions[r]
                    .iter()
                    .map(|(&key, &v)| TileEntry::from_cells(KEYS[key].0, KEYS[key].1, v, &cells(r, key, v)))
                    .collect();
                msg(&grid_envelope(ROBOTS[r], 1, seqs[r], 50, tiles))
            })
            .collect();
        (robots, run, flush)
    }

    /// The merged grid the server must converge to: per tile, the clamped sum of every
    /// robot's latest cells.
    fn merged(&self) -> BTreeMap<(i32, i32), TileCells> {
        let mut sums: BTreeMap<(i32, i32), [i32; GRID_TILE_CELL_COUNT]> = BTreeMap::new();
        for (r, versions) in self.versions.iter().enumerate() {
            for (&key, &v) in versions {
                let sum = sums.entry(KEYS[key]).or_insert([0; GRID_TILE_CELL_COUNT]);
                for (s, q) in sum.iter_mut().zip(cells(r, key, v)) {
                    *s += i32::from(q);
                }
            }
        }
        sums.into_iter().map(|(k, sum)| (k, sum.map(|s| s.clamp(-128, 127) as i8))).collect()
    }
}

/// The grid after feeding `messages` (one snapshot, so its version is 1).
fn fuse(messages: &[Msg]) -> Arc<GridSnapshot> {
    let mut core = core();
    for (i, m) in messages.iter().enumerate() {
        core.handle_message(i as f64 * 1e-3, &m.robot, &m.bytes).expect("valid message");
    }
    core.grid_snapshot()
}

fn merged_cells(grid: &GridSnapshot) -> BTreeMap<(i32, i32), TileCells> {
    grid.merged.tiles.iter().map(|(&k, cells)| (k, **cells)).collect()
}

/// Per robot, per message: which tiles it carries and whether each changed.
fn script() -> impl Strategy<Value = Vec<Vec<Vec<(usize, bool)>>>> {
    let message = prop::collection::vec((0..KEYS.len(), any::<bool>()), 1..=3);
    prop::collection::vec(prop::collection::vec(message, 1..8), 1..=ROBOTS.len())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn fusion_is_identical_under_shuffles_duplicates_and_losses(script in script(), seed in any::<u64>()) {
        let (robots, run, flush) = Robots::run(&script);
        let all: Vec<Msg> = run.iter().chain(&flush).cloned().collect();
        let in_order = fuse(&all);
        prop_assert_eq!(merged_cells(&in_order), robots.merged(), "in order vs the agents' final state");

        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // Shuffled.
        let mut shuffled = all.clone();
        shuffled.shuffle(&mut rng);
        prop_assert_eq!(&*fuse(&shuffled), &*in_order);

        // Shuffled, each message delivered 1–3 times.
        let mut duplicated: Vec<Msg> =
            all.iter().flat_map(|m| std::iter::repeat_n(m.clone(), rng.random_range(1..=3))).collect();
        duplicated.shuffle(&mut rng);
        prop_assert_eq!(&*fuse(&duplicated), &*in_order);

        // A third dropped at first, the rest shuffled, then the dropped ones re-sent.
        let (mut resent, mut kept): (Vec<Msg>, Vec<Msg>) = all.iter().cloned().partition(|_| rng.random_bool(0.3));
        kept.shuffle(&mut rng);
        resent.shuffle(&mut rng);
        kept.extend(resent);
        prop_assert_eq!(&*fuse(&kept), &*in_order);

        // Half of the run lost for good; the final flush (anti-entropy) arrives.
        let mut lossy: Vec<Msg> = run.iter().filter(|_| rng.random_bool(0.5)).cloned().collect();
        lossy.extend(flush.iter().cloned());
        lossy.shuffle(&mut rng);
        prop_assert_eq!(merged_cells(&fuse(&lossy)), robots.merged());
    }
}

#[test]
fn merged_cells_are_the_clamped_sum() {
    let mut core = core();
    for (robot, q) in [("r1", 100), ("r2", 100), ("r3", -30)] {
        let mut tiles = vec![uniform_tile(0, 0, 1, q)];
        tiles.push(uniform_tile(1, 0, 1, -q));
        let m = msg(&grid_envelope(robot, 1, 0, 50, tiles));
        core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
    }
    // 100 + 100 − 30 = 170 → 127; −170 → −128.
    assert_eq!(core.merged_tile(0, 0), Some([127; GRID_TILE_CELL_COUNT]));
    assert_eq!(core.merged_tile(1, 0), Some([-128; GRID_TILE_CELL_COUNT]));
    assert_eq!(core.merged_tile(2, 0), None);
    // r3 becomes more confident: the sum is recomputed from the stored states, not
    // accumulated, so 100 + 100 − 100 = 100 exactly.
    let m = msg(&grid_envelope("r3", 1, 1, 50, vec![uniform_tile(0, 0, 2, -100)]));
    core.handle_message(0.1, &m.robot, &m.bytes).unwrap();
    assert_eq!(core.merged_tile(0, 0), Some([100; GRID_TILE_CELL_COUNT]));
}

#[test]
fn older_tile_versions_are_stale_not_errors() {
    let mut core = core();
    let newer =
        msg(&grid_envelope("r1", 1, 0, 50, vec![uniform_tile(0, 0, 5, 20), uniform_tile(1, 1, 1, 3)]));
    // A later message (larger seq) with an older version of tile (0, 0) and a new tile.
    let older =
        msg(&grid_envelope("r1", 1, 1, 50, vec![uniform_tile(0, 0, 4, -20), uniform_tile(2, 2, 1, 9)]));
    core.handle_message(0.0, &newer.robot, &newer.bytes).unwrap();
    assert_eq!(
        core.handle_message(0.1, &older.robot, &older.bytes),
        Ok(Outcome::Applied { entries: 1, pose: true, new_epoch: false })
    );
    assert_eq!(core.merged_tile(0, 0), Some([20; GRID_TILE_CELL_COUNT]));
    assert_eq!(core.merged_tile(2, 2), Some([9; GRID_TILE_CELL_COUNT]));
    // A duplicate changes nothing at all.
    assert_eq!(core.handle_message(0.2, &newer.robot, &newer.bytes), Ok(Outcome::Stale));
    let status = core.robot_status("r1").unwrap();
    assert_eq!((status.stale_tiles, status.stale, status.rejected), (3, 1, 0));
    assert_eq!((status.grid_tiles, status.last_seq), (3, 1));
    assert_eq!(core.stats().stale_tiles, 3);
}

#[test]
fn bad_tiles_are_rejected_and_counted_while_serving_continues() {
    let mut core = core();
    let good = msg(&grid_envelope("r1", 1, 0, 50, vec![uniform_tile(0, 0, 1, 12)]));
    core.handle_message(0.0, &good.robot, &good.bytes).unwrap();
    let before = core.grid_snapshot();

    let mut corrupt = uniform_tile(1, 0, 1, 12);
    corrupt.data.truncate(corrupt.data.len() / 2);
    let raw_short =
        TileEntry { encoding: TileEncoding::Raw, data: vec![0; 1000], ..uniform_tile(2, 0, 1, 0) };
    let cases = [
        (
            vec![uniform_tile(5, 5, 1, 1), corrupt],
            "tile 1 (1, 0): data (Deflate): compressed data is not a valid",
        ),
        (vec![raw_short], "tile 0 (2, 0): data (Raw): raw data is 1000 bytes, expected exactly 1024"),
        (vec![uniform_tile(40_000, 0, 1, 1)], "tile 0 (40000, 0): tile_x 40000 is outside ±32767"),
        (vec![uniform_tile(3, 3, 0, 1)], "tile 0 (3, 3): version is 0"),
        (vec![uniform_tile(3, 3, 1, 1), uniform_tile(3, 3, 2, 1)], "tile 1 (3, 3): duplicates tile 0"),
    ];
    for (seq, (tiles, message)) in (1..).zip(cases) {
        let m = msg(&grid_envelope("r1", 1, seq, 50, tiles));
        let rejection = core.handle_message(0.1, &m.robot, &m.bytes).unwrap_err();
        assert!(matches!(rejection.reason, RejectReason::Invalid(_)), "{rejection}");
        assert_eq!(rejection.reason.kind(), "invalid_grid");
        assert!(
            rejection.reason.to_string().contains(message),
            "{} does not contain {message:?}",
            rejection.reason
        );
    }
    // Nothing of the rejected messages was applied, not even their valid tiles.
    assert_eq!(core.grid_snapshot(), before);
    assert_eq!(core.merged_tile(5, 5), None);
    let status = core.robot_status("r1").unwrap();
    assert_eq!(status.rejected, 5);
    assert_eq!(status.rejected_by_reason, BTreeMap::from([("invalid_grid", 5)]));
    assert!(status.last_rejection.unwrap().contains("duplicates tile 0"));
    assert_eq!((status.messages, status.last_seq), (1, 0));

    // The robot's next good message applies.
    let next = msg(&grid_envelope("r1", 1, 9, 50, vec![uniform_tile(0, 0, 2, 30)]));
    assert!(matches!(
        core.handle_message(0.2, &next.robot, &next.bytes),
        Ok(Outcome::Applied { entries: 1, .. })
    ));
    assert_eq!(core.merged_tile(0, 0), Some([30; GRID_TILE_CELL_COUNT]));
}

#[test]
fn every_robot_must_use_the_fleet_resolution() {
    let mut core = core();
    let first = msg(&grid_envelope("r1", 1, 0, 50, vec![uniform_tile(0, 0, 1, 12)]));
    core.handle_message(0.0, &first.robot, &first.bytes).unwrap();
    let other = msg(&grid_envelope("r2", 1, 0, 100, vec![uniform_tile(0, 0, 1, 12)]));
    let rejection = core.handle_message(0.0, &other.robot, &other.bytes).unwrap_err();
    assert_eq!(rejection.reason, RejectReason::GridResolutionMismatch { found_mm: 100, expected_mm: 50 });
    assert_eq!(
        rejection.reason.to_string(),
        "grid resolution 100 mm differs from the fleet's 50 mm: every robot must use one resolution"
    );
    assert_eq!(core.robot_status("r2").unwrap().rejected_by_reason["grid_resolution_mismatch"], 1);
    assert_eq!(core.grid_snapshot().resolution_mm, Some(50));

    // A configured resolution holds from the start.
    let mut core = ServerCore::new(CoreConfig { grid_resolution_mm: Some(100), ..CoreConfig::default() });
    assert!(core.handle_message(0.0, &first.robot, &first.bytes).is_err());
    assert!(core.handle_message(0.0, &other.robot, &other.bytes).is_ok());
}

#[test]
fn grid_bodies_must_come_on_grid_keys() {
    let mut core = core();
    let m = msg(&grid_envelope("r1", 1, 0, 50, vec![uniform_tile(0, 0, 1, 12)]));
    let landmarks_key = proto::keys::robot_topic("default", "r1", proto::keys::TopicKind::Landmarks);
    let rejection = core.handle_keyed_message(0.0, &landmarks_key, &m.bytes).unwrap_err();
    assert_eq!(rejection.reason.to_string(), "a grid message published on a landmarks key");
    let grid_key = proto::keys::robot_topic("default", "r1", proto::keys::TopicKind::Grid);
    assert!(core.handle_keyed_message(0.0, &grid_key, &m.bytes).is_ok());
    let landmarks = msg(&common::envelope("r1", 1, 1, vec![common::entry(1, 2.0, [1.0, 1.0])]));
    assert!(core.handle_keyed_message(0.0, &grid_key, &landmarks.bytes).is_err());
    assert!(core.handle_keyed_message(0.0, &landmarks_key, &landmarks.bytes).is_ok());
}

#[test]
fn a_new_epoch_discards_the_robots_tiles() {
    let mut core = core();
    for (robot, epoch, seq, tiles) in [
        ("r1", 1, 0, vec![uniform_tile(0, 0, 7, 10), uniform_tile(1, 0, 7, 10)]),
        ("r2", 1, 0, vec![uniform_tile(0, 0, 1, 5)]),
        // r1 restarts without state: its versions start again at 1.
        ("r1", 2, 0, vec![uniform_tile(0, 0, 1, -10)]),
        // A late message of r1's old epoch is ignored.
        ("r1", 1, 5, vec![uniform_tile(3, 3, 9, 10)]),
    ] {
        let m = msg(&grid_envelope(robot, epoch, seq, 50, tiles));
        core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
    }
    assert_eq!(core.merged_tile(0, 0), Some([-5; GRID_TILE_CELL_COUNT]));
    assert_eq!(core.merged_tile(1, 0), None);
    assert_eq!(core.merged_tile(3, 3), None);
    assert_eq!(core.robot_status("r1").unwrap().grid_tiles, 1);
}

#[test]
fn robots_hold_a_bounded_number_of_tiles() {
    let mut core = ServerCore::new(CoreConfig { max_grid_tiles_per_robot: 3, ..CoreConfig::default() });
    let first = msg(&grid_envelope("r1", 1, 0, 50, (0..3).map(|x| uniform_tile(x, 0, 1, 1)).collect()));
    core.handle_message(0.0, &first.robot, &first.bytes).unwrap();
    // New versions of held tiles are fine; a fourth tile is not.
    let update = msg(&grid_envelope("r1", 1, 1, 50, vec![uniform_tile(0, 0, 2, 2)]));
    core.handle_message(0.0, &update.robot, &update.bytes).unwrap();
    let more = msg(&grid_envelope("r1", 1, 2, 50, vec![uniform_tile(0, 0, 3, 2), uniform_tile(9, 9, 1, 1)]));
    let rejection = core.handle_message(0.0, &more.robot, &more.bytes).unwrap_err();
    assert_eq!(rejection.reason, RejectReason::TooManyGridTiles { count: 4, max: 3 });
}

#[test]
fn grid_and_landmark_messages_share_the_pose_but_not_their_totals() {
    let mut core = core();
    let grid = msg(&grid_envelope("r1", 1, 5, 50, vec![uniform_tile(0, 0, 1, 1)]));
    let landmarks = msg(&common::envelope("r1", 1, 4, vec![common::entry(1, 2.0, [1.0, 1.0])]));
    // The older landmark message arrives last: its total still counts, the pose does not.
    core.handle_message(0.0, &grid.robot, &grid.bytes).unwrap();
    core.handle_message(0.0, &landmarks.robot, &landmarks.bytes).unwrap();
    let status = core.robot_status("r1").unwrap();
    assert_eq!(status.pose, [5.0, 2.0, 0.2], "the grid message is the newest");
    assert_eq!((status.landmarks_total, status.grid_tiles_total, status.last_seq), (1, 1, 5));
}
