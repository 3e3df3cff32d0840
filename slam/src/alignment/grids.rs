//! Occupancy-grid alignment without a prior: find `a_from_b` between two robots' grid maps by
//! a global correlative search at a coarse resolution, refine it with the scan matcher at the
//! maps' own resolution, or refuse.
//!
//! Two robots that start at unknown poses have no initial guess for each other's frame, so
//! the search covers every rotation and every translation at which the maps can overlap. That
//! is what a correlative matcher does well (Olson, "Real-time correlative scan matching",
//! ICRA 2009): B's map is treated as one large "scan" whose end points are B's occupied
//! cells, and matched against A's map with [`crate::scanmatch`]'s branch and bound. The whole
//! lattice at the maps' 5 cm would be billions of poses, so the search runs on both maps
//! max-pooled to [`GridAlignmentConfig::search_resolution_m`] (a coarse cell is occupied if
//! any of its fine cells is; this keeps thin walls), then only the winner is refined at full
//! resolution in a window of a few coarse cells.
//!
//! # Steps of [`align_grids`]
//! 1. **Coarse maps.** Each map max-pooled by the integer factor `search / fine` resolution:
//!    a coarse cell takes the largest log-odds of its fine cells if that is above
//!    [`GridAlignmentConfig::occupied_log_odds`], else the smallest (free where all that was
//!    seen of it was free). B's occupied coarse cells, centred on their centroid `c̄_b`, are
//!    the search points (at most [`GridAlignmentConfig::max_points`], evenly thinned).
//! 2. **Hypotheses.** The full circle is cut into sectors of at most
//!    [`GridAlignmentConfig::max_sector_rad`]; in each,
//!    the correlative search finds the lattice optimum over the translation window that
//!    covers every overlap of the two maps. One optimum per sector: a map matches itself
//!    once, so the true pose wins its sector while every other sector's optimum is a chance
//!    fit — the rivals the decision compares against. An optimum on a sector's outermost
//!    rotation is the shoulder of a peak in the next sector and is no rival. Each sector's
//!    search starts from a bound of half the best mean score found so far (at most 0.7 of
//!    [`GridAlignmentConfig::max_rival_ratio`]): what scores below it is neither the best nor
//!    a rival, and branch and bound prunes it early.
//! 3. **Scoring both ways.** Each hypothesis is scored in A's coarse map for B's occupied
//!    cells and in B's for A's (the inverse transform). An occupied cell that lands within
//!    one coarse cell of an occupied cell of the other map *agrees*; one that lands on a
//!    free cell with no occupied cell around *contradicts* (one map saw a wall where the
//!    other saw through); one that lands in unknown space says nothing. The overlap is
//!    agreeing + contradicting. Free space is what makes a wrong fit visible: in an
//!    office, many poses put walls on walls somewhere, few do it without putting walls
//!    across rooms the other robot drove through. The *support* of a hypothesis is the
//!    agreeing cells minus [`GridAlignmentConfig::contradiction_weight`] times the
//!    contradicting cells, both directions; the search's table scores free space the same
//!    way (`scanmatch::lookup::FreeSpacePenalty`), so each sector's optimum is already the
//!    best-supported pose of its sector rather than the one with the most wall on wall.
//! 4. **Refinement.** The best-supported hypothesis is refined by [`crate::scanmatch`] at the
//!    maps' own resolution (B's fine occupied cells against A's fine map, window of
//!    [`GridAlignmentConfig::refine_window_cells`] coarse cells and two coarse rotation
//!    steps), with the matcher's covariance, and scored again at the refined pose.
//! 5. **Decision.** The refined hypothesis is accepted only if all of these hold:
//!    - *overlap*: each direction has at least [`GridAlignmentConfig::min_overlap_cells`]
//!      overlapping cells (two maps that share a corner are not evidence), and they are at
//!      least [`GridAlignmentConfig::min_overlap_share`] of one map's occupied cells (a
//!      room-sized coincidence covers a small share of both maps);
//!    - *agreement*: in each direction at least [`GridAlignmentConfig::min_agreement`] of
//!      the overlap agrees;
//!    - *no contradiction*: in each direction at most
//!      [`GridAlignmentConfig::max_contradiction`] of the overlap contradicts;
//!    - *shared space*: at least [`GridAlignmentConfig::min_shared_free_cells`] of B's free
//!      cells land on A's free cells. Walls on walls with no space in common is two
//!      buildings (or two maps' outer walls) touching from opposite sides: the corner of
//!      one building laid on the corner of another agrees perfectly and contradicts
//!      nothing, because each map's inside lands in the other's unknown outside;
//!    - *no rival*: every other hypothesis at least [`GridAlignmentConfig::distinct_m`] or
//!      [`GridAlignmentConfig::distinct_rad`] away has at most
//!      [`GridAlignmentConfig::max_rival_ratio`] of the best support. A symmetric room, a
//!      corridor or a row of identical offices fits in two places equally well; such a map
//!      pair is refused, not merged by a coin toss.
//!
//! The covariance is the matcher's plus [`GridAlignmentConfig::map_distortion_sigma_m`] and
//! [`GridAlignmentConfig::map_distortion_sigma_rad`] as independent noise: the matcher takes
//! every cell as an independent measurement, which two SLAM maps are not (each is bent by its
//! own robot's drift), and without the floor two alignments of the same pair a few seconds
//! apart would be mutually inconsistent at the millimetre level and never form a PCM clique.

use super::se2::compose_with_covariance;
use super::{CandidateKind, RelativePoseCandidate};
use crate::geometry::{Pose2, wrap_angle};
use crate::grid::{CellIndex, GridConfig, GridError, OccupancyGrid, TILE_CELLS, TileIndex};
use crate::scanmatch::lookup::FreeSpacePenalty;
use crate::scanmatch::{MAX_LATTICE_POSES, MatchOptions, ScanMatchConfig, ScanMatchError, match_points};
use nalgebra::{Matrix3, Vector2, Vector3};
use std::collections::BTreeMap;
use std::f64::consts::PI;
use thiserror::Error;

/// Most lattice poses of one sector's search (2²⁸: a ±400-cell window, 80 m either way at
/// 0.2 m, times 400 rotations).
const SEARCH_LATTICE_POSES: usize = 1 << 28;

/// Settings of [`align_grids`]. See the [module docs](self) for what each step does.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridAlignmentConfig {
    /// Cell size of the global search \[m\]; an integer multiple of the maps' resolution.
    /// Default 0.2 (4 cells at 5 cm): a 40 m × 40 m map pair is a ±200-cell window.
    pub search_resolution_m: f64,
    /// Widest rotation sector of one correlative search \[rad\]. Default 30° (12 hypotheses).
    pub max_sector_rad: f64,
    /// Most of B's occupied coarse cells used as search points. Default 400 (80 m of wall).
    pub max_points: usize,
    /// Fewest occupied coarse cells each map must have. Default 40 (8 m of wall at 0.2 m).
    pub min_points: usize,
    /// Most of B's occupied fine cells used by the refinement. Default 3000.
    pub max_refine_points: usize,
    /// Half-width of the refinement window, in coarse cells. Default 2.
    pub refine_window_cells: u32,
    /// A cell with log-odds above this is occupied. Default 0.5 (p ≈ 0.62): a wall seen more
    /// than once, not a single stray hit.
    pub occupied_log_odds: f32,
    /// A cell with log-odds below this is free. Default −0.5.
    pub free_log_odds: f32,
    /// Fewest overlapping cells per direction. Default 30.
    pub min_overlap_cells: usize,
    /// Least share of a map's occupied cells that overlap the other map, for the map where
    /// the share is larger (the smaller map, or the one inside the other). Default 0.25.
    /// Buildings repeat themselves at the scale of a room or two: a room and a corridor
    /// corner of one map fit some part of most other maps, with their mirror images among
    /// them. Such a fit covers a small share of both maps; a true overlap of two robots
    /// that explored the same place covers a large share of at least one. On the Intel
    /// excerpt cut into two robots, the true fits covered 37–84 % of the smaller map and
    /// the fits of a mirror-image copy 5–16 % (`server/tests/grid_alignment.rs`).
    pub min_overlap_share: f64,
    /// Least agreeing fraction of the overlap per direction. Default 0.6.
    pub min_agreement: f64,
    /// Largest contradicting fraction of the overlap per direction. Default 0.15.
    pub max_contradiction: f64,
    /// Fewest of B's free coarse cells that must land on A's free cells. Default 100 (4 m²
    /// at 0.2 m): two maps that put walls on walls but each other's rooms on the far side
    /// of them (two buildings corner to corner) saw no space in common.
    pub min_shared_free_cells: usize,
    /// Hypotheses closer than this in translation (and [`Self::distinct_rad`] in rotation) to
    /// the best are the same hypothesis \[m\]. Default 1.0.
    pub distinct_m: f64,
    /// See [`Self::distinct_m`] \[rad\]. Default 10°.
    pub distinct_rad: f64,
    /// Largest support of a distinct rival, as a fraction of the best's. Default 0.7.
    pub max_rival_ratio: f64,
    /// What one contradicting cell costs against one agreeing cell, in the search and in the
    /// support. Default 4: roughly the ratio of the log-likelihood ratios of the two events
    /// between a right and a wrong fit — a wall cell agrees by chance about half the time in
    /// a building (ln(0.95/0.5) ≈ 0.6 for agreeing) but lands on seen-through space under a
    /// right fit only where the maps are bent (ln(0.05/0.5) ≈ −2.3 for contradicting). At 1,
    /// a wrong fit that lays a long outer wall on another wins over a right fit with a small
    /// overlap.
    pub contradiction_weight: f64,
    /// Std of each map's own distortion in translation, added to the matcher's covariance
    /// \[m\]. Default 0.1.
    pub map_distortion_sigma_m: f64,
    /// Std of each map's own distortion in rotation \[rad\]. Default 1°.
    pub map_distortion_sigma_rad: f64,
}

impl Default for GridAlignmentConfig {
    fn default() -> Self {
        Self {
            search_resolution_m: 0.2,
            max_sector_rad: 30f64.to_radians(),
            max_points: 400,
            min_points: 40,
            max_refine_points: 3000,
            refine_window_cells: 2,
            occupied_log_odds: 0.5,
            free_log_odds: -0.5,
            min_overlap_cells: 30,
            min_overlap_share: 0.25,
            min_agreement: 0.6,
            max_contradiction: 0.15,
            min_shared_free_cells: 100,
            distinct_m: 1.0,
            distinct_rad: 10f64.to_radians(),
            max_rival_ratio: 0.7,
            contradiction_weight: 4.0,
            map_distortion_sigma_m: 0.1,
            map_distortion_sigma_rad: 1f64.to_radians(),
        }
    }
}

impl GridAlignmentConfig {
    /// Checks every parameter's range.
    pub fn validate(&self) -> Result<(), GridAlignmentError> {
        let bad =
            |name: &'static str, reason: String| Err(GridAlignmentError::InvalidParameter { name, reason });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.search_resolution_m) {
            return bad(
                "search_resolution_m",
                format!("{} must be finite and > 0", self.search_resolution_m),
            );
        }
        if !(positive(self.max_sector_rad) && self.max_sector_rad <= 2.0 * PI) {
            return bad("max_sector_rad", format!("{} must be in (0, 2π]", self.max_sector_rad));
        }
        if self.min_points < 4 {
            return bad("min_points", format!("{} must be at least 4", self.min_points));
        }
        if self.max_points < self.min_points {
            return bad(
                "max_points",
                format!("{} must be at least min_points {}", self.max_points, self.min_points),
            );
        }
        if self.max_refine_points < self.min_points {
            return bad(
                "max_refine_points",
                format!("{} must be at least min_points {}", self.max_refine_points, self.min_points),
            );
        }
        if self.refine_window_cells == 0 || self.refine_window_cells > 16 {
            return bad("refine_window_cells", format!("{} must be in 1..=16", self.refine_window_cells));
        }
        if !(self.occupied_log_odds.is_finite() && self.occupied_log_odds > 0.0) {
            return bad("occupied_log_odds", format!("{} must be finite and > 0", self.occupied_log_odds));
        }
        if !(self.free_log_odds.is_finite() && self.free_log_odds < 0.0) {
            return bad("free_log_odds", format!("{} must be finite and < 0", self.free_log_odds));
        }
        for (name, v) in [
            ("min_agreement", self.min_agreement),
            ("min_overlap_share", self.min_overlap_share),
            ("max_contradiction", self.max_contradiction),
            ("max_rival_ratio", self.max_rival_ratio),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(name, format!("{v} must be in [0, 1]"));
            }
        }
        for (name, v) in [
            ("distinct_m", self.distinct_m),
            ("distinct_rad", self.distinct_rad),
            ("map_distortion_sigma_m", self.map_distortion_sigma_m),
            ("map_distortion_sigma_rad", self.map_distortion_sigma_rad),
            ("contradiction_weight", self.contradiction_weight),
        ] {
            if !positive(v) {
                return bad(name, format!("{v} must be finite and > 0"));
            }
        }
        Ok(())
    }
}

/// Why [`align_grids`] could not run: bad input, named.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GridAlignmentError {
    /// A configuration parameter out of range.
    #[error("invalid grid-alignment parameter {name}: {reason}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Why it is invalid.
        reason: String,
    },
    /// The two maps, or the search resolution, do not fit together.
    #[error("grid resolutions: {0}")]
    Resolution(String),
    /// The maps are too large for the search lattice at this resolution.
    #[error(
        "a translation window of ±{window_cells} cells at {resolution_m} m is more than {MAX_LATTICE_POSES} cells; use a coarser search_resolution_m"
    )]
    TooLarge {
        /// Half-width of the window in coarse cells.
        window_cells: i64,
        /// `search_resolution_m`.
        resolution_m: f64,
    },
    /// A grid operation failed (a cell out of range).
    #[error("grid: {0}")]
    Grid(#[from] GridError),
    /// The scan matcher refused its input.
    #[error("scan matcher: {0}")]
    ScanMatch(#[from] ScanMatchError),
}

/// How one map's occupied cells fall in the other's at a hypothesis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CellAgreement {
    /// Occupied cells that land within one coarse cell of an occupied cell of the other map.
    pub agreeing: usize,
    /// Occupied cells that land on a free cell with no occupied cell around.
    pub contradicting: usize,
}

impl CellAgreement {
    /// Agreeing + contradicting: the cells that land where the other map saw something.
    pub fn overlap(&self) -> usize {
        self.agreeing + self.contradicting
    }

    /// Agreeing fraction of the overlap (0 without overlap).
    pub fn agreement(&self) -> f64 {
        if self.overlap() == 0 { 0.0 } else { self.agreeing as f64 / self.overlap() as f64 }
    }

    /// Contradicting fraction of the overlap (0 without overlap).
    pub fn contradiction(&self) -> f64 {
        if self.overlap() == 0 { 0.0 } else { self.contradicting as f64 / self.overlap() as f64 }
    }
}

/// The numbers behind the decision.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct GridAlignmentStatistics {
    /// Occupied coarse cells of A.
    pub cells_a: usize,
    /// Occupied coarse cells of B.
    pub cells_b: usize,
    /// Hypotheses (rotation sectors) searched.
    pub hypotheses: usize,
    /// B's cells in A at the best (refined) hypothesis.
    pub b_in_a: CellAgreement,
    /// A's cells in B at the best hypothesis.
    pub a_in_b: CellAgreement,
    /// Support of the best hypothesis (agreeing − weight × contradicting, both directions).
    pub support: f64,
    /// Largest support of a distinct rival (`None`: no hypothesis was distinct).
    pub rival_support: Option<f64>,
    /// B's free coarse cells on A's free cells at the best hypothesis.
    pub shared_free_cells: usize,
}

/// An accepted grid alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridAlignment {
    /// The transform mapping B's map frame into A's.
    pub a_from_b: Pose2,
    /// Its covariance over `[x, y, θ]` (the matcher's plus the maps' distortion).
    pub covariance: Matrix3<f64>,
    /// The numbers behind the decision.
    pub statistics: GridAlignmentStatistics,
}

impl GridAlignment {
    /// The alignment as a [`CandidateKind::Grid`] candidate for PCM.
    pub fn candidate(&self, tag: u64) -> RelativePoseCandidate {
        RelativePoseCandidate {
            a_from_b: self.a_from_b,
            covariance: self.covariance,
            kind: CandidateKind::Grid,
            tag,
            conclusive: false,
        }
    }
}

/// Why an alignment was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GridRefusalReason {
    /// A map has fewer occupied coarse cells than [`GridAlignmentConfig::min_points`].
    TooFewCells,
    /// No sector had a lattice optimum (nothing overlaps anywhere).
    NoHypothesis,
    /// Too few overlapping cells in some direction.
    TooLittleOverlap,
    /// Too little of the overlap agrees.
    Disagreement,
    /// Too much of the overlap contradicts.
    Contradicted,
    /// The maps share walls but too little free space.
    NoSharedSpace,
    /// A distinct rival is supported nearly as well.
    Ambiguous,
}

/// A refusal, with the numbers behind it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridRefusal {
    /// The first failed test.
    pub reason: GridRefusalReason,
    /// What was measured (of the best hypothesis, when there was one).
    pub statistics: GridAlignmentStatistics,
}

/// What [`align_grids`] decided.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum GridAlignmentOutcome {
    /// Accepted.
    Aligned(GridAlignment),
    /// Refused (not an error: the maps do not overlap recognisably).
    Refused(GridRefusal),
}

/// Aligns robot B's grid map to robot A's: `a_from_b`, or a refusal. See the [module
/// docs](self). Both grids must have the same resolution, which must divide
/// `config.search_resolution_m`.
pub fn align_grids(
    a: &OccupancyGrid,
    b: &OccupancyGrid,
    config: &GridAlignmentConfig,
) -> Result<GridAlignmentOutcome, GridAlignmentError> {
    config.validate()?;
    let fine = a.resolution_m();
    if (b.resolution_m() - fine).abs() > 1e-9 * fine {
        return Err(GridAlignmentError::Resolution(format!(
            "map a has {fine} m cells and map b {} m: both must be the same",
            b.resolution_m()
        )));
    }
    let factor = (config.search_resolution_m / fine).round();
    if factor < 1.0 || (factor * fine - config.search_resolution_m).abs() > 1e-6 * config.search_resolution_m
    {
        return Err(GridAlignmentError::Resolution(format!(
            "search_resolution_m {} is not an integer multiple of the maps' {fine} m",
            config.search_resolution_m
        )));
    }
    let factor = factor as i32;
    let coarse_a = Coarse::new(a, factor, config)?;
    let coarse_b = Coarse::new(b, factor, config)?;
    let mut statistics = GridAlignmentStatistics {
        cells_a: coarse_a.occupied.len(),
        cells_b: coarse_b.occupied.len(),
        ..GridAlignmentStatistics::default()
    };
    let refuse = |reason, statistics| Ok(GridAlignmentOutcome::Refused(GridRefusal { reason, statistics }));
    if coarse_a.occupied.len() < config.min_points || coarse_b.occupied.len() < config.min_points {
        return refuse(GridRefusalReason::TooFewCells, statistics);
    }

    // B's search points, centred on their centroid: a pose `T` of the search maps a centred
    // point `p − c̄_b` into A, so `a_from_b = T ⊕ (−c̄_b, 0)`.
    let centroid_b = mean(&coarse_b.occupied);
    let points_b: Vec<Vector2<f64>> =
        thin(&coarse_b.occupied, config.max_points).into_iter().map(|p| p - centroid_b).collect();
    let a_from_centred = |t: &Pose2| t.compose(&Pose2::new(-centroid_b.x, -centroid_b.y, 0.0));

    // The window: B's centroid lands anywhere B can still touch A's bounding box.
    let (min_a, max_a) = bounds(&coarse_a.occupied);
    let centre_a = (min_a + max_a) / 2.0;
    let reach_b = points_b.iter().map(|p| p.norm()).fold(0.0, f64::max);
    let coarse_m = coarse_a.grid.resolution_m();
    let half_window_m = (max_a - min_a).max() / 2.0 + reach_b;
    let window_cells = (half_window_m / coarse_m).ceil() as i64;
    let per_rotation = (2 * window_cells + 1).pow(2) as usize;
    let angular_step = (1.0 - coarse_m * coarse_m / (2.0 * reach_b.max(coarse_m).powi(2))).acos();
    // The lookup table spans the window: bound it like one rotation of a covariance lattice.
    if per_rotation > MAX_LATTICE_POSES {
        return Err(GridAlignmentError::TooLarge { window_cells, resolution_m: coarse_m });
    }
    let sectors = (2.0 * PI / config.max_sector_rad).ceil() as usize;
    let sector = 2.0 * PI / sectors as f64;
    let search = ScanMatchConfig {
        linear_window_m: window_cells as f64 * coarse_m,
        angular_window_rad: sector / 2.0,
        angular_step_rad: Some(angular_step),
        branch_depth: branch_depth(window_cells),
        kernel_sigma_m: coarse_m,
        occupied_log_odds: config.occupied_log_odds,
        // Partial overlaps leave most points in unknown space; the decision is made below.
        min_score: 0.02,
        min_points: config.min_points.min(points_b.len()),
        max_refine_iterations: 0,
    };
    search.validate()?;
    let free_penalty =
        FreeSpacePenalty { free_log_odds: config.free_log_odds, penalty: config.contradiction_weight as f32 };
    // Branch and bound scores a small part of the lattice, so a sector may span far more poses
    // than a covariance lattice could.
    let search_options = MatchOptions {
        distance_cap_m: 0.0,
        with_covariance: false,
        free_penalty: Some(free_penalty),
        max_lattice_poses: SEARCH_LATTICE_POSES,
    };
    let mut hypotheses: Vec<(Pose2, f64, bool)> = Vec::with_capacity(sectors);
    // A sector's search starts from a bound of a share of the best mean score found so far:
    // an optimum below it can be neither the best nor a rival (rivals count from
    // `max_rival_ratio` of the best), and branch and bound then prunes most of the sector.
    let prune_share = (0.7 * config.max_rival_ratio).min(0.5);
    let mut best_mean = 0.0f64;
    for s in 0..sectors {
        let theta = wrap_angle(-PI + (s as f64 + 0.5) * sector);
        let prior = Pose2::new(centre_a.x, centre_a.y, theta);
        let search = ScanMatchConfig { min_score: search.min_score.max(prune_share * best_mean), ..search };
        match match_points(&coarse_a.grid, &points_b, &prior, None, &search, search_options) {
            Ok((m, _)) => {
                best_mean = best_mean.max(m.correlative_score);
                let pose = a_from_centred(&m.correlative_pose);
                let support = agreement_both(&coarse_a, &coarse_b, &pose, config.contradiction_weight).2;
                // An optimum on the sector's outermost rotation is the shoulder of a peak in
                // the next sector, not a peak of its own.
                let turn = wrap_angle(m.correlative_pose.theta - theta).abs();
                let interior = turn < sector / 2.0 - angular_step / 2.0;
                hypotheses.push((pose, support, interior));
            }
            Err(ScanMatchError::NoMatch { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    statistics.hypotheses = sectors;
    let Some(&(best, _, _)) = hypotheses.iter().max_by(|x, y| x.1.total_cmp(&y.1)) else {
        return refuse(GridRefusalReason::NoHypothesis, statistics);
    };

    // Refinement at full resolution around the best hypothesis.
    let fine_points: Vec<Vector2<f64>> =
        thin(&occupied_cells(b, config.occupied_log_odds), config.max_refine_points)
            .into_iter()
            .map(|p| p - centroid_b)
            .collect();
    let centred_best = best.compose(&Pose2::new(centroid_b.x, centroid_b.y, 0.0));
    let refine = ScanMatchConfig {
        linear_window_m: f64::from(config.refine_window_cells) * coarse_m,
        angular_window_rad: 2.0 * angular_step,
        angular_step_rad: None,
        branch_depth: 3,
        kernel_sigma_m: fine,
        occupied_log_odds: config.occupied_log_odds,
        min_score: 0.01,
        min_points: config.min_points.min(fine_points.len()).max(4),
        max_refine_iterations: 10,
    };
    refine.validate()?;
    let (pose, matcher_covariance) =
        match match_points(a, &fine_points, &centred_best, None, &refine, MatchOptions::FULL) {
            Ok((m, _)) => (m.world_from_sensor, m.covariance),
            Err(ScanMatchError::NoMatch { .. } | ScanMatchError::TooFewPoints { .. }) => {
                return refuse(GridRefusalReason::NoHypothesis, statistics);
            }
            Err(e) => return Err(e.into()),
        };
    let distortion = Matrix3::from_diagonal(&Vector3::new(
        config.map_distortion_sigma_m.powi(2),
        config.map_distortion_sigma_m.powi(2),
        config.map_distortion_sigma_rad.powi(2),
    ));
    let (a_from_b, covariance) = compose_with_covariance(
        &pose,
        &(matcher_covariance + distortion),
        &Pose2::new(-centroid_b.x, -centroid_b.y, 0.0),
        &Matrix3::zeros(),
    );
    let covariance = (covariance + covariance.transpose()) * 0.5;

    let (b_in_a, a_in_b, support) =
        agreement_both(&coarse_a, &coarse_b, &a_from_b, config.contradiction_weight);
    statistics.b_in_a = b_in_a;
    statistics.a_in_b = a_in_b;
    statistics.support = support;
    statistics.shared_free_cells = shared_free(&coarse_a, &coarse_b, &a_from_b);
    statistics.rival_support = hypotheses
        .iter()
        .filter(|&&(_, _, interior)| interior)
        .filter(|(h, _, _)| {
            let d = h.between(&a_from_b);
            // Compare where B's centroid lands, not B's origin (which may be far away).
            let moved = h.transform_point(&centroid_b) - a_from_b.transform_point(&centroid_b);
            moved.norm() > config.distinct_m || d.theta.abs() > config.distinct_rad
        })
        .map(|h| h.1)
        .max_by(f64::total_cmp);

    let directions = [b_in_a, a_in_b];
    let share = (b_in_a.overlap() as f64 / coarse_b.occupied.len() as f64)
        .max(a_in_b.overlap() as f64 / coarse_a.occupied.len() as f64);
    let reason = if directions.iter().any(|d| d.overlap() < config.min_overlap_cells)
        || share < config.min_overlap_share
    {
        Some(GridRefusalReason::TooLittleOverlap)
    } else if directions.iter().any(|d| d.agreement() < config.min_agreement) {
        Some(GridRefusalReason::Disagreement)
    } else if directions.iter().any(|d| d.contradiction() > config.max_contradiction) {
        Some(GridRefusalReason::Contradicted)
    } else if statistics.shared_free_cells < config.min_shared_free_cells {
        Some(GridRefusalReason::NoSharedSpace)
    } else if statistics.rival_support.is_some_and(|r| r > config.max_rival_ratio * support) {
        Some(GridRefusalReason::Ambiguous)
    } else {
        None
    };
    match reason {
        Some(reason) => refuse(reason, statistics),
        None => Ok(GridAlignmentOutcome::Aligned(GridAlignment { a_from_b, covariance, statistics })),
    }
}

/// A map max-pooled to the search resolution, and its occupied cells' centres.
struct Coarse {
    grid: OccupancyGrid,
    occupied: Vec<Vector2<f64>>,
    /// Centres of the free cells.
    free: Vec<Vector2<f64>>,
    occupied_log_odds: f32,
    free_log_odds: f32,
}

impl Coarse {
    fn new(fine: &OccupancyGrid, factor: i32, config: &GridAlignmentConfig) -> Result<Self, GridError> {
        let occupied_l = config.occupied_log_odds;
        // Per coarse cell: (largest, smallest) fine log-odds.
        let mut pooled: BTreeMap<TileIndex, Box<[(f32, f32); TILE_CELLS]>> = BTreeMap::new();
        for (index, tile) in fine.tiles() {
            for (k, &l) in tile.log_odds().iter().enumerate() {
                if l == 0.0 {
                    continue;
                }
                let cell = index.cell_at(k);
                let coarse = CellIndex::new(cell.x.div_euclid(factor), cell.y.div_euclid(factor));
                let slot = &mut pooled
                    .entry(coarse.tile())
                    .or_insert_with(|| Box::new([(0.0, 0.0); TILE_CELLS]))[coarse.index_in_tile()];
                *slot = (slot.0.max(l), slot.1.min(l));
            }
        }
        let tiles = pooled
            .into_iter()
            .map(|(index, cells)| (index, cells.map(|(max, min)| if max > occupied_l { max } else { min })));
        let config_coarse = GridConfig {
            resolution_m: fine.resolution_m() * f64::from(factor),
            log_odds_min: fine.config().log_odds_min,
            log_odds_max: fine.config().log_odds_max,
        };
        let grid = OccupancyGrid::from_tiles(config_coarse, tiles)?;
        let occupied = occupied_cells(&grid, occupied_l);
        let free = cells_where(&grid, |l| l < config.free_log_odds);
        Ok(Self { grid, occupied, free, occupied_log_odds: occupied_l, free_log_odds: config.free_log_odds })
    }

    /// How `points` (in this map's frame) fall in this map.
    fn agreement(&self, points: impl Iterator<Item = Vector2<f64>>) -> CellAgreement {
        let mut tally = CellAgreement::default();
        for p in points {
            let Ok(cell) = self.grid.cell_of(&p) else { continue };
            let near_occupied = (-1..=1).any(|dy| {
                (-1..=1).any(|dx| self.grid.log_odds(cell.offset(dx, dy)) > self.occupied_log_odds)
            });
            if near_occupied {
                tally.agreeing += 1;
            } else if self.grid.log_odds(cell) < self.free_log_odds {
                tally.contradicting += 1;
            }
        }
        tally
    }
}

/// B's cells in A and A's cells in B at `a_from_b`, and the support.
fn agreement_both(
    a: &Coarse,
    b: &Coarse,
    a_from_b: &Pose2,
    contradiction_weight: f64,
) -> (CellAgreement, CellAgreement, f64) {
    let b_in_a = a.agreement(b.occupied.iter().map(|p| a_from_b.transform_point(p)));
    let a_in_b = b.agreement(a.occupied.iter().map(|p| a_from_b.inverse_transform_point(p)));
    let support = (b_in_a.agreeing + a_in_b.agreeing) as f64
        - contradiction_weight * (b_in_a.contradicting + a_in_b.contradicting) as f64;
    (b_in_a, a_in_b, support)
}

/// Centres of the cells with log-odds above `occupied`, in tile order.
fn occupied_cells(grid: &OccupancyGrid, occupied: f32) -> Vec<Vector2<f64>> {
    cells_where(grid, |l| l > occupied)
}

/// Centres of the cells whose log-odds satisfy `keep`, in tile order.
fn cells_where(grid: &OccupancyGrid, keep: impl Fn(f32) -> bool + Copy) -> Vec<Vector2<f64>> {
    grid.tiles()
        .flat_map(|(index, tile)| {
            tile.log_odds()
                .iter()
                .enumerate()
                .filter(move |&(_, &l)| keep(l))
                .map(move |(k, _)| index.cell_at(k))
        })
        .map(|cell| grid.cell_center(cell))
        .collect()
}

/// How many of B's free cells land on free cells of A at `a_from_b`.
fn shared_free(a: &Coarse, b: &Coarse, a_from_b: &Pose2) -> usize {
    b.free
        .iter()
        .filter(|p| {
            a.grid.cell_of(&a_from_b.transform_point(p)).is_ok_and(|c| a.grid.log_odds(c) < a.free_log_odds)
        })
        .count()
}

/// At most `max` of `points`, evenly spread over the slice.
fn thin(points: &[Vector2<f64>], max: usize) -> Vec<Vector2<f64>> {
    if points.len() <= max {
        return points.to_vec();
    }
    (0..max).map(|i| points[i * points.len() / max]).collect()
}

fn mean(points: &[Vector2<f64>]) -> Vector2<f64> {
    points.iter().sum::<Vector2<f64>>() / points.len() as f64
}

fn bounds(points: &[Vector2<f64>]) -> (Vector2<f64>, Vector2<f64>) {
    points.iter().fold((Vector2::repeat(f64::INFINITY), Vector2::repeat(f64::NEG_INFINITY)), |(lo, hi), p| {
        (lo.inf(p), hi.sup(p))
    })
}

/// Pooled levels so that the coarsest search nodes are about a quarter of the window wide.
fn branch_depth(window_cells: i64) -> u32 {
    let mut depth = 0;
    while depth < 8 && (1i64 << (depth + 1)) <= window_cells / 2 {
        depth += 1;
    }
    depth
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    type Segment = (Vector2<f64>, Vector2<f64>);

    fn seg(x0: f64, y0: f64, x1: f64, y1: f64) -> Segment {
        (Vector2::new(x0, y0), Vector2::new(x1, y1))
    }

    /// A 24 m × 12 m floor with rooms, doors and a few pillars, deliberately irregular.
    fn floor() -> Vec<Segment> {
        vec![
            seg(0.0, 0.0, 24.0, 0.0),
            seg(24.0, 0.0, 24.0, 12.0),
            seg(24.0, 12.0, 0.0, 12.0),
            seg(0.0, 12.0, 0.0, 0.0),
            seg(8.0, 0.0, 8.0, 5.0),
            seg(8.0, 7.0, 8.0, 12.0),
            seg(16.0, 3.0, 16.0, 12.0),
            seg(16.0, 6.0, 20.0, 6.0),
            seg(3.0, 3.0, 5.0, 3.0),
            seg(5.0, 3.0, 5.0, 5.5),
            seg(11.0, 8.0, 13.0, 8.0),
            seg(13.0, 8.0, 13.0, 9.0),
            seg(11.0, 2.0, 11.5, 2.0),
            seg(20.0, 2.0, 22.0, 3.5),
            seg(2.0, 9.0, 4.5, 9.0),
        ]
    }

    /// Another building: a 20 m × 8 m hall with four rows of shelves and a loading bay.
    fn warehouse() -> Vec<Segment> {
        let mut walls = vec![
            seg(0.0, 0.0, 20.0, 0.0),
            seg(20.0, 0.0, 20.0, 8.0),
            seg(20.0, 8.0, 0.0, 8.0),
            seg(0.0, 8.0, 0.0, 0.0),
            seg(16.0, 5.0, 20.0, 5.0),
        ];
        for i in 0..4 {
            let x = 2.0 + 3.0 * f64::from(i);
            walls.extend([
                seg(x, 1.5, x + 1.0, 1.5),
                seg(x + 1.0, 1.5, x + 1.0, 6.0),
                seg(x + 1.0, 6.0, x, 6.0),
                seg(x, 6.0, x, 1.5),
            ]);
        }
        walls
    }

    fn distance_to_segment(p: &Vector2<f64>, (a, b): &Segment) -> f64 {
        let ab = b - a;
        let t = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
        (p - (a + ab * t)).norm()
    }

    /// The map a robot with frame `world_from_robot` would hold after exploring the world
    /// rectangle `[x0, x1] × [y0, y1]` of the walls (inside `[0, 24] × [0, 12]`): occupied
    /// within a cell of a wall, free elsewhere in the explored part, unknown outside it.
    fn robot_map(walls: &[Segment], explored: [f64; 4], world_from_robot: &Pose2) -> OccupancyGrid {
        let resolution = 0.05;
        let mut grid =
            OccupancyGrid::new(GridConfig { resolution_m: resolution, ..GridConfig::default() }).unwrap();
        let [x0, y0, x1, y1] = explored;
        let corners = [(x0, y0), (x1, y0), (x0, y1), (x1, y1)]
            .map(|(x, y)| world_from_robot.inverse_transform_point(&Vector2::new(x, y)));
        let lo = corners.iter().fold(Vector2::repeat(f64::INFINITY), |m, c| m.inf(c));
        let hi = corners.iter().fold(Vector2::repeat(f64::NEG_INFINITY), |m, c| m.sup(c));
        let (c0, c1) = (grid.cell_of(&lo).unwrap(), grid.cell_of(&hi).unwrap());
        let mut updates = Vec::new();
        for cy in c0.y..=c1.y {
            for cx in c0.x..=c1.x {
                let cell = CellIndex::new(cx, cy);
                let w = world_from_robot.transform_point(&grid.cell_center(cell));
                if !(x0..=x1).contains(&w.x) || !(y0..=y1).contains(&w.y) {
                    continue;
                }
                let d = walls.iter().map(|s| distance_to_segment(&w, s)).fold(f64::INFINITY, f64::min);
                updates.push((cell, if d <= resolution { 3.0 } else { -1.5 }));
            }
        }
        grid.add_log_odds(&updates).unwrap();
        grid
    }

    fn random_pose(rng: &mut ChaCha8Rng) -> Pose2 {
        Pose2::new(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0), rng.random_range(-PI..PI))
    }

    #[test]
    fn recovers_the_transform_of_partially_overlapping_maps() {
        let walls = floor();
        for seed in 0..10 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let (world_from_a, world_from_b) = (random_pose(&mut rng), random_pose(&mut rng));
            let a = robot_map(&walls, [0.0, 0.0, 15.0, 12.0], &world_from_a);
            let b = robot_map(&walls, [7.0, 0.0, 24.0, 12.0], &world_from_b);
            let truth = world_from_a.inverse().compose(&world_from_b);
            let outcome = align_grids(&a, &b, &GridAlignmentConfig::default()).unwrap();
            let GridAlignmentOutcome::Aligned(found) = outcome else { panic!("seed {seed}: {outcome:?}") };
            // Compare where a point in the middle of B's map lands, and the rotation.
            let middle = world_from_b.inverse_transform_point(&Vector2::new(16.0, 6.0));
            let moved = (found.a_from_b.transform_point(&middle) - truth.transform_point(&middle)).norm();
            let turned = wrap_angle(found.a_from_b.theta - truth.theta).abs();
            assert!(moved < 0.1 && turned < 0.5f64.to_radians(), "seed {seed}: {moved} m, {turned} rad off");
            let s = found.statistics;
            assert!(s.b_in_a.agreement() > 0.9 && s.a_in_b.contradiction() < 0.05, "seed {seed}: {s:?}");
            // The covariance is at least the maps' distortion floor, and positive definite.
            assert!(found.covariance[(2, 2)] >= 1f64.to_radians().powi(2) * 0.99);
            assert!(found.covariance.cholesky().is_some());
            assert_eq!(found.candidate(7).kind, CandidateKind::Grid);
        }
    }

    #[test]
    fn maps_of_different_buildings_are_refused() {
        for seed in 0..10 {
            let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
            let (world_from_a, world_from_b) = (random_pose(&mut rng), random_pose(&mut rng));
            let a = robot_map(&floor(), [0.0, 0.0, 15.0, 12.0], &world_from_a);
            let b = robot_map(&warehouse(), [0.0, 0.0, 20.0, 8.0], &world_from_b);
            let outcome = align_grids(&a, &b, &GridAlignmentConfig::default()).unwrap();
            assert!(matches!(outcome, GridAlignmentOutcome::Refused(_)), "seed {seed}: {outcome:?}");
        }
    }

    #[test]
    fn a_symmetric_room_is_ambiguous() {
        // A bare rectangle fits itself rotated by 180° exactly as well.
        let walls = vec![
            seg(0.0, 0.0, 10.0, 0.0),
            seg(10.0, 0.0, 10.0, 6.0),
            seg(10.0, 6.0, 0.0, 6.0),
            seg(0.0, 6.0, 0.0, 0.0),
        ];
        let world_from_b = Pose2::new(3.0, -2.0, 0.7);
        let a = robot_map(&walls, [0.0, 0.0, 10.0, 6.0], &Pose2::identity());
        let b = robot_map(&walls, [0.0, 0.0, 10.0, 6.0], &world_from_b);
        let outcome = align_grids(&a, &b, &GridAlignmentConfig::default()).unwrap();
        let GridAlignmentOutcome::Refused(refusal) = outcome else { panic!("{outcome:?}") };
        assert_eq!(refusal.reason, GridRefusalReason::Ambiguous, "{refusal:?}");
        assert!(refusal.statistics.rival_support.is_some());
    }

    #[test]
    fn an_empty_map_has_too_few_cells() {
        let walls = floor();
        let a = robot_map(&walls, [0.0, 0.0, 14.0, 12.0], &Pose2::identity());
        let empty = OccupancyGrid::new(GridConfig::default()).unwrap();
        let outcome = align_grids(&a, &empty, &GridAlignmentConfig::default()).unwrap();
        assert!(matches!(
            outcome,
            GridAlignmentOutcome::Refused(GridRefusal { reason: GridRefusalReason::TooFewCells, .. })
        ));
    }

    #[test]
    fn bad_input_is_an_error_naming_it() {
        let fine = OccupancyGrid::new(GridConfig::default()).unwrap();
        let other = OccupancyGrid::new(GridConfig { resolution_m: 0.1, ..GridConfig::default() }).unwrap();
        let err = align_grids(&fine, &other, &GridAlignmentConfig::default()).unwrap_err();
        assert!(matches!(err, GridAlignmentError::Resolution(_)), "{err}");
        let config = GridAlignmentConfig { search_resolution_m: 0.13, ..GridAlignmentConfig::default() };
        let err = align_grids(&fine, &fine, &config).unwrap_err();
        assert!(err.to_string().contains("integer multiple"), "{err}");
        let config = GridAlignmentConfig { min_agreement: 1.5, ..GridAlignmentConfig::default() };
        let err = align_grids(&fine, &fine, &config).unwrap_err();
        assert!(err.to_string().contains("min_agreement"), "{err}");
    }

    #[test]
    fn from_tiles_keeps_the_cells_and_refuses_non_finite_values() {
        let mut cells = [0.0f32; TILE_CELLS];
        cells[5] = 2.5;
        cells[40] = -9.0;
        let grid =
            OccupancyGrid::from_tiles(GridConfig::default(), [(TileIndex::new(-1, 2), cells)]).unwrap();
        let index = TileIndex::new(-1, 2);
        assert_eq!(grid.log_odds(index.cell_at(5)), 2.5);
        assert_eq!(grid.log_odds(index.cell_at(40)), -2.0, "clamped to log_odds_min");
        assert_eq!(grid.revision(), 1);
        cells[7] = f32::NAN;
        let err = OccupancyGrid::from_tiles(GridConfig::default(), [(index, cells)]).unwrap_err();
        assert!(err.to_string().contains("log-odds"), "{err}");
    }
}
