//! Live durability: a server with a store, agents over real zenoh, a restart of the server on
//! the same store: the map is unchanged, the ack queryable answers the stored watermarks, the
//! agents' links refresh their answer while connected and ask again after reconnecting.

use std::time::{Duration, Instant};

use fleetmap_agent::FilterKind;
use fleetmap_agent::shell::{self, DriveOptions, Link, RobotAgent};
use fleetmap_proto::{self as proto, StoredSeq};
use fleetmap_server::http_client::HttpClient;
use fleetmap_server::{Server, ServerConfig};

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().unwrap().port()
}

fn server_config(zenoh_port: u16, store: &std::path::Path) -> ServerConfig {
    ServerConfig {
        zenoh: vec![format!("tcp/127.0.0.1:{zenoh_port}")],
        http: "127.0.0.1:0".into(),
        store: Some(store.to_owned()),
        ..ServerConfig::default()
    }
}

async fn map_json(server: &Server) -> serde_json::Value {
    let mut http = HttpClient::connect(server.http_addr()).await.unwrap();
    let response = http.get("/api/v1/map", &[]).await.unwrap();
    assert_eq!(response.status, 200);
    response.json().unwrap()
}

/// Asks the ack queryable for `robot` from a fresh client session.
async fn query_ack(zenoh_port: u16, robot: &str) -> Option<StoredSeq> {
    let session = shell::open_client(shell::client_config(&[format!("tcp/127.0.0.1:{zenoh_port}")]).unwrap())
        .await
        .unwrap();
    let key = proto::keys::robot_ack_key(proto::keys::DEFAULT_FLEET, robot);
    let replies = session.get(&key).timeout(Duration::from_secs(5)).await.unwrap();
    let reply = replies.recv_async().await.expect("the ack queryable answers");
    let sample = reply.into_result().expect("an ack, not an error");
    let stored = shell::parse_ack(&sample.payload().to_bytes(), robot).unwrap();
    // A query for no single robot is refused.
    let bad = proto::keys::robot_ack_key(proto::keys::DEFAULT_FLEET, "*");
    let reply = session.get(&bad).timeout(Duration::from_secs(5)).await.unwrap().recv_async().await.unwrap();
    assert!(reply.into_result().is_err());
    session.close().await.unwrap();
    stored
}

/// Waits until the server acknowledges `seq` of `epoch` for `robot`.
async fn wait_for_ack(server: &Server, robot: &str, epoch: u64, seq: u64) {
    let deadline = Instant::now() + Duration::from_secs(15);
    while server.acks().stored(robot) < Some(StoredSeq { epoch, seq }) {
        assert!(
            Instant::now() < deadline,
            "{robot}: ack stuck at {:?}, want {seq}",
            server.acks().stored(robot)
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_restarted_server_serves_the_same_map_from_its_store_and_acks_what_it_stored() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("server.redb");
    let zenoh_port = free_port();
    let server = Server::start(&server_config(zenoh_port, &store)).await.unwrap();

    let mut scenario = fleetmap_sim::scenarios::load("fleet_4_200").unwrap();
    scenario.robots.count = Some(2);
    scenario.duration_s = 30.0;
    let options = DriveOptions { speed: 30.0, ..DriveOptions::default() };
    let mut runs = Vec::new();
    for (robot, epoch) in [("r1", 11), ("r2", 12)] {
        let mut agent = RobotAgent::new(&scenario, scenario.seed, robot, FilterKind::Ekf, epoch).unwrap();
        let config = shell::client_config(&[format!("tcp/127.0.0.1:{zenoh_port}")]).unwrap();
        let link = Link::spawn(
            shell::open_client(config),
            proto::keys::DEFAULT_FLEET,
            robot,
            Link::DEFAULT_CAPACITY,
        );
        let options = options.clone();
        runs.push(tokio::spawn(async move {
            let report = shell::drive(&mut agent, &link, &options).await.unwrap();
            (report, link, epoch)
        }));
    }
    let mut agents = Vec::new();
    for run in runs {
        agents.push(run.await.unwrap());
    }
    for (report, _, epoch) in &agents {
        assert_eq!(report.dropped, 0, "{report:?}");
        wait_for_ack(&server, &report.robot_id, *epoch, report.last_seq.unwrap()).await;
    }
    // The queryable answers what the table holds: at least each robot's last message.
    for (report, _, epoch) in &agents {
        let stored = query_ack(zenoh_port, &report.robot_id).await;
        assert_eq!(stored, server.acks().stored(&report.robot_id));
        assert_eq!(stored, Some(StoredSeq { epoch: *epoch, seq: report.last_seq.unwrap() }));
    }
    // Between reconnections each link asks again every ACK_REFRESH_PERIOD (what trims an
    // outbox): its latest answer reaches the stored watermark without any reconnection.
    for (report, link, epoch) in &agents {
        let want = Some(StoredSeq { epoch: *epoch, seq: report.last_seq.unwrap() });
        let deadline = Instant::now() + 3 * shell::ACK_REFRESH_PERIOD + Duration::from_secs(5);
        while link.take_watermark() != Some(want) {
            assert!(Instant::now() < deadline, "{}: no periodic ack reached {want:?}", report.robot_id);
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    let before = map_json(&server).await;
    assert!(before["landmarks"].as_array().unwrap().len() > 10, "{before}");
    let stopped = server.shutdown().await.unwrap();
    assert!(stopped.stats().applied > 0);

    // Restart on the same store (and port): the map is rebuilt before any message arrives.
    let server = Server::start(&server_config(zenoh_port, &store)).await.unwrap();
    let after = map_json(&server).await;
    assert_eq!(after["landmarks"].to_string(), before["landmarks"].to_string(), "landmarks after restart");
    let poses = |map: &serde_json::Value| {
        map["robots"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| (r["id"].to_string(), r["pose"].to_string()))
            .collect::<Vec<_>>()
    };
    assert_eq!(poses(&after), poses(&before));
    for (report, link, epoch) in &agents {
        let want = Some(StoredSeq { epoch: *epoch, seq: report.last_seq.unwrap() });
        assert_eq!(query_ack(zenoh_port, &report.robot_id).await, want, "ack after restart");
        // The agent's link reconnected to the new router and asked again.
        let deadline = Instant::now() + Duration::from_secs(15);
        let answer = loop {
            if let Some(answer) = link.take_ack() {
                break answer;
            }
            assert!(Instant::now() < deadline, "{}: no ack query after the restart", report.robot_id);
            tokio::time::sleep(Duration::from_millis(50)).await;
        };
        assert_eq!(answer, want);
    }
    for (_, link, _) in agents {
        link.finish(Duration::from_secs(2)).await.unwrap();
    }
    server.shutdown().await.unwrap();

    // A foreign file in place of the store: the server refuses to start, naming it.
    std::fs::write(&store, b"this is not a database").unwrap();
    let error = match Server::start(&server_config(free_port(), &store)).await {
        Ok(_) => panic!("a server started on a corrupt store"),
        Err(e) => e.to_string(),
    };
    assert!(error.contains(&store.display().to_string()), "{error}");
}
