//! Tile storage: clones share tiles until one side writes, writes copy only the tiles whose
//! values change, versions grow with every change, and the change set since a revision is
//! exactly the tiles changed after it.

mod grid_support;

use fleetmap_slam::Pose2;
use fleetmap_slam::grid::{
    CellIndex, CellRect, GridConfig, InverseSensorModel, OccupancyGrid, TILE_SIDE, TileIndex,
};
use grid_support::{LIDAR, build_map, raycast, room, room_mapping_poses};
use nalgebra::Vector2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeSet;

fn room_map() -> OccupancyGrid {
    build_map(&room(), &room_mapping_poses(), &LIDAR, &mut ChaCha8Rng::seed_from_u64(1))
}

fn tile_set(grid: &OccupancyGrid) -> BTreeSet<TileIndex> {
    grid.tiles().map(|(i, _)| i).collect()
}

#[test]
fn the_room_map_grows_tiles_only_where_scans_reached() {
    let map = room_map();
    // The room spans x ∈ [−4, 4.5], y ∈ [−3, 3.2] m: tiles of 1.6 m, at most one tile row or
    // column of overhang for noise beyond the walls.
    let side_m = TILE_SIDE as f64 * map.resolution_m();
    let bounds = CellRect::spanning(
        map.cell_of(&Vector2::new(-4.0 - side_m, -3.0 - side_m)).unwrap(),
        map.cell_of(&Vector2::new(4.5 + side_m, 3.2 + side_m)).unwrap(),
    );
    let allowed: BTreeSet<TileIndex> = bounds.tiles().collect();
    let tiles = tile_set(&map);
    assert!(tiles.is_subset(&allowed), "tiles outside the room: {:?}", tiles.difference(&allowed));
    // Negative tiles exist (the room straddles the origin).
    assert!(tiles.iter().any(|t| t.x < 0 && t.y < 0));
    // The room's centre is free, far away is unknown (occupancy itself is checked cell by
    // cell in grid_sensor_model.rs).
    assert!(map.probability(map.cell_of(&Vector2::new(0.2, -0.3)).unwrap()) < 0.5);
    assert_eq!(map.log_odds(map.cell_of(&Vector2::new(40.0, -40.0)).unwrap()), 0.0);
}

#[test]
fn a_clone_shares_every_tile_until_it_writes_then_copies_only_what_changes() {
    let original = room_map();
    let mut particle = original.clone();
    for (index, _) in original.tiles() {
        assert!(particle.shares_tile_with(&original, index), "{index:?} copied by clone");
    }
    // One cell written in the clone: exactly its tile is copied.
    let cell = original.cell_of(&Vector2::new(0.2, -0.3)).unwrap();
    let before = original.log_odds(cell);
    particle.add_log_odds(&[(cell, 1.0)]).unwrap();
    assert_eq!(original.log_odds(cell), before, "the original must not see the clone's write");
    assert_eq!(particle.log_odds(cell), before + 1.0);
    for (index, _) in original.tiles() {
        assert_eq!(particle.shares_tile_with(&original, index), index != cell.tile(), "{index:?}");
    }
    // A scan in the clone copies the tiles it changes and no others.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let pose = Pose2::new(0.4, -0.8, 0.3);
    let scan = raycast(&room(), &pose, &LIDAR, &mut rng);
    let revision = particle.revision();
    particle.integrate_scan(&InverseSensorModel::default(), &pose, &scan).unwrap();
    let changed: BTreeSet<TileIndex> = particle.tiles_changed_since(revision).map(|(i, _)| i).collect();
    assert!(!changed.is_empty());
    for (index, tile) in original.tiles() {
        let shared = particle.shares_tile_with(&original, index);
        let untouched = !changed.contains(&index) && index != cell.tile();
        assert_eq!(shared, untouched, "{index:?}");
        if shared {
            assert_eq!(particle.tile(index).unwrap(), tile);
        }
    }
}

#[test]
fn versions_follow_revisions_and_the_change_set_is_exact() {
    let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
    assert_eq!(grid.revision(), 0);
    let a = CellIndex::new(-1, -1); // tile (−1, −1)
    let b = CellIndex::new(40, 5); // tile (1, 0)
    let c = CellIndex::new(41, 6); // tile (1, 0)
    assert_eq!(grid.add_log_odds(&[(a, 0.5)]).unwrap(), 1);
    assert_eq!(grid.add_log_odds(&[(b, 0.5)]).unwrap(), 2);
    let published = grid.revision();
    assert_eq!(grid.add_log_odds(&[(c, -0.5)]).unwrap(), 3);
    assert_eq!(grid.tile(a.tile()).unwrap().version(), 1);
    assert_eq!(grid.tile(b.tile()).unwrap().version(), 3);
    let since: Vec<TileIndex> = grid.tiles_changed_since(published).map(|(i, _)| i).collect();
    assert_eq!(since, [TileIndex::new(1, 0)]);
    assert_eq!(grid.tiles_changed_since(0).count(), 2);
    assert_eq!(grid.tiles_changed_since(3).count(), 0);
    // A write that changes nothing (adding 0, or pushing a clamped cell further) bumps the
    // revision but no tile's version.
    for _ in 0..10 {
        grid.add_log_odds(&[(a, -1.0)]).unwrap();
    }
    let clamped_version = grid.tile(a.tile()).unwrap().version();
    assert_eq!(grid.log_odds(a), GridConfig::default().log_odds_min);
    grid.add_log_odds(&[(a, -1.0), (b, 0.0)]).unwrap();
    assert_eq!(grid.revision(), 14);
    assert_eq!(grid.tile(a.tile()).unwrap().version(), clamped_version);
    assert_eq!(grid.tiles_changed_since(clamped_version).count(), 0);
    // Tiles are listed in raster order, row by row.
    let order: Vec<TileIndex> = grid.tiles().map(|(i, _)| i).collect();
    assert_eq!(order, [TileIndex::new(-1, -1), TileIndex::new(1, 0)]);
}

#[test]
fn log_odds_raster_reads_across_tiles() {
    let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
    let cells =
        [CellIndex::new(-33, 2), CellIndex::new(-1, -1), CellIndex::new(0, 0), CellIndex::new(31, 32)];
    let updates: Vec<_> = cells.iter().enumerate().map(|(k, &c)| (c, 0.1 * (k + 1) as f32)).collect();
    grid.add_log_odds(&updates).unwrap();
    let rect = CellRect::spanning(CellIndex::new(-40, -3), CellIndex::new(35, 40));
    let raster = grid.log_odds_raster(rect).unwrap();
    for cell in rect.cells() {
        assert_eq!(raster.get(cell), Some(grid.log_odds(cell)), "{cell:?}");
    }
    assert_eq!(raster.values().iter().filter(|&&l| l != 0.0).count(), cells.len());
}

/// `shares_storage_with` by its definition: the same revision and configuration, and the very
/// same storage for every tile (the grid's token is only a shortcut for this).
fn shares_every_tile(a: &OccupancyGrid, b: &OccupancyGrid) -> bool {
    let (ta, tb) = (tile_set(a), tile_set(b));
    a.revision() == b.revision()
        && a.config() == b.config()
        && ta == tb
        && ta.iter().all(|&i| a.shares_tile_with(b, i))
}

#[test]
fn sharing_storage_is_exactly_sharing_every_tile_under_clones_and_writes() {
    use rand::Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    let mut grids = vec![OccupancyGrid::new(GridConfig::default()).unwrap()];
    let (mut shared, mut apart) = (0, 0);
    for _ in 0..400 {
        let k = rng.random_range(0..grids.len());
        match rng.random_range(0..5) {
            // A clone, which shares everything.
            0 if grids.len() < 12 => grids.push(grids[k].clone()),
            // A write that changes a cell, one clamped so that it changes nothing, or one with no
            // cells: all take a revision, only the first copies a tile.
            1 => {
                let cell = CellIndex::new(rng.random_range(-40..40), rng.random_range(-40..40));
                grids[k].add_log_odds(&[(cell, 0.7)]).unwrap();
            }
            2 => {
                grids[k].add_log_odds(&[(CellIndex::new(0, 0), -100.0)]).unwrap();
            }
            3 => {
                grids[k].add_log_odds(&[]).unwrap();
            }
            _ => {
                let pose = Pose2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), 0.3);
                let scan = raycast(&room(), &pose, &LIDAR, &mut rng);
                grids[k].integrate_scan(&InverseSensorModel::default(), &pose, &scan).unwrap();
            }
        }
        for a in &grids {
            for b in &grids {
                let expected = shares_every_tile(a, b);
                assert_eq!(a.shares_storage_with(b), expected);
                if expected { shared += 1 } else { apart += 1 }
            }
        }
    }
    assert!(shared > 1000 && apart > 1000, "both cases exercised: {shared} shared, {apart} apart");
}
