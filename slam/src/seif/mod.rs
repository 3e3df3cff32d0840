//! SEIF: the sparse extended information filter (Thrun et al.), with known correspondences.
//!
//! Sources:
//! - **T04**: S. Thrun, Y. Liu, D. Koller, A. Ng, Z. Ghahramani, H. Durrant-Whyte, "Simultaneous
//!   Localization and Mapping with Sparse Extended Information Filters", IJRR 23(7–8), 2004.
//! - **PR**: S. Thrun, W. Burgard, D. Fox, *Probabilistic Robotics*, ch. 12 (Tables 12.1–12.5).
//! - **TUT**: Thrun, "Bayesian Approaches to Mapping", SLAM summer school tutorial, slides
//!   "Sparse Extended Information Filters" (`/work/shared/seeds/000_*.txt`): measurement update
//!   O(1), motion update, enforcing sparseness, state recovery by coordinate ascent.
//! - **W07**: M. Walter, R. Eustice, J. Leonard, "Exactly Sparse Extended Information Filters for
//!   Feature-based SLAM", IJRR 26(4), 2007 (sparsification by relocation, "ESEIF").
//! - **E05**: R. Eustice, M. Walter, J. Leonard, "Sparse Extended Information Filters: Insights
//!   into Sparsification", IROS 2005 (Thrun's sparsification is overconfident).
//!
//! # Representation
//! The posterior over `y = (x, m_1, …, m_N)` (robot pose `[x m, y m, θ rad]`, landmark
//! positions `[x m, y m]`, map frame) is `N(μ, Ω⁻¹)`, held as information matrix `Ω` and vector
//! `ξ = Ωμ` in block-sparse form (`info` submodule): the robot block, robot–landmark blocks only
//! for the ≤ k *active* landmarks, and landmark–landmark blocks in sorted per-landmark adjacency
//! lists. Landmarks are indexed densely in order of first sighting. The mean `μ` is kept
//! alongside and refreshed by amortized relaxation. θ is kept in `[-π, π)` by shifting `ξ`
//! with it (an exact reparametrization).
//!
//! # One step, and why its cost does not depend on N (for fixed k)
//! - [`Estimator::predict`]: exact motion update on the robot and active blocks, O(k²).
//! - [`Estimator::update`]: measurement update on the robot and observed blocks, O(#obs);
//!   sparsification down to k active landmarks, O(k²)–O(k³); then a few block Gauss–Seidel
//!   sweeps over the robot, the active and the recently deactivated landmarks, and a fixed
//!   number of other landmarks round-robin.
//!
//! No step scans the map or allocates anything of size N. Adjacency lists grow only with
//! landmarks that were active at the same time as each other (a function of sensor footprint
//! and k, not of map size). `slam/benches/seif.rs` measures it: one step at N = 10,000 costs
//! about the same as at N = 100.
//!
//! # Sparsification
//! Without sparsification (`sparsify: false`) and with exact mean recovery this filter is the
//! information form of EKF-SLAM — same linearization points, same result
//! (`slam/tests/seif_ekf_equivalence.rs`). Two rules bound the active set ([`Sparsification`]):
//! - Thrun's (T04; PR ch. 12, sparsification) replaces the robot's conditional `p(x | m⁰, m⁺, m⁻)` by
//!   `p(x | m⁺, m⁻ = 0)`. It is overconfident (E05): on the 16-landmark test world with k = 4 its
//!   robot-pose ANEES is ≈ 5.5 instead of 3 (`slam/tests/seif_consistency.rs`).
//! - Relocation (W07) (the default) holds out the observations of up to k mapped landmarks,
//!   marginalizes the robot out exactly and re-attaches it with the held-out observations only.
//!   It discards information instead of inventing it, so it is conservative: ANEES ≈ 2.9 on the
//!   same world (and 3.1 with k = 2). The price is accuracy: robot position RMSE 44 mm there,
//!   against 36 mm for Thrun's rule and 31 mm for EKF-SLAM (with k = 8 all three are ≈ 32 mm).
//!
//! # Mean recovery
//! Amortized block Gauss–Seidel (T04; TUT "State Recovery") keeps the robot and the active
//! region close to `Ω⁻¹ξ` (within ~0.2σ of the robot's uncertainty typically, 0.6σ at worst on
//! the test world), while far landmarks are refreshed slowly, one at a time; the map's global
//! modes converge slowly under Gauss–Seidel (~10⁴ rounds per decade of error on the 30-landmark
//! test loop).
//! [`SeifSlam::recover_mean_exact`] solves exactly (PCG), as does `exact_mean_recovery`.
//!
//! # Marginal covariances
//! Not part of the filter: [`Estimator::pose_covariance`] and [`Estimator::landmark`] solve
//! `Ω c = e_i` for the 3 or 2 needed columns by block-Jacobi PCG (`pcg` submodule), costing
//! O(nnz(Ω)·iterations) each; [`SeifSlam::try_landmark_covariances`] (and
//! [`Estimator::landmarks`]) batch eight landmarks per run, ~1.7× cheaper. The iteration
//! count grows with the map (≈ 110 at N = 100, 460 at N = 1,000, 1,300 at N = 10,000 on the
//! benchmark maps), so one landmark covariance takes ~0.6 ms at N = 100, ~45 ms at N = 1,000
//! and ~1.7 s at N = 10,000 (one core, release build). Fine for the agent's ≤ 16 landmarks per
//! message on maps of a few hundred landmarks; large maps need a sparse Cholesky factorization
//! of `Ω` (one per message, then two triangular solves per column).
//!
//! # Correspondences
//! Only known correspondences are supported: an observation with `id = None` is rejected
//! with [`SlamError::InvalidMeasurement`] (the data association of T04 is not implemented).
//!
//! # Errors
//! Inputs are validated before anything changes, and every update is computed against the
//! current state before it is applied; what can still fail afterwards (a numerically
//! non-positive-definite block) is undone from before-images, so an `Err` leaves the filter
//! exactly as it was. No non-finite value is ever written into `Ω`, `ξ` or `μ`.

mod info;
mod pcg;
#[cfg(test)]
mod tests;

use crate::error::{SlamError, check_finite};
use crate::estimator::{
    Association, Estimator, LandmarkEstimate, LandmarkId, Observation, UpdateReport, VelocityControl,
};
use crate::geometry::{Pose2, wrap_angle};
use crate::measurement::{MIN_RANGE_M, RangeBearingModel};
use crate::motion::VelocityMotionModel;
use info::{BlockVec, InformationForm, Landmark, LinkLog};
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Matrix3x2, Vector2, Vector3};
use std::collections::HashMap;

/// Relative residual (in the block-Jacobi-preconditioned norm) at which PCG stops, for the exact
/// mean and for marginal covariances. SEIF without sparsification then matches EKF-SLAM to
/// ~1e-10 on the test scenarios; tighter values approach the round-off floor of the residual
/// and only add restarts, looser ones save few iterations (CG's count is set by the spectrum).
pub const SOLVE_RELATIVE_TOLERANCE: f64 = 1e-11;

/// How [`SeifSlam`] enforces at most `k` active landmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Sparsification {
    /// Thrun et al.'s rule (T04; PR ch. 12, sparsification): remove the robot links of the landmarks to
    /// deactivate by the approximation `p(x | m⁰, m⁺, m⁻) ≈ p(x | m⁺, m⁻ = 0)`. Cheap and
    /// always applicable, but overconfident (Eustice, Walter, Leonard, IROS 2005); see
    /// `slam/tests/seif_consistency.rs` for how much.
    Thrun,
    /// Sparsification by robot relocation, as in the exactly sparse extended information
    /// filter (ESEIF; Walter, Eustice, Leonard, "Exactly Sparse Extended Information Filters
    /// for Feature-based SLAM", IJRR 26(4), 2007): when the active set would exceed `k`,
    /// the observations of up to `k` already-mapped landmarks (`z_β`, nearest first) are held
    /// out of the normal update, the robot is marginalized out exactly (links among the active
    /// landmarks fill in), and the robot is re-attached with `z_β` alone. Every step is exact
    /// or discards information (the robot's odometry-chain information at that instant), so
    /// the result is conservative. It needs `z_β` to fix all three pose components (≥ 2
    /// mapped landmarks in view, well conditioned); when it does not, that step falls back to
    /// [`Sparsification::Thrun`] (counted in [`SparsificationCounts`]).
    #[default]
    Relocation,
}

/// How often each sparsification rule ran (see [`SeifSlam::sparsification_counts`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SparsificationCounts {
    /// Updates that sparsified by robot relocation ([`Sparsification::Relocation`]).
    pub relocations: u64,
    /// Sparsifications by Thrun's approximation (the chosen rule, the fallback of
    /// relocation, or [`SeifSlam::sparsify_to`]).
    pub thrun: u64,
}

/// Size and sparsity of the information matrix (see [`SeifSlam::structure`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InformationStructure {
    /// Landmarks in the map.
    pub landmarks: usize,
    /// Landmarks with a robot link.
    pub active: usize,
    /// Off-diagonal landmark–landmark blocks `Ω_ij`, `i < j`.
    pub landmark_links: usize,
    /// The most links any one landmark has.
    pub max_links_per_landmark: usize,
}

/// Configuration of [`SeifSlam`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeifConfig {
    /// Motion model. Its `pose_std_per_sqrt_s` must be > 0 in every component: the
    /// information-form motion update inverts the process noise `R`.
    pub motion: VelocityMotionModel,
    /// Landmark sensor model.
    pub sensor: RangeBearingModel,
    /// Start pose, `map_from_robot`.
    pub initial_pose: Pose2,
    /// Covariance of the start pose [m², rad²]. An information filter stores its inverse, so
    /// it must be positive definite: "known start pose" is expressed as a tiny covariance
    /// (default `1e-9·I`, i.e. ~30 µm / 30 µrad std), never as zero (information must stay
    /// finite).
    pub initial_pose_cov: Matrix3<f64>,
    /// `k`: at most this many landmarks keep a robot link after each update (≥ 1; ≥ 2 with
    /// [`Sparsification::Relocation`]).
    pub max_active_landmarks: usize,
    /// Enforce sparseness (deactivate landmarks beyond `k`). `false` keeps every link: the
    /// filter is then exact (EKF-equivalent) but no longer constant time.
    pub sparsify: bool,
    /// Which sparsification rule to use (default: the conservative
    /// [`Sparsification::Relocation`]).
    pub sparsification: Sparsification,
    /// Coordinate-ascent (block Gauss–Seidel) sweeps per update (≥ 1 unless
    /// `exact_mean_recovery`).
    pub relaxation_sweeps: usize,
    /// Passive (inactive) landmarks relaxed per update, visited round-robin, so every
    /// landmark's mean is refreshed every `⌈N / this⌉` updates at constant cost per step.
    pub passive_landmarks_per_update: usize,
    /// Replace the amortized relaxation by an exact sparse solve of `Ωμ = ξ` (PCG) after
    /// every predict and update: O(N) per step, for tests and reference runs.
    pub exact_mean_recovery: bool,
}

impl Default for SeifConfig {
    fn default() -> Self {
        Self {
            motion: VelocityMotionModel::default(),
            sensor: RangeBearingModel::default(),
            initial_pose: Pose2::identity(),
            initial_pose_cov: Matrix3::identity() * 1e-9,
            max_active_landmarks: 8,
            sparsify: true,
            sparsification: Sparsification::Relocation,
            relaxation_sweeps: 2,
            passive_landmarks_per_update: 4,
            exact_mean_recovery: false,
        }
    }
}

impl SeifConfig {
    /// Checks every parameter; see the field docs for the rules.
    pub fn validate(&self) -> Result<(), SlamError> {
        self.motion.validate()?;
        self.sensor.validate()?;
        if self.motion.pose_std_per_sqrt_s.iter().any(|&q| q <= 0.0) {
            return Err(SlamError::InvalidParameter {
                name: "motion.pose_std_per_sqrt_s",
                reason: "SEIF inverts the process noise R, so every component must be > 0".into(),
            });
        }
        check_finite("initial_pose.x", self.initial_pose.x)?;
        check_finite("initial_pose.y", self.initial_pose.y)?;
        check_finite("initial_pose.theta", self.initial_pose.theta)?;
        let cov = &self.initial_pose_cov;
        if let Some(&bad) = cov.iter().find(|v| !v.is_finite()) {
            return Err(SlamError::NonFinite { what: "initial_pose_cov", value: bad });
        }
        if (cov - cov.transpose()).abs().max() > 1e-12 * cov.abs().max() {
            return Err(SlamError::InvalidParameter {
                name: "initial_pose_cov",
                reason: "must be symmetric".into(),
            });
        }
        if cov.cholesky().is_none() {
            return Err(SlamError::NotPositiveDefinite("initial_pose_cov"));
        }
        if self.max_active_landmarks == 0 {
            return Err(SlamError::InvalidParameter {
                name: "max_active_landmarks",
                reason: "must be >= 1 (with no active landmark the robot never links to the map)".into(),
            });
        }
        if self.sparsify && self.sparsification == Sparsification::Relocation && self.max_active_landmarks < 2
        {
            return Err(SlamError::InvalidParameter {
                name: "max_active_landmarks",
                reason: "must be >= 2 with Sparsification::Relocation (a pose needs two landmarks)".into(),
            });
        }
        if self.relaxation_sweeps == 0 && !self.exact_mean_recovery {
            return Err(SlamError::InvalidParameter {
                name: "relaxation_sweeps",
                reason: "must be >= 1 unless exact_mean_recovery is set".into(),
            });
        }
        Ok(())
    }
}

/// Convergence report of an exact sparse solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveReport {
    /// PCG iterations used.
    pub iterations: usize,
    /// Final relative residual `‖ξ − Ωμ‖_{M⁻¹} / ‖ξ‖_{M⁻¹}` (block-Jacobi norm).
    pub relative_residual: f64,
}

/// The whole information form as dense matrices: robot first (`[x, y, θ]`), then landmarks in
/// [`Estimator::landmark_ids`] order (`[x, y]` each). O(N²) memory; for tests and debugging.
#[derive(Debug, Clone, PartialEq)]
pub struct DenseInformation {
    /// `Ω`, `(3 + 2N)²`.
    pub omega: DMatrix<f64>,
    /// `ξ`.
    pub xi: DVector<f64>,
    /// The filter's current (approximate) mean `μ`.
    pub mean: DVector<f64>,
    /// Landmark ids in row order (landmark `i` occupies rows `3 + 2i .. 5 + 2i`).
    pub ids: Vec<LandmarkId>,
}

/// One observation's contribution `Hᵀ Q⁻¹ H`, `Hᵀ Q⁻¹ (z − ẑ + Hμ)` to the landmark blocks.
#[derive(Debug, Clone, Copy)]
struct MeasurementTerm {
    index: usize,
    omega_mm: Matrix2<f64>,
    omega_xm: Matrix3x2<f64>,
    xi_m: Vector2<f64>,
}

/// A measurement update computed against the current state, not yet applied.
#[derive(Debug, Clone, Default)]
struct MeasurementPlan {
    /// New landmarks in creation order (dense index `N + position`), with their initial mean.
    new_landmarks: Vec<(LandmarkId, Vector2<f64>)>,
    terms: Vec<MeasurementTerm>,
    robot_omega: Matrix3<f64>,
    robot_xi: Vector3<f64>,
    /// `(input index, association)` per planned observation.
    associations: Vec<(usize, Association)>,
}

/// A motion update computed against the current state, not yet applied.
#[derive(Debug, Clone)]
struct MotionPlan {
    robot_omega: Matrix3<f64>,
    robot_xi: Vector3<f64>,
    robot_mean: Vector3<f64>,
    /// New `(Ω_xj, ξ_j)` per active landmark.
    active: Vec<(usize, Matrix3x2<f64>, Vector2<f64>)>,
    /// `ΔΩ_ij` for active pairs `i ≤ j` (position indices into `active`).
    pair_deltas: Vec<(usize, usize, Matrix2<f64>)>,
}

/// The fixed-size part of a landmark record, saved before an update may change it.
#[derive(Debug, Clone, Copy)]
struct LandmarkFields {
    xi: Vector2<f64>,
    omega: Matrix2<f64>,
    robot_link: Option<Matrix3x2<f64>>,
    last_observed: u64,
    changed: bool,
}

impl LandmarkFields {
    fn of(lm: &Landmark) -> Self {
        Self {
            xi: lm.xi,
            omega: lm.omega,
            robot_link: lm.robot_link,
            last_observed: lm.last_observed,
            changed: lm.changed,
        }
    }

    fn restore(self, lm: &mut Landmark) {
        lm.xi = self.xi;
        lm.omega = self.omega;
        lm.robot_link = self.robot_link;
        lm.last_observed = self.last_observed;
        lm.changed = self.changed;
    }
}

/// Before-images for undoing a partly applied update (see [`SeifSlam::update`]). Landmark
/// links changed meanwhile are in `InformationForm::link_log`. Everything here is O(k).
#[derive(Debug, Clone)]
struct Undo {
    robot_omega: Matrix3<f64>,
    robot_xi: Vector3<f64>,
    robot_mean: Vector3<f64>,
    active: Vec<usize>,
    /// Fixed-size fields of every pre-existing landmark the update may rewrite.
    fields: Vec<(usize, LandmarkFields)>,
    /// Means overwritten by mean recovery, in write order.
    means: Vec<(usize, Vector2<f64>)>,
    landmark_count: usize,
    changed_len: usize,
    relax_cursor: usize,
    recent: Vec<usize>,
}

fn no_correspondence() -> SlamError {
    SlamError::InvalidMeasurement(
        "SEIF requires known correspondences (Observation.id = Some(..)); data association is not implemented"
            .into(),
    )
}

/// True when a 3×3 information matrix fixes every direction: its Cholesky factor exists and
/// no pivot is below 1e-5 of the largest (pivot ratio² ≈ a cheap condition bound; a pose from
/// one landmark has rank 2).
fn well_conditioned(omega: &Matrix3<f64>) -> bool {
    let Some(chol) = omega.cholesky() else { return false };
    let d = chol.l_dirty().diagonal();
    let (min, max) = (d.min(), d.max());
    min.is_finite() && max.is_finite() && min > 1e-5 * max
}

/// The sparse extended information filter. See the [module docs](self).
#[derive(Debug, Clone, PartialEq)]
pub struct SeifSlam {
    config: SeifConfig,
    info: InformationForm,
    index_of: HashMap<LandmarkId, usize>,
    /// Number of completed `update` calls (recency clock for deactivation).
    update_count: u64,
    /// Next landmark index visited by the round-robin relaxation window.
    relax_cursor: usize,
    /// Dense indices observed since the last `take_changed` (each at most once).
    changed: Vec<usize>,
    counts: SparsificationCounts,
    /// The most recently deactivated landmarks (at most `RECENT_CAPACITY`, oldest first):
    /// still strongly coupled to the active ones, so relaxation visits them every sweep.
    recent: Vec<usize>,
    /// Reused allocation for `InformationForm::link_log` (kept empty between updates).
    link_log_buffer: LinkLog,
    /// Unit tests set this to make the next update fail after everything was applied, to
    /// exercise the undo path (which real inputs reach only on numerical breakdown).
    #[cfg(test)]
    fail_after_commit: bool,
}

/// How many recently deactivated landmarks relaxation keeps visiting every sweep.
const RECENT_CAPACITY: usize = 16;

impl SeifSlam {
    /// A filter with an empty map and the robot at `config.initial_pose`.
    pub fn new(config: SeifConfig) -> Result<Self, SlamError> {
        config.validate()?;
        let omega = config
            .initial_pose_cov
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("initial_pose_cov"))?
            .inverse();
        let omega = 0.5 * (omega + omega.transpose());
        if omega.iter().any(|v| !v.is_finite()) {
            return Err(SlamError::InvalidParameter {
                name: "initial_pose_cov",
                reason: "its inverse (the initial information) is not finite".into(),
            });
        }
        let info = InformationForm::new(config.initial_pose.to_vector(), omega);
        Ok(Self {
            config,
            info,
            index_of: HashMap::new(),
            update_count: 0,
            relax_cursor: 0,
            changed: Vec::new(),
            counts: SparsificationCounts::default(),
            recent: Vec::new(),
            link_log_buffer: Vec::new(),
            #[cfg(test)]
            fail_after_commit: false,
        })
    }

    /// The configuration this filter was built with.
    pub fn config(&self) -> &SeifConfig {
        &self.config
    }

    /// Ids of the active landmarks (those with a robot–landmark information link), in
    /// activation order. At most `k` after every update when sparsification is on.
    pub fn active_landmarks(&self) -> Vec<LandmarkId> {
        self.info.active.iter().map(|&j| self.info.landmarks[j].id).collect()
    }

    /// The diagonal information block `Ω_jj` (2×2) of landmark `id`: the information about
    /// the landmark *conditioned* on the robot and all other landmarks. `None` if unknown.
    pub fn information_block(&self, id: LandmarkId) -> Option<Matrix2<f64>> {
        self.index_of.get(&id).map(|&j| self.info.landmarks[j].omega)
    }

    /// The robot–landmark block `Ω_xj` (3×2) of landmark `id`; `None` if the landmark is
    /// passive (no link) or unknown.
    pub fn robot_link(&self, id: LandmarkId) -> Option<Matrix3x2<f64>> {
        self.index_of.get(&id).and_then(|&j| self.info.landmarks[j].robot_link)
    }

    /// The whole information form as dense matrices (O(N²); tests and debugging).
    pub fn dense_information(&self) -> DenseInformation {
        let (omega, xi, mean) = self.info.dense();
        DenseInformation { omega, xi, mean, ids: self.landmark_ids() }
    }

    /// Runs the amortized mean recovery of an update `rounds` times (each: the configured
    /// sweeps over the robot, active and recently deactivated landmarks, then the next
    /// passive landmarks round-robin). Cost per round is independent of N.
    pub fn relax(&mut self, rounds: usize) {
        for _ in 0..rounds {
            self.relax_sweeps(self.config.relaxation_sweeps.max(1), None);
        }
        self.info.wrap_heading();
    }

    /// Deactivates landmarks by Thrun's rule ([`Sparsification::Thrun`]) until at most
    /// `max_active` remain active (≥ 1), keeping the current mean. Updates do this by
    /// themselves; this is for changing the budget at run time, and for tests. Computed
    /// before anything changes: an `Err` leaves the filter as it was.
    pub fn sparsify_to(&mut self, max_active: usize) -> Result<(), SlamError> {
        if max_active == 0 {
            return Err(SlamError::InvalidParameter { name: "max_active", reason: "must be >= 1".into() });
        }
        if self.info.active.len() > max_active {
            self.thrun_sparsify(max_active)?;
            self.counts.thrun += 1;
        }
        Ok(())
    }

    /// Size and sparsity of `Ω`. O(N): a diagnostic, not for every step.
    pub fn structure(&self) -> InformationStructure {
        let links: usize = self.info.landmarks.iter().map(|lm| lm.links.len()).sum();
        InformationStructure {
            landmarks: self.info.landmarks.len(),
            active: self.info.active.len(),
            landmark_links: links / 2,
            max_links_per_landmark: self.info.landmarks.iter().map(|lm| lm.links.len()).max().unwrap_or(0),
        }
    }

    /// How often each sparsification rule has run so far.
    pub fn sparsification_counts(&self) -> SparsificationCounts {
        self.counts
    }

    /// Recovers the exact mean `μ = Ω⁻¹ξ` by PCG on the block-sparse `Ω`, warm-started from the
    /// current mean, to [`SOLVE_RELATIVE_TOLERANCE`]. Cost O(nnz(Ω)·iterations). On error the
    /// mean is left as it was.
    pub fn recover_mean_exact(&mut self) -> Result<SolveReport, SlamError> {
        self.recover_mean_exact_logged(None)
    }

    /// Marginal covariance of the robot pose, the `x` block of `Ω⁻¹`, from three PCG solves
    /// `Ω c = e_i` (run together). Cost O(nnz(Ω)·iterations): fine on demand, not per step.
    pub fn try_pose_covariance(&self) -> Result<Matrix3<f64>, SlamError> {
        let mut rhs = BlockVec::<3>::zeros(self.info.landmarks.len());
        rhs.robot = Matrix3::identity();
        let (x, _) = self.solve(&rhs)?;
        Ok(0.5 * (x.robot + x.robot.transpose()))
    }

    /// Marginal covariance of landmark `id`, its block of `Ω⁻¹`, from two PCG solves (run
    /// together). Cost O(nnz(Ω)·iterations); the agent calls it for ≤ 16 landmarks a message.
    pub fn try_landmark_covariance(&self, id: LandmarkId) -> Result<Matrix2<f64>, SlamError> {
        let &j = self.index_of.get(&id).ok_or(SlamError::UnknownLandmark(id))?;
        let mut rhs = BlockVec::<2>::zeros(self.info.landmarks.len());
        rhs.landmarks[j] = Matrix2::identity();
        let (x, _) = self.solve(&rhs)?;
        let block = x.landmarks[j];
        Ok(0.5 * (block + block.transpose()))
    }

    /// Marginal covariances of several landmarks (in `ids` order), eight landmarks per PCG run:
    /// their sixteen columns of `Ω⁻¹` share each traversal of `Ω`, which makes this several
    /// times cheaper than one [`SeifSlam::try_landmark_covariance`] per landmark. Still
    /// O(nnz(Ω)·iterations) per eight landmarks.
    pub fn try_landmark_covariances(&self, ids: &[LandmarkId]) -> Result<Vec<Matrix2<f64>>, SlamError> {
        const PER_RUN: usize = 8;
        let indices = ids
            .iter()
            .map(|id| self.index_of.get(id).copied().ok_or(SlamError::UnknownLandmark(*id)))
            .collect::<Result<Vec<usize>, _>>()?;
        let mut out = Vec::with_capacity(ids.len());
        for chunk in indices.chunks(PER_RUN) {
            let mut rhs = BlockVec::<{ 2 * PER_RUN }>::zeros(self.info.landmarks.len());
            for (q, &j) in chunk.iter().enumerate() {
                rhs.landmarks[j][(0, 2 * q)] = 1.0;
                rhs.landmarks[j][(1, 2 * q + 1)] = 1.0;
            }
            let (x, _) = self.solve(&rhs)?;
            for (q, &j) in chunk.iter().enumerate() {
                let block: Matrix2<f64> = x.landmarks[j].fixed_columns::<2>(2 * q).into_owned();
                out.push(0.5 * (block + block.transpose()));
            }
        }
        Ok(out)
    }

    fn solve<const C: usize>(&self, rhs: &BlockVec<C>) -> Result<(BlockVec<C>, SolveReport), SlamError> {
        let x0 = BlockVec::<C>::zeros(self.info.landmarks.len());
        let (x, stats) =
            pcg::solve(&self.info, rhs, x0, SOLVE_RELATIVE_TOLERANCE, self.max_solver_iterations())?;
        Ok((x, SolveReport { iterations: stats.iterations, relative_residual: stats.relative_residual }))
    }

    fn max_solver_iterations(&self) -> usize {
        // CG needs at most dim(Ω) iterations in exact arithmetic; allow for round-off.
        (10 * (3 + 2 * self.info.landmarks.len())).max(1000)
    }

    fn recover_mean_exact_logged(
        &mut self,
        log: Option<&mut Vec<(usize, Vector2<f64>)>>,
    ) -> Result<SolveReport, SlamError> {
        let n = self.info.landmarks.len();
        let mut rhs = BlockVec::<1>::zeros(n);
        let mut x0 = BlockVec::<1>::zeros(n);
        rhs.robot = self.info.robot_xi;
        x0.robot = self.info.robot_mean;
        for (j, lm) in self.info.landmarks.iter().enumerate() {
            rhs.landmarks[j] = lm.xi;
            x0.landmarks[j] = self.info.means[j];
        }
        let (x, stats) =
            pcg::solve(&self.info, &rhs, x0, SOLVE_RELATIVE_TOLERANCE, self.max_solver_iterations())?;
        if let Some(log) = log {
            log.extend(self.info.means.iter().copied().enumerate());
        }
        self.info.robot_mean = x.robot;
        self.info.means.copy_from_slice(&x.landmarks);
        self.info.wrap_heading();
        Ok(SolveReport { iterations: stats.iterations, relative_residual: stats.relative_residual })
    }

    /// The amortized mean recovery of one update: `sweeps` block Gauss–Seidel sweeps
    /// `μ_i = Ω_ii⁻¹ (ξ_i − Σ_{j≠i} Ω_ij μ_j)` (T04; TUT "State Recovery (iterative
    /// coordinate ascent)") over the robot, the active landmarks and the recently deactivated
    /// ones (still strongly coupled to them), then one pass over the next
    /// `passive_landmarks_per_update` passive landmarks, round-robin. Each block step
    /// minimizes `½μᵀΩμ − ξᵀμ` exactly in its block, so the energy never rises and the mean
    /// converges to `Ω⁻¹ξ` as every block keeps being visited. The passive pass runs once, not
    /// per sweep: far landmarks' neighbours barely change between sweeps, and these are the
    /// cold-cache visits whose cost would otherwise grow with the map's memory footprint.
    fn relax_sweeps(&mut self, sweeps: usize, mut log: Option<&mut Vec<(usize, Vector2<f64>)>>) {
        let mut relax = |this: &mut Self, j: usize| {
            let old = this.info.relax_landmark(j);
            if let Some(log) = log.as_deref_mut() {
                log.push((j, old));
            }
        };
        for _ in 0..sweeps {
            self.info.relax_robot();
            for a in 0..self.info.active.len() {
                relax(self, self.info.active[a]);
            }
            for r in 0..self.recent.len() {
                let j = self.recent[r];
                // Re-activated ones were just visited.
                if self.info.landmarks[j].robot_link.is_none() {
                    relax(self, j);
                }
            }
        }
        let n = self.info.landmarks.len();
        for _ in 0..self.config.passive_landmarks_per_update.min(n) {
            let j = self.relax_cursor % n;
            self.relax_cursor = (j + 1) % n;
            if self.info.landmarks[j].robot_link.is_none() {
                relax(self, j);
            }
        }
    }

    /// The robot mean as a pose; θ is already in `[-π, π)`.
    fn mean_pose(&self) -> Pose2 {
        let m = &self.info.robot_mean;
        Pose2 { x: m[0], y: m[1], theta: m[2] }
    }

    /// The SEIF motion update, derived as "augment the new pose, marginalize the old one" —
    /// exactly equivalent to the `Ψ, λ, Φ, κ` form of T04 and PR ch. 12 but with
    /// stabler algebra:
    ///
    /// with the linearized motion `x' = G x + c + w`, `c = g(μ_x) − Gμ_x`, `w ~ N(0, R)`, the
    /// joint over `(x, x', m)` gains the factor `[−G I]ᵀR⁻¹[−G I]`; marginalizing `x` with
    /// `A = Ω_xx + GᵀR⁻¹G` gives
    /// - `Ω'_x'x' = R⁻¹ − R⁻¹GA⁻¹GᵀR⁻¹ = (R + GΩ_xx⁻¹Gᵀ)⁻¹` (Woodbury; no cancellation),
    /// - `Ω'_x'j = R⁻¹GA⁻¹ Ω_xj` and `Ω'_ij = Ω_ij − Ω_xiᵀA⁻¹Ω_xj` for active `i, j` only,
    /// - `ξ'_x' = R⁻¹GA⁻¹ξ_x + Ω'_x'x' c` and `ξ'_j = ξ_j − Ω_xjᵀA⁻¹(ξ_x − GᵀR⁻¹c)`,
    /// - `μ'_x = g(μ_x)`, landmark means unchanged (the exact marginal means when `μ` is).
    ///
    /// Only the robot block, the active links and active–active blocks change: O(k²).
    fn plan_motion(&self, control: &VelocityControl, dt_s: f64) -> Result<MotionPlan, SlamError> {
        let model = &self.config.motion;
        let info = &self.info;
        let mu_x = info.robot_mean;
        let pose = self.mean_pose();
        let predicted = model.predict(&pose, control, dt_s);
        // θ' − θ as the wrapped increment: `μ'` and `c` use the same representative.
        let delta = Vector3::new(
            predicted.x - pose.x,
            predicted.y - pose.y,
            wrap_angle(predicted.theta - pose.theta),
        );
        let g = model.jacobian_state(&pose, control, dt_s);
        let r = model.process_covariance(&pose, control, dt_s);
        let r_inv = r
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("process noise R (time step too small?)"))?
            .inverse();
        let a_inv = (info.robot_omega + g.transpose() * r_inv * g)
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("SEIF motion update Ω_xx + GᵀR⁻¹G"))?
            .inverse();
        let omega_xx_inv = info
            .robot_omega
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("SEIF robot information block"))?
            .inverse();
        let w = (r + g * omega_xx_inv * g.transpose())
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("SEIF motion update R + GΩ_xx⁻¹Gᵀ"))?
            .inverse();
        let w = 0.5 * (w + w.transpose());
        let b = r_inv * g * a_inv;
        let c = mu_x + delta - g * mu_x;
        let xi_x_joint = info.robot_xi - g.transpose() * r_inv * c;
        let links: Vec<(usize, Matrix3x2<f64>)> = info
            .active
            .iter()
            .map(|&j| (j, info.landmarks[j].robot_link.unwrap_or_else(Matrix3x2::zeros)))
            .collect();
        let a_inv_links: Vec<Matrix3x2<f64>> = links.iter().map(|(_, l)| a_inv * l).collect();
        let active = links
            .iter()
            .zip(&a_inv_links)
            // Ω_xjᵀA⁻¹v = (A⁻¹Ω_xj)ᵀv since A⁻¹ is symmetric.
            .map(|(&(j, l), al)| (j, b * l, info.landmarks[j].xi - al.transpose() * xi_x_joint))
            .collect::<Vec<_>>();
        let mut pair_deltas = Vec::with_capacity(links.len() * (links.len() + 1) / 2);
        for (p, (_, li)) in links.iter().enumerate() {
            for (q, al) in a_inv_links.iter().enumerate().skip(p) {
                let mut delta = -(li.transpose() * al);
                if p == q {
                    delta = 0.5 * (delta + delta.transpose());
                }
                pair_deltas.push((p, q, delta));
            }
        }
        let plan = MotionPlan {
            robot_omega: w,
            robot_xi: b * info.robot_xi + w * c,
            robot_mean: mu_x + delta,
            active,
            pair_deltas,
        };
        let finite = plan
            .robot_omega
            .iter()
            .chain(plan.robot_xi.iter())
            .chain(plan.robot_mean.iter())
            .all(|v| v.is_finite())
            && plan.active.iter().all(|(_, l, x)| l.iter().chain(x.iter()).all(|v| v.is_finite()))
            && plan.pair_deltas.iter().all(|(_, _, d)| d.iter().all(|v| v.is_finite()));
        if !finite {
            return Err(SlamError::InvalidMeasurement(
                "motion update would make the information form non-finite".into(),
            ));
        }
        Ok(plan)
    }

    fn commit_motion(&mut self, plan: MotionPlan) {
        let info = &mut self.info;
        info.robot_omega = plan.robot_omega;
        info.robot_xi = plan.robot_xi;
        info.robot_mean = plan.robot_mean;
        for &(j, link, xi) in &plan.active {
            info.landmarks[j].robot_link = Some(link);
            info.landmarks[j].xi = xi;
        }
        for &(p, q, delta) in &plan.pair_deltas {
            let (i, j) = (plan.active[p].0, plan.active[q].0);
            info.add_to_pair(i, j, &delta);
        }
    }

    /// The SEIF measurement update (T04; PR ch. 12; TUT "Measurement
    /// update O(1)"): `Ω += Σ Hᵀ Q⁻¹ H`, `ξ += Σ Hᵀ Q⁻¹ (z − ẑ + H μ)`, every observation
    /// linearized at the pre-update mean; `H = [H_x H_m]` touches only the robot and the observed
    /// landmark. A landmark seen for the first time enters with zero information at
    /// `μ_j = g(μ_x, z)` (inverse model) and then receives the same update, so `z − ẑ = 0` for
    /// its initializing observation — the information form of EKF-SLAM's inverse-model
    /// initialization (new landmark `N(g, G_xΣ_xxG_xᵀ + G_zQG_zᵀ)` with `G_z = H_m⁻¹`,
    /// `G_x = −H_m⁻¹H_x`).
    fn plan_measurements(
        &self,
        observations: &[(usize, &Observation)],
    ) -> Result<MeasurementPlan, SlamError> {
        let sensor = &self.config.sensor;
        let pose = self.mean_pose();
        let mu_x = self.info.robot_mean;
        let q_inv = Matrix2::new(sensor.range_std_m.powi(-2), 0.0, 0.0, sensor.bearing_std_rad.powi(-2));
        let n = self.info.landmarks.len();
        let mut plan = MeasurementPlan::default();
        for &(input_index, obs) in observations {
            let id = obs.id.ok_or_else(no_correspondence)?;
            let (index, mean, association) = if let Some(&j) = self.index_of.get(&id) {
                (j, self.info.means[j], Association::Matched(id))
            } else if let Some(pos) = plan.new_landmarks.iter().position(|&(nid, _)| nid == id) {
                (n + pos, plan.new_landmarks[pos].1, Association::Matched(id))
            } else if obs.z.range_m >= MIN_RANGE_M {
                let init = sensor.inverse(&pose, &obs.z);
                plan.new_landmarks.push((id, init));
                (n + plan.new_landmarks.len() - 1, init, Association::New(id))
            } else {
                // A zero-range first sighting carries no bearing: nothing to initialize from.
                plan.associations.push((input_index, Association::Rejected));
                continue;
            };
            let Some((h_x, h_m)) = sensor.jacobians(&pose, &mean) else {
                // The landmark estimate sits on the robot: the bearing is undefined.
                plan.associations.push((input_index, Association::Rejected));
                continue;
            };
            let expected = sensor.predict(&pose, &mean);
            let innovation = sensor.innovation(&obs.z, &expected);
            let y = innovation + h_x * mu_x + h_m * mean;
            let ht_x = h_x.transpose() * q_inv;
            let ht_m = h_m.transpose() * q_inv;
            plan.robot_omega += ht_x * h_x;
            plan.robot_xi += ht_x * y;
            plan.terms.push(MeasurementTerm {
                index,
                omega_mm: ht_m * h_m,
                omega_xm: ht_x * h_m,
                xi_m: ht_m * y,
            });
            plan.associations.push((input_index, association));
        }
        let finite = plan.robot_omega.iter().chain(plan.robot_xi.iter()).all(|v| v.is_finite())
            && plan.new_landmarks.iter().all(|(_, m)| m.iter().all(|v| v.is_finite()))
            && plan.terms.iter().all(|t| {
                t.omega_mm.iter().chain(t.omega_xm.iter()).chain(t.xi_m.iter()).all(|v| v.is_finite())
            });
        if !finite {
            return Err(SlamError::InvalidMeasurement(
                "measurement update would make the information form non-finite".into(),
            ));
        }
        Ok(plan)
    }

    fn snapshot(&self, plans: &[&MeasurementPlan]) -> Undo {
        let n = self.info.landmarks.len();
        let mut touched: Vec<usize> = self.info.active.clone();
        touched.extend(plans.iter().flat_map(|p| p.terms.iter()).map(|t| t.index).filter(|&j| j < n));
        touched.sort_unstable();
        touched.dedup();
        Undo {
            robot_omega: self.info.robot_omega,
            robot_xi: self.info.robot_xi,
            robot_mean: self.info.robot_mean,
            active: self.info.active.clone(),
            fields: touched.into_iter().map(|j| (j, LandmarkFields::of(&self.info.landmarks[j]))).collect(),
            means: Vec::new(),
            landmark_count: n,
            changed_len: self.changed.len(),
            relax_cursor: self.relax_cursor,
            recent: self.recent.clone(),
        }
    }

    /// Undoes an update: links (from the link log, newest first), then fields, means and the
    /// landmarks it created.
    fn restore(&mut self, undo: Undo) {
        let log = self.info.link_log.take().unwrap_or_default();
        for &(i, j, previous) in log.iter().rev() {
            self.info.restore_pair(i, j, previous);
        }
        for &(j, mean) in undo.means.iter().rev() {
            if j < undo.landmark_count {
                self.info.means[j] = mean;
            }
        }
        for (j, fields) in undo.fields {
            fields.restore(&mut self.info.landmarks[j]);
        }
        for lm in self.info.landmarks.drain(undo.landmark_count..) {
            self.index_of.remove(&lm.id);
        }
        self.info.means.truncate(undo.landmark_count);
        self.info.robot_omega = undo.robot_omega;
        self.info.robot_xi = undo.robot_xi;
        self.info.robot_mean = undo.robot_mean;
        self.info.active = undo.active;
        self.changed.truncate(undo.changed_len);
        self.relax_cursor = undo.relax_cursor;
        self.recent = undo.recent;
        self.link_log_buffer = log;
        self.link_log_buffer.clear();
    }

    /// Records deactivated landmarks for relaxation (FIFO, bounded).
    fn note_deactivated(&mut self, deactivated: &[usize]) {
        for &j in deactivated {
            self.recent.retain(|&r| r != j);
            self.recent.push(j);
        }
        let excess = self.recent.len().saturating_sub(RECENT_CAPACITY);
        self.recent.drain(..excess);
    }

    fn commit_measurements(&mut self, plan: &MeasurementPlan) {
        for &(id, mean) in &plan.new_landmarks {
            let j = self.info.push_landmark(id, mean);
            self.index_of.insert(id, j);
        }
        let info = &mut self.info;
        info.robot_omega += plan.robot_omega;
        info.robot_omega = 0.5 * (info.robot_omega + info.robot_omega.transpose());
        info.robot_xi += plan.robot_xi;
        for term in &plan.terms {
            let lm = &mut info.landmarks[term.index];
            lm.omega += term.omega_mm;
            lm.omega = 0.5 * (lm.omega + lm.omega.transpose());
            lm.xi += term.xi_m;
            match &mut lm.robot_link {
                Some(link) => *link += term.omega_xm,
                None => {
                    lm.robot_link = Some(term.omega_xm);
                    info.active.push(term.index);
                }
            }
            lm.last_observed = self.update_count;
            if !lm.changed {
                lm.changed = true;
                self.changed.push(term.index);
            }
        }
    }

    /// The fallible rest of an update after the normal measurement terms are applied:
    /// relocation (if planned), mean recovery, then Thrun's rule if still more than `k` are
    /// active. Returns whether Thrun's rule ran.
    fn finish_update(
        &mut self,
        plan_beta: Option<&MeasurementPlan>,
        undo_means: &mut Vec<(usize, Vector2<f64>)>,
    ) -> Result<bool, SlamError> {
        if let Some(beta) = plan_beta {
            self.marginalize_robot()?;
            self.commit_measurements(beta);
        }
        if self.config.exact_mean_recovery {
            self.recover_mean_exact_logged(Some(undo_means))?;
        } else {
            self.relax_sweeps(self.config.relaxation_sweeps, Some(undo_means));
        }
        let k = self.config.max_active_landmarks;
        let used_thrun = self.config.sparsify && self.info.active.len() > k;
        if used_thrun {
            self.thrun_sparsify(k)?;
        }
        #[cfg(test)]
        if self.fail_after_commit {
            return Err(SlamError::NotPositiveDefinite("injected failure (unit test)"));
        }
        Ok(used_thrun)
    }

    /// Whether applying `observations` would leave more than `k` landmarks active.
    /// Cost O(#obs² + k).
    fn would_overflow(&self, observations: &[Observation]) -> bool {
        let mut newly_active: Vec<LandmarkId> = Vec::new();
        for id in observations.iter().filter_map(|o| o.id) {
            let passive = self.index_of.get(&id).is_none_or(|&j| self.info.landmarks[j].robot_link.is_none());
            if passive && !newly_active.contains(&id) {
                newly_active.push(id);
            }
        }
        self.info.active.len() + newly_active.len() > self.config.max_active_landmarks
    }

    /// Input indices of the observations to hold out for relocation: every observation of the
    /// (up to `k`) nearest already-mapped landmarks in view; empty when fewer than two are in
    /// view (two range-bearing observations are the fewest that fix a pose).
    fn relocation_set(&self, observations: &[Observation]) -> Vec<usize> {
        let mut candidates: Vec<(f64, LandmarkId)> = Vec::new();
        for obs in observations {
            if let Some(id) = obs.id
                && self.index_of.contains_key(&id)
            {
                match candidates.iter_mut().find(|(_, c)| *c == id) {
                    Some(entry) => entry.0 = entry.0.min(obs.z.range_m),
                    None => candidates.push((obs.z.range_m, id)),
                }
            }
        }
        if candidates.len() < 2 {
            return Vec::new();
        }
        candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        candidates.truncate(self.config.max_active_landmarks);
        (0..observations.len())
            .filter(|&i| observations[i].id.is_some_and(|id| candidates.iter().any(|&(_, c)| c == id)))
            .collect()
    }

    /// Marginalizes the robot out exactly (the Schur complement of T04's sparsification with
    /// `m⁰` = all active landmarks; the relocation step of W07):
    /// `Ω_ij −= Ω_xiᵀ Ω_xx⁻¹ Ω_xj`, `ξ_j −= Ω_xjᵀ Ω_xx⁻¹ ξ_x` over the active landmarks, then
    /// the robot block, its links and `ξ_x` are zero (the robot mean is kept as the next
    /// linearization point). O(k²).
    fn marginalize_robot(&mut self) -> Result<(), SlamError> {
        let info = &self.info;
        let chol = info
            .robot_omega
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("SEIF robot information block"))?;
        let links: Vec<(usize, Matrix3x2<f64>)> = info
            .active
            .iter()
            .map(|&j| (j, info.landmarks[j].robot_link.unwrap_or_else(Matrix3x2::zeros)))
            .collect();
        let solved: Vec<Matrix3x2<f64>> = links.iter().map(|(_, l)| chol.solve(l)).collect();
        let xi_solved = chol.solve(&info.robot_xi);
        let mut deltas = Vec::with_capacity(links.len() * (links.len() + 1) / 2);
        for (p, (i, li)) in links.iter().enumerate() {
            for (q, (j, sj)) in links.iter().map(|(j, _)| j).zip(&solved).enumerate().skip(p) {
                let mut delta = -(li.transpose() * sj);
                if p == q {
                    delta = 0.5 * (delta + delta.transpose());
                }
                deltas.push((*i, *j, delta));
            }
        }
        let xi_deltas: Vec<(usize, Vector2<f64>)> =
            links.iter().map(|(j, l)| (*j, -(l.transpose() * xi_solved))).collect();
        if !deltas.iter().all(|(_, _, d)| d.iter().all(|v| v.is_finite()))
            || !xi_deltas.iter().all(|(_, d)| d.iter().all(|v| v.is_finite()))
        {
            return Err(SlamError::NotPositiveDefinite("SEIF robot marginalization (non-finite result)"));
        }
        let info = &mut self.info;
        for (i, j, delta) in deltas {
            info.add_to_pair(i, j, &delta);
        }
        for (j, d) in xi_deltas {
            info.landmarks[j].xi += d;
            info.landmarks[j].robot_link = None;
        }
        let deactivated = std::mem::take(&mut info.active);
        info.robot_omega = Matrix3::zeros();
        info.robot_xi = Vector3::zeros();
        self.note_deactivated(&deactivated);
        Ok(())
    }

    /// SEIF sparsification (T04; PR ch. 12; TUT "Enforcing Sparseness"):
    /// with `a` the robot, `b = m⁰` the landmarks to deactivate and `c = m⁺` those staying
    /// active, `Ω̃ = Ω − Ω⁰ + Ω¹ − Ω²` works out blockwise to
    /// - `Ω̃_aa = Ω_aa − Ω_ab Ω_bb⁻¹ Ω_ba`, `Ω̃_ac = Ω_ac − Ω_ab Ω_bb⁻¹ Ω_bc`, `Ω̃_ab = 0`
    ///   (the robot's conditional given `m⁺` with `m⁻ = 0`, `m⁰` marginalized),
    /// - `Ω̃_uv = Ω_uv − Ω_ua Ω_aa⁻¹ Ω_av` for `u, v ∈ b ∪ c` (the map marginal, robot removed),
    ///   plus `Ω̃_ca Ω̃_aa⁻¹ Ω̃_ac` on the `c × c` blocks (the robot's conditional re-attached),
    ///
    /// and `ξ̃ = ξ + (Ω̃ − Ω)μ`, so the current mean is kept. Which landmarks go to `m⁰`: those
    /// observed least recently, ties broken by the weaker robot link (Frobenius norm of
    /// `Ω_xj`). Cost O(k³) on small dense blocks.
    fn thrun_sparsify(&mut self, k: usize) -> Result<(), SlamError> {
        let info = &self.info;
        if info.active.len() <= k {
            return Ok(());
        }
        let mut order = info.active.clone();
        let strength = |j: usize| info.landmarks[j].robot_link.map_or(0.0, |l| l.norm());
        order.sort_by(|&i, &j| {
            let (li, lj) = (&info.landmarks[i], &info.landmarks[j]);
            lj.last_observed.cmp(&li.last_observed).then(strength(j).total_cmp(&strength(i)))
        });
        let keep = &order[..k];
        let drop = &order[k..];
        // u = b ∪ c, b first.
        let u: Vec<usize> = drop.iter().chain(keep).copied().collect();
        let (nb, nu) = (2 * drop.len(), 2 * u.len());
        let link_of = |j: usize| info.landmarks[j].robot_link.unwrap_or_else(Matrix3x2::zeros);
        let mut o_au = DMatrix::<f64>::zeros(3, nu);
        let mut o_uu = DMatrix::<f64>::zeros(nu, nu);
        for (p, &i) in u.iter().enumerate() {
            o_au.fixed_view_mut::<3, 2>(0, 2 * p).copy_from(&link_of(i));
            for (q, &j) in u.iter().enumerate() {
                o_uu.fixed_view_mut::<2, 2>(2 * p, 2 * q).copy_from(&info.pair(i, j));
            }
        }
        let o_aa = DMatrix::from_column_slice(3, 3, info.robot_omega.as_slice());
        let o_ab = o_au.columns(0, nb).into_owned();
        let o_ac = o_au.columns(nb, nu - nb).into_owned();
        let o_bb = o_uu.view((0, 0), (nb, nb)).into_owned();
        let o_bc = o_uu.view((0, nb), (nb, nu - nb)).into_owned();
        let bb_chol = o_bb.cholesky().ok_or(SlamError::NotPositiveDefinite("SEIF sparsification Ω_bb"))?;
        let bb_inv_ba = bb_chol.solve(&o_ab.transpose());
        let bb_inv_bc = bb_chol.solve(&o_bc);
        let mut t_aa = &o_aa - &o_ab * &bb_inv_ba;
        t_aa = 0.5 * (&t_aa + t_aa.transpose());
        let t_ac = &o_ac - &o_ab * &bb_inv_bc;
        let aa_inv_au = o_aa
            .clone()
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("SEIF robot information block"))?
            .solve(&o_au);
        let t_aa_inv_ac = t_aa
            .clone()
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("SEIF sparsified robot block"))?
            .solve(&t_ac);
        // ΔΩ over (a, u).
        let mut d_uu = -(o_au.transpose() * &aa_inv_au);
        let reattach = t_ac.transpose() * &t_aa_inv_ac;
        let mut view = d_uu.view_mut((nb, nb), (nu - nb, nu - nb));
        view += &reattach;
        d_uu = 0.5 * (&d_uu + d_uu.transpose());
        let d_aa = &t_aa - &o_aa;
        let mut d_au = DMatrix::<f64>::zeros(3, nu);
        d_au.columns_mut(0, nb).copy_from(&(-&o_ab));
        d_au.columns_mut(nb, nu - nb).copy_from(&(&t_ac - &o_ac));
        // ξ̃ − ξ = ΔΩ μ.
        let mu_a = DVector::from_column_slice(info.robot_mean.as_slice());
        let mut mu_u = DVector::<f64>::zeros(nu);
        for (p, &j) in u.iter().enumerate() {
            mu_u.fixed_rows_mut::<2>(2 * p).copy_from(&info.means[j]);
        }
        let dxi_a = &d_aa * &mu_a + &d_au * &mu_u;
        let dxi_u = d_au.transpose() * &mu_a + &d_uu * &mu_u;
        let finite = [&t_aa, &t_ac, &d_uu].iter().all(|m| m.iter().all(|v| v.is_finite()))
            && dxi_a.iter().chain(dxi_u.iter()).all(|v| v.is_finite());
        if !finite {
            return Err(SlamError::NotPositiveDefinite("SEIF sparsification (non-finite result)"));
        }
        // Commit.
        let keep: Vec<usize> = keep.to_vec();
        let drop: Vec<usize> = drop.to_vec();
        let info = &mut self.info;
        info.robot_omega = Matrix3::from_column_slice(t_aa.as_slice());
        info.robot_xi += Vector3::from_column_slice(dxi_a.as_slice());
        for (p, &i) in u.iter().enumerate() {
            info.landmarks[i].xi += Vector2::new(dxi_u[2 * p], dxi_u[2 * p + 1]);
            for (q, &j) in u.iter().enumerate().skip(p) {
                let block: Matrix2<f64> = d_uu.fixed_view::<2, 2>(2 * p, 2 * q).into_owned();
                info.add_to_pair(i, j, &block);
            }
        }
        for &j in &drop {
            info.landmarks[j].robot_link = None;
        }
        for (q, &j) in keep.iter().enumerate() {
            info.landmarks[j].robot_link = Some(t_ac.fixed_view::<3, 2>(0, 2 * q).into_owned());
        }
        info.active.retain(|j| !drop.contains(j));
        self.note_deactivated(&drop);
        Ok(())
    }
}

impl Estimator for SeifSlam {
    fn name(&self) -> &'static str {
        "seif"
    }

    /// Motion update (see `plan_motion` for the equations). `dt_s = 0` is the identity. The
    /// mean stays the exact marginal mean if it was one, so no relaxation runs here; with
    /// `exact_mean_recovery` the mean is re-solved anyway.
    fn predict(&mut self, control: &VelocityControl, dt_s: f64) -> Result<(), SlamError> {
        self.config.motion.check_input(control, dt_s)?;
        if dt_s == 0.0 {
            return Ok(());
        }
        let plan = self.plan_motion(control, dt_s)?;
        let before = self.config.exact_mean_recovery.then(|| self.info.clone());
        self.commit_motion(plan);
        self.info.wrap_heading();
        if self.config.exact_mean_recovery
            && let Err(e) = self.recover_mean_exact()
        {
            if let Some(before) = before {
                self.info = before;
            }
            return Err(e);
        }
        Ok(())
    }

    /// Measurement update, mean recovery, then sparsification down to `k` active landmarks.
    ///
    /// With [`Sparsification::Relocation`], when the active set would exceed `k`, the
    /// observations of the nearest (up to `k`) already-mapped landmarks are held out, the rest
    /// are applied, the robot is marginalized out and re-attached with the held-out ones.
    ///
    /// All inputs are validated and every measurement term is computed (at the pre-update
    /// mean) before anything changes. The later steps can only fail on a numerically
    /// non-positive-definite block; the update is then undone from before-images of the
    /// touched blocks (O(k), or O(N) with `exact_mean_recovery`), so an `Err` always leaves
    /// the filter as it was.
    fn update(&mut self, observations: &[Observation]) -> Result<UpdateReport, SlamError> {
        for obs in observations {
            obs.validate()?;
            if obs.id.is_none() {
                return Err(no_correspondence());
            }
        }
        let relocate = self.config.sparsify
            && self.config.sparsification == Sparsification::Relocation
            && self.would_overflow(observations);
        let held_out = if relocate { self.relocation_set(observations) } else { Vec::new() };
        let plan_beta = if held_out.is_empty() {
            None
        } else {
            let items: Vec<(usize, &Observation)> = held_out.iter().map(|&i| (i, &observations[i])).collect();
            let plan = self.plan_measurements(&items)?;
            // Relocate only if the held-out measurements alone fix the pose.
            well_conditioned(&plan.robot_omega).then_some(plan)
        };
        let items: Vec<(usize, &Observation)> = observations
            .iter()
            .enumerate()
            .filter(|(i, _)| plan_beta.is_none() || !held_out.contains(i))
            .collect();
        let plan_alpha = self.plan_measurements(&items)?;
        let mut undo = match &plan_beta {
            Some(beta) => self.snapshot(&[&plan_alpha, beta]),
            None => self.snapshot(&[&plan_alpha]),
        };
        let mut log = std::mem::take(&mut self.link_log_buffer);
        log.clear();
        self.info.link_log = Some(log);
        self.commit_measurements(&plan_alpha);
        let used_thrun = match self.finish_update(plan_beta.as_ref(), &mut undo.means) {
            Ok(used_thrun) => used_thrun,
            Err(e) => {
                self.restore(undo);
                return Err(e);
            }
        };
        self.link_log_buffer = self.info.link_log.take().unwrap_or_default();
        self.link_log_buffer.clear();
        if plan_beta.is_some() {
            self.counts.relocations += 1;
        }
        if used_thrun {
            self.counts.thrun += 1;
        }
        self.info.wrap_heading();
        self.update_count += 1;
        let mut associations = vec![Association::Rejected; observations.len()];
        for &(i, a) in plan_alpha.associations.iter().chain(plan_beta.iter().flat_map(|p| &p.associations)) {
            associations[i] = a;
        }
        Ok(UpdateReport { associations })
    }

    fn pose(&self) -> Pose2 {
        Pose2::from_vector(&self.info.robot_mean)
    }

    /// See [`SeifSlam::try_pose_covariance`]; NaN-filled if the solve fails (it cannot for a
    /// positive-definite `Ω`, which every update preserves).
    fn pose_covariance(&self) -> Matrix3<f64> {
        self.try_pose_covariance().unwrap_or_else(|_| Matrix3::from_element(f64::NAN))
    }

    fn landmark_count(&self) -> usize {
        self.info.landmarks.len()
    }

    /// In order of first sighting.
    fn landmark_ids(&self) -> Vec<LandmarkId> {
        self.info.landmarks.iter().map(|lm| lm.id).collect()
    }

    /// The current (relaxed) mean and the exact marginal covariance from
    /// [`SeifSlam::try_landmark_covariance`] (NaN-filled if the solve fails). Cost
    /// O(nnz(Ω)·iterations); calling it for all N landmarks is O(N²)-ish.
    fn landmark(&self, id: LandmarkId) -> Option<LandmarkEstimate> {
        let &j = self.index_of.get(&id)?;
        let cov = self.try_landmark_covariance(id).unwrap_or_else(|_| Matrix2::from_element(f64::NAN));
        Some(LandmarkEstimate { id, mean: self.info.means[j], cov })
    }

    /// All landmarks with exact marginal covariances, computed in batches by
    /// [`SeifSlam::try_landmark_covariances`] (NaN-filled if the solve fails).
    fn landmarks(&self) -> Vec<LandmarkEstimate> {
        let ids = self.landmark_ids();
        let covs = self
            .try_landmark_covariances(&ids)
            .unwrap_or_else(|_| vec![Matrix2::from_element(f64::NAN); ids.len()]);
        ids.iter()
            .zip(covs)
            .enumerate()
            .map(|(j, (&id, cov))| LandmarkEstimate { id, mean: self.info.means[j], cov })
            .collect()
    }

    fn take_changed(&mut self) -> Vec<LandmarkId> {
        let mut ids: Vec<LandmarkId> = self
            .changed
            .drain(..)
            .map(|j| {
                self.info.landmarks[j].changed = false;
                self.info.landmarks[j].id
            })
            .collect();
        ids.sort_unstable();
        ids.dedup();
        ids
    }
}
