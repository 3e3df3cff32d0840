//! How well two occupancy grids in the same frame agree on where the obstacles are.
//!
//! An evaluation measure, not part of any filter: a SLAM run's map against a map built from
//! reference poses with the same scans and sensor model (the "known poses" mapping of
//! Probabilistic Robotics ch. 9). Both grids are thresholded into occupied cells, and each
//! occupied cell of one counts as matched when the other has an occupied cell within
//! `tolerance_cells` (Chebyshev distance, so a 3 × 3 block for one cell):
//! - **precision**: the estimate's occupied cells that the reference has within the tolerance.
//!   A doubled wall (a loop that failed to close) or a smeared one lowers it: half the cells of
//!   a doubled wall have no reference wall near them;
//! - **recall**: the reference's occupied cells that the estimate has within the tolerance.
//!   A wall the estimate misplaces, or never drew, lowers it.
//!
//! This is the occupied-cell form of the map-comparison scores used for grid SLAM when no
//! surveyed floor plan exists (e.g. Kümmerle et al. 2009 argue for comparing against a
//! reference built from trusted poses rather than trusting a map's looks). It needs no
//! alignment only because both grids share a frame: a known start pose.

use super::{CellIndex, OccupancyGrid, log_odds_from_probability};
use std::collections::HashSet;

/// ROS `map_server`'s default `occupied_thresh`: a cell is an obstacle at p ≥ 0.65 (also the
/// threshold the server's `grid.yaml` declares and its images use).
pub const OCCUPIED_PROBABILITY: f64 = 0.65;

/// The two fractions of [`occupied_agreement`], each in `[0, 1]`, with the counts behind them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OccupiedAgreement {
    /// Occupied cells of the estimate with a reference occupied cell within the tolerance,
    /// over the estimate's occupied cells (1 when the estimate has none).
    pub precision: f64,
    /// Occupied cells of the reference with an estimate occupied cell within the tolerance,
    /// over the reference's occupied cells (1 when the reference has none).
    pub recall: f64,
    /// Occupied cells of the estimate.
    pub estimate_cells: usize,
    /// Occupied cells of the reference.
    pub reference_cells: usize,
}

/// The cells of `grid` whose occupancy probability is at least `min_probability`.
fn occupied_cells(grid: &OccupancyGrid, min_probability: f64) -> HashSet<CellIndex> {
    let min_log_odds = log_odds_from_probability(min_probability as f32);
    grid.tiles()
        .flat_map(|(index, tile)| {
            tile.log_odds()
                .iter()
                .enumerate()
                .filter(move |&(_, &l)| l >= min_log_odds)
                .map(move |(k, _)| index.cell_at(k))
        })
        .collect()
}

/// The share of `cells` that have a cell of `other` within `tolerance` (Chebyshev).
fn share_near(cells: &HashSet<CellIndex>, other: &HashSet<CellIndex>, tolerance: i32) -> f64 {
    if cells.is_empty() {
        return 1.0;
    }
    let near = cells
        .iter()
        .filter(|c| {
            (-tolerance..=tolerance).any(|dy| {
                (-tolerance..=tolerance).any(|dx| other.contains(&CellIndex::new(c.x + dx, c.y + dy)))
            })
        })
        .count();
    near as f64 / cells.len() as f64
}

/// Precision and recall of `estimate`'s occupied cells against `reference`'s (module docs),
/// with cells occupied at p ≥ `min_probability` and matched within `tolerance_cells`.
/// Both grids must be in the same frame at the same resolution; `None` if the resolutions
/// differ, the probability is outside (0, 1), or the tolerance is negative.
pub fn occupied_agreement(
    estimate: &OccupancyGrid,
    reference: &OccupancyGrid,
    min_probability: f64,
    tolerance_cells: i32,
) -> Option<OccupiedAgreement> {
    if estimate.resolution_m() != reference.resolution_m()
        || !(min_probability > 0.0 && min_probability < 1.0)
        || tolerance_cells < 0
    {
        return None;
    }
    let (ours, theirs) =
        (occupied_cells(estimate, min_probability), occupied_cells(reference, min_probability));
    Some(OccupiedAgreement {
        precision: share_near(&ours, &theirs, tolerance_cells),
        recall: share_near(&theirs, &ours, tolerance_cells),
        estimate_cells: ours.len(),
        reference_cells: theirs.len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridConfig;

    /// A grid with the given cells saturated occupied and a free cell next to each.
    fn grid_with(cells: &[(i32, i32)]) -> OccupancyGrid {
        let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
        let mut updates: Vec<_> = cells.iter().map(|&(x, y)| (CellIndex::new(x, y), 3.0)).collect();
        // Free cells are not obstacles and must not count.
        updates.extend(cells.iter().map(|&(x, y)| (CellIndex::new(x, y + 40), -2.0)));
        grid.add_log_odds(&updates).unwrap();
        grid
    }

    fn wall(x: i32, ys: std::ops::Range<i32>) -> Vec<(i32, i32)> {
        ys.map(|y| (x, y)).collect()
    }

    #[test]
    fn a_map_agrees_with_itself_and_with_a_one_cell_shift_within_one_cell() {
        let reference = grid_with(&wall(10, -20..20));
        let same = occupied_agreement(&reference, &reference, OCCUPIED_PROBABILITY, 0).unwrap();
        assert_eq!((same.precision, same.recall), (1.0, 1.0));
        assert_eq!(same.estimate_cells, 40);

        let shifted = grid_with(&wall(11, -20..20));
        let within_one = occupied_agreement(&shifted, &reference, OCCUPIED_PROBABILITY, 1).unwrap();
        assert_eq!((within_one.precision, within_one.recall), (1.0, 1.0));
        let exact = occupied_agreement(&shifted, &reference, OCCUPIED_PROBABILITY, 0).unwrap();
        assert_eq!((exact.precision, exact.recall), (0.0, 0.0));
    }

    #[test]
    fn a_doubled_wall_halves_precision_and_a_missing_one_halves_recall() {
        let reference = grid_with(&wall(10, 0..30));
        let doubled = grid_with(&[wall(10, 0..30), wall(16, 0..30)].concat());
        let a = occupied_agreement(&doubled, &reference, OCCUPIED_PROBABILITY, 1).unwrap();
        assert_eq!((a.precision, a.recall), (0.5, 1.0));

        let two_walls = grid_with(&[wall(10, 0..30), wall(-10, 0..30)].concat());
        let one_wall = grid_with(&wall(10, 0..30));
        let b = occupied_agreement(&one_wall, &two_walls, OCCUPIED_PROBABILITY, 1).unwrap();
        assert_eq!((b.precision, b.recall), (1.0, 0.5));
        assert_eq!((b.estimate_cells, b.reference_cells), (30, 60));
    }

    #[test]
    fn cells_below_the_threshold_are_not_obstacles() {
        let mut faint = OccupancyGrid::new(GridConfig::default()).unwrap();
        // p = 0.6 < 0.65 everywhere on the wall.
        let updates: Vec<_> =
            (0..10).map(|y| (CellIndex::new(0, y), log_odds_from_probability(0.6))).collect();
        faint.add_log_odds(&updates).unwrap();
        let reference = grid_with(&wall(0, 0..10));
        let a = occupied_agreement(&faint, &reference, OCCUPIED_PROBABILITY, 1).unwrap();
        assert_eq!((a.estimate_cells, a.precision, a.recall), (0, 1.0, 0.0));
    }

    #[test]
    fn mismatched_grids_and_bad_parameters_are_refused() {
        let reference = grid_with(&wall(0, 0..10));
        let coarse = OccupancyGrid::new(GridConfig { resolution_m: 0.1, ..GridConfig::default() }).unwrap();
        assert!(occupied_agreement(&coarse, &reference, OCCUPIED_PROBABILITY, 1).is_none());
        for p in [0.0, 1.0, f64::NAN] {
            assert!(occupied_agreement(&reference, &reference, p, 1).is_none(), "{p}");
        }
        assert!(occupied_agreement(&reference, &reference, OCCUPIED_PROBABILITY, -1).is_none());
    }
}
