//! Statistical consistency of the robot pose estimate of FastSLAM (NEES, Bar-Shalom, Li,
//! Kirubarajan, *Estimation with Applications to Tracking and Navigation*, §5.4), over seeded
//! Monte Carlo runs whose noise is drawn from the filter's own models.
//!
//! What can honestly be claimed, and is tested here:
//! - **Motion alone is exactly consistent.** With no landmark in view the particle cloud is a
//!   sample of the motion model (FastSLAM 1.0) or of its Gaussian linearization (2.0), and the
//!   run-averaged pose NEES lies in the two-sided 95 % band `χ²_{3R}(0.025, 0.975) / R` at
//!   ≥ 90 % of the checked steps.
//! - **SLAM is nearly consistent over a short horizon with many particles.** With M = 1000
//!   particles, while the robot explores the first 15 s of its loop, the run-averaged NEES
//!   stays above the band's lower bound and below twice its upper bound at every checked step,
//!   i.e. the error's spread is underestimated by at most a factor √2. Measured: 3.4 at the
//!   first checkpoint (inside the band), rising to about 5–6 (band upper bound 4.17): slightly
//!   optimistic, and increasingly so with time.
//! - **It is not consistent in general.** With few particles (M = 30) the same criterion fails:
//!   every resampling discards hypotheses, the particles soon descend from few ancestors, and
//!   the spread of the cloud then underestimates the true error — the known degeneracy of
//!   FastSLAM, which worsens with time and improves with M (Bailey, Nieto, Nebot, "Consistency
//!   of the FastSLAM algorithm", ICRA 2006). This case is asserted too, to show that the
//!   criterion above can fail.

mod fastslam_sim;

use fastslam_sim::{START, Sim, SimConfig, ring_landmarks, run};
use fleetmap_slam::fastslam::{FastSlam, FastSlamConfig, FastSlamVariant};
use fleetmap_slam::metrics::{nees_band_95, pose_nees};
use fleetmap_slam::{Estimator, Pose2};
use nalgebra::Vector2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const RUNS: u64 = 20;

/// Run-averaged pose NEES at every `every`-th of `steps` steps.
fn average_nees(
    variant: FastSlamVariant,
    particles: usize,
    steps: usize,
    every: usize,
    landmarks: impl Fn(&mut ChaCha8Rng) -> Vec<Vector2<f64>>,
) -> Vec<f64> {
    let mut sums = vec![0.0; steps / every];
    for seed in 0..RUNS {
        let sim_config = SimConfig::circle();
        let mut world_rng = ChaCha8Rng::seed_from_u64(2000 + seed);
        let mut sim = Sim::new(sim_config, landmarks(&mut world_rng), START, seed);
        let config = FastSlamConfig {
            motion: sim_config.motion,
            sensor: sim_config.sensor,
            initial_pose: START,
            particles,
            variant,
            sensor_max_range_m: sim_config.max_range_m,
            sensor_fov_rad: 2.0 * sim_config.half_fov_rad,
            ..Default::default()
        };
        let mut filter = FastSlam::new(config, ChaCha8Rng::seed_from_u64(300 + seed)).unwrap();
        run(&mut filter, &mut sim, steps, |step, f, s| {
            if (step + 1) % every == 0 {
                let nees = pose_nees(&f.pose(), &f.pose_covariance(), &s.pose)
                    .expect("the particle covariance must be positive definite");
                sums[(step + 1) / every - 1] += nees;
            }
        });
    }
    sums.iter().map(|s| s / RUNS as f64).collect()
}

fn report(what: &str, nees: &[f64], every: usize) {
    let (lo, hi) = nees_band_95(3, RUNS as usize);
    let list: Vec<String> =
        nees.iter().enumerate().map(|(k, n)| format!("{}:{n:.2}", (k + 1) * every)).collect();
    eprintln!("{what}: band [{lo:.2}, {hi:.2}], step:NEES {}", list.join(" "));
}

#[test]
fn fastslam_dead_reckoning_cloud_is_consistent() {
    let (lo, hi) = nees_band_95(3, RUNS as usize);
    for variant in [FastSlamVariant::V1, FastSlamVariant::V2] {
        let nees = average_nees(variant, 200, 300, 10, |_| Vec::new());
        report(&format!("{variant:?} dead reckoning, M = 200"), &nees, 10);
        let inside = nees.iter().filter(|n| (lo..=hi).contains(*n)).count();
        assert!(
            inside * 10 >= nees.len() * 9,
            "{variant:?}: only {inside}/{} checkpoints in [{lo:.2}, {hi:.2}]",
            nees.len()
        );
    }
}

/// The short-horizon criterion: every checkpoint in `[lo, 2·hi]`.
fn short_horizon_ok(nees: &[f64]) -> bool {
    let (lo, hi) = nees_band_95(3, RUNS as usize);
    nees.iter().all(|n| (lo..=2.0 * hi).contains(n))
}

#[test]
fn fastslam_short_horizon_slam_is_consistent_with_many_particles() {
    let world = |rng: &mut ChaCha8Rng| ring_landmarks(rng, 20, 3.0, 1.0);
    let many = average_nees(FastSlamVariant::V2, 1000, 150, 15, world);
    report("FastSLAM 2.0, M = 1000", &many, 15);
    assert!(short_horizon_ok(&many), "M = 1000 is not consistent over the first 150 steps: {many:?}");
    // The criterion has power: with 30 particles the degeneracy shows within the same horizon.
    let few = average_nees(FastSlamVariant::V2, 30, 150, 15, world);
    report("FastSLAM 2.0, M = 30", &few, 15);
    assert!(!short_horizon_ok(&few), "M = 30 unexpectedly passes the consistency criterion: {few:?}");
}

#[test]
fn fastslam_pose_estimate_is_the_weighted_circular_mean() {
    // Two particles on either side of the ±π seam: the mean heading is π, not 0.
    let config = FastSlamConfig {
        particles: 2,
        initial_pose: Pose2::new(0.0, 0.0, std::f64::consts::PI),
        initial_pose_cov: nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(0.0, 0.0, 0.01)),
        ..Default::default()
    };
    let f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(1)).unwrap();
    let (a, b) = (f.particle_pose(0).unwrap(), f.particle_pose(1).unwrap());
    let s = 0.5 * (a.theta.sin() + b.theta.sin());
    let c = 0.5 * (a.theta.cos() + b.theta.cos());
    assert!((f.pose().theta - s.atan2(c)).abs() < 1e-12);
    assert!(f.pose().theta.cos() < -0.9, "mean heading {} should be near ±π", f.pose().theta);
    let d = fleetmap_slam::wrap_angle(a.theta - f.pose().theta);
    let e = fleetmap_slam::wrap_angle(b.theta - f.pose().theta);
    assert!((f.pose_covariance()[(2, 2)] - 0.5 * (d * d + e * e)).abs() < 1e-12);
}
