//! EKF-SLAM (Smith, Self, Cheeseman 1990) with known and unknown correspondences.
//!
//! The belief is one Gaussian over the stacked state `[x, y, θ, m1x, m1y, m2x, ...]` (robot
//! pose in the map frame, then landmark positions in the map frame [m, m, rad, m, ...]) with a
//! dense covariance — the representation of the "Kalman Filters" slide of Thrun's SLAM
//! tutorial (`../shared/seeds/000_*.txt`), whose "EKF Solution" slide also names its cost,
//! O(N²) per update, and its weak spot, data association (handled in [`crate::association`]).
//!
//! # Conventions (shared with SEIF; its tests compare against this filter)
//! - **Prediction** changes only the robot's rows and columns:
//!   `P_rr ← G P_rr Gᵀ + R`, `P_rm ← G P_rm` (O(N)), with `G`, `R` from
//!   [`VelocityMotionModel`] (Probabilistic Robotics Table 10.1 lines 2–5, which write it with
//!   the projection `F_x`; everything outside the robot block of `G` is the identity).
//! - **Update**: all observations of one [`Estimator::update`] call are one batched EKF update
//!   linearized at the pre-update mean.
//!   1. Landmarks seen for the first time are added by the inverse model at the pre-update pose
//!      mean: `m = g(μ_x, z)`, `P_mm = G_x P_xx G_xᵀ + G_z Q G_zᵀ`, `P_m· = G_x P_x·`
//!      (J. Solà, "Simultaneous localization and mapping with the extended Kalman filter",
//!      2014, §"landmark initialization"). The initializing measurement is not applied again.
//!      This equals "new landmark with zero information, then add its measurement's
//!      information `HᵀQ⁻¹H`": the innovation of that measurement at `m` is zero and, since
//!      `G_x = −H_m⁻¹H_x` and `G_z = H_m⁻¹`, the information form gives the same joint
//!      covariance.
//!   2. Every other observation (re-observations of known landmarks, and further sightings of
//!      a just-initialized landmark, linearized at its initial mean) is stacked into one
//!      measurement with `H` (2n × (3+2N), only its nonzero 2×3 and 2×2 blocks are formed),
//!      innovation `ν = z − h(μ)` (bearing wrapped) and block-diagonal `Q`:
//!      `W = P Hᵀ`, `S = H P Hᵀ + Q = L Lᵀ` (Cholesky), `μ ← μ + W S⁻¹ ν`,
//!      `P ← P − W S⁻¹ Wᵀ` (the Kalman filter of the tutorial's "Kalman Filters" slide,
//!      `K = Σ Hᵀ (H Σ Hᵀ + Σ_z)⁻¹`, `Σ ← (I − K H) Σ`, with `K = W S⁻¹`).
//!
//!   With `V = W L⁻ᵀ` the covariance update is the symmetric rank-2n downdate `P ← P − V Vᵀ`
//!   and `μ ← μ + V (L⁻¹ ν)`.
//!
//! # Storage
//! Only the lower triangle of `P` is stored (column-major, in a buffer with spare capacity):
//! `P` is exactly symmetric by construction, and the downdate — which dominates, (3+2N)²·n
//! multiply-adds — is a panel-wise gemm over the lower triangle only, touching half the
//! memory a full update (or an upper-triangle update plus mirror) would. [`EkfSlam::covariance`]
//! materializes the full matrix on demand.
//!
//! # Errors
//! An `Err` leaves the state untouched: inputs are validated first, new landmarks are staged
//! in spare covariance storage outside the active block, and the update is checked (finite,
//! non-negative diagonal, no overflow possible) before anything is committed.
//!
//! # Correspondences
//! An [`Observation`] with `id: Some(id)` is used as landmark `id` (known correspondence;
//! `id` must be below [`AssociationConfig::first_anonymous_id`]). A known-id re-observation
//! whose innovation fails the validation gate [`AssociationConfig::known_id_gate_chi2`]
//! (Mahalanobis² against its own `S`) is rejected: real sensors misread ids (MR.CLAM's
//! barcodes name a valid but wrong landmark now and then). With `id: None` the
//! landmark is found by [`crate::association::associate`] against the pre-update mean, and the
//! resulting matches of the scan are then checked together by
//! [`crate::association::prune_jointly_incompatible`] on the stacked `ν`, `S` of the batch
//! (the known-id measurements that passed their gate count in that test but are never
//! dropped by it). New anonymous
//! landmarks get ids counting up from `first_anonymous_id` (never reused) and stay
//! *tentative* until confirmed. Mixed input is allowed; anonymous observations may match
//! landmarks with known ids. Anonymous observations are not matched against landmarks first
//! seen (by known id) in the same call.
//!
//! Tentative landmarks are part of the state and are exported by [`Estimator::landmark_ids`]
//! and [`Estimator::landmarks`] like every other (the trait counts them); use
//! [`EkfSlam::is_tentative`] or [`EkfSlam::confirmed_landmark_ids`] to leave them out. When
//! one expires it is marginalized out (its rows and columns deleted) and its id is reported by
//! [`Estimator::take_changed`], after which [`Estimator::landmark`] returns `None` for it.

use crate::association::{
    self, AssociationConfig, Decision, LandmarkGrid, ObservationQuery, TentativeTracker,
};
use crate::error::SlamError;
use crate::estimator::{
    Association, Estimator, LandmarkEstimate, LandmarkId, Observation, RangeBearing, UpdateReport,
    VelocityControl,
};
use crate::geometry::{Pose2, wrap_angle};
use crate::measurement::{MIN_RANGE_M, RangeBearingModel};
use crate::motion::VelocityMotionModel;
use nalgebra::{DMatrix, DVector, DVectorView, Matrix2, Matrix2x3, Matrix3, SMatrix, Vector2};
use std::collections::{BTreeSet, HashMap};

/// Configuration of [`EkfSlam`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EkfConfig {
    /// Motion model and its noise.
    pub motion: VelocityMotionModel,
    /// Landmark sensor model and its noise.
    pub sensor: RangeBearingModel,
    /// Start pose, `map_from_robot`.
    pub initial_pose: Pose2,
    /// Covariance of the start pose `[x, y, θ]`; zero (the default) means a known start,
    /// which fixes the map frame.
    pub initial_pose_cov: Matrix3<f64>,
    /// Data association and tentative-landmark thresholds (anonymous observations only).
    pub association: AssociationConfig,
}

impl Default for EkfConfig {
    fn default() -> Self {
        Self {
            motion: VelocityMotionModel::default(),
            sensor: RangeBearingModel::default(),
            initial_pose: Pose2::identity(),
            initial_pose_cov: Matrix3::zeros(),
            association: AssociationConfig::default(),
        }
    }
}

/// Width of the column panels of the lower-triangle downdate: each panel is one gemm; the
/// panels' upper overlap (the diagonal blocks) wastes about `PANEL_COLS / n` of the work.
const PANEL_COLS: usize = 128;

/// Robot pose dimensions at the front of the state.
const POSE_DIM: usize = 3;

/// EKF-SLAM over a dense covariance; see the [module documentation](self).
#[derive(Debug, Clone)]
pub struct EkfSlam {
    config: EkfConfig,
    /// State mean `[x, y, θ, m1x, m1y, ...]`, length `dim`.
    mean: DVector<f64>,
    /// Covariance storage: the lower triangle (row ≥ column) of the leading `dim × dim` block
    /// is the state covariance. Everything else — the strict upper triangle and the spare
    /// capacity where new landmarks are staged — is meaningless.
    cov: DMatrix<f64>,
    /// State dimension `3 + 2N`.
    dim: usize,
    /// Landmark id of each slot; slot `k` occupies state indices `3 + 2k`, `4 + 2k`.
    slot_ids: Vec<LandmarkId>,
    /// Inverse of `slot_ids`.
    slots: HashMap<LandmarkId, usize>,
    tentative: TentativeTracker,
    grid: LandmarkGrid,
    next_anonymous_id: LandmarkId,
    changed: BTreeSet<LandmarkId>,
}

/// Where a measurement of the batch goes.
#[derive(Debug, Clone, Copy)]
enum Target {
    /// An existing landmark slot.
    Existing(usize),
    /// The `k`-th landmark initialized in this update.
    New(usize),
}

/// A landmark initialized in this update.
#[derive(Debug, Clone, Copy)]
struct NewLandmark {
    id: LandmarkId,
    tentative: bool,
    /// `g(μ_x, z)` [m].
    position: Vector2<f64>,
    /// `∂g/∂x`, `∂g/∂z` of the inverse model.
    g_x: Matrix2x3<f64>,
    g_z: Matrix2<f64>,
}

/// What each observation of one update does (see [`EkfSlam::plan`]).
#[derive(Debug)]
struct Plan {
    /// One entry per observation, in input order.
    report: Vec<Association>,
    /// Landmarks to initialize, in slot order.
    new_landmarks: Vec<NewLandmark>,
    /// Observations used as measurements, and of which landmark.
    targets: Vec<(usize, Target)>,
    /// The anonymous-id counter after this update.
    next_anonymous_id: LandmarkId,
}

/// One linearized measurement of the stacked update.
#[derive(Debug, Clone, Copy)]
struct Linearized {
    /// Index of the observation in the update's input.
    obs: usize,
    /// Matched by data association (may be dropped by the joint test), not by a known id.
    anonymous: bool,
    /// State index of the landmark's x coordinate.
    index: usize,
    nu: Vector2<f64>,
    h_x: Matrix2x3<f64>,
    h_m: Matrix2<f64>,
}

/// Removes the stacked measurements `dropped` (row indices) from `rows`, `W`, `S` and `ν`, and
/// reports their observations as rejected.
fn drop_rows(
    dropped: &[usize],
    rows: &mut Vec<Linearized>,
    w: &mut DMatrix<f64>,
    s: &mut DMatrix<f64>,
    nu: &mut DVector<f64>,
    report: &mut [Association],
) {
    if dropped.is_empty() {
        return;
    }
    for &r in dropped {
        report[rows[r].obs] = Association::Rejected;
    }
    let keep: Vec<usize> = (0..rows.len()).filter(|r| !dropped.contains(r)).collect();
    let idx: Vec<usize> = keep.iter().flat_map(|&r| [2 * r, 2 * r + 1]).collect();
    *w = w.select_columns(idx.iter());
    *s = s.select_rows(idx.iter()).select_columns(idx.iter());
    *nu = nu.select_rows(idx.iter());
    *rows = keep.iter().map(|&r| rows[r]).collect();
}

/// Largest eigenvalue of a symmetric 2×2 matrix.
fn lambda_max(m: &Matrix2<f64>) -> f64 {
    let half_trace = 0.5 * (m[(0, 0)] + m[(1, 1)]);
    let half_diff = 0.5 * (m[(0, 0)] - m[(1, 1)]);
    half_trace + half_diff.hypot(0.5 * (m[(0, 1)] + m[(1, 0)]))
}

fn non_finite(what: &'static str, value: f64) -> SlamError {
    SlamError::NonFinite { what, value }
}

impl EkfSlam {
    /// Creates a filter at `config.initial_pose` with no landmarks, after validating every
    /// parameter (`initial_pose_cov` must be finite, symmetric and positive semidefinite).
    pub fn new(config: EkfConfig) -> Result<Self, SlamError> {
        config.motion.validate()?;
        config.sensor.validate()?;
        config.association.validate()?;
        if !config.initial_pose.is_finite() {
            return Err(SlamError::InvalidParameter {
                name: "initial_pose",
                reason: "must be finite".into(),
            });
        }
        let p0 = config.initial_pose_cov;
        let scale = p0.abs().max().max(f64::MIN_POSITIVE);
        if !p0.iter().all(|v| v.is_finite())
            || (p0 - p0.transpose()).abs().max() > 1e-12 * scale
            || p0.symmetric_eigenvalues().min() < -1e-12 * scale
        {
            return Err(SlamError::InvalidParameter {
                name: "initial_pose_cov",
                reason: "must be finite, symmetric and positive semidefinite".into(),
            });
        }
        let capacity = POSE_DIM + 2 * 32;
        let mut cov = DMatrix::zeros(capacity, capacity);
        cov.view_mut((0, 0), (3, 3)).copy_from(&(0.5 * (p0 + p0.transpose())));
        Ok(Self {
            grid: LandmarkGrid::new(config.association.grid_cell_m)?,
            next_anonymous_id: config.association.first_anonymous_id,
            mean: DVector::from_column_slice(config.initial_pose.to_vector().as_slice()),
            cov,
            dim: POSE_DIM,
            slot_ids: Vec::new(),
            slots: HashMap::new(),
            tentative: TentativeTracker::new(),
            changed: BTreeSet::new(),
            config,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EkfConfig {
        &self.config
    }

    /// Dimension of the state, `3 + 2N`.
    pub fn state_dim(&self) -> usize {
        self.dim
    }

    /// The state mean `[x, y, θ, m1x, m1y, ...]` (map frame; [m, m, rad, m, m, ...]).
    pub fn mean(&self) -> DVectorView<'_, f64> {
        self.mean.rows(0, self.dim)
    }

    /// The full state covariance (`state_dim × state_dim`, exactly symmetric), copied out of
    /// the lower-triangle storage. O(N²).
    pub fn covariance(&self) -> DMatrix<f64> {
        DMatrix::from_fn(self.dim, self.dim, |i, j| self.get(i, j))
    }

    /// Covariance entry `P[i, j]` from the lower-triangle storage.
    fn get(&self, i: usize, j: usize) -> f64 {
        if i >= j { self.cov[(i, j)] } else { self.cov[(j, i)] }
    }

    /// Index in the state of landmark `id`'s x coordinate (y follows), or `None`.
    pub fn state_index(&self, id: LandmarkId) -> Option<usize> {
        self.slots.get(&id).map(|&k| POSE_DIM + 2 * k)
    }

    /// True if `id` is a tentative landmark (created from anonymous detections, not yet seen
    /// `tentative_min_sightings` times).
    pub fn is_tentative(&self, id: LandmarkId) -> bool {
        self.tentative.is_tentative(id)
    }

    /// Ids of the confirmed (non-tentative) landmarks, in state order.
    pub fn confirmed_landmark_ids(&self) -> Vec<LandmarkId> {
        self.slot_ids.iter().copied().filter(|&id| !self.tentative.is_tentative(id)).collect()
    }

    /// Marginalizes landmark `id` out of the state: deletes its rows and columns (exact for a
    /// Gaussian). O(N²). The id is reported by the next [`Estimator::take_changed`].
    pub fn remove_landmark(&mut self, id: LandmarkId) -> Result<(), SlamError> {
        let &slot = self.slots.get(&id).ok_or(SlamError::UnknownLandmark(id))?;
        self.remove_slots(&[slot]);
        Ok(())
    }

    fn landmark_mean(&self, slot: usize) -> Vector2<f64> {
        let i = POSE_DIM + 2 * slot;
        Vector2::new(self.mean[i], self.mean[i + 1])
    }

    /// The `R × C` covariance block at `(i, j)`, read symmetrically.
    fn block<const R: usize, const C: usize>(&self, i: usize, j: usize) -> SMatrix<f64, R, C> {
        SMatrix::from_fn(|a, b| self.get(i + a, j + b))
    }

    /// Innovation and its covariance for measuring `z` of landmark `slot` from the current
    /// mean: `S = H_x P_rr H_xᵀ + H_x P_rm H_mᵀ + H_m P_mr H_xᵀ + H_m P_mm H_mᵀ + Q`.
    fn innovation_against(
        &self,
        pose: &Pose2,
        z: &RangeBearing,
        slot: usize,
    ) -> Option<association::Innovation> {
        let m = self.landmark_mean(slot);
        let (h_x, h_m) = self.config.sensor.jacobians(pose, &m)?;
        let i = POSE_DIM + 2 * slot;
        let cross = h_x * self.block::<3, 2>(0, i) * h_m.transpose();
        let cov = h_x * self.block::<3, 3>(0, 0) * h_x.transpose()
            + cross
            + cross.transpose()
            + h_m * self.block::<2, 2>(i, i) * h_m.transpose()
            + self.config.sensor.noise();
        let nu = self.config.sensor.innovation(z, &self.config.sensor.predict(pose, &m));
        Some(association::Innovation { nu, cov })
    }

    /// Makes sure the covariance storage holds at least `needed × needed`, growing by ~1/8 so
    /// that adding landmarks one by one does not copy the O(N²) matrix every time.
    fn ensure_capacity(&mut self, needed: usize) {
        let cap = self.cov.nrows();
        if needed <= cap {
            return;
        }
        let new_cap = needed.max(cap + cap / 8 + 32);
        let mut grown = DMatrix::zeros(new_cap, new_cap);
        grown.view_mut((0, 0), (self.dim, self.dim)).copy_from(&self.cov.view((0, 0), (self.dim, self.dim)));
        self.cov = grown;
    }

    /// Deletes the given landmark slots (state rows/columns), compacting in place.
    fn remove_slots(&mut self, remove: &[usize]) {
        if remove.is_empty() {
            return;
        }
        let mut keep: Vec<usize> = (0..POSE_DIM).collect();
        let mut kept_ids = Vec::with_capacity(self.slot_ids.len());
        for (slot, &id) in self.slot_ids.iter().enumerate() {
            if remove.contains(&slot) {
                self.changed.insert(id);
                self.tentative.forget(id);
            } else {
                keep.push(POSE_DIM + 2 * slot);
                keep.push(POSE_DIM + 2 * slot + 1);
                kept_ids.push(id);
            }
        }
        // Column-major compaction of the lower triangle with the storage's leading dimension:
        // every destination (i', j') precedes its source (i, j) in memory and sources are
        // visited in increasing order, so no value is overwritten before it is read.
        let cap = self.cov.nrows();
        let data = self.cov.as_mut_slice();
        for (j_new, &j_old) in keep.iter().enumerate() {
            for (i_new, &i_old) in keep.iter().enumerate().skip(j_new) {
                data[i_new + j_new * cap] = data[i_old + j_old * cap];
            }
        }
        self.mean = DVector::from_iterator(keep.len(), keep.iter().map(|&i| self.mean[i]));
        self.dim = keep.len();
        self.slot_ids = kept_ids;
        self.slots = self.slot_ids.iter().enumerate().map(|(k, &id)| (id, k)).collect();
    }

    /// Writes landmark `lm`'s rows at state index `s` (in spare storage, `s ≥ dim` of the
    /// committed state): `P_m,0..s = G_x P_x,0..s`, `P_mm = G_x P_xx G_xᵀ + G_z Q G_zᵀ`.
    /// Columns `0..s` include landmarks staged before it in the same update. Fails (leaving
    /// only spare storage written) if a value is not finite.
    fn stage_new_landmark(&mut self, s: usize, lm: &NewLandmark) -> Result<(), SlamError> {
        let g_x = lm.g_x;
        let q = self.config.sensor.noise();
        let p_xx = self.block::<3, 3>(0, 0);
        let p_mm = g_x * p_xx * g_x.transpose() + lm.g_z * q * lm.g_z.transpose();
        // P_x,r for r < 3 is the symmetric robot block; for r ≥ 3 it is row r of the robot
        // columns (lower triangle, contiguous). The result is rows s, s+1 of column r.
        let rows: Vec<[f64; 2]> = (0..s)
            .map(|r| {
                let p_xr = [self.get(0, r), self.get(1, r), self.get(2, r)];
                let v = |a: usize| g_x[(a, 0)] * p_xr[0] + g_x[(a, 1)] * p_xr[1] + g_x[(a, 2)] * p_xr[2];
                [v(0), v(1)]
            })
            .collect();
        let position = lm.position.iter();
        if let Some(&v) = rows.iter().flatten().chain(p_mm.iter()).chain(position).find(|v| !v.is_finite()) {
            return Err(non_finite("new landmark", v));
        }
        for (r, v) in rows.into_iter().enumerate() {
            self.cov[(s, r)] = v[0];
            self.cov[(s + 1, r)] = v[1];
        }
        self.cov[(s, s)] = p_mm[(0, 0)];
        self.cov[(s + 1, s)] = 0.5 * (p_mm[(1, 0)] + p_mm[(0, 1)]);
        self.cov[(s + 1, s + 1)] = p_mm[(1, 1)];
        Ok(())
    }

    /// Lower triangle of `P[0..n, 0..n] −= V Vᵀ`, with `V` (n × m) and `Vt = Vᵀ`: per column
    /// panel `c0..c1`, one gemm `P[c0..n, c0..c1] −= V[c0..n, :] Vt[:, c0..c1]` (the strict
    /// upper part of the diagonal block is computed too, and ignored). ≈ (n²/2)·m multiply-adds.
    fn lower_downdate(&mut self, n: usize, v: &DMatrix<f64>, vt: &DMatrix<f64>) {
        let mut c0 = 0;
        while c0 < n {
            let w = PANEL_COLS.min(n - c0);
            self.cov.view_mut((c0, c0), (n - c0, w)).gemm(-1.0, &v.rows(c0, n - c0), &vt.columns(c0, w), 1.0);
            c0 += w;
        }
    }

    /// Decides what each observation of an update does, against the pre-update mean `pose`
    /// and map: known ids first (re-observation, or a new landmark), then data association
    /// for the anonymous ones. Only the spatial grid is modified.
    fn plan(&mut self, observations: &[Observation], pose: &Pose2) -> Result<Plan, SlamError> {
        let sensor = self.config.sensor;
        let assoc_config = self.config.association;
        let new_landmark = |id: LandmarkId, tentative: bool, z| {
            let (g_x, g_z) = sensor.inverse_jacobians(pose, z);
            NewLandmark { id, tentative, position: sensor.inverse(pose, z), g_x, g_z }
        };
        let mut plan = Plan {
            report: vec![Association::Rejected; observations.len()],
            new_landmarks: Vec::new(),
            targets: Vec::new(),
            next_anonymous_id: self.next_anonymous_id,
        };
        // Below MIN_RANGE_M the bearing is meaningless: such observations are rejected.
        let usable = |obs: &Observation| obs.z.range_m >= MIN_RANGE_M;

        // Known correspondences.
        let mut staged_ids: HashMap<LandmarkId, usize> = HashMap::new();
        let mut claimed = Vec::new();
        for (i, obs) in observations.iter().enumerate() {
            let Some(id) = obs.id.filter(|_| usable(obs)) else { continue };
            if let Some(&slot) = self.slots.get(&id) {
                plan.targets.push((i, Target::Existing(slot)));
                claimed.push(id);
                plan.report[i] = Association::Matched(id);
            } else if let Some(&k) = staged_ids.get(&id) {
                plan.targets.push((i, Target::New(k)));
                plan.report[i] = Association::Matched(id);
            } else {
                staged_ids.insert(id, plan.new_landmarks.len());
                plan.new_landmarks.push(new_landmark(id, false, &obs.z));
                plan.report[i] = Association::New(id);
            }
        }

        // Unknown correspondences.
        let anonymous: Vec<usize> = (0..observations.len())
            .filter(|&i| observations[i].id.is_none() && usable(&observations[i]))
            .collect();
        if anonymous.is_empty() {
            return Ok(plan);
        }
        self.grid.clear();
        let mut landmark_lambda_max: f64 = 0.0;
        for (slot, &id) in self.slot_ids.iter().enumerate() {
            self.grid.insert(id, self.landmark_mean(slot));
            let i = POSE_DIM + 2 * slot;
            landmark_lambda_max = landmark_lambda_max.max(lambda_max(&self.block::<2, 2>(i, i)));
        }
        let p_xx = self.block::<3, 3>(0, 0);
        let q = sensor.noise();
        let queries: Vec<ObservationQuery> = anonymous
            .iter()
            .map(|&i| {
                let z = &observations[i].z;
                let (g_x, g_z) = sensor.inverse_jacobians(pose, z);
                let from_pose = lambda_max(&(g_x * p_xx * g_x.transpose()));
                let sensor_cov_in_map = g_z * q * g_z.transpose();
                // Cov(m_j − g(x, z)) ≤ (√λ(G_x P_xx G_xᵀ) + √λ(P_mm))² + λ(G_z Q G_zᵀ) in the
                // spectral norm, whatever the correlation of robot and landmark (Cauchy–
                // Schwarz); a landmark farther than √(χ²_new · bound) from the implied point
                // has d² > χ²_new in the linearized model.
                let bound = (from_pose.max(0.0).sqrt() + landmark_lambda_max.max(0.0).sqrt()).powi(2)
                    + lambda_max(&sensor_cov_in_map).max(0.0);
                ObservationQuery {
                    point_in_map: sensor.inverse(pose, z),
                    sensor_cov_in_map,
                    search_radius_m: (assoc_config.new_landmark_chi2 * bound).sqrt()
                        + assoc_config.search_slack_m,
                }
            })
            .collect();
        let decisions = association::associate(&assoc_config, &self.grid, &queries, &claimed, |q, id| {
            let slot = *self.slots.get(&id)?;
            self.innovation_against(pose, &observations[anonymous[q]].z, slot)
        });
        for (q, decision) in decisions.into_iter().enumerate() {
            let i = anonymous[q];
            match decision {
                Decision::Matched { landmark, .. } => {
                    plan.targets.push((i, Target::Existing(self.slots[&landmark])));
                    plan.report[i] = Association::Matched(landmark);
                }
                Decision::New => {
                    let id = plan.next_anonymous_id;
                    plan.next_anonymous_id =
                        id.checked_add(1).ok_or_else(|| SlamError::InvalidParameter {
                            name: "first_anonymous_id",
                            reason: "estimator-assigned landmark ids exhausted".into(),
                        })?;
                    plan.new_landmarks.push(new_landmark(
                        id,
                        assoc_config.tentative_min_sightings > 1,
                        &observations[i].z,
                    ));
                    plan.report[i] = Association::New(id);
                }
                Decision::Rejected(_) => {}
            }
        }
        Ok(plan)
    }

    /// Linearizes every non-initializing measurement at the pre-update mean (a new landmark's
    /// pre-update mean is its initial position), in input order. A measurement of a landmark
    /// on top of the robot (undefined bearing) is rejected instead.
    fn linearize(
        &self,
        observations: &[Observation],
        pose: &Pose2,
        targets: &[(usize, Target)],
        new_landmarks: &[NewLandmark],
        report: &mut [Association],
    ) -> Vec<Linearized> {
        let sensor = &self.config.sensor;
        let mut targets = targets.to_vec();
        targets.sort_by_key(|t| t.0);
        let mut rows = Vec::with_capacity(targets.len());
        for (i, target) in targets {
            let (index, m) = match target {
                Target::Existing(slot) => (POSE_DIM + 2 * slot, self.landmark_mean(slot)),
                Target::New(k) => (self.dim + 2 * k, new_landmarks[k].position),
            };
            let Some((h_x, h_m)) = sensor.jacobians(pose, &m) else {
                report[i] = Association::Rejected;
                continue;
            };
            let nu = sensor.innovation(&observations[i].z, &sensor.predict(pose, &m));
            rows.push(Linearized { obs: i, anonymous: observations[i].id.is_none(), index, nu, h_x, h_m });
        }
        rows
    }

    /// The batched Kalman update over the first `n` (staged) state dimensions, without
    /// touching the state: the known-id validation gate (`known_id_gate_chi2`, each
    /// re-observation against its own block of S), joint compatibility of the anonymous
    /// matches (the known ids that passed count; dropped ones become `Rejected` in `report`),
    /// then the Kalman step
    /// into `mean`. Returns `Vᵀ` for the covariance downdate, or `None` if nothing is left.
    fn batched_update(
        &self,
        mut rows: Vec<Linearized>,
        n: usize,
        mean: &mut DVector<f64>,
        report: &mut [Association],
    ) -> Result<Option<DMatrix<f64>>, SlamError> {
        if rows.is_empty() {
            return Ok(None);
        }
        let (mut w, mut s, mut nu) = self.stacked_innovation(&rows, n);
        // Known-id outliers first: each re-observation against its own 2×2 block of S.
        let gate = self.config.association.known_id_gate_chi2;
        let outliers: Vec<usize> = (0..rows.len())
            .filter(|&r| !rows[r].anonymous && rows[r].index < self.dim)
            .filter(|&r| {
                let s_rr = s.fixed_view::<2, 2>(2 * r, 2 * r).into_owned();
                let nu_r = nu.fixed_rows::<2>(2 * r).into_owned();
                s_rr.cholesky().is_none_or(|c| nu_r.dot(&c.solve(&nu_r)) > gate)
            })
            .collect();
        drop_rows(&outliers, &mut rows, &mut w, &mut s, &mut nu, report);
        let removable: Vec<bool> = rows.iter().map(|r| r.anonymous).collect();
        if removable.contains(&true) {
            let dropped = association::prune_jointly_incompatible(
                &s,
                &nu,
                &removable,
                self.config.association.joint_gate_probability,
            );
            drop_rows(&dropped, &mut rows, &mut w, &mut s, &mut nu, report);
        }
        if rows.is_empty() {
            return Ok(None);
        }
        self.kalman_factors(w, s, nu, mean).map(Some)
    }

    /// For the stacked linearized measurements `rows` over the first `n` state dimensions:
    /// `W = P Hᵀ` (n × 2k), `S = H P Hᵀ + Q` (2k × 2k) and `ν` (2k), from `H`'s nonzero blocks
    /// only — O(n·k) for `W`, O(k²) for `S`.
    fn stacked_innovation(
        &self,
        rows: &[Linearized],
        n: usize,
    ) -> (DMatrix<f64>, DMatrix<f64>, DVector<f64>) {
        let m = 2 * rows.len();
        // W: column 2r+a combines the 3 robot columns and landmark r's 2 columns of P.
        let robot = self.full_columns::<3>(0, n);
        let mut w = DMatrix::<f64>::zeros(n, m);
        for (r, row) in rows.iter().enumerate() {
            let landmark = self.full_columns::<2>(row.index, n);
            for a in 0..2 {
                let c = 2 * r + a;
                let out = &mut w.as_mut_slice()[c * n..(c + 1) * n];
                for (l, col) in robot.iter().enumerate() {
                    let coeff = row.h_x[(a, l)];
                    out.iter_mut().zip(col).for_each(|(o, p)| *o += coeff * p);
                }
                for (l, col) in landmark.iter().enumerate() {
                    let coeff = row.h_m[(a, l)];
                    out.iter_mut().zip(col).for_each(|(o, p)| *o += coeff * p);
                }
            }
        }
        // S = H W + Q.
        let mut s = DMatrix::<f64>::zeros(m, m);
        for (r, row) in rows.iter().enumerate() {
            for a in 0..2 {
                for c in 0..m {
                    let mut v = 0.0;
                    for l in 0..3 {
                        v += row.h_x[(a, l)] * w[(l, c)];
                    }
                    v += row.h_m[(a, 0)] * w[(row.index, c)] + row.h_m[(a, 1)] * w[(row.index + 1, c)];
                    s[(2 * r + a, c)] = v;
                }
            }
        }
        let q = self.config.sensor.noise();
        let mut s = 0.5 * (&s + s.transpose());
        for r in 0..rows.len() {
            let mut block = s.view_mut((2 * r, 2 * r), (2, 2));
            block += q;
        }
        let nu = DVector::from_iterator(m, rows.iter().flat_map(|row| [row.nu[0], row.nu[1]]));
        (w, s, nu)
    }

    /// The Kalman step from `W`, `S`, `ν`, computed without touching the state: `S = L Lᵀ`,
    /// returns `Vᵀ = L⁻¹ Wᵀ` (so that `V Vᵀ = W S⁻¹ Wᵀ`) and adds `V (L⁻¹ ν) = W S⁻¹ ν` to
    /// `mean` (heading wrapped). Fails if `S` is not positive definite, if anything is
    /// non-finite, or if the downdate would make a variance negative or could overflow.
    fn kalman_factors(
        &self,
        w: DMatrix<f64>,
        s: DMatrix<f64>,
        mut nu: DVector<f64>,
        mean: &mut DVector<f64>,
    ) -> Result<DMatrix<f64>, SlamError> {
        let (n, m) = w.shape();
        let l =
            s.cholesky().ok_or(SlamError::NotPositiveDefinite("innovation covariance S = H P Hᵀ + Q"))?.l();
        let mut vt = w.transpose();
        if !l.solve_lower_triangular_mut(&mut vt) || !l.solve_lower_triangular_mut(&mut nu) {
            return Err(SlamError::NotPositiveDefinite("innovation covariance S = H P Hᵀ + Q"));
        }
        let mut updated = &*mean + vt.tr_mul(&nu);
        updated[2] = wrap_angle(updated[2]);
        if let Some(&v) = vt.iter().chain(updated.iter()).find(|v| !v.is_finite()) {
            return Err(non_finite("EKF update", v));
        }
        // The downdate keeps the diagonal non-negative (up to rounding), and cannot overflow:
        // |P_ij| ≤ max P_ii (P is PSD) and |(V Vᵀ)_ij| ≤ m·max|V|².
        let mut max_diag: f64 = 0.0;
        for i in 0..n {
            let p_ii = self.cov[(i, i)];
            let new_ii = p_ii - vt.column(i).norm_squared();
            if new_ii < -1e-9 * p_ii.abs().max(f64::MIN_POSITIVE) {
                return Err(SlamError::NotPositiveDefinite("posterior covariance (negative variance)"));
            }
            max_diag = max_diag.max(p_ii.abs());
        }
        let max_v = vt.amax();
        let bound = max_diag + m as f64 * max_v * max_v;
        // Also catches a NaN bound.
        if bound.is_nan() || bound > 1e300 {
            return Err(non_finite("EKF covariance update", bound));
        }
        *mean = updated;
        Ok(vt)
    }

    /// Full columns `j..j+K` of `P` over rows `0..n`, gathered from the lower triangle: rows
    /// at or below the diagonal are contiguous in the columns themselves, rows above it are
    /// rows `j..j+K` of the earlier columns (strided, one access per earlier column).
    fn full_columns<const K: usize>(&self, j: usize, n: usize) -> [Vec<f64>; K] {
        let cap = self.cov.nrows();
        let data = self.cov.as_slice();
        std::array::from_fn(|b| {
            let col = j + b;
            let mut out = Vec::with_capacity(n);
            out.extend((0..col).map(|r| data[col + r * cap]));
            out.extend_from_slice(&data[col + col * cap..n + col * cap]);
            out
        })
    }
}

impl Estimator for EkfSlam {
    fn name(&self) -> &'static str {
        "ekf"
    }

    fn is_tentative(&self, id: LandmarkId) -> bool {
        EkfSlam::is_tentative(self, id)
    }

    /// `μ_x ← g(μ_x, u)`, `P_rr ← G P_rr Gᵀ + R`, `P_rm ← G P_rm`, `P_mr ← P_rmᵀ`; O(N).
    fn predict(&mut self, control: &VelocityControl, dt_s: f64) -> Result<(), SlamError> {
        let motion = &self.config.motion;
        motion.check_input(control, dt_s)?;
        let pose = self.pose();
        let predicted = motion.predict(&pose, control, dt_s);
        let g = motion.jacobian_state(&pose, control, dt_s);
        let r = motion.process_covariance(&pose, control, dt_s);
        let p_rr = g * self.block::<3, 3>(0, 0) * g.transpose() + r;
        let p_rr = 0.5 * (p_rr + p_rr.transpose());
        if !predicted.is_finite() {
            return Err(non_finite("predicted pose", predicted.x + predicted.y + predicted.theta));
        }
        if let Some(&v) = p_rr.iter().find(|v| !v.is_finite()) {
            return Err(non_finite("predicted pose covariance", v));
        }
        // P_mr Gᵀ from the three robot columns (lower triangle, contiguous), checked before it
        // is written.
        let n = self.dim;
        let cap = self.cov.nrows();
        let mut p_mr = vec![0.0; 3 * (n - POSE_DIM)];
        {
            let data = self.cov.as_slice();
            for (t, row) in (POSE_DIM..n).enumerate() {
                let p = [data[row], data[row + cap], data[row + 2 * cap]];
                for k in 0..3 {
                    p_mr[3 * t + k] = g[(k, 0)] * p[0] + g[(k, 1)] * p[1] + g[(k, 2)] * p[2];
                }
            }
        }
        if let Some(&v) = p_mr.iter().find(|v| !v.is_finite()) {
            return Err(non_finite("predicted pose-landmark covariance", v));
        }
        let data = self.cov.as_mut_slice();
        for (t, row) in (POSE_DIM..n).enumerate() {
            for k in 0..3 {
                data[row + k * cap] = p_mr[3 * t + k];
            }
        }
        self.cov.fixed_view_mut::<3, 3>(0, 0).copy_from(&p_rr);
        self.mean[0] = predicted.x;
        self.mean[1] = predicted.y;
        self.mean[2] = predicted.theta;
        Ok(())
    }

    /// One batched update with all `observations`; see the [module documentation](self).
    fn update(&mut self, observations: &[Observation]) -> Result<UpdateReport, SlamError> {
        let assoc_config = self.config.association;
        for obs in observations {
            obs.validate()?;
            if let Some(id) = obs.id
                && id >= assoc_config.first_anonymous_id
            {
                return Err(SlamError::InvalidMeasurement(format!(
                    "known landmark id {id} lies in the estimator-assigned range (>= {})",
                    assoc_config.first_anonymous_id
                )));
            }
        }
        let pose = self.pose();
        let Plan { mut report, new_landmarks, targets, next_anonymous_id } =
            self.plan(observations, &pose)?;
        let n_old = self.dim;
        let n = n_old + 2 * new_landmarks.len();
        let rows = self.linearize(observations, &pose, &targets, &new_landmarks, &mut report);

        // Stage new landmarks beyond the committed block (the state is unchanged until commit).
        self.ensure_capacity(n);
        for (k, lm) in new_landmarks.iter().enumerate() {
            self.stage_new_landmark(n_old + 2 * k, lm)?;
        }
        let mut mean = DVector::zeros(n);
        mean.rows_mut(0, n_old).copy_from(&self.mean.rows(0, n_old));
        for (k, lm) in new_landmarks.iter().enumerate() {
            mean[n_old + 2 * k] = lm.position.x;
            mean[n_old + 2 * k + 1] = lm.position.y;
        }
        let downdate = self.batched_update(rows, n, &mut mean, &mut report)?;

        // Commit.
        if let Some(vt) = downdate {
            let v = vt.transpose();
            self.lower_downdate(n, &v, &vt);
        }
        self.mean = mean;
        self.dim = n;
        self.next_anonymous_id = next_anonymous_id;
        self.tentative.tick();
        for lm in &new_landmarks {
            self.slots.insert(lm.id, self.slot_ids.len());
            self.slot_ids.push(lm.id);
            if lm.tentative {
                self.tentative.created(lm.id, assoc_config.tentative_min_sightings);
            }
        }
        for a in &report {
            match *a {
                Association::Matched(id) => {
                    self.tentative.sighted(id, assoc_config.tentative_min_sightings);
                    self.changed.insert(id);
                }
                Association::New(id) => {
                    self.changed.insert(id);
                }
                Association::Rejected => {}
            }
        }
        let expired: Vec<usize> = self
            .tentative
            .expired(assoc_config.tentative_timeout_updates)
            .iter()
            .map(|id| self.slots[id])
            .collect();
        self.remove_slots(&expired);
        Ok(UpdateReport { associations: report })
    }

    fn pose(&self) -> Pose2 {
        Pose2::new(self.mean[0], self.mean[1], self.mean[2])
    }

    fn pose_covariance(&self) -> Matrix3<f64> {
        self.block::<3, 3>(0, 0)
    }

    fn landmark_count(&self) -> usize {
        self.slot_ids.len()
    }

    fn landmark_ids(&self) -> Vec<LandmarkId> {
        self.slot_ids.clone()
    }

    fn landmark(&self, id: LandmarkId) -> Option<LandmarkEstimate> {
        let &slot = self.slots.get(&id)?;
        let i = POSE_DIM + 2 * slot;
        Some(LandmarkEstimate { id, mean: self.landmark_mean(slot), cov: self.block::<2, 2>(i, i) })
    }

    /// Landmarks observed (matched or created) or deleted since the last call, sorted. A
    /// deleted id is one for which [`Estimator::landmark`] now returns `None`. (Through the
    /// correlations every landmark mean moves a little in every update; these are the ones
    /// measured directly.)
    fn take_changed(&mut self) -> Vec<LandmarkId> {
        std::mem::take(&mut self.changed).into_iter().collect()
    }
}
