//! Robot-robot sightings on the agent: which other robots this robot saw, and when they go
//! out ([`proto::RobotSightings`] messages, on the robot's `sightings` key).
//!
//! A sighting is an *event*, not state: there is no "latest" one that supersedes the others,
//! so the landmark messages' rule (send the current state, the newest copy wins) does not
//! apply. Each sighting is recorded with the filter's pose and covariance *at that moment*
//! (the server composes the two robots' poses with the measurement, so a later pose would be
//! wrong), kept in a bounded ring, and sent in [`SightingConfig::sends_per_sighting`]
//! different messages, so a lost message loses nothing unless all its copies are lost
//! (`pⁿ` for independent losses with probability `p`). The server identifies a sighting by
//! `(observer, observed, t_s)` and keeps one copy, so repeats are harmless.
//!
//! Budget: at most [`SightingConfig::max_entries`] entries per message, at most one message
//! per [`SightingConfig::publish_period_s`], nothing when nothing is pending. Of the entries,
//! [`SightingConfig::repeat_entries`] are reserved for repeats (oldest first) and the rest
//! go to sightings never sent (oldest first); room one share leaves goes to the other. When
//! the robot sees more than the budget carries, the ring ([`SightingConfig::ring_capacity`])
//! drops its oldest sightings, counted in [`SightingOutboxStats::dropped_unsent`] if they were
//! never sent at all.

use std::collections::VecDeque;

use fleetmap_proto as proto;
use fleetmap_slam::{Estimator, RangeBearing};

/// How an agent publishes its sightings.
#[derive(Debug, Clone, PartialEq)]
pub struct SightingConfig {
    /// Minimum time between two sighting messages \[s\].
    pub publish_period_s: f64,
    /// Entries per message (1..=[`proto::MAX_SIGHTING_ENTRIES`]).
    pub max_entries: usize,
    /// Entries of every message reserved for repeats of sightings already sent.
    pub repeat_entries: usize,
    /// Messages each sighting is sent in (`≥ 1`).
    pub sends_per_sighting: u32,
    /// Most sightings kept for sending; the oldest go first.
    pub ring_capacity: usize,
}

impl Default for SightingConfig {
    fn default() -> Self {
        Self {
            publish_period_s: 0.5,
            max_entries: proto::MAX_SIGHTING_ENTRIES,
            repeat_entries: 3,
            sends_per_sighting: 3,
            ring_capacity: 64,
        }
    }
}

impl SightingConfig {
    /// Checks ranges; `Err` names the parameter.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.publish_period_s.is_finite() && self.publish_period_s >= 0.0) {
            return Err(format!("sightings.publish_period_s {} must be >= 0", self.publish_period_s));
        }
        if self.max_entries == 0 || self.max_entries > proto::MAX_SIGHTING_ENTRIES {
            return Err(format!(
                "sightings.max_entries {} must be in 1..={}",
                self.max_entries,
                proto::MAX_SIGHTING_ENTRIES
            ));
        }
        if self.repeat_entries >= self.max_entries {
            return Err("sightings.repeat_entries must leave room for new sightings".into());
        }
        if self.sends_per_sighting == 0 {
            return Err("sightings.sends_per_sighting must be >= 1".into());
        }
        if self.ring_capacity < self.max_entries {
            return Err("sightings.ring_capacity must hold at least one message's entries".into());
        }
        Ok(())
    }
}

/// Counters of a [`SightingOutbox`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SightingOutboxStats {
    /// Sightings recorded.
    pub recorded: u64,
    /// Sightings ignored because one of the same robot at the same time was already recorded.
    pub duplicates: u64,
    /// Sightings the ring dropped before they were sent even once.
    pub dropped_unsent: u64,
    /// Entries sent (each repeat counts).
    pub entries_sent: u64,
}

#[derive(Debug, Clone)]
struct Queued {
    entry: proto::SightingEntry,
    /// Messages it is still to go out in.
    sends_left: u32,
}

/// The bounded ring of recent sightings and the rule of what goes out when (see the
/// [module docs](self)).
#[derive(Debug, Clone)]
pub struct SightingOutbox {
    config: SightingConfig,
    /// Oldest first.
    ring: VecDeque<Queued>,
    last_publish_s: Option<f64>,
    stats: SightingOutboxStats,
}

/// `estimator`'s current pose and covariance as they go on the wire.
pub fn pose_estimate(estimator: &dyn Estimator) -> proto::PoseEstimate {
    let pose = estimator.pose();
    let c = estimator.pose_covariance();
    proto::PoseEstimate {
        pose: [pose.x, pose.y, pose.theta],
        cov: [c[(0, 0)], c[(0, 1)], c[(0, 2)], c[(1, 1)], c[(1, 2)], c[(2, 2)]],
    }
}

impl SightingOutbox {
    /// An empty outbox; `Err` names an invalid parameter.
    pub fn new(config: SightingConfig) -> Result<Self, String> {
        config.validate()?;
        Ok(Self {
            config,
            ring: VecDeque::new(),
            last_publish_s: None,
            stats: SightingOutboxStats::default(),
        })
    }

    /// Counters so far.
    pub fn stats(&self) -> SightingOutboxStats {
        self.stats
    }

    /// Sightings waiting to be sent (at least once more).
    pub fn pending(&self) -> usize {
        self.ring.len()
    }

    /// Records that robot `observed` was measured at `z` at `t_s`, when this robot's estimate
    /// was `pose`. Returns `false` for a duplicate (same robot, same `t_s`). The caller checks
    /// the inputs ([`proto::validate()`] checks them again at the server).
    pub fn record(&mut self, t_s: f64, observed: &str, z: &RangeBearing, pose: proto::PoseEstimate) -> bool {
        if self.ring.iter().any(|q| q.entry.t_s == t_s && q.entry.observed == observed) {
            self.stats.duplicates += 1;
            return false;
        }
        self.stats.recorded += 1;
        self.ring.push_back(Queued {
            entry: proto::SightingEntry {
                t_s,
                observed: observed.to_owned(),
                range_m: z.range_m,
                bearing_rad: z.bearing_rad,
                pose,
            },
            sends_left: self.config.sends_per_sighting,
        });
        while self.ring.len() > self.config.ring_capacity {
            if let Some(oldest) = self.ring.pop_front()
                && oldest.sends_left == self.config.sends_per_sighting
            {
                self.stats.dropped_unsent += 1;
            }
        }
        true
    }

    /// The entries of the next sighting message, if one is due at `now_s`: nothing is pending,
    /// or the last one went out less than [`SightingConfig::publish_period_s`] ago, gives `None`.
    pub fn take_due(&mut self, now_s: f64) -> Option<Vec<proto::SightingEntry>> {
        if self.ring.is_empty() {
            return None;
        }
        if let Some(last) = self.last_publish_s
            && now_s - last < self.config.publish_period_s
        {
            return None;
        }
        self.last_publish_s = Some(now_s);
        let fresh = self.config.sends_per_sighting;
        let (repeats, new): (Vec<usize>, Vec<usize>) =
            (0..self.ring.len()).partition(|&i| self.ring[i].sends_left < fresh);
        // Each share takes its reserved room first, then whatever the other leaves.
        let max = self.config.max_entries;
        let repeat_room = self.config.repeat_entries.min(repeats.len());
        let new_taken = new.len().min(max - repeat_room);
        let repeat_taken = repeats.len().min(max - new_taken);
        let mut chosen: Vec<usize> =
            repeats[..repeat_taken].iter().chain(&new[..new_taken]).copied().collect();
        chosen.sort_unstable();
        let mut entries = Vec::with_capacity(chosen.len());
        for &i in &chosen {
            let queued = &mut self.ring[i];
            queued.sends_left -= 1;
            entries.push(queued.entry.clone());
        }
        self.stats.entries_sent += entries.len() as u64;
        self.ring.retain(|q| q.sends_left > 0);
        Some(entries)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(x: f64) -> proto::PoseEstimate {
        proto::PoseEstimate { pose: [x, 0.0, 0.0], cov: [0.01, 0.0, 0.0, 0.01, 0.0, 0.001] }
    }

    fn z() -> RangeBearing {
        RangeBearing { range_m: 2.0, bearing_rad: 0.1 }
    }

    #[test]
    fn every_sighting_goes_out_in_the_configured_number_of_messages() {
        let config = SightingConfig { publish_period_s: 0.0, ..SightingConfig::default() };
        let mut outbox = SightingOutbox::new(config.clone()).unwrap();
        let mut sent: std::collections::BTreeMap<u64, Vec<usize>> = Default::default();
        // 40 sightings arriving 2 per message: within the budget (5 new + 3 repeats per message).
        let mut message = 0;
        for i in 0..40u64 {
            outbox.record(i as f64, "r2", &z(), pose(i as f64));
            if i % 2 == 1 {
                let entries = outbox.take_due(message as f64).unwrap();
                assert!(entries.len() <= config.max_entries);
                for e in entries {
                    sent.entry(e.t_s as u64).or_default().push(message);
                }
                message += 1;
            }
        }
        while let Some(entries) = outbox.take_due(message as f64) {
            for e in entries {
                sent.entry(e.t_s as u64).or_default().push(message);
            }
            message += 1;
        }
        assert_eq!(sent.len(), 40);
        for (t, messages) in &sent {
            assert_eq!(messages.len(), config.sends_per_sighting as usize, "sighting {t}: {messages:?}");
            // Different messages each time.
            assert!(messages.windows(2).all(|w| w[0] < w[1]), "sighting {t}: {messages:?}");
        }
        assert_eq!(outbox.pending(), 0);
        assert_eq!(outbox.stats().entries_sent, 120);
        assert_eq!(outbox.stats().dropped_unsent, 0);
    }

    #[test]
    fn the_entry_keeps_the_pose_of_its_time_and_duplicates_are_ignored() {
        let mut outbox = SightingOutbox::new(SightingConfig::default()).unwrap();
        assert!(outbox.record(5.0, "r3", &z(), pose(1.5)));
        assert!(!outbox.record(5.0, "r3", &z(), pose(9.0)));
        assert!(outbox.record(5.0, "r4", &z(), pose(1.5)));
        let entries = outbox.take_due(5.0).unwrap();
        assert_eq!(entries.len(), 2);
        assert_eq!(entries[0].pose.pose[0], 1.5);
        assert_eq!((entries[0].range_m, entries[0].bearing_rad), (2.0, 0.1));
        assert_eq!(outbox.stats().duplicates, 1);
        // The period holds the next message back.
        assert!(outbox.take_due(5.2).is_none());
        assert!(outbox.take_due(5.5).is_some());
    }

    #[test]
    fn a_burst_beyond_the_ring_drops_the_oldest_and_counts_them() {
        let config = SightingConfig { ring_capacity: 16, ..SightingConfig::default() };
        let mut outbox = SightingOutbox::new(config).unwrap();
        for i in 0..20 {
            outbox.record(f64::from(i), "r2", &z(), pose(0.0));
        }
        assert_eq!(outbox.pending(), 16);
        assert_eq!(outbox.stats().dropped_unsent, 4);
        let first = outbox.take_due(0.0).unwrap();
        assert_eq!(first[0].t_s, 4.0);
        // Nothing pending: no message at all.
        let mut empty = SightingOutbox::new(SightingConfig::default()).unwrap();
        assert!(empty.take_due(0.0).is_none());
    }

    #[test]
    fn invalid_configurations_are_refused() {
        for bad in [
            SightingConfig { max_entries: 0, ..SightingConfig::default() },
            SightingConfig { max_entries: proto::MAX_SIGHTING_ENTRIES + 1, ..SightingConfig::default() },
            SightingConfig { repeat_entries: 8, ..SightingConfig::default() },
            SightingConfig { sends_per_sighting: 0, ..SightingConfig::default() },
            SightingConfig { ring_capacity: 2, ..SightingConfig::default() },
            SightingConfig { publish_period_s: f64::NAN, ..SightingConfig::default() },
        ] {
            assert!(SightingOutbox::new(bad.clone()).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn the_core_sends_sightings_with_the_pose_of_their_time_on_its_seq() {
        use crate::core::{AgentConfig, AgentCore, AgentError};
        use crate::filters::{FilterKind, FilterParams, build_estimator};
        use fleetmap_slam::{Pose2, RangeBearingModel, VelocityControl, VelocityMotionModel};

        let params = FilterParams::new(
            VelocityMotionModel::default(),
            RangeBearingModel::default(),
            Pose2::identity(),
        );
        let config = AgentConfig { robot_id: "r1".into(), epoch: 4, ..AgentConfig::default() };
        let mut core = AgentCore::new(config, build_estimator(FilterKind::Ekf, &params).unwrap()).unwrap();
        let forward = VelocityControl { v_mps: 0.5, omega_radps: 0.0 };
        core.handle_control(1.0, &forward, 1.0).unwrap();
        assert!(core.handle_robot_sighting(1.0, "r2", &z()).unwrap());
        core.handle_control(2.0, &forward, 1.0).unwrap();
        let landmarks = core.poll_outbound(2.0).unwrap();
        let message = core.poll_sightings(2.0).unwrap();
        proto::validate(&message).unwrap();
        assert_eq!((message.epoch, message.seq), (4, landmarks.seq + 1));
        let body = message.body.as_robot_sightings().unwrap();
        assert_eq!(body.entries.len(), 1);
        let entry = &body.entries[0];
        // The pose when the sighting was taken (after 1 s), not the current one (after 2 s).
        assert!((entry.pose.pose[0] - 0.5).abs() < 1e-9, "{:?}", entry.pose);
        assert!((body.pose.pose[0] - 1.0).abs() < 1e-9, "{:?}", body.pose);
        let trace = |p: &proto::PoseEstimate| p.cov[0] + p.cov[3] + p.cov[5];
        assert!(trace(&entry.pose) < trace(&body.pose), "{:?} vs {:?}", entry.pose, body.pose);
        assert_eq!(proto::keys::TopicKind::of_body(&message.body), proto::keys::TopicKind::Sightings);
        // Nothing new within the period; the repeat comes in a later message.
        assert!(core.poll_sightings(2.1).is_none());
        assert_eq!(core.poll_sightings(2.5).unwrap().body.as_robot_sightings().unwrap().entries.len(), 1);

        for (observed, z) in [
            ("r1", z()),
            ("r/2", z()),
            ("r2", RangeBearing { range_m: f64::NAN, bearing_rad: 0.0 }),
            ("r2", RangeBearing { range_m: 0.0, bearing_rad: 0.0 }),
            ("r2", RangeBearing { range_m: 1.0, bearing_rad: f64::INFINITY }),
        ] {
            let err = core.handle_robot_sighting(3.0, observed, &z).unwrap_err();
            assert!(matches!(err, AgentError::Sighting { .. }), "{observed} {z:?}: {err}");
        }
        assert!(matches!(
            core.handle_robot_sighting(0.5, "r2", &z()),
            Err(AgentError::TimeWentBackwards { .. })
        ));
        assert_eq!(core.sighting_stats().recorded, 1);
    }
}
