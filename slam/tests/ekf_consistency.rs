//! Statistical consistency of EKF-SLAM (known correspondences) over 50 seeded Monte Carlo
//! runs of a small world whose noise is drawn from the filter's own models.
//!
//! Tests (Bar-Shalom, Li, Kirubarajan, *Estimation with Applications to Tracking and
//! Navigation*, §5.4: normalized estimation error squared, NEES):
//! - per time step, the NEES of the robot pose averaged over the M = 50 runs lies in the
//!   two-sided 95 % band `[χ²_{3M}(0.025), χ²_{3M}(0.975)] / M` at ≥ 90 % of the checked steps;
//! - per run, the final pose NEES (one χ²₃ sample per independent run) lies in the 95 % χ²₃
//!   band on ≥ 90 % of runs, and the joint NEES of all landmark positions (χ²_{2L}, with the
//!   full joint landmark covariance, so the common robot error is accounted for) likewise;
//! - the filter is informative: its position error beats dead reckoning.
//!
//! A per-run *time-averaged* NEES is not tested against a χ² band: within one run the NEES
//! at successive steps are strongly correlated, so their average has no χ² distribution.

mod ekf_support;

use ekf_support::{Sim, SimConfig, chi2_quantile, nees, scatter_landmarks};
use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::{
    Estimator, Observation, Pose2, RangeBearingModel, VelocityControl, VelocityMotionModel, wrap_angle,
};
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const RUNS: usize = 50;
const STEPS: usize = 800;
const CHECK_EVERY: usize = 10;

fn sim_config() -> SimConfig {
    SimConfig {
        motion: VelocityMotionModel::default(),
        sensor: RangeBearingModel::default(),
        // A 10 m radius circle in 63 s; 800 steps of 0.1 s are 1.3 laps (one loop closure).
        control: VelocityControl { v_mps: 1.0, omega_radps: 0.1 },
        dt_s: 0.1,
        max_range_m: 8.0,
        half_fov_rad: std::f64::consts::FRAC_PI_2,
        detection_probability: 1.0,
        clutter_per_scan: 0.0,
        known_ids: true,
    }
}

const START: Pose2 = Pose2 { x: 0.0, y: -10.0, theta: 0.0 };

struct RunResult {
    /// Pose NEES at every `CHECK_EVERY`-th step.
    pose_nees: Vec<f64>,
    final_pose_nees: f64,
    /// Joint NEES of all landmarks at the end, and its degrees of freedom.
    landmark_nees: (f64, usize),
    /// Mean squared position error over the checked steps, EKF and dead reckoning [m²].
    ekf_sq_err: f64,
    odometry_sq_err: f64,
}

fn pose_error(truth: &Pose2, est: &Pose2) -> DVector<f64> {
    DVector::from_vec(vec![truth.x - est.x, truth.y - est.y, wrap_angle(truth.theta - est.theta)])
}

fn run(landmarks: &[nalgebra::Vector2<f64>], seed: u64) -> RunResult {
    let config = sim_config();
    let mut sim = Sim::new(config, landmarks.to_vec(), START, seed);
    let ekf_config = EkfConfig {
        motion: config.motion,
        sensor: config.sensor,
        initial_pose: START,
        ..EkfConfig::default()
    };
    let mut ekf = EkfSlam::new(ekf_config).unwrap();
    // Dead reckoning: the same filter, never updated.
    let mut odometry = EkfSlam::new(ekf_config).unwrap();
    let mut out = RunResult {
        pose_nees: Vec::new(),
        final_pose_nees: 0.0,
        landmark_nees: (0.0, 0),
        ekf_sq_err: 0.0,
        odometry_sq_err: 0.0,
    };
    for step in 1..=STEPS {
        let (u, dt) = sim.step_motion();
        ekf.predict(&u, dt).unwrap();
        odometry.predict(&u, dt).unwrap();
        let obs: Vec<Observation> = sim.scan().into_iter().map(|(o, _)| o).collect();
        ekf.update(&obs).unwrap();
        if step % CHECK_EVERY == 0 {
            let p = DMatrix::from_column_slice(3, 3, ekf.pose_covariance().as_slice());
            out.pose_nees.push(nees(&pose_error(&sim.pose, &ekf.pose()), &p));
            out.ekf_sq_err += (sim.pose.translation() - ekf.pose().translation()).norm_squared();
            out.odometry_sq_err += (sim.pose.translation() - odometry.pose().translation()).norm_squared();
        }
    }
    out.final_pose_nees = *out.pose_nees.last().unwrap();
    // Joint landmark NEES with the full joint covariance of all landmark coordinates.
    let full = ekf.covariance();
    let ids = ekf.landmark_ids();
    let idx: Vec<usize> = ids
        .iter()
        .flat_map(|&id| {
            let i = ekf.state_index(id).unwrap();
            [i, i + 1]
        })
        .collect();
    let cov = DMatrix::from_fn(idx.len(), idx.len(), |a, b| full[(idx[a], idx[b])]);
    let mean = ekf.mean();
    let err = DVector::from_iterator(
        idx.len(),
        ids.iter().enumerate().flat_map(|(k, &id)| {
            let truth = landmarks[id as usize];
            [truth.x - mean[idx[2 * k]], truth.y - mean[idx[2 * k + 1]]]
        }),
    );
    out.landmark_nees = (nees(&err, &cov), idx.len());
    let checks = out.pose_nees.len() as f64;
    out.ekf_sq_err /= checks;
    out.odometry_sq_err /= checks;
    out
}

#[test]
fn chi2_quantiles_match_tables() {
    // Reference values: e.g. NIST/SEMATECH e-Handbook, table of χ² critical values.
    for (p, dof, want) in [
        (0.99, 2.0, 9.2103),
        (0.975, 3.0, 9.3484),
        (0.025, 3.0, 0.2158),
        (0.95, 10.0, 18.307),
        (0.05, 100.0, 77.929),
    ] {
        let got = chi2_quantile(p, dof);
        assert!((got - want).abs() < 1e-3 * want, "χ²({dof}) quantile {p}: {got} vs {want}");
    }
}

#[test]
fn nees_is_consistent_over_50_runs() {
    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let landmarks = scatter_landmarks(&mut rng, 15, 4.0, 16.0, 3.0);
    let results: Vec<RunResult> = (0..RUNS).map(|r| run(&landmarks, 1000 + r as u64)).collect();
    let m = RUNS as f64;

    // (1) Monte Carlo average per checked step.
    let (lo, hi) = (chi2_quantile(0.025, 3.0 * m) / m, chi2_quantile(0.975, 3.0 * m) / m);
    let checks = results[0].pose_nees.len();
    let averages: Vec<f64> =
        (0..checks).map(|k| results.iter().map(|r| r.pose_nees[k]).sum::<f64>() / m).collect();
    let inside = averages.iter().filter(|&&a| a >= lo && a <= hi).count();
    let overall = averages.iter().sum::<f64>() / checks as f64;
    println!(
        "MC-averaged pose NEES: band [{lo:.3}, {hi:.3}], {inside}/{checks} steps inside, mean {overall:.3}"
    );
    println!("  per step: {:?}", averages.iter().map(|a| (a * 100.0).round() / 100.0).collect::<Vec<_>>());
    assert!(
        inside as f64 >= 0.9 * checks as f64,
        "only {inside}/{checks} MC-averaged NEES values in [{lo:.3}, {hi:.3}]"
    );

    // (2) Per run, final pose NEES and joint landmark NEES.
    let (plo, phi) = (chi2_quantile(0.025, 3.0), chi2_quantile(0.975, 3.0));
    let pose_ok = results.iter().filter(|r| r.final_pose_nees >= plo && r.final_pose_nees <= phi).count();
    let landmark_ok = results
        .iter()
        .filter(|r| {
            let dof = r.landmark_nees.1 as f64;
            r.landmark_nees.0 >= chi2_quantile(0.025, dof) && r.landmark_nees.0 <= chi2_quantile(0.975, dof)
        })
        .count();
    let mean_landmark_nees_per_dof =
        results.iter().map(|r| r.landmark_nees.0 / r.landmark_nees.1 as f64).sum::<f64>() / m;
    println!(
        "final pose NEES in 95% band: {pose_ok}/{RUNS}; joint landmark NEES in 95% band: {landmark_ok}/{RUNS} \
         (mean NEES/dof {mean_landmark_nees_per_dof:.3}, dof {})",
        results[0].landmark_nees.1
    );
    assert!(pose_ok as f64 >= 0.9 * m, "final pose NEES in band on only {pose_ok}/{RUNS} runs");
    assert!(landmark_ok as f64 >= 0.9 * m, "joint landmark NEES in band on only {landmark_ok}/{RUNS} runs");

    // (3) Informative, not just consistent.
    let ekf_rms = (results.iter().map(|r| r.ekf_sq_err).sum::<f64>() / m).sqrt();
    let odo_rms = (results.iter().map(|r| r.odometry_sq_err).sum::<f64>() / m).sqrt();
    println!("RMS position error: EKF {ekf_rms:.3} m, dead reckoning {odo_rms:.3} m");
    assert!(ekf_rms < odo_rms, "EKF ({ekf_rms} m) must beat dead reckoning ({odo_rms} m)");
}
