//! Integer cell and tile coordinates of the occupancy grid, and rectangles of cells.
//!
//! Cell `(0, 0)` covers `[0, r) × [0, r)` of the world frame (`r` the resolution), so a point
//! lies in cell `(⌊x / r⌋, ⌊y / r⌋)` — negative coordinates included: `x = −0.01 m` is in cell
//! `−1`. Cells are half-open, so a point on a cell boundary belongs to the cell on its positive
//! side. A tile holds [`TILE_SIDE`]² cells: `tile = ⌊cell / TILE_SIDE⌋` (an arithmetic shift)
//! and the cell's place within its tile is `cell mod TILE_SIDE` (a mask), both exact for
//! negative cells in two's complement.

use nalgebra::Vector2;

/// `log2` of [`TILE_SIDE`].
pub const TILE_SIDE_LOG2: u32 = 5;
/// Cells along one side of a tile (32: a tile of f32 log-odds is 4 KiB, one memory page; see
/// the grid module docs for why).
pub const TILE_SIDE: i32 = 1 << TILE_SIDE_LOG2;
/// Cells in one tile.
pub const TILE_CELLS: usize = (TILE_SIDE * TILE_SIDE) as usize;
/// Largest |cell coordinate| the grid accepts (2³⁰, ±53,000 km at 5 cm): far from `i32`
/// overflow, so that margins, tile shifts and sub-cell coordinates never overflow.
pub const MAX_CELL_COORD: i64 = 1 << 30;

const TILE_MASK: i32 = TILE_SIDE - 1;

/// A cell of the grid, by integer coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default)]
pub struct CellIndex {
    /// Column: `⌊x / resolution⌋`.
    pub x: i32,
    /// Row: `⌊y / resolution⌋`.
    pub y: i32,
}

impl CellIndex {
    /// The cell at column `x`, row `y`.
    pub const fn new(x: i32, y: i32) -> Self {
        Self { x, y }
    }

    /// The tile that holds this cell.
    pub const fn tile(self) -> TileIndex {
        TileIndex { x: self.x >> TILE_SIDE_LOG2, y: self.y >> TILE_SIDE_LOG2 }
    }

    /// Row-major position of this cell within its tile's storage, in `0..TILE_CELLS`.
    pub const fn index_in_tile(self) -> usize {
        ((self.y & TILE_MASK) * TILE_SIDE + (self.x & TILE_MASK)) as usize
    }

    /// The cell `(dx, dy)` away.
    pub const fn offset(self, dx: i32, dy: i32) -> Self {
        Self { x: self.x + dx, y: self.y + dy }
    }
}

/// A tile of the grid: cells `TILE_SIDE·x ..< TILE_SIDE·(x+1)` by `TILE_SIDE·y ..< TILE_SIDE·(y+1)`.
///
/// Ordered row by row (`y`, then `x`) so that iterating a map of tiles walks the world in
/// raster order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct TileIndex {
    /// Tile column.
    pub x: i32,
    /// Tile row.
    pub y: i32,
}

impl PartialOrd for TileIndex {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for TileIndex {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        (self.y, self.x).cmp(&(other.y, other.x))
    }
}

impl TileIndex {
    /// The tile at tile column `x`, tile row `y`.
    pub const fn new(x: i32, y: i32) -> Self {
        Self { x, y }
    }

    /// The tile's lowest-indexed cell (its corner nearest −∞ on both axes).
    pub const fn min_cell(self) -> CellIndex {
        CellIndex { x: self.x << TILE_SIDE_LOG2, y: self.y << TILE_SIDE_LOG2 }
    }

    /// The cell stored at row-major position `index` (`0..TILE_CELLS`) of this tile; the inverse
    /// of [`CellIndex::index_in_tile`].
    pub const fn cell_at(self, index: usize) -> CellIndex {
        let min = self.min_cell();
        CellIndex { x: min.x + (index as i32 & TILE_MASK), y: min.y + (index as i32 >> TILE_SIDE_LOG2) }
    }

    /// The tile's cells as a rectangle.
    pub const fn rect(self) -> CellRect {
        let min = self.min_cell();
        CellRect { min, max: CellIndex { x: min.x + TILE_MASK, y: min.y + TILE_MASK } }
    }
}

/// An axis-aligned rectangle of cells, both corners included.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CellRect {
    /// Corner with the smallest coordinates (included).
    pub min: CellIndex,
    /// Corner with the largest coordinates (included).
    pub max: CellIndex,
}

impl CellRect {
    /// The rectangle spanned by two opposite corners, in either order.
    pub fn spanning(a: CellIndex, b: CellIndex) -> Self {
        Self {
            min: CellIndex { x: a.x.min(b.x), y: a.y.min(b.y) },
            max: CellIndex { x: a.x.max(b.x), y: a.y.max(b.y) },
        }
    }

    /// The smallest rectangle holding every cell, or `None` for no cells.
    pub fn bounding(cells: impl IntoIterator<Item = CellIndex>) -> Option<Self> {
        let mut cells = cells.into_iter();
        let first = cells.next()?;
        Some(cells.fold(Self { min: first, max: first }, |r, c| r.including(c)))
    }

    /// The smallest rectangle holding `self` and `cell`.
    pub fn including(self, cell: CellIndex) -> Self {
        Self {
            min: CellIndex { x: self.min.x.min(cell.x), y: self.min.y.min(cell.y) },
            max: CellIndex { x: self.max.x.max(cell.x), y: self.max.y.max(cell.y) },
        }
    }

    /// Cells per row.
    pub fn width(&self) -> usize {
        (i64::from(self.max.x) - i64::from(self.min.x) + 1) as usize
    }

    /// Rows.
    pub fn height(&self) -> usize {
        (i64::from(self.max.y) - i64::from(self.min.y) + 1) as usize
    }

    /// Number of cells.
    pub fn cell_count(&self) -> usize {
        self.width() * self.height()
    }

    /// True when `cell` lies inside (borders included).
    pub fn contains(&self, cell: CellIndex) -> bool {
        (self.min.x..=self.max.x).contains(&cell.x) && (self.min.y..=self.max.y).contains(&cell.y)
    }

    /// Row-major position of `cell` in a raster over this rectangle, or `None` outside it.
    pub fn index_of(&self, cell: CellIndex) -> Option<usize> {
        self.contains(cell).then(|| self.index_of_unchecked(cell))
    }

    /// Row-major position of a cell known to lie inside.
    pub(crate) fn index_of_unchecked(&self, cell: CellIndex) -> usize {
        (cell.y - self.min.y) as usize * self.width() + (cell.x - self.min.x) as usize
    }

    /// The cell at row-major position `index`.
    pub fn cell_at(&self, index: usize) -> CellIndex {
        let w = self.width();
        CellIndex { x: self.min.x + (index % w) as i32, y: self.min.y + (index / w) as i32 }
    }

    /// The rectangle grown by `margin` cells on every side (saturating at `i32` limits).
    pub fn expanded(&self, margin: i32) -> Self {
        Self {
            min: CellIndex { x: self.min.x.saturating_sub(margin), y: self.min.y.saturating_sub(margin) },
            max: CellIndex { x: self.max.x.saturating_add(margin), y: self.max.y.saturating_add(margin) },
        }
    }

    /// The cells in both rectangles, or `None` when they do not overlap.
    pub fn intersection(&self, other: &CellRect) -> Option<Self> {
        let min = CellIndex { x: self.min.x.max(other.min.x), y: self.min.y.max(other.min.y) };
        let max = CellIndex { x: self.max.x.min(other.max.x), y: self.max.y.min(other.max.y) };
        (min.x <= max.x && min.y <= max.y).then_some(Self { min, max })
    }

    /// Every tile that overlaps the rectangle, row by row.
    pub fn tiles(&self) -> impl Iterator<Item = TileIndex> + use<> {
        let (min, max) = (self.min.tile(), self.max.tile());
        (min.y..=max.y).flat_map(move |y| (min.x..=max.x).map(move |x| TileIndex { x, y }))
    }

    /// Every cell, row by row.
    pub fn cells(&self) -> impl Iterator<Item = CellIndex> + use<> {
        let (min, max) = (self.min, self.max);
        (min.y..=max.y).flat_map(move |y| (min.x..=max.x).map(move |x| CellIndex { x, y }))
    }
}

/// The cell holding `point_in_world` at `resolution_m`, or `None` when the point is not finite
/// or farther than [`MAX_CELL_COORD`] cells from the origin.
pub fn cell_of_point(point_in_world: &Vector2<f64>, resolution_m: f64) -> Option<CellIndex> {
    let x = (point_in_world.x / resolution_m).floor();
    let y = (point_in_world.y / resolution_m).floor();
    let limit = MAX_CELL_COORD as f64;
    // The negated comparison also rejects NaN.
    if !(x.abs() < limit && y.abs() < limit) {
        return None;
    }
    Some(CellIndex { x: x as i32, y: y as i32 })
}

/// The world position of the centre of `cell` \[m\].
pub fn cell_center(cell: CellIndex, resolution_m: f64) -> Vector2<f64> {
    Vector2::new((f64::from(cell.x) + 0.5) * resolution_m, (f64::from(cell.y) + 0.5) * resolution_m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn negative_points_floor_to_negative_cells() {
        let r = 0.05;
        let cases = [
            ((0.0, 0.0), (0, 0)),
            ((0.049, 0.051), (0, 1)),
            ((-0.01, -0.05), (-1, -1)),
            ((-0.0501, 1.0), (-2, 20)),
        ];
        for ((x, y), (cx, cy)) in cases {
            assert_eq!(cell_of_point(&Vector2::new(x, y), r), Some(CellIndex::new(cx, cy)), "({x}, {y})");
        }
        assert_eq!(cell_of_point(&Vector2::new(f64::NAN, 0.0), r), None);
        assert_eq!(cell_of_point(&Vector2::new(1e30, 0.0), r), None);
    }

    #[test]
    fn cells_and_tiles_round_trip_across_zero() {
        for y in -70..70 {
            for x in -70..70 {
                let cell = CellIndex::new(x, y);
                let tile = cell.tile();
                assert!(tile.rect().contains(cell), "{cell:?} not in its tile {tile:?}");
                assert_eq!(tile.cell_at(cell.index_in_tile()), cell);
                assert_eq!(tile.x, x.div_euclid(TILE_SIDE));
                assert_eq!(tile.y, y.div_euclid(TILE_SIDE));
            }
        }
        assert_eq!(CellIndex::new(-1, -1).index_in_tile(), TILE_CELLS - 1);
        assert_eq!(CellIndex::new(-1, -1).tile(), TileIndex::new(-1, -1));
    }

    #[test]
    fn rect_indexing_and_tiles() {
        let rect = CellRect::spanning(CellIndex::new(3, -2), CellIndex::new(-40, 33));
        assert_eq!((rect.width(), rect.height()), (44, 36));
        for (i, cell) in rect.cells().enumerate() {
            assert_eq!(rect.index_of(cell), Some(i));
            assert_eq!(rect.cell_at(i), cell);
        }
        assert_eq!(rect.index_of(CellIndex::new(4, 0)), None);
        let tiles: Vec<_> = rect.tiles().collect();
        assert_eq!(
            tiles,
            [(-2, -1), (-1, -1), (0, -1), (-2, 0), (-1, 0), (0, 0), (-2, 1), (-1, 1), (0, 1)]
                .map(|(x, y)| TileIndex::new(x, y))
        );
        let other = CellRect::spanning(CellIndex::new(0, 0), CellIndex::new(10, 10));
        assert_eq!(
            rect.intersection(&other),
            Some(CellRect::spanning(CellIndex::new(0, 0), CellIndex::new(3, 10)))
        );
        assert_eq!(rect.intersection(&CellRect::spanning(CellIndex::new(4, 0), CellIndex::new(5, 0))), None);
    }
}
