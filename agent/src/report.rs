//! `--report DIR` of the dataset evaluation: `DIR/metrics.json` (the report as JSON),
//! `DIR/ate.csv` (every ATE sample: time, estimate, reference, error, to find where an error
//! comes from), and `DIR/trajectory.png`, a plot of the estimated against the reference trajectory (ground
//! truth or GPS), dead reckoning, and the estimated against the surveyed landmarks, with a
//! colour key and axes in metres at equal scale. Grid runs also write `DIR/map.png`, the
//! final occupancy grid in grayscale ([`GrayImage`]), `DIR/map_reference.png`, the grid the
//! same scans make at the reference poses, and `DIR/map_overlay.png`, the two grids' obstacles
//! over each other ([`OverlayImage`]).
//!
//! The plot is drawn with `plotters`' bitmap backend, built without any font feature so that
//! it needs no system library (fontconfig/freetype). Text — title, tick labels, key — is drawn
//! with the small built-in 5×7 pixel font below.

use crate::eval_dataset::DatasetEvalReport;
use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

/// What the trajectory plot shows; all coordinates are in the reference frame \[m\].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlotData {
    /// Title line (ASCII).
    pub title: String,
    /// Estimated robot path.
    pub estimate: Vec<[f64; 2]>,
    /// Reference path (ground truth or GPS fixes).
    pub reference: Vec<[f64; 2]>,
    /// Name of the reference in the key.
    pub reference_label: String,
    /// Draw the reference as dots (noisy GPS fixes) rather than a line.
    pub reference_as_points: bool,
    /// Dead-reckoned path over the same controls.
    pub dead_reckoning: Vec<[f64; 2]>,
    /// Estimated landmark positions.
    pub estimated_landmarks: Vec<[f64; 2]>,
    /// Surveyed landmark positions.
    pub true_landmarks: Vec<[f64; 2]>,
    /// Every ATE sample: where the estimate and the reference were at one time.
    pub ate_samples: Vec<AteSample>,
    /// Further robots' paths (fleet evaluations), each in its own colour with its reference.
    pub tracks: Vec<PlotTrack>,
}

/// One robot's estimated path and its reference, in a fleet plot.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PlotTrack {
    /// Name in the key (ASCII).
    pub label: String,
    /// Estimated path \[m\].
    pub estimate: Vec<[f64; 2]>,
    /// Reference path (ground truth) \[m\], drawn thin in the track's colour.
    pub reference: Vec<[f64; 2]>,
}

/// Colours of the fleet tracks, in order (a track past the last reuses them).
const TRACK_COLOURS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
];

/// One sample of the trajectory error, in the reference frame (after the alignment, if any).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AteSample {
    /// Dataset time \[s\].
    pub t_s: f64,
    /// Estimated position \[m\].
    pub estimate_m: [f64; 2],
    /// Reference position (ground truth or GPS) \[m\].
    pub reference_m: [f64; 2],
}

/// Writes `dir/metrics.json`, `dir/ate.csv`, `dir/trajectory.png` and, for grid runs,
/// `dir/map.png`, `dir/map_reference.png` and `dir/map_overlay.png` for `report` (creating
/// `dir`).
pub fn write_report(dir: &Path, report: &DatasetEvalReport) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating report directory {}", dir.display()))?;
    let json = serde_json::to_string_pretty(report)?;
    let metrics = dir.join("metrics.json");
    std::fs::write(&metrics, json + "\n").with_context(|| format!("writing {}", metrics.display()))?;
    let ate = dir.join("ate.csv");
    std::fs::write(&ate, ate_csv(&report.plot.ate_samples))
        .with_context(|| format!("writing {}", ate.display()))?;
    if let Some(image) = &report.map_image {
        image.write_png(&dir.join("map.png"))?;
    }
    if let Some(image) = &report.reference_map_image {
        image.write_png(&dir.join("map_reference.png"))?;
    }
    if let Some(image) = &report.map_overlay_image {
        image.write_png(&dir.join("map_overlay.png"))?;
    }
    plot_trajectory(&dir.join("trajectory.png"), &report.plot)
}

/// Most pixels of a [`GrayImage`] of a grid; larger grids are drawn at an integer fraction of
/// their resolution (the cell at each block's lower-left corner).
pub const MAX_MAP_PIXELS: usize = 4096 * 4096;

/// An 8-bit grayscale image of an occupancy grid: `255·(1 − p)` per cell, so occupied is
/// black, free is white and unknown (p = 0.5) is mid-gray, as in ROS `map_server` images.
/// Row 0 is the top (largest y); column 0 the smallest x.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Width \[px\].
    pub width: u32,
    /// Height \[px\].
    pub height: u32,
    /// Grid cells per pixel along each axis (1 unless the grid exceeds [`MAX_MAP_PIXELS`]).
    pub cells_per_px: u32,
    /// Pixels, row by row from the top.
    pub pixels: Vec<u8>,
}

/// The cell rectangle an image of `grids` covers (the union of their tiles' bounding boxes),
/// the grid cells per pixel that keep it within [`MAX_MAP_PIXELS`], and its size in pixels;
/// `None` if no grid has a tile.
fn image_frame(
    grids: &[&fleetmap_slam::grid::OccupancyGrid],
) -> Option<(fleetmap_slam::grid::CellRect, usize, usize, usize)> {
    use fleetmap_slam::grid::{CellIndex, CellRect, TILE_SIDE};
    let rect = CellRect::bounding(grids.iter().flat_map(|grid| grid.tiles()).flat_map(|(index, _)| {
        let min = index.min_cell();
        [min, CellIndex { x: min.x + TILE_SIDE - 1, y: min.y + TILE_SIDE - 1 }]
    }))?;
    let (w_cells, h_cells) = (rect.width(), rect.height());
    let mut step = 1usize;
    while w_cells.div_ceil(step) * h_cells.div_ceil(step) > MAX_MAP_PIXELS {
        step += 1;
    }
    Some((rect, step, w_cells.div_ceil(step), h_cells.div_ceil(step)))
}

/// The pixel `(column, row)` of `cell` in a frame from [`image_frame`] (`None` for the cells a
/// coarser image skips), row 0 at the top.
fn pixel_of(
    cell: fleetmap_slam::grid::CellIndex,
    rect: &fleetmap_slam::grid::CellRect,
    step: usize,
    height: usize,
) -> Option<(usize, usize)> {
    let (dx, dy) = ((cell.x - rect.min.x) as usize, (cell.y - rect.min.y) as usize);
    (dx % step == 0 && dy % step == 0).then(|| (dx / step, height - 1 - dy / step))
}

/// Writes a `width × height` PNG whose pixel `k` (row by row from the top) is `colour(k)`.
fn write_png_with(
    path: &Path,
    width: u32,
    height: u32,
    colour: impl Fn(usize) -> RGBColor,
) -> anyhow::Result<()> {
    let draw = || -> DrawResult<()> {
        let mut backend = BitMapBackend::new(path, (width, height));
        for k in 0..(width * height) as usize {
            let (x, y) = ((k as u32 % width) as i32, (k as u32 / width) as i32);
            backend.draw_pixel((x, y), colour(k).to_backend_color())?;
        }
        backend.present()?;
        Ok(())
    };
    draw().map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))
}

impl GrayImage {
    /// The image of `grid` over the bounding box of its tiles (a 1 × 1 unknown pixel if it
    /// has none).
    pub fn of_grid(grid: &fleetmap_slam::grid::OccupancyGrid) -> Self {
        use fleetmap_slam::grid::probability_from_log_odds;
        let Some((rect, step, width, height)) = image_frame(&[grid]) else {
            return Self { width: 1, height: 1, cells_per_px: 1, pixels: vec![127] };
        };
        let mut pixels = vec![127u8; width * height];
        for (index, tile) in grid.tiles() {
            for (k, &l) in tile.log_odds().iter().enumerate() {
                if let Some((col, row)) = pixel_of(index.cell_at(k), &rect, step, height) {
                    let p = probability_from_log_odds(l);
                    pixels[row * width + col] = (255.0 * (1.0 - p)).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        Self { width: width as u32, height: height as u32, cells_per_px: step as u32, pixels }
    }

    /// Writes the image as a PNG (gray drawn as RGB by `plotters`' bitmap backend).
    pub fn write_png(&self, path: &Path) -> anyhow::Result<()> {
        write_png_with(path, self.width, self.height, |k| {
            let v = self.pixels[k];
            RGBColor(v, v, v)
        })
    }
}

/// What an [`OverlayImage`] pixel shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OverlayPixel {
    /// Occupied in both maps.
    Both,
    /// Occupied in the estimate only.
    EstimateOnly,
    /// Occupied in the reference only.
    ReferenceOnly,
    /// Observed free in the estimate, occupied in neither.
    Free,
    /// Unobserved in the estimate, occupied in neither.
    Unknown,
}

impl OverlayPixel {
    /// Black, red, blue, white and light gray.
    fn colour(self) -> RGBColor {
        match self {
            Self::Both => RGBColor(0, 0, 0),
            Self::EstimateOnly => RGBColor(214, 39, 40),
            Self::ReferenceOnly => RGBColor(31, 119, 180),
            Self::Free => RGBColor(255, 255, 255),
            Self::Unknown => RGBColor(200, 200, 200),
        }
    }
}

/// Two occupancy grids in the same frame drawn over each other: the obstacles
/// (p ≥ [`OCCUPIED_PROBABILITY`](fleetmap_slam::grid::OCCUPIED_PROBABILITY)) of both in black,
/// of the estimate alone in red, of the reference alone in blue. A doubled wall shows as a
/// red line beside a black or blue one; a bent one as red and blue lines that part.
#[derive(Debug, Clone, PartialEq)]
pub struct OverlayImage {
    /// Width \[px\].
    pub width: u32,
    /// Height \[px\].
    pub height: u32,
    /// Grid cells per pixel along each axis (1 unless the union exceeds [`MAX_MAP_PIXELS`]).
    pub cells_per_px: u32,
    /// Pixels, row by row from the top (largest y); column 0 the smallest x.
    pub pixels: Vec<OverlayPixel>,
}

impl OverlayImage {
    /// The overlay of `estimate` on `reference` over the union of their tiles (a 1 × 1
    /// unknown pixel if neither has any).
    pub fn of_grids(
        estimate: &fleetmap_slam::grid::OccupancyGrid,
        reference: &fleetmap_slam::grid::OccupancyGrid,
    ) -> Self {
        use fleetmap_slam::grid::{OCCUPIED_PROBABILITY, log_odds_from_probability};
        let Some((rect, step, width, height)) = image_frame(&[estimate, reference]) else {
            return Self { width: 1, height: 1, cells_per_px: 1, pixels: vec![OverlayPixel::Unknown] };
        };
        let occupied = log_odds_from_probability(OCCUPIED_PROBABILITY as f32);
        // Bit 0: the estimate's obstacle, bit 1: the reference's, bit 2: observed free in the
        // estimate.
        let mut flags = vec![0u8; width * height];
        for (grid, occupied_bit, free_bit) in [(estimate, 1u8, 4u8), (reference, 2, 0)] {
            for (index, tile) in grid.tiles() {
                for (k, &l) in tile.log_odds().iter().enumerate() {
                    if let Some((col, row)) = pixel_of(index.cell_at(k), &rect, step, height) {
                        flags[row * width + col] |= if l >= occupied {
                            occupied_bit
                        } else if l < 0.0 {
                            free_bit
                        } else {
                            0
                        };
                    }
                }
            }
        }
        let pixels = flags
            .iter()
            .map(|&f| match (f & 1 != 0, f & 2 != 0) {
                (true, true) => OverlayPixel::Both,
                (true, false) => OverlayPixel::EstimateOnly,
                (false, true) => OverlayPixel::ReferenceOnly,
                (false, false) if f & 4 != 0 => OverlayPixel::Free,
                (false, false) => OverlayPixel::Unknown,
            })
            .collect();
        Self { width: width as u32, height: height as u32, cells_per_px: step as u32, pixels }
    }

    /// Writes the image as a PNG.
    pub fn write_png(&self, path: &Path) -> anyhow::Result<()> {
        write_png_with(path, self.width, self.height, |k| self.pixels[k].colour())
    }
}

/// The ATE samples as CSV with a header line.
pub fn ate_csv(samples: &[AteSample]) -> String {
    let mut csv = String::from("t_s,estimate_x_m,estimate_y_m,reference_x_m,reference_y_m,error_m\n");
    for s in samples {
        let error_m = (s.estimate_m[0] - s.reference_m[0]).hypot(s.estimate_m[1] - s.reference_m[1]);
        let [ex, ey] = s.estimate_m;
        let [rx, ry] = s.reference_m;
        csv.push_str(&format!("{:.3},{ex:.4},{ey:.4},{rx:.4},{ry:.4},{error_m:.4}\n", s.t_s));
    }
    csv
}

/// Image size [px].
const WIDTH_PX: u32 = 1400;
const HEIGHT_PX: u32 = 1000;
/// Space around the plotting area [px]: left for y tick labels, right for the key.
const MARGIN_LEFT_PX: i32 = 90;
const MARGIN_RIGHT_PX: i32 = 300;
const MARGIN_TOP_PX: i32 = 60;
const MARGIN_BOTTOM_PX: i32 = 70;
/// Most points per drawn line (longer series are thinned evenly; 60 Hz odometry over 15 min
/// would otherwise be ~60,000 segments per line).
const MAX_LINE_POINTS: usize = 20_000;

const ESTIMATE: RGBColor = RGBColor(31, 119, 180);
const REFERENCE: RGBColor = RGBColor(40, 40, 40);
const DEAD_RECKONING: RGBColor = RGBColor(255, 160, 60);
const ESTIMATED_LANDMARK: RGBColor = RGBColor(214, 39, 40);
const TRUE_LANDMARK: RGBColor = RGBColor(44, 160, 44);
const GRID: RGBColor = RGBColor(225, 225, 225);
const TEXT: RGBColor = RGBColor(0, 0, 0);

/// Draws `plot` into a PNG at `path`.
pub fn plot_trajectory(path: &Path, plot: &PlotData) -> anyhow::Result<()> {
    draw(path, plot).map_err(|e| anyhow::anyhow!("drawing {}: {e}", path.display()))
}

type DrawResult<T> = Result<T, Box<dyn std::error::Error>>;

fn draw(path: &Path, plot: &PlotData) -> DrawResult<()> {
    let root = BitMapBackend::new(path, (WIDTH_PX, HEIGHT_PX)).into_drawing_area();
    root.fill(&WHITE)?;
    draw_text(&root, &plot.title, WIDTH_PX as i32 / 2, 20, 2, &TEXT, Anchor::Centre)?;

    // Equal scale on both axes: 1 m is the same number of pixels in x and y.
    let area_w = WIDTH_PX as i32 - MARGIN_LEFT_PX - MARGIN_RIGHT_PX;
    let area_h = HEIGHT_PX as i32 - MARGIN_TOP_PX - MARGIN_BOTTOM_PX;
    let all = plot
        .estimate
        .iter()
        .chain(&plot.reference)
        .chain(&plot.dead_reckoning)
        .chain(&plot.estimated_landmarks)
        .chain(&plot.true_landmarks)
        .chain(plot.tracks.iter().flat_map(|t| t.estimate.iter().chain(&t.reference)))
        .filter(|p| p[0].is_finite() && p[1].is_finite());
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in all {
        (x0, x1, y0, y1) = (x0.min(p[0]), x1.max(p[0]), y0.min(p[1]), y1.max(p[1]));
    }
    if !(x0.is_finite() && y0.is_finite()) {
        (x0, x1, y0, y1) = (-1.0, 1.0, -1.0, 1.0);
    }
    let pad = 0.05 * (x1 - x0).max(y1 - y0).max(1.0);
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    let m_per_px = ((x1 - x0) / f64::from(area_w)).max((y1 - y0) / f64::from(area_h));
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let (half_w, half_h) = (0.5 * m_per_px * f64::from(area_w), 0.5 * m_per_px * f64::from(area_h));
    let (xr, yr) = ((cx - half_w)..(cx + half_w), (cy - half_h)..(cy + half_h));

    let mut chart = ChartBuilder::on(&root)
        .margin_left(MARGIN_LEFT_PX as u32)
        .margin_right(MARGIN_RIGHT_PX as u32)
        .margin_top(MARGIN_TOP_PX as u32)
        .margin_bottom(MARGIN_BOTTOM_PX as u32)
        .build_cartesian_2d(xr.clone(), yr.clone())?;

    // Grid and tick labels at one "nice" step for both axes.
    let step = nice_step((xr.end - xr.start).max(yr.end - yr.start) / 10.0);
    let decimals = if step >= 1.0 { 0 } else { (-step.log10().floor()) as usize };
    let ticks = |range: &std::ops::Range<f64>| {
        let first = (range.start / step).ceil() as i64;
        let last = (range.end / step).floor() as i64;
        (first..=last).map(|k| k as f64 * step).collect::<Vec<_>>()
    };
    let (x_ticks, y_ticks) = (ticks(&xr), ticks(&yr));
    // Pixel positions first: `chart` is borrowed mutably by every `draw_series`.
    let (left, bottom) = chart.backend_coord(&(xr.start, yr.start));
    let (right, top) = chart.backend_coord(&(xr.end, yr.end));
    let x_px: Vec<i32> = x_ticks.iter().map(|&x| chart.backend_coord(&(x, yr.start)).0).collect();
    let y_px: Vec<i32> = y_ticks.iter().map(|&y| chart.backend_coord(&(xr.start, y)).1).collect();
    for &x in &x_ticks {
        chart.draw_series(LineSeries::new([(x, yr.start), (x, yr.end)], &GRID))?;
    }
    for &y in &y_ticks {
        chart.draw_series(LineSeries::new([(xr.start, y), (xr.end, y)], &GRID))?;
    }
    root.draw(&Rectangle::new([(left, top), (right, bottom)], TEXT.stroke_width(1)))?;
    for (&x, &px) in x_ticks.iter().zip(&x_px) {
        root.draw(&PathElement::new([(px, bottom), (px, bottom + 6)], TEXT))?;
        draw_text(&root, &format_tick(x, decimals), px, bottom + 12, 2, &TEXT, Anchor::Centre)?;
    }
    for (&y, &py) in y_ticks.iter().zip(&y_px) {
        root.draw(&PathElement::new([(left - 6, py), (left, py)], TEXT))?;
        draw_text(&root, &format_tick(y, decimals), left - 10, py - 7, 2, &TEXT, Anchor::Right)?;
    }
    draw_text(&root, "x [m]", (left + right) / 2, bottom + 42, 2, &TEXT, Anchor::Centre)?;
    draw_text(&root, "y [m]", left, top - 26, 2, &TEXT, Anchor::Centre)?;

    // Data, back to front.
    let line = |points: &[[f64; 2]]| {
        let stride = points.len().div_ceil(MAX_LINE_POINTS).max(1);
        points.iter().step_by(stride).chain(points.last()).map(|p| (p[0], p[1])).collect::<Vec<_>>()
    };
    if !plot.dead_reckoning.is_empty() {
        chart.draw_series(LineSeries::new(line(&plot.dead_reckoning), DEAD_RECKONING.stroke_width(2)))?;
    }
    if plot.reference_as_points {
        chart.draw_series(plot.reference.iter().map(|p| Circle::new((p[0], p[1]), 1, REFERENCE.filled())))?;
    } else if !plot.reference.is_empty() {
        chart.draw_series(LineSeries::new(line(&plot.reference), REFERENCE.stroke_width(2)))?;
    }
    if !plot.estimate.is_empty() {
        chart.draw_series(LineSeries::new(line(&plot.estimate), ESTIMATE.stroke_width(2)))?;
    }
    for (track, colour) in plot.tracks.iter().zip(TRACK_COLOURS.iter().cycle()) {
        if !track.reference.is_empty() {
            chart.draw_series(LineSeries::new(line(&track.reference), colour.mix(0.35).stroke_width(1)))?;
        }
        if !track.estimate.is_empty() {
            chart.draw_series(LineSeries::new(line(&track.estimate), colour.stroke_width(2)))?;
        }
    }
    chart.draw_series(
        plot.true_landmarks.iter().map(|p| Circle::new((p[0], p[1]), 7, TRUE_LANDMARK.stroke_width(3))),
    )?;
    chart.draw_series(
        plot.estimated_landmarks
            .iter()
            .map(|p| Cross::new((p[0], p[1]), 5, ESTIMATED_LANDMARK.stroke_width(3))),
    )?;
    if let Some(start) = plot.estimate.first() {
        chart.draw_series([TriangleMarker::new((start[0], start[1]), 8, ESTIMATE.filled())])?;
    }

    // Colour key, right of the plot.
    let mut entries: Vec<(&str, Swatch)> = Vec::new();
    if !plot.estimate.is_empty() {
        entries.push(("estimate", Swatch::Line(ESTIMATE)));
    }
    if !plot.reference.is_empty() {
        let swatch = if plot.reference_as_points { Swatch::Dots(REFERENCE) } else { Swatch::Line(REFERENCE) };
        entries.push((&plot.reference_label, swatch));
    }
    if !plot.dead_reckoning.is_empty() {
        entries.push(("dead reckoning", Swatch::Line(DEAD_RECKONING)));
    }
    for (track, colour) in plot.tracks.iter().zip(TRACK_COLOURS.iter().cycle()) {
        entries.push((&track.label, Swatch::Line(*colour)));
    }
    if !plot.estimated_landmarks.is_empty() {
        entries.push(("landmark, estimated", Swatch::Cross(ESTIMATED_LANDMARK)));
    }
    if !plot.true_landmarks.is_empty() {
        entries.push(("landmark, surveyed", Swatch::Ring(TRUE_LANDMARK)));
    }
    if !plot.estimate.is_empty() {
        entries.push(("start", Swatch::Triangle(ESTIMATE)));
    }
    let key_x = right + 24;
    let mut key_y = top + 10;
    for (label, swatch) in entries {
        let (x, y) = (key_x + 16, key_y + 7);
        match swatch {
            Swatch::Line(color) => {
                root.draw(&PathElement::new([(x - 14, y), (x + 14, y)], color.stroke_width(3)))?
            }
            Swatch::Dots(color) => {
                for dx in [-11, -4, 3, 10] {
                    root.draw(&Circle::new((x + dx, y), 2, color.filled()))?;
                }
            }
            Swatch::Cross(color) => root.draw(&Cross::new((x, y), 5, color.stroke_width(3)))?,
            Swatch::Ring(color) => root.draw(&Circle::new((x, y), 7, color.stroke_width(3)))?,
            Swatch::Triangle(color) => root.draw(&TriangleMarker::new((x, y), 8, color.filled()))?,
        }
        draw_text(&root, label, key_x + 40, key_y, 2, &TEXT, Anchor::Left)?;
        key_y += 34;
    }
    draw_text(
        &root,
        &format!("grid: {} m", format_tick(step, decimals)),
        key_x,
        key_y + 10,
        2,
        &TEXT,
        Anchor::Left,
    )?;

    root.present()?;
    Ok(())
}

/// How an entry of the colour key is drawn.
#[derive(Debug, Clone, Copy)]
enum Swatch {
    Line(RGBColor),
    Dots(RGBColor),
    Cross(RGBColor),
    Ring(RGBColor),
    Triangle(RGBColor),
}

/// The smallest 1, 2 or 5 × 10ᵏ that is at least `raw`.
fn nice_step(raw: f64) -> f64 {
    if !(raw.is_finite() && raw > 0.0) {
        return 1.0;
    }
    let magnitude = 10f64.powf(raw.log10().floor());
    [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * magnitude).find(|&s| s >= raw).unwrap_or(10.0 * magnitude)
}

fn format_tick(value: f64, decimals: usize) -> String {
    let text = format!("{value:.decimals$}");
    // "-0" reads oddly on an axis.
    if text.trim_start_matches('-').chars().all(|c| c == '0' || c == '.') {
        text.trim_start_matches('-').to_string()
    } else {
        text
    }
}

/// Where a text's reference point is, horizontally (vertically it is always the top).
#[derive(Debug, Clone, Copy)]
enum Anchor {
    Left,
    Centre,
    Right,
}

/// Glyph cell of the built-in font, before scaling [px]: 5 columns + 1 spacing, 7 rows
/// above the baseline + 2 for descenders.
const GLYPH_ADVANCE_PX: i32 = 6;

/// Draws `text` with the built-in pixel font, each font pixel `scale`×`scale` screen pixels,
/// top edge at `y`.
fn draw_text(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    text: &str,
    x: i32,
    y: i32,
    scale: i32,
    color: &RGBColor,
    anchor: Anchor,
) -> DrawResult<()> {
    let width = text.chars().count() as i32 * GLYPH_ADVANCE_PX * scale;
    let mut pen_x = match anchor {
        Anchor::Left => x,
        Anchor::Centre => x - width / 2,
        Anchor::Right => x - width,
    };
    for c in text.chars() {
        for (row, bits) in glyph(c).split('|').enumerate() {
            for (col, bit) in bits.bytes().enumerate() {
                if bit == b'#' {
                    let px = pen_x + col as i32 * scale;
                    let py = y + row as i32 * scale;
                    area.draw(&Rectangle::new([(px, py), (px + scale - 1, py + scale - 1)], color.filled()))?;
                }
            }
        }
        pen_x += GLYPH_ADVANCE_PX * scale;
    }
    Ok(())
}

/// The built-in 5×7 font (rows top to bottom, `#` = ink; lowercase descenders use two more
/// rows). Drawn for this module; covers printable ASCII, anything else shows as `?`.
fn glyph(c: char) -> &'static str {
    match c {
        ' ' => "",
        '!' => "..#..|..#..|..#..|..#..|..#..|.....|..#..",
        '"' => ".#.#.|.#.#.|.#.#.",
        '#' => ".#.#.|.#.#.|#####|.#.#.|#####|.#.#.|.#.#.",
        '$' => "..#..|.####|#.#..|.###.|..#.#|####.|..#..",
        '%' => "##...|##..#|...#.|..#..|.#...|#..##|...##",
        '&' => ".##..|#..#.|#.#..|.#...|#.#.#|#..#.|.##.#",
        '\'' => "..#..|..#..|.#...",
        '(' => "...#.|..#..|.#...|.#...|.#...|..#..|...#.",
        ')' => ".#...|..#..|...#.|...#.|...#.|..#..|.#...",
        '*' => ".....|..#..|#.#.#|.###.|#.#.#|..#..",
        '+' => ".....|..#..|..#..|#####|..#..|..#..",
        ',' => ".....|.....|.....|.....|.....|.##..|.##..|..#..|.#...",
        '-' => ".....|.....|.....|.###.",
        '.' => ".....|.....|.....|.....|.....|.##..|.##..",
        '/' => ".....|....#|...#.|..#..|.#...|#....",
        '0' => ".###.|#...#|#..##|#.#.#|##..#|#...#|.###.",
        '1' => "..#..|.##..|..#..|..#..|..#..|..#..|.###.",
        '2' => ".###.|#...#|....#|...#.|..#..|.#...|#####",
        '3' => "#####|...#.|..#..|...#.|....#|#...#|.###.",
        '4' => "...#.|..##.|.#.#.|#..#.|#####|...#.|...#.",
        '5' => "#####|#....|####.|....#|....#|#...#|.###.",
        '6' => "..##.|.#...|#....|####.|#...#|#...#|.###.",
        '7' => "#####|....#|...#.|..#..|.#...|.#...|.#...",
        '8' => ".###.|#...#|#...#|.###.|#...#|#...#|.###.",
        '9' => ".###.|#...#|#...#|.####|....#|...#.|.##..",
        ':' => ".....|.##..|.##..|.....|.##..|.##..",
        ';' => ".....|.##..|.##..|.....|.##..|.##..|..#..|.#...",
        '<' => "...#.|..#..|.#...|#....|.#...|..#..|...#.",
        '=' => ".....|.....|#####|.....|#####",
        '>' => ".#...|..#..|...#.|....#|...#.|..#..|.#...",
        '?' => ".###.|#...#|....#|...#.|..#..|.....|..#..",
        '@' => ".###.|#...#|....#|.##.#|#.#.#|#.#.#|.###.",
        'A' => ".###.|#...#|#...#|#####|#...#|#...#|#...#",
        'B' => "####.|#...#|#...#|####.|#...#|#...#|####.",
        'C' => ".###.|#...#|#....|#....|#....|#...#|.###.",
        'D' => "###..|#..#.|#...#|#...#|#...#|#..#.|###..",
        'E' => "#####|#....|#....|####.|#....|#....|#####",
        'F' => "#####|#....|#....|####.|#....|#....|#....",
        'G' => ".###.|#...#|#....|#.###|#...#|#...#|.####",
        'H' => "#...#|#...#|#...#|#####|#...#|#...#|#...#",
        'I' => ".###.|..#..|..#..|..#..|..#..|..#..|.###.",
        'J' => "..###|...#.|...#.|...#.|...#.|#..#.|.##..",
        'K' => "#...#|#..#.|#.#..|##...|#.#..|#..#.|#...#",
        'L' => "#....|#....|#....|#....|#....|#....|#####",
        'M' => "#...#|##.##|#.#.#|#.#.#|#...#|#...#|#...#",
        'N' => "#...#|#...#|##..#|#.#.#|#..##|#...#|#...#",
        'O' => ".###.|#...#|#...#|#...#|#...#|#...#|.###.",
        'P' => "####.|#...#|#...#|####.|#....|#....|#....",
        'Q' => ".###.|#...#|#...#|#...#|#.#.#|#..#.|.##.#",
        'R' => "####.|#...#|#...#|####.|#.#..|#..#.|#...#",
        'S' => ".####|#....|#....|.###.|....#|....#|####.",
        'T' => "#####|..#..|..#..|..#..|..#..|..#..|..#..",
        'U' => "#...#|#...#|#...#|#...#|#...#|#...#|.###.",
        'V' => "#...#|#...#|#...#|#...#|#...#|.#.#.|..#..",
        'W' => "#...#|#...#|#...#|#.#.#|#.#.#|#.#.#|.#.#.",
        'X' => "#...#|#...#|.#.#.|..#..|.#.#.|#...#|#...#",
        'Y' => "#...#|#...#|.#.#.|..#..|..#..|..#..|..#..",
        'Z' => "#####|....#|...#.|..#..|.#...|#....|#####",
        '[' => ".###.|.#...|.#...|.#...|.#...|.#...|.###.",
        '\\' => ".....|#....|.#...|..#..|...#.|....#",
        ']' => ".###.|...#.|...#.|...#.|...#.|...#.|.###.",
        '^' => "..#..|.#.#.|#...#",
        '_' => ".....|.....|.....|.....|.....|.....|#####",
        '`' => ".#...|..#..",
        'a' => ".....|.....|.###.|....#|.####|#...#|.####",
        'b' => "#....|#....|####.|#...#|#...#|#...#|####.",
        'c' => ".....|.....|.###.|#....|#....|#...#|.###.",
        'd' => "....#|....#|.####|#...#|#...#|#...#|.####",
        'e' => ".....|.....|.###.|#...#|#####|#....|.###.",
        'f' => "..##.|.#..#|.#...|###..|.#...|.#...|.#...",
        'g' => ".....|.....|.####|#...#|#...#|#...#|.####|....#|.###.",
        'h' => "#....|#....|#.##.|##..#|#...#|#...#|#...#",
        'i' => "..#..|.....|.##..|..#..|..#..|..#..|.###.",
        'j' => "...#.|.....|..##.|...#.|...#.|...#.|...#.|#..#.|.##..",
        'k' => "#....|#....|#..#.|#.#..|##...|#.#..|#..#.",
        'l' => ".##..|..#..|..#..|..#..|..#..|..#..|.###.",
        'm' => ".....|.....|##.#.|#.#.#|#.#.#|#.#.#|#.#.#",
        'n' => ".....|.....|#.##.|##..#|#...#|#...#|#...#",
        'o' => ".....|.....|.###.|#...#|#...#|#...#|.###.",
        'p' => ".....|.....|####.|#...#|#...#|#...#|####.|#....|#....",
        'q' => ".....|.....|.####|#...#|#...#|#...#|.####|....#|....#",
        'r' => ".....|.....|#.##.|##..#|#....|#....|#....",
        's' => ".....|.....|.####|#....|.###.|....#|####.",
        't' => ".#...|.#...|###..|.#...|.#...|.#..#|..##.",
        'u' => ".....|.....|#...#|#...#|#...#|#..##|.##.#",
        'v' => ".....|.....|#...#|#...#|#...#|.#.#.|..#..",
        'w' => ".....|.....|#...#|#...#|#.#.#|#.#.#|.#.#.",
        'x' => ".....|.....|#...#|.#.#.|..#..|.#.#.|#...#",
        'y' => ".....|.....|#...#|#...#|#...#|#...#|.####|....#|.###.",
        'z' => ".....|.....|#####|...#.|..#..|.#...|#####",
        '{' => "...#.|..#..|..#..|.#...|..#..|..#..|...#.",
        '|' => "..#..|..#..|..#..|..#..|..#..|..#..|..#..",
        '}' => ".#...|..#..|..#..|...#.|..#..|..#..|.#...",
        '~' => ".....|.....|.#...|#.#.#|...#.",
        _ => ".###.|#...#|....#|...#.|..#..|.....|..#..",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_steps() {
        assert_eq!(nice_step(0.7), 1.0);
        assert_eq!(nice_step(1.2), 2.0);
        assert_eq!(nice_step(3.0), 5.0);
        assert_eq!(nice_step(42.0), 50.0);
        assert!((nice_step(0.013) - 0.02).abs() < 1e-12);
        assert_eq!(format_tick(-0.0, 0), "0");
        assert_eq!(format_tick(-2.5, 1), "-2.5");
    }

    #[test]
    fn the_overlay_tells_whose_obstacle_each_pixel_is() {
        use fleetmap_slam::grid::{CellIndex, GridConfig, OccupancyGrid};
        let grid = |updates: &[((i32, i32), f32)]| {
            let mut g = OccupancyGrid::new(GridConfig::default()).unwrap();
            let cells: Vec<_> = updates.iter().map(|&((x, y), l)| (CellIndex::new(x, y), l)).collect();
            g.add_log_odds(&cells).unwrap();
            g
        };
        // (0, 0) an obstacle in both, (1, 0) in the estimate only, (2, 0) in the reference only,
        // (3, 0) free in the estimate, (4, 0) faint in the estimate (p < 0.65); the reference
        // reaches into a second tile column at x = 32.
        let estimate = grid(&[((0, 0), 3.0), ((1, 0), 3.0), ((3, 0), -1.0), ((4, 0), 0.3)]);
        let reference = grid(&[((0, 0), 3.0), ((2, 0), 3.0), ((32, 0), -1.0)]);
        let overlay = OverlayImage::of_grids(&estimate, &reference);
        assert_eq!((overlay.width, overlay.height, overlay.cells_per_px), (64, 32, 1));
        // Row 31 is the tile's lowest row, y = 0.
        let at = |x: usize| overlay.pixels[31 * 64 + x];
        assert_eq!(at(0), OverlayPixel::Both);
        assert_eq!(at(1), OverlayPixel::EstimateOnly);
        assert_eq!(at(2), OverlayPixel::ReferenceOnly);
        assert_eq!(at(3), OverlayPixel::Free);
        assert_eq!(at(4), OverlayPixel::Unknown);
        // Free in the reference alone is not the estimate's free space.
        assert_eq!(at(32), OverlayPixel::Unknown);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("overlay.png");
        overlay.write_png(&path).unwrap();
        assert_eq!(&std::fs::read(&path).unwrap()[..8], b"\x89PNG\r\n\x1a\n");

        let empty = OccupancyGrid::new(GridConfig::default()).unwrap();
        assert_eq!(OverlayImage::of_grids(&empty, &empty).pixels, vec![OverlayPixel::Unknown]);
    }

    #[test]
    fn every_glyph_fits_its_cell() {
        for c in (32u8..127).map(char::from) {
            let rows: Vec<&str> = glyph(c).split('|').filter(|r| !r.is_empty()).collect();
            assert!(rows.len() <= 9, "{c:?}");
            assert!(rows.iter().all(|r| r.len() == 5 && r.bytes().all(|b| b == b'#' || b == b'.')), "{c:?}");
        }
    }
}
