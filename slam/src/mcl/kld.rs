//! The KLD-sampling sample-size bound and the pose bins it counts (Fox, "Adapting the sample
//! size in particle filters through KLD-sampling", IJRR 22(12), 2003; Probabilistic Robotics
//! Table 8.4; the paper is in `../shared/seeds/003_*.txt`).
//!
//! If the true posterior is a discrete distribution over `k` bins, then with probability
//! `1 − δ` the Kullback-Leibler divergence between the maximum-likelihood estimate from `n`
//! samples and the truth is below `ε` once `n ≥ χ²_{k−1, 1−δ} / (2ε)`. The χ² quantile is
//! approximated after Wilson and Hilferty (1931), with `z_{1−δ}` the upper standard-normal
//! quantile:
//!
//! `n ≥ (k − 1) / (2ε) · (1 − 2 / (9(k − 1)) + √(2 / (9(k − 1))) · z_{1−δ})³`.

use crate::geometry::{Pose2, wrap_angle};

/// The KLD bound for `k` occupied bins (0 for `k ≤ 1`, where one bin needs no samples to be
/// estimated exactly), rounded up.
pub fn kld_sample_bound(k: usize, epsilon: f64, z_upper: f64) -> usize {
    if k <= 1 {
        return 0;
    }
    let dof = (k - 1) as f64;
    let a = 2.0 / (9.0 * dof);
    let cube = (1.0 - a + a.sqrt() * z_upper).powi(3);
    let n = (dof / (2.0 * epsilon) * cube).ceil();
    // Saturate instead of overflowing; callers clamp to `max_particles` anyway.
    if n >= usize::MAX as f64 { usize::MAX } else { n as usize }
}

/// The bin of `pose` for bin sides `[x m, y m, θ rad]`; θ is wrapped to `[−π, π)` first, so
/// that headings one turn apart share a bin.
pub fn pose_bin(pose: &Pose2, bin_size: &[f64; 3]) -> (i64, i64, i64) {
    let index = |v: f64, side: f64| (v / side).floor() as i64;
    (index(pose.x, bin_size[0]), index(pose.y, bin_size[1]), index(wrap_angle(pose.theta), bin_size[2]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bound_matches_the_chi_square_quantile() {
        // χ²_{k−1, 0.99} from tables: 9 dof → 21.666, 99 dof → 134.642. Wilson-Hilferty is
        // within 0.5 % of these; the bound is the quantile / (2ε).
        let eps = 0.05;
        for (k, chi2) in [(10, 21.666), (100, 134.642)] {
            let n = kld_sample_bound(k, eps, 2.326) as f64;
            let exact = chi2 / (2.0 * eps);
            assert!((n - exact).abs() / exact < 0.005, "k = {k}: {n} vs {exact}");
        }
        assert_eq!(kld_sample_bound(0, eps, 2.33), 0);
        assert_eq!(kld_sample_bound(1, eps, 2.33), 0);
        // Monotone in k.
        assert!(kld_sample_bound(3, eps, 2.33) < kld_sample_bound(4, eps, 2.33));
    }

    #[test]
    fn bins_wrap_heading() {
        let size = [0.5, 0.5, 10f64.to_radians()];
        let a = pose_bin(&Pose2::new(0.26, -0.01, 0.1), &size);
        assert_eq!(a, (0, -1, 0));
        let turned = pose_bin(&Pose2::new(0.26, -0.01, 0.1 + 2.0 * std::f64::consts::PI), &size);
        assert_eq!(a, turned);
    }
}
