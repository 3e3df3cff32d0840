//! Sans-IO alignment of robot map frames for robots that start at unknown poses.
//!
//! In [`StartPoseMode::Estimate`] every robot's landmark map lives in its own frame. This
//! module finds `world_from_robot` per robot from the robots' landmark maps and decides which
//! landmarks of different robots are the same, so [`crate::core::ServerCore`] can fuse them.
//! Like the rest of the core it never awaits and never reads a clock: [`Aligner::poll`] is
//! given `now_s` and the robots' current landmark sets.
//!
//! # Frames
//! The *anchor* robot ([`crate::core::CoreConfig::anchor_robot`], else the first robot to send
//! a valid message) fixes the world frame: `world_from_anchor = identity`, exactly, with zero
//! covariance. Every other robot starts unaligned.
//!
//! # Candidates
//! For a robot `b` that is not the anchor, [`Aligner::poll`] runs
//! [`fleetmap_slam::alignment::align_landmarks`] between every *reference* — an aligned robot
//! `r` whose own alignment does not lead through `b` — and `b`, when all of these hold:
//! - at least [`AlignmentConfig::interval_s`] passed since `b`'s last attempt (rate limit);
//! - `b`'s map, a reference's map or a reference's transform changed since that attempt (a
//!   map's *generation* counts its changed entries), so an unchanged pair is never re-tried;
//! - both sets have at least [`AlignmentConfig::min_landmarks`] landmarks.
//!
//! A robot's landmark set is its live entries with a well-defined mean: mean `Λ⁻¹η`,
//! covariance `Λ⁻¹`, ordered by key (global ids, then local ids). Every accepted alignment is
//! kept as a [`StoredCandidate`] `r_from_b` with its inlier correspondences (at most
//! [`AlignmentConfig::max_candidates_per_robot`], the oldest dropped first). One that links
//! exactly the same landmarks to the same reference as a stored one replaces it: it is the
//! same evidence again, and counted twice it would make one alignment look like agreeing
//! sources to PCM (on MR.CLAM dataset 6, three copies of one alignment tied with a real
//! clique and unaligned the robot). Candidates of
//! other kinds (grid alignments, [`crate::grid_alignment`]) are added with
//! [`Aligner::add_candidate`]; invalid ones are refused with an error and counted.
//!
//! Mutual robot-robot sightings ([`crate::sightings`]) are a set of their own per robot,
//! replaced as a whole from the stored sightings ([`Aligner::set_sighting_candidates`]), so
//! they depend on what was received, not on when: a pair `a ↔ b` gives robot `b` the candidate
//! `a_from_b` (reference `a`) and robot `a` its inverse (reference `b`), since either may be
//! the one aligned first.
//!
//! # Decision
//! After every poll each non-anchor robot is decided again, in robot-id order: each candidate
//! whose reference is currently aligned (and not aligned through `b`) is composed into
//! `world_from_b = world_from_r ⊕ r_from_b` (first-order covariance, the two independent), and
//! the set goes through [`fleetmap_slam::alignment::select_consistent_keeping`] (PCM). Only an
//! accepted maximum clique aligns the robot; a refusal (too few consistent candidates, or two
//! different cliques of the same size) leaves it — or makes it — unaligned. A clique needs
//! [`fleetmap_slam::alignment::PcmConfig::min_clique_size`] (3) members unless it holds a
//! *conclusive* landmark alignment ([`StoredCandidate::conclusive`], from
//! [`fleetmap_slam::alignment::LandmarkAlignmentConfig::conclusive_log10_nfa`]): the candidates
//! of one pair are re-found as the maps grow, so three of them are persistence, not
//! independent sources, and two robots whose maps stop growing after one strong alignment
//! would otherwise never be merged (15 of 40 simulated pairs before this rule). The candidate the
//! current decision accepted, if still usable, is the *incumbent*: a tie between maximum
//! cliques goes to the ones that hold it, so a robot stays aligned while its candidates drift
//! apart slowly (they are made at different times from maps that moved in between), and loses
//! its alignment to a larger clique, or to a tie it is not part of. There is no
//! forced merge: a robot whose map never overlaps another's stays unaligned.
//!
//! The accepted `world_from_b` is the *newest member* of the clique (its composed estimate
//! and covariance) — the newest landmark alignment if the clique holds one (its inliers are
//! what links the robots' landmarks), else the newest sighting pair (a robot aligned by
//! sightings alone is placed in the world frame, but its landmarks join no other robot's
//! until a landmark alignment is accepted too) — not PCM's fused estimate: successive alignments of a growing map against
//! the same reference share most of their landmarks, so they are far from independent and
//! fusing them would count the same data many times over. PCM's role here is the gate — a
//! candidate that disagrees with the consistent majority never moves the transform. The
//! newest member's inliers are the robot's correspondences (if it is a landmark candidate).
//!
//! A robot's new epoch (restart without state: a new map frame) drops its candidates and every
//! candidate that used it as the reference ([`Aligner::reset_robot`]).
//!
//! # Fused landmarks ([`fuse_world`])
//! Each aligned robot's entries are brought into the world frame exactly
//! ([`information_to_world`]); the transform's own uncertainty is reported but not folded into
//! the landmarks. Landmarks of different robots are joined into one fused landmark by these
//! correspondences:
//! - the inliers of each aligned robot's accepted candidate (a landmark of `b` matched to a
//!   landmark of its reference `r` joins that landmark's fused estimate);
//! - with [`AlignmentConfig::known_ids`], equal [`fleetmap_proto::IdScope::Global`] ids of
//!   aligned robots.
//!
//! Clusters are the connected components of those links (union–find, links taken in a fixed
//! order), with one restriction: a cluster never holds two landmarks of the same robot (the
//! robot itself says they are distinct), so a link that would join two such clusters is
//! skipped. A cluster's information is the sum of its members' world-frame information,
//! summed in (robot id, key) order: each robot's latest entry counts exactly once, and the
//! result is the same for every delivery order of the messages that led to the same stored
//! state. An unaligned robot's landmarks are never in the merged map; they are served in its
//! own layer, in its own frame.
//!
//! # Order independence
//! Everything here is a function of the stored state (latest entry per robot and landmark),
//! the candidates and `now_s`: robots are visited in id order, landmark sets in key order, and
//! the RNG that `align_landmarks` uses to sample pairs of large sets is seeded from the robots'
//! ids and map generations. Two servers that received the same messages in different orders
//! before each poll hold the same candidates and serve the identical map. A message that
//! arrives after a poll instead of before it can change what that poll saw; the candidates
//! then differ in history, not in the rule.
//!
//! # Grid
//! Occupancy-grid alignment runs in [`crate::grid_alignment`] on the same references and
//! hands its accepted results to [`Aligner::add_candidate`] as
//! [`CandidateKind::Grid`] candidates, decided by PCM with the rest. When a clique holds
//! both, the newest landmark alignment is the accepted member (its inliers link landmarks),
//! then the newest grid alignment, then the newest sighting. An aligned robot's tiles are
//! merged in the world frame ([`crate::grid::GridStore::place_robot`]).

use std::collections::BTreeMap;

use fleetmap_slam::alignment::se2::compose_with_covariance;
use fleetmap_slam::alignment::{
    AlignmentOutcome, CandidateKind, KindTally, LandmarkAlignmentConfig, PcmConfig, RefusalReason,
    RelativePoseCandidate, align_landmarks, select_consistent_keeping,
};
use fleetmap_slam::estimator::LandmarkEstimate;
use fleetmap_slam::geometry::Pose2;
use nalgebra::{Matrix2, Matrix3, Vector2};
use rand::SeedableRng;

use crate::core::FusedEstimate;

/// How robots' map frames relate to the world frame.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum StartPoseMode {
    /// Every robot starts at a known pose: its map frame is the world frame.
    #[default]
    Known,
    /// Robots start at unknown poses: `world_from_robot` is estimated (see the module docs).
    Estimate,
}

/// Settings of the [`Aligner`].
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentConfig {
    /// Least time between two alignment attempts of one robot \[s\]. Default 1 s.
    pub interval_s: f64,
    /// Sets smaller than this are not aligned. Default 6.
    pub min_landmarks: usize,
    /// Candidates kept per robot (the oldest dropped first). Default 32.
    pub max_candidates_per_robot: usize,
    /// Whether `IdScope::Global` ids are shared across robots and link landmarks (besides
    /// the alignment's inliers). Default `false`: every id is robot-local.
    pub known_ids: bool,
    /// Settings of `align_landmarks`.
    pub landmarks: LandmarkAlignmentConfig,
    /// Settings of `select_consistent`.
    pub pcm: PcmConfig,
    /// Seed mixed into the RNG of `align_landmarks` (used for sets over 35 landmarks).
    pub seed: u64,
    /// When and how robots' occupancy grids are aligned ([`crate::grid_alignment`]).
    pub grid: crate::grid_alignment::GridAlignmentSettings,
}

impl Default for AlignmentConfig {
    fn default() -> Self {
        Self {
            interval_s: 1.0,
            min_landmarks: 6,
            max_candidates_per_robot: 32,
            known_ids: false,
            landmarks: LandmarkAlignmentConfig::default(),
            pcm: PcmConfig::default(),
            seed: 0x5eed_a11e,
            grid: crate::grid_alignment::GridAlignmentSettings::default(),
        }
    }
}

/// A landmark of one robot: its id and id space.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct LandmarkKey {
    /// `true` for an `IdScope::Global` id.
    pub global: bool,
    /// The id.
    pub id: u32,
}

impl LandmarkKey {
    /// The key of a landmark of `scope`.
    pub fn new(scope: fleetmap_proto::IdScope, id: u32) -> Self {
        Self { global: scope == fleetmap_proto::IdScope::Global, id }
    }
}

/// `(Λ_w, η_w)`: information `(Λ_r, η_r)` about a point in the robot frame, expressed in the
/// world frame, for `x_w = R x_r + t` (`world_from_robot = (t, θ)`, `R = R(θ)`).
///
/// `Λ_w = R Λ_r Rᵀ` and `η_w = Λ_w (R μ_r + t)` with `μ_r = Λ_r⁻¹ η_r`; the latter is computed
/// as `R η_r + Λ_w t` (equal, since `Λ_w R μ_r = R Λ_r μ_r`), which needs no inverse and is
/// exact also for singular `Λ_r` (a zero `Λ_r` stays zero: a retraction stays a retraction).
pub fn information_to_world(
    world_from_robot: &Pose2,
    information: [f64; 4],
    information_vector: [f64; 2],
) -> ([f64; 4], [f64; 2]) {
    let (s, c) = world_from_robot.theta.sin_cos();
    let r = Matrix2::new(c, -s, s, c);
    let l = Matrix2::new(information[0], information[1], information[2], information[3]);
    let lw = r * l * r.transpose();
    let t = Vector2::new(world_from_robot.x, world_from_robot.y);
    let ew = r * Vector2::new(information_vector[0], information_vector[1]) + lw * t;
    ([lw[(0, 0)], lw[(0, 1)], lw[(1, 0)], lw[(1, 1)]], [ew.x, ew.y])
}

/// One robot's landmarks as [`Aligner::poll`] and [`fuse_world`] see them.
#[derive(Debug, Clone, Default)]
pub struct RobotLandmarks {
    /// Robot id.
    pub id: String,
    /// Counts changes of the robot's entries (any change gives a larger number).
    pub generation: u64,
    /// Live entries with a well-defined mean, by key: `(key, Λ, η, estimate)`.
    pub landmarks: Vec<(LandmarkKey, FusedEstimate)>,
}

impl RobotLandmarks {
    fn estimates(&self) -> Vec<LandmarkEstimate> {
        self.landmarks
            .iter()
            .zip(0u32..)
            .map(|((_, e), index)| LandmarkEstimate {
                id: index,
                mean: Vector2::new(e.mean_m[0], e.mean_m[1]),
                cov: Matrix2::new(e.cov_m2[0], e.cov_m2[1], e.cov_m2[1], e.cov_m2[2]),
            })
            .collect()
    }
}

/// One piece of evidence about `reference_from_robot`.
#[derive(Debug, Clone, PartialEq)]
pub struct StoredCandidate {
    /// Index of the reference robot.
    pub reference: u32,
    /// The estimate: maps the robot's frame into the reference's.
    pub reference_from_robot: Pose2,
    /// Its covariance over `[x, y, θ]`.
    pub covariance: Matrix3<f64>,
    /// Where it came from.
    pub kind: CandidateKind,
    /// Increases with every stored candidate (newer is larger).
    pub serial: u64,
    /// When it was stored \[s\].
    pub created_s: f64,
    /// Inlier correspondences `(reference's landmark, robot's landmark)` (landmark candidates).
    pub inliers: Vec<(LandmarkKey, LandmarkKey)>,
    /// `log₁₀ NFA` of a landmark alignment (how meaningful it is; lower is stronger).
    pub log10_nfa: Option<f64>,
    /// Whether PCM may accept it without agreeing candidates
    /// ([`fleetmap_slam::alignment::RelativePoseCandidate::conclusive`]). Never for a sighting.
    pub conclusive: bool,
}

/// The current alignment of one robot.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentStatus {
    /// Whether `world_from_robot` is accepted.
    pub aligned: bool,
    /// Whether this robot is the anchor (its frame is the world frame).
    pub anchor: bool,
    /// The accepted transform (identity while unaligned).
    pub world_from_robot: Pose2,
    /// Its covariance over `[x, y, θ]` (zero for the anchor and while unaligned).
    pub covariance: Matrix3<f64>,
    /// Candidates accepted into and rejected from the last PCM decision, per kind.
    pub tally: KindTally,
    /// The reference robot of the accepted (newest clique) candidate.
    pub reference: Option<u32>,
    /// [`StoredCandidate::serial`] of the accepted candidate, if it is a landmark, grid or
    /// [`Aligner::add_candidate`] one (`None` for a sighting candidate).
    pub accepted_serial: Option<u64>,
    /// The kind of the accepted candidate.
    pub accepted_kind: Option<CandidateKind>,
    /// Server time when `aligned`, the transform or the tally last changed \[s\].
    pub last_changed_s: Option<f64>,
    /// Candidates stored.
    pub candidates: usize,
    /// Alignment attempts (calls of `align_landmarks`) and how many of them were refused.
    pub attempts: u64,
    /// Refused attempts.
    pub refusals: u64,
    /// Refused attempts by reason, in [`RefusalCounts`]' order.
    pub refusals_by_reason: RefusalCounts,
}

/// Refused landmark alignments by [`RefusalReason`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RefusalCounts {
    /// No hypothesis could be formed.
    pub no_hypothesis: u64,
    /// The best hypothesis had too few inliers.
    pub too_few_inliers: u64,
    /// The best hypothesis could be chance agreement.
    pub not_significant: u64,
    /// A distinct rival explained the data nearly as well.
    pub ambiguous: u64,
}

impl RefusalCounts {
    fn count(&mut self, reason: &RefusalReason) {
        let counter = match reason {
            RefusalReason::NoHypothesis => &mut self.no_hypothesis,
            RefusalReason::TooFewInliers { .. } => &mut self.too_few_inliers,
            RefusalReason::NotSignificant { .. } => &mut self.not_significant,
            RefusalReason::Ambiguous { .. } => &mut self.ambiguous,
        };
        *counter += 1;
    }
}

impl AlignmentStatus {
    /// The status of every robot in `Known` mode: aligned, identity, zero covariance.
    pub fn known() -> Self {
        Self { aligned: true, ..Self::unaligned() }
    }

    pub(crate) fn unaligned() -> Self {
        Self {
            aligned: false,
            anchor: false,
            world_from_robot: Pose2::identity(),
            covariance: Matrix3::zeros(),
            tally: KindTally::default(),
            reference: None,
            accepted_serial: None,
            accepted_kind: None,
            last_changed_s: None,
            candidates: 0,
            attempts: 0,
            refusals: 0,
            refusals_by_reason: RefusalCounts::default(),
        }
    }

    /// The status the decision depends on, for change detection.
    fn decision(&self) -> (bool, [f64; 3], [f64; 9], KindTally, Option<u64>, Option<CandidateKind>) {
        let p = self.world_from_robot;
        let c: [f64; 9] = self.covariance.as_slice().try_into().expect("3×3");
        (self.aligned, [p.x, p.y, p.theta], c, self.tally, self.accepted_serial, self.accepted_kind)
    }
}

/// Why [`Aligner::add_candidate`] refused a candidate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CandidateError {
    /// The robot or reference index is unknown, or they are the same robot.
    #[error("candidate between robots {robot} and {reference}: {reason}")]
    Robots {
        /// Robot index.
        robot: u32,
        /// Reference index.
        reference: u32,
        /// What is wrong.
        reason: &'static str,
    },
    /// Non-finite pose, or covariance not symmetric positive definite.
    #[error("invalid candidate: {0}")]
    Invalid(String),
    /// A robot id the server does not know.
    #[error("unknown robot: {0}")]
    UnknownRobot(String),
    /// The server runs in `Known` start-pose mode: frames are not estimated.
    #[error("start poses are known: alignment candidates are not used")]
    KnownMode,
}

/// What an attempt saw: the robot's generation and `(reference, generation, transform
/// version)` of each reference. An attempt is repeated only when this changed.
type AttemptKey = (u64, Vec<(u32, u64, u64)>);

#[derive(Debug, Clone)]
struct RobotAlignment {
    candidates: Vec<StoredCandidate>,
    /// Candidates from mutual robot-robot sightings, replaced as a whole
    /// ([`Aligner::set_sighting_candidates`]), in (stamp, reference id) order.
    sightings: Vec<StoredCandidate>,
    status: AlignmentStatus,
    last_attempt_s: f64,
    /// What the last attempt saw: own generation and `(reference, generation, transform
    /// version)` of each reference.
    attempted: Option<AttemptKey>,
    /// Increases whenever `status`'s decision changes.
    status_version: u64,
}

impl RobotAlignment {
    fn new() -> Self {
        Self {
            candidates: Vec::new(),
            sightings: Vec::new(),
            status: AlignmentStatus::unaligned(),
            last_attempt_s: f64::NEG_INFINITY,
            attempted: None,
            status_version: 0,
        }
    }
}

/// Alignment state of the whole fleet. See the [module docs](self).
#[derive(Debug, Clone)]
pub struct Aligner {
    config: AlignmentConfig,
    anchor: Option<u32>,
    robots: Vec<RobotAlignment>,
    next_serial: u64,
    /// Candidates refused by [`Self::add_candidate`].
    refused_candidates: u64,
    /// Errors of `align_landmarks` / `select_consistent` (invalid input that got through).
    errors: u64,
    /// Candidates changed since the last decision (so the next poll decides again).
    undecided: bool,
}

impl Aligner {
    /// No robots yet.
    pub fn new(config: AlignmentConfig) -> Self {
        Self {
            config,
            anchor: None,
            robots: Vec::new(),
            next_serial: 0,
            refused_candidates: 0,
            errors: 0,
            undecided: false,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &AlignmentConfig {
        &self.config
    }

    /// The anchor robot's index, once known.
    pub fn anchor(&self) -> Option<u32> {
        self.anchor
    }

    /// Registers robot `index` (indices are dense, in order of arrival); `anchor` makes it the
    /// anchor if there is none yet.
    pub fn add_robot(&mut self, index: u32, anchor: bool, now_s: f64) {
        let i = index as usize;
        if self.robots.len() <= i {
            self.robots.resize_with(i + 1, RobotAlignment::new);
        }
        if anchor && self.anchor.is_none() {
            self.anchor = Some(index);
            let status = &mut self.robots[i].status;
            status.aligned = true;
            status.anchor = true;
            status.last_changed_s = Some(now_s);
        }
    }

    /// The status of robot `index`.
    pub fn status(&self, index: u32) -> Option<&AlignmentStatus> {
        self.robots.get(index as usize).map(|r| &r.status)
    }

    /// The candidates stored for robot `index`.
    pub fn candidates(&self, index: u32) -> &[StoredCandidate] {
        self.robots.get(index as usize).map_or(&[], |r| &r.candidates)
    }

    /// Counts a candidate refused before it reached [`Self::add_candidate`].
    pub fn count_refused(&mut self) {
        self.refused_candidates += 1;
    }

    /// Candidates refused by [`Self::add_candidate`], and internal alignment errors.
    pub fn error_counts(&self) -> (u64, u64) {
        (self.refused_candidates, self.errors)
    }

    /// Robot `index` restarted (new epoch, new map frame): drops its candidates and every
    /// candidate with it as the reference. The anchor stays the anchor (its new frame is the
    /// world frame).
    pub fn reset_robot(&mut self, index: u32, now_s: f64) {
        let Some(state) = self.robots.get_mut(index as usize) else { return };
        self.undecided = true;
        state.candidates.clear();
        state.sightings.clear();
        state.attempted = None;
        state.last_attempt_s = f64::NEG_INFINITY;
        for (i, other) in self.robots.iter_mut().enumerate() {
            other.candidates.retain(|c| c.reference != index);
            other.sightings.retain(|c| c.reference != index);
            if i != index as usize {
                other.attempted = None;
            }
        }
        // The anchor's transform is identity whatever its map; everyone else is re-decided
        // at the next poll. Bump the anchor's transform version so its dependants retry.
        if self.anchor == Some(index) {
            let state = &mut self.robots[index as usize];
            state.status_version += 1;
            state.status.last_changed_s = Some(now_s);
        }
    }

    /// Adds a candidate `reference_from_robot` from another source (grid matching, a sighting).
    /// It is validated (finite pose, symmetric positive-definite covariance); an invalid one is
    /// refused, counted, and changes nothing. The robot is re-decided at the next poll.
    pub fn add_candidate(
        &mut self,
        now_s: f64,
        robot: u32,
        reference: u32,
        candidate: &RelativePoseCandidate,
    ) -> Result<(), CandidateError> {
        let result = self.check_candidate(robot, reference, candidate);
        if let Err(e) = result {
            self.refused_candidates += 1;
            return Err(e);
        }
        self.store(
            robot,
            StoredCandidate {
                reference,
                reference_from_robot: candidate.a_from_b,
                covariance: candidate.covariance,
                kind: candidate.kind,
                serial: 0,
                created_s: now_s,
                inliers: Vec::new(),
                log10_nfa: None,
                conclusive: candidate.conclusive,
            },
        );
        Ok(())
    }

    /// Replaces robot `robot`'s sighting candidates by `candidates`: `(reference,
    /// reference_from_robot, stamp_s)` of each mutual sighting pair, in the caller's
    /// deterministic order (stamp, then reference id). Invalid ones are refused and counted
    /// like in [`Self::add_candidate`]; nothing is stored for the anchor or an unknown robot.
    /// The robot is re-decided at the next poll if the set changed.
    pub fn set_sighting_candidates(&mut self, robot: u32, candidates: &[(u32, RelativePoseCandidate, f64)]) {
        if robot as usize >= self.robots.len() || Some(robot) == self.anchor {
            return;
        }
        let mut next = Vec::with_capacity(candidates.len());
        for (reference, candidate, stamp_s) in candidates {
            if self.check_candidate(robot, *reference, candidate).is_err() {
                self.refused_candidates += 1;
                continue;
            }
            next.push(StoredCandidate {
                reference: *reference,
                reference_from_robot: candidate.a_from_b,
                covariance: candidate.covariance,
                kind: CandidateKind::Sighting,
                serial: next.len() as u64,
                created_s: *stamp_s,
                inliers: Vec::new(),
                log10_nfa: None,
                // One encounter is never enough on its own (MR.CLAM dataset 9, sightings.rs).
                conclusive: false,
            });
        }
        let state = &mut self.robots[robot as usize];
        if state.sightings != next {
            state.sightings = next;
            self.undecided = true;
        }
    }

    fn check_candidate(
        &self,
        robot: u32,
        reference: u32,
        candidate: &RelativePoseCandidate,
    ) -> Result<(), CandidateError> {
        let n = self.robots.len() as u32;
        if robot >= n || reference >= n {
            return Err(CandidateError::Robots { robot, reference, reason: "unknown robot" });
        }
        if robot == reference {
            return Err(CandidateError::Robots {
                robot,
                reference,
                reason: "a robot cannot reference itself",
            });
        }
        if Some(robot) == self.anchor {
            return Err(CandidateError::Robots { robot, reference, reason: "the anchor is not aligned" });
        }
        if !candidate.a_from_b.is_finite() {
            return Err(CandidateError::Invalid("non-finite pose".into()));
        }
        let c = &candidate.covariance;
        let scale = c.abs().max();
        if c.iter().any(|v| !v.is_finite())
            || (c - c.transpose()).abs().max() > 1e-9 * scale
            || c.cholesky().is_none()
        {
            return Err(CandidateError::Invalid(
                "covariance is not finite, symmetric positive definite".into(),
            ));
        }
        Ok(())
    }

    fn store(&mut self, robot: u32, mut candidate: StoredCandidate) {
        candidate.serial = self.next_serial;
        self.next_serial += 1;
        self.undecided = true;
        let max = self.config.max_candidates_per_robot.max(1);
        let state = &mut self.robots[robot as usize];
        // A landmark alignment that links exactly the same landmarks to the same reference as
        // a stored one is the same evidence again (the pair is re-tried whenever either map or
        // the reference's transform changes, and the result often does not): it replaces the
        // old one instead of joining it, or PCM would count one alignment as agreeing sources.
        // If the old one was the accepted candidate, the new one is (it is the same evidence).
        if candidate.kind == CandidateKind::Landmarks && !candidate.inliers.is_empty() {
            candidate.inliers.sort_unstable();
            let same = |c: &StoredCandidate| {
                c.kind == CandidateKind::Landmarks
                    && c.reference == candidate.reference
                    && c.inliers == candidate.inliers
            };
            if let Some(accepted) = state.status.accepted_serial
                && state.candidates.iter().any(|c| c.serial == accepted && same(c))
            {
                state.status.accepted_serial = Some(candidate.serial);
            }
            state.candidates.retain(|c| !same(c));
        }
        let list = &mut state.candidates;
        list.push(candidate);
        if list.len() > max {
            let excess = list.len() - max;
            list.drain(..excess);
        }
    }

    /// Whether robot `b`'s alignment leads through robot `through` (or is `through`).
    fn depends_on(&self, b: u32, through: u32) -> bool {
        let mut current = Some(b);
        for _ in 0..=self.robots.len() {
            match current {
                Some(r) if r == through => return true,
                Some(r) if Some(r) == self.anchor => return false,
                Some(r) => current = self.robots[r as usize].status.reference,
                None => return false,
            }
        }
        true // a cycle: treat as dependent
    }

    /// References usable for robot `b`: aligned, not `b`, not aligned through `b`.
    fn references(&self, b: u32) -> Vec<u32> {
        (0..self.robots.len() as u32)
            .filter(|&r| r != b && self.robots[r as usize].status.aligned && !self.depends_on(r, b))
            .collect()
    }

    /// The robots robot `b` can be aligned against now (aligned, not `b`, not aligned through
    /// `b`), each with its transform version (which changes whenever its decision does), in
    /// index order; empty for the anchor.
    pub fn usable_references(&self, b: u32) -> Vec<(u32, u64)> {
        if Some(b) == self.anchor || b as usize >= self.robots.len() {
            return Vec::new();
        }
        self.references(b).into_iter().map(|r| (r, self.robots[r as usize].status_version)).collect()
    }

    /// Whether some robot is waiting for its rate limit to pass (a poll at a later `now_s`
    /// would attempt an alignment): the shell should poll again.
    pub fn pending(&self, robots: &[RobotLandmarks]) -> bool {
        (0..self.robots.len() as u32).any(|b| self.wants_attempt(b, robots).is_some())
    }

    /// The attempt key if robot `b` should be attempted once its rate limit allows.
    fn wants_attempt(&self, b: u32, robots: &[RobotLandmarks]) -> Option<AttemptKey> {
        if Some(b) == self.anchor || self.anchor.is_none() {
            return None;
        }
        let own = robots.get(b as usize)?;
        if own.landmarks.len() < self.config.min_landmarks {
            return None;
        }
        let refs: Vec<(u32, u64, u64)> = self
            .references(b)
            .into_iter()
            .filter(|&r| {
                robots.get(r as usize).is_some_and(|l| l.landmarks.len() >= self.config.min_landmarks)
            })
            .map(|r| (r, robots[r as usize].generation, self.robots[r as usize].status_version))
            .collect();
        if refs.is_empty() {
            return None;
        }
        let key = (own.generation, refs);
        (self.robots[b as usize].attempted.as_ref() != Some(&key)).then_some(key)
    }

    /// Runs due alignments and re-decides every robot (see the module docs). `robots` is
    /// indexed like the robots registered with [`Self::add_robot`]. Returns whether any
    /// robot's status changed.
    pub fn poll(&mut self, now_s: f64, robots: &[RobotLandmarks]) -> bool {
        let mut order: Vec<u32> = (0..self.robots.len().min(robots.len()) as u32).collect();
        order.sort_by(|&a, &b| robots[a as usize].id.cmp(&robots[b as usize].id));
        let mut changed = false;
        for &b in &order {
            if now_s - self.robots[b as usize].last_attempt_s >= self.config.interval_s
                && let Some(key) = self.wants_attempt(b, robots)
            {
                self.attempt(now_s, b, &key.1, robots);
                let state = &mut self.robots[b as usize];
                state.attempted = Some(key);
                state.last_attempt_s = now_s;
            }
        }
        if !std::mem::take(&mut self.undecided) {
            return false;
        }
        // A robot's decision depends on its references' transforms: repeat until nothing
        // moves (at most one pass per robot along a chain of references, plus one).
        for _ in 0..=order.len() {
            let mut pass_changed = false;
            for &b in &order {
                pass_changed |= self.decide(now_s, b);
            }
            changed |= pass_changed;
            if !pass_changed {
                break;
            }
        }
        changed
    }

    /// Aligns robot `b` against every reference in `refs`.
    fn attempt(&mut self, now_s: f64, b: u32, refs: &[(u32, u64, u64)], robots: &[RobotLandmarks]) {
        let own = &robots[b as usize];
        let set_b = own.estimates();
        // References in id order: the candidates' serials (and so which is newest) must not
        // depend on the order robots were first seen in.
        let mut refs = refs.to_vec();
        refs.sort_by(|x, y| robots[x.0 as usize].id.cmp(&robots[y.0 as usize].id));
        for (r, generation_r, _) in refs {
            let reference = &robots[r as usize];
            let set_r = reference.estimates();
            let seed = mix(&[
                self.config.seed,
                hash_str(&reference.id),
                hash_str(&own.id),
                generation_r,
                own.generation,
            ]);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            self.robots[b as usize].status.attempts += 1;
            match align_landmarks(&set_r, &set_b, &self.config.landmarks, &mut rng) {
                Ok(AlignmentOutcome::Aligned(a)) => {
                    let inliers = a
                        .inliers
                        .iter()
                        .map(|c| (reference.landmarks[c.index_a].0, own.landmarks[c.index_b].0))
                        .collect();
                    self.store(
                        b,
                        StoredCandidate {
                            reference: r,
                            reference_from_robot: a.a_from_b,
                            covariance: a.covariance,
                            kind: CandidateKind::Landmarks,
                            serial: 0,
                            created_s: now_s,
                            inliers,
                            log10_nfa: Some(a.statistics.best_log10_nfa),
                            conclusive: a.conclusive,
                        },
                    );
                }
                Ok(AlignmentOutcome::Refused(refusal)) => {
                    let status = &mut self.robots[b as usize].status;
                    status.refusals += 1;
                    status.refusals_by_reason.count(&refusal.reason);
                }
                Err(_) => self.errors += 1,
            }
        }
    }

    /// Re-decides robot `b` from its candidates; returns whether its status changed.
    fn decide(&mut self, now_s: f64, b: u32) -> bool {
        if Some(b) == self.anchor {
            return false;
        }
        let refs = self.references(b);
        let state = &self.robots[b as usize];
        // Each usable candidate, and whether it is from the stored list (landmark, grid, added)
        // rather than the sighting set.
        let mut usable: Vec<(&StoredCandidate, bool)> = Vec::new();
        let mut composed = Vec::new();
        let listed = state.candidates.iter().map(|c| (c, true));
        for (c, from_list) in listed.chain(state.sightings.iter().map(|c| (c, false))) {
            if refs.binary_search(&c.reference).is_err() {
                continue;
            }
            let r = &self.robots[c.reference as usize].status;
            let (world_from_b, cov) = compose_with_covariance(
                &r.world_from_robot,
                &r.covariance,
                &c.reference_from_robot,
                &c.covariance,
            );
            composed.push(RelativePoseCandidate {
                a_from_b: world_from_b,
                covariance: cov,
                kind: c.kind,
                tag: usable.len() as u64,
                conclusive: c.conclusive,
            });
            usable.push((c, from_list));
        }
        // The stored candidate the current decision accepted, if it is still usable: it wins
        // ties between maximum cliques (see `select_consistent_keeping`).
        let incumbent = state
            .status
            .aligned
            .then_some(state.status.accepted_serial)
            .flatten()
            .and_then(|serial| usable.iter().position(|(c, from_list)| *from_list && c.serial == serial));
        let mut next = AlignmentStatus::unaligned();
        if !composed.is_empty() {
            match select_consistent_keeping(&composed, &self.config.pcm, incumbent) {
                Ok(outcome) => {
                    next.tally = outcome.tally;
                    if outcome.accepted().is_some() {
                        // The newest landmark alignment (by serial) if the clique has one,
                        // since its inliers link the robots' landmarks; else the newest grid
                        // alignment; else the newest sighting (by stamp), which links none.
                        let rank = |k: usize| {
                            let (c, from_list) = usable[k];
                            let kind = match c.kind {
                                CandidateKind::Landmarks => 2,
                                CandidateKind::Grid => 1,
                                CandidateKind::Sighting => 0,
                            };
                            if from_list { (kind, 0.0, c.serial) } else { (kind, c.created_s, c.serial) }
                        };
                        let newest = outcome.clique.iter().copied().max_by(|&i, &j| {
                            let (x, y) = (rank(i), rank(j));
                            x.0.cmp(&y.0).then(x.1.total_cmp(&y.1)).then(x.2.cmp(&y.2))
                        });
                        if let Some(k) = newest {
                            let (c, from_list) = usable[k];
                            next.aligned = true;
                            next.world_from_robot = composed[k].a_from_b;
                            next.covariance = composed[k].covariance;
                            next.reference = Some(c.reference);
                            next.accepted_serial = from_list.then_some(c.serial);
                            next.accepted_kind = Some(c.kind);
                        }
                    }
                }
                Err(_) => self.errors += 1,
            }
        }
        let state = &mut self.robots[b as usize];
        next.candidates = state.candidates.len() + state.sightings.len();
        next.attempts = state.status.attempts;
        next.refusals = state.status.refusals;
        next.refusals_by_reason = state.status.refusals_by_reason;
        let changed = next.decision() != state.status.decision();
        next.last_changed_s = if changed { Some(now_s) } else { state.status.last_changed_s };
        if changed {
            state.status_version += 1;
        }
        state.status = next;
        changed
    }

    /// Correspondences of the accepted candidates: `(robot, its key, reference, reference's
    /// key)` for every aligned robot whose accepted candidate is a landmark alignment.
    pub fn correspondences(&self) -> Vec<(u32, LandmarkKey, u32, LandmarkKey)> {
        let mut out = Vec::new();
        for (b, state) in self.robots.iter().enumerate() {
            let (true, Some(serial)) = (state.status.aligned, state.status.accepted_serial) else { continue };
            if let Some(c) = state.candidates.iter().find(|c| c.serial == serial) {
                out.extend(c.inliers.iter().map(|&(key_r, key_b)| (b as u32, key_b, c.reference, key_r)));
            }
        }
        out
    }
}

/// A fused landmark of the merged (world-frame) map.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldLandmark {
    /// Members `(robot index, key)`, in (robot id, key) order.
    pub members: Vec<(u32, LandmarkKey)>,
    /// The summed world-frame information and what it implies.
    pub estimate: FusedEstimate,
}

/// Fuses the landmarks of the aligned robots into world-frame clusters (see the module docs).
/// `aligned[i]` is robot `i`'s accepted `world_from_robot`, `None` if unaligned; `robots[i]`
/// its landmarks; `links` the correspondences `(robot, key, robot, key)`.
pub fn fuse_world(
    robots: &[RobotLandmarks],
    aligned: &[Option<Pose2>],
    links: &[(u32, LandmarkKey, u32, LandmarkKey)],
    known_ids: bool,
) -> Vec<WorldLandmark> {
    // Nodes: every landmark of every aligned robot, in (robot id, key) order.
    let mut order: Vec<u32> = (0..robots.len() as u32).filter(|&i| aligned[i as usize].is_some()).collect();
    order.sort_by(|&a, &b| robots[a as usize].id.cmp(&robots[b as usize].id));
    let mut nodes: Vec<(u32, LandmarkKey)> = Vec::new();
    let mut index: BTreeMap<(u32, LandmarkKey), usize> = BTreeMap::new();
    for &r in &order {
        for (key, _) in &robots[r as usize].landmarks {
            index.insert((r, *key), nodes.len());
            nodes.push((r, *key));
        }
    }
    let rank = |r: u32| order.binary_search_by(|&o| robots[o as usize].id.cmp(&robots[r as usize].id)).ok();

    // Links between existing nodes, in a fixed order.
    let mut edges: Vec<(usize, usize)> = links
        .iter()
        .filter_map(|&(a, ka, b, kb)| Some((*index.get(&(a, ka))?, *index.get(&(b, kb))?)))
        .map(|(i, j)| (i.min(j), i.max(j)))
        .collect();
    if known_ids {
        let mut by_id: BTreeMap<u32, Vec<usize>> = BTreeMap::new();
        for (i, (_, key)) in nodes.iter().enumerate() {
            if key.global {
                by_id.entry(key.id).or_default().push(i);
            }
        }
        for members in by_id.values() {
            edges.extend(members.windows(2).map(|w| (w[0], w[1])));
        }
    }
    edges.sort_unstable();
    edges.dedup();

    // Union–find; each root keeps its robots (ranks, sorted) to refuse same-robot merges.
    let mut parent: Vec<usize> = (0..nodes.len()).collect();
    let mut robots_of: Vec<Vec<usize>> =
        nodes.iter().map(|&(r, _)| vec![rank(r).expect("aligned robot")]).collect();
    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for (i, j) in edges {
        let (ri, rj) = (find(&mut parent, i), find(&mut parent, j));
        if ri == rj || robots_of[ri].iter().any(|r| robots_of[rj].binary_search(r).is_ok()) {
            continue;
        }
        let (keep, gone) = (ri.min(rj), ri.max(rj));
        parent[gone] = keep;
        let moved = std::mem::take(&mut robots_of[gone]);
        robots_of[keep].extend(moved);
        robots_of[keep].sort_unstable();
    }

    let mut clusters: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for i in 0..nodes.len() {
        let root = find(&mut parent, i);
        clusters.entry(root).or_default().push(i);
    }
    let estimate_of = |(r, key): (u32, LandmarkKey)| {
        let l = &robots[r as usize].landmarks;
        l[l.binary_search_by(|(k, _)| k.cmp(&key)).expect("node exists")].1
    };
    let mut out = Vec::with_capacity(clusters.len());
    for members in clusters.into_values() {
        let (mut information, mut eta) = ([0.0_f64; 4], [0.0_f64; 2]);
        for &m in &members {
            let (r, _) = nodes[m];
            let e = estimate_of(nodes[m]);
            let pose = aligned[r as usize].expect("aligned robot");
            let (lw, ew) = information_to_world(&pose, e.information, e.information_vector);
            for (s, v) in information.iter_mut().zip(lw) {
                *s += v;
            }
            for (s, v) in eta.iter_mut().zip(ew) {
                *s += v;
            }
        }
        if let Some(estimate) = FusedEstimate::solve(information, eta, members.len() as u32) {
            out.push(WorldLandmark { members: members.iter().map(|&m| nodes[m]).collect(), estimate });
        }
    }
    out
}

/// FNV-1a of a string.
fn hash_str(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// Mixes words into one seed (splitmix64 steps).
fn mix(words: &[u64]) -> u64 {
    words.iter().fold(0x9e37_79b9_7f4a_7c15, |h, &w| {
        let mut z = (h ^ w).wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn solve(l: [f64; 4], e: [f64; 2]) -> [f64; 2] {
        FusedEstimate::solve(l, e, 1).unwrap().mean_m
    }

    #[test]
    fn information_to_world_matches_transforming_mean_and_covariance() {
        let cases = [
            (Pose2::new(3.0, -2.0, 0.7), [4.0, 1.0, 1.0, 2.0], [1.5, -0.3]),
            (Pose2::new(-10.0, 5.5, -2.9), [100.0, -20.0, -20.0, 9.0], [7.0, 2.0]),
            (Pose2::new(0.0, 0.0, 3.1), [1.0, 0.0, 0.0, 1.0], [0.0, 0.0]),
        ];
        for (pose, l, e) in cases {
            let (lw, ew) = information_to_world(&pose, l, e);
            // Direct: μ_r = Λ_r⁻¹ η_r, Σ_r = Λ_r⁻¹; μ_w = R μ_r + t, Σ_w = R Σ_r Rᵀ; back to
            // information form.
            let sigma_r = Matrix2::new(l[0], l[1], l[2], l[3]).try_inverse().unwrap();
            let mu_r = sigma_r * Vector2::new(e[0], e[1]);
            let r = Matrix2::new(pose.theta.cos(), -pose.theta.sin(), pose.theta.sin(), pose.theta.cos());
            let mu_w = r * mu_r + Vector2::new(pose.x, pose.y);
            let lambda_w = (r * sigma_r * r.transpose()).try_inverse().unwrap();
            let eta_w = lambda_w * mu_w;
            let scale = lambda_w.abs().max();
            for (got, want) in lw.iter().zip(lambda_w.transpose().as_slice()) {
                assert!((got - want).abs() <= 1e-12 * scale, "Λ_w {lw:?} vs {lambda_w}");
            }
            for (got, want) in ew.iter().zip(eta_w.as_slice()) {
                assert!((got - want).abs() <= 1e-9 * eta_w.abs().max().max(1.0), "η_w {ew:?} vs {eta_w}");
            }
            let mean = solve(lw, ew);
            assert!((mean[0] - mu_w.x).abs() < 1e-9 && (mean[1] - mu_w.y).abs() < 1e-9);
        }
        // A retraction stays a retraction.
        assert_eq!(
            information_to_world(&Pose2::new(1.0, 2.0, 0.3), [0.0; 4], [0.0; 2]),
            ([0.0; 4], [0.0; 2])
        );
    }

    fn landmarks(id: &str, points: &[(u32, f64, f64)], generation: u64) -> RobotLandmarks {
        let sigma2: f64 = 0.01;
        RobotLandmarks {
            id: id.into(),
            generation,
            landmarks: points
                .iter()
                .map(|&(k, x, y)| {
                    let l = [1.0 / sigma2, 0.0, 0.0, 1.0 / sigma2];
                    (
                        LandmarkKey { global: false, id: k },
                        FusedEstimate::solve(l, [x / sigma2, y / sigma2], 1).unwrap(),
                    )
                })
                .collect(),
        }
    }

    #[test]
    fn a_cluster_never_holds_two_landmarks_of_one_robot() {
        let a = landmarks("a", &[(1, 0.0, 0.0), (2, 0.1, 0.0)], 1);
        let b = landmarks("b", &[(7, 0.05, 0.0)], 1);
        let key = |id| LandmarkKey { global: false, id };
        // b/7 is linked to both a/1 and a/2: only the first link (in order) is used.
        let links = [(1, key(7), 0, key(1)), (1, key(7), 0, key(2))];
        let world = fuse_world(&[a, b], &[Some(Pose2::identity()), Some(Pose2::identity())], &links, false);
        assert_eq!(world.len(), 2);
        assert_eq!(world[0].members, vec![(0, key(1)), (1, key(7))]);
        assert_eq!(world[1].members, vec![(0, key(2))]);
        assert!((world[0].estimate.mean_m[0] - 0.025).abs() < 1e-12);
    }

    #[test]
    fn unaligned_robots_are_not_in_the_world_map() {
        let a = landmarks("a", &[(1, 0.0, 0.0)], 1);
        let b = landmarks("b", &[(1, 5.0, 0.0)], 1);
        let world = fuse_world(&[a, b], &[Some(Pose2::identity()), None], &[], true);
        assert_eq!(world.len(), 1);
        assert_eq!(world[0].members, vec![(0, LandmarkKey { global: false, id: 1 })]);
    }

    #[test]
    fn known_ids_link_global_landmarks_of_aligned_robots() {
        let mut a = landmarks("a", &[(3, 1.0, 1.0)], 1);
        let mut b = landmarks("b", &[(3, 0.0, 1.0)], 1);
        a.landmarks[0].0.global = true;
        b.landmarks[0].0.global = true;
        let aligned = [Some(Pose2::identity()), Some(Pose2::new(1.0, 0.0, 0.0))];
        let linked = fuse_world(&[a.clone(), b.clone()], &aligned, &[], true);
        assert_eq!(linked.len(), 1);
        assert!((linked[0].estimate.mean_m[0] - 1.0).abs() < 1e-12);
        assert_eq!(fuse_world(&[a, b], &aligned, &[], false).len(), 2);
    }

    #[test]
    fn the_same_alignment_found_again_replaces_the_stored_one() {
        // Twelve landmarks in no symmetric pattern; b sees them from 2 m along x, turned 0.4 rad.
        let points: Vec<(u32, f64, f64)> = (0..12u32)
            .map(|k| {
                let k_f = f64::from(k);
                (k + 1, 3.0 * (1.7 * k_f).sin() + 0.9 * k_f, 4.0 * (0.6 * k_f).cos() + 0.3 * k_f * k_f)
            })
            .collect();
        let a_from_b = Pose2::new(2.0, 0.0, 0.4);
        let in_b: Vec<(u32, f64, f64)> = points
            .iter()
            .map(|&(k, x, y)| {
                let p = a_from_b.inverse_transform_point(&nalgebra::Vector2::new(x, y));
                (100 + k, p.x, p.y)
            })
            .collect();
        let mut aligner = Aligner::new(AlignmentConfig::default());
        aligner.add_robot(0, true, 0.0);
        aligner.add_robot(1, false, 0.0);
        let a = landmarks("a", &points, 1);
        aligner.poll(0.0, &[a.clone(), landmarks("b", &in_b, 1)]);
        assert_eq!(aligner.candidates(1).len(), 1);
        let first = aligner.candidates(1)[0].serial;
        // b's map changed (a new generation) but holds the same landmarks: the pair is tried
        // again, finds the same correspondences, and the result replaces the first.
        aligner.poll(2.0, &[a, landmarks("b", &in_b, 2)]);
        assert_eq!(aligner.status(1).unwrap().attempts, 2);
        let stored = aligner.candidates(1);
        assert_eq!(stored.len(), 1, "{stored:?}");
        assert!(stored[0].serial > first);
        assert_eq!(stored[0].inliers.len(), 12);
    }

    #[test]
    fn add_candidate_refuses_bad_input_and_counts_it() {
        let mut aligner = Aligner::new(AlignmentConfig::default());
        aligner.add_robot(0, true, 0.0);
        aligner.add_robot(1, false, 0.0);
        let good = RelativePoseCandidate {
            a_from_b: Pose2::new(1.0, 2.0, 0.1),
            covariance: Matrix3::identity() * 0.01,
            kind: CandidateKind::Sighting,
            tag: 0,
            conclusive: false,
        };
        let mut nan = good;
        nan.a_from_b.x = f64::NAN;
        let mut indefinite = good;
        indefinite.covariance[(2, 2)] = -1.0;
        assert!(matches!(aligner.add_candidate(0.0, 1, 0, &nan), Err(CandidateError::Invalid(_))));
        assert!(matches!(aligner.add_candidate(0.0, 1, 0, &indefinite), Err(CandidateError::Invalid(_))));
        assert!(matches!(aligner.add_candidate(0.0, 0, 1, &good), Err(CandidateError::Robots { .. })));
        assert!(matches!(aligner.add_candidate(0.0, 1, 5, &good), Err(CandidateError::Robots { .. })));
        assert_eq!(aligner.error_counts().0, 4);
        assert!(aligner.candidates(1).is_empty());
        aligner.add_candidate(0.0, 1, 0, &good).unwrap();
        assert_eq!(aligner.candidates(1).len(), 1);
        // One candidate is below PCM's minimum clique: still unaligned.
        let sets = [landmarks("a", &[], 0), landmarks("b", &[], 0)];
        aligner.poll(1.0, &sets);
        assert!(!aligner.status(1).unwrap().aligned);
        for _ in 0..2 {
            aligner.add_candidate(2.0, 1, 0, &good).unwrap();
        }
        assert!(aligner.poll(3.0, &sets));
        let status = aligner.status(1).unwrap();
        assert!(status.aligned);
        let d = status.world_from_robot.to_vector() - good.a_from_b.to_vector();
        assert!(d.norm() < 1e-12, "{:?}", status.world_from_robot);
        assert_eq!(status.tally.accepted(CandidateKind::Sighting), 3);
        assert_eq!(status.last_changed_s, Some(3.0));
    }
}
