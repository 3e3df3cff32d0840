//! Golden byte fixtures: the v1 encoding is frozen by `tests/data/v1/*.bin`.
//!
//! Each fixture is built by a deterministic constructor below; the test checks that the file
//! decodes to the constructor's envelope and that encoding the envelope gives the file's bytes.
//! A missing fixture is written only with `FLEETMAP_BLESS=1`; an existing one is never
//! rewritten (see `tests/data/README.md`).

use std::path::{Path, PathBuf};
use std::{env, fs};

use fleetmap_proto::grid::decode_tile;
use fleetmap_proto::{
    Ack, Body, Envelope, GRID_MAX_RESOLUTION_MM, GRID_MAX_TILE_INDEX, GRID_TILE_CELL_COUNT, GRID_TILE_CELLS,
    GridTiles, IdScope, LandmarkEntry, LandmarkInfo, MAX_ACK_BYTES, MAX_ENVELOPE_BYTES_WORST_CASE,
    MAX_GRID_ENVELOPE_BYTES_ONE_TILE, MAX_GRID_TILES, MAX_LANDMARK_ENTRIES, MAX_MESSAGE_BYTES,
    MAX_ROBOT_ID_LEN, MAX_SIGHTING_ENTRIES, MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE, PoseEstimate,
    RobotSightings, SightingEntry, StoredSeq, TileCells, TileEncoding, TileEntry, WIRE_VERSION, decode,
    decode_ack, encode, encode_ack, validate,
};

/// Builds the envelope of one fixture.
type Constructor = fn() -> Envelope;

/// Every v1 fixture: file stem and constructor.
const FIXTURES: &[(&str, Constructor)] = &[
    ("empty_entries", empty_entries),
    ("full_16_entries", full_16_entries),
    ("local_scope", local_scope),
    ("retraction", retraction),
    ("worst_case", worst_case),
    ("grid_no_tiles", grid_no_tiles),
    ("grid_raw_and_deflate", grid_raw_and_deflate),
    ("grid_max_tiles", grid_max_tiles),
    ("grid_one_raw_tile_worst_case", grid_one_raw_tile_worst_case),
    ("sightings_two_robots", sightings_two_robots),
    ("sightings_worst_case", sightings_worst_case),
];

/// Every v1 fixture of the server's ack reply: file stem and constructor.
/// Builds the ack of one fixture.
type AckConstructor = fn() -> Ack;

const ACK_FIXTURES: &[(&str, AckConstructor)] =
    &[("ack_nothing_stored", ack_nothing_stored), ("ack_stored_worst_case", ack_stored_worst_case)];

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/v1")
}

fn envelope(robot_id: &str, epoch: u64, seq: u64, stamp_s: f64, info: LandmarkInfo) -> Envelope {
    Envelope {
        version: WIRE_VERSION,
        robot_id: robot_id.to_owned(),
        epoch,
        seq,
        stamp_s,
        body: Body::LandmarkInfo(info),
    }
}

fn pose() -> PoseEstimate {
    PoseEstimate { pose: [12.5, -3.25, 1.5], cov: [0.04, -0.001, 0.002, 0.09, 0.0, 0.01] }
}

/// An entry with information `diag(a, b)` plus off-diagonal `c`, for landmark mean `mean`.
fn entry(landmark: u32, scope: IdScope, [a, b, c]: [f64; 3], mean: [f64; 2]) -> LandmarkEntry {
    LandmarkEntry {
        landmark,
        scope,
        information: [a, c, c, b],
        information_vector: [a * mean[0] + c * mean[1], c * mean[0] + b * mean[1]],
    }
}

/// No entries: a robot that has not mapped anything yet (small varints everywhere).
fn empty_entries() -> Envelope {
    let info = LandmarkInfo {
        pose: PoseEstimate { pose: [0.0, 0.0, 0.0], cov: [0.0; 6] },
        landmarks_total: 0,
        entries: vec![],
    };
    envelope("robot-1", 0, 0, 0.0, info)
}

/// [`MAX_LANDMARK_ENTRIES`] global entries whose ids use every varint width.
fn full_16_entries() -> Envelope {
    let ids = [0, 1, 250, 251, 1_000, 65_535, 65_536, 1_000_000];
    let entries = (0..MAX_LANDMARK_ENTRIES as u32)
        .map(|i| {
            let landmark = if (i as usize) < ids.len() { ids[i as usize] } else { u32::MAX - i };
            let f = f64::from(i);
            entry(
                landmark,
                IdScope::Global,
                [4.0 + f, 2.0 + 0.5 * f, 0.25 * f - 1.0],
                [10.0 * f - 40.0, 7.5 - 2.0 * f],
            )
        })
        .collect();
    let info = LandmarkInfo { pose: pose(), landmarks_total: 300, entries };
    envelope("Robot_A7", 3, 1_234_567, 1_700_000_000.125, info)
}

/// Ids from the robot's own data association, including one that collides with a global id.
fn local_scope() -> Envelope {
    let info = LandmarkInfo {
        pose: pose(),
        landmarks_total: 3,
        entries: vec![
            entry(0, IdScope::Local, [25.0, 16.0, 0.0], [1.0, 2.0]),
            entry(1, IdScope::Local, [9.0, 9.0, 4.5], [-5.5, 0.75]),
            entry(0, IdScope::Global, [1.0, 1.0, 0.0], [3.0, -4.0]),
        ],
    };
    envelope("scout_2", 1, 42, 85.5, info)
}

/// A retraction (zero information) next to a live entry, in a robot's second epoch.
fn retraction() -> Envelope {
    let info = LandmarkInfo {
        pose: pose(),
        landmarks_total: 1,
        entries: vec![
            LandmarkEntry {
                landmark: 7,
                scope: IdScope::Local,
                information: [0.0; 4],
                information_vector: [0.0; 2],
            },
            entry(8, IdScope::Local, [100.0, 50.0, -10.0], [20.0, 30.0]),
        ],
    };
    envelope("robot-1", 2, 9, 3.0, info)
}

/// The largest envelope `encode` accepts: exactly [`MAX_ENVELOPE_BYTES_WORST_CASE`] bytes.
fn worst_case() -> Envelope {
    let robot_id: String =
        (0..MAX_ROBOT_ID_LEN).map(|i| char::from(b"abcdefghijklmnopqrstuvwxyz0123456789"[i % 36])).collect();
    let entries = (0..MAX_LANDMARK_ENTRIES as u32)
        .map(|i| {
            let scope = if i % 2 == 0 { IdScope::Global } else { IdScope::Local };
            entry(u32::MAX - i / 2, scope, [1e6, 1e6, 0.0], [-0.5, 0.5])
        })
        .collect();
    let info = LandmarkInfo { pose: pose(), landmarks_total: u32::MAX, entries };
    envelope(&robot_id, u64::MAX, u64::MAX, f64::MAX, info)
}

fn grid_envelope(robot_id: &str, epoch: u64, seq: u64, stamp_s: f64, grid: GridTiles) -> Envelope {
    Envelope {
        version: WIRE_VERSION,
        robot_id: robot_id.to_owned(),
        epoch,
        seq,
        stamp_s,
        body: Body::GridTiles(grid),
    }
}

/// Raw DEFLATE of 1024 cells of −32 (free, at a typical clamp of −2 log-odds), as
/// `grid::encode_tile` wrote it with miniz_oxide 0.9 (a literal: fixtures must not depend on
/// the compressor's version).
const UNIFORM_FREE_DEFLATE: [u8; 18] =
    [237, 192, 129, 0, 0, 0, 0, 194, 48, 127, 203, 163, 4, 210, 86, 192, 171, 1];

/// Raw DEFLATE of [`wall_cells`].
const WALL_DEFLATE: [u8; 31] = [
    237, 195, 161, 13, 0, 0, 8, 3, 65, 198, 98, 255, 73, 234, 112, 56, 60, 35, 160, 72, 205, 95, 114, 170,
    30, 145, 166, 121, 8, 188, 90,
];

/// A wall along row `iy = 20` (+56), free cells below at four confidence levels
/// (−32, −25, −18, −11 by column), unknown (0) above.
fn wall_cells() -> TileCells {
    std::array::from_fn(|i| match i / GRID_TILE_CELLS {
        20 => 56,
        y if y < 20 => -32 + (i % GRID_TILE_CELLS % 4) as i8 * 7,
        _ => 0,
    })
}

fn tile(tile_x: i32, tile_y: i32, version: u32, encoding: TileEncoding, data: &[u8]) -> TileEntry {
    TileEntry { tile_x, tile_y, version, encoding, data: data.to_vec() }
}

fn grid_tiles(resolution_mm: u16, tiles_total: u32, tiles: Vec<TileEntry>) -> GridTiles {
    GridTiles { pose: pose(), resolution_mm, tile_cells: GRID_TILE_CELLS as u16, tiles_total, tiles }
}

/// A grid message without tiles (a robot that has not mapped anything yet).
fn grid_no_tiles() -> Envelope {
    let grid =
        GridTiles { pose: PoseEstimate { pose: [0.0; 3], cov: [0.0; 6] }, ..grid_tiles(50, 0, vec![]) };
    grid_envelope("robot-1", 0, 0, 0.0, grid)
}

/// Both encodings, negative coordinates, versions of several varint widths.
fn grid_raw_and_deflate() -> Envelope {
    let raw: Vec<u8> = (0..GRID_TILE_CELL_COUNT).map(|i| (i as u8).wrapping_mul(37)).collect();
    let tiles = vec![
        tile(0, 0, 1, TileEncoding::Deflate, &UNIFORM_FREE_DEFLATE),
        tile(-1, -2, 251, TileEncoding::Deflate, &WALL_DEFLATE),
        tile(3, -4, 70_000, TileEncoding::Raw, &raw),
    ];
    grid_envelope("Robot_A7", 3, 1_234_568, 1_700_000_000.25, grid_tiles(50, 12, tiles))
}

/// [`MAX_GRID_TILES`] small tiles: an 8 × 8 block of free tiles around the origin.
fn grid_max_tiles() -> Envelope {
    let tiles = (0..MAX_GRID_TILES as i32)
        .map(|i| tile(i % 8 - 4, i / 8 - 4, 1 + i as u32, TileEncoding::Deflate, &UNIFORM_FREE_DEFLATE))
        .collect();
    grid_envelope("scout_2", 1, 43, 86.0, grid_tiles(25, 64, tiles))
}

/// The largest *valid* grid envelope with one tile: longest robot id, largest epoch and seq,
/// coarsest resolution, tile coordinates at the bound, an incompressible tile sent raw.
fn grid_one_raw_tile_worst_case() -> Envelope {
    let robot_id: String =
        (0..MAX_ROBOT_ID_LEN).map(|i| char::from(b"abcdefghijklmnopqrstuvwxyz0123456789"[i % 36])).collect();
    let raw: Vec<u8> =
        (0..GRID_TILE_CELL_COUNT as u32).map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8).collect();
    let tiles = vec![tile(-GRID_MAX_TILE_INDEX, GRID_MAX_TILE_INDEX, u32::MAX, TileEncoding::Raw, &raw)];
    grid_envelope(
        &robot_id,
        u64::MAX,
        u64::MAX,
        f64::MAX,
        grid_tiles(GRID_MAX_RESOLUTION_MM, u32::MAX, tiles),
    )
}

fn sightings_envelope(robot_id: &str, epoch: u64, seq: u64, stamp_s: f64, body: RobotSightings) -> Envelope {
    Envelope {
        version: WIRE_VERSION,
        robot_id: robot_id.to_owned(),
        epoch,
        seq,
        stamp_s,
        body: Body::RobotSightings(body),
    }
}

fn sighting(t_s: f64, observed: &str, range_m: f64, bearing_rad: f64, pose: PoseEstimate) -> SightingEntry {
    SightingEntry { t_s, observed: observed.to_owned(), range_m, bearing_rad, pose }
}

/// Two robots seen, one of them twice, each with the observer's pose at that time.
fn sightings_two_robots() -> Envelope {
    let at = |x: f64, theta: f64| PoseEstimate {
        pose: [x, 0.5, theta],
        cov: [0.01, 0.001, -0.002, 0.02, 0.0, 0.004],
    };
    let entries = vec![
        sighting(120.25, "r2", 3.125, 0.375, at(1.0, 0.25)),
        sighting(120.25, "scout_5", 0.875, -0.5, at(1.0, 0.25)),
        sighting(120.75, "r2", 3.0, 0.3125, at(1.0625, 0.265625)),
    ];
    sightings_envelope("robot-1", 1, 300, 121.0, RobotSightings { pose: pose(), entries })
}

/// The largest sightings envelope: longest robot ids, largest epoch and seq,
/// [`MAX_SIGHTING_ENTRIES`] entries (exactly [`MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE`] bytes).
fn sightings_worst_case() -> Envelope {
    let robot_id: String =
        (0..MAX_ROBOT_ID_LEN).map(|i| char::from(b"abcdefghijklmnopqrstuvwxyz0123456789"[i % 36])).collect();
    let observed: String =
        (0..MAX_ROBOT_ID_LEN).map(|i| char::from(b"ZYXWVUTSRQPONMLKJIHGFEDCBA9876543210"[i % 36])).collect();
    let entries = (0..MAX_SIGHTING_ENTRIES)
        .map(|i| sighting(1_700_000_000.0 + i as f64 * 0.5, &observed, 9.25, -0.625, pose()))
        .collect();
    sightings_envelope(&robot_id, u64::MAX, u64::MAX, f64::MAX, RobotSightings { pose: pose(), entries })
}

/// The server holds nothing of the robot (small varints, the `None` tag).
fn ack_nothing_stored() -> Ack {
    Ack::new("robot-1".to_owned(), None)
}

/// The largest ack: longest robot id, `u64::MAX` epoch and seq.
fn ack_stored_worst_case() -> Ack {
    let robot_id: String =
        (0..MAX_ROBOT_ID_LEN).map(|i| char::from(b"abcdefghijklmnopqrstuvwxyz0123456789"[i % 36])).collect();
    Ack::new(robot_id, Some(StoredSeq { epoch: u64::MAX, seq: u64::MAX }))
}

/// The bytes of fixture `name`, written from `bytes` first if it is missing and blessing is on.
fn fixture_file(name: &str, bytes: &[u8]) -> Vec<u8> {
    let bless = env::var("FLEETMAP_BLESS").as_deref() == Ok("1");
    let path = dir().join(format!("{name}.bin"));
    if !path.exists() {
        assert!(bless, "fixture {} is missing: run with FLEETMAP_BLESS=1 to create it", path.display());
        fs::create_dir_all(dir()).unwrap();
        fs::write(&path, bytes).unwrap();
        eprintln!("blessed new fixture {} ({} bytes)", path.display(), bytes.len());
    }
    fs::read(&path).unwrap()
}

#[test]
fn fixtures_match_constructors() {
    for &(name, make) in FIXTURES {
        let envelope = make();
        validate(&envelope).unwrap_or_else(|e| panic!("{name}: not a valid envelope: {e}"));
        let bytes = encode(&envelope).unwrap_or_else(|e| panic!("{name}: {e}"));
        let file = fixture_file(name, &bytes);
        assert_eq!(decode(&file).as_ref(), Ok(&envelope), "{name}: decode(file)");
        assert!(bytes == file, "{name}: encode(constructor()) differs from the fixture");
    }
}

#[test]
fn ack_fixtures_match_constructors() {
    for &(name, make) in ACK_FIXTURES {
        let ack = make();
        let bytes = encode_ack(&ack).unwrap_or_else(|e| panic!("{name}: {e}"));
        let file = fixture_file(name, &bytes);
        assert_eq!(decode_ack(&file).as_ref(), Ok(&ack), "{name}: decode_ack(file)");
        assert!(bytes == file, "{name}: encode_ack(constructor()) differs from the fixture");
    }
    assert_eq!(encode_ack(&ack_stored_worst_case()).unwrap().len(), MAX_ACK_BYTES);
}

#[test]
fn every_fixture_file_has_a_constructor() {
    for file in fs::read_dir(dir()).unwrap() {
        let path = file.unwrap().path();
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
        assert!(
            path.extension().is_some_and(|e| e == "bin")
                && (FIXTURES.iter().any(|&(name, _)| name == stem)
                    || ACK_FIXTURES.iter().any(|&(name, _)| name == stem)),
            "{} has no constructor in tests/golden.rs",
            path.display()
        );
    }
}

#[test]
fn worst_case_fixture_has_the_worst_case_size() {
    assert_eq!(encode(&worst_case()).unwrap().len(), MAX_ENVELOPE_BYTES_WORST_CASE);
}

#[test]
fn sightings_worst_case_fixture_has_the_worst_case_size() {
    assert_eq!(encode(&sightings_worst_case()).unwrap().len(), MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE);
}

#[test]
fn grid_fixture_tiles_decode_to_their_documented_cells() {
    assert_eq!(decode_tile(TileEncoding::Deflate, &UNIFORM_FREE_DEFLATE), Ok([-32; GRID_TILE_CELL_COUNT]));
    assert_eq!(decode_tile(TileEncoding::Deflate, &WALL_DEFLATE), Ok(wall_cells()));
}

#[test]
fn grid_worst_case_fixture_size() {
    // Validation keeps `tile_cells` to 1 byte (the structural worst case allows 3) and tile
    // coordinates to 3 bytes each (5): 6 bytes under the structural single-tile worst case.
    let len = encode(&grid_one_raw_tile_worst_case()).unwrap().len();
    assert_eq!(len, MAX_GRID_ENVELOPE_BYTES_ONE_TILE - 6);
    assert!(len < MAX_MESSAGE_BYTES);
}
