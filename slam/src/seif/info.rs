//! Block-sparse storage of the SEIF information form: the information matrix `Ω`, the
//! information vector `ξ = Ωμ` and the (approximate) mean `μ`, over the robot pose (3-vector
//! `[x m, y m, θ rad]`) and landmarks (2-vectors `[x m, y m]`), all in the map frame.
//!
//! Layout (Thrun et al., "Simultaneous Localization and Mapping with Sparse Extended
//! Information Filters", IJRR 23(7–8), 2004 — the "web of landmarks"):
//! - the robot block `Ω_xx` (3×3) and `ξ_x`;
//! - per landmark `j` (dense index): `Ω_jj` (2×2), `ξ_j`, `μ_j`, the robot link `Ω_xj` (3×2)
//!   present only while `j` is *active*, and an adjacency list of landmark–landmark blocks
//!   `Ω_jl` (2×2, `l ≠ j`), each stored at both ends (`Ω_lj = Ω_jlᵀ`).
//!
//! Every operation here touches only the blocks it names, so its cost depends on the number of
//! active landmarks and on adjacency-list lengths, never on the map size `N` — except the
//! explicitly whole-map ones ([`InformationForm::mul`], [`InformationForm::dense`]).

use crate::estimator::LandmarkId;
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Matrix3x2, SMatrix, Vector2, Vector3};

/// One off-diagonal landmark–landmark block `Ω_{self,other}` (2×2).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Link {
    /// Dense index of the other landmark.
    pub other: usize,
    /// `Ω_{self,other}`; the other end stores its transpose.
    pub block: Matrix2<f64>,
}

/// The information-form record of one landmark.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Landmark {
    /// External id.
    pub id: LandmarkId,
    /// Information vector block `ξ_j`.
    pub xi: Vector2<f64>,
    /// Diagonal information block `Ω_jj`.
    pub omega: Matrix2<f64>,
    /// Landmark–landmark blocks `Ω_jl`, `l ≠ j`, sorted by `l` (binary search).
    pub links: Vec<Link>,
    /// Robot–landmark block `Ω_xj` (3×2): `Some` exactly while the landmark is active.
    pub robot_link: Option<Matrix3x2<f64>>,
    /// Update counter value of the last update that observed this landmark (recency order
    /// for deactivation).
    pub last_observed: u64,
    /// Whether the landmark was observed since the last `take_changed`.
    pub changed: bool,
}

impl Landmark {
    /// A landmark that enters with zero information.
    pub fn new(id: LandmarkId) -> Self {
        Self {
            id,
            xi: Vector2::zeros(),
            omega: Matrix2::zeros(),
            links: Vec::new(),
            robot_link: None,
            last_observed: 0,
            changed: false,
        }
    }
}

/// `C` right-hand sides (or solutions) laid out block by block like the state.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct BlockVec<const C: usize> {
    /// Robot rows (3×C).
    pub robot: SMatrix<f64, 3, C>,
    /// Landmark rows (2×C per landmark, by dense index).
    pub landmarks: Vec<SMatrix<f64, 2, C>>,
}

impl<const C: usize> BlockVec<C> {
    /// All zeros for `n_landmarks` landmarks.
    pub fn zeros(n_landmarks: usize) -> Self {
        Self { robot: SMatrix::zeros(), landmarks: vec![SMatrix::zeros(); n_landmarks] }
    }

    /// Column-wise dot products `Σ_rows self ∘ other`.
    pub fn col_dot(&self, other: &Self) -> [f64; C] {
        let mut out = [0.0; C];
        let mut add = |a: &[f64], b: &[f64], rows: usize| {
            for (c, o) in out.iter_mut().enumerate() {
                for r in 0..rows {
                    *o += a[c * rows + r] * b[c * rows + r];
                }
            }
        };
        add(self.robot.as_slice(), other.robot.as_slice(), 3);
        for (a, b) in self.landmarks.iter().zip(&other.landmarks) {
            add(a.as_slice(), b.as_slice(), 2);
        }
        out
    }

    /// `self += other · diag(scale)` (column `c` of `other` scaled by `scale[c]`).
    pub fn add_scaled(&mut self, other: &Self, scale: &[f64; C]) {
        add_scaled_block(&mut self.robot, &other.robot, scale);
        for (a, b) in self.landmarks.iter_mut().zip(&other.landmarks) {
            add_scaled_block(a, b, scale);
        }
    }

    /// `self = other + self · diag(scale)` (the CG search-direction update `p = z + βp`).
    pub fn scale_and_add(&mut self, scale: &[f64; C], other: &Self) {
        scale_then_add_block(&mut self.robot, scale, &other.robot);
        for (a, b) in self.landmarks.iter_mut().zip(&other.landmarks) {
            scale_then_add_block(a, scale, b);
        }
    }

    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.robot.iter().all(|v| v.is_finite())
            && self.landmarks.iter().all(|b| b.iter().all(|v| v.is_finite()))
    }
}

fn add_scaled_block<const R: usize, const C: usize>(
    a: &mut SMatrix<f64, R, C>,
    b: &SMatrix<f64, R, C>,
    scale: &[f64; C],
) {
    for c in 0..C {
        for r in 0..R {
            a[(r, c)] += b[(r, c)] * scale[c];
        }
    }
}

fn scale_then_add_block<const R: usize, const C: usize>(
    a: &mut SMatrix<f64, R, C>,
    scale: &[f64; C],
    b: &SMatrix<f64, R, C>,
) {
    for c in 0..C {
        for r in 0..R {
            a[(r, c)] = b[(r, c)] + a[(r, c)] * scale[c];
        }
    }
}

/// Before-images of off-diagonal blocks: `(i, j, previous Ω_ij or None if it was absent)`.
pub(crate) type LinkLog = Vec<(usize, usize, Option<Matrix2<f64>>)>;

/// The SEIF state in information form.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct InformationForm {
    /// `Ω_xx` (3×3).
    pub robot_omega: Matrix3<f64>,
    /// `ξ_x`.
    pub robot_xi: Vector3<f64>,
    /// `μ_x = [x m, y m, θ rad]`; θ is kept in `[-π, π)` by shifting `ξ` with it.
    pub robot_mean: Vector3<f64>,
    /// Landmarks by dense index.
    pub landmarks: Vec<Landmark>,
    /// Landmark means `μ_j` [m] by dense index (approximate unless recovered exactly), kept
    /// apart from the records so that relaxation, which reads the means of all neighbours,
    /// touches one compact array.
    pub means: Vec<Vector2<f64>>,
    /// Dense indices of the active landmarks (those with a robot link), in activation order.
    pub active: Vec<usize>,
    /// When `Some`, every change of an off-diagonal block by [`Self::add_to_pair`] records
    /// `(i, j, previous Ω_ij or None if absent)` here, for undoing an update.
    pub link_log: Option<LinkLog>,
}

impl InformationForm {
    /// A map with no landmarks and the robot prior `N(μ_x, Ω_xx⁻¹)`.
    pub fn new(robot_mean: Vector3<f64>, robot_omega: Matrix3<f64>) -> Self {
        Self {
            robot_omega,
            robot_xi: robot_omega * robot_mean,
            robot_mean,
            landmarks: Vec::new(),
            means: Vec::new(),
            active: Vec::new(),
            link_log: None,
        }
    }

    /// Appends a landmark with zero information at `mean_m`; returns its dense index.
    pub fn push_landmark(&mut self, id: LandmarkId, mean_m: Vector2<f64>) -> usize {
        self.landmarks.push(Landmark::new(id));
        self.means.push(mean_m);
        self.landmarks.len() - 1
    }

    /// `Ω_ij` for two landmarks (`Ω_ii` when `i == j`), zero when not linked.
    /// Cost: O(log deg(i)).
    pub fn pair(&self, i: usize, j: usize) -> Matrix2<f64> {
        if i == j {
            return self.landmarks[i].omega;
        }
        let links = &self.landmarks[i].links;
        links.binary_search_by_key(&j, |l| l.other).map_or(Matrix2::zeros(), |p| links[p].block)
    }

    /// `Ω_ij += delta` (and `Ω_ji += deltaᵀ`), creating the link if absent; for `i == j`
    /// adds to the diagonal block. Cost: O(log deg) to find, O(deg) to insert a new link.
    pub fn add_to_pair(&mut self, i: usize, j: usize, delta: &Matrix2<f64>) {
        if i == j {
            self.landmarks[i].omega += delta;
            return;
        }
        let previous = Self::add_link(&mut self.landmarks[i].links, j, delta);
        Self::add_link(&mut self.landmarks[j].links, i, &delta.transpose());
        if let Some(log) = &mut self.link_log {
            log.push((i, j, previous));
        }
    }

    /// Adds `delta` to the link to `other` in a sorted list; returns the previous block.
    fn add_link(links: &mut Vec<Link>, other: usize, delta: &Matrix2<f64>) -> Option<Matrix2<f64>> {
        match links.binary_search_by_key(&other, |l| l.other) {
            Ok(p) => {
                let previous = links[p].block;
                links[p].block += delta;
                Some(previous)
            }
            Err(p) => {
                links.insert(p, Link { other, block: *delta });
                None
            }
        }
    }

    /// Sets `Ω_ij` (and `Ω_ji`) back to `previous`, removing the link when it was absent.
    pub fn restore_pair(&mut self, i: usize, j: usize, previous: Option<Matrix2<f64>>) {
        for (a, b, block) in [(i, j, previous), (j, i, previous.map(|m| m.transpose()))] {
            let links = &mut self.landmarks[a].links;
            if let Ok(p) = links.binary_search_by_key(&b, |l| l.other) {
                match block {
                    Some(m) => links[p].block = m,
                    None => {
                        links.remove(p);
                    }
                }
            }
        }
    }

    /// `y = Ω x` for `C` columns at once. Cost: O(nnz(Ω)·C) — whole map.
    pub fn mul<const C: usize>(&self, x: &BlockVec<C>, y: &mut BlockVec<C>) {
        let mut robot = self.robot_omega * x.robot;
        for &j in &self.active {
            if let Some(link) = &self.landmarks[j].robot_link {
                robot += link * x.landmarks[j];
            }
        }
        y.robot = robot;
        for ((yj, lm), xj) in y.landmarks.iter_mut().zip(&self.landmarks).zip(&x.landmarks) {
            let mut acc = lm.omega * xj;
            for link in &lm.links {
                acc += link.block * x.landmarks[link.other];
            }
            if let Some(robot_link) = &lm.robot_link {
                acc += robot_link.transpose() * x.robot;
            }
            *yj = acc;
        }
    }

    /// One block Gauss–Seidel (coordinate-ascent) step on the robot:
    /// `μ_x = Ω_xx⁻¹ (ξ_x − Σ_{j active} Ω_xj μ_j)` (Thrun et al. 2004, amortized
    /// approximate map recovery; the tutorial's `μ_i = H_ii⁻¹[...]`). Skipped (mean kept) if
    /// the result would not be finite.
    pub fn relax_robot(&mut self) {
        let mut rhs = self.robot_xi;
        for &j in &self.active {
            if let Some(link) = &self.landmarks[j].robot_link {
                rhs -= link * self.means[j];
            }
        }
        if let Some(chol) = self.robot_omega.cholesky() {
            let mean = chol.solve(&rhs);
            if mean.iter().all(|v| v.is_finite()) {
                self.robot_mean = mean;
            }
        }
    }

    /// One block Gauss–Seidel step on landmark `j`:
    /// `μ_j = Ω_jj⁻¹ (ξ_j − Ω_xjᵀ μ_x − Σ_{l ≠ j} Ω_jl μ_l)`. Returns the previous mean.
    pub fn relax_landmark(&mut self, j: usize) -> Vector2<f64> {
        let lm = &self.landmarks[j];
        let old = self.means[j];
        let mut rhs = lm.xi;
        if let Some(link) = &lm.robot_link {
            rhs -= link.transpose() * self.robot_mean;
        }
        for link in &lm.links {
            rhs -= link.block * self.means[link.other];
        }
        if let Some(inv) = lm.omega.try_inverse() {
            let mean = inv * rhs;
            if mean.iter().all(|v| v.is_finite()) {
                self.means[j] = mean;
            }
        }
        old
    }

    /// `θ ← wrap(θ)` without changing the distribution: shifting `μ_θ` by `s` is the exact
    /// reparametrization `ξ ← ξ + Ω e_θ s` (only the robot column of `Ω` is non-zero on the
    /// robot and active blocks, so this costs O(k)).
    pub fn wrap_heading(&mut self) {
        let theta = self.robot_mean[2];
        let shift = crate::geometry::wrap_angle(theta) - theta;
        if shift == 0.0 || !shift.is_finite() {
            return;
        }
        self.robot_mean[2] += shift;
        self.robot_xi += self.robot_omega.column(2) * shift;
        for &j in &self.active {
            let lm = &mut self.landmarks[j];
            if let Some(link) = &lm.robot_link {
                // Ω_{jθ} = (row θ of Ω_xj)ᵀ.
                lm.xi += link.row(2).transpose() * shift;
            }
        }
    }

    /// The dense `(Ω, ξ, μ)` with the robot first and landmarks by dense index.
    /// O(N²) memory: for tests and debugging only.
    pub fn dense(&self) -> (DMatrix<f64>, DVector<f64>, DVector<f64>) {
        let n = 3 + 2 * self.landmarks.len();
        let mut omega = DMatrix::zeros(n, n);
        let mut xi = DVector::zeros(n);
        let mut mean = DVector::zeros(n);
        omega.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.robot_omega);
        xi.fixed_rows_mut::<3>(0).copy_from(&self.robot_xi);
        mean.fixed_rows_mut::<3>(0).copy_from(&self.robot_mean);
        for (j, lm) in self.landmarks.iter().enumerate() {
            let o = 3 + 2 * j;
            omega.fixed_view_mut::<2, 2>(o, o).copy_from(&lm.omega);
            xi.fixed_rows_mut::<2>(o).copy_from(&lm.xi);
            mean.fixed_rows_mut::<2>(o).copy_from(&self.means[j]);
            if let Some(link) = &lm.robot_link {
                omega.fixed_view_mut::<3, 2>(0, o).copy_from(link);
                omega.fixed_view_mut::<2, 3>(o, 0).copy_from(&link.transpose());
            }
            for link in &lm.links {
                omega.fixed_view_mut::<2, 2>(o, 3 + 2 * link.other).copy_from(&link.block);
            }
        }
        (omega, xi, mean)
    }
}
