//! The CARMEN grid-RBPF evaluation on the committed fixture (the first 180 scans of the
//! corrected Intel Research Lab log): it runs, its ATE beats dead reckoning by a wide margin,
//! `--report` writes `map.png` with free and occupied pixels, and bad input gives clear errors.

use fleetmap_agent::FilterKind;
use fleetmap_agent::eval_dataset::{DatasetEvalArgs, DatasetKind, evaluate_dataset};
use fleetmap_agent::report::write_report;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/carmen/intel-excerpt.log")
}

fn args(path: PathBuf) -> DatasetEvalArgs {
    DatasetEvalArgs {
        filter: FilterKind::GridRbpf,
        particles: 10,
        seed: 1,
        json: true,
        ..DatasetEvalArgs::new(DatasetKind::Carmen, path)
    }
}

/// ATE bound as a fraction of the same run's dead-reckoning ATE.
///
/// Derivation (release build, this fixture, 10 particles): seeds 1, 2, 3 gave ATE 0.99, 0.38,
/// 0.67 m against dead reckoning 4.38, 13.67, 7.22 m, i.e. ratios 0.23, 0.03, 0.09 (30
/// particles, seed 1: 0.71 m, ratio 0.16). The worst of them has 2× headroom under 0.5, and a
/// filter that follows its odometry (lost scan matching) scores ≈ 1. Re-measured 2026-12-25
/// (session 20), the same seeds give 0.115, 0.977, 0.330 m, ratios 0.026, 0.071, 0.046 (30
/// particles, seed 1: 0.106 m); the bound was left where it was derived.
const ATE_OVER_DEAD_RECKONING_MAX: f64 = 0.5;

#[test]
fn grid_rbpf_on_the_intel_excerpt_beats_dead_reckoning_and_writes_the_map() {
    let report = evaluate_dataset(&args(fixture())).unwrap();
    assert_eq!(report.dataset, "carmen");
    assert_eq!(report.filter, "grid-rbpf");
    assert_eq!(report.name, "intel-excerpt");
    assert_eq!((report.scans, report.ate_samples), (180, 180));
    assert_eq!(report.ate_alignment, "none");
    let ate = report.ate_rmse_m.unwrap();
    let dead_reckoning = report.dead_reckoning_ate_rmse_m.unwrap();
    assert!(
        ate <= ATE_OVER_DEAD_RECKONING_MAX * dead_reckoning,
        "ATE {ate:.3} m vs dead reckoning {dead_reckoning:.3} m"
    );
    let grid = report.grid.as_ref().expect("grid statistics");
    assert!(grid.processed_updates > 100 && grid.processed_updates <= 180, "{grid:?}");
    assert!(grid.ms_per_update_p99 >= grid.ms_per_update_mean && grid.ms_per_update_mean > 0.0);
    assert!(grid.tiles > 50, "{grid:?}");
    assert!(report.messages > 0 && report.max_message_bytes <= fleetmap_proto::MAX_MESSAGE_BYTES);
    let json = serde_json::to_value(&report).unwrap();
    assert!(json["grid"]["ms_per_update_p99"].as_f64().is_some(), "{json}");

    let dir = tempfile::tempdir().unwrap();
    write_report(dir.path(), &report).unwrap();
    for file in
        ["metrics.json", "ate.csv", "trajectory.png", "map.png", "map_reference.png", "map_overlay.png"]
    {
        let len = std::fs::metadata(dir.path().join(file)).map(|m| m.len()).unwrap_or(0);
        assert!(len > 0, "{file} missing or empty");
    }
    let csv = std::fs::read_to_string(dir.path().join("ate.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 180);
    let png = std::fs::read(dir.path().join("map.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // The image in the report: occupied (dark), free (light) and unknown (mid-gray) pixels.
    let image = report.map_image.as_ref().unwrap();
    assert_eq!(image.pixels.len(), (image.width * image.height) as usize);
    assert!(image.pixels.iter().any(|&p| p < 64), "no occupied pixel");
    assert!(image.pixels.iter().any(|&p| p > 192), "no free pixel");
    assert!(image.pixels.contains(&127), "no unknown pixel");

    // The map comparison: shares, and the reference map drawn from the same scans.
    for share in [grid.map_precision, grid.map_recall] {
        assert!(share.is_some_and(|s| (0.0..=1.0).contains(&s)), "{grid:?}");
    }
    let reference = report.reference_map_image.as_ref().unwrap();
    assert!(reference.pixels.iter().any(|&p| p < 64), "no occupied pixel in the reference map");
    let overlay = report.map_overlay_image.as_ref().unwrap();
    assert_eq!(overlay.pixels.len(), (overlay.width * overlay.height) as usize);
    assert!(overlay.width >= image.width && overlay.height >= image.height, "the overlay covers both maps");
}

/// The map comparison is against the scans at the corrected poses, so a map made at those
/// very poses agrees with it exactly, and one made at dead-reckoned poses does not.
#[test]
fn the_reference_map_is_the_scans_at_the_corrected_poses() {
    use fleetmap_agent::datasets::carmen::CarmenLog;
    use fleetmap_agent::eval_carmen::{carmen_slam_config, reference_map};
    use fleetmap_slam::grid::{OCCUPIED_PROBABILITY, occupied_agreement};
    let log = CarmenLog::load(&fixture()).unwrap();
    let config = carmen_slam_config(1);
    let reference =
        reference_map(config.grid, &config.sensor_model, &log.scans, &fleetmap_slam::Pose2::identity())
            .unwrap();
    let again =
        reference_map(config.grid, &config.sensor_model, &log.scans, &fleetmap_slam::Pose2::identity())
            .unwrap();
    let same = occupied_agreement(&again, &reference, OCCUPIED_PROBABILITY, 0).unwrap();
    assert_eq!((same.precision, same.recall), (1.0, 1.0));
    assert!(same.reference_cells > 1000, "{same:?}");

    // The same scans 0.5 m and 3° off from the 60th on: the walls seen from there move.
    let shifted: Vec<_> = log
        .scans
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let mut s = s.clone();
            if k >= 60 {
                s.world_from_laser = fleetmap_slam::Pose2::new(0.5, 0.0, 0.05).compose(&s.world_from_laser);
            }
            s
        })
        .collect();
    let moved = reference_map(config.grid, &config.sensor_model, &shifted, &fleetmap_slam::Pose2::identity())
        .unwrap();
    let off = occupied_agreement(&moved, &reference, OCCUPIED_PROBABILITY, 1).unwrap();
    assert!(off.precision < 0.9 && off.recall < 0.9, "{off:?}");
}

#[test]
fn bad_paths_and_filters_are_clear_errors() {
    let missing = evaluate_dataset(&args(PathBuf::from("/nonexistent/intel.log"))).unwrap_err();
    let message = format!("{missing:#}");
    assert!(message.contains("/nonexistent/intel.log"), "{message}");

    let landmark_filter = DatasetEvalArgs { filter: FilterKind::Ekf, ..args(fixture()) };
    let message = format!("{:#}", evaluate_dataset(&landmark_filter).unwrap_err());
    assert!(message.contains("grid-rbpf"), "{message}");

    let grid_on_landmarks = DatasetEvalArgs {
        dataset: DatasetKind::Victoria,
        ..args(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/victoria"))
    };
    let message = format!("{:#}", evaluate_dataset(&grid_on_landmarks).unwrap_err());
    assert!(message.contains("--dataset carmen"), "{message}");

    let no_particles = DatasetEvalArgs { particles: 0, ..args(fixture()) };
    assert!(evaluate_dataset(&no_particles).is_err());

    for scale in [-1.0, f64::NAN, f64::INFINITY] {
        let bad_noise = DatasetEvalArgs { odometry_noise_scale: scale, ..args(fixture()) };
        let message = format!("{:#}", evaluate_dataset(&bad_noise).unwrap_err());
        assert!(message.contains("--odometry-noise-scale"), "{scale}: {message}");
    }
}

/// `--odometry-noise-scale 0` feeds the corrected poses' own increments: dead reckoning then
/// reproduces the reference, so its ATE is zero up to rounding, while the default noise's is not.
#[test]
fn zero_odometry_noise_makes_dead_reckoning_exact() {
    let exact = evaluate_dataset(&DatasetEvalArgs {
        odometry_noise_scale: 0.0,
        max_seconds: Some(60.0),
        ..args(fixture())
    })
    .unwrap();
    let noisy = evaluate_dataset(&DatasetEvalArgs { max_seconds: Some(60.0), ..args(fixture()) }).unwrap();
    let dead_reckoning =
        |r: &fleetmap_agent::eval_dataset::DatasetEvalReport| r.dead_reckoning_ate_rmse_m.unwrap();
    assert!(dead_reckoning(&exact) < 1e-9, "{}", dead_reckoning(&exact));
    assert!(dead_reckoning(&noisy) > 1e-3, "{}", dead_reckoning(&noisy));
}
