//! Ground-truth worlds: point landmarks with ids, wall segments, and seeded generators.
//!
//! A world is either listed explicitly in the scenario (`[world] landmarks = [...]`) or
//! generated from a seed by one of the [`WorldGenerator`]s inside `world.area`. Generated
//! landmarks keep at least `world.min_separation_m` between each other (rejection sampling
//! with [`MAX_PLACEMENT_TRIES`] tries per landmark; an error when that is not enough).
//! Generated ids are `0, 1, 2, ...` in generation order.
//!
//! Indoor generators build walls: `corridor` (a rectangular corridor loop), `rooms` (an
//! office floor: rooms with doors around a corridor loop) and `aisles` (a warehouse: rows of
//! shelving with aisles around them). Their landmarks, if any, line the walls on the free
//! side. A world needs something to sense: landmarks, walls, or both; a world of walls alone
//! is for the lidar ([`crate::lidar`]), which casts its beams with [`World::cast_ray`].

use crate::error::{ScenarioError, check_non_negative, check_point, check_positive, invalid};
use crate::raycast::{RayHit, WallGrid};
use crate::rng::{normal, uniform};
use fleetmap_slam::LandmarkId;
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Default minimum distance between generated landmarks \[m\].
pub const DEFAULT_MIN_SEPARATION_M: f64 = 1.0;
/// Rejection-sampling tries per generated landmark before giving up.
pub const MAX_PLACEMENT_TRIES: usize = 1000;
/// Largest number of landmarks a world may hold.
pub const MAX_LANDMARKS: usize = 1_000_000;
/// Default distance of corridor landmarks from their wall, inside the corridor \[m\].
pub const DEFAULT_CORRIDOR_INSET_M: f64 = 0.3;
/// Default distance of `rooms` and `aisles` landmarks from their wall, on its free side \[m\].
pub const DEFAULT_WALL_LANDMARK_INSET_M: f64 = 0.3;
/// Default door width of the `rooms` generator \[m\].
pub const DEFAULT_DOOR_WIDTH_M: f64 = 1.2;
/// Largest number of walls a world may hold (explicit and generated together).
pub const MAX_WALLS: usize = 20_000;

/// A point landmark with its true position in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Landmark {
    /// External id (reported with observations in known-ID mode).
    pub id: LandmarkId,
    /// World x \[m\].
    pub x_m: f64,
    /// World y \[m\].
    pub y_m: f64,
}

impl Landmark {
    /// The position as `[x, y]` \[m\].
    pub fn position_m(&self) -> [f64; 2] {
        [self.x_m, self.y_m]
    }
}

/// A wall segment from `a` to `b` in the world frame \[m\]: what the lidar sees, and what hides
/// landmarks from the landmark sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Wall {
    /// One end `[x, y]` \[m\].
    pub a: [f64; 2],
    /// The other end `[x, y]` \[m\].
    pub b: [f64; 2],
}

impl Wall {
    /// Segment length \[m\].
    pub fn length_m(&self) -> f64 {
        (self.b[0] - self.a[0]).hypot(self.b[1] - self.a[1])
    }
}

/// An axis-aligned rectangle in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rect {
    /// Lower-left corner `[x, y]` \[m\].
    pub min_m: [f64; 2],
    /// Upper-right corner `[x, y]` \[m\].
    pub max_m: [f64; 2],
}

impl Rect {
    /// Creates a rectangle from its lower-left and upper-right corners.
    pub fn new(min_m: [f64; 2], max_m: [f64; 2]) -> Self {
        Self { min_m, max_m }
    }

    /// Extent along x \[m\].
    pub fn width_m(&self) -> f64 {
        self.max_m[0] - self.min_m[0]
    }

    /// Extent along y \[m\].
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
        /// Standard deviation of a landmark around its center, per axis \[m\].
        spread_m: f64,
    },
    /// A rectangular loop corridor: the outer wall is the area border, the inner wall the area
    /// shrunk by `width_m`. Landmarks line both walls every `spacing_m` (at least), `inset_m`
    /// inside the corridor, shifted along their wall by up to `±jitter_m`. Adds 8 walls.
    Corridor {
        /// Corridor width, outer wall to inner wall \[m\].
        width_m: f64,
        /// Nominal landmark spacing along each wall \[m\].
        spacing_m: f64,
        /// Largest shift of a landmark along its wall \[m\].
        #[serde(default)]
        jitter_m: f64,
        /// Distance of the landmarks from their wall, inside the corridor \[m\].
        #[serde(default = "default_corridor_inset_m")]
        inset_m: f64,
    },
    /// A regular grid with `spacing_m`, centered in the area, each point shifted by a uniform
    /// offset of up to `±jitter_m` per axis.
    Grid {
        /// Distance between neighbouring grid points \[m\].
        spacing_m: f64,
        /// Largest shift per axis \[m\].
        #[serde(default)]
        jitter_m: f64,
    },
    /// An office floor. The area border is the outer wall. A corridor loop of
    /// `corridor_width_m` runs `room_depth_m` inside it, around a closed core; the band
    /// between the corridor and the outer wall is cut into rooms, each with one door of
    /// `door_width_m` onto the corridor, centred on its stretch of corridor wall. Each side
    /// of the corridor gets `max(1, round(side length / room_width_m))` equal rooms; the
    /// rooms on the bottom and top sides reach into the corners. With `landmark_spacing_m`,
    /// landmarks line the corridor walls (on the corridor side, none in doorways) and each
    /// room's outer wall (inside the room), `landmark_inset_m` from the wall, one per
    /// `landmark_spacing_m` interval at its middle, shifted along the wall by up to
    /// `±jitter_m`; without it the world has walls only.
    Rooms {
        /// Depth of the rooms, outer wall to corridor wall \[m\].
        room_depth_m: f64,
        /// Nominal room width along the corridor \[m\].
        room_width_m: f64,
        /// Corridor width \[m\].
        corridor_width_m: f64,
        /// Door width \[m\] (default 1.2).
        #[serde(default = "default_door_width_m")]
        door_width_m: f64,
        /// Nominal landmark spacing along a wall \[m\] (default: no landmarks).
        #[serde(default)]
        landmark_spacing_m: Option<f64>,
        /// Distance of the landmarks from their wall, on the free side \[m\] (default 0.3).
        #[serde(default = "default_wall_landmark_inset_m")]
        landmark_inset_m: f64,
        /// Largest shift of a landmark along its wall \[m\] (default 0).
        #[serde(default)]
        jitter_m: f64,
    },
    /// A warehouse. The area border is the outer wall. `rows` rows of shelving run along x,
    /// each `shelf_depth_m` deep, `aisle_width_m` apart, centred in y; each row is cut into
    /// `sections` equal blocks by cross aisles of `cross_aisle_width_m`, and the shelving
    /// keeps `end_aisle_m` from the outer wall along x (at least that along y), so robots can
    /// drive loops around any block or group of blocks. Every block is a closed rectangle of
    /// 4 walls. With `landmark_spacing_m`, landmarks line every block (outside) and the outer
    /// wall (inside), as for `rooms`.
    Aisles {
        /// Number of shelf rows.
        rows: usize,
        /// Blocks per row (default 1).
        #[serde(default = "default_sections")]
        sections: usize,
        /// Depth of a row of shelving, along y \[m\].
        shelf_depth_m: f64,
        /// Free space between neighbouring rows \[m\].
        aisle_width_m: f64,
        /// Free space between the blocks of a row \[m\] (default `aisle_width_m`).
        #[serde(default)]
        cross_aisle_width_m: Option<f64>,
        /// Free space between the shelving and the outer wall \[m\].
        end_aisle_m: f64,
        /// Nominal landmark spacing along a wall \[m\] (default: no landmarks).
        #[serde(default)]
        landmark_spacing_m: Option<f64>,
        /// Distance of the landmarks from their wall, on the free side \[m\] (default 0.3).
        #[serde(default = "default_wall_landmark_inset_m")]
        landmark_inset_m: f64,
        /// Largest shift of a landmark along its wall \[m\] (default 0).
        #[serde(default)]
        jitter_m: f64,
    },
}

fn default_corridor_inset_m() -> f64 {
    DEFAULT_CORRIDOR_INSET_M
}

fn default_wall_landmark_inset_m() -> f64 {
    DEFAULT_WALL_LANDMARK_INSET_M
}

fn default_door_width_m() -> f64 {
    DEFAULT_DOOR_WIDTH_M
}

fn default_sections() -> usize {
    1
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
            WorldGenerator::Rooms { .. } => "rooms",
            WorldGenerator::Aisles { .. } => "aisles",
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
    /// Minimum distance between generated landmarks \[m\] (explicit lists are taken as given).
    #[serde(default = "default_min_separation_m")]
    pub min_separation_m: f64,
    /// Explicit landmarks (exclusive with `generator`). May be empty when there are walls.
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
        if self.walls.len() > MAX_WALLS {
            return Err(invalid(
                "world.walls",
                format!("{} walls exceed the maximum of {MAX_WALLS}", self.walls.len()),
            ));
        }
        for (i, wall) in self.walls.iter().enumerate() {
            check_point(&format!("world.walls[{i}].a"), wall.a)?;
            check_point(&format!("world.walls[{i}].b"), wall.b)?;
            if wall.length_m() == 0.0 {
                return Err(invalid(format!("world.walls[{i}]"), "wall has zero length (a == b)"));
            }
        }
        let has_walls = !self.walls.is_empty();
        match (&self.generator, self.landmarks.is_empty()) {
            (Some(_), false) => Err(invalid("world", "give either `landmarks` or `generator`, not both")),
            (None, true) if !has_walls => Err(invalid(
                "world.landmarks",
                "the world has no landmarks: list some or give a `generator` (or list `walls`, for a lidar)",
            )),
            (None, _) => validate_landmarks(&self.landmarks),
            (Some(generator), true) => {
                let area = self.area.ok_or_else(|| invalid("world.area", "a generator needs an `area`"))?;
                validate_generator(generator, &area, has_walls, self.walls.len())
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

/// A landmark count: 0 only when the world has walls to sense instead.
fn check_count(field: &str, count: usize, has_walls: bool) -> Result<(), ScenarioError> {
    if count == 0 && !has_walls {
        Err(invalid(field, "must be at least 1 (the world would have no landmarks and no walls)"))
    } else if count > MAX_LANDMARKS {
        Err(invalid(field, format!("{count} exceeds the maximum of {MAX_LANDMARKS}")))
    } else {
        Ok(())
    }
}

/// Checks a generator against its area; `has_walls` and `explicit_walls` describe the
/// explicitly listed walls that will be added to the generated ones.
fn validate_generator(
    generator: &WorldGenerator,
    area: &Rect,
    has_walls: bool,
    explicit_walls: usize,
) -> Result<(), ScenarioError> {
    const G: &str = "world.generator";
    match *generator {
        WorldGenerator::Uniform { count } => check_count(&format!("{G}.count"), count, has_walls),
        WorldGenerator::Clustered { count, clusters, spread_m } => {
            check_count(&format!("{G}.count"), count, has_walls)?;
            if count > 0 && (clusters == 0 || clusters > count) {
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
        WorldGenerator::Rooms {
            room_depth_m,
            room_width_m,
            corridor_width_m,
            door_width_m,
            landmark_spacing_m,
            landmark_inset_m,
            jitter_m,
        } => {
            check_positive(&format!("{G}.room_depth_m"), room_depth_m)?;
            check_positive(&format!("{G}.room_width_m"), room_width_m)?;
            check_positive(&format!("{G}.corridor_width_m"), corridor_width_m)?;
            check_positive(&format!("{G}.door_width_m"), door_width_m)?;
            if area.inset(room_depth_m + corridor_width_m).is_none() {
                return Err(invalid(
                    format!("{G}.corridor_width_m"),
                    format!(
                        "rooms {room_depth_m} m deep and a corridor {corridor_width_m} m wide leave no \
                         core in a {} x {} m area",
                        area.width_m(),
                        area.height_m()
                    ),
                ));
            }
            let layout = RoomsLayout::new(area, room_depth_m, room_width_m, corridor_width_m);
            let rooms = layout.room_counts.iter().sum::<f64>();
            check_generated_walls(&format!("{G}.room_width_m"), 12.0 + 2.0 * rooms, explicit_walls)?;
            let narrowest_m = layout.narrowest_room_m();
            if door_width_m >= narrowest_m {
                return Err(invalid(
                    format!("{G}.door_width_m"),
                    format!("must be narrower than the narrowest room ({narrowest_m} m), got {door_width_m}"),
                ));
            }
            let free_m = corridor_width_m.min(room_depth_m);
            check_wall_landmarks(landmark_spacing_m, landmark_inset_m, jitter_m, free_m)?;
            if let Some(spacing_m) = landmark_spacing_m {
                // Corridor walls (both sides) and the outer wall, each shorter than the perimeter.
                let perimeter_m = 2.0 * (area.width_m() + area.height_m());
                check_generated_count(G, 3.0 * perimeter_m / spacing_m + 4.0 * rooms)?;
            }
            Ok(())
        }
        WorldGenerator::Aisles {
            rows,
            sections,
            shelf_depth_m,
            aisle_width_m,
            cross_aisle_width_m,
            end_aisle_m,
            landmark_spacing_m,
            landmark_inset_m,
            jitter_m,
        } => {
            if rows == 0 {
                return Err(invalid(format!("{G}.rows"), "must be at least 1"));
            }
            if sections == 0 {
                return Err(invalid(format!("{G}.sections"), "must be at least 1"));
            }
            check_positive(&format!("{G}.shelf_depth_m"), shelf_depth_m)?;
            check_positive(&format!("{G}.aisle_width_m"), aisle_width_m)?;
            let cross_m = cross_aisle_width_m.unwrap_or(aisle_width_m);
            check_positive(&format!("{G}.cross_aisle_width_m"), cross_m)?;
            check_positive(&format!("{G}.end_aisle_m"), end_aisle_m)?;
            // In floats, so absurd counts cannot overflow before they are rejected.
            let needed_m =
                rows as f64 * shelf_depth_m + (rows as f64 - 1.0) * aisle_width_m + 2.0 * end_aisle_m;
            if needed_m > area.height_m() {
                return Err(invalid(
                    format!("{G}.rows"),
                    format!(
                        "{rows} rows {shelf_depth_m} m deep, {aisle_width_m} m apart, with {end_aisle_m} m \
                         end aisles need {needed_m} m, the area is {} m high",
                        area.height_m()
                    ),
                ));
            }
            let block_m = aisles_block_length_m(area, sections, cross_m, end_aisle_m);
            if block_m.is_nan() || block_m <= 0.0 {
                return Err(invalid(
                    format!("{G}.sections"),
                    format!(
                        "{sections} blocks with {cross_m} m cross aisles and {end_aisle_m} m end aisles do \
                         not fit in the {} m wide area",
                        area.width_m()
                    ),
                ));
            }
            let blocks = rows as f64 * sections as f64;
            check_generated_walls(&format!("{G}.sections"), 4.0 + 4.0 * blocks, explicit_walls)?;
            let free_m = aisle_width_m.min(cross_m).min(end_aisle_m);
            check_wall_landmarks(landmark_spacing_m, landmark_inset_m, jitter_m, free_m)?;
            if let Some(spacing_m) = landmark_spacing_m {
                let perimeter_m = 2.0 * (area.width_m() + area.height_m());
                let shelf_m = 2.0 * blocks * (block_m + shelf_depth_m);
                check_generated_count(G, (perimeter_m + shelf_m) / spacing_m + 4.0 * blocks)?;
            }
            Ok(())
        }
    }
}

/// Checks the landmark options of the `rooms` and `aisles` generators; `free_m` is the
/// narrowest free space a landmark lines (it must stay on its side of the middle).
fn check_wall_landmarks(
    spacing_m: Option<f64>,
    inset_m: f64,
    jitter_m: f64,
    free_m: f64,
) -> Result<(), ScenarioError> {
    const G: &str = "world.generator";
    check_non_negative(&format!("{G}.landmark_inset_m"), inset_m)?;
    check_non_negative(&format!("{G}.jitter_m"), jitter_m)?;
    let Some(spacing_m) = spacing_m else { return Ok(()) };
    check_positive(&format!("{G}.landmark_spacing_m"), spacing_m)?;
    if 2.0 * inset_m >= free_m {
        return Err(invalid(
            format!("{G}.landmark_inset_m"),
            format!("must be below half the narrowest free space ({free_m} m), got {inset_m}"),
        ));
    }
    // Keeps every landmark within its own stretch of wall (its interval is >= spacing).
    if 2.0 * jitter_m >= spacing_m {
        return Err(invalid(
            format!("{G}.jitter_m"),
            format!("must be below half the landmark spacing ({spacing_m} m), got {jitter_m}"),
        ));
    }
    Ok(())
}

/// Rejects a generator that would build more than [`MAX_WALLS`] walls with the explicit ones.
fn check_generated_walls(field: &str, generated: f64, explicit: usize) -> Result<(), ScenarioError> {
    let total = generated + explicit as f64;
    if total > MAX_WALLS as f64 {
        Err(invalid(field, format!("would build about {total:.0} walls, more than {MAX_WALLS}")))
    } else {
        Ok(())
    }
}

/// Length of one shelf block of the `aisles` generator [m] (not positive when none fits).
fn aisles_block_length_m(area: &Rect, sections: usize, cross_m: f64, end_aisle_m: f64) -> f64 {
    let sections = sections as f64;
    (area.width_m() - 2.0 * end_aisle_m - (sections - 1.0) * cross_m) / sections
}

/// The geometry of the `rooms` generator: the corridor's outer wall (a rectangle), and the
/// number of rooms along each of its sides.
struct RoomsLayout {
    /// The corridor's outer wall (the rooms lie between it and the area border).
    corridor_outer: Rect,
    /// The core block inside the corridor.
    core: Rect,
    /// Rooms per side of `corridor_outer`, counter-clockwise from the bottom side (as floats,
    /// so absurd counts can be rejected before anything is allocated).
    room_counts: [f64; 4],
}

impl RoomsLayout {
    /// Needs `area.inset(room_depth_m + corridor_width_m)` to exist.
    fn new(area: &Rect, room_depth_m: f64, room_width_m: f64, corridor_width_m: f64) -> Self {
        let corridor_outer = area.inset(room_depth_m).expect("checked: the core exists");
        let core = area.inset(room_depth_m + corridor_width_m).expect("checked: the core exists");
        let per_side = |len_m: f64| (len_m / room_width_m).round().max(1.0);
        let (nx, ny) = (per_side(corridor_outer.width_m()), per_side(corridor_outer.height_m()));
        RoomsLayout { corridor_outer, core, room_counts: [nx, ny, nx, ny] }
    }

    /// Width of the narrowest room along the corridor [m].
    fn narrowest_room_m(&self) -> f64 {
        let r = &self.corridor_outer;
        (r.width_m() / self.room_counts[0]).min(r.height_m() / self.room_counts[1])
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
    wall_grid: WallGrid,
}

impl World {
    /// Builds a world from explicit parts. `bounds` defaults to the bounding box of the
    /// landmarks and walls. Fails on an empty world (no landmarks and no walls), duplicate
    /// ids, non-finite coordinates or more than [`MAX_WALLS`] walls.
    pub fn new(
        mut landmarks: Vec<Landmark>,
        walls: Vec<Wall>,
        bounds: Option<Rect>,
    ) -> Result<World, ScenarioError> {
        if landmarks.is_empty() && walls.is_empty() {
            return Err(invalid("world.landmarks", "the world has no landmarks (and no walls)"));
        }
        validate_landmarks(&landmarks)?;
        if walls.len() > MAX_WALLS {
            return Err(invalid(
                "world.walls",
                format!("{} walls exceed the maximum of {MAX_WALLS}", walls.len()),
            ));
        }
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
                let b = Rect::bounding(points).expect("checked: at least one landmark or wall");
                // Keep a positive extent for degenerate (collinear or single) layouts.
                Rect::new(b.min_m, [b.max_m[0].max(b.min_m[0] + 1.0), b.max_m[1].max(b.min_m[1] + 1.0)])
            }
        };
        landmarks.sort_by_key(|lm| lm.id);
        let index = LandmarkIndex::new(&landmarks);
        let wall_grid = WallGrid::new(&walls);
        Ok(World { landmarks, walls, bounds, index, wall_grid })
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

    /// The nearest wall hit by the ray from `origin_m` at `angle_rad` (world frame) within
    /// `max_range_m`, or `None`. A ray parallel to a wall does not hit it; a ray through a
    /// wall's end does. Walks a uniform grid over the walls ([`crate::raycast`]), so the cost
    /// grows with the walls near the ray, not with all walls.
    pub fn cast_ray(&self, origin_m: [f64; 2], angle_rad: f64, max_range_m: f64) -> Option<RayHit> {
        let (s, c) = angle_rad.sin_cos();
        self.cast_ray_along(origin_m, [c, s], max_range_m)
    }

    /// [`World::cast_ray`] along the unit vector `direction` (world frame).
    pub(crate) fn cast_ray_along(
        &self,
        origin_m: [f64; 2],
        direction: [f64; 2],
        max_range_m: f64,
    ) -> Option<RayHit> {
        self.wall_grid.cast(&self.walls, origin_m, direction, max_range_m, &mut 0)
    }

    /// [`World::cast_ray_along`], adding the number of ray-wall tests made to `tests`.
    #[cfg(test)]
    pub(crate) fn cast_ray_counting(
        &self,
        origin_m: [f64; 2],
        direction: [f64; 2],
        max_range_m: f64,
        tests: &mut usize,
    ) -> Option<RayHit> {
        self.wall_grid.cast(&self.walls, origin_m, direction, max_range_m, tests)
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
            place_along_walls(&mut grid, rng, kind, &nominal, jitter_m)?;
        }
        WorldGenerator::Rooms {
            room_depth_m,
            room_width_m,
            corridor_width_m,
            door_width_m,
            landmark_spacing_m,
            landmark_inset_m,
            jitter_m,
        } => {
            let layout = RoomsLayout::new(area, room_depth_m, room_width_m, corridor_width_m);
            // Landmark sites, each with the offset to its wall's free side.
            let mut lined: Vec<(Wall, [f64; 2])> = Vec::new();
            walls.extend(area.walls());
            for wall in layout.core.walls() {
                walls.push(wall);
                lined.push((wall, right_normal(&wall, landmark_inset_m)));
            }
            let c = layout.corridor_outer.corners_ccw();
            for side in 0..4 {
                let (a, b) = (c[side], c[(side + 1) % 4]);
                let len_m = (b[0] - a[0]).hypot(b[1] - a[1]);
                let dir = [(b[0] - a[0]) / len_m, (b[1] - a[1]) / len_m];
                let outward = [dir[1], -dir[0]]; // the corners run counter-clockwise
                let at = |s_m: f64, out_m: f64| {
                    [a[0] + dir[0] * s_m + outward[0] * out_m, a[1] + dir[1] * s_m + outward[1] * out_m]
                };
                let rooms = layout.room_counts[side] as usize;
                let room_m = len_m / rooms as f64;
                // The corridor wall of this side, cut by one door per room.
                let mut from_m = 0.0;
                for k in 0..=rooms {
                    let to_m = if k < rooms { (k as f64 + 0.5) * room_m - door_width_m / 2.0 } else { len_m };
                    let piece = Wall { a: at(from_m, 0.0), b: at(to_m, 0.0) };
                    walls.push(piece);
                    lined.push((piece, left_normal(&piece, landmark_inset_m)));
                    from_m = to_m + door_width_m;
                }
                for k in 1..rooms {
                    walls
                        .push(Wall { a: at(k as f64 * room_m, 0.0), b: at(k as f64 * room_m, room_depth_m) });
                }
                // The bottom and top rooms reach into the corners; stubs separate them from
                // the side rooms.
                let into_corners_m = if side % 2 == 0 { room_depth_m } else { 0.0 };
                if into_corners_m > 0.0 {
                    walls.push(Wall { a: at(0.0, 0.0), b: at(-into_corners_m, 0.0) });
                    walls.push(Wall { a: at(len_m, 0.0), b: at(len_m + into_corners_m, 0.0) });
                }
                // Each room's stretch of the outer wall (already built), lined inside the room.
                for k in 0..rooms {
                    let start_m = if k == 0 { -into_corners_m } else { k as f64 * room_m };
                    let end_m = if k + 1 == rooms { len_m + into_corners_m } else { (k + 1) as f64 * room_m };
                    let far = Wall { a: at(start_m, room_depth_m), b: at(end_m, room_depth_m) };
                    lined.push((far, left_normal(&far, landmark_inset_m)));
                }
            }
            if let Some(spacing_m) = landmark_spacing_m {
                let nominal = sites_along(&lined, spacing_m);
                place_along_walls(&mut grid, rng, kind, &nominal, jitter_m)?;
            }
        }
        WorldGenerator::Aisles {
            rows,
            sections,
            shelf_depth_m,
            aisle_width_m,
            cross_aisle_width_m,
            end_aisle_m,
            landmark_spacing_m,
            landmark_inset_m,
            jitter_m,
        } => {
            let cross_m = cross_aisle_width_m.unwrap_or(aisle_width_m);
            let block_m = aisles_block_length_m(area, sections, cross_m, end_aisle_m);
            let shelving_m = rows as f64 * shelf_depth_m + (rows as f64 - 1.0) * aisle_width_m;
            let y0 = area.min_m[1] + (area.height_m() - shelving_m) / 2.0;
            let mut lined: Vec<(Wall, [f64; 2])> = Vec::new();
            for wall in area.walls() {
                walls.push(wall);
                lined.push((wall, left_normal(&wall, landmark_inset_m)));
            }
            for row in 0..rows {
                for section in 0..sections {
                    let x = area.min_m[0] + end_aisle_m + section as f64 * (block_m + cross_m);
                    let y = y0 + row as f64 * (shelf_depth_m + aisle_width_m);
                    let block = Rect::new([x, y], [x + block_m, y + shelf_depth_m]);
                    for wall in block.walls() {
                        walls.push(wall);
                        lined.push((wall, right_normal(&wall, landmark_inset_m)));
                    }
                }
            }
            if let Some(spacing_m) = landmark_spacing_m {
                let nominal = sites_along(&lined, spacing_m);
                place_along_walls(&mut grid, rng, kind, &nominal, jitter_m)?;
            }
        }
    }
    Ok((grid.points, walls))
}

/// `length_m` times the unit normal to the left of `wall` (looking from `a` to `b`): inside
/// a counter-clockwise rectangle.
fn left_normal(wall: &Wall, length_m: f64) -> [f64; 2] {
    let (d, len_m) = ([wall.b[0] - wall.a[0], wall.b[1] - wall.a[1]], wall.length_m());
    [-d[1] / len_m * length_m, d[0] / len_m * length_m]
}

/// `length_m` times the unit normal to the right of `wall`: outside a counter-clockwise
/// rectangle.
fn right_normal(wall: &Wall, length_m: f64) -> [f64; 2] {
    let [x, y] = left_normal(wall, length_m);
    [-x, -y]
}

/// Nominal landmark sites along each `(wall, offset)`: one per `spacing_m` interval of the
/// wall, at the interval's middle, moved by `offset` (towards the free side), each with the
/// wall's direction for jitter. Walls shorter than `spacing_m` get none, so a site is always
/// at least `spacing_m / 2` from its wall's ends (door jambs, corners).
fn sites_along(lined: &[(Wall, [f64; 2])], spacing_m: f64) -> Vec<([f64; 2], [f64; 2])> {
    let mut sites = Vec::new();
    for (wall, offset) in lined {
        let len_m = wall.length_m();
        if len_m < spacing_m {
            continue;
        }
        let intervals = (len_m / spacing_m).floor() as usize;
        let dir = [(wall.b[0] - wall.a[0]) / len_m, (wall.b[1] - wall.a[1]) / len_m];
        for k in 0..intervals {
            let s_m = len_m * (k as f64 + 0.5) / intervals as f64;
            sites.push(([wall.a[0] + dir[0] * s_m + offset[0], wall.a[1] + dir[1] * s_m + offset[1]], dir));
        }
    }
    sites
}

/// Places one landmark per nominal `(point, direction)`, shifted along the direction by up
/// to `±jitter_m` (re-drawn while too close to an earlier one; one try without jitter).
fn place_along_walls<R: Rng + ?Sized>(
    grid: &mut SeparationGrid,
    rng: &mut R,
    kind: &'static str,
    nominal: &[([f64; 2], [f64; 2])],
    jitter_m: f64,
) -> Result<(), ScenarioError> {
    let tries = if jitter_m > 0.0 { MAX_PLACEMENT_TRIES } else { 1 };
    let requested = nominal.len();
    for &(p, dir) in nominal {
        grid.place(rng, kind, requested, tries, |rng| {
            let shift_m = uniform(rng, -jitter_m, jitter_m);
            Some([p[0] + dir[0] * shift_m, p[1] + dir[1] * shift_m])
        })?;
    }
    Ok(())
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

    fn distance_to_wall_m(p: [f64; 2], w: &Wall) -> f64 {
        let d = [w.b[0] - w.a[0], w.b[1] - w.a[1]];
        let t =
            (((p[0] - w.a[0]) * d[0] + (p[1] - w.a[1]) * d[1]) / (d[0] * d[0] + d[1] * d[1])).clamp(0.0, 1.0);
        (p[0] - w.a[0] - t * d[0]).hypot(p[1] - w.a[1] - t * d[1])
    }

    fn office(landmark_spacing_m: Option<f64>) -> WorldGenerator {
        WorldGenerator::Rooms {
            room_depth_m: 6.0,
            room_width_m: 6.0,
            corridor_width_m: 3.0,
            door_width_m: 1.2,
            landmark_spacing_m,
            landmark_inset_m: 0.3,
            jitter_m: 0.3,
        }
    }

    #[test]
    fn rooms_open_onto_the_corridor_through_their_doors_only() {
        let area = area(48.0, 36.0);
        let world = World::from_spec(&spec(office(None), area, 1.0), 1).unwrap();
        assert!(world.landmarks().is_empty());
        // 6 rooms on the long sides and 4 on the short ones: 12 + 2 * 20 walls.
        assert_eq!(world.walls().len(), 52);
        let corridor = area.inset(6.0).unwrap().corners_ccw();
        let mut room_centres = Vec::new();
        for side in 0..4 {
            let (a, b) = (corridor[side], corridor[(side + 1) % 4]);
            let len_m = (b[0] - a[0]).hypot(b[1] - a[1]);
            let dir = [(b[0] - a[0]) / len_m, (b[1] - a[1]) / len_m];
            let out = [dir[1], -dir[0]];
            let at = |s: f64, o: f64| [a[0] + dir[0] * s + out[0] * o, a[1] + dir[1] * s + out[1] * o];
            let rooms = (len_m / 6.0).round();
            for k in 0..rooms as usize {
                let door_m = (k as f64 + 0.5) * len_m / rooms;
                // From the corridor's centre line straight through the door into the room.
                let (hall, room) = (at(door_m, -1.5), at(door_m, 3.0));
                assert!(!world.is_occluded(hall, room), "side {side} room {k}");
                // The lidar sees through the door to the room's outer wall.
                let angle = out[1].atan2(out[0]);
                let hit = world.cast_ray(hall, angle, 20.0).unwrap();
                assert!((hit.range_m - 7.5).abs() < 1e-9, "side {side} room {k}: {hit:?}");
                // Just past the jambs the wall is closed.
                for shift_m in [-0.7, 0.7] {
                    let (h, r) = (at(door_m + shift_m, -1.5), at(door_m + shift_m, 3.0));
                    assert!(world.is_occluded(h, r), "side {side} room {k} shift {shift_m}");
                }
                room_centres.push(room);
            }
        }
        assert_eq!(room_centres.len(), 20);
        // Neighbouring rooms on one side are separated by a partition.
        for pair in room_centres.windows(2) {
            let same_side = (pair[0][0] - pair[1][0]).abs() < 1e-9 || (pair[0][1] - pair[1][1]).abs() < 1e-9;
            if same_side {
                assert!(world.is_occluded(pair[0], pair[1]), "{pair:?}");
            }
        }
        // The core is closed.
        assert!(world.is_occluded([7.5, 18.0], [24.0, 18.0]));
    }

    #[test]
    fn rooms_landmarks_line_free_walls() {
        let area = area(48.0, 36.0);
        let world = World::from_spec(&spec(office(Some(3.0)), area, 1.0), 4).unwrap();
        assert!(world.landmarks().len() > 60, "{}", world.landmarks().len());
        let core = area.inset(9.0).unwrap();
        for lm in world.landmarks() {
            let p = lm.position_m();
            let nearest_m =
                world.walls().iter().map(|w| distance_to_wall_m(p, w)).fold(f64::INFINITY, f64::min);
            assert!((nearest_m - 0.3).abs() < 1e-9, "{lm:?} is {nearest_m} m from its wall");
            assert!(area.contains(p) && !core.contains(p), "{lm:?}");
        }
    }

    fn warehouse(landmark_spacing_m: Option<f64>) -> WorldGenerator {
        WorldGenerator::Aisles {
            rows: 8,
            sections: 3,
            shelf_depth_m: 2.0,
            aisle_width_m: 3.0,
            cross_aisle_width_m: Some(3.0),
            end_aisle_m: 4.0,
            landmark_spacing_m,
            landmark_inset_m: 0.3,
            jitter_m: 0.5,
        }
    }

    #[test]
    fn aisles_are_free_and_blocks_are_closed() {
        let area = area(62.0, 45.0);
        let world = World::from_spec(&spec(warehouse(None), area, 1.0), 1).unwrap();
        assert_eq!(world.walls().len(), 4 + 4 * 8 * 3);
        // Aisle and end-aisle centre lines run the whole hall unobstructed ...
        for y in [2.0, 7.5, 12.5, 17.5, 22.5, 27.5, 32.5, 37.5, 43.0] {
            assert!(!world.is_occluded([0.5, y], [61.5, y]), "aisle y = {y}");
        }
        for x in [2.0, 21.5, 40.5, 60.0] {
            assert!(!world.is_occluded([x, 0.5], [x, 44.5]), "cross aisle x = {x}");
        }
        // ... and every row is shelving where documented: blocks at x = 4..20, 23..39, 42..58.
        for row in 0..8 {
            let y = 5.0 + 5.0 * f64::from(row);
            for x in [12.0, 31.0, 50.0] {
                assert!(world.is_occluded([x, y - 1.5], [x, y + 1.5]), "row {row} at x = {x}");
                let hit = world.cast_ray([x, y - 1.5], std::f64::consts::FRAC_PI_2, 10.0).unwrap();
                assert!((hit.range_m - 0.5).abs() < 1e-9, "{hit:?}");
            }
        }
    }

    #[test]
    fn aisles_landmarks_stay_in_the_aisles() {
        let area = area(62.0, 45.0);
        let world = World::from_spec(&spec(warehouse(Some(4.0)), area, 1.0), 2).unwrap();
        assert!(world.landmarks().len() > 200, "{}", world.landmarks().len());
        for lm in world.landmarks() {
            let p = lm.position_m();
            let nearest_m =
                world.walls().iter().map(|w| distance_to_wall_m(p, w)).fold(f64::INFINITY, f64::min);
            assert!((nearest_m - 0.3).abs() < 1e-9, "{lm:?} is {nearest_m} m from its wall");
            // Not inside shelving: free straight down to the floor's end aisle or up to the top one.
            let free_down = !world.is_occluded(p, [p[0], 0.5]);
            let free_up = !world.is_occluded(p, [p[0], 44.5]);
            let free_side = !world.is_occluded(p, [0.5, p[1]]) || !world.is_occluded(p, [61.5, p[1]]);
            assert!(free_down || free_up || free_side, "{lm:?} is inside a block");
        }
    }

    #[test]
    fn indoor_generators_reject_layouts_that_do_not_fit() {
        let field = |g: WorldGenerator, area: Rect| match spec(g, area, 1.0).validate() {
            Err(ScenarioError::Invalid { field, .. }) => field,
            other => panic!("{other:?}"),
        };
        let rooms =
            |room_depth_m, room_width_m, door_width_m, landmark_inset_m, jitter_m| WorldGenerator::Rooms {
                room_depth_m,
                room_width_m,
                corridor_width_m: 3.0,
                door_width_m,
                landmark_spacing_m: Some(3.0),
                landmark_inset_m,
                jitter_m,
            };
        let a = area(48.0, 36.0);
        assert!(spec(rooms(6.0, 6.0, 1.2, 0.3, 0.3), a, 1.0).validate().is_ok());
        assert_eq!(field(rooms(16.0, 6.0, 1.2, 0.3, 0.3), a), "world.generator.corridor_width_m");
        assert_eq!(field(rooms(6.0, 1e-6, 1.2, 0.3, 0.3), a), "world.generator.room_width_m");
        assert_eq!(field(rooms(6.0, 6.0, 6.0, 0.3, 0.3), a), "world.generator.door_width_m");
        assert_eq!(field(rooms(6.0, 6.0, 1.2, 1.5, 0.3), a), "world.generator.landmark_inset_m");
        assert_eq!(field(rooms(6.0, 6.0, 1.2, 0.3, 1.5), a), "world.generator.jitter_m");

        let w = area(62.0, 45.0);
        let aisles = |rows: usize, sections: usize| WorldGenerator::Aisles {
            rows,
            sections,
            shelf_depth_m: 2.0,
            aisle_width_m: 3.0,
            cross_aisle_width_m: None,
            end_aisle_m: 4.0,
            landmark_spacing_m: None,
            landmark_inset_m: 0.3,
            jitter_m: 0.0,
        };
        assert_eq!(field(aisles(9, 3), w), "world.generator.rows");
        assert_eq!(field(aisles(usize::MAX, 3), w), "world.generator.rows");
        assert_eq!(field(aisles(0, 3), w), "world.generator.rows");
        assert_eq!(field(aisles(8, 0), w), "world.generator.sections");
        assert_eq!(field(aisles(8, 19), w), "world.generator.sections");
        // 6,000 blocks fit in 100 km but make 24,004 walls.
        assert_eq!(field(aisles(1, 6000), area(1e5, 45.0)), "world.generator.sections");
        assert!(spec(aisles(8, 3), w, 1.0).validate().is_ok());
    }

    #[test]
    fn worlds_of_walls_alone_are_allowed_but_empty_worlds_are_not() {
        let walls = area(10.0, 10.0).walls().to_vec();
        let world = World::new(Vec::new(), walls.clone(), None).unwrap();
        assert!(world.landmarks().is_empty());
        assert_eq!(world.bounds(), area(10.0, 10.0));
        assert!(World::new(Vec::new(), Vec::new(), None).is_err());
        let explicit = WorldSpec {
            area: None,
            seed: None,
            min_separation_m: 1.0,
            landmarks: Vec::new(),
            generator: None,
            walls,
        };
        assert!(World::from_spec(&explicit, 0).unwrap().landmarks().is_empty());
        // A landmark generator may then place none.
        let zero = WorldSpec {
            area: Some(area(10.0, 10.0)),
            generator: Some(WorldGenerator::Uniform { count: 0 }),
            ..explicit.clone()
        };
        assert!(World::from_spec(&zero, 0).unwrap().landmarks().is_empty());
        let zero_clustered = WorldSpec {
            generator: Some(WorldGenerator::Clustered { count: 0, clusters: 0, spread_m: 1.0 }),
            ..zero.clone()
        };
        assert!(World::from_spec(&zero_clustered, 0).unwrap().landmarks().is_empty());
        let nothing = WorldSpec { walls: Vec::new(), ..zero };
        assert!(nothing.validate().is_err());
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
