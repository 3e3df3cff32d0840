//! Correlative search over a lattice of poses by branch and bound (Olson 2009's
//! multi-resolution search, in the depth-first form of Hess et al. 2016), and Olson's
//! covariance of the lattice's score distribution.
//!
//! The lattice is every rotation `θ_prior + k·δθ` (`|k| ≤ K`) and, per rotation, every whole
//! cell translation `(dx, dy)` with `|dx|, |dy| ≤ W`. A pose's score is the sum of level-0
//! lookups at the cells of its end points. Because the translations are whole cells, the
//! scan is rotated once per angle and each point's cell is computed once: the cell under
//! translation `(dx, dy)` is that cell plus `(dx, dy)`.
//!
//! A node of the search at height `h` stands for the `2^h × 2^h` translations starting at its
//! `(dx, dy)` for one rotation; its score on pooled level `h` bounds theirs from above. The
//! nodes at the top height are scored and sorted, then expanded best first, depth first, into
//! four children each; a node whose bound does not exceed the best leaf found so far (initially
//! the acceptance threshold) is pruned together with every later node of its sorted list.
//! The result is the lattice optimum itself, not an approximation.
//!
//! # Prior
//! With a [`LatticePrior`] a pose's score is the sum of lookups minus the prior's penalty
//! `½ vᵀ Λ v`, `v` the pose's offset from the prior in metres and radians. A node's bound is
//! its pooled sum minus the penalty's minimum over the node's translations at its rotation
//! (exact: [`LatticePrior::min_penalty_over_block`]), so the search still returns the
//! lattice optimum of the penalized score.

use super::lookup::LookupPyramid;

/// The scan's end points per rotation, as row-major positions in the lookup table at zero
/// translation. The table's margins keep every translated point inside its row.
///
/// One flat buffer of `u32` positions (a table has at most `MAX_RASTER_CELLS` = 2²⁶ cells), not
/// a vector per rotation: one allocation per match instead of one per rotation, and half the
/// bytes for the scoring loop to stream.
#[derive(Debug, Clone)]
pub(crate) struct Rotations {
    /// Cells per row of the table.
    width: usize,
    /// End points per rotation.
    points: usize,
    /// Rotation `k`'s positions are `cells[k · points..][..points]`.
    cells: Vec<u32>,
    /// Rotation `k`'s smallest and largest position.
    extents: Vec<(u32, u32)>,
}

impl Rotations {
    /// `cells` holds `points` positions per rotation, rotation after rotation.
    pub(crate) fn new(width: usize, points: usize, cells: Vec<u32>) -> Self {
        assert!(
            points > 0 && cells.len().is_multiple_of(points),
            "{} positions for {points} per rotation",
            cells.len()
        );
        let extents = cells
            .chunks_exact(points)
            .map(|c| c.iter().fold((u32::MAX, 0), |(lo, hi), &i| (lo.min(i), hi.max(i))))
            .collect();
        Self { width, points, cells, extents }
    }

    fn len(&self) -> usize {
        self.cells.len() / self.points
    }

    /// Rotation `angle`'s table positions, one per end point.
    fn of(&self, angle: usize) -> &[u32] {
        &self.cells[angle * self.points..][..self.points]
    }

    /// Sum of `table` over rotation `angle`'s points translated by `(dx, dy)` cells (0 for a
    /// point beyond the table).
    ///
    /// Where every point lands in the table (always, inside the window the matcher's margins
    /// leave), [`sum_in_bounds`] reads without a check per point; otherwise each read is checked.
    /// Both add in the same order ([`four_partial_sums`]), so a pose's score does not depend on
    /// which one ran.
    fn sum(&self, table: &[f32], angle: usize, dx: i32, dy: i32) -> f32 {
        match self.inside(table.len(), angle, dx, dy) {
            Some(offset) => sum_in_bounds(self.of(angle), table, offset),
            None => self.sum_checked(table.len(), angle, dx, dy, |i| table[i]),
        }
    }

    /// [`Self::sum`] of a table of codes: `decoded[codes[i]]` for each point.
    fn sum_decoded(&self, codes: &[u8], decoded: &[f32; 256], angle: usize, dx: i32, dy: i32) -> f32 {
        match self.inside(codes.len(), angle, dx, dy) {
            Some(offset) => sum_decoded_in_bounds(self.of(angle), codes, decoded, offset),
            None => self.sum_checked(codes.len(), angle, dx, dy, |i| decoded[usize::from(codes[i])]),
        }
    }

    /// The offset of translation `(dx, dy)` when rotation `angle`'s points all land in a table
    /// of `len` cells.
    fn inside(&self, len: usize, angle: usize, dx: i32, dy: i32) -> Option<isize> {
        let offset = dy as isize * self.width as isize + dx as isize;
        let (lo, hi) = self.extents[angle];
        let inside = (lo as isize).checked_add(offset).is_some_and(|first| first >= 0)
            && (hi as isize).checked_add(offset).is_some_and(|last| (last as usize) < len);
        inside.then_some(offset)
    }

    /// The sum with a check per point, for translations that reach beyond the table.
    fn sum_checked(&self, len: usize, angle: usize, dx: i32, dy: i32, at: impl Fn(usize) -> f32) -> f32 {
        let offset = dy as isize * self.width as isize + dx as isize;
        four_partial_sums(self.of(angle), |i| {
            let index = (i as usize).wrapping_add_signed(offset);
            if index < len { at(index) } else { 0.0 }
        })
    }
}

/// `Σ at(i)` over `cells` in four partial sums, point `j` into sum `j mod 4`: one running sum
/// makes every addition wait for the one before (a float add's latency, ≈ 4 cycles, per point),
/// four let the lookups and additions overlap (and are one SSE register's lanes). The order is
/// fixed.
#[inline(always)]
fn four_partial_sums(cells: &[u32], at: impl Fn(u32) -> f32) -> f32 {
    let mut partial = [0.0f32; 4];
    let mut quads = cells.chunks_exact(4);
    for quad in &mut quads {
        for (sum, &i) in partial.iter_mut().zip(quad) {
            *sum += at(i);
        }
    }
    for (sum, &i) in partial.iter_mut().zip(quads.remainder()) {
        *sum += at(i);
    }
    (partial[0] + partial[1]) + (partial[2] + partial[3])
}

/// [`four_partial_sums`] of `table[i + offset]` where every `i + offset` lies in `table` (the
/// caller checked the extremes). The clamp to the last entry changes nothing then, but proves each
/// read in bounds, so there is no check and branch per point. Also compiled for AVX2 and picked
/// at run time: the reads stay scalar, but the VEX forms take 2 % off the instructions of the
/// whole intel run (`bench/cachegrind_grid.sh`); the additions are the same, in the same order.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn sum_in_bounds(cells: &[u32], table: &[f32], offset: isize) -> f32 {
    let Some(last) = table.len().checked_sub(1) else { return 0.0 };
    four_partial_sums(cells, |i| table[(i as usize).wrapping_add_signed(offset).min(last)])
}

/// [`sum_in_bounds`] of a table of byte codes: `decoded[codes[i + offset]]` (every byte indexes
/// `decoded`, so only the position needs the clamp).
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn sum_decoded_in_bounds(cells: &[u32], codes: &[u8], decoded: &[f32; 256], offset: isize) -> f32 {
    let Some(last) = codes.len().checked_sub(1) else { return 0.0 };
    four_partial_sums(cells, |i| {
        decoded[usize::from(codes[(i as usize).wrapping_add_signed(offset).min(last)])]
    })
}

/// A Gaussian prior on the lattice: `penalty(v) = ½ vᵀ Λ v` with `v = (dx·r, dy·r, (k − k₀)·δθ)`
/// the offset of lattice pose `(dx, dy, k)` from the prior at `(0, 0, k₀)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct LatticePrior {
    /// `Λ`, the prior's information [1/m², 1/(m·rad), 1/rad²].
    pub information: nalgebra::Matrix3<f64>,
    /// Rotation index of the prior (`K` for the lattice `θ_prior + (k − K)·δθ`).
    pub centre_angle: usize,
    /// Cell side `r` [m].
    pub resolution_m: f64,
    /// Rotation step `δθ` [rad].
    pub angular_step_rad: f64,
}

impl LatticePrior {
    fn angle_offset(&self, angle: usize) -> f64 {
        (angle as f64 - self.centre_angle as f64) * self.angular_step_rad
    }

    /// The penalty at lattice pose `(dx, dy)` of rotation `angle`.
    pub fn penalty(&self, angle: usize, dx: i32, dy: i32) -> f64 {
        let v = nalgebra::Vector3::new(
            f64::from(dx) * self.resolution_m,
            f64::from(dy) * self.resolution_m,
            self.angle_offset(angle),
        );
        0.5 * v.dot(&(self.information * v))
    }

    /// The smallest penalty over the translations `[dx, dx + side) × [dy, dy + side)` cells of
    /// rotation `angle` (as real numbers, so a lower bound of the lattice poses' penalties).
    ///
    /// At a fixed rotation the penalty is a convex quadratic in `(x, y)`; its minimum over a box
    /// is the unconstrained minimizer when that lies inside, else on the boundary, where each
    /// edge is a one-dimensional quadratic minimized by clamping.
    pub fn min_penalty_over_block(&self, angle: usize, dx: i32, dy: i32, side: i32) -> f64 {
        let r = self.resolution_m;
        let (x_lo, y_lo) = (f64::from(dx) * r, f64::from(dy) * r);
        let (x_hi, y_hi) = (f64::from(dx + side - 1) * r, f64::from(dy + side - 1) * r);
        let t = self.angle_offset(angle);
        let l = &self.information;
        let q = |x: f64, y: f64| {
            let v = nalgebra::Vector3::new(x, y, t);
            0.5 * v.dot(&(l * v))
        };
        // ∂q/∂x = 0 at x = −(Λxy y + Λxθ t) / Λxx, and likewise for y.
        let best_x =
            |y: f64| if l[(0, 0)] > 0.0 { -(l[(0, 1)] * y + l[(0, 2)] * t) / l[(0, 0)] } else { 0.0 };
        let best_y =
            |x: f64| if l[(1, 1)] > 0.0 { -(l[(1, 0)] * x + l[(1, 2)] * t) / l[(1, 1)] } else { 0.0 };
        let xy = nalgebra::Matrix2::new(l[(0, 0)], l[(0, 1)], l[(1, 0)], l[(1, 1)]);
        if let Some(inverse) = xy.try_inverse() {
            let centre = -inverse * nalgebra::Vector2::new(l[(0, 2)] * t, l[(1, 2)] * t);
            if (x_lo..=x_hi).contains(&centre.x) && (y_lo..=y_hi).contains(&centre.y) {
                return q(centre.x, centre.y);
            }
        }
        [
            q(best_x(y_lo).clamp(x_lo, x_hi), y_lo),
            q(best_x(y_hi).clamp(x_lo, x_hi), y_hi),
            q(x_lo, best_y(x_lo).clamp(y_lo, y_hi)),
            q(x_hi, best_y(x_hi).clamp(y_lo, y_hi)),
        ]
        .into_iter()
        .fold(f64::INFINITY, f64::min)
    }
}

/// A lattice pose (height 0) or a block of them (height > 0) with its (bound on the) score.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Candidate {
    /// Index into the rotations.
    pub angle: usize,
    /// Translation [cells].
    pub dx: i32,
    /// Translation [cells].
    pub dy: i32,
    /// Sum of lookups over the points, minus the prior's penalty (its minimum over the block
    /// for a node above height 0).
    pub score: f32,
}

/// The lattice optimum with score above `min_total`, if any, and the number of nodes scored.
pub(crate) fn branch_and_bound(
    pyramid: &LookupPyramid,
    rotations: &Rotations,
    prior: Option<&LatticePrior>,
    window_cells: i32,
    depth: u32,
    min_total: f32,
) -> (Option<Candidate>, usize) {
    let block = 1i32 << depth;
    let mut top = Vec::new();
    for angle in 0..rotations.len() {
        for dy in (-window_cells..=window_cells).step_by(block as usize) {
            for dx in (-window_cells..=window_cells).step_by(block as usize) {
                top.push(scored(pyramid, rotations, prior, depth, angle, dx, dy));
            }
        }
    }
    let mut search = Search { pyramid, rotations, prior, window_cells, scored: top.len() };
    sort_best_first(&mut top);
    let best = search.descend(&top, depth, min_total);
    (best, search.scored)
}

/// Olson's covariance of the lattice: the moments of the distribution
/// `p(i, j, k) ∝ exp(Σ_points ln S)` (the table's log-likelihood) over the lattice poses around
/// `best`, with offsets `(dx·r, dy·r, (k − k_best)·δθ)` from it (Olson 2009:
/// `Σ = K/s − u uᵀ/s²`, `K = Σ x xᵀ p`, `u = Σ x p`, `s = Σ p`).
///
/// The sum runs over a box of lattice poses grown from the 3 × 3 × 3 around `best`: a face of
/// the box moves outwards while some pose on it has a weight above 10⁻⁶ of the largest seen,
/// up to the window. Where the scan constrains the pose the box stays a few cells wide; along a
/// direction it does not (a corridor's axis) it spans the window. Returns the covariance and
/// the poses scored.
pub(crate) fn lattice_covariance(
    pyramid: &LookupPyramid,
    rotations: &Rotations,
    window_cells: i32,
    best: &Candidate,
    resolution_m: f64,
    angular_step_rad: f64,
) -> (nalgebra::Matrix3<f64>, usize) {
    use nalgebra::{Matrix3, Vector3};
    // ln(10⁻⁶): weights below this fraction of the peak are neglected.
    const CUTOFF: f32 = 13.8;
    let side = (2 * window_cells + 1) as usize;
    let top = [window_cells, window_cells, rotations.len() as i32 - 1];
    let bottom = [-window_cells, -window_cells, 0];
    let centre = [best.dx, best.dy, best.angle as i32];
    let index = |p: [i32; 3]| {
        (p[2] as usize * side + (p[1] + window_cells) as usize) * side + (p[0] + window_cells) as usize
    };
    let mut log_weight = vec![f32::NAN; side * side * rotations.len()];
    let mut lo: [i32; 3] = std::array::from_fn(|a| (centre[a] - 1).max(bottom[a]));
    let mut hi: [i32; 3] = std::array::from_fn(|a| (centre[a] + 1).min(top[a]));
    let mut scored = 0;
    let mut peak = f32::NEG_INFINITY;
    loop {
        for k in lo[2]..=hi[2] {
            for dy in lo[1]..=hi[1] {
                for dx in lo[0]..=hi[0] {
                    let slot = &mut log_weight[index([dx, dy, k])];
                    if slot.is_nan() {
                        let offset = dy as isize * rotations.width as isize + dx as isize;
                        *slot = rotations
                            .of(k as usize)
                            .iter()
                            .map(|&i| pyramid.log_kernel_at((i as usize).wrapping_add_signed(offset)))
                            .sum();
                        peak = peak.max(*slot);
                        scored += 1;
                    }
                }
            }
        }
        let mut grew = false;
        for axis in 0..3 {
            for (face, outward) in [(lo[axis], -1), (hi[axis], 1)] {
                if face == if outward < 0 { bottom[axis] } else { top[axis] } {
                    continue;
                }
                let (mut flo, mut fhi) = (lo, hi);
                flo[axis] = face;
                fhi[axis] = face;
                let face_max = (flo[2]..=fhi[2])
                    .flat_map(|k| {
                        (flo[1]..=fhi[1]).flat_map(move |dy| (flo[0]..=fhi[0]).map(move |dx| [dx, dy, k]))
                    })
                    .map(|p| log_weight[index(p)])
                    .fold(f32::NEG_INFINITY, f32::max);
                if face_max > peak - CUTOFF {
                    if outward < 0 {
                        lo[axis] -= 1;
                    } else {
                        hi[axis] += 1;
                    }
                    grew = true;
                }
            }
        }
        if !grew {
            break;
        }
    }
    let (mut s, mut u, mut k2) = (0.0, Vector3::zeros(), Matrix3::zeros());
    for k in lo[2]..=hi[2] {
        for dy in lo[1]..=hi[1] {
            for dx in lo[0]..=hi[0] {
                let p = f64::from(log_weight[index([dx, dy, k])] - peak).exp();
                let x = Vector3::new(
                    f64::from(dx - best.dx) * resolution_m,
                    f64::from(dy - best.dy) * resolution_m,
                    f64::from(k - centre[2]) * angular_step_rad,
                );
                s += p;
                u += x * p;
                k2 += x * x.transpose() * p;
            }
        }
    }
    (k2 / s - u * u.transpose() / (s * s), scored)
}

/// Every lattice pose scored on level 0: the reference `branch_and_bound` must agree with.
#[cfg(test)]
pub(crate) fn exhaustive(
    pyramid: &LookupPyramid,
    rotations: &Rotations,
    prior: Option<&LatticePrior>,
    window_cells: i32,
) -> Candidate {
    let mut best: Option<Candidate> = None;
    for angle in 0..rotations.len() {
        for dy in -window_cells..=window_cells {
            for dx in -window_cells..=window_cells {
                let c = scored(pyramid, rotations, prior, 0, angle, dx, dy);
                if best.is_none_or(|b| c.score > b.score) {
                    best = Some(c);
                }
            }
        }
    }
    best.expect("at least one lattice pose")
}

struct Search<'a> {
    pyramid: &'a LookupPyramid,
    rotations: &'a Rotations,
    prior: Option<&'a LatticePrior>,
    window_cells: i32,
    scored: usize,
}

impl Search<'_> {
    /// The best leaf below `candidates` (sorted best first, all at `height`) scoring above
    /// `bound`.
    fn descend(&mut self, candidates: &[Candidate], height: u32, mut bound: f32) -> Option<Candidate> {
        if height == 0 {
            return candidates.first().filter(|c| c.score > bound).copied();
        }
        let half = 1i32 << (height - 1);
        let mut best = None;
        for parent in candidates {
            if parent.score <= bound {
                // Sorted: no later candidate can do better either.
                break;
            }
            let mut children = Vec::with_capacity(4);
            for (ox, oy) in [(0, 0), (half, 0), (0, half), (half, half)] {
                let (dx, dy) = (parent.dx + ox, parent.dy + oy);
                if dx <= self.window_cells && dy <= self.window_cells {
                    children.push(scored(
                        self.pyramid,
                        self.rotations,
                        self.prior,
                        height - 1,
                        parent.angle,
                        dx,
                        dy,
                    ));
                }
            }
            self.scored += children.len();
            sort_best_first(&mut children);
            if let Some(found) = self.descend(&children, height - 1, bound) {
                bound = found.score;
                best = Some(found);
            }
        }
        best
    }
}

fn scored(
    pyramid: &LookupPyramid,
    rotations: &Rotations,
    prior: Option<&LatticePrior>,
    height: u32,
    angle: usize,
    dx: i32,
    dy: i32,
) -> Candidate {
    let sum = if height == 0 {
        rotations.sum(pyramid.base().values(), angle, dx, dy)
    } else {
        let (codes, decoded) = pyramid.pooled(height);
        rotations.sum_decoded(codes.values(), decoded, angle, dx, dy)
    };
    let penalty = match prior {
        None => 0.0,
        Some(prior) if height == 0 => prior.penalty(angle, dx, dy),
        Some(prior) => prior.min_penalty_over_block(angle, dx, dy, 1 << height),
    };
    Candidate { angle, dx, dy, score: sum - penalty as f32 }
}

/// Descending by score; stable, so ties keep the generation order (deterministic).
fn sort_best_first(candidates: &mut [Candidate]) {
    candidates.sort_by(|a, b| b.score.total_cmp(&a.score));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_minimum_of_the_prior_matches_a_dense_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let a = nalgebra::Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let prior = LatticePrior {
                information: a * a.transpose() * 400.0 + nalgebra::Matrix3::identity(),
                centre_angle: 3,
                resolution_m: 0.05,
                angular_step_rad: 0.02,
            };
            let (angle, dx, dy, side) =
                (rng.random_range(0..7), rng.random_range(-20..20), rng.random_range(-20..20), 8);
            let bound = prior.min_penalty_over_block(angle, dx, dy, side);
            // Dense sampling of the box (finer than the lattice) never goes below the bound, and
            // comes within rounding of it.
            let mut dense = f64::INFINITY;
            for i in 0..=70 {
                for j in 0..=70 {
                    let (x, y) = (dx as f64 + i as f64 * 0.1, dy as f64 + j as f64 * 0.1);
                    let v = nalgebra::Vector3::new(x * 0.05, y * 0.05, (angle as f64 - 3.0) * 0.02);
                    dense = dense.min(0.5 * v.dot(&(prior.information * v)));
                }
            }
            assert!(bound <= dense + 1e-12, "bound {bound} above a sampled value {dense}");
            // The grid's spacing is 5 mm: its nearest point to the minimizer is within 3.6 mm.
            let tolerance = 0.5 * prior.information.trace() * 0.0036f64.powi(2);
            assert!(dense - bound <= tolerance, "bound {bound} far below the minimum {dense}");
            for i in 0..side {
                for j in 0..side {
                    assert!(bound <= prior.penalty(angle, dx + i, dy + j) + 1e-12);
                }
            }
        }
    }
    use crate::grid::{CellIndex, CellRect, GridConfig, OccupancyGrid};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn branch_and_bound_finds_the_exhaustive_optimum() {
        for seed in 0..12 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
            let obstacles: Vec<_> = (0..rng.random_range(5..60))
                .map(|_| (CellIndex::new(rng.random_range(-40..40), rng.random_range(-40..40)), 1.0))
                .collect();
            grid.add_log_odds(&obstacles).unwrap();
            let rect = CellRect::spanning(CellIndex::new(-60, -60), CellIndex::new(60, 60));
            let depth = rng.random_range(1..5);
            let pyramid = LookupPyramid::build(&grid, rect, 0.05, 0.0, depth).unwrap();
            // Points 30 cells or more from the table's edges: room for the window (≤ 11) and
            // the largest block (16), as `match_scan` leaves.
            let width = rect.width();
            let points = rng.random_range(3..30);
            let cells = (0..rng.random_range(1..4) * points)
                .map(|_| (rng.random_range(30..90) * width + rng.random_range(30..90)) as u32)
                .collect();
            let rotations = Rotations::new(width, points, cells);
            let window = rng.random_range(0..12);
            let reference = exhaustive(&pyramid, &rotations, None, window);
            let found =
                branch_and_bound(&pyramid, &rotations, None, window, depth, 0.0).0.expect("scores exceed 0");
            assert_eq!(found.score, reference.score, "seed {seed}: {found:?} vs {reference:?}");
            // A threshold above the optimum finds nothing.
            assert_eq!(branch_and_bound(&pyramid, &rotations, None, window, depth, reference.score).0, None);

            // With a correlated Gaussian prior, the penalized optimum.
            let a = nalgebra::Matrix3::from_fn(|_, _| rng.random_range(-1.0..1.0));
            let scale = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(30.0, 30.0, 100.0));
            let prior = LatticePrior {
                information: scale * (a * a.transpose() + nalgebra::Matrix3::identity() * 0.1) * scale,
                centre_angle: rotations.len() / 2,
                resolution_m: 0.05,
                angular_step_rad: 0.01,
            };
            let reference = exhaustive(&pyramid, &rotations, Some(&prior), window);
            let found = branch_and_bound(&pyramid, &rotations, Some(&prior), window, depth, f32::MIN)
                .0
                .expect("some pose beats f32::MIN");
            assert_eq!(found.score, reference.score, "seed {seed} with prior: {found:?} vs {reference:?}");
        }
    }
}
