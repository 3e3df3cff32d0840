//! The v1 API's query endpoints, exports, deltas, metrics, conditional requests and gzip,
//! through `tower::ServiceExt::oneshot` (no socket).

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::io::Read;
use std::sync::Arc;

use arc_swap::ArcSwap;
use axum::http::{StatusCode, header};
use common::{entry, envelope, get, json, msg, retraction};
use fleetmap_server::AppState;
use fleetmap_server::core::{CoreConfig, ServerCore};
use rand::{Rng, SeedableRng};

fn apply(core: &mut ServerCore, now_s: f64, envelope: &fleetmap_proto::Envelope) {
    let m = msg(envelope);
    core.handle_message(now_s, &m.robot, &m.bytes).unwrap();
}

/// Robots r1 (moving along x, landmarks 1..=30 on a line), r2 (landmark 1), and a grid tile.
fn state() -> (AppState, ServerCore) {
    let mut core = ServerCore::new(CoreConfig { instance_id: 0xabc, ..CoreConfig::default() });
    for seq in 0..3 {
        let entries = (1..=15).map(|i| entry(i + 15 * (seq % 2) as u32, 4.0, [f64::from(i), 2.0])).collect();
        apply(&mut core, 0.5, &envelope("r1", 1, seq, entries));
    }
    apply(&mut core, 0.6, &envelope("r2", 1, 0, vec![entry(1, 4.0, [3.0, 2.0])]));
    let tile = common::uniform_tile(0, 0, 1, -40);
    apply(&mut core, 0.7, &common::grid_envelope("r2", 1, 1, 50, vec![tile]));
    let version = core.snapshot(1.0).unwrap();
    (AppState::new(Arc::new(ArcSwap::from_pointee(version))), core)
}

fn gunzip(body: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    flate2::read::GzDecoder::new(body).read_to_end(&mut out).unwrap();
    out
}

#[tokio::test]
async fn responses_are_gzipped_when_accepted_except_png_and_small_bodies() {
    let (state, _) = state();
    let gzip = [(header::ACCEPT_ENCODING, "gzip")];
    let (_, plain_headers, plain) = get(&state, "/api/v1/map", &[]).await;
    assert!(plain_headers.get(header::CONTENT_ENCODING).is_none());
    let (status, headers, body) = get(&state, "/api/v1/map", &gzip).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_ENCODING], "gzip");
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    assert_eq!(headers[header::ETAG], plain_headers[header::ETAG]);
    assert!(body.len() < plain.len());
    assert_eq!(gunzip(&body), plain);

    for (uri, gzipped) in [
        ("/api/v1/grid.pgm", true),
        ("/api/v1/export/landmarks.geojson", true),
        ("/metrics", true),
        ("/api/v1/grid.png", false),
        ("/api/v1/health", false),
    ] {
        let (status, headers, _) = get(&state, uri, &gzip).await;
        assert_eq!(status, StatusCode::OK, "{uri}");
        assert_eq!(headers.get(header::CONTENT_ENCODING).is_some(), gzipped, "{uri}");
    }
}

#[tokio::test]
async fn every_get_has_a_content_type_and_an_etag_that_answers_304() {
    let (state, _) = state();
    for (uri, content_type) in [
        ("/api/v1/health", "application/json"),
        ("/api/v1/map", "application/json"),
        ("/api/v1/map?since=0", "application/json"),
        ("/api/v1/robots/r1", "application/json"),
        ("/api/v1/robots/r1/trajectory", "application/json"),
        ("/api/v1/landmarks?bbox=0,0,5,5", "application/json"),
        ("/api/v1/alignment", "application/json"),
        ("/api/v1/grid/meta", "application/json"),
        ("/api/v1/grid.png", "image/png"),
        ("/api/v1/grid.pgm", "image/x-portable-graymap"),
        ("/api/v1/grid.yaml", "application/yaml"),
        ("/api/v1/export/landmarks.geojson", "application/geo+json"),
        ("/api/v1/export/graph.g2o", "text/plain; charset=utf-8"),
        ("/", "text/html; charset=utf-8"),
    ] {
        let (status, headers, _) = get(&state, uri, &[]).await;
        assert_eq!(status, StatusCode::OK, "{uri}");
        assert_eq!(headers[header::CONTENT_TYPE], content_type, "{uri}");
        let etag = headers[header::ETAG].to_str().unwrap().to_owned();
        let (status, headers, body) = get(&state, uri, &[(header::IF_NONE_MATCH, &etag)]).await;
        assert_eq!(status, StatusCode::NOT_MODIFIED, "{uri}");
        assert_eq!(headers[header::ETAG], etag.as_str(), "{uri}");
        assert!(body.is_empty(), "{uri}");
    }
    // `/api/v1/stats` carries the ingest counters, which move: it has an ETag all the same.
    let (_, headers, _) = get(&state, "/api/v1/stats", &[]).await;
    assert!(headers[header::ETAG].to_str().unwrap().starts_with("\"c-"));
}

#[tokio::test]
async fn bad_parameters_are_400s_naming_the_parameter_and_unknown_robots_404() {
    let (state, _) = state();
    for (uri, parameter) in [
        ("/api/v1/landmarks?bbox=0,0,1", "bbox"),
        ("/api/v1/landmarks?bbox=0,0,1e9,1", "bbox"),
        ("/api/v1/landmarks?bbox=1,0,0,1", "bbox"),
        ("/api/v1/landmarks?box=0,0,1,1", "box"),
        ("/api/v1/map?since=-1", "since"),
        ("/api/v1/map?since=1&since=2", "since"),
        ("/api/v1/map?since=1&instance=zz", "instance"),
        ("/api/v1/map?instance=abc", "instance"),
        ("/api/v1/robots/r1/trajectory?since=soon", "since"),
        ("/api/v1/robots/a.b/trajectory", "id"),
        ("/api/v1/robots/a.b", "id"),
        ("/api/v1/export/graph.g2o?format=json", "format"),
        ("/api/v1/export/landmarks.geojson?bbox=0,0,1,1", "bbox"),
        ("/metrics?x=1", "x"),
    ] {
        let (status, headers, body) = get(&state, uri, &[]).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{uri}");
        assert_eq!(headers[header::CONTENT_TYPE], "application/json", "{uri}");
        let body = json(&body);
        assert_eq!(body["parameter"], parameter, "{uri}: {body}");
        assert!(body["error"].as_str().unwrap().contains(parameter), "{uri}: {body}");
    }
    for uri in ["/api/v1/robots/nobody/trajectory", "/api/v1/robots/nobody"] {
        let (status, _, body) = get(&state, uri, &[]).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
        assert_eq!(json(&body)["error"], "unknown robot \"nobody\"");
    }
}

#[tokio::test]
async fn landmarks_in_a_bounding_box() {
    let (state, _) = state();
    let (status, _, body) = get(&state, "/api/v1/landmarks?bbox=2.5,0,5,2", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let body = json(&body);
    let ids: Vec<&str> =
        body["landmarks"].as_array().unwrap().iter().map(|l| l["id"].as_str().unwrap()).collect();
    // Landmark 1 is fused from r1 (1, 2) and r2 (3, 2): at (2, 2), outside; 3, 4, 5 and 18,
    // 19, 20 (r1's second batch, also at x = 3..5) inside.
    assert_eq!(ids, ["3", "4", "5", "18", "19", "20"]);
    assert_eq!((body["version"].as_u64(), body["truncated"].as_bool()), (Some(1), Some(false)));
    assert_eq!(body["bbox"], serde_json::json!([2.5, 0.0, 5.0, 2.0]));
    let (_, _, body) = get(&state, "/api/v1/landmarks", &[]).await;
    assert_eq!(json(&body)["landmarks"].as_array().unwrap().len(), 30);
}

#[tokio::test]
async fn trajectory_since_a_robot_time() {
    let (state, _) = state();
    let (status, _, body) = get(&state, "/api/v1/robots/r1/trajectory", &[]).await;
    assert_eq!(status, StatusCode::OK);
    let body = json(&body);
    assert_eq!(body["frame"], "world");
    // The fixtures' pose is [seq, 1, 0.1] at stamp seq × 0.5.
    assert_eq!(
        body["points"],
        serde_json::json!([[0.0, 0.0, 1.0, 0.1], [0.5, 1.0, 1.0, 0.1], [1.0, 2.0, 1.0, 0.1]])
    );
    let (_, _, body) = get(&state, "/api/v1/robots/r1/trajectory?since=0.5", &[]).await;
    assert_eq!(json(&body)["points"], serde_json::json!([[1.0, 2.0, 1.0, 0.1]]));
    assert_eq!(json(&body)["since_s"], 0.5);
}

#[tokio::test]
async fn exports_parse_as_geojson_and_g2o() {
    let (state, _) = state();
    let (_, headers, body) = get(&state, "/api/v1/export/landmarks.geojson", &[]).await;
    assert_eq!(headers[header::CONTENT_TYPE], "application/geo+json");
    let doc = json(&body);
    assert_eq!(doc["type"], "FeatureCollection");
    let features = doc["features"].as_array().unwrap();
    assert_eq!(features.len(), 30);
    assert_eq!(features[0]["geometry"], serde_json::json!({"type": "Point", "coordinates": [2.0, 2.0]}));
    assert_eq!(features[0]["properties"]["covariance"], serde_json::json!([0.125, 0.0, 0.125]));

    let (_, headers, body) = get(&state, "/api/v1/export/graph.g2o", &[]).await;
    assert_eq!(headers[header::CONTENT_TYPE], "text/plain; charset=utf-8");
    let doc = fleetmap_slam::posegraph::parse_g2o(std::str::from_utf8(&body).unwrap()).unwrap();
    // Known start poses: both frames are the world frame, fixed, with nothing to align.
    assert_eq!((doc.vertices.len(), doc.fixed.len(), doc.edges.len()), (2, 2, 0));
}

/// What a client holds after applying deltas: landmarks, robots, layers by id; tiles.
#[derive(Debug, Default, PartialEq)]
struct Replica {
    landmarks: BTreeMap<String, serde_json::Value>,
    robots: BTreeMap<String, serde_json::Value>,
    layers: BTreeMap<String, serde_json::Value>,
    tiles: BTreeSet<(i64, i64)>,
}

impl Replica {
    fn apply(&mut self, delta: &serde_json::Value) {
        if delta["full"].as_bool().unwrap() {
            *self = Self::default();
        }
        for (kind, map, key) in [
            ("landmarks", &mut self.landmarks, "id"),
            ("robots", &mut self.robots, "id"),
            ("layers", &mut self.layers, "robot"),
        ] {
            for item in delta[kind].as_array().unwrap() {
                map.insert(item[key].as_str().unwrap().to_owned(), item.clone());
            }
            for id in delta[format!("removed_{kind}")].as_array().unwrap() {
                assert!(map.remove(id.as_str().unwrap()).is_some(), "removed {kind} {id} was not held");
            }
        }
        let tile = |t: &serde_json::Value| (t["x"].as_i64().unwrap(), t["y"].as_i64().unwrap());
        self.tiles.extend(delta["tiles"].as_array().unwrap().iter().map(tile));
        for t in delta["removed_tiles"].as_array().unwrap() {
            assert!(self.tiles.remove(&tile(t)));
        }
    }

    fn of_full_map(map: &serde_json::Value, meta: &serde_json::Value, tiles: BTreeSet<(i64, i64)>) -> Self {
        let by = |kind: &str, key: &str| -> BTreeMap<String, serde_json::Value> {
            map[kind]
                .as_array()
                .map(|items| items.iter().map(|i| (i[key].as_str().unwrap().to_owned(), i.clone())).collect())
                .unwrap_or_default()
        };
        assert!(meta.is_object());
        Self {
            landmarks: by("landmarks", "id"),
            robots: by("robots", "id"),
            layers: by("layers", "robot"),
            tiles,
        }
    }
}

#[tokio::test]
async fn applying_deltas_reproduces_the_full_map() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let mut core = ServerCore::new(CoreConfig { instance_id: 0xabc, ..CoreConfig::default() });
    let state = AppState::new(Arc::new(ArcSwap::from_pointee(core.build_version(0.0))));
    let mut replica = Replica::default();
    let mut since = 0;
    let mut seqs = [0u64; 4];
    let mut tiles: BTreeSet<(i64, i64)> = BTreeSet::new();
    let mut deltas = 0;
    for step in 0..200 {
        let robot = rng.random_range(0..4usize);
        seqs[robot] += 1;
        let id = format!("r{robot}");
        // One entry per landmark (a message naming a landmark twice is invalid).
        let entries: BTreeMap<u32, _> = (0..rng.random_range(1..6))
            .map(|_| {
                let landmark = rng.random_range(0..40);
                let e = if rng.random_bool(0.15) {
                    retraction(landmark)
                } else {
                    entry(landmark, rng.random_range(1.0..5.0), [rng.random_range(-9.0..9.0), 0.5])
                };
                (landmark, e)
            })
            .collect();
        let entries: Vec<_> = entries.into_values().collect();
        apply(&mut core, step as f64, &envelope(&id, 1, seqs[robot], entries));
        if rng.random_bool(0.2) {
            seqs[robot] += 1;
            let (x, y) = (rng.random_range(-2..2), rng.random_range(-2..2));
            let tile = common::uniform_tile(x, y, seqs[robot] as u32, rng.random_range(-60..60));
            apply(&mut core, step as f64, &common::grid_envelope(&id, 1, seqs[robot], 50, vec![tile]));
            tiles.insert((i64::from(x), i64::from(y)));
        }
        if let Some(version) = core.snapshot(step as f64) {
            state.map.store(Arc::new(version));
        }
        if step % 3 != 0 {
            continue; // the client polls every few versions
        }
        let (status, headers, body) =
            get(&state, &format!("/api/v1/map?since={since}&instance=abc"), &[]).await;
        assert!(headers[header::ETAG].to_str().unwrap().contains(&format!("-since-{since}")));
        if status == StatusCode::OK {
            let delta = json(&body);
            assert_eq!(delta["since"], since);
            assert!(!delta["full"].as_bool().unwrap(), "the client is never behind the horizon here");
            replica.apply(&delta);
            since = delta["version"].as_u64().unwrap();
            deltas += 1;
        } else {
            assert_eq!(status, StatusCode::NOT_MODIFIED);
        }

        let (_, _, full) = get(&state, "/api/v1/map", &[]).await;
        let (_, _, meta) = get(&state, "/api/v1/grid/meta", &[]).await;
        let expected = Replica::of_full_map(&json(&full), &json(&meta), tiles.clone());
        // A 304 too must leave the client with the full map.
        assert_eq!(replica, expected, "after the delta to version {since} (status {status})");
    }
    assert!(deltas > 30, "{deltas} deltas");

    // Catch up with the last steps; then up to date: 304; another instance's: the full map.
    let (status, _, body) = get(&state, &format!("/api/v1/map?since={since}"), &[]).await;
    if status == StatusCode::OK {
        let delta = json(&body);
        replica.apply(&delta);
        since = delta["version"].as_u64().unwrap();
    }
    let (status, _, _) = get(&state, &format!("/api/v1/map?since={since}"), &[]).await;
    assert_eq!(status, StatusCode::NOT_MODIFIED);
    let (_, _, body) = get(&state, &format!("/api/v1/map?since={since}&instance=def"), &[]).await;
    let delta = json(&body);
    assert!(delta["full"].as_bool().unwrap());
    let mut fresh = Replica::default();
    fresh.apply(&delta);
    assert_eq!(fresh, replica);
}

/// `name{labels}` → value, from a Prometheus text exposition (every line checked).
fn parse_metrics(text: &str) -> BTreeMap<String, f64> {
    let mut samples = BTreeMap::new();
    for line in text.lines() {
        if line.starts_with("# HELP ") || line.starts_with("# TYPE ") {
            continue;
        }
        let (name, value) = line.rsplit_once(' ').unwrap_or_else(|| panic!("bad line {line:?}"));
        let value: f64 = value.parse().unwrap_or_else(|_| panic!("bad value in {line:?}"));
        assert!(
            name.starts_with("fleetmap_") && name.chars().all(|c| c.is_ascii_graphic()),
            "bad metric name in {line:?}"
        );
        samples.insert(name.to_owned(), value);
    }
    samples
}

#[tokio::test]
async fn metrics_in_prometheus_text() {
    let (state, mut core) = state();
    core.handle_message(2.0, "r1", b"junk").unwrap_err();
    state.map.store(Arc::new(core.build_version(2.0)));
    get(&state, "/api/v1/map", &[]).await;
    get(&state, "/api/v1/robots/r1", &[]).await;
    get(&state, "/no/such/route", &[]).await;
    let (status, headers, body) = get(&state, "/metrics", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "text/plain; version=0.0.4; charset=utf-8");
    let text = String::from_utf8(body).unwrap();
    let m = parse_metrics(&text);
    let robot = |name: &str, id: &str| m[&format!("fleetmap_robot_messages_{name}_total{{robot=\"{id}\"}}")];
    // r1: 3 valid messages, all applied, then one rejected.
    assert_eq!((robot("received", "r1"), robot("applied", "r1"), robot("rejected", "r1")), (4.0, 3.0, 1.0));
    assert_eq!((robot("received", "r2"), robot("applied", "r2"), robot("rejected", "r2")), (2.0, 2.0, 0.0));
    assert_eq!(m["fleetmap_map_version"], 2.0);
    let http = |route: &str| {
        m[&format!("fleetmap_http_request_duration_seconds_count{{route=\"{route}\",method=\"GET\"}}")]
    };
    assert_eq!(http("/api/v1/map"), 1.0);
    assert_eq!(http("/api/v1/robots/{id}"), 1.0);
    assert_eq!(http("unmatched"), 1.0);
    assert!(text.contains("# TYPE fleetmap_fusion_latency_seconds histogram"));
    assert!(m.contains_key("fleetmap_fusion_latency_seconds_bucket{le=\"+Inf\"}"));
}

/// Every `"$ref"` string anywhere in `value`.
fn refs(value: &serde_json::Value, out: &mut Vec<String>) {
    match value {
        serde_json::Value::Object(map) => {
            for (key, v) in map {
                match (key.as_str(), v) {
                    ("$ref", serde_json::Value::String(r)) => out.push(r.clone()),
                    _ => refs(v, out),
                }
            }
        }
        serde_json::Value::Array(items) => items.iter().for_each(|v| refs(v, out)),
        _ => {}
    }
}

#[tokio::test]
async fn openapi_document_lists_exactly_the_routes_and_the_docs_page_renders_it() {
    let (state, _) = state();
    let (status, headers, body) = get(&state, "/api/v1/openapi.json", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "application/json");
    let doc = json(&body);
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."), "{}", doc["openapi"]);

    let documented: BTreeSet<String> = doc["paths"].as_object().unwrap().keys().cloned().collect();
    let routed: BTreeSet<String> =
        fleetmap_server::http::routes().iter().map(|(p, _)| (*p).to_owned()).collect();
    assert_eq!(documented, routed, "the router and the document disagree");
    for (path, item) in doc["paths"].as_object().unwrap() {
        let operations = item.as_object().unwrap();
        assert_eq!(operations.len(), 1, "{path}: one method per path");
        let (method, op) = operations.iter().next().unwrap();
        assert!(["get", "post"].contains(&method.as_str()), "{path}: {method}");
        assert!(op["summary"].as_str().is_some_and(|s| !s.is_empty()), "{path}: no summary");
        assert!(op["responses"]["200"].is_object(), "{path}: no 200 response");
        // Admin operations declare the bearer scheme.
        assert_eq!(path.starts_with("/api/v1/admin/"), op["security"][0]["bearer"].is_array(), "{path}");
        // Each documented path is served by a route, not the fallback (the event stream
        // never ends, so its body cannot be read to the end here; the events tests cover it).
        if path == "/api/v1/events" {
            continue;
        }
        let uri = path.replace("{id}", "r1").replace("{name}", "main.js");
        let (status, _, body) = get(&state, &uri, &[]).await;
        let fallback = status == StatusCode::NOT_FOUND && String::from_utf8_lossy(&body).contains("no route");
        assert!(!fallback, "{path} is documented but not routed");
    }
    let mut found = Vec::new();
    refs(&doc, &mut found);
    assert!(found.len() > 10, "{found:?}");
    for r in found {
        let name = r.strip_prefix("#/components/schemas/").unwrap_or_else(|| panic!("non-local $ref {r}"));
        assert!(doc["components"]["schemas"][name].is_object(), "$ref {r} does not resolve");
    }
    assert_eq!(doc["components"]["securitySchemes"]["bearer"]["scheme"], "bearer");
    for schema in
        ["MapView", "MapDelta", "LandmarksInBox", "TrajectoryView", "ErrorView", "GridMeta", "ForgetView"]
    {
        assert!(doc["components"]["schemas"][schema].is_object(), "{schema} missing");
    }

    let (status, headers, body) = get(&state, "/api/docs", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert_eq!(headers[header::CONTENT_TYPE], "text/html; charset=utf-8");
    assert!(String::from_utf8(body).unwrap().contains("src=\"/viewer/api.js\""));
    let (status, _, body) = get(&state, "/viewer/api.js", &[]).await;
    assert_eq!(status, StatusCode::OK);
    assert!(String::from_utf8(body).unwrap().contains("fetch(\"/api/v1/openapi.json\")"));
}
