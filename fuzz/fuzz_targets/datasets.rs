//! The dataset loaders of `agent/src/datasets/` on arbitrary file contents, read from memory
//! through `MemoryFiles` (the same parsing as from disk).
//!
//! Input: a selector byte, then the files, separated by NUL bytes:
//! - `0`: a CARMEN log (the whole rest, NULs included);
//! - `1`: MR.CLAM: `Barcodes.dat`, `Landmark_Groundtruth.dat`, `Robot1_Odometry.dat`,
//!   `Robot1_Measurement.dat`, `Robot1_Groundtruth.dat` (absent when there are fewer parts);
//! - `2`: Victoria Park: `inputs.dat`, `measurements.dat`, `gps.dat`.
//!
//! Properties checked: an error names one of the files given and, for a malformed line, a
//! line that exists in it; a loaded dataset keeps what the loaders' docs promise (sorted
//! times, the validated ranges of every value, consistent row counts), and its replay
//! stream is time-ordered with finite controls and observations.
#![no_main]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use fleetmap_agent::datasets::carmen::CarmenLog;
use fleetmap_agent::datasets::mrclam::{MrclamDataset, is_robot_subject};
use fleetmap_agent::datasets::victoria::{AckermannGeometry, MAX_STEERING_RAD, VictoriaDataset};
use fleetmap_agent::datasets::{DatasetError, MemoryFiles, ReplayEvent};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else { return };
    match which % 3 {
        0 => carmen(rest),
        1 => mrclam(rest),
        _ => victoria(rest),
    }
});

/// The files `names` under `dir`, their contents the NUL-separated parts of `bytes`.
fn files(dir: &Path, names: &[&str], bytes: &[u8]) -> MemoryFiles {
    let contents = bytes.split(|&b| b == 0).map(<[u8]>::to_vec);
    MemoryFiles(names.iter().map(|name| dir.join(name)).zip(contents).collect())
}

/// The error names a file of `source` (or `dir`), and a malformed line is one of its lines.
fn check_error(error: &DatasetError, dir: &Path, source: &MemoryFiles) {
    let path = error.path();
    match source.0.get(path) {
        Some(bytes) => {
            if let Some(line) = error.line() {
                assert!(line >= 1 && line <= bytes.split(|&b| b == b'\n').count(), "{error}");
            }
        }
        None => assert!(
            path == dir || matches!(error, DatasetError::Missing { .. }),
            "error about a file that was given no content: {error}"
        ),
    }
}

fn check_events(events: &[ReplayEvent]) {
    assert!(events.windows(2).all(|w| w[0].t_s() <= w[1].t_s()), "replay out of order");
    for event in events {
        match event {
            ReplayEvent::Control { t_s, control } => {
                assert!(
                    t_s.is_finite() && control.v_mps.is_finite() && control.omega_radps.is_finite(),
                    "{event:?}"
                );
            }
            ReplayEvent::Scan { t_s, observations } => {
                assert!(t_s.is_finite());
                for o in observations {
                    assert!(
                        o.z.range_m.is_finite() && o.z.range_m >= 0.0 && o.z.bearing_rad.is_finite(),
                        "{o:?}"
                    );
                }
            }
        }
    }
}

fn carmen(bytes: &[u8]) {
    let path = PathBuf::from("intel.clf");
    let source = MemoryFiles(BTreeMap::from([(path.clone(), bytes.to_vec())]));
    let log = match CarmenLog::load_from(&path, &source) {
        Ok(log) => log,
        Err(e) => return check_error(&e, &path, &source),
    };
    assert_eq!(log.name(), "intel");
    assert!(!log.scans.is_empty());
    assert!(log.scans.windows(2).all(|w| w[0].t_s <= w[1].t_s), "scan times not non-decreasing");
    assert!(log.scans.windows(2).all(|w| w[0].line < w[1].line), "scans not in line order");
    for scan in &log.scans {
        assert!(scan.t_s.is_finite() && scan.beam_count() == scan.ranges_m.len() && scan.beam_count() > 0);
        assert!(scan.max_range_m.is_finite() && scan.max_range_m >= 0.0);
        assert!(scan.ranges_m.iter().all(|r| r.is_finite() && *r >= 0.0));
        assert!(scan.angle_increment_rad > 0.0 && scan.fov_rad.is_finite());
        for pose in [scan.world_from_laser, scan.odom_from_robot] {
            assert!(pose.x.is_finite() && pose.y.is_finite() && pose.theta.is_finite());
        }
    }
    assert_eq!(log.reference_poses().len(), log.scans.len());
    for o in &log.odometry {
        assert!(
            o.t_s.is_finite() && o.tv_mps.is_finite() && o.rv_radps.is_finite() && o.accel_mps2.is_finite()
        );
    }
}

fn mrclam(bytes: &[u8]) {
    let dir = PathBuf::from("MRCLAM_Dataset6");
    let names = [
        "Barcodes.dat",
        "Landmark_Groundtruth.dat",
        "Robot1_Odometry.dat",
        "Robot1_Measurement.dat",
        "Robot1_Groundtruth.dat",
    ];
    let source = files(&dir, &names, bytes);
    let dataset = match MrclamDataset::load_from(&dir, &source) {
        Ok(dataset) => dataset,
        Err(e) => return check_error(&e, &dir, &source),
    };
    assert!(!dataset.barcodes.is_empty());
    let mut subjects: Vec<u32> = dataset.barcodes.values().copied().collect();
    subjects.sort_unstable();
    assert!(subjects.windows(2).all(|w| w[0] < w[1]), "a subject with two barcodes");
    for (i, l) in dataset.landmarks.iter().enumerate() {
        assert!(l.x_std_m >= 0.0 && l.y_std_m >= 0.0 && l.x_m.is_finite() && l.y_m.is_finite());
        assert!(dataset.landmarks[..i].iter().all(|m| m.subject != l.subject), "landmark listed twice");
    }
    let robot = match dataset.load_robot_from(1, &source) {
        Ok(robot) => robot,
        Err(e) => return check_error(&e, &dir, &source),
    };
    assert!(!robot.odometry.is_empty());
    assert!(robot.odometry.windows(2).all(|w| w[0].t_s <= w[1].t_s));
    assert!(robot.scans.windows(2).all(|w| w[0].t_s < w[1].t_s), "scans not sorted and grouped by time");
    let mut landmark_rows = 0;
    for scan in &robot.scans {
        assert!(!scan.sightings.is_empty());
        for s in &scan.sightings {
            assert!(!is_robot_subject(s.subject) && subjects.binary_search(&s.subject).is_ok());
            assert!(s.z.range_m >= 0.0);
        }
        landmark_rows += scan.sightings.len();
    }
    assert!(robot.robot_sightings.iter().all(|s| is_robot_subject(s.subject) && s.z.range_m >= 0.0));
    let stats = &robot.stats;
    assert_eq!(stats.landmark_rows, landmark_rows);
    assert_eq!(stats.robot_rows, robot.robot_sightings.len());
    assert_eq!(stats.measurement_rows, stats.landmark_rows + stats.robot_rows + stats.unknown_barcode_rows);
    assert_eq!(stats.unknown_barcode_rows, stats.unknown_barcodes.values().sum::<usize>());
    assert_eq!(robot.ground_truth.is_some(), source.0.contains_key(&dir.join(names[4])));
    check_events(&robot.events());
}

fn victoria(bytes: &[u8]) {
    let dir = PathBuf::from("ascii");
    let source = files(&dir, &["inputs.dat", "measurements.dat", "gps.dat"], bytes);
    let dataset = match VictoriaDataset::load_from(&dir, &source) {
        Ok(dataset) => dataset,
        Err(e) => return check_error(&e, &dir, &source),
    };
    assert!(!dataset.inputs.is_empty());
    assert!(dataset.inputs.windows(2).all(|w| w[0].t_s <= w[1].t_s));
    assert!(dataset.inputs.iter().all(|i| i.steering_rad.abs() < MAX_STEERING_RAD));
    assert!(dataset.scans.windows(2).all(|w| w[0].t_s < w[1].t_s), "scans not sorted and grouped by time");
    for tree in dataset.scans.iter().flat_map(|s| &s.trees) {
        assert!(tree.range_m >= 0.0 && tree.diameter_m >= 0.0);
        assert!((0.0..=std::f64::consts::PI).contains(&tree.laser_bearing_rad));
    }
    assert!(dataset.gps.windows(2).all(|w| w[0].t_s <= w[1].t_s));
    assert_eq!(dataset.stats.detection_rows, dataset.scans.iter().map(|s| s.trees.len()).sum::<usize>());
    let jumps = dataset.gps_jumps();
    assert!(jumps.windows(2).all(|w| w[0] < w[1]) && jumps.iter().all(|&j| j < dataset.gps.len()));
    check_events(&dataset.events(&AckermannGeometry::default()));
}
