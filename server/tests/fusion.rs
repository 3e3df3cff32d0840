//! Fusion properties of `ServerCore` on realistic messages (3 EKF agent cores on the
//! simulator): order independence, idempotence, convergence under loss, epochs,
//! retractions, local scope, and rejection of malformed input.

mod common;

use common::{Fleet, Msg, assert_bit_identical, entry, envelope, msg, retraction};
use fleetmap_proto as proto;
use fleetmap_server::core::{CoreConfig, FusedEstimate, Outcome, RejectReason, ServerCore, UNKNOWN_ROBOT};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn core() -> ServerCore {
    ServerCore::new(CoreConfig::default())
}

fn feed(core: &mut ServerCore, messages: &[Msg]) {
    for (i, m) in messages.iter().enumerate() {
        core.handle_message(i as f64 * 1e-3, &m.robot, &m.bytes).expect("valid message");
    }
}

/// A fused map and each robot's (pose, last_seq).
type Fused = (Vec<(u32, FusedEstimate)>, Vec<([f64; 3], u64)>);

/// Fused map and robot (pose, last_seq) after feeding `messages`.
fn fuse(messages: &[Msg]) -> Fused {
    let mut core = core();
    feed(&mut core, messages);
    let robots = ["r1", "r2", "r3"].map(|r| {
        let s = core.robot_status(r).expect("robot known");
        (s.pose, s.last_seq)
    });
    (core.fused_landmarks(), robots.to_vec())
}

/// 3 robots, 40 s: the messages of the run, then the flush that carries every final state.
fn fleet_messages() -> (Fleet, Vec<Msg>, Vec<Msg>) {
    let mut fleet = Fleet::new(3, 40.0);
    let run = fleet.run();
    let flush = fleet.flush();
    (fleet, run, flush)
}

#[test]
fn order_duplicates_and_loss_give_bit_identical_maps() {
    let (fleet, run, flush) = fleet_messages();
    assert!(run.len() > 200, "{} messages", run.len());
    let all: Vec<Msg> = run.iter().chain(&flush).cloned().collect();
    let (in_order, robots) = fuse(&all);
    assert!(in_order.len() > 30, "only {} landmarks fused", in_order.len());
    assert!(in_order.iter().any(|(_, f)| f.contributors > 1), "no landmark seen by two robots");

    // The server's map is exactly the fusion of the agents' final states.
    assert_bit_identical(&in_order, &fleet.reference());

    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for trial in 0..5 {
        // Shuffled.
        let mut shuffled = all.clone();
        shuffled.shuffle(&mut rng);
        let (map, r) = fuse(&shuffled);
        assert_bit_identical(&in_order, &map);
        assert_eq!(r, robots, "trial {trial}: robot state differs");

        // Shuffled with every message delivered 1–3 times.
        let mut duplicated: Vec<Msg> =
            all.iter().flat_map(|m| std::iter::repeat_n(m.clone(), rng.random_range(1..=3))).collect();
        duplicated.shuffle(&mut rng);
        let (map, r) = fuse(&duplicated);
        assert_bit_identical(&in_order, &map);
        assert_eq!(r, robots);

        // 20% of the run's messages lost, the rest shuffled and duplicated; the flush (the
        // final anti-entropy pass) arrives.
        let mut lossy: Vec<Msg> = run.iter().filter(|_| rng.random_bool(0.8)).cloned().collect();
        lossy.extend(flush.iter().cloned());
        lossy.extend(lossy.clone().into_iter().filter(|_| rng.random_bool(0.2)));
        lossy.shuffle(&mut rng);
        let (map, r) = fuse(&lossy);
        assert_bit_identical(&in_order, &map);
        assert_eq!(r, robots);
    }
}

#[test]
fn duplicates_are_counted_and_never_applied() {
    let (_, run, flush) = fleet_messages();
    let all: Vec<Msg> = run.iter().chain(&flush).cloned().collect();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // Every message 1–3 times, shuffled within windows of 50 (so every copy is within the
    // 1,024 seqs the core remembers).
    let mut copies: Vec<Msg> =
        all.iter().flat_map(|m| std::iter::repeat_n(m.clone(), rng.random_range(1..=3))).collect();
    let extra = copies.len() - all.len();
    for window in copies.chunks_mut(50) {
        window.shuffle(&mut rng);
    }
    let mut fused = core();
    feed(&mut fused, &copies);
    let (duplicates, applied): (u64, u64) = ["r1", "r2", "r3"]
        .iter()
        .map(|r| fused.robot_status(r).unwrap())
        .map(|s| (s.duplicates, s.duplicates_applied))
        .fold((0, 0), |(d, a), (ds, as_)| (d + ds, a + as_));
    assert_eq!(duplicates, extra as u64);
    assert_eq!(applied, 0);
    // A message of a new epoch is not a duplicate of the old epoch's seq; its duplicate is.
    let mut epochs = core();
    let first = msg(&envelope("r1", 1, 5, vec![entry(1, 2.0, [1.0, 1.0])]));
    let next_epoch = msg(&envelope("r1", 2, 5, vec![entry(1, 3.0, [1.0, 1.0])]));
    feed(&mut epochs, &[first.clone(), next_epoch.clone(), first, next_epoch]);
    let status = epochs.robot_status("r1").unwrap();
    assert_eq!((status.duplicates, status.duplicates_applied, status.stale), (1, 0, 2));
}

#[test]
fn anti_entropy_converges_despite_20_percent_loss_everywhere() {
    let mut fleet = Fleet::new(3, 30.0);
    let run = fleet.run();
    let reference = fleet.reference();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut core = core();
    let mut delivered: Vec<Msg> = run.into_iter().filter(|_| rng.random_bool(0.8)).collect();
    delivered.shuffle(&mut rng);
    feed(&mut core, &delivered);
    // Keep sending anti-entropy messages, each lost with probability 0.2, until the map
    // matches; every landmark is re-sent every ~count/16 rounds, so this takes a few dozen.
    let mut rounds = 0;
    while core.fused_landmarks() != reference {
        rounds += 1;
        assert!(rounds < 500, "no convergence after {rounds} anti-entropy rounds");
        for m in fleet.heartbeat() {
            if rng.random_bool(0.8) {
                core.handle_message(1e3 + rounds as f64, &m.robot, &m.bytes).unwrap();
            }
        }
    }
    assert_bit_identical(&core.fused_landmarks(), &reference);
}

#[test]
fn malformed_messages_are_rejected_counted_and_change_nothing() {
    let (_fleet, run, flush) = fleet_messages();
    let mut core = core();
    feed(&mut core, &run[..run.len() / 2]);
    let before = core.fused_landmarks();
    let before_json = core.build_version(1.0).json;
    let stats_before = core.stats();

    let good = proto::decode(&run[run.len() / 2].bytes).unwrap();
    let robot = good.robot_id.clone();
    let with = |edit: &dyn Fn(&mut proto::LandmarkEntry)| {
        let mut e = good.clone();
        let proto::Body::LandmarkInfo(info) = &mut e.body else { unreachable!("a landmark message") };
        edit(&mut info.entries[0]);
        proto::encode(&e).unwrap()
    };
    let nan = with(&|e| e.information[0] = f64::NAN);
    let asymmetric = with(&|e| e.information[1] += 1.0);
    let not_psd = with(&|e| e.information = [1.0, 2.0, 2.0, 1.0]);
    let bad_retraction = with(&|e| {
        e.information = [0.0; 4];
        e.information_vector = [1.0, 0.0];
    });
    let full = proto::encode(&good).unwrap();
    let truncated = full[..full.len() - 3].to_vec();
    let mut trailing = full.clone();
    trailing.push(0);
    let garbage: Vec<u8> = (0..200u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8).collect();

    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("garbage", garbage),
        ("empty", Vec::new()),
        ("truncated", truncated),
        ("trailing", trailing),
        ("too long", vec![0; proto::MAX_MESSAGE_BYTES + 1]),
        ("nan", nan),
        ("asymmetric", asymmetric),
        ("not psd", not_psd),
        ("bad retraction", bad_retraction),
    ];
    for (what, bytes) in &cases {
        let err = core.handle_message(2.0, &robot, bytes).expect_err(what);
        assert_eq!(err.robot, robot, "{what}");
        match (*what, &err.reason) {
            ("garbage" | "empty" | "truncated" | "trailing" | "too long", RejectReason::Decode(_)) => {}
            ("nan" | "asymmetric" | "not psd" | "bad retraction", RejectReason::Invalid(_)) => {}
            _ => panic!("{what}: unexpected reason {:?}", err.reason),
        }
    }
    // A valid message published on another robot's key.
    let other = if robot == "r1" { "r2" } else { "r1" };
    let err = core.handle_message(2.0, other, &full).unwrap_err();
    assert!(matches!(err.reason, RejectReason::RobotIdMismatch { .. }), "{err}");
    assert_eq!(err.robot, other);
    // Invalid keys count under "unknown".
    let err = core.handle_keyed_message(2.0, "fleetmap/default/robots/r*/landmarks", &full).unwrap_err();
    assert_eq!(err.robot, UNKNOWN_ROBOT);
    let err = core.handle_keyed_message(2.0, "fleetmap/other/robots/r1/landmarks", &full).unwrap_err();
    assert!(matches!(err.reason, RejectReason::InvalidKey { .. }));
    let err = core.handle_message(2.0, "a/b", &full).unwrap_err();
    assert_eq!(err.robot, UNKNOWN_ROBOT);

    let stats = core.stats();
    assert_eq!(stats.rejected - stats_before.rejected, cases.len() as u64 + 4);
    assert_eq!(stats.accepted, stats_before.accepted);
    assert_eq!(core.robot_status(&robot).unwrap().rejected, cases.len() as u64);
    assert_eq!(core.robot_status(other).unwrap().rejected, 1);
    assert_eq!(core.robot_status(UNKNOWN_ROBOT).unwrap().rejected, 3);
    assert_bit_identical(&before, &core.fused_landmarks());
    let after = core.build_version(3.0);
    let landmarks =
        |json: &[u8]| serde_json::from_slice::<serde_json::Value>(json).unwrap()["landmarks"].clone();
    assert_eq!(landmarks(&before_json), landmarks(&after.json));

    // And it keeps serving: the rest still applies.
    feed(&mut core, &run[run.len() / 2..]);
    feed(&mut core, &flush);
    assert!(core.fused_landmarks().len() >= before.len());
}

#[test]
fn rejections_are_logged_at_most_once_per_robot_per_minute() {
    let mut core = core();
    let first = core.handle_message(0.0, "r1", b"junk").unwrap_err();
    assert!(first.log);
    for t in [1.0, 30.0, 59.9] {
        let r = core.handle_message(t, "r1", b"junk").unwrap_err();
        assert!(!r.log, "logged again at {t} s");
    }
    // Another robot has its own budget.
    assert!(core.handle_message(10.0, "r2", b"junk").unwrap_err().log);
    let again = core.handle_message(60.0, "r1", b"junk").unwrap_err();
    assert!(again.log);
    assert_eq!(again.suppressed, 3);
    assert_eq!(core.robot_status("r1").unwrap().rejected, 5);
}

#[test]
fn a_new_epoch_discards_the_old_one_in_any_order() {
    let old = [
        envelope("r1", 1, 0, vec![entry(1, 4.0, [1.0, 2.0]), entry(2, 4.0, [5.0, 5.0])]),
        envelope("r1", 1, 1, vec![entry(3, 4.0, [9.0, 1.0])]),
    ];
    let new = [envelope("r1", 2, 0, vec![entry(1, 9.0, [1.5, 2.5])])];
    let other = envelope("r2", 5, 3, vec![entry(2, 1.0, [5.2, 4.8])]);
    let messages: Vec<Msg> = old.iter().chain(&new).chain([&other]).map(msg).collect();

    let orders: [&[usize]; 4] = [&[0, 1, 2, 3], &[2, 0, 1, 3], &[3, 1, 2, 0], &[2, 3, 0, 1]];
    let mut results = Vec::new();
    for order in orders {
        let mut core = core();
        for &i in order {
            core.handle_message(0.0, &messages[i].robot, &messages[i].bytes).unwrap();
        }
        let fused = core.fused_landmarks();
        // Landmark 3 was only in epoch 1: gone. Landmark 2 only has r2 now.
        assert_eq!(fused.iter().map(|(id, _)| *id).collect::<Vec<_>>(), [1, 2], "order {order:?}");
        assert_eq!(fused[0].1.mean_m, [1.5, 2.5]);
        assert_eq!(fused[1].1.contributors, 1);
        let status = core.robot_status("r1").unwrap();
        assert_eq!((status.epoch, status.last_seq, status.landmarks_contributed), (2, 0, 1));
        results.push(fused);
    }
    for r in &results[1..] {
        assert_bit_identical(&results[0], r);
    }
    // A late message of the old epoch is ignored.
    let mut core = core();
    for m in [&messages[2], &messages[0]] {
        let outcome = core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
        if m == &messages[0] {
            assert_eq!(outcome, Outcome::OldEpoch);
        }
    }
    assert_eq!(core.fused_landmarks().len(), 1);
}

#[test]
fn a_forgotten_robot_is_dropped_until_its_next_epoch() {
    let mut core = core();
    let r1 = [
        msg(&envelope("r1", 3, 0, vec![entry(1, 4.0, [1.0, 2.0]), entry(2, 4.0, [5.0, 5.0])])),
        msg(&common::grid_envelope("r1", 3, 1, 50, vec![common::uniform_tile(0, 0, 1, 20)])),
    ];
    let r2 = msg(&envelope("r2", 1, 0, vec![entry(1, 4.0, [3.0, 2.0])]));
    feed(&mut core, &[r1[0].clone(), r1[1].clone(), r2]);
    assert_eq!(core.fused_landmarks()[0].1.mean_m, [2.0, 2.0]);
    core.snapshot(1.0).unwrap();

    assert_eq!(core.forget_robot(2.0, "r9"), None);
    let forgotten = core.forget_robot(2.0, "r1").unwrap();
    assert_eq!((forgotten.epoch, forgotten.landmarks, forgotten.tiles), (3, 2, 1));
    assert!(core.has_changes());
    let fused = core.fused_landmarks();
    assert_eq!(fused.iter().map(|(id, _)| *id).collect::<Vec<_>>(), [1], "only r2's landmark is left");
    assert_eq!((fused[0].1.mean_m, fused[0].1.contributors), ([3.0, 2.0], 1));
    assert_eq!(core.merged_tile(0, 0), None);
    let version = core.snapshot(3.0).unwrap();
    assert_eq!(version.landmarks, 1);

    // The forgotten epoch's messages, old and new, are ignored; the status stays.
    let late = msg(&envelope("r1", 3, 7, vec![entry(2, 4.0, [5.0, 5.0])]));
    for m in [&r1[0], &r1[1], &late] {
        assert_eq!(core.handle_message(4.0, &m.robot, &m.bytes).unwrap(), Outcome::OldEpoch);
    }
    assert_eq!(core.fused_landmarks().len(), 1);
    assert_eq!(core.merged_tile(0, 0), None);
    assert_eq!(core.robot_status("r1").unwrap().landmarks_contributed, 0);

    // A restarted agent (next epoch) contributes again.
    let restarted = msg(&envelope("r1", 4, 0, vec![entry(2, 4.0, [6.0, 6.0])]));
    assert!(matches!(
        core.handle_message(5.0, &restarted.robot, &restarted.bytes).unwrap(),
        Outcome::Applied { new_epoch: true, .. }
    ));
    assert_eq!(core.fused_landmarks().iter().map(|(id, _)| *id).collect::<Vec<_>>(), [1, 2]);
}

#[test]
fn retractions_remove_a_contribution_and_stay_removed() {
    let messages: Vec<Msg> = [
        envelope("r1", 1, 0, vec![entry(7, 4.0, [1.0, 1.0]), entry(8, 4.0, [2.0, 2.0])]),
        envelope("r2", 1, 0, vec![entry(7, 4.0, [3.0, 1.0])]),
        envelope("r1", 1, 1, vec![retraction(7)]),
    ]
    .iter()
    .map(msg)
    .collect();
    for order in [[0, 1, 2], [2, 1, 0], [1, 2, 0], [2, 0, 1]] {
        let mut core = core();
        for i in order {
            core.handle_message(0.0, &messages[i].robot, &messages[i].bytes).unwrap();
        }
        let fused = core.fused_landmarks();
        assert_eq!(fused.len(), 2, "order {order:?}");
        assert_eq!(fused[0].0, 7);
        assert_eq!(fused[0].1.contributors, 1, "order {order:?}: r1's retracted entry still counted");
        assert_eq!(fused[0].1.mean_m, [3.0, 1.0]);
        assert_eq!(core.robot_status("r1").unwrap().landmarks_contributed, 1);
    }
    // A landmark retracted by its only contributor disappears from the map.
    let mut core = core();
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 1, 0, vec![entry(9, 1.0, [0.0, 0.0])])).bytes)
        .unwrap();
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 1, 1, vec![retraction(9)])).bytes).unwrap();
    assert!(core.fused_landmarks().is_empty());
    assert_eq!(core.build_version(0.0).landmarks, 0);
}

#[test]
fn fusion_is_the_information_sum() {
    // Two robots see landmark 1 with information diag(1, 4) at (0, 0) and diag(3, 4) at (4, 2):
    // Λ = diag(4, 8), η = (12, 8) ⇒ μ = (3, 1), Σ = diag(1/4, 1/8).
    let a = proto::LandmarkEntry {
        landmark: 1,
        scope: proto::IdScope::Global,
        information: [1.0, 0.0, 0.0, 4.0],
        information_vector: [0.0, 0.0],
    };
    let b = proto::LandmarkEntry { information: [3.0, 0.0, 0.0, 4.0], information_vector: [12.0, 8.0], ..a };
    let mut core = core();
    for (robot, e) in [("r1", a), ("r2", b)] {
        core.handle_message(0.0, robot, &msg(&envelope(robot, 1, 0, vec![e])).bytes).unwrap();
    }
    let fused = core.fused_landmarks();
    assert_eq!(fused.len(), 1);
    let f = fused[0].1;
    assert_eq!(f.mean_m, [3.0, 1.0]);
    assert_eq!(f.cov_m2, [0.25, 0.0, 0.125]);
    assert_eq!(f.contributors, 2);
    // A singular sum is not served.
    let mut core = self::core();
    let rank_one =
        proto::LandmarkEntry { information: [1.0, 1.0, 1.0, 1.0], information_vector: [1.0, 1.0], ..a };
    core.handle_message(0.0, "r1", &msg(&envelope("r1", 1, 0, vec![rank_one])).bytes).unwrap();
    assert!(core.fused_landmarks().is_empty());
}

#[test]
fn local_landmarks_are_served_per_robot() {
    let local = |landmark, mean: [f64; 2]| proto::LandmarkEntry {
        scope: proto::IdScope::Local,
        ..entry(landmark, 2.0, mean)
    };
    let mut core = core();
    core.handle_message(0.0, "r2", &msg(&envelope("r2", 1, 0, vec![local(5, [1.0, 1.0])])).bytes).unwrap();
    core.handle_message(
        0.0,
        "r1",
        &msg(&envelope("r1", 1, 0, vec![local(5, [9.0, 9.0]), entry(5, 1.0, [0.0, 3.0])])).bytes,
    )
    .unwrap();
    assert_eq!(core.fused_landmarks().len(), 1, "only the global landmark 5 is fused");
    assert_eq!(core.local_landmarks("r1")[0].1.mean_m, [9.0, 9.0]);
    let version = core.build_version(0.0);
    let json: serde_json::Value = serde_json::from_slice(&version.json).unwrap();
    let ids: Vec<&str> =
        json["landmarks"].as_array().unwrap().iter().map(|l| l["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["5", "r1/5", "r2/5"]);
}

#[test]
fn versions_are_built_only_on_change_and_are_monotonic() {
    let mut core = core();
    assert!(core.snapshot(0.0).is_none());
    let m = msg(&envelope("r1", 1, 0, vec![entry(1, 1.0, [1.0, 2.0])]));
    core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
    let v1 = core.snapshot(0.1).unwrap();
    assert!(core.snapshot(0.2).is_none());
    // A duplicate is stale but counted (the robot's message count is part of the version).
    assert_eq!(core.handle_message(0.3, &m.robot, &m.bytes).unwrap(), Outcome::Stale);
    let v2 = core.snapshot(0.4).unwrap();
    assert_eq!((v1.version, v2.version), (1, 2));
    assert_ne!(v1.etag, v2.etag);
    let json: serde_json::Value = serde_json::from_slice(&v2.json).unwrap();
    assert_eq!(json["frame"], "world");
    assert_eq!(
        json["landmarks"][0],
        serde_json::json!({"id": "1", "x": 1.0, "y": 2.0, "cov": [1.0, 0.0, 1.0]})
    );
    assert_eq!(json["robots"][0]["messages"], 2);
    assert_eq!(json["robots"][0]["pose"], serde_json::json!([0.0, 1.0, 0.1]));
}
