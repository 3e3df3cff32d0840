//! The inverse sensor model and scan integration against hand-computed cells, and a property
//! test of the once-per-scan, hits-first rule on random scans.
//!
//! The grid is 5 cm; the sensor sits at (0.025, 0.025), the centre of cell (0, 0), so a beam
//! along ±x stays in row 0 and crosses a cell boundary every 5 cm.

use fleetmap_slam::Pose2;
use fleetmap_slam::grid::{
    CellIndex, CellRay, GridConfig, GridError, InverseSensorModel, OccupancyGrid, Reading, Scan,
    SubcellPoint, cell_of_point,
};
use nalgebra::Vector2;
use proptest::prelude::*;
use std::collections::{BTreeMap, BTreeSet};

const CENTRE_OF_CELL_0: Pose2 = Pose2 { x: 0.025, y: 0.025, theta: 0.0 };

fn model() -> InverseSensorModel {
    InverseSensorModel::default()
}

fn grid() -> OccupancyGrid {
    OccupancyGrid::new(GridConfig::default()).unwrap()
}

fn scan(angle_min_rad: f64, angle_increment_rad: f64, ranges_m: Vec<f32>, range_max_m: f64) -> Scan {
    Scan { angle_min_rad, angle_increment_rad, range_min_m: 0.02, range_max_m, ranges_m }
}

/// Every cell whose log-odds is not the prior.
fn observed(grid: &OccupancyGrid) -> BTreeMap<CellIndex, f32> {
    let mut cells = BTreeMap::new();
    for (index, tile) in grid.tiles() {
        for (i, &l) in tile.log_odds().iter().enumerate() {
            if l != 0.0 {
                cells.insert(index.cell_at(i), l);
            }
        }
    }
    cells
}

fn row0(xs: impl IntoIterator<Item = i32>, value: f32) -> Vec<(CellIndex, f32)> {
    xs.into_iter().map(|x| (CellIndex::new(x, 0), value)).collect()
}

#[test]
fn hit_frees_the_cells_before_it_and_occupies_its_own() {
    let mut g = grid();
    let m = model();
    // 0.5 m along +x: the end point x = 0.525 is in cell 10.
    let report = g.integrate_scan(&m, &CENTRE_OF_CELL_0, &scan(0.0, 0.0, vec![0.5], 8.0)).unwrap();
    let mut expected = row0(0..=9, m.log_odds_free);
    expected.push((CellIndex::new(10, 0), m.log_odds_occupied));
    assert_eq!(observed(&g), expected.into_iter().collect());
    assert_eq!((report.hits, report.misses, report.skipped, report.cells_marked), (1, 0, 0, 11));
    assert!((g.probability(CellIndex::new(10, 0)) - 0.7).abs() < 1e-6);
    assert!((g.probability(CellIndex::new(3, 0)) - 0.4).abs() < 1e-6);
    assert_eq!(g.probability(CellIndex::new(11, 0)), 0.5);
}

#[test]
fn hit_in_negative_coordinates_across_a_tile_boundary() {
    let mut g = grid();
    let m = model();
    // 0.3 m along −x: x = −0.275 lies in cell ⌊−5.5⌋ = −6; cells 0..−5 are crossed, and the
    // step from 0 to −1 also crosses from tile 0 to tile −1.
    g.integrate_scan(&m, &CENTRE_OF_CELL_0, &scan(std::f64::consts::PI, 0.0, vec![0.3], 8.0)).unwrap();
    let mut expected = row0(-5..=0, m.log_odds_free);
    expected.push((CellIndex::new(-6, 0), m.log_odds_occupied));
    assert_eq!(observed(&g), expected.into_iter().collect());
    assert_eq!(g.tile_count(), 2);
}

#[test]
fn no_return_frees_up_to_max_range_and_occupies_nothing() {
    let m = model();
    // range_max 0.5: free to x = 0.525 (cell 10 included), whether the reading is +∞ or
    // exactly range_max.
    for reading in [f32::INFINITY, 0.5, 7.0] {
        let mut g = grid();
        let report = g.integrate_scan(&m, &CENTRE_OF_CELL_0, &scan(0.0, 0.0, vec![reading], 0.5)).unwrap();
        assert_eq!(observed(&g), row0(0..=10, m.log_odds_free).into_iter().collect(), "reading {reading}");
        assert_eq!((report.hits, report.misses), (0, 1));
    }
}

#[test]
fn usable_range_clips_a_long_hit_to_free_space() {
    let m = InverseSensorModel { usable_range_m: Some(0.3), ..model() };
    let mut g = grid();
    // A hit at 0.5 m beyond the usable 0.3 m: free to x = 0.325 (cell 6), no obstacle.
    g.integrate_scan(&m, &CENTRE_OF_CELL_0, &scan(0.0, 0.0, vec![0.5], 8.0)).unwrap();
    assert_eq!(observed(&g), row0(0..=6, m.log_odds_free).into_iter().collect());
    // A no-return beam also clears only up to the usable range.
    let mut g = grid();
    g.integrate_scan(&m, &CENTRE_OF_CELL_0, &scan(0.0, 0.0, vec![f32::INFINITY], 8.0)).unwrap();
    assert_eq!(observed(&g), row0(0..=6, m.log_odds_free).into_iter().collect());
}

#[test]
fn cells_shared_by_beams_of_one_scan_are_updated_once_and_hits_win() {
    let m = model();
    let mut g = grid();
    // Two beams 10⁻⁴ rad apart (5·10⁻⁵ m apart at 0.5 m: the same cells): one ends at 0.3 m
    // (cell 6), the other passes through cell 6 and ends at 0.5 m (cell 10).
    g.integrate_scan(&m, &CENTRE_OF_CELL_0, &scan(0.0, 1e-4, vec![0.3, 0.5], 8.0)).unwrap();
    let mut expected = row0((0..=5).chain(7..=9), m.log_odds_free);
    expected
        .extend([(CellIndex::new(6, 0), m.log_odds_occupied), (CellIndex::new(10, 0), m.log_odds_occupied)]);
    assert_eq!(observed(&g), expected.into_iter().collect());
}

#[test]
fn repeated_scans_add_up_and_clamp() {
    let m = model();
    let config = GridConfig::default();
    let mut g = grid();
    let s = scan(0.0, 0.0, vec![0.5], 8.0);
    g.integrate_scan(&m, &CENTRE_OF_CELL_0, &s).unwrap();
    g.integrate_scan(&m, &CENTRE_OF_CELL_0, &s).unwrap();
    assert_eq!(g.log_odds(CellIndex::new(10, 0)), m.log_odds_occupied + m.log_odds_occupied);
    assert_eq!(g.log_odds(CellIndex::new(4, 0)), m.log_odds_free + m.log_odds_free);
    // 20 scans: 20 · 0.85 > 3.5 and 20 · (−0.41) < −2.0, so both ends are at their clamps.
    for _ in 0..18 {
        g.integrate_scan(&m, &CENTRE_OF_CELL_0, &s).unwrap();
    }
    assert_eq!(g.log_odds(CellIndex::new(10, 0)), config.log_odds_max);
    assert_eq!(g.log_odds(CellIndex::new(4, 0)), config.log_odds_min);
    // Once saturated, another scan changes no value: no tile is touched, none gets a new version.
    let version_before = g.tile(CellIndex::new(0, 0).tile()).unwrap().version();
    let report = g.integrate_scan(&m, &CENTRE_OF_CELL_0, &s).unwrap();
    assert_eq!(report.tiles_changed, 0);
    assert_eq!(report.revision, 21);
    assert_eq!(g.tile(CellIndex::new(0, 0).tile()).unwrap().version(), version_before);
    assert_eq!(g.tiles_changed_since(version_before).count(), 0);
}

#[test]
fn invalid_readings_are_skipped() {
    let m = model();
    let mut g = grid();
    // NaN, below range_min (0.02), negative: no information. Then one real hit.
    let s = scan(0.0, 0.0, vec![f32::NAN, 0.01, -1.0, 0.5], 8.0);
    let report = g.integrate_scan(&m, &CENTRE_OF_CELL_0, &s).unwrap();
    assert_eq!((report.hits, report.misses, report.skipped), (1, 0, 3));
    assert_eq!(observed(&g).len(), 11);
    assert_eq!(s.reading(1), Reading::Invalid);
}

#[test]
fn bad_inputs_are_rejected_and_change_nothing() {
    let mut g = grid();
    let s = scan(0.0, 0.0, vec![0.5], 8.0);
    let bad_model = InverseSensorModel { log_odds_occupied: 0.0, ..model() };
    assert!(matches!(
        g.integrate_scan(&bad_model, &CENTRE_OF_CELL_0, &s),
        Err(GridError::InvalidParameter { name: "log_odds_occupied", .. })
    ));
    let bad_model = InverseSensorModel { usable_range_m: Some(-1.0), ..model() };
    assert!(matches!(
        g.integrate_scan(&bad_model, &CENTRE_OF_CELL_0, &s),
        Err(GridError::InvalidParameter { name: "usable_range_m", .. })
    ));
    let nowhere = Pose2 { x: f64::INFINITY, ..CENTRE_OF_CELL_0 };
    assert!(matches!(g.integrate_scan(&model(), &nowhere, &s), Err(GridError::OutOfBounds { .. })));
    let bad_scan = Scan { range_min_m: 9.0, ..s };
    assert!(matches!(
        g.integrate_scan(&model(), &CENTRE_OF_CELL_0, &bad_scan),
        Err(GridError::InvalidScan { field: "range_max_m", .. })
    ));
    assert_eq!((g.revision(), g.tile_count()), (0, 0));
    assert!(matches!(
        OccupancyGrid::new(GridConfig { resolution_m: 0.0, ..Default::default() }),
        Err(GridError::InvalidParameter { name: "resolution_m", .. })
    ));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    /// After one scan into an empty grid: the occupied cells are exactly the hits' end cells,
    /// the free cells exactly the other cells the beams cross, each updated once.
    #[test]
    fn one_scan_marks_hit_cells_occupied_and_crossed_cells_free_once(
        x in -3.0f64..3.0,
        y in -3.0f64..3.0,
        theta in -3.2f64..3.2,
        ranges in proptest::collection::vec(prop_oneof![0.0f32..4.0, Just(f32::INFINITY)], 1..90),
    ) {
        let pose = Pose2::new(x, y, theta);
        let m = model();
        let s = Scan {
            angle_min_rad: -1.5,
            angle_increment_rad: 3.0 / ranges.len() as f64,
            range_min_m: 0.05,
            range_max_m: 3.5,
            ranges_m: ranges,
        };
        let mut g = grid();
        g.integrate_scan(&m, &pose, &s).unwrap();

        let resolution = g.resolution_m();
        let origin = SubcellPoint::from_world(&pose.translation(), resolution).unwrap();
        let (mut hits, mut crossed) = (BTreeSet::new(), BTreeSet::new());
        for (angle, reading) in s.beams() {
            let (reach, hit) = match reading {
                Reading::Hit(r) => (r, true),
                Reading::NoReturn => (s.range_max_m, false),
                Reading::Invalid => continue,
            };
            // The same expression as the integrator, so the same end point to the last bit.
            let (sn, cs) = (pose.theta + angle).sin_cos();
            let end_m = pose.translation() + Vector2::new(cs, sn) * reach;
            let end = SubcellPoint::from_world(&end_m, resolution).unwrap();
            prop_assert_eq!(Some(end.cell()), cell_of_point(&end_m, resolution));
            let mut ray: Vec<CellIndex> = CellRay::new(origin, end).collect();
            if hit {
                hits.insert(ray.pop().unwrap());
            }
            crossed.extend(ray);
        }
        let free: BTreeSet<CellIndex> = crossed.difference(&hits).copied().collect();
        let cells = observed(&g);
        let occupied_cells: BTreeSet<CellIndex> =
            cells.iter().filter(|(_, l)| **l == m.log_odds_occupied).map(|(c, _)| *c).collect();
        let free_cells: BTreeSet<CellIndex> =
            cells.iter().filter(|(_, l)| **l == m.log_odds_free).map(|(c, _)| *c).collect();
        prop_assert_eq!(occupied_cells.len() + free_cells.len(), cells.len(), "a cell updated twice");
        prop_assert_eq!(occupied_cells, hits);
        prop_assert_eq!(free_cells, free);
    }
}
