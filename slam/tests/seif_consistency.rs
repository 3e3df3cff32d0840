//! Consistency of the sparsified SEIF: robot-pose NEES over 50 seeded runs of a small world
//! (16 landmarks, a robot circling among them, ~5.5 landmarks in view, k = 4 so that
//! sparsification runs on almost every update), with the filter's default amortized mean
//! recovery.
//!
//! Two criteria, both at the 95 % level for a 3-dof χ²:
//! - per run, the time-averaged NEES lies in the single-sample band [0.216, 9.348] in at
//!   least 90 % of the runs;
//! - the average NEES over the 50 runs (ANEES; 50·ANEES ~ χ²₁₅₀ for a consistent filter,
//!   Bar-Shalom, Li, Kirubarajan, *Estimation with Applications to Tracking and Navigation*,
//!   §5.4) lies in its band [2.36, 3.72] at ≥ 90 % of the time steps.
//!
//! Thrun's sparsification rule fails both on this world (it is known to be overconfident:
//! Eustice, Walter, Leonard, IROS 2005); the default rule, relocation (ESEIF, Walter et al.
//! 2007), passes. Both facts are asserted below.

mod seif_common;

use fleetmap_slam::seif::{SeifConfig, SeifSlam, Sparsification};
use seif_common::{CHI2_3DOF_95, Scenario, chi2_band_95, pose_nees, run};

const RUNS: u64 = 50;
const STEPS: usize = 300;
const LANDMARKS: usize = 16;

struct Nees {
    /// Time-averaged NEES of each run.
    per_run: Vec<f64>,
    /// NEES averaged over the runs at each step.
    per_step: Vec<f64>,
}

fn nees_over_runs(sparsification: Sparsification, k: usize) -> Nees {
    let mut per_run = Vec::new();
    let mut per_step = vec![0.0; STEPS];
    for seed in 0..RUNS {
        let scenario = Scenario::circle(LANDMARKS, 1000 + seed);
        let mut seif = SeifSlam::new(SeifConfig {
            motion: scenario.motion,
            sensor: scenario.sensor,
            initial_pose: scenario.start,
            max_active_landmarks: k,
            sparsification,
            ..SeifConfig::default()
        })
        .unwrap();
        let mut sum = 0.0;
        run(&scenario, 1000 + seed, STEPS, &mut [&mut seif], |step, truth, filters| {
            let nees = pose_nees(&*filters[0], &truth.pose);
            sum += nees;
            per_step[step] += nees / RUNS as f64;
        });
        let counts = seif.sparsification_counts();
        assert!(
            counts.relocations + counts.thrun > STEPS as u64 / 2,
            "sparsification rarely ran: {counts:?}"
        );
        per_run.push(sum / STEPS as f64);
    }
    Nees { per_run, per_step }
}

/// `(runs in the 3-dof band, steps with the ANEES in its band, steps above it)`.
fn score(nees: &Nees) -> (usize, usize, usize) {
    let (lo, hi) = CHI2_3DOF_95;
    let runs_in = nees.per_run.iter().filter(|&&v| (lo..=hi).contains(&v)).count();
    let (alo, ahi) = chi2_band_95(3.0 * RUNS as f64);
    let (alo, ahi) = (alo / RUNS as f64, ahi / RUNS as f64);
    let steps_in = nees.per_step.iter().filter(|&&v| (alo..=ahi).contains(&v)).count();
    let steps_above = nees.per_step.iter().filter(|&&v| v > ahi).count();
    let mean = nees.per_step.iter().sum::<f64>() / STEPS as f64;
    println!(
        "runs with mean NEES in [{lo}, {hi}]: {runs_in}/{RUNS}; steps with ANEES in [{alo:.2}, {ahi:.2}]: \
         {steps_in}/{STEPS} ({steps_above} above); overall ANEES {mean:.2}"
    );
    (runs_in, steps_in, steps_above)
}

#[test]
fn sparsified_seif_with_relocation_is_consistent() {
    for k in [2, 4] {
        println!("relocation, k = {k}:");
        let (runs_in, steps_in, _) = score(&nees_over_runs(Sparsification::Relocation, k));
        assert!(runs_in * 10 >= RUNS as usize * 9, "k = {k}: only {runs_in}/{RUNS} runs consistent");
        assert!(steps_in * 10 >= STEPS * 9, "k = {k}: ANEES in band at only {steps_in}/{STEPS} steps");
    }
}

/// Documents the known weakness rather than a goal: if this starts failing, Thrun's rule
/// became consistent here (or the scenario stopped exercising it) and the docs must change.
#[test]
fn thrun_sparsification_is_overconfident_here() {
    println!("Thrun, k = 4:");
    let (runs_in, steps_in, steps_above) = score(&nees_over_runs(Sparsification::Thrun, 4));
    assert!(runs_in * 10 < RUNS as usize * 9 || steps_in * 10 < STEPS * 9, "Thrun's rule passed the test");
    assert!(steps_above > STEPS / 2, "ANEES above the band at only {steps_above}/{STEPS} steps");
}
