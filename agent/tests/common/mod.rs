//! Helpers shared by the dataset loader tests.

use fleetmap_agent::datasets::DatasetError;

/// Asserts that a loader error points at `file:line` and gives `reason`.
pub fn assert_names_line(error: &DatasetError, file: &str, line: usize, reason: &str) {
    assert_eq!(error.line(), Some(line), "{file}: {error}");
    let message = error.to_string();
    assert!(message.contains(&format!("{file}:{line}: ")), "{message}");
    assert!(message.contains(reason), "{message} should say {reason:?}");
}
