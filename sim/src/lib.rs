//! A pure, seeded multi-robot simulator with ground truth, for fleetmap.
//!
//! Differential-drive robots follow closed waypoint loops through a world of point landmarks
//! and walls, report noisy odometry after Thrun's velocity motion model, detect landmarks
//! with a range-bearing sensor (noise, misses, clutter, known or anonymous ids), and, when
//! the scenario has a `[lidar]`, scan the walls with a 2D lidar (range noise, dropouts).
//! Every detection and scan comes with its truth, so tests can score estimates and data
//! association.
//!
//! The crate is pure: no I/O, no clock, no global RNG. All randomness is ChaCha8, seeded from
//! the scenario seed, with one independent stream per purpose and per robot; the same scenario
//! and seed give the same numbers, bit for bit, on every run.
//!
//! ```
//! use fleetmap_sim::{Simulation, scenarios};
//!
//! let scenario = scenarios::load("single_20").unwrap();
//! let mut sim = Simulation::new(&scenario, 7).unwrap();
//! assert_eq!(sim.robot_names(), ["r1"]);
//! let start = sim.robot_start_pose(0).unwrap();
//! while let Some(step) = sim.step() {
//!     for robot in &step.robots {
//!         // estimator.predict(&robot.measured_control, robot.dt_s)?;
//!         // estimator.update(&robot.observations)?;
//!         assert_eq!(robot.observations.len(), robot.truth.len());
//!     }
//!     if step.t_s >= 5.0 {
//!         break;
//!     }
//! }
//! assert_ne!(sim.robot_true_pose(0).unwrap(), start);
//! ```
//!
//! Modules: [`world`] (landmarks, walls, generators), [`robot`] (motion, odometry noise,
//! paths, controller), [`sensor`] (landmark sensor), [`lidar`] (2D lidar), [`raycast`] (ray
//! casting against walls), [`scenario`] (TOML schema), [`simulation`] (the loop),
//! [`scenarios`] (shipped files).

pub mod error;
pub mod lidar;
pub mod raycast;
mod rng;
pub mod robot;
pub mod scenario;
pub mod scenarios;
pub mod sensor;
pub mod simulation;
pub mod world;

pub use error::ScenarioError;
pub use lidar::{Lidar, LidarConfig, LidarScan, LidarTruth, MountPose};
pub use raycast::RayHit;
pub use robot::{MotionConfig, OdometryNoise, PathFollower, PathSpec, StartPose, integrate_velocity};
pub use scenario::{ResolvedRobot, RobotSpec, RobotsSpec, Scenario};
pub use sensor::{DetectionTruth, IdMode, LandmarkSensor, Scan, SensorConfig};
pub use simulation::{RobotStep, SimStep, Simulation};
pub use world::{Landmark, Rect, Wall, World, WorldGenerator, WorldSpec};
