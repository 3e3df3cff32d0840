//! A tiny planar world of line segments and a lidar raycaster for the grid and scan-matching
//! tests (and the grid bench): a room with a box, a pillar, an angled wall and a stub wall,
//! so that no pose in its free centre looks like another nearby; and a corridor whose ends are
//! out of range, the textbook degenerate case of scan matching.

// Each test binary uses a different subset of these helpers.
#![allow(dead_code)]

use fleetmap_slam::Pose2;
use fleetmap_slam::grid::{GridConfig, InverseSensorModel, OccupancyGrid, Scan};
use nalgebra::Vector2;
use rand::Rng;
use rand_distr::{Distribution, Normal};
use std::f64::consts::PI;

/// A wall from `a` to `b` [m].
#[derive(Debug, Clone, Copy)]
pub struct Segment {
    pub a: Vector2<f64>,
    pub b: Vector2<f64>,
}

fn seg(ax: f64, ay: f64, bx: f64, by: f64) -> Segment {
    Segment { a: Vector2::new(ax, ay), b: Vector2::new(bx, by) }
}

fn rectangle(x0: f64, y0: f64, x1: f64, y1: f64) -> [Segment; 4] {
    [seg(x0, y0, x1, y0), seg(x1, y0, x1, y1), seg(x1, y1, x0, y1), seg(x0, y1, x0, y0)]
}

/// An 8.5 m × 6.2 m room straddling the origin, with clutter around a free centre.
pub fn room() -> Vec<Segment> {
    let mut walls = rectangle(-4.0, -3.0, 4.5, 3.2).to_vec();
    walls.extend(rectangle(1.5, 0.8, 2.5, 1.6)); // a box
    walls.extend(rectangle(-2.4, -1.6, -2.0, -1.2)); // a pillar
    walls.push(seg(-3.6, 1.2, -2.2, 2.7)); // an angled wall
    walls.push(seg(0.5, -3.0, 0.5, -2.0)); // a stub from the bottom wall
    walls
}

/// Poses in the room's free centre: x ∈ [−1.2, 1.0], y ∈ [−1.2, 0.5] is clear of every wall.
pub fn random_room_pose(rng: &mut impl Rng) -> Pose2 {
    Pose2::new(rng.random_range(-1.2..1.0), rng.random_range(-1.2..0.5), rng.random_range(-PI..PI))
}

/// A corridor 1.6 m wide and 30 m long along x, centred on the origin.
pub fn corridor() -> Vec<Segment> {
    vec![seg(-15.0, -0.8, 15.0, -0.8), seg(-15.0, 0.8, 15.0, 0.8)]
}

/// A 360-beam lidar.
#[derive(Debug, Clone, Copy)]
pub struct Lidar {
    pub beams: usize,
    pub range_min_m: f64,
    pub range_max_m: f64,
    /// Gaussian range noise [m].
    pub range_std_m: f64,
}

pub const LIDAR: Lidar = Lidar { beams: 360, range_min_m: 0.05, range_max_m: 8.0, range_std_m: 0.01 };

/// Distance along the ray from `origin` in direction `dir` (unit) to the nearest wall.
pub fn cast(world: &[Segment], origin: &Vector2<f64>, dir: &Vector2<f64>) -> Option<f64> {
    let cross = |a: &Vector2<f64>, b: &Vector2<f64>| a.x * b.y - a.y * b.x;
    world
        .iter()
        .filter_map(|s| {
            let e = s.b - s.a;
            let denom = cross(dir, &e);
            if denom.abs() < 1e-12 {
                return None;
            }
            let ao = s.a - origin;
            let t = cross(&ao, &e) / denom;
            let u = cross(&ao, dir) / denom;
            (t > 0.0 && (0.0..=1.0).contains(&u)).then_some(t)
        })
        .min_by(f64::total_cmp)
}

/// One full-circle scan from `world_from_sensor`, with Gaussian range noise; beams that hit
/// nothing within range report +∞ (no return).
pub fn raycast(world: &[Segment], world_from_sensor: &Pose2, lidar: &Lidar, rng: &mut impl Rng) -> Scan {
    let increment = 2.0 * PI / lidar.beams as f64;
    let noise = Normal::new(0.0, lidar.range_std_m).unwrap();
    let origin = world_from_sensor.translation();
    let ranges_m = (0..lidar.beams)
        .map(|i| {
            let angle = world_from_sensor.theta - PI + i as f64 * increment;
            match cast(world, &origin, &Vector2::new(angle.cos(), angle.sin())) {
                Some(r) if r < lidar.range_max_m => (r + noise.sample(rng)) as f32,
                _ => f32::INFINITY,
            }
        })
        .collect();
    Scan {
        angle_min_rad: -PI,
        angle_increment_rad: increment,
        range_min_m: lidar.range_min_m,
        range_max_m: lidar.range_max_m,
        ranges_m,
    }
}

/// A map of `world` from noisy scans at known `poses`.
pub fn build_map(world: &[Segment], poses: &[Pose2], lidar: &Lidar, rng: &mut impl Rng) -> OccupancyGrid {
    let mut grid = OccupancyGrid::new(GridConfig::default()).unwrap();
    let model = InverseSensorModel::default();
    for pose in poses {
        let scan = raycast(world, pose, lidar, rng);
        grid.integrate_scan(&model, pose, &scan).unwrap();
    }
    grid
}

/// Mapping poses that together see every wall of the room.
pub fn room_mapping_poses() -> Vec<Pose2> {
    vec![
        Pose2::new(0.0, 0.0, 0.0),
        Pose2::new(-1.0, -1.0, 0.5),
        Pose2::new(0.8, 0.3, -1.0),
        Pose2::new(-0.5, 0.4, 2.0),
    ]
}

/// A 10 m × 8 m room with a 4 m × 3 m inner block and a pillar, so that a robot circling the
/// block drives a loop (the grid-SLAM and MCL tests).
pub fn loop_room() -> Vec<Segment> {
    let mut walls = rectangle(0.0, 0.0, 10.0, 8.0).to_vec();
    walls.extend(rectangle(3.0, 2.5, 7.0, 5.5)); // the inner block
    walls.extend(rectangle(8.8, 3.6, 9.2, 4.0)); // a pillar in the right aisle
    walls.push(seg(0.0, 6.5, 1.0, 8.0)); // a corner cut
    walls
}

/// The outer walls of [`loop_room`] and the inner block (the wall lines a map must not
/// double).
pub fn loop_room_long_walls() -> Vec<Segment> {
    let mut walls = rectangle(0.0, 0.0, 10.0, 8.0).to_vec();
    walls.extend(rectangle(3.0, 2.5, 7.0, 5.5));
    walls
}

/// True poses of one counter-clockwise loop around the block of [`loop_room`], starting and
/// ending at (1.5, 1.25) facing +x: straight legs in steps of at most `step_m`, and each 90°
/// corner turned on the spot in three 30° steps.
pub fn loop_path(step_m: f64) -> Vec<Pose2> {
    let corners = [(1.5, 1.25), (8.5, 1.25), (8.5, 6.75), (1.5, 6.75), (1.5, 1.25)];
    let mut poses = vec![Pose2::new(1.5, 1.25, 0.0)];
    for (leg, w) in corners.windows(2).enumerate() {
        let heading = leg as f64 * PI / 2.0;
        let (dx, dy) = (w[1].0 - w[0].0, w[1].1 - w[0].1);
        let length = f64::hypot(dx, dy);
        let steps = (length / step_m).ceil() as usize;
        for k in 1..=steps {
            let t = k as f64 / steps as f64;
            poses.push(Pose2::new(w[0].0 + t * dx, w[0].1 + t * dy, heading));
        }
        if leg < 3 {
            for k in 1..=3 {
                poses.push(Pose2::new(w[1].0, w[1].1, heading + k as f64 * PI / 6.0));
            }
        }
    }
    poses
}

/// Perpendicular distance from `p` to the segment's line, and whether `p` projects onto the
/// segment at least `inset_m` from both ends.
pub fn distance_to_wall(wall: &Segment, p: &Vector2<f64>, inset_m: f64) -> (f64, bool) {
    let e = wall.b - wall.a;
    let length = e.norm();
    let u = e / length;
    let along = (p - wall.a).dot(&u);
    let across = (p - wall.a).perp(&u).abs();
    (across, along >= inset_m && along <= length - inset_m)
}
