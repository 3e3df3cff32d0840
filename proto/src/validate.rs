//! Semantic checks the server applies to a decoded [`Envelope`] before it trusts it.
//!
//! [`decode`](crate::decode) guarantees the structure (version, sizes); [`validate`] checks
//! the meaning:
//!
//! - the robot id passes [`valid_robot_id`] (and version and entry count are in bounds, so
//!   envelopes built in-process need no codec round trip);
//! - every float is finite;
//! - the pose is within [`MAX_COORDINATE_M`] of the origin, `|θ| ≤` [`MAX_ABS_THETA_RAD`],
//!   and its covariance diagonal (`xx`, `yy`, `θθ`) is `≥ 0`;
//! - each entry's information matrix `Λ` is symmetric (`|xy − yx| ≤ 1e-9 · scale`, where
//!   `scale` is its largest absolute element), positive semidefinite (`xx ≥ 0`, `yy ≥ 0`,
//!   `det ≥ −1e-9 · scale²`), has no element beyond [`MAX_INFORMATION`], and `η` has no
//!   element beyond [`MAX_INFORMATION_VECTOR`];
//! - when `Λ` is invertible (`det > 1e-12 · scale²`), the implied landmark mean `Λ⁻¹η` is
//!   within [`MAX_COORDINATE_M`] of the origin;
//! - a zero `Λ` (a retraction) has a zero `η`;
//! - no two entries share a `(landmark, scope)`.
//!
//! For a [`GridTiles`] body, besides the pose:
//!
//! - `resolution_mm` is within [`GRID_MIN_RESOLUTION_MM`]..=[`GRID_MAX_RESOLUTION_MM`] and
//!   `tile_cells` is [`GRID_TILE_CELLS`];
//! - at most [`MAX_GRID_TILES`] tiles, and the envelope encodes within [`MAX_MESSAGE_BYTES`];
//! - each tile's `|tile_x|`, `|tile_y|` are at most [`GRID_MAX_TILE_INDEX`], its version is
//!   `≥ 1`, and its data decodes ([`decode_tile`]) to exactly [`GRID_TILE_CELL_COUNT`](crate::GRID_TILE_CELL_COUNT) cells
//!   (an unknown encoding never gets this far: [`decode`](crate::decode) refuses it);
//! - no two tiles share a `(tile_x, tile_y)`.
//!
//! For a [`RobotSightings`] body, besides the pose:
//!
//! - at most [`MAX_SIGHTING_ENTRIES`] sightings;
//! - each sighting's `t_s` is finite, its observed robot id passes [`valid_robot_id`] and is
//!   not the sender's own, `range_m` is finite and in `(0,` [`MAX_SIGHTING_RANGE_M`]`]`,
//!   `bearing_rad` is finite with `|bearing| ≤` [`MAX_ABS_THETA_RAD`], and its pose passes the
//!   pose checks above (finite, in range, covariance diagonal `≥ 0`);
//! - no two sightings share an `(observed, t_s)`.
//!
//! Errors name the entry, tile or sighting index and the field.

use crate::codec::encoded_len;
use crate::grid::{TileDataError, decode_tile};
use crate::keys::valid_robot_id;
use crate::types::{
    Body, Envelope, GRID_MAX_RESOLUTION_MM, GRID_MAX_TILE_INDEX, GRID_MIN_RESOLUTION_MM, GRID_TILE_CELLS,
    GridTiles, IdScope, LandmarkEntry, MAX_GRID_TILES, MAX_LANDMARK_ENTRIES, MAX_MESSAGE_BYTES,
    MAX_SIGHTING_ENTRIES, PoseEstimate, RobotSightings, SightingEntry, TileCells, TileEntry, WIRE_VERSION,
};

/// Largest accepted distance of a pose or landmark mean from the map origin \[m\].
pub const MAX_COORDINATE_M: f64 = 1e6;

/// Largest accepted `|θ|` of a pose \[rad\]: `2π`, any angle at most one wrap away from
/// `(−π, π]`. Consumers must still normalize it.
pub const MAX_ABS_THETA_RAD: f64 = std::f64::consts::TAU;

/// Largest accepted absolute element of an information matrix [1/m²] (a standard deviation
/// of 1 µm).
pub const MAX_INFORMATION: f64 = 1e12;

/// Largest accepted absolute element of an information vector [1/m]. Implied by
/// [`MAX_INFORMATION`] and [`MAX_COORDINATE_M`] (`|η| ≤ √2 · 1e12 · 1e6`); checked directly
/// so a singular `Λ` cannot carry an absurd `η` either.
pub const MAX_INFORMATION_VECTOR: f64 = 2.0 * MAX_INFORMATION * MAX_COORDINATE_M;

/// Longest accepted robot-robot sighting range \[m\]: far beyond any camera or lidar that
/// identifies a robot, so a larger value is a corrupt message, not a measurement.
pub const MAX_SIGHTING_RANGE_M: f64 = 1e3;

/// Relative tolerance of the symmetry and semidefiniteness checks (of `Λ / scale`).
const TOLERANCE: f64 = 1e-9;

/// `Λ` counts as invertible when `det(Λ / scale) > RCOND` (condition number below ~1e12).
const RCOND: f64 = 1e-12;

/// Why [`validate`] rejected an envelope.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ValidationError {
    /// `version` is not [`WIRE_VERSION`].
    #[error("version {found} is not wire version {expected}")]
    WrongVersion {
        /// The envelope's version.
        found: u16,
        /// [`WIRE_VERSION`].
        expected: u16,
    },
    /// `robot_id` fails [`valid_robot_id`].
    #[error("robot id {robot_id:?} is not 1..=64 bytes of [A-Za-z0-9_-]")]
    InvalidRobotId {
        /// The offending id.
        robot_id: String,
    },
    /// More than [`MAX_LANDMARK_ENTRIES`] entries.
    #[error("{count} landmark entries, at most {MAX_LANDMARK_ENTRIES} are allowed")]
    TooManyEntries {
        /// Number of entries.
        count: usize,
    },
    /// `stamp_s` is NaN or infinite.
    #[error("stamp_s is not finite: {value:?}")]
    NonFiniteStamp {
        /// The value.
        value: f64,
    },
    /// The pose estimate is invalid.
    #[error("pose: {0}")]
    Pose(PoseError),
    /// A landmark entry is invalid.
    #[error("entry {index} (landmark {landmark}, {scope:?}): {error}")]
    Entry {
        /// Index of the entry in the message.
        index: usize,
        /// Its landmark id.
        landmark: u32,
        /// Its id scope.
        scope: IdScope,
        /// What is wrong.
        error: EntryError,
    },
    /// Two entries are for the same landmark.
    #[error("entry {index} (landmark {landmark}, {scope:?}): duplicates entry {first}")]
    DuplicateEntry {
        /// Index of the later entry.
        index: usize,
        /// Index of the earlier entry with the same `(landmark, scope)`.
        first: usize,
        /// The landmark id.
        landmark: u32,
        /// The id scope.
        scope: IdScope,
    },
    /// `resolution_mm` is outside the accepted range.
    #[error("resolution_mm {resolution_mm} is outside {GRID_MIN_RESOLUTION_MM}..={GRID_MAX_RESOLUTION_MM}")]
    GridResolution {
        /// The value.
        resolution_mm: u16,
    },
    /// `tile_cells` is not [`GRID_TILE_CELLS`].
    #[error("tile_cells {tile_cells} is not the fixed tile edge of {GRID_TILE_CELLS} cells")]
    GridTileCells {
        /// The value.
        tile_cells: u16,
    },
    /// More than [`MAX_GRID_TILES`] tiles.
    #[error("{count} grid tiles, at most {MAX_GRID_TILES} are allowed")]
    TooManyTiles {
        /// Number of tiles.
        count: usize,
    },
    /// The envelope would encode to more than [`MAX_MESSAGE_BYTES`].
    #[error("envelope encodes to {len} bytes, at most {MAX_MESSAGE_BYTES} are allowed")]
    TooLarge {
        /// Its encoded length \[bytes\].
        len: usize,
    },
    /// A grid tile is invalid.
    #[error("tile {index} ({tile_x}, {tile_y}): {error}")]
    Tile {
        /// Index of the tile in the message.
        index: usize,
        /// Its column.
        tile_x: i32,
        /// Its row.
        tile_y: i32,
        /// What is wrong.
        error: TileError,
    },
    /// More than [`MAX_SIGHTING_ENTRIES`] sightings.
    #[error("{count} robot sightings, at most {MAX_SIGHTING_ENTRIES} are allowed")]
    TooManySightings {
        /// Number of sightings.
        count: usize,
    },
    /// A robot sighting is invalid.
    #[error("sighting {index} (of {observed:?}): {error}")]
    Sighting {
        /// Index of the sighting in the message.
        index: usize,
        /// The robot id it names.
        observed: String,
        /// What is wrong.
        error: SightingError,
    },
    /// Two sightings name the same robot at the same time.
    #[error("sighting {index} (of {observed:?} at {t_s} s): duplicates sighting {first}")]
    DuplicateSighting {
        /// Index of the later sighting.
        index: usize,
        /// Index of the earlier one.
        first: usize,
        /// The robot id both name.
        observed: String,
        /// Their time \[s\].
        t_s: f64,
    },
    /// Two tiles have the same coordinates.
    #[error("tile {index} ({tile_x}, {tile_y}): duplicates tile {first}")]
    DuplicateTile {
        /// Index of the later tile.
        index: usize,
        /// Index of the earlier tile with the same coordinates.
        first: usize,
        /// Its column.
        tile_x: i32,
        /// Its row.
        tile_y: i32,
    },
}

/// What is wrong with a [`TileEntry`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum TileError {
    /// `|tile_x|` or `|tile_y|` is beyond [`GRID_MAX_TILE_INDEX`].
    #[error("{field} {value} is outside ±{GRID_MAX_TILE_INDEX}")]
    CoordinateOutOfRange {
        /// `"tile_x"` or `"tile_y"`.
        field: &'static str,
        /// The value.
        value: i32,
    },
    /// `version` is 0.
    #[error("version is 0 (tile versions start at 1)")]
    ZeroVersion,
    /// `data` does not decode to exactly [`GRID_TILE_CELL_COUNT`](crate::GRID_TILE_CELL_COUNT) cells.
    #[error("data ({encoding:?}): {error}")]
    Data {
        /// The tile's encoding.
        encoding: crate::types::TileEncoding,
        /// What is wrong.
        error: TileDataError,
    },
}

/// What is wrong with a [`SightingEntry`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SightingError {
    /// `t_s` is NaN or infinite.
    #[error("t_s is not finite: {value:?}")]
    NonFiniteStamp {
        /// The value.
        value: f64,
    },
    /// The observed robot id fails [`valid_robot_id`].
    #[error("observed robot id is not 1..=64 bytes of [A-Za-z0-9_-]")]
    InvalidObservedId,
    /// The robot claims to have seen itself.
    #[error("a robot cannot sight itself")]
    SelfSighting,
    /// `range_m` is NaN or infinite.
    #[error("range_m is not finite: {value:?}")]
    NonFiniteRange {
        /// The value.
        value: f64,
    },
    /// `range_m` is `≤ 0` or beyond [`MAX_SIGHTING_RANGE_M`].
    #[error("range_m {value:?} is outside (0, {MAX_SIGHTING_RANGE_M}] m")]
    RangeOutOfRange {
        /// The value.
        value: f64,
    },
    /// `bearing_rad` is NaN, infinite, or `|bearing| >` [`MAX_ABS_THETA_RAD`].
    #[error("bearing_rad {value:?} is not finite or outside [-2π, 2π]")]
    BearingOutOfRange {
        /// The value.
        value: f64,
    },
    /// The observer's pose is invalid.
    #[error("pose: {0}")]
    Pose(PoseError),
}

/// What is wrong with a [`PoseEstimate`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PoseError {
    /// An element of `pose` is NaN or infinite.
    #[error("pose[{index}] is not finite: {value:?}")]
    NonFinitePose {
        /// Index into `pose`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// An element of `cov` is NaN or infinite.
    #[error("cov[{index}] is not finite: {value:?}")]
    NonFiniteCov {
        /// Index into `cov`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The position is farther than [`MAX_COORDINATE_M`] from the origin.
    #[error("position ({x:?}, {y:?}) is more than {MAX_COORDINATE_M:e} m from the origin")]
    PositionOutOfRange {
        /// x \[m\].
        x: f64,
        /// y \[m\].
        y: f64,
    },
    /// `|θ| >` [`MAX_ABS_THETA_RAD`].
    #[error("theta {theta:?} rad is outside [-2π, 2π]")]
    ThetaOutOfRange {
        /// θ \[rad\].
        theta: f64,
    },
    /// A covariance diagonal element (`cov[0]`, `cov[3]` or `cov[5]`) is negative.
    #[error("variance cov[{index}] is negative: {value:?}")]
    NegativeVariance {
        /// Index into `cov`.
        index: usize,
        /// The value.
        value: f64,
    },
}

/// What is wrong with a [`LandmarkEntry`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum EntryError {
    /// An element of `information` is NaN or infinite.
    #[error("information[{index}] is not finite: {value:?}")]
    NonFiniteInformation {
        /// Index into `information`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// An element of `information_vector` is NaN or infinite.
    #[error("information_vector[{index}] is not finite: {value:?}")]
    NonFiniteInformationVector {
        /// Index into `information_vector`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// `|information[index]| >` [`MAX_INFORMATION`].
    #[error("information[{index}] is absurdly large: {value:?} 1/m²")]
    InformationTooLarge {
        /// Index into `information`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// `|information_vector[index]| >` [`MAX_INFORMATION_VECTOR`].
    #[error("information_vector[{index}] is absurdly large: {value:?} 1/m")]
    InformationVectorTooLarge {
        /// Index into `information_vector`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// `xy` and `yx` differ by more than the tolerance.
    #[error("information matrix not symmetric: xy={xy:?} yx={yx:?}")]
    NotSymmetric {
        /// `information[1]`.
        xy: f64,
        /// `information[2]`.
        yx: f64,
    },
    /// The information matrix has a negative eigenvalue.
    #[error("information matrix not positive semidefinite: xx={xx:?} yy={yy:?} det={det:?}")]
    NotPositiveSemidefinite {
        /// `information[0]`.
        xx: f64,
        /// `information[3]`.
        yy: f64,
        /// Determinant (of the symmetric part).
        det: f64,
    },
    /// The implied mean `Λ⁻¹η` is farther than [`MAX_COORDINATE_M`] from the origin.
    #[error("implied landmark mean ({x:?}, {y:?}) is more than {MAX_COORDINATE_M:e} m from the origin")]
    MeanOutOfRange {
        /// x \[m\].
        x: f64,
        /// y \[m\].
        y: f64,
    },
    /// A retraction (zero information matrix) with a nonzero information vector.
    #[error("zero information matrix (retraction) with nonzero information vector {eta:?}")]
    RetractionWithInformation {
        /// The information vector.
        eta: [f64; 2],
    },
}

/// Checks `envelope`'s semantics (see the [module docs](self)); the first problem found is
/// returned.
pub fn validate(envelope: &Envelope) -> Result<(), ValidationError> {
    validate_decoding_tiles(envelope).map(drop)
}

/// [`validate`], returning the decoded cells of a [`GridTiles`] body's tiles in message order
/// (none for other bodies), so that a receiver inflates each tile once.
pub fn validate_decoding_tiles(envelope: &Envelope) -> Result<Vec<TileCells>, ValidationError> {
    if envelope.version != WIRE_VERSION {
        return Err(ValidationError::WrongVersion { found: envelope.version, expected: WIRE_VERSION });
    }
    if !valid_robot_id(&envelope.robot_id) {
        return Err(ValidationError::InvalidRobotId { robot_id: envelope.robot_id.clone() });
    }
    if !envelope.stamp_s.is_finite() {
        return Err(ValidationError::NonFiniteStamp { value: envelope.stamp_s });
    }
    match &envelope.body {
        Body::LandmarkInfo(info) => {
            validate_pose(&info.pose).map_err(ValidationError::Pose)?;
            let entries = &info.entries;
            if entries.len() > MAX_LANDMARK_ENTRIES {
                return Err(ValidationError::TooManyEntries { count: entries.len() });
            }
            for (index, entry) in entries.iter().enumerate() {
                validate_entry(entry).map_err(|error| ValidationError::Entry {
                    index,
                    landmark: entry.landmark,
                    scope: entry.scope,
                    error,
                })?;
                let key = (entry.landmark, entry.scope);
                if let Some(first) = entries[..index].iter().position(|e| (e.landmark, e.scope) == key) {
                    return Err(ValidationError::DuplicateEntry {
                        index,
                        first,
                        landmark: entry.landmark,
                        scope: entry.scope,
                    });
                }
            }
            Ok(Vec::new())
        }
        Body::GridTiles(grid) => {
            validate_pose(&grid.pose).map_err(ValidationError::Pose)?;
            validate_grid(envelope, grid)
        }
        Body::RobotSightings(sightings) => {
            validate_pose(&sightings.pose).map_err(ValidationError::Pose)?;
            validate_sightings(&envelope.robot_id, sightings)?;
            Ok(Vec::new())
        }
    }
}

fn validate_sightings(sender: &str, sightings: &RobotSightings) -> Result<(), ValidationError> {
    let entries = &sightings.entries;
    if entries.len() > MAX_SIGHTING_ENTRIES {
        return Err(ValidationError::TooManySightings { count: entries.len() });
    }
    for (index, entry) in entries.iter().enumerate() {
        validate_sighting(sender, entry).map_err(|error| ValidationError::Sighting {
            index,
            observed: entry.observed.clone(),
            error,
        })?;
        // `t_s` is finite here, so `==` is the identity of the stamp (and `0.0 == -0.0`).
        if let Some(first) =
            entries[..index].iter().position(|e| e.observed == entry.observed && e.t_s == entry.t_s)
        {
            return Err(ValidationError::DuplicateSighting {
                index,
                first,
                observed: entry.observed.clone(),
                t_s: entry.t_s,
            });
        }
    }
    Ok(())
}

fn validate_sighting(sender: &str, entry: &SightingEntry) -> Result<(), SightingError> {
    if !entry.t_s.is_finite() {
        return Err(SightingError::NonFiniteStamp { value: entry.t_s });
    }
    if !valid_robot_id(&entry.observed) {
        return Err(SightingError::InvalidObservedId);
    }
    if entry.observed == sender {
        return Err(SightingError::SelfSighting);
    }
    if !entry.range_m.is_finite() {
        return Err(SightingError::NonFiniteRange { value: entry.range_m });
    }
    if !(entry.range_m > 0.0 && entry.range_m <= MAX_SIGHTING_RANGE_M) {
        return Err(SightingError::RangeOutOfRange { value: entry.range_m });
    }
    if !(entry.bearing_rad.is_finite() && entry.bearing_rad.abs() <= MAX_ABS_THETA_RAD) {
        return Err(SightingError::BearingOutOfRange { value: entry.bearing_rad });
    }
    validate_pose(&entry.pose).map_err(SightingError::Pose)
}

fn validate_grid(envelope: &Envelope, grid: &GridTiles) -> Result<Vec<TileCells>, ValidationError> {
    if !(GRID_MIN_RESOLUTION_MM..=GRID_MAX_RESOLUTION_MM).contains(&grid.resolution_mm) {
        return Err(ValidationError::GridResolution { resolution_mm: grid.resolution_mm });
    }
    if usize::from(grid.tile_cells) != GRID_TILE_CELLS {
        return Err(ValidationError::GridTileCells { tile_cells: grid.tile_cells });
    }
    let tiles = &grid.tiles;
    if tiles.len() > MAX_GRID_TILES {
        return Err(ValidationError::TooManyTiles { count: tiles.len() });
    }
    let len = encoded_len(envelope);
    if len > MAX_MESSAGE_BYTES {
        return Err(ValidationError::TooLarge { len });
    }
    let mut cells = Vec::with_capacity(tiles.len());
    for (index, tile) in tiles.iter().enumerate() {
        let (tile_x, tile_y) = (tile.tile_x, tile.tile_y);
        if let Some(first) = tiles[..index].iter().position(|t| (t.tile_x, t.tile_y) == (tile_x, tile_y)) {
            return Err(ValidationError::DuplicateTile { index, first, tile_x, tile_y });
        }
        let decoded =
            validate_tile(tile).map_err(|error| ValidationError::Tile { index, tile_x, tile_y, error })?;
        cells.push(decoded);
    }
    Ok(cells)
}

fn validate_tile(tile: &TileEntry) -> Result<TileCells, TileError> {
    for (field, value) in [("tile_x", tile.tile_x), ("tile_y", tile.tile_y)] {
        if value.unsigned_abs() > GRID_MAX_TILE_INDEX.unsigned_abs() {
            return Err(TileError::CoordinateOutOfRange { field, value });
        }
    }
    if tile.version == 0 {
        return Err(TileError::ZeroVersion);
    }
    decode_tile(tile.encoding, &tile.data).map_err(|error| TileError::Data { encoding: tile.encoding, error })
}

/// Index of the first non-finite element of `values`.
fn first_non_finite(values: &[f64]) -> Option<(usize, f64)> {
    values.iter().copied().enumerate().find(|(_, v)| !v.is_finite())
}

fn validate_pose(pose: &PoseEstimate) -> Result<(), PoseError> {
    if let Some((index, value)) = first_non_finite(&pose.pose) {
        return Err(PoseError::NonFinitePose { index, value });
    }
    if let Some((index, value)) = first_non_finite(&pose.cov) {
        return Err(PoseError::NonFiniteCov { index, value });
    }
    let [x, y, theta] = pose.pose;
    if x.hypot(y) > MAX_COORDINATE_M {
        return Err(PoseError::PositionOutOfRange { x, y });
    }
    if theta.abs() > MAX_ABS_THETA_RAD {
        return Err(PoseError::ThetaOutOfRange { theta });
    }
    for index in [0, 3, 5] {
        let value = pose.cov[index];
        if value < 0.0 {
            return Err(PoseError::NegativeVariance { index, value });
        }
    }
    Ok(())
}

fn validate_entry(entry: &LandmarkEntry) -> Result<(), EntryError> {
    let info = entry.information;
    let eta = entry.information_vector;
    if let Some((index, value)) = first_non_finite(&info) {
        return Err(EntryError::NonFiniteInformation { index, value });
    }
    if let Some((index, value)) = first_non_finite(&eta) {
        return Err(EntryError::NonFiniteInformationVector { index, value });
    }
    if let Some((index, &value)) = info.iter().enumerate().find(|(_, v)| v.abs() > MAX_INFORMATION) {
        return Err(EntryError::InformationTooLarge { index, value });
    }
    if let Some((index, &value)) = eta.iter().enumerate().find(|(_, v)| v.abs() > MAX_INFORMATION_VECTOR) {
        return Err(EntryError::InformationVectorTooLarge { index, value });
    }

    let [xx, xy, yx, yy] = info;
    let scale = info.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if scale == 0.0 {
        // Retraction.
        return if eta == [0.0, 0.0] { Ok(()) } else { Err(EntryError::RetractionWithInformation { eta }) };
    }
    // Work on `Λ / scale` (largest element ±1) so that no product under- or overflows.
    let [a, b, c, d] = info.map(|v| v / scale);
    if (b - c).abs() > TOLERANCE {
        return Err(EntryError::NotSymmetric { xy, yx });
    }
    let off = 0.5 * (b + c);
    let det = a * d - off * off;
    if xx < 0.0 || yy < 0.0 || det < -TOLERANCE {
        return Err(EntryError::NotPositiveSemidefinite { xx, yy, det: det * scale * scale });
    }
    if det > RCOND {
        // Λ⁻¹η = (Λ/scale)⁻¹ η / scale.
        let x = (d * eta[0] - off * eta[1]) / det / scale;
        let y = (a * eta[1] - off * eta[0]) / det / scale;
        // A tiny `Λ` can make the mean overflow to infinity; NaN is checked defensively.
        let distance = x.hypot(y);
        if distance.is_nan() || distance > MAX_COORDINATE_M {
            return Err(EntryError::MeanOutOfRange { x, y });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::{GRID_TILE_CELL_COUNT, LandmarkInfo};

    fn entry(landmark: u32, information: [f64; 4], mean: [f64; 2]) -> LandmarkEntry {
        let [xx, xy, yx, yy] = information;
        LandmarkEntry {
            landmark,
            scope: IdScope::Global,
            information,
            information_vector: [xx * mean[0] + xy * mean[1], yx * mean[0] + yy * mean[1]],
        }
    }

    fn envelope(entries: Vec<LandmarkEntry>) -> Envelope {
        Envelope {
            version: WIRE_VERSION,
            robot_id: "r1".into(),
            epoch: 1,
            seq: 2,
            stamp_s: 3.5,
            body: Body::LandmarkInfo(LandmarkInfo {
                pose: PoseEstimate { pose: [1.0, -2.0, 0.5], cov: [0.1, 0.01, 0.0, 0.2, 0.0, 0.05] },
                landmarks_total: 10,
                entries,
            }),
        }
    }

    fn pose_mut(env: &mut Envelope) -> &mut PoseEstimate {
        match &mut env.body {
            Body::LandmarkInfo(info) => &mut info.pose,
            Body::GridTiles(grid) => &mut grid.pose,
            Body::RobotSightings(sightings) => &mut sightings.pose,
        }
    }

    fn entry_error(e: LandmarkEntry) -> EntryError {
        match validate(&envelope(vec![e])) {
            Err(ValidationError::Entry { index: 0, error, .. }) => error,
            other => panic!("expected an entry error, got {other:?}"),
        }
    }

    #[test]
    fn accepts_typical_messages() {
        let entries = vec![
            entry(0, [4.0, 0.5, 0.5, 2.0], [10.0, -3.0]),
            entry(1, [1e6, 0.0, 0.0, 1e6], [-999_999.0, 0.0]),
            // Rank one (a bearing-only constraint): singular, no mean check.
            entry(2, [1.0, 1.0, 1.0, 1.0], [5.0, 5.0]),
            // Retraction.
            entry(3, [0.0; 4], [0.0, 0.0]),
            // Same id, other scope.
            LandmarkEntry { scope: IdScope::Local, ..entry(0, [1.0, 0.0, 0.0, 1.0], [0.0, 0.0]) },
        ];
        assert_eq!(validate(&envelope(entries)), Ok(()));
        let mut env = envelope(vec![]);
        pose_mut(&mut env).pose[2] = -MAX_ABS_THETA_RAD;
        assert_eq!(validate(&env), Ok(()));
    }

    #[test]
    fn envelope_errors() {
        let mut env = envelope(vec![]);
        env.robot_id = "a/b".into();
        assert!(matches!(validate(&env), Err(ValidationError::InvalidRobotId { .. })));
        let mut env = envelope(vec![]);
        env.version = 2;
        assert!(matches!(validate(&env), Err(ValidationError::WrongVersion { found: 2, .. })));
        let mut env = envelope(vec![]);
        env.stamp_s = f64::NAN;
        assert!(matches!(validate(&env), Err(ValidationError::NonFiniteStamp { .. })));
        let env = envelope(vec![entry(0, [1.0, 0.0, 0.0, 1.0], [0.0; 2]); 17]);
        assert_eq!(validate(&env), Err(ValidationError::TooManyEntries { count: 17 }));
    }

    #[test]
    fn pose_errors() {
        let check = |edit: fn(&mut PoseEstimate)| {
            let mut env = envelope(vec![]);
            edit(pose_mut(&mut env));
            match validate(&env) {
                Err(ValidationError::Pose(e)) => e,
                other => panic!("expected a pose error, got {other:?}"),
            }
        };
        assert!(matches!(check(|p| p.pose[1] = f64::INFINITY), PoseError::NonFinitePose { index: 1, .. }));
        assert!(matches!(check(|p| p.cov[4] = f64::NAN), PoseError::NonFiniteCov { index: 4, .. }));
        assert!(matches!(check(|p| p.pose[0] = 1.1e6), PoseError::PositionOutOfRange { .. }));
        assert!(matches!(check(|p| p.pose[2] = 7.0), PoseError::ThetaOutOfRange { .. }));
        assert!(matches!(check(|p| p.cov[5] = -1e-3), PoseError::NegativeVariance { index: 5, .. }));
        // Off-diagonal covariance may be negative.
        let mut env = envelope(vec![]);
        pose_mut(&mut env).cov[1] = -0.05;
        assert_eq!(validate(&env), Ok(()));
    }

    #[test]
    fn entry_errors() {
        let e = entry(17, [1.0, 1.0, 2.0, 4.0], [0.0; 2]);
        let err = validate(&envelope(vec![entry(0, [1.0, 0.0, 0.0, 1.0], [0.0; 2]), e]));
        assert_eq!(
            err.unwrap_err().to_string(),
            "entry 1 (landmark 17, Global): information matrix not symmetric: xy=1.0 yx=2.0"
        );
        assert!(matches!(
            entry_error(entry(0, [1.0, f64::NAN, 0.0, 1.0], [0.0; 2])),
            EntryError::NonFiniteInformation { index: 1, .. }
        ));
        let mut e = entry(0, [1.0, 0.0, 0.0, 1.0], [0.0; 2]);
        e.information_vector[1] = f64::NEG_INFINITY;
        assert!(matches!(entry_error(e), EntryError::NonFiniteInformationVector { index: 1, .. }));
        assert!(matches!(
            entry_error(entry(0, [2e12, 0.0, 0.0, 1.0], [0.0; 2])),
            EntryError::InformationTooLarge { index: 0, .. }
        ));
        let mut e = entry(0, [1.0, 1.0, 1.0, 1.0], [0.0; 2]);
        e.information_vector = [3e18, 3e18];
        assert!(matches!(entry_error(e), EntryError::InformationVectorTooLarge { index: 0, .. }));
        assert!(matches!(
            entry_error(entry(0, [-1.0, 0.0, 0.0, 1.0], [0.0; 2])),
            EntryError::NotPositiveSemidefinite { .. }
        ));
        assert!(matches!(
            entry_error(entry(0, [1.0, 2.0, 2.0, 1.0], [0.0; 2])),
            EntryError::NotPositiveSemidefinite { .. }
        ));
        assert!(matches!(
            entry_error(entry(0, [1.0, 0.0, 0.0, 1.0], [2e6, 0.0])),
            EntryError::MeanOutOfRange { .. }
        ));
        let mut e = entry(0, [0.0; 4], [0.0; 2]);
        e.information_vector = [0.0, 1e-3];
        assert!(matches!(entry_error(e), EntryError::RetractionWithInformation { .. }));
    }

    #[test]
    fn tolerances_scale_with_the_matrix() {
        // Asymmetry below 1e-9 relative passes, above fails, at any scale.
        for s in [1e-6, 1.0, 1e9] {
            let ok = entry(0, [s, 0.5 * s, 0.5 * s * (1.0 + 1e-10), s], [0.0; 2]);
            assert_eq!(validate(&envelope(vec![ok])), Ok(()), "scale {s}");
            let bad = entry(0, [s, 0.5 * s, 0.5 * s * (1.0 + 1e-8), s], [0.0; 2]);
            assert!(matches!(entry_error(bad), EntryError::NotSymmetric { .. }), "scale {s}");
        }
        // A tiny but well-conditioned `Λ` whose mean overflows is rejected, not accepted.
        let mut e = entry(0, [1e-200, 0.0, 0.0, 1e-200], [0.0; 2]);
        e.information_vector = [1.0, 0.0];
        assert!(matches!(entry_error(e), EntryError::MeanOutOfRange { .. }));
    }

    #[test]
    fn duplicates() {
        let e = entry(5, [1.0, 0.0, 0.0, 1.0], [0.0; 2]);
        let other = entry(6, [1.0, 0.0, 0.0, 1.0], [0.0; 2]);
        assert_eq!(
            validate(&envelope(vec![e, other, e])),
            Err(ValidationError::DuplicateEntry { index: 2, first: 0, landmark: 5, scope: IdScope::Global })
        );
    }

    fn grid(tiles: Vec<TileEntry>) -> Envelope {
        Envelope {
            body: Body::GridTiles(GridTiles {
                pose: PoseEstimate { pose: [1.0, -2.0, 0.5], cov: [0.1, 0.01, 0.0, 0.2, 0.0, 0.05] },
                resolution_mm: 50,
                tile_cells: GRID_TILE_CELLS as u16,
                tiles_total: 7,
                tiles,
            }),
            ..envelope(vec![])
        }
    }

    fn grid_mut(env: &mut Envelope) -> &mut GridTiles {
        match &mut env.body {
            Body::GridTiles(grid) => grid,
            Body::LandmarkInfo(_) | Body::RobotSightings(_) => unreachable!("a grid envelope"),
        }
    }

    fn tile(tile_x: i32, tile_y: i32, fill: i8) -> TileEntry {
        TileEntry::from_cells(tile_x, tile_y, 1, &[fill; GRID_TILE_CELL_COUNT])
    }

    fn tile_error(t: TileEntry) -> TileError {
        match validate(&grid(vec![tile(0, 0, 1), t])) {
            Err(ValidationError::Tile { index: 1, error, .. }) => error,
            other => panic!("expected a tile error, got {other:?}"),
        }
    }

    #[test]
    fn accepts_grid_messages_and_returns_their_cells() {
        let edge = GRID_MAX_TILE_INDEX;
        let tiles = vec![tile(0, 0, 0), tile(-edge, edge, -32), tile(edge, -edge, 56), tile(1, 0, 0)];
        let env = grid(tiles);
        let cells = validate_decoding_tiles(&env).unwrap();
        assert_eq!(cells, vec![[0; GRID_TILE_CELL_COUNT], [-32; 1024], [56; 1024], [0; 1024]]);
        assert_eq!(validate_decoding_tiles(&envelope(vec![])), Ok(vec![]));
        for resolution_mm in [GRID_MIN_RESOLUTION_MM, GRID_MAX_RESOLUTION_MM] {
            let mut env = grid(vec![]);
            grid_mut(&mut env).resolution_mm = resolution_mm;
            assert_eq!(validate(&env), Ok(()));
        }
    }

    #[test]
    fn grid_errors_name_the_tile_and_the_field() {
        let mut env = grid(vec![]);
        grid_mut(&mut env).resolution_mm = 5;
        assert_eq!(validate(&env), Err(ValidationError::GridResolution { resolution_mm: 5 }));
        grid_mut(&mut env).resolution_mm = 1001;
        assert_eq!(validate(&env), Err(ValidationError::GridResolution { resolution_mm: 1001 }));
        let mut env = grid(vec![]);
        grid_mut(&mut env).tile_cells = 16;
        assert_eq!(
            validate(&env).unwrap_err().to_string(),
            "tile_cells 16 is not the fixed tile edge of 32 cells"
        );
        let mut env = grid(vec![]);
        pose_mut(&mut env).pose[0] = f64::NAN;
        assert!(matches!(
            validate(&env),
            Err(ValidationError::Pose(PoseError::NonFinitePose { index: 0, .. }))
        ));

        let err = validate(&grid(vec![tile(0, 0, 1), tile(40_000, 2, 1)])).unwrap_err();
        assert_eq!(err.to_string(), "tile 1 (40000, 2): tile_x 40000 is outside ±32767");
        assert_eq!(
            tile_error(tile(3, i32::MIN, 1)),
            TileError::CoordinateOutOfRange { field: "tile_y", value: i32::MIN }
        );
        assert_eq!(tile_error(TileEntry { version: 0, ..tile(3, 3, 1) }), TileError::ZeroVersion);
        let short = TileEntry { encoding: crate::TileEncoding::Raw, data: vec![0; 1000], ..tile(3, 3, 1) };
        assert_eq!(
            validate(&grid(vec![tile(0, 0, 1), short])).unwrap_err().to_string(),
            "tile 1 (3, 3): data (Raw): raw data is 1000 bytes, expected exactly 1024"
        );
        let mut truncated = tile(3, 3, 7);
        truncated.data.pop();
        assert!(matches!(
            tile_error(truncated),
            TileError::Data { encoding: crate::TileEncoding::Deflate, error: TileDataError::Corrupt { .. } }
        ));
        assert_eq!(
            validate(&grid(vec![tile(0, 0, 1), tile(5, 5, 1), tile(0, 0, 2)])),
            Err(ValidationError::DuplicateTile { index: 2, first: 0, tile_x: 0, tile_y: 0 })
        );
        // Same coordinates swapped are different tiles.
        assert_eq!(validate(&grid(vec![tile(1, 2, 1), tile(2, 1, 1)])), Ok(()));

        let count = MAX_GRID_TILES + 1;
        let many = (0..count as i32).map(|i| tile(i, 0, 0)).collect();
        assert_eq!(validate(&grid(many)), Err(ValidationError::TooManyTiles { count }));
        let raw = TileEntry {
            encoding: crate::TileEncoding::Raw,
            data: vec![0; GRID_TILE_CELL_COUNT],
            ..tile(0, 0, 0)
        };
        let two_raw = grid(vec![raw.clone(), TileEntry { tile_x: 1, ..raw }]);
        assert!(
            matches!(validate(&two_raw), Err(ValidationError::TooLarge { len }) if len > MAX_MESSAGE_BYTES)
        );
    }

    fn sighting(observed: &str, t_s: f64, range_m: f64, bearing_rad: f64) -> SightingEntry {
        SightingEntry {
            t_s,
            observed: observed.into(),
            range_m,
            bearing_rad,
            pose: PoseEstimate { pose: [0.5, 1.0, -0.2], cov: [0.01, 0.0, 0.0, 0.01, 0.0, 0.001] },
        }
    }

    fn sightings(entries: Vec<SightingEntry>) -> Envelope {
        Envelope {
            body: Body::RobotSightings(RobotSightings {
                pose: PoseEstimate { pose: [1.0, -2.0, 0.5], cov: [0.1, 0.01, 0.0, 0.2, 0.0, 0.05] },
                entries,
            }),
            ..envelope(vec![])
        }
    }

    fn sighting_error(e: SightingEntry) -> SightingError {
        match validate(&sightings(vec![sighting("r2", 0.0, 1.0, 0.0), e])) {
            Err(ValidationError::Sighting { index: 1, error, .. }) => error,
            other => panic!("expected a sighting error, got {other:?}"),
        }
    }

    #[test]
    fn accepts_sighting_messages() {
        let entries = vec![
            sighting("r2", 10.0, 3.5, 0.4),
            sighting("r3", 10.0, 0.8, -0.6),
            // The same robot at another time, and the bounds themselves.
            sighting("r2", 10.25, MAX_SIGHTING_RANGE_M, -MAX_ABS_THETA_RAD),
        ];
        assert_eq!(validate(&sightings(entries)), Ok(()));
        assert_eq!(validate(&sightings(vec![])), Ok(()));
        assert_eq!(validate_decoding_tiles(&sightings(vec![sighting("r2", 0.0, 1.0, 0.0)])), Ok(vec![]));
    }

    #[test]
    fn sighting_errors_name_the_sighting_and_the_field() {
        assert_eq!(
            sighting_error(sighting("r2", 1.0, f64::NAN, 0.0)).to_string(),
            "range_m is not finite: NaN"
        );
        assert!(matches!(
            sighting_error(sighting("r2", 1.0, 0.0, 0.0)),
            SightingError::RangeOutOfRange { value } if value == 0.0
        ));
        assert!(matches!(
            sighting_error(sighting("r2", 1.0, -1.0, 0.0)),
            SightingError::RangeOutOfRange { .. }
        ));
        assert!(matches!(
            sighting_error(sighting("r2", 1.0, 1e4, 0.0)),
            SightingError::RangeOutOfRange { .. }
        ));
        assert!(matches!(
            sighting_error(sighting("r2", 1.0, 1.0, f64::INFINITY)),
            SightingError::BearingOutOfRange { .. }
        ));
        assert!(matches!(
            sighting_error(sighting("r2", 1.0, 1.0, 7.0)),
            SightingError::BearingOutOfRange { .. }
        ));
        assert!(matches!(
            sighting_error(sighting("r2", f64::NAN, 1.0, 0.0)),
            SightingError::NonFiniteStamp { .. }
        ));
        assert_eq!(sighting_error(sighting("a/b", 1.0, 1.0, 0.0)), SightingError::InvalidObservedId);
        // The envelope's robot is "r1".
        assert_eq!(sighting_error(sighting("r1", 1.0, 1.0, 0.0)), SightingError::SelfSighting);
        let mut bad_pose = sighting("r2", 1.0, 1.0, 0.0);
        bad_pose.pose.cov[3] = -0.1;
        assert!(matches!(
            sighting_error(bad_pose),
            SightingError::Pose(PoseError::NegativeVariance { index: 3, .. })
        ));
        let err = validate(&sightings(vec![sighting("r2", 0.0, 1.0, 0.0), sighting("r3", 2.0, -1.0, 0.0)]));
        assert_eq!(
            err.unwrap_err().to_string(),
            "sighting 1 (of \"r3\"): range_m -1.0 is outside (0, 1000] m"
        );
        assert_eq!(
            validate(&sightings(vec![
                sighting("r2", 1.0, 1.0, 0.0),
                sighting("r3", 1.0, 2.0, 0.0),
                sighting("r2", 1.0, 3.0, 0.1),
            ])),
            Err(ValidationError::DuplicateSighting { index: 2, first: 0, observed: "r2".into(), t_s: 1.0 })
        );
        let count = MAX_SIGHTING_ENTRIES + 1;
        let many = (0..count).map(|i| sighting("r2", i as f64, 1.0, 0.0)).collect();
        assert_eq!(validate(&sightings(many)), Err(ValidationError::TooManySightings { count }));
        let mut env = sightings(vec![]);
        pose_mut(&mut env).pose[2] = f64::NAN;
        assert!(matches!(
            validate(&env),
            Err(ValidationError::Pose(PoseError::NonFinitePose { index: 2, .. }))
        ));
    }
}
