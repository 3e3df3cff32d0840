//! Shared pieces of the dataset loaders: line-numbered parsing of whitespace-separated
//! numeric tables, the typed load error, time-stamped pose tracks with interpolation, and the
//! replay event stream that every loader produces.

use fleetmap_slam::{Observation, Pose2, VelocityControl, wrap_angle};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Why a dataset could not be loaded. Every variant names the file; parse errors also name
/// the (1-based, physical) line, so a user can open the file at the offending line.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A required file does not exist.
    #[error("{}: missing file ({what})", path.display())]
    Missing {
        /// The file that was looked for.
        path: PathBuf,
        /// What it would have provided.
        what: String,
    },
    /// A file exists but could not be read.
    #[error("{}: cannot read: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// One line of a file is malformed: wrong column count, not a number, not finite, or a
    /// value outside its domain. Loading stops at the first such line.
    #[error("{}:{line}: {reason}", path.display())]
    Malformed {
        /// The file.
        path: PathBuf,
        /// 1-based line number in the file, header lines included.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The file parsed but is unusable as a whole (no data rows, robot out of range, ...).
    #[error("{}: {reason}", path.display())]
    Invalid {
        /// The file (or directory).
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

impl DatasetError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            DatasetError::Missing { path, .. }
            | DatasetError::Io { path, .. }
            | DatasetError::Malformed { path, .. }
            | DatasetError::Invalid { path, .. } => path,
        }
    }

    /// The 1-based line number, for [`DatasetError::Malformed`].
    pub fn line(&self) -> Option<usize> {
        match self {
            DatasetError::Malformed { line, .. } => Some(*line),
            _ => None,
        }
    }
}

/// One data row of a numeric table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row<const N: usize> {
    /// 1-based line number in the file.
    pub line: usize,
    /// The row's values, all finite.
    pub values: [f64; N],
}

/// Where the loaders read their files from: [`Disk`], or [`MemoryFiles`] (tests, fuzzing).
/// Only the bytes come from the source; parsing, validation and error messages are the same.
pub trait FileSource {
    /// The whole content of `path`, or `Ok(None)` if there is no such file.
    fn read(&self, path: &Path) -> std::io::Result<Option<Cow<'_, [u8]>>>;
}

/// The file system.
#[derive(Debug, Clone, Copy, Default)]
pub struct Disk;

impl FileSource for Disk {
    fn read(&self, path: &Path) -> std::io::Result<Option<Cow<'_, [u8]>>> {
        match std::fs::read(path) {
            Ok(bytes) => Ok(Some(Cow::Owned(bytes))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }
}

/// Files held in memory, by path; a path not in the map does not exist.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct MemoryFiles(pub BTreeMap<PathBuf, Vec<u8>>);

impl FileSource for MemoryFiles {
    fn read(&self, path: &Path) -> std::io::Result<Option<Cow<'_, [u8]>>> {
        Ok(self.0.get(path).map(|bytes| Cow::Borrowed(bytes.as_slice())))
    }
}

/// Reads `path` from `source`: [`DatasetError::Missing`] (saying `what` the file is for) if
/// it does not exist, [`DatasetError::Io`] if it cannot be read.
pub fn read_file<'s>(
    source: &'s dyn FileSource,
    path: &Path,
    what: &str,
) -> Result<Cow<'s, [u8]>, DatasetError> {
    match source.read(path) {
        Ok(Some(bytes)) => Ok(bytes),
        Ok(None) => Err(DatasetError::Missing { path: path.to_path_buf(), what: what.to_string() }),
        Err(source) => Err(DatasetError::Io { path: path.to_path_buf(), source }),
    }
}

/// Reads a whitespace-separated (tabs and/or spaces) numeric table with exactly `N` columns
/// named `columns` (the names appear in error messages) from `source`.
///
/// Lines whose first non-blank character is `#` are comments (MR.CLAM has 4 header lines),
/// blank lines are skipped, LF and CRLF line ends are both accepted. The first malformed line
/// (wrong column count, a token that is not a number, NaN or ±∞, invalid UTF-8) stops the
/// read with [`DatasetError::Malformed`]. `what` says what the file is for, for the message
/// when it is missing.
pub fn read_rows<const N: usize>(
    source: &dyn FileSource,
    path: &Path,
    columns: [&str; N],
    what: &str,
) -> Result<Vec<Row<N>>, DatasetError> {
    parse_rows(path, &read_file(source, path, what)?, columns)
}

/// [`read_rows`] of a file that may be absent: `Ok(None)` if `source` has no `path`.
pub fn read_optional_rows<const N: usize>(
    source: &dyn FileSource,
    path: &Path,
    columns: [&str; N],
) -> Result<Option<Vec<Row<N>>>, DatasetError> {
    match source.read(path) {
        Ok(None) => Ok(None),
        Ok(Some(bytes)) => parse_rows(path, &bytes, columns).map(Some),
        Err(source) => Err(DatasetError::Io { path: path.to_path_buf(), source }),
    }
}

/// Parses the content `bytes` of the table `path` (see [`read_rows`]; `path` is only named
/// in errors).
fn parse_rows<const N: usize>(
    path: &Path,
    bytes: &[u8],
    columns: [&str; N],
) -> Result<Vec<Row<N>>, DatasetError> {
    let malformed =
        |line: usize, reason: String| DatasetError::Malformed { path: path.to_path_buf(), line, reason };
    let mut rows = Vec::with_capacity(bytes.len() / (12 * N).max(1));
    for (index, raw) in bytes.split(|&b| b == b'\n').enumerate() {
        let line = index + 1;
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        let text = std::str::from_utf8(raw).map_err(|_| malformed(line, "not valid UTF-8".into()))?;
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            continue;
        }
        let mut values = [0.0; N];
        let mut count = 0;
        for token in text.split_ascii_whitespace() {
            if count < N {
                values[count] =
                    parse_value(token, count, &columns).map_err(|reason| malformed(line, reason))?;
            }
            count += 1;
        }
        if count != N {
            return Err(malformed(
                line,
                format!("expected {N} columns ({}), found {count}", columns.join(", ")),
            ));
        }
        rows.push(Row { line, values });
    }
    Ok(rows)
}

fn parse_value(token: &str, column: usize, names: &[&str]) -> Result<f64, String> {
    let name = names.get(column).copied().unwrap_or("?");
    let value: f64 =
        token.parse().map_err(|_| format!("column {} ({name}): {token:?} is not a number", column + 1))?;
    if !value.is_finite() {
        return Err(format!("column {} ({name}): non-finite value {token:?}", column + 1));
    }
    Ok(value)
}

/// Reads a column that holds a non-negative integer id (subject, barcode), or explains why not.
pub fn integer_id(value: f64, name: &str) -> Result<u32, String> {
    if value.fract() == 0.0 && (0.0..=f64::from(u32::MAX)).contains(&value) {
        Ok(value as u32)
    } else {
        Err(format!("{name} {value} is not a non-negative integer"))
    }
}

/// Sorts rows by their first column (time) with a stable sort, so rows with equal times keep
/// their file order. Returns how many rows were not in non-decreasing order in the file.
pub fn sort_by_time<const N: usize>(rows: &mut [Row<N>]) -> usize {
    let out_of_order = rows.windows(2).filter(|w| w[1].values[0] < w[0].values[0]).count();
    if out_of_order > 0 {
        rows.sort_by(|a, b| a.values[0].total_cmp(&b.values[0]));
    }
    out_of_order
}

/// A pose at a time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    /// Time \[s\] (the dataset's clock).
    pub t_s: f64,
    /// The pose, `world_from_robot`.
    pub pose: Pose2,
}

/// A time-ordered sequence of poses (ground truth, or an estimated trajectory) that can be
/// queried at any time in its span.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseTrack {
    samples: Vec<TimedPose>,
}

impl PoseTrack {
    /// Builds a track; the samples are sorted by time (stable).
    pub fn new(mut samples: Vec<TimedPose>) -> Self {
        samples.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
        Self { samples }
    }

    /// The samples, in time order.
    pub fn samples(&self) -> &[TimedPose] {
        &self.samples
    }

    /// Number of samples.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// Whether the track has no samples.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Time of the first sample \[s\].
    pub fn start_s(&self) -> Option<f64> {
        self.samples.first().map(|s| s.t_s)
    }

    /// Time of the last sample \[s\].
    pub fn end_s(&self) -> Option<f64> {
        self.samples.last().map(|s| s.t_s)
    }

    /// The pose at `t_s`, linearly interpolated between the two samples around it (position
    /// linearly, heading along the shorter arc). `None` outside the track's span, and inside
    /// a gap longer than `max_gap_s` between samples (Vicon dropouts: interpolating across
    /// them would invent ground truth).
    pub fn interpolate(&self, t_s: f64, max_gap_s: f64) -> Option<Pose2> {
        let after = self.samples.partition_point(|s| s.t_s < t_s);
        let b = self.samples.get(after)?;
        if b.t_s == t_s {
            return Some(b.pose);
        }
        let a = self.samples.get(after.checked_sub(1)?)?;
        let span_s = b.t_s - a.t_s;
        if span_s > max_gap_s {
            return None;
        }
        let f = (t_s - a.t_s) / span_s;
        Some(Pose2::new(
            a.pose.x + f * (b.pose.x - a.pose.x),
            a.pose.y + f * (b.pose.y - a.pose.y),
            a.pose.theta + f * wrap_angle(b.pose.theta - a.pose.theta),
        ))
    }
}

/// One input of a dataset replay, in time order. Both loaders produce this stream, so one
/// replay loop drives the agent for every dataset.
#[derive(Debug, Clone, PartialEq)]
pub enum ReplayEvent {
    /// A new velocity control at the robot reference point, held from `t_s` until the next
    /// control (zero-order hold, as the robots executed their commands).
    Control {
        /// Time \[s\].
        t_s: f64,
        /// The control.
        control: VelocityControl,
    },
    /// All landmark observations taken at `t_s` (one scan), robot frame.
    Scan {
        /// Time \[s\].
        t_s: f64,
        /// The observations (`id: Some` with known correspondences, `None` otherwise).
        observations: Vec<Observation>,
    },
}

impl ReplayEvent {
    /// The event's time \[s\].
    pub fn t_s(&self) -> f64 {
        match self {
            ReplayEvent::Control { t_s, .. } | ReplayEvent::Scan { t_s, .. } => *t_s,
        }
    }
}

/// Merges a time-ordered control stream and a time-ordered scan stream into one stream
/// ordered by time. At equal times the control comes first: it starts at that instant, and a
/// scan at the same instant needs no motion step either way.
pub fn merge_events(controls: Vec<ReplayEvent>, scans: Vec<ReplayEvent>) -> Vec<ReplayEvent> {
    let mut merged = Vec::with_capacity(controls.len() + scans.len());
    let mut controls = controls.into_iter().peekable();
    let mut scans = scans.into_iter().peekable();
    loop {
        let take_control = match (controls.peek(), scans.peek()) {
            (Some(c), Some(s)) => c.t_s() <= s.t_s(),
            (Some(_), None) => true,
            (None, Some(_)) => false,
            (None, None) => break,
        };
        let next = if take_control { controls.next() } else { scans.next() };
        merged.extend(next);
    }
    merged
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_wraps_heading_and_respects_gaps() {
        let track = PoseTrack::new(vec![
            TimedPose { t_s: 1.0, pose: Pose2::new(0.0, 0.0, 3.0) },
            TimedPose { t_s: 0.0, pose: Pose2::new(-1.0, 0.0, 3.0) },
            TimedPose { t_s: 2.0, pose: Pose2::new(2.0, 2.0, -3.0) },
            TimedPose { t_s: 10.0, pose: Pose2::new(0.0, 0.0, 0.0) },
        ]);
        assert_eq!(track.start_s(), Some(0.0));
        assert_eq!(track.interpolate(1.0, 1.0), Some(Pose2::new(0.0, 0.0, 3.0)));
        let mid = track.interpolate(1.5, 1.0).unwrap();
        assert!((mid.x - 1.0).abs() < 1e-12 && (mid.y - 1.0).abs() < 1e-12);
        // Halfway between 3 and −3 rad the short way round is ±π, not 0.
        assert!((mid.theta.abs() - std::f64::consts::PI).abs() < 1e-9, "{}", mid.theta);
        assert!(track.interpolate(-0.1, 1.0).is_none());
        assert!(track.interpolate(10.1, 1.0).is_none());
        assert!(track.interpolate(5.0, 1.0).is_none(), "8 s gap");
        assert!(track.interpolate(5.0, 10.0).is_some());
    }

    #[test]
    fn merge_orders_by_time_controls_first() {
        let c = |t_s| ReplayEvent::Control { t_s, control: VelocityControl::default() };
        let s = |t_s| ReplayEvent::Scan { t_s, observations: Vec::new() };
        let merged = merge_events(vec![c(0.0), c(1.0), c(2.0)], vec![s(1.0), s(1.5), s(3.0)]);
        let kinds: Vec<(f64, bool)> =
            merged.iter().map(|e| (e.t_s(), matches!(e, ReplayEvent::Control { .. }))).collect();
        assert_eq!(
            kinds,
            vec![(0.0, true), (1.0, true), (1.0, false), (1.5, false), (2.0, true), (3.0, false)]
        );
    }
}
