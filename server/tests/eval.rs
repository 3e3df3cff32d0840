//! The fleet evaluation (`fleetmap-server eval`) end to end on synthetic data: three robots
//! that start at different, unknown poses drive loops through one field of 15 landmarks (the
//! size of MR.CLAM's), their streams go through `run_fleet` — agent cores, encoded messages,
//! the server core in `Estimate` mode — and the scores are checked against what the data
//! allows: every robot aligned, no landmark of one robot merged with a different landmark of
//! another, map and trajectories close to the truth, bytes counted per robot.

use fleetmap_agent::FilterKind;
use fleetmap_agent::datasets::{PoseTrack, ReplayEvent, TimedPose};
use fleetmap_server::eval::{FleetRobot, FleetSettings, hide_ids, run_fleet};
use fleetmap_server::refine::{FactorNoise, refine_fleet};
use fleetmap_slam::em::{EmConfig, TrackOffsetPrior};
use fleetmap_slam::{
    LandmarkId, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl, VelocityMotionModel,
    wrap_angle,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const STEP_S: f64 = 0.1;
const DURATION_S: f64 = 240.0;
const RANGE_STD_M: f64 = 0.05;
const BEARING_STD_RAD: f64 = 0.01;
const CONTROL_STD: f64 = 0.01;

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller.
    let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// 15 landmarks (subjects 6–20, as in MR.CLAM) in a 15 m × 8 m area, at least 1.5 m apart.
fn field(rng: &mut ChaCha8Rng) -> Vec<(u32, [f64; 2])> {
    let mut points: Vec<[f64; 2]> = Vec::new();
    while points.len() < 15 {
        let p = [rng.random_range(0.0..15.0), rng.random_range(0.0..8.0)];
        if points.iter().all(|q| (p[0] - q[0]).hypot(p[1] - q[1]) > 1.5) {
            points.push(p);
        }
    }
    points.into_iter().zip(6u32..).map(|(p, s)| (s, p)).collect()
}

/// One robot circling at 0.3 m/s with a slowly varying turn rate from `start` (truth frame),
/// seeing landmarks 0.5–8 m away within ±0.6 rad every 0.2 s (MR.CLAM's field of view); noisy controls and measurements.
fn robot(rng: &mut ChaCha8Rng, k: usize, start: Pose2, landmarks: &[(u32, [f64; 2])]) -> FleetRobot {
    let exact = VelocityMotionModel::default();
    let mut pose = start;
    let (mut events, mut truth) = (Vec::new(), Vec::new());
    let steps = (DURATION_S / STEP_S) as usize;
    for step in 0..steps {
        let t_s = 1000.0 + step as f64 * STEP_S;
        truth.push(TimedPose { t_s, pose });
        if step % 2 == 0 {
            let observations: Vec<Observation> = landmarks
                .iter()
                .filter_map(|&(subject, [x, y])| {
                    let (dx, dy) = (x - pose.x, y - pose.y);
                    let bearing_rad = wrap_angle(dy.atan2(dx) - pose.theta);
                    let range_m = dx.hypot(dy);
                    (range_m > 0.5 && range_m < 8.0 && bearing_rad.abs() < 0.6).then(|| Observation {
                        z: RangeBearing {
                            range_m: range_m + RANGE_STD_M * gaussian(rng),
                            bearing_rad: bearing_rad + BEARING_STD_RAD * gaussian(rng),
                        },
                        id: Some(subject as LandmarkId),
                    })
                })
                .collect();
            if !observations.is_empty() {
                events.push(ReplayEvent::Scan { t_s, observations });
            }
        }
        let t = step as f64 * STEP_S;
        let control = VelocityControl { v_mps: 0.3, omega_radps: 0.12 + 0.05 * (t / 20.0 + k as f64).sin() };
        let measured = VelocityControl {
            v_mps: control.v_mps + CONTROL_STD * gaussian(rng),
            omega_radps: control.omega_radps + CONTROL_STD * gaussian(rng),
        };
        events.push(ReplayEvent::Control { t_s, control: measured });
        pose = exact.predict(&pose, &control, STEP_S);
    }
    // Controls before scans at one time, as the dataset loaders merge them.
    events.sort_by(|a, b| {
        a.t_s()
            .total_cmp(&b.t_s())
            .then(matches!(b, ReplayEvent::Control { .. }).cmp(&matches!(a, ReplayEvent::Control { .. })))
    });
    let (events, subject_of_id) = hide_ids(events, false);
    FleetRobot {
        id: format!("r{}", k + 1),
        events,
        truth: Some(PoseTrack::new(truth)),
        subject_of_id,
        sightings: Vec::new(),
    }
}

fn settings() -> FleetSettings {
    FleetSettings {
        filter: FilterKind::Ekf,
        particles: 1,
        active_landmarks: 8,
        seed: 0,
        motion: VelocityMotionModel {
            alpha: [0.0; 4],
            min_control_std: [0.0; 2],
            pose_std_per_sqrt_s: [0.01, 0.01, 0.01],
        },
        sensor: RangeBearingModel { range_std_m: RANGE_STD_M, bearing_std_rad: BEARING_STD_RAD },
        known_ids: false,
        max_seconds: None,
        quiet: true,
        sightings: None,
        anchor: None,
    }
}

#[test]
fn hidden_ids_are_numbered_per_robot_in_order_of_first_sighting() {
    let scan = |t_s, ids: &[u32]| ReplayEvent::Scan {
        t_s,
        observations: ids
            .iter()
            .map(|&id| Observation { z: RangeBearing { range_m: 1.0, bearing_rad: 0.0 }, id: Some(id) })
            .collect(),
    };
    let (events, subject_of) = hide_ids(vec![scan(0.0, &[17, 9]), scan(1.0, &[9, 12])], false);
    let ids: Vec<Vec<Option<u32>>> = events
        .iter()
        .map(|e| match e {
            ReplayEvent::Scan { observations, .. } => observations.iter().map(|o| o.id).collect(),
            ReplayEvent::Control { .. } => Vec::new(),
        })
        .collect();
    assert_eq!(ids, vec![vec![Some(1), Some(2)], vec![Some(2), Some(3)]]);
    assert_eq!(subject_of.into_iter().collect::<Vec<_>>(), vec![(1, 17), (2, 9), (3, 12)]);
    let (events, subject_of) = hide_ids(vec![scan(0.0, &[17, 9])], true);
    assert_eq!(events, vec![scan(0.0, &[17, 9])]);
    assert_eq!(subject_of.into_iter().collect::<Vec<_>>(), vec![(9, 9), (17, 17)]);
}

#[test]
fn a_synthetic_fleet_with_unknown_starts_is_aligned_and_merged_correctly() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let landmarks = field(&mut rng);
    let starts = [Pose2::new(4.0, 2.0, 0.3), Pose2::new(11.0, 6.0, 2.8), Pose2::new(7.5, 1.0, -1.2)];
    let robots: Vec<FleetRobot> =
        starts.iter().enumerate().map(|(k, &start)| robot(&mut rng, k, start, &landmarks)).collect();
    // The robots' own numbering differs: ids alone cannot merge the maps.
    assert_ne!(robots[0].subject_of_id, robots[1].subject_of_id);

    let report = run_fleet(&robots, &landmarks, &settings()).unwrap();
    for r in &report.robots {
        eprintln!(
            "{}: aligned after {:?} s, ATE {:?} m, {} bytes",
            r.id, r.aligned_after_s, r.ate_rmse_m, r.bytes_sent
        );
    }
    eprintln!(
        "merged {} landmarks, RMSE {:?} m (fit), {:?} m (anchor start)",
        report.landmarks_fused, report.landmark_rmse_m, report.landmark_rmse_anchor_start_m
    );
    assert_eq!(report.robots.len(), 3);
    assert!(report.all_aligned, "{:#?}", report.robots);
    assert_eq!(report.robots.iter().filter(|r| r.anchor).count(), 1);
    assert_eq!(report.wrong_members, 0, "a landmark merged with another one");
    assert_eq!(report.duplicate_landmarks, 0);
    assert_eq!(report.landmarks_covered, 15);
    assert_eq!(report.server_rejected, 0);
    // Bounds: a single sighting places a landmark within ~0.1 m (σ_r 0.05 m, σ_φ·r ≤ 0.08 m);
    // hundreds of sightings per landmark and three robots must do better than one.
    let rmse = report.landmark_rmse_m.unwrap();
    assert!(rmse < 0.05, "merged landmark RMSE {rmse} m");
    // Without a fit, through the anchor's true start, the map is close too (the fit absorbs
    // only the anchor's small drift, not the unknown start).
    assert!(report.landmark_rmse_anchor_start_m.unwrap() < 0.1, "{:?}", report.landmark_rmse_anchor_start_m);
    for r in &report.robots {
        let ate = r.ate_rmse_m.unwrap();
        assert!(ate < 0.1, "{}: ATE {ate} m", r.id);
        assert!(r.aligned_after_s.unwrap() < 60.0, "{}: aligned only after {:?} s", r.id, r.aligned_after_s);
        assert!(
            r.messages > 100 && r.bytes_sent > 100 * 50,
            "{}: {} messages, {} bytes",
            r.id,
            r.messages,
            r.bytes_sent
        );
        assert!(r.max_message_bytes <= fleetmap_proto::MAX_ENVELOPE_BYTES_WORST_CASE);
    }
    assert_eq!(report.bytes_sent, report.robots.iter().map(|r| r.bytes_sent).sum::<u64>());
    assert_eq!(report.server_accepted, report.messages);

    // A configured anchor (`--anchor`) fixes the world frame instead of the first to send.
    let first_anchor = report.robots.iter().find(|r| r.anchor).map(|r| r.id.clone()).unwrap();
    let other = robots.iter().map(|r| r.id.clone()).find(|id| *id != first_anchor).unwrap();
    let anchored =
        run_fleet(&robots, &landmarks, &FleetSettings { anchor: Some(other.clone()), ..settings() }).unwrap();
    let anchors: Vec<&str> = anchored.robots.iter().filter(|r| r.anchor).map(|r| r.id.as_str()).collect();
    assert_eq!(anchors, [other.as_str()]);
    assert!(anchored.all_aligned, "{:#?}", anchored.robots);
    assert!(anchored.landmark_rmse_m.unwrap() < 0.05, "{:?}", anchored.landmark_rmse_m);
}

/// The synthetic robots' noise as the refinement's factors (their controls' 0.01 noise at
/// 0.1 s steps is about 0.003 m and 0.003 rad per √s; generous, as the batch reference's).
const SYNTHETIC_NOISE: FactorNoise = FactorNoise {
    odometry_std_per_sqrt_s: [0.01, 0.01, 0.01],
    range_std: (RANGE_STD_M, 0.0),
    bearing_std_rad: BEARING_STD_RAD,
    sighting_std: (RANGE_STD_M, BEARING_STD_RAD),
};

#[test]
fn em_refinement_undoes_a_wrong_merge_and_keeps_a_right_map_right() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let landmarks = field(&mut rng);
    let starts = [Pose2::new(4.0, 2.0, 0.3), Pose2::new(11.0, 6.0, 2.8), Pose2::new(7.5, 1.0, -1.2)];
    let robots: Vec<FleetRobot> =
        starts.iter().enumerate().map(|(k, &start)| robot(&mut rng, k, start, &landmarks)).collect();
    let online = run_fleet(&robots, &landmarks, &settings()).unwrap();
    assert!(online.all_aligned && online.wrong_members == 0);

    // Both ways `refine` models the observations: independent errors (the library's default)
    // and with track offsets (the command's).
    let offsets = EmConfig { track_offsets: Some(TrackOffsetPrior { std_m: 0.04 }), ..EmConfig::default() };
    for config in [EmConfig::default(), offsets] {
        // A right map stays right: same landmarks, no worse.
        let report =
            refine_fleet("synthetic", &robots, &landmarks, &online, &SYNTHETIC_NOISE, &config, None).unwrap();
        assert!(report.cost_final < report.cost_initial);
        assert_eq!(
            (report.refined.landmarks, report.refined.duplicated, report.refined.wrong_members),
            (15, 0, 0)
        );
        let (before, after) =
            (report.online.landmark_rmse_m.unwrap(), report.refined.landmark_rmse_m.unwrap());
        assert!(after <= before * 1.05, "refined RMSE {after} m vs online {before} m");
        assert!(
            report.robots.iter().all(|r| r.refined && r.ate_refined_m.unwrap() < 0.1),
            "{:#?}",
            report.robots
        );

        // Wrong merges: two of r2's landmarks in each other's cluster, as a wrong alignment would
        // leave them. EM must move both back.
        let mut corrupted = online.clone();
        let merged = &mut corrupted.outcome.merged;
        let with_r2: Vec<usize> =
            (0..merged.len()).filter(|&l| merged[l].0.iter().any(|(r, _)| r == "r2")).collect();
        let (a, b) = (with_r2[0], with_r2[1]);
        let slot = |members: &[(String, u32)]| members.iter().position(|(r, _)| r == "r2").unwrap();
        let (sa, sb) = (slot(&merged[a].0), slot(&merged[b].0));
        let member_a = merged[a].0[sa].clone();
        merged[a].0[sa] = std::mem::replace(&mut merged[b].0[sb], member_a);
        let report =
            refine_fleet("synthetic", &robots, &landmarks, &corrupted, &SYNTHETIC_NOISE, &config, None)
                .unwrap();
        assert!(report.online.wrong_members >= 2, "the corruption is two wrong members: {:?}", report.online);
        assert!(report.reassigned >= 2);
        assert_eq!((report.refined.duplicated, report.refined.wrong_members), (0, 0), "{:?}", report.refined);
        assert!(report.refined.landmark_rmse_m.unwrap() <= before * 1.05);
    }
}

fn eval_args(path: std::path::PathBuf) -> fleetmap_server::eval::FleetEvalArgs {
    fleetmap_server::eval::FleetEvalArgs {
        dataset: fleetmap_server::eval::FleetDataset::Mrclam,
        path,
        filter: FilterKind::Ekf,
        particles: 1,
        active_landmarks: 8,
        known_ids: false,
        json: true,
        report: None,
        batch: None,
        max_seconds: None,
        seed: 0,
        no_sightings: false,
        anchor: None,
        robots: 2,
        overlap: 0.2,
        mirror_last: false,
    }
}

#[test]
fn a_robot_whose_files_are_missing_is_left_out_of_the_fleet_one_robot_and_a_stranger_anchor_are_refused() {
    // The committed MR.CLAM 6 excerpt holds robots 1 and 2 only (agent/tests/data).
    let excerpt =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../agent/tests/data/mrclam/MRCLAM_Dataset6");
    let (_, robots, truth, _) =
        fleetmap_server::eval::load_mrclam_fleet(&eval_args(excerpt.clone())).unwrap();
    assert_eq!(robots.iter().map(|r| r.id.as_str()).collect::<Vec<_>>(), ["r1", "r2"]);
    assert_eq!(truth.len(), 15);
    // An anchor that is not in the fleet is refused, naming it and the fleet.
    let args =
        fleetmap_server::eval::FleetEvalArgs { anchor: Some("r4".into()), ..eval_args(excerpt.clone()) };
    let error = fleetmap_server::eval::load_mrclam_fleet(&args).unwrap_err().to_string();
    assert!(error.contains("--anchor r4") && error.contains("r1, r2"), "{error}");
    let args =
        fleetmap_server::eval::FleetEvalArgs { anchor: Some("r2".into()), ..eval_args(excerpt.clone()) };
    assert_eq!(fleetmap_server::eval::load_mrclam_fleet(&args).unwrap().3.anchor.as_deref(), Some("r2"));

    // Robot 1's files alone are no fleet: refused, naming the directory.
    let dir = tempfile::tempdir().unwrap();
    for file in ["Barcodes.dat", "Landmark_Groundtruth.dat", "Robot1_Odometry.dat", "Robot1_Measurement.dat"]
    {
        std::fs::copy(excerpt.join(file), dir.path().join(file)).unwrap();
    }
    let error = fleetmap_server::eval::load_mrclam_fleet(&eval_args(dir.path().to_path_buf()))
        .unwrap_err()
        .to_string();
    assert!(
        error.contains("only 1 of the 5 robots") && error.contains(&dir.path().display().to_string()),
        "{error}"
    );
}

#[test]
fn the_carmen_fleet_eval_refuses_bad_arguments_naming_them() {
    let excerpt =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../agent/tests/data/carmen/intel-excerpt.log");
    let carmen = |change: &dyn Fn(&mut fleetmap_server::eval::FleetEvalArgs)| {
        let mut args = fleetmap_server::eval::FleetEvalArgs {
            dataset: fleetmap_server::eval::FleetDataset::Carmen,
            filter: FilterKind::GridRbpf,
            ..eval_args(excerpt.clone())
        };
        change(&mut args);
        fleetmap_server::eval_grid::evaluate(&args).unwrap_err().to_string()
    };
    assert!(carmen(&|a| a.robots = 1).contains("--robots 1"));
    assert!(carmen(&|a| a.overlap = 1.0).contains("--overlap"));
    assert!(carmen(&|a| a.filter = FilterKind::Ekf).contains("grid-rbpf"));
    assert!(carmen(&|a| a.anchor = Some("r9".into())).contains("r9"));
    assert!(carmen(&|a| a.path = "/nonexistent.log".into()).contains("/nonexistent.log"));
    // And MR.CLAM's loader refuses a CARMEN fleet instead of reading it as one.
    let args = fleetmap_server::eval::FleetEvalArgs {
        dataset: fleetmap_server::eval::FleetDataset::Carmen,
        ..eval_args(excerpt.clone())
    };
    let err = fleetmap_server::eval::load_mrclam_fleet(&args).err().unwrap().to_string();
    assert!(err.contains("MR.CLAM"), "{err}");
}

/// The fleet's merged grid is scored against the map its robots' scans make at the corrected
/// poses, and `--report` draws the two over each other.
#[test]
fn the_carmen_fleet_eval_scores_the_merged_grid_against_the_corrected_poses_map() {
    let excerpt =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../agent/tests/data/carmen/intel-excerpt.log");
    let dir = tempfile::tempdir().unwrap();
    let args = fleetmap_server::eval::FleetEvalArgs {
        dataset: fleetmap_server::eval::FleetDataset::Carmen,
        filter: FilterKind::GridRbpf,
        particles: 5,
        report: Some(dir.path().to_path_buf()),
        ..eval_args(excerpt)
    };
    let report = fleetmap_server::eval_grid::evaluate(&args).unwrap();
    assert!(report.merged_tiles > 0, "{report:?}");
    for share in [report.merged_map_precision, report.merged_map_recall] {
        assert!(share.is_some_and(|s| s > 0.0 && s <= 1.0), "{report:?}");
    }
    let png = std::fs::read(dir.path().join("merged_overlay.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
}

#[test]
fn a_log_is_cut_into_overlapping_pieces_that_cover_it() {
    use fleetmap_server::eval_grid::pieces;
    assert_eq!(pieces(100, 2, 0.0), vec![0..50, 50..100]);
    assert_eq!(pieces(100, 2, 0.2), vec![0..55, 45..100]);
    let three = pieces(910, 3, 0.5);
    assert_eq!(three.first().unwrap().start, 0);
    assert_eq!(three.last().unwrap().end, 910);
    for pair in three.windows(2) {
        assert!(pair[1].start < pair[0].end, "consecutive pieces overlap: {three:?}");
    }
}
