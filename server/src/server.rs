//! Assembles a running server: zenoh router session + receive path + HTTP.
//!
//! [`Server::start`] opens zenoh in `router` mode (the router lives inside the server, no
//! separate `zenohd`) listening on [`ServerConfig::zenoh`], subscribes to
//! [`robots_wildcard`](proto::keys::robots_wildcard)`(fleet)`, starts the [`Ingest`] task and
//! serves [`app`] on [`ServerConfig::http`]. [`Server::shutdown`] stops all three in order.
//!
//! With [`ServerConfig::store`] set, it first opens the [`Store`] there and rebuilds the core
//! from it ([`ServerCore::restore`]), fills the [`AckTable`] with the stored watermarks, and
//! declares the ack queryable ([`crate::acks`]); the fusion task then commits every change
//! before it is acknowledged or served.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use arc_swap::ArcSwap;
use fleetmap_proto as proto;
use serde::Deserialize;
use tokio::task::JoinHandle;

use crate::acks::AckTable;
use crate::alignment::StartPoseMode;
use crate::core::{CoreConfig, RestoreError, ServerCore};
use crate::http::{AppState, app};
use crate::http_security::{HttpSecurity, HttpSecurityConfig};
use crate::ingest::{Ingest, IngestConfig, IngestError};
use crate::map::MapVersion;
use crate::ros2::Ros2Config;
use crate::ros2_publish::Ros2Publisher;
use crate::store::{Store, StoreError};

/// Server settings: the `run` flags, or a TOML file with the same fields.
///
/// ```toml
/// zenoh = ["tcp/0.0.0.0:7447"]
/// http = "0.0.0.0:8080"
/// fleet = "default"
/// publish_interval_ms = 10
/// queue_capacity = 65536
/// grid_resolution_mm = 50   # optional: else the first grid message fixes it
/// store = "fleetmap-server.redb"   # optional: the durable store (see `run --store`)
/// start_poses = "estimate"  # robots start anywhere: their frames are aligned (default "known")
/// anchor_robot = "r1"       # optional, with "estimate": fixes the world frame (else the first)
///
/// [ros2]                    # optional: the merged grid as nav_msgs/OccupancyGrid
/// enabled = true            # (see crate::ros2::Ros2Config for every field)
///
/// [http_security]            # tokens and limits, see `http_security::HttpSecurityConfig`
/// admin_token = "…"          # optional: without it the admin endpoints are refused
/// ```
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Zenoh endpoints the router listens on.
    pub zenoh: Vec<String>,
    /// HTTP listen address (port 0 picks a free port; see [`Server::http_addr`]).
    pub http: String,
    /// Fleet served.
    pub fleet: String,
    /// Minimum time between two published map versions \[ms\].
    pub publish_interval_ms: u64,
    /// Capacity of the receive queue \[samples\].
    pub queue_capacity: usize,
    /// The fleet's occupancy-grid cell size \[mm\]; `None`: the first grid message fixes it.
    pub grid_resolution_mm: Option<u16>,
    /// Publishing the merged grid for ROS 2 over `rmw_zenoh` (off by default).
    pub ros2: Ros2Config,
    /// The durable store's file ([`crate::store`]), created if missing; `None`: the accepted
    /// state lives in memory only and nothing is acknowledged. (`fleetmap-server run` stores in
    /// `fleetmap-server.redb` unless told otherwise.)
    pub store: Option<PathBuf>,
    /// HTTP tokens and limits (`[http_security]`; see [`crate::http_security`]).
    pub http_security: HttpSecurityConfig,
    /// The fleet's certificate directory (`fleetmap-server certs`; layout in
    /// `fleetmap_agent::tls`): the router listens with mutual TLS (every `zenoh` endpoint
    /// `tls/...`) and each robot's certificate may publish only under its own keys
    /// ([`crate::access`]). `None`: plain TCP, no access control (tests, trusted networks).
    pub tls: Option<PathBuf>,
    /// `known`: every robot's map frame is the world frame (robots start at known poses).
    /// `estimate`: robots start anywhere; each robot's `world_from_robot` is estimated from
    /// the maps and sightings ([`crate::alignment`]), and a robot is merged once aligned.
    pub start_poses: StartPoseMode,
    /// With `estimate`: the robot whose frame is the world frame. `None`: the first robot to
    /// send a valid message.
    pub anchor_robot: Option<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            zenoh: vec!["tcp/0.0.0.0:7447".to_owned()],
            http: "0.0.0.0:8080".to_owned(),
            fleet: proto::keys::DEFAULT_FLEET.to_owned(),
            publish_interval_ms: 10,
            queue_capacity: 65_536,
            grid_resolution_mm: None,
            ros2: Ros2Config::default(),
            store: None,
            http_security: HttpSecurityConfig::default(),
            tls: None,
            start_poses: StartPoseMode::Known,
            anchor_robot: None,
        }
    }
}

impl ServerConfig {
    /// Parses a TOML configuration file's text (missing fields take their defaults).
    pub fn from_toml_str(text: &str) -> Result<Self, ServerError> {
        toml::from_str(text).map_err(|e| ServerError::Config(e.to_string()))
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<(), ServerError> {
        if !proto::keys::valid_fleet(&self.fleet) {
            return Err(ServerError::Config(format!("invalid fleet name {:?}", self.fleet)));
        }
        if self.zenoh.is_empty() {
            return Err(ServerError::Config("no zenoh listen endpoint".into()));
        }
        if self.queue_capacity == 0 {
            return Err(ServerError::Config("queue_capacity must be at least 1".into()));
        }
        if let Some(mm) = self.grid_resolution_mm
            && !(proto::GRID_MIN_RESOLUTION_MM..=proto::GRID_MAX_RESOLUTION_MM).contains(&mm)
        {
            return Err(ServerError::Config(format!(
                "grid_resolution_mm {mm} is outside {}..={}",
                proto::GRID_MIN_RESOLUTION_MM,
                proto::GRID_MAX_RESOLUTION_MM
            )));
        }
        if let Some(anchor) = &self.anchor_robot {
            if !proto::keys::valid_robot_id(anchor) {
                return Err(ServerError::Config(format!("anchor_robot {anchor:?} is not a valid robot id")));
            }
            if self.start_poses != StartPoseMode::Estimate {
                return Err(ServerError::Config(format!(
                    "anchor_robot {anchor:?} needs start_poses = \"estimate\" (with known start poses every frame is the world frame)"
                )));
            }
        }
        fleetmap_agent::tls::check_endpoints(&self.zenoh, self.tls.is_some())
            .map_err(|e| ServerError::Config(format!("zenoh: {e}")))?;
        self.ros2.validate().map_err(ServerError::Config)?;
        self.http_security.validate().map_err(ServerError::Config)
    }
}

/// Why the server could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// Invalid configuration.
    #[error("invalid server configuration: {0}")]
    Config(String),
    /// Zenoh failed (configuration, listening, opening).
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The HTTP listener could not be bound.
    #[error("binding HTTP on {addr}: {source}")]
    Http {
        /// The address.
        addr: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The receive path failed.
    #[error(transparent)]
    Ingest(#[from] IngestError),
    /// The durable store could not be opened or read.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// The store's state could not be restored.
    #[error("store {path}: restoring the map: {source}")]
    Restore {
        /// The store's file.
        path: PathBuf,
        /// Why.
        source: RestoreError,
    },
}

/// The zenoh configuration of the server's router: `router` mode listening on `endpoints`,
/// no multicast or gossip scouting (clients connect to the endpoint explicitly), and the
/// transport settings the agents use
/// ([`transport_config`](fleetmap_agent::shell::transport_config): message size limit, lease,
/// congestion timing, each with its reason).
pub fn router_config(endpoints: &[String]) -> Result<zenoh::Config, ServerError> {
    let config = serde_json::json!({
        "mode": "router",
        "listen": { "endpoints": endpoints },
        "connect": { "endpoints": [] },
        "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
        "transport": fleetmap_agent::shell::transport_config(),
    });
    zenoh::Config::from_json5(&config.to_string())
        .map_err(|e| ServerError::Zenoh(format!("router config {config}: {e}")))
}

/// Turns `config` (a [`router_config`]) into a fleet router with mutual TLS from the
/// certificates in `dir` and the fleet's access control ([`crate::access`]) for the robots that
/// have a certificate there.
pub fn secure_router_config(config: &mut zenoh::Config, dir: &Path, fleet: &str) -> Result<(), ServerError> {
    let tls = fleetmap_agent::tls::FleetTls::new(dir);
    let error = |e: anyhow::Error| ServerError::Config(format!("tls {}: {e:#}", dir.display()));
    let section = tls.router_section().map_err(error)?;
    let robots = tls.robots().map_err(error)?;
    if robots.is_empty() {
        return Err(ServerError::Config(format!("tls {}: no robot certificates in robots/", dir.display())));
    }
    let acl = crate::access::fleet_access_control(fleet, &robots);
    // The admin space, read-only, for the router's drop statistics ([`watch_access_denials`]);
    // the access control denies it to every link, so only this process reads it.
    let adminspace = serde_json::json!({ "enabled": true, "permissions": { "read": true, "write": false } });
    for (key, value) in
        [("transport/link/tls", &section), ("access_control", &acl), ("adminspace", &adminspace)]
    {
        config
            .insert_json5(key, &value.to_string())
            .map_err(|e| ServerError::Zenoh(format!("router config {key} = {value}: {e}")))?;
    }
    tracing::info!(dir = %dir.display(), robots = robots.len(), "zenoh over mutual TLS, each robot limited to its own keys");
    Ok(())
}

/// How often [`watch_access_denials`] reads the router's statistics.
const ACCESS_WATCH_PERIOD: Duration = Duration::from_secs(1);

/// Copies the number of messages the router's access control dropped, per client certificate
/// (zenoh's drop statistics in its admin space, `@/<zid>/router/metrics`, per transport, closed
/// ones too), accumulated by a [`crate::access::DenialCounter`], into `counters`, every
/// [`ACCESS_WATCH_PERIOD`] (well within the minute zenoh keeps a closed link's series). Zenoh drops those messages
/// before any subscriber sees them, so this is the only place they can be counted.
async fn watch_access_denials(session: zenoh::Session, counters: Arc<crate::http::IngestCounters>) {
    let selector = format!(
        "@/{}/router/metrics?per_key=false;per_link=false;disconnected=true;compression=false;descriptors=false",
        session.zid()
    );
    let mut denials = crate::access::DenialCounter::default();
    let mut warned = false;
    loop {
        tokio::time::sleep(ACCESS_WATCH_PERIOD).await;
        let text = match read_admin_text(&session, &selector).await {
            Ok(text) => text,
            Err(e) => {
                if !warned {
                    tracing::warn!(%selector, "reading the router's statistics: {e}");
                    warned = true;
                }
                continue;
            }
        };
        match denials.update(&text) {
            Some(grown) => {
                for (certificate, denied) in grown {
                    tracing::warn!(
                        certificate = %certificate,
                        denied,
                        total = denials.totals()[&certificate],
                        "zenoh access control dropped messages sent outside the certificate's keys"
                    );
                }
                counters.set_access_denied(denials.totals().clone());
            }
            None if !warned => {
                tracing::warn!("the router's statistics have no drop counts: {text:.200}");
                warned = true;
            }
            None => {}
        }
    }
}

/// The first reply to `selector` as text.
async fn read_admin_text(session: &zenoh::Session, selector: &str) -> Result<String, String> {
    let replies = session.get(selector).timeout(Duration::from_secs(2)).await.map_err(|e| e.to_string())?;
    let reply = replies.recv_async().await.map_err(|_| "no reply".to_owned())?;
    let sample = reply.result().map_err(|e| format!("error reply: {:?}", e.payload().to_bytes()))?;
    String::from_utf8(sample.payload().to_bytes().into_owned()).map_err(|e| e.to_string())
}

/// A running server. See the [module docs](self).
pub struct Server {
    state: AppState,
    http_addr: SocketAddr,
    session: zenoh::Session,
    ingest: Ingest,
    ros2: Option<Ros2Publisher>,
    acks: Arc<AckTable>,
    ack_queryable: Option<zenoh::query::Queryable<()>>,
    http_task: JoinHandle<()>,
    http_shutdown: tokio::sync::oneshot::Sender<()>,
    /// With TLS: the task copying the router's access-control drop count into the counters.
    access_watch: Option<JoinHandle<()>>,
}

impl Server {
    /// Starts zenoh, the receive path and HTTP.
    pub async fn start(config: &ServerConfig) -> Result<Self, ServerError> {
        config.validate()?;
        let listener = tokio::net::TcpListener::bind(&config.http)
            .await
            .map_err(|source| ServerError::Http { addr: config.http.clone(), source })?;
        let http_addr = listener
            .local_addr()
            .map_err(|source| ServerError::Http { addr: config.http.clone(), source })?;

        let mut zenoh_config = router_config(&config.zenoh)?;
        if let Some(dir) = &config.tls {
            secure_router_config(&mut zenoh_config, dir, &config.fleet)?;
        }
        let session = zenoh::open(zenoh_config)
            .await
            .map_err(|e| ServerError::Zenoh(format!("opening the router on {:?}: {e}", config.zenoh)))?;

        let instance_id = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        let mut state = AppState::new(Arc::new(ArcSwap::from_pointee(MapVersion::empty(instance_id))))
            .with_security(HttpSecurity::new(&config.http_security));
        let mut core = ServerCore::new(CoreConfig {
            fleet: config.fleet.clone(),
            instance_id,
            grid_resolution_mm: config.grid_resolution_mm,
            start_pose: config.start_poses,
            anchor_robot: config.anchor_robot.clone(),
            ..CoreConfig::default()
        });
        let acks = Arc::new(AckTable::default());
        let durability = match &config.store {
            Some(path) => {
                match open_store(path, &config.fleet, &mut core, &acks, state.clock.now_s()).await {
                    Ok(store) => {
                        // Serve the restored map from the moment `start` returns, not from the
                        // fusion task's first publication.
                        if let Some(version) = core.snapshot(state.clock.now_s()) {
                            let number = version.version;
                            state.map.store(Arc::new(version));
                            state.events.published(number);
                        }
                        state.acks = Some(acks.clone());
                        Some((store, acks.clone()))
                    }
                    Err(e) => {
                        let _ = session.close().await;
                        return Err(e);
                    }
                }
            }
            None => None,
        };
        let ack_queryable = match &durability {
            Some(_) => match crate::acks::declare_queryable(&session, &config.fleet, acks.clone()).await {
                Ok(queryable) => Some(queryable),
                Err(e) => {
                    let _ = session.close().await;
                    return Err(ServerError::Zenoh(e));
                }
            },
            None => None,
        };
        let ingest_config = IngestConfig {
            queue_capacity: config.queue_capacity,
            publish_interval: Duration::from_millis(config.publish_interval_ms),
            ..IngestConfig::default()
        };
        let key = proto::keys::robots_wildcard(&config.fleet);
        let ingest = match Ingest::start(&session, &key, core, &state, &ingest_config, durability).await {
            Ok(ingest) => ingest,
            Err(e) => {
                let _ = session.close().await;
                return Err(e.into());
            }
        };

        state.admin = Some(ingest.admin());

        let ros2 = if config.ros2.enabled {
            match Ros2Publisher::start(&session, state.clone(), config.ros2.clone()).await {
                Ok(publisher) => Some(publisher),
                Err(e) => {
                    let _ = ingest.stop().await;
                    let _ = session.close().await;
                    return Err(ServerError::Zenoh(format!("declaring the ROS 2 map publisher: {e}")));
                }
            }
        } else {
            None
        };

        let (http_shutdown, shutdown_rx) = tokio::sync::oneshot::channel::<()>();
        // The peer address is the rate limiter's key.
        let router = app(state.clone()).into_make_service_with_connect_info::<SocketAddr>();
        let http_task = tokio::spawn(async move {
            let serve = axum::serve(listener, router).with_graceful_shutdown(async {
                let _ = shutdown_rx.await;
            });
            if let Err(e) = serve.await {
                tracing::error!("HTTP server failed: {e}");
            }
        });
        let access_watch = config
            .tls
            .is_some()
            .then(|| tokio::spawn(watch_access_denials(session.clone(), state.ingest.clone())));
        tracing::info!(zenoh = ?config.zenoh, http = %http_addr, key = %key, "server running");
        Ok(Self {
            state,
            http_addr,
            session,
            ingest,
            ros2,
            acks,
            ack_queryable,
            http_task,
            http_shutdown,
            access_watch,
        })
    }

    /// Each robot's durably stored watermark, as the ack queryable answers it.
    pub fn acks(&self) -> &AckTable {
        &self.acks
    }

    /// The address HTTP is served on.
    pub fn http_addr(&self) -> SocketAddr {
        self.http_addr
    }

    /// What the HTTP handlers read (latest version, clock, counters).
    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// The latest published map version.
    pub fn latest(&self) -> Arc<MapVersion> {
        self.state.map.load_full()
    }

    /// The server's zenoh session (the router).
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Stops HTTP (letting requests in flight finish), the receive path (applying what is
    /// queued), then zenoh; returns the core with the final state.
    pub async fn shutdown(self) -> Result<ServerCore, ServerError> {
        if let Some(task) = self.access_watch {
            task.abort();
        }
        // Event streams never end by themselves: end them, or HTTP would wait for them.
        self.state.events.close();
        let _ = self.http_shutdown.send(());
        if tokio::time::timeout(Duration::from_secs(5), self.http_task).await.is_err() {
            tracing::warn!("HTTP did not shut down within 5 s");
        }
        if let Some(ros2) = self.ros2 {
            let counters = ros2.stop().await;
            tracing::info!(
                published = counters.published,
                too_large = counters.too_large,
                "ROS 2 map publisher stopped"
            );
        }
        if let Some(queryable) = self.ack_queryable
            && let Err(e) = queryable.undeclare().await
        {
            tracing::warn!("undeclaring the ack queryable: {e}");
        }
        let core = self.ingest.stop().await?;
        self.session.close().await.map_err(|e| ServerError::Zenoh(format!("closing the session: {e}")))?;
        Ok(core)
    }
}

/// Opens the store at `path` (on the blocking pool), restores `core` from it and fills `acks`
/// with the stored watermarks.
async fn open_store(
    path: &std::path::Path,
    fleet: &str,
    core: &mut ServerCore,
    acks: &AckTable,
    now_s: f64,
) -> Result<Store, ServerError> {
    let (path, fleet_name) = (path.to_owned(), fleet.to_owned());
    let opened = tokio::task::spawn_blocking(move || {
        let store = Store::open(&path, &fleet_name)?;
        let stored = store.load()?;
        Ok::<_, StoreError>((store, stored))
    })
    .await
    .map_err(|e| ServerError::Config(format!("opening the store: {e}")))?;
    let (store, stored) = opened?;
    for snapshot in &stored.robots {
        if let Some(seq) = snapshot.robot.stored_seq() {
            acks.advance(&snapshot.robot.robot_id, seq);
        }
    }
    let (robots, landmarks, tiles) = (
        stored.robots.len(),
        stored.robots.iter().map(|r| r.landmarks.len()).sum::<usize>(),
        stored.robots.iter().map(|r| r.tiles.len()).sum::<usize>(),
    );
    core.restore(now_s, stored)
        .map_err(|source| ServerError::Restore { path: store.path().to_owned(), source })?;
    tracing::info!(
        path = %store.path().display(),
        robots,
        landmarks,
        tiles,
        bytes = store.file_bytes(),
        "store opened, map restored"
    );
    Ok(store)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_file_fields_default_and_unknown_fields_fail() {
        let config = ServerConfig::from_toml_str("http = \"127.0.0.1:9000\"\nfleet = \"lab\"\n").unwrap();
        assert_eq!(config.http, "127.0.0.1:9000");
        assert_eq!(config.fleet, "lab");
        assert_eq!(config.zenoh, ServerConfig::default().zenoh);
        config.validate().unwrap();
        assert!(ServerConfig::from_toml_str("htp = \"x\"").is_err());
        let bad = ServerConfig { fleet: "a/b".into(), ..ServerConfig::default() };
        assert!(bad.validate().is_err());
        let grid = ServerConfig::from_toml_str("grid_resolution_mm = 50").unwrap();
        assert_eq!(grid.grid_resolution_mm, Some(50));
        grid.validate().unwrap();
        let bad = ServerConfig { grid_resolution_mm: Some(5), ..ServerConfig::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("grid_resolution_mm 5"));
        let secured = ServerConfig::from_toml_str(
            "[http_security]\nadmin_token = \"0123456789abcdef0123456789abcdef\"\nrate_limit_per_s = 5\n",
        )
        .unwrap();
        assert_eq!(secured.http_security.admin_token.as_deref(), Some("0123456789abcdef0123456789abcdef"));
        assert_eq!(secured.http_security.rate_limit_per_s, 5);
        secured.validate().unwrap();
        let weak = ServerConfig::from_toml_str("[http_security]\nadmin_token = \"secret\"").unwrap();
        assert!(weak.validate().unwrap_err().to_string().contains("admin_token"));
        assert!(ServerConfig::from_toml_str("[http_security]\ntoken = \"x\"").is_err());
        let estimate =
            ServerConfig::from_toml_str("start_poses = \"estimate\"\nanchor_robot = \"r2\"").unwrap();
        assert_eq!(
            (estimate.start_poses, estimate.anchor_robot.as_deref()),
            (StartPoseMode::Estimate, Some("r2"))
        );
        estimate.validate().unwrap();
        let err = ServerConfig::from_toml_str("start_poses = \"guess\"").unwrap_err().to_string();
        assert!(err.contains("guess") && err.contains("estimate"), "{err}");
        let known_with_anchor = ServerConfig { anchor_robot: Some("r2".into()), ..ServerConfig::default() };
        assert!(known_with_anchor.validate().unwrap_err().to_string().contains("start_poses"));
        let bad_anchor = ServerConfig { anchor_robot: Some("r/2".into()), ..estimate };
        assert!(bad_anchor.validate().unwrap_err().to_string().contains("anchor_robot \"r/2\""));
    }

    #[test]
    fn router_config_is_accepted_by_zenoh() {
        router_config(&["tcp/127.0.0.1:7447".to_owned()]).unwrap();
    }
}
