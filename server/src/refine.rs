//! `fleetmap-server refine`: offline EM refinement of a fleet's merged landmark map
//! ([`fleetmap_slam::em`], the IJCAI-01 scheme: E — localize every robot in the map and
//! revisit which of its landmarks is which; M — re-estimate the map from the smoothed poses).
//!
//! # Where the data comes from
//! A running server holds constant-size messages — each robot's landmark marginals — not the
//! measurements, and EM needs the measurements. So `refine` takes the robots' logs: it first
//! replays the dataset exactly as `fleetmap-server eval` does (agents, the real message path,
//! a server core in `Estimate` mode, no start poses, robot-local landmark ids) and then starts
//! EM from what that server ended with:
//! - the aligned robots only (an unaligned robot has no `world_from_robot`; EM does not
//!   invent one), each with its final `world_from_robot`;
//! - every track (a robot's landmark id) in the merged landmark holding it; tracks the server
//!   never fused start as landmarks of their own, placed by their first observation;
//! - initial poses: the robot's filter pose at the latest odometry row, mapped to the world.
//!
//! # The factors (those of the batch reference, `tools/gtsam_mrclam.py`)
//! Poses on a 0.2 s grid plus one at every scan with landmark observations (merged with a
//! grid pose within 5 ms); between consecutive poses the velocity commands integrated exactly
//! (zero-order hold), with σ = (0.0077, 0.0014, 0.0157)·√Δt in x, y, θ of the robot frame;
//! each landmark observation with σ_r = 0.066 + 0.02·r m and σ_φ = 0.0083 rad, Huber
//! k = 1.345 — the data README's fitted values. Robot-robot sightings (unless
//! `--no-sightings`) between two refined robots, on the poses nearest their time, σ = 0.095 m
//! and 0.0066 rad (the batch reference's `--sightings`).
//!
//! # Scores
//! As `eval` scores the online map ([`crate::eval`]): landmark RMSE after one rigid fit onto
//! the survey, duplicated landmarks and wrong members by the dataset's true ids (used for
//! scoring only), ATE of each refined trajectory through the same fit, and, with `--batch`,
//! the ratio to the batch optimum.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use fleetmap_agent::datasets::{ReplayEvent, TimedPose};
use fleetmap_agent::eval_dataset::MAX_GROUND_TRUTH_GAP_S;
use fleetmap_agent::report::{PlotData, PlotTrack, plot_trajectory};
use fleetmap_slam::em::{
    self, AssociationConfig, CalibrationPrior, EmConfig, EmProblem, EmRobot, LocalSearchConfig,
    OdometryFactor, RobotSighting, SensorCalibration, TrackKey, TrackObservation, TrackOffsetPrior,
};
use fleetmap_slam::{LandmarkId, Pose2, RangeBearingModel, VelocityControl, VelocityMotionModel};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

use crate::eval::{
    FleetEvalArgs, FleetEvalReport, FleetRobot, ScoredMap, fleet_plot, fmt_opt, load_mrclam_fleet,
    rmse_through, run_fleet, score_map, scored_view,
};
pub use crate::eval::{LandmarkDetail, MapScores};

/// Arguments of `fleetmap-server refine`.
#[derive(Debug, Clone, clap::Args)]
pub struct RefineArgs {
    /// The replay that gives the starting map (as `fleetmap-server eval`).
    #[command(flatten)]
    pub eval: FleetEvalArgs,
    /// Most EM iterations.
    #[arg(long, default_value_t = 100)]
    pub iterations: usize,
    /// Keep the server's correspondences (no data-association E-step).
    #[arg(long)]
    pub no_reassociate: bool,
    /// Only the gated correspondence step, not the objective-scored local search after it.
    #[arg(long)]
    pub no_local_search: bool,
    /// Let the local search also split a track off into a landmark of its own.
    #[arg(long)]
    pub splits: bool,
    /// Do not let the local search merge two landmarks that no robot holds both of.
    #[arg(long)]
    pub no_merges: bool,
    /// Do not let the local search re-partition two nearby landmarks' tracks between them.
    #[arg(long)]
    pub no_regroups: bool,
    /// Also estimate each robot's sensor calibration (a range and a bearing offset) in EM's
    /// M-step. Off by default: it improves MR.CLAM datasets 1 and 6 and worsens 3 and 4
    /// (docs/BENCHMARKS.md).
    #[arg(long)]
    pub calibration: bool,
    /// The standard deviation (m) per axis of the zero-mean Gaussian prior on each track's
    /// offset (where one robot's observations place a landmark, relative to the landmark),
    /// estimated in EM's M-step. The default, 0.04 m, is where the estimated offsets' own
    /// maximum-likelihood spread equals the prior on MR.CLAM dataset 6 (docs/BENCHMARKS.md).
    #[arg(long, value_name = "STD_M", default_value_t = 0.04)]
    pub track_offset_std_m: f64,
    /// Model no track offsets: every observation's error independent of the others.
    #[arg(long)]
    pub no_track_offsets: bool,
}

/// Pose grid spacing \[s\] (the batch reference's).
pub const GRID_S: f64 = 0.2;
/// A scan this close to an existing pose time uses that pose \[s\].
pub const MERGE_S: f64 = 0.005;

/// The noise of the refinement's factors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FactorNoise {
    /// Odometry noise per √s in x, y, θ of the robot frame.
    pub odometry_std_per_sqrt_s: [f64; 3],
    /// Range noise `σ_r = a + b·r` \[m\]: `(a, b)`.
    pub range_std: (f64, f64),
    /// Bearing noise \[rad\].
    pub bearing_std_rad: f64,
    /// Robot-robot sighting noise: range \[m\] and bearing \[rad\].
    pub sighting_std: (f64, f64),
}

impl FactorNoise {
    /// MR.CLAM's, fitted against Vicon (the data README; the batch reference uses the same).
    pub const MRCLAM: Self = Self {
        odometry_std_per_sqrt_s: [0.0077, 0.0014, 0.0157],
        range_std: (0.066, 0.02),
        bearing_std_rad: 0.0083,
        sighting_std: (0.095, 0.0066),
    };
}

/// One refined robot's result.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RefinedRobot {
    /// Robot id.
    pub id: String,
    /// Whether it took part (it was aligned).
    pub refined: bool,
    /// Poses in its trajectory.
    pub poses: usize,
    /// Landmark observations.
    pub observations: usize,
    /// Its sightings of other refined robots, used as factors.
    pub sightings: usize,
    /// ATE of the online filter (from the replay) \[m\].
    pub ate_online_m: Option<f64>,
    /// ATE of the refined trajectory \[m\].
    pub ate_refined_m: Option<f64>,
    /// Its sensor's estimated range offset \[m\] (0 without `--calibration`).
    pub range_offset_m: Option<f64>,
    /// Its sensor's estimated bearing offset \[rad\].
    pub bearing_offset_rad: Option<f64>,
}

/// The result of `fleetmap-server refine`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RefineReport {
    /// Dataset name.
    pub name: String,
    /// The online local filter.
    pub filter: &'static str,
    /// The online map, as the server ended the replay.
    pub online: MapScores,
    /// After EM.
    pub refined: MapScores,
    /// The batch optimum's landmark RMSE \[m\], with `--batch`.
    pub batch_rmse_m: Option<f64>,
    /// Per robot.
    pub robots: Vec<RefinedRobot>,
    /// EM iterations run.
    pub iterations: usize,
    /// Whether EM stopped on its tolerance.
    pub converged: bool,
    /// Cost before and after.
    pub cost_initial: f64,
    /// Cost after the last iteration.
    pub cost_final: f64,
    /// Tracks moved by the gated correspondence steps, summed over iterations.
    pub reassigned: usize,
    /// Moves the local search kept.
    pub local_search_moves: usize,
    /// The spread of the tracks' estimated offsets, `√(Σ |b_t|² / 2 Σ_l (k_l − 1))` over the
    /// landmarks of `k_l ≥ 2` tracks (the maximum-likelihood `σ_b` for those offsets) \[m\];
    /// `None` with `--no-track-offsets`.
    pub track_offset_spread_m: Option<f64>,
    /// The cost after each iteration, and the tracks it moved.
    pub cost_by_iteration: Vec<(f64, usize)>,
    /// Wall time of the replay \[s\].
    pub replay_wall_s: f64,
    /// Wall time of EM \[s\].
    pub em_wall_s: f64,
    /// For `refined.png` (not serialized).
    #[serde(skip)]
    pub plot: PlotData,
}

/// Runs `fleetmap-server refine`: prints a table (or JSON) and writes `--report`.
pub fn run(args: &RefineArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.track_offset_std_m.is_finite() && args.track_offset_std_m > 0.0,
        "--track-offset-std-m must be a positive number of metres, not {}",
        args.track_offset_std_m
    );
    let (name, robots, truth, settings) = load_mrclam_fleet(&args.eval)?;
    let batch_rmse_m = match &args.eval.batch {
        Some(path) => Some(crate::eval::read_batch(path, None)?.landmark_rmse_m),
        None => None,
    };
    let online = run_fleet(&robots, &truth, &settings)?;
    let config = EmConfig {
        max_iterations: args.iterations,
        association: (!args.no_reassociate).then(|| AssociationConfig {
            local_search: (!args.no_local_search).then_some(LocalSearchConfig {
                splits: args.splits,
                merges: !args.no_merges,
                regroups: !args.no_regroups,
                ..LocalSearchConfig::default()
            }),
            ..AssociationConfig::default()
        }),
        calibration: args.calibration.then(CalibrationPrior::default),
        track_offsets: (!args.no_track_offsets)
            .then_some(TrackOffsetPrior { std_m: args.track_offset_std_m }),
        ..EmConfig::default()
    };
    let report = refine_fleet(&name, &robots, &truth, &online, &FactorNoise::MRCLAM, &config, batch_rmse_m)?;
    if args.eval.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    if let Some(dir) = &args.eval.report {
        write_report(dir, &report)?;
    }
    Ok(())
}

/// The EM problem of the robots `online` aligned, and for each of its robots the index in
/// `robots` and the time of every pose.
#[allow(clippy::type_complexity)]
pub fn build_problem(
    robots: &[FleetRobot],
    online: &FleetEvalReport,
    noise: &FactorNoise,
) -> anyhow::Result<(EmProblem, Vec<(usize, Vec<f64>)>)> {
    let mut problem = EmProblem {
        robots: Vec::new(),
        landmarks: Vec::new(),
        assignment: BTreeMap::new(),
        track_offsets: BTreeMap::new(),
    };
    let mut landmark_of: BTreeMap<(&str, LandmarkId), usize> = BTreeMap::new();
    for (members, mean) in &online.outcome.merged {
        let index = problem.landmarks.len();
        problem.landmarks.push(Vector2::new(mean[0], mean[1]));
        for (robot, id) in members {
            landmark_of.insert((robot.as_str(), *id), index);
        }
    }
    let mut which = Vec::new();
    for (k, (robot, outcome)) in robots.iter().zip(&online.outcome.robots).enumerate() {
        let Some(world_from_robot) = outcome.world_from_robot else { continue };
        let r = problem.robots.len();
        let (em_robot, times) = robot_factors(robot, &outcome.track, &world_from_robot, noise)
            .with_context(|| format!("robot {}", robot.id))?;
        for o in &em_robot.observations {
            let key = TrackKey { robot: r, track: o.track };
            if problem.assignment.contains_key(&key) {
                continue;
            }
            let index = match landmark_of.get(&(robot.id.as_str(), o.track)) {
                Some(&index) => index,
                None => {
                    // Never fused: a landmark of its own, where its first sighting puts it.
                    problem.landmarks.push(MODEL.inverse(&em_robot.poses[o.pose], &o.z));
                    problem.landmarks.len() - 1
                }
            };
            problem.assignment.insert(key, index);
        }
        problem.robots.push(em_robot);
        which.push((k, times));
    }
    add_sightings(&mut problem, robots, &which, noise);
    Ok((problem, which))
}

/// Each robot-robot sighting between two robots of the problem, on the poses nearest its time
/// (at most half a grid step away; the robots move ≤ 0.1 m/s, so ≤ 1 cm).
fn add_sightings(
    problem: &mut EmProblem,
    robots: &[FleetRobot],
    which: &[(usize, Vec<f64>)],
    noise: &FactorNoise,
) {
    let index_of: BTreeMap<&str, usize> =
        which.iter().enumerate().map(|(r, (k, _))| (robots[*k].id.as_str(), r)).collect();
    let nearest = |times: &[f64], t_s: f64| -> Option<usize> {
        let after = times.partition_point(|&t| t < t_s);
        let best = [after.checked_sub(1), Some(after)]
            .into_iter()
            .flatten()
            .filter(|&i| i < times.len())
            .min_by(|&a, &b| (times[a] - t_s).abs().total_cmp(&(times[b] - t_s).abs()))?;
        ((times[best] - t_s).abs() <= 0.5 * GRID_S + MERGE_S).then_some(best)
    };
    let information = Matrix2::new(noise.sighting_std.0.powi(-2), 0.0, 0.0, noise.sighting_std.1.powi(-2));
    for (r, (k, times)) in which.iter().enumerate() {
        for sighting in &robots[*k].sightings {
            let Some(&observed) = index_of.get(sighting.observed.as_str()) else { continue };
            if observed == r || !(sighting.z.range_m.is_finite() && sighting.z.range_m > 0.0) {
                continue;
            }
            let (Some(pose), Some(observed_pose)) =
                (nearest(times, sighting.t_s), nearest(&which[observed].1, sighting.t_s))
            else {
                continue;
            };
            problem.robots[r].sightings.push(RobotSighting {
                pose,
                observed,
                observed_pose,
                z: sighting.z,
                information,
            });
        }
    }
}

/// Evaluations only; each observation carries its own noise.
const MODEL: RangeBearingModel = RangeBearingModel { range_std_m: 1.0, bearing_std_rad: 1.0 };

/// One robot's poses, odometry factors and observations (see the module docs), and the time of
/// each pose.
fn robot_factors(
    robot: &FleetRobot,
    track: &[TimedPose],
    world_from_robot: &Pose2,
    noise: &FactorNoise,
) -> anyhow::Result<(EmRobot, Vec<f64>)> {
    let motion =
        VelocityMotionModel { alpha: [0.0; 4], min_control_std: [0.0; 2], pose_std_per_sqrt_s: [0.0; 3] };
    let first = track.first().context("no odometry replayed")?;
    let initial_pose = |t_s: f64| {
        let at = track.partition_point(|p| p.t_s <= t_s).saturating_sub(1);
        world_from_robot.compose(&track[at].pose)
    };
    let mut poses = vec![initial_pose(first.t_s)];
    let mut times = vec![first.t_s];
    let mut odometry = Vec::new();
    let mut observations = Vec::new();
    // Motion since the last pose: in its frame, and its duration.
    let (mut since_pose, mut since_s) = (Pose2::identity(), 0.0);
    let (mut now_s, mut control) = (first.t_s, VelocityControl::default());
    let mut pose_s = first.t_s;
    let end_s = track.last().map_or(first.t_s, |p| p.t_s);

    let mut add_pose =
        |t_s: f64, since: &mut Pose2, since_s: &mut f64, poses: &mut Vec<Pose2>, times: &mut Vec<f64>| {
            let information = Matrix3::from_diagonal(&Vector3::from_fn(|i, _| {
                1.0 / (noise.odometry_std_per_sqrt_s[i].powi(2) * since_s.max(1e-6))
            }));
            odometry.push(OdometryFactor { from_from_to: *since, information });
            poses.push(initial_pose(t_s));
            times.push(t_s);
            *since = Pose2::identity();
            *since_s = 0.0;
        };
    for event in &robot.events {
        let t_s = event.t_s();
        if t_s < first.t_s || t_s > end_s {
            continue;
        }
        // Integrate to t_s, laying grid poses on the way.
        while now_s < t_s {
            let next_grid = pose_s + GRID_S;
            let to = if next_grid < t_s - MERGE_S { next_grid } else { t_s };
            since_pose = motion.predict(&since_pose, &control, to - now_s);
            since_s += to - now_s;
            now_s = to;
            if to == next_grid {
                add_pose(to, &mut since_pose, &mut since_s, &mut poses, &mut times);
                pose_s = to;
            }
        }
        match event {
            ReplayEvent::Control { control: c, .. } => control = *c,
            ReplayEvent::Scan { observations: seen, .. } => {
                let seen: Vec<_> = seen.iter().filter_map(|o| Some((o.id?, o.z))).collect();
                if seen.is_empty() {
                    continue;
                }
                if t_s - pose_s > MERGE_S {
                    add_pose(t_s, &mut since_pose, &mut since_s, &mut poses, &mut times);
                    pose_s = t_s;
                }
                for (id, z) in seen {
                    if !(z.range_m.is_finite() && z.range_m > 0.0 && z.bearing_rad.is_finite()) {
                        continue;
                    }
                    let range_std_m = noise.range_std.0 + noise.range_std.1 * z.range_m;
                    let information =
                        Matrix2::new(range_std_m.powi(-2), 0.0, 0.0, noise.bearing_std_rad.powi(-2));
                    observations.push(TrackObservation { pose: poses.len() - 1, track: id, z, information });
                }
            }
        }
    }
    Ok((
        EmRobot {
            poses,
            odometry,
            observations,
            sightings: Vec::new(),
            calibration: SensorCalibration::default(),
        },
        times,
    ))
}

/// EM from the end of an online replay, and both maps scored (see the module docs).
#[allow(clippy::too_many_arguments)]
pub fn refine_fleet(
    name: &str,
    robots: &[FleetRobot],
    truth: &[(u32, [f64; 2])],
    online: &FleetEvalReport,
    noise: &FactorNoise,
    config: &EmConfig,
    batch_rmse_m: Option<f64>,
) -> anyhow::Result<RefineReport> {
    let online_scores = score_map(&scored_view(&online.outcome.merged), robots, truth, batch_rmse_m).scores;

    let (mut problem, which) = build_problem(robots, online, noise)?;
    let started = Instant::now();
    let em_report = em::refine(&mut problem, config).context("EM refinement")?;
    let em_wall_s = started.elapsed().as_secs_f64();

    let mut members: Vec<Vec<(&str, LandmarkId)>> = vec![Vec::new(); problem.landmarks.len()];
    for (key, &l) in &problem.assignment {
        members[l].push((robots[which[key.robot].0].id.as_str(), key.track));
    }
    let refined_map: Vec<_> = members.into_iter().zip(problem.landmarks.iter().copied()).collect();
    let ScoredMap { scores: refined_scores, fit, from: fitted_landmarks, .. } =
        score_map(&refined_map, robots, truth, batch_rmse_m);
    let truth_from_world = fit.unwrap_or_default();

    let mut results = Vec::new();
    let mut tracks = Vec::new();
    for (k, robot) in robots.iter().enumerate() {
        let ate_online_m = online.robots.get(k).and_then(|r| r.ate_rmse_m);
        let Some(r) = which.iter().position(|w| w.0 == k) else {
            results.push(RefinedRobot {
                id: robot.id.clone(),
                refined: false,
                poses: 0,
                observations: 0,
                sightings: 0,
                ate_online_m,
                ate_refined_m: None,
                range_offset_m: None,
                bearing_offset_rad: None,
            });
            continue;
        };
        let em_robot = &problem.robots[r];
        let times = &which[r].1;
        let mut track = PlotTrack { label: robot.id.clone(), ..PlotTrack::default() };
        let (mut estimated, mut reference) = (Vec::new(), Vec::new());
        for (pose, t_s) in em_robot.poses.iter().zip(times) {
            let p = truth_from_world.compose(pose).translation();
            track.estimate.push([p.x, p.y]);
            if let Some(t) = robot.truth.as_ref().and_then(|t| t.interpolate(*t_s, MAX_GROUND_TRUTH_GAP_S)) {
                track.reference.push([t.x, t.y]);
                estimated.push(*pose);
                reference.push(t.translation());
            }
        }
        let positions: Vec<Vector2<f64>> = estimated.iter().map(|p| p.translation()).collect();
        tracks.push(track);
        results.push(RefinedRobot {
            id: robot.id.clone(),
            refined: true,
            poses: em_robot.poses.len(),
            observations: em_robot.observations.len(),
            sightings: em_robot.sightings.len(),
            ate_online_m,
            ate_refined_m: rmse_through(&truth_from_world, &positions, &reference),
            range_offset_m: Some(em_robot.calibration.range_offset_m),
            bearing_offset_rad: Some(em_robot.calibration.bearing_offset_rad),
        });
    }
    let last = em_report.iterations.last().map_or(em_report.initial, |i| i.cost);
    let plot = fleet_plot(
        format!(
            "EM-refined fleet map ({} robots): landmark RMSE {} m (rigid fit)",
            which.len(),
            refined_scores.landmark_rmse_m.map_or("n/a".into(), |v| format!("{v:.3}"))
        ),
        &truth_from_world,
        &fitted_landmarks,
        truth,
        tracks,
    );
    Ok(RefineReport {
        name: name.to_string(),
        filter: online.filter,
        online: online_scores,
        refined: refined_scores,
        batch_rmse_m,
        robots: results,
        iterations: em_report.iterations.len(),
        converged: em_report.converged,
        cost_initial: em_report.initial.total(),
        cost_final: last.total(),
        reassigned: em_report.iterations.iter().map(|i| i.reassigned).sum(),
        local_search_moves: em_report.local_search_moves,
        track_offset_spread_m: config.track_offsets.and_then(|_| problem.track_offset_spread()),
        cost_by_iteration: em_report.iterations.iter().map(|i| (i.cost.total(), i.reassigned)).collect(),
        replay_wall_s: online.wall_s,
        em_wall_s,
        plot,
    })
}

fn print_table(r: &RefineReport) {
    println!(
        "{}: EM refinement of the {} fleet map: {} iterations ({}), cost {:.1} -> {:.1}, {} tracks moved by the gated step, {} by the local search, EM wall {:.1} s (replay {:.1} s)",
        r.name,
        r.filter,
        r.iterations,
        if r.converged { "converged" } else { "iteration limit" },
        r.cost_initial,
        r.cost_final,
        r.reassigned,
        r.local_search_moves,
        r.em_wall_s,
        r.replay_wall_s
    );
    if let Some(spread) = r.track_offset_spread_m {
        println!("track offsets: spread {spread:.4} m (maximum-likelihood sigma of the estimated offsets)");
    }
    println!(
        "| map | landmarks | surveyed covered | duplicated | wrong members | landmark RMSE [m] | ratio to batch | size vs survey | RMSE, similarity fit [m] |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for (label, m) in [("online (server)", &r.online), ("EM-refined", &r.refined)] {
        println!(
            "| {label} | {} | {} | {} | {} | {} | {} | {} | {} |",
            m.landmarks,
            m.covered,
            m.duplicated,
            m.wrong_members,
            fmt_opt(m.landmark_rmse_m, 4),
            fmt_opt(m.ratio_to_batch, 2),
            fmt_opt(m.similarity_scale, 4),
            fmt_opt(m.landmark_rmse_similarity_m, 4)
        );
    }
    if let Some(b) = r.batch_rmse_m {
        println!("batch optimum landmark RMSE {b:.4} m");
    }
    println!(
        "| robot | refined | poses | observations | ATE online [m] | ATE refined [m] | range offset [m] | bearing offset [rad] |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for robot in &r.robots {
        println!(
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            robot.id,
            if robot.refined { "yes" } else { "no (not aligned)" },
            robot.poses,
            robot.observations,
            fmt_opt(robot.ate_online_m, 3),
            fmt_opt(robot.ate_refined_m, 3),
            fmt_opt(robot.range_offset_m, 4),
            fmt_opt(robot.bearing_offset_rad, 4)
        );
    }
}

fn write_report(dir: &Path, report: &RefineReport) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let metrics: PathBuf = dir.join("refine.json");
    std::fs::write(&metrics, serde_json::to_string_pretty(report)? + "\n")
        .with_context(|| format!("writing {}", metrics.display()))?;
    plot_trajectory(&dir.join("refined.png"), &report.plot)
}
