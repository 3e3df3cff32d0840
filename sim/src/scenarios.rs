//! The scenario files shipped in `sim/scenarios/`, compiled in so no I/O is needed.
//!
//! | name           | robots | landmarks | highlights                                          |
//! |----------------|--------|-----------|-----------------------------------------------------|
//! | `single_20`    | 1      | 20        | explicit landmarks and loop, known ids              |
//! | `cluttered_50` | 1      | 50        | anonymous, clutter, misses, well separated (≥ 4 m)  |
//! | `fleet_4_200`  | 4      | 200       | clustered world, overlapping cell loops             |
//! | `fleet_8_2000` | 8      | 2,000     | jittered 5 m grid over 250 × 200 m, cell loops      |
//! | `corridor_3`   | 3      | ~120      | corridor loop with walls, staggered lanes           |
//! | `office`       | 3      | ~100      | lidar; 20 rooms with doors around a corridor loop   |
//! | `corridor_loop`| 2      | ~70       | lidar; long, self-similar rectangular corridor loop |
//! | `warehouse`    | 3      | ~240      | lidar; 8 rows of shelving, loops around the blocks  |

use crate::error::ScenarioError;
use crate::scenario::Scenario;

/// `(name, TOML text)` of every shipped scenario.
pub const BUILTIN: &[(&str, &str)] = &[
    ("single_20", include_str!("../scenarios/single_20.toml")),
    ("cluttered_50", include_str!("../scenarios/cluttered_50.toml")),
    ("fleet_4_200", include_str!("../scenarios/fleet_4_200.toml")),
    ("fleet_8_2000", include_str!("../scenarios/fleet_8_2000.toml")),
    ("corridor_3", include_str!("../scenarios/corridor_3.toml")),
    ("office", include_str!("../scenarios/office.toml")),
    ("corridor_loop", include_str!("../scenarios/corridor_loop.toml")),
    ("warehouse", include_str!("../scenarios/warehouse.toml")),
];

/// Names of the shipped scenarios.
pub fn names() -> impl Iterator<Item = &'static str> {
    BUILTIN.iter().map(|(name, _)| *name)
}

/// The TOML text of the shipped scenario `name`.
pub fn builtin(name: &str) -> Option<&'static str> {
    BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, text)| *text)
}

/// The shipped scenario `name`, parsed and validated.
pub fn load(name: &str) -> Result<Scenario, ScenarioError> {
    let text = builtin(name).ok_or_else(|| ScenarioError::UnknownBuiltin {
        name: name.to_owned(),
        known: names().collect::<Vec<_>>().join(", "),
    })?;
    Scenario::from_toml_str(text)
}
