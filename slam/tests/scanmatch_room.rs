//! Scan matching in a simulated room and corridor: a map built from noisy scans at known poses,
//! a new scan from an unmapped pose, and a prior perturbed by a known offset.
//!
//! Bounds follow from the grid, not from runs: a wall is known only to the cell it falls in,
//! so each wall's position in the map is biased by up to half a cell, and so is the pose that
//! best aligns a scan with the walls (per axis, ≤ r/2 = 2.5 cm at 5 cm). The same half cell at
//! the ≥ 3 m lever arm of most end points in the room bounds the rotation by
//! atan(0.025 / 3) ≈ 0.5°.

mod grid_support;

use fleetmap_slam::Pose2;
use fleetmap_slam::grid::{GridError, OccupancyGrid, Scan};
use fleetmap_slam::scanmatch::{Match, ScanMatchConfig, ScanMatchError, match_scan, match_scan_with_prior};
use fleetmap_slam::wrap_angle;
use grid_support::{LIDAR, build_map, corridor, random_room_pose, raycast, room, room_mapping_poses};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const HALF_CELL_M: f64 = 0.025;
const ROTATION_BOUND_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

fn room_map() -> OccupancyGrid {
    build_map(&room(), &room_mapping_poses(), &LIDAR, &mut ChaCha8Rng::seed_from_u64(1))
}

fn offset(pose: &Pose2, dx: f64, dy: f64, dtheta: f64) -> Pose2 {
    Pose2::new(pose.x + dx, pose.y + dy, pose.theta + dtheta)
}

#[track_caller]
fn assert_recovered(m: &Match, truth: &Pose2, what: &str) {
    let p = m.world_from_sensor;
    let (ex, ey, et) = (p.x - truth.x, p.y - truth.y, wrap_angle(p.theta - truth.theta));
    assert!(
        ex.abs() <= HALF_CELL_M && ey.abs() <= HALF_CELL_M && et.abs() <= ROTATION_BOUND_RAD,
        "{what}: error ({ex:.4} m, {ey:.4} m, {:.3}°), match {m:?}",
        et.to_degrees()
    );
}

#[track_caller]
fn assert_positive_definite(m: &Match) {
    let eigen = m.covariance.symmetric_eigen();
    assert!(eigen.eigenvalues.iter().all(|&e| e > 0.0), "covariance not positive definite: {}", m.covariance);
    assert_eq!(m.covariance, m.covariance.transpose());
}

#[test]
fn scanmatch_recovers_a_known_offset_within_half_a_cell() {
    let map = room_map();
    let config = ScanMatchConfig::default();
    for seed in 0..8u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        let truth = random_room_pose(&mut rng);
        let scan = raycast(&room(), &truth, &LIDAR, &mut rng);
        // The brief's offset (0.2 m, 0.1 m, 5°), in every sign combination across the seeds.
        let sign = |bit: u64| if seed >> bit & 1 == 0 { 1.0 } else { -1.0 };
        let prior = offset(&truth, 0.2 * sign(0), 0.1 * sign(1), 5f64.to_radians() * sign(2));
        let m = match_scan(&map, &scan, &prior, &config).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        assert_recovered(&m, &truth, &format!("seed {seed}"));
        assert_positive_definite(&m);
        assert!(m.score > config.min_score && m.correlative_score > config.min_score, "seed {seed}: {m:?}");
    }
}

#[test]
fn scanmatch_at_the_true_pose_stays_there() {
    let map = room_map();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let truth = Pose2::new(0.3, -0.4, 1.0);
    let scan = raycast(&room(), &truth, &LIDAR, &mut rng);
    let m = match_scan(&map, &scan, &truth, &ScanMatchConfig::default()).unwrap();
    assert_recovered(&m, &truth, "prior at the truth");
}

#[test]
fn scanmatch_far_outside_the_window_reports_no_match() {
    let map = room_map();
    let config = ScanMatchConfig::default();
    let offsets = [(1.5, -1.0, 0.0), (-1.2, 0.9, 0.0), (0.0, 0.0, 0.6), (0.9, 0.0, -0.4)];
    for (k, &(dx, dy, dtheta)) in offsets.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(200 + k as u64);
        let truth = random_room_pose(&mut rng);
        let scan = raycast(&room(), &truth, &LIDAR, &mut rng);
        let prior = offset(&truth, dx, dy, dtheta);
        match match_scan(&map, &scan, &prior, &config) {
            Err(ScanMatchError::NoMatch { .. }) => {}
            other => panic!(
                "offset {k} ({dx}, {dy}, {dtheta}) outside the window: expected NoMatch, got {other:?}"
            ),
        }
    }
}

/// The corridor world, a 6 m lidar, the map from 7 scans along its axis, and the random
/// number generator after mapping.
fn corridor_map() -> (Vec<grid_support::Segment>, grid_support::Lidar, OccupancyGrid, ChaCha8Rng) {
    let world = corridor();
    let lidar = grid_support::Lidar { range_max_m: 6.0, ..LIDAR };
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mapping: Vec<Pose2> = (-3..=3).map(|k| Pose2::new(2.0 * f64::from(k), 0.0, 0.0)).collect();
    let map = build_map(&world, &mapping, &lidar, &mut rng);
    (world, lidar, map, rng)
}

#[test]
fn scanmatch_in_a_corridor_is_uncertain_along_it_only() {
    let (world, lidar, map, mut rng) = corridor_map();
    let config = ScanMatchConfig::default();
    let truth = Pose2::new(0.3, 0.1, 0.02);
    let scan = raycast(&world, &truth, &lidar, &mut rng);
    let prior = offset(&truth, 0.1, 0.05, 2f64.to_radians());
    let m = match_scan(&map, &scan, &prior, &config).unwrap();
    // Across the corridor and in rotation the walls pin the pose down as in the room.
    let p = m.world_from_sensor;
    assert!((p.y - truth.y).abs() <= HALF_CELL_M, "y error {}", p.y - truth.y);
    assert!(
        wrap_angle(p.theta - truth.theta).abs() <= ROTATION_BOUND_RAD,
        "θ error {}",
        p.theta - truth.theta
    );
    assert_positive_definite(&m);
    let (sx, sy) = (m.covariance[(0, 0)].sqrt(), m.covariance[(1, 1)].sqrt());
    // Along it the walls say nothing: the lattice's score distribution spreads over many cells
    // of the window (its std is more than one cell, and at most the window's half-width),
    // while across it the pose is known to a small fraction of a cell.
    assert!(sx > 2.0 * HALF_CELL_M && sx <= config.linear_window_m, "σ_x = {sx}");
    assert!(sy < 0.2 * HALF_CELL_M, "σ_y = {sy}");
}

#[test]
fn scanmatch_with_a_prior_stays_at_the_prior_along_a_corridor() {
    // Along the corridor the walls say nothing, so the likelihood alone leaves the lattice
    // optimum anywhere in the window; a prior keeps it where the prior is, while the walls
    // still correct the lateral and angular offsets.
    let (world, lidar, map, mut rng) = corridor_map();
    let config = ScanMatchConfig::default();
    let prior_covariance = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(
        0.05f64.powi(2),
        0.05f64.powi(2),
        0.03f64.powi(2),
    ));
    let mut along_errors = Vec::new();
    for seed in 0..6u64 {
        let mut rng = ChaCha8Rng::seed_from_u64(200 + seed);
        let truth = Pose2::new(0.5 * seed as f64 - 1.0, 0.1, 0.02);
        let scan = raycast(&world, &truth, &lidar, &mut rng);
        let prior = offset(&truth, 0.04, 0.08, 1.5f64.to_radians());
        let m = match_scan_with_prior(&map, &scan, &prior, &prior_covariance, &config).unwrap();
        let p = m.world_from_sensor;
        assert!((p.y - truth.y).abs() <= HALF_CELL_M, "seed {seed}: y error {}", p.y - truth.y);
        assert!(
            wrap_angle(p.theta - truth.theta).abs() <= ROTATION_BOUND_RAD,
            "seed {seed}: θ error {}",
            p.theta - truth.theta
        );
        // Along the corridor: the prior's x, up to the lattice's cell and the refinement's
        // freedom of one lattice step either way.
        assert!((p.x - prior.x).abs() <= 0.05 + HALF_CELL_M, "seed {seed}: x {} vs prior {}", p.x, prior.x);
        along_errors.push((p.x - prior.x).abs());
    }
    // The test has teeth: without the prior the optimum wanders along the corridor.
    let unconstrained: Vec<f64> = (0..6u64)
        .map(|seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(200 + seed);
            let truth = Pose2::new(0.5 * seed as f64 - 1.0, 0.1, 0.02);
            let scan = raycast(&world, &truth, &lidar, &mut rng);
            let prior = offset(&truth, 0.04, 0.08, 1.5f64.to_radians());
            (match_scan(&map, &scan, &prior, &config).unwrap().world_from_sensor.x - prior.x).abs()
        })
        .collect();
    let worst = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
    assert!(worst(&unconstrained) > worst(&along_errors), "{unconstrained:?} vs {along_errors:?}");

    // A prior covariance that is not positive definite is refused, naming it.
    let scan = raycast(&world, &Pose2::new(0.0, 0.1, 0.0), &lidar, &mut rng);
    let singular = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(0.01, 0.0, 0.01));
    assert!(matches!(
        match_scan_with_prior(&map, &scan, &Pose2::new(0.0, 0.1, 0.0), &singular, &config),
        Err(ScanMatchError::InvalidParameter { name: "prior_covariance", .. })
    ));
}

#[test]
fn scanmatch_in_the_room_is_certain_in_every_direction() {
    // The counterpart of the corridor: walls in several directions and clutter constrain x, y
    // and θ alike, so every std is a small fraction of a lattice step.
    let map = room_map();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let truth = Pose2::new(-0.2, 0.1, -2.0);
    let scan = raycast(&room(), &truth, &LIDAR, &mut rng);
    let m = match_scan(&map, &scan, &offset(&truth, -0.1, 0.05, 0.03), &ScanMatchConfig::default()).unwrap();
    let std: Vec<f64> = (0..3).map(|i| m.covariance[(i, i)].sqrt()).collect();
    assert!(std[0] < 0.2 * HALF_CELL_M && std[1] < 0.2 * HALF_CELL_M, "σ = {std:?}");
    assert!(std[2] < m.angular_step_rad, "σ_θ = {} vs step {}", std[2], m.angular_step_rad);
}

#[test]
fn scanmatch_rejects_bad_inputs_naming_them() {
    let map = room_map();
    let scan = raycast(&room(), &Pose2::identity(), &LIDAR, &mut ChaCha8Rng::seed_from_u64(3));
    let prior = Pose2::identity();
    let bad = ScanMatchConfig { kernel_sigma_m: 0.0, ..Default::default() };
    assert!(matches!(
        match_scan(&map, &scan, &prior, &bad),
        Err(ScanMatchError::InvalidParameter { name: "kernel_sigma_m", .. })
    ));
    let bad = ScanMatchConfig { min_score: 1.0, ..Default::default() };
    assert!(matches!(
        match_scan(&map, &scan, &prior, &bad),
        Err(ScanMatchError::InvalidParameter { name: "min_score", .. })
    ));
    let nan = Pose2 { x: f64::NAN, ..prior };
    assert!(matches!(
        match_scan(&map, &scan, &nan, &Default::default()),
        Err(ScanMatchError::NonFinitePrior { .. })
    ));
    // Nothing within range: no end points to match.
    let blind = Scan { ranges_m: vec![f32::INFINITY; 360], ..scan.clone() };
    assert_eq!(
        match_scan(&map, &blind, &prior, &Default::default()),
        Err(ScanMatchError::TooFewPoints { usable: 0, required: 20 })
    );
    // A prior beyond the grid's 2³⁰ cells puts the end points there: an error naming the first
    // such point, not a search over wrapped cells.
    let beyond = Pose2::new(1e8, -3.0, 0.0);
    match match_scan(&map, &scan, &beyond, &Default::default()) {
        Err(ScanMatchError::Grid(GridError::OutOfBounds { what: "point", x_m, .. })) => {
            assert!((x_m - 1e8).abs() < 20.0, "the point lies near the prior, got x = {x_m}")
        }
        other => panic!("expected an out-of-bounds point, got {other:?}"),
    }
    let broken = Scan { range_max_m: f64::NAN, ..scan };
    assert!(matches!(match_scan(&map, &broken, &prior, &Default::default()), Err(ScanMatchError::Grid(_))));
}

#[test]
fn scanmatch_rejects_a_lattice_too_large_to_search() {
    let map = room_map();
    let scan = raycast(&room(), &Pose2::identity(), &LIDAR, &mut ChaCha8Rng::seed_from_u64(3));
    // ±20 m at 5 cm is 801² translations per rotation.
    let huge = ScanMatchConfig { linear_window_m: 20.0, ..Default::default() };
    assert!(matches!(
        match_scan(&map, &scan, &Pose2::identity(), &huge),
        Err(ScanMatchError::InvalidParameter { name: "linear_window_m, angular_window_rad", .. })
    ));
    let tiny_step = ScanMatchConfig { angular_step_rad: Some(1e-9), ..Default::default() };
    assert!(matches!(
        match_scan(&map, &scan, &Pose2::identity(), &tiny_step),
        Err(ScanMatchError::InvalidParameter { .. })
    ));
}
