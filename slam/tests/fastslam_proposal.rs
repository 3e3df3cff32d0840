//! FastSLAM 2.0 versus FastSLAM 1.0 when the sensor is much more accurate than the motion.
//!
//! The claim (CSE-571 notes, `../shared/seeds/003_*.txt`: FastSLAM 2.0 "considers also the
//! measurements during sampling. Especially useful if an accurate sensor is used (compared to
//! the motion noise)"; "Less particles are required, more robust and accurate"; Montemerlo et
//! al., IJCAI 2003): with few particles, sampling poses from the motion model (1.0) puts almost
//! all of them where the sharp measurement likelihood is negligible, so the filter keeps few
//! distinct hypotheses and its trajectory error grows; the 2.0 proposal samples where the
//! measurements say the robot is.
//!
//! Setup: 20 particles, σ_r = 0.02 m, σ_φ = 0.2°, odometry with large noise (about 20 % of the
//! speed, and a turn-rate noise comparable to the turn rate itself), known ids, one lap and a
//! half of a 10 m circle among 20 landmarks. Absolute trajectory error (ATE: RMS over all steps
//! of the position error of [`Estimator::pose`]) is averaged over 10 seeds. Both filters see
//! the same worlds, motions and measurements (the simulator has its own seeded stream).

mod fastslam_sim;

use fastslam_sim::{START, Sim, SimConfig, ring_landmarks, run};
use fleetmap_slam::fastslam::{FastSlam, FastSlamConfig, FastSlamVariant};
use fleetmap_slam::metrics::Rmse;
use fleetmap_slam::{RangeBearingModel, VelocityMotionModel};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const SEEDS: u64 = 10;
const STEPS: usize = 950;
const PARTICLES: usize = 20;

fn sim_config() -> SimConfig {
    SimConfig {
        motion: VelocityMotionModel {
            alpha: [0.04, 0.0, 0.05, 0.0],
            min_control_std: [0.01, 0.01],
            pose_std_per_sqrt_s: [0.01, 0.01, 0.005],
        },
        sensor: RangeBearingModel { range_std_m: 0.02, bearing_std_rad: 0.2f64.to_radians() },
        ..SimConfig::circle()
    }
}

/// ATE [m] of one run.
fn ate(variant: FastSlamVariant, seed: u64) -> f64 {
    let sim_config = sim_config();
    let mut world_rng = ChaCha8Rng::seed_from_u64(1000 + seed);
    let landmarks = ring_landmarks(&mut world_rng, 20, 3.0, 1.0);
    let mut sim = Sim::new(sim_config, landmarks, START, seed);
    let config = FastSlamConfig {
        motion: sim_config.motion,
        sensor: sim_config.sensor,
        initial_pose: START,
        particles: PARTICLES,
        variant,
        sensor_max_range_m: sim_config.max_range_m,
        sensor_fov_rad: 2.0 * sim_config.half_fov_rad,
        ..Default::default()
    };
    let mut filter = FastSlam::new(config, ChaCha8Rng::seed_from_u64(50 + seed)).unwrap();
    let mut rmse = Rmse::default();
    run(&mut filter, &mut sim, STEPS, |_, f, s| {
        rmse.add((fleetmap_slam::Estimator::pose(f).translation() - s.pose.translation()).norm());
    });
    rmse.value().unwrap()
}

#[test]
fn fastslam2_beats_fastslam1_with_an_accurate_sensor() {
    let mut v1 = Vec::new();
    let mut v2 = Vec::new();
    for seed in 0..SEEDS {
        v1.push(ate(FastSlamVariant::V1, seed));
        v2.push(ate(FastSlamVariant::V2, seed));
        eprintln!("seed {seed}: ATE FastSLAM 1.0 {:.3} m, 2.0 {:.3} m", v1[seed as usize], v2[seed as usize]);
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (m1, m2) = (mean(&v1), mean(&v2));
    let wins = v1.iter().zip(&v2).filter(|(a, b)| b < a).count();
    eprintln!("mean ATE: FastSLAM 1.0 {m1:.3} m, 2.0 {m2:.3} m; 2.0 better on {wins}/{SEEDS} seeds");
    assert!(m2 < m1, "FastSLAM 2.0 mean ATE {m2:.3} m is not below FastSLAM 1.0's {m1:.3} m");
    assert!(wins as u64 * 10 >= SEEDS * 7, "FastSLAM 2.0 better on only {wins}/{SEEDS} seeds");
}
