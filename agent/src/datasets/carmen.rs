//! Loader for CARMEN laser logs, in particular the GMapping "corrected" logs of the Radish /
//! Freiburg collection (Intel Research Lab by D. Hähnel, FR-079, CSAIL, ...), and the seeded
//! noisy odometry that turns their corrected poses into SLAM input.
//!
//! # Format
//! One message per line, whitespace-separated, the message type first:
//! - `FLASER n r_1 … r_n x y θ odom_x odom_y odom_θ ipc_timestamp hostname logger_timestamp`:
//!   a front laser scan. `x y θ` is the laser pose, `odom_*` the robot's odometry pose. Beam
//!   `i` (0-based) points at `−π/2 + i·step` in the laser frame, `step = π/180` for
//!   `n = 180, 181` and `π/360` for `n = 360, 361`; other beam counts are rejected, their
//!   geometry is not defined by the message;
//! - `ROBOTLASER1 laser_type start_angle fov resolution max_range accuracy remission_mode n
//!   r_1 … r_n m e_1 … e_m laser_x laser_y laser_θ robot_x robot_y robot_θ tv rv
//!   forward_safety side_safety turn_axis ipc_timestamp hostname logger_timestamp`: the newer
//!   CARMEN laser message, which carries its own geometry and maximum range (none of the 11
//!   corrected logs has it);
//! - `ODOM x y θ tv rv accel ipc_timestamp hostname logger_timestamp`.
//!
//! Lines starting with `#` are comments; `PARAM`, `SYNC`, `NEFF` (GMapping's effective sample
//! size) and every other message type (an upper-case tag such as `RLASER`, `TRUEPOS`) are
//! skipped and counted per type in [`CarmenLoadStats::skipped_messages`]. A line that does
//! not start with such a tag, and any malformed `FLASER`, `ROBOTLASER1` or `ODOM` line (wrong
//! field count, a declared beam count that disagrees with the values, a token that is not a
//! number, NaN or ±∞, a negative range) stops loading with [`DatasetError::Malformed`] naming
//! the file and line. LF and CRLF line ends are accepted.
//!
//! # The corrected logs (`shared/data/README.md`)
//! In GMapping's output both pose fields of every `FLASER` line hold the **corrected** pose,
//! so [`LaserScan::world_from_laser`] is the reference trajectory (for ATE); `ODOM` lines are
//! odometry re-anchored at each correction and are not a usable odometry source. SLAM input
//! is made from the corrected poses instead: [`odometry_increments`] between consecutive
//! scans, with seeded noise from the odometry motion model added by [`noisy_odometry`].
//!
//! Processing decisions:
//! - **Scans stay in line order**, which is GMapping's processing order (the order the
//!   corrected poses chain in). Timestamps are unusable in several logs (all equal or 0,
//!   6 significant digits, wrapped counters; intel has 4 small backward steps), so they are
//!   not sorted on: a scan whose timestamp is earlier than its predecessor's is given the
//!   predecessor's time ([`CarmenLoadStats::backward_timestamps`] counts them), which keeps
//!   [`LaserScan::t_s`] non-decreasing. [`CarmenLog::timestamps_usable`] tells whether the
//!   log's times mean anything.
//! - **Maximum range**: a `FLASER` line does not give it, and the logs encode "no return" as
//!   the largest value the sensor reports (~81.9 m for the SICK logs, ~51 m, 32.767 m). The
//!   loader takes the largest `FLASER` reading of the whole log as
//!   [`LaserScan::max_range_m`], and a reading within [`NO_RETURN_MARGIN_M`] of it as no
//!   return ([`LaserScan::is_no_return`]). In the 11 logs the next reading below that band
//!   is 0.26–0.41 m below the maximum in acapulco, edmonton, freiburg-campus,
//!   infinite-corridor and orebro (whose no-return values spread over up to 0.25 m) and
//!   2.6–56 m below it in the other six (intel: 81.83 m, then 25.38 m); in the first five the
//!   split is a convention more than a certainty. A log (or an excerpt)
//!   without any no-return reading would have its longest real hit taken as the maximum.
//!   `ROBOTLASER1` lines carry their maximum range, which is used as is.
//! - If a log has `ROBOTLASER1` lines, they are its scans and its `FLASER` lines are counted
//!   but not used: raw CARMEN logs write each front scan as both messages.

use super::common::{DatasetError, Disk, FileSource, read_file};
use fleetmap_slam::{OdometryControl, OdometryMotionModel, Pose2, SlamError, wrap_angle};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::path::{Path, PathBuf};

/// A reading within this distance of [`LaserScan::max_range_m`] means "no return" \[m\].
pub const NO_RETURN_MARGIN_M: f32 = 0.25;

/// Default noise of [`OdometryNoise`]: `α₁..α₄` of Probabilistic Robotics Table 5.6. Each
/// rotation gets std ≈ 5% of itself (√α₁ = 0.05 rad/rad) and 0.01 rad per m driven (√α₂),
/// the translation 5% of itself (√α₃) and 0.01 m per rad turned (√α₄). On intel's median
/// step (0.67 m, 0.38 rad) that is ≈ 0.9° of heading and 3.4 cm of translation; dead
/// reckoning the whole log (910 scans) ends 15–36 m off (seeds 1–3). This is half the std of
/// the `slam` crate's `OdometryMotionModel::default()` (α = 0.01, 0.001, 0.01, 0.001), which
/// leaves dead reckoning 23–53 m off; a filter fed this odometry should be configured with
/// alphas at least as large as the ones used to make it.
pub const DEFAULT_ODOMETRY_ALPHA: [f64; 4] = [0.0025, 0.0001, 0.0025, 0.0001];

/// One laser scan with the pose it was taken from.
#[derive(Debug, Clone, PartialEq)]
pub struct LaserScan {
    /// 1-based line of the scan in the log.
    pub line: usize,
    /// Time \[s\]: the message's `ipc_timestamp`, raised to the previous scan's time where it
    /// goes backwards (see the [module documentation](self)).
    pub t_s: f64,
    /// Pose of the laser (`FLASER` `x y θ`, `ROBOTLASER1` laser pose). In a corrected log
    /// this is the corrected pose: the reference trajectory.
    pub world_from_laser: Pose2,
    /// The robot's odometry pose (`FLASER` `odom_x odom_y odom_θ`, `ROBOTLASER1` robot pose).
    /// In a corrected log it equals [`LaserScan::world_from_laser`].
    pub odom_from_robot: Pose2,
    /// The range of each beam, in beam order \[m\].
    pub ranges_m: Vec<f32>,
    /// Direction of beam 0 in the laser frame (x forward, counter-clockwise) \[rad\].
    pub angle_min_rad: f64,
    /// Angle between consecutive beams \[rad\].
    pub angle_increment_rad: f64,
    /// Angle from the first to the last beam, `(n − 1)·increment` \[rad\]: 179° for the
    /// 180-beam `FLASER` logs (beams at −90°…+89°), 180° for 181 beams.
    pub fov_rad: f64,
    /// The sensor's maximum range: readings within [`NO_RETURN_MARGIN_M`] of it are no
    /// returns \[m\].
    pub max_range_m: f32,
}

impl LaserScan {
    /// Number of beams.
    pub fn beam_count(&self) -> usize {
        self.ranges_m.len()
    }

    /// Direction of beam `i` in the laser frame \[rad\].
    pub fn beam_angle_rad(&self, i: usize) -> f64 {
        self.angle_min_rad + i as f64 * self.angle_increment_rad
    }

    /// Whether beam `i` saw nothing (its reading is the sensor's no-return value).
    pub fn is_no_return(&self, i: usize) -> bool {
        self.ranges_m[i] >= self.max_range_m - NO_RETURN_MARGIN_M
    }
}

/// One `ODOM` line, as logged (no repair of its timestamp).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryReading {
    /// 1-based line in the log.
    pub line: usize,
    /// `ipc_timestamp` \[s\].
    pub t_s: f64,
    /// The odometry pose.
    pub odom_from_robot: Pose2,
    /// Translational velocity [m/s].
    pub tv_mps: f64,
    /// Rotational velocity [rad/s].
    pub rv_radps: f64,
    /// Acceleration [m/s²].
    pub accel_mps2: f64,
}

/// What loading a log found.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct CarmenLoadStats {
    /// `FLASER` lines read.
    pub flaser_lines: usize,
    /// `ROBOTLASER1` lines read.
    pub robotlaser_lines: usize,
    /// `ODOM` lines read.
    pub odometry_lines: usize,
    /// `#` comment lines.
    pub comment_lines: usize,
    /// Lines of every other message type (`PARAM`, `NEFF`, `SYNC`, ...), per type.
    pub skipped_messages: BTreeMap<String, usize>,
    /// Scans whose timestamp was earlier than the previous scan's (raised to it).
    pub backward_timestamps: usize,
    /// Scans whose logged timestamp equals the previous scan's.
    pub repeated_timestamps: usize,
    /// Scans whose laser pose and odometry pose fields differ (0 in a corrected log).
    pub pose_fields_differ: usize,
}

/// A CARMEN log: its laser scans (the replay) and odometry lines.
#[derive(Debug, Clone, PartialEq)]
pub struct CarmenLog {
    /// The file read.
    pub path: PathBuf,
    /// The scans, in line order, with non-decreasing [`LaserScan::t_s`].
    pub scans: Vec<LaserScan>,
    /// The `ODOM` lines, in line order.
    pub odometry: Vec<OdometryReading>,
    /// Line counts and repairs.
    pub stats: CarmenLoadStats,
}

impl CarmenLog {
    /// Reads and validates a CARMEN log.
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        Self::load_from(path, &Disk)
    }

    /// [`Self::load`], reading the file from `source`.
    pub fn load_from(path: &Path, source: &dyn FileSource) -> Result<Self, DatasetError> {
        let bytes = read_file(source, path, "CARMEN laser log")?;
        let malformed =
            |line: usize, reason: String| DatasetError::Malformed { path: path.to_path_buf(), line, reason };

        let mut stats = CarmenLoadStats::default();
        let mut flaser = Vec::new();
        let mut robotlaser = Vec::new();
        let mut odometry = Vec::new();
        for (index, raw) in bytes.split(|&b| b == b'\n').enumerate() {
            let line = index + 1;
            let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
            let text = std::str::from_utf8(raw).map_err(|_| malformed(line, "not valid UTF-8".into()))?;
            let text = text.trim();
            if text.is_empty() {
                continue;
            }
            if text.starts_with('#') {
                stats.comment_lines += 1;
                continue;
            }
            let fields: Vec<&str> = text.split_ascii_whitespace().collect();
            let fields = Fields { tag: fields[0], tokens: &fields };
            match fields.tag {
                "FLASER" => {
                    stats.flaser_lines += 1;
                    flaser.push(parse_flaser(&fields, line).map_err(|r| malformed(line, r))?);
                }
                "ROBOTLASER1" => {
                    stats.robotlaser_lines += 1;
                    robotlaser.push(parse_robotlaser(&fields, line).map_err(|r| malformed(line, r))?);
                }
                "ODOM" => {
                    stats.odometry_lines += 1;
                    odometry.push(parse_odom(&fields, line).map_err(|r| malformed(line, r))?);
                }
                tag if is_message_tag(tag) => {
                    *stats.skipped_messages.entry(tag.to_string()).or_default() += 1
                }
                tag => {
                    return Err(malformed(
                        line,
                        format!("{tag:?} is not a CARMEN message type (expected FLASER, ODOM, PARAM, ...)"),
                    ));
                }
            }
        }

        let mut scans = if robotlaser.is_empty() {
            // FLASER gives no maximum range: take the log's largest reading (see module docs).
            let max_range_m = flaser.iter().flat_map(|s| s.ranges_m.iter().copied()).fold(0.0f32, f32::max);
            for scan in &mut flaser {
                scan.max_range_m = max_range_m;
            }
            flaser
        } else {
            robotlaser
        };
        if scans.is_empty() {
            return Err(DatasetError::Invalid {
                path: path.to_path_buf(),
                reason: "no laser scans (FLASER or ROBOTLASER1 lines)".into(),
            });
        }

        let mut previous_logged_s = scans[0].t_s;
        for i in 0..scans.len() {
            let scan = &scans[i];
            if scan.world_from_laser != scan.odom_from_robot {
                stats.pose_fields_differ += 1;
            }
            if i == 0 {
                continue;
            }
            let logged_s = scan.t_s;
            if logged_s == previous_logged_s {
                stats.repeated_timestamps += 1;
            }
            previous_logged_s = logged_s;
            let floor_s = scans[i - 1].t_s;
            if logged_s < floor_s {
                stats.backward_timestamps += 1;
                scans[i].t_s = floor_s;
            }
        }

        Ok(Self { path: path.to_path_buf(), scans, odometry, stats })
    }

    /// The log's name: its file name without the extension (e.g. `intel-corrected`).
    pub fn name(&self) -> String {
        self.path
            .file_stem()
            .map_or_else(|| self.path.display().to_string(), |n| n.to_string_lossy().into_owned())
    }

    /// Whether the scans' timestamps can be used as times: no two consecutive scans were
    /// logged with the same time. False for the logs the data README lists as having
    /// unusable times (belgioioso, csail, freiburg-campus, orebro, infinite-corridor), whose
    /// scans are only ordered by line.
    pub fn timestamps_usable(&self) -> bool {
        self.stats.repeated_timestamps == 0
    }

    /// The laser poses of all scans, in order: the reference trajectory of a corrected log.
    pub fn reference_poses(&self) -> Vec<Pose2> {
        self.scans.iter().map(|s| s.world_from_laser).collect()
    }
}

/// The noise of the odometry motion model (Probabilistic Robotics Table 5.6,
/// `sample_motion_model_odometry`): each component of an increment gets zero-mean Gaussian
/// noise with
/// - `var(rot1) = α₁·rot1² + α₂·trans²`,
/// - `var(trans) = α₃·trans² + α₄·(rot1² + rot2²)`,
/// - `var(rot2) = α₁·rot2² + α₂·trans²`,
///
/// evaluated at the true increment (the same law as the `slam` crate's
/// `OdometryMotionModel::control_covariance`, without its floors).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryNoise {
    /// `α₁` [rad²/rad²], `α₂` [rad²/m²], `α₃` [m²/m²], `α₄` [m²/rad²].
    pub alpha: [f64; 4],
}

impl Default for OdometryNoise {
    /// [`DEFAULT_ODOMETRY_ALPHA`].
    fn default() -> Self {
        Self { alpha: DEFAULT_ODOMETRY_ALPHA }
    }
}

impl OdometryNoise {
    /// Checks that every `α` is finite and non-negative.
    pub fn validate(&self) -> Result<(), SlamError> {
        match self.alpha.iter().find(|a| !(a.is_finite() && **a >= 0.0)) {
            Some(a) => Err(SlamError::InvalidParameter {
                name: "odometry noise alpha",
                reason: format!("{a} must be finite and >= 0"),
            }),
            None => Ok(()),
        }
    }

    /// The standard deviations `[rot1 rad, trans m, rot2 rad]` of the noise on increment `u`.
    pub fn std_devs(&self, u: &OdometryControl) -> [f64; 3] {
        let [a1, a2, a3, a4] = self.alpha;
        let (r1, t, r2) = (u.rot1_rad * u.rot1_rad, u.trans_m * u.trans_m, u.rot2_rad * u.rot2_rad);
        [(a1 * r1 + a2 * t).sqrt(), (a3 * t + a4 * (r1 + r2)).sqrt(), (a1 * r2 + a2 * t).sqrt()]
    }

    /// One noisy version of `u`: `rot1 − σ₁n₁`, `trans − σ₂n₂`, `rot2 − σ₃n₃` with `n₁, n₂,
    /// n₃` standard normal draws from `rng`, in that order ([`standard_normal`]).
    pub fn sample(&self, u: &OdometryControl, rng: &mut ChaCha8Rng) -> OdometryControl {
        let [s_rot1, s_trans, s_rot2] = self.std_devs(u);
        let rot1_rad = u.rot1_rad - s_rot1 * standard_normal(rng);
        let trans_m = u.trans_m - s_trans * standard_normal(rng);
        let rot2_rad = u.rot2_rad - s_rot2 * standard_normal(rng);
        OdometryControl { rot1_rad, trans_m, rot2_rad }
    }
}

/// A standard normal draw by the Box–Muller transform, cosine branch only:
/// `√(−2 ln u₁)·cos(2π u₂)` with `u₁ = 1 − k₁·2⁻⁵³ ∈ (0, 1]`, `u₂ = k₂·2⁻⁵³ ∈ [0, 1)` and
/// `k = next_u64() >> 11` (two 64-bit outputs per draw). Written out, rather than taken from
/// `rand_distr`, so that another implementation (`bench/mrpt_rbpf/carmen_to_rawlog.cpp`) can
/// reproduce the draws bit for bit from the ChaCha8 stream.
pub fn standard_normal(rng: &mut ChaCha8Rng) -> f64 {
    const UNIT: f64 = 1.0 / (1u64 << 53) as f64;
    let u1 = 1.0 - (rng.next_u64() >> 11) as f64 * UNIT;
    let u2 = (rng.next_u64() >> 11) as f64 * UNIT;
    (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
}

/// The motion from pose `from` to pose `to` as a rotation-translation-rotation increment in
/// the frame of `from` (Probabilistic Robotics Table 5.6, lines 2–4), with one change: a
/// motion whose direction is more than 90° off the heading is taken as **backwards**
/// (`trans < 0`, `rot1` turned by π), so `|rot1| ≤ π/2` and the noise model does not see a
/// half-turn in a small backwards or sideways step. Without translation `rot1 = 0` and the
/// whole turn is `rot2`. `OdometryMotionModel::predict(from, u)` gives back `to` up to
/// rounding.
pub fn odometry_increment(from: &Pose2, to: &Pose2) -> OdometryControl {
    let (dx, dy) = (to.x - from.x, to.y - from.y);
    let distance_m = dx.hypot(dy);
    let turn_rad = wrap_angle(to.theta - from.theta);
    if distance_m == 0.0 {
        return OdometryControl { rot1_rad: 0.0, trans_m: 0.0, rot2_rad: turn_rad };
    }
    let direction_rad = wrap_angle(dy.atan2(dx) - from.theta);
    let (rot1_rad, trans_m) = if direction_rad.abs() > FRAC_PI_2 {
        (wrap_angle(direction_rad - PI), -distance_m)
    } else {
        (direction_rad, distance_m)
    };
    OdometryControl { rot1_rad, trans_m, rot2_rad: wrap_angle(turn_rad - rot1_rad) }
}

/// Noise-free odometry: the increment between each pair of consecutive scans' laser poses
/// ([`odometry_increment`]); `scans.len() − 1` of them.
pub fn odometry_increments(scans: &[LaserScan]) -> Vec<OdometryControl> {
    scans.windows(2).map(|w| odometry_increment(&w[0].world_from_laser, &w[1].world_from_laser)).collect()
}

/// Noisy odometry for SLAM: [`odometry_increments`] with [`OdometryNoise::sample`] applied to
/// each, from one `ChaCha8Rng::seed_from_u64(seed)` stream (three normal draws per increment,
/// in order). The same scans, noise and seed give the same increments on every machine.
pub fn noisy_odometry(
    scans: &[LaserScan],
    noise: &OdometryNoise,
    seed: u64,
) -> Result<Vec<OdometryControl>, SlamError> {
    noise.validate()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Ok(odometry_increments(scans).iter().map(|u| noise.sample(u, &mut rng)).collect())
}

/// Chains increments from `start` with the odometry model's `predict`: `increments.len() + 1`
/// poses, `start` first.
pub fn dead_reckon(start: Pose2, increments: &[OdometryControl]) -> Vec<Pose2> {
    // `predict` does not use the model's noise parameters.
    let model = OdometryMotionModel::default();
    let mut poses = Vec::with_capacity(increments.len() + 1);
    poses.push(start);
    let mut pose = start;
    for u in increments {
        pose = model.predict(&pose, u);
        poses.push(pose);
    }
    poses
}

/// The whitespace-separated fields of one line; `tokens[0]` is the message type. Field
/// numbers in messages are 1-based positions on the line (the type is field 1).
struct Fields<'a> {
    tag: &'a str,
    tokens: &'a [&'a str],
}

impl Fields<'_> {
    fn len(&self) -> usize {
        self.tokens.len()
    }

    /// Requires exactly `expected` fields.
    fn expect_len(&self, expected: usize, layout: &str) -> Result<(), String> {
        if self.len() == expected {
            Ok(())
        } else {
            Err(format!("{} needs {expected} fields ({layout}), found {}", self.tag, self.len()))
        }
    }

    /// Field `index` (0-based) as a finite number; `name` is for the message.
    fn number(&self, index: usize, name: &str) -> Result<f64, String> {
        let token = self.tokens[index];
        let value: f64 = token
            .parse()
            .map_err(|_| format!("{} field {} ({name}): {token:?} is not a number", self.tag, index + 1))?;
        if !value.is_finite() {
            return Err(format!("{} field {} ({name}): non-finite value {token:?}", self.tag, index + 1));
        }
        Ok(value)
    }

    /// Field `index` as a non-negative integer count.
    fn count(&self, index: usize, name: &str) -> Result<usize, String> {
        let token = self.tokens[index];
        token.parse().map_err(|_| {
            format!("{} field {} ({name}): {token:?} is not a non-negative integer", self.tag, index + 1)
        })
    }

    /// Field `index` as a range reading [m]: finite and ≥ 0.
    fn range(&self, index: usize, beam: usize) -> Result<f32, String> {
        let token = self.tokens[index];
        let value: f32 = token.parse().map_err(|_| {
            format!("{} field {} (range {beam}): {token:?} is not a number", self.tag, index + 1)
        })?;
        if !value.is_finite() {
            return Err(format!(
                "{} field {} (range {beam}): non-finite value {token:?}",
                self.tag,
                index + 1
            ));
        }
        if value < 0.0 {
            return Err(format!("{} field {} (range {beam}): negative range {value} m", self.tag, index + 1));
        }
        Ok(value)
    }

    /// Fields `index..index + n` as range readings.
    fn ranges(&self, index: usize, n: usize) -> Result<Vec<f32>, String> {
        (0..n).map(|beam| self.range(index + beam, beam + 1)).collect()
    }

    /// Fields `index..index + 3` as a pose `x y θ`.
    fn pose(&self, index: usize, what: &str) -> Result<Pose2, String> {
        Ok(Pose2::new(
            self.number(index, &format!("{what} x"))?,
            self.number(index + 1, &format!("{what} y"))?,
            self.number(index + 2, &format!("{what} theta"))?,
        ))
    }
}

/// Upper-case ASCII letters, digits and `_`, starting with a letter: a CARMEN message type.
fn is_message_tag(token: &str) -> bool {
    token.starts_with(|c: char| c.is_ascii_uppercase())
        && token.chars().all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_')
}

const FLASER_LAYOUT: &str =
    "FLASER n r_1..r_n x y theta odom_x odom_y odom_theta ipc_timestamp hostname logger_timestamp";

fn parse_flaser(f: &Fields, line: usize) -> Result<LaserScan, String> {
    if f.len() < 2 {
        return Err(format!("FLASER needs the beam count and n + 9 more fields ({FLASER_LAYOUT})"));
    }
    let n = f.count(1, "beam count")?;
    let step_rad = match n {
        180 | 181 => PI / 180.0,
        360 | 361 => PI / 360.0,
        _ => {
            return Err(format!(
                "FLASER beam count {n} has no known geometry (expected 180, 181, 360 or 361)"
            ));
        }
    };
    if f.len() != n + 11 {
        return Err(format!(
            "FLASER declares {n} beams, so it needs {} fields ({FLASER_LAYOUT}), found {}",
            n + 11,
            f.len(),
        ));
    }
    let ranges_m = f.ranges(2, n)?;
    let world_from_laser = f.pose(n + 2, "laser pose")?;
    let odom_from_robot = f.pose(n + 5, "odometry pose")?;
    let t_s = f.number(n + 8, "ipc_timestamp")?;
    f.number(n + 10, "logger_timestamp")?;
    Ok(LaserScan {
        line,
        t_s,
        world_from_laser,
        odom_from_robot,
        ranges_m,
        angle_min_rad: -FRAC_PI_2,
        angle_increment_rad: step_rad,
        fov_rad: (n - 1) as f64 * step_rad,
        max_range_m: 0.0, // set per log once all FLASER lines are read
    })
}

const ROBOTLASER_LAYOUT: &str = "ROBOTLASER1 laser_type start_angle fov resolution max_range accuracy \
     remission_mode n r_1..r_n m e_1..e_m laser_x laser_y laser_theta robot_x robot_y robot_theta \
     tv rv forward_safety side_safety turn_axis ipc_timestamp hostname logger_timestamp";

fn parse_robotlaser(f: &Fields, line: usize) -> Result<LaserScan, String> {
    if f.len() < 9 {
        return Err(format!("ROBOTLASER1 is cut short before its beam count ({ROBOTLASER_LAYOUT})"));
    }
    for (index, name) in [(1, "laser_type"), (3, "fov"), (6, "accuracy"), (7, "remission_mode")] {
        f.number(index, name)?;
    }
    let angle_min_rad = f.number(2, "start_angle")?;
    let angle_increment_rad = f.number(4, "resolution")?;
    let max_range_m = f.number(5, "max_range")?;
    if angle_increment_rad <= 0.0 {
        return Err(format!("ROBOTLASER1 resolution {angle_increment_rad} rad must be > 0"));
    }
    if max_range_m <= 0.0 {
        return Err(format!("ROBOTLASER1 max_range {max_range_m} m must be > 0"));
    }
    // Scans hold ranges as f32 (as the ranges themselves are parsed): a finite f64 beyond
    // f32::MAX would become an infinite maximum range.
    if !(max_range_m as f32).is_finite() {
        return Err(format!("ROBOTLASER1 max_range {max_range_m:e} m is beyond a range reading's f32"));
    }
    let n = f.count(8, "beam count")?;
    if n == 0 {
        return Err("ROBOTLASER1 has no beams".into());
    }
    if f.len() < n.saturating_add(10) {
        return Err(format!(
            "ROBOTLASER1 declares {n} beams but has only {} fields after the beam count ({ROBOTLASER_LAYOUT})",
            f.len() - 9
        ));
    }
    let m = f.count(n + 9, "remission count")?;
    if f.len() != n.saturating_add(m).saturating_add(24) {
        return Err(format!(
            "ROBOTLASER1 declares {n} beams and {m} remissions, so it needs {} fields ({ROBOTLASER_LAYOUT}), found {}",
            n.saturating_add(m).saturating_add(24),
            f.len()
        ));
    }
    let ranges_m = f.ranges(9, n)?;
    for k in 0..m {
        f.number(n + 10 + k, &format!("remission {}", k + 1))?;
    }
    let rest = n + m + 10;
    let world_from_laser = f.pose(rest, "laser pose")?;
    let odom_from_robot = f.pose(rest + 3, "robot pose")?;
    for (k, name) in ["tv", "rv", "forward_safety", "side_safety", "turn_axis"].iter().enumerate() {
        f.number(rest + 6 + k, name)?;
    }
    let t_s = f.number(rest + 11, "ipc_timestamp")?;
    f.number(rest + 13, "logger_timestamp")?;
    Ok(LaserScan {
        line,
        t_s,
        world_from_laser,
        odom_from_robot,
        ranges_m,
        angle_min_rad,
        angle_increment_rad,
        fov_rad: (n - 1) as f64 * angle_increment_rad,
        max_range_m: max_range_m as f32,
    })
}

fn parse_odom(f: &Fields, line: usize) -> Result<OdometryReading, String> {
    f.expect_len(10, "ODOM x y theta tv rv accel ipc_timestamp hostname logger_timestamp")?;
    let odom_from_robot = f.pose(1, "odometry pose")?;
    let tv_mps = f.number(4, "tv")?;
    let rv_radps = f.number(5, "rv")?;
    let accel_mps2 = f.number(6, "accel")?;
    let t_s = f.number(7, "ipc_timestamp")?;
    f.number(9, "logger_timestamp")?;
    Ok(OdometryReading { line, t_s, odom_from_robot, tv_mps, rv_radps, accel_mps2 })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn increments_flip_backward_motion_and_recompose() {
        let model = OdometryMotionModel::default();
        let from = Pose2::new(1.0, -2.0, 0.3);
        for to in [
            Pose2::new(2.0, -1.5, 0.9),  // forward-left
            Pose2::new(0.2, -2.1, 0.25), // backwards
            Pose2::new(1.0, -2.0, -2.5), // turn in place
            Pose2::new(1.0 - 0.03 * 0.3f64.sin(), -2.0 + 0.03 * 0.3f64.cos(), 0.8), // sideways step
            Pose2::new(-1.0, -2.5, 3.1), // backwards past ±π
        ] {
            let u = odometry_increment(&from, &to);
            assert!(u.rot1_rad.abs() <= FRAC_PI_2 + 1e-15, "{u:?}");
            let got = model.predict(&from, &u);
            assert!((got.x - to.x).abs() < 1e-12 && (got.y - to.y).abs() < 1e-12, "{got:?} vs {to:?}");
            assert!(wrap_angle(got.theta - to.theta).abs() < 1e-12);
        }
        let back = odometry_increment(&from, &Pose2::new(0.2, -2.1, 0.25));
        assert!(back.trans_m < 0.0);
        let spin = odometry_increment(&from, &Pose2::new(1.0, -2.0, -2.5));
        assert_eq!((spin.rot1_rad, spin.trans_m), (0.0, 0.0));
    }

    #[test]
    fn message_tags() {
        for tag in ["FLASER", "ROBOTLASER1", "RAWLASER4", "TRUEPOS", "NEFF", "SYNC_X"] {
            assert!(is_message_tag(tag), "{tag}");
        }
        for token in ["1.0", "flaser", "_X", "F-LASER", ""] {
            assert!(!is_message_tag(token), "{token}");
        }
    }
}
