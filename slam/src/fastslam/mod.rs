//! FastSLAM 1.0 and 2.0: Rao-Blackwellized particle filters for landmark SLAM.
//!
//! The posterior factors into a distribution over the robot's path and, given the path,
//! independent landmark posteriors (Murphy 1999; the "Rao-Blackwellization for SLAM" slides of
//! the CSE-571 notes, `../shared/seeds/003_*.txt`, and the "Structured generative model" slide
//! of Thrun's tutorial, `../shared/seeds/000_*.txt`):
//! `p(x_{1:t}, m | z, u) = p(x_{1:t} | z, u) Π_n p(m_n | x_{1:t}, z, u)`.
//! Each particle is one path hypothesis — only its current pose is kept, as past poses are
//! never revised — with one 2×2 EKF per landmark, stored in a tree shared between particles
//! ([`tree`]).
//!
//! # The two variants
//! - **FastSLAM 1.0** (Montemerlo, Thrun, Koller, Wegbreit, AAAI 2002): [`Estimator::predict`]
//!   samples each particle's pose from the motion model — control noise drawn from
//!   [`VelocityMotionModel::control_covariance`] and pushed through the exact motion, plus the
//!   additive pose noise — and [`Estimator::update`] weights it by
//!   `Π_j N(ν_j; 0, H_m Σ_m H_mᵀ + Q)` and updates the observed landmarks' EKFs at that pose.
//! - **FastSLAM 2.0** (Montemerlo, Thrun, Koller, Wegbreit, IJCAI 2003): the pose is sampled
//!   from a proposal that also conditions on the current measurements, which matters when the
//!   sensor is much more accurate than the motion (CSE-571: "Especially useful if an accurate
//!   sensor is used"). `predict` only propagates each particle's Gaussian motion prior
//!   `N(x̂, R)` (`x̂ ← g(x̂, u)`, `R ← G R Gᵀ + process_covariance`, accumulated over several
//!   predictions); `update` refines it with each observation of a known landmark in turn
//!   (`Σ_x = [H_xᵀ Q_j⁻¹ H_x + Σ_x⁻¹]⁻¹`,
//!   `μ_x = Σ_x H_xᵀ Q_j⁻¹ (z − ẑ) + μ_x`, `Q_j = Q + H_m Σ_m H_mᵀ`), multiplies the weight by
//!   `N(z_j; ẑ_j, H_x Σ_x H_xᵀ + H_m Σ_m H_mᵀ + Q)`, samples the pose from the final Gaussian
//!   and then updates the landmarks at the sampled pose. With a zero prior covariance this *is*
//!   FastSLAM 1.0; the code path is shared.
//!
//! New landmarks are initialized from the sampled pose with the inverse sensor model and
//! multiply the weight by the new-landmark likelihood `p0`
//! ([`FastSlamConfig::new_landmark_likelihood`]), as in Montemerlo and Thrun, "Simultaneous
//! localization and mapping with unknown data association using FastSLAM" (ICRA 2003) and
//! Probabilistic Robotics Table 13.3.
//!
//! # Data association, per particle
//! An [`Observation`] with `id: Some(id)` is used as landmark `id` by every particle (known
//! correspondences; `id` must be below [`FastSlamConfig::first_anonymous_id`]). Anonymous
//! observations are associated *by each particle against its own map*, so the robot's pose
//! error is factored out of the decision and different particles may decide differently
//! (CSE-571 "Per-particle data association": "Decisions on a per-particle basis"; Montemerlo
//! and Thrun, ICRA 2003). Per particle:
//! 1. Known-id observations first: in FastSLAM 2.0 they sharpen the proposal under which the
//!    anonymous ones are then associated.
//! 2. The candidates of an anonymous observation are the particle's landmarks near its implied
//!    point (a spatial hash over landmark slots shared by all particles), each with the
//!    likelihood `p_n = N(ν_n; 0, H_x Σ_x H_xᵀ + Q_n)` under the current proposal (`Σ_x = 0`
//!    in FastSLAM 1.0); "unexplained" (a new landmark, or clutter) has likelihood `p0`.
//!    Observations are taken most confident first (by their best candidate's likelihood), so
//!    that a clutter point next to a landmark cannot claim it before that landmark's own,
//!    better matching detection.
//! 3. [`DataAssociation::MaximumLikelihood`] picks the most likely hypothesis and multiplies
//!    the weight by its likelihood; [`DataAssociation::Sampled`] draws one with probability
//!    `p / Σ p` and multiplies the weight by `Σ p` (the correspondence marginalized, so the
//!    weight stays a proper importance ratio). The CSE-571 notes list both ("Pick the most
//!    probable match / Pick a random association weighted by the observation likelihoods / If
//!    the probability for an assignment is too low, generate a new landmark").
//! 4. A landmark takes at most one anonymous observation per scan, none if a known-id
//!    observation of the scan claimed it. An unexplained observation starts a new landmark only
//!    if no landmark of the particle is near it (likelihood ≥ `p0`, or squared Mahalanobis
//!    distance ≤ [`FastSlamConfig::new_landmark_gate_chi2`]) and it is distinguishable from the
//!    landmarks started from the same scan; otherwise it is treated as clutter (the same rules
//!    as [`crate::association::associate`]'s "between gates", "conflict" and "duplicate in
//!    scan").
//! 5. A *tentative* candidate that by now cannot be told apart from another candidate landmark
//!    by this sensor (`Δμᵀ (Σ_a + Σ_b + G_z Q G_zᵀ)⁻¹ Δμ ≤ new_landmark_gate_chi2`) is deleted
//!    as a duplicate — the rule of 4 applied again after the estimates have moved (typically a
//!    landmark started from clutter beside a real one, which then attracts the real one's
//!    noisier detections).
//!
//! Ids of anonymous landmarks count up from `first_anonymous_id`; all particles that start a
//! landmark from the same observation give it the same id, so ids stay meaningful across
//! particles and through resampling.
//!
//! # Existence counters (removal of spurious landmarks)
//! Every landmark carries a counter (Probabilistic Robotics Table 13.3; Montemerlo and Thrun
//! 2003, "feature elimination"): an anonymous landmark starts at
//! [`FastSlamConfig::tentative_initial_count`], gains 1 when the particle associates an
//! observation with it and loses 1 when it should have been seen — its predicted measurement
//! from the particle's pose lies within [`FastSlamConfig::sensor_max_range_m`] and
//! [`FastSlamConfig::sensor_fov_rad`] — but was not; it is deleted when the counter drops below
//! 0. A landmark whose counter reaches [`FastSlamConfig::tentative_confirm_count`] is
//! *confirmed* and no longer subject to deletion (so a long occlusion cannot erase a
//! well-established landmark). Landmarks with known ids are confirmed from the start. A
//! tentative landmark that leaves the sensor's view before its counter could drop is deleted
//! once no particle has re-observed it for [`FastSlamConfig::tentative_timeout_updates`]
//! updates.
//!
//! # Weights and resampling
//! Log-weights are accumulated (kept with maximum 0, so no underflow however peaked the
//! likelihoods) and the particles are resampled with low-variance (systematic) resampling
//! only when `N_eff = 1 / Σ wᵢ² < resample_threshold · M` ([`resample`]).
//!
//! # Outputs
//! - [`Estimator::pose`]: the weighted mean of the particles (circular mean for θ) — the
//!   minimum mean-square-error estimate; [`Estimator::pose_covariance`] the weighted sample
//!   covariance (plus, in FastSLAM 2.0 between a prediction and the next update, the weighted
//!   mean of the particles' motion-prior covariances). [`FastSlam::best_pose`] gives the best
//!   particle's pose instead.
//! - The map ([`Estimator::landmarks`], [`Estimator::landmark`], ...) is the **best
//!   particle's** — the one with the highest weight; after resampling (uniform weights) the
//!   descendant of the previous best — since a mixture of maps with different data
//!   associations has no meaningful mean. This is what an agent sends to the server.
//! - [`Estimator::take_changed`]: exactly the ids whose Gaussian in the best particle differs
//!   from the one seen at the previous call (or which appeared or disappeared), found by
//!   diffing the two tree versions — subtrees they share are skipped, so the cost is
//!   O(changes · log N). Keeping the previous version for this pins at most one extra tree.
//! - [`Estimator::update`]'s report describes the best particle's associations.
//!
//! # Cost and memory
//! One update costs O(M · K · log N) for K observations of known landmarks: the map size
//! enters only through the tree depth (`fastslam` bench: M = 100, 7 observations,
//! 0.24–0.34 ms per step at N = 500, 5,000 and 50,000 alike). Anonymous observations add a
//! spatial-hash query per observation and particle. Copying a particle on resampling copies one root index; the
//! memory of M maps is that of one map plus the paths and landmarks the particles changed
//! since their lineages split ([`tree`]; [`FastSlam::tree_stats`]).
//!
//! # Errors
//! Inputs are validated before anything is drawn or changed: an `Err` for a bad control, time
//! step or observation leaves the filter — including its random number generator —
//! untouched. The update itself is staged (new poses, landmark values and weights are
//! computed and checked for finiteness before the trees are written), so a numeric failure
//! on validated but absurd inputs (e.g. a range of 1e200 m) also leaves the estimate unchanged;
//! only the generator has then advanced.

mod index;
mod particle;
pub mod resample;
pub mod tree;

use crate::error::SlamError;
use crate::estimator::{
    Association, Estimator, LandmarkEstimate, LandmarkId, Observation, UpdateReport, VelocityControl,
};
use crate::geometry::{Pose2, wrap_angle};
use crate::measurement::{MIN_RANGE_M, RangeBearingModel};
use crate::motion::VelocityMotionModel;
use index::SlotIndex;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use particle::{
    Particle, initialize_landmark, lambda_max2, linearize, log_gaussian2, predictive_log_likelihood,
    refine_proposal, sample_gaussian3, update_landmark,
};
use rand::Rng;
use rand_distr::StandardNormal;
use std::collections::HashMap;
use std::f64::consts::TAU;
pub use tree::{Landmark, LandmarkTree, Root, TreeStats};

/// Which FastSLAM.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FastSlamVariant {
    /// FastSLAM 1.0: poses sampled from the motion model (Montemerlo et al. 2002).
    V1,
    /// FastSLAM 2.0: poses sampled from a proposal conditioned on the measurements
    /// (Montemerlo et al. 2003).
    #[default]
    V2,
}

/// How each particle chooses the landmark an anonymous observation came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DataAssociation {
    /// The most likely landmark, or "unexplained" if `p0` beats every landmark.
    #[default]
    MaximumLikelihood,
    /// A landmark (or "unexplained") drawn in proportion to the likelihoods.
    Sampled,
}

/// Configuration of [`FastSlam`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FastSlamConfig {
    /// Motion model and its noise.
    pub motion: VelocityMotionModel,
    /// Landmark sensor model and its noise.
    pub sensor: RangeBearingModel,
    /// Start pose, `map_from_robot`.
    pub initial_pose: Pose2,
    /// Covariance of the start pose `[x, y, θ]`; the particles are drawn from it. Zero (the
    /// default) means a known start, which fixes the map frame.
    pub initial_pose_cov: Matrix3<f64>,
    /// Number of particles M, in `1..=2^24`. Default 100.
    pub particles: usize,
    /// FastSLAM 1.0 or 2.0. Default 2.0.
    pub variant: FastSlamVariant,
    /// Resample when `N_eff / M` falls below this, in `[0, 1]` (0: never). Default 0.5.
    pub resample_threshold: f64,
    /// Likelihood `p0` of the "unexplained" hypothesis (a new landmark or clutter), a density
    /// in measurement space [1/(m·rad)]: an anonymous observation no landmark explains with a
    /// higher likelihood `N(ν; 0, S)` is unexplained — it multiplies the weight by `p0` and
    /// starts a new landmark unless one is too near ([`Self::new_landmark_gate_chi2`]). Read it
    /// as the density of unexplained detections, e.g. (new landmarks + clutter per scan) /
    /// (sensor footprint `max_range · fov`). Default 0.01.
    pub new_landmark_likelihood: f64,
    /// An anonymous observation that no landmark explains better than `p0` starts a new
    /// landmark only if its squared Mahalanobis distance `νᵀ S⁻¹ ν` to every landmark of the
    /// particle exceeds this (χ², 2 dof); nearer, a landmark started from it could not be told
    /// apart from the existing one, and the observation is treated as clutter (as
    /// [`crate::association::AssociationConfig::new_landmark_chi2`]). Default 25.
    pub new_landmark_gate_chi2: f64,
    /// Maximum-likelihood or sampled association of anonymous observations.
    pub association: DataAssociation,
    /// Range beyond which the sensor does not see \[m\]: landmarks within it (and within the
    /// field of view) that are not observed count as missed. May be `+∞`. Default 10 m.
    pub sensor_max_range_m: f64,
    /// Full angular width of the field of view, centred straight ahead, in `(0, 2π]` \[rad\].
    /// Default 2π.
    pub sensor_fov_rad: f64,
    /// Existence counter of a landmark started from an anonymous observation. Default 1.
    pub tentative_initial_count: i32,
    /// A landmark whose counter reaches this is confirmed (never deleted); below it, it is
    /// tentative. Must be ≥ 1. Default 3.
    pub tentative_confirm_count: i32,
    /// A landmark started from an anonymous observation is deleted from every particle in
    /// which it is still tentative once no particle has associated an observation with it for
    /// this many updates — it left the sensor's view before its counter could drop (as
    /// [`crate::association::AssociationConfig::tentative_timeout_updates`]). Must be ≥ 1.
    /// Default 20.
    pub tentative_timeout_updates: u32,
    /// Estimator-assigned landmark ids start here and count up; known ids must lie below.
    /// Default 2³¹ (as [`crate::association::AssociationConfig`]).
    pub first_anonymous_id: LandmarkId,
    /// Added to the Euclidean candidate-search radius of anonymous observations, to cover
    /// the nonlinearity of the measurement model \[m\]. Default 1 m.
    pub search_slack_m: f64,
    /// Cell size of the spatial hash over landmarks \[m\]. Default 5 m.
    pub grid_cell_m: f64,
}

impl Default for FastSlamConfig {
    fn default() -> Self {
        Self {
            motion: VelocityMotionModel::default(),
            sensor: RangeBearingModel::default(),
            initial_pose: Pose2::identity(),
            initial_pose_cov: Matrix3::zeros(),
            particles: 100,
            variant: FastSlamVariant::V2,
            resample_threshold: 0.5,
            new_landmark_likelihood: 0.01,
            new_landmark_gate_chi2: 25.0,
            association: DataAssociation::MaximumLikelihood,
            sensor_max_range_m: 10.0,
            sensor_fov_rad: TAU,
            tentative_initial_count: 1,
            tentative_confirm_count: 3,
            tentative_timeout_updates: 20,
            first_anonymous_id: 1 << 31,
            search_slack_m: 1.0,
            grid_cell_m: 5.0,
        }
    }
}

fn invalid(name: &'static str, reason: String) -> SlamError {
    SlamError::InvalidParameter { name, reason }
}

impl FastSlamConfig {
    /// Checks every parameter (ranges documented on the fields; `initial_pose_cov` finite,
    /// symmetric, positive semidefinite).
    pub fn validate(&self) -> Result<(), SlamError> {
        self.motion.validate()?;
        self.sensor.validate()?;
        if !self.initial_pose.is_finite() {
            return Err(invalid("initial_pose", "must be finite".into()));
        }
        let p0 = self.initial_pose_cov;
        let scale = p0.abs().max().max(f64::MIN_POSITIVE);
        if !p0.iter().all(|v| v.is_finite())
            || (p0 - p0.transpose()).abs().max() > 1e-12 * scale
            || p0.symmetric_eigenvalues().min() < -1e-12 * scale
        {
            return Err(invalid(
                "initial_pose_cov",
                "must be finite, symmetric and positive semidefinite".into(),
            ));
        }
        // Node reference counts are u32 and bounded by the number of tree versions (M + 1).
        if self.particles == 0 || self.particles > 1 << 24 {
            return Err(invalid("particles", format!("{} must be in 1..=2^24", self.particles)));
        }
        if !(0.0..=1.0).contains(&self.resample_threshold) {
            return Err(invalid(
                "resample_threshold",
                format!("{} must be in [0, 1]", self.resample_threshold),
            ));
        }
        if !(self.new_landmark_likelihood.is_finite() && self.new_landmark_likelihood > 0.0) {
            return Err(invalid(
                "new_landmark_likelihood",
                format!("{} must be finite and > 0", self.new_landmark_likelihood),
            ));
        }
        if !(self.new_landmark_gate_chi2.is_finite() && self.new_landmark_gate_chi2 >= 0.0) {
            return Err(invalid(
                "new_landmark_gate_chi2",
                format!("{} must be finite and >= 0", self.new_landmark_gate_chi2),
            ));
        }
        if self.sensor_max_range_m.is_nan() || self.sensor_max_range_m <= 0.0 {
            return Err(invalid("sensor_max_range_m", format!("{} must be > 0", self.sensor_max_range_m)));
        }
        if !(self.sensor_fov_rad > 0.0 && self.sensor_fov_rad <= TAU) {
            return Err(invalid("sensor_fov_rad", format!("{} must be in (0, 2π]", self.sensor_fov_rad)));
        }
        if self.tentative_initial_count < 0 || self.tentative_confirm_count < 1 {
            return Err(invalid(
                "tentative_initial_count / tentative_confirm_count",
                format!(
                    "{} must be >= 0 and {} >= 1",
                    self.tentative_initial_count, self.tentative_confirm_count
                ),
            ));
        }
        if self.tentative_timeout_updates == 0 {
            return Err(invalid("tentative_timeout_updates", "must be >= 1".into()));
        }
        if !(self.search_slack_m.is_finite() && self.search_slack_m >= 0.0) {
            return Err(invalid(
                "search_slack_m",
                format!("{} must be finite and >= 0", self.search_slack_m),
            ));
        }
        if !(self.grid_cell_m.is_finite() && self.grid_cell_m > 0.0) {
            return Err(invalid("grid_cell_m", format!("{} must be finite and > 0", self.grid_cell_m)));
        }
        Ok(())
    }
}

/// How one particle used one observation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    /// Not used.
    Rejected,
    /// A landmark the particle had before this update.
    Existing(u32),
    /// A landmark the particle starts (or, for a repeated known id, started) in this update.
    Fresh(u32),
}

/// One particle's staged update.
#[derive(Debug, Default)]
struct Outcome {
    pose: Pose2,
    log_likelihood: f64,
    /// Landmark writes in order; `None` deletes.
    writes: Vec<(u32, Option<Landmark>)>,
    /// Per observation.
    targets: Vec<Target>,
}

/// Slots created by this update, shared by all particles.
#[derive(Debug)]
struct SlotPlanner {
    /// Slot number of the first planned slot (the number of slots before the update).
    base: u32,
    /// Id and spatial-index anchor of each planned slot.
    planned: Vec<(LandmarkId, Vector2<f64>)>,
    /// Slot started from each anonymous observation, once some particle started it.
    from_observation: Vec<Option<u32>>,
    next_anonymous_id: LandmarkId,
}

impl SlotPlanner {
    fn plan(&mut self, id: LandmarkId, anchor: Vector2<f64>) -> Result<u32, SlamError> {
        let slot = u32::try_from(self.base as usize + self.planned.len())
            .ok()
            .filter(|&s| s != tree::EMPTY)
            .ok_or_else(|| invalid("landmarks", "landmark slots exhausted".into()))?;
        self.planned.push((id, anchor));
        Ok(slot)
    }

    fn anonymous(&mut self, obs: usize, anchor: Vector2<f64>) -> Result<u32, SlamError> {
        if let Some(slot) = self.from_observation[obs] {
            return Ok(slot);
        }
        let id = self.next_anonymous_id;
        self.next_anonymous_id = id
            .checked_add(1)
            .ok_or_else(|| invalid("first_anonymous_id", "estimator-assigned ids exhausted".into()))?;
        let slot = self.plan(id, anchor)?;
        self.from_observation[obs] = Some(slot);
        Ok(slot)
    }
}

/// A landmark that may explain an anonymous observation.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    slot: u32,
    landmark: Landmark,
    /// `ln N(ν; 0, S)`.
    log_likelihood: f64,
    /// `νᵀ S⁻¹ ν`.
    mahalanobis_sq: f64,
}

/// Everything one particle's update reads besides the particle itself.
struct Scan<'a> {
    config: &'a FastSlamConfig,
    tree: &'a LandmarkTree,
    index: &'a SlotIndex,
    slot_ids: &'a [LandmarkId],
    observations: &'a [Observation],
    /// Slot of each known-id observation (existing or planned).
    known_slots: &'a [Option<u32>],
    /// Indices of the anonymous observations with a usable range.
    anonymous: &'a [usize],
    ln_p0: f64,
    /// No candidate beyond this squared Mahalanobis distance can matter (see `FastSlam::update`).
    d2_reach: f64,
    /// Largest eigenvalue of any landmark covariance ever stored [m²].
    max_landmark_var: f64,
    /// Whether any landmark could be deleted (anonymous landmarks exist).
    negative_evidence: bool,
}

fn numeric(what: &'static str) -> SlamError {
    SlamError::NotPositiveDefinite(what)
}

impl Scan<'_> {
    /// The particle's landmark at `slot` as staged so far in `out`.
    fn view(&self, root: &Root, out: &Outcome, slot: u32) -> Option<Landmark> {
        match out.writes.iter().rev().find(|w| w.0 == slot) {
            Some(&(_, staged)) => staged,
            None => self.tree.get(root, slot),
        }
    }

    fn is_anonymous_slot(&self, slot: u32) -> bool {
        self.slot_ids.get(slot as usize).is_some_and(|&id| id >= self.config.first_anonymous_id)
    }

    /// Every landmark of the particle that could explain the anonymous measurement `z` under
    /// the pose belief `N(mean, cov)`, with its predictive log-likelihood, into `out`. Returns
    /// the implied point `g(μ_x, z)` and its sensor covariance `G_z Q G_zᵀ`.
    fn candidates(
        &self,
        root: &Root,
        mean: &Vector3<f64>,
        cov: &Matrix3<f64>,
        z: &crate::estimator::RangeBearing,
        scratch: &mut Vec<u32>,
        out: &mut Vec<Candidate>,
    ) -> (Vector2<f64>, Matrix2<f64>) {
        let sensor = &self.config.sensor;
        let pose = Pose2::from_vector(mean);
        let point = sensor.inverse(&pose, z);
        let (g_x, g_z) = sensor.inverse_jacobians(&pose, z);
        let sensor_cov = g_z * sensor.noise() * g_z.transpose();
        // A landmark's estimate m and the implied point g(x, z) differ with covariance
        // Σ_m + G_x Σ_x G_xᵀ + G_z Q G_zᵀ (linearized, G_x = −H_m⁻¹ H_x): its largest
        // eigenvalue bounds the Euclidean distance at squared Mahalanobis distance d2_reach.
        let spread =
            self.max_landmark_var + lambda_max2(&(g_x * cov * g_x.transpose())) + lambda_max2(&sensor_cov);
        let radius = (self.d2_reach * spread.max(0.0)).sqrt() + self.config.search_slack_m;
        scratch.clear();
        self.index.near(&point, radius, scratch);
        out.clear();
        for &slot in scratch.iter() {
            let Some(lm) = self.tree.get(root, slot) else { continue };
            let Some(lin) = linearize(sensor, &pose, &lm, z) else { continue };
            if let Some((log_likelihood, mahalanobis_sq)) = predictive_log_likelihood(&lin, cov) {
                out.push(Candidate { slot, landmark: lm, log_likelihood, mahalanobis_sq });
            }
        }
        (point, sensor_cov)
    }

    /// Deletes tentative landmarks among `candidates` that cannot be told apart from another
    /// candidate landmark by this sensor: `Δμᵀ (Σ_a + Σ_b + G_z Q G_zᵀ)⁻¹ Δμ ≤
    /// new_landmark_gate_chi2` with `G_z Q G_zᵀ` the measurement noise in the map frame here
    /// (`sensor_cov`) — the rule that keeps a new landmark from being started next to an
    /// existing one, applied again once the estimates have moved. The typical case is a
    /// landmark started from clutter (or a noisy detection) beside a real one, which then
    /// attracts the real one's noisier detections. Of two such landmarks the one with the
    /// lower existence counter (then: the younger) is deleted, unless it was already used in
    /// this scan.
    fn remove_duplicates(
        &self,
        candidates: &mut Vec<Candidate>,
        sensor_cov: &Matrix2<f64>,
        used: &[u32],
        removed: &mut Vec<u32>,
        out: &mut Outcome,
    ) {
        let confirm = self.config.tentative_confirm_count;
        let rank = |c: &Candidate| (c.landmark.existence, std::cmp::Reverse(c.slot));
        let mut k = 0;
        while k < candidates.len() {
            let b = candidates[k];
            let duplicate = b.landmark.existence < confirm
                && !used.contains(&b.slot)
                && candidates.iter().any(|a| {
                    let d = a.landmark.mean - b.landmark.mean;
                    a.slot != b.slot
                        && rank(a) > rank(&b)
                        && (a.landmark.cov + b.landmark.cov + sensor_cov)
                            .try_inverse()
                            .is_some_and(|inv| d.dot(&(inv * d)) <= self.config.new_landmark_gate_chi2)
                });
            if duplicate {
                removed.push(b.slot);
                out.writes.push((b.slot, None));
                candidates.remove(k);
            } else {
                k += 1;
            }
        }
    }

    /// Stages one particle's update into `out` (cleared first); see the module documentation.
    fn process<R: Rng + ?Sized>(
        &self,
        particle: &Particle,
        rng: &mut R,
        planner: &mut SlotPlanner,
        out: &mut Outcome,
        scratch: &mut Vec<u32>,
    ) -> Result<(), SlamError> {
        let config = self.config;
        let sensor = &config.sensor;
        let q = sensor.noise();
        let root = &particle.root;
        let n = self.observations.len();
        out.writes.clear();
        out.targets.clear();
        out.targets.resize(n, Target::Rejected);
        let mut refined = vec![false; n];
        let mut used: Vec<u32> = Vec::new();
        let mut mean = particle.pose.to_vector();
        let mut cov = particle.prior_cov;
        let mut log_l = 0.0;

        // Known correspondences: the first observation of a landmark the particle has refines
        // the proposal (FastSLAM 2.0; a no-op with the zero prior of FastSLAM 1.0).
        for (i, obs) in self.observations.iter().enumerate() {
            let Some(slot) = self.known_slots[i] else { continue };
            match self.tree.get(root, slot) {
                Some(lm) if !used.contains(&slot) => {
                    let Some(lin) = linearize(sensor, &Pose2::from_vector(&mean), &lm, &obs.z) else {
                        continue;
                    };
                    log_l +=
                        refine_proposal(&mut mean, &mut cov, &lin).ok_or(numeric("FastSLAM proposal"))?;
                    refined[i] = true;
                    out.targets[i] = Target::Existing(slot);
                }
                Some(_) => out.targets[i] = Target::Existing(slot),
                None => out.targets[i] = Target::Fresh(slot),
            }
            used.push(slot);
        }

        // Unknown correspondences, per particle, under the current proposal. Most confident
        // first: the observations are ordered by their best candidate's likelihood (so that a
        // clutter point next to a landmark cannot claim it before the landmark's own, better
        // matching detection does), then associated one by one, each refining the proposal.
        let mut new_points: Vec<(Vector2<f64>, Matrix2<f64>)> = Vec::new();
        let mut candidates: Vec<Candidate> = Vec::new();
        let mut order: Vec<(usize, f64)> = Vec::with_capacity(self.anonymous.len());
        for &i in self.anonymous {
            self.candidates(root, &mean, &cov, &self.observations[i].z, scratch, &mut candidates);
            order.push((i, candidates.iter().map(|c| c.log_likelihood).fold(f64::NEG_INFINITY, f64::max)));
        }
        order.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let mut removed: Vec<u32> = Vec::new();
        for &(i, _) in &order {
            let z = &self.observations[i].z;
            let (point, sensor_cov) = self.candidates(root, &mean, &cov, z, scratch, &mut candidates);
            candidates.retain(|c| !removed.contains(&c.slot));
            self.remove_duplicates(&mut candidates, &sensor_cov, &used, &mut removed, out);
            // Some landmark explains the observation at least as well as "unexplained" does, or
            // is too close to be told apart from a landmark started from it.
            let near_landmark = candidates
                .iter()
                .any(|c| c.log_likelihood >= self.ln_p0 || c.mahalanobis_sq <= config.new_landmark_gate_chi2);
            candidates.retain(|c| !used.contains(&c.slot));
            // The chosen landmark (None: unexplained) and the observation's weight factor.
            let (chosen, factor) = match config.association {
                DataAssociation::MaximumLikelihood => {
                    match candidates.iter().max_by(|a, b| a.log_likelihood.total_cmp(&b.log_likelihood)) {
                        Some(c) if c.log_likelihood >= self.ln_p0 => (Some(c.slot), c.log_likelihood),
                        _ => (None, self.ln_p0),
                    }
                }
                DataAssociation::Sampled => {
                    let max = candidates.iter().map(|c| c.log_likelihood).fold(self.ln_p0, f64::max);
                    let total: f64 = (self.ln_p0 - max).exp()
                        + candidates.iter().map(|c| (c.log_likelihood - max).exp()).sum::<f64>();
                    let mut u = rng.random::<f64>() * total;
                    let chosen = candidates.iter().find_map(|c| {
                        u -= (c.log_likelihood - max).exp();
                        (u < 0.0).then_some(c.slot)
                    });
                    (chosen, max + total.ln())
                }
            };
            log_l += factor;
            if let Some(slot) = chosen {
                let pose = Pose2::from_vector(&mean);
                let lm = self.tree.get(root, slot).expect("candidate is in the particle's map");
                let lin = linearize(sensor, &pose, &lm, z).expect("candidate was linearized");
                // For ML, `factor` is exactly this step's predictive likelihood.
                refine_proposal(&mut mean, &mut cov, &lin).ok_or(numeric("FastSLAM proposal"))?;
                refined[i] = true;
                used.push(slot);
                out.targets[i] = Target::Existing(slot);
                continue;
            }
            // Unexplained. It starts a landmark only if it is far from every landmark — near
            // one (whose landmark another observation of this scan took, or which is close but
            // not likely enough) it is clutter, as rules 2 and 5 of `association::associate` —
            // and distinguishable from the landmarks started from this scan so far (rule 6).
            let duplicate = new_points.iter().any(|(p, c)| {
                let d = point - p;
                (sensor_cov + c)
                    .try_inverse()
                    .is_some_and(|inv| d.dot(&(inv * d)) <= config.new_landmark_gate_chi2)
            });
            if !near_landmark && !duplicate {
                new_points.push((point, sensor_cov));
                out.targets[i] = Target::Fresh(planner.anonymous(i, point)?);
            }
        }

        // Sample the pose (FastSLAM 2.0: from the proposal; 1.0: it already is a sample).
        let pose = Pose2::from_vector(&sample_gaussian3(rng, &mean, &cov));
        if !pose.is_finite() {
            return Err(numeric("FastSLAM pose sample"));
        }

        // Landmark EKFs at the sampled pose, in input order.
        let confirm = config.tentative_confirm_count;
        for (i, obs) in self.observations.iter().enumerate() {
            let (Target::Existing(slot) | Target::Fresh(slot)) = out.targets[i] else { continue };
            let z = &obs.z;
            match self.view(root, out, slot) {
                Some(lm) => {
                    let Some(lin) = linearize(sensor, &pose, &lm, z) else {
                        out.targets[i] = Target::Rejected;
                        continue;
                    };
                    if !refined[i] {
                        // Not part of the proposal (a repeated id): its likelihood at the sample.
                        log_l += log_gaussian2(&lin.nu, &lin.q_j)
                            .ok_or(numeric("FastSLAM innovation covariance"))?;
                    }
                    let mut updated =
                        update_landmark(&lm, &lin, &q).ok_or(numeric("FastSLAM landmark update"))?;
                    updated.existence = lm.existence.saturating_add(1).min(confirm.max(lm.existence));
                    out.writes.push((slot, Some(updated)));
                }
                None => {
                    let existence = if obs.id.is_some() { confirm } else { config.tentative_initial_count };
                    let lm = initialize_landmark(sensor, &pose, z, existence)
                        .ok_or(SlamError::NonFinite { what: "new landmark", value: z.range_m })?;
                    out.writes.push((slot, Some(lm)));
                }
            }
        }

        // Negative evidence: tentative anonymous landmarks in view but not observed.
        if self.negative_evidence {
            scratch.clear();
            let reach = config.sensor_max_range_m.min(f64::MAX);
            self.index.near(&pose.translation(), reach, scratch);
            for &slot in scratch.iter() {
                if !self.is_anonymous_slot(slot) || used.contains(&slot) {
                    continue;
                }
                let Some(lm) = self.view(root, out, slot) else { continue };
                if lm.existence >= confirm {
                    continue;
                }
                let zhat = sensor.predict(&pose, &lm.mean);
                if zhat.range_m <= config.sensor_max_range_m
                    && zhat.bearing_rad.abs() <= 0.5 * config.sensor_fov_rad
                {
                    let existence = lm.existence - 1;
                    out.writes.push((slot, (existence >= 0).then_some(Landmark { existence, ..lm })));
                }
            }
        }

        if !log_l.is_finite() {
            return Err(SlamError::NonFinite { what: "FastSLAM log-likelihood", value: log_l });
        }
        out.pose = pose;
        out.log_likelihood = log_l;
        Ok(())
    }
}

/// FastSLAM 1.0 / 2.0 over a shared persistent landmark tree; see the
/// [module documentation](self). `R` is the filter's own random number generator (e.g.
/// `rand_chacha::ChaCha8Rng` seeded by the caller), so runs are reproducible.
#[derive(Debug)]
pub struct FastSlam<R> {
    config: FastSlamConfig,
    rng: R,
    tree: LandmarkTree,
    particles: Vec<Particle>,
    /// Normalized weights of `particles`.
    weights: Vec<f64>,
    best: usize,
    /// Landmark id of each slot, and its inverse.
    slot_ids: Vec<LandmarkId>,
    slots: HashMap<LandmarkId, u32>,
    index: SlotIndex,
    next_anonymous_id: LandmarkId,
    anonymous_slots: usize,
    max_landmark_var: f64,
    /// The best particle's tree as of the last [`Estimator::take_changed`].
    reported: Root,
    resample_count: u64,
    /// Number of measurement updates so far.
    update_count: u64,
    /// Per slot: the last update in which some particle associated an observation with it.
    slot_last_hit: Vec<u64>,
    /// Anonymous slots that may still be tentative in some particle (see
    /// [`FastSlamConfig::tentative_timeout_updates`]).
    tentative_slots: Vec<u32>,
    outcomes: Vec<Outcome>,
}

impl<R: Rng> FastSlam<R> {
    /// Creates a filter with `config.particles` particles drawn from
    /// `N(initial_pose, initial_pose_cov)` (all at `initial_pose` when the covariance is zero)
    /// and no landmarks, after validating `config`. `rng` is the filter's source of randomness.
    pub fn new(config: FastSlamConfig, mut rng: R) -> Result<Self, SlamError> {
        config.validate()?;
        let mean = config.initial_pose.to_vector();
        let m = config.particles;
        let particles = (0..m)
            .map(|_| Particle {
                pose: Pose2::from_vector(&sample_gaussian3(&mut rng, &mean, &config.initial_pose_cov)),
                prior_cov: Matrix3::zeros(),
                log_weight: 0.0,
                root: Root::empty(),
                landmarks: 0,
            })
            .collect();
        Ok(Self {
            rng,
            tree: LandmarkTree::new(),
            particles,
            weights: vec![1.0 / m as f64; m],
            best: 0,
            slot_ids: Vec::new(),
            slots: HashMap::new(),
            index: SlotIndex::new(config.grid_cell_m),
            next_anonymous_id: config.first_anonymous_id,
            anonymous_slots: 0,
            max_landmark_var: 0.0,
            reported: Root::empty(),
            resample_count: 0,
            update_count: 0,
            slot_last_hit: Vec::new(),
            tentative_slots: Vec::new(),
            outcomes: Vec::new(),
            config,
        })
    }

    /// Like [`Self::new`], with every particle starting from the same prior map (e.g. loaded
    /// from the server): all particles share ONE tree, built bottom-up in O(N), so the map costs
    /// its size once, not M times. The landmarks are confirmed; their ids must be distinct and
    /// below `first_anonymous_id`, means finite, covariances symmetric positive definite.
    pub fn with_landmarks(
        config: FastSlamConfig,
        rng: R,
        landmarks: &[LandmarkEstimate],
    ) -> Result<Self, SlamError> {
        let mut filter = Self::new(config, rng)?;
        let mut slots = HashMap::with_capacity(landmarks.len());
        let mut values = Vec::with_capacity(landmarks.len());
        if u32::try_from(landmarks.len()).map_or(true, |n| n == tree::EMPTY) {
            return Err(invalid("landmarks", "too many landmarks".into()));
        }
        for (slot, lm) in landmarks.iter().enumerate() {
            if lm.id >= config.first_anonymous_id {
                return Err(SlamError::InvalidMeasurement(format!(
                    "prior landmark id {} lies in the estimator-assigned range (>= {})",
                    lm.id, config.first_anonymous_id
                )));
            }
            if slots.insert(lm.id, slot as u32).is_some() {
                return Err(SlamError::InvalidMeasurement(format!(
                    "prior landmark id {} appears twice",
                    lm.id
                )));
            }
            let c = lm.cov;
            if !lm.mean.iter().chain(c.iter()).all(|v| v.is_finite())
                || (c[(0, 1)] - c[(1, 0)]).abs() > 1e-12 * c.abs().max()
                || c.cholesky().is_none()
            {
                return Err(SlamError::InvalidMeasurement(format!(
                    "prior landmark {}: mean must be finite, covariance symmetric positive definite",
                    lm.id
                )));
            }
            values.push(Landmark { mean: lm.mean, cov: c, existence: config.tentative_confirm_count });
        }
        let root = filter.tree.build(&values);
        for (slot, lm) in landmarks.iter().enumerate() {
            filter.slot_ids.push(lm.id);
            filter.index.push(slot as u32, lm.mean);
            filter.slot_last_hit.push(0);
            filter.max_landmark_var = filter.max_landmark_var.max(lambda_max2(&lm.cov));
        }
        filter.slots = slots;
        for p in &mut filter.particles {
            p.root = filter.tree.share(&root);
            p.landmarks = landmarks.len();
        }
        filter.tree.release(root);
        Ok(filter)
    }

    /// The configuration.
    pub fn config(&self) -> &FastSlamConfig {
        &self.config
    }

    /// Number of particles M.
    pub fn particle_count(&self) -> usize {
        self.particles.len()
    }

    /// Normalized importance weights (sum 1).
    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// Effective sample size `1 / Σ wᵢ²` of the current weights.
    pub fn effective_sample_size(&self) -> f64 {
        resample::effective_sample_size(&self.weights)
    }

    /// Pose of particle `i` (in FastSLAM 2.0 between a prediction and an update: the mean of
    /// its motion prior), or `None` if out of range.
    pub fn particle_pose(&self, i: usize) -> Option<Pose2> {
        self.particles.get(i).map(|p| p.pose)
    }

    /// Landmark `id` as particle `i` estimates it (mean, covariance), or `None`.
    pub fn particle_landmark(&self, i: usize, id: LandmarkId) -> Option<LandmarkEstimate> {
        let p = self.particles.get(i)?;
        let lm = self.tree.get(&p.root, *self.slots.get(&id)?)?;
        Some(LandmarkEstimate { id, mean: lm.mean, cov: lm.cov })
    }

    /// Index of the best particle (the one whose map [`Estimator::landmarks`] reports).
    pub fn best_particle(&self) -> usize {
        self.best
    }

    /// The best particle's pose.
    pub fn best_pose(&self) -> Pose2 {
        self.particles[self.best].pose
    }

    /// How many times the particles have been resampled.
    pub fn resample_count(&self) -> u64 {
        self.resample_count
    }

    /// Counters of the shared landmark tree (all particles, plus the version pinned for
    /// [`Estimator::take_changed`]).
    pub fn tree_stats(&self) -> TreeStats {
        self.tree.stats()
    }

    /// Largest tree depth over the particles: an update of one landmark in a shared tree
    /// allocates `depth + 1` nodes.
    pub fn tree_depth(&self) -> u8 {
        self.particles.iter().map(|p| p.root.depth()).max().unwrap_or(0)
    }

    /// Live tree bytes per particle: `live_bytes / M`.
    pub fn bytes_per_particle(&self) -> f64 {
        self.tree.stats().live_bytes as f64 / self.particles.len() as f64
    }

    /// Recomputes the tree's reference counts from the particles' roots and checks them
    /// ([`LandmarkTree::audit`]); also checks each particle's landmark count. O(live nodes).
    pub fn audit(&self) -> Result<(), String> {
        let mut roots: Vec<&Root> = self.particles.iter().map(|p| &p.root).collect();
        roots.push(&self.reported);
        self.tree.audit(&roots)?;
        for (i, p) in self.particles.iter().enumerate() {
            let mut count = 0;
            self.tree.for_each(&p.root, |_, _| count += 1);
            if count != p.landmarks {
                return Err(format!("particle {i}: {count} landmarks in its tree, {} counted", p.landmarks));
            }
        }
        Ok(())
    }

    /// Relocates the tree's live nodes in depth-first order of the particles
    /// ([`LandmarkTree::compact`]), restoring memory locality after many updates have
    /// scattered them over the free lists. O(live nodes); the estimate is unchanged.
    pub fn compact(&mut self) {
        let mut roots: Vec<&mut Root> = self.particles.iter_mut().map(|p| &mut p.root).collect();
        roots.push(&mut self.reported);
        self.tree.compact(&mut roots);
    }

    /// True if `id` is tentative in the best particle's map (an anonymous landmark whose
    /// existence counter has not reached `tentative_confirm_count`).
    pub fn is_tentative(&self, id: LandmarkId) -> bool {
        self.best_landmark(id).is_some_and(|lm| lm.existence < self.config.tentative_confirm_count)
    }

    /// Ids of the best particle's confirmed landmarks, in slot (creation) order.
    pub fn confirmed_landmark_ids(&self) -> Vec<LandmarkId> {
        let mut ids = Vec::new();
        let confirm = self.config.tentative_confirm_count;
        self.tree.for_each(&self.particles[self.best].root, |slot, lm| {
            if lm.existence >= confirm {
                ids.push(self.slot_ids[slot as usize]);
            }
        });
        ids
    }

    fn best_landmark(&self, id: LandmarkId) -> Option<Landmark> {
        self.tree.get(&self.particles[self.best].root, *self.slots.get(&id)?)
    }

    /// Deletes, from every particle where it is still tentative, each anonymous landmark no
    /// particle has associated an observation with for `tentative_timeout_updates` updates.
    /// After that no particle can confirm it any more (only the observation it was started
    /// from could create it), so the slot is dropped from the watch list.
    fn expire_tentative(&mut self, now: u64) {
        let timeout = u64::from(self.config.tentative_timeout_updates);
        let confirm = self.config.tentative_confirm_count;
        let mut k = 0;
        while k < self.tentative_slots.len() {
            let slot = self.tentative_slots[k];
            if now - self.slot_last_hit[slot as usize] < timeout {
                k += 1;
                continue;
            }
            for p in &mut self.particles {
                if self.tree.get(&p.root, slot).is_some_and(|lm| lm.existence < confirm) {
                    self.tree.remove(&mut p.root, slot);
                    p.landmarks -= 1;
                }
            }
            self.tentative_slots.swap_remove(k);
        }
    }

    /// Systematic resampling of the particles by their weights; the weights become uniform.
    fn resample(&mut self) {
        let m = self.particles.len();
        let u0 = self.rng.random::<f64>() / m as f64;
        let mut picks = Vec::with_capacity(m);
        resample::systematic_resample(&self.weights, u0, &mut picks);
        let fresh: Vec<Particle> = picks
            .iter()
            .map(|&i| {
                let p = &self.particles[i];
                Particle {
                    pose: p.pose,
                    prior_cov: p.prior_cov,
                    log_weight: 0.0,
                    root: self.tree.share(&p.root),
                    landmarks: p.landmarks,
                }
            })
            .collect();
        // The best particle has weight ≥ 1/M, so systematic resampling always keeps a copy.
        self.best = picks.iter().position(|&i| i == self.best).unwrap_or(0);
        for p in std::mem::replace(&mut self.particles, fresh) {
            self.tree.release(p.root);
        }
        self.weights.iter_mut().for_each(|w| *w = 1.0 / m as f64);
        self.resample_count += 1;
    }

    fn validate_observations(&self, observations: &[Observation]) -> Result<(), SlamError> {
        for obs in observations {
            obs.validate()?;
            if let Some(id) = obs.id
                && id >= self.config.first_anonymous_id
            {
                return Err(SlamError::InvalidMeasurement(format!(
                    "known landmark id {id} lies in the estimator-assigned range (>= {})",
                    self.config.first_anonymous_id
                )));
            }
        }
        Ok(())
    }
}

impl<R: Rng + Send> Estimator for FastSlam<R> {
    fn name(&self) -> &'static str {
        match self.config.variant {
            FastSlamVariant::V1 => "fastslam1",
            FastSlamVariant::V2 => "fastslam2",
        }
    }

    /// FastSLAM 1.0: samples every particle's pose from the motion model. FastSLAM 2.0:
    /// propagates every particle's Gaussian motion prior. O(M).
    fn predict(&mut self, control: &VelocityControl, dt_s: f64) -> Result<(), SlamError> {
        let motion = self.config.motion;
        motion.check_input(control, dt_s)?;
        let mut staged: Vec<(Pose2, Matrix3<f64>)> = Vec::with_capacity(self.particles.len());
        match self.config.variant {
            FastSlamVariant::V1 => {
                // u_sample = u + ε, ε ~ N(0, M(u)); x' = g(x, u_sample) + η, η ~ N(0, diag(q²)Δt)
                // (Probabilistic Robotics Table 5.3, with the model's additive pose noise).
                let m = motion.control_covariance(control);
                let m_factor = m.cholesky().map_or_else(|| m.map(|v| v.max(0.0).sqrt()), |c| c.l());
                let q = Vector3::from(motion.pose_std_per_sqrt_s) * dt_s.sqrt();
                for p in &self.particles {
                    let e = m_factor
                        * Vector2::new(self.rng.sample(StandardNormal), self.rng.sample(StandardNormal));
                    let u = VelocityControl {
                        v_mps: control.v_mps + e[0],
                        omega_radps: control.omega_radps + e[1],
                    };
                    let g = motion.predict(&p.pose, &u, dt_s);
                    let eta = particle::standard_normal3(&mut self.rng).component_mul(&q);
                    staged.push((Pose2::new(g.x + eta[0], g.y + eta[1], g.theta + eta[2]), Matrix3::zeros()));
                }
            }
            FastSlamVariant::V2 => {
                for p in &self.particles {
                    let g = motion.jacobian_state(&p.pose, control, dt_s);
                    let r = motion.process_covariance(&p.pose, control, dt_s);
                    let cov = g * p.prior_cov * g.transpose() + r;
                    staged.push((motion.predict(&p.pose, control, dt_s), 0.5 * (cov + cov.transpose())));
                }
            }
        }
        if let Some((pose, _)) =
            staged.iter().find(|(p, c)| !p.is_finite() || !c.iter().all(|v| v.is_finite()))
        {
            return Err(SlamError::NonFinite {
                what: "predicted particle pose",
                value: pose.x + pose.y + pose.theta,
            });
        }
        for (p, (pose, cov)) in self.particles.iter_mut().zip(staged) {
            p.pose = pose;
            p.prior_cov = cov;
        }
        Ok(())
    }

    /// Per-particle data association, proposal, weighting and landmark updates, then
    /// resampling if `N_eff` is low; see the [module documentation](self). O(M·K·log N) for
    /// K observations, plus the candidate search of anonymous observations.
    fn update(&mut self, observations: &[Observation]) -> Result<UpdateReport, SlamError> {
        self.validate_observations(observations)?;
        let n = observations.len();
        let config = self.config;
        let sensor = config.sensor;
        let mut planner = SlotPlanner {
            base: self.slot_ids.len() as u32,
            planned: Vec::new(),
            from_observation: vec![None; n],
            next_anonymous_id: self.next_anonymous_id,
        };
        // Slots of known ids, planned once for all particles (anchored at particle 0's view).
        let mut known_slots = vec![None; n];
        let mut planned_known: HashMap<LandmarkId, u32> = HashMap::new();
        for (i, obs) in observations.iter().enumerate() {
            let Some(id) = obs.id else { continue };
            if obs.z.range_m < MIN_RANGE_M {
                continue;
            }
            known_slots[i] = Some(match self.slots.get(&id).or(planned_known.get(&id)) {
                Some(&slot) => slot,
                None => {
                    let slot = planner.plan(id, sensor.inverse(&self.particles[0].pose, &obs.z))?;
                    planned_known.insert(id, slot);
                    slot
                }
            });
        }
        let anonymous: Vec<usize> = (0..n)
            .filter(|&i| observations[i].id.is_none() && observations[i].z.range_m >= MIN_RANGE_M)
            .collect();
        // A candidate can beat p0 only if N(ν; 0, S) ≥ p0, i.e. d² ≤ −2 ln(2π p0 √det S) ≤
        // −2 ln(2π p0 √det Q) since S ≥ Q. Sampled association also keeps candidates down to
        // 10⁻³ p0 (together they cannot move the new-landmark probability by more than that).
        let ln_p0 = config.new_landmark_likelihood.ln();
        let q = sensor.noise();
        let ln_det_q = (q[(0, 0)] * q[(1, 1)]).ln();
        let mut d2_reach = (-2.0 * (ln_p0 + (TAU).ln()) - ln_det_q).max(0.0);
        if config.association == DataAssociation::Sampled {
            d2_reach += 2.0 * 1e3f64.ln();
        }
        let d2_reach = d2_reach.max(config.new_landmark_gate_chi2);

        // Stage every particle's update.
        let mut outcomes = std::mem::take(&mut self.outcomes);
        outcomes.resize_with(self.particles.len(), Outcome::default);
        let staged = {
            let scan = Scan {
                config: &self.config,
                tree: &self.tree,
                index: &self.index,
                slot_ids: &self.slot_ids,
                observations,
                known_slots: &known_slots,
                anonymous: &anonymous,
                ln_p0,
                d2_reach,
                max_landmark_var: self.max_landmark_var,
                negative_evidence: self.anonymous_slots > 0,
            };
            let mut scratch = Vec::new();
            let mut result = Ok(());
            for (p, out) in self.particles.iter().zip(outcomes.iter_mut()) {
                result = scan.process(p, &mut self.rng, &mut planner, out, &mut scratch);
                if result.is_err() {
                    break;
                }
            }
            result
        };
        let log_weights: Vec<f64> =
            self.particles.iter().zip(&outcomes).map(|(p, o)| p.log_weight + o.log_likelihood).collect();
        let mut weights = Vec::with_capacity(log_weights.len());
        let staged = staged.and_then(|()| {
            resample::normalize_log_weights(&log_weights, &mut weights)
                .ok_or(SlamError::NonFinite { what: "FastSLAM weights", value: f64::NAN })
        });
        let writes: usize = outcomes.iter().map(|o| o.writes.len()).sum();
        let staged = staged.and_then(|()| {
            // A write allocates at most one node per level (≤ 32) plus the leaf.
            self.tree
                .has_room_for(writes.saturating_mul(tree::MAX_DEPTH as usize + 1))
                .then_some(())
                .ok_or_else(|| invalid("landmarks", "landmark tree arena full".into()))
        });
        if let Err(e) = staged {
            self.outcomes = outcomes;
            return Err(e);
        }

        // Commit.
        self.update_count += 1;
        let now = self.update_count;
        for (k, &(id, anchor)) in planner.planned.iter().enumerate() {
            let slot = planner.base + k as u32;
            self.slot_ids.push(id);
            self.slots.insert(id, slot);
            self.index.push(slot, anchor);
            self.slot_last_hit.push(now);
            if id >= config.first_anonymous_id {
                self.anonymous_slots += 1;
                if config.tentative_initial_count < config.tentative_confirm_count {
                    self.tentative_slots.push(slot);
                }
            }
        }
        for out in &outcomes {
            for t in &out.targets {
                if let Target::Existing(slot) | Target::Fresh(slot) = *t {
                    self.slot_last_hit[slot as usize] = now;
                }
            }
        }
        self.next_anonymous_id = planner.next_anonymous_id;
        let max_log = log_weights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        for ((p, out), lw) in self.particles.iter_mut().zip(&outcomes).zip(&log_weights) {
            for &(slot, value) in &out.writes {
                match value {
                    Some(lm) => {
                        if self.tree.set(&mut p.root, slot, &lm) {
                            p.landmarks += 1;
                        }
                        self.index.note(slot, &lm.mean);
                        self.max_landmark_var = self.max_landmark_var.max(lambda_max2(&lm.cov));
                    }
                    None => {
                        if self.tree.remove(&mut p.root, slot) {
                            p.landmarks -= 1;
                        }
                    }
                }
            }
            p.pose = out.pose;
            p.prior_cov = Matrix3::zeros();
            p.log_weight = lw - max_log;
        }
        self.expire_tentative(now);
        self.weights = weights;
        // Highest weight; ties (e.g. identical copies) keep the current best.
        let mut best = self.best;
        for (i, w) in self.weights.iter().enumerate() {
            if *w > self.weights[best] {
                best = i;
            }
        }
        self.best = best;
        let associations = outcomes[best]
            .targets
            .iter()
            .map(|t| match *t {
                Target::Rejected => Association::Rejected,
                Target::Existing(slot) => Association::Matched(self.slot_ids[slot as usize]),
                Target::Fresh(slot) => Association::New(self.slot_ids[slot as usize]),
            })
            .collect();
        self.outcomes = outcomes;
        if self.effective_sample_size() < config.resample_threshold * self.particles.len() as f64 {
            self.resample();
        }
        Ok(UpdateReport { associations })
    }

    fn pose(&self) -> Pose2 {
        let (mut x, mut y, mut s, mut c) = (0.0, 0.0, 0.0, 0.0);
        for (p, w) in self.particles.iter().zip(&self.weights) {
            x += w * p.pose.x;
            y += w * p.pose.y;
            s += w * p.pose.theta.sin();
            c += w * p.pose.theta.cos();
        }
        Pose2::new(x, y, s.atan2(c))
    }

    /// `Σ wᵢ (dᵢ dᵢᵀ + Rᵢ)` with `dᵢ = xᵢ − x̄` (heading difference wrapped) and `Rᵢ` the
    /// particle's pending motion-prior covariance (FastSLAM 2.0; zero otherwise).
    fn pose_covariance(&self) -> Matrix3<f64> {
        let mean = self.pose();
        let mut cov = Matrix3::zeros();
        for (p, w) in self.particles.iter().zip(&self.weights) {
            let d = Vector3::new(p.pose.x - mean.x, p.pose.y - mean.y, wrap_angle(p.pose.theta - mean.theta));
            cov += *w * (d * d.transpose() + p.prior_cov);
        }
        0.5 * (cov + cov.transpose())
    }

    /// Landmarks of the best particle (tentative ones included).
    fn landmark_count(&self) -> usize {
        self.particles[self.best].landmarks
    }

    /// The best particle's landmark ids, in slot (creation) order.
    fn landmark_ids(&self) -> Vec<LandmarkId> {
        let mut ids = Vec::with_capacity(self.landmark_count());
        self.tree.for_each(&self.particles[self.best].root, |slot, _| ids.push(self.slot_ids[slot as usize]));
        ids
    }

    /// The best particle's estimate of landmark `id`.
    fn landmark(&self, id: LandmarkId) -> Option<LandmarkEstimate> {
        self.best_landmark(id).map(|lm| LandmarkEstimate { id, mean: lm.mean, cov: lm.cov })
    }

    fn landmarks(&self) -> Vec<LandmarkEstimate> {
        let mut out = Vec::with_capacity(self.landmark_count());
        self.tree.for_each(&self.particles[self.best].root, |slot, lm| {
            out.push(LandmarkEstimate { id: self.slot_ids[slot as usize], mean: lm.mean, cov: lm.cov });
        });
        out
    }

    /// Ids whose estimate in the best particle changed (or which appeared or were deleted)
    /// since the last call, sorted: a diff of the two tree versions, O(changes · log N).
    fn take_changed(&mut self) -> Vec<LandmarkId> {
        let mut slots = Vec::new();
        let best = &self.particles[self.best].root;
        self.tree.diff(&self.reported, best, &mut slots);
        let snapshot = self.tree.share(best);
        let old = std::mem::replace(&mut self.reported, snapshot);
        self.tree.release(old);
        let mut ids: Vec<LandmarkId> = slots.into_iter().map(|s| self.slot_ids[s as usize]).collect();
        ids.sort_unstable();
        ids
    }
}
