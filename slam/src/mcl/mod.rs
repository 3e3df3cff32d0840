//! Monte Carlo localization against a fixed occupancy grid: KLD-sampling MCL (Probabilistic
//! Robotics Table 8.4; Fox, "Adapting the sample size in particle filters through
//! KLD-sampling", IJRR 2003), optionally augmented with random particles (Table 8.3), over the
//! sample–propagate–weight loop of plain MCL (Table 8.2).
//!
//! # One update ([`Mcl::update`])
//! Following Table 8.4, the new set is built one particle at a time until it is large enough:
//! 1. draw a particle of the previous set with probability proportional to its weight (or, in
//!    augmented MCL, a pose uniform over free space with probability
//!    `max(0, 1 − w_fast / w_slow)`, Table 8.3);
//! 2. move it by a draw of the odometry motion model `p(x_t | u_t, x_{t−1})` (Table 5.6,
//!    [`sample_odometry_motion`]);
//! 3. weight it by the likelihood field `p(z_t | x_t, m)` (Table 6.3, [`scan_log_likelihood`]);
//! 4. count the pose bins `(x, y, θ)` the set occupies, `k`; stop once the set holds at least
//!    [`kld_sample_bound`]`(k)` particles (and at least `min_particles`), or `max_particles`.
//!
//! Drawing from the previous set (step 1) uses low-variance resampling
//! ([`systematic_resample`], Table 4.4) of `max_particles` indices, consumed in a random order
//! (a lazy Fisher-Yates shuffle): every prefix of a random permutation is a uniform
//! subsample, so each draw still selects particle `j` with probability `wⱼ`, and a set that
//! stops early is not biased toward the low indices that systematic resampling sorts first.
//!
//! # Weights in log space
//! A 180-beam scan easily has log-likelihoods of −900, below `f64`'s range once exponentiated,
//! so weights are normalized from log-weights ([`normalize_log_weights`]) and augmented MCL's
//! averages are kept as logarithms: `ln w_avg = ln(Σ exp ℓᵢ / M)` and
//! `ln w ← ln((1 − α) w + α w_avg)`, both by log-sum-exp. Both start at the first update's
//! `w_avg` (AMCL's choice; Table 8.3's 0 would keep `w_fast > w_slow` for ~1/α_slow updates),
//! so no particle is injected until the short-term average drops below the long-term one.
//!
//! # The map
//! The likelihood field (distance to the nearest cell with `p > 0.5`) is computed once over
//! the bounding rectangle of the map's allocated tiles, at most [`MAX_FIELD_CELLS`] cells;
//! beyond it every end point counts as far from any obstacle. Uniform poses are drawn over the
//! *free* cells (known, `p < 0.5`): uniform over the cell list, then uniform inside the cell.
//!
//! An `Err` from `update` leaves the particles unchanged (the random number generator's state
//! aside): the new set is built aside and replaces the old one only on success.

mod kld;

pub use kld::{kld_sample_bound, pose_bin};

use crate::fastslam::resample::{normalize_log_weights, systematic_resample};
use crate::geometry::{Pose2, wrap_angle};
use crate::grid::{
    CellIndex, GridError, LikelihoodField, LikelihoodFieldModel, OccupancyGrid, Scan, cell_center,
    scan_log_likelihood,
};
use crate::gridslam::odometry::{control_of_delta, sample_odometry_motion, sample_pose_gaussian};
use crate::motion::OdometryMotionModel;
use nalgebra::{Matrix3, Vector3};
use rand::Rng;
use std::collections::HashSet;
use std::f64::consts::PI;
use thiserror::Error;

/// The largest likelihood field [`Mcl::new`] builds, in cells: 2²⁴ f32 distances = 64 MiB,
/// a 204.8 m square at 5 cm (a large building floor). A larger map should be localized
/// against in submaps.
pub const MAX_FIELD_CELLS: usize = 1 << 24;

/// Cells with log-odds above this are obstacles of the likelihood field (`p > 0.5`); cells
/// below it (`p < 0.5`, hence observed: unobserved cells sit at exactly 0) are free space.
const OCCUPIED_LOG_ODDS: f32 = 0.0;

/// Configuration of [`Mcl`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MclConfig {
    /// Lower bound on the sample size. Default 100: the KLD bound for a handful of bins is a
    /// few dozen, and a tracked pose still straddles up to 2³ bins.
    pub min_particles: usize,
    /// Upper bound on the sample size, and the size of a uniform or Gaussian prior.
    /// Default 5000.
    pub max_particles: usize,
    /// KLD error bound ε. Default 0.05 (Fox 2003).
    pub kld_epsilon: f64,
    /// Upper `1 − δ` standard-normal quantile `z_{1−δ}`. Default 2.33 (δ = 0.01, Fox 2003).
    pub kld_z: f64,
    /// Bin sides `[x m, y m, θ rad]`. Default `[0.5, 0.5, 10°]` (Fox 2003 uses 50 cm × 50 cm ×
    /// 10°).
    pub bin_size: [f64; 3],
    /// Odometry noise of the motion model.
    pub motion: OdometryMotionModel,
    /// The likelihood-field measurement model. Default: [`LikelihoodFieldModel::default`]
    /// with `σ_hit = 0.3 m`. Global localization needs the nearest particle of a uniform
    /// prior to score above the rest: 5000 particles over ~60 m² put about 10 within 0.2 m of
    /// the truth, the best of them ~18° off in heading, which moves end points at a 3 m range
    /// by ~1 m. σ_hit = 0.3 m with the cap at 3σ keeps such a particle in the Gaussian's
    /// support; the estimate stays precise since its std is about σ_hit / √max_beams ≈ 5 cm.
    pub likelihood: LikelihoodFieldModel,
    /// Cap on the distance to the nearest obstacle in the field \[m\]. Default 0.9, 3 σ_hit
    /// (the Gaussian term is below 1.1 % of its peak beyond).
    pub likelihood_max_distance_m: f64,
    /// Beams weighted per scan, evenly spaced (a stride over the scan). Default 30 (AMCL's
    /// `laser_max_beams`). The likelihood field treats beams as independent (Table 6.3), but
    /// neighbouring beams of a dense scan see the same wall and share the same map error, so
    /// weighting all 180–360 of them makes the posterior far too peaked: a few hundred nats
    /// between poses 10 cm apart, which collapses a global prior onto one particle in one
    /// update (Probabilistic Robotics §6.4 / §6.8 on the independence assumption, which
    /// recommends using a subset of beams). `0` weights every beam.
    pub max_beams: usize,
    /// Augmented MCL's `(α_slow, α_fast)`, `0 < α_slow ≪ α_fast ≤ 1`, or `None` for none.
    /// Default `Some((0.001, 0.1))` (Probabilistic Robotics §8.3.5 gives this order of
    /// magnitude; the slow average spans ~1000 updates, the fast one ~10).
    pub augmented: Option<(f64, f64)>,
}

impl Default for MclConfig {
    fn default() -> Self {
        Self {
            min_particles: 100,
            max_particles: 5000,
            kld_epsilon: 0.05,
            kld_z: 2.33,
            bin_size: [0.5, 0.5, 10f64.to_radians()],
            motion: OdometryMotionModel::default(),
            likelihood: LikelihoodFieldModel { sigma_hit_m: 0.3, ..LikelihoodFieldModel::default() },
            likelihood_max_distance_m: 0.9,
            max_beams: 30,
            augmented: Some((0.001, 0.1)),
        }
    }
}

impl MclConfig {
    /// Checks every parameter, naming the first one out of range.
    pub fn validate(&self) -> Result<(), MclError> {
        let invalid = |name, reason| Err(MclError::InvalidParameter { name, reason });
        if self.min_particles == 0 {
            return invalid("min_particles", "must be at least 1".into());
        }
        if self.max_particles < self.min_particles {
            return invalid(
                "max_particles",
                format!("{} must be >= min_particles = {}", self.max_particles, self.min_particles),
            );
        }
        if !(self.kld_epsilon.is_finite() && self.kld_epsilon > 0.0) {
            return invalid("kld_epsilon", format!("{} must be finite and > 0", self.kld_epsilon));
        }
        if !(self.kld_z.is_finite() && self.kld_z >= 0.0) {
            return invalid("kld_z", format!("{} must be finite and >= 0", self.kld_z));
        }
        if !self.bin_size.iter().all(|s| s.is_finite() && *s > 0.0) {
            return invalid("bin_size", format!("{:?}: every side must be finite and > 0", self.bin_size));
        }
        let m = &self.motion;
        if !m.alpha.iter().chain(&m.min_std).chain(&m.pose_std).all(|v| v.is_finite() && *v >= 0.0) {
            return invalid("motion", format!("{m:?}: every parameter must be finite and >= 0"));
        }
        self.likelihood.validate()?;
        if !(self.likelihood_max_distance_m.is_finite() && self.likelihood_max_distance_m > 0.0) {
            return invalid(
                "likelihood_max_distance_m",
                format!("{} must be finite and > 0", self.likelihood_max_distance_m),
            );
        }
        if let Some((slow, fast)) = self.augmented
            && !(slow > 0.0 && slow < fast && fast <= 1.0)
        {
            return invalid(
                "augmented",
                format!("({slow}, {fast}) must satisfy 0 < alpha_slow < alpha_fast <= 1"),
            );
        }
        Ok(())
    }
}

/// What can go wrong in [`Mcl`].
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MclError {
    /// A configuration parameter out of range.
    #[error("invalid MCL parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// An input pose with NaN or infinite components.
    #[error("{what} ({x}, {y}, {theta}) is not finite")]
    NonFinitePose {
        /// Which input ("odometry_delta", "robot_from_sensor", "mean").
        what: &'static str,
        /// x \[m\].
        x: f64,
        /// y \[m\].
        y: f64,
        /// θ \[rad\].
        theta: f64,
    },
    /// A prior covariance that is not finite and positive definite.
    #[error("covariance is not finite and positive definite: {0:?}")]
    InvalidCovariance(Matrix3<f64>),
    /// The map's allocated extent exceeds [`MAX_FIELD_CELLS`].
    #[error("map spans {width}×{height} cells, more than the likelihood-field limit of {max} cells")]
    MapTooLarge {
        /// Cells per row.
        width: usize,
        /// Rows.
        height: usize,
        /// The limit.
        max: usize,
    },
    /// The map has no free (observed, `p < 0.5`) cell to draw uniform poses from.
    #[error("the map has no free cell")]
    NoFreeSpace,
    /// Every particle's weight is zero or NaN.
    #[error("every particle weight is zero or NaN")]
    WeightsDegenerate,
    /// The grid rejected the scan or a query.
    #[error("grid: {0}")]
    Grid(#[from] GridError),
}

fn check_pose(what: &'static str, pose: &Pose2) -> Result<(), MclError> {
    if pose.is_finite() {
        Ok(())
    } else {
        Err(MclError::NonFinitePose { what, x: pose.x, y: pose.y, theta: pose.theta })
    }
}

/// KLD-sampling (augmented) Monte Carlo localization on a fixed map. See the module docs.
#[derive(Debug, Clone)]
pub struct Mcl<R> {
    config: MclConfig,
    field: LikelihoodField,
    free_cells: Vec<CellIndex>,
    resolution_m: f64,
    poses: Vec<Pose2>,
    /// Normalized weights, one per pose.
    weights: Vec<f64>,
    /// `ln w_slow`, `ln w_fast` of augmented MCL (−∞ = 0 initially).
    log_w_slow: f64,
    log_w_fast: f64,
    rng: R,
}

impl<R: Rng> Mcl<R> {
    /// A filter on `map`, with `max_particles` poses drawn uniformly over its free space.
    pub fn new(map: &OccupancyGrid, config: MclConfig, rng: R) -> Result<Self, MclError> {
        config.validate()?;
        let region = map
            .tiles()
            .map(|(index, _)| index.rect())
            .reduce(|a, b| a.including(b.min).including(b.max))
            .ok_or(MclError::NoFreeSpace)?;
        if region.cell_count() > MAX_FIELD_CELLS {
            return Err(MclError::MapTooLarge {
                width: region.width(),
                height: region.height(),
                max: MAX_FIELD_CELLS,
            });
        }
        let field =
            LikelihoodField::compute(map, region, config.likelihood_max_distance_m, OCCUPIED_LOG_ODDS)?;
        let free_cells: Vec<CellIndex> = map
            .tiles()
            .flat_map(|(index, tile)| {
                tile.log_odds()
                    .iter()
                    .enumerate()
                    .filter(|&(_, &l)| l < 0.0)
                    .map(move |(i, _)| index.cell_at(i))
            })
            .collect();
        if free_cells.is_empty() {
            return Err(MclError::NoFreeSpace);
        }
        let mut mcl = Self {
            config,
            field,
            free_cells,
            resolution_m: map.resolution_m(),
            poses: Vec::new(),
            weights: Vec::new(),
            log_w_slow: f64::NEG_INFINITY,
            log_w_fast: f64::NEG_INFINITY,
            rng,
        };
        mcl.init_uniform();
        Ok(mcl)
    }

    /// The configuration.
    pub fn config(&self) -> &MclConfig {
        &self.config
    }

    /// The likelihood field built over the map.
    pub fn field(&self) -> &LikelihoodField {
        &self.field
    }

    /// The particles' poses.
    pub fn poses(&self) -> &[Pose2] {
        &self.poses
    }

    /// The particles' normalized weights.
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Number of particles.
    pub fn particle_count(&self) -> usize {
        self.poses.len()
    }

    /// Global localization: `max_particles` poses uniform over free space, uniform heading,
    /// equal weights; augmented MCL's averages are reset.
    pub fn init_uniform(&mut self) {
        let n = self.config.max_particles;
        self.poses = (0..n).map(|_| self.random_free_pose()).collect();
        self.weights = vec![1.0 / n as f64; n];
        self.reset_averages();
    }

    /// Position tracking: `max_particles` poses drawn from `N(mean, covariance)`, equal weights.
    pub fn init_gaussian(&mut self, mean: &Pose2, covariance: &Matrix3<f64>) -> Result<(), MclError> {
        check_pose("mean", mean)?;
        if !covariance.iter().all(|v| v.is_finite()) || covariance.cholesky().is_none() {
            return Err(MclError::InvalidCovariance(*covariance));
        }
        let n = self.config.max_particles;
        let rng = &mut self.rng;
        self.poses = (0..n)
            .map(|_| sample_pose_gaussian(mean, covariance, rng).expect("checked positive definite"))
            .collect();
        self.weights = vec![1.0 / n as f64; n];
        self.reset_averages();
        Ok(())
    }

    fn reset_averages(&mut self) {
        self.log_w_slow = f64::NEG_INFINITY;
        self.log_w_fast = f64::NEG_INFINITY;
    }

    /// A pose uniform over the free cells, with uniform heading in `[−π, π)`.
    fn random_free_pose(&mut self) -> Pose2 {
        let cell = self.free_cells[self.rng.random_range(0..self.free_cells.len())];
        let corner = cell_center(cell, self.resolution_m).add_scalar(-0.5 * self.resolution_m);
        let r = self.resolution_m;
        Pose2::new(
            corner.x + self.rng.random::<f64>() * r,
            corner.y + self.rng.random::<f64>() * r,
            self.rng.random_range(-PI..PI),
        )
    }

    /// Probability of injecting a random pose per draw, `max(0, 1 − w_fast / w_slow)`
    /// (Table 8.3); 0 without augmentation or before the first update.
    pub fn injection_probability(&self) -> f64 {
        if self.config.augmented.is_none() || self.log_w_slow == f64::NEG_INFINITY {
            return 0.0;
        }
        (1.0 - (self.log_w_fast - self.log_w_slow).exp()).max(0.0)
    }

    /// One KLD-sampling MCL step (Table 8.4, see the module docs) with the odometry increment
    /// `odometry_delta` (`prev_from_current`, robot frame) and a scan taken by a sensor at
    /// `robot_from_sensor`. Returns the new number of particles.
    pub fn update(
        &mut self,
        odometry_delta: &Pose2,
        scan: &Scan,
        robot_from_sensor: &Pose2,
    ) -> Result<usize, MclError> {
        check_pose("odometry_delta", odometry_delta)?;
        check_pose("robot_from_sensor", robot_from_sensor)?;
        scan.validate()?;
        let config = self.config;
        let control = control_of_delta(odometry_delta);
        let injection = self.injection_probability();
        let stride =
            if config.max_beams == 0 { 1 } else { scan.ranges_m.len().div_ceil(config.max_beams).max(1) };
        let scan = &Scan {
            angle_increment_rad: scan.angle_increment_rad * stride as f64,
            ranges_m: scan.ranges_m.iter().copied().step_by(stride).collect(),
            ..*scan
        };

        // Low-variance draws from the previous set, consumed in random order (module docs).
        // The previous set has at most `max_particles` members; padding its weights with
        // zeros to `max_particles` gives that many pointers. Rounding that pushes a pointer
        // past the last real particle is absorbed by it, as in `systematic_resample`.
        let previous = self.poses.len();
        let mut padded = self.weights.clone();
        padded.resize(config.max_particles, 0.0);
        let mut order = Vec::with_capacity(config.max_particles);
        let u0 = self.rng.random::<f64>() / config.max_particles as f64;
        systematic_resample(&padded, u0, &mut order);
        order.iter_mut().for_each(|i| *i = (*i).min(previous - 1));

        let mut poses = Vec::with_capacity(config.max_particles);
        let mut log_weights = Vec::with_capacity(config.max_particles);
        let mut bins = HashSet::new();
        let mut bound = 0;
        while poses.len() < config.max_particles
            && (poses.len() < config.min_particles || poses.len() < bound)
        {
            let pose = if injection > 0.0 && self.rng.random::<f64>() < injection {
                self.random_free_pose()
            } else {
                let m = poses.len();
                let pick = self.rng.random_range(m..order.len());
                order.swap(m, pick);
                sample_odometry_motion(&config.motion, &self.poses[order[m]], &control, &mut self.rng)
            };
            let world_from_sensor = pose.compose(robot_from_sensor);
            log_weights.push(scan_log_likelihood(&self.field, &world_from_sensor, scan, &config.likelihood)?);
            if bins.insert(pose_bin(&pose, &config.bin_size)) {
                bound = kld_sample_bound(bins.len(), config.kld_epsilon, config.kld_z);
            }
            poses.push(pose);
        }

        let mut weights = Vec::with_capacity(poses.len());
        normalize_log_weights(&log_weights, &mut weights).ok_or(MclError::WeightsDegenerate)?;
        if let Some((alpha_slow, alpha_fast)) = config.augmented {
            let max = log_weights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let sum: f64 = log_weights.iter().map(|l| (l - max).exp()).sum();
            let log_w_avg = max + sum.ln() - (log_weights.len() as f64).ln();
            if self.log_w_slow == f64::NEG_INFINITY {
                // First update after a reset: start both averages at w_avg (as AMCL does)
                // rather than at Table 8.3's 0, from which w_slow would need ~1/α_slow updates
                // to catch up with w_fast, disabling injection for that long.
                self.log_w_slow = log_w_avg;
                self.log_w_fast = log_w_avg;
            } else {
                self.log_w_slow = log_blend(self.log_w_slow, log_w_avg, alpha_slow);
                self.log_w_fast = log_blend(self.log_w_fast, log_w_avg, alpha_fast);
            }
        }
        for pose in &mut poses {
            pose.theta = wrap_angle(pose.theta);
        }
        self.poses = poses;
        self.weights = weights;
        Ok(self.poses.len())
    }

    /// Weighted mean pose (circular mean for θ) and the weighted covariance of
    /// `(x, y, θ)` about it, θ differences wrapped.
    pub fn estimate(&self) -> (Pose2, Matrix3<f64>) {
        let (mut x, mut y, mut s, mut c) = (0.0, 0.0, 0.0, 0.0);
        for (p, w) in self.poses.iter().zip(&self.weights) {
            x += w * p.x;
            y += w * p.y;
            s += w * p.theta.sin();
            c += w * p.theta.cos();
        }
        let mean = Pose2::new(x, y, s.atan2(c));
        let mut covariance = Matrix3::zeros();
        for (p, w) in self.poses.iter().zip(&self.weights) {
            let d = Vector3::new(p.x - mean.x, p.y - mean.y, wrap_angle(p.theta - mean.theta));
            covariance += *w * d * d.transpose();
        }
        (mean, covariance)
    }

    /// Whether the particle cloud's std is at most `max_xy_std_m` along x and y and
    /// `max_theta_std_rad` in heading.
    pub fn converged(&self, max_xy_std_m: f64, max_theta_std_rad: f64) -> bool {
        let (_, cov) = self.estimate();
        cov[(0, 0)].sqrt() <= max_xy_std_m
            && cov[(1, 1)].sqrt() <= max_xy_std_m
            && cov[(2, 2)].sqrt() <= max_theta_std_rad
    }
}

/// `ln((1 − α) e^a + α e^b)`, with `e^{−∞} = 0`.
fn log_blend(log_a: f64, log_b: f64, alpha: f64) -> f64 {
    let (x, y) = ((1.0 - alpha).ln() + log_a, alpha.ln() + log_b);
    let max = x.max(y);
    if max == f64::NEG_INFINITY {
        return max;
    }
    max + ((x - max).exp() + (y - max).exp()).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_blend_is_the_linear_blend() {
        let (a, b, alpha) = (0.2f64, 0.7f64, 0.1);
        let expected = (1.0 - alpha) * a + alpha * b;
        assert!((log_blend(a.ln(), b.ln(), alpha).exp() - expected).abs() < 1e-12);
        assert!((log_blend(f64::NEG_INFINITY, b.ln(), alpha).exp() - alpha * b).abs() < 1e-12);
        assert_eq!(log_blend(f64::NEG_INFINITY, f64::NEG_INFINITY, alpha), f64::NEG_INFINITY);
        // Far below f64's range, still exact in log space.
        assert!((log_blend(-2000.0, -2000.0, 0.3) + 2000.0).abs() < 1e-9);
    }

    #[test]
    fn region_helpers_compose() {
        // The bounding rectangle of tiles used by `Mcl::new`.
        let a = crate::grid::TileIndex::new(0, 0).rect();
        let b = crate::grid::TileIndex::new(2, -1).rect();
        let r: crate::grid::CellRect = a.including(b.min).including(b.max);
        assert_eq!(r.width(), 3 * crate::grid::TILE_SIDE as usize);
    }
}
