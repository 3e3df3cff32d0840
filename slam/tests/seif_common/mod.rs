//! A tiny seeded simulator for the SEIF tests: a robot driving a circle among landmarks,
//! with motion and measurement noise drawn from the very models the filters assume.
//! (The `slam` crate must not depend on `fleetmap-sim`, so this is local to the tests.)

#![allow(dead_code)] // Each test file uses a different part of it.

use fleetmap_slam::estimator::validate_dt;
use fleetmap_slam::{
    Estimator, LandmarkId, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl,
    VelocityMotionModel, wrap_angle,
};
use nalgebra::{Matrix3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A circle-driving scenario.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub motion: VelocityMotionModel,
    pub sensor: RangeBearingModel,
    pub start: Pose2,
    pub control: VelocityControl,
    pub dt_s: f64,
    pub max_range_m: f64,
    pub landmarks: Vec<(LandmarkId, Vector2<f64>)>,
}

impl Scenario {
    /// A robot on a circle of radius `v/ω = 4 m` around the origin, with `n_landmarks`
    /// scattered in the annulus 2..6 m (positions from `seed`), sensor range 4 m.
    pub fn circle(n_landmarks: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e1f_0000);
        let landmarks = (0..n_landmarks)
            .map(|i| {
                // Evenly spread in angle with jitter, so the robot always sees a few.
                let angle =
                    (i as f64 + rng.random::<f64>() * 0.8) * std::f64::consts::TAU / n_landmarks as f64;
                let radius = 2.0 + 4.0 * rng.random::<f64>();
                (100 + i as LandmarkId, Vector2::new(radius * angle.cos(), radius * angle.sin()))
            })
            .collect();
        Self {
            motion: VelocityMotionModel::default(),
            sensor: RangeBearingModel { range_std_m: 0.05, bearing_std_rad: 0.5f64.to_radians() },
            start: Pose2::new(0.0, -4.0, 0.0),
            control: VelocityControl { v_mps: 0.8, omega_radps: 0.2 },
            dt_s: 0.1,
            max_range_m: 4.0,
            landmarks,
        }
    }
}

/// Ground truth and its noise stream.
pub struct Truth {
    pub pose: Pose2,
    rng: ChaCha8Rng,
}

fn normal(rng: &mut ChaCha8Rng) -> f64 {
    StandardNormal.sample(rng)
}

impl Truth {
    pub fn new(scenario: &Scenario, seed: u64) -> Self {
        Self { pose: scenario.start, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    /// Moves the true robot: the commanded control perturbed by `M(u)`, then additive pose
    /// noise `diag(q²)Δt` — so that the filter's linearized `R = V M Vᵀ + diag(q²)Δt` is right.
    pub fn step(&mut self, scenario: &Scenario, u: &VelocityControl, dt_s: f64) {
        validate_dt(dt_s).unwrap();
        let m = scenario.motion.control_covariance(u);
        let noisy = VelocityControl {
            v_mps: u.v_mps + m[(0, 0)].sqrt() * normal(&mut self.rng),
            omega_radps: u.omega_radps + m[(1, 1)].sqrt() * normal(&mut self.rng),
        };
        let p = scenario.motion.predict(&self.pose, &noisy, dt_s);
        let q = scenario.motion.pose_std_per_sqrt_s;
        let s = dt_s.sqrt();
        self.pose = Pose2::new(
            p.x + q[0] * s * normal(&mut self.rng),
            p.y + q[1] * s * normal(&mut self.rng),
            p.theta + q[2] * s * normal(&mut self.rng),
        );
    }

    /// Noisy range-bearing observations of every landmark within range.
    pub fn observe(&mut self, scenario: &Scenario) -> Vec<Observation> {
        let mut out = Vec::new();
        for &(id, m) in &scenario.landmarks {
            let z = scenario.sensor.predict(&self.pose, &m);
            if z.range_m > scenario.max_range_m {
                continue;
            }
            let range_m = z.range_m + scenario.sensor.range_std_m * normal(&mut self.rng);
            let bearing_rad =
                wrap_angle(z.bearing_rad + scenario.sensor.bearing_std_rad * normal(&mut self.rng));
            out.push(Observation {
                z: RangeBearing { range_m: range_m.max(0.0), bearing_rad },
                id: Some(id),
            });
        }
        out
    }
}

/// Pose error `estimate − truth` with the heading wrapped.
pub fn pose_error(estimate: &Pose2, truth: &Pose2) -> Vector3<f64> {
    Vector3::new(estimate.x - truth.x, estimate.y - truth.y, wrap_angle(estimate.theta - truth.theta))
}

/// Normalized estimation error squared of the robot pose.
pub fn pose_nees(filter: &dyn Estimator, truth: &Pose2) -> f64 {
    let e = pose_error(&filter.pose(), truth);
    let cov: Matrix3<f64> = filter.pose_covariance();
    let info = cov.cholesky().expect("pose covariance must be positive definite").inverse();
    (e.transpose() * info * e)[0]
}

/// Drives one or more filters through the same noisy run, calling `each_step` after every
/// update with the step index and the truth.
pub fn run(
    scenario: &Scenario,
    seed: u64,
    steps: usize,
    filters: &mut [&mut dyn Estimator],
    mut each_step: impl FnMut(usize, &Truth, &mut [&mut dyn Estimator]),
) {
    let mut truth = Truth::new(scenario, seed);
    for step in 0..steps {
        truth.step(scenario, &scenario.control, scenario.dt_s);
        let observations = truth.observe(scenario);
        for f in filters.iter_mut() {
            f.predict(&scenario.control, scenario.dt_s).unwrap();
            f.update(&observations).unwrap();
        }
        each_step(step, &truth, filters);
    }
}

/// Exact two-sided 95 % χ² quantiles for 3 dof (2.5 % and 97.5 %).
pub const CHI2_3DOF_95: (f64, f64) = (0.215_795, 9.348_404);

/// Two-sided 95 % χ² quantiles `(2.5 %, 97.5 %)` for `dof` degrees of freedom by the
/// Wilson–Hilferty approximation (relative error < 1 % for dof ≥ 30; use [`CHI2_3DOF_95`] for 3).
pub fn chi2_band_95(dof: f64) -> (f64, f64) {
    let z = 1.959_963_984_540_054;
    let a = 2.0 / (9.0 * dof);
    let q = |z: f64| dof * (1.0 - a + z * a.sqrt()).powi(3);
    (q(-z), q(z))
}
