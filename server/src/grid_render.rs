//! Rendering the grid for HTTP, sans-IO: query parsing, the raster, PNG, ROS `map_server`
//! PGM + YAML, and the metadata JSON. The handlers in [`crate::http`] only call these.
//!
//! # Pixels
//! A cell is classified like ROS `map_server` in `trinary` mode reads a map back: with
//! `p = 1 − 1 / (1 + e^l)` its occupancy probability, *occupied* if `p > 0.65`
//! ([`OCCUPIED_THRESH`]), *free* if `p < 0.196` ([`FREE_THRESH`]), else *unknown* (never
//! observed cells have `l = 0`, `p = 0.5`). Pixels are those `map_saver` writes: occupied 0
//! (black), free 254 (white), unknown 205 (gray); the PNG uses the same raster.
//!
//! # Geometry
//! The image covers whole cells. Without a region it covers the layer's tiles' bounding box
//! (tile-aligned, as `GET /api/v1/grid/meta` reports it). A region `x0, y0, x1, y1` (metres,
//! world frame) is snapped outward to whole cells, and may extend beyond the mapped area
//! (unknown there), so images of a fixed region line up across versions. Rows run from the
//! largest y (first row) down, columns from the smallest x; the YAML's `origin` is the
//! lower-left corner of the image, as `map_server` expects. Images larger than
//! [`MAX_GRID_PIXELS`] are refused, never silently cropped (a cropped image would not match
//! its origin).

use std::collections::HashMap;
use std::hash::{Hash, Hasher};
use std::sync::Arc;

use fleetmap_proto::{self as proto, GRID_TILE_CELLS, TileCells};
use serde::Serialize;

use crate::grid::{GridSnapshot, Layer, TileKey};
use crate::map::RobotStatus;

/// Most pixels of one rendered image (8192 × 4096: 410 m × 205 m at 5 cm).
pub const MAX_GRID_PIXELS: u64 = 1 << 25;

/// Largest accepted `|x0|`, `|y0|`, `|x1|`, `|y1|` of a region \[m\] (the wire format's
/// coordinate bound).
pub const MAX_REGION_COORDINATE_M: f64 = proto::validate::MAX_COORDINATE_M;

/// `map_server`'s `occupied_thresh`, written into the YAML: the obstacle threshold the
/// evaluations' map comparison uses too ([`fleetmap_slam::grid::OCCUPIED_PROBABILITY`]).
pub const OCCUPIED_THRESH: f64 = fleetmap_slam::grid::OCCUPIED_PROBABILITY;
/// `map_server`'s `free_thresh`, written into the YAML.
pub const FREE_THRESH: f64 = 0.196;

/// Smallest occupied cell value: `p > 0.65` ⇔ `l > ln(0.65 / 0.35) = 0.619` ⇔ `q ≥ 10`
/// (checked against the formula in the tests).
pub const OCCUPIED_MIN_Q: i8 = 10;
/// Largest free cell value: `p < 0.196` ⇔ `l < ln(0.196 / 0.804) = −1.411` ⇔ `q ≤ −23`.
pub const FREE_MAX_Q: i8 = -23;

/// Pixel of an occupied cell.
pub const PIXEL_OCCUPIED: u8 = 0;
/// Pixel of a free cell.
pub const PIXEL_FREE: u8 = 254;
/// Pixel of an unknown cell.
pub const PIXEL_UNKNOWN: u8 = 205;

/// Tolerance of the snapping of a region to cells \[cells\]: a corner within it of a cell
/// boundary is on the boundary (`0.15 / 0.05` is `2.9999999999999996`).
const SNAP_TOLERANCE_CELLS: f64 = 1e-6;

/// The pixel of a cell with quantized log-odds `q`.
pub fn pixel(q: i8) -> u8 {
    if q >= OCCUPIED_MIN_Q {
        PIXEL_OCCUPIED
    } else if q <= FREE_MAX_Q {
        PIXEL_FREE
    } else {
        PIXEL_UNKNOWN
    }
}

/// The image formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// Grayscale 8-bit PNG.
    Png,
    /// Binary (P5) PGM, for `map_server`.
    Pgm,
    /// `map_server`'s YAML for the PGM.
    Yaml,
}

impl Format {
    /// The file extension, also used in ETags.
    pub fn extension(self) -> &'static str {
        match self {
            Format::Png => "png",
            Format::Pgm => "pgm",
            Format::Yaml => "yaml",
        }
    }

    /// The `Content-Type`.
    pub fn content_type(self) -> &'static str {
        match self {
            Format::Png => "image/png",
            Format::Pgm => "image/x-portable-graymap",
            Format::Yaml => "application/yaml",
        }
    }
}

/// The documented form of an image request's query (for the OpenAPI document; requests are
/// parsed from their raw pairs by [`GridQuery::parse`], which names a bad parameter).
#[derive(Debug, Clone, Default, PartialEq, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct GridImageParams {
    /// Render this robot's own layer instead of the merged grid.
    pub robot: Option<String>,
    /// Region: smallest x \[m\] (all four of `x0, y0, x1, y1` or none).
    pub x0: Option<f64>,
    /// Region: smallest y \[m\].
    pub y0: Option<f64>,
    /// Region: largest x \[m\].
    pub x1: Option<f64>,
    /// Region: largest y \[m\].
    pub y1: Option<f64>,
}

/// The query of an image request.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GridQuery {
    /// Render this robot's own layer instead of the merged grid.
    pub robot: Option<String>,
    /// `[x0, y0, x1, y1]` \[m\], `x0 < x1`, `y0 < y1`.
    pub region_m: Option<[f64; 4]>,
}

/// A bad query parameter: a 400 naming it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct QueryError {
    /// The parameter(s) at fault.
    pub parameter: String,
    /// What is wrong.
    pub message: String,
}

impl QueryError {
    fn new(parameter: impl Into<String>, message: impl Into<String>) -> Self {
        Self { parameter: parameter.into(), message: message.into() }
    }
}

const REGION_PARAMS: [&str; 4] = ["x0", "y0", "x1", "y1"];

impl GridQuery {
    /// Parses the query's `(name, value)` pairs: `robot`, and the region `x0`, `y0`, `x1`,
    /// `y1` (all four or none). Anything else, a repeated parameter, a robot id that is not
    /// one, a value that is not a finite number within ±[`MAX_REGION_COORDINATE_M`], or an
    /// empty region is an error naming the parameter.
    pub fn parse(pairs: &[(String, String)]) -> Result<Self, QueryError> {
        let mut robot = None;
        let mut region: [Option<f64>; 4] = [None; 4];
        for (index, (name, value)) in pairs.iter().enumerate() {
            if pairs[..index].iter().any(|(n, _)| n == name) {
                return Err(QueryError::new(name, format!("parameter {name:?} is given more than once")));
            }
            if name == "robot" {
                if !proto::keys::valid_robot_id(value) {
                    let message =
                        format!("robot {value:?} is not a robot id (1..=64 bytes of [A-Za-z0-9_-])");
                    return Err(QueryError::new(name, message));
                }
                robot = Some(value.clone());
            } else if let Some(i) = REGION_PARAMS.iter().position(|p| p == name) {
                let number = value.trim().parse::<f64>().ok().filter(|v| v.abs() <= MAX_REGION_COORDINATE_M);
                let Some(number) = number else {
                    let message = format!(
                        "{name} must be a coordinate in metres within ±{MAX_REGION_COORDINATE_M}, got {value:?}"
                    );
                    return Err(QueryError::new(name, message));
                };
                region[i] = Some(number);
            } else {
                let message = format!("unknown parameter {name:?} (expected robot, x0, y0, x1, y1)");
                return Err(QueryError::new(name, message));
            }
        }
        let region_m = match region {
            [None, None, None, None] => None,
            [Some(x0), Some(y0), Some(x1), Some(y1)] => {
                for (lo, hi, lo_name, hi_name) in [(x0, x1, "x0", "x1"), (y0, y1, "y0", "y1")] {
                    if hi <= lo {
                        let message = format!("{hi_name} ({hi}) must be greater than {lo_name} ({lo})");
                        return Err(QueryError::new(hi_name, message));
                    }
                }
                Some([x0, y0, x1, y1])
            }
            _ => {
                let missing =
                    REGION_PARAMS.iter().zip(region).find(|(_, v)| v.is_none()).map_or("", |(n, _)| *n);
                let message = format!("{missing} is missing: a region needs all of x0, y0, x1, y1 (or none)");
                return Err(QueryError::new(missing, message));
            }
        };
        Ok(Self { robot, region_m })
    }
}

/// Why an image cannot be rendered.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    /// No robot has sent a grid tile yet (404).
    #[error("the grid is empty: no robot has sent grid tiles yet")]
    EmptyGrid,
    /// The robot holds no tiles (404).
    #[error("robot {0:?} has no grid tiles")]
    NoRobotTiles(String),
    /// The image would have more than [`MAX_GRID_PIXELS`] pixels (400).
    #[error("{what} is {width}×{height} pixels, more than the {MAX_GRID_PIXELS} allowed: {hint}")]
    TooLarge {
        /// `"the region"` or `"the grid"`.
        what: &'static str,
        /// Width \[px\].
        width: u64,
        /// Height \[px\].
        height: u64,
        /// What to do instead.
        hint: &'static str,
    },
    /// The PNG encoder failed (500).
    #[error("encoding the PNG: {0}")]
    Png(String),
}

/// What to render: a layer and a rectangle of cells. Built by [`Plan::new`] before any
/// pixel is computed, so that the ETag can be checked first.
#[derive(Debug, Clone)]
pub struct Plan {
    layer: Arc<Layer>,
    /// `"merged"` or `"robot.<id>"`.
    layer_name: String,
    resolution_mm: u16,
    /// Global cells `[cx0, cy0, cx1, cy1)`.
    cells: [i64; 4],
}

impl Plan {
    /// Plans the image of `query` over `grid`.
    pub fn new(grid: &GridSnapshot, query: &GridQuery) -> Result<Self, RenderError> {
        let (layer, layer_name) = match &query.robot {
            None => (grid.merged.clone(), "merged".to_owned()),
            Some(id) => match grid.robots.get(id) {
                Some(layer) if !layer.tiles.is_empty() => (layer.clone(), format!("robot.{id}")),
                _ => return Err(RenderError::NoRobotTiles(id.clone())),
            },
        };
        let (Some(bounds), Some(resolution_mm)) = (layer.bounds, grid.resolution_mm) else {
            return Err(RenderError::EmptyGrid);
        };
        let cells = match query.region_m {
            None => bounds.cells(),
            Some([x0, y0, x1, y1]) => {
                let cells_per_m = 1000.0 / f64::from(resolution_mm);
                let (cx0, cx1) = snap_to_cells(x0, x1, cells_per_m);
                let (cy0, cy1) = snap_to_cells(y0, y1, cells_per_m);
                [cx0, cy0, cx1, cy1]
            }
        };
        let plan = Self { layer, layer_name, resolution_mm, cells };
        let (width, height) = (plan.width(), plan.height());
        if width * height > MAX_GRID_PIXELS {
            let (what, hint) = match query.region_m {
                Some(_) => ("the region", "ask for a smaller region"),
                None => ("the grid", "ask for a region with x0, y0, x1, y1"),
            };
            return Err(RenderError::TooLarge { what, width, height, hint });
        }
        Ok(plan)
    }

    /// Image width \[px\].
    pub fn width(&self) -> u64 {
        (self.cells[2] - self.cells[0]) as u64
    }

    /// Image height \[px\].
    pub fn height(&self) -> u64 {
        (self.cells[3] - self.cells[1]) as u64
    }

    /// Cell size \[m\].
    pub fn resolution_m(&self) -> f64 {
        f64::from(self.resolution_mm) / 1000.0
    }

    /// World coordinates of the image's lower-left corner `[x, y]` \[m\] (exact decimals: an
    /// integer number of millimetres).
    pub fn origin_m(&self) -> [f64; 2] {
        let mm = i64::from(self.resolution_mm);
        [(self.cells[0] * mm) as f64 / 1000.0, (self.cells[1] * mm) as f64 / 1000.0]
    }

    /// Strong ETag of the image in `format`: server instance, the content of the tiles it
    /// covers, layer and cells. A change elsewhere in the grid keeps it, so a client that
    /// polls a region only downloads it again when that region changed.
    pub fn etag(&self, instance_id: u64, format: Format) -> String {
        let [cx0, cy0, cx1, cy1] = self.cells;
        format!(
            "\"{instance_id:x}-c{:016x}-{}-{}-{cx0}_{cy0}_{cx1}_{cy1}\"",
            self.content_hash(),
            format.extension(),
            self.layer_name
        )
    }

    /// A hash of the cells of every tile the image covers (with their coordinates) and the
    /// cell size: equal for equal images within one server build. SipHash with fixed keys
    /// over at most [`MAX_GRID_PIXELS`] bytes, far cheaper than encoding the image.
    pub fn content_hash(&self) -> u64 {
        let mut hasher = std::hash::DefaultHasher::new();
        self.resolution_mm.hash(&mut hasher);
        for (key, cells) in self.covered_tiles() {
            key.hash(&mut hasher);
            cells[..].hash(&mut hasher);
        }
        hasher.finish()
    }

    /// The layer's tiles that overlap the plan's cells, in key order.
    fn covered_tiles(&self) -> impl Iterator<Item = (&TileKey, &Arc<TileCells>)> {
        let [cx0, cy0, cx1, cy1] = self.cells;
        let n = GRID_TILE_CELLS as i64;
        let tile_range = |c0: i64, c1: i64| {
            let clamp = |t: i64| t.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
            (clamp(c0.div_euclid(n)), clamp((c1 - 1).div_euclid(n)))
        };
        let (tx0, tx1) = tile_range(cx0, cx1);
        let (ty0, ty1) = tile_range(cy0, cy1);
        self.layer
            .tiles
            .range((tx0, i32::MIN)..=(tx1, i32::MAX))
            .filter(move |((_, ty), _)| (ty0..=ty1).contains(ty))
    }

    /// The pixels, row-major, the first row at the largest y.
    pub fn raster(&self) -> Vec<u8> {
        self.classified(RowOrder::TopFirst, PIXEL_UNKNOWN, pixel)
    }

    /// Every cell of the plan mapped through `classify`, row-major in `order`; cells without a
    /// tile are `unknown`.
    pub fn classified(&self, order: RowOrder, unknown: u8, classify: impl Fn(i8) -> u8) -> Vec<u8> {
        let n = GRID_TILE_CELLS as i64;
        let mut out = vec![unknown; self.width() as usize * self.height() as usize];
        for (&(tx, ty), cells) in self.covered_tiles() {
            let origin = (i64::from(tx) * n, i64::from(ty) * n);
            copy_tile(cells, origin, self.cells, order, &classify, &mut out);
        }
        out
    }

    /// The image as a grayscale 8-bit PNG.
    pub fn png(&self) -> Result<Vec<u8>, RenderError> {
        let pixels = self.raster();
        let mut out = Vec::new();
        // Both sides are at most MAX_GRID_PIXELS, so they fit in u32.
        let mut encoder = png::Encoder::new(&mut out, self.width() as u32, self.height() as u32);
        encoder.set_color(png::ColorType::Grayscale);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        let png_error = |e: png::EncodingError| RenderError::Png(e.to_string());
        let mut writer = encoder.write_header().map_err(png_error)?;
        writer.write_image_data(&pixels).map_err(png_error)?;
        writer.finish().map_err(png_error)?;
        Ok(out)
    }

    /// The image as a binary PGM (P5, maxval 255), as `map_server` reads it.
    pub fn pgm(&self) -> Vec<u8> {
        let mut out = format!("P5\n{} {}\n255\n", self.width(), self.height()).into_bytes();
        out.extend_from_slice(&self.raster());
        out
    }

    /// `map_server`'s YAML for [`Self::pgm`] saved as `grid.pgm` beside it.
    pub fn yaml(&self) -> String {
        let [x, y] = self.origin_m();
        format!(
            "image: grid.pgm\nmode: trinary\nresolution: {:?}\norigin: [{x:?}, {y:?}, 0.0]\nnegate: 0\n\
             occupied_thresh: {OCCUPIED_THRESH:?}\nfree_thresh: {FREE_THRESH:?}\n",
            self.resolution_m()
        )
    }
}

/// The cells `[c0, c1)` covering `[lo_m, hi_m)`, snapped outward to whole cells, at least
/// one. `|lo_m|, |hi_m| ≤ 1e6` m at ≤ 100 cells per metre (10 mm) is ≤ 1e8 cells: exact in i64.
fn snap_to_cells(lo_m: f64, hi_m: f64, cells_per_m: f64) -> (i64, i64) {
    let c0 = (lo_m * cells_per_m + SNAP_TOLERANCE_CELLS).floor() as i64;
    let c1 = (hi_m * cells_per_m - SNAP_TOLERANCE_CELLS).ceil() as i64;
    (c0, c1.max(c0 + 1))
}

/// The order of the rows of a raster.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowOrder {
    /// The first row is the largest y (images: PNG, PGM).
    TopFirst,
    /// The first row is the smallest y (ROS `nav_msgs/OccupancyGrid`: row-major from the origin).
    BottomFirst,
}

/// Writes the classified cells of the tile whose lower-left cell is `origin` into `out` (the
/// raster of cells `[cx0, cy0, cx1, cy1)`, rows in `order`).
fn copy_tile(
    cells: &TileCells,
    origin: (i64, i64),
    [cx0, cy0, cx1, cy1]: [i64; 4],
    order: RowOrder,
    classify: &impl Fn(i8) -> u8,
    out: &mut [u8],
) {
    let n = GRID_TILE_CELLS as i64;
    let width = (cx1 - cx0) as usize;
    let (ix0, ix1) = ((cx0 - origin.0).max(0), (cx1 - origin.0).min(n));
    if ix0 >= ix1 {
        return;
    }
    for iy in (cy0 - origin.1).max(0)..(cy1 - origin.1).min(n) {
        let row = match order {
            RowOrder::TopFirst => (cy1 - 1 - (origin.1 + iy)) as usize,
            RowOrder::BottomFirst => (origin.1 + iy - cy0) as usize,
        };
        let start = row * width + (origin.0 + ix0 - cx0) as usize;
        let source = &cells[(iy * n + ix0) as usize..(iy * n + ix1) as usize];
        for (value, &q) in out[start..start + source.len()].iter_mut().zip(source) {
            *value = classify(q);
        }
    }
}

/// An axis-aligned rectangle in the world frame \[m\].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, utoipa::ToSchema)]
pub struct BoundsM {
    /// Smallest x.
    pub x0: f64,
    /// Smallest y.
    pub y0: f64,
    /// Largest x.
    pub x1: f64,
    /// Largest y.
    pub y1: f64,
}

/// One robot's line of [`GridMeta`].
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RobotGridMeta {
    /// Robot id.
    pub id: String,
    /// Tiles of the robot the server holds.
    pub tiles: usize,
    /// Tiles the robot reports holding.
    pub tiles_total: u32,
    /// Tiles ignored as stale (duplicates, older versions).
    pub stale_tiles: u64,
}

/// The body of `GET /api/v1/grid/meta`.
#[derive(Debug, Clone, PartialEq, Serialize, utoipa::ToSchema)]
pub struct GridMeta {
    /// Grid version (the `g<N>` of the image ETags).
    pub version: u64,
    /// Frame of every coordinate: always `"world"`.
    pub frame: &'static str,
    /// Cell size \[m\], `null` until fixed.
    pub resolution_m: Option<f64>,
    /// Tile edge \[cells\].
    pub tile_cells: usize,
    /// Tile edge \[m\], `null` until the resolution is fixed.
    pub tile_size_m: Option<f64>,
    /// Extent of the merged grid's tiles (what the images cover without a region), `null`
    /// when empty.
    pub bounds_m: Option<BoundsM>,
    /// Size of the whole-grid image `[width, height]` \[px\], `null` when empty.
    pub size_px: Option<[u64; 2]>,
    /// Tiles in the merged grid.
    pub tiles: usize,
    /// Robots that sent tiles, by id.
    pub robots: Vec<RobotGridMeta>,
}

/// The grid metadata of `grid`, with the robots' counters from `statuses`.
pub fn meta(grid: &GridSnapshot, statuses: &HashMap<String, RobotStatus>) -> GridMeta {
    let resolution_m = grid.resolution_mm.map(|mm| f64::from(mm) / 1000.0);
    let extent = grid.merged.bounds.zip(grid.resolution_mm).map(|(bounds, mm)| {
        let [cx0, cy0, cx1, cy1] = bounds.cells();
        let m = |c: i64| (c * i64::from(mm)) as f64 / 1000.0;
        let size = [(cx1 - cx0) as u64, (cy1 - cy0) as u64];
        (BoundsM { x0: m(cx0), y0: m(cy0), x1: m(cx1), y1: m(cy1) }, size)
    });
    let robots = grid
        .robots
        .iter()
        .map(|(id, layer)| {
            let status = statuses.get(id);
            RobotGridMeta {
                id: id.clone(),
                tiles: layer.tiles.len(),
                tiles_total: status.map_or(0, |s| s.grid_tiles_total),
                stale_tiles: status.map_or(0, |s| s.stale_tiles),
            }
        })
        .collect();
    GridMeta {
        version: grid.version,
        frame: "world",
        resolution_m,
        tile_cells: GRID_TILE_CELLS,
        tile_size_m: grid.resolution_mm.map(|mm| (i64::from(mm) * GRID_TILE_CELLS as i64) as f64 / 1000.0),
        bounds_m: extent.map(|(b, _)| b),
        size_px: extent.map(|(_, s)| s),
        tiles: grid.merged.tiles.len(),
        robots,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fleetmap_proto::grid::dequantize_log_odds;

    #[test]
    fn thresholds_match_the_probability_rule() {
        for q in i8::MIN..=i8::MAX {
            let l = f64::from(dequantize_log_odds(q));
            let p = 1.0 - 1.0 / (1.0 + l.exp());
            let expected = if p > OCCUPIED_THRESH {
                PIXEL_OCCUPIED
            } else if p < FREE_THRESH {
                PIXEL_FREE
            } else {
                PIXEL_UNKNOWN
            };
            assert_eq!(pixel(q), expected, "q = {q}, p = {p}");
        }
        assert_eq!(pixel(0), PIXEL_UNKNOWN);
        // map_server reads our pixels back as the same classes: occ = (255 − v) / 255.
        let occ = |v: u8| (255.0 - f64::from(v)) / 255.0;
        assert!(occ(PIXEL_OCCUPIED) > OCCUPIED_THRESH);
        assert!(occ(PIXEL_FREE) < FREE_THRESH);
        assert!((FREE_THRESH..=OCCUPIED_THRESH).contains(&occ(PIXEL_UNKNOWN)));
    }

    fn pairs(query: &[(&str, &str)]) -> Vec<(String, String)> {
        query.iter().map(|&(k, v)| (k.to_owned(), v.to_owned())).collect()
    }

    #[test]
    fn queries_parse() {
        assert_eq!(GridQuery::parse(&[]), Ok(GridQuery::default()));
        assert_eq!(
            GridQuery::parse(&pairs(&[
                ("robot", "r-1"),
                ("x0", "-1.5"),
                ("y0", "0"),
                ("x1", "2"),
                ("y1", " 3e2")
            ])),
            Ok(GridQuery { robot: Some("r-1".into()), region_m: Some([-1.5, 0.0, 2.0, 300.0]) })
        );
    }

    #[test]
    fn query_errors_name_the_parameter() {
        let error = |query: &[(&str, &str)]| GridQuery::parse(&pairs(query)).unwrap_err();
        let e = error(&[("x0", "1"), ("y0", "0"), ("x1", "1"), ("y1", "1")]);
        assert_eq!((e.parameter.as_str(), e.message.as_str()), ("x1", "x1 (1) must be greater than x0 (1)"));
        let e = error(&[("x0", "0"), ("y0", "0"), ("y1", "1")]);
        assert_eq!(e.parameter, "x1");
        assert_eq!(e.message, "x1 is missing: a region needs all of x0, y0, x1, y1 (or none)");
        assert_eq!(error(&[("y0", "abc")]).parameter, "y0");
        assert_eq!(error(&[("x0", "NaN")]).parameter, "x0");
        assert_eq!(error(&[("x0", "inf")]).parameter, "x0");
        assert_eq!(
            error(&[("x0", "2e6")]).message,
            "x0 must be a coordinate in metres within ±1000000, got \"2e6\""
        );
        assert_eq!(error(&[("robot", "a/b")]).parameter, "robot");
        assert_eq!(
            error(&[("robot", "a"), ("robot", "b")]).message,
            "parameter \"robot\" is given more than once"
        );
        let e = error(&[("zoom", "2")]);
        assert_eq!(
            (e.parameter.as_str(), e.message.as_str()),
            ("zoom", "unknown parameter \"zoom\" (expected robot, x0, y0, x1, y1)")
        );
    }
}
