//! The agent's outbox across a crash, in process (agent shell bookkeeping and `ServerCore`, no
//! network): an agent whose messages only partly reach the server — some refused by its link,
//! then a partition — is killed and restarted from its state directory; after the restart and
//! an ack the server holds every landmark entry the agent built before the crash, exactly as a
//! server that received every message does. Bad state directories are refused, naming the file.

use std::collections::BTreeMap;

use fleetmap_agent::FilterKind;
use fleetmap_agent::outbox::OUTBOX_FILE;
use fleetmap_agent::shell::RobotAgent;
use fleetmap_proto::{self as proto, IdScope, StoredSeq};
use fleetmap_server::{CoreConfig, ServerCore};

fn scenario() -> fleetmap_sim::Scenario {
    let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").unwrap();
    scenario.robots.count = Some(1);
    scenario.duration_s = 40.0;
    scenario
}

fn deliver(server: &mut ServerCore, envelope: &proto::Envelope) {
    let bytes = proto::encode(envelope).unwrap();
    server.handle_message(envelope.stamp_s, &envelope.robot_id, &bytes).unwrap();
}

/// What a server stores of robot `r1`: its landmark entries (bits of `Λ` and `η`, a retraction
/// all zero), and its newest `(epoch, seq)` (what the ack queryable answers once committed).
type Entries = BTreeMap<(IdScope, u32), [u64; 6]>;

fn stored(server: &ServerCore) -> (Entries, Option<StoredSeq>) {
    let state = server.stored_state();
    let Some(robot) = state.robots.iter().find(|r| r.robot.robot_id == "r1") else {
        return (Entries::new(), None);
    };
    let entries = robot
        .landmarks
        .iter()
        .map(|l| {
            let v = [
                l.information[0],
                l.information[1],
                l.information[2],
                l.information[3],
                l.information_vector[0],
                l.information_vector[1],
            ];
            ((l.scope, l.landmark), v.map(f64::to_bits))
        })
        .collect();
    (entries, robot.robot.stored_seq())
}

#[test]
fn a_killed_agent_resends_what_the_server_had_not_acknowledged() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = scenario();
    let mut agent =
        RobotAgent::with_state_dir(&scenario, scenario.seed, "r1", FilterKind::Ekf, None, dir.path())
            .unwrap();
    let epoch = agent.epoch();
    assert!(agent.outbox().is_some(), "a known-id landmark robot keeps an outbox");

    // Run until 30 s of the 40: the reference server receives every message; the lossy one
    // loses every fourth message at the agent's link (queue full), gets an ack at 15 s (the
    // link's periodic query), and is partitioned from the agent after 20 s. Each message is
    // in the outbox before it is delivered, as in `drive`.
    let mut reference = ServerCore::new(CoreConfig::default());
    let mut lossy = ServerCore::new(CoreConfig::default());
    let (mut messages, mut acked_half_way) = (0u64, false);
    let mut last_seq = 0;
    while let Some(sample) = agent.next_sample() {
        if sample.t_s > 30.0 {
            break;
        }
        let Some(envelope) = agent.step(&sample).unwrap() else { continue };
        deliver(&mut reference, &envelope);
        if sample.t_s <= 20.0 {
            if messages % 4 == 3 {
                agent.refused(&envelope);
            } else {
                deliver(&mut lossy, &envelope);
            }
        }
        if sample.t_s >= 15.0 && !acked_half_way {
            agent.handle_watermark(stored(&lossy).1);
            acked_half_way = true;
        }
        messages += 1;
        last_seq = envelope.seq;
    }
    assert!(messages > 40, "{messages} messages");
    let pending_at_crash = agent.outbox().unwrap().len();
    assert!(pending_at_crash > 0);
    let (want, _) = stored(&reference);
    let (before, ack_before) = stored(&lossy);
    assert!(want.len() > 20, "{} landmarks", want.len());
    assert_ne!(before, want, "the losses must matter");
    drop(agent); // kill -9: no shutdown, nothing saved after the last message

    // The restart continues the epoch and sends the outbox first: the fresh core's estimator
    // has no landmarks yet, so its messages carry nothing else.
    let mut agent =
        RobotAgent::with_state_dir(&scenario, scenario.seed, "r1", FilterKind::Ekf, None, dir.path())
            .unwrap();
    assert_eq!(agent.epoch(), epoch);
    assert_eq!(agent.outbox().unwrap().len(), pending_at_crash);
    assert_eq!(agent.replay_queued(), pending_at_crash);
    let mut resent = 0;
    while agent.replay_queued() > 0 {
        let envelope = agent.build_message(31.0).unwrap();
        assert!(envelope.seq > last_seq, "a restart never reuses a seq");
        assert!(proto::encode(&envelope).unwrap().len() <= proto::MAX_ENVELOPE_BYTES_WORST_CASE);
        deliver(&mut lossy, &envelope);
        resent += 1;
        assert!(resent <= pending_at_crash.div_ceil(12), "{resent} messages for {pending_at_crash} entries");
    }
    let (after, ack) = stored(&lossy);
    assert_eq!(after, want, "the server holds every entry of the fault-free run");
    assert!(ack > ack_before);
    // The ack covers the replayed entries: the outbox is empty, and so is its file once saved.
    agent.handle_ack(ack);
    assert!(agent.outbox().unwrap().is_empty());
    assert_eq!(agent.replay_queued(), 0);
    agent.save_outbox().unwrap();
    drop(agent);
    let agent = RobotAgent::with_state_dir(&scenario, scenario.seed, "r1", FilterKind::Ekf, None, dir.path())
        .unwrap();
    assert_eq!(agent.replay_queued(), 0);
}

#[test]
fn bad_state_directories_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let scenario = scenario();
    let open = |path: &std::path::Path| {
        RobotAgent::with_state_dir(&scenario, scenario.seed, "r1", FilterKind::Ekf, None, path).map(|_| ())
    };
    // A file where the directory should be.
    let not_a_dir = dir.path().join("file");
    std::fs::write(&not_a_dir, b"x").unwrap();
    let error = format!("{:#}", open(&not_a_dir).unwrap_err());
    assert!(error.contains(&not_a_dir.display().to_string()), "{error}");

    // A corrupt outbox: an error naming it, not a panic, and the file is left for inspection.
    let state = dir.path().join("state");
    open(&state).unwrap();
    let outbox = state.join(OUTBOX_FILE);
    std::fs::write(&outbox, b"fleetmap-agent-outbox/1\n\x02r1").unwrap();
    let error = format!("{:#}", open(&state).unwrap_err());
    assert!(error.contains(&outbox.display().to_string()) && error.contains("corrupt"), "{error}");
    assert!(outbox.exists());

    // A grid robot takes a new epoch on every start: it keeps no outbox, and removes one left.
    let office = fleetmap_sim::scenarios::load("office").unwrap();
    let grid = RobotAgent::with_state_dir(&office, office.seed, "r1", FilterKind::GridRbpf, Some(2), &state)
        .unwrap();
    assert!(grid.outbox().is_none());
    assert!(!outbox.exists());
}
