//! The wire decoder: `proto::decode`, `proto::validate_decoding_tiles` and the grid tile
//! inflater `proto::grid::decode_tile`, on arbitrary bytes.
//!
//! Properties checked (beyond "never panics"; allocation is bounded by `-malloc_limit_mb` in
//! `fuzz/run.sh`):
//! - input longer than `MAX_MESSAGE_BYTES` is refused as `TooLong` without being looked at;
//! - an accepted envelope is canonical: `encode` writes back exactly the input, and
//!   `encoded_len` is its length;
//! - a validated grid envelope's decoded tiles are each tile's own `cells()`, and re-encoding
//!   those cells with `encode_tile` decodes to the same cells;
//! - the input itself as a tile's data, raw or DEFLATE: an accepted raw tile is the input's
//!   bytes, an accepted DEFLATE tile came from at most 1024 bytes, and every accepted tile
//!   round-trips through `encode_tile`.
#![no_main]

use fleetmap_proto::grid::{decode_tile, encode_tile};
use fleetmap_proto::{
    self as proto, Body, DecodeError, GRID_TILE_CELL_COUNT, MAX_MESSAGE_BYTES, TileCells, TileEncoding,
};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    match proto::decode(data) {
        Ok(envelope) => {
            assert!(data.len() <= MAX_MESSAGE_BYTES);
            let bytes = proto::encode(&envelope).expect("a decoded envelope encodes");
            assert_eq!(bytes, data, "decode accepted a non-canonical encoding");
            assert_eq!(proto::codec::encoded_len(&envelope), data.len());
            if let Ok(cells) = proto::validate_decoding_tiles(&envelope) {
                match &envelope.body {
                    Body::GridTiles(grid) => {
                        assert_eq!(cells.len(), grid.tiles.len());
                        for (tile, cells) in grid.tiles.iter().zip(&cells) {
                            assert_eq!(&tile.cells().expect("a validated tile decodes"), cells);
                            assert_tile_round_trips(cells);
                        }
                    }
                    Body::LandmarkInfo(_) | Body::RobotSightings(_) => assert!(cells.is_empty()),
                }
            }
        }
        Err(DecodeError::TooLong { len, .. }) => assert!(len > MAX_MESSAGE_BYTES && len == data.len()),
        Err(_) => assert!(data.len() <= MAX_MESSAGE_BYTES, "long input must be refused as TooLong"),
    }

    if let Ok(cells) = decode_tile(TileEncoding::Raw, data) {
        assert_eq!(data.len(), GRID_TILE_CELL_COUNT);
        assert!(cells.iter().zip(data).all(|(&c, &b)| c as u8 == b));
        assert_tile_round_trips(&cells);
    }
    if let Ok(cells) = decode_tile(TileEncoding::Deflate, data) {
        assert!(data.len() <= GRID_TILE_CELL_COUNT);
        assert_tile_round_trips(&cells);
    }
});

/// `encode_tile` of `cells` is at most 1024 bytes and decodes back to `cells`.
fn assert_tile_round_trips(cells: &TileCells) {
    let (encoding, data) = encode_tile(cells);
    assert!(data.len() <= GRID_TILE_CELL_COUNT);
    assert_eq!(&decode_tile(encoding, &data).expect("an encoded tile decodes"), cells);
}
