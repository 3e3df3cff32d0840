//! The receive path: zenoh subscriber → bounded queue → fusion task → new map version.
//!
//! The subscriber's callback runs on a zenoh receive thread and must never block it, so it
//! only counts the sample and `try_send`s it into a bounded tokio channel (a full channel
//! drops the sample and counts it in [`IngestCounters::dropped`]; robots' messages are state,
//! so a drop only delays convergence). The fusion task owns the [`ServerCore`]: it drains
//! the channel in batches, applies every sample, and publishes a new [`MapVersion`](crate::map::MapVersion) at most
//! every [`IngestConfig::publish_interval`] (and as soon as that interval has passed after a
//! change), swapping it into the [`MapStore`](crate::http::MapStore) the HTTP handlers read.
//!
//! With a [`Store`], every publication first persists what changed in the accepted state
//! ([`ServerCore::pending_durable`]) in one store transaction, on tokio's blocking pool, and
//! only after that commit returns advances the robots' watermarks in the [`AckTable`] and
//! publishes the version: what the ack queryable acknowledges, and what HTTP shows, is on disk.
//! A failed commit is logged and retried with the next publication (the core keeps the
//! changes until a commit succeeds).
//!
//! Operator commands ([`AdminCommand`], from the HTTP admin endpoints) reach the core through
//! a second small channel into the same task, so the core keeps one writer; the task applies
//! a command between two batches and publishes its effect at once, before it replies.
//!
//! Grid-alignment searches (up to seconds each, [`crate::grid_alignment`]) do not run in the
//! fusion task: the core queues them ([`ServerCore::run_grid_alignments_elsewhere`]), the task
//! hands them to one worker, which runs them one at a time on tokio's blocking pool (at most
//! one core, whatever the fleet), and their results come back to the task like samples.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use zenoh::sample::Sample;

use crate::acks::AckTable;
use crate::core::{Forgotten, ServerCore};
use crate::grid_alignment::{GridAlignmentJob, GridAlignmentResult};
use crate::http::{AppState, IngestCounters};
use crate::store::Store;

/// Commands waiting for the fusion task beyond this are refused (the sender sees a full
/// channel): an operator's request, not traffic.
const ADMIN_QUEUE_CAPACITY: usize = 16;

/// An operator's request to the fusion task, the only writer of the [`ServerCore`].
#[derive(Debug)]
pub enum AdminCommand {
    /// [`ServerCore::forget_robot`]; `reply` gets its result once applied.
    ForgetRobot {
        /// The robot id.
        robot: String,
        /// What was dropped, `None` for an unknown robot.
        reply: tokio::sync::oneshot::Sender<Option<Forgotten>>,
    },
}

/// Sends [`AdminCommand`]s to the fusion task.
pub type AdminSender = mpsc::Sender<AdminCommand>;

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
    admin: AdminSender,
}

impl Ingest {
    /// Subscribes to `key_expr` on `session` and spawns the fusion task around `core`,
    /// publishing versions into `state.map`; with a `durability` store and ack table, every
    /// version is committed to the store first (see the [module docs](self)).
    pub async fn start(
        session: &zenoh::Session,
        key_expr: &str,
        core: ServerCore,
        state: &AppState,
        config: &IngestConfig,
        durability: Option<(Store, Arc<AckTable>)>,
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
        let (admin, admin_rx) = mpsc::channel(ADMIN_QUEUE_CAPACITY);
        let mut core = core;
        core.run_grid_alignments_elsewhere();
        // Unbounded: the core has at most one search in flight per robot and reference.
        let (grid_jobs, job_rx) = mpsc::unbounded_channel();
        let (result_tx, grid_results) = mpsc::unbounded_channel();
        tokio::spawn(grid_alignment_worker(job_rx, result_tx));
        let fusion =
            Fusion { core, state: state.clone(), counters, durability, commit_failures: 0, grid_jobs };
        let task = tokio::spawn(fusion_loop(rx, admin_rx, grid_results, fusion, config.clone()));
        Ok(Self { subscriber, task, admin })
    }

    /// The sender of operator commands to the fusion task (see [`AppState::admin`]).
    pub fn admin(&self) -> AdminSender {
        self.admin.clone()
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

/// What the fusion task owns: the core, where it publishes, and the store.
struct Fusion {
    core: ServerCore,
    state: AppState,
    counters: Arc<IngestCounters>,
    durability: Option<(Store, Arc<AckTable>)>,
    /// Consecutive failed commits (logged on the first and then every 100th).
    commit_failures: u64,
    /// To the grid-alignment worker.
    grid_jobs: mpsc::UnboundedSender<GridAlignmentJob>,
}

/// A grid-alignment search's result, or the robot index of one whose thread failed.
type GridOutcome = Result<GridAlignmentResult, u32>;

/// Runs grid-alignment searches one at a time on the blocking pool and sends back what each
/// found; ends when the fusion task drops its sender.
async fn grid_alignment_worker(
    mut jobs: mpsc::UnboundedReceiver<GridAlignmentJob>,
    results: mpsc::UnboundedSender<GridOutcome>,
) {
    while let Some(job) = jobs.recv().await {
        let robot = job.robot();
        let outcome = tokio::task::spawn_blocking(move || job.run()).await.map_err(|e| {
            tracing::error!(robot, "a grid-alignment search failed: {e}");
            robot
        });
        if results.send(outcome).is_err() {
            break; // the fusion task is gone
        }
    }
}

/// Owns the core: applies samples in batches, publishes versions.
async fn fusion_loop(
    mut rx: mpsc::Receiver<(Instant, Sample)>,
    mut admin_rx: mpsc::Receiver<AdminCommand>,
    mut grid_results: mpsc::UnboundedReceiver<GridOutcome>,
    mut fusion: Fusion,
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
        let pending = fusion.core.has_changes() || fusion.core.has_pending_durable();
        let deadline = pending.then(|| last_publish + config.publish_interval);
        let received = tokio::select! {
            received = rx.recv_many(&mut batch, config.batch) => received,
            Some(outcome) = grid_results.recv() => {
                let now_s = fusion.state.clock.now_s();
                match outcome {
                    Ok(result) => fusion.core.finish_grid_alignment(now_s, result),
                    Err(robot) => fusion.core.grid_alignment_failed(robot),
                }
                continue;
            }
            Some(command) = admin_rx.recv() => {
                let reply = apply_admin(&mut fusion.core, fusion.state.clock.now_s(), command);
                // The version served when the operator hears back reflects the command.
                fusion.publish(&mut unpublished).await;
                reply.send();
                last_publish = Instant::now();
                continue;
            }
            () = sleep_until(deadline) => {
                fusion.publish(&mut unpublished).await;
                last_publish = Instant::now();
                continue;
            }
        };
        if received == 0 {
            break; // the subscriber (the only sender) is gone
        }
        let now_s = fusion.state.clock.now_s();
        let handled = batch.len() as u64;
        for (received_at, sample) in batch.drain(..) {
            unpublished.push(received_at);
            let payload = sample.payload().to_bytes();
            if let Err(rejection) =
                fusion.core.handle_keyed_message(now_s, sample.key_expr().as_str(), &payload)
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
        fusion.counters.handled.fetch_add(handled, Ordering::Relaxed);
        if !fusion.core.has_changes() && !fusion.core.has_pending_durable() {
            // Nothing to publish: the current version already reflects these samples.
            observe_latencies(&fusion.state, &mut unpublished);
        }
        if last_publish.elapsed() >= config.publish_interval {
            fusion.publish(&mut unpublished).await;
            last_publish = Instant::now();
            let dropped = fusion.counters.dropped.load(Ordering::Relaxed);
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
    fusion.publish(&mut unpublished).await;
    fusion.core
}

impl Fusion {
    /// Persists what changed, then publishes a version if anything changed; the samples in
    /// `unpublished` are then in the published map (or changed nothing), and their latencies
    /// are observed.
    async fn publish(&mut self, unpublished: &mut Vec<Instant>) {
        self.persist().await;
        if let Some(version) = self.core.snapshot(self.state.clock.now_s()) {
            let number = version.version;
            self.state.map.store(Arc::new(version));
            self.state.events.published(number);
            self.counters.published.fetch_add(1, Ordering::Relaxed);
        }
        // The snapshot polled the alignment, which may have queued grid searches.
        for job in self.core.take_grid_alignment_jobs() {
            let robot = job.robot();
            if self.grid_jobs.send(job).is_err() {
                // The worker ended (its task panicked): the search cannot run.
                self.core.grid_alignment_failed(robot);
            }
        }
        observe_latencies(&self.state, unpublished);
    }

    /// Commits the core's pending changes to the store (on the blocking pool: the commit
    /// fsyncs), then advances the acknowledged watermarks. Without a store, forgets them.
    async fn persist(&mut self) {
        if !self.core.has_pending_durable() {
            return;
        }
        let Some((store, acks)) = self.durability.take() else {
            self.core.durable_committed();
            return;
        };
        let batch = self.core.pending_durable();
        let joined = tokio::task::spawn_blocking(move || {
            let mut store = store;
            let result = store.commit(&batch);
            (store, batch, result)
        })
        .await;
        let (store, batch, result) = match joined {
            Ok(done) => done,
            Err(e) => {
                tracing::error!("the store's commit task failed ({e}): continuing without durability");
                return;
            }
        };
        match result {
            Ok(()) => {
                self.core.durable_committed();
                for (robot_id, stored) in batch.stored_seqs() {
                    acks.advance(robot_id, stored);
                }
                if self.commit_failures > 0 {
                    tracing::info!(path = %store.path().display(), "store commits succeed again");
                }
                self.commit_failures = 0;
            }
            Err(e) => {
                if self.commit_failures.is_multiple_of(100) {
                    tracing::error!(
                        failures = self.commit_failures + 1,
                        "{e}; retrying with the next version"
                    );
                }
                self.commit_failures += 1;
            }
        }
        self.durability = Some((store, acks));
    }
}

/// Waits until `deadline`, or forever without one.
async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(deadline) => tokio::time::sleep_until(deadline).await,
        None => std::future::pending().await,
    }
}

/// Applies an operator's command to the core and returns its answer, to be sent once the
/// command's effect is published (so that the version served when the requester hears back
/// already reflects it).
pub fn apply_admin(core: &mut ServerCore, now_s: f64, command: AdminCommand) -> AdminReply {
    match command {
        AdminCommand::ForgetRobot { robot, reply } => {
            let forgotten = core.forget_robot(now_s, &robot);
            if let Some(f) = &forgotten {
                tracing::info!(robot = %robot, epoch = f.epoch, landmarks = f.landmarks, tiles = f.tiles, "robot forgotten");
            }
            AdminReply::ForgetRobot { reply, forgotten }
        }
    }
}

/// The answer to an [`AdminCommand`], held until its effect is published.
#[derive(Debug)]
pub enum AdminReply {
    /// To [`AdminCommand::ForgetRobot`].
    ForgetRobot {
        /// Where the requester waits.
        reply: tokio::sync::oneshot::Sender<Option<Forgotten>>,
        /// What was dropped.
        forgotten: Option<Forgotten>,
    },
}

impl AdminReply {
    /// Sends the answer. A requester that went away is not an error: the command is applied.
    pub fn send(self) {
        match self {
            AdminReply::ForgetRobot { reply, forgotten } => {
                let _ = reply.send(forgotten);
            }
        }
    }
}

fn observe_latencies(state: &AppState, unpublished: &mut Vec<Instant>) {
    let now = Instant::now();
    for received_at in unpublished.drain(..) {
        state.metrics.observe_fusion_latency(now - received_at);
    }
}
