//! Sparse Gauss–Newton and Levenberg–Marquardt for SE(2) pose graphs.
//!
//! Each iteration linearizes every edge, `e_ij(x ⊞ Δ) ≈ e_ij + A_ij Δ_i + B_ij Δ_j`, and
//! accumulates the normal equations `H Δ = −b` block by block (Grisetti et al., "A tutorial
//! on graph-based SLAM", IEEE ITS Mag. 2010, eqs. (20)–(26)):
//!
//! ```text
//! H_ii += A_ijᵀ Ω_ij A_ij   H_ij += A_ijᵀ Ω_ij B_ij   H_jj += B_ijᵀ Ω_ij B_ij
//! b_i  += A_ijᵀ Ω_ij e_ij   b_j  += B_ijᵀ Ω_ij e_ij
//! ```
//!
//! Fixed vertices have no columns, which removes the gauge freedom. `H` has one 3×3 block
//! per vertex and per connected pair, so its pattern is fixed for the whole solve: only its
//! upper triangle is stored (compressed sparse columns), the symbolic Cholesky analysis —
//! an AMD fill-reducing ordering and the supernodal structure, as in CHOLMOD-style solvers
//! used by g2o (Kümmerle et al., "g2o: A general framework for graph optimization", ICRA
//! 2011) — is computed once, and every iteration only refactorizes numerically.
//!
//! - **Gauss–Newton** takes the full step `Δ = −H⁻¹ b` every iteration.
//! - **Levenberg–Marquardt** solves `(H + λI) Δ = −b` and accepts the step when the cost
//!   goes down, adapting `λ` from the gain ratio `ρ` of actual to predicted decrease
//!   (Nielsen's rule: Madsen, Nielsen, Tingleff, "Methods for non-linear least squares
//!   problems", IMM DTU 2004, Alg. 3.16): `λ₀ = τ max diag(H)`; on success
//!   `λ ← λ · max(1/3, 1 − (2ρ − 1)³)`, `ν ← 2`; on failure `λ ← λ ν`, `ν ← 2ν`.
//!
//! The cost throughout is `χ² = Σ e_ijᵀ Ω_ij e_ij` (twice the `F` of Madsen et al.).

use super::between::linearize_between;
use super::{BetweenEdge, PoseGraph, PoseGraphError};
use crate::geometry::{Pose2, wrap_angle};
use faer::Side;
use faer::linalg::solvers::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use nalgebra::{Matrix3, Vector3};

/// Which nonlinear least-squares method to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algorithm {
    /// Full Gauss–Newton steps.
    GaussNewton,
    /// Levenberg–Marquardt with Nielsen's damping update.
    LevenbergMarquardt,
}

/// Stopping rules and method.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverConfig {
    /// The method.
    pub algorithm: Algorithm,
    /// At most this many (accepted) iterations.
    pub max_iterations: usize,
    /// Stop when an iteration lowers χ² by less than this fraction of it.
    pub relative_decrease_tolerance: f64,
    /// Stop when the largest component of a step is below this [m or rad].
    pub step_tolerance: f64,
    /// `τ` in `λ₀ = τ max diag(H)` (Levenberg–Marquardt only).
    pub initial_lambda_factor: f64,
}

impl Default for SolverConfig {
    fn default() -> Self {
        Self {
            algorithm: Algorithm::LevenbergMarquardt,
            max_iterations: 100,
            relative_decrease_tolerance: 1e-10,
            step_tolerance: 1e-12,
            // Small: near a good initial guess LM should behave like Gauss–Newton at once.
            initial_lambda_factor: 1e-5,
        }
    }
}

impl SolverConfig {
    /// The default stopping rules with Gauss–Newton.
    pub fn gauss_newton() -> Self {
        Self { algorithm: Algorithm::GaussNewton, ..Self::default() }
    }

    /// The default stopping rules with Levenberg–Marquardt.
    pub fn levenberg_marquardt() -> Self {
        Self::default()
    }

    fn validate(&self) -> Result<(), PoseGraphError> {
        let positive = |name: &'static str, value: f64| {
            if value.is_finite() && value >= 0.0 {
                Ok(())
            } else {
                Err(PoseGraphError::InvalidParameter {
                    name,
                    reason: format!("{value} must be finite and >= 0"),
                })
            }
        };
        positive("relative_decrease_tolerance", self.relative_decrease_tolerance)?;
        positive("step_tolerance", self.step_tolerance)?;
        positive("initial_lambda_factor", self.initial_lambda_factor)
    }
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Termination {
    /// An iteration lowered χ² by less than `relative_decrease_tolerance` of it.
    RelativeDecrease,
    /// A step was smaller than `step_tolerance`.
    SmallStep,
    /// χ² reached zero: every measurement is met exactly.
    ZeroCost,
    /// `max_iterations` iterations ran.
    MaxIterations,
    /// Levenberg–Marquardt found no step that lowers χ², however damped: the estimate is at a
    /// minimum to within rounding.
    NoDecreasingStep,
    /// Every vertex is fixed: nothing to optimize.
    NothingToOptimize,
}

/// One accepted iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterationReport {
    /// χ² after the iteration's step.
    pub chi2: f64,
    /// The damping the accepted step was solved with (Levenberg–Marquardt only).
    pub lambda: Option<f64>,
    /// The largest component of the step [m or rad].
    pub max_step: f64,
    /// Damped steps tried and rejected before this one (Levenberg–Marquardt only).
    pub rejected_steps: usize,
}

/// The outcome of [`optimize`].
#[derive(Debug, Clone, PartialEq)]
pub struct OptimizationReport {
    /// χ² of the initial estimate.
    pub initial_chi2: f64,
    /// χ² of the returned estimate.
    pub final_chi2: f64,
    /// One entry per accepted iteration.
    pub iterations: Vec<IterationReport>,
    /// Number of sparse Cholesky factorizations (includes rejected LM steps).
    pub factorizations: usize,
    /// Why the solver stopped.
    pub termination: Termination,
}

/// `e_ijᵀ Ω_ij e_ij` of one edge at the given poses.
pub fn edge_chi2(edge: &BetweenEdge, world_from_i: &Pose2, world_from_j: &Pose2) -> f64 {
    let error = linearize_between(world_from_i, world_from_j, &edge.from_from_to).error;
    error.dot(&(edge.information * error))
}

/// Where an edge's blocks live in the free variables and in the stored values of `H`.
#[derive(Debug, Clone, Copy)]
struct EdgeSlots {
    /// Indices of the edge's endpoints into the vertex list.
    from_vertex: usize,
    to_vertex: usize,
    /// Block column of each endpoint, `None` when the vertex is fixed.
    from_var: Option<usize>,
    to_var: Option<usize>,
    /// Position of the off-diagonal block among the off-diagonal blocks of its column.
    off_diagonal_slot: Option<usize>,
}

/// The fixed sparsity pattern of the upper triangle of `H`, in compressed sparse columns.
struct NormalEquationsPattern {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    /// For each block column, the number of off-diagonal blocks stored above the diagonal.
    off_diagonal_count: Vec<usize>,
}

impl NormalEquationsPattern {
    /// The value index of `H[3r + p, 3c + q]` for an off-diagonal block `r < c` stored at
    /// `slot` in column block `c`.
    fn off_diagonal_index(&self, slot: usize, c: usize, p: usize, q: usize) -> usize {
        self.col_ptr[3 * c + q] + 3 * slot + p
    }

    /// The value index of `H[3c + p, 3c + q]`, `p ≤ q`.
    fn diagonal_index(&self, c: usize, p: usize, q: usize) -> usize {
        self.col_ptr[3 * c + q] + 3 * self.off_diagonal_count[c] + p
    }

    fn symbolic(&self) -> SymbolicSparseColMatRef<'_, usize> {
        let n = self.col_ptr.len() - 1;
        SymbolicSparseColMatRef::new_checked(n, n, &self.col_ptr, None, &self.row_idx)
    }
}

/// The linear system of one iteration.
struct Linearization {
    /// Stored upper-triangle values of `H`.
    hessian: Vec<f64>,
    /// `b = Σ Jᵀ Ω e`.
    gradient: Vec<f64>,
    chi2: f64,
}

struct Problem {
    /// Current estimates, indexed like `graph.vertices()` in id order.
    poses: Vec<Pose2>,
    /// Free vertex of each block column.
    vertex_of_var: Vec<usize>,
    edges: Vec<(BetweenEdge, EdgeSlots)>,
    pattern: NormalEquationsPattern,
}

impl Problem {
    fn new(graph: &PoseGraph) -> Self {
        let gauge = graph.gauge_vertices();
        let ids: Vec<_> = graph.vertices().keys().copied().collect();
        let poses = graph.vertices().values().map(|v| v.world_from_robot).collect();
        let mut var_of_vertex = vec![None; ids.len()];
        let mut vertex_of_var = Vec::new();
        for (index, id) in ids.iter().enumerate() {
            if gauge.binary_search(id).is_err() {
                var_of_vertex[index] = Some(vertex_of_var.len());
                vertex_of_var.push(index);
            }
        }
        let vertex_index = |id| ids.binary_search(&id).expect("edges reference existing vertices");
        // Block rows above the diagonal in each block column.
        let mut rows_above: Vec<Vec<usize>> = vec![Vec::new(); vertex_of_var.len()];
        let mut edges: Vec<(BetweenEdge, EdgeSlots)> = graph
            .edges()
            .iter()
            .map(|edge| {
                let from_vertex = vertex_index(edge.from);
                let to_vertex = vertex_index(edge.to);
                let slots = EdgeSlots {
                    from_vertex,
                    to_vertex,
                    from_var: var_of_vertex[from_vertex],
                    to_var: var_of_vertex[to_vertex],
                    off_diagonal_slot: None,
                };
                if let (Some(a), Some(b)) = (slots.from_var, slots.to_var) {
                    rows_above[a.max(b)].push(a.min(b));
                }
                (*edge, slots)
            })
            .collect();
        for rows in &mut rows_above {
            rows.sort_unstable();
            rows.dedup();
        }
        for (_, slots) in &mut edges {
            if let (Some(a), Some(b)) = (slots.from_var, slots.to_var) {
                slots.off_diagonal_slot = rows_above[a.max(b)].binary_search(&a.min(b)).ok();
            }
        }
        let mut col_ptr = vec![0];
        let mut row_idx = Vec::new();
        for (c, rows) in rows_above.iter().enumerate() {
            for q in 0..3 {
                for &r in rows {
                    row_idx.extend([3 * r, 3 * r + 1, 3 * r + 2]);
                }
                row_idx.extend((0..=q).map(|p| 3 * c + p));
                col_ptr.push(row_idx.len());
            }
        }
        let off_diagonal_count = rows_above.iter().map(Vec::len).collect();
        Self {
            poses,
            vertex_of_var,
            edges,
            pattern: NormalEquationsPattern { col_ptr, row_idx, off_diagonal_count },
        }
    }

    fn chi2_at(&self, poses: &[Pose2]) -> f64 {
        self.edges
            .iter()
            .map(|(edge, slots)| edge_chi2(edge, &poses[slots.from_vertex], &poses[slots.to_vertex]))
            .sum()
    }

    fn linearize(&self) -> Linearization {
        let pattern = &self.pattern;
        let mut hessian = vec![0.0; pattern.row_idx.len()];
        let mut gradient = vec![0.0; 3 * self.vertex_of_var.len()];
        let mut chi2 = 0.0;
        let add_diagonal = |hessian: &mut [f64], c: usize, block: &Matrix3<f64>| {
            for q in 0..3 {
                for p in 0..=q {
                    hessian[pattern.diagonal_index(c, p, q)] += block[(p, q)];
                }
            }
        };
        for (edge, slots) in &self.edges {
            let lin = linearize_between(
                &self.poses[slots.from_vertex],
                &self.poses[slots.to_vertex],
                &edge.from_from_to,
            );
            let weighted_error = edge.information * lin.error;
            chi2 += lin.error.dot(&weighted_error);
            let omega_a = edge.information * lin.d_error_d_i;
            let omega_b = edge.information * lin.d_error_d_j;
            let mut add_gradient = |var: usize, jacobian: &Matrix3<f64>| {
                let g: Vector3<f64> = jacobian.transpose() * weighted_error;
                for k in 0..3 {
                    gradient[3 * var + k] += g[k];
                }
            };
            if let Some(a) = slots.from_var {
                add_gradient(a, &lin.d_error_d_i);
                add_diagonal(&mut hessian, a, &(lin.d_error_d_i.transpose() * omega_a));
            }
            if let Some(b) = slots.to_var {
                add_gradient(b, &lin.d_error_d_j);
                add_diagonal(&mut hessian, b, &(lin.d_error_d_j.transpose() * omega_b));
            }
            if let (Some(a), Some(b), Some(slot)) = (slots.from_var, slots.to_var, slots.off_diagonal_slot) {
                // Store H_rc with r < c: A_ijᵀ Ω B_ij if i comes first, else its transpose.
                let (r, c, block) = if a < b {
                    (a, b, lin.d_error_d_i.transpose() * omega_b)
                } else {
                    (b, a, lin.d_error_d_j.transpose() * omega_a)
                };
                debug_assert!(r < c);
                for q in 0..3 {
                    for p in 0..3 {
                        hessian[pattern.off_diagonal_index(slot, c, p, q)] += block[(p, q)];
                    }
                }
            }
        }
        Linearization { hessian, gradient, chi2 }
    }

    /// `x ⊞ Δ`: additive on (x, y, θ), θ wrapped.
    fn apply_step(&self, step: &[f64]) -> Vec<Pose2> {
        let mut poses = self.poses.clone();
        for (var, &vertex) in self.vertex_of_var.iter().enumerate() {
            let pose = &mut poses[vertex];
            *pose = Pose2 {
                x: pose.x + step[3 * var],
                y: pose.y + step[3 * var + 1],
                theta: wrap_angle(pose.theta + step[3 * var + 2]),
            };
        }
        poses
    }
}

/// Solves `(H + λI) Δ = −b` with the precomputed symbolic factorization.
fn solve_normal_equations(
    pattern: &NormalEquationsPattern,
    symbolic: &SymbolicLlt<usize>,
    linearization: &Linearization,
    lambda: f64,
    iteration: usize,
) -> Result<Vec<f64>, PoseGraphError> {
    let mut damped;
    let values = if lambda > 0.0 {
        damped = linearization.hessian.clone();
        // The diagonal entry is the last stored entry of every column (upper triangle).
        for &end in &pattern.col_ptr[1..] {
            damped[end - 1] += lambda;
        }
        &damped
    } else {
        &linearization.hessian
    };
    let matrix = SparseColMatRef::new(pattern.symbolic(), values);
    let llt = Llt::try_new_with_symbolic(symbolic.clone(), matrix, Side::Upper)
        .map_err(|e| PoseGraphError::SingularSystem { iteration, reason: e.to_string() })?;
    let mut step: Vec<f64> = linearization.gradient.iter().map(|g| -g).collect();
    llt.solve_in_place(faer::ColMut::from_slice_mut(&mut step));
    if step.iter().any(|v| !v.is_finite()) {
        return Err(PoseGraphError::SingularSystem { iteration, reason: "non-finite step".into() });
    }
    Ok(step)
}

fn max_abs(values: &[f64]) -> f64 {
    values.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// Optimizes the free vertices of `graph` in place.
///
/// On `Err` the graph is left exactly as it was. Errors: an invalid `config`, or
/// [`PoseGraphError::SingularSystem`] when Gauss–Newton meets normal equations that are not
/// positive definite (a free vertex or subgraph that no edge ties to the fixed vertices).
pub fn optimize(graph: &mut PoseGraph, config: &SolverConfig) -> Result<OptimizationReport, PoseGraphError> {
    config.validate()?;
    let mut problem = Problem::new(graph);
    let initial_chi2 = problem.chi2_at(&problem.poses);
    let mut report = OptimizationReport {
        initial_chi2,
        final_chi2: initial_chi2,
        iterations: Vec::new(),
        factorizations: 0,
        termination: Termination::MaxIterations,
    };
    if problem.vertex_of_var.is_empty() {
        report.termination = Termination::NothingToOptimize;
        return Ok(report);
    }
    if initial_chi2 == 0.0 {
        report.termination = Termination::ZeroCost;
        return Ok(report);
    }
    let symbolic = SymbolicLlt::try_new(problem.pattern.symbolic(), Side::Upper)
        .map_err(|e| PoseGraphError::SingularSystem { iteration: 0, reason: e.to_string() })?;
    let mut lambda = None;
    let mut nu = 2.0;
    let mut termination = Termination::MaxIterations;
    'outer: for iteration in 0..config.max_iterations {
        let linearization = problem.linearize();
        let chi2 = linearization.chi2;
        let (step, new_poses, new_chi2, used_lambda, rejected_steps) = match config.algorithm {
            Algorithm::GaussNewton => {
                let step =
                    solve_normal_equations(&problem.pattern, &symbolic, &linearization, 0.0, iteration)?;
                report.factorizations += 1;
                let new_poses = problem.apply_step(&step);
                let new_chi2 = problem.chi2_at(&new_poses);
                (step, new_poses, new_chi2, None, 0)
            }
            Algorithm::LevenbergMarquardt => {
                let mut current = *lambda.get_or_insert_with(|| {
                    let max_diagonal = problem.pattern.col_ptr[1..]
                        .iter()
                        .map(|&end| linearization.hessian[end - 1])
                        .fold(0.0, f64::max);
                    config.initial_lambda_factor * max_diagonal
                });
                let mut rejected = 0;
                loop {
                    // A damping this large relative to H makes the step a vanishing
                    // gradient step: no decrease exists beyond rounding.
                    if !current.is_finite() || current > 1e30 {
                        termination = Termination::NoDecreasingStep;
                        break 'outer;
                    }
                    report.factorizations += 1;
                    let attempt = solve_normal_equations(
                        &problem.pattern,
                        &symbolic,
                        &linearization,
                        current,
                        iteration,
                    );
                    let step = match attempt {
                        Ok(step) => step,
                        Err(_) => {
                            // H + λI not positive definite (H is only semidefinite): damp more.
                            current = current.max(f64::MIN_POSITIVE) * nu;
                            nu *= 2.0;
                            rejected += 1;
                            continue;
                        }
                    };
                    let new_poses = problem.apply_step(&step);
                    let new_chi2 = problem.chi2_at(&new_poses);
                    // Predicted decrease of χ² by the damped model: Δᵀ(λΔ − b).
                    let predicted: f64 =
                        step.iter().zip(&linearization.gradient).map(|(d, g)| d * (current * d - g)).sum();
                    let rho = (chi2 - new_chi2) / predicted;
                    if new_chi2 < chi2 && rho > 0.0 {
                        lambda = Some(current * (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3)));
                        nu = 2.0;
                        break (step, new_poses, new_chi2, Some(current), rejected);
                    }
                    current *= nu;
                    nu *= 2.0;
                    rejected += 1;
                }
            }
        };
        let max_step = max_abs(&step);
        problem.poses = new_poses;
        report.final_chi2 = new_chi2;
        report.iterations.push(IterationReport {
            chi2: new_chi2,
            lambda: used_lambda,
            max_step,
            rejected_steps,
        });
        if new_chi2 == 0.0 {
            termination = Termination::ZeroCost;
            break;
        }
        if ((chi2 - new_chi2) / chi2).abs() < config.relative_decrease_tolerance {
            termination = Termination::RelativeDecrease;
            break;
        }
        if max_step < config.step_tolerance {
            termination = Termination::SmallStep;
            break;
        }
    }
    report.termination = termination;
    let ids: Vec<_> = graph.vertices().keys().copied().collect();
    for (id, pose) in ids.into_iter().zip(problem.poses) {
        graph.set_pose(id, pose)?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    /// A small loop with every vertex free except the gauge, to compare the sparse `H` with a
    /// dense one built from the same Jacobians.
    fn square_loop() -> PoseGraph {
        let mut graph = PoseGraph::new();
        let truth = [
            Pose2::new(0.0, 0.0, 0.0),
            Pose2::new(1.0, 0.1, 1.5),
            Pose2::new(1.1, 1.0, 3.0),
            Pose2::new(0.0, 1.2, -1.7),
        ];
        for (id, pose) in truth.iter().enumerate() {
            graph.add_vertex(id as u64, *pose).unwrap();
        }
        let information = Matrix3::new(20.0, 2.0, 1.0, 2.0, 30.0, -1.0, 1.0, -1.0, 50.0);
        for (i, j, z) in [
            (0, 1, Pose2::new(1.0, 0.0, 1.6)),
            (1, 2, Pose2::new(1.0, 0.0, 1.5)),
            (2, 3, Pose2::new(1.0, 0.0, 1.6)),
            (3, 0, Pose2::new(1.0, 0.0, 1.5)),
            (2, 0, Pose2::new(1.4, 0.2, 3.0)),
        ] {
            graph.add_edge(BetweenEdge { from: i, to: j, from_from_to: z, information }).unwrap();
        }
        graph
    }

    #[test]
    fn sparse_normal_equations_match_dense_assembly() {
        let graph = square_loop();
        let problem = Problem::new(&graph);
        let lin = problem.linearize();
        let n = 3 * problem.vertex_of_var.len();
        // Dense J (rows: 3 per edge) and Ω, then H = Jᵀ Ω J, b = Jᵀ Ω e.
        let m = 3 * graph.edges().len();
        let mut jacobian = DMatrix::zeros(m, n);
        let mut omega = DMatrix::zeros(m, m);
        let mut error = nalgebra::DVector::zeros(m);
        for (k, (edge, slots)) in problem.edges.iter().enumerate() {
            let l = linearize_between(
                &problem.poses[slots.from_vertex],
                &problem.poses[slots.to_vertex],
                &edge.from_from_to,
            );
            error.rows_mut(3 * k, 3).copy_from(&l.error);
            omega.view_mut((3 * k, 3 * k), (3, 3)).copy_from(&edge.information);
            if let Some(a) = slots.from_var {
                jacobian.view_mut((3 * k, 3 * a), (3, 3)).copy_from(&l.d_error_d_i);
            }
            if let Some(b) = slots.to_var {
                jacobian.view_mut((3 * k, 3 * b), (3, 3)).copy_from(&l.d_error_d_j);
            }
        }
        let dense_h = jacobian.transpose() * &omega * &jacobian;
        let dense_b = jacobian.transpose() * &omega * &error;
        let mut sparse_h = DMatrix::zeros(n, n);
        for col in 0..n {
            for k in problem.pattern.col_ptr[col]..problem.pattern.col_ptr[col + 1] {
                let row = problem.pattern.row_idx[k];
                sparse_h[(row, col)] = lin.hessian[k];
                sparse_h[(col, row)] = lin.hessian[k];
            }
        }
        assert!((&sparse_h - &dense_h).abs().max() < 1e-9, "H differs:\n{sparse_h}\n{dense_h}");
        let sparse_b = nalgebra::DVector::from_vec(lin.gradient.clone());
        assert!((sparse_b - &dense_b).abs().max() < 1e-9);
        assert!((lin.chi2 - error.dot(&(&omega * &error))).abs() < 1e-9);
        // And the sparse solve equals the dense one.
        let symbolic = SymbolicLlt::try_new(problem.pattern.symbolic(), Side::Upper).unwrap();
        let step = solve_normal_equations(&problem.pattern, &symbolic, &lin, 0.0, 0).unwrap();
        let dense_step = dense_h.cholesky().unwrap().solve(&(-dense_b));
        let diff = (nalgebra::DVector::from_vec(step) - dense_step).abs().max();
        assert!(diff < 1e-9, "step differs by {diff}");
    }

    #[test]
    fn gauss_newton_and_levenberg_marquardt_reach_the_same_minimum() {
        let mut gn = square_loop();
        let mut lm = square_loop();
        let gn_report = optimize(&mut gn, &SolverConfig::gauss_newton()).unwrap();
        let lm_report = optimize(&mut lm, &SolverConfig::levenberg_marquardt()).unwrap();
        assert!(gn_report.final_chi2 < gn_report.initial_chi2);
        assert!(
            (gn_report.final_chi2 - lm_report.final_chi2).abs() <= 1e-9 * gn_report.final_chi2,
            "{gn_report:?} {lm_report:?}"
        );
        for (id, v) in gn.vertices() {
            let other = lm.pose(*id).unwrap();
            assert!((v.world_from_robot.translation() - other.translation()).norm() < 1e-6);
        }
        // The gauge vertex did not move.
        assert_eq!(gn.pose(0), Some(Pose2::new(0.0, 0.0, 0.0)));
    }

    #[test]
    fn unconstrained_vertex_is_a_singular_system_for_gauss_newton() {
        let mut graph = square_loop();
        graph.add_vertex(99, Pose2::identity()).unwrap();
        let before = graph.clone();
        let err = optimize(&mut graph, &SolverConfig::gauss_newton()).unwrap_err();
        assert!(matches!(err, PoseGraphError::SingularSystem { iteration: 0, .. }), "{err}");
        assert_eq!(graph, before, "a failed solve must leave the graph unchanged");
    }

    #[test]
    fn fixed_everything_is_nothing_to_optimize() {
        let mut graph = square_loop();
        for id in 0..4 {
            graph.set_fixed(id, true).unwrap();
        }
        let report = optimize(&mut graph, &SolverConfig::default()).unwrap();
        assert_eq!(report.termination, Termination::NothingToOptimize);
        assert_eq!(report.final_chi2, report.initial_chi2);
    }

    #[test]
    fn invalid_config_is_rejected() {
        let mut graph = square_loop();
        let config = SolverConfig { step_tolerance: f64::NAN, ..SolverConfig::default() };
        assert!(matches!(optimize(&mut graph, &config), Err(PoseGraphError::InvalidParameter { .. })));
    }
}
