//! The agent's sans-IO occupancy-grid core: odometry and lidar scans in, `GridTiles` messages
//! out.
//!
//! [`GridCore`] owns one robot's grid RBPF ([`GridSlam`], GMapping-style) and decides which
//! tiles of the *best particle's* map to tell the server. Like [`AgentCore`](crate::AgentCore)
//! it never blocks, never reads a clock (time is passed in as `now_s`) and performs no I/O;
//! the shell moves its messages over zenoh on the robot's `grid` key, and `eval_carmen`
//! drives it offline.
//!
//! # What a message carries
//! Each message is a [`proto::GridTiles`]: the robot's pose and the *current* cells of some
//! tiles of its map, each as [`proto::grid::quantize_log_odds`] of the cell's log-odds, packed
//! with [`proto::grid::tiles_fitting`] so that the envelope stays within
//! [`proto::MAX_MESSAGE_BYTES`] whatever the map size. Tiles are state, not increments: the
//! server keeps, per robot and tile, the copy with the largest `(version, seq)`. The budget is
//! split between
//! - tiles changed since they were queued (oldest change first): after every update the
//!   tiles of [`OccupancyGrid::tiles_changed_since`] the revision last looked at join a dirty
//!   queue (once each, in order of their version), and
//! - a round-robin share cycling over all tiles (anti-entropy): changed tiles may fill the
//!   message only up to [`GridCoreConfig::anti_entropy_bytes`] before its end, and every
//!   message carries at least one round-robin tile (if the changed tiles leave no room for it,
//!   the last changed ones go back to the front of the queue). So every tile is re-sent within
//!   `tiles_total` messages at worst, and after any loss the server converges to the robot's
//!   current map.
//!
//! # Best-particle switches and tile versions
//! Grid revisions only compare along one particle's lineage ([`GridSlam::best_epoch`]). When
//! the best epoch changes, every tile of the new best map whose cells differ from the ones
//! last published for it is queued again, and every tile the server may hold but the new map
//! lacks is sent as all-unknown cells (a retraction, kept in the round-robin cycle like any
//! tile). Particles descend from common ancestors and share their tiles copy-on-write, so most
//! of a new best map is what was already published: on the Intel log, where the best lineage
//! changes on most updates, comparing the contents cut the tiles sent several-fold
//! (`docs/BENCHMARKS.md`).
//!
//! The version sent for a tile is **the publisher's own per-tile counter**, not the grid's:
//! for each tile the core remembers the version it last published and the content that
//! version stood for (`(best_epoch, tile.version)`, and the cells). A re-send of the same
//! content (the same source, or other sources with equal cells) keeps the version; new content
//! gets `max(last_published + 1, tile.version)`. Within one lineage
//! this equals the grid revision (readable in logs, and the grid's versions grow anyway);
//! across a switch to a lineage whose tile versions are *lower* it still grows by one per
//! change. Hence the published version of every tile is strictly increasing with its content,
//! and the server's LWW by `(version, seq)` can never keep a stale tile of an abandoned
//! lineage. (Packing `(best_epoch, tile.version)` into the `u32` was the alternative: it is
//! monotone too, since epochs only grow, but it splits 32 bits between two unbounded
//! counters, so one of them eventually overflows; the counter needs one `u32` per tile and
//! grows only when the tile's content changes.) A lineage's `(best_epoch, tile.version)`
//! names its content exactly, because epochs are never reused.
//!
//! # Acknowledgements
//! Like [`AgentCore::handle_ack`](crate::AgentCore::handle_ack) for landmarks, the core
//! remembers per tile the seq of the last message that carried it, and
//! [`GridCore::handle_ack`] (the server's durably stored `(epoch, seq)` of this robot, asked on
//! every (re)connection) queues again every tile last sent after it — all of them if the server
//! holds nothing of this epoch — so the tail lost while the link or the server was down goes
//! out at once instead of waiting up to `tiles_total` messages for the round-robin. A tile the
//! best map no longer has goes again as all-unknown (it is in the retracted set already). The
//! queue holds tiles, not messages, so the resend is bounded by the map. Losses below the
//! watermark, and ack-queued tiles whose content a best-lineage switch shows unchanged, are
//! left to the round-robin.
//!
//! # Sequence numbers
//! The core numbers its messages from its own counter. `seq` orders all of a robot's
//! messages, so an agent that also publishes landmark messages must not run a second counter:
//! it builds grid messages with [`GridCore::build_message_with_seq`] from its one counter.
//! The grid-only agent (`run --filter grid-rbpf`) uses [`GridCore::poll_outbound`].

use fleetmap_proto as proto;
use fleetmap_slam::Pose2;
use fleetmap_slam::grid::{OccupancyGrid, Scan, TILE_CELLS, Tile, TileIndex};
use fleetmap_slam::gridslam::{GridSlam, GridSlamConfig, GridSlamError, UpdateOutcome};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, BTreeSet, HashSet, VecDeque};
use std::sync::Arc;

/// Why the grid core refused an input or a configuration.
#[derive(Debug, thiserror::Error)]
pub enum GridCoreError {
    /// The grid RBPF rejected the input (non-finite pose, invalid scan, ...).
    #[error("grid SLAM rejected input: {0}")]
    Slam(#[from] GridSlamError),
    /// Time went backwards.
    #[error("time went backwards: {now_s} s after {last_s} s")]
    TimeWentBackwards {
        /// The new time.
        now_s: f64,
        /// The previous time.
        last_s: f64,
    },
    /// The configuration is unusable.
    #[error("invalid grid core configuration: {0}")]
    Config(String),
}

/// How a grid core publishes.
#[derive(Debug, Clone, PartialEq)]
pub struct GridCoreConfig {
    /// This robot's id (see [`proto::keys::valid_robot_id`]).
    pub robot_id: String,
    /// Incarnation; a new value tells the server to discard this robot's old tiles.
    pub epoch: u64,
    /// Minimum time between two messages \[s\].
    pub publish_period_s: f64,
    /// Bytes of every message's tile budget kept free of changed tiles for the round-robin
    /// share ([`proto::codec::GRID_TILE_BUDGET_BYTES`] in total). Default 512: one to three
    /// typical compressed tiles.
    pub anti_entropy_bytes: usize,
}

impl Default for GridCoreConfig {
    fn default() -> Self {
        Self { robot_id: "r1".into(), epoch: 0, publish_period_s: 0.5, anti_entropy_bytes: 512 }
    }
}

impl GridCoreConfig {
    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), GridCoreError> {
        crate::core::check_publisher_config(&self.robot_id, self.publish_period_s)
            .map_err(GridCoreError::Config)?;
        if self.anti_entropy_bytes > proto::codec::GRID_TILE_BUDGET_BYTES {
            return Err(GridCoreError::Config(format!(
                "anti_entropy_bytes {} exceeds the tile budget of {} bytes",
                self.anti_entropy_bytes,
                proto::codec::GRID_TILE_BUDGET_BYTES
            )));
        }
        Ok(())
    }
}

/// The cell size of `grid_slam` in whole millimetres, if the wire format can carry it.
pub fn resolution_mm(resolution_m: f64) -> Option<u16> {
    let mm = (resolution_m * 1000.0).round();
    let in_range =
        (f64::from(proto::GRID_MIN_RESOLUTION_MM)..=f64::from(proto::GRID_MAX_RESOLUTION_MM)).contains(&mm);
    (in_range && (resolution_m * 1000.0 - mm).abs() < 1e-6).then_some(mm as u16)
}

/// What content a published tile version stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum TileSource {
    /// Tile version `version` of the best map of lineage `epoch`.
    Map { epoch: u64, version: u32 },
    /// All-unknown cells: the current best map has no such tile.
    Retracted,
}

/// What the server may hold for a tile.
#[derive(Debug, Clone)]
struct Published {
    version: u32,
    source: TileSource,
    /// The cells that version carried (compared on a lineage switch).
    cells: Box<proto::TileCells>,
    /// The map tile they were quantized from: a new lineage that still shares it
    /// ([`OccupancyGrid::shared_tile`]) has the same cells, known without quantizing them again.
    origin: Option<Arc<Tile>>,
}

/// One robot's grid RBPF and its outbound tile policy. See the [module docs](self).
pub struct GridCore {
    config: GridCoreConfig,
    slam: GridSlam<ChaCha8Rng>,
    robot_from_sensor: Pose2,
    resolution_mm: u16,
    next_seq: u64,
    last_time_s: Option<f64>,
    last_publish_s: Option<f64>,
    /// Odometry since the last scan, `previous_from_current` ([`GridCore::handle_odometry`]).
    pending_odometry: Pose2,
    /// Best epoch the dirty queue refers to.
    tracked_epoch: u64,
    /// Revision of the best map up to which changes are queued.
    queued_revision: u32,
    /// Tiles changed since last sent, oldest change first, without duplicates.
    dirty_queue: VecDeque<TileIndex>,
    dirty_set: HashSet<TileIndex>,
    /// Next tile (≥, in raster order) for round-robin anti-entropy.
    round_robin_from: TileIndex,
    /// Per tile, the version last published and what it stood for.
    published: BTreeMap<TileIndex, Published>,
    /// Published tiles the best map does not have (sent as all-unknown).
    retracted: BTreeSet<TileIndex>,
    /// Per published tile, the `seq` of the last message that carried it.
    last_sent_seq: BTreeMap<TileIndex, u64>,
}

/// What [`GridCore::handle_ack`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GridAckOutcome {
    /// Tiles last sent after the acknowledged message were queued to be sent again.
    Resend {
        /// Tiles of the best map queued again.
        tiles: usize,
        /// Tiles it no longer has, queued again as all-unknown.
        retractions: usize,
    },
    /// The server holds a *newer* epoch of this robot: it ignores this agent's messages as
    /// stale (another agent with this robot id, or a restart without the state file).
    NewerEpochOnServer {
        /// The server's epoch.
        server_epoch: u64,
    },
}

impl GridCore {
    /// A core around a grid RBPF `config` starting at `initial_pose` (`world_from_robot`)
    /// with its own random number generator `rng`, for a lidar mounted at `robot_from_sensor`.
    pub fn new(
        config: GridCoreConfig,
        slam_config: GridSlamConfig,
        initial_pose: Pose2,
        robot_from_sensor: Pose2,
        rng: ChaCha8Rng,
    ) -> Result<Self, GridCoreError> {
        config.validate()?;
        let resolution_mm = resolution_mm(slam_config.grid.resolution_m).ok_or_else(|| {
            GridCoreError::Config(format!(
                "grid resolution {} m is not a whole number of millimetres in {}..={} mm",
                slam_config.grid.resolution_m,
                proto::GRID_MIN_RESOLUTION_MM,
                proto::GRID_MAX_RESOLUTION_MM
            ))
        })?;
        if !robot_from_sensor.is_finite() {
            return Err(GridCoreError::Config(format!(
                "robot_from_sensor {robot_from_sensor:?} is not finite"
            )));
        }
        let slam = GridSlam::new(slam_config, initial_pose, rng)?;
        let tracked_epoch = slam.best_epoch();
        Ok(Self {
            config,
            slam,
            robot_from_sensor,
            resolution_mm,
            next_seq: 0,
            last_time_s: None,
            last_publish_s: None,
            pending_odometry: Pose2::identity(),
            tracked_epoch,
            queued_revision: 0,
            dirty_queue: VecDeque::new(),
            dirty_set: HashSet::new(),
            round_robin_from: TileIndex::new(i32::MIN, i32::MIN),
            published: BTreeMap::new(),
            retracted: BTreeSet::new(),
            last_sent_seq: BTreeMap::new(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &GridCoreConfig {
        &self.config
    }

    /// The grid RBPF (read-only).
    pub fn slam(&self) -> &GridSlam<ChaCha8Rng> {
        &self.slam
    }

    /// The best particle's map.
    pub fn map(&self) -> &OccupancyGrid {
        self.slam.map()
    }

    /// The best particle's pose, `world_from_robot`.
    pub fn pose(&self) -> Pose2 {
        self.slam.pose()
    }

    /// Sequence number the next message from [`GridCore::poll_outbound`] will carry.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Continues numbering at `seq` or later (a restarted agent starts after the seqs it
    /// reserved before, see `state.rs`); never moves the sequence back.
    pub fn skip_to_seq(&mut self, seq: u64) {
        self.next_seq = self.next_seq.max(seq);
    }

    /// Tiles waiting in the changed queue.
    pub fn dirty_count(&self) -> usize {
        self.dirty_queue.len()
    }

    fn advance_clock(&mut self, now_s: f64) -> Result<(), GridCoreError> {
        if !now_s.is_finite() {
            return Err(GridCoreError::Config(format!("now_s {now_s} is not finite")));
        }
        if let Some(last_s) = self.last_time_s
            && now_s < last_s
        {
            return Err(GridCoreError::TimeWentBackwards { now_s, last_s });
        }
        self.last_time_s = Some(now_s);
        Ok(())
    }

    /// An odometry increment `previous_from_current` (robot frame) ending at `now_s` without a
    /// scan: kept until the next [`GridCore::handle_scan`], which composes it first.
    pub fn handle_odometry(&mut self, now_s: f64, odometry_delta: &Pose2) -> Result<(), GridCoreError> {
        if !odometry_delta.is_finite() {
            return Err(GridCoreError::Config(format!("odometry delta {odometry_delta:?} is not finite")));
        }
        self.advance_clock(now_s)?;
        self.pending_odometry = self.pending_odometry.compose(odometry_delta);
        Ok(())
    }

    /// The odometry increment `previous_from_current` (robot frame) since the last
    /// `handle_odometry` and the scan taken at its end, at `now_s`. An `Err` changes nothing
    /// (but the clock).
    pub fn handle_scan(
        &mut self,
        now_s: f64,
        odometry_delta: &Pose2,
        scan: &Scan,
    ) -> Result<UpdateOutcome, GridCoreError> {
        self.advance_clock(now_s)?;
        let delta = self.pending_odometry.compose(odometry_delta);
        let outcome = self.slam.update(&delta, scan, &self.robot_from_sensor)?;
        self.pending_odometry = Pose2::identity();
        if !matches!(outcome, UpdateOutcome::Skipped { .. }) {
            self.queue_changes();
        }
        Ok(outcome)
    }

    /// Messages after which the whole current map has been sent once more: the changed queue
    /// (each message takes at least one of its tiles) and then one round-robin pass (each
    /// message carries at least one round-robin tile).
    pub fn flush_message_count(&self) -> usize {
        self.dirty_queue.len() + self.slam.map().tile_count() + self.retracted.len() + 1
    }

    /// Queues the tiles the best map changed since the last call; everything after a switch
    /// of the best lineage.
    fn queue_changes(&mut self) {
        let epoch = self.slam.best_epoch();
        let map = self.slam.map();
        if epoch != self.tracked_epoch {
            // A different lineage: its revisions say nothing about what was sent.
            self.tracked_epoch = epoch;
            self.dirty_queue.clear();
            self.dirty_set.clear();
            // Tiles the new lineage shares with what was published (the common ancestry's, which
            // copy-on-write keeps identical) are not queued: only their source is re-labelled, so
            // they keep their version. The round-robin still re-sends them as anti-entropy.
            let mut all: Vec<(u32, TileIndex)> = Vec::new();
            for (index, tile) in map.tiles() {
                let same_storage = |p: &Published| {
                    p.origin.as_ref().is_some_and(|origin| map.holds_tile_storage(index, origin))
                };
                match self.published.get_mut(&index) {
                    Some(p) if same_storage(p) || *p.cells == quantized_cells(tile.log_odds()) => {
                        p.source = TileSource::Map { epoch, version: tile.version() };
                    }
                    _ => all.push((tile.version(), index)),
                }
            }
            let missing: Vec<TileIndex> = self
                .published
                .iter()
                .filter(|(i, p)| map.tile(**i).is_none() && p.source != TileSource::Retracted)
                .map(|(i, _)| *i)
                .collect();
            all.sort_unstable();
            for (_, index) in all {
                self.retracted.remove(&index);
                self.dirty_set.insert(index);
                self.dirty_queue.push_back(index);
            }
            for index in missing {
                self.retracted.insert(index);
                self.dirty_set.insert(index);
                self.dirty_queue.push_back(index);
            }
        } else {
            let mut changed: Vec<(u32, TileIndex)> =
                map.tiles_changed_since(self.queued_revision).map(|(i, t)| (t.version(), i)).collect();
            changed.sort_unstable();
            for (_, index) in changed {
                self.retracted.remove(&index);
                if self.dirty_set.insert(index) {
                    self.dirty_queue.push_back(index);
                }
            }
        }
        self.queued_revision = self.slam.map().revision();
    }

    /// The next message, if one is due at `now_s` and there is any tile to send.
    pub fn poll_outbound(&mut self, now_s: f64) -> Option<proto::Envelope> {
        if let Some(last) = self.last_publish_s
            && now_s - last < self.config.publish_period_s
        {
            return None;
        }
        if self.slam.map().tile_count() == 0 && self.retracted.is_empty() {
            return None;
        }
        self.last_publish_s = Some(now_s);
        Some(self.build_message(now_s))
    }

    /// Takes the server's acknowledgement: `stored` is the highest `(epoch, seq)` of this robot
    /// it has durably stored (`None`: nothing). Every tile last sent in a later message of this
    /// epoch (all of them, if the server holds nothing of this epoch) is queued again; see the
    /// [module docs](self).
    pub fn handle_ack(&mut self, stored: Option<proto::StoredSeq>) -> GridAckOutcome {
        let acked_seq = match stored {
            Some(s) if s.epoch > self.config.epoch => {
                return GridAckOutcome::NewerEpochOnServer { server_epoch: s.epoch };
            }
            Some(s) if s.epoch == self.config.epoch => Some(s.seq),
            _ => None,
        };
        let (mut tiles, mut retractions) = (0, 0);
        for (&index, &seq) in &self.last_sent_seq {
            if acked_seq.is_some_and(|acked| seq <= acked) {
                continue;
            }
            if self.slam.map().tile(index).is_some() {
                tiles += 1;
            } else {
                // Published and gone from the best map: `entry` sends it as all-unknown.
                self.retracted.insert(index);
                retractions += 1;
            }
            if self.dirty_set.insert(index) {
                self.dirty_queue.push_back(index);
            }
        }
        GridAckOutcome::Resend { tiles, retractions }
    }

    /// Builds a message now with the core's own sequence counter, regardless of the period.
    pub fn build_message(&mut self, now_s: f64) -> proto::Envelope {
        let seq = self.next_seq;
        self.next_seq += 1;
        self.build_message_with_seq(now_s, seq)
    }

    /// Builds a message now carrying `seq` (from the agent's one counter, see the module docs).
    pub fn build_message_with_seq(&mut self, now_s: f64, seq: u64) -> proto::Envelope {
        let budget = proto::codec::GRID_TILE_BUDGET_BYTES;
        let changed_budget = budget - self.config.anti_entropy_bytes;
        let mut entries: Vec<proto::TileEntry> = Vec::new();
        let mut chosen: Vec<TileIndex> = Vec::new();
        let mut used = 0usize;

        // Changed tiles, oldest change first, up to the changed share (a first tile larger
        // than the share still goes: it always fits the whole budget).
        while entries.len() < proto::MAX_GRID_TILES - 1 {
            let Some(&index) = self.dirty_queue.front() else { break };
            let entry = self.entry(index);
            let len = entry.encoded_len();
            if used + len > changed_budget && !(entries.is_empty() && len <= budget) {
                break;
            }
            self.dirty_queue.pop_front();
            self.dirty_set.remove(&index);
            used += len;
            entries.push(entry);
            chosen.push(index);
        }

        // Round-robin over every tile (the map's and the retracted ones) in raster order.
        let cycle: Vec<TileIndex> = {
            let mut all: Vec<TileIndex> =
                self.slam.map().tiles().map(|(i, _)| i).chain(self.retracted.iter().copied()).collect();
            all.sort_unstable();
            all
        };
        if !cycle.is_empty() {
            let start = cycle.partition_point(|&i| i < self.round_robin_from);
            let mut taken_round_robin = 0usize;
            for k in 0..cycle.len() {
                let index = cycle[(start + k) % cycle.len()];
                if chosen.contains(&index) {
                    continue;
                }
                let entry = self.entry(index);
                let len = entry.encoded_len();
                if taken_round_robin == 0 {
                    // At least one round-robin tile per message: give back changed tiles
                    // (to the front of the queue, in order) until it fits.
                    while used + len > budget || entries.len() >= proto::MAX_GRID_TILES {
                        let (Some(back), Some(back_index)) = (entries.pop(), chosen.pop()) else { break };
                        used -= back.encoded_len();
                        if self.dirty_set.insert(back_index) {
                            self.dirty_queue.push_front(back_index);
                        }
                    }
                } else if used + len > budget || entries.len() >= proto::MAX_GRID_TILES {
                    break;
                }
                used += len;
                entries.push(entry);
                chosen.push(index);
                taken_round_robin += 1;
                self.round_robin_from = TileIndex::new(index.x.wrapping_add(1), index.y);
                if index.x == i32::MAX {
                    self.round_robin_from = TileIndex::new(i32::MIN, index.y.wrapping_add(1));
                }
            }
        }
        debug_assert_eq!(proto::grid::tiles_fitting(&entries), entries.len());
        // `tiles_fitting` is the wire's own rule; never send more than it allows.
        entries.truncate(proto::grid::tiles_fitting(&entries));
        for entry in &entries {
            self.last_sent_seq.insert(TileIndex::new(entry.tile_x, entry.tile_y), seq);
        }

        let pose = self.slam.pose();
        proto::Envelope::new(
            self.config.robot_id.clone(),
            self.config.epoch,
            seq,
            now_s,
            proto::Body::GridTiles(proto::GridTiles {
                pose: proto::PoseEstimate {
                    pose: [pose.x, pose.y, fleetmap_slam::wrap_angle(pose.theta)],
                    cov: particle_covariance(&self.slam),
                },
                resolution_mm: self.resolution_mm,
                tile_cells: proto::GRID_TILE_CELLS as u16,
                tiles_total: u32::try_from(self.slam.map().tile_count()).unwrap_or(u32::MAX),
                tiles: entries,
            }),
        )
    }

    /// The entry of tile `index` as the best map has it now (all-unknown if it has none), with
    /// its published version (module docs).
    fn entry(&mut self, index: TileIndex) -> proto::TileEntry {
        let origin = self.slam.map().shared_tile(index);
        let (source, cells) = match origin.as_deref() {
            Some(tile) => (
                TileSource::Map { epoch: self.tracked_epoch, version: tile.version() },
                quantized_cells(tile.log_odds()),
            ),
            None => (TileSource::Retracted, [0i8; proto::GRID_TILE_CELL_COUNT]),
        };
        let grid_version = match source {
            TileSource::Map { version, .. } => version,
            TileSource::Retracted => 0,
        };
        let version = match self.published.get(&index) {
            Some(p) if p.source == source || *p.cells == cells => p.version,
            Some(p) => p.version.saturating_add(1).max(grid_version),
            None => grid_version.max(1),
        };
        self.published.insert(index, Published { version, source, cells: Box::new(cells), origin });
        proto::TileEntry::from_cells(index.x, index.y, version, &cells)
    }
}

/// [`proto::grid::quantize_log_odds`] of every cell (the grid's and the wire's tiles share the
/// row-major layout `iy · 32 + ix`).
pub fn quantized_cells(log_odds: &[f32; TILE_CELLS]) -> proto::TileCells {
    proto::grid::quantize_tile(log_odds)
}

/// The weighted covariance of the particles' poses `[xx, xy, xθ, yy, yθ, θθ]` (heading
/// differences wrapped around the best pose), with a floor of 1e-9 on the variances.
fn particle_covariance(slam: &GridSlam<ChaCha8Rng>) -> [f64; 6] {
    let particles = slam.particles();
    let max_log = particles.iter().map(|p| p.log_weight).fold(f64::NEG_INFINITY, f64::max);
    let weights: Vec<f64> = particles.iter().map(|p| (p.log_weight - max_log).exp()).collect();
    let total: f64 = weights.iter().sum();
    if !(total.is_finite() && total > 0.0) {
        return [1e-9, 0.0, 0.0, 1e-9, 0.0, 1e-9];
    }
    let best = slam.best_particle().world_from_robot;
    let offsets: Vec<[f64; 3]> = particles
        .iter()
        .map(|p| {
            let q = p.world_from_robot;
            [q.x, q.y, best.theta + fleetmap_slam::wrap_angle(q.theta - best.theta)]
        })
        .collect();
    let mut mean = [0.0; 3];
    for (o, w) in offsets.iter().zip(&weights) {
        for k in 0..3 {
            mean[k] += w * o[k] / total;
        }
    }
    let mut c = [0.0; 6];
    for (o, w) in offsets.iter().zip(&weights) {
        let d = [o[0] - mean[0], o[1] - mean[1], o[2] - mean[2]];
        let w = w / total;
        c[0] += w * d[0] * d[0];
        c[1] += w * d[0] * d[1];
        c[2] += w * d[0] * d[2];
        c[3] += w * d[1] * d[1];
        c[4] += w * d[1] * d[2];
        c[5] += w * d[2] * d[2];
    }
    for k in [0, 3, 5] {
        c[k] = c[k].max(1e-9);
    }
    if c.iter().all(|v| v.is_finite()) { c } else { [1e-9, 0.0, 0.0, 1e-9, 0.0, 1e-9] }
}
