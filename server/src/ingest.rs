//! The receive path: zenoh subscriber → bounded queue → fusion task → new map version.
//!
//! The subscriber's callback runs on a zenoh receive thread and must never block it, so it
//! only counts the sample and `try_send`s it into a bounded tokio channel (a full channel
//! drops the sample and counts it in [`IngestCounters::dropped`]; robots' messages are state,
//! so a drop only delays convergence). The fusion task owns the [`ServerCore`]: it drains
//! the channel in batches, applies every sample, and publishes a new [`MapVersion`](crate::map::MapVersion) at most
//! every [`IngestConfig::publish_interval`] (and as soon as that interval has passed after a
//! change), swapping it into the [`MapStore`] the HTTP handlers read.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use zenoh::sample::Sample;

use crate::core::ServerCore;
use crate::http::{AppState, IngestCounters};

/// Tuning of the receive path.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestConfig {
    /// Capacity of the queue between the zenoh callback and the fusion task \[samples\].
    pub queue_capacity: usize,
    /// Minimum time between two published map versions.
    pub publish_interval: Duration,
    /// Most samples applied between two checks of the publish deadline.
    pub batch: usize,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self { queue_capacity: 65_536, publish_interval: Duration::from_millis(10), batch: 1024 }
    }
}

/// Errors of the receive path.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// Zenoh refused the subscription.
    #[error("declaring the zenoh subscriber on {key}: {message}")]
    Subscribe {
        /// The key expression.
        key: String,
        /// Zenoh's error message.
        message: String,
    },
    /// The fusion task panicked.
    #[error("the fusion task panicked")]
    Panicked,
}

/// The running receive path. Dropping it undeclares the subscriber, which ends the task.
pub struct Ingest {
    subscriber: zenoh::pubsub::Subscriber<()>,
    task: JoinHandle<ServerCore>,
}

impl Ingest {
    /// Subscribes to `key_expr` on `session` and spawns the fusion task around `core`,
    /// publishing versions into `state.map`.
    pub async fn start(
        session: &zenoh::Session,
        key_expr: &str,
        core: ServerCore,
        state: &AppState,
        config: &IngestConfig,
    ) -> Result<Self, IngestError> {
        let (tx, rx) = mpsc::channel::<(Instant, Sample)>(config.queue_capacity.max(1));
        let counters = state.ingest.clone();
        let callback_counters = counters.clone();
        let subscriber = session
            .declare_subscriber(key_expr.to_owned())
            .callback(move |sample: Sample| {
                callback_counters.received.fetch_add(1, Ordering::Relaxed);
                if tx.try_send((Instant::now(), sample)).is_err() {
                    callback_counters.dropped.fetch_add(1, Ordering::Relaxed);
                }
            })
            .await
            .map_err(|e| IngestError::Subscribe { key: key_expr.to_owned(), message: e.to_string() })?;
        let task = tokio::spawn(fusion_loop(rx, core, state.clone(), counters, config.clone()));
        Ok(Self { subscriber, task })
    }

    /// Undeclares the subscriber, lets the task apply what is queued and publish a last
    /// version, and returns the core.
    pub async fn stop(self) -> Result<ServerCore, IngestError> {
        if let Err(e) = self.subscriber.undeclare().await {
            tracing::warn!("undeclaring the subscriber: {e}");
        }
        self.task.await.map_err(|_| IngestError::Panicked)
    }
}

/// Owns the core: applies samples in batches, publishes versions.
async fn fusion_loop(
    mut rx: mpsc::Receiver<(Instant, Sample)>,
    mut core: ServerCore,
    state: AppState,
    counters: Arc<IngestCounters>,
    config: IngestConfig,
) -> ServerCore {
    let mut batch = Vec::with_capacity(config.batch);
    // When each sample applied since the last publication arrived: observed as its latency
    // when the version that includes it is published.
    let mut unpublished: Vec<Instant> = Vec::new();
    let mut last_publish = Instant::now() - config.publish_interval;
    let mut drops_reported = 0u64;
    let mut last_drop_warning: Option<Instant> = None;
    loop {
        let received = if core.has_changes() {
            let deadline = last_publish + config.publish_interval;
            match tokio::time::timeout_at(deadline, rx.recv_many(&mut batch, config.batch)).await {
                Ok(n) => n,
                Err(_elapsed) => {
                    publish(&mut core, &state, &counters, &mut unpublished);
                    last_publish = Instant::now();
                    continue;
                }
            }
        } else {
            rx.recv_many(&mut batch, config.batch).await
        };
        if received == 0 {
            break; // the subscriber (the only sender) is gone
        }
        let now_s = state.clock.now_s();
        let handled = batch.len() as u64;
        for (received_at, sample) in batch.drain(..) {
            unpublished.push(received_at);
            let payload = sample.payload().to_bytes();
            if let Err(rejection) = core.handle_keyed_message(now_s, sample.key_expr().as_str(), &payload)
                && rejection.log
            {
                tracing::warn!(
                    robot = %rejection.robot,
                    suppressed = rejection.suppressed,
                    "rejected a message: {}",
                    rejection.reason
                );
            }
        }
        counters.handled.fetch_add(handled, Ordering::Relaxed);
        if !core.has_changes() {
            // Nothing to publish: the current version already reflects these samples.
            observe_latencies(&state, &mut unpublished);
        }
        if last_publish.elapsed() >= config.publish_interval {
            publish(&mut core, &state, &counters, &mut unpublished);
            last_publish = Instant::now();
            let dropped = counters.dropped.load(Ordering::Relaxed);
            if dropped > drops_reported
                && last_drop_warning.is_none_or(|t| t.elapsed() >= Duration::from_secs(10))
            {
                tracing::warn!(
                    dropped_total = dropped,
                    new = dropped - drops_reported,
                    "fusion queue full: samples dropped"
                );
                drops_reported = dropped;
                last_drop_warning = Some(Instant::now());
            }
        }
    }
    publish(&mut core, &state, &counters, &mut unpublished);
    core
}

/// Publishes a version if anything changed; the samples in `unpublished` are then in the
/// published map (or changed nothing), and their latencies are observed.
fn publish(
    core: &mut ServerCore,
    state: &AppState,
    counters: &IngestCounters,
    unpublished: &mut Vec<Instant>,
) {
    if let Some(version) = core.snapshot(state.clock.now_s()) {
        let number = version.version;
        state.map.store(Arc::new(version));
        state.events.published(number);
        counters.published.fetch_add(1, Ordering::Relaxed);
    }
    observe_latencies(state, unpublished);
}

fn observe_latencies(state: &AppState, unpublished: &mut Vec<Instant>) {
    let now = Instant::now();
    for received_at in unpublished.drain(..) {
        state.metrics.observe_fusion_latency(now - received_at);
    }
}
