//! Every shipped scenario parses, validates, round-trips and runs; mutated versions of them
//! fail cleanly instead of panicking.

use fleetmap_sim::{PathSpec, Scenario, Simulation, WorldGenerator, scenarios};

#[test]
fn the_expected_scenarios_are_shipped() {
    let names: Vec<_> = scenarios::names().collect();
    let expected_names = [
        "single_20",
        "cluttered_50",
        "fleet_4_200",
        "fleet_8_2000",
        "corridor_3",
        "office",
        "corridor_loop",
        "warehouse",
    ];
    for expected in expected_names {
        assert!(names.contains(&expected), "{expected} missing from {names:?}");
    }
}

#[test]
fn every_shipped_scenario_parses_validates_and_runs() {
    for name in scenarios::names() {
        let text = scenarios::builtin(name).unwrap();
        let scenario = Scenario::from_toml_str(text).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(scenario.name, name);
        scenario.validate().unwrap();
        assert!((60.0..=300.0).contains(&scenario.duration_s), "{name}");
        let mut sim = Simulation::new(&scenario, scenario.seed).unwrap_or_else(|e| panic!("{name}: {e}"));
        let names: Vec<String> = (1..=sim.robot_count()).map(|i| format!("r{i}")).collect();
        assert_eq!(sim.robot_names(), names, "{name}");
        let (mut scans, mut detections) = (0usize, 0usize);
        for step in sim.by_ref().take(400) {
            assert_eq!(step.robots.len(), names.len());
            for r in &step.robots {
                assert!(r.true_pose.is_finite());
                for obs in &r.observations {
                    obs.validate().unwrap();
                }
                scans += usize::from(r.scanned);
                detections += r.observations.len();
            }
        }
        assert_eq!(sim.steps_done(), 400);
        let per_scan = detections as f64 / scans as f64;
        assert!(per_scan > 2.0, "{name}: only {per_scan} detections per scan");
    }
}

#[test]
fn shipped_scenarios_have_the_advertised_content() {
    let load = |name| {
        let s = scenarios::load(name).unwrap();
        let sim = Simulation::new(&s, s.seed).unwrap();
        (s, sim)
    };
    let (s, sim) = load("single_20");
    assert_eq!((sim.robot_count(), sim.world().landmarks().len()), (1, 20));
    assert!(s.world.generator.is_none());

    let (s, sim) = load("cluttered_50");
    assert_eq!((sim.robot_count(), sim.world().landmarks().len()), (1, 50));
    assert_eq!(s.sensor.mode, fleetmap_sim::IdMode::Anonymous);
    assert!(s.sensor.clutter_per_scan > 0.0 && s.world.min_separation_m >= 3.0);

    let (_, sim) = load("fleet_4_200");
    assert_eq!((sim.robot_count(), sim.world().landmarks().len()), (4, 200));

    let (s, sim) = load("fleet_8_2000");
    assert_eq!(sim.robot_count(), 8);
    assert_eq!(sim.world().landmarks().len(), 2000);
    assert!(sim.world().bounds().width_m() * sim.world().bounds().height_m() >= 50_000.0);
    assert!(matches!(s.world.generator, Some(WorldGenerator::Grid { .. })));

    let (s, sim) = load("corridor_3");
    assert_eq!(sim.robot_count(), 3);
    assert_eq!(sim.world().walls().len(), 8);
    assert!(matches!(s.robots.path, Some(PathSpec::Perimeter { stagger: true, .. })));
}

#[test]
fn generated_shipped_worlds_keep_their_min_separation() {
    for name in scenarios::names() {
        let s = scenarios::load(name).unwrap();
        if s.world.generator.is_none() {
            continue;
        }
        for seed in [s.seed, 1, 2] {
            let sim = Simulation::new(&s, seed).unwrap();
            let lms = sim.world().landmarks();
            let mut closest = f64::INFINITY;
            for (i, a) in lms.iter().enumerate() {
                for b in &lms[i + 1..] {
                    closest = closest.min((a.x_m - b.x_m).hypot(a.y_m - b.y_m));
                }
            }
            assert!(closest >= s.world.min_separation_m, "{name} seed {seed}: {closest}");
        }
    }
}

#[test]
fn robots_of_a_fleet_share_part_of_the_map() {
    // Merging needs overlap: each robot sees landmarks some other robot sees.
    for name in ["fleet_4_200", "fleet_8_2000", "corridor_3"] {
        let s = scenarios::load(name).unwrap();
        let sim = Simulation::new(&s, s.seed).unwrap();
        let mut seen = vec![std::collections::BTreeSet::new(); sim.robot_count()];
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

#[test]
fn scenarios_round_trip_through_toml() {
    for name in scenarios::names() {
        let scenario = scenarios::load(name).unwrap();
        let text = scenario.to_toml_string().unwrap();
        assert_eq!(Scenario::from_toml_str(&text).unwrap(), scenario, "{name}:\n{text}");
    }
}

/// Byte offsets and lengths of the numbers in a TOML text, outside comments and strings.
fn number_tokens(text: &str) -> Vec<(usize, usize)> {
    let mut tokens = Vec::new();
    let mut offset = 0;
    for line in text.split_inclusive('\n') {
        let code = line.split('#').next().unwrap();
        let bytes = code.as_bytes();
        let mut i = 0;
        let mut in_string = false;
        while i < bytes.len() {
            let c = bytes[i];
            if c == b'"' {
                in_string = !in_string;
            }
            let starts = !in_string
                && (c.is_ascii_digit() || c == b'-')
                && (i == 0 || !(bytes[i - 1].is_ascii_alphanumeric() || bytes[i - 1] == b'_'));
            if starts {
                let start = i;
                i += 1;
                while i < bytes.len() && (bytes[i].is_ascii_digit() || b".eE+-_".contains(&bytes[i])) {
                    i += 1;
                }
                tokens.push((offset + start, i - start));
            } else {
                i += 1;
            }
        }
        offset += line.len();
    }
    tokens
}

#[test]
fn mutated_scenarios_never_panic() {
    const VALUES: [&str; 12] = [
        "0",
        "-1",
        "-0.5",
        "0.0",
        "1e-300",
        "3",
        "1e300",
        "-1e300",
        "nan",
        "inf",
        "9223372036854775807",
        "4000000000",
    ];
    let mut outcomes = [0usize; 3]; // parse error, simulation error, ran
    for name in scenarios::names() {
        let text = scenarios::builtin(name).unwrap();
        let tokens = number_tokens(text);
        assert!(tokens.len() > 10, "{name}");
        for &(start, len) in &tokens {
            for value in VALUES {
                let mutated = format!("{}{}{}", &text[..start], value, &text[start + len..]);
                let Ok(scenario) = Scenario::from_toml_str(&mutated) else {
                    outcomes[0] += 1;
                    continue;
                };
                match Simulation::new(&scenario, 1) {
                    Err(_) => outcomes[1] += 1,
                    Ok(sim) => {
                        for step in sim.take(30) {
                            for r in &step.robots {
                                assert_eq!(r.observations.len(), r.truth.len());
                            }
                        }
                        outcomes[2] += 1;
                    }
                }
            }
        }
    }
    assert!(outcomes.iter().all(|&n| n > 50), "{outcomes:?}");
}

#[test]
fn truncated_scenarios_never_panic() {
    for name in scenarios::names() {
        let text = scenarios::builtin(name).unwrap();
        for end in (0..text.len()).step_by(7).filter(|&e| text.is_char_boundary(e)) {
            if let Ok(s) = Scenario::from_toml_str(&text[..end]) {
                let _ = Simulation::new(&s, 0).map(|sim| sim.take(5).count());
            }
        }
    }
}
