//! The outbox's cost per message: record one 16-entry message and save the file (temporary
//! file, fsync, rename, directory fsync), with 16 (steady state: trimmed by every ack), 256
//! and 4,096 (full) entries pending. The directory is `std::env::temp_dir()`: set `TMPDIR` to
//! measure another disk.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use fleetmap_agent::outbox::{MAX_OUTBOX_ENTRIES, Outbox};
use fleetmap_proto as proto;

/// A message of landmarks `first..first + 16` with values that depend on `seq`.
fn message(seq: u64, first: u32) -> proto::Envelope {
    let entries = (first..first + 16)
        .map(|id| proto::LandmarkEntry {
            landmark: id,
            scope: proto::IdScope::Global,
            information: [10.0 + seq as f64, 0.5, 0.5, 12.0],
            information_vector: [f64::from(id), seq as f64],
        })
        .collect();
    proto::Envelope::new(
        "r1".into(),
        1,
        seq,
        seq as f64,
        proto::Body::LandmarkInfo(proto::LandmarkInfo {
            pose: proto::PoseEstimate { pose: [0.0; 3], cov: [1.0, 0.0, 0.0, 1.0, 0.0, 1.0] },
            landmarks_total: first + 16,
            entries,
        }),
    )
}

fn record_and_save(c: &mut Criterion) {
    let mut group = c.benchmark_group("outbox_record_and_save");
    group.sample_size(20);
    for pending in [16usize, 256, MAX_OUTBOX_ENTRIES] {
        let dir = tempfile::tempdir().unwrap();
        let (mut outbox, _) = Outbox::open(dir.path(), "r1", 1).unwrap();
        for k in 0..pending / 16 {
            outbox.record(&message(k as u64, (k * 16) as u32));
        }
        let mut seq = 1_000_000;
        group.bench_function(format!("{pending}_pending"), |b| {
            b.iter(|| {
                seq += 1;
                // A newer state of the last 16 landmarks: coalesced, the outbox keeps its size.
                outbox.record(&message(seq, (pending - 16) as u32));
                black_box(outbox.save().unwrap())
            })
        });
        assert_eq!(outbox.len(), pending);
    }
    group.finish();
}

criterion_group!(benches, record_and_save);
criterion_main!(benches);
