//! EKF-SLAM with unknown correspondences in clutter.
//!
//! Scenario (modelled on the `sim` crate's `cluttered_50` scenario): anonymous detections of
//! 30 landmarks at least 3 m apart, σ_r = 0.1 m, σ_φ = 1°, 180° field of view, 8 m range,
//! detection probability 0.9, Poisson clutter with mean 0.5 per scan, a scan every other
//! 0.1 s step, the robot driving a 10 m circle for 1.6 laps. Default association settings.
//!
//! Ground truth is tracked per detection. Each estimator landmark is attributed to the truth
//! (true landmark or clutter) that supplied most of its sightings; an association is correct
//! when a detection of true landmark j is matched to the landmark attributed to j.
//!
//! The seeds (11, 22, 33) were fixed before the first run. For calibration, a sweep over 20
//! other seeds (100–119, same scenario) gave: 27,887 correct and 2 wrong matches, 1.4 % of
//! true detections rejected, 6 of 4,311 clutter-started landmarks confirmed, and 1 duplicated
//! landmark (seed 103). In that run the filter is overconfident even with known
//! correspondences on the same data (mean pose NEES 5.0 instead of 3, the known EKF-SLAM
//! linearization inconsistency), so a landmark initialized 2.8σ off was later re-created;
//! this test would fail on that seed, and that is the filter's limit, not a tuning gap.

mod ekf_support;

use ekf_support::{Sim, SimConfig, Truth, scatter_landmarks};
use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::{
    Association, Estimator, LandmarkId, Observation, Pose2, RangeBearingModel, VelocityControl,
    VelocityMotionModel,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;

const START: Pose2 = Pose2 { x: 0.0, y: -10.0, theta: 0.0 };

#[derive(Default)]
struct Tally {
    correct: usize,
    wrong: usize,
    rejected_real: usize,
    real_detections: usize,
    clutter_detections: usize,
    clutter_matched: usize,
    clutter_new: usize,
    confirmed_clutter_landmarks: usize,
    duplicate_confirmed: usize,
    true_landmarks_seen_often: usize,
    true_landmarks_confirmed: usize,
}

fn run(seed: u64, tally: &mut Tally) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let landmarks = scatter_landmarks(&mut rng, 30, 2.0, 18.0, 3.0);
    let config = SimConfig {
        motion: VelocityMotionModel::default(),
        sensor: RangeBearingModel::default(),
        control: VelocityControl { v_mps: 1.0, omega_radps: 0.1 },
        dt_s: 0.1,
        max_range_m: 8.0,
        half_fov_rad: std::f64::consts::FRAC_PI_2,
        detection_probability: 0.9,
        clutter_per_scan: 0.5,
        known_ids: false,
    };
    let mut sim = Sim::new(config, landmarks.clone(), START, seed + 1);
    let mut ekf = EkfSlam::new(EkfConfig {
        motion: config.motion,
        sensor: config.sensor,
        initial_pose: START,
        ..EkfConfig::default()
    })
    .unwrap();

    // Every decision, and per estimator landmark the truths of its sightings.
    let mut decisions: Vec<(Truth, Association)> = Vec::new();
    let mut sightings: HashMap<LandmarkId, HashMap<Truth, usize>> = HashMap::new();
    let mut detections_of: HashMap<usize, usize> = HashMap::new();
    for step in 1..=1000 {
        let (u, dt) = sim.step_motion();
        ekf.predict(&u, dt).unwrap();
        if step % 2 != 0 {
            continue;
        }
        let scan = sim.scan();
        let obs: Vec<Observation> = scan.iter().map(|(o, _)| *o).collect();
        let before: Vec<(LandmarkId, nalgebra::Vector2<f64>, nalgebra::Matrix2<f64>)> =
            ekf.landmarks().iter().map(|l| (l.id, l.mean, l.cov)).collect();
        let pose_before = ekf.pose();
        let pcov = ekf.pose_covariance();
        let report = ekf.update(&obs).unwrap();
        for ((o, truth), a) in scan.iter().zip(&report.associations) {
            if let (Truth::Landmark(j), Association::New(id)) = (truth, a) {
                let p = config.sensor.inverse(&pose_before, &o.z);
                for (lid, m, c) in &before {
                    if (m - landmarks[*j]).norm() < 1.5 {
                        eprintln!(
                            "DEBUG seed {seed} step {step} new {id} for truth {j} at {p:?} but landmark {lid} at {m:?} dist {:.3} cov {c:?} tentative {} pose cov diag {:?}",
                            (m - p).norm(),
                            ekf.is_tentative(*lid),
                            pcov.diagonal()
                        );
                    }
                }
            }
        }
        for ((_, truth), a) in scan.iter().zip(&report.associations) {
            decisions.push((*truth, *a));
            if let Truth::Landmark(j) = truth {
                *detections_of.entry(*j).or_default() += 1;
            }
            if let Association::Matched(id) | Association::New(id) = a {
                *sightings.entry(*id).or_default().entry(*truth).or_default() += 1;
            }
        }
    }
    let owner = |id: &LandmarkId| -> Truth {
        let counts = &sightings[id];
        *counts.iter().max_by_key(|(t, n)| (**n, matches!(t, Truth::Clutter))).unwrap().0
    };

    for (truth, a) in &decisions {
        match (truth, a) {
            (Truth::Landmark(j), Association::Matched(id)) => {
                tally.real_detections += 1;
                if owner(id) == Truth::Landmark(*j) { tally.correct += 1 } else { tally.wrong += 1 }
            }
            (Truth::Landmark(_), Association::New(_)) => tally.real_detections += 1,
            (Truth::Landmark(_), Association::Rejected) => {
                tally.real_detections += 1;
                tally.rejected_real += 1;
            }
            (Truth::Clutter, a) => {
                tally.clutter_detections += 1;
                match a {
                    Association::Matched(_) => tally.clutter_matched += 1,
                    Association::New(_) => tally.clutter_new += 1,
                    Association::Rejected => {}
                }
            }
        }
    }

    // The final map: one confirmed landmark per true landmark, none from clutter.
    let mut confirmed_per_truth: HashMap<usize, usize> = HashMap::new();
    for id in ekf.confirmed_landmark_ids() {
        match owner(&id) {
            Truth::Landmark(j) => *confirmed_per_truth.entry(j).or_default() += 1,
            Truth::Clutter => tally.confirmed_clutter_landmarks += 1,
        }
    }
    tally.duplicate_confirmed += confirmed_per_truth.values().map(|&c| c - 1).sum::<usize>();
    // Landmarks detected in at least 10 scans must have made it into the map.
    for (j, &n) in &detections_of {
        if n >= 10 {
            tally.true_landmarks_seen_often += 1;
            tally.true_landmarks_confirmed += usize::from(confirmed_per_truth.contains_key(j));
        }
    }
    // Tentative landmarks are exported (and flagged), confirmed ones are a subset.
    assert!(ekf.landmark_ids().len() >= ekf.confirmed_landmark_ids().len());
}

#[test]
fn unknown_association_in_clutter() {
    let mut tally = Tally::default();
    for seed in [11, 22, 33] {
        run(seed, &mut tally);
    }
    let t = &tally;
    let accuracy = t.correct as f64 / (t.correct + t.wrong) as f64;
    println!(
        "real detections {}, correct matches {}, wrong {}, rejected {} ({:.2}%); clutter {}: matched {}, new {}; \
         confirmed clutter landmarks {}, duplicate confirmed {}, true landmarks seen ≥10 scans {} of which confirmed {}",
        t.real_detections,
        t.correct,
        t.wrong,
        t.rejected_real,
        100.0 * t.rejected_real as f64 / t.real_detections as f64,
        t.clutter_detections,
        t.clutter_matched,
        t.clutter_new,
        t.confirmed_clutter_landmarks,
        t.duplicate_confirmed,
        t.true_landmarks_seen_often,
        t.true_landmarks_confirmed
    );
    assert!(t.real_detections > 3000 && t.clutter_detections > 500, "scenario too small to say anything");
    assert!(accuracy >= 0.95, "association accuracy {accuracy:.4}");
    // Rejections are the price of the ambiguity and between-gates rules; with landmarks many
    // σ apart they should be rare (≈1 % of true matches fall between χ²₂ 9.21 and 25).
    assert!(
        t.rejected_real as f64 <= 0.05 * t.real_detections as f64,
        "{} real detections rejected",
        t.rejected_real
    );
    assert_eq!(t.duplicate_confirmed, 0, "well-separated landmarks must not be duplicated");
    assert_eq!(
        t.true_landmarks_confirmed, t.true_landmarks_seen_often,
        "frequently seen landmarks must be confirmed"
    );
    // Clutter may start tentative landmarks but must (almost) never make it into the map: with
    // a gate area of ~1 m² and a clutter density of 0.5 / 100 m² per scan, a clutter landmark
    // gets two more hits within its 20-update timeout with probability ≈ 10⁻³.
    assert!(
        t.confirmed_clutter_landmarks as f64 <= 0.01 * t.clutter_new as f64,
        "{} clutter landmarks confirmed out of {} started",
        t.confirmed_clutter_landmarks,
        t.clutter_new
    );
}
