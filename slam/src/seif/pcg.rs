//! Preconditioned conjugate gradients on the block-sparse information matrix, for `C`
//! right-hand sides at once (independent CG recurrences sharing one traversal of `Ω` per
//! iteration).
//!
//! Used for the exact mean `μ = Ω⁻¹ξ` and for marginal covariances (columns of `Ω⁻¹`).
//! Algorithm: Saad, *Iterative Methods for Sparse Linear Systems* (2nd ed.), Alg. 9.1 (PCG),
//! with the block-Jacobi preconditioner `M = blockdiag(Ω_xx, Ω_11, …, Ω_NN)`.
//! Cost: O(nnz(Ω)·C) per iteration; iterations grow with `√cond(M⁻¹Ω)`.

use super::info::{BlockVec, InformationForm};
use crate::error::SlamError;
use nalgebra::{Matrix2, Matrix3};

/// Outcome of a solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SolveStats {
    /// Iterations run.
    pub iterations: usize,
    /// Largest final relative residual `‖r‖_{M⁻¹} / ‖b‖_{M⁻¹}` over the columns.
    pub relative_residual: f64,
}

/// The block-Jacobi preconditioner: inverses of the diagonal blocks.
struct BlockJacobi {
    robot: Matrix3<f64>,
    landmarks: Vec<Matrix2<f64>>,
}

impl BlockJacobi {
    fn new(info: &InformationForm) -> Result<Self, SlamError> {
        let robot = info
            .robot_omega
            .cholesky()
            .ok_or(SlamError::NotPositiveDefinite("SEIF robot information block"))?
            .inverse();
        let landmarks = info
            .landmarks
            .iter()
            .map(|lm| {
                lm.omega
                    .cholesky()
                    .map(|c| c.inverse())
                    .ok_or(SlamError::NotPositiveDefinite("SEIF landmark information block"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self { robot, landmarks })
    }

    fn apply<const C: usize>(&self, r: &BlockVec<C>, z: &mut BlockVec<C>) {
        z.robot = self.robot * r.robot;
        for ((zj, rj), inv) in z.landmarks.iter_mut().zip(&r.landmarks).zip(&self.landmarks) {
            *zj = inv * rj;
        }
    }
}

/// Solves `Ω X = B` by PCG, starting from `x0` (warm start), until every column reaches
/// `‖r‖_{M⁻¹} ≤ rel_tol·‖b‖_{M⁻¹}` for the *true* residual `r = B − ΩX` or
/// `max_iterations` pass in total. The recursively updated CG residual drifts from the true one
/// in floating point, so the solver restarts from the current iterate (at most a few times)
/// when the true residual has not reached the tolerance. Errors only when a diagonal block is
/// not positive definite or the iterate is not finite.
pub(crate) fn solve<const C: usize>(
    info: &InformationForm,
    b: &BlockVec<C>,
    x0: BlockVec<C>,
    rel_tol: f64,
    max_iterations: usize,
) -> Result<(BlockVec<C>, SolveStats), SlamError> {
    const MAX_RESTARTS: usize = 4;
    let n = info.landmarks.len();
    let precond = BlockJacobi::new(info)?;
    let mut bz = BlockVec::<C>::zeros(n);
    precond.apply(b, &mut bz);
    let b_norm2 = b.col_dot(&bz);
    let relative = |rz: &[f64; C], c: usize| {
        if b_norm2[c] > 0.0 { (rz[c].max(0.0) / b_norm2[c]).sqrt() } else { rz[c].max(0.0).sqrt() }
    };
    let mut x = x0;
    let mut iterations = 0;
    let mut relative_residual = f64::INFINITY;
    for pass in 0..=MAX_RESTARTS + 1 {
        // True residual r = b − Ωx and its preconditioned norm.
        let mut r = BlockVec::<C>::zeros(n);
        info.mul(&x, &mut r);
        r.scale_and_add(&[-1.0; C], b);
        let mut z = BlockVec::<C>::zeros(n);
        precond.apply(&r, &mut z);
        let mut rz = r.col_dot(&z);
        let true_relative = (0..C).map(|c| relative(&rz, c)).fold(0.0, f64::max);
        if true_relative <= rel_tol
            || iterations >= max_iterations
            || true_relative >= relative_residual
            || pass > MAX_RESTARTS
        {
            relative_residual = relative_residual.min(true_relative);
            break;
        }
        relative_residual = true_relative;
        let mut p = z.clone();
        let mut q = BlockVec::<C>::zeros(n);
        let mut done = [false; C];
        loop {
            for c in 0..C {
                done[c] = done[c] || relative(&rz, c) <= rel_tol || rz[c] <= 0.0;
            }
            if done.iter().all(|&d| d) || iterations >= max_iterations {
                break;
            }
            info.mul(&p, &mut q);
            let pq = p.col_dot(&q);
            let mut alpha = [0.0; C];
            for c in 0..C {
                if !done[c] {
                    if pq[c] > 0.0 {
                        alpha[c] = rz[c] / pq[c];
                    } else {
                        // Breakdown (round-off on a numerically singular system): stop column.
                        done[c] = true;
                    }
                }
            }
            x.add_scaled(&p, &alpha);
            r.add_scaled(&q, &alpha.map(|a| -a));
            precond.apply(&r, &mut z);
            let rz_new = r.col_dot(&z);
            let mut beta = [0.0; C];
            for c in 0..C {
                if !done[c] && rz[c] > 0.0 {
                    beta[c] = rz_new[c] / rz[c];
                }
            }
            p.scale_and_add(&beta, &z);
            rz = rz_new;
            iterations += 1;
        }
    }
    if !x.is_finite() {
        return Err(SlamError::NotPositiveDefinite("SEIF information matrix (PCG diverged)"));
    }
    Ok((x, SolveStats { iterations, relative_residual }))
}
