//! Known-id validation gate: a misread id that names a valid landmark is rejected, a normal
//! re-observation is not, and the gate can be switched off.

use fleetmap_slam::association::AssociationConfig;
use fleetmap_slam::ekf::{EkfConfig, EkfSlam};
use fleetmap_slam::{Association, Estimator, Observation, RangeBearing, RangeBearingModel, VelocityControl};

fn filter(gate: f64) -> EkfSlam {
    let config = EkfConfig {
        sensor: RangeBearingModel { range_std_m: 0.05, bearing_std_rad: 0.01 },
        association: AssociationConfig { known_id_gate_chi2: gate, ..AssociationConfig::default() },
        ..EkfConfig::default()
    };
    let mut ekf = EkfSlam::new(config).unwrap();
    // Landmark 7 at (5, 0), landmark 8 at (0, 5), seen from the origin: both well known.
    for _ in 0..20 {
        ekf.predict(&VelocityControl::default(), 0.1).unwrap();
        ekf.update(&[
            Observation { z: RangeBearing { range_m: 5.0, bearing_rad: 0.0 }, id: Some(7) },
            Observation {
                z: RangeBearing { range_m: 5.0, bearing_rad: std::f64::consts::FRAC_PI_2 },
                id: Some(8),
            },
        ])
        .unwrap();
    }
    ekf
}

/// Landmark 8's measurement reported with landmark 7's id: 7 m off, hundreds of σ.
fn misread() -> Observation {
    Observation { z: RangeBearing { range_m: 5.0, bearing_rad: std::f64::consts::FRAC_PI_2 }, id: Some(7) }
}

#[test]
fn a_misread_id_is_rejected_and_changes_nothing_but_time() {
    let mut ekf = filter(AssociationConfig::default().known_id_gate_chi2);
    let before = ekf.landmark(7).unwrap();
    let pose_before = ekf.pose();
    let report = ekf.update(&[misread()]).unwrap();
    assert_eq!(report.associations, vec![Association::Rejected]);
    assert_eq!(ekf.landmark(7).unwrap(), before);
    assert_eq!(ekf.pose(), pose_before);
}

#[test]
fn a_consistent_reobservation_passes_the_gate() {
    let mut ekf = filter(AssociationConfig::default().known_id_gate_chi2);
    // 2σ in range and bearing: Mahalanobis² ≈ 8, far inside the 27.6 gate.
    let z = RangeBearing { range_m: 5.0 + 2.0 * 0.05, bearing_rad: 2.0 * 0.01 };
    let report = ekf.update(&[Observation { z, id: Some(7) }]).unwrap();
    assert_eq!(report.associations, vec![Association::Matched(7)]);
}

#[test]
fn with_an_infinite_gate_every_known_id_is_trusted() {
    let mut ekf = filter(f64::INFINITY);
    let before = ekf.landmark(7).unwrap();
    let report = ekf.update(&[misread()]).unwrap();
    assert_eq!(report.associations, vec![Association::Matched(7)]);
    assert!((ekf.landmark(7).unwrap().mean - before.mean).norm() > 0.01, "the outlier was applied");
}

#[test]
fn a_gate_that_is_not_positive_is_a_configuration_error() {
    let config = EkfConfig {
        association: AssociationConfig { known_id_gate_chi2: 0.0, ..AssociationConfig::default() },
        ..EkfConfig::default()
    };
    assert!(EkfSlam::new(config).is_err());
}
