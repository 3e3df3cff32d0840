//! The proposal of one particle: Grisetti, Stachniss, Burgard 2007, "Improved techniques for
//! grid mapping with Rao-Blackwellized particle filters" (IEEE T-RO 23(1)), §IV, Table I
//! steps 3–6, with the motion-prior fallback of step 7.
//!
//! With `x' = g(u, x_{t−1})` the odometry prediction and `m` the particle's own map:
//! 1. `x̂ = argmax_x p(z | m, x) · p(x | x_{t−1}, u)` by [`match_scan_with_prior`] in its
//!    window around `x'`, with the motion model's Gaussian at `x'` as the prior
//!    (`GridSlamConfig::match_with_motion_prior`; without it, `argmax_x p(z | m, x)`).
//!    Grisetti's proposal is concentrated at the mode of the product; the likelihood alone is
//!    nearly flat along walls and corridors, where the lattice optimum of the likelihood alone
//!    lands wherever whole-cell shifts happen to line the end points up with the map's cells
//!    (on the Intel log, up to the window's edge half a metre away).
//! 2. If the match succeeds, the K poses `x_j` of the lattice `x̂ + (i·r, j·r, k·δθ)`,
//!    `i, j, k ∈ {−1, 0, 1}` (K = 27; `r` the cell side and `δθ` the matcher's rotation step,
//!    so the lattice is the matcher's own, one step either side of its optimum: Grisetti's
//!    interval `{x_j | |x_j − x̂| < Δ}`; each step is shrunk to the motion prior's std on its
//!    axis where that is smaller, so that a precise odometry is not overridden by the
//!    lattice's spacing), are scored
//!    `τ_j = p(z | m, x_j) · p(x_j | x_{t−1}, u)` (likelihood field × linearized motion
//!    density), and the proposal is the Gaussian fitted to them (eqs. 13–14):
//!    `μ = (1/η) Σ x_j τ_j`, `Σ = (1/η) Σ τ_j (x_j − μ)(x_j − μ)ᵀ`, `η = Σ τ_j`. The new pose
//!    is drawn from `N(μ, Σ + Σ_c)` and the weight is multiplied by `η · ΔV` (eq. 18, with the
//!    lattice cell volume `ΔV = r² δθ` turning the sum into the quadrature of
//!    `∫ p(z | m, x) p(x | x_{t−1}, u) dx`, so that it is comparable with the fallback's
//!    weight below). `Σ_c` is the matcher's within-cell covariance at its refined pose
//!    (`scanmatch` module docs, step 4: the least-squares covariance of the sub-cell
//!    refinement): hundreds of independent beams often put all of τ on one lattice pose, and
//!    the lattice cannot resolve anything finer than its cell, while the refinement can.
//!    (A uniform distribution over one lattice cell, `diag(r², r², δθ²) / 12`, was used
//!    before: 1.4 cm of fresh noise per axis and update at 5 cm, written into the map at
//!    every step — a random walk that dominated the Intel log's error; see
//!    `docs/BENCHMARKS.md`.)
//! 3. If the match fails (the scan does not overlap the map well enough, e.g. while entering
//!    unexplored space), the pose is drawn from the motion model and the weight multiplied by
//!    `p(z | m, x)` (eq. 8, the standard SIR update); `p(z | m, x)` is an unbiased one-sample
//!    estimate of the same integral.

use super::GridSlamError;
use super::odometry::{PoseGaussian, sample_odometry_motion, sample_pose_gaussian};
use crate::alignment::se2::compose_jacobians;
use crate::geometry::{Pose2, wrap_angle};
use crate::grid::distance::{distance_m, squared_distances_int};
use crate::grid::{
    CellIndex, CellRect, GridError, LikelihoodFieldModel, NearestObstacleSearch, ObstacleDistance,
    OccupancyGrid, Scan,
};
use crate::motion::{OdometryControl, OdometryMotionModel};
#[cfg(doc)]
use crate::scanmatch::match_scan_with_prior;
use crate::scanmatch::{
    MatchOptions, ScanMatchConfig, ScanMatchError, floor_coord, match_points, prior_information,
};
use nalgebra::{Matrix3, Vector2, Vector3};
use rand::Rng;

/// Models shared by every particle's proposal.
pub(crate) struct ProposalModels<'a> {
    pub motion: &'a OdometryMotionModel,
    pub scan_match: &'a ScanMatchConfig,
    pub likelihood: &'a LikelihoodFieldModel,
    pub likelihood_max_distance_m: f64,
    pub improved: bool,
    /// `(k, min linear [m], min angular [rad])` of `GridSlamConfig::match_window_sigmas`.
    pub window: Option<(f64, f64, f64)>,
    /// `GridSlamConfig::match_with_motion_prior`.
    pub match_prior: bool,
}

/// `J = ∂(robot ⊕ robot_from_sensor)/∂robot` ([`compose_jacobians`]): the identity but for the
/// lever arm's `∂(x_s, y_s)/∂θ`.
fn sensor_jacobian(world_from_robot: &Pose2, robot_from_sensor: &Pose2) -> Matrix3<f64> {
    compose_jacobians(world_from_robot, robot_from_sensor).0
}

/// The robot pose's covariance from the sensor pose's: the inverse of [`sensor_covariance`]'s
/// map, `J⁻¹ Σ J⁻ᵀ`.
fn robot_covariance(
    world_from_robot: &Pose2,
    robot_from_sensor: &Pose2,
    sensor_covariance: &Matrix3<f64>,
) -> Matrix3<f64> {
    let inverse = sensor_jacobian(world_from_robot, robot_from_sensor)
        .try_inverse()
        .expect("J is unit upper triangular, so invertible");
    let covariance = inverse * sensor_covariance * inverse.transpose();
    (covariance + covariance.transpose()) * 0.5
}

/// The covariance of the sensor pose `robot ⊕ robot_from_sensor` given the robot pose's
/// covariance: `J Σ Jᵀ`.
pub(crate) fn sensor_covariance(
    world_from_robot: &Pose2,
    robot_from_sensor: &Pose2,
    robot_covariance: &Matrix3<f64>,
) -> Matrix3<f64> {
    let jacobian = sensor_jacobian(world_from_robot, robot_from_sensor);
    let covariance = jacobian * robot_covariance * jacobian.transpose();
    (covariance + covariance.transpose()) * 0.5
}

/// The matcher's configuration for one particle: the window scaled to the motion noise
/// (`GridSlamConfig::match_window_sigmas`), and the branch-and-bound depth cut so that three
/// or four top-level nodes per axis cover the window. One level fewer than the smallest depth
/// that covers it in two: the top level then has about twice the nodes, but every level is a
/// pass over the whole lookup table, and the fewer passes cost less (session 17 in
/// docs/BENCHMARKS.md).
fn scaled_window(
    models: &ProposalModels<'_>,
    motion_covariance: &Matrix3<f64>,
    resolution_m: f64,
) -> ScanMatchConfig {
    let mut config = *models.scan_match;
    if let Some((k, min_linear, min_angular)) = models.window {
        let linear_std = motion_covariance[(0, 0)].max(motion_covariance[(1, 1)]).sqrt();
        let angular_std = motion_covariance[(2, 2)].sqrt();
        config.linear_window_m = (k * linear_std).max(min_linear).min(config.linear_window_m);
        config.angular_window_rad = (k * angular_std).max(min_angular).min(config.angular_window_rad);
        let window_cells = (config.linear_window_m / resolution_m).ceil() as u32;
        // 2^depth = the largest power of two ≤ W (0 for W = 0), so 2^depth > W / 2: the nodes
        // from −W in steps of 2^depth reach +W in three or four.
        let depth = (u32::BITS - window_cells.leading_zeros()).saturating_sub(1);
        config.branch_depth = config.branch_depth.min(depth);
    }
    config
}

/// `ln Σ exp(ℓ_j)` without overflow.
pub(crate) fn log_sum_exp(values: &[f64]) -> f64 {
    let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    max + values.iter().map(|v| (v - max).exp()).sum::<f64>().ln()
}

/// `ln p(z_k | x, m)` of a hit by the squared distance [cells²] to its nearest obstacle, as
/// stored in a transform capped at `likelihood_max_distance_m`: the same values
/// [`crate::grid::scan_log_likelihood`] computes from a [`crate::grid::LikelihoodField`], one `ln` per
/// distinct distance instead of one per beam.
struct BeamLikelihoodTable {
    /// By whole cells² below the cap.
    by_squared_cells: Vec<f64>,
    /// The cap as stored (f32), and its value.
    cap_f32: f32,
    at_cap: f64,
    /// Beyond the field (a point outside its region).
    beyond: f64,
}

impl BeamLikelihoodTable {
    fn new(model: &LikelihoodFieldModel, max_distance_m: f64, resolution_m: f64, range_max_m: f64) -> Self {
        let cells = max_distance_m / resolution_m;
        let cap_sq = cells * cells;
        let at = |d2: f64| model.beam_log_likelihood(f64::from(distance_m(d2, resolution_m)), range_max_m);
        let cap_f32 = cap_sq as f32;
        Self {
            by_squared_cells: (0..=cap_sq as usize).map(|k| at(k as f64)).collect(),
            cap_f32,
            at_cap: at(f64::from(cap_f32)),
            beyond: model.beam_log_likelihood(max_distance_m, range_max_m),
        }
    }

    /// The beam's log-likelihood from a squared distance of a transform capped at this
    /// table's cap or higher.
    #[inline]
    fn at(&self, squared_cells: f32) -> f64 {
        let d2 = squared_cells.min(self.cap_f32);
        if d2 == self.cap_f32 { self.at_cap } else { self.by_squared_cells[d2 as usize] }
    }
}

/// The deterministic part of a particle's proposal: the Gaussian to draw from and the weight
/// factor, or the motion prior. It depends only on the particle's pose and map, so particles
/// that resampling copied from one another (same pose, same tiles) share one.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Plan {
    /// Draw from `N(mean, covariance)` and add `log_weight_increment`.
    Gaussian { mean: Pose2, covariance: Matrix3<f64>, log_weight_increment: f64 },
    /// Draw from the motion model and weight by `p(z | m, x)` at the drawn pose.
    MotionPrior,
}

/// Draws the pose of a [`Plan`]: from its Gaussian, with the plan's weight factor, or from
/// the motion model, whose weight factor [`motion_prior_log_likelihood`] computes at the drawn
/// pose (`None` here). The random draw is separate from the weighting so that a filter can draw
/// every particle in a fixed order and weigh them in parallel.
pub(crate) fn draw(
    plan: &Plan,
    models: &ProposalModels<'_>,
    previous: &Pose2,
    control: &OdometryControl,
    rng: &mut impl Rng,
) -> (Pose2, Option<f64>) {
    match plan {
        Plan::Gaussian { mean, covariance, log_weight_increment } => {
            let pose =
                sample_pose_gaussian(mean, covariance, rng).expect("Σ + Σ_c is positive definite: Σ_c is");
            (pose, Some(*log_weight_increment))
        }
        Plan::MotionPrior => (sample_odometry_motion(models.motion, previous, control, rng), None),
    }
}

/// The weight factor of a pose drawn from the motion prior: `p(z | m, x)` over `points`, the
/// same hits the matched proposals' weights use (module docs, step 3).
pub(crate) fn motion_prior_log_likelihood(
    models: &ProposalModels<'_>,
    map: &OccupancyGrid,
    scan: &Scan,
    points: &[Vector2<f64>],
    robot_from_sensor: &Pose2,
    pose: &Pose2,
) -> Result<f64, GridSlamError> {
    let occupied = models.scan_match.occupied_log_odds;
    let search = NearestObstacleSearch::new(map, models.likelihood_max_distance_m, occupied)?;
    let sensor = pose.compose(robot_from_sensor);
    if !sensor.is_finite() {
        return Err(GridError::OutOfBounds { what: "world_from_sensor", x_m: sensor.x, y_m: sensor.y }.into());
    }
    Ok(points
        .iter()
        .map(|p| {
            let distance = search.distance_to_obstacle_m(&sensor.transform_point(p));
            models.likelihood.beam_log_likelihood(distance, scan.range_max_m)
        })
        .sum())
}

/// The [`Plan`] of a particle at `previous` with map `map`. `points` are the scan's hits in the
/// sensor frame ([`Scan::hit_points_in_sensor`]); the scan and the models are already validated.
pub(crate) fn plan(
    models: &ProposalModels<'_>,
    map: &OccupancyGrid,
    scan: &Scan,
    points: &[Vector2<f64>],
    robot_from_sensor: &Pose2,
    previous: &Pose2,
    control: &OdometryControl,
) -> Result<Plan, GridSlamError> {
    let occupied = models.scan_match.occupied_log_odds;
    if models.improved {
        let predicted = models.motion.predict(previous, control);
        let motion_covariance = models.motion.process_covariance(previous, control);
        let r = map.resolution_m();
        let scan_match = scaled_window(models, &motion_covariance, r);
        let sensor_prior_information = if models.match_prior {
            Some(prior_information(&sensor_covariance(&predicted, robot_from_sensor, &motion_covariance))?)
        } else {
            None
        };
        match match_points(
            map,
            points,
            &predicted.compose(robot_from_sensor),
            sensor_prior_information.as_ref(),
            &scan_match,
            MatchOptions {
                distance_cap_m: models.likelihood_max_distance_m,
                with_covariance: false,
                free_penalty: None,
                max_lattice_poses: crate::scanmatch::MAX_LATTICE_POSES,
            },
        ) {
            Ok((m, pyramid)) => {
                let matched = m.world_from_sensor.compose(&robot_from_sensor.inverse());
                let steps = Vector3::new(r, r, m.angular_step_rad)
                    .zip_map(&motion_covariance.diagonal(), |step, var| step.min(var.sqrt()));
                let motion = PoseGaussian::new(models.motion.predict(previous, control), &motion_covariance)
                    .ok_or(GridSlamError::DegenerateMotionNoise)?;
                // One field for all K poses: the end points of every lattice pose lie within two
                // cells of those at x̂ (one cell of translation, one of rotation at the farthest
                // point), so the region is the end points' box grown by two cells. The matcher's
                // table already holds the squared distances over a larger rect, exact up to the
                // likelihood field's cap: read them there.
                let (ms, mc) = m.world_from_sensor.theta.sin_cos();
                let (mut lo, mut hi) =
                    (CellIndex::new(i32::MAX, i32::MAX), CellIndex::new(i32::MIN, i32::MIN));
                for p in points {
                    let w = Vector2::new(
                        m.world_from_sensor.x + mc * p.x - ms * p.y,
                        m.world_from_sensor.y + ms * p.x + mc * p.y,
                    );
                    let c = map.cell_of(&w)?;
                    lo = CellIndex::new(lo.x.min(c.x), lo.y.min(c.y));
                    hi = CellIndex::new(hi.x.max(c.x), hi.y.max(c.y));
                }
                let region = CellRect::spanning(lo, hi).expanded(2);
                let shared = pyramid.squared_cells();
                let own;
                let field = if shared.raster.rect().contains(region.min)
                    && shared.raster.rect().contains(region.max)
                {
                    shared
                } else {
                    own = squared_distances_int(map, region, models.likelihood_max_distance_m, occupied)?;
                    &own
                };
                let table = BeamLikelihoodTable::new(
                    models.likelihood,
                    models.likelihood_max_distance_m,
                    r,
                    scan.range_max_m,
                );
                let field_rect = field.raster.rect();
                let field_values = field.raster.values();
                // The stored values are 0..=unreached: one table read per beam where that is
                // small (always, for caps of a few cells).
                let by_value: Vec<f64> = if field.unreached <= 1 << 12 {
                    (0..=field.unreached).map(|v| table.at(field.value(v))).collect()
                } else {
                    Vec::new()
                };
                let beam = |x: f64, y: f64| -> f64 {
                    match (floor_coord(x / r), floor_coord(y / r)) {
                        (Some(cx), Some(cy)) if region.contains(CellIndex::new(cx, cy)) => {
                            let i = (cy - field_rect.min.y) as usize * field_rect.width()
                                + (cx - field_rect.min.x) as usize;
                            let v = field_values[i];
                            by_value.get(v as usize).copied().unwrap_or_else(|| table.at(field.value(v)))
                        }
                        _ => table.beyond,
                    }
                };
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
                            let sensor = x.compose(robot_from_sensor);
                            if !sensor.is_finite() {
                                return Err(GridError::OutOfBounds {
                                    what: "world_from_sensor",
                                    x_m: sensor.x,
                                    y_m: sensor.y,
                                }
                                .into());
                            }
                            let (s, c) = sensor.theta.sin_cos();
                            let z: f64 = points
                                .iter()
                                .map(|p| beam(sensor.x + c * p.x - s * p.y, sensor.y + s * p.x + c * p.y))
                                .sum();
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
                    covariance += robot_covariance(&matched, robot_from_sensor, &m.covariance);
                    let mean = Pose2::new(
                        matched.x + mean_offset[0],
                        matched.y + mean_offset[1],
                        matched.theta + mean_offset[2],
                    );
                    let cell_volume = steps.iter().product::<f64>();
                    return Ok(Plan::Gaussian {
                        mean,
                        covariance,
                        log_weight_increment: log_eta + cell_volume.ln(),
                    });
                }
                // Every τ_j underflowed: the match lies where the motion model says the robot
                // cannot be. Fall back to the motion prior.
            }
            Err(ScanMatchError::NoMatch { .. } | ScanMatchError::TooFewPoints { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    Ok(Plan::MotionPrior)
}
