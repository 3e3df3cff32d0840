//! The OpenAPI 3 document of the HTTP API, generated from the code by `utoipa`: every handler
//! carries a `#[utoipa::path]` attribute (parameters, responses, content types) and every
//! response body type derives `ToSchema`, so the document changes with the code. It is
//! served at `GET /api/v1/openapi.json` and rendered by the embedded page `GET /api/docs`.
//! The tests check that it lists exactly the paths of [`crate::http::routes`].

use std::sync::OnceLock;

use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use utoipa::OpenApi;

/// The document's root: the handlers of [`crate::http::routes`] and the schemas their bodies
/// name (collected from the handlers), plus those only mentioned in descriptions.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "fleetmap HTTP API",
        version = "1",
        description = "The fused map of a robot fleet: landmarks, robots, occupancy grid, alignment, exports and metrics. \
                       Every GET has an ETag (If-None-Match gives 304) and is gzipped on Accept-Encoding: gzip \
                       (not PNGs, event streams, bodies under 256 bytes). Errors are {\"error\": ...}; \
                       a bad parameter is a 400 that also names it in \"parameter\"."
    ),
    paths(
        crate::http::health,
        crate::http::map,
        crate::http::robot,
        crate::http::trajectory,
        crate::http::stats,
        crate::http::alignment,
        crate::http::landmarks,
        crate::http::grid_png,
        crate::http::grid_pgm,
        crate::http::grid_yaml,
        crate::http::grid_meta,
        crate::http::export_geojson,
        crate::http::export_g2o,
        crate::events::events,
        openapi_json,
        crate::http::metrics,
        crate::assets::index,
        crate::assets::api_docs,
        crate::assets::file,
        crate::admin::forget_robot,
    ),
    modifiers(&BearerAuth),
    components(schemas(crate::delta::MapDelta, crate::map::RobotAlignmentView)),
    tags(
        (name = "map", description = "The fused map and its changes"),
        (name = "robots", description = "Per-robot status and trajectories"),
        (name = "grid", description = "The occupancy grid as images"),
        (name = "export", description = "Files for other tools"),
        (name = "meta", description = "Health, counters, metrics, this document"),
        (name = "viewer", description = "Embedded pages"),
        (name = "admin", description = "Operator actions; need the admin bearer token"),
    )
)]
pub struct ApiDoc;

/// Declares the `bearer` security scheme the admin operations name (and that reads need
/// when the server has a read token; see [`crate::http_security`]).
struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let scheme = HttpBuilder::new()
            .scheme(HttpAuthScheme::Bearer)
            .description(Some(
                "`http_security.admin_token` (admin), or `read_token` when the server sets one",
            ))
            .build();
        openapi
            .components
            .get_or_insert_default()
            .add_security_scheme("bearer", SecurityScheme::Http(scheme));
    }
}

/// The document as JSON, built once.
pub fn document_json() -> &'static Bytes {
    static DOCUMENT: OnceLock<Bytes> = OnceLock::new();
    DOCUMENT.get_or_init(|| {
        // The document is plain data (strings, maps, numbers): serialization cannot fail.
        Bytes::from(ApiDoc::openapi().to_json().expect("the OpenAPI document serializes"))
    })
}

/// `GET /api/v1/openapi.json`.
#[utoipa::path(get, path = "/api/v1/openapi.json", tag = "meta", summary = "This OpenAPI 3 document",
    responses((status = 200, description = "The document", content_type = "application/json")))]
pub(crate) async fn openapi_json() -> Response {
    ([(header::CONTENT_TYPE, HeaderValue::from_static("application/json"))], document_json().clone())
        .into_response()
}
