//! Bicubic (Catmull–Rom) interpolation of a raster and its gradient: a C¹ surface through
//! the cell-centre samples, so that Gauss–Newton sees continuous derivatives (the role of
//! Ceres' `BiCubicInterpolator` in Cartographer's scan matcher).
//!
//! The kernel is Keys' cubic convolution with `a = −½` (R. Keys, "Cubic convolution
//! interpolation for digital image processing", IEEE Trans. ASSP 29(6), 1981): along one axis,
//! with samples `f₋₁, f₀, f₁, f₂` around `t ∈ [0, 1)`,
//! `f(t) = ½[(−t³ + 2t² − t) f₋₁ + (3t³ − 5t² + 2) f₀ + (−3t³ + 4t² + t) f₁ + (t³ − t²) f₂]`,
//! which reproduces quadratics exactly. Samples beyond the raster repeat its edge.

use crate::grid::Raster;
use nalgebra::Vector2;

/// Keys weights and their derivatives in `t` for samples −1, 0, 1, 2.
fn weights(t: f64) -> ([f64; 4], [f64; 4]) {
    let (t2, t3) = (t * t, t * t * t);
    let w = [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ];
    let dw = [
        0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
        0.5 * (9.0 * t2 - 10.0 * t),
        0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
        0.5 * (3.0 * t2 - 2.0 * t),
    ];
    (w, dw)
}

/// The interpolated value at `point_in_world` and its gradient [1/m], for a raster whose cell
/// `c` holds the sample at the cell's centre, `(c + ½) · resolution_m`.
pub(crate) fn interpolate(
    raster: &Raster<f32>,
    resolution_m: f64,
    point_in_world: &Vector2<f64>,
) -> (f64, Vector2<f64>) {
    let rect = raster.rect();
    let (w, h) = (rect.width() as i64, rect.height() as i64);
    // Continuous sample coordinates: sample i sits at u = i.
    let u = point_in_world.x / resolution_m - f64::from(rect.min.x) - 0.5;
    let v = point_in_world.y / resolution_m - f64::from(rect.min.y) - 0.5;
    let (u0, v0) = (u.floor(), v.floor());
    let (wx, dwx) = weights(u - u0);
    let (wy, dwy) = weights(v - v0);
    let (u0, v0) = (u0 as i64, v0 as i64);
    let values = raster.values();
    let (mut value, mut du, mut dv) = (0.0, 0.0, 0.0);
    if u0 >= 1 && v0 >= 1 && u0 + 2 < w && v0 + 2 < h {
        // Inside: no sample to clamp (the same sums as below, in the same order).
        let (w, base) = (w as usize, (u0 - 1) as usize);
        for (j, (&wyj, &dwyj)) in wy.iter().zip(&dwy).enumerate() {
            let row = &values[(v0 as usize + j - 1) * w + base..][..4];
            let (mut along, mut d_along) = (0.0, 0.0);
            for ((&wxi, &dwxi), &f) in wx.iter().zip(&dwx).zip(row) {
                let f = f64::from(f);
                along += wxi * f;
                d_along += dwxi * f;
            }
            value += wyj * along;
            du += wyj * d_along;
            dv += dwyj * along;
        }
        return (value, Vector2::new(du, dv) / resolution_m);
    }
    for (j, (&wyj, &dwyj)) in wy.iter().zip(&dwy).enumerate() {
        let row = (v0 + j as i64 - 1).clamp(0, h - 1) * w;
        let (mut along, mut d_along) = (0.0, 0.0);
        for (i, (&wxi, &dwxi)) in wx.iter().zip(&dwx).enumerate() {
            let col = (u0 + i as i64 - 1).clamp(0, w - 1);
            let f = f64::from(values[(row + col) as usize]);
            along += wxi * f;
            d_along += dwxi * f;
        }
        value += wyj * along;
        du += wyj * d_along;
        dv += dwyj * along;
    }
    (value, Vector2::new(du, dv) / resolution_m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::{CellIndex, CellRect, cell_center};
    use crate::numdiff::{assert_jacobian_close, numerical_jacobian};
    use nalgebra::{Vector1, Vector2};

    const RES: f64 = 0.05;

    fn sampled(f: impl Fn(&Vector2<f64>) -> f64) -> Raster<f32> {
        let rect = CellRect::spanning(CellIndex::new(-12, -7), CellIndex::new(9, 11));
        let mut raster = Raster::filled(rect, 0.0).unwrap();
        for (value, cell) in raster.values_mut().iter_mut().zip(rect.cells()) {
            *value = f(&cell_center(cell, RES)) as f32;
        }
        raster
    }

    #[test]
    fn reproduces_samples_and_quadratics() {
        // A quadratic in x and y, in units where one cell is 1 (f32 samples stay exact).
        let quadratic = |p: &Vector2<f64>| {
            let (x, y) = (p.x / RES, p.y / RES);
            0.25 * x * x - 0.5 * x * y + y * y + 2.0 * x - 3.0
        };
        let raster = sampled(quadratic);
        for cell in CellRect::spanning(CellIndex::new(-10, -5), CellIndex::new(7, 9)).cells() {
            let at_center = interpolate(&raster, RES, &cell_center(cell, RES)).0;
            assert!((at_center - f64::from(raster.get(cell).unwrap())).abs() < 1e-9);
            // Off-centre, away from the edges, the quadratic is reproduced.
            let p = cell_center(cell, RES) + Vector2::new(0.37, -0.21) * RES;
            let (value, gradient) = interpolate(&raster, RES, &p);
            assert!((value - quadratic(&p)).abs() < 1e-9, "{cell:?}: {value} vs {}", quadratic(&p));
            let (x, y) = (p.x / RES, p.y / RES);
            let exact = Vector2::new(0.5 * x - 0.5 * y + 2.0, -0.5 * x + 2.0 * y) / RES;
            assert!((gradient - exact).norm() < 1e-6 * exact.norm().max(1.0));
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let raster =
            sampled(|p| (-(p - Vector2::new(0.07, 0.12)).norm_squared() / (2.0 * 0.05f64.powi(2))).exp());
        for p in [Vector2::new(0.081, 0.093), Vector2::new(-0.2, 0.31), Vector2::new(0.0133, -0.0071)] {
            let (_, gradient) = interpolate(&raster, RES, &p);
            let numeric = numerical_jacobian(
                |q: &Vector2<f64>| Vector1::new(interpolate(&raster, RES, q).0),
                &p,
                1e-7,
                |d| d,
            );
            assert_jacobian_close(&gradient.transpose(), &numeric, 1e-5, "bicubic gradient");
        }
    }
}
