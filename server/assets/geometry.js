// Pure helpers: covariance ellipses, scale-bar lengths, number formatting.

/** χ²(2 dof) quantile for 95 %: the ellipse (p − μ)ᵀ Σ⁻¹ (p − μ) = 5.991 holds 95 % of the mass. */
export const CHI2_2DOF_95 = 5.991464547107979;

/**
 * Semi-axes [m] and orientation [rad, from +x towards +y] of the confidence ellipse of the
 * 2×2 covariance `[xx, xy, yy]` [m²] scaled by `chi2`: the eigen-decomposition of Σ.
 */
export function covarianceEllipse([xx, xy, yy], chi2 = CHI2_2DOF_95) {
  const mean = (xx + yy) / 2;
  const radius = Math.hypot((xx - yy) / 2, xy);
  const major = Math.max(mean + radius, 0);
  const minor = Math.max(mean - radius, 0);
  return {
    major_m: Math.sqrt(chi2 * major),
    minor_m: Math.sqrt(chi2 * minor),
    angle_rad: 0.5 * Math.atan2(2 * xy, xx - yy),
  };
}

/**
 * The scale bar: the largest 1, 2 or 5 × 10ᵏ metres whose length at `pxPerM` is at most
 * `maxPx` pixels.
 */
export function scaleBar(pxPerM, maxPx = 140) {
  const raw = maxPx / pxPerM;
  const decade = Math.pow(10, Math.floor(Math.log10(raw)));
  let meters = decade;
  for (const step of [2, 5, 10]) {
    if (step * decade <= raw) meters = step * decade;
  }
  return { meters, px: meters * pxPerM };
}

/** "5 m", "20 cm", "2 km". */
export function formatLength(meters) {
  if (meters >= 1000) return `${meters / 1000} km`;
  if (meters >= 1) return `${meters} m`;
  if (meters >= 0.01) return `${Math.round(meters * 100)} cm`;
  return `${Math.round(meters * 1000)} mm`;
}

/** "812 B", "3.4 KiB", "1.2 MiB". */
export function formatBytes(bytes) {
  if (bytes < 1024) return `${bytes} B`;
  if (bytes < 1024 * 1024) return `${(bytes / 1024).toFixed(1)} KiB`;
  return `${(bytes / 1024 / 1024).toFixed(1)} MiB`;
}

/** "0.4 s", "12 s", "3 min 5 s". */
export function formatAge(seconds) {
  if (seconds == null || !Number.isFinite(seconds)) return "—";
  if (seconds < 10) return `${seconds.toFixed(1)} s`;
  if (seconds < 120) return `${Math.round(seconds)} s`;
  return `${Math.floor(seconds / 60)} min ${Math.round(seconds % 60)} s`;
}
