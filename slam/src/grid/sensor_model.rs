//! The inverse range-sensor model and scan integration.
//!
//! Probabilistic Robotics Table 9.2 (`inverse_range_sensor_model`) assigns each cell in the
//! perceptual field, through the beam nearest to it in bearing, `l_occ` if it lies within
//! the obstacle depth `α/2` of the measured range, `l_free` if it lies closer, and the prior
//! `l_0` otherwise (beyond the reading, or outside the beam); a reading of `z_max` marks
//! nothing occupied. This module computes the same assignment by casting each beam through
//! the grid ([`CellRay`](super::CellRay)) instead of visiting every cell of the field:
//!
//! - the cell holding a hit's end point gets `l_occ` (the obstacle depth `α` is one cell);
//! - every other cell the beam passes through, from the sensor's cell on, gets `l_free`;
//! - a reading with no return frees the cells up to `range_max_m` and marks nothing occupied
//!   (the book's `r ≤ z_k` case with `z_k = z_max`);
//! - with `usable_range_m` set, a hit beyond it is treated as a no-return clipped at the usable
//!   range (long readings are the least accurate, and a small angular error sweeps a wide arc
//!   there), and no-return beams clear only up to it;
//! - as in Table 9.2, where each cell is updated once per scan, a cell crossed by several
//!   beams of one scan is updated once, and a cell that is some beam's hit is updated as
//!   occupied only (the beam nearest in bearing to a cell that holds an end point is almost
//!   always the beam that ended there; giving hits priority also keeps thin walls seen at
//!   grazing angles from being erased by their neighbours' rays).
//!
//! The once-per-scan marks live in one byte block per tile the beams cross ([`TileMarks`]),
//! filled before the grid is touched; the grid is then updated tile by tile (one map lookup
//! and at most one copy per tile). The cost follows the tiles the rays cross, not the
//! footprint's bounding box, which a few long no-return beams make far larger.

use super::error::GridError;
use super::index::{CellIndex, CellRect, TILE_CELLS, TileIndex};
use super::raster::MAX_RASTER_CELLS;
use super::raycast::{SubcellPoint, walk_cells};
use super::scan::{Reading, Scan};
use super::{OccupancyGrid, log_odds_from_probability};
use crate::geometry::Pose2;
use nalgebra::Vector2;

pub(super) const UNMARKED: u8 = 0;
pub(super) const FREE: u8 = 1;
pub(super) const OCCUPIED: u8 = 2;

/// Log-odds increments of one reading (Probabilistic Robotics Table 9.2's `l_occ`, `l_free`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InverseSensorModel {
    /// Added to the cell of a hit. Default `log(0.7 / 0.3)` ≈ 0.85.
    pub log_odds_occupied: f32,
    /// Added to each cell a beam passes through. Default `log(0.4 / 0.6)` ≈ −0.41.
    ///
    /// The defaults (p = 0.7 on a hit, 0.4 on a miss: OctoMap's laser defaults) make a hit
    /// count for about twice a miss: a cell passed by many beams of a wall seen at a grazing
    /// angle, and hit by some, stays occupied.
    pub log_odds_free: f32,
    /// Readings beyond this are treated as "no return" at this range \[m\]; `None` uses every
    /// reading up to the scan's `range_max_m`.
    pub usable_range_m: Option<f64>,
}

impl Default for InverseSensorModel {
    fn default() -> Self {
        Self {
            log_odds_occupied: log_odds_from_probability(0.7),
            log_odds_free: log_odds_from_probability(0.4),
            usable_range_m: None,
        }
    }
}

impl InverseSensorModel {
    /// Checks `log_odds_occupied > 0 > log_odds_free` (finite) and `usable_range_m > 0`.
    pub fn validate(&self) -> Result<(), GridError> {
        let invalid = |name, reason| Err(GridError::InvalidParameter { name, reason });
        if !(self.log_odds_occupied.is_finite() && self.log_odds_occupied > 0.0) {
            return invalid(
                "log_odds_occupied",
                format!("{} must be finite and > 0", self.log_odds_occupied),
            );
        }
        if !(self.log_odds_free.is_finite() && self.log_odds_free < 0.0) {
            return invalid("log_odds_free", format!("{} must be finite and < 0", self.log_odds_free));
        }
        if let Some(r) = self.usable_range_m
            && !(r.is_finite() && r > 0.0)
        {
            return invalid("usable_range_m", format!("{r} must be finite and > 0"));
        }
        Ok(())
    }
}

/// What one [`OccupancyGrid::integrate_scan`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanIntegration {
    /// The grid revision of this update.
    pub revision: u32,
    /// Beams that marked an obstacle.
    pub hits: usize,
    /// Beams that only cleared space (no return, or a hit beyond the usable range).
    pub misses: usize,
    /// Beams skipped as invalid.
    pub skipped: usize,
    /// Cells marked free or occupied (each at most once).
    pub cells_marked: usize,
    /// Tiles whose values changed.
    pub tiles_changed: usize,
}

/// A scan's once-per-scan cell marks ([`OccupancyGrid::mark_scan`]), ready to be written into
/// the grid they were computed for by [`OccupancyGrid::apply_scan_marks`].
///
/// Marking reads nothing but the grid's resolution, so every particle of a filter can mark its
/// scan first (and in parallel) and write only once every particle's scan was accepted: a
/// rejected scan then leaves every map as it was.
#[derive(Debug, Clone)]
pub struct ScanMarks {
    marks: TileMarks,
    resolution_m: f64,
    delta_by_mark: [f32; 3],
    hits: usize,
    misses: usize,
    skipped: usize,
    cells_marked: usize,
}

impl ScanMarks {
    /// The scan's footprint: every cell its beams reach, and the sensor's.
    pub fn footprint(&self) -> CellRect {
        self.marks.footprint
    }
}

/// Once-per-scan marks ([`UNMARKED`], [`FREE`], [`OCCUPIED`]) by cell, stored as one block of
/// [`TILE_CELLS`] bytes (laid out as a tile's cells) per tile that holds a marked cell: a
/// dense index over the footprint's tiles points into the blocks.
#[derive(Debug, Clone)]
pub(super) struct TileMarks {
    footprint: CellRect,
    /// The footprint's lowest tile and its width in tiles.
    tile_min: TileIndex,
    tiles_wide: usize,
    /// Per tile of the footprint, row-major: its block's position in `blocks`, or `NO_BLOCK`.
    slots: Vec<u32>,
    /// The blocks' tiles, in the order the blocks were created.
    tiles: Vec<TileIndex>,
    /// `tiles.len()` blocks of `TILE_CELLS` marks.
    blocks: Vec<u8>,
    /// The tile of the last [`Self::mark_mut`] and its block's first mark: consecutive cells of a
    /// ray are mostly in one tile, so most calls skip the slot lookup.
    last: Option<(TileIndex, usize)>,
    /// Cells with a mark other than [`UNMARKED`].
    marked: usize,
}

const NO_BLOCK: u32 = u32::MAX;

impl TileMarks {
    /// No cell of `footprint` marked.
    fn new(footprint: CellRect) -> Self {
        let (lo, hi) = (footprint.min.tile(), footprint.max.tile());
        let tiles_wide = (hi.x - lo.x + 1) as usize;
        let tiles_high = (hi.y - lo.y + 1) as usize;
        Self {
            footprint,
            tile_min: lo,
            tiles_wide,
            slots: vec![NO_BLOCK; tiles_wide * tiles_high],
            tiles: Vec::new(),
            blocks: Vec::new(),
            last: None,
            marked: 0,
        }
    }

    /// Marks `cell` (within the footprint) with `mark` unless it already holds a mark. Inlined
    /// into the ray walk, which calls it once per cell: as a call it spent more on saving and
    /// restoring registers than on marking.
    #[inline(always)]
    fn mark_if_unmarked(&mut self, cell: CellIndex, mark: u8) {
        let slot = self.mark_mut(cell);
        if *slot == UNMARKED {
            *slot = mark;
            self.marked += 1;
        }
    }

    /// The mark of `cell` (within the footprint), creating its tile's block if needed.
    #[inline(always)]
    fn mark_mut(&mut self, cell: CellIndex) -> &mut u8 {
        let tile = cell.tile();
        let first = match self.last {
            Some((last, first)) if last == tile => first,
            _ => self.enter_tile(tile),
        };
        &mut self.blocks[first + cell.index_in_tile()]
    }

    /// Makes `tile` the last one marked, creating its block if needed; returns the block's first
    /// mark. Out of line: a ray enters a tile once per tens of cells.
    #[inline(never)]
    fn enter_tile(&mut self, tile: TileIndex) -> usize {
        let slot =
            (tile.y - self.tile_min.y) as usize * self.tiles_wide + (tile.x - self.tile_min.x) as usize;
        let block = match self.slots[slot] {
            NO_BLOCK => {
                let block = self.tiles.len();
                self.slots[slot] = block as u32;
                self.tiles.push(tile);
                self.blocks.resize(self.blocks.len() + TILE_CELLS, UNMARKED);
                block
            }
            block => block as usize,
        };
        self.last = Some((tile, block * TILE_CELLS));
        block * TILE_CELLS
    }

    /// Every tile with a block and its marks, laid out as the tile's cells.
    pub(super) fn blocks(&self) -> impl Iterator<Item = (TileIndex, &[u8])> {
        self.tiles.iter().copied().zip(self.blocks.chunks_exact(TILE_CELLS))
    }
}

impl OccupancyGrid {
    /// Integrates one scan taken at `world_from_sensor` (Probabilistic Robotics Table 9.1 with
    /// the ray-cast form of Table 9.2 described in the module docs). One revision.
    /// [`Self::mark_scan`] followed by [`Self::apply_scan_marks`].
    pub fn integrate_scan(
        &mut self,
        model: &InverseSensorModel,
        world_from_sensor: &Pose2,
        scan: &Scan,
    ) -> Result<ScanIntegration, GridError> {
        let marks = self.mark_scan(model, world_from_sensor, scan)?;
        self.apply_scan_marks(&marks)
    }

    /// The cells one scan taken at `world_from_sensor` marks free or occupied (module docs),
    /// without writing them: every check of [`Self::integrate_scan`] but the revision's.
    pub fn mark_scan(
        &self,
        model: &InverseSensorModel,
        world_from_sensor: &Pose2,
        scan: &Scan,
    ) -> Result<ScanMarks, GridError> {
        model.validate()?;
        scan.validate()?;
        let resolution = self.config.resolution_m;
        let out_of_bounds = |what, p: Vector2<f64>| GridError::OutOfBounds { what, x_m: p.x, y_m: p.y };
        let origin_m = world_from_sensor.translation();
        if !world_from_sensor.theta.is_finite() {
            return Err(out_of_bounds("world_from_sensor (theta not finite)", origin_m));
        }
        let origin = SubcellPoint::from_world(&origin_m, resolution)
            .ok_or_else(|| out_of_bounds("world_from_sensor", origin_m))?;
        let usable_m = model.usable_range_m.unwrap_or(f64::INFINITY);

        // Each valid beam as (end point, ends in a hit).
        let mut beams = Vec::with_capacity(scan.ranges_m.len());
        let mut skipped = 0;
        for (angle, reading) in scan.beams() {
            let (reach_m, hit) = match reading {
                Reading::Hit(r) if r <= usable_m => (r, true),
                Reading::Hit(_) => (usable_m, false),
                Reading::NoReturn => (scan.range_max_m.min(usable_m), false),
                Reading::Invalid => {
                    skipped += 1;
                    continue;
                }
            };
            let (s, c) = (world_from_sensor.theta + angle).sin_cos();
            let end_m = origin_m + Vector2::new(c, s) * reach_m;
            let end = SubcellPoint::from_world(&end_m, resolution)
                .ok_or_else(|| out_of_bounds("beam end point", end_m))?;
            beams.push((end, hit));
        }

        let footprint = beams
            .iter()
            .fold(CellRect::spanning(origin.cell(), origin.cell()), |r, (end, _)| r.including(end.cell()));
        // The same bound as a dense raster over the footprint: a footprint this large is a
        // range reading of kilometres, an input error.
        if footprint.width().checked_mul(footprint.height()).is_none_or(|n| n > MAX_RASTER_CELLS) {
            return Err(GridError::RegionTooLarge {
                what: "scan footprint",
                width: footprint.width(),
                height: footprint.height(),
                max: MAX_RASTER_CELLS,
            });
        }
        let mut marks = TileMarks::new(footprint);

        // Hits first, so that no ray of this scan frees a cell another beam ended in.
        for (end, _) in beams.iter().filter(|(_, hit)| *hit) {
            marks.mark_if_unmarked(end.cell(), OCCUPIED);
        }
        for &(end, hit) in &beams {
            let end_cell = end.cell();
            walk_cells(origin, end, |cell| {
                if hit && cell == end_cell {
                    return false;
                }
                marks.mark_if_unmarked(cell, FREE);
                true
            });
        }
        let cells_marked = marks.marked;
        let hits = beams.iter().filter(|(_, hit)| *hit).count();

        Ok(ScanMarks {
            marks,
            resolution_m: resolution,
            delta_by_mark: [0.0, model.log_odds_free, model.log_odds_occupied],
            hits,
            misses: beams.len() - hits,
            skipped,
            cells_marked,
        })
    }

    /// Writes a scan's marks ([`Self::mark_scan`]) into the grid: one revision. Fails, writing
    /// nothing, only when the marks were made for another resolution or the revisions are
    /// exhausted ([`Self::can_write`] says beforehand whether they are).
    pub fn apply_scan_marks(&mut self, marks: &ScanMarks) -> Result<ScanIntegration, GridError> {
        if marks.resolution_m != self.config.resolution_m {
            return Err(GridError::InvalidParameter {
                name: "scan marks",
                reason: format!(
                    "made for a {} m grid, applied to a {} m one",
                    marks.resolution_m, self.config.resolution_m
                ),
            });
        }
        let revision = self.next_revision()?;
        let tiles_changed = self.apply_marks(&marks.marks, &marks.delta_by_mark, revision);
        self.revision = revision;
        Ok(ScanIntegration {
            revision,
            hits: marks.hits,
            misses: marks.misses,
            skipped: marks.skipped,
            cells_marked: marks.cells_marked,
            tiles_changed,
        })
    }
}
