//! `fleetmap-agent eval --dataset carmen --path FILE --filter grid-rbpf`: replay a CARMEN
//! laser log through the same [`GridCore`] that runs online and score the best particle's
//! trajectory against the log's corrected poses.
//!
//! # Replay
//! The loader ([`crate::datasets::carmen`]) gives the scans in line order with their laser
//! poses, which in GMapping's corrected logs are the corrected trajectory. The SLAM input is
//! [`noisy_odometry`] between consecutive laser poses, with [`DEFAULT_ODOMETRY_ALPHA`] and
//! the run's `--seed` (the same stream `bench/mrpt_rbpf` feeds MRPT), so
//! `robot_from_sensor` is the identity and the estimated poses are laser poses. The filter
//! starts at the first corrected pose (known start), so the ATE needs no alignment.
//!
//! Scans are converted to [`Scan`]s with `range_max_m` at the loader's no-return band
//! ([`LaserScan::max_range_m`] − [`NO_RETURN_MARGIN_M`]), `range_min_m` =
//! [`MIN_RANGE_M`], and the inverse sensor model uses readings up to [`USABLE_RANGE_M`] (the
//! `maxDistanceInsertion` of the MRPT baseline in `bench/mrpt_rbpf`), clearing along longer
//! beams and no-returns to that range.
//!
//! The core's clock is the scan time since the first scan when the log's timestamps are
//! usable ([`CarmenLog::timestamps_usable`]), else the scan index × [`NOMINAL_SCAN_PERIOD_S`].
//!
//! # Metrics
//! - ATE RMSE: after every scan, the best particle's current pose (the online estimate, as
//!   published) against that scan's corrected pose; no alignment.
//! - Dead reckoning: the same noisy increments chained from the same start, same ATE.
//! - The map: the best particle's final grid against the grid the same scans make at the
//!   corrected poses with the same sensor model ([`reference_map`]), as the precision and recall
//!   of their obstacle cells within [`MAP_TOLERANCE_CELLS`] ([`occupied_agreement`]; no
//!   alignment, same start). Built after the replay, so the speed figures do not include it.
//! - Speed: wall time of the replay, scans/s, and the mean and p99 wall time of the
//!   *processed* updates (scans skipped for too little motion cost almost nothing).
//! - Publisher: every message [`GridCore::poll_outbound`] produced, encoded; count, largest
//!   and total bytes, and the tiles of the final map.

use crate::datasets::carmen::{
    CarmenLog, DEFAULT_ODOMETRY_ALPHA, LaserScan, NO_RETURN_MARGIN_M, OdometryNoise, dead_reckon,
    noisy_odometry,
};
use crate::eval_dataset::{
    DatasetEvalArgs, DatasetEvalReport, DatasetKind, DroppedCounts, rigid_alignment_2d,
};
use crate::grid_core::{GridCore, GridCoreConfig};
use crate::progress::Progress;
use crate::report::{AteSample, GrayImage, OverlayImage, PlotData};
use anyhow::Context;
use fleetmap_proto as proto;
use fleetmap_slam::grid::{
    GridConfig, InverseSensorModel, OCCUPIED_PROBABILITY, OccupancyGrid, Scan, occupied_agreement,
};
use fleetmap_slam::gridslam::{GridSlamConfig, UpdateOutcome};
use fleetmap_slam::metrics::Rmse;
use fleetmap_slam::{OdometryMotionModel, Pose2};
use rand::SeedableRng;
use std::time::Instant;

/// Readings below this are invalid \[m\] (a SICK reports nothing this close).
pub const MIN_RANGE_M: f64 = 0.02;

/// Readings beyond this are integrated as free space up to it, not as hits \[m\].
pub const USABLE_RANGE_M: f64 = 30.0;

/// Tolerance of the map comparison ([`GridEvalStats::map_precision`]) \[cells\]: one cell, the
/// quantization of either map.
pub const MAP_TOLERANCE_CELLS: i32 = 1;

/// Scan period assumed when the log's timestamps are unusable \[s\].
pub const NOMINAL_SCAN_PERIOD_S: f64 = 0.2;

/// Grid-filter statistics of a dataset run (the `grid` object of the JSON report).
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GridEvalStats {
    /// Scans the filter processed (the rest were skipped for too little motion).
    pub processed_updates: u64,
    /// Mean wall time of a processed update \[ms\].
    pub ms_per_update_mean: f64,
    /// 99th percentile of the wall time of a processed update \[ms\].
    pub ms_per_update_p99: f64,
    /// Largest wall time of a processed update \[ms\].
    pub ms_per_update_max: f64,
    /// Scans per wall-clock second of the replay (skipped ones included).
    pub scans_per_s: f64,
    /// Tiles in the best particle's final map.
    pub tiles: usize,
    /// Times the best particle's lineage changed (every tile was queued again).
    pub best_epoch_changes: u64,
    /// Resamplings.
    pub resamplings: u64,
    /// Encoded bytes of all publisher messages.
    pub message_bytes_total: u64,
    /// Tile entries in all publisher messages.
    pub tiles_sent: u64,
    /// ATE RMSE after the best rigid 2-D fit of the estimated positions onto the corrected
    /// ones ([`rigid_alignment_2d`]) \[m\]: the error left once a rotation of the whole map
    /// (which the no-alignment ATE counts in full) is taken out.
    pub ate_rigid_fit_rmse_m: Option<f64>,
    /// Relative pose error between consecutive scans, translation RMSE \[m\]: of
    /// `(ref_k⁻¹ ⊕ ref_{k+1})⁻¹ ⊕ (est_k⁻¹ ⊕ est_{k+1})`, the local accuracy measure of
    /// Kümmerle et al., "On measuring the accuracy of SLAM algorithms", Autonomous Robots
    /// 27(4), 2009, with the corrected poses' consecutive displacements as the relations.
    pub rpe_translation_rmse_m: Option<f64>,
    /// The same relative errors' rotation RMSE \[rad\].
    pub rpe_rotation_rmse_rad: Option<f64>,
    /// Of the final map's obstacle cells, the share with an obstacle of the reference map (the
    /// same scans integrated at the corrected poses) within [`MAP_TOLERANCE_CELLS`]
    /// ([`occupied_agreement`]): doubled or smeared walls lower it.
    pub map_precision: Option<f64>,
    /// Of the reference map's obstacle cells, the share the final map has within the same
    /// tolerance: misplaced or missing walls lower it.
    pub map_recall: Option<f64>,
}

/// A CARMEN scan as the grid filter's [`Scan`] (see the module docs).
pub fn carmen_scan(scan: &LaserScan) -> Scan {
    Scan {
        angle_min_rad: scan.angle_min_rad,
        angle_increment_rad: scan.angle_increment_rad,
        range_min_m: MIN_RANGE_M,
        range_max_m: f64::from(scan.max_range_m - NO_RETURN_MARGIN_M),
        ranges_m: scan.ranges_m.clone(),
    }
}

/// The `p`-quantile (0..=1) of `values` by the nearest-rank method; 0 when empty.
fn quantile(values: &[f64], p: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let rank = (p * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// The grid RBPF's configuration for CARMEN logs: the defaults, `particles`, and beams used
/// up to [`USABLE_RANGE_M`].
pub fn carmen_slam_config(particles: usize) -> GridSlamConfig {
    GridSlamConfig {
        particles,
        sensor_model: InverseSensorModel {
            usable_range_m: Some(USABLE_RANGE_M),
            ..InverseSensorModel::default()
        },
        ..GridSlamConfig::default()
    }
}

/// Each scan's time from the log's first scan \[s\]: the log's timestamps where they are usable
/// ([`CarmenLog::timestamps_usable`]), else [`NOMINAL_SCAN_PERIOD_S`] apart.
pub fn scan_times(log: &CarmenLog) -> Vec<f64> {
    let t0_s = log.scans.first().map_or(0.0, |s| s.t_s);
    if log.timestamps_usable() {
        log.scans.iter().map(|s| s.t_s - t0_s).collect()
    } else {
        (0..log.scans.len()).map(|k| k as f64 * NOMINAL_SCAN_PERIOD_S).collect()
    }
}

/// [`DEFAULT_ODOMETRY_ALPHA`] with its standard deviations scaled by `scale`
/// (`--odometry-noise-scale`; 0: exact increments).
pub fn scaled_odometry_noise(scale: f64) -> anyhow::Result<OdometryNoise> {
    if !(scale.is_finite() && scale >= 0.0) {
        anyhow::bail!("--odometry-noise-scale {scale} must be finite and >= 0");
    }
    // α are variances per unit: the std scales by `scale`, α by its square.
    Ok(OdometryNoise { alpha: DEFAULT_ODOMETRY_ALPHA.map(|a| a * scale * scale) })
}

/// The pieces of `n` scans for `robots` robots overlapping by `overlap` of a piece.
pub fn pieces(n: usize, robots: usize, overlap: f64) -> Vec<std::ops::Range<usize>> {
    let piece = n as f64 / robots as f64;
    let extra = overlap * piece / 2.0;
    (0..robots)
        .map(|k| {
            let start = (k as f64 * piece - extra).max(0.0).round() as usize;
            let end = (((k + 1) as f64 * piece + extra).round() as usize).min(n);
            start..end
        })
        .collect()
}

/// Runs the CARMEN evaluation of `args` (a `--filter grid-rbpf` run).
pub fn evaluate_carmen(args: &DatasetEvalArgs) -> anyhow::Result<DatasetEvalReport> {
    if !args.filter.is_grid() {
        anyhow::bail!(
            "filter {} needs landmarks, but CARMEN logs hold laser scans; use --filter grid-rbpf",
            args.filter.as_str()
        );
    }
    if args.particles == 0 {
        anyhow::bail!("--particles must be at least 1");
    }
    let load_started = Instant::now();
    let log = CarmenLog::load(&args.path)
        .with_context(|| format!("loading the CARMEN log {}", args.path.display()))?;
    let first = log.scans.first().with_context(|| format!("{}: no laser scans", args.path.display()))?;
    let noise = scaled_odometry_noise(args.odometry_noise_scale)?;
    let increments = noisy_odometry(&log.scans, &noise, args.seed)?;
    let load_s = load_started.elapsed().as_secs_f64();

    let start = first.world_from_laser;
    let times = scan_times(&log);
    let time_of = |index: usize, _: &LaserScan| times[index];
    let slam_config = carmen_slam_config(args.particles);
    let (grid_config, sensor_model) = (slam_config.grid, slam_config.sensor_model);
    let config = GridCoreConfig { robot_id: "r1".into(), ..GridCoreConfig::default() };
    let mut core = GridCore::new(
        config.clone(),
        slam_config,
        start,
        Pose2::identity(),
        rand_chacha::ChaCha8Rng::seed_from_u64(args.seed),
    )?;
    let dead_reckoning = dead_reckon(start, &increments);
    // `predict` does not use the model's noise parameters.
    let odometry = OdometryMotionModel::default();

    let progress = Progress::new(log.scans.len() as u64, args.json, "scans");
    let started = Instant::now();
    let (mut ate, mut dead_reckoning_ate) = (Rmse::default(), Rmse::default());
    let mut plot = PlotData {
        reference_label: "corrected poses".into(),
        reference_as_points: false,
        ..PlotData::default()
    };
    let mut update_ms = Vec::new();
    let mut grid = GridEvalStats::default();
    let (mut messages, mut max_message_bytes) = (0u64, 0usize);
    let (mut scans, mut events_after_end, mut duration_s) = (0u64, 0u64, 0.0);
    let mut last_epoch = core.slam().best_epoch();
    let (mut estimates, mut references) = (Vec::new(), Vec::new());
    for (index, scan) in log.scans.iter().enumerate() {
        let now_s = time_of(index, scan);
        if args.max_seconds.is_some_and(|limit| now_s > limit) {
            events_after_end = (log.scans.len() - index) as u64;
            break;
        }
        let delta = match index.checked_sub(1) {
            Some(k) => odometry.predict(&Pose2::identity(), &increments[k]),
            None => Pose2::identity(),
        };
        let update_started = Instant::now();
        let outcome = core
            .handle_scan(now_s, &delta, &carmen_scan(scan))
            .with_context(|| format!("grid update with the scan of line {}", scan.line))?;
        if let UpdateOutcome::Processed(processed) = outcome {
            update_ms.push(update_started.elapsed().as_secs_f64() * 1e3);
            grid.resamplings += u64::from(processed.resampled);
            if processed.best_epoch != last_epoch {
                grid.best_epoch_changes += 1;
                last_epoch = processed.best_epoch;
            }
        }
        if let Some(envelope) = core.poll_outbound(now_s) {
            let bytes = proto::encode(&envelope).context("encoding a grid message")?;
            max_message_bytes = max_message_bytes.max(bytes.len());
            grid.message_bytes_total += bytes.len() as u64;
            grid.tiles_sent += envelope.body.as_grid_tiles().map_or(0, |g| g.tiles.len() as u64);
            messages += 1;
        }
        let estimate = core.pose();
        let reference = scan.world_from_laser;
        estimates.push(estimate);
        references.push(reference);
        let reckoned = dead_reckoning[index];
        ate.add((estimate.translation() - reference.translation()).norm());
        dead_reckoning_ate.add((reckoned.translation() - reference.translation()).norm());
        let (e, r, d) = (xy(&estimate), xy(&reference), xy(&reckoned));
        plot.estimate.push(e);
        plot.reference.push(r);
        plot.dead_reckoning.push(d);
        plot.ate_samples.push(AteSample { t_s: now_s, estimate_m: e, reference_m: r });
        scans += 1;
        duration_s = now_s;
        progress.tick(index as u64 + 1);
    }
    progress.finish();
    let wall_s = started.elapsed().as_secs_f64();

    grid.processed_updates = update_ms.len() as u64;
    grid.ms_per_update_mean = update_ms.iter().sum::<f64>() / update_ms.len().max(1) as f64;
    grid.ms_per_update_p99 = quantile(&update_ms, 0.99);
    grid.ms_per_update_max = update_ms.iter().copied().fold(0.0, f64::max);
    grid.scans_per_s = scans as f64 / wall_s.max(1e-9);
    grid.tiles = core.map().tile_count();
    grid.ate_rigid_fit_rmse_m = rigid_fit_ate(&estimates, &references);
    (grid.rpe_translation_rmse_m, grid.rpe_rotation_rmse_rad) = relative_pose_error(&estimates, &references);
    let reference_map =
        reference_map(grid_config, &sensor_model, &log.scans[..scans as usize], &Pose2::identity())?;
    let agreement = occupied_agreement(core.map(), &reference_map, OCCUPIED_PROBABILITY, MAP_TOLERANCE_CELLS);
    grid.map_precision = agreement.map(|a| a.precision);
    grid.map_recall = agreement.map(|a| a.recall);
    plot.title = format!(
        "CARMEN {}, grid-rbpf {} particles: ATE {} m (dead reckoning {} m)",
        log.name(),
        args.particles,
        fmt_opt(ate.value(), 3),
        fmt_opt(dead_reckoning_ate.value(), 2)
    );

    Ok(DatasetEvalReport {
        dataset: DatasetKind::Carmen.as_str(),
        name: log.name(),
        robot: config.robot_id,
        filter: args.filter.as_str(),
        particles: Some(args.particles),
        seed: Some(args.seed),
        duration_s,
        steps: scans,
        controls: scans.saturating_sub(1),
        scans,
        observations: 0,
        landmarks: 0,
        landmarks_true: None,
        ate_rmse_m: ate.value(),
        dead_reckoning_ate_rmse_m: dead_reckoning_ate.value(),
        ate_alignment: "none",
        ate_samples: ate.count(),
        landmark_rmse_m: None,
        landmark_alignment: "none",
        nees_mean: None,
        messages,
        max_message_bytes,
        dropped: DroppedCounts { events_after_end, ..DroppedCounts::default() },
        load_s,
        wall_s,
        steps_per_s: scans as f64 / wall_s.max(1e-9),
        grid: Some(grid),
        plot,
        map_image: Some(GrayImage::of_grid(core.map())),
        reference_map_image: Some(GrayImage::of_grid(&reference_map)),
        map_overlay_image: Some(OverlayImage::of_grids(core.map(), &reference_map)),
    })
}

/// The grid `scans` make at their corrected poses (mapping with known poses) with the filter's
/// grid and sensor model, in the frame `frame_from_log` maps the log's into (the identity for
/// the log's own frame): what a filter's map is compared with.
pub fn reference_map<'a>(
    grid: GridConfig,
    sensor_model: &InverseSensorModel,
    scans: impl IntoIterator<Item = &'a LaserScan>,
    frame_from_log: &Pose2,
) -> anyhow::Result<OccupancyGrid> {
    let mut map = OccupancyGrid::new(grid)?;
    for scan in scans {
        let pose = frame_from_log.compose(&scan.world_from_laser);
        map.integrate_scan(sensor_model, &pose, &carmen_scan(scan))
            .with_context(|| format!("reference map: the scan of line {}", scan.line))?;
    }
    Ok(map)
}

/// ATE RMSE after the best rigid fit of `estimates`' positions onto `references`'.
fn rigid_fit_ate(estimates: &[Pose2], references: &[Pose2]) -> Option<f64> {
    let from: Vec<_> = estimates.iter().map(Pose2::translation).collect();
    let to: Vec<_> = references.iter().map(Pose2::translation).collect();
    let fit = rigid_alignment_2d(&from, &to)?;
    let mut rmse = Rmse::default();
    for (f, t) in from.iter().zip(&to) {
        rmse.add((fit.transform_point(f) - t).norm());
    }
    rmse.value()
}

/// Translation and rotation RMSE of the relative pose errors between consecutive poses (see
/// [`GridEvalStats::rpe_translation_rmse_m`]).
fn relative_pose_error(estimates: &[Pose2], references: &[Pose2]) -> (Option<f64>, Option<f64>) {
    let (mut translation, mut rotation) = (Rmse::default(), Rmse::default());
    for (e, r) in estimates.windows(2).zip(references.windows(2)) {
        let estimated = e[0].inverse().compose(&e[1]);
        let reference = r[0].inverse().compose(&r[1]);
        let error = reference.inverse().compose(&estimated);
        translation.add(error.x.hypot(error.y));
        rotation.add(error.theta.abs());
    }
    (translation.value(), rotation.value())
}

fn xy(pose: &Pose2) -> [f64; 2] {
    [pose.x, pose.y]
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("n/a".to_string(), |v| format!("{v:.digits$}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_by_nearest_rank() {
        let values: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&values, 0.99), 99.0);
        assert_eq!(quantile(&values, 1.0), 100.0);
        assert_eq!(quantile(&values, 0.0), 1.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
    }

    /// A path that is the reference rotated and shifted as a whole has a large ATE, none after
    /// the rigid fit, and no relative error; a single step's slip shows in the relative error
    /// as that slip.
    #[test]
    fn rigid_fit_and_relative_errors_separate_global_from_local_error() {
        let references: Vec<Pose2> =
            (0..40).map(|k| Pose2::new(0.3 * k as f64, (0.2 * k as f64).sin(), 0.1 * k as f64)).collect();
        let world_offset = Pose2::new(1.0, -2.0, 0.3);
        let moved: Vec<Pose2> = references.iter().map(|r| world_offset.compose(r)).collect();
        assert!(rigid_fit_ate(&moved, &references).unwrap() < 1e-9);
        let (t, r) = relative_pose_error(&moved, &references);
        assert!(t.unwrap() < 1e-9 && r.unwrap() < 1e-9, "{t:?} {r:?}");

        // Slip of 0.1 m forward and 0.05 rad at the end of step 10 → 11, carried on by the
        // rest of the path.
        let slip = Pose2::new(0.1, 0.0, 0.05);
        let mut slipped = references.clone();
        let after_slip = references[11].compose(&slip);
        for k in 11..slipped.len() {
            slipped[k] = after_slip.compose(&references[11].inverse().compose(&references[k]));
        }
        let (t, r) = relative_pose_error(&slipped, &references);
        let steps = (references.len() - 1) as f64;
        assert!((t.unwrap() - (0.1f64.powi(2) / steps).sqrt()).abs() < 1e-9, "{t:?}");
        assert!((r.unwrap() - (0.05f64.powi(2) / steps).sqrt()).abs() < 1e-9, "{r:?}");
        // A bent path is not a rigid motion of the reference: the fit cannot take it out.
        assert!(rigid_fit_ate(&slipped, &references).unwrap() > 1e-3);
    }
}
