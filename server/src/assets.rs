//! The web viewer's files (`server/assets/`), embedded in the binary and served from a fixed
//! table: `GET /` is `index.html`, `GET /api/docs` the API documentation page `api.html`
//! (which renders `/api/v1/openapi.json`), `GET /viewer/{name}` the file named exactly `name`.
//!
//! Nothing is read from disk at run time, and a request names a table entry or gets a 404, so
//! no path (`..`, `%2e%2e`, absolute, encoded slashes) can reach anything else. Every response
//! has its content type, `X-Content-Type-Options: nosniff`, `Cache-Control: no-cache` and an
//! `ETag` from the file's bytes (FNV-1a, computed at compile time), so a browser revalidates
//! and gets a 304 until the binary changes. `index.html` also carries a
//! `Content-Security-Policy` that allows only this origin (no CDN, no inline script).

use axum::extract::Path;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::http::{error_response, etag_matches};

/// One embedded file.
#[derive(Debug, Clone, Copy)]
pub struct Asset {
    /// Its name under `/viewer/` (for `index.html`, also `/`).
    pub name: &'static str,
    /// `Content-Type`.
    pub content_type: &'static str,
    /// Its bytes.
    pub body: &'static [u8],
    /// Strong ETag, quoted.
    pub etag: &'static str,
}

const HTML: &str = "text/html; charset=utf-8";
const JS: &str = "text/javascript; charset=utf-8";
const CSS: &str = "text/css; charset=utf-8";

/// 64-bit FNV-1a of `bytes`.
pub const fn fnv1a(bytes: &[u8]) -> u64 {
    let mut hash = 0xcbf2_9ce4_8422_2325_u64;
    let mut i = 0;
    while i < bytes.len() {
        hash ^= bytes[i] as u64;
        hash = hash.wrapping_mul(0x0100_0000_01b3);
        i += 1;
    }
    hash
}

/// `"<16 hex digits>"`, the ETag of `bytes`.
const fn etag_bytes(bytes: &[u8]) -> [u8; 18] {
    const HEX: &[u8; 16] = b"0123456789abcdef";
    let hash = fnv1a(bytes);
    let mut out = [b'"'; 18];
    let mut i = 0;
    while i < 16 {
        out[1 + i] = HEX[((hash >> (60 - 4 * i)) & 0xf) as usize];
        i += 1;
    }
    out
}

macro_rules! asset {
    ($name:literal, $content_type:expr) => {{
        const BODY: &[u8] = include_bytes!(concat!("../assets/", $name));
        const ETAG: [u8; 18] = etag_bytes(BODY);
        Asset {
            name: $name,
            content_type: $content_type,
            body: BODY,
            etag: match std::str::from_utf8(&ETAG) {
                Ok(s) => s,
                Err(_) => panic!("an ETag is ASCII"),
            },
        }
    }};
}

/// Every file of the viewer.
pub const ASSETS: &[Asset] = &[
    asset!("index.html", HTML),
    asset!("style.css", CSS),
    asset!("main.js", JS),
    asset!("camera.js", JS),
    asset!("draw.js", JS),
    asset!("panel.js", JS),
    asset!("geometry.js", JS),
    asset!("api.html", HTML),
    asset!("api.css", CSS),
    asset!("api.js", JS),
];

/// The file named exactly `name`, if any.
pub fn lookup(name: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.name == name)
}

/// What `index.html` may load: this origin only; images also from `blob:` (the grid).
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; img-src 'self' blob:; object-src 'none'; \
                                           base-uri 'none'; frame-ancestors 'none'; form-action 'none'";

/// `GET /`: the viewer.
#[utoipa::path(get, path = "/", tag = "viewer", summary = "The web viewer",
    responses((status = 200, description = "index.html", content_type = "text/html")))]
pub(crate) async fn index(headers: HeaderMap) -> Response {
    serve(lookup("index.html").expect("index.html is embedded"), &headers)
}

/// `GET /api/docs`: the API's documentation page (renders `/api/v1/openapi.json`).
#[utoipa::path(get, path = "/api/docs", tag = "viewer", summary = "This documentation, as a page",
    responses((status = 200, description = "api.html", content_type = "text/html")))]
pub(crate) async fn api_docs(headers: HeaderMap) -> Response {
    serve(lookup("api.html").expect("api.html is embedded"), &headers)
}

/// `GET /viewer/{name}`: one embedded file.
#[utoipa::path(get, path = "/viewer/{name}", tag = "viewer", summary = "A file of the viewer or the docs page",
    params(("name" = String, Path, description = "A file name of the embedded table, exactly")),
    responses((status = 200, description = "The file, with its content type"),
              (status = 404, description = "Not in the table", body = crate::http::ErrorView)))]
pub(crate) async fn file(Path(name): Path<String>, headers: HeaderMap) -> Response {
    match lookup(&name) {
        Some(asset) => serve(asset, &headers),
        None => error_response(StatusCode::NOT_FOUND, format!("no viewer file {name:?}")),
    }
}

fn serve(asset: &Asset, request: &HeaderMap) -> Response {
    let etag = HeaderValue::from_static(asset.etag);
    let mut response = if etag_matches(request, asset.etag) {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        let mut response = (StatusCode::OK, asset.body).into_response();
        response.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static(asset.content_type));
        response
    };
    let h = response.headers_mut();
    h.insert(header::ETAG, etag);
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    h.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    if asset.content_type == HTML {
        h.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CONTENT_SECURITY_POLICY));
    }
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fnv1a_matches_the_reference_vectors() {
        // From the FNV reference (draft-eastlake-fnv): "" and "a".
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(&etag_bytes(b"a"), b"\"af63dc4c8601ec8c\"");
    }

    #[test]
    fn table_names_are_unique_plain_and_every_module_import_is_embedded() {
        for (i, asset) in ASSETS.iter().enumerate() {
            assert!(
                asset.name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'.' || b == b'_'),
                "{}",
                asset.name
            );
            assert!(ASSETS[..i].iter().all(|a| a.name != asset.name), "{} twice", asset.name);
            assert!(!asset.body.is_empty(), "{} is empty", asset.name);
        }
        // Every `./x.js` a module imports and every `/viewer/x` the page links is in the table.
        for asset in ASSETS {
            let text = std::str::from_utf8(asset.body).unwrap();
            for (prefix, end) in [("from \"./", '"'), ("\"/viewer/", '"')] {
                for (at, _) in text.match_indices(prefix) {
                    let rest = &text[at + prefix.len()..];
                    let name = &rest[..rest.find(end).unwrap()];
                    assert!(lookup(name).is_some(), "{} refers to {name}, which is not embedded", asset.name);
                }
            }
        }
    }

    async fn get(uri: &str, headers: &[(header::HeaderName, &str)]) -> (StatusCode, HeaderMap, Vec<u8>) {
        use tower::ServiceExt;
        let state = crate::AppState::new(std::sync::Arc::new(arc_swap::ArcSwap::from_pointee(
            crate::MapVersion::empty(1),
        )));
        let mut request = axum::http::Request::get(uri);
        for (name, value) in headers {
            request = request.header(name, *value);
        }
        let response =
            crate::app(state).oneshot(request.body(axum::body::Body::empty()).unwrap()).await.unwrap();
        let (status, headers) = (response.status(), response.headers().clone());
        let body = axum::body::to_bytes(response.into_body(), 1 << 20).await.unwrap().to_vec();
        (status, headers, body)
    }

    #[tokio::test]
    async fn files_are_served_with_their_types_and_revalidate_with_etags() {
        let (status, headers, body) = get("/", &[]).await;
        assert_eq!(status, StatusCode::OK);
        assert_eq!(headers[header::CONTENT_TYPE], "text/html; charset=utf-8");
        assert_eq!(headers[header::CACHE_CONTROL], "no-cache");
        assert_eq!(headers[header::X_CONTENT_TYPE_OPTIONS], "nosniff");
        assert_eq!(headers[header::CONTENT_SECURITY_POLICY], CONTENT_SECURITY_POLICY);
        assert_eq!(body, lookup("index.html").unwrap().body);
        for (name, content_type) in [("main.js", JS), ("style.css", CSS), ("index.html", HTML)] {
            let (status, headers, body) = get(&format!("/viewer/{name}"), &[]).await;
            assert_eq!(status, StatusCode::OK, "{name}");
            assert_eq!(headers[header::CONTENT_TYPE], content_type, "{name}");
            assert_eq!(body, lookup(name).unwrap().body, "{name}");
            let etag = headers[header::ETAG].to_str().unwrap().to_owned();
            let (status, headers, body) =
                get(&format!("/viewer/{name}"), &[(header::IF_NONE_MATCH, &etag)]).await;
            assert_eq!(status, StatusCode::NOT_MODIFIED, "{name}");
            assert_eq!(headers[header::ETAG], etag.as_str());
            assert!(body.is_empty());
            let (status, ..) = get(&format!("/viewer/{name}"), &[(header::IF_NONE_MATCH, "\"other\"")]).await;
            assert_eq!(status, StatusCode::OK, "{name}");
        }
    }

    #[tokio::test]
    async fn anything_not_in_the_table_is_a_404() {
        for uri in [
            "/viewer/nope.js",
            "/viewer/",
            "/viewer/..%2fCargo.toml",
            "/viewer/%2e%2e%2fsrc%2fassets.rs",
            "/viewer/../Cargo.toml",
            "/viewer/main.js/x",
            "/viewer/MAIN.JS",
            "/index.html",
            "/assets/main.js",
        ] {
            let (status, headers, body) = get(uri, &[]).await;
            assert_eq!(status, StatusCode::NOT_FOUND, "{uri}");
            assert_eq!(headers[header::CONTENT_TYPE], "application/json", "{uri}");
            assert!(String::from_utf8(body).unwrap().contains("error"), "{uri}");
        }
    }
}
