//! Occupancy-grid tiles on the wire: log-odds quantization, tile encoding and the byte
//! budget of a [`GridTiles`](crate::GridTiles) message. Pure functions, shared by the agent
//! (which encodes) and the server (which decodes).
//!
//! # Cells
//! A cell holds the robot's log-odds `l = ln(p / (1 − p))` of being occupied (`0` = unknown,
//! the prior), quantized to an `i8` in steps of `1 /` [`LOG_ODDS_STEPS_PER_UNIT`] = 1/16:
//! `q = round(16·l)`, saturated to `−128..=127`, i.e. `l ∈ [−8, 7.9375]` (p from 0.0003 to
//! 0.9996). Typical clamps of a log-odds mapper (−2 and +3.5) are −32 and +56; one step
//! near `p = 0.5` is 1.6 % of probability, well below what a single scan changes.
//!
//! # Tiles
//! [`encode_tile`] writes the [`GRID_TILE_CELL_COUNT`] cells as bytes (two's complement),
//! compressed with raw DEFLATE ([`TileEncoding::Deflate`], RFC 1951 via `miniz_oxide`) when
//! that is shorter, else uncompressed ([`TileEncoding::Raw`]): the data of a tile is never
//! longer than [`GRID_TILE_CELL_COUNT`] bytes, so an incompressible tile fits in a message on
//! its own ([`MAX_GRID_ENVELOPE_BYTES_ONE_TILE`](crate::codec::MAX_GRID_ENVELOPE_BYTES_ONE_TILE)).
//!
//! [`decode_tile`] is written for hostile input: it inflates into a fixed
//! [`GRID_TILE_CELL_COUNT`]-byte buffer on the stack (never allocating from a size the input
//! claims) and accepts only a stream that ends exactly at the end of the data and decodes to
//! exactly [`GRID_TILE_CELL_COUNT`] bytes.
//!
//! Why DEFLATE and not LZ4: on 1 KiB occupancy tiles (walls, free space at a few confidence
//! levels, unknown beyond) DEFLATE's Huffman stage makes tiles about half the size of LZ4's,
//! so about twice as many tiles fit in the 2 KiB message (a one-off comparison on synthetic
//! tiles, miniz_oxide level 6 vs lz4_flex: 335 vs 675 bytes for a wall tile, 467 vs 959 for a
//! cluttered one, 18 vs 15 for a uniform one). Inflating a tile took 2–6 µs there, far below
//! the rate tiles arrive at. `miniz_oxide` is pure safe Rust (`forbid(unsafe_code)`), the
//! default backend of `flate2`, and inflates into a caller's slice. (The `lz4_flex` 0.10 that
//! zenoh pulls in is also affected by RUSTSEC-2026-0041.)

use crate::codec::{GRID_TILE_BUDGET_BYTES, varint_len, zigzag_varint_len};
use crate::types::{
    GRID_TILE_CELL_COUNT, GRID_TILE_CELLS, MAX_GRID_TILES, TileCells, TileEncoding, TileEntry,
};

/// Quantization scale of cell log-odds: steps per unit of log-odds.
pub const LOG_ODDS_STEPS_PER_UNIT: f32 = 16.0;

/// DEFLATE level [`encode_tile`] uses (miniz's default; higher levels gain nothing on 1 KiB).
const DEFLATE_LEVEL: u8 = 6;

/// Quantizes log-odds `l` to a cell value: `round(16·l)` (halves away from zero), saturated to
/// the `i8` range; NaN becomes `0` (unknown).
#[inline(always)]
pub fn quantize_log_odds(l: f32) -> i8 {
    // `f32::round` is a libm call on x86-64 without SSE4.1, once per cell of every published
    // tile (1.7 % of the agent's time on the intel log). `trunc(|y| + ½)` is the same rounding:
    // in f64 the sum is exact for every f32 `y` below 2⁵² (an f32 rounding of it would carry
    // 0.49999997 up to 1). Capped at 128 (NaN becomes 128 and is handled below), it is floored
    // and turned into an integer by adding 2⁵², where a double's unit is 1: the sum rounds to
    // the nearest whole number, one less if that overshot, and its low mantissa bits are that
    // number. Only IEEE additions, compares and selects, so that a loop over cells vectorizes
    // ([`quantize_tile`]; conversions to integers do not) and needs no libm `trunc`.
    const UNIT_ONE: f64 = 4_503_599_627_370_496.0; // 2⁵²
    let y = f64::from(l) * f64::from(LOG_ODDS_STEPS_PER_UNIT);
    let x = (y.abs() + 0.5).min(128.0);
    let nearest = (x + UNIT_ONE) - UNIT_ONE;
    let floor = if nearest > x { nearest - 1.0 } else { nearest };
    let magnitude = (floor + UNIT_ONE).to_bits() as u32 as i32;
    let rounded = if y < 0.0 { -magnitude } else { magnitude };
    let value = rounded.clamp(i32::from(i8::MIN), i32::from(i8::MAX)) as i8;
    if y.is_nan() { 0 } else { value }
}

/// [`quantize_log_odds`] of every cell of a tile. Also compiled for AVX2 and picked at run time
/// (the same operations, so the same values): the agent quantizes every tile a lineage switch
/// puts in question, hundreds per switch on the intel log, on its own thread, between the
/// filter's parallel steps.
#[multiversion::multiversion(targets("x86_64+avx2"))]
pub fn quantize_tile(log_odds: &[f32; GRID_TILE_CELL_COUNT]) -> TileCells {
    let mut cells = [0i8; GRID_TILE_CELL_COUNT];
    for (q, &l) in cells.iter_mut().zip(log_odds) {
        *q = quantize_log_odds(l);
    }
    cells
}

/// The log-odds a cell value stands for: `q / 16`.
pub fn dequantize_log_odds(q: i8) -> f32 {
    f32::from(q) / LOG_ODDS_STEPS_PER_UNIT
}

/// Index of cell `(ix, iy)` (each `< GRID_TILE_CELLS`) in [`TileCells`].
pub const fn cell_index(ix: usize, iy: usize) -> usize {
    iy * GRID_TILE_CELLS + ix
}

/// The tile holding global cell `(cx, cy)` and the cell's index in it.
pub fn tile_of_cell(cx: i64, cy: i64) -> ((i64, i64), usize) {
    let n = GRID_TILE_CELLS as i64;
    let index = cell_index(cx.rem_euclid(n) as usize, cy.rem_euclid(n) as usize);
    ((cx.div_euclid(n), cy.div_euclid(n)), index)
}

/// Encodes tile cells for a [`TileEntry`]: DEFLATE if that is shorter than the raw bytes,
/// else raw. The data is at most [`GRID_TILE_CELL_COUNT`] bytes.
pub fn encode_tile(cells: &TileCells) -> (TileEncoding, Vec<u8>) {
    let raw = cells.map(|c| c as u8);
    let deflated = miniz_oxide::deflate::compress_to_vec(&raw, DEFLATE_LEVEL);
    if deflated.len() < raw.len() {
        (TileEncoding::Deflate, deflated)
    } else {
        (TileEncoding::Raw, raw.to_vec())
    }
}

/// Why [`decode_tile`] refused a tile's data.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TileDataError {
    /// Raw data of the wrong length.
    #[error("raw data is {len} bytes, expected exactly {GRID_TILE_CELL_COUNT}")]
    RawLength {
        /// Its length \[bytes\].
        len: usize,
    },
    /// Compressed data longer than the raw cells (the encoder would have sent them raw).
    #[error("compressed data is {len} bytes, more than the {GRID_TILE_CELL_COUNT} raw bytes")]
    CompressedTooLong {
        /// Its length \[bytes\].
        len: usize,
    },
    /// The DEFLATE stream inflates to more than [`GRID_TILE_CELL_COUNT`] bytes.
    #[error("compressed data inflates to more than {GRID_TILE_CELL_COUNT} bytes")]
    InflatesTooLong,
    /// The DEFLATE stream ends after fewer than [`GRID_TILE_CELL_COUNT`] bytes.
    #[error("compressed data inflates to {len} bytes, expected exactly {GRID_TILE_CELL_COUNT}")]
    InflatesTooShort {
        /// Bytes it inflates to.
        len: usize,
    },
    /// Bytes follow the end of the DEFLATE stream.
    #[error("{extra} bytes after the end of the compressed stream")]
    TrailingBytes {
        /// Bytes left over.
        extra: usize,
    },
    /// The data is not a valid (complete) DEFLATE stream.
    #[error("compressed data is not a valid DEFLATE stream ({status})")]
    Corrupt {
        /// miniz's status.
        status: String,
    },
}

/// Decodes a tile's data (see the [module docs](self)).
pub fn decode_tile(encoding: TileEncoding, data: &[u8]) -> Result<TileCells, TileDataError> {
    let mut raw = [0u8; GRID_TILE_CELL_COUNT];
    match encoding {
        TileEncoding::Raw => {
            if data.len() != GRID_TILE_CELL_COUNT {
                return Err(TileDataError::RawLength { len: data.len() });
            }
            raw.copy_from_slice(data);
        }
        TileEncoding::Deflate => inflate_exact(data, &mut raw)?,
    }
    Ok(raw.map(|b| b as i8))
}

/// Inflates the raw DEFLATE stream `data` into exactly `out`.
fn inflate_exact(data: &[u8], out: &mut [u8; GRID_TILE_CELL_COUNT]) -> Result<(), TileDataError> {
    use miniz_oxide::inflate::TINFLStatus;
    use miniz_oxide::inflate::core::{DecompressorOxide, decompress, inflate_flags};

    if data.len() > GRID_TILE_CELL_COUNT {
        return Err(TileDataError::CompressedTooLong { len: data.len() });
    }
    let mut inflater = DecompressorOxide::new();
    // All input is given at once (no HAS_MORE_INPUT) into one fixed output buffer that is
    // also the window; no zlib header.
    let flags = inflate_flags::TINFL_FLAG_USING_NON_WRAPPING_OUTPUT_BUF;
    let (status, consumed, written) = decompress(&mut inflater, data, out, 0, flags);
    match status {
        TINFLStatus::Done if written < GRID_TILE_CELL_COUNT => {
            Err(TileDataError::InflatesTooShort { len: written })
        }
        TINFLStatus::Done if consumed < data.len() => {
            Err(TileDataError::TrailingBytes { extra: data.len() - consumed })
        }
        TINFLStatus::Done => Ok(()),
        TINFLStatus::HasMoreOutput => Err(TileDataError::InflatesTooLong),
        other => Err(TileDataError::Corrupt { status: format!("{other:?}") }),
    }
}

impl TileEntry {
    /// The entry for tile `(tile_x, tile_y)` at `version`, with `cells` encoded by
    /// [`encode_tile`].
    pub fn from_cells(tile_x: i32, tile_y: i32, version: u32, cells: &TileCells) -> Self {
        let (encoding, data) = encode_tile(cells);
        Self { tile_x, tile_y, version, encoding, data }
    }

    /// Decodes the cells ([`decode_tile`]).
    pub fn cells(&self) -> Result<TileCells, TileDataError> {
        decode_tile(self.encoding, &self.data)
    }

    /// Exact size of this entry in an encoded envelope \[bytes\].
    pub fn encoded_len(&self) -> usize {
        zigzag_varint_len(self.tile_x)
            + zigzag_varint_len(self.tile_y)
            + varint_len(u64::from(self.version))
            + 1 // encoding tag
            + varint_len(self.data.len() as u64)
            + self.data.len()
    }
}

/// How many of `entries`, taken from the front, fit in one [`GridTiles`](crate::GridTiles)
/// message: at most [`MAX_GRID_TILES`] whose [`TileEntry::encoded_len`]s sum to at most
/// [`GRID_TILE_BUDGET_BYTES`]. Any envelope carrying those entries (any robot id, epoch,
/// seq, pose) encodes within [`MAX_MESSAGE_BYTES`](crate::MAX_MESSAGE_BYTES).
pub fn tiles_fitting<'a>(entries: impl IntoIterator<Item = &'a TileEntry>) -> usize {
    let mut used = 0;
    entries
        .into_iter()
        .take(MAX_GRID_TILES)
        .take_while(|entry| {
            used += entry.encoded_len();
            used <= GRID_TILE_BUDGET_BYTES
        })
        .count()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rounding `quantize_log_odds` implements, as the standard library spells it.
    fn reference_quantization(l: f32) -> i8 {
        (l * LOG_ODDS_STEPS_PER_UNIT).round() as i8
    }

    #[test]
    fn quantization_is_f32_round_on_every_value_tried() {
        // Every 61st bit pattern (70 million values across the whole f32 range, NaNs and
        // infinities included), and every value within 8 ulps of each half step in range. (All
        // 2³² patterns agree too: 35 s in a release build, too long for every test run.)
        for bits in (0..=u32::MAX).step_by(61) {
            let l = f32::from_bits(bits);
            assert_eq!(quantize_log_odds(l), reference_quantization(l), "{l:e} ({bits:#x})");
        }
        for k in -260..=260 {
            let half_step = (k as f32 + 0.5) / LOG_ODDS_STEPS_PER_UNIT;
            let bits = half_step.to_bits();
            for l in (bits.saturating_sub(8)..=bits.saturating_add(8)).map(f32::from_bits) {
                assert_eq!(quantize_log_odds(l), reference_quantization(l), "{l:e}");
            }
        }
    }

    #[test]
    fn a_tile_quantizes_as_its_cells_do() {
        // Half steps and their neighbours, NaN, infinities, zeros of both signs, saturation.
        let specials =
            [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0, 1e30, -1e30, 7.96875, -8.03125];
        let mut log_odds = [0.0f32; GRID_TILE_CELL_COUNT];
        for (i, l) in log_odds.iter_mut().enumerate() {
            let half_step = ((i as f32 - 512.0) / 4.0 + 0.5) / LOG_ODDS_STEPS_PER_UNIT;
            *l = match i % 4 {
                0 => specials[i / 4 % specials.len()],
                1 => half_step,
                2 => f32::from_bits(half_step.to_bits() + 1),
                _ => f32::from_bits(half_step.to_bits() - 1),
            };
        }
        let expected = log_odds.map(reference_quantization);
        assert_eq!(quantize_tile(&log_odds), expected);
    }

    #[test]
    fn quantization_round_trips_saturates_and_rounds_to_nearest() {
        for q in i8::MIN..=i8::MAX {
            assert_eq!(quantize_log_odds(dequantize_log_odds(q)), q);
        }
        assert_eq!(quantize_log_odds(0.0), 0);
        assert_eq!(quantize_log_odds(-2.0), -32);
        assert_eq!(quantize_log_odds(3.5), 56);
        assert_eq!(quantize_log_odds(0.03), 0); // 0.48 steps
        assert_eq!(quantize_log_odds(0.04), 1); // 0.64 steps
        assert_eq!(quantize_log_odds(1.0 / 32.0), 1); // a half step rounds away from zero
        assert_eq!(quantize_log_odds(-1.0 / 32.0), -1);
        assert_eq!(quantize_log_odds(100.0), 127);
        assert_eq!(quantize_log_odds(-100.0), -128);
        assert_eq!(quantize_log_odds(f32::INFINITY), 127);
        assert_eq!(quantize_log_odds(f32::NEG_INFINITY), -128);
        assert_eq!(quantize_log_odds(f32::NAN), 0);
        assert_eq!(dequantize_log_odds(-128), -8.0);
        assert_eq!(dequantize_log_odds(127), 7.9375);
        // The error of a value in range is at most half a step.
        for i in -1000..=1000 {
            let l = i as f32 * 0.007;
            assert!((dequantize_log_odds(quantize_log_odds(l)) - l).abs() <= 0.5 / 16.0 + 1e-6, "{l}");
        }
    }

    #[test]
    fn cell_geometry() {
        assert_eq!(cell_index(0, 0), 0);
        assert_eq!(cell_index(31, 0), 31);
        assert_eq!(cell_index(0, 1), 32);
        assert_eq!(tile_of_cell(0, 0), ((0, 0), 0));
        assert_eq!(tile_of_cell(33, 31), ((1, 0), cell_index(1, 31)));
        assert_eq!(tile_of_cell(-1, -1), ((-1, -1), cell_index(31, 31)));
        assert_eq!(tile_of_cell(-32, -33), ((-1, -2), cell_index(0, 31)));
    }

    fn pattern() -> TileCells {
        std::array::from_fn(|i| match (i % 32, i / 32) {
            (_, 20) => 56,
            (x, y) if y < 20 => -((x as i8 % 5) * 7).min(32),
            _ => 0,
        })
    }

    /// Incompressible cells (xorshift noise).
    fn noise() -> TileCells {
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        std::array::from_fn(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 56) as u8 as i8
        })
    }

    #[test]
    fn tiles_round_trip_in_both_encodings() {
        for cells in [[0; GRID_TILE_CELL_COUNT], [-32; GRID_TILE_CELL_COUNT], pattern()] {
            let (encoding, data) = encode_tile(&cells);
            assert_eq!(encoding, TileEncoding::Deflate);
            assert!(data.len() < 600, "{} bytes", data.len());
            assert_eq!(decode_tile(encoding, &data), Ok(cells));
        }
        // Incompressible cells go raw.
        let noise = noise();
        let (encoding, data) = encode_tile(&noise);
        assert_eq!((encoding, data.len()), (TileEncoding::Raw, GRID_TILE_CELL_COUNT));
        assert_eq!(decode_tile(encoding, &data), Ok(noise));
        let entry = TileEntry::from_cells(-3, 4, 9, &noise);
        assert_eq!(entry.cells(), Ok(noise));
    }

    #[test]
    fn malformed_tile_data_is_refused() {
        let (_, deflated) = encode_tile(&pattern());
        assert_eq!(decode_tile(TileEncoding::Raw, &[0; 1023]), Err(TileDataError::RawLength { len: 1023 }));
        assert_eq!(decode_tile(TileEncoding::Raw, &[0; 1025]), Err(TileDataError::RawLength { len: 1025 }));
        assert_eq!(
            decode_tile(TileEncoding::Deflate, &[0; 1025]),
            Err(TileDataError::CompressedTooLong { len: 1025 })
        );
        let mut trailing = deflated.clone();
        trailing.push(0);
        assert_eq!(
            decode_tile(TileEncoding::Deflate, &trailing),
            Err(TileDataError::TrailingBytes { extra: 1 })
        );
        for len in [0, 1, deflated.len() / 2, deflated.len() - 1] {
            assert!(
                matches!(
                    decode_tile(TileEncoding::Deflate, &deflated[..len]),
                    Err(TileDataError::Corrupt { .. })
                ),
                "truncated to {len}"
            );
        }
        let short = miniz_oxide::deflate::compress_to_vec(&[0; 1000], 6);
        assert_eq!(
            decode_tile(TileEncoding::Deflate, &short),
            Err(TileDataError::InflatesTooShort { len: 1000 })
        );
        let long = miniz_oxide::deflate::compress_to_vec(&[0; 5000], 6);
        assert_eq!(decode_tile(TileEncoding::Deflate, &long), Err(TileDataError::InflatesTooLong));
        // A block type 3 (reserved) header.
        assert!(matches!(
            decode_tile(TileEncoding::Deflate, &[0x07, 0, 0]),
            Err(TileDataError::Corrupt { .. })
        ));
    }

    #[test]
    fn packing_respects_the_budget_and_the_count() {
        let raw = TileEntry::from_cells(0, 0, 1, &noise());
        assert_eq!(raw.encoding, TileEncoding::Raw);
        assert_eq!(tiles_fitting([&raw]), 1);
        assert_eq!(tiles_fitting([&raw, &raw]), 1, "two raw tiles exceed the budget");
        let small = TileEntry::from_cells(0, 0, 1, &[0; GRID_TILE_CELL_COUNT]);
        let many = vec![small.clone(); 100];
        assert_eq!(tiles_fitting(&many), MAX_GRID_TILES);
        assert_eq!(tiles_fitting(&[small.clone(), raw.clone(), raw]), 2);
        assert_eq!(tiles_fitting(&[]), 0);
    }
}
