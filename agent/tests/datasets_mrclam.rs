//! MR.CLAM loader: the committed fixture (first ~60 s of dataset 6, robots 1 and 2) parses
//! with the expected counts and barcode mapping, and malformed input is reported with its file
//! and line.

mod common;

use fleetmap_agent::datasets::mrclam::{MrclamDataset, is_robot_subject};
use fleetmap_agent::datasets::{DatasetError, ReplayEvent};
use std::path::{Path, PathBuf};

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/mrclam/MRCLAM_Dataset6")
}

/// A writable copy of the fixture dataset.
fn fixture_copy() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(fixture_dir()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    dir
}

const HEADER: &str = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\n# produced by ...\n# Data Format:\n# Time [s] ...\n";

fn write(dir: &Path, name: &str, body: &str) {
    std::fs::write(dir.join(name), format!("{HEADER}{body}")).unwrap();
}

#[test]
fn fixture_parses_with_expected_counts() {
    let dataset = MrclamDataset::load(&fixture_dir()).unwrap();
    assert_eq!(dataset.name(), "MRCLAM_Dataset6");
    assert_eq!(dataset.barcodes.len(), 20);
    assert_eq!(dataset.landmarks.len(), 15);
    assert!(dataset.landmarks.iter().all(|l| (6..=20).contains(&l.subject)));
    // Dataset 6's own assignment: robots 1-5 are barcodes 5, 14, 41, 32, 23.
    for (barcode, subject) in [(5, 1), (14, 2), (41, 3), (32, 4), (23, 5), (90, 15), (61, 14), (63, 6)] {
        assert_eq!(dataset.subject_of_barcode(barcode), Some(subject), "barcode {barcode}");
    }
    let l6 = dataset.landmark(6).unwrap();
    assert!((l6.x_m - 0.58831396).abs() < 1e-12 && (l6.y_m + 4.28264845).abs() < 1e-12);

    let r1 = dataset.load_robot(1).unwrap();
    assert_eq!(r1.stats.odometry_rows, 4157);
    assert_eq!(r1.odometry.len(), 4157);
    assert_eq!(r1.stats.odometry_out_of_order, 0);
    assert_eq!(r1.stats.measurement_rows, 202);
    assert_eq!((r1.stats.landmark_rows, r1.stats.robot_rows, r1.stats.unknown_barcode_rows), (171, 31, 0));
    assert_eq!(r1.stats.ground_truth_rows, 4101);
    assert_eq!(r1.scans.len(), 114, "landmark rows grouped by timestamp");
    assert_eq!(r1.scans.iter().map(|s| s.sightings.len()).sum::<usize>(), 171);
    assert!(r1.scans.iter().all(|s| !s.sightings.is_empty()));
    assert!(r1.scans.windows(2).all(|w| w[0].t_s < w[1].t_s));
    assert!(r1.scans.iter().flat_map(|s| &s.sightings).all(|l| !is_robot_subject(l.subject)));
    let mut seen: Vec<u32> = r1.scans.iter().flat_map(|s| s.sightings.iter().map(|l| l.subject)).collect();
    seen.sort_unstable();
    seen.dedup();
    assert_eq!(seen, vec![14, 15, 16, 17, 19, 20]);
    // Robot sightings are kept apart: robot 1 sees robots 2 and 3 (barcodes 14 and 41).
    let mut robots: Vec<u32> = r1.robot_sightings.iter().map(|s| s.subject).collect();
    robots.sort_unstable();
    robots.dedup();
    assert_eq!(robots, vec![2, 3]);
    // First data line `1248444189.599  14  3.787  -0.257`: barcode 14 is robot 2.
    let first = r1.robot_sightings[0];
    assert_eq!(
        (first.t_s, first.subject, first.z.range_m, first.z.bearing_rad),
        (1248444189.599, 2, 3.787, -0.257)
    );
    // ... and the same timestamp's barcode 90 (landmark 15) is the first scan, alone.
    assert_eq!(r1.scans[0].t_s, 1248444189.599);
    assert_eq!(r1.scans[0].sightings.len(), 1);
    assert_eq!(r1.scans[0].sightings[0].subject, 15);

    let gt = r1.ground_truth.as_ref().unwrap();
    assert_eq!(gt.len(), 4101);
    // Halfway between the first two Vicon rows (175.103 and 175.115).
    let mid = gt.interpolate(1248444175.109, 1.0).unwrap();
    assert!((mid.x - 0.5 * (1.41277290 + 1.41278500)).abs() < 1e-7, "{mid:?}");
    assert!((mid.theta - 2.2696).abs() < 1e-9);
    assert!(gt.interpolate(1248444175.0, 1.0).is_none(), "before the first row");

    let events = r1.events();
    assert_eq!(events.len(), 4157 + 114);
    assert!(events.windows(2).all(|w| w[0].t_s() <= w[1].t_s()));
    let ids: Vec<_> = events
        .iter()
        .filter_map(|e| match e {
            ReplayEvent::Scan { observations, .. } => Some(observations),
            ReplayEvent::Control { .. } => None,
        })
        .flatten()
        .map(|o| o.id)
        .collect();
    assert!(ids.iter().all(|id| id.is_some_and(|id| (6..=20).contains(&id))));

    let r2 = dataset.load_robot(2).unwrap();
    assert_eq!((r2.odometry.len(), r2.stats.measurement_rows, r2.scans.len()), (3960, 53, 34));
    assert_eq!(r2.stats.ground_truth_rows, 4209);
    assert!(r2.robot_sightings.is_empty());
}

#[test]
fn unknown_barcodes_are_dropped_and_counted() {
    let dir = fixture_copy();
    write(
        dir.path(),
        "Robot1_Measurement.dat",
        "10.0\t 90\t 2.0\t 0.1\n10.0\t 43\t 3.0\t 0.2\n10.0\t 14\t 4.0\t 0.3\n11.0\t 43\t 3.0\t 0.2\n12.0\t 99\t 1.0\t 0.0\n",
    );
    let robot = MrclamDataset::load(dir.path()).unwrap().load_robot(1).unwrap();
    assert_eq!(robot.stats.unknown_barcode_rows, 3);
    assert_eq!(robot.stats.unknown_barcodes.into_iter().collect::<Vec<_>>(), vec![(43, 2), (99, 1)]);
    assert_eq!(robot.scans.len(), 1);
    assert_eq!(robot.scans[0].sightings.len(), 1);
    assert_eq!(robot.robot_sightings.len(), 1);
}

#[test]
fn crlf_and_mixed_whitespace_are_accepted_and_odometry_is_sorted() {
    let dir = fixture_copy();
    // Dataset 9's trap: one backwards time step at data line 2.
    let odometry = "# a\r\n# b\r\n# c\r\n# d\r\n100.620 \t 0.294\t0.000\r\n100.520  0.000   0.000 \r\n100.641\t0.1\t0.2\r\n\r\n";
    std::fs::write(dir.path().join("Robot3_Odometry.dat"), odometry).unwrap();
    write(
        dir.path(),
        "Robot3_Measurement.dat",
        "100.6  90  2.0  0.1\n100.6  61  3.0  -0.1\n100.7  90  2.1  0.1\n",
    );
    let robot = MrclamDataset::load(dir.path()).unwrap().load_robot(3).unwrap();
    let times: Vec<f64> = robot.odometry.iter().map(|o| o.t_s).collect();
    assert_eq!(times, vec![100.520, 100.620, 100.641]);
    assert_eq!(robot.stats.odometry_out_of_order, 1);
    assert_eq!(robot.odometry[1].control.v_mps, 0.294, "rows keep their values when sorted");
    assert_eq!(robot.scans.len(), 2);
    assert_eq!(robot.scans[0].sightings.len(), 2);
    assert!(robot.ground_truth.is_none(), "no Robot3_Groundtruth.dat in this directory");
    let kinds: Vec<bool> = robot.events().iter().map(|e| matches!(e, ReplayEvent::Control { .. })).collect();
    assert_eq!(
        kinds,
        vec![true, false, true, true, false],
        "100.52 C, 100.6 S, 100.62 C, 100.641 C, 100.7 S"
    );
}

/// Loads robot 1 of a fixture copy after replacing `file` by a header plus `body`.
fn load_with(file: &str, body: &str) -> DatasetError {
    let dir = fixture_copy();
    write(dir.path(), file, body);
    let result = MrclamDataset::load(dir.path()).and_then(|d| d.load_robot(1));
    let error = result.expect_err("malformed input must be rejected");
    assert!(error.path().ends_with(file), "{error} names {file}");
    // Keep the directory alive until here.
    drop(dir);
    error
}

#[test]
fn malformed_lines_name_the_file_and_line() {
    // Line numbers count the 4 header lines: the second data row is line 6.
    let cases = [
        ("Robot1_Odometry.dat", "1.0 0.1 0.0\n1.1 0.1\n", 6, "expected 3 columns"),
        ("Robot1_Odometry.dat", "1.0 0.1 0.0\n1.1 0.1 0.0 7\n", 6, "found 4"),
        ("Robot1_Odometry.dat", "1.0 0.1 0.0\n1.1 fast 0.0\n", 6, "\"fast\" is not a number"),
        ("Robot1_Odometry.dat", "1.0 0.1 0.0\n1.1 NaN 0.0\n", 6, "non-finite"),
        ("Robot1_Odometry.dat", "1.0 0.1 0.0\n1.1 0.1 -inf\n", 6, "non-finite"),
        ("Robot1_Measurement.dat", "1.0 90 2.0 0.1\n1.1 90.5 2.0 0.1\n", 6, "barcode 90.5"),
        ("Robot1_Measurement.dat", "1.0 90 2.0 0.1\n1.1 90 -2.0 0.1\n", 6, "negative range"),
        ("Robot1_Groundtruth.dat", "1.0 0 0 0\n1.1 0 0\n", 6, "expected 4 columns"),
        ("Barcodes.dat", "1 5\n2 5\n", 6, "barcode 5 is listed twice"),
        ("Barcodes.dat", "1 5\n1 6\n", 6, "subject 1 already has a barcode"),
        ("Landmark_Groundtruth.dat", "6 1.0 2.0 0.1 0.1\n7 1.0 2.0 0.1\n", 6, "expected 5 columns"),
    ];
    for (file, body, line, reason) in cases {
        common::assert_names_line(&load_with(file, body), file, line, reason);
    }
    // Invalid UTF-8 is a malformed line too.
    let dir = fixture_copy();
    std::fs::write(dir.path().join("Robot1_Odometry.dat"), b"# h\n1.0 0.1 0.0\n1.1 \xff 0.0\n").unwrap();
    let error = MrclamDataset::load(dir.path()).unwrap().load_robot(1).unwrap_err();
    assert_eq!(error.line(), Some(3), "{error}");
}

#[test]
fn missing_files_and_robots_are_reported() {
    let dir = fixture_copy();
    let dataset = MrclamDataset::load(dir.path()).unwrap();
    // The fixture has robots 1 and 2 only, like datasets 5 and 8 have no odometry at all.
    let error = dataset.load_robot(4).unwrap_err();
    assert!(matches!(error, DatasetError::Missing { .. }), "{error}");
    assert!(error.path().ends_with("Robot4_Odometry.dat"));
    assert!(error.to_string().contains("missing file"), "{error}");
    let error = dataset.load_robot(6).unwrap_err();
    assert!(error.to_string().contains("robot 6 does not exist"), "{error}");
    std::fs::remove_file(dir.path().join("Barcodes.dat")).unwrap();
    let error = MrclamDataset::load(dir.path()).unwrap_err();
    assert!(error.path().ends_with("Barcodes.dat"), "{error}");
}

#[test]
fn files_from_memory_load_like_files_from_disk() {
    use fleetmap_agent::datasets::MemoryFiles;
    let dir = fixture_dir();
    let files = MemoryFiles(
        std::fs::read_dir(&dir)
            .unwrap()
            .map(|entry| {
                let path = entry.unwrap().path();
                let bytes = std::fs::read(&path).unwrap();
                (path, bytes)
            })
            .collect(),
    );
    let disk = MrclamDataset::load(&dir).unwrap();
    let memory = MrclamDataset::load_from(&dir, &files).unwrap();
    assert_eq!(disk, memory);
    assert_eq!(disk.load_robot(1).unwrap(), memory.load_robot_from(1, &files).unwrap());

    // A file the source lacks is missing, as on disk; ground truth is optional.
    let mut partial = files.clone();
    partial.0.remove(&dir.join("Robot2_Measurement.dat"));
    let error = memory.load_robot_from(2, &partial).unwrap_err();
    assert!(matches!(error, DatasetError::Missing { .. }), "{error}");
    partial.0.remove(&dir.join("Robot1_Groundtruth.dat"));
    let robot = memory.load_robot_from(1, &partial).unwrap();
    assert!(robot.ground_truth.is_none());
    assert_eq!(robot.stats.ground_truth_rows, 0);
}
