//! One square tile of the occupancy grid: [`TILE_CELLS`] log-odds values and the grid
//! revision that last changed any of them.

use super::index::{CellIndex, TILE_CELLS};
use std::fmt;

/// [`TILE_SIDE`](super::TILE_SIDE)² log-odds cells, row-major, plus a version.
///
/// `version` is the grid revision of the last write that changed a value of this tile
/// (see [`OccupancyGrid::revision`](super::OccupancyGrid::revision)); it only ever grows, so
/// a receiver that keeps the largest version it saw per tile applies each tile state once.
#[derive(Clone, PartialEq)]
pub struct Tile {
    pub(super) version: u32,
    pub(super) log_odds: [f32; TILE_CELLS],
}

impl Tile {
    /// An unobserved tile (every cell at the prior, log-odds 0) created at `version`.
    pub(super) fn unobserved(version: u32) -> Self {
        Self { version, log_odds: [0.0; TILE_CELLS] }
    }

    /// The grid revision that last changed this tile.
    pub fn version(&self) -> u32 {
        self.version
    }

    /// All cells, row-major (`CellIndex::index_in_tile` gives a cell's position).
    pub fn log_odds(&self) -> &[f32; TILE_CELLS] {
        &self.log_odds
    }

    /// Log-odds of `cell`, which must lie in this tile (only its position within a tile is used).
    pub fn get(&self, cell: CellIndex) -> f32 {
        self.log_odds[cell.index_in_tile()]
    }
}

impl fmt::Debug for Tile {
    // 1024 numbers help nobody: summarize.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let observed = self.log_odds.iter().filter(|&&l| l != 0.0).count();
        f.debug_struct("Tile").field("version", &self.version).field("observed_cells", &observed).finish()
    }
}
