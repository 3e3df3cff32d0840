//! Every type that crosses the wire between fleetmap agents and the server, and nothing else.
//!
//! Messages are [`Envelope`]s encoded with bincode 2 (`config::standard()`: little-endian,
//! variable-length integers, fixed 8-byte floats) and always decoded with a size limit
//! (at most [`MAX_MESSAGE_BYTES`] of input); trailing bytes are rejected. The first field of every envelope is
//! the wire version, so a reader can refuse a message it does not understand before it
//! decodes the body.
//!
//! - [`codec`]: [`encode`] / [`decode`], the only way bytes become envelopes and back
//!   ([`encode_ack`] / [`decode_ack`] for the server's [`Ack`] replies);
//! - [`keys`]: the Zenoh key expressions messages are published on;
//! - [`validate`](mod@validate): semantic checks the server applies before it trusts a
//!   decoded message;
//! - [`grid`]: occupancy-grid tiles: log-odds quantization, tile compression, the byte budget.
//!
//! # Wire layout (version 1)
//!
//! Fields are written in declaration order with no padding, tags or field names. Integers
//! other than `u8` are *varints*: a value `< 251` is one byte; otherwise a marker byte
//! `251`/`252`/`253` is followed by the value as little-endian `u16`/`u32`/`u64`. Lengths of
//! strings and vectors are `u64` varints. Enum variants are a `u32` varint of the variant
//! index. Floats are IEEE-754 little-endian, always 8 bytes.
//!
//! ```text
//! Envelope
//! ├─ version            u16 varint        1 byte (WIRE_VERSION = 1)
//! ├─ robot_id           len varint + UTF-8 bytes         1 + 1..=64
//! ├─ epoch              u64 varint                       1..=9
//! ├─ seq                u64 varint                       1..=9
//! ├─ stamp_s            f64                              8
//! └─ body: Body         variant u32 varint               1
//!    └─ 0 = LandmarkInfo
//!       ├─ pose: PoseEstimate
//!       │  ├─ pose      [f64; 3]  x, y, θ                24
//!       │  └─ cov       [f64; 6]  xx xy xθ yy yθ θθ      48
//!       ├─ landmarks_total  u32 varint                   1..=5
//!       └─ entries      len varint (0..=16)              1
//!          └─ LandmarkEntry × len
//!             ├─ landmark            u32 varint          1..=5
//!             ├─ scope: IdScope      variant varint      1   (0 = Global, 1 = Local)
//!             ├─ information         [f64; 4] xx xy yx yy 32
//!             └─ information_vector  [f64; 2]            16
//!    └─ 1 = GridTiles
//!       ├─ pose: PoseEstimate                            72
//!       ├─ resolution_mm    u16 varint (10..=1000)       1..=3
//!       ├─ tile_cells       u16 varint (= 32)            1
//!       ├─ tiles_total      u32 varint                   1..=5
//!       └─ tiles        len varint (0..=64)              1
//!          └─ TileEntry × len
//!             ├─ tile_x, tile_y      i32 zigzag varints  1..=3 each (|t| ≤ 32767)
//!             ├─ version             u32 varint          1..=5
//!             ├─ encoding: TileEncoding  variant varint  1   (0 = Raw, 1 = Deflate)
//!             └─ data           len varint + bytes       1..=3 + 0..=1024
//!    └─ 2 = RobotSightings
//!       ├─ pose: PoseEstimate                            72
//!       └─ entries      len varint (0..=8)               1
//!          └─ SightingEntry × len
//!             ├─ t_s                 f64                 8
//!             ├─ observed            len varint + UTF-8  1 + 1..=64
//!             ├─ range_m             f64                 8
//!             ├─ bearing_rad         f64                 8
//!             └─ pose: PoseEstimate                      72
//! ```
//!
//! The server's reply to an ack query is not an envelope:
//!
//! ```text
//! Ack                                                    at most MAX_ACK_BYTES = 85
//! ├─ version            u16 varint                       1
//! ├─ robot_id           len varint + UTF-8 bytes         1 + 1..=64
//! └─ stored             Option tag u8 (0 = None, 1 = Some)  1
//!    └─ StoredSeq: epoch u64 varint, seq u64 varint      2..=18
//! ```
//!
//! Fixed-size arrays carry no length prefix. The largest landmark envelope [`encode`] accepts
//! is [`MAX_ENVELOPE_BYTES_WORST_CASE`] bytes, well inside [`MAX_MESSAGE_BYTES`]. A grid
//! envelope is packed up to [`MAX_MESSAGE_BYTES`] ([`grid::tiles_fitting`]); one carrying a
//! single incompressible tile is at most [`MAX_GRID_ENVELOPE_BYTES_ONE_TILE`] bytes. The largest
//! sightings envelope is [`MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE`] bytes.
//!
//! Compatibility rules live in [`types`]; the encoding is frozen by the golden fixtures in
//! `proto/tests/data/v1/`.

pub mod codec;
pub mod grid;
pub mod keys;
pub mod types;
pub mod validate;

pub use codec::{
    BoundsError, DecodeError, EncodeError, MAX_ACK_BYTES, MAX_ENVELOPE_BYTES_WORST_CASE,
    MAX_GRID_ENVELOPE_BYTES_ONE_TILE, MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE, decode, decode_ack, encode,
    encode_ack,
};
pub use types::*;
pub use validate::{ValidationError, validate, validate_decoding_tiles};
