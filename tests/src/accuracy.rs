//! How close a served map is to the simulator's truth: the fleet tests' accuracy check
//! (`tests/tests/live.rs`, `tests/tests/containers.rs`).
//!
//! # The bound
//! The served map is unambiguous — every landmark closer to its own true position than to any
//! other landmark — when its errors stay below half the world's minimum landmark separation
//! (`min_separation_m` = 1.5 m in `fleet_4_200`), so RMSE < 0.75 m. What to expect from the
//! sensor and the number of observations: one detection (σ_r = 0.1 m, σ_b = 1°, range ≤ 10 m)
//! places a landmark with ≤ √(0.1² + (10·0.0175)²) ≈ 0.2 m per-axis noise, and at 10 scans/s,
//! 1 m/s and a 10 m range every mapped landmark is seen n ≳ 50 times, so sensor noise alone
//! contributes ≤ 0.2/√50 ≈ 0.03 m. The rest is the robots' pose error when they map (odometry
//! drift, bounded by re-observations), which is what the filters' covariances track: a
//! consistent fused map has E|error|² = tr(Σ) per landmark, so we also require
//! RMSE < 3·√mean tr(Σ) of the served covariances (a factor 9 on the mean squared error, room
//! for within-robot correlation of errors).

use std::collections::HashMap;

use fleetmap_sim::{Scenario, Simulation};

/// The true landmark positions of `scenario` (simulated with its own seed), by id.
pub fn landmark_truth(scenario: &Scenario) -> anyhow::Result<HashMap<String, [f64; 2]>> {
    Ok(Simulation::new(scenario, scenario.seed)?
        .world()
        .landmarks()
        .iter()
        .map(|l| (l.id.to_string(), [l.x_m, l.y_m]))
        .collect())
}

/// A served map's landmarks against the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Accuracy {
    /// Landmarks served.
    pub landmarks: usize,
    /// RMSE of their means against the truth \[m\].
    pub rmse_m: f64,
    /// What their covariances predict: √(mean tr Σ) \[m\].
    pub predicted_m: f64,
}

impl Accuracy {
    /// Scores the `landmarks` array of `GET /api/v1/map` against `truth`. An error names a
    /// landmark that does not exist or a malformed entry.
    pub fn of_map(map: &serde_json::Value, truth: &HashMap<String, [f64; 2]>) -> anyhow::Result<Self> {
        let landmarks = map["landmarks"].as_array().ok_or_else(|| anyhow::anyhow!("no landmarks array"))?;
        anyhow::ensure!(!landmarks.is_empty(), "the map has no landmarks");
        let (mut squared, mut trace) = (0.0, 0.0);
        for l in landmarks {
            let number =
                |v: &serde_json::Value| v.as_f64().ok_or_else(|| anyhow::anyhow!("malformed landmark {l}"));
            let id = l["id"].as_str().ok_or_else(|| anyhow::anyhow!("landmark without id: {l}"))?;
            let true_xy = truth.get(id).ok_or_else(|| anyhow::anyhow!("landmark {id} does not exist"))?;
            let (x, y) = (number(&l["x"])?, number(&l["y"])?);
            squared += (x - true_xy[0]).powi(2) + (y - true_xy[1]).powi(2);
            trace += number(&l["cov"][0])? + number(&l["cov"][2])?;
        }
        let n = landmarks.len() as f64;
        Ok(Self { landmarks: landmarks.len(), rmse_m: (squared / n).sqrt(), predicted_m: (trace / n).sqrt() })
    }

    /// The fleet tests' bound (see the module docs), or why it is not met.
    pub fn check(&self) -> Result<(), String> {
        if self.rmse_m >= 0.75 {
            return Err(format!("landmark RMSE {:.3} m >= 0.75 m", self.rmse_m));
        }
        if self.rmse_m >= 3.0 * self.predicted_m {
            return Err(format!(
                "landmark RMSE {:.3} m >= 3x the {:.3} m the covariances predict",
                self.rmse_m, self.predicted_m
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_against_the_truth_and_names_unknown_landmarks() {
        let truth: HashMap<String, [f64; 2]> =
            [("g1".to_owned(), [0.0, 0.0]), ("g2".to_owned(), [10.0, 0.0])].into_iter().collect();
        let map = serde_json::json!({"landmarks": [
            {"id": "g1", "x": 0.6, "y": 0.8, "cov": [0.01, 0.0, 0.01]},
            {"id": "g2", "x": 10.0, "y": 0.0, "cov": [0.01, 0.0, 0.01]},
        ]});
        let accuracy = Accuracy::of_map(&map, &truth).unwrap();
        // Errors 1 m and 0: RMSE √(1 / 2) ≈ 0.707 m, under 0.75 m; tr Σ = 0.02 each, so the
        // covariances predict 0.141 m and 0.707 m is over 3x that.
        assert!((accuracy.rmse_m - (0.5f64).sqrt()).abs() < 1e-12);
        assert!((accuracy.predicted_m - (0.02f64).sqrt()).abs() < 1e-12);
        assert!(accuracy.check().unwrap_err().contains("3x"), "{accuracy:?}");
        let consistent = Accuracy { predicted_m: 0.3, ..accuracy };
        assert_eq!(consistent.check(), Ok(()));
        assert!(Accuracy { rmse_m: 0.8, ..consistent }.check().unwrap_err().contains("0.75 m"));
        let unknown =
            serde_json::json!({"landmarks": [{"id": "g9", "x": 0.0, "y": 0.0, "cov": [1.0, 0.0, 1.0]}]});
        assert!(Accuracy::of_map(&unknown, &truth).unwrap_err().to_string().contains("g9"));
        assert!(Accuracy::of_map(&serde_json::json!({"landmarks": []}), &truth).is_err());
    }
}
