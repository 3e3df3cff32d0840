//! Live grid tests: a real server and two `grid-rbpf` agents on the simulated `office` floor,
//! each its own zenoh client session over loopback TCP, publishing `GridTiles` on their `grid`
//! keys; the merged occupancy grid is then read back over real HTTP (`/api/v1/grid/meta`,
//! `/api/v1/grid.png`). With `start_poses = estimate` the server searches the grids for the
//! robots' relative poses on its worker, off the fusion task (`/api/v1/alignment`).

use std::time::{Duration, Instant};

use fleetmap_agent::FilterKind;
use fleetmap_agent::shell::{self, DriveOptions, Link, RobotAgent};
use fleetmap_proto as proto;
use fleetmap_server::alignment::StartPoseMode;
use fleetmap_server::http_client::HttpClient;
use fleetmap_server::{Server, ServerConfig};

/// A free TCP port on loopback: bind port 0, read the port, release it.
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().unwrap().port()
}

/// Particles per robot: few, so that the test runs in seconds unoptimized; the map only has
/// to be recognisable, not accurate.
const PARTICLES: usize = 4;

/// Simulated seconds: ~10 m of corridor per robot.
const DURATION_S: f64 = 15.0;

/// Pixel values of `server::grid_render` (`map_saver`'s): occupied and free.
const OCCUPIED_PX: u8 = 0;
const FREE_PX: u8 = 254;

/// A server on loopback: its router on `zenoh_port`, HTTP on a free port.
fn loopback_config(zenoh_port: u16) -> ServerConfig {
    ServerConfig {
        zenoh: vec![format!("tcp/127.0.0.1:{zenoh_port}")],
        http: "127.0.0.1:0".into(),
        ..ServerConfig::default()
    }
}

/// A link of robot `id` to the router on `zenoh_port`, once connected (so that no message is
/// dropped for want of a session).
async fn connected_link(zenoh_port: u16, id: &str) -> Link {
    let client = shell::client_config(&[format!("tcp/127.0.0.1:{zenoh_port}")]).unwrap();
    let link =
        Link::spawn(shell::open_client(client), proto::keys::DEFAULT_FLEET, id, Link::DEFAULT_CAPACITY);
    let deadline = Instant::now() + Duration::from_secs(10);
    while !link.is_connected() {
        assert!(Instant::now() < deadline, "{id} never connected");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    link
}

/// Two grid agents, `r1` and `r2`, driven through the office over zenoh client sessions to
/// the router on `zenoh_port`; returns their reports and open links once both are done.
async fn drive_two_grid_agents(zenoh_port: u16) -> (Vec<shell::DriveReport>, Vec<Link>) {
    let mut scenario = fleetmap_sim::scenarios::load("office").unwrap();
    scenario.duration_s = DURATION_S;
    scenario.validate().unwrap();

    let robots = ["r1", "r2"];
    let mut tasks = Vec::new();
    for id in robots {
        let mut agent = RobotAgent::with_particles(
            &scenario,
            scenario.seed,
            id,
            FilterKind::GridRbpf,
            1,
            Some(PARTICLES),
        )
        .unwrap();
        tasks.push(tokio::spawn(async move {
            let link = connected_link(zenoh_port, id).await;
            let options = DriveOptions { speed: 0.0, ..DriveOptions::default() };
            let report = shell::drive(&mut agent, &link, &options).await.unwrap();
            (report, link)
        }));
    }
    let mut reports = Vec::new();
    let mut links = Vec::new();
    for task in tasks {
        let (report, link) = task.await.unwrap();
        assert_eq!(report.dropped, 0, "{report:?}");
        assert!(report.tiles > 0 && report.messages > 0, "{report:?}");
        assert!(report.max_message_bytes <= proto::MAX_MESSAGE_BYTES, "{report:?}");
        reports.push(report);
        links.push(link);
    }
    (reports, links)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_grid_agents_build_one_occupancy_grid_over_zenoh_and_http() {
    let zenoh_port = free_port();
    let server = Server::start(&loopback_config(zenoh_port)).await.unwrap();
    let addr = server.http_addr();
    let (reports, links) = drive_two_grid_agents(zenoh_port).await;

    // The final flush sends every tile once more: the server ends up with all of each robot's.
    let mut http = HttpClient::connect(addr).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let meta = loop {
        let response = http.get("/api/v1/grid/meta", &[]).await.unwrap();
        assert_eq!(response.status, 200);
        let meta = response.json().unwrap();
        let complete = reports.iter().all(|report| {
            meta["robots"].as_array().unwrap().iter().any(|r| {
                r["id"] == report.robot_id.as_str() && r["tiles"].as_u64() == Some(report.tiles as u64)
            })
        });
        if complete {
            break meta;
        }
        assert!(Instant::now() < deadline, "the server never held every robot's tiles: {meta}; {reports:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    assert_eq!(meta["resolution_m"].as_f64(), Some(0.05), "{meta}");
    assert!(meta["tiles"].as_u64().unwrap() > 0, "{meta}");
    for robot in meta["robots"].as_array().unwrap() {
        assert!(robot["tiles"].as_u64().unwrap() > 0, "{meta}");
    }

    let response = http.get("/api/v1/grid.png", &[]).await.unwrap();
    assert_eq!(response.status, 200);
    let decoder = png::Decoder::new(std::io::Cursor::new(response.body));
    let mut reader = decoder.read_info().expect("a PNG header");
    let mut pixels = vec![0; reader.output_buffer_size()];
    let frame = reader.next_frame(&mut pixels).expect("decodable PNG data");
    assert_eq!(frame.color_type, png::ColorType::Grayscale);
    let size = meta["size_px"].as_array().unwrap();
    assert_eq!(
        [u64::from(frame.width), u64::from(frame.height)],
        [size[0].as_u64().unwrap(), size[1].as_u64().unwrap()]
    );
    let pixels = &pixels[..frame.buffer_size()];
    let occupied = pixels.iter().filter(|&&p| p == OCCUPIED_PX).count();
    let free = pixels.iter().filter(|&&p| p == FREE_PX).count();
    assert!(occupied > 100, "{occupied} occupied pixels");
    assert!(free > occupied, "{free} free pixels, {occupied} occupied");

    for link in links {
        link.finish(Duration::from_secs(2)).await.unwrap();
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn with_unknown_start_poses_the_grids_are_searched_off_the_fusion_task() {
    let zenoh_port = free_port();
    let config = ServerConfig {
        start_poses: StartPoseMode::Estimate,
        anchor_robot: Some("r1".into()),
        ..loopback_config(zenoh_port)
    };
    let server = Server::start(&config).await.unwrap();
    let addr = server.http_addr();
    let (_reports, links) = drive_two_grid_agents(zenoh_port).await;

    // r2's grid is compared with the anchor's on the server's worker; a search counts as an
    // attempt only when its result is back in the fusion task. HTTP answers meanwhile.
    let mut http = HttpClient::connect(addr).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    let (r1, r2) = loop {
        let response = http.get("/api/v1/alignment", &[]).await.unwrap();
        assert_eq!(response.status, 200);
        let view = response.json().unwrap();
        let robot = |id: &str| view["robots"].as_array().unwrap().iter().find(|r| r["id"] == id).cloned();
        if let (Some(r1), Some(r2)) = (robot("r1"), robot("r2")) {
            let counts = &r2["grid_alignment"];
            if counts["attempts"].as_u64().unwrap() > 0 && counts["running"].as_u64() == Some(0) {
                break (r1, r2);
            }
        }
        assert!(Instant::now() < deadline, "no grid search of r2 came back: {view}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(r1["anchor"], true, "{r1}");
    let counts = &r2["grid_alignment"];
    assert_eq!(counts["errors"].as_u64(), Some(0), "{r2}");
    assert_eq!(counts["stale"].as_u64(), Some(0), "{r2}");

    for link in links {
        link.finish(Duration::from_secs(2)).await.unwrap();
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_replaying_a_carmen_log_builds_its_grid_on_the_server() {
    let zenoh_port = free_port();
    let server = Server::start(&loopback_config(zenoh_port)).await.unwrap();
    let excerpt = concat!(env!("CARGO_MANIFEST_DIR"), "/../agent/tests/data/carmen/intel-excerpt.log");
    let noise = fleetmap_agent::eval_carmen::scaled_odometry_noise(1.0).unwrap();
    let source =
        fleetmap_agent::source::CarmenSource::load(std::path::Path::new(excerpt), &noise, 1).unwrap();
    let mut agent = RobotAgent::carmen(source, 1, "r1", 1, Some(PARTICLES)).unwrap();
    let link = connected_link(zenoh_port, "r1").await;
    let options = DriveOptions { speed: 0.0, ..DriveOptions::default() };
    let report = shell::drive(&mut agent, &link, &options).await.unwrap();
    assert_eq!((report.steps, report.dropped), (180, 0), "{report:?}");
    assert!(report.tiles > 0, "{report:?}");

    let mut http = HttpClient::connect(server.http_addr()).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let meta = http.get("/api/v1/grid/meta", &[]).await.unwrap().json().unwrap();
        let held = meta["robots"]
            .as_array()
            .unwrap()
            .iter()
            .any(|r| r["id"] == "r1" && r["tiles"].as_u64() == Some(report.tiles as u64));
        if held {
            break;
        }
        assert!(Instant::now() < deadline, "the server never held r1's tiles: {meta}; {report:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    drop(link);
}
