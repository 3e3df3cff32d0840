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
//! at the edges too.

use crate::grid::distance::{SquaredDistances, squared_distances_int};
use crate::grid::{CellRect, GridError, OccupancyGrid, Raster};

/// The kernel is capped at this many σ (where it is e^−4.5 ≈ 0.011).
const KERNEL_CAP_SIGMAS: f64 = 3.0;
/// `ln` of the kernel at the cap, which is also what a point beyond the table scores.
pub(crate) const LOG_KERNEL_FLOOR: f32 = -(KERNEL_CAP_SIGMAS * KERNEL_CAP_SIGMAS / 2.0) as f32;

/// The kernel table (level 0), its max-pooled levels `1..=depth`, and the squared distances
/// it was made from.
#[derive(Debug, Clone)]
pub(crate) struct LookupPyramid {
    levels: Vec<Raster<f32>>,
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
        // The stored values are 0..=unreached: one table read per cell.
        let unreached = squared_cells.unreached;
        let base = if unreached <= 1 << 12 {
            let by_value: Vec<f32> = (0..=unreached).map(kernel).collect();
            Raster::with_values(rect, look_up_each(squared_cells.raster.values(), &by_value))
        } else {
            squared_cells.raster.map(kernel)
        };
        let base = match free_penalty {
            None => base,
            Some(free) => {
                let log_odds = grid.log_odds_raster(rect)?;
                let far = (-(1.5f64 * 1.5 / 2.0)).exp() as f32;
                let mut base = base;
                for (value, &l) in base.values_mut().iter_mut().zip(log_odds.values()) {
                    if l < free.free_log_odds && *value < far {
                        *value = -free.penalty;
                    }
                }
                base
            }
        };
        let mut levels = Vec::with_capacity(depth as usize + 1);
        levels.push(base);
        for h in 1..=depth {
            let next = max_pool(levels.last().expect("level 0 exists"), 1 << (h - 1));
            levels.push(next);
        }
        Ok(Self { levels, squared_cells, kernel_cap_f32, log_kernel_per_cell_sq: per_cell_sq })
    }

    /// Level `h` (0 = the kernel table itself).
    pub(crate) fn level(&self, h: u32) -> &Raster<f32> {
        &self.levels[h as usize]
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

/// `table[i]` for each `i` of `indices`, all of which lie in `0..table.len()` (the transform
/// stores nothing outside `0..=unreached`; an empty table gives zeros). The index is clamped to
/// the table's last entry, which changes no value here but proves the read in bounds: the loop
/// has no check and branch per cell.
fn look_up_each(indices: &[i32], table: &[f32]) -> Vec<f32> {
    let Some(last) = table.len().checked_sub(1) else { return vec![0.0; indices.len()] };
    let mut values = vec![0.0f32; indices.len()];
    for (value, &i) in values.iter_mut().zip(indices) {
        *value = table[(i as usize).min(last)];
    }
    values
}

/// The larger of two table values, which are never NaN. `f32::max` also orders NaN, which costs
/// a compare and a blend per value on x86-64; this is one `maxps` lane.
#[inline]
fn larger(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

/// `out(x, y) = max over {0, shift}² of input(x + i, y + j)`: doubles the pooled block side.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn max_pool(input: &Raster<f32>, shift: usize) -> Raster<f32> {
    let rect = input.rect();
    let (w, h) = (rect.width(), rect.height());
    let mut out = Raster::filled(rect, 0.0f32).expect("same size as the input");
    let values = out.values_mut();
    let input = input.values();
    // Rows first, straight from the input (no copy of it).
    for (out_row, in_row) in values.chunks_exact_mut(w).zip(input.chunks_exact(w)) {
        let split = w.saturating_sub(shift);
        for ((o, &a), &b) in out_row[..split].iter_mut().zip(&in_row[..split]).zip(&in_row[shift..]) {
            *o = larger(a, b);
        }
        out_row[split..].copy_from_slice(&in_row[split..]);
    }
    // In place: row y reads row y + shift, which this increasing sweep has not written yet.
    for y in 0..h.saturating_sub(shift) {
        let (head, tail) = values.split_at_mut((y + shift) * w);
        for (o, &below) in head[y * w..][..w].iter_mut().zip(&tail[..w]) {
            *o = larger(*o, below);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{CellIndex, GridConfig};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The largest level-0 value of the `block × block` cells starting at `cell`.
    fn block_max(base: &Raster<f32>, cell: CellIndex, block: i32) -> f32 {
        (0..block)
            .flat_map(|j| (0..block).map(move |i| cell.offset(i, j)))
            .filter_map(|c| base.get(c))
            .fold(f32::NEG_INFINITY, f32::max)
    }

    #[test]
    fn pooled_levels_are_block_maxima_of_level_zero() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
        let updates: Vec<_> = (0..40)
            .map(|_| (CellIndex::new(rng.random_range(-30..30), rng.random_range(-20..25)), 1.0))
            .collect();
        grid.add_log_odds(&updates).unwrap();
        let rect = CellRect::spanning(CellIndex::new(-33, -21), CellIndex::new(30, 27));
        let pyramid = LookupPyramid::build(&grid, rect, 0.05, 0.0, 4).unwrap();
        let base = pyramid.level(0);
        for h in 0..=4u32 {
            let block = 1i32 << h;
            for cell in rect.cells() {
                let expected = block_max(base, cell, block);
                assert_eq!(pyramid.level(h).get(cell), Some(expected), "level {h} at {cell:?}");
            }
        }
        // Level 0 is the kernel of the distance: 1 on an occupied cell, exp(−1/2) one cell
        // away (σ = one cell here), and its logarithm is kept alongside.
        for (index, cell) in rect.cells().enumerate() {
            let (value, log) = (base.get(cell).unwrap(), pyramid.log_kernel_at(index));
            assert!((value.ln() - log).abs() < 1e-6, "{cell:?}: ln {value} != {log}");
        }
        assert_eq!(pyramid.log_kernel_at(rect.cell_count()), LOG_KERNEL_FLOOR);
        let occupied = updates[0].0;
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
        let (base, plain_base) = (pyramid.level(0), plain.level(0));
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
                assert!(pyramid.level(h).get(cell).unwrap() >= expected, "level {h} at {cell:?}");
            }
        }
    }
}
