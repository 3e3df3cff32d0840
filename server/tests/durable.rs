//! Durability: the core's pending changes, the redb store round trip (a restarted core serves
//! the same map bit for bit), epochs deleting records, bounded store size, bad store files.

mod common;

use common::{
    Fleet, Msg, assert_bit_identical, entry, envelope, grid_envelope, msg, retraction, uniform_tile,
};
use fleetmap_proto::{self as proto, IdScope, StoredSeq};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::durable::StoredState;
use fleetmap_server::store::{COMPACT_MIN_BYTES, Store, StoreError};

fn core() -> ServerCore {
    ServerCore::new(CoreConfig::default())
}

/// Applies `msgs` to `core`, then commits its pending changes to `store`.
fn apply_and_commit(core: &mut ServerCore, store: &mut Store, msgs: &[Msg]) {
    for m in msgs {
        core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
    }
    store.commit(&core.pending_durable()).unwrap();
    core.durable_committed();
}

/// A stored state in a canonical order (the store reads records in key order, the core in
/// robot order).
fn sorted(mut state: StoredState) -> StoredState {
    state.robots.sort_by(|a, b| a.robot.robot_id.cmp(&b.robot.robot_id));
    for robot in &mut state.robots {
        robot.landmarks.sort_by_key(|l| (l.scope, l.landmark));
        robot.tiles.sort_by_key(|t| t.tile);
    }
    state
}

fn local_entry(landmark: u32, w: f64, mean: [f64; 2]) -> proto::LandmarkEntry {
    proto::LandmarkEntry { scope: IdScope::Local, ..entry(landmark, w, mean) }
}

/// Three EKF robots of the simulator, grid tiles of two of them, local landmarks and a
/// retraction: every kind of record.
fn mixed_messages() -> Vec<Msg> {
    let mut fleet = Fleet::new(3, 40.0);
    let mut msgs = fleet.run();
    msgs.extend(fleet.flush());
    let seq = 100_000;
    msgs.push(msg(&grid_envelope(
        "r1",
        1,
        seq,
        50,
        vec![uniform_tile(0, 0, 1, -20), uniform_tile(-1, 2, 3, 40)],
    )));
    msgs.push(msg(&grid_envelope("r2", 1, seq, 50, vec![uniform_tile(0, 0, 2, 30)])));
    msgs.push(msg(&envelope(
        "r3",
        1,
        seq,
        vec![local_entry(0, 4.0, [1.0, 2.0]), local_entry(1, 9.0, [-3.0, 0.5]), retraction(2)],
    )));
    msgs
}

#[test]
fn pending_changes_carry_the_current_state_until_committed() {
    let mut core = core();
    assert!(!core.has_pending_durable());
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 1, 0, vec![entry(1, 1.0, [0.0, 0.0])])).bytes)
        .unwrap();
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 1, 3, vec![entry(1, 2.0, [1.0, 0.0])])).bytes)
        .unwrap();
    // An older message changes nothing stored: the record holds the newest entry.
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 1, 2, vec![entry(1, 5.0, [9.0, 0.0])])).bytes)
        .unwrap();
    let batch = core.pending_durable();
    assert_eq!(batch.reset_robots, Vec::<String>::new());
    assert_eq!(batch.robots.len(), 1);
    let robot = &batch.robots[0];
    assert_eq!(robot.robot.newest, Some((1, 3)));
    assert_eq!(robot.landmarks.len(), 1);
    assert_eq!(robot.landmarks[0].stamp, (1, 3));
    assert_eq!(robot.landmarks[0].information, [2.0, 0.0, 0.0, 2.0]);
    assert_eq!(batch.stored_seqs().collect::<Vec<_>>(), vec![("r1", StoredSeq { epoch: 1, seq: 3 })]);
    // Until committed, the same changes come back.
    assert_eq!(core.pending_durable(), batch);
    core.durable_committed();
    assert!(!core.has_pending_durable());
    assert!(core.pending_durable().is_empty());

    // A duplicate is not a change; a new epoch resets the robot's records.
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 1, 3, vec![entry(1, 2.0, [1.0, 0.0])])).bytes)
        .unwrap();
    assert!(!core.has_pending_durable());
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 2, 0, vec![entry(7, 1.0, [0.0, 0.0])])).bytes)
        .unwrap();
    let batch = core.pending_durable();
    assert_eq!(batch.reset_robots, vec!["r1".to_owned()]);
    assert_eq!(batch.robots[0].robot.epoch, 2);
    assert_eq!(batch.robots[0].landmarks.iter().map(|l| l.landmark).collect::<Vec<_>>(), vec![7]);
    // A rejected message is no change.
    core.durable_committed();
    assert!(core.handle_message(0.0, "r1", b"garbage").is_err());
    assert!(!core.has_pending_durable());
}

#[test]
fn a_restored_core_serves_the_same_map_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("server.redb");
    let msgs = mixed_messages();
    let mut before = core();
    {
        let mut store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
        for chunk in msgs.chunks(97) {
            apply_and_commit(&mut before, &mut store, chunk);
        }
    } // the store is closed here, as at a server's exit (or crash: every commit is durable)
    let version_before = before.build_version(1.0);

    let store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
    let stored = store.load().unwrap();
    assert_eq!(sorted(stored.clone()), sorted(before.stored_state()), "the store holds the accepted state");
    let mut after = core();
    after.restore(2.0, stored).unwrap();
    assert!(!after.has_pending_durable(), "restored state is not written back");
    let version_after = after.build_version(3.0);

    assert!(before.fused_landmarks().len() > 20);
    assert_bit_identical(&before.fused_landmarks(), &after.fused_landmarks());
    let locals = before.local_landmarks("r3");
    assert_eq!(locals.len(), 2);
    assert_bit_identical(&locals, &after.local_landmarks("r3"));
    assert_eq!(version_before.grid.resolution_mm, Some(50));
    assert_eq!(version_before.grid.merged, version_after.grid.merged);
    assert_eq!(version_before.grid.robots, version_after.grid.robots);
    let json =
        |v: &fleetmap_server::map::MapVersion| serde_json::from_slice::<serde_json::Value>(&v.json).unwrap();
    let (a, b) = (json(&version_before), json(&version_after));
    assert_eq!(a["landmarks"].to_string(), b["landmarks"].to_string());
    assert_eq!(a["layers"], b["layers"]);
    for (ra, rb) in a["robots"].as_array().unwrap().iter().zip(b["robots"].as_array().unwrap()) {
        for field in ["id", "pose", "last_seq", "aligned"] {
            assert_eq!(ra[field].to_string(), rb[field].to_string(), "robot {} {field}", ra["id"]);
        }
    }
    // The restored core goes on from the stored state: an older message is still stale.
    let stale = msg(&envelope("r3", 1, 5, vec![local_entry(0, 1.0, [0.0, 0.0])]));
    assert_eq!(after.handle_message(4.0, "r3", &stale.bytes), Ok(fleetmap_server::core::Outcome::Stale));
    // Restoring twice into one core is refused.
    assert!(after.restore(5.0, store.load().unwrap()).is_err());
}

#[test]
fn a_new_epoch_deletes_the_robots_old_records() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("server.redb");
    let mut store = Store::open(&path, "lab").unwrap();
    let mut core = ServerCore::new(CoreConfig { fleet: "lab".into(), ..CoreConfig::default() });
    let old: Vec<_> = (0..10).map(|id| entry(id, 1.0, [id as f64, 0.0])).collect();
    let first = vec![
        msg(&envelope("r1", 1, 0, old.clone())),
        msg(&envelope("r2", 1, 0, old)),
        msg(&grid_envelope("r1", 1, 1, 50, vec![uniform_tile(0, 0, 1, 5), uniform_tile(1, 0, 1, 5)])),
    ];
    apply_and_commit(&mut core, &mut store, &first);
    apply_and_commit(&mut core, &mut store, &[msg(&envelope("r1", 2, 0, vec![entry(3, 2.0, [3.0, 1.0])]))]);
    let stored = sorted(store.load().unwrap());
    let r1 = &stored.robots[0];
    assert_eq!((r1.robot.robot_id.as_str(), r1.robot.epoch), ("r1", 2));
    assert_eq!(r1.landmarks.iter().map(|l| l.landmark).collect::<Vec<_>>(), vec![3]);
    assert!(r1.tiles.is_empty(), "the old epoch's tiles are deleted");
    assert_eq!(stored.robots[1].landmarks.len(), 10, "other robots keep theirs");
    assert_eq!(sorted(core.stored_state()), stored);
}

#[test]
fn overwriting_the_same_entities_keeps_the_store_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("server.redb");
    let mut store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
    let mut core = core();
    let mut sizes = Vec::new();
    for seq in 0..1_200u64 {
        let w = 1.0 + seq as f64;
        let entries = (0..16).map(|id| entry(id, w, [id as f64, w])).collect();
        let tiles = (0..4).map(|x| uniform_tile(x, 0, 1 + seq as u32, (seq % 100) as i8)).collect();
        let msgs =
            [msg(&envelope("r1", 1, 2 * seq, entries)), msg(&grid_envelope("r1", 1, 2 * seq + 1, 50, tiles))];
        apply_and_commit(&mut core, &mut store, &msgs);
        if seq % 100 == 99 {
            sizes.push(store.file_bytes());
        }
    }
    let stored = store.load().unwrap();
    assert_eq!((stored.robots[0].landmarks.len(), stored.robots[0].tiles.len()), (16, 4));
    // 1,200 versions of 20 records (~25 KiB live) stay within the compaction bound, and the
    // size does not trend upwards.
    let largest = *sizes.iter().max().unwrap();
    assert!(largest <= 2 * COMPACT_MIN_BYTES, "store grew to {largest} bytes: {sizes:?}");
    let (early, late) = (sizes[..4].iter().max().unwrap(), sizes[sizes.len() - 4..].iter().max().unwrap());
    assert!(*late <= early.max(&COMPACT_MIN_BYTES) * 2, "store keeps growing: {sizes:?}");
    drop(store);
    let reopened = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
    assert!(
        reopened.file_bytes() <= largest,
        "compaction at opening: {sizes:?} then {}",
        reopened.file_bytes()
    );
}

#[test]
fn corrupt_foreign_and_other_fleet_stores_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();

    let garbage = dir.path().join("garbage.redb");
    std::fs::write(&garbage, vec![0x5a; 64 * 1024]).unwrap();
    let error = Store::open(&garbage, "lab").unwrap_err();
    assert!(matches!(error, StoreError::Open { .. }), "{error:?}");
    assert!(error.to_string().contains(&garbage.display().to_string()), "{error}");

    let foreign = dir.path().join("foreign.redb");
    {
        let db = redb::Database::create(&foreign).unwrap();
        let write = db.begin_write().unwrap();
        write
            .open_table(redb::TableDefinition::<u64, u64>::new("something_else"))
            .unwrap()
            .insert(1u64, 2u64)
            .unwrap();
        write.commit().unwrap();
    }
    let error = Store::open(&foreign, "lab").unwrap_err();
    assert!(matches!(error, StoreError::Foreign { .. }), "{error:?}");
    assert!(error.to_string().contains(&foreign.display().to_string()), "{error}");

    let lab = dir.path().join("lab.redb");
    drop(Store::open(&lab, "lab").unwrap());
    let error = Store::open(&lab, "other").unwrap_err();
    assert!(matches!(error, StoreError::OtherFleet { .. }), "{error:?}");
    assert!(error.to_string().contains("lab.redb"), "{error}");
    Store::open(&lab, "lab").unwrap();

    // A record of the wrong size is reported with its table and key.
    let corrupt = dir.path().join("corrupt.redb");
    {
        let mut store = Store::open(&corrupt, "lab").unwrap();
        let mut core = ServerCore::new(CoreConfig { fleet: "lab".into(), ..CoreConfig::default() });
        apply_and_commit(
            &mut core,
            &mut store,
            &[msg(&envelope("r1", 1, 0, vec![entry(4, 1.0, [0.0, 0.0])]))],
        );
    }
    {
        let db = redb::Database::create(&corrupt).unwrap();
        let write = db.begin_write().unwrap();
        write
            .open_table(redb::TableDefinition::<(&str, u8, u32), &[u8]>::new("landmarks"))
            .unwrap()
            .insert(("r1", 0u8, 4u32), [1u8, 2, 3].as_slice())
            .unwrap();
        write.commit().unwrap();
    }
    let error = Store::open(&corrupt, "lab").unwrap().load().unwrap_err();
    let text = error.to_string();
    assert!(matches!(error, StoreError::Corrupt { table: "landmarks", .. }), "{error:?}");
    assert!(text.contains("corrupt.redb") && text.contains("\"r1\", 0, 4"), "{text}");
}

#[test]
fn a_forgotten_epoch_stays_forgotten_after_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("server.redb");
    let mut store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
    let mut before = core();
    let r1 = msg(&envelope("r1", 3, 0, vec![entry(1, 1.0, [1.0, 2.0])]));
    let r2 = msg(&envelope("r2", 1, 0, vec![entry(2, 1.0, [4.0, 2.0])]));
    apply_and_commit(&mut before, &mut store, &[r1.clone(), r2]);
    assert!(before.forget_robot(2.0, "r1").is_some());
    apply_and_commit(&mut before, &mut store, &[]);
    drop(store);

    // A new server on the same store: r1's epoch 3 is still forgotten, so the agent that keeps
    // sending it (it has not restarted) does not bring its map back.
    let store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
    let stored = store.load().unwrap();
    let r1_record = stored.robots.iter().find(|r| r.robot.robot_id == "r1").unwrap();
    assert!(r1_record.robot.forgotten && r1_record.landmarks.is_empty(), "{r1_record:?}");
    let mut after = core();
    after.restore(3.0, stored).unwrap();
    let resent = msg(&envelope("r1", 3, 5, vec![entry(1, 1.0, [1.0, 2.0])]));
    for m in [&r1, &resent] {
        assert_eq!(after.handle_message(4.0, "r1", &m.bytes), Ok(fleetmap_server::core::Outcome::OldEpoch));
    }
    assert_eq!(after.fused_landmarks().iter().map(|(id, _)| *id).collect::<Vec<_>>(), [2]);
    // Its next epoch contributes again, and is no longer forgotten in the store.
    let restarted = msg(&envelope("r1", 4, 0, vec![entry(1, 1.0, [1.0, 2.0])]));
    assert!(matches!(
        after.handle_message(5.0, "r1", &restarted.bytes),
        Ok(fleetmap_server::core::Outcome::Applied { new_epoch: true, .. })
    ));
    let r1_now = after.stored_state().robots.into_iter().find(|r| r.robot.robot_id == "r1").unwrap();
    assert!(!r1_now.robot.forgotten);
}
