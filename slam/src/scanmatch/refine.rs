//! Sub-lattice refinement of a correlative match by Gauss–Newton on the interpolated lookup
//! table (the occupied-space cost of Cartographer's Ceres scan matcher, Hess et al. 2016;
//! Hector SLAM, Kohlbrecher et al. 2011, minimizes the same cost on bilinear interpolation).
//!
//! With the scan's end points `p_k` in the sensor frame and the pose `ξ = (x, y, θ)`,
//! `q_k(ξ) = R(θ) p_k + (x, y)`, the residuals are `r_k = 1 − S(q_k)` with `S` the bicubic
//! interpolation of the kernel table ([`bicubic`](super::bicubic)), and
//! `J_k = ∂r_k/∂ξ = −∇S(q_k)ᵀ [I₂ | R'(θ) p_k]`, `R'(θ) p = (−sin θ p_x − cos θ p_y,
//! cos θ p_x − sin θ p_y)`. Each step solves `(JᵀJ) δ = −Jᵀr`, halving the step until the cost
//! `Σ r_k²` decreases, and stays within a box around the start: the correlative search has
//! already located the optimum on its lattice, and cannot tell apart poses closer than one
//! lattice step, so that is where the refinement may move (it also keeps a degenerate
//! direction — a corridor's axis — from drifting).

use super::bicubic::interpolate;
use crate::grid::Raster;
use nalgebra::{Matrix3, RowVector3, Vector2, Vector3};

/// The residual `1 − S(q)` of one end point and its Jacobian in `(x, y, θ)`.
#[cfg(test)]
fn residual(
    table: &Raster<f32>,
    resolution_m: f64,
    point_in_sensor: &Vector2<f64>,
    pose: &Vector3<f64>,
) -> (f64, RowVector3<f64>) {
    residual_rotated(table, resolution_m, point_in_sensor, pose, pose[2].sin_cos())
}

/// The residual `1 − S(q)` of one end point and its Jacobian in `(x, y, θ)`, with
/// `(sin θ, cos θ)` computed once per pose by the caller.
fn residual_rotated(
    table: &Raster<f32>,
    resolution_m: f64,
    point_in_sensor: &Vector2<f64>,
    pose: &Vector3<f64>,
    (s, c): (f64, f64),
) -> (f64, RowVector3<f64>) {
    let (px, py) = (point_in_sensor.x, point_in_sensor.y);
    let q = Vector2::new(pose[0] + c * px - s * py, pose[1] + s * px + c * py);
    let (value, gradient) = interpolate(table, resolution_m, &q);
    let dq_dtheta = Vector2::new(-s * px - c * py, c * px - s * py);
    (1.0 - value, -RowVector3::new(gradient.x, gradient.y, gradient.dot(&dq_dtheta)))
}

/// The normal equations at one pose.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Linearization {
    /// `Σ r_k²`.
    pub cost: f64,
    /// `Σ J_kᵀ J_k`.
    pub information: Matrix3<f64>,
    /// `Σ J_kᵀ r_k`.
    pub gradient: Vector3<f64>,
    /// `Σ S(q_k)`.
    pub total_value: f64,
}

pub(crate) fn linearize(
    table: &Raster<f32>,
    resolution_m: f64,
    points_in_sensor: &[Vector2<f64>],
    pose: &Vector3<f64>,
) -> Linearization {
    let mut out = Linearization {
        cost: 0.0,
        information: Matrix3::zeros(),
        gradient: Vector3::zeros(),
        total_value: 0.0,
    };
    let rotation = pose[2].sin_cos();
    for p in points_in_sensor {
        let (r, j) = residual_rotated(table, resolution_m, p, pose, rotation);
        out.cost += r * r;
        out.information += j.transpose() * j;
        out.gradient += j.transpose() * r;
        out.total_value += 1.0 - r;
    }
    out
}

/// The refined pose (θ not wrapped), its linearization, and the iterations taken.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Refined {
    pub pose: Vector3<f64>,
    pub at_pose: Linearization,
    pub iterations: u32,
}

/// Gauss–Newton from `start`, confined to `start ± half_box`.
pub(crate) fn gauss_newton(
    table: &Raster<f32>,
    resolution_m: f64,
    points_in_sensor: &[Vector2<f64>],
    start: Vector3<f64>,
    half_box: Vector3<f64>,
    max_iterations: u32,
) -> Refined {
    let clamp_to_box = |v: Vector3<f64>| {
        v.zip_zip_map(&(start - half_box), &(start + half_box), |x, lo, hi| x.clamp(lo, hi))
    };
    let mut pose = start;
    let mut at_pose = linearize(table, resolution_m, points_in_sensor, &pose);
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        // A relative ridge of 1e-9 only guards exactly singular systems (no points on one axis).
        let ridge = 1e-9 * at_pose.information.trace().max(f64::MIN_POSITIVE);
        let Some(cholesky) = (at_pose.information + Matrix3::identity() * ridge).cholesky() else { break };
        let step = -cholesky.solve(&at_pose.gradient);
        let mut accepted = None;
        let mut scale = 1.0;
        for _ in 0..6 {
            let candidate = clamp_to_box(pose + step * scale);
            let at_candidate = linearize(table, resolution_m, points_in_sensor, &candidate);
            if at_candidate.cost < at_pose.cost {
                accepted = Some((candidate, at_candidate));
                break;
            }
            scale *= 0.5;
        }
        let Some((candidate, at_candidate)) = accepted else { break };
        let moved = (candidate - pose).component_div(&half_box).abs().max();
        pose = candidate;
        at_pose = at_candidate;
        // Converged once a step moves less than 1% of a lattice step (0.5 mm at 5 cm): far
        // below what a map of that resolution can tell apart. Gauss–Newton converges only
        // linearly here (the residuals do not vanish at the optimum), so a tighter test would
        // spend iterations on digits that carry no information.
        if moved < 1e-2 {
            break;
        }
    }
    Refined { pose, at_pose, iterations }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{CellIndex, CellRect, cell_center};
    use crate::numdiff::{assert_jacobian_close, numerical_jacobian};
    use nalgebra::Vector1;

    const RES: f64 = 0.05;

    /// A kernel table of two perpendicular walls (x = 0.5 m and y = −0.3 m).
    fn walls() -> Raster<f32> {
        let rect = CellRect::spanning(CellIndex::new(-40, -40), CellIndex::new(40, 40));
        let mut raster = Raster::filled(rect, 0.0).unwrap();
        for (value, cell) in raster.values_mut().iter_mut().zip(rect.cells()) {
            let c = cell_center(cell, RES);
            let d = (c.x - 0.5).abs().min((c.y + 0.3).abs());
            *value = (-(d * d) / (2.0 * 0.05f64.powi(2))).exp() as f32;
        }
        raster
    }

    #[test]
    fn residual_jacobian_matches_finite_differences() {
        let table = walls();
        let poses =
            [Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.013, -0.021, 0.3), Vector3::new(-0.04, 0.03, -2.9)];
        let points = [Vector2::new(0.51, 0.2), Vector2::new(-0.1, -0.33), Vector2::new(0.3, 0.4)];
        for pose in &poses {
            for p in &points {
                let (_, analytic) = residual(&table, RES, p, pose);
                let numeric = numerical_jacobian(
                    |x: &Vector3<f64>| Vector1::new(residual(&table, RES, p, x).0),
                    pose,
                    1e-7,
                    |d| d,
                );
                assert_jacobian_close(&analytic, &numeric, 1e-5, "scan-match residual");
            }
        }
    }

    #[test]
    fn gauss_newton_reaches_the_continuous_optimum_within_the_box() {
        let table = walls();
        // End points on both walls as seen from the true pose (0.02, −0.01, 0.01).
        let truth = Vector3::<f64>::new(0.02, -0.01, 0.01);
        let (s, c) = truth[2].sin_cos();
        let to_sensor = |w: Vector2<f64>| {
            let d = w - Vector2::new(truth[0], truth[1]);
            Vector2::new(c * d.x + s * d.y, -s * d.x + c * d.y)
        };
        let mut points: Vec<_> = (-8..8).map(|k| to_sensor(Vector2::new(0.5, 0.05 * f64::from(k)))).collect();
        points.extend((-8..8).map(|k| to_sensor(Vector2::new(0.05 * f64::from(k), -0.3))));
        let start = Vector3::zeros();
        let refined = gauss_newton(&table, RES, &points, start, Vector3::new(RES, RES, 0.02), 20);
        let error = refined.pose - truth;
        // The table is sampled at cell centres, so the optimum is only as exact as bicubic
        // interpolation of a Gaussian sampled at 1σ spacing: a few mm, well below a cell.
        assert!(error.fixed_rows::<2>(0).norm() < 0.1 * RES, "error {error}");
        assert!(error[2].abs() < 0.002, "error {error}");
        assert!(refined.at_pose.cost < linearize(&table, RES, &points, &start).cost);
        // A box that excludes the optimum holds the pose at its edge.
        let tight = gauss_newton(&table, RES, &points, start, Vector3::new(0.005, 0.005, 0.002), 20);
        assert!((tight.pose - start).abs().max() <= 0.005 + 1e-15);
        assert!((tight.pose[0] - 0.005).abs() < 1e-12, "x pinned to the box edge: {}", tight.pose);
    }
}
