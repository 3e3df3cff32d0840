//! The shared landmark tree (Montemerlo et al. 2002's O(M log N) representation): copying a
//! particle is O(1), an update copies only the root-to-leaf path it changes, and particles
//! that descend from a common ancestor share the landmarks neither has changed since.

mod fastslam_sim;

use fastslam_sim::{START, Sim, SimConfig, ring_landmarks, run};
use fleetmap_slam::fastslam::{FastSlam, FastSlamConfig, FastSlamVariant, Landmark, LandmarkTree, Root};
use fleetmap_slam::{Estimator, LandmarkEstimate, Observation, Pose2, VelocityControl};
use nalgebra::{Matrix2, Vector2};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const N: usize = 1000;

/// Internal nodes of the bottom-up tree over `n` leaves: `Σ_k ⌈n / 2^k⌉` over the levels.
fn internal_nodes(n: usize) -> usize {
    let (mut level, mut total) = (n, 0);
    while level > 1 {
        level = level.div_ceil(2);
        total += level;
    }
    total
}

fn landmark(k: usize) -> Landmark {
    Landmark { mean: Vector2::new(k as f64, 0.5 * k as f64), cov: Matrix2::identity() * 0.01, existence: 3 }
}

#[test]
fn fastslam_updating_one_landmark_copies_exactly_one_path() {
    let mut tree = LandmarkTree::new();
    let values: Vec<Landmark> = (0..N).map(landmark).collect();
    let original = tree.build(&values);
    let depth = original.depth();
    assert_eq!(depth, 10, "1000 slots need a depth-10 tree");
    let built = tree.stats();
    assert_eq!((built.leaves_live, built.internal_live), (N, internal_nodes(N)));

    // Copying a particle's map is one reference.
    let mut copy = tree.share(&original);
    assert_eq!(tree.stats().nodes_allocated_total, built.nodes_allocated_total);

    let changed = Landmark { mean: Vector2::new(-1.0, -2.0), ..landmark(437) };
    assert!(!tree.set(&mut copy, 437, &changed));
    let after = tree.stats();
    assert_eq!(after.nodes_allocated_total - built.nodes_allocated_total, depth as u64 + 1);
    assert_eq!(after.nodes_live, built.nodes_live + depth as usize + 1);
    assert_eq!(tree.get(&copy, 437), Some(changed));
    assert_eq!(tree.get(&original, 437), Some(landmark(437)), "the original version is untouched");
    let mut diff = Vec::new();
    tree.diff(&original, &copy, &mut diff);
    assert_eq!(diff, vec![437], "every other leaf is physically shared");

    // The copy now owns its path: updating it again, or a landmark next to it, copies nothing
    // (the neighbour shares all internal nodes and only its leaf is shared).
    tree.set(&mut copy, 437, &landmark(1));
    assert_eq!(tree.stats().nodes_allocated_total, after.nodes_allocated_total);
    tree.set(&mut copy, 436, &landmark(2));
    assert_eq!(tree.stats().nodes_allocated_total, after.nodes_allocated_total + 1);

    tree.audit(&[&original, &copy]).unwrap();
    tree.release(copy);
    assert_eq!(tree.stats().nodes_live, built.nodes_live, "releasing the copy frees exactly its path");
    tree.release(original);
    assert_eq!(tree.stats().nodes_live, 0);
    let _ = Root::empty();
}

fn prior_map(n: usize) -> Vec<LandmarkEstimate> {
    (0..n)
        .map(|k| LandmarkEstimate {
            id: k as u32,
            mean: Vector2::new((k % 40) as f64, (k / 40) as f64),
            cov: Matrix2::identity() * 0.01,
        })
        .collect()
}

#[test]
fn fastslam_filter_update_of_one_landmark_allocates_one_path_per_particle() {
    const M: usize = 50;
    let config =
        FastSlamConfig { particles: M, initial_pose: Pose2::new(3.0, -2.0, 0.5), ..Default::default() };
    let mut f = FastSlam::with_landmarks(config, ChaCha8Rng::seed_from_u64(4), &prior_map(N)).unwrap();
    let before = f.tree_stats();
    // One tree for all particles.
    assert_eq!(before.leaves_live, N);
    assert_eq!(before.nodes_live, N + internal_nodes(N));
    let depth = f.tree_depth() as u64;
    assert_eq!(depth, 10);

    f.predict(&VelocityControl { v_mps: 1.0, omega_radps: 0.1 }, 0.1).unwrap();
    let lm = f.landmark(123).unwrap();
    let z = f.config().sensor.predict(&f.pose(), &lm.mean);
    f.update(&[Observation { z, id: Some(123) }]).unwrap();
    let after = f.tree_stats();
    // Every particle but the last copies the shared path; the last one is then the only
    // holder of the original path and updates it in place.
    assert_eq!(after.nodes_allocated_total - before.nodes_allocated_total, (M as u64 - 1) * (depth + 1));
    assert!(after.nodes_live <= before.nodes_live + (M - 1) * (depth as usize + 1));
    f.audit().unwrap();
    // The particles' estimates of landmark 123 differ (each updated it from its own pose);
    // everything else is still the prior map.
    let a = f.particle_landmark(0, 123).unwrap();
    let b = f.particle_landmark(M - 1, 123).unwrap();
    assert_ne!(a.mean, b.mean);
    assert_eq!(f.particle_landmark(7, 124).unwrap().mean, prior_map(N)[124].mean);
}

#[test]
fn fastslam_resampled_particles_share_unchanged_landmarks() {
    const M: usize = 50;
    const L: usize = 20;
    let sim_config = SimConfig::circle();
    let mut world_rng = ChaCha8Rng::seed_from_u64(9);
    let mut sim = Sim::new(sim_config, ring_landmarks(&mut world_rng, L, 3.0, 1.0), START, 9);
    let config = FastSlamConfig {
        motion: sim_config.motion,
        sensor: sim_config.sensor,
        initial_pose: START,
        particles: M,
        variant: FastSlamVariant::V2,
        ..Default::default()
    };
    let mut f = FastSlam::new(config, ChaCha8Rng::seed_from_u64(10)).unwrap();
    let mut max_live_leaves = 0;
    run(&mut f, &mut sim, 700, |_, f, _| {
        max_live_leaves = max_live_leaves.max(f.tree_stats().leaves_live);
    });
    f.audit().unwrap();
    let stats = f.tree_stats();
    let n = f.landmark_count();
    assert_eq!(n, L, "a lap around the circle sees every landmark");
    assert!(f.resample_count() > 10);
    eprintln!(
        "after {} resamplings: {} live leaves for {M} particles × {n} landmarks (max {max_live_leaves}), \
         {} internal; {:.0} bytes/particle vs {} for an unshared map",
        f.resample_count(),
        stats.leaves_live,
        stats.internal_live,
        f.bytes_per_particle(),
        n * LandmarkTree::LEAF_BYTES
    );
    // Unshared maps would hold M·N leaves. Landmarks not re-observed since the particles'
    // lineages merged are one leaf for all of them; at most the ~5 landmarks in view, plus
    // those seen since the last few resamplings, exist in many versions.
    assert!(stats.leaves_live * 2 < M * n, "{} live leaves: little sharing", stats.leaves_live);
    assert!(f.bytes_per_particle() < (n * LandmarkTree::LEAF_BYTES) as f64);
}

/// `take_changed` diffs the best particle's tree against the version seen at the previous
/// call: exactly the landmarks whose estimate changed, appeared or disappeared.
#[test]
fn fastslam_take_changed_reports_exactly_the_changed_landmarks() {
    let config =
        FastSlamConfig { particles: 20, initial_pose: Pose2::new(3.0, -2.0, 0.5), ..Default::default() };
    let f = FastSlam::with_landmarks(config, ChaCha8Rng::seed_from_u64(4), &prior_map(100)).unwrap();
    // Usable through the trait object an agent holds.
    let mut f: Box<dyn Estimator + Send> = Box::new(f);
    assert_eq!(f.name(), "fastslam2");
    assert_eq!(f.take_changed(), (0..100).collect::<Vec<u32>>(), "first call: everything is new");
    assert!(f.take_changed().is_empty());
    f.predict(&VelocityControl { v_mps: 0.5, omega_radps: 0.0 }, 0.1).unwrap();
    let pose = f.pose();
    let sensor = fleetmap_slam::RangeBearingModel::default();
    let scan: Vec<Observation> = [17u32, 42]
        .iter()
        .map(|&id| Observation { z: sensor.predict(&pose, &f.landmark(id).unwrap().mean), id: Some(id) })
        .collect();
    f.update(&scan).unwrap();
    assert_eq!(f.take_changed(), vec![17, 42]);
    f.update(&[]).unwrap();
    // No observation: the weights, hence the best particle, and its landmarks stay as they are.
    assert!(f.take_changed().is_empty(), "an update without observations changes no landmark");
    // A new landmark appears.
    f.update(&[Observation {
        z: fleetmap_slam::RangeBearing { range_m: 2.0, bearing_rad: 0.1 },
        id: Some(500),
    }])
    .unwrap();
    assert_eq!(f.take_changed(), vec![500]);
    assert_eq!(f.landmark_count(), 101);
}
