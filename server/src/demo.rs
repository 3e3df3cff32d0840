//! `fleetmap-server demo`: the server plus N simulated robots in one process.
//!
//! Every robot is a separate zenoh *client* session connecting over loopback TCP to the
//! server's router, running the same loop as the standalone agent
//! ([`fleetmap_agent::shell::drive`] through a [`Link`]). Without `--duration` the robots run
//! the scenario and then keep re-sending their final maps while the server serves until
//! Ctrl-C. With `--duration` the demo stops once that much simulated time is done, the
//! server has every robot's last message (or 5 s have passed) and prints one JSON line
//! ([`DemoReport`]) on stdout.
//!
//! # The robots' CPU
//! On a fleet each robot's filter runs on its own computer; here the robots share the server's
//! cores. Their threads (their tokio runtime and rayon's pool, which only their grid filters
//! use in this process) therefore run at nice [`ROBOT_THREAD_NICE`]: the kernel's fair
//! scheduler then gives the server's fusion and HTTP threads the CPU whenever they are
//! runnable, and the robots the rest, as if they were elsewhere. Without it, three grid-RBPF
//! robots kept both cores busy and a cached tile PNG's p99 was 5.2 ms at 2,000 requests/s
//! (`bench/http_load.sh`, `docs/BENCHMARKS.md`).

use std::collections::HashMap;
use std::time::{Duration, Instant};

use anyhow::Context;
use fleetmap_agent::FilterKind;
use fleetmap_agent::shell::{self, DriveOptions, DriveReport, Link, RobotAgent};
use fleetmap_proto as proto;
use fleetmap_sim::Scenario;

use crate::server::{Server, ServerConfig};

/// Nice value of the simulated robots' threads (module docs): 10 of the range 0–19, so
/// the robots still get about a tenth of the CPU a server thread gets when both are runnable
/// (CFS weights 110 vs 1024) and keep real time whenever the server is idle.
pub const ROBOT_THREAD_NICE: i32 = 10;

/// Lowers the calling thread's CPU priority to [`ROBOT_THREAD_NICE`]. Linux keeps a nice value
/// per thread (`setpriority(2)`, NOTES), so the process's other threads keep theirs. A failure
/// (a platform where `nice` is per process, a sandbox that forbids it) is logged and changes
/// nothing else: the demo still runs, only less fairly.
pub fn lower_robot_thread_priority() {
    let current = rustix::process::getpriority_process(None).unwrap_or(0);
    if current >= ROBOT_THREAD_NICE {
        return;
    }
    if let Err(error) = rustix::process::nice(ROBOT_THREAD_NICE - current) {
        tracing::warn!(%error, "could not lower a robot thread's priority");
    }
}

/// Arguments of `fleetmap-server demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Number of simulated robots (the scenario's fleet is regenerated with this count).
    #[arg(long, default_value_t = 4)]
    pub robots: usize,
    /// Simulator seed (default: the scenario's own).
    #[arg(long)]
    pub seed: Option<u64>,
    /// HTTP listen address.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http: String,
    /// Zenoh endpoint the server's router listens on (robots connect to it).
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub zenoh: String,
    /// Robots' local filter.
    #[arg(long, value_enum, default_value = "seif")]
    pub filter: FilterKind,
    /// Simulated seconds per wall-clock second; 0 runs as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Simulated duration (s): run this long, print a JSON report and exit.
    #[arg(long)]
    pub duration: Option<f64>,
    /// Scenario: a TOML file or the name of a shipped scenario.
    #[arg(long, default_value = "fleet_4_200")]
    pub scenario: String,
    /// Fleet name.
    #[arg(long, default_value = proto::keys::DEFAULT_FLEET)]
    pub fleet: String,
    /// Also publish the merged grid as ROS 2 `nav_msgs/OccupancyGrid` (rmw_zenoh) on this
    /// domain id, topic `/map`.
    #[arg(long, value_name = "DOMAIN_ID")]
    pub ros2_domain: Option<u32>,
    /// HTTP requests per second allowed per client IP (`0`: no limit, e.g. for load tests
    /// from one machine).
    #[arg(long, default_value_t = crate::http_security::HttpSecurityConfig::default().rate_limit_per_s)]
    pub http_rate_limit: u32,
}

/// The JSON line `demo --duration` prints.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DemoReport {
    /// Scenario name.
    pub scenario: String,
    /// Filter the robots ran.
    pub filter: &'static str,
    /// Seed.
    pub seed: u64,
    /// Simulated time \[s\].
    pub sim_s: f64,
    /// Robots run.
    pub robots: usize,
    /// Robots the server has messages of.
    pub robots_reported: usize,
    /// Landmarks in the simulated world.
    pub landmarks_true: usize,
    /// Global landmarks in the fused map.
    pub landmarks_fused: usize,
    /// RMSE of the fused landmark means against the simulator's truth, matched by id \[m\]
    /// (`null` when no global landmark was fused, e.g. in anonymous scenarios).
    pub landmark_rmse_m: Option<f64>,
    /// Messages the robots sent.
    pub messages: u64,
    /// Messages the server accepted.
    pub messages_received: u64,
    /// Messages dropped before the network (agent queues full).
    pub messages_dropped: u64,
    /// Largest encoded message \[bytes\].
    pub max_message_bytes: usize,
    /// Encoded bytes of all messages sent.
    pub bytes_total: u64,
    /// Wall-clock time of the run \[s\].
    pub wall_s: f64,
}

/// The scenario of `path_or_name` with its fleet regenerated for `robots` robots and its
/// duration replaced by `duration_s` if given.
///
/// A generated fleet (`count` + `path`) is regenerated with the new count; an explicit
/// `[[robots.list]]` is truncated to its first `robots` robots (asking for more is an error).
pub fn demo_scenario(path_or_name: &str, robots: usize, duration_s: Option<f64>) -> anyhow::Result<Scenario> {
    let mut scenario = fleetmap_agent::source::load_scenario(path_or_name)?;
    if scenario.robots.count.is_some() {
        scenario.robots.count = Some(robots);
    } else if robots <= scenario.robots.list.len() {
        scenario.robots.list.truncate(robots);
    } else {
        anyhow::bail!(
            "scenario {:?} lists {} robots explicitly; cannot run {robots}",
            scenario.name,
            scenario.robots.list.len()
        );
    }
    if let Some(duration_s) = duration_s {
        scenario.duration_s = duration_s;
    }
    scenario.validate().with_context(|| format!("scenario {:?} with {robots} robots", scenario.name))?;
    Ok(scenario)
}

/// The endpoint a local client uses to reach a router listening on `listen`: wildcard
/// addresses (`0.0.0.0`, `[::]`) become loopback.
pub fn loopback_endpoint(listen: &str) -> String {
    listen.replacen("/0.0.0.0:", "/127.0.0.1:", 1).replacen("/[::]:", "/[::1]:", 1)
}

/// Runs the demo; returns the report with `--duration`, `None` after Ctrl-C otherwise.
pub async fn run(args: &DemoArgs) -> anyhow::Result<Option<DemoReport>> {
    if args.robots == 0 {
        anyhow::bail!("--robots must be at least 1");
    }
    if !(args.speed.is_finite() && args.speed >= 0.0) {
        anyhow::bail!("--speed must be a finite number >= 0, not {}", args.speed);
    }
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        anyhow::bail!("--duration must be a positive number of seconds, not {d}");
    }
    let started = Instant::now();
    let scenario = demo_scenario(&args.scenario, args.robots, args.duration)?;
    let seed = args.seed.unwrap_or(scenario.seed);

    let config = ServerConfig {
        zenoh: vec![args.zenoh.clone()],
        http: args.http.clone(),
        fleet: args.fleet.clone(),
        ros2: crate::ros2::Ros2Config {
            enabled: args.ros2_domain.is_some(),
            domain_id: args.ros2_domain.unwrap_or(0),
            ..crate::ros2::Ros2Config::default()
        },
        http_security: crate::http_security::HttpSecurityConfig {
            rate_limit_per_s: args.http_rate_limit,
            ..crate::http_security::HttpSecurityConfig::default()
        },
        ..ServerConfig::default()
    };
    let server = Server::start(&config).await?;
    eprintln!("fleetmap demo: map at http://{}/api/v1/map", server.http_addr());

    let (world, names): (HashMap<u32, [f64; 2]>, Vec<String>) = {
        let sim = fleetmap_sim::Simulation::new(&scenario, seed)?;
        let world = sim.world().landmarks().iter().map(|l| (l.id, [l.x_m, l.y_m])).collect();
        (world, sim.robot_names().into_iter().map(str::to_owned).collect())
    };
    let connect = vec![loopback_endpoint(&args.zenoh)];
    let epoch = shell::default_epoch();
    let mut agents = Vec::with_capacity(names.len());
    for name in &names {
        agents.push(RobotAgent::new(&scenario, seed, name, args.filter, epoch)?);
    }
    tracing::info!(robots = names.len(), scenario = %scenario.name, seed, speed = args.speed, "robots starting");

    // The robots get their own runtime and lower-priority threads (as if on their own hosts,
    // module docs), so CPU-bound filters cannot starve the server's fusion task and HTTP
    // handlers. Rayon's global pool is built here, before any filter uses it; in a process
    // that already built it (tests running several demos) the first pool stays.
    if let Err(error) = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("fleetmap-robots-rayon-{i}"))
        .start_handler(|_| lower_robot_thread_priority())
        .build_global()
    {
        tracing::debug!(%error, "rayon's global pool was already built");
    }
    let robots_runtime = RobotsRuntime(Some(
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("fleetmap-robots")
            .on_thread_start(lower_robot_thread_priority)
            .enable_all()
            .build()
            .context("starting the robots' runtime")?,
    ));
    let options = DriveOptions { speed: args.speed, ..DriveOptions::default() };
    let forever = args.duration.is_none();
    let mut tasks = Vec::with_capacity(agents.len());
    for mut agent in agents {
        let options = options.clone();
        let session = shell::open_client(shell::client_config(&connect)?);
        let fleet = args.fleet.clone();
        tasks.push(robots_runtime.handle().spawn(async move {
            let link = Link::spawn(session, &fleet, agent.robot_id(), Link::DEFAULT_CAPACITY);
            let report = shell::drive(&mut agent, &link, &options).await;
            if forever
                && report.is_ok()
                && let Err(e) = shell::heartbeat(&mut agent, &link).await
            {
                tracing::warn!(robot = agent.robot_id(), "heartbeat stopped: {e:#}");
            }
            (report, link)
        }));
    }

    if forever {
        tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?;
        tracing::info!("Ctrl-C: shutting down");
        for task in &tasks {
            task.abort();
        }
        drop(robots_runtime);
        server.shutdown().await?;
        return Ok(None);
    }

    let run = async {
        let mut reports: Vec<DriveReport> = Vec::with_capacity(tasks.len());
        let mut links = Vec::with_capacity(tasks.len());
        for task in tasks {
            let (report, link) = task.await.context("a robot task panicked")?;
            reports.push(report?);
            links.push(link);
        }
        anyhow::Ok((reports, links))
    };
    let finished = tokio::select! {
        result = run => Some(result),
        _ = tokio::signal::ctrl_c() => None,
    };
    let (reports, links) = match finished {
        Some(Ok(done)) => done,
        Some(Err(e)) => return Err(e),
        None => {
            drop(robots_runtime);
            server.shutdown().await?;
            anyhow::bail!("interrupted");
        }
    };

    // Wait (≤ 5 s) until the server has every robot's last message.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let latest = server.latest();
        let complete = reports.iter().all(|r| match r.last_seq {
            Some(seq) => latest.robots.get(&r.robot_id).is_some_and(|s| s.messages > 0 && s.last_seq >= seq),
            None => true,
        });
        if complete || Instant::now() >= deadline {
            if !complete {
                tracing::warn!("not every robot's last message reached the server within 5 s");
            }
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    for link in links {
        link.finish(Duration::from_secs(2)).await?;
    }
    drop(robots_runtime);
    let mut core = server.shutdown().await?;

    let fused = core.fused_landmarks();
    let mut squared = 0.0;
    let mut matched = 0usize;
    for (id, estimate) in &fused {
        if let Some(truth) = world.get(id) {
            let (dx, dy) = (estimate.mean_m[0] - truth[0], estimate.mean_m[1] - truth[1]);
            squared += dx * dx + dy * dy;
            matched += 1;
        }
    }
    let stats = core.stats();
    let robots_reported =
        names.iter().filter(|n| core.robot_status(n).is_some_and(|s| s.messages > 0)).count();
    Ok(Some(DemoReport {
        scenario: scenario.name.clone(),
        filter: args.filter.as_str(),
        seed,
        sim_s: reports.iter().map(|r| r.t_s).fold(0.0, f64::max),
        robots: names.len(),
        robots_reported,
        landmarks_true: world.len(),
        landmarks_fused: fused.len(),
        landmark_rmse_m: (matched > 0).then(|| (squared / matched as f64).sqrt()),
        messages: reports.iter().map(|r| r.messages).sum(),
        messages_received: stats.accepted,
        messages_dropped: reports.iter().map(|r| r.dropped).sum(),
        max_message_bytes: reports.iter().map(|r| r.max_message_bytes).max().unwrap_or(0),
        bytes_total: reports.iter().map(|r| r.bytes_total).sum(),
        wall_s: started.elapsed().as_secs_f64(),
    }))
}

/// The robots' runtime; shut down in the background when dropped, since a runtime must not
/// be dropped (blocking) inside another one.
struct RobotsRuntime(Option<tokio::runtime::Runtime>);

impl RobotsRuntime {
    fn handle(&self) -> &tokio::runtime::Handle {
        self.0.as_ref().expect("runtime present until drop").handle()
    }
}

impl Drop for RobotsRuntime {
    fn drop(&mut self) {
        if let Some(runtime) = self.0.take() {
            runtime.shutdown_background();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wildcard_listen_addresses_become_loopback() {
        assert_eq!(loopback_endpoint("tcp/0.0.0.0:7447"), "tcp/127.0.0.1:7447");
        assert_eq!(loopback_endpoint("tcp/[::]:7447"), "tcp/[::1]:7447");
        assert_eq!(loopback_endpoint("tcp/10.0.0.2:7447"), "tcp/10.0.0.2:7447");
    }

    /// Linux keeps nice values per thread: a robot thread's lowering leaves the thread that
    /// spawned it (standing in for the server's threads) where it was.
    #[cfg(target_os = "linux")]
    #[test]
    fn robot_threads_run_at_lower_priority_and_only_they_do() {
        let before = rustix::process::getpriority_process(None).unwrap();
        let robot = std::thread::spawn(|| {
            lower_robot_thread_priority();
            let lowered = rustix::process::getpriority_process(None).unwrap();
            // A second call does not lower it further.
            lower_robot_thread_priority();
            (lowered, rustix::process::getpriority_process(None).unwrap())
        })
        .join()
        .unwrap();
        assert_eq!(robot, (ROBOT_THREAD_NICE.max(before), ROBOT_THREAD_NICE.max(before)));
        assert_eq!(rustix::process::getpriority_process(None).unwrap(), before);
    }

    #[test]
    fn demo_scenarios_take_any_robot_count_and_duration() {
        let s = demo_scenario("fleet_4_200", 7, Some(12.5)).unwrap();
        assert_eq!((s.robots.count, s.duration_s), (Some(7), 12.5));
        let sim = fleetmap_sim::Simulation::new(&s, s.seed).unwrap();
        assert_eq!(sim.robot_names(), ["r1", "r2", "r3", "r4", "r5", "r6", "r7"]);
        // An explicit robot list can be shortened, not extended.
        let single = demo_scenario("single_20", 1, None).unwrap();
        assert_eq!(single.robots.list.len(), 1);
        assert!(demo_scenario("single_20", 2, None).is_err());
        assert!(demo_scenario("no_such_scenario", 2, None).is_err());
    }
}
