//! Block-tridiagonal symmetric positive definite systems: the normal equations of one robot's
//! trajectory when the map is held fixed (the E-step of [`super::refine`]).
//!
//! With the landmarks fixed, every landmark observation is a unary factor on one pose and the
//! odometry links only consecutive poses, so the information matrix `H` has 3×3 blocks on the
//! diagonal (`D_k`) and next to it (`C_k = H_{k,k+1}`) and nothing else. Block Gaussian
//! elimination in time order (the block Thomas algorithm) factors it in O(N):
//!
//! ```text
//! S_0 = D_0,   S_k = D_k − C_{k−1}ᵀ S_{k−1}⁻¹ C_{k−1}
//! ```
//!
//! and gives both the solution of `H x = b` and the diagonal blocks of `H⁻¹` — the marginal
//! covariance of every pose — by the backward recursion
//!
//! ```text
//! Σ_N = S_N⁻¹,   Σ_k = S_k⁻¹ + S_k⁻¹ C_k Σ_{k+1} C_kᵀ S_k⁻¹
//! ```
//!
//! which is the Rauch–Tung–Striebel smoother written in information form: the forward pass is
//! the filter (`S_k` is the information of pose k given everything up to k), the backward
//! pass brings in the future. That is the E-step's "localization" of the IJCAI-01 EM notes
//! (`../shared/seeds/001_…`: `p(s_τ | m, z, u) ∝ α_τ β_τ`) for a Gaussian pose posterior.

use nalgebra::{Matrix3, Vector3};

/// A symmetric block-tridiagonal matrix with 3×3 blocks.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockTridiagonal {
    /// `D_k`, the diagonal blocks (N).
    pub diagonal: Vec<Matrix3<f64>>,
    /// `C_k = H_{k,k+1}`, the blocks above the diagonal (N − 1); below it are their transposes.
    pub upper: Vec<Matrix3<f64>>,
}

/// The factorization of a [`BlockTridiagonal`]: the inverse Schur complements `S_k⁻¹`.
#[derive(Debug, Clone)]
pub struct Factored<'a> {
    matrix: &'a BlockTridiagonal,
    schur_inverse: Vec<Matrix3<f64>>,
}

impl BlockTridiagonal {
    /// `N` zero blocks on the diagonal and `N − 1` above it.
    pub fn zeros(blocks: usize) -> Self {
        Self {
            diagonal: vec![Matrix3::zeros(); blocks],
            upper: vec![Matrix3::zeros(); blocks.saturating_sub(1)],
        }
    }

    /// Number of diagonal blocks.
    pub fn blocks(&self) -> usize {
        self.diagonal.len()
    }

    /// Factors the matrix; `None` when it is not positive definite (a Schur complement has no
    /// Cholesky factor), e.g. a trajectory with no observation to fix it.
    pub fn factor(&self) -> Option<Factored<'_>> {
        assert_eq!(self.upper.len(), self.blocks().saturating_sub(1), "N − 1 upper blocks");
        let mut schur_inverse: Vec<Matrix3<f64>> = Vec::with_capacity(self.blocks());
        for (k, d) in self.diagonal.iter().enumerate() {
            let mut s = *d;
            if k > 0 {
                let c = &self.upper[k - 1];
                s -= c.transpose() * schur_inverse[k - 1] * c;
            }
            // Symmetrize against round-off before Cholesky.
            let s = (s + s.transpose()) * 0.5;
            schur_inverse.push(s.cholesky()?.inverse());
        }
        Some(Factored { matrix: self, schur_inverse })
    }

    /// `H x` (for tests and residual checks).
    pub fn multiply(&self, x: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        let n = self.blocks();
        assert_eq!(x.len(), n, "one vector per block");
        (0..n)
            .map(|k| {
                let mut y = self.diagonal[k] * x[k];
                if k + 1 < n {
                    y += self.upper[k] * x[k + 1];
                }
                if k > 0 {
                    y += self.upper[k - 1].transpose() * x[k - 1];
                }
                y
            })
            .collect()
    }
}

impl Factored<'_> {
    /// Solves `H x = b`.
    pub fn solve(&self, b: &[Vector3<f64>]) -> Vec<Vector3<f64>> {
        let n = self.schur_inverse.len();
        assert_eq!(b.len(), n, "one right-hand side per block");
        let mut y = b.to_vec();
        for k in 1..n {
            let carried = self.matrix.upper[k - 1].transpose() * (self.schur_inverse[k - 1] * y[k - 1]);
            y[k] -= carried;
        }
        let mut x = vec![Vector3::zeros(); n];
        for k in (0..n).rev() {
            let mut rhs = y[k];
            if k + 1 < n {
                rhs -= self.matrix.upper[k] * x[k + 1];
            }
            x[k] = self.schur_inverse[k] * rhs;
        }
        x
    }

    /// The diagonal blocks of `H⁻¹`: each pose's marginal covariance.
    pub fn marginal_covariances(&self) -> Vec<Matrix3<f64>> {
        let n = self.schur_inverse.len();
        let mut sigma = vec![Matrix3::zeros(); n];
        for k in (0..n).rev() {
            sigma[k] = if k + 1 == n {
                self.schur_inverse[k]
            } else {
                let gain = self.schur_inverse[k] * self.matrix.upper[k];
                self.schur_inverse[k] + gain * sigma[k + 1] * gain.transpose()
            };
        }
        sigma
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A random SPD block-tridiagonal matrix: `JᵀJ + I` of a chain of random 3×6 factors.
    fn random_chain(blocks: usize, rng: &mut ChaCha8Rng) -> BlockTridiagonal {
        let mut h = BlockTridiagonal::zeros(blocks);
        for d in &mut h.diagonal {
            *d = Matrix3::identity() * 0.1;
        }
        for k in 0..blocks - 1 {
            let a = Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let b = Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            h.diagonal[k] += a.transpose() * a;
            h.diagonal[k + 1] += b.transpose() * b;
            h.upper[k] += a.transpose() * b;
        }
        h
    }

    fn dense(h: &BlockTridiagonal) -> DMatrix<f64> {
        let n = h.blocks();
        let mut m = DMatrix::zeros(3 * n, 3 * n);
        for k in 0..n {
            m.view_mut((3 * k, 3 * k), (3, 3)).copy_from(&h.diagonal[k]);
            if k + 1 < n {
                m.view_mut((3 * k, 3 * k + 3), (3, 3)).copy_from(&h.upper[k]);
                m.view_mut((3 * k + 3, 3 * k), (3, 3)).copy_from(&h.upper[k].transpose());
            }
        }
        m
    }

    #[test]
    fn solution_and_marginals_match_the_dense_inverse() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for blocks in [1, 2, 3, 17] {
            let h = random_chain(blocks, &mut rng);
            let b: Vec<Vector3<f64>> =
                (0..blocks).map(|_| Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0))).collect();
            let factored = h.factor().expect("SPD");
            let x = factored.solve(&b);
            let inverse = dense(&h).try_inverse().expect("invertible");
            let b_dense = DMatrix::from_iterator(3 * blocks, 1, b.iter().flat_map(|v| v.iter().copied()));
            let x_dense = &inverse * b_dense;
            let marginals = factored.marginal_covariances();
            for k in 0..blocks {
                for i in 0..3 {
                    assert!((x[k][i] - x_dense[3 * k + i]).abs() < 1e-9, "x[{k}][{i}]");
                    for j in 0..3 {
                        let expected = inverse[(3 * k + i, 3 * k + j)];
                        assert!((marginals[k][(i, j)] - expected).abs() < 1e-9, "Σ[{k}]({i},{j})");
                    }
                }
            }
            // And the solution solves the system it was given.
            for (hx, b) in h.multiply(&x).iter().zip(&b) {
                assert!((hx - b).norm() < 1e-9);
            }
        }
    }

    #[test]
    fn a_singular_chain_does_not_factor() {
        // Odometry alone fixes nothing absolute: JᵀJ of pure relative factors is singular.
        let mut h = BlockTridiagonal::zeros(3);
        for k in 0..2 {
            h.diagonal[k] += Matrix3::identity();
            h.diagonal[k + 1] += Matrix3::identity();
            h.upper[k] -= Matrix3::identity();
        }
        assert!(h.factor().is_none());
    }
}
