//! Central finite differences, used to check every analytic Jacobian in this crate.

use nalgebra::{SMatrix, SVector};

/// Central-difference Jacobian of `f` at `x` with step `h`: column `j` is
/// `(f(x + h e_j) − f(x − h e_j)) / 2h`. `wrap` is applied to each output difference so that
/// angle outputs can be compared across the ±π seam (pass `|d| d` when nothing wraps).
pub fn numerical_jacobian<const R: usize, const C: usize>(
    f: impl Fn(&SVector<f64, C>) -> SVector<f64, R>,
    x: &SVector<f64, C>,
    h: f64,
    wrap: impl Fn(SVector<f64, R>) -> SVector<f64, R>,
) -> SMatrix<f64, R, C> {
    let mut jacobian = SMatrix::<f64, R, C>::zeros();
    for j in 0..C {
        let mut plus = *x;
        let mut minus = *x;
        plus[j] += h;
        minus[j] -= h;
        let diff = wrap(f(&plus) - f(&minus));
        jacobian.set_column(j, &(diff / (2.0 * h)));
    }
    jacobian
}

/// Asserts that two Jacobians agree to `tol` in max-abs-norm, with a readable message.
#[track_caller]
pub fn assert_jacobian_close<const R: usize, const C: usize>(
    analytic: &SMatrix<f64, R, C>,
    numeric: &SMatrix<f64, R, C>,
    tol: f64,
    what: &str,
) {
    let err = (analytic - numeric).abs().max();
    assert!(
        err <= tol,
        "{what}: analytic vs numeric Jacobian differ by {err:e}\nanalytic = {analytic}\nnumeric = {numeric}"
    );
}
