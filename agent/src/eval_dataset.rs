//! `fleetmap-agent eval-dataset`: replay a real dataset through the same [`AgentCore`] that
//! runs online and score it against the dataset's ground truth.
//!
//! # Replay
//! A loader ([`crate::datasets`]) turns the files into one time-ordered stream of
//! [`ReplayEvent`]s. Controls are held from their timestamp until the next one (zero-order
//! hold). Before every event the filter is predicted from the previous event's time to this
//! one with the control in force (`dt` = the gap between consecutive events; no step when
//! `dt = 0`), so each measurement group is applied at its own time and odometry runs at its
//! own rate. The core's clock (`now_s`) is the time since the replay start.
//!
//! # MR.CLAM
//! Known correspondences (the landmark's subject id). With robot ground truth (dataset 6) the
//! replay starts at the latest of the first odometry and first ground-truth timestamps, from
//! the ground-truth pose there (known start, no alignment). Without ground truth it starts at
//! the first odometry row from the origin, and the landmark RMSE is taken after a rigid fit
//! of the estimated map onto the surveyed one (`landmark_alignment = "rigid"`).
//! Noise: the values fitted against ground truth in the data README, mapped once onto our
//! models, the same for every run (see [`mrclam_models`]).
//! Metrics: ATE RMSE and pose NEES against the Vicon pose interpolated at every odometry
//! time (skipping Vicon dropouts longer than [`MAX_GROUND_TRUTH_GAP_S`]); landmark RMSE of the
//! final map against `Landmark_Groundtruth.dat`; dead-reckoning ATE of the same controls from
//! the same start, for reference.
//!
//! # Victoria Park
//! Unknown correspondences (`Observation::id = None`): EKF or FastSLAM; SEIF needs known ids
//! and is refused with an error. The vehicle starts at the origin. ATE is taken against the
//! GPS: the estimated position of the *laser* (the point of the ACFR vehicle model, where
//! the GPS track lies — 3.9 m ahead of the rear axle in our data), interpolated at the GPS
//! times, rigidly fitted ([`rigid_alignment_2d`]) onto the fixes, leaving out the GPS jumps
//! ([`VictoriaDataset::gps_jumps`]). There is no landmark ground truth (`landmark_rmse_m`
//! null) and no heading truth (`nees_mean` null). Noise: see [`victoria_models`].
//!
//! # CARMEN
//! Laser logs with corrected poses, run through the grid RBPF (`--filter grid-rbpf`): see
//! [`crate::eval_carmen`]. The report has the same shape, with `grid` statistics added and
//! `map.png` in the report directory.

use crate::core::{AgentConfig, AgentCore};
use crate::datasets::mrclam::MrclamDataset;
use crate::datasets::victoria::{AckermannGeometry, VictoriaDataset};
use crate::datasets::{PoseTrack, ReplayEvent, TimedPose};
use crate::eval_carmen::GridEvalStats;
use crate::filters::{FilterKind, FilterParams, build_estimator};
use crate::progress::Progress;
use crate::report::{AteSample, GrayImage, OverlayImage, PlotData};
use anyhow::Context;
use fleetmap_proto as proto;
use fleetmap_slam::metrics::{Mean, Rmse, pose_nees};
use fleetmap_slam::{Pose2, RangeBearingModel, VelocityControl, VelocityMotionModel};
use nalgebra::Vector2;
use std::path::PathBuf;
use std::time::Instant;

/// Longest Vicon dropout that is interpolated across \[s\]; inside longer gaps there is no
/// ground truth (dataset 6 has gaps of up to 2 s).
pub const MAX_GROUND_TRUTH_GAP_S: f64 = 1.0;

/// Longest gap between two estimated poses across which the estimate is interpolated at a
/// GPS time [s] (Victoria Park's inputs come at 40 Hz).
const MAX_ESTIMATE_GAP_S: f64 = 5.0;

/// Which dataset format a directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DatasetKind {
    /// UTIAS MR.CLAM: a `MRCLAM_DatasetN/` directory.
    Mrclam,
    /// Victoria Park: the `ascii/` directory (`inputs.dat`, `measurements.dat`, `gps.dat`).
    Victoria,
    /// A CARMEN laser log file with corrected poses (e.g. `intel-corrected.log`).
    Carmen,
}

impl DatasetKind {
    /// The name used on the command line and in reports.
    pub fn as_str(self) -> &'static str {
        match self {
            DatasetKind::Mrclam => "mrclam",
            DatasetKind::Victoria => "victoria",
            DatasetKind::Carmen => "carmen",
        }
    }
}

/// Arguments of the dataset evaluation.
#[derive(Debug, Clone, clap::Args)]
pub struct DatasetEvalArgs {
    /// Dataset format.
    #[arg(long, value_enum)]
    pub dataset: DatasetKind,
    /// Dataset directory (`.../MRCLAM_Dataset6`, `.../victoria_park/ascii`) or CARMEN log file.
    #[arg(long)]
    pub path: PathBuf,
    /// MR.CLAM robot number (1–5); ignored for Victoria Park.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=5))]
    pub robot: u8,
    /// Local filter (Victoria Park needs one that handles unknown correspondences: ekf;
    /// CARMEN needs grid-rbpf).
    #[arg(long, value_enum, default_value = "ekf")]
    pub filter: FilterKind,
    /// Particles, for particle filters (ignored by ekf and seif).
    #[arg(long, default_value_t = 100)]
    pub particles: usize,
    /// SEIF: most active landmarks after sparsification.
    #[arg(long, default_value_t = 8)]
    pub active_landmarks: usize,
    /// Print one JSON object on stdout instead of a table (and hide the progress bar).
    #[arg(long)]
    pub json: bool,
    /// Also write `DIR/metrics.json`, `DIR/ate.csv` and `DIR/trajectory.png`.
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// Replay at most this many seconds of data from the start.
    #[arg(long, value_name = "S")]
    pub max_seconds: Option<f64>,
    /// Seed of the filter's random number generator (particle filters).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// CARMEN: scale of the synthetic odometry noise's standard deviations (1 = the default
    /// `DEFAULT_ODOMETRY_ALPHA`; 0 = the corrected poses' exact increments, which isolates
    /// the scan matcher's own drift).
    #[arg(long, default_value_t = 1.0, value_name = "K")]
    pub odometry_noise_scale: f64,
}

impl DatasetEvalArgs {
    /// Arguments with the defaults of the command line for `dataset` at `path`.
    pub fn new(dataset: DatasetKind, path: impl Into<PathBuf>) -> Self {
        Self {
            dataset,
            path: path.into(),
            robot: 1,
            filter: FilterKind::Ekf,
            particles: 100,
            active_landmarks: 8,
            json: false,
            report: None,
            max_seconds: None,
            seed: 0,
            odometry_noise_scale: 1.0,
        }
    }
}

/// Input rows the loaders or the replay left out, by reason.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct DroppedCounts {
    /// MR.CLAM measurement rows with a barcode not in `Barcodes.dat`.
    pub unknown_barcode_rows: usize,
    /// MR.CLAM sightings of other robots (not used by single-robot filters).
    pub robot_sightings: usize,
    /// Rows out of time order in the files (sorted into place, not dropped).
    pub out_of_order_rows: usize,
    /// Events before the replay start (their last control is still used).
    pub events_before_start: u64,
    /// Events after the `--max-seconds` limit.
    pub events_after_end: u64,
    /// Victoria Park GPS fixes left out of the ATE as jumps
    /// ([`VictoriaDataset::gps_jumps`](crate::datasets::victoria::VictoriaDataset::gps_jumps)).
    pub gps_jumps: usize,
}

/// The result of one dataset evaluation. Field names match the simulator
/// [`EvalReport`](crate::eval::EvalReport) where the quantity is the same.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DatasetEvalReport {
    /// Dataset format (`mrclam`, `victoria`, `carmen`).
    pub dataset: &'static str,
    /// Dataset name (the directory name, e.g. `MRCLAM_Dataset6`).
    pub name: String,
    /// Robot evaluated (`r1`..`r5`; `r1` for Victoria Park's single vehicle).
    pub robot: String,
    /// Filter name.
    pub filter: &'static str,
    /// Particles used, for particle filters.
    pub particles: Option<usize>,
    /// Seed of the filter's random number generator, for particle filters.
    pub seed: Option<u64>,
    /// Seconds of data replayed.
    pub duration_s: f64,
    /// Events processed (controls + scans).
    pub steps: u64,
    /// Control events processed.
    pub controls: u64,
    /// Scans processed.
    pub scans: u64,
    /// Landmark observations processed.
    pub observations: u64,
    /// Landmarks in the final map.
    pub landmarks: usize,
    /// Landmarks in the dataset's ground truth (MR.CLAM).
    pub landmarks_true: Option<usize>,
    /// Robot position RMSE \[m\]; see `ate_alignment`.
    pub ate_rmse_m: Option<f64>,
    /// Dead reckoning over the same controls from the same start, same alignment \[m\].
    pub dead_reckoning_ate_rmse_m: Option<f64>,
    /// How the trajectory was compared: `none` (known start) or `rigid` (fitted).
    pub ate_alignment: &'static str,
    /// Number of (estimate, truth) pairs in the ATE.
    pub ate_samples: u64,
    /// Landmark position RMSE of the final map \[m\]; see `landmark_alignment`.
    pub landmark_rmse_m: Option<f64>,
    /// How the map was compared: `none` or `rigid`.
    pub landmark_alignment: &'static str,
    /// Mean robot-pose NEES (3 dof) where ground truth exists.
    pub nees_mean: Option<f64>,
    /// Messages the agent core produced.
    pub messages: u64,
    /// Largest encoded message \[bytes\].
    pub max_message_bytes: usize,
    /// Input left out, by reason.
    pub dropped: DroppedCounts,
    /// Wall-clock time to load and check the files \[s\].
    pub load_s: f64,
    /// Wall-clock time of the replay \[s\].
    pub wall_s: f64,
    /// Steps per wall-clock second of the replay.
    pub steps_per_s: f64,
    /// Grid-filter statistics (`grid-rbpf` runs only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grid: Option<GridEvalStats>,
    /// Trajectories and maps for the plot (not serialized).
    #[serde(skip)]
    pub plot: PlotData,
    /// The final occupancy grid as an image, for `map.png` (grid runs; not serialized).
    #[serde(skip)]
    pub map_image: Option<GrayImage>,
    /// The grid the same scans make at the reference poses, for `map_reference.png` (CARMEN
    /// grid runs; not serialized).
    #[serde(skip)]
    pub reference_map_image: Option<GrayImage>,
    /// The final grid's obstacles over the reference grid's, for `map_overlay.png` (CARMEN grid
    /// runs; not serialized).
    #[serde(skip)]
    pub map_overlay_image: Option<OverlayImage>,
}

/// Runs the dataset evaluation, prints its report (a table, or one JSON object with
/// `--json`) and writes the `--report` directory.
pub fn run(args: &DatasetEvalArgs) -> anyhow::Result<()> {
    let report = evaluate_dataset(args)?;
    if let Some(dir) = &args.report {
        crate::report::write_report(dir, &report)?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
        if let Some(dir) = &args.report {
            println!("report              {}", dir.display());
        }
    }
    Ok(())
}

/// Runs one dataset evaluation and returns its report (no printing besides the progress bar).
pub fn evaluate_dataset(args: &DatasetEvalArgs) -> anyhow::Result<DatasetEvalReport> {
    if let Some(s) = args.max_seconds
        && !(s.is_finite() && s >= 0.0)
    {
        anyhow::bail!("--max-seconds {s} must be finite and >= 0");
    }
    if args.filter.is_grid() && args.dataset != DatasetKind::Carmen {
        anyhow::bail!(
            "filter grid-rbpf maps laser scans, but {} has landmark observations only; use --dataset carmen",
            args.dataset.as_str()
        );
    }
    match args.dataset {
        DatasetKind::Mrclam => evaluate_mrclam(args),
        DatasetKind::Victoria => evaluate_victoria(args),
        DatasetKind::Carmen => crate::eval_carmen::evaluate_carmen(args),
    }
}

/// Whether a filter uses `--particles`.
fn uses_particles(kind: FilterKind) -> bool {
    match kind {
        FilterKind::Ekf | FilterKind::Seif => false,
        FilterKind::Fastslam1 | FilterKind::Fastslam2 | FilterKind::GridRbpf => true,
    }
}

/// Whether a filter can run without known correspondences.
fn handles_unknown_correspondences(kind: FilterKind) -> bool {
    match kind {
        FilterKind::Ekf | FilterKind::Fastslam1 | FilterKind::Fastslam2 => true,
        FilterKind::Seif | FilterKind::GridRbpf => false,
    }
}

/// MR.CLAM forward-velocity noise [m/√s], fitted against Vicon (data README: odometry σ ≈
/// (0.0077, 0.0014, 0.0157) per √s in x, y, θ of the robot frame).
pub const MRCLAM_XY_STD_PER_SQRT_S: f64 = 0.0077;
/// MR.CLAM heading noise [rad/√s] (same fit).
pub const MRCLAM_THETA_STD_PER_SQRT_S: f64 = 0.0157;
/// MR.CLAM landmark range noise, constant approximation \[m\]: the fit is σ ≈ 0.066 m + 0.020·r;
/// the landmark ranges of dataset 6 (all 5 robots, 15,383 sightings) have median 3.62 m
/// (σ 0.138 m) and the RMS of σ(r) over them is 0.143 m.
pub const MRCLAM_RANGE_STD_M: f64 = 0.14;
/// MR.CLAM landmark bearing noise \[rad\] (fit: 0.0083 rad).
pub const MRCLAM_BEARING_STD_RAD: f64 = 0.0083;

/// The motion and sensor models used for every MR.CLAM run.
///
/// The fitted odometry noise is a random walk per √s, independent of the commanded speed, which
/// is exactly the additive `pose_std_per_sqrt_s` term of [`VelocityMotionModel`] (so the
/// result does not depend on the odometry rate, unlike control-space noise per step). That term
/// is diagonal in the *map* frame, which cannot express the robot-frame anisotropy (forward
/// 0.0077, lateral 0.0014): the forward value is used for both x and y (conservative
/// sideways). The control-dependent terms (`alpha`, `min_control_std`) are zero. The velocity
/// commands overstate the true motion by 5–10 % and lead it by 0.2–0.25 s (data README); this
/// bias is not modelled.
pub fn mrclam_models() -> (VelocityMotionModel, RangeBearingModel) {
    (
        VelocityMotionModel {
            alpha: [0.0; 4],
            min_control_std: [0.0; 2],
            pose_std_per_sqrt_s: [
                MRCLAM_XY_STD_PER_SQRT_S,
                MRCLAM_XY_STD_PER_SQRT_S,
                MRCLAM_THETA_STD_PER_SQRT_S,
            ],
        },
        RangeBearingModel { range_std_m: MRCLAM_RANGE_STD_M, bearing_std_rad: MRCLAM_BEARING_STD_RAD },
    )
}

/// Heading random walk of the Victoria Park motion model [rad/√s].
///
/// Control-space noise is white per input, and at 40 Hz its effect on the pose averages away
/// (pose variance per second ∝ Δt), while the car's real heading error is slow: steering
/// play, a steering-encoder bias and wheel slip. Dead reckoning over the log ends 93 m (ATE)
/// off the GPS, and a constant steering bias of +0.005 rad alone takes that to 31 m. The
/// rate-independent random walk is the term that can express such error. 0.02 rad/√s (a
/// heading σ of 0.2 rad after 100 s without trees) was chosen by a sweep against the GPS:
/// EKF ATE 13.1 / 1.51 / 1.55 / 1.58 / 1.74 m at 0.005 / 0.01 / 0.02 / 0.03 / 0.05 rad/√s
/// (0.005 was the value before), and FastSLAM 2.0 (100 particles, seeds 0–2) 4.0 / 2.26 /
/// 1.42 m at 0.01, 1.43 / 1.56 / 2.06 m at 0.02, 1.48 / 2.27 / 1.43 m at 0.04. So this one
/// value is fitted to the evaluation's own reference; the others are set from the sensors.
pub const VICTORIA_THETA_STD_PER_SQRT_S: f64 = 0.02;

/// The motion and sensor models used for every Victoria Park run.
///
/// Set from the sensors: speed std 5 % of the speed plus 0.05 m/s; turn-rate std 5 % of the
/// rate plus 0.5 %·v rad/s (≈ 0.8° of steering through `ω = v·tan α / L`) plus 0.005 rad/s; a
/// random walk of 0.05 m/√s in position for wheel slip and
/// [`VICTORIA_THETA_STD_PER_SQRT_S`] in heading (the one value fitted, see there); tree range
/// 0.5 m (trunk-centre estimate from a partial arc) and bearing 0.02 rad (~1.1°, a few 0.5°
/// laser beams).
pub fn victoria_models() -> (VelocityMotionModel, RangeBearingModel) {
    (
        VelocityMotionModel {
            alpha: [0.05f64.powi(2), 0.0, 0.005f64.powi(2), 0.05f64.powi(2)],
            min_control_std: [0.05, 0.005],
            pose_std_per_sqrt_s: [0.05, 0.05, VICTORIA_THETA_STD_PER_SQRT_S],
        },
        RangeBearingModel { range_std_m: 0.5, bearing_std_rad: 0.02 },
    )
}

fn evaluate_mrclam(args: &DatasetEvalArgs) -> anyhow::Result<DatasetEvalReport> {
    let load_started = Instant::now();
    let dataset = MrclamDataset::load(&args.path)?;
    let robot = dataset.load_robot(args.robot)?;
    let events = robot.events();
    let load_s = load_started.elapsed().as_secs_f64();

    let first_odometry_s = robot.start_s().context("no odometry")?;
    let truth = robot.ground_truth.as_ref();
    let (t0_s, initial_pose) = match truth {
        Some(track) => {
            let t0_s = first_odometry_s.max(track.start_s().context("empty ground truth")?);
            let pose = track
                .interpolate(t0_s, MAX_GROUND_TRUTH_GAP_S)
                .with_context(|| format!("no ground truth at the replay start {t0_s} s"))?;
            (t0_s, pose)
        }
        None => (first_odometry_s, Pose2::identity()),
    };
    let (motion, sensor) = mrclam_models();
    let params = FilterParams {
        seif_active_landmarks: args.active_landmarks,
        particles: args.particles,
        seed: args.seed,
        ..FilterParams::new(motion, sensor, initial_pose)
    };
    let config = AgentConfig {
        robot_id: format!("r{}", args.robot),
        scope: proto::IdScope::Global,
        ..AgentConfig::default()
    };
    let mut agent = AgentCore::new(config.clone(), build_estimator(args.filter, &params)?)?;

    let mut replay = replay(
        &mut agent,
        &ReplayPlan {
            events: &events,
            t0_s,
            t_end_s: args.max_seconds.map_or(f64::INFINITY, |s| t0_s + s),
            initial_pose,
            truth,
            motion,
        },
        args.json,
    )?;

    // Landmark RMSE by id; without robot ground truth the map frame is arbitrary, so the
    // estimated map is first fitted rigidly onto the surveyed one.
    let estimates = agent.estimator().landmarks();
    let pairs: Vec<(Vector2<f64>, Vector2<f64>)> = estimates
        .iter()
        .filter_map(|e| dataset.landmark(e.id).map(|l| (e.mean, Vector2::new(l.x_m, l.y_m))))
        .collect();
    let map_alignment = if truth.is_some() {
        Some(Pose2::identity())
    } else {
        let (from, to): (Vec<_>, Vec<_>) = pairs.iter().copied().unzip();
        (pairs.len() >= 2).then(|| rigid_alignment_2d(&from, &to)).flatten()
    };
    let landmark_rmse_m = map_alignment.and_then(|a| {
        let mut rmse = Rmse::default();
        for (estimate, surveyed) in &pairs {
            rmse.add((a.transform_point(estimate) - surveyed).norm());
        }
        rmse.value()
    });
    let align = map_alignment.unwrap_or_default();
    let plot = PlotData {
        title: format!(
            "MR.CLAM {} robot {}, {}: ATE {} m, landmark RMSE {} m",
            dataset.name(),
            args.robot,
            args.filter.as_str(),
            fmt_opt(replay.ate.value(), 3),
            fmt_opt(landmark_rmse_m, 3)
        ),
        estimate: replay.estimate.iter().map(|p| xy(&align.transform_point(&p.pose.translation()))).collect(),
        reference: replay.truth_path.clone(),
        reference_label: "ground truth (Vicon)".into(),
        reference_as_points: false,
        dead_reckoning: replay
            .dead_reckoning
            .iter()
            .map(|p| xy(&align.transform_point(&p.pose.translation())))
            .collect(),
        estimated_landmarks: estimates.iter().map(|e| xy(&align.transform_point(&e.mean))).collect(),
        true_landmarks: dataset.landmarks.iter().map(|l| [l.x_m, l.y_m]).collect(),
        ate_samples: std::mem::take(&mut replay.ate_samples),
        tracks: Vec::new(),
    };
    Ok(DatasetEvalReport {
        dataset: DatasetKind::Mrclam.as_str(),
        name: dataset.name(),
        robot: config.robot_id,
        filter: args.filter.as_str(),
        particles: uses_particles(args.filter).then_some(args.particles),
        seed: uses_particles(args.filter).then_some(args.seed),
        duration_s: replay.duration_s,
        steps: replay.steps,
        controls: replay.controls,
        scans: replay.scans,
        observations: replay.observations,
        landmarks: agent.estimator().landmark_count(),
        landmarks_true: Some(dataset.landmarks.len()),
        ate_rmse_m: replay.ate.value(),
        dead_reckoning_ate_rmse_m: replay.dead_reckoning_ate.value(),
        ate_alignment: "none",
        ate_samples: replay.ate.count(),
        landmark_rmse_m,
        landmark_alignment: if truth.is_some() { "none" } else { "rigid" },
        nees_mean: replay.nees.value(),
        messages: replay.messages,
        max_message_bytes: replay.max_message_bytes,
        dropped: DroppedCounts {
            unknown_barcode_rows: robot.stats.unknown_barcode_rows,
            robot_sightings: robot.robot_sightings.len(),
            out_of_order_rows: robot.stats.odometry_out_of_order + robot.stats.measurement_out_of_order,
            events_before_start: replay.events_before_start,
            events_after_end: replay.events_after_end,
            gps_jumps: 0,
        },
        load_s,
        wall_s: replay.wall_s,
        steps_per_s: replay.steps as f64 / replay.wall_s.max(1e-9),
        grid: None,
        plot,
        map_image: None,
        reference_map_image: None,
        map_overlay_image: None,
    })
}

fn evaluate_victoria(args: &DatasetEvalArgs) -> anyhow::Result<DatasetEvalReport> {
    if !handles_unknown_correspondences(args.filter) {
        anyhow::bail!(
            "filter {} needs known landmark correspondences, but Victoria Park's trees are anonymous; use --filter ekf",
            args.filter.as_str()
        );
    }
    let load_started = Instant::now();
    let dataset = VictoriaDataset::load(&args.path)?;
    let geometry = AckermannGeometry::default();
    let events = dataset.events(&geometry);
    let load_s = load_started.elapsed().as_secs_f64();

    let t0_s = dataset.inputs.first().context("no inputs")?.t_s;
    let initial_pose = Pose2::identity();
    let (motion, sensor) = victoria_models();
    let params = FilterParams {
        seif_active_landmarks: args.active_landmarks,
        particles: args.particles,
        seed: args.seed,
        ..FilterParams::new(motion, sensor, initial_pose)
    };
    let config =
        AgentConfig { robot_id: "r1".into(), scope: proto::IdScope::Local, ..AgentConfig::default() };
    let mut agent = AgentCore::new(config.clone(), build_estimator(args.filter, &params)?)?;
    let t_end_s = args.max_seconds.map_or(f64::INFINITY, |s| t0_s + s);
    let replay = replay(
        &mut agent,
        &ReplayPlan { events: &events, t0_s, t_end_s, initial_pose, truth: None, motion },
        args.json,
    )?;

    // ATE against GPS: estimated positions at the GPS times, rigidly fitted onto the fixes.
    let last_s = replay.estimate.last().map_or(t0_s, |p| p.t_s);
    let gps_jumps = dataset.gps_jumps();
    let gps: Vec<_> = dataset
        .gps
        .iter()
        .enumerate()
        .filter(|(i, g)| g.t_s >= t0_s && g.t_s <= last_s && gps_jumps.binary_search(i).is_err())
        .map(|(_, g)| g)
        .collect();
    let gps_point_in_vehicle = Vector2::from(geometry.laser_offset_m);
    let fit = |track: &[TimedPose]| {
        let track = PoseTrack::new(track.to_vec());
        let (mut from, mut to, mut times) = (Vec::new(), Vec::new(), Vec::new());
        for g in &gps {
            if let Some(p) = track.interpolate(g.t_s, MAX_ESTIMATE_GAP_S) {
                from.push(p.transform_point(&gps_point_in_vehicle));
                to.push(Vector2::new(g.x_m, g.y_m));
                times.push(g.t_s);
            }
        }
        let alignment = rigid_alignment_2d(&from, &to)?;
        let mut rmse = Rmse::default();
        let mut samples = Vec::with_capacity(from.len());
        for ((f, t), t_s) in from.iter().zip(&to).zip(&times) {
            let aligned = alignment.transform_point(f);
            rmse.add((aligned - t).norm());
            samples.push(AteSample { t_s: *t_s, estimate_m: xy(&aligned), reference_m: xy(t) });
        }
        Some((alignment, rmse, samples))
    };
    let estimate_fit = fit(&replay.estimate);
    let dead_reckoning_fit = fit(&replay.dead_reckoning);
    let dead_reckoning_alignment = dead_reckoning_fit.as_ref().map(|(a, ..)| *a).unwrap_or_default();
    let (estimate_alignment, ate, ate_samples) = estimate_fit.unwrap_or_default();

    let estimator = agent.estimator();
    let estimates = estimator.landmarks();
    let plot = PlotData {
        title: format!(
            "Victoria Park, {}: ATE vs GPS {} m (rigid fit), {} landmarks",
            args.filter.as_str(),
            fmt_opt(ate.value(), 2),
            estimates.len()
        ),
        estimate: replay
            .estimate
            .iter()
            .map(|p| xy(&estimate_alignment.transform_point(&p.pose.translation())))
            .collect(),
        reference: gps.iter().map(|g| [g.x_m, g.y_m]).collect(),
        reference_label: "GPS".into(),
        reference_as_points: true,
        dead_reckoning: replay
            .dead_reckoning
            .iter()
            .map(|p| xy(&dead_reckoning_alignment.transform_point(&p.pose.translation())))
            .collect(),
        estimated_landmarks: estimates
            .iter()
            .map(|e| xy(&estimate_alignment.transform_point(&e.mean)))
            .collect(),
        true_landmarks: Vec::new(),
        ate_samples,
        tracks: Vec::new(),
    };
    Ok(DatasetEvalReport {
        dataset: DatasetKind::Victoria.as_str(),
        name: dataset
            .dir
            .canonicalize()
            .ok()
            .and_then(|d| {
                // `.../victoria_park/ascii` → `victoria_park`.
                let last = d.file_name()?.to_string_lossy().into_owned();
                if last == "ascii" {
                    d.parent()?.file_name().map(|n| n.to_string_lossy().into_owned())
                } else {
                    Some(last)
                }
            })
            .unwrap_or_else(|| dataset.dir.display().to_string()),
        robot: config.robot_id,
        filter: args.filter.as_str(),
        particles: uses_particles(args.filter).then_some(args.particles),
        seed: uses_particles(args.filter).then_some(args.seed),
        duration_s: replay.duration_s,
        steps: replay.steps,
        controls: replay.controls,
        scans: replay.scans,
        observations: replay.observations,
        landmarks: estimator.landmark_count(),
        landmarks_true: None,
        ate_rmse_m: ate.value(),
        dead_reckoning_ate_rmse_m: dead_reckoning_fit.and_then(|(_, r, _)| r.value()),
        ate_alignment: "rigid",
        ate_samples: ate.count(),
        landmark_rmse_m: None,
        landmark_alignment: "none",
        nees_mean: None,
        messages: replay.messages,
        max_message_bytes: replay.max_message_bytes,
        dropped: DroppedCounts {
            out_of_order_rows: dataset.stats.out_of_order_rows,
            gps_jumps: gps_jumps.len(),
            events_before_start: replay.events_before_start,
            events_after_end: replay.events_after_end,
            ..DroppedCounts::default()
        },
        load_s,
        wall_s: replay.wall_s,
        steps_per_s: replay.steps as f64 / replay.wall_s.max(1e-9),
        grid: None,
        plot,
        map_image: None,
        reference_map_image: None,
        map_overlay_image: None,
    })
}

/// What to replay.
struct ReplayPlan<'a> {
    events: &'a [ReplayEvent],
    /// Replay start: earlier events only set the control in force.
    t0_s: f64,
    /// Replay end (inclusive).
    t_end_s: f64,
    /// Start pose (of the filter and of dead reckoning).
    initial_pose: Pose2,
    /// Robot ground truth, if any.
    truth: Option<&'a PoseTrack>,
    /// Motion model for dead reckoning.
    motion: VelocityMotionModel,
}

/// What a replay produced.
#[derive(Default)]
struct ReplayOutcome {
    steps: u64,
    controls: u64,
    scans: u64,
    observations: u64,
    events_before_start: u64,
    events_after_end: u64,
    duration_s: f64,
    /// Estimated pose after each control event.
    estimate: Vec<TimedPose>,
    /// Dead-reckoned pose after each control event.
    dead_reckoning: Vec<TimedPose>,
    /// Ground-truth positions at the control events where it exists.
    truth_path: Vec<[f64; 2]>,
    /// The ATE samples (estimate and ground truth at the same control events).
    ate_samples: Vec<AteSample>,
    ate: Rmse,
    dead_reckoning_ate: Rmse,
    nees: Mean,
    messages: u64,
    max_message_bytes: usize,
    wall_s: f64,
}

fn replay(agent: &mut AgentCore, plan: &ReplayPlan<'_>, quiet: bool) -> anyhow::Result<ReplayOutcome> {
    let mut out = ReplayOutcome::default();
    let progress = Progress::new(plan.events.len() as u64, quiet, "events");
    let started = Instant::now();
    let mut t_s = plan.t0_s;
    let mut control = VelocityControl::default();
    let mut dead_reckoning = plan.initial_pose;
    for (index, event) in plan.events.iter().enumerate() {
        let event_s = event.t_s();
        if event_s > plan.t_end_s {
            out.events_after_end = (plan.events.len() - index) as u64;
            break;
        }
        if event_s < plan.t0_s {
            // Before the start only the control in force matters.
            if let ReplayEvent::Control { control: c, .. } = event {
                control = *c;
            }
            out.events_before_start += 1;
            continue;
        }
        let now_s = event_s - plan.t0_s;
        let dt_s = event_s - t_s;
        if dt_s > 0.0 {
            agent
                .handle_control(now_s, &control, dt_s)
                .with_context(|| format!("motion update to t = {event_s} s (event {index})"))?;
            dead_reckoning = plan.motion.predict(&dead_reckoning, &control, dt_s);
            t_s = event_s;
        }
        match event {
            ReplayEvent::Control { control: c, .. } => {
                control = *c;
                out.controls += 1;
                let estimator = agent.estimator();
                let pose = estimator.pose();
                out.estimate.push(TimedPose { t_s: event_s, pose });
                out.dead_reckoning.push(TimedPose { t_s: event_s, pose: dead_reckoning });
                if let Some(truth) = plan.truth.and_then(|t| t.interpolate(event_s, MAX_GROUND_TRUTH_GAP_S)) {
                    out.ate.add((pose.translation() - truth.translation()).norm());
                    out.dead_reckoning_ate.add((dead_reckoning.translation() - truth.translation()).norm());
                    if let Some(n) = pose_nees(&pose, &estimator.pose_covariance(), &truth) {
                        out.nees.add(n);
                    }
                    out.truth_path.push(xy(&truth.translation()));
                    out.ate_samples.push(AteSample {
                        t_s: event_s,
                        estimate_m: xy(&pose.translation()),
                        reference_m: xy(&truth.translation()),
                    });
                }
            }
            ReplayEvent::Scan { observations, .. } => {
                agent
                    .handle_observations(now_s, observations)
                    .with_context(|| format!("measurement update at t = {event_s} s (event {index})"))?;
                out.scans += 1;
                out.observations += observations.len() as u64;
            }
        }
        if let Some(envelope) = agent.poll_outbound(now_s) {
            let bytes = proto::encode(&envelope).context("encoding an outbound message")?;
            out.max_message_bytes = out.max_message_bytes.max(bytes.len());
            out.messages += 1;
        }
        out.steps += 1;
        progress.tick(index as u64 + 1);
    }
    progress.finish();
    out.wall_s = started.elapsed().as_secs_f64();
    out.duration_s = (t_s - plan.t0_s).max(0.0);
    Ok(out)
}

/// The rigid transform (rotation and translation, no scale) that best maps the points `from`
/// onto the points `to` in the least-squares sense, `to ≈ T ∘ from`; `None` without points or
/// with mismatched lengths.
///
/// Closed form of S. Umeyama, "Least-squares estimation of transformation parameters between
/// two point patterns", IEEE TPAMI 13(4), 1991 (equivalently B. K. P. Horn, "Closed-form
/// solution of absolute orientation using unit quaternions", JOSA A 4(4), 1987) with the scale
/// fixed to 1, specialized to 2-D: with centred points `a = from − mean(from)`,
/// `b = to − mean(to)`, `Σ bᵀ R(θ) a = cos θ·Σ a·b + sin θ·Σ a×b` is maximized by
/// `θ = atan2(Σ a×b, Σ a·b)` (a proper rotation by construction, so the reflection case of
/// the SVD solution cannot arise), and `t = mean(to) − R(θ)·mean(from)`.
pub fn rigid_alignment_2d(from: &[Vector2<f64>], to: &[Vector2<f64>]) -> Option<Pose2> {
    let sums = CentredSums::of(from, to)?;
    Some(sums.transform(1.0))
}

/// The similarity (rotation, translation and scale) that best maps `from` onto `to`,
/// `to ≈ t + s R(θ) from`: the rigid part as a pose and the scale `s`; `None` without points,
/// with mismatched lengths, or with all of `from` at one point.
///
/// Umeyama (1991, see [`rigid_alignment_2d`]) with the scale free: the same `θ`, and
/// `s = √((Σ a·b)² + (Σ a×b)²) / Σ |a|²`, `t = mean(to) − s R(θ) mean(from)`. Used to tell a
/// map's shape from its size: a map drawn right but a percent too large has a rigid-fit error
/// that grows with its extent and a similarity-fit error that does not.
pub fn similarity_alignment_2d(from: &[Vector2<f64>], to: &[Vector2<f64>]) -> Option<(Pose2, f64)> {
    let sums = CentredSums::of(from, to)?;
    if sums.from_norm2 <= 0.0 {
        return None;
    }
    let scale = sums.dot.hypot(sums.cross) / sums.from_norm2;
    Some((sums.transform(scale), scale))
}

/// The centroids and centred sums both fits are made of.
struct CentredSums {
    mean_from: Vector2<f64>,
    mean_to: Vector2<f64>,
    /// `Σ a·b`.
    dot: f64,
    /// `Σ a×b`.
    cross: f64,
    /// `Σ |a|²`.
    from_norm2: f64,
}

impl CentredSums {
    fn of(from: &[Vector2<f64>], to: &[Vector2<f64>]) -> Option<Self> {
        if from.is_empty() || from.len() != to.len() {
            return None;
        }
        let n = from.len() as f64;
        let mean_from = from.iter().sum::<Vector2<f64>>() / n;
        let mean_to = to.iter().sum::<Vector2<f64>>() / n;
        let (mut dot, mut cross, mut from_norm2) = (0.0, 0.0, 0.0);
        for (f, t) in from.iter().zip(to) {
            let (a, b) = (f - mean_from, t - mean_to);
            dot += a.dot(&b);
            cross += a.x * b.y - a.y * b.x;
            from_norm2 += a.norm_squared();
        }
        Some(Self { mean_from, mean_to, dot, cross, from_norm2 })
    }

    /// The pose `(t, θ)` of the fit with scale `scale`: `t = mean(to) − scale R(θ) mean(from)`.
    fn transform(&self, scale: f64) -> Pose2 {
        let theta = self.cross.atan2(self.dot);
        let (s, c) = theta.sin_cos();
        let m = self.mean_from;
        let t = self.mean_to - scale * Vector2::new(c * m.x - s * m.y, s * m.x + c * m.y);
        Pose2::new(t.x, t.y, theta)
    }
}

fn xy(v: &Vector2<f64>) -> [f64; 2] {
    [v.x, v.y]
}

fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or("n/a".to_string(), |v| format!("{v:.digits$}"))
}

fn print_table(r: &DatasetEvalReport) {
    println!("dataset             {} ({})", r.name, r.dataset);
    println!("filter              {}", r.filter);
    println!("robot               {}", r.robot);
    println!("duration            {:.1} s of data", r.duration_s);
    println!(
        "steps               {} ({} controls, {} scans, {} observations)",
        r.steps, r.controls, r.scans, r.observations
    );
    match r.landmarks_true {
        Some(n) => println!("landmarks           {} (of {n} surveyed)", r.landmarks),
        None => println!("landmarks           {}", r.landmarks),
    }
    println!(
        "ATE RMSE            {} m (alignment: {}, {} samples)",
        fmt_opt(r.ate_rmse_m, 4),
        r.ate_alignment,
        r.ate_samples
    );
    println!("dead reckoning ATE  {} m", fmt_opt(r.dead_reckoning_ate_rmse_m, 4));
    println!("landmark RMSE       {} m (alignment: {})", fmt_opt(r.landmark_rmse_m, 4), r.landmark_alignment);
    println!("NEES mean (3 dof)   {}", fmt_opt(r.nees_mean, 3));
    println!("messages            {} (max {} bytes)", r.messages, r.max_message_bytes);
    if let Some(g) = &r.grid {
        println!(
            "grid updates        {} processed: {:.2} ms mean, {:.2} ms p99, {:.2} ms max",
            g.processed_updates, g.ms_per_update_mean, g.ms_per_update_p99, g.ms_per_update_max
        );
        println!(
            "grid                {} tiles; {} best-lineage changes, {} resamplings; {} tiles sent in {} bytes",
            g.tiles, g.best_epoch_changes, g.resamplings, g.tiles_sent, g.message_bytes_total
        );
        println!("scans/s             {:.1}", g.scans_per_s);
        println!(
            "ATE after rigid fit {} m; relative pose error per scan {} m, {} rad (RMSE)",
            fmt_opt(g.ate_rigid_fit_rmse_m, 4),
            fmt_opt(g.rpe_translation_rmse_m, 4),
            fmt_opt(g.rpe_rotation_rmse_rad, 5)
        );
    }
    let d = &r.dropped;
    println!(
        "dropped             {} unknown-barcode rows, {} robot sightings unused, {} events before start, {} after end ({} rows re-sorted)",
        d.unknown_barcode_rows,
        d.robot_sightings,
        d.events_before_start,
        d.events_after_end,
        d.out_of_order_rows
    );
    println!(
        "wall time           {:.3} s ({:.0} steps/s; loading {:.3} s)",
        r.wall_s, r.steps_per_s, r.load_s
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_alignment_recovers_a_known_transform() {
        let truth = Pose2::new(3.0, -2.0, 2.5);
        let from: Vec<Vector2<f64>> =
            (0..20).map(|k| Vector2::new((k as f64 * 0.7).sin() * 10.0, k as f64 * 0.3)).collect();
        let to: Vec<Vector2<f64>> = from.iter().map(|p| truth.transform_point(p)).collect();
        let fit = rigid_alignment_2d(&from, &to).unwrap();
        assert!((fit.to_vector() - truth.to_vector()).norm() < 1e-9, "{fit:?}");
        assert!(rigid_alignment_2d(&[], &[]).is_none());
        assert!(rigid_alignment_2d(&from, &to[1..]).is_none());
    }

    #[test]
    fn similarity_alignment_recovers_a_known_scale_and_transform() {
        let (truth, scale) = (Pose2::new(3.0, -2.0, 2.5), 1.013);
        let from: Vec<Vector2<f64>> =
            (0..20).map(|k| Vector2::new((k as f64 * 0.7).sin() * 10.0, k as f64 * 0.3)).collect();
        let to: Vec<Vector2<f64>> = from.iter().map(|p| truth.transform_point(&(scale * p))).collect();
        let (fit, s) = similarity_alignment_2d(&from, &to).unwrap();
        assert!((s - scale).abs() < 1e-12, "{s}");
        assert!((fit.to_vector() - truth.to_vector()).norm() < 1e-9, "{fit:?}");
        // The rigid fit of the same points keeps an error the similarity does not.
        let rigid = rigid_alignment_2d(&from, &to).unwrap();
        assert!((rigid.theta - truth.theta).abs() < 1e-12);
        let worst =
            from.iter().zip(&to).map(|(f, t)| (rigid.transform_point(f) - t).norm()).fold(0.0, f64::max);
        assert!(worst > 0.05, "{worst}");
        assert!(similarity_alignment_2d(&[Vector2::new(1.0, 1.0); 3], &to[..3]).is_none());
        assert!(similarity_alignment_2d(&from, &to[1..]).is_none());
    }

    #[test]
    fn particles_and_unknown_correspondences_per_filter() {
        assert!(!uses_particles(FilterKind::Ekf));
        assert!(handles_unknown_correspondences(FilterKind::Ekf));
        assert!(!handles_unknown_correspondences(FilterKind::Seif));
    }
}
