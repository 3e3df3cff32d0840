//! The HTTP query parsers: a query string through axum's `Query` extractor (what the
//! handlers receive), then `server::query::Params` against every endpoint's parameter list
//! with each typed getter, and `grid_render::GridQuery::parse` followed by `Plan::new` over a
//! small grid (the geometry that turns metres into an image size).
//!
//! Properties checked: an accepted `Params` has only known, distinct names; a number getter's
//! value is finite (and a bounding box ordered and within ±`MAX_BBOX_COORDINATE_M`); an error
//! names a parameter of the query; an accepted grid query is a robot id and an ordered region
//! within bounds; a plan is at least 1 × 1 pixel and at most `MAX_GRID_PIXELS`, its ETag a
//! valid header value, and its YAML and (small) PGM well-formed.
#![no_main]

use std::sync::LazyLock;

use axum::extract::Query;
use axum::http::{HeaderValue, Uri};
use fleetmap_proto::{self as proto, keys::TopicKind};
use fleetmap_server::core::{CoreConfig, ServerCore};
use fleetmap_server::grid::GridSnapshot;
use fleetmap_server::grid_render::{Format, GridQuery, MAX_GRID_PIXELS, MAX_REGION_COORDINATE_M, Plan};
use fleetmap_server::query::{MAX_BBOX_COORDINATE_M, Params};
use libfuzzer_sys::fuzz_target;

/// The parameter lists of the endpoints that use [`Params`].
const KNOWN: [&[&str]; 4] = [&[], &["since"], &["since", "instance"], &["bbox"]];

/// Largest image the target renders as PGM to check its layout \[px\].
const MAX_RENDERED_PIXELS: u64 = 1 << 16;

/// A grid at the finest resolution (10 mm) with one tile of robot `r1` at tile (1, -2).
static GRID: LazyLock<std::sync::Arc<GridSnapshot>> = LazyLock::new(|| {
    let mut core = ServerCore::new(CoreConfig::default());
    let tile = proto::TileEntry::from_cells(1, -2, 1, &[40; proto::GRID_TILE_CELL_COUNT]);
    let envelope = proto::Envelope::new(
        "r1".into(),
        1,
        1,
        0.0,
        proto::Body::GridTiles(proto::GridTiles {
            pose: proto::PoseEstimate { pose: [0.0; 3], cov: [0.1, 0.0, 0.0, 0.1, 0.0, 0.01] },
            resolution_mm: proto::GRID_MIN_RESOLUTION_MM,
            tile_cells: proto::GRID_TILE_CELLS as u16,
            tiles_total: 1,
            tiles: vec![tile],
        }),
    );
    let key = proto::keys::robot_topic(proto::keys::DEFAULT_FLEET, "r1", TopicKind::Grid);
    core.handle_keyed_message(0.0, &key, &proto::encode(&envelope).unwrap()).unwrap();
    core.grid_snapshot()
});

fuzz_target!(|data: &[u8]| {
    let Ok(query) = std::str::from_utf8(data) else { return };
    let Ok(uri) = format!("/api/v1/map?{query}").parse::<Uri>() else { return };
    let Ok(Query(pairs)) = Query::<Vec<(String, String)>>::try_from_uri(&uri) else { return };
    let names: Vec<&str> = pairs.iter().map(|(n, _)| n.as_str()).collect();

    for known in KNOWN {
        let params = match Params::new(pairs.clone(), known) {
            Ok(params) => params,
            Err(e) => {
                assert!(names.contains(&e.parameter.as_str()), "{e:?} names no parameter of {pairs:?}");
                continue;
            }
        };
        for (i, name) in names.iter().enumerate() {
            assert!(known.contains(name) && !names[..i].contains(name));
        }
        for &name in known.iter().chain(&["absent"]) {
            for error in [params.u64(name).err(), params.hex_u64(name).err()].into_iter().flatten() {
                assert_eq!(error.parameter, name);
            }
            match params.f64(name) {
                Ok(value) => assert!(value.is_none_or(f64::is_finite)),
                Err(e) => assert_eq!(e.parameter, name),
            }
            match params.bbox(name) {
                Ok(Some(b)) => {
                    assert!(b.x0 < b.x1 && b.y0 < b.y1, "{b:?}");
                    for v in [b.x0, b.y0, b.x1, b.y1] {
                        assert!(v.abs() <= MAX_BBOX_COORDINATE_M, "{b:?}");
                    }
                    assert!(b.contains(b.x0, b.y1) && b.contains(b.x1, b.y0));
                }
                Ok(None) => assert!(params.get(name).is_none()),
                Err(e) => assert_eq!(e.parameter, name),
            }
        }
    }

    let query = match GridQuery::parse(&pairs) {
        Ok(query) => query,
        Err(e) => {
            let region = ["x0", "y0", "x1", "y1"];
            assert!(names.contains(&e.parameter.as_str()) || region.contains(&e.parameter.as_str()), "{e:?}");
            return;
        }
    };
    if let Some(robot) = &query.robot {
        assert!(proto::keys::valid_robot_id(robot));
    }
    if let Some([x0, y0, x1, y1]) = query.region_m {
        assert!(x0 < x1 && y0 < y1);
        assert!([x0, y0, x1, y1].iter().all(|v| v.abs() <= MAX_REGION_COORDINATE_M));
    }
    let Ok(plan) = Plan::new(&GRID, &query) else { return };
    let pixels = plan.width() * plan.height();
    assert!(plan.width() >= 1 && plan.height() >= 1 && pixels <= MAX_GRID_PIXELS, "{plan:?}");
    for format in [Format::Png, Format::Pgm, Format::Yaml] {
        HeaderValue::from_str(&plan.etag(7, format)).expect("an ETag is a header value");
    }
    let [x, y] = plan.origin_m();
    assert!(x.is_finite() && y.is_finite());
    assert!(plan.yaml().starts_with("image: grid.pgm\n"));
    if pixels <= MAX_RENDERED_PIXELS {
        let header = format!("P5\n{} {}\n255\n", plan.width(), plan.height());
        assert_eq!(plan.pgm().len() as u64, header.len() as u64 + pixels);
    }
});
