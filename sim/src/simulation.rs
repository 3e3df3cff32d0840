//! The simulation loop: all robots advance by `dt_s` per [`Simulation::step`].
//!
//! Step `k` (1-based) covers `t ∈ ((k-1)·dt, k·dt]`: each robot's controller picks the true
//! control from its true pose at the start of the step, the true pose is integrated exactly to
//! the end of the step, and on sensor steps the robot scans from that end pose. So an
//! estimator consumes a [`RobotStep`] as `predict(measured_control, dt_s)` followed by
//! `update(observations)`.
//!
//! On lidar steps (scenarios with a `[lidar]` section) the robot also scans its lidar from
//! the same end pose: [`RobotStep::lidar`] holds the scan, [`RobotStep::lidar_truth`] the
//! true sensor pose and noise-free ranges.
//!
//! Randomness: the world comes from stream `World` (or `world.seed`), and robot `i` owns three
//! streams, odometry, landmark sensor and lidar, derived from the seed and `i` alone, so
//! adding a robot at the end of the list, changing the sensor period, or adding, changing or
//! removing the lidar leaves the other noise untouched.

use crate::error::ScenarioError;
use crate::lidar::{Lidar, LidarScan, LidarTruth};
use crate::rng::{Stream, stream_rng};
use crate::robot::{MotionConfig, OdometryNoise, PathFollower, integrate_velocity};
use crate::scenario::Scenario;
use crate::sensor::{DetectionTruth, LandmarkSensor};
use crate::world::World;
use fleetmap_slam::{Observation, Pose2, VelocityControl};
use rand_chacha::ChaCha8Rng;

/// Everything that happened to one robot in one step.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotStep {
    /// Position of the robot in the scenario's robot list.
    pub robot_index: usize,
    /// True pose at the end of the step, `world_from_robot`.
    pub true_pose: Pose2,
    /// Control actually applied during the step.
    pub true_control: VelocityControl,
    /// Control reported by odometry (true control plus noise).
    pub measured_control: VelocityControl,
    /// Duration of the step \[s\].
    pub dt_s: f64,
    /// Detections taken at the end of the step (empty on non-sensor steps).
    pub observations: Vec<Observation>,
    /// What produced each observation (same length and order).
    pub truth: Vec<DetectionTruth>,
    /// True when the sensor scanned this step (possibly seeing nothing).
    pub scanned: bool,
    /// Index of the waypoint the robot was heading for during the step.
    pub target_waypoint: usize,
    /// Laps of the waypoint loop completed so far.
    pub laps_completed: u32,
    /// The lidar scan taken at the end of the step: `Some` on lidar steps when the scenario
    /// has a `[lidar]` section, `None` otherwise.
    pub lidar: Option<LidarScan>,
    /// The truth of `lidar` (true sensor pose, noise-free ranges): `Some` exactly when
    /// `lidar` is.
    pub lidar_truth: Option<LidarTruth>,
}

/// All robots' data for one step.
#[derive(Debug, Clone, PartialEq)]
pub struct SimStep {
    /// Step number, from 1.
    pub step: u64,
    /// Time at the end of the step \[s\] (`step · dt_s`).
    pub t_s: f64,
    /// One entry per robot, in robot order.
    pub robots: Vec<RobotStep>,
}

/// Ground truth and private state of one simulated robot.
#[derive(Debug, Clone)]
struct SimRobot {
    name: String,
    start_pose: Pose2,
    true_pose: Pose2,
    follower: PathFollower,
    odometry_rng: ChaCha8Rng,
    sensor_rng: ChaCha8Rng,
    lidar_rng: ChaCha8Rng,
}

/// A running simulation of one scenario with one seed.
#[derive(Debug, Clone)]
pub struct Simulation {
    name: String,
    seed: u64,
    dt_s: f64,
    total_steps: u64,
    steps_done: u64,
    world: World,
    sensor: LandmarkSensor,
    lidar: Option<Lidar>,
    odometry: OdometryNoise,
    motion: MotionConfig,
    robots: Vec<SimRobot>,
}

impl Simulation {
    /// Validates `scenario`, builds its world and fleet, and positions every robot at its start
    /// pose. `seed` replaces the scenario's own `seed` (pass `scenario.seed` to keep it).
    pub fn new(scenario: &Scenario, seed: u64) -> Result<Simulation, ScenarioError> {
        scenario.validate()?;
        let world = World::from_spec(&scenario.world, scenario.world.seed.unwrap_or(seed))?;
        let sensor = LandmarkSensor::new(&scenario.sensor)?;
        let lidar = scenario.lidar.as_ref().map(Lidar::new).transpose()?;
        let robots = scenario
            .resolve_robots(&world.bounds())?
            .into_iter()
            .enumerate()
            .map(|(i, r)| SimRobot {
                name: r.name,
                start_pose: r.start,
                true_pose: r.start,
                follower: PathFollower::new(r.waypoints, scenario.motion),
                odometry_rng: stream_rng(seed, Stream::Odometry, i as u64),
                sensor_rng: stream_rng(seed, Stream::Sensor, i as u64),
                lidar_rng: stream_rng(seed, Stream::Lidar, i as u64),
            })
            .collect();
        Ok(Simulation {
            name: scenario.name.clone(),
            seed,
            dt_s: scenario.dt_s,
            total_steps: scenario.step_count(),
            steps_done: 0,
            world,
            sensor,
            lidar,
            odometry: scenario.odometry,
            motion: scenario.motion,
            robots,
        })
    }

    /// Advances every robot by one step, or returns `None` once the duration is used up.
    pub fn step(&mut self) -> Option<SimStep> {
        if self.steps_done >= self.total_steps {
            return None;
        }
        self.steps_done += 1;
        let step = self.steps_done;
        let scans = self.sensor.fires_at_step(step);
        let t_s = step as f64 * self.dt_s;
        let lidar = self.lidar.as_ref().filter(|l| l.fires_at_step(step));
        let (dt_s, world, sensor, odometry) = (self.dt_s, &self.world, &self.sensor, &self.odometry);
        let robots = self
            .robots
            .iter_mut()
            .enumerate()
            .map(|(robot_index, r)| {
                let true_control = r.follower.control(&r.true_pose);
                let target_waypoint = r.follower.target_waypoint();
                let measured_control = odometry.sample(&true_control, &mut r.odometry_rng);
                r.true_pose = integrate_velocity(&r.true_pose, &true_control, dt_s);
                let scan = if scans {
                    sensor.scan(&r.true_pose, world, &mut r.sensor_rng)
                } else {
                    Default::default()
                };
                let (lidar, lidar_truth) = match lidar {
                    Some(l) => {
                        let (scan, truth) = l.scan(&r.true_pose, world, t_s, &mut r.lidar_rng);
                        (Some(scan), Some(truth))
                    }
                    None => (None, None),
                };
                RobotStep {
                    robot_index,
                    true_pose: r.true_pose,
                    true_control,
                    measured_control,
                    dt_s,
                    observations: scan.observations,
                    truth: scan.truth,
                    scanned: scans,
                    target_waypoint,
                    laps_completed: r.follower.laps_completed(),
                    lidar,
                    lidar_truth,
                }
            })
            .collect();
        Some(SimStep { step, t_s, robots })
    }

    /// Scenario name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The seed in force.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Step length \[s\].
    pub fn dt_s(&self) -> f64 {
        self.dt_s
    }

    /// Number of steps the simulation runs in total.
    pub fn total_steps(&self) -> u64 {
        self.total_steps
    }

    /// Steps taken so far.
    pub fn steps_done(&self) -> u64 {
        self.steps_done
    }

    /// Simulated time so far \[s\].
    pub fn t_s(&self) -> f64 {
        self.steps_done as f64 * self.dt_s
    }

    /// The ground-truth world.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The landmark sensor every robot carries.
    pub fn sensor(&self) -> &LandmarkSensor {
        &self.sensor
    }

    /// The lidar every robot carries, if the scenario has one.
    pub fn lidar(&self) -> Option<&Lidar> {
        self.lidar.as_ref()
    }

    /// The odometry noise model.
    pub fn odometry_noise(&self) -> &OdometryNoise {
        &self.odometry
    }

    /// Speed limits and controller gains.
    pub fn motion(&self) -> &MotionConfig {
        &self.motion
    }

    /// Number of robots.
    pub fn robot_count(&self) -> usize {
        self.robots.len()
    }

    /// Names of all robots, in robot order.
    pub fn robot_names(&self) -> Vec<&str> {
        self.robots.iter().map(|r| r.name.as_str()).collect()
    }

    /// Name of robot `index`.
    pub fn robot_name(&self, index: usize) -> Option<&str> {
        self.robots.get(index).map(|r| r.name.as_str())
    }

    /// True pose of robot `index` at t = 0 (known to the robot for now).
    pub fn robot_start_pose(&self, index: usize) -> Option<Pose2> {
        self.robots.get(index).map(|r| r.start_pose)
    }

    /// Current true pose of robot `index`.
    pub fn robot_true_pose(&self, index: usize) -> Option<Pose2> {
        self.robots.get(index).map(|r| r.true_pose)
    }

    /// The waypoint loop of robot `index`.
    pub fn robot_waypoints(&self, index: usize) -> Option<&[[f64; 2]]> {
        self.robots.get(index).map(|r| r.follower.waypoints())
    }
}

impl Iterator for Simulation {
    type Item = SimStep;

    fn next(&mut self) -> Option<SimStep> {
        self.step()
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.total_steps - self.steps_done;
        let left = usize::try_from(left).unwrap_or(usize::MAX);
        (left, usize::try_from(self.total_steps - self.steps_done).ok())
    }
}
