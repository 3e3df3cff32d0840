//! Ground-truth worlds: point landmarks with ids, wall segments, and seeded generators.
//!
//! A world is either listed explicitly in the scenario (`[world] landmarks = [...]`) or
//! generated from a seed by one of the [`WorldGenerator`]s inside `world.area`. Generated
//! landmarks keep at least `world.min_separation_m` between each other (rejection sampling
//! with [`MAX_PLACEMENT_TRIES`] tries per landmark; an error when that is not enough).
//! Generated ids are `0, 1, 2, ...` in generation order.

use crate::error::{ScenarioError, check_non_negative, check_point, check_positive, invalid};
use crate::rng::{normal, uniform};
use fleetmap_slam::LandmarkId;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Default minimum distance between generated landmarks [m].
pub const DEFAULT_MIN_SEPARATION_M: f64 = 1.0;
/// Rejection-sampling tries per generated landmark before giving up.
pub const MAX_PLACEMENT_TRIES: usize = 1000;
/// Largest number of landmarks a world may hold.
pub const MAX_LANDMARKS: usize = 1_000_000;
/// Default distance of corridor landmarks from their wall, inside the corridor [m].
pub const DEFAULT_CORRIDOR_INSET_M: f64 = 0.3;

/// A point landmark with its true position in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Landmark {
    /// External id (reported with observations in known-ID mode).
    pub id: LandmarkId,
    /// World x [m].
    pub x_m: f64,
    /// World y [m].
    pub y_m: f64,
}

impl Landmark {
    /// The position as `[x, y]` [m].
    pub fn position_m(&self) -> [f64; 2] {
        [self.x_m, self.y_m]
    }
}

/// A wall segment from `a` to `b` in the world frame [m] (for a future lidar; the landmark
/// sensor uses walls only to occlude landmarks behind them).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wall {
    /// One end `[x, y]` [m].
    pub a: [f64; 2],
    /// The other end `[x, y]` [m].
    pub b: [f64; 2],
}

impl Wall {
    /// Segment length [m].
    pub fn length_m(&self) -> f64 {
        (self.b[0] - self.a[0]).hypot(self.b[1] - self.a[1])
    }
}

/// An axis-aligned rectangle in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rect {
    /// Lower-left corner `[x, y]` [m].
    pub min_m: [f64; 2],
    /// Upper-right corner `[x, y]` [m].
    pub max_m: [f64; 2],
}

impl Rect {
    /// Creates a rectangle from its lower-left and upper-right corners.
    pub fn new(min_m: [f64; 2], max_m: [f64; 2]) -> Self {
        Self { min_m, max_m }
    }

    /// Extent along x [m].
    pub fn width_m(&self) -> f64 {
        self.max_m[0] - self.min_m[0]
    }

    /// Extent along y [m].
    pub fn height_m(&self) -> f64 {
        self.max_m[1] - self.min_m[1]
    }

    /// True when `point_m` lies inside or on the border.
    pub fn contains(&self, point_m: [f64; 2]) -> bool {
        (self.min_m[0]..=self.max_m[0]).contains(&point_m[0])
            && (self.min_m[1]..=self.max_m[1]).contains(&point_m[1])
    }

    /// The rectangle shrunk by `margin_m` on every side (grown when negative), or `None` when
    /// nothing with a positive width and height is left.
    pub fn inset(&self, margin_m: f64) -> Option<Rect> {
        let r = Rect::new(
            [self.min_m[0] + margin_m, self.min_m[1] + margin_m],
            [self.max_m[0] - margin_m, self.max_m[1] - margin_m],
        );
        (r.width_m() > 0.0 && r.height_m() > 0.0).then_some(r)
    }

    /// The corners counter-clockwise from the lower-left one.
    pub fn corners_ccw(&self) -> [[f64; 2]; 4] {
        let ([x0, y0], [x1, y1]) = (self.min_m, self.max_m);
        [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
    }

    /// The four sides as walls, counter-clockwise.
    pub fn walls(&self) -> [Wall; 4] {
        let c = self.corners_ccw();
        std::array::from_fn(|i| Wall { a: c[i], b: c[(i + 1) % 4] })
    }

    /// The smallest rectangle holding all `points_m`, or `None` for no points.
    pub fn bounding(points_m: impl IntoIterator<Item = [f64; 2]>) -> Option<Rect> {
        points_m.into_iter().fold(None, |acc: Option<Rect>, p| {
            Some(match acc {
                None => Rect::new(p, p),
                Some(r) => Rect::new(
                    [r.min_m[0].min(p[0]), r.min_m[1].min(p[1])],
                    [r.max_m[0].max(p[0]), r.max_m[1].max(p[1])],
                ),
            })
        })
    }

    fn validate(&self, field: &str) -> Result<(), ScenarioError> {
        check_point(&format!("{field}.min_m"), self.min_m)?;
        check_point(&format!("{field}.max_m"), self.max_m)?;
        if self.width_m() <= 0.0 || self.height_m() <= 0.0 {
            return Err(invalid(
                field,
                format!("max_m {:?} must exceed min_m {:?} on both axes", self.max_m, self.min_m),
            ));
        }
        Ok(())
    }
}

/// How to generate landmarks inside `world.area` (TOML: `generator = { kind = "...", ... }`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum WorldGenerator {
    /// `count` landmarks uniformly distributed in the area.
    Uniform {
        /// Number of landmarks.
        count: usize,
    },
    /// `count` landmarks split round-robin over `clusters` centers drawn uniformly in the
    /// area; each landmark is its center plus isotropic gaussian noise of `spread_m`
    /// (re-drawn when it falls outside the area).
    Clustered {
        /// Number of landmarks.
        count: usize,
        /// Number of cluster centers.
        clusters: usize,
        /// Standard deviation of a landmark around its center, per axis [m].
        spread_m: f64,
    },
    /// A rectangular loop corridor: the outer wall is the area border, the inner wall the area
    /// shrunk by `width_m`. Landmarks line both walls every `spacing_m` (at least), `inset_m`
    /// inside the corridor, shifted along their wall by up to `±jitter_m`. Adds 8 walls.
    Corridor {
        /// Corridor width, outer wall to inner wall [m].
        width_m: f64,
        /// Nominal landmark spacing along each wall [m].
        spacing_m: f64,
        /// Largest shift of a landmark along its wall [m].
        #[serde(default)]
        jitter_m: f64,
        /// Distance of the landmarks from their wall, inside the corridor [m].
        #[serde(default = "default_corridor_inset_m")]
        inset_m: f64,
    },
    /// A regular grid with `spacing_m`, centered in the area, each point shifted by a uniform
    /// offset of up to `±jitter_m` per axis.
    Grid {
        /// Distance between neighbouring grid points [m].
        spacing_m: f64,
        /// Largest shift per axis [m].
        #[serde(default)]
        jitter_m: f64,
    },
}

fn default_corridor_inset_m() -> f64 {
    DEFAULT_CORRIDOR_INSET_M
}

fn default_min_separation_m() -> f64 {
    DEFAULT_MIN_SEPARATION_M
}

impl WorldGenerator {
    /// The generator's kind as written in TOML.
    pub fn kind(&self) -> &'static str {
        match self {
            WorldGenerator::Uniform { .. } => "uniform",
            WorldGenerator::Clustered { .. } => "clustered",
            WorldGenerator::Corridor { .. } => "corridor",
            WorldGenerator::Grid { .. } => "grid",
        }
    }
}

/// The `[world]` table of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldSpec {
    /// The world rectangle: required with a generator; otherwise defaults to the bounding box
    /// of the landmarks and walls. Generated robot paths are laid out inside it.
    #[serde(default)]
    pub area: Option<Rect>,
    /// Seed for world generation. Default: derived from the simulation seed, so a new seed
    /// gives a new world; set it to keep one world while varying the noise.
    #[serde(default)]
    pub seed: Option<u64>,
    /// Minimum distance between generated landmarks [m] (explicit lists are taken as given).
    #[serde(default = "default_min_separation_m")]
    pub min_separation_m: f64,
    /// Explicit landmarks (exclusive with `generator`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub landmarks: Vec<Landmark>,
    /// Landmark generator (exclusive with `landmarks`).
    #[serde(default)]
    pub generator: Option<WorldGenerator>,
    /// Explicit walls, added to the generator's walls.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub walls: Vec<Wall>,
}

impl WorldSpec {
    /// Checks the table without generating anything.
    pub fn validate(&self) -> Result<(), ScenarioError> {
        if let Some(area) = &self.area {
            area.validate("world.area")?;
        }
        check_non_negative("world.min_separation_m", self.min_separation_m)?;
        for (i, wall) in self.walls.iter().enumerate() {
            check_point(&format!("world.walls[{i}].a"), wall.a)?;
            check_point(&format!("world.walls[{i}].b"), wall.b)?;
            if wall.length_m() == 0.0 {
                return Err(invalid(format!("world.walls[{i}]"), "wall has zero length (a == b)"));
            }
        }
        match (&self.generator, self.landmarks.is_empty()) {
            (Some(_), false) => Err(invalid("world", "give either `landmarks` or `generator`, not both")),
            (None, true) => {
                Err(invalid("world.landmarks", "the world has no landmarks: list some or give a `generator`"))
            }
            (None, false) => validate_landmarks(&self.landmarks),
            (Some(generator), true) => {
                let area = self.area.ok_or_else(|| invalid("world.area", "a generator needs an `area`"))?;
                validate_generator(generator, &area)
            }
        }
    }
}

fn validate_landmarks(landmarks: &[Landmark]) -> Result<(), ScenarioError> {
    if landmarks.len() > MAX_LANDMARKS {
        return Err(invalid(
            "world.landmarks",
            format!("{} landmarks exceed the maximum of {MAX_LANDMARKS}", landmarks.len()),
        ));
    }
    let mut seen = HashMap::with_capacity(landmarks.len());
    for (i, lm) in landmarks.iter().enumerate() {
        check_point(&format!("world.landmarks[{i}]"), lm.position_m())?;
        if let Some(first) = seen.insert(lm.id, i) {
            return Err(invalid(
                format!("world.landmarks[{i}].id"),
                format!("id {} is already used by world.landmarks[{first}]", lm.id),
            ));
        }
    }
    Ok(())
}

fn check_count(field: &str, count: usize) -> Result<(), ScenarioError> {
    if count == 0 {
        Err(invalid(field, "must be at least 1 (the world would have no landmarks)"))
    } else if count > MAX_LANDMARKS {
        Err(invalid(field, format!("{count} exceeds the maximum of {MAX_LANDMARKS}")))
    } else {
        Ok(())
    }
}

fn validate_generator(generator: &WorldGenerator, area: &Rect) -> Result<(), ScenarioError> {
    const G: &str = "world.generator";
    match *generator {
        WorldGenerator::Uniform { count } => check_count(&format!("{G}.count"), count),
        WorldGenerator::Clustered { count, clusters, spread_m } => {
            check_count(&format!("{G}.count"), count)?;
            if clusters == 0 || clusters > count {
                return Err(invalid(
                    format!("{G}.clusters"),
                    format!("must be between 1 and count ({count}), got {clusters}"),
                ));
            }
            check_positive(&format!("{G}.spread_m"), spread_m)
        }
        WorldGenerator::Corridor { width_m, spacing_m, jitter_m, inset_m } => {
            check_positive(&format!("{G}.width_m"), width_m)?;
            check_positive(&format!("{G}.spacing_m"), spacing_m)?;
            check_non_negative(&format!("{G}.jitter_m"), jitter_m)?;
            check_non_negative(&format!("{G}.inset_m"), inset_m)?;
            if area.inset(width_m).is_none() {
                return Err(invalid(
                    format!("{G}.width_m"),
                    format!(
                        "corridor width {width_m} m leaves no inner block in a {} x {} m area",
                        area.width_m(),
                        area.height_m()
                    ),
                ));
            }
            if 2.0 * inset_m >= width_m {
                return Err(invalid(
                    format!("{G}.inset_m"),
                    format!("must be below half the corridor width ({width_m} m), got {inset_m}"),
                ));
            }
            // Both loops are shorter than the area perimeter.
            let perimeter_m = 2.0 * (area.width_m() + area.height_m());
            check_generated_count(G, 2.0 * perimeter_m / spacing_m + 8.0)
        }
        WorldGenerator::Grid { spacing_m, jitter_m } => {
            check_positive(&format!("{G}.spacing_m"), spacing_m)?;
            check_non_negative(&format!("{G}.jitter_m"), jitter_m)?;
            let (nx, ny) = grid_shape(area, spacing_m);
            check_generated_count(G, nx * ny)
        }
    }
}

fn check_generated_count(field: &str, count: f64) -> Result<(), ScenarioError> {
    if count > MAX_LANDMARKS as f64 {
        Err(invalid(field, format!("would generate about {count:.0} landmarks, more than {MAX_LANDMARKS}")))
    } else {
        Ok(())
    }
}

/// Number of grid columns and rows (as floats, to check the size before allocating).
fn grid_shape(area: &Rect, spacing_m: f64) -> (f64, f64) {
    let n = |extent_m: f64| (extent_m / spacing_m).floor().max(1.0);
    (n(area.width_m()), n(area.height_m()))
}

/// A ground-truth world: landmarks (sorted by id), walls, and a rectangle bounding both.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    landmarks: Vec<Landmark>,
    walls: Vec<Wall>,
    bounds: Rect,
    index: LandmarkIndex,
}

impl World {
    /// Builds a world from explicit parts. `bounds` defaults to the bounding box of the
    /// landmarks and walls. Fails on no landmarks, duplicate ids or non-finite coordinates.
    pub fn new(
        mut landmarks: Vec<Landmark>,
        walls: Vec<Wall>,
        bounds: Option<Rect>,
    ) -> Result<World, ScenarioError> {
        if landmarks.is_empty() {
            return Err(invalid("world.landmarks", "the world has no landmarks"));
        }
        validate_landmarks(&landmarks)?;
        for (i, wall) in walls.iter().enumerate() {
            check_point(&format!("world.walls[{i}].a"), wall.a)?;
            check_point(&format!("world.walls[{i}].b"), wall.b)?;
        }
        let bounds = match bounds {
            Some(b) => {
                b.validate("world.area")?;
                b
            }
            None => {
                let points =
                    landmarks.iter().map(Landmark::position_m).chain(walls.iter().flat_map(|w| [w.a, w.b]));
                let b = Rect::bounding(points).expect("at least one landmark");
                // Keep a positive extent for degenerate (collinear or single) layouts.
                Rect::new(b.min_m, [b.max_m[0].max(b.min_m[0] + 1.0), b.max_m[1].max(b.min_m[1] + 1.0)])
            }
        };
        landmarks.sort_by_key(|lm| lm.id);
        let index = LandmarkIndex::new(&landmarks);
        Ok(World { landmarks, walls, bounds, index })
    }

    /// Builds the world a scenario's `[world]` table describes; `seed` drives generation.
    pub fn from_spec(spec: &WorldSpec, seed: u64) -> Result<World, ScenarioError> {
        spec.validate()?;
        let Some(generator) = &spec.generator else {
            return World::new(spec.landmarks.clone(), spec.walls.clone(), spec.area);
        };
        let area = spec.area.ok_or_else(|| invalid("world.area", "a generator needs an `area`"))?;
        let mut rng = crate::rng::stream_rng(seed, crate::rng::Stream::World, 0);
        let (points, generated_walls) = generate(generator, &area, spec.min_separation_m, &mut rng)?;
        let landmarks = points
            .into_iter()
            .enumerate()
            .map(|(i, [x_m, y_m])| Landmark { id: i as LandmarkId, x_m, y_m })
            .collect();
        let walls = generated_walls.into_iter().chain(spec.walls.iter().copied()).collect();
        World::new(landmarks, walls, Some(area))
    }

    /// All landmarks, sorted by id.
    pub fn landmarks(&self) -> &[Landmark] {
        &self.landmarks
    }

    /// The landmark with `id`, if any.
    pub fn landmark(&self, id: LandmarkId) -> Option<&Landmark> {
        self.landmarks.binary_search_by_key(&id, |lm| lm.id).ok().map(|i| &self.landmarks[i])
    }

    /// All walls.
    pub fn walls(&self) -> &[Wall] {
        &self.walls
    }

    /// The world rectangle (`world.area`, or the bounding box of landmarks and walls).
    pub fn bounds(&self) -> Rect {
        self.bounds
    }

    /// Calls `visit` with every landmark within `radius_m` of `center_m`, in a fixed order.
    pub fn for_each_landmark_within(
        &self,
        center_m: [f64; 2],
        radius_m: f64,
        mut visit: impl FnMut(&Landmark),
    ) {
        let r2 = radius_m * radius_m;
        self.index.for_each_candidate(center_m, radius_m, |i| {
            let lm = &self.landmarks[i];
            let (dx, dy) = (lm.x_m - center_m[0], lm.y_m - center_m[1]);
            if dx * dx + dy * dy <= r2 {
                visit(lm);
            }
        });
    }

    /// True when the open segment from `from_m` to `to_m` crosses a wall (touching a wall at
    /// `to_m` itself does not count, so a landmark on a wall stays visible).
    pub fn is_occluded(&self, from_m: [f64; 2], to_m: [f64; 2]) -> bool {
        self.walls.iter().any(|w| segment_blocks(from_m, to_m, w))
    }
}

/// True when the wall crosses the sight line `p -> q` strictly before `q`.
fn segment_blocks(p: [f64; 2], q: [f64; 2], wall: &Wall) -> bool {
    let r = [q[0] - p[0], q[1] - p[1]];
    let s = [wall.b[0] - wall.a[0], wall.b[1] - wall.a[1]];
    let denom = r[0] * s[1] - r[1] * s[0];
    if denom.abs() < 1e-12 {
        return false; // parallel (or collinear): treat as not blocking
    }
    let ap = [wall.a[0] - p[0], wall.a[1] - p[1]];
    let t = (ap[0] * s[1] - ap[1] * s[0]) / denom; // along the sight line
    let u = (ap[0] * r[1] - ap[1] * r[0]) / denom; // along the wall
    t > 1e-9 && t < 1.0 - 1e-9 && (0.0..=1.0).contains(&u)
}

/// A uniform bucket grid over landmark indices (compressed rows), for range queries.
#[derive(Debug, Clone, PartialEq)]
struct LandmarkIndex {
    origin_m: [f64; 2],
    cell_m: f64,
    cols: usize,
    rows: usize,
    /// `cell_start[c]..cell_start[c + 1]` are the entries of cell `c` in `items`.
    cell_start: Vec<u32>,
    items: Vec<u32>,
}

/// Most cells along one axis of the index.
const MAX_INDEX_CELLS_PER_AXIS: f64 = 4096.0;

impl LandmarkIndex {
    fn new(landmarks: &[Landmark]) -> Self {
        let b = Rect::bounding(landmarks.iter().map(Landmark::position_m))
            .unwrap_or(Rect::new([0.0; 2], [0.0; 2]));
        let (w, h) = (b.width_m(), b.height_m());
        // About four landmarks per cell on average, within bounds on the cell count.
        let density_cell_m = 2.0 * (w * h / landmarks.len().max(1) as f64).sqrt();
        let cell_m = density_cell_m.max(w.max(h) / MAX_INDEX_CELLS_PER_AXIS).max(1e-6);
        let cols = (w / cell_m).floor() as usize + 1;
        let rows = (h / cell_m).floor() as usize + 1;
        let cell_of = |lm: &Landmark| {
            let cx = (((lm.x_m - b.min_m[0]) / cell_m) as usize).min(cols - 1);
            let cy = (((lm.y_m - b.min_m[1]) / cell_m) as usize).min(rows - 1);
            cy * cols + cx
        };
        let mut counts = vec![0u32; cols * rows + 1];
        for lm in landmarks {
            counts[cell_of(lm) + 1] += 1;
        }
        for c in 1..counts.len() {
            counts[c] += counts[c - 1];
        }
        let cell_start = counts.clone();
        let mut fill = counts;
        let mut items = vec![0u32; landmarks.len()];
        for (i, lm) in landmarks.iter().enumerate() {
            let c = cell_of(lm);
            items[fill[c] as usize] = i as u32;
            fill[c] += 1;
        }
        LandmarkIndex { origin_m: b.min_m, cell_m, cols, rows, cell_start, items }
    }

    /// Calls `visit` with the index of every landmark in a cell touching the query square.
    fn for_each_candidate(&self, center_m: [f64; 2], radius_m: f64, mut visit: impl FnMut(usize)) {
        let cell_range = |c: f64, origin: f64, n: usize| -> Option<(usize, usize)> {
            let lo = ((c - radius_m - origin) / self.cell_m).floor();
            let hi = ((c + radius_m - origin) / self.cell_m).floor();
            let last = (n - 1) as f64;
            // Also rejects NaN (comparisons are false).
            if !(hi >= 0.0 && lo <= last) {
                return None;
            }
            Some((lo.max(0.0) as usize, hi.min(last) as usize))
        };
        let Some((x0, x1)) = cell_range(center_m[0], self.origin_m[0], self.cols) else {
            return;
        };
        let Some((y0, y1)) = cell_range(center_m[1], self.origin_m[1], self.rows) else {
            return;
        };
        for cy in y0..=y1 {
            let row = cy * self.cols;
            let (start, end) = (self.cell_start[row + x0] as usize, self.cell_start[row + x1 + 1] as usize);
            for &i in &self.items[start..end] {
                visit(i as usize);
            }
        }
    }
}

/// Incremental min-separation checker for generation (hash grid of accepted points).
struct SeparationGrid {
    min_separation_m: f64,
    cells: HashMap<(i64, i64), Vec<[f64; 2]>>,
    points: Vec<[f64; 2]>,
}

impl SeparationGrid {
    fn new(min_separation_m: f64) -> Self {
        Self { min_separation_m, cells: HashMap::new(), points: Vec::new() }
    }

    fn cell(&self, p: [f64; 2]) -> (i64, i64) {
        // Cells at least as large as the separation, so the 3 x 3 neighbourhood suffices;
        // not microscopic, so coordinates map to moderate integers (`as` saturates anyway).
        let c = self.min_separation_m.max(1e-3);
        ((p[0] / c).floor() as i64, (p[1] / c).floor() as i64)
    }

    /// Accepts `p` (and returns true) when it keeps the separation to every accepted point.
    fn try_insert(&mut self, p: [f64; 2]) -> bool {
        if self.min_separation_m > 0.0 {
            let (cx, cy) = self.cell(p);
            let d2 = self.min_separation_m * self.min_separation_m;
            for nx in cx.saturating_sub(1)..=cx.saturating_add(1) {
                for ny in cy.saturating_sub(1)..=cy.saturating_add(1) {
                    let too_close = self.cells.get(&(nx, ny)).is_some_and(|pts| {
                        pts.iter().any(|q| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) < d2)
                    });
                    if too_close {
                        return false;
                    }
                }
            }
            self.cells.entry((cx, cy)).or_default().push(p);
        }
        self.points.push(p);
        true
    }

    /// Draws candidates from `sample` until one is accepted, or fails after the try budget.
    fn place<R: Rng + ?Sized>(
        &mut self,
        rng: &mut R,
        generator: &'static str,
        requested: usize,
        tries: usize,
        mut sample: impl FnMut(&mut R) -> Option<[f64; 2]>,
    ) -> Result<(), ScenarioError> {
        for _ in 0..tries {
            if let Some(p) = sample(rng)
                && self.try_insert(p)
            {
                return Ok(());
            }
        }
        Err(ScenarioError::Separation {
            generator,
            placed: self.points.len(),
            requested,
            min_separation_m: self.min_separation_m,
            tries,
        })
    }
}

/// Generates landmark positions (and walls) for a validated generator.
fn generate<R: Rng + ?Sized>(
    generator: &WorldGenerator,
    area: &Rect,
    min_separation_m: f64,
    rng: &mut R,
) -> Result<(Vec<[f64; 2]>, Vec<Wall>), ScenarioError> {
    let kind = generator.kind();
    let mut grid = SeparationGrid::new(min_separation_m);
    let mut walls = Vec::new();
    let uniform_in =
        |rng: &mut R, r: &Rect| [uniform(rng, r.min_m[0], r.max_m[0]), uniform(rng, r.min_m[1], r.max_m[1])];
    match *generator {
        WorldGenerator::Uniform { count } => {
            for _ in 0..count {
                grid.place(rng, kind, count, MAX_PLACEMENT_TRIES, |rng| Some(uniform_in(rng, area)))?;
            }
        }
        WorldGenerator::Clustered { count, clusters, spread_m } => {
            let centers: Vec<[f64; 2]> = (0..clusters).map(|_| uniform_in(rng, area)).collect();
            for i in 0..count {
                let c = centers[i % clusters];
                grid.place(rng, kind, count, MAX_PLACEMENT_TRIES, |rng| {
                    let p = [c[0] + normal(rng, spread_m), c[1] + normal(rng, spread_m)];
                    area.contains(p).then_some(p)
                })?;
            }
        }
        WorldGenerator::Grid { spacing_m, jitter_m } => {
            let (nx, ny) = grid_shape(area, spacing_m);
            let (nx, ny) = (nx as usize, ny as usize);
            let x0 = area.min_m[0] + (area.width_m() - (nx - 1) as f64 * spacing_m) / 2.0;
            let y0 = area.min_m[1] + (area.height_m() - (ny - 1) as f64 * spacing_m) / 2.0;
            let tries = if jitter_m > 0.0 { MAX_PLACEMENT_TRIES } else { 1 };
            for iy in 0..ny {
                for ix in 0..nx {
                    let nominal = [x0 + ix as f64 * spacing_m, y0 + iy as f64 * spacing_m];
                    grid.place(rng, kind, nx * ny, tries, |rng| {
                        Some([
                            nominal[0] + uniform(rng, -jitter_m, jitter_m),
                            nominal[1] + uniform(rng, -jitter_m, jitter_m),
                        ])
                    })?;
                }
            }
        }
        WorldGenerator::Corridor { width_m, spacing_m, jitter_m, inset_m } => {
            let inner_wall = area
                .inset(width_m)
                .ok_or_else(|| invalid("world.generator.width_m", "corridor leaves no inner block"))?;
            walls.extend(area.walls());
            walls.extend(inner_wall.walls());
            // Landmark loops: just inside the outer wall, and just outside the inner wall.
            let loops = [area.inset(inset_m), area.inset(width_m - inset_m)];
            let mut nominal = Vec::new();
            for rect in loops.into_iter().flatten() {
                let c = rect.corners_ccw();
                for side in 0..4 {
                    let (a, b) = (c[side], c[(side + 1) % 4]);
                    let len_m = (b[0] - a[0]).hypot(b[1] - a[1]);
                    let intervals = (len_m / spacing_m).floor().max(1.0) as usize;
                    let dir = [(b[0] - a[0]) / len_m, (b[1] - a[1]) / len_m];
                    for k in 0..intervals {
                        let s_m = len_m * k as f64 / intervals as f64;
                        nominal.push(([a[0] + dir[0] * s_m, a[1] + dir[1] * s_m], dir));
                    }
                }
            }
            let tries = if jitter_m > 0.0 { MAX_PLACEMENT_TRIES } else { 1 };
            let requested = nominal.len();
            for (p, dir) in nominal {
                grid.place(rng, kind, requested, tries, |rng| {
                    let shift_m = uniform(rng, -jitter_m, jitter_m);
                    Some([p[0] + dir[0] * shift_m, p[1] + dir[1] * shift_m])
                })?;
            }
        }
    }
    Ok((grid.points, walls))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(generator: WorldGenerator, area: Rect, min_separation_m: f64) -> WorldSpec {
        WorldSpec {
            area: Some(area),
            seed: None,
            min_separation_m,
            landmarks: Vec::new(),
            generator: Some(generator),
            walls: Vec::new(),
        }
    }

    fn min_pairwise_m(world: &World) -> f64 {
        let lms = world.landmarks();
        let mut best = f64::INFINITY;
        for (i, a) in lms.iter().enumerate() {
            for b in &lms[i + 1..] {
                best = best.min((a.x_m - b.x_m).hypot(a.y_m - b.y_m));
            }
        }
        best
    }

    fn area(w: f64, h: f64) -> Rect {
        Rect::new([0.0, 0.0], [w, h])
    }

    #[test]
    fn every_generator_respects_min_separation_and_area() {
        let cases = [
            WorldGenerator::Uniform { count: 300 },
            WorldGenerator::Clustered { count: 300, clusters: 10, spread_m: 6.0 },
            WorldGenerator::Grid { spacing_m: 4.0, jitter_m: 1.2 },
            WorldGenerator::Corridor { width_m: 5.0, spacing_m: 2.0, jitter_m: 0.4, inset_m: 0.3 },
        ];
        for generator in cases {
            for seed in 0..5 {
                let world = World::from_spec(&spec(generator.clone(), area(80.0, 60.0), 1.5), seed)
                    .unwrap_or_else(|e| panic!("{generator:?}: {e}"));
                assert!(world.landmarks().len() > 50, "{generator:?}");
                assert!(min_pairwise_m(&world) >= 1.5, "{generator:?} seed {seed}");
                let grown = area(80.0, 60.0).inset(-1.3).unwrap();
                assert!(world.landmarks().iter().all(|lm| grown.contains(lm.position_m())));
                let ids: Vec<_> = world.landmarks().iter().map(|lm| lm.id).collect();
                assert_eq!(ids, (0..ids.len() as u32).collect::<Vec<_>>());
            }
        }
    }

    #[test]
    fn corridor_has_eight_walls_and_landmarks_inside_the_corridor() {
        let g = WorldGenerator::Corridor { width_m: 4.0, spacing_m: 3.0, jitter_m: 0.0, inset_m: 0.3 };
        let world = World::from_spec(&spec(g, area(60.0, 40.0), 1.0), 1).unwrap();
        assert_eq!(world.walls().len(), 8);
        let inner = area(60.0, 40.0).inset(4.0).unwrap();
        for lm in world.landmarks() {
            let p = lm.position_m();
            assert!(area(60.0, 40.0).contains(p) && !inner.contains(p), "{lm:?}");
        }
    }

    #[test]
    fn impossible_separation_is_an_error_not_a_hang() {
        let g = WorldGenerator::Uniform { count: 500 };
        let err = World::from_spec(&spec(g, area(10.0, 10.0), 2.0), 3).unwrap_err();
        assert!(matches!(err, ScenarioError::Separation { generator: "uniform", requested: 500, .. }));
        assert!(err.to_string().contains("min_separation_m"), "{err}");
        let g = WorldGenerator::Grid { spacing_m: 1.0, jitter_m: 0.0 };
        assert!(matches!(
            World::from_spec(&spec(g, area(10.0, 10.0), 2.0), 3),
            Err(ScenarioError::Separation { generator: "grid", .. })
        ));
    }

    #[test]
    fn generation_is_seeded() {
        let g = WorldGenerator::Uniform { count: 50 };
        let s = spec(g, area(50.0, 50.0), 1.0);
        assert_eq!(World::from_spec(&s, 9).unwrap(), World::from_spec(&s, 9).unwrap());
        assert_ne!(World::from_spec(&s, 9).unwrap(), World::from_spec(&s, 10).unwrap());
    }

    #[test]
    fn index_query_matches_brute_force() {
        let g = WorldGenerator::Uniform { count: 2000 };
        let world = World::from_spec(&spec(g, area(300.0, 200.0), 1.0), 5).unwrap();
        for (k, center) in
            [[0.0, 0.0], [150.0, 100.0], [299.0, 7.0], [-50.0, 90.0], [500.0, 500.0]].into_iter().enumerate()
        {
            let radius_m = 5.0 + 10.0 * k as f64;
            let mut fast = Vec::new();
            world.for_each_landmark_within(center, radius_m, |lm| fast.push(lm.id));
            fast.sort_unstable();
            let slow: Vec<_> = world
                .landmarks()
                .iter()
                .filter(|lm| (lm.x_m - center[0]).hypot(lm.y_m - center[1]) <= radius_m)
                .map(|lm| lm.id)
                .collect();
            assert_eq!(fast, slow, "center {center:?}");
        }
    }

    #[test]
    fn explicit_worlds_are_checked() {
        let lm = |id, x_m, y_m| Landmark { id, x_m, y_m };
        assert!(World::new(vec![], vec![], None).is_err());
        let err = World::new(vec![lm(1, 0.0, 0.0), lm(1, 5.0, 0.0)], vec![], None).unwrap_err();
        assert!(err.to_string().contains("world.landmarks[1].id"), "{err}");
        assert!(World::new(vec![lm(1, f64::NAN, 0.0)], vec![], None).is_err());
        let world = World::new(vec![lm(7, 1.0, 2.0), lm(3, 0.0, 0.0)], vec![], None).unwrap();
        assert_eq!(world.landmarks()[0].id, 3);
        assert_eq!(world.landmark(7).map(|l| l.x_m), Some(1.0));
        assert!(world.landmark(4).is_none());
    }

    #[test]
    fn walls_occlude_only_when_crossed() {
        let wall = Wall { a: [5.0, -5.0], b: [5.0, 5.0] };
        assert!(segment_blocks([0.0, 0.0], [10.0, 0.0], &wall));
        assert!(!segment_blocks([0.0, 0.0], [4.0, 0.0], &wall));
        assert!(!segment_blocks([0.0, 0.0], [5.0, 0.0], &wall), "landmark on the wall is visible");
        assert!(!segment_blocks([0.0, 0.0], [10.0, 20.0], &wall));
    }
}
