//! The simulator's scenario parser: `Scenario::from_toml_str` (TOML, then `validate`) on
//! arbitrary text.
//!
//! Properties checked: an accepted scenario serializes back to TOML (`to_toml_string`, which
//! fails only for seeds above `i64::MAX`) that parses to an equal scenario, and its robots
//! resolve (names, loops, start poses) in a 100 m square without panicking (the world itself
//! is not generated: its size is the scenario's to choose).
#![no_main]

use fleetmap_sim::Rect;
use fleetmap_sim::scenario::Scenario;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(scenario) = Scenario::from_toml_str(text) else { return };
    if let Ok(written) = scenario.to_toml_string() {
        let again = Scenario::from_toml_str(&written).expect("a written scenario parses");
        assert_eq!(again, scenario, "TOML round trip changed the scenario:\n{written}");
    }
    let _ = scenario.resolve_robots(&Rect::new([-50.0, -50.0], [50.0, 50.0]));
});
