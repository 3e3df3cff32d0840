//! `fleetmap-agent eval`: one robot offline through the same [`AgentCore`] that runs online,
//! scored against the simulator's ground truth.
//!
//! Metrics (printed as a table, or one JSON object with `--json`):
//! - `ate_rmse_m`: RMSE of the estimated vs true robot position over every step (known start
//!   pose, so no alignment);
//! - `landmark_rmse_m`: RMSE of estimated landmark means vs their true positions. With known
//!   ids they are matched by id; anonymous landmarks are matched to the true landmark that
//!   produced most of the detections associated with them (landmarks born from clutter count
//!   as `spurious_landmarks`);
//! - `nees_mean`: mean robot-pose NEES (3 dof; consistent filters give ≈ 3);
//! - `association_accuracy` (anonymous mode): share of real detections associated with the
//!   estimated landmark that represents their true landmark;
//! - `wall_s`, `steps`, `steps_per_s`, `landmarks`, `messages`, `max_message_bytes`.

use crate::core::{AgentConfig, AgentCore};
use crate::filters::{FilterKind, build_estimator, params_for_scenario};
use crate::progress::Progress;
use crate::source::{SimRobotSource, load_scenario};
use anyhow::Context;
use fleetmap_proto as proto;
use fleetmap_sim::DetectionTruth;
use fleetmap_slam::metrics::{Mean, Rmse, pose_nees};
use fleetmap_slam::{Association, LandmarkId};
use nalgebra::Vector2;
use std::collections::HashMap;
use std::time::Instant;

/// Arguments of `fleetmap-agent eval`.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Scenario: a TOML file, or the name of a shipped scenario (e.g. `single_20`).
    #[arg(long)]
    pub scenario: String,
    /// Local filter.
    #[arg(long, value_enum, default_value = "seif")]
    pub filter: FilterKind,
    /// Simulator seed (default: the scenario's own).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Which robot of the scenario to run.
    #[arg(long, default_value = "r1")]
    pub robot: String,
    /// SEIF: most active landmarks after sparsification.
    #[arg(long, default_value_t = 8)]
    pub active_landmarks: usize,
    /// FastSLAM: number of particles.
    #[arg(long, default_value_t = 100)]
    pub particles: usize,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// The result of one evaluation run.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalReport {
    /// Scenario name.
    pub scenario: String,
    /// Filter name.
    pub filter: &'static str,
    /// Robot evaluated.
    pub robot: String,
    /// Seed used.
    pub seed: u64,
    /// Simulation steps run.
    pub steps: u64,
    /// Confirmed landmarks in the final map.
    pub landmarks: usize,
    /// Tentative landmarks in the final map (not scored, not published).
    pub tentative_landmarks: usize,
    /// Landmarks of the world that the robot detected at least once.
    pub landmarks_seen: usize,
    /// Estimated landmarks that stem from clutter (anonymous mode).
    pub spurious_landmarks: usize,
    /// Robot position RMSE over all steps \[m\].
    pub ate_rmse_m: Option<f64>,
    /// Landmark position RMSE of the final map \[m\].
    pub landmark_rmse_m: Option<f64>,
    /// Mean robot-pose NEES over all steps (3 dof).
    pub nees_mean: Option<f64>,
    /// Share of correctly associated real detections (anonymous mode).
    pub association_accuracy: Option<f64>,
    /// Messages the agent core produced.
    pub messages: u64,
    /// Largest encoded message \[bytes\].
    pub max_message_bytes: usize,
    /// Wall-clock time \[s\].
    pub wall_s: f64,
    /// Steps per wall-clock second.
    pub steps_per_s: f64,
}

/// Runs `fleetmap-agent eval` and prints its report.
pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let report = evaluate(args)?;
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

/// Runs one evaluation and returns its report (no printing besides the progress bar).
pub fn evaluate(args: &EvalArgs) -> anyhow::Result<EvalReport> {
    let scenario = load_scenario(&args.scenario)?;
    let seed = args.seed.unwrap_or(scenario.seed);
    let mut source = SimRobotSource::new(&scenario, seed, &args.robot)?;
    let mut params =
        params_for_scenario(source.simulation(), source.robot_index()).context("robot start pose")?;
    params.seif_active_landmarks = args.active_landmarks;
    params.particles = args.particles;
    let estimator = build_estimator(args.filter, &params)?;
    let anonymous = matches!(source.simulation().sensor().config().mode, fleetmap_sim::IdMode::Anonymous);
    let config = AgentConfig {
        robot_id: args.robot.clone(),
        scope: if anonymous { proto::IdScope::Local } else { proto::IdScope::Global },
        ..AgentConfig::default()
    };
    let mut agent = AgentCore::new(config, estimator)?;
    let world: HashMap<LandmarkId, Vector2<f64>> =
        source.simulation().world().landmarks().iter().map(|l| (l.id, Vector2::new(l.x_m, l.y_m))).collect();

    let progress = Progress::new(source.total_steps(), args.json, "steps");
    let started = Instant::now();
    let mut ate = Rmse::default();
    let mut nees = Mean::default();
    // votes[estimated id][true id or None for clutter] = detections associated.
    let mut votes: HashMap<LandmarkId, HashMap<Option<LandmarkId>, u64>> = HashMap::new();
    let mut associations: Vec<(LandmarkId, Option<LandmarkId>)> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    let (mut steps, mut messages, mut max_message_bytes) = (0u64, 0u64, 0usize);

    while let Some(sample) = source.next_sample() {
        agent.handle_control(sample.t_s, &sample.control, sample.dt_s)?;
        if !sample.observations.is_empty() {
            let report = agent.handle_observations(sample.t_s, &sample.observations)?;
            for (assoc, truth) in report.associations.iter().zip(&sample.truth) {
                let true_id = truth.landmark_id();
                if let DetectionTruth::Landmark { id, .. } = truth {
                    seen.insert(*id);
                }
                if let Association::Matched(est) | Association::New(est) = assoc {
                    *votes.entry(*est).or_default().entry(true_id).or_default() += 1;
                    associations.push((*est, true_id));
                }
            }
        }
        if let Some(envelope) = agent.poll_outbound(sample.t_s) {
            let bytes = proto::encode(&envelope).context("encoding an outbound message")?;
            max_message_bytes = max_message_bytes.max(bytes.len());
            messages += 1;
        }
        let estimator = agent.estimator();
        let pose = estimator.pose();
        ate.add((pose.translation() - sample.true_pose.translation()).norm());
        if let Some(n) = pose_nees(&pose, &estimator.pose_covariance(), &sample.true_pose) {
            nees.add(n);
        }
        steps += 1;
        progress.tick(steps);
    }
    progress.finish();
    let wall_s = started.elapsed().as_secs_f64();

    // Which true landmark each estimated landmark represents.
    let representative: HashMap<LandmarkId, Option<LandmarkId>> = votes
        .iter()
        .map(|(est, v)| {
            (*est, v.iter().max_by_key(|(t, n)| (**n, std::cmp::Reverse(**t))).and_then(|(t, _)| *t))
        })
        .collect();
    let estimator = agent.estimator();
    let mut landmark_rmse = Rmse::default();
    let mut spurious = 0;
    let mut tentative = 0;
    for estimate in estimator.landmarks() {
        if estimator.is_tentative(estimate.id) {
            tentative += 1;
            continue;
        }
        let true_id =
            if anonymous { representative.get(&estimate.id).copied().flatten() } else { Some(estimate.id) };
        match true_id.and_then(|t| world.get(&t)) {
            Some(truth) => landmark_rmse.add((estimate.mean - truth).norm()),
            None => spurious += 1,
        }
    }
    let association_accuracy = anonymous.then(|| {
        let real: Vec<_> = associations.iter().filter(|(_, t)| t.is_some()).collect();
        let correct = real.iter().filter(|(est, t)| representative.get(est).copied().flatten() == *t).count();
        correct as f64 / real.len().max(1) as f64
    });

    Ok(EvalReport {
        scenario: scenario.name.clone(),
        filter: args.filter.as_str(),
        robot: args.robot.clone(),
        seed,
        steps,
        landmarks: estimator.landmark_count() - tentative,
        tentative_landmarks: tentative,
        landmarks_seen: seen.len(),
        spurious_landmarks: spurious,
        ate_rmse_m: ate.value(),
        landmark_rmse_m: landmark_rmse.value(),
        nees_mean: nees.value(),
        association_accuracy,
        messages,
        max_message_bytes,
        wall_s,
        steps_per_s: steps as f64 / wall_s.max(1e-9),
    })
}

fn print_table(r: &EvalReport) {
    let opt = |v: Option<f64>, digits: usize| v.map_or("n/a".to_string(), |v| format!("{v:.digits$}"));
    println!("scenario            {}", r.scenario);
    println!("filter              {}", r.filter);
    println!("robot / seed        {} / {}", r.robot, r.seed);
    println!("steps               {}", r.steps);
    println!(
        "landmarks           {} (seen {}, spurious {}, tentative {})",
        r.landmarks, r.landmarks_seen, r.spurious_landmarks, r.tentative_landmarks
    );
    println!("ATE RMSE            {} m", opt(r.ate_rmse_m, 4));
    println!("landmark RMSE       {} m", opt(r.landmark_rmse_m, 4));
    println!("NEES mean (3 dof)   {}", opt(r.nees_mean, 3));
    if r.association_accuracy.is_some() {
        println!("association acc.    {}", opt(r.association_accuracy, 4));
    }
    println!("messages            {} (max {} bytes)", r.messages, r.max_message_bytes);
    println!("wall time           {:.3} s ({:.0} steps/s)", r.wall_s, r.steps_per_s);
}
