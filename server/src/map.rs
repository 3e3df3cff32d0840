//! Immutable map versions: what the HTTP API serves.
//!
//! [`ServerCore::snapshot`](crate::core::ServerCore::snapshot) builds one [`MapVersion`] per
//! change batch. Its `GET /api/v1/map` body is serialized once, when the version is built
//! ([`MapVersion::json`]), so serving a request is a reference-count increment; the ETag
//! ([`MapVersion::etag`]) names the version and the server instance.
//!
//! JSON shapes (all coordinates in the `world` frame, metres, radians):
//!
//! ```text
//! map:    {"version": 7, "frame": "world",
//!          "landmarks": [{"id": "17", "x": 1.0, "y": 2.0, "cov": [xx, xy, yy]}, ...],
//!          "robots": [{"id": "r1", "pose": [x, y, theta], "aligned": true,
//!                      "last_seq": 41, "messages": 42}]}
//! robot:  RobotStatus, plus "last_message_age_s" added by the handler
//! alignment: {"version": 7, "mode": "estimate", "anchor": "r1",
//!          "robots": [{"id": "r2", "aligned": true, "anchor": false,
//!                      "world_from_robot": {"x_m": 1.0, "y_m": 2.0, "theta_rad": 0.5},
//!                      "covariance": [[..3..], [..3..], [..3..]],
//!                      "evidence": {"accepted": {"landmarks": 3, "grid": 0, "sighting": 0},
//!                                   "rejected": {"landmarks": 1, "grid": 0, "sighting": 0}},
//!                      "last_changed_s": 12.5, "reference": "r1", "candidates": 4,
//!                      "attempts": 6, "refusals": 2}]}
//! ```
//!
//! Global landmarks have their numeric id as a string (`"17"`); a robot's local landmarks
//! are `"<robot>/<landmark>"` (`"r2/5"`).
//!
//! In `Estimate` start-pose mode ([`crate::alignment`]) a merged landmark also lists its
//! `"members"` (the robots' landmarks fused into it; its `id` is the first member's, a global
//! id that is robot-local is `"<robot>/g<id>"`), `"robots"[i].pose` is in the world frame for
//! aligned robots and in the robot's own frame for unaligned ones (`"aligned": false`), and
//! every unaligned robot's landmarks are in `"layers"`:
//! `[{"robot": "r3", "frame": "r3", "landmarks": [...]}]`, in that robot's own frame — never
//! in `"landmarks"`. In `Known` mode `members` and `layers` are absent and every robot is
//! `"aligned": true`.
//!
//! A version also holds the occupancy grid's [`GridSnapshot`] (shared with the versions
//! before it until the grid changes), which the `/api/v1/grid*` endpoints render.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use bytes::Bytes;
use serde::Serialize;

use crate::core::{CoreStats, FusedEstimate};
use crate::delta::ChangeIndex;
use crate::grid::GridSnapshot;
use crate::trajectory::TrajectorySnapshot;

/// One landmark of the served map.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct LandmarkView {
    /// `"<id>"` for a global landmark, `"<robot>/<id>"` for a robot's local one.
    pub id: String,
    /// Mean x in the world frame \[m\].
    pub x: f64,
    /// Mean y in the world frame \[m\].
    pub y: f64,
    /// Covariance `[xx, xy, yy]` \[m²\].
    pub cov: [f64; 3],
    /// `Estimate` mode: the robots' landmarks fused into this one (absent when empty).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub members: Vec<String>,
}

impl LandmarkView {
    /// A fused global landmark.
    pub fn global(id: u32, estimate: &FusedEstimate) -> Self {
        Self::new(id.to_string(), estimate)
    }

    /// Local landmark `id` of robot `robot`.
    pub fn local(robot: &str, id: u32, estimate: &FusedEstimate) -> Self {
        Self::new(format!("{robot}/{id}"), estimate)
    }

    /// A merged landmark of `Estimate` mode: its id is the first member's.
    pub fn merged(members: Vec<String>, estimate: &FusedEstimate) -> Self {
        let id = members.first().cloned().unwrap_or_default();
        Self { members, ..Self::new(id, estimate) }
    }

    /// A landmark with the given id.
    pub fn labelled(id: String, estimate: &FusedEstimate) -> Self {
        Self::new(id, estimate)
    }

    fn new(id: String, estimate: &FusedEstimate) -> Self {
        let [x, y] = estimate.mean_m;
        Self { id, x, y, cov: estimate.cov_m2, members: Vec::new() }
    }
}

/// One robot in the served map.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RobotView {
    /// Robot id.
    pub id: String,
    /// Latest pose `[x_m, y_m, theta_rad]`: in the world frame if `aligned`, else in the
    /// robot's own map frame.
    pub pose: [f64; 3],
    /// Whether the robot's frame is known in the world frame (always in `Known` mode).
    pub aligned: bool,
    /// Sequence number of its newest message in its current epoch.
    pub last_seq: u64,
    /// Valid messages received.
    pub messages: u64,
}

/// An unaligned robot's own landmarks, in its own frame (`Estimate` mode).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct LayerView {
    /// Robot id.
    pub robot: String,
    /// The frame of the coordinates: the robot's own map frame, named by its id.
    pub frame: String,
    /// Its landmarks.
    pub landmarks: Vec<LandmarkView>,
}

/// `{x_m, y_m, theta_rad}`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct PoseView {
    /// \[m\]
    pub x_m: f64,
    /// \[m\]
    pub y_m: f64,
    /// \[rad\]
    pub theta_rad: f64,
}

/// Candidate counts per kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct KindCounts {
    /// Landmark-map alignments.
    pub landmarks: usize,
    /// Grid alignments.
    pub grid: usize,
    /// Robot-robot sightings.
    pub sighting: usize,
}

impl KindCounts {
    fn of(counts: [usize; 3]) -> Self {
        // Indexed by `CandidateKind::index`: landmarks, grid, sighting.
        Self { landmarks: counts[0], grid: counts[1], sighting: counts[2] }
    }
}

/// Candidates accepted into and rejected from the last PCM decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct EvidenceView {
    /// In the accepted clique.
    pub accepted: KindCounts,
    /// Not in it (or all, if nothing was accepted).
    pub rejected: KindCounts,
}

/// One robot in `GET /api/v1/alignment`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RobotAlignmentView {
    /// Robot id.
    pub id: String,
    /// Whether `world_from_robot` is accepted.
    pub aligned: bool,
    /// Whether the robot is the anchor (its frame is the world frame).
    pub anchor: bool,
    /// The accepted transform (identity while unaligned).
    pub world_from_robot: PoseView,
    /// Its covariance over `[x, y, θ]`, row by row.
    pub covariance: [[f64; 3]; 3],
    /// PCM's tallies.
    pub evidence: EvidenceView,
    /// Server time of the last change of the alignment \[s\]; `null` if never.
    pub last_changed_s: Option<f64>,
    /// The robot the accepted candidate aligned it to.
    pub reference: Option<String>,
    /// Candidates stored.
    pub candidates: usize,
    /// Landmark alignments attempted.
    pub attempts: u64,
    /// Of which refused.
    pub refusals: u64,
    /// Grid alignments attempted, accepted (handed to PCM) and refused by reason.
    pub grid_alignment: crate::grid_alignment::GridAlignmentCounts,
}

impl RobotAlignmentView {
    /// The view of `status`; `reference` is the id of `status.reference`, `grid` the robot's
    /// grid-alignment counters.
    pub fn new(
        id: &str,
        status: &crate::alignment::AlignmentStatus,
        reference: Option<String>,
        grid: crate::grid_alignment::GridAlignmentCounts,
    ) -> Self {
        let p = status.world_from_robot;
        let c = &status.covariance;
        Self {
            id: id.to_owned(),
            aligned: status.aligned,
            anchor: status.anchor,
            world_from_robot: PoseView { x_m: p.x, y_m: p.y, theta_rad: p.theta },
            covariance: [0, 1, 2].map(|i| [0, 1, 2].map(|j| c[(i, j)])),
            evidence: EvidenceView {
                accepted: KindCounts::of(status.tally.accepted),
                rejected: KindCounts::of(status.tally.rejected),
            },
            last_changed_s: status.last_changed_s,
            reference,
            candidates: status.candidates,
            attempts: status.attempts,
            refusals: status.refusals,
            grid_alignment: grid,
        }
    }
}

/// The body of `GET /api/v1/alignment`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct AlignmentView {
    /// The map version it belongs to.
    pub version: u64,
    /// The start-pose mode: `"known"` or `"estimate"`.
    #[schema(value_type = String)]
    pub mode: crate::alignment::StartPoseMode,
    /// The anchor robot (`Estimate` mode, once known).
    pub anchor: Option<String>,
    /// Robots by id.
    pub robots: Vec<RobotAlignmentView>,
}

/// The body of `GET /api/v1/map`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct MapView {
    /// Version number (increases by one per version built by this server process).
    pub version: u64,
    /// Frame of every coordinate: always `"world"`.
    pub frame: &'static str,
    /// Global landmarks by id, then each robot's local landmarks, robots by id (`Estimate`
    /// mode: the merged landmarks of the aligned robots).
    pub landmarks: Vec<LandmarkView>,
    /// `Estimate` mode: each unaligned robot's landmarks in its own frame (absent when empty).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub layers: Vec<LayerView>,
    /// Robots by id.
    pub robots: Vec<RobotView>,
}

/// The body of `GET /api/v1/robots/{id}` (without the age, which the handler adds).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RobotStatus {
    /// Robot id.
    pub id: String,
    /// Current epoch (agent incarnation).
    pub epoch: u64,
    /// Latest pose `[x_m, y_m, theta_rad]`, `world_from_robot`.
    pub pose: [f64; 3],
    /// Its covariance, upper triangle `[xx, xy, xθ, yy, yθ, θθ]`.
    pub pose_cov: [f64; 6],
    /// The robot's clock when the latest pose was current \[s\].
    pub stamp_s: f64,
    /// Sequence number of the newest message in the current epoch.
    pub last_seq: u64,
    /// Valid messages received.
    pub messages: u64,
    /// Valid messages that changed nothing (duplicates, superseded, older epoch).
    pub stale: u64,
    /// Messages rejected (counted by the robot id of their key).
    pub rejected: u64,
    /// Rejected messages by reason ([`RejectReason::kind`](crate::core::RejectReason::kind)).
    #[schema(value_type = BTreeMap<String, u64>)]
    pub rejected_by_reason: BTreeMap<&'static str, u64>,
    /// Why the last rejected message was rejected; `None` if none was.
    pub last_rejection: Option<String>,
    /// Bytes of valid messages received.
    pub bytes: u64,
    /// Server time of the last valid message \[s since server start\]; `None` if none.
    #[serde(skip)]
    pub last_message_s: Option<f64>,
    /// Landmarks the robot currently contributes (live entries, global and local).
    pub landmarks_contributed: usize,
    /// Landmarks the robot reports holding in total.
    pub landmarks_total: u32,
    /// Grid tiles of the robot the server holds.
    pub grid_tiles: usize,
    /// Grid tiles the robot reports holding in total.
    pub grid_tiles_total: u32,
    /// Grid tiles ignored because the server's copy was as new or newer.
    pub stale_tiles: u64,
    /// Messages received again with an `(epoch, seq)` already seen (among the robot's last
    /// 1,024 seqs since the server started).
    pub duplicates: u64,
    /// Of those, messages that changed something (0 unless fusion double-applies).
    pub duplicates_applied: u64,
}

impl RobotStatus {
    /// Status of a robot of which only rejected messages were seen.
    pub fn rejected_only(id: &str, rejected: u64) -> Self {
        Self {
            id: id.to_owned(),
            epoch: 0,
            pose: [0.0; 3],
            pose_cov: [0.0; 6],
            stamp_s: 0.0,
            last_seq: 0,
            messages: 0,
            stale: 0,
            rejected,
            rejected_by_reason: BTreeMap::new(),
            last_rejection: None,
            bytes: 0,
            last_message_s: None,
            landmarks_contributed: 0,
            landmarks_total: 0,
            grid_tiles: 0,
            grid_tiles_total: 0,
            stale_tiles: 0,
            duplicates: 0,
            duplicates_applied: 0,
        }
    }
}

/// One immutable published state of the map.
#[derive(Debug, Clone)]
pub struct MapVersion {
    /// Version number (0: the empty map before any message).
    pub version: u64,
    /// The server instance (see [`CoreConfig::instance_id`](crate::core::CoreConfig::instance_id)).
    pub instance_id: u64,
    /// Strong ETag of this version, quoted: `"<instance>-<version>"`.
    pub etag: String,
    /// The `GET /api/v1/map` body, serialized once.
    pub json: Bytes,
    /// What `json` is the serialization of (for the filtered views and exports).
    pub view: Arc<MapView>,
    /// Every robot's status, by id (robots seen only through rejected messages included).
    pub robots: HashMap<String, RobotStatus>,
    /// Landmarks in the map.
    pub landmarks: usize,
    /// Core counters at the time the version was built.
    pub stats: CoreStats,
    /// The occupancy grid.
    pub grid: Arc<GridSnapshot>,
    /// Every robot's alignment (`GET /api/v1/alignment`).
    pub alignment: Arc<AlignmentView>,
    /// The `GET /api/v1/alignment` body, serialized once.
    pub alignment_json: Bytes,
    /// Server time when it was built \[s since server start\].
    pub built_s: f64,
    /// Every robot's recorded poses, by id (see [`crate::trajectory`]).
    pub trajectories: HashMap<String, Arc<TrajectorySnapshot>>,
    /// When each entity last changed (`GET /api/v1/map?since=`, see [`crate::delta`]).
    pub changes: Arc<ChangeIndex>,
}

impl MapVersion {
    /// Serializes `view` and wraps it with the robot statuses and the grid.
    pub fn new(
        instance_id: u64,
        view: MapView,
        robots: HashMap<String, RobotStatus>,
        stats: CoreStats,
        grid: Arc<GridSnapshot>,
        alignment: AlignmentView,
        built_s: f64,
    ) -> Self {
        // A `MapView` holds only strings, integers and floats; serde_json writes non-finite
        // floats as `null`, so serialization cannot fail.
        let json = serde_json::to_vec(&view).expect("map view serializes");
        let alignment_json = serde_json::to_vec(&alignment).expect("alignment view serializes");
        let view = Arc::new(view);
        Self {
            version: view.version,
            instance_id,
            etag: format!("\"{instance_id:x}-{}\"", view.version),
            json: Bytes::from(json),
            robots,
            landmarks: view.landmarks.len(),
            view,
            stats,
            grid,
            alignment: Arc::new(alignment),
            alignment_json: Bytes::from(alignment_json),
            built_s,
            trajectories: HashMap::new(),
            changes: Arc::default(),
        }
    }

    /// Version 0: no landmarks, no robots, no grid tiles.
    pub fn empty(instance_id: u64) -> Self {
        let view = MapView {
            version: 0,
            frame: "world",
            landmarks: Vec::new(),
            layers: Vec::new(),
            robots: Vec::new(),
        };
        let alignment = AlignmentView {
            version: 0,
            mode: crate::alignment::StartPoseMode::Known,
            anchor: None,
            robots: Vec::new(),
        };
        Self::new(instance_id, view, HashMap::new(), CoreStats::default(), Arc::default(), alignment, 0.0)
    }
}
