//! Robot data sources: where an agent's controls and observations come from.
//!
//! For now the only source is the simulator ([`SimRobotSource`]): one robot of a scenario,
//! with its ground truth. Dataset replay and live sensors come later behind the same shape.

use anyhow::Context;
use fleetmap_sim::{DetectionTruth, Scenario, Simulation};
use fleetmap_slam::{Observation, Pose2, VelocityControl};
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
    /// Time at the end of the step [s].
    pub t_s: f64,
    /// Step duration [s].
    pub dt_s: f64,
    /// Measured (noisy) control held during the step.
    pub control: VelocityControl,
    /// Detections at the end of the step.
    pub observations: Vec<Observation>,
    /// What produced each detection (simulator truth).
    pub truth: Vec<DetectionTruth>,
    /// True pose at the end of the step, `world_from_robot`.
    pub true_pose: Pose2,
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
        })
    }
}
