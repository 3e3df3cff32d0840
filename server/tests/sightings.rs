//! Robot-robot sightings through `ServerCore` in `Estimate` mode: two robots with unknown start
//! poses and no landmarks in common are aligned by mutual sightings alone; wrong sightings are
//! kept out by PCM; duplicated and reordered sighting messages give the same alignment; bad
//! sighting messages are rejected and counted, and change nothing; a server restarted on its
//! store keeps the sightings and the alignment they gave; the sightings of one encounter
//! count as one piece of evidence, so an estimate that jumped cannot align a robot alone.
//!
//! The scene is built by hand (seeded ChaCha8): robot r1's map frame is the world, robot r2's
//! is `WORLD_FROM_R2`; both drive circles near each other and see each other every 12 s, r2
//! 0.05 s after r1, with range and bearing noise. Each robot reports its own pose in its own map
//! frame (exact, with a small covariance).

use std::f64::consts::PI;

use fleetmap_proto::{self as proto, keys::TopicKind};
use fleetmap_server::alignment::{AlignmentConfig, StartPoseMode};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_slam::alignment::CandidateKind;
use fleetmap_slam::geometry::{Pose2, wrap_angle};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// r2's map frame in the world (r1's frame).
const WORLD_FROM_R2: [f64; 3] = [3.0, -2.0, 1.1];
/// Measurement noise of the simulated sightings (below the server's default model).
const RANGE_STD_M: f64 = 0.05;
const BEARING_STD_RAD: f64 = 0.005;
/// Time between encounters \[s\] (more than the server's 10 s `encounter_gap_s`, so each is
/// its own) and r2's delay after r1 \[s\].
const ENCOUNTER_S: f64 = 12.0;
const DELAY_S: f64 = 0.05;

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller.
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

fn world_from_r2() -> Pose2 {
    Pose2::new(WORLD_FROM_R2[0], WORLD_FROM_R2[1], WORLD_FROM_R2[2])
}

/// World poses at `t`: r1 on a circle around (0, 0), r2 on one around (4, 1), both at 0.1 rad/s.
fn r1_at(t: f64) -> Pose2 {
    let a = 0.1 * t;
    Pose2::new(2.0 * a.cos(), 2.0 * a.sin(), wrap_angle(a + PI / 2.0))
}

fn r2_at(t: f64) -> Pose2 {
    let a = 0.1 * t + 1.0;
    Pose2::new(4.0 + 1.5 * a.cos(), 1.0 + 1.5 * a.sin(), wrap_angle(a + PI / 2.0))
}

fn estimate(p: &Pose2) -> proto::PoseEstimate {
    proto::PoseEstimate { pose: [p.x, p.y, p.theta], cov: [4e-4, 0.0, 0.0, 4e-4, 0.0, 1e-4] }
}

/// `observed` seen from `from` (world poses) with noise, reported with `from_in_map`.
fn sight(
    rng: &mut ChaCha8Rng,
    t_s: f64,
    observed: &str,
    from: &Pose2,
    to: &Pose2,
    from_in_map: &Pose2,
) -> proto::SightingEntry {
    let (dx, dy) = (to.x - from.x, to.y - from.y);
    proto::SightingEntry {
        t_s,
        observed: observed.into(),
        range_m: dx.hypot(dy) + RANGE_STD_M * gaussian(rng),
        bearing_rad: wrap_angle(dy.atan2(dx) - from.theta + BEARING_STD_RAD * gaussian(rng)),
        pose: estimate(from_in_map),
    }
}

/// Each robot's sightings of the other at `times`, r2's reported pose displaced in its map by
/// `r2_jump` (an estimate that jumped: `jump ⊕ true pose in the map`).
fn mutual(
    rng: &mut ChaCha8Rng,
    times: &[f64],
    r2_jump: &Pose2,
) -> (Vec<proto::SightingEntry>, Vec<proto::SightingEntry>) {
    let map_from_world = world_from_r2().inverse();
    let (mut by_r1, mut by_r2) = (Vec::new(), Vec::new());
    for &t in times {
        let (a, b) = (r1_at(t), r2_at(t));
        by_r1.push(sight(rng, t, "r2", &a, &b, &a));
        let t2 = t + DELAY_S;
        let (a2, b2) = (r1_at(t2), r2_at(t2));
        by_r2.push(sight(rng, t2, "r1", &b2, &a2, &r2_jump.compose(&map_from_world.compose(&b2))));
    }
    (by_r1, by_r2)
}

/// Each robot's sightings of the other at `count` encounters `0, 12, 24, …` s (each a single
/// mutual pair), r2's estimate right.
fn encounters(rng: &mut ChaCha8Rng, count: usize) -> (Vec<proto::SightingEntry>, Vec<proto::SightingEntry>) {
    let times: Vec<f64> = (0..count).map(|k| k as f64 * ENCOUNTER_S).collect();
    mutual(rng, &times, &Pose2::identity())
}

/// `robot`'s messages carrying `entries`, 3 per message, seqs from `first_seq`.
fn messages(robot: &str, first_seq: u64, entries: &[proto::SightingEntry]) -> Vec<(String, Vec<u8>)> {
    let key = proto::keys::robot_topic(proto::keys::DEFAULT_FLEET, robot, TopicKind::Sightings);
    entries
        .chunks(3)
        .zip(first_seq..)
        .map(|(chunk, seq)| {
            let t = chunk.last().map_or(0.0, |e| e.t_s);
            let body = proto::Body::RobotSightings(proto::RobotSightings {
                pose: chunk[0].pose,
                entries: chunk.to_vec(),
            });
            let envelope = proto::Envelope::new(robot.into(), 1, seq, t, body);
            (key.clone(), proto::encode(&envelope).unwrap())
        })
        .collect()
}

/// r1's messages carrying `by_r1`, then r2's carrying `by_r2`.
fn both(by_r1: &[proto::SightingEntry], by_r2: &[proto::SightingEntry]) -> Vec<(String, Vec<u8>)> {
    let mut msgs = messages("r1", 0, by_r1);
    msgs.extend(messages("r2", 0, by_r2));
    msgs
}

/// `one` (a one-entry sightings envelope of robot "r1", epoch 1, seq < 251) with 8 more copies
/// of its entry at later stamps, encoded as the wire would carry 9 entries.
fn nine_entries(one: &proto::Envelope) -> Vec<u8> {
    const COUNT_AT: usize = 14 + 1 + 72;
    let proto::Body::RobotSightings(body) = &one.body else { unreachable!("a sightings envelope") };
    let entry = &body.entries[0];
    let mut eight = one.clone();
    let proto::Body::RobotSightings(b) = &mut eight.body else { unreachable!("a sightings envelope") };
    b.entries = (0..8)
        .map(|i| proto::SightingEntry { t_s: entry.t_s + 1.0 + f64::from(i), ..entry.clone() })
        .collect();
    let mut bytes = proto::encode(&eight).unwrap();
    assert_eq!(bytes[COUNT_AT], 8);
    bytes[COUNT_AT] = 9;
    bytes.extend_from_slice(&proto::encode(one).unwrap()[COUNT_AT + 1..]);
    bytes
}

fn core_config() -> CoreConfig {
    CoreConfig {
        start_pose: StartPoseMode::Estimate,
        anchor_robot: Some("r1".into()),
        alignment: AlignmentConfig::default(),
        ..CoreConfig::default()
    }
}

fn core() -> ServerCore {
    ServerCore::new(core_config())
}

/// Delivers `msgs` in order at server times 0.1, 0.2, …, then polls; returns the core.
fn run(msgs: &[(String, Vec<u8>)]) -> ServerCore {
    let mut core = core();
    for (i, (key, bytes)) in msgs.iter().enumerate() {
        core.handle_keyed_message(0.1 * i as f64, key, bytes).unwrap();
    }
    core.poll_alignment(100.0);
    core
}

fn assert_close(got: &Pose2, want: &Pose2, xy_m: f64, theta_rad: f64) {
    let (dx, dy) = (got.x - want.x, got.y - want.y);
    assert!(dx.hypot(dy) < xy_m, "{got:?} vs {want:?}");
    assert!(wrap_angle(got.theta - want.theta).abs() < theta_rad, "{got:?} vs {want:?}");
}

#[test]
fn mutual_sightings_alone_align_two_robots_without_shared_landmarks() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (by_r1, by_r2) = encounters(&mut rng, 16);
    // Nothing else is sent: no landmark of either robot, so no landmark alignment can run.
    let msgs = both(&by_r1, &by_r2);
    let mut core = run(&msgs);
    let status = core.alignment_status("r2").unwrap();
    assert!(status.aligned, "{status:?}");
    assert_eq!(status.accepted_kind, Some(CandidateKind::Sighting));
    assert_eq!(status.attempts, 0, "no landmark alignment ran");
    // Measurement noise 5 cm / 0.3°, 1.5–6 m apart: the newest pair alone is good to ~0.1 m.
    assert_close(&status.world_from_robot, &world_from_r2(), 0.15, 0.03);
    // The server's pairing: 16 encounters, the newest 8 kept; `GET /api/v1/alignment` shows them.
    let stats = core.sighting_stats();
    assert_eq!((stats.stored, stats.mutual_pairs, stats.candidates), (32, 16, 8));
    let view = core.build_version(101.0).alignment;
    let r2 = view.robots.iter().find(|r| r.id == "r2").unwrap();
    assert_eq!(r2.evidence.accepted.sighting, 8);
    assert_eq!(r2.evidence.rejected.sighting, 0);
    assert_eq!((r2.evidence.accepted.landmarks, r2.reference.as_deref()), (0, Some("r1")));

    // Fewer than PCM's three consistent candidates: not aligned.
    let (few_r1, few_r2) = encounters(&mut ChaCha8Rng::seed_from_u64(12), 2);
    let msgs = both(&few_r1, &few_r2);
    assert!(!run(&msgs).alignment_status("r2").unwrap().aligned);
    // Each side's sightings 0.95 s apart from the other's (beyond the 0.5 s gap): no mutual
    // pair, nothing to align with.
    let late: Vec<_> = by_r2.iter().map(|e| proto::SightingEntry { t_s: e.t_s + 0.9, ..e.clone() }).collect();
    let msgs = both(&by_r1, &late);
    let core = run(&msgs);
    assert!(!core.alignment_status("r2").unwrap().aligned);
    assert_eq!(core.sighting_stats().mutual_pairs, 0);
}

#[test]
fn wrong_sightings_are_rejected_by_pcm_and_do_not_move_the_transform() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (mut by_r1, by_r2) = encounters(&mut rng, 16);
    // Three of the newest encounters: r1 saw some other robot (at another place) and labelled
    // it r2; r2 really saw r1 then, so each pairs into a wrong candidate.
    for k in [11, 13, 15] {
        by_r1[k].range_m += 1.5;
        by_r1[k].bearing_rad = wrap_angle(by_r1[k].bearing_rad + 0.6);
    }
    let msgs = both(&by_r1, &by_r2);
    let mut core = run(&msgs);
    let status = core.alignment_status("r2").unwrap();
    assert!(status.aligned, "{status:?}");
    assert_close(&status.world_from_robot, &world_from_r2(), 0.15, 0.03);
    let view = core.build_version(101.0).alignment;
    let r2 = view.robots.iter().find(|r| r.id == "r2").unwrap();
    assert_eq!((r2.evidence.accepted.sighting, r2.evidence.rejected.sighting), (5, 3));

    // As many wrong as right among the kept candidates, wrong ones mutually inconsistent: the
    // right clique still wins; every wrong one is outside it.
    let (mut by_r1, by_r2) = encounters(&mut ChaCha8Rng::seed_from_u64(22), 16);
    for (i, k) in [9, 11, 13, 15].into_iter().enumerate() {
        by_r1[k].range_m += 0.8 + 0.7 * i as f64;
        by_r1[k].bearing_rad = wrap_angle(by_r1[k].bearing_rad - 0.4 * (i as f64 + 1.0));
    }
    let msgs = both(&by_r1, &by_r2);
    let core = run(&msgs);
    let status = core.alignment_status("r2").unwrap();
    assert!(status.aligned, "{status:?}");
    assert_close(&status.world_from_robot, &world_from_r2(), 0.15, 0.03);
    assert_eq!(status.tally.rejected(CandidateKind::Sighting), 4);
}

#[test]
fn one_encounter_is_one_piece_of_evidence_so_a_jumped_estimate_aligns_nothing() {
    // MR.CLAM dataset 9's failure: r2's estimate jumped (here 1.5 m and 0.4 rad in its map)
    // and the two robots then saw each other every second for 8 s. Every mutual pair of that
    // encounter gives the same wrong transform, so they agree with each other.
    let jump = Pose2::new(1.5, -0.5, 0.4);
    let burst: Vec<f64> = (0..9).map(f64::from).collect();
    // The burst, then single-pair encounters at `later` s after r2's estimate recovered.
    let burst_then = |seed: u64, later: &[f64]| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut by_r1, mut by_r2) = mutual(&mut rng, &burst, &jump);
        let (later_r1, later_r2) = mutual(&mut rng, later, &Pose2::identity());
        by_r1.extend(later_r1);
        by_r2.extend(later_r2);
        run(&both(&by_r1, &by_r2))
    };
    let core = burst_then(51, &[]);
    assert_eq!((core.sighting_stats().mutual_pairs, core.sighting_stats().candidates), (9, 1));
    assert!(
        !core.alignment_status("r2").unwrap().aligned,
        "one encounter is one candidate, fewer than PCM's three"
    );

    // Three encounters after the burst: the burst disagrees with them, and they align r2
    // correctly without it.
    let status = burst_then(52, &[30.0, 45.0, 60.0]).alignment_status("r2").unwrap();
    assert!(status.aligned, "{status:?}");
    assert_close(&status.world_from_robot, &world_from_r2(), 0.15, 0.03);
    assert_eq!(status.tally.rejected(CandidateKind::Sighting), 1);

    // Two good encounters and the jumped one: no three agree, so r2 stays unaligned rather
    // than trusting either side.
    assert!(!burst_then(53, &[30.0, 45.0]).alignment_status("r2").unwrap().aligned);
}

#[test]
fn duplicated_and_reordered_sighting_messages_give_the_same_alignment() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let (by_r1, by_r2) = encounters(&mut rng, 16);
    let msgs = both(&by_r1, &by_r2);
    let reference = run(&msgs).alignment_status("r2").unwrap();
    assert!(reference.aligned);
    for seed in 0..4 {
        // Every message twice, the second copy of r1's with another seq (a repeat in a later
        // message), all shuffled.
        let mut scrambled = msgs.clone();
        scrambled.extend(messages("r1", 100, &by_r1));
        scrambled.extend(msgs.iter().cloned());
        scrambled.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
        let core = run(&scrambled);
        let status = core.alignment_status("r2").unwrap();
        assert_eq!(status.world_from_robot, reference.world_from_robot, "shuffle {seed}");
        assert_eq!(status.covariance, reference.covariance, "shuffle {seed}");
        assert_eq!(status.tally, reference.tally, "shuffle {seed}");
        assert_eq!(core.sighting_stats().stored, 32);
    }
}

#[test]
fn bad_sighting_messages_are_rejected_counted_and_change_nothing() {
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let (by_r1, by_r2) = encounters(&mut rng, 16);
    let msgs = both(&by_r1, &by_r2);
    let mut core = run(&msgs);
    let before = (core.alignment_status("r2").unwrap(), core.sighting_stats(), core.stats().accepted);

    let key = |robot: &str, kind| proto::keys::robot_topic(proto::keys::DEFAULT_FLEET, robot, kind);
    let envelope = |robot: &str, seq, entries: Vec<proto::SightingEntry>| {
        let body = proto::Body::RobotSightings(proto::RobotSightings { pose: entries[0].pose, entries });
        proto::Envelope::new(robot.into(), 1, seq, 50.0, body)
    };
    let mut nan = by_r1[3].clone();
    nan.t_s = 40.0;
    nan.range_m = f64::NAN;
    let mut unknown_id = by_r1[4].clone();
    unknown_id.t_s = 41.0;
    unknown_id.observed = "r2/x".into();
    let mut itself = by_r1[5].clone();
    itself.t_s = 42.0;
    itself.observed = "r1".into();
    let cases: Vec<(String, Vec<u8>, &str)> = vec![
        (
            key("r1", TopicKind::Sightings),
            proto::encode(&envelope("r1", 50, vec![nan])).unwrap(),
            "invalid_sightings",
        ),
        (
            key("r1", TopicKind::Sightings),
            proto::encode(&envelope("r1", 51, vec![unknown_id])).unwrap(),
            "invalid_sightings",
        ),
        (
            key("r1", TopicKind::Sightings),
            proto::encode(&envelope("r1", 52, vec![itself])).unwrap(),
            "invalid_sightings",
        ),
        // A message of r2 published on r1's key.
        (
            key("r1", TopicKind::Sightings),
            proto::encode(&envelope("r2", 53, vec![by_r2[0].clone()])).unwrap(),
            "robot_id_mismatch",
        ),
        // A sightings body on the landmark key.
        (
            key("r1", TopicKind::Landmarks),
            proto::encode(&envelope("r1", 54, vec![by_r1[0].clone()])).unwrap(),
            "topic_mismatch",
        ),
        // More than MAX_SIGHTING_ENTRIES: `encode` refuses to write it, so 8 entries with the
        // count byte (after the 14-byte header, the body tag and the 72-byte pose) made 9 and
        // a 9th entry appended.
        (
            key("r1", TopicKind::Sightings),
            nine_entries(&envelope("r1", 55, vec![by_r1[0].clone()])),
            "decode",
        ),
        // Over the message size limit.
        (key("r1", TopicKind::Sightings), vec![1; proto::MAX_MESSAGE_BYTES + 1], "decode"),
    ];
    for (i, (key, bytes, kind)) in cases.iter().enumerate() {
        let rejection = core.handle_keyed_message(60.0 + i as f64, key, bytes).unwrap_err();
        assert_eq!(rejection.reason.kind(), *kind, "case {i}: {}", rejection.reason);
    }
    core.poll_alignment(200.0);
    assert_eq!(core.alignment_status("r2").unwrap(), before.0);
    assert_eq!(core.sighting_stats(), before.1);
    assert_eq!(core.stats().accepted, before.2);
    assert_eq!(core.stats().rejected, cases.len() as u64);
    let status = core.robot_status("r1").unwrap();
    assert_eq!(status.rejected_by_reason.get("invalid_sightings"), Some(&3));
}

#[test]
fn a_server_restarted_on_its_store_keeps_the_sightings_and_their_alignment() {
    use fleetmap_server::sightings::SightingConfig;
    use fleetmap_server::store::Store;
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let (by_r1, by_r2) = encounters(&mut rng, 31);
    let mut msgs = both(&by_r1, &by_r2);
    msgs.shuffle(&mut ChaCha8Rng::seed_from_u64(42));
    // A bound below the 31 sightings per robot, so the store also sees evictions.
    let config = || CoreConfig {
        sightings: SightingConfig { max_per_observer: 20, ..SightingConfig::default() },
        ..core_config()
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("server.redb");
    let mut before = ServerCore::new(config());
    {
        let mut store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
        for (i, chunk) in msgs.chunks(5).enumerate() {
            for (key, bytes) in chunk {
                before.handle_keyed_message(i as f64, key, bytes).unwrap();
            }
            store.commit(&before.pending_durable()).unwrap();
            before.durable_committed();
        }
    }
    before.poll_alignment(100.0);
    let reference = before.alignment_status("r2").unwrap();
    assert!(reference.aligned && reference.accepted_kind == Some(CandidateKind::Sighting));
    assert_eq!(before.sighting_stats().stored, 40);

    let store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
    let stored = store.load().unwrap();
    let held = |state: &fleetmap_server::durable::StoredState| {
        let mut robots: Vec<_> =
            state.robots.iter().map(|r| (r.robot.robot_id.clone(), r.sightings.clone())).collect();
        robots.sort_by(|a, b| a.0.cmp(&b.0));
        robots
    };
    assert_eq!(held(&stored), held(&before.stored_state()), "the store holds what the core holds");
    let mut after = ServerCore::new(config());
    after.restore(0.0, stored).unwrap();
    after.poll_alignment(100.0);
    let restored = after.alignment_status("r2").unwrap();
    assert!(restored.aligned, "{restored:?}");
    assert_eq!(restored.world_from_robot, reference.world_from_robot);
    assert_eq!(restored.covariance, reference.covariance);
    assert_eq!(after.sighting_stats().stored, 40);

    // r2's new epoch (a new map frame) deletes its stored sightings; r1's stay.
    drop(store);
    let mut store = Store::open(&path, proto::keys::DEFAULT_FLEET).unwrap();
    let (next, _) = encounters(&mut rng, 1);
    let key = proto::keys::robot_topic(proto::keys::DEFAULT_FLEET, "r2", TopicKind::Sightings);
    let body = proto::Body::RobotSightings(proto::RobotSightings { pose: next[0].pose, entries: vec![] });
    let envelope = proto::Envelope::new("r2".into(), 2, 0, 70.0, body);
    after.handle_keyed_message(101.0, &key, &proto::encode(&envelope).unwrap()).unwrap();
    store.commit(&after.pending_durable()).unwrap();
    let counts: Vec<_> = held(&store.load().unwrap()).into_iter().map(|(id, s)| (id, s.len())).collect();
    assert_eq!(counts, vec![("r1".to_owned(), 20), ("r2".to_owned(), 0)]);
}
