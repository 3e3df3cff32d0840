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

/// Most robot-robot sightings one [`RobotSightings`] message may carry (its constant size
/// budget; see [`MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE`](crate::MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE)).
pub const MAX_SIGHTING_ENTRIES: usize = 8;

/// Edge of an occupancy-grid tile \[cells\]: a tile is `GRID_TILE_CELLS × GRID_TILE_CELLS`
/// cells. Fixed by the wire format: [`GridTiles::tile_cells`] must equal it.
pub const GRID_TILE_CELLS: usize = 32;

/// Cells in one tile (`GRID_TILE_CELLS²`), which is also the size of a decoded tile \[bytes\].
pub const GRID_TILE_CELL_COUNT: usize = GRID_TILE_CELLS * GRID_TILE_CELLS;

/// Most tiles one [`GridTiles`] message may carry. The byte budget
/// ([`MAX_MESSAGE_BYTES`]) usually binds first; this caps the decoding work per message.
pub const MAX_GRID_TILES: usize = 64;

/// Largest accepted `|tile_x|` and `|tile_y|`: ±2²⁰ cells around the map origin (±52 km
/// at 5 cm).
pub const GRID_MAX_TILE_INDEX: i32 = 32_767;

/// Finest accepted grid resolution \[mm per cell\].
pub const GRID_MIN_RESOLUTION_MM: u16 = 10;

/// Coarsest accepted grid resolution \[mm per cell\].
pub const GRID_MAX_RESOLUTION_MM: u16 = 1_000;

/// The cells of one tile: quantized log-odds (see [`grid`](crate::grid)), row-major from the
/// tile's lower-left corner: `cells[iy * GRID_TILE_CELLS + ix]`.
pub type TileCells = [i8; GRID_TILE_CELL_COUNT];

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

impl Envelope {
    /// An envelope of the current [`WIRE_VERSION`].
    pub fn new(robot_id: String, epoch: u64, seq: u64, stamp_s: f64, body: Body) -> Self {
        Self { version: WIRE_VERSION, robot_id, epoch, seq, stamp_s, body }
    }
}

/// Message payloads.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub enum Body {
    /// The robot's latest contribution for some landmarks, plus its pose.
    LandmarkInfo(LandmarkInfo),
    /// The robot's latest state of some occupancy-grid tiles, plus its pose.
    GridTiles(GridTiles),
    /// Other robots this robot saw recently, plus its pose (appended in v1: older variants
    /// keep their indices, so this is not a new wire version).
    RobotSightings(RobotSightings),
}

impl Body {
    /// The landmark payload, if this is one.
    pub fn as_landmark_info(&self) -> Option<&LandmarkInfo> {
        match self {
            Body::LandmarkInfo(info) => Some(info),
            Body::GridTiles(_) | Body::RobotSightings(_) => None,
        }
    }

    /// The grid payload, if this is one.
    pub fn as_grid_tiles(&self) -> Option<&GridTiles> {
        match self {
            Body::GridTiles(tiles) => Some(tiles),
            Body::LandmarkInfo(_) | Body::RobotSightings(_) => None,
        }
    }

    /// The sightings payload, if this is one.
    pub fn as_robot_sightings(&self) -> Option<&RobotSightings> {
        match self {
            Body::RobotSightings(sightings) => Some(sightings),
            Body::LandmarkInfo(_) | Body::GridTiles(_) => None,
        }
    }

    /// The sender's pose carried by every body.
    pub fn pose(&self) -> &PoseEstimate {
        match self {
            Body::LandmarkInfo(info) => &info.pose,
            Body::GridTiles(grid) => &grid.pose,
            Body::RobotSightings(sightings) => &sightings.pose,
        }
    }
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

/// The robot's current state of up to [`MAX_GRID_TILES`] tiles of its occupancy grid, in its
/// map frame. Tiles are *state*, not increments: each one replaces this robot's previous copy
/// of the same tile. The whole envelope must fit in [`MAX_MESSAGE_BYTES`]; an agent packs
/// tiles until [`GRID_TILE_BUDGET_BYTES`](crate::codec::GRID_TILE_BUDGET_BYTES)
/// ([`grid::tiles_fitting`](crate::grid::tiles_fitting)) is used.
///
/// Geometry: cell `(ix, iy)` of tile `(tile_x, tile_y)` is the square
/// `[x, x + r) × [y, y + r)` with `x = (GRID_TILE_CELLS·tile_x + ix)·r`,
/// `y = (GRID_TILE_CELLS·tile_y + iy)·r` and `r = resolution_mm / 1000` m: the map origin is
/// a cell corner, and `ix` grows with x, `iy` with y.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub struct GridTiles {
    /// The robot's pose.
    pub pose: PoseEstimate,
    /// Edge of a cell \[mm\], [`GRID_MIN_RESOLUTION_MM`]..=[`GRID_MAX_RESOLUTION_MM`]. Every
    /// robot of a fleet must use the same resolution.
    pub resolution_mm: u16,
    /// Edge of a tile \[cells\]; must be [`GRID_TILE_CELLS`].
    pub tile_cells: u16,
    /// How many tiles the robot's grid holds in total (for progress reporting).
    pub tiles_total: u32,
    /// The tiles, at most one per `(tile_x, tile_y)`.
    pub tiles: Vec<TileEntry>,
}

/// One tile of a robot's occupancy grid.
#[derive(Debug, Clone, PartialEq, Eq, Encode, Decode)]
pub struct TileEntry {
    /// Tile column: the tile covers cells `GRID_TILE_CELLS·tile_x ..` in x.
    pub tile_x: i32,
    /// Tile row: the tile covers cells `GRID_TILE_CELLS·tile_y ..` in y.
    pub tile_y: i32,
    /// Version of the tile's cells within the robot's epoch, `≥ 1`: increases whenever the
    /// robot's cells of the tile change; a re-send of unchanged cells keeps it.
    pub version: u32,
    /// How `data` encodes the cells.
    pub encoding: TileEncoding,
    /// The [`TileCells`], encoded (see [`grid::encode_tile`](crate::grid::encode_tile)).
    pub data: Vec<u8>,
}

/// Up to [`MAX_SIGHTING_ENTRIES`] recent sightings of other robots by this robot. Unlike
/// landmark entries and tiles these are *events*, not state: each is identified by
/// `(sender, observed, t_s)`, so a receiver keeps one copy however often it is repeated, and a
/// sender repeats each one in a few messages to survive losses.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub struct RobotSightings {
    /// The robot's pose now.
    pub pose: PoseEstimate,
    /// The sightings, at most one per `(observed, t_s)`.
    pub entries: Vec<SightingEntry>,
}

/// One range-bearing measurement of another robot, with the observer's pose estimate when it
/// was taken.
#[derive(Debug, Clone, PartialEq, Encode, Decode)]
pub struct SightingEntry {
    /// The observer's clock when the measurement was taken \[s\] (the fleet's clocks must
    /// agree well within the pairing gap of the server).
    pub t_s: f64,
    /// The fleet id of the robot seen (as in its own [`Envelope::robot_id`]).
    pub observed: String,
    /// Distance to the robot seen, `> 0` \[m\].
    pub range_m: f64,
    /// Direction to it in the observer's body frame, counter-clockwise, 0 = forward \[rad\].
    pub bearing_rad: f64,
    /// The observer's pose estimate in its own map frame at `t_s`.
    pub pose: PoseEstimate,
}

/// How a [`TileEntry`]'s data encodes its [`TileCells`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Encode, Decode)]
pub enum TileEncoding {
    /// The [`GRID_TILE_CELL_COUNT`] cells as bytes (two's complement), uncompressed.
    Raw,
    /// A raw DEFLATE stream (RFC 1951, no zlib header) of the raw bytes; it must decode to
    /// exactly [`GRID_TILE_CELL_COUNT`] bytes and be at most that long itself.
    Deflate,
}

/// The server's answer to a robot's query on
/// [`robot_ack_key`](crate::keys::robot_ack_key)`(fleet, robot_id)`: how far the server has
/// *durably stored* that robot's messages. Not an [`Envelope`] (it flows from the server to a
/// robot and carries no map state); encoded with [`encode_ack`](crate::encode_ack), decoded
/// with [`decode_ack`](crate::decode_ack), at most
/// [`MAX_ACK_BYTES`](crate::codec::MAX_ACK_BYTES) bytes.
#[derive(Debug, Clone, PartialEq, Eq, Encode, Decode)]
pub struct Ack {
    /// Wire format version; always [`WIRE_VERSION`] when written by this build.
    pub version: u16,
    /// The robot the answer is about (the robot id of the query's key).
    pub robot_id: String,
    /// The largest `(epoch, seq)` of the robot's accepted messages whose effect is committed to
    /// the server's store; `None` if the server holds nothing of this robot.
    pub stored: Option<StoredSeq>,
}

impl Ack {
    /// An ack of the current [`WIRE_VERSION`].
    pub fn new(robot_id: String, stored: Option<StoredSeq>) -> Self {
        Self { version: WIRE_VERSION, robot_id, stored }
    }
}

/// A position in a robot's message stream: `(epoch, seq)` of one message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Encode, Decode)]
pub struct StoredSeq {
    /// The message's [`Envelope::epoch`].
    pub epoch: u64,
    /// The message's [`Envelope::seq`].
    pub seq: u64,
}
