//! Robot trajectories as the server saw them, sans-IO: `GET /api/v1/robots/{id}/trajectory`.
//!
//! The core appends a robot's pose to its [`TrajectoryLog`] whenever it takes a newer pose
//! (see [`crate::core`]) and the pose moved at least [`MIN_STEP_M`] or turned at least
//! [`MIN_TURN_RAD`] since the last recorded point; points are ordered by the robot's own clock
//! (`stamp_s`), and a pose whose stamp is not after the last point's is not recorded. A new
//! epoch (an agent restarted without its state, in `Estimate` mode a new map frame) starts a
//! new log.
//!
//! Memory is bounded: the log keeps at most [`MAX_POINTS`] points per robot in sealed chunks of
//! [`CHUNK_POINTS`] shared by `Arc`, so a fleet's trajectories reach a fixed size early in a
//! long run and the response of one robot is bounded too. A full log thins its past instead
//! of forgetting it: every chunk has a level (its points are every 2^level-th recorded point),
//! and when the log is over budget the two oldest adjacent chunks of equal level become one
//! chunk of the next level, holding every other point of the pair. Levels therefore never
//! increase from old to new, like the digits of a binary counter: the newest points stay at full
//! resolution, and a log holds the whole run with a spacing that doubles with age (a run of
//! `n` recorded points keeps about `log2(n / MAX_POINTS)` levels). A map version holds a
//! [`TrajectorySnapshot`] per robot, which shares the sealed chunks and copies only the open
//! tail, and only when the robot moved.
//!
//! Points are in the robot's own map frame; [`TrajectoryView::new`] maps them into the world
//! frame with `world_from_robot` when the robot is aligned (always, in `Known` mode).

use std::collections::VecDeque;
use std::sync::Arc;

use fleetmap_slam::geometry::Pose2;
use serde::Serialize;

/// Points per sealed chunk.
pub const CHUNK_POINTS: usize = 64;
/// Most points kept per robot (32 KiB; older points are thinned beyond, see the module docs).
/// 1,024 points keep the latest ~512 at full resolution (25 m of path at [`MIN_STEP_M`]).
pub const MAX_POINTS: usize = 16 * CHUNK_POINTS;
/// Least translation between two recorded points \[m\].
pub const MIN_STEP_M: f64 = 0.05;
/// Least rotation between two recorded points \[rad\].
pub const MIN_TURN_RAD: f64 = 0.05;

/// One recorded pose: `[stamp_s, x_m, y_m, theta_rad]`, the stamp on the robot's clock.
pub type TrajectoryPoint = [f64; 4];

/// One robot's recorded poses. See the [module docs](self).
#[derive(Debug, Clone, Default)]
pub struct TrajectoryLog {
    /// Full chunks, oldest first, each with its level (see the module docs).
    sealed: VecDeque<(u32, Arc<[TrajectoryPoint]>)>,
    open: Vec<TrajectoryPoint>,
    /// Recorded points no longer held (thinned out, or dropped as a last resort).
    dropped: u64,
    /// The snapshot of the current content, until the next change.
    snapshot: Option<Arc<TrajectorySnapshot>>,
}

impl TrajectoryLog {
    /// Records `pose` (`[x_m, y_m, theta_rad]`) at robot time `stamp_s` if it is later than the
    /// last point and far enough from it; returns whether it was recorded.
    pub fn record(&mut self, stamp_s: f64, pose: [f64; 3]) -> bool {
        let [x, y, theta] = pose;
        if !(stamp_s.is_finite() && x.is_finite() && y.is_finite() && theta.is_finite()) {
            return false;
        }
        if let Some(&[t, lx, ly, ltheta]) = self.last() {
            let turn = fleetmap_slam::geometry::wrap_angle(theta - ltheta).abs();
            if stamp_s <= t || ((x - lx).hypot(y - ly) < MIN_STEP_M && turn < MIN_TURN_RAD) {
                return false;
            }
        }
        self.open.push([stamp_s, x, y, theta]);
        if self.open.len() == CHUNK_POINTS {
            self.sealed.push_back((0, Arc::from(std::mem::take(&mut self.open))));
            if self.sealed.len() * CHUNK_POINTS > MAX_POINTS {
                self.thin();
            }
        }
        self.snapshot = None;
        true
    }

    /// Merges the oldest adjacent pair of sealed chunks of equal level into one chunk of the
    /// next level (every other point of the pair), or, if no two adjacent levels are equal
    /// (only possible past 2^(MAX_POINTS / CHUNK_POINTS) chunks' worth of points), drops the
    /// oldest chunk.
    fn thin(&mut self) {
        let pair = (1..self.sealed.len()).find(|&i| self.sealed[i - 1].0 == self.sealed[i].0);
        let Some(i) = pair else {
            self.sealed.pop_front();
            self.dropped += CHUNK_POINTS as u64;
            return;
        };
        let (level, newer) = self.sealed.remove(i).expect("index from the search");
        let older = &self.sealed[i - 1].1;
        let merged: Arc<[TrajectoryPoint]> = older.iter().chain(newer.iter()).step_by(2).copied().collect();
        self.dropped += (older.len() + newer.len() - merged.len()) as u64;
        self.sealed[i - 1] = (level + 1, merged);
    }

    /// Forgets every point (a new epoch).
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    fn last(&self) -> Option<&TrajectoryPoint> {
        self.open.last().or_else(|| self.sealed.back().and_then(|(_, c)| c.last()))
    }

    /// The current content, shared until the next recorded point.
    pub fn snapshot(&mut self) -> Arc<TrajectorySnapshot> {
        let sealed = &self.sealed;
        let open = &self.open;
        let dropped = self.dropped;
        self.snapshot
            .get_or_insert_with(|| {
                let mut chunks: Vec<Arc<[TrajectoryPoint]>> = sealed.iter().map(|(_, c)| c.clone()).collect();
                if !open.is_empty() {
                    chunks.push(Arc::from(open.as_slice()));
                }
                Arc::new(TrajectorySnapshot { chunks, dropped })
            })
            .clone()
    }
}

/// An immutable copy of a [`TrajectoryLog`], held by a map version.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrajectorySnapshot {
    chunks: Vec<Arc<[TrajectoryPoint]>>,
    /// Recorded points the log no longer holds (thinned out by its memory bound).
    pub dropped: u64,
}

impl TrajectorySnapshot {
    /// Every point, oldest first.
    pub fn points(&self) -> impl Iterator<Item = &TrajectoryPoint> {
        self.chunks.iter().flat_map(|c| c.iter())
    }

    /// The points with a stamp after `since_s` (all with `None`), oldest first.
    pub fn since(&self, since_s: Option<f64>) -> impl Iterator<Item = &TrajectoryPoint> {
        // Chunks are in stamp order: skip whole chunks that end before `since_s`.
        let first =
            since_s.map_or(0, |t| self.chunks.partition_point(|c| c.last().is_some_and(|p| p[0] <= t)));
        self.chunks[first..].iter().flat_map(|c| c.iter()).filter(move |p| since_s.is_none_or(|t| p[0] > t))
    }
}

/// The body of `GET /api/v1/robots/{id}/trajectory`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct TrajectoryView {
    /// Robot id.
    pub robot: String,
    /// The map version the trajectory was read from.
    pub version: u64,
    /// The frame of the points: `"world"` if the robot is aligned, else its own id.
    pub frame: String,
    /// The `since` asked for (robot clock, s), `null` for all.
    pub since_s: Option<f64>,
    /// `[stamp_s, x_m, y_m, theta_rad]` per point, oldest first.
    #[schema(value_type = Vec<Vec<f64>>)]
    pub points: Vec<TrajectoryPoint>,
    /// Whether older points were thinned out by the memory bound ([`MAX_POINTS`]): the older
    /// part of `points` is then sparser than the newer.
    pub truncated: bool,
}

impl TrajectoryView {
    /// The points of `snapshot` after `since_s`, mapped by `world_from_robot` if the robot is
    /// aligned (`None`: left in the robot's frame, named by `robot`).
    pub fn new(
        robot: &str,
        version: u64,
        snapshot: &TrajectorySnapshot,
        since_s: Option<f64>,
        world_from_robot: Option<Pose2>,
    ) -> Self {
        // The identity (every robot in `Known` mode) leaves the points bit-exact.
        let transform = world_from_robot.filter(|w| *w != Pose2::identity());
        let points = snapshot
            .since(since_s)
            .map(|&[t, x, y, theta]| match transform {
                Some(w) => {
                    let p = w.compose(&Pose2::new(x, y, theta));
                    [t, p.x, p.y, p.theta]
                }
                None => [t, x, y, theta],
            })
            .collect();
        Self {
            robot: robot.to_owned(),
            version,
            frame: if world_from_robot.is_some() { "world".to_owned() } else { robot.to_owned() },
            since_s,
            points,
            truncated: snapshot.dropped > 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_only_later_and_distinct_poses() {
        let mut log = TrajectoryLog::default();
        assert!(log.record(1.0, [0.0, 0.0, 0.0]));
        assert!(!log.record(2.0, [0.01, 0.0, 0.0]), "moved 1 cm");
        assert!(log.record(2.0, [0.0, 0.0, 0.1]), "turned 0.1 rad");
        assert!(!log.record(1.5, [5.0, 0.0, 0.0]), "earlier stamp");
        assert!(!log.record(3.0, [f64::NAN, 0.0, 0.0]));
        assert!(log.record(3.0, [1.0, 0.0, 0.1]));
        let stamps: Vec<f64> = log.snapshot().points().map(|p| p[0]).collect();
        assert_eq!(stamps, [1.0, 2.0, 3.0]);
    }

    fn walk(log: &mut TrajectoryLog, n: usize) {
        for i in 0..n {
            assert!(log.record(i as f64, [i as f64, 0.0, 0.0]));
        }
    }

    #[test]
    fn since_filters_across_chunks_and_memory_is_bounded() {
        let mut log = TrajectoryLog::default();
        walk(&mut log, 3 * CHUNK_POINTS + 5);
        let snapshot = log.snapshot();
        let since: Vec<f64> = snapshot.since(Some(130.0)).map(|p| p[0]).collect();
        let expected: Vec<f64> = (131..3 * CHUNK_POINTS + 5).map(|i| i as f64).collect();
        assert_eq!(since, expected);
        assert_eq!(snapshot.since(None).count(), 3 * CHUNK_POINTS + 5);
        assert_eq!(snapshot.since(Some(1e9)).count(), 0);
        assert!(Arc::ptr_eq(&snapshot, &log.snapshot()), "unchanged log: same snapshot");

        let mut log = TrajectoryLog::default();
        walk(&mut log, MAX_POINTS);
        assert_eq!((log.snapshot().points().count(), log.snapshot().dropped), (MAX_POINTS, 0));
        log.clear();
        assert_eq!(log.snapshot().points().count(), 0);
    }

    #[test]
    fn a_full_log_thins_its_past_and_keeps_the_whole_run() {
        for recorded in
            [MAX_POINTS + CHUNK_POINTS, MAX_POINTS + CHUNK_POINTS + 1, 7 * MAX_POINTS + 13, 300 * MAX_POINTS]
        {
            let mut log = TrajectoryLog::default();
            walk(&mut log, recorded);
            let snapshot = log.snapshot();
            let stamps: Vec<f64> = snapshot.points().map(|p| p[0]).collect();
            assert!(stamps.len() <= MAX_POINTS + CHUNK_POINTS, "{recorded}: {} points held", stamps.len());
            assert_eq!(
                stamps.len() as u64 + snapshot.dropped,
                recorded as u64,
                "{recorded}: every point counted"
            );
            assert_eq!(stamps[0], 0.0, "{recorded}: the start of the run is kept");
            // The newest sealed chunk and the open tail are at full resolution.
            let newest = recorded - (recorded % CHUNK_POINTS) - CHUNK_POINTS;
            let tail: Vec<f64> = (newest..recorded).map(|i| i as f64).collect();
            assert_eq!(stamps[stamps.len() - tail.len()..], tail[..], "{recorded}");
            // The spacing never grows from old to new, and only by powers of two.
            let gaps: Vec<f64> = stamps.windows(2).map(|w| w[1] - w[0]).collect();
            assert!(gaps.windows(2).all(|g| g[1] <= g[0]), "{recorded}: spacing grows towards the present");
            assert!(gaps.iter().all(|g| (g.log2().fract()).abs() < 1e-12), "{recorded}: {gaps:?}");
            assert!(snapshot.dropped > 0);
            let view = TrajectoryView::new("r1", 1, &snapshot, None, None);
            assert!(view.truncated);
        }
    }

    #[test]
    fn view_maps_aligned_robots_into_the_world() {
        let mut log = TrajectoryLog::default();
        log.record(1.0, [1.0, 0.0, 0.0]);
        log.record(2.0, [2.0, 0.0, 0.5]);
        let world_from_robot = Pose2::new(10.0, 0.0, std::f64::consts::FRAC_PI_2);
        let view = TrajectoryView::new("r1", 4, &log.snapshot(), Some(1.0), Some(world_from_robot));
        assert_eq!(view.frame, "world");
        assert_eq!(view.points.len(), 1);
        let [t, x, y, theta] = view.points[0];
        assert_eq!(t, 2.0);
        assert!((x - 10.0).abs() < 1e-12 && (y - 2.0).abs() < 1e-12);
        assert!((theta - 0.5 - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let identity = TrajectoryView::new("r1", 4, &log.snapshot(), None, Some(Pose2::identity()));
        assert_eq!((identity.frame.as_str(), identity.points[1]), ("world", [2.0, 2.0, 0.0, 0.5]));
        let own = TrajectoryView::new("r1", 4, &log.snapshot(), None, None);
        assert_eq!((own.frame.as_str(), own.points.len(), own.truncated), ("r1", 2, false));
        assert_eq!(own.points[1], [2.0, 2.0, 0.0, 0.5]);
    }
}
