//! Data association for landmark SLAM with unknown correspondences.
//!
//! The filter-independent part of "which landmark did this detection come from?":
//!
//! - [`LandmarkGrid`]: a uniform-grid spatial hash over landmark means, so the candidate
//!   search for one observation looks at the landmarks near it instead of all N.
//! - [`associate`]: maximum-likelihood association with a Mahalanobis (χ², 2 dof) gate, an
//!   ambiguity test (on both sides: observation and landmark), a "new landmark" threshold,
//!   and within-scan exclusivity.
//! - [`prune_jointly_incompatible`]: a joint-compatibility check of a whole scan's matches
//!   against the stacked innovation covariance, removing the worst match until the scan
//!   passes a χ²_{2k} gate.
//! - [`TentativeTracker`]: the life cycle of landmarks created from anonymous detections
//!   (tentative until seen often enough, deleted if not re-observed in time).
//!
//! The filter supplies, through a closure, the innovation `ν = z − h(μ)` and its covariance
//! `S = H Σ Hᵀ + Q` for an (observation, candidate) pair, and for the joint check the stacked
//! `ν` and `S` of the chosen matches; nothing here knows how the filter stores its belief, so
//! EKF-SLAM, SEIF (with its recovered mean and local covariance) and FastSLAM (per particle)
//! can share it.
//!
//! Why both individual and joint tests: when the robot is uncertain (before a loop closure)
//! the individual gate around a precisely mapped landmark is wide, and a clutter point inside
//! it looks as good as the true detection. Such a match is individually plausible but
//! inconsistent with the other matches of the scan, which share the same pose error — the
//! joint test sees it (Neira & Tardós, "Data association in stochastic mapping using the joint
//! compatibility test", IEEE T-RA 2001; here a greedy backward elimination instead of their
//! branch and bound).
//!
//! Source: the maximum-likelihood correspondence test of EKF-SLAM with unknown
//! correspondences, Thrun, Burgard, Fox, *Probabilistic Robotics* Table 10.2 (lines 10–18:
//! Mahalanobis distance `πₖ = νₖᵀ Sₖ⁻¹ νₖ`, new-landmark threshold α) and §10.3.3 (provisional
//! landmark list, "landmark existence probability"); the tutorial in
//! `../shared/seeds/000_*.txt` lists data association as the key open problem of EKF-SLAM
//! ("If ambiguous, take best guess for landmark identity"); here an ambiguous best guess is
//! rejected instead, because a wrong EKF association cannot be undone.

use crate::error::SlamError;
use crate::estimator::LandmarkId;
use nalgebra::{Matrix2, Vector2};
use std::collections::HashMap;

/// Thresholds of the association and of the tentative-landmark life cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AssociationConfig {
    /// Validation gate on the squared Mahalanobis distance `νᵀ S⁻¹ ν` (χ², 2 dof): only
    /// candidates at or below it can be matched. Default 9.21 (99 %).
    pub gate_chi2: f64,
    /// An observation starts a new landmark only if its squared Mahalanobis distance to
    /// *every* landmark exceeds this (χ², 2 dof). Between `gate_chi2` and this value the
    /// observation is rejected: too far to match, too close to be something new.
    /// Default 25 (p ≈ 4·10⁻⁶ for a true match to lie beyond it).
    pub new_landmark_chi2: f64,
    /// The best candidate is accepted only if its likelihood `N(ν; 0, S)` is at least this
    /// many times that of every other candidate within `new_landmark_chi2`; otherwise the
    /// observation is rejected as ambiguous. Must be ≥ 1. Default 10.
    pub ambiguity_ratio: f64,
    /// A landmark created from an anonymous detection is tentative until it has been seen
    /// this many times, its creating sighting included. Default 3. (1 = never tentative.)
    pub tentative_min_sightings: u32,
    /// A tentative landmark is deleted when this many updates have passed since its last
    /// sighting. Default 20.
    pub tentative_timeout_updates: u32,
    /// Side of a spatial-hash cell \[m\]. Default 5 m.
    pub grid_cell_m: f64,
    /// Added to the Euclidean candidate-search radius \[m\], to cover the difference between
    /// the map-frame bound used for pruning and the measurement-space Mahalanobis distance
    /// (nonlinearity). Default 1 m.
    pub search_slack_m: f64,
    /// Estimator-assigned (anonymous) landmark ids start here and count up; known ids must
    /// lie below it so that the two id spaces never collide. Default 2³¹.
    pub first_anonymous_id: LandmarkId,
    /// Confidence of the joint-compatibility gate: the stacked innovation of a scan's k
    /// matches must satisfy `νᵀ S⁻¹ ν ≤ χ²_{2k}(p)`. 1 disables the joint test.
    /// Default 0.99.
    pub joint_gate_probability: f64,
    /// Validation gate for *known-id* re-observations: one whose innovation has a Mahalanobis
    /// distance² above this (against its own `S = H P Hᵀ + Q`) is rejected as an outlier —
    /// a misread barcode that names a valid landmark. Default `−2 ln(10⁻⁶)` ≈ 27.6, the χ²₂
    /// quantile at probability 1 − 10⁻⁶: a correct, consistent measurement is dropped once in
    /// a million. `f64::INFINITY` trusts every known id.
    pub known_id_gate_chi2: f64,
}

impl Default for AssociationConfig {
    fn default() -> Self {
        Self {
            gate_chi2: 9.21,
            new_landmark_chi2: 25.0,
            ambiguity_ratio: 10.0,
            tentative_min_sightings: 3,
            tentative_timeout_updates: 20,
            grid_cell_m: 5.0,
            search_slack_m: 1.0,
            first_anonymous_id: 1 << 31,
            joint_gate_probability: 0.99,
            known_id_gate_chi2: -2.0 * 1e-6f64.ln(),
        }
    }
}

impl AssociationConfig {
    /// Checks ranges: positive finite thresholds, `new_landmark_chi2 ≥ gate_chi2`,
    /// `ambiguity_ratio ≥ 1`, `tentative_min_sightings ≥ 1`, positive cell size.
    pub fn validate(&self) -> Result<(), SlamError> {
        let bad = |name: &'static str, reason: String| Err(SlamError::InvalidParameter { name, reason });
        if !(self.gate_chi2.is_finite() && self.gate_chi2 > 0.0) {
            return bad("gate_chi2", format!("{} must be finite and > 0", self.gate_chi2));
        }
        if !(self.new_landmark_chi2.is_finite() && self.new_landmark_chi2 >= self.gate_chi2) {
            return bad(
                "new_landmark_chi2",
                format!("{} must be finite and >= gate_chi2", self.new_landmark_chi2),
            );
        }
        if !(self.ambiguity_ratio.is_finite() && self.ambiguity_ratio >= 1.0) {
            return bad("ambiguity_ratio", format!("{} must be finite and >= 1", self.ambiguity_ratio));
        }
        if self.known_id_gate_chi2.is_nan() || self.known_id_gate_chi2 <= 0.0 {
            return bad(
                "known_id_gate_chi2",
                format!("{} must be > 0 (∞ disables)", self.known_id_gate_chi2),
            );
        }
        if self.tentative_min_sightings == 0 {
            return bad("tentative_min_sightings", "must be >= 1".into());
        }
        if !(self.grid_cell_m.is_finite() && self.grid_cell_m > 0.0) {
            return bad("grid_cell_m", format!("{} must be finite and > 0", self.grid_cell_m));
        }
        if !(self.search_slack_m.is_finite() && self.search_slack_m >= 0.0) {
            return bad("search_slack_m", format!("{} must be finite and >= 0", self.search_slack_m));
        }
        if !(self.joint_gate_probability > 0.0 && self.joint_gate_probability <= 1.0) {
            return bad(
                "joint_gate_probability",
                format!("{} must be in (0, 1]", self.joint_gate_probability),
            );
        }
        Ok(())
    }
}

/// Innovation of one observation with respect to one candidate landmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation {
    /// `ν = z − h(μ)` with the bearing wrapped, `[m, rad]`.
    pub nu: Vector2<f64>,
    /// Its covariance `S = H Σ Hᵀ + Q` (marginal over the robot pose and this landmark).
    pub cov: Matrix2<f64>,
}

impl Innovation {
    /// Squared Mahalanobis distance `νᵀ S⁻¹ ν` and `ln det S`, or `None` if `S` is not
    /// symmetric positive definite.
    pub fn mahalanobis_and_log_det(&self) -> Option<(f64, f64)> {
        let chol = self.cov.cholesky()?;
        let l = chol.l();
        let det = l[(0, 0)] * l[(1, 1)];
        let d2 = self.nu.dot(&chol.solve(&self.nu));
        (d2.is_finite() && det > 0.0).then(|| (d2, 2.0 * det.ln()))
    }
}

/// Where to look for one anonymous observation's landmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationQuery {
    /// The landmark position implied by the observation from the pose mean, `g(μ_x, z)`,
    /// in the map frame \[m\].
    pub point_in_map: Vector2<f64>,
    /// Covariance of that point from the sensor noise alone, `G_z Q G_zᵀ` \[m²\]. Two
    /// observations of one scan share the robot pose, so this is what separates them.
    pub sensor_cov_in_map: Matrix2<f64>,
    /// Landmarks whose mean lies farther than this from `point_in_map` are not considered
    /// \[m\]. The caller must choose it so that no landmark within `new_landmark_chi2` is cut
    /// off (see `EkfSlam` for a bound from the covariances).
    pub search_radius_m: f64,
}

/// Why an observation was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RejectReason {
    /// Another candidate was almost as likely as the best one, or another observation of the
    /// scan was almost as likely to come from the chosen landmark (`ambiguity_ratio`).
    Ambiguous,
    /// Outside every gate, but within `new_landmark_chi2` of some landmark.
    BetweenGates,
    /// Its best landmark was taken by a closer observation of the same scan (or by an
    /// observation with a known id).
    Conflict,
    /// It would start a new landmark indistinguishable from one started by an earlier
    /// observation of the same scan.
    DuplicateInScan,
    /// Individually plausible, but inconsistent with the other matches of the scan
    /// ([`prune_jointly_incompatible`]).
    JointlyIncompatible,
}

/// The association decision for one observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// Use it to update `landmark`.
    Matched {
        /// The landmark.
        landmark: LandmarkId,
        /// Its squared Mahalanobis distance `νᵀ S⁻¹ ν`.
        mahalanobis_sq: f64,
    },
    /// Start a new landmark from it.
    New,
    /// Do not use it.
    Rejected(RejectReason),
}

/// One landmark in a grid cell: its id and position \[m\].
type GridEntry = (LandmarkId, Vector2<f64>);

/// A uniform-grid spatial hash over landmark positions, for Euclidean candidate pruning.
///
/// Landmark means move with every update, so filters usually [`Self::clear`] and refill it
/// before associating (O(N), negligible next to an O(N²) EKF update).
#[derive(Debug, Clone)]
pub struct LandmarkGrid {
    cell_m: f64,
    cells: HashMap<(i64, i64), Vec<GridEntry>>,
    len: usize,
}

impl LandmarkGrid {
    /// An empty grid with square cells of side `cell_m` \[m\].
    pub fn new(cell_m: f64) -> Result<Self, SlamError> {
        if !(cell_m.is_finite() && cell_m > 0.0) {
            return Err(SlamError::InvalidParameter {
                name: "grid_cell_m",
                reason: format!("{cell_m} must be finite and > 0"),
            });
        }
        Ok(Self { cell_m, cells: HashMap::new(), len: 0 })
    }

    fn cell_of(&self, p: &Vector2<f64>) -> (i64, i64) {
        // `as` saturates, so even absurd coordinates give a valid (if crowded) cell.
        ((p.x / self.cell_m).floor() as i64, (p.y / self.cell_m).floor() as i64)
    }

    /// Removes every entry, keeping allocations.
    pub fn clear(&mut self) {
        for v in self.cells.values_mut() {
            v.clear();
        }
        self.len = 0;
    }

    /// Adds a landmark at `position_m` (map frame). Non-finite positions are ignored.
    pub fn insert(&mut self, id: LandmarkId, position_m: Vector2<f64>) {
        if !(position_m.x.is_finite() && position_m.y.is_finite()) {
            return;
        }
        let cell = self.cell_of(&position_m);
        self.cells.entry(cell).or_default().push((id, position_m));
        self.len += 1;
    }

    /// Number of landmarks in the grid.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when the grid holds no landmark.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Appends to `out` every landmark whose position is within `radius_m` of `center_m`
    /// (Euclidean, inclusive), in a deterministic order.
    pub fn within(&self, center_m: &Vector2<f64>, radius_m: f64, out: &mut Vec<LandmarkId>) {
        // NaN radius: nothing.
        if self.len == 0 || radius_m.is_nan() || radius_m < 0.0 {
            return;
        }
        let r2 = radius_m * radius_m;
        let mut push_cell = |entries: &Vec<GridEntry>| {
            out.extend(
                entries.iter().filter(|(_, p)| (p - center_m).norm_squared() <= r2).map(|(id, _)| *id),
            );
        };
        let (x0, y0) = self.cell_of(&(center_m - Vector2::repeat(radius_m)));
        let (x1, y1) = self.cell_of(&(center_m + Vector2::repeat(radius_m)));
        let span = (x1.saturating_sub(x0).saturating_add(1) as f64)
            * (y1.saturating_sub(y0).saturating_add(1) as f64);
        if span > self.cells.len() as f64 {
            // A huge radius (very uncertain robot): visiting every occupied cell is cheaper than
            // the bounding box. Sort the keys so the output order does not depend on hashing.
            let mut keys: Vec<_> = self.cells.keys().copied().collect();
            keys.sort_unstable();
            for key in keys {
                push_cell(&self.cells[&key]);
            }
        } else {
            for cx in x0..=x1 {
                for cy in y0..=y1 {
                    if let Some(entries) = self.cells.get(&(cx, cy)) {
                        push_cell(entries);
                    }
                }
            }
        }
    }
}

/// Associates the anonymous observations of one scan with landmarks.
///
/// For observation `i`, the candidates are the landmarks of `grid` within
/// `queries[i].search_radius_m` of `queries[i].point_in_map`; `innovation(i, id)` returns its
/// innovation against candidate `id` (or `None` to skip the pair, e.g. a landmark on top of the
/// robot). With `d² = νᵀ S⁻¹ ν` and likelihood `N(ν; 0, S)`:
///
/// 1. no candidate with `d² ≤ new_landmark_chi2` → [`Decision::New`];
/// 2. else no candidate with `d² ≤ gate_chi2` → rejected ([`RejectReason::BetweenGates`]);
/// 3. else the most likely gated candidate wins, unless another candidate with
///    `d² ≤ new_landmark_chi2` has a likelihood within `ambiguity_ratio` of it
///    ([`RejectReason::Ambiguous`]);
/// 4. landmark side: for a match to landmark L, consider the other observations of the scan
///    for which L is within `new_landmark_chi2`. If one is within `ambiguity_ratio` as likely
///    to come from L, two detections compete for one landmark (typically the true one and
///    clutter) and the match is rejected ([`RejectReason::Ambiguous`]); if one is more than
///    `ambiguity_ratio` times more likely, it is rejected ([`RejectReason::Conflict`]);
/// 5. exclusivity: a landmark receives at most one observation per scan, and none if it is in
///    `claimed` (landmarks already observed with a known id in this scan). Winners are assigned
///    greedily by increasing `d²`; a loser is rejected ([`RejectReason::Conflict`]) — it lies
///    within the gate of a landmark, so by rule 1 it cannot start a new one;
/// 6. two observations of one scan that would both start a new landmark are compared with
///    `Δpᵀ (Σᵢ + Σⱼ)⁻¹ Δp` on their implied points and sensor covariances; if that is
///    `≤ new_landmark_chi2`, the later one is rejected ([`RejectReason::DuplicateInScan`]).
///
/// These are individual-compatibility tests: the correlation of two innovations through the
/// shared pose is ignored. Follow with [`prune_jointly_incompatible`] on the matches.
pub fn associate(
    config: &AssociationConfig,
    grid: &LandmarkGrid,
    queries: &[ObservationQuery],
    claimed: &[LandmarkId],
    mut innovation: impl FnMut(usize, LandmarkId) -> Option<Innovation>,
) -> Vec<Decision> {
    let ln_ratio = config.ambiguity_ratio.ln();
    let mut decisions = Vec::with_capacity(queries.len());
    let mut candidates = Vec::new();
    // Per observation: (id, d², log-likelihood up to a constant) of its plausible candidates.
    let mut plausible_of: Vec<Vec<(LandmarkId, f64, f64)>> = Vec::with_capacity(queries.len());
    for (i, query) in queries.iter().enumerate() {
        candidates.clear();
        grid.within(&query.point_in_map, query.search_radius_m, &mut candidates);
        let mut plausible: Vec<(LandmarkId, f64, f64)> = Vec::new();
        for &id in &candidates {
            let Some((d2, log_det)) = innovation(i, id).and_then(|inn| inn.mahalanobis_and_log_det()) else {
                continue;
            };
            if d2 <= config.new_landmark_chi2 {
                plausible.push((id, d2, -0.5 * (d2 + log_det)));
            }
        }
        let best = plausible
            .iter()
            .enumerate()
            .filter(|(_, c)| c.1 <= config.gate_chi2)
            .max_by(|a, b| a.1.2.total_cmp(&b.1.2).then(b.1.0.cmp(&a.1.0)));
        let decision = match best {
            None if plausible.is_empty() => Decision::New,
            None => Decision::Rejected(RejectReason::BetweenGates),
            Some((k, &(id, d2, log_l))) => {
                let ambiguous = plausible.iter().enumerate().any(|(j, c)| j != k && c.2 >= log_l - ln_ratio);
                if ambiguous {
                    Decision::Rejected(RejectReason::Ambiguous)
                } else {
                    Decision::Matched { landmark: id, mahalanobis_sq: d2 }
                }
            }
        };
        decisions.push(decision);
        plausible_of.push(plausible);
    }

    // Landmark side: is another observation as likely (contested) or much more likely
    // (beaten) to come from the chosen landmark?
    let original = decisions.clone();
    for (i, decision) in decisions.iter_mut().enumerate() {
        let Decision::Matched { landmark, .. } = original[i] else { continue };
        let log_l = plausible_of[i].iter().find(|c| c.0 == landmark).map_or(f64::NEG_INFINITY, |c| c.2);
        let (mut contested, mut beaten) = (false, false);
        for c in plausible_of
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .flat_map(|(_, p)| p)
            .filter(|c| c.0 == landmark)
        {
            if c.2 > log_l + ln_ratio {
                beaten = true;
            } else if c.2 >= log_l - ln_ratio {
                contested = true;
            }
        }
        if beaten {
            *decision = Decision::Rejected(RejectReason::Conflict);
        } else if contested {
            *decision = Decision::Rejected(RejectReason::Ambiguous);
        }
    }

    // Exclusivity, greedy by increasing Mahalanobis distance (ties: input order).
    let mut order: Vec<usize> =
        (0..decisions.len()).filter(|&i| matches!(decisions[i], Decision::Matched { .. })).collect();
    let d2_of = |d: &Decision| {
        if let Decision::Matched { mahalanobis_sq, .. } = d { *mahalanobis_sq } else { f64::INFINITY }
    };
    order.sort_by(|&a, &b| d2_of(&decisions[a]).total_cmp(&d2_of(&decisions[b])).then(a.cmp(&b)));
    let mut taken: Vec<LandmarkId> = claimed.to_vec();
    for i in order {
        if let Decision::Matched { landmark, .. } = decisions[i] {
            if taken.contains(&landmark) {
                decisions[i] = Decision::Rejected(RejectReason::Conflict);
            } else {
                taken.push(landmark);
            }
        }
    }

    // Two new landmarks from one scan must be distinguishable from each other.
    let mut accepted_new: Vec<usize> = Vec::new();
    for i in 0..decisions.len() {
        if decisions[i] != Decision::New {
            continue;
        }
        let duplicate = accepted_new.iter().any(|&j| {
            let dp = queries[i].point_in_map - queries[j].point_in_map;
            let cov = queries[i].sensor_cov_in_map + queries[j].sensor_cov_in_map;
            // A singular sum (zero sensor noise) means the points are exact: only equal is close.
            cov.cholesky()
                .map_or(dp.norm_squared() == 0.0, |c| dp.dot(&c.solve(&dp)) <= config.new_landmark_chi2)
        });
        if duplicate {
            decisions[i] = Decision::Rejected(RejectReason::DuplicateInScan);
        } else {
            accepted_new.push(i);
        }
    }
    decisions
}

/// Joint-compatibility pruning of one scan's matches.
///
/// `nu` (2k) and `s` (2k × 2k) are the stacked innovation and its full covariance
/// `S = H Σ Hᵀ + Q` of k matches, match `r` in rows `2r, 2r+1` (the off-diagonal blocks carry
/// the correlation through the shared pose). While the joint normalized innovation squared
/// `νᵀ S⁻¹ ν` of the kept matches exceeds `χ²_{2k'}(probability)`, the removable match
/// whose removal lowers it most is dropped. Matches with `removable[r] == false` (known
/// correspondences) are kept but count in the test. Returns the dropped indices, in order of
/// removal. With `probability ≥ 1`, or if `S` is not positive definite, nothing is dropped
/// (the filter's own factorization then reports the error).
pub fn prune_jointly_incompatible(
    s: &nalgebra::DMatrix<f64>,
    nu: &nalgebra::DVector<f64>,
    removable: &[bool],
    probability: f64,
) -> Vec<usize> {
    let k = removable.len();
    assert!(
        s.nrows() == 2 * k && s.ncols() == 2 * k && nu.len() == 2 * k,
        "prune_jointly_incompatible: sizes"
    );
    let mut dropped = Vec::new();
    if probability >= 1.0 || k == 0 {
        return dropped;
    }
    let nis_of = |kept: &[usize]| -> Option<f64> {
        let idx: Vec<usize> = kept.iter().flat_map(|&r| [2 * r, 2 * r + 1]).collect();
        let sub = nalgebra::DMatrix::from_fn(idx.len(), idx.len(), |a, b| s[(idx[a], idx[b])]);
        let v = nalgebra::DVector::from_iterator(idx.len(), idx.iter().map(|&a| nu[a]));
        let chol = sub.cholesky()?;
        Some(v.dot(&chol.solve(&v)))
    };
    let mut kept: Vec<usize> = (0..k).collect();
    loop {
        let Some(nis) = nis_of(&kept) else { return dropped };
        if kept.is_empty() || nis <= chi2_quantile(probability, 2.0 * kept.len() as f64) {
            return dropped;
        }
        let best = kept
            .iter()
            .enumerate()
            .filter(|&(_, &r)| removable[r])
            .filter_map(|(pos, _)| {
                let without: Vec<usize> =
                    kept.iter().enumerate().filter(|&(q, _)| q != pos).map(|(_, &r)| r).collect();
                let nis = if without.is_empty() { 0.0 } else { nis_of(&without)? };
                Some((pos, nis))
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let Some((pos, _)) = best else { return dropped };
        dropped.push(kept.remove(pos));
    }
}

/// `ln Γ(x)` for `x > 0` (Lanczos approximation, g = 7, 9 terms; relative error ~1e-15).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    let x = x - 1.0;
    let t = x + 7.5;
    let a = C.iter().enumerate().skip(1).fold(C[0], |a, (i, c)| a + c / (x + i as f64));
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// CDF of the χ² distribution: the regularized lower incomplete gamma `P(dof/2, x/2)`,
/// by its series below `a + 1` and Lentz's continued fraction above (Numerical Recipes §6.2).
pub fn chi2_cdf(x: f64, dof: f64) -> f64 {
    let (a, x) = (0.5 * dof, 0.5 * x);
    if x <= 0.0 {
        return 0.0;
    }
    let ln_front = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        let (mut sum, mut term, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..10_000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum * ln_front.exp()).min(1.0)
    } else {
        let tiny = 1e-300;
        let (mut b, mut c) = (x + 1.0 - a, 1.0 / tiny);
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..10_000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            d = if d.abs() < tiny { tiny } else { d };
            c = b + an / c;
            c = if c.abs() < tiny { tiny } else { c };
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < 1e-16 {
                break;
            }
        }
        (1.0 - ln_front.exp() * h).max(0.0)
    }
}

/// Quantile of the χ² distribution with `dof > 0` degrees of freedom, for `0 < p < 1`
/// (bisection on [`chi2_cdf`] to ~1e-12 relative).
pub fn chi2_quantile(p: f64, dof: f64) -> f64 {
    assert!(p > 0.0 && p < 1.0 && dof > 0.0, "chi2_quantile({p}, {dof})");
    let (mut lo, mut hi) = (0.0, dof.max(1.0));
    while chi2_cdf(hi, dof) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi2_cdf(mid, dof) < p {
            lo = mid
        } else {
            hi = mid
        }
        if hi - lo <= 1e-12 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

/// Life cycle of landmarks created from anonymous detections.
///
/// A tentative landmark is confirmed once it has `tentative_min_sightings` sightings (its
/// creating one included); it expires when `tentative_timeout_updates` updates have passed
/// since its last sighting. Confirmed and known-id landmarks are not tracked here. The
/// owner calls [`Self::tick`] once per measurement update, before reporting sightings.
#[derive(Debug, Clone, Default)]
pub struct TentativeTracker {
    /// id → (sightings so far, update index of the last sighting).
    tracks: HashMap<LandmarkId, (u32, u64)>,
    now: u64,
}

impl TentativeTracker {
    /// An empty tracker.
    pub fn new() -> Self {
        Self::default()
    }

    /// Advances the update counter; call once at the start of every measurement update.
    pub fn tick(&mut self) {
        self.now += 1;
    }

    /// Registers a landmark created now from one sighting. With `min_sightings ≤ 1` it is
    /// confirmed at once and not tracked.
    pub fn created(&mut self, id: LandmarkId, min_sightings: u32) {
        if min_sightings > 1 {
            self.tracks.insert(id, (1, self.now));
        }
    }

    /// Records a sighting of `id`; returns true if this confirmed a tentative landmark.
    pub fn sighted(&mut self, id: LandmarkId, min_sightings: u32) -> bool {
        let Some(track) = self.tracks.get_mut(&id) else { return false };
        track.0 += 1;
        track.1 = self.now;
        if track.0 >= min_sightings {
            self.tracks.remove(&id);
            true
        } else {
            false
        }
    }

    /// Whether `id` is tracked as tentative.
    pub fn is_tentative(&self, id: LandmarkId) -> bool {
        self.tracks.contains_key(&id)
    }

    /// Number of tentative landmarks.
    pub fn len(&self) -> usize {
        self.tracks.len()
    }

    /// True when no landmark is tentative.
    pub fn is_empty(&self) -> bool {
        self.tracks.is_empty()
    }

    /// Tentative landmarks whose last sighting is at least `timeout_updates` updates ago,
    /// sorted. They stay tracked until [`Self::forget`] is called.
    pub fn expired(&self, timeout_updates: u32) -> Vec<LandmarkId> {
        let mut ids: Vec<_> = self
            .tracks
            .iter()
            .filter(|(_, (_, last))| self.now.saturating_sub(*last) >= u64::from(timeout_updates))
            .map(|(id, _)| *id)
            .collect();
        ids.sort_unstable();
        ids
    }

    /// Stops tracking `id` (deleted, or confirmed by other means).
    pub fn forget(&mut self, id: LandmarkId) {
        self.tracks.remove(&id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn query(x: f64, y: f64, radius: f64) -> ObservationQuery {
        ObservationQuery {
            point_in_map: Vector2::new(x, y),
            sensor_cov_in_map: Matrix2::identity() * 0.01,
            search_radius_m: radius,
        }
    }

    /// Position-space innovation with isotropic covariance `var`: enough to exercise the
    /// decision logic without a filter.
    fn positional(
        landmarks: &[(LandmarkId, Vector2<f64>, f64)],
        queries: &[ObservationQuery],
    ) -> impl FnMut(usize, LandmarkId) -> Option<Innovation> {
        move |i, id| {
            let (_, m, var) = landmarks.iter().find(|l| l.0 == id)?;
            Some(Innovation { nu: queries[i].point_in_map - m, cov: Matrix2::identity() * *var })
        }
    }

    fn grid_of(landmarks: &[(LandmarkId, Vector2<f64>, f64)]) -> LandmarkGrid {
        let mut grid = LandmarkGrid::new(2.0).unwrap();
        for (id, m, _) in landmarks {
            grid.insert(*id, *m);
        }
        grid
    }

    #[test]
    fn grid_query_equals_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let points: Vec<Vector2<f64>> = (0..500)
            .map(|_| Vector2::new(rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0)))
            .collect();
        let mut grid = LandmarkGrid::new(3.0).unwrap();
        for (i, p) in points.iter().enumerate() {
            grid.insert(i as LandmarkId, *p);
        }
        assert_eq!(grid.len(), 500);
        for radius in [0.0, 0.5, 2.9, 3.0, 7.5, 40.0, 500.0] {
            for _ in 0..50 {
                let c = Vector2::new(rng.random_range(-60.0..60.0), rng.random_range(-60.0..60.0));
                let mut got = Vec::new();
                grid.within(&c, radius, &mut got);
                got.sort_unstable();
                let want: Vec<LandmarkId> = points
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| (*p - c).norm() <= radius)
                    .map(|(i, _)| i as LandmarkId)
                    .collect();
                assert_eq!(got, want, "radius {radius} center {c}");
            }
        }
        grid.clear();
        assert!(grid.is_empty());
        let mut got = Vec::new();
        grid.within(&Vector2::zeros(), 100.0, &mut got);
        assert!(got.is_empty());
    }

    #[test]
    fn matches_new_and_between_gates() {
        let config = AssociationConfig::default();
        let landmarks = [(1, Vector2::new(0.0, 0.0), 0.01), (2, Vector2::new(10.0, 0.0), 0.01)];
        // d² = 0.2²/0.01 = 4 → match; d² = 0.4²/0.01 = 16 → between gates; far → new.
        let queries = [query(0.2, 0.0, 5.0), query(10.0, 0.4, 5.0), query(5.0, 5.0, 5.0)];
        let decisions =
            associate(&config, &grid_of(&landmarks), &queries, &[], positional(&landmarks, &queries));
        assert!(
            matches!(decisions[0], Decision::Matched { landmark: 1, mahalanobis_sq } if (mahalanobis_sq - 4.0).abs() < 1e-9)
        );
        assert_eq!(decisions[1], Decision::Rejected(RejectReason::BetweenGates));
        assert_eq!(decisions[2], Decision::New);
    }

    #[test]
    fn ambiguous_candidates_are_rejected() {
        let config = AssociationConfig::default();
        // Two landmarks 0.3 m apart; an observation midway is equally likely from both.
        let landmarks = [(1, Vector2::new(0.0, 0.0), 0.01), (2, Vector2::new(0.3, 0.0), 0.01)];
        let queries = [query(0.15, 0.0, 5.0)];
        let decisions =
            associate(&config, &grid_of(&landmarks), &queries, &[], positional(&landmarks, &queries));
        assert_eq!(decisions[0], Decision::Rejected(RejectReason::Ambiguous));
        // d²₁ = 0.25, d²₂ = 12.25: likelihood ratio e^6 > 10 → unambiguous.
        let queries = [query(-0.05, 0.0, 5.0)];
        let decisions =
            associate(&config, &grid_of(&landmarks), &queries, &[], positional(&landmarks, &queries));
        assert!(matches!(decisions[0], Decision::Matched { landmark: 1, .. }));
    }

    #[test]
    fn one_landmark_per_scan() {
        let config = AssociationConfig::default();
        let landmarks = [(1, Vector2::new(0.0, 0.0), 0.01)];
        // d² = 6.25 and 0.0025: the second is e^3.1 ≈ 22 times more likely → it wins.
        let queries = [query(0.25, 0.0, 5.0), query(0.0, 0.005, 5.0)];
        let decisions =
            associate(&config, &grid_of(&landmarks), &queries, &[], positional(&landmarks, &queries));
        assert_eq!(decisions[0], Decision::Rejected(RejectReason::Conflict));
        assert!(matches!(decisions[1], Decision::Matched { landmark: 1, .. }));
        // d² = 1 and 0.25: a likelihood ratio of 1.45 — contested, neither is used.
        let queries = [query(0.1, 0.0, 5.0), query(0.0, 0.05, 5.0)];
        let decisions =
            associate(&config, &grid_of(&landmarks), &queries, &[], positional(&landmarks, &queries));
        assert_eq!(decisions, vec![Decision::Rejected(RejectReason::Ambiguous); 2]);
        // A landmark claimed by a known-id observation is not available at all.
        let queries = [query(0.0, 0.005, 5.0)];
        let decisions =
            associate(&config, &grid_of(&landmarks), &queries, &[1], positional(&landmarks, &queries));
        assert_eq!(decisions, vec![Decision::Rejected(RejectReason::Conflict)]);
    }

    #[test]
    fn joint_test_drops_the_match_inconsistent_with_the_rest() {
        // Three matches sharing a common pose error: innovations 1 and 2 agree on a shift of
        // +0.5 along x; innovation 3 claims −0.5. Each is individually plausible (d² ≈ 1.4
        // with S = shared 0.16 + own 0.02 per axis), together they are not.
        let shared = 0.16;
        let own = 0.02;
        let s = nalgebra::DMatrix::from_fn(6, 6, |a, b| {
            let same_axis = a % 2 == b % 2;
            (if same_axis { shared } else { 0.0 }) + if a == b { own } else { 0.0 }
        });
        let nu = nalgebra::DVector::from_vec(vec![0.5, 0.0, 0.52, 0.0, -0.5, 0.0]);
        assert_eq!(prune_jointly_incompatible(&s, &nu, &[true; 3], 0.99), vec![2]);
        // The known-correspondence match 2 is not removable: then one of the others goes.
        let dropped = prune_jointly_incompatible(&s, &nu, &[true, true, false], 0.99);
        assert!(!dropped.is_empty() && !dropped.contains(&2));
        // Consistent innovations pass untouched; probability 1 disables the test.
        let consistent = nalgebra::DVector::from_vec(vec![0.5, 0.0, 0.52, 0.0, 0.45, 0.0]);
        assert!(prune_jointly_incompatible(&s, &consistent, &[true; 3], 0.99).is_empty());
        assert!(prune_jointly_incompatible(&s, &nu, &[true; 3], 1.0).is_empty());
    }

    #[test]
    fn chi2_quantiles_match_tables() {
        // Critical values from standard χ² tables.
        for (p, dof, want) in [
            (0.99, 2.0, 9.2103),
            (0.975, 3.0, 9.3484),
            (0.025, 3.0, 0.2158),
            (0.95, 10.0, 18.307),
            (0.05, 100.0, 77.929),
            (0.99, 26.0, 45.642),
        ] {
            let got = chi2_quantile(p, dof);
            assert!((got - want).abs() < 1e-3 * want, "χ²({dof}) quantile {p}: {got} vs {want}");
        }
        assert!((chi2_cdf(9.2103, 2.0) - 0.99).abs() < 1e-5);
    }

    #[test]
    fn observation_beaten_for_its_landmark_is_rejected() {
        let config = AssociationConfig::default();
        // j sits between landmarks 1 and 2 (ambiguous, unused), but it is still much more
        // likely than i to be landmark 1's detection: i (d² 7.84 to landmark 1, landmark 2
        // implausible) must not take landmark 1 just because j was dropped.
        let landmarks = [(1, Vector2::new(0.0, 0.0), 0.01), (2, Vector2::new(0.3, 0.0), 0.01)];
        let queries = [query(0.15, 0.0, 5.0), query(-0.28, 0.0, 5.0)];
        let decisions =
            associate(&config, &grid_of(&landmarks), &queries, &[], positional(&landmarks, &queries));
        assert_eq!(
            decisions,
            vec![Decision::Rejected(RejectReason::Ambiguous), Decision::Rejected(RejectReason::Conflict)]
        );
    }

    #[test]
    fn two_new_landmarks_of_one_scan_must_be_distinct() {
        let config = AssociationConfig::default();
        let queries = [query(5.0, 5.0, 5.0), query(5.1, 5.0, 5.0), query(9.0, 5.0, 5.0)];
        let decisions = associate(&config, &grid_of(&[]), &queries, &[], |_, _| None);
        assert_eq!(
            decisions,
            vec![Decision::New, Decision::Rejected(RejectReason::DuplicateInScan), Decision::New]
        );
    }

    #[test]
    fn search_radius_prunes_candidates() {
        let config = AssociationConfig::default();
        let landmarks = [(1, Vector2::new(0.0, 0.0), 100.0)];
        let near = [query(3.0, 0.0, 5.0)];
        let d = associate(&config, &grid_of(&landmarks), &near, &[], positional(&landmarks, &near));
        assert!(matches!(d[0], Decision::Matched { landmark: 1, .. }));
        // Same pair, but the caller says nothing beyond 2 m can be relevant.
        let pruned = [query(3.0, 0.0, 2.0)];
        let mut calls = 0;
        let d = associate(&config, &grid_of(&landmarks), &pruned, &[], |_, _| {
            calls += 1;
            None
        });
        assert_eq!(d[0], Decision::New);
        assert_eq!(calls, 0);
    }

    #[test]
    fn tentative_life_cycle() {
        let mut t = TentativeTracker::new();
        t.tick();
        t.created(7, 3);
        t.created(8, 3);
        t.created(9, 1);
        assert!(t.is_tentative(7) && t.is_tentative(8) && !t.is_tentative(9));
        t.tick();
        assert!(!t.sighted(7, 3));
        t.tick();
        assert!(t.sighted(7, 3));
        assert!(!t.is_tentative(7));
        // 8 was last seen at update 1; at update 3 two updates have passed.
        assert!(t.expired(3).is_empty());
        assert_eq!(t.expired(2), vec![8]);
        t.forget(8);
        assert!(t.is_empty());
    }

    #[test]
    fn config_validation() {
        assert!(AssociationConfig::default().validate().is_ok());
        let bad = [
            AssociationConfig { gate_chi2: -1.0, ..Default::default() },
            AssociationConfig { new_landmark_chi2: 5.0, ..Default::default() },
            AssociationConfig { ambiguity_ratio: 0.5, ..Default::default() },
            AssociationConfig { tentative_min_sightings: 0, ..Default::default() },
            AssociationConfig { grid_cell_m: f64::NAN, ..Default::default() },
        ];
        for c in bad {
            assert!(c.validate().is_err(), "{c:?}");
        }
    }
}
