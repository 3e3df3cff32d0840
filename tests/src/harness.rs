//! The fault-injection harness: a server (in this process, or a child process that can be
//! killed and stopped), simulated agents in this process whose send path goes through a
//! seeded [`SendFaults`], the fault-free reference map, and the checks of issue 8's claims.
//!
//! # The reference ("a fault-free run of the same seed")
//! [`reference_map`] runs the same robots through the same agent code (`shell::drive`, EKF,
//! the scenario's seed) with a [`SendFaults`] that records every message and forwards none, and
//! hands the recorded messages, in order, once each, to a fresh [`ServerCore`]: the map a
//! perfect network would give. The agents' estimates do not depend on the network (acks only
//! change *which* landmarks a message carries, never their values), and fusion is exact and
//! order-independent, so a run with faults must end with **the same landmarks at the same
//! bits**; we state ε = [`EPSILON`] (1e-9 m on positions, 1e-9 m² on covariances) and expect 0.
//!
//! # The claims, as measured
//! - *Acknowledged-lost* ([`check_acknowledged`]): for each robot, every message that went on
//!   the wire (recorded by its [`SendFaults`]) with `(epoch, seq)` at or below the watermark the
//!   server acknowledged gives, per landmark, the newest entry the server has acknowledged; the
//!   **store file** (read with [`Store::load`] after the server stopped or was killed) must hold
//!   that entry or a newer one for every such landmark. A count of violations, asserted 0.
//!   It is checked on the store right after a `kill -9` of the server (against the watermark
//!   read just before the kill, before any agent could resend), and at the end of every
//!   scenario (against the final watermark, once every message put on the wire after the
//!   faults healed is acknowledged).
//! - *Applied twice*: the server counts, per robot, messages whose `(epoch, seq)` it had already
//!   received (`duplicates`, a window of its last 1,024 seqs) and those of them that changed
//!   anything (`duplicates_applied`, asserted 0); and the final map equals the reference,
//!   which double counting would break.
//! - *Convergence*: the served `GET /api/v1/map` equals the reference within ε, polled until a
//!   generous timeout; the time it took is reported, not asserted.
//!
//! Everything asserted is an invariant (counts, equality), never a duration, so load on the
//! machine can make a scenario slower but not fail it.

use std::collections::{BTreeMap, BTreeSet};
use std::io::BufRead;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use fleetmap_agent::FilterKind;
use fleetmap_agent::faults::{FaultConfig, FaultStats, SendFaults, SharedFaults};
use fleetmap_agent::shell::{self, DriveOptions, DriveReport, Link, RobotAgent};
use fleetmap_proto::{self as proto, StoredSeq};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::durable::StoredState;
use fleetmap_server::http_client::HttpClient;
use fleetmap_server::store::Store;
use fleetmap_server::{Server, ServerConfig};
use fleetmap_sim::Scenario;
use tokio::task::JoinHandle;

/// Largest map difference accepted as "equal" (positions \[m\], covariances \[m²\]).
pub const EPSILON: f64 = 1e-9;

/// The agents' filter in every scenario (the reference filter of the project).
pub const FILTER: FilterKind = FilterKind::Ekf;

/// The epoch of the in-process agents.
pub const EPOCH: u64 = 1;

/// How long a scenario may take to converge after its faults healed (generous: a shared
/// 2-core machine under load is slow, never wrong).
pub const CONVERGE_TIMEOUT: Duration = Duration::from_secs(180);

/// The fleet: `fleet_4_200` regenerated for `robots` robots, running `duration_s`.
pub fn scenario(robots: usize, duration_s: f64) -> Scenario {
    let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").expect("shipped scenario");
    scenario.robots.count = Some(robots);
    scenario.duration_s = duration_s;
    scenario.validate().expect("valid scenario");
    scenario
}

/// `r1` … `r<n>`.
pub fn robot_ids(n: usize) -> Vec<String> {
    (1..=n).map(|i| format!("r{i}")).collect()
}

/// A free TCP port on loopback (bind port 0, read it, release it).
pub fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().expect("local address").port()
}

/// A served or reference map's landmarks: id → `[x, y, cov_xx, cov_xy, cov_yy]`.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkMap(pub BTreeMap<String, [f64; 5]>);

/// How two landmark maps differ.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MapDiff {
    /// Landmarks of the reference missing here.
    pub missing: usize,
    /// Landmarks here that the reference lacks.
    pub extra: usize,
    /// Largest distance between the positions of a landmark in both \[m\].
    pub max_position_m: f64,
    /// Largest difference of a covariance element \[m²\].
    pub max_cov_m2: f64,
}

impl MapDiff {
    /// Same landmarks, positions and covariances within [`EPSILON`].
    pub fn within_epsilon(&self) -> bool {
        self.missing == 0 && self.extra == 0 && self.max_position_m <= EPSILON && self.max_cov_m2 <= EPSILON
    }
}

impl LandmarkMap {
    /// The `"landmarks"` of a `GET /api/v1/map` body.
    pub fn from_map_json(map: &serde_json::Value) -> Self {
        let mut landmarks = BTreeMap::new();
        for l in map["landmarks"].as_array().map(Vec::as_slice).unwrap_or_default() {
            let number = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
            let cov = l["cov"].as_array().map(Vec::as_slice).unwrap_or_default();
            let cov = |i: usize| cov.get(i).map_or(f64::NAN, number);
            let id = l["id"].as_str().unwrap_or_default().to_owned();
            landmarks.insert(id, [number(&l["x"]), number(&l["y"]), cov(0), cov(1), cov(2)]);
        }
        Self(landmarks)
    }

    /// Landmarks in the map.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether the map has no landmark.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// How this map differs from `reference`.
    pub fn diff(&self, reference: &Self) -> MapDiff {
        let mut diff = MapDiff::default();
        for (id, want) in &reference.0 {
            let Some(have) = self.0.get(id) else {
                diff.missing += 1;
                continue;
            };
            let position = (have[0] - want[0]).hypot(have[1] - want[1]);
            diff.max_position_m =
                diff.max_position_m.max(if position.is_nan() { f64::INFINITY } else { position });
            for i in 2..5 {
                let d = (have[i] - want[i]).abs();
                diff.max_cov_m2 = diff.max_cov_m2.max(if d.is_nan() { f64::INFINITY } else { d });
            }
        }
        diff.extra = self.0.keys().filter(|id| !reference.0.contains_key(*id)).count();
        diff
    }
}

/// The fault-free reference map of `robots` robots of `scenario` (see the [module docs](self)).
pub async fn reference_map(scenario: &Scenario, robots: usize) -> LandmarkMap {
    let mut core = ServerCore::new(CoreConfig::default());
    for id in robot_ids(robots) {
        let mut agent = RobotAgent::new(scenario, scenario.seed, &id, FILTER, EPOCH).expect("agent");
        let faults = SendFaults::shared(FaultConfig { record: true, ..FaultConfig::none(0) });
        // A link that never connects, with room for every message: the recorder keeps them.
        let never = std::future::pending::<anyhow::Result<zenoh::Session>>();
        let link = Link::spawn(never, proto::keys::DEFAULT_FLEET, &id, 1 << 20).with_faults(faults.clone());
        let options = DriveOptions { speed: 0.0, final_flush: true, progress_every_s: 0.0 };
        shell::drive(&mut agent, &link, &options).await.expect("reference drive");
        let _ = link.finish(Duration::ZERO).await;
        let messages = faults.lock().unwrap().take_forwarded();
        for bytes in messages {
            core.handle_message(0.0, &id, &bytes).expect("the agent's messages are valid");
        }
    }
    let version = core.build_version(0.0);
    LandmarkMap::from_map_json(&serde_json::from_slice(&version.json).expect("map JSON"))
}

/// A `GET` of `path`; `None` if the server does not answer (stopped, restarting).
pub async fn get_json(addr: SocketAddr, path: &str) -> Option<(u16, serde_json::Value)> {
    let request = async {
        let mut http = HttpClient::connect(addr).await.ok()?;
        let response = http.get(path, &[]).await.ok()?;
        Some((response.status, response.json().ok()?))
    };
    tokio::time::timeout(Duration::from_secs(5), request).await.ok().flatten()
}

/// The served map's landmarks.
pub async fn served_map(addr: SocketAddr) -> Option<LandmarkMap> {
    let (status, map) = get_json(addr, "/api/v1/map").await?;
    (status == 200).then(|| LandmarkMap::from_map_json(&map))
}

/// A robot's counters from `GET /api/v1/robots/{id}`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RobotCounters {
    /// Valid messages received.
    pub messages: u64,
    /// Of those, messages that changed nothing.
    pub stale: u64,
    /// Messages whose `(epoch, seq)` had been received already.
    pub duplicates: u64,
    /// Of those, messages that changed something.
    pub duplicates_applied: u64,
    /// The robot's epoch on the server.
    pub epoch: u64,
    /// Newest seq of that epoch.
    pub last_seq: u64,
}

impl RobotCounters {
    /// Messages that changed something.
    pub fn applied(&self) -> u64 {
        self.messages - self.stale
    }

    /// Sums counters of several robots or server runs (epoch and seq: the largest).
    pub fn combine(self, other: Self) -> Self {
        Self {
            messages: self.messages + other.messages,
            stale: self.stale + other.stale,
            duplicates: self.duplicates + other.duplicates,
            duplicates_applied: self.duplicates_applied + other.duplicates_applied,
            epoch: self.epoch.max(other.epoch),
            last_seq: self.last_seq.max(other.last_seq),
        }
    }
}

/// A robot's counters, `None` if the server does not know it (or does not answer).
pub async fn robot_counters(addr: SocketAddr, robot: &str) -> Option<RobotCounters> {
    let (status, r) = get_json(addr, &format!("/api/v1/robots/{robot}")).await?;
    let n = |k: &str| r[k].as_u64().unwrap_or(0);
    (status == 200).then(|| RobotCounters {
        messages: n("messages"),
        stale: n("stale"),
        duplicates: n("duplicates"),
        duplicates_applied: n("duplicates_applied"),
        epoch: n("epoch"),
        last_seq: n("last_seq"),
    })
}

/// The counters of robots `ids`, summed.
pub async fn fleet_counters(addr: SocketAddr, ids: &[String]) -> RobotCounters {
    let mut total = RobotCounters::default();
    for id in ids {
        total = total.combine(robot_counters(addr, id).await.unwrap_or_default());
    }
    total
}

/// Asks the server's ack queryable over zenoh, as the agents do (works for a child process).
pub struct AckClient {
    session: zenoh::Session,
}

impl AckClient {
    /// A client session to `endpoint` (it reconnects by itself after a server restart).
    pub async fn connect(endpoint: &str) -> Self {
        let config = shell::client_config(&[endpoint.to_owned()]).expect("client config");
        Self { session: shell::open_client(config).await.expect("zenoh client") }
    }

    /// `Some(watermark)` if the server answered (`watermark` `None`: nothing stored yet).
    pub async fn query(&self, robot: &str) -> Option<Option<StoredSeq>> {
        let key = proto::keys::robot_ack_key(proto::keys::DEFAULT_FLEET, robot);
        let replies = self.session.get(&key).timeout(Duration::from_secs(2)).await.ok()?;
        let reply = replies.recv_async().await.ok()?;
        let sample = reply.into_result().ok()?;
        shell::parse_ack(&sample.payload().to_bytes(), robot).ok()
    }

    /// Asks until the server answers (it may be restarting); panics after `timeout`.
    pub async fn answer(&self, robot: &str, timeout: Duration) -> Option<StoredSeq> {
        let started = Instant::now();
        loop {
            if let Some(answer) = self.query(robot).await {
                return answer;
            }
            assert!(started.elapsed() < timeout, "{robot}: no ack answer in {timeout:?}");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Waits until something of `robot` is acknowledged; returns the watermark.
    pub async fn first(&self, robot: &str, timeout: Duration) -> StoredSeq {
        let started = Instant::now();
        loop {
            if let Some(Some(stored)) = self.query(robot).await {
                return stored;
            }
            assert!(started.elapsed() < timeout, "{robot}: nothing acknowledged in {timeout:?}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Waits until `robot`'s watermark is at least `want`; returns how long that took.
    pub async fn wait_for(&self, robot: &str, want: StoredSeq, timeout: Duration) -> Duration {
        let started = Instant::now();
        loop {
            let stored = self.query(robot).await.flatten();
            if stored >= Some(want) {
                return started.elapsed();
            }
            assert!(started.elapsed() < timeout, "{robot}: acknowledged {stored:?}, never {want:?}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Closes the session.
    pub async fn close(self) {
        let _ = self.session.close().await;
    }
}

/// A server in a child process (`fleetmap-fault-node server`): it can be killed
/// with SIGKILL, stopped and continued, and restarted on the same store and port.
#[derive(Debug)]
pub struct ServerChild {
    binary: PathBuf,
    child: Option<std::process::Child>,
    http: SocketAddr,
    zenoh_port: u16,
    store: PathBuf,
}

impl ServerChild {
    /// Starts `binary` (`fleetmap-fault-node`; integration tests have its path as
    /// `env!("CARGO_BIN_EXE_fleetmap-fault-node")`) as a server on `tcp/127.0.0.1:<zenoh_port>`
    /// with its store at `store`; returns once it serves HTTP.
    pub async fn start(binary: &Path, zenoh_port: u16, store: &Path) -> Self {
        let (binary, store) = (binary.to_owned(), store.to_owned());
        let (child, http) = tokio::task::spawn_blocking({
            let (binary, store) = (binary.clone(), store.clone());
            move || {
                let mut child = std::process::Command::new(&binary)
                    .args(["server", "--zenoh", format!("tcp/127.0.0.1:{zenoh_port}").as_str(), "--store"])
                    .arg(&store)
                    .stdout(std::process::Stdio::piped())
                    .spawn()
                    .expect("spawning the server");
                let stdout = child.stdout.take().expect("piped stdout");
                let mut line = String::new();
                std::io::BufReader::new(stdout).read_line(&mut line).expect("the server's first line");
                let http: SocketAddr = line
                    .trim()
                    .strip_prefix("http ")
                    .and_then(|a| a.parse().ok())
                    .unwrap_or_else(|| panic!("server said {line:?}"));
                (child, http)
            }
        })
        .await
        .expect("spawn task");
        Self { binary, child: Some(child), http, zenoh_port, store }
    }

    /// Its HTTP address.
    pub fn http_addr(&self) -> SocketAddr {
        self.http
    }

    /// The zenoh endpoint agents connect to.
    pub fn endpoint(&self) -> String {
        format!("tcp/127.0.0.1:{}", self.zenoh_port)
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, std::process::Child::id)
    }

    /// `kill -9`, and waits for the process to be gone.
    pub fn kill9(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }

    /// Sends `signal` (`STOP`, `CONT`) with `kill(1)`.
    pub fn signal(&self, signal: &str) {
        let status = std::process::Command::new("kill")
            .args([format!("-{signal}"), self.pid().to_string()])
            .status()
            .expect("kill(1)");
        assert!(status.success(), "kill -{signal} failed");
    }

    /// A new server process on the same store and zenoh port (after [`Self::kill9`]).
    pub async fn restart(&mut self) {
        self.kill9();
        *self = Self::start(&self.binary.clone(), self.zenoh_port, &self.store.clone()).await;
    }
}

impl Drop for ServerChild {
    fn drop(&mut self) {
        if let Some(child) = &self.child {
            // A stopped process must be continued to die of SIGKILL promptly everywhere.
            let _ = std::process::Command::new("kill")
                .args(["-CONT".to_owned(), child.id().to_string()])
                .status();
        }
        self.kill9();
    }
}

/// The server of a scenario: in this process, or a child.
// One per test: the in-process variant's size does not matter.
#[allow(clippy::large_enum_variant)]
pub enum TestServer {
    /// `Server::start` in this process (`None` once stopped).
    InProcess(Option<Server>, String),
    /// A child process.
    Child(ServerChild),
}

impl TestServer {
    /// An in-process server with a store at `store`, its router on `endpoint`.
    pub async fn in_process(endpoint: &str, store: &Path) -> Self {
        let config = ServerConfig {
            zenoh: vec![endpoint.to_owned()],
            http: "127.0.0.1:0".into(),
            store: Some(store.to_owned()),
            ..ServerConfig::default()
        };
        Self::InProcess(Some(Server::start(&config).await.expect("server start")), endpoint.to_owned())
    }

    /// Its HTTP address.
    pub fn http_addr(&self) -> SocketAddr {
        match self {
            Self::InProcess(server, _) => server.as_ref().expect("running").http_addr(),
            Self::Child(child) => child.http_addr(),
        }
    }

    /// Its zenoh endpoint.
    pub fn endpoint(&self) -> String {
        match self {
            Self::InProcess(_, endpoint) => endpoint.clone(),
            Self::Child(child) => child.endpoint(),
        }
    }

    /// Stops it (a clean shutdown in process, SIGKILL for a child), so its store can be read.
    pub async fn stop(&mut self) {
        match self {
            Self::InProcess(server, _) => {
                if let Some(server) = server.take() {
                    server.shutdown().await.expect("shutdown");
                }
            }
            Self::Child(child) => child.kill9(),
        }
    }
}

/// Everything a stopped server's store holds.
pub fn load_store(path: &Path) -> StoredState {
    Store::open(path, proto::keys::DEFAULT_FLEET).and_then(|s| s.load()).expect("reading the store")
}

/// What [`check_acknowledged`] found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AckCheck {
    /// Distinct messages on the wire at or below the watermark.
    pub acknowledged: usize,
    /// Landmarks whose newest acknowledged entry was checked.
    pub checked: usize,
    /// Of those, landmarks whose stored entry is missing or older.
    pub lost: usize,
}

/// Checks that `stored` holds, for every landmark of robot `robot`'s messages in `wire` at or
/// below `acked`, that landmark's newest acknowledged entry or a newer one (see the [module
/// docs](self)). Messages of an epoch older than the stored one were superseded by a restart
/// without state and are not checked (there are none in this suite).
pub fn check_acknowledged(
    wire: &[Vec<u8>],
    robot: &str,
    acked: Option<StoredSeq>,
    stored: &StoredState,
) -> AckCheck {
    let Some(acked) = acked else { return AckCheck::default() };
    let snapshot = stored.robots.iter().find(|r| r.robot.robot_id == robot);
    let stored_epoch = snapshot.map_or(0, |r| r.robot.epoch);
    let entries: BTreeMap<(proto::IdScope, u32), (u64, u64)> = snapshot
        .map(|r| r.landmarks.iter().map(|l| ((l.scope, l.landmark), l.stamp)).collect())
        .unwrap_or_default();
    let mut seqs = BTreeSet::new();
    let mut newest: BTreeMap<(proto::IdScope, u32), (u64, u64)> = BTreeMap::new();
    for bytes in wire {
        let envelope = proto::decode(bytes).expect("the agent's own message");
        let stamp = (envelope.epoch, envelope.seq);
        if stamp > (acked.epoch, acked.seq) || envelope.epoch < stored_epoch {
            continue;
        }
        seqs.insert(stamp);
        for entry in envelope.body.as_landmark_info().map_or(&[][..], |i| &i.entries[..]) {
            let slot = newest.entry((entry.scope, entry.landmark)).or_insert(stamp);
            *slot = (*slot).max(stamp);
        }
    }
    let lost = newest.iter().filter(|&(key, stamp)| entries.get(key).is_none_or(|s| s < stamp)).count();
    AckCheck { acknowledged: seqs.len(), checked: newest.len(), lost }
}

/// The newest `(epoch, seq)` among encoded messages.
pub fn newest_stamp(wire: &[Vec<u8>]) -> Option<StoredSeq> {
    wire.iter().filter_map(|b| proto::decode(b).ok()).map(|e| StoredSeq { epoch: e.epoch, seq: e.seq }).max()
}

/// One simulated robot in this process: its drive, then its heartbeat, with a [`SendFaults`]
/// (recording) on its link.
pub struct SimAgent {
    /// Robot id.
    pub id: String,
    faults: SharedFaults,
    drive: Option<JoinHandle<(RobotAgent, Link, DriveReport)>>,
    heartbeat: Option<JoinHandle<()>>,
    /// What went on the wire so far (taken from the recorder).
    wire: Vec<Vec<u8>>,
    /// The drive's report, once it finished.
    pub report: Option<DriveReport>,
}

impl SimAgent {
    /// Starts robot `id` of `scenario` driving at `speed`, its link to `endpoint` through
    /// faults `faults` (always recording).
    pub fn spawn(scenario: &Scenario, id: &str, endpoint: &str, speed: f64, faults: FaultConfig) -> Self {
        let mut agent = RobotAgent::new(scenario, scenario.seed, id, FILTER, EPOCH).expect("agent");
        let faults = SendFaults::shared(FaultConfig { record: true, ..faults });
        let config = shell::client_config(&[endpoint.to_owned()]).expect("client config");
        let link =
            Link::spawn(shell::open_client(config), proto::keys::DEFAULT_FLEET, id, Link::DEFAULT_CAPACITY)
                .with_faults(faults.clone());
        let options = DriveOptions { speed, final_flush: true, progress_every_s: 0.0 };
        let drive = tokio::spawn(async move {
            let report = shell::drive(&mut agent, &link, &options).await.expect("drive");
            (agent, link, report)
        });
        Self {
            id: id.to_owned(),
            faults,
            drive: Some(drive),
            heartbeat: None,
            wire: Vec::new(),
            report: None,
        }
    }

    /// Waits for the drive to end, then keeps re-sending the final map (the agent's heartbeat)
    /// until [`Self::stop`]; returns the drive's report (again, if it had finished before).
    pub async fn finish_drive(&mut self) -> DriveReport {
        let Some(drive) = self.drive.take() else {
            return self.report.clone().expect("the drive ran");
        };
        let (mut agent, link, report) = drive.await.expect("drive task");
        self.heartbeat = Some(tokio::spawn(async move {
            let _ = shell::heartbeat(&mut agent, &link).await;
        }));
        self.report = Some(report.clone());
        report
    }

    /// Whether the drive has ended.
    pub fn drive_finished(&self) -> bool {
        self.drive.as_ref().is_none_or(JoinHandle::is_finished)
    }

    /// No more faults from now on (held copies go out with the next message).
    pub fn heal(&self) {
        self.faults.lock().unwrap().reconfigure(0.0, 0.0, 0);
    }

    /// The fault counters.
    pub fn stats(&self) -> FaultStats {
        self.faults.lock().unwrap().stats()
    }

    /// Every message that went on the wire so far.
    pub fn wire(&mut self) -> &[Vec<u8>] {
        let new = self.faults.lock().unwrap().take_forwarded();
        self.wire.extend(new);
        &self.wire
    }

    /// The newest `(epoch, seq)` put on the wire so far.
    pub fn newest_on_wire(&mut self) -> Option<StoredSeq> {
        newest_stamp(self.wire())
    }

    /// Stops the heartbeat (the link closes after publishing what it has queued).
    pub fn stop(&mut self) {
        if let Some(heartbeat) = self.heartbeat.take() {
            heartbeat.abort();
        }
    }
}

impl Drop for SimAgent {
    fn drop(&mut self) {
        self.stop();
        if let Some(drive) = self.drive.take() {
            drive.abort();
        }
    }
}

/// One row of the scenario table of `docs/RELIABILITY.md`.
#[derive(Debug, Clone, Default)]
pub struct Row {
    /// Scenario name.
    pub scenario: String,
    /// Messages the agents produced.
    pub sent: u64,
    /// Copies put on the wire (after send-path drops and duplicates).
    pub on_wire: u64,
    /// Distinct messages at or below the final acknowledged watermarks.
    pub acknowledged: u64,
    /// Messages the server applied (changed something), over all its runs.
    pub applied: u64,
    /// Acknowledged entries missing from the store (checks at every kill and at the end).
    pub ack_lost: usize,
    /// Landmark entries those checks covered.
    pub ack_checked: usize,
    /// Messages the server received again.
    pub duplicates: u64,
    /// Of those, applied.
    pub duplicates_applied: u64,
    /// Seconds from the heal until every robot had a message sent after it acknowledged
    /// (the scenario's heal; for faults that last the whole drive, the drive's end).
    pub recovery_s: Option<f64>,
    /// Seconds from the end of the drives until the map equalled the reference.
    pub converged_s: f64,
    /// The final map against the reference.
    pub diff: MapDiff,
    /// Landmarks in the reference.
    pub landmarks: usize,
}

impl Row {
    /// Prints the row as a Markdown table line (prefixed `FAULT-ROW`, for grepping).
    pub fn print(&self) {
        println!(
            "FAULT-ROW | {} | {} | {} | {} | {} | {} of {} | {} | {} | {:.1} s | {:.1} s | {}/{} equal, max Δ {:.1e} m |",
            self.scenario,
            self.sent,
            self.on_wire,
            self.acknowledged,
            self.applied,
            self.ack_lost,
            self.ack_checked,
            self.duplicates,
            self.duplicates_applied,
            self.recovery_s.unwrap_or(f64::NAN),
            self.converged_s,
            self.landmarks - self.diff.missing,
            self.landmarks,
            self.diff.max_position_m,
        );
    }
}

/// Time until every agent of `agents` has a message acknowledged that it put on the wire
/// after this call (the heal: its link works again, end to end and durably).
pub async fn recovery(acks: &AckClient, agents: &mut [SimAgent]) -> Duration {
    let started = Instant::now();
    let wants: Vec<(String, StoredSeq)> = agents
        .iter_mut()
        .map(|a| {
            let newest = a.newest_on_wire().unwrap_or(StoredSeq { epoch: EPOCH, seq: 0 });
            (a.id.clone(), StoredSeq { seq: newest.seq + 1, ..newest })
        })
        .collect();
    for (id, want) in wants {
        acks.wait_for(&id, want, CONVERGE_TIMEOUT).await;
    }
    started.elapsed()
}

/// Polls the served map until it equals `reference` within ε; returns how long it took.
/// Panics with the last difference after [`CONVERGE_TIMEOUT`].
pub async fn wait_converged(addr: SocketAddr, reference: &LandmarkMap) -> (Duration, MapDiff) {
    let started = Instant::now();
    let mut last = None;
    loop {
        if let Some(map) = served_map(addr).await {
            let diff = map.diff(reference);
            if diff.within_epsilon() {
                return (started.elapsed(), diff);
            }
            last = Some(diff);
        }
        assert!(started.elapsed() < CONVERGE_TIMEOUT, "no convergence: last difference {last:?}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The end of every scenario, after the faults healed: drives end, heartbeats run until the
/// map equals the reference, every message on the wire is acknowledged, the server stops and
/// its store is checked. Fills `row` (adding to what the scenario measured) and asserts the
/// claims; `earlier` are counters of earlier server runs, added to the final one's, and the
/// server's counters of `extra_robots` (robots run elsewhere, e.g. a child process) are
/// counted too. Returns each robot's final counters (agents', then the extra robots').
pub async fn finish(
    row: &mut Row,
    server: &mut TestServer,
    store: &Path,
    agents: &mut [SimAgent],
    reference: &LandmarkMap,
    earlier: RobotCounters,
    extra_robots: &[&str],
) -> BTreeMap<String, RobotCounters> {
    for agent in agents.iter_mut() {
        agent.finish_drive().await;
        agent.heal();
    }
    let drives_done = Instant::now();
    let acks = AckClient::connect(&server.endpoint()).await;
    if row.recovery_s.is_none() {
        row.recovery_s = Some(recovery(&acks, agents).await.as_secs_f64());
    }
    let (_, diff) = wait_converged(server.http_addr(), reference).await;
    row.converged_s = drives_done.elapsed().as_secs_f64();
    row.diff = diff;
    row.landmarks = reference.len();

    // Everything put on the wire so far (no faults since the heal) gets acknowledged.
    for agent in agents.iter_mut() {
        let newest = agent.newest_on_wire().expect("the robot sent messages");
        acks.wait_for(&agent.id, newest, CONVERGE_TIMEOUT).await;
    }
    for agent in agents.iter_mut() {
        agent.stop();
    }
    // Let the links publish what they had queued; then the final watermarks.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut watermarks = Vec::new();
    for agent in agents.iter() {
        watermarks.push(acks.query(&agent.id).await.flatten());
    }
    acks.close().await;
    let mut finals = BTreeMap::new();
    let ids = agents.iter().map(|a| a.id.clone()).chain(extra_robots.iter().map(|&r| r.to_owned()));
    for id in ids {
        let counters = robot_counters(server.http_addr(), &id).await.unwrap_or_default();
        finals.insert(id, counters);
    }
    let counters = finals.values().fold(earlier, |total, &c| total.combine(c));
    server.stop().await;

    let stored = load_store(store);
    for (agent, watermark) in agents.iter_mut().zip(watermarks) {
        let id = agent.id.clone();
        let check = check_acknowledged(agent.wire(), &id, watermark, &stored);
        row.acknowledged += check.acknowledged as u64;
        row.ack_checked += check.checked;
        row.ack_lost += check.lost;
        let stats = agent.stats();
        row.sent += stats.offered;
        row.on_wire += stats.forwarded;
    }
    row.applied = counters.applied();
    row.duplicates = counters.duplicates;
    row.duplicates_applied = counters.duplicates_applied;
    row.print();
    assert_eq!(row.ack_lost, 0, "acknowledged information lost: {row:?}");
    assert_eq!(row.duplicates_applied, 0, "a duplicate was applied: {row:?}");
    assert!(row.diff.within_epsilon(), "{row:?}");
    assert!(row.ack_checked > 0 && row.acknowledged > 0, "nothing was checked: {row:?}");
    finals
}
