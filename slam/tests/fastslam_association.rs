//! Unknown data association, per particle (CSE-571 notes, `../shared/seeds/003_*.txt`:
//! "Decisions on a per-particle basis"; Montemerlo and Thrun, ICRA 2003), with clutter and
//! missed detections, and the existence counters that remove spurious landmarks.
//!
//! World: 20 landmarks along the robot's 10 m circle, pairwise ≥ 2.5 m apart (well separated
//! against σ_r = 0.1 m, σ_φ = 1°), an 8 m, 360° sensor (the simulator crate's default field of
//! view), detection probability 0.9, on average 0.5 clutter points per scan uniform over the
//! field of view, every detection anonymous; the default 100 particles. After 1.3 laps (one
//! loop closure), in the best particle's map:
//! - every true landmark seen repeatedly has exactly one confirmed estimate within 1 m of it
//!   (no duplicates — a duplicate would appear if re-observations after the loop were not
//!   associated with the landmark mapped on the first pass),
//! - at most 2 confirmed landmarks are spurious (no true landmark within 1 m),
//! - tentative leftovers of clutter are few (the existence counters delete them).
//!
//! With a ±90° field of view the robot sees about half as many landmarks, drifts 0.5–1 m
//! before the loop closes, and the particles (overconfident by then, see
//! `fastslam_consistency.rs`) sometimes fail to recognize the old landmarks and map them a
//! second time: loop closure with unknown correspondences needs a particle set that still
//! covers the accumulated error.

mod fastslam_sim;

use fastslam_sim::{START, Sim, SimConfig, Truth, ring_landmarks};
use fleetmap_slam::fastslam::{DataAssociation, FastSlam, FastSlamConfig, FastSlamVariant};
use fleetmap_slam::{Association, Estimator, Observation};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const STEPS: usize = 820;

struct MapQuality {
    seen: usize,
    duplicated: usize,
    missing: usize,
    spurious: usize,
    tentative: usize,
    /// Fraction of detections of true landmarks the best particle matched to an existing
    /// landmark after the first lap.
    matched_after_lap: f64,
}

fn run_world(seed: u64, variant: FastSlamVariant, association: DataAssociation) -> MapQuality {
    let sim_config = SimConfig {
        detection_probability: 0.9,
        clutter_per_scan: 0.5,
        known_ids: false,
        half_fov_rad: std::f64::consts::PI,
        ..SimConfig::circle()
    };
    let mut world_rng = ChaCha8Rng::seed_from_u64(500 + seed);
    let landmarks = ring_landmarks(&mut world_rng, 20, 3.0, 1.0);
    for (i, a) in landmarks.iter().enumerate() {
        for b in &landmarks[i + 1..] {
            assert!((a - b).norm() >= 2.5, "world {seed}: landmarks closer than 2.5 m");
        }
    }
    let mut sim = Sim::new(sim_config, landmarks.clone(), START, seed);
    let config = FastSlamConfig {
        motion: sim_config.motion,
        sensor: sim_config.sensor,
        initial_pose: START,
        variant,
        association,
        sensor_max_range_m: sim_config.max_range_m,
        sensor_fov_rad: 2.0 * sim_config.half_fov_rad,
        ..Default::default()
    };
    let mut f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(600 + seed)).unwrap();
    let mut detections = vec![0usize; landmarks.len()];
    let (mut matched, mut true_detections) = (0usize, 0usize);
    for step in 0..STEPS {
        let (u, dt) = sim.step_motion();
        f.predict(&u, dt).unwrap();
        let scan = sim.scan();
        let observations: Vec<Observation> = scan.iter().map(|(o, _)| *o).collect();
        let report = f.update(&observations).unwrap();
        for ((_, truth), a) in scan.iter().zip(&report.associations) {
            if let Truth::Landmark(j) = truth {
                detections[*j] += 1;
                if step > 650 {
                    true_detections += 1;
                    matched += matches!(a, Association::Matched(_)) as usize;
                }
            }
        }
    }
    f.audit().unwrap();
    let confirmed: Vec<_> =
        f.confirmed_landmark_ids().into_iter().map(|id| f.landmark(id).unwrap().mean).collect();
    let mut quality = MapQuality {
        seen: 0,
        duplicated: 0,
        missing: 0,
        spurious: 0,
        tentative: f.landmark_count() - confirmed.len(),
        matched_after_lap: matched as f64 / true_detections.max(1) as f64,
    };
    for (j, m) in landmarks.iter().enumerate() {
        if detections[j] < 10 {
            continue;
        }
        quality.seen += 1;
        match confirmed.iter().filter(|e| (*e - m).norm() <= 1.0).count() {
            0 => quality.missing += 1,
            1 => {}
            _ => quality.duplicated += 1,
        }
    }
    quality.spurious = confirmed.iter().filter(|e| landmarks.iter().all(|m| (*e - m).norm() > 1.0)).count();
    eprintln!(
        "seed {seed} {variant:?} {association:?}: {} seen, {} duplicated, {} missing, {} spurious, {} tentative, \
         {:.0}% of detections matched on the second lap",
        quality.seen,
        quality.duplicated,
        quality.missing,
        quality.spurious,
        quality.tentative,
        100.0 * quality.matched_after_lap
    );
    quality
}

fn check(q: &MapQuality) {
    assert!(q.seen >= 18, "only {} landmarks seen repeatedly", q.seen);
    assert_eq!(q.duplicated, 0, "duplicated landmarks");
    assert_eq!(q.missing, 0, "landmarks without a confirmed estimate");
    assert!(q.spurious <= 2, "{} spurious confirmed landmarks", q.spurious);
    assert!(q.tentative <= 5, "{} tentative landmarks left", q.tentative);
    assert!(q.matched_after_lap > 0.9, "only {:.0}% re-observations matched", 100.0 * q.matched_after_lap);
}

#[test]
fn fastslam_maximum_likelihood_association_builds_a_clean_map() {
    for seed in 0..3 {
        check(&run_world(seed, FastSlamVariant::V2, DataAssociation::MaximumLikelihood));
    }
    check(&run_world(3, FastSlamVariant::V1, DataAssociation::MaximumLikelihood));
}

#[test]
fn fastslam_sampled_association_builds_a_clean_map() {
    for seed in 0..2 {
        check(&run_world(seed, FastSlamVariant::V2, DataAssociation::Sampled));
    }
}

#[test]
fn fastslam_unobserved_tentative_landmarks_are_deleted_and_reported() {
    // One clutter point, never seen again: tentative (counter 1), then missed twice in view.
    let config = FastSlamConfig { particles: 10, ..Default::default() };
    let mut f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(1)).unwrap();
    let z = fleetmap_slam::RangeBearing { range_m: 4.0, bearing_rad: 0.2 };
    let report = f.update(&[Observation { z, id: None }]).unwrap();
    let Association::New(id) = report.associations[0] else { panic!("{report:?}") };
    assert_eq!(id, config.first_anonymous_id);
    assert!(f.is_tentative(id));
    assert_eq!(f.take_changed(), vec![id]);
    f.update(&[]).unwrap();
    assert!(f.landmark(id).is_some(), "counter 1 → 0: still there");
    f.update(&[]).unwrap();
    assert!(f.landmark(id).is_none(), "counter 0 → −1: deleted");
    assert_eq!(f.take_changed(), vec![id], "the deletion is reported");
    assert_eq!(f.landmark_count(), 0);
    assert_eq!(f.tree_stats().nodes_live, 0, "its nodes are freed");

    // Seen three times: confirmed, and no longer deleted when missed.
    let mut f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(1)).unwrap();
    for _ in 0..3 {
        f.update(&[Observation { z, id: None }]).unwrap();
    }
    let id = f.landmark_ids()[0];
    assert_eq!(f.landmark_count(), 1, "re-observations are associated, not duplicated");
    assert!(!f.is_tentative(id));
    for _ in 0..10 {
        f.update(&[]).unwrap();
    }
    assert!(f.landmark(id).is_some());
    assert_eq!(f.confirmed_landmark_ids(), vec![id]);

    // Out of view (the robot turns its ±90° sensor away): no misses, but a tentative landmark
    // nobody re-observes expires after `tentative_timeout_updates` updates.
    let config = FastSlamConfig { sensor_fov_rad: std::f64::consts::PI, ..config };
    let mut f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(2)).unwrap();
    let Association::New(id) = f.update(&[Observation { z, id: None }]).unwrap().associations[0] else {
        panic!("not new")
    };
    f.predict(&fleetmap_slam::VelocityControl { v_mps: 0.0, omega_radps: std::f64::consts::PI }, 1.0)
        .unwrap();
    for k in 1..config.tentative_timeout_updates {
        f.update(&[]).unwrap();
        assert!(f.landmark(id).is_some(), "deleted after {k} updates");
    }
    f.update(&[]).unwrap();
    assert!(f.landmark(id).is_none(), "not deleted after the timeout");
    f.audit().unwrap();
}
