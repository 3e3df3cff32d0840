//! The dataset evaluation on the committed fixtures: MR.CLAM (EKF and SEIF, known ids) maps
//! within a bound derived from full-data runs, Victoria Park (EKF, unknown ids) produces a
//! finite ATE against GPS, SEIF is refused where it cannot run, and `--report` writes its files.

use fleetmap_agent::FilterKind;
use fleetmap_agent::eval_dataset::{DatasetEvalArgs, DatasetKind, evaluate_dataset};
use std::path::{Path, PathBuf};

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(rel)
}

fn mrclam_args(robot: u8, filter: FilterKind) -> DatasetEvalArgs {
    DatasetEvalArgs {
        robot,
        filter,
        json: true,
        ..DatasetEvalArgs::new(DatasetKind::Mrclam, data("mrclam/MRCLAM_Dataset6"))
    }
}

/// Landmark RMSE bounds for the MR.CLAM fixture runs [m], per robot.
///
/// Derivation, from `evaluate_dataset` on the full `shared/data/mrclam/MRCLAM_Dataset6` with
/// the shipped noise models (release build):
///
/// | run | robot 1 EKF | robot 1 SEIF | robot 2 EKF | robot 2 SEIF |
/// |---|---|---|---|---|
/// | full data, 888 s / 886 s | 0.523 | 0.394 | 0.213 | 1.131 |
/// | full data, first 62.8 s / 61.0 s (= the fixture's span) | 0.201 | 0.201 | 1.012 | 1.273 |
///
/// The fixture is a byte-for-byte prefix of the full files, so the second row is exactly what
/// this test computes. Within its first minute robot 2 sees only 53 landmark rows while its
/// dead reckoning is already 0.60 m off, hence its much larger map error then than at the end.
/// The bounds give that row ~50 % (robot 1) and ~25 % (robot 2) headroom for filter changes,
/// and both stay far below what a lost filter produces (robot 3's unguarded full run reached
/// 2.5 m; a map built from dead reckoning alone is off by the 0.14 m / 0.60 m drift *plus* the
/// range and bearing noise).
const LANDMARK_RMSE_BOUND_M: [(u8, f64); 2] = [(1, 0.30), (2, 1.60)];

#[test]
fn mrclam_fixture_runs_within_the_derived_bounds() {
    for filter in [FilterKind::Ekf, FilterKind::Seif] {
        for (robot, bound_m) in LANDMARK_RMSE_BOUND_M {
            let report = evaluate_dataset(&mrclam_args(robot, filter)).unwrap();
            let label = format!("robot {robot} {}", filter.as_str());
            let rmse = report.landmark_rmse_m.unwrap_or_else(|| panic!("{label}: no landmark RMSE"));
            assert!(rmse < bound_m, "{label}: landmark RMSE {rmse} m >= {bound_m} m");
            let ate = report.ate_rmse_m.unwrap();
            let dead_reckoning = report.dead_reckoning_ate_rmse_m.unwrap();
            assert!(
                ate.is_finite() && ate < dead_reckoning + 0.05,
                "{label}: ATE {ate} vs dead reckoning {dead_reckoning}"
            );
            assert!(report.nees_mean.is_some_and(f64::is_finite), "{label}");
            assert_eq!(
                (report.dataset, report.name.as_str(), report.ate_alignment),
                ("mrclam", "MRCLAM_Dataset6", "none")
            );
            assert_eq!(report.robot, format!("r{robot}"));
            assert_eq!(report.landmarks_true, Some(15));
            assert_eq!(report.steps, report.controls + report.scans);
            assert!(report.messages > 0 && report.max_message_bytes > 0);
        }
    }
    // Robot 1's fixture: 4157 odometry rows and 114 scans; none before the start (the
    // ground truth starts 12 s earlier, so the replay starts at the first odometry row).
    let report = evaluate_dataset(&mrclam_args(1, FilterKind::Ekf)).unwrap();
    assert_eq!((report.controls, report.scans, report.observations), (4157, 114, 171));
    assert_eq!(report.dropped.robot_sightings, 31);
    assert_eq!(report.landmarks, 6);
}

#[test]
fn max_seconds_limits_the_replay() {
    let args = DatasetEvalArgs { max_seconds: Some(10.0), ..mrclam_args(1, FilterKind::Ekf) };
    let report = evaluate_dataset(&args).unwrap();
    assert!(report.duration_s <= 10.0 && report.duration_s > 9.9, "{}", report.duration_s);
    assert!(report.dropped.events_after_end > 0);
    assert!(evaluate_dataset(&DatasetEvalArgs { max_seconds: Some(f64::NAN), ..args }).is_err());
}

#[test]
fn mrclam_without_ground_truth_fits_the_map_rigidly() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["Barcodes.dat", "Landmark_Groundtruth.dat", "Robot1_Odometry.dat", "Robot1_Measurement.dat"]
    {
        std::fs::copy(data("mrclam/MRCLAM_Dataset6").join(name), dir.path().join(name)).unwrap();
    }
    let args = DatasetEvalArgs { json: true, ..DatasetEvalArgs::new(DatasetKind::Mrclam, dir.path()) };
    let report = evaluate_dataset(&args).unwrap();
    assert_eq!((report.ate_rmse_m, report.nees_mean), (None, None));
    assert_eq!(report.landmark_alignment, "rigid");
    // A rigid fit can only help: below the known-start value (0.201 m, see above).
    assert!(report.landmark_rmse_m.unwrap() < 0.21, "{:?}", report.landmark_rmse_m);
}

#[test]
fn victoria_fixture_runs_with_unknown_correspondences() {
    let args = DatasetEvalArgs {
        json: true,
        ..DatasetEvalArgs::new(DatasetKind::Victoria, data("victoria_park/ascii"))
    };
    let report = evaluate_dataset(&args).unwrap();
    let ate = report.ate_rmse_m.expect("ATE against GPS");
    assert!(ate.is_finite() && ate > 0.0, "{ate}");
    assert_eq!(report.ate_alignment, "rigid");
    assert!(report.ate_samples > 250, "GPS fixes in the span: {}", report.ate_samples);
    assert_eq!((report.landmark_rmse_m, report.nees_mean, report.landmarks_true), (None, None, None));
    assert_eq!((report.dataset, report.name.as_str()), ("victoria", "victoria_park"));
    assert_eq!((report.controls, report.scans), (3406, 399), "the scan at 0.852 s precedes the first input");
    assert_eq!(report.dropped.events_before_start, 1);
    assert!(report.landmarks > 10);

    let seif = DatasetEvalArgs { filter: FilterKind::Seif, ..args };
    let error = evaluate_dataset(&seif).unwrap_err().to_string();
    assert!(error.contains("needs known landmark correspondences"), "{error}");
}

#[test]
fn report_writes_metrics_and_a_plot() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("report");
    let args = DatasetEvalArgs {
        report: Some(out.clone()),
        max_seconds: Some(20.0),
        ..mrclam_args(1, FilterKind::Ekf)
    };
    fleetmap_agent::eval_dataset::run(&args).unwrap();
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    for key in [
        "dataset",
        "robot",
        "filter",
        "ate_rmse_m",
        "landmark_rmse_m",
        "nees_mean",
        "wall_s",
        "steps",
        "landmarks",
    ] {
        assert!(metrics.get(key).is_some(), "metrics.json lacks {key}");
    }
    assert!(metrics["ate_rmse_m"].as_f64().is_some());
    let png = std::fs::read(out.join("trajectory.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // 1400 × 1000 (IHDR width and height, big-endian).
    assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 1400);
    assert_eq!(u32::from_be_bytes(png[20..24].try_into().unwrap()), 1000);
    assert!(png.len() > 10_000, "a plot with content, not a blank image");
}
