//! Landmark-map alignment without shared ids: find `a_from_b` from two robots' landmark
//! estimates, or refuse.
//!
//! Robot-local ids never match across robots, so correspondences come from geometry alone.
//! The distance between two landmarks does not depend on the frame, which makes it the
//! invariant to index (geometric hashing: Lamdan & Wolfson, "Geometric hashing: a general and
//! efficient model-based recognition scheme", ICCV 1988; here with pairs as the basis).
//!
//! # Steps of [`align_landmarks`]
//! 1. **Distance index.** Every pair `(i, k)` of A with `dᵢₖ ≥` [`min_seed_pair_distance_m`]
//!    (shorter pairs fix the rotation too poorly), sorted by distance, with the variance of
//!    its distance `σ²ᵢₖ = uᵀ(Σᵢ + Σₖ)u` (`u` the unit direction: first-order propagation).
//! 2. **Hypotheses.** For each pair `(j, l)` of B (all, or [`max_seed_pairs`] drawn with the
//!    caller's RNG), every A pair with `(dᵢₖ − dⱼₗ)² ≤ k²(σ²ᵢₖ + σ²ⱼₗ)` (binary search in the
//!    index, `k` = [`pair_gate_sigmas`]) gives two hypotheses (`i↔j, k↔l` and `i↔l, k↔j`),
//!    each a closed-form two-point transform.
//! 3. **Pose clustering.** Each hypothesis votes for the bin of `(θ, T·b̄)` (`b̄` the centroid
//!    of B, so the translation bin does not depend on where B's origin is). All pairs of
//!    shared landmarks vote for the true transform — `m(m−1)/2` votes for `m` shared
//!    landmarks — while chance matches scatter (Stockman, "Object recognition and
//!    localization via pose clustering", CVGIP 1987). Only the [`max_refined_hypotheses`]
//!    best-voted bins are evaluated further; votes only rank, they decide nothing.
//! 4. **Scoring and refinement.** From the bin's representative seed, alternate: associate
//!    each B landmark with its **mutual** nearest A landmark within the Mahalanobis gate
//!    `rᵀ S⁻¹ r ≤` [`gate_chi2`] (χ²₂), `S = Σ_a + R Σ_b Rᵀ + J Σ_T Jᵀ` (both landmarks and
//!    the transform's own uncertainty, `J = ∂(T b)/∂T`), then refit the transform on the
//!    inliers by weighted least squares ([`super::procrustes::fit_rigid`]), until the inlier
//!    set is stable.
//! 5. **Decision.** Refined hypotheses sharing at least [`duplicate_overlap`] of their
//!    correspondences are one hypothesis (the one with more inliers is kept). The distinct
//!    hypotheses are ranked by their number of false alarms (below), most meaningful first:
//!    a tight fit of eight landmarks is stronger evidence than a loose fit of nine that owes
//!    its ninth to chance. The best is accepted only if all of these hold:
//!    - *enough inliers*: at least [`min_inliers`] (default 4). Two correspondences determine
//!      a transform exactly; with three, one wrong correspondence is detectable (the residual
//!      has 3 dof) but not identifiable; with four, leaving out any one still leaves an
//!      over-determined fit, so a single wrong correspondence can be found. Four is the
//!      least that can check itself; the significance test below usually demands more.
//!    - *significance against chance agreement*: the number of false alarms must be at
//!      most `10^`[`max_log10_nfa`]. If B were unrelated to A, a B landmark that the
//!      transform puts inside A's convex hull would fall, at A's landmark density
//!      `ρ = n_A / area(hull A)`, within Mahalanobis distance `√t` of some A landmark with
//!      probability `pⱼ(t) ≤ ρ · π t √det(Σ̄_a + Mⱼ)` (the area of that ellipse, `Σ̄_a` the
//!      mean A covariance, `Mⱼ` B's rotated plus the transform's). The number `X(t)` of such
//!      chance inliers is Poisson-binomial over those landmarks, computed exactly. With the
//!      inliers' distances sorted, `t₁ ≤ … ≤ tₙ`, the `k` closest are at most `tₖ` away, and
//!      `NFA = N_tests · n · minₖ P(X(tₖ) ≥ k − 2)`, `k = 3 … n`: the threshold is the one
//!      the data make most meaningful, and the factor `n` pays for having chosen it. The two
//!      seed correspondences are subtracted because every hypothesis has them by
//!      construction, and `N_tests` is the number of hypotheses generated (a Bonferroni bound
//!      over all of them). This is the *a contrario* criterion with an adaptive threshold of
//!      Moisan & Stival, "A probabilistic criterion to detect rigid point matches between two
//!      images and estimate the fundamental matrix", IJCV 2004 (ORSA). Counting inliers at
//!      the fixed gate instead throws away how close they are: a true overlap's inliers sit
//!      near `t ≈ 2`, chance ones anywhere up to the gate. The bound is an upper bound on the
//!      expected number of false alarms per call on unrelated maps of uniform density, and a
//!      conservative one (union bound over the A landmarks, Bonferroni over strongly
//!      correlated hypotheses): on 1000 runs of unrelated 40–60-landmark maps the smallest
//!      `log₁₀ NFA` of the best hypothesis was −0.34. The default `10^−1.5` is the strictest
//!      threshold that still aligns 95 % of the validation overlaps
//!      (`docs/BENCHMARKS.md, "Inter-robot alignment"`).
//!    - *no competitor*: the next most meaningful distinct hypothesis (the *rival*) must have at
//!      least [`min_inlier_margin`] fewer inliers, and must not be meaningful itself
//!      (`log₁₀ NFA >` [`rival_max_log10_nfa`]). In a repetitive layout (a grid of landmarks, a symmetric pattern) a
//!      shifted or rotated copy fits as well as the truth, and often better — the shift
//!      that overlaps the two visible windows the most wins the count — so a count alone
//!      would merge confidently and wrongly. Such a rival is significant too, and the pair is
//!      refused until the robots see something that breaks the symmetry.
//!
//! An accepted alignment is also marked *conclusive* when its `log₁₀ NFA` is at most
//! [`conclusive_log10_nfa`] (default −6): strong enough that PCM
//! ([`super::select_consistent`]) may accept it without other candidates agreeing. The bound
//! only covers chance agreement of unrelated maps, not an imprecise fit of related ones: on
//! the server-core scenario of `server/tests/alignment.rs` (740 pairs, 3,317 stored
//! candidates) 7 candidates put B's farthest landmark over 1 m off, all with the right
//! correspondences and a rotation 2.0–2.7° off (σ 0.66–0.84°) over a lever arm of tens of
//! metres; the most meaningful of them had `log₁₀ NFA` −5.15. −6 was chosen on that
//! scenario's validation seeds (docs/BENCHMARKS.md, "Through the server core").
//!
//! Deterministic for a given input and RNG state; with at most [`max_seed_pairs`] B pairs
//! the RNG is not used at all.
//!
//! [`min_seed_pair_distance_m`]: LandmarkAlignmentConfig::min_seed_pair_distance_m
//! [`max_seed_pairs`]: LandmarkAlignmentConfig::max_seed_pairs
//! [`pair_gate_sigmas`]: LandmarkAlignmentConfig::pair_gate_sigmas
//! [`max_refined_hypotheses`]: LandmarkAlignmentConfig::max_refined_hypotheses
//! [`gate_chi2`]: LandmarkAlignmentConfig::gate_chi2
//! [`duplicate_overlap`]: LandmarkAlignmentConfig::duplicate_overlap
//! [`min_inliers`]: LandmarkAlignmentConfig::min_inliers
//! [`max_log10_nfa`]: LandmarkAlignmentConfig::max_log10_nfa
//! [`conclusive_log10_nfa`]: LandmarkAlignmentConfig::conclusive_log10_nfa
//! [`min_inlier_margin`]: LandmarkAlignmentConfig::min_inlier_margin
//! [`rival_max_log10_nfa`]: LandmarkAlignmentConfig::rival_max_log10_nfa

use super::procrustes::{PointPair, RigidFit, fit_rigid, transform_point_jacobian};
use super::{AlignmentError, CandidateKind, LandmarkSet, RelativePoseCandidate, validate_landmarks};
use crate::association::LandmarkGrid;
use crate::estimator::LandmarkEstimate;
use crate::geometry::Pose2;
use nalgebra::{Matrix2, Matrix3, Vector2};
use rand::Rng;
use std::collections::HashMap;
use std::collections::hash_map::DefaultHasher;
use std::f64::consts::PI;
use std::hash::BuildHasherDefault;

/// Settings of [`align_landmarks`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkAlignmentConfig {
    /// Inlier gate on `rᵀ S⁻¹ r` (χ², 2 dof). Default 9.21 (99 %).
    pub gate_chi2: f64,
    /// Two inter-landmark distances match when they differ by at most this many standard
    /// deviations of their difference. Default 3.
    pub pair_gate_sigmas: f64,
    /// Pairs shorter than this \[m\] seed no hypotheses. Default 2 m.
    pub min_seed_pair_distance_m: f64,
    /// At most this many B pairs seed hypotheses; above it they are drawn at random with the
    /// caller's RNG. Default 600 (every pair of a 35-landmark set).
    pub max_seed_pairs: usize,
    /// Pose-clustering bin width in rotation \[rad\]. Default 5°.
    pub vote_angle_bin_rad: f64,
    /// Pose-clustering bin width in translation \[m\]. Default 1.5 m.
    pub vote_position_bin_m: f64,
    /// Number of best-voted bins refined and scored. Default 64.
    pub max_refined_hypotheses: usize,
    /// Most associate-and-refit rounds per hypothesis. Default 8.
    pub max_refine_iterations: usize,
    /// Least number of inliers to accept. Default 4 (see the module doc); must be ≥ 3.
    pub min_inliers: usize,
    /// Largest accepted `log₁₀ NFA` (number of false alarms) of the best hypothesis.
    /// Default −1.5 (see the module doc for why).
    pub max_log10_nfa: f64,
    /// A rival with `log₁₀ NFA` at or below this is itself meaningful — not explained by
    /// chance — and makes the decision ambiguous. Default 0 (`NFA ≤ 1`, the "ε-meaningful"
    /// threshold of Desolneux, Moisan & Morel with ε = 1).
    pub rival_max_log10_nfa: f64,
    /// The best hypothesis needs at least this many more inliers than the rival. Default 2.
    pub min_inlier_margin: usize,
    /// An accepted alignment with `log₁₀ NFA` at or below this is *conclusive*
    /// ([`LandmarkAlignment::conclusive`]): PCM accepts it without the agreement of other
    /// candidates ([`super::PcmConfig::min_clique_size`]). Default −6 (see the module doc).
    pub conclusive_log10_nfa: f64,
    /// Two refined hypotheses are the same when they share at least this fraction of the
    /// smaller one's correspondences. Default 0.5.
    pub duplicate_overlap: f64,
}

impl Default for LandmarkAlignmentConfig {
    fn default() -> Self {
        Self {
            gate_chi2: 9.21,
            pair_gate_sigmas: 3.0,
            min_seed_pair_distance_m: 2.0,
            max_seed_pairs: 600,
            vote_angle_bin_rad: 5f64.to_radians(),
            vote_position_bin_m: 1.5,
            max_refined_hypotheses: 64,
            max_refine_iterations: 8,
            min_inliers: 4,
            max_log10_nfa: -1.5,
            rival_max_log10_nfa: 0.0,
            min_inlier_margin: 2,
            conclusive_log10_nfa: -6.0,
            duplicate_overlap: 0.5,
        }
    }
}

impl LandmarkAlignmentConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), AlignmentError> {
        let bad = |name: &'static str, reason: String| Err(AlignmentError::InvalidParameter { name, reason });
        let positive = [
            ("gate_chi2", self.gate_chi2),
            ("pair_gate_sigmas", self.pair_gate_sigmas),
            ("vote_angle_bin_rad", self.vote_angle_bin_rad),
            ("vote_position_bin_m", self.vote_position_bin_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return bad(name, format!("{v} must be finite and > 0"));
            }
        }
        if !(self.min_seed_pair_distance_m.is_finite() && self.min_seed_pair_distance_m >= 0.0) {
            return bad(
                "min_seed_pair_distance_m",
                format!("{} must be finite and >= 0", self.min_seed_pair_distance_m),
            );
        }
        if self.max_seed_pairs == 0 || self.max_refined_hypotheses == 0 || self.max_refine_iterations == 0 {
            return bad("max_seed_pairs/max_refined_hypotheses/max_refine_iterations", "must be >= 1".into());
        }
        if self.min_inliers < 3 {
            return bad("min_inliers", format!("{} must be >= 3 (two points fit exactly)", self.min_inliers));
        }
        if self.max_log10_nfa.is_nan()
            || self.rival_max_log10_nfa.is_nan()
            || self.conclusive_log10_nfa.is_nan()
        {
            return bad("max_log10_nfa/rival_max_log10_nfa/conclusive_log10_nfa", "must not be NaN".into());
        }
        if !(self.duplicate_overlap > 0.0 && self.duplicate_overlap <= 1.0) {
            return bad("duplicate_overlap", format!("{} must be in (0, 1]", self.duplicate_overlap));
        }
        Ok(())
    }
}

/// One inlier: landmark `index_a` of A and `index_b` of B are the same landmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Index into the A slice.
    pub index_a: usize,
    /// Index into the B slice.
    pub index_b: usize,
    /// A's robot-local id of the landmark.
    pub id_a: u32,
    /// B's robot-local id of the landmark.
    pub id_b: u32,
    /// `rᵀ S⁻¹ r` of the pair under the transform it was gated with.
    pub mahalanobis_sq: f64,
}

/// The numbers behind the decision.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AlignmentStatistics {
    /// Hypotheses generated from matching pairs (`N_tests`).
    pub hypotheses: usize,
    /// Occupied pose-clustering bins.
    pub vote_bins: usize,
    /// Votes of the best-voted bin.
    pub top_votes: usize,
    /// Distinct hypotheses after refinement and de-duplication.
    pub distinct: usize,
    /// Inliers of the best hypothesis.
    pub best_inliers: usize,
    /// `log₁₀ NFA` of the best hypothesis.
    pub best_log10_nfa: f64,
    /// Inliers of the rival: the next most meaningful distinct hypothesis, if any.
    pub rival_inliers: Option<usize>,
    /// Its `log₁₀ NFA`.
    pub rival_log10_nfa: Option<f64>,
    /// Mean chance-inlier probability `pⱼ` at the full gate of the best hypothesis' eligible
    /// B landmarks.
    pub chance_inlier_probability: f64,
    /// The best hypothesis' eligible B landmarks: those it puts inside A's convex hull, or
    /// matches. Its inliers are a share of them; the rest lie where A mapped and have no
    /// counterpart in A's map.
    pub best_eligible: usize,
}

/// An accepted alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkAlignment {
    /// The transform mapping B's map frame into A's.
    pub a_from_b: Pose2,
    /// Its covariance over `[x, y, θ]`: the inverse of the inliers' information, scaled by
    /// the fit's a posteriori variance factor `χ² / (2n − 3)` when that is above 1.
    pub covariance: Matrix3<f64>,
    /// The inlier correspondences, by increasing `index_b`.
    pub inliers: Vec<Correspondence>,
    /// The score: number of inliers.
    pub score: usize,
    /// `Σ rᵀ S⁻¹ r` of the final fit over the inliers (χ² with `2n − 3` dof).
    pub fit_cost: f64,
    /// The decision statistics.
    pub statistics: AlignmentStatistics,
    /// Whether it is conclusive on its own: `log₁₀ NFA ≤`
    /// [`LandmarkAlignmentConfig::conclusive_log10_nfa`] (see the module doc).
    pub conclusive: bool,
}

impl LandmarkAlignment {
    /// The alignment as a PCM candidate.
    pub fn to_candidate(&self, tag: u64) -> RelativePoseCandidate {
        RelativePoseCandidate {
            a_from_b: self.a_from_b,
            covariance: self.covariance,
            kind: CandidateKind::Landmarks,
            tag,
            conclusive: self.conclusive,
        }
    }
}

/// Why no alignment was returned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RefusalReason {
    /// No hypothesis could be formed or refined (fewer than two landmarks, no matching pairs).
    NoHypothesis,
    /// The best hypothesis has too few inliers.
    TooFewInliers {
        /// Inliers found.
        found: usize,
        /// [`LandmarkAlignmentConfig::min_inliers`].
        required: usize,
    },
    /// The best hypothesis could be chance agreement.
    NotSignificant {
        /// Its `log₁₀ NFA`.
        log10_nfa: f64,
    },
    /// A distinct rival hypothesis explains the data nearly as well, or is significant too.
    Ambiguous {
        /// Inliers of the best.
        best_inliers: usize,
        /// Inliers of the rival.
        rival_inliers: usize,
        /// `log₁₀ NFA` of the rival.
        rival_log10_nfa: f64,
    },
}

/// A refusal, with the best hypothesis for diagnostics (never to be applied).
#[derive(Debug, Clone, PartialEq)]
pub struct Refusal {
    /// Why.
    pub reason: RefusalReason,
    /// The best hypothesis' transform, if there was one.
    pub best_a_from_b: Option<Pose2>,
    /// The decision statistics.
    pub statistics: AlignmentStatistics,
}

/// Result of [`align_landmarks`].
#[derive(Debug, Clone, PartialEq)]
pub enum AlignmentOutcome {
    /// The maps overlap and the transform is unambiguous.
    Aligned(LandmarkAlignment),
    /// No alignment: not enough evidence, or ambiguous evidence.
    Refused(Refusal),
}

impl AlignmentOutcome {
    /// The alignment, if accepted.
    pub fn aligned(&self) -> Option<&LandmarkAlignment> {
        match self {
            AlignmentOutcome::Aligned(a) => Some(a),
            AlignmentOutcome::Refused(_) => None,
        }
    }

    /// The statistics, whatever the decision.
    pub fn statistics(&self) -> &AlignmentStatistics {
        match self {
            AlignmentOutcome::Aligned(a) => &a.statistics,
            AlignmentOutcome::Refused(r) => &r.statistics,
        }
    }
}

/// Finds `a_from_b` between landmark sets `a` (frame `a`) and `b` (frame `b`) with no shared
/// ids, or refuses (see the module doc). Errors name the first invalid landmark or parameter.
pub fn align_landmarks<R: Rng + ?Sized>(
    a: &[LandmarkEstimate],
    b: &[LandmarkEstimate],
    config: &LandmarkAlignmentConfig,
    rng: &mut R,
) -> Result<AlignmentOutcome, AlignmentError> {
    config.validate()?;
    validate_landmarks(LandmarkSet::A, a)?;
    validate_landmarks(LandmarkSet::B, b)?;
    let refuse = |reason, best_a_from_b, statistics| {
        Ok(AlignmentOutcome::Refused(Refusal { reason, best_a_from_b, statistics }))
    };
    let mut stats = AlignmentStatistics { best_log10_nfa: f64::INFINITY, ..Default::default() };
    if a.len() < 2 || b.len() < 2 {
        return refuse(RefusalReason::NoHypothesis, None, stats);
    }
    let matcher = Matcher::new(a, b, config);
    let bins = matcher.vote(rng, &mut stats);
    let mut hypotheses: Vec<Hypothesis> = bins.iter().filter_map(|seed| matcher.refine(seed)).collect();
    // Duplicates are merged keeping the larger inlier set, then a tighter fit; the sort is
    // stable, so ties keep vote order.
    hypotheses.sort_by(|x, y| y.inliers.len().cmp(&x.inliers.len()).then(x.fit.cost.total_cmp(&y.fit.cost)));
    let mut distinct: Vec<Hypothesis> = Vec::new();
    for h in hypotheses {
        if distinct.iter().all(|d| !same_hypothesis(d, &h, config.duplicate_overlap)) {
            distinct.push(h);
        }
    }
    stats.distinct = distinct.len();
    // Most meaningful first (step 5); stable, so equal NFAs keep the inlier order.
    let mut ranked: Vec<(Significance, Hypothesis)> =
        distinct.into_iter().map(|h| (matcher.significance(&h, stats.hypotheses), h)).collect();
    ranked.sort_by(|x, y| x.0.log10_nfa.total_cmp(&y.0.log10_nfa));
    let Some((best_significance, best)) = ranked.first() else {
        return refuse(RefusalReason::NoHypothesis, None, stats);
    };
    let best_log10_nfa = best_significance.log10_nfa;
    stats.best_inliers = best.inliers.len();
    stats.best_log10_nfa = best_log10_nfa;
    stats.chance_inlier_probability = best_significance.mean_gate_probability;
    stats.best_eligible = best_significance.eligible;
    let rival = ranked.get(1).map(|(sig, r)| (r.inliers.len(), sig.log10_nfa));
    stats.rival_inliers = rival.map(|r| r.0);
    stats.rival_log10_nfa = rival.map(|r| r.1);
    let best_pose = Some(best.fit.a_from_b);

    if best.inliers.len() < config.min_inliers {
        let reason = RefusalReason::TooFewInliers { found: best.inliers.len(), required: config.min_inliers };
        return refuse(reason, best_pose, stats);
    }
    if best_log10_nfa > config.max_log10_nfa {
        return refuse(RefusalReason::NotSignificant { log10_nfa: best_log10_nfa }, best_pose, stats);
    }
    if let Some((rival_inliers, rival_log10_nfa)) = rival
        && (best.inliers.len() < rival_inliers + config.min_inlier_margin
            || rival_log10_nfa <= config.rival_max_log10_nfa)
    {
        let reason =
            RefusalReason::Ambiguous { best_inliers: best.inliers.len(), rival_inliers, rival_log10_nfa };
        return refuse(reason, best_pose, stats);
    }
    let (_, best) = ranked.swap_remove(0);
    // A posteriori variance factor: the fit's χ² over its `2n − 3` degrees of freedom. Above 1
    // the inputs' covariances were too small for the residuals they left (filters' marginals
    // often are), and the transform's covariance is scaled up to match; below 1 it is kept.
    let dof = (2 * best.inliers.len()).saturating_sub(3).max(1) as f64;
    let variance_factor = (best.fit.cost / dof).max(1.0);
    Ok(AlignmentOutcome::Aligned(LandmarkAlignment {
        a_from_b: best.fit.a_from_b,
        covariance: best.fit.covariance * variance_factor,
        score: best.inliers.len(),
        fit_cost: best.fit.cost,
        inliers: best.inliers,
        conclusive: stats.best_log10_nfa <= config.conclusive_log10_nfa,
        statistics: stats,
    }))
}

/// A pair of landmarks of one set: distance, its variance, and the two indices.
#[derive(Debug, Clone, Copy)]
struct Pair {
    distance_m: f64,
    variance_m2: f64,
    first: usize,
    second: usize,
}

fn pairs_of(landmarks: &[LandmarkEstimate], min_distance_m: f64) -> Vec<Pair> {
    let mut pairs = Vec::new();
    for first in 0..landmarks.len() {
        for second in first + 1..landmarks.len() {
            let d = landmarks[second].mean - landmarks[first].mean;
            let distance_m = d.norm();
            if distance_m < min_distance_m || distance_m == 0.0 {
                continue;
            }
            let u = d / distance_m;
            let variance_m2 = (u.transpose() * (landmarks[first].cov + landmarks[second].cov) * u)[0];
            pairs.push(Pair { distance_m, variance_m2, first, second });
        }
    }
    pairs
}

/// A two-point seed: A landmarks `a[0], a[1]` correspond to B landmarks `b[0], b[1]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
struct Seed {
    a: [usize; 2],
    b: [usize; 2],
}

/// One pose-clustering bin: its votes and the seed that represents it (the longest baseline:
/// the best-determined rotation).
#[derive(Debug, Clone, Copy)]
struct Bin {
    votes: usize,
    baseline_m: f64,
    seed: Seed,
}

type BinKey = (i64, i64, i64);

/// A refined hypothesis.
#[derive(Debug, Clone)]
struct Hypothesis {
    fit: RigidFit,
    inliers: Vec<Correspondence>,
}

/// How far a hypothesis is from chance agreement (step 5).
#[derive(Debug, Clone, Copy)]
struct Significance {
    log10_nfa: f64,
    /// Mean probability that an unrelated B landmark lands in some A landmark's full gate.
    mean_gate_probability: f64,
    /// B landmarks the hypothesis puts inside A's convex hull, or matched.
    eligible: usize,
}

/// True when `x` and `y` share at least `overlap` of the smaller one's correspondences.
fn same_hypothesis(x: &Hypothesis, y: &Hypothesis, overlap: f64) -> bool {
    let shared = x
        .inliers
        .iter()
        .filter(|c| y.inliers.iter().any(|d| d.index_a == c.index_a && d.index_b == c.index_b))
        .count();
    let smaller = x.inliers.len().min(y.inliers.len());
    smaller > 0 && shared as f64 >= overlap * smaller as f64
}

/// The two input sets with what every step needs precomputed.
struct Matcher<'a> {
    a: &'a [LandmarkEstimate],
    b: &'a [LandmarkEstimate],
    config: &'a LandmarkAlignmentConfig,
    grid_a: LandmarkGrid,
    /// Largest trace of an A covariance: bounds the Euclidean search radius.
    max_trace_a: f64,
    mean_cov_a: Matrix2<f64>,
    hull_a: Vec<Vector2<f64>>,
    hull_area_a: f64,
    centroid_b: Vector2<f64>,
}

impl<'a> Matcher<'a> {
    fn new(
        a: &'a [LandmarkEstimate],
        b: &'a [LandmarkEstimate],
        config: &'a LandmarkAlignmentConfig,
    ) -> Self {
        let max_trace_a = a.iter().map(|l| l.cov.trace()).fold(0.0, f64::max);
        let mean_cov_a = a.iter().map(|l| l.cov).sum::<Matrix2<f64>>() / a.len() as f64;
        // Cells about one gate radius wide keep each query to a few cells.
        let cell_m = (config.gate_chi2 * 2.0 * max_trace_a).sqrt().max(0.5);
        let mut grid_a = LandmarkGrid::new(cell_m).expect("cell size is finite and positive");
        for (i, l) in a.iter().enumerate() {
            grid_a.insert(i as u32, l.mean);
        }
        let hull_a = convex_hull(&a.iter().map(|l| l.mean).collect::<Vec<_>>());
        let hull_area_a = polygon_area(&hull_a);
        let centroid_b = b.iter().map(|l| l.mean).sum::<Vector2<f64>>() / b.len() as f64;
        Self { a, b, config, grid_a, max_trace_a, mean_cov_a, hull_a, hull_area_a, centroid_b }
    }

    /// Steps 1–3: hypotheses from matching pairs, clustered; returns the seeds of the
    /// best-voted bins, best first.
    fn vote<R: Rng + ?Sized>(&self, rng: &mut R, stats: &mut AlignmentStatistics) -> Vec<Seed> {
        let config = self.config;
        let mut pairs_a = pairs_of(self.a, config.min_seed_pair_distance_m);
        pairs_a.sort_by(|x, y| x.distance_m.total_cmp(&y.distance_m));
        let max_variance_a = pairs_a.iter().map(|p| p.variance_m2).fold(0.0, f64::max);
        let mut pairs_b = pairs_of(self.b, config.min_seed_pair_distance_m);
        if pairs_b.len() > config.max_seed_pairs {
            let mut chosen = rand::seq::index::sample(rng, pairs_b.len(), config.max_seed_pairs).into_vec();
            chosen.sort_unstable();
            pairs_b = chosen.into_iter().map(|k| pairs_b[k]).collect();
        }
        let k2 = config.pair_gate_sigmas * config.pair_gate_sigmas;
        // A fixed hasher: the bins' contents never depend on iteration order anyway (they are
        // sorted below), but this keeps even the internal layout reproducible.
        let mut bins: HashMap<BinKey, Bin, BuildHasherDefault<DefaultHasher>> = HashMap::default();
        let mut hypotheses = 0usize;
        for pb in &pairs_b {
            let window = config.pair_gate_sigmas * (pb.variance_m2 + max_variance_a).sqrt();
            let start = pairs_a.partition_point(|p| p.distance_m < pb.distance_m - window);
            for pa in pairs_a[start..].iter().take_while(|p| p.distance_m <= pb.distance_m + window) {
                let diff = pa.distance_m - pb.distance_m;
                if diff * diff > k2 * (pa.variance_m2 + pb.variance_m2) {
                    continue;
                }
                for b_order in [[pb.first, pb.second], [pb.second, pb.first]] {
                    hypotheses += 1;
                    let seed = Seed { a: [pa.first, pa.second], b: b_order };
                    let pose = self.two_point_transform(&seed);
                    let c = pose.transform_point(&self.centroid_b);
                    let key = (
                        ((pose.theta + PI) / config.vote_angle_bin_rad).floor() as i64,
                        (c.x / config.vote_position_bin_m).floor() as i64,
                        (c.y / config.vote_position_bin_m).floor() as i64,
                    );
                    let baseline_m = pa.distance_m + pb.distance_m;
                    let bin = bins.entry(key).or_insert(Bin { votes: 0, baseline_m, seed });
                    bin.votes += 1;
                    if baseline_m > bin.baseline_m || (baseline_m == bin.baseline_m && seed < bin.seed) {
                        bin.baseline_m = baseline_m;
                        bin.seed = seed;
                    }
                }
            }
        }
        stats.hypotheses = hypotheses;
        stats.vote_bins = bins.len();
        let mut ranked: Vec<(BinKey, Bin)> = bins.into_iter().collect();
        ranked.sort_by(|x, y| y.1.votes.cmp(&x.1.votes).then(x.0.cmp(&y.0)));
        stats.top_votes = ranked.first().map_or(0, |r| r.1.votes);
        ranked.into_iter().take(config.max_refined_hypotheses).map(|(_, bin)| bin.seed).collect()
    }

    /// The transform mapping seed B pair onto seed A pair: rotation from the two directions,
    /// translation from the midpoints.
    fn two_point_transform(&self, seed: &Seed) -> Pose2 {
        let (a0, a1) = (self.a[seed.a[0]].mean, self.a[seed.a[1]].mean);
        let (b0, b1) = (self.b[seed.b[0]].mean, self.b[seed.b[1]].mean);
        let (va, vb) = (a1 - a0, b1 - b0);
        let theta = (vb.x * va.y - vb.y * va.x).atan2(vb.x * va.x + vb.y * va.y);
        let (s, c) = theta.sin_cos();
        let mid_a = 0.5 * (a0 + a1);
        let mid_b = 0.5 * (b0 + b1);
        Pose2::new(mid_a.x - (c * mid_b.x - s * mid_b.y), mid_a.y - (s * mid_b.x + c * mid_b.y), theta)
    }

    fn point_pair(&self, index_a: usize, index_b: usize) -> PointPair {
        let (la, lb) = (&self.a[index_a], &self.b[index_b]);
        PointPair { in_a: la.mean, cov_a: la.cov, in_b: lb.mean, cov_b: lb.cov }
    }

    /// Covariance in frame `a` of `T·b_j` from B's landmark and the transform, `R Σ_b Rᵀ + J Σ_T Jᵀ`.
    fn transformed_covariance(&self, fit: &RigidFit, index_b: usize) -> Matrix2<f64> {
        let (s, c) = fit.a_from_b.theta.sin_cos();
        let r = Matrix2::new(c, -s, s, c);
        let j = transform_point_jacobian(&fit.a_from_b, &self.b[index_b].mean);
        r * self.b[index_b].cov * r.transpose() + j * fit.covariance * j.transpose()
    }

    /// Mutual nearest neighbours within the Mahalanobis gate under `fit` (step 4).
    fn associate(&self, fit: &RigidFit) -> Vec<Correspondence> {
        let gate = self.config.gate_chi2;
        let mut gated: Vec<(usize, usize, f64)> = Vec::new();
        let mut nearby = Vec::new();
        for (index_b, lb) in self.b.iter().enumerate() {
            let p = fit.a_from_b.transform_point(&lb.mean);
            let m = self.transformed_covariance(fit, index_b);
            // λ_max(S) ≤ tr(S), so this radius contains the whole gate ellipse.
            let radius = (gate * (self.max_trace_a + m.trace())).sqrt();
            nearby.clear();
            self.grid_a.within(&p, radius, &mut nearby);
            for &index_a in &nearby {
                let index_a = index_a as usize;
                let s = self.a[index_a].cov + m;
                let r = self.a[index_a].mean - p;
                let det = s[(0, 0)] * s[(1, 1)] - s[(0, 1)] * s[(1, 0)];
                let d2 = (s[(1, 1)] * r.x * r.x - (s[(0, 1)] + s[(1, 0)]) * r.x * r.y
                    + s[(0, 0)] * r.y * r.y)
                    / det;
                if d2 <= gate {
                    gated.push((index_a, index_b, d2));
                }
            }
        }
        let mut best_for_a: Vec<Option<(usize, f64)>> = vec![None; self.a.len()];
        let mut best_for_b: Vec<Option<(usize, f64)>> = vec![None; self.b.len()];
        for &(ia, ib, d2) in &gated {
            // Strict `<`: on exact ties the first (lowest index) wins, deterministically.
            if best_for_a[ia].is_none_or(|(_, best)| d2 < best) {
                best_for_a[ia] = Some((ib, d2));
            }
            if best_for_b[ib].is_none_or(|(_, best)| d2 < best) {
                best_for_b[ib] = Some((ia, d2));
            }
        }
        best_for_b
            .iter()
            .enumerate()
            .filter_map(|(ib, best)| {
                let (ia, d2) = (*best)?;
                (best_for_a[ia].map(|(j, _)| j) == Some(ib)).then_some(Correspondence {
                    index_a: ia,
                    index_b: ib,
                    id_a: self.a[ia].id,
                    id_b: self.b[ib].id,
                    mahalanobis_sq: d2,
                })
            })
            .collect()
    }

    fn fit(&self, inliers: &[Correspondence]) -> Option<RigidFit> {
        fit_rigid(&inliers.iter().map(|c| self.point_pair(c.index_a, c.index_b)).collect::<Vec<_>>())
    }

    /// Step 4 from one seed: alternate association and refit until the inlier set is stable.
    fn refine(&self, seed: &Seed) -> Option<Hypothesis> {
        let seed_pairs = [self.point_pair(seed.a[0], seed.b[0]), self.point_pair(seed.a[1], seed.b[1])];
        let mut fit = fit_rigid(&seed_pairs)?;
        let mut inliers = self.associate(&fit);
        let mut stable = false;
        for _ in 0..self.config.max_refine_iterations {
            if inliers.len() < 2 {
                return None;
            }
            fit = self.fit(&inliers)?;
            let next = self.associate(&fit);
            stable = next.len() == inliers.len()
                && next.iter().zip(&inliers).all(|(x, y)| x.index_a == y.index_a && x.index_b == y.index_b);
            inliers = next;
            if stable {
                break;
            }
        }
        if !stable {
            // Out of rounds: make the returned transform the fit of the returned inliers.
            if inliers.len() < 2 {
                return None;
            }
            fit = self.fit(&inliers)?;
        }
        Some(Hypothesis { fit, inliers })
    }

    /// `log₁₀ NFA` of a hypothesis with the adaptive threshold, and the mean chance-inlier
    /// probability at the full gate (step 5).
    fn significance(&self, h: &Hypothesis, tests: usize) -> Significance {
        let log10_tests = (tests.max(1) as f64).log10();
        if self.hull_area_a <= 0.0 {
            // Collinear or coincident A: no area to spread chance matches over, no evidence.
            return Significance {
                log10_nfa: log10_tests,
                mean_gate_probability: 1.0,
                eligible: h.inliers.len(),
            };
        }
        let density = self.a.len() as f64 / self.hull_area_a;
        // `pⱼ(t) = min(1, aⱼ t)`: the chance-inlier probability per unit of `t`.
        let mut per_unit_t = Vec::new();
        for index_b in 0..self.b.len() {
            let p = h.fit.a_from_b.transform_point(&self.b[index_b].mean);
            let is_inlier = h.inliers.iter().any(|c| c.index_b == index_b);
            if !(is_inlier || inside_convex(&self.hull_a, &p)) {
                continue;
            }
            let s = self.mean_cov_a + self.transformed_covariance(&h.fit, index_b);
            per_unit_t.push(density * PI * s.determinant().max(0.0).sqrt());
        }
        let gate = self.config.gate_chi2;
        let mean_gate_probability = if per_unit_t.is_empty() {
            0.0
        } else {
            per_unit_t.iter().map(|a| (a * gate).min(1.0)).sum::<f64>() / per_unit_t.len() as f64
        };
        let mut distances: Vec<f64> = h.inliers.iter().map(|c| c.mahalanobis_sq).collect();
        distances.sort_by(f64::total_cmp);
        let mut probabilities = vec![0.0; per_unit_t.len()];
        // With fewer than three inliers only the seed agrees: P = 1.
        let mut log10_tail: f64 = 0.0;
        for k in 3..=distances.len() {
            // A residual of exactly zero would claim an area of zero; 10⁻³ (0.03 σ) is far
            // below any the refit leaves on real estimates.
            let t = distances[k - 1].max(1e-3);
            for (p, a) in probabilities.iter_mut().zip(&per_unit_t) {
                *p = (a * t).min(1.0);
            }
            let tail = poisson_binomial_tail(&probabilities, k - 2);
            log10_tail = log10_tail.min(tail.max(f64::MIN_POSITIVE).log10());
        }
        let log10_thresholds = (distances.len().max(1) as f64).log10();
        Significance {
            log10_nfa: log10_tests + log10_thresholds + log10_tail,
            mean_gate_probability,
            eligible: per_unit_t.len(),
        }
    }
}

/// `P(X ≥ k)` for `X` a sum of independent Bernoulli(`pᵢ`), by the exact O(n²) recursion over
/// the count distribution.
pub fn poisson_binomial_tail(probabilities: &[f64], k: usize) -> f64 {
    if k == 0 {
        return 1.0;
    }
    if k > probabilities.len() {
        return 0.0;
    }
    let mut dist = vec![0.0; probabilities.len() + 1];
    dist[0] = 1.0;
    for (n, &p) in probabilities.iter().enumerate() {
        for m in (1..=n + 1).rev() {
            dist[m] = dist[m] * (1.0 - p) + dist[m - 1] * p;
        }
        dist[0] *= 1.0 - p;
    }
    // Summing the tail directly keeps tiny probabilities accurate (no 1 − (1 − ε)).
    dist[k..].iter().sum::<f64>().min(1.0)
}

fn cross(o: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    (a.x - o.x) * (b.y - o.y) - (a.y - o.y) * (b.x - o.x)
}

/// Convex hull, counter-clockwise, by Andrew's monotone chain.
fn convex_hull(points: &[Vector2<f64>]) -> Vec<Vector2<f64>> {
    let mut pts = points.to_vec();
    pts.sort_by(|p, q| p.x.total_cmp(&q.x).then(p.y.total_cmp(&q.y)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let mut hull: Vec<Vector2<f64>> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Vector2<f64>>> =
            if pass == 0 { Box::new(pts.iter()) } else { Box::new(pts.iter().rev()) };
        for p in iter {
            while hull.len() >= start + 2 && cross(&hull[hull.len() - 2], &hull[hull.len() - 1], p) <= 0.0 {
                hull.pop();
            }
            hull.push(*p);
        }
        // The last point of each chain is the first of the other.
        hull.pop();
    }
    hull
}

fn polygon_area(polygon: &[Vector2<f64>]) -> f64 {
    if polygon.len() < 3 {
        return 0.0;
    }
    let n = polygon.len();
    0.5 * (0..n)
        .map(|i| polygon[i].x * polygon[(i + 1) % n].y - polygon[(i + 1) % n].x * polygon[i].y)
        .sum::<f64>()
}

fn inside_convex(polygon: &[Vector2<f64>], p: &Vector2<f64>) -> bool {
    let n = polygon.len();
    n >= 3 && (0..n).all(|i| cross(&polygon[i], &polygon[(i + 1) % n], p) >= 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poisson_binomial_matches_binomial() {
        // Binomial(10, 0.3): P(X ≥ 4) = 0.3503892.
        let tail = poisson_binomial_tail(&[0.3; 10], 4);
        assert!((tail - 0.350_389_2).abs() < 1e-6, "{tail}");
        assert_eq!(poisson_binomial_tail(&[0.3; 10], 0), 1.0);
        assert_eq!(poisson_binomial_tail(&[0.3; 10], 11), 0.0);
        // All ten: 0.3¹⁰.
        assert!((poisson_binomial_tail(&[0.3; 10], 10) - 0.3f64.powi(10)).abs() < 1e-18);
    }

    #[test]
    fn hull_of_square_with_interior_points() {
        let pts: Vec<_> =
            [(0.0, 0.0), (2.0, 0.0), (2.0, 2.0), (0.0, 2.0), (1.0, 1.0), (0.5, 1.5), (1.0, 0.0)]
                .iter()
                .map(|&(x, y)| Vector2::new(x, y))
                .collect();
        let hull = convex_hull(&pts);
        assert_eq!(hull.len(), 4, "{hull:?}");
        assert!((polygon_area(&hull) - 4.0).abs() < 1e-12);
        assert!(inside_convex(&hull, &Vector2::new(1.0, 1.9)));
        assert!(!inside_convex(&hull, &Vector2::new(2.1, 1.0)));
        assert_eq!(polygon_area(&convex_hull(&pts[..2])), 0.0);
    }
}
