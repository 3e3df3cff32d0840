//! Live tests: a real server (zenoh router + HTTP) and agents as separate zenoh client
//! sessions over loopback TCP, HTTP over real sockets.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use fleetmap_agent::FilterKind;
use fleetmap_agent::shell::{self, DriveOptions, DriveReport, Link, RobotAgent};
use fleetmap_proto as proto;
use fleetmap_server::http_client::HttpClient;
use fleetmap_server::{Server, ServerConfig};
use fleetmap_sim::Scenario;
use fleetmap_tests::accuracy::{Accuracy, landmark_truth};

/// A free TCP port on loopback: bind port 0, read the port, release it.
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().unwrap().port()
}

/// `fleet_4_200` regenerated for `robots` robots, running `duration_s`.
fn scenario(robots: usize, duration_s: f64) -> Scenario {
    let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").unwrap();
    scenario.robots.count = Some(robots);
    scenario.duration_s = duration_s;
    scenario.validate().unwrap();
    scenario
}

fn server_config(zenoh_port: u16) -> ServerConfig {
    ServerConfig {
        zenoh: vec![format!("tcp/127.0.0.1:{zenoh_port}")],
        http: "127.0.0.1:0".into(),
        ..ServerConfig::default()
    }
}

/// An agent for robot `robot_id` with its link to `tcp/127.0.0.1:<zenoh_port>`.
fn agent(scenario: &Scenario, robot_id: &str, zenoh_port: u16) -> (RobotAgent, Link) {
    let agent = RobotAgent::new(scenario, scenario.seed, robot_id, FilterKind::Ekf, 1).unwrap();
    let config = shell::client_config(&[format!("tcp/127.0.0.1:{zenoh_port}")]).unwrap();
    let link =
        Link::spawn(shell::open_client(config), proto::keys::DEFAULT_FLEET, robot_id, Link::DEFAULT_CAPACITY);
    (agent, link)
}

async fn get_json(http: &mut HttpClient, path: &str) -> (u16, serde_json::Value) {
    let response = http.get(path, &[]).await.unwrap();
    (response.status, response.json().unwrap())
}

/// Waits until `GET /api/v1/robots/{id}` shows each robot's last sequence number.
async fn wait_for_last_messages(addr: SocketAddr, reports: &[DriveReport], timeout: Duration) {
    let mut http = HttpClient::connect(addr).await.unwrap();
    let deadline = Instant::now() + timeout;
    for report in reports {
        let want = report.last_seq.expect("the robot sent messages");
        loop {
            let (status, body) = get_json(&mut http, &format!("/api/v1/robots/{}", report.robot_id)).await;
            if status == 200 && body["last_seq"].as_u64() >= Some(want) && body["messages"].as_u64() > Some(0)
            {
                break;
            }
            assert!(
                Instant::now() < deadline,
                "robot {} never showed seq {want}: {status} {body}",
                report.robot_id
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_agents_build_one_map_over_zenoh_and_http() {
    let zenoh_port = free_port();
    let server = Server::start(&server_config(zenoh_port)).await.unwrap();
    let addr = server.http_addr();
    let scenario = scenario(3, 60.0);
    let truth = landmark_truth(&scenario).unwrap();

    // 60 simulated seconds at 30× (≈ 2 s wall), the three robots concurrently.
    let options = DriveOptions { speed: 30.0, ..DriveOptions::default() };
    let tasks: Vec<_> = ["r1", "r2", "r3"]
        .into_iter()
        .map(|id| {
            let (mut agent, link) = agent(&scenario, id, zenoh_port);
            let options = options.clone();
            tokio::spawn(async move {
                let report = shell::drive(&mut agent, &link, &options).await.unwrap();
                (report, link)
            })
        })
        .collect();

    // Meanwhile, the map grows: versions and landmark counts seen over HTTP increase.
    let mut http = HttpClient::connect(addr).await.unwrap();
    let mut seen: Vec<(u64, usize)> = Vec::new();
    while !tasks.iter().all(|t| t.is_finished()) {
        let (status, map) = get_json(&mut http, "/api/v1/map").await;
        assert_eq!(status, 200);
        seen.push((map["version"].as_u64().unwrap(), map["landmarks"].as_array().unwrap().len()));
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(seen.windows(2).all(|w| w[0].0 <= w[1].0), "versions went backwards: {seen:?}");
    let distinct: std::collections::BTreeSet<usize> = seen.iter().map(|s| s.1).collect();
    assert!(distinct.len() >= 3, "the map did not visibly grow: {seen:?}");

    let mut reports = Vec::new();
    let mut links = Vec::new();
    for task in tasks {
        let (report, link) = task.await.unwrap();
        assert_eq!(report.dropped, 0, "{report:?}");
        reports.push(report);
        links.push(link);
    }
    wait_for_last_messages(addr, &reports, Duration::from_secs(10)).await;

    // Malformed input over the wire is rejected, counted, and the server keeps serving.
    let raw = shell::open_client(shell::client_config(&[format!("tcp/127.0.0.1:{zenoh_port}")]).unwrap())
        .await
        .unwrap();
    let key = proto::keys::robot_topic(proto::keys::DEFAULT_FLEET, "r1", proto::keys::TopicKind::Landmarks);
    raw.put(&key, b"not a message".to_vec()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;

    let (status, map) = get_json(&mut http, "/api/v1/map").await;
    assert_eq!(status, 200);
    assert_eq!(map["frame"], "world");
    let robots = map["robots"].as_array().unwrap();
    assert_eq!(robots.len(), 3, "{robots:?}");
    for (robot, report) in robots.iter().zip(&reports) {
        assert_eq!(robot["id"], report.robot_id.as_str());
        assert!(robot["messages"].as_u64().unwrap() >= report.messages - report.dropped);
        assert_eq!(robot["last_seq"].as_u64(), report.last_seq);
    }

    // Accuracy of the merged map against the simulator's truth, matched by id (the bound and
    // why: `fleetmap_tests::accuracy`).
    let accuracy = Accuracy::of_map(&map, &truth).unwrap();
    eprintln!("fused map: {accuracy:?}");
    assert!(accuracy.landmarks >= 60, "only {} landmarks fused", accuracy.landmarks);
    accuracy.check().unwrap();

    // ETag and 304 over a real socket.
    let first = http.get("/api/v1/map", &[]).await.unwrap();
    let etag = first.header("etag").expect("ETag").to_owned();
    let again = http.get("/api/v1/map", &[("If-None-Match", &etag)]).await.unwrap();
    assert_eq!(again.status, 304);
    assert!(again.body.is_empty());

    let (status, r1) = get_json(&mut http, "/api/v1/robots/r1").await;
    assert_eq!(status, 200);
    assert!(r1["rejected"].as_u64() >= Some(1), "garbage not counted: {r1}");
    assert!(r1["landmarks_contributed"].as_u64() > Some(10));
    assert!(r1["last_message_age_s"].as_f64().unwrap() < 30.0);
    let (status, missing) = get_json(&mut http, "/api/v1/robots/r404").await;
    assert_eq!((status, missing["error"].as_str().is_some()), (404, true));
    let (status, health) = get_json(&mut http, "/api/v1/health").await;
    assert_eq!((status, health), (200, serde_json::json!({"status": "ok"})));

    raw.close().await.unwrap();
    for link in links {
        let summary = link.finish(Duration::from_secs(5)).await.unwrap();
        assert!(summary.connected && summary.failed == 0, "{summary:?}");
    }
    let core = server.shutdown().await.unwrap();
    assert_eq!(core.stats().rejected, 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_started_before_the_server_still_delivers() {
    let zenoh_port = free_port();
    let scenario = scenario(3, 20.0);
    // Nothing listens on the port yet: the session keeps retrying in the background while
    // the agent runs its SLAM loop (20 simulated seconds at 10×: ≈ 2 s).
    let (mut agent, link) = agent(&scenario, "r2", zenoh_port);
    let driving = tokio::spawn(async move {
        let report =
            shell::drive(&mut agent, &link, &DriveOptions { speed: 10.0, ..DriveOptions::default() })
                .await
                .unwrap();
        (report, link)
    });
    tokio::time::sleep(Duration::from_millis(800)).await;
    assert!(!driving.is_finished());
    let server = Server::start(&server_config(zenoh_port)).await.unwrap();

    let (report, link) = driving.await.unwrap();
    assert!(link.is_connected(), "the agent never connected");
    assert_eq!(report.dropped, 0, "queued messages were dropped: {report:?}");
    wait_for_last_messages(server.http_addr(), std::slice::from_ref(&report), Duration::from_secs(10)).await;
    let mut http = HttpClient::connect(server.http_addr()).await.unwrap();
    let (_, r2) = get_json(&mut http, "/api/v1/robots/r2").await;
    // Every message, including those queued before the server was up, arrived.
    assert_eq!(r2["messages"].as_u64(), Some(report.messages), "{r2}");
    assert!(r2["landmarks_contributed"].as_u64() > Some(5), "{r2}");

    link.finish(Duration::from_secs(5)).await.unwrap();
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_agent_reconnects_after_a_server_restart() {
    let zenoh_port = free_port();
    let scenario = scenario(3, 10.0);
    let server = Server::start(&server_config(zenoh_port)).await.unwrap();
    let (mut agent, link) = agent(&scenario, "r3", zenoh_port);
    let report = shell::drive(&mut agent, &link, &DriveOptions { speed: 0.0, ..DriveOptions::default() })
        .await
        .unwrap();
    wait_for_last_messages(server.http_addr(), std::slice::from_ref(&report), Duration::from_secs(10)).await;
    server.shutdown().await.unwrap();

    // A new server (empty state) on the same port: the agent's heartbeat re-sends its map.
    let server = Server::start(&server_config(zenoh_port)).await.unwrap();
    let heartbeat = tokio::spawn(async move {
        let _ = shell::heartbeat(&mut agent, &link).await;
    });
    let mut http = HttpClient::connect(server.http_addr()).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let (status, r3) = get_json(&mut http, "/api/v1/robots/r3").await;
        if status == 200 && r3["landmarks_contributed"].as_u64() == Some(report.landmarks as u64) {
            break;
        }
        assert!(Instant::now() < deadline, "the restarted server never got r3's full map: {status} {r3}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    heartbeat.abort();
    server.shutdown().await.unwrap();
}
