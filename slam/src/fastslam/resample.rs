//! Importance weights in log space, the effective sample size, and low-variance (systematic)
//! resampling.
//!
//! Sources: Thrun, Burgard, Fox, *Probabilistic Robotics* Table 4.4 ("Low_variance_sampler")
//! and §4.3.4 (resample only when the weight variance is high); the effective sample size
//! `N_eff = 1 / Σ wᵢ²` of normalized weights (Kong, Liu, Wong 1994; used as the resampling
//! trigger for Rao-Blackwellized SLAM by Grisetti, Stachniss, Burgard, "Improved techniques
//! for grid mapping with Rao-Blackwellized particle filters", IEEE T-RO 2007, §IV — the CSE-571
//! notes in `../shared/seeds/003_*.txt`: "Avoid particle depletion (re-sample only when
//! needed)").

/// Turns log-weights into normalized weights, `wᵢ = exp(ℓᵢ − max ℓ) / Σⱼ exp(ℓⱼ − max ℓ)`.
///
/// Subtracting the maximum first means the largest term is exactly 1, so the sum cannot
/// underflow to 0 however negative the log-weights are (a few accurate measurements easily
/// produce log-likelihood differences of thousands). Returns `None` if no log-weight is finite
/// or any is NaN; `−∞` entries get weight 0.
pub fn normalize_log_weights(log_weights: &[f64], out: &mut Vec<f64>) -> Option<()> {
    out.clear();
    if log_weights.iter().any(|l| l.is_nan()) {
        return None;
    }
    let max = log_weights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return None;
    }
    out.extend(log_weights.iter().map(|&l| (l - max).exp()));
    let sum: f64 = out.iter().sum();
    out.iter_mut().for_each(|w| *w /= sum);
    Some(())
}

/// Effective sample size `1 / Σ wᵢ²` of normalized weights: `M` for uniform weights, 1 when
/// one particle carries all the weight.
pub fn effective_sample_size(weights: &[f64]) -> f64 {
    1.0 / weights.iter().map(|w| w * w).sum::<f64>()
}

/// Low-variance (systematic) resampling: with `M = weights.len()` and one uniform draw
/// `u0 ∈ [0, 1/M)`, selects index `i` for every pointer `u0 + k/M` (`k = 0..M`) that falls in
/// `[cᵢ₋₁, cᵢ)`, `cᵢ = w₀ + … + wᵢ` (Probabilistic Robotics Table 4.4). The output is sorted.
///
/// Because the pointers are exactly `1/M` apart, index `i` is selected either `⌊M wᵢ⌋` or
/// `⌈M wᵢ⌉` times — the minimum possible variance — and a particle with `wᵢ ≥ 1/M` always
/// survives. `weights` must be normalized; rounding in their sum is absorbed by the last index.
pub fn systematic_resample(weights: &[f64], u0: f64, out: &mut Vec<usize>) {
    out.clear();
    let m = weights.len();
    if m == 0 {
        return;
    }
    let step = 1.0 / m as f64;
    let mut cumulative = weights[0];
    let mut i = 0;
    for k in 0..m {
        let pointer = u0 + k as f64 * step;
        while pointer >= cumulative && i + 1 < m {
            i += 1;
            cumulative += weights[i];
        }
        out.push(i);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalization_survives_huge_log_weights() {
        let mut w = Vec::new();
        normalize_log_weights(&[-1e5, -1e5 - 2f64.ln(), f64::NEG_INFINITY], &mut w).unwrap();
        assert!((w[0] - 2.0 / 3.0).abs() < 1e-12 && (w[1] - 1.0 / 3.0).abs() < 1e-12 && w[2] == 0.0);
        assert!(normalize_log_weights(&[f64::NEG_INFINITY; 2], &mut w).is_none());
        assert!(normalize_log_weights(&[0.0, f64::NAN], &mut w).is_none());
        assert!((effective_sample_size(&[0.25; 4]) - 4.0).abs() < 1e-12);
        assert!((effective_sample_size(&[1.0, 0.0]) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn systematic_resampling_edge_pointers() {
        let mut out = Vec::new();
        systematic_resample(&[0.5, 0.5], 0.0, &mut out);
        assert_eq!(out, vec![0, 1]);
        systematic_resample(&[0.0, 1.0, 0.0], 0.2, &mut out);
        assert_eq!(out, vec![1, 1, 1]);
        // Weights summing to slightly less than 1: the last pointer still lands on an index.
        systematic_resample(&[0.3, 0.3, 0.4 - 1e-12], 1.0 / 3.0 - 1e-15, &mut out);
        assert_eq!(out.len(), 3);
    }
}
