//! ROS 2 interoperability without ROS, sans-IO: the merged grid as a `nav_msgs/msg/OccupancyGrid`
//! in CDR, and the Zenoh key expressions, liveliness tokens and attachment that `rmw_zenoh`
//! uses, so RViz (or nav2) running on `rmw_zenoh_cpp` and connected to the server's router
//! sees a `/map` topic. The shell that publishes is [`crate::ros2_publish`].
//!
//! # What `rmw_zenoh` expects (its `docs/design.md` and `liveliness_utils.cpp`)
//! - **Data** on `<domain_id>/<topic without leading '/'>/<DDS type name>/<type hash>`, e.g.
//!   `0/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_8d34…`; the payload is the message in
//!   CDR little-endian with its 4-byte encapsulation header (`00 01 00 00`).
//! - An **attachment** on every sample: the sequence number (`i64`), the source timestamp
//!   (`i64`, ns since the Unix epoch) and the publisher's 16-byte GID, in zenoh-ext's
//!   serialization (little-endian integers, a fixed-size array without a length).
//! - **Liveliness tokens** for the graph (`ros2 topic list`, RViz's topic picker): one for the
//!   node, `@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<name>`, and one
//!   for the publisher, `…/<entity id>/MP/…/<name>/<topic>/<type>/<hash>/<qos>`, with `/` in
//!   names mangled to `%` (so the root namespace is `%`).
//!
//! # The message
//! The merged layer's whole tile-aligned bounding box, one cell per grid cell, `origin` its
//! lower-left corner (identity orientation), rows from the smallest y (the message's
//! convention). Cells are classified like the served PGM is read by `map_server` in `trinary`
//! mode ([`crate::grid_render`]): occupied 100, free 0, unknown −1. Why not the probability:
//! nav2's static layer reads a map `trinary` by default, where any value below 100 counts as
//! free, so a 90 % occupied cell would become drivable; `map_server` itself publishes 100/0/−1.
//!
//! # QoS
//! Reliable, volatile, keep-last 1. `map_server` publishes `/map` transient-local; `rmw_zenoh`
//! implements that with zenoh-ext's advanced publisher (a cache queried by late joiners), which
//! the server does not run. Instead it re-publishes the latest map periodically
//! ([`Ros2Config::republish_s`]), so a late RViz shows the map within that period — set the
//! Map display's durability to *Volatile*.

use serde::{Deserialize, Serialize};

use crate::grid::GridSnapshot;
use crate::grid_render::{self, GridQuery, Plan, RenderError, RowOrder};

/// `nav_msgs/msg/OccupancyGrid`'s DDS type name, as `rmw_zenoh` puts it in keys.
pub const OCCUPANCY_GRID_TYPE: &str = "nav_msgs::msg::dds_::OccupancyGrid_";

/// `nav_msgs/msg/OccupancyGrid`'s type hash (REP 2011, `RIHS01_` + SHA-256 of its type
/// description); recomputed from the type description in the tests.
pub const OCCUPANCY_GRID_TYPE_HASH: &str =
    "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7";

/// The publisher's QoS in `rmw_zenoh`'s liveliness form: every field at `rmw_zenoh`'s default
/// (reliable, volatile, keep-last) but the depth, 1.
pub const PUBLISHER_QOS: &str = "::,1:,:,:,,";

/// Cell value of an occupied cell.
pub const CELL_OCCUPIED: i8 = 100;
/// Cell value of a free cell.
pub const CELL_FREE: i8 = 0;
/// Cell value of an unknown cell.
pub const CELL_UNKNOWN: i8 = -1;

/// Largest ROS domain id (DDS's port mapping ends there; `rmw_zenoh` keeps the range).
pub const MAX_DOMAIN_ID: u32 = 232;

/// The `[ros2]` section of the server configuration.
///
/// ```toml
/// [ros2]
/// enabled = true
/// domain_id = 0
/// topic = "/map"
/// frame_id = "map"
/// node_name = "fleetmap_server"
/// interval_ms = 1000
/// republish_s = 5.0
/// ```
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Ros2Config {
    /// Publish the merged grid for ROS 2.
    pub enabled: bool,
    /// `ROS_DOMAIN_ID` of the ROS 2 side.
    pub domain_id: u32,
    /// Fully qualified topic name.
    pub topic: String,
    /// `header.frame_id` of the map.
    pub frame_id: String,
    /// Node name in the ROS graph.
    pub node_name: String,
    /// Shortest time between two published maps \[ms\] (a map is only encoded when the grid
    /// changed, or for a re-publish).
    pub interval_ms: u64,
    /// Re-publish the latest map after this long without a change \[s\] (late subscribers).
    pub republish_s: f64,
}

impl Default for Ros2Config {
    fn default() -> Self {
        Self {
            enabled: false,
            domain_id: 0,
            topic: "/map".to_owned(),
            frame_id: "map".to_owned(),
            node_name: "fleetmap_server".to_owned(),
            interval_ms: 1000,
            republish_s: 5.0,
        }
    }
}

impl Ros2Config {
    /// Checks the values against ROS 2's naming rules; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.domain_id > MAX_DOMAIN_ID {
            return Err(format!("ros2.domain_id {} is above {MAX_DOMAIN_ID}", self.domain_id));
        }
        if !valid_topic(&self.topic) {
            return Err(format!(
                "ros2.topic {:?} is not a fully qualified ROS name ('/' then [A-Za-z0-9_] tokens \
                 separated by single '/', no token starting with a digit)",
                self.topic
            ));
        }
        if !valid_token(&self.node_name) {
            return Err(format!(
                "ros2.node_name {:?} is not a ROS node name ([A-Za-z_][A-Za-z0-9_]*)",
                self.node_name
            ));
        }
        if self.frame_id.is_empty()
            || self.frame_id.len() > 256
            || !self.frame_id.chars().all(|c| c.is_ascii_graphic())
        {
            return Err(format!(
                "ros2.frame_id {:?} must be 1 to 256 printable ASCII characters",
                self.frame_id
            ));
        }
        if self.interval_ms == 0 {
            return Err("ros2.interval_ms must be at least 1".into());
        }
        if !(self.republish_s.is_finite() && self.republish_s > 0.0) {
            return Err(format!(
                "ros2.republish_s {} must be a positive number of seconds",
                self.republish_s
            ));
        }
        Ok(())
    }

    /// The data key expression.
    pub fn topic_key(&self) -> String {
        format!(
            "{}/{}/{OCCUPANCY_GRID_TYPE}/{OCCUPANCY_GRID_TYPE_HASH}",
            self.domain_id,
            self.topic.trim_matches('/')
        )
    }

    /// The node's liveliness token for session `zid` (node id 0).
    pub fn node_token(&self, zid: &str) -> String {
        format!("@ros2_lv/{}/{zid}/0/0/NN/%/%/{}", self.domain_id, self.node_name)
    }

    /// The publisher's liveliness token for session `zid` (node id 0, entity id 1).
    pub fn publisher_token(&self, zid: &str) -> String {
        format!(
            "@ros2_lv/{}/{zid}/0/1/MP/%/%/{}/{}/{OCCUPANCY_GRID_TYPE}/{OCCUPANCY_GRID_TYPE_HASH}/{PUBLISHER_QOS}",
            self.domain_id,
            self.node_name,
            mangle(&self.topic)
        )
    }
}

/// A ROS name token: `[A-Za-z_][A-Za-z0-9_]*`.
fn valid_token(token: &str) -> bool {
    let mut chars = token.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

/// A fully qualified ROS topic name: `/token(/token)*`.
fn valid_topic(topic: &str) -> bool {
    topic.len() <= 255 && topic.strip_prefix('/').is_some_and(|rest| rest.split('/').all(valid_token))
}

/// `rmw_zenoh`'s name mangling: `/` becomes `%`.
fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Time {
    /// Seconds since the Unix epoch.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

impl Time {
    /// The time `unix_ns` nanoseconds after the Unix epoch (seconds saturate at `i32::MAX`,
    /// the message's range, in 2038).
    pub fn from_unix_ns(unix_ns: u64) -> Self {
        let sec = (unix_ns / 1_000_000_000).min(i32::MAX as u64) as i32;
        Self { sec, nanosec: (unix_ns % 1_000_000_000) as u32 }
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// Coordinate frame.
    pub frame_id: String,
}

/// `geometry_msgs/msg/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Point {
    /// x \[m\].
    pub x: f64,
    /// y \[m\].
    pub y: f64,
    /// z \[m\].
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position.
    pub position: Point,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `nav_msgs/msg/MapMetaData`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapMetaData {
    /// When the map was loaded (here: built).
    pub map_load_time: Time,
    /// Cell edge \[m\].
    pub resolution: f32,
    /// Cells in x.
    pub width: u32,
    /// Cells in y.
    pub height: u32,
    /// The pose of cell (0, 0)'s lower-left corner in `frame_id`.
    pub origin: Pose,
}

/// `nav_msgs/msg/OccupancyGrid`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OccupancyGrid {
    /// Stamp and frame.
    pub header: Header,
    /// Geometry.
    pub info: MapMetaData,
    /// Row-major cells from the origin: 0..=100 occupancy, −1 unknown.
    pub data: Vec<i8>,
}

/// The ROS cell value of quantized log-odds `q` (`map_server`'s `trinary` reading of our PGM).
pub fn cell_value(q: i8) -> i8 {
    if q >= grid_render::OCCUPIED_MIN_Q {
        CELL_OCCUPIED
    } else if q <= grid_render::FREE_MAX_Q {
        CELL_FREE
    } else {
        CELL_UNKNOWN
    }
}

/// The merged grid of `grid` as an `OccupancyGrid` stamped `unix_ns`; `Err` when there is no
/// grid yet or it is larger than [`grid_render::MAX_GRID_PIXELS`].
pub fn occupancy_grid(
    grid: &GridSnapshot,
    frame_id: &str,
    unix_ns: u64,
) -> Result<OccupancyGrid, RenderError> {
    let plan = Plan::new(grid, &GridQuery::default())?;
    let stamp = Time::from_unix_ns(unix_ns);
    let [x, y] = plan.origin_m();
    let cells = plan.classified(RowOrder::BottomFirst, CELL_UNKNOWN as u8, |q| cell_value(q) as u8);
    Ok(OccupancyGrid {
        header: Header { stamp, frame_id: frame_id.to_owned() },
        info: MapMetaData {
            map_load_time: stamp,
            resolution: plan.resolution_m() as f32,
            // Both at most MAX_GRID_PIXELS.
            width: plan.width() as u32,
            height: plan.height() as u32,
            origin: Pose {
                position: Point { x, y, z: 0.0 },
                orientation: Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 },
            },
        },
        data: cells.into_iter().map(|v| v as i8).collect(),
    })
}

/// `message` in CDR little-endian with its encapsulation header, as `rmw_zenoh` sends it.
pub fn encode_cdr(message: &OccupancyGrid) -> Vec<u8> {
    // Serializing plain structs of numbers, a string and a vector into memory cannot fail.
    cdr::serialize::<_, _, cdr::CdrLe>(message, cdr::Infinite).expect("CDR of an OccupancyGrid")
}

/// The attachment of sample `sequence_number` sent at `unix_ns` by the publisher `gid`.
pub fn attachment(sequence_number: i64, unix_ns: u64, gid: [u8; 16]) -> Vec<u8> {
    let mut out = Vec::with_capacity(32);
    out.extend_from_slice(&sequence_number.to_le_bytes());
    out.extend_from_slice(&(unix_ns.min(i64::MAX as u64) as i64).to_le_bytes());
    out.extend_from_slice(&gid);
    out
}

/// A publisher GID for this server instance: the instance id and the entity id. `rmw_zenoh`
/// derives its GIDs from a hash of the liveliness token; subscribers only compare them, so
/// any value unique to the publisher serves.
pub fn publisher_gid(instance_id: u64, entity_id: u64) -> [u8; 16] {
    let mut gid = [0u8; 16];
    gid[..8].copy_from_slice(&instance_id.to_le_bytes());
    gid[8..].copy_from_slice(&entity_id.to_le_bytes());
    gid
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::grid::GridStore;
    use fleetmap_proto::{GRID_TILE_CELL_COUNT, GRID_TILE_CELLS};

    /// A store with robot 0's tiles `(x, y, cells)` at 50 mm.
    fn snapshot(tiles: &[(i32, i32, [i8; GRID_TILE_CELL_COUNT])]) -> std::sync::Arc<GridSnapshot> {
        let mut store = GridStore::new(Some(50));
        for (i, &(x, y, cells)) in tiles.iter().enumerate() {
            store.apply_tile(0, "r1", (x, y), (1, i as u64), cells);
        }
        store.snapshot()
    }

    #[test]
    fn the_type_hash_is_the_sha256_of_the_type_description() {
        // REP 2011: the hash covers the type description as JSON with ", " and ": "
        // separators, fields without default values, referenced types sorted by name. Field
        // type ids from type_description_interfaces/FieldType: nested 1, int8 2, int32 6,
        // uint32 7, float32 10, float64 11, string 17; an unbounded sequence adds 144.
        let field = |name: &str, id: u32, nested: &str| {
            format!(
                "{{\"name\": \"{name}\", \"type\": {{\"type_id\": {id}, \"capacity\": 0, \
                 \"string_capacity\": 0, \"nested_type_name\": \"{nested}\"}}}}"
            )
        };
        let description = |name: &str, fields: Vec<String>| {
            format!("{{\"type_name\": \"{name}\", \"fields\": [{}]}}", fields.join(", "))
        };
        let doubles = |names: &[&str]| names.iter().map(|n| field(n, 11, "")).collect::<Vec<_>>();
        let root = description(
            "nav_msgs/msg/OccupancyGrid",
            vec![
                field("header", 1, "std_msgs/msg/Header"),
                field("info", 1, "nav_msgs/msg/MapMetaData"),
                field("data", 2 + 144, ""),
            ],
        );
        let referenced = [
            description("builtin_interfaces/msg/Time", vec![field("sec", 6, ""), field("nanosec", 7, "")]),
            description("geometry_msgs/msg/Point", doubles(&["x", "y", "z"])),
            description(
                "geometry_msgs/msg/Pose",
                vec![
                    field("position", 1, "geometry_msgs/msg/Point"),
                    field("orientation", 1, "geometry_msgs/msg/Quaternion"),
                ],
            ),
            description("geometry_msgs/msg/Quaternion", doubles(&["x", "y", "z", "w"])),
            description(
                "nav_msgs/msg/MapMetaData",
                vec![
                    field("map_load_time", 1, "builtin_interfaces/msg/Time"),
                    field("resolution", 10, ""),
                    field("width", 7, ""),
                    field("height", 7, ""),
                    field("origin", 1, "geometry_msgs/msg/Pose"),
                ],
            ),
            description(
                "std_msgs/msg/Header",
                vec![field("stamp", 1, "builtin_interfaces/msg/Time"), field("frame_id", 17, "")],
            ),
        ];
        let json = format!(
            "{{\"type_description\": {root}, \"referenced_type_descriptions\": [{}]}}",
            referenced.join(", ")
        );
        use sha2::Digest;
        let hash: String = sha2::Sha256::digest(json.as_bytes()).iter().map(|b| format!("{b:02x}")).collect();
        assert_eq!(format!("RIHS01_{hash}"), OCCUPANCY_GRID_TYPE_HASH);
    }

    #[test]
    fn a_one_tile_grid_encodes_to_the_cdr_layout_byte_for_byte() {
        let mut cells = [0i8; GRID_TILE_CELL_COUNT];
        cells[0] = 40; // cell (0, 0): occupied
        cells[1] = -40; // cell (1, 0): free
        cells[GRID_TILE_CELLS] = 5; // cell (0, 1): unknown (p between the thresholds)
        let grid = snapshot(&[(-1, 2, cells)]);
        let message = occupancy_grid(&grid, "map", 1_700_000_000_123_456_789).unwrap();
        let bytes = encode_cdr(&message);

        // Hand-laid CDR (OMG CDR 1.0 little-endian, XCDR1): encapsulation `00 01 00 00`, then
        // every primitive aligned to its size from the start of the body.
        let mut expected = vec![0x00, 0x01, 0x00, 0x00];
        let (sec, nanosec) = (1_700_000_000i32, 123_456_789u32);
        expected.extend(sec.to_le_bytes()); // header.stamp.sec @0
        expected.extend(nanosec.to_le_bytes()); // header.stamp.nanosec @4
        expected.extend(4u32.to_le_bytes()); // frame_id length with the NUL @8
        expected.extend(b"map\0"); // @12
        expected.extend(sec.to_le_bytes()); // info.map_load_time @16
        expected.extend(nanosec.to_le_bytes());
        expected.extend(0.05f32.to_le_bytes()); // resolution @24
        expected.extend(32u32.to_le_bytes()); // width @28
        expected.extend(32u32.to_le_bytes()); // height @32
        expected.extend([0; 4]); // padding to 8 @36
        for v in [-1.6f64, 3.2, 0.0, 0.0, 0.0, 0.0, 1.0] {
            expected.extend(v.to_le_bytes()); // origin position, orientation @40..96
        }
        expected.extend(1024u32.to_le_bytes()); // data length @96
        let mut data = vec![CELL_UNKNOWN as u8; 1024];
        data[0] = CELL_OCCUPIED as u8;
        data[1] = CELL_FREE as u8;
        expected.extend(&data);
        assert_eq!(bytes.len(), expected.len());
        assert_eq!(bytes, expected);

        let decoded: OccupancyGrid = cdr::deserialize(&bytes).unwrap();
        assert_eq!(decoded, message);
    }

    #[test]
    fn rows_start_at_the_origin_and_span_every_tile() {
        let (mut low, mut high) = ([0i8; GRID_TILE_CELL_COUNT], [0i8; GRID_TILE_CELL_COUNT]);
        low[GRID_TILE_CELLS * 31 + 31] = 100; // top-right cell of tile (0, 0)
        high[0] = 100; // bottom-left cell of tile (1, 1)
        let grid = snapshot(&[(0, 0, low), (1, 1, high)]);
        let message = occupancy_grid(&grid, "map", 0).unwrap();
        assert_eq!((message.info.width, message.info.height), (64, 64));
        assert_eq!(message.info.origin.position, Point { x: 0.0, y: 0.0, z: 0.0 });
        let occupied: Vec<usize> =
            message.data.iter().enumerate().filter(|&(_, &v)| v == CELL_OCCUPIED).map(|(i, _)| i).collect();
        // Row-major from the smallest y: cell (31, 31) and cell (32, 32) of a 64-wide grid.
        assert_eq!(occupied, vec![31 * 64 + 31, 32 * 64 + 32]);
        // Cells of the two missing tiles are unknown.
        assert_eq!(message.data[40], CELL_UNKNOWN);
    }

    #[test]
    fn cell_values_follow_map_server_trinary_thresholds() {
        assert_eq!(cell_value(grid_render::OCCUPIED_MIN_Q), CELL_OCCUPIED);
        assert_eq!(cell_value(grid_render::OCCUPIED_MIN_Q - 1), CELL_UNKNOWN);
        assert_eq!(cell_value(0), CELL_UNKNOWN);
        assert_eq!(cell_value(grid_render::FREE_MAX_Q + 1), CELL_UNKNOWN);
        assert_eq!(cell_value(grid_render::FREE_MAX_Q), CELL_FREE);
        assert_eq!(cell_value(i8::MIN), CELL_FREE);
        assert_eq!(cell_value(i8::MAX), CELL_OCCUPIED);
    }

    #[test]
    fn an_empty_grid_is_not_published() {
        assert!(matches!(occupancy_grid(&GridSnapshot::default(), "map", 0), Err(RenderError::EmptyGrid)));
    }

    #[test]
    fn keys_and_tokens_follow_rmw_zenoh() {
        let config = Ros2Config { domain_id: 7, topic: "/fleet/map".into(), ..Ros2Config::default() };
        assert_eq!(
            config.topic_key(),
            format!("7/fleet/map/nav_msgs::msg::dds_::OccupancyGrid_/{OCCUPANCY_GRID_TYPE_HASH}")
        );
        assert_eq!(config.node_token("abc"), "@ros2_lv/7/abc/0/0/NN/%/%/fleetmap_server");
        assert_eq!(
            config.publisher_token("abc"),
            format!(
                "@ros2_lv/7/abc/0/1/MP/%/%/fleetmap_server/%fleet%map/nav_msgs::msg::dds_::OccupancyGrid_/\
                 {OCCUPANCY_GRID_TYPE_HASH}/::,1:,:,:,,"
            )
        );
        for key in [config.topic_key(), config.node_token("abc"), config.publisher_token("abc")] {
            assert!(zenoh::key_expr::KeyExpr::try_from(key.clone()).is_ok(), "{key}");
        }
    }

    #[test]
    fn the_attachment_is_sequence_timestamp_and_gid() {
        let gid = publisher_gid(0x0102, 1);
        let bytes = attachment(5, 9, gid);
        assert_eq!(bytes.len(), 32);
        assert_eq!(bytes[..8], 5i64.to_le_bytes());
        assert_eq!(bytes[8..16], 9i64.to_le_bytes());
        assert_eq!(bytes[16..], gid);
        assert_ne!(publisher_gid(0x0102, 1), publisher_gid(0x0102, 2));
    }

    #[test]
    fn bad_configuration_names_the_field() {
        let bad = |f: fn(&mut Ros2Config)| {
            let mut config = Ros2Config::default();
            f(&mut config);
            config.validate().unwrap_err()
        };
        assert!(Ros2Config::default().validate().is_ok());
        assert!(bad(|c| c.domain_id = 233).contains("domain_id"));
        assert!(bad(|c| c.topic = "map".into()).contains("ros2.topic"));
        assert!(bad(|c| c.topic = "/a//b".into()).contains("ros2.topic"));
        assert!(bad(|c| c.topic = "/1map".into()).contains("ros2.topic"));
        assert!(bad(|c| c.node_name = "fleet map".into()).contains("node_name"));
        assert!(bad(|c| c.frame_id = String::new()).contains("frame_id"));
        assert!(bad(|c| c.interval_ms = 0).contains("interval_ms"));
        assert!(bad(|c| c.republish_s = f64::NAN).contains("republish_s"));
    }
}
