//! Exact grid traversal of a line segment (Amanatides & Woo, "A Fast Voxel Traversal
//! Algorithm for Ray Tracing", Eurographics 1987), in integer arithmetic.
//!
//! [`CellRay`] yields, in order from start to end, exactly the cells that contain at least one
//! point of the closed segment — cells being half-open squares `[i, i+1) × [j, j+1)` as
//! everywhere in the grid. End points are first snapped to a sub-cell lattice of
//! [`SUBCELLS_PER_CELL`] steps per cell (1/1024 of a cell, 0.05 mm at 5 cm: far below any
//! range sensor's noise); from there every decision is exact.
//!
//! Amanatides–Woo step along the axis whose next cell boundary the segment reaches first,
//! comparing the parameters `t_x = dist_x / |dx|` and `t_y = dist_y / |dy|` of the next
//! crossings. Here they are compared cross-multiplied (`dist_x·|dy|` vs `dist_y·|dx|`, kept
//! incrementally), so there is no division and no floating-point drift along long rays.
//!
//! Crossing exactly through a cell corner is resolved by the half-open convention: moving
//! in +x the segment enters the next column *at* the boundary, moving in −x only *after* it.
//! When both axes cross at the same parameter the step is diagonal if both enter at the same
//! moment (the two side cells only touch the segment at a point that belongs to neither), and
//! otherwise the axis that enters at the boundary goes first (the corner point itself belongs
//! to the cell in between).

use super::index::{CellIndex, MAX_CELL_COORD};
use nalgebra::Vector2;

/// Sub-cell lattice steps per cell (a power of two, so that snapping is exact in floating point).
pub const SUBCELLS_PER_CELL: i64 = 1024;
const SUBCELL_SHIFT: u32 = 10;

/// A point on the sub-cell lattice: `x / SUBCELLS_PER_CELL` cells from the origin.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SubcellPoint {
    /// Sub-cells along x.
    pub x: i64,
    /// Sub-cells along y.
    pub y: i64,
}

impl SubcellPoint {
    /// The lattice point at or below `point_in_world` (floor on each axis) at `resolution_m`;
    /// `None` when the point is not finite or beyond [`MAX_CELL_COORD`] cells.
    pub fn from_world(point_in_world: &Vector2<f64>, resolution_m: f64) -> Option<Self> {
        // Multiplying by a power of two is exact, so ⌊this / 1024⌋ equals the cell that
        // `cell_of_point` computes from the same point.
        let scale = SUBCELLS_PER_CELL as f64 / resolution_m;
        let (x, y) = ((point_in_world.x * scale).floor(), (point_in_world.y * scale).floor());
        let limit = (MAX_CELL_COORD * SUBCELLS_PER_CELL) as f64;
        // The negated comparison also rejects NaN.
        if !(x.abs() < limit && y.abs() < limit) {
            return None;
        }
        Some(Self { x: x as i64, y: y as i64 })
    }

    /// The cell that holds this point.
    pub fn cell(self) -> CellIndex {
        // Arithmetic shift floors, also for negative coordinates; the magnitude bound of the
        // constructors keeps the result within i32.
        CellIndex { x: (self.x >> SUBCELL_SHIFT) as i32, y: (self.y >> SUBCELL_SHIFT) as i32 }
    }
}

/// Per-axis stepping state.
#[derive(Debug, Clone, Copy)]
struct Axis {
    /// +1 or −1 (irrelevant when `remaining` is 0).
    step: i32,
    /// Cell boundaries still to cross before the end cell.
    remaining: u32,
    /// `distance to the next boundary along this axis × |d(other axis)|`: proportional to the
    /// parameter `t` of the next crossing, with the same factor `|dx|·|dy|` on both axes.
    key: i128,
    /// Added to `key` per crossing: `SUBCELLS_PER_CELL × |d(other axis)|`.
    key_step: i128,
    /// Moving towards −∞: the next cell is entered just *after* the crossing parameter.
    enters_after: bool,
}

impl Axis {
    fn new(start: i64, end: i64, other_extent: i128) -> Self {
        let start_cell = start >> SUBCELL_SHIFT;
        let end_cell = end >> SUBCELL_SHIFT;
        let (step, distance) = if end >= start {
            (1, ((start_cell + 1) << SUBCELL_SHIFT) - start)
        } else {
            (-1, start - (start_cell << SUBCELL_SHIFT))
        };
        Self {
            step,
            remaining: (end_cell - start_cell).unsigned_abs() as u32,
            key: i128::from(distance) * other_extent,
            key_step: i128::from(SUBCELLS_PER_CELL) * other_extent,
            enters_after: step < 0,
        }
    }

    /// Orders crossings by parameter, then "entered at" before "entered after".
    fn order(&self) -> (i128, bool) {
        (self.key, self.enters_after)
    }

    fn advance(&mut self) {
        self.remaining -= 1;
        self.key += self.key_step;
    }
}

/// The cells a segment passes through, in order from its start cell to its end cell.
#[derive(Debug, Clone)]
pub struct CellRay {
    next: Option<CellIndex>,
    end: CellIndex,
    x: Axis,
    y: Axis,
}

impl CellRay {
    /// The traversal from `start` to `end`. Both must come from [`SubcellPoint::from_world`]
    /// (or otherwise lie within `MAX_CELL_COORD` cells of the origin).
    pub fn new(start: SubcellPoint, end: SubcellPoint) -> Self {
        let dx = i128::from(end.x - start.x).abs();
        let dy = i128::from(end.y - start.y).abs();
        Self {
            next: Some(start.cell()),
            end: end.cell(),
            x: Axis::new(start.x, end.x, dy),
            y: Axis::new(start.y, end.y, dx),
        }
    }

    /// The last cell the traversal yields (the cell of the segment's end point).
    pub fn end_cell(&self) -> CellIndex {
        self.end
    }

    /// Cells not yet yielded.
    pub fn remaining(&self) -> usize {
        match self.next {
            None => 0,
            // Upper bound when corners are crossed diagonally; exact otherwise.
            Some(_) => 1 + self.x.remaining as usize + self.y.remaining as usize,
        }
    }
}

impl Iterator for CellRay {
    type Item = CellIndex;

    fn next(&mut self) -> Option<CellIndex> {
        let current = self.next?;
        let (step_x, step_y) = match (self.x.remaining > 0, self.y.remaining > 0) {
            (false, false) => (false, false),
            (true, false) => (true, false),
            (false, true) => (false, true),
            (true, true) => match self.x.order().cmp(&self.y.order()) {
                std::cmp::Ordering::Less => (true, false),
                std::cmp::Ordering::Greater => (false, true),
                std::cmp::Ordering::Equal => (true, true),
            },
        };
        self.next = if step_x || step_y {
            let mut cell = current;
            if step_x {
                cell.x += self.x.step;
                self.x.advance();
            }
            if step_y {
                cell.y += self.y.step;
                self.y.advance();
            }
            Some(cell)
        } else {
            None
        };
        Some(current)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let upper = self.remaining();
        (upper.min(1), Some(upper))
    }
}

/// Calls `visit` on the cells of [`CellRay::new`]`(start, end)` in the same order, until it
/// returns `false`. The same exact traversal, with the cross-multiplied keys in `i64` whenever
/// the segment is shorter than 2³⁰ sub-cells (10⁶ cells) per axis — then every key is below
/// 2⁶¹ — instead of `i128`, and the axis chosen by one comparison: the inner loop of scan
/// integration.
pub(crate) fn walk_cells(start: SubcellPoint, end: SubcellPoint, mut visit: impl FnMut(CellIndex) -> bool) {
    const SHORT: i64 = 1 << 30;
    let (dx, dy) = ((end.x - start.x).abs(), (end.y - start.y).abs());
    if dx >= SHORT || dy >= SHORT {
        for cell in CellRay::new(start, end) {
            if !visit(cell) {
                return;
            }
        }
        return;
    }
    // Each axis' crossing key and its tie-break flag folded into one integer,
    // `2·key + enters_after`, so that `CellRay`'s lexicographic `(key, enters_after)` order is
    // one comparison; an axis with no crossings left gets `i64::MAX`, above every other key
    // (all below 2⁶²), so that the comparison alone picks the other axis.
    let axis = |start: i64, end: i64, other_extent: i64| {
        let start_cell = start >> SUBCELL_SHIFT;
        let end_cell = end >> SUBCELL_SHIFT;
        let (step, distance) = if end >= start {
            (1, ((start_cell + 1) << SUBCELL_SHIFT) - start)
        } else {
            (-1, start - (start_cell << SUBCELL_SHIFT))
        };
        let remaining = (end_cell - start_cell).unsigned_abs();
        let key = 2 * distance * other_extent + i64::from(step < 0);
        (step, remaining, if remaining > 0 { key } else { i64::MAX }, 2 * SUBCELLS_PER_CELL * other_extent)
    };
    let (sx, mut rx, mut kx, kx_step) = axis(start.x, end.x, dy);
    let (sy, mut ry, mut ky, ky_step) = axis(start.y, end.y, dx);
    let mut cell = start.cell();
    loop {
        if !visit(cell) || (rx == 0 && ry == 0) {
            return;
        }
        // Less: x first; greater: y first; equal (same parameter, same tie flag): diagonal.
        let (step_x, step_y) = (kx <= ky, kx >= ky);
        if step_x {
            cell.x += sx;
            rx -= 1;
            kx = if rx > 0 { kx + kx_step } else { i64::MAX };
        }
        if step_y {
            cell.y += sy;
            ry -= 1;
            ky = if ry > 0 { ky + ky_step } else { i64::MAX };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walk_cells_visits_the_cells_of_cell_ray() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = |span: i64| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state % (2 * span as u64 + 1)) as i64 - span
        };
        for k in 0..2000 {
            // Some end points on cell boundaries and corners, most anywhere.
            let span = if k % 3 == 0 { 40 } else { 40 * SUBCELLS_PER_CELL };
            let scale = if k % 3 == 0 { SUBCELLS_PER_CELL } else { 1 };
            let a = SubcellPoint { x: next(span) * scale, y: next(span) * scale };
            let b = SubcellPoint { x: next(span) * scale, y: next(span) * scale };
            let expected: Vec<_> = CellRay::new(a, b).collect();
            let mut walked = Vec::new();
            walk_cells(a, b, |c| {
                walked.push(c);
                true
            });
            assert_eq!(walked, expected, "{a:?} -> {b:?}");
        }
    }

    const S: i64 = SUBCELLS_PER_CELL;

    fn ray(x0: i64, y0: i64, x1: i64, y1: i64) -> Vec<(i32, i32)> {
        CellRay::new(SubcellPoint { x: x0, y: y0 }, SubcellPoint { x: x1, y: y1 })
            .map(|c| (c.x, c.y))
            .collect()
    }

    #[test]
    fn zero_length_segment_is_its_cell() {
        assert_eq!(ray(-5, 7, -5, 7), [(-1, 0)]);
    }

    #[test]
    fn horizontal_segment_on_a_grid_line_belongs_to_the_upper_row() {
        // y = 0 exactly is in row 0 (half-open cells), whatever the direction.
        assert_eq!(ray(S / 2, 0, 3 * S + 1, 0), [(0, 0), (1, 0), (2, 0), (3, 0)]);
        assert_eq!(ray(S / 2, 0, -2 * S, 0), [(0, 0), (-1, 0), (-2, 0)]);
    }

    #[test]
    fn diagonal_through_corners_steps_diagonally_upwards_and_in_between_when_mixed() {
        // (+,+) through every corner: the side cells only touch the segment at a corner that
        // belongs to the cell up-right.
        assert_eq!(ray(S / 2, S / 2, 2 * S + S / 2, 2 * S + S / 2), [(0, 0), (1, 1), (2, 2)]);
        // (−,−): the same cells in reverse.
        assert_eq!(ray(2 * S + S / 2, 2 * S + S / 2, S / 2, S / 2), [(2, 2), (1, 1), (0, 0)]);
        // (+,−) through corner (1, 1): the corner itself is in cell (1, 1).
        assert_eq!(ray(S / 2, S + S / 2, S + S / 2, S / 2), [(0, 1), (1, 1), (1, 0)]);
        // (−,+) through corner (1, 1): again (1, 1) in between.
        assert_eq!(ray(S + S / 2, S / 2, S / 2, S + S / 2), [(1, 0), (1, 1), (0, 1)]);
    }

    #[test]
    fn shallow_ray_in_negative_quadrant() {
        // From (−0.5, −0.5) to (−3.5, −1.5) cells: crosses x = −1, −2, −3 and y = −1 (at x = −2,
        // where both cross together, both moving to −∞: a diagonal step).
        assert_eq!(ray(-S / 2, -S / 2, -3 * S - S / 2, -S - S / 2), [(-1, -1), (-2, -1), (-3, -2), (-4, -2)]);
    }
}
