//! Codec tests: round trips, the worst-case size, and hostile input.

use std::time::{Duration, Instant};

use fleetmap_proto::codec::{GRID_ENVELOPE_OVERHEAD_WORST_CASE, MAX_TILE_ENTRY_BYTES, encoded_len};
use fleetmap_proto::grid::tiles_fitting;
use fleetmap_proto::{
    Body, BoundsError, DecodeError, EncodeError, Envelope, GRID_TILE_CELL_COUNT, GridTiles, IdScope,
    LandmarkEntry, LandmarkInfo, MAX_ENVELOPE_BYTES_WORST_CASE, MAX_GRID_ENVELOPE_BYTES_ONE_TILE,
    MAX_GRID_TILES, MAX_LANDMARK_ENTRIES, MAX_MESSAGE_BYTES, MAX_ROBOT_ID_LEN, MAX_SIGHTING_ENTRIES,
    MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE, PoseEstimate, RobotSightings, SightingEntry, TileEncoding,
    TileEntry, WIRE_VERSION, decode, encode, validate,
};
use proptest::prelude::*;

/// Raw bincode with the wire configuration, bypassing [`encode`]'s checks.
fn raw_encode(envelope: &Envelope) -> Vec<u8> {
    bincode::encode_to_vec(envelope, bincode::config::standard()).unwrap()
}

fn entry(landmark: u32, scope: IdScope) -> LandmarkEntry {
    LandmarkEntry { landmark, scope, information: [2.0, 0.5, 0.5, 3.0], information_vector: [1.0, -1.0] }
}

/// `"r1"`, epoch and seq 0: every integer is one byte, so offsets are known (see [`at`]).
fn sample(entries: Vec<LandmarkEntry>) -> Envelope {
    Envelope {
        version: WIRE_VERSION,
        robot_id: "r1".into(),
        epoch: 0,
        seq: 0,
        stamp_s: 1.5,
        body: Body::LandmarkInfo(LandmarkInfo {
            pose: PoseEstimate { pose: [1.0, 2.0, 0.5], cov: [0.1, 0.0, 0.0, 0.1, 0.0, 0.01] },
            landmarks_total: 2,
            entries,
        }),
    }
}

/// Byte offsets in `encode(&sample(..))`.
mod at {
    pub const ROBOT_ID: usize = 2;
    pub const EPOCH: usize = 4;
    pub const BODY_TAG: usize = 14;
    pub const ENTRY_COUNT: usize = 88;
    pub const FIRST_SCOPE: usize = 90;
}

fn sample_bytes() -> Vec<u8> {
    encode(&sample(vec![entry(3, IdScope::Global), entry(4, IdScope::Local)])).unwrap()
}

fn with_entries(mut envelope: Envelope, entries: Vec<LandmarkEntry>) -> Envelope {
    match &mut envelope.body {
        Body::LandmarkInfo(info) => info.entries = entries,
        Body::GridTiles(_) | Body::RobotSightings(_) => unreachable!("a landmark envelope"),
    }
    envelope
}

/// `sample`'s header with a grid body of `tiles`.
fn grid_sample(tiles: Vec<TileEntry>) -> Envelope {
    Envelope {
        body: Body::GridTiles(GridTiles {
            pose: PoseEstimate { pose: [1.0, 2.0, 0.5], cov: [0.1, 0.0, 0.0, 0.1, 0.0, 0.01] },
            resolution_mm: 50,
            tile_cells: 32,
            tiles_total: 9,
            tiles,
        }),
        ..sample(vec![])
    }
}

fn raw_tile(tile_x: i32, data_len: usize) -> TileEntry {
    TileEntry {
        tile_x,
        tile_y: tile_x.wrapping_neg(),
        version: 1,
        encoding: TileEncoding::Raw,
        data: vec![0x5a; data_len],
    }
}

#[test]
fn sample_layout_is_as_documented() {
    let bytes = sample_bytes();
    assert_eq!(bytes[0], 1, "version");
    assert_eq!(bytes[1], 2, "robot id length");
    assert_eq!(&bytes[at::ROBOT_ID..at::ROBOT_ID + 2], b"r1");
    assert_eq!(bytes[at::BODY_TAG], 0, "Body::LandmarkInfo");
    assert_eq!(bytes[at::ENTRY_COUNT], 2);
    assert_eq!(bytes[at::FIRST_SCOPE - 1], 3, "first landmark id");
    assert_eq!(bytes[at::FIRST_SCOPE], 0, "IdScope::Global");
    assert_eq!(bytes.len(), at::ENTRY_COUNT + 1 + 2 * (1 + 1 + 48));
}

#[test]
fn worst_case_size_is_exact_and_within_the_limit() {
    let robot_id = "x".repeat(MAX_ROBOT_ID_LEN);
    let entries = (0..MAX_LANDMARK_ENTRIES).map(|_| entry(u32::MAX, IdScope::Local)).collect();
    let mut envelope = with_entries(sample(vec![]), entries);
    envelope.robot_id = robot_id;
    envelope.epoch = u64::MAX;
    envelope.seq = u64::MAX;
    match &mut envelope.body {
        Body::LandmarkInfo(info) => info.landmarks_total = u32::MAX,
        Body::GridTiles(_) | Body::RobotSightings(_) => unreachable!("a landmark envelope"),
    }
    let bytes = encode(&envelope).unwrap();
    println!(
        "worst-case envelope: {} bytes (MAX_ENVELOPE_BYTES_WORST_CASE = {MAX_ENVELOPE_BYTES_WORST_CASE}, \
         MAX_MESSAGE_BYTES = {MAX_MESSAGE_BYTES})",
        bytes.len()
    );
    assert_eq!(bytes.len(), MAX_ENVELOPE_BYTES_WORST_CASE);
    assert_eq!(MAX_ENVELOPE_BYTES_WORST_CASE, 1035);
    assert!(bytes.len() <= MAX_MESSAGE_BYTES);
    assert_eq!(decode(&bytes), Ok(envelope));
}

#[test]
fn a_worst_case_tile_fits_in_a_message_on_its_own() {
    // Structurally largest: longest id, widest integers everywhere, an incompressible tile.
    let mut envelope = grid_sample(vec![TileEntry {
        tile_x: i32::MIN,
        tile_y: i32::MIN,
        version: u32::MAX,
        encoding: TileEncoding::Raw,
        data: vec![0xa5; GRID_TILE_CELL_COUNT],
    }]);
    envelope.robot_id = "x".repeat(MAX_ROBOT_ID_LEN);
    envelope.epoch = u64::MAX;
    envelope.seq = u64::MAX;
    match &mut envelope.body {
        Body::GridTiles(grid) => {
            (grid.resolution_mm, grid.tile_cells, grid.tiles_total) = (u16::MAX, u16::MAX, u32::MAX);
        }
        Body::LandmarkInfo(_) | Body::RobotSightings(_) => unreachable!("a grid envelope"),
    }
    let bytes = encode(&envelope).unwrap();
    println!(
        "worst-case single-tile grid envelope: {} bytes = {GRID_ENVELOPE_OVERHEAD_WORST_CASE} overhead + \
         {MAX_TILE_ENTRY_BYTES} tile (MAX_MESSAGE_BYTES = {MAX_MESSAGE_BYTES})",
        bytes.len()
    );
    assert_eq!(bytes.len(), MAX_GRID_ENVELOPE_BYTES_ONE_TILE);
    assert_eq!((GRID_ENVELOPE_OVERHEAD_WORST_CASE, MAX_TILE_ENTRY_BYTES), (177, 1043));
    assert_eq!(MAX_GRID_ENVELOPE_BYTES_ONE_TILE, 1220);
    assert!(bytes.len() < MAX_MESSAGE_BYTES);
    assert_eq!(encoded_len(&envelope), bytes.len());
    assert_eq!(decode(&bytes), Ok(envelope));
}

#[test]
fn full_grid_envelopes_decode_within_the_claim_limit() {
    // 64 tiles filling the message: bincode claims 40 bytes per announced tile up front.
    // 91 bytes before the tiles; each tile is 5 bytes + its data.
    let data_len = (MAX_MESSAGE_BYTES - 91) / MAX_GRID_TILES - 5;
    let tiles: Vec<TileEntry> = (0..MAX_GRID_TILES as i32)
        .map(|i| TileEntry { encoding: TileEncoding::Deflate, ..raw_tile(i, data_len) })
        .collect();
    let envelope = grid_sample(tiles);
    let bytes = encode(&envelope).unwrap();
    assert!(bytes.len() > MAX_MESSAGE_BYTES - MAX_GRID_TILES, "{} bytes", bytes.len());
    assert_eq!(decode(&bytes), Ok(envelope));
    // Two raw tiles do not fit.
    let two = grid_sample(vec![raw_tile(0, GRID_TILE_CELL_COUNT), raw_tile(1, GRID_TILE_CELL_COUNT)]);
    let len = encoded_len(&two);
    assert!(len > MAX_MESSAGE_BYTES);
    assert_eq!(encode(&two), Err(EncodeError::TooLarge { len, max: MAX_MESSAGE_BYTES }));
}

#[test]
fn grid_bounds_are_enforced_on_both_sides() {
    let many = grid_sample((0..=MAX_GRID_TILES as i32).map(|i| raw_tile(i, 1)).collect());
    let bound = BoundsError::TooManyTiles { count: 65, max: 64 };
    assert_eq!(encode(&many), Err(EncodeError::Bounds(bound.clone())));
    assert_eq!(decode(&raw_encode(&many)), Err(DecodeError::Bounds(bound)));
    let long = grid_sample(vec![raw_tile(0, 1), raw_tile(1, GRID_TILE_CELL_COUNT + 1)]);
    let bound = BoundsError::TileDataTooLong { index: 1, len: 1025, max: 1024 };
    assert_eq!(encode(&long), Err(EncodeError::Bounds(bound.clone())));
    assert_eq!(decode(&raw_encode(&long)), Err(DecodeError::Bounds(bound)));
    assert_eq!(
        BoundsError::TileDataTooLong { index: 1, len: 1025, max: 1024 }.to_string(),
        "tile 1: 1025 bytes of data, at most 1024 are allowed"
    );
}

#[test]
fn unknown_tile_encodings_are_unknown_variants() {
    let envelope = grid_sample(vec![raw_tile(3, 4)]);
    let mut bytes = encode(&envelope).unwrap();
    // The tile is the last 1 (x) + 1 (y) + 1 (version) + 1 (encoding) + 1 (len) + 4 bytes.
    let tag = bytes.len() - 4 - 2;
    assert_eq!(bytes[tag], 0, "TileEncoding::Raw");
    bytes[tag] = 2;
    assert_eq!(decode(&bytes), Err(DecodeError::UnknownVariant { type_name: "TileEncoding", found: 2 }));
}

/// `sample`'s header with a sightings body of `entries`.
fn sightings_sample(entries: Vec<SightingEntry>) -> Envelope {
    Envelope {
        body: Body::RobotSightings(RobotSightings {
            pose: PoseEstimate { pose: [1.0, 2.0, 0.5], cov: [0.1, 0.0, 0.0, 0.1, 0.0, 0.01] },
            entries,
        }),
        ..sample(vec![])
    }
}

fn sighting_entry(observed: &str, t_s: f64) -> SightingEntry {
    SightingEntry {
        t_s,
        observed: observed.into(),
        range_m: 2.5,
        bearing_rad: -0.25,
        pose: PoseEstimate { pose: [3.0, -1.0, 0.1], cov: [0.02, 0.0, 0.0, 0.02, 0.0, 0.003] },
    }
}

#[test]
fn worst_case_sightings_envelope_size_is_exact() {
    let id = "y".repeat(MAX_ROBOT_ID_LEN);
    let entries = (0..MAX_SIGHTING_ENTRIES).map(|i| sighting_entry(&id, i as f64)).collect();
    let mut envelope = sightings_sample(entries);
    envelope.robot_id = "x".repeat(MAX_ROBOT_ID_LEN);
    envelope.epoch = u64::MAX;
    envelope.seq = u64::MAX;
    let bytes = encode(&envelope).unwrap();
    assert_eq!(bytes.len(), MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE);
    assert_eq!(MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE, 1454);
    assert_eq!(encoded_len(&envelope), bytes.len());
    assert_eq!(decode(&bytes), Ok(envelope));
}

#[test]
fn sightings_bounds_are_enforced_on_both_sides() {
    let many = sightings_sample((0..=MAX_SIGHTING_ENTRIES).map(|i| sighting_entry("r2", i as f64)).collect());
    let bound = BoundsError::TooManySightings { count: 9, max: 8 };
    assert_eq!(encode(&many), Err(EncodeError::Bounds(bound.clone())));
    assert_eq!(decode(&raw_encode(&many)), Err(DecodeError::Bounds(bound)));
    for (id, len) in [(String::new(), 0), ("z".repeat(MAX_ROBOT_ID_LEN + 1), 65)] {
        let bad = sightings_sample(vec![sighting_entry("r2", 0.0), sighting_entry(&id, 1.0)]);
        let bound = BoundsError::SightingRobotIdLength { index: 1, len, max: MAX_ROBOT_ID_LEN };
        assert_eq!(encode(&bad), Err(EncodeError::Bounds(bound.clone())));
        assert_eq!(decode(&raw_encode(&bad)), Err(DecodeError::Bounds(bound)));
    }
    // Body tag 2 is RobotSightings; 3 is unknown.
    let mut bytes = encode(&sightings_sample(vec![sighting_entry("r2", 0.0)])).unwrap();
    assert_eq!(bytes[at::BODY_TAG], 2);
    bytes[at::BODY_TAG] = 3;
    assert_eq!(decode(&bytes), Err(DecodeError::UnknownVariant { type_name: "Body", found: 3 }));
}

#[test]
fn encode_refuses_out_of_bounds_envelopes() {
    let mut e = sample(vec![]);
    e.version = WIRE_VERSION + 1;
    assert_eq!(encode(&e), Err(EncodeError::WrongVersion { found: 2, expected: 1 }));
    let mut e = sample(vec![]);
    e.robot_id.clear();
    assert_eq!(encode(&e), Err(EncodeError::Bounds(BoundsError::EmptyRobotId)));
    let mut e = sample(vec![]);
    e.robot_id = "é".repeat(33);
    assert_eq!(encode(&e), Err(EncodeError::Bounds(BoundsError::RobotIdTooLong { len: 66, max: 64 })));
    let e = sample(vec![entry(0, IdScope::Global); MAX_LANDMARK_ENTRIES + 1]);
    assert_eq!(encode(&e), Err(EncodeError::Bounds(BoundsError::TooManyEntries { count: 17, max: 16 })));
}

#[test]
fn empty_input_is_truncated() {
    assert!(matches!(decode(&[]), Err(DecodeError::Truncated { .. })));
}

#[test]
fn every_truncation_is_an_error() {
    let bytes = sample_bytes();
    for len in 0..bytes.len() {
        let result = decode(&bytes[..len]);
        assert!(matches!(result, Err(DecodeError::Truncated { .. })), "len {len}: {result:?}");
    }
    assert!(decode(&bytes).is_ok());
}

#[test]
fn huge_length_prefixes_fail_fast_without_allocating() {
    // 10 bytes: version 1, then a robot id claiming 2^60 bytes (u64 varint marker 253).
    let mut ten = vec![1, 253];
    ten.extend_from_slice(&(1u64 << 60).to_le_bytes());
    assert_eq!(ten.len(), 10);
    let start = Instant::now();
    assert_eq!(decode(&ten), Err(DecodeError::LimitExceeded { max: MAX_MESSAGE_BYTES }));

    // A valid header, then an entry vector claiming 2^60 elements, or just too many for the
    // limit (1000 × 56 in-memory bytes).
    let header = &sample_bytes()[..at::ENTRY_COUNT];
    for claim in [&[253u8][..], &[252u8], &[251u8]] {
        let mut bytes = header.to_vec();
        bytes.extend_from_slice(claim);
        bytes.extend_from_slice(&match claim[0] {
            253 => (1u64 << 60).to_le_bytes().to_vec(),
            252 => u32::MAX.to_le_bytes().to_vec(),
            _ => 1000u16.to_le_bytes().to_vec(),
        });
        assert_eq!(decode(&bytes), Err(DecodeError::LimitExceeded { max: MAX_MESSAGE_BYTES }));
    }
    assert!(start.elapsed() < Duration::from_secs(1), "took {:?}", start.elapsed());
}

#[test]
fn bad_enum_tags_are_unknown_variants() {
    // 0, 1 and 2 are LandmarkInfo, GridTiles and RobotSightings.
    let mut bytes = sample_bytes();
    bytes[at::BODY_TAG] = 3;
    assert_eq!(decode(&bytes), Err(DecodeError::UnknownVariant { type_name: "Body", found: 3 }));
    let mut bytes = sample_bytes();
    bytes[at::FIRST_SCOPE] = 2;
    assert_eq!(decode(&bytes), Err(DecodeError::UnknownVariant { type_name: "IdScope", found: 2 }));
}

#[test]
fn wrong_versions_are_refused_before_the_body() {
    for (version, prefix) in [(0u16, vec![0u8]), (2, vec![2]), (250, vec![250]), (256, vec![251, 0, 1])] {
        // The body is garbage: the version check must come first.
        let mut bytes = prefix;
        bytes.extend_from_slice(&[0xff; 40]);
        assert_eq!(decode(&bytes), Err(DecodeError::WrongVersion { found: version, expected: WIRE_VERSION }));
    }
    // A varint marker too wide for a u16.
    let mut bytes = sample_bytes();
    bytes[0] = 252;
    assert!(matches!(decode(&bytes), Err(DecodeError::Malformed(_))));
}

#[test]
fn trailing_bytes_are_refused() {
    let mut bytes = sample_bytes();
    bytes.push(0);
    assert_eq!(decode(&bytes), Err(DecodeError::TrailingBytes { extra: 1 }));
    bytes.extend_from_slice(&[7; 9]);
    assert_eq!(decode(&bytes), Err(DecodeError::TrailingBytes { extra: 10 }));
}

#[test]
fn over_long_input_is_refused_unread() {
    let mut bytes = sample_bytes();
    bytes.resize(MAX_MESSAGE_BYTES + 1, 0);
    assert_eq!(
        decode(&bytes),
        Err(DecodeError::TooLong { len: MAX_MESSAGE_BYTES + 1, max: MAX_MESSAGE_BYTES })
    );
    // Even with a wrong version: length is checked first.
    bytes[0] = 9;
    assert!(matches!(decode(&bytes), Err(DecodeError::TooLong { .. })));
}

#[test]
fn invalid_utf8_robot_id_is_refused() {
    let mut bytes = sample_bytes();
    bytes[at::ROBOT_ID] = 0xff;
    assert!(matches!(decode(&bytes), Err(DecodeError::InvalidUtf8(_))));
}

#[test]
fn decode_enforces_the_structural_bounds() {
    let e = sample(vec![entry(1, IdScope::Global); MAX_LANDMARK_ENTRIES + 1]);
    assert_eq!(
        decode(&raw_encode(&e)),
        Err(DecodeError::Bounds(BoundsError::TooManyEntries { count: 17, max: 16 }))
    );
    let mut e = sample(vec![]);
    e.robot_id = "a".repeat(MAX_ROBOT_ID_LEN + 1);
    assert_eq!(
        decode(&raw_encode(&e)),
        Err(DecodeError::Bounds(BoundsError::RobotIdTooLong { len: 65, max: 64 }))
    );
    e.robot_id.clear();
    assert_eq!(decode(&raw_encode(&e)), Err(DecodeError::Bounds(BoundsError::EmptyRobotId)));
}

#[test]
fn non_canonical_varints_are_refused() {
    let bytes = sample_bytes();
    // Version 1 as a 3-byte varint.
    let mut long_version = vec![251, 1, 0];
    long_version.extend_from_slice(&bytes[1..]);
    assert_eq!(decode(&long_version), Err(DecodeError::NonCanonical));
    // Epoch 0 as a 9-byte varint.
    let mut long_epoch = bytes[..at::EPOCH].to_vec();
    long_epoch.push(253);
    long_epoch.extend_from_slice(&0u64.to_le_bytes());
    long_epoch.extend_from_slice(&bytes[at::EPOCH + 1..]);
    assert_eq!(decode(&long_epoch), Err(DecodeError::NonCanonical));
}

#[test]
fn errors_have_clear_messages() {
    assert_eq!(
        DecodeError::WrongVersion { found: 2, expected: 1 }.to_string(),
        "message has wire version 2, this build reads version 1"
    );
    assert_eq!(DecodeError::TrailingBytes { extra: 3 }.to_string(), "3 trailing bytes after the envelope");
    assert_eq!(
        EncodeError::Bounds(BoundsError::TooManyEntries { count: 17, max: 16 }).to_string(),
        "17 landmark entries, at most 16 are allowed"
    );
}

// ---------------------------------------------------------------------------------------------
// Properties.

/// Floats of every class but NaN (NaN != NaN would break `==`).
fn float() -> prop::num::f64::Any {
    use prop::num::f64::*;
    POSITIVE | NEGATIVE | NORMAL | SUBNORMAL | ZERO | INFINITE
}

fn robot_id() -> impl Strategy<Value = String> {
    prop_oneof![
        "[A-Za-z0-9_-]{1,64}",
        // The codec accepts any UTF-8 up to the byte limit.
        "\\PC{1,16}".prop_filter("at most 64 bytes", |s| s.len() <= MAX_ROBOT_ID_LEN),
    ]
}

fn small_or_any_u64() -> impl Strategy<Value = u64> {
    prop_oneof![0..300u64, any::<u64>()]
}

fn envelope_with(float: impl Strategy<Value = f64> + Clone) -> impl Strategy<Value = Envelope> {
    let scope = prop_oneof![Just(IdScope::Global), Just(IdScope::Local)];
    let entry = (
        prop_oneof![0..300u32, any::<u32>()],
        scope,
        [float.clone(), float.clone(), float.clone(), float.clone()],
        [float.clone(), float.clone()],
    )
        .prop_map(|(landmark, scope, information, information_vector)| LandmarkEntry {
            landmark,
            scope,
            information,
            information_vector,
        });
    let pose = ([float.clone(), float.clone(), float.clone()], prop::array::uniform6(float.clone()))
        .prop_map(|(pose, cov)| PoseEstimate { pose, cov });
    let info = (pose, any::<u32>(), prop::collection::vec(entry, 0..=MAX_LANDMARK_ENTRIES))
        .prop_map(|(pose, landmarks_total, entries)| LandmarkInfo { pose, landmarks_total, entries });
    (robot_id(), small_or_any_u64(), small_or_any_u64(), float, info).prop_map(
        |(robot_id, epoch, seq, stamp_s, info)| Envelope {
            version: WIRE_VERSION,
            robot_id,
            epoch,
            seq,
            stamp_s,
            body: Body::LandmarkInfo(info),
        },
    )
}

fn grid_envelope_with(float: impl Strategy<Value = f64> + Clone) -> impl Strategy<Value = Envelope> {
    let encoding = prop_oneof![Just(TileEncoding::Raw), Just(TileEncoding::Deflate)];
    let tile =
        (any::<i32>(), any::<i32>(), any::<u32>(), encoding, prop::collection::vec(any::<u8>(), 0..40))
            .prop_map(|(tile_x, tile_y, version, encoding, data)| TileEntry {
                tile_x,
                tile_y,
                version,
                encoding,
                data,
            });
    let pose = ([float.clone(), float.clone(), float.clone()], prop::array::uniform6(float.clone()))
        .prop_map(|(pose, cov)| PoseEstimate { pose, cov });
    let grid = (pose, any::<u16>(), any::<u16>(), any::<u32>(), prop::collection::vec(tile, 0..=20))
        .prop_map(|(pose, resolution_mm, tile_cells, tiles_total, tiles)| GridTiles {
            pose,
            resolution_mm,
            tile_cells,
            tiles_total,
            tiles,
        });
    (robot_id(), small_or_any_u64(), small_or_any_u64(), float, grid).prop_map(
        |(robot_id, epoch, seq, stamp_s, grid)| Envelope {
            version: WIRE_VERSION,
            robot_id,
            epoch,
            seq,
            stamp_s,
            body: Body::GridTiles(grid),
        },
    )
}

fn sightings_envelope_with(float: impl Strategy<Value = f64> + Clone) -> impl Strategy<Value = Envelope> {
    let pose = ([float.clone(), float.clone(), float.clone()], prop::array::uniform6(float.clone()))
        .prop_map(|(pose, cov)| PoseEstimate { pose, cov });
    let entry = (float.clone(), robot_id(), float.clone(), float.clone(), pose.clone()).prop_map(
        |(t_s, observed, range_m, bearing_rad, pose)| SightingEntry {
            t_s,
            observed,
            range_m,
            bearing_rad,
            pose,
        },
    );
    let body = (pose, prop::collection::vec(entry, 0..=MAX_SIGHTING_ENTRIES))
        .prop_map(|(pose, entries)| RobotSightings { pose, entries });
    (robot_id(), small_or_any_u64(), small_or_any_u64(), float, body).prop_map(
        |(robot_id, epoch, seq, stamp_s, body)| Envelope {
            version: WIRE_VERSION,
            robot_id,
            epoch,
            seq,
            stamp_s,
            body: Body::RobotSightings(body),
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    #[test]
    fn sightings_round_trip(envelope in sightings_envelope_with(float())) {
        let bytes = encode(&envelope).unwrap();
        prop_assert!(bytes.len() <= MAX_SIGHTINGS_ENVELOPE_BYTES_WORST_CASE);
        prop_assert_eq!(bytes.len(), encoded_len(&envelope));
        prop_assert_eq!(decode(&bytes), Ok(envelope));
    }

    #[test]
    fn grid_round_trip(envelope in grid_envelope_with(float())) {
        let bytes = encode(&envelope).unwrap();
        prop_assert_eq!(bytes.len(), encoded_len(&envelope));
        prop_assert_eq!(decode(&bytes), Ok(envelope));
    }

    #[test]
    fn packed_tiles_always_encode(
        envelope in grid_envelope_with(float()),
        sizes in prop::collection::vec(0..=GRID_TILE_CELL_COUNT, 1..80),
    ) {
        // Worst-case header, then as many tiles of random sizes as `tiles_fitting` allows.
        let mut envelope = envelope;
        envelope.robot_id = "r".repeat(MAX_ROBOT_ID_LEN);
        envelope.epoch = u64::MAX;
        envelope.seq = u64::MAX;
        let candidates: Vec<TileEntry> = sizes.iter().enumerate()
            .map(|(i, &n)| TileEntry { version: u32::MAX, ..raw_tile(i32::MIN + i as i32, n) })
            .collect();
        let n = tiles_fitting(&candidates);
        prop_assert!(n >= 1, "a single tile always fits");
        if let Body::GridTiles(grid) = &mut envelope.body {
            (grid.resolution_mm, grid.tile_cells, grid.tiles_total) = (u16::MAX, u16::MAX, u32::MAX);
            grid.tiles = candidates[..n].to_vec();
        }
        let bytes = encode(&envelope).unwrap();
        prop_assert!(bytes.len() <= MAX_MESSAGE_BYTES);
        if n < candidates.len() && n < MAX_GRID_TILES {
            // With this worst-case header the budget is tight: one more tile does not fit.
            let mut more = envelope.clone();
            if let Body::GridTiles(grid) = &mut more.body {
                grid.tiles.push(candidates[n].clone());
            }
            prop_assert!(encoded_len(&more) > MAX_MESSAGE_BYTES);
        }
    }

    #[test]
    fn random_tile_data_never_panics(
        data in prop::collection::vec(any::<u8>(), 0..=GRID_TILE_CELL_COUNT + 4),
        deflate in any::<bool>(),
    ) {
        let encoding = if deflate { TileEncoding::Deflate } else { TileEncoding::Raw };
        let envelope = grid_sample(vec![TileEntry { tile_x: 0, tile_y: 0, version: 1, encoding, data }]);
        let _ = validate(&envelope);
    }

    #[test]
    fn round_trip(envelope in envelope_with(float())) {
        let bytes = encode(&envelope).unwrap();
        prop_assert!(bytes.len() <= MAX_ENVELOPE_BYTES_WORST_CASE);
        prop_assert_eq!(decode(&bytes), Ok(envelope));
    }

    #[test]
    fn round_trip_preserves_float_bits(envelope in envelope_with(prop::num::f64::ANY)) {
        let bytes = encode(&envelope).unwrap();
        let decoded = decode(&bytes).unwrap();
        prop_assert_eq!(encode(&decoded).unwrap(), bytes);
    }

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..=MAX_MESSAGE_BYTES + 8)) {
        let _ = decode(&bytes);
    }

    #[test]
    fn random_bodies_never_panic(body in prop::collection::vec(any::<u8>(), 0..1200)) {
        let mut bytes = vec![1];
        bytes.extend_from_slice(&body);
        if let Ok(envelope) = decode(&bytes) {
            prop_assert_eq!(encode(&envelope).unwrap(), bytes);
        }
    }

    #[test]
    fn mutated_messages_decode_canonically_or_fail(
        edits in prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8),
    ) {
        let mut bytes = sample_bytes();
        for (index, byte) in edits {
            let i = index.index(bytes.len());
            bytes[i] = byte;
        }
        if let Ok(envelope) = decode(&bytes) {
            prop_assert_eq!(encode(&envelope).unwrap(), bytes);
        }
    }
}
