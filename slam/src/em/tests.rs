//! EM against the joint least-squares optimum it should reach, and the correspondence step on
//! the mistakes an online alignment makes (swapped and duplicated landmarks).

use super::*;
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use std::ops::AddAssign;

const ODOMETRY_STD: [f64; 3] = [0.02, 0.01, 0.01];
const RANGE_STD_M: f64 = 0.05;
const BEARING_STD_RAD: f64 = 0.01;

struct Scene {
    problem: EmProblem,
    true_poses: Vec<Vec<Pose2>>,
    true_landmarks: Vec<Vector2<f64>>,
}

/// Robots driving circles among `landmarks`, each seeing those within 6 m from every pose;
/// robot r's track id for landmark j is `j` (ids are per robot anyway). Poses start from dead
/// reckoning from the true start, landmarks from the truth plus 0.1 m noise, every track in
/// the landmark it truly is.
fn scene(seed: u64, landmarks: &[[f64; 2]], circles: &[([f64; 2], f64)], poses: usize) -> Scene {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let unit = Normal::new(0.0, 1.0).unwrap();
    let true_landmarks: Vec<Vector2<f64>> = landmarks.iter().map(|p| Vector2::new(p[0], p[1])).collect();
    let mut robots = Vec::new();
    let mut true_poses = Vec::new();
    let mut assignment = BTreeMap::new();
    for (r, &(center, radius)) in circles.iter().enumerate() {
        let step = 2.0 * std::f64::consts::PI / poses as f64 * 1.1;
        let truth: Vec<Pose2> = (0..poses)
            .map(|k| {
                let a = k as f64 * step;
                Pose2::new(
                    center[0] + radius * a.cos(),
                    center[1] + radius * a.sin(),
                    wrap_angle(a + std::f64::consts::FRAC_PI_2),
                )
            })
            .collect();
        let information = Matrix3::from_diagonal(&Vector3::from_fn(|i, _| ODOMETRY_STD[i].powi(-2)));
        let odometry: Vec<OdometryFactor> = truth
            .windows(2)
            .map(|w| {
                let exact = w[0].between(&w[1]);
                let noisy = Pose2::new(
                    exact.x + ODOMETRY_STD[0] * unit.sample(&mut rng),
                    exact.y + ODOMETRY_STD[1] * unit.sample(&mut rng),
                    wrap_angle(exact.theta + ODOMETRY_STD[2] * unit.sample(&mut rng)),
                );
                OdometryFactor { from_from_to: noisy, information }
            })
            .collect();
        let mut dead_reckoning = vec![truth[0]];
        for f in &odometry {
            let last = *dead_reckoning.last().unwrap();
            dead_reckoning.push(last.compose(&f.from_from_to));
        }
        let z_information = Matrix2::new(RANGE_STD_M.powi(-2), 0.0, 0.0, BEARING_STD_RAD.powi(-2));
        let mut observations = Vec::new();
        for (k, pose) in truth.iter().enumerate() {
            for (j, m) in true_landmarks.iter().enumerate() {
                if (m - pose.translation()).norm() > 6.0 {
                    continue;
                }
                let exact = MODEL.predict(pose, m);
                let z = RangeBearing {
                    range_m: exact.range_m + RANGE_STD_M * unit.sample(&mut rng),
                    bearing_rad: wrap_angle(exact.bearing_rad + BEARING_STD_RAD * unit.sample(&mut rng)),
                };
                observations.push(TrackObservation {
                    pose: k,
                    track: j as u32,
                    z,
                    information: z_information,
                });
                assignment.insert(TrackKey { robot: r, track: j as u32 }, j);
            }
        }
        robots.push(EmRobot {
            poses: dead_reckoning,
            odometry,
            observations,
            sightings: Vec::new(),
            calibration: SensorCalibration::default(),
        });
        true_poses.push(truth);
    }
    let landmarks = true_landmarks
        .iter()
        .map(|m| m + Vector2::new(0.1 * unit.sample(&mut rng), 0.1 * unit.sample(&mut rng)))
        .collect();
    Scene {
        problem: EmProblem { robots, landmarks, assignment, track_offsets: BTreeMap::new() },
        true_poses,
        true_landmarks,
    }
}

/// Every pose of robot a sees robot b's pose of the same index within 6 m (a → b only).
fn add_sightings(scene: &mut Scene, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let unit = Normal::new(0.0, 1.0).unwrap();
    let information = Matrix2::new(RANGE_STD_M.powi(-2), 0.0, 0.0, BEARING_STD_RAD.powi(-2));
    let robots = scene.true_poses.len();
    for a in 0..robots {
        for b in (0..robots).filter(|&b| b != a) {
            for k in 0..scene.true_poses[a].len().min(scene.true_poses[b].len()) {
                let seen = scene.true_poses[b][k].translation();
                if (seen - scene.true_poses[a][k].translation()).norm() > 6.0 || (a + k) % 3 != 0 {
                    continue;
                }
                let exact = MODEL.predict(&scene.true_poses[a][k], &seen);
                let z = RangeBearing {
                    range_m: exact.range_m + RANGE_STD_M * unit.sample(&mut rng),
                    bearing_rad: wrap_angle(exact.bearing_rad + BEARING_STD_RAD * unit.sample(&mut rng)),
                };
                scene.problem.robots[a].sightings.push(RobotSighting {
                    pose: k,
                    observed: b,
                    observed_pose: k,
                    z,
                    information,
                });
            }
        }
    }
}

const SIX: [[f64; 2]; 6] = [[0.0, 0.0], [4.0, 1.0], [2.0, 5.0], [-3.0, 3.0], [6.0, 4.0], [1.0, -3.0]];
const TWO_CIRCLES: [([f64; 2], f64); 2] = [([0.5, 1.0], 2.5), ([2.5, 2.0], 3.0)];

fn plain(max_iterations: usize) -> EmConfig {
    EmConfig {
        max_iterations,
        huber_k: None,
        association: None,
        relative_tolerance: 1e-12,
        ..EmConfig::default()
    }
}

/// The joint least-squares optimum of all poses and landmarks by dense Gauss–Newton, robot 0's
/// first pose held (the gauge); returns its cost.
fn joint_optimum_cost(problem: &EmProblem) -> f64 {
    let mut p = problem.clone();
    let pose_offsets: Vec<usize> = p
        .robots
        .iter()
        .scan(0, |acc, r| {
            let o = *acc;
            *acc += 3 * r.poses.len();
            Some(o)
        })
        .collect();
    let landmark_offset = 3 * p.robots.iter().map(|r| r.poses.len()).sum::<usize>();
    let n = landmark_offset + 2 * p.landmarks.len();
    for _ in 0..50 {
        let mut h = DMatrix::<f64>::zeros(n, n);
        let mut g = DVector::<f64>::zeros(n);
        for (r, robot) in p.robots.iter().enumerate() {
            for (k, f) in robot.odometry.iter().enumerate() {
                let lin = linearize_between(&robot.poses[k], &robot.poses[k + 1], &f.from_from_to);
                let (i, j) = (pose_offsets[r] + 3 * k, pose_offsets[r] + 3 * k + 3);
                let blocks = [(i, lin.d_error_d_i), (j, lin.d_error_d_j)];
                for &(a, ja) in &blocks {
                    let ga = -(ja.transpose() * f.information * lin.error);
                    for t in 0..3 {
                        g[a + t] += ga[t];
                    }
                    for &(b, jb) in &blocks {
                        let hab = ja.transpose() * f.information * jb;
                        h.view_mut((a, b), (3, 3)).add_assign(&hab);
                    }
                }
            }
            for o in &robot.observations {
                let l = p.assignment[&TrackKey { robot: r, track: o.track }];
                let (pose, m) = (&robot.poses[o.pose], &p.landmarks[l]);
                let (h_x, h_m) = MODEL.jacobians(pose, m).unwrap();
                let e = measurement_error(pose, m, &robot.corrected(o));
                let (a, b) = (pose_offsets[r] + 3 * o.pose, landmark_offset + 2 * l);
                let (ga, gb) =
                    (-(h_x.transpose() * o.information * e), -(h_m.transpose() * o.information * e));
                for t in 0..3 {
                    g[a + t] += ga[t];
                }
                for t in 0..2 {
                    g[b + t] += gb[t];
                }
                h.view_mut((a, a), (3, 3)).add_assign(&(h_x.transpose() * o.information * h_x));
                h.view_mut((b, b), (2, 2)).add_assign(&(h_m.transpose() * o.information * h_m));
                let hab = h_x.transpose() * o.information * h_m;
                h.view_mut((a, b), (3, 2)).add_assign(&hab);
                h.view_mut((b, a), (2, 3)).add_assign(&hab.transpose());
            }
        }
        for (r, robot) in p.robots.iter().enumerate() {
            for sg in &robot.sightings {
                let (observer, seen) =
                    (&robot.poses[sg.pose], p.robots[sg.observed].poses[sg.observed_pose].translation());
                let (h_x, h_m) = MODEL.jacobians(observer, &seen).unwrap();
                let h_seen =
                    nalgebra::Matrix2x3::new(h_m[(0, 0)], h_m[(0, 1)], 0.0, h_m[(1, 0)], h_m[(1, 1)], 0.0);
                let e = measurement_error(observer, &seen, &sg.z);
                let blocks = [
                    (pose_offsets[r] + 3 * sg.pose, h_x),
                    (pose_offsets[sg.observed] + 3 * sg.observed_pose, h_seen),
                ];
                for &(a, ja) in &blocks {
                    let ga = -(ja.transpose() * sg.information * e);
                    for t in 0..3 {
                        g[a + t] += ga[t];
                    }
                    for &(b, jb) in &blocks {
                        h.view_mut((a, b), (3, 3)).add_assign(&(ja.transpose() * sg.information * jb));
                    }
                }
            }
        }
        // The gauge: robot 0's first pose does not move.
        for t in 0..3 {
            h.row_mut(t).fill(0.0);
            h.column_mut(t).fill(0.0);
            h[(t, t)] = 1.0;
            g[t] = 0.0;
        }
        let step = h.cholesky().expect("the joint problem is well posed").solve(&g);
        for (r, robot) in p.robots.iter_mut().enumerate() {
            for (k, pose) in robot.poses.iter_mut().enumerate() {
                let o = pose_offsets[r] + 3 * k;
                *pose =
                    Pose2::new(pose.x + step[o], pose.y + step[o + 1], wrap_angle(pose.theta + step[o + 2]));
            }
        }
        for (l, m) in p.landmarks.iter_mut().enumerate() {
            m.x += step[landmark_offset + 2 * l];
            m.y += step[landmark_offset + 2 * l + 1];
        }
        if step.norm() < 1e-12 {
            break;
        }
    }
    cost(&p, &plain(1)).total()
}

#[test]
fn without_reassociation_each_iteration_lowers_the_objective() {
    let mut scene = scene(1, &SIX, &TWO_CIRCLES, 40);
    let report = refine(&mut scene.problem, &plain(30)).unwrap();
    let mut previous = report.initial.total();
    assert!(report.iterations.len() >= 2);
    for it in &report.iterations {
        assert!(it.cost.total() <= previous * (1.0 + 1e-12), "{} after {previous}", it.cost.total());
        previous = it.cost.total();
    }
    assert!(previous < 0.5 * report.initial.total(), "dead reckoning is far from the optimum");
}

#[test]
fn em_reaches_the_joint_least_squares_optimum() {
    for seed in [2, 3, 4] {
        let mut scene = scene(seed, &SIX, &TWO_CIRCLES, 40);
        let optimum = joint_optimum_cost(&scene.problem);
        let report = refine(&mut scene.problem, &plain(2000)).unwrap();
        let reached = report.iterations.last().unwrap().cost.total();
        assert!(reached >= optimum * (1.0 - 1e-9), "below the optimum: {reached} < {optimum}");
        assert!(
            (reached - optimum) / optimum < 1e-6,
            "seed {seed}: EM {reached} vs joint optimum {optimum} after {} iterations",
            report.iterations.len()
        );
        // And the estimate is near the truth: within a few noise levels after the gauge.
        let truth = &scene.true_poses[0][0];
        let estimate = &scene.problem.robots[0].poses[0];
        let truth_from_estimate = truth.compose(&estimate.inverse());
        for (m, t) in scene.problem.landmarks.iter().zip(&scene.true_landmarks) {
            assert!((truth_from_estimate.transform_point(m) - t).norm() < 0.15);
        }
    }
}

#[test]
fn with_robot_sightings_em_still_reaches_the_joint_optimum() {
    for seed in [12, 13] {
        let mut scene = scene(seed, &SIX, &TWO_CIRCLES, 40);
        add_sightings(&mut scene, seed);
        assert!(scene.problem.robots.iter().all(|r| !r.sightings.is_empty()));
        let optimum = joint_optimum_cost(&scene.problem);
        let report = refine(&mut scene.problem, &plain(3000)).unwrap();
        let last = report.iterations.last().unwrap().cost;
        assert!(last.sighting > 0.0);
        assert!(last.total() >= optimum * (1.0 - 1e-9), "below the optimum: {} < {optimum}", last.total());
        assert!(
            (last.total() - optimum) / optimum < 1e-6,
            "seed {seed}: EM {} vs joint optimum {optimum}",
            last.total()
        );
    }
}

#[test]
fn a_robot_seen_by_another_is_fixed_by_the_sightings_alone() {
    // Robot 1 sees no landmark, but robot 0 sees it: its trajectory is no longer free.
    let mut scene = scene(14, &SIX, &TWO_CIRCLES, 40);
    add_sightings(&mut scene, 14);
    scene.problem.robots[1].observations.clear();
    scene.problem.assignment.retain(|k, _| k.robot == 0);
    let report = refine(&mut scene.problem, &plain(500)).unwrap();
    assert!(report.unconstrained_robots.is_empty());
    let ate = |p: &[Pose2], t: &[Pose2]| {
        (p.iter().zip(t).map(|(a, b)| (a.translation() - b.translation()).norm_squared()).sum::<f64>()
            / p.len() as f64)
            .sqrt()
    };
    let error = ate(&scene.problem.robots[1].poses, &scene.true_poses[1]);
    assert!(error < 0.1, "robot 1 ATE {error} m from sightings alone");
}

#[test]
fn a_robot_without_observations_keeps_its_poses() {
    let mut scene = scene(5, &SIX, &TWO_CIRCLES, 20);
    scene.problem.robots[1].observations.clear();
    scene.problem.assignment.retain(|k, _| k.robot == 0);
    let before = scene.problem.robots[1].poses.clone();
    let report = refine(&mut scene.problem, &plain(5)).unwrap();
    assert_eq!(report.unconstrained_robots, vec![1]);
    assert_eq!(scene.problem.robots[1].poses, before);
}

/// Tight pairs 0.35 m apart: the groups an alignment confuses.
const PAIRS: [[f64; 2]; 6] = [[0.0, 0.0], [0.35, 0.0], [4.0, 1.0], [4.0, 1.35], [1.0, 5.0], [1.35, 5.0]];

fn same_landmark(problem: &EmProblem, a: TrackKey, b: TrackKey) -> bool {
    problem.assignment[&a] == problem.assignment[&b]
}

#[test]
fn a_swap_within_a_tight_pair_is_undone() {
    let mut scene = scene(6, &PAIRS, &TWO_CIRCLES, 60);
    let p = &mut scene.problem;
    // Robot 1's tracks 0 and 1 are in each other's landmark, as a wrong alignment left them.
    p.assignment.insert(TrackKey { robot: 1, track: 0 }, 1);
    p.assignment.insert(TrackKey { robot: 1, track: 1 }, 0);
    let report = refine(p, &EmConfig::default()).unwrap();
    assert!(report.iterations.iter().map(|i| i.reassigned).sum::<usize>() >= 2);
    for j in 0..6 {
        assert!(
            same_landmark(p, TrackKey { robot: 0, track: j }, TrackKey { robot: 1, track: j }),
            "landmark {j}"
        );
    }
    assert_eq!(p.landmarks.len(), 6);
}

#[test]
fn the_halves_of_a_duplicated_landmark_join() {
    let mut scene = scene(7, &PAIRS, &TWO_CIRCLES, 60);
    let p = &mut scene.problem;
    // Robot 1's track 2 became a landmark of its own (a missed link), 0.3 m off.
    p.landmarks.push(p.landmarks[2] + Vector2::new(0.3, 0.0));
    p.assignment.insert(TrackKey { robot: 1, track: 2 }, 6);
    refine(p, &EmConfig::default()).unwrap();
    for j in 0..6 {
        assert!(
            same_landmark(p, TrackKey { robot: 0, track: j }, TrackKey { robot: 1, track: j }),
            "landmark {j}"
        );
    }
    assert_eq!(p.landmarks.len(), 6, "the duplicate is gone");
}

#[test]
fn a_wrong_merge_of_distinct_landmarks_is_split() {
    let mut scene = scene(8, &SIX, &TWO_CIRCLES, 40);
    let p = &mut scene.problem;
    // Robot 1's landmark 4 was merged into landmark 1, 3.6 m away; landmark 4 holds robot 0's
    // track only.
    p.assignment.insert(TrackKey { robot: 1, track: 4 }, 1);
    refine(p, &EmConfig::default()).unwrap();
    assert!(!same_landmark(p, TrackKey { robot: 1, track: 4 }, TrackKey { robot: 0, track: 1 }));
    assert!(same_landmark(p, TrackKey { robot: 1, track: 4 }, TrackKey { robot: 0, track: 4 }));
}

#[test]
fn bad_problems_are_refused_naming_the_robot_and_item() {
    let base = scene(9, &SIX, &TWO_CIRCLES, 10).problem;
    let mut p = base.clone();
    p.robots[1].odometry.pop();
    let e = refine(&mut p, &EmConfig::default()).unwrap_err().to_string();
    assert!(e.contains("robot 1") && e.contains("odometry"), "{e}");
    let mut p = base.clone();
    p.robots[0].observations[3].pose = 99;
    let e = refine(&mut p, &EmConfig::default()).unwrap_err().to_string();
    assert!(e.contains("robot 0: observation 3"), "{e}");
    let mut p = base.clone();
    p.assignment.remove(&TrackKey { robot: 0, track: 0 });
    let e = refine(&mut p, &EmConfig::default()).unwrap_err().to_string();
    assert!(e.contains("track 0") && e.contains("no landmark"), "{e}");
    let mut p = base.clone();
    p.robots[0].sightings.push(RobotSighting {
        pose: 0,
        observed: 0,
        observed_pose: 0,
        z: RangeBearing { range_m: 1.0, bearing_rad: 0.0 },
        information: Matrix2::identity(),
    });
    let e = refine(&mut p, &EmConfig::default()).unwrap_err().to_string();
    assert!(e.contains("robot 0: sighting 0"), "{e}");
    let mut p = base.clone();
    p.track_offsets.insert(TrackKey { robot: 1, track: 99 }, Vector2::zeros());
    let e = refine(&mut p, &EmConfig::default()).unwrap_err().to_string();
    assert!(e.contains("robot 1: the offset of track 99"), "{e}");
    let mut p = base.clone();
    p.track_offsets.insert(TrackKey { robot: 0, track: 0 }, Vector2::new(f64::INFINITY, 0.0));
    let e = refine(&mut p, &EmConfig::default()).unwrap_err().to_string();
    assert!(e.contains("robot 0: the offset of track 0"), "{e}");
    let mut p = base;
    p.robots[0].poses[2].x = f64::NAN;
    assert!(refine(&mut p, &EmConfig::default()).is_err());
}

#[test]
fn the_local_search_undoes_a_swap_that_the_poses_were_bent_to_fit() {
    let mut scene = scene(10, &PAIRS, &TWO_CIRCLES, 60);
    let p = &mut scene.problem;
    p.assignment.insert(TrackKey { robot: 1, track: 2 }, 3);
    p.assignment.insert(TrackKey { robot: 1, track: 3 }, 2);
    // EM without any correspondence step settles into the swap.
    refine(p, &plain(200)).unwrap();
    assert!(!same_landmark(p, TrackKey { robot: 0, track: 2 }, TrackKey { robot: 1, track: 2 }));
    let before = cost(p, &plain(1)).total();
    let config = EmConfig { huber_k: None, ..EmConfig::default() };
    let moved = assoc::local_search(p, &LocalSearchConfig::default(), &config);
    assert!(moved >= 1);
    assert!(cost(p, &plain(1)).total() < before);
    for j in 0..6 {
        assert!(
            same_landmark(p, TrackKey { robot: 0, track: j }, TrackKey { robot: 1, track: j }),
            "landmark {j}"
        );
    }
    // Without splits the number of landmarks never grows.
    assert!(used_landmarks(p) <= 6);
}

#[test]
fn with_splits_the_local_search_separates_two_distinct_landmarks() {
    let mut scene = scene(11, &SIX, &TWO_CIRCLES, 40);
    let p = &mut scene.problem;
    // Robot 1's landmark 4 merged into landmark 1 (3.6 m away), then EM without a
    // correspondence step: the wrong member stays, out of every other landmark's reach.
    p.assignment.insert(TrackKey { robot: 1, track: 4 }, 1);
    let config = EmConfig { association: None, ..EmConfig::default() };
    refine(p, &config).unwrap();
    let search = LocalSearchConfig { splits: false, ..LocalSearchConfig::default() };
    assert_eq!(
        assoc::local_search(&mut p.clone(), &search, &config),
        0,
        "no landmark within reach to move to"
    );
    let search = LocalSearchConfig { splits: true, ..LocalSearchConfig::default() };
    assert!(assoc::local_search(p, &search, &config) >= 1);
    assert!(!same_landmark(p, TrackKey { robot: 1, track: 4 }, TrackKey { robot: 0, track: 1 }));
    // Split off, it settled where robot 0's landmark 4 is, and joined it.
    assert!(same_landmark(p, TrackKey { robot: 1, track: 4 }, TrackKey { robot: 0, track: 4 }));
}

/// As an online alignment that linked robots 0–1 and 2–3 but never the two pairs leaves it:
/// landmark 2 held twice, robots 2–3's half 0.2 m from the other.
fn hold_landmark_2_twice(p: &mut EmProblem) {
    let duplicate = p.landmarks.len();
    p.landmarks.push(p.landmarks[2] + Vector2::new(0.2, 0.0));
    for robot in [2, 3] {
        p.assignment.insert(TrackKey { robot, track: 2 }, duplicate);
    }
}

/// Every robot's track 2 in one landmark, and six landmarks in all.
fn assert_landmark_2_once(p: &EmProblem) {
    for robot in 1..4 {
        let (first, other) = (TrackKey { robot: 0, track: 2 }, TrackKey { robot, track: 2 });
        assert!(same_landmark(p, first, other), "robot {robot}");
    }
    assert_eq!(used_landmarks(p), 6);
}

/// Robots 0–1 keep only their views of landmark 3, robots 2–3 only those of landmark 6.
fn see_landmark_3_or_6(p: &mut EmProblem) {
    for robot in 0..4 {
        let unseen = if robot < 2 { 6 } else { 3 };
        p.robots[robot].observations.retain(|o| o.track != unseen);
        p.assignment.remove(&TrackKey { robot, track: unseen });
    }
}

const FOUR_CIRCLES: [([f64; 2], f64); 4] =
    [([0.5, 1.0], 2.5), ([2.5, 2.0], 3.0), ([1.0, 2.5], 2.0), ([2.0, 0.5], 2.8)];

#[test]
fn the_local_search_joins_a_landmark_held_twice_by_different_robots() {
    let mut scene = scene(12, &SIX, &FOUR_CIRCLES, 60);
    let p = &mut scene.problem;
    // An online alignment that linked robots 0–1 and 2–3 but never the two pairs: landmark 2
    // is held twice, each half by two robots.
    hold_landmark_2_twice(p);
    let config = EmConfig { association: None, ..EmConfig::default() };
    refine(p, &config).unwrap();
    let key = |robot| TrackKey { robot, track: 2 };
    assert!(!same_landmark(p, key(0), key(2)));
    // Moving one robot's track leaves the other half in place: no single move pays.
    let mut single = p.clone();
    let search = LocalSearchConfig { merges: false, ..LocalSearchConfig::default() };
    assoc::local_search(&mut single, &search, &config);
    assert!(!same_landmark(&single, key(0), key(2)) || !same_landmark(&single, key(0), key(3)));
    assert!(assoc::local_search(p, &LocalSearchConfig::default(), &config) >= 1);
    assert_landmark_2_once(p);
}

#[test]
fn the_local_search_keeps_apart_two_close_landmarks_no_robot_saw_both_of() {
    // Landmark 6 stands 0.2 m from landmark 3 (MR.CLAM's tightest groups); robots 0–1 see
    // only landmark 3, robots 2–3 only landmark 6.
    let mut landmarks = SIX.to_vec();
    landmarks.push([-3.2, 3.0]);
    let mut scene = scene(13, &landmarks, &FOUR_CIRCLES, 60);
    let p = &mut scene.problem;
    see_landmark_3_or_6(p);
    let config = EmConfig { association: None, ..EmConfig::default() };
    refine(p, &config).unwrap();
    assert_eq!(assoc::local_search(p, &LocalSearchConfig::default(), &config), 0);
    assert!(!same_landmark(p, TrackKey { robot: 0, track: 3 }, TrackKey { robot: 2, track: 6 }));
    assert_eq!(used_landmarks(p), 7);
}

/// Landmark RMSE of `problem` against the truth, after the gauge of robot 0's first pose.
fn landmark_rmse(scene: &Scene) -> f64 {
    let truth = &scene.true_poses[0][0];
    let truth_from_estimate = truth.compose(&scene.problem.robots[0].poses[0].inverse());
    let squared: f64 = scene
        .problem
        .landmarks
        .iter()
        .zip(&scene.true_landmarks)
        .map(|(m, t)| (truth_from_estimate.transform_point(m) - t).norm_squared())
        .sum();
    (squared / scene.true_landmarks.len() as f64).sqrt()
}

/// Re-measures every landmark observation of robot `r` through a sensor that is off by
/// `bias` (the raw reading whose [`SensorCalibration::correct`] is the unbiased one).
fn bias_sensor(scene: &mut Scene, r: usize, bias: SensorCalibration) {
    let robot = &mut scene.problem.robots[r];
    for o in &mut robot.observations {
        let unbiased = o.z;
        o.z = RangeBearing {
            range_m: unbiased.range_m + bias.range_offset_m,
            bearing_rad: wrap_angle(unbiased.bearing_rad + bias.bearing_offset_rad),
        };
        let back = bias.correct(&o.z);
        assert!((back.range_m - unbiased.range_m).abs() < 1e-12);
    }
}

#[test]
fn em_recovers_each_robots_sensor_calibration_and_the_map_with_it() {
    let biases = [
        SensorCalibration { range_offset_m: 0.06, bearing_offset_rad: -0.015 },
        SensorCalibration { range_offset_m: -0.03, bearing_offset_rad: 0.01 },
        SensorCalibration::default(),
        SensorCalibration { range_offset_m: 0.02, bearing_offset_rad: -0.005 },
    ];
    for seed in [21, 22] {
        let mut scene = scene(seed, &SIX, &FOUR_CIRCLES, 60);
        for (r, bias) in biases.iter().enumerate() {
            bias_sensor(&mut scene, r, *bias);
        }
        let mut uncalibrated = Scene {
            problem: scene.problem.clone(),
            true_poses: scene.true_poses.clone(),
            true_landmarks: scene.true_landmarks.clone(),
        };
        let without = plain(3000);
        refine(&mut uncalibrated.problem, &without).unwrap();
        let with = EmConfig { calibration: Some(CalibrationPrior::default()), ..plain(3000) };
        let report = refine(&mut scene.problem, &with).unwrap();

        // Every iteration lowers the objective, calibration prior included.
        let mut previous = report.initial.total();
        for it in &report.iterations {
            assert!(it.cost.total() <= previous * (1.0 + 1e-12), "{} after {previous}", it.cost.total());
            previous = it.cost.total();
        }
        let last = report.iterations.last().unwrap().cost;
        assert!(last.calibration > 0.0);
        assert!(report.converged);
        // Each robot's range offset near the truth (the biases are 0.02–0.06 m): it is told
        // apart from the landmarks' positions where robots see them from several sides, and
        // seeds 21–22 measured errors up to 0.011 m. A bearing offset is told apart from the
        // robot's heading only through the odometry's direction of travel, and on these circles
        // that is weak: errors up to 0.0135 rad on seed 22 at the converged optimum (unchanged
        // with 20,000 iterations), against biases of 0.005–0.015. It moves no landmark, so only
        // its staying inside the prior is asserted here, and the map below.
        for (r, bias) in biases.iter().enumerate() {
            let estimate = scene.problem.robots[r].calibration;
            assert!(
                (estimate.range_offset_m - bias.range_offset_m).abs() < 0.02
                    && (estimate.bearing_offset_rad - bias.bearing_offset_rad).abs() < 0.02,
                "seed {seed} robot {r}: estimated {estimate:?}, true {bias:?}"
            );
        }
        // And the map is better for it.
        let (rmse_without, rmse_with) = (landmark_rmse(&uncalibrated), landmark_rmse(&scene));
        assert!(
            rmse_with < 0.5 * rmse_without,
            "seed {seed}: landmark RMSE {rmse_with:.4} m calibrated vs {rmse_without:.4} m not"
        );
    }
}

/// Re-measures every observation robot `r` makes of landmark `j` (its track `j`) from its true
/// poses as if the landmark stood at its true position plus `offset`, with fresh noise.
fn offset_track(scene: &mut Scene, r: usize, j: u32, offset: Vector2<f64>, rng: &mut ChaCha8Rng) {
    let unit = Normal::new(0.0, 1.0).unwrap();
    let seen = scene.true_landmarks[j as usize] + offset;
    let truth = &scene.true_poses[r];
    for o in scene.problem.robots[r].observations.iter_mut().filter(|o| o.track == j) {
        let exact = MODEL.predict(&truth[o.pose], &seen);
        o.z = RangeBearing {
            range_m: exact.range_m + RANGE_STD_M * unit.sample(rng),
            bearing_rad: wrap_angle(exact.bearing_rad + BEARING_STD_RAD * unit.sample(rng)),
        };
    }
}

#[test]
fn the_track_offset_m_step_is_the_closed_form_of_its_gaussian_model() {
    // Each track's observations alone give a point `p̂_t` with information `A_t`; with offsets
    // `b_t ~ N(0, σ² I)` the landmark is the fusion of those points with covariances
    // `A_t⁻¹ + σ² I` (each track's point is the landmark plus its offset plus its noise). The
    // M-step's joint Gauss–Newton must land there, up to the measurement model's curvature
    // over a few centimetres.
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let offsets = Normal::new(0.0, 0.05).unwrap();
    let mut scene = scene(31, &SIX, &FOUR_CIRCLES, 60);
    for r in 0..4 {
        scene.problem.robots[r].poses = scene.true_poses[r].clone();
        let b = Vector2::new(offsets.sample(&mut rng), offsets.sample(&mut rng));
        offset_track(&mut scene, r, 0, b, &mut rng);
    }
    let p = &scene.problem;
    let holders: Vec<usize> =
        (0..4).filter(|&r| p.assignment.contains_key(&TrackKey { robot: r, track: 0 })).collect();
    assert!(holders.len() >= 3, "landmark 0 is seen by {holders:?}");
    let by_landmark = observations_by_landmark(p);
    for std_m in [0.01, 0.05, 0.2] {
        let (mut information, mut vector) = (Matrix2::zeros(), Vector2::zeros());
        let mut points = BTreeMap::new();
        for &r in &holders {
            let data = point_data(p, by_landmark[0].iter().copied().filter(|&(q, _)| q == r));
            let (point, a) = fit_point(p.landmarks[0], &data, None, 50);
            let w = (a.try_inverse().unwrap() + Matrix2::identity() * std_m * std_m).try_inverse().unwrap();
            information += w;
            vector += w * point;
            points.insert(r, point);
        }
        let expected = information.try_inverse().unwrap() * vector;

        let mut fitted = p.clone();
        let config = EmConfig {
            huber_k: None,
            landmark_iterations: 50,
            track_offsets: Some(TrackOffsetPrior { std_m }),
            ..EmConfig::default()
        };
        map_some_landmarks(&mut fitted, &config, &[0]);
        let error = (fitted.landmarks[0] - expected).norm();
        assert!(error < 2e-4, "σ_b {std_m}: landmark {:?}, closed form {expected:?}", fitted.landmarks[0]);
        // The offsets sum to zero, and each track's point moves towards its own fit as the
        // prior loosens: at σ_b = 0.2 m each is within 1 mm of it.
        let sum: Vector2<f64> =
            holders.iter().map(|&r| fitted.track_offset(TrackKey { robot: r, track: 0 })).sum();
        assert!(sum.norm() < 1e-9, "offsets sum to {sum:?}");
        if std_m >= 0.2 {
            for &r in &holders {
                let point = fitted.track_point(TrackKey { robot: r, track: 0 });
                assert!((point - points[&r]).norm() < 1e-3, "robot {r}: {point:?} vs {:?}", points[&r]);
            }
        }
    }
}

#[test]
fn with_track_offsets_each_iteration_lowers_the_objective_and_the_offsets_are_found() {
    let mut rng = ChaCha8Rng::seed_from_u64(32);
    let offsets = Normal::new(0.0, 0.05).unwrap();
    let mut scene = scene(32, &SIX, &FOUR_CIRCLES, 60);
    let mut truth = BTreeMap::new();
    for r in 0..4 {
        for j in 0..SIX.len() as u32 {
            let b = Vector2::new(offsets.sample(&mut rng), offsets.sample(&mut rng));
            offset_track(&mut scene, r, j, b, &mut rng);
            if scene.problem.assignment.contains_key(&TrackKey { robot: r, track: j }) {
                truth.insert(TrackKey { robot: r, track: j }, b);
            }
        }
    }
    // A robot's poses and its tracks' offsets trade against each other through the prior only, so
    // the alternation converges slowly: a looser tolerance than `plain`'s 1e-12.
    let config = EmConfig {
        track_offsets: Some(TrackOffsetPrior { std_m: 0.05 }),
        relative_tolerance: 1e-9,
        ..plain(3000)
    };
    let report = refine(&mut scene.problem, &config).unwrap();
    let mut previous = report.initial.total();
    for it in &report.iterations {
        assert!(it.cost.total() <= previous * (1.0 + 1e-12), "{} after {previous}", it.cost.total());
        previous = it.cost.total();
    }
    assert!(report.converged);
    assert!(report.iterations.last().unwrap().cost.track_offsets > 0.0);
    // What the data identify is less than the offsets: their mean per landmark is the
    // landmark's position, and their mean per robot moves with the robot's trajectory (nothing
    // but the prior holds a robot's poses in place against all its tracks' offsets shifted
    // together). So compare the two-way residuals, both means removed, of truth and estimate.
    let p = &scene.problem;
    let keys: Vec<TrackKey> = truth.keys().copied().collect();
    let residuals = |offset: &dyn Fn(&TrackKey) -> Vector2<f64>| -> Vec<Vector2<f64>> {
        let mut values: Vec<Vector2<f64>> = keys.iter().map(offset).collect();
        for _ in 0..50 {
            for group in [|k: &TrackKey| k.track as usize, |k: &TrackKey| 100 + k.robot] {
                let mut sums: BTreeMap<usize, (Vector2<f64>, f64)> = BTreeMap::new();
                for (k, v) in keys.iter().zip(&values) {
                    let e = sums.entry(group(k)).or_insert((Vector2::zeros(), 0.0));
                    e.0 += v;
                    e.1 += 1.0;
                }
                for (k, v) in keys.iter().zip(values.iter_mut()) {
                    let (sum, n) = sums[&group(k)];
                    *v -= sum / n;
                }
            }
        }
        values
    };
    let (true_residuals, estimated) = (residuals(&|k| truth[k]), residuals(&|k| p.track_offset(*k)));
    let dot: f64 = true_residuals.iter().zip(&estimated).map(|(t, e)| t.dot(e)).sum();
    let norm = |v: &[Vector2<f64>]| v.iter().map(|x| x.norm_squared()).sum::<f64>().sqrt();
    let correlation = dot / (norm(&true_residuals) * norm(&estimated));
    assert!(correlation > 0.9, "estimated offsets correlate {correlation:.3} with the true ones");
    let spread = p.track_offset_spread().unwrap();
    assert!(spread > 0.02 && spread < 0.08, "spread {spread}");
}

/// Gives every track of `scene` an offset drawn from `N(0, std_m² I)` (see [`offset_track`]).
fn offset_every_track(scene: &mut Scene, std_m: f64, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let offsets = Normal::new(0.0, std_m).unwrap();
    for r in 0..scene.problem.robots.len() {
        for j in 0..scene.true_landmarks.len() as u32 {
            let b = Vector2::new(offsets.sample(&mut rng), offsets.sample(&mut rng));
            offset_track(scene, r, j, b, &mut rng);
        }
    }
}

#[test]
fn with_track_offsets_the_halves_of_a_landmark_each_robot_sees_off_join() {
    // As `the_local_search_joins_a_landmark_held_twice_by_different_robots`, but each robot
    // sees each landmark 4 cm off (σ per axis), the same way every time: without the offsets in
    // the model, sixty observations per track make the halves' few centimetres apart decisive,
    // and the map keeps landmark 2 twice; with them it is one.
    let mut scene = scene(14, &SIX, &FOUR_CIRCLES, 60);
    offset_every_track(&mut scene, 0.04, 14);
    let p = &mut scene.problem;
    hold_landmark_2_twice(p);
    let key = |robot| TrackKey { robot, track: 2 };
    // EM, then the objective-scored local search (the gated step is left out: it judges by
    // its own χ² gate, not by the objective whose misspecification this is about).
    let run = |p: &mut EmProblem, track_offsets| {
        let config = EmConfig { association: None, track_offsets, ..EmConfig::default() };
        refine(p, &config).unwrap();
        assoc::local_search(p, &LocalSearchConfig::default(), &config);
    };
    let mut without = p.clone();
    run(&mut without, None);
    assert!(!same_landmark(&without, key(0), key(2)) && !same_landmark(&without, key(1), key(3)));
    assert_eq!(used_landmarks(&without), 7);
    run(p, Some(TrackOffsetPrior { std_m: 0.04 }));
    assert_landmark_2_once(p);
}

#[test]
fn with_track_offsets_two_landmarks_no_robot_saw_both_of_stay_apart() {
    // Two halves of `k_a` and `k_b` tracks whose points stand `d` apart cost about
    // `k_a k_b / (k_a + k_b) · d² / σ_b²` to join, against the `2 ln n` ≈ 19 a landmark costs:
    // with two robots on each side and σ_b = 0.04 m, landmarks more than about 0.18 m apart that
    // no robot saw both of stay two. Here they stand 0.3 m apart, each seen off by its robots.
    let mut landmarks = SIX.to_vec();
    landmarks.push([-3.3, 3.0]);
    let mut scene = scene(15, &landmarks, &FOUR_CIRCLES, 60);
    offset_every_track(&mut scene, 0.04, 15);
    let p = &mut scene.problem;
    see_landmark_3_or_6(p);
    let config = EmConfig { track_offsets: Some(TrackOffsetPrior { std_m: 0.04 }), ..EmConfig::default() };
    refine(p, &config).unwrap();
    assert!(!same_landmark(p, TrackKey { robot: 0, track: 3 }, TrackKey { robot: 2, track: 6 }));
    assert_eq!(used_landmarks(p), 7);
}

#[test]
fn the_local_search_regroups_two_landmarks_whose_tracks_are_crossed() {
    // Landmark 6 stands 0.27 m from landmark 3; every robot sees both. The online alignment
    // left robots 2–3's views of landmark 3 in a cluster with robot 0's view of landmark 6,
    // and the other robots' views of landmark 6 as a landmark of their own (what MR.CLAM
    // dataset 6's tubes 6 and 7 ended as, docs/BENCHMARKS.md).
    let mut landmarks = SIX.to_vec();
    landmarks.push([-3.27, 3.0]);
    let mut scene = scene(16, &landmarks, &FOUR_CIRCLES, 60);
    offset_every_track(&mut scene, 0.04, 16);
    let p = &mut scene.problem;
    let key = |robot, track| TrackKey { robot, track };
    for robot in 0..4 {
        for track in [3, 6] {
            assert!(p.assignment.contains_key(&key(robot, track)), "robot {robot} sees landmark {track}");
        }
    }
    let alone = p.landmarks.len();
    p.landmarks.push(p.landmarks[6] + Vector2::new(0.05, 0.05));
    for robot in [2, 3] {
        p.assignment.insert(key(robot, 3), 6);
    }
    for robot in 1..4 {
        p.assignment.insert(key(robot, 6), alone);
    }
    let config = EmConfig {
        association: None,
        track_offsets: Some(TrackOffsetPrior { std_m: 0.04 }),
        ..EmConfig::default()
    };
    refine(p, &config).unwrap();
    // One re-partition of a pair puts every view of one of the two landmarks together (the
    // other landmark is then held twice, which a merge joins).
    let mut once = p.clone();
    assert!(assoc::regroup_once(&mut once, &LocalSearchConfig::default(), &config));
    let together = |q: &EmProblem, track| (1..4).all(|r| same_landmark(q, key(0, track), key(r, track)));
    assert!(together(&once, 3) || together(&once, 6));
    assoc::local_search(p, &LocalSearchConfig::default(), &config);
    for robot in 1..4 {
        assert!(same_landmark(p, key(0, 3), key(robot, 3)), "robot {robot}'s landmark 3");
        assert!(same_landmark(p, key(0, 6), key(robot, 6)), "robot {robot}'s landmark 6");
    }
    assert_eq!(used_landmarks(p), 7);
}
