//! The HTTP API through `tower::ServiceExt::oneshot`, without a socket.

mod common;

use std::sync::Arc;

use arc_swap::ArcSwap;
use axum::body::Body;
use axum::http::{Request, StatusCode, header};
use common::{entry, envelope, get, json, msg};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::{AppState, MapVersion, app};
use tower::ServiceExt;

/// A state whose current version holds two robots and two landmarks, plus its core.
fn state() -> (AppState, ServerCore) {
    let mut core = ServerCore::new(CoreConfig { instance_id: 0xabc, ..CoreConfig::default() });
    for (robot, seq, entries) in [
        ("r1", 0, vec![entry(1, 4.0, [1.0, 2.0]), entry(2, 1.0, [5.0, 5.0])]),
        ("r2", 3, vec![entry(1, 4.0, [3.0, 2.0])]),
    ] {
        let m = msg(&envelope(robot, 1, seq, entries));
        core.handle_message(0.5, &m.robot, &m.bytes).unwrap();
    }
    core.handle_message(0.6, "r3", b"junk").unwrap_err();
    let version = core.snapshot(1.0).unwrap();
    (AppState::new(Arc::new(ArcSwap::from_pointee(version))), core)
}

#[tokio::test]
async fn health() {
    let (state, _) = state();
    let (status, headers, body) = get(&state, "/api/v1/health", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    assert_eq!(json(&body), serde_json::json!({"status": "ok"}));
}

#[tokio::test]
async fn map_with_etag_and_304() {
    let (state, _) = state();
    let (status, headers, body) = get(&state, "/api/v1/map", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    let etag = headers[header::ETAG].to_str().unwrap().to_owned();
    assert_eq!(etag, "\"abc-1\"");
    let map = json(&body);
    assert_eq!(map["version"], 1);
    assert_eq!(map["frame"], "world");
    // Landmark 1: two robots, Λ = diag(8, 8), η = (16, 16) ⇒ (2, 2).
    assert_eq!(
        map["landmarks"][0],
        serde_json::json!({"id": "1", "x": 2.0, "y": 2.0, "cov": [0.125, 0.0, 0.125]})
    );
    assert_eq!(map["landmarks"][1]["id"], "2");
    assert_eq!(map["landmarks"].as_array().unwrap().len(), 2);
    assert_eq!(
        map["robots"],
        serde_json::json!([
            {"id": "r1", "pose": [0.0, 1.0, 0.1], "aligned": true, "last_seq": 0, "messages": 1},
            {"id": "r2", "pose": [3.0, 1.0, 0.1], "aligned": true, "last_seq": 3, "messages": 1},
        ])
    );

    // Conditional requests.
    for tag in [etag.as_str(), "\"other\", \"abc-1\"", "*", "W/\"abc-1\""] {
        let (status, headers, body) = get(&state, "/api/v1/map", &[(header::IF_NONE_MATCH, tag)]).await;
        assert_eq!(status, StatusCode::NOT_MODIFIED, "If-None-Match: {tag}");
        assert_eq!(headers[header::ETAG], etag.as_str());
        assert!(body.is_empty());
    }
    let (status, _, _) = get(&state, "/api/v1/map", &[(header::IF_NONE_MATCH, "\"abc-0\"")]).await;
    assert_eq!(status, StatusCode::OK);

    // A new version gets a new ETag; the old one no longer matches.
    let mut core = ServerCore::new(CoreConfig { instance_id: 0xabc, ..CoreConfig::default() });
    let m = msg(&envelope("r9", 1, 0, vec![]));
    core.handle_message(0.0, &m.robot, &m.bytes).unwrap();
    core.build_version(0.0);
    state.map.store(Arc::new(core.build_version(0.0)));
    let (status, headers, _) = get(&state, "/api/v1/map", &[(header::IF_NONE_MATCH, &etag)]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::ETAG], "\"abc-2\"");
}

#[tokio::test]
async fn empty_map_before_any_message() {
    let state = AppState::new(Arc::new(ArcSwap::from_pointee(MapVersion::empty(1))));
    let (status, _, body) = get(&state, "/api/v1/map", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(
        json(&body),
        serde_json::json!({"version": 0, "frame": "world", "landmarks": [], "robots": []})
    );
}

#[tokio::test]
async fn robot_status_and_404() {
    let (state, _) = state();
    let (status, _, body) = get(&state, "/api/v1/robots/r2", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let r = json(&body);
    assert_eq!(r["id"], "r2");
    assert_eq!(r["epoch"], 1);
    assert_eq!(r["last_seq"], 3);
    assert_eq!(r["messages"], 1);
    assert_eq!(r["rejected"], 0);
    assert_eq!(r["landmarks_contributed"], 1);
    assert_eq!(r["pose"], serde_json::json!([3.0, 1.0, 0.1]));
    assert!(r["bytes"].as_u64().unwrap() > 50);
    assert!(r["last_message_age_s"].as_f64().unwrap() >= 0.0);

    // A robot seen only through rejected messages.
    let (status, _, body) = get(&state, "/api/v1/robots/r3", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let r = json(&body);
    assert_eq!((r["messages"].as_u64(), r["rejected"].as_u64()), (Some(0), Some(1)));
    assert!(r["last_message_age_s"].is_null());

    let (status, headers, body) = get(&state, "/api/v1/robots/nobody", &[]).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    assert_eq!(json(&body), serde_json::json!({"error": "unknown robot \"nobody\""}));
}

#[tokio::test]
async fn unknown_routes_and_methods_are_json_errors() {
    let (state, _) = state();
    for uri in ["/viewer", "/api/v2/map", "/api/v1/robots", "/api/v1/map/extra"] {
        let (status, _, body) = get(&state, uri, &[]).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
        assert!(json(&body)["error"].as_str().unwrap().contains("no route"), "{uri}");
    }
    // A write is an admin request (see `http_security`): with the admin token it reaches the
    // router, which has no POST on this path.
    let admin = "0123456789abcdef0123456789abcdef";
    let security = fleetmap_server::http_security::HttpSecurityConfig {
        admin_token: Some(admin.into()),
        ..Default::default()
    };
    let state = state.with_security(fleetmap_server::http_security::HttpSecurity::new(&security));
    let request = Request::builder()
        .method("POST")
        .uri("/api/v1/map")
        .header(header::AUTHORIZATION, format!("Bearer {admin}"))
        .body(Body::empty())
        .unwrap();
    let response = app(state).oneshot(request).await.unwrap();
    assert_eq!(response.status(), StatusCode::METHOD_NOT_ALLOWED);
    let body = axum::body::to_bytes(response.into_body(), 1 << 16).await.unwrap();
    assert!(json(&body)["error"].as_str().unwrap().contains("POST"));
}

#[tokio::test]
async fn stats() {
    let (state, _) = state();
    let (status, _, body) = get(&state, "/api/v1/stats", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let s = json(&body);
    assert_eq!(s["robots"], 2);
    assert_eq!(s["landmarks"], 2);
    assert_eq!(s["core"]["accepted"], 2);
    assert_eq!(s["core"]["rejected"], 1);
}

// ---------------------------------------------------------------------------------------------
// The occupancy grid.

/// A tiny hand-made grid at 5 cm: r1 holds tile (0, 0), r2 tile (−1, −1) (see
/// `grid_pgm_and_yaml_are_byte_exact` for the cells near the origin).
fn grid_core() -> ServerCore {
    use fleetmap_proto::grid::cell_index;
    let mut r1 = [0i8; fleetmap_proto::GRID_TILE_CELL_COUNT];
    r1[cell_index(0, 0)] = 40; // occupied
    r1[cell_index(1, 0)] = -40; // free
    r1[cell_index(0, 1)] = -40; // free
    r1[cell_index(1, 1)] = 5; // observed, but unknown
    r1[cell_index(5, 31)] = 40; // the top row of the map
    let mut r2 = [-40i8; fleetmap_proto::GRID_TILE_CELL_COUNT];
    r2[cell_index(31, 31)] = 40;
    let mut core = ServerCore::new(CoreConfig { instance_id: 0xabc, ..CoreConfig::default() });
    for (robot, tile) in [
        ("r1", fleetmap_proto::TileEntry::from_cells(0, 0, 1, &r1)),
        ("r2", fleetmap_proto::TileEntry::from_cells(-1, -1, 1, &r2)),
    ] {
        let m = msg(&common::grid_envelope(robot, 1, 0, 50, vec![tile]));
        core.handle_message(0.5, &m.robot, &m.bytes).unwrap();
    }
    core
}

fn grid_state() -> AppState {
    let mut core = grid_core();
    AppState::new(Arc::new(ArcSwap::from_pointee(core.build_version(1.0))))
}

/// The 4 × 4 cells around the origin, `x0=-0.1&y0=-0.1&x1=0.1&y1=0.1`, first row at y = 1.
const AROUND_ORIGIN: [u8; 16] = [
    205, 205, 254, 205, // y cell 1: no tile (−1, 0); r1's (0, 1) free; (1, 1) unknown
    205, 205, 0, 254, // y cell 0: no tile; r1's (0, 0) occupied, (1, 0) free
    254, 0, 205, 205, // y cell −1: r2's (30, 31) free, (31, 31) occupied; no tile (0, −1)
    254, 254, 205, 205, // y cell −2: r2's free cells; no tile
];

const REGION: &str = "x0=-0.1&y0=-0.1&x1=0.1&y1=0.1";

#[tokio::test]
async fn grid_pgm_and_yaml_are_byte_exact() {
    let state = grid_state();
    let (status, headers, body) = get(&state, &format!("/api/v1/grid.pgm?{REGION}"), &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "image/x-portable-graymap");
    let mut expected = b"P5\n4 4\n255\n".to_vec();
    expected.extend_from_slice(&AROUND_ORIGIN);
    assert_eq!(body, expected);

    let (status, headers, body) = get(&state, &format!("/api/v1/grid.yaml?{REGION}"), &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/yaml");
    assert_eq!(
        String::from_utf8(body).unwrap(),
        "image: grid.pgm\nmode: trinary\nresolution: 0.05\norigin: [-0.1, -0.1, 0.0]\nnegate: 0\n\
         occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    );

    // The whole grid: tiles (−1, −1)..=(0, 0), 64 × 64 cells from (−1.6, −1.6).
    let (_, _, body) = get(&state, "/api/v1/grid.pgm", &[]).await;
    let header_len = b"P5\n64 64\n255\n".len();
    assert_eq!(&body[..header_len], b"P5\n64 64\n255\n");
    let pixels = &body[header_len..];
    assert_eq!(pixels.len(), 64 * 64);
    // The first row is the largest y: r1's cell (5, 31) is at column 32 + 5.
    let first_row = &pixels[..64];
    assert_eq!(first_row.iter().position(|&p| p == 0), Some(37));
    assert!(first_row.iter().enumerate().all(|(i, &p)| p == if i == 37 { 0 } else { 205 }));
    // The last row is the smallest y: r2's free cells on the left, no tile on the right.
    let last_row = &pixels[63 * 64..];
    assert_eq!((last_row[0], last_row[31], last_row[32], last_row[63]), (254, 254, 205, 205));
    let (_, _, body) = get(&state, "/api/v1/grid.yaml", &[]).await;
    assert!(String::from_utf8(body).unwrap().contains("\norigin: [-1.6, -1.6, 0.0]\n"));

    // One robot's layer.
    let (status, _, body) = get(&state, "/api/v1/grid.yaml?robot=r1", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert!(String::from_utf8(body).unwrap().contains("\norigin: [0.0, 0.0, 0.0]\n"));
    let (_, _, body) = get(&state, &format!("/api/v1/grid.pgm?robot=r2&{REGION}"), &[]).await;
    assert_eq!(&body[11..], [205, 205, 205, 205, 205, 205, 205, 205, 254, 0, 205, 205, 254, 254, 205, 205]);
}

fn decode_png(body: &[u8]) -> (png::OutputInfo, Vec<u8>) {
    let mut reader = png::Decoder::new(std::io::Cursor::new(body)).read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut pixels).unwrap();
    pixels.truncate(info.buffer_size());
    (info, pixels)
}

#[tokio::test]
async fn grid_png_decodes_to_the_expected_pixels() {
    let state = grid_state();
    let (status, headers, body) = get(&state, &format!("/api/v1/grid.png?{REGION}"), &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "image/png");
    let (info, pixels) = decode_png(&body);
    assert_eq!((info.width, info.height), (4, 4));
    assert_eq!((info.color_type, info.bit_depth), (png::ColorType::Grayscale, png::BitDepth::Eight));
    assert_eq!(pixels, AROUND_ORIGIN);

    // The whole grid, and a region reaching beyond it (unknown there).
    let (_, _, body) = get(&state, "/api/v1/grid.png", &[]).await;
    let (info, pixels) = decode_png(&body);
    assert_eq!((info.width, info.height), (64, 64));
    assert_eq!(pixels.iter().filter(|&&p| p == 0).count(), 3);
    let (_, _, body) = get(&state, "/api/v1/grid.png?x0=-0.1&y0=1.5&x1=0.4&y1=2.0", &[]).await;
    let (info, pixels) = decode_png(&body);
    assert_eq!((info.width, info.height), (10, 10));
    // Rows: y cells 39..30; the map ends at y cell 31 (row 8); (5, 31) is at column 2 + 5.
    assert!(pixels[..8 * 10].iter().all(|&p| p == 205));
    assert_eq!(pixels[8 * 10 + 7], 0);
}

/// `"abc-c<16 hex digits>-<rest>"`: the rest, after checking the shape.
fn etag_rest(etag: &str) -> &str {
    let rest = etag.strip_prefix("\"abc-c").unwrap_or_else(|| panic!("{etag}"));
    assert!(rest[..16].chars().all(|c| c.is_ascii_hexdigit()), "{etag}");
    &rest[16..]
}

#[tokio::test]
async fn grid_etags_follow_the_region_content_and_the_query() {
    let mut core = grid_core();
    let state = AppState::new(Arc::new(ArcSwap::from_pointee(core.build_version(1.0))));
    let (_, headers, png) = get(&state, &format!("/api/v1/grid.png?{REGION}"), &[]).await;
    let etag = headers[header::ETAG].to_str().unwrap().to_owned();
    assert_eq!(etag_rest(&etag), "-png-merged--2_-2_2_2\"");
    assert_eq!(headers[header::CACHE_CONTROL], "no-cache");
    let w_etag = format!("\"x\", W/{etag}");
    for tag in [etag.as_str(), "*", w_etag.as_str()] {
        let (status, headers, body) =
            get(&state, &format!("/api/v1/grid.png?{REGION}"), &[(header::IF_NONE_MATCH, tag)]).await;
        assert_eq!(status, StatusCode::NOT_MODIFIED, "If-None-Match: {tag}");
        assert_eq!(headers[header::ETAG], etag.as_str());
        assert!(body.is_empty());
    }
    // The same cells asked for in other words: same ETag.
    let (status, _, _) = get(
        &state,
        "/api/v1/grid.png?y1=0.08&x1=0.100&y0=-0.06&x0=-0.1000",
        &[(header::IF_NONE_MATCH, &etag)],
    )
    .await;
    assert_eq!(status, StatusCode::NOT_MODIFIED);
    // Another format, layer or region: another ETag.
    for (uri, expected) in [
        (format!("/api/v1/grid.pgm?{REGION}"), "-pgm-merged--2_-2_2_2\""),
        (format!("/api/v1/grid.yaml?{REGION}"), "-yaml-merged--2_-2_2_2\""),
        (format!("/api/v1/grid.png?robot=r1&{REGION}"), "-png-robot.r1--2_-2_2_2\""),
        ("/api/v1/grid.png".to_owned(), "-png-merged--32_-32_32_32\""),
    ] {
        let (status, headers, _) = get(&state, &uri, &[(header::IF_NONE_MATCH, &etag)]).await;
        assert_eq!(
            (status, etag_rest(headers[header::ETAG].to_str().unwrap())),
            (StatusCode::OK, expected),
            "{uri}"
        );
    }

    // A landmark message makes a new map version but not a new grid version.
    let m = msg(&envelope("r1", 1, 1, vec![entry(1, 4.0, [1.0, 2.0])]));
    core.handle_message(2.0, &m.robot, &m.bytes).unwrap();
    state.map.store(Arc::new(core.build_version(2.0)));
    let (status, _, _) =
        get(&state, &format!("/api/v1/grid.png?{REGION}"), &[(header::IF_NONE_MATCH, &etag)]).await;
    assert_eq!(status, StatusCode::NOT_MODIFIED);
    // A tile outside the region makes a new grid version, but the region's image is the same.
    let m = msg(&common::grid_envelope("r2", 1, 1, 50, vec![common::uniform_tile(5, 5, 1, 50)]));
    core.handle_message(3.0, &m.robot, &m.bytes).unwrap();
    state.map.store(Arc::new(core.build_version(3.0)));
    let (status, _, _) =
        get(&state, &format!("/api/v1/grid.png?{REGION}"), &[(header::IF_NONE_MATCH, &etag)]).await;
    assert_eq!(status, StatusCode::NOT_MODIFIED);
    // A tile inside it changes the image and the ETag.
    let m = msg(&common::grid_envelope("r2", 1, 2, 50, vec![common::uniform_tile(0, 0, 1, 50)]));
    core.handle_message(4.0, &m.robot, &m.bytes).unwrap();
    state.map.store(Arc::new(core.build_version(4.0)));
    let (status, headers, changed) =
        get(&state, &format!("/api/v1/grid.png?{REGION}"), &[(header::IF_NONE_MATCH, &etag)]).await;
    assert_eq!(status, StatusCode::OK);
    assert_ne!(headers[header::ETAG], etag.as_str());
    assert_eq!(etag_rest(headers[header::ETAG].to_str().unwrap()), "-png-merged--2_-2_2_2\"");
    assert_ne!(changed, png);
}

#[tokio::test]
async fn rendered_images_are_cached_by_etag_and_served_identically() {
    let state = grid_state();
    assert!(state.renders.is_empty());
    let (_, headers, first) = get(&state, &format!("/api/v1/grid.png?{REGION}"), &[]).await;
    assert_eq!(state.renders.len(), 1);
    let etag = headers[header::ETAG].to_str().unwrap().to_owned();
    assert_eq!(state.renders.get(&etag).as_deref(), Some(&first[..]));
    let (_, headers, second) = get(&state, &format!("/api/v1/grid.png?{REGION}"), &[]).await;
    assert_eq!((headers[header::ETAG].to_str().unwrap(), &second), (etag.as_str(), &first));
    assert_eq!(state.renders.len(), 1);
    // The whole grid is a second entry.
    get(&state, "/api/v1/grid.png", &[]).await;
    assert_eq!(state.renders.len(), 2);
}

#[tokio::test]
async fn grid_parameter_errors_are_400s_naming_the_parameter() {
    let state = grid_state();
    for (query, parameter, message) in [
        ("x0=1&y0=0&x1=1&y1=1", "x1", "x1 (1) must be greater than x0 (1)"),
        ("x0=0&y0=2&x1=1&y1=1", "y1", "y1 (1) must be greater than y0 (2)"),
        ("x0=0&y0=0&x1=1", "y1", "y1 is missing: a region needs all of x0, y0, x1, y1 (or none)"),
        ("x0=abc&y0=0&x1=1&y1=1", "x0", "x0 must be a coordinate in metres within ±1000000, got \"abc\""),
        ("y0=1e7", "y0", "y0 must be a coordinate in metres within ±1000000, got \"1e7\""),
        ("robot=a%2Fb", "robot", "robot \"a/b\" is not a robot id (1..=64 bytes of [A-Za-z0-9_-])"),
        ("scale=2", "scale", "unknown parameter \"scale\" (expected robot, x0, y0, x1, y1)"),
        ("x0=0&x0=1", "x0", "parameter \"x0\" is given more than once"),
        (
            "x0=-500&y0=-500&x1=500&y1=500",
            "x0,y0,x1,y1",
            "the region is 20000×20000 pixels, more than the 33554432 allowed: ask for a smaller region",
        ),
    ] {
        for format in ["png", "pgm", "yaml"] {
            let (status, headers, body) = get(&state, &format!("/api/v1/grid.{format}?{query}"), &[]).await;
            assert_eq!(status, StatusCode::BAD_REQUEST, "{format}?{query}");
            assert_eq!(headers[header::CONTENT_TYPE], "application/json");
            assert_eq!(json(&body), serde_json::json!({"error": message, "parameter": parameter}), "{query}");
        }
    }
}

#[tokio::test]
async fn empty_grid_is_404_and_meta_has_no_tiles() {
    let state = AppState::new(Arc::new(ArcSwap::from_pointee(MapVersion::empty(1))));
    for uri in
        ["/api/v1/grid.png", "/api/v1/grid.pgm", "/api/v1/grid.yaml", &format!("/api/v1/grid.png?{REGION}")]
    {
        let (status, headers, body) = get(&state, uri, &[]).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
        assert_eq!(headers[header::CONTENT_TYPE], "application/json");
        assert_eq!(
            json(&body),
            serde_json::json!({"error": "the grid is empty: no robot has sent grid tiles yet"})
        );
    }
    let (status, _, body) = get(&state, "/api/v1/grid/meta", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(
        json(&body),
        serde_json::json!({
            "version": 0, "frame": "world", "resolution_m": null, "tile_cells": 32, "tile_size_m": null,
            "bounds_m": null, "size_px": null, "tiles": 0, "robots": [],
        })
    );
    // A robot without tiles, in a grid that has some.
    let state = grid_state();
    let (status, _, body) = get(&state, "/api/v1/grid.png?robot=r9", &[]).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(json(&body)["error"], "robot \"r9\" has no grid tiles");
}

#[tokio::test]
async fn grid_meta() {
    let state = grid_state();
    let (status, headers, body) = get(&state, "/api/v1/grid/meta", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    assert_eq!(
        json(&body),
        serde_json::json!({
            "version": 1, "frame": "world", "resolution_m": 0.05, "tile_cells": 32, "tile_size_m": 1.6,
            "bounds_m": {"x0": -1.6, "y0": -1.6, "x1": 1.6, "y1": 1.6}, "size_px": [64, 64], "tiles": 2,
            "robots": [
                {"id": "r1", "tiles": 1, "tiles_total": 1, "stale_tiles": 0},
                {"id": "r2", "tiles": 1, "tiles_total": 1, "stale_tiles": 0},
            ],
        })
    );
    // The robot status reports the grid too.
    let (_, _, body) = get(&state, "/api/v1/robots/r1", &[]).await;
    let r = json(&body);
    assert_eq!((r["grid_tiles"].as_u64(), r["grid_tiles_total"].as_u64()), (Some(1), Some(1)));
    assert_eq!(r["rejected_by_reason"], serde_json::json!({}));
}
