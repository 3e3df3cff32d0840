//! The containerized fleet (issue 9): the images of `deploy/build-images.sh` and
//! `deploy/compose.yaml` with five agents on a private Docker network, the way a fleet runs —
//! separate hosts with their own addresses that can be cut off, killed and restarted.
//!
//! The robots reach the server's router over mutual TLS only, each with its own certificate
//! (`fleetmap-server certs` makes them for this run, `--owner` the images' user, which needs
//! root), limited by the router's access control to their own keys.
//!
//! After the fleet is up (every robot present and aligned, the map non-empty, every container
//! healthy, the router on TLS with no access denied), three faults, each followed by the same
//! checks:
//! 1. `docker network disconnect` of one agent for 30 s, then reconnect;
//! 2. `docker kill` (SIGKILL) of the server, then `docker start`;
//! 3. `docker restart` of one agent.
//!
//! The checks: all five robots present; nothing acknowledged lost — for every robot the
//! server's durable watermark (`stored` in `GET /api/v1/robots/{id}`) is at least the largest
//! the agent was ever told (its `agent-status.json`, copied out of the container), which this
//! test remembers across the agent's restart; the map version advancing; the landmark RMSE
//! against the simulator's truth within the fleet test's bound ([`Accuracy::check`]).
//!
//! Needs a Docker engine and `docker-compose`: without them it prints `SKIPPED: ...` and
//! passes; with `FLEETMAP_REQUIRE_DOCKER=1` (set by `.ci/run` where `docker info` succeeds) it
//! fails instead. Bounded in time; the compose project, its volumes and the images are removed
//! whatever happens (a guard's `Drop`, which also prints the containers' last logs on failure).

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use fleetmap_agent::identity::robot_id_from_name;
use fleetmap_agent::status::{AgentStatus, SeqJson, read_status};
use fleetmap_server::http_client::HttpClient;
use fleetmap_tests::accuracy::{Accuracy, landmark_truth};

/// Robots in the fleet.
const ROBOTS: usize = 5;
/// Simulated seconds per second: the scenario must outlast the test.
const SPEED: &str = "2";
/// Simulated seconds each agent runs (450 s of wall time at [`SPEED`]).
const DURATION_S: &str = "900";
/// How long one agent stays cut off.
const PARTITION: Duration = Duration::from_secs(30);

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ is in the workspace").to_owned()
}

/// Runs a command, returning its output; panics with its stderr when it fails.
fn run(command: &mut Command) -> Output {
    let output = command.output().unwrap_or_else(|e| panic!("{command:?}: {e}"));
    assert!(
        output.status.success(),
        "{command:?} failed ({}):\n{}{}",
        output.status,
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    output
}

fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).trim().to_owned()
}

/// Why this machine cannot run the test, if it cannot.
fn missing_docker() -> Option<String> {
    let works = |program: &str, args: &[&str]| {
        Command::new(program).args(args).output().map(|o| o.status.success()).unwrap_or(false)
    };
    if !works("docker", &["info"]) {
        return Some("`docker info` fails (no Docker engine)".into());
    }
    if !works("docker-compose", &["version"]) {
        return Some("no docker-compose".into());
    }
    None
}

/// The compose project of one test run; `Drop` takes it down with its volumes and removes the
/// images (after printing the containers' last logs if the test is failing).
struct Fleet {
    project: String,
    tag: String,
    http: SocketAddr,
    /// The fleet's certificates (mounted read-only into every container).
    tls: tempfile::TempDir,
    runtime: tokio::runtime::Runtime,
}

impl Fleet {
    fn compose(&self) -> Command {
        let mut command = Command::new("docker-compose");
        command
            .current_dir(workspace_root())
            .args(["--project-name", &self.project, "--file", "deploy/compose.yaml"])
            .env("FLEETMAP_IMAGE_TAG", &self.tag)
            .env("FLEETMAP_HTTP_BIND", self.http.to_string())
            .env("FLEETMAP_TLS_HOST_DIR", self.tls.path())
            .env("FLEETMAP_ROBOTS", ROBOTS.to_string())
            .env("FLEETMAP_SPEED", SPEED)
            .env("FLEETMAP_DURATION_S", DURATION_S)
            // The live fleet test's filter, so its accuracy bound applies as it is.
            .env("FLEETMAP_FILTER", "ekf")
            .env("RUST_LOG", "info,zenoh=warn");
        command
    }

    /// Container ids of a service.
    fn containers(&self, service: &str) -> Vec<String> {
        stdout(&run(self.compose().args(["ps", "-q", service]))).lines().map(str::to_owned).collect()
    }

    /// The server's container.
    fn server(&self) -> String {
        self.containers("server").pop().expect("a server container")
    }

    /// Each agent's container by the robot id it derives from its name.
    fn agents(&self) -> BTreeMap<String, String> {
        self.containers("agent")
            .into_iter()
            .map(|id| {
                let name =
                    stdout(&run(Command::new("docker").args(["inspect", "--format", "{{.Name}}", &id])));
                let robot = robot_id_from_name(name.trim_start_matches('/'))
                    .unwrap_or_else(|| panic!("agent container {name} has no robot number"));
                (robot, id)
            })
            .collect()
    }

    /// `GET path` on a fresh connection (the server may have restarted since the last one).
    fn get(&self, path: &str) -> anyhow::Result<serde_json::Value> {
        self.runtime.block_on(async {
            let mut client =
                tokio::time::timeout(Duration::from_secs(2), HttpClient::connect(self.http)).await??;
            let response = tokio::time::timeout(Duration::from_secs(5), client.get(path, &[])).await??;
            anyhow::ensure!(response.status == 200, "GET {path}: {}", response.status);
            Ok(response.json()?)
        })
    }

    /// The status file of robot `robot` in its container (running or not).
    fn agent_status(&self, robot: &str, container: &str) -> anyhow::Result<AgentStatus> {
        let dir = tempfile::tempdir()?;
        let source = format!("{container}:/state/{robot}/{}", fleetmap_agent::status::STATUS_FILE);
        let output = Command::new("docker").args(["cp", &source]).arg(dir.path()).output()?;
        anyhow::ensure!(
            output.status.success(),
            "docker cp {source}: {}",
            String::from_utf8_lossy(&output.stderr)
        );
        Ok(read_status(dir.path())?)
    }

    /// Whether Docker's health check calls `container` healthy.
    fn healthy(&self, container: &str) -> bool {
        Command::new("docker")
            .args(["inspect", "--format", "{{.State.Health.Status}}", container])
            .output()
            .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "healthy")
    }
}

impl Drop for Fleet {
    fn drop(&mut self) {
        if std::thread::panicking()
            && let Ok(output) = self.compose().args(["logs", "--no-color", "--tail", "40"]).output()
        {
            eprintln!("== the fleet's last logs\n{}", String::from_utf8_lossy(&output.stdout));
        }
        let _ = self.compose().args(["down", "--volumes", "--remove-orphans", "--timeout", "2"]).output();
        for program in ["fleetmap-server", "fleetmap-agent"] {
            let _ =
                Command::new("docker").args(["rmi", "--force", &format!("{program}:{}", self.tag)]).output();
        }
    }
}

/// Polls `condition` every 500 ms until it returns `Ok`, or panics with its last error after
/// `timeout`.
fn wait_until<T>(what: &str, timeout: Duration, mut condition: impl FnMut() -> anyhow::Result<T>) -> T {
    let deadline = Instant::now() + timeout;
    loop {
        match condition() {
            Ok(value) => return value,
            Err(e) if Instant::now() > deadline => panic!("{what}: not within {timeout:?}: {e:#}"),
            Err(_) => std::thread::sleep(Duration::from_millis(500)),
        }
    }
}

/// What the test has seen of the fleet so far.
#[derive(Default)]
struct Seen {
    /// Per robot, the largest `(epoch, seq)` an agent was ever told the server stored.
    acked: BTreeMap<String, SeqJson>,
}

/// The checks after each fault (see the module docs).
fn check_fleet(
    fleet: &Fleet,
    phase: &str,
    seen: &mut Seen,
    truth: &std::collections::HashMap<String, [f64; 2]>,
) {
    let agents = fleet.agents();
    assert_eq!(agents.len(), ROBOTS, "{phase}: agent containers {agents:?}");
    // What the agents were told first, then what the server holds: its watermark only grows,
    // so it must be at least every answer given before.
    for (robot, container) in &agents {
        let status = wait_until(&format!("{phase}: {robot}'s status file"), Duration::from_secs(20), || {
            fleet.agent_status(robot, container)
        });
        assert_eq!(&status.robot_id, robot, "{phase}");
        if let Some(acked) = status.acked_max {
            let entry = seen.acked.entry(robot.clone()).or_insert(acked);
            *entry = (*entry).max(acked);
        }
    }
    for (robot, acked) in &seen.acked {
        let detail =
            wait_until(&format!("{phase}: robot {robot} on the server"), Duration::from_secs(30), || {
                fleet.get(&format!("/api/v1/robots/{robot}"))
            });
        let stored = detail["stored"]
            .as_object()
            .map(|s| SeqJson { epoch: s["epoch"].as_u64().unwrap(), seq: s["seq"].as_u64().unwrap() });
        assert!(
            stored >= Some(*acked),
            "{phase}: robot {robot} was acknowledged {acked:?} but the server holds {stored:?}: lost"
        );
    }
    assert_eq!(seen.acked.len(), ROBOTS, "{phase}: not every robot has been acknowledged: {:?}", seen.acked);

    // Every robot present and aligned, and the map version advancing.
    let first =
        wait_until(&format!("{phase}: the map"), Duration::from_secs(30), || fleet.get("/api/v1/map"));
    let version = first["version"].as_u64().unwrap();
    let map = wait_until(
        &format!("{phase}: the map version advancing past {version}"),
        Duration::from_secs(30),
        || {
            let map = fleet.get("/api/v1/map")?;
            anyhow::ensure!(map["version"].as_u64() > Some(version), "still version {}", map["version"]);
            Ok(map)
        },
    );
    let robots: Vec<(&str, bool)> = map["robots"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| (r["id"].as_str().unwrap(), r["aligned"].as_bool() == Some(true)))
        .collect();
    assert_eq!(robots.len(), ROBOTS, "{phase}: robots {robots:?}");
    assert!(robots.iter().all(|r| r.1), "{phase}: not all aligned: {robots:?}");
    let accuracy = Accuracy::of_map(&map, truth).unwrap();
    eprintln!("{phase}: map version {} {accuracy:?}, acknowledged {:?}", map["version"], seen.acked);
    accuracy.check().unwrap_or_else(|e| panic!("{phase}: {e}"));
}

/// The robot's messages as the server counts them, and the age of its last one.
fn robot_traffic(fleet: &Fleet, robot: &str) -> anyhow::Result<(u64, f64)> {
    let detail = fleet.get(&format!("/api/v1/robots/{robot}"))?;
    Ok((
        detail["messages"].as_u64().unwrap_or(0),
        detail["last_message_age_s"].as_f64().unwrap_or(f64::INFINITY),
    ))
}

#[test]
fn a_containerized_fleet_survives_a_partition_a_server_kill_and_an_agent_restart() {
    if let Some(why) = missing_docker() {
        assert!(
            std::env::var_os("FLEETMAP_REQUIRE_DOCKER").is_none(),
            "FLEETMAP_REQUIRE_DOCKER is set but {why}"
        );
        eprintln!("SKIPPED: containerized fleet test: {why}");
        return;
    }
    // The keys must belong to the images' user (they are mode 0600): `certs --owner` chowns.
    let uid = stdout(&run(Command::new("id").arg("-u")));
    if uid.trim() != "0" {
        let why = "not root: the robots' keys cannot be handed to the images' user (65532)";
        assert!(
            std::env::var_os("FLEETMAP_REQUIRE_DOCKER").is_none(),
            "FLEETMAP_REQUIRE_DOCKER is set but {why}"
        );
        eprintln!("SKIPPED: containerized fleet test: {why}");
        return;
    }
    let root = workspace_root();
    // The binaries of this test's own profile (this executable is `<target>/<profile>/deps/...`),
    // built if this run did not build them. The server's and the agent's integration tests need
    // their binaries, so a workspace test build (`cargo nextest run --workspace`) has built them
    // already, with the dependency features the tests unify (`build --bins -p ...` alone would
    // resolve others). The variables cargo sets for this test's own crate are removed: `ring`'s
    // build script reruns when `CARGO_MANIFEST_DIR` changes, and everything above it with it
    // (minutes, in CI).
    let profile_dir = std::env::current_exe().unwrap().parent().unwrap().parent().unwrap().to_owned();
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut build = Command::new(cargo);
    build.current_dir(&root).args(["build", "--workspace", "--tests"]);
    for (name, _) in std::env::vars_os() {
        let name = name.to_string_lossy();
        let crate_scoped =
            ["CARGO_PKG_", "CARGO_BIN_EXE_", "CARGO_MANIFEST_", "CARGO_CRATE_", "CARGO_PRIMARY_"]
                .iter()
                .any(|prefix| name.starts_with(prefix))
                || name == "CARGO_TARGET_TMPDIR";
        if crate_scoped {
            build.env_remove(name.as_ref());
        }
    }
    if profile_dir.file_name().is_some_and(|n| n == "release") {
        build.arg("--release");
    }
    run(&mut build);

    let tag = format!("ci-{}", std::process::id());
    let project = format!("fleetmapci{}", std::process::id());
    let http_port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let tls = tempfile::tempdir().unwrap();
    // The containers' user must reach the files inside.
    std::fs::set_permissions(tls.path(), std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    run(Command::new(profile_dir.join("fleetmap-server")).arg("certs").arg("--out").arg(tls.path()).args([
        "--robots",
        &ROBOTS.to_string(),
        "--owner",
        "65532:65532",
        "--server-name",
        "server",
    ]));
    let fleet = Fleet {
        project: project.clone(),
        tag: tag.clone(),
        http: SocketAddr::from(([127, 0, 0, 1], http_port)),
        tls,
        runtime: tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap(),
    };
    let images = run(Command::new(root.join("deploy/build-images.sh"))
        .arg(&profile_dir)
        .env("FLEETMAP_IMAGE_TAG", &tag)
        .current_dir(&root));
    eprintln!("{}", stdout(&images));
    let started = Instant::now();
    run(fleet.compose().args(["up", "--detach", "--scale", &format!("agent={ROBOTS}")]));

    let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").unwrap();
    scenario.robots.count = Some(ROBOTS);
    let truth = landmark_truth(&scenario).unwrap();
    let mut seen = Seen::default();

    // Up: every container healthy (the images' own health checks), every robot in the map.
    wait_until("every container healthy", Duration::from_secs(120), || {
        let mut containers = fleet.containers("agent");
        containers.push(fleet.server());
        let sick: Vec<_> = containers.iter().filter(|c| !fleet.healthy(c)).collect();
        anyhow::ensure!(sick.is_empty(), "not healthy yet: {sick:?}");
        Ok(())
    });
    let agents = fleet.agents();
    let expected: Vec<String> = (1..=ROBOTS).map(|n| format!("r{n}")).collect();
    assert_eq!(agents.keys().cloned().collect::<Vec<_>>(), expected, "robot ids from the replicas' names");
    check_fleet(&fleet, "up", &mut seen, &truth);
    let logs = run(Command::new("docker").args(["logs", &fleet.server()]));
    let logs = format!("{}{}", stdout(&logs), String::from_utf8_lossy(&logs.stderr));
    assert!(logs.contains("zenoh over mutual TLS"), "the server's router is not on TLS:\n{logs}");
    let stats = fleet.get("/api/v1/stats").unwrap();
    assert_eq!(stats["ingest"]["access_denied"], 0, "robots denied on their own keys: {stats}");
    eprintln!("fleet up and checked after {:?}", started.elapsed());

    // 1. One agent cut off for 30 s: the server keeps serving, the robot goes silent, and
    //    after the reconnection it resumes (its outbox and the ack tell it what to resend).
    let network = format!("{project}_fleet");
    let cut = agents["r3"].clone();
    run(Command::new("docker").args(["network", "disconnect", &network, &cut]));
    std::thread::sleep(PARTITION);
    let (messages_during, age_during) = robot_traffic(&fleet, "r3").unwrap();
    assert!(age_during > 20.0, "r3 was not cut off: its last message is {age_during} s old");
    run(Command::new("docker").args(["network", "connect", &network, &cut]));
    wait_until("r3 sending again after the partition", Duration::from_secs(60), || {
        let (messages, age) = robot_traffic(&fleet, "r3")?;
        anyhow::ensure!(messages > messages_during && age < 5.0, "{messages} messages, last {age} s ago");
        Ok(())
    });
    check_fleet(&fleet, "after the partition", &mut seen, &truth);

    // 2. The server killed (SIGKILL, mid-ingest) and started again: it rebuilds its map from
    //    its store, and holds at least everything it acknowledged.
    let server = fleet.server();
    run(Command::new("docker").args(["kill", &server]));
    run(Command::new("docker").args(["start", &server]));
    wait_until("the server answering after its restart", Duration::from_secs(60), || {
        fleet.get("/api/v1/health")
    });
    check_fleet(&fleet, "after the server kill", &mut seen, &truth);

    // 3. One agent restarted (SIGTERM, then a new process in the same container): it continues
    //    its epoch from its state directory and resumes.
    let epoch_before = fleet.get("/api/v1/robots/r2").unwrap()["epoch"].as_u64();
    let (messages_before, _) = robot_traffic(&fleet, "r2").unwrap();
    run(Command::new("docker").args(["restart", "--time", "5", &agents["r2"]]));
    wait_until("r2 sending again after its restart", Duration::from_secs(60), || {
        let (messages, age) = robot_traffic(&fleet, "r2")?;
        anyhow::ensure!(messages > messages_before && age < 5.0, "{messages} messages, last {age} s ago");
        Ok(())
    });
    let epoch_after = fleet.get("/api/v1/robots/r2").unwrap()["epoch"].as_u64();
    assert_eq!(epoch_after, epoch_before, "r2 continues its epoch from its state directory");
    check_fleet(&fleet, "after the agent restart", &mut seen, &truth);
    eprintln!("containerized fleet test done in {:?}", started.elapsed());
}
