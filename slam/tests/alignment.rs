//! Inter-robot alignment: landmark correspondence search without ids, PCM, and their math.
//!
//! Simulated fleets: a random landmark field, robots starting at unknown random poses, each
//! reporting noisy estimates (per-landmark anisotropic covariances, σ 0.05–0.3 m) of the
//! landmarks it saw, under shuffled robot-local ids. Success rates are computed and printed
//! (`cargo nextest run -p fleetmap-slam --test alignment --no-capture`).

use fleetmap_slam::alignment::clique::{Graph, maximum_cliques};
use fleetmap_slam::alignment::landmarks::poisson_binomial_tail;
use fleetmap_slam::alignment::procrustes::{PointPair, fit_rigid, transform_point_jacobian};
use fleetmap_slam::alignment::se2::{
    between_jacobians, compose_jacobians, compose_with_covariance, inverse_jacobian, parameter_difference,
};
use fleetmap_slam::alignment::{
    AlignmentError, AlignmentOutcome, CandidateKind, LandmarkAlignmentConfig, LandmarkSet, PcmConfig,
    PcmDecision, RefusalReason, RelativePoseCandidate, align_landmarks, pcm, select_consistent,
    select_consistent_keeping,
};
use fleetmap_slam::numdiff::{assert_jacobian_close, numerical_jacobian};
use fleetmap_slam::{LandmarkEstimate, Pose2, wrap_angle};
use nalgebra::{Matrix2, Matrix3, SVector, Vector2, Vector3};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::f64::consts::PI;

mod alignment_support;
use alignment_support::{
    NullScenes, OverlapScene, Tally, gauss2, random_cov, random_pose, robot_map, uniform_field,
};

// ---------------------------------------------------------------- landmark alignment

#[test]
fn overlapping_robots_align_and_never_wrongly() {
    let config = LandmarkAlignmentConfig::default();
    let mut tally = Tally::default();
    let (mut nees_sum, mut nees_n) = (0.0, 0);
    let (mut origin_ok, mut true_inliers, mut all_inliers, mut shared_total) = (0, 0, 0, 0);
    let mut max_disp: f64 = 0.0;
    for seed in 0..50 {
        let OverlapScene {
            map_a,
            map_b,
            truth_a,
            truth_b,
            a_from_b,
            b_points,
            shared,
            landmarks: n,
            mut rng,
        } = OverlapScene::generate(1000 + seed);
        shared_total += shared;

        let outcome = align_landmarks(&map_a, &map_b, &config, &mut rng).unwrap();
        let s = outcome.statistics();
        if let Some((rot, disp)) = tally.classify(&outcome, &a_from_b, &b_points) {
            let al = outcome.aligned().unwrap();
            max_disp = max_disp.max(disp);
            let e = parameter_difference(&a_from_b, &al.a_from_b);
            nees_sum += e.dot(&(al.covariance.try_inverse().unwrap() * e));
            nees_n += 1;
            if (al.a_from_b.translation() - a_from_b.translation()).norm() < 0.3 && rot < 3f64.to_radians() {
                origin_ok += 1;
            }
            all_inliers += al.inliers.len();
            true_inliers += al.inliers.iter().filter(|c| truth_a[c.index_a] == truth_b[c.index_b]).count();
        } else {
            println!(
                "seed {seed}: refused ({:?}) n={n} shared={} best={} log10NFA={:.1} rival={:?}/{:?}",
                match &outcome {
                    AlignmentOutcome::Refused(r) => r.reason,
                    AlignmentOutcome::Aligned(_) => unreachable!(),
                },
                shared,
                s.best_inliers,
                s.best_log10_nfa,
                s.rival_inliers,
                s.rival_log10_nfa.map(|v| (v * 10.0).round() / 10.0),
            );
        }
    }
    let rate = tally.correct as f64 / tally.runs as f64;
    println!(
        "overlap: {} runs, {} correct (<0.3 m, <3°) = {:.0} %, {} loose, {} wrong (>1 m or >10°), {} refused; \
         mean shared landmarks {:.1}; max landmark displacement {max_disp:.3} m; origin translation <0.3 m on {origin_ok}; \
         inlier precision {:.3}; mean NEES {:.2} (χ²₃ mean 3)",
        tally.runs,
        tally.correct,
        100.0 * rate,
        tally.loose,
        tally.wrong,
        tally.refused,
        shared_total as f64 / tally.runs as f64,
        true_inliers as f64 / all_inliers.max(1) as f64,
        nees_sum / nees_n.max(1) as f64,
    );
    assert_eq!(tally.wrong, 0, "{tally:?}");
    // The target. The thresholds were chosen on other seeds (the validation set of
    // `examples/landmark_alignment_rates.rs`), not on these; see docs/BENCHMARKS.md,
    // "Inter-robot alignment".
    assert!(rate >= 0.95, "only {:.0} % aligned: {tally:?}", 100.0 * rate);
    // Mean of 50 χ²₃ draws: 3 ± 0.35; 4.5 is beyond 4σ, so this fails only if the covariance
    // is really too small.
    assert!(nees_sum / (nees_n as f64) < 4.5, "mean NEES {}", nees_sum / nees_n as f64);
}

#[test]
fn disjoint_maps_are_never_merged() {
    let config = LandmarkAlignmentConfig::default();
    let mut split = Tally::default();
    let mut unrelated = Tally::default();
    let mut worst_log10_nfa = f64::INFINITY;
    for seed in 0..50 {
        let mut rng = ChaCha8Rng::seed_from_u64(2000 + seed);
        let scenes = NullScenes::halves(&mut rng);
        let (map_a, map_b) = &scenes.halves;
        let outcome = align_landmarks(map_a, map_b, &config, &mut rng).unwrap();
        split.classify(&outcome, &Pose2::identity(), &[]);
        worst_log10_nfa = worst_log10_nfa.min(outcome.statistics().best_log10_nfa);

        let (map_a, map_b) = scenes.unrelated(&mut rng);
        let outcome = align_landmarks(&map_a, &map_b, &config, &mut rng).unwrap();
        unrelated.classify(&outcome, &Pose2::identity(), &[]);
        worst_log10_nfa = worst_log10_nfa.min(outcome.statistics().best_log10_nfa);
    }
    println!(
        "disjoint halves: {} of {} accepted; unrelated fields: {} of {} accepted; smallest best log10 NFA {worst_log10_nfa:.2}",
        split.runs - split.refused,
        split.runs,
        unrelated.runs - unrelated.refused,
        unrelated.runs
    );
    assert_eq!(split.refused, split.runs, "{split:?}");
    assert_eq!(unrelated.refused, unrelated.runs, "{unrelated:?}");
}

#[test]
fn repetitive_layouts_are_correct_or_refused() {
    let config = LandmarkAlignmentConfig::default();
    let mut grid = Tally::default();
    for seed in 0..30 {
        let mut rng = ChaCha8Rng::seed_from_u64(3000 + seed);
        // An 8 × 8 lattice, 4 m spacing, placed to 5 cm (a warehouse of racks).
        let world: Vec<Vector2<f64>> = (0..64)
            .map(|k| {
                Vector2::new(4.0 * (k % 8) as f64 - 14.0, 4.0 * (k / 8) as f64 - 14.0)
                    + gauss2(&mut rng, &Matrix2::identity().scale(0.05 * 0.05))
            })
            .collect();
        let mut scene = OverlapScene::partial_views(rng, &world);
        let outcome = align_landmarks(&scene.map_a, &scene.map_b, &config, &mut scene.rng).unwrap();
        grid.classify(&outcome, &scene.a_from_b, &scene.b_points);
    }
    // Rings of 8, 8 and 12 landmarks: 45° (and 90°, ...) rotational symmetry.
    let mut rings = Tally::default();
    for seed in 0..20 {
        let mut rng = ChaCha8Rng::seed_from_u64(4000 + seed);
        let mut world = Vec::new();
        for (count, radius) in [(8, 4.0), (8, 9.0), (12, 14.0)] {
            for k in 0..count {
                let phi = 2.0 * PI * k as f64 / count as f64;
                world.push(Vector2::new(radius * phi.cos(), radius * phi.sin()));
            }
        }
        let all: Vec<usize> = (0..world.len()).collect();
        let world_from_a = random_pose(&mut rng, 20.0);
        let world_from_b = random_pose(&mut rng, 20.0);
        let (map_a, _) = robot_map(&mut rng, &world, &all, &world_from_a);
        let (map_b, truth_b) = robot_map(&mut rng, &world, &all, &world_from_b);
        let a_from_b = world_from_a.inverse().compose(&world_from_b);
        let b_points: Vec<_> =
            truth_b.iter().map(|&w| world_from_b.inverse_transform_point(&world[w])).collect();
        let outcome = align_landmarks(&map_a, &map_b, &config, &mut rng).unwrap();
        rings.classify(&outcome, &a_from_b, &b_points);
        if let AlignmentOutcome::Refused(r) = &outcome {
            assert!(matches!(r.reason, RefusalReason::Ambiguous { .. }), "rings refused for {:?}", r.reason);
        }
    }
    println!("lattice: {grid:?}\nrings: {rings:?}");
    assert_eq!(grid.wrong + grid.loose, 0, "lattice: {grid:?}");
    assert_eq!(rings.wrong + rings.loose, 0, "rings: {rings:?}");
}

#[test]
fn alignment_is_deterministic_per_seed_and_sampling_is_used_for_large_sets() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let world = uniform_field(&mut rng, 60, 15.0);
    let all: Vec<usize> = (0..60).collect();
    let (pose_a, pose_b) = (random_pose(&mut rng, 20.0), random_pose(&mut rng, 20.0));
    let (map_a, _) = robot_map(&mut rng, &world, &all, &pose_a);
    let (map_b, _) = robot_map(&mut rng, &world, &all, &pose_b);
    // 1770 pairs > max_seed_pairs: sampled.
    let config = LandmarkAlignmentConfig::default();
    let run = |seed| align_landmarks(&map_a, &map_b, &config, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap();
    assert_eq!(run(9), run(9));
    assert!(run(9).aligned().is_some());
}

#[test]
fn tiny_or_degenerate_sets_are_refused_not_errors() {
    let lm = |id, x: f64, y: f64| LandmarkEstimate {
        id,
        mean: Vector2::new(x, y),
        cov: Matrix2::identity() * 0.01,
    };
    let config = LandmarkAlignmentConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let one = [lm(1, 0.0, 0.0)];
    let out = align_landmarks(&one, &one, &config, &mut rng).unwrap();
    assert!(matches!(out, AlignmentOutcome::Refused(ref r) if r.reason == RefusalReason::NoHypothesis));
    // Collinear, evenly spaced: fits in two directions and several shifts; never accepted.
    let line: Vec<_> = (0..10).map(|k| lm(k, 3.0 * k as f64, 0.0)).collect();
    let out = align_landmarks(&line, &line, &config, &mut rng).unwrap();
    assert!(out.aligned().is_none(), "{out:?}");
}

#[test]
fn invalid_landmarks_are_named() {
    let config = LandmarkAlignmentConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let good: Vec<_> = (0..6)
        .map(|k| LandmarkEstimate {
            id: 100 + k,
            mean: Vector2::new(k as f64, (k * k) as f64),
            cov: Matrix2::identity() * 0.01,
        })
        .collect();

    let mut bad = good.clone();
    bad[3].mean.y = f64::NAN;
    let err = align_landmarks(&good, &bad, &config, &mut rng).unwrap_err();
    assert_eq!(
        err,
        AlignmentError::NonFiniteLandmark { set: LandmarkSet::B, index: 3, id: 103, field: "mean" }
    );
    assert_eq!(err.to_string(), "landmark 3 (id 103) of set b: non-finite mean");

    let mut bad = good.clone();
    bad[5].cov = Matrix2::new(0.01, 0.02, 0.02, 0.01); // indefinite: det < 0
    let err = align_landmarks(&bad, &good, &config, &mut rng).unwrap_err();
    assert!(matches!(
        err,
        AlignmentError::InvalidLandmarkCovariance { set: LandmarkSet::A, index: 5, id: 105, .. }
    ));
    assert!(
        err.to_string().starts_with("landmark 5 (id 105) of set a: covariance is not positive definite"),
        "{err}"
    );

    let mut bad = good.clone();
    bad[1].cov[(0, 1)] = 0.005; // asymmetric
    let err = align_landmarks(&good, &bad, &config, &mut rng).unwrap_err();
    assert!(err.to_string().contains("not symmetric"), "{err}");

    let mut bad = good.clone();
    bad[2].cov[(1, 1)] = f64::INFINITY;
    let err = align_landmarks(&good, &bad, &config, &mut rng).unwrap_err();
    assert_eq!(
        err,
        AlignmentError::NonFiniteLandmark { set: LandmarkSet::B, index: 2, id: 102, field: "covariance" }
    );

    let bad_config = LandmarkAlignmentConfig { min_inliers: 2, ..config };
    assert!(matches!(
        align_landmarks(&good, &good, &bad_config, &mut rng),
        Err(AlignmentError::InvalidParameter { name: "min_inliers", .. })
    ));
}

// ---------------------------------------------------------------- PCM

fn random_pose_cov(rng: &mut ChaCha8Rng) -> Matrix3<f64> {
    let xy = random_cov(rng, 0.05, 0.5);
    let s_theta = rng.random_range(0.5f64..5.0).to_radians();
    let independent =
        Matrix3::new(xy[(0, 0)], xy[(0, 1)], 0.0, xy[(1, 0)], xy[(1, 1)], 0.0, 0.0, 0.0, s_theta * s_theta);
    // The xy–θ correlation of an estimate made a lever arm (up to 3 m) away from the origin.
    let lever = Matrix3::new(
        1.0,
        0.0,
        rng.random_range(-3.0..3.0),
        0.0,
        1.0,
        rng.random_range(-3.0..3.0),
        0.0,
        0.0,
        1.0,
    );
    lever * independent * lever.transpose()
}

fn noisy_candidate(
    rng: &mut ChaCha8Rng,
    truth: &Pose2,
    kind: CandidateKind,
    tag: u64,
) -> RelativePoseCandidate {
    let covariance = random_pose_cov(rng);
    let l = covariance.cholesky().unwrap().l();
    let n = Vector3::new(rng.sample(StandardNormal), rng.sample(StandardNormal), rng.sample(StandardNormal));
    RelativePoseCandidate {
        a_from_b: Pose2::from_vector(&(truth.to_vector() + l * n)),
        covariance,
        kind,
        tag,
        conclusive: false,
    }
}

fn kind_of(k: usize) -> CandidateKind {
    CandidateKind::ALL[k % 3]
}

#[test]
fn pcm_keeps_the_true_candidates_among_spurious_ones() {
    let config = PcmConfig::default();
    let (mut true_kept, mut true_total, mut worst_nees) = (0, 0, 0.0f64);
    for seed in 0..50 {
        let mut rng = ChaCha8Rng::seed_from_u64(6000 + seed);
        let truth = random_pose(&mut rng, 30.0);
        let n_true = 20;
        let mut candidates: Vec<_> =
            (0..n_true).map(|k| noisy_candidate(&mut rng, &truth, kind_of(k), k as u64)).collect();
        // 9 spurious of 29 (31 %): 5 random transforms, and 4 mutually consistent ones around
        // a wrong transform (a repeated wrong alignment).
        for k in 0..5 {
            let covariance = random_pose_cov(&mut rng);
            let wrong = random_pose(&mut rng, 30.0);
            candidates.push(RelativePoseCandidate {
                a_from_b: wrong,
                covariance,
                kind: kind_of(k),
                tag: 100 + k as u64,
                conclusive: false,
            });
        }
        let decoy = truth.compose(&Pose2::new(rng.random_range(3.0..10.0), rng.random_range(-5.0..5.0), 0.3));
        for k in 0..4 {
            candidates.push(noisy_candidate(&mut rng, &decoy, kind_of(k), 200 + k as u64));
        }
        let mut order: Vec<usize> = (0..candidates.len()).collect();
        order.shuffle(&mut rng);
        let shuffled: Vec<_> = order.iter().map(|&k| candidates[k]).collect();

        let outcome = select_consistent(&shuffled, &config).unwrap();
        let fused =
            outcome.accepted().unwrap_or_else(|| panic!("seed {seed}: refused {:?}", outcome.decision));
        for &k in &outcome.clique {
            assert!(
                shuffled[k].tag < n_true as u64,
                "seed {seed}: spurious candidate {} accepted",
                shuffled[k].tag
            );
        }
        true_kept += outcome.clique.len();
        true_total += n_true;
        let e = parameter_difference(&truth, &fused.a_from_b);
        let nees = e.dot(&(fused.covariance.try_inverse().unwrap() * e));
        worst_nees = worst_nees.max(nees);
        let t = outcome.tally;
        assert_eq!(t.accepted.iter().sum::<usize>(), outcome.clique.len());
        assert_eq!(t.accepted.iter().sum::<usize>() + t.rejected.iter().sum::<usize>(), shuffled.len());
    }
    println!(
        "pcm: 50 seeds, 0 spurious accepted, {:.1} % of true candidates kept, largest fused NEES {worst_nees:.2}",
        100.0 * true_kept as f64 / true_total as f64
    );
    // Each true pair fails the 99 % test with probability 0.01; with 190 pairs about two fail per
    // run, each costing at most one member: ~90 % kept on average.
    assert!(true_kept as f64 >= 0.8 * true_total as f64, "{true_kept} of {true_total}");
    // 50 fused estimates: the largest NEES stays below the χ²₃ 99.99 % point (21.1) unless the
    // fused covariance is wrong.
    assert!(worst_nees < 21.1, "largest fused NEES {worst_nees}");
}

/// The truth of [`tied_cliques`].
const TIE_TRUTH: Pose2 = Pose2 { x: 5.0, y: -3.0, theta: 1.0 };

/// Four candidates around [`TIE_TRUTH`] (indices 0–3, mixed kinds) and four grid candidates
/// around a decoy (4–7): two maximum cliques of four.
fn tied_cliques(rng: &mut ChaCha8Rng) -> Vec<RelativePoseCandidate> {
    let decoy = Pose2::new(-8.0, 2.0, -2.0);
    let mut candidates: Vec<_> =
        (0..4).map(|k| noisy_candidate(rng, &TIE_TRUTH, kind_of(k), k as u64)).collect();
    candidates.extend((0..4).map(|k| noisy_candidate(rng, &decoy, CandidateKind::Grid, 10 + k)));
    candidates
}

#[test]
fn pcm_refuses_ties_and_small_sets_and_counts_kinds() {
    let config = PcmConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let truth = TIE_TRUTH;
    let mut candidates = tied_cliques(&mut rng);
    let out = select_consistent(&candidates, &config).unwrap();
    assert_eq!(out.decision, PcmDecision::Refused(pcm::PcmRefusal::Ambiguous { size: 4 }));
    assert_eq!(out.tally.rejected.iter().sum::<usize>(), 8);

    // One more true candidate breaks the tie.
    candidates.push(noisy_candidate(&mut rng, &truth, CandidateKind::Sighting, 99));
    let out = select_consistent(&candidates, &config).unwrap();
    assert_eq!(out.clique, vec![0, 1, 2, 3, 8]);
    assert_eq!(out.tally.accepted(CandidateKind::Landmarks), 2);
    assert_eq!(out.tally.accepted(CandidateKind::Grid), 1);
    assert_eq!(out.tally.accepted(CandidateKind::Sighting), 2);
    assert_eq!(out.tally.rejected(CandidateKind::Grid), 4);
    assert!(out.is_accepted(8) && !out.is_accepted(5));

    let two: Vec<_> =
        (0..2).map(|k| noisy_candidate(&mut rng, &truth, CandidateKind::Landmarks, k)).collect();
    let out = select_consistent(&two, &config).unwrap();
    assert_eq!(out.decision, PcmDecision::Refused(pcm::PcmRefusal::TooSmall { size: 2, required: 3 }));
    let out = select_consistent(&[], &config).unwrap();
    assert_eq!(out.decision, PcmDecision::Refused(pcm::PcmRefusal::NoCandidates));
}

#[test]
fn a_conclusive_candidate_needs_no_clique_of_three_but_is_refused_when_contradicted() {
    let config = PcmConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let truth = TIE_TRUTH;
    let conclusive = |rng: &mut ChaCha8Rng, tag| RelativePoseCandidate {
        conclusive: true,
        ..noisy_candidate(rng, &truth, CandidateKind::Landmarks, tag)
    };
    // Alone, or with one agreeing candidate, a conclusive candidate is accepted.
    let alone = [conclusive(&mut rng, 0)];
    let out = select_consistent(&alone, &config).unwrap();
    assert_eq!(out.clique, vec![0]);
    assert!(out.accepted().is_some(), "{:?}", out.decision);
    let pair = [noisy_candidate(&mut rng, &truth, CandidateKind::Grid, 1), conclusive(&mut rng, 2)];
    let out = select_consistent(&pair, &config).unwrap();
    assert_eq!(out.clique, vec![0, 1]);
    assert!(out.accepted().is_some(), "{:?}", out.decision);
    // The same pair without the flag is too small.
    let plain = [pair[0], RelativePoseCandidate { conclusive: false, ..pair[1] }];
    let out = select_consistent(&plain, &config).unwrap();
    assert_eq!(out.decision, PcmDecision::Refused(pcm::PcmRefusal::TooSmall { size: 2, required: 3 }));
    // One candidate elsewhere contradicts it: a tie of two single cliques, refused.
    let elsewhere = Pose2::new(truth.x + 8.0, truth.y - 5.0, truth.theta + 1.0);
    let contradicted = [alone[0], noisy_candidate(&mut rng, &elsewhere, CandidateKind::Sighting, 3)];
    let out = select_consistent(&contradicted, &config).unwrap();
    assert_eq!(out.decision, PcmDecision::Refused(pcm::PcmRefusal::Ambiguous { size: 1 }));
    // A larger consistent clique that does not hold it wins over it, flag or not.
    let mut outvoted: Vec<_> =
        (10..13).map(|k| noisy_candidate(&mut rng, &elsewhere, CandidateKind::Landmarks, k)).collect();
    outvoted.push(alone[0]);
    let out = select_consistent(&outvoted, &config).unwrap();
    assert_eq!(out.clique, vec![0, 1, 2]);
    assert!(out.accepted().is_some() && !out.is_accepted(3));
}

#[test]
fn an_incumbent_breaks_a_tie_but_not_a_larger_clique() {
    let config = PcmConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut candidates = tied_cliques(&mut rng);
    let ambiguous = PcmDecision::Refused(pcm::PcmRefusal::Ambiguous { size: 4 });
    assert_eq!(select_consistent_keeping(&candidates, &config, None).unwrap().decision, ambiguous);
    // Either side of the tie is kept when it holds the incumbent.
    for (incumbent, clique) in [(2, vec![0, 1, 2, 3]), (5, vec![4, 5, 6, 7])] {
        let out = select_consistent_keeping(&candidates, &config, Some(incumbent)).unwrap();
        assert_eq!(out.clique, clique, "incumbent {incumbent}");
        assert!(out.accepted().is_some(), "incumbent {incumbent}: {:?}", out.decision);
    }
    // A larger clique without the incumbent wins.
    candidates.push(noisy_candidate(&mut rng, &TIE_TRUTH, CandidateKind::Sighting, 99));
    let out = select_consistent_keeping(&candidates, &config, Some(5)).unwrap();
    assert_eq!(out.clique, vec![0, 1, 2, 3, 8]);
    assert!(out.accepted().is_some());
    // An incumbent outside every maximum clique changes nothing, and a bad index is named.
    let mut with_outlier = candidates[..8].to_vec();
    with_outlier.push(noisy_candidate(&mut rng, &Pose2::new(30.0, 30.0, 0.0), CandidateKind::Grid, 50));
    let out = select_consistent_keeping(&with_outlier, &config, Some(8)).unwrap();
    assert_eq!(out.decision, ambiguous);
    assert!(matches!(
        select_consistent_keeping(&candidates, &config, Some(9)),
        Err(AlignmentError::InvalidParameter { name: "incumbent", .. })
    ));
}

#[test]
fn invalid_candidates_are_named() {
    let config = PcmConfig::default();
    let good = RelativePoseCandidate {
        a_from_b: Pose2::new(1.0, 2.0, 0.3),
        covariance: Matrix3::identity() * 0.01,
        kind: CandidateKind::Grid,
        tag: 41,
        conclusive: false,
    };
    let mut bad = good;
    bad.a_from_b.x = f64::NAN;
    bad.tag = 42;
    let err = select_consistent(&[good, good, bad], &config).unwrap_err();
    assert!(matches!(
        err,
        AlignmentError::InvalidCandidate { index: 2, tag: 42, kind: CandidateKind::Grid, .. }
    ));
    assert!(err.to_string().starts_with("candidate 2 (Grid, tag 42): a_from_b"), "{err}");

    let mut bad = good;
    bad.covariance[(2, 2)] = -1e-4;
    bad.kind = CandidateKind::Sighting;
    let err = select_consistent(&[bad, good], &config).unwrap_err();
    assert_eq!(err.to_string(), "candidate 0 (Sighting, tag 41): covariance is not positive definite");
}

#[test]
fn fused_covariance_matches_monte_carlo() {
    // Three fixed candidate covariances around a fixed truth; fuse 4000 noisy draws.
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let truth = Pose2::new(3.0, 4.0, 2.5);
    let covs: Vec<_> = (0..3).map(|_| random_pose_cov(&mut rng)).collect();
    let mut analytic = Matrix3::zeros();
    let (mut mean, mut second) = (Vector3::zeros(), Matrix3::zeros());
    let trials = 4000;
    for t in 0..trials {
        let members: Vec<_> = covs
            .iter()
            .map(|c| {
                let l = c.cholesky().unwrap().l();
                let n = Vector3::new(
                    rng.sample(StandardNormal),
                    rng.sample(StandardNormal),
                    rng.sample(StandardNormal),
                );
                RelativePoseCandidate {
                    a_from_b: Pose2::from_vector(&(truth.to_vector() + l * n)),
                    covariance: *c,
                    kind: CandidateKind::Sighting,
                    tag: 0,
                    conclusive: false,
                }
            })
            .collect();
        let f = pcm::fuse(&members, 20).unwrap();
        if t == 0 {
            analytic = f.covariance;
        }
        let e = parameter_difference(&truth, &f.a_from_b);
        mean += e;
        second += e * e.transpose();
    }
    mean /= trials as f64;
    let empirical = second / trials as f64 - mean * mean.transpose();
    for i in 0..3 {
        let rel = (empirical[(i, i)] / analytic[(i, i)] - 1.0).abs();
        // 4000 draws: the sample variance has ~2.2 % relative standard error; 10 % is > 4σ.
        assert!(rel < 0.1, "var[{i}]: empirical {} vs analytic {}", empirical[(i, i)], analytic[(i, i)]);
    }
}

#[test]
fn maximum_clique_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for trial in 0..300 {
        let n = rng.random_range(1..=13);
        let p = [0.2, 0.5, 0.8][trial % 3];
        let mut g = Graph::new(n);
        for i in 0..n {
            for j in i + 1..n {
                if rng.random_bool(p) {
                    g.add_edge(i, j);
                }
            }
        }
        let mut best = 0;
        let mut all_best: Vec<Vec<usize>> = Vec::new();
        for mask in 1u32..(1 << n) {
            let members: Vec<usize> = (0..n).filter(|&v| mask & (1 << v) != 0).collect();
            let is_clique = members.iter().all(|&i| members.iter().all(|&j| i == j || g.adjacent(i, j)));
            if !is_clique {
                continue;
            }
            if members.len() > best {
                best = members.len();
                all_best.clear();
            }
            if members.len() == best {
                all_best.push(members);
            }
        }
        let found = maximum_cliques(&g, 1000);
        assert_eq!(found.size, best, "trial {trial}");
        let mut got = found.cliques.clone();
        got.sort();
        all_best.sort();
        assert_eq!(got, all_best, "trial {trial}: n={n}");
        assert!(!found.truncated);
    }
}

// ---------------------------------------------------------------- Jacobians and covariances

fn wrap3(mut d: SVector<f64, 3>) -> SVector<f64, 3> {
    d[2] = wrap_angle(d[2]);
    d
}

#[test]
fn se2_jacobians_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(10);
    for _ in 0..50 {
        let a = random_pose(&mut rng, 20.0);
        let b = random_pose(&mut rng, 20.0);
        let (ja, jb) = compose_jacobians(&a, &b);
        let na = numerical_jacobian(
            |v| Pose2::from_vector(v).compose(&b).to_vector(),
            &a.to_vector(),
            1e-6,
            wrap3,
        );
        let nb = numerical_jacobian(
            |v| a.compose(&Pose2::from_vector(v)).to_vector(),
            &b.to_vector(),
            1e-6,
            wrap3,
        );
        assert_jacobian_close(&ja, &na, 1e-6, "compose wrt a");
        assert_jacobian_close(&jb, &nb, 1e-6, "compose wrt b");

        let ni =
            numerical_jacobian(|v| Pose2::from_vector(v).inverse().to_vector(), &a.to_vector(), 1e-6, wrap3);
        assert_jacobian_close(&inverse_jacobian(&a), &ni, 1e-6, "inverse");

        let (ba, bb) = between_jacobians(&a, &b);
        let na = numerical_jacobian(
            |v| Pose2::from_vector(v).between(&b).to_vector(),
            &a.to_vector(),
            1e-6,
            wrap3,
        );
        let nb = numerical_jacobian(
            |v| a.between(&Pose2::from_vector(v)).to_vector(),
            &b.to_vector(),
            1e-6,
            wrap3,
        );
        assert_jacobian_close(&ba, &na, 1e-6, "between wrt a");
        assert_jacobian_close(&bb, &nb, 1e-6, "between wrt b");

        let p = Vector2::new(rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0));
        let jp = transform_point_jacobian(&a, &p);
        let np =
            numerical_jacobian(|v| Pose2::from_vector(v).transform_point(&p), &a.to_vector(), 1e-6, |d| d);
        assert_jacobian_close(&jp, &np, 1e-6, "transform_point wrt pose");
    }
}

#[test]
fn composed_covariance_matches_monte_carlo() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (a, b) = (Pose2::new(2.0, -1.0, 0.8), Pose2::new(6.0, 3.0, -0.4));
    let (ca, cb) = (random_pose_cov(&mut rng) * 0.1, random_pose_cov(&mut rng) * 0.1);
    let (c, cc) = compose_with_covariance(&a, &ca, &b, &cb);
    let (la, lb) = (ca.cholesky().unwrap().l(), cb.cholesky().unwrap().l());
    let trials = 20_000;
    let mut second = Matrix3::zeros();
    for _ in 0..trials {
        let mut n = || {
            Vector3::new(rng.sample(StandardNormal), rng.sample(StandardNormal), rng.sample(StandardNormal))
        };
        let sa = Pose2::from_vector(&(a.to_vector() + la * n()));
        let sb = Pose2::from_vector(&(b.to_vector() + lb * n()));
        let e = parameter_difference(&c, &sa.compose(&sb));
        second += e * e.transpose();
    }
    let empirical = second / trials as f64;
    for i in 0..3 {
        let rel = (empirical[(i, i)] / cc[(i, i)] - 1.0).abs();
        // First-order propagation with σ_θ ≲ 1.6°: the nonlinearity is far below the 1 % noise.
        assert!(rel < 0.05, "var[{i}]: empirical {} vs propagated {}", empirical[(i, i)], cc[(i, i)]);
    }
}

/// Four pairs with anisotropic covariances, noise-free so that the fit passes through them.
fn four_pairs(truth: &Pose2, rng: &mut ChaCha8Rng) -> Vec<PointPair> {
    [(0.0, 0.0), (6.0, 1.0), (2.0, 7.0), (-4.0, 3.0)]
        .iter()
        .map(|&(x, y)| {
            let in_b = Vector2::new(x, y);
            PointPair {
                in_a: truth.transform_point(&in_b),
                cov_a: random_cov(rng, 0.05, 0.3),
                in_b,
                cov_b: random_cov(rng, 0.05, 0.3),
            }
        })
        .collect()
}

#[test]
fn procrustes_covariance_matches_the_delta_method() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let truth = Pose2::new(3.0, -2.0, 2.2);
    let pairs = four_pairs(&truth, &mut rng);
    let fit = fit_rigid(&pairs).unwrap();
    assert!(parameter_difference(&truth, &fit.a_from_b).norm() < 1e-9);
    // The estimator as a function of all 16 point coordinates.
    let pack = |pairs: &[PointPair]| {
        let mut v = SVector::<f64, 16>::zeros();
        for (k, p) in pairs.iter().enumerate() {
            v[4 * k] = p.in_a.x;
            v[4 * k + 1] = p.in_a.y;
            v[4 * k + 2] = p.in_b.x;
            v[4 * k + 3] = p.in_b.y;
        }
        v
    };
    let estimate = |v: &SVector<f64, 16>| {
        let moved: Vec<_> = pairs
            .iter()
            .enumerate()
            .map(|(k, p)| PointPair {
                in_a: Vector2::new(v[4 * k], v[4 * k + 1]),
                in_b: Vector2::new(v[4 * k + 2], v[4 * k + 3]),
                ..*p
            })
            .collect();
        fit_rigid(&moved).unwrap().a_from_b.to_vector()
    };
    let j = numerical_jacobian(estimate, &pack(&pairs), 1e-6, wrap3);
    let mut data_cov = nalgebra::SMatrix::<f64, 16, 16>::zeros();
    for (k, p) in pairs.iter().enumerate() {
        data_cov.fixed_view_mut::<2, 2>(4 * k, 4 * k).copy_from(&p.cov_a);
        data_cov.fixed_view_mut::<2, 2>(4 * k + 2, 4 * k + 2).copy_from(&p.cov_b);
    }
    let delta = j * data_cov * j.transpose();
    let rel = (delta - fit.covariance).abs().max() / fit.covariance.abs().max();
    assert!(rel < 1e-5, "delta method\n{delta}\nvs information\n{}", fit.covariance);
}

#[test]
fn procrustes_covariance_matches_monte_carlo() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let truth = Pose2::new(-5.0, 8.0, -1.0);
    let base: Vec<PointPair> = (0..15)
        .map(|_| {
            let in_b = Vector2::new(rng.random_range(-10.0..10.0), rng.random_range(-10.0..10.0));
            PointPair {
                in_a: truth.transform_point(&in_b),
                cov_a: random_cov(&mut rng, 0.05, 0.3),
                in_b,
                cov_b: random_cov(&mut rng, 0.05, 0.3),
            }
        })
        .collect();
    let analytic = fit_rigid(&base).unwrap().covariance;
    let trials = 4000;
    let mut second = Matrix3::zeros();
    for _ in 0..trials {
        let noisy: Vec<_> = base
            .iter()
            .map(|p| PointPair {
                in_a: p.in_a + gauss2(&mut rng, &p.cov_a),
                in_b: p.in_b + gauss2(&mut rng, &p.cov_b),
                ..*p
            })
            .collect();
        let e = parameter_difference(&truth, &fit_rigid(&noisy).unwrap().a_from_b);
        second += e * e.transpose();
    }
    let empirical = second / trials as f64;
    for i in 0..3 {
        let rel = (empirical[(i, i)] / analytic[(i, i)] - 1.0).abs();
        // 4000 draws: 2.2 % standard error of a variance; 10 % leaves room for the nonlinearity.
        assert!(rel < 0.1, "var[{i}]: empirical {} vs analytic {}", empirical[(i, i)], analytic[(i, i)]);
    }
}

#[test]
fn chance_tail_is_exact_for_unequal_probabilities() {
    // Two Bernoullis, 0.2 and 0.5: P(X ≥ 1) = 1 − 0.8·0.5 = 0.6, P(X ≥ 2) = 0.1.
    assert!((poisson_binomial_tail(&[0.2, 0.5], 1) - 0.6).abs() < 1e-15);
    assert!((poisson_binomial_tail(&[0.2, 0.5], 2) - 0.1).abs() < 1e-15);
}
