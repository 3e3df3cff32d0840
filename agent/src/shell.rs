//! The thin tokio + zenoh shell that runs an [`AgentCore`] online (`fleetmap-agent run`).
//!
//! Three pieces, reusable on their own (the server's `demo` runs many agents in one process
//! with them, each over its own zenoh session):
//!
//! - [`client_config`] / [`open_client`]: a zenoh *client* session to the server's router.
//!   Connecting retries forever (`connect/timeout_ms = -1`), so an agent can start before
//!   the server; multicast and gossip scouting are off (the endpoint is explicit).
//! - [`Link`]: a bounded queue in front of zenoh publishers on
//!   [`robot_topic`](proto::keys::robot_topic)`(fleet, robot, kind)`, one per
//!   [`TopicKind`](proto::keys::TopicKind) (`landmarks`, `grid`, `sightings`); each message goes to the key
//!   of its body's kind. Its task waits for
//!   the session (however long opening takes), then publishes every queued message with
//!   reliability `Reliable` (zenoh's default; its setter is behind zenoh's `unstable`
//!   feature) and congestion control `Drop` (messages are state: the next one
//!   supersedes a lost one, and anti-entropy repairs the rest), landmarks at priority `Data`
//!   and grid tiles at `DataLow`. [`transport_config`] sets the transport (message size
//!   limit, lease, congestion timing) for agents and the server alike. The SLAM loop never waits on
//!   the network: when the queue is full, the message is dropped and counted.
//!   The link's task also asks the server's ack queryable
//!   ([`robot_ack_key`](proto::keys::robot_ack_key)) what it has durably stored of this robot,
//!   whenever the session connects to a router it was not connected to (the first connection,
//!   a reconnection after a server restart); [`drive`] hands each answer to the core
//!   ([`AgentCore::handle_ack`]), which marks the landmarks sent after it to be sent again.
//!   (We do not use zenoh-ext's advanced publisher/subscriber for this: its subscriber drops
//!   samples whose source sequence number restarts, and a restarted agent's does; our own
//!   `(epoch, seq)` and the ack query cover recovery instead.) A malformed or foreign ack
//!   reply is logged and ignored. Between reconnections the link asks again every
//!   [`ACK_REFRESH_PERIOD`]; those answers only trim the outbox ([`Link::take_watermark`]),
//!   they do not make the core resend (what is in flight would look lost).
//! - The outbox (`--state-dir`, [`crate::outbox`]): a [`RobotAgent`] whose epoch continues
//!   across restarts records every message it builds in its outbox and saves it *before*
//!   returning the message, so nothing reaches the link that a crash could lose; acks trim it,
//!   a message the link refuses stays pending, and a restarted agent's core sends what the
//!   outbox held first ([`AgentCore::queue_replay`]).
//! - [`drive`]: the agent loop. It steps a [`RobotAgent`] (an [`AgentCore`] for landmark
//!   filters or a [`GridCore`] for `grid-rbpf`, and its [`SimRobotSource`]) through the
//!   scenario paced at `speed` simulated seconds per wall second, hands every due message to
//!   the link, and at the end flushes the whole final map (enough messages for the
//!   round-robin share to cover every landmark or tile).

use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use fleetmap_proto as proto;
use fleetmap_sim::Scenario;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use crate::core::{AckOutcome, AgentConfig, AgentCore};
use crate::filters::{FilterKind, build_estimator, params_for_scenario};
use crate::grid_core::{GridAckOutcome, GridCore, GridCoreConfig};
use crate::outbox::{Outbox, OutboxStats};
use crate::source::{CarmenSource, RobotSample, SimRobotSource, load_scenario};
use crate::state::AgentState;
use crate::status::StatusFile;
use fleetmap_slam::gridslam::GridSlamConfig;
use rand::SeedableRng;

/// Arguments of `fleetmap-agent run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// Zenoh endpoint of the server's router (repeatable; comma-separated in the environment).
    #[arg(long, env = "FLEETMAP_CONNECT", value_delimiter = ',', default_value = "tcp/127.0.0.1:7447")]
    pub connect: Vec<String>,
    /// This robot's id; must be a robot of the scenario (`r1`, `r2`, ...); any fleet robot id
    /// with `--carmen`. `auto`: `r<n>` from this machine's name ending in `_<n>` or `-<n>`, as
    /// replicas of a container service are named (see `identity.rs`).
    #[arg(long, env = "FLEETMAP_ROBOT_ID")]
    pub robot_id: String,
    /// Scenario: a TOML file, or the name of a shipped scenario (e.g. `fleet_4_200`).
    #[arg(long, env = "FLEETMAP_SCENARIO", required_unless_present = "carmen", conflicts_with = "carmen")]
    pub scenario: Option<String>,
    /// Replay this CARMEN laser log (e.g. `intel-corrected.log`) as one lidar robot instead of
    /// a scenario: its scans at the log's times (paced by `--speed`), with seeded noisy odometry
    /// between its corrected poses, as `fleetmap-agent eval --dataset carmen` feeds its filter.
    /// Needs `--filter grid-rbpf`.
    #[arg(long, value_name = "LOG", conflicts_with_all = ["robots", "duration_s"])]
    pub carmen: Option<PathBuf>,
    /// With `--carmen`: scale of the odometry noise's standard deviation (default 1; 0: exact
    /// increments).
    #[arg(long, value_name = "K")]
    pub odometry_noise_scale: Option<f64>,
    /// With `--carmen`: replay only piece `K` of the log cut into `N` consecutive pieces, as
    /// robot `rK` of `fleetmap-server eval --dataset carmen --robots N` does (1-based).
    #[arg(long, value_name = "K/N", requires = "carmen")]
    pub piece: Option<String>,
    /// With `--piece`: how much consecutive pieces overlap, as a fraction of a piece.
    #[arg(long, value_name = "F", default_value_t = 0.2)]
    pub overlap: f64,
    /// With `--carmen`: start at the origin of the robot's own frame instead of the log's
    /// corrected pose, so that nothing of the log's frame reaches the fleet (a server with
    /// `--start-poses estimate` must find where it is).
    #[arg(long, requires = "carmen")]
    pub own_frame: bool,
    /// Regenerate the scenario for this many robots (its paths are laid out for the count), so
    /// a fleet can be scaled without a scenario file per size. Every agent of a fleet must use
    /// the same.
    #[arg(long, env = "FLEETMAP_ROBOTS", value_name = "N")]
    pub robots: Option<usize>,
    /// Run the scenario this long instead of its own duration (simulated s) (its robots
    /// keep looping their paths): a fleet left running, a test that must outlast its faults.
    #[arg(long, env = "FLEETMAP_DURATION_S", value_name = "S")]
    pub duration_s: Option<f64>,
    /// Local filter (`grid-rbpf` needs a scenario with a `[lidar]`, e.g. `office`, or `--carmen`).
    #[arg(long, env = "FLEETMAP_FILTER", value_enum, default_value = "seif")]
    pub filter: FilterKind,
    /// Particles, for particle filters (default: 100 for FastSLAM, 30 for grid-rbpf).
    #[arg(long)]
    pub particles: Option<usize>,
    /// Simulator seed (default: the scenario's own). Every agent of a fleet must use the same.
    #[arg(long, env = "FLEETMAP_SEED")]
    pub seed: Option<u64>,
    /// Simulated seconds per wall-clock second; 0 runs as fast as possible.
    #[arg(long, env = "FLEETMAP_SPEED", default_value_t = 1.0)]
    pub speed: f64,
    /// Fleet name (first key chunk after `fleetmap/`).
    #[arg(long, env = "FLEETMAP_FLEET", default_value = proto::keys::DEFAULT_FLEET)]
    pub fleet: String,
    /// Agent incarnation (default: milliseconds since the Unix epoch, so a restart without
    /// state supersedes the previous run).
    #[arg(long, conflicts_with = "state_dir")]
    pub epoch: Option<u64>,
    /// Directory of this robot's persisted `(robot id, epoch, seq)` (created if missing): a
    /// restarted agent continues its sequence numbers, and its epoch where its map allows it
    /// (see `state.rs`); such an agent also keeps its outbox there (what the server has not
    /// acknowledged yet, sent first after a restart; see `outbox.rs`). Without it every start
    /// is a new epoch.
    #[arg(long, value_name = "DIR", conflicts_with = "state_root")]
    pub state_dir: Option<PathBuf>,
    /// `--state-dir DIR/<robot id>`: one directory for a fleet's replicas (a volume shared by
    /// `--robot-id auto` agents), a state directory per robot inside it.
    #[arg(long, env = "FLEETMAP_STATE_ROOT", value_name = "DIR")]
    pub state_root: Option<PathBuf>,
    /// The fleet's certificate directory (`fleetmap-server certs`): connect over mutual TLS with
    /// this robot's certificate (`DIR/robots/<id>/`), trusting only `DIR/ca.pem`. Every
    /// `--connect` endpoint must then be `tls/HOST:PORT`.
    #[arg(long, env = "FLEETMAP_TLS_DIR", value_name = "DIR")]
    pub tls: Option<PathBuf>,
    /// Exit once the scenario is done and the final map is flushed, instead of re-sending
    /// the final map every publish period until Ctrl-C.
    #[arg(long)]
    pub exit_when_done: bool,
}

/// Runs `fleetmap-agent run` until the scenario is done (and, without
/// [`RunArgs::exit_when_done`], until Ctrl-C).
pub async fn run(args: RunArgs) -> anyhow::Result<()> {
    if !proto::keys::valid_fleet(&args.fleet) {
        anyhow::bail!("invalid fleet name {:?}", args.fleet);
    }
    if !(args.speed.is_finite() && args.speed >= 0.0) {
        anyhow::bail!("--speed must be a finite number >= 0, not {}", args.speed);
    }
    let mut args = args;
    if args.robot_id == "auto" {
        let found = crate::identity::discover_robot_id(&args.connect)?;
        tracing::info!(robot = %found.robot_id, name = %found.name, source = %found.source, "robot id from this machine's name");
        args.robot_id = found.robot_id;
    }
    if let Some(root) = &args.state_root {
        args.state_dir = Some(root.join(&args.robot_id));
    }
    let mut agent = match (&args.carmen, &args.scenario) {
        (Some(log), _) => carmen_agent(&args, log)?,
        (None, Some(name)) => scenario_agent(&args, name)?,
        (None, None) => anyhow::bail!("give --scenario or --carmen"),
    };
    let epoch = agent.epoch();
    let config = match &args.tls {
        Some(dir) => client_config_tls(&args.connect, &crate::tls::FleetTls::new(dir), &args.robot_id)?,
        None => {
            crate::tls::check_endpoints(&args.connect, false)?;
            client_config(&args.connect)?
        }
    };
    tracing::info!(robot = %args.robot_id, connect = ?args.connect, epoch, tls = args.tls.is_some(), "agent starting; connecting in the background");
    let link = Link::spawn(open_client(config), &args.fleet, &args.robot_id, Link::DEFAULT_CAPACITY);

    let options = DriveOptions { speed: args.speed, ..DriveOptions::default() };
    let interrupted = tokio::select! {
        report = drive(&mut agent, &link, &options) => {
            let report = report?;
            tracing::info!(?report, "scenario done");
            false
        }
        () = stop_signal() => true,
    };
    if !interrupted && !args.exit_when_done {
        tracing::info!("re-sending the final map every publish period until Ctrl-C");
        tokio::select! {
            result = heartbeat(&mut agent, &link) => result?,
            () = stop_signal() => {}
        }
    }
    let summary = link.finish(Duration::from_secs(2)).await?;
    agent.save_outbox()?;
    tracing::info!(?summary, outbox = ?agent.outbox().map(|o| (o.len(), o.stats())), "agent stopped");
    Ok(())
}

/// The robot of `run --scenario`.
fn scenario_agent(args: &RunArgs, name: &str) -> anyhow::Result<RobotAgent> {
    if args.odometry_noise_scale.is_some() || args.piece.is_some() || args.own_frame {
        anyhow::bail!(
            "--odometry-noise-scale, --piece and --own-frame apply to --carmen only (a scenario sets its own noise and start poses)"
        );
    }
    let mut scenario = load_scenario(name)?;
    if let Some(robots) = args.robots {
        scenario.robots.count = Some(robots);
    }
    if let Some(duration_s) = args.duration_s {
        scenario.duration_s = duration_s;
    }
    scenario.validate().with_context(|| {
        format!("scenario {name:?} with --robots {:?} --duration-s {:?}", args.robots, args.duration_s)
    })?;
    let seed = args.seed.unwrap_or(scenario.seed);
    match &args.state_dir {
        None => {
            let epoch = args.epoch.unwrap_or_else(default_epoch);
            RobotAgent::with_particles(&scenario, seed, &args.robot_id, args.filter, epoch, args.particles)
        }
        Some(dir) => {
            RobotAgent::with_state_dir(&scenario, seed, &args.robot_id, args.filter, args.particles, dir)
        }
    }
}

/// `--piece K/N` of a log of `scans` scans, overlapping by `overlap`: the scans' indices.
fn parse_piece(text: &str, overlap: f64, scans: usize) -> anyhow::Result<std::ops::Range<usize>> {
    let bad = || anyhow::anyhow!("--piece {text:?}: expected K/N with 1 <= K <= N, e.g. 2/3");
    let (k, n) = text.split_once('/').ok_or_else(bad)?;
    let (k, n): (usize, usize) = (k.trim().parse().map_err(|_| bad())?, n.trim().parse().map_err(|_| bad())?);
    if k == 0 || k > n {
        return Err(bad());
    }
    if !(0.0..1.0).contains(&overlap) {
        anyhow::bail!("--overlap {overlap} must be in [0, 1)");
    }
    if scans < 2 * n {
        anyhow::bail!("{scans} scans are too few for {n} pieces");
    }
    Ok(crate::eval_carmen::pieces(scans, n, overlap)[k - 1].clone())
}

/// The robot of `run --carmen LOG`; its seed defaults to 1, as `eval`'s.
fn carmen_agent(args: &RunArgs, log: &std::path::Path) -> anyhow::Result<RobotAgent> {
    if !args.filter.is_grid() {
        anyhow::bail!(
            "--filter {}: a CARMEN log holds laser scans, not landmarks; use --filter grid-rbpf",
            args.filter.as_str()
        );
    }
    let noise = crate::eval_carmen::scaled_odometry_noise(args.odometry_noise_scale.unwrap_or(1.0))?;
    let seed = args.seed.unwrap_or(1);
    let mut source = CarmenSource::load(log, &noise, seed)?;
    let piece = match &args.piece {
        None => None,
        Some(text) => Some(parse_piece(text, args.overlap, source.scans())?),
    };
    if piece.is_some() || args.own_frame {
        source.restrict(piece.unwrap_or(0..source.scans()), args.own_frame)?;
    }
    match &args.state_dir {
        None => {
            let epoch = args.epoch.unwrap_or_else(default_epoch);
            RobotAgent::carmen(source, seed, &args.robot_id, epoch, args.particles)
        }
        Some(dir) => RobotAgent::carmen_with_state_dir(source, seed, &args.robot_id, args.particles, dir),
    }
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM, what `docker stop` and systemd send: a process
/// that is PID 1 in a container has no default action for SIGTERM, so without this it would
/// be killed only after the stop timeout, without its final flush.
pub async fn stop_signal() {
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM; stopping on Ctrl-C only");
                std::future::pending::<()>().await;
            }
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("Ctrl-C: stopping"),
        () = terminate => tracing::info!("SIGTERM: stopping"),
    }
}

/// Milliseconds since the Unix epoch: a fresh epoch for each start of an agent.
pub fn default_epoch() -> u64 {
    unix_ms_now()
}

/// The wall clock \[ms since the Unix epoch\] (0 before 1970).
pub fn unix_ms_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}

/// A zenoh client configuration connecting to `endpoints`: retries forever (so `open` waits
/// for a router that is not up yet, and reconnects after it restarts), no scouting, and the
/// fleet's [`transport_config`].
pub fn client_config(endpoints: &[String]) -> anyhow::Result<zenoh::Config> {
    if endpoints.is_empty() {
        anyhow::bail!("no zenoh endpoint to connect to");
    }
    let config = serde_json::json!({
        "mode": "client",
        "connect": {
            "endpoints": endpoints,
            "timeout_ms": -1,
            "exit_on_failure": false,
            // Reconnect quickly after a server restart (its fusion resumes from its store and
            // the ack query tells the agent what to resend), but a fleet of robots retrying a
            // down server costs at most one attempt per robot per second.
            "retry": { "period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2.0 },
        },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": transport_config(),
    });
    zenoh::Config::from_json5(&config.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh client config {config}: {e}"))
}

/// [`client_config`] over mutual TLS as robot `robot_id` of the fleet whose certificates are
/// `tls` (see [`crate::tls`]); every endpoint must be `tls/...`.
pub fn client_config_tls(
    endpoints: &[String],
    tls: &crate::tls::FleetTls,
    robot_id: &str,
) -> anyhow::Result<zenoh::Config> {
    crate::tls::check_endpoints(endpoints, true)?;
    let mut config = client_config(endpoints)?;
    let section = tls.client_section(robot_id)?;
    config
        .insert_json5("transport/link/tls", &section.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh TLS config {section}: {e}"))?;
    Ok(config)
}

/// Largest zenoh message a fleetmap session reassembles \[bytes\]: eight times the largest
/// envelope ([`proto::MAX_MESSAGE_BYTES`]), room for zenoh's own framing and key expressions.
/// Every fleetmap payload is at most [`proto::MAX_MESSAGE_BYTES`] (an ack
/// [`proto::MAX_ACK_BYTES`]), so anything larger is not ours and is dropped by the transport
/// before it is buffered (zenoh's default allows 1 GiB per message).
pub const MAX_ZENOH_MESSAGE_BYTES: usize = 8 * proto::MAX_MESSAGE_BYTES;

/// Link lease \[ms\]: a link silent this long is closed (keep-alives are sent 4 times per
/// lease). 5 s instead of zenoh's 10 s: a robot notices a dead server (and starts reconnecting)
/// within 5 s, while a Wi-Fi roaming gap of a second or two does not tear the session down.
pub const ZENOH_LEASE_MS: u64 = 5_000;

/// The transport section of every fleetmap zenoh configuration (agents and the server's
/// router): see the constants for why.
pub fn transport_config() -> serde_json::Value {
    serde_json::json!({
        "unicast": {
            // Opening or accepting a link that takes longer than this is retried; a fleet on a
            // LAN or Wi-Fi completes the handshake in milliseconds.
            "open_timeout": 5_000,
            "accept_timeout": 5_000,
            // QoS (per-message priority) on: landmark messages overtake grid tiles, ack queries
            // overtake both (see `Link` and `query_ack`).
            "qos": { "enabled": true },
        },
        "link": {
            "tx": {
                "lease": ZENOH_LEASE_MS,
                "keep_alive": 4,
                "queue": {
                    "congestion_control": {
                        // Our map messages are `CongestionControl::Drop`: state, superseded by
                        // the next one, so under congestion wait at most 1 ms for a batch and
                        // drop (the round-robin and the ack query repair the loss).
                        "drop": { "wait_before_drop": 1_000, "max_wait_before_drop_fragments": 50_000 },
                        // Ack queries and replies are `Block` (tiny and rare): a link that cannot
                        // take one for 5 s is closed and reopened rather than left stuck.
                        "block": { "wait_before_close": 5_000_000 },
                    },
                },
            },
            "rx": { "max_message_size": MAX_ZENOH_MESSAGE_BYTES },
        },
    })
}

/// Opens a zenoh session with `config`; with [`client_config`] this waits until a router
/// is reachable.
pub async fn open_client(config: zenoh::Config) -> anyhow::Result<zenoh::Session> {
    zenoh::open(config).await.map_err(|e| anyhow::anyhow!("opening the zenoh session: {e}"))
}

/// Grid RBPF particles of `run` and `demo` when not given.
pub const DEFAULT_GRID_PARTICLES: usize = 30;

/// What maps a robot: a landmark filter in an [`AgentCore`], or the grid RBPF in a [`GridCore`].
/// Both boxed: the cores differ in size by hundreds of bytes, and a robot has one of them.
enum Mapper {
    Landmarks(Box<AgentCore>),
    Grid(Box<GridCore>),
}

/// Where a robot's data comes from.
enum Source {
    Sim(Box<SimRobotSource>),
    Carmen(Box<CarmenSource>),
}

impl Source {
    fn next_sample(&mut self) -> Option<RobotSample> {
        match self {
            Source::Sim(sim) => sim.next_sample(),
            Source::Carmen(log) => log.next_sample(),
        }
    }

    /// The source's time now: the end of the data once it is done [s].
    fn t_s(&self) -> f64 {
        match self {
            Source::Sim(sim) => sim.simulation().t_s(),
            Source::Carmen(log) => log.end_t_s(),
        }
    }
}

/// One robot: its agent core (landmark or grid), its data source (a simulated robot or a
/// replayed log) and, with `--state-dir`, its persisted state and (if its epoch continues) its
/// outbox.
pub struct RobotAgent {
    mapper: Mapper,
    source: Source,
    state: Option<AgentState>,
    outbox: Option<Outbox>,
    /// Whether the last outbox write failed (logged once until one succeeds).
    outbox_failing: bool,
    /// With a state directory: the status file (what the server last acknowledged).
    status: Option<StatusFile>,
}

impl RobotAgent {
    /// Robot `robot_id` of `scenario` (simulated with `seed`) running a `filter` estimator
    /// from its known start pose, publishing as incarnation `epoch`. Landmark ids are
    /// `Global` in known-id scenarios, `Local` in anonymous ones.
    pub fn new(
        scenario: &Scenario,
        seed: u64,
        robot_id: &str,
        filter: FilterKind,
        epoch: u64,
    ) -> anyhow::Result<Self> {
        Self::with_particles(scenario, seed, robot_id, filter, epoch, None)
    }

    /// [`RobotAgent::new`] with `particles` for a particle filter (`None`: its default). A
    /// `grid-rbpf` robot maps its lidar scans with [`DEFAULT_GRID_PARTICLES`] by default, its
    /// filter seeded with `seed`, and needs a scenario with a lidar.
    pub fn with_particles(
        scenario: &Scenario,
        seed: u64,
        robot_id: &str,
        filter: FilterKind,
        epoch: u64,
        particles: Option<usize>,
    ) -> anyhow::Result<Self> {
        let source = SimRobotSource::new(scenario, seed, robot_id)?;
        let mut params =
            params_for_scenario(source.simulation(), source.robot_index()).context("robot start pose")?;
        if filter.is_grid() {
            let robot_from_sensor = source.robot_from_sensor().with_context(|| {
                format!(
                    "filter grid-rbpf needs a lidar, and scenario {:?} has none",
                    source.simulation().name()
                )
            })?;
            let config = GridCoreConfig { robot_id: robot_id.to_owned(), epoch, ..GridCoreConfig::default() };
            let slam = GridSlamConfig {
                particles: particles.unwrap_or(DEFAULT_GRID_PARTICLES),
                ..GridSlamConfig::default()
            };
            let rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let core = GridCore::new(config, slam, params.initial_pose, robot_from_sensor, rng)?;
            return Ok(Self::wrap(Mapper::Grid(Box::new(core)), source));
        }
        if let Some(particles) = particles {
            params.particles = particles;
        }
        let estimator = build_estimator(filter, &params)?;
        let anonymous = matches!(source.simulation().sensor().config().mode, fleetmap_sim::IdMode::Anonymous);
        let config = AgentConfig {
            robot_id: robot_id.to_owned(),
            epoch,
            scope: if anonymous { proto::IdScope::Local } else { proto::IdScope::Global },
            ..AgentConfig::default()
        };
        Ok(Self::wrap(Mapper::Landmarks(Box::new(AgentCore::new(config, estimator)?)), source))
    }

    /// A robot without a state directory.
    fn wrap(mapper: Mapper, source: SimRobotSource) -> Self {
        Self::wrap_source(mapper, Source::Sim(Box::new(source)))
    }

    fn wrap_source(mapper: Mapper, source: Source) -> Self {
        Self { mapper, source, state: None, outbox: None, outbox_failing: false, status: None }
    }

    /// Robot `robot_id` replaying the CARMEN log `source` with the grid RBPF
    /// ([`crate::eval_carmen::carmen_slam_config`], `particles` or [`DEFAULT_GRID_PARTICLES`],
    /// seeded with `seed`), starting at the log's first corrected pose, publishing as
    /// incarnation `epoch`.
    pub fn carmen(
        source: CarmenSource,
        seed: u64,
        robot_id: &str,
        epoch: u64,
        particles: Option<usize>,
    ) -> anyhow::Result<Self> {
        let config = GridCoreConfig { robot_id: robot_id.to_owned(), epoch, ..GridCoreConfig::default() };
        let slam = crate::eval_carmen::carmen_slam_config(particles.unwrap_or(DEFAULT_GRID_PARTICLES));
        let rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // The laser poses are the robot's: the log's scans are in the laser frame.
        let core = GridCore::new(config, slam, source.start_pose(), fleetmap_slam::Pose2::identity(), rng)?;
        Ok(Self::wrap_source(Mapper::Grid(Box::new(core)), Source::Carmen(Box::new(source))))
    }

    /// Wraps an existing core and source.
    pub fn from_parts(core: AgentCore, source: SimRobotSource) -> Self {
        Self::wrap(Mapper::Landmarks(Box::new(core)), source)
    }

    /// Wraps an existing grid core and source.
    pub fn from_grid_parts(core: GridCore, source: SimRobotSource) -> Self {
        Self::wrap(Mapper::Grid(Box::new(core)), source)
    }

    /// [`RobotAgent::with_particles`] with its state in `dir` (`run --state-dir`): the epoch and
    /// first seq come from the [`AgentState`] there, and a robot that continues its epoch
    /// ([`RobotAgent::may_continue_epoch`]) opens its [`Outbox`] there, whose entries its core
    /// sends before its own. A robot that takes a new epoch keeps no outbox (the server drops
    /// every entry of the old epoch): an outbox file left in `dir` is removed. Errors name the
    /// directory and the file.
    pub fn with_state_dir(
        scenario: &Scenario,
        seed: u64,
        robot_id: &str,
        filter: FilterKind,
        particles: Option<usize>,
        dir: &std::path::Path,
    ) -> anyhow::Result<Self> {
        let continue_epoch = Self::may_continue_epoch(scenario, filter);
        Self::open_state_dir(dir, robot_id, continue_epoch, |epoch| {
            Self::with_particles(scenario, seed, robot_id, filter, epoch, particles)
        })
    }

    /// [`RobotAgent::carmen`] with its state in `dir`, as [`RobotAgent::with_state_dir`]; a
    /// grid robot takes a new epoch on every start.
    pub fn carmen_with_state_dir(
        source: CarmenSource,
        seed: u64,
        robot_id: &str,
        particles: Option<usize>,
        dir: &std::path::Path,
    ) -> anyhow::Result<Self> {
        Self::open_state_dir(dir, robot_id, false, |epoch| {
            Self::carmen(source, seed, robot_id, epoch, particles)
        })
    }

    /// Opens the state in `dir`, builds the robot with the epoch it gives, and attaches the
    /// state, the status file and (if the epoch continues) the outbox.
    fn open_state_dir(
        dir: &std::path::Path,
        robot_id: &str,
        continue_epoch: bool,
        build: impl FnOnce(u64) -> anyhow::Result<Self>,
    ) -> anyhow::Result<Self> {
        let context = || format!("state directory {}", dir.display());
        let (state, start) =
            AgentState::open(dir, robot_id, continue_epoch, default_epoch()).with_context(context)?;
        tracing::info!(path = %state.path().display(), ?start, "agent state loaded");
        let mut agent = build(start.epoch)?;
        agent.persist_state(state, start.first_seq);
        agent.status =
            Some(StatusFile::create(dir, robot_id, start.epoch, unix_ms_now()).with_context(context)?);
        if !continue_epoch {
            if Outbox::discard(dir).with_context(context)? {
                tracing::info!(dir = %dir.display(), epoch = start.epoch, "removed the outbox of an earlier epoch: this robot takes a new epoch on every start");
            }
            return Ok(agent);
        }
        let (outbox, opened) = Outbox::open(dir, robot_id, start.epoch).with_context(context)?;
        if let Some(discarded) = opened.discarded {
            tracing::warn!(
                path = %outbox.path().display(),
                outbox_epoch = discarded.epoch,
                entries = discarded.entries,
                epoch = start.epoch,
                "not replaying an outbox of another epoch: the server drops that epoch's entries"
            );
        }
        if let Mapper::Landmarks(core) = &mut agent.mapper {
            let queued = core.queue_replay(outbox.entries());
            if queued > 0 {
                tracing::info!(path = %outbox.path().display(), queued, "outbox loaded: sending what the server had not acknowledged first");
            }
        }
        agent.outbox = Some(outbox);
        Ok(agent)
    }

    /// Whether a restarted `filter` agent of `scenario` may continue its stored epoch: its
    /// landmarks have fleet-wide ids (a known-id scenario) in the world frame, so the new
    /// run's entries are about the same landmarks as the server's entries of the old run.
    /// A grid robot's tile versions restart, and local ids mean other landmarks: those take a
    /// new epoch.
    pub fn may_continue_epoch(scenario: &Scenario, filter: FilterKind) -> bool {
        !filter.is_grid() && !matches!(scenario.sensor.mode, fleetmap_sim::IdMode::Anonymous)
    }

    /// From now on, numbers messages from `first_seq` on and keeps `state`'s seq reservation
    /// ahead of them (see [`crate::state`]).
    pub fn persist_state(&mut self, state: AgentState, first_seq: u64) {
        match &mut self.mapper {
            Mapper::Landmarks(core) => core.skip_to_seq(first_seq),
            Mapper::Grid(core) => core.skip_to_seq(first_seq),
        }
        self.state = Some(state);
    }

    /// The epoch it publishes as.
    pub fn epoch(&self) -> u64 {
        match &self.mapper {
            Mapper::Landmarks(core) => core.config().epoch,
            Mapper::Grid(core) => core.config().epoch,
        }
    }

    /// Sequence number of its next message.
    pub fn next_seq(&self) -> u64 {
        match &self.mapper {
            Mapper::Landmarks(core) => core.next_seq(),
            Mapper::Grid(core) => core.next_seq(),
        }
    }

    /// Writes a new seq reservation if the next message's seq is not covered yet.
    fn reserve_next_seq(&mut self) -> anyhow::Result<()> {
        let next = self.next_seq();
        if let Some(state) = &mut self.state {
            state.reserve(next)?;
        }
        Ok(())
    }

    /// Hands the server's acknowledgement after a (re)connection to the core (see
    /// [`AgentCore::handle_ack`], [`GridCore::handle_ack`]), which resends what was sent after
    /// it, and to the outbox ([`RobotAgent::handle_watermark`]).
    pub fn handle_ack(&mut self, stored: Option<proto::StoredSeq>) {
        let robot = self.robot_id().to_owned();
        let newer_epoch = match &mut self.mapper {
            Mapper::Landmarks(core) => match core.handle_ack(stored) {
                AckOutcome::Resend { landmarks, retractions } => {
                    let replays = core.replay_queued();
                    tracing::info!(%robot, ?stored, landmarks, retractions, replays, "server ack: resending what it lacks");
                    None
                }
                AckOutcome::NewerEpochOnServer { server_epoch } => Some((core.config().epoch, server_epoch)),
            },
            Mapper::Grid(core) => match core.handle_ack(stored) {
                GridAckOutcome::Resend { tiles, retractions } => {
                    tracing::info!(%robot, ?stored, tiles, retractions, "server ack: resending the tiles it lacks");
                    None
                }
                GridAckOutcome::NewerEpochOnServer { server_epoch } => {
                    Some((core.config().epoch, server_epoch))
                }
            },
        };
        if let Some((epoch, server_epoch)) = newer_epoch {
            tracing::warn!(
                %robot,
                epoch,
                server_epoch,
                "the server holds a newer epoch of this robot: it will ignore these messages"
            );
        }
        self.handle_watermark(stored);
    }

    /// Trims the outbox by an ack (any answer, also the link's periodic ones): entries last
    /// sent at or below it are stored by the server. Without an outbox, nothing.
    pub fn handle_watermark(&mut self, stored: Option<proto::StoredSeq>) {
        if let Some(status) = &mut self.status {
            status.answered(stored, unix_ms_now());
        }
        if let Some(outbox) = &mut self.outbox {
            let trimmed = outbox.acknowledged(stored);
            tracing::debug!(?stored, trimmed, pending = outbox.len(), "outbox trimmed by the server's ack");
        }
    }

    /// The link refused `envelope` (its queue was full): the outbox keeps its entries as
    /// never sent, so no ack removes them before a later message carries them.
    pub fn refused(&mut self, envelope: &proto::Envelope) {
        if let Some(outbox) = &mut self.outbox {
            outbox.refused(envelope.seq);
        }
    }

    /// The outbox (`None` without `--state-dir`, or for a robot that takes a new epoch on every
    /// start).
    pub fn outbox(&self) -> Option<&Outbox> {
        self.outbox.as_ref()
    }

    /// Writes the outbox if it changed since it was last written (the trims of acks are
    /// otherwise written with the next message).
    pub fn save_outbox(&mut self) -> anyhow::Result<()> {
        if let Some(outbox) = &mut self.outbox {
            outbox.save()?;
        }
        Ok(())
    }

    /// An earlier run's entries the core has still to send (0 without an outbox).
    pub fn replay_queued(&self) -> usize {
        match &self.mapper {
            Mapper::Landmarks(core) => core.replay_queued(),
            Mapper::Grid(_) => 0,
        }
    }

    /// Records `envelope` in the outbox and writes it, before the message is handed out. A
    /// failed write (disk full, read-only) is logged once and the message still goes: mapping
    /// goes on without the crash protection, and the next write retries with everything.
    fn record_outbound(&mut self, envelope: &proto::Envelope) {
        if let Some(status) = &mut self.status {
            status.sent(envelope.seq);
        }
        let Some(outbox) = &mut self.outbox else { return };
        outbox.record(envelope);
        match outbox.save() {
            Ok(_) if self.outbox_failing => {
                tracing::info!(path = %outbox.path().display(), "outbox written again");
                self.outbox_failing = false;
            }
            Ok(_) => {}
            Err(e) if !self.outbox_failing => {
                tracing::warn!("{e}: sending without a saved outbox until a write succeeds");
                self.outbox_failing = true;
            }
            Err(_) => {}
        }
    }

    /// The landmark agent core (`None` for a grid robot).
    pub fn core(&self) -> Option<&AgentCore> {
        match &self.mapper {
            Mapper::Landmarks(core) => Some(core),
            Mapper::Grid(_) => None,
        }
    }

    /// The grid core (`None` for a landmark robot).
    pub fn grid_core(&self) -> Option<&GridCore> {
        match &self.mapper {
            Mapper::Grid(core) => Some(core),
            Mapper::Landmarks(_) => None,
        }
    }

    /// The simulated robot it runs (`None` when it replays a log).
    pub fn sim_source(&self) -> Option<&SimRobotSource> {
        match &self.source {
            Source::Sim(sim) => Some(sim),
            Source::Carmen(_) => None,
        }
    }

    /// The robot id.
    pub fn robot_id(&self) -> &str {
        match &self.mapper {
            Mapper::Landmarks(core) => &core.config().robot_id,
            Mapper::Grid(core) => &core.config().robot_id,
        }
    }

    /// Minimum time between two messages [s].
    fn publish_period_s(&self) -> f64 {
        match &self.mapper {
            Mapper::Landmarks(core) => core.config().publish_period_s,
            Mapper::Grid(core) => core.config().publish_period_s,
        }
    }

    /// The source's next sample (`None` once the scenario is done).
    pub fn next_sample(&mut self) -> Option<RobotSample> {
        self.source.next_sample()
    }

    /// Feeds one simulated step to the core; returns the message due, if any. With an outbox
    /// the message is recorded and the outbox written before it is returned (a failed write is
    /// logged, not returned): hand it to the link afterwards, and call [`RobotAgent::refused`]
    /// if the link refuses it.
    pub fn step(&mut self, sample: &RobotSample) -> anyhow::Result<Option<proto::Envelope>> {
        self.reserve_next_seq()?;
        let envelope = self.step_core(sample)?;
        if let Some(envelope) = &envelope {
            self.record_outbound(envelope);
        }
        Ok(envelope)
    }

    fn step_core(&mut self, sample: &RobotSample) -> anyhow::Result<Option<proto::Envelope>> {
        match &mut self.mapper {
            Mapper::Landmarks(core) => {
                core.handle_control(sample.t_s, &sample.control, sample.dt_s)?;
                if !sample.observations.is_empty() {
                    core.handle_observations(sample.t_s, &sample.observations)?;
                }
                Ok(core.poll_outbound(sample.t_s))
            }
            Mapper::Grid(core) => {
                match &sample.lidar {
                    Some(scan) => {
                        core.handle_scan(sample.t_s, &sample.odometry_delta, scan)?;
                    }
                    None => core.handle_odometry(sample.t_s, &sample.odometry_delta)?,
                }
                Ok(core.poll_outbound(sample.t_s))
            }
        }
    }

    /// A message now, regardless of the publish period (the final flush and the heartbeat);
    /// recorded in the outbox like [`RobotAgent::step`]'s.
    pub fn build_message(&mut self, now_s: f64) -> anyhow::Result<proto::Envelope> {
        self.reserve_next_seq()?;
        let envelope = match &mut self.mapper {
            Mapper::Landmarks(core) => core.build_message(now_s),
            Mapper::Grid(core) => core.build_message(now_s),
        };
        self.record_outbound(&envelope);
        Ok(envelope)
    }

    /// Messages after which the whole final map has been sent once more.
    fn flush_message_count(&self) -> usize {
        match &self.mapper {
            Mapper::Landmarks(core) => flush_message_count(core),
            Mapper::Grid(core) => core.flush_message_count(),
        }
    }

    /// Landmarks in the map (0 for a grid robot).
    fn landmark_count(&self) -> usize {
        match &self.mapper {
            Mapper::Landmarks(core) => core.estimator().landmark_count(),
            Mapper::Grid(_) => 0,
        }
    }

    /// Tiles in the map (0 for a landmark robot).
    fn tile_count(&self) -> usize {
        match &self.mapper {
            Mapper::Grid(core) => core.map().tile_count(),
            Mapper::Landmarks(_) => 0,
        }
    }
}

/// How [`drive`] runs.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveOptions {
    /// Simulated seconds per wall-clock second; 0 runs as fast as possible.
    pub speed: f64,
    /// Publish the whole final map once the scenario is done.
    pub final_flush: bool,
    /// Log progress every this many simulated seconds (0: never).
    pub progress_every_s: f64,
}

impl Default for DriveOptions {
    fn default() -> Self {
        Self { speed: 1.0, final_flush: true, progress_every_s: 10.0 }
    }
}

/// What [`drive`] did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct DriveReport {
    /// Robot id.
    pub robot_id: String,
    /// Simulation steps run.
    pub steps: u64,
    /// Simulated time at the end \[s\].
    pub t_s: f64,
    /// Messages handed to the link (including the final flush).
    pub messages: u64,
    /// Messages the link's queue refused (full: not connected yet, or network too slow).
    pub dropped: u64,
    /// Sequence number of the last message (`None` if none was sent).
    pub last_seq: Option<u64>,
    /// Largest encoded message \[bytes\].
    pub max_message_bytes: usize,
    /// Encoded bytes of all messages.
    pub bytes_total: u64,
    /// Landmarks in the robot's final map.
    pub landmarks: usize,
    /// Occupancy-grid tiles in the robot's final map (grid robots).
    pub tiles: usize,
    /// The outbox's counters (`None` without one).
    pub outbox: Option<OutboxStats>,
    /// Wall-clock time \[s\].
    pub wall_s: f64,
}

/// Runs `agent` through the rest of its scenario, sending its messages through `link`.
///
/// Each step is `handle_control` then `handle_observations` (landmark robots) or
/// `handle_odometry` / `handle_scan` (grid robots), then `poll_outbound`; the loop
/// sleeps to keep `speed`, and yields every step it is behind (always at speed 0), so other
/// tasks keep running.
/// With [`DriveOptions::final_flush`], the final map is then sent in full: enough messages
/// for the round-robin share to pass over every landmark (or tile) once after the last change.
pub async fn drive(
    agent: &mut RobotAgent,
    link: &Link,
    options: &DriveOptions,
) -> anyhow::Result<DriveReport> {
    let started = Instant::now();
    let mut report = DriveReport { robot_id: agent.robot_id().to_owned(), ..DriveReport::default() };
    let mut next_progress_s = options.progress_every_s;
    while let Some(sample) = agent.source.next_sample() {
        let due =
            (options.speed > 0.0).then(|| started + Duration::from_secs_f64(sample.t_s / options.speed));
        if let Some(due) = due.filter(|&due| due > Instant::now()) {
            tokio::time::sleep_until(due.into()).await;
        } else {
            // Behind schedule (or unpaced): yield every step, so that a CPU-bound agent
            // cannot starve the other tasks of its runtime (an already expired sleep does not
            // yield until tokio's cooperative budget runs out, ~128 steps later).
            tokio::task::yield_now().await;
        }
        take_acks(agent, link);
        if let Some(envelope) = agent.step(&sample)? {
            send(agent, link, &envelope, &mut report)?;
        }
        report.steps += 1;
        report.t_s = sample.t_s;
        if options.progress_every_s > 0.0 && sample.t_s >= next_progress_s {
            next_progress_s += options.progress_every_s;
            tracing::info!(
                robot = %report.robot_id,
                t_s = sample.t_s,
                landmarks = agent.landmark_count(),
                tiles = agent.tile_count(),
                messages = report.messages,
                dropped = report.dropped,
                "progress"
            );
        }
    }
    if options.final_flush {
        for _ in 0..agent.flush_message_count() {
            let envelope = agent.build_message(report.t_s)?;
            send(agent, link, &envelope, &mut report)?;
            // Let the publisher task drain the queue between messages.
            tokio::task::yield_now().await;
        }
    }
    report.landmarks = agent.landmark_count();
    report.tiles = agent.tile_count();
    report.outbox = agent.outbox().map(Outbox::stats);
    report.wall_s = started.elapsed().as_secs_f64();
    Ok(report)
}

/// Re-sends the final map forever: one message per publish period (each with the
/// round-robin share), so a server that comes up or restarts later still gets it.
pub async fn heartbeat(agent: &mut RobotAgent, link: &Link) -> anyhow::Result<()> {
    let period = Duration::from_secs_f64(agent.publish_period_s().max(0.05));
    let mut report = DriveReport::default();
    let mut t_s = agent.source.t_s();
    let mut ticker = tokio::time::interval(period);
    loop {
        ticker.tick().await;
        t_s += period.as_secs_f64();
        take_acks(agent, link);
        let envelope = agent.build_message(t_s)?;
        send(agent, link, &envelope, &mut report)?;
    }
}

/// Messages after which the round-robin share has passed over every landmark once (each
/// message carries at least [`AgentConfig::anti_entropy_entries`] round-robin entries) and
/// an earlier run's entries still queued have gone (in the changed share).
fn flush_message_count(core: &AgentCore) -> usize {
    let config = core.config();
    let share = config.anti_entropy_entries.max(1);
    let changed_share = (config.max_entries - config.anti_entropy_entries).max(1);
    core.estimator().landmark_count().div_ceil(share) + core.replay_queued().div_ceil(changed_share) + 1
}

fn send(
    agent: &mut RobotAgent,
    link: &Link,
    envelope: &proto::Envelope,
    report: &mut DriveReport,
) -> anyhow::Result<()> {
    let bytes = proto::encode(envelope).context("encoding an outbound message")?;
    report.max_message_bytes = report.max_message_bytes.max(bytes.len());
    report.bytes_total += bytes.len() as u64;
    report.messages += 1;
    report.last_seq = Some(envelope.seq);
    if !link.try_send_kind(proto::keys::TopicKind::of_body(&envelope.body), bytes) {
        report.dropped += 1;
        agent.refused(envelope);
    }
    Ok(())
}

/// Hands the link's latest ack answers to `agent`: after a (re)connection to the core and
/// the outbox, the periodic ones to the outbox.
fn take_acks(agent: &mut RobotAgent, link: &Link) {
    if let Some(stored) = link.take_ack() {
        agent.handle_ack(stored);
    }
    if let Some(stored) = link.take_watermark() {
        agent.handle_watermark(stored);
    }
}

/// What a [`Link`] did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkSummary {
    /// Whether the session was ever open.
    pub connected: bool,
    /// Messages handed to zenoh.
    pub published: u64,
    /// Messages zenoh refused with an error.
    pub failed: u64,
}

/// The zenoh priority of a kind of message. All are sent with `CongestionControl::Drop`;
/// landmark messages (≤ 1 KiB, the most information per byte) and sighting messages (≤ 1.5 KiB,
/// each sighting repeated in a few of them, worth most while its partner sighting is fresh) go
/// ahead of grid tiles (≤ 2 KiB each, many per map) when a link is busy.
fn publish_priority(kind: proto::keys::TopicKind) -> zenoh::qos::Priority {
    match kind {
        proto::keys::TopicKind::Grid => zenoh::qos::Priority::DataLow,
        proto::keys::TopicKind::Landmarks | proto::keys::TopicKind::Sightings => zenoh::qos::Priority::Data,
        _ => zenoh::qos::Priority::Data,
    }
}

/// The latest ack answer not yet taken by the agent loop: `Some(stored)` once one arrived.
type AckSlot = Arc<Mutex<Option<Option<proto::StoredSeq>>>>;

/// A bounded outbound queue drained by a zenoh publisher task. See the [module docs](self).
pub struct Link {
    tx: mpsc::Sender<(proto::keys::TopicKind, Vec<u8>)>,
    task: JoinHandle<anyhow::Result<LinkSummary>>,
    connected: Arc<AtomicBool>,
    published: Arc<AtomicU64>,
    ack: AckSlot,
    watermark: AckSlot,
    /// Seeded send-path faults (tests only, see [`crate::faults`]).
    faults: Option<crate::faults::SharedFaults>,
}

/// How often the link checks which routers its session is connected to.
const ROUTER_CHECK_PERIOD: Duration = Duration::from_millis(500);

/// How often a router that did not answer the ack query is asked again.
const ACK_RETRY_PERIOD: Duration = Duration::from_secs(2);

/// How often a router that answered is asked again, to trim the outbox while connected
/// (about 100 bytes each way per robot; the answer costs the server one table read).
pub const ACK_REFRESH_PERIOD: Duration = Duration::from_secs(2);

/// How long an ack query waits for the server's reply.
const ACK_QUERY_TIMEOUT: Duration = Duration::from_secs(2);

/// Asks the server's ack queryable whenever the session is connected to a set of routers it
/// has no answer from yet (the first connection, a reconnection to a restarted server), and
/// puts each valid answer in `slot` and in `watermark`. A router that does not answer (not up
/// yet, or a server without a store) is asked again every [`ACK_RETRY_PERIOD`]; one that
/// answered is asked again every [`ACK_REFRESH_PERIOD`], and those answers go to `watermark`
/// only (they trim the outbox; they are no reconnection for the core). Runs until aborted.
async fn watch_acks(
    session: zenoh::Session,
    key: String,
    robot_id: String,
    slot: AckSlot,
    watermark: AckSlot,
) {
    let put = |slot: &AckSlot, stored| {
        *slot.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(stored);
    };
    let mut answered: Vec<zenoh::session::ZenohId> = Vec::new();
    let mut answered_at = Instant::now();
    let mut unanswered: Option<(Vec<zenoh::session::ZenohId>, Instant)> = None;
    let mut ticker = tokio::time::interval(ROUTER_CHECK_PERIOD);
    loop {
        ticker.tick().await;
        let info = session.info();
        let mut routers: Vec<zenoh::session::ZenohId> = info.routers_zid().await.collect();
        routers.sort_unstable();
        if routers.is_empty() {
            // Disconnected (a partition, a server restart): the next connection is a
            // reconnection even to the same router, whose answer the core resends after.
            answered.clear();
            continue;
        }
        let refresh = routers == answered;
        if refresh {
            if answered_at.elapsed() < ACK_REFRESH_PERIOD {
                continue;
            }
            match query_ack(&session, &key, &robot_id).await {
                Ok(Some(stored)) => put(&watermark, stored),
                Ok(None) => tracing::debug!(%key, "no answer to the periodic ack query"),
                Err(reason) => tracing::warn!(%key, "ignoring the ack reply: {reason}"),
            }
            answered_at = Instant::now();
            continue;
        }
        let retry_later =
            unanswered.as_ref().is_some_and(|(r, at)| *r == routers && at.elapsed() < ACK_RETRY_PERIOD);
        if retry_later {
            continue;
        }
        match query_ack(&session, &key, &robot_id).await {
            Ok(Some(stored)) => {
                put(&slot, stored);
                put(&watermark, stored);
                answered = routers;
                answered_at = Instant::now();
                unanswered = None;
            }
            Ok(None) => {
                if unanswered.as_ref().is_none_or(|(r, _)| *r != routers) {
                    tracing::info!(%key, "no ack queryable answered yet (a server without a store?)");
                }
                unanswered = Some((routers, Instant::now()));
            }
            Err(reason) => {
                tracing::warn!(%key, "ignoring the ack reply: {reason}");
                unanswered = Some((routers, Instant::now()));
            }
        }
    }
}

/// One ack query: `Ok(Some(stored))` for a valid answer about `robot_id`, `Ok(None)` if
/// nothing answered, `Err` for a malformed, foreign or error reply.
async fn query_ack(
    session: &zenoh::Session,
    key: &str,
    robot_id: &str,
) -> Result<Option<Option<proto::StoredSeq>>, String> {
    // Block, not Drop: a lost query would wait for the next reconnection; the reply travels
    // with the query's QoS.
    let replies = session
        .get(key)
        .timeout(ACK_QUERY_TIMEOUT)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .priority(zenoh::qos::Priority::InteractiveHigh)
        .await
        .map_err(|e| format!("query failed: {e}"))?;
    let Ok(reply) = replies.recv_async().await else { return Ok(None) };
    let sample = reply.into_result().map_err(|e| {
        format!("the server refused the query: {}", String::from_utf8_lossy(&e.payload().to_bytes()))
    })?;
    parse_ack(&sample.payload().to_bytes(), robot_id).map(Some)
}

/// Decodes an ack reply and checks that it is about `robot_id`.
pub fn parse_ack(bytes: &[u8], robot_id: &str) -> Result<Option<proto::StoredSeq>, String> {
    let ack = proto::decode_ack(bytes).map_err(|e| format!("malformed ack: {e}"))?;
    if ack.robot_id != robot_id {
        return Err(format!("the ack is about robot {:?}, not {robot_id:?}", ack.robot_id));
    }
    Ok(ack.stored)
}

impl Link {
    /// Default queue capacity \[messages\].
    pub const DEFAULT_CAPACITY: usize = 256;

    /// Spawns the publisher task: it awaits `session`, declares a publisher on each of robot
    /// `robot_id`'s topics of `fleet` (landmarks, grid), publishes every queued message on its
    /// kind's topic and closes the session when the link is finished.
    pub fn spawn<F>(session: F, fleet: &str, robot_id: &str, capacity: usize) -> Self
    where
        F: Future<Output = anyhow::Result<zenoh::Session>> + Send + 'static,
    {
        let (tx, mut rx) = mpsc::channel::<(proto::keys::TopicKind, Vec<u8>)>(capacity.max(1));
        let keys: Vec<(proto::keys::TopicKind, String)> = proto::keys::TopicKind::ALL
            .iter()
            .map(|&kind| (kind, proto::keys::robot_topic(fleet, robot_id, kind)))
            .collect();
        let connected = Arc::new(AtomicBool::new(false));
        let published = Arc::new(AtomicU64::new(0));
        let ack: AckSlot = Arc::default();
        let watermark: AckSlot = Arc::default();
        let (connected2, published2, ack2, watermark2) =
            (connected.clone(), published.clone(), ack.clone(), watermark.clone());
        let ack_key = proto::keys::robot_ack_key(fleet, robot_id);
        let robot_id = robot_id.to_owned();
        let task = tokio::spawn(async move {
            let session = session.await?;
            let ack_watch = tokio::spawn(watch_acks(session.clone(), ack_key, robot_id, ack2, watermark2));
            let mut publishers = Vec::with_capacity(keys.len());
            for (kind, key) in &keys {
                let publisher = session
                    .declare_publisher(key.clone())
                    .congestion_control(zenoh::qos::CongestionControl::Drop)
                    .priority(publish_priority(*kind))
                    .await
                    .map_err(|e| anyhow::anyhow!("declaring the publisher on {key}: {e}"))?;
                publishers.push((*kind, key.clone(), publisher));
            }
            connected2.store(true, Ordering::Relaxed);
            tracing::info!(keys = ?keys.iter().map(|(_, k)| k).collect::<Vec<_>>(), "zenoh session open, publishing");
            let mut summary = LinkSummary { connected: true, ..LinkSummary::default() };
            while let Some((kind, bytes)) = rx.recv().await {
                let Some((_, key, publisher)) = publishers.iter().find(|(k, ..)| *k == kind) else {
                    summary.failed += 1;
                    continue;
                };
                match publisher.put(bytes).await {
                    Ok(()) => {
                        summary.published += 1;
                        published2.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(e) => {
                        if summary.failed == 0 {
                            tracing::warn!(%key, "publishing failed: {e}");
                        }
                        summary.failed += 1;
                    }
                }
            }
            // Queue closed and drained: give the transport a moment to flush, then close.
            tokio::time::sleep(Duration::from_millis(100)).await;
            ack_watch.abort();
            drop(publishers);
            if let Err(e) = session.close().await {
                tracing::warn!("closing the zenoh session: {e}");
            }
            Ok(summary)
        });
        Self { tx, task, connected, published, ack, watermark, faults: None }
    }

    /// Routes every message of this link through `faults` (fault-injection tests).
    pub fn with_faults(self, faults: crate::faults::SharedFaults) -> Self {
        Self { faults: Some(faults), ..self }
    }

    /// The server's latest ack answer after a (re)connection since the last call
    /// (`Some(stored)`), if one arrived.
    pub fn take_ack(&self) -> Option<Option<proto::StoredSeq>> {
        self.ack.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take()
    }

    /// The server's latest ack answer of any kind (after a reconnection or periodic, every
    /// [`ACK_REFRESH_PERIOD`]) since the last call, if one arrived: what trims the outbox.
    pub fn take_watermark(&self) -> Option<Option<proto::StoredSeq>> {
        self.watermark.lock().unwrap_or_else(std::sync::PoisonError::into_inner).take()
    }

    /// Queues one encoded landmark message; `false` (message dropped) if the queue is full.
    pub fn try_send(&self, bytes: Vec<u8>) -> bool {
        self.try_send_kind(proto::keys::TopicKind::Landmarks, bytes)
    }

    /// Queues one encoded message for the topic of `kind` (the kind of its body); `false`
    /// (message dropped) if the queue is full.
    pub fn try_send_kind(&self, kind: proto::keys::TopicKind, bytes: Vec<u8>) -> bool {
        if let Some(faults) = &self.faults {
            return crate::faults::offer_to_queue(faults, kind, bytes, &self.tx);
        }
        self.tx.try_send((kind, bytes)).is_ok()
    }

    /// Whether the session is open and the publisher declared.
    pub fn is_connected(&self) -> bool {
        self.connected.load(Ordering::Relaxed)
    }

    /// Messages handed to zenoh so far.
    pub fn published(&self) -> u64 {
        self.published.load(Ordering::Relaxed)
    }

    /// Closes the queue and waits up to `timeout` for the task to publish what is queued and
    /// close the session; after that (e.g. never connected) the task is aborted.
    pub async fn finish(self, timeout: Duration) -> anyhow::Result<LinkSummary> {
        drop(self.tx);
        let mut task = self.task;
        match tokio::time::timeout(timeout, &mut task).await {
            Ok(joined) => joined.context("the publisher task panicked")?,
            Err(_) => {
                task.abort();
                Ok(LinkSummary {
                    connected: self.connected.load(Ordering::Relaxed),
                    published: self.published.load(Ordering::Relaxed),
                    failed: 0,
                })
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// `fleetmap-agent run`'s arguments alone.
    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        run: RunArgs,
    }

    fn parse(args: &[&str]) -> Result<RunArgs, clap::Error> {
        Cli::try_parse_from(std::iter::once("run").chain(args.iter().copied())).map(|c| c.run)
    }

    const EXCERPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/data/carmen/intel-excerpt.log");

    #[test]
    fn run_takes_a_scenario_or_a_carmen_log_and_refuses_a_landmark_filter_on_a_log() {
        assert!(parse(&["--robot-id", "r1"]).is_err(), "neither --scenario nor --carmen");
        assert!(parse(&["--robot-id", "r1", "--scenario", "office", "--carmen", EXCERPT]).is_err());
        let args =
            parse(&["--robot-id", "r1", "--scenario", "office", "--odometry-noise-scale", "2"]).unwrap();
        let error = scenario_agent(&args, "office").err().unwrap().to_string();
        assert!(error.contains("apply to --carmen only"), "{error}");
        let args = parse(&["--robot-id", "r1", "--carmen", EXCERPT]).unwrap();
        let error = carmen_agent(&args, args.carmen.as_deref().unwrap()).err().unwrap().to_string();
        assert!(error.contains("--filter seif") && error.contains("grid-rbpf"), "{error}");
        let args = parse(&["--robot-id", "r1", "--carmen", "/no/such.log", "--filter", "grid-rbpf"]).unwrap();
        let error = format!("{:#}", carmen_agent(&args, args.carmen.as_deref().unwrap()).err().unwrap());
        assert!(error.contains("/no/such.log"), "{error}");
        let args = parse(&[
            "--robot-id",
            "r1",
            "--carmen",
            EXCERPT,
            "--filter",
            "grid-rbpf",
            "--odometry-noise-scale=-1",
        ])
        .unwrap();
        let error = carmen_agent(&args, args.carmen.as_deref().unwrap()).err().unwrap().to_string();
        assert!(error.contains("--odometry-noise-scale -1"), "{error}");
    }

    #[test]
    fn a_carmen_robot_maps_every_scan_of_its_log_and_publishes_tiles() {
        let args =
            parse(&["--robot-id", "r7", "--carmen", EXCERPT, "--filter", "grid-rbpf", "--particles", "2"])
                .unwrap();
        let mut agent = carmen_agent(&args, args.carmen.as_deref().unwrap()).unwrap();
        assert_eq!(agent.robot_id(), "r7");
        assert!(agent.sim_source().is_none());
        let (mut scans, mut messages, mut last_t_s) = (0, 0, f64::NEG_INFINITY);
        while let Some(sample) = agent.next_sample() {
            assert!(sample.t_s >= last_t_s && sample.lidar.is_some());
            last_t_s = sample.t_s;
            scans += 1;
            messages += usize::from(agent.step(&sample).unwrap().is_some());
        }
        assert_eq!(scans, 180, "every FLASER line of the excerpt");
        assert!(messages > 0 && agent.tile_count() > 0);
        assert_eq!(agent.source.t_s(), last_t_s);
    }

    #[test]
    fn a_piece_of_a_carmen_log_replays_its_scans_from_time_zero_in_its_own_frame() {
        let grid = ["--robot-id", "r2", "--carmen", EXCERPT, "--filter", "grid-rbpf", "--particles", "2"];
        let with = |extra: &[&str]| parse(&[&grid[..], extra].concat()).unwrap();
        let args = with(&["--piece", "2/2", "--own-frame"]);
        let mut agent = carmen_agent(&args, args.carmen.as_deref().unwrap()).unwrap();
        let Source::Carmen(source) = &agent.source else { panic!("a CARMEN robot") };
        assert_eq!(source.start_pose(), fleetmap_slam::Pose2::identity());
        let first = agent.next_sample().unwrap();
        assert_eq!((first.t_s, first.odometry_delta), (0.0, fleetmap_slam::Pose2::identity()));
        assert_ne!(first.true_pose, fleetmap_slam::Pose2::identity(), "the log's corrected pose");
        let mut scans = 1;
        while agent.next_sample().is_some() {
            scans += 1;
        }
        // 180 scans in two pieces overlapping by a fifth of one: 81..180.
        assert_eq!(scans, crate::eval_carmen::pieces(180, 2, 0.2)[1].len());
        assert_eq!(scans, 99);
        for bad in ["0/2", "3/2", "a/2", "2"] {
            let args = with(&["--piece", bad]);
            let error = carmen_agent(&args, args.carmen.as_deref().unwrap()).err().unwrap().to_string();
            assert!(error.contains(&format!("--piece {bad:?}")), "{error}");
        }
        let args = with(&["--piece", "1/100"]);
        let error = carmen_agent(&args, args.carmen.as_deref().unwrap()).err().unwrap().to_string();
        assert!(error.contains("too few for 100 pieces"), "{error}");
    }

    #[test]
    fn client_config_is_accepted_by_zenoh() {
        let config = client_config(&["tcp/127.0.0.1:7447".to_owned()]).unwrap();
        let json = format!("{config}");
        assert!(json.contains("client"), "{json}");
        assert!(client_config(&[]).is_err());
        let get = |key: &str| config.get_json(key).unwrap();
        assert_eq!(get("transport/link/rx/max_message_size"), MAX_ZENOH_MESSAGE_BYTES.to_string());
        assert_eq!(get("transport/link/tx/lease"), ZENOH_LEASE_MS.to_string());
        assert_eq!(get("transport/link/tx/queue/congestion_control/drop/wait_before_drop"), "1000");
        const { assert!(MAX_ZENOH_MESSAGE_BYTES >= 2 * proto::MAX_MESSAGE_BYTES) };
    }

    #[test]
    fn malformed_and_foreign_ack_replies_are_rejected() {
        let stored = Some(proto::StoredSeq { epoch: 4, seq: 9 });
        let good = proto::encode_ack(&proto::Ack::new("r1".into(), stored)).unwrap();
        assert_eq!(parse_ack(&good, "r1"), Ok(stored));
        let error = parse_ack(&good, "r2").unwrap_err();
        assert!(error.contains("\"r1\""), "{error}");
        assert!(parse_ack(&good[..good.len() - 1], "r1").unwrap_err().contains("malformed"));
        assert!(parse_ack(b"", "r1").is_err());
        assert!(parse_ack(&[0xff; 200], "r1").is_err());
    }

    #[test]
    fn the_flush_covers_every_landmark() {
        let scenario = fleetmap_sim::scenarios::load("single_20").unwrap();
        let mut agent = RobotAgent::new(&scenario, 1, "r1", FilterKind::Ekf, 1).unwrap();
        for _ in 0..300 {
            let sample = agent.source.next_sample().unwrap();
            agent.step(&sample).unwrap();
        }
        let count = agent.landmark_count();
        assert!(count > 5);
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..agent.flush_message_count() {
            let envelope = agent.build_message(30.0).unwrap();
            let info = envelope.body.as_landmark_info().expect("a landmark message");
            seen.extend(info.entries.iter().map(|e| e.landmark));
        }
        assert_eq!(seen.len(), count);
    }

    #[test]
    fn a_grid_robot_maps_its_lidar_and_the_flush_covers_every_tile() {
        let scenario = fleetmap_sim::scenarios::load("office").unwrap();
        let mut agent =
            RobotAgent::with_particles(&scenario, 1, "r2", FilterKind::GridRbpf, 1, Some(2)).unwrap();
        assert!(agent.core().is_none());
        let mut messages = 0;
        for _ in 0..60 {
            let sample = agent.source.next_sample().unwrap();
            if let Some(envelope) = agent.step(&sample).unwrap() {
                assert_eq!(proto::keys::TopicKind::of_body(&envelope.body), proto::keys::TopicKind::Grid);
                messages += 1;
            }
        }
        assert!(messages > 0);
        let tiles = agent.tile_count();
        assert!(tiles > 4, "{tiles} tiles");
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..agent.flush_message_count() {
            let envelope = agent.build_message(10.0).unwrap();
            assert!(proto::encode(&envelope).unwrap().len() <= proto::MAX_MESSAGE_BYTES);
            let grid = envelope.body.as_grid_tiles().expect("a grid message");
            seen.extend(grid.tiles.iter().map(|t| (t.tile_x, t.tile_y)));
        }
        assert!(seen.len() >= tiles, "{} of {tiles} tiles", seen.len());

        // A scenario without a lidar cannot run the grid filter.
        let no_lidar = fleetmap_sim::scenarios::load("single_20").unwrap();
        let error = RobotAgent::new(&no_lidar, 1, "r1", FilterKind::GridRbpf, 1).err().unwrap();
        assert!(format!("{error:#}").contains("lidar"), "{error:#}");
    }
}
