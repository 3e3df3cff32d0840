//! `ServerCore` throughput without the network: decode + validate + apply per message, and
//! building a map version (recompute dirty landmarks + serialize the JSON).

#[path = "../tests/common/mod.rs"]
mod common;

use std::hint::black_box;

use common::{Fleet, Msg, entry, envelope, msg};
use criterion::{BatchSize, Criterion, Throughput, criterion_group, criterion_main};
use fleetmap_server::core::{CoreConfig, ServerCore};

/// Messages of 3 EKF agents over 120 simulated seconds, plus their final flush.
fn agent_messages() -> Vec<Msg> {
    let mut fleet = Fleet::new(3, 120.0);
    let mut messages = fleet.run();
    messages.extend(fleet.flush());
    messages
}

/// 100 robots × 20 messages of 16 entries over 2,000 landmarks (each landmark seen by ~16
/// robots), in robot-interleaved order.
fn synthetic_messages() -> Vec<Msg> {
    let mut out = Vec::new();
    for seq in 0..20u64 {
        for r in 0..100u32 {
            let entries = (0..16u32)
                .map(|k| {
                    let id = (r * 20 + seq as u32 * 16 + k) % 2000;
                    entry(id, 10.0 + f64::from(r), [f64::from(id % 50), f64::from(id / 50)])
                })
                .collect();
            out.push(msg(&envelope(&format!("r{r}"), 1, seq, entries)));
        }
    }
    out
}

fn handle_messages(c: &mut Criterion) {
    let mut group = c.benchmark_group("handle_message");
    for (name, messages) in
        [("ekf_3_robots", agent_messages()), ("synthetic_100_robots", synthetic_messages())]
    {
        group.throughput(Throughput::Elements(messages.len() as u64));
        group.bench_function(name, |b| {
            b.iter_batched(
                || ServerCore::new(CoreConfig::default()),
                |mut core| {
                    for m in &messages {
                        let _ = black_box(core.handle_message(0.0, &m.robot, &m.bytes));
                    }
                    core
                },
                BatchSize::LargeInput,
            )
        });
    }
    group.finish();
}

fn build_version(c: &mut Criterion) {
    let mut group = c.benchmark_group("build_version");
    for (name, messages) in
        [("ekf_3_robots", agent_messages()), ("synthetic_100_robots", synthetic_messages())]
    {
        let mut core = ServerCore::new(CoreConfig::default());
        for m in &messages {
            core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
        }
        let landmarks = core.build_version(0.0).landmarks;
        group.bench_function(format!("{name}_{landmarks}_landmarks"), |b| {
            b.iter(|| black_box(core.build_version(0.0)))
        });
        // After one more message: 16 dirty landmarks recomputed, everything serialized.
        let last = messages.last().unwrap().clone();
        let decoded = fleetmap_proto::decode(&last.bytes).unwrap();
        let mut seq = decoded.seq;
        group.bench_function(format!("{name}_after_one_message"), |b| {
            b.iter(|| {
                seq += 1;
                let mut e = decoded.clone();
                e.seq = seq;
                core.handle_envelope(0.0, &last.robot, &e, last.bytes.len()).unwrap();
                black_box(core.build_version(0.0))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, handle_messages, build_version);
criterion_main!(benches);
