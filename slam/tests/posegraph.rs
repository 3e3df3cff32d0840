//! Pose-graph optimization against independent references.
//!
//! - Jacobians of the between-edge error against central finite differences (`numdiff`), on
//!   random poses.
//! - A collinear graph: every pose on one line, headings along it, measurements along it. The
//!   cost is then exactly linear least squares in the positions along the line (the
//!   perpendicular and heading rows of the Jacobian have zero residual and decouple), so
//!   Gauss–Newton must land on the dense linear least-squares solution, computed here with
//!   nalgebra, in its first step.
//! - A synthetic multi-lap loop with seeded noise: optimization must pull the odometry-chained
//!   trajectory towards the ground truth, and the optimum's χ² must be consistent with its
//!   degrees of freedom (a wrong Jacobian or information weighting would not be).
//! - The bundled Intel excerpt: Gauss–Newton and Levenberg–Marquardt agree on the optimum.
//! - g2o: exact round trips on random graphs; errors name the line.

use fleetmap_slam::numdiff::{assert_jacobian_close, numerical_jacobian};
use fleetmap_slam::posegraph::{
    BetweenEdge, PoseGraph, SolverConfig, Termination, between_error, linearize_between, optimize, parse_g2o,
    pose_graph_from_g2o, read_g2o, to_g2o_string,
};
use fleetmap_slam::{Pose2, wrap_angle};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};
use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::PI;

const INTEL_FIRST400: &str = include_str!("data/posegraph/intel_first400.g2o");

fn wrap_theta(mut d: Vector3<f64>) -> Vector3<f64> {
    d[2] = wrap_angle(d[2]);
    d
}

fn pose_strategy() -> impl Strategy<Value = Pose2> {
    (-50.0..50.0f64, -50.0..50.0f64, -PI..PI).prop_map(|(x, y, theta)| Pose2 { x, y, theta })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    #[test]
    fn between_jacobians_match_finite_differences(
        xi in pose_strategy(), xj in pose_strategy(), z in pose_strategy()
    ) {
        let lin = linearize_between(&xi, &xj, &z);
        prop_assert!(wrap_theta(lin.error - between_error(&xi, &xj, &z)).abs().max() < 1e-9);
        let numeric_i = numerical_jacobian(
            |v: &Vector3<f64>| between_error(&Pose2::from_vector(v), &xj, &z), &xi.to_vector(), 1e-6, wrap_theta);
        let numeric_j = numerical_jacobian(
            |v: &Vector3<f64>| between_error(&xi, &Pose2::from_vector(v), &z), &xj.to_vector(), 1e-6, wrap_theta);
        // Translations up to 100 m: finite-difference rounding is ~1e-10 · 100 / 1e-6.
        assert_jacobian_close(&lin.d_error_d_i, &numeric_i, 1e-5, "A_ij");
        assert_jacobian_close(&lin.d_error_d_j, &numeric_j, 1e-5, "B_ij");
    }
}

/// `(from, to, measured distance along the line)` for a chain plus skip edges.
fn collinear_edges(n: usize, rng: &mut ChaCha8Rng, truth: &[f64]) -> Vec<(usize, usize, f64)> {
    let noise = Normal::new(0.0, 0.1).unwrap();
    let mut edges = Vec::new();
    for i in 0..n - 1 {
        edges.push((i, i + 1, truth[i + 1] - truth[i] + noise.sample(rng)));
    }
    for i in (0..n - 3).step_by(2) {
        // Backwards edges too: j before i.
        let (a, b) = if i % 4 == 0 { (i, i + 3) } else { (i + 3, i) };
        edges.push((a, b, truth[b] - truth[a] + noise.sample(rng)));
    }
    edges
}

#[test]
fn collinear_graph_gauss_newton_lands_on_linear_least_squares_in_one_step() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let n = 12;
    let heading = 0.6f64; // the line's direction [rad]
    let (s, c) = heading.sin_cos();
    let truth: Vec<f64> = (0..n).map(|k| 1.5 * k as f64).collect();
    let edges = collinear_edges(n, &mut rng, &truth);
    let weights = [50.0, 80.0, 20.0];
    let mut graph = PoseGraph::new();
    let start_noise = Normal::new(0.0, 0.5).unwrap();
    for (k, along) in truth.iter().enumerate() {
        // Start off the optimum but on the line.
        let a = if k == 0 { 0.0 } else { along + start_noise.sample(&mut rng) };
        graph.add_vertex(k as u64, Pose2::new(a * c, a * s, heading)).unwrap();
    }
    for (k, &(i, j, d)) in edges.iter().enumerate() {
        let w = weights[k % 3];
        let information = Matrix3::from_diagonal(&Vector3::new(w, 3.0 * w, 10.0 * w));
        let edge =
            BetweenEdge { from: i as u64, to: j as u64, from_from_to: Pose2::new(d, 0.0, 0.0), information };
        graph.add_edge(edge).unwrap();
    }

    // Dense weighted linear least squares in the positions along the line, vertex 0 at 0:
    // minimize Σ w (a_j − a_i − d)², normal equations (Aᵀ W A) a = Aᵀ W d.
    let mut design = DMatrix::<f64>::zeros(edges.len(), n - 1);
    let mut rhs = DVector::<f64>::zeros(edges.len());
    let mut w = DMatrix::<f64>::zeros(edges.len(), edges.len());
    for (k, &(i, j, d)) in edges.iter().enumerate() {
        if j > 0 {
            design[(k, j - 1)] += 1.0;
        }
        if i > 0 {
            design[(k, i - 1)] -= 1.0;
        }
        rhs[k] = d;
        w[(k, k)] = weights[k % 3];
    }
    let normal = design.transpose() * &w * &design;
    let along = normal.cholesky().unwrap().solve(&(design.transpose() * &w * &rhs));
    let residual = &design * &along - &rhs;
    let linear_chi2 = residual.dot(&(&w * &residual));

    let report = optimize(&mut graph, &SolverConfig::gauss_newton()).unwrap();
    let first = report.iterations[0].chi2;
    assert!(
        (first - linear_chi2).abs() <= 1e-9 * linear_chi2,
        "first GN step χ² {first} vs linear least squares {linear_chi2}"
    );
    assert!(report.iterations.len() <= 2, "{report:?}");
    assert!((report.final_chi2 - linear_chi2).abs() <= 1e-9 * linear_chi2);
    for k in 1..n {
        let pose = graph.pose(k as u64).unwrap();
        let expected = along[k - 1];
        assert!((pose.x - expected * c).abs() < 1e-9 && (pose.y - expected * s).abs() < 1e-9, "vertex {k}");
        assert!((pose.theta - heading).abs() < 1e-12, "vertex {k} heading moved");
    }
}

/// A robot driving `laps` times around a 10 × 6 m rectangle in 1 m steps (turning 90° at the
/// corners), odometry between consecutive poses, a loop closure between the same place on
/// consecutive laps; all measurements with seeded Gaussian noise matching their information.
struct LoopScenario {
    graph: PoseGraph,
    truth: Vec<Pose2>,
    free_dof: usize,
}

fn loop_scenario(seed: u64, laps: usize) -> LoopScenario {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let sigma = Vector3::new(0.05, 0.05, 0.02);
    let information = Matrix3::from_diagonal(&sigma.map(|s| 1.0 / (s * s)));
    let mut truth = vec![Pose2::identity()];
    let per_lap = 2 * (10 + 6);
    for k in 0..laps * per_lap {
        let along = k % per_lap;
        let corner = along == 9 || along == 15 || along == 25 || along == 31;
        let step = Pose2::new(1.0, 0.0, if corner { PI / 2.0 } else { 0.0 });
        // Corner steps move 1 m then turn; the next side then starts along the new heading.
        truth.push(truth.last().unwrap().compose(&step));
    }
    let noisy = |z: Pose2, rng: &mut ChaCha8Rng| {
        let n: Vec<f64> = sigma.iter().map(|&s| Normal::new(0.0, s).unwrap().sample(rng)).collect();
        Pose2::new(z.x + n[0], z.y + n[1], z.theta + n[2])
    };
    let mut edges = Vec::new();
    for i in 0..truth.len() - 1 {
        edges.push(BetweenEdge {
            from: i as u64,
            to: i as u64 + 1,
            from_from_to: noisy(truth[i].between(&truth[i + 1]), &mut rng),
            information,
        });
    }
    for i in 0..truth.len() - per_lap {
        if i % 3 == 0 {
            let j = i + per_lap;
            edges.push(BetweenEdge {
                from: j as u64,
                to: i as u64,
                from_from_to: noisy(truth[j].between(&truth[i]), &mut rng),
                information,
            });
        }
    }
    let text: String = edges
        .iter()
        .map(|e| {
            let z = e.from_from_to;
            format!(
                "EDGE_SE2 {} {} {:?} {:?} {:?} {:?} 0 0 {:?} 0 {:?}\n",
                e.from,
                e.to,
                z.x,
                z.y,
                z.theta,
                information[(0, 0)],
                information[(1, 1)],
                information[(2, 2)]
            )
        })
        .collect();
    // Going through the g2o reader also exercises the odometry-chain initialization.
    let graph = pose_graph_from_g2o(&text).unwrap();
    let free_dof = 3 * graph.edges().len() - 3 * (graph.vertices().len() - 1);
    LoopScenario { graph, truth, free_dof }
}

fn position_rmse(graph: &PoseGraph, truth: &[Pose2]) -> f64 {
    let sum: f64 = truth
        .iter()
        .enumerate()
        .map(|(k, t)| (graph.pose(k as u64).unwrap().translation() - t.translation()).norm_squared())
        .sum();
    (sum / truth.len() as f64).sqrt()
}

#[test]
fn loop_closures_pull_the_trajectory_to_the_ground_truth() {
    for (seed, config) in [(1, SolverConfig::gauss_newton()), (2, SolverConfig::levenberg_marquardt())] {
        let LoopScenario { mut graph, truth, free_dof } = loop_scenario(seed, 4);
        let before = position_rmse(&graph, &truth);
        let report = optimize(&mut graph, &config).unwrap();
        let after = position_rmse(&graph, &truth);
        assert!(after < 0.3 * before, "seed {seed}: RMSE {before:.3} -> {after:.3} m");
        assert!(after < 0.3, "seed {seed}: RMSE after {after:.3} m");
        assert!(matches!(report.termination, Termination::RelativeDecrease | Termination::SmallStep));
        // At the optimum χ² ~ χ²(m − n) with m residuals and n free parameters; a wrong
        // Jacobian or a mis-weighted information would leave it far off. 5σ bounds.
        let dof = free_dof as f64;
        let band = 5.0 * (2.0 * dof).sqrt();
        assert!(
            (report.final_chi2 - dof).abs() < band,
            "seed {seed}: χ² {} vs dof {dof} ± {band}",
            report.final_chi2
        );
        assert!(report.final_chi2 <= report.initial_chi2);
    }
}

#[test]
fn intel_excerpt_gauss_newton_and_levenberg_marquardt_agree() {
    let graph = pose_graph_from_g2o(INTEL_FIRST400).unwrap();
    assert_eq!((graph.vertices().len(), graph.edges().len()), (400, 513));
    let mut gn = graph.clone();
    let mut lm = graph.clone();
    let gn_report = optimize(&mut gn, &SolverConfig::gauss_newton()).unwrap();
    let lm_report = optimize(&mut lm, &SolverConfig::levenberg_marquardt()).unwrap();
    assert!(gn_report.final_chi2 < 0.1 * gn_report.initial_chi2, "{gn_report:?}");
    let relative = (gn_report.final_chi2 - lm_report.final_chi2).abs() / gn_report.final_chi2;
    assert!(relative < 1e-8, "GN {} vs LM {}", gn_report.final_chi2, lm_report.final_chi2);
    assert_ne!(gn_report.termination, Termination::MaxIterations);
    assert_ne!(lm_report.termination, Termination::MaxIterations);
    // Costs never go up under LM.
    let mut previous = lm_report.initial_chi2;
    for it in &lm_report.iterations {
        assert!(it.chi2 <= previous);
        previous = it.chi2;
    }
    assert!((gn.chi2() - gn_report.final_chi2).abs() <= 1e-9 * gn_report.final_chi2);
}

#[test]
fn fixture_reads_the_same_from_str_and_bufread() {
    let from_str = parse_g2o(INTEL_FIRST400).unwrap();
    let from_reader = read_g2o(std::io::BufReader::new(INTEL_FIRST400.as_bytes())).unwrap();
    assert_eq!(from_str, from_reader);
}

#[test]
fn fixture_parse_errors_name_the_line() {
    let mut lines: Vec<String> = INTEL_FIRST400.lines().map(str::to_owned).collect();
    lines[456] = lines[456].replacen("EDGE_SE2", "EDGE_SE3:QUAT", 1);
    let err = parse_g2o(&lines.join("\n")).unwrap_err().to_string();
    assert!(err.starts_with("line 457: unknown tag `EDGE_SE3:QUAT`"), "{err}");

    let mut lines: Vec<String> = INTEL_FIRST400.lines().map(str::to_owned).collect();
    let mut tokens: Vec<&str> = lines[600].split_whitespace().collect();
    tokens[4] = "1.2.3";
    lines[600] = tokens.join(" ");
    let err = parse_g2o(&lines.join("\n")).unwrap_err().to_string();
    assert_eq!(err, "line 601: dy = `1.2.3` is not a finite number");
}

/// A random symmetric positive semidefinite information `L Lᵀ`, mirrored from its upper
/// triangle so that it is exactly symmetric (the file stores only that triangle).
fn information_strategy() -> impl Strategy<Value = Matrix3<f64>> {
    prop::array::uniform6(-30.0..30.0f64).prop_map(|v| {
        let l = Matrix3::new(
            v[0].abs() + 0.1,
            0.0,
            0.0,
            v[1],
            v[2].abs() + 0.1,
            0.0,
            v[3],
            v[4],
            v[5].abs() + 0.1,
        );
        let m = l * l.transpose();
        Matrix3::from_fn(|r, c| if r <= c { m[(r, c)] } else { m[(c, r)] })
    })
}

fn graph_strategy() -> impl Strategy<Value = PoseGraph> {
    (2usize..25)
        .prop_flat_map(|n| {
            (
                prop::collection::vec((pose_strategy(), any::<bool>()), n),
                prop::collection::vec((0..n, 1..n, pose_strategy(), information_strategy()), 0..40),
            )
        })
        .prop_map(|(vertices, edges)| {
            let n = vertices.len();
            let mut graph = PoseGraph::new();
            for (k, (pose, fixed)) in vertices.iter().enumerate() {
                // Sparse ids, as in real files.
                graph.add_vertex(3 * k as u64 + 1, *pose).unwrap();
                graph.set_fixed(3 * k as u64 + 1, *fixed).unwrap();
            }
            for (i, offset, z, information) in edges {
                let j = (i + offset) % n;
                let edge = BetweenEdge {
                    from: 3 * i as u64 + 1,
                    to: 3 * j as u64 + 1,
                    from_from_to: z,
                    information,
                };
                graph.add_edge(edge).unwrap();
            }
            graph
        })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn g2o_round_trip_is_exact(graph in graph_strategy()) {
        let text = to_g2o_string(&graph);
        let parsed = pose_graph_from_g2o(&text).unwrap();
        prop_assert_eq!(&parsed, &graph);
        prop_assert_eq!(to_g2o_string(&parsed), text);
    }
}
