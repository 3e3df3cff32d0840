//! What changed between two map versions, sans-IO: `GET /api/v1/map?since=VERSION`.
//!
//! [`ChangeLog`] (owned by the core, fed every version it builds) remembers for every entity
//! of the map — landmark, robot, unaligned robot's layer, merged grid tile — the version in
//! which it last changed, and the versions in which entities disappeared (at most
//! [`MAX_REMOVALS`]; older removals are forgotten and raise the log's *horizon*). Each
//! [`MapVersion`] carries the resulting [`ChangeIndex`], and [`MapDelta::new`] picks from the
//! version what changed after `since`:
//!
//! ```text
//! {"version": 9, "since": 7, "instance": "1a2b", "full": false,
//!  "landmarks": [...changed or new, as in the map...], "removed_landmarks": ["r2/5"],
//!  "robots": [...], "removed_robots": [],
//!  "layers": [...], "removed_layers": [],
//!  "tiles": [{"x": 0, "y": -1}], "removed_tiles": [],
//!  "grid": {"version": 4, "resolution_mm": 50, "tile_cells": 32}}
//! ```
//!
//! A client applies a delta by replacing (by id; layers by robot, tiles by `x, y`) what is
//! listed and deleting what is removed; with `"full": true` it first forgets everything (the
//! delta then lists the whole map). `full` is set when `since` is older than the horizon,
//! newer than the version (another server instance: versions restart at 0), or when the
//! `instance` the client names is not this server's. Tiles list only coordinates: the cells
//! are fetched as images of the tile's region (`/api/v1/grid.png?x0=…`), since a tile is
//! `tile_cells × resolution` metres wide and tile `(x, y)` starts at `(x, y) × that`.
//!
//! A layer is an entity as a whole: when any of its landmarks changes the whole layer is
//! listed. Landmark, robot and layer equality is exact (`PartialEq` of the served values), so
//! a delta lists exactly what a client holding version `since` would see differ.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use fleetmap_proto::GRID_TILE_CELLS;
use serde::Serialize;

use crate::grid::TileKey;
use crate::map::{LandmarkView, LayerView, MapVersion, RobotView};

/// Most removals remembered; a client further behind gets the full map.
pub const MAX_REMOVALS: usize = 4096;

/// The kinds of entities a delta lists.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Kind {
    Landmark,
    Robot,
    Layer,
    Tile,
}

/// The key of an entity: a string id, or a tile's coordinates.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum Key {
    Id(Kind, String),
    Tile(TileKey),
}

impl Key {
    fn kind(&self) -> Kind {
        match self {
            Key::Id(kind, _) => *kind,
            Key::Tile(_) => Kind::Tile,
        }
    }
}

/// The version in which each entity of one map version last changed, and the removals.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ChangeIndex {
    /// Parallel to the version's `view.landmarks`.
    landmarks: Vec<u64>,
    /// Parallel to `view.robots`.
    robots: Vec<u64>,
    /// Parallel to `view.layers`.
    layers: Vec<u64>,
    /// The merged grid's tiles with their change versions, in key order.
    tiles: Vec<(TileKey, u64)>,
    /// Entities removed, with the version they disappeared in, oldest first.
    removed: Arc<Vec<(Key, u64)>>,
    /// Removals in versions after this one are all in `removed`.
    horizon: u64,
}

/// Per-entity change versions across the versions a core builds. See the [module docs](self).
#[derive(Debug, Default)]
pub struct ChangeLog {
    landmarks: HashMap<String, (LandmarkView, u64)>,
    robots: HashMap<String, (RobotView, u64)>,
    layers: HashMap<String, (LayerView, u64)>,
    tiles: HashMap<TileKey, (Arc<fleetmap_proto::TileCells>, u64)>,
    removed: VecDeque<(Key, u64)>,
    removed_shared: Arc<Vec<(Key, u64)>>,
    horizon: u64,
}

/// Updates `current` to `items` (keyed by `key`) at version `version`: returns each item's
/// change version (in `items` order) and pushes the keys that disappeared onto `removed`.
fn diff<T: Clone + PartialEq>(
    current: &mut HashMap<String, (T, u64)>,
    items: &[T],
    key: impl Fn(&T) -> &str,
    kind: Kind,
    version: u64,
    removed: &mut Vec<Key>,
    readded: &mut Vec<Key>,
) -> Vec<u64> {
    let mut next = HashMap::with_capacity(items.len());
    let changed_in = items
        .iter()
        .map(|item| {
            let id = key(item);
            let changed = match current.remove(id) {
                Some((old, changed)) if old == *item => changed,
                Some(_) => version,
                None => {
                    readded.push(Key::Id(kind, id.to_owned()));
                    version
                }
            };
            next.insert(id.to_owned(), (item.clone(), changed));
            changed
        })
        .collect();
    removed.extend(current.drain().map(|(id, _)| Key::Id(kind, id)));
    *current = next;
    changed_in
}

impl ChangeLog {
    /// Records `version` (the next one the core built) and returns its change index.
    pub fn record(&mut self, version: &MapVersion) -> Arc<ChangeIndex> {
        let number = version.version;
        let view = &version.view;
        let (mut removed, mut readded) = (Vec::new(), Vec::new());
        let landmarks = diff(
            &mut self.landmarks,
            &view.landmarks,
            |l| &l.id,
            Kind::Landmark,
            number,
            &mut removed,
            &mut readded,
        );
        let robots =
            diff(&mut self.robots, &view.robots, |r| &r.id, Kind::Robot, number, &mut removed, &mut readded);
        let layers = diff(
            &mut self.layers,
            &view.layers,
            |l| &l.robot,
            Kind::Layer,
            number,
            &mut removed,
            &mut readded,
        );

        let mut next_tiles = HashMap::with_capacity(version.grid.merged.tiles.len());
        let mut tiles = Vec::with_capacity(version.grid.merged.tiles.len());
        for (&key, cells) in &version.grid.merged.tiles {
            let changed = match self.tiles.remove(&key) {
                Some((old, changed)) if Arc::ptr_eq(&old, cells) || *old == **cells => changed,
                Some(_) => number,
                None => {
                    readded.push(Key::Tile(key));
                    number
                }
            };
            next_tiles.insert(key, (cells.clone(), changed));
            tiles.push((key, changed));
        }
        removed.extend(self.tiles.drain().map(|(key, _)| Key::Tile(key)));
        self.tiles = next_tiles;

        if !removed.is_empty() || !readded.is_empty() {
            // An entity that came back is no longer removed: its listing replaces the removal.
            if !readded.is_empty() {
                let readded: std::collections::HashSet<&Key> = readded.iter().collect();
                self.removed.retain(|(key, _)| !readded.contains(key));
            }
            self.removed.extend(removed.into_iter().map(|key| (key, number)));
            while self.removed.len() > MAX_REMOVALS {
                let (_, forgotten) = self.removed.pop_front().expect("longer than the bound");
                self.horizon = self.horizon.max(forgotten);
            }
            self.removed_shared = Arc::new(self.removed.iter().cloned().collect());
        }
        Arc::new(ChangeIndex {
            landmarks,
            robots,
            layers,
            tiles,
            removed: self.removed_shared.clone(),
            horizon: self.horizon,
        })
    }
}

/// A tile's coordinates in a delta.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct TileRef {
    /// Tile column.
    pub x: i32,
    /// Tile row.
    pub y: i32,
}

/// What a client needs to place tiles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, utoipa::ToSchema)]
pub struct GridInfo {
    /// The grid's version.
    pub version: u64,
    /// Cell size \[mm\], `null` before the first grid message.
    pub resolution_mm: Option<u16>,
    /// Cells per tile edge.
    pub tile_cells: usize,
}

/// The body of `GET /api/v1/map?since=VERSION`. See the [module docs](self).
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct MapDelta<'a> {
    /// The version the delta brings a client to.
    pub version: u64,
    /// The version it starts from.
    pub since: u64,
    /// The server instance, hex (versions are per instance).
    pub instance: String,
    /// Whether this is the whole map (forget everything first).
    pub full: bool,
    /// Landmarks changed or added.
    #[schema(value_type = Vec<LandmarkView>)]
    pub landmarks: Vec<&'a LandmarkView>,
    /// Ids of landmarks gone.
    #[schema(value_type = Vec<String>)]
    pub removed_landmarks: Vec<&'a str>,
    /// Robots changed or added.
    #[schema(value_type = Vec<RobotView>)]
    pub robots: Vec<&'a RobotView>,
    /// Ids of robots gone.
    #[schema(value_type = Vec<String>)]
    pub removed_robots: Vec<&'a str>,
    /// Unaligned robots' layers changed or added (whole).
    #[schema(value_type = Vec<LayerView>)]
    pub layers: Vec<&'a LayerView>,
    /// Robots whose layer is gone.
    #[schema(value_type = Vec<String>)]
    pub removed_layers: Vec<&'a str>,
    /// Merged grid tiles changed or added.
    pub tiles: Vec<TileRef>,
    /// Merged grid tiles gone.
    pub removed_tiles: Vec<TileRef>,
    /// The grid's geometry.
    pub grid: GridInfo,
}

impl<'a> MapDelta<'a> {
    /// The changes of `version` after `since`; the full map if `since` is out of the change
    /// index's reach or `instance` (if given) is not the version's.
    pub fn new(version: &'a MapVersion, since: u64, instance: Option<u64>) -> Self {
        let changes = &version.changes;
        let full = since < changes.horizon
            || since > version.version
            || instance.is_some_and(|i| i != version.instance_id);
        let after = |changed: u64| full || changed > since;
        let pick = |changed_in: &[u64]| -> Vec<usize> {
            changed_in.iter().enumerate().filter(|&(_, &c)| after(c)).map(|(i, _)| i).collect()
        };
        let view = &version.view;
        let removed = |kind: Kind| -> Vec<&'a str> {
            if full {
                return Vec::new();
            }
            changes
                .removed
                .iter()
                .filter(|(key, v)| *v > since && key.kind() == kind)
                .filter_map(|(key, _)| match key {
                    Key::Id(_, id) => Some(id.as_str()),
                    Key::Tile(_) => None,
                })
                .collect()
        };
        let removed_tiles = if full {
            Vec::new()
        } else {
            changes
                .removed
                .iter()
                .filter_map(|(key, v)| match key {
                    Key::Tile((x, y)) if *v > since => Some(TileRef { x: *x, y: *y }),
                    _ => None,
                })
                .collect()
        };
        Self {
            version: version.version,
            since,
            instance: format!("{:x}", version.instance_id),
            full,
            landmarks: pick(&changes.landmarks).into_iter().map(|i| &view.landmarks[i]).collect(),
            removed_landmarks: removed(Kind::Landmark),
            robots: pick(&changes.robots).into_iter().map(|i| &view.robots[i]).collect(),
            removed_robots: removed(Kind::Robot),
            layers: pick(&changes.layers).into_iter().map(|i| &view.layers[i]).collect(),
            removed_layers: removed(Kind::Layer),
            tiles: changes
                .tiles
                .iter()
                .filter(|&&(_, c)| after(c))
                .map(|&((x, y), _)| TileRef { x, y })
                .collect(),
            removed_tiles,
            grid: GridInfo {
                version: version.grid.version,
                resolution_mm: version.grid.resolution_mm,
                tile_cells: GRID_TILE_CELLS,
            },
        }
    }

    /// Whether nothing changed (and it is not a full map): the HTTP shell answers 304.
    pub fn is_empty(&self) -> bool {
        !self.full
            && self.landmarks.is_empty()
            && self.removed_landmarks.is_empty()
            && self.robots.is_empty()
            && self.removed_robots.is_empty()
            && self.layers.is_empty()
            && self.removed_layers.is_empty()
            && self.tiles.is_empty()
            && self.removed_tiles.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::CoreStats;
    use crate::map::{AlignmentView, MapView};

    fn landmark(id: &str, x: f64) -> LandmarkView {
        LandmarkView { id: id.into(), x, y: 0.0, cov: [1.0, 0.0, 1.0], members: Vec::new() }
    }

    fn version(number: u64, landmarks: Vec<LandmarkView>) -> MapVersion {
        let view =
            MapView { version: number, frame: "world", landmarks, layers: Vec::new(), robots: Vec::new() };
        let alignment =
            AlignmentView { version: number, mode: Default::default(), anchor: None, robots: Vec::new() };
        MapVersion::new(7, view, HashMap::new(), CoreStats::default(), Arc::default(), alignment, 0.0)
    }

    fn record(log: &mut ChangeLog, number: u64, landmarks: Vec<LandmarkView>) -> MapVersion {
        let mut v = version(number, landmarks);
        v.changes = log.record(&v);
        v
    }

    fn ids<'a>(items: &[&'a LandmarkView]) -> Vec<&'a str> {
        items.iter().map(|l| l.id.as_str()).collect()
    }

    #[test]
    fn lists_changes_after_since_and_removals() {
        let mut log = ChangeLog::default();
        record(&mut log, 1, vec![landmark("a", 0.0), landmark("b", 0.0)]);
        record(&mut log, 2, vec![landmark("a", 1.0), landmark("b", 0.0), landmark("c", 0.0)]);
        let v3 = record(&mut log, 3, vec![landmark("a", 1.0), landmark("c", 0.0)]);

        let d = MapDelta::new(&v3, 1, None);
        assert!(!d.full);
        assert_eq!(ids(&d.landmarks), ["a", "c"]);
        assert_eq!(d.removed_landmarks, ["b"]);
        let d = MapDelta::new(&v3, 2, Some(7));
        assert!(d.landmarks.is_empty());
        assert_eq!(d.removed_landmarks, ["b"]);
        let d = MapDelta::new(&v3, 3, None);
        assert!(d.is_empty());

        for (since, instance) in [(4, None), (1, Some(8))] {
            let d = MapDelta::new(&v3, since, instance);
            assert!(d.full && !d.is_empty(), "since {since}, instance {instance:?}");
            assert_eq!(ids(&d.landmarks), ["a", "c"]);
            assert!(d.removed_landmarks.is_empty());
        }
    }

    #[test]
    fn a_landmark_that_comes_back_is_not_removed() {
        let mut log = ChangeLog::default();
        record(&mut log, 1, vec![landmark("a", 0.0)]);
        record(&mut log, 2, vec![]);
        let v3 = record(&mut log, 3, vec![landmark("a", 0.0)]);
        let d = MapDelta::new(&v3, 1, None);
        assert_eq!(ids(&d.landmarks), ["a"]);
        assert!(d.removed_landmarks.is_empty());
    }

    #[test]
    fn forgotten_removals_make_old_clients_get_the_full_map() {
        let mut log = ChangeLog::default();
        let all: Vec<LandmarkView> = (0..=MAX_REMOVALS).map(|i| landmark(&i.to_string(), 0.0)).collect();
        record(&mut log, 1, all);
        record(&mut log, 2, vec![]);
        let v3 = record(&mut log, 3, vec![landmark("x", 0.0)]);
        assert!(MapDelta::new(&v3, 1, None).full, "removals of version 2 were forgotten");
        assert!(!MapDelta::new(&v3, 2, None).full);
    }
}
