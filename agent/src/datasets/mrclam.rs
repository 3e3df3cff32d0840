//! Loader for the UTIAS Multi-Robot Cooperative Localization and Mapping dataset (MR.CLAM;
//! K. Y. K. Leung, Y. Halpern, T. D. Barfoot, H. H. T. Liu, "The UTIAS multi-robot
//! cooperative localization and mapping dataset", IJRR 30(8), 2011).
//!
//! One dataset is a directory `MRCLAM_DatasetN/` with
//! - `Barcodes.dat`: `subject barcode`. Subjects 1–5 are the robots, 6–20 the landmarks; the
//!   landmark↔barcode assignment differs between datasets, so the file of the same
//!   directory is always used;
//! - `Landmark_Groundtruth.dat`: `subject x[m] y[m] x_std[m] y_std[m]`;
//! - `RobotK_Odometry.dat`: `t[s] v[m/s] ω[rad/s]` — velocity commands;
//! - `RobotK_Measurement.dat`: `t[s] barcode range[m] bearing[rad]` (robot frame, CCW, 0 =
//!   forward). Column 2 is a **barcode**, mapped to a subject through `Barcodes.dat`;
//! - `RobotK_Groundtruth.dat` (dataset 6 only): `t[s] x[m] y[m] θ[rad]` (Vicon, ~60 Hz).
//!
//! All files have 4 `#` header lines, tab- and/or space-separated columns, LF or CRLF line
//! ends; times are Unix epoch seconds. Every file is validated while it is read and the first
//! malformed line stops loading with [`DatasetError::Malformed`] (file + line + reason).
//!
//! Processing decisions:
//! - **Odometry is sorted by time** (stable). Dataset 9, robots 1–4 have one backwards time
//!   step at data line 2; sorting puts that row where its time says it belongs, and
//!   [`MrclamLoadStats::odometry_out_of_order`] counts such rows. Rows with equal times are
//!   kept: the replay turns the first into a zero-length hold, which does nothing.
//! - Measurement rows are sorted the same way, then **grouped into scans**: all landmark rows
//!   sharing one timestamp (the file's value, exactly) form one [`MeasurementScan`].
//! - Rows whose barcode maps to a robot (subjects 1–5) are **robot sightings**, kept in
//!   [`MrclamRobot::robot_sightings`] and out of the scans; rows whose barcode is not in
//!   `Barcodes.dat` (misreads; dataset 8's barcode 61) are dropped and counted per barcode.

use super::common::{
    DatasetError, Disk, FileSource, PoseTrack, ReplayEvent, Row, TimedPose, integer_id, merge_events,
    read_optional_rows, read_rows, sort_by_time,
};
use fleetmap_slam::{LandmarkId, Observation, Pose2, RangeBearing, VelocityControl};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Number of robots in every MR.CLAM dataset; they are subjects `1..=ROBOT_COUNT`.
pub const ROBOT_COUNT: u8 = 5;

/// Whether a subject id denotes a robot (1–5) rather than a landmark (6–20).
pub fn is_robot_subject(subject: u32) -> bool {
    (1..=u32::from(ROBOT_COUNT)).contains(&subject)
}

/// A landmark's surveyed position (Vicon), in the dataset's world frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkTruth {
    /// Subject id (6–20); also the landmark id given to the filters.
    pub subject: u32,
    /// x \[m\].
    pub x_m: f64,
    /// y \[m\].
    pub y_m: f64,
    /// Standard deviation of x over the survey \[m\].
    pub x_std_m: f64,
    /// Standard deviation of y over the survey \[m\].
    pub y_std_m: f64,
}

/// One odometry row: the velocity command issued at `t_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryRow {
    /// Time [s, Unix epoch].
    pub t_s: f64,
    /// The commanded forward speed [m/s] and turn rate [rad/s].
    pub control: VelocityControl,
}

/// One sighting of a landmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkSighting {
    /// Subject id of the landmark (after the barcode lookup).
    pub subject: u32,
    /// Range and bearing in the robot frame.
    pub z: RangeBearing,
}

/// All landmark sightings that share one timestamp.
#[derive(Debug, Clone, PartialEq)]
pub struct MeasurementScan {
    /// Time [s, Unix epoch].
    pub t_s: f64,
    /// The sightings, in file order.
    pub sightings: Vec<LandmarkSighting>,
}

/// A sighting of another robot (inter-robot measurement).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotSighting {
    /// Time [s, Unix epoch].
    pub t_s: f64,
    /// Subject id (= robot number, 1–5) of the robot seen.
    pub subject: u32,
    /// Range and bearing in the observing robot's frame.
    pub z: RangeBearing,
}

/// What loading one robot's files found.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct MrclamLoadStats {
    /// Odometry rows read.
    pub odometry_rows: usize,
    /// Odometry rows whose time was earlier than the row before (sorted into place).
    pub odometry_out_of_order: usize,
    /// Measurement rows read.
    pub measurement_rows: usize,
    /// Measurement rows whose time was earlier than the row before (sorted into place).
    pub measurement_out_of_order: usize,
    /// Rows that are landmark sightings.
    pub landmark_rows: usize,
    /// Rows that are robot sightings.
    pub robot_rows: usize,
    /// Rows dropped because their barcode is not in `Barcodes.dat`.
    pub unknown_barcode_rows: usize,
    /// Dropped rows per unknown barcode.
    pub unknown_barcodes: BTreeMap<u32, usize>,
    /// Ground-truth rows read (0 without a ground-truth file).
    pub ground_truth_rows: usize,
}

/// One robot's data from one MR.CLAM dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct MrclamRobot {
    /// Robot number (1–5).
    pub robot: u8,
    /// Velocity commands, sorted by time.
    pub odometry: Vec<OdometryRow>,
    /// Landmark scans, sorted by time, each non-empty.
    pub scans: Vec<MeasurementScan>,
    /// Sightings of other robots, sorted by time (not used by the single-robot filters).
    pub robot_sightings: Vec<RobotSighting>,
    /// Vicon ground truth of this robot, if the dataset has it (dataset 6).
    pub ground_truth: Option<PoseTrack>,
    /// Row counts and what was dropped.
    pub stats: MrclamLoadStats,
}

impl MrclamRobot {
    /// The time-ordered replay stream: one [`ReplayEvent::Control`] per odometry row and one
    /// [`ReplayEvent::Scan`] per measurement group, observations carrying the landmark's
    /// subject id as a known correspondence.
    pub fn events(&self) -> Vec<ReplayEvent> {
        let controls =
            self.odometry.iter().map(|o| ReplayEvent::Control { t_s: o.t_s, control: o.control }).collect();
        let scans = self
            .scans
            .iter()
            .map(|s| ReplayEvent::Scan {
                t_s: s.t_s,
                observations: s
                    .sightings
                    .iter()
                    .map(|l| Observation { z: l.z, id: Some(l.subject as LandmarkId) })
                    .collect(),
            })
            .collect();
        merge_events(controls, scans)
    }

    /// Time of the first odometry row \[s\].
    pub fn start_s(&self) -> Option<f64> {
        self.odometry.first().map(|o| o.t_s)
    }
}

/// The per-dataset files of one MR.CLAM dataset directory.
#[derive(Debug, Clone, PartialEq)]
pub struct MrclamDataset {
    /// The dataset directory.
    pub dir: PathBuf,
    /// Barcode → subject id, from `Barcodes.dat`.
    pub barcodes: BTreeMap<u32, u32>,
    /// Landmark ground truth, from `Landmark_Groundtruth.dat`, in file order.
    pub landmarks: Vec<LandmarkTruth>,
}

impl MrclamDataset {
    /// Reads `Barcodes.dat` and `Landmark_Groundtruth.dat` of the dataset in `dir`.
    pub fn load(dir: &Path) -> Result<Self, DatasetError> {
        Self::load_from(dir, &Disk)
    }

    /// [`Self::load`], reading the files from `source`.
    pub fn load_from(dir: &Path, source: &dyn FileSource) -> Result<Self, DatasetError> {
        let barcodes = read_barcodes(source, &dir.join("Barcodes.dat"))?;
        let landmarks = read_landmarks(source, &dir.join("Landmark_Groundtruth.dat"))?;
        Ok(Self { dir: dir.to_path_buf(), barcodes, landmarks })
    }

    /// The dataset's name: its directory's last component (e.g. `MRCLAM_Dataset6`).
    pub fn name(&self) -> String {
        self.dir
            .file_name()
            .map_or_else(|| self.dir.display().to_string(), |n| n.to_string_lossy().into_owned())
    }

    /// The subject a barcode stands for in this dataset.
    pub fn subject_of_barcode(&self, barcode: u32) -> Option<u32> {
        self.barcodes.get(&barcode).copied()
    }

    /// The surveyed position of landmark `subject`.
    pub fn landmark(&self, subject: u32) -> Option<&LandmarkTruth> {
        self.landmarks.iter().find(|l| l.subject == subject)
    }

    /// Path of one of robot `robot`'s files: `kind` is `Odometry`, `Measurement` or
    /// `Groundtruth`.
    pub fn robot_file(&self, robot: u8, kind: &str) -> PathBuf {
        self.dir.join(format!("Robot{robot}_{kind}.dat"))
    }

    /// Reads robot `robot`'s odometry, measurements and (if present) ground truth.
    pub fn load_robot(&self, robot: u8) -> Result<MrclamRobot, DatasetError> {
        self.load_robot_from(robot, &Disk)
    }

    /// [`Self::load_robot`], reading the files from `source`.
    pub fn load_robot_from(&self, robot: u8, source: &dyn FileSource) -> Result<MrclamRobot, DatasetError> {
        if !(1..=ROBOT_COUNT).contains(&robot) {
            return Err(DatasetError::Invalid {
                path: self.dir.clone(),
                reason: format!("robot {robot} does not exist (MR.CLAM robots are 1..={ROBOT_COUNT})"),
            });
        }
        let mut stats = MrclamLoadStats::default();

        let path = self.robot_file(robot, "Odometry");
        let mut rows = read_rows(
            source,
            &path,
            ["time [s]", "v [m/s]", "omega [rad/s]"],
            "odometry; MR.CLAM datasets 5 and 8 have none",
        )?;
        stats.odometry_rows = rows.len();
        stats.odometry_out_of_order = sort_by_time(&mut rows);
        let odometry: Vec<OdometryRow> = rows
            .iter()
            .map(|r| OdometryRow {
                t_s: r.values[0],
                control: VelocityControl { v_mps: r.values[1], omega_radps: r.values[2] },
            })
            .collect();
        if odometry.is_empty() {
            return Err(DatasetError::Invalid { path, reason: "no odometry rows".into() });
        }

        let path = self.robot_file(robot, "Measurement");
        let mut rows = read_rows(
            source,
            &path,
            ["time [s]", "barcode", "range [m]", "bearing [rad]"],
            "landmark measurements",
        )?;
        stats.measurement_rows = rows.len();
        stats.measurement_out_of_order = sort_by_time(&mut rows);
        let mut scans: Vec<MeasurementScan> = Vec::new();
        let mut robot_sightings = Vec::new();
        for row in &rows {
            let [t_s, barcode, range_m, bearing_rad] = row.values;
            let malformed =
                |reason: String| DatasetError::Malformed { path: path.clone(), line: row.line, reason };
            let barcode = integer_id(barcode, "barcode").map_err(malformed)?;
            if range_m < 0.0 {
                return Err(malformed(format!("negative range {range_m} m")));
            }
            let z = RangeBearing { range_m, bearing_rad };
            match self.subject_of_barcode(barcode) {
                None => {
                    stats.unknown_barcode_rows += 1;
                    *stats.unknown_barcodes.entry(barcode).or_default() += 1;
                }
                Some(subject) if is_robot_subject(subject) => {
                    stats.robot_rows += 1;
                    robot_sightings.push(RobotSighting { t_s, subject, z });
                }
                Some(subject) => {
                    stats.landmark_rows += 1;
                    let sighting = LandmarkSighting { subject, z };
                    match scans.last_mut() {
                        Some(scan) if scan.t_s == t_s => scan.sightings.push(sighting),
                        _ => scans.push(MeasurementScan { t_s, sightings: vec![sighting] }),
                    }
                }
            }
        }

        let path = self.robot_file(robot, "Groundtruth");
        let columns = ["time [s]", "x [m]", "y [m]", "theta [rad]"];
        let ground_truth = read_optional_rows(source, &path, columns)?.map(|rows| {
            stats.ground_truth_rows = rows.len();
            PoseTrack::new(
                rows.iter()
                    .map(|r| TimedPose {
                        t_s: r.values[0],
                        pose: Pose2::new(r.values[1], r.values[2], r.values[3]),
                    })
                    .collect(),
            )
        });

        Ok(MrclamRobot { robot, odometry, scans, robot_sightings, ground_truth, stats })
    }
}

fn read_barcodes(source: &dyn FileSource, path: &Path) -> Result<BTreeMap<u32, u32>, DatasetError> {
    let rows = read_rows(source, path, ["subject", "barcode"], "barcode → subject table")?;
    let mut barcodes = BTreeMap::new();
    let mut subjects = BTreeMap::new();
    for Row { line, values: [subject, barcode] } in rows {
        let malformed = |reason: String| DatasetError::Malformed { path: path.to_path_buf(), line, reason };
        let subject = integer_id(subject, "subject").map_err(malformed)?;
        let barcode = integer_id(barcode, "barcode").map_err(malformed)?;
        if let Some(first) = barcodes.insert(barcode, subject) {
            return Err(malformed(format!(
                "barcode {barcode} is listed twice (subjects {first} and {subject})"
            )));
        }
        if let Some(first_line) = subjects.insert(subject, line) {
            return Err(malformed(format!("subject {subject} already has a barcode at line {first_line}")));
        }
    }
    if barcodes.is_empty() {
        return Err(DatasetError::Invalid { path: path.to_path_buf(), reason: "no barcode rows".into() });
    }
    Ok(barcodes)
}

fn read_landmarks(source: &dyn FileSource, path: &Path) -> Result<Vec<LandmarkTruth>, DatasetError> {
    let rows = read_rows(
        source,
        path,
        ["subject", "x [m]", "y [m]", "x std [m]", "y std [m]"],
        "landmark ground truth",
    )?;
    let mut landmarks: Vec<LandmarkTruth> = Vec::with_capacity(rows.len());
    for Row { line, values: [subject, x_m, y_m, x_std_m, y_std_m] } in rows {
        let malformed = |reason: String| DatasetError::Malformed { path: path.to_path_buf(), line, reason };
        let subject = integer_id(subject, "subject").map_err(malformed)?;
        if x_std_m < 0.0 || y_std_m < 0.0 {
            return Err(malformed("negative standard deviation".into()));
        }
        if landmarks.iter().any(|l| l.subject == subject) {
            return Err(malformed(format!("landmark {subject} is listed twice")));
        }
        landmarks.push(LandmarkTruth { subject, x_m, y_m, x_std_m, y_std_m });
    }
    Ok(landmarks)
}
