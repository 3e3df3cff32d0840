//! Query-string parameters of the API, sans-IO: every handler's `(name, value)` pairs go
//! through [`Params`], which refuses unknown and repeated parameters and parses values, each
//! error naming the parameter at fault (the HTTP shell turns it into a 400).

use crate::grid_render::QueryError;

/// Largest `|x|`, `|y|` of a bounding box \[m\]: the wire format's coordinate bound, so every
/// servable landmark lies within it.
pub const MAX_BBOX_COORDINATE_M: f64 = fleetmap_proto::validate::MAX_COORDINATE_M;

/// The query of one request, checked against the parameters its endpoint knows.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Params {
    pairs: Vec<(String, String)>,
}

impl Params {
    /// Checks `pairs` against `known`: an unknown or repeated parameter is an error naming it.
    pub fn new(pairs: Vec<(String, String)>, known: &[&str]) -> Result<Self, QueryError> {
        for (index, (name, _)) in pairs.iter().enumerate() {
            if !known.contains(&name.as_str()) {
                let expected = if known.is_empty() { "none".to_owned() } else { known.join(", ") };
                return Err(error(name, format!("unknown parameter {name:?} (expected {expected})")));
            }
            if pairs[..index].iter().any(|(n, _)| n == name) {
                return Err(error(name, format!("parameter {name:?} is given more than once")));
            }
        }
        Ok(Self { pairs })
    }

    /// The raw value of `name`, if given.
    pub fn get(&self, name: &str) -> Option<&str> {
        self.pairs.iter().find(|(n, _)| n == name).map(|(_, v)| v.as_str())
    }

    /// `name` as a non-negative integer, if given.
    pub fn u64(&self, name: &str) -> Result<Option<u64>, QueryError> {
        self.get(name)
            .map(|v| {
                v.trim()
                    .parse::<u64>()
                    .map_err(|_| error(name, format!("{name} must be a non-negative integer, got {v:?}")))
            })
            .transpose()
    }

    /// `name` as a hexadecimal integer (as the API writes server instances), if given.
    pub fn hex_u64(&self, name: &str) -> Result<Option<u64>, QueryError> {
        self.get(name)
            .map(|v| {
                u64::from_str_radix(v.trim(), 16)
                    .map_err(|_| error(name, format!("{name} must be a hexadecimal integer, got {v:?}")))
            })
            .transpose()
    }

    /// `name` as a finite number, if given.
    pub fn f64(&self, name: &str) -> Result<Option<f64>, QueryError> {
        self.get(name)
            .map(|v| {
                v.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| error(name, format!("{name} must be a finite number, got {v:?}")))
            })
            .transpose()
    }

    /// `name` as a bounding box `x0,y0,x1,y1` (metres, `x0 < x1`, `y0 < y1`, every coordinate
    /// within ±[`MAX_BBOX_COORDINATE_M`]), if given.
    pub fn bbox(&self, name: &str) -> Result<Option<BoundingBox>, QueryError> {
        let Some(value) = self.get(name) else { return Ok(None) };
        let numbers: Vec<Option<f64>> = value
            .split(',')
            .map(|part| part.trim().parse::<f64>().ok().filter(|x| x.abs() <= MAX_BBOX_COORDINATE_M))
            .collect();
        let [Some(x0), Some(y0), Some(x1), Some(y1)] = numbers[..] else {
            let message = format!(
                "{name} must be x0,y0,x1,y1: four numbers in metres within ±{MAX_BBOX_COORDINATE_M}, got {value:?}"
            );
            return Err(error(name, message));
        };
        if x1 <= x0 || y1 <= y0 {
            let message = format!("{name} must have x0 < x1 and y0 < y1, got {value:?}");
            return Err(error(name, message));
        }
        Ok(Some(BoundingBox { x0, y0, x1, y1 }))
    }
}

/// An axis-aligned rectangle in the world frame \[m\], closed on every side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundingBox {
    /// Smallest x.
    pub x0: f64,
    /// Smallest y.
    pub y0: f64,
    /// Largest x.
    pub x1: f64,
    /// Largest y.
    pub y1: f64,
}

impl BoundingBox {
    /// Whether `(x, y)` lies inside or on the border.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        (self.x0..=self.x1).contains(&x) && (self.y0..=self.y1).contains(&y)
    }
}

fn error(parameter: &str, message: String) -> QueryError {
    QueryError { parameter: parameter.to_owned(), message }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(query: &[(&str, &str)], known: &[&str]) -> Result<Params, QueryError> {
        Params::new(query.iter().map(|(n, v)| (n.to_string(), v.to_string())).collect(), known)
    }

    #[test]
    fn unknown_and_repeated_parameters_are_named() {
        let e = params(&[("bbox", "0,0,1,1"), ("zoom", "3")], &["bbox"]).unwrap_err();
        assert_eq!(e.parameter, "zoom");
        assert!(e.message.contains("expected bbox"), "{}", e.message);
        let e = params(&[("since", "1"), ("since", "2")], &["since"]).unwrap_err();
        assert_eq!(e.parameter, "since");
        assert!(e.message.contains("more than once"));
        let e = params(&[("x", "1")], &[]).unwrap_err();
        assert!(e.message.contains("expected none"), "{}", e.message);
    }

    #[test]
    fn numbers_parse_or_name_the_parameter() {
        let p = params(&[("since", " 7 "), ("t", "-1.5")], &["since", "t"]).unwrap();
        assert_eq!(p.u64("since").unwrap(), Some(7));
        assert_eq!(p.f64("t").unwrap(), Some(-1.5));
        assert_eq!(p.u64("absent").unwrap(), None);
        let p = params(&[("instance", "1aF")], &["instance"]).unwrap();
        assert_eq!(p.hex_u64("instance").unwrap(), Some(0x1af));
        let p = params(&[("instance", "0x1")], &["instance"]).unwrap();
        assert_eq!(p.hex_u64("instance").unwrap_err().parameter, "instance");
        for bad in ["-1", "1.5", "", "x"] {
            let p = params(&[("since", bad)], &["since"]).unwrap();
            assert_eq!(p.u64("since").unwrap_err().parameter, "since", "{bad:?}");
        }
        for bad in ["NaN", "inf", "1e400", "one"] {
            let p = params(&[("t", bad)], &["t"]).unwrap();
            assert_eq!(p.f64("t").unwrap_err().parameter, "t", "{bad:?}");
        }
    }

    #[test]
    fn bounding_boxes() {
        let p = params(&[("bbox", "-1, -2.5,3,4")], &["bbox"]).unwrap();
        let b = p.bbox("bbox").unwrap().unwrap();
        assert_eq!(b, BoundingBox { x0: -1.0, y0: -2.5, x1: 3.0, y1: 4.0 });
        assert!(b.contains(-1.0, 4.0) && b.contains(0.0, 0.0));
        assert!(!b.contains(3.01, 0.0) && !b.contains(0.0, -2.6));
        for bad in ["0,0,1", "0,0,1,1,1", "0,0,0,1", "0,2,1,1", "a,0,1,1", "0,0,1e7,1", "0,0,NaN,1"] {
            let p = params(&[("bbox", bad)], &["bbox"]).unwrap();
            let e = p.bbox("bbox").unwrap_err();
            assert_eq!(e.parameter, "bbox", "{bad:?}");
        }
    }
}
