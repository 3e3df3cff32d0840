//! Robot identity over zenoh (issue 8): a server whose router takes only mutual-TLS links from
//! the fleet CA's certificates, with access control made per robot (`server/src/access.rs`).
//!
//! Checked against the running server, through its HTTP API:
//! - r1 with its own certificate publishes, is fused and acknowledged;
//! - an agent holding r2's certificate but publishing r1's messages on r1's keys (an
//!   impersonation) is dropped by the router: the server never hears of it, and counts the
//!   denials (`ingest.access_denied` in `/api/v1/stats`, from zenoh's drop statistics);
//! - the same certificate on its own keys (r2) works, so the denial is the access control's;
//! - a client with no certificate, or with one from another CA, cannot open a session.

use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use fleetmap_agent::FilterKind;
use fleetmap_agent::shell::{self, DriveOptions, DriveReport, Link, RobotAgent};
use fleetmap_agent::tls::FleetTls;
use fleetmap_proto as proto;
use fleetmap_server::certs::{self, CertsArgs};
use fleetmap_server::{Server, ServerConfig};
use fleetmap_tests::harness::{free_port, get_json, robot_counters, scenario};

fn make_certs(dir: &Path, robots: &[&str]) {
    certs::run(&CertsArgs {
        out: dir.to_owned(),
        robots: None,
        robot: robots.iter().map(|r| r.to_string()).collect(),
        server_name: Vec::new(),
        days: 2,
        owner: None,
    })
    .expect("certs");
}

/// Drives robot `robot_id`'s simulation to its end and publishes it under `publish_as`'s keys,
/// over a session holding `certificate_of`'s certificate.
async fn drive_as(
    scenario: &fleetmap_sim::Scenario,
    tls: &FleetTls,
    endpoint: &str,
    certificate_of: &str,
    publish_as: &str,
) -> (DriveReport, Link) {
    let mut agent = RobotAgent::new(scenario, scenario.seed, publish_as, FilterKind::Ekf, 1).unwrap();
    let config = shell::client_config_tls(&[endpoint.to_owned()], tls, certificate_of).unwrap();
    let link = Link::spawn(
        shell::open_client(config),
        proto::keys::DEFAULT_FLEET,
        publish_as,
        Link::DEFAULT_CAPACITY,
    );
    let deadline = Instant::now() + Duration::from_secs(10);
    while !link.is_connected() {
        assert!(Instant::now() < deadline, "{certificate_of}'s session never connected to {endpoint}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let options = DriveOptions { speed: 40.0, ..DriveOptions::default() };
    let report = shell::drive(&mut agent, &link, &options).await.unwrap();
    (report, link)
}

/// Waits until the server shows `robot`'s sequence number `seq`.
async fn wait_for_seq(addr: SocketAddr, robot: &str, seq: u64) {
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        if let Some(counters) = robot_counters(addr, robot).await
            && counters.last_seq >= seq
            && counters.messages > 0
        {
            return;
        }
        assert!(Instant::now() < deadline, "robot {robot} never showed seq {seq}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Waits until the link's periodic ack query (every [`shell::ACK_REFRESH_PERIOD`]) answers
/// `seq`: the server's ack queryable replies over TLS to the robot's own key.
async fn wait_for_watermark(link: &Link, seq: u64) {
    let deadline = Instant::now() + 4 * shell::ACK_REFRESH_PERIOD;
    loop {
        if let Some(Some(stored)) = link.take_watermark()
            && stored.seq >= seq
        {
            return;
        }
        assert!(Instant::now() < deadline, "no ack of seq {seq}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// `GET /api/v1/stats`' counts of messages the router's access control dropped: in all, and
/// from links holding `certificate`.
async fn access_denied(addr: SocketAddr, certificate: &str) -> (u64, u64) {
    let (status, stats) = get_json(addr, "/api/v1/stats").await.expect("stats");
    assert_eq!(status, 200, "{stats}");
    let total = stats["ingest"]["access_denied"]
        .as_u64()
        .unwrap_or_else(|| panic!("no ingest.access_denied in {stats}"));
    (total, stats["access_denied"][certificate].as_u64().unwrap_or(0))
}

/// A session that must fail to open within 5 s: `tls` is its `transport/link/tls` section.
async fn open_must_fail(endpoint: &str, tls: serde_json::Value) -> String {
    let config = serde_json::json!({
        "mode": "client",
        "connect": { "endpoints": [endpoint], "timeout_ms": 3000, "exit_on_failure": true },
        "scouting": { "multicast": { "enabled": false } },
        "transport": { "link": { "tls": tls } },
    });
    let config = zenoh::Config::from_json5(&config.to_string()).unwrap();
    match tokio::time::timeout(Duration::from_secs(10), zenoh::open(config)).await {
        Ok(Ok(_)) => panic!("a session opened to {endpoint} without a fleet certificate"),
        Ok(Err(e)) => e.to_string(),
        Err(_) => "timed out".to_owned(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn robots_publish_only_as_themselves_over_mutual_tls() {
    let dir = tempfile::tempdir().unwrap();
    make_certs(dir.path(), &["r1", "r2"]);
    let tls = FleetTls::new(dir.path());
    let port = free_port();
    let config = ServerConfig {
        zenoh: vec![format!("tls/127.0.0.1:{port}")],
        http: "127.0.0.1:0".into(),
        tls: Some(dir.path().to_owned()),
        // A store, so the server answers ack queries.
        store: Some(dir.path().join("fleet.redb")),
        ..ServerConfig::default()
    };
    let server = Server::start(&config).await.expect("TLS server");
    let addr = server.http_addr();
    // Robots check the server's name: `localhost` is in its certificate.
    let endpoint = format!("tls/localhost:{port}");
    let scenario = scenario(2, 20.0);
    assert_eq!(access_denied(addr, "r2").await, (0, 0));

    // r2's certificate, r1's messages on r1's keys: every put is denied at the router.
    let (impostor, link) = drive_as(&scenario, &tls, &endpoint, "r2", "r1").await;
    assert!(impostor.messages > 5, "{impostor:?}");
    link.finish(Duration::from_secs(5)).await.unwrap();
    // r2's certificate on its own keys: delivered, so the session itself was fine.
    let (own, link) = drive_as(&scenario, &tls, &endpoint, "r2", "r2").await;
    wait_for_seq(addr, "r2", own.last_seq.unwrap()).await;
    wait_for_watermark(&link, own.last_seq.unwrap()).await;
    link.finish(Duration::from_secs(5)).await.unwrap();
    assert_eq!(robot_counters(addr, "r1").await, None, "the impostor's messages reached the server");
    // Denied puts (and ack queries on r1's key) are counted; the count is read from zenoh's
    // statistics every second.
    let deadline = Instant::now() + Duration::from_secs(5);
    let mut denied = access_denied(addr, "r2").await;
    while denied.1 < impostor.messages && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(200)).await;
        denied = access_denied(addr, "r2").await;
    }
    // Every put, plus the link's ack queries on r1's key; none from r2's own run.
    let (total, by_r2) = denied;
    assert!(
        by_r2 >= impostor.messages,
        "{by_r2} denials counted for r2's {} impostor messages",
        impostor.messages
    );
    assert_eq!(total, by_r2, "denials counted for other certificates");

    // r1 with its own certificate: fused and acknowledged.
    let (real, link) = drive_as(&scenario, &tls, &endpoint, "r1", "r1").await;
    wait_for_seq(addr, "r1", real.last_seq.unwrap()).await;
    wait_for_watermark(&link, real.last_seq.unwrap()).await;
    link.finish(Duration::from_secs(5)).await.unwrap();
    let (status, map) = get_json(addr, "/api/v1/map").await.unwrap();
    assert_eq!(status, 200);
    let robots: Vec<&str> =
        map["robots"].as_array().unwrap().iter().filter_map(|r| r["id"].as_str()).collect();
    assert_eq!(robots, ["r1", "r2"], "{map}");

    // No client certificate: the router refuses the TLS handshake.
    let ca = tls.ca().to_str().unwrap().to_owned();
    let error = open_must_fail(&endpoint, serde_json::json!({ "root_ca_certificate": ca })).await;
    eprintln!("without a certificate: {error}");
    // A certificate from another CA, with a robot's CN: refused too.
    let other = tempfile::tempdir().unwrap();
    make_certs(other.path(), &["r1"]);
    let forged = FleetTls::new(other.path()).robot("r1");
    let error = open_must_fail(
        &endpoint,
        serde_json::json!({
            "root_ca_certificate": ca,
            "connect_certificate": forged.cert,
            "connect_private_key": forged.key,
            "enable_mtls": true,
        }),
    )
    .await;
    eprintln!("with another CA's certificate: {error}");
    // Plain TCP to the TLS port gets no session either.
    let config = serde_json::json!({
        "mode": "client",
        "connect": { "endpoints": [format!("tcp/127.0.0.1:{port}")], "timeout_ms": 3000, "exit_on_failure": true },
        "scouting": { "multicast": { "enabled": false } },
    });
    let opened = tokio::time::timeout(
        Duration::from_secs(10),
        zenoh::open(zenoh::Config::from_json5(&config.to_string()).unwrap()),
    )
    .await;
    assert!(!matches!(opened, Ok(Ok(_))), "a plain TCP session opened on the TLS port");
    // The server still serves.
    assert_eq!(get_json(addr, "/api/v1/health").await.unwrap().0, 200);
    server.shutdown().await.unwrap();
}
