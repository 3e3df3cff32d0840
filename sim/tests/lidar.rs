//! The lidar: ray casting agrees with an independent brute force, a scan of a square room
//! matches the closed form, noise and dropouts match the configuration, scans are
//! deterministic, and a lidar changes nothing else in a run.

use fleetmap_sim::{
    Lidar, LidarConfig, MountPose, RobotStep, Scenario, SimStep, Simulation, Wall, World, scenarios,
};
use fleetmap_slam::Pose2;
use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A lidar with no noise, no dropouts, 360 beams over 360 degrees.
fn ideal(max_range_m: f64) -> LidarConfig {
    LidarConfig {
        beams: 360,
        fov_deg: 360.0,
        angle_min_deg: None,
        max_range_m,
        range_std_m: 0.0,
        dropout_probability: 0.0,
        period_steps: 1,
        robot_from_sensor: MountPose::default(),
    }
}

/// The walls of the rectangle `[x0, x1] x [y0, y1]`.
fn room(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<Wall> {
    let c = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]];
    (0..4).map(|i| Wall { a: c[i], b: c[(i + 1) % 4] }).collect()
}

/// Nearest hit by brute force in the ray's own frame (the ray is the positive x axis there):
/// a wall is hit where it crosses that axis. Independent of the crate's arithmetic.
fn brute_force_range(walls: &[Wall], origin: [f64; 2], angle_rad: f64, max_range_m: f64) -> Option<f64> {
    let ray = Pose2::new(origin[0], origin[1], angle_rad);
    let mut best: Option<f64> = None;
    for w in walls {
        let a = ray.inverse_transform_point(&Vector2::new(w.a[0], w.a[1]));
        let b = ray.inverse_transform_point(&Vector2::new(w.b[0], w.b[1]));
        if (a.y > 0.0) == (b.y > 0.0) || a.y == b.y {
            continue; // both ends on one side of the ray's line (or parallel to it)
        }
        let x = a.x + (b.x - a.x) * (-a.y) / (b.y - a.y);
        if (0.0..=max_range_m).contains(&x) && best.is_none_or(|r| x < r) {
            best = Some(x);
        }
    }
    best
}

#[test]
fn ray_casts_agree_with_an_independent_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let mut u = move |lo: f64, hi: f64| lo + (hi - lo) * rng.random::<f64>();
    let (mut rays, mut hits) = (0usize, 0usize);
    for case in 0..40 {
        let size_m = [20.0, 80.0, 250.0][case % 3];
        let count = [30, 300, 1000][case % 3];
        let walls: Vec<Wall> = (0..count)
            .map(|_| {
                let a = [u(0.0, size_m), u(0.0, size_m)];
                let (len_m, dir) = (u(0.2, size_m / 4.0), u(-3.2, 3.2));
                Wall { a, b: [a[0] + len_m * dir.cos(), a[1] + len_m * dir.sin()] }
            })
            .collect();
        let world = World::new(Vec::new(), walls.clone(), None).unwrap();
        for _ in 0..500 {
            let origin = [u(-10.0, size_m + 10.0), u(-10.0, size_m + 10.0)];
            let (angle, max_range_m) = (u(-3.2, 3.2), u(1.0, size_m));
            let fast = world.cast_ray(origin, angle, max_range_m);
            let slow = brute_force_range(&walls, origin, angle, max_range_m);
            match (fast, slow) {
                (Some(hit), Some(r)) => {
                    assert!((hit.range_m - r).abs() < 1e-9 * size_m, "case {case}: {hit:?} vs {r}");
                    // The hit point lies on the wall reported.
                    let w = walls[hit.wall];
                    let p = [origin[0] + hit.range_m * angle.cos(), origin[1] + hit.range_m * angle.sin()];
                    let cross = (w.b[0] - w.a[0]) * (p[1] - w.a[1]) - (w.b[1] - w.a[1]) * (p[0] - w.a[0]);
                    assert!(cross.abs() / w.length_m() < 1e-8 * size_m, "case {case}: off the wall");
                    hits += 1;
                }
                (None, None) => {}
                other => {
                    panic!("case {case}: origin {origin:?} angle {angle} range {max_range_m}: {other:?}")
                }
            }
            rays += 1;
        }
    }
    assert!(hits > rays / 5 && hits < rays * 4 / 5, "{hits} of {rays}");
}

#[test]
fn a_scan_of_a_square_room_matches_the_closed_form() {
    // A 10 x 10 m room; the robot off centre and turned, the lidar mounted ahead and yawed.
    let world = World::new(Vec::new(), room(0.0, 0.0, 10.0, 10.0), None).unwrap();
    let mount = MountPose { x_m: 0.3, y_m: -0.1, theta_deg: 20.0 };
    let lidar = Lidar::new(&LidarConfig { robot_from_sensor: mount, ..ideal(30.0) }).unwrap();
    let robot = Pose2::new(3.0, 6.5, 0.7);
    let (scan, truth) = lidar.scan(&robot, &world, 12.5, &mut ChaCha8Rng::seed_from_u64(0));

    let sensor = robot.compose(&mount.to_pose());
    assert_eq!(truth.world_from_sensor, sensor);
    assert_eq!(scan.stamp_s, 12.5);
    assert_eq!(scan.ranges_m.len(), 360);
    assert_eq!(scan.max_range_m, 30.0);
    for (i, (&measured, &true_m)) in scan.ranges_m.iter().zip(&truth.ranges_m).enumerate() {
        let phi = sensor.theta + scan.angle_rad(i);
        let (c, s) = (phi.cos(), phi.sin());
        // Range to the wall the beam points at: the perpendicular distance d over cos(angle
        // to the wall's normal), the smaller over the x and y walls.
        let to_x_wall = if c > 0.0 { (10.0 - sensor.x) / c } else { -sensor.x / c };
        let to_y_wall = if s > 0.0 { (10.0 - sensor.y) / s } else { -sensor.y / s };
        let expected = to_x_wall.min(to_y_wall);
        assert!((true_m - expected).abs() < 1e-9, "beam {i}: {true_m} vs {expected}");
        assert!((f64::from(measured) - expected).abs() < 1e-5, "beam {i}: {measured} vs {expected}");
    }
    // Every return, mapped into the world, lies on the room's border.
    for (i, p) in scan.points_in_sensor() {
        let w = sensor.transform_point(&Vector2::new(p[0], p[1]));
        let border_m = w.x.min(10.0 - w.x).min(w.y).min(10.0 - w.y);
        assert!(border_m.abs() < 1e-5, "beam {i} at {w:?}");
    }
}

#[test]
fn beams_beyond_max_range_return_nothing() {
    // Three walls; the open side and everything beyond 5 m return nothing.
    let mut walls = room(-2.0, -2.0, 2.0, 2.0);
    walls.remove(1); // the wall at x = 2
    let world = World::new(Vec::new(), walls, None).unwrap();
    let lidar = Lidar::new(&ideal(5.0)).unwrap();
    let (scan, truth) = lidar.scan(&Pose2::identity(), &world, 0.0, &mut ChaCha8Rng::seed_from_u64(0));
    let beam_at = |deg: f64| ((deg + 180.0) as usize) % 360;
    assert_eq!(scan.ranges_m[beam_at(0.0)], f32::INFINITY); // the open side
    assert_eq!(truth.ranges_m[beam_at(0.0)], f64::INFINITY);
    assert!((scan.ranges_m[beam_at(90.0)] - 2.0).abs() < 1e-6);
    assert!((scan.ranges_m[beam_at(180.0)] - 2.0).abs() < 1e-6);
    let short = Lidar::new(&ideal(1.9)).unwrap();
    let (scan, _) = short.scan(&Pose2::identity(), &world, 0.0, &mut ChaCha8Rng::seed_from_u64(0));
    assert!(scan.ranges_m.iter().all(|r| *r == f32::INFINITY));
    assert_eq!(scan.points_in_sensor().count(), 0);
}

/// Mean and standard deviation.
fn mean_std(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

#[test]
fn range_noise_has_the_configured_mean_and_std() {
    let world = World::new(Vec::new(), room(-6.0, -4.0, 7.0, 5.0), None).unwrap();
    let std_m = 0.02;
    let lidar = Lidar::new(&LidarConfig { range_std_m: std_m, ..ideal(20.0) }).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let pose = Pose2::new(0.5, -0.3, 0.2);
    let mut errors = Vec::new();
    for k in 0..300 {
        let (scan, truth) = lidar.scan(&pose, &world, f64::from(k) * 0.1, &mut rng);
        for (&m, &t) in scan.ranges_m.iter().zip(&truth.ranges_m) {
            assert!(t.is_finite() && m.is_finite(), "a closed room always returns");
            errors.push(f64::from(m) - t);
        }
    }
    let n = errors.len() as f64;
    let (mean, std) = mean_std(&errors);
    // 5 sigma bounds: the mean's std is σ/√n, the sample std's is about σ/√(2n).
    assert!(mean.abs() < 5.0 * std_m / n.sqrt(), "bias {mean}");
    assert!((std / std_m - 1.0).abs() < 5.0 / (2.0 * n).sqrt(), "std {std}");
    // Gaussian shape: 68.27 % within one sigma.
    let within = errors.iter().filter(|e| e.abs() < std_m).count() as f64 / n;
    let p = 0.6827;
    assert!((within - p).abs() < 5.0 * (p * (1.0 - p) / n).sqrt(), "{within} within 1 sigma");
}

#[test]
fn dropouts_happen_at_the_configured_rate() {
    let world = World::new(Vec::new(), room(-6.0, -4.0, 7.0, 5.0), None).unwrap();
    for p in [0.0, 0.07, 0.3, 1.0] {
        let lidar =
            Lidar::new(&LidarConfig { dropout_probability: p, range_std_m: 0.01, ..ideal(20.0) }).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let (mut dropped, mut beams) = (0usize, 0usize);
        for _ in 0..200 {
            let (scan, truth) = lidar.scan(&Pose2::new(1.0, 1.0, -0.4), &world, 0.0, &mut rng);
            for (&m, &t) in scan.ranges_m.iter().zip(&truth.ranges_m) {
                assert!(t.is_finite());
                dropped += usize::from(m == f32::INFINITY);
                beams += 1;
            }
        }
        let rate = dropped as f64 / beams as f64;
        let tolerance = 5.0 * (p * (1.0 - p) / beams as f64).sqrt();
        assert!((rate - p).abs() <= tolerance, "p = {p}: rate {rate}");
    }
}

#[test]
fn scans_repeat_for_a_seed_and_differ_between_seeds() {
    let scenario = scenarios::load("office").unwrap();
    let scans = |seed| -> Vec<Vec<u32>> {
        Simulation::new(&scenario, seed)
            .unwrap()
            .take(50)
            .flat_map(|s| s.robots)
            .map(|r| r.lidar.unwrap().ranges_m.iter().map(|x| x.to_bits()).collect())
            .collect()
    };
    assert_eq!(scans(3), scans(3));
    assert_ne!(scans(3), scans(4));
    // The controller steers by the true pose, so true poses, and with them the true ranges,
    // do not depend on the seed of an explicit world; only the noise does.
    let truth = |seed| -> Vec<Vec<f64>> {
        Simulation::new(&scenario, seed)
            .unwrap()
            .take(5)
            .flat_map(|s| s.robots)
            .map(|r| r.lidar_truth.unwrap().ranges_m)
            .collect()
    };
    assert_eq!(truth(3), truth(4));
}

/// `step` with the lidar's output removed.
fn without_lidar(mut step: SimStep) -> SimStep {
    for r in &mut step.robots {
        r.lidar = None;
        r.lidar_truth = None;
    }
    step
}

#[test]
fn a_lidar_changes_nothing_else_in_a_run() {
    for name in scenarios::names() {
        let with = scenarios::load(name).unwrap();
        let mut without = with.clone();
        let mut with = with;
        match with.lidar {
            Some(_) => without.lidar = None,
            None => {
                with.lidar = Some(LidarConfig { range_std_m: 0.02, dropout_probability: 0.1, ..ideal(15.0) })
            }
        }
        let (a, b) = (Simulation::new(&with, 21).unwrap(), Simulation::new(&without, 21).unwrap());
        let mut steps = 0;
        for (x, y) in a.zip(b).take(300) {
            assert!(y.robots.iter().all(|r| r.lidar.is_none() && r.lidar_truth.is_none()));
            assert!(x.robots.iter().all(|r| r.lidar.is_some() && r.lidar_truth.is_some()));
            assert_eq!(without_lidar(x), y, "{name}");
            steps += 1;
        }
        assert_eq!(steps, 300, "{name}");
    }
}

#[test]
fn changing_the_lidar_leaves_the_other_streams_untouched() {
    let base = scenarios::load("warehouse").unwrap();
    let mut other = base.clone();
    let lidar = other.lidar.as_mut().unwrap();
    lidar.range_std_m *= 2.0;
    lidar.dropout_probability = 0.5;
    lidar.beams = 90;
    lidar.period_steps = 3;
    let (a, b) = (Simulation::new(&base, 2).unwrap(), Simulation::new(&other, 2).unwrap());
    for (x, y) in a.zip(b).take(200) {
        for r in &y.robots {
            assert_eq!(r.lidar.is_some(), y.step % 3 == 0);
        }
        assert_eq!(without_lidar(x), without_lidar(y));
    }
}

#[test]
fn scans_come_with_the_step_their_period_and_their_truth() {
    let mut scenario = scenarios::load("warehouse").unwrap();
    scenario.lidar.as_mut().unwrap().period_steps = 4;
    let mut sim = Simulation::new(&scenario, 1).unwrap();
    let lidar = sim.lidar().unwrap().clone();
    assert_eq!(lidar.robot_from_sensor(), Pose2::new(0.2, 0.0, 0.0));
    for step in sim.by_ref().take(120) {
        for r in &step.robots {
            let RobotStep { lidar: Some(scan), lidar_truth: Some(truth), .. } = r else {
                assert!(step.step % 4 != 0 && r.lidar.is_none() && r.lidar_truth.is_none());
                continue;
            };
            assert_eq!(step.step % 4, 0);
            assert_eq!(scan.stamp_s, step.t_s);
            assert_eq!(scan.ranges_m.len(), lidar.beam_count());
            assert_eq!(truth.ranges_m.len(), lidar.beam_count());
            assert_eq!(
                (scan.angle_min_rad, scan.angle_increment_rad),
                (lidar.angle_min_rad(), lidar.angle_increment_rad())
            );
            assert_eq!(truth.world_from_sensor, r.true_pose.compose(&lidar.robot_from_sensor()));
        }
    }
}

#[test]
fn shipped_lidar_scans_are_consistent_with_the_walls() {
    for name in ["office", "corridor_loop", "warehouse"] {
        let scenario = scenarios::load(name).unwrap();
        let config = scenario.lidar.unwrap();
        let sim = Simulation::new(&scenario, scenario.seed).unwrap();
        let world = sim.world().clone();
        let (mut hits, mut returns, mut dropped, mut beams) = (0usize, 0usize, 0usize, 0usize);
        for step in sim.take(300) {
            for r in &step.robots {
                let (scan, truth) = (r.lidar.as_ref().unwrap(), r.lidar_truth.as_ref().unwrap());
                let sensor = truth.world_from_sensor;
                for (i, (&m, &t)) in scan.ranges_m.iter().zip(&truth.ranges_m).enumerate() {
                    beams += 1;
                    if t.is_infinite() {
                        assert_eq!(m, f32::INFINITY, "{name}: a return from nothing");
                        continue;
                    }
                    hits += 1;
                    assert!(t <= config.max_range_m);
                    if m.is_infinite() {
                        dropped += 1;
                        continue;
                    }
                    returns += 1;
                    assert!((f64::from(m) - t).abs() < 6.0 * config.range_std_m, "{name}: {m} vs {t}");
                    // The true hit point is on a wall, and it is the nearest along the beam.
                    let angle = sensor.theta + scan.angle_rad(i);
                    let hit = world.cast_ray([sensor.x, sensor.y], angle, config.max_range_m).unwrap();
                    assert!((hit.range_m - t).abs() < 1e-9, "{name}: beam {i}");
                }
            }
        }
        let rate = dropped as f64 / hits as f64;
        let p = config.dropout_probability;
        assert!((rate - p).abs() < 5.0 * (p * (1.0 - p) / hits as f64).sqrt(), "{name}: dropout rate {rate}");
        // Indoors most beams find a wall.
        assert!(returns as f64 > 0.5 * beams as f64, "{name}: {returns} returns of {beams} beams");
    }
}

/// A 10 x 8 m room with one robot; `{world}` and `{lidar}` are filled in.
const ROOM: &str = r#"
name = "walls_only"
duration_s = 20.0

[world]
{world}

[[robots.list]]
waypoints = [[2.0, 2.0], [8.0, 2.0], [8.0, 6.0], [2.0, 6.0]]

[sensor]
max_range_m = 10.0

{lidar}
"#;

const ROOM_WALLS: &str = r#"walls = [
    { a = [0.0, 0.0], b = [10.0, 0.0] },
    { a = [10.0, 0.0], b = [10.0, 8.0] },
    { a = [10.0, 8.0], b = [0.0, 8.0] },
    { a = [0.0, 8.0], b = [0.0, 0.0] },
]"#;

fn room_scenario(world: &str, lidar: &str) -> String {
    ROOM.replace("{world}", world).replace("{lidar}", lidar)
}

#[test]
fn a_world_of_walls_alone_runs_with_a_lidar() {
    let lidar_table = "[lidar]\nbeams = 180\nmax_range_m = 15.0";
    let scenario = Scenario::from_toml_str(&room_scenario(ROOM_WALLS, lidar_table)).unwrap();
    let lidar = scenario.lidar.unwrap();
    let defaults = (lidar.fov_deg, lidar.angle_min_deg, lidar.range_std_m, lidar.dropout_probability);
    assert_eq!(defaults, (360.0, None, 0.01, 0.0));
    assert_eq!((lidar.period_steps, lidar.robot_from_sensor), (1, MountPose::default()));
    let sim = Simulation::new(&scenario, 0).unwrap();
    assert!(sim.world().landmarks().is_empty());
    let mut steps = 0;
    for step in sim {
        let r = &step.robots[0];
        assert!(r.observations.is_empty());
        assert!(r.lidar.as_ref().unwrap().ranges_m.iter().all(|m| m.is_finite()), "a closed room");
        steps += 1;
    }
    assert_eq!(steps, 200);
    // Walls without a `[lidar]` are still a world; no walls and no landmarks are not.
    assert!(Scenario::from_toml_str(&room_scenario(ROOM_WALLS, "")).is_ok());
    assert!(Scenario::from_toml_str(&room_scenario("walls = []", lidar_table)).is_err());
    // The landmark sensor works alongside: a landmark in the room is detected every scan.
    let with_landmark = format!("{ROOM_WALLS}\nlandmarks = [{{ id = 1, x_m = 5.0, y_m = 4.0 }}]");
    let scenario = Scenario::from_toml_str(&room_scenario(&with_landmark, lidar_table)).unwrap();
    let sim = Simulation::new(&scenario, 0).unwrap();
    assert!(sim.take(10).all(|s| s.robots[0].observations.len() == 1));
}
