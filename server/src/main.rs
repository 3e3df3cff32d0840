//! `fleetmap-server`: run the fleet server (`run`), a self-contained demo with simulated
//! robots (`demo`), a dataset's fleet evaluation (`eval`), or the end-to-end ingest benchmark
//! (`bench-ingest`).

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};
use fleetmap_server::alignment::StartPoseMode;
use fleetmap_server::{Server, ServerConfig};

#[derive(Parser)]
#[command(name = "fleetmap-server", version, about = "fleetmap fleet server")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the server: zenoh router + fusion + HTTP API, until Ctrl-C.
    Run(RunArgs),
    /// Run the server and N simulated robots (separate zenoh sessions) in one process.
    Demo(fleetmap_server::demo::DemoArgs),
    /// Replay a dataset's whole fleet through agent cores and the server core (unknown start
    /// poses) and score it against ground truth.
    Eval(fleetmap_server::eval::FleetEvalArgs),
    /// Replay a dataset's fleet as `eval` does, then refine the merged landmark map offline by
    /// EM from the robots' logs (E: localize each robot, revisit correspondences; M: the map).
    Refine(fleetmap_server::refine::RefineArgs),
    /// Measure ingest throughput and publish-to-HTTP latency over real zenoh sessions.
    BenchIngest(fleetmap_server::bench::BenchArgs),
    /// Exit 0 if a server answers `GET /api/v1/health` with 200 within the timeout, else 1
    /// with the reason: a container health check (the image has no shell or curl).
    Health(HealthArgs),
    /// Make a fleet's certificate authority, the server's certificate and one per robot
    /// (CN = robot id), for `run --tls DIR` and `fleetmap-agent run --tls DIR`.
    Certs(fleetmap_server::certs::CertsArgs),
}

/// `health` flags.
#[derive(clap::Args)]
struct HealthArgs {
    /// The server's HTTP address.
    #[arg(long, default_value = "127.0.0.1:8080")]
    http: std::net::SocketAddr,
    /// Give up after this long (s).
    #[arg(long, default_value_t = 3.0)]
    timeout_s: f64,
}

impl HealthArgs {
    async fn run(&self) -> anyhow::Result<()> {
        if !(self.timeout_s.is_finite() && self.timeout_s > 0.0) {
            anyhow::bail!("--timeout-s must be a finite number > 0, not {}", self.timeout_s);
        }
        let ask = async {
            let mut client = fleetmap_server::http_client::HttpClient::connect(self.http).await?;
            client.get("/api/v1/health", &[]).await
        };
        let response = tokio::time::timeout(std::time::Duration::from_secs_f64(self.timeout_s), ask)
            .await
            .with_context(|| {
                format!("http://{}/api/v1/health: no answer within {} s", self.http, self.timeout_s)
            })?
            .with_context(|| format!("http://{}/api/v1/health", self.http))?;
        if response.status != 200 {
            anyhow::bail!("http://{}/api/v1/health answered {}", self.http, response.status);
        }
        println!("healthy: http://{}/api/v1/health answered 200", self.http);
        Ok(())
    }
}

/// `run` flags; each overrides the same field of `--config`.
#[derive(clap::Args)]
struct RunArgs {
    /// Zenoh endpoint(s) the router listens on (repeatable).
    #[arg(long)]
    zenoh: Vec<String>,
    /// HTTP listen address.
    #[arg(long)]
    http: Option<String>,
    /// TOML configuration file with the same fields (`zenoh`, `http`, `fleet`, ...).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Fleet served.
    #[arg(long)]
    fleet: Option<String>,
    /// Publish the merged grid as ROS 2 `nav_msgs/OccupancyGrid` over rmw_zenoh on this
    /// domain id (the `[ros2]` section of `--config` sets the rest).
    #[arg(long, value_name = "DOMAIN_ID")]
    ros2_domain: Option<u32>,
    /// The durable store: a redb file, created if missing, from which a restarted server
    /// rebuilds its map; `none` keeps everything in memory (and acknowledges nothing).
    /// Default: the config file's `store`, else `fleetmap-server.redb` in the working directory.
    #[arg(long, value_name = "PATH|none")]
    store: Option<String>,
    /// File whose first line is the bearer token HTTP reads need (`http_security.read_token`;
    /// a file, not the token, so that it does not show in the process list).
    #[arg(long)]
    read_token_file: Option<PathBuf>,
    /// File whose first line is the bearer token of the admin endpoints
    /// (`http_security.admin_token`).
    #[arg(long)]
    admin_token_file: Option<PathBuf>,
    /// The fleet's certificate directory (`fleetmap-server certs`): mutual TLS on every
    /// `--zenoh` endpoint (which must be `tls/...`), each robot's certificate allowed to publish
    /// only under its own keys.
    #[arg(long, value_name = "DIR")]
    tls: Option<PathBuf>,
    /// `estimate` when robots start at unknown poses: each robot's frame is aligned to the
    /// anchor's from the maps and sightings, and merged once aligned (`start_poses`).
    #[arg(long, value_enum)]
    start_poses: Option<StartPoseMode>,
    /// With `--start-poses estimate`: the robot whose frame is the world frame (else the first
    /// to send; `anchor_robot`).
    #[arg(long, value_name = "ROBOT_ID")]
    anchor: Option<String>,
}

/// The store `run` uses when neither `--store` nor the config file names one.
const DEFAULT_STORE: &str = "fleetmap-server.redb";

impl RunArgs {
    fn server_config(&self) -> anyhow::Result<ServerConfig> {
        let mut config = match &self.config {
            Some(path) => {
                let text =
                    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
                ServerConfig::from_toml_str(&text).with_context(|| format!("in {}", path.display()))?
            }
            None => ServerConfig::default(),
        };
        if !self.zenoh.is_empty() {
            config.zenoh = self.zenoh.clone();
        }
        if let Some(http) = &self.http {
            config.http = http.clone();
        }
        if let Some(fleet) = &self.fleet {
            config.fleet = fleet.clone();
        }
        if let Some(domain_id) = self.ros2_domain {
            config.ros2.enabled = true;
            config.ros2.domain_id = domain_id;
        }
        config.store = match (&self.store, config.store.take()) {
            (Some(flag), _) => store_path(flag),
            (None, Some(path)) => path.to_str().map_or(Some(path.clone()), store_path),
            (None, None) => Some(PathBuf::from(DEFAULT_STORE)),
        };
        let token = |path: &PathBuf| {
            fleetmap_server::http_security::read_token_file(path)
                .with_context(|| format!("reading the token file {}", path.display()))
        };
        if let Some(path) = &self.read_token_file {
            config.http_security.read_token = Some(token(path)?);
        }
        if let Some(path) = &self.admin_token_file {
            config.http_security.admin_token = Some(token(path)?);
        }
        if let Some(dir) = &self.tls {
            config.tls = Some(dir.clone());
        }
        if let Some(mode) = self.start_poses {
            config.start_poses = mode;
        }
        if let Some(anchor) = &self.anchor {
            config.anchor_robot = Some(anchor.clone());
        }
        config.validate()?;
        Ok(config)
    }
}

/// `none` means no store; anything else is the store's path.
fn store_path(setting: &str) -> Option<PathBuf> {
    (setting != "none").then(|| PathBuf::from(setting))
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_tracing();
    match cli.command {
        // The evaluation drives sans-IO cores on one thread: no runtime.
        Command::Eval(args) => fleetmap_server::eval::run(&args),
        Command::Refine(args) => fleetmap_server::refine::run(&args),
        command => tokio::runtime::Builder::new_multi_thread().enable_all().build()?.block_on(serve(command)),
    }
}

async fn serve(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Run(args) => {
            let config = args.server_config()?;
            let server = Server::start(&config).await?;
            eprintln!("fleetmap server: map at http://{}/api/v1/map", server.http_addr());
            fleetmap_agent::shell::stop_signal().await;
            let core = server.shutdown().await?;
            tracing::info!(stats = ?core.stats(), "stopped");
            Ok(())
        }
        Command::Demo(args) => {
            if let Some(report) = fleetmap_server::demo::run(&args).await? {
                println!("{}", serde_json::to_string(&report)?);
            }
            Ok(())
        }
        Command::BenchIngest(args) => {
            let report = fleetmap_server::bench::run(&args).await?;
            println!("{}", serde_json::to_string(&report)?);
            Ok(())
        }
        Command::Eval(args) => fleetmap_server::eval::run(&args),
        Command::Refine(args) => fleetmap_server::refine::run(&args),
        Command::Health(args) => args.run().await,
        Command::Certs(args) => {
            let report = fleetmap_server::certs::run(&args)?;
            for path in &report.created {
                println!("created {}", path.display());
            }
            println!("kept {} existing files", report.kept.len());
            Ok(())
        }
    }
}

fn init_tracing() {
    use tracing_subscriber::EnvFilter;
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info,zenoh=warn"));
    // Logs go to stderr so that the JSON reports on stdout stay machine-readable.
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
}
