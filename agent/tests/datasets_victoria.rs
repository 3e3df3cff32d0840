//! Victoria Park loader: the committed fixture (first 400 scans, ~86 s) parses, the Ackermann
//! and laser-offset conversions follow the ACFR vehicle model, and malformed input is reported
//! with its file and line.

mod common;

use fleetmap_agent::datasets::victoria::{
    self, AckermannGeometry, TreeDetection, VehicleInput, VictoriaDataset,
};
use fleetmap_agent::datasets::{DatasetError, ReplayEvent};
use std::f64::consts::FRAC_PI_2;
use std::path::{Path, PathBuf};

fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/victoria_park/ascii")
}

#[test]
fn fixture_parses_with_expected_counts() {
    let dataset = VictoriaDataset::load(&fixture_dir()).unwrap();
    assert_eq!(dataset.stats.input_rows, 3406);
    assert_eq!(dataset.stats.detection_rows, 3843);
    assert_eq!(dataset.stats.gps_rows, 306);
    assert_eq!(dataset.stats.out_of_order_rows, 0);
    assert_eq!(dataset.scans.len(), 400);
    assert_eq!(dataset.scans.iter().map(|s| s.trees.len()).sum::<usize>(), 3843);
    // First line `0.852  20.46202  0.88575  0.35404`.
    let first = &dataset.scans[0];
    assert_eq!(first.t_s, 0.852);
    assert_eq!(
        first.trees[0],
        TreeDetection { range_m: 20.46202, laser_bearing_rad: 0.88575, diameter_m: 0.35404 }
    );
    assert_eq!(dataset.inputs[0], VehicleInput { t_s: 0.973, encoder_speed_mps: 0.0, steering_rad: -0.0035 });
    assert_eq!((dataset.gps[0].t_s, dataset.gps[0].x_m, dataset.gps[0].y_m), (0.0, -2.023, -1.923));

    let events = dataset.events(&AckermannGeometry::default());
    assert_eq!(events.len(), 3406 + 400);
    assert!(events.windows(2).all(|w| w[0].t_s() <= w[1].t_s()));
    assert!(
        matches!(events[0], ReplayEvent::Scan { t_s: 0.852, .. }),
        "the first scan precedes the first input"
    );
    for event in &events {
        if let ReplayEvent::Scan { observations, .. } = event {
            assert!(observations.iter().all(|o| o.id.is_none() && o.z.range_m > 0.0));
        }
    }
}

#[test]
fn ackermann_inputs_become_rear_axle_velocities() {
    let g = AckermannGeometry::default();
    let straight = g.centre_velocity(&VehicleInput { t_s: 0.0, encoder_speed_mps: 3.0, steering_rad: 0.0 });
    assert_eq!((straight.v_mps, straight.omega_radps), (3.0, 0.0));
    // Turning left, the rear-left wheel runs slower than the centre: vc = ve / (1 − tan α·H/L).
    let alpha: f64 = 0.3;
    let left = g.centre_velocity(&VehicleInput { t_s: 0.0, encoder_speed_mps: 3.0, steering_rad: alpha });
    let vc = 3.0 / (1.0 - alpha.tan() * 0.76 / 2.83);
    assert!((left.v_mps - vc).abs() < 1e-12 && left.v_mps > 3.0);
    assert!((left.omega_radps - vc * alpha.tan() / 2.83).abs() < 1e-12);
    let right = g.centre_velocity(&VehicleInput { t_s: 0.0, encoder_speed_mps: 3.0, steering_rad: -alpha });
    assert!(right.v_mps < 3.0 && right.omega_radps < 0.0);
}

#[test]
fn detections_move_from_the_laser_to_the_rear_axle() {
    let g = AckermannGeometry::default();
    // Straight ahead of the laser (laser bearing π/2): p = (3.78 + r, 0.50).
    let ahead =
        g.laser_to_vehicle(&TreeDetection { range_m: 10.0, laser_bearing_rad: FRAC_PI_2, diameter_m: 0.3 });
    assert!((ahead.range_m - 13.78f64.hypot(0.5)).abs() < 1e-12);
    assert!((ahead.bearing_rad - 0.5f64.atan2(13.78)).abs() < 1e-12);
    // Laser bearing 0 is the laser's right: p = (3.78, 0.50 − r).
    let right = g.laser_to_vehicle(&TreeDetection { range_m: 5.0, laser_bearing_rad: 0.0, diameter_m: 0.3 });
    assert!((right.range_m - 3.78f64.hypot(-4.5)).abs() < 1e-12);
    assert!((right.bearing_rad - (-4.5f64).atan2(3.78)).abs() < 1e-12);
    // Far away the offset barely matters.
    let far = g.laser_to_vehicle(&TreeDetection { range_m: 70.0, laser_bearing_rad: 2.0, diameter_m: 0.3 });
    assert!((far.bearing_rad - (2.0 - FRAC_PI_2)).abs() < 0.06);
}

fn load_with(file: &str, body: &str) -> DatasetError {
    let dir = tempfile::tempdir().unwrap();
    for name in ["inputs.dat", "measurements.dat", "gps.dat"] {
        std::fs::copy(fixture_dir().join(name), dir.path().join(name)).unwrap();
    }
    std::fs::write(dir.path().join(file), body).unwrap();
    let error = VictoriaDataset::load(dir.path()).expect_err("malformed input must be rejected");
    assert!(error.path().ends_with(file), "{error} names {file}");
    error
}

#[test]
fn malformed_lines_name_the_file_and_line() {
    let cases = [
        ("measurements.dat", "0.8 20.0 0.8 0.3\n0.8 20.0 0.8\n", 2, "expected 4 columns"),
        ("measurements.dat", "0.8 20.0 0.8 0.3\r\n0.9 20.0 4.0 0.3\r\n", 2, "outside [0, π]"),
        ("measurements.dat", "0.8 20.0 0.8 0.3\n\n0.9 -1.0 1.0 0.3\n", 3, "negative range"),
        ("measurements.dat", "0.8 20.0 0.8 0.3\n0.9 20.0 1.0 -0.3\n", 2, "negative diameter"),
        ("inputs.dat", "1.0 0.0 0.0\n1.1 2.0 1.2\n", 2, "steering 1.2 rad"),
        ("inputs.dat", "1.0 0.0 0.0\n1.1 2,0 0.1\n", 2, "\"2,0\" is not a number"),
        ("gps.dat", "0.0 1.0 2.0\n0.2 inf 2.0\n", 2, "non-finite"),
    ];
    for (file, body, line, reason) in cases {
        common::assert_names_line(&load_with(file, body), file, line, reason);
    }
    let error = load_with("inputs.dat", "");
    assert!(matches!(error, DatasetError::Invalid { .. }), "{error}");
}

#[test]
fn gps_jumps_are_fixes_out_of_reach_of_both_neighbours() {
    let mut dataset = VictoriaDataset::load(&fixture_dir()).unwrap();
    assert_eq!(dataset.gps_jumps(), Vec::<usize>::new(), "the fixture's GPS track has no jump");
    // Fixes 0.2 s apart on a line at 4 m/s; fix 5 moves 140 m away and back (the full log's
    // jump), fix 9 only 6 m (a plausible multipath error: 6 m > 10 m/s · 0.2 s but not by the
    // 5 m slack), and the track's last fix moves off for good (it has no fix after it).
    let fix =
        |i: usize, dx: f64| victoria::GpsFix { t_s: 0.2 * i as f64, x_m: 0.8 * i as f64 + dx, y_m: 0.0 };
    dataset.gps = (0..12).map(|i| fix(i, 0.0)).collect();
    dataset.gps[5].x_m += 140.0;
    dataset.gps[9].y_m += 6.0;
    dataset.gps[11].x_m += 100.0;
    assert_eq!(dataset.gps_jumps(), vec![5]);
}
