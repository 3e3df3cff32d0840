//! `fleetmap-server eval`: a whole fleet replayed from a real dataset through agent cores and
//! one server core, in process, and scored against the dataset's ground truth.
//!
//! # What runs
//! One [`AgentCore`] per robot (the same sans-IO core and local filter as online) and one
//! [`ServerCore`] in [`StartPoseMode::Estimate`]. Every message an agent produces is encoded
//! with [`proto::encode`] and handed to [`ServerCore::handle_keyed_message`] as bytes on the
//! key of its kind (landmarks, sightings), so the server decodes and validates exactly what it would receive over
//! zenoh; only the network is left out (no loss, no latency). The robots' event streams are
//! merged by time, so the server sees the fleet's messages interleaved as they were produced;
//! every core gets the fleet clock `now_s` = dataset time − the earliest robot's start.
//! The server's alignment is polled after every delivered message (it rate-limits itself,
//! [`AlignmentConfig::interval_s`]).
//!
//! # Unknown start poses, really unknown
//! MR.CLAM's odometry and measurements are robot-relative, but its ground truth and landmark
//! survey share one world frame. Nothing of that frame reaches the cores: each robot's filter
//! starts at the identity, so its map frame is its own start pose, and no agent or the server
//! ever sees ground truth. Landmark ids are hidden as well: without `--known-ids` each agent
//! numbers the landmarks itself, `1, 2, …` in the order *it* first saw them, and sends them as
//! [`proto::IdScope::Local`] ids, so two robots' numbers for one barcode agree only by
//! chance and mean nothing to the server, which has to find correspondences by alignment.
//! With `--known-ids` the agents send the landmark's subject id as an `IdScope::Global` id and
//! the server links equal ids ([`AlignmentConfig::known_ids`]); the frames still have to be
//! aligned from the maps.
//!
//! # Scores
//! The evaluation keeps, per robot, which of its ids is which surveyed landmark; only the
//! scoring uses it.
//! - *Fused map*: the server's merged world-frame landmarks ([`ServerCore::world_landmarks`]).
//!   Each is labelled with the surveyed landmark most of its members are; members that are a
//!   different one count as `wrong_members`, a surveyed landmark held by two merged ones counts
//!   in `duplicate_landmarks`. The world frame is the anchor's start frame, so the map is
//!   compared after one rigid fit onto the survey ([`rigid_alignment_2d`], fitted on the
//!   merged landmarks' means; `landmark_rmse_m`), the way the batch reference of
//!   `tools/gtsam_mrclam.py --joint` is, and, without any fit, through the anchor's true
//!   start pose (`landmark_rmse_anchor_start_m`).
//! - *ATE* per aligned robot: its filter's pose after every odometry row, mapped by its final
//!   `world_from_robot` and the same map fit, against the Vicon pose at that time (dropouts
//!   over [`MAX_GROUND_TRUTH_GAP_S`] skipped).
//! - *Time until aligned*: the fleet time of the first poll after which the server held the
//!   robot aligned (the anchor: its first message).
//! - *Bytes*: the encoded size of every message the robot's agent sent.
//! - *Refusals*: the server's refused landmark alignments of each robot, by reason
//!   ([`RefusalCounts`]), to tell a map that never overlaps from one that is ambiguous.
//! - *Robot-robot sightings*: MR.CLAM's measurements of robots (subjects 1–5) go to each
//!   robot's agent ([`AgentCore::handle_robot_sighting`], the observed robot named by its fleet
//!   id `rK`), which publishes them in `RobotSightings` messages; the server pairs mutual ones
//!   into alignment candidates ([`crate::sightings`]) with the agents' own range-bearing noise
//!   and MR.CLAM's speed limits (its commands never exceed 0.086 m/s and 0.57 rad/s; 0.1 m/s and
//!   0.6 rad/s are used). `--no-sightings` leaves them out (the landmark alignment alone).
//!   Per robot the report gives the kind of the accepted candidate (`aligned_via`) and the
//!   sighting messages' count and bytes (included in `messages` and `bytes_sent`).
//! - With `--batch FILE` (the JSON that `tools/gtsam_mrclam.py --joint` prints) the report
//!   adds the batch optimum's landmark RMSE and the ratio to it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use fleetmap_agent::datasets::mrclam::{MrclamDataset, ROBOT_COUNT, RobotSighting};
use fleetmap_agent::datasets::{PoseTrack, ReplayEvent, TimedPose};
use fleetmap_agent::eval_dataset::{
    MAX_GROUND_TRUTH_GAP_S, mrclam_models, rigid_alignment_2d, similarity_alignment_2d,
};
use fleetmap_agent::filters::{FilterKind, FilterParams, build_estimator};
use fleetmap_agent::progress::Progress;
use fleetmap_agent::report::{PlotData, PlotTrack, plot_trajectory};
use fleetmap_agent::{AgentConfig, AgentCore};
use fleetmap_proto::{self as proto, keys::TopicKind};
use fleetmap_slam::alignment::CandidateKind;
use fleetmap_slam::alignment::sighting::SightingNoise;
use fleetmap_slam::metrics::Rmse;
use fleetmap_slam::{
    LandmarkId, Observation, Pose2, RangeBearing, RangeBearingModel, VelocityControl, VelocityMotionModel,
};
use nalgebra::Vector2;

use crate::alignment::{AlignmentConfig, RefusalCounts, StartPoseMode};
use crate::core::{CoreConfig, ServerCore};
use crate::sightings::{SightingConfig, SightingStats};

/// Dataset formats the fleet evaluation reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FleetDataset {
    /// UTIAS MR.CLAM: a `MRCLAM_DatasetN/` directory, all five robots.
    Mrclam,
    /// A CARMEN laser log (`--filter grid-rbpf`) cut into `--robots` robots that start at
    /// unknown poses and are aligned by their grids ([`crate::eval_grid`]).
    Carmen,
}

/// Arguments of `fleetmap-server eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct FleetEvalArgs {
    /// Dataset format.
    #[arg(long, value_enum)]
    pub dataset: FleetDataset,
    /// Dataset directory (`.../MRCLAM_Dataset6`).
    #[arg(long)]
    pub path: PathBuf,
    /// Every robot's local filter.
    #[arg(long, value_enum, default_value = "ekf")]
    pub filter: FilterKind,
    /// Particles, for particle filters.
    #[arg(long, default_value_t = 100)]
    pub particles: usize,
    /// SEIF: most active landmarks after sparsification.
    #[arg(long, default_value_t = 8)]
    pub active_landmarks: usize,
    /// Landmark ids are shared across robots (the barcodes' subject ids); default: every robot
    /// numbers its landmarks itself.
    #[arg(long)]
    pub known_ids: bool,
    /// Print one JSON object on stdout instead of a table (and hide the progress bar).
    #[arg(long)]
    pub json: bool,
    /// Also write `DIR/metrics.json` and `DIR/fleet.png` (fused map and trajectories vs truth).
    #[arg(long, value_name = "DIR")]
    pub report: Option<PathBuf>,
    /// The JSON output of `tools/gtsam_mrclam.py --joint` on the same dataset: adds the batch
    /// optimum's landmark RMSE and the ratio.
    #[arg(long, value_name = "FILE")]
    pub batch: Option<PathBuf>,
    /// Replay at most this many seconds of data (fleet time).
    #[arg(long, value_name = "S")]
    pub max_seconds: Option<f64>,
    /// Seed of the particle filters' random number generators (robot k uses seed + k).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Leave the robot-robot sightings out (landmark alignment only).
    #[arg(long)]
    pub no_sightings: bool,
    /// The robot whose start frame is the world frame (`r1`…); default: the first to send, as
    /// a server without `--anchor` does. A robot of the fleet, or the run is refused.
    #[arg(long, value_name = "ROBOT")]
    pub anchor: Option<String>,
    /// CARMEN: robots the log is cut into.
    #[arg(long, default_value_t = 2)]
    pub robots: usize,
    /// CARMEN: share of a robot's piece of the log that the next robot replays too.
    #[arg(long, default_value_t = 0.2)]
    pub overlap: f64,
    /// CARMEN: the last robot replays its piece mirrored, the map of a mirror-image building
    /// that must never be aligned (a negative control).
    #[arg(long)]
    pub mirror_last: bool,
}

/// One robot's input to [`run_fleet`].
#[derive(Debug, Clone)]
pub struct FleetRobot {
    /// Robot id on the wire (`r1`…).
    pub id: String,
    /// Its replay stream in its own clock (controls, scans with the ids its agent uses).
    pub events: Vec<ReplayEvent>,
    /// Its ground truth, in the truth frame, if the dataset has it.
    pub truth: Option<PoseTrack>,
    /// Which surveyed landmark each of its landmark ids is (scoring only).
    pub subject_of_id: BTreeMap<LandmarkId, u32>,
    /// Its sightings of other robots, in time order.
    pub sightings: Vec<FleetSighting>,
}

/// One robot's sighting of another, as its agent gets it.
#[derive(Debug, Clone, PartialEq)]
pub struct FleetSighting {
    /// Time [s, the robot's clock].
    pub t_s: f64,
    /// The fleet id of the robot seen.
    pub observed: String,
    /// Range and bearing in the observer's body frame.
    pub z: RangeBearing,
}

/// The filter and server settings of one fleet run.
#[derive(Debug, Clone)]
pub struct FleetSettings {
    /// Every robot's local filter.
    pub filter: FilterKind,
    /// Particles, for particle filters.
    pub particles: usize,
    /// SEIF: most active landmarks.
    pub active_landmarks: usize,
    /// Base seed of the particle filters.
    pub seed: u64,
    /// Motion model of every robot's filter.
    pub motion: VelocityMotionModel,
    /// Landmark sensor model of every robot's filter.
    pub sensor: RangeBearingModel,
    /// Whether ids are shared across robots (`IdScope::Global` + server `known_ids`).
    pub known_ids: bool,
    /// Replay at most this long [s of fleet time].
    pub max_seconds: Option<f64>,
    /// Hide the progress bar.
    pub quiet: bool,
    /// The server's sighting pairing; `None`: sightings are not replayed.
    pub sightings: Option<SightingConfig>,
    /// The anchor robot's id (`CoreConfig::anchor_robot`); `None`: the first to send.
    pub anchor: Option<String>,
}

/// One robot's results.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RobotResult {
    /// Robot id.
    pub id: String,
    /// Whether it is the anchor (its start frame is the world frame).
    pub anchor: bool,
    /// Whether the server held it aligned at the end.
    pub aligned: bool,
    /// Fleet time of the first poll that held it aligned \[s\].
    pub aligned_after_s: Option<f64>,
    /// Times its alignment was lost after it was first aligned.
    pub unaligned_again: u32,
    /// Its robot id's reference robot at the end.
    pub reference: Option<String>,
    /// The kind of the accepted candidate at the end (`landmarks`, `sighting`).
    pub aligned_via: Option<&'static str>,
    /// Its final `world_from_robot` `[x_m, y_m, θ_rad]`.
    pub world_from_robot: [f64; 3],
    /// Alignment attempts and how many were refused.
    pub alignment_attempts: u64,
    /// Refused alignment attempts.
    pub alignment_refusals: u64,
    /// Refused alignment attempts by reason.
    pub refusals_by_reason: RefusalCounts,
    /// Position RMSE in the truth frame (final alignment, then the map fit) \[m\]; aligned robots.
    pub ate_rmse_m: Option<f64>,
    /// Pairs in the ATE.
    pub ate_samples: u64,
    /// Landmarks in its local map at the end.
    pub landmarks_local: usize,
    /// Messages its agent sent.
    pub messages: u64,
    /// Bytes its agent sent (encoded messages).
    pub bytes_sent: u64,
    /// Largest message [bytes].
    pub max_message_bytes: usize,
    /// Sightings of other robots replayed to its agent.
    pub sightings: u64,
    /// Sighting messages its agent sent (included in `messages`).
    pub sighting_messages: u64,
    /// Bytes of those (included in `bytes_sent`).
    pub sighting_bytes: u64,
}

/// The batch optimum the fused map is compared with.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BatchComparison {
    /// Where it was read from.
    pub file: String,
    /// Its landmark RMSE \[m\].
    pub landmark_rmse_m: f64,
    /// Fused landmark RMSE / batch landmark RMSE.
    pub ratio: Option<f64>,
}

/// The result of one fleet evaluation.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FleetEvalReport {
    /// Dataset format.
    pub dataset: &'static str,
    /// Dataset name (`MRCLAM_Dataset6`).
    pub name: String,
    /// Local filter.
    pub filter: &'static str,
    /// Whether ids were shared across robots.
    pub known_ids: bool,
    /// Fleet time replayed \[s\].
    pub duration_s: f64,
    /// Per robot, by id.
    pub robots: Vec<RobotResult>,
    /// Whether every robot was aligned at the end.
    pub all_aligned: bool,
    /// Landmarks in the merged world map.
    pub landmarks_fused: usize,
    /// Surveyed landmarks.
    pub landmarks_true: usize,
    /// Surveyed landmarks that some merged landmark stands for.
    pub landmarks_covered: usize,
    /// Merged-landmark members that are another surveyed landmark than their cluster's label.
    pub wrong_members: usize,
    /// Surveyed landmarks held by more than one merged landmark.
    pub duplicate_landmarks: usize,
    /// Merged-landmark RMSE after one rigid fit onto the survey \[m\].
    pub landmark_rmse_m: Option<f64>,
    /// The fit `truth_from_world` `[x_m, y_m, θ_rad]`.
    pub map_fit: Option<[f64; 3]>,
    /// Merged-landmark RMSE with the world frame placed by the anchor's true start pose, no
    /// fit \[m\].
    pub landmark_rmse_anchor_start_m: Option<f64>,
    /// The batch optimum, with `--batch`.
    pub batch: Option<BatchComparison>,
    /// Messages of all robots.
    pub messages: u64,
    /// Bytes of all robots.
    pub bytes_sent: u64,
    /// Messages the server accepted.
    pub server_accepted: u64,
    /// Messages the server rejected.
    pub server_rejected: u64,
    /// The server's sighting store and last pairing (`None` without sightings).
    pub sightings: Option<SightingStats>,
    /// Scans before their robot's first odometry row (not replayed).
    pub scans_before_start: u64,
    /// Wall-clock time of the replay \[s\].
    pub wall_s: f64,
    /// For `fleet.png` (not serialized).
    #[serde(skip)]
    pub plot: PlotData,
    /// The final state, for `fleetmap-server refine` (not serialized).
    #[serde(skip)]
    pub outcome: FleetOutcome,
}

/// What a fleet run ended with, beyond its scores: the starting point of an offline
/// refinement ([`crate::refine`]).
#[derive(Debug, Clone, Default)]
pub struct FleetOutcome {
    /// Per robot, in input order.
    pub robots: Vec<RobotOutcome>,
    /// The merged world map's landmarks.
    pub merged: Vec<MergedLandmark>,
}

/// A merged landmark: its members `(robot id, the robot's landmark id)` and mean `[x_m, y_m]`.
pub type MergedLandmark = (Vec<(String, LandmarkId)>, [f64; 2]);

/// One robot's final state.
#[derive(Debug, Clone, Default)]
pub struct RobotOutcome {
    /// Its filter pose after every odometry row, in its own frame.
    pub track: Vec<TimedPose>,
    /// Its final `world_from_robot`, when aligned.
    pub world_from_robot: Option<Pose2>,
}

/// Runs `fleetmap-server eval`: prints a table (or one JSON object) and writes `--report`.
pub fn run(args: &FleetEvalArgs) -> anyhow::Result<()> {
    let mut report = match args.dataset {
        FleetDataset::Mrclam => evaluate_mrclam(args)?,
        FleetDataset::Carmen => {
            let report = crate::eval_grid::evaluate(args)?;
            if let Some(dir) = &args.report {
                let path = dir.join("metrics.json");
                std::fs::write(&path, serde_json::to_string_pretty(&report)?)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            if args.json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                crate::eval_grid::print_table(&report);
            }
            return Ok(());
        }
    };
    if let Some(path) = &args.batch {
        report.batch = Some(read_batch(path, report.landmark_rmse_m)?);
    }
    if let Some(dir) = &args.report {
        write_report(dir, &report)?;
    }
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

/// Loads all five robots of an MR.CLAM dataset and runs them as a fleet.
pub fn evaluate_mrclam(args: &FleetEvalArgs) -> anyhow::Result<FleetEvalReport> {
    let (name, robots, truth, settings) = load_mrclam_fleet(args)?;
    let mut report = run_fleet(&robots, &truth, &settings)?;
    report.dataset = "mrclam";
    report.name = name;
    Ok(report)
}

/// The fleet of an MR.CLAM dataset as `args` ask for it: its name, the robots' inputs, the
/// surveyed landmarks `(subject, [x_m, y_m])` and the run's settings.
#[allow(clippy::type_complexity)]
pub fn load_mrclam_fleet(
    args: &FleetEvalArgs,
) -> anyhow::Result<(String, Vec<FleetRobot>, Vec<(u32, [f64; 2])>, FleetSettings)> {
    if args.dataset != FleetDataset::Mrclam {
        anyhow::bail!(
            "this command replays MR.CLAM landmark fleets; --dataset {:?} is not one",
            args.dataset
        );
    }
    if args.filter.is_grid() {
        anyhow::bail!("MR.CLAM has landmark observations only; grid-rbpf cannot run on it");
    }
    let dataset = MrclamDataset::load(&args.path)?;
    let mut robots = Vec::with_capacity(usize::from(ROBOT_COUNT));
    for k in 1..=ROBOT_COUNT {
        let robot = match dataset.load_robot(k) {
            Ok(robot) => robot,
            // A robot whose file is missing cannot run (MR.CLAM dataset 3 has no odometry of
            // robot 4): the fleet is the others, with a warning naming the file.
            Err(e @ fleetmap_agent::datasets::DatasetError::Missing { .. }) => {
                tracing::warn!(robot = k, error = %e, "robot left out of the fleet");
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let (events, subject_of_id) = hide_ids(robot.events(), args.known_ids);
        let sightings = if args.no_sightings { Vec::new() } else { fleet_sightings(&robot.robot_sightings) };
        robots.push(FleetRobot {
            id: format!("r{k}"),
            events,
            truth: robot.ground_truth,
            subject_of_id,
            sightings,
        });
    }
    if robots.len() < 2 {
        anyhow::bail!(
            "{}: only {} of the {ROBOT_COUNT} robots have all their files; a fleet needs two",
            args.path.display(),
            robots.len()
        );
    }
    if let Some(anchor) = &args.anchor
        && !robots.iter().any(|r| &r.id == anchor)
    {
        let ids: Vec<&str> = robots.iter().map(|r| r.id.as_str()).collect();
        anyhow::bail!("--anchor {anchor}: not a robot of this fleet ({})", ids.join(", "));
    }
    let truth: Vec<(u32, [f64; 2])> = dataset.landmarks.iter().map(|l| (l.subject, [l.x_m, l.y_m])).collect();
    let (motion, sensor) = mrclam_models();
    let settings = FleetSettings {
        filter: args.filter,
        particles: args.particles,
        active_landmarks: args.active_landmarks,
        seed: args.seed,
        motion,
        sensor,
        known_ids: args.known_ids,
        max_seconds: args.max_seconds,
        quiet: args.json,
        sightings: (!args.no_sightings).then(|| SightingConfig {
            // The same camera measures robots' barcodes and landmarks' (the agents' model).
            noise: SightingNoise { range_std_m: sensor.range_std_m, bearing_std_rad: sensor.bearing_std_rad },
            max_speed_mps: MRCLAM_MAX_SPEED_MPS,
            max_turn_rate_radps: MRCLAM_MAX_TURN_RATE_RADPS,
            ..SightingConfig::default()
        }),
        anchor: args.anchor.clone(),
    };
    Ok((dataset.name(), robots, truth, settings))
}

/// MR.CLAM robots' speed bound for the sighting pairing [m/s]: the commands of dataset 6
/// never exceed 0.086 m/s (rounded up).
pub const MRCLAM_MAX_SPEED_MPS: f64 = 0.1;

/// MR.CLAM robots' turn-rate bound for the sighting pairing [rad/s]: the commands never
/// exceed 0.57 rad/s.
pub const MRCLAM_MAX_TURN_RATE_RADPS: f64 = 0.6;

/// A robot's MR.CLAM sightings with the robot seen named by its fleet id (`rK` for subject K).
pub fn fleet_sightings(sightings: &[RobotSighting]) -> Vec<FleetSighting> {
    sightings
        .iter()
        .map(|s| FleetSighting { t_s: s.t_s, observed: format!("r{}", s.subject), z: s.z })
        .collect()
}

/// The robot's replay with its landmark ids as its agent sends them, and which surveyed
/// landmark each id is. With `known_ids` the ids stay the subject ids; otherwise the robot
/// numbers the landmarks `1, 2, …` in the order it first saw them (see the module docs).
pub fn hide_ids(events: Vec<ReplayEvent>, known_ids: bool) -> (Vec<ReplayEvent>, BTreeMap<LandmarkId, u32>) {
    let mut own_id_of: BTreeMap<LandmarkId, LandmarkId> = BTreeMap::new();
    let mut subject_of_id = BTreeMap::new();
    let events = events
        .into_iter()
        .map(|event| match event {
            ReplayEvent::Scan { t_s, observations } => {
                let observations = observations
                    .into_iter()
                    .map(|o| {
                        let id = o.id.map(|subject| {
                            let next = own_id_of.len() as LandmarkId + 1;
                            let own =
                                if known_ids { subject } else { *own_id_of.entry(subject).or_insert(next) };
                            subject_of_id.insert(own, subject);
                            own
                        });
                        Observation { z: o.z, id }
                    })
                    .collect();
                ReplayEvent::Scan { t_s, observations }
            }
            control => control,
        })
        .collect();
    (events, subject_of_id)
}

/// Per-robot replay state.
struct RobotRun {
    agent: AgentCore,
    key: String,
    sightings_key: String,
    /// Time of the robot's first control: its replay starts there [s, its clock].
    start_s: f64,
    last_s: f64,
    control: VelocityControl,
    started: bool,
    /// Filter pose after every control, in the robot's own frame.
    track: Vec<TimedPose>,
    messages: u64,
    bytes: u64,
    max_message_bytes: usize,
    sightings: u64,
    sighting_messages: u64,
    sighting_bytes: u64,
    watch: AlignmentWatch,
}

/// When a robot of a replayed fleet was first aligned, and how often it lost it again.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct AlignmentWatch {
    /// Fleet time of the first poll that held it aligned.
    pub(crate) aligned_after_s: Option<f64>,
    aligned_now: bool,
    /// Times it was aligned, then not.
    pub(crate) unaligned_again: u32,
}

impl AlignmentWatch {
    /// Notes robot `robot_id`'s alignment after the poll at `now_s` (logging the changes).
    pub(crate) fn note(&mut self, server: &ServerCore, robot_id: &str, now_s: f64) {
        let aligned = server.alignment_status(robot_id).is_some_and(|s| s.aligned);
        if aligned && !self.aligned_now && self.aligned_after_s.is_none() {
            self.aligned_after_s = Some(now_s);
            tracing::info!(robot = %robot_id, fleet_s = now_s, "aligned");
        } else if !aligned && self.aligned_now {
            self.unaligned_again += 1;
            tracing::warn!(robot = %robot_id, fleet_s = now_s, "alignment lost");
        }
        self.aligned_now = aligned;
    }
}

/// Replays `robots` as one fleet through agent cores and a server core (see the module docs)
/// and scores the merged map against `landmarks_true` (`(subject, [x_m, y_m])`).
pub fn run_fleet(
    robots: &[FleetRobot],
    landmarks_true: &[(u32, [f64; 2])],
    settings: &FleetSettings,
) -> anyhow::Result<FleetEvalReport> {
    let started = Instant::now();
    let mut server = ServerCore::new(CoreConfig {
        start_pose: StartPoseMode::Estimate,
        alignment: AlignmentConfig { known_ids: settings.known_ids, ..AlignmentConfig::default() },
        sightings: settings.sightings.clone().unwrap_or_default(),
        anchor_robot: settings.anchor.clone(),
        ..CoreConfig::default()
    });
    let fleet = server.config().fleet.clone();
    let mut runs = Vec::with_capacity(robots.len());
    for (k, robot) in robots.iter().enumerate() {
        let start_s = robot
            .events
            .iter()
            .find(|e| matches!(e, ReplayEvent::Control { .. }))
            .map(ReplayEvent::t_s)
            .with_context(|| format!("robot {} has no odometry", robot.id))?;
        let params = FilterParams {
            seif_active_landmarks: settings.active_landmarks,
            particles: settings.particles,
            seed: settings.seed.wrapping_add(k as u64),
            // The robot's map frame is its own start pose: nothing of the truth frame.
            ..FilterParams::new(settings.motion, settings.sensor, Pose2::identity())
        };
        let scope = if settings.known_ids { proto::IdScope::Global } else { proto::IdScope::Local };
        let config = AgentConfig { robot_id: robot.id.clone(), scope, ..AgentConfig::default() };
        runs.push(RobotRun {
            agent: AgentCore::new(config, build_estimator(settings.filter, &params)?)?,
            key: proto::keys::robot_topic(&fleet, &robot.id, TopicKind::Landmarks),
            sightings_key: proto::keys::robot_topic(&fleet, &robot.id, TopicKind::Sightings),
            start_s,
            last_s: start_s,
            control: VelocityControl::default(),
            started: false,
            track: Vec::new(),
            messages: 0,
            bytes: 0,
            max_message_bytes: 0,
            sightings: 0,
            sighting_messages: 0,
            sighting_bytes: 0,
            watch: AlignmentWatch::default(),
        });
    }
    let fleet_start_s = runs.iter().map(|r| r.start_s).fold(f64::INFINITY, f64::min);
    let end_s = settings.max_seconds.map_or(f64::INFINITY, |s| fleet_start_s + s);

    // All events of all robots by time; at equal times in robot order, a robot's replay events
    // before its sightings (a stable sort). `(t_s, robot, index, is_sighting)`.
    let replay_sightings = settings.sightings.is_some();
    let mut order: Vec<(f64, usize, usize, bool)> = robots
        .iter()
        .enumerate()
        .flat_map(|(r, robot)| {
            let events = robot.events.iter().enumerate().map(move |(i, e)| (e.t_s(), r, i, false));
            let sightings = robot.sightings.iter().enumerate().map(move |(i, s)| (s.t_s, r, i, true));
            events.chain(sightings.filter(move |_| replay_sightings))
        })
        .collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));

    let progress = Progress::new(order.len() as u64, settings.quiet, "events");
    let (mut scans_before_start, mut fleet_s) = (0u64, 0.0f64);
    for (step, &(event_s, r, i, is_sighting)) in order.iter().enumerate() {
        if event_s > end_s {
            break;
        }
        let run = &mut runs[r];
        if event_s < run.start_s {
            scans_before_start += 1;
            continue;
        }
        let now_s = event_s - fleet_start_s;
        fleet_s = now_s;
        let dt_s = event_s - run.last_s;
        if run.started && dt_s > 0.0 {
            run.agent
                .handle_control(now_s, &run.control, dt_s)
                .with_context(|| format!("{}: motion update to t = {event_s} s", robots[r].id))?;
        }
        run.started = true;
        run.last_s = event_s;
        if is_sighting {
            let sighting = &robots[r].sightings[i];
            run.sightings += 1;
            // A sighting the agent refuses (none in MR.CLAM) is left out, like a misread.
            if let Err(e) = run.agent.handle_robot_sighting(now_s, &sighting.observed, &sighting.z) {
                tracing::debug!(robot = %robots[r].id, error = %e, "sighting refused");
            }
        }
        match robots[r].events.get(i).filter(|_| !is_sighting) {
            None => {}
            Some(ReplayEvent::Control { control, .. }) => {
                run.control = *control;
                run.track.push(TimedPose { t_s: event_s, pose: run.agent.estimator().pose() });
            }
            Some(ReplayEvent::Scan { observations, .. }) => {
                run.agent
                    .handle_observations(now_s, observations)
                    .with_context(|| format!("{}: measurement update at t = {event_s} s", robots[r].id))?;
            }
        }
        if let Some(envelope) = run.agent.poll_sightings(now_s) {
            let bytes = proto::encode(&envelope).context("encoding a sighting message")?;
            run.messages += 1;
            run.bytes += bytes.len() as u64;
            run.sighting_messages += 1;
            run.sighting_bytes += bytes.len() as u64;
            run.max_message_bytes = run.max_message_bytes.max(bytes.len());
            let _ = server.handle_keyed_message(now_s, &run.sightings_key, &bytes);
            server.poll_alignment(now_s);
            note_alignment(&server, &mut runs, robots, now_s);
        }
        let run = &mut runs[r];
        if let Some(envelope) = run.agent.poll_outbound(now_s) {
            let bytes = proto::encode(&envelope).context("encoding an agent message")?;
            run.messages += 1;
            run.bytes += bytes.len() as u64;
            run.max_message_bytes = run.max_message_bytes.max(bytes.len());
            // A rejection is counted by the core; the report shows the count.
            let _ = server.handle_keyed_message(now_s, &run.key, &bytes);
            server.poll_alignment(now_s);
            note_alignment(&server, &mut runs, robots, now_s);
        }
        progress.tick(step as u64 + 1);
    }
    progress.finish();

    score(robots, runs, &mut server, landmarks_true, settings, fleet_s, scans_before_start, started)
}

/// Records, after a poll, which robots are aligned now.
fn note_alignment(server: &ServerCore, runs: &mut [RobotRun], robots: &[FleetRobot], now_s: f64) {
    for (run, robot) in runs.iter_mut().zip(robots) {
        run.watch.note(server, &robot.id, now_s);
    }
}

/// The rigid fit `truth_from_world` of estimated landmark positions `from` onto their surveyed
/// positions `to`, and the RMSE through it (the way the batch reference is scored).
pub(crate) fn fit_onto_survey(from: &[Vector2<f64>], to: &[Vector2<f64>]) -> (Option<Pose2>, Option<f64>) {
    let fit = (from.len() >= 2).then(|| rigid_alignment_2d(from, to)).flatten();
    let rmse = fit.as_ref().and_then(|f| rmse_through(f, from, to));
    (fit, rmse)
}

/// Position RMSE of `from` mapped by `truth_from_world` against `to`.
pub(crate) fn rmse_through(
    truth_from_world: &Pose2,
    from: &[Vector2<f64>],
    to: &[Vector2<f64>],
) -> Option<f64> {
    let mut rmse = Rmse::default();
    for (f, t) in from.iter().zip(to) {
        rmse.add((truth_from_world.transform_point(f) - t).norm());
    }
    rmse.value()
}

/// One map's scores.
#[derive(Debug, Clone, serde::Serialize)]
pub struct MapScores {
    /// Landmarks.
    pub landmarks: usize,
    /// Surveyed landmarks some landmark stands for.
    pub covered: usize,
    /// Surveyed landmarks held by more than one.
    pub duplicated: usize,
    /// Members that are another surveyed landmark than their landmark's label.
    pub wrong_members: usize,
    /// RMSE after one rigid fit onto the survey \[m\].
    pub landmark_rmse_m: Option<f64>,
    /// That RMSE over the batch optimum's.
    pub ratio_to_batch: Option<f64>,
    /// The scale of the best similarity fit onto the survey: the map's size against the
    /// survey's (1.01: a percent too large).
    pub similarity_scale: Option<f64>,
    /// RMSE after that similarity fit \[m\]: the map's shape error, its size error taken out.
    pub landmark_rmse_similarity_m: Option<f64>,
    /// Every landmark: where it is and what it holds.
    pub detail: Vec<LandmarkDetail>,
}

/// One landmark of a scored map.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LandmarkDetail {
    /// Its position mapped by the fit onto the survey (unfitted if there is none) \[m\].
    pub position_m: [f64; 2],
    /// The surveyed landmark it stands for (most of its members'), if any.
    pub label: Option<u32>,
    /// Its distance from that surveyed landmark after the fit \[m\].
    pub error_m: Option<f64>,
    /// Its members: robot, the robot's landmark id, and the surveyed landmark that is.
    pub members: Vec<(String, LandmarkId, Option<u32>)>,
}

/// A landmark to score: its members `(robot id, the robot's landmark id)` and position.
pub(crate) type ScoredLandmark<'a> = (Vec<(&'a str, LandmarkId)>, Vector2<f64>);

/// A scored map: its scores, the rigid fit `truth_from_world` onto the survey, and the
/// labelled landmarks' estimated and surveyed positions the fit was made on.
pub(crate) struct ScoredMap {
    pub(crate) scores: MapScores,
    pub(crate) fit: Option<Pose2>,
    pub(crate) from: Vec<Vector2<f64>>,
    pub(crate) to: Vec<Vector2<f64>>,
}

/// `merged` as [`score_map`] takes it.
pub(crate) fn scored_view(merged: &[MergedLandmark]) -> Vec<ScoredLandmark<'_>> {
    merged
        .iter()
        .map(|(members, mean)| {
            (members.iter().map(|(r, id)| (r.as_str(), *id)).collect(), Vector2::new(mean[0], mean[1]))
        })
        .collect()
}

/// Labels and scores a map given as landmark positions and their members: each landmark is
/// the surveyed one most of its members are ([`label_cluster`]), and the labelled ones are
/// fitted onto the survey ([`fit_onto_survey`]).
pub(crate) fn score_map(
    landmarks: &[ScoredLandmark<'_>],
    robots: &[FleetRobot],
    truth: &[(u32, [f64; 2])],
    batch_rmse_m: Option<f64>,
) -> ScoredMap {
    let truth_of: BTreeMap<u32, Vector2<f64>> =
        truth.iter().map(|&(s, [x, y])| (s, Vector2::new(x, y))).collect();
    let subject_of: BTreeMap<&str, &BTreeMap<LandmarkId, u32>> =
        robots.iter().map(|r| (r.id.as_str(), &r.subject_of_id)).collect();
    let (mut from, mut to) = (Vec::new(), Vec::new());
    let (mut wrong_members, mut per_subject) = (0, BTreeMap::<u32, usize>::new());
    let mut labels = Vec::with_capacity(landmarks.len());
    for (members, mean) in landmarks {
        let label = label_cluster(members, &subject_of);
        labels.push(label.map(|l| l.0));
        let Some((subject, wrong)) = label else { continue };
        wrong_members += wrong;
        *per_subject.entry(subject).or_default() += 1;
        if let Some(t) = truth_of.get(&subject) {
            from.push(*mean);
            to.push(*t);
        }
    }
    let (fit, rmse) = fit_onto_survey(&from, &to);
    let similarity = (from.len() >= 3).then(|| similarity_alignment_2d(&from, &to)).flatten();
    let rmse_similarity = similarity.and_then(|(pose, scale)| {
        let scaled: Vec<Vector2<f64>> = from.iter().map(|p| scale * p).collect();
        rmse_through(&pose, &scaled, &to)
    });
    let truth_from_world = fit.unwrap_or_default();
    let detail = landmarks
        .iter()
        .zip(labels)
        .map(|((members, mean), label)| {
            let position = truth_from_world.transform_point(mean);
            LandmarkDetail {
                position_m: [position.x, position.y],
                label,
                error_m: label.and_then(|l| truth_of.get(&l)).map(|t| (position - t).norm()),
                members: members
                    .iter()
                    .map(|&(robot, id)| {
                        (robot.to_string(), id, subject_of.get(robot).and_then(|m| m.get(&id)).copied())
                    })
                    .collect(),
            }
        })
        .collect();
    let scores = MapScores {
        landmarks: landmarks.len(),
        covered: per_subject.len(),
        duplicated: per_subject.values().filter(|&&n| n > 1).count(),
        wrong_members,
        landmark_rmse_m: rmse,
        ratio_to_batch: rmse.zip(batch_rmse_m).map(|(r, b)| r / b),
        similarity_scale: similarity.map(|(_, scale)| scale),
        landmark_rmse_similarity_m: rmse_similarity,
        detail,
    };
    ScoredMap { scores, fit, from, to }
}

/// The fleet plot of a map: `landmarks` mapped by `truth_from_world` over the survey, and the
/// robots' `tracks`.
pub(crate) fn fleet_plot(
    title: String,
    truth_from_world: &Pose2,
    landmarks: &[Vector2<f64>],
    truth: &[(u32, [f64; 2])],
    tracks: Vec<PlotTrack>,
) -> PlotData {
    PlotData {
        title,
        reference_label: "ground truth (Vicon)".into(),
        estimated_landmarks: landmarks
            .iter()
            .map(|p| {
                let q = truth_from_world.transform_point(p);
                [q.x, q.y]
            })
            .collect(),
        true_landmarks: truth.iter().map(|&(_, p)| p).collect(),
        tracks,
        ..PlotData::default()
    }
}

/// Which surveyed landmark a merged landmark is: the one most of its members are (ties: the
/// smallest subject), with the number of members that are another one.
pub(crate) fn label_cluster(
    members: &[(&str, LandmarkId)],
    subject_of: &BTreeMap<&str, &BTreeMap<LandmarkId, u32>>,
) -> Option<(u32, usize)> {
    let mut votes: BTreeMap<u32, usize> = BTreeMap::new();
    for (robot, id) in members {
        if let Some(&subject) = subject_of.get(robot).and_then(|m| m.get(id)) {
            *votes.entry(subject).or_default() += 1;
        }
    }
    let total: usize = votes.values().sum();
    let (&subject, &count) = votes.iter().max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))?;
    Some((subject, total - count + (members.len() - total)))
}

#[allow(clippy::too_many_arguments)]
fn score(
    robots: &[FleetRobot],
    runs: Vec<RobotRun>,
    server: &mut ServerCore,
    landmarks_true: &[(u32, [f64; 2])],
    settings: &FleetSettings,
    duration_s: f64,
    scans_before_start: u64,
    started: Instant,
) -> anyhow::Result<FleetEvalReport> {
    // The final alignment as `GET /api/v1/alignment` serves it (references by robot id), and
    // the merged map of that alignment.
    let view = server.build_version(duration_s).alignment;
    let merged: Vec<MergedLandmark> = server
        .world_landmarks()
        .into_iter()
        .map(|(members, estimate)| {
            (members.into_iter().map(|(r, key)| (r, key.id)).collect(), estimate.mean_m)
        })
        .collect();
    let ScoredMap { scores, fit: map_fit, from, to } =
        score_map(&scored_view(&merged), robots, landmarks_true, None);
    let landmark_rmse_m = scores.landmark_rmse_m;
    let rmse_through = |truth_from_world: &Pose2| rmse_through(truth_from_world, &from, &to);

    let statuses: Vec<_> = robots.iter().map(|r| view.robots.iter().find(|v| v.id == r.id)).collect();
    // The anchor's true start pose places the world frame without a fit.
    let anchor = statuses.iter().position(|s| s.is_some_and(|s| s.anchor));
    let anchor_start =
        anchor.and_then(|a| robots[a].truth.as_ref()?.interpolate(runs[a].start_s, MAX_GROUND_TRUTH_GAP_S));
    let landmark_rmse_anchor_start_m = anchor_start.as_ref().and_then(rmse_through);

    let truth_from_world = map_fit.unwrap_or_default();
    let mut results = Vec::with_capacity(robots.len());
    let mut tracks = Vec::with_capacity(robots.len());
    for ((robot, run), status) in robots.iter().zip(&runs).zip(&statuses) {
        let aligned = status.is_some_and(|s| s.aligned);
        let world_from_robot = status.map_or_else(Pose2::identity, |s| {
            let p = &s.world_from_robot;
            Pose2::new(p.x_m, p.y_m, p.theta_rad)
        });
        let truth_from_robot = truth_from_world.compose(&world_from_robot);
        let mut ate = Rmse::default();
        let mut track = PlotTrack { label: robot.id.clone(), ..PlotTrack::default() };
        for p in &run.track {
            let estimate = truth_from_robot.compose(&p.pose).translation();
            let truth = robot.truth.as_ref().and_then(|t| t.interpolate(p.t_s, MAX_GROUND_TRUTH_GAP_S));
            if aligned {
                track.estimate.push([estimate.x, estimate.y]);
                if let Some(truth) = truth {
                    ate.add((estimate - truth.translation()).norm());
                }
            }
            if let Some(truth) = truth {
                track.reference.push([truth.x, truth.y]);
            }
        }
        tracks.push(track);
        results.push(RobotResult {
            id: robot.id.clone(),
            anchor: status.is_some_and(|s| s.anchor),
            aligned,
            aligned_after_s: run.watch.aligned_after_s,
            unaligned_again: run.watch.unaligned_again,
            reference: status.and_then(|s| s.reference.clone()),
            aligned_via: server
                .alignment_status(&robot.id)
                .filter(|s| s.aligned && !s.anchor)
                .and_then(|s| s.accepted_kind)
                .map(kind_name),
            world_from_robot: [world_from_robot.x, world_from_robot.y, world_from_robot.theta],
            alignment_attempts: status.map_or(0, |s| s.attempts),
            alignment_refusals: status.map_or(0, |s| s.refusals),
            refusals_by_reason: server
                .alignment_status(&robot.id)
                .map(|s| s.refusals_by_reason)
                .unwrap_or_default(),
            ate_rmse_m: if aligned { ate.value() } else { None },
            ate_samples: if aligned { ate.count() } else { 0 },
            landmarks_local: run.agent.estimator().landmark_count(),
            messages: run.messages,
            bytes_sent: run.bytes,
            max_message_bytes: run.max_message_bytes,
            sightings: run.sightings,
            sighting_messages: run.sighting_messages,
            sighting_bytes: run.sighting_bytes,
        });
    }
    let stats = server.stats();
    let plot = fleet_plot(
        format!(
            "fleet of {}, {}, ids {}: merged landmark RMSE {} m (rigid fit)",
            robots.len(),
            settings.filter.as_str(),
            if settings.known_ids { "shared" } else { "hidden" },
            landmark_rmse_m.map_or("n/a".into(), |v| format!("{v:.3}")),
        ),
        &truth_from_world,
        &from,
        landmarks_true,
        tracks,
    );
    let outcome = FleetOutcome {
        robots: runs
            .iter()
            .zip(&results)
            .map(|(run, result)| RobotOutcome {
                track: run.track.clone(),
                world_from_robot: result.aligned.then(|| {
                    let [x, y, theta] = result.world_from_robot;
                    Pose2::new(x, y, theta)
                }),
            })
            .collect(),
        merged,
    };
    Ok(FleetEvalReport {
        dataset: "synthetic",
        name: String::new(),
        filter: settings.filter.as_str(),
        known_ids: settings.known_ids,
        duration_s,
        all_aligned: results.iter().all(|r| r.aligned),
        robots: results,
        landmarks_fused: scores.landmarks,
        landmarks_true: landmarks_true.len(),
        landmarks_covered: scores.covered,
        wrong_members: scores.wrong_members,
        duplicate_landmarks: scores.duplicated,
        landmark_rmse_m,
        map_fit: map_fit.map(|p| [p.x, p.y, p.theta]),
        landmark_rmse_anchor_start_m,
        batch: None,
        messages: runs.iter().map(|r| r.messages).sum(),
        bytes_sent: runs.iter().map(|r| r.bytes).sum(),
        server_accepted: stats.accepted,
        server_rejected: stats.rejected,
        sightings: settings.sightings.is_some().then(|| server.sighting_stats()),
        scans_before_start,
        wall_s: started.elapsed().as_secs_f64(),
        plot,
        outcome,
    })
}

/// The report's name of a candidate kind.
pub(crate) fn kind_name(kind: CandidateKind) -> &'static str {
    match kind {
        CandidateKind::Landmarks => "landmarks",
        CandidateKind::Grid => "grid",
        CandidateKind::Sighting => "sighting",
    }
}

/// Reads the batch optimum's JSON (`tools/gtsam_mrclam.py --joint --json`) and compares.
pub(crate) fn read_batch(path: &Path, fused_rmse_m: Option<f64>) -> anyhow::Result<BatchComparison> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{} is not JSON", path.display()))?;
    let batch_rmse_m = value
        .get("landmark_rmse_m")
        .and_then(serde_json::Value::as_f64)
        .filter(|v| v.is_finite() && *v > 0.0)
        .with_context(|| format!("{}: no positive landmark_rmse_m", path.display()))?;
    Ok(BatchComparison {
        file: path.display().to_string(),
        landmark_rmse_m: batch_rmse_m,
        ratio: fused_rmse_m.map(|f| f / batch_rmse_m),
    })
}

/// Writes `dir/metrics.json` and `dir/fleet.png`.
fn write_report(dir: &Path, report: &FleetEvalReport) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let metrics = dir.join("metrics.json");
    std::fs::write(&metrics, serde_json::to_string_pretty(report)? + "\n")
        .with_context(|| format!("writing {}", metrics.display()))?;
    plot_trajectory(&dir.join("fleet.png"), &report.plot)
}

pub(crate) fn fmt_opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "n/a".to_string(), |v| format!("{v:.digits$}"))
}

fn print_table(r: &FleetEvalReport) {
    println!(
        "dataset {} ({}), filter {}, ids {}, {:.1} s of data, wall {:.1} s",
        r.name,
        r.dataset,
        r.filter,
        if r.known_ids { "shared (--known-ids)" } else { "hidden (robot-local)" },
        r.duration_s,
        r.wall_s
    );
    println!(
        "robot  anchor  aligned  aligned after [s]  ATE [m]  ref   via        messages  bytes sent  (sightings: msgs, bytes)  landmarks"
    );
    for x in &r.robots {
        println!(
            "{:<6} {:<7} {:<8} {:>17}  {:>7}  {:<5} {:<10} {:>8}  {:>10}  {:>10} {:>13}  {:>9}",
            x.id,
            if x.anchor { "yes" } else { "" },
            if x.aligned { "yes" } else { "NO" },
            fmt_opt(x.aligned_after_s, 1),
            fmt_opt(x.ate_rmse_m, 3),
            x.reference.as_deref().unwrap_or("-"),
            x.aligned_via.unwrap_or("-"),
            x.messages,
            x.bytes_sent,
            x.sighting_messages,
            x.sighting_bytes,
            x.landmarks_local
        );
    }
    if let Some(s) = &r.sightings {
        println!(
            "sightings: {} stored, {} repeats/duplicates, {} mutual pairs, {} candidates",
            s.stored, s.duplicates, s.mutual_pairs, s.candidates
        );
    }
    for x in r.robots.iter().filter(|x| x.alignment_refusals > 0) {
        let c = &x.refusals_by_reason;
        println!(
            "{}: {} of {} alignments refused: {} ambiguous, {} not significant, {} too few inliers, {} no hypothesis",
            x.id,
            x.alignment_refusals,
            x.alignment_attempts,
            c.ambiguous,
            c.not_significant,
            c.too_few_inliers,
            c.no_hypothesis
        );
    }
    println!(
        "merged map: {} landmarks ({} of {} surveyed covered, {} duplicated, {} wrong members)",
        r.landmarks_fused, r.landmarks_covered, r.landmarks_true, r.duplicate_landmarks, r.wrong_members
    );
    println!(
        "landmark RMSE {} m (rigid fit), {} m (anchor's true start, no fit)",
        fmt_opt(r.landmark_rmse_m, 4),
        fmt_opt(r.landmark_rmse_anchor_start_m, 4)
    );
    if let Some(b) = &r.batch {
        println!("batch optimum {:.4} m ({}): ratio {}", b.landmark_rmse_m, b.file, fmt_opt(b.ratio, 3));
    }
    println!(
        "all aligned: {}; {} messages, {} bytes; server accepted {}, rejected {}",
        if r.all_aligned { "yes" } else { "NO" },
        r.messages,
        r.bytes_sent,
        r.server_accepted,
        r.server_rejected
    );
}
