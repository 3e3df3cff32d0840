//! The wire types. Layout rules:
//! - variants are only ever appended to enums (bincode encodes the variant index);
//! - a change to an existing type's layout is a new [`WIRE_VERSION`];
//! - golden byte fixtures in `proto/tests/data/v1/` freeze the encoding.

use bincode::{Decode, Encode};

/// Version of the wire format written by this build.
pub const WIRE_VERSION: u16 = 1;

/// Hard upper bound on one encoded envelope \[bytes\]. Decoding never allocates more than this.
pub const MAX_MESSAGE_BYTES: usize = 2048;

/// Most landmark entries one message may carry (its constant size budget).
pub const MAX_LANDMARK_ENTRIES: usize = 16;

/// Longest robot id [bytes of UTF-8].
pub const MAX_ROBOT_ID_LEN: usize = 64;

/// One message from a robot. `(epoch, seq)` orders a robot's messages: a larger epoch is a
/// newer incarnation of the agent (restart without state); within an epoch `seq` increases
/// by one per message.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub struct Envelope {
    /// Wire format version; always [`WIRE_VERSION`] when written by this build.
    pub version: u16,
    /// The sending robot's id (must match the key expression it was published on).
    pub robot_id: String,
    /// Incarnation of the agent: changes when an agent restarts without its state.
    pub epoch: u64,
    /// Sequence number within the epoch, starting at 0.
    pub seq: u64,
    /// The robot's clock when the state in the body was current \[s\].
    pub stamp_s: f64,
    /// The payload.
    pub body: Body,
}

/// Message payloads.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub enum Body {
    /// The robot's latest contribution for some landmarks, plus its pose.
    LandmarkInfo(LandmarkInfo),
}

/// Whose id space a landmark id belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Encode, Decode)]
pub enum IdScope {
    /// Fleet-wide id (simulator known-ID mode, barcodes): fused across robots.
    Global,
    /// Id assigned by this robot's data association: kept in the robot's own layer.
    Local,
}

/// A robot's pose estimate in its map frame.
#[derive(Debug, Clone, Copy, PartialEq, Encode, Decode)]
pub struct PoseEstimate {
    /// `[x_m, y_m, theta_rad]`.
    pub pose: [f64; 3],
    /// Covariance, upper triangle row-major: `[xx, xy, xθ, yy, yθ, θθ]`.
    pub cov: [f64; 6],
}

/// The robot's current marginal information about up to [`MAX_LANDMARK_ENTRIES`]
/// landmarks (robot pose marginalized out). Entries are *state*, not increments: each one
/// replaces this robot's previous entry for the same landmark.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub struct LandmarkInfo {
    /// The robot's pose.
    pub pose: PoseEstimate,
    /// How many landmarks the robot's map holds in total (for progress reporting).
    pub landmarks_total: u32,
    /// The entries.
    pub entries: Vec<LandmarkEntry>,
}

/// One landmark's marginal in information form, in the robot's map frame.
/// A zero `information` matrix retracts the robot's contribution (landmark deleted).
#[derive(Debug, Clone, Copy, PartialEq, Encode, Decode)]
pub struct LandmarkEntry {
    /// Landmark id, in `scope`'s id space.
    pub landmark: u32,
    /// Id space.
    pub scope: IdScope,
    /// Information matrix `Λ = Σ⁻¹`, 2×2 row-major `[xx, xy, yx, yy]` [1/m²].
    pub information: [f64; 4],
    /// Information vector `η = Λ μ` [1/m].
    pub information_vector: [f64; 2],
}
