//! Issue 8's fault-injection suite: under send-path loss, duplication and reordering, packet
//! loss on a real link, partitions, `kill -9` of an agent or of the server and a stopped server,
//! nothing the server acknowledged is lost, nothing is applied twice, and once the faults heal
//! the served map equals the fault-free reference of the same seed (within ε, see
//! `fleetmap_tests::harness`).
//!
//! Every scenario runs 3 EKF robots of `fleet_4_200` in this process (their send path through a
//! seeded `fleetmap_agent::faults::SendFaults`, which also records what went on the wire),
//! except where a process must die: the server of the kill and stop scenarios and the killed
//! agent are `fleetmap-fault-node` child processes. Each prints one `FAULT-ROW` line (run with
//! `--no-capture`), the rows of the table in `docs/RELIABILITY.md`.
//!
//! Time: robots drive paced (`speed` simulated seconds per wall second), so a fault that lasts
//! wall-clock seconds meets zenoh's real lease and reconnection timers; the 120 s partition is
//! 120 s of *simulated* time at speed 10 (12 s of wall clock).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use fleetmap_agent::faults::FaultConfig;
use fleetmap_agent::state::SEQ_BLOCK;
use fleetmap_proto::StoredSeq;
use fleetmap_tests::chaos::{ChaosProxy, Mode};
use fleetmap_tests::harness::{
    self, AckClient, LandmarkMap, Row, ServerChild, SimAgent, TestServer, check_acknowledged, fleet_counters,
    load_store, robot_counters, robot_ids,
};
use fleetmap_tests::netem::Netns;

const ROBOTS: usize = 3;

fn node() -> &'static Path {
    Path::new(env!("CARGO_BIN_EXE_fleetmap-fault-node"))
}

/// Sleeps until `at_s` wall seconds after `start`.
async fn at(start: Instant, at_s: f64) {
    tokio::time::sleep_until((start + Duration::from_secs_f64(at_s)).into()).await;
}

/// What every scenario starts from.
struct Start {
    /// The fleet's drive.
    scenario: fleetmap_sim::Scenario,
    /// Its fault-free map, the one a healed run must end with.
    reference: LandmarkMap,
    /// A fresh directory (removed when dropped) holding the server's store.
    dir: tempfile::TempDir,
    /// The server's store path in it.
    store: PathBuf,
}

/// A `duration_s` drive of the fleet, its reference map, checked to have enough landmarks
/// for a comparison to mean anything, and a fresh store path.
async fn start(duration_s: f64) -> Start {
    let scenario = harness::scenario(ROBOTS, duration_s);
    let reference = harness::reference_map(&scenario, ROBOTS).await;
    assert!(reference.len() > 50, "only {} landmarks in the reference", reference.len());
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("server.redb");
    Start { scenario, reference, dir, store }
}

/// Robots `r1..r3`, every one with `faults(i)` on its send path, all to `endpoint`.
fn spawn_fleet(
    scenario: &fleetmap_sim::Scenario,
    endpoint: &str,
    speed: f64,
    faults: impl Fn(usize) -> FaultConfig,
) -> Vec<SimAgent> {
    robot_ids(ROBOTS)
        .iter()
        .enumerate()
        .map(|(i, id)| SimAgent::spawn(scenario, id, endpoint, speed, faults(i)))
        .collect()
}

/// Send-path loss `drop` on every robot, for the whole drive; healed at its end.
async fn send_path_loss(name: &str, drop: f64) {
    let Start { scenario, reference, dir: _dir, store } = start(60.0).await;
    let endpoint = format!("tcp/127.0.0.1:{}", harness::free_port());
    let mut server = TestServer::in_process(&endpoint, &store).await;
    let mut agents = spawn_fleet(&scenario, &endpoint, 20.0, |i| FaultConfig {
        drop,
        ..FaultConfig::none(100 + i as u64)
    });
    let mut row = Row { scenario: name.into(), ..Row::default() };
    harness::finish(&mut row, &mut server, &store, &mut agents, &reference, Default::default(), &[]).await;
    // The faults happened: seeded, so the count is fixed for a given number of offers; at
    // least a third of the expected drops (≈ 20 ± 4.4 of ≈ 420 offers at 5 %) is far below it.
    let (offered, dropped) =
        agents.iter().map(|a| a.stats()).fold((0, 0), |(o, d), s| (o + s.offered, d + s.dropped));
    assert!(dropped as f64 > offered as f64 * drop / 3.0, "{dropped} of {offered} dropped");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn send_path_loss_5_percent() {
    send_path_loss("send-path loss 5 %", 0.05).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn send_path_loss_20_percent() {
    send_path_loss("send-path loss 20 %", 0.20).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicated_and_reordered_messages() {
    let Start { scenario, reference, dir: _dir, store } = start(60.0).await;
    let port = harness::free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut server = TestServer::in_process(&endpoint, &store).await;
    // r1 also crosses a proxy adding 20–50 ms to every buffer (latency, in order).
    let proxy =
        ChaosProxy::start("127.0.0.1:0".parse().unwrap(), ([127, 0, 0, 1], port).into(), 9).await.unwrap();
    proxy.set(Mode::Delay { base: Duration::from_millis(20), jitter: Duration::from_millis(30) });
    let faults =
        |i: usize| FaultConfig { duplicate: 0.2, reorder_window: 8, ..FaultConfig::none(200 + i as u64) };
    let mut agents: Vec<SimAgent> = robot_ids(ROBOTS)
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let to = if i == 0 { proxy.endpoint() } else { endpoint.clone() };
            SimAgent::spawn(&scenario, id, &to, 20.0, faults(i))
        })
        .collect();
    let mut row =
        Row { scenario: "duplicates 20 % + reordering (window 8), r1 +20–50 ms".into(), ..Row::default() };
    harness::finish(&mut row, &mut server, &store, &mut agents, &reference, Default::default(), &[]).await;
    for agent in &agents {
        let stats = agent.stats();
        assert!(stats.duplicated > 10 && stats.reordered > 10, "{}: {stats:?}", agent.id);
    }
    // The server saw the duplicates (and applied none: `finish` asserted it).
    assert!(row.duplicates > 10, "{row:?}");
    assert!(proxy.stats().bytes_up.load(std::sync::atomic::Ordering::Relaxed) > 0);
}

/// r1 through a proxy that fails as `mode` from `from_s` for `for_s` wall seconds; r2 and r3
/// direct. During the partition r2's and r3's acks must keep advancing.
async fn partition(name: &str, mode: Mode, duration_s: f64, speed: f64, from_s: f64, for_s: f64) {
    let Start { scenario, reference, dir: _dir, store } = start(duration_s).await;
    let port = harness::free_port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut server = TestServer::in_process(&endpoint, &store).await;
    let proxy =
        ChaosProxy::start("127.0.0.1:0".parse().unwrap(), ([127, 0, 0, 1], port).into(), 3).await.unwrap();
    let start = Instant::now();
    let mut agents: Vec<SimAgent> = robot_ids(ROBOTS)
        .iter()
        .enumerate()
        .map(|(i, id)| {
            let to = if i == 0 { proxy.endpoint() } else { endpoint.clone() };
            SimAgent::spawn(&scenario, id, &to, speed, FaultConfig::none(300 + i as u64))
        })
        .collect();
    let acks = AckClient::connect(&endpoint).await;
    // Partition a robot that is connected and acknowledged (normally long before `from_s`).
    acks.first("r1", harness::CONVERGE_TIMEOUT).await;
    at(start, from_s).await;
    let partitioned = Instant::now();
    proxy.set(mode);
    let others_before = [acks.query("r2").await.flatten(), acks.query("r3").await.flatten()];
    tokio::time::sleep_until((partitioned + Duration::from_secs_f64(for_s)).into()).await;
    let others_after = [acks.query("r2").await.flatten(), acks.query("r3").await.flatten()];
    let r1_newest = agents[0].newest_on_wire();
    proxy.set(Mode::Pass);
    assert!(!agents[0].drive_finished(), "the drive must outlast the partition");
    // The other robots were acknowledged all along.
    for (before, after) in others_before.iter().zip(&others_after) {
        assert!(after > before, "another robot stalled: {before:?} → {after:?}");
    }
    // r1: from the heal until a message sent after it is acknowledged.
    let want = r1_newest.map(|s| StoredSeq { seq: s.seq + 1, ..s }).expect("r1 sent");
    let recovery = acks.wait_for("r1", want, harness::CONVERGE_TIMEOUT).await;
    acks.close().await;
    let mut row = Row { scenario: name.into(), recovery_s: Some(recovery.as_secs_f64()), ..Row::default() };
    harness::finish(&mut row, &mut server, &store, &mut agents, &reference, Default::default(), &[]).await;
    if mode == Mode::Cut {
        // r1's link was cut and its reconnection attempts refused until the heal.
        assert!(proxy.stats().refused.load(std::sync::atomic::Ordering::Relaxed) > 0);
    }
    assert!(proxy.stats().connections.load(std::sync::atomic::Ordering::Relaxed) >= 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn partition_of_one_robot_for_10_s() {
    // 10 s of wall clock as a black hole (longer than zenoh's 5 s lease), robots at speed 5:
    // 90 simulated seconds in 18 s, the partition from 3 s to 13 s.
    partition("partition r1 10 s (black hole, wall clock)", Mode::Stall, 90.0, 5.0, 3.0, 10.0).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn partition_of_one_robot_for_120_simulated_s() {
    // 120 simulated seconds at speed 10 (12 s of wall clock) with the link cut: 160 simulated
    // seconds, the partition from simulated 15 s to 135 s.
    partition("partition r1 120 s (cut, simulated ×10)", Mode::Cut, 160.0, 10.0, 1.5, 12.0).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_of_the_server_mid_ingest_and_restart() {
    let Start { scenario, reference, dir: _dir, store } = start(60.0).await;
    let mut child = ServerChild::start(node(), harness::free_port(), &store).await;
    let endpoint = child.endpoint();
    let start = Instant::now();
    let mut agents = spawn_fleet(&scenario, &endpoint, 5.0, |i| FaultConfig::none(400 + i as u64));
    let ids = robot_ids(ROBOTS);
    let acks = AckClient::connect(&endpoint).await;

    // Mid-ingest (simulated 25 s of 60): the watermarks, then kill -9 at once.
    for id in &ids {
        acks.first(id, harness::CONVERGE_TIMEOUT).await;
    }
    at(start, 5.0).await;
    let before = fleet_counters(child.http_addr(), &ids).await;
    let mut watermarks = Vec::new();
    for id in &ids {
        watermarks.push(acks.query(id).await.flatten());
    }
    child.kill9();
    assert!(watermarks.iter().all(Option::is_some), "nothing acknowledged before the kill: {watermarks:?}");

    // What the store holds now, before any agent could resend anything.
    let stored = load_store(&store);
    let mut row =
        Row { scenario: "kill -9 server mid-ingest, restart on its store".into(), ..Row::default() };
    for (agent, watermark) in agents.iter_mut().zip(&watermarks) {
        let id = agent.id.clone();
        let check = check_acknowledged(agent.wire(), &id, *watermark, &stored);
        assert!(check.checked > 0, "{}: nothing to check", agent.id);
        row.ack_lost += check.lost;
        row.ack_checked += check.checked;
        let snapshot = stored.robots.iter().find(|r| r.robot.robot_id == agent.id).expect("robot stored");
        let newest = snapshot.robot.newest.map(|(epoch, seq)| StoredSeq { epoch, seq });
        assert!(newest >= *watermark, "{}: stored {newest:?} < acknowledged {watermark:?}", agent.id);
    }
    assert_eq!(row.ack_lost, 0, "acknowledged entries lost in the crash: {row:?}");

    // Down for a second while the robots go on; then a new server on the same store and port.
    tokio::time::sleep(Duration::from_secs(1)).await;
    child.restart().await;
    let restarted = Instant::now();
    for (id, watermark) in ids.iter().zip(&watermarks) {
        let answer = acks.answer(id, harness::CONVERGE_TIMEOUT).await;
        assert!(answer >= *watermark, "{id}: the restarted server acknowledges {answer:?} < {watermark:?}");
    }
    harness::recovery(&acks, &mut agents).await;
    row.recovery_s = Some(restarted.elapsed().as_secs_f64());
    acks.close().await;
    let mut server = TestServer::Child(child);
    // `finish` adds the end-of-run check of the final store to the crash check above.
    harness::finish(&mut row, &mut server, &store, &mut agents, &reference, before, &[]).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kill_9_of_an_agent_and_restart_with_its_state_dir() {
    let Start { scenario, reference, dir, store } = start(60.0).await;
    let scenario_file = dir.path().join("scenario.toml");
    std::fs::write(&scenario_file, scenario.to_toml_string().unwrap()).unwrap();
    let state_dir = dir.path().join("r1-state");
    let endpoint = format!("tcp/127.0.0.1:{}", harness::free_port());
    let mut server = TestServer::in_process(&endpoint, &store).await;

    // r1 is `fleetmap-agent run --state-dir` in a child process; r2 and r3 in this one.
    let run_r1 = || {
        std::process::Command::new(node())
            .args([
                "agent",
                "--connect",
                endpoint.as_str(),
                "--robot-id",
                "r1",
                "--filter",
                "ekf",
                "--speed",
                "10",
            ])
            .arg("--scenario")
            .arg(&scenario_file)
            .arg("--state-dir")
            .arg(&state_dir)
            .spawn()
            .expect("spawning r1")
    };
    let start = Instant::now();
    let mut r1 = KillOnDrop(run_r1());
    let mut agents: Vec<SimAgent> = robot_ids(ROBOTS)[1..]
        .iter()
        .enumerate()
        .map(|(i, id)| SimAgent::spawn(&scenario, id, &endpoint, 10.0, FaultConfig::none(500 + i as u64)))
        .collect();
    let acks = AckClient::connect(&endpoint).await;

    // Mid-run (simulated ~30 s of 60): kill -9, one second down, restart on the state dir.
    at(start, 3.0).await;
    let watermark = acks.first("r1", harness::CONVERGE_TIMEOUT).await;
    let before = robot_counters(server.http_addr(), "r1").await.expect("r1 known");
    r1.kill9();
    tokio::time::sleep(Duration::from_secs(1)).await;
    let restarted = Instant::now();
    r1 = KillOnDrop(run_r1());
    // The restarted run continues the epoch with seqs from the next reservation block on, past
    // every seq the killed run used (it used fewer than a block).
    assert!(before.last_seq < SEQ_BLOCK, "{before:?}");
    let want = StoredSeq { seq: SEQ_BLOCK, ..watermark };
    acks.wait_for("r1", want, harness::CONVERGE_TIMEOUT).await;
    let recovery = restarted.elapsed();
    let after = robot_counters(server.http_addr(), "r1").await.expect("r1 known");
    assert_eq!(after.epoch, before.epoch, "the restart did not continue r1's epoch");
    assert!(acks.query("r1").await.flatten() >= Some(watermark));
    acks.close().await;

    let mut row = Row {
        scenario: "kill -9 agent r1 mid-run, restart with --state-dir".into(),
        recovery_s: Some(recovery.as_secs_f64()),
        ..Row::default()
    };
    let finals =
        harness::finish(&mut row, &mut server, &store, &mut agents, &reference, Default::default(), &["r1"])
            .await;
    // r1's messages (the child's) as the server counted them: none received twice — a reused
    // seq after the restart would be — and none applied twice.
    let r1_final = finals["r1"];
    assert_eq!((r1_final.duplicates, r1_final.duplicates_applied), (0, 0), "{r1_final:?}");
    let stored = load_store(&store);
    let r1_stored = stored.robots.iter().find(|r| r.robot.robot_id == "r1").expect("r1 stored");
    assert_eq!(r1_stored.robot.epoch, watermark.epoch);
    assert!(r1_stored.robot.newest > Some((watermark.epoch, before.last_seq)));
    drop(r1);
}

/// A child process killed (SIGKILL) when dropped.
struct KillOnDrop(std::process::Child);

impl KillOnDrop {
    fn kill9(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        self.kill9();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn server_stopped_with_sigstop_for_5_s() {
    let Start { scenario, reference, dir: _dir, store } = start(60.0).await;
    let child = ServerChild::start(node(), harness::free_port(), &store).await;
    let endpoint = child.endpoint();
    let start = Instant::now();
    let mut agents = spawn_fleet(&scenario, &endpoint, 5.0, |i| FaultConfig::none(600 + i as u64));
    let offered = |agents: &[SimAgent]| agents.iter().map(|a| a.stats().offered).sum::<u64>();

    at(start, 3.0).await;
    let before = offered(&agents);
    let rate_before = before as f64 / start.elapsed().as_secs_f64();
    child.signal("STOP");
    let stopped = Instant::now();
    tokio::time::sleep(Duration::from_secs(5)).await;
    let during = offered(&agents) - before;
    let rate_during = during as f64 / stopped.elapsed().as_secs_f64();
    child.signal("CONT");
    let continued = Instant::now();
    // The robots' loops never waited for the stopped server (generous: a quarter of the rate).
    assert!(rate_during > 0.25 * rate_before, "agents slowed down: {rate_during:.1}/s vs {rate_before:.1}/s");
    // The server serves again (no deadlock in ingest, fusion, store or HTTP).
    while harness::served_map(child.http_addr()).await.is_none() {
        assert!(continued.elapsed() < Duration::from_secs(30), "the server does not answer after SIGCONT");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let acks = AckClient::connect(&endpoint).await;
    harness::recovery(&acks, &mut agents).await;
    acks.close().await;
    let mut row = Row {
        scenario: "server SIGSTOP 5 s, SIGCONT".into(),
        recovery_s: Some(continued.elapsed().as_secs_f64()),
        ..Row::default()
    };
    let mut server = TestServer::Child(child);
    harness::finish(&mut row, &mut server, &store, &mut agents, &reference, Default::default(), &[]).await;
}

/// Packet loss `percent` % at both ends of a veth link between the robots and the server.
async fn packet_loss(name: &str, percent: u32) {
    if let Err(why) = Netns::available() {
        // `.ci/run` sets this as root, where the scenario must run.
        assert!(std::env::var_os("FLEETMAP_REQUIRE_NETNS").is_none(), "packet loss cannot run: {why}");
        eprintln!("SKIPPED: packet loss needs a network namespace and nftables: {why}");
        return;
    }
    let netns = Netns::create(percent).expect("network namespace");
    let Start { scenario, reference, dir: _dir, store } = start(60.0).await;
    let port = harness::free_port();
    let endpoint = format!("tcp/{}:{port}", netns.host_ip());
    let mut server = TestServer::in_process(&endpoint, &store).await;
    // The robots reach the server through a relay inside the namespace: both TCP hops cross
    // the veth, each direction through one lossy ingress.
    let relay_port = harness::free_port();
    let mut relay = netns.command(node().to_str().unwrap());
    relay
        .args(["relay", "--listen", format!("0.0.0.0:{relay_port}").as_str(), "--upstream"])
        .arg(format!("{}:{port}", netns.host_ip()))
        .stdout(std::process::Stdio::piped());
    let mut relay = KillOnDrop(relay.spawn().expect("spawning the relay"));
    let mut line = String::new();
    std::io::BufRead::read_line(&mut std::io::BufReader::new(relay.0.stdout.take().unwrap()), &mut line)
        .unwrap();
    assert!(line.starts_with("listening"), "relay said {line:?}");
    netns.set_loss(percent).expect("nft rules");
    let to = format!("tcp/{}:{relay_port}", netns.ns_ip());
    let mut agents = spawn_fleet(&scenario, &to, 10.0, |i| FaultConfig::none(700 + i as u64));
    for agent in &mut agents {
        agent.finish_drive().await;
    }
    let (host_dropped, ns_dropped) = netns.dropped();
    netns.set_loss(0).expect("nft rules");
    let mut row = Row { scenario: name.into(), ..Row::default() };
    harness::finish(&mut row, &mut server, &store, &mut agents, &reference, Default::default(), &[]).await;
    println!("{name}: packets dropped at the host end {host_dropped}, at the namespace end {ns_dropped}");
    assert!(host_dropped > 0 && ns_dropped > 0, "no packet was dropped");
    relay.kill9();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn packet_loss_5_percent_on_a_veth_link() {
    packet_loss("packet loss 5 % (veth + nft)", 5).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn packet_loss_20_percent_on_a_veth_link() {
    packet_loss("packet loss 20 % (veth + nft)", 20).await;
}
