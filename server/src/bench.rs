//! `fleetmap-server bench-ingest`: end-to-end ingest throughput and latency over real zenoh.
//!
//! 1. **Generate**: `--robots` agent cores (the configured filter, one [`Simulation`] of the
//!    scenario with the fleet regenerated for that many robots) run offline for
//!    `--messages-per-robot` steps, publishing every step; the messages are repeated
//!    `--rounds` times with increasing sequence numbers, and every message is encoded once.
//! 2. **Bare zenoh**: `--sessions` client sessions (robots spread over them, one publisher
//!    per robot, congestion control `Block`) publish every message as fast as they can to a
//!    plain router session whose subscriber only counts: the transport's ceiling on this
//!    machine for this payload and topology.
//! 3. **Fused**: the same publishers, same messages, to a real [`Server`] (router + bounded
//!    queue + fusion task + version publishing), its queue sized to hold the whole run so
//!    that nothing is dropped: messages fused per second, from the first put until the
//!    fusion task has handled the last message. (A production-sized queue drops what it
//!    cannot hold while the publishers outrun fusion; the latency phase shows the
//!    sustained rate without drops.)
//! 4. **Latency**: a fresh server; the publishers are paced at `--rate` messages/s in total,
//!    while a probe robot publishes every 10 ms and an HTTP client polls
//!    `GET /api/v1/robots/probe` over a keep-alive connection. Latency is from just before
//!    the probe's `put` to the first HTTP response that shows its sequence number.
//!
//! Everything runs in one process, so publishers, router, fusion and HTTP share the CPU.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use fleetmap_agent::FilterKind;
use fleetmap_agent::core::{AgentConfig, AgentCore};
use fleetmap_agent::filters::{build_estimator, params_for_scenario};
use fleetmap_proto as proto;
use fleetmap_sim::Simulation;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;

use crate::http_client::HttpClient;
use crate::server::{Server, ServerConfig, router_config};

/// Arguments of `fleetmap-server bench-ingest`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Simulated robots.
    #[arg(long, default_value_t = 100)]
    pub robots: usize,
    /// Publisher zenoh sessions (robots are spread over them).
    #[arg(long, default_value_t = 10)]
    pub sessions: usize,
    /// Messages generated per robot (one per simulation step).
    #[arg(long, default_value_t = 500)]
    pub messages_per_robot: usize,
    /// Each robot's messages are sent this many times, re-stamped with new sequence numbers
    /// (so every copy is newer and fused like a fresh message): longer runs without a longer
    /// simulation.
    #[arg(long, default_value_t = 4)]
    pub rounds: usize,
    /// Robots' filter for message generation (the messages have the same shape either way).
    #[arg(long, value_enum, default_value = "ekf")]
    pub filter: FilterKind,
    /// Scenario (file or shipped name); its fleet is regenerated for `--robots`.
    #[arg(long, default_value = "fleet_8_2000")]
    pub scenario: String,
    /// Simulator seed (default: the scenario's own).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Offered load of the latency phase (messages/s, all robots together).
    #[arg(long, default_value_t = 20_000.0)]
    pub rate: f64,
    /// Base TCP port: the bare router, the fused server and the latency server listen on
    /// this port and the next two (0: pick free ports).
    #[arg(long, default_value_t = 0)]
    pub port: u16,
}

/// The JSON report of `bench-ingest`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BenchReport {
    /// Robots.
    pub robots: usize,
    /// Publisher sessions.
    pub sessions: usize,
    /// Messages per phase.
    pub messages: usize,
    /// Mean encoded message size \[bytes\].
    pub payload_bytes_mean: f64,
    /// Largest encoded message \[bytes\].
    pub payload_bytes_max: usize,
    /// Time to generate the messages \[s\].
    pub generate_s: f64,
    /// Bare zenoh: messages received per second.
    pub bare_msgs_per_s: f64,
    /// Bare zenoh: messages received (of `messages`).
    pub bare_received: u64,
    /// Fused: messages accepted by the core per second.
    pub fused_msgs_per_s: f64,
    /// Fused: messages accepted by the core.
    pub fused_accepted: u64,
    /// Fused: samples dropped by the full receive queue.
    pub fused_dropped: u64,
    /// Fused: messages rejected (should be 0).
    pub fused_rejected: u64,
    /// `fused_msgs_per_s / bare_msgs_per_s`.
    pub fused_over_bare: f64,
    /// Global landmarks in the fused map after the fused phase.
    pub landmarks_fused: usize,
    /// Latency phase: achieved offered load \[messages/s\].
    pub latency_load_msgs_per_s: f64,
    /// Latency phase: samples dropped by the receive queue.
    pub latency_dropped: u64,
    /// Probe messages whose latency was measured.
    pub latency_samples: usize,
    /// Publish → visible over HTTP, median \[ms\].
    pub latency_p50_ms: f64,
    /// Publish → visible over HTTP, 99th percentile \[ms\].
    pub latency_p99_ms: f64,
    /// Publish → visible over HTTP, maximum \[ms\].
    pub latency_max_ms: f64,
}

/// Pre-encoded messages of one robot, in sequence order.
struct RobotMessages {
    robot_id: String,
    payloads: Vec<ZBytes>,
}

/// Runs the benchmark.
pub async fn run(args: &BenchArgs) -> anyhow::Result<BenchReport> {
    anyhow::ensure!(
        args.robots > 0 && args.sessions > 0 && args.messages_per_robot > 0 && args.rounds > 0,
        "counts must be positive"
    );
    anyhow::ensure!(args.rate.is_finite() && args.rate > 0.0, "--rate must be positive");
    let generate_started = Instant::now();
    let robots = tokio::task::spawn_blocking({
        let args = args.clone();
        move || generate(&args)
    })
    .await??;
    let generate_s = generate_started.elapsed().as_secs_f64();
    let sizes: Vec<usize> = robots.iter().flat_map(|r| r.payloads.iter().map(ZBytes::len)).collect();
    let messages = sizes.len();
    tracing::info!(messages, generate_s, "messages generated");
    let robots = Arc::new(robots);
    let ports = pick_ports(args.port)?;

    // Bare zenoh.
    let (bare_received, bare_msgs_per_s) = {
        let endpoint = format!("tcp/127.0.0.1:{}", ports[0]);
        let router = zenoh::open(router_config(std::slice::from_ref(&endpoint))?)
            .await
            .map_err(|e| anyhow::anyhow!("bare router: {e}"))?;
        let count = Arc::new(AtomicU64::new(0));
        let bytes = Arc::new(AtomicU64::new(0));
        let (c, b) = (count.clone(), bytes.clone());
        let subscriber = router
            .declare_subscriber(proto::keys::robots_wildcard(proto::keys::DEFAULT_FLEET))
            .callback(move |sample| {
                b.fetch_add(sample.payload().len() as u64, Ordering::Relaxed);
                c.fetch_add(1, Ordering::Relaxed);
            })
            .await
            .map_err(|e| anyhow::anyhow!("bare subscriber: {e}"))?;
        let publishers = Publishers::connect(&endpoint, args.sessions, &robots).await?;
        let started = Instant::now();
        publishers.publish_all(None).await?;
        let (received, elapsed) =
            wait_for(|| count.load(Ordering::Relaxed), messages as u64, started, Duration::from_secs(30))
                .await;
        publishers.close().await;
        drop(subscriber);
        let _ = router.close().await;
        (received, received as f64 / elapsed.as_secs_f64())
    };
    tracing::info!(bare_received, bare_msgs_per_s, "bare zenoh done");

    // Fused.
    let (fused_accepted, fused_msgs_per_s, fused_dropped, fused_rejected, landmarks_fused) = {
        let endpoint = format!("tcp/127.0.0.1:{}", ports[1]);
        let config = ServerConfig { queue_capacity: messages.max(65_536), ..server_config(&endpoint) };
        let server = Server::start(&config).await?;
        let publishers = Publishers::connect(&endpoint, args.sessions, &robots).await?;
        let started = Instant::now();
        publishers.publish_all(None).await?;
        let state = server.state().clone();
        let (handled, elapsed) = wait_for(
            || state.ingest.handled.load(Ordering::Relaxed) + state.ingest.dropped.load(Ordering::Relaxed),
            messages as u64,
            started,
            Duration::from_secs(60),
        )
        .await;
        publishers.close().await;
        let dropped = state.ingest.dropped.load(Ordering::Relaxed);
        let mut core = server.shutdown().await?;
        let stats = core.stats();
        // `handled` counts drops too; the rate is of the messages the core accepted.
        tracing::debug!(handled, "fused phase over");
        (
            stats.accepted,
            stats.accepted as f64 / elapsed.as_secs_f64(),
            dropped,
            stats.rejected,
            core.fused_landmarks().len(),
        )
    };
    tracing::info!(fused_accepted, fused_msgs_per_s, fused_dropped, "fused done");

    // Latency under a paced load.
    let latency = {
        let endpoint = format!("tcp/127.0.0.1:{}", ports[2]);
        let server = Server::start(&server_config(&endpoint)).await?;
        let publishers = Publishers::connect(&endpoint, args.sessions, &robots).await?;
        let probe = Probe::connect(&endpoint).await?;
        let mut http = HttpClient::connect(server.http_addr()).await?;
        let load_started = Instant::now();
        let load = tokio::spawn({
            let rate = args.rate;
            async move { publishers.publish_all(Some(rate)).await.map(|()| publishers) }
        });
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let sent_at = probe.times.clone();
        let probe_task = tokio::spawn(probe.run(stop.clone()));
        let mut latencies_ms = Vec::new();
        let mut seen = 0u64;
        while !load.is_finished() {
            let response = http.get("/api/v1/robots/probe", &[]).await?;
            let now = Instant::now();
            if response.status == 200 {
                let last_seq = response.json()?["last_seq"].as_u64().unwrap_or(0);
                let times = sent_at.lock().expect("probe times");
                while seen < last_seq + 1 && (seen as usize) < times.len() {
                    latencies_ms.push(now.duration_since(times[seen as usize]).as_secs_f64() * 1e3);
                    seen += 1;
                }
            }
            tokio::task::yield_now().await;
        }
        let load_s = load_started.elapsed().as_secs_f64();
        stop.store(true, Ordering::Relaxed);
        let publishers = load.await.context("load task panicked")??;
        probe_task.await.context("probe task panicked")??;
        publishers.close().await;
        let dropped = server.state().ingest.dropped.load(Ordering::Relaxed);
        server.shutdown().await?;
        latencies_ms.sort_by(f64::total_cmp);
        (messages as f64 / load_s, dropped, latencies_ms)
    };
    let (latency_load_msgs_per_s, latency_dropped, latencies_ms) = latency;

    Ok(BenchReport {
        robots: args.robots,
        sessions: args.sessions,
        messages,
        payload_bytes_mean: sizes.iter().sum::<usize>() as f64 / messages as f64,
        payload_bytes_max: sizes.iter().copied().max().unwrap_or(0),
        generate_s,
        bare_msgs_per_s,
        bare_received,
        fused_msgs_per_s,
        fused_accepted,
        fused_dropped,
        fused_rejected,
        fused_over_bare: fused_msgs_per_s / bare_msgs_per_s,
        landmarks_fused,
        latency_load_msgs_per_s,
        latency_dropped,
        latency_samples: latencies_ms.len(),
        latency_p50_ms: percentile(&latencies_ms, 0.50),
        latency_p99_ms: percentile(&latencies_ms, 0.99),
        latency_max_ms: latencies_ms.last().copied().unwrap_or(f64::NAN),
    })
}

fn server_config(endpoint: &str) -> ServerConfig {
    // The latency probe polls HTTP as fast as it can: no rate limit.
    let http_security =
        crate::http_security::HttpSecurityConfig { rate_limit_per_s: 0, ..Default::default() };
    ServerConfig {
        zenoh: vec![endpoint.to_owned()],
        http: "127.0.0.1:0".to_owned(),
        http_security,
        ..ServerConfig::default()
    }
}

/// Three consecutive ports from `base`, or three free ones.
fn pick_ports(base: u16) -> anyhow::Result<[u16; 3]> {
    if base != 0 {
        return Ok([base, base + 1, base + 2]);
    }
    let listeners: Vec<std::net::TcpListener> =
        (0..3).map(|_| std::net::TcpListener::bind("127.0.0.1:0")).collect::<Result<_, _>>()?;
    let mut ports = [0; 3];
    for (port, listener) in ports.iter_mut().zip(&listeners) {
        *port = listener.local_addr()?.port();
    }
    Ok(ports)
}

/// Polls `count` until it reaches `target` or stops growing for 2 s (or `timeout`); returns
/// the count and the time from `started` to when it last grew.
async fn wait_for(
    count: impl Fn() -> u64,
    target: u64,
    started: Instant,
    timeout: Duration,
) -> (u64, Duration) {
    let mut last = (0u64, started.elapsed());
    loop {
        let now = count();
        if now > last.0 {
            last = (now, started.elapsed());
        }
        if now >= target || started.elapsed() - last.1 > Duration::from_secs(2) || started.elapsed() > timeout
        {
            return last;
        }
        tokio::time::sleep(Duration::from_micros(500)).await;
    }
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = ((sorted.len() as f64 * q).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1]
}

/// Runs the agent cores offline and encodes every message.
fn generate(args: &BenchArgs) -> anyhow::Result<Vec<RobotMessages>> {
    let mut scenario = crate::demo::demo_scenario(&args.scenario, args.robots, None)?;
    scenario.duration_s = scenario.dt_s * args.messages_per_robot as f64;
    scenario.validate()?;
    let seed = args.seed.unwrap_or(scenario.seed);
    let mut sim = Simulation::new(&scenario, seed)?;
    let mut cores = Vec::with_capacity(args.robots);
    let mut envelopes: Vec<Vec<proto::Envelope>> = Vec::with_capacity(args.robots);
    for index in 0..sim.robot_count() {
        let params = params_for_scenario(&sim, index).context("robot start pose")?;
        let estimator = build_estimator(args.filter, &params)?;
        let robot_id = sim.robot_name(index).context("robot name")?.to_owned();
        let config = AgentConfig { robot_id, epoch: 1, publish_period_s: 0.0, ..AgentConfig::default() };
        cores.push(AgentCore::new(config, estimator)?);
        envelopes.push(Vec::with_capacity(args.messages_per_robot));
    }
    while let Some(step) = sim.step() {
        for (robot, (core, out)) in step.robots.iter().zip(cores.iter_mut().zip(envelopes.iter_mut())) {
            core.handle_control(step.t_s, &robot.measured_control, robot.dt_s)?;
            if !robot.observations.is_empty() {
                core.handle_observations(step.t_s, &robot.observations)?;
            }
            out.extend(core.poll_outbound(step.t_s));
        }
    }
    let mut out = Vec::with_capacity(args.robots);
    for (core, envelopes) in cores.iter().zip(envelopes) {
        let per_round = envelopes.len() as u64;
        let mut payloads = Vec::with_capacity(envelopes.len() * args.rounds);
        for round in 0..args.rounds as u64 {
            for envelope in &envelopes {
                let mut envelope = envelope.clone();
                envelope.seq += round * per_round;
                payloads.push(ZBytes::from(proto::encode(&envelope)?));
            }
        }
        out.push(RobotMessages { robot_id: core.config().robot_id.clone(), payloads });
    }
    Ok(out)
}

/// A session and its publishers, each with the index of its robot.
type SessionPublishers = (zenoh::Session, Vec<(Arc<zenoh::pubsub::Publisher<'static>>, usize)>);

/// `--sessions` client sessions with one `Block` publisher per robot.
struct Publishers {
    sessions: Vec<SessionPublishers>,
    robots: Arc<Vec<RobotMessages>>,
}

impl Publishers {
    async fn connect(
        endpoint: &str,
        sessions: usize,
        robots: &Arc<Vec<RobotMessages>>,
    ) -> anyhow::Result<Self> {
        let mut out = Vec::with_capacity(sessions);
        for s in 0..sessions.min(robots.len()) {
            let session = fleetmap_agent::shell::open_client(fleetmap_agent::shell::client_config(&[
                endpoint.to_owned(),
            ])?)
            .await?;
            let mut publishers = Vec::new();
            for (index, robot) in robots.iter().enumerate().filter(|(i, _)| i % sessions == s) {
                let key = proto::keys::robot_topic(
                    proto::keys::DEFAULT_FLEET,
                    &robot.robot_id,
                    proto::keys::TopicKind::Landmarks,
                );
                let publisher = session
                    .declare_publisher(key)
                    .congestion_control(CongestionControl::Block)
                    .await
                    .map_err(|e| anyhow::anyhow!("declaring a publisher: {e}"))?;
                publishers.push((Arc::new(publisher), index));
            }
            out.push((session, publishers));
        }
        // Let the router's subscription reach the new sessions.
        tokio::time::sleep(Duration::from_millis(300)).await;
        Ok(Self { sessions: out, robots: robots.clone() })
    }

    /// Publishes every message, each session in its own task, robots interleaved in
    /// sequence order; paced at `rate` messages/s in total if given.
    async fn publish_all(&self, rate: Option<f64>) -> anyhow::Result<()> {
        let per_session_rate = rate.map(|r| r / self.sessions.len() as f64);
        let mut tasks = Vec::new();
        for (_, publishers) in &self.sessions {
            let publishers: Vec<_> = publishers.iter().map(|(p, i)| (p.clone(), *i)).collect();
            let robots = self.robots.clone();
            tasks.push(tokio::spawn(async move {
                let started = Instant::now();
                let longest = publishers.iter().map(|(_, i)| robots[*i].payloads.len()).max().unwrap_or(0);
                let mut sent = 0u64;
                for seq in 0..longest {
                    for (publisher, index) in &publishers {
                        let Some(payload) = robots[*index].payloads.get(seq) else { continue };
                        publisher.put(payload.clone()).await.map_err(|e| anyhow::anyhow!("put: {e}"))?;
                        sent += 1;
                        if let Some(rate) = per_session_rate {
                            let due = started + Duration::from_secs_f64(sent as f64 / rate);
                            if due > Instant::now() {
                                tokio::time::sleep_until(due.into()).await;
                            }
                        }
                    }
                }
                anyhow::Ok(())
            }));
        }
        for task in tasks {
            task.await.context("publisher task panicked")??;
        }
        Ok(())
    }

    async fn close(self) {
        for (session, publishers) in self.sessions {
            drop(publishers);
            let _ = session.close().await;
        }
    }
}

/// Send instants of the probe's messages, by sequence number.
type ProbeTimes = Arc<std::sync::Mutex<Vec<Instant>>>;

/// A robot `probe` publishing a small message every 10 ms, recording when.
struct Probe {
    session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    times: ProbeTimes,
}

impl Probe {
    async fn connect(endpoint: &str) -> anyhow::Result<Self> {
        let session =
            fleetmap_agent::shell::open_client(fleetmap_agent::shell::client_config(&[endpoint.to_owned()])?)
                .await?;
        let key =
            proto::keys::robot_topic(proto::keys::DEFAULT_FLEET, "probe", proto::keys::TopicKind::Landmarks);
        let publisher = session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(|e| anyhow::anyhow!("declaring the probe publisher: {e}"))?;
        Ok(Self { session, publisher, times: ProbeTimes::default() })
    }

    async fn run(self, stop: Arc<std::sync::atomic::AtomicBool>) -> anyhow::Result<()> {
        let times = self.times.clone();
        let mut ticker = tokio::time::interval(Duration::from_millis(10));
        let mut seq = 0u64;
        while !stop.load(Ordering::Relaxed) {
            ticker.tick().await;
            let envelope = probe_envelope(seq);
            let bytes = proto::encode(&envelope)?;
            times.lock().expect("probe times").push(Instant::now());
            self.publisher.put(bytes).await.map_err(|e| anyhow::anyhow!("probe put: {e}"))?;
            seq += 1;
        }
        drop(self.publisher);
        let _ = self.session.close().await;
        Ok(())
    }
}

fn probe_envelope(seq: u64) -> proto::Envelope {
    let entries = (0..16)
        .map(|i| proto::LandmarkEntry {
            landmark: 1_000_000 + i,
            scope: proto::IdScope::Local,
            information: [100.0, 0.0, 0.0, 100.0],
            information_vector: [100.0 * seq as f64 * 1e-3, 100.0 * f64::from(i)],
        })
        .collect();
    proto::Envelope {
        version: proto::WIRE_VERSION,
        robot_id: "probe".to_owned(),
        epoch: 1,
        seq,
        stamp_s: seq as f64 * 0.01,
        body: proto::Body::LandmarkInfo(proto::LandmarkInfo {
            pose: proto::PoseEstimate { pose: [0.0, 0.0, 0.0], cov: [0.01, 0.0, 0.0, 0.01, 0.0, 0.001] },
            landmarks_total: 16,
            entries,
        }),
    }
}
