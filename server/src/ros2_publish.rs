//! The shell that publishes the merged grid for ROS 2 (see [`crate::ros2`] for the format):
//! declares the `rmw_zenoh` liveliness tokens on the server's router session, then waits for
//! new map versions and, at most every [`Ros2Config::interval_ms`], encodes the merged grid
//! if it changed (or [`Ros2Config::republish_s`] passed) on the blocking pool and puts it
//! with its attachment. Dropping samples under congestion is right here: each map replaces
//! the previous one.

use std::time::{Duration, SystemTime, UNIX_EPOCH};

use tokio::task::JoinHandle;
use zenoh::qos::{CongestionControl, Priority};

use crate::grid_render::RenderError;
use crate::http::AppState;
use crate::ros2::{self, Ros2Config};

/// What the publisher did, for the log and the tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Ros2Counters {
    /// Maps put.
    pub published: u64,
    /// Grid versions skipped because the grid was too large to publish.
    pub too_large: u64,
}

/// A running publisher; [`Self::stop`] ends it and undeclares its tokens.
pub struct Ros2Publisher {
    task: JoinHandle<Ros2Counters>,
    stop: tokio::sync::oneshot::Sender<()>,
}

impl Ros2Publisher {
    /// Declares the tokens and the publisher on `session` and starts the task.
    pub async fn start(session: &zenoh::Session, state: AppState, config: Ros2Config) -> zenoh::Result<Self> {
        let zid = session.zid().to_string();
        let node_token = session.liveliness().declare_token(config.node_token(&zid)).await?;
        let publisher_token = session.liveliness().declare_token(config.publisher_token(&zid)).await?;
        let publisher = session
            .declare_publisher(config.topic_key())
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::DataLow)
            .await?;
        let gid = ros2::publisher_gid(state.map.load().instance_id, 1);
        let (stop, mut stopped) = tokio::sync::oneshot::channel();
        tracing::info!(key = %config.topic_key(), "publishing the merged grid for ROS 2 (rmw_zenoh)");
        let task = tokio::spawn(async move {
            let mut rx = state.events.subscribe();
            let interval = Duration::from_millis(config.interval_ms);
            let republish = Duration::from_secs_f64(config.republish_s);
            let mut counters = Ros2Counters::default();
            let mut published_grid: Option<u64> = None;
            let mut last_put = tokio::time::Instant::now();
            loop {
                tokio::select! {
                    _ = &mut stopped => break,
                    changed = rx.changed() => if changed.is_err() { break },
                    _ = tokio::time::sleep_until(last_put + republish) => {}
                }
                let version = state.map.load_full();
                let stale = last_put.elapsed() >= republish;
                if published_grid == Some(version.grid.version) && !stale {
                    continue;
                }
                let unix_ns = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
                let frame_id = config.frame_id.clone();
                let grid = version.grid.clone();
                let encoded = tokio::task::spawn_blocking(move || {
                    ros2::occupancy_grid(&grid, &frame_id, unix_ns).map(|message| ros2::encode_cdr(&message))
                })
                .await;
                match encoded {
                    Ok(Ok(bytes)) => {
                        let attachment = ros2::attachment(counters.published as i64 + 1, unix_ns, gid);
                        if let Err(e) = publisher.put(bytes).attachment(attachment).await {
                            tracing::warn!("ROS 2 map put failed: {e}");
                        } else {
                            counters.published += 1;
                        }
                        published_grid = Some(version.grid.version);
                        last_put = tokio::time::Instant::now();
                    }
                    Ok(Err(RenderError::EmptyGrid)) => last_put = tokio::time::Instant::now(),
                    Ok(Err(e)) => {
                        if published_grid != Some(version.grid.version) {
                            tracing::warn!(
                                grid_version = version.grid.version,
                                "not publishing the ROS 2 map: {e}"
                            );
                            counters.too_large += 1;
                        }
                        published_grid = Some(version.grid.version);
                        last_put = tokio::time::Instant::now();
                    }
                    Err(e) => tracing::error!("encoding the ROS 2 map failed: {e}"),
                }
                // At most one map per interval, whatever the version rate.
                tokio::select! {
                    _ = &mut stopped => break,
                    _ = tokio::time::sleep(interval) => {}
                }
            }
            drop(publisher_token);
            drop(node_token);
            counters
        });
        Ok(Self { task, stop })
    }

    /// Stops publishing; returns the counters.
    pub async fn stop(self) -> Ros2Counters {
        let _ = self.stop.send(());
        self.task.await.unwrap_or_default()
    }
}
