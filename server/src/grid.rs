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
//! # Robots in other frames
//! In `Estimate` mode a robot's map frame is its own start pose. Until the alignment places it
//! ([`GridStore::place_robot`] with its `world_from_robot`), its tiles are only in its own
//! layer. A placed robot's cells are resampled into world tiles, each world cell taking the
//! value of the robot cell under its centre (nearest neighbour: the values stay the robot's
//! own quantized log-odds, so its evidence sums on the same scale as everyone's; a rotated
//! raster drops or repeats a cell here and there, never invents evidence), and those world
//! tiles are summed like any robot's. A changed tile resamples only the world tiles its
//! footprint reaches; a new transform resamples the robot's whole map. Everything is a
//! function of the stored tiles and the transform, so the order independence above holds for
//! a given alignment. The robot's own layer stays in its own frame.
//!
//! Fusion is incremental: applying a tile marks only that tile dirty; [`GridStore::snapshot`]
//! recomputes the dirty merged tiles (a sum over the robots holding the tile) and publishes
//! an immutable [`GridSnapshot`] whose tiles are shared (`Arc`) with the store and with
//! earlier snapshots.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use fleetmap_proto::{GRID_TILE_CELL_COUNT, GRID_TILE_CELLS, TileCells};
use fleetmap_slam::geometry::Pose2;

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

/// How a robot's map frame relates to the merged grid's (the world frame).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
enum Frame {
    /// The robot's frame is the world frame: its tiles are merged as they are.
    #[default]
    World,
    /// Not known: the robot's tiles are only in its own layer.
    Unplaced,
    /// `world_from_robot`: the robot's cells are resampled into world tiles and merged.
    Placed(Pose2),
}

/// One robot's tiles.
#[derive(Debug, Clone)]
struct RobotGrid {
    id: String,
    tiles: BTreeMap<TileKey, RobotTile>,
    /// The published layer, `None` when the tiles changed since.
    layer: Option<Arc<Layer>>,
    /// Counts changes of the tiles' contents (a new tile, new cells, a discard).
    generation: u64,
    /// For a [`Frame::Placed`] robot: its cells resampled into world tiles.
    world_tiles: BTreeMap<TileKey, Arc<TileCells>>,
    /// For a [`Frame::Placed`] robot: its tiles changed since they were last resampled.
    unsampled: BTreeSet<TileKey>,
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
    /// Robots whose frame is not the world frame ([`Self::exclude_from_merge`],
    /// [`Self::place_robot`]); absent: [`Frame::World`].
    frames: BTreeMap<u32, Frame>,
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

    /// Keeps robot `robot`'s tiles out of the merged grid (its own layer still has them) until
    /// [`Self::place_robot`] places it. Call it before the robot's first tile.
    pub fn exclude_from_merge(&mut self, robot: u32) {
        self.frames.insert(robot, Frame::Unplaced);
    }

    /// Sets robot `robot`'s `world_from_robot` (`None`: unknown, out of the merged grid). A
    /// placed robot's cells are resampled into the world frame and merged like any robot's
    /// (see the module docs); a new transform resamples all of them at the next snapshot.
    /// Only for robots excluded with [`Self::exclude_from_merge`]: a robot in the world
    /// frame stays there.
    pub fn place_robot(&mut self, robot: u32, world_from_robot: Option<Pose2>) {
        let Some(frame) = self.frames.get(&robot).copied() else { return };
        let next = world_from_robot.map_or(Frame::Unplaced, Frame::Placed);
        if next == frame {
            return;
        }
        self.frames.insert(robot, next);
        self.changed = true;
        let Some(Some(state)) = self.robots.get_mut(robot as usize) else { return };
        let old = std::mem::take(&mut state.world_tiles);
        state.unsampled = match next {
            Frame::Placed(_) => state.tiles.keys().copied().collect(),
            _ => BTreeSet::new(),
        };
        for key in old.into_keys() {
            if let Some(slot) = self.merged.get_mut(&key) {
                slot.robots.retain(|&r| r != robot);
            }
            self.mark_dirty(key);
        }
    }

    /// Robot `robot`'s tile generation: it changes whenever one of its tiles' contents does.
    pub fn robot_generation(&self, robot: u32) -> u64 {
        self.robot(robot).map_or(0, |r| r.generation)
    }

    fn frame(&self, robot: u32) -> Frame {
        self.frames.get(&robot).copied().unwrap_or_default()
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
            generation: 0,
            world_tiles: BTreeMap::new(),
            unsampled: BTreeSet::new(),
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
                true
            }
        };
        if !content_changed {
            return TileOutcome::Applied;
        }
        state.layer = None;
        state.generation += 1;
        self.changed = true;
        match self.frame(robot) {
            Frame::World => {
                self.join_slot(key, robot);
                self.mark_dirty(key);
            }
            Frame::Placed(_) => {
                if let Some(Some(state)) = self.robots.get_mut(index) {
                    state.unsampled.insert(key);
                }
            }
            Frame::Unplaced => {}
        }
        TileOutcome::Applied
    }

    /// Lists `robot` among the robots of merged tile `key`.
    fn join_slot(&mut self, key: TileKey, robot: u32) {
        let slot = self.merged.entry(key).or_insert_with(|| MergedSlot {
            robots: Vec::new(),
            cells: Arc::new([0; GRID_TILE_CELL_COUNT]),
            dirty: false,
        });
        if let Err(i) = slot.robots.binary_search(&robot) {
            slot.robots.insert(i, robot);
        }
    }

    /// Removes every tile of robot `robot` (its new epoch).
    pub fn discard_robot(&mut self, robot: u32) {
        let Some(Some(state)) = self.robots.get_mut(robot as usize) else { return };
        if state.tiles.is_empty() {
            return;
        }
        let tiles = std::mem::take(&mut state.tiles);
        let world_tiles = std::mem::take(&mut state.world_tiles);
        state.unsampled.clear();
        state.layer = None;
        state.generation += 1;
        let keys = match self.frame(robot) {
            Frame::World => tiles.into_keys().collect::<Vec<_>>(),
            Frame::Placed(_) => world_tiles.into_keys().collect(),
            Frame::Unplaced => Vec::new(),
        };
        self.changed = true;
        for key in keys {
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

    /// Resamples the changed part of every placed robot's map into world tiles, marking
    /// the merged tiles it touches dirty.
    fn resample_placed(&mut self) {
        let Some(resolution_mm) = self.resolution_mm else { return };
        let resolution_m = f64::from(resolution_mm) / 1000.0;
        let placed: Vec<(u32, Pose2)> = self
            .frames
            .iter()
            .filter_map(|(&robot, frame)| match frame {
                Frame::Placed(pose) => Some((robot, *pose)),
                _ => None,
            })
            .collect();
        for (robot, world_from_robot) in placed {
            let Some(Some(state)) = self.robots.get_mut(robot as usize) else { continue };
            if state.unsampled.is_empty() {
                continue;
            }
            let affected: BTreeSet<TileKey> = std::mem::take(&mut state.unsampled)
                .into_iter()
                .flat_map(|key| world_footprint(key, &world_from_robot, resolution_m))
                .collect();
            let mut changed = Vec::new();
            for key in affected {
                let cells = resample_tile(&state.tiles, key, &world_from_robot, resolution_m);
                let old = state.world_tiles.get(&key);
                if old.map(|c| **c) == cells {
                    continue;
                }
                match cells {
                    Some(cells) => {
                        let joined = old.is_none();
                        state.world_tiles.insert(key, Arc::new(cells));
                        changed.push((key, joined.then_some(true)));
                    }
                    None => {
                        state.world_tiles.remove(&key);
                        changed.push((key, Some(false)));
                    }
                }
            }
            for (key, membership) in changed {
                match membership {
                    Some(true) => self.join_slot(key, robot),
                    Some(false) => {
                        if let Some(slot) = self.merged.get_mut(&key) {
                            slot.robots.retain(|&r| r != robot);
                        }
                    }
                    None => {}
                }
                self.mark_dirty(key);
            }
        }
    }

    /// Recomputes every dirty merged tile from the robots' copies.
    fn refresh(&mut self) {
        self.resample_placed();
        for key in self.dirty.drain(..) {
            let Some(slot) = self.merged.get_mut(&key) else { continue };
            slot.dirty = false;
            if slot.robots.is_empty() {
                self.merged.remove(&key);
                continue;
            }
            let mut sum = [0i32; GRID_TILE_CELL_COUNT];
            for &robot in &slot.robots {
                let Some(state) = self.robots[robot as usize].as_ref() else { continue };
                let cells = match self.frames.get(&robot) {
                    None | Some(Frame::World) => state.tiles.get(&key).map(|t| &t.cells),
                    Some(Frame::Placed(_)) => state.world_tiles.get(&key),
                    Some(Frame::Unplaced) => None,
                };
                let Some(cells) = cells else { continue };
                for (s, &q) in sum.iter_mut().zip(cells.iter()) {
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

/// The world tiles that tile `key` of a robot's map can reach under `world_from_robot`: the
/// tiles of the bounding box of its four corners.
fn world_footprint(key: TileKey, world_from_robot: &Pose2, resolution_m: f64) -> Vec<TileKey> {
    let side_m = GRID_TILE_CELLS as f64 * resolution_m;
    let (x0, y0) = (f64::from(key.0) * side_m, f64::from(key.1) * side_m);
    let corners = [(x0, y0), (x0 + side_m, y0), (x0, y0 + side_m), (x0 + side_m, y0 + side_m)]
        .map(|(x, y)| world_from_robot.transform_point(&nalgebra::Vector2::new(x, y)) / side_m);
    let (mut lo, mut hi) = (corners[0], corners[0]);
    for c in &corners[1..] {
        lo = lo.inf(c);
        hi = hi.sup(c);
    }
    // Tile coordinates of a sane map fit in i32 many times over; a transform that sends them
    // beyond (never accepted by the aligner) reaches no tile.
    let limit = f64::from(i32::MAX / 2);
    if !(lo.iter().chain(hi.iter()).all(|v| v.abs() < limit)) {
        return Vec::new();
    }
    let (x0, x1) = (lo.x.floor() as i32, hi.x.floor() as i32);
    let (y0, y1) = (lo.y.floor() as i32, hi.y.floor() as i32);
    (y0..=y1).flat_map(|y| (x0..=x1).map(move |x| (x, y))).collect()
}

/// World tile `key` of a robot's map under `world_from_robot`: each world cell takes the
/// value of the robot cell holding its centre (nearest neighbour: values stay the robot's own
/// quantized log-odds, so a placed robot adds evidence on the same scale as any other).
/// `None` if no cell of it falls on a tile the robot holds.
fn resample_tile(
    tiles: &BTreeMap<TileKey, RobotTile>,
    key: TileKey,
    world_from_robot: &Pose2,
    resolution_m: f64,
) -> Option<TileCells> {
    let n = GRID_TILE_CELLS as i64;
    let robot_from_world = world_from_robot.inverse();
    let mut cells = [0i8; GRID_TILE_CELL_COUNT];
    let mut covered = false;
    let mut cached: Option<(TileKey, Option<&RobotTile>)> = None;
    for iy in 0..n {
        for ix in 0..n {
            let centre = nalgebra::Vector2::new(
                ((i64::from(key.0) * n + ix) as f64 + 0.5) * resolution_m,
                ((i64::from(key.1) * n + iy) as f64 + 0.5) * resolution_m,
            );
            let p = robot_from_world.transform_point(&centre) / resolution_m;
            let (cx, cy) = (p.x.floor() as i64, p.y.floor() as i64);
            let (tile, index) = fleetmap_proto::grid::tile_of_cell(cx, cy);
            let (Ok(tx), Ok(ty)) = (i32::try_from(tile.0), i32::try_from(tile.1)) else { continue };
            let source = match cached {
                Some((k, t)) if k == (tx, ty) => t,
                _ => {
                    let t = tiles.get(&(tx, ty));
                    cached = Some(((tx, ty), t));
                    t
                }
            };
            if let Some(source) = source {
                covered = true;
                cells[fleetmap_proto::grid::cell_index(ix as usize, iy as usize)] = source.cells[index];
            }
        }
    }
    covered.then_some(cells)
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

    /// Cells numbered by position, so a moved cell can be recognised.
    fn numbered(offset: i8) -> TileCells {
        std::array::from_fn(|k| ((k % 100) as i8).wrapping_add(offset))
    }

    fn merged_cells(store: &mut GridStore) -> BTreeMap<TileKey, TileCells> {
        store.snapshot().merged.tiles.iter().map(|(&k, c)| (k, **c)).collect()
    }

    #[test]
    fn a_placed_robot_is_resampled_into_the_world_frame() {
        let mut store = GridStore::new(Some(50));
        store.exclude_from_merge(1);
        store.apply_tile(0, "a", (0, 0), (1, 0), filled(10));
        store.apply_tile(1, "b", (0, 0), (1, 0), numbered(0));
        assert_eq!(merged_cells(&mut store).len(), 1, "unplaced: only robot a");

        // A whole tile to the right (1.6 m at 5 cm): tile (0, 0) of b is world tile (1, 0).
        store.place_robot(1, Some(Pose2::new(1.6, 0.0, 0.0)));
        let merged = merged_cells(&mut store);
        assert_eq!(merged[&(1, 0)], numbered(0));
        assert_eq!(merged[&(0, 0)], filled(10));
        assert_eq!(merged.len(), 2, "{:?}", merged.keys());

        // A quarter turn about the world origin: robot cell (x, y) is world cell (−1 − y, x).
        store.place_robot(1, Some(Pose2::new(0.0, 0.0, std::f64::consts::FRAC_PI_2)));
        let merged = merged_cells(&mut store);
        assert_eq!(merged.keys().copied().collect::<Vec<_>>(), vec![(-1, 0), (0, 0)]);
        let rotated = &merged[&(-1, 0)];
        for (x, y) in [(0usize, 0usize), (5, 9), (31, 31), (17, 2)] {
            let world = fleetmap_proto::grid::cell_index(31 - y, x);
            assert_eq!(
                rotated[world],
                numbered(0)[fleetmap_proto::grid::cell_index(x, y)],
                "cell ({x}, {y})"
            );
        }

        // Unplaced again: only robot a; its own layer never moved.
        store.place_robot(1, None);
        assert_eq!(merged_cells(&mut store).keys().copied().collect::<Vec<_>>(), vec![(0, 0)]);
        assert_eq!(*store.snapshot().robots["b"].tiles[&(0, 0)], numbered(0));
    }

    #[test]
    fn placement_and_tiles_give_the_same_grid_in_any_order() {
        let pose = Pose2::new(0.37, -1.1, 0.4);
        let tiles = [((0, 0), numbered(0)), ((1, 0), numbered(3)), ((0, -1), filled(-20))];
        let mut first = GridStore::new(Some(50));
        first.exclude_from_merge(1);
        first.apply_tile(0, "a", (0, 0), (1, 0), filled(5));
        for (key, cells) in tiles {
            first.apply_tile(1, "b", key, (1, 0), cells);
        }
        first.place_robot(1, Some(pose));
        let mut second = GridStore::new(Some(50));
        second.exclude_from_merge(1);
        second.place_robot(1, Some(Pose2::new(9.0, 9.0, 1.0)));
        for (key, cells) in tiles.iter().rev() {
            second.apply_tile(1, "b", *key, (1, 0), *cells);
            let _ = second.snapshot();
        }
        second.place_robot(1, Some(pose));
        second.apply_tile(0, "a", (0, 0), (1, 0), filled(5));
        assert_eq!(merged_cells(&mut first), merged_cells(&mut second));
        // The rotated robot's evidence is there: the merged grid holds more than robot a.
        let merged = merged_cells(&mut first);
        assert!(merged.len() > 3, "{:?}", merged.keys());
        assert!(merged.values().flatten().any(|&q| q == -20));

        // A discard removes the placed robot's world tiles.
        first.discard_robot(1);
        assert_eq!(merged_cells(&mut first), BTreeMap::from([((0, 0), filled(5))]));
    }

    #[test]
    fn bounds_in_cells() {
        let bounds = TileBounds { x0: -1, y0: 0, x1: 0, y1: 2 };
        assert_eq!(bounds.cells(), [-32, 0, 32, 96]);
        assert_eq!(TileBounds::of([]), None);
    }
}
