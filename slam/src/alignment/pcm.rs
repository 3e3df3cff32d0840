//! Pairwise consistency maximization (PCM) over candidate relative poses between two robots'
//! map frames, and the fusion of the consistent set.
//!
//! Source: Mangelson, Dominic, Eustice & Vasudevan, "Pairwise Consistent Measurement Set
//! Maximization for Robust Multi-robot Map Merging", ICRA 2018 (also the outlier rejection of
//! DOOR-SLAM, Lajoie et al., RA-L 2020). Candidates that agree with each other are unlikely to
//! be wrong in the same way, so the largest set of *pairwise* consistent candidates is kept.
//!
//! 1. **Pairwise consistency.** Every candidate `zₖ` estimates the same `a_from_b`, so the
//!    loop `zᵢ ⊖ zⱼ = zᵢ⁻¹ ⊕ zⱼ` should be the identity. Its squared Mahalanobis norm
//!    `dᵢⱼ² = eᵀ (Jᵢ Σᵢ Jᵢᵀ + Jⱼ Σⱼ Jⱼᵀ)⁻¹ e`, with `e` the loop as `[x, y, θ]` and `Jᵢ, Jⱼ` the
//!    Jacobians of `zᵢ⁻¹ ⊕ zⱼ` ([`super::se2::between_jacobians`]), is χ²₃ when both are right
//!    and independent; `i` and `j` are consistent when `dᵢⱼ² ≤` [`PcmConfig::consistency_chi2`].
//!    (The paper's loops also contain each robot's odometry between the poses of the two
//!    measurements; here the caller has already composed each candidate into the map frames.)
//! 2. **Maximum clique** of the consistency graph, exactly ([`super::clique`]).
//! 3. **Decision.** Accepted when the clique has at least [`PcmConfig::min_clique_size`]
//!    members, or holds a [`RelativePoseCandidate::conclusive`] one (evidence whose own test
//!    already makes chance agreement negligible, such as a strongly meaningful landmark
//!    alignment), and no *different* clique of the same size exists (one sharing fewer than
//!    half of its members): a tie between two explanations of the evidence is not resolved by
//!    picking one, so a conclusive candidate that another candidate contradicts is refused.
//!    Among tied cliques that overlap this much, the one whose fused estimate fits its members
//!    best (least χ²) is taken. [`select_consistent_keeping`] breaks a tie
//!    in favour of an *incumbent*: the candidate a previous decision accepted. Only the tied
//!    cliques that hold it compete; a larger clique without it still wins, and a tie among
//!    different cliques that all hold it is still refused. Without this, candidates that
//!    drift apart slowly (made from maps that moved between them) split into tied cliques
//!    and unalign a robot that nothing contradicts.
//! 4. **Fusion** of the clique: the maximum-likelihood `x` given `zₖ ~ N(x, Σₖ)`, by
//!    Gauss–Newton on SE(2): the residual of member `k` is the relative pose `eₖ = x ⊖ zₖ`
//!    (zero at the answer), weighted by `(J_z Σₖ J_zᵀ)⁻¹`; the step is
//!    `δ = −(Σ J_xᵀ Wₖ J_x)⁻¹ Σ J_xᵀ Wₖ eₖ`, iterated from the most precise member. The
//!    covariance is the inverse of the summed information at the solution. Members are taken
//!    as independent; evidence that shares inputs (e.g. two alignments of overlapping
//!    landmark sets) is over-counted, which the caller should avoid by sending one candidate
//!    per independent source.

use super::clique::{Graph, maximum_cliques};
use super::se2::{between_jacobians, between_vector};
use super::{AlignmentError, CandidateKind, RelativePoseCandidate, validate_candidates};
use crate::geometry::Pose2;
use nalgebra::{Matrix3, Vector3};

/// Settings of [`select_consistent`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PcmConfig {
    /// Consistency gate on `dᵢⱼ²` (χ², 3 dof). Default 11.34 (99 %).
    pub consistency_chi2: f64,
    /// Least clique size to accept. Default 3: two candidates agreeing can be one shared
    /// mistake seen twice; three independent sources agreeing is the least PCM trusts, unless
    /// one of them is [`RelativePoseCandidate::conclusive`].
    pub min_clique_size: usize,
    /// Most candidates per call; the clique search is exponential in the worst case.
    /// Default 512.
    pub max_candidates: usize,
    /// Most Gauss–Newton iterations of the fusion. Default 20.
    pub max_fusion_iterations: usize,
}

impl Default for PcmConfig {
    fn default() -> Self {
        Self { consistency_chi2: 11.34, min_clique_size: 3, max_candidates: 512, max_fusion_iterations: 20 }
    }
}

impl PcmConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), AlignmentError> {
        let bad = |name: &'static str, reason: String| Err(AlignmentError::InvalidParameter { name, reason });
        if !(self.consistency_chi2.is_finite() && self.consistency_chi2 > 0.0) {
            return bad("consistency_chi2", format!("{} must be finite and > 0", self.consistency_chi2));
        }
        if self.min_clique_size == 0 {
            return bad("min_clique_size", "must be >= 1".into());
        }
        if self.max_fusion_iterations == 0 {
            return bad("max_fusion_iterations", "must be >= 1".into());
        }
        Ok(())
    }
}

/// The fused estimate of an accepted clique.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedRelativePose {
    /// The fused transform.
    pub a_from_b: Pose2,
    /// Its covariance over `[x, y, θ]`.
    pub covariance: Matrix3<f64>,
    /// `Σ eₖᵀ Wₖ eₖ` at the solution: χ² with `3(m − 1)` dof for `m` consistent members.
    pub chi2: f64,
    /// Number of fused candidates.
    pub members: usize,
}

/// Why PCM accepted nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PcmRefusal {
    /// No candidates were given.
    NoCandidates,
    /// The largest consistent set is smaller than required.
    TooSmall {
        /// Its size.
        size: usize,
        /// [`PcmConfig::min_clique_size`].
        required: usize,
    },
    /// Another, different consistent set of the same size exists.
    Ambiguous {
        /// The common size.
        size: usize,
    },
}

/// What PCM decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PcmDecision {
    /// The clique is accepted; its fused estimate.
    Accepted(FusedRelativePose),
    /// Nothing accepted.
    Refused(PcmRefusal),
}

/// Accepted and rejected candidates per [`CandidateKind`] (indexed by [`CandidateKind::index`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct KindTally {
    /// Accepted per kind.
    pub accepted: [usize; 3],
    /// Rejected per kind.
    pub rejected: [usize; 3],
}

impl KindTally {
    /// Accepted candidates of `kind`.
    pub fn accepted(&self, kind: CandidateKind) -> usize {
        self.accepted[kind.index()]
    }

    /// Rejected candidates of `kind`.
    pub fn rejected(&self, kind: CandidateKind) -> usize {
        self.rejected[kind.index()]
    }
}

/// Result of [`select_consistent`].
#[derive(Debug, Clone, PartialEq)]
pub struct PcmOutcome {
    /// The chosen maximum clique (indices into the input, ascending), accepted or not.
    pub clique: Vec<usize>,
    /// The decision.
    pub decision: PcmDecision,
    /// Accepted/rejected per kind: the clique's members if accepted, all others rejected.
    pub tally: KindTally,
    /// Number of consistent pairs (edges of the consistency graph).
    pub consistent_pairs: usize,
}

impl PcmOutcome {
    /// The fused estimate, if accepted.
    pub fn accepted(&self) -> Option<&FusedRelativePose> {
        match &self.decision {
            PcmDecision::Accepted(f) => Some(f),
            PcmDecision::Refused(_) => None,
        }
    }

    /// True when input `index` is in the accepted set.
    pub fn is_accepted(&self, index: usize) -> bool {
        self.accepted().is_some() && self.clique.binary_search(&index).is_ok()
    }
}

/// Most tied maximum cliques examined for the ambiguity test.
const MAX_TIED_CLIQUES: usize = 64;

/// `dᵢⱼ²` of step 1: the squared Mahalanobis norm of the loop `zᵢ⁻¹ ⊕ zⱼ`, or `∞` when its
/// covariance is singular.
pub fn pairwise_mahalanobis_sq(zi: &RelativePoseCandidate, zj: &RelativePoseCandidate) -> f64 {
    let e = between_vector(&zi.a_from_b, &zj.a_from_b);
    let (ji, jj) = between_jacobians(&zi.a_from_b, &zj.a_from_b);
    let cov = ji * zi.covariance * ji.transpose() + jj * zj.covariance * jj.transpose();
    match cov.cholesky() {
        Some(chol) => e.dot(&chol.solve(&e)),
        None => f64::INFINITY,
    }
}

/// Runs PCM (steps 1–4 of the module doc) over `candidates`. Errors name the first invalid
/// candidate, or a parameter.
pub fn select_consistent(
    candidates: &[RelativePoseCandidate],
    config: &PcmConfig,
) -> Result<PcmOutcome, AlignmentError> {
    select_consistent_keeping(candidates, config, None)
}

/// [`select_consistent`], with a tie between maximum cliques broken in favour of the ones that
/// hold candidate `incumbent` (an index into `candidates`), if given (step 3 of the module doc).
pub fn select_consistent_keeping(
    candidates: &[RelativePoseCandidate],
    config: &PcmConfig,
    incumbent: Option<usize>,
) -> Result<PcmOutcome, AlignmentError> {
    config.validate()?;
    if let Some(k) = incumbent
        && k >= candidates.len()
    {
        return Err(AlignmentError::InvalidParameter {
            name: "incumbent",
            reason: format!("index {k} is not one of the {} candidates", candidates.len()),
        });
    }
    if candidates.len() > config.max_candidates {
        return Err(AlignmentError::InvalidParameter {
            name: "max_candidates",
            reason: format!("{} candidates exceed the limit of {}", candidates.len(), config.max_candidates),
        });
    }
    validate_candidates(candidates)?;
    let n = candidates.len();
    let mut graph = Graph::new(n);
    let mut consistent_pairs = 0;
    for i in 0..n {
        for j in i + 1..n {
            if pairwise_mahalanobis_sq(&candidates[i], &candidates[j]) <= config.consistency_chi2 {
                graph.add_edge(i, j);
                consistent_pairs += 1;
            }
        }
    }
    let tally_all_rejected = || {
        let mut tally = KindTally::default();
        for c in candidates {
            tally.rejected[c.kind.index()] += 1;
        }
        tally
    };
    let refused = |clique: Vec<usize>, reason| PcmOutcome {
        clique,
        decision: PcmDecision::Refused(reason),
        tally: tally_all_rejected(),
        consistent_pairs,
    };
    let found = maximum_cliques(&graph, MAX_TIED_CLIQUES);
    if found.cliques.is_empty() {
        return Ok(refused(Vec::new(), PcmRefusal::NoCandidates));
    }
    // Fuse every tied clique; the best-fitting one is the answer.
    let mut fused: Vec<(Vec<usize>, Option<FusedRelativePose>)> = found
        .cliques
        .into_iter()
        .map(|clique| {
            let members: Vec<_> = clique.iter().map(|&k| candidates[k]).collect();
            let f = fuse(&members, config.max_fusion_iterations);
            (clique, f)
        })
        .collect();
    fused.sort_by(|x, y| {
        let chi = |f: &Option<FusedRelativePose>| f.map_or(f64::INFINITY, |f| f.chi2);
        chi(&x.1).total_cmp(&chi(&y.1)).then(x.0.cmp(&y.0))
    });
    if let Some(k) = incumbent
        && fused.iter().any(|(clique, _)| clique.binary_search(&k).is_ok())
    {
        fused.retain(|(clique, _)| clique.binary_search(&k).is_ok());
    }
    // Below the least size, only a clique holding a conclusive candidate can be accepted; the
    // other tied cliques still count against it below (a contradicted one is refused).
    let pick = if fused[0].0.len() >= config.min_clique_size {
        0
    } else {
        let holds_conclusive = |clique: &[usize]| clique.iter().any(|&k| candidates[k].conclusive);
        match fused.iter().position(|(clique, _)| holds_conclusive(clique)) {
            Some(pick) => pick,
            None => {
                let clique = fused[0].0.clone();
                let reason = PcmRefusal::TooSmall { size: clique.len(), required: config.min_clique_size };
                return Ok(refused(clique, reason));
            }
        }
    };
    let (clique, best) = fused[pick].clone();
    let different = |other: &[usize]| {
        let shared = other.iter().filter(|k| clique.binary_search(k).is_ok()).count();
        2 * shared < clique.len()
    };
    let mut others = fused.iter().enumerate().filter(|&(k, _)| k != pick).map(|(_, f)| f);
    if found.truncated || others.any(|(other, _)| different(other)) {
        let size = clique.len();
        return Ok(refused(clique, PcmRefusal::Ambiguous { size }));
    }
    let Some(best) = best else {
        // The clique's information is singular: nothing to fuse, nothing to accept.
        let size = clique.len();
        return Ok(refused(clique, PcmRefusal::TooSmall { size, required: config.min_clique_size }));
    };
    let mut tally = KindTally::default();
    for (k, c) in candidates.iter().enumerate() {
        if clique.binary_search(&k).is_ok() {
            tally.accepted[c.kind.index()] += 1;
        } else {
            tally.rejected[c.kind.index()] += 1;
        }
    }
    Ok(PcmOutcome { clique, decision: PcmDecision::Accepted(best), tally, consistent_pairs })
}

/// Information-weighted fusion on SE(2) (step 4 of the module doc), or `None` for no members
/// or singular information.
pub fn fuse(members: &[RelativePoseCandidate], max_iterations: usize) -> Option<FusedRelativePose> {
    // Start from the most precise member: the linearization is then best where it matters most.
    let start =
        members.iter().min_by(|x, y| x.covariance.determinant().total_cmp(&y.covariance.determinant()))?;
    let mut x = start.a_from_b;
    for _ in 0..max_iterations {
        let (info, grad, _) = normal_equations(members, &x)?;
        let delta = -info.cholesky()?.solve(&grad);
        x = Pose2::new(x.x + delta[0], x.y + delta[1], x.theta + delta[2]);
        if delta.abs().max() < 1e-12 {
            break;
        }
    }
    let (info, _, chi2) = normal_equations(members, &x)?;
    let covariance = info.cholesky()?.inverse();
    Some(FusedRelativePose {
        a_from_b: x,
        covariance: 0.5 * (covariance + covariance.transpose()),
        chi2,
        members: members.len(),
    })
}

/// Information `Σ J_xᵀ W J_x`, gradient `Σ J_xᵀ W e` and `χ² = Σ eᵀ W e` at `x`.
fn normal_equations(
    members: &[RelativePoseCandidate],
    x: &Pose2,
) -> Option<(Matrix3<f64>, Vector3<f64>, f64)> {
    let mut info = Matrix3::zeros();
    let mut grad = Vector3::zeros();
    let mut chi2 = 0.0;
    for z in members {
        let e = between_vector(x, &z.a_from_b);
        let (j_x, j_z) = between_jacobians(x, &z.a_from_b);
        let w = (j_z * z.covariance * j_z.transpose()).try_inverse()?;
        info += j_x.transpose() * w * j_x;
        grad += j_x.transpose() * w * e;
        chi2 += e.dot(&(w * e));
    }
    Some((info, grad, chi2))
}
