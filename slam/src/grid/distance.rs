//! Distance to the nearest occupied cell: the likelihood field's precomputed table
//! (Probabilistic Robotics §6.4, Table 6.3), by an exact Euclidean distance transform over a
//! region, or by a bounded search of the grid around each query point.
//!
//! Both answer the same question with the same discretization, so they agree exactly: the
//! distance from the centre of the cell holding the query point to the centre of the nearest
//! cell whose log-odds exceeds a threshold, capped at `max_distance_m`. The cap is what the
//! measurement model needs (beyond a few σ_hit the Gaussian term is negligible against
//! `z_rand`) and it bounds the search.
//!
//! [`LikelihoodField`] computes a region at once with a separable exact transform after
//! Felzenszwalb and Huttenlocher ("Distance Transforms of Sampled Functions", Theory of
//! Computing 8, 2012): one 1D pass over the columns, then one over the rows, in O(cells) for
//! the small caps used here (see `squared_distance_transform_int`). It pays off when many queries
//! fall in one region (scan matching, or one field per map shared by many poses).
//! [`NearestObstacleSearch`] scans the `(2k+1)²` cells around each query instead (k = max
//! distance in cells), with no set-up: the better choice for a few hundred queries against a
//! grid that changes every step, such as each particle's own map in a grid RBPF.

use super::OccupancyGrid;
use super::error::GridError;
use super::index::{CellIndex, CellRect, cell_of_point};
use super::raster::{MAX_RASTER_CELLS, Raster};
use nalgebra::Vector2;

/// Distance to the nearest obstacle at a world point, capped at [`Self::max_distance_m`].
pub trait ObstacleDistance {
    /// Distance from the centre of the cell holding `point_in_world` to the nearest occupied
    /// cell centre \[m\], at most [`Self::max_distance_m`] (also where nothing is known).
    fn distance_to_obstacle_m(&self, point_in_world: &Vector2<f64>) -> f64;

    /// The cap on distances \[m\].
    fn max_distance_m(&self) -> f64;
}

/// `√(d² in cells²) · resolution`, in one place so that both methods round identically.
pub(crate) fn distance_m(squared_cells: f64, resolution_m: f64) -> f32 {
    (squared_cells.sqrt() * resolution_m) as f32
}

/// The cap in cells², and the search radius in whole cells.
fn cap(max_distance_m: f64, resolution_m: f64) -> (f64, i32) {
    let cells = max_distance_m / resolution_m;
    (cells * cells, cells.floor() as i32)
}

fn check_max_distance(max_distance_m: f64, resolution_m: f64) -> Result<(), GridError> {
    // 10⁴ cells (500 m at 5 cm) is far beyond any use and keeps `cap` in i32.
    if !(max_distance_m.is_finite() && max_distance_m >= 0.0 && max_distance_m / resolution_m <= 1e4) {
        return Err(GridError::InvalidParameter {
            name: "max_distance_m",
            reason: format!("{max_distance_m} must be finite, >= 0 and at most 10^4 cells"),
        });
    }
    Ok(())
}

/// Distances to the nearest occupied cell over a rectangle of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct LikelihoodField {
    distance_m: Raster<f32>,
    resolution_m: f64,
    max_distance_m: f64,
}

impl LikelihoodField {
    /// The distance field of `grid` over `region`: cells with log-odds `> occupied_log_odds`
    /// are obstacles. Obstacles outside `region` but within `max_distance_m` of it count, so
    /// every value inside `region` is exact.
    pub fn compute(
        grid: &OccupancyGrid,
        region: CellRect,
        max_distance_m: f64,
        occupied_log_odds: f32,
    ) -> Result<Self, GridError> {
        let resolution_m = grid.resolution_m();
        let (squared, _) = squared_distances_in_cells(grid, region, max_distance_m, occupied_log_odds)?;
        let distance_m = squared.map(|d2| distance_m(f64::from(d2), resolution_m));
        Ok(Self { distance_m, resolution_m, max_distance_m })
    }

    /// The cells covered (the `region` it was computed for).
    pub fn rect(&self) -> CellRect {
        self.distance_m.rect()
    }

    /// Side of a cell \[m\].
    pub fn resolution_m(&self) -> f64 {
        self.resolution_m
    }

    /// The distances \[m\], row-major over [`Self::rect`].
    pub fn distances(&self) -> &Raster<f32> {
        &self.distance_m
    }

    /// Distance at `cell` \[m\] (the cap outside the region).
    pub fn distance_at_cell_m(&self, cell: CellIndex) -> f64 {
        self.distance_m.get(cell).map_or(self.max_distance_m, f64::from)
    }
}

impl ObstacleDistance for LikelihoodField {
    fn distance_to_obstacle_m(&self, point_in_world: &Vector2<f64>) -> f64 {
        cell_of_point(point_in_world, self.resolution_m)
            .map_or(self.max_distance_m, |c| self.distance_at_cell_m(c))
    }

    fn max_distance_m(&self) -> f64 {
        self.max_distance_m
    }
}

/// Distance queries answered by scanning the grid around each point (no precomputation).
#[derive(Debug, Clone, Copy)]
pub struct NearestObstacleSearch<'a> {
    grid: &'a OccupancyGrid,
    max_distance_m: f64,
    cap_sq: f64,
    radius: i32,
    occupied_log_odds: f32,
}

impl<'a> NearestObstacleSearch<'a> {
    /// Queries against `grid`, where cells with log-odds `> occupied_log_odds` are obstacles.
    pub fn new(
        grid: &'a OccupancyGrid,
        max_distance_m: f64,
        occupied_log_odds: f32,
    ) -> Result<Self, GridError> {
        check_max_distance(max_distance_m, grid.resolution_m())?;
        let (cap_sq, radius) = cap(max_distance_m, grid.resolution_m());
        Ok(Self { grid, max_distance_m, cap_sq, radius, occupied_log_odds })
    }

    /// Squared distance in cells² from `center` to the nearest obstacle, capped.
    fn squared_cells(&self, center: CellIndex) -> f64 {
        let window = CellRect { min: center, max: center }.expanded(self.radius);
        let mut best = self.cap_sq;
        // One map lookup per tile overlapping the window, then a plain scan of its cells.
        for tile_index in window.tiles() {
            let Some(tile) = self.grid.tile(tile_index) else { continue };
            let part = tile_index.rect().intersection(&window).expect("window.tiles() overlap window");
            for cell in part.cells() {
                if tile.get(cell) > self.occupied_log_odds {
                    let (dx, dy) = (f64::from(cell.x - center.x), f64::from(cell.y - center.y));
                    best = best.min(dx * dx + dy * dy);
                }
            }
        }
        best
    }
}

impl ObstacleDistance for NearestObstacleSearch<'_> {
    fn distance_to_obstacle_m(&self, point_in_world: &Vector2<f64>) -> f64 {
        let resolution = self.grid.resolution_m();
        match cell_of_point(point_in_world, resolution) {
            Some(cell) => f64::from(distance_m(self.squared_cells(cell), resolution)),
            None => self.max_distance_m,
        }
    }

    fn max_distance_m(&self) -> f64 {
        self.max_distance_m
    }
}

/// Squared distances [cells²] from every cell of `region` to the nearest cell of `grid` with
/// log-odds `> occupied_log_odds`, capped at `(max_distance_m / resolution)²`, which is also
/// returned. Obstacles outside `region` within the cap count.
pub(crate) fn squared_distances_in_cells(
    grid: &OccupancyGrid,
    region: CellRect,
    max_distance_m: f64,
    occupied_log_odds: f32,
) -> Result<(Raster<f32>, f64), GridError> {
    let d = squared_distances_int(grid, region, max_distance_m, occupied_log_odds)?;
    Ok((d.raster.map(|v| d.value(v)), d.cap_sq))
}

/// The squared distances of [`squared_distances_in_cells`] as computed: whole cells², with
/// `unreached` standing for "at the cap".
#[derive(Debug, Clone)]
pub(crate) struct SquaredDistances {
    /// Whole cells² below the cap, or `unreached`.
    pub raster: Raster<i32>,
    /// `⌊cap_sq⌋ + 1`.
    pub unreached: i32,
    /// The cap [cells²].
    pub cap_sq: f64,
}

impl SquaredDistances {
    /// The value [`squared_distances_in_cells`] stores for `v`: `min(v, cap_sq)` as f32.
    #[inline]
    pub fn value(&self, v: i32) -> f32 {
        if v < self.unreached { v as f32 } else { self.cap_sq as f32 }
    }
}

/// [`squared_distances_in_cells`] before the conversion to f32.
pub(crate) fn squared_distances_int(
    grid: &OccupancyGrid,
    region: CellRect,
    max_distance_m: f64,
    occupied_log_odds: f32,
) -> Result<SquaredDistances, GridError> {
    check_max_distance(max_distance_m, grid.resolution_m())?;
    let (cap_sq, radius) = cap(max_distance_m, grid.resolution_m());
    let occupied = grid.occupancy_raster(region.expanded(radius), occupied_log_odds)?;
    let (raster, unreached) = squared_distance_transform_int(&occupied, cap_sq, radius as usize, region);
    Ok(SquaredDistances { raster, unreached, cap_sq })
}

/// Caps up to this many cells use the windowed row pass; larger ones the lower envelope.
const WINDOWED_MAX_RADIUS: usize = 16;

/// Exact squared Euclidean distance [cells²] from every cell to the nearest `true` cell of
/// `occupied`, capped at `cap_sq` (whose square root, rounded down, is `radius`).
///
/// Separable, as in Felzenszwalb & Huttenlocher (2012): first the distance to the nearest
/// obstacle in the same column, `g(x, y)`, then per row `D(x, y) = min_x' g(x', y)² + (x − x')²`.
/// - Columns: two sweeps (down, then up) over whole rows at a time, so memory is read in order.
///   `g` is only needed up to `radius`: anything farther is beyond the cap.
/// - Rows, for a cap of at most [`WINDOWED_MAX_RADIUS`] cells (the matcher's 3σ, a likelihood
///   field's few σ_hit): the minimum over `|x − x'| ≤ radius` directly — an obstacle farther
///   along the row is beyond the cap. Otherwise Felzenszwalb & Huttenlocher's lower envelope of
///   parabolas, O(width).
///
/// Beyond the cap every value is the whole number `⌊cap_sq⌋ + 1` until the final clamp turns it
/// into `cap_sq`; below the cap all values are whole numbers of cells², so every step is exact
/// integer arithmetic. Only the cells of `output` (inside the raster) are returned; obstacles
/// beyond the raster are not seen. (In the envelope, values and sums stay below 2⁵³ since a side
/// is at most 2²⁶ cells; its cross-multiplied comparisons use i128.)
///
/// Returns whole cells² below the cap and `⌊cap_sq⌋ + 1` (also returned) at or beyond it;
/// [`SquaredDistances::value`] turns them into the capped value.
pub(crate) fn squared_distance_transform_int(
    occupied: &Raster<bool>,
    cap_sq: f64,
    radius: usize,
    output: CellRect,
) -> (Raster<i32>, i32) {
    let rect = occupied.rect();
    let (w, h) = (rect.width(), rect.height());
    debug_assert!(w * h <= MAX_RASTER_CELLS);
    debug_assert!(rect.contains(output.min) && rect.contains(output.max));
    debug_assert!((radius as f64).powi(2) <= cap_sq && cap_sq < (radius as f64 + 1.0).powi(2));
    if radius <= WINDOWED_MAX_RADIUS {
        return windowed_squared_distance_transform(occupied, cap_sq, radius, output);
    }
    // cap_sq ≤ 10⁸ (check_max_distance), so every value below fits an i32 with room for the
    // `+ dx²` of the row pass; the envelope path widens to i64/i128.
    let unreached = cap_sq.floor() as i32 + 1;
    let far = radius as i32 + 1;
    let occupied = occupied.values();

    let mut values = squared_column_distances(occupied, w, h, far, 1, unreached);

    let mut envelope = Envelope::with_capacity(w);
    let mut wide_row = vec![0i64; w];
    for row in values.chunks_exact_mut(w) {
        for (d, &v) in wide_row.iter_mut().zip(row.iter()) {
            *d = i64::from(v);
        }
        envelope.transform(&mut wide_row);
        for (v, &d) in row.iter_mut().zip(&wide_row) {
            // Clamped here already, so that the i32 cannot overflow.
            *v = d.min(i64::from(unreached)) as i32;
        }
    }
    let mut out = Raster::filled(output, 0i32).expect("inside the input raster");
    let run = output.width();
    for (y, out_row) in (output.min.y..=output.max.y).zip(out.values_mut().chunks_exact_mut(run)) {
        let start = rect.index_of_unchecked(CellIndex::new(output.min.x, y));
        out_row.copy_from_slice(&values[start..start + run]);
    }
    (out, unreached)
}

/// Squared vertical distance to the nearest occupied cell of the same column, for a row-major
/// `occupied` mask of `w` × `h` cells: capped at `far` cells, then squared, with `unreached` for
/// cells at or beyond the cap. Sweeps down, then up taking the minimum, one whole row at a time
/// so that memory is read in order. Generic over the integer width (i32 for the envelope path,
/// u8 or i16 for the windowed one).
#[inline(always)]
fn squared_column_distances<T>(occupied: &[bool], w: usize, h: usize, far: T, one: T, unreached: T) -> Vec<T>
where
    T: Copy + Ord + Default + std::ops::Add<Output = T> + std::ops::Mul<Output = T>,
{
    let zero = T::default();
    let mut values = vec![zero; w * h];
    for y in 0..h {
        let (done, rest) = values.split_at_mut(y * w);
        let (row, mask) = (&mut rest[..w], &occupied[y * w..][..w]);
        if y == 0 {
            for (v, &o) in row.iter_mut().zip(mask) {
                *v = if o { zero } else { far };
            }
        } else {
            for ((v, &o), &a) in row.iter_mut().zip(mask).zip(&done[(y - 1) * w..]) {
                // Computed before the select, not in its branch: with the addition inside the
                // branch the loop stayed scalar.
                let from_above = (a + one).min(far);
                *v = if o { zero } else { from_above };
            }
        }
    }
    for y in (0..h.saturating_sub(1)).rev() {
        let (head, tail) = values.split_at_mut((y + 1) * w);
        for (v, &b) in head[y * w..].iter_mut().zip(&tail[..w]) {
            *v = (*v).min(b + one);
        }
    }
    for v in &mut values {
        *v = if *v < far { *v * *v } else { unreached };
    }
    values
}

/// Caps up to this many cells run the windowed transform in bytes: every value it holds is at
/// most `(radius + 1)² + radius²` = 221 < 2⁸.
const BYTE_MAX_RADIUS: usize = 10;

/// [`squared_distance_transform_int`] for a cap of at most [`WINDOWED_MAX_RADIUS`] cells: in
/// `u8` up to [`BYTE_MAX_RADIUS`], else in `i16` (every value is at most
/// `(radius + 1)² + radius²` < 2¹⁰). Narrow integers vectorize wider than `i32` (32 or 16 lanes
/// of AVX2) and have a native minimum on every x86-64; the values are the same whole numbers in
/// every width.
fn windowed_squared_distance_transform(
    occupied: &Raster<bool>,
    cap_sq: f64,
    radius: usize,
    output: CellRect,
) -> (Raster<i32>, i32) {
    debug_assert!(radius <= WINDOWED_MAX_RADIUS);
    if radius <= BYTE_MAX_RADIUS {
        windowed_in_bytes(occupied, cap_sq, radius, output)
    } else {
        windowed_in_i16(occupied, cap_sq, radius, output)
    }
}

/// [`windowed_transform`] in `u8`; also compiled for AVX2 and picked at run time.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn windowed_in_bytes(
    occupied: &Raster<bool>,
    cap_sq: f64,
    radius: usize,
    output: CellRect,
) -> (Raster<i32>, i32) {
    let unreached = cap_sq.floor() as u8 + 1;
    windowed_transform(occupied, radius, output, radius as u8 + 1, 1u8, unreached)
}

/// [`windowed_transform`] in `i16`; also compiled for AVX2 and picked at run time.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn windowed_in_i16(
    occupied: &Raster<bool>,
    cap_sq: f64,
    radius: usize,
    output: CellRect,
) -> (Raster<i32>, i32) {
    let unreached = cap_sq.floor() as i16 + 1;
    windowed_transform(occupied, radius, output, radius as i16 + 1, 1i16, unreached)
}

/// The windowed transform in an integer type `T` wide enough for `(radius + 1)² + radius²`:
/// [`squared_column_distances`], then per row the minimum over `|dx| ≤ radius` of the column
/// value `dx` cells away plus `dx²`.
#[inline(always)]
fn windowed_transform<T>(
    occupied: &Raster<bool>,
    radius: usize,
    output: CellRect,
    far: T,
    one: T,
    unreached: T,
) -> (Raster<i32>, i32)
where
    T: Copy
        + Ord
        + Default
        + std::ops::Add<Output = T>
        + std::ops::Mul<Output = T>
        + Into<i32>
        + TryFrom<usize>,
{
    let rect = occupied.rect();
    let (w, h) = (rect.width(), rect.height());
    let occupied = occupied.values();

    let mut values = squared_column_distances(occupied, w, h, far, one, unreached);
    let mut row_in = vec![T::default(); w];
    for row in values.chunks_exact_mut(w) {
        row_in.copy_from_slice(row);
        for dx in 1..=radius.min(w.saturating_sub(1)) {
            let Ok(step) = T::try_from(dx * dx) else { unreachable!("dx² fits T for the radii given it") };
            for (out, &f) in row[dx..].iter_mut().zip(&row_in[..w - dx]) {
                *out = (*out).min(f + step);
            }
            for (out, &f) in row[..w - dx].iter_mut().zip(&row_in[dx..]) {
                *out = (*out).min(f + step);
            }
        }
    }
    let mut out = Raster::filled(output, 0i32).expect("inside the input raster");
    let run = output.width();
    for (y, out_row) in (output.min.y..=output.max.y).zip(out.values_mut().chunks_exact_mut(run)) {
        let start = rect.index_of_unchecked(CellIndex::new(output.min.x, y));
        for (o, &v) in out_row.iter_mut().zip(&values[start..start + run]) {
            *o = v.into();
        }
    }
    (out, unreached.into())
}

fn wide(x: i64) -> i128 {
    i128::from(x)
}

/// Buffers of the 1D lower-envelope transform.
struct Envelope {
    /// Positions of the parabolas in the envelope.
    vertex: Vec<usize>,
    /// Left boundary of parabola `k`'s part of the envelope, as the fraction
    /// `boundary_num[k] / boundary_den[k]` (den > 0); parabola 0's is −∞ and is never read.
    boundary_num: Vec<i64>,
    boundary_den: Vec<i64>,
    input: Vec<i64>,
}

impl Envelope {
    fn with_capacity(n: usize) -> Self {
        Self { vertex: vec![0; n], boundary_num: vec![0; n], boundary_den: vec![1; n], input: vec![0; n] }
    }

    /// `f ← D_f` with `D_f(p) = min_q (p − q)² + f(q)`, in place. The parabolas from `p` and
    /// `q > p` meet at `s = ((f(q) + q²) − (f(p) + p²)) / 2(q − p)`; boundaries are compared as
    /// cross-multiplied fractions, so there is neither division nor rounding.
    fn transform(&mut self, f: &mut [i64]) {
        let n = f.len();
        if n == 0 {
            return;
        }
        self.input[..n].copy_from_slice(f);
        let (v, z_num, z_den, input) =
            (&mut self.vertex, &mut self.boundary_num, &mut self.boundary_den, &self.input);
        let sq = |q: usize| (q * q) as i64;
        let mut k = 0;
        v[0] = 0;
        for q in 1..n {
            loop {
                let p = v[k];
                let num = (input[q] + sq(q)) - (input[p] + sq(p));
                let den = 2 * (q - p) as i64;
                // The new parabola hides parabola k entirely if it meets k's predecessor at or
                // before k's left boundary (never for k = 0, whose boundary is −∞).
                if k > 0 && wide(num) * wide(z_den[k]) <= wide(z_num[k]) * wide(den) {
                    k -= 1;
                } else {
                    k += 1;
                    v[k] = q;
                    z_num[k] = num;
                    z_den[k] = den;
                    break;
                }
            }
        }
        let last = k;
        k = 0;
        for (q, out) in f.iter_mut().enumerate() {
            // Move right while the next parabola's left boundary lies before q.
            while k < last && wide(z_num[k + 1]) < wide(q as i64) * wide(z_den[k + 1]) {
                k += 1;
            }
            let d = q as i64 - v[k] as i64;
            *out = d * d + input[v[k]];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_dimensional_transform_matches_brute_force() {
        let cap = 50;
        let patterns: [&[u8]; 6] =
            [b"", b"x", b"....", b"x......x..x.", b"......x......................x", b"xx.x...x.xx......x"];
        let mut envelope = Envelope::with_capacity(64);
        for pattern in patterns {
            let mut f: Vec<i64> = pattern.iter().map(|&c| if c == b'x' { 0 } else { cap }).collect();
            let expected: Vec<i64> = (0..f.len() as i64)
                .map(|p| {
                    (0..f.len() as i64)
                        .filter(|&q| pattern[q as usize] == b'x')
                        .map(|q| (p - q).pow(2))
                        .fold(cap, i64::min)
                })
                .collect();
            envelope.transform(&mut f);
            assert_eq!(f, expected, "pattern {}", String::from_utf8_lossy(pattern));
        }
        // General (non-binary) input: min_q (p − q)² + f(q) by brute force.
        let f0: Vec<i64> = vec![7, 3, 9, 0, 12, 5, 5, 30, 1, 8];
        let expected: Vec<i64> =
            (0..10i64).map(|p| (0..10i64).map(|q| (p - q).pow(2) + f0[q as usize]).min().unwrap()).collect();
        let mut f = f0.clone();
        envelope.transform(&mut f);
        assert_eq!(f, expected);
    }
}
