//! Sans-IO grid-map alignment for robots that start at unknown poses: when and between whom
//! [`fleetmap_slam::alignment::align_grids`] runs, and its accepted results handed to the
//! [`Aligner`] as [`CandidateKind::Grid`](fleetmap_slam::alignment::CandidateKind::Grid)
//! candidates.
//!
//! Like the landmark alignment ([`crate::alignment`]), for every robot `b` that is not the
//! anchor, [`GridAligner::poll`] aligns `b`'s grid against each *reference* — an aligned robot
//! not aligned through `b` — when all of these hold:
//! - at least [`GridAlignmentSettings::interval_s`] passed since `b`'s last grid attempt;
//! - since that attempt the set of references or a reference's transform changed, or `b`'s or
//!   a reference's grid grew by [`GridAlignmentSettings::min_growth`] of its tiles, or any
//!   tile changed and [`GridAlignmentSettings::refresh_s`] passed. A global search over a
//!   40 m map pair takes about a second (`docs/BENCHMARKS.md`), in the fusion task, so it is
//!   repeated when the maps have something new to say, not on every change;
//! - both hold at least [`GridAlignmentSettings::min_tiles`] tiles.
//!
//! The grids are the server's copies of the robots' maps (quantized log-odds, the same
//! tiles the robots' own layers serve), in each robot's own frame. An accepted alignment
//! `reference_from_b` goes to [`Aligner::add_candidate`]; PCM then decides with the other
//! candidates, so one grid alignment never aligns a robot alone (three mutually consistent
//! candidates do, by default), and a wrong one outside the clique moves nothing.
//!
//! Everything is a function of the stored tiles, the alignment state and `now_s`: robots are
//! visited in id order and references in id order, and `align_grids` is deterministic.

use std::collections::BTreeMap;
use std::sync::Arc;

use fleetmap_proto::GRID_TILE_CELL_COUNT;
use fleetmap_slam::alignment::{GridAlignmentConfig, GridAlignmentOutcome, GridRefusalReason, align_grids};
use fleetmap_slam::grid::{GridConfig, OccupancyGrid, TILE_CELLS, TileIndex};

use crate::alignment::Aligner;
use crate::grid::GridStore;

/// When grid alignment runs, and its settings.
#[derive(Debug, Clone, PartialEq)]
pub struct GridAlignmentSettings {
    /// Least time between two grid-alignment attempts of one robot \[s\]. Default 5 s.
    pub interval_s: f64,
    /// A grid that grew by this share of its tiles since the last attempt (the robot's or a
    /// reference's) is attempted again. Default 0.1.
    pub min_growth: f64,
    /// Any other change of the grids is attempted again after this long \[s\]. Default 60 s.
    pub refresh_s: f64,
    /// Grids with fewer tiles are not aligned. Default 12 (about 30 m² at 5 cm).
    pub min_tiles: usize,
    /// Settings of `align_grids`.
    pub config: GridAlignmentConfig,
}

impl Default for GridAlignmentSettings {
    fn default() -> Self {
        Self {
            interval_s: 5.0,
            min_growth: 0.1,
            refresh_s: 60.0,
            min_tiles: 12,
            config: GridAlignmentConfig::default(),
        }
    }
}

/// Counters of the grid alignment, per robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, utoipa::ToSchema)]
pub struct GridAlignmentCounts {
    /// `align_grids` runs (one per reference per attempt).
    pub attempts: u64,
    /// Accepted alignments handed to the aligner.
    pub accepted: u64,
    /// Refusals, by reason.
    pub refused_too_few_cells: u64,
    /// No hypothesis anywhere (nothing overlaps).
    pub refused_no_hypothesis: u64,
    /// Too little overlap.
    pub refused_little_overlap: u64,
    /// Too little agreement.
    pub refused_disagreement: u64,
    /// Walls across the other map's free space.
    pub refused_contradicted: u64,
    /// No free space in common.
    pub refused_no_shared_space: u64,
    /// A distinct rival fits nearly as well.
    pub refused_ambiguous: u64,
    /// Errors (invalid input that got through; counted, never fatal).
    pub errors: u64,
}

impl GridAlignmentCounts {
    fn refused(&mut self, reason: GridRefusalReason) {
        let counter = match reason {
            GridRefusalReason::TooFewCells => &mut self.refused_too_few_cells,
            GridRefusalReason::NoHypothesis => &mut self.refused_no_hypothesis,
            GridRefusalReason::TooLittleOverlap => &mut self.refused_little_overlap,
            GridRefusalReason::Disagreement => &mut self.refused_disagreement,
            GridRefusalReason::Contradicted => &mut self.refused_contradicted,
            GridRefusalReason::NoSharedSpace => &mut self.refused_no_shared_space,
            GridRefusalReason::Ambiguous => &mut self.refused_ambiguous,
        };
        *counter += 1;
    }
}

/// What an attempt saw of one grid: its tile count and tile generation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct GridSeen {
    tiles: usize,
    generation: u64,
}

/// What an attempt saw: the robot's grid and `(reference, its grid, its transform version)`
/// per reference.
#[derive(Debug, Clone, PartialEq, Eq)]
struct AttemptKey {
    own: GridSeen,
    refs: Vec<(u32, GridSeen, u64)>,
}

impl AttemptKey {
    /// Whether `self` (now) warrants a new attempt after `last`, `since_s` after it: another
    /// reference set or reference transform, a grid grown by `min_growth`, or any change once
    /// `refresh_s` passed.
    fn due_after(&self, last: &AttemptKey, since_s: f64, settings: &GridAlignmentSettings) -> bool {
        let grown = |now: &GridSeen, then: &GridSeen| {
            now.tiles as f64 >= (1.0 + settings.min_growth) * then.tiles as f64
        };
        let same_refs = self.refs.len() == last.refs.len()
            && self.refs.iter().zip(&last.refs).all(|(a, b)| a.0 == b.0 && a.2 == b.2);
        if !same_refs {
            return true;
        }
        let any_grown =
            grown(&self.own, &last.own) || self.refs.iter().zip(&last.refs).any(|(a, b)| grown(&a.1, &b.1));
        any_grown || (self != last && since_s >= settings.refresh_s)
    }
}

#[derive(Debug, Clone, Default)]
struct RobotGridAlignment {
    last_attempt_s: Option<f64>,
    attempted: Option<AttemptKey>,
    counts: GridAlignmentCounts,
    /// The robot's tiles as a grid, and the tile generation it was built from.
    grid: Option<(u64, Arc<OccupancyGrid>)>,
}

/// Grid-alignment state of the fleet. See the [module docs](self).
#[derive(Debug, Clone)]
pub struct GridAligner {
    settings: GridAlignmentSettings,
    robots: Vec<RobotGridAlignment>,
}

impl GridAligner {
    /// No robots yet.
    pub fn new(settings: GridAlignmentSettings) -> Self {
        Self { settings, robots: Vec::new() }
    }

    /// Counters of robot `index`.
    pub fn counts(&self, index: u32) -> GridAlignmentCounts {
        self.robots.get(index as usize).map_or_else(GridAlignmentCounts::default, |r| r.counts)
    }

    /// Robot `index` restarted (a new map frame): its next attempt runs as soon as its grid
    /// allows.
    pub fn reset_robot(&mut self, index: u32) {
        if let Some(state) = self.robots.get_mut(index as usize) {
            state.attempted = None;
            state.last_attempt_s = None;
            state.grid = None;
        }
    }

    /// The attempt key if robot `b` should be attempted at `now_s` once its rate limit
    /// allows (see [`AttemptKey::due_after`]).
    fn wants_attempt(&self, b: u32, now_s: f64, grids: &GridStore, aligner: &Aligner) -> Option<AttemptKey> {
        if grids.robot_tile_count(b) < self.settings.min_tiles {
            return None;
        }
        let seen =
            |r: u32| GridSeen { tiles: grids.robot_tile_count(r), generation: grids.robot_generation(r) };
        let refs: Vec<(u32, GridSeen, u64)> = aligner
            .usable_references(b)
            .into_iter()
            .filter(|&(r, _)| grids.robot_tile_count(r) >= self.settings.min_tiles)
            .map(|(r, version)| (r, seen(r), version))
            .collect();
        if refs.is_empty() {
            return None;
        }
        let key = AttemptKey { own: seen(b), refs };
        let state = self.robots.get(b as usize);
        match state.and_then(|r| r.attempted.as_ref().zip(r.last_attempt_s)) {
            Some((last, at_s)) if !key.due_after(last, now_s - at_s, &self.settings) => None,
            _ => Some(key),
        }
    }

    /// Whether some robot's grid changed since its last attempt: the shell should poll again
    /// later (an attempt may come due with the rate limit or the refresh time).
    pub fn pending(&self, robots: usize, grids: &GridStore, aligner: &Aligner) -> bool {
        (0..robots as u32).any(|b| self.wants_attempt(b, f64::INFINITY, grids, aligner).is_some())
    }

    /// Runs the grid alignments that are due (see the module docs) and hands the accepted
    /// ones to `aligner`. `robot_ids` are the robots' ids by index. Returns how many
    /// candidates were added.
    pub fn poll(
        &mut self,
        now_s: f64,
        robot_ids: &[&str],
        grids: &GridStore,
        aligner: &mut Aligner,
    ) -> usize {
        let Some(resolution_mm) = grids.resolution_mm() else { return 0 };
        self.robots.resize_with(robot_ids.len().max(self.robots.len()), RobotGridAlignment::default);
        let mut order: Vec<u32> = (0..robot_ids.len() as u32).collect();
        order.sort_by(|&a, &b| robot_ids[a as usize].cmp(robot_ids[b as usize]));
        let mut added = 0;
        for &b in &order {
            let due =
                self.robots[b as usize].last_attempt_s.is_none_or(|t| now_s - t >= self.settings.interval_s);
            if !due {
                continue;
            }
            let Some(key) = self.wants_attempt(b, now_s, grids, aligner) else { continue };
            let mut refs: Vec<u32> = key.refs.iter().map(|&(r, _, _)| r).collect();
            refs.sort_by(|&x, &y| robot_ids[x as usize].cmp(robot_ids[y as usize]));
            let grid_b = self.grid_of(b, grids, resolution_mm);
            for r in refs {
                let grid_r = self.grid_of(r, grids, resolution_mm);
                let (Some(grid_r), Some(grid_b)) = (grid_r, grid_b.clone()) else {
                    self.robots[b as usize].counts.errors += 1;
                    continue;
                };
                let counts = &mut self.robots[b as usize].counts;
                counts.attempts += 1;
                match align_grids(&grid_r, &grid_b, &self.settings.config) {
                    Ok(GridAlignmentOutcome::Aligned(found)) => {
                        if aligner.add_candidate(now_s, b, r, &found.candidate(0)).is_ok() {
                            counts.accepted += 1;
                            added += 1;
                        } else {
                            counts.errors += 1;
                        }
                    }
                    Ok(GridAlignmentOutcome::Refused(refusal)) => counts.refused(refusal.reason),
                    Err(_) => counts.errors += 1,
                }
            }
            let state = &mut self.robots[b as usize];
            state.attempted = Some(key);
            state.last_attempt_s = Some(now_s);
        }
        added
    }

    /// Robot `robot`'s tiles as an [`OccupancyGrid`], rebuilt only when its tiles changed;
    /// `None` if they do not make a grid (cannot happen for tiles the core validated).
    fn grid_of(&mut self, robot: u32, grids: &GridStore, resolution_mm: u16) -> Option<Arc<OccupancyGrid>> {
        let generation = grids.robot_generation(robot);
        let state = &mut self.robots[robot as usize];
        if let Some((g, grid)) = &state.grid
            && *g == generation
        {
            return Some(grid.clone());
        }
        let grid = Arc::new(store_grid(grids, robot, resolution_mm)?);
        state.grid = Some((generation, grid.clone()));
        Some(grid)
    }
}

/// A robot's stored tiles as an [`OccupancyGrid`] of dequantized log-odds (the wire's and the
/// grid's tiles have the same side and cell order).
pub fn store_grid(grids: &GridStore, robot: u32, resolution_mm: u16) -> Option<OccupancyGrid> {
    const _: () = assert!(TILE_CELLS == GRID_TILE_CELL_COUNT);
    let limit = fleetmap_proto::grid::dequantize_log_odds(i8::MAX);
    let config = GridConfig {
        resolution_m: f64::from(resolution_mm) / 1000.0,
        log_odds_min: -limit - 1.0,
        log_odds_max: limit + 1.0,
    };
    let tiles: BTreeMap<TileIndex, [f32; TILE_CELLS]> = grids
        .robot_tiles(robot)
        .map(|((x, y), _, cells)| {
            (TileIndex::new(x, y), cells.map(fleetmap_proto::grid::dequantize_log_odds))
        })
        .collect();
    OccupancyGrid::from_tiles(config, tiles).ok()
}
