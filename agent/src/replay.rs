//! Sans-IO: landmark entries of an *earlier run* of this robot (the outbox a restarted agent
//! loaded, `outbox.rs`) that the [`AgentCore`](crate::AgentCore) sends again before its own.
//!
//! The restarted core's estimator does not know these landmarks (it starts empty), so they are
//! not in its own bookkeeping (`sent`, `last_sent_seq`): it must neither retract them as
//! deleted nor stop resending them before the server has them. [`Replay`] keeps them apart:
//! - **first, within the budget**: queued entries take the changed share of each message
//!   before the core's own changed landmarks (the round-robin share stays), so a replay costs
//!   no extra messages and no larger ones, only a delay of the core's own changes;
//! - **superseded by the core's own state**: once the core sends its own entry for a landmark
//!   (live or a retraction), the earlier run's entry is dropped, queued or not, so it can never
//!   be sent after the newer one (the continued epoch's server keeps the newest seq);
//! - **acknowledged like the core's own**: an ack below a replayed entry's seq queues it again,
//!   one at or above it forgets the entry.

use fleetmap_proto as proto;
use fleetmap_slam::LandmarkId;
use std::collections::{BTreeMap, VecDeque};

#[derive(Debug, Clone)]
struct Replayed {
    entry: proto::LandmarkEntry,
    /// Seq of the message that last carried it; `None` while queued.
    sent: Option<u64>,
}

/// An earlier run's entries still to be sent or acknowledged. See the [module docs](self).
#[derive(Debug, Default)]
pub(crate) struct Replay {
    /// Landmarks to send, in the order they were queued; each also in `entries` with
    /// `sent: None`.
    queue: VecDeque<LandmarkId>,
    entries: BTreeMap<LandmarkId, Replayed>,
}

impl Replay {
    /// Queues `entries` (a later one replaces an earlier one of the same landmark). Returns
    /// how many landmarks are queued now.
    pub(crate) fn queue(&mut self, entries: impl IntoIterator<Item = proto::LandmarkEntry>) -> usize {
        for entry in entries {
            let previous = self.entries.insert(entry.landmark, Replayed { entry, sent: None });
            if previous.is_none_or(|p| p.sent.is_some()) {
                self.queue.push_back(entry.landmark);
            }
        }
        self.queue.len()
    }

    /// Entries queued and not yet sent.
    pub(crate) fn queued(&self) -> usize {
        self.queue.len()
    }

    /// Whether no entry is queued or waiting for an ack.
    pub(crate) fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Takes up to `max` queued entries for the next message (oldest queued first).
    pub(crate) fn take(&mut self, max: usize) -> Vec<proto::LandmarkEntry> {
        let count = max.min(self.queue.len());
        self.queue.drain(..count).filter_map(|id| self.entries.get(&id).map(|r| r.entry)).collect()
    }

    /// Merges the `replayed` entries (from [`Replay::take`]) with the core's `own` entries of
    /// the message with seq `seq`: the core's entry of a landmark supersedes the replayed one
    /// (dropped here and forgotten), the others are marked sent at `seq`. Returns the message's
    /// entries, replayed first.
    pub(crate) fn merge(
        &mut self,
        replayed: Vec<proto::LandmarkEntry>,
        own: Vec<proto::LandmarkEntry>,
        seq: u64,
    ) -> Vec<proto::LandmarkEntry> {
        if self.is_empty() {
            return own;
        }
        for entry in &own {
            if self.entries.remove(&entry.landmark).is_some_and(|r| r.sent.is_none()) {
                self.queue.retain(|&id| id != entry.landmark);
            }
        }
        let mut entries: Vec<proto::LandmarkEntry> = Vec::with_capacity(replayed.len() + own.len());
        for entry in replayed {
            if let Some(r) = self.entries.get_mut(&entry.landmark) {
                r.sent = Some(seq);
                entries.push(entry);
            }
        }
        entries.extend(own);
        entries
    }

    /// The server durably stored this robot's epoch up to `acked_seq` (`None`: nothing of it):
    /// entries sent after it are queued again, the others are forgotten. Returns how many
    /// were queued again.
    pub(crate) fn handle_ack(&mut self, acked_seq: Option<u64>) -> usize {
        let mut again = 0;
        let queue = &mut self.queue;
        self.entries.retain(|&id, r| match r.sent {
            None => true,
            Some(seq) if acked_seq.is_some_and(|acked| seq <= acked) => false,
            Some(_) => {
                r.sent = None;
                queue.push_back(id);
                again += 1;
                true
            }
        });
        again
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(landmark: LandmarkId, value: f64) -> proto::LandmarkEntry {
        proto::LandmarkEntry {
            landmark,
            scope: proto::IdScope::Global,
            information: [value, 0.0, 0.0, value],
            information_vector: [value, value],
        }
    }

    #[test]
    fn replayed_entries_go_first_yield_to_the_cores_own_and_come_back_after_a_low_ack() {
        let mut replay = Replay::default();
        assert_eq!(replay.queue((0..5).map(|id| entry(id, 1.0))), 5);
        assert_eq!(replay.queue([entry(4, 2.0)]), 5, "a newer entry of a queued landmark replaces it");

        let first = replay.take(3);
        assert_eq!(first.iter().map(|e| e.landmark).collect::<Vec<_>>(), vec![0, 1, 2]);
        // The core sends its own entry of landmark 1 in the same message: it wins.
        let merged = replay.merge(first, vec![entry(1, 9.0), entry(7, 9.0)], 10);
        assert_eq!(merged, vec![entry(0, 1.0), entry(2, 1.0), entry(1, 9.0), entry(7, 9.0)]);
        // And its own entry of a landmark still queued (3) removes it from the queue.
        let merged = replay.merge(Vec::new(), vec![entry(3, 9.0)], 11);
        assert_eq!(merged, vec![entry(3, 9.0)]);
        assert_eq!(replay.queued(), 1);
        let last = replay.take(16);
        assert_eq!(last, vec![entry(4, 2.0)]);
        replay.merge(last, Vec::new(), 12);

        // The server stored up to seq 10: landmark 4 (sent in 12) goes again, 0 and 2 are done.
        assert_eq!(replay.handle_ack(Some(10)), 1);
        let again = replay.take(16);
        assert_eq!(again, vec![entry(4, 2.0)]);
        replay.merge(again, Vec::new(), 13);
        // Nothing of the epoch stored: everything sent goes again.
        assert_eq!(replay.handle_ack(None), 1);
        let again = replay.take(16);
        assert_eq!(replay.merge(again, Vec::new(), 14), vec![entry(4, 2.0)]);
        // Stored at or after its last send: forgotten.
        assert_eq!(replay.handle_ack(Some(14)), 0);
        assert!(replay.is_empty());
        assert_eq!(replay.merge(Vec::new(), vec![entry(4, 3.0)], 15), vec![entry(4, 3.0)]);
    }
}
