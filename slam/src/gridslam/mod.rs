//! A grid-based Rao-Blackwellized particle filter (GMapping): Grisetti, Stachniss, Burgard,
//! "Improved techniques for grid mapping with Rao-Blackwellized particle filters", IEEE T-RO
//! 23(1), 2007 (the CSE-571 / IROS'05 notes in `../shared/seeds/003_*.txt`).
//!
//! The SLAM posterior factors as `p(x_{1:t}, m | z_{1:t}, u_{1:t−1}) =
//! p(m | x_{1:t}, z_{1:t}) · p(x_{1:t} | z_{1:t}, u_{1:t−1})`: particles sample the path, and
//! each carries the map of its own path, an [`OccupancyGrid`] (copy-on-write tiles, so the
//! copies made by resampling share every tile until one of them writes to it).
//!
//! # One update ([`GridSlam::update`])
//! 1. Odometry is accumulated until the robot has travelled `min_travel_m` or turned
//!    `min_rotation_rad` since the last processed scan (GMapping's `linearUpdate` /
//!    `angularUpdate`): scans taken while the robot stands still add nothing but
//!    overconfidence, and every processed scan costs a proposal per particle.
//! 2. Each particle draws its pose from the improved proposal, or from the motion prior when
//!    scan matching fails or [`GridSlamConfig::improved_proposal`] is off, and multiplies its
//!    weight accordingly (see `proposal.rs`). The matcher's window is sized per particle from
//!    the motion noise ([`GridSlamConfig::match_window_sigmas`]). Particles that resampling
//!    copied from one another (same pose, same tile storage) share the deterministic part of
//!    the proposal (match, lattice scoring, Gaussian), computed once; each still draws its own
//!    pose.
//! 3. Each particle integrates the scan into its own map at its new pose.
//! 4. Weights are normalized in log space and `N_eff = 1 / Σ w̃ᵢ²` computed; when
//!    `N_eff < resample_threshold · N` the particles are resampled systematically (§IV-B:
//!    "selective resampling"), after which all weights are equal.
//!
//! The first scan is integrated at the initial pose without a proposal: there is no map to
//! match against.
//!
//! # The best particle and publishing
//! The best particle is the one of highest accumulated weight; ties keep the current one, and
//! resampling carries it to its first copy. Grid revisions are comparable only along one
//! particle's lineage: [`GridSlam::best_epoch`] changes exactly when the best particle becomes
//! one whose history differs from the previous best's, so a publisher that tracks
//! `(best_epoch, revision)` republishes every tile when the epoch changes and
//! [`OccupancyGrid::tiles_changed_since`] otherwise.
//!
//! An `Err` from `update` leaves the filter unchanged (except for the random number
//! generator's state): every particle's scan is marked ([`OccupancyGrid::mark_scan`]) before
//! any map is written.
//!
//! # Threads
//! The plans, the motion-prior weights, the scan marking and the map writes are independent
//! per particle and run on rayon's pool; the random draws run in particle order on the
//! caller's generator. The result is therefore the same whatever the number of threads
//! (`RAYON_NUM_THREADS=1` makes the filter single-threaded).

pub mod odometry;
mod proposal;

use crate::fastslam::resample::{effective_sample_size, normalize_log_weights, systematic_resample};
use crate::geometry::Pose2;
use crate::grid::{
    GridConfig, GridError, InverseSensorModel, LikelihoodFieldModel, OccupancyGrid, Scan, ScanMarks,
};
use crate::motion::OdometryMotionModel;
use crate::scanmatch::{ScanMatchConfig, ScanMatchError};
use proposal::{Plan, ProposalModels, draw, motion_prior_log_likelihood, plan as make_plan};
use rand::Rng;
use rayon::prelude::*;
use thiserror::Error;

/// Configuration of [`GridSlam`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSlamConfig {
    /// Number of particles. Default 30 (Grisetti et al. map the Intel lab with 15–30).
    pub particles: usize,
    /// Resolution and clamps of every particle's map.
    pub grid: GridConfig,
    /// How a scan is written into a map.
    pub sensor_model: InverseSensorModel,
    /// Odometry noise of the motion prior.
    pub motion: OdometryMotionModel,
    /// Scan matching of the improved proposal. Default: [`ScanMatchConfig::default`] with
    /// `min_score` 0.3 instead of 0.5. Entering new space, a scan overlaps the particle's map
    /// only in part (a third of consecutive Intel scans' end points have no counterpart), so
    /// 0.5 turns many good matches into motion-prior fallbacks; with the motion prior in the
    /// search ([`Self::match_with_motion_prior`]) a weaker fit no longer risks a jump across
    /// the window. On the Intel log (30 particles, seeds 1–4) 0.3 gave 0.11–0.47 m ATE
    /// against 0.38–0.79 m for 0.5 (`docs/BENCHMARKS.md`).
    pub scan_match: ScanMatchConfig,
    /// The likelihood-field model `p(z | m, x)` of the weights.
    pub likelihood: LikelihoodFieldModel,
    /// Cap on the distance to the nearest obstacle in the likelihood field \[m\]. Default 0.3,
    /// 3 σ_hit of the default model: beyond it the Gaussian term is below 1.1 % of its peak.
    pub likelihood_max_distance_m: f64,
    /// Resample when `N_eff < resample_threshold · particles`. Default 0.5 (Grisetti et al.
    /// §IV-B, GMapping's `resampleThreshold`).
    pub resample_threshold: f64,
    /// Process a scan once the robot has travelled this far since the last one \[m\].
    /// Default 0.1 (GMapping's `linearUpdate`).
    pub min_travel_m: f64,
    /// … or turned this much \[rad\]. Default 5° (GMapping's `angularUpdate` is 0.5 rad; 5° keeps
    /// consecutive scans well inside the matcher's 10° window).
    pub min_rotation_rad: f64,
    /// Draw poses from the scan-matched Gaussian proposal (true, default) or from the motion
    /// prior alone (false: the plain SIR filter of Murphy / Doucet, for comparison).
    pub improved_proposal: bool,
    /// Size the matcher's search window per particle from the motion noise: `±k σ` of the
    /// odometry prediction on each axis (σ from the diagonal of the motion model's process
    /// covariance; the larger of x and y for both), at least [`Self::min_match_window_m`] /
    /// [`Self::min_match_window_rad`] and at most [`ScanMatchConfig::linear_window_m`] /
    /// [`ScanMatchConfig::angular_window_rad`]; the branch-and-bound depth is cut to what such a
    /// window needs (it does not change the lattice optimum, only the work). Default `Some(5.0)`:
    /// a particle's own map and pose are consistent, so only the odometry error of one step
    /// separates its prediction from its match. `None` searches the fixed window of
    /// `scan_match`.
    pub match_window_sigmas: Option<f64>,
    /// Smallest linear half-window with [`Self::match_window_sigmas`] \[m\]. Default 0.1 (two
    /// cells at 5 cm): odometry that is better than its model says still slips.
    pub min_match_window_m: f64,
    /// Smallest angular half-window with [`Self::match_window_sigmas`] \[rad\]. Default 2°.
    pub min_match_window_rad: f64,
    /// Use every `match_beam_stride`-th hit of a scan for the proposal: the scan match, the
    /// lattice scoring and the weights (GMapping's `lskip`; AMCL weights with 30–60 beams).
    /// Every beam is still integrated into the maps. Default 1 (every hit).
    pub match_beam_stride: usize,
    /// Search the scan match's window for the mode of `p(z | m, x) · p(x | x_{t−1}, u)` (the
    /// odometry prediction's Gaussian as a prior, [`crate::scanmatch::match_scan_with_prior`])
    /// instead of `p(z | m, x)` alone. Default true: along a wall or corridor the likelihood
    /// alone is nearly flat, and its lattice optimum lands wherever whole-cell shifts happen to
    /// line the end points up with the map's cells, up to the window's edge; the improved
    /// proposal wants the mode of the product (Grisetti et al. 2007, §IV).
    pub match_with_motion_prior: bool,
}

impl Default for GridSlamConfig {
    fn default() -> Self {
        Self {
            particles: 30,
            grid: GridConfig::default(),
            sensor_model: InverseSensorModel::default(),
            motion: OdometryMotionModel::default(),
            scan_match: ScanMatchConfig { min_score: 0.3, ..ScanMatchConfig::default() },
            likelihood: LikelihoodFieldModel::default(),
            likelihood_max_distance_m: 0.3,
            resample_threshold: 0.5,
            min_travel_m: 0.1,
            min_rotation_rad: 5f64.to_radians(),
            improved_proposal: true,
            match_window_sigmas: Some(5.0),
            min_match_window_m: 0.1,
            min_match_window_rad: 2f64.to_radians(),
            match_beam_stride: 1,
            match_with_motion_prior: true,
        }
    }
}

impl GridSlamConfig {
    /// Checks every parameter, naming the first one out of range.
    pub fn validate(&self) -> Result<(), GridSlamError> {
        let invalid = |name, reason| Err(GridSlamError::InvalidParameter { name, reason });
        if self.particles == 0 {
            return invalid("particles", "must be at least 1".into());
        }
        self.grid.validate()?;
        self.sensor_model.validate()?;
        self.scan_match.validate()?;
        self.likelihood.validate()?;
        let m = &self.motion;
        if !m.alpha.iter().chain(&m.min_std).chain(&m.pose_std).all(|v| v.is_finite() && *v >= 0.0) {
            return invalid("motion", format!("{m:?}: every parameter must be finite and >= 0"));
        }
        if !m.pose_std.iter().all(|&s| s > 0.0) {
            return invalid("motion.pose_std", format!("{:?} must be > 0 (keeps R invertible)", m.pose_std));
        }
        if !(self.likelihood_max_distance_m.is_finite() && self.likelihood_max_distance_m > 0.0) {
            return invalid(
                "likelihood_max_distance_m",
                format!("{} must be finite and > 0", self.likelihood_max_distance_m),
            );
        }
        if !(0.0..=1.0).contains(&self.resample_threshold) {
            return invalid("resample_threshold", format!("{} must be in [0, 1]", self.resample_threshold));
        }
        if !(self.min_travel_m.is_finite() && self.min_travel_m >= 0.0) {
            return invalid("min_travel_m", format!("{} must be finite and >= 0", self.min_travel_m));
        }
        if !(self.min_rotation_rad.is_finite() && self.min_rotation_rad >= 0.0) {
            return invalid("min_rotation_rad", format!("{} must be finite and >= 0", self.min_rotation_rad));
        }
        if self.match_beam_stride == 0 {
            return invalid("match_beam_stride", "must be at least 1".into());
        }
        if let Some(k) = self.match_window_sigmas
            && !(k.is_finite() && k > 0.0)
        {
            return invalid("match_window_sigmas", format!("{k} must be finite and > 0"));
        }
        if !(self.min_match_window_m.is_finite() && self.min_match_window_m >= 0.0) {
            return invalid(
                "min_match_window_m",
                format!("{} must be finite and >= 0", self.min_match_window_m),
            );
        }
        if !(self.min_match_window_rad.is_finite() && self.min_match_window_rad >= 0.0) {
            return invalid(
                "min_match_window_rad",
                format!("{} must be finite and >= 0", self.min_match_window_rad),
            );
        }
        Ok(())
    }
}

/// What can go wrong in [`GridSlam`].
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GridSlamError {
    /// A configuration parameter out of range.
    #[error("invalid grid-SLAM parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// An input pose with NaN or infinite components.
    #[error("{what} ({x}, {y}, {theta}) is not finite")]
    NonFinitePose {
        /// Which input ("odometry_delta", "robot_from_sensor", "initial_pose").
        what: &'static str,
        /// x \[m\].
        x: f64,
        /// y \[m\].
        y: f64,
        /// θ \[rad\].
        theta: f64,
    },
    /// The motion model's process covariance is not positive definite.
    #[error("odometry process covariance is not positive definite")]
    DegenerateMotionNoise,
    /// Every particle's weight is zero or NaN (no particle explains the scan at all).
    #[error("every particle weight is zero or NaN")]
    WeightsDegenerate,
    /// The grid rejected a scan or query.
    #[error("grid: {0}")]
    Grid(#[from] GridError),
    /// The scan matcher rejected its configuration or input.
    #[error("scan match: {0}")]
    ScanMatch(#[from] ScanMatchError),
}

/// One path hypothesis and the map built along it.
#[derive(Debug, Clone)]
pub struct GridParticle {
    /// The particle's current pose.
    pub world_from_robot: Pose2,
    /// The particle's map.
    pub map: OccupancyGrid,
    /// Log of the accumulated importance weight, up to a constant shared by all particles
    /// (normalized so that the largest is 0 after every update).
    pub log_weight: f64,
}

/// The result of a processed update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProcessedUpdate {
    /// `N_eff` of the weights after this update, before any resampling.
    pub effective_sample_size: f64,
    /// Whether the particles were resampled.
    pub resampled: bool,
    /// Particles whose proposal came from a successful scan match.
    pub matched: usize,
    /// The best particle's index after the update.
    pub best_index: usize,
    /// The best particle's epoch after the update (see the module docs).
    pub best_epoch: u64,
}

/// What [`GridSlam::update`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum UpdateOutcome {
    /// The first scan was integrated at the initial pose (composed with the odometry so far).
    FirstScan,
    /// The robot has not moved far enough since the last processed scan: only the odometry
    /// was accumulated.
    Skipped {
        /// Translation accumulated since the last processed scan \[m\].
        pending_translation_m: f64,
        /// Rotation accumulated since the last processed scan \[rad\].
        pending_rotation_rad: f64,
    },
    /// The scan was processed.
    Processed(ProcessedUpdate),
}

/// The grid RBPF. See the module docs.
#[derive(Debug, Clone)]
pub struct GridSlam<R> {
    config: GridSlamConfig,
    particles: Vec<GridParticle>,
    best: usize,
    best_epoch: u64,
    /// Odometry since the last processed scan, `last_from_current` in the robot frame.
    pending: Pose2,
    initialized: bool,
    rng: R,
    weights: Vec<f64>,
    indices: Vec<usize>,
}

fn check_pose(what: &'static str, p: &Pose2) -> Result<(), GridSlamError> {
    if p.is_finite() {
        Ok(())
    } else {
        Err(GridSlamError::NonFinitePose { what, x: p.x, y: p.y, theta: p.theta })
    }
}

impl<R: Rng> GridSlam<R> {
    /// `config.particles` particles at `initial_pose` with empty maps.
    pub fn new(config: GridSlamConfig, initial_pose: Pose2, rng: R) -> Result<Self, GridSlamError> {
        config.validate()?;
        check_pose("initial_pose", &initial_pose)?;
        let map = OccupancyGrid::new(config.grid)?;
        let particle = GridParticle { world_from_robot: initial_pose, map, log_weight: 0.0 };
        Ok(Self {
            particles: vec![particle; config.particles],
            config,
            best: 0,
            best_epoch: 0,
            pending: Pose2::identity(),
            initialized: false,
            rng,
            weights: Vec::new(),
            indices: Vec::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &GridSlamConfig {
        &self.config
    }

    /// Every particle.
    pub fn particles(&self) -> &[GridParticle] {
        &self.particles
    }

    /// Index of the best particle (highest accumulated weight).
    pub fn best_index(&self) -> usize {
        self.best
    }

    /// Changes whenever the best particle becomes one whose map history differs from the
    /// previous best's (module docs): republish every tile then.
    pub fn best_epoch(&self) -> u64 {
        self.best_epoch
    }

    /// The best particle.
    pub fn best_particle(&self) -> &GridParticle {
        &self.particles[self.best]
    }

    /// The best particle's pose, composed with the odometry accumulated since the last
    /// processed scan.
    pub fn pose(&self) -> Pose2 {
        self.best_particle().world_from_robot.compose(&self.pending)
    }

    /// The best particle's map.
    pub fn map(&self) -> &OccupancyGrid {
        &self.best_particle().map
    }

    /// Feeds one odometry increment `previous_from_current` (robot frame) and the scan taken
    /// at the end of it by a sensor mounted at `robot_from_sensor`.
    pub fn update(
        &mut self,
        odometry_delta: &Pose2,
        scan: &Scan,
        robot_from_sensor: &Pose2,
    ) -> Result<UpdateOutcome, GridSlamError> {
        check_pose("odometry_delta", odometry_delta)?;
        check_pose("robot_from_sensor", robot_from_sensor)?;
        scan.validate()?;
        let pending = self.pending.compose(odometry_delta);

        if !self.initialized {
            // Every particle is at the same pose with the same (empty) map: integrate once and
            // share the tiles.
            let pose = self.particles[0].world_from_robot.compose(&pending);
            let mut map = self.particles[0].map.clone();
            map.integrate_scan(&self.config.sensor_model, &pose.compose(robot_from_sensor), scan)?;
            for p in &mut self.particles {
                p.world_from_robot = pose;
                p.map = map.clone();
            }
            self.pending = Pose2::identity();
            self.initialized = true;
            return Ok(UpdateOutcome::FirstScan);
        }

        let translation = pending.x.hypot(pending.y);
        if translation < self.config.min_travel_m && pending.theta.abs() < self.config.min_rotation_rad {
            self.pending = pending;
            return Ok(UpdateOutcome::Skipped {
                pending_translation_m: translation,
                pending_rotation_rad: pending.theta,
            });
        }

        let config = &self.config;
        let models = ProposalModels {
            motion: &config.motion,
            scan_match: &config.scan_match,
            likelihood: &config.likelihood,
            likelihood_max_distance_m: config.likelihood_max_distance_m,
            improved: config.improved_proposal,
            window: config
                .match_window_sigmas
                .map(|k| (k, config.min_match_window_m, config.min_match_window_rad)),
            match_prior: config.match_with_motion_prior,
        };
        let control = odometry::control_of_delta(&pending);
        let points: Vec<_> =
            scan.hit_points_in_sensor().into_iter().step_by(config.match_beam_stride).collect();
        // Particles copied from one another by resampling (same pose, same tile storage) have the
        // same plan: compute it once per group, at the group's first particle.
        let particles = &self.particles;
        let mut group_leaders: Vec<usize> = Vec::new();
        let group_of: Vec<usize> = (0..particles.len())
            .map(|i| {
                let p = &particles[i];
                group_leaders
                    .iter()
                    .position(|&j| {
                        particles[j].world_from_robot == p.world_from_robot
                            && particles[j].map.shares_storage_with(&p.map)
                    })
                    .unwrap_or_else(|| {
                        group_leaders.push(i);
                        group_leaders.len() - 1
                    })
            })
            .collect();
        // The plans are deterministic and independent: compute them in parallel; the first error
        // in particle order is the one reported, as a sequential loop would.
        let plans: Vec<Plan> = group_leaders
            .par_iter()
            .map(|&i| {
                let p = &particles[i];
                make_plan(&models, &p.map, scan, &points, robot_from_sensor, &p.world_from_robot, &control)
            })
            .collect::<Vec<_>>()
            .into_iter()
            .collect::<Result<_, _>>()?;
        // Random draws in particle order, so that the result does not depend on the thread count.
        let drawn: Vec<(Pose2, Option<f64>)> = particles
            .iter()
            .zip(&group_of)
            .map(|(p, &g)| draw(&plans[g], &models, &p.world_from_robot, &control, &mut self.rng))
            .collect();
        let log_weight_increments: Vec<f64> = particles
            .par_iter()
            .zip(&drawn)
            .map(|(p, (pose, increment))| match increment {
                Some(increment) => Ok(*increment),
                None => motion_prior_log_likelihood(&models, &p.map, scan, &points, robot_from_sensor, pose),
            })
            .collect::<Vec<_>>()
            .into_iter()
            .collect::<Result<_, _>>()?;
        // Mark every particle's scan before writing any, so that a rejected scan changes no map.
        let marks: Vec<ScanMarks> = particles
            .par_iter()
            .zip(&drawn)
            .map(|(p, (pose, _))| {
                p.map.can_write()?;
                p.map.mark_scan(&config.sensor_model, &pose.compose(robot_from_sensor), scan)
            })
            .collect::<Vec<_>>()
            .into_iter()
            .collect::<Result<_, GridError>>()?;
        let matched = drawn.iter().filter(|(_, increment)| increment.is_some()).count();
        self.particles.par_iter_mut().zip(drawn.par_iter().zip(&log_weight_increments).zip(&marks)).for_each(
            |(particle, (((pose, _), increment), marks))| {
                particle.world_from_robot = *pose;
                particle.log_weight += increment;
                particle
                    .map
                    .apply_scan_marks(marks)
                    .expect("marked for this grid, whose revisions were checked (can_write)");
            },
        );
        let next = &mut self.particles;

        let log_weights: Vec<f64> = next.iter().map(|p| p.log_weight).collect();
        normalize_log_weights(&log_weights, &mut self.weights).ok_or(GridSlamError::WeightsDegenerate)?;
        let max_log_weight = log_weights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        for p in next.iter_mut() {
            p.log_weight -= max_log_weight;
        }
        let n_eff = effective_sample_size(&self.weights);

        // The best particle: the current one unless another is strictly heavier.
        let mut best = self.best;
        for (i, p) in next.iter().enumerate() {
            if p.log_weight > next[best].log_weight {
                best = i;
            }
        }
        let mut best_epoch = self.best_epoch + u64::from(best != self.best);

        let resampled = n_eff < self.config.resample_threshold * self.config.particles as f64;
        if resampled {
            let u0 = self.rng.random_range(0.0..1.0 / self.config.particles as f64);
            systematic_resample(&self.weights, u0, &mut self.indices);
            let resampled_particles = resample_particles(std::mem::take(next), &self.indices);
            // The best particle has the largest weight, ≥ 1/N, so systematic resampling keeps at
            // least one copy; the output is sorted, so its first copy is at the first match.
            match self.indices.iter().position(|&i| i == best) {
                Some(first_copy) => best = first_copy,
                None => {
                    best = 0;
                    best_epoch += 1;
                }
            }
            *next = resampled_particles;
        }

        self.best = best;
        self.best_epoch = best_epoch;
        self.pending = Pose2::identity();
        Ok(UpdateOutcome::Processed(ProcessedUpdate {
            effective_sample_size: n_eff,
            resampled,
            matched,
            best_index: best,
            best_epoch,
        }))
    }
}

/// The particles `indices` selects (sorted, as [`systematic_resample`] returns them), at weight 0.
///
/// Each survivor's last copy takes the particle itself and only the other copies clone it, and
/// the clones and the drops of the particles not drawn run on rayon's pool. A map clone copies
/// one pointer per tile (and its tree); cloning every copy on the caller's thread while the pool
/// waited took that thread from 6.8 % to 10.4 % of a two-thread run's samples on the intel log.
fn resample_particles(particles: Vec<GridParticle>, indices: &[usize]) -> Vec<GridParticle> {
    debug_assert!(indices.is_sorted(), "systematic resampling returns sorted indices");
    let last_copy = |k: usize| indices.get(k + 1) != Some(&indices[k]);
    let clones: Vec<GridParticle> = (0..indices.len())
        .into_par_iter()
        .filter(|&k| !last_copy(k))
        .map(|k| particles[indices[k]].clone())
        .collect();
    let mut clones = clones.into_iter();
    let mut taken: Vec<Option<GridParticle>> = particles.into_iter().map(Some).collect();
    let out = (0..indices.len())
        .map(|k| {
            let particle = if last_copy(k) {
                taken[indices[k]].take().expect("a particle's last copy takes it once")
            } else {
                clones.next().expect("one clone per copy that is not the last")
            };
            GridParticle { log_weight: 0.0, ..particle }
        })
        .collect();
    taken.into_par_iter().for_each(drop);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{CellIndex, GridConfig};

    #[test]
    fn resampling_moves_survivors_and_clones_only_their_other_copies() {
        let particles: Vec<GridParticle> = (0..5)
            .map(|i| {
                let mut map = OccupancyGrid::new(GridConfig::default()).unwrap();
                map.add_log_odds(&[(CellIndex::new(i, 0), 1.0)]).unwrap();
                GridParticle { world_from_robot: Pose2::new(f64::from(i), 0.0, 0.0), map, log_weight: -1.5 }
            })
            .collect();
        let expected: Vec<(Pose2, OccupancyGrid)> =
            particles.iter().map(|p| (p.world_from_robot, p.map.clone())).collect();
        let indices = [0, 0, 2, 3, 3, 3];
        let out = resample_particles(particles, &indices);
        assert_eq!(out.len(), indices.len());
        for (p, &i) in out.iter().zip(&indices) {
            assert_eq!(p.world_from_robot, expected[i].0);
            assert!(p.map.shares_storage_with(&expected[i].1), "copy of particle {i} holds its tiles");
            assert_eq!(p.log_weight, 0.0);
        }
    }
}
