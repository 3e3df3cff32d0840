//! GMapping's scan-matching objective evaluated at a corrected CARMEN log's own poses.
//!
//! The issue-5 accuracy target compares our grid RBPF with the poses of a GMapping
//! "corrected" log. This example asks how closely GMapping's *own* matcher agrees with those
//! poses, so that the target can be read against it. It re-implements, from the description in
//! Grisetti, Stachniss, Burgard (IEEE T-RO 23(1), 2007) and the defaults of the OpenSLAM
//! GMapping release, the three parts that decide where a scan is placed:
//! - the map: per cell, the count of beams ending in it, the count of beams crossing or ending
//!   in it, and the sum of the end points (so each occupied cell has a sub-cell mean);
//! - the score of a pose: per beam, the nearest occupied-cell mean among the 3 × 3 cells
//!   around the end point whose cell one free step back along the beam is free, contributing
//!   `exp(−d² / σ)` with σ = 0.05 (occupied: more than 10 % of the visits were hits);
//! - the hill climbing: steps of 0.05 m and 0.05 rad along ±x, ±y, ±θ, halved whenever no step
//!   improves, until five refinements brought nothing.
//!
//! Two modes:
//! - `fixed-point`: for each scan, the map is built from every earlier scan at its corrected
//!   pose and the hill climb starts at the scan's corrected pose. If the corrected poses were
//!   the optima of this objective on this map, it would not move. The distance it moves, in
//!   the laser frame, is printed.
//! - `track`: one hypothesis with exact odometry (the corrected poses' own increments): each
//!   scan is matched from the previous estimate composed with the increment, then written at
//!   the estimate. The RMS distance to the corrected poses (ATE, no alignment) is printed: what
//!   GMapping's matcher makes of the log when nothing but the matching can go wrong.
//!
//! ```sh
//! cargo run --release -p fleetmap-agent --example gmapping_objective -- \
//!     ../shared/data/carmen/intel-corrected.log --mode fixed-point --scans 400
//! ```
//!
//! Results are in `docs/BENCHMARKS.md` (issue 5).

use anyhow::Context;
use clap::{Parser, ValueEnum};
use fleetmap_agent::datasets::carmen::{CarmenLog, LaserScan};
use fleetmap_slam::geometry::Pose2;
use std::path::PathBuf;

/// GMapping's defaults (OpenSLAM release): kernel σ of the score, the hill climb's initial
/// steps, its refinements, and the fullness threshold of an occupied cell.
const SCORE_SIGMA_M2: f64 = 0.05;
const LINEAR_STEP_M: f64 = 0.05;
const ANGULAR_STEP_RAD: f64 = 0.05;
const REFINEMENTS: u32 = 5;
const FULLNESS: f64 = 0.1;

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Mode {
    FixedPoint,
    Track,
}

#[derive(Debug, Parser)]
struct Args {
    /// A corrected CARMEN log.
    log: PathBuf,
    #[arg(long, value_enum, default_value = "fixed-point")]
    mode: Mode,
    /// Use the first N scans (default: all).
    #[arg(long)]
    scans: Option<usize>,
    /// Cell side [m].
    #[arg(long, default_value_t = 0.05)]
    resolution_m: f64,
    /// Beams are written only up to this range, and a longer one marks no hit (GMapping's
    /// `maxUrange`) [m].
    #[arg(long, default_value_t = 80.0)]
    usable_range_m: f64,
}

/// One cell of GMapping's map (its `PointAccumulator`).
#[derive(Clone, Copy, Default)]
struct Cell {
    hits: u32,
    visits: u32,
    sum_x: f64,
    sum_y: f64,
}

impl Cell {
    /// Hits per visit, or −1 for a cell never seen (neither occupied nor free).
    fn fullness(&self) -> f64 {
        if self.visits == 0 { -1.0 } else { f64::from(self.hits) / f64::from(self.visits) }
    }
}

/// A square map centred on the origin, large enough for the log's poses and usable range.
struct PointMap {
    resolution_m: f64,
    side: i32,
    cells: Vec<Cell>,
}

impl PointMap {
    fn new(resolution_m: f64, half_extent_m: f64) -> Self {
        let side = 2 * (half_extent_m / resolution_m).ceil() as i32 + 1;
        Self { resolution_m, side, cells: vec![Cell::default(); (side as usize).pow(2)] }
    }

    fn cell_of(&self, x: f64, y: f64) -> (i32, i32) {
        let half = self.side / 2;
        ((x / self.resolution_m).round() as i32 + half, (y / self.resolution_m).round() as i32 + half)
    }

    fn index(&self, (i, j): (i32, i32)) -> Option<usize> {
        (i >= 0 && j >= 0 && i < self.side && j < self.side).then(|| (j * self.side + i) as usize)
    }

    fn cell(&self, at: (i32, i32)) -> Cell {
        self.index(at).map(|k| self.cells[k]).unwrap_or_default()
    }

    /// Writes a scan taken at `world_from_laser`: a visit to every cell the beam crosses
    /// (Bresenham, end excluded), and a hit with its end point in the end cell when the beam
    /// ended within the usable range.
    fn register(&mut self, world_from_laser: &Pose2, beams: &[(f64, f64)], usable_range_m: f64) {
        let (i0, j0) = self.cell_of(world_from_laser.x, world_from_laser.y);
        for &(angle, range) in beams {
            let reach = range.min(usable_range_m);
            let (s, c) = (world_from_laser.theta + angle).sin_cos();
            let (hx, hy) = (world_from_laser.x + reach * c, world_from_laser.y + reach * s);
            let (i1, j1) = self.cell_of(hx, hy);
            let (dx, dy) = ((i1 - i0).abs(), -(j1 - j0).abs());
            let (sx, sy) = ((i1 - i0).signum(), (j1 - j0).signum());
            let (mut i, mut j, mut err) = (i0, j0, dx + dy);
            while (i, j) != (i1, j1) {
                if let Some(k) = self.index((i, j)) {
                    self.cells[k].visits += 1;
                }
                let e2 = 2 * err;
                if e2 >= dy {
                    err += dy;
                    i += sx;
                }
                if e2 <= dx {
                    err += dx;
                    j += sy;
                }
            }
            if range < usable_range_m
                && let Some(k) = self.index((i1, j1))
            {
                let cell = &mut self.cells[k];
                cell.visits += 1;
                cell.hits += 1;
                cell.sum_x += hx;
                cell.sum_y += hy;
            }
        }
    }

    /// GMapping's score of a laser pose (module docs).
    fn score(&self, world_from_laser: &Pose2, beams: &[(f64, f64)]) -> f64 {
        let free_step_m = self.resolution_m * std::f64::consts::SQRT_2;
        let mut total = 0.0;
        for &(angle, range) in beams {
            let (s, c) = (world_from_laser.theta + angle).sin_cos();
            let (hx, hy) = (world_from_laser.x + range * c, world_from_laser.y + range * s);
            let (hi, hj) = self.cell_of(hx, hy);
            let back = (
                (-free_step_m * c / self.resolution_m).round() as i32,
                (-free_step_m * s / self.resolution_m).round() as i32,
            );
            let mut nearest = f64::INFINITY;
            for di in -1..=1 {
                for dj in -1..=1 {
                    let cell = self.cell((hi + di, hj + dj));
                    let free = self.cell((hi + di + back.0, hj + dj + back.1));
                    if cell.fullness() > FULLNESS && free.fullness() < FULLNESS {
                        let hits = f64::from(cell.hits);
                        let d2 = (hx - cell.sum_x / hits).powi(2) + (hy - cell.sum_y / hits).powi(2);
                        nearest = nearest.min(d2);
                    }
                }
            }
            if nearest.is_finite() {
                total += (-nearest / SCORE_SIGMA_M2).exp();
            }
        }
        total
    }

    /// GMapping's hill climbing from `start` (module docs).
    fn hill_climb(&self, start: &Pose2, beams: &[(f64, f64)]) -> Pose2 {
        let mut current = *start;
        let mut current_score = self.score(&current, beams);
        let (mut linear, mut angular) = (LINEAR_STEP_M, ANGULAR_STEP_RAD);
        let mut previous_score = f64::NEG_INFINITY;
        let mut refinements = 0;
        loop {
            if previous_score >= current_score {
                refinements += 1;
                linear *= 0.5;
                angular *= 0.5;
            }
            previous_score = current_score;
            let mut best = current;
            for (dx, dy, dtheta) in [
                (linear, 0.0, 0.0),
                (-linear, 0.0, 0.0),
                (0.0, -linear, 0.0),
                (0.0, linear, 0.0),
                (0.0, 0.0, angular),
                (0.0, 0.0, -angular),
            ] {
                let candidate = Pose2::new(current.x + dx, current.y + dy, current.theta + dtheta);
                let score = self.score(&candidate, beams);
                if score > current_score {
                    current_score = score;
                    best = candidate;
                }
            }
            current = best;
            if current_score <= previous_score && refinements >= REFINEMENTS {
                return current;
            }
        }
    }
}

/// `(angle in the laser frame, range)` of every beam with a return.
fn beams(scan: &LaserScan) -> Vec<(f64, f64)> {
    (0..scan.beam_count())
        .filter(|&i| !scan.is_no_return(i) && scan.ranges_m[i] > 0.0)
        .map(|i| (scan.beam_angle_rad(i), f64::from(scan.ranges_m[i])))
        .collect()
}

fn quantile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let log = CarmenLog::load(&args.log).with_context(|| format!("loading {}", args.log.display()))?;
    let scans = &log.scans[..args.scans.unwrap_or(log.scans.len()).min(log.scans.len())];
    anyhow::ensure!(scans.len() >= 2, "{} has fewer than two scans", args.log.display());
    let half_extent_m =
        scans.iter().map(|s| s.world_from_laser.x.abs().max(s.world_from_laser.y.abs())).fold(0.0, f64::max)
            + args.usable_range_m.min(30.0);
    let mut map = PointMap::new(args.resolution_m, half_extent_m);
    match args.mode {
        Mode::FixedPoint => {
            let mut moved = [Vec::new(), Vec::new(), Vec::new()];
            for (k, scan) in scans.iter().enumerate() {
                let beams = beams(scan);
                if k > 0 {
                    let found = map.hill_climb(&scan.world_from_laser, &beams);
                    let d = scan.world_from_laser.inverse().compose(&found);
                    for (axis, v) in moved.iter_mut().zip([d.x, d.y, d.theta]) {
                        axis.push(v.abs());
                    }
                }
                map.register(&scan.world_from_laser, &beams, args.usable_range_m);
            }
            println!("hill climb from the corrected pose, {} scans, laser frame:", moved[0].len());
            for ((name, unit), axis) in [("x", "m"), ("y", "m"), ("θ", "rad")].into_iter().zip(&mut moved) {
                axis.sort_by(f64::total_cmp);
                let mean = axis.iter().sum::<f64>() / axis.len() as f64;
                println!(
                    "  |{name}| mean {mean:.4} median {:.4} p90 {:.4} {unit}",
                    quantile(axis, 0.5),
                    quantile(axis, 0.9)
                );
            }
        }
        Mode::Track => {
            let mut estimate = scans[0].world_from_laser;
            let mut squared = 0.0;
            for (k, scan) in scans.iter().enumerate() {
                let beams = beams(scan);
                if k > 0 {
                    let increment = scans[k - 1].world_from_laser.inverse().compose(&scan.world_from_laser);
                    estimate = map.hill_climb(&estimate.compose(&increment), &beams);
                }
                squared += (estimate.x - scan.world_from_laser.x).powi(2)
                    + (estimate.y - scan.world_from_laser.y).powi(2);
                map.register(&estimate, &beams, args.usable_range_m);
            }
            println!(
                "one hypothesis, exact odometry, {} scans: ATE {:.4} m",
                scans.len(),
                (squared / scans.len() as f64).sqrt()
            );
        }
    }
    Ok(())
}
