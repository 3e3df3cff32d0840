//! The versioned, size-limited codec: [`encode`] and [`decode`].
//!
//! Both sides enforce the same structural bounds, so every envelope [`encode`] writes,
//! [`decode`] reads back, and every envelope [`decode`] returns, [`encode`] can write:
//!
//! - `version == WIRE_VERSION`;
//! - `robot_id` is 1..=[`MAX_ROBOT_ID_LEN`] bytes (any UTF-8 here; the stricter charset of
//!   [`keys::valid_robot_id`](crate::keys::valid_robot_id) is a semantic check of
//!   [`validate`](crate::validate()));
//! - at most [`MAX_LANDMARK_ENTRIES`] landmark entries, or at most [`MAX_GRID_TILES`] grid
//!   tiles each with at most [`GRID_TILE_CELL_COUNT`] bytes of data, or at most
//!   [`MAX_SIGHTING_ENTRIES`] sightings each naming a robot id of 1..=[`MAX_ROBOT_ID_LEN`] bytes;
//! - at most [`MAX_MESSAGE_BYTES`] encoded bytes.
//!
//! [`decode`] is written for hostile input: it never panics, it refuses input longer than
//! [`MAX_MESSAGE_BYTES`] before looking at it, it checks the version before decoding the body,
//! and bincode's limit configuration makes it fail before allocating for a claimed length that
//! could not fit in the limit.
//!
//! bincode's limit counts the *in-memory* size of what it decodes (a `u32` claims 4 bytes
//! even when it is a 1-byte varint; a `Vec<TileEntry>` claims 40 bytes per announced element
//! before reading any), so it is [`DECODE_CLAIM_LIMIT_BYTES`], a multiple of the wire bound:
//! large enough for every envelope within the structural bounds, and still the most that
//! decoding one message can allocate.

use bincode::config::{self, Configuration, Limit};
use bincode::error::{DecodeError as BincodeDecodeError, EncodeError as BincodeEncodeError};

use crate::types::{
    Ack, Body, Envelope, GRID_TILE_CELL_COUNT, MAX_GRID_TILES, MAX_LANDMARK_ENTRIES, MAX_MESSAGE_BYTES,
    MAX_ROBOT_ID_LEN, MAX_SIGHTING_ENTRIES, WIRE_VERSION,
};

/// Most bytes bincode may claim while decoding one message (see the [module docs](self)).
/// An envelope within the structural bounds claims at most about 4.6 KiB (64 tiles × 40
/// bytes announced up front, plus the message's own bytes).
pub const DECODE_CLAIM_LIMIT_BYTES: usize = 4 * MAX_MESSAGE_BYTES;

const F64: usize = 8;
/// An enum variant index `< 251`.
const TAG: usize = 1;

/// Encoded size of the envelope header (version to `stamp_s`) with the longest robot id and
/// the largest epoch and seq \[bytes\].
const HEADER_WORST_CASE: usize = varint_len(WIRE_VERSION as u64)
    + varint_len(MAX_ROBOT_ID_LEN as u64)
    + MAX_ROBOT_ID_LEN
    + 2 * varint_len(u64::MAX) // epoch, seq
    + F64; // stamp_s

/// Encoded size of a [`PoseEstimate`](crate::PoseEstimate) \[bytes\].
const POSE: usize = (3 + 6) * F64;

/// The exact encoded size of the largest [`LandmarkInfo`](crate::LandmarkInfo) envelope
/// [`encode`] accepts \[bytes\]: a
/// [`MAX_ROBOT_ID_LEN`]-byte robot id, `u64::MAX` epoch and seq, `u32::MAX` landmark total and
/// [`MAX_LANDMARK_ENTRIES`] entries with `u32::MAX` landmark ids.
pub const MAX_ENVELOPE_BYTES_WORST_CASE: usize = {
    let entry = varint_len(u32::MAX as u64) + TAG + 4 * F64 + 2 * F64;
    let info = POSE
        + varint_len(u32::MAX as u64) // landmarks_total
        + varint_len(MAX_LANDMARK_ENTRIES as u64)
        + MAX_LANDMARK_ENTRIES * entry;
    HEADER_WORST_CASE + TAG + info
};

const _: () = assert!(MAX_ENVELOPE_BYTES_WORST_CASE <= MAX_MESSAGE_BYTES);

/// The exact encoded size of the largest [`RobotSightings`](crate::RobotSightings) envelope
/// [`encode`] accepts \[bytes\]: a [`MAX_ROBOT_ID_LEN`]-byte robot id, `u64::MAX` epoch and
/// seq, and [`MAX_SIGHTING_ENTRIES`] entries each naming a [`MAX_ROBOT_ID_LEN`]-byte robot.
pub const MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE: usize = {
    let entry = F64 // t_s
        + varint_len(MAX_ROBOT_ID_LEN as u64)
        + MAX_ROBOT_ID_LEN
        + 2 * F64 // range_m, bearing_rad
        + POSE;
    let sightings = POSE + varint_len(MAX_SIGHTING_ENTRIES as u64) + MAX_SIGHTING_ENTRIES * entry;
    HEADER_WORST_CASE + TAG + sightings
};

const _: () = assert!(MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE <= MAX_MESSAGE_BYTES);

/// Encoded size of a [`GridTiles`](crate::GridTiles) envelope *without* its tile entries
/// (the tile count included), at its largest: longest robot id, largest epoch, seq,
/// `resolution_mm`, `tile_cells` and `tiles_total` \[bytes\]. Grid envelopes have no
/// fixed worst case: [`encode`] refuses one beyond [`MAX_MESSAGE_BYTES`], and an agent packs
/// tiles into [`GRID_TILE_BUDGET_BYTES`].
pub const GRID_ENVELOPE_OVERHEAD_WORST_CASE: usize = HEADER_WORST_CASE
    + TAG
    + POSE
    + 2 * varint_len(u16::MAX as u64) // resolution_mm, tile_cells
    + varint_len(u32::MAX as u64) // tiles_total
    + varint_len(MAX_GRID_TILES as u64);

/// Bytes left for tile entries in any grid envelope
/// ([`TileEntry::encoded_len`](crate::TileEntry::encoded_len) summed).
pub const GRID_TILE_BUDGET_BYTES: usize = MAX_MESSAGE_BYTES - GRID_ENVELOPE_OVERHEAD_WORST_CASE;

/// Encoded size of the largest possible tile entry: coordinates and version at their widest,
/// an incompressible tile's [`GRID_TILE_CELL_COUNT`] raw bytes \[bytes\].
pub const MAX_TILE_ENTRY_BYTES: usize = 2 * varint_len(u32::MAX as u64) // tile_x, tile_y (zigzag)
    + varint_len(u32::MAX as u64) // version
    + TAG
    + varint_len(GRID_TILE_CELL_COUNT as u64)
    + GRID_TILE_CELL_COUNT;

/// The largest grid envelope carrying one tile \[bytes\]: a worst-case tile always fits alone.
pub const MAX_GRID_ENVELOPE_BYTES_ONE_TILE: usize = GRID_ENVELOPE_OVERHEAD_WORST_CASE + MAX_TILE_ENTRY_BYTES;

const _: () = assert!(MAX_TILE_ENTRY_BYTES <= GRID_TILE_BUDGET_BYTES);
const _: () = assert!(MAX_GRID_ENVELOPE_BYTES_ONE_TILE <= MAX_MESSAGE_BYTES);

/// The exact encoded size of the largest [`Ack`] \[bytes\]: version, a [`MAX_ROBOT_ID_LEN`]-byte
/// robot id, the `Some` tag and `u64::MAX` epoch and seq. [`decode_ack`] refuses longer input
/// before looking at it.
pub const MAX_ACK_BYTES: usize = varint_len(WIRE_VERSION as u64)
    + varint_len(MAX_ROBOT_ID_LEN as u64)
    + MAX_ROBOT_ID_LEN
    + TAG
    + 2 * varint_len(u64::MAX);

/// Encoded size of a signed integer as a bincode `standard()` varint (zigzag first).
pub(crate) const fn zigzag_varint_len(value: i32) -> usize {
    varint_len(((value << 1) ^ (value >> 31)) as u32 as u64)
}

/// Encoded size of an unsigned integer as a bincode `standard()` varint.
pub(crate) const fn varint_len(value: u64) -> usize {
    if value < 251 {
        1
    } else if value <= u16::MAX as u64 {
        3
    } else if value <= u32::MAX as u64 {
        5
    } else {
        9
    }
}

/// The bincode configuration of the wire format, with the decoding limit.
const fn wire_config() -> Configuration<config::LittleEndian, config::Varint, Limit<DECODE_CLAIM_LIMIT_BYTES>>
{
    config::standard().with_limit::<DECODE_CLAIM_LIMIT_BYTES>()
}

/// Why [`encode`] refused an envelope.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum EncodeError {
    /// `version` is not the version this build writes.
    #[error("envelope has wire version {found}, this build writes version {expected}")]
    WrongVersion {
        /// The envelope's version.
        found: u16,
        /// [`WIRE_VERSION`].
        expected: u16,
    },
    /// The envelope breaks a structural bound.
    #[error(transparent)]
    Bounds(#[from] BoundsError),
    /// The encoding is longer than [`MAX_MESSAGE_BYTES`].
    #[error("encoded envelope is {len} bytes, at most {max} are allowed")]
    TooLarge {
        /// Encoded length \[bytes\].
        len: usize,
        /// [`MAX_MESSAGE_BYTES`].
        max: usize,
    },
    /// bincode itself failed (its error message).
    #[error("bincode failed to encode the envelope: {0}")]
    Bincode(String),
}

impl From<BincodeEncodeError> for EncodeError {
    fn from(e: BincodeEncodeError) -> Self {
        Self::Bincode(e.to_string())
    }
}

/// Why [`decode`] refused some bytes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// The input is longer than [`MAX_MESSAGE_BYTES`] (an ack: [`MAX_ACK_BYTES`]); it was
    /// not looked at.
    #[error("message is {len} bytes, at most {max} are allowed")]
    TooLong {
        /// Input length \[bytes\].
        len: usize,
        /// [`MAX_MESSAGE_BYTES`], or [`MAX_ACK_BYTES`] for an ack.
        max: usize,
    },
    /// The leading version is not the one this build reads; the body was not decoded.
    #[error("message has wire version {found}, this build reads version {expected}")]
    WrongVersion {
        /// The message's version.
        found: u16,
        /// [`WIRE_VERSION`].
        expected: u16,
    },
    /// The input ended in the middle of the envelope (this includes empty input).
    #[error("message truncated: at least {additional} more bytes expected")]
    Truncated {
        /// bincode's estimate of the missing bytes (a lower bound).
        additional: usize,
    },
    /// A length prefix claims more data than a [`MAX_MESSAGE_BYTES`] message within the
    /// structural bounds could hold (bincode hit [`DECODE_CLAIM_LIMIT_BYTES`]).
    #[error("a length prefix exceeds the {max}-byte message limit")]
    LimitExceeded {
        /// [`MAX_MESSAGE_BYTES`].
        max: usize,
    },
    /// An enum variant index that this version does not define.
    #[error("unknown {type_name} variant {found}")]
    UnknownVariant {
        /// The enum being decoded (`"Body"`, `"IdScope"`, `"TileEncoding"`).
        type_name: &'static str,
        /// The variant index found.
        found: u32,
    },
    /// The robot id is not valid UTF-8.
    #[error("robot id is not valid UTF-8: {0}")]
    InvalidUtf8(String),
    /// The envelope was complete before the input was.
    #[error("{extra} trailing bytes after the envelope")]
    TrailingBytes {
        /// Bytes left over.
        extra: usize,
    },
    /// The envelope breaks a structural bound.
    #[error(transparent)]
    Bounds(#[from] BoundsError),
    /// The envelope decoded, but is not written the way [`encode`] writes it (e.g. an integer
    /// in a wider varint than needed), so it has another, canonical encoding.
    #[error("message is not canonically encoded")]
    NonCanonical,
    /// Any other malformed input (bincode's error message), e.g. a varint marker too wide for
    /// its integer type.
    #[error("malformed message: {0}")]
    Malformed(String),
}

impl From<BincodeDecodeError> for DecodeError {
    fn from(e: BincodeDecodeError) -> Self {
        match e {
            BincodeDecodeError::UnexpectedEnd { additional } => Self::Truncated { additional },
            BincodeDecodeError::LimitExceeded => Self::LimitExceeded { max: MAX_MESSAGE_BYTES },
            BincodeDecodeError::UnexpectedVariant { type_name, found, .. } => {
                Self::UnknownVariant { type_name, found }
            }
            BincodeDecodeError::Utf8 { inner } => Self::InvalidUtf8(inner.to_string()),
            other => Self::Malformed(other.to_string()),
        }
    }
}

/// A structural bound that both [`encode`] and [`decode`] enforce, so that the two accept
/// the same envelopes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum BoundsError {
    /// The robot id is empty.
    #[error("robot id is empty")]
    EmptyRobotId,
    /// The robot id is longer than [`MAX_ROBOT_ID_LEN`] bytes.
    #[error("robot id is {len} bytes long, at most {max} are allowed")]
    RobotIdTooLong {
        /// Its length \[bytes\].
        len: usize,
        /// [`MAX_ROBOT_ID_LEN`].
        max: usize,
    },
    /// More than [`MAX_LANDMARK_ENTRIES`] entries.
    #[error("{count} landmark entries, at most {max} are allowed")]
    TooManyEntries {
        /// Number of entries.
        count: usize,
        /// [`MAX_LANDMARK_ENTRIES`].
        max: usize,
    },
    /// More than [`MAX_GRID_TILES`] tiles.
    #[error("{count} grid tiles, at most {max} are allowed")]
    TooManyTiles {
        /// Number of tiles.
        count: usize,
        /// [`MAX_GRID_TILES`].
        max: usize,
    },
    /// More than [`MAX_SIGHTING_ENTRIES`] sightings.
    #[error("{count} robot sightings, at most {max} are allowed")]
    TooManySightings {
        /// Number of sightings.
        count: usize,
        /// [`MAX_SIGHTING_ENTRIES`].
        max: usize,
    },
    /// A sighting's observed robot id is empty or longer than [`MAX_ROBOT_ID_LEN`] bytes.
    #[error("sighting {index}: observed robot id is {len} bytes long, 1..={max} are allowed")]
    SightingRobotIdLength {
        /// Index of the sighting in the message.
        index: usize,
        /// Its length \[bytes\].
        len: usize,
        /// [`MAX_ROBOT_ID_LEN`].
        max: usize,
    },
    /// A tile's data is longer than [`GRID_TILE_CELL_COUNT`] bytes.
    #[error("tile {index}: {len} bytes of data, at most {max} are allowed")]
    TileDataTooLong {
        /// Index of the tile in the message.
        index: usize,
        /// Its data length \[bytes\].
        len: usize,
        /// [`GRID_TILE_CELL_COUNT`].
        max: usize,
    },
}

/// Checks that a robot id is 1..=[`MAX_ROBOT_ID_LEN`] bytes long.
fn check_robot_id_len(robot_id: &str) -> Result<(), BoundsError> {
    match robot_id.len() {
        0 => Err(BoundsError::EmptyRobotId),
        len if len > MAX_ROBOT_ID_LEN => Err(BoundsError::RobotIdTooLong { len, max: MAX_ROBOT_ID_LEN }),
        _ => Ok(()),
    }
}

/// Checks the robot id length, the entry, tile or sighting count, the tile data lengths and
/// the observed robot ids' lengths.
fn check_bounds(envelope: &Envelope) -> Result<(), BoundsError> {
    check_robot_id_len(&envelope.robot_id)?;
    match &envelope.body {
        Body::LandmarkInfo(info) => {
            let count = info.entries.len();
            if count > MAX_LANDMARK_ENTRIES {
                return Err(BoundsError::TooManyEntries { count, max: MAX_LANDMARK_ENTRIES });
            }
        }
        Body::GridTiles(grid) => {
            let count = grid.tiles.len();
            if count > MAX_GRID_TILES {
                return Err(BoundsError::TooManyTiles { count, max: MAX_GRID_TILES });
            }
            if let Some((index, tile)) =
                grid.tiles.iter().enumerate().find(|(_, t)| t.data.len() > GRID_TILE_CELL_COUNT)
            {
                let (len, max) = (tile.data.len(), GRID_TILE_CELL_COUNT);
                return Err(BoundsError::TileDataTooLong { index, len, max });
            }
        }
        Body::RobotSightings(sightings) => {
            let count = sightings.entries.len();
            if count > MAX_SIGHTING_ENTRIES {
                return Err(BoundsError::TooManySightings { count, max: MAX_SIGHTING_ENTRIES });
            }
            if let Some((index, entry)) = sightings
                .entries
                .iter()
                .enumerate()
                .find(|(_, e)| e.observed.is_empty() || e.observed.len() > MAX_ROBOT_ID_LEN)
            {
                let (len, max) = (entry.observed.len(), MAX_ROBOT_ID_LEN);
                return Err(BoundsError::SightingRobotIdLength { index, len, max });
            }
        }
    }
    Ok(())
}

/// Encodes `envelope` for the wire, refusing one that breaks the structural bounds (see the
/// [module docs](self)). A landmark envelope is at most [`MAX_ENVELOPE_BYTES_WORST_CASE`]
/// bytes, a sightings envelope at most [`MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE`]; a grid envelope is refused beyond [`MAX_MESSAGE_BYTES`]
/// ([`EncodeError::TooLarge`]).
pub fn encode(envelope: &Envelope) -> Result<Vec<u8>, EncodeError> {
    if envelope.version != WIRE_VERSION {
        return Err(EncodeError::WrongVersion { found: envelope.version, expected: WIRE_VERSION });
    }
    check_bounds(envelope)?;
    let bytes = bincode::encode_to_vec(envelope, wire_config())?;
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(EncodeError::TooLarge { len: bytes.len(), max: MAX_MESSAGE_BYTES });
    }
    Ok(bytes)
}

/// The exact length [`encode`] would give `envelope` \[bytes\], without the bounds checks
/// and without writing it.
pub fn encoded_len(envelope: &Envelope) -> usize {
    let mut counter = bincode::enc::write::SizeWriter::default();
    // Writing into a size counter cannot fail for these types; treat a failure as "too long".
    bincode::encode_into_writer(envelope, &mut counter, wire_config())
        .map_or(usize::MAX, |()| counter.bytes_written)
}

/// Decodes one envelope that must fill `bytes` exactly.
///
/// Checks, in order: input length, version (peeked before the body is decoded), the
/// envelope itself under the [`DECODE_CLAIM_LIMIT_BYTES`] limit, trailing bytes, the structural
/// bounds, then that `bytes` is exactly what [`encode`] writes for the result (so every
/// envelope has one encoding). It does not check semantics: run
/// [`validate`](crate::validate()) before trusting the result.
pub fn decode(bytes: &[u8]) -> Result<Envelope, DecodeError> {
    decode_exact::<Envelope, MAX_MESSAGE_BYTES>(bytes, check_bounds)
}

/// The checks of [`decode`] for any wire type `T` of at most `LIMIT` encoded bytes whose first
/// field is the version: length, version, the value, trailing bytes, `check`, canonical form.
fn decode_exact<T, const LIMIT: usize>(
    bytes: &[u8],
    check: fn(&T) -> Result<(), BoundsError>,
) -> Result<T, DecodeError>
where
    T: bincode::Decode<()> + bincode::Encode,
{
    if bytes.len() > LIMIT {
        return Err(DecodeError::TooLong { len: bytes.len(), max: LIMIT });
    }
    let (found, _): (u16, usize) = bincode::decode_from_slice(bytes, wire_config())?;
    if found != WIRE_VERSION {
        return Err(DecodeError::WrongVersion { found, expected: WIRE_VERSION });
    }
    let (value, read): (T, usize) = bincode::decode_from_slice(bytes, wire_config())?;
    if read < bytes.len() {
        return Err(DecodeError::TrailingBytes { extra: bytes.len() - read });
    }
    check(&value)?;
    let mut canonical = [0u8; LIMIT];
    match bincode::encode_into_slice(&value, &mut canonical, wire_config()) {
        Ok(len) if canonical[..len] == *bytes => Ok(value),
        _ => Err(DecodeError::NonCanonical),
    }
}

/// Encodes an [`Ack`] for the wire (at most [`MAX_ACK_BYTES`]), refusing another version or
/// a robot id of the wrong length.
pub fn encode_ack(ack: &Ack) -> Result<Vec<u8>, EncodeError> {
    if ack.version != WIRE_VERSION {
        return Err(EncodeError::WrongVersion { found: ack.version, expected: WIRE_VERSION });
    }
    check_robot_id_len(&ack.robot_id)?;
    Ok(bincode::encode_to_vec(ack, wire_config())?)
}

/// Decodes one [`Ack`] that must fill `bytes` exactly, with the checks of [`decode`]: input
/// length (at most [`MAX_ACK_BYTES`]), version before the rest, trailing bytes, robot id
/// length, canonical encoding. Whether the ack is about the robot that asked is the caller's
/// check.
pub fn decode_ack(bytes: &[u8]) -> Result<Ack, DecodeError> {
    decode_exact::<Ack, MAX_ACK_BYTES>(bytes, |ack| check_robot_id_len(&ack.robot_id))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::StoredSeq;

    #[test]
    fn ack_round_trips_and_malformed_acks_are_rejected() {
        let longest =
            Ack::new("x".repeat(MAX_ROBOT_ID_LEN), Some(StoredSeq { epoch: u64::MAX, seq: u64::MAX }));
        let bytes = encode_ack(&longest).unwrap();
        assert_eq!(bytes.len(), MAX_ACK_BYTES);
        assert_eq!(decode_ack(&bytes), Ok(longest));
        let none = Ack::new("r1".into(), None);
        assert_eq!(decode_ack(&encode_ack(&none).unwrap()), Ok(none.clone()));

        let good = encode_ack(&Ack::new("r1".into(), Some(StoredSeq { epoch: 3, seq: 7 }))).unwrap();
        for n in 0..good.len() {
            assert!(decode_ack(&good[..n]).is_err(), "truncated to {n} bytes");
        }
        let mut trailing = good.clone();
        trailing.push(0);
        assert_eq!(decode_ack(&trailing), Err(DecodeError::TrailingBytes { extra: 1 }));
        assert!(matches!(decode_ack(&[0; MAX_ACK_BYTES + 1]), Err(DecodeError::TooLong { .. })));
        let mut version = good.clone();
        version[0] = 2;
        assert!(matches!(decode_ack(&version), Err(DecodeError::WrongVersion { found: 2, .. })));
        let mut tag = good.clone();
        tag[1 + 1 + 2] = 2; // the Option tag after version, id length and "r1"
        assert!(decode_ack(&tag).is_err());
        // The seq 7 as a 3-byte varint: decodes, but is not canonical.
        let mut wide = good[..good.len() - 1].to_vec();
        wide.extend([251, 7, 0]);
        assert_eq!(decode_ack(&wide), Err(DecodeError::NonCanonical));
        assert!(matches!(
            encode_ack(&Ack::new(String::new(), None)),
            Err(EncodeError::Bounds(BoundsError::EmptyRobotId))
        ));
        // An envelope is not an ack.
        let envelope = crate::Envelope::new(
            "r1".into(),
            0,
            0,
            0.0,
            crate::Body::LandmarkInfo(crate::LandmarkInfo {
                pose: crate::PoseEstimate { pose: [0.0; 3], cov: [0.0; 6] },
                landmarks_total: 0,
                entries: vec![],
            }),
        );
        assert!(decode_ack(&encode(&envelope).unwrap()).is_err());
    }

    #[test]
    fn varint_lengths_match_bincode() {
        for v in [0, 1, 250, 251, 65_535, 65_536, u32::MAX as u64, u32::MAX as u64 + 1, u64::MAX] {
            let bytes = bincode::encode_to_vec(v, config::standard()).unwrap();
            assert_eq!(bytes.len(), varint_len(v), "value {v}");
        }
        for v in [0, 1, -1, 125, -126, 126, 32_767, -32_768, 32_768, i32::MAX, i32::MIN] {
            let bytes = bincode::encode_to_vec(v, config::standard()).unwrap();
            assert_eq!(bytes.len(), zigzag_varint_len(v), "value {v}");
        }
    }
}
