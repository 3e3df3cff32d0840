//! Loader for the Victoria Park dataset (J. Guivant, E. Nebot, ACFR, University of Sydney):
//! a utility car driving ~4 km through Victoria Park, Sydney, with trees detected in its
//! laser scans as landmarks.
//!
//! The ASCII export (directory `ascii/`, no header lines, whitespace-separated, one clock in
//! seconds since the first GPS fix):
//! - `measurements.dat`: `t[s] range[m] bearing[rad] diameter[m]`, one row per tree, rows of
//!   one scan share `t`. The **bearing is in the laser frame, 0…π with π/2 straight ahead**;
//! - `inputs.dat`: `t[s] speed[m/s] steering[rad]`; the speed is the rear-left wheel encoder;
//! - `gps.dat`: `t[s] x[m] y[m]`, roughly in the vehicle start frame, poor in places.
//!
//! # Vehicle model (ACFR) and what the filters get
//! Our filters use the velocity model (v, ω) of one robot reference point and range-bearing
//! measurements from that point. The reference point here is the **rear-axle centre** (x
//! forward, y left). With wheelbase L = 2.83 m, encoder offset H = 0.76 m (the rear-left
//! wheel, to the left of the centre) and steering angle α:
//! - centre speed `vc = ve / (1 − tan(α)·H/L)`, heading rate `ω = vc·tan(α)/L`
//!   ([`AckermannGeometry::centre_velocity`]);
//! - the laser sits at (a, b) = (3.78, 0.50) m in the rear-axle frame. A tree at laser range
//!   r and laser bearing β (robot-frame bearing b = β − π/2) is at
//!   `p = (a, b) + r·(cos b, sin b)` in the rear-axle frame, and the filters get
//!   `range = |p|`, `bearing = atan2(p_y, p_x)` ([`AckermannGeometry::laser_to_vehicle`]).
//!
//! **Approximation**: the filters treat that transformed range and bearing as independent with
//! their configured σ, while the laser's independent range/bearing noise, mapped through the
//! offset, is slightly correlated and rescaled in the rear-axle frame (the bearing std shrinks
//! by about r/|p|, and range and bearing errors mix by the angle between the laser ray and the
//! ray from the axle centre: below 0.1 rad for trees beyond ~40 m, but up to ~1 rad for the
//! nearest trees abeam). An exact treatment needs a sensor offset in the measurement model.
//!
//! Validation: besides the generic line checks, ranges and diameters must be ≥ 0, laser
//! bearings in [0, π], and |steering| < 1 rad (the factor `1/(1 − tan α·H/L)` diverges at
//! α = atan(L/H) ≈ 1.31 rad, and the car steers at most ~0.6 rad).

use super::common::{DatasetError, Disk, FileSource, ReplayEvent, merge_events, read_rows, sort_by_time};
use fleetmap_slam::{Observation, RangeBearing, VelocityControl};
use std::f64::consts::{FRAC_PI_2, PI};
use std::path::{Path, PathBuf};

/// Largest accepted |steering angle| \[rad\].
pub const MAX_STEERING_RAD: f64 = 1.0;

/// Speed no GPS track of this car can exceed [m/s]: the encoder never reads above 6.7 m/s.
pub const GPS_MAX_SPEED_MPS: f64 = 10.0;

/// Distance beyond `GPS_MAX_SPEED_MPS · Δt` that a fix must be from both of its neighbours to
/// count as a jump \[m\] (several times the GPS noise, so ordinary noise never qualifies).
pub const GPS_JUMP_SLACK_M: f64 = 5.0;

/// One row of `inputs.dat`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleInput {
    /// Time \[s\].
    pub t_s: f64,
    /// Speed of the rear-left wheel encoder [m/s].
    pub encoder_speed_mps: f64,
    /// Steering angle α, left positive \[rad\].
    pub steering_rad: f64,
}

/// One tree detected in a laser scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TreeDetection {
    /// Range from the laser \[m\].
    pub range_m: f64,
    /// Bearing in the laser frame, 0…π, π/2 = straight ahead \[rad\].
    pub laser_bearing_rad: f64,
    /// Estimated trunk diameter \[m\] (a possible landmark signature; unused by the filters).
    pub diameter_m: f64,
}

/// All trees detected in one laser scan.
#[derive(Debug, Clone, PartialEq)]
pub struct TreeScan {
    /// Time \[s\].
    pub t_s: f64,
    /// The detections, in file order.
    pub trees: Vec<TreeDetection>,
}

/// One GPS fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsFix {
    /// Time \[s\].
    pub t_s: f64,
    /// East-ish coordinate \[m\], roughly in the vehicle start frame.
    pub x_m: f64,
    /// North-ish coordinate \[m\].
    pub y_m: f64,
}

/// Row counts of a loaded Victoria Park dataset.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct VictoriaLoadStats {
    /// Rows of `inputs.dat`.
    pub input_rows: usize,
    /// Rows of `measurements.dat` (tree detections).
    pub detection_rows: usize,
    /// Rows of `gps.dat`.
    pub gps_rows: usize,
    /// Rows, over all three files, earlier than the row before them (sorted into place).
    pub out_of_order_rows: usize,
}

/// The Victoria Park ASCII data.
#[derive(Debug, Clone, PartialEq)]
pub struct VictoriaDataset {
    /// The directory the files were read from.
    pub dir: PathBuf,
    /// Speed and steering, sorted by time.
    pub inputs: Vec<VehicleInput>,
    /// Tree scans, sorted by time.
    pub scans: Vec<TreeScan>,
    /// GPS fixes, sorted by time.
    pub gps: Vec<GpsFix>,
    /// Row counts.
    pub stats: VictoriaLoadStats,
}

/// The geometry of the ACFR utility car (Guivant & Nebot's vehicle model).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AckermannGeometry {
    /// Distance between the rear and the front axle, L \[m\].
    pub wheelbase_m: f64,
    /// Lateral offset of the speed encoder (rear-left wheel) from the rear-axle centre, H \[m\].
    pub encoder_offset_m: f64,
    /// Laser position in the rear-axle frame (x forward, y left), (a, b) \[m\].
    pub laser_offset_m: [f64; 2],
}

impl Default for AckermannGeometry {
    /// The values published with the dataset: L = 2.83 m, H = 0.76 m, laser (3.78, 0.50) m.
    fn default() -> Self {
        Self { wheelbase_m: 2.83, encoder_offset_m: 0.76, laser_offset_m: [3.78, 0.50] }
    }
}

impl AckermannGeometry {
    /// The velocity of the rear-axle centre for one input:
    /// `vc = ve / (1 − tan(α)·H/L)`, `ω = vc·tan(α)/L`.
    pub fn centre_velocity(&self, input: &VehicleInput) -> VelocityControl {
        let tan_alpha = input.steering_rad.tan();
        let v_mps = input.encoder_speed_mps / (1.0 - tan_alpha * self.encoder_offset_m / self.wheelbase_m);
        VelocityControl { v_mps, omega_radps: v_mps * tan_alpha / self.wheelbase_m }
    }

    /// Range and bearing of a detected tree from the rear-axle centre, in the rear-axle frame
    /// (see the [module documentation](self) for the approximation this implies).
    pub fn laser_to_vehicle(&self, tree: &TreeDetection) -> RangeBearing {
        let bearing_rad = tree.laser_bearing_rad - FRAC_PI_2;
        let x_m = self.laser_offset_m[0] + tree.range_m * bearing_rad.cos();
        let y_m = self.laser_offset_m[1] + tree.range_m * bearing_rad.sin();
        RangeBearing { range_m: x_m.hypot(y_m), bearing_rad: y_m.atan2(x_m) }
    }
}

impl VictoriaDataset {
    /// Reads `inputs.dat`, `measurements.dat` and `gps.dat` from `dir`.
    pub fn load(dir: &Path) -> Result<Self, DatasetError> {
        Self::load_from(dir, &Disk)
    }

    /// [`Self::load`], reading the files from `source`.
    pub fn load_from(dir: &Path, source: &dyn FileSource) -> Result<Self, DatasetError> {
        let mut stats = VictoriaLoadStats::default();

        let path = dir.join("inputs.dat");
        let mut rows =
            read_rows(source, &path, ["time [s]", "speed [m/s]", "steering [rad]"], "speed and steering")?;
        for row in &rows {
            if row.values[2].abs() >= MAX_STEERING_RAD {
                return Err(DatasetError::Malformed {
                    path,
                    line: row.line,
                    reason: format!("steering {} rad is beyond ±{MAX_STEERING_RAD} rad", row.values[2]),
                });
            }
        }
        stats.input_rows = rows.len();
        stats.out_of_order_rows += sort_by_time(&mut rows);
        let inputs: Vec<VehicleInput> = rows
            .iter()
            .map(|r| VehicleInput {
                t_s: r.values[0],
                encoder_speed_mps: r.values[1],
                steering_rad: r.values[2],
            })
            .collect();
        if inputs.is_empty() {
            return Err(DatasetError::Invalid { path, reason: "no input rows".into() });
        }

        let path = dir.join("measurements.dat");
        let mut rows = read_rows(
            source,
            &path,
            ["time [s]", "range [m]", "laser bearing [rad]", "diameter [m]"],
            "tree detections",
        )?;
        for row in &rows {
            let [_, range_m, bearing_rad, diameter_m] = row.values;
            let reason = if range_m < 0.0 {
                Some(format!("negative range {range_m} m"))
            } else if !(0.0..=PI).contains(&bearing_rad) {
                Some(format!("laser bearing {bearing_rad} rad is outside [0, π]"))
            } else if diameter_m < 0.0 {
                Some(format!("negative diameter {diameter_m} m"))
            } else {
                None
            };
            if let Some(reason) = reason {
                return Err(DatasetError::Malformed { path, line: row.line, reason });
            }
        }
        stats.detection_rows = rows.len();
        stats.out_of_order_rows += sort_by_time(&mut rows);
        let mut scans: Vec<TreeScan> = Vec::new();
        for row in &rows {
            let [t_s, range_m, laser_bearing_rad, diameter_m] = row.values;
            let tree = TreeDetection { range_m, laser_bearing_rad, diameter_m };
            match scans.last_mut() {
                Some(scan) if scan.t_s == t_s => scan.trees.push(tree),
                _ => scans.push(TreeScan { t_s, trees: vec![tree] }),
            }
        }

        let path = dir.join("gps.dat");
        let mut rows =
            read_rows(source, &path, ["time [s]", "x [m]", "y [m]"], "GPS fixes (the reference trajectory)")?;
        stats.gps_rows = rows.len();
        stats.out_of_order_rows += sort_by_time(&mut rows);
        let gps =
            rows.iter().map(|r| GpsFix { t_s: r.values[0], x_m: r.values[1], y_m: r.values[2] }).collect();

        Ok(Self { dir: dir.to_path_buf(), inputs, scans, gps, stats })
    }

    /// Indices into [`Self::gps`] of the fixes that are *jumps*: farther from both the fix
    /// before and the fix after it than the car could have driven in between
    /// (`GPS_MAX_SPEED_MPS · Δt + GPS_JUMP_SLACK_M`). The data README warns that the GPS jumps
    /// in places; in the full log exactly one fix qualifies (t = 1223.3 s, 140 m off the
    /// track), and left in it would carry 40 % of a 2.5 m ATE's squared error alone.
    pub fn gps_jumps(&self) -> Vec<usize> {
        let reach_exceeded = |a: &GpsFix, b: &GpsFix| {
            (b.x_m - a.x_m).hypot(b.y_m - a.y_m)
                > GPS_MAX_SPEED_MPS * (b.t_s - a.t_s).abs() + GPS_JUMP_SLACK_M
        };
        (1..self.gps.len().saturating_sub(1))
            .filter(|&i| {
                reach_exceeded(&self.gps[i - 1], &self.gps[i])
                    && reach_exceeded(&self.gps[i], &self.gps[i + 1])
            })
            .collect()
    }

    /// The time-ordered replay stream: one [`ReplayEvent::Control`] per input (rear-axle
    /// centre velocity) and one [`ReplayEvent::Scan`] per laser scan (anonymous observations
    /// from the rear-axle centre).
    pub fn events(&self, geometry: &AckermannGeometry) -> Vec<ReplayEvent> {
        let controls = self
            .inputs
            .iter()
            .map(|i| ReplayEvent::Control { t_s: i.t_s, control: geometry.centre_velocity(i) })
            .collect();
        let scans = self
            .scans
            .iter()
            .map(|s| ReplayEvent::Scan {
                t_s: s.t_s,
                observations: s
                    .trees
                    .iter()
                    .map(|t| Observation { z: geometry.laser_to_vehicle(t), id: None })
                    .collect(),
            })
            .collect();
        merge_events(controls, scans)
    }
}
