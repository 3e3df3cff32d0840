//! Scenario files: the TOML schema, parsing and validation.
//!
//! A scenario names a world, a fleet and a sensor; see `sim/scenarios/*.toml` for complete
//! examples. Top level:
//!
//! | field        | meaning                                                    | default |
//! |--------------|------------------------------------------------------------|---------|
//! | `name`       | scenario name                                              | —       |
//! | `seed`       | default seed (overridden by [`crate::Simulation::new`])    | 0       |
//! | `dt_s`       | simulation step \[s\]                                        | 0.1     |
//! | `duration_s` | simulated time \[s\]                                         | —       |
//! | `[world]`    | [`WorldSpec`]: `area`, `landmarks` or `generator`, `walls` | —       |
//! | `[robots]`   | [`RobotsSpec`]: `count` + `path`, or `[[robots.list]]`     | —       |
//! | `[sensor]`   | [`SensorConfig`]: the landmark sensor                      | —       |
//! | `[lidar]`    | [`LidarConfig`]: a 2D lidar on every robot (optional)      | none    |
//! | `[motion]`   | [`MotionConfig`]: speed limits and controller gains        | yes     |
//! | `[odometry]` | [`OdometryNoise`]: Thrun `alpha` and floors                | yes     |
//!
//! Unknown fields are errors, so typos do not silently fall back to defaults.

use crate::error::{ScenarioError, check_point, check_positive, invalid};
use crate::lidar::LidarConfig;
use crate::robot::{MotionConfig, OdometryNoise, PathSpec, StartPose, validate_waypoints};
use crate::sensor::SensorConfig;
use crate::world::{Rect, WorldSpec};
use serde::{Deserialize, Serialize};

/// Most robots in one scenario.
pub const MAX_ROBOTS: usize = 1000;

fn default_dt_s() -> f64 {
    0.1
}

/// A complete simulation description (the root of a scenario file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Scenario name (for reports).
    pub name: String,
    /// Seed used when the caller has none of its own (default 0).
    #[serde(default)]
    pub seed: u64,
    /// Simulation step \[s\] (default 0.1).
    #[serde(default = "default_dt_s")]
    pub dt_s: f64,
    /// Simulated time \[s\]; the simulation runs `round(duration_s / dt_s)` steps.
    pub duration_s: f64,
    /// The world.
    pub world: WorldSpec,
    /// The fleet.
    pub robots: RobotsSpec,
    /// The landmark sensor every robot carries.
    pub sensor: SensorConfig,
    /// The lidar every robot carries, if any (default none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lidar: Option<LidarConfig>,
    /// Speed limits and controller gains.
    #[serde(default)]
    pub motion: MotionConfig,
    /// Odometry noise.
    #[serde(default)]
    pub odometry: OdometryNoise,
}

/// The `[robots]` table: either `count` robots that share one generated `path` spec, or an
/// explicit `[[robots.list]]`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotsSpec {
    /// Number of generated robots, named `r1`, `r2`, ... (needs `path`).
    #[serde(default)]
    pub count: Option<usize>,
    /// Path generator for the generated robots; robot `i` gets loop `i` of `count`.
    #[serde(default)]
    pub path: Option<PathSpec>,
    /// Explicit robots (exclusive with `count` / `path`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub list: Vec<RobotSpec>,
}

/// One explicit robot (`[[robots.list]]`).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSpec {
    /// Name (default `r<position in the list, from 1>`).
    #[serde(default)]
    pub name: Option<String>,
    /// Explicit closed loop `[[x, y], ...]` \[m\] (exclusive with `path`).
    #[serde(default)]
    pub waypoints: Option<Vec<[f64; 2]>>,
    /// Generated loop (exclusive with `waypoints`), laid out as robot `i` of the list length.
    #[serde(default)]
    pub path: Option<PathSpec>,
    /// True pose at t = 0 (default: on the first waypoint, facing the second).
    #[serde(default)]
    pub start: Option<StartPose>,
}

/// One robot, resolved: name, loop and start pose.
#[derive(Debug, Clone, PartialEq)]
pub struct ResolvedRobot {
    /// Name.
    pub name: String,
    /// Closed waypoint loop \[m\].
    pub waypoints: Vec<[f64; 2]>,
    /// True pose at t = 0, `world_from_robot`.
    pub start: fleetmap_slam::Pose2,
}

impl Scenario {
    /// Parses a scenario from TOML text and validates it. Parse errors carry toml's message
    /// with line and column.
    pub fn from_toml_str(text: &str) -> Result<Scenario, ScenarioError> {
        let scenario: Scenario = toml::from_str(text)?;
        scenario.validate()?;
        Ok(scenario)
    }

    /// Serializes the scenario back to TOML (fails only for seeds above `i64::MAX`, which
    /// TOML integers cannot hold).
    pub fn to_toml_string(&self) -> Result<String, toml::ser::Error> {
        toml::to_string(self)
    }

    /// Number of simulation steps: `duration_s / dt_s`, rounded to the nearest integer.
    pub fn step_count(&self) -> u64 {
        // `as` saturates, so absurd ratios cannot overflow.
        (self.duration_s / self.dt_s).round() as u64
    }

    /// Rejects unusable values (degenerate time, empty world or fleet, negative noise, ...)
    /// with the dotted path of the first offending field. Does not generate the world.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        if self.name.trim().is_empty() {
            return Err(invalid("name", "must not be empty"));
        }
        check_positive("dt_s", self.dt_s)?;
        check_positive("duration_s", self.duration_s)?;
        if self.step_count() == 0 {
            return Err(invalid(
                "duration_s",
                format!("{} s is shorter than one step of dt_s = {} s", self.duration_s, self.dt_s),
            ));
        }
        self.world.validate()?;
        self.robots.validate()?;
        self.sensor.validate()?;
        if let Some(lidar) = &self.lidar {
            lidar.validate()?;
        }
        self.motion.validate()?;
        self.odometry.validate()
    }

    /// Names, loops and start poses of all robots, laid out in `bounds` (the world's).
    pub fn resolve_robots(&self, bounds: &Rect) -> Result<Vec<ResolvedRobot>, ScenarioError> {
        self.robots.validate()?;
        let robots = &self.robots;
        if let (Some(count), Some(path)) = (robots.count, &robots.path) {
            return (0..count)
                .map(|i| {
                    let waypoints = path.waypoints(bounds, i, count, "robots.path")?;
                    let start = StartPose::at_loop_start(&waypoints);
                    Ok(ResolvedRobot { name: format!("r{}", i + 1), waypoints, start })
                })
                .collect();
        }
        let count = robots.list.len();
        robots
            .list
            .iter()
            .enumerate()
            .map(|(i, spec)| {
                let field = format!("robots.list[{i}]");
                let waypoints = match (&spec.waypoints, &spec.path) {
                    (Some(w), _) => w.clone(),
                    (None, Some(p)) => p.waypoints(bounds, i, count, &format!("{field}.path"))?,
                    (None, None) => return Err(invalid(&field, "needs `waypoints` or a `path`")),
                };
                let start =
                    spec.start.map(|s| s.to_pose()).unwrap_or_else(|| StartPose::at_loop_start(&waypoints));
                let name = spec.name.clone().unwrap_or_else(|| format!("r{}", i + 1));
                Ok(ResolvedRobot { name, waypoints, start })
            })
            .collect()
    }
}

impl RobotsSpec {
    /// Checks the fleet is non-empty and every robot has exactly one loop source.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        let generated = self.count.is_some() || self.path.is_some();
        if generated && !self.list.is_empty() {
            return Err(invalid("robots", "give either `count` + `path` or `list`, not both"));
        }
        if generated {
            let count = self.count.ok_or_else(|| invalid("robots.count", "`path` needs a `count`"))?;
            let path = self.path.as_ref().ok_or_else(|| {
                invalid("robots.path", "generated robots need a `path` (or use `[[robots.list]]`)")
            })?;
            check_robot_count("robots.count", count)?;
            return path.validate("robots.path");
        }
        if self.list.is_empty() {
            return Err(invalid("robots", "the scenario has no robots: give `count` + `path` or `list`"));
        }
        check_robot_count("robots.list", self.list.len())?;
        let mut names = std::collections::HashMap::new();
        for (i, spec) in self.list.iter().enumerate() {
            let field = format!("robots.list[{i}]");
            let name = spec.name.clone().unwrap_or_else(|| format!("r{}", i + 1));
            if name.trim().is_empty() {
                return Err(invalid(format!("{field}.name"), "must not be empty"));
            }
            if let Some(first) = names.insert(name.clone(), i) {
                return Err(invalid(
                    format!("{field}.name"),
                    format!("`{name}` is already the name of robots.list[{first}]"),
                ));
            }
            match (&spec.waypoints, &spec.path) {
                (Some(_), Some(_)) => {
                    return Err(invalid(&field, "give either `waypoints` or `path`, not both"));
                }
                (None, None) => return Err(invalid(&field, "needs `waypoints` or a `path`")),
                (Some(w), None) => validate_waypoints(&format!("{field}.waypoints"), w)?,
                (None, Some(p)) => p.validate(&format!("{field}.path"))?,
            }
            if let Some(start) = &spec.start {
                check_point(&format!("{field}.start"), [start.x_m, start.y_m])?;
                crate::error::check_magnitude(&format!("{field}.start.theta_deg"), start.theta_deg, 1e9)?;
            }
        }
        Ok(())
    }
}

fn check_robot_count(field: &str, count: usize) -> Result<(), ScenarioError> {
    if count == 0 {
        Err(invalid(field, "the scenario has no robots: need at least 1"))
    } else if count > MAX_ROBOTS {
        Err(invalid(field, format!("{count} robots exceed the maximum of {MAX_ROBOTS}")))
    } else {
        Ok(())
    }
}
