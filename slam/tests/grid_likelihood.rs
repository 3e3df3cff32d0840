//! The distance field and the likelihood-field model: the Felzenszwalb transform and the
//! bounded grid search against a naive nearest-obstacle reference, a hand-computed
//! Probabilistic Robotics Table 6.3 value, and the scan likelihood peaking at the true pose.

mod grid_support;

use fleetmap_slam::Pose2;
use fleetmap_slam::grid::{
    CellIndex, CellRect, GridConfig, GridError, LikelihoodField, LikelihoodFieldModel, NearestObstacleSearch,
    ObstacleDistance, OccupancyGrid, Scan, scan_log_likelihood,
};
use grid_support::{LIDAR, build_map, raycast, room, room_mapping_poses};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const THRESHOLD: f32 = 0.0;

#[test]
fn distance_transform_and_grid_search_match_the_naive_nearest_obstacle() {
    for seed in 0..35u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
        // Cells above and below the threshold, over several tiles on both sides of zero and
        // beyond the queried region (they must still count within the cap).
        let count = [0, 1, 5, 40, 200][(seed as usize / 3) % 5];
        let updates: Vec<(CellIndex, f32)> = (0..count)
            .map(|_| {
                let cell = CellIndex::new(rng.random_range(-70..50), rng.random_range(-45..60));
                (cell, if rng.random_bool(0.7) { 1.0 } else { -1.0 })
            })
            .collect();
        grid.add_log_odds(&updates).unwrap();
        let occupied: Vec<CellIndex> =
            updates.iter().map(|&(c, _)| c).filter(|&c| grid.log_odds(c) > THRESHOLD).collect();
        let region = CellRect::spanning(CellIndex::new(-50, -30), CellIndex::new(30, 40));
        // Caps of 0, 1, 4, 10 cells take the windowed row pass in bytes, 11 and 12 cells in
        // i16, 30 cells the lower envelope.
        let max_distance_m = [0.0, 0.07, 0.2, 0.52, 0.57, 0.6, 1.5][seed as usize % 7];
        let field = LikelihoodField::compute(&grid, region, max_distance_m, THRESHOLD).unwrap();
        let search = NearestObstacleSearch::new(&grid, max_distance_m, THRESHOLD).unwrap();
        let resolution = grid.resolution_m();
        for cell in region.cells() {
            let naive = occupied
                .iter()
                .map(|o| {
                    let (dx, dy) = (f64::from(o.x - cell.x), f64::from(o.y - cell.y));
                    (dx * dx + dy * dy).sqrt() * resolution
                })
                .fold(max_distance_m, f64::min);
            let centre = grid.cell_center(cell);
            let from_field = field.distance_to_obstacle_m(&centre);
            let from_search = search.distance_to_obstacle_m(&centre);
            assert!(
                (from_field - naive).abs() < 1e-6,
                "seed {seed} {cell:?}: field {from_field} vs naive {naive}"
            );
            // The two methods share the discretization and the rounding: bit-identical.
            assert_eq!(from_field, from_search, "seed {seed} {cell:?}");
        }
        // Outside the region the field reports the cap.
        assert_eq!(field.distance_at_cell_m(CellIndex::new(1000, 0)), max_distance_m);
    }
}

/// One occupied cell (10, 0), centred at (0.525, 0.025) m; the sensor at the centre of (0, 0).
fn one_obstacle() -> OccupancyGrid {
    let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
    grid.add_log_odds(&[(CellIndex::new(10, 0), 2.0)]).unwrap();
    grid
}

#[test]
fn scan_log_likelihood_matches_table_6_3_by_hand() {
    let grid = one_obstacle();
    let model = LikelihoodFieldModel { z_hit: 0.95, z_rand: 0.05, sigma_hit_m: 0.1 };
    let pose = Pose2::new(0.025, 0.025, 0.0);
    // Beam 0 ends at x = 0.425 (cell 8): 2 cells = 0.1 m from the obstacle. Beam 1 has no
    // return and beam 2 is invalid: neither contributes (Table 6.3 skips z_max readings).
    let scan = Scan {
        angle_min_rad: 0.0,
        angle_increment_rad: 0.5,
        range_min_m: 0.05,
        range_max_m: 8.0,
        ranges_m: vec![0.4, f32::INFINITY, f32::NAN],
    };
    // q = z_hit · exp(−d²/2σ²) / (σ√2π) + z_rand / z_max with d = σ = 0.1, z_max = 8.
    let gaussian = (-0.5f64).exp() / (0.1 * (2.0 * std::f64::consts::PI).sqrt());
    let expected = (0.95 * gaussian + 0.05 / 8.0).ln();
    assert!((expected - 0.835_07).abs() < 1e-5, "hand value {expected}");
    let field =
        LikelihoodField::compute(&grid, grid.rect_around(&pose.translation(), 2.0).unwrap(), 1.0, THRESHOLD)
            .unwrap();
    let search = NearestObstacleSearch::new(&grid, 1.0, THRESHOLD).unwrap();
    for (what, ll) in [
        ("field", scan_log_likelihood(&field, &pose, &scan, &model).unwrap()),
        ("search", scan_log_likelihood(&search, &pose, &scan, &model).unwrap()),
    ] {
        assert!((ll - expected).abs() < 1e-6, "{what}: {ll} vs {expected}");
    }
    // Far from everything the cap applies: d = max_distance = 1 m.
    let lost = Pose2::new(0.025, 5.025, 0.0);
    let capped =
        (0.95 * (-0.5f64 * 100.0).exp() / (0.1 * (2.0 * std::f64::consts::PI).sqrt()) + 0.05 / 8.0).ln();
    let ll = scan_log_likelihood(&search, &lost, &scan, &model).unwrap();
    assert!((ll - capped).abs() < 1e-9, "{ll} vs {capped}");
}

#[test]
fn scan_likelihood_peaks_at_the_true_pose() {
    let map = build_map(&room(), &room_mapping_poses(), &LIDAR, &mut ChaCha8Rng::seed_from_u64(1));
    let model = LikelihoodFieldModel::default();
    let mut rng = ChaCha8Rng::seed_from_u64(33);
    let truth = Pose2::new(0.4, -0.7, 2.2);
    let scan = raycast(&room(), &truth, &LIDAR, &mut rng);
    let field =
        LikelihoodField::compute(&map, map.rect_around(&truth.translation(), 9.0).unwrap(), 0.5, THRESHOLD)
            .unwrap();
    let search = NearestObstacleSearch::new(&map, 0.5, THRESHOLD).unwrap();
    let at_truth = scan_log_likelihood(&field, &truth, &scan, &model).unwrap();
    assert_eq!(at_truth, scan_log_likelihood(&search, &truth, &scan, &model).unwrap());
    let deg = 1f64.to_radians();
    for (dx, dy, dt) in [
        (0.1, 0.0, 0.0),
        (-0.1, 0.0, 0.0),
        (0.0, 0.1, 0.0),
        (0.0, -0.1, 0.0),
        (0.0, 0.0, 2.0 * deg),
        (0.0, 0.0, -2.0 * deg),
    ] {
        let off = Pose2::new(truth.x + dx, truth.y + dy, truth.theta + dt);
        let ll = scan_log_likelihood(&field, &off, &scan, &model).unwrap();
        assert!(ll < at_truth, "offset ({dx}, {dy}, {dt}): {ll} >= {at_truth} at the truth");
    }
}

#[test]
fn bad_model_and_field_parameters_are_named() {
    let grid = one_obstacle();
    let pose = Pose2::identity();
    let scan = Scan {
        angle_min_rad: 0.0,
        angle_increment_rad: 0.1,
        range_min_m: 0.0,
        range_max_m: 5.0,
        ranges_m: vec![1.0],
    };
    let search = NearestObstacleSearch::new(&grid, 1.0, THRESHOLD).unwrap();
    let name = |model: LikelihoodFieldModel| match scan_log_likelihood(&search, &pose, &scan, &model) {
        Err(GridError::InvalidParameter { name, .. }) => name,
        other => panic!("expected InvalidParameter, got {other:?}"),
    };
    assert_eq!(name(LikelihoodFieldModel { z_rand: 0.2, ..Default::default() }), "z_rand");
    assert_eq!(name(LikelihoodFieldModel { sigma_hit_m: 0.0, ..Default::default() }), "sigma_hit_m");
    assert_eq!(name(LikelihoodFieldModel { z_hit: -1.0, ..Default::default() }), "z_hit");
    assert!(matches!(
        NearestObstacleSearch::new(&grid, f64::NAN, THRESHOLD),
        Err(GridError::InvalidParameter { name: "max_distance_m", .. })
    ));
    let region = CellRect::spanning(CellIndex::new(0, 0), CellIndex::new(1 << 14, 1 << 14));
    assert!(matches!(
        LikelihoodField::compute(&grid, region, 0.1, THRESHOLD),
        Err(GridError::RegionTooLarge { .. })
    ));
}
