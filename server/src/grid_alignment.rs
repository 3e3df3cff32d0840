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
//!   40 m map pair takes about a second (`docs/BENCHMARKS.md`), so it is repeated when the
//!   maps have something new to say, not on every change;
//! - both hold at least [`GridAlignmentSettings::min_tiles`] tiles;
//! - no earlier attempt of `b` is still running.
//!
//! # Where the search runs
//! An attempt is a list of [`GridAlignmentJob`]s (one per reference), each holding snapshots
//! of the two grids, issued by [`GridAligner::poll_jobs`]. [`GridAlignmentJob::run`] is the
//! search, a pure function of the job; [`GridAligner::complete`] takes its result back and
//! hands an accepted alignment to the aligner. [`GridAligner::poll`] does all three in line
//! (replays and tests: deterministic). The server's shell runs the jobs on a worker thread
//! instead, so seconds of search never hold back the messages the fusion task applies. A
//! result for a robot that restarted since (a new map frame) is dropped and counted as stale.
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

use fleetmap_proto::{GRID_TILE_CELL_COUNT, TileCells};
use fleetmap_slam::alignment::{GridAlignmentConfig, GridAlignmentOutcome, GridRefusalReason, align_grids};
use fleetmap_slam::grid::{GridConfig, OccupancyGrid, TILE_CELLS, TileIndex};

use crate::alignment::Aligner;
use crate::grid::{GridStore, Layer, TileKey};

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
    /// Results dropped because the robot or the reference restarted while the search ran.
    pub stale: u64,
    /// Searches issued and not yet completed.
    pub running: u64,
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
    /// Counts the robot's restarts: a result issued before one is stale.
    epoch: u64,
}

/// One grid alignment to run: robot `robot`'s grid against reference `reference`'s, on
/// snapshots of both taken when it was issued.
#[derive(Debug, Clone)]
pub struct GridAlignmentJob {
    robot: u32,
    reference: u32,
    epochs: (u64, u64),
    grid_reference: Arc<OccupancyGrid>,
    grid_robot: Arc<OccupancyGrid>,
    config: GridAlignmentConfig,
}

impl GridAlignmentJob {
    /// The robot index this job aligns.
    pub fn robot(&self) -> u32 {
        self.robot
    }

    /// Runs the search ([`align_grids`]): pure, deterministic, and seconds long on large
    /// maps, so the caller chooses the thread.
    pub fn run(self) -> GridAlignmentResult {
        let outcome = align_grids(&self.grid_reference, &self.grid_robot, &self.config);
        GridAlignmentResult { robot: self.robot, reference: self.reference, epochs: self.epochs, outcome }
    }
}

/// What a [`GridAlignmentJob`] found, for [`GridAligner::complete`].
#[derive(Debug, Clone)]
pub struct GridAlignmentResult {
    robot: u32,
    reference: u32,
    epochs: (u64, u64),
    outcome: Result<GridAlignmentOutcome, fleetmap_slam::alignment::GridAlignmentError>,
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
            state.epoch += 1;
        }
    }

    /// The attempt key if robot `b` should be attempted at `now_s` once its rate limit
    /// allows (see [`AttemptKey::due_after`]).
    fn wants_attempt(&self, b: u32, now_s: f64, grids: &GridStore, aligner: &Aligner) -> Option<AttemptKey> {
        if grids.robot_tile_count(b) < self.settings.min_tiles
            || self.robots.get(b as usize).is_some_and(|r| r.counts.running > 0)
        {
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

    /// Runs the grid alignments that are due (see the module docs) in line and hands the
    /// accepted ones to `aligner`. `robot_ids` are the robots' ids by index. Returns how many
    /// candidates were added.
    pub fn poll(
        &mut self,
        now_s: f64,
        robot_ids: &[&str],
        grids: &GridStore,
        aligner: &mut Aligner,
    ) -> usize {
        let jobs = self.poll_jobs(now_s, robot_ids, grids, aligner);
        jobs.into_iter().map(|job| usize::from(self.complete(now_s, job.run(), aligner))).sum()
    }

    /// The grid alignments that are due (see the module docs), robots in id order and each
    /// robot's references in id order; each robot's attempt is recorded as made. Every job
    /// must come back through [`Self::complete`] (or the robot is reset): until then its robot
    /// is not attempted again.
    pub fn poll_jobs(
        &mut self,
        now_s: f64,
        robot_ids: &[&str],
        grids: &GridStore,
        aligner: &Aligner,
    ) -> Vec<GridAlignmentJob> {
        let Some(resolution_mm) = grids.resolution_mm() else { return Vec::new() };
        self.robots.resize_with(robot_ids.len().max(self.robots.len()), RobotGridAlignment::default);
        let mut order: Vec<u32> = (0..robot_ids.len() as u32).collect();
        order.sort_by(|&a, &b| robot_ids[a as usize].cmp(robot_ids[b as usize]));
        let mut jobs = Vec::new();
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
                let (Some(grid_reference), Some(grid_robot)) = (grid_r, grid_b.clone()) else {
                    self.robots[b as usize].counts.errors += 1;
                    continue;
                };
                self.robots[b as usize].counts.running += 1;
                jobs.push(GridAlignmentJob {
                    robot: b,
                    reference: r,
                    epochs: (self.robots[b as usize].epoch, self.robots[r as usize].epoch),
                    grid_reference,
                    grid_robot,
                    config: self.settings.config,
                });
            }
            let state = &mut self.robots[b as usize];
            state.attempted = Some(key);
            state.last_attempt_s = Some(now_s);
        }
        jobs
    }

    /// A job of robot `robot` that will never complete (the thread running it failed): counted
    /// as an error, and the robot can be attempted again.
    pub fn abandon(&mut self, robot: u32) {
        if let Some(state) = self.robots.get_mut(robot as usize) {
            state.counts.running = state.counts.running.saturating_sub(1);
            state.counts.errors += 1;
        }
    }

    /// Takes a job's result back: counts it, and hands an accepted alignment to `aligner`
    /// unless the robot or the reference restarted since the job was issued. Returns whether
    /// a candidate was added.
    pub fn complete(&mut self, now_s: f64, result: GridAlignmentResult, aligner: &mut Aligner) -> bool {
        let (b, r) = (result.robot as usize, result.reference as usize);
        let (Some(epoch_b), Some(epoch_r)) =
            (self.robots.get(b).map(|s| s.epoch), self.robots.get(r).map(|s| s.epoch))
        else {
            return false;
        };
        let counts = &mut self.robots[b].counts;
        counts.running = counts.running.saturating_sub(1);
        if result.epochs != (epoch_b, epoch_r) {
            counts.stale += 1;
            return false;
        }
        counts.attempts += 1;
        match result.outcome {
            Ok(GridAlignmentOutcome::Aligned(found)) => {
                if aligner.add_candidate(now_s, result.robot, result.reference, &found.candidate(0)).is_ok() {
                    counts.accepted += 1;
                    true
                } else {
                    counts.errors += 1;
                    false
                }
            }
            Ok(GridAlignmentOutcome::Refused(refusal)) => {
                counts.refused(refusal.reason);
                false
            }
            Err(_) => {
                counts.errors += 1;
                false
            }
        }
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
    grid_of_tiles(grids.robot_tiles(robot).map(|(key, _, cells)| (key, cells)), resolution_mm)
}

/// A layer of a grid snapshot (the merged grid, or one robot's) as an [`OccupancyGrid`], as
/// [`store_grid`] makes one.
pub fn layer_grid(layer: &Layer, resolution_mm: u16) -> Option<OccupancyGrid> {
    grid_of_tiles(layer.tiles.iter().map(|(&key, cells)| (key, &**cells)), resolution_mm)
}

/// Quantized tiles as an [`OccupancyGrid`] whose clamps hold every quantized value.
fn grid_of_tiles<'a>(
    tiles: impl Iterator<Item = (TileKey, &'a TileCells)>,
    resolution_mm: u16,
) -> Option<OccupancyGrid> {
    const _: () = assert!(TILE_CELLS == GRID_TILE_CELL_COUNT);
    let limit = fleetmap_proto::grid::dequantize_log_odds(i8::MAX);
    let config = GridConfig {
        resolution_m: f64::from(resolution_mm) / 1000.0,
        log_odds_min: -limit - 1.0,
        log_odds_max: limit + 1.0,
    };
    let tiles: BTreeMap<TileIndex, [f32; TILE_CELLS]> = tiles
        .map(|((x, y), cells)| (TileIndex::new(x, y), cells.map(fleetmap_proto::grid::dequantize_log_odds)))
        .collect();
    OccupancyGrid::from_tiles(config, tiles).ok()
}
