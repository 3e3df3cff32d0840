//! CARMEN loader: the committed fixture (first 180 scans of the GMapping-corrected Intel Research
//! Lab log) parses with the expected counts and beam geometry, odometry derived from the
//! corrected poses recomposes to them, the seeded noise follows the configured odometry motion
//! model, and malformed input is reported with its file and line.

mod common;

use fleetmap_agent::datasets::DatasetError;
use fleetmap_agent::datasets::carmen::{
    CarmenLog, DEFAULT_ODOMETRY_ALPHA, OdometryNoise, dead_reckon, noisy_odometry, odometry_increments,
};
use fleetmap_slam::{OdometryControl, OdometryMotionModel, Pose2, wrap_angle};
use std::f64::consts::{FRAC_PI_2, PI};
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/carmen/intel-excerpt.log")
}

fn load_fixture() -> CarmenLog {
    CarmenLog::load(&fixture()).unwrap()
}

#[test]
fn fixture_parses_with_expected_counts() {
    let log = load_fixture();
    assert_eq!(log.name(), "intel-excerpt");
    assert_eq!(log.scans.len(), 180);
    assert_eq!(log.stats.flaser_lines, 180);
    assert_eq!(log.stats.robotlaser_lines, 0);
    assert_eq!(log.stats.odometry_lines, 3454);
    assert_eq!(log.odometry.len(), 3454);
    assert_eq!(log.stats.comment_lines, 2);
    let skipped: Vec<(&str, usize)> =
        log.stats.skipped_messages.iter().map(|(tag, n)| (tag.as_str(), *n)).collect();
    assert_eq!(skipped, vec![("NEFF", 180), ("PARAM", 2)]);
    // A corrected log: both pose fields of every FLASER line hold the same (corrected) pose.
    assert_eq!(log.stats.pose_fields_differ, 0);
    assert_eq!((log.stats.backward_timestamps, log.stats.repeated_timestamps), (0, 0));
    assert!(log.timestamps_usable());

    for scan in &log.scans {
        assert_eq!(scan.beam_count(), 180, "line {}", scan.line);
        assert_eq!(scan.angle_min_rad, -FRAC_PI_2);
        assert_eq!(scan.angle_increment_rad, PI / 180.0);
        assert!((scan.fov_rad - 179f64.to_radians()).abs() < 1e-12);
        assert!((scan.beam_angle_rad(179) - 89f64.to_radians()).abs() < 1e-12);
        assert!((scan.beam_angle_rad(90)).abs() < 1e-15, "beam 90 looks straight ahead");
        assert_eq!(scan.max_range_m, 81.83, "the SICK no-return value of intel");
    }
    let no_returns: usize =
        log.scans.iter().map(|s| (0..s.beam_count()).filter(|&i| s.is_no_return(i)).count()).sum();
    assert_eq!(no_returns, 1158);
    assert!(log.scans.iter().flat_map(|s| &s.ranges_m).all(|&r| r == 81.83 || r < 30.0));

    // Line 175: `FLASER 180 1.09 1.08 … 1.23 0.600266 -0.0320327 -0.354665 (same) 32.9068 pippo 32.9068`.
    let first = &log.scans[0];
    assert_eq!(first.line, 175);
    assert_eq!(first.t_s, 32.9068);
    assert_eq!(first.world_from_laser, Pose2::new(0.600266, -0.0320327, -0.354665));
    assert_eq!(first.odom_from_robot, first.world_from_laser);
    assert_eq!((first.ranges_m[0], first.ranges_m[1], first.ranges_m[179]), (1.09, 1.08, 1.23));
    let last = &log.scans[179];
    assert_eq!((last.line, last.t_s), (3816, 647.589));
    assert_eq!(last.world_from_laser, Pose2::new(-6.76403, 0.0631111, 1.2596));
    assert_eq!(log.reference_poses().len(), 180);
    // Line 5: `ODOM 0 0 0 0 0 0 0.000246 pippo 0.000246`.
    assert_eq!((log.odometry[0].line, log.odometry[0].t_s), (5, 0.000246));
}

#[test]
fn timestamps_are_non_decreasing() {
    let log = load_fixture();
    assert!(log.scans.windows(2).all(|w| w[0].t_s <= w[1].t_s));
    assert!(log.scans.windows(2).all(|w| w[0].line < w[1].line), "line order");
}

#[test]
fn noise_free_odometry_recomposes_the_corrected_trajectory() {
    let log = load_fixture();
    let reference = log.reference_poses();
    let increments = odometry_increments(&log.scans);
    assert_eq!(increments.len(), 179);
    // Each step, through the filters' own odometry model.
    let model = OdometryMotionModel::default();
    for (i, u) in increments.iter().enumerate() {
        let got = model.predict(&reference[i], u);
        let want = reference[i + 1];
        assert!((got.x - want.x).abs() < 1e-12 && (got.y - want.y).abs() < 1e-12, "step {i}");
        assert!(wrap_angle(got.theta - want.theta).abs() < 1e-12, "step {i}");
        assert!(u.rot1_rad.abs() <= FRAC_PI_2 + 1e-12, "step {i}: {u:?}");
    }
    // Chained from the first pose: only rounding accumulates.
    let chained = dead_reckon(reference[0], &increments);
    assert_eq!(chained.len(), reference.len());
    for (got, want) in chained.iter().zip(&reference) {
        assert!((got.x - want.x).abs() < 1e-9 && (got.y - want.y).abs() < 1e-9);
        assert!(wrap_angle(got.theta - want.theta).abs() < 1e-9);
    }
    // Zero noise is the noise-free odometry, bit for bit.
    let zero = OdometryNoise { alpha: [0.0; 4] };
    assert_eq!(noisy_odometry(&log.scans, &zero, 7).unwrap(), increments);
    // Intel turns in place a lot: some of those steps move the laser a few cm backwards.
    assert!(increments.iter().filter(|u| u.trans_m < 0.0).count() > 10);
}

#[test]
fn noisy_odometry_is_seed_deterministic() {
    let log = load_fixture();
    let noise = OdometryNoise::default();
    assert_eq!(noise.alpha, DEFAULT_ODOMETRY_ALPHA);
    let a = noisy_odometry(&log.scans, &noise, 42).unwrap();
    let b = noisy_odometry(&log.scans, &noise, 42).unwrap();
    assert_eq!(a, b);
    let c = noisy_odometry(&log.scans, &noise, 43).unwrap();
    assert_eq!(c.len(), a.len());
    assert!(a.iter().zip(&c).all(|(x, y)| x.rot1_rad != y.rot1_rad && x.trans_m != y.trans_m));
    let truth = odometry_increments(&log.scans);
    assert!(a.iter().zip(&truth).all(|(x, t)| x != t));
    assert!(noisy_odometry(&log.scans, &OdometryNoise { alpha: [0.01, -1.0, 0.0, 0.0] }, 1).is_err());
    assert!(noisy_odometry(&log.scans, &OdometryNoise { alpha: [f64::NAN, 0.0, 0.0, 0.0] }, 1).is_err());
}

/// The first increments for seed 1 with the default noise, bit for bit. They pin the ChaCha8
/// stream and the draw order; `bench/mrpt_rbpf/carmen_to_rawlog.cpp` reproduces the same values
/// (`bench/mrpt_rbpf/run.sh` checks it on this fixture).
#[test]
fn noisy_odometry_golden_values() {
    let log = load_fixture();
    let noisy = noisy_odometry(&log.scans, &OdometryNoise::default(), 1).unwrap();
    let got: Vec<[u64; 3]> = noisy[..3]
        .iter()
        .map(|u| [u.rot1_rad.to_bits(), u.trans_m.to_bits(), u.rot2_rad.to_bits()])
        .collect();
    assert_eq!(got, GOLDEN_SEED_1);
    // The same values in decimal (first increment): rot1 −0.352821 rad, trans 0.104847 m.
    assert!((noisy[0].rot1_rad + 0.352821).abs() < 1e-6 && (noisy[0].trans_m - 0.104847).abs() < 1e-6);
}

/// `f64::to_bits` of `[rot1, trans, rot2]` of the first three increments.
const GOLDEN_SEED_1: [[u64; 3]; 3] = [
    [13823399518181492140, 4592219415946197417, 13821326510644787167],
    [4608278506924165155, 4583771805928232612, 13833708732517794452],
    [4602755204424486020, 13807214596889152336, 13831080758773042010],
];

/// The noise variances of Probabilistic Robotics Table 5.6, written out independently of the
/// loader: `[rot1, trans, rot2]`.
fn table_5_6_variances(alpha: [f64; 4], u: &OdometryControl) -> [f64; 3] {
    let [a1, a2, a3, a4] = alpha;
    let (r1, t, r2) = (u.rot1_rad, u.trans_m, u.rot2_rad);
    [a1 * r1 * r1 + a2 * t * t, a3 * t * t + a4 * (r1 * r1 + r2 * r2), a1 * r2 * r2 + a2 * t * t]
}

#[test]
fn noisy_odometry_errors_follow_the_configured_alphas() {
    let log = load_fixture();
    let truth = odometry_increments(&log.scans);
    let seeds = 0..20u64;
    let configs = [
        DEFAULT_ODOMETRY_ALPHA,
        [0.02, 0.005, 0.03, 0.002],
        [0.04, 0.0, 0.0, 0.0],
        [0.0, 0.01, 0.0, 0.0],
        [0.0, 0.0, 0.05, 0.0],
        [0.0, 0.0, 0.0, 0.003],
    ];
    for alpha in configs {
        let noise = OdometryNoise { alpha };
        // Per component: sum of z and z² over all steps with non-zero variance, and count.
        let mut sums = [(0.0f64, 0.0f64, 0usize); 3];
        for seed in seeds.clone() {
            let noisy = noisy_odometry(&log.scans, &noise, seed).unwrap();
            for (u, t) in noisy.iter().zip(&truth) {
                let errors = [u.rot1_rad - t.rot1_rad, u.trans_m - t.trans_m, u.rot2_rad - t.rot2_rad];
                for (k, (error, variance)) in errors.iter().zip(table_5_6_variances(alpha, t)).enumerate() {
                    if variance == 0.0 {
                        assert_eq!(*error, 0.0, "{alpha:?}: component {k} has no variance, so no noise");
                        continue;
                    }
                    let z = error / variance.sqrt();
                    sums[k].0 += z;
                    sums[k].1 += z * z;
                    sums[k].2 += 1;
                }
            }
        }
        for (k, (sum_z, sum_z2, n)) in sums.into_iter().enumerate() {
            if n == 0 {
                continue;
            }
            // z ~ N(0, 1) if the noise has the configured variance: mean(z) has std 1/√n and
            // mean(z²) has std √(2/n). Allow 5 standard deviations (the draws are fixed by the
            // seeds, so this never flakes; it fails if a variance is off by more than ~15%).
            let n_f = n as f64;
            let (mean_z, mean_z2) = (sum_z / n_f, sum_z2 / n_f);
            assert!(mean_z.abs() < 5.0 / n_f.sqrt(), "{alpha:?} component {k}: mean z = {mean_z} over {n}");
            assert!(
                (mean_z2 - 1.0).abs() < 5.0 * (2.0 / n_f).sqrt(),
                "{alpha:?} component {k}: mean z² = {mean_z2} over {n}"
            );
            assert!(n >= 3000, "{alpha:?} component {k}: only {n} samples");
        }
    }
}

/// A FLASER line with 180 beams, all `range`, at `pose`, logged at `t_s`.
fn flaser(range: &str, pose: [f64; 3], t_s: f64) -> String {
    let ranges = vec![range; 180].join(" ");
    let [x, y, theta] = pose;
    format!("FLASER 180 {ranges} {x} {y} {theta} {x} {y} {theta} {t_s} pippo {t_s}\n")
}

fn write_log(body: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.log");
    std::fs::write(&path, body).unwrap();
    (dir, path)
}

fn load_body(body: &str) -> Result<CarmenLog, DatasetError> {
    let (_dir, path) = write_log(body);
    CarmenLog::load(&path)
}

#[test]
fn malformed_lines_name_the_file_and_line() {
    let good = flaser("1.5", [0.0, 0.0, 0.0], 1.0);
    let header =
        "# message formats defined: PARAM SYNC ODOM FLASER\nPARAM robot_frontlaser_offset 0.0 nohost 0\n";
    let ranges_179 = vec!["1.5"; 179].join(" ");
    let mut ranges_nan = vec!["1.5"; 180];
    ranges_nan[9] = "nan";
    let ranges_nan = ranges_nan.join(" ");
    let cases: Vec<(String, usize, &str)> = vec![
        // Beam count mismatch: 180 declared, 179 given.
        (
            format!("{header}{good}FLASER 180 {ranges_179} 0 0 0 0 0 0 2.0 pippo 2.0\n"),
            4,
            "declares 180 beams",
        ),
        (format!("{header}FLASER 180 1.0 2.0\n"), 3, "needs 191 fields"),
        (
            format!("{header}FLASER 7 1 2 3 4 5 6 7 0 0 0 0 0 0 1 h 1\n"),
            3,
            "beam count 7 has no known geometry",
        ),
        (format!("{header}FLASER many\n"), 3, "\"many\" is not a non-negative integer"),
        (format!("{good}ODOM 0 0 0 0 0 0 1.0 pippo\n"), 2, "ODOM needs 10 fields"),
        (format!("{good}ODOM 0 0 0 0 0 0 1.0 pippo 1.0 extra\n"), 2, "found 11"),
        (
            format!("{good}{}", good.replacen(" 1.5 1.5 1.5 1.5 1.5", " 1.5 1.5 1.5 1.5 1.2x", 1)),
            2,
            "field 7 (range 5): \"1.2x\" is not a number",
        ),
        (
            format!("{good}{}", good.replacen(" 1.5 ", " -0.5 ", 1)),
            2,
            "field 3 (range 1): negative range -0.5 m",
        ),
        (
            format!("{good}FLASER 180 {ranges_nan} 0 0 0 0 0 0 2.0 pippo 2.0\n"),
            2,
            "field 12 (range 10): non-finite value \"nan\"",
        ),
        (
            format!("{good}{}", flaser("1.5", [0.0, f64::NAN, 0.0], 2.0)),
            2,
            "laser pose y): non-finite value \"NaN\"",
        ),
        (format!("{good}ODOM 0 0 inf 0 0 0 1.0 pippo 1.0\n"), 2, "field 4 (odometry pose theta): non-finite"),
        // Found by the `datasets` fuzz target: a finite f64 maximum range beyond f32.
        (
            format!(
                "{}ROBOTLASER1 0 -1.0 2.0 0.5 8{}.0 0.01 0 5 1.0 2.0 8.0 3.5 4.0 0 \
                 0 0 0 0 0 0 0.1 0.2 0.3 0.4 0.5 1.0 h 1.0\n",
                "",
                "7".repeat(110)
            ),
            1,
            "max_range 8.777777777777777e110 m is beyond a range reading's f32",
        ),
        (format!("{good}ODOM 0 0 0 0 0 0 t1 pippo 1.0\n"), 2, "(ipc_timestamp): \"t1\" is not a number"),
        (format!("{header}\n{good}1.0 2.0 3.0\n"), 5, "\"1.0\" is not a CARMEN message type"),
        // CRLF line ends and blank lines keep the physical line numbers.
        (format!("{header}\r\n{}ODOM 1 2\r\n", good.replace('\n', "\r\n")), 5, "ODOM needs 10 fields"),
    ];
    for (body, line, reason) in cases {
        let error = load_body(&body).expect_err(reason);
        common::assert_names_line(&error, "bad.log", line, reason);
    }

    let error = load_body("# only a comment\nPARAM a b nohost 0\n").unwrap_err();
    assert!(matches!(error, DatasetError::Invalid { .. }), "{error}");
    assert!(error.to_string().contains("no laser scans"), "{error}");
    let error = CarmenLog::load(Path::new("/nonexistent/intel.log")).unwrap_err();
    assert!(matches!(error, DatasetError::Missing { .. }), "{error}");
}

#[test]
fn backward_and_repeated_timestamps_keep_line_order() {
    let body = [
        flaser("1.5", [0.0, 0.0, 0.0], 10.0),
        "NEFF 27.6666 0 pippo 0\nSYNC 1\n".into(),
        flaser("1.5", [0.5, 0.0, 0.0], 9.5),
        flaser("1.5", [1.0, 0.0, 0.1], 11.0),
        flaser("81.91", [1.5, 0.0, 0.2], 11.0),
    ]
    .concat();
    let log = load_body(&body).unwrap();
    let times: Vec<f64> = log.scans.iter().map(|s| s.t_s).collect();
    assert_eq!(times, vec![10.0, 10.0, 11.0, 11.0], "the backward step is raised, order kept");
    let xs: Vec<f64> = log.scans.iter().map(|s| s.world_from_laser.x).collect();
    assert_eq!(xs, vec![0.0, 0.5, 1.0, 1.5]);
    assert_eq!((log.stats.backward_timestamps, log.stats.repeated_timestamps), (1, 1));
    assert!(!log.timestamps_usable());
    assert_eq!(log.stats.skipped_messages.get("SYNC"), Some(&1));
    // The largest reading of the log is its maximum range; the last scan saw nothing.
    assert!(log.scans.iter().all(|s| s.max_range_m == 81.91));
    assert!((0..180).all(|i| log.scans[3].is_no_return(i) && !log.scans[0].is_no_return(i)));
}

#[test]
fn robotlaser1_carries_its_own_geometry() {
    // laser_type start_angle fov resolution max_range accuracy remission_mode n r.. m e..
    // laser pose, robot pose, tv rv forward_safety side_safety turn_axis, times.
    let robotlaser = |t_s: f64, x: f64| {
        format!(
            "ROBOTLASER1 0 -1.0 2.0 0.5 8.0 0.01 0 5 1.0 2.0 8.0 3.5 4.0 2 0.1 0.2 \
             {x} 0.0 0.1 {x} 0.0 0.1 0.3 0.0 1.0 0.5 0.0 {t_s} host {t_s}\n"
        )
    };
    let body = [robotlaser(1.0, 0.0), flaser("1.5", [0.0, 0.0, 0.0], 1.0), robotlaser(2.0, 0.4)].concat();
    let log = load_body(&body).unwrap();
    assert_eq!((log.stats.robotlaser_lines, log.stats.flaser_lines), (2, 1));
    assert_eq!(log.scans.len(), 2, "ROBOTLASER1 scans replace the duplicate FLASER ones");
    let scan = &log.scans[1];
    assert_eq!((scan.line, scan.t_s), (3, 2.0));
    assert_eq!(scan.ranges_m, vec![1.0, 2.0, 8.0, 3.5, 4.0]);
    assert_eq!((scan.angle_min_rad, scan.angle_increment_rad, scan.fov_rad), (-1.0, 0.5, 2.0));
    assert_eq!(scan.max_range_m, 8.0);
    assert!(scan.is_no_return(2) && !scan.is_no_return(4));
    assert_eq!(scan.world_from_laser, Pose2::new(0.4, 0.0, 0.1));

    let short = robotlaser(1.0, 0.0).replace(" 2 0.1 0.2 ", " 3 0.1 0.2 ");
    let error = load_body(&short).unwrap_err();
    common::assert_names_line(
        &error,
        "bad.log",
        1,
        "declares 5 beams and 3 remissions, so it needs 32 fields",
    );
}
