//! Seeded faults on the agent's send path, for fault-injection tests: drop, duplicate and
//! reorder *fleetmap messages* before they reach the [`Link`](crate::shell::Link)'s queue.
//!
//! Why here and not in the network: zenoh over TCP is a byte stream with its own framing, so
//! a proxy between agent and server can delay, stall or cut it, but duplicating or reordering
//! bytes would corrupt zenoh's frames rather than deliver a message twice or late. The
//! properties the server must have (idempotent, order-independent, loss-tolerant: see
//! `ARCHITECTURE.md`) are about whole messages, so that is where the faults are injected:
//! [`Link::with_faults`](crate::shell::Link::with_faults) routes every message of that link
//! through a [`SendFaults`].
//!
//! Each message offered is, with the configured probabilities and one seeded ChaCha8 stream
//! (the same seed gives the same decisions for the same sequence of messages):
//! dropped (a loss the transport cannot repair: only the agent's anti-entropy can), or
//! forwarded once or twice (a duplicate). With a reorder window `w > 0` every copy is first
//! held back; once more than `w` are held, a uniformly chosen held copy is released, so a
//! message overtakes, or is overtaken by, up to about `w` others. Copies still held when the
//! link closes are never sent (they count as lost in flight).
//!
//! With [`FaultConfig::record`] the bytes of every copy the link's queue took are kept, in
//! forwarding order, so a test knows exactly what was handed to zenoh (e.g. to check that everything the
//! server acknowledged is in its store). Nothing here runs unless a test asks for it.

use std::sync::{Arc, Mutex};

use fleetmap_proto::keys::TopicKind;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio::sync::mpsc;

/// What to do to the messages of one link.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultConfig {
    /// Seed of the decisions.
    pub seed: u64,
    /// Probability that a message is dropped, in `[0, 1]`.
    pub drop: f64,
    /// Probability that a message not dropped is forwarded twice, in `[0, 1]`.
    pub duplicate: f64,
    /// Copies held back before one is released at random (0: keep the order).
    pub reorder_window: usize,
    /// Keep the bytes of every copy the queue took ([`SendFaults::take_forwarded`]).
    pub record: bool,
}

impl FaultConfig {
    /// No faults (every message forwarded once, in order), seeded with `seed`.
    pub fn none(seed: u64) -> Self {
        Self { seed, drop: 0.0, duplicate: 0.0, reorder_window: 0, record: false }
    }
}

/// What a [`SendFaults`] did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct FaultStats {
    /// Messages offered by the agent.
    pub offered: u64,
    /// Messages dropped.
    pub dropped: u64,
    /// Extra copies made (duplicates).
    pub duplicated: u64,
    /// Copies released out of the order they were offered in.
    pub reordered: u64,
    /// Copies handed to the link's queue.
    pub forwarded: u64,
    /// Copies the link's queue refused (full).
    pub refused: u64,
}

/// The seeded fault state of one link. See the [module docs](self).
#[derive(Debug)]
pub struct SendFaults {
    config: FaultConfig,
    rng: ChaCha8Rng,
    /// Held copies with their offer number (to count reordering).
    held: Vec<(u64, TopicKind, Vec<u8>)>,
    /// Offer number of the last copy released (reordering is a release below it).
    last_released: Option<u64>,
    stats: FaultStats,
    forwarded: Vec<Vec<u8>>,
}

/// A [`SendFaults`] shared between a link and the test that inspects or changes it.
pub type SharedFaults = Arc<Mutex<SendFaults>>;

impl SendFaults {
    /// Faults as `config` says, with a fresh ChaCha8 stream from its seed.
    pub fn new(config: FaultConfig) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            config,
            held: Vec::new(),
            last_released: None,
            stats: FaultStats::default(),
            forwarded: Vec::new(),
        }
    }

    /// Wrapped for [`Link::with_faults`](crate::shell::Link::with_faults).
    pub fn shared(config: FaultConfig) -> SharedFaults {
        Arc::new(Mutex::new(Self::new(config)))
    }

    /// The current configuration.
    pub fn config(&self) -> &FaultConfig {
        &self.config
    }

    /// Changes the probabilities and window from now on (e.g. heals the link); the random
    /// stream continues, held copies stay held until the window releases them.
    pub fn reconfigure(&mut self, drop: f64, duplicate: f64, reorder_window: usize) {
        (self.config.drop, self.config.duplicate, self.config.reorder_window) =
            (drop, duplicate, reorder_window);
    }

    /// Counters so far.
    pub fn stats(&self) -> FaultStats {
        self.stats
    }

    /// The recorded forwarded copies since the last call (empty unless recording).
    pub fn take_forwarded(&mut self) -> Vec<Vec<u8>> {
        std::mem::take(&mut self.forwarded)
    }

    /// Passes one message through the faults; `forward` queues one copy and says whether the
    /// queue took it. Returns `false` only if the queue refused a copy of this call.
    pub fn offer(
        &mut self,
        kind: TopicKind,
        bytes: Vec<u8>,
        mut forward: impl FnMut(TopicKind, Vec<u8>) -> bool,
    ) -> bool {
        let number = self.stats.offered;
        self.stats.offered += 1;
        // Decisions are drawn in a fixed order per message, so a seed replays exactly.
        if self.rng.random_bool(self.config.drop.clamp(0.0, 1.0)) {
            self.stats.dropped += 1;
            return true;
        }
        let copies = if self.rng.random_bool(self.config.duplicate.clamp(0.0, 1.0)) { 2 } else { 1 };
        self.stats.duplicated += copies - 1;
        let mut taken = true;
        for _ in 0..copies {
            self.held.push((number, kind, bytes.clone()));
            while self.held.len() > self.config.reorder_window {
                let index = if self.config.reorder_window == 0 {
                    0
                } else {
                    self.rng.random_range(0..self.held.len())
                };
                let (held_number, kind, bytes) = self.held.remove(index);
                taken &= self.release(held_number, kind, bytes, &mut forward);
            }
        }
        taken
    }

    fn release(
        &mut self,
        number: u64,
        kind: TopicKind,
        bytes: Vec<u8>,
        forward: &mut impl FnMut(TopicKind, Vec<u8>) -> bool,
    ) -> bool {
        if self.last_released.is_some_and(|last| number < last) {
            self.stats.reordered += 1;
        }
        self.last_released = Some(self.last_released.map_or(number, |last| last.max(number)));
        let copy = self.config.record.then(|| bytes.clone());
        if forward(kind, bytes) {
            self.stats.forwarded += 1;
            self.forwarded.extend(copy);
            true
        } else {
            self.stats.refused += 1;
            false
        }
    }
}

/// Offers one message of a link through `faults` into the link's queue `tx`.
pub(crate) fn offer_to_queue(
    faults: &SharedFaults,
    kind: TopicKind,
    bytes: Vec<u8>,
    tx: &mpsc::Sender<(TopicKind, Vec<u8>)>,
) -> bool {
    let mut faults = faults.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    faults.offer(kind, bytes, |kind, bytes| tx.try_send((kind, bytes)).is_ok())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `n` numbered messages through `config`; returns what came out, in order.
    fn run(config: FaultConfig, n: u8) -> (Vec<u8>, FaultStats) {
        let mut faults = SendFaults::new(config);
        let mut out = Vec::new();
        for i in 0..n {
            faults.offer(TopicKind::Landmarks, vec![i], |_, bytes| {
                out.push(bytes[0]);
                true
            });
        }
        (out, faults.stats())
    }

    #[test]
    fn no_faults_forward_everything_once_in_order() {
        let (out, stats) = run(FaultConfig::none(1), 100);
        assert_eq!(out, (0..100).collect::<Vec<_>>());
        assert_eq!((stats.offered, stats.forwarded, stats.dropped, stats.duplicated), (100, 100, 0, 0));
    }

    #[test]
    fn drops_duplicates_and_reorders_at_the_configured_rates_and_replay_per_seed() {
        let config = FaultConfig { drop: 0.2, duplicate: 0.1, reorder_window: 4, ..FaultConfig::none(7) };
        let (out, stats) = run(config.clone(), 250);
        let (again, _) = run(config.clone(), 250);
        assert_eq!(out, again, "same seed, same faults");
        let (other, _) = run(FaultConfig { seed: 8, ..config }, 250);
        assert_ne!(out, other);
        // 250 offers: 20 % dropped is 50 ± 6.3 (σ); 10 % of the rest duplicated is 20 ± 4.2.
        assert!((25..=75).contains(&stats.dropped), "{stats:?}");
        assert!((7..=33).contains(&stats.duplicated), "{stats:?}");
        assert!(stats.reordered > 10, "{stats:?}");
        // Everything forwarded was offered; at most `window` copies are still held.
        let copies = stats.offered - stats.dropped + stats.duplicated;
        assert_eq!(stats.forwarded, out.len() as u64);
        assert!(copies - stats.forwarded <= 4, "{stats:?}");
        let mut counts = [0u32; 250];
        for &i in &out {
            counts[usize::from(i)] += 1;
        }
        assert!(counts.iter().all(|&c| c <= 2));
        assert!(counts.contains(&2));
        // A message is delayed by a bounded number of others: held copies are released at
        // random, so "bounded" is probabilistic; with window 4 no displacement near 100.
        for (position, &i) in out.iter().enumerate() {
            assert!(position.abs_diff(usize::from(i)) < 100, "{i} at {position}");
        }
    }

    #[test]
    fn reconfiguring_heals_and_recording_keeps_what_was_forwarded() {
        let mut faults = SendFaults::new(FaultConfig { drop: 1.0, record: true, ..FaultConfig::none(3) });
        let mut out = 0;
        for i in 0..10u8 {
            faults.offer(TopicKind::Grid, vec![i], |_, _| {
                out += 1;
                true
            });
        }
        assert_eq!((out, faults.stats().dropped), (0, 10));
        faults.reconfigure(0.0, 0.0, 0);
        assert!(faults.offer(TopicKind::Grid, vec![42], |_, _| true));
        assert!(!faults.offer(TopicKind::Grid, vec![43], |_, _| false), "a full queue is reported");
        assert_eq!(faults.take_forwarded(), vec![vec![42]], "a refused copy is not recorded");
        assert!(faults.take_forwarded().is_empty());
        assert_eq!(faults.stats().refused, 1);
    }
}
