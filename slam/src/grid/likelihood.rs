//! The likelihood-field measurement model of a range scan (Probabilistic Robotics §6.4,
//! Table 6.3 `likelihood_field_range_finder_model`), for weighting a particle's pose against
//! its map.
//!
//! Each hit's end point is projected into the world, and the reading's likelihood is a mixture
//! of a Gaussian in the distance `d` to the nearest obstacle and a uniform over the range:
//! `p(z_k | x, m) = z_hit · N(d; 0, σ_hit²) + z_rand / z_max`. Readings of `z_max` (no
//! return) are skipped, as in the table, and so are invalid ones. Beams are treated as
//! independent, so the scan's log-likelihood is the sum over beams.

use super::distance::ObstacleDistance;
use super::error::GridError;
use super::scan::{Reading, Scan};
use crate::geometry::Pose2;
use nalgebra::Vector2;

/// Parameters of the likelihood-field model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LikelihoodFieldModel {
    /// Weight of the Gaussian "hit" component. Default 0.95.
    pub z_hit: f64,
    /// Weight of the uniform "random reading" component, spread over `[0, z_max)`.
    /// Default 0.05. `z_hit + z_rand ≤ 1`; the rest of the book's mixture, `z_max`, is the
    /// weight of no-return readings, which this model skips.
    pub z_rand: f64,
    /// Std of the end point's distance to the nearest obstacle \[m\]. Default 0.1: range noise,
    /// the grid's half-cell quantization and the spread of a particle cloud all widen it.
    pub sigma_hit_m: f64,
}

impl Default for LikelihoodFieldModel {
    fn default() -> Self {
        Self { z_hit: 0.95, z_rand: 0.05, sigma_hit_m: 0.1 }
    }
}

impl LikelihoodFieldModel {
    /// Checks `z_hit > 0`, `z_rand ≥ 0`, `z_hit + z_rand ≤ 1` and `σ_hit > 0`, all finite.
    pub fn validate(&self) -> Result<(), GridError> {
        let invalid = |name, reason| Err(GridError::InvalidParameter { name, reason });
        if !(self.z_hit.is_finite() && self.z_hit > 0.0) {
            return invalid("z_hit", format!("{} must be finite and > 0", self.z_hit));
        }
        if !(self.z_rand.is_finite() && self.z_rand >= 0.0) {
            return invalid("z_rand", format!("{} must be finite and >= 0", self.z_rand));
        }
        if self.z_hit + self.z_rand > 1.0 + 1e-12 {
            return invalid("z_rand", format!("z_hit + z_rand = {} must be <= 1", self.z_hit + self.z_rand));
        }
        if !(self.sigma_hit_m.is_finite() && self.sigma_hit_m > 0.0) {
            return invalid("sigma_hit_m", format!("{} must be finite and > 0", self.sigma_hit_m));
        }
        Ok(())
    }

    /// `ln p(z_k | x, m)` of one hit whose end point lies `distance_m` from the nearest obstacle,
    /// for a sensor of maximum range `range_max_m`.
    pub fn beam_log_likelihood(&self, distance_m: f64, range_max_m: f64) -> f64 {
        let sigma = self.sigma_hit_m;
        let gaussian =
            (-0.5 * (distance_m / sigma).powi(2)).exp() / (sigma * (2.0 * std::f64::consts::PI).sqrt());
        (self.z_hit * gaussian + self.z_rand / range_max_m).ln()
    }
}

/// `ln p(z | x, m) = Σ_k ln p(z_k | x, m)` over the hits of `scan` taken at
/// `world_from_sensor` (Probabilistic Robotics Table 6.3, in log form).
///
/// `field` is a precomputed [`LikelihoodField`](super::LikelihoodField) or a
/// [`NearestObstacleSearch`](super::NearestObstacleSearch) over the grid itself.
pub fn scan_log_likelihood(
    field: &impl ObstacleDistance,
    world_from_sensor: &Pose2,
    scan: &Scan,
    model: &LikelihoodFieldModel,
) -> Result<f64, GridError> {
    model.validate()?;
    scan.validate()?;
    if !world_from_sensor.is_finite() {
        return Err(GridError::OutOfBounds {
            what: "world_from_sensor",
            x_m: world_from_sensor.x,
            y_m: world_from_sensor.y,
        });
    }
    let log_likelihood = scan
        .beams()
        .filter_map(|(angle, reading)| match reading {
            Reading::Hit(r) => Some(Vector2::new(r * angle.cos(), r * angle.sin())),
            Reading::NoReturn | Reading::Invalid => None,
        })
        .map(|point_in_sensor| {
            let point_in_world = world_from_sensor.transform_point(&point_in_sensor);
            model.beam_log_likelihood(field.distance_to_obstacle_m(&point_in_world), scan.range_max_m)
        })
        .sum();
    Ok(log_likelihood)
}
