//! One full pose-graph optimization of the bundled Intel excerpt (400 poses, 513 edges),
//! from the file's initial estimate, with Gauss–Newton and with Levenberg–Marquardt.
//! The graph is parsed once outside the timed loop; each sample clones it and optimizes.

use criterion::{Criterion, criterion_group, criterion_main};
use fleetmap_slam::posegraph::{SolverConfig, optimize, pose_graph_from_g2o};
use std::hint::black_box;

const INTEL_FIRST400: &str = include_str!("../tests/data/posegraph/intel_first400.g2o");

fn bench_optimize(c: &mut Criterion) {
    let graph = pose_graph_from_g2o(INTEL_FIRST400).expect("fixture parses");
    let mut group = c.benchmark_group("posegraph_intel_first400");
    for (name, config) in [
        ("gauss_newton", SolverConfig::gauss_newton()),
        ("levenberg_marquardt", SolverConfig::levenberg_marquardt()),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| {
                let mut g = graph.clone();
                let report = optimize(&mut g, &config).expect("fixture optimizes");
                black_box(report.final_chi2)
            })
        });
    }
    group.bench_function("parse_g2o", |b| {
        b.iter(|| black_box(pose_graph_from_g2o(black_box(INTEL_FIRST400))))
    });
    group.finish();
}

criterion_group!(benches, bench_optimize);
criterion_main!(benches);
