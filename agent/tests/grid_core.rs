//! The grid publisher ([`GridCore`]) against a model of the server's tile store: messages fit
//! the wire limit, versions only grow with a tile's content across best-particle switches,
//! and after losses a final pass of messages leaves the server's copy equal to the robot's
//! current best map, tile for tile (retracted tiles as all-unknown).

use fleetmap_agent::datasets::carmen::{CarmenLog, OdometryNoise, noisy_odometry};
use fleetmap_agent::eval_carmen::carmen_scan;
use fleetmap_agent::grid_core::{GridAckOutcome, GridCore, GridCoreConfig, quantized_cells};
use fleetmap_proto as proto;
use fleetmap_slam::gridslam::GridSlamConfig;
use fleetmap_slam::{OdometryMotionModel, Pose2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::Path;

/// The server's rule (`server/src/grid.rs`): per tile, keep the copy with the largest
/// `(version, seq)`.
#[derive(Default)]
struct TileStore {
    tiles: BTreeMap<(i32, i32), (u32, u64, proto::TileCells)>,
}

impl TileStore {
    fn apply(&mut self, envelope: &proto::Envelope) {
        let grid = envelope.body.as_grid_tiles().expect("a grid message");
        for tile in &grid.tiles {
            let cells = tile.cells().unwrap();
            let key = (tile.tile_x, tile.tile_y);
            let stored = self.tiles.get(&key).map(|&(v, s, _)| (v, s));
            if stored.is_none_or(|old| (tile.version, envelope.seq) > old) {
                self.tiles.insert(key, (tile.version, envelope.seq, cells));
            }
        }
    }
}

fn core_on_fixture(scans: usize, particles: usize) -> (GridCore, Vec<proto::Envelope>) {
    let log =
        CarmenLog::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/carmen/intel-excerpt.log"))
            .unwrap();
    let increments = noisy_odometry(&log.scans, &OdometryNoise::default(), 3).unwrap();
    let config = GridCoreConfig { publish_period_s: 0.0, ..GridCoreConfig::default() };
    let slam = GridSlamConfig { particles, ..GridSlamConfig::default() };
    let start = log.scans[0].world_from_laser;
    let mut core =
        GridCore::new(config, slam, start, Pose2::identity(), ChaCha8Rng::seed_from_u64(3)).unwrap();
    let mut messages = Vec::new();
    for (k, scan) in log.scans.iter().take(scans).enumerate() {
        let delta = match k.checked_sub(1) {
            Some(i) => OdometryMotionModel::default().predict(&Pose2::identity(), &increments[i]),
            None => Pose2::identity(),
        };
        core.handle_scan(k as f64 * 0.5, &delta, &carmen_scan(scan)).unwrap();
        messages.extend(core.poll_outbound(k as f64 * 0.5));
    }
    (core, messages)
}

#[test]
fn the_server_converges_to_the_best_map_after_losses_and_lineage_switches() {
    let (mut core, messages) = core_on_fixture(70, 6);
    assert!(core.slam().best_epoch() > 0, "the run should switch best particles");
    let mut versions: BTreeMap<(i32, i32), BTreeMap<u32, proto::TileCells>> = BTreeMap::new();
    let mut last_version: BTreeMap<(i32, i32), u32> = BTreeMap::new();
    let check = |envelope: &proto::Envelope,
                 versions: &mut BTreeMap<(i32, i32), BTreeMap<u32, proto::TileCells>>,
                 last_version: &mut BTreeMap<(i32, i32), u32>| {
        let bytes = proto::encode(envelope).unwrap();
        assert!(bytes.len() <= proto::MAX_MESSAGE_BYTES, "{} bytes", bytes.len());
        proto::validate(envelope).unwrap();
        let grid = envelope.body.as_grid_tiles().unwrap();
        assert!(!grid.tiles.is_empty(), "every message carries at least one tile");
        for tile in &grid.tiles {
            let key = (tile.tile_x, tile.tile_y);
            let cells = tile.cells().unwrap();
            // One version stands for one content, and versions never go back in seq order.
            let seen = versions.entry(key).or_default().entry(tile.version).or_insert(cells);
            assert_eq!(*seen, cells, "tile {key:?} version {} with two contents", tile.version);
            let last = last_version.entry(key).or_insert(0);
            assert!(tile.version >= *last, "tile {key:?}: version {} after {}", tile.version, *last);
            *last = tile.version;
        }
    };

    // A lossy link: 30 % of the messages are lost.
    let mut store = TileStore::default();
    let mut loss = ChaCha8Rng::seed_from_u64(9);
    for envelope in &messages {
        check(envelope, &mut versions, &mut last_version);
        if !loss.random_bool(0.3) {
            store.apply(envelope);
        }
    }
    // Then a loss-free pass: the changed queue drains, then the round-robin passes every tile.
    let mut seq_before = core.next_seq();
    let mut flush = 0;
    while core.dirty_count() > 0 {
        let envelope = core.build_message(100.0);
        check(&envelope, &mut versions, &mut last_version);
        store.apply(&envelope);
        flush += 1;
        assert!(flush < 10_000);
    }
    let tiles = core.map().tile_count();
    for _ in 0..=tiles {
        let envelope = core.build_message(100.0);
        check(&envelope, &mut versions, &mut last_version);
        store.apply(&envelope);
    }
    seq_before += (flush + tiles + 1) as u64;
    assert_eq!(core.next_seq(), seq_before);

    let map = core.map();
    for (index, tile) in map.tiles() {
        let stored =
            store.tiles.get(&(index.x, index.y)).unwrap_or_else(|| panic!("tile {index:?} never arrived"));
        assert_eq!(stored.2, quantized_cells(tile.log_odds()), "tile {index:?} differs");
    }
    for (key, (_, _, cells)) in &store.tiles {
        if map.tile(fleetmap_slam::grid::TileIndex::new(key.0, key.1)).is_none() {
            assert!(cells.iter().all(|&c| c == 0), "tile {key:?} of an abandoned lineage was not retracted");
        }
    }
}

#[test]
fn bad_configuration_and_input_are_rejected() {
    let slam = GridSlamConfig { particles: 2, ..GridSlamConfig::default() };
    let rng = || ChaCha8Rng::seed_from_u64(0);
    let id = Pose2::identity();
    let bad_id = GridCoreConfig { robot_id: "a/b".into(), ..GridCoreConfig::default() };
    assert!(GridCore::new(bad_id, slam, id, id, rng()).is_err());
    let bad_share = GridCoreConfig { anti_entropy_bytes: 1 << 20, ..GridCoreConfig::default() };
    assert!(GridCore::new(bad_share, slam, id, id, rng()).is_err());
    let mut odd_resolution = slam;
    odd_resolution.grid.resolution_m = 0.0525;
    assert!(GridCore::new(GridCoreConfig::default(), odd_resolution, id, id, rng()).is_err());

    let (mut core, _) = core_on_fixture(3, 2);
    let scan = fleetmap_slam::grid::Scan {
        angle_min_rad: 0.0,
        angle_increment_rad: 0.01,
        range_min_m: 0.0,
        range_max_m: 10.0,
        ranges_m: vec![1.0; 10],
    };
    let nan = Pose2::new(f64::NAN, 0.0, 0.0);
    assert!(core.handle_scan(10.0, &nan, &scan).is_err());
    assert!(core.handle_scan(0.0, &id, &scan).is_err(), "time went backwards");
}

/// Whether `store` holds the core's current best map: every tile's cells, and all-unknown for
/// the tiles the map no longer has.
fn store_holds_the_map(store: &TileStore, core: &GridCore) -> bool {
    let map = core.map();
    map.tiles().all(|(index, tile)| {
        store.tiles.get(&(index.x, index.y)).is_some_and(|s| s.2 == quantized_cells(tile.log_odds()))
    }) && store.tiles.iter().all(|(key, (_, _, cells))| {
        map.tile(fleetmap_slam::grid::TileIndex::new(key.0, key.1)).is_some() || cells.iter().all(|&c| c == 0)
    })
}

#[test]
fn an_ack_queues_again_exactly_the_tiles_last_sent_after_it() {
    let (mut core, mut messages) = core_on_fixture(40, 2);
    // Drain the changed queue, so that only the ack fills it again.
    while core.dirty_count() > 0 {
        messages.push(core.build_message(50.0));
        assert!(messages.len() < 10_000);
    }
    let mut last_sent: BTreeMap<(i32, i32), u64> = BTreeMap::new();
    for envelope in &messages {
        for tile in &envelope.body.as_grid_tiles().unwrap().tiles {
            last_sent.insert((tile.tile_x, tile.tile_y), envelope.seq);
        }
    }
    // The server stored everything up to the middle message, and lost everything after it.
    let acked = messages[messages.len() / 2].seq;
    let mut store = TileStore::default();
    messages.iter().filter(|m| m.seq <= acked).for_each(|m| store.apply(m));
    assert!(!store_holds_the_map(&store, &core), "the lost tail matters");
    let expected: std::collections::BTreeSet<(i32, i32)> =
        last_sent.iter().filter(|&(_, &seq)| seq > acked).map(|(&key, _)| key).collect();
    assert!(
        !expected.is_empty() && expected.len() < last_sent.len(),
        "{} of {}",
        expected.len(),
        last_sent.len()
    );

    let epoch = core.config().epoch;
    match core.handle_ack(Some(proto::StoredSeq { epoch, seq: acked })) {
        GridAckOutcome::Resend { tiles, retractions } => assert_eq!(tiles + retractions, expected.len()),
        other => panic!("{other:?}"),
    }
    assert_eq!(core.dirty_count(), expected.len());
    // The changed share carries them at once: when the queue is drained the server holds the map.
    let mut resent = std::collections::BTreeSet::new();
    while core.dirty_count() > 0 {
        let envelope = core.build_message(60.0);
        resent.extend(envelope.body.as_grid_tiles().unwrap().tiles.iter().map(|t| (t.tile_x, t.tile_y)));
        store.apply(&envelope);
    }
    assert!(expected.is_subset(&resent));
    assert!(store_holds_the_map(&store, &core));

    // Everything acknowledged: nothing to resend. Nothing of this epoch stored: every tile.
    let newest = core.next_seq() - 1;
    assert_eq!(
        core.handle_ack(Some(proto::StoredSeq { epoch, seq: newest })),
        GridAckOutcome::Resend { tiles: 0, retractions: 0 }
    );
    match core.handle_ack(None) {
        GridAckOutcome::Resend { tiles, retractions } => assert_eq!(tiles + retractions, last_sent.len()),
        other => panic!("{other:?}"),
    }
    assert_eq!(
        core.handle_ack(Some(proto::StoredSeq { epoch: epoch + 1, seq: 0 })),
        GridAckOutcome::NewerEpochOnServer { server_epoch: epoch + 1 }
    );
}
