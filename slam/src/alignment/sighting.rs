//! The relative pose of two robots' map frames from a *mutual* robot-robot sighting: robot
//! `a` measures range and bearing to robot `b` while `b` measures them to `a`, each in its own
//! body frame, and each robot's pose estimate in its own map frame is known with covariance.
//!
//! # Body frames
//! With `z_ab = (r_ab, φ_ab)` (`b` seen from `a`) and `z_ba = (r_ba, φ_ba)` (`a` seen from
//! `b`), the pose of `b`'s body in `a`'s body frame is
//!
//! ```text
//! r = (r_ab + r_ba) / 2                       (two measurements of one distance, equal σ)
//! body_a_from_body_b = ( r cos φ_ab,  r sin φ_ab,  φ_ab + π − φ_ba )
//! ```
//!
//! The heading follows from the line between the robots: its direction is `φ_ab` in `a`'s body
//! frame and, from `b` towards `a`, `φ_ba` in `b`'s; the direction from `b` to `a` in `a`'s
//! body frame is `φ_ab + π`, so `θ_b + φ_ba = φ_ab + π` (Zhou & Roumeliotis, "Multirobot
//! SLAM with unknown initial correspondence: the robot rendezvous case", IROS 2006, §III,
//! where the same two mutual measurements give the relative transform in closed form).
//! Its Jacobian with respect to `m = [r_ab, φ_ab, r_ba, φ_ba]` is
//!
//! ```text
//!       [ cos φ/2   −r sin φ   cos φ/2    0 ]
//! G  =  [ sin φ/2    r cos φ   sin φ/2    0 ]      (φ = φ_ab)
//!       [   0          1         0       −1 ]
//! ```
//!
//! # Map frames
//! `a_from_b = map_a_from_body_a ⊕ body_a_from_body_b ⊕ (map_b_from_body_b)⁻¹`, with the three
//! taken as independent (two robots' own filters and the sensor noise) and the covariance
//! propagated to first order through [`super::se2`]'s compounding and inverse Jacobians (Smith,
//! Self & Cheeseman 1990). The two sightings must be close enough in time that neither robot
//! moved much between them; the caller pairs them and can inflate the noise for the gap.

use super::se2::{compose_with_covariance, inverse_with_covariance};
use super::{CandidateKind, RelativePoseCandidate, covariance3_problem};
use crate::estimator::RangeBearing;
use crate::geometry::{Pose2, wrap_angle};
use nalgebra::{Matrix3, Matrix3x4, Matrix4};

/// One robot's pose estimate in its own map frame, `map_from_body`, with covariance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseWithCovariance {
    /// The pose.
    pub pose: Pose2,
    /// Its covariance over `[x, y, θ]`.
    pub covariance: Matrix3<f64>,
}

/// Noise of a robot-robot range-bearing measurement (standard deviations).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SightingNoise {
    /// Range σ \[m\].
    pub range_std_m: f64,
    /// Bearing σ \[rad\].
    pub bearing_std_rad: f64,
}

/// `body_a_from_body_b` from the mutual measurements and its covariance `G Σ_m Gᵀ`.
pub fn body_relative_pose(
    a_sees_b: &RangeBearing,
    b_sees_a: &RangeBearing,
    noise: &SightingNoise,
) -> (Pose2, Matrix3<f64>) {
    let r = 0.5 * (a_sees_b.range_m + b_sees_a.range_m);
    let (s, c) = a_sees_b.bearing_rad.sin_cos();
    let pose = Pose2::new(
        r * c,
        r * s,
        wrap_angle(a_sees_b.bearing_rad + std::f64::consts::PI - b_sees_a.bearing_rad),
    );
    let g = sighting_jacobian(a_sees_b, b_sees_a);
    let (vr, vb) = (noise.range_std_m.powi(2), noise.bearing_std_rad.powi(2));
    let sigma_m = Matrix4::from_diagonal(&nalgebra::Vector4::new(vr, vb, vr, vb));
    (pose, g * sigma_m * g.transpose())
}

/// `G = ∂ body_a_from_body_b / ∂ [r_ab, φ_ab, r_ba, φ_ba]` (see the module docs).
pub fn sighting_jacobian(a_sees_b: &RangeBearing, b_sees_a: &RangeBearing) -> Matrix3x4<f64> {
    let r = 0.5 * (a_sees_b.range_m + b_sees_a.range_m);
    let (s, c) = a_sees_b.bearing_rad.sin_cos();
    Matrix3x4::new(
        0.5 * c,
        -r * s,
        0.5 * c,
        0.0, //
        0.5 * s,
        r * c,
        0.5 * s,
        0.0, //
        0.0,
        1.0,
        0.0,
        -1.0,
    )
}

/// The candidate `a_from_b` (robot `a`'s map frame from robot `b`'s) of one mutual sighting,
/// or `None` if the inputs are not finite, a range is not positive, a noise σ is not
/// positive, or the result's covariance is not positive definite. `tag` is carried through.
pub fn mutual_sighting_candidate(
    a: &PoseWithCovariance,
    b: &PoseWithCovariance,
    a_sees_b: &RangeBearing,
    b_sees_a: &RangeBearing,
    noise: &SightingNoise,
    tag: u64,
) -> Option<RelativePoseCandidate> {
    let measured = [a_sees_b.range_m, a_sees_b.bearing_rad, b_sees_a.range_m, b_sees_a.bearing_rad];
    let usable = measured.iter().all(|v| v.is_finite())
        && a_sees_b.range_m > 0.0
        && b_sees_a.range_m > 0.0
        && noise.range_std_m > 0.0
        && noise.bearing_std_rad > 0.0
        && a.pose.is_finite()
        && b.pose.is_finite();
    if !usable {
        return None;
    }
    let (body, cov_body) = body_relative_pose(a_sees_b, b_sees_a, noise);
    let (map_a_from_body_b, cov_ab) = compose_with_covariance(&a.pose, &a.covariance, &body, &cov_body);
    let (body_b_from_map_b, cov_b_inv) = inverse_with_covariance(&b.pose, &b.covariance);
    let (a_from_b, covariance) =
        compose_with_covariance(&map_a_from_body_b, &cov_ab, &body_b_from_map_b, &cov_b_inv);
    let covariance = 0.5 * (covariance + covariance.transpose());
    if covariance3_problem(&covariance).is_some() {
        return None;
    }
    Some(RelativePoseCandidate {
        a_from_b,
        covariance,
        kind: CandidateKind::Sighting,
        tag,
        conclusive: false,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numdiff;

    fn noise() -> SightingNoise {
        SightingNoise { range_std_m: 0.095, bearing_std_rad: 0.0066 }
    }

    /// The exact measurements between two body poses given in one frame.
    fn measure(from: &Pose2, to: &Pose2) -> RangeBearing {
        let (dx, dy) = (to.x - from.x, to.y - from.y);
        RangeBearing { range_m: dx.hypot(dy), bearing_rad: wrap_angle(dy.atan2(dx) - from.theta) }
    }

    #[test]
    fn exact_mutual_measurements_recover_the_frames_transform() {
        // Truth: a's map frame is the world; b's map frame is world_from_map_b.
        let world_from_map_b = Pose2::new(3.0, -1.5, 2.2);
        let body_a = Pose2::new(1.0, 2.0, 0.4); // in a's map (= world)
        let body_b_world = Pose2::new(4.0, 3.5, -2.5);
        let body_b = world_from_map_b.inverse().compose(&body_b_world); // in b's map
        let cov = Matrix3::from_diagonal(&nalgebra::Vector3::new(1e-4, 1e-4, 1e-5));
        let candidate = mutual_sighting_candidate(
            &PoseWithCovariance { pose: body_a, covariance: cov },
            &PoseWithCovariance { pose: body_b, covariance: cov },
            &measure(&body_a, &body_b_world),
            &measure(&body_b_world, &body_a),
            &noise(),
            7,
        )
        .unwrap();
        let d = candidate.a_from_b.to_vector() - world_from_map_b.to_vector();
        assert!(d.xy().norm() < 1e-12 && wrap_angle(d.z).abs() < 1e-12, "{:?}", candidate.a_from_b);
        assert_eq!((candidate.kind, candidate.tag), (CandidateKind::Sighting, 7));
    }

    #[test]
    fn sighting_jacobian_matches_finite_differences() {
        let f = |m: &nalgebra::Vector4<f64>| {
            let (p, _) = body_relative_pose(
                &RangeBearing { range_m: m[0], bearing_rad: m[1] },
                &RangeBearing { range_m: m[2], bearing_rad: m[3] },
                &noise(),
            );
            p.to_vector()
        };
        let m = nalgebra::Vector4::new(3.2, 0.3, 3.1, -0.45);
        let wrap = |mut d: nalgebra::Vector3<f64>| {
            d.z = wrap_angle(d.z);
            d
        };
        let numeric = numdiff::numerical_jacobian(f, &m, 1e-6, wrap);
        let analytic = sighting_jacobian(
            &RangeBearing { range_m: m[0], bearing_rad: m[1] },
            &RangeBearing { range_m: m[2], bearing_rad: m[3] },
        );
        numdiff::assert_jacobian_close(&analytic, &numeric, 1e-7, "mutual sighting");
    }

    #[test]
    fn the_covariance_is_the_closed_form_for_exact_poses() {
        // With exact (zero-covariance) poses of a at the origin and b at the origin of its map,
        // a_from_b = body_a_from_body_b, whose covariance is G Σ_m Gᵀ in closed form:
        // along the line of sight σ_r²/2, across it r²σ_φ², heading 2σ_φ², cross term r σ_φ².
        let zero = Matrix3::zeros();
        let origin = PoseWithCovariance { pose: Pose2::identity(), covariance: zero };
        let r = 4.0;
        let a_sees_b = RangeBearing { range_m: r, bearing_rad: 0.0 };
        let b_sees_a = RangeBearing { range_m: r, bearing_rad: 0.0 };
        let n = noise();
        let c = mutual_sighting_candidate(&origin, &origin, &a_sees_b, &b_sees_a, &n, 0).unwrap();
        let (vr, vb) = (n.range_std_m.powi(2), n.bearing_std_rad.powi(2));
        let expected = Matrix3::new(vr / 2.0, 0.0, 0.0, 0.0, r * r * vb, r * vb, 0.0, r * vb, 2.0 * vb);
        assert!((c.covariance - expected).abs().max() < 1e-15, "{} vs {expected}", c.covariance);
        // b faces a: its heading in a's frame is π.
        assert!((c.a_from_b.x - r).abs() < 1e-12 && c.a_from_b.y.abs() < 1e-12);
        assert!((c.a_from_b.theta.abs() - std::f64::consts::PI).abs() < 1e-12, "{}", c.a_from_b.theta);
    }

    #[test]
    fn invalid_input_gives_no_candidate() {
        let pose = PoseWithCovariance { pose: Pose2::identity(), covariance: Matrix3::identity() * 1e-3 };
        let z = RangeBearing { range_m: 2.0, bearing_rad: 0.1 };
        let bad = RangeBearing { range_m: -1.0, bearing_rad: 0.1 };
        assert!(mutual_sighting_candidate(&pose, &pose, &z, &bad, &noise(), 0).is_none());
        let nan = RangeBearing { range_m: 2.0, bearing_rad: f64::NAN };
        assert!(mutual_sighting_candidate(&pose, &pose, &nan, &z, &noise(), 0).is_none());
        let no_noise = SightingNoise { range_std_m: 0.0, bearing_std_rad: 0.01 };
        assert!(mutual_sighting_candidate(&pose, &pose, &z, &z, &no_noise, 0).is_none());
        assert!(mutual_sighting_candidate(&pose, &pose, &z, &z, &noise(), 0).is_some());
    }
}
