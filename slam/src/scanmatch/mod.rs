//! Scan matching against an occupancy grid: a globally optimal correlative search in a window
//! around a prior pose, refined to sub-cell precision by Gauss–Newton, with a covariance.
//!
//! Used as improved odometry (Grisetti et al.'s grid RBPF: "Use scan-matching to compute highly
//! accurate odometry measurements from consecutive range scans", CSE-571 notes,
//! `../shared/seeds/003_*.txt`) and to sharpen a particle's proposal.
//!
//! # Steps of [`match_scan`]
//! 1. **Lookup table** (`lookup.rs`): Olson's smoothed table, `exp(−d²/2σ²)` of the distance
//!    from each cell to the nearest occupied cell (`σ` = [`ScanMatchConfig::kernel_sigma_m`]),
//!    over the region the scan can reach from any pose in the window, and its max-pooled
//!    levels.
//! 2. **Correlative search** (`correlative.rs`): every pose of the lattice
//!    `(x_p + i·r, y_p + j·r, θ_p + k·δθ)`, `|i|, |j| ≤ ⌈w / r⌉`, `|k| ≤ ⌈α / δθ⌉`, is scored by
//!    the sum of table values at its end points; branch and bound over the pooled levels
//!    returns the lattice optimum while scoring only a small part of the lattice. `r` is the
//!    grid resolution, `w` = [`ScanMatchConfig::linear_window_m`], `α` =
//!    [`ScanMatchConfig::angular_window_rad`], and `δθ` the angle that moves the farthest end
//!    point by one cell, `δθ = arccos(1 − r² / 2 d_max²)` (Hess et al. 2016), unless set. A
//!    lattice optimum whose mean table value is at most [`ScanMatchConfig::min_score`] is no
//!    match.
//! 3. **Refinement** (`refine.rs`): Gauss–Newton on `Σ (1 − S(q_k))²`, `S` the bicubic
//!    interpolation of the table, within one lattice step of the correlative optimum.
//! 4. **Covariance**: the sum of two parts, one per scale.
//!    - *Across the lattice*, Olson's estimate: the covariance of the distribution
//!      `p ∝ exp(Σ_k ln S)` over the lattice poses around the optimum (the table's logarithm,
//!      `−d²/2σ²`, is the per-point log-likelihood). It captures ambiguity at the scale of the
//!      window: along a corridor the scores barely change from cell to cell and the
//!      distribution spreads over the window.
//!    - *Within a lattice cell*, the least-squares estimate at the refined pose,
//!      `(JᵀJ / σ̂² + Λ_w)⁻¹` with `σ̂² = Σ r_k² / (n − 3)` the residual variance (the standard
//!      covariance of a nonlinear least-squares fit; Seber & Wild, "Nonlinear Regression",
//!      ch. 2) and `Λ_w = diag(3/w², 3/w², 3/α²)`, the information of a uniform distribution
//!      over the window, which only keeps the inverse finite in a direction nothing constrains.
//!      Where the lattice distribution collapses onto one pose (hundreds of beams taken as
//!      independent make it very peaked wherever the scan constrains the pose), this part is
//!      what remains.
//!
//!    Neither part alone is enough. The Hessian measures the cost's curvature at the
//!    optimum, which along a wall includes the wall's cell-sized raster steps: alone, it
//!    reports millimetres along a featureless corridor. The lattice distribution cannot
//!    resolve anything below its spacing.
//!
//! Poses are `world_from_sensor`: compose with `robot_from_sensor` for the robot.

mod bicubic;
mod correlative;
pub(crate) mod lookup;
mod refine;

use crate::geometry::Pose2;
use crate::grid::{CellIndex, CellRect, GridError, OccupancyGrid, Scan};
use nalgebra::{Matrix3, Vector2, Vector3};
use thiserror::Error;

/// Most lattice poses a search may span (2²², 16 MiB of scores for the covariance; the
/// default window is 27,000 poses at 5 cm and 8 m range).
pub const MAX_LATTICE_POSES: usize = 1 << 22;

/// Search window, table and refinement settings of [`match_scan`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScanMatchConfig {
    /// Half-width of the translation window along world x and y \[m\]. Default 0.5: several
    /// times the odometry error over one 10 Hz step, so that slip and bumps stay inside.
    pub linear_window_m: f64,
    /// Half-width of the rotation window \[rad\]. Default 10°.
    pub angular_window_rad: f64,
    /// Rotation step \[rad\]; `None` (default) for the angle that moves the farthest end point
    /// by one cell, the coarsest step that still lets every point reach every cell.
    pub angular_step_rad: Option<f64>,
    /// Pooled levels above the table: the coarsest search nodes are `2^depth` cells wide.
    /// Default 4 (16 cells, 0.8 m at 5 cm: a 0.5 m window is 2 × 2 nodes per rotation).
    pub branch_depth: u32,
    /// Std of the table's Gaussian kernel \[m\]. Default 0.05 (one cell at the default
    /// resolution): wide enough for a smooth interpolated surface and a convergence basin of a
    /// lattice step, narrow enough that walls 2–3 cells apart stay separate. Keep it at least
    /// about the grid resolution.
    pub kernel_sigma_m: f64,
    /// Cells with log-odds above this count as occupied. Default 0 (p > 0.5).
    pub occupied_log_odds: f32,
    /// A lattice optimum whose mean table value (in `[0, 1]`; 1 = every end point on an
    /// occupied cell) is at most this is reported as no match. Default 0.5: most end points
    /// within about 1.2 σ of an obstacle.
    pub min_score: f64,
    /// Fewest end points to match with. Default 20.
    pub min_points: usize,
    /// Gauss–Newton iterations at most; 0 keeps the lattice optimum. Default 10.
    pub max_refine_iterations: u32,
}

impl Default for ScanMatchConfig {
    fn default() -> Self {
        Self {
            linear_window_m: 0.5,
            angular_window_rad: 10f64.to_radians(),
            angular_step_rad: None,
            branch_depth: 4,
            kernel_sigma_m: 0.05,
            occupied_log_odds: 0.0,
            min_score: 0.5,
            min_points: 20,
            max_refine_iterations: 10,
        }
    }
}

impl ScanMatchConfig {
    /// Checks every parameter's range.
    pub fn validate(&self) -> Result<(), ScanMatchError> {
        let invalid = |name, reason| Err(ScanMatchError::InvalidParameter { name, reason });
        if !(self.linear_window_m.is_finite() && self.linear_window_m >= 0.0) {
            return invalid("linear_window_m", format!("{} must be finite and >= 0", self.linear_window_m));
        }
        if !(self.angular_window_rad.is_finite()
            && (0.0..=std::f64::consts::PI).contains(&self.angular_window_rad))
        {
            return invalid("angular_window_rad", format!("{} must be in [0, π]", self.angular_window_rad));
        }
        if let Some(step) = self.angular_step_rad
            && !(step.is_finite() && step > 0.0)
        {
            return invalid("angular_step_rad", format!("{step} must be finite and > 0"));
        }
        if self.branch_depth > 12 {
            return invalid("branch_depth", format!("{} must be at most 12", self.branch_depth));
        }
        if !(self.kernel_sigma_m.is_finite() && self.kernel_sigma_m > 0.0) {
            return invalid("kernel_sigma_m", format!("{} must be finite and > 0", self.kernel_sigma_m));
        }
        if !self.occupied_log_odds.is_finite() {
            return invalid("occupied_log_odds", format!("{} must be finite", self.occupied_log_odds));
        }
        if !(0.0..1.0).contains(&self.min_score) {
            return invalid("min_score", format!("{} must be in [0, 1)", self.min_score));
        }
        if self.min_points < 4 {
            return invalid(
                "min_points",
                format!("{} must be at least 4 (3 pose dimensions + 1)", self.min_points),
            );
        }
        Ok(())
    }
}

/// A successful match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// The matched pose of the sensor.
    pub world_from_sensor: Pose2,
    /// Covariance of `(x, y, θ)` [m², m·rad, rad²] (see the module docs).
    pub covariance: Matrix3<f64>,
    /// Mean interpolated table value over the end points at `world_from_sensor`: 1 when every
    /// end point lies on an occupied cell (bicubic interpolation may overshoot 1 slightly).
    pub score: f64,
    /// The lattice optimum of the correlative search.
    pub correlative_pose: Pose2,
    /// Mean table value at `correlative_pose` (the quantity `min_score` is compared with).
    pub correlative_score: f64,
    /// End points used.
    pub points: usize,
    /// Rotation step of the lattice \[rad\].
    pub angular_step_rad: f64,
    /// Search nodes scored by branch and bound (of all levels).
    pub nodes_scored: usize,
    /// Lattice poses scored for the covariance.
    pub lattice_poses: usize,
    /// Gauss–Newton iterations run.
    pub refine_iterations: u32,
}

/// Why [`match_scan`] found no pose.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ScanMatchError {
    /// A configuration parameter out of range.
    #[error("invalid scan-match parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// The prior pose has NaN or infinite components.
    #[error("prior pose ({x}, {y}, {theta}) is not finite")]
    NonFinitePrior {
        /// x \[m\].
        x: f64,
        /// y \[m\].
        y: f64,
        /// θ \[rad\].
        theta: f64,
    },
    /// The scan, or the region it covers, was rejected by the grid.
    #[error("grid: {0}")]
    Grid(#[from] GridError),
    /// Too few hits in the scan.
    #[error("scan has {usable} usable end points, at least {required} are required")]
    TooFewPoints {
        /// Hits in the scan.
        usable: usize,
        /// `ScanMatchConfig::min_points`.
        required: usize,
    },
    /// No pose in the window scores above the threshold: the prior is wrong by more than the
    /// window, or the scan sees what the map has not.
    #[error(
        "no pose within ±{linear_window_m} m, ±{angular_window_rad} rad of the prior scores above {min_score}"
    )]
    NoMatch {
        /// `ScanMatchConfig::min_score`.
        min_score: f64,
        /// `ScanMatchConfig::linear_window_m`.
        linear_window_m: f64,
        /// `ScanMatchConfig::angular_window_rad`.
        angular_window_rad: f64,
    },
}

/// Matches `scan` against `map` in the window of `config` around `world_from_sensor_prior`.
/// See the module docs for the method.
pub fn match_scan(
    map: &OccupancyGrid,
    scan: &Scan,
    world_from_sensor_prior: &Pose2,
    config: &ScanMatchConfig,
) -> Result<Match, ScanMatchError> {
    config.validate()?;
    scan.validate()?;
    let points = scan.hit_points_in_sensor();
    Ok(match_points(map, &points, world_from_sensor_prior, None, config, MatchOptions::FULL)?.0)
}

/// [`match_scan`] with a Gaussian prior `N(world_from_sensor_prior, prior_covariance)` on the
/// pose (e.g. the odometry prediction and its covariance): the correlative search maximizes
/// the score minus `½ vᵀ Σ⁻¹ v`, `v` the offset from the prior, instead of the score alone.
///
/// Near a fit a point's table value is `S = exp(−d²/2σ²) ≈ 1 − d²/2σ² = 1 + ln S`, so the sum
/// of table values is, up to the constant `n`, the matched points' log-likelihood, and the
/// penalized score their log-posterior (Olson 2009 searches `p(z | x, m) p(x | u)`); far from
/// a fit a point costs at most 1, the correlative score's robustness to clutter. Along a
/// direction the scan does not constrain (a wall, a corridor), the prior keeps the optimum
/// at the prediction instead of wherever the lattice happens to line the end points up with
/// the map's cells. The refinement and the reported covariance are the match's own.
pub fn match_scan_with_prior(
    map: &OccupancyGrid,
    scan: &Scan,
    world_from_sensor_prior: &Pose2,
    prior_covariance: &Matrix3<f64>,
    config: &ScanMatchConfig,
) -> Result<Match, ScanMatchError> {
    config.validate()?;
    scan.validate()?;
    let information = prior_information(prior_covariance)?;
    let points = scan.hit_points_in_sensor();
    Ok(match_points(map, &points, world_from_sensor_prior, Some(&information), config, MatchOptions::FULL)?.0)
}

/// `Σ⁻¹` of a prior covariance, or an error naming it when it is not symmetric positive
/// definite and finite.
pub(crate) fn prior_information(covariance: &Matrix3<f64>) -> Result<Matrix3<f64>, ScanMatchError> {
    let symmetric = (covariance - covariance.transpose()).abs().max() <= 1e-12 * covariance.abs().max();
    match covariance.cholesky() {
        Some(cholesky) if symmetric && covariance.iter().all(|v| v.is_finite()) => Ok(cholesky.inverse()),
        _ => Err(ScanMatchError::InvalidParameter {
            name: "prior_covariance",
            reason: format!("{covariance:?} must be finite, symmetric and positive definite"),
        }),
    }
}

/// `⌊v⌋` as an integer cell coordinate, or `None` beyond [`crate::grid::MAX_CELL_COORD`] (and
/// for NaN): the same as [`crate::grid::cell_of_point`]'s, without a libm call.
#[inline]
pub(crate) fn floor_coord(v: f64) -> Option<i32> {
    within_cell_range(v).then(|| floor_in_range(v))
}

/// `|v| <` [`crate::grid::MAX_CELL_COORD`]; false for NaN.
#[inline]
fn within_cell_range(v: f64) -> bool {
    v.abs() < crate::grid::MAX_CELL_COORD as f64
}

/// `⌊v⌋` where [`within_cell_range`] holds, without checking it (beyond it the result is
/// meaningless but defined): a truncation and a compare.
#[inline]
fn floor_in_range(v: f64) -> i32 {
    let t = v as i32;
    t - i32::from(f64::from(t) > v)
}

/// Sensor-frame point `p` in the world at `prior`'s translation turned by the angle whose
/// `(sin, cos)` is `rotation`.
#[inline]
fn in_world(prior: &Pose2, (s, c): (f64, f64), p: &Vector2<f64>) -> (f64, f64) {
    (prior.x + c * p.x - s * p.y, prior.y + s * p.x + c * p.y)
}

/// The cells of `points` at `prior`'s translation turned by each of `angles`, rotation after
/// rotation, with their box (`min`, `max` per axis), and whether every point lies within
/// [`crate::grid::MAX_CELL_COORD`] (the cells are meaningless where not). The cells are the ones
/// [`floor_coord`] gives.
///
/// The loop has no early exit and no branch per point (the range check is folded into one flag
/// and the floor is a truncation and a compare), so that it vectorizes; it is also compiled for
/// AVX2 and picked at run time. The arithmetic is the same IEEE operations in either build, so the
/// cells are too.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn rotated_cells(
    prior: &Pose2,
    points: &[Vector2<f64>],
    angles: &[f64],
    resolution: f64,
) -> (Vec<[i32; 2]>, [i32; 2], [i32; 2], bool) {
    let mut cells = vec![[0i32; 2]; angles.len() * points.len()];
    let mut in_range = true;
    let (mut min, mut max) = ([i32::MAX; 2], [i32::MIN; 2]);
    for (&theta, rotation_cells) in angles.iter().zip(cells.chunks_exact_mut(points.len())) {
        let rotation = theta.sin_cos();
        for (cell, p) in rotation_cells.iter_mut().zip(points) {
            let (x, y) = in_world(prior, rotation, p);
            let (x, y) = (x / resolution, y / resolution);
            in_range &= within_cell_range(x) && within_cell_range(y);
            *cell = [floor_in_range(x), floor_in_range(y)];
            for axis in 0..2 {
                min[axis] = min[axis].min(cell[axis]);
                max[axis] = max[axis].max(cell[axis]);
            }
        }
    }
    (cells, min, max, in_range)
}

/// What [`match_points`] computes beyond the match itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MatchOptions {
    /// Keep the table's squared distances exact up to this distance too [m] (0: the kernel's
    /// cap only).
    pub(crate) distance_cap_m: f64,
    /// Compute the lattice part of the covariance.
    pub(crate) with_covariance: bool,
    /// Score points on the map's free space negatively.
    pub(crate) free_penalty: Option<lookup::FreeSpacePenalty>,
    /// Most lattice poses the search may span. [`MAX_LATTICE_POSES`] where the covariance
    /// scores every pose; a search without it only scores what branch and bound visits, and
    /// may span more.
    pub(crate) max_lattice_poses: usize,
}

impl MatchOptions {
    /// What [`match_scan`] uses: the full covariance, nothing else.
    pub(crate) const FULL: Self = Self {
        distance_cap_m: 0.0,
        with_covariance: true,
        free_penalty: None,
        max_lattice_poses: MAX_LATTICE_POSES,
    };
}

/// [`match_scan`] on end points already in the sensor frame (`config` and the scan already
/// validated), also returning the lookup table, whose squared distances are exact up to
/// `distance_cap_m` as well as the kernel's cap (see `LookupPyramid::build_with`). Without
/// `with_covariance` the match's covariance is only its within-cell part (module docs, step
/// 4; `lattice_poses` 0), for callers that account for the lattice's spread themselves. `prior_information` is the inverse covariance of a Gaussian prior
/// at `world_from_sensor_prior` ([`match_scan_with_prior`]). With `free_penalty`, points on
/// the map's free space score negatively (see `lookup::FreeSpacePenalty`).
pub(crate) fn match_points(
    map: &OccupancyGrid,
    points: &[Vector2<f64>],
    world_from_sensor_prior: &Pose2,
    prior_information: Option<&Matrix3<f64>>,
    config: &ScanMatchConfig,
    options: MatchOptions,
) -> Result<(Match, lookup::LookupPyramid), ScanMatchError> {
    let MatchOptions { distance_cap_m, with_covariance, free_penalty, max_lattice_poses } = options;
    let max_lattice_poses =
        if with_covariance { max_lattice_poses.min(MAX_LATTICE_POSES) } else { max_lattice_poses };
    let prior = world_from_sensor_prior;
    if !prior.is_finite() {
        return Err(ScanMatchError::NonFinitePrior { x: prior.x, y: prior.y, theta: prior.theta });
    }
    if points.len() < config.min_points {
        return Err(ScanMatchError::TooFewPoints { usable: points.len(), required: config.min_points });
    }
    let resolution = map.resolution_m();

    // The lattice.
    let farthest_m = points.iter().map(|p| p.norm()).fold(0.0, f64::max).max(resolution);
    let angular_step = config
        .angular_step_rad
        .unwrap_or_else(|| (1.0 - resolution * resolution / (2.0 * farthest_m * farthest_m)).acos());
    let angular_steps =
        if config.angular_window_rad > 0.0 { (config.angular_window_rad / angular_step).ceil() } else { 0.0 };
    let window_cells = (config.linear_window_m / resolution).ceil();
    let lattice_poses = (2.0 * window_cells + 1.0).powi(2) * (2.0 * angular_steps + 1.0);
    if lattice_poses > max_lattice_poses as f64 {
        return Err(ScanMatchError::InvalidParameter {
            name: "linear_window_m, angular_window_rad",
            reason: format!(
                "±{window_cells} cells × ±{angular_steps} steps of {angular_step} rad is {lattice_poses} poses, \
                 more than {max_lattice_poses}"
            ),
        });
    }
    let (angular_steps, window_cells) = (angular_steps as i64, window_cells as i32);
    let angles: Vec<f64> =
        (-angular_steps..=angular_steps).map(|k| prior.theta + k as f64 * angular_step).collect();

    // The end points' cells per rotation, at the prior translation, in one flat buffer.
    let n_points = points.len();
    let (rotated_cells, min, max, in_range) = rotated_cells(prior, points, &angles, resolution);
    if !in_range {
        let (x, y) = angles
            .iter()
            .flat_map(|&theta| points.iter().map(move |p| in_world(prior, theta.sin_cos(), p)))
            .find(|&(x, y)| !(within_cell_range(x / resolution) && within_cell_range(y / resolution)))
            .expect("some point is out of range");
        return Err(GridError::OutOfBounds { what: "point", x_m: x, y_m: y }.into());
    }
    let (min, max) = (CellIndex::new(min[0], min[1]), CellIndex::new(max[0], max[1]));
    let reach = CellRect::spanning(min, max);
    // Room for every translation of the lattice, which is every node's first translation (so
    // no translated point leaves its row of the table), plus 4 cells: the refinement's one
    // lattice step, the 4×4 bicubic neighbourhood, and the two cells the RBPF proposal's field
    // adds around the matched end points (`gridslam::proposal`). A pooled node's block may reach
    // past the table's edge: it then bounds the translations inside the window, the only ones
    // the search scores, and that is all branch and bound needs.
    let rect = reach.expanded(window_cells + 4);
    let pyramid = lookup::LookupPyramid::build_with(
        map,
        rect,
        config.kernel_sigma_m,
        config.occupied_log_odds,
        config.branch_depth,
        distance_cap_m,
        free_penalty,
    )?;
    let width = rect.width();
    let rotations = correlative::Rotations::new(
        width,
        n_points,
        rotated_cells
            .iter()
            .map(|&[x, y]| ((y - rect.min.y) as usize * width + (x - rect.min.x) as usize) as u32)
            .collect(),
    );

    let n = points.len() as f64;
    let min_total = (config.min_score * n) as f32;
    let lattice_prior = prior_information.map(|information| correlative::LatticePrior {
        information: *information,
        centre_angle: angular_steps as usize,
        resolution_m: resolution,
        angular_step_rad: angular_step,
    });
    // Without a prior the threshold prunes from the start; with one it applies to the table
    // sum of the penalized optimum (the penalty is not part of "how well the scan fits").
    let initial_bound = if lattice_prior.is_some() { f32::MIN } else { min_total };
    let (best, nodes_scored) = correlative::branch_and_bound(
        &pyramid,
        &rotations,
        lattice_prior.as_ref(),
        window_cells,
        config.branch_depth,
        initial_bound,
    );
    let fit_total = |c: &correlative::Candidate| {
        f64::from(c.score) + lattice_prior.map_or(0.0, |p| p.penalty(c.angle, c.dx, c.dy))
    };
    let best = best.filter(|c| fit_total(c) > f64::from(min_total)).ok_or(ScanMatchError::NoMatch {
        min_score: config.min_score,
        linear_window_m: config.linear_window_m,
        angular_window_rad: config.angular_window_rad,
    })?;
    let correlative = Vector3::new(
        prior.x + f64::from(best.dx) * resolution,
        prior.y + f64::from(best.dy) * resolution,
        angles[best.angle],
    );

    let table = pyramid.base();
    let half_box = Vector3::new(resolution, resolution, angular_step);
    let refined =
        refine::gauss_newton(table, resolution, points, correlative, half_box, config.max_refine_iterations);
    let within_cell = refinement_covariance(&refined.at_pose, points.len(), config, &half_box);
    let (covariance, lattice_poses) = if with_covariance {
        let (lattice_covariance, lattice_poses) = correlative::lattice_covariance(
            &pyramid,
            &rotations,
            window_cells,
            &best,
            resolution,
            angular_step,
        );
        (lattice_covariance + within_cell, lattice_poses)
    } else {
        (within_cell, 0)
    };

    let matched = Match {
        world_from_sensor: Pose2::from_vector(&refined.pose),
        covariance,
        score: refined.at_pose.total_value / n,
        correlative_pose: Pose2::from_vector(&correlative),
        correlative_score: fit_total(&best) / n,
        points: points.len(),
        angular_step_rad: angular_step,
        nodes_scored,
        lattice_poses,
        refine_iterations: refined.iterations,
    };
    Ok((matched, pyramid))
}

/// `(JᵀJ / σ̂² + Λ_w)⁻¹` (module docs, step 4).
fn refinement_covariance(
    at_pose: &refine::Linearization,
    n: usize,
    config: &ScanMatchConfig,
    half_box: &Vector3<f64>,
) -> Matrix3<f64> {
    let residual_variance = (at_pose.cost / (n - 3) as f64).max(f64::MIN_POSITIVE);
    // A window of zero width still leaves the refinement its box of one lattice step.
    let half_linear = config.linear_window_m.max(half_box[0]);
    let half_angular = config.angular_window_rad.max(half_box[2]);
    let window_information = Matrix3::from_diagonal(&Vector3::new(
        3.0 / half_linear.powi(2),
        3.0 / half_linear.powi(2),
        3.0 / half_angular.powi(2),
    ));
    let information = at_pose.information / residual_variance + window_information;
    let covariance =
        information.try_inverse().expect("window information makes the matrix positive definite");
    // Symmetrize away the inverse's rounding.
    (covariance + covariance.transpose()) * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn floor_in_range_is_the_floor_that_floor_coord_gives() {
        let limit = crate::grid::MAX_CELL_COORD as f64;
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let edges = [0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 1.0 - 1e-12, -1.0 + 1e-12, limit - 0.5, -limit + 0.5];
        let random = (0..10_000).map(|_| rng.random_range(-1e4..1e4) * rng.random_range(0.0f64..1.0).powi(3));
        for v in edges.into_iter().chain(random) {
            assert_eq!(Some(floor_in_range(v)), floor_coord(v), "{v}");
            assert_eq!(f64::from(floor_in_range(v)), v.floor(), "{v}");
        }
    }
}
