//! `fleetmap-agent`: run a robot agent online (`run`) or evaluate a filter offline (`eval`).

use anyhow::Context;
use clap::{Parser, Subcommand};
use fleetmap_agent::FilterKind;
use fleetmap_agent::eval_dataset::{DatasetEvalArgs, DatasetKind};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "fleetmap-agent", version, about = "fleetmap robot agent")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run one robot online: local SLAM, messages to the server over zenoh.
    Run(fleetmap_agent::shell::RunArgs),
    /// Run one robot offline through the agent core and report accuracy and speed: a simulated
    /// scenario (`--scenario`) or a real dataset (`--dataset mrclam|victoria --path DIR`,
    /// `--dataset carmen --path FILE --filter grid-rbpf`).
    Eval(EvalCli),
    /// Exit 0 if the agent whose state directory is given was answered by the server
    /// recently (its `agent-status.json`), else 1 with the reason: a container health check.
    Health(HealthCli),
}

/// `health` flags.
#[derive(clap::Args)]
struct HealthCli {
    /// The agent's state directory (`run --state-dir`), or with `--robot-id` its
    /// `--state-root`.
    #[arg(long, env = "FLEETMAP_STATE_DIR", required_unless_present = "state_root")]
    state_dir: Option<PathBuf>,
    /// A fleet's state root (`run --state-root`); with `--robot-id auto` the robot is found as
    /// `run` finds it.
    #[arg(long, env = "FLEETMAP_STATE_ROOT", requires = "robot_id", conflicts_with = "state_dir")]
    state_root: Option<PathBuf>,
    /// Robot id (`auto`: from this machine's name, as `run --robot-id auto`).
    #[arg(long, env = "FLEETMAP_ROBOT_ID")]
    robot_id: Option<String>,
    /// Zenoh endpoint(s) `--robot-id auto` looks up this machine's name towards.
    #[arg(long, env = "FLEETMAP_CONNECT", value_delimiter = ',', default_value = "tcp/127.0.0.1:7447")]
    connect: Vec<String>,
    /// Unhealthy when the server has not answered for this long (s).
    #[arg(long, default_value_t = 30.0)]
    max_age_s: f64,
}

impl HealthCli {
    fn run(self) -> anyhow::Result<()> {
        if !(self.max_age_s.is_finite() && self.max_age_s > 0.0) {
            anyhow::bail!("--max-age-s must be a finite number > 0, not {}", self.max_age_s);
        }
        let dir = match (self.state_dir, self.state_root, self.robot_id) {
            (Some(dir), _, _) => dir,
            (None, Some(root), Some(id)) if id == "auto" => {
                root.join(fleetmap_agent::identity::discover_robot_id(&self.connect)?.robot_id)
            }
            (None, Some(root), Some(id)) => root.join(id),
            _ => anyhow::bail!("give --state-dir, or --state-root with --robot-id"),
        };
        let max_age_ms = (self.max_age_s * 1000.0) as u64;
        let status =
            fleetmap_agent::status::check_health(&dir, fleetmap_agent::shell::unix_ms_now(), max_age_ms)?;
        println!(
            "healthy: robot {} epoch {} acknowledged {:?}, {} answers",
            status.robot_id, status.epoch, status.acked_max, status.answers
        );
        Ok(())
    }
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Run(args) => {
            init_tracing();
            let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
            runtime.block_on(fleetmap_agent::shell::run(args))
        }
        Command::Eval(cli) => {
            init_tracing();
            cli.run()
        }
        Command::Health(cli) => cli.run(),
    }
}

/// `eval` takes either a simulated scenario or a dataset; the two share most flags.
#[derive(clap::Args)]
struct EvalCli {
    /// Simulated scenario: a TOML file or a shipped scenario name (e.g. `single_20`).
    #[arg(long, required_unless_present = "dataset", conflicts_with = "dataset")]
    scenario: Option<String>,
    /// Real dataset format.
    #[arg(long, value_enum, requires = "path")]
    dataset: Option<DatasetKind>,
    /// Dataset directory (`.../MRCLAM_Dataset6`, `.../victoria_park/ascii`) or CARMEN log file
    /// (`.../intel-corrected.log`).
    #[arg(long)]
    path: Option<PathBuf>,
    /// Robot: a scenario robot name (default `r1`) or an MR.CLAM robot number 1-5 (default 1).
    #[arg(long)]
    robot: Option<String>,
    /// Local filter.
    #[arg(long, value_enum)]
    filter: Option<FilterKind>,
    /// Scenarios: simulator seed (default: the scenario's own). Datasets: seed of the particle
    /// filter's random number generator (default 0).
    #[arg(long)]
    seed: Option<u64>,
    /// Particles, for particle filters.
    #[arg(long, default_value_t = 100)]
    particles: usize,
    /// SEIF: most active landmarks after sparsification.
    #[arg(long, default_value_t = 8)]
    active_landmarks: usize,
    /// Print one JSON object on stdout instead of a table.
    #[arg(long)]
    json: bool,
    /// Datasets: also write `DIR/metrics.json`, `DIR/ate.csv` and `DIR/trajectory.png` (and, for
    /// grid-rbpf, `DIR/map.png`, `DIR/map_reference.png` from the corrected poses and
    /// `DIR/map_overlay.png` of the two).
    #[arg(long, value_name = "DIR")]
    report: Option<PathBuf>,
    /// Datasets: replay at most this many seconds from the start.
    #[arg(long, value_name = "S")]
    max_seconds: Option<f64>,
    /// CARMEN: scale of the synthetic odometry noise's standard deviations (default 1; 0 feeds
    /// the corrected poses' exact increments).
    #[arg(long, value_name = "K")]
    odometry_noise_scale: Option<f64>,
}

impl EvalCli {
    fn run(self) -> anyhow::Result<()> {
        if let Some(scenario) = self.scenario {
            anyhow::ensure!(
                self.report.is_none() && self.max_seconds.is_none() && self.odometry_noise_scale.is_none(),
                "--report, --max-seconds and --odometry-noise-scale apply to --dataset runs"
            );
            let args = fleetmap_agent::eval::EvalArgs {
                scenario,
                filter: self.filter.unwrap_or(FilterKind::Seif),
                seed: self.seed,
                robot: self.robot.unwrap_or_else(|| "r1".into()),
                active_landmarks: self.active_landmarks,
                particles: self.particles,
                json: self.json,
            };
            return fleetmap_agent::eval::run(&args);
        }
        let (Some(dataset), Some(path)) = (self.dataset, self.path) else {
            anyhow::bail!("give --scenario FILE, or --dataset KIND --path DIR");
        };
        let robot = match self.robot.as_deref() {
            None => 1,
            Some(r) => r
                .trim_start_matches('r')
                .parse::<u8>()
                .ok()
                .filter(|k| (1..=5).contains(k))
                .with_context(|| format!("--robot {r:?}: MR.CLAM robots are 1-5"))?,
        };
        let args = DatasetEvalArgs {
            robot,
            filter: self.filter.unwrap_or(if dataset == DatasetKind::Carmen {
                FilterKind::GridRbpf
            } else {
                FilterKind::Ekf
            }),
            particles: self.particles,
            active_landmarks: self.active_landmarks,
            json: self.json,
            report: self.report,
            max_seconds: self.max_seconds,
            seed: self.seed.unwrap_or(0),
            odometry_noise_scale: self.odometry_noise_scale.unwrap_or(1.0),
            ..DatasetEvalArgs::new(dataset, path)
        };
        fleetmap_agent::eval_dataset::run(&args)
    }
}

fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn"));
    // Logs go to stderr so that `--json` output on stdout stays machine-readable.
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
}
