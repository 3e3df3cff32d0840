//! Success rates of `align_landmarks` on any range of seeds of the alignment tests' scenarios:
//! the validation set its thresholds were chosen on (seeds 90000–90099 by default), kept apart
//! from the test seeds (1000–1049) so the tests measure rather than fit.
//!
//! ```sh
//! cargo run --release -p fleetmap-slam --example landmark_alignment_rates -- [FIRST_SEED] [COUNT]
//! ```
//!
//! Prints, for `COUNT` overlapping pairs from `FIRST_SEED`, how many were aligned correctly
//! (< 0.3 m, < 3°), loosely, wrongly (> 1 m or > 10°) or refused, and for `2·COUNT` pairs that
//! must not be merged (disjoint halves and unrelated fields, seeds from `FIRST_SEED + 10⁶`)
//! how many were accepted and the smallest best `log₁₀ NFA` among them: the margin between
//! chance agreement and the acceptance threshold. Also how many accepted alignments were
//! conclusive (PCM accepts them alone) and how many of those were not correct.

#[path = "../tests/alignment_support/mod.rs"]
mod alignment_support;

use alignment_support::{NullScenes, OverlapScene, Tally};
use fleetmap_slam::alignment::{LandmarkAlignmentConfig, align_landmarks};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let parse = |index: usize, name: &str, default: u64| -> Result<u64, String> {
        args.get(index).map_or(Ok(default), |v| v.parse().map_err(|e| format!("{name} {v:?}: {e}")))
    };
    let (first, count) = match (parse(0, "FIRST_SEED", 90_000), parse(1, "COUNT", 100)) {
        (Ok(first), Ok(count)) if args.len() <= 2 => (first, count),
        (Err(e), _) | (_, Err(e)) => {
            eprintln!("error: {e}\nusage: landmark_alignment_rates [FIRST_SEED] [COUNT]");
            return ExitCode::from(2);
        }
        _ => {
            eprintln!("usage: landmark_alignment_rates [FIRST_SEED] [COUNT]");
            return ExitCode::from(2);
        }
    };
    let config = LandmarkAlignmentConfig::default();

    let mut overlap = Tally::default();
    // Conclusive alignments (accepted by PCM alone), and those of them not correct.
    let (mut conclusive, mut conclusive_not_correct) = (0, 0);
    for seed in first..first + count {
        let mut scene = OverlapScene::generate(seed);
        let outcome = align_landmarks(&scene.map_a, &scene.map_b, &config, &mut scene.rng)
            .expect("generated maps are valid");
        let error = overlap.classify(&outcome, &scene.a_from_b, &scene.b_points);
        if let (Some(al), Some((rot, disp))) = (outcome.aligned(), error)
            && al.conclusive
        {
            conclusive += 1;
            conclusive_not_correct += usize::from(disp >= 0.3 || rot >= 3f64.to_radians());
        }
    }

    let (mut accepted, mut smallest_log10_nfa) = (0, f64::INFINITY);
    let mut count_null = |outcome: fleetmap_slam::alignment::AlignmentOutcome| {
        accepted += usize::from(outcome.aligned().is_some());
        smallest_log10_nfa = smallest_log10_nfa.min(outcome.statistics().best_log10_nfa);
    };
    for seed in first + 1_000_000..first + 1_000_000 + count {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let scenes = NullScenes::halves(&mut rng);
        let (a, b) = &scenes.halves;
        count_null(align_landmarks(a, b, &config, &mut rng).expect("generated maps are valid"));
        let (a, b) = scenes.unrelated(&mut rng);
        count_null(align_landmarks(&a, &b, &config, &mut rng).expect("generated maps are valid"));
    }
    println!(
        "seeds {first}..{}: overlapping pairs {} correct ({:.0} %), {} loose, {} wrong, {} refused",
        first + count,
        overlap.correct,
        100.0 * overlap.correct as f64 / overlap.runs.max(1) as f64,
        overlap.loose,
        overlap.wrong,
        overlap.refused,
    );
    println!(
        "conclusive (log10 NFA <= {}): {conclusive} of the accepted, {conclusive_not_correct} of them loose or wrong",
        config.conclusive_log10_nfa
    );
    println!(
        "pairs that must not merge: {accepted} of {} accepted; smallest best log10 NFA {smallest_log10_nfa:.2} \
         (acceptance at <= {})",
        2 * count,
        config.max_log10_nfa
    );
    if overlap.wrong > 0 || accepted > 0 { ExitCode::FAILURE } else { ExitCode::SUCCESS }
}
