//! The one error type of the crate, and small validation helpers that build it.

/// Everything that can go wrong turning a scenario description into a running simulation.
///
/// Messages name the offending field with a dotted path (`sensor.fov_deg`,
/// `robots.list[2].waypoints[0]`) so a user can find it in the scenario file.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// The text is not valid TOML, or does not match the scenario schema (unknown or missing
    /// field, wrong type). The message comes from `toml` and carries the line and column.
    #[error("malformed scenario TOML: {0}")]
    Parse(#[from] toml::de::Error),

    /// A field parsed but its value is unusable (negative noise, empty list, ...).
    #[error("invalid scenario field `{field}`: {reason}")]
    Invalid {
        /// Dotted path of the field, e.g. `sensor.range_std_m`.
        field: String,
        /// What is wrong with it, including the offending value.
        reason: String,
    },

    /// Rejection sampling could not place a generated landmark far enough from the others.
    #[error(
        "world generator `{generator}` placed only {placed} of {requested} landmarks: no spot \
         at least {min_separation_m} m from the others after {tries} tries; lower \
         `world.min_separation_m` or the landmark count, or enlarge `world.area`"
    )]
    Separation {
        /// The generator kind (`uniform`, `clustered`, `grid`, `corridor`, `rooms`, `aisles`).
        generator: &'static str,
        /// How many landmarks were placed before giving up.
        placed: usize,
        /// How many landmarks were asked for.
        requested: usize,
        /// The minimum separation in force \[m\].
        min_separation_m: f64,
        /// Tries spent on the landmark that failed.
        tries: usize,
    },

    /// [`crate::scenarios::load`] was asked for a name that is not shipped.
    #[error("no built-in scenario named `{name}` (known: {known})")]
    UnknownBuiltin {
        /// The name asked for.
        name: String,
        /// The shipped names, comma separated.
        known: String,
    },
}

/// Builds a [`ScenarioError::Invalid`].
pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> ScenarioError {
    ScenarioError::Invalid { field: field.into(), reason: reason.into() }
}

/// Largest coordinate magnitude accepted anywhere \[m\]: keeps all arithmetic far from overflow.
pub const MAX_COORDINATE_M: f64 = 1.0e6;

/// Requires a finite value.
pub(crate) fn check_finite(field: &str, value: f64) -> Result<(), ScenarioError> {
    if value.is_finite() { Ok(()) } else { Err(invalid(field, format!("must be finite, got {value}"))) }
}

/// Requires a finite value `> 0`.
pub(crate) fn check_positive(field: &str, value: f64) -> Result<(), ScenarioError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must be a finite number > 0, got {value}")))
    }
}

/// Requires a finite value `>= 0`.
pub(crate) fn check_non_negative(field: &str, value: f64) -> Result<(), ScenarioError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(invalid(field, format!("must be a finite number >= 0, got {value}")))
    }
}

/// Requires a finite value with `|value| <= max`.
pub(crate) fn check_magnitude(field: &str, value: f64, max: f64) -> Result<(), ScenarioError> {
    check_finite(field, value)?;
    if value.abs() <= max {
        Ok(())
    } else {
        Err(invalid(field, format!("magnitude must be at most {max}, got {value}")))
    }
}

/// Requires a finite point within [`MAX_COORDINATE_M`] of the origin on both axes.
pub(crate) fn check_point(field: &str, point_m: [f64; 2]) -> Result<(), ScenarioError> {
    for (axis, value) in ["x", "y"].iter().zip(point_m) {
        if !value.is_finite() || value.abs() > MAX_COORDINATE_M {
            return Err(invalid(
                field,
                format!("{axis} must be finite with magnitude at most {MAX_COORDINATE_M} m, got {value}"),
            ));
        }
    }
    Ok(())
}
