//! Inter-robot alignment costs at fleet sizes.
//!
//! - `align_landmarks/60x60`: two robots that both saw the same 60-landmark field (30 × 30 m,
//!   σ 0.05–0.3 m, unknown start poses): 1770 pairs per set, so 600 B pairs are sampled.
//! - `align_landmarks/overlap_40`: the test scenario — 60 landmarks, each robot sees 40
//!   (20 shared): every B pair seeds hypotheses.
//! - `align_landmarks/unrelated_60x60`: two unrelated 60-landmark fields (the refusal path).
//! - `pcm/100`: PCM over 100 candidates — 70 noisy copies of the true transform, 25 random
//!   and 5 mutually consistent around a wrong one.
//!
//! Run: `cargo bench -p fleetmap-slam --bench alignment`.

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use fleetmap_slam::alignment::{
    CandidateKind, LandmarkAlignmentConfig, PcmConfig, RelativePoseCandidate, align_landmarks,
    select_consistent,
};
use fleetmap_slam::{LandmarkEstimate, Pose2};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::f64::consts::PI;
use std::hint::black_box;
use std::time::Duration;

fn random_cov(rng: &mut ChaCha8Rng) -> Matrix2<f64> {
    let s1: f64 = rng.random_range(0.05..0.3);
    let s2: f64 = rng.random_range(0.05..=s1);
    let (s, c) = rng.random_range(0.0..PI).sin_cos();
    let r = Matrix2::new(c, -s, s, c);
    r * Matrix2::new(s1 * s1, 0.0, 0.0, s2 * s2) * r.transpose()
}

fn field(rng: &mut ChaCha8Rng, n: usize) -> Vec<Vector2<f64>> {
    (0..n).map(|_| Vector2::new(rng.random_range(-15.0..15.0), rng.random_range(-15.0..15.0))).collect()
}

fn robot_map(
    rng: &mut ChaCha8Rng,
    points: &[Vector2<f64>],
    world_from_robot: &Pose2,
) -> Vec<LandmarkEstimate> {
    points
        .iter()
        .enumerate()
        .map(|(k, p)| {
            let cov = random_cov(rng);
            let l = cov.cholesky().unwrap().l();
            let noise = l * Vector2::new(rng.sample(StandardNormal), rng.sample(StandardNormal));
            LandmarkEstimate {
                id: 1000 + k as u32,
                mean: world_from_robot.inverse_transform_point(p) + noise,
                cov,
            }
        })
        .collect()
}

fn pose(rng: &mut ChaCha8Rng) -> Pose2 {
    Pose2::new(rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0), rng.random_range(-PI..PI))
}

fn bench(c: &mut Criterion) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let world = field(&mut rng, 60);
    let (pa, pb) = (pose(&mut rng), pose(&mut rng));
    let full_a = robot_map(&mut rng, &world, &pa);
    let full_b = robot_map(&mut rng, &world, &pb);
    let mut sorted = world.clone();
    sorted.sort_by(|p, q| p.x.total_cmp(&q.x));
    let part_a = robot_map(&mut rng, &sorted[..40], &pa);
    let part_b = robot_map(&mut rng, &sorted[20..], &pb);
    let other = field(&mut rng, 60);
    let unrelated_b = robot_map(&mut rng, &other, &pb);
    let config = LandmarkAlignmentConfig::default();
    for (name, a, b) in [
        ("60x60", &full_a, &full_b),
        ("overlap_40", &part_a, &part_b),
        ("unrelated_60x60", &full_a, &unrelated_b),
    ] {
        let outcome = align_landmarks(a, b, &config, &mut ChaCha8Rng::seed_from_u64(2)).unwrap();
        let s = outcome.statistics();
        eprintln!(
            "align_landmarks/{name}: aligned={} hypotheses={} bins={} best_inliers={} log10_nfa={:.1}",
            outcome.aligned().is_some(),
            s.hypotheses,
            s.vote_bins,
            s.best_inliers,
            s.best_log10_nfa
        );
    }

    let mut group = c.benchmark_group("align_landmarks");
    group.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(4));
    for (name, a, b) in [
        ("60x60", &full_a, &full_b),
        ("overlap_40", &part_a, &part_b),
        ("unrelated_60x60", &full_a, &unrelated_b),
    ] {
        group.bench_with_input(BenchmarkId::from_parameter(name), &name, |bencher, _| {
            bencher.iter(|| {
                let mut r = ChaCha8Rng::seed_from_u64(2);
                align_landmarks(black_box(a), black_box(b), &config, &mut r).unwrap()
            })
        });
    }
    group.finish();

    let truth = Pose2::new(4.0, -7.0, 0.6);
    let decoy = Pose2::new(-9.0, 3.0, -1.9);
    let mut candidates = Vec::new();
    for k in 0..100u64 {
        let xy = random_cov(&mut rng) * 2.0;
        let st = rng.random_range(0.5f64..5.0).to_radians();
        let covariance =
            Matrix3::new(xy[(0, 0)], xy[(0, 1)], 0.0, xy[(1, 0)], xy[(1, 1)], 0.0, 0.0, 0.0, st * st);
        let l = covariance.cholesky().unwrap().l();
        let n =
            Vector3::new(rng.sample(StandardNormal), rng.sample(StandardNormal), rng.sample(StandardNormal));
        let a_from_b = match k {
            0..70 => Pose2::from_vector(&(truth.to_vector() + l * n)),
            70..95 => pose(&mut rng),
            _ => Pose2::from_vector(&(decoy.to_vector() + l * n)),
        };
        candidates.push(RelativePoseCandidate {
            a_from_b,
            covariance,
            kind: CandidateKind::ALL[k as usize % 3],
            tag: k,
            conclusive: false,
        });
    }
    let pcm_config = PcmConfig::default();
    let outcome = select_consistent(&candidates, &pcm_config).unwrap();
    eprintln!("pcm/100: clique {} accepted={}", outcome.clique.len(), outcome.accepted().is_some());
    let mut group = c.benchmark_group("pcm");
    group.sample_size(20).warm_up_time(Duration::from_millis(500)).measurement_time(Duration::from_secs(4));
    group.bench_function("100", |b| {
        b.iter(|| select_consistent(black_box(&candidates), &pcm_config).unwrap())
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
