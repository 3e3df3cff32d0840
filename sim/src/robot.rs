//! Differential-drive robots: exact velocity-model integration, odometry noise after Thrun et
//! al., closed waypoint loops (explicit or generated) and a carrot-following controller.
//!
//! Each step the [`PathFollower`] turns the *true* pose into a true control `(v, ω)`; the true
//! pose advances exactly by [`integrate_velocity`]; the robot is told a noisy copy of the
//! control drawn by [`OdometryNoise::sample`].

use crate::error::{ScenarioError, check_non_negative, check_point, check_positive, invalid};
use crate::rng::normal;
use crate::world::Rect;
use fleetmap_slam::{Pose2, VelocityControl, wrap_angle};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Largest number of waypoints in one loop (explicit or generated).
pub const MAX_WAYPOINTS: usize = 100_000;
/// Exact velocity motion model (Thrun et al. eq. 5.9): the pose after holding `control` for
/// `dt_s` seconds from `world_from_robot`,
/// `x' = x − v/ω·sin θ + v/ω·sin(θ + ωΔt)`, `y' = y + v/ω·cos θ − v/ω·cos(θ + ωΔt)`,
/// `θ' = θ + ωΔt`, and the straight line `vΔt` along `θ` when `ω = 0`.
///
/// Evaluated in the algebraically identical chord form (with `φ = ωΔt/2`: a chord of length
/// `vΔt·sin φ / φ` along `θ + φ`), which has no `v/ω` cancellation for small `ω` and passes
/// continuously into the straight line.
pub fn integrate_velocity(world_from_robot: &Pose2, control: &VelocityControl, dt_s: f64) -> Pose2 {
    let Pose2 { x, y, theta } = *world_from_robot;
    let half_turn_rad = 0.5 * control.omega_radps * dt_s;
    let chord_m = control.v_mps * dt_s * sinc(half_turn_rad);
    let (s, c) = (theta + half_turn_rad).sin_cos();
    Pose2::new(x + chord_m * c, y + chord_m * s, theta + 2.0 * half_turn_rad)
}

/// `sin(φ)/φ`, with its Taylor series near 0 (error below 1e-18 there).
fn sinc(phi: f64) -> f64 {
    if phi.abs() < 1e-4 { 1.0 - phi * phi / 6.0 } else { phi.sin() / phi }
}

fn default_max_speed_mps() -> f64 {
    1.0
}
fn default_max_turn_rate_degps() -> f64 {
    60.0
}
fn default_heading_gain_per_s() -> f64 {
    2.0
}
fn default_lookahead_m() -> f64 {
    1.0
}
fn default_waypoint_tolerance_m() -> f64 {
    0.25
}

/// Speed limits and controller gains (`[motion]`; every field has a default).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionConfig {
    /// Largest forward speed [m/s] (default 1.0).
    #[serde(default = "default_max_speed_mps")]
    pub max_speed_mps: f64,
    /// Largest turn rate [deg/s] (default 60).
    #[serde(default = "default_max_turn_rate_degps")]
    pub max_turn_rate_degps: f64,
    /// Proportional gain from heading error to turn rate [1/s] (default 2).
    #[serde(default = "default_heading_gain_per_s")]
    pub heading_gain_per_s: f64,
    /// How far ahead along the current segment the steering target lies \[m\] (default 1).
    #[serde(default = "default_lookahead_m")]
    pub lookahead_m: f64,
    /// A waypoint counts as reached within this distance \[m\] (default 0.25).
    #[serde(default = "default_waypoint_tolerance_m")]
    pub waypoint_tolerance_m: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            max_speed_mps: default_max_speed_mps(),
            max_turn_rate_degps: default_max_turn_rate_degps(),
            heading_gain_per_s: default_heading_gain_per_s(),
            lookahead_m: default_lookahead_m(),
            waypoint_tolerance_m: default_waypoint_tolerance_m(),
        }
    }
}

impl MotionConfig {
    /// Checks every field is finite and positive.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        check_positive("motion.max_speed_mps", self.max_speed_mps)?;
        check_positive("motion.max_turn_rate_degps", self.max_turn_rate_degps)?;
        check_positive("motion.heading_gain_per_s", self.heading_gain_per_s)?;
        check_positive("motion.lookahead_m", self.lookahead_m)?;
        check_positive("motion.waypoint_tolerance_m", self.waypoint_tolerance_m)
    }

    /// The turn-rate limit [rad/s].
    pub fn max_turn_rate_radps(&self) -> f64 {
        self.max_turn_rate_degps.to_radians()
    }
}

fn default_alpha() -> [f64; 4] {
    [0.01, 0.005, 0.005, 0.01]
}

/// Odometry noise of the velocity motion model (`[odometry]`; every field has a default).
///
/// The reported control is the true one plus independent zero-mean gaussian noise with
/// `std_v = sqrt(a1·v² + a2·ω²) + v_floor_mps` and `std_ω = sqrt(a3·v² + a4·ω²) +
/// omega_floor_radps`, with `alpha = [a1, a2, a3, a4]` in SI units (m, rad, s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OdometryNoise {
    /// Thrun's `[a1, a2, a3, a4]` variance coefficients (default `[0.01, 0.005, 0.005, 0.01]`).
    #[serde(default = "default_alpha")]
    pub alpha: [f64; 4],
    /// Constant added to `std_v` [m/s] (default 0).
    #[serde(default)]
    pub v_floor_mps: f64,
    /// Constant added to `std_ω` [rad/s] (default 0).
    #[serde(default)]
    pub omega_floor_radps: f64,
}

impl Default for OdometryNoise {
    fn default() -> Self {
        Self { alpha: default_alpha(), v_floor_mps: 0.0, omega_floor_radps: 0.0 }
    }
}

impl OdometryNoise {
    /// A noise-free model.
    pub fn none() -> Self {
        Self { alpha: [0.0; 4], v_floor_mps: 0.0, omega_floor_radps: 0.0 }
    }

    /// Checks every coefficient is finite and non-negative.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        for (i, a) in self.alpha.iter().enumerate() {
            check_non_negative(&format!("odometry.alpha[{i}]"), *a)?;
        }
        check_non_negative("odometry.v_floor_mps", self.v_floor_mps)?;
        check_non_negative("odometry.omega_floor_radps", self.omega_floor_radps)
    }

    /// `(std_v [m/s], std_ω [rad/s])` of the noise added to the true `control`.
    pub fn std_dev(&self, control: &VelocityControl) -> (f64, f64) {
        let [a1, a2, a3, a4] = self.alpha;
        let (v2, w2) = (control.v_mps.powi(2), control.omega_radps.powi(2));
        ((a1 * v2 + a2 * w2).sqrt() + self.v_floor_mps, (a3 * v2 + a4 * w2).sqrt() + self.omega_floor_radps)
    }

    /// The control the robot measures when `true_control` was applied. Always draws exactly
    /// two normal samples, so the stream stays aligned whatever the values.
    pub fn sample<R: Rng + ?Sized>(&self, true_control: &VelocityControl, rng: &mut R) -> VelocityControl {
        let (std_v, std_w) = self.std_dev(true_control);
        let dv = normal(rng, std_v);
        let dw = normal(rng, std_w);
        VelocityControl { v_mps: true_control.v_mps + dv, omega_radps: true_control.omega_radps + dw }
    }
}

/// A generated closed loop of waypoints (TOML: `path = { kind = "...", ... }`), laid out in
/// the world rectangle, for robot `index` of `count` robots sharing the spec.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum PathSpec {
    /// Counter-clockwise around the world rectangle shrunk by `margin_m + index·inset_step_m`
    /// (nested loops, one lane per robot). With `stagger`, robot `index` starts at fraction
    /// `index / count` of the loop length instead of the lower-left corner.
    Perimeter {
        /// Distance of the loop from the world border \[m\].
        margin_m: f64,
        /// Extra inset per robot index \[m\] (default 0: all robots on one loop).
        #[serde(default)]
        inset_step_m: f64,
        /// Spread the robots' start points along the loop (default false).
        #[serde(default)]
        stagger: bool,
    },
    /// A boustrophedon over vertical strip `index` of `count` equal strips of the world
    /// rectangle shrunk by `margin_m`, each strip widened by `overlap_m` on both sides. Lanes
    /// run along y at most `lane_spacing_m` apart (an even number of lanes, so the loop closes
    /// along the bottom edge).
    Lawnmower {
        /// Distance of the area covered from the world border \[m\].
        margin_m: f64,
        /// Largest distance between neighbouring lanes \[m\].
        lane_spacing_m: f64,
        /// How far each strip reaches into its neighbours \[m\] (default 0).
        #[serde(default)]
        overlap_m: f64,
    },
    /// The world rectangle shrunk by `margin_m` is cut into a near-square grid of `count`
    /// cells; robot `index` loops counter-clockwise around its cell grown by `overlap_m`.
    Cells {
        /// Distance of the area covered from the world border \[m\].
        margin_m: f64,
        /// How far each loop reaches into its neighbours' cells \[m\] (default 0).
        #[serde(default)]
        overlap_m: f64,
    },
}

impl PathSpec {
    /// Checks the parameters; `field` is the spec's dotted path for messages.
    pub fn validate(&self, field: &str) -> Result<(), ScenarioError> {
        match *self {
            PathSpec::Perimeter { margin_m, inset_step_m, .. } => {
                check_non_negative(&format!("{field}.margin_m"), margin_m)?;
                check_non_negative(&format!("{field}.inset_step_m"), inset_step_m)
            }
            PathSpec::Lawnmower { margin_m, lane_spacing_m, overlap_m } => {
                check_non_negative(&format!("{field}.margin_m"), margin_m)?;
                check_positive(&format!("{field}.lane_spacing_m"), lane_spacing_m)?;
                check_non_negative(&format!("{field}.overlap_m"), overlap_m)
            }
            PathSpec::Cells { margin_m, overlap_m } => {
                check_non_negative(&format!("{field}.margin_m"), margin_m)?;
                check_non_negative(&format!("{field}.overlap_m"), overlap_m)
            }
        }
    }

    /// The loop for robot `robot_index` of `robot_count` inside `bounds`; `field` names the
    /// spec in errors (a margin that leaves nothing, too many lanes).
    pub fn waypoints(
        &self,
        bounds: &Rect,
        robot_index: usize,
        robot_count: usize,
        field: &str,
    ) -> Result<Vec<[f64; 2]>, ScenarioError> {
        self.validate(field)?;
        let robot_count = robot_count.max(1);
        let no_room = |what: &str| {
            invalid(
                field,
                format!(
                    "{what} leaves no room inside the {} x {} m world for robot {}",
                    bounds.width_m(),
                    bounds.height_m(),
                    robot_index + 1
                ),
            )
        };
        let waypoints = match *self {
            PathSpec::Perimeter { margin_m, inset_step_m, stagger } => {
                let inset_m = margin_m + robot_index as f64 * inset_step_m;
                let rect = bounds.inset(inset_m).ok_or_else(|| no_room("the margin and inset"))?;
                let corners = rect.corners_ccw().to_vec();
                if stagger {
                    start_at_fraction(&corners, robot_index as f64 / robot_count as f64)
                } else {
                    corners
                }
            }
            PathSpec::Lawnmower { margin_m, lane_spacing_m, overlap_m } => {
                let area = bounds.inset(margin_m).ok_or_else(|| no_room("the margin"))?;
                let strip_m = area.width_m() / robot_count as f64;
                let x0 = area.min_m[0] + robot_index as f64 * strip_m;
                let lo = (x0 - overlap_m).max(area.min_m[0]);
                let hi = (x0 + strip_m + overlap_m).min(area.max_m[0]);
                let lanes = ((hi - lo) / lane_spacing_m).ceil() + 1.0;
                let lanes = (2.0 * (lanes / 2.0).ceil()).max(2.0);
                if lanes > (MAX_WAYPOINTS / 2) as f64 {
                    return Err(invalid(
                        format!("{field}.lane_spacing_m"),
                        format!("{lanes} lanes exceed the limit of {}", MAX_WAYPOINTS / 2),
                    ));
                }
                let lanes = lanes as usize;
                let (bottom, top) = (area.min_m[1], area.max_m[1]);
                (0..lanes)
                    .flat_map(|k| {
                        let x = lo + (hi - lo) * k as f64 / (lanes - 1) as f64;
                        if k % 2 == 0 { [[x, bottom], [x, top]] } else { [[x, top], [x, bottom]] }
                    })
                    .collect()
            }
            PathSpec::Cells { margin_m, overlap_m } => {
                let area = bounds.inset(margin_m).ok_or_else(|| no_room("the margin"))?;
                let cols = (robot_count as f64 * area.width_m() / area.height_m())
                    .sqrt()
                    .ceil()
                    .clamp(1.0, robot_count as f64) as usize;
                let rows = robot_count.div_ceil(cols);
                let (cw, ch) = (area.width_m() / cols as f64, area.height_m() / rows as f64);
                let (cx, cy) = ((robot_index % cols) as f64, (robot_index / cols) as f64);
                let cell = Rect::new(
                    [
                        (area.min_m[0] + cx * cw - overlap_m).max(area.min_m[0]),
                        (area.min_m[1] + cy * ch - overlap_m).max(area.min_m[1]),
                    ],
                    [
                        (area.min_m[0] + (cx + 1.0) * cw + overlap_m).min(area.max_m[0]),
                        (area.min_m[1] + (cy + 1.0) * ch + overlap_m).min(area.max_m[1]),
                    ],
                );
                cell.corners_ccw().to_vec()
            }
        };
        validate_waypoints(field, &waypoints)?;
        Ok(waypoints)
    }
}

/// Rotates a closed loop so it starts at `fraction` (in `[0, 1)`) of its length.
fn start_at_fraction(waypoints: &[[f64; 2]], fraction: f64) -> Vec<[f64; 2]> {
    let n = waypoints.len();
    let seg_len = |k: usize| {
        let (a, b) = (waypoints[k], waypoints[(k + 1) % n]);
        (b[0] - a[0]).hypot(b[1] - a[1])
    };
    let total_m: f64 = (0..n).map(seg_len).sum();
    let mut remaining_m = fraction.rem_euclid(1.0) * total_m;
    for k in 0..n {
        let len_m = seg_len(k);
        if remaining_m < len_m - 1e-9 {
            let (a, b) = (waypoints[k], waypoints[(k + 1) % n]);
            let f = remaining_m / len_m;
            let start = [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])];
            let mut out = Vec::with_capacity(n + 1);
            // Skip `a` itself when the start coincides with it.
            if remaining_m > 1e-9 {
                out.push(start);
            }
            out.extend((1..=n).map(|j| waypoints[(k + j) % n]));
            if remaining_m <= 1e-9 {
                out.rotate_right(1);
            }
            return out;
        }
        remaining_m -= len_m;
    }
    waypoints.to_vec()
}

/// Checks a closed loop: at least two points, finite, no zero-length segment (the closing
/// segment from the last point back to the first included).
pub(crate) fn validate_waypoints(field: &str, waypoints: &[[f64; 2]]) -> Result<(), ScenarioError> {
    if waypoints.len() < 2 {
        return Err(invalid(field, format!("a loop needs at least 2 waypoints, got {}", waypoints.len())));
    }
    if waypoints.len() > MAX_WAYPOINTS {
        return Err(invalid(
            field,
            format!("{} waypoints exceed the limit of {MAX_WAYPOINTS}", waypoints.len()),
        ));
    }
    for (i, p) in waypoints.iter().enumerate() {
        check_point(&format!("{field}[{i}]"), *p)?;
    }
    for (i, a) in waypoints.iter().enumerate() {
        let j = (i + 1) % waypoints.len();
        let b = waypoints[j];
        if (b[0] - a[0]).hypot(b[1] - a[1]) < 1e-6 {
            return Err(invalid(
                format!("{field}[{j}]"),
                format!("repeats the previous waypoint {a:?}: segments must have a length"),
            ));
        }
    }
    Ok(())
}

/// A start pose as written in a scenario (`start = { x_m = 1.0, y_m = 2.0, theta_deg = 90.0 }`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartPose {
    /// World x \[m\].
    pub x_m: f64,
    /// World y \[m\].
    pub y_m: f64,
    /// Heading, counter-clockwise from the world x axis \[deg\] (default 0).
    #[serde(default)]
    pub theta_deg: f64,
}

impl StartPose {
    /// As a `world_from_robot` pose.
    pub fn to_pose(&self) -> Pose2 {
        Pose2::new(self.x_m, self.y_m, self.theta_deg.to_radians())
    }

    /// The default start of a loop: on its first waypoint, facing the second.
    pub fn at_loop_start(waypoints: &[[f64; 2]]) -> Pose2 {
        match waypoints {
            [a, b, ..] => Pose2::new(a[0], a[1], (b[1] - a[1]).atan2(b[0] - a[0])),
            [a] => Pose2::new(a[0], a[1], 0.0),
            [] => Pose2::identity(),
        }
    }
}

/// Follows a closed waypoint loop forever with a carrot-following heading controller.
///
/// The robot tracks segment `k` (waypoint `k` to `k + 1`, cyclically). The steering target
/// ("carrot") is `lookahead_m` ahead of the robot's projection on the segment, clamped to its
/// end; the turn rate is `heading_gain · heading_error` clipped to the turn-rate limit, and the
/// speed `max_speed · max(0, cos(heading_error))`, so sharp corners are turned on the spot.
/// The segment is done once the robot is within `waypoint_tolerance_m` of its end or has
/// passed it; finishing the closing segment completes a lap.
#[derive(Debug, Clone, PartialEq)]
pub struct PathFollower {
    waypoints: Vec<[f64; 2]>,
    segment: usize,
    laps: u32,
    config: MotionConfig,
}

impl PathFollower {
    /// Starts on the segment from waypoint 0 to waypoint 1.
    pub fn new(waypoints: Vec<[f64; 2]>, config: MotionConfig) -> Self {
        Self { waypoints, segment: 0, laps: 0, config }
    }

    /// The loop being followed.
    pub fn waypoints(&self) -> &[[f64; 2]] {
        &self.waypoints
    }

    /// Index of the waypoint the robot is heading for.
    pub fn target_waypoint(&self) -> usize {
        (self.segment + 1) % self.waypoints.len().max(1)
    }

    /// How many times the robot has come back to waypoint 0.
    pub fn laps_completed(&self) -> u32 {
        self.laps
    }

    /// The true control to apply next from `world_from_robot` (zero for a degenerate loop).
    pub fn control(&mut self, world_from_robot: &Pose2) -> VelocityControl {
        let n = self.waypoints.len();
        if n < 2 {
            return VelocityControl::default();
        }
        let p = [world_from_robot.x, world_from_robot.y];
        let mut along = 0.0;
        let (mut a, mut b, mut len_m) = ([0.0; 2], [0.0; 2], 0.0);
        for _ in 0..n {
            a = self.waypoints[self.segment];
            b = self.waypoints[(self.segment + 1) % n];
            let d = [b[0] - a[0], b[1] - a[1]];
            len_m = d[0].hypot(d[1]);
            along = ((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len_m;
            let to_end_m = (b[0] - p[0]).hypot(b[1] - p[1]);
            if along < len_m && to_end_m > self.config.waypoint_tolerance_m {
                break;
            }
            self.segment = (self.segment + 1) % n;
            if self.segment == 0 {
                self.laps += 1;
            }
        }
        let f = ((along.max(0.0) + self.config.lookahead_m) / len_m).min(1.0);
        let carrot = [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])];
        let (dx, dy) = (carrot[0] - p[0], carrot[1] - p[1]);
        let error_rad =
            if dx.hypot(dy) > 1e-9 { wrap_angle(dy.atan2(dx) - world_from_robot.theta) } else { 0.0 };
        let max_w = self.config.max_turn_rate_radps();
        VelocityControl {
            v_mps: self.config.max_speed_mps * error_rad.cos().max(0.0),
            omega_radps: (self.config.heading_gain_per_s * error_rad).clamp(-max_w, max_w),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn close(a: &Pose2, b: &Pose2, tol: f64) -> bool {
        (a.x - b.x).abs() < tol && (a.y - b.y).abs() < tol && wrap_angle(a.theta - b.theta).abs() < tol
    }

    #[test]
    fn integration_matches_fine_euler_steps() {
        let start = Pose2::new(1.0, -2.0, 0.4);
        for (v, w) in [(1.0, 0.5), (0.7, -1.3), (1.0, 0.0), (0.0, 0.8), (1.2, 1e-12)] {
            let c = VelocityControl { v_mps: v, omega_radps: w };
            let exact = integrate_velocity(&start, &c, 0.5);
            let mut euler = start;
            for _ in 0..100_000 {
                euler = Pose2::new(
                    euler.x + v * 5e-6 * euler.theta.cos(),
                    euler.y + v * 5e-6 * euler.theta.sin(),
                    euler.theta + w * 5e-6,
                );
            }
            assert!(close(&exact, &euler, 1e-5), "{v} {w}: {exact:?} vs {euler:?}");
        }
    }

    #[test]
    fn integration_equals_the_arc_formula() {
        let start = Pose2::new(3.0, 4.0, -2.0);
        for (v, w) in [(1.5, 0.3), (0.7, -1.2), (1.0, 2.0), (0.2, 1e-3)] {
            let (r, dt) = (v / w, 0.1);
            let arc = Pose2::new(
                start.x - r * start.theta.sin() + r * (start.theta + w * dt).sin(),
                start.y + r * start.theta.cos() - r * (start.theta + w * dt).cos(),
                start.theta + w * dt,
            );
            let ours = integrate_velocity(&start, &VelocityControl { v_mps: v, omega_radps: w }, dt);
            assert!(close(&ours, &arc, 1e-12), "{v} {w}: {ours:?} vs {arc:?}");
        }
    }

    #[test]
    fn integration_is_continuous_into_the_straight_line() {
        let start = Pose2::new(3.0, 4.0, -2.0);
        let at = |w: f64| integrate_velocity(&start, &VelocityControl { v_mps: 1.5, omega_radps: w }, 0.1);
        let (below, above) = (at(1.999_999e-3), at(2.000_001e-3)); // both sides of the series switch
        assert!(close(&below, &above, 1e-9), "{below:?} vs {above:?}");
        let straight = at(0.0);
        assert!(close(
            &straight,
            &Pose2::new(3.0 + 0.15 * (-2f64).cos(), 4.0 + 0.15 * (-2f64).sin(), -2.0),
            1e-15
        ));
        assert!(close(&straight, &at(1e-300), 1e-15));
    }

    #[test]
    fn integration_composes_over_split_steps() {
        let start = Pose2::new(0.0, 0.0, 1.0);
        let c = VelocityControl { v_mps: 0.9, omega_radps: 0.6 };
        let once = integrate_velocity(&start, &c, 1.0);
        let twice = integrate_velocity(&integrate_velocity(&start, &c, 0.5), &c, 0.5);
        assert!(close(&once, &twice, 1e-12));
    }

    #[test]
    fn odometry_noise_std_follows_thrun() {
        let noise =
            OdometryNoise { alpha: [0.04, 0.01, 0.02, 0.03], v_floor_mps: 0.01, omega_floor_radps: 0.002 };
        let c = VelocityControl { v_mps: 1.0, omega_radps: 0.5 };
        let (sv, sw) = noise.std_dev(&c);
        assert!((sv - ((0.04f64 + 0.01 * 0.25).sqrt() + 0.01)).abs() < 1e-15);
        assert!((sw - ((0.02f64 + 0.03 * 0.25).sqrt() + 0.002)).abs() < 1e-15);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let n = 50_000;
        let (mut sum_v, mut sum_w, mut sq_v, mut sq_w) = (0.0, 0.0, 0.0, 0.0);
        for _ in 0..n {
            let m = noise.sample(&c, &mut rng);
            let (dv, dw) = (m.v_mps - c.v_mps, m.omega_radps - c.omega_radps);
            sum_v += dv;
            sum_w += dw;
            sq_v += dv * dv;
            sq_w += dw * dw;
        }
        let nf = n as f64;
        assert!((sum_v / nf).abs() < 4.0 * sv / nf.sqrt());
        assert!((sum_w / nf).abs() < 4.0 * sw / nf.sqrt());
        assert!(((sq_v / nf).sqrt() / sv - 1.0).abs() < 0.02);
        assert!(((sq_w / nf).sqrt() / sw - 1.0).abs() < 0.02);
        assert_eq!(OdometryNoise::none().sample(&c, &mut rng), c);
    }

    /// Drives a follower with exact integration; returns the poses.
    fn drive(follower: &mut PathFollower, start: Pose2, steps: usize) -> Vec<Pose2> {
        let mut pose = start;
        (0..steps)
            .map(|_| {
                let c = follower.control(&pose);
                pose = integrate_velocity(&pose, &c, 0.1);
                pose
            })
            .collect()
    }

    fn distance_to_loop(p: &Pose2, wps: &[[f64; 2]]) -> f64 {
        (0..wps.len())
            .map(|k| {
                let (a, b) = (wps[k], wps[(k + 1) % wps.len()]);
                let d = [b[0] - a[0], b[1] - a[1]];
                let t = (((p.x - a[0]) * d[0] + (p.y - a[1]) * d[1]) / (d[0] * d[0] + d[1] * d[1]))
                    .clamp(0.0, 1.0);
                (p.x - a[0] - t * d[0]).hypot(p.y - a[1] - t * d[1])
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn follower_returns_to_start_after_one_lap() {
        let wps = vec![[0.0, 0.0], [20.0, 0.0], [20.0, 10.0], [5.0, 14.0], [0.0, 10.0]];
        let mut f = PathFollower::new(wps.clone(), MotionConfig::default());
        let start = StartPose::at_loop_start(&wps);
        let mut pose = start;
        let mut steps = 0;
        while f.laps_completed() == 0 {
            let c = f.control(&pose);
            assert!(c.v_mps.abs() <= 1.0 + 1e-12 && c.omega_radps.abs() <= 60f64.to_radians() + 1e-12);
            pose = integrate_velocity(&pose, &c, 0.1);
            steps += 1;
            assert!(steps < 2000, "no lap after {steps} steps");
            assert!(distance_to_loop(&pose, &wps) < 1.0, "strayed to {pose:?}");
        }
        let loop_m = 20.0 + 10.0 + 15f64.hypot(4.0) + 5f64.hypot(4.0) + 10.0;
        assert!(steps as f64 * 0.1 >= loop_m, "faster than the speed limit");
        assert!((pose.x - start.x).hypot(pose.y - start.y) < 0.4, "{pose:?}");
    }

    #[test]
    fn follower_converges_from_an_offset_start() {
        let wps = vec![[0.0, 0.0], [40.0, 0.0], [40.0, 30.0], [0.0, 30.0]];
        let mut f = PathFollower::new(wps.clone(), MotionConfig::default());
        let poses = drive(&mut f, Pose2::new(3.0, -2.5, 2.5), 300);
        // After 15 s (mid first side), it rides the line.
        for p in &poses[150..300] {
            assert!(distance_to_loop(p, &wps) < 0.05, "{p:?}");
        }
    }

    #[test]
    fn generated_paths_are_valid_and_distinct() {
        let bounds = Rect::new([0.0, 0.0], [100.0, 60.0]);
        let specs = [
            PathSpec::Perimeter { margin_m: 5.0, inset_step_m: 3.0, stagger: false },
            PathSpec::Perimeter { margin_m: 5.0, inset_step_m: 0.0, stagger: true },
            PathSpec::Lawnmower { margin_m: 5.0, lane_spacing_m: 8.0, overlap_m: 4.0 },
            PathSpec::Cells { margin_m: 5.0, overlap_m: 5.0 },
        ];
        for spec in specs {
            let loops: Vec<_> = (0..4).map(|i| spec.waypoints(&bounds, i, 4, "p").unwrap()).collect();
            for (i, l) in loops.iter().enumerate() {
                assert!(l.iter().all(|p| bounds.inset(5.0 - 1e-9).unwrap().contains(*p)), "{spec:?} {i}");
                for other in &loops[i + 1..] {
                    assert_ne!(l, other, "{spec:?}");
                }
            }
        }
        let err = PathSpec::Perimeter { margin_m: 31.0, inset_step_m: 0.0, stagger: false }
            .waypoints(&bounds, 0, 1, "robots.path")
            .unwrap_err();
        assert!(err.to_string().contains("robots.path"), "{err}");
    }

    #[test]
    fn stagger_starts_on_the_loop() {
        let square = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]];
        assert_eq!(start_at_fraction(&square, 0.0), square.to_vec());
        assert_eq!(start_at_fraction(&square, 0.5), vec![[10.0, 10.0], [0.0, 10.0], [0.0, 0.0], [10.0, 0.0]]);
        assert_eq!(
            start_at_fraction(&square, 0.125),
            vec![[5.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [0.0, 0.0]]
        );
    }
}
