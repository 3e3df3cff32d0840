//! `fleetmap-server eval --dataset carmen`: one CARMEN laser log cut into a fleet of robots
//! that start at unknown poses, each mapping with its own grid RBPF, merged by the server from
//! their grids alone, and scored against the log's corrected poses.
//!
//! # What runs
//! The log's scans are cut into `--robots` consecutive pieces, each overlapping the next by
//! `--overlap` of a piece (robots that drove the same stretch of the building); robot `rK`
//! replays piece `K`. Every robot starts at the same fleet time 0 (its piece's first scan),
//! so the robots map different parts of the building at once and their maps meet wherever the
//! building's loops bring them together. Each has its own [`GridCore`] (the grid RBPF of
//! `fleetmap-agent eval --dataset carmen`, seeded odometry noise, seed `--seed + K`) starting
//! at the identity: its map frame is its own start pose, nothing of the log's frame reaches
//! it. Its tile messages go as encoded bytes to one [`ServerCore`] in
//! [`StartPoseMode::Estimate`] (anchor `r1`, or `--anchor`), polled after every message: the
//! robots are aligned by their grids only ([`crate::grid_alignment`]).
//!
//! With `--mirror-last` the last robot replays its piece *mirrored* (beam angles and turns
//! negated): the map of a building that is this one's mirror image, which no rigid transform
//! maps onto it. That robot must never be aligned: a negative control on real data.
//!
//! # Scores
//! Per robot, against the corrected poses expressed in the anchor's start frame:
//! - *start error*: where its aligned `world_from_robot` puts its start pose, against where
//!   the corrected log has it (translation \[m\] and heading [°]);
//! - *ATE*: its filter's pose after every scan, mapped by its final `world_from_robot`, against
//!   the corrected pose, without any further fit (local drift and alignment error together);
//! - *time until aligned*, the candidate kind that aligned it, its grid-alignment counters
//!   (attempts, accepted, refusals by reason), tiles, messages and bytes.
//!
//! For the fleet: the merged grid's obstacle cells against the map the robots' scans make at
//! their corrected poses in the anchor's frame, as precision and recall within one cell
//! (`merged_map_precision`, `merged_map_recall`; with `--report`, `merged_overlay.png`).
//!
//! An alignment whose start error exceeds 1 m or 10°, or any alignment of a mirrored robot,
//! counts as *wrong* (the definition).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use fleetmap_agent::datasets::carmen::{CarmenLog, DEFAULT_ODOMETRY_ALPHA, OdometryNoise, noisy_odometry};
pub use fleetmap_agent::eval_carmen::pieces;
use fleetmap_agent::eval_carmen::{
    MAP_TOLERANCE_CELLS, carmen_scan, carmen_slam_config, reference_map, scan_times,
};
use fleetmap_agent::grid_core::{GridCore, GridCoreConfig};
use fleetmap_agent::progress::Progress;
use fleetmap_agent::report::OverlayImage;
use fleetmap_proto::{self as proto, keys::TopicKind};
use fleetmap_slam::geometry::wrap_angle;
use fleetmap_slam::grid::{OCCUPIED_PROBABILITY, Scan, occupied_agreement};
use fleetmap_slam::metrics::Rmse;
use fleetmap_slam::{OdometryMotionModel, Pose2};
use rand::SeedableRng;

use crate::alignment::{AlignmentConfig, StartPoseMode};
use crate::core::{CoreConfig, ServerCore};
use crate::eval::{AlignmentWatch, FleetEvalArgs, fmt_opt};
use crate::grid_alignment::{GridAlignmentCounts, layer_grid};
use crate::grid_render::{GridQuery, Plan};

/// An alignment farther than this from the truth is wrong \[m\].
pub const WRONG_ALIGNMENT_M: f64 = 1.0;
/// An alignment turned more than this from the truth is wrong [°].
pub const WRONG_ALIGNMENT_DEG: f64 = 10.0;

/// One robot's results.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GridRobotResult {
    /// Robot id (`r1`…).
    pub robot: String,
    /// Its piece of the log: first and one-past-last scan index.
    pub scans: [usize; 2],
    /// It replayed its piece mirrored (`--mirror-last`).
    pub mirrored: bool,
    /// The anchor (its frame is the world frame).
    pub anchor: bool,
    /// Aligned at the end of the run.
    pub aligned: bool,
    /// Fleet time of the first poll that held it aligned \[s\].
    pub aligned_after_s: Option<f64>,
    /// The kind of the accepted candidate at the end.
    pub aligned_via: Option<&'static str>,
    /// Times it was aligned, then not.
    pub unaligned_again: u32,
    /// Its final `world_from_robot` `[x, y, θ]`.
    pub world_from_robot: Option<[f64; 3]>,
    /// Error of its start pose through `world_from_robot` \[m\] (not for mirrored robots).
    pub start_error_m: Option<f64>,
    /// Heading error of its start pose [°].
    pub start_error_deg: Option<f64>,
    /// The alignment is wrong (see the module docs).
    pub wrong: bool,
    /// RMS error of its poses through `world_from_robot` \[m\].
    pub ate_m: Option<f64>,
    /// RMS error of its poses in its own frame against the corrected poses in its start's frame
    /// (the local filter alone) \[m\].
    pub local_ate_m: Option<f64>,
    /// Tiles the server holds of it.
    pub tiles: usize,
    /// Messages it sent.
    pub messages: u64,
    /// Their encoded bytes.
    pub bytes_sent: u64,
    /// The server's grid-alignment counters for it.
    pub grid_alignment: GridAlignmentCounts,
}

/// The report of one run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct GridFleetReport {
    /// `carmen`.
    pub dataset: &'static str,
    /// The log's name.
    pub name: String,
    /// Particles per robot.
    pub particles: usize,
    /// Seed.
    pub seed: u64,
    /// Share of a piece two consecutive robots both replay.
    pub overlap: f64,
    /// Fleet time replayed \[s\].
    pub duration_s: f64,
    /// Wall time of the run \[s\].
    pub wall_s: f64,
    /// Of which in the server's alignment polls (grid alignments and PCM) \[s\].
    pub alignment_s: f64,
    /// The longest alignment poll \[ms\] (the fusion task holds messages back that long).
    pub alignment_poll_max_ms: f64,
    /// Tiles of the merged grid.
    pub merged_tiles: usize,
    /// Of the merged grid's obstacle cells, the share with an obstacle of the reference map
    /// within one cell: the map the scans of every robot not mirrored make at their corrected
    /// poses, in the anchor's start frame (`fleetmap_slam::grid::occupied_agreement`). A robot
    /// placed wrong, or a map drawn twice, lowers it. `None` without a merged grid.
    pub merged_map_precision: Option<f64>,
    /// Of the reference map's obstacle cells, the share the merged grid has within one cell:
    /// robots left unaligned, or placed wrong, lower it.
    pub merged_map_recall: Option<f64>,
    /// Robots aligned (the anchor included).
    pub aligned: usize,
    /// Wrong alignments.
    pub wrong_alignments: usize,
    /// Per robot.
    pub robots: Vec<GridRobotResult>,
}

/// One robot during the run.
struct Run {
    id: String,
    key: String,
    range: std::ops::Range<usize>,
    mirrored: bool,
    core: GridCore,
    /// Its filter's pose after each of its scans, by scan index.
    track: Vec<(usize, Pose2)>,
    messages: u64,
    bytes: u64,
    watch: AlignmentWatch,
}

/// A scan seen in a mirror (beam angles negated): with turns negated too, the scans of a
/// building that is this one's mirror image.
pub fn mirrored(scan: Scan) -> Scan {
    Scan { angle_min_rad: -scan.angle_min_rad, angle_increment_rad: -scan.angle_increment_rad, ..scan }
}

/// Runs the evaluation of `args` (`--dataset carmen`).
pub fn evaluate(args: &FleetEvalArgs) -> anyhow::Result<GridFleetReport> {
    if !args.filter.is_grid() {
        anyhow::bail!("CARMEN logs hold laser scans: use --filter grid-rbpf");
    }
    if args.robots < 2 {
        anyhow::bail!("--robots {} must be at least 2 for a fleet", args.robots);
    }
    if !(0.0..1.0).contains(&args.overlap) {
        anyhow::bail!("--overlap {} must be in [0, 1)", args.overlap);
    }
    if args.particles == 0 {
        anyhow::bail!("--particles must be at least 1");
    }
    let log = CarmenLog::load(&args.path)
        .with_context(|| format!("loading the CARMEN log {}", args.path.display()))?;
    if log.scans.len() < 2 * args.robots {
        anyhow::bail!(
            "{}: {} scans are too few for {} robots",
            args.path.display(),
            log.scans.len(),
            args.robots
        );
    }
    let times = scan_times(&log);
    let increments = noisy_odometry(&log.scans, &OdometryNoise { alpha: DEFAULT_ODOMETRY_ALPHA }, args.seed)?;
    let ids: Vec<String> = (1..=args.robots).map(|k| format!("r{k}")).collect();
    let anchor = args.anchor.clone().unwrap_or_else(|| ids[0].clone());
    if !ids.contains(&anchor) {
        anyhow::bail!("--anchor {anchor} is not one of the fleet's robots {}", ids.join(", "));
    }
    let mut server = ServerCore::new(CoreConfig {
        start_pose: StartPoseMode::Estimate,
        anchor_robot: Some(anchor.clone()),
        alignment: AlignmentConfig::default(),
        ..CoreConfig::default()
    });
    let fleet = server.config().fleet.clone();
    let mut runs = Vec::with_capacity(args.robots);
    for (k, range) in pieces(log.scans.len(), args.robots, args.overlap).into_iter().enumerate() {
        let config = GridCoreConfig { robot_id: ids[k].clone(), epoch: 1, ..GridCoreConfig::default() };
        let seed = args.seed.wrapping_add(k as u64);
        let core = GridCore::new(
            config,
            carmen_slam_config(args.particles),
            Pose2::identity(),
            Pose2::identity(),
            rand_chacha::ChaCha8Rng::seed_from_u64(seed),
        )?;
        runs.push(Run {
            key: proto::keys::robot_topic(&fleet, &ids[k], TopicKind::Grid),
            id: ids[k].clone(),
            mirrored: args.mirror_last && k + 1 == args.robots,
            range,
            core,
            track: Vec::new(),
            messages: 0,
            bytes: 0,
            watch: AlignmentWatch::default(),
        });
    }

    // Every robot's scans by fleet time (its piece's first scan at 0), robots in order at ties.
    let times = &times;
    let mut order: Vec<(f64, usize, usize)> = runs
        .iter()
        .enumerate()
        .flat_map(|(r, run)| {
            let t0 = times[run.range.start];
            run.range.clone().map(move |k| (times[k] - t0, r, k))
        })
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let end_s = args.max_seconds.unwrap_or(f64::INFINITY);

    let started = Instant::now();
    let progress = Progress::new(order.len() as u64, args.json, "scans");
    let odometry = OdometryMotionModel::default();
    let (mut fleet_s, mut alignment_s, mut alignment_poll_max_s) = (0.0, 0.0f64, 0.0f64);
    for (step, &(now_s, r, k)) in order.iter().enumerate() {
        if now_s > end_s {
            break;
        }
        fleet_s = now_s;
        let run = &mut runs[r];
        let delta = if k == run.range.start {
            Pose2::identity()
        } else {
            let d = odometry.predict(&Pose2::identity(), &increments[k - 1]);
            if run.mirrored { Pose2::new(d.x, -d.y, -d.theta) } else { d }
        };
        let scan = carmen_scan(&log.scans[k]);
        let scan = if run.mirrored { mirrored(scan) } else { scan };
        run.core.handle_scan(now_s, &delta, &scan).with_context(|| {
            format!("{}: grid update with the scan of line {}", run.id, log.scans[k].line)
        })?;
        run.track.push((k, run.core.pose()));
        if let Some(envelope) = run.core.poll_outbound(now_s) {
            let bytes = proto::encode(&envelope).context("encoding a grid message")?;
            run.messages += 1;
            run.bytes += bytes.len() as u64;
            // A rejection is counted by the core (and would show as missing tiles).
            let _ = server.handle_keyed_message(now_s, &run.key, &bytes);
            let poll_started = Instant::now();
            server.poll_alignment(now_s);
            let poll_s = poll_started.elapsed().as_secs_f64();
            (alignment_s, alignment_poll_max_s) = (alignment_s + poll_s, alignment_poll_max_s.max(poll_s));
            note_alignment(&server, &mut runs, now_s);
        }
        progress.tick(step as u64 + 1);
    }
    // The changed tiles not sent yet, then another minute of polls.
    for run in &mut runs {
        let mut t = fleet_s;
        while run.core.dirty_count() > 0 {
            t += run.core.config().publish_period_s;
            if let Some(envelope) = run.core.poll_outbound(t) {
                let bytes = proto::encode(&envelope).context("encoding a grid message")?;
                run.messages += 1;
                run.bytes += bytes.len() as u64;
                let _ = server.handle_keyed_message(fleet_s, &run.key, &bytes);
            }
        }
    }
    for s in 1..=60 {
        server.poll_alignment(fleet_s + f64::from(s));
        note_alignment(&server, &mut runs, fleet_s + f64::from(s));
    }
    progress.finish();
    let wall_s = started.elapsed().as_secs_f64();

    // Truth: the corrected poses in the anchor's start frame.
    let anchor_run = runs.iter().find(|r| r.id == anchor).expect("the anchor is a robot");
    let world_from_log = log.scans[anchor_run.range.start].world_from_laser.inverse();
    let grid = server.grid_snapshot();
    let mut results = Vec::with_capacity(runs.len());
    for run in &runs {
        let status = server.alignment_status(&run.id);
        let aligned = status.as_ref().is_some_and(|s| s.aligned);
        let world_from_robot = status.as_ref().filter(|s| s.aligned).map(|s| s.world_from_robot);
        let truth_start = world_from_log.compose(&log.scans[run.range.start].world_from_laser);
        let (mut start_error_m, mut start_error_deg, mut ate_m) = (None, None, None);
        if let Some(w) = world_from_robot.filter(|_| !run.mirrored) {
            start_error_m = Some((w.translation() - truth_start.translation()).norm());
            start_error_deg = Some(wrap_angle(w.theta - truth_start.theta).abs().to_degrees());
            let mut ate = Rmse::default();
            for &(k, pose) in &run.track {
                let truth = world_from_log.compose(&log.scans[k].world_from_laser);
                ate.add((w.compose(&pose).translation() - truth.translation()).norm());
            }
            ate_m = ate.value();
        }
        let local_ate_m = (!run.mirrored)
            .then(|| {
                let start_from_log = log.scans[run.range.start].world_from_laser.inverse();
                let mut ate = Rmse::default();
                for &(k, pose) in &run.track {
                    let truth = start_from_log.compose(&log.scans[k].world_from_laser);
                    ate.add((pose.translation() - truth.translation()).norm());
                }
                ate.value()
            })
            .flatten();
        let anchor = run.id == anchor;
        let wrong = !anchor
            && aligned
            && (run.mirrored
                || start_error_m.is_some_and(|e| e > WRONG_ALIGNMENT_M)
                || start_error_deg.is_some_and(|e| e > WRONG_ALIGNMENT_DEG));
        results.push(GridRobotResult {
            robot: run.id.clone(),
            scans: [run.range.start, run.range.end],
            mirrored: run.mirrored,
            anchor,
            aligned,
            aligned_after_s: run.watch.aligned_after_s,
            aligned_via: status.as_ref().and_then(|s| s.accepted_kind).map(crate::eval::kind_name),
            unaligned_again: run.watch.unaligned_again,
            world_from_robot: world_from_robot.map(|w| [w.x, w.y, w.theta]),
            start_error_m,
            start_error_deg,
            wrong,
            ate_m,
            local_ate_m,
            tiles: grid.robots.get(&run.id).map_or(0, |l| l.tiles.len()),
            messages: run.messages,
            bytes_sent: run.bytes,
            grid_alignment: server.grid_alignment_counts(&run.id).unwrap_or_default(),
        });
    }
    // The merged grid against the scans at their corrected poses.
    let slam_config = carmen_slam_config(args.particles);
    let scans_mapped: BTreeSet<usize> =
        runs.iter().filter(|r| !r.mirrored).flat_map(|r| r.range.clone()).collect();
    let reference = reference_map(
        slam_config.grid,
        &slam_config.sensor_model,
        scans_mapped.iter().map(|&k| &log.scans[k]),
        &world_from_log,
    )?;
    let merged = grid.resolution_mm.and_then(|mm| layer_grid(&grid.merged, mm));
    let agreement = merged
        .as_ref()
        .and_then(|m| occupied_agreement(m, &reference, OCCUPIED_PROBABILITY, MAP_TOLERANCE_CELLS));
    if let Some(dir) = &args.report {
        write_images(dir, &mut server, &runs)?;
        if let Some(merged) = &merged {
            let path = dir.join("merged_overlay.png");
            OverlayImage::of_grids(merged, &reference).write_png(&path)?;
        }
    }
    Ok(GridFleetReport {
        dataset: "carmen",
        name: log.name(),
        particles: args.particles,
        seed: args.seed,
        overlap: args.overlap,
        duration_s: fleet_s,
        wall_s,
        alignment_s,
        alignment_poll_max_ms: alignment_poll_max_s * 1e3,
        merged_tiles: grid.merged.tiles.len(),
        merged_map_precision: agreement.map(|a| a.precision),
        merged_map_recall: agreement.map(|a| a.recall),
        aligned: results.iter().filter(|r| r.aligned).count(),
        wrong_alignments: results.iter().filter(|r| r.wrong).count(),
        robots: results,
    })
}

/// Records, after a poll, which robots are aligned now.
fn note_alignment(server: &ServerCore, runs: &mut [Run], now_s: f64) {
    for run in runs {
        run.watch.note(server, &run.id, now_s);
    }
}

/// `DIR/merged.png` (the merged grid, as `GET /api/v1/grid.png` serves it) and
/// `DIR/robot_rK.png` (each robot's own layer, in its own frame).
fn write_images(dir: &Path, server: &mut ServerCore, runs: &[Run]) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let grid = server.grid_snapshot();
    let write = |name: String, query: GridQuery| -> anyhow::Result<()> {
        let plan = Plan::new(&grid, &query).map_err(|e| anyhow::anyhow!("rendering {name}: {e}"))?;
        let png = plan.png().map_err(|e| anyhow::anyhow!("rendering {name}: {e}"))?;
        let path: PathBuf = dir.join(name);
        std::fs::write(&path, png).with_context(|| format!("writing {}", path.display()))
    };
    write("merged.png".into(), GridQuery::default())?;
    for run in runs {
        write(format!("robot_{}.png", run.id), GridQuery { robot: Some(run.id.clone()), region_m: None })?;
    }
    Ok(())
}

/// Prints the report as a table.
pub fn print_table(r: &GridFleetReport) {
    println!(
        "CARMEN {} cut into {} robots (overlap {:.0} %), grid-rbpf {} particles, seed {}: {:.0} s of fleet time in {:.0} s",
        r.name,
        r.robots.len(),
        r.overlap * 100.0,
        r.particles,
        r.seed,
        r.duration_s,
        r.wall_s
    );
    println!(
        "{:<6} {:>13} {:>8} {:>10} {:>9} {:>9} {:>8} {:>8} {:>6} {:>9} {:>8}",
        "robot",
        "scans",
        "aligned",
        "after [s]",
        "via",
        "start [m]",
        "start[°]",
        "ATE [m]",
        "tiles",
        "attempts",
        "accepted"
    );
    for robot in &r.robots {
        let aligned = match (robot.anchor, robot.aligned, robot.wrong) {
            (true, _, _) => "anchor",
            (_, true, true) => "WRONG",
            (_, true, false) => "yes",
            _ => "no",
        };
        println!(
            "{:<6} {:>13} {:>8} {:>10} {:>9} {:>9} {:>8} {:>8} {:>6} {:>9} {:>8}{}",
            robot.robot,
            format!("{}..{}", robot.scans[0], robot.scans[1]),
            aligned,
            fmt_opt(robot.aligned_after_s, 0),
            robot.aligned_via.unwrap_or("-"),
            fmt_opt(robot.start_error_m, 3),
            fmt_opt(robot.start_error_deg, 2),
            fmt_opt(robot.ate_m, 3),
            robot.tiles,
            robot.grid_alignment.attempts,
            robot.grid_alignment.accepted,
            if robot.mirrored { "  (mirrored)" } else { "" },
        );
    }
    println!(
        "merged grid: {} tiles, precision {} and recall {} against the corrected poses' map; \
         wrong alignments: {}; alignment polls {:.1} s in all, longest {:.0} ms",
        r.merged_tiles,
        fmt_opt(r.merged_map_precision, 3),
        fmt_opt(r.merged_map_recall, 3),
        r.wrong_alignments,
        r.alignment_s,
        r.alignment_poll_max_ms
    );
}
