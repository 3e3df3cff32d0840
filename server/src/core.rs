//! The sans-IO fusion core: raw messages in, immutable map versions out.
//!
//! [`ServerCore`] never awaits, never reads a clock (the shell passes `now_s`, seconds on the
//! server's monotonic clock) and knows nothing of zenoh, axum or tokio. The shell feeds it
//! every received sample with [`ServerCore::handle_message`] (or
//! [`ServerCore::handle_keyed_message`]) and asks for a new [`MapVersion`] with
//! [`ServerCore::snapshot`] when it wants to publish one.
//!
//! # Fusion rule
//! Every robot sends its *current* marginal information `(Λ, η)` per landmark (state, not
//! increments; see `agent/src/core.rs`). For each robot and each `(scope, landmark)` the core
//! keeps the entry of the message with the largest `(epoch, seq)` (lexicographic), and only
//! that one, so the result does not depend on delivery order, duplicates, or the loss of
//! superseded messages:
//!
//! - a message with a smaller epoch than the robot's current one is ignored (the agent
//!   restarted without state since); the first message of a larger epoch discards all the
//!   robot's entries of older epochs before it is applied;
//! - an entry replaces the stored one only if its message's `(epoch, seq)` is larger;
//! - a zero-information entry is a retraction: it removes the robot's contribution but is
//!   remembered (a tombstone with its `(epoch, seq)`), so an older entry that arrives late
//!   cannot resurrect the landmark.
//!
//! A [`IdScope::Global`] landmark's fused information is the sum over robots of their live
//! entries, `Λ = Σ Λᵣ`, `η = Σ ηᵣ`, summed in robot-id order (so every delivery order gives
//! bit-identical sums); its mean is `Λ⁻¹η` and its covariance `Λ⁻¹` (a closed-form 2×2 solve;
//! landmarks whose `Λ` is numerically singular are not served). [`IdScope::Local`]
//! landmarks are not fused across robots: each is served on its own as `"<robot>/<landmark>"`.
//!
//! # Unknown start poses
//! With [`CoreConfig::start_pose`] = [`StartPoseMode::Estimate`] the rule above holds per
//! robot frame: the core keeps every robot's entries exactly as above, and
//! [`crate::alignment`] estimates each robot's `world_from_robot` and links matching landmarks
//! across robots. The served map then holds the aligned robots' landmarks in the world frame —
//! each fused landmark the sum of its members' rotated information
//! ([`crate::alignment::information_to_world`]) — and every unaligned robot's landmarks in its
//! own layer and frame. The alignment is polled in [`ServerCore::snapshot`] (rate-limited by
//! `now_s`); [`ServerCore::has_changes`] stays true while an attempt waits for its rate limit.
//! Grids count as evidence too ([`crate::grid_alignment`]: robots' occupancy grids aligned
//! with each other, as candidates for the same decision), and an aligned robot's tiles are
//! merged in the world frame ([`crate::grid::GridStore::place_robot`]); an unaligned robot's
//! tiles are only in its own layer.
//!
//! Fusion is incremental: applying a message only marks the landmarks it touched dirty;
//! [`ServerCore::snapshot`] recomputes those from the stored per-robot entries (a sum over at
//! most the number of robots, exact, no running sums to drift) and serializes a new version.
//!
//! # Robot sightings
//! [`Body::RobotSightings`] messages go through the same epoch rule (a new epoch drops the
//! robot's sightings: their poses are in its old frame); their entries are kept per
//! `(observer, observed, stamp)` in [`SightingStore`] and, in `Estimate` mode, paired into
//! mutual-sighting candidates for the aligner at the next poll (see [`crate::sightings`]).
//! Like the entries, every sighting a message inserted, replaced or evicted is pending for the
//! durable store ([`ServerCore::pending_durable`]), and [`ServerCore::restore`] brings them
//! back.
//!
//! # Occupancy grid
//! [`Body::GridTiles`] messages go through the same epoch rule, then each tile through
//! [`GridStore`]: per robot and tile, the copy with the largest
//! `(version, seq)` wins (an older one is counted as a stale tile); the merged grid is the
//! clamped sum of the robots' quantized log-odds (see [`crate::grid`]). Every robot of the
//! fleet must use one resolution: [`CoreConfig::grid_resolution_mm`], or else the first
//! valid grid message's; a message with another is rejected
//! ([`RejectReason::GridResolutionMismatch`]). The tile size is fixed by the wire format.
//!
//! The pose is taken from a robot's newest message of either kind (`seq` counts all of a
//! robot's messages); `landmarks_total` and `tiles_total` from its newest message of their
//! kind in the current epoch.
//!
//! # Rejections
//! A message is rejected, counted and never applied when its key expression is not a robot
//! key, it does not decode ([`proto::decode`]), it fails [`proto::validate()`] (one bad tile
//! or landmark entry rejects the whole message, like any other invalid field), its robot id
//! differs from the key's, its body is not the kind its key names, or its grid resolution is
//! not the fleet's. Rejections are counted per key robot id (an unparsable key counts under
//! [`UNKNOWN_ROBOT`]) and per [`RejectReason::kind`]; [`Rejection::log`] tells the shell to
//! log one, at most once per robot per [`CoreConfig::warn_interval_s`].

use std::collections::{BTreeMap, HashMap};

use fleetmap_proto::keys::TopicKind;
use fleetmap_proto::{
    self as proto, Body, Envelope, GridTiles, IdScope, LandmarkEntry, LandmarkInfo, PoseEstimate, TileCells,
};
use fleetmap_slam::alignment::RelativePoseCandidate;
use fleetmap_slam::alignment::se2::inverse_with_covariance;
use fleetmap_slam::geometry::Pose2;

use crate::alignment::{
    Aligner, AlignmentConfig, AlignmentStatus, CandidateError, LandmarkKey, RobotLandmarks, StartPoseMode,
    WorldLandmark, fuse_world,
};
use crate::delta::ChangeLog;
use crate::durable::{
    DurableBatch, LandmarkRecord, PendingChanges, RobotRecord, RobotSnapshot, StoredState, TileRecord,
};
use crate::grid::{GridStore, TileOutcome};
use crate::grid_alignment::{GridAligner, GridAlignmentCounts, GridAlignmentJob, GridAlignmentResult};
use crate::map::{
    AlignmentView, LandmarkView, LayerView, MapVersion, MapView, RobotAlignmentView, RobotStatus, RobotView,
};
use crate::sightings::{SightingConfig, SightingStats, SightingStore};
use crate::trajectory::TrajectoryLog;

/// Name under which rejections of messages with an unparsable key are counted.
pub const UNKNOWN_ROBOT: &str = "unknown";

/// `Λ` of a fused landmark counts as singular when `det(Λ) ≤ SINGULAR_RCOND · scale²`, where
/// `scale` is its largest absolute element (condition number above ~1e12).
const SINGULAR_RCOND: f64 = 1e-12;

/// Settings of a [`ServerCore`].
#[derive(Debug, Clone, PartialEq)]
pub struct CoreConfig {
    /// The fleet whose keys [`ServerCore::handle_keyed_message`] accepts.
    pub fleet: String,
    /// Distinguishes the versions of this server process from those of an earlier one in
    /// [`MapVersion::etag`] (the shell passes e.g. its start time).
    pub instance_id: u64,
    /// Minimum time between two logged rejections of the same robot \[s\].
    pub warn_interval_s: f64,
    /// Most robots tracked; messages of further robots are rejected.
    pub max_robots: usize,
    /// Most distinct key robot ids whose rejections are counted separately; rejections of
    /// further ids count under [`UNKNOWN_ROBOT`].
    pub max_rejecting_ids: usize,
    /// The fleet's grid cell size \[mm\]; `None`: the first valid grid message fixes it.
    pub grid_resolution_mm: Option<u16>,
    /// Most grid tiles one robot may hold (1 KiB each); a message that would exceed it is
    /// rejected ([`RejectReason::TooManyGridTiles`]).
    pub max_grid_tiles_per_robot: usize,
    /// Whether robots' map frames are the world frame ([`StartPoseMode::Known`], the default)
    /// or are estimated ([`StartPoseMode::Estimate`], see [`crate::alignment`]).
    pub start_pose: StartPoseMode,
    /// In `Estimate` mode, the robot whose frame is the world frame; `None`: the first robot
    /// to send a valid message.
    pub anchor_robot: Option<String>,
    /// Settings of the alignment in `Estimate` mode.
    pub alignment: AlignmentConfig,
    /// Settings of the robot-robot sighting store and pairing (`Estimate` mode uses them).
    pub sightings: SightingConfig,
}

impl Default for CoreConfig {
    fn default() -> Self {
        Self {
            fleet: proto::keys::DEFAULT_FLEET.to_owned(),
            instance_id: 0,
            warn_interval_s: 60.0,
            max_robots: 10_000,
            max_rejecting_ids: 10_000,
            grid_resolution_mm: None,
            max_grid_tiles_per_robot: 1 << 16,
            start_pose: StartPoseMode::Known,
            anchor_robot: None,
            alignment: AlignmentConfig::default(),
            sightings: SightingConfig::default(),
        }
    }
}

/// What [`ServerCore::handle_message`] did with an accepted message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The message was newer than something stored: `entries` landmark entries or grid tiles
    /// (and the pose, if `pose`) replaced older state.
    Applied {
        /// Landmark entries or grid tiles that replaced an older (or no) stored copy.
        entries: usize,
        /// Whether the message is the robot's newest so far (its pose was taken).
        pose: bool,
        /// Whether it started a new epoch, discarding the robot's older entries.
        new_epoch: bool,
    },
    /// A valid message that changed nothing: a duplicate, or superseded by newer messages
    /// already received.
    Stale,
    /// A valid message of an epoch older than the robot's current one, or of the current one
    /// after [`ServerCore::forget_robot`]: ignored.
    OldEpoch,
}

/// What [`ServerCore::forget_robot`] dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
pub struct Forgotten {
    /// The epoch whose messages are ignored from now on; the robot's next epoch (an agent
    /// restart) is accepted again.
    pub epoch: u64,
    /// Live landmark contributions removed (global and local).
    pub landmarks: usize,
    /// Grid tiles removed.
    pub tiles: usize,
}

/// Why a message was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RejectReason {
    /// The key expression is not `fleetmap/<fleet>/robots/<robot_id>/<kind>`.
    #[error("key expression {key:?} is not a robot key of fleet {fleet:?}")]
    InvalidKey {
        /// The key expression.
        key: String,
        /// The fleet the server serves.
        fleet: String,
    },
    /// The payload does not decode.
    #[error("undecodable payload: {0}")]
    Decode(#[from] proto::DecodeError),
    /// The envelope decoded but fails semantic validation.
    #[error("invalid message: {0}")]
    Invalid(#[from] proto::ValidationError),
    /// The envelope names another robot than its key expression.
    #[error("message from robot {payload:?} published on the key of robot {key:?}")]
    RobotIdMismatch {
        /// Robot id in the key.
        key: String,
        /// Robot id in the envelope.
        payload: String,
    },
    /// The server already tracks [`CoreConfig::max_robots`] robots.
    #[error("too many robots: at most {max} are tracked")]
    TooManyRobots {
        /// [`CoreConfig::max_robots`].
        max: usize,
    },
    /// The body is not the kind of message its key expression names.
    #[error("a {body} message published on a {key} key")]
    TopicMismatch {
        /// The kind the key names.
        key: TopicKind,
        /// The kind of the body.
        body: TopicKind,
    },
    /// A grid message's cell size differs from the fleet's.
    #[error(
        "grid resolution {found_mm} mm differs from the fleet's {expected_mm} mm: every robot must use one resolution"
    )]
    GridResolutionMismatch {
        /// The message's `resolution_mm`.
        found_mm: u16,
        /// The fleet's.
        expected_mm: u16,
    },
    /// The robot would hold more than [`CoreConfig::max_grid_tiles_per_robot`] tiles.
    #[error("robot would hold {count} grid tiles, at most {max} are kept per robot")]
    TooManyGridTiles {
        /// Tiles it would hold.
        count: usize,
        /// [`CoreConfig::max_grid_tiles_per_robot`].
        max: usize,
    },
}

impl RejectReason {
    /// A short stable name of the reason, the key of the per-reason rejection counters.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::InvalidKey { .. } => "invalid_key",
            Self::Decode(_) => "decode",
            Self::Invalid(e) => match e {
                proto::ValidationError::Entry { .. }
                | proto::ValidationError::DuplicateEntry { .. }
                | proto::ValidationError::TooManyEntries { .. } => "invalid_landmarks",
                proto::ValidationError::Tile { .. }
                | proto::ValidationError::DuplicateTile { .. }
                | proto::ValidationError::TooManyTiles { .. }
                | proto::ValidationError::GridResolution { .. }
                | proto::ValidationError::GridTileCells { .. }
                | proto::ValidationError::TooLarge { .. } => "invalid_grid",
                proto::ValidationError::Sighting { .. }
                | proto::ValidationError::DuplicateSighting { .. }
                | proto::ValidationError::TooManySightings { .. } => "invalid_sightings",
                _ => "invalid",
            },
            Self::RobotIdMismatch { .. } => "robot_id_mismatch",
            Self::TooManyRobots { .. } => "too_many_robots",
            Self::TopicMismatch { .. } => "topic_mismatch",
            Self::GridResolutionMismatch { .. } => "grid_resolution_mismatch",
            Self::TooManyGridTiles { .. } => "too_many_grid_tiles",
        }
    }
}

/// A rejected message: why, under which robot it was counted, and whether to log it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("rejected message on behalf of robot {robot:?}: {reason}")]
pub struct Rejection {
    /// The key robot id it is counted under ([`UNKNOWN_ROBOT`] for unparsable keys).
    pub robot: String,
    /// Why it was rejected.
    pub reason: RejectReason,
    /// Whether the shell should log this rejection (rate limit: at most once per robot per
    /// [`CoreConfig::warn_interval_s`]).
    pub log: bool,
    /// Rejections of this robot that were not logged since the last logged one.
    pub suppressed: u64,
}

/// Counters over every message the core has seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, utoipa::ToSchema)]
pub struct CoreStats {
    /// Messages handled (accepted or rejected).
    pub received: u64,
    /// Valid messages (applied, stale or of an old epoch).
    pub accepted: u64,
    /// Accepted messages that changed something.
    pub applied: u64,
    /// Accepted messages that changed nothing (duplicates, superseded, old epoch).
    pub stale: u64,
    /// Grid tiles ignored because the robot's stored copy was as new or newer.
    pub stale_tiles: u64,
    /// Rejected messages.
    pub rejected: u64,
    /// Map versions built.
    pub versions: u64,
}

/// One robot's latest entry for one landmark.
#[derive(Debug, Clone, Copy)]
struct Contribution {
    /// Index into [`ServerCore::robots`].
    robot: u32,
    /// `(epoch, seq)` of the message it came from.
    stamp: (u64, u64),
    information: [f64; 4],
    information_vector: [f64; 2],
    /// `false` for a retraction (tombstone).
    live: bool,
}

impl Contribution {
    fn from_entry(robot: u32, stamp: (u64, u64), entry: &LandmarkEntry) -> Self {
        Self {
            robot,
            stamp,
            information: entry.information,
            information_vector: entry.information_vector,
            live: entry.information.iter().any(|&v| v != 0.0),
        }
    }

    /// Whether `other` carries the same information (a re-send of unchanged state).
    fn same_content(&self, other: &Self) -> bool {
        self.information == other.information && self.information_vector == other.information_vector
    }
}

/// A landmark's information, summed or single, and what it implies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedEstimate {
    /// `Λ`, row-major `[xx, xy, yx, yy]` [1/m²].
    pub information: [f64; 4],
    /// `η` [1/m].
    pub information_vector: [f64; 2],
    /// Mean `Λ⁻¹η` in the world frame \[m\].
    pub mean_m: [f64; 2],
    /// Covariance `Λ⁻¹`, `[xx, xy, yy]` \[m²\].
    pub cov_m2: [f64; 3],
    /// Robots whose entries were summed.
    pub contributors: u32,
}

impl FusedEstimate {
    /// Mean and covariance of the information `(Λ, η)`; `None` if `Λ` is numerically
    /// singular (or zero). `Λ` is symmetrized first (`xy` and `yx` averaged).
    pub fn solve(information: [f64; 4], information_vector: [f64; 2], contributors: u32) -> Option<Self> {
        let [xx, xy, yx, yy] = information;
        let off = 0.5 * (xy + yx);
        let scale = information.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
        if scale == 0.0 || !scale.is_finite() {
            return None;
        }
        let det = xx * yy - off * off;
        if det.is_nan() || det <= SINGULAR_RCOND * scale * scale {
            return None;
        }
        // `0.0 - off`, not `-off`: an exactly zero correlation is served as 0, not -0.
        let cov = [yy / det, (0.0 - off) / det, xx / det];
        let [ex, ey] = information_vector;
        let mean = [cov[0] * ex + cov[1] * ey, cov[1] * ex + cov[2] * ey];
        (mean.iter().chain(&cov).all(|v| v.is_finite())).then_some(Self {
            information,
            information_vector,
            mean_m: mean,
            cov_m2: cov,
            contributors,
        })
    }
}

/// A fused global landmark: every robot's latest entry, sorted by robot id.
#[derive(Debug, Clone, Default)]
struct GlobalSlot {
    contributions: Vec<Contribution>,
    fused: Option<FusedEstimate>,
    dirty: bool,
}

/// A local landmark of one robot.
#[derive(Debug, Clone)]
struct LocalSlot {
    contribution: Contribution,
    estimate: Option<FusedEstimate>,
    dirty: bool,
}

/// Everything known about one robot that sent valid messages.
#[derive(Debug, Clone)]
struct RobotState {
    id: String,
    /// The robot's current epoch (largest seen).
    epoch: u64,
    /// `(epoch, seq)` of the newest message of the current epoch (`None` right after an
    /// epoch starts, before its first message is applied).
    newest: Option<(u64, u64)>,
    pose: PoseEstimate,
    stamp_s: f64,
    landmarks_total: u32,
    /// `(epoch, seq)` of the message `landmarks_total` came from.
    landmarks_stamp: Option<(u64, u64)>,
    tiles_total: u32,
    /// `(epoch, seq)` of the message `tiles_total` came from.
    tiles_stamp: Option<(u64, u64)>,
    messages: u64,
    stale: u64,
    stale_tiles: u64,
    bytes: u64,
    last_message_s: f64,
    /// Global landmarks this robot holds a contribution (live or tombstone) for.
    global: Vec<u32>,
    /// Live contributions (global and local).
    live: usize,
    /// Local-scope landmarks.
    local: BTreeMap<u32, LocalSlot>,
    local_dirty: bool,
    /// Counts changes of the content of the robot's landmark entries (a re-send of unchanged
    /// state does not count): the alignment re-runs only when it moved.
    generation: u64,
    /// The poses it took in its current epoch (`GET /api/v1/robots/{id}/trajectory`).
    trajectory: TrajectoryLog,
    /// [`ServerCore::forget_robot`] dropped the current epoch: its messages are ignored.
    forgotten: bool,
    /// The seqs of its recent messages, to count duplicates.
    recent: RecentSeqs,
    /// Messages whose `(epoch, seq)` had been received already (within [`RecentSeqs::WINDOW`]).
    duplicates: u64,
    /// Of those, messages that still changed something (never, if fusion is idempotent).
    duplicates_applied: u64,
}

/// Which of a robot's last [`Self::WINDOW`] seqs (of its newest epoch) were received, so a
/// message received twice is counted as a duplicate. Fusion does not need this (an equal
/// `(epoch, seq)` never replaces anything); it makes "no duplicate is applied" observable.
/// Older seqs, and those before a restart of the server, are not remembered.
#[derive(Debug, Clone, Default)]
struct RecentSeqs {
    epoch: u64,
    /// One past the largest seq seen in `epoch`.
    end: u64,
    /// Bit `seq % WINDOW` is set when `seq` (in `end - WINDOW..end`) was seen.
    seen: [u64; RecentSeqs::WINDOW as usize / 64],
}

impl RecentSeqs {
    /// Seqs remembered per robot (128 bytes of bits).
    const WINDOW: u64 = 1024;

    /// Records `(epoch, seq)`; returns whether it was seen before.
    fn insert(&mut self, epoch: u64, seq: u64) -> bool {
        if epoch < self.epoch {
            return false;
        }
        if epoch > self.epoch {
            *self = Self { epoch, ..Self::default() };
        }
        let bit = |seq: u64| ((seq % Self::WINDOW / 64) as usize, 1u64 << (seq % 64));
        if seq >= self.end {
            // Forget the seqs that slide out of the window.
            if seq - self.end >= Self::WINDOW {
                self.seen = [0; Self::WINDOW as usize / 64];
            } else {
                for old in self.end..seq {
                    let (word, mask) = bit(old);
                    self.seen[word] &= !mask;
                }
            }
            self.end = seq + 1;
            let (word, mask) = bit(seq);
            self.seen[word] |= mask;
            return false;
        }
        if self.end - seq > Self::WINDOW {
            return false;
        }
        let (word, mask) = bit(seq);
        let seen = self.seen[word] & mask != 0;
        self.seen[word] |= mask;
        seen
    }
}

/// Rejection counter of one key robot id.
#[derive(Debug, Clone, Default)]
struct RejectCounter {
    count: u64,
    /// Counts by [`RejectReason::kind`].
    by_kind: BTreeMap<&'static str, u64>,
    /// The last reason, as text.
    last: String,
    last_warn_s: Option<f64>,
    suppressed: u64,
}

/// The fusion state of the whole fleet. See the [module docs](self).
#[derive(Debug)]
pub struct ServerCore {
    config: CoreConfig,
    robots: Vec<RobotState>,
    robot_index: HashMap<String, u32>,
    global: BTreeMap<u32, GlobalSlot>,
    dirty_global: Vec<u32>,
    grid: GridStore,
    rejects: HashMap<String, RejectCounter>,
    stats: CoreStats,
    version: u64,
    /// Something changed since the last snapshot.
    changed: bool,
    /// Frame alignment (`Estimate` mode).
    aligner: Aligner,
    /// When robots' grids are aligned, feeding `aligner` (`Estimate` mode).
    grid_aligner: GridAligner,
    /// Grid-alignment searches issued for the shell to run elsewhere
    /// ([`Self::run_grid_alignments_elsewhere`]); `None` runs them in line.
    grid_jobs: Option<Vec<GridAlignmentJob>>,
    /// Each robot's landmark set as the aligner sees it, rebuilt when its generation moved.
    landmark_sets: Vec<RobotLandmarks>,
    /// The aligner has an attempt waiting for its rate limit.
    alignment_pending: bool,
    /// Per-entity change versions for `GET /api/v1/map?since=`.
    change_log: ChangeLog,
    /// Entities changed since the shell last committed them to its store.
    pending: PendingChanges,
    /// Robot-robot sightings (`Estimate` mode pairs them into alignment candidates).
    sightings: SightingStore,
}

impl ServerCore {
    /// An empty core.
    pub fn new(config: CoreConfig) -> Self {
        Self {
            grid: GridStore::new(config.grid_resolution_mm),
            robots: Vec::new(),
            robot_index: HashMap::new(),
            global: BTreeMap::new(),
            dirty_global: Vec::new(),
            rejects: HashMap::new(),
            stats: CoreStats::default(),
            version: 0,
            changed: false,
            aligner: Aligner::new(config.alignment.clone()),
            grid_aligner: GridAligner::new(config.alignment.grid.clone()),
            grid_jobs: None,
            landmark_sets: Vec::new(),
            alignment_pending: false,
            change_log: ChangeLog::default(),
            pending: PendingChanges::default(),
            sightings: SightingStore::new(config.sightings.clone()),
            config,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &CoreConfig {
        &self.config
    }

    /// Counters over all messages so far.
    pub fn stats(&self) -> CoreStats {
        self.stats
    }

    /// Whether something changed since the last [`Self::snapshot`], or an alignment attempt
    /// is waiting for its rate limit (so the shell should call [`Self::snapshot`] again).
    pub fn has_changes(&self) -> bool {
        self.changed || self.alignment_pending
    }

    /// Number of the last version built (0 before the first).
    pub fn version(&self) -> u64 {
        self.version
    }

    /// Handles a message received on key expression `key_expr`: parses the key with
    /// [`proto::keys::parse_robot_key`] for the configured fleet, then as
    /// [`Self::handle_message`], also checking that the body is the kind the key names. An
    /// unparsable key is counted under [`UNKNOWN_ROBOT`].
    pub fn handle_keyed_message(
        &mut self,
        now_s: f64,
        key_expr: &str,
        payload: &[u8],
    ) -> Result<Outcome, Rejection> {
        match proto::keys::parse_robot_key(&self.config.fleet, key_expr) {
            Some((robot_id, kind)) => self.handle_payload(now_s, robot_id, Some(kind), payload),
            None => {
                let reason =
                    RejectReason::InvalidKey { key: key_expr.to_owned(), fleet: self.config.fleet.clone() };
                Err(self.reject(now_s, UNKNOWN_ROBOT, reason))
            }
        }
    }

    /// Handles one message published on the key of robot `key_robot_id`: decode, validate,
    /// check the robot id against the key's, apply. A rejected message changes nothing but
    /// the rejection counters.
    pub fn handle_message(
        &mut self,
        now_s: f64,
        key_robot_id: &str,
        payload: &[u8],
    ) -> Result<Outcome, Rejection> {
        self.handle_payload(now_s, key_robot_id, None, payload)
    }

    /// [`Self::handle_message`], checking the body's kind against `key_kind` if given.
    fn handle_payload(
        &mut self,
        now_s: f64,
        key_robot_id: &str,
        key_kind: Option<TopicKind>,
        payload: &[u8],
    ) -> Result<Outcome, Rejection> {
        if !proto::keys::valid_robot_id(key_robot_id) {
            let reason =
                RejectReason::InvalidKey { key: key_robot_id.to_owned(), fleet: self.config.fleet.clone() };
            return Err(self.reject(now_s, UNKNOWN_ROBOT, reason));
        }
        let envelope = match proto::decode(payload) {
            Ok(envelope) => envelope,
            Err(e) => return Err(self.reject(now_s, key_robot_id, e.into())),
        };
        let body = TopicKind::of_body(&envelope.body);
        if let Some(key) = key_kind
            && key != body
        {
            return Err(self.reject(now_s, key_robot_id, RejectReason::TopicMismatch { key, body }));
        }
        self.handle_envelope(now_s, key_robot_id, &envelope, payload.len())
    }

    /// Handles an already decoded envelope that was published on the key of `key_robot_id`
    /// (`encoded_len` bytes on the wire, for the byte counters): validate, check the robot
    /// id, apply.
    pub fn handle_envelope(
        &mut self,
        now_s: f64,
        key_robot_id: &str,
        envelope: &Envelope,
        encoded_len: usize,
    ) -> Result<Outcome, Rejection> {
        if !proto::keys::valid_robot_id(key_robot_id) {
            let reason =
                RejectReason::InvalidKey { key: key_robot_id.to_owned(), fleet: self.config.fleet.clone() };
            return Err(self.reject(now_s, UNKNOWN_ROBOT, reason));
        }
        // Each grid tile is inflated once, here.
        let cells = match proto::validate_decoding_tiles(envelope) {
            Ok(cells) => cells,
            Err(e) => return Err(self.reject(now_s, key_robot_id, e.into())),
        };
        if envelope.robot_id != key_robot_id {
            let reason = RejectReason::RobotIdMismatch {
                key: key_robot_id.to_owned(),
                payload: envelope.robot_id.clone(),
            };
            return Err(self.reject(now_s, key_robot_id, reason));
        }
        if let Body::GridTiles(grid) = &envelope.body
            && let Some(expected_mm) = self.grid.resolution_mm()
            && grid.resolution_mm != expected_mm
        {
            let reason = RejectReason::GridResolutionMismatch { found_mm: grid.resolution_mm, expected_mm };
            return Err(self.reject(now_s, key_robot_id, reason));
        }
        let known = self.robot_index.get(key_robot_id).copied();
        if let Body::GridTiles(grid) = &envelope.body
            && let Some(count) = self.grid_tiles_after(known, envelope.epoch, grid)
            && count > self.config.max_grid_tiles_per_robot
        {
            let reason = RejectReason::TooManyGridTiles { count, max: self.config.max_grid_tiles_per_robot };
            return Err(self.reject(now_s, key_robot_id, reason));
        }
        let robot = match known {
            Some(index) => index,
            None if self.robots.len() >= self.config.max_robots => {
                let reason = RejectReason::TooManyRobots { max: self.config.max_robots };
                return Err(self.reject(now_s, key_robot_id, reason));
            }
            None => self.add_robot(
                now_s,
                key_robot_id,
                envelope.epoch,
                *body_pose(&envelope.body),
                envelope.stamp_s,
            ),
        };
        self.stats.received += 1;
        self.stats.accepted += 1;
        let outcome = self.apply(now_s, robot, envelope, encoded_len, cells);
        let state = &mut self.robots[robot as usize];
        if state.recent.insert(envelope.epoch, envelope.seq) {
            state.duplicates += 1;
            state.duplicates_applied += u64::from(matches!(outcome, Outcome::Applied { .. }));
        }
        match outcome {
            Outcome::Applied { .. } => {
                self.stats.applied += 1;
                self.changed = true;
            }
            Outcome::Stale | Outcome::OldEpoch => {
                self.stats.stale += 1;
                self.robots[robot as usize].stale += 1;
            }
        }
        // The robot's counters are part of every version (messages, bytes, last time).
        self.changed = true;
        Ok(outcome)
    }

    /// Tiles robot `robot` (`None`: not known yet) would hold after a grid message of `epoch`
    /// (`None` if the message is of an older epoch and will be ignored).
    fn grid_tiles_after(&self, robot: Option<u32>, epoch: u64, grid: &GridTiles) -> Option<usize> {
        let Some(robot) = robot else { return Some(grid.tiles.len()) };
        let (current, forgotten) = (self.robots[robot as usize].epoch, self.robots[robot as usize].forgotten);
        if epoch < current || (epoch == current && forgotten) {
            return None;
        }
        if epoch > current {
            return Some(grid.tiles.len());
        }
        let new =
            grid.tiles.iter().filter(|t| !self.grid.robot_has_tile(robot, (t.tile_x, t.tile_y))).count();
        Some(self.grid.robot_tile_count(robot) + new)
    }

    fn add_robot(&mut self, now_s: f64, id: &str, epoch: u64, pose: PoseEstimate, stamp_s: f64) -> u32 {
        let index = u32::try_from(self.robots.len()).expect("max_robots fits in u32");
        let anchor = match &self.config.anchor_robot {
            Some(anchor) => anchor == id,
            None => self.aligner.anchor().is_none(),
        };
        self.aligner.add_robot(index, anchor, now_s);
        if self.config.start_pose == StartPoseMode::Estimate && !anchor {
            // Merged once aligned, in the world frame (`GridStore::place_robot`).
            self.grid.exclude_from_merge(index);
        }
        self.robots.push(RobotState {
            id: id.to_owned(),
            epoch,
            newest: None,
            pose,
            stamp_s,
            landmarks_total: 0,
            landmarks_stamp: None,
            tiles_total: 0,
            tiles_stamp: None,
            messages: 0,
            stale: 0,
            stale_tiles: 0,
            bytes: 0,
            last_message_s: f64::NEG_INFINITY,
            global: Vec::new(),
            live: 0,
            local: BTreeMap::new(),
            local_dirty: false,
            generation: 0,
            trajectory: TrajectoryLog::default(),
            forgotten: false,
            recent: RecentSeqs::default(),
            duplicates: 0,
            duplicates_applied: 0,
        });
        self.robot_index.insert(id.to_owned(), index);
        index
    }

    /// Counts a rejection and decides whether it should be logged.
    fn reject(&mut self, now_s: f64, robot: &str, reason: RejectReason) -> Rejection {
        self.stats.received += 1;
        self.stats.rejected += 1;
        self.changed = true;
        let key = if self.rejects.contains_key(robot) || self.rejects.len() < self.config.max_rejecting_ids {
            robot
        } else {
            UNKNOWN_ROBOT
        };
        let counter = self.rejects.entry(key.to_owned()).or_default();
        counter.count += 1;
        *counter.by_kind.entry(reason.kind()).or_default() += 1;
        counter.last = reason.to_string();
        let log = counter.last_warn_s.is_none_or(|last| now_s - last >= self.config.warn_interval_s);
        let suppressed = counter.suppressed;
        if log {
            counter.last_warn_s = Some(now_s);
            counter.suppressed = 0;
        } else {
            counter.suppressed += 1;
        }
        Rejection { robot: key.to_owned(), reason, log, suppressed }
    }

    /// Applies a valid envelope of robot `robot`; `cells` are its grid tiles' decoded cells.
    fn apply(
        &mut self,
        now_s: f64,
        robot: u32,
        envelope: &Envelope,
        encoded_len: usize,
        cells: Vec<TileCells>,
    ) -> Outcome {
        let stamp = (envelope.epoch, envelope.seq);
        {
            let state = &mut self.robots[robot as usize];
            state.messages += 1;
            state.bytes += encoded_len as u64;
            state.last_message_s = now_s;
        }
        let (current_epoch, forgotten) = {
            let state = &self.robots[robot as usize];
            (state.epoch, state.forgotten)
        };
        if envelope.epoch < current_epoch || (envelope.epoch == current_epoch && forgotten) {
            return Outcome::OldEpoch;
        }
        let new_epoch = envelope.epoch > current_epoch;
        if new_epoch {
            self.discard_robot_state(now_s, robot);
            let state = &mut self.robots[robot as usize];
            state.epoch = envelope.epoch;
            state.forgotten = false;
        }

        let changed_entries = match &envelope.body {
            Body::LandmarkInfo(info) => self.apply_landmarks(robot, stamp, info),
            Body::GridTiles(grid) => self.apply_grid(robot, stamp, grid, cells),
            Body::RobotSightings(sightings) => {
                let id = &self.robots[robot as usize].id;
                let applied = self.sightings.apply(id, envelope.seq, &sightings.entries);
                if applied.changed > 0 {
                    // The alignment re-pairs at the next snapshot.
                    self.changed = true;
                }
                self.pending.robot(robot).sightings.extend(applied.touched);
                applied.changed
            }
        };

        let state = &mut self.robots[robot as usize];
        let pose = state.newest.is_none_or(|newest| stamp > newest);
        if pose {
            state.newest = Some(stamp);
            state.pose = *body_pose(&envelope.body);
            state.stamp_s = envelope.stamp_s;
            state.trajectory.record(envelope.stamp_s, state.pose.pose);
        }
        if changed_entries > 0 || pose || new_epoch {
            self.pending.robot(robot);
            Outcome::Applied { entries: changed_entries, pose, new_epoch }
        } else {
            Outcome::Stale
        }
    }

    /// Applies the entries of a valid landmark message of the robot's current epoch; returns
    /// how many replaced an older (or no) entry.
    fn apply_landmarks(&mut self, robot: u32, stamp: (u64, u64), info: &LandmarkInfo) -> usize {
        let mut changed_entries = 0;
        for entry in &info.entries {
            let contribution = Contribution::from_entry(robot, stamp, entry);
            let changed = match entry.scope {
                IdScope::Global => self.apply_global(entry.landmark, contribution),
                IdScope::Local => self.apply_local(entry.landmark, contribution),
            };
            if changed {
                self.pending.robot(robot).landmarks.insert((entry.scope, entry.landmark));
            }
            changed_entries += usize::from(changed);
        }
        let state = &mut self.robots[robot as usize];
        if state.landmarks_stamp.is_none_or(|s| stamp > s) {
            (state.landmarks_total, state.landmarks_stamp) = (info.landmarks_total, Some(stamp));
        }
        changed_entries
    }

    /// Applies the tiles of a valid grid message of the robot's current epoch; returns how
    /// many replaced an older (or no) copy.
    fn apply_grid(
        &mut self,
        robot: u32,
        stamp: (u64, u64),
        grid: &GridTiles,
        cells: Vec<TileCells>,
    ) -> usize {
        if self.grid.resolution_mm().is_none() {
            self.pending.grid_resolution = true;
        }
        self.grid.fix_resolution(grid.resolution_mm);
        let state = &mut self.robots[robot as usize];
        if state.tiles_stamp.is_none_or(|s| stamp > s) {
            (state.tiles_total, state.tiles_stamp) = (grid.tiles_total, Some(stamp));
        }
        let mut applied = 0;
        for (tile, cells) in grid.tiles.iter().zip(cells) {
            let (key, id) = ((tile.tile_x, tile.tile_y), &self.robots[robot as usize].id);
            match self.grid.apply_tile(robot, id, key, (tile.version, stamp.1), cells) {
                TileOutcome::Applied => {
                    self.pending.robot(robot).tiles.insert(key);
                    applied += 1;
                }
                TileOutcome::Stale => {
                    self.stats.stale_tiles += 1;
                    self.robots[robot as usize].stale_tiles += 1;
                }
            }
        }
        applied
    }

    /// Drops all of robot `robot_id`'s state of its current epoch — landmark contributions,
    /// grid tiles, alignment candidates, totals and trajectory — as a new epoch would, and
    /// ignores its further messages of that epoch ([`Outcome::OldEpoch`]); the robot's next
    /// epoch (its agent restarted) is accepted as usual. Its status and counters stay. For an
    /// operator removing a robot whose map went wrong, or one taken out of the fleet.
    /// `None` if no valid message of the robot was ever accepted.
    pub fn forget_robot(&mut self, now_s: f64, robot_id: &str) -> Option<Forgotten> {
        let robot = *self.robot_index.get(robot_id)?;
        let state = &self.robots[robot as usize];
        let forgotten =
            Forgotten { epoch: state.epoch, landmarks: state.live, tiles: self.grid.robot_tile_count(robot) };
        self.discard_robot_state(now_s, robot);
        self.robots[robot as usize].forgotten = true;
        self.changed = true;
        Some(forgotten)
    }

    /// Drops what robot `robot` holds of its current epoch (see [`Self::forget_robot`]).
    fn discard_robot_state(&mut self, now_s: f64, robot: u32) {
        // Its stored records go too (the durable store deletes them with the next commit).
        self.pending.reset(robot);
        self.discard_robot_entries(robot);
        self.aligner.reset_robot(robot, now_s);
        self.grid_aligner.reset_robot(robot);
        self.sightings.reset_observer(&self.robots[robot as usize].id);
        self.grid.discard_robot(robot);
        let state = &mut self.robots[robot as usize];
        state.newest = None;
        (state.landmarks_total, state.landmarks_stamp) = (0, None);
        (state.tiles_total, state.tiles_stamp) = (0, None);
        state.trajectory.clear();
    }

    /// Removes every contribution (live or tombstone) of `robot`, marking the landmarks dirty.
    fn discard_robot_entries(&mut self, robot: u32) {
        let state = &mut self.robots[robot as usize];
        let globals = std::mem::take(&mut state.global);
        state.live = 0;
        state.generation += 1;
        if !state.local.is_empty() {
            state.local.clear();
            state.local_dirty = true;
        }
        for landmark in globals {
            if let Some(slot) = self.global.get_mut(&landmark) {
                slot.contributions.retain(|c| c.robot != robot);
                if !slot.dirty {
                    slot.dirty = true;
                    self.dirty_global.push(landmark);
                }
            }
        }
    }

    /// Stores `new` as robot `new.robot`'s entry for global landmark `landmark` if it is newer.
    fn apply_global(&mut self, landmark: u32, new: Contribution) -> bool {
        let robots = &self.robots;
        let slot = self.global.entry(landmark).or_default();
        let id = robots[new.robot as usize].id.as_str();
        // Contributions are sorted by robot id; find this robot's place.
        let position = slot.contributions.binary_search_by(|c| robots[c.robot as usize].id.as_str().cmp(id));
        let state = &mut self.robots[new.robot as usize];
        match position {
            Ok(i) => {
                let old = &mut slot.contributions[i];
                if new.stamp <= old.stamp {
                    return false;
                }
                state.live = state.live + usize::from(new.live) - usize::from(old.live);
                state.generation += u64::from(!old.same_content(&new));
                *old = new;
            }
            Err(i) => {
                slot.contributions.insert(i, new);
                state.global.push(landmark);
                state.live += usize::from(new.live);
                state.generation += 1;
            }
        }
        if !slot.dirty {
            slot.dirty = true;
            self.dirty_global.push(landmark);
        }
        true
    }

    /// Stores `new` as its robot's local landmark `landmark` if it is newer.
    fn apply_local(&mut self, landmark: u32, new: Contribution) -> bool {
        let state = &mut self.robots[new.robot as usize];
        match state.local.get_mut(&landmark) {
            Some(slot) => {
                if new.stamp <= slot.contribution.stamp {
                    return false;
                }
                state.live = state.live + usize::from(new.live) - usize::from(slot.contribution.live);
                state.generation += u64::from(!slot.contribution.same_content(&new));
                slot.contribution = new;
                slot.dirty = true;
            }
            None => {
                state.live += usize::from(new.live);
                state.local.insert(landmark, LocalSlot { contribution: new, estimate: None, dirty: true });
                state.generation += 1;
            }
        }
        state.local_dirty = true;
        true
    }

    /// Recomputes every dirty landmark from the stored entries.
    fn refresh(&mut self) {
        for landmark in self.dirty_global.drain(..) {
            let Some(slot) = self.global.get_mut(&landmark) else { continue };
            slot.dirty = false;
            let (mut information, mut eta, mut contributors) = ([0.0_f64; 4], [0.0_f64; 2], 0u32);
            for c in slot.contributions.iter().filter(|c| c.live) {
                for (sum, v) in information.iter_mut().zip(c.information) {
                    *sum += v;
                }
                for (sum, v) in eta.iter_mut().zip(c.information_vector) {
                    *sum += v;
                }
                contributors += 1;
            }
            slot.fused =
                if contributors == 0 { None } else { FusedEstimate::solve(information, eta, contributors) };
            if slot.contributions.is_empty() {
                self.global.remove(&landmark);
            }
        }
        for state in &mut self.robots {
            if !state.local_dirty {
                continue;
            }
            state.local_dirty = false;
            for slot in state.local.values_mut().filter(|s| s.dirty) {
                slot.dirty = false;
                let c = &slot.contribution;
                slot.estimate =
                    if c.live { FusedEstimate::solve(c.information, c.information_vector, 1) } else { None };
            }
        }
    }

    /// The fused global landmarks with a well-defined mean, by id (recomputes dirty ones).
    pub fn fused_landmarks(&mut self) -> Vec<(u32, FusedEstimate)> {
        self.refresh();
        self.global.iter().filter_map(|(&id, slot)| slot.fused.map(|f| (id, f))).collect()
    }

    /// Robot `robot_id`'s local landmarks with a well-defined mean, by id.
    pub fn local_landmarks(&mut self, robot_id: &str) -> Vec<(u32, FusedEstimate)> {
        self.refresh();
        let Some(&index) = self.robot_index.get(robot_id) else { return Vec::new() };
        self.robots[index as usize]
            .local
            .iter()
            .filter_map(|(&id, slot)| slot.estimate.map(|e| (id, e)))
            .collect()
    }

    /// The merged cells of grid tile `(tile_x, tile_y)` (recomputing dirty tiles), `None` if
    /// no robot holds it.
    pub fn merged_tile(&mut self, tile_x: i32, tile_y: i32) -> Option<TileCells> {
        self.grid.merged_tile((tile_x, tile_y)).map(|cells| *cells)
    }

    /// The current grid snapshot (a new grid version if tiles changed since the last one).
    pub fn grid_snapshot(&mut self) -> std::sync::Arc<crate::grid::GridSnapshot> {
        self.grid.snapshot()
    }

    /// Status of one robot, as served by `GET /api/v1/robots/{id}`, or `None` if the core has
    /// neither accepted nor rejected a message of it.
    pub fn robot_status(&self, robot_id: &str) -> Option<RobotStatus> {
        match self.robot_index.get(robot_id) {
            Some(&index) => Some(self.status_of(&self.robots[index as usize], index)),
            None => self.rejects.get(robot_id).map(|r| Self::rejected_status(robot_id, r)),
        }
    }

    fn rejected_status(robot_id: &str, counter: &RejectCounter) -> RobotStatus {
        let mut status = RobotStatus::rejected_only(robot_id, counter.count);
        status.rejected_by_reason = counter.by_kind.clone();
        status.last_rejection = Some(counter.last.clone());
        status
    }

    fn status_of(&self, state: &RobotState, index: u32) -> RobotStatus {
        let rejects = self.rejects.get(&state.id);
        RobotStatus {
            id: state.id.clone(),
            epoch: state.epoch,
            pose: state.pose.pose,
            pose_cov: state.pose.cov,
            stamp_s: state.stamp_s,
            last_seq: state.newest.map_or(0, |(_, seq)| seq),
            messages: state.messages,
            stale: state.stale,
            rejected: rejects.map_or(0, |r| r.count),
            rejected_by_reason: rejects.map(|r| r.by_kind.clone()).unwrap_or_default(),
            last_rejection: rejects.map(|r| r.last.clone()),
            bytes: state.bytes,
            last_message_s: Some(state.last_message_s),
            landmarks_contributed: state.live,
            landmarks_total: state.landmarks_total,
            grid_tiles: self.grid.robot_tile_count(index),
            grid_tiles_total: state.tiles_total,
            stale_tiles: state.stale_tiles,
            duplicates: state.duplicates,
            duplicates_applied: state.duplicates_applied,
        }
    }

    /// Rebuilds the landmark set (as the aligner sees it) of every robot whose entries changed.
    fn refresh_landmark_sets(&mut self) {
        self.refresh();
        self.landmark_sets.resize_with(self.robots.len(), RobotLandmarks::default);
        for ((state, set), index) in self.robots.iter().zip(&mut self.landmark_sets).zip(0u32..) {
            if set.id == state.id && set.generation == state.generation {
                continue;
            }
            let mut landmarks = Vec::with_capacity(state.live);
            for &landmark in &state.global {
                let Some(slot) = self.global.get(&landmark) else { continue };
                if let Some(c) = slot.contributions.iter().find(|c| c.robot == index && c.live)
                    && let Some(e) = FusedEstimate::solve(c.information, c.information_vector, 1)
                {
                    landmarks.push((LandmarkKey { global: true, id: landmark }, e));
                }
            }
            for (&id, slot) in &state.local {
                if let Some(e) = slot.estimate {
                    landmarks.push((LandmarkKey { global: false, id }, e));
                }
            }
            landmarks.sort_unstable_by_key(|&(key, _)| key);
            *set = RobotLandmarks { id: state.id.clone(), generation: state.generation, landmarks };
        }
    }

    /// In [`StartPoseMode::Estimate`]: runs the alignment attempts that are due and
    /// re-decides every robot's `world_from_robot` (see [`crate::alignment`]); returns whether
    /// an alignment changed. [`Self::snapshot`] and [`Self::build_version`] call it; a shell
    /// need not. Does nothing in `Known` mode.
    pub fn poll_alignment(&mut self, now_s: f64) -> bool {
        if self.config.start_pose != StartPoseMode::Estimate {
            return false;
        }
        self.refresh_landmark_sets();
        if self.sightings.is_dirty() {
            self.feed_sightings();
        }
        if self.grid.resolution_mm().is_some() {
            let ids: Vec<&str> = self.robots.iter().map(|r| r.id.as_str()).collect();
            match &mut self.grid_jobs {
                None => {
                    self.grid_aligner.poll(now_s, &ids, &self.grid, &mut self.aligner);
                }
                Some(queue) => {
                    queue.extend(self.grid_aligner.poll_jobs(now_s, &ids, &self.grid, &self.aligner))
                }
            }
        }
        let changed = self.aligner.poll(now_s, &self.landmark_sets);
        // Aligned robots' grids join the merged grid in the world frame.
        for robot in 0..self.robots.len() as u32 {
            let world_from_robot =
                self.aligner.status(robot).filter(|a| a.aligned).map(|a| a.world_from_robot);
            self.grid.place_robot(robot, world_from_robot);
        }
        self.changed |= changed;
        self.alignment_pending = self.aligner.pending(&self.landmark_sets)
            || self.grid_aligner.pending(self.robots.len(), &self.grid, &self.aligner);
        changed
    }

    /// From now on, the grid-alignment searches that [`Self::poll_alignment`] finds due are
    /// queued for [`Self::take_grid_alignment_jobs`] instead of run in line: a search takes up
    /// to seconds, which the shell runs on another thread. Their results come back through
    /// [`Self::finish_grid_alignment`]. Replays and tests keep the default (in line, so a run
    /// is a function of its inputs).
    pub fn run_grid_alignments_elsewhere(&mut self) {
        self.grid_jobs.get_or_insert_with(Vec::new);
    }

    /// The queued grid-alignment searches (see [`Self::run_grid_alignments_elsewhere`]), each
    /// to be run ([`GridAlignmentJob::run`]) and its result handed to
    /// [`Self::finish_grid_alignment`] (or, if it could not run, its robot to
    /// [`Self::grid_alignment_failed`]); a robot is not searched again until then.
    pub fn take_grid_alignment_jobs(&mut self) -> Vec<GridAlignmentJob> {
        self.grid_jobs.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// A grid-alignment search's result: an accepted alignment becomes a candidate, decided at
    /// the next [`Self::poll_alignment`] (which [`Self::has_changes`] now asks for).
    pub fn finish_grid_alignment(&mut self, now_s: f64, result: GridAlignmentResult) {
        self.grid_aligner.complete(now_s, result, &mut self.aligner);
        self.alignment_pending = true;
    }

    /// A grid-alignment search of robot index `robot` never returned (its thread failed):
    /// counted as an error, and the robot is searched again when due.
    pub fn grid_alignment_failed(&mut self, robot: u32) {
        self.grid_aligner.abandon(robot);
        self.alignment_pending = true;
    }

    /// Grid-alignment counters of robot `robot_id` (`None` if unknown).
    pub fn grid_alignment_counts(&self, robot_id: &str) -> Option<GridAlignmentCounts> {
        self.robot_index.get(robot_id).map(|&i| self.grid_aligner.counts(i))
    }

    /// Pairs the stored sightings and hands each robot its sighting candidates (see
    /// [`crate::sightings`]): a pair `a ↔ b` is `a_from_b` for `b` (reference `a`) and its
    /// inverse for `a` (reference `b`). Every robot's set is replaced, so a robot whose pairs
    /// are gone (a new epoch) loses them.
    fn feed_sightings(&mut self) {
        let index = &self.robot_index;
        let pairs = self.sightings.pair(|id| index.contains_key(id));
        // Per robot `(stamp, reference id, reference, candidate)`, sorted by stamp then
        // reference id: an order that does not depend on when robots were first seen.
        let mut per_robot: Vec<Vec<(f64, &str, u32, RelativePoseCandidate)>> =
            vec![Vec::new(); self.robots.len()];
        for p in &pairs {
            let (a, b) = (index[&p.robot_a], index[&p.robot_b]);
            let c = &p.candidate;
            per_robot[b as usize].push((p.t_s, &p.robot_a, a, *c));
            let (b_from_a, covariance) = inverse_with_covariance(&c.a_from_b, &c.covariance);
            let inverse = RelativePoseCandidate {
                a_from_b: b_from_a,
                covariance: 0.5 * (covariance + covariance.transpose()),
                ..*c
            };
            per_robot[a as usize].push((p.t_s, &p.robot_b, b, inverse));
        }
        let lists: Vec<Vec<(u32, RelativePoseCandidate, f64)>> = per_robot
            .into_iter()
            .map(|mut list| {
                list.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(y.1)));
                list.into_iter().map(|(t_s, _, reference, c)| (reference, c, t_s)).collect()
            })
            .collect();
        for (robot, list) in lists.iter().enumerate() {
            self.aligner.set_sighting_candidates(robot as u32, list);
        }
    }

    /// Counters of the robot-robot sighting store and the last pairing.
    pub fn sighting_stats(&self) -> SightingStats {
        self.sightings.stats()
    }

    /// The alignment of robot `robot_id`, `None` if unknown. In `Known` mode every robot is
    /// aligned with the identity.
    pub fn alignment_status(&self, robot_id: &str) -> Option<AlignmentStatus> {
        let &index = self.robot_index.get(robot_id)?;
        match self.config.start_pose {
            StartPoseMode::Known => Some(AlignmentStatus::known()),
            StartPoseMode::Estimate => self.aligner.status(index).cloned(),
        }
    }

    /// The stored alignment candidates of robot `robot_id` (landmark, grid and added ones,
    /// oldest first; sighting candidates are not in this list), empty if unknown or in `Known`
    /// mode.
    pub fn alignment_candidates(&self, robot_id: &str) -> &[crate::alignment::StoredCandidate] {
        match (self.config.start_pose, self.robot_index.get(robot_id)) {
            (StartPoseMode::Estimate, Some(&index)) => self.aligner.candidates(index),
            _ => &[],
        }
    }

    /// Adds evidence `reference_from_robot` from another source than landmark alignment (a
    /// robot-robot sighting, grid matching) to robot `robot_id`'s candidates
    /// ([`crate::alignment::Aligner::add_candidate`]); it takes effect at the next poll. An
    /// invalid candidate, unknown robots, or `Known` mode are refused and counted.
    pub fn add_candidate(
        &mut self,
        now_s: f64,
        robot_id: &str,
        reference_id: &str,
        candidate: &fleetmap_slam::alignment::RelativePoseCandidate,
    ) -> Result<(), CandidateError> {
        if self.config.start_pose != StartPoseMode::Estimate {
            self.aligner.count_refused();
            return Err(CandidateError::KnownMode);
        }
        let (Some(&robot), Some(&reference)) =
            (self.robot_index.get(robot_id), self.robot_index.get(reference_id))
        else {
            self.aligner.count_refused();
            return Err(CandidateError::UnknownRobot(format!("{robot_id} or {reference_id}")));
        };
        self.aligner.add_candidate(now_s, robot, reference, candidate)?;
        self.changed = true;
        Ok(())
    }

    /// The world-frame clusters of the aligned robots' landmarks from the current alignment
    /// (as [`fuse_world`] forms them); the landmark sets must be fresh.
    fn merged_world(&self) -> Vec<WorldLandmark> {
        let aligned: Vec<Option<Pose2>> = (0..self.robots.len() as u32)
            .map(|i| self.aligner.status(i).filter(|a| a.aligned).map(|a| a.world_from_robot))
            .collect();
        let links = self.aligner.correspondences();
        fuse_world(&self.landmark_sets, &aligned, &links, self.config.alignment.known_ids)
    }

    /// In [`StartPoseMode::Estimate`]: the merged world-frame landmarks, as the next version
    /// would serve them, from the alignment of the last poll (this does not poll); each with
    /// its members `(robot id, key)`. Empty in `Known` mode (see [`Self::fused_landmarks`]).
    pub fn world_landmarks(&mut self) -> Vec<(Vec<(String, LandmarkKey)>, FusedEstimate)> {
        if self.config.start_pose != StartPoseMode::Estimate {
            return Vec::new();
        }
        self.refresh_landmark_sets();
        self.merged_world()
            .into_iter()
            .map(|w| {
                let members =
                    w.members.iter().map(|&(r, key)| (self.robots[r as usize].id.clone(), key)).collect();
                (members, w.estimate)
            })
            .collect()
    }

    /// Builds the next [`MapVersion`] if anything changed since the last one (recomputing
    /// the dirty landmarks, polling the alignment and serializing the map once), else `None`.
    pub fn snapshot(&mut self, now_s: f64) -> Option<MapVersion> {
        self.poll_alignment(now_s);
        if !self.changed {
            return None;
        }
        Some(self.build_version(now_s))
    }

    /// Builds the next [`MapVersion`] even if nothing changed.
    pub fn build_version(&mut self, now_s: f64) -> MapVersion {
        self.refresh();
        self.poll_alignment(now_s);
        self.changed = false;
        self.version += 1;
        self.stats.versions += 1;
        let estimate = self.config.start_pose == StartPoseMode::Estimate;

        let mut order: Vec<&RobotState> = self.robots.iter().collect();
        order.sort_unstable_by(|a, b| a.id.cmp(&b.id));
        let index_of = |s: &RobotState| self.robot_index[&s.id];
        let world_from = |s: &RobotState| -> Option<Pose2> {
            if !estimate {
                return Some(Pose2::identity());
            }
            self.aligner.status(index_of(s)).filter(|a| a.aligned).map(|a| a.world_from_robot)
        };

        let mut landmarks = Vec::with_capacity(self.global.len());
        let mut layers = Vec::new();
        if estimate {
            let known_ids = self.config.alignment.known_ids;
            for w in self.merged_world() {
                let label = |&(r, key): &(u32, LandmarkKey)| {
                    landmark_label(&self.robots[r as usize].id, key, known_ids)
                };
                let members: Vec<String> = w.members.iter().map(label).collect();
                landmarks.push(LandmarkView::merged(members, &w.estimate));
            }
            for state in order.iter().filter(|s| world_from(s).is_none()) {
                let set = &self.landmark_sets[index_of(state) as usize];
                let layer_landmarks = set
                    .landmarks
                    .iter()
                    .map(|(key, e)| LandmarkView::labelled(landmark_label(&state.id, *key, known_ids), e))
                    .collect();
                layers.push(LayerView {
                    robot: state.id.clone(),
                    frame: state.id.clone(),
                    landmarks: layer_landmarks,
                });
            }
        } else {
            for (&id, slot) in &self.global {
                if let Some(f) = &slot.fused {
                    landmarks.push(LandmarkView::global(id, f));
                }
            }
            for state in &order {
                for (&id, slot) in &state.local {
                    if let Some(e) = &slot.estimate {
                        landmarks.push(LandmarkView::local(&state.id, id, e));
                    }
                }
            }
        }
        let robots: Vec<RobotView> = order
            .iter()
            .map(|s| {
                let world = world_from(s);
                let [x, y, theta] = s.pose.pose;
                let pose = match world {
                    Some(w) if estimate => {
                        let p = w.compose(&Pose2::new(x, y, theta));
                        [p.x, p.y, p.theta]
                    }
                    _ => s.pose.pose,
                };
                RobotView {
                    id: s.id.clone(),
                    pose,
                    aligned: world.is_some(),
                    last_seq: s.newest.map_or(0, |(_, seq)| seq),
                    messages: s.messages,
                }
            })
            .collect();
        let alignment = AlignmentView {
            version: self.version,
            mode: self.config.start_pose,
            anchor: if estimate {
                self.aligner.anchor().map(|a| self.robots[a as usize].id.clone())
            } else {
                None
            },
            robots: order
                .iter()
                .map(|s| {
                    let status = self.alignment_status(&s.id).expect("a known robot");
                    let reference = status.reference.map(|r| self.robots[r as usize].id.clone());
                    RobotAlignmentView::new(
                        &s.id,
                        &status,
                        reference,
                        self.grid_aligner.counts(self.robot_index[&s.id]),
                    )
                })
                .collect(),
        };
        let view = MapView { version: self.version, frame: "world", landmarks, layers, robots };

        let mut statuses: HashMap<String, RobotStatus> =
            self.robots.iter().zip(0..).map(|(s, index)| (s.id.clone(), self.status_of(s, index))).collect();
        for (id, counter) in &self.rejects {
            statuses.entry(id.clone()).or_insert_with(|| Self::rejected_status(id, counter));
        }
        let grid = self.grid.snapshot();
        let mut version =
            MapVersion::new(self.config.instance_id, view, statuses, self.stats, grid, alignment, now_s);
        version.trajectories =
            self.robots.iter_mut().map(|s| (s.id.clone(), s.trajectory.snapshot())).collect();
        version.changes = self.change_log.record(&version);
        version
    }
}

/// Why [`ServerCore::restore`] refused a stored state.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum RestoreError {
    /// The core already holds state: restore only into a new core.
    #[error("the core already holds {robots} robots: restore only into a new core")]
    NotEmpty {
        /// Robots it holds.
        robots: usize,
    },
    /// A stored robot id is not a valid robot id.
    #[error("stored robot id {0:?} is not a valid robot id")]
    InvalidRobotId(String),
    /// Two stored robots have the same id.
    #[error("robot {0:?} is stored twice")]
    DuplicateRobot(String),
    /// The stored grid resolution differs from the configured one.
    #[error("the store's grid resolution is {stored_mm} mm, the configuration says {configured_mm} mm")]
    GridResolution {
        /// The store's.
        stored_mm: u16,
        /// [`CoreConfig::grid_resolution_mm`].
        configured_mm: u16,
    },
    /// A stored robot has tiles but the store has no grid resolution.
    #[error("robot {0:?} has stored tiles but the store has no grid resolution")]
    TilesWithoutResolution(String),
}

/// Durability: what changed since the last commit, and rebuilding from a store (see
/// [`crate::durable`]).
impl ServerCore {
    /// Whether the accepted state changed since the last [`Self::durable_committed`].
    pub fn has_pending_durable(&self) -> bool {
        !self.pending.is_empty()
    }

    /// The records of everything that changed in the accepted state since the last
    /// [`Self::durable_committed`], each entity with its current state: the shell writes them
    /// in one transaction, then calls [`Self::durable_committed`]. Until then the same
    /// changes (and any newer) are returned again, so a failed commit loses nothing.
    pub fn pending_durable(&self) -> DurableBatch {
        let mut batch = DurableBatch {
            grid_resolution_mm: if self.pending.grid_resolution { self.grid.resolution_mm() } else { None },
            ..DurableBatch::default()
        };
        for (&robot, pending) in &self.pending.robots {
            let state = &self.robots[robot as usize];
            if pending.reset {
                batch.reset_robots.push(state.id.clone());
            }
            let mut landmarks = Vec::with_capacity(pending.landmarks.len());
            for &(scope, landmark) in &pending.landmarks {
                let contribution = match scope {
                    IdScope::Global => self
                        .global
                        .get(&landmark)
                        .and_then(|slot| slot.contributions.iter().find(|c| c.robot == robot)),
                    IdScope::Local => state.local.get(&landmark).map(|slot| &slot.contribution),
                };
                if let Some(c) = contribution {
                    landmarks.push(LandmarkRecord {
                        scope,
                        landmark,
                        stamp: c.stamp,
                        information: c.information,
                        information_vector: c.information_vector,
                    });
                }
            }
            let tiles = pending
                .tiles
                .iter()
                .filter_map(|&tile| {
                    let ((version, seq), cells) = self.grid.robot_tile(robot, tile)?;
                    Some(TileRecord { tile, version, seq, cells: Box::new(*cells) })
                })
                .collect();
            let (mut sightings, mut evicted_sightings) = (Vec::new(), Vec::new());
            for key in &pending.sightings {
                match self.sightings.record(&state.id, key) {
                    Some(record) => sightings.push(record),
                    None => evicted_sightings.push(key.clone()),
                }
            }
            batch.robots.push(RobotSnapshot {
                robot: self.robot_record(robot),
                landmarks,
                tiles,
                sightings,
                evicted_sightings,
            });
        }
        batch
    }

    /// The shell committed the last [`Self::pending_durable`] batch: forget those changes.
    pub fn durable_committed(&mut self) {
        self.pending = PendingChanges::default();
    }

    fn robot_record(&self, robot: u32) -> RobotRecord {
        let state = &self.robots[robot as usize];
        RobotRecord {
            robot_id: state.id.clone(),
            order: robot,
            epoch: state.epoch,
            newest: state.newest,
            pose: state.pose,
            stamp_s: state.stamp_s,
            landmarks_total: (state.landmarks_total, state.landmarks_stamp),
            tiles_total: (state.tiles_total, state.tiles_stamp),
            forgotten: state.forgotten,
        }
    }

    /// Everything the core's accepted state holds, as records: what a store holds after every
    /// batch was committed.
    pub fn stored_state(&self) -> StoredState {
        let robots = (0..self.robots.len() as u32)
            .map(|robot| {
                let state = &self.robots[robot as usize];
                let landmark = |scope, landmark, c: &Contribution| LandmarkRecord {
                    scope,
                    landmark,
                    stamp: c.stamp,
                    information: c.information,
                    information_vector: c.information_vector,
                };
                let mut landmarks: Vec<LandmarkRecord> = state
                    .global
                    .iter()
                    .filter_map(|&id| {
                        let c = self.global.get(&id)?.contributions.iter().find(|c| c.robot == robot)?;
                        Some(landmark(IdScope::Global, id, c))
                    })
                    .collect();
                landmarks.sort_unstable_by_key(|l| l.landmark);
                landmarks.extend(
                    state.local.iter().map(|(&id, slot)| landmark(IdScope::Local, id, &slot.contribution)),
                );
                let tiles = self
                    .grid
                    .robot_tiles(robot)
                    .map(|(tile, (version, seq), cells)| TileRecord {
                        tile,
                        version,
                        seq,
                        cells: Box::new(*cells),
                    })
                    .collect();
                RobotSnapshot {
                    robot: self.robot_record(robot),
                    landmarks,
                    tiles,
                    sightings: self.sightings.records(&state.id),
                    evicted_sightings: Vec::new(),
                }
            })
            .collect();
        StoredState { grid_resolution_mm: self.grid.resolution_mm(), robots }
    }

    /// Rebuilds a new core's accepted state from a store's: the robots (in their stored order),
    /// their entries and tiles, the grid resolution. The fused map of the next version is then
    /// the one the stored state gives (bit for bit the map of the core that wrote it, since
    /// fusion is a function of the stored entries); counters start at zero. Nothing restored
    /// is pending for the store.
    pub fn restore(&mut self, now_s: f64, stored: StoredState) -> Result<(), RestoreError> {
        if !self.robots.is_empty() {
            return Err(RestoreError::NotEmpty { robots: self.robots.len() });
        }
        let mut robots = stored.robots;
        robots.sort_by_key(|r| r.robot.order);
        let mut seen = std::collections::HashSet::new();
        for snapshot in &robots {
            let id = &snapshot.robot.robot_id;
            if !proto::keys::valid_robot_id(id) {
                return Err(RestoreError::InvalidRobotId(id.clone()));
            }
            if !seen.insert(id.as_str()) {
                return Err(RestoreError::DuplicateRobot(id.clone()));
            }
            if !snapshot.tiles.is_empty() && stored.grid_resolution_mm.is_none() {
                return Err(RestoreError::TilesWithoutResolution(id.clone()));
            }
        }
        if let Some(stored_mm) = stored.grid_resolution_mm {
            match self.grid.resolution_mm() {
                Some(configured_mm) if configured_mm != stored_mm => {
                    return Err(RestoreError::GridResolution { stored_mm, configured_mm });
                }
                _ => self.grid.fix_resolution(stored_mm),
            }
        }
        for RobotSnapshot { robot: record, landmarks, tiles, sightings, evicted_sightings: _ } in robots {
            let robot = self.add_robot(now_s, &record.robot_id, record.epoch, record.pose, record.stamp_s);
            let state = &mut self.robots[robot as usize];
            state.newest = record.newest;
            (state.landmarks_total, state.landmarks_stamp) = record.landmarks_total;
            (state.tiles_total, state.tiles_stamp) = record.tiles_total;
            state.forgotten = record.forgotten;
            if record.newest.is_some() {
                state.trajectory.record(record.stamp_s, record.pose.pose);
            }
            for l in landmarks {
                let entry = LandmarkEntry {
                    landmark: l.landmark,
                    scope: l.scope,
                    information: l.information,
                    information_vector: l.information_vector,
                };
                let contribution = Contribution::from_entry(robot, l.stamp, &entry);
                match l.scope {
                    IdScope::Global => self.apply_global(l.landmark, contribution),
                    IdScope::Local => self.apply_local(l.landmark, contribution),
                };
            }
            for t in tiles {
                let id = &self.robots[robot as usize].id;
                self.grid.apply_tile(robot, id, t.tile, (t.version, t.seq), *t.cells);
            }
            self.sightings.restore_observer(&self.robots[robot as usize].id, &sightings);
        }
        self.pending = PendingChanges::default();
        self.changed = true;
        Ok(())
    }
}

/// A landmark's id in the served map: `"<robot>/<id>"` for a local id, `"<robot>/g<id>"` for a
/// global id that is robot-local (`Estimate` mode without `known_ids`), `"<id>"` for a shared
/// global id.
fn landmark_label(robot: &str, key: LandmarkKey, known_ids: bool) -> String {
    match (key.global, known_ids) {
        (true, true) => key.id.to_string(),
        (true, false) => format!("{robot}/g{}", key.id),
        (false, _) => format!("{robot}/{}", key.id),
    }
}

/// The robot pose a message carries.
fn body_pose(body: &Body) -> &PoseEstimate {
    match body {
        Body::LandmarkInfo(info) => &info.pose,
        Body::GridTiles(grid) => &grid.pose,
        Body::RobotSightings(sightings) => &sightings.pose,
    }
}
