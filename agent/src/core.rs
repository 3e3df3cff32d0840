//! The agent's sans-IO core: sensor data and time in, outgoing messages out.
//!
//! [`AgentCore`] owns one robot's local SLAM estimator and decides what to tell the server.
//! It never blocks, never reads a clock (time is passed in as `now_s`) and performs no I/O;
//! the shell (`shell.rs`) moves its messages over zenoh, and `eval` drives it offline.
//!
//! # What a message carries
//! Each message is a [`proto::LandmarkInfo`]: the robot's *current* marginal information
//! (`Λ = Σ⁻¹`, `η = Λμ`, robot pose marginalized out) about at most
//! [`proto::MAX_LANDMARK_ENTRIES`] landmarks. Entries are state, not increments, so the server
//! keeps the newest entry per (robot, landmark) and a lost, duplicated or reordered message
//! cannot corrupt the fused map. The budget is split between
//! - landmarks that changed since they were last sent (oldest change first), and
//! - a fixed share ([`AgentConfig::anti_entropy_entries`]) cycling round-robin through all
//!   landmarks, so that the server converges after losses (anti-entropy).
//!
//! Landmarks the estimator deleted after they were sent (e.g. FastSLAM's best particle
//! changed) are retracted with a zero-information entry (a tombstone). The first retraction
//! goes in the changed share; afterwards the tombstone stays in the round-robin cycle for
//! [`TOMBSTONE_RESENDS`] more passes, so a lost retraction is repeated like any lost entry,
//! and is then forgotten, so that deleted ids do not lengthen the cycle forever. A landmark
//! that comes back (the same id is live again) drops its tombstone.
//!
//! # Acknowledgements
//! The core remembers, per landmark, the sequence number of the last message that carried
//! it (live or retracted). [`AgentCore::handle_ack`] takes what the server reports to have
//! durably stored of this robot (its highest stored `(epoch, seq)`, asked by the shell on
//! every (re)connection) and marks changed again every landmark last sent after that, so the
//! tail of messages lost while the link or the server was down is resent at once instead of
//! waiting for the round-robin. Losses *below* the watermark (a lost message followed by a
//! stored one) are left to the round-robin, as before. The pending state is the core's own
//! changed set: latest state per landmark, so however long the outage, what is resent is
//! bounded by the map, not by the number of messages missed.
//!
//! # A restarted agent's outbox
//! An agent restarted into the same epoch hands the core what its outbox held
//! ([`AgentCore::queue_replay`]): entries it built before the crash that the server had not
//! acknowledged. They go first, in the changed share of the next messages, and the core's own
//! entry of a landmark supersedes them (`replay.rs`).
//!
//! # Robot sightings
//! [`AgentCore::handle_robot_sighting`] records another robot seen (with the filter's pose and
//! covariance at that moment); [`AgentCore::poll_sightings`] gives the
//! [`proto::RobotSightings`] messages that carry them, on their own budget and period (see
//! [`crate::sightings`]). They share the robot's `seq` numbering with the landmark messages.

use crate::sightings::{SightingConfig, SightingOutbox, SightingOutboxStats, pose_estimate};
use fleetmap_proto as proto;
use fleetmap_slam::{
    Estimator, LandmarkId, Observation, RangeBearing, SlamError, UpdateReport, VelocityControl,
};
use std::collections::{BTreeMap, BTreeSet, HashSet, VecDeque};

use crate::replay::Replay;

/// The merge of sorted, disjoint live ids and tombstone ids, each tagged `true` if a tombstone.
fn merge_sorted(
    live: &[LandmarkId],
    tombstones: impl Iterator<Item = LandmarkId>,
) -> Vec<(LandmarkId, bool)> {
    let mut merged: Vec<(LandmarkId, bool)> =
        live.iter().map(|&id| (id, false)).chain(tombstones.map(|id| (id, true))).collect();
    merged.sort_unstable();
    merged
}

/// How many times a retraction is repeated by the round-robin cycle after it was first sent:
/// the server keeps a deleted landmark only if the first copy and all of these are lost
/// (`p⁹` for independent losses with probability `p`).
pub const TOMBSTONE_RESENDS: u32 = 8;

/// Why the core refused an input.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The estimator rejected the input (non-finite value, negative time step, ...).
    #[error("estimator rejected input: {0}")]
    Estimator(#[from] SlamError),
    /// Time went backwards.
    #[error("time went backwards: {now_s} s after {last_s} s")]
    TimeWentBackwards {
        /// The new time.
        now_s: f64,
        /// The previous time.
        last_s: f64,
    },
    /// The configuration is unusable.
    #[error("invalid agent configuration: {0}")]
    Config(String),
    /// A robot sighting that cannot be sent (its robot id, or its measurement).
    #[error("robot sighting at {t_s} s of {observed:?}: {reason}")]
    Sighting {
        /// Its time \[s\].
        t_s: f64,
        /// The robot id it names.
        observed: String,
        /// What is wrong.
        reason: String,
    },
}

/// How an agent publishes.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentConfig {
    /// This robot's id (see [`proto::keys::valid_robot_id`]).
    pub robot_id: String,
    /// Incarnation; a new value tells the server to discard this robot's old contributions.
    pub epoch: u64,
    /// Minimum time between two messages \[s\].
    pub publish_period_s: f64,
    /// Entries per message (≤ [`proto::MAX_LANDMARK_ENTRIES`]).
    pub max_entries: usize,
    /// Entries of every message reserved for round-robin anti-entropy.
    pub anti_entropy_entries: usize,
    /// Id space of the estimator's landmark ids: `Global` when correspondences are known
    /// fleet-wide (simulator known-ID mode, barcodes), `Local` when the estimator assigns ids.
    pub scope: proto::IdScope,
    /// How robot sightings are published.
    pub sightings: SightingConfig,
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            robot_id: "r1".into(),
            epoch: 0,
            publish_period_s: 0.5,
            max_entries: proto::MAX_LANDMARK_ENTRIES,
            anti_entropy_entries: 4,
            scope: proto::IdScope::Global,
            sightings: SightingConfig::default(),
        }
    }
}

/// The checks every publisher's configuration shares: a robot id that is valid in a key
/// expression, and a finite, non-negative publish period. `Err` says which and why.
pub(crate) fn check_publisher_config(robot_id: &str, publish_period_s: f64) -> Result<(), String> {
    if !proto::keys::valid_robot_id(robot_id) {
        return Err(format!("invalid robot id {robot_id:?}"));
    }
    if !(publish_period_s.is_finite() && publish_period_s >= 0.0) {
        return Err(format!("publish_period_s {publish_period_s} must be >= 0"));
    }
    Ok(())
}

impl AgentConfig {
    /// Checks the configuration.
    pub fn validate(&self) -> Result<(), AgentError> {
        check_publisher_config(&self.robot_id, self.publish_period_s).map_err(AgentError::Config)?;
        if self.max_entries == 0 || self.max_entries > proto::MAX_LANDMARK_ENTRIES {
            return Err(AgentError::Config(format!(
                "max_entries {} must be in 1..={}",
                self.max_entries,
                proto::MAX_LANDMARK_ENTRIES
            )));
        }
        if self.anti_entropy_entries > self.max_entries {
            return Err(AgentError::Config("anti_entropy_entries exceeds max_entries".into()));
        }
        self.sightings.validate().map_err(AgentError::Config)
    }
}

/// One robot's local SLAM and its outbound message policy.
pub struct AgentCore {
    config: AgentConfig,
    estimator: Box<dyn Estimator + Send>,
    next_seq: u64,
    last_time_s: Option<f64>,
    last_publish_s: Option<f64>,
    /// Landmarks changed since last sent, oldest change first, without duplicates.
    dirty_queue: VecDeque<LandmarkId>,
    dirty_set: HashSet<LandmarkId>,
    /// Next landmark id (≥) for round-robin anti-entropy.
    round_robin_from: LandmarkId,
    /// Landmarks the server may hold an entry for (sent and not retracted).
    sent: BTreeSet<LandmarkId>,
    /// Retracted landmarks still in the round-robin cycle, with the resends they have left.
    tombstones: BTreeMap<LandmarkId, u32>,
    /// Per landmark the server may hold an entry for (live or tombstone), the `seq` of the
    /// last message that carried it.
    last_sent_seq: BTreeMap<LandmarkId, u64>,
    /// An earlier run's entries to send again ([`AgentCore::queue_replay`]).
    replay: Replay,
    /// Recent robot sightings still to be sent.
    sightings: SightingOutbox,
}

/// What [`AgentCore::handle_ack`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AckOutcome {
    /// Landmarks last sent after the acknowledged message were marked to be sent again.
    Resend {
        /// Live landmarks marked changed.
        landmarks: usize,
        /// Retractions queued again.
        retractions: usize,
    },
    /// The server holds a *newer* epoch of this robot: it ignores this agent's messages as
    /// stale (another agent with this robot id, or a restart without the state file).
    NewerEpochOnServer {
        /// The server's epoch.
        server_epoch: u64,
    },
}

impl AgentCore {
    /// Creates a core around an estimator.
    pub fn new(config: AgentConfig, estimator: Box<dyn Estimator + Send>) -> Result<Self, AgentError> {
        config.validate()?;
        let sightings = SightingOutbox::new(config.sightings.clone()).map_err(AgentError::Config)?;
        Ok(Self {
            sightings,
            config,
            estimator,
            next_seq: 0,
            last_time_s: None,
            last_publish_s: None,
            dirty_queue: VecDeque::new(),
            dirty_set: HashSet::new(),
            round_robin_from: 0,
            sent: BTreeSet::new(),
            tombstones: BTreeMap::new(),
            last_sent_seq: BTreeMap::new(),
            replay: Replay::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &AgentConfig {
        &self.config
    }

    /// The local estimator (read-only).
    pub fn estimator(&self) -> &dyn Estimator {
        self.estimator.as_ref()
    }

    /// Sequence number the next message will carry.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Continues numbering at `seq` or later (a restarted agent starts after the seqs it
    /// reserved before, see `state.rs`); never moves the sequence back.
    pub fn skip_to_seq(&mut self, seq: u64) {
        self.next_seq = self.next_seq.max(seq);
    }

    fn advance_clock(&mut self, now_s: f64) -> Result<(), AgentError> {
        if !now_s.is_finite() {
            return Err(SlamError::NonFinite { what: "now_s", value: now_s }.into());
        }
        if let Some(last_s) = self.last_time_s
            && now_s < last_s
        {
            return Err(AgentError::TimeWentBackwards { now_s, last_s });
        }
        self.last_time_s = Some(now_s);
        Ok(())
    }

    /// Motion update: `control` was held for `dt_s` seconds, ending at `now_s`.
    pub fn handle_control(
        &mut self,
        now_s: f64,
        control: &VelocityControl,
        dt_s: f64,
    ) -> Result<(), AgentError> {
        self.advance_clock(now_s)?;
        self.estimator.predict(control, dt_s)?;
        Ok(())
    }

    /// Measurement update with the observations of one scan taken at `now_s`.
    pub fn handle_observations(
        &mut self,
        now_s: f64,
        observations: &[Observation],
    ) -> Result<UpdateReport, AgentError> {
        self.advance_clock(now_s)?;
        let report = self.estimator.update(observations)?;
        for id in self.estimator.take_changed() {
            if self.dirty_set.insert(id) {
                self.dirty_queue.push_back(id);
            }
        }
        Ok(report)
    }

    /// The next message to send, if one is due at `now_s`.
    pub fn poll_outbound(&mut self, now_s: f64) -> Option<proto::Envelope> {
        if let Some(last) = self.last_publish_s
            && now_s - last < self.config.publish_period_s
        {
            return None;
        }
        self.last_publish_s = Some(now_s);
        Some(self.build_message(now_s))
    }

    /// Records that this robot saw robot `observed` at `z` (range and bearing in its body
    /// frame) at `now_s`, with the filter's current pose and covariance; it goes out with the
    /// next sighting messages ([`Self::poll_sightings`]). Returns `false` for a duplicate. A
    /// sighting the server would reject (an invalid or its own robot id, a range that is not
    /// finite and positive, a bearing that is not finite) is refused with an error.
    pub fn handle_robot_sighting(
        &mut self,
        now_s: f64,
        observed: &str,
        z: &RangeBearing,
    ) -> Result<bool, AgentError> {
        let refuse = |reason: &str| AgentError::Sighting {
            t_s: now_s,
            observed: observed.to_owned(),
            reason: reason.to_owned(),
        };
        if !proto::keys::valid_robot_id(observed) {
            return Err(refuse("not a valid robot id"));
        }
        if observed == self.config.robot_id {
            return Err(refuse("a robot cannot sight itself"));
        }
        if !(z.range_m.is_finite()
            && z.range_m > 0.0
            && z.range_m <= proto::validate::MAX_SIGHTING_RANGE_M
            && z.bearing_rad.is_finite())
        {
            return Err(refuse("range must be finite and positive, bearing finite"));
        }
        self.advance_clock(now_s)?;
        let z = RangeBearing { range_m: z.range_m, bearing_rad: fleetmap_slam::wrap_angle(z.bearing_rad) };
        Ok(self.sightings.record(now_s, observed, &z, pose_estimate(self.estimator.as_ref())))
    }

    /// The next sighting message, if sightings are pending and one is due at `now_s` (see
    /// [`crate::sightings`]); it takes the next `seq`.
    pub fn poll_sightings(&mut self, now_s: f64) -> Option<proto::Envelope> {
        let entries = self.sightings.take_due(now_s)?;
        let seq = self.next_seq;
        self.next_seq += 1;
        let pose = pose_estimate(self.estimator.as_ref());
        let body = proto::Body::RobotSightings(proto::RobotSightings { pose, entries });
        Some(proto::Envelope::new(self.config.robot_id.clone(), self.config.epoch, seq, now_s, body))
    }

    /// Counters of the sightings sent so far.
    pub fn sighting_stats(&self) -> SightingOutboxStats {
        self.sightings.stats()
    }

    /// Counts one round-robin resend of a tombstone; forgets it after its last.
    fn resent_tombstone(&mut self, id: LandmarkId) {
        if let Some(left) = self.tombstones.get_mut(&id) {
            *left = left.saturating_sub(1);
            if *left == 0 {
                self.tombstones.remove(&id);
            }
        }
    }

    /// Takes the server's acknowledgement: `stored` is the highest `(epoch, seq)` of this
    /// robot it has durably stored (`None`: nothing). Every landmark last sent in a later
    /// message of this epoch (all of them, if the server holds nothing of this epoch) is marked
    /// changed again, and retractions sent after it are queued again; see the
    /// [module docs](self).
    pub fn handle_ack(&mut self, stored: Option<proto::StoredSeq>) -> AckOutcome {
        let acked_seq = match stored {
            Some(s) if s.epoch > self.config.epoch => {
                return AckOutcome::NewerEpochOnServer { server_epoch: s.epoch };
            }
            Some(s) if s.epoch == self.config.epoch => Some(s.seq),
            _ => None,
        };
        self.replay.handle_ack(acked_seq);
        let live: BTreeSet<LandmarkId> = self.estimator.landmark_ids().into_iter().collect();
        let (mut landmarks, mut retractions) = (0, 0);
        for (&id, &seq) in &self.last_sent_seq {
            if acked_seq.is_some_and(|acked| seq <= acked) {
                continue;
            }
            if live.contains(&id) {
                if self.dirty_set.insert(id) {
                    self.dirty_queue.push_back(id);
                }
                landmarks += 1;
            } else {
                // Sent (as live or retracted) and gone: `sent` makes the next message retract
                // it in the changed share, and the tombstone is repeated again.
                self.tombstones.remove(&id);
                self.sent.insert(id);
                retractions += 1;
            }
        }
        AckOutcome::Resend { landmarks, retractions }
    }

    /// Queues `entries` of an earlier run of this robot in this epoch (its outbox) to be sent
    /// before the core's own changes; the core's own entry of a landmark supersedes them (see
    /// the [module docs](self)). Returns how many are queued.
    pub fn queue_replay(&mut self, entries: Vec<proto::LandmarkEntry>) -> usize {
        self.replay.queue(entries)
    }

    /// An earlier run's entries still queued to be sent.
    pub fn replay_queued(&self) -> usize {
        self.replay.queued()
    }

    /// Retracted landmarks whose tombstones are still being repeated.
    pub fn tombstone_count(&self) -> usize {
        self.tombstones.len()
    }

    /// Builds a message now, regardless of the publish period.
    pub fn build_message(&mut self, now_s: f64) -> proto::Envelope {
        // An earlier run's entries (`queue_replay`) take the changed share first.
        let replayed = self.replay.take((self.config.max_entries - self.config.anti_entropy_entries).max(1));
        let budget = self.config.max_entries - replayed.len();
        let changed_budget = budget.saturating_sub(self.config.anti_entropy_entries);
        // Tentative landmarks stay local until confirmed (the confirming sighting marks them
        // changed again), so they never take a slot.
        let mut chosen: Vec<LandmarkId> = Vec::with_capacity(budget);
        while chosen.len() < changed_budget {
            let Some(id) = self.dirty_queue.pop_front() else { break };
            self.dirty_set.remove(&id);
            if !self.estimator.is_tentative(id) {
                chosen.push(id);
            }
        }
        // One sorted id list serves the retraction check and the round-robin cycle.
        let mut ids = self.estimator.landmark_ids();
        ids.sort_unstable();
        // A landmark that is live again supersedes its tombstone.
        self.tombstones.retain(|id, _| ids.binary_search(id).is_err());
        // New retractions of landmarks the estimator deleted go in the changed share as well.
        let room = changed_budget.saturating_sub(chosen.len());
        let mut retracted: Vec<LandmarkId> =
            self.sent.iter().copied().filter(|id| ids.binary_search(id).is_err()).take(room).collect();
        for id in &retracted {
            self.sent.remove(id);
            self.tombstones.insert(*id, TOMBSTONE_RESENDS);
        }
        // Fill the rest round-robin over all landmarks and tombstones (anti-entropy), skipping
        // ones chosen. Both lists are sorted and disjoint, so their merge is the sorted cycle.
        let cycle = merge_sorted(&ids, self.tombstones.keys().copied());
        if !cycle.is_empty() {
            let start = cycle.partition_point(|&(id, _)| id < self.round_robin_from);
            let mut taken = 0;
            while chosen.len() + retracted.len() < budget && taken < cycle.len() {
                let (id, is_tombstone) = cycle[(start + taken) % cycle.len()];
                taken += 1;
                self.round_robin_from = id.wrapping_add(1);
                if is_tombstone {
                    if !retracted.contains(&id) {
                        retracted.push(id);
                        self.resent_tombstone(id);
                    }
                } else if !chosen.contains(&id) && !self.estimator.is_tentative(id) {
                    chosen.push(id);
                }
            }
        }

        let mut entries = Vec::with_capacity(chosen.len() + retracted.len());
        for id in chosen {
            if let Some(entry) =
                self.estimator.landmark(id).and_then(|l| information_entry(&l, self.config.scope))
            {
                entries.push(entry);
                self.sent.insert(id);
            }
        }
        for id in retracted {
            entries.push(proto::LandmarkEntry {
                landmark: id,
                scope: self.config.scope,
                information: [0.0; 4],
                information_vector: [0.0; 2],
            });
        }

        let seq = self.next_seq;
        self.next_seq += 1;
        for entry in &entries {
            self.last_sent_seq.insert(entry.landmark, seq);
        }
        // Tombstones forgotten after their last resend are not tracked any more.
        let (sent, tombstones) = (&self.sent, &self.tombstones);
        self.last_sent_seq.retain(|id, _| sent.contains(id) || tombstones.contains_key(id));
        let entries = self.replay.merge(replayed, entries, seq);
        let pose = self.estimator.pose();
        let c = self.estimator.pose_covariance();
        proto::Envelope::new(
            self.config.robot_id.clone(),
            self.config.epoch,
            seq,
            now_s,
            proto::Body::LandmarkInfo(proto::LandmarkInfo {
                pose: proto::PoseEstimate {
                    pose: [pose.x, pose.y, pose.theta],
                    cov: [c[(0, 0)], c[(0, 1)], c[(0, 2)], c[(1, 1)], c[(1, 2)], c[(2, 2)]],
                },
                landmarks_total: u32::try_from(self.estimator.landmark_count()).unwrap_or(u32::MAX),
                entries,
            }),
        )
    }
}

/// Converts a landmark marginal into an information-form entry; `None` if the covariance is
/// not positive definite (the estimator never produces one, but a bad entry must not go out).
pub fn information_entry(
    landmark: &fleetmap_slam::LandmarkEstimate,
    scope: proto::IdScope,
) -> Option<proto::LandmarkEntry> {
    let information = landmark.cov.try_inverse()?;
    // Symmetrize: the inverse of a symmetric matrix is symmetric up to rounding.
    let information = (information + information.transpose()) * 0.5;
    if information[(0, 0)] <= 0.0 || information.determinant() <= 0.0 {
        return None;
    }
    let eta = information * landmark.mean;
    let entry = proto::LandmarkEntry {
        landmark: landmark.id,
        scope,
        information: [information[(0, 0)], information[(0, 1)], information[(1, 0)], information[(1, 1)]],
        information_vector: [eta.x, eta.y],
    };
    entry.information.iter().chain(&entry.information_vector).all(|v| v.is_finite()).then_some(entry)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::filters::{FilterKind, FilterParams, build_estimator};
    use fleetmap_slam::{Pose2, RangeBearing, RangeBearingModel, VelocityMotionModel};

    fn params() -> FilterParams {
        FilterParams::new(VelocityMotionModel::default(), RangeBearingModel::default(), Pose2::identity())
    }

    /// A stationary robot that has observed `n` landmarks on a spiral, 10 per scan.
    fn agent_with_landmarks(kind: FilterKind, n: u32) -> AgentCore {
        let estimator = build_estimator(kind, &params()).unwrap();
        let mut agent = AgentCore::new(AgentConfig::default(), estimator).unwrap();
        let mut t = 0.0;
        for chunk in (0..n).collect::<Vec<_>>().chunks(10) {
            t += 0.1;
            agent.handle_control(t, &VelocityControl::default(), 0.1).unwrap();
            let obs: Vec<Observation> = chunk
                .iter()
                .map(|&id| Observation {
                    z: RangeBearing {
                        range_m: 2.0 + 0.01 * id as f64,
                        bearing_rad: fleetmap_slam::wrap_angle(id as f64 * 2.4),
                    },
                    id: Some(id),
                })
                .collect();
            agent.handle_observations(t, &obs).unwrap();
        }
        agent
    }

    #[test]
    fn message_size_does_not_grow_with_the_map() {
        let mut largest = Vec::new();
        for n in [100, 10_000] {
            let mut agent = agent_with_landmarks(FilterKind::Seif, n);
            assert_eq!(agent.estimator().landmark_count(), n as usize);
            let mut max_bytes = 0;
            for k in 0..5 {
                let envelope = agent.build_message(100.0 + k as f64);
                let info = envelope.body.as_landmark_info().expect("a landmark message");
                assert_eq!(info.entries.len(), proto::MAX_LANDMARK_ENTRIES, "a full budget is used");
                max_bytes = max_bytes.max(proto::encode(&envelope).unwrap().len());
            }
            assert!(max_bytes <= proto::MAX_ENVELOPE_BYTES_WORST_CASE);
            largest.push(max_bytes);
        }
        // Ids of different varint widths may differ by a few bytes; the bound is the same.
        assert!(largest[1].abs_diff(largest[0]) <= 2 * proto::MAX_LANDMARK_ENTRIES, "{largest:?}");
    }

    #[test]
    fn changed_landmarks_go_first_and_round_robin_covers_every_landmark() {
        let mut agent = agent_with_landmarks(FilterKind::Ekf, 60);
        let mut seen = BTreeSet::new();
        let changed_share = proto::MAX_LANDMARK_ENTRIES - AgentConfig::default().anti_entropy_entries;
        let first = agent.build_message(1.0);
        let info = first.body.as_landmark_info().expect("a landmark message");
        // The oldest changes first: landmarks 0.. were created first.
        let ids: Vec<u32> = info.entries.iter().take(changed_share).map(|e| e.landmark).collect();
        assert_eq!(ids, (0..changed_share as u32).collect::<Vec<_>>());
        // After the changed queue drains, every landmark is re-sent within ⌈N / budget⌉ + ⌈N / 4⌉.
        for k in 0..(60 / 4 + 60 / 12 + 2) {
            let envelope = agent.build_message(2.0 + k as f64);
            let info = envelope.body.as_landmark_info().expect("a landmark message");
            seen.extend(info.entries.iter().map(|e| e.landmark));
        }
        assert_eq!(seen.len(), 60);
        assert_eq!(agent.next_seq(), 1 + 60 / 4 + 60 / 12 + 2);
    }

    #[test]
    fn entries_carry_the_marginal_in_information_form() {
        let mut agent = agent_with_landmarks(FilterKind::Ekf, 5);
        let envelope = agent.build_message(1.0);
        proto::validate(&envelope).unwrap();
        let info = envelope.body.as_landmark_info().expect("a landmark message");
        for entry in &info.entries {
            let est = agent.estimator().landmark(entry.landmark).unwrap();
            let lambda = nalgebra::Matrix2::from_row_slice(&entry.information);
            let mean = lambda.try_inverse().unwrap() * nalgebra::Vector2::from(entry.information_vector);
            assert!((mean - est.mean).norm() < 1e-9);
            assert!((lambda * est.cov - nalgebra::Matrix2::identity()).abs().max() < 1e-9);
        }
    }

    #[test]
    fn publish_period_and_sequence_numbers() {
        let estimator = build_estimator(FilterKind::Ekf, &params()).unwrap();
        let config = AgentConfig { publish_period_s: 0.5, ..AgentConfig::default() };
        let mut agent = AgentCore::new(config, estimator).unwrap();
        assert_eq!(agent.poll_outbound(0.0).map(|e| e.seq), Some(0));
        assert!(agent.poll_outbound(0.2).is_none());
        assert_eq!(agent.poll_outbound(0.5).map(|e| e.seq), Some(1));
    }

    #[test]
    fn bad_input_is_rejected_and_changes_nothing() {
        let mut agent = agent_with_landmarks(FilterKind::Ekf, 5);
        let before = agent.estimator().landmarks();
        let nan = VelocityControl { v_mps: f64::NAN, omega_radps: 0.0 };
        assert!(agent.handle_control(10.0, &nan, 0.1).is_err());
        assert!(agent.handle_control(10.0, &VelocityControl::default(), -0.1).is_err());
        let bad = Observation { z: RangeBearing { range_m: f64::NAN, bearing_rad: 0.0 }, id: Some(1) };
        assert!(agent.handle_observations(10.0, &[bad]).is_err());
        assert!(matches!(
            agent.handle_control(0.0, &VelocityControl::default(), 0.1),
            Err(AgentError::TimeWentBackwards { .. })
        ));
        assert_eq!(agent.estimator().landmarks(), before);
        let bad_config = AgentConfig { robot_id: "no/slashes".into(), ..AgentConfig::default() };
        assert!(AgentCore::new(bad_config, build_estimator(FilterKind::Ekf, &params()).unwrap()).is_err());
    }

    /// A map-only estimator whose landmarks the test adds and deletes through a shared handle.
    struct ScriptedMap(std::sync::Arc<std::sync::Mutex<std::collections::BTreeMap<LandmarkId, Vector2>>>);
    type Vector2 = nalgebra::Vector2<f64>;

    impl Estimator for ScriptedMap {
        fn name(&self) -> &'static str {
            "scripted"
        }
        fn predict(&mut self, _: &VelocityControl, _: f64) -> Result<(), SlamError> {
            Ok(())
        }
        fn update(&mut self, _: &[Observation]) -> Result<UpdateReport, SlamError> {
            Ok(UpdateReport::default())
        }
        fn pose(&self) -> Pose2 {
            Pose2::identity()
        }
        fn pose_covariance(&self) -> nalgebra::Matrix3<f64> {
            nalgebra::Matrix3::identity()
        }
        fn landmark_count(&self) -> usize {
            self.0.lock().unwrap().len()
        }
        fn landmark_ids(&self) -> Vec<LandmarkId> {
            self.0.lock().unwrap().keys().copied().collect()
        }
        fn landmark(&self, id: LandmarkId) -> Option<fleetmap_slam::LandmarkEstimate> {
            let mean = *self.0.lock().unwrap().get(&id)?;
            Some(fleetmap_slam::LandmarkEstimate { id, mean, cov: nalgebra::Matrix2::identity() })
        }
    }

    fn retractions(envelope: &proto::Envelope) -> Vec<LandmarkId> {
        let info = envelope.body.as_landmark_info().expect("a landmark message");
        info.entries.iter().filter(|e| e.information == [0.0; 4]).map(|e| e.landmark).collect()
    }

    #[test]
    fn a_lost_retraction_is_repeated_by_the_round_robin_and_then_forgotten() {
        let map = std::sync::Arc::new(std::sync::Mutex::new(std::collections::BTreeMap::new()));
        for id in 0..40 {
            map.lock().unwrap().insert(id, Vector2::new(id as f64, 0.0));
        }
        let mut agent = AgentCore::new(AgentConfig::default(), Box::new(ScriptedMap(map.clone()))).unwrap();
        // Every landmark is sent once by the round-robin (4 per message).
        for k in 0..10 {
            assert!(retractions(&agent.build_message(k as f64)).is_empty());
        }
        map.lock().unwrap().remove(&7);
        // The first retraction goes out at once; this copy is "lost" (never delivered).
        assert_eq!(retractions(&agent.build_message(10.0)), vec![7]);
        assert_eq!(agent.tombstone_count(), 1);
        // The cycle now has 39 live ids + 1 tombstone; 4 slots per message, so each pass takes
        // 10 messages, and the tombstone is repeated once per pass, TOMBSTONE_RESENDS times.
        let mut repeats = 0;
        for k in 0..(10 * (TOMBSTONE_RESENDS as usize + 2)) {
            let retracted = retractions(&agent.build_message(11.0 + k as f64));
            assert!(retracted.iter().all(|&id| id == 7), "{retracted:?}");
            repeats += retracted.len();
        }
        assert_eq!(repeats, TOMBSTONE_RESENDS as usize);
        assert_eq!(agent.tombstone_count(), 0, "forgotten after its last resend");

        // A landmark that comes back drops its tombstone and is sent live.
        map.lock().unwrap().remove(&8);
        assert_eq!(retractions(&agent.build_message(100.0)), vec![8]);
        map.lock().unwrap().insert(8, Vector2::new(8.0, 1.0));
        let mut live_again = false;
        for k in 0..20 {
            let envelope = agent.build_message(101.0 + k as f64);
            assert!(retractions(&envelope).is_empty());
            let info = envelope.body.as_landmark_info().unwrap();
            live_again |= info.entries.iter().any(|e| e.landmark == 8 && e.information != [0.0; 4]);
        }
        assert!(live_again);
        assert_eq!(agent.tombstone_count(), 0);
    }

    /// The live landmark ids of a message.
    fn live_ids(envelope: &proto::Envelope) -> BTreeSet<LandmarkId> {
        let info = envelope.body.as_landmark_info().expect("a landmark message");
        info.entries.iter().filter(|e| e.information != [0.0; 4]).map(|e| e.landmark).collect()
    }

    #[test]
    fn an_ack_resends_what_was_sent_after_it_and_only_that() {
        let mut agent = agent_with_landmarks(FilterKind::Ekf, 24);
        let epoch = agent.config().epoch;
        // 24 changed landmarks, 12 per message: two messages empty the changed queue.
        let first = agent.build_message(1.0);
        let second = agent.build_message(2.0);
        assert_eq!((first.seq, second.seq), (0, 1));
        let in_second: BTreeSet<LandmarkId> = live_ids(&second);
        // The server stored seq 0 only: what the second message carried last goes again (not
        // the landmarks the round-robin share of message 0 carried and nothing since).
        let outcome = agent.handle_ack(Some(proto::StoredSeq { epoch, seq: 0 }));
        assert_eq!(outcome, AckOutcome::Resend { landmarks: in_second.len(), retractions: 0 });
        let changed_share = proto::MAX_LANDMARK_ENTRIES - agent.config().anti_entropy_entries;
        let resent = agent.build_message(3.0);
        let info = resent.body.as_landmark_info().unwrap();
        let resent_changed: BTreeSet<LandmarkId> =
            info.entries.iter().take(changed_share.min(in_second.len())).map(|e| e.landmark).collect();
        assert!(
            resent_changed.iter().all(|id| in_second.contains(id)),
            "{resent_changed:?} vs {in_second:?}"
        );

        // Everything acknowledged: nothing to resend. A newer epoch on the server is reported.
        assert_eq!(
            agent.handle_ack(Some(proto::StoredSeq { epoch, seq: resent.seq })),
            AckOutcome::Resend { landmarks: 0, retractions: 0 }
        );
        assert_eq!(
            agent.handle_ack(Some(proto::StoredSeq { epoch: epoch + 1, seq: 0 })),
            AckOutcome::NewerEpochOnServer { server_epoch: epoch + 1 }
        );
        // Nothing of this epoch stored (a server without our old messages): everything sent
        // goes again.
        assert_eq!(agent.handle_ack(None), AckOutcome::Resend { landmarks: 24, retractions: 0 });
    }

    #[test]
    fn an_ack_before_a_retraction_sends_the_retraction_again() {
        let map = std::sync::Arc::new(std::sync::Mutex::new(std::collections::BTreeMap::new()));
        for id in 0..8 {
            map.lock().unwrap().insert(id, Vector2::new(id as f64, 0.0));
        }
        let mut agent = AgentCore::new(AgentConfig::default(), Box::new(ScriptedMap(map.clone()))).unwrap();
        let all = agent.build_message(0.0);
        assert_eq!(live_ids(&all).len(), 8);
        map.lock().unwrap().remove(&3);
        let retracting = agent.build_message(1.0);
        assert_eq!(retractions(&retracting), vec![3]);
        // The retraction was lost: the server stored only the first message.
        let outcome = agent.handle_ack(Some(proto::StoredSeq { epoch: 0, seq: all.seq }));
        assert!(matches!(outcome, AckOutcome::Resend { retractions: 1, .. }), "{outcome:?}");
        assert_eq!(retractions(&agent.build_message(2.0)), vec![3], "retracted again at once");
        assert_eq!(agent.tombstone_count(), 1);
    }

    #[test]
    fn an_earlier_runs_entries_go_first_are_never_retracted_and_come_back_after_a_low_ack() {
        let map = std::sync::Arc::new(std::sync::Mutex::new(std::collections::BTreeMap::new()));
        for id in 0..4 {
            map.lock().unwrap().insert(id, Vector2::new(id as f64, 0.0));
        }
        // A restarted core: its own map has landmarks 0..4, the outbox held 100..120.
        let mut agent = AgentCore::new(AgentConfig::default(), Box::new(ScriptedMap(map.clone()))).unwrap();
        agent.skip_to_seq(2048);
        let earlier: Vec<proto::LandmarkEntry> = (100..120)
            .map(|id| proto::LandmarkEntry {
                landmark: id,
                scope: proto::IdScope::Global,
                information: [2.0, 0.0, 0.0, 2.0],
                information_vector: [f64::from(id), 1.0],
            })
            .collect();
        assert_eq!(agent.queue_replay(earlier.clone()), 20);
        let changed_share = proto::MAX_LANDMARK_ENTRIES - agent.config().anti_entropy_entries;
        let first = agent.build_message(0.0);
        proto::validate(&first).unwrap();
        let info = first.body.as_landmark_info().unwrap();
        assert_eq!(info.entries[..changed_share], earlier[..changed_share], "replayed first, unchanged");
        assert_eq!(info.entries.len(), changed_share + 4, "the round-robin share stays");
        let second = agent.build_message(1.0);
        let info = second.body.as_landmark_info().unwrap();
        assert_eq!(info.entries[..20 - changed_share], earlier[changed_share..]);
        assert_eq!(agent.replay_queued(), 0);
        // The core does not know these landmarks: it never retracts them.
        for k in 0..10 {
            assert!(retractions(&agent.build_message(2.0 + k as f64)).is_empty());
        }
        // The server stored the first message only: the second's replayed entries go again.
        agent.handle_ack(Some(proto::StoredSeq { epoch: 0, seq: first.seq }));
        assert_eq!(agent.replay_queued(), 20 - changed_share);
        // The core's own entry supersedes a queued one: landmark 119 comes back in its map.
        map.lock().unwrap().insert(119, Vector2::new(5.0, 5.0));
        let mut sent_119 = Vec::new();
        for k in 0..12 {
            let envelope = agent.build_message(20.0 + k as f64);
            proto::validate(&envelope).unwrap();
            let info = envelope.body.as_landmark_info().unwrap();
            sent_119.extend(info.entries.iter().filter(|e| e.landmark == 119).map(|e| e.information_vector));
        }
        let own = *sent_119.last().expect("119 was sent");
        assert_ne!(own, earlier[19].information_vector, "the newest entry of 119 is the core's own");
        assert!(sent_119[1..].iter().all(|v| *v == own), "nothing older after the core's own: {sent_119:?}");
    }

    #[test]
    fn skip_to_seq_never_goes_back() {
        let mut agent = agent_with_landmarks(FilterKind::Ekf, 2);
        agent.skip_to_seq(5_000);
        assert_eq!(agent.build_message(1.0).seq, 5_000);
        agent.skip_to_seq(10);
        assert_eq!(agent.build_message(2.0).seq, 5_001);
    }
}
