//! Golden byte fixtures: the v1 encoding is frozen by `tests/data/v1/*.bin`.
//!
//! Each fixture is built by a deterministic constructor below; the test checks that the file
//! decodes to the constructor's envelope and that encoding the envelope gives the file's bytes.
//! A missing fixture is written only with `FLEETMAP_BLESS=1`; an existing one is never
//! rewritten (see `tests/data/README.md`).

use std::path::{Path, PathBuf};
use std::{env, fs};

use fleetmap_proto::{
    Body, Envelope, IdScope, LandmarkEntry, LandmarkInfo, MAX_ENVELOPE_BYTES_WORST_CASE,
    MAX_LANDMARK_ENTRIES, MAX_ROBOT_ID_LEN, PoseEstimate, WIRE_VERSION, decode, encode, validate,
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
];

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

#[test]
fn fixtures_match_constructors() {
    let bless = env::var("FLEETMAP_BLESS").as_deref() == Ok("1");
    for &(name, make) in FIXTURES {
        let envelope = make();
        validate(&envelope).unwrap_or_else(|e| panic!("{name}: not a valid envelope: {e}"));
        let bytes = encode(&envelope).unwrap_or_else(|e| panic!("{name}: {e}"));
        let path = dir().join(format!("{name}.bin"));
        if !path.exists() {
            assert!(bless, "fixture {} is missing: run with FLEETMAP_BLESS=1 to create it", path.display());
            fs::create_dir_all(dir()).unwrap();
            fs::write(&path, &bytes).unwrap();
            eprintln!("blessed new fixture {} ({} bytes)", path.display(), bytes.len());
        }
        let file = fs::read(&path).unwrap();
        assert_eq!(decode(&file).as_ref(), Ok(&envelope), "{name}: decode(file)");
        assert!(bytes == file, "{name}: encode(constructor()) differs from the fixture");
    }
}

#[test]
fn every_fixture_file_has_a_constructor() {
    for file in fs::read_dir(dir()).unwrap() {
        let path = file.unwrap().path();
        let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
        assert!(
            path.extension().is_some_and(|e| e == "bin") && FIXTURES.iter().any(|&(name, _)| name == stem),
            "{} has no constructor in tests/golden.rs",
            path.display()
        );
    }
}

#[test]
fn worst_case_fixture_has_the_worst_case_size() {
    assert_eq!(encode(&worst_case()).unwrap().len(), MAX_ENVELOPE_BYTES_WORST_CASE);
}
