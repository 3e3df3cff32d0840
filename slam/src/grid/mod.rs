//! Occupancy grid maps: log-odds cells in copy-on-write tiles, exact ray traversal, the
//! inverse range-sensor model, and the likelihood field.
//!
//! # The estimate per cell
//! Each cell is a binary Bayes filter over "occupied", kept in log-odds
//! `l = log(p / (1 − p))`, so that a measurement update is an addition (Elfes and Moravec
//! 1985/88; Probabilistic Robotics Table 9.1; the "Occupancy Grid Maps: Many Binary Bayes
//! filters" slide of `../shared/seeds/000_*.txt`):
//! `l_t = l_{t−1} + inverse_sensor_model(m_i, x_t, z_t) − l_0`, with the prior `l_0 = 0`
//! (p = 0.5), so the last term vanishes. Values are clamped to `[log_odds_min, log_odds_max]`
//! (OctoMap's clamping policy, Hornung et al., Autonomous Robots 2013; see [`GridConfig`]).
//!
//! # Storage
//! The world is cut into square tiles of [`TILE_SIDE`]² cells, kept in a map keyed by tile
//! coordinates that grows as the robot explores (nothing is allocated for unseen space).
//! Each tile sits behind an [`Arc`]: cloning a grid copies one pointer per tile, and a write
//! copies only the tile it changes, and only if no other grid still shares it
//! ([`Arc::make_mut`]). A grid Rao-Blackwellized particle filter clones particle maps at
//! every resampling; the particles then share every tile none of them has changed since. A
//! storage token, shared by clones until one of them creates or copies a tile, says so without
//! walking the tiles ([`OccupancyGrid::shares_storage_with`]).
//!
//! Tile side 32 (32 × 32 f32 = 4 KiB, one page; 1.6 m at 5 cm): a scan touches a region of
//! tiles whose area is set by the sensor range, and a copy-on-write copies whole tiles, so
//! smaller tiles copy less around thin features (a corridor seen end to end touches a strip
//! of tiles, not a square) and give finer-grained change sets to publish. Smaller still
//! (16², 1 KiB) would quadruple the map lookups per ray (one per tile crossed) and the
//! per-tile bookkeeping for a gain only in the thinnest cases.
//!
//! The map is a `BTreeMap`, not a `HashMap`: iteration (and so everything derived from it,
//! such as the list of changed tiles) is in a fixed order on every run and machine, and a
//! scan update looks tiles up once per tile, not per cell, so the O(log n) lookup is not hot.
//!
//! # Versions
//! The grid counts its writes: [`OccupancyGrid::revision`] is incremented by every mutating
//! call, and every tile records the revision of the last call that changed one of its values
//! ([`Tile::version`]). A tile touched by a scan whose values did not change (cells already
//! at a clamp) keeps its version and is not copied, so a robot standing still in a mapped
//! room republishes nothing. [`OccupancyGrid::tiles_changed_since`] lists the tiles changed
//! after a given revision: a publisher keeps the revision it last published and sends those.

mod agreement;
pub(crate) mod distance;
mod error;
mod index;
mod likelihood;
mod raster;
mod raycast;
mod scan;
mod sensor_model;
mod tile;

pub use agreement::{OCCUPIED_PROBABILITY, OccupiedAgreement, occupied_agreement};
pub use distance::{LikelihoodField, NearestObstacleSearch, ObstacleDistance};
pub use error::GridError;
pub use index::{
    CellIndex, CellRect, MAX_CELL_COORD, TILE_CELLS, TILE_SIDE, TileIndex, cell_center, cell_of_point,
};
pub use likelihood::{LikelihoodFieldModel, scan_log_likelihood};
pub use raster::{MAX_RASTER_CELLS, Raster};
pub use raycast::{CellRay, SUBCELLS_PER_CELL, SubcellPoint};
pub use scan::{Reading, Scan};
pub use sensor_model::{InverseSensorModel, ScanIntegration, ScanMarks};
pub use tile::Tile;

use nalgebra::Vector2;
use std::collections::BTreeMap;
use std::sync::Arc;

/// Resolution and clamping of a grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridConfig {
    /// Side of a cell \[m\]. Default 0.05 (the resolution at which Grisetti et al.'s grid RBPF
    /// scan-matches, per the CSE-571 notes in `../shared/seeds/003_*.txt`).
    pub resolution_m: f64,
    /// Lower clamp of the log-odds. Default −2.0 (p ≈ 0.12).
    pub log_odds_min: f32,
    /// Upper clamp of the log-odds. Default 3.5 (p ≈ 0.97).
    ///
    /// The clamps (OctoMap's defaults) bound how much evidence a cell can accumulate, so that
    /// the map can follow a changing world: with the default sensor model a saturated
    /// obstacle is cleared by ⌈3.5 / 0.4⌉ = 9 misses, and saturated free space takes
    /// ⌈2.0 / 0.85⌉ = 3 hits to turn occupied (p > 0.5) again — asymmetric on purpose, a new
    /// obstacle should appear faster than an old one fades.
    pub log_odds_max: f32,
}

impl Default for GridConfig {
    fn default() -> Self {
        Self { resolution_m: 0.05, log_odds_min: -2.0, log_odds_max: 3.5 }
    }
}

impl GridConfig {
    /// Checks `resolution_m > 0` and `log_odds_min < 0 < log_odds_max`, all finite.
    pub fn validate(&self) -> Result<(), GridError> {
        let invalid = |name, reason| Err(GridError::InvalidParameter { name, reason });
        if !(self.resolution_m.is_finite() && self.resolution_m > 0.0) {
            return invalid("resolution_m", format!("{} must be finite and > 0", self.resolution_m));
        }
        if !(self.log_odds_min.is_finite() && self.log_odds_min < 0.0) {
            return invalid("log_odds_min", format!("{} must be finite and < 0", self.log_odds_min));
        }
        if !(self.log_odds_max.is_finite() && self.log_odds_max > 0.0) {
            return invalid("log_odds_max", format!("{} must be finite and > 0", self.log_odds_max));
        }
        Ok(())
    }
}

/// `p = 1 − 1 / (1 + e^l)`: the occupancy probability of a log-odds value.
pub fn probability_from_log_odds(log_odds: f32) -> f32 {
    1.0 - 1.0 / (1.0 + log_odds.exp())
}

/// `l = log(p / (1 − p))`: the log-odds of a probability in (0, 1).
pub fn log_odds_from_probability(probability: f32) -> f32 {
    (probability / (1.0 - probability)).ln()
}

/// A 2D occupancy grid in log-odds, stored in copy-on-write tiles. See the module docs.
#[derive(Debug, Clone)]
pub struct OccupancyGrid {
    config: GridConfig,
    tiles: BTreeMap<TileIndex, Arc<Tile>>,
    revision: u32,
    /// Shared by grids cloned from one another for as long as none of them changes a tile: a
    /// grid that creates or copies a tile while its token is shared takes a new one. So grids
    /// with the same token hold the same storage for every tile, known without walking them
    /// ([`Self::shares_storage_with`]).
    storage: Arc<()>,
}

impl OccupancyGrid {
    /// An empty grid (every cell at the prior, p = 0.5) at revision 0.
    pub fn new(config: GridConfig) -> Result<Self, GridError> {
        config.validate()?;
        Ok(Self { config, tiles: BTreeMap::new(), revision: 0, storage: Arc::new(()) })
    }

    /// A grid holding the given tiles' log-odds (each clamped to the config's range), at
    /// revision 1 (0 if there are none): how a grid received tile by tile (the server's copy
    /// of a robot's map) becomes one the scan matcher can search. A tile given twice keeps the
    /// last copy; a non-finite value is an error naming its cell.
    pub fn from_tiles(
        config: GridConfig,
        tiles: impl IntoIterator<Item = (TileIndex, [f32; TILE_CELLS])>,
    ) -> Result<Self, GridError> {
        let mut grid = Self::new(config)?;
        let (l_min, l_max) = (config.log_odds_min, config.log_odds_max);
        for (index, mut log_odds) in tiles {
            let side = i64::from(TILE_SIDE);
            let (x, y) = (i64::from(index.x) * side, i64::from(index.y) * side);
            if x.abs() >= MAX_CELL_COORD || y.abs() >= MAX_CELL_COORD {
                return Err(GridError::OutOfBounds {
                    what: "tile",
                    x_m: x as f64 * config.resolution_m,
                    y_m: y as f64 * config.resolution_m,
                });
            }
            for (k, l) in log_odds.iter_mut().enumerate() {
                if !l.is_finite() {
                    return Err(GridError::InvalidParameter {
                        name: "log-odds",
                        reason: format!("{l} at {:?}", index.cell_at(k)),
                    });
                }
                *l = l.clamp(l_min, l_max);
            }
            grid.tiles.insert(index, Arc::new(Tile { version: 1, log_odds }));
        }
        grid.revision = u32::from(!grid.tiles.is_empty());
        Ok(grid)
    }

    /// The grid's resolution and clamps.
    pub fn config(&self) -> &GridConfig {
        &self.config
    }

    /// Side of a cell \[m\].
    pub fn resolution_m(&self) -> f64 {
        self.config.resolution_m
    }

    /// The number of mutating calls so far (0 for a new grid).
    pub fn revision(&self) -> u32 {
        self.revision
    }

    /// The cell holding `point_in_world`.
    pub fn cell_of(&self, point_in_world: &Vector2<f64>) -> Result<CellIndex, GridError> {
        cell_of_point(point_in_world, self.config.resolution_m).ok_or(GridError::OutOfBounds {
            what: "point",
            x_m: point_in_world.x,
            y_m: point_in_world.y,
        })
    }

    /// The centre of `cell` in the world frame \[m\].
    pub fn cell_center(&self, cell: CellIndex) -> Vector2<f64> {
        cell_center(cell, self.config.resolution_m)
    }

    /// The square of cells within `half_width_m` of `center_in_world` on each axis.
    pub fn rect_around(
        &self,
        center_in_world: &Vector2<f64>,
        half_width_m: f64,
    ) -> Result<CellRect, GridError> {
        if !(half_width_m.is_finite() && half_width_m >= 0.0) {
            return Err(GridError::InvalidParameter {
                name: "half_width_m",
                reason: format!("{half_width_m} must be finite and >= 0"),
            });
        }
        let half = Vector2::new(half_width_m, half_width_m);
        let min = self.cell_of(&(center_in_world - half))?;
        let max = self.cell_of(&(center_in_world + half))?;
        Ok(CellRect { min, max })
    }

    /// Log-odds of `cell` (0, the prior, where nothing was observed).
    pub fn log_odds(&self, cell: CellIndex) -> f32 {
        self.tiles.get(&cell.tile()).map_or(0.0, |t| t.get(cell))
    }

    /// Occupancy probability of `cell` (0.5 where nothing was observed).
    pub fn probability(&self, cell: CellIndex) -> f32 {
        probability_from_log_odds(self.log_odds(cell))
    }

    /// The tile `index`, if anything in it was ever written.
    pub fn tile(&self, index: TileIndex) -> Option<&Tile> {
        self.tiles.get(&index).map(|t| &**t)
    }

    /// A handle on tile `index`'s current storage. What it points to never changes: the grid
    /// copies a shared tile before writing to it ([`Arc::make_mut`]), and a handle shares it.
    /// So two handles for which [`Arc::ptr_eq`] holds have the same contents, which a publisher
    /// can check without comparing 1024 cells.
    pub fn shared_tile(&self, index: TileIndex) -> Option<Arc<Tile>> {
        self.tiles.get(&index).cloned()
    }

    /// Whether tile `index`'s current storage is `storage` (a handle from [`Self::shared_tile`]),
    /// without taking a handle of it.
    pub fn holds_tile_storage(&self, index: TileIndex, storage: &Arc<Tile>) -> bool {
        self.tiles.get(&index).is_some_and(|tile| Arc::ptr_eq(tile, storage))
    }

    /// Every allocated tile, row by row.
    pub fn tiles(&self) -> impl Iterator<Item = (TileIndex, &Tile)> {
        self.tiles.iter().map(|(&i, t)| (i, &**t))
    }

    /// Number of allocated tiles.
    pub fn tile_count(&self) -> usize {
        self.tiles.len()
    }

    /// The tiles changed by a write after `revision` (`version > revision`), row by row.
    /// `tiles_changed_since(0)` is every tile.
    pub fn tiles_changed_since(&self, revision: u32) -> impl Iterator<Item = (TileIndex, &Tile)> {
        self.tiles().filter(move |(_, t)| t.version > revision)
    }

    /// True when both grids hold the very same storage for tile `index` (neither has written
    /// to it since one was cloned from the other), or neither has the tile.
    pub fn shares_tile_with(&self, other: &OccupancyGrid, index: TileIndex) -> bool {
        match (self.tiles.get(&index), other.tiles.get(&index)) {
            (Some(a), Some(b)) => Arc::ptr_eq(a, b),
            (None, None) => true,
            _ => false,
        }
    }

    /// True when both grids hold the very same storage for every tile (neither has written to
    /// any since one was cloned from the other): they are equal in every cell and revision.
    pub fn shares_storage_with(&self, other: &OccupancyGrid) -> bool {
        self.revision == other.revision
            && self.config == other.config
            && (Arc::ptr_eq(&self.storage, &other.storage)
                || self.tiles.len() == other.tiles.len()
                    && self
                        .tiles
                        .iter()
                        .zip(&other.tiles)
                        .all(|((i, a), (j, b))| i == j && Arc::ptr_eq(a, b)))
    }

    /// Tile `index` for writing at `revision`: created if absent, copied if shared, stamped with
    /// `revision`. Takes a new storage token if this grid's is shared.
    fn tile_for_write(&mut self, index: TileIndex, revision: u32) -> &mut Tile {
        if Arc::get_mut(&mut self.storage).is_none() {
            self.storage = Arc::new(());
        }
        let arc = self.tiles.entry(index).or_insert_with(|| Arc::new(Tile::unobserved(revision)));
        let tile = Arc::make_mut(arc);
        tile.version = revision;
        tile
    }

    /// Adds each `(cell, Δl)` to the cell's log-odds, clamping after each addition; one
    /// revision for the whole call. Returns the new revision.
    pub fn add_log_odds(&mut self, updates: &[(CellIndex, f32)]) -> Result<u32, GridError> {
        for &(cell, delta) in updates {
            if !delta.is_finite() {
                return Err(GridError::InvalidParameter {
                    name: "log-odds delta",
                    reason: format!("{delta} at {cell:?}"),
                });
            }
            if i64::from(cell.x).abs() >= MAX_CELL_COORD || i64::from(cell.y).abs() >= MAX_CELL_COORD {
                return Err(GridError::OutOfBounds {
                    what: "cell",
                    x_m: f64::from(cell.x) * self.config.resolution_m,
                    y_m: f64::from(cell.y) * self.config.resolution_m,
                });
            }
        }
        let revision = self.next_revision()?;
        let (l_min, l_max) = (self.config.log_odds_min, self.config.log_odds_max);
        for &(cell, delta) in updates {
            let old = self.log_odds(cell);
            let new = (old + delta).clamp(l_min, l_max);
            if new != old {
                self.tile_for_write(cell.tile(), revision).log_odds[cell.index_in_tile()] = new;
            }
        }
        self.revision = revision;
        Ok(revision)
    }

    /// The log-odds of every cell of `rect` (0 where unobserved), read tile by tile.
    pub fn log_odds_raster(&self, rect: CellRect) -> Result<Raster<f32>, GridError> {
        self.raster_of(rect, "log-odds raster", |l| l)
    }

    /// Whether each cell of `rect` has log-odds `> occupied_log_odds` (unobserved cells have 0).
    pub fn occupancy_raster(
        &self,
        rect: CellRect,
        occupied_log_odds: f32,
    ) -> Result<Raster<bool>, GridError> {
        self.raster_of(rect, "occupancy raster", |l| l > occupied_log_odds)
    }

    /// `f(log-odds)` for every cell of `rect`, read tile by tile.
    fn raster_of<T: Copy>(
        &self,
        rect: CellRect,
        what: &'static str,
        f: impl Fn(f32) -> T,
    ) -> Result<Raster<T>, GridError> {
        let mut raster = Raster::filled(rect, f(0.0)).ok_or(GridError::RegionTooLarge {
            what,
            width: rect.width(),
            height: rect.height(),
            max: MAX_RASTER_CELLS,
        })?;
        fill_from_tiles(&self.tiles, &mut raster, f);
        Ok(raster)
    }

    /// Whether one more write can be made: `Err` once the revisions are exhausted, the only way
    /// a write of valid input fails.
    pub fn can_write(&self) -> Result<(), GridError> {
        self.next_revision().map(|_| ())
    }

    /// The revision the next write will carry, or an error before anything is written.
    fn next_revision(&self) -> Result<u32, GridError> {
        self.revision.checked_add(1).ok_or(GridError::RevisionExhausted(self.revision))
    }

    /// Adds `delta_by_mark[mark]` to every marked cell of `marks`, clamped, tile by tile. A tile
    /// is created, copied (if shared) and stamped with `revision` only when one of its values
    /// actually changes. Returns the tiles changed.
    fn apply_marks(
        &mut self,
        marks: &sensor_model::TileMarks,
        delta_by_mark: &[f32; 3],
        revision: u32,
    ) -> usize {
        let clamps = (self.config.log_odds_min, self.config.log_odds_max);
        let mut tiles_changed = 0;
        for (tile_index, block) in marks.blocks() {
            // A read-only pass first, so that an unchanged tile is neither created nor copied.
            let changes = match self.tiles.get(&tile_index) {
                Some(tile) => marks_change(block, &tile.log_odds, delta_by_mark, clamps),
                None => marks_change(block, &[0.0; TILE_CELLS], delta_by_mark, clamps),
            };
            if !changes {
                continue;
            }
            let tile = self.tile_for_write(tile_index, revision);
            write_marks(block, &mut tile.log_odds, delta_by_mark, clamps);
            tiles_changed += 1;
        }
        tiles_changed
    }
}

/// Writes `f(log-odds)` of every allocated cell of `raster`'s rect into it, tile row by tile row
/// (cells of absent tiles keep what `raster` holds). Also compiled for AVX2 and picked at run
/// time: the occupancy raster under every matcher table reads ≈ 80,000 cells per plan.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn fill_from_tiles<T: Copy>(
    tiles: &BTreeMap<TileIndex, Arc<Tile>>,
    raster: &mut Raster<T>,
    f: impl Fn(f32) -> T,
) {
    let rect = raster.rect();
    for tile_index in rect.tiles() {
        let Some(tile) = tiles.get(&tile_index) else { continue };
        let part = tile_index.rect().intersection(&rect).expect("rect.tiles() overlap rect");
        let run = part.width();
        for y in part.min.y..=part.max.y {
            let from = CellIndex::new(part.min.x, y);
            let src = &tile.log_odds[from.index_in_tile()..][..run];
            let dst = &mut raster.values_mut()[rect.index_of_unchecked(from)..][..run];
            for (d, &l) in dst.iter_mut().zip(src) {
                *d = f(l);
            }
        }
    }
}

/// `clamp(old + delta)` for a marked cell, `delta` the free or the occupied one of `deltas` by its
/// mark ([`sensor_model::FREE`] or [`sensor_model::OCCUPIED`]), `old` for an unmarked one: what a
/// scan's marks make of one cell. Selects rather than branches, so that the loops below vectorize
/// (the unmarked case keeps `old` itself, not `old + 0`, which would turn −0 into +0). The two
/// deltas come as values, not as the table `delta_by_mark`: a read of the table by mark compiled
/// to one scalar load per cell even in the vector loop.
#[inline(always)]
fn marked_value(old: f32, mark: u8, (free, occupied): (f32, f32), (l_min, l_max): (f32, f32)) -> f32 {
    let delta = if mark == sensor_model::OCCUPIED { occupied } else { free };
    let new = (old + delta).clamp(l_min, l_max);
    if mark == sensor_model::UNMARKED { old } else { new }
}

/// The free and the occupied entries of a scan's `delta_by_mark`.
fn mark_deltas(delta_by_mark: &[f32; 3]) -> (f32, f32) {
    (delta_by_mark[usize::from(sensor_model::FREE)], delta_by_mark[usize::from(sensor_model::OCCUPIED)])
}

/// Whether `block`'s marks change any value of `log_odds` ([`marked_value`]). In runs of 64
/// cells without an early exit inside a run, so that each run vectorizes; also compiled for AVX2
/// and picked at run time (the same IEEE additions and compares either way).
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn marks_change(
    block: &[u8],
    log_odds: &[f32; TILE_CELLS],
    delta_by_mark: &[f32; 3],
    clamps: (f32, f32),
) -> bool {
    let deltas = mark_deltas(delta_by_mark);
    block.chunks(64).zip(log_odds.chunks(64)).any(|(marks, old)| {
        marks
            .iter()
            .zip(old)
            .fold(false, |changed, (&mark, &old)| changed | (marked_value(old, mark, deltas, clamps) != old))
    })
}

/// Writes `block`'s marks into `log_odds` ([`marked_value`]); also compiled for AVX2 and picked
/// at run time.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn write_marks(block: &[u8], log_odds: &mut [f32; TILE_CELLS], delta_by_mark: &[f32; 3], clamps: (f32, f32)) {
    let deltas = mark_deltas(delta_by_mark);
    for (cell, &mark) in log_odds.iter_mut().zip(block) {
        *cell = marked_value(*cell, mark, deltas, clamps);
    }
}
