//! The smoothed lookup table of correlative matching and its max-pooled levels.
//!
//! Olson ("Real-time correlative scan matching", ICRA 2009) rasterizes a kernel around
//! every map point into a lookup table, keeping the maximum where kernels overlap, so that a
//! pose's score is a sum of table lookups at the scan's end points. With a kernel that decreases
//! with distance, the maximum over points is the kernel of the *nearest* point, so the table
//! is `exp(−d² / 2σ²)` of the distance transform (computed exactly, and capped at 3σ, where
//! the kernel is 0.011). Its logarithm `−d² / 2σ²` is Olson's per-point log-likelihood, kept
//! for the covariance.
//!
//! Level `h` holds, at each cell, the maximum of level 0 over the `2^h × 2^h` block of cells
//! starting there (Olson's low-resolution table, in the sliding "precomputed grids" form of
//! Hess et al., "Real-Time Loop Closure in 2D LIDAR SLAM", ICRA 2016): a pose's score on level `h`
//! bounds from above the level-0 score of every pose whose translation lies in that block.
//! Cells beyond the table read as 0, which is below every kernel value, so the bound holds
//! at the edges too. The pooled levels are stored as byte codes of the squared distance
//! ([`LookupPyramid`]); for a kernel wider than the codes (σ above 5 cells) they hold upper
//! bounds of those maxima instead, which keeps the search exact.

use crate::grid::distance::{SquaredDistances, squared_distances_int};
use crate::grid::{CellRect, GridError, OccupancyGrid, Raster};

/// The kernel is capped at this many σ (where it is e^−4.5 ≈ 0.011).
const KERNEL_CAP_SIGMAS: f64 = 3.0;
/// `ln` of the kernel at the cap, which is also what a point beyond the table scores.
pub(crate) const LOG_KERNEL_FLOOR: f32 = -(KERNEL_CAP_SIGMAS * KERNEL_CAP_SIGMAS / 2.0) as f32;

/// The kernel table (level 0), its max-pooled levels `1..=depth`, and the squared distances
/// it was made from.
///
/// The pooled levels hold codes, not values: code `c` stands for `decoded[c]`, and `decoded` does
/// not increase with `c` (a larger squared distance has a smaller kernel; a free-space penalty
/// is below every kernel value). For such a code the largest value of a block is the value of
/// its smallest code, so pooling the codes by their minimum gives the values that pooling the
/// values by their maximum would, in one byte a cell instead of four (a quarter of the memory
/// the pooling passes stream and the search reads). See [`distance_code`].
#[derive(Debug, Clone)]
pub(crate) struct LookupPyramid {
    /// Level 0, the kernel table itself (what the search's leaves and the refinement read).
    base: Raster<f32>,
    /// Levels `1..=depth` as codes: `pooled[h − 1]` is level `h`.
    pooled: Vec<Raster<u8>>,
    /// The value each code stands for, non-increasing.
    decoded: [f32; 256],
    /// Squared distance to the nearest obstacle [cells²], capped at the larger of the kernel's
    /// cap and the one a caller asked for (see [`Self::build_with`]).
    squared_cells: SquaredDistances,
    /// The kernel's cap [cells²] as stored by a transform capped there (`(3σ / r)²` as f32).
    kernel_cap_f32: f32,
    /// `r² / 2σ²`: `ln S = −d²[cells²] · this`.
    log_kernel_per_cell_sq: f64,
}

/// Free space as evidence against a pose: a cell the map has seen free (log-odds below
/// `free_log_odds`) and more than 1.5 σ from every obstacle reads `−penalty` in the table
/// instead of its (near-zero) kernel value, so a point that lands where the map saw through
/// costs as much as a point on a wall earns. The pooled levels stay upper bounds: they are
/// maxima of whatever level 0 holds. Used to match whole maps ([`crate::alignment::grids`]),
/// where "walls on walls somewhere" is cheap and "walls across the other map's free space"
/// is what gives a wrong fit away; a scan's own free space is not modelled this way.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct FreeSpacePenalty {
    /// Cells below this log-odds are free.
    pub(crate) free_log_odds: f32,
    /// What a point on such a cell scores, negated.
    pub(crate) penalty: f32,
}

impl LookupPyramid {
    /// The table over `rect` of `grid` with Gaussian kernel std `kernel_sigma_m`, and `depth`
    /// pooled levels.
    #[cfg(test)]
    pub(crate) fn build(
        grid: &OccupancyGrid,
        rect: CellRect,
        kernel_sigma_m: f64,
        occupied_log_odds: f32,
        depth: u32,
    ) -> Result<Self, GridError> {
        Self::build_with(grid, rect, kernel_sigma_m, occupied_log_odds, depth, 0.0, None)
    }

    /// [`Self::build`], keeping the squared distances over `rect` exact up to the larger of the
    /// kernel's cap and `distance_cap_m` (one transform then serves both the table and a
    /// caller's likelihood field). The table is the same whatever `distance_cap_m`.
    pub(crate) fn build_with(
        grid: &OccupancyGrid,
        rect: CellRect,
        kernel_sigma_m: f64,
        occupied_log_odds: f32,
        depth: u32,
        distance_cap_m: f64,
        free_penalty: Option<FreeSpacePenalty>,
    ) -> Result<Self, GridError> {
        let kernel_cap_m = KERNEL_CAP_SIGMAS * kernel_sigma_m;
        let squared_cells =
            squared_distances_int(grid, rect, kernel_cap_m.max(distance_cap_m), occupied_log_odds)?;
        let kernel_cap_cells = kernel_cap_m / grid.resolution_m();
        let cap_sq = kernel_cap_cells * kernel_cap_cells;
        // What a transform capped at the kernel's cap would hold: min(d², cap) as f32.
        let kernel_cap_f32 = cap_sq as f32;
        let per_cell_sq = grid.resolution_m().powi(2) / (2.0 * kernel_sigma_m * kernel_sigma_m);
        // Below the cap the transform's values are whole numbers of cells², so the kernel is a
        // table of ⌊cap⌋ + 1 values instead of one `exp` per cell.
        let kernel_of_integer: Vec<f32> =
            (0..=cap_sq as usize).map(|d2| (-(d2 as f64) * per_cell_sq).exp() as f32).collect();
        let capped = (-cap_sq * per_cell_sq).exp() as f32;
        let kernel = |v: i32| {
            let d2 = squared_cells.value(v).min(kernel_cap_f32);
            if f64::from(d2) < cap_sq { kernel_of_integer[d2 as usize] } else { capped }
        };
        // The stored values are 0..=unreached, and the kernel does not increase with them: at
        // `unreached` it is the capped value (the transform's cap is at least the kernel's), and
        // from the first value where it is, `top`, it stays there.
        let unreached = squared_cells.unreached;
        let top = (0..=unreached).find(|&v| kernel(v) == capped).unwrap_or(unreached);
        let code_of = |v: i32| distance_code(v, top);
        let mut decoded = [capped; 256];
        for v in (0..=top).rev() {
            // The smallest value of each code is visited last: its kernel, the largest of the
            // code's, is what the code stands for (exactly the value when codes are values).
            decoded[usize::from(code_of(v))] = kernel(v);
        }
        // Level 0 by one table read per cell (by the closure for a transform with too many
        // distinct values for a table), and its codes.
        let values = squared_cells.raster.values();
        let base = if unreached <= 1 << 12 {
            let by_value: Vec<f32> = (0..=unreached).map(kernel).collect();
            look_up_each(values, &by_value)
        } else {
            values.iter().map(|&v| kernel(v)).collect()
        };
        let mut codes = match u8::try_from(top) {
            Ok(top) if top < PENALTY_CODE => clamped_codes(values, top),
            _ => values.iter().map(|&v| code_of(v)).collect(),
        };
        let mut base = Raster::with_values(rect, base);
        if let Some(free) = free_penalty {
            // Below every kernel value (the penalty is > 0), so the codes still order the values.
            if free.penalty.is_nan() || free.penalty <= 0.0 {
                return Err(GridError::InvalidParameter {
                    name: "free-space penalty",
                    reason: format!("{} must be > 0", free.penalty),
                });
            }
            decoded[usize::from(PENALTY_CODE)] = -free.penalty;
            let log_odds = grid.log_odds_raster(rect)?;
            let far = (-(1.5f64 * 1.5 / 2.0)).exp() as f32;
            for ((value, code), &l) in base.values_mut().iter_mut().zip(&mut codes).zip(log_odds.values()) {
                if l < free.free_log_odds && *value < far {
                    *value = -free.penalty;
                    *code = PENALTY_CODE;
                }
            }
        }
        debug_assert!(decoded.windows(2).all(|w| w[1] <= w[0]), "codes order the values: {decoded:?}");
        let level_0 = Raster::with_values(rect, codes);
        let mut pooled: Vec<Raster<u8>> = Vec::with_capacity(depth as usize);
        for h in 1..=depth {
            let next = min_pool(pooled.last().unwrap_or(&level_0), 1 << (h - 1));
            pooled.push(next);
        }
        Ok(Self { base, pooled, decoded, squared_cells, kernel_cap_f32, log_kernel_per_cell_sq: per_cell_sq })
    }

    /// Level 0, the kernel table.
    pub(crate) fn base(&self) -> &Raster<f32> {
        &self.base
    }

    /// Level `h ≥ 1`'s codes and the value of each code.
    pub(crate) fn pooled(&self, h: u32) -> (&Raster<u8>, &[f32; 256]) {
        (&self.pooled[h as usize - 1], &self.decoded)
    }

    /// Level `h`'s value at `cell` (0 = the kernel table), `None` outside the table.
    #[cfg(test)]
    pub(crate) fn value(&self, h: u32, cell: crate::grid::CellIndex) -> Option<f32> {
        match h {
            0 => self.base.get(cell),
            h => self.pooled(h).0.get(cell).map(|c| self.decoded[usize::from(c)]),
        }
    }

    /// The squared distances [cells²] over the table's rect (see [`Self::build_with`]).
    pub(crate) fn squared_cells(&self) -> &SquaredDistances {
        &self.squared_cells
    }

    /// `ln` of level 0 at row-major position `index`: the per-point log-likelihood `−d² / 2σ²`
    /// (d capped at 3σ); [`LOG_KERNEL_FLOOR`] beyond the table.
    pub(crate) fn log_kernel_at(&self, index: usize) -> f32 {
        self.squared_cells.raster.values().get(index).map_or(LOG_KERNEL_FLOOR, |&v| {
            let d2 = self.squared_cells.value(v);
            (-f64::from(d2.min(self.kernel_cap_f32)) * self.log_kernel_per_cell_sq) as f32
        })
    }
}

/// The code that marks a cell of free space far from obstacles ([`FreeSpacePenalty`]): above
/// every distance's.
const PENALTY_CODE: u8 = u8::MAX;

/// The code of a stored squared distance `v` (≥ 0) whose kernel is the capped value from `top`
/// on: `min(v, top)` when the codes 0..=`top` fit below [`PENALTY_CODE`] (σ up to 5 cells), else
/// `v` scaled into them, rounded down. Never decreasing in `v`, so a code's kernel values are
/// all at most its smallest value's, which is what the code stands for: the pooled levels are
/// exact in the first case, and upper bounds, as branch and bound needs, in the second.
fn distance_code(v: i32, top: i32) -> u8 {
    let v = i64::from(v.clamp(0, top));
    let last = i64::from(PENALTY_CODE) - 1;
    let code = if i64::from(top) <= last { v } else { v * last / i64::from(top) };
    code as u8
}

/// `table[v]` for each stored value `v` of a transform, all of which lie in `table` (it stores
/// nothing outside `0..=unreached`). The index is clamped to the table's last entry, which
/// changes no value here but proves the read in bounds: the loop has no check and branch per
/// cell.
fn look_up_each(values: &[i32], table: &[f32]) -> Vec<f32> {
    let last = table.len() - 1;
    let mut out = vec![0.0f32; values.len()];
    for (o, &v) in out.iter_mut().zip(values) {
        *o = table[(v as usize).min(last)];
    }
    out
}

/// [`distance_code`] of each value when the codes are the values, `min(v, top)`: a loop the
/// compiler vectorizes (AVX2: 8 values a step), unlike a table read per cell.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn clamped_codes(values: &[i32], top: u8) -> Vec<u8> {
    let top = i32::from(top);
    let mut codes = vec![0u8; values.len()];
    for (c, &v) in codes.iter_mut().zip(values) {
        *c = v.clamp(0, top) as u8;
    }
    codes
}

/// `out(x, y) = min over {0, shift}² of input(x + i, y + j)`, the block cut at the raster's edge:
/// doubles the pooled block side (of codes, whose minimum is the values' maximum).
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn min_pool(input: &Raster<u8>, shift: usize) -> Raster<u8> {
    let rect = input.rect();
    let (w, h) = (rect.width(), rect.height());
    let input = input.values();
    let mut values = vec![0u8; input.len()];
    // Columns first, from the input: row y with row y + shift. Output and input are separate
    // buffers, which lets the compiler vectorize without a run-time overlap check (done in
    // place, it kept the scalar loop).
    let paired_rows = h.saturating_sub(shift);
    for (y, out_row) in values.chunks_exact_mut(w).enumerate() {
        let row = &input[y * w..][..w];
        if y < paired_rows {
            for ((o, &a), &b) in out_row.iter_mut().zip(row).zip(&input[(y + shift) * w..][..w]) {
                *o = a.min(b);
            }
        } else {
            out_row.copy_from_slice(row);
        }
    }
    // Then each row with itself shifted, through a copy of the row for the same reason.
    let split = w.saturating_sub(shift);
    let mut row = vec![0u8; w];
    for out_row in values.chunks_exact_mut(w) {
        row.copy_from_slice(out_row);
        for ((o, &a), &b) in out_row[..split].iter_mut().zip(&row[..split]).zip(&row[shift..]) {
            *o = a.min(b);
        }
    }
    Raster::with_values(rect, values)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{CellIndex, GridConfig};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A grid with `count` cells at log-odds 1 (occupied at threshold 0), drawn uniformly from
    /// `xs × ys` with `seed`, and those cells.
    fn scattered_obstacles(
        seed: u64,
        count: usize,
        xs: std::ops::Range<i32>,
        ys: std::ops::Range<i32>,
    ) -> (OccupancyGrid, Vec<CellIndex>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let cells: Vec<CellIndex> = (0..count)
            .map(|_| CellIndex::new(rng.random_range(xs.clone()), rng.random_range(ys.clone())))
            .collect();
        let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
        grid.add_log_odds(&cells.iter().map(|&c| (c, 1.0)).collect::<Vec<_>>()).unwrap();
        (grid, cells)
    }

    /// The largest level-0 value of the `block × block` cells starting at `cell`.
    fn block_max(base: &Raster<f32>, cell: CellIndex, block: i32) -> f32 {
        (0..block)
            .flat_map(|j| (0..block).map(move |i| cell.offset(i, j)))
            .filter_map(|c| base.get(c))
            .fold(f32::NEG_INFINITY, f32::max)
    }

    #[test]
    fn pooled_levels_are_block_maxima_of_level_zero() {
        let (grid, occupied) = scattered_obstacles(3, 40, -30..30, -20..25);
        let rect = CellRect::spanning(CellIndex::new(-33, -21), CellIndex::new(30, 27));
        let pyramid = LookupPyramid::build(&grid, rect, 0.05, 0.0, 4).unwrap();
        let base = pyramid.base();
        for h in 0..=4u32 {
            let block = 1i32 << h;
            for cell in rect.cells() {
                let expected = block_max(base, cell, block);
                assert_eq!(pyramid.value(h, cell), Some(expected), "level {h} at {cell:?}");
            }
        }
        // Level 0 is the kernel of the distance: 1 on an occupied cell, exp(−1/2) one cell
        // away (σ = one cell here), and its logarithm is kept alongside.
        for (index, cell) in rect.cells().enumerate() {
            let (value, log) = (base.get(cell).unwrap(), pyramid.log_kernel_at(index));
            assert!((value.ln() - log).abs() < 1e-6, "{cell:?}: ln {value} != {log}");
        }
        assert_eq!(pyramid.log_kernel_at(rect.cell_count()), LOG_KERNEL_FLOOR);
        let occupied = occupied[0];
        assert_eq!(base.get(occupied), Some(1.0));
        let neighbours =
            [(1, 0), (-1, 0), (0, 1), (0, -1)].map(|(dx, dy)| base.get(occupied.offset(dx, dy)).unwrap());
        assert!(neighbours.iter().any(|&v| (v - (-0.5f32).exp()).abs() < 1e-6), "{neighbours:?}");
    }

    #[test]
    fn free_space_far_from_obstacles_scores_the_penalty_and_pooling_still_bounds() {
        // A wall along x = 0 and free space from x = 1 to 10 (σ = one cell).
        let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
        let mut updates: Vec<_> = (0..8).map(|y| (CellIndex::new(0, y), 2.0)).collect();
        updates.extend((0..8).flat_map(|y| (1..=10).map(move |x| (CellIndex::new(x, y), -1.0))));
        grid.add_log_odds(&updates).unwrap();
        let rect = CellRect::spanning(CellIndex::new(-4, -2), CellIndex::new(14, 10));
        let free = FreeSpacePenalty { free_log_odds: -0.5, penalty: 4.0 };
        let pyramid = LookupPyramid::build_with(&grid, rect, 0.05, 0.0, 3, 0.0, Some(free)).unwrap();
        let plain = LookupPyramid::build(&grid, rect, 0.05, 0.0, 3).unwrap();
        let (base, plain_base) = (pyramid.base(), plain.base());
        for cell in rect.cells() {
            let (value, kernel) = (base.get(cell).unwrap(), plain_base.get(cell).unwrap());
            let seen_free = grid.log_odds(cell) < -0.5;
            // More than 1.5 cells from the wall is x ≥ 2 on the free rows.
            if seen_free && cell.x >= 2 {
                assert_eq!(value, -4.0, "{cell:?}");
            } else {
                assert_eq!(value, kernel, "{cell:?}: near the wall or not seen free keeps its kernel value");
            }
        }
        for h in 1..=3u32 {
            let block = 1i32 << h;
            for cell in rect.cells() {
                let expected = block_max(base, cell, block);
                // Beyond the raster the pooled level reads what max_pool copies (the row's own).
                assert!(pyramid.value(h, cell).unwrap() >= expected, "level {h} at {cell:?}");
            }
        }
    }

    #[test]
    fn codes_are_the_values_while_they_fit_and_scaled_monotone_beyond() {
        for top in [0, 1, 9, 254] {
            let codes: Vec<u8> = (-2..=top + 3).map(|v| distance_code(v, top)).collect();
            let expected: Vec<u8> = (-2..=top + 3).map(|v| v.clamp(0, top) as u8).collect();
            assert_eq!(codes, expected, "top {top}");
        }
        for top in [255, 324, 4097] {
            let codes: Vec<u8> = (0..=top + 3).map(|v| distance_code(v, top)).collect();
            assert!(codes.windows(2).all(|w| w[0] <= w[1]), "top {top}: never decreasing");
            assert_eq!((codes[0], *codes.last().unwrap()), (0, PENALTY_CODE - 1), "top {top}");
        }
    }

    #[test]
    fn a_kernel_wider_than_the_codes_still_pools_to_upper_bounds() {
        // σ = 6 cells: the kernel's cap is 18 cells, 325 distinct squared distances, more than a
        // byte's codes hold. Level 0 stays exact; the pooled levels bound its block maxima.
        let (grid, occupied) = scattered_obstacles(5, 12, -40..40, -30..30);
        let rect = CellRect::spanning(CellIndex::new(-45, -35), CellIndex::new(44, 36));
        let sigma_m = 0.3;
        let pyramid = LookupPyramid::build(&grid, rect, sigma_m, 0.0, 3).unwrap();
        let base = pyramid.base();
        for cell in rect.cells() {
            let d2 = occupied.iter().map(|o| (o.x - cell.x).pow(2) + (o.y - cell.y).pow(2)).min().unwrap();
            let d2 = f64::from(d2).min(18.0 * 18.0);
            let expected = (-d2 * 0.05f64.powi(2) / (2.0 * sigma_m * sigma_m)).exp() as f32;
            let value = base.get(cell).unwrap();
            assert!((value - expected).abs() <= 1e-6, "{cell:?}: {value} != {expected}");
        }
        let mut loose = 0;
        for h in 1..=3u32 {
            for cell in rect.cells() {
                let (bound, max) = (pyramid.value(h, cell).unwrap(), block_max(base, cell, 1 << h));
                assert!(bound >= max, "level {h} at {cell:?}: {bound} < {max}");
                loose += usize::from(bound > max);
            }
        }
        assert!(loose > 0, "the scaled codes round some bounds up");
    }
}
