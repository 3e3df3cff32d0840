//! Offline EM refinement of a multi-robot landmark map, the scheme of Thrun, Burgard and Fox,
//! "Probabilistic Algorithms for Mobile Robot Mapping" (IJCAI-01 tutorial, after Dempster et
//! al. 1977; `../shared/seeds/001_…`, "Unknown Data Association: EM"):
//!
//! ```text
//! E-step (localization):        p(s_τ | m, z, u) for every pose, the map held fixed
//! M-step (mapping, known poses): m = argmax_m Σ_τ E[log p(z_τ | s_τ, m)]
//! ```
//!
//! alternated until the map stops changing. Here the pose posterior is Gaussian: each robot's
//! E-step is a Levenberg–Marquardt solve of its trajectory against the fixed landmarks
//! (odometry between consecutive poses, one range-bearing factor per observation), whose
//! normal equations are block-tridiagonal and solved, with every pose's marginal covariance,
//! in O(N) by [`chain`]; robot-robot sightings ([`RobotSighting`]) are factors between two
//! robots' trajectories and, the other robot held, unary on this one's. The M-step re-estimates each landmark from all robots' observations
//! of it at the E-step's mean poses (the linearized expectation: the pose covariance does not
//! move the maximum of a measurement model linear in the landmark). Each step lowers the same
//! cost, `Σ odometry χ² + Σ ρ(measurement χ²)` (ρ: Huber on the whitened residual), so without
//! re-association the objective never rises (a test checks it).
//!
//! # Correspondence
//! The map's landmarks are clusters of *tracks*: a track is one robot's landmark (its own id;
//! every observation of it is the same physical landmark), and which tracks of different
//! robots are one landmark is what the online alignment guessed. The EM's data-association
//! E-step ([`assoc`]) revisits that guess with the smoothed poses: each track, summarized as a
//! position and a covariance that includes its poses' marginal uncertainty, is compared by
//! Mahalanobis distance with every landmark as the *other* robots' tracks place it; it moves
//! to the nearest one that passes a χ² gate unambiguously, stays if its own still passes, and
//! otherwise becomes a landmark of its own. One robot's tracks are distinct landmarks (each
//! joins a different one). Robots are visited in turn and each move is seen by the next robot,
//! so two halves of a duplicated landmark join rather than trade places. Once EM has
//! converged, `assoc::local_search` tries single moves and swaps scored by the objective
//! itself (plus a BIC charge per landmark) with the robot re-localized, which catches what
//! the gated step cannot: a robot whose poses were bent to fit several wrong links.
//!
//! # Sensor calibration
//! With [`EmConfig::calibration`], each robot's range-bearing sensor also gets a calibration
//! ([`SensorCalibration`]: a range offset and a bearing offset), estimated in the M-step from
//! all of the robot's landmark observations at the current poses and map, with a zero-mean
//! Gaussian prior ([`CalibrationPrior`]). This is EM estimating a parameter of the measurement
//! model as well as the map, and what it models is physical: a camera mounted ahead of the
//! robot's centre (range offset) or turned on its mount (bearing offset). On MR.CLAM dataset 6,
//! fitted against Vicon, robot 4's bearings are off by −0.014 rad (1.7 σ of the bearing noise, in every landmark's
//! observations) and the range offsets are −0.02…+0.07 m; left unmodelled, each robot places a
//! landmark a few centimetres off in its own direction, and the objective prefers one landmark
//! per robot to the truth (docs/BENCHMARKS.md). The corrected measurement is
//! `z̃ = (r − a, φ − c)`, linear in `(a, c)`, so the step is an exact weighted
//! least-squares solve (IRLS weights for the Huber loss), and it lowers the objective like the
//! other steps. Robot-robot sightings are left uncorrected: their target is another robot, not
//! a landmark, at another height in the image.
//!
//! # Track offsets
//! With [`EmConfig::track_offsets`], each track `t` (one robot's view of one landmark) gets an
//! offset `b_t ~ N(0, σ_b² I)` in the world frame: its robot's observations see the landmark
//! at `m + b_t`, not at `m`. This is the random-effects model of a measurement error that is
//! systematic per (robot, landmark) pair rather than per observation: a camera that sees a
//! barcoded tube a little off its centre, the same way each time from a similar viewpoint, or
//! a range error that depends on the target. Without it, the hundreds of observations of one
//! track each count as independent evidence of where the landmark is, so two robots' views a
//! few centimetres apart are "certainly" two landmarks: on MR.CLAM dataset 6 the objective
//! charged +28 to +640 χ² units for joining the two halves of one surveyed landmark
//! (docs/BENCHMARKS.md), and the map kept 8 of them twice. With it, a track's information
//! about its landmark is capped near `1/σ_b²`: joining two halves of `k_a` and `k_b` tracks
//! whose points stand `d` apart costs about `k_a k_b / (k_a + k_b) · d² / σ_b²`, what the data
//! say about them once the per-track error is admitted. The M-step fits each landmark and its
//! tracks' offsets jointly (`fit_landmark_with_offsets`); the other steps see each track's
//! landmark at `m + b_t` ([`EmProblem::track_point`]); the prior is a term of the objective
//! ([`Cost::track_offsets`]), which every step still lowers. What the data identify is less
//! than the offsets themselves: their mean per landmark is the landmark, and their mean per
//! robot trades against that robot's whole trajectory, held only by the prior and by the
//! sightings, so the alternation between E- and M-steps converges slowly along it.
//!
//! The gauge (a rigid motion of everything) is fixed by the initial map: each E-step holds the
//! landmarks, each M-step the poses, so neither drifts.

pub mod assoc;
pub mod chain;

use std::collections::BTreeMap;

use std::ops::AddAssign;

use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Vector2, Vector3};

use crate::error::SlamError;
use crate::estimator::RangeBearing;
use crate::geometry::{Pose2, wrap_angle};
use crate::measurement::RangeBearingModel;
use crate::posegraph::linearize_between;
pub use assoc::{AssociationConfig, LocalSearchConfig};
use chain::BlockTridiagonal;

/// A relative-pose measurement between consecutive poses of one robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryFactor {
    /// Pose k+1 in the frame of pose k, as measured.
    pub from_from_to: Pose2,
    /// Its information `(x, y, θ)`, in the frame of pose k+1's error (see
    /// [`crate::posegraph::between_error`]).
    pub information: Matrix3<f64>,
}

/// One range-bearing observation of one of the robot's tracks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackObservation {
    /// Index of the observing pose in [`EmRobot::poses`].
    pub pose: usize,
    /// The robot's own landmark id.
    pub track: u32,
    /// The measurement.
    pub z: RangeBearing,
    /// Its information `(range, bearing)`.
    pub information: Matrix2<f64>,
}

/// One robot's data: a trajectory in the world frame and what it measured along it.
#[derive(Debug, Clone, PartialEq)]
pub struct EmRobot {
    /// `world_from_robot` at each pose time: the initial guess, replaced by the estimate.
    pub poses: Vec<Pose2>,
    /// `odometry[k]` links `poses[k]` to `poses[k + 1]`.
    pub odometry: Vec<OdometryFactor>,
    /// Its landmark observations.
    pub observations: Vec<TrackObservation>,
    /// Its range-bearing sightings of other robots.
    pub sightings: Vec<RobotSighting>,
    /// Its sensor's calibration, applied to every landmark observation
    /// ([`SensorCalibration::correct`]): given, and estimated with [`EmConfig::calibration`].
    pub calibration: SensorCalibration,
}

impl EmRobot {
    /// Observation `o`'s measurement as the robot's calibration corrects it.
    pub fn corrected(&self, o: &TrackObservation) -> RangeBearing {
        self.calibration.correct(&o.z)
    }
}

/// A range-bearing sensor's systematic error: the corrected measurement of a raw `(r, φ)` is
/// `(r − range_offset_m, φ − bearing_offset_rad)`. The default is none.
///
/// There is no scale, of the ranges or of the odometry: together they set the map's scale,
/// and one of them must be held. With the odometry held, a simulated fleet's range scales
/// drifted 2.5 % high in EM's alternation; with the ranges held (the odometry's scale free),
/// MR.CLAM's refined maps came out 1.8–2.6 % larger than the survey instead of 0.8–1.5 %
/// (docs/BENCHMARKS.md). So the odometry keeps the scale.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SensorCalibration {
    /// `a` \[m\]: what the sensor adds to every range.
    pub range_offset_m: f64,
    /// `c` \[rad\]: what it adds to every bearing.
    pub bearing_offset_rad: f64,
}

impl SensorCalibration {
    /// The corrected measurement of `z`.
    pub fn correct(&self, z: &RangeBearing) -> RangeBearing {
        RangeBearing {
            range_m: z.range_m - self.range_offset_m,
            bearing_rad: wrap_angle(z.bearing_rad - self.bearing_offset_rad),
        }
    }

    fn as_vector(&self) -> Vector2<f64> {
        Vector2::new(self.range_offset_m, self.bearing_offset_rad)
    }
}

/// The zero-mean Gaussian prior on each robot's [`SensorCalibration`], as standard deviations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationPrior {
    /// Of the range offset \[m\]. Default 0.1 m.
    pub range_offset_std_m: f64,
    /// Of the bearing offset \[rad\]. Default 0.02 rad (1.1°).
    pub bearing_offset_std_rad: f64,
}

impl Default for CalibrationPrior {
    fn default() -> Self {
        // Loose against what a mounted camera or laser is off by, so the data decide; they only
        // keep the common part of all robots' errors, which odometry alone pins, from wandering.
        Self { range_offset_std_m: 0.1, bearing_offset_std_rad: 0.02 }
    }
}

impl CalibrationPrior {
    fn information(&self) -> Matrix2<f64> {
        Matrix2::new(self.range_offset_std_m.powi(-2), 0.0, 0.0, self.bearing_offset_std_rad.powi(-2))
    }
}

/// One robot's range-bearing measurement of another robot's position: a factor between the
/// two trajectories (the "landmark" is the other robot's pose at that time). With every other
/// robot held, it is a unary factor on either robot's pose, so each E-step stays
/// block-tridiagonal; EM's alternation between robots does the rest.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotSighting {
    /// Index of the observing pose in this robot's [`EmRobot::poses`].
    pub pose: usize,
    /// The robot seen (an index into [`EmProblem::robots`], not this robot).
    pub observed: usize,
    /// Index of the seen robot's pose at that time.
    pub observed_pose: usize,
    /// The measurement, in the observer's body frame.
    pub z: RangeBearing,
    /// Its information `(range, bearing)`.
    pub information: Matrix2<f64>,
}

/// A track: robot index in [`EmProblem::robots`] and the robot's landmark id.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct TrackKey {
    /// Robot index.
    pub robot: usize,
    /// Its own landmark id.
    pub track: u32,
}

/// The whole problem: robots, the merged landmarks, and which landmark each track is.
#[derive(Debug, Clone, PartialEq)]
pub struct EmProblem {
    /// Every robot's data.
    pub robots: Vec<EmRobot>,
    /// Landmark positions in the world frame.
    pub landmarks: Vec<Vector2<f64>>,
    /// Which landmark each observed track is (an index into `landmarks`).
    pub assignment: BTreeMap<TrackKey, usize>,
    /// Each track's offset `b_t` in the world frame: where its robot's observations place its
    /// landmark, relative to the landmark (see [`TrackOffsetPrior`]). A track without an entry
    /// has none; given, and estimated with [`EmConfig::track_offsets`].
    pub track_offsets: BTreeMap<TrackKey, Vector2<f64>>,
}

impl EmProblem {
    /// Where track `key`'s observations place its landmark: the landmark plus the track's
    /// offset.
    pub fn track_point(&self, key: TrackKey) -> Vector2<f64> {
        self.landmarks[self.assignment[&key]] + self.track_offset(key)
    }

    /// The spread of the track offsets, `√(Σ |b_t|² / 2 Σ_l (k_l − 1))` over the landmarks held
    /// by `k_l ≥ 2` tracks: for offsets fitted with their mean removed (as the M-step does), the
    /// maximum-likelihood `σ_b` of an isotropic Gaussian; `None` when no landmark has two tracks.
    pub fn track_offset_spread(&self) -> Option<f64> {
        let mut tracks = vec![0usize; self.landmarks.len()];
        for &l in self.assignment.values() {
            tracks[l] += 1;
        }
        let degrees: usize = tracks.iter().filter(|&&k| k >= 2).map(|k| 2 * (k - 1)).sum();
        let squares: f64 = self
            .assignment
            .iter()
            .filter(|&(_, &l)| tracks[l] >= 2)
            .map(|(&key, _)| self.track_offset(key).norm_squared())
            .sum();
        (degrees > 0).then(|| (squares / degrees as f64).sqrt())
    }

    fn track_offset(&self, key: TrackKey) -> Vector2<f64> {
        self.track_offsets.get(&key).copied().unwrap_or_else(Vector2::zeros)
    }
}

/// The zero-mean isotropic Gaussian prior on every track's offset `b_t ~ N(0, σ_b² I)` (see
/// the module docs, "Track offsets").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackOffsetPrior {
    /// `σ_b` \[m\].
    pub std_m: f64,
}

/// Settings of [`refine`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmConfig {
    /// Most EM iterations (E-step + M-step).
    pub max_iterations: usize,
    /// Most Levenberg–Marquardt iterations of one robot's E-step.
    pub pose_iterations: usize,
    /// Most Gauss–Newton iterations of one landmark's M-step.
    pub landmark_iterations: usize,
    /// Stop when an iteration lowers the objective by less than this fraction (and moved no
    /// track).
    pub relative_tolerance: f64,
    /// Huber threshold on the whitened measurement residual; `None`: plain least squares.
    pub huber_k: Option<f64>,
    /// Re-estimate correspondences every iteration; `None`: keep the given assignment.
    pub association: Option<AssociationConfig>,
    /// Estimate each robot's [`SensorCalibration`] in the M-step, with this prior (its cost is
    /// [`Cost::calibration`]); `None`: keep the given calibrations.
    pub calibration: Option<CalibrationPrior>,
    /// Estimate each track's offset in the M-step, with this prior (its cost is
    /// [`Cost::track_offsets`]); `None`: keep the given offsets.
    pub track_offsets: Option<TrackOffsetPrior>,
}

impl Default for EmConfig {
    fn default() -> Self {
        Self {
            max_iterations: 100,
            pose_iterations: 20,
            landmark_iterations: 10,
            relative_tolerance: 1e-7,
            // The batch reference's robust loss (tools/gtsam_mrclam.py).
            huber_k: Some(1.345),
            association: Some(AssociationConfig::default()),
            calibration: None,
            track_offsets: None,
        }
    }
}

/// The cost terms at one estimate.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Cost {
    /// `Σ eᵀ Ω e` over odometry factors.
    pub odometry: f64,
    /// `Σ ρ(eᵀ Ω e)` over landmark observations.
    pub measurement: f64,
    /// `Σ ρ(eᵀ Ω e)` over robot-robot sightings.
    pub sighting: f64,
    /// `Σ θᵀ P θ` over the robots' calibrations `θ` under the prior `P` (0 without
    /// [`EmConfig::calibration`]).
    pub calibration: f64,
    /// `Σ |b_t|² / σ_b²` over the tracks' offsets (0 without [`EmConfig::track_offsets`]).
    pub track_offsets: f64,
}

impl Cost {
    /// The objective EM lowers.
    pub fn total(&self) -> f64 {
        self.odometry + self.measurement + self.sighting + self.calibration + self.track_offsets
    }
}

/// One EM iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmIteration {
    /// The cost after it.
    pub cost: Cost,
    /// Tracks the correspondence step moved to another landmark.
    pub reassigned: usize,
    /// Landmarks after it.
    pub landmarks: usize,
}

/// What [`refine`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct EmReport {
    /// The cost of the given estimate.
    pub initial: Cost,
    /// Every iteration, in order.
    pub iterations: Vec<EmIteration>,
    /// Whether it stopped on the tolerance (not on `max_iterations`).
    pub converged: bool,
    /// Robots whose trajectory no observation fixes (left as given).
    pub unconstrained_robots: Vec<usize>,
    /// Track moves the local search kept (`assoc::local_search`).
    pub local_search_moves: usize,
}

/// Huber's ρ on a squared whitened residual `s²`, in χ² units (`s²` inside `k`), and the
/// IRLS weight `ρ'(s²)`.
fn robust(squared: f64, huber_k: Option<f64>) -> (f64, f64) {
    match huber_k {
        Some(k) if squared > k * k => {
            let s = squared.sqrt();
            (2.0 * k * s - k * k, k / s)
        }
        _ => (squared, 1.0),
    }
}

/// The model evaluations shared by the steps (its noise is unused: every observation has its
/// own information).
const MODEL: RangeBearingModel = RangeBearingModel { range_std_m: 1.0, bearing_std_rad: 1.0 };

/// `h(x, m) − z` with the bearing wrapped.
fn measurement_error(pose: &Pose2, landmark: &Vector2<f64>, z: &RangeBearing) -> Vector2<f64> {
    -MODEL.innovation(z, &MODEL.predict(pose, landmark))
}

/// The cost of the problem as it stands, under `config`'s loss and calibration prior.
pub fn cost(problem: &EmProblem, config: &EmConfig) -> Cost {
    let huber_k = config.huber_k;
    let mut total = Cost::default();
    for (r, robot) in problem.robots.iter().enumerate() {
        total.odometry += odometry_cost(robot);
        total.measurement += measurement_cost(problem, r, huber_k);
        total.sighting += robot.sightings.iter().map(|s| sighting_cost(problem, r, s, huber_k)).sum::<f64>();
        if let Some(prior) = &config.calibration {
            let theta = robot.calibration.as_vector();
            total.calibration += (theta.transpose() * prior.information() * theta)[0];
        }
    }
    if let Some(prior) = &config.track_offsets {
        total.track_offsets = problem
            .assignment
            .keys()
            .map(|&key| problem.track_offset(key).norm_squared() / (prior.std_m * prior.std_m))
            .sum();
    }
    total
}

/// `ρ(eᵀ Ω e)` of one sighting by robot `observer`.
fn sighting_cost(problem: &EmProblem, observer: usize, s: &RobotSighting, huber_k: Option<f64>) -> f64 {
    let seen = problem.robots[s.observed].poses[s.observed_pose].translation();
    let e = measurement_error(&problem.robots[observer].poses[s.pose], &seen, &s.z);
    robust((e.transpose() * s.information * e)[0], huber_k).0
}

/// The sightings that involve robot `r`, as observer or observed: `(observer, sighting)`.
fn sightings_of(problem: &EmProblem, r: usize) -> impl Iterator<Item = (usize, &RobotSighting)> {
    problem
        .robots
        .iter()
        .enumerate()
        .flat_map(|(q, robot)| robot.sightings.iter().map(move |s| (q, s)))
        .filter(move |(q, s)| *q == r || s.observed == r)
}

/// `Σ ρ(eᵀ Ω e)` over robot `r`'s observations.
fn measurement_cost(problem: &EmProblem, r: usize, huber_k: Option<f64>) -> f64 {
    let robot = &problem.robots[r];
    robot
        .observations
        .iter()
        .map(|o| {
            let landmark = problem.track_point(TrackKey { robot: r, track: o.track });
            let e = measurement_error(&robot.poses[o.pose], &landmark, &robot.corrected(o));
            robust((e.transpose() * o.information * e)[0], huber_k).0
        })
        .sum()
}

fn odometry_cost(robot: &EmRobot) -> f64 {
    robot
        .odometry
        .iter()
        .enumerate()
        .map(|(k, f)| {
            let e = linearize_between(&robot.poses[k], &robot.poses[k + 1], &f.from_from_to).error;
            (e.transpose() * f.information * e)[0]
        })
        .sum()
}

/// Checks shapes and values; an error names the robot and the item.
pub fn validate(problem: &EmProblem) -> Result<(), SlamError> {
    let invalid = |reason: String| SlamError::InvalidParameter { name: "em problem", reason };
    for (r, robot) in problem.robots.iter().enumerate() {
        if robot.poses.is_empty() {
            return Err(invalid(format!("robot {r} has no poses")));
        }
        if robot.odometry.len() + 1 != robot.poses.len() {
            return Err(invalid(format!(
                "robot {r}: {} odometry factors for {} poses (need one fewer)",
                robot.odometry.len(),
                robot.poses.len()
            )));
        }
        if let Some(k) = robot.poses.iter().position(|p| !p.is_finite()) {
            return Err(invalid(format!("robot {r}: pose {k} is not finite")));
        }
        for (k, f) in robot.odometry.iter().enumerate() {
            if !f.from_from_to.is_finite() || f.information.iter().any(|v| !v.is_finite()) {
                return Err(invalid(format!("robot {r}: odometry factor {k} is not finite")));
            }
        }
        for (i, o) in robot.observations.iter().enumerate() {
            if o.pose >= robot.poses.len() {
                return Err(invalid(format!(
                    "robot {r}: observation {i} names pose {} of {}",
                    o.pose,
                    robot.poses.len()
                )));
            }
            if !(o.z.range_m.is_finite() && o.z.bearing_rad.is_finite() && o.z.range_m > 0.0)
                || o.information.iter().any(|v| !v.is_finite())
            {
                return Err(invalid(format!(
                    "robot {r}: observation {i} is not a finite positive range-bearing"
                )));
            }
            match problem.assignment.get(&TrackKey { robot: r, track: o.track }) {
                Some(&l) if l < problem.landmarks.len() => {}
                Some(&l) => {
                    return Err(invalid(format!(
                        "robot {r}: track {} is assigned to landmark {l} of {}",
                        o.track,
                        problem.landmarks.len()
                    )));
                }
                None => {
                    return Err(invalid(format!(
                        "robot {r}: track {} (observation {i}) has no landmark",
                        o.track
                    )));
                }
            }
        }
    }
    for (r, robot) in problem.robots.iter().enumerate() {
        for (i, s) in robot.sightings.iter().enumerate() {
            let seen = problem.robots.get(s.observed).filter(|_| s.observed != r);
            let valid = s.pose < robot.poses.len()
                && seen.is_some_and(|q| s.observed_pose < q.poses.len())
                && s.z.range_m.is_finite()
                && s.z.range_m > 0.0
                && s.z.bearing_rad.is_finite()
                && s.information.iter().all(|v| v.is_finite());
            if !valid {
                return Err(invalid(format!(
                    "robot {r}: sighting {i} (pose {}, of robot {} pose {}) is out of range or not finite",
                    s.pose, s.observed, s.observed_pose
                )));
            }
        }
    }
    if let Some(l) = problem.landmarks.iter().position(|m| !m.iter().all(|v| v.is_finite())) {
        return Err(invalid(format!("landmark {l} is not finite")));
    }
    for (key, offset) in &problem.track_offsets {
        if !problem.assignment.contains_key(key) || !offset.iter().all(|v| v.is_finite()) {
            return Err(invalid(format!(
                "robot {}: the offset of track {} is not finite or names a track without a landmark",
                key.robot, key.track
            )));
        }
    }
    Ok(())
}

/// Runs EM on `problem` in place (see the module docs): its poses, landmarks and assignment
/// become the estimate. Landmarks no track is assigned to are dropped at the end and the
/// assignment renumbered.
pub fn refine(problem: &mut EmProblem, config: &EmConfig) -> Result<EmReport, SlamError> {
    validate(problem)?;
    let initial = cost(problem, config);
    let mut report = EmReport {
        initial,
        iterations: Vec::new(),
        converged: false,
        unconstrained_robots: Vec::new(),
        local_search_moves: 0,
    };
    let mut previous = initial.total();
    // EM with the gated correspondence step until it converges (or `max_iterations`); then,
    // if configured, the objective-scored local search, and after any move it kept EM again
    // without the gated step (which judges tracks one at a time and could undo a move the
    // objective preferred). Each phase has `max_iterations`; the searches `max_moves` in all.
    report.converged = iterate(problem, config, &mut report, &mut previous);
    if let Some(search) = config.association.and_then(|a| a.local_search) {
        let polish = EmConfig { association: None, ..*config };
        while report.local_search_moves < search.max_moves {
            let budget =
                LocalSearchConfig { max_moves: search.max_moves - report.local_search_moves, ..search };
            let moved = assoc::local_search(problem, &budget, config);
            report.local_search_moves += moved;
            if moved == 0 {
                break;
            }
            previous = cost(problem, config).total();
            report.converged = iterate(problem, &polish, &mut report, &mut previous);
        }
    }
    compact(problem);
    Ok(report)
}

/// EM iterations until convergence or `max_iterations`; returns whether it converged.
fn iterate(problem: &mut EmProblem, config: &EmConfig, report: &mut EmReport, previous: &mut f64) -> bool {
    for _ in 0..config.max_iterations {
        let mut marginals = Vec::with_capacity(problem.robots.len());
        report.unconstrained_robots.clear();
        for r in 0..problem.robots.len() {
            let m = localize(problem, r, config);
            if m.is_none() {
                report.unconstrained_robots.push(r);
            }
            marginals.push(m);
        }
        let reassigned = match &config.association {
            Some(association) => assoc::reassociate(problem, &marginals, association, config),
            None => 0,
        };
        map_landmarks(problem, config);
        if let Some(prior) = &config.calibration {
            for r in 0..problem.robots.len() {
                calibrate(problem, r, prior, config.huber_k);
            }
        }
        let cost = cost(problem, config);
        report.iterations.push(EmIteration { cost, reassigned, landmarks: used_landmarks(problem) });
        let decrease = *previous - cost.total();
        *previous = cost.total();
        if reassigned == 0
            && decrease.abs() <= config.relative_tolerance * cost.total().max(f64::MIN_POSITIVE)
        {
            return true;
        }
    }
    false
}

fn used_landmarks(problem: &EmProblem) -> usize {
    let mut used: Vec<usize> = problem.assignment.values().copied().collect();
    used.sort_unstable();
    used.dedup();
    used.len()
}

/// Drops landmarks without tracks and renumbers the assignment in the old order.
fn compact(problem: &mut EmProblem) {
    let mut used = vec![false; problem.landmarks.len()];
    for &l in problem.assignment.values() {
        used[l] = true;
    }
    let mut new_index = vec![usize::MAX; problem.landmarks.len()];
    let mut kept = Vec::new();
    for (l, m) in problem.landmarks.iter().enumerate() {
        if used[l] {
            new_index[l] = kept.len();
            kept.push(*m);
        }
    }
    problem.landmarks = kept;
    for l in problem.assignment.values_mut() {
        *l = new_index[*l];
    }
}

/// The normal equations of robot `r`'s trajectory with the landmarks fixed, and its cost.
fn linearize_robot(
    problem: &EmProblem,
    r: usize,
    huber_k: Option<f64>,
) -> (BlockTridiagonal, Vec<Vector3<f64>>) {
    let robot = &problem.robots[r];
    let n = robot.poses.len();
    let mut h = BlockTridiagonal::zeros(n);
    // −∇(½ cost): the right-hand side of H δ = g.
    let mut g = vec![Vector3::zeros(); n];
    for (k, f) in robot.odometry.iter().enumerate() {
        let lin = linearize_between(&robot.poses[k], &robot.poses[k + 1], &f.from_from_to);
        let (a, b) = (lin.d_error_d_i, lin.d_error_d_j);
        let omega = f.information;
        h.diagonal[k] += a.transpose() * omega * a;
        h.diagonal[k + 1] += b.transpose() * omega * b;
        h.upper[k] += a.transpose() * omega * b;
        g[k] -= a.transpose() * omega * lin.error;
        g[k + 1] -= b.transpose() * omega * lin.error;
    }
    for o in &robot.observations {
        let landmark = problem.track_point(TrackKey { robot: r, track: o.track });
        let pose = &robot.poses[o.pose];
        let Some((h_x, _)) = MODEL.jacobians(pose, &landmark) else { continue };
        let e = measurement_error(pose, &landmark, &robot.corrected(o));
        let (_, w) = robust((e.transpose() * o.information * e)[0], huber_k);
        let omega = o.information * w;
        h.diagonal[o.pose] += h_x.transpose() * omega * h_x;
        g[o.pose] -= h_x.transpose() * omega * e;
    }
    for (q, s) in sightings_of(problem, r) {
        let observer = &problem.robots[q].poses[s.pose];
        let seen = problem.robots[s.observed].poses[s.observed_pose].translation();
        let Some((h_x, h_m)) = MODEL.jacobians(observer, &seen) else { continue };
        let e = measurement_error(observer, &seen, &s.z);
        let (_, w) = robust((e.transpose() * s.information * e)[0], huber_k);
        let omega = s.information * w;
        // As the observer, the factor is on its pose; as the one seen, on its position only.
        let (k, jacobian) = if q == r {
            (s.pose, h_x)
        } else {
            (
                s.observed_pose,
                nalgebra::Matrix2x3::new(h_m[(0, 0)], h_m[(0, 1)], 0.0, h_m[(1, 0)], h_m[(1, 1)], 0.0),
            )
        };
        h.diagonal[k] += jacobian.transpose() * omega * jacobian;
        g[k] -= jacobian.transpose() * omega * e;
    }
    (h, g)
}

fn robot_cost(problem: &EmProblem, r: usize, huber_k: Option<f64>) -> f64 {
    let sightings: f64 = sightings_of(problem, r).map(|(q, s)| sighting_cost(problem, q, s, huber_k)).sum();
    odometry_cost(&problem.robots[r]) + measurement_cost(problem, r, huber_k) + sightings
}

/// The E-step for robot `r`: Levenberg–Marquardt on its poses against the fixed landmarks
/// (steps that raise its cost are refused, so it never does). Returns every pose's marginal
/// covariance at the result, or `None` (and the poses untouched) when the observations do not
/// fix the trajectory.
fn localize(problem: &mut EmProblem, r: usize, config: &EmConfig) -> Option<Vec<Matrix3<f64>>> {
    // One linearization per point the poses reach: it gives the next step and, at the end,
    // the marginals at the result.
    let (mut h, mut g) = linearize_robot(problem, r, config.huber_k);
    // A trajectory the observations do not fix has a direction of zero information: damping
    // would let it wander there, so it is left as given.
    h.factor()?;
    let mut lambda = 1e-4;
    let mut current = robot_cost(problem, r, config.huber_k);
    for _ in 0..config.pose_iterations {
        let mut moved = false;
        let mut progressed = false;
        // Marquardt's damping, scaled by the diagonal so units do not matter.
        for _ in 0..10 {
            let mut damped = h.clone();
            for d in &mut damped.diagonal {
                for i in 0..3 {
                    d[(i, i)] += lambda * d[(i, i)].max(1e-9);
                }
            }
            let Some(factored) = damped.factor() else {
                lambda *= 10.0;
                continue;
            };
            let step = factored.solve(&g);
            let before = problem.robots[r].poses.clone();
            for (pose, d) in problem.robots[r].poses.iter_mut().zip(&step) {
                *pose = Pose2::new(pose.x + d[0], pose.y + d[1], wrap_angle(pose.theta + d[2]));
            }
            let trial = robot_cost(problem, r, config.huber_k);
            if trial <= current {
                let decrease = current - trial;
                current = trial;
                lambda = (lambda / 3.0).max(1e-12);
                moved = true;
                progressed = decrease > config.relative_tolerance * current.max(f64::MIN_POSITIVE);
                break;
            }
            problem.robots[r].poses = before;
            lambda *= 4.0;
        }
        if moved {
            (h, g) = linearize_robot(problem, r, config.huber_k);
        }
        if !progressed {
            break;
        }
    }
    h.factor().map(|f| f.marginal_covariances())
}

/// The M-step for robot `r`'s calibration (see the module docs). For `θ = (a, c)` the error of
/// an observation is `e(θ) = h(x, m) − z̃(θ) = e₀ + θ`, with `e₀` that of the raw measurement,
/// so `θ = (Σ w Ω + P)⁻¹ (−Σ w Ω e₀)` with the Huber weights `w` at the current calibration
/// (an IRLS step, which cannot raise the objective). A robot without observations keeps its
/// calibration.
fn calibrate(problem: &mut EmProblem, r: usize, prior: &CalibrationPrior, huber_k: Option<f64>) {
    let robot = &problem.robots[r];
    if robot.observations.is_empty() {
        return;
    }
    let mut h = prior.information();
    let mut g = Vector2::zeros();
    for o in &robot.observations {
        let landmark = problem.track_point(TrackKey { robot: r, track: o.track });
        let pose = &robot.poses[o.pose];
        let current = measurement_error(pose, &landmark, &robot.corrected(o));
        let (_, w) = robust((current.transpose() * o.information * current)[0], huber_k);
        let raw = measurement_error(pose, &landmark, &o.z);
        let omega = o.information * w;
        h += omega;
        g -= omega * raw;
    }
    if let Some(theta) = h.cholesky().map(|c| c.solve(&g)) {
        problem.robots[r].calibration =
            SensorCalibration { range_offset_m: theta[0], bearing_offset_rad: theta[1] };
    }
}

/// Observations of every landmark: `(robot, observation index)` lists by landmark index.
fn observations_by_landmark(problem: &EmProblem) -> Vec<Vec<(usize, usize)>> {
    let mut by_landmark = vec![Vec::new(); problem.landmarks.len()];
    for (r, robot) in problem.robots.iter().enumerate() {
        for (i, o) in robot.observations.iter().enumerate() {
            by_landmark[problem.assignment[&TrackKey { robot: r, track: o.track }]].push((r, i));
        }
    }
    by_landmark
}

/// The M-step: every landmark by Gauss–Newton on its observations at the current poses
/// (IRLS for the Huber loss; a step that raises its cost is halved until it does not).
fn map_landmarks(problem: &mut EmProblem, config: &EmConfig) {
    let all: Vec<usize> = (0..problem.landmarks.len()).collect();
    map_some_landmarks(problem, config, &all);
}

/// The M-step for the landmarks `which` only.
fn map_some_landmarks(problem: &mut EmProblem, config: &EmConfig, which: &[usize]) {
    let by_landmark = observations_by_landmark(problem);
    for &l in which {
        let observed = &by_landmark[l];
        if observed.is_empty() {
            continue;
        }
        match &config.track_offsets {
            None => {
                let data = point_data(problem, observed.iter().copied());
                problem.landmarks[l] =
                    fit_point(problem.landmarks[l], &data, config.huber_k, config.landmark_iterations).0;
            }
            Some(prior) => fit_landmark_with_offsets(problem, l, observed, prior, config),
        }
    }
}

/// The M-step of landmark `l` with track offsets (module docs, "Track offsets"): Gauss–Newton
/// on the points `p_t = m + b_t` of its tracks, with `m` eliminated (for given points the
/// prior is least at their mean), so the objective is
///
/// ```text
/// Σ_t Σ_i ρ(e_i(p_t)ᵀ Ω_i e_i(p_t))  +  (1/σ_b²) Σ_t |p_t − p̄|²
/// ```
///
/// and its prior part is the quadratic `(1/σ_b²) (I_k − 𝟙𝟙ᵀ/k) ⊗ I₂` in the stacked points.
/// Afterwards `m = p̄` and `b_t = p_t − p̄`. A landmark of one track has no offset.
fn fit_landmark_with_offsets(
    problem: &mut EmProblem,
    l: usize,
    observed: &[(usize, usize)],
    prior: &TrackOffsetPrior,
    config: &EmConfig,
) {
    let mut tracks: BTreeMap<TrackKey, Vec<(usize, usize)>> = BTreeMap::new();
    for &(r, i) in observed {
        tracks
            .entry(TrackKey { robot: r, track: problem.robots[r].observations[i].track })
            .or_default()
            .push((r, i));
    }
    let keys: Vec<TrackKey> = tracks.keys().copied().collect();
    let data: Vec<_> = tracks.values().map(|obs| point_data(problem, obs.iter().copied())).collect();
    let mut points: Vec<Vector2<f64>> = keys.iter().map(|&key| problem.track_point(key)).collect();
    let k = points.len();
    let precision = prior.std_m.powi(-2);
    let huber_k = config.huber_k;
    let mean = |points: &[Vector2<f64>]| points.iter().sum::<Vector2<f64>>() / points.len() as f64;
    let objective = |points: &[Vector2<f64>]| -> f64 {
        let centre = mean(points);
        points
            .iter()
            .zip(&data)
            .map(|(p, d)| point_cost(p, d, huber_k) + precision * (p - centre).norm_squared())
            .sum()
    };
    let mut current = objective(&points);
    for _ in 0..config.landmark_iterations {
        let n = 2 * k;
        let mut h = DMatrix::<f64>::zeros(n, n);
        let mut g = DVector::<f64>::zeros(n);
        let centre = mean(&points);
        for (t, (p, d)) in points.iter().zip(&data).enumerate() {
            let (a, b) = point_normal(p, d, huber_k);
            h.fixed_view_mut::<2, 2>(2 * t, 2 * t).add_assign(&a);
            // −∇ of the prior's ½-scaled part: −(1/σ²)(p_t − p̄).
            g.fixed_rows_mut::<2>(2 * t).add_assign(&(b - (p - centre) * precision));
            for u in 0..k {
                let entry = precision * (if t == u { 1.0 } else { 0.0 } - 1.0 / k as f64);
                for i in 0..2 {
                    h[(2 * t + i, 2 * u + i)] += entry;
                }
            }
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&g)) else { break };
        let along = |scale: f64| -> Vec<Vector2<f64>> {
            points.iter().enumerate().map(|(t, p)| p + step.fixed_rows::<2>(2 * t) * scale).collect()
        };
        let Some(accepted) = backtrack(current, along, |p: &Vec<Vector2<f64>>| objective(p)) else { break };
        points = accepted.point;
        current = accepted.cost;
        if !accepted.lowered || step.norm() * accepted.scale < 1e-9 {
            break;
        }
    }
    let centre = mean(&points);
    problem.landmarks[l] = centre;
    for (key, p) in keys.iter().zip(&points) {
        problem.track_offsets.insert(*key, p - centre);
    }
}

/// What [`fit_point`] takes for the observations `(robot, observation index)`: each one's
/// observing pose, measurement and information.
pub(crate) fn point_data(
    problem: &EmProblem,
    observed: impl Iterator<Item = (usize, usize)>,
) -> Vec<(Pose2, RangeBearing, Matrix2<f64>)> {
    observed
        .map(|(r, i)| {
            let robot = &problem.robots[r];
            let o = &robot.observations[i];
            (robot.poses[o.pose], robot.corrected(o), o.information)
        })
        .collect()
}

/// `Σ ρ(eᵀ Ω e)` of the observations `data` of a point at `m`.
fn point_cost(m: &Vector2<f64>, data: &[(Pose2, RangeBearing, Matrix2<f64>)], huber_k: Option<f64>) -> f64 {
    data.iter()
        .map(|(pose, z, omega)| {
            let e = measurement_error(pose, m, z);
            robust((e.transpose() * omega * e)[0], huber_k).0
        })
        .sum()
}

/// The IRLS normal equations of a point at `m`: `(Σ w H_mᵀ Ω H_m, −Σ w H_mᵀ Ω e)`.
fn point_normal(
    m: &Vector2<f64>,
    data: &[(Pose2, RangeBearing, Matrix2<f64>)],
    huber_k: Option<f64>,
) -> (Matrix2<f64>, Vector2<f64>) {
    let (mut h, mut g) = (Matrix2::zeros(), Vector2::zeros());
    for (pose, z, omega) in data {
        let Some((_, h_m)) = MODEL.jacobians(pose, m) else { continue };
        let e = measurement_error(pose, m, z);
        let (_, w) = robust((e.transpose() * omega * e)[0], huber_k);
        h += h_m.transpose() * omega * h_m * w;
        g -= h_m.transpose() * omega * e * w;
    }
    (h, g)
}

/// Gauss–Newton (IRLS) for one point seen from known poses, from `start`; returns the point
/// and its information `Σ w H_mᵀ Ω H_m` at the result.
pub(crate) fn fit_point(
    start: Vector2<f64>,
    data: &[(Pose2, RangeBearing, Matrix2<f64>)],
    huber_k: Option<f64>,
    iterations: usize,
) -> (Vector2<f64>, Matrix2<f64>) {
    let mut m = start;
    let mut current = point_cost(&m, data, huber_k);
    for _ in 0..iterations {
        let (h, g) = point_normal(&m, data, huber_k);
        let Some(step) = h.cholesky().map(|c| c.solve(&g)) else { break };
        let Some(accepted) = backtrack(current, |scale| m + step * scale, |p| point_cost(p, data, huber_k))
        else {
            break;
        };
        m = accepted.point;
        current = accepted.cost;
        if !accepted.lowered || step.norm() * accepted.scale < 1e-9 {
            break;
        }
    }
    (m, point_normal(&m, data, huber_k).0)
}

/// A point [`backtrack`] accepted.
struct Accepted<X> {
    point: X,
    cost: f64,
    scale: f64,
    /// Whether it lowered the cost by more than round-off.
    lowered: bool,
}

/// Backtracking along a Gauss–Newton step: the first of `along(s)`, `s` = 1, ½, ¼, … while
/// `s > 10⁻³`, whose cost does not exceed `current`; `None` if none.
fn backtrack<X>(current: f64, along: impl Fn(f64) -> X, cost: impl Fn(&X) -> f64) -> Option<Accepted<X>> {
    let mut scale = 1.0;
    while scale > 1e-3 {
        let point = along(scale);
        let trial = cost(&point);
        if trial <= current {
            let lowered = current - trial > 1e-12 * current.max(f64::MIN_POSITIVE);
            return Some(Accepted { point, cost: trial, scale, lowered });
        }
        scale *= 0.5;
    }
    None
}

#[cfg(test)]
mod tests;
