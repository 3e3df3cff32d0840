//! Optimizes a g2o 2D pose graph file and prints one JSON object per algorithm: costs,
//! iterations, termination and wall times. Dev-only: examples may read files, the library
//! only parses the text it is given.
//!
//! ```text
//! cargo run --release -p fleetmap-slam --example posegraph_eval -- FILE.g2o [gn|lm|both]
//! ```
//!
//! `final_chi2` is `Σ e_ijᵀ Ω_ij e_ij` over the file's edges, comparable with the `final_chi2`
//! of `tools/gtsam_posegraph.py` on the same file.

use fleetmap_slam::posegraph::{Algorithm, SolverConfig, optimize, pose_graph_from_g2o};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = args.next().ok_or("usage: posegraph_eval FILE.g2o [gn|lm|both]")?;
    let which = args.next().unwrap_or_else(|| "both".into());
    let algorithms = match which.as_str() {
        "gn" => vec![Algorithm::GaussNewton],
        "lm" => vec![Algorithm::LevenbergMarquardt],
        "both" => vec![Algorithm::LevenbergMarquardt, Algorithm::GaussNewton],
        other => return Err(format!("unknown algorithm `{other}` (gn, lm, both)").into()),
    };
    let text = std::fs::read_to_string(&path).map_err(|e| format!("{path}: {e}"))?;
    for algorithm in algorithms {
        let parse_start = Instant::now();
        let mut graph = pose_graph_from_g2o(&text).map_err(|e| format!("{path}: {e}"))?;
        let parse_s = parse_start.elapsed().as_secs_f64();
        let config = SolverConfig { algorithm, ..SolverConfig::default() };
        let start = Instant::now();
        let report = optimize(&mut graph, &config)?;
        let optimize_s = start.elapsed().as_secs_f64();
        let per_iteration: Vec<String> =
            report.iterations.iter().map(|it| format!("{:?}", it.chi2)).collect();
        println!(
            concat!(
                "{{\"file\": \"{}\", \"solver\": \"fleetmap\", \"algorithm\": \"{}\", \"vertices\": {}, ",
                "\"edges\": {}, \"initial_chi2\": {:?}, \"final_chi2\": {:?}, \"iterations\": {}, ",
                "\"factorizations\": {}, \"termination\": \"{:?}\", \"parse_s\": {:?}, \"time_s\": {:?}, ",
                "\"chi2_per_iteration\": [{}]}}"
            ),
            path.replace('\\', "\\\\").replace('"', "\\\""),
            match algorithm {
                Algorithm::GaussNewton => "gn",
                Algorithm::LevenbergMarquardt => "lm",
            },
            graph.vertices().len(),
            graph.edges().len(),
            report.initial_chi2,
            report.final_chi2,
            report.iterations.len(),
            report.factorizations,
            report.termination,
            parse_s,
            optimize_s,
            per_iteration.join(", ")
        );
    }
    Ok(())
}
