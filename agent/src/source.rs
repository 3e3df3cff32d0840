//! Robot data sources: where an agent's controls and observations come from.
//!
//! Two sources so far: the simulator ([`SimRobotSource`]: one robot of a scenario, with its
//! ground truth) and a CARMEN laser log replayed as one lidar robot ([`CarmenSource`]). Live
//! sensors come later behind the same shape.
//!
//! Besides the controls and landmark detections, a sample carries the step's lidar scan (if
//! the scenario has a lidar and it fired) and the odometry increment of the step for the grid
//! filter: the measured control held for `dt_s`, integrated exactly along its arc
//! ([`VelocityMotionModel::predict`] from the identity).

use crate::datasets::carmen::{CarmenLog, OdometryNoise, noisy_odometry};
use anyhow::Context;
use fleetmap_sim::{DetectionTruth, LidarScan, Scenario, Simulation};
use fleetmap_slam::grid::Scan;
use fleetmap_slam::{
    Observation, OdometryControl, OdometryMotionModel, Pose2, VelocityControl, VelocityMotionModel,
};
use std::path::Path;

/// Loads a scenario from a TOML file, or a shipped scenario by name (`fleet_4_200`).
///
/// A path that exists is always read as a file; otherwise the argument is looked up among the
/// shipped scenarios, and the error lists both interpretations.
pub fn load_scenario(path_or_name: &str) -> anyhow::Result<Scenario> {
    let path = Path::new(path_or_name);
    if path.exists() {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading scenario file {}", path.display()))?;
        return Scenario::from_toml_str(&text)
            .with_context(|| format!("in scenario file {}", path.display()));
    }
    if fleetmap_sim::scenarios::builtin(path_or_name).is_some() {
        return Ok(fleetmap_sim::scenarios::load(path_or_name)?);
    }
    anyhow::bail!(
        "scenario {path_or_name:?} is neither a file nor a shipped scenario (shipped: {})",
        fleetmap_sim::scenarios::names().collect::<Vec<_>>().join(", ")
    )
}

/// One step of one robot's data.
#[derive(Debug, Clone)]
pub struct RobotSample {
    /// Time at the end of the step \[s\].
    pub t_s: f64,
    /// Step duration \[s\].
    pub dt_s: f64,
    /// Measured (noisy) control held during the step.
    pub control: VelocityControl,
    /// Detections at the end of the step.
    pub observations: Vec<Observation>,
    /// What produced each detection (simulator truth).
    pub truth: Vec<DetectionTruth>,
    /// True pose at the end of the step, `world_from_robot`.
    pub true_pose: Pose2,
    /// Odometry increment of the step, `previous_from_current` (from the measured control).
    pub odometry_delta: Pose2,
    /// The lidar scan at the end of the step, if the lidar fired, as the grid filter takes it.
    pub lidar: Option<Scan>,
}

/// A simulated lidar scan as the grid filter's [`Scan`]: the simulator marks "no return" as
/// `+∞`, which the grid reads as no return since it is `≥ range_max_m`; `range_max_m` is the
/// lidar's range plus `range_margin_m` (noisy returns of walls near the maximum range may
/// exceed it by a few σ and are still hits).
pub fn grid_scan(scan: &LidarScan, range_margin_m: f64) -> Scan {
    Scan {
        angle_min_rad: scan.angle_min_rad,
        angle_increment_rad: scan.angle_increment_rad,
        range_min_m: 0.0,
        range_max_m: f64::from(scan.max_range_m) + range_margin_m.max(0.0),
        ranges_m: scan.ranges_m.clone(),
    }
}

/// One robot of a simulated scenario.
pub struct SimRobotSource {
    sim: Simulation,
    robot_index: usize,
}

impl SimRobotSource {
    /// The robot named `robot_id` (`r1`, `r2`, ...) of `scenario`, simulated with `seed`.
    pub fn new(scenario: &Scenario, seed: u64, robot_id: &str) -> anyhow::Result<Self> {
        let sim = Simulation::new(scenario, seed)?;
        let robot_index = sim.robot_names().iter().position(|n| *n == robot_id).with_context(|| {
            format!("scenario {:?} has no robot {robot_id:?} (it has {:?})", sim.name(), sim.robot_names())
        })?;
        Ok(Self { sim, robot_index })
    }

    /// The underlying simulation (world truth, noise settings).
    pub fn simulation(&self) -> &Simulation {
        &self.sim
    }

    /// This robot's index in the scenario.
    pub fn robot_index(&self) -> usize {
        self.robot_index
    }

    /// The lidar's mount, `robot_from_sensor`, if the scenario has a lidar.
    pub fn robot_from_sensor(&self) -> Option<Pose2> {
        self.sim.lidar().map(|l| l.robot_from_sensor())
    }

    /// Scan range margin for [`grid_scan`]: 5 σ of the lidar's range noise \[m\].
    pub fn lidar_range_margin_m(&self) -> f64 {
        self.sim.lidar().map_or(0.0, |l| 5.0 * l.config().range_std_m)
    }

    /// Total steps the scenario runs.
    pub fn total_steps(&self) -> u64 {
        self.sim.total_steps()
    }

    /// The next step, or `None` when the scenario's duration is over.
    pub fn next_sample(&mut self) -> Option<RobotSample> {
        let step = self.sim.step()?;
        let t_s = step.t_s;
        let robot = step.robots.into_iter().nth(self.robot_index)?;
        Some(RobotSample {
            t_s,
            dt_s: robot.dt_s,
            control: robot.measured_control,
            observations: robot.observations,
            truth: robot.truth,
            true_pose: robot.true_pose,
            odometry_delta: VelocityMotionModel::default().predict(
                &Pose2::identity(),
                &robot.measured_control,
                robot.dt_s,
            ),
            lidar: robot.lidar.map(|scan| grid_scan(&scan, self.lidar_range_margin_m())),
        })
    }
}

/// One robot replaying a CARMEN laser log (`fleetmap-agent run --carmen`): every scan of its
/// piece of the log is a step, at the log's time since the piece's first scan
/// ([`crate::eval_carmen::scan_times`]), with the seeded noisy odometry between consecutive
/// corrected poses that `fleetmap-agent eval --dataset carmen` feeds its filter
/// ([`noisy_odometry`]); the corrected pose (in the log's frame) is the step's `true_pose`.
/// The robot starts at its piece's first corrected pose, or, in its own frame
/// ([`CarmenSource::restrict`]), at the identity: then nothing of the log's frame reaches it.
pub struct CarmenSource {
    log: CarmenLog,
    times_s: Vec<f64>,
    increments: Vec<OdometryControl>,
    piece: std::ops::Range<usize>,
    own_frame: bool,
    next: usize,
}

impl CarmenSource {
    /// The whole log at `path` with odometry noise `noise` drawn from `seed`. Errors name the
    /// file (and the line, for a malformed one).
    pub fn load(path: &Path, noise: &OdometryNoise, seed: u64) -> anyhow::Result<Self> {
        let log =
            CarmenLog::load(path).with_context(|| format!("loading the CARMEN log {}", path.display()))?;
        if log.scans.is_empty() {
            anyhow::bail!("{}: no laser scans", path.display());
        }
        let increments = noisy_odometry(&log.scans, noise, seed)?;
        let times_s = crate::eval_carmen::scan_times(&log);
        let piece = 0..log.scans.len();
        Ok(Self { log, times_s, increments, piece, own_frame: false, next: 0 })
    }

    /// Replays only the scans `piece` (indices into the log's scans), starting at the
    /// identity if `own_frame`. Must be called before the first sample.
    pub fn restrict(&mut self, piece: std::ops::Range<usize>, own_frame: bool) -> anyhow::Result<()> {
        if piece.is_empty() || piece.end > self.log.scans.len() {
            anyhow::bail!("scans {piece:?} are not a piece of a log of {} scans", self.log.scans.len());
        }
        self.next = piece.start;
        self.piece = piece;
        self.own_frame = own_frame;
        Ok(())
    }

    /// Scans in the whole log.
    pub fn scans(&self) -> usize {
        self.log.scans.len()
    }

    /// Where the robot starts in its own frame.
    pub fn start_pose(&self) -> Pose2 {
        if self.own_frame { Pose2::identity() } else { self.log.scans[self.piece.start].world_from_laser }
    }

    /// The time of the piece's last scan \[s\].
    pub fn end_t_s(&self) -> f64 {
        self.t_s(self.piece.end - 1)
    }

    fn t_s(&self, index: usize) -> f64 {
        self.times_s[index] - self.times_s[self.piece.start]
    }

    /// The next scan as a step, or `None` after the piece's last one.
    pub fn next_sample(&mut self) -> Option<RobotSample> {
        let index = self.next;
        if !self.piece.contains(&index) {
            return None;
        }
        let scan = &self.log.scans[index];
        self.next += 1;
        let t_s = self.t_s(index);
        let (dt_s, odometry_delta) = if index == self.piece.start {
            (0.0, Pose2::identity())
        } else {
            // `predict` does not use the model's noise parameters.
            let delta =
                OdometryMotionModel::default().predict(&Pose2::identity(), &self.increments[index - 1]);
            (t_s - self.t_s(index - 1), delta)
        };
        Some(RobotSample {
            t_s,
            dt_s,
            control: VelocityControl::default(),
            observations: Vec::new(),
            truth: Vec::new(),
            true_pose: scan.world_from_laser,
            odometry_delta,
            lidar: Some(crate::eval_carmen::carmen_scan(scan)),
        })
    }
}
