//! Bad scenario input gives a clear `ScenarioError` naming the field, never a panic.

use fleetmap_sim::{Scenario, ScenarioError, Simulation, scenarios};

const MINIMAL: &str = r#"
name = "minimal"
duration_s = 10.0

[world]
landmarks = [{ id = 1, x_m = 2.0, y_m = 0.0 }, { id = 2, x_m = 0.0, y_m = 3.0 }]

[[robots.list]]
waypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]

[sensor]
max_range_m = 10.0
"#;

/// `MINIMAL` with `from` replaced by `to` (which must occur).
fn edit(from: &str, to: &str) -> String {
    assert!(MINIMAL.contains(from), "{from}");
    MINIMAL.replacen(from, to, 1)
}

/// Parses `text`, expecting an `Invalid` error for `field`; returns the message.
fn invalid_field(text: &str, field: &str) -> String {
    match Scenario::from_toml_str(text) {
        Err(e @ ScenarioError::Invalid { .. }) => {
            let ScenarioError::Invalid { field: f, .. } = &e else { unreachable!() };
            assert_eq!(f, field, "{e}");
            let message = e.to_string();
            assert!(message.contains(field), "{message}");
            message
        }
        other => panic!("expected an invalid `{field}`, got {other:?}"),
    }
}

fn parse_error(text: &str) -> String {
    match Scenario::from_toml_str(text) {
        Err(e @ ScenarioError::Parse(_)) => e.to_string(),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn the_minimal_scenario_is_fine_and_uses_defaults() {
    let s = Scenario::from_toml_str(MINIMAL).unwrap();
    assert_eq!((s.seed, s.dt_s, s.step_count()), (0, 0.1, 100));
    assert_eq!(s.sensor.fov_deg, 360.0);
    let mut sim = Simulation::new(&s, 0).unwrap();
    assert_eq!(sim.robot_names(), ["r1"]);
    assert_eq!(sim.by_ref().count(), 100);
    assert!(sim.step().is_none());
    assert!((sim.t_s() - 10.0).abs() < 1e-9);
}

#[test]
fn integers_are_accepted_for_floats() {
    let s = Scenario::from_toml_str(&edit("duration_s = 10.0", "duration_s = 10\ndt_s = 1")).unwrap();
    assert_eq!(s.step_count(), 10);
}

#[test]
fn malformed_toml_reports_the_line() {
    let message = parse_error("name = \"x\"\nduration_s = = 3\n");
    assert!(message.contains("line 2"), "{message}");
    let message = parse_error(&edit("max_range_m = 10.0", "max_range_m = [10.0"));
    assert!(message.contains("line"), "{message}");
}

#[test]
fn empty_and_incomplete_scenarios_are_parse_errors() {
    assert!(parse_error("").contains("name"));
    assert!(parse_error("name = \"x\"\nduration_s = 1.0\n").contains("world"));
    let message = parse_error(&MINIMAL.replace("[sensor]\nmax_range_m = 10.0\n", ""));
    assert!(message.contains("sensor"), "{message}");
}

#[test]
fn unknown_fields_and_wrong_types_are_parse_errors() {
    let message = parse_error(&edit("max_range_m = 10.0", "max_range_m = 10.0\nrange_sdt_m = 0.1"));
    assert!(message.contains("range_sdt_m") && message.contains("line"), "{message}");
    let message = parse_error(&edit("duration_s = 10.0", "duration_s = \"ten\""));
    assert!(message.contains("duration_s") || message.contains("line"), "{message}");
    parse_error(&edit("[[robots.list]]", "[robots]\ncount = -1\n[[robots.list]]"));
    parse_error(&edit(
        "landmarks =",
        "generator = { kind = \"spiral\", count = 3 }\narea = { min_m = [0.0, 0.0], max_m = [9.0, 9.0] }\nlandmarks =",
    ));
}

#[test]
fn degenerate_values_name_their_field() {
    invalid_field(&edit("name = \"minimal\"", "name = \"  \""), "name");
    for dt in ["0.0", "-0.1", "nan", "inf"] {
        invalid_field(&edit("duration_s = 10.0", &format!("duration_s = 10.0\ndt_s = {dt}")), "dt_s");
    }
    invalid_field(&edit("duration_s = 10.0", "duration_s = 0.0"), "duration_s");
    invalid_field(&edit("duration_s = 10.0", "duration_s = 0.01"), "duration_s");
    invalid_field(&edit("max_range_m = 10.0", "max_range_m = 0.0"), "sensor.max_range_m");
    invalid_field(&edit("max_range_m = 10.0", "max_range_m = 10.0\nfov_deg = 0.0"), "sensor.fov_deg");
    invalid_field(&edit("max_range_m = 10.0", "max_range_m = 10.0\nfov_deg = 400.0"), "sensor.fov_deg");
    let message = invalid_field(
        &edit("max_range_m = 10.0", "max_range_m = 10.0\nrange_std_m = -0.1"),
        "sensor.range_std_m",
    );
    assert!(message.contains("-0.1"), "{message}");
    invalid_field(
        &edit("max_range_m = 10.0", "max_range_m = 10.0\nbearing_std_deg = -1.0"),
        "sensor.bearing_std_deg",
    );
    invalid_field(
        &edit("max_range_m = 10.0", "max_range_m = 10.0\ndetection_probability = 1.5"),
        "sensor.detection_probability",
    );
    invalid_field(
        &edit("max_range_m = 10.0", "max_range_m = 10.0\nclutter_per_scan = -2.0"),
        "sensor.clutter_per_scan",
    );
    invalid_field(&edit("max_range_m = 10.0", "max_range_m = 10.0\nperiod_steps = 0"), "sensor.period_steps");
    invalid_field(
        &edit("max_range_m = 10.0", "max_range_m = 10.0\nmin_range_m = 11.0"),
        "sensor.min_range_m",
    );
    invalid_field(&format!("{MINIMAL}\n[odometry]\nalpha = [0.01, -0.01, 0.0, 0.0]\n"), "odometry.alpha[1]");
    invalid_field(&format!("{MINIMAL}\n[motion]\nmax_speed_mps = 0.0\n"), "motion.max_speed_mps");
}

#[test]
fn empty_worlds_and_fleets_are_rejected() {
    let no_landmarks = MINIMAL.replace(
        "landmarks = [{ id = 1, x_m = 2.0, y_m = 0.0 }, { id = 2, x_m = 0.0, y_m = 3.0 }]",
        "landmarks = []",
    );
    let message = invalid_field(&no_landmarks, "world.landmarks");
    assert!(message.contains("no landmarks"), "{message}");
    invalid_field(&no_landmarks.replace("landmarks = []", ""), "world.landmarks");
    invalid_field(&edit("id = 2", "id = 1"), "world.landmarks[1].id");
    invalid_field(&edit("x_m = 2.0", "x_m = nan"), "world.landmarks[0]");

    let no_robots = edit("[[robots.list]]\nwaypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]", "[robots]");
    invalid_field(&no_robots, "robots");
    let zero = edit(
        "[[robots.list]]\nwaypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]",
        "[robots]\ncount = 0\npath = { kind = \"perimeter\", margin_m = 1.0 }",
    );
    invalid_field(&zero, "robots.count");
    invalid_field(
        &edit("waypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]", "waypoints = []"),
        "robots.list[0].waypoints",
    );
    invalid_field(
        &edit("waypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]", "waypoints = [[1.0, 1.0]]"),
        "robots.list[0].waypoints",
    );
    invalid_field(&edit("[5.0, 0.0], [5.0, 5.0]]", "[5.0, 0.0], [5.0, 0.0]]"), "robots.list[0].waypoints[2]");
    invalid_field(
        &edit("waypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]", "name = \"a\""),
        "robots.list[0]",
    );
    let twice = edit(
        "[[robots.list]]",
        "[[robots.list]]\nname = \"a\"\nwaypoints = [[0.0, 0.0], [1.0, 0.0]]\n[[robots.list]]\nname = \"a\"",
    );
    invalid_field(&twice, "robots.list[1].name");
}

#[test]
fn generator_problems_are_reported() {
    let generated = |generator: &str, area: &str| {
        MINIMAL.replace(
            "landmarks = [{ id = 1, x_m = 2.0, y_m = 0.0 }, { id = 2, x_m = 0.0, y_m = 3.0 }]",
            &format!("{area}generator = {generator}"),
        )
    };
    let area = "area = { min_m = [0.0, 0.0], max_m = [20.0, 20.0] }\n";
    invalid_field(&generated("{ kind = \"uniform\", count = 10 }", ""), "world.area");
    invalid_field(&generated("{ kind = \"uniform\", count = 0 }", area), "world.generator.count");
    invalid_field(
        &generated(
            "{ kind = \"uniform\", count = 10 }",
            "area = { min_m = [5.0, 0.0], max_m = [5.0, 9.0] }\n",
        ),
        "world.area",
    );
    invalid_field(
        &generated("{ kind = \"clustered\", count = 10, clusters = 0, spread_m = 1.0 }", area),
        "world.generator.clusters",
    );
    invalid_field(&generated("{ kind = \"grid\", spacing_m = -1.0 }", area), "world.generator.spacing_m");
    invalid_field(&generated("{ kind = \"grid\", spacing_m = 1e-6 }", area), "world.generator");
    invalid_field(
        &generated("{ kind = \"corridor\", width_m = 12.0, spacing_m = 2.0 }", area),
        "world.generator.width_m",
    );
    let both = MINIMAL
        .replace("[world]\n", &format!("[world]\n{area}generator = {{ kind = \"uniform\", count = 3 }}\n"));
    invalid_field(&both, "world");

    // Valid on paper, impossible to generate: an error from `Simulation::new`.
    let crowded = Scenario::from_toml_str(&generated(
        "{ kind = \"uniform\", count = 400 }",
        &format!("{area}min_separation_m = 2.0\n"),
    ))
    .unwrap();
    let err = Simulation::new(&crowded, 0).unwrap_err();
    assert!(matches!(err, ScenarioError::Separation { requested: 400, .. }), "{err}");
}

#[test]
fn lidar_problems_name_their_field() {
    let with_lidar = |lines: &str| format!("{MINIMAL}\n[lidar]\n{lines}\n");
    let fine = Scenario::from_toml_str(&with_lidar("beams = 360\nmax_range_m = 20.0")).unwrap();
    assert_eq!(fine.lidar.unwrap().beams, 360);
    assert!(Scenario::from_toml_str(MINIMAL).unwrap().lidar.is_none());
    invalid_field(&with_lidar("beams = 0\nmax_range_m = 20.0"), "lidar.beams");
    invalid_field(&with_lidar("beams = 4000000000\nmax_range_m = 20.0"), "lidar.beams");
    invalid_field(&with_lidar("beams = 360\nmax_range_m = -1.0"), "lidar.max_range_m");
    invalid_field(&with_lidar("beams = 360\nmax_range_m = 20.0\nfov_deg = 400.0"), "lidar.fov_deg");
    invalid_field(&with_lidar("beams = 360\nmax_range_m = 20.0\nangle_min_deg = nan"), "lidar.angle_min_deg");
    invalid_field(&with_lidar("beams = 360\nmax_range_m = 20.0\nrange_std_m = -0.01"), "lidar.range_std_m");
    invalid_field(
        &with_lidar("beams = 360\nmax_range_m = 20.0\ndropout_probability = 2.0"),
        "lidar.dropout_probability",
    );
    invalid_field(&with_lidar("beams = 360\nmax_range_m = 20.0\nperiod_steps = 0"), "lidar.period_steps");
    invalid_field(
        &with_lidar("beams = 360\nmax_range_m = 20.0\nrobot_from_sensor = { x_m = inf }"),
        "lidar.robot_from_sensor",
    );
    // Missing, unknown and mistyped fields are parse errors with a line.
    assert!(parse_error(&with_lidar("beams = 360")).contains("max_range_m"));
    assert!(parse_error(&with_lidar("beams = 360\nmax_range_m = 20.0\nnoise = 0.1")).contains("noise"));
    assert!(
        parse_error(&with_lidar("beams = 360\nmax_range_m = 20.0\nrobot_from_sensor = { z_m = 1.0 }"))
            .contains("z_m")
    );
    parse_error(&with_lidar("beams = -1\nmax_range_m = 20.0"));
}

#[test]
fn indoor_generator_problems_name_their_field() {
    let generated = |generator: &str| {
        MINIMAL.replace(
            "landmarks = [{ id = 1, x_m = 2.0, y_m = 0.0 }, { id = 2, x_m = 0.0, y_m = 3.0 }]",
            &format!("area = {{ min_m = [0.0, 0.0], max_m = [40.0, 30.0] }}\ngenerator = {generator}"),
        )
    };
    let rooms = "{ kind = \"rooms\", room_depth_m = 5.0, room_width_m = 5.0, corridor_width_m = 3.0 }";
    let scenario = Scenario::from_toml_str(&generated(rooms)).unwrap();
    let sim = Simulation::new(&scenario, 0).unwrap();
    assert!(sim.world().landmarks().is_empty(), "no landmarks unless asked for");
    invalid_field(
        &generated(&rooms.replace("room_depth_m = 5.0", "room_depth_m = 14.0")),
        "world.generator.corridor_width_m",
    );
    invalid_field(&generated(&rooms.replace("}", ", door_width_m = 0.0 }")), "world.generator.door_width_m");
    invalid_field(
        &generated(&rooms.replace("}", ", landmark_spacing_m = -3.0 }")),
        "world.generator.landmark_spacing_m",
    );
    let aisles = "{ kind = \"aisles\", rows = 4, sections = 2, shelf_depth_m = 2.0, aisle_width_m = 3.0, end_aisle_m = 3.0 }";
    let scenario = Scenario::from_toml_str(&generated(aisles)).unwrap();
    assert_eq!(Simulation::new(&scenario, 0).unwrap().world().walls().len(), 4 + 4 * 4 * 2);
    invalid_field(&generated(&aisles.replace("rows = 4", "rows = 7")), "world.generator.rows");
    invalid_field(&generated(&aisles.replace("sections = 2", "sections = 0")), "world.generator.sections");
    invalid_field(
        &generated(&aisles.replace("end_aisle_m = 3.0", "end_aisle_m = 0.0")),
        "world.generator.end_aisle_m",
    );
    parse_error(&generated(&aisles.replace("rows = 4", "rows = 4, doors = 2")));
}

#[test]
fn paths_that_do_not_fit_are_reported_by_the_simulation() {
    let text = edit(
        "[[robots.list]]\nwaypoints = [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]]",
        "[robots]\ncount = 2\npath = { kind = \"perimeter\", margin_m = 50.0 }",
    );
    let scenario = Scenario::from_toml_str(&text).unwrap();
    let err = Simulation::new(&scenario, 0).unwrap_err();
    assert!(matches!(&err, ScenarioError::Invalid { field, .. } if field == "robots.path"), "{err}");
    invalid_field(&text.replace("margin_m = 50.0", "margin_m = -1.0"), "robots.path.margin_m");
}

#[test]
fn unknown_builtins_list_the_known_ones() {
    assert!(scenarios::builtin("nope").is_none());
    let message = scenarios::load("nope").unwrap_err().to_string();
    assert!(message.contains("nope") && message.contains("fleet_4_200"), "{message}");
}
