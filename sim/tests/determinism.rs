//! Same scenario and seed give bit-identical runs; different seeds differ; robots' noise
//! streams are independent of each other.

use fleetmap_sim::{DetectionTruth, IdMode, Scenario, SimStep, Simulation, scenarios};

/// Every number of a step, as raw bits, plus ids and truth tags.
fn fingerprint(step: &SimStep, out: &mut Vec<u64>) {
    out.push(step.step);
    out.push(step.t_s.to_bits());
    for r in &step.robots {
        out.push(r.robot_index as u64);
        for v in [
            r.true_pose.x,
            r.true_pose.y,
            r.true_pose.theta,
            r.true_control.v_mps,
            r.true_control.omega_radps,
            r.measured_control.v_mps,
            r.measured_control.omega_radps,
            r.dt_s,
        ] {
            out.push(v.to_bits());
        }
        out.push(r.observations.len() as u64);
        for (o, t) in r.observations.iter().zip(&r.truth) {
            out.push(o.z.range_m.to_bits());
            out.push(o.z.bearing_rad.to_bits());
            out.push(o.id.map_or(u64::MAX, u64::from));
            match t {
                DetectionTruth::Landmark { id, true_z } => {
                    out.extend([u64::from(*id), true_z.range_m.to_bits(), true_z.bearing_rad.to_bits()])
                }
                DetectionTruth::Clutter => out.push(u64::MAX - 1),
            }
        }
    }
}

fn run(scenario: &Scenario, seed: u64, steps: usize) -> Vec<u64> {
    let mut sim = Simulation::new(scenario, seed).unwrap();
    let mut out = Vec::new();
    for lm in sim.world().landmarks() {
        out.extend([u64::from(lm.id), lm.x_m.to_bits(), lm.y_m.to_bits()]);
    }
    for step in sim.by_ref().take(steps) {
        fingerprint(&step, &mut out);
    }
    out
}

#[test]
fn every_builtin_scenario_repeats_bit_for_bit() {
    for name in scenarios::names() {
        let scenario = scenarios::load(name).unwrap();
        let a = run(&scenario, scenario.seed, 600);
        let b = run(&scenario, scenario.seed, 600);
        assert_eq!(a, b, "{name}");
    }
}

#[test]
fn a_whole_run_repeats_bit_for_bit() {
    let scenario = scenarios::load("cluttered_50").unwrap();
    assert_eq!(run(&scenario, 11, usize::MAX), run(&scenario, 11, usize::MAX));
}

#[test]
fn different_seeds_give_different_worlds_and_noise() {
    for name in scenarios::names() {
        let scenario = scenarios::load(name).unwrap();
        assert_ne!(run(&scenario, 1, 100), run(&scenario, 2, 100), "{name}");
    }
    // An explicit world stays put, but the noise changes.
    let scenario = scenarios::load("single_20").unwrap();
    let (a, b) = (Simulation::new(&scenario, 1).unwrap(), Simulation::new(&scenario, 2).unwrap());
    assert_eq!(a.world(), b.world());
    let first = |mut s: Simulation| s.step().unwrap().robots[0].measured_control;
    assert_ne!(first(a), first(b));
}

#[test]
fn world_seed_pins_the_world_but_not_the_noise() {
    let mut scenario = scenarios::load("fleet_4_200").unwrap();
    scenario.world.seed = Some(99);
    let mut a = Simulation::new(&scenario, 1).unwrap();
    let mut b = Simulation::new(&scenario, 2).unwrap();
    assert_eq!(a.world(), b.world());
    assert_ne!(a.step().unwrap(), b.step().unwrap());
}

#[test]
fn the_seed_argument_overrides_the_file_seed() {
    let scenario = scenarios::load("fleet_4_200").unwrap();
    let mut other = scenario.clone();
    other.seed = scenario.seed + 1;
    assert_eq!(run(&scenario, 5, 50), run(&other, 5, 50));
    assert_eq!(Simulation::new(&scenario, 5).unwrap().seed(), 5);
}

const TWO_ROBOTS: &str = r#"
name = "two"
duration_s = 30.0

[world]
area = { min_m = [0.0, 0.0], max_m = [40.0, 30.0] }
generator = { kind = "uniform", count = 80 }

[[robots.list]]
waypoints = [[5.0, 5.0], [35.0, 5.0], [35.0, 25.0], [5.0, 25.0]]

[[robots.list]]
waypoints = [[10.0, 10.0], [30.0, 10.0], [30.0, 20.0], [10.0, 20.0]]

[sensor]
max_range_m = 10.0
clutter_per_scan = 1.0
detection_probability = 0.8
"#;

#[test]
fn adding_a_robot_leaves_the_others_untouched() {
    let two = Scenario::from_toml_str(TWO_ROBOTS).unwrap();
    let mut one = two.clone();
    one.robots.list.truncate(1);
    let mut sim_one = Simulation::new(&one, 3).unwrap();
    let mut sim_two = Simulation::new(&two, 3).unwrap();
    assert_eq!(sim_two.robot_names(), ["r1", "r2"]);
    let mut steps = 0;
    while let (Some(a), Some(b)) = (sim_one.step(), sim_two.step()) {
        assert_eq!(a.robots[0], b.robots[0], "step {}", a.step);
        assert_ne!(b.robots[0], b.robots[1]);
        steps += 1;
    }
    assert_eq!(steps, 300);
}

#[test]
fn changing_the_sensor_period_leaves_odometry_untouched() {
    let base = Scenario::from_toml_str(TWO_ROBOTS).unwrap();
    let mut sparse = base.clone();
    sparse.sensor.period_steps = 5;
    let (a, b) = (Simulation::new(&base, 8).unwrap(), Simulation::new(&sparse, 8).unwrap());
    for (x, y) in a.zip(b) {
        for (rx, ry) in x.robots.iter().zip(&y.robots) {
            assert_eq!(rx.true_pose, ry.true_pose);
            assert_eq!(rx.measured_control, ry.measured_control);
            assert_eq!(ry.scanned, x.step % 5 == 0);
            if !ry.scanned {
                assert!(ry.observations.is_empty() && ry.truth.is_empty());
            }
        }
    }
}

#[test]
fn known_and_anonymous_modes_differ_only_in_ids() {
    let known = scenarios::load("cluttered_50").unwrap();
    assert_eq!(known.sensor.mode, IdMode::Anonymous);
    let mut ids = known.clone();
    ids.sensor.mode = IdMode::KnownIds;
    let (a, b) = (Simulation::new(&known, 4).unwrap(), Simulation::new(&ids, 4).unwrap());
    let (mut landmarks, mut clutter) = (0, 0);
    for (x, y) in a.zip(b).take(1500) {
        let (rx, ry) = (&x.robots[0], &y.robots[0]);
        assert_eq!(rx.truth, ry.truth);
        assert_eq!(rx.observations.len(), ry.observations.len());
        for ((ox, oy), t) in rx.observations.iter().zip(&ry.observations).zip(&ry.truth) {
            assert_eq!(ox.z, oy.z);
            assert_eq!(ox.id, None, "anonymous mode leaks an id");
            assert_eq!(oy.id, t.landmark_id(), "known-id mode: true id, None for clutter");
            if t.is_clutter() { clutter += 1 } else { landmarks += 1 }
        }
    }
    assert!(landmarks > 1000 && clutter > 100, "{landmarks} {clutter}");
}
