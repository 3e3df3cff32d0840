//! Inter-robot map alignment: estimating `a_from_b` between two robots' map frames, with
//! outlier-robust acceptance.
//!
//! Each robot runs SLAM in its own frame from an unknown start pose, so the server has to find
//! `world_from_robot` per robot. The pieces here are pure math:
//!
//! - [`se2`]: SE(2) composition, inverse and relative pose with their Jacobians, and
//!   first-order covariance propagation through them.
//! - [`procrustes`]: the rigid transform between two point sets with known correspondences
//!   and per-point 2×2 covariances — closed-form weighted Procrustes, then Gauss–Newton on the
//!   Mahalanobis residuals — and its 3×3 covariance.
//! - [`landmarks`]: correspondence search *without* shared ids between two landmark maps
//!   (pair hypotheses from a frame-invariant distance index, pose-clustering votes, mutual
//!   nearest neighbours in a Mahalanobis gate, refinement) and the accept/refuse decision
//!   (minimum inliers, significance against chance agreement, ambiguity against the
//!   second-best distinct hypothesis).
//! - [`grids`]: occupancy-grid map alignment without a prior (a global correlative search
//!   over all rotations at a coarse resolution, refined by the scan matcher; accepted only
//!   when the maps' free space does not contradict it and no distinct rival fits nearly as
//!   well), a [`CandidateKind::Grid`] candidate.
//! - [`sighting`]: the relative pose of two map frames from a mutual robot-robot sighting and
//!   both robots' pose estimates, with its covariance (a [`CandidateKind::Sighting`] candidate).
//! - [`pcm`] and [`clique`]: pairwise consistency maximization over candidate relative poses
//!   of any origin ([`CandidateKind`]): the largest mutually consistent set (exact maximum
//!   clique), fused into one estimate.
//!
//! The intended flow on the server: each source of evidence (landmark alignment, grid
//! alignment, robot-robot sightings composed with each robot's pose) yields
//! [`RelativePoseCandidate`]s for a pair of robots; [`pcm::select_consistent`] keeps the
//! largest consistent set and fuses it; the accepted `a_from_b` then links `world_from_b =
//! world_from_a ∘ a_from_b`.
//!
//! Covariances of a [`Pose2`] are over its parameters `[x, y, θ]` with an additive
//! perturbation, the convention of the rest of the crate (see [`se2`]).

pub mod clique;
pub mod grids;
pub mod landmarks;
pub mod pcm;
pub mod procrustes;
pub mod se2;
pub mod sighting;

use crate::estimator::LandmarkEstimate;
use crate::geometry::Pose2;
use nalgebra::{Matrix2, Matrix3};
use std::fmt;
use thiserror::Error;

pub use grids::{
    GridAlignment, GridAlignmentConfig, GridAlignmentError, GridAlignmentOutcome, GridRefusal,
    GridRefusalReason, align_grids,
};
pub use landmarks::{
    AlignmentOutcome, AlignmentStatistics, Correspondence, LandmarkAlignment, LandmarkAlignmentConfig,
    Refusal, RefusalReason, align_landmarks,
};
pub use pcm::{
    FusedRelativePose, KindTally, PcmConfig, PcmDecision, PcmOutcome, select_consistent,
    select_consistent_keeping,
};

/// Which of the two landmark sets of an alignment an input came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandmarkSet {
    /// The reference set, in frame `a`.
    A,
    /// The set being aligned, in frame `b`.
    B,
}

impl fmt::Display for LandmarkSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LandmarkSet::A => "a",
            LandmarkSet::B => "b",
        })
    }
}

/// Where a relative-pose candidate came from; PCM reports accepted/rejected counts per kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum CandidateKind {
    /// Landmark-map alignment ([`landmarks::align_landmarks`]).
    Landmarks,
    /// Occupancy-grid alignment (scan/map matching).
    Grid,
    /// A robot-robot sighting composed with each robot's pose estimate.
    Sighting,
}

impl CandidateKind {
    /// All kinds, in the order of [`KindTally`]'s arrays.
    pub const ALL: [CandidateKind; 3] =
        [CandidateKind::Landmarks, CandidateKind::Grid, CandidateKind::Sighting];

    /// Index into per-kind arrays.
    pub fn index(self) -> usize {
        match self {
            CandidateKind::Landmarks => 0,
            CandidateKind::Grid => 1,
            CandidateKind::Sighting => 2,
        }
    }
}

/// One estimate of the transform between robot `a`'s and robot `b`'s map frames.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelativePoseCandidate {
    /// The estimate: maps points of `b`'s map frame into `a`'s.
    pub a_from_b: Pose2,
    /// Covariance of `a_from_b` over `[x, y, θ]` \[m², m·rad, rad²\]; symmetric positive definite.
    pub covariance: Matrix3<f64>,
    /// The evidence it came from.
    pub kind: CandidateKind,
    /// An opaque caller tag carried through unchanged (e.g. the message that produced it).
    pub tag: u64,
    /// Whether the evidence is conclusive on its own: the test that produced it already
    /// bounds its chance of being wrong far below what agreeing candidates would (a landmark
    /// alignment with `log₁₀ NFA ≤` [`LandmarkAlignmentConfig::conclusive_log10_nfa`]). PCM
    /// accepts a clique smaller than [`PcmConfig::min_clique_size`] that holds one.
    pub conclusive: bool,
}

/// Everything that can go wrong in alignment: bad input, named by where it is.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum AlignmentError {
    /// A landmark's mean or covariance has NaN or ±∞ components.
    #[error("landmark {index} (id {id}) of set {set}: non-finite {field}")]
    NonFiniteLandmark {
        /// Which set.
        set: LandmarkSet,
        /// Position in the input slice.
        index: usize,
        /// The landmark's robot-local id.
        id: u32,
        /// "mean" or "covariance".
        field: &'static str,
    },
    /// A landmark covariance that is not symmetric positive definite.
    #[error("landmark {index} (id {id}) of set {set}: covariance {reason}")]
    InvalidLandmarkCovariance {
        /// Which set.
        set: LandmarkSet,
        /// Position in the input slice.
        index: usize,
        /// The landmark's robot-local id.
        id: u32,
        /// What is wrong with it.
        reason: String,
    },
    /// A relative-pose candidate with a non-finite pose or a covariance that is not
    /// symmetric positive definite.
    #[error("candidate {index} ({kind:?}, tag {tag}): {reason}")]
    InvalidCandidate {
        /// Position in the input slice.
        index: usize,
        /// Its kind.
        kind: CandidateKind,
        /// Its caller tag.
        tag: u64,
        /// What is wrong with it.
        reason: String,
    },
    /// A configuration parameter out of range.
    #[error("invalid alignment parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
}

/// Relative tolerance of the symmetry check on input covariances: estimators symmetrize
/// theirs, so anything beyond rounding noise is a caller bug.
const SYMMETRY_TOLERANCE: f64 = 1e-9;

/// Why a 2×2 covariance is unusable, or `None` if it is finite, symmetric and positive
/// definite.
pub(crate) fn covariance2_problem(cov: &Matrix2<f64>) -> Option<String> {
    if cov.iter().any(|v| !v.is_finite()) {
        return Some("has non-finite entries".into());
    }
    let scale = cov.abs().max().max(f64::MIN_POSITIVE);
    if (cov[(0, 1)] - cov[(1, 0)]).abs() > SYMMETRY_TOLERANCE * scale {
        return Some(format!("is not symmetric ({} vs {})", cov[(0, 1)], cov[(1, 0)]));
    }
    // Sylvester's criterion for 2×2: both leading minors positive.
    let det = cov[(0, 0)] * cov[(1, 1)] - cov[(0, 1)] * cov[(1, 0)];
    if !(cov[(0, 0)] > 0.0 && det > 0.0) {
        return Some(format!("is not positive definite (σ²ₓ = {}, det = {det})", cov[(0, 0)]));
    }
    None
}

/// Why a 3×3 covariance is unusable, or `None` if it is finite, symmetric and positive
/// definite.
pub(crate) fn covariance3_problem(cov: &Matrix3<f64>) -> Option<String> {
    if cov.iter().any(|v| !v.is_finite()) {
        return Some("covariance has non-finite entries".into());
    }
    let scale = cov.abs().max().max(f64::MIN_POSITIVE);
    if (cov - cov.transpose()).abs().max() > SYMMETRY_TOLERANCE * scale {
        return Some("covariance is not symmetric".into());
    }
    if cov.cholesky().is_none() {
        return Some("covariance is not positive definite".into());
    }
    None
}

/// Checks every landmark of one set: finite mean, finite symmetric positive-definite covariance.
pub(crate) fn validate_landmarks(
    set: LandmarkSet,
    landmarks: &[LandmarkEstimate],
) -> Result<(), AlignmentError> {
    for (index, l) in landmarks.iter().enumerate() {
        if !(l.mean.x.is_finite() && l.mean.y.is_finite()) {
            return Err(AlignmentError::NonFiniteLandmark { set, index, id: l.id, field: "mean" });
        }
        if l.cov.iter().any(|v| !v.is_finite()) {
            return Err(AlignmentError::NonFiniteLandmark { set, index, id: l.id, field: "covariance" });
        }
        if let Some(reason) = covariance2_problem(&l.cov) {
            return Err(AlignmentError::InvalidLandmarkCovariance { set, index, id: l.id, reason });
        }
    }
    Ok(())
}

/// Checks every candidate: finite pose, finite symmetric positive-definite covariance.
pub(crate) fn validate_candidates(candidates: &[RelativePoseCandidate]) -> Result<(), AlignmentError> {
    for (index, c) in candidates.iter().enumerate() {
        let invalid =
            |reason: String| AlignmentError::InvalidCandidate { index, kind: c.kind, tag: c.tag, reason };
        if !c.a_from_b.is_finite() {
            return Err(invalid(format!(
                "a_from_b ({}, {}, {}) is not finite",
                c.a_from_b.x, c.a_from_b.y, c.a_from_b.theta
            )));
        }
        if let Some(reason) = covariance3_problem(&c.covariance) {
            return Err(invalid(reason));
        }
    }
    Ok(())
}
