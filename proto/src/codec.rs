//! The versioned, size-limited codec: [`encode`] and [`decode`].
//!
//! Both sides enforce the same structural bounds, so every envelope [`encode`] writes,
//! [`decode`] reads back, and every envelope [`decode`] returns, [`encode`] can write:
//!
//! - `version == WIRE_VERSION`;
//! - `robot_id` is 1..=[`MAX_ROBOT_ID_LEN`] bytes (any UTF-8 here; the stricter charset of
//!   [`keys::valid_robot_id`](crate::keys::valid_robot_id) is a semantic check of
//!   [`validate`](crate::validate()));
//! - at most [`MAX_LANDMARK_ENTRIES`] entries;
//! - at most [`MAX_MESSAGE_BYTES`] encoded bytes.
//!
//! [`decode`] is written for hostile input: it never panics, it refuses input longer than
//! [`MAX_MESSAGE_BYTES`] before looking at it, it checks the version before decoding the body,
//! and bincode's limit configuration makes it fail before allocating for a claimed length that
//! could not fit in the limit.

use bincode::config::{self, Configuration, Limit};
use bincode::error::{DecodeError as BincodeDecodeError, EncodeError as BincodeEncodeError};

use crate::types::{Body, Envelope, MAX_LANDMARK_ENTRIES, MAX_MESSAGE_BYTES, MAX_ROBOT_ID_LEN, WIRE_VERSION};

/// The exact encoded size of the largest envelope [`encode`] accepts \[bytes\]: a
/// [`MAX_ROBOT_ID_LEN`]-byte robot id, `u64::MAX` epoch and seq, `u32::MAX` landmark total and
/// [`MAX_LANDMARK_ENTRIES`] entries with `u32::MAX` landmark ids.
pub const MAX_ENVELOPE_BYTES_WORST_CASE: usize = {
    const F64: usize = 8;
    const TAG: usize = 1; // enum variant index < 251
    let header = varint_len(WIRE_VERSION as u64)
        + varint_len(MAX_ROBOT_ID_LEN as u64)
        + MAX_ROBOT_ID_LEN
        + 2 * varint_len(u64::MAX) // epoch, seq
        + F64; // stamp_s
    let entry = varint_len(u32::MAX as u64) + TAG + 4 * F64 + 2 * F64;
    let info = (3 + 6) * F64 // pose
        + varint_len(u32::MAX as u64) // landmarks_total
        + varint_len(MAX_LANDMARK_ENTRIES as u64)
        + MAX_LANDMARK_ENTRIES * entry;
    header + TAG + info
};

const _: () = assert!(MAX_ENVELOPE_BYTES_WORST_CASE <= MAX_MESSAGE_BYTES);

/// Encoded size of an unsigned integer as a bincode `standard()` varint.
const fn varint_len(value: u64) -> usize {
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
const fn wire_config() -> Configuration<config::LittleEndian, config::Varint, Limit<MAX_MESSAGE_BYTES>> {
    config::standard().with_limit::<MAX_MESSAGE_BYTES>()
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
    /// The input is longer than [`MAX_MESSAGE_BYTES`]; it was not looked at.
    #[error("message is {len} bytes, at most {max} are allowed")]
    TooLong {
        /// Input length \[bytes\].
        len: usize,
        /// [`MAX_MESSAGE_BYTES`].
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
    /// A length prefix claims more data than [`MAX_MESSAGE_BYTES`] could hold.
    #[error("a length prefix exceeds the {max}-byte message limit")]
    LimitExceeded {
        /// [`MAX_MESSAGE_BYTES`].
        max: usize,
    },
    /// An enum variant index that this version does not define.
    #[error("unknown {type_name} variant {found}")]
    UnknownVariant {
        /// The enum being decoded (`"Body"`, `"IdScope"`).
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
}

/// Checks the robot id length and the entry count.
fn check_bounds(envelope: &Envelope) -> Result<(), BoundsError> {
    match envelope.robot_id.len() {
        0 => return Err(BoundsError::EmptyRobotId),
        len if len > MAX_ROBOT_ID_LEN => {
            return Err(BoundsError::RobotIdTooLong { len, max: MAX_ROBOT_ID_LEN });
        }
        _ => {}
    }
    let count = entry_count(&envelope.body);
    if count > MAX_LANDMARK_ENTRIES {
        return Err(BoundsError::TooManyEntries { count, max: MAX_LANDMARK_ENTRIES });
    }
    Ok(())
}

/// Encodes `envelope` for the wire, refusing one that breaks the structural bounds (see the
/// [module docs](self)). The result is at most [`MAX_ENVELOPE_BYTES_WORST_CASE`] bytes.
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

/// Decodes one envelope that must fill `bytes` exactly.
///
/// Checks, in order: input length, version (peeked before the body is decoded), the
/// envelope itself under the [`MAX_MESSAGE_BYTES`] limit, trailing bytes, the structural
/// bounds, then that `bytes` is exactly what [`encode`] writes for the result (so every
/// envelope has one encoding). It does not check semantics: run
/// [`validate`](crate::validate()) before trusting the result.
pub fn decode(bytes: &[u8]) -> Result<Envelope, DecodeError> {
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(DecodeError::TooLong { len: bytes.len(), max: MAX_MESSAGE_BYTES });
    }
    let (found, _): (u16, usize) = bincode::decode_from_slice(bytes, wire_config())?;
    if found != WIRE_VERSION {
        return Err(DecodeError::WrongVersion { found, expected: WIRE_VERSION });
    }
    let (envelope, read): (Envelope, usize) = bincode::decode_from_slice(bytes, wire_config())?;
    if read < bytes.len() {
        return Err(DecodeError::TrailingBytes { extra: bytes.len() - read });
    }
    check_bounds(&envelope)?;
    let mut canonical = [0u8; MAX_MESSAGE_BYTES];
    match bincode::encode_into_slice(&envelope, &mut canonical, wire_config()) {
        Ok(len) if canonical[..len] == *bytes => Ok(envelope),
        _ => Err(DecodeError::NonCanonical),
    }
}

/// Number of landmark entries a body carries.
fn entry_count(body: &Body) -> usize {
    match body {
        Body::LandmarkInfo(info) => info.entries.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varint_lengths_match_bincode() {
        for v in [0, 1, 250, 251, 65_535, 65_536, u32::MAX as u64, u32::MAX as u64 + 1, u64::MAX] {
            let bytes = bincode::encode_to_vec(v, config::standard()).unwrap();
            assert_eq!(bytes.len(), varint_len(v), "value {v}");
        }
    }
}
