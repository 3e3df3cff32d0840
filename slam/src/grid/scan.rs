//! A planar range scan (a 2D lidar sweep) and how its readings are classified.
//!
//! Beam `i` points at `angle_min_rad + i · angle_increment_rad` in the sensor frame (x ahead,
//! counter-clockwise positive), the layout of a ROS `LaserScan`. Readings are classified as
//! Probabilistic Robotics §6.3 distinguishes them: a *hit* (`range_min_m ≤ r < range_max_m`),
//! *no return* (`r ≥ range_max_m`, including +∞: the beam saw nothing within range, the
//! book's `z_max` reading), or *invalid* (NaN, or below `range_min_m`: the sensor's own
//! dropout or a return from the robot's body). Invalid readings carry no information and are
//! skipped by every consumer rather than rejected, since real sensors emit them routinely.

use super::error::GridError;
use nalgebra::Vector2;

/// One sweep of a planar range finder.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    /// Angle of the first beam in the sensor frame \[rad\].
    pub angle_min_rad: f64,
    /// Angle between consecutive beams \[rad\] (negative for clockwise sweeps).
    pub angle_increment_rad: f64,
    /// Readings below this are invalid \[m\].
    pub range_min_m: f64,
    /// Readings at or above this are "no return" \[m\]: the sensor's maximum range `z_max`.
    pub range_max_m: f64,
    /// One reading per beam \[m\].
    pub ranges_m: Vec<f32>,
}

/// What a reading says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Reading {
    /// An obstacle at this range \[m\].
    Hit(f64),
    /// Nothing within `range_max_m`.
    NoReturn,
    /// No information (NaN or below `range_min_m`).
    Invalid,
}

impl Scan {
    /// Checks the scan's geometry: finite angles, `0 ≤ range_min_m < range_max_m < ∞`.
    pub fn validate(&self) -> Result<(), GridError> {
        let invalid = |field: &'static str, reason: String| Err(GridError::InvalidScan { field, reason });
        if !self.angle_min_rad.is_finite() {
            return invalid("angle_min_rad", format!("{} is not finite", self.angle_min_rad));
        }
        if !self.angle_increment_rad.is_finite() {
            return invalid("angle_increment_rad", format!("{} is not finite", self.angle_increment_rad));
        }
        if !(self.range_min_m.is_finite() && self.range_min_m >= 0.0) {
            return invalid("range_min_m", format!("{} must be finite and >= 0", self.range_min_m));
        }
        if !(self.range_max_m.is_finite() && self.range_max_m > self.range_min_m) {
            return invalid(
                "range_max_m",
                format!("{} must be finite and > range_min_m = {}", self.range_max_m, self.range_min_m),
            );
        }
        Ok(())
    }

    /// Angle of beam `beam` in the sensor frame \[rad\].
    pub fn beam_angle_rad(&self, beam: usize) -> f64 {
        self.angle_min_rad + beam as f64 * self.angle_increment_rad
    }

    /// The classification of beam `beam`'s reading.
    pub fn reading(&self, beam: usize) -> Reading {
        let r = f64::from(self.ranges_m[beam]);
        if r.is_nan() || r < self.range_min_m {
            Reading::Invalid
        } else if r >= self.range_max_m {
            Reading::NoReturn
        } else {
            Reading::Hit(r)
        }
    }

    /// Every beam as `(angle_rad, reading)`.
    pub fn beams(&self) -> impl Iterator<Item = (f64, Reading)> + '_ {
        (0..self.ranges_m.len()).map(|i| (self.beam_angle_rad(i), self.reading(i)))
    }

    /// The end points of the hits in the sensor frame \[m\], in beam order.
    pub fn hit_points_in_sensor(&self) -> Vec<Vector2<f64>> {
        self.beams()
            .filter_map(|(angle, reading)| match reading {
                Reading::Hit(r) => Some(Vector2::new(r * angle.cos(), r * angle.sin())),
                _ => None,
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readings_are_classified_at_the_documented_bounds() {
        let scan = Scan {
            angle_min_rad: -1.0,
            angle_increment_rad: 0.5,
            range_min_m: 0.1,
            range_max_m: 5.0,
            ranges_m: vec![0.05, 0.1, 4.99, 5.0, f32::INFINITY, f32::NAN, -1.0],
        };
        scan.validate().unwrap();
        let readings: Vec<_> = (0..7).map(|i| scan.reading(i)).collect();
        assert_eq!(readings[0], Reading::Invalid);
        assert_eq!(readings[1], Reading::Hit(f64::from(0.1f32)));
        assert_eq!(readings[2], Reading::Hit(f64::from(4.99f32)));
        assert_eq!(readings[3..5], [Reading::NoReturn, Reading::NoReturn]);
        assert_eq!(readings[5..7], [Reading::Invalid, Reading::Invalid]);
        assert_eq!(scan.beam_angle_rad(4), 1.0);
        assert_eq!(scan.hit_points_in_sensor().len(), 2);
    }

    #[test]
    fn bad_geometry_is_rejected_naming_the_field() {
        let good = Scan {
            angle_min_rad: 0.0,
            angle_increment_rad: 0.1,
            range_min_m: 0.0,
            range_max_m: 1.0,
            ranges_m: vec![],
        };
        let field = |s: Scan| match s.validate() {
            Err(GridError::InvalidScan { field, .. }) => field,
            other => panic!("expected InvalidScan, got {other:?}"),
        };
        assert_eq!(field(Scan { angle_increment_rad: f64::NAN, ..good.clone() }), "angle_increment_rad");
        assert_eq!(field(Scan { range_max_m: 0.0, ..good.clone() }), "range_max_m");
        assert_eq!(field(Scan { range_max_m: f64::INFINITY, ..good.clone() }), "range_max_m");
        assert_eq!(field(Scan { range_min_m: -0.1, ..good.clone() }), "range_min_m");
        assert_eq!(field(Scan { angle_min_rad: f64::INFINITY, ..good }), "angle_min_rad");
    }
}
