//! Semantic checks the server applies to a decoded [`Envelope`] before it trusts it.
//!
//! [`decode`](crate::decode) guarantees the structure (version, sizes); [`validate`] checks
//! the meaning:
//!
//! - the robot id passes [`valid_robot_id`] (and version and entry count are in bounds, so
//!   envelopes built in-process need no codec round trip);
//! - every float is finite;
//! - the pose is within [`MAX_COORDINATE_M`] of the origin, `|θ| ≤` [`MAX_ABS_THETA_RAD`],
//!   and its covariance diagonal (`xx`, `yy`, `θθ`) is `≥ 0`;
//! - each entry's information matrix `Λ` is symmetric (`|xy − yx| ≤ 1e-9 · scale`, where
//!   `scale` is its largest absolute element), positive semidefinite (`xx ≥ 0`, `yy ≥ 0`,
//!   `det ≥ −1e-9 · scale²`), has no element beyond [`MAX_INFORMATION`], and `η` has no
//!   element beyond [`MAX_INFORMATION_VECTOR`];
//! - when `Λ` is invertible (`det > 1e-12 · scale²`), the implied landmark mean `Λ⁻¹η` is
//!   within [`MAX_COORDINATE_M`] of the origin;
//! - a zero `Λ` (a retraction) has a zero `η`;
//! - no two entries share a `(landmark, scope)`.

use crate::keys::valid_robot_id;
use crate::types::{
    Body, Envelope, IdScope, LandmarkEntry, MAX_LANDMARK_ENTRIES, PoseEstimate, WIRE_VERSION,
};

/// Largest accepted distance of a pose or landmark mean from the map origin \[m\].
pub const MAX_COORDINATE_M: f64 = 1e6;

/// Largest accepted `|θ|` of a pose \[rad\]: `2π`, any angle at most one wrap away from
/// `(−π, π]`. Consumers must still normalize it.
pub const MAX_ABS_THETA_RAD: f64 = std::f64::consts::TAU;

/// Largest accepted absolute element of an information matrix [1/m²] (a standard deviation
/// of 1 µm).
pub const MAX_INFORMATION: f64 = 1e12;

/// Largest accepted absolute element of an information vector [1/m]. Implied by
/// [`MAX_INFORMATION`] and [`MAX_COORDINATE_M`] (`|η| ≤ √2 · 1e12 · 1e6`); checked directly
/// so a singular `Λ` cannot carry an absurd `η` either.
pub const MAX_INFORMATION_VECTOR: f64 = 2.0 * MAX_INFORMATION * MAX_COORDINATE_M;

/// Relative tolerance of the symmetry and semidefiniteness checks (of `Λ / scale`).
const TOLERANCE: f64 = 1e-9;

/// `Λ` counts as invertible when `det(Λ / scale) > RCOND` (condition number below ~1e12).
const RCOND: f64 = 1e-12;

/// Why [`validate`] rejected an envelope.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ValidationError {
    /// `version` is not [`WIRE_VERSION`].
    #[error("version {found} is not wire version {expected}")]
    WrongVersion {
        /// The envelope's version.
        found: u16,
        /// [`WIRE_VERSION`].
        expected: u16,
    },
    /// `robot_id` fails [`valid_robot_id`].
    #[error("robot id {robot_id:?} is not 1..=64 bytes of [A-Za-z0-9_-]")]
    InvalidRobotId {
        /// The offending id.
        robot_id: String,
    },
    /// More than [`MAX_LANDMARK_ENTRIES`] entries.
    #[error("{count} landmark entries, at most {MAX_LANDMARK_ENTRIES} are allowed")]
    TooManyEntries {
        /// Number of entries.
        count: usize,
    },
    /// `stamp_s` is NaN or infinite.
    #[error("stamp_s is not finite: {value:?}")]
    NonFiniteStamp {
        /// The value.
        value: f64,
    },
    /// The pose estimate is invalid.
    #[error("pose: {0}")]
    Pose(PoseError),
    /// A landmark entry is invalid.
    #[error("entry {index} (landmark {landmark}, {scope:?}): {error}")]
    Entry {
        /// Index of the entry in the message.
        index: usize,
        /// Its landmark id.
        landmark: u32,
        /// Its id scope.
        scope: IdScope,
        /// What is wrong.
        error: EntryError,
    },
    /// Two entries are for the same landmark.
    #[error("entry {index} (landmark {landmark}, {scope:?}): duplicates entry {first}")]
    DuplicateEntry {
        /// Index of the later entry.
        index: usize,
        /// Index of the earlier entry with the same `(landmark, scope)`.
        first: usize,
        /// The landmark id.
        landmark: u32,
        /// The id scope.
        scope: IdScope,
    },
}

/// What is wrong with a [`PoseEstimate`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PoseError {
    /// An element of `pose` is NaN or infinite.
    #[error("pose[{index}] is not finite: {value:?}")]
    NonFinitePose {
        /// Index into `pose`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// An element of `cov` is NaN or infinite.
    #[error("cov[{index}] is not finite: {value:?}")]
    NonFiniteCov {
        /// Index into `cov`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// The position is farther than [`MAX_COORDINATE_M`] from the origin.
    #[error("position ({x:?}, {y:?}) is more than {MAX_COORDINATE_M:e} m from the origin")]
    PositionOutOfRange {
        /// x \[m\].
        x: f64,
        /// y \[m\].
        y: f64,
    },
    /// `|θ| >` [`MAX_ABS_THETA_RAD`].
    #[error("theta {theta:?} rad is outside [-2π, 2π]")]
    ThetaOutOfRange {
        /// θ \[rad\].
        theta: f64,
    },
    /// A covariance diagonal element (`cov[0]`, `cov[3]` or `cov[5]`) is negative.
    #[error("variance cov[{index}] is negative: {value:?}")]
    NegativeVariance {
        /// Index into `cov`.
        index: usize,
        /// The value.
        value: f64,
    },
}

/// What is wrong with a [`LandmarkEntry`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum EntryError {
    /// An element of `information` is NaN or infinite.
    #[error("information[{index}] is not finite: {value:?}")]
    NonFiniteInformation {
        /// Index into `information`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// An element of `information_vector` is NaN or infinite.
    #[error("information_vector[{index}] is not finite: {value:?}")]
    NonFiniteInformationVector {
        /// Index into `information_vector`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// `|information[index]| >` [`MAX_INFORMATION`].
    #[error("information[{index}] is absurdly large: {value:?} 1/m²")]
    InformationTooLarge {
        /// Index into `information`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// `|information_vector[index]| >` [`MAX_INFORMATION_VECTOR`].
    #[error("information_vector[{index}] is absurdly large: {value:?} 1/m")]
    InformationVectorTooLarge {
        /// Index into `information_vector`.
        index: usize,
        /// The value.
        value: f64,
    },
    /// `xy` and `yx` differ by more than the tolerance.
    #[error("information matrix not symmetric: xy={xy:?} yx={yx:?}")]
    NotSymmetric {
        /// `information[1]`.
        xy: f64,
        /// `information[2]`.
        yx: f64,
    },
    /// The information matrix has a negative eigenvalue.
    #[error("information matrix not positive semidefinite: xx={xx:?} yy={yy:?} det={det:?}")]
    NotPositiveSemidefinite {
        /// `information[0]`.
        xx: f64,
        /// `information[3]`.
        yy: f64,
        /// Determinant (of the symmetric part).
        det: f64,
    },
    /// The implied mean `Λ⁻¹η` is farther than [`MAX_COORDINATE_M`] from the origin.
    #[error("implied landmark mean ({x:?}, {y:?}) is more than {MAX_COORDINATE_M:e} m from the origin")]
    MeanOutOfRange {
        /// x \[m\].
        x: f64,
        /// y \[m\].
        y: f64,
    },
    /// A retraction (zero information matrix) with a nonzero information vector.
    #[error("zero information matrix (retraction) with nonzero information vector {eta:?}")]
    RetractionWithInformation {
        /// The information vector.
        eta: [f64; 2],
    },
}

/// Checks `envelope`'s semantics (see the [module docs](self)); the first problem found is
/// returned.
pub fn validate(envelope: &Envelope) -> Result<(), ValidationError> {
    if envelope.version != WIRE_VERSION {
        return Err(ValidationError::WrongVersion { found: envelope.version, expected: WIRE_VERSION });
    }
    if !valid_robot_id(&envelope.robot_id) {
        return Err(ValidationError::InvalidRobotId { robot_id: envelope.robot_id.clone() });
    }
    if !envelope.stamp_s.is_finite() {
        return Err(ValidationError::NonFiniteStamp { value: envelope.stamp_s });
    }
    match &envelope.body {
        Body::LandmarkInfo(info) => {
            validate_pose(&info.pose).map_err(ValidationError::Pose)?;
            let entries = &info.entries;
            if entries.len() > MAX_LANDMARK_ENTRIES {
                return Err(ValidationError::TooManyEntries { count: entries.len() });
            }
            for (index, entry) in entries.iter().enumerate() {
                validate_entry(entry).map_err(|error| ValidationError::Entry {
                    index,
                    landmark: entry.landmark,
                    scope: entry.scope,
                    error,
                })?;
                let key = (entry.landmark, entry.scope);
                if let Some(first) = entries[..index].iter().position(|e| (e.landmark, e.scope) == key) {
                    return Err(ValidationError::DuplicateEntry {
                        index,
                        first,
                        landmark: entry.landmark,
                        scope: entry.scope,
                    });
                }
            }
        }
    }
    Ok(())
}

/// Index of the first non-finite element of `values`.
fn first_non_finite(values: &[f64]) -> Option<(usize, f64)> {
    values.iter().copied().enumerate().find(|(_, v)| !v.is_finite())
}

fn validate_pose(pose: &PoseEstimate) -> Result<(), PoseError> {
    if let Some((index, value)) = first_non_finite(&pose.pose) {
        return Err(PoseError::NonFinitePose { index, value });
    }
    if let Some((index, value)) = first_non_finite(&pose.cov) {
        return Err(PoseError::NonFiniteCov { index, value });
    }
    let [x, y, theta] = pose.pose;
    if x.hypot(y) > MAX_COORDINATE_M {
        return Err(PoseError::PositionOutOfRange { x, y });
    }
    if theta.abs() > MAX_ABS_THETA_RAD {
        return Err(PoseError::ThetaOutOfRange { theta });
    }
    for index in [0, 3, 5] {
        let value = pose.cov[index];
        if value < 0.0 {
            return Err(PoseError::NegativeVariance { index, value });
        }
    }
    Ok(())
}

fn validate_entry(entry: &LandmarkEntry) -> Result<(), EntryError> {
    let info = entry.information;
    let eta = entry.information_vector;
    if let Some((index, value)) = first_non_finite(&info) {
        return Err(EntryError::NonFiniteInformation { index, value });
    }
    if let Some((index, value)) = first_non_finite(&eta) {
        return Err(EntryError::NonFiniteInformationVector { index, value });
    }
    if let Some((index, &value)) = info.iter().enumerate().find(|(_, v)| v.abs() > MAX_INFORMATION) {
        return Err(EntryError::InformationTooLarge { index, value });
    }
    if let Some((index, &value)) = eta.iter().enumerate().find(|(_, v)| v.abs() > MAX_INFORMATION_VECTOR) {
        return Err(EntryError::InformationVectorTooLarge { index, value });
    }

    let [xx, xy, yx, yy] = info;
    let scale = info.iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if scale == 0.0 {
        // Retraction.
        return if eta == [0.0, 0.0] { Ok(()) } else { Err(EntryError::RetractionWithInformation { eta }) };
    }
    // Work on `Λ / scale` (largest element ±1) so that no product under- or overflows.
    let [a, b, c, d] = info.map(|v| v / scale);
    if (b - c).abs() > TOLERANCE {
        return Err(EntryError::NotSymmetric { xy, yx });
    }
    let off = 0.5 * (b + c);
    let det = a * d - off * off;
    if xx < 0.0 || yy < 0.0 || det < -TOLERANCE {
        return Err(EntryError::NotPositiveSemidefinite { xx, yy, det: det * scale * scale });
    }
    if det > RCOND {
        // Λ⁻¹η = (Λ/scale)⁻¹ η / scale.
        let x = (d * eta[0] - off * eta[1]) / det / scale;
        let y = (a * eta[1] - off * eta[0]) / det / scale;
        // A tiny `Λ` can make the mean overflow to infinity; NaN is checked defensively.
        let distance = x.hypot(y);
        if distance.is_nan() || distance > MAX_COORDINATE_M {
            return Err(EntryError::MeanOutOfRange { x, y });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::types::LandmarkInfo;

    fn entry(landmark: u32, information: [f64; 4], mean: [f64; 2]) -> LandmarkEntry {
        let [xx, xy, yx, yy] = information;
        LandmarkEntry {
            landmark,
            scope: IdScope::Global,
            information,
            information_vector: [xx * mean[0] + xy * mean[1], yx * mean[0] + yy * mean[1]],
        }
    }

    fn envelope(entries: Vec<LandmarkEntry>) -> Envelope {
        Envelope {
            version: WIRE_VERSION,
            robot_id: "r1".into(),
            epoch: 1,
            seq: 2,
            stamp_s: 3.5,
            body: Body::LandmarkInfo(LandmarkInfo {
                pose: PoseEstimate { pose: [1.0, -2.0, 0.5], cov: [0.1, 0.01, 0.0, 0.2, 0.0, 0.05] },
                landmarks_total: 10,
                entries,
            }),
        }
    }

    fn pose_mut(env: &mut Envelope) -> &mut PoseEstimate {
        match &mut env.body {
            Body::LandmarkInfo(info) => &mut info.pose,
        }
    }

    fn entry_error(e: LandmarkEntry) -> EntryError {
        match validate(&envelope(vec![e])) {
            Err(ValidationError::Entry { index: 0, error, .. }) => error,
            other => panic!("expected an entry error, got {other:?}"),
        }
    }

    #[test]
    fn accepts_typical_messages() {
        let entries = vec![
            entry(0, [4.0, 0.5, 0.5, 2.0], [10.0, -3.0]),
            entry(1, [1e6, 0.0, 0.0, 1e6], [-999_999.0, 0.0]),
            // Rank one (a bearing-only constraint): singular, no mean check.
            entry(2, [1.0, 1.0, 1.0, 1.0], [5.0, 5.0]),
            // Retraction.
            entry(3, [0.0; 4], [0.0, 0.0]),
            // Same id, other scope.
            LandmarkEntry { scope: IdScope::Local, ..entry(0, [1.0, 0.0, 0.0, 1.0], [0.0, 0.0]) },
        ];
        assert_eq!(validate(&envelope(entries)), Ok(()));
        let mut env = envelope(vec![]);
        pose_mut(&mut env).pose[2] = -MAX_ABS_THETA_RAD;
        assert_eq!(validate(&env), Ok(()));
    }

    #[test]
    fn envelope_errors() {
        let mut env = envelope(vec![]);
        env.robot_id = "a/b".into();
        assert!(matches!(validate(&env), Err(ValidationError::InvalidRobotId { .. })));
        let mut env = envelope(vec![]);
        env.version = 2;
        assert!(matches!(validate(&env), Err(ValidationError::WrongVersion { found: 2, .. })));
        let mut env = envelope(vec![]);
        env.stamp_s = f64::NAN;
        assert!(matches!(validate(&env), Err(ValidationError::NonFiniteStamp { .. })));
        let env = envelope(vec![entry(0, [1.0, 0.0, 0.0, 1.0], [0.0; 2]); 17]);
        assert_eq!(validate(&env), Err(ValidationError::TooManyEntries { count: 17 }));
    }

    #[test]
    fn pose_errors() {
        let check = |edit: fn(&mut PoseEstimate)| {
            let mut env = envelope(vec![]);
            edit(pose_mut(&mut env));
            match validate(&env) {
                Err(ValidationError::Pose(e)) => e,
                other => panic!("expected a pose error, got {other:?}"),
            }
        };
        assert!(matches!(check(|p| p.pose[1] = f64::INFINITY), PoseError::NonFinitePose { index: 1, .. }));
        assert!(matches!(check(|p| p.cov[4] = f64::NAN), PoseError::NonFiniteCov { index: 4, .. }));
        assert!(matches!(check(|p| p.pose[0] = 1.1e6), PoseError::PositionOutOfRange { .. }));
        assert!(matches!(check(|p| p.pose[2] = 7.0), PoseError::ThetaOutOfRange { .. }));
        assert!(matches!(check(|p| p.cov[5] = -1e-3), PoseError::NegativeVariance { index: 5, .. }));
        // Off-diagonal covariance may be negative.
        let mut env = envelope(vec![]);
        pose_mut(&mut env).cov[1] = -0.05;
        assert_eq!(validate(&env), Ok(()));
    }

    #[test]
    fn entry_errors() {
        let e = entry(17, [1.0, 1.0, 2.0, 4.0], [0.0; 2]);
        let err = validate(&envelope(vec![entry(0, [1.0, 0.0, 0.0, 1.0], [0.0; 2]), e]));
        assert_eq!(
            err.unwrap_err().to_string(),
            "entry 1 (landmark 17, Global): information matrix not symmetric: xy=1.0 yx=2.0"
        );
        assert!(matches!(
            entry_error(entry(0, [1.0, f64::NAN, 0.0, 1.0], [0.0; 2])),
            EntryError::NonFiniteInformation { index: 1, .. }
        ));
        let mut e = entry(0, [1.0, 0.0, 0.0, 1.0], [0.0; 2]);
        e.information_vector[1] = f64::NEG_INFINITY;
        assert!(matches!(entry_error(e), EntryError::NonFiniteInformationVector { index: 1, .. }));
        assert!(matches!(
            entry_error(entry(0, [2e12, 0.0, 0.0, 1.0], [0.0; 2])),
            EntryError::InformationTooLarge { index: 0, .. }
        ));
        let mut e = entry(0, [1.0, 1.0, 1.0, 1.0], [0.0; 2]);
        e.information_vector = [3e18, 3e18];
        assert!(matches!(entry_error(e), EntryError::InformationVectorTooLarge { index: 0, .. }));
        assert!(matches!(
            entry_error(entry(0, [-1.0, 0.0, 0.0, 1.0], [0.0; 2])),
            EntryError::NotPositiveSemidefinite { .. }
        ));
        assert!(matches!(
            entry_error(entry(0, [1.0, 2.0, 2.0, 1.0], [0.0; 2])),
            EntryError::NotPositiveSemidefinite { .. }
        ));
        assert!(matches!(
            entry_error(entry(0, [1.0, 0.0, 0.0, 1.0], [2e6, 0.0])),
            EntryError::MeanOutOfRange { .. }
        ));
        let mut e = entry(0, [0.0; 4], [0.0; 2]);
        e.information_vector = [0.0, 1e-3];
        assert!(matches!(entry_error(e), EntryError::RetractionWithInformation { .. }));
    }

    #[test]
    fn tolerances_scale_with_the_matrix() {
        // Asymmetry below 1e-9 relative passes, above fails, at any scale.
        for s in [1e-6, 1.0, 1e9] {
            let ok = entry(0, [s, 0.5 * s, 0.5 * s * (1.0 + 1e-10), s], [0.0; 2]);
            assert_eq!(validate(&envelope(vec![ok])), Ok(()), "scale {s}");
            let bad = entry(0, [s, 0.5 * s, 0.5 * s * (1.0 + 1e-8), s], [0.0; 2]);
            assert!(matches!(entry_error(bad), EntryError::NotSymmetric { .. }), "scale {s}");
        }
        // A tiny but well-conditioned `Λ` whose mean overflows is rejected, not accepted.
        let mut e = entry(0, [1e-200, 0.0, 0.0, 1e-200], [0.0; 2]);
        e.information_vector = [1.0, 0.0];
        assert!(matches!(entry_error(e), EntryError::MeanOutOfRange { .. }));
    }

    #[test]
    fn duplicates() {
        let e = entry(5, [1.0, 0.0, 0.0, 1.0], [0.0; 2]);
        let other = entry(6, [1.0, 0.0, 0.0, 1.0], [0.0; 2]);
        assert_eq!(
            validate(&envelope(vec![e, other, e])),
            Err(ValidationError::DuplicateEntry { index: 2, first: 0, landmark: 5, scope: IdScope::Global })
        );
    }
}
