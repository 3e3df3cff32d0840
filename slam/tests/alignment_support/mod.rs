//! Simulated landmark maps for the alignment tests and `examples/landmark_alignment_rates.rs`:
//! a random landmark field, robots at unknown random start poses, each reporting noisy
//! estimates (per-landmark anisotropic covariances, σ 0.05–0.3 m) of the landmarks it saw,
//! under shuffled robot-local ids.

#![allow(dead_code)] // each includer uses a part

use fleetmap_slam::alignment::AlignmentOutcome;
use fleetmap_slam::{LandmarkEstimate, Pose2, wrap_angle};
use nalgebra::{Matrix2, Vector2};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::f64::consts::PI;

pub fn gauss2(rng: &mut ChaCha8Rng, cov: &Matrix2<f64>) -> Vector2<f64> {
    let l = cov.cholesky().expect("sampling covariance is PD").l();
    l * Vector2::new(rng.sample(StandardNormal), rng.sample(StandardNormal))
}

/// An anisotropic covariance with principal σ's in `[lo, hi]` and a random orientation.
pub fn random_cov(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> Matrix2<f64> {
    let s1: f64 = rng.random_range(lo..hi);
    let s2: f64 = rng.random_range(lo..=s1);
    let phi: f64 = rng.random_range(0.0..PI);
    let (s, c) = phi.sin_cos();
    let r = Matrix2::new(c, -s, s, c);
    r * Matrix2::new(s1 * s1, 0.0, 0.0, s2 * s2) * r.transpose()
}

pub fn random_pose(rng: &mut ChaCha8Rng, half_extent_m: f64) -> Pose2 {
    Pose2::new(
        rng.random_range(-half_extent_m..half_extent_m),
        rng.random_range(-half_extent_m..half_extent_m),
        rng.random_range(-PI..PI),
    )
}

pub fn uniform_field(rng: &mut ChaCha8Rng, n: usize, half_side_m: f64) -> Vec<Vector2<f64>> {
    (0..n)
        .map(|_| {
            Vector2::new(
                rng.random_range(-half_side_m..half_side_m),
                rng.random_range(-half_side_m..half_side_m),
            )
        })
        .collect()
}

/// One robot's published map: the visible world landmarks in its own frame, noisy, with
/// random ids, shuffled. Returns the estimates and the world index of each.
pub fn robot_map(
    rng: &mut ChaCha8Rng,
    world: &[Vector2<f64>],
    visible: &[usize],
    world_from_robot: &Pose2,
) -> (Vec<LandmarkEstimate>, Vec<usize>) {
    let mut order = visible.to_vec();
    order.shuffle(rng);
    let mut ids: Vec<u32> = (0..order.len() as u32).map(|k| k * 7919 + rng.random_range(0..7919)).collect();
    ids.shuffle(rng);
    let estimates = order
        .iter()
        .zip(&ids)
        .map(|(&w, &id)| {
            let cov = random_cov(rng, 0.05, 0.3);
            let mean = world_from_robot.inverse_transform_point(&world[w]) + gauss2(rng, &cov);
            LandmarkEstimate { id, mean, cov }
        })
        .collect();
    (estimates, order)
}

/// Splits the landmarks along a random direction: the first robot sees the lowest `fraction`,
/// the second the highest `fraction` (overlap `2·fraction − 1` of all landmarks).
pub fn overlapping_views(
    rng: &mut ChaCha8Rng,
    world: &[Vector2<f64>],
    fraction: f64,
) -> (Vec<usize>, Vec<usize>) {
    let phi: f64 = rng.random_range(-PI..PI);
    let u = Vector2::new(phi.cos(), phi.sin());
    let mut by_s: Vec<usize> = (0..world.len()).collect();
    by_s.sort_by(|&i, &j| u.dot(&world[i]).total_cmp(&u.dot(&world[j])));
    let k = (fraction * world.len() as f64).round() as usize;
    (by_s[..k].to_vec(), by_s[world.len() - k..].to_vec())
}

/// Errors of an estimated `a_from_b`: rotation [rad] and the largest displacement of B's
/// landmarks (true positions) between the estimated and the true transform [m] — the error
/// where the maps are, independent of how far B's origin is from its landmarks.
pub fn alignment_error(est: &Pose2, truth: &Pose2, b_points: &[Vector2<f64>]) -> (f64, f64) {
    let rot = wrap_angle(est.theta - truth.theta).abs();
    let disp = b_points
        .iter()
        .map(|p| (est.transform_point(p) - truth.transform_point(p)).norm())
        .fold(0.0, f64::max);
    (rot, disp)
}

#[derive(Default, Debug)]
pub struct Tally {
    pub runs: usize,
    pub correct: usize,
    pub wrong: usize,
    pub loose: usize,
    pub refused: usize,
}

impl Tally {
    pub fn classify(
        &mut self,
        outcome: &AlignmentOutcome,
        truth: &Pose2,
        b_points: &[Vector2<f64>],
    ) -> Option<(f64, f64)> {
        self.runs += 1;
        match outcome.aligned() {
            None => {
                self.refused += 1;
                None
            }
            Some(al) => {
                let (rot, disp) = alignment_error(&al.a_from_b, truth, b_points);
                if disp > 1.0 || rot > 10f64.to_radians() {
                    self.wrong += 1;
                } else if disp < 0.3 && rot < 3f64.to_radians() {
                    self.correct += 1;
                } else {
                    self.loose += 1;
                }
                Some((rot, disp))
            }
        }
    }
}

/// Two robots with partially overlapping views of one field (the success-rate scenario): 40–60
/// landmarks uniform in 30 × 30 m, start poses uniform in ±20 m and any heading, each robot
/// seeing 60–70 % of the field along a random direction.
pub struct OverlapScene {
    pub map_a: Vec<LandmarkEstimate>,
    pub map_b: Vec<LandmarkEstimate>,
    /// World landmark index of each estimate.
    pub truth_a: Vec<usize>,
    pub truth_b: Vec<usize>,
    pub a_from_b: Pose2,
    /// B's landmarks at their true positions in B's frame.
    pub b_points: Vec<Vector2<f64>>,
    /// Landmarks both robots saw.
    pub shared: usize,
    pub landmarks: usize,
    /// The generator, positioned after the scene, for the alignment's own draws.
    pub rng: ChaCha8Rng,
}

impl OverlapScene {
    pub fn generate(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = rng.random_range(40..=60);
        let world = uniform_field(&mut rng, n, 15.0);
        Self::partial_views(rng, &world)
    }

    /// Two robots seeing 60–70 % each of `world` along a random direction, from random starts.
    pub fn partial_views(mut rng: ChaCha8Rng, world: &[Vector2<f64>]) -> Self {
        let fraction = rng.random_range(0.6..0.7);
        let (seen_a, seen_b) = overlapping_views(&mut rng, world, fraction);
        let world_from_a = random_pose(&mut rng, 20.0);
        let world_from_b = random_pose(&mut rng, 20.0);
        let (map_a, truth_a) = robot_map(&mut rng, world, &seen_a, &world_from_a);
        let (map_b, truth_b) = robot_map(&mut rng, world, &seen_b, &world_from_b);
        let a_from_b = world_from_a.inverse().compose(&world_from_b);
        let b_points = truth_b.iter().map(|&w| world_from_b.inverse_transform_point(&world[w])).collect();
        let shared = seen_a.iter().filter(|w| seen_b.contains(w)).count();
        Self { map_a, map_b, truth_a, truth_b, a_from_b, b_points, shared, landmarks: world.len(), rng }
    }
}

/// Maps that must never be merged, from one seed: two halves of one field with a 2 m band
/// between them that nobody saw, and then (`unrelated`) two unrelated fields of the same
/// density, fully seen.
pub struct NullScenes {
    pub halves: (Vec<LandmarkEstimate>, Vec<LandmarkEstimate>),
    world: Vec<Vector2<f64>>,
    world_from_a: Pose2,
    world_from_b: Pose2,
}

impl NullScenes {
    /// The halves; `rng` is then used by their alignment before [`Self::unrelated`].
    pub fn halves(rng: &mut ChaCha8Rng) -> Self {
        let n = rng.random_range(40..=60);
        let world = uniform_field(rng, n, 15.0);
        let (low, high) = overlapping_views(rng, &world, 0.5);
        let world_from_a = random_pose(rng, 20.0);
        let world_from_b = random_pose(rng, 20.0);
        let (map_a, _) = robot_map(rng, &world, &low, &world_from_a);
        let (map_b, _) = robot_map(rng, &world, &high, &world_from_b);
        Self { halves: (map_a, map_b), world, world_from_a, world_from_b }
    }

    /// The whole field against an unrelated one, at the same start poses.
    pub fn unrelated(&self, rng: &mut ChaCha8Rng) -> (Vec<LandmarkEstimate>, Vec<LandmarkEstimate>) {
        let n_other = rng.random_range(40..=60);
        let other = uniform_field(rng, n_other, 15.0);
        let all_a: Vec<usize> = (0..self.world.len()).collect();
        let all_b: Vec<usize> = (0..other.len()).collect();
        let (map_a, _) = robot_map(rng, &self.world, &all_a, &self.world_from_a);
        let (map_b, _) = robot_map(rng, &other, &all_b, &self.world_from_b);
        (map_a, map_b)
    }
}
