//! The fused occupancy grid, sans-IO: every robot's latest copy of each tile, and the merged
//! grid computed from them. Owned by [`ServerCore`](crate::core::ServerCore), which decides
//! what to apply (epochs, validation); this module keeps the tiles and does the fusion.
//!
//! # State: last writer wins per (robot, tile)
//! For each robot and tile the store keeps the copy with the largest `(version, seq)`
//! (lexicographic; `version` is the tile's own update counter in the robot's epoch, `seq`
//! the message's sequence number, which breaks ties between re-sends). A copy with a smaller
//! or equal `(version, seq)` is *stale*: ignored and counted, not an error. A robot's new
//! epoch discards all its tiles ([`GridStore::discard_robot`]). The stored state is thus a
//! function of the *set* of messages received, whatever their order or multiplicity.
//!
//! # Fusion: sum of log-odds, clamped
//! A merged cell is `clamp(Σ_r q_r, −128, 127)` over the robots `r` holding the tile, in
//! quantized log-odds (1/16 steps, see [`fleetmap_proto::grid`]). Each robot's map is independent
//! evidence about the cell (its own scans, prior 0), so independent evidence adds in
//! log-odds; each robot contributes its latest state exactly once, so nothing is double
//! counted; the clamp keeps merged cells in the same range as a robot's and bounds
//! over-confidence. The sum is over integers, so it is exact and does not depend on the
//! order robots are summed in: the merged grid is bit-identical for every delivery order.
//!
//! Fusion is incremental: applying a tile marks only that tile dirty; [`GridStore::snapshot`]
//! recomputes the dirty merged tiles (a sum over the robots holding the tile) and publishes
//! an immutable [`GridSnapshot`] whose tiles are shared (`Arc`) with the store and with
//! earlier snapshots.

use std::collections::BTreeMap;
use std::sync::Arc;

use fleetmap_proto::{GRID_TILE_CELL_COUNT, GRID_TILE_CELLS, TileCells};

/// A tile's coordinates `(tile_x, tile_y)`.
pub type TileKey = (i32, i32);

/// Smallest merged cell value (quantized log-odds): `i8::MIN`, −8 log-odds.
pub const MERGED_MIN_Q: i32 = i8::MIN as i32;

/// Largest merged cell value (quantized log-odds): `i8::MAX`, 7.9375 log-odds.
pub const MERGED_MAX_Q: i32 = i8::MAX as i32;

/// The merged value of cells `q_r` of several robots: their sum, clamped.
pub fn merge_cell(values: impl IntoIterator<Item = i8>) -> i8 {
    let sum: i32 = values.into_iter().map(i32::from).sum();
    sum.clamp(MERGED_MIN_Q, MERGED_MAX_Q) as i8
}

/// Smallest tile-aligned rectangle holding a set of tiles: tiles `x0..=x1` × `y0..=y1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TileBounds {
    /// Smallest `tile_x`.
    pub x0: i32,
    /// Smallest `tile_y`.
    pub y0: i32,
    /// Largest `tile_x`.
    pub x1: i32,
    /// Largest `tile_y`.
    pub y1: i32,
}

impl TileBounds {
    /// The bounds of `keys` (`None` if there are none).
    pub fn of<'k>(keys: impl IntoIterator<Item = &'k TileKey>) -> Option<Self> {
        keys.into_iter().fold(None, |bounds, &(x, y)| {
            Some(match bounds {
                None => Self { x0: x, y0: y, x1: x, y1: y },
                Some(b) => Self { x0: b.x0.min(x), y0: b.y0.min(y), x1: b.x1.max(x), y1: b.y1.max(y) },
            })
        })
    }

    /// The same rectangle in global cells, `[x0, x1) × [y0, y1)`.
    pub fn cells(&self) -> [i64; 4] {
        let n = GRID_TILE_CELLS as i64;
        [
            i64::from(self.x0) * n,
            i64::from(self.y0) * n,
            (i64::from(self.x1) + 1) * n,
            (i64::from(self.y1) + 1) * n,
        ]
    }
}

/// One layer of tiles (the merged grid, or one robot's), immutable.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Layer {
    /// The tiles by coordinates.
    pub tiles: BTreeMap<TileKey, Arc<TileCells>>,
    /// Their bounds (`None` when there are no tiles).
    pub bounds: Option<TileBounds>,
}

impl Layer {
    fn new(tiles: BTreeMap<TileKey, Arc<TileCells>>) -> Self {
        let bounds = TileBounds::of(tiles.keys());
        Self { tiles, bounds }
    }
}

/// An immutable published state of the grid, served by the `/api/v1/grid*` endpoints.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GridSnapshot {
    /// Grid version: increases by one whenever the tiles changed since the last snapshot
    /// (0: no tile yet).
    pub version: u64,
    /// The fleet's cell size \[mm\], fixed by the configuration or the first grid message.
    pub resolution_mm: Option<u16>,
    /// The merged grid.
    pub merged: Arc<Layer>,
    /// Each robot's own layer, by robot id (robots that sent grid messages).
    pub robots: BTreeMap<String, Arc<Layer>>,
}

/// What [`GridStore::apply_tile`] did with a tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TileOutcome {
    /// Stored: the robot had no copy, or an older one.
    Applied,
    /// Not newer than the stored copy: ignored.
    Stale,
}

/// One robot's copy of a tile.
#[derive(Debug, Clone)]
struct RobotTile {
    version: u32,
    seq: u64,
    cells: Arc<TileCells>,
}

/// One robot's tiles.
#[derive(Debug, Clone)]
struct RobotGrid {
    id: String,
    tiles: BTreeMap<TileKey, RobotTile>,
    /// The published layer, `None` when the tiles changed since.
    layer: Option<Arc<Layer>>,
}

/// A merged tile: which robots hold it, and its sum.
#[derive(Debug, Clone)]
struct MergedSlot {
    /// Robot indices, ascending.
    robots: Vec<u32>,
    cells: Arc<TileCells>,
    dirty: bool,
}

/// Every robot's tiles and the merged grid. See the [module docs](self).
#[derive(Debug, Default)]
pub struct GridStore {
    resolution_mm: Option<u16>,
    /// Indexed like `ServerCore`'s robots; `None` for robots that never sent a tile.
    robots: Vec<Option<RobotGrid>>,
    merged: BTreeMap<TileKey, MergedSlot>,
    dirty: Vec<TileKey>,
    changed: bool,
    snapshot: Arc<GridSnapshot>,
    /// Robots whose tiles are kept in their own layer only, not merged (robots whose frame
    /// is not the world frame; see [`Self::exclude_from_merge`]).
    unmerged: std::collections::BTreeSet<u32>,
}

impl GridStore {
    /// An empty store; `resolution_mm` fixes the fleet's cell size up front (else the first
    /// grid message does).
    pub fn new(resolution_mm: Option<u16>) -> Self {
        let snapshot = Arc::new(GridSnapshot { resolution_mm, ..GridSnapshot::default() });
        Self { resolution_mm, snapshot, ..Self::default() }
    }

    /// The fleet's cell size, if fixed yet.
    pub fn resolution_mm(&self) -> Option<u16> {
        self.resolution_mm
    }

    /// Fixes the fleet's cell size if it is not yet; the caller has checked that
    /// `resolution_mm` matches when it is.
    pub fn fix_resolution(&mut self, resolution_mm: u16) {
        if self.resolution_mm.is_none() {
            self.resolution_mm = Some(resolution_mm);
            self.changed = true;
        }
    }

    /// Keeps robot `robot`'s tiles out of the merged grid (its own layer still has them). Call
    /// it before the robot's first tile.
    pub fn exclude_from_merge(&mut self, robot: u32) {
        self.unmerged.insert(robot);
    }

    /// Tiles robot `robot` holds.
    pub fn robot_tile_count(&self, robot: u32) -> usize {
        self.robot(robot).map_or(0, |r| r.tiles.len())
    }

    /// Whether robot `robot` holds tile `key`.
    pub fn robot_has_tile(&self, robot: u32, key: TileKey) -> bool {
        self.robot(robot).is_some_and(|r| r.tiles.contains_key(&key))
    }

    /// Robot `robot`'s copy of tile `key`: its `(version, seq)` and cells.
    pub fn robot_tile(&self, robot: u32, key: TileKey) -> Option<((u32, u64), &TileCells)> {
        let tile = self.robot(robot)?.tiles.get(&key)?;
        Some(((tile.version, tile.seq), &tile.cells))
    }

    /// Every tile of robot `robot`: coordinates, `(version, seq)` and cells, by coordinates.
    pub fn robot_tiles(&self, robot: u32) -> impl Iterator<Item = (TileKey, (u32, u64), &TileCells)> {
        self.robot(robot)
            .into_iter()
            .flat_map(|r| r.tiles.iter().map(|(&key, t)| (key, (t.version, t.seq), &*t.cells)))
    }

    fn robot(&self, robot: u32) -> Option<&RobotGrid> {
        self.robots.get(robot as usize).and_then(Option::as_ref)
    }

    /// Stores `cells` as robot `robot`'s (id `robot_id`) copy of tile `key` if `(version,
    /// seq)` is newer than its stored copy.
    pub fn apply_tile(
        &mut self,
        robot: u32,
        robot_id: &str,
        key: TileKey,
        (version, seq): (u32, u64),
        cells: TileCells,
    ) -> TileOutcome {
        let index = robot as usize;
        if self.robots.len() <= index {
            self.robots.resize_with(index + 1, || None);
        }
        let state = self.robots[index].get_or_insert_with(|| RobotGrid {
            id: robot_id.to_owned(),
            tiles: BTreeMap::new(),
            layer: None,
        });
        let content_changed = match state.tiles.get_mut(&key) {
            Some(old) if (version, seq) <= (old.version, old.seq) => return TileOutcome::Stale,
            Some(old) => {
                let changed = *old.cells != cells;
                (old.version, old.seq) = (version, seq);
                if changed {
                    old.cells = Arc::new(cells);
                }
                changed
            }
            None => {
                state.tiles.insert(key, RobotTile { version, seq, cells: Arc::new(cells) });
                if self.unmerged.contains(&robot) {
                    state.layer = None;
                    self.changed = true;
                    return TileOutcome::Applied;
                }
                let slot = self.merged.entry(key).or_insert_with(|| MergedSlot {
                    robots: Vec::new(),
                    cells: Arc::new([0; GRID_TILE_CELL_COUNT]),
                    dirty: false,
                });
                if let Err(i) = slot.robots.binary_search(&robot) {
                    slot.robots.insert(i, robot);
                }
                true
            }
        };
        if content_changed {
            state.layer = None;
            self.mark_dirty(key);
        }
        TileOutcome::Applied
    }

    /// Removes every tile of robot `robot` (its new epoch).
    pub fn discard_robot(&mut self, robot: u32) {
        let Some(Some(state)) = self.robots.get_mut(robot as usize) else { return };
        if state.tiles.is_empty() {
            return;
        }
        let tiles = std::mem::take(&mut state.tiles);
        state.layer = None;
        for key in tiles.into_keys() {
            if let Some(slot) = self.merged.get_mut(&key) {
                slot.robots.retain(|&r| r != robot);
            }
            self.mark_dirty(key);
        }
    }

    fn mark_dirty(&mut self, key: TileKey) {
        self.changed = true;
        if let Some(slot) = self.merged.get_mut(&key)
            && !slot.dirty
        {
            slot.dirty = true;
            self.dirty.push(key);
        }
    }

    /// Recomputes every dirty merged tile from the robots' copies.
    fn refresh(&mut self) {
        for key in self.dirty.drain(..) {
            let Some(slot) = self.merged.get_mut(&key) else { continue };
            slot.dirty = false;
            if slot.robots.is_empty() {
                self.merged.remove(&key);
                continue;
            }
            let mut sum = [0i32; GRID_TILE_CELL_COUNT];
            for &robot in &slot.robots {
                let Some(tile) = self.robots[robot as usize].as_ref().and_then(|r| r.tiles.get(&key)) else {
                    continue;
                };
                for (s, &q) in sum.iter_mut().zip(tile.cells.iter()) {
                    *s += i32::from(q);
                }
            }
            slot.cells = Arc::new(sum.map(|s| s.clamp(MERGED_MIN_Q, MERGED_MAX_Q) as i8));
        }
    }

    /// The merged cells of tile `key` (recomputing dirty tiles first), `None` if no robot
    /// holds it.
    pub fn merged_tile(&mut self, key: TileKey) -> Option<Arc<TileCells>> {
        self.refresh();
        self.merged.get(&key).map(|slot| slot.cells.clone())
    }

    /// The current [`GridSnapshot`]: the previous one if nothing changed since, else a new
    /// version (recomputing the dirty merged tiles; robot layers that did not change are
    /// shared with the previous snapshot).
    pub fn snapshot(&mut self) -> Arc<GridSnapshot> {
        if !self.changed {
            return self.snapshot.clone();
        }
        self.changed = false;
        self.refresh();
        let merged = self.merged.iter().map(|(&key, slot)| (key, slot.cells.clone())).collect();
        let mut robots = BTreeMap::new();
        for state in self.robots.iter_mut().flatten() {
            let layer = state.layer.get_or_insert_with(|| {
                let tiles = state.tiles.iter().map(|(&key, tile)| (key, tile.cells.clone())).collect();
                Arc::new(Layer::new(tiles))
            });
            robots.insert(state.id.clone(), layer.clone());
        }
        self.snapshot = Arc::new(GridSnapshot {
            version: self.snapshot.version + 1,
            resolution_mm: self.resolution_mm,
            merged: Arc::new(Layer::new(merged)),
            robots,
        });
        self.snapshot.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filled(q: i8) -> TileCells {
        [q; GRID_TILE_CELL_COUNT]
    }

    #[test]
    fn merge_sums_and_clamps() {
        assert_eq!(merge_cell([]), 0);
        assert_eq!(merge_cell([10, -3]), 7);
        assert_eq!(merge_cell([100, 100]), 127);
        assert_eq!(merge_cell([-100, -100, 50]), -128, "−150 clamps");
        assert_eq!(merge_cell([-128, 127]), -1);
    }

    #[test]
    fn last_writer_wins_by_version_then_seq() {
        let mut store = GridStore::new(None);
        assert_eq!(store.apply_tile(0, "a", (0, 0), (2, 5), filled(3)), TileOutcome::Applied);
        assert_eq!(store.apply_tile(0, "a", (0, 0), (1, 9), filled(9)), TileOutcome::Stale, "older version");
        assert_eq!(store.apply_tile(0, "a", (0, 0), (2, 5), filled(9)), TileOutcome::Stale, "duplicate");
        assert_eq!(store.apply_tile(0, "a", (0, 0), (2, 4), filled(9)), TileOutcome::Stale, "older re-send");
        assert_eq!(store.merged_tile((0, 0)).as_deref(), Some(&filled(3)));
        assert_eq!(store.apply_tile(0, "a", (0, 0), (2, 6), filled(3)), TileOutcome::Applied, "re-send");
        assert_eq!(store.apply_tile(0, "a", (0, 0), (3, 1), filled(4)), TileOutcome::Applied);
        assert_eq!(store.merged_tile((0, 0)).as_deref(), Some(&filled(4)));
    }

    #[test]
    fn merged_tiles_follow_their_robots() {
        let mut store = GridStore::new(None);
        store.apply_tile(0, "a", (1, -1), (1, 0), filled(100));
        store.apply_tile(1, "b", (1, -1), (1, 0), filled(100));
        store.apply_tile(1, "b", (2, 2), (1, 0), filled(-5));
        assert_eq!(store.merged_tile((1, -1)).as_deref(), Some(&filled(127)));
        let snapshot = store.snapshot();
        assert_eq!(snapshot.version, 1);
        assert_eq!(snapshot.merged.bounds, Some(TileBounds { x0: 1, y0: -1, x1: 2, y1: 2 }));
        assert_eq!(snapshot.robots["a"].tiles.len(), 1);
        assert_eq!(snapshot.robots["b"].tiles.len(), 2);
        assert!(Arc::ptr_eq(&store.snapshot(), &snapshot), "nothing changed: same snapshot");

        store.discard_robot(1);
        assert_eq!(store.merged_tile((1, -1)).as_deref(), Some(&filled(100)));
        assert_eq!(store.merged_tile((2, 2)), None);
        let next = store.snapshot();
        assert_eq!(next.version, 2);
        assert!(Arc::ptr_eq(&next.robots["a"], &snapshot.robots["a"]), "robot a's layer is shared");
        assert!(next.robots["b"].tiles.is_empty());
        assert_eq!(next.merged.tiles.len(), 1);
    }

    #[test]
    fn bounds_in_cells() {
        let bounds = TileBounds { x0: -1, y0: 0, x1: 0, y1: 2 };
        assert_eq!(bounds.cells(), [-32, 0, 32, 96]);
        assert_eq!(TileBounds::of([]), None);
    }
}
