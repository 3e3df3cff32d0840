//! The true motion integrates consistently, the controller follows the loops, and the
//! measured controls carry the configured noise.

use fleetmap_sim::{Scenario, Simulation, integrate_velocity, scenarios};
use fleetmap_slam::{Pose2, wrap_angle};

#[test]
fn true_poses_are_the_exact_integral_of_true_controls() {
    for name in scenarios::names() {
        let scenario = scenarios::load(name).unwrap();
        let mut sim = Simulation::new(&scenario, 1).unwrap();
        let mut poses: Vec<Pose2> =
            (0..sim.robot_count()).map(|i| sim.robot_start_pose(i).unwrap()).collect();
        for step in sim.by_ref().take(800) {
            for r in &step.robots {
                let p = integrate_velocity(&poses[r.robot_index], &r.true_control, r.dt_s);
                assert_eq!(p, r.true_pose, "{name} step {}", step.step);
                poses[r.robot_index] = p;
                assert!(r.true_control.v_mps >= 0.0 && r.true_control.v_mps <= scenario.motion.max_speed_mps);
                assert!(r.true_control.omega_radps.abs() <= scenario.motion.max_turn_rate_radps() + 1e-12);
            }
        }
    }
}

#[test]
fn every_robot_comes_back_to_its_start_after_a_lap() {
    for name in scenarios::names() {
        let scenario = scenarios::load(name).unwrap();
        let mut sim = Simulation::new(&scenario, 1).unwrap();
        let starts: Vec<Pose2> = (0..sim.robot_count()).map(|i| sim.robot_start_pose(i).unwrap()).collect();
        let mut lapped = vec![false; sim.robot_count()];
        let mut sim_laps_seen = vec![0; sim.robot_count()];
        while let Some(step) = sim.step() {
            for r in &step.robots {
                if r.laps_completed > sim_laps_seen[r.robot_index] {
                    sim_laps_seen[r.robot_index] = r.laps_completed;
                    let s = starts[r.robot_index];
                    let d = (r.true_pose.x - s.x).hypot(r.true_pose.y - s.y);
                    assert!(d < 0.5, "{name} robot {} is {d} m from its start", r.robot_index);
                    lapped[r.robot_index] = true;
                }
            }
        }
        assert!(lapped.iter().all(|&l| l), "{name}: not every robot finished a lap: {lapped:?}");
    }
}

#[test]
fn robots_stay_on_their_loops() {
    let scenario = scenarios::load("fleet_8_2000").unwrap();
    let mut sim = Simulation::new(&scenario, 1).unwrap();
    let loops: Vec<Vec<[f64; 2]>> =
        (0..sim.robot_count()).map(|i| sim.robot_waypoints(i).unwrap().to_vec()).collect();
    while let Some(step) = sim.step() {
        for r in &step.robots {
            let wps = &loops[r.robot_index];
            let d = (0..wps.len())
                .map(|k| {
                    let (a, b) = (wps[k], wps[(k + 1) % wps.len()]);
                    let dv = [b[0] - a[0], b[1] - a[1]];
                    let p = [r.true_pose.x - a[0], r.true_pose.y - a[1]];
                    let t = ((p[0] * dv[0] + p[1] * dv[1]) / (dv[0] * dv[0] + dv[1] * dv[1])).clamp(0.0, 1.0);
                    (p[0] - t * dv[0]).hypot(p[1] - t * dv[1])
                })
                .fold(f64::INFINITY, f64::min);
            assert!(d < 1.0, "robot {} {d} m off its loop at step {}", r.robot_index, step.step);
        }
    }
}

#[test]
fn measured_controls_carry_the_configured_noise() {
    let scenario = scenarios::load("single_20").unwrap();
    let noise = scenario.odometry;
    let sim = Simulation::new(&scenario, 21).unwrap();
    let (mut n, mut sum_v, mut sum_w) = (0usize, 0.0, 0.0);
    for step in sim {
        let r = &step.robots[0];
        let (sv, sw) = noise.std_dev(&r.true_control);
        // Normalized residuals are standard normal.
        let zv = (r.measured_control.v_mps - r.true_control.v_mps) / sv;
        let zw = (r.measured_control.omega_radps - r.true_control.omega_radps) / sw;
        sum_v += zv * zv;
        sum_w += zw * zw;
        n += 1;
    }
    let (var_v, var_w) = (sum_v / n as f64, sum_w / n as f64);
    // 1800 samples: the variance of a chi-square mean is 2/n, so 5 sigma is about 0.17.
    assert!((var_v - 1.0).abs() < 0.17, "{var_v}");
    assert!((var_w - 1.0).abs() < 0.17, "{var_w}");
}

#[test]
fn dead_reckoning_drifts_but_stays_plausible() {
    let scenario = scenarios::load("single_20").unwrap();
    let mut sim = Simulation::new(&scenario, 2).unwrap();
    let mut odom = sim.robot_start_pose(0).unwrap();
    let mut last = None;
    while let Some(step) = sim.step() {
        let r = &step.robots[0];
        odom = integrate_velocity(&odom, &r.measured_control, r.dt_s);
        last = Some(r.true_pose);
    }
    let truth = last.unwrap();
    let err_m = (odom.x - truth.x).hypot(odom.y - truth.y);
    assert!(err_m > 0.01 && err_m < 30.0, "{err_m}");
    assert!(wrap_angle(odom.theta - truth.theta).abs() > 1e-4);
}

#[test]
fn explicit_start_pose_is_used() {
    let text = scenarios::builtin("single_20").unwrap().replace(
        "start = { x_m = 5.0, y_m = 5.0, theta_deg = 0.0 }",
        "start = { x_m = 3.0, y_m = 4.0, theta_deg = 90.0 }",
    );
    let scenario = Scenario::from_toml_str(&text).unwrap();
    let sim = Simulation::new(&scenario, 0).unwrap();
    let s = sim.robot_start_pose(0).unwrap();
    assert_eq!((s.x, s.y), (3.0, 4.0));
    assert!((s.theta - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
    assert_eq!(sim.robot_start_pose(1), None);
}

#[test]
fn integration_and_noise_agree_with_the_slam_motion_model() {
    // Two independent implementations of the same model: the simulator's truth and the
    // filters' prediction must coincide, and the noise a scenario configures must be the
    // noise a filter configured with the same alphas expects.
    use fleetmap_slam::{VelocityControl, VelocityMotionModel};
    let noise = scenarios::load("fleet_4_200").unwrap().odometry;
    let model = VelocityMotionModel {
        alpha: noise.alpha,
        min_control_std: [noise.v_floor_mps, noise.omega_floor_radps],
        ..VelocityMotionModel::default()
    };
    let pose = Pose2::new(1.0, -3.0, 2.8);
    for (v, w) in [(1.0, 0.0), (1.0, 1e-7), (0.8, -0.6), (0.0, 1.0), (1.5, 1.3), (0.3, -1e-5)] {
        let u = VelocityControl { v_mps: v, omega_radps: w };
        let (ours, theirs) = (integrate_velocity(&pose, &u, 0.1), model.predict(&pose, &u, 0.1));
        assert!((ours.x - theirs.x).abs() < 1e-12 && (ours.y - theirs.y).abs() < 1e-12, "{v} {w}");
        assert!(wrap_angle(ours.theta - theirs.theta).abs() < 1e-12);
        let (sv, sw) = noise.std_dev(&u);
        let m = model.control_covariance(&u);
        assert!((m[(0, 0)].sqrt() - sv).abs() < 1e-15 && (m[(1, 1)].sqrt() - sw).abs() < 1e-15);
    }
}
