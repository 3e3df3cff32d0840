//! Unknown start poses (`StartPoseMode::Estimate`) through `ServerCore`: robots with random
//! start poses and partially overlapping landmark maps, sent as robot-local ids.
//!
//! The scenes are built by hand (seeded ChaCha8): a field of landmarks, robots with random
//! `world_from_robot`, each seeing a share of the field along a random direction and revealing
//! it over rounds (its map grows), with anisotropic per-landmark noise. After each round every
//! robot sends all its current entries and the server polls at the round's time.

mod common;

use std::f64::consts::PI;
use std::sync::Arc;

use arc_swap::ArcSwap;
use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use common::{Msg, envelope, msg};
use fleetmap_proto as proto;
use fleetmap_server::alignment::{AlignmentConfig, StartPoseMode};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::{AppState, MapVersion, app};
use fleetmap_slam::alignment::{CandidateKind, RelativePoseCandidate};
use fleetmap_slam::geometry::{Pose2, wrap_angle};
use nalgebra::{Matrix2, Matrix3, Vector2};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tower::ServiceExt;

/// Rounds over which each robot reveals its share of the field.
const ROUNDS: usize = 8;
/// Server time between rounds \[s\] (the alignment interval is 1 s).
const ROUND_S: f64 = 2.0;

/// One landmark as a robot knows it.
#[derive(Debug, Clone)]
struct Seen {
    /// Index into the field.
    truth: usize,
    local_id: u32,
    entry: proto::LandmarkEntry,
}

#[derive(Debug, Clone)]
struct Robot {
    id: String,
    world_from_robot: Pose2,
    /// In reveal order.
    seen: Vec<Seen>,
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller.
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
}

fn field(rng: &mut ChaCha8Rng, offset: [f64; 2]) -> Vec<Vector2<f64>> {
    let n = rng.random_range(40..=60);
    (0..n)
        .map(|_| {
            Vector2::new(offset[0] + rng.random_range(0.0..30.0), offset[1] + rng.random_range(0.0..30.0))
        })
        .collect()
}

/// A robot at a random pose seeing `share` of `field` along a random direction.
fn robot(rng: &mut ChaCha8Rng, id: &str, field: &[Vector2<f64>], share: f64) -> Robot {
    let world_from_robot =
        Pose2::new(rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0), rng.random_range(-PI..PI));
    let direction = rng.random_range(-PI..PI);
    let (s, c) = f64::sin_cos(direction);
    let mut order: Vec<usize> = (0..field.len()).collect();
    order.sort_by(|&i, &j| (field[i].x * c + field[i].y * s).total_cmp(&(field[j].x * c + field[j].y * s)));
    order.truncate((share * field.len() as f64).ceil() as usize);
    let mut ids: Vec<u32> = (0..order.len() as u32).map(|i| 100 + 7 * i).collect();
    ids.shuffle(rng);
    let seen = order
        .iter()
        .zip(ids)
        .map(|(&truth, local_id)| {
            let major = rng.random_range(0.05..0.3);
            let minor = rng.random_range(0.05..=major);
            let phi = rng.random_range(-PI..PI);
            let r = Matrix2::new(phi.cos(), -phi.sin(), phi.sin(), phi.cos());
            let cov = r * Matrix2::new(major * major, 0.0, 0.0, minor * minor) * r.transpose();
            let noise = r * Vector2::new(major * gaussian(rng), minor * gaussian(rng));
            let mean = world_from_robot.inverse_transform_point(&field[truth]) + noise;
            let info = cov.try_inverse().unwrap();
            let info = 0.5 * (info + info.transpose());
            let eta = info * mean;
            let entry = proto::LandmarkEntry {
                landmark: local_id,
                scope: proto::IdScope::Local,
                information: [info[(0, 0)], info[(0, 1)], info[(1, 0)], info[(1, 1)]],
                information_vector: [eta.x, eta.y],
            };
            Seen { truth, local_id, entry }
        })
        .collect();
    Robot { id: id.to_owned(), world_from_robot, seen }
}

/// Robot `robot`'s messages of round `round` (all entries revealed so far, 16 per message),
/// numbered from `*seq`.
fn round_messages(robot: &Robot, round: usize, seq: &mut u64) -> Vec<Msg> {
    let revealed =
        (robot.seen.len() as f64 * (0.3 + 0.7 * round as f64 / (ROUNDS - 1) as f64)).ceil() as usize;
    robot.seen[..revealed.min(robot.seen.len())]
        .chunks(proto::MAX_LANDMARK_ENTRIES)
        .map(|chunk| {
            let m = msg(&envelope(&robot.id, 1, *seq, chunk.iter().map(|s| s.entry).collect()));
            *seq += 1;
            m
        })
        .collect()
}

fn estimate_core(anchor: &str) -> ServerCore {
    ServerCore::new(CoreConfig {
        instance_id: 7,
        start_pose: StartPoseMode::Estimate,
        anchor_robot: Some(anchor.to_owned()),
        alignment: AlignmentConfig::default(),
        ..CoreConfig::default()
    })
}

/// Every round's messages of every robot, in robot order.
fn rounds(robots: &[Robot]) -> Vec<Vec<Msg>> {
    let mut seqs = vec![0u64; robots.len()];
    (0..ROUNDS)
        .map(|round| {
            robots.iter().zip(&mut seqs).flat_map(|(r, seq)| round_messages(r, round, seq)).collect()
        })
        .collect()
}

/// Feeds every round, polling after each; returns the last version.
fn run(core: &mut ServerCore, rounds: &[Vec<Msg>]) -> MapVersion {
    let mut last = None;
    for (k, messages) in rounds.iter().enumerate() {
        let now_s = ROUND_S * (k + 1) as f64;
        for m in messages {
            core.handle_message(now_s - 0.5, &m.robot, &m.bytes).unwrap();
        }
        last = Some(core.build_version(now_s));
    }
    last.unwrap()
}

/// How far `estimate` (world = anchor's frame) puts `b`'s landmarks from where the truth
/// does \[m\] (the largest), and its rotation error \[rad\].
fn alignment_error(anchor: &Robot, b: &Robot, estimate: &Pose2) -> (f64, f64) {
    let truth = anchor.world_from_robot.inverse().compose(&b.world_from_robot);
    let mut worst: f64 = 0.0;
    for s in &b.seen {
        let mean_b = Vector2::new(s.entry.information_vector[0], s.entry.information_vector[1]);
        let info = Matrix2::new(
            s.entry.information[0],
            s.entry.information[1],
            s.entry.information[2],
            s.entry.information[3],
        );
        let mean_b = info.try_inverse().unwrap() * mean_b;
        worst = worst.max((truth.transform_point(&mean_b) - estimate.transform_point(&mean_b)).norm());
    }
    (worst, wrap_angle(estimate.theta - truth.theta).abs())
}

/// Merged landmarks with two or more members: (true pairs, false pairs).
fn merged_pairs(version: &MapVersion, robots: &[Robot]) -> (usize, usize) {
    let map: serde_json::Value = serde_json::from_slice(&version.json).unwrap();
    let truth_of = |label: &str| {
        let (robot, id) = label.split_once('/').unwrap();
        let robot = robots.iter().find(|r| r.id == robot).unwrap();
        let id: u32 = id.parse().unwrap();
        robot.seen.iter().find(|s| s.local_id == id).unwrap().truth
    };
    let (mut good, mut bad) = (0, 0);
    for l in map["landmarks"].as_array().unwrap() {
        let members: Vec<usize> =
            l["members"].as_array().unwrap().iter().map(|m| truth_of(m.as_str().unwrap())).collect();
        for w in members.windows(2) {
            if w[0] == w[1] { good += 1 } else { bad += 1 }
        }
    }
    (good, bad)
}

/// Correct: every landmark of `b` within 0.5 m of truth and < 3°; wrong: > 1 m or > 10°.
#[derive(Debug, Default)]
struct Tally {
    correct: usize,
    loose: usize,
    wrong: usize,
    unaligned: usize,
    merged_true: usize,
    merged_false: usize,
}

/// Robots `ids` in one field, each seeing 60–70 % of it.
fn scene(seed: u64, ids: &[&str]) -> Vec<Robot> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let field = field(&mut rng, [0.0, 0.0]);
    ids.iter()
        .map(|id| {
            let share = rng.random_range(0.6..0.7);
            robot(&mut rng, id, &field, share)
        })
        .collect()
}

fn overlapping_pair(seed: u64) -> Vec<Robot> {
    scene(seed, &["a", "b"])
}

/// One seed's outcome.
struct SeedResult {
    seed: u64,
    /// The alignment error `(m, rad)`, if aligned.
    error: Option<(f64, f64)>,
    /// Merged pairs `(true, false)`.
    merged: (usize, usize),
    /// The stored candidates: `(log₁₀ NFA, error m, error rad)`.
    candidates: Vec<(f64, f64, f64)>,
}

fn is_wrong((d, a): (f64, f64)) -> bool {
    d > 1.0 || a > 10f64.to_radians()
}

fn is_correct((d, a): (f64, f64)) -> bool {
    d <= 0.5 && a < 3f64.to_radians()
}

/// Runs the overlapping pair of every seed through a core (on two threads), prints the tally
/// and how meaningful the wrong and loose *candidates* were (PCM's inputs, accepted or not),
/// and returns the tally.
fn core_alignment_tally(seeds: std::ops::Range<u64>) -> Tally {
    let results: Vec<SeedResult> = std::thread::scope(|scope| {
        let handles: Vec<_> = [0u64, 1]
            .map(|half| {
                let seeds = seeds.clone();
                scope.spawn(move || {
                    seeds
                        .filter(|s| s % 2 == half)
                        .map(|seed| {
                            let robots = overlapping_pair(seed);
                            let mut core = estimate_core("a");
                            let version = run(&mut core, &rounds(&robots));
                            let status = core.alignment_status("b").unwrap();
                            let candidates = core
                                .alignment_candidates("b")
                                .iter()
                                .map(|c| {
                                    let (d, a) =
                                        alignment_error(&robots[0], &robots[1], &c.reference_from_robot);
                                    (c.log10_nfa.expect("landmark candidates only"), d, a)
                                })
                                .collect();
                            let error = status
                                .aligned
                                .then(|| alignment_error(&robots[0], &robots[1], &status.world_from_robot));
                            SeedResult { seed, error, merged: merged_pairs(&version, &robots), candidates }
                        })
                        .collect::<Vec<_>>()
                })
            })
            .into_iter()
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    let mut tally = Tally::default();
    let (mut candidates, mut wrong_candidates) = (0, 0);
    let (mut strongest_wrong, mut strongest_loose) = (f64::INFINITY, f64::INFINITY);
    for r in &results {
        match r.error {
            None => tally.unaligned += 1,
            Some(e) if is_wrong(e) => {
                tally.wrong += 1;
                eprintln!("seed {}: WRONG alignment {:.2} m, {:.1}°", r.seed, e.0, e.1.to_degrees());
            }
            Some(e) if is_correct(e) => tally.correct += 1,
            Some(_) => tally.loose += 1,
        }
        tally.merged_true += r.merged.0;
        tally.merged_false += r.merged.1;
        for &(nfa, d, a) in &r.candidates {
            candidates += 1;
            if is_wrong((d, a)) {
                wrong_candidates += 1;
                strongest_wrong = strongest_wrong.min(nfa);
            } else if !is_correct((d, a)) {
                strongest_loose = strongest_loose.min(nfa);
            }
        }
    }
    let n = results.len();
    eprintln!(
        "{n} seeds: correct {} ({:.0} %), loose {}, wrong {}, unaligned {}; merged pairs true {} false {}; \
         {candidates} candidates, {wrong_candidates} wrong (most meaningful log10 NFA {strongest_wrong:.2}), \
         most meaningful loose one {strongest_loose:.2}",
        tally.correct,
        100.0 * tally.correct as f64 / n as f64,
        tally.loose,
        tally.wrong,
        tally.unaligned,
        tally.merged_true,
        tally.merged_false
    );
    tally
}

/// Asserts what every seed set must hold: no wrong alignment, at most 2 % false merged pairs.
fn assert_never_wrong(tally: &Tally) {
    assert_eq!(tally.wrong, 0, "a wrong alignment was accepted: {tally:?}");
    let merged = tally.merged_true + tally.merged_false;
    assert!(merged > 0 && tally.merged_false * 50 <= merged, "over 2 % of merged pairs are false: {tally:?}");
}

#[test]
fn overlapping_robots_align_through_the_core_and_never_wrongly() {
    let tally = core_alignment_tally(2000..2040);
    assert_never_wrong(&tally);
    // Measured 37 of 40 (92 %) here, 97 % and 96 % on the validation seeds below; before
    // conclusive alignments, 62 %: the clique of 3 needed three accepted alignments of the
    // growing maps, and a pair whose maps stopped growing after one or two stayed unaligned.
    let n = tally.correct + tally.loose + tally.wrong + tally.unaligned;
    assert!(tally.correct * 100 >= 85 * n, "under 85 % aligned correctly: {tally:?}");
}

/// Other seeds than the test's, where `LandmarkAlignmentConfig::conclusive_log10_nfa` was
/// chosen (92000–92199) and checked (95000–95499). Run with
/// `cargo nextest run -p fleetmap-server --test alignment --run-ignored only --no-capture`.
#[test]
#[ignore = "validation: 700 seeds (~15 s); the test above measures on its own seeds"]
fn validation_seeds_align_through_the_core_and_never_wrongly() {
    for seeds in [92000..92200, 95000..95500] {
        assert_never_wrong(&core_alignment_tally(seeds));
    }
}

/// The map JSON without the per-robot message counters (duplicates count as messages).
fn comparable(version: &MapVersion) -> (serde_json::Value, serde_json::Value) {
    let mut map: serde_json::Value = serde_json::from_slice(&version.json).unwrap();
    for r in map["robots"].as_array_mut().unwrap() {
        r.as_object_mut().unwrap().remove("messages");
    }
    (map, serde_json::from_slice(&version.alignment_json).unwrap())
}

#[test]
fn fused_result_is_identical_under_shuffles_duplicates_and_resends() {
    for seed in [2002, 2005, 2011] {
        // Three robots, so references and the order of first messages vary too.
        let robots = scene(seed, &["a", "b", "c"]);
        let rounds = rounds(&robots);
        let reference = run(&mut estimate_core("a"), &rounds);
        let aligned = reference.alignment.robots.iter().filter(|r| r.aligned).count();
        for variant in 0..3u64 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed * 10 + variant);
            let mut shaken = Vec::new();
            for messages in &rounds {
                let mut delivered: Vec<Msg> = Vec::new();
                let mut dropped = Vec::new();
                for m in messages {
                    match rng.random_range(0..10) {
                        0 => dropped.push(m.clone()),
                        1 | 2 => delivered.extend([m.clone(), m.clone()]),
                        _ => delivered.push(m.clone()),
                    }
                }
                delivered.shuffle(&mut rng);
                // The dropped messages are re-sent (after the rest) before the round ends.
                dropped.shuffle(&mut rng);
                delivered.extend(dropped);
                shaken.push(delivered);
            }
            let version = run(&mut estimate_core("a"), &shaken);
            assert_eq!(comparable(&version), comparable(&reference), "seed {seed} variant {variant}");
        }
        eprintln!("seed {seed}: {aligned} of 3 robots aligned, identical under 3 delivery orders");
    }
}

#[test]
fn robots_that_never_overlap_stay_unaligned_in_their_own_layer() {
    for seed in 3000..3010 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let field_a = field(&mut rng, [0.0, 0.0]);
        let field_b = field(&mut rng, [200.0, 0.0]);
        let a = robot(&mut rng, "a", &field_a, 1.0);
        let b = robot(&mut rng, "b", &field_b, 1.0);
        let mut core = estimate_core("a");
        let version = run(&mut core, &rounds(&[a.clone(), b.clone()]));
        let status = core.alignment_status("b").unwrap();
        assert!(!status.aligned, "seed {seed}: unrelated maps aligned: {status:?}");
        assert!(status.attempts > 0, "seed {seed}: alignment never tried");
        let map: serde_json::Value = serde_json::from_slice(&version.json).unwrap();
        let landmarks = map["landmarks"].as_array().unwrap();
        assert_eq!(landmarks.len(), a.seen.len(), "seed {seed}: only a's landmarks are merged");
        assert!(landmarks.iter().all(|l| l["members"].as_array().unwrap().len() == 1));
        assert!(landmarks.iter().all(|l| l["id"].as_str().unwrap().starts_with("a/")));
        let layers = map["layers"].as_array().unwrap();
        assert_eq!(layers.len(), 1);
        assert_eq!((layers[0]["robot"].as_str(), layers[0]["frame"].as_str()), (Some("b"), Some("b")));
        assert_eq!(layers[0]["landmarks"].as_array().unwrap().len(), b.seen.len());
        let robots = map["robots"].as_array().unwrap();
        assert_eq!(robots.iter().map(|r| r["aligned"].as_bool().unwrap()).collect::<Vec<_>>(), [true, false]);
    }
}

/// A seed of the overlapping scene on which `b` aligns; searched, not assumed.
fn aligned_scene() -> (Vec<Robot>, ServerCore) {
    for seed in 2000..2040 {
        let robots = overlapping_pair(seed);
        let mut core = estimate_core("a");
        run(&mut core, &rounds(&robots));
        if core.alignment_status("b").unwrap().aligned {
            return (robots, core);
        }
    }
    panic!("no overlapping seed aligned");
}

#[test]
fn spurious_candidates_do_not_move_an_accepted_transform() {
    let (robots, mut core) = aligned_scene();
    let before = core.alignment_status("b").unwrap();
    let clique = before.tally.accepted(CandidateKind::Landmarks);
    let map_before = comparable(&core.build_version(100.0)).0;
    let truth = robots[0].world_from_robot.inverse().compose(&robots[1].world_from_robot);
    let candidate = |pose: Pose2, kind| RelativePoseCandidate {
        a_from_b: pose,
        covariance: Matrix3::from_diagonal(&nalgebra::Vector3::new(0.04, 0.04, 0.001)),
        kind,
        tag: 0,
        conclusive: false,
    };
    // Random transforms, and a mutually consistent decoy one smaller than the true clique.
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut injected = 0;
    for _ in 0..3 {
        let pose = Pose2::new(
            rng.random_range(-30.0..30.0),
            rng.random_range(-30.0..30.0),
            rng.random_range(-PI..PI),
        );
        core.add_candidate(101.0, "b", "a", &candidate(pose, CandidateKind::Sighting)).unwrap();
        injected += 1;
    }
    let decoy = truth.compose(&Pose2::new(4.0, -3.0, 0.6));
    for k in 0..clique.saturating_sub(1).min(3) {
        let jitter = Pose2::new(0.01 * k as f64, 0.0, 0.001);
        core.add_candidate(101.0, "b", "a", &candidate(decoy.compose(&jitter), CandidateKind::Grid)).unwrap();
        injected += 1;
    }
    // Bad input is refused and counted, changing nothing.
    let mut nan = candidate(truth, CandidateKind::Sighting);
    nan.covariance[(0, 0)] = f64::NAN;
    assert!(core.add_candidate(101.0, "b", "a", &nan).is_err());
    assert!(core.add_candidate(101.0, "b", "nobody", &candidate(truth, CandidateKind::Sighting)).is_err());

    let version = core.build_version(102.0);
    let after = core.alignment_status("b").unwrap();
    assert!(after.aligned);
    assert_eq!(after.world_from_robot, before.world_from_robot, "the transform moved");
    assert_eq!(after.covariance, before.covariance);
    assert_eq!(after.tally.accepted(CandidateKind::Landmarks), clique);
    let rejected: usize = CandidateKind::ALL.iter().map(|&k| after.tally.rejected(k)).sum::<usize>()
        - CandidateKind::ALL.iter().map(|&k| before.tally.rejected(k)).sum::<usize>();
    assert_eq!(rejected, injected, "every spurious candidate is rejected");
    let mut map_after = comparable(&version).0;
    map_after["version"] = map_before["version"].clone();
    assert_eq!(map_after, map_before, "the merged map moved");
}

#[test]
fn known_mode_is_unchanged_and_every_robot_is_aligned() {
    let robots = overlapping_pair(2000);
    let mut core = ServerCore::new(CoreConfig::default());
    let version = run(&mut core, &rounds(&robots));
    let map: serde_json::Value = serde_json::from_slice(&version.json).unwrap();
    assert!(map.get("layers").is_none());
    let landmarks = map["landmarks"].as_array().unwrap();
    assert_eq!(landmarks.len(), robots[0].seen.len() + robots[1].seen.len(), "local ids are never fused");
    assert!(landmarks.iter().all(|l| l.get("members").is_none()));
    assert!(map["robots"].as_array().unwrap().iter().all(|r| r["aligned"] == true));
    let alignment: serde_json::Value = serde_json::from_slice(&version.alignment_json).unwrap();
    assert_eq!(alignment["mode"], "known");
    assert_eq!(alignment["robots"][1]["aligned"], true);
    assert_eq!(
        alignment["robots"][1]["world_from_robot"],
        serde_json::json!({"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0})
    );
}

async fn get(
    state: &AppState,
    uri: &str,
    etag: Option<&str>,
) -> (StatusCode, axum::http::HeaderMap, Vec<u8>) {
    let mut request = Request::builder().uri(uri);
    if let Some(etag) = etag {
        request = request.header(header::IF_NONE_MATCH, etag);
    }
    let response = app(state.clone()).oneshot(request.body(Body::empty()).unwrap()).await.unwrap();
    let status = response.status();
    let headers = response.headers().clone();
    let body = axum::body::to_bytes(response.into_body(), 1 << 22).await.unwrap().to_vec();
    (status, headers, body)
}

#[tokio::test]
async fn alignment_endpoint_and_map_flags() {
    let (robots, mut core) = aligned_scene();
    // A third robot in an unrelated field: never aligned.
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let far = field(&mut rng, [500.0, 500.0]);
    let c = robot(&mut rng, "c", &far, 1.0);
    let mut seq = 0;
    for m in round_messages(&c, ROUNDS - 1, &mut seq) {
        core.handle_message(200.0, &m.robot, &m.bytes).unwrap();
    }
    let version = core.build_version(201.0);
    let state = AppState::new(Arc::new(ArcSwap::from_pointee(version)));

    let (status, headers, body) = get(&state, "/api/v1/alignment", None).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    let etag = headers[header::ETAG].to_str().unwrap().to_owned();
    let json: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(json["mode"], "estimate");
    assert_eq!(json["anchor"], "a");
    let ids: Vec<&str> =
        json["robots"].as_array().unwrap().iter().map(|r| r["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["a", "b", "c"]);
    let [a, b, cj] = [0, 1, 2].map(|i| &json["robots"][i]);
    assert_eq!((a["aligned"].as_bool(), a["anchor"].as_bool()), (Some(true), Some(true)));
    assert_eq!(a["world_from_robot"], serde_json::json!({"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0}));
    assert_eq!((b["aligned"].as_bool(), b["reference"].as_str()), (Some(true), Some("a")));
    let truth = robots[0].world_from_robot.inverse().compose(&robots[1].world_from_robot);
    let x = b["world_from_robot"]["x_m"].as_f64().unwrap();
    let theta = b["world_from_robot"]["theta_rad"].as_f64().unwrap();
    assert!(wrap_angle(theta - truth.theta).abs() < 3f64.to_radians() && (x - truth.x).abs() < 2.0);
    let cov = b["covariance"].as_array().unwrap();
    assert_eq!(cov.len(), 3);
    assert!(cov.iter().all(|row| row.as_array().unwrap().len() == 3));
    let (c01, c10) = (cov[0][1].as_f64().unwrap(), cov[1][0].as_f64().unwrap());
    assert!(cov[0][0].as_f64().unwrap() > 0.0 && (c01 - c10).abs() <= 1e-12 * cov[0][0].as_f64().unwrap());
    assert!(b["evidence"]["accepted"]["landmarks"].as_u64().unwrap() >= 3);
    for kind in ["landmarks", "grid", "sighting"] {
        assert!(b["evidence"]["rejected"][kind].is_u64());
    }
    assert!(b["last_changed_s"].as_f64().unwrap() > 0.0);
    assert_eq!(cj["aligned"], false);
    assert_eq!(cj["last_changed_s"], serde_json::Value::Null);

    let (status, headers, _) = get(&state, "/api/v1/alignment", Some(&etag)).await;
    assert_eq!((status, headers[header::ETAG].to_str().unwrap()), (StatusCode::NOT_MODIFIED, etag.as_str()));
    let (status, _, body) = get(&state, "/api/v1/alignment?robot=b", None).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(serde_json::from_slice::<serde_json::Value>(&body).unwrap(), *b);
    let (status, _, body) = get(&state, "/api/v1/alignment?robot=zz", None).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert!(String::from_utf8_lossy(&body).contains("unknown robot"));
    let (status, _, _) = get(&state, "/api/v1/alignment?colour=red", None).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);

    let (status, _, body) = get(&state, "/api/v1/map", None).await;
    assert_eq!(status, StatusCode::OK);
    let map: serde_json::Value = serde_json::from_slice(&body).unwrap();
    let flags: Vec<(&str, bool)> = map["robots"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["id"].as_str().unwrap(), r["aligned"].as_bool().unwrap()))
        .collect();
    assert_eq!(flags, [("a", true), ("b", true), ("c", false)]);
    assert_eq!(map["layers"][0]["robot"], "c");
    assert!(
        map["landmarks"].as_array().unwrap().iter().all(|l| !l["id"].as_str().unwrap().starts_with("c/"))
    );
}
