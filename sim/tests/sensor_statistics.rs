//! The landmark sensor's noise, detection probability, clutter and limits match its
//! configuration, measured over many scans.

use fleetmap_sim::{
    DetectionTruth, IdMode, Landmark, LandmarkSensor, SensorConfig, Simulation, Wall, World, scenarios,
};
use fleetmap_slam::{Pose2, wrap_angle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Landmarks on rays around the origin: ranges 2..14 m, bearings all around.
fn ring_world() -> World {
    let mut landmarks = Vec::new();
    for k in 0..36u32 {
        let bearing = f64::from(k) * 10f64.to_radians();
        let range = 2.0 + f64::from(k % 7) * 2.0;
        landmarks.push(Landmark { id: 100 + k, x_m: range * bearing.cos(), y_m: range * bearing.sin() });
    }
    World::new(landmarks, Vec::new(), None).unwrap()
}

struct Stats {
    n: usize,
    sum: f64,
    sum_sq: f64,
}

impl Stats {
    fn new() -> Self {
        Stats { n: 0, sum: 0.0, sum_sq: 0.0 }
    }
    fn add(&mut self, x: f64) {
        self.n += 1;
        self.sum += x;
        self.sum_sq += x * x;
    }
    fn mean(&self) -> f64 {
        self.sum / self.n as f64
    }
    fn std(&self) -> f64 {
        (self.sum_sq / self.n as f64 - self.mean().powi(2)).sqrt()
    }
}

#[test]
fn noise_detection_and_clutter_statistics_match_the_config() {
    let config = SensorConfig {
        mode: IdMode::KnownIds,
        max_range_m: 10.0,
        min_range_m: 1.0,
        fov_deg: 180.0,
        range_std_m: 0.1,
        range_std_fraction: 0.0,
        bearing_std_deg: 1.0,
        detection_probability: 0.7,
        clutter_per_scan: 2.0,
        period_steps: 1,
        walls_occlude: true,
    };
    let sensor = LandmarkSensor::new(&config).unwrap();
    let world = ring_world();
    let pose = Pose2::new(0.0, 0.0, 0.3);
    let visible: Vec<&Landmark> = world
        .landmarks()
        .iter()
        .filter(|lm| sensor.in_field_of_view(&LandmarkSensor::true_measurement(&pose, lm)))
        .collect();
    assert!(visible.len() > 8 && visible.len() < 30, "{}", visible.len());

    let scans = 20_000;
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let (mut range, mut bearing, mut clutter) = (Stats::new(), Stats::new(), Stats::new());
    let mut detected = 0usize;
    for _ in 0..scans {
        let scan = sensor.scan(&pose, &world, &mut rng);
        assert_eq!(scan.observations.len(), scan.truth.len());
        let mut clutter_here = 0;
        for (obs, truth) in scan.observations.iter().zip(&scan.truth) {
            match truth {
                DetectionTruth::Landmark { id, true_z } => {
                    assert_eq!(obs.id, Some(*id));
                    let lm = world.landmark(*id).unwrap();
                    assert_eq!(*true_z, LandmarkSensor::true_measurement(&pose, lm));
                    assert!(sensor.in_field_of_view(true_z), "invisible landmark {id} reported");
                    range.add(obs.z.range_m - true_z.range_m);
                    bearing.add(wrap_angle(obs.z.bearing_rad - true_z.bearing_rad));
                    detected += 1;
                }
                DetectionTruth::Clutter => {
                    assert_eq!(obs.id, None, "clutter never carries an id");
                    assert!(sensor.in_field_of_view(&obs.z), "clutter outside the FOV: {obs:?}");
                    clutter_here += 1;
                }
            }
        }
        clutter.add(f64::from(clutter_here));
    }
    let p_d = detected as f64 / (scans * visible.len()) as f64;
    assert!((p_d - 0.7).abs() < 0.01, "detection rate {p_d}");
    assert!(range.mean().abs() < 0.002, "range bias {}", range.mean());
    assert!((range.std() / 0.1 - 1.0).abs() < 0.02, "range std {}", range.std());
    let b_std = 1f64.to_radians();
    assert!(bearing.mean().abs() < 0.02 * b_std, "bearing bias {}", bearing.mean());
    assert!((bearing.std() / b_std - 1.0).abs() < 0.02, "bearing std {}", bearing.std());
    assert!((clutter.mean() - 2.0).abs() < 0.05, "clutter mean {}", clutter.mean());
    assert!((clutter.std().powi(2) / 2.0 - 1.0).abs() < 0.05, "clutter is not Poisson");
}

#[test]
fn range_noise_grows_with_range_when_proportional() {
    let config = SensorConfig {
        max_range_m: 30.0,
        range_std_m: 0.05,
        range_std_fraction: 0.01,
        ..SensorConfig::default()
    };
    let sensor = LandmarkSensor::new(&config).unwrap();
    let world = World::new(
        vec![Landmark { id: 1, x_m: 5.0, y_m: 0.0 }, Landmark { id: 2, x_m: 0.0, y_m: 25.0 }],
        Vec::new(),
        None,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut near, mut far) = (Stats::new(), Stats::new());
    for _ in 0..20_000 {
        let scan = sensor.scan(&Pose2::identity(), &world, &mut rng);
        assert_eq!(scan.observations.len(), 2);
        for (obs, t) in scan.observations.iter().zip(&scan.truth) {
            let DetectionTruth::Landmark { id, true_z } = t else { panic!("no clutter configured") };
            let residual = obs.z.range_m - true_z.range_m;
            if *id == 1 { near.add(residual) } else { far.add(residual) }
        }
    }
    assert!((near.std() / (0.05 + 0.05) - 1.0).abs() < 0.03, "{}", near.std());
    assert!((far.std() / (0.05 + 0.25) - 1.0).abs() < 0.03, "{}", far.std());
}

#[test]
fn nothing_beyond_max_range_or_outside_the_fov_in_whole_runs() {
    for name in scenarios::names() {
        let scenario = scenarios::load(name).unwrap();
        let sim = Simulation::new(&scenario, 6).unwrap();
        let sensor = sim.sensor().clone();
        let c = *sensor.config();
        let world = sim.world().clone();
        let half_fov = c.fov_deg.to_radians() / 2.0;
        for step in sim.take(1000) {
            for r in &step.robots {
                for (obs, t) in r.observations.iter().zip(&r.truth) {
                    match t {
                        DetectionTruth::Landmark { id, true_z } => {
                            let lm = world.landmark(*id).unwrap();
                            let z = LandmarkSensor::true_measurement(&r.true_pose, lm);
                            assert_eq!(z, *true_z);
                            assert!(z.range_m <= c.max_range_m && z.bearing_rad.abs() <= half_fov);
                            // Noise alone moves a reading past the limits, by a few sigma at most.
                            let range_std = sensor.range_std_m(z.range_m);
                            assert!((obs.z.range_m - z.range_m).abs() < 6.0 * range_std);
                            let db = wrap_angle(obs.z.bearing_rad - z.bearing_rad);
                            assert!(db.abs() < 6.0 * sensor.bearing_std_rad());
                            assert!(
                                !world.is_occluded([r.true_pose.x, r.true_pose.y], lm.position_m()),
                                "{name}: landmark {id} seen through a wall"
                            );
                        }
                        DetectionTruth::Clutter => assert!(sensor.in_field_of_view(&obs.z)),
                    }
                }
            }
        }
    }
}

#[test]
fn walls_hide_landmarks_unless_disabled() {
    let world = World::new(
        vec![Landmark { id: 1, x_m: 6.0, y_m: 0.0 }, Landmark { id: 2, x_m: 0.0, y_m: 6.0 }],
        vec![Wall { a: [3.0, -2.0], b: [3.0, 2.0] }],
        None,
    )
    .unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let occluding = LandmarkSensor::new(&SensorConfig::default()).unwrap();
    let ids = |s: &LandmarkSensor, rng: &mut ChaCha8Rng| {
        let mut ids: Vec<_> = s
            .scan(&Pose2::identity(), &world, rng)
            .truth
            .iter()
            .filter_map(DetectionTruth::landmark_id)
            .collect();
        ids.sort_unstable();
        ids
    };
    assert_eq!(ids(&occluding, &mut rng), [2]);
    let see_through =
        LandmarkSensor::new(&SensorConfig { walls_occlude: false, ..SensorConfig::default() }).unwrap();
    assert_eq!(ids(&see_through, &mut rng), [1, 2]);
}

#[test]
fn anonymous_mode_hides_every_id() {
    let config = SensorConfig { mode: IdMode::Anonymous, clutter_per_scan: 1.0, ..SensorConfig::default() };
    let sensor = LandmarkSensor::new(&config).unwrap();
    let world = ring_world();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut real = 0;
    for _ in 0..200 {
        let scan = sensor.scan(&Pose2::identity(), &world, &mut rng);
        assert!(scan.observations.iter().all(|o| o.id.is_none()));
        real += scan.truth.iter().filter(|t| !t.is_clutter()).count();
    }
    assert!(real > 1000);
}

#[test]
fn detection_order_is_shuffled() {
    // Truth ids must not come out sorted scan after scan (the order would leak association).
    let sensor = LandmarkSensor::new(&SensorConfig { max_range_m: 20.0, ..SensorConfig::default() }).unwrap();
    let world = ring_world();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let orders: std::collections::HashSet<Vec<u32>> = (0..20)
        .map(|_| {
            sensor
                .scan(&Pose2::identity(), &world, &mut rng)
                .truth
                .iter()
                .filter_map(DetectionTruth::landmark_id)
                .collect()
        })
        .collect();
    assert!(orders.len() > 15);
}
