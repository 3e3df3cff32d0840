//! The indoor scenarios (`office`, `corridor_loop`, `warehouse`): a typical lidar, robots
//! that never drive through or too close to a wall, and loops that close around obstacles.

use fleetmap_sim::{Scenario, Simulation, Wall, WorldGenerator, scenarios};
use std::collections::BTreeSet;

const INDOOR: [&str; 3] = ["office", "corridor_loop", "warehouse"];

/// Least distance from the robot's origin to any wall in any shipped scenario [m]: a small
/// robot's radius plus a margin. (The tightest spots are the office's 1.2 m doors.)
const CLEARANCE_M: f64 = 0.4;

fn distance_to_wall_m(p: [f64; 2], w: &Wall) -> f64 {
    let d = [w.b[0] - w.a[0], w.b[1] - w.a[1]];
    let t = (((p[0] - w.a[0]) * d[0] + (p[1] - w.a[1]) * d[1]) / (d[0] * d[0] + d[1] * d[1])).clamp(0.0, 1.0);
    (p[0] - w.a[0] - t * d[0]).hypot(p[1] - w.a[1] - t * d[1])
}

/// True when the segments `p -> q` and `w` share a point.
fn segments_touch(p: [f64; 2], q: [f64; 2], w: &Wall) -> bool {
    let orient = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])).signum()
    };
    let (d1, d2) = (orient(w.a, w.b, p), orient(w.a, w.b, q));
    let (d3, d4) = (orient(p, q, w.a), orient(p, q, w.b));
    // Only proper crossings matter here: touching would already break the clearance.
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

/// The scenario without its lidar: the true trajectories are the same, and it runs faster.
fn load_without_lidar(name: &str) -> Scenario {
    let mut scenario = scenarios::load(name).unwrap();
    scenario.lidar = None;
    scenario
}

#[test]
fn the_indoor_scenarios_are_shipped_with_a_typical_lidar() {
    let names: Vec<_> = scenarios::names().collect();
    for name in INDOOR {
        assert!(names.contains(&name), "{name} missing from {names:?}");
        let scenario = scenarios::load(name).unwrap();
        let lidar = scenario.lidar.unwrap_or_else(|| panic!("{name} has no lidar"));
        assert!((f64::from(lidar.period_steps) * scenario.dt_s - 0.1).abs() < 1e-12, "{name}: 10 Hz");
        assert!(lidar.beams >= 270 && (270.0..=360.0).contains(&lidar.fov_deg), "{name}");
        assert!((10.0..=30.0).contains(&lidar.max_range_m), "{name}");
        assert!((0.01..=0.02).contains(&lidar.range_std_m), "{name}");
        let sim = Simulation::new(&scenario, scenario.seed).unwrap();
        assert!(sim.robot_count() >= 2, "{name}");
        assert!(!sim.world().landmarks().is_empty(), "{name}: the landmark sensor has something to see");
    }
    let generator = |name| scenarios::load(name).unwrap().world.generator.unwrap();
    assert!(matches!(generator("office"), WorldGenerator::Rooms { .. }));
    assert!(matches!(generator("corridor_loop"), WorldGenerator::Corridor { .. }));
    assert!(matches!(generator("warehouse"), WorldGenerator::Aisles { rows: 8, sections: 3, .. }));
    let office = Simulation::new(&scenarios::load("office").unwrap(), 0).unwrap();
    assert_eq!(office.world().walls().len(), 52);
    let warehouse = Simulation::new(&scenarios::load("warehouse").unwrap(), 0).unwrap();
    assert_eq!(warehouse.world().walls().len(), 100);
}

#[test]
fn robots_never_cross_a_wall_and_keep_their_clearance() {
    for name in scenarios::names() {
        let scenario = scenarios::load(name).unwrap();
        let mount_m = scenario.lidar.map_or(0.0, |l| l.robot_from_sensor.x_m.hypot(l.robot_from_sensor.y_m));
        let mut sim = Simulation::new(&load_without_lidar(name), scenario.seed).unwrap();
        let walls = sim.world().walls().to_vec();
        if walls.is_empty() {
            continue;
        }
        let mut last: Vec<[f64; 2]> =
            (0..sim.robot_count()).map(|i| sim.robot_start_pose(i).map(|p| [p.x, p.y]).unwrap()).collect();
        let mut closest_m = f64::INFINITY;
        for step in sim.by_ref() {
            for r in &step.robots {
                let p = [r.true_pose.x, r.true_pose.y];
                for w in &walls {
                    assert!(
                        !segments_touch(last[r.robot_index], p, w),
                        "{name}: robot {} drove through {w:?} at step {}",
                        r.robot_index,
                        step.step
                    );
                    closest_m = closest_m.min(distance_to_wall_m(p, w));
                }
                last[r.robot_index] = p;
            }
        }
        assert!(closest_m >= CLEARANCE_M, "{name}: a robot came within {closest_m} m of a wall");
        // The lidar, mounted ahead, stays on the robot's side of every wall too.
        assert!(closest_m > mount_m, "{name}: the lidar could poke through a wall");
    }
}

/// Winding number of the closed polyline `path` around `point` (0 when it does not go around).
fn winding_number(path: &[[f64; 2]], point: [f64; 2]) -> i32 {
    let mut turned_rad = 0.0;
    for k in 0..path.len() {
        let (a, b) = (path[k], path[(k + 1) % path.len()]);
        let (aa, ba) = ((a[1] - point[1]).atan2(a[0] - point[0]), (b[1] - point[1]).atan2(b[0] - point[0]));
        turned_rad += fleetmap_slam::wrap_angle(ba - aa);
    }
    (turned_rad / std::f64::consts::TAU).round() as i32
}

#[test]
fn every_first_lap_closes_a_loop_around_walls() {
    // A loop closure worth the name: the robot comes back after going around an obstacle,
    // not by retracing its steps.
    for name in INDOOR {
        let scenario = load_without_lidar(name);
        let mut sim = Simulation::new(&scenario, scenario.seed).unwrap();
        let walls = sim.world().walls().to_vec();
        let mut laps: Vec<Vec<[f64; 2]>> = (0..sim.robot_count())
            .map(|i| sim.robot_start_pose(i).map(|p| vec![[p.x, p.y]]).unwrap())
            .collect();
        let mut done = vec![false; sim.robot_count()];
        for step in sim.by_ref() {
            for r in &step.robots {
                if !done[r.robot_index] {
                    laps[r.robot_index].push([r.true_pose.x, r.true_pose.y]);
                    done[r.robot_index] = r.laps_completed > 0;
                }
            }
        }
        for (i, lap) in laps.iter().enumerate() {
            assert!(done[i], "{name}: robot {i} never finished a lap");
            let (start, end) = (lap[0], lap[lap.len() - 1]);
            assert!((start[0] - end[0]).hypot(start[1] - end[1]) < 0.5, "{name}: robot {i} lap is open");
            let encircled = walls
                .iter()
                .filter(|w| winding_number(lap, [(w.a[0] + w.b[0]) / 2.0, (w.a[1] + w.b[1]) / 2.0]) != 0)
                .count();
            assert!(encircled >= 4, "{name}: robot {i} goes around only {encircled} walls");
        }
    }
}

#[test]
fn office_robots_visit_rooms_and_drive_both_ways_round() {
    let scenario = load_without_lidar("office");
    let sim = Simulation::new(&scenario, scenario.seed).unwrap();
    // The room band lies between the outer wall and the corridor, 6 m deep.
    let in_room = |p: [f64; 2]| p[0] < 6.0 || p[0] > 42.0 || p[1] < 6.0 || p[1] > 30.0;
    let mut rooms_visited = vec![BTreeSet::new(); sim.robot_count()];
    let mut directions = vec![0.0f64; sim.robot_count()];
    for step in sim {
        for r in &step.robots {
            let p = [r.true_pose.x, r.true_pose.y];
            if in_room(p) {
                rooms_visited[r.robot_index]
                    .insert(((p[0] / 6.0).floor() as i32, (p[1] / 6.0).floor() as i32));
            }
            directions[r.robot_index] += r.true_control.omega_radps * r.dt_s;
        }
    }
    assert!(rooms_visited[0].len() >= 4 && rooms_visited[2].len() >= 4, "{rooms_visited:?}");
    assert!(rooms_visited[1].is_empty(), "r2 stays in the corridor");
    // r1 and r3 turn left overall (counter-clockwise), r2 right.
    assert!(directions[0] > 0.0 && directions[2] > 0.0 && directions[1] < 0.0, "{directions:?}");
}

#[test]
fn indoor_robots_share_landmarks() {
    for name in INDOOR {
        let scenario = load_without_lidar(name);
        let sim = Simulation::new(&scenario, scenario.seed).unwrap();
        let mut seen = vec![BTreeSet::new(); sim.robot_count()];
        for step in sim {
            for r in &step.robots {
                seen[r.robot_index].extend(r.truth.iter().filter_map(|t| t.landmark_id()));
            }
        }
        for (i, mine) in seen.iter().enumerate() {
            let shared = seen
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, other)| mine.intersection(other).count())
                .max()
                .unwrap();
            assert!(shared >= 5, "{name}: robot {i} shares only {shared} landmarks");
        }
    }
}
