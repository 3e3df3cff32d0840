//! Live ROS 2 interop test: a real server with `[ros2]` enabled, grid tiles published to it
//! over zenoh like an agent's, and a second zenoh session that listens where `rmw_zenoh`
//! would: the `nav_msgs/OccupancyGrid` it receives is decoded with a CDR decoder and its
//! header, info and data checked against the tiles sent; the attachment and the graph's
//! liveliness tokens are checked too.

use std::time::{Duration, Instant};

use fleetmap_agent::shell;
use fleetmap_proto as proto;
use fleetmap_server::ros2::{self, OccupancyGrid, Ros2Config};
use fleetmap_server::{Server, ServerConfig};

/// A free TCP port on loopback: bind port 0, read the port, release it.
fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    listener.local_addr().unwrap().port()
}

/// A GridTiles envelope from robot `robot` with tiles `(x, y, cells)`, 50 mm cells.
fn grid_message(robot: &str, seq: u64, tiles: &[(i32, i32, [i8; proto::GRID_TILE_CELL_COUNT])]) -> Vec<u8> {
    let tiles: Vec<_> =
        tiles.iter().map(|(x, y, cells)| proto::TileEntry::from_cells(*x, *y, 1, cells)).collect();
    let envelope = proto::Envelope {
        version: proto::WIRE_VERSION,
        robot_id: robot.to_owned(),
        epoch: 1,
        seq,
        stamp_s: 1.0,
        body: proto::Body::GridTiles(proto::GridTiles {
            pose: proto::PoseEstimate { pose: [0.5, 0.5, 0.0], cov: [0.01, 0.0, 0.0, 0.01, 0.0, 0.001] },
            resolution_mm: 50,
            tile_cells: proto::GRID_TILE_CELLS as u16,
            tiles_total: tiles.len() as u32,
            tiles,
        }),
    };
    proto::encode(&envelope).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_merged_grid_is_published_as_a_ros2_occupancy_grid_over_rmw_zenoh_keys() {
    let zenoh_port = free_port();
    let ros2_config = Ros2Config {
        enabled: true,
        domain_id: 3,
        interval_ms: 50,
        republish_s: 0.5,
        ..Ros2Config::default()
    };
    let config = ServerConfig {
        zenoh: vec![format!("tcp/127.0.0.1:{zenoh_port}")],
        http: "127.0.0.1:0".into(),
        ros2: ros2_config.clone(),
        ..ServerConfig::default()
    };
    let server = Server::start(&config).await.unwrap();
    let server_zid = server.session().zid().to_string();

    let client = shell::client_config(&[format!("tcp/127.0.0.1:{zenoh_port}")]).unwrap();
    let session = shell::open_client(client).await.unwrap();
    let subscriber = session.declare_subscriber(ros2_config.topic_key()).await.unwrap();

    // Robot r1: tile (0, 0) with an occupied cell at (3, 2) and a free row y = 0; tile (1, 0)
    // all free. Robot r2 adds evidence to the occupied cell.
    let mut first = [0i8; proto::GRID_TILE_CELL_COUNT];
    first[2 * proto::GRID_TILE_CELLS + 3] = 30;
    first[..proto::GRID_TILE_CELLS].fill(-40);
    let free = [-40i8; proto::GRID_TILE_CELL_COUNT];
    let mut second = [0i8; proto::GRID_TILE_CELL_COUNT];
    second[2 * proto::GRID_TILE_CELLS + 3] = 20;
    let key = |robot: &str| {
        proto::keys::robot_topic(proto::keys::DEFAULT_FLEET, robot, proto::keys::TopicKind::Grid)
    };

    // Until the server has the grid, every put may race the subscription: repeat (the
    // messages are state, so repeats change nothing).
    let deadline = Instant::now() + Duration::from_secs(20);
    let sample = loop {
        assert!(Instant::now() < deadline, "no OccupancyGrid received from the server");
        session.put(key("r1"), grid_message("r1", 1, &[(0, 0, first), (1, 0, free)])).await.unwrap();
        session.put(key("r2"), grid_message("r2", 1, &[(0, 0, second)])).await.unwrap();
        match tokio::time::timeout(Duration::from_millis(300), subscriber.recv_async()).await {
            Ok(Ok(sample)) => {
                let message: OccupancyGrid = cdr::deserialize(&sample.payload().to_bytes()).unwrap();
                // An earlier map may hold only r1's tiles: wait for the merged one.
                if message.data.len() == 64 * 32 && message.data[2 * 64 + 3] == ros2::CELL_OCCUPIED {
                    break (sample, message);
                }
            }
            Ok(Err(e)) => panic!("subscriber closed: {e}"),
            Err(_) => {}
        }
    };
    let (sample, message) = sample;
    let bytes = sample.payload().to_bytes();
    assert_eq!(&bytes[..4], &[0x00, 0x01, 0x00, 0x00], "CDR little-endian encapsulation");

    assert_eq!(message.header.frame_id, "map");
    let now_s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() as i64;
    assert!((i64::from(message.header.stamp.sec) - now_s).abs() < 60, "stamp {:?}", message.header.stamp);
    assert_eq!(message.info.resolution, 0.05);
    assert_eq!((message.info.width, message.info.height), (64, 32));
    assert_eq!(message.info.origin.position, ros2::Point { x: 0.0, y: 0.0, z: 0.0 });
    assert_eq!(message.info.origin.orientation.w, 1.0);
    // Merged: 30 + 20 = 50 at (3, 2) is occupied; row 0 of both tiles and tile (1, 0) free;
    // the rest of tile (0, 0) never observed.
    for (i, &value) in message.data.iter().enumerate() {
        let (x, y) = (i % 64, i / 64);
        let expected = if (x, y) == (3, 2) {
            ros2::CELL_OCCUPIED
        } else if y == 0 || x >= 32 {
            ros2::CELL_FREE
        } else {
            ros2::CELL_UNKNOWN
        };
        assert_eq!(value, expected, "cell ({x}, {y})");
    }

    let attachment = sample.attachment().expect("rmw_zenoh needs the attachment").to_bytes();
    assert_eq!(attachment.len(), 32, "sequence number, timestamp, 16-byte GID");
    let sequence = i64::from_le_bytes(attachment[..8].try_into().unwrap());
    assert!(sequence >= 1);

    let replies = session.liveliness().get("@ros2_lv/3/**").await.unwrap();
    let mut tokens = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.into_result() {
            tokens.push(sample.key_expr().to_string());
        }
    }
    assert!(tokens.contains(&ros2_config.node_token(&server_zid)), "{tokens:?}");
    assert!(tokens.contains(&ros2_config.publisher_token(&server_zid)), "{tokens:?}");

    // A late subscriber gets the map by the periodic re-publish.
    let late = session.declare_subscriber(ros2_config.topic_key()).await.unwrap();
    let again = tokio::time::timeout(Duration::from_secs(5), late.recv_async()).await.unwrap().unwrap();
    let again: OccupancyGrid = cdr::deserialize(&again.payload().to_bytes()).unwrap();
    assert_eq!(again.data, message.data);

    session.close().await.unwrap();
    server.shutdown().await.unwrap();
}
