//! Ray casting against wall segments, through a uniform grid over the walls.
//!
//! A `WallGrid` (built once per [`crate::World`]) covers the bounding box of all walls with
//! square cells; each cell lists every wall that passes through it, or within a hair (a
//! padding far above rounding error) of it, so rounding can never hide a wall from a ray that
//! crosses the cell. A ray walks the cells it crosses in
//! order (Amanatides & Woo, "A Fast Voxel Traversal Algorithm for Ray Tracing", Eurographics
//! 1987), tests the walls listed in each, and stops at the first cell that ends beyond the
//! nearest hit found so far: every cell after it starts farther away. A beam therefore tests
//! the walls near its path up to its first hit, not all walls: in the shipped indoor worlds
//! (8 to 100 walls) a beam makes about five ray-wall tests.
//!
//! Ties (two walls hit at the same distance, e.g. at a corner) go to the lower wall index, in
//! the grid and in the exhaustive reference alike, so both give the same answer bit for bit.

use crate::world::{Rect, Wall};

/// Most grid cells along one axis (bounds the grid's memory for long, thin worlds).
const MAX_GRID_CELLS_PER_AXIS: f64 = 1024.0;
/// How far past its ends, as a fraction of its length, a wall still counts as hit. Two walls
/// that meet at a corner then overlap by a few nanometres, so a beam aimed exactly at the
/// corner cannot slip through between them by rounding.
const ENDPOINT_TOLERANCE: f64 = 1e-9;

/// The nearest wall a ray hits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance from the ray's origin to the hit point \[m\].
    pub range_m: f64,
    /// Index of the wall in [`crate::World::walls`].
    pub wall: usize,
}

impl RayHit {
    /// True when `self` is nearer than `other` (ties go to the lower wall index).
    fn beats(&self, other: Option<&RayHit>) -> bool {
        other.is_none_or(|o| self.range_m < o.range_m || (self.range_m == o.range_m && self.wall < o.wall))
    }
}

/// Where the ray `origin_m + t · direction` (a unit vector) meets `wall`: the `t` [m] in
/// `[0, max_range_m]`, or `None`. A ray parallel to the wall (collinear included) never hits
/// it; the walls it runs into at their ends do.
pub(crate) fn ray_hits_wall(
    origin_m: [f64; 2],
    direction: [f64; 2],
    wall: &Wall,
    max_range_m: f64,
) -> Option<f64> {
    let e = [wall.b[0] - wall.a[0], wall.b[1] - wall.a[1]];
    let denom = direction[0] * e[1] - direction[1] * e[0];
    // |denom| = |e|·|sin(angle between ray and wall)|: the parallel test scales with |e|
    // (squared on both sides, which saves a square root on the hot path).
    if denom * denom <= 1e-24 * (e[0] * e[0] + e[1] * e[1]) {
        return None;
    }
    let ap = [wall.a[0] - origin_m[0], wall.a[1] - origin_m[1]];
    let inv_denom = 1.0 / denom;
    let u = (ap[0] * direction[1] - ap[1] * direction[0]) * inv_denom; // along the wall, 0 at a
    if !(-ENDPOINT_TOLERANCE..=1.0 + ENDPOINT_TOLERANCE).contains(&u) {
        return None;
    }
    let t_m = (ap[0] * e[1] - ap[1] * e[0]) * inv_denom; // along the ray
    (0.0..=max_range_m).contains(&t_m).then_some(t_m)
}

/// The nearest hit by testing every wall: the reference the grid must agree with.
#[cfg(test)]
pub(crate) fn cast_exhaustive(
    walls: &[Wall],
    origin_m: [f64; 2],
    direction: [f64; 2],
    max_range_m: f64,
) -> Option<RayHit> {
    let mut best: Option<RayHit> = None;
    for (wall, w) in walls.iter().enumerate() {
        if let Some(range_m) = ray_hits_wall(origin_m, direction, w, max_range_m) {
            let hit = RayHit { range_m, wall };
            if hit.beats(best.as_ref()) {
                best = Some(hit);
            }
        }
    }
    best
}

/// A uniform grid of wall indices over the walls' bounding box (compressed rows).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct WallGrid {
    /// Lower-left corner of cell `(0, 0)` [m].
    origin_m: [f64; 2],
    /// Cell side [m].
    cell_m: f64,
    cols: usize,
    rows: usize,
    /// `cell_start[c]..cell_start[c + 1]` are the entries of cell `c` (row-major) in `items`.
    cell_start: Vec<u32>,
    /// Wall indices, ascending within each cell.
    items: Vec<u32>,
}

impl WallGrid {
    /// Indexes `walls`. About four cells per wall, each cell at least 1/1024 of the longer
    /// side of the bounding box.
    pub(crate) fn new(walls: &[Wall]) -> WallGrid {
        let Some(bounds) = Rect::bounding(walls.iter().flat_map(|w| [w.a, w.b])) else {
            return WallGrid {
                origin_m: [0.0; 2],
                cell_m: 1.0,
                cols: 0,
                rows: 0,
                cell_start: vec![0],
                items: Vec::new(),
            };
        };
        // The padding covers the walls' endpoint tolerance and the rounding of coordinates
        // of this magnitude, with a wide margin.
        let longest_m = walls.iter().map(Wall::length_m).fold(0.0, f64::max);
        let largest_m = bounds.min_m.iter().chain(&bounds.max_m).fold(0.0f64, |m, v| m.max(v.abs()));
        let pad_m = 1e-9 * (1.0 + 4.0 * longest_m + largest_m);
        let origin_m = [bounds.min_m[0] - pad_m, bounds.min_m[1] - pad_m];
        let (w, h) = (bounds.width_m() + 2.0 * pad_m, bounds.height_m() + 2.0 * pad_m);
        let density_cell_m = 0.5 * (w * h / walls.len() as f64).sqrt();
        let cell_m = density_cell_m.max(w.max(h) / MAX_GRID_CELLS_PER_AXIS).max(1e-9);
        let cols = ((w / cell_m).ceil() as usize).max(1);
        let rows = ((h / cell_m).ceil() as usize).max(1);

        let mut entries: Vec<(u32, u32)> = Vec::new(); // (cell, wall)
        let cell_index = |v: f64, origin: f64, n: usize| -> usize {
            (((v - origin) / cell_m).floor().max(0.0) as usize).min(n - 1)
        };
        for (i, wall) in walls.iter().enumerate() {
            let (a, b) = (wall.a, wall.b);
            let r0 = cell_index(a[1].min(b[1]) - pad_m, origin_m[1], rows);
            let r1 = cell_index(a[1].max(b[1]) + pad_m, origin_m[1], rows);
            for r in r0..=r1 {
                // The part of the wall within this row's y band (grown by the padding).
                let y_lo = origin_m[1] + r as f64 * cell_m - pad_m;
                let y_hi = origin_m[1] + (r + 1) as f64 * cell_m + pad_m;
                let dy = b[1] - a[1];
                let (t0, t1) = if dy == 0.0 {
                    (0.0, 1.0)
                } else {
                    let (ta, tb) = ((y_lo - a[1]) / dy, (y_hi - a[1]) / dy);
                    (ta.min(tb).max(0.0), ta.max(tb).min(1.0))
                };
                if t0 > t1 {
                    continue;
                }
                let (xa, xb) = (a[0] + t0 * (b[0] - a[0]), a[0] + t1 * (b[0] - a[0]));
                let c0 = cell_index(xa.min(xb) - pad_m, origin_m[0], cols);
                let c1 = cell_index(xa.max(xb) + pad_m, origin_m[0], cols);
                for c in c0..=c1 {
                    entries.push(((r * cols + c) as u32, i as u32));
                }
            }
        }
        entries.sort_unstable();
        entries.dedup();
        let mut cell_start = vec![0u32; cols * rows + 1];
        for &(cell, _) in &entries {
            cell_start[cell as usize + 1] += 1;
        }
        for c in 1..cell_start.len() {
            cell_start[c] += cell_start[c - 1];
        }
        let items = entries.into_iter().map(|(_, wall)| wall).collect();
        WallGrid { origin_m, cell_m, cols, rows, cell_start, items }
    }

    /// The nearest of `walls` (the walls this grid was built from) hit by the ray from
    /// `origin_m` along the unit vector `direction` within `max_range_m`. Adds the number of
    /// ray-wall tests made to `tests`.
    pub(crate) fn cast(
        &self,
        walls: &[Wall],
        origin_m: [f64; 2],
        direction: [f64; 2],
        max_range_m: f64,
        tests: &mut usize,
    ) -> Option<RayHit> {
        let finite = origin_m.iter().chain(&direction).all(|v| v.is_finite());
        if self.cols == 0 || !finite || max_range_m.is_nan() {
            return None;
        }
        // Clip the ray to the grid's box (slab method); nothing to hit outside it.
        let box_max = [
            self.origin_m[0] + self.cols as f64 * self.cell_m,
            self.origin_m[1] + self.rows as f64 * self.cell_m,
        ];
        let (mut t_enter, mut t_exit) = (0.0f64, max_range_m);
        for axis in 0..2 {
            let (o, d) = (origin_m[axis], direction[axis]);
            if d == 0.0 {
                if !(self.origin_m[axis]..=box_max[axis]).contains(&o) {
                    return None;
                }
            } else {
                let (ta, tb) = ((self.origin_m[axis] - o) / d, (box_max[axis] - o) / d);
                t_enter = t_enter.max(ta.min(tb));
                t_exit = t_exit.min(ta.max(tb));
            }
        }
        if t_enter > t_exit {
            return None;
        }

        let start = [origin_m[0] + t_enter * direction[0], origin_m[1] + t_enter * direction[1]];
        let cell_of = |v: f64, axis: usize, n: usize| -> i64 {
            (((v - self.origin_m[axis]) / self.cell_m).floor().max(0.0) as i64).min(n as i64 - 1)
        };
        let mut cell = [cell_of(start[0], 0, self.cols), cell_of(start[1], 1, self.rows)];
        let step = direction.map(|d| {
            if d > 0.0 {
                1i64
            } else if d < 0.0 {
                -1
            } else {
                0
            }
        });
        // Ray parameter at which the ray leaves the current cell through its wall in `axis`,
        // computed from the boundary coordinate (no accumulated rounding).
        let next_crossing = |cell: [i64; 2], axis: usize| -> f64 {
            match step[axis] {
                0 => f64::INFINITY,
                s => {
                    let boundary = self.origin_m[axis] + (cell[axis] + i64::from(s > 0)) as f64 * self.cell_m;
                    (boundary - origin_m[axis]) / direction[axis]
                }
            }
        };
        let mut t_next = [next_crossing(cell, 0), next_crossing(cell, 1)];
        let limits = [self.cols as i64, self.rows as i64];
        let mut best: Option<RayHit> = None;
        loop {
            let c = cell[1] as usize * self.cols + cell[0] as usize;
            let (from, to) = (self.cell_start[c] as usize, self.cell_start[c + 1] as usize);
            for &wall in &self.items[from..to] {
                *tests += 1;
                let wall = wall as usize;
                if let Some(range_m) = ray_hits_wall(origin_m, direction, &walls[wall], max_range_m) {
                    let hit = RayHit { range_m, wall };
                    if hit.beats(best.as_ref()) {
                        best = Some(hit);
                    }
                }
            }
            let t_leave = t_next[0].min(t_next[1]);
            if best.is_some_and(|b| b.range_m <= t_leave) || t_leave > t_exit {
                return best;
            }
            let axis = if t_next[0] < t_next[1] { 0 } else { 1 };
            cell[axis] += step[axis];
            if !(0..limits[axis]).contains(&cell[axis]) {
                return best;
            }
            t_next[axis] = next_crossing(cell, axis);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::uniform;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn wall(a: [f64; 2], b: [f64; 2]) -> Wall {
        Wall { a, b }
    }

    fn unit(angle_rad: f64) -> [f64; 2] {
        let (s, c) = angle_rad.sin_cos();
        [c, s]
    }

    /// Random walls of mixed kinds: long axis-aligned ones on a coarse lattice (shared
    /// corners, collinear runs, rays through grid vertices), short random ones, a few long
    /// diagonals.
    fn random_walls(rng: &mut ChaCha8Rng, count: usize, size_m: f64) -> Vec<Wall> {
        (0..count)
            .map(|k| match k % 3 {
                0 => {
                    let snap = |v: f64| (v / 2.0).round() * 2.0;
                    let a = [snap(uniform(rng, 0.0, size_m)), snap(uniform(rng, 0.0, size_m))];
                    let len = snap(uniform(rng, 2.0, size_m / 3.0)).max(2.0);
                    if rng.random::<bool>() {
                        wall(a, [a[0] + len, a[1]])
                    } else {
                        wall(a, [a[0], a[1] + len])
                    }
                }
                1 => {
                    let a = [uniform(rng, 0.0, size_m), uniform(rng, 0.0, size_m)];
                    let d = unit(uniform(rng, 0.0, std::f64::consts::TAU));
                    let len = uniform(rng, 0.1, 4.0);
                    wall(a, [a[0] + len * d[0], a[1] + len * d[1]])
                }
                _ => wall(
                    [uniform(rng, 0.0, size_m), uniform(rng, 0.0, size_m)],
                    [uniform(rng, 0.0, size_m), uniform(rng, 0.0, size_m)],
                ),
            })
            .collect()
    }

    #[test]
    fn grid_agrees_with_exhaustive_search_on_random_worlds() {
        let mut rng = ChaCha8Rng::seed_from_u64(17);
        let (mut hits, mut rays) = (0usize, 0usize);
        for world in 0..60 {
            let count = [1, 3, 20, 150, 400][world % 5];
            let size_m = [10.0, 60.0, 300.0][world % 3];
            let walls = random_walls(&mut rng, count, size_m);
            let grid = WallGrid::new(&walls);
            for _ in 0..300 {
                // Origins inside and outside the walls' box, some exactly on lattice points.
                let mut origin = [
                    uniform(&mut rng, -0.2 * size_m, 1.2 * size_m),
                    uniform(&mut rng, -0.2 * size_m, 1.2 * size_m),
                ];
                if rng.random::<f64>() < 0.2 {
                    origin = origin.map(|v| v.round());
                }
                let angle = if rng.random::<f64>() < 0.2 {
                    f64::from(rng.random_range(0..8u8)) * std::f64::consts::FRAC_PI_4
                } else {
                    uniform(&mut rng, -4.0, 4.0)
                };
                let direction = unit(angle);
                let max_range_m = uniform(&mut rng, 0.5, 1.5 * size_m);
                let fast = grid.cast(&walls, origin, direction, max_range_m, &mut 0);
                let slow = cast_exhaustive(&walls, origin, direction, max_range_m);
                assert_eq!(fast, slow, "world {world} origin {origin:?} angle {angle} range {max_range_m}");
                hits += usize::from(slow.is_some());
                rays += 1;
            }
        }
        // Both outcomes are well represented.
        assert!(hits > rays / 5 && hits < rays * 4 / 5, "{hits} of {rays}");
    }

    #[test]
    fn rays_aimed_at_shared_corners_never_slip_through() {
        // A closed square; rays from inside aimed exactly at its corners and along its
        // diagonals must all hit.
        let c = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]];
        let walls: Vec<Wall> = (0..4).map(|i| wall(c[i], c[(i + 1) % 4])).collect();
        let grid = WallGrid::new(&walls);
        for origin in [[2.0, 2.0], [1.0, 3.0], [0.5, 0.5], [3.7, 1.1]] {
            for corner in c {
                let d = [corner[0] - origin[0], corner[1] - origin[1]];
                let n = d[0].hypot(d[1]);
                let hit = grid.cast(&walls, origin, [d[0] / n, d[1] / n], 100.0, &mut 0).unwrap();
                assert!((hit.range_m - n).abs() < 1e-9, "{origin:?} -> {corner:?}: {hit:?}");
            }
        }
    }

    #[test]
    fn the_closed_form_holds_for_axis_aligned_walls() {
        let walls = [wall([3.0, -10.0], [3.0, 10.0])];
        let grid = WallGrid::new(&walls);
        for angle_deg in [-70.0f64, -45.0, 0.0, 30.0, 70.0] {
            let a = angle_deg.to_radians();
            let hit = grid.cast(&walls, [0.0, 0.0], unit(a), 100.0, &mut 0).unwrap();
            assert!((hit.range_m - 3.0 / a.cos()).abs() < 1e-12, "{angle_deg}");
        }
        // Backwards, parallel, and beyond the range: no hit.
        assert_eq!(grid.cast(&walls, [0.0, 0.0], unit(std::f64::consts::PI), 100.0, &mut 0), None);
        assert_eq!(grid.cast(&walls, [3.0, -20.0], [0.0, 1.0], 100.0, &mut 0), None);
        assert_eq!(grid.cast(&walls, [0.0, 0.0], [1.0, 0.0], 2.9, &mut 0), None);
        assert_eq!(WallGrid::new(&[]).cast(&[], [0.0, 0.0], [1.0, 0.0], 10.0, &mut 0), None);
    }

    #[test]
    fn shipped_indoor_worlds_need_few_wall_tests_per_beam() {
        // 360 beams with each scenario's range from every waypoint of every robot.
        for name in ["office", "corridor_loop", "warehouse"] {
            let scenario = crate::scenarios::load(name).unwrap();
            let world = crate::World::from_spec(&scenario.world, scenario.seed).unwrap();
            let max_range_m = scenario.lidar.unwrap().max_range_m;
            let robots = scenario.resolve_robots(&world.bounds()).unwrap();
            let (mut tests, mut beams) = (0usize, 0usize);
            for origin in robots.iter().flat_map(|r| r.waypoints.iter().copied()) {
                for k in 0..360 {
                    let d = unit(f64::from(k).to_radians());
                    let fast = world.cast_ray_counting(origin, d, max_range_m, &mut tests);
                    assert_eq!(fast, cast_exhaustive(world.walls(), origin, d, max_range_m), "{name}");
                    beams += 1;
                }
            }
            let per_beam = tests as f64 / beams as f64;
            // About 4 to 5 in all three (8 to 100 walls); exhaustive search tests every wall.
            assert!(per_beam < 8.0, "{name}: {per_beam} wall tests per beam");
        }
    }

    #[test]
    fn a_beam_tests_a_small_fraction_of_a_few_hundred_walls() {
        // Rooms of 4 x 4 m in a 20 x 15 grid (about 600 walls), 360 beams from room centres.
        let mut walls = Vec::new();
        for i in 0..=20 {
            walls.push(wall([4.0 * f64::from(i), 0.0], [4.0 * f64::from(i), 60.0]));
        }
        for j in 0..=15 {
            for i in 0..20 {
                let (x, y) = (4.0 * f64::from(i), 4.0 * f64::from(j));
                // Door-sized gaps, so beams reach into neighbouring rooms.
                walls.push(wall([x, y], [x + 1.5, y]));
                walls.push(wall([x + 2.5, y], [x + 4.0, y]));
            }
        }
        assert!(walls.len() > 600);
        let grid = WallGrid::new(&walls);
        let (mut tests, mut beams) = (0usize, 0usize);
        for (cx, cy) in [(2.0, 2.0), (38.0, 30.0), (70.0, 50.0), (50.0, 14.0)] {
            for k in 0..360 {
                let d = unit(f64::from(k).to_radians());
                let fast = grid.cast(&walls, [cx, cy], d, 30.0, &mut tests);
                assert_eq!(fast, cast_exhaustive(&walls, [cx, cy], d, 30.0));
                beams += 1;
            }
        }
        let per_beam = tests as f64 / beams as f64;
        assert!(per_beam < 0.02 * walls.len() as f64, "{per_beam} wall tests per beam");
    }
}
