//! The proposal of one particle: Grisetti, Stachniss, Burgard 2007, "Improved techniques for
//! grid mapping with Rao-Blackwellized particle filters" (IEEE T-RO 23(1)), §IV, Table I
//! steps 3–6, with the motion-prior fallback of step 7.
//!
//! With `x' = g(u, x_{t−1})` the odometry prediction and `m` the particle's own map:
//! 1. `x̂ = argmax_x p(z | m, x)` by [`match_scan`] in its window around `x'`.
//! 2. If the match succeeds, the K poses `x_j` of the lattice `x̂ + (i·r, j·r, k·δθ)`,
//!    `i, j, k ∈ {−1, 0, 1}` (K = 27; `r` the cell side and `δθ` the matcher's rotation step,
//!    so the lattice is the matcher's own, one step either side of its optimum: Grisetti's
//!    interval `{x_j | |x_j − x̂| < Δ}`; each step is shrunk to the motion prior's std on its
//!    axis where that is smaller, so that a precise odometry is not overridden by the
//!    lattice's spacing), are scored
//!    `τ_j = p(z | m, x_j) · p(x_j | x_{t−1}, u)` (likelihood field × linearized motion
//!    density), and the proposal is the Gaussian fitted to them (eqs. 13–14):
//!    `μ = (1/η) Σ x_j τ_j`, `Σ = (1/η) Σ τ_j (x_j − μ)(x_j − μ)ᵀ`, `η = Σ τ_j`. The new pose
//!    is drawn from `N(μ, Σ + Σ_q)` and the weight is multiplied by `η · ΔV` (eq. 18, with the
//!    lattice cell volume `ΔV = r² δθ` turning the sum into the quadrature of
//!    `∫ p(z | m, x) p(x | x_{t−1}, u) dx`, so that it is comparable with the fallback's
//!    weight below). `Σ_q = diag(r², r², δθ²) / 12` is the variance of a uniform distribution
//!    over one lattice cell: hundreds of independent beams often put all of τ on one lattice
//!    pose, and the lattice cannot resolve anything finer than its cell.
//! 3. If the match fails (the scan does not overlap the map well enough, e.g. while entering
//!    unexplored space), the pose is drawn from the motion model and the weight multiplied by
//!    `p(z | m, x)` (eq. 8, the standard SIR update); `p(z | m, x)` is an unbiased one-sample
//!    estimate of the same integral.

use super::GridSlamError;
use super::odometry::{PoseGaussian, sample_odometry_motion, sample_pose_gaussian};
use crate::geometry::{Pose2, wrap_angle};
use crate::grid::{
    CellRect, LikelihoodField, LikelihoodFieldModel, NearestObstacleSearch, OccupancyGrid, Scan,
    scan_log_likelihood,
};
use crate::motion::{OdometryControl, OdometryMotionModel};
use crate::scanmatch::{ScanMatchConfig, ScanMatchError, match_scan};
use nalgebra::{Matrix3, Vector3};
use rand::Rng;

/// Models shared by every particle's proposal.
pub(crate) struct ProposalModels<'a> {
    pub motion: &'a OdometryMotionModel,
    pub scan_match: &'a ScanMatchConfig,
    pub likelihood: &'a LikelihoodFieldModel,
    pub likelihood_max_distance_m: f64,
    pub improved: bool,
}

/// The drawn pose and the log of the weight factor.
pub(crate) struct Proposal {
    pub world_from_robot: Pose2,
    pub log_weight_increment: f64,
    pub matched: bool,
}

/// `ln Σ exp(ℓ_j)` without overflow.
pub(crate) fn log_sum_exp(values: &[f64]) -> f64 {
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    max + values.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
}

/// Draws the particle's new pose (module docs).
pub(crate) fn propose(
    models: &ProposalModels<'_>,
    map: &OccupancyGrid,
    scan: &Scan,
    robot_from_sensor: &Pose2,
    previous: &Pose2,
    control: &OdometryControl,
    rng: &mut impl Rng,
) -> Result<Proposal, GridSlamError> {
    let occupied = models.scan_match.occupied_log_odds;
    if models.improved {
        let predicted = models.motion.predict(previous, control);
        match match_scan(map, scan, &predicted.compose(robot_from_sensor), models.scan_match) {
            Ok(m) => {
                let matched = m.world_from_sensor.compose(&robot_from_sensor.inverse());
                let r = map.resolution_m();
                let motion_covariance = models.motion.process_covariance(previous, control);
                let steps = Vector3::new(r, r, m.angular_step_rad)
                    .zip_map(&motion_covariance.diagonal(), |step, var| step.min(var.sqrt()));
                let motion = PoseGaussian::new(models.motion.predict(previous, control), &motion_covariance)
                    .ok_or(GridSlamError::DegenerateMotionNoise)?;
                // One field for all K poses: the end points of every lattice pose lie within two
                // cells of those at x̂ (one cell of translation, one of rotation at the farthest
                // point), so the region is the end points' box grown by two cells.
                let points: Vec<_> = scan
                    .hit_points_in_sensor()
                    .iter()
                    .map(|p| map.cell_of(&m.world_from_sensor.transform_point(p)))
                    .collect::<Result<_, _>>()?;
                let region = CellRect::bounding(points).expect("a match has end points").expanded(2);
                let field =
                    LikelihoodField::compute(map, region, models.likelihood_max_distance_m, occupied)?;
                let mut lattice = Vec::with_capacity(27);
                let mut log_tau = Vec::with_capacity(27);
                for i in -1..=1 {
                    for j in -1..=1 {
                        for k in -1..=1 {
                            let x = Pose2::new(
                                matched.x + f64::from(i) * steps[0],
                                matched.y + f64::from(j) * steps[1],
                                matched.theta + f64::from(k) * steps[2],
                            );
                            let z = scan_log_likelihood(
                                &field,
                                &x.compose(robot_from_sensor),
                                scan,
                                models.likelihood,
                            )?;
                            log_tau.push(z + motion.log_density(&x));
                            lattice.push(x);
                        }
                    }
                }
                let log_eta = log_sum_exp(&log_tau);
                if log_eta.is_finite() {
                    let weights: Vec<f64> = log_tau.iter().map(|l| (l - log_eta).exp()).collect();
                    let offset = |x: &Pose2| {
                        Vector3::new(x.x - matched.x, x.y - matched.y, wrap_angle(x.theta - matched.theta))
                    };
                    let mean_offset: Vector3<f64> =
                        lattice.iter().zip(&weights).map(|(x, w)| offset(x) * *w).sum();
                    let mut covariance: Matrix3<f64> = lattice
                        .iter()
                        .zip(&weights)
                        .map(|(x, w)| {
                            let d = offset(x) - mean_offset;
                            d * d.transpose() * *w
                        })
                        .sum();
                    covariance += Matrix3::from_diagonal(&steps.component_mul(&steps)) / 12.0;
                    let mean = Pose2::new(
                        matched.x + mean_offset[0],
                        matched.y + mean_offset[1],
                        matched.theta + mean_offset[2],
                    );
                    let pose = sample_pose_gaussian(&mean, &covariance, rng)
                        .expect("Σ + Σ_q is positive definite: Σ_q is");
                    let cell_volume = steps.iter().product::<f64>();
                    return Ok(Proposal {
                        world_from_robot: pose,
                        log_weight_increment: log_eta + cell_volume.ln(),
                        matched: true,
                    });
                }
                // Every τ_j underflowed: the match lies where the motion model says the robot
                // cannot be. Fall back to the motion prior.
            }
            Err(ScanMatchError::NoMatch { .. } | ScanMatchError::TooFewPoints { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    let pose = sample_odometry_motion(models.motion, previous, control, rng);
    let search = NearestObstacleSearch::new(map, models.likelihood_max_distance_m, occupied)?;
    let log_likelihood =
        scan_log_likelihood(&search, &pose.compose(robot_from_sensor), scan, models.likelihood)?;
    Ok(Proposal { world_from_robot: pose, log_weight_increment: log_likelihood, matched: false })
}
