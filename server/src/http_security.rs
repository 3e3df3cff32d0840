//! HTTP security: bearer tokens, per-client rate limits, body and time limits.
//!
//! [`HttpSecurityConfig`] is the `[http_security]` table of the server configuration;
//! [`HttpSecurity`] is what the HTTP shell holds at run time. Layers of [`crate::http::app`],
//! outermost first: rate limit (so that guessing tokens is rate limited too), body
//! limit, timeout, then [`authorize`]:
//!
//! - **Rate limit** ([`rate_limit`]): a GCRA quota per client IP address
//!   (`rate_limit_per_s` sustained, `rate_limit_burst` at once) from the `governor` crate; an
//!   exhausted client gets `429 Too Many Requests` with `Retry-After` (whole seconds). The IP is
//!   the TCP peer's (`ConnectInfo`); behind a reverse proxy every client shares the proxy's
//!   quota. The per-IP state is pruned every [`PRUNE_EVERY_REQUESTS`] requests, so memory
//!   stays bounded by the clients of the last few seconds.
//! - **Body limit**: tower-http's `RequestBodyLimitLayer`: a declared `Content-Length` above
//!   `body_limit_bytes` is a `413` before any handler runs (no endpoint reads a body yet).
//! - **Timeout**: tower-http's `TimeoutLayer`: a handler that has not produced its response
//!   within `request_timeout_ms` is answered `408` (event streams are not affected: their
//!   response starts at once and only the body goes on).
//! - **Tokens** ([`authorize`]): a request is an *admin* request if its path is under
//!   [`ADMIN_PREFIX`] or its method is not `GET`/`HEAD` (so a future write endpoint is
//!   protected by default), else a *read* request. Admin requests need `admin_token`; with no
//!   `admin_token` configured they are refused (`403`). Read requests need `read_token` if one
//!   is configured (the admin token also reads), except [`OPEN_PATHS`] (liveness, the API
//!   document, the viewer's static files). A missing or wrong token is `401` with
//!   `WWW-Authenticate: Bearer realm="fleetmap"` (RFC 6750, `error="invalid_token"` when a
//!   token was sent); the read token on an admin request is `403` with
//!   `error="insufficient_scope"`. Tokens are compared in constant time (`subtle`).
//!
//! The event stream alone also takes the read token as an `access_token` query parameter
//! (RFC 6750 §2.3, [`QUERY_TOKEN_PATHS`]): a browser's `EventSource` cannot set headers. Query
//! strings end up in proxies' and browsers' histories, so every other path, and every admin
//! request, takes the header only. The embedded viewer takes its token from the page's
//! fragment (`/#token=…`, never sent to the server), keeps it in the tab's `sessionStorage`
//! and sends it as the header, or on the event stream as the parameter.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::num::NonZeroU32;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use axum::extract::{ConnectInfo, Request, State};
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::Response;
use governor::clock::{Clock, DefaultClock};
use serde::Deserialize;
use subtle::ConstantTimeEq;

use crate::http::{AppState, error_response};

/// Paths under this prefix are admin endpoints, whatever their method.
pub const ADMIN_PREFIX: &str = "/api/v1/admin/";

/// Paths served without a token even when `read_token` is set: liveness probes, the API
/// document and the viewer's static files (no fleet data).
pub const OPEN_PATHS: [&str; 4] = ["/api/v1/health", "/api/v1/openapi.json", "/", "/api/docs"];

/// Read paths that also take the token as an `access_token` query parameter (module docs).
pub const QUERY_TOKEN_PATHS: [&str; 1] = ["/api/v1/events"];

/// Prefix of the viewer's static files (open, like [`OPEN_PATHS`]).
const OPEN_PREFIX: &str = "/viewer/";

/// Shortest accepted token \[bytes\]: 128 bits of hex, so that a token cannot be guessed
/// within any rate limit.
pub const MIN_TOKEN_BYTES: usize = 32;

/// The rate limiter forgets idle clients every this many requests.
pub const PRUNE_EVERY_REQUESTS: u64 = 4096;

/// The `[http_security]` table of the server configuration.
///
/// ```toml
/// [http_security]
/// read_token = "…"            # optional: reads are open without it
/// admin_token = "…"           # optional: admin endpoints are disabled without it
/// body_limit_bytes = 65536
/// request_timeout_ms = 30000
/// rate_limit_per_s = 50       # 0 disables rate limiting
/// rate_limit_burst = 200
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HttpSecurityConfig {
    /// Bearer token every data read needs; `None`: reads are open.
    pub read_token: Option<String>,
    /// Bearer token every admin or write request needs; `None`: those are refused.
    pub admin_token: Option<String>,
    /// Largest request body \[bytes\].
    pub body_limit_bytes: usize,
    /// Longest a handler may take to start its response \[ms\].
    pub request_timeout_ms: u64,
    /// Sustained requests per second per client IP; `0` disables rate limiting.
    pub rate_limit_per_s: u32,
    /// Requests a client IP may make at once (the bucket size).
    pub rate_limit_burst: u32,
}

impl Default for HttpSecurityConfig {
    fn default() -> Self {
        Self {
            read_token: None,
            admin_token: None,
            body_limit_bytes: 64 << 10,
            request_timeout_ms: 30_000,
            // The viewer polls a few endpoints a second; a script may burst its downloads.
            rate_limit_per_s: 50,
            rate_limit_burst: 200,
        }
    }
}

impl HttpSecurityConfig {
    /// Checks the values: tokens of at least [`MIN_TOKEN_BYTES`] visible ASCII characters
    /// (what a header value can carry), two different tokens, nonzero limits.
    pub fn validate(&self) -> Result<(), String> {
        for (name, token) in [("read_token", &self.read_token), ("admin_token", &self.admin_token)] {
            if let Some(token) = token {
                if token.len() < MIN_TOKEN_BYTES {
                    return Err(format!("http_security.{name} must be at least {MIN_TOKEN_BYTES} bytes"));
                }
                if !token.bytes().all(|b| b.is_ascii_graphic()) {
                    return Err(format!("http_security.{name} must be visible ASCII (no spaces)"));
                }
            }
        }
        if self.read_token.is_some() && self.read_token == self.admin_token {
            return Err("http_security.read_token and admin_token must differ".into());
        }
        if self.body_limit_bytes == 0 || self.request_timeout_ms == 0 {
            return Err("http_security.body_limit_bytes and request_timeout_ms must be nonzero".into());
        }
        if self.rate_limit_per_s > 0 && self.rate_limit_burst == 0 {
            return Err("http_security.rate_limit_burst must be nonzero when rate limiting".into());
        }
        Ok(())
    }
}

/// A bearer token, compared in constant time.
#[derive(Clone)]
struct Token(Vec<u8>);

impl Token {
    /// Whether `presented` is this token. Constant time in the content (the length of a
    /// wrong guess may show; tokens are long and random, so that reveals nothing useful).
    fn matches(&self, presented: &[u8]) -> bool {
        self.0.ct_eq(presented).into()
    }
}

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(..)")
    }
}

type KeyedLimiter = governor::DefaultKeyedRateLimiter<IpAddr>;

/// The run-time HTTP security state (see the [module docs](self)).
#[derive(Debug)]
pub struct HttpSecurity {
    read_token: Option<Token>,
    admin_token: Option<Token>,
    limiter: Option<KeyedLimiter>,
    requests: AtomicU64,
    /// Largest request body \[bytes\].
    pub body_limit_bytes: usize,
    /// Longest a handler may take to start its response.
    pub request_timeout: Duration,
}

impl Default for HttpSecurity {
    /// Open reads, admin endpoints refused, no rate limit: what router tests start from.
    fn default() -> Self {
        let config = HttpSecurityConfig { rate_limit_per_s: 0, ..HttpSecurityConfig::default() };
        Self::new(&config)
    }
}

impl HttpSecurity {
    /// The state for `config` (assumed [validated](HttpSecurityConfig::validate)).
    pub fn new(config: &HttpSecurityConfig) -> Self {
        let token = |t: &Option<String>| t.as_ref().map(|t| Token(t.as_bytes().to_vec()));
        let limiter = NonZeroU32::new(config.rate_limit_per_s).map(|per_s| {
            let burst = NonZeroU32::new(config.rate_limit_burst).unwrap_or(per_s);
            governor::RateLimiter::keyed(governor::Quota::per_second(per_s).allow_burst(burst))
        });
        Self {
            read_token: token(&config.read_token),
            admin_token: token(&config.admin_token),
            limiter,
            requests: AtomicU64::new(0),
            body_limit_bytes: config.body_limit_bytes,
            request_timeout: Duration::from_millis(config.request_timeout_ms),
        }
    }

    /// What a request with `method` on `path` carrying `bearer` may do.
    fn decide(&self, method: &Method, path: &str, bearer: Option<&[u8]>) -> Decision {
        let admin_request = path.starts_with(ADMIN_PREFIX) || !matches!(*method, Method::GET | Method::HEAD);
        let is_admin = |t: &[u8]| self.admin_token.as_ref().is_some_and(|a| a.matches(t));
        if admin_request {
            return match (&self.admin_token, bearer) {
                (None, _) => Decision::Disabled,
                (Some(_), None) => Decision::Unauthenticated { token_sent: false },
                (Some(_), Some(t)) if is_admin(t) => Decision::Allow,
                (Some(_), Some(t)) if self.read_token.as_ref().is_some_and(|r| r.matches(t)) => {
                    Decision::InsufficientScope
                }
                (Some(_), Some(_)) => Decision::Unauthenticated { token_sent: true },
            };
        }
        let open = OPEN_PATHS.contains(&path) || path.starts_with(OPEN_PREFIX);
        match (&self.read_token, bearer) {
            (None, _) => Decision::Allow,
            _ if open => Decision::Allow,
            (Some(_), None) => Decision::Unauthenticated { token_sent: false },
            (Some(read), Some(t)) if read.matches(t) || is_admin(t) => Decision::Allow,
            (Some(_), Some(_)) => Decision::Unauthenticated { token_sent: true },
        }
    }

    /// `Ok` if `ip` may make a request now, else how long until it may.
    fn check_rate(&self, ip: IpAddr) -> Result<(), Duration> {
        let Some(limiter) = &self.limiter else { return Ok(()) };
        if self.requests.fetch_add(1, Ordering::Relaxed) % PRUNE_EVERY_REQUESTS == PRUNE_EVERY_REQUESTS - 1 {
            limiter.retain_recent();
        }
        limiter.check_key(&ip).map_err(|not_until| not_until.wait_time_from(DefaultClock::default().now()))
    }
}

/// The outcome of [`HttpSecurity::decide`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Decision {
    Allow,
    /// No token, or a wrong one (`401`).
    Unauthenticated {
        token_sent: bool,
    },
    /// The read token on an admin request (`403`).
    InsufficientScope,
    /// An admin request while no admin token is configured (`403`).
    Disabled,
}

/// The bearer token of an `Authorization` header, if it has one (scheme case-insensitive).
fn bearer_token(request: &Request) -> Option<&[u8]> {
    let value = request.headers().get(header::AUTHORIZATION)?.as_bytes();
    let (scheme, token) = value.split_at_checked(7)?;
    scheme.eq_ignore_ascii_case(b"bearer ").then_some(token).filter(|t| !t.is_empty())
}

/// The `access_token` query parameter of a `GET`/`HEAD` on one of [`QUERY_TOKEN_PATHS`]
/// (percent-decoded), if it has one. The parameter anywhere else is ignored, not an error, so
/// that it never authorizes what the header alone may.
fn query_token(request: &Request) -> Option<Vec<u8>> {
    let uri = request.uri();
    if !matches!(*request.method(), Method::GET | Method::HEAD) || !QUERY_TOKEN_PATHS.contains(&uri.path()) {
        return None;
    }
    form_urlencoded::parse(uri.query()?.as_bytes())
        .find(|(name, _)| name == "access_token")
        .map(|(_, value)| value.into_owned().into_bytes())
        .filter(|t| !t.is_empty())
}

/// Checks the request's bearer token (see the [module docs](self)).
pub async fn authorize(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let from_query = query_token(&request);
    let presented = bearer_token(&request).or(from_query.as_deref());
    let decision = state.security.decide(request.method(), request.uri().path(), presented);
    let (status, message, challenge) = match decision {
        Decision::Allow => return next.run(request).await,
        Decision::Unauthenticated { token_sent: false } => {
            (StatusCode::UNAUTHORIZED, "a bearer token is required", "Bearer realm=\"fleetmap\"")
        }
        Decision::Unauthenticated { token_sent: true } => (
            StatusCode::UNAUTHORIZED,
            "the bearer token is not valid",
            "Bearer realm=\"fleetmap\", error=\"invalid_token\"",
        ),
        Decision::InsufficientScope => (
            StatusCode::FORBIDDEN,
            "this endpoint needs the admin token",
            "Bearer realm=\"fleetmap\", error=\"insufficient_scope\", scope=\"admin\"",
        ),
        Decision::Disabled => {
            let message = "admin endpoints are disabled: the server has no http_security.admin_token";
            return error_response(StatusCode::FORBIDDEN, message);
        }
    };
    let mut response = error_response(status, message);
    response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static(challenge));
    response
}

/// Applies the per-client rate limit (see the [module docs](self)). A request without a
/// peer address (tests through `oneshot`) counts under `0.0.0.0`.
pub async fn rate_limit(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let ip = request
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map_or(IpAddr::V4(Ipv4Addr::UNSPECIFIED), |ConnectInfo(addr)| addr.ip());
    match state.security.check_rate(ip) {
        Ok(()) => next.run(request).await,
        Err(wait) => {
            let seconds = wait.as_secs_f64().ceil().max(1.0) as u64;
            let message = format!("too many requests from {ip}: retry in {seconds} s");
            let mut response = error_response(StatusCode::TOO_MANY_REQUESTS, message);
            response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(seconds));
            response
        }
    }
}

/// `router` wrapped in this module's layers, in the order of the [module docs](self) (for
/// [`crate::http::app`]).
pub(crate) fn apply_layers(router: axum::Router<AppState>, state: &AppState) -> axum::Router<AppState> {
    use tower_http::limit::RequestBodyLimitLayer;
    use tower_http::timeout::TimeoutLayer;
    router
        .layer(axum::middleware::from_fn_with_state(state.clone(), authorize))
        .layer(TimeoutLayer::with_status_code(StatusCode::REQUEST_TIMEOUT, state.security.request_timeout))
        .layer(RequestBodyLimitLayer::new(state.security.body_limit_bytes))
        .layer(axum::middleware::from_fn_with_state(state.clone(), rate_limit))
}

/// Reads a token from a file (its first line, surrounding whitespace trimmed), for the
/// `--read-token-file` / `--admin-token-file` flags: a token on the command line would be
/// visible to every user in the process list.
pub fn read_token_file(path: &std::path::Path) -> std::io::Result<String> {
    let text = std::fs::read_to_string(path)?;
    Ok(text.lines().next().unwrap_or("").trim().to_owned())
}

#[cfg(test)]
mod tests {
    use super::*;

    const READ: &str = "r-0123456789abcdef0123456789abcdef";
    const ADMIN: &str = "a-0123456789abcdef0123456789abcdef";

    fn security(read: Option<&str>, admin: Option<&str>) -> HttpSecurity {
        HttpSecurity::new(&HttpSecurityConfig {
            read_token: read.map(str::to_owned),
            admin_token: admin.map(str::to_owned),
            ..HttpSecurityConfig::default()
        })
    }

    #[test]
    fn decisions() {
        use Decision::*;
        let get = Method::GET;
        let post = Method::POST;
        let forget = "/api/v1/admin/robots/r1/forget";
        let s = security(Some(READ), Some(ADMIN));
        let (r, a, wrong) = (Some(READ.as_bytes()), Some(ADMIN.as_bytes()), Some(&b"guess"[..]));
        assert_eq!(s.decide(&get, "/api/v1/map", None), Unauthenticated { token_sent: false });
        assert_eq!(s.decide(&get, "/api/v1/map", wrong), Unauthenticated { token_sent: true });
        assert_eq!(s.decide(&get, "/api/v1/map", r), Allow);
        assert_eq!(s.decide(&get, "/api/v1/map", a), Allow);
        for open in ["/api/v1/health", "/", "/viewer/app.js", "/api/v1/openapi.json"] {
            assert_eq!(s.decide(&get, open, None), Allow, "{open}");
        }
        assert_eq!(s.decide(&post, forget, None), Unauthenticated { token_sent: false });
        assert_eq!(s.decide(&post, forget, wrong), Unauthenticated { token_sent: true });
        assert_eq!(s.decide(&post, forget, r), InsufficientScope);
        assert_eq!(s.decide(&post, forget, a), Allow);
        // Writes are admin requests wherever they go, and admin paths whatever the method.
        assert_eq!(s.decide(&Method::DELETE, "/api/v1/map", r), InsufficientScope);
        assert_eq!(s.decide(&post, "/api/v1/health", None), Unauthenticated { token_sent: false });
        assert_eq!(s.decide(&get, forget, r), InsufficientScope);

        let open = security(None, None);
        assert_eq!(open.decide(&get, "/api/v1/map", None), Allow);
        assert_eq!(open.decide(&post, forget, a), Disabled);
    }

    fn get(uri: &str) -> Request {
        Request::builder().uri(uri).body(axum::body::Body::empty()).unwrap()
    }

    /// The query parameter counts on the event stream's reads only, percent-decoded.
    #[test]
    fn query_tokens_only_on_the_event_stream() {
        assert_eq!(query_token(&get(&format!("/api/v1/events?access_token={READ}"))), Some(READ.into()));
        assert_eq!(query_token(&get("/api/v1/events?x=1&access_token=a%2Db")), Some(b"a-b".to_vec()));
        assert_eq!(query_token(&get("/api/v1/events?access_token=")), None);
        assert_eq!(query_token(&get("/api/v1/events")), None);
        assert_eq!(query_token(&get(&format!("/api/v1/map?access_token={READ}"))), None);
        let post = Request::builder()
            .method(Method::POST)
            .uri(format!("/api/v1/events?access_token={ADMIN}"))
            .body(axum::body::Body::empty())
            .unwrap();
        assert_eq!(query_token(&post), None);
    }

    #[test]
    fn tokens_compare_whole() {
        let token = Token(ADMIN.as_bytes().to_vec());
        assert!(token.matches(ADMIN.as_bytes()));
        assert!(!token.matches(&ADMIN.as_bytes()[..ADMIN.len() - 1]));
        assert!(!token.matches(format!("{ADMIN}x").as_bytes()));
        assert!(!token.matches(READ.as_bytes()));
        assert!(!token.matches(b""));
        assert_eq!(format!("{token:?}"), "Token(..)");
    }

    #[test]
    fn config_validation() {
        let ok = HttpSecurityConfig {
            read_token: Some(READ.into()),
            admin_token: Some(ADMIN.into()),
            ..HttpSecurityConfig::default()
        };
        ok.validate().unwrap();
        let bad = [
            HttpSecurityConfig { admin_token: Some("short".into()), ..ok.clone() },
            HttpSecurityConfig { admin_token: Some(format!("{ADMIN} x")), ..ok.clone() },
            HttpSecurityConfig { admin_token: Some(READ.into()), ..ok.clone() },
            HttpSecurityConfig { body_limit_bytes: 0, ..ok.clone() },
            HttpSecurityConfig { rate_limit_burst: 0, ..ok.clone() },
        ];
        for config in bad {
            assert!(config.validate().is_err(), "{config:?}");
        }
        HttpSecurityConfig { rate_limit_per_s: 0, rate_limit_burst: 0, ..ok }.validate().unwrap();
    }

    #[test]
    fn rate_limit_is_per_client() {
        let s = HttpSecurity::new(&HttpSecurityConfig {
            rate_limit_per_s: 1,
            rate_limit_burst: 2,
            ..HttpSecurityConfig::default()
        });
        let (a, b) = (IpAddr::from([10, 0, 0, 1]), IpAddr::from([10, 0, 0, 2]));
        assert!(s.check_rate(a).is_ok() && s.check_rate(a).is_ok());
        let wait = s.check_rate(a).unwrap_err();
        assert!(wait > Duration::ZERO && wait <= Duration::from_secs(1), "{wait:?}");
        assert!(s.check_rate(b).is_ok(), "another client has its own quota");
        assert!(HttpSecurity::default().check_rate(a).is_ok());
    }
}
