//! Sans-IO robot-robot sightings: the server's store of what each robot reported to have
//! seen of the others, and the pairing of *mutual* sightings into relative-pose candidates
//! between two robots' map frames (`fleetmap_slam::alignment::sighting`).
//!
//! # Store
//! A sighting is identified by `(observer, observed, t_s)`: the observer's robot id (the
//! message's, checked against its key), the robot it names, and the observer's stamp. One copy
//! is kept per identity (an agent repeats each sighting in a few messages; repeats and
//! duplicates change nothing); two different contents under one identity (not something an
//! agent sends) are resolved by the larger `seq` of their messages, so the order they arrive
//! in does not matter. Per observer at most [`SightingConfig::max_per_observer`] are kept: the
//! newest by stamp, so a late old sighting beyond the bound is dropped whatever the order. An
//! observer's new epoch (its new map frame) drops all its sightings
//! ([`SightingStore::reset_observer`]): their poses are in the old frame.
//!
//! # Pairing
//! Only *mutual* sightings are used: robot `a` saw `b` at `t_a` and `b` saw `a` at `t_b`, with
//! `|t_a − t_b| ≤` [`SightingConfig::max_gap_s`] (the fleet's clocks must agree well within
//! that). For the robot pair `a < b` (by id), every sighting `a → b` is paired with the `b → a`
//! nearest in time (ties: the earlier). One range-bearing measurement alone constrains only two
//! of the three degrees of freedom of `a_from_b` (where `b` is in `a`'s body frame, not which
//! way it faces): as a candidate for PCM, which compares full SE(2) estimates, it would need a
//! degenerate covariance, so single sightings are kept but not used. The mutual pair gives
//! `b`'s heading too (Zhou & Roumeliotis 2006; see `sighting.rs`).
//!
//! The sightings of one *encounter* share most of their error: both robots' pose estimates,
//! and whatever is wrong with them, barely change while the two see each other. Several
//! candidates of one encounter are therefore one piece of evidence seen several times, and
//! PCM, which counts agreeing candidates as independent sources, must not be shown them as
//! several. On MR.CLAM dataset 9, whose robots' own EKFs jump by metres, one encounter's
//! candidates (three to eight, one per second) agreed with each other and aligned four robots
//! wrongly, one 55.8 m out. So per robot pair the mutual pairs, in order of `t_a`, are cut
//! into encounters:
//! - a new encounter begins when `t_a` is more than [`SightingConfig::encounter_gap_s`] after
//!   the previous mutual pair's;
//! - one lasting longer than [`SightingConfig::max_encounter_s`] is cut into pieces that long
//!   (robots travelling together keep re-observing landmarks, so their errors change).
//!
//! Each encounter gives one candidate, its pair with the smallest gap (ties: the earlier), and
//! the newest [`SightingConfig::max_candidates_per_pair`] encounters are kept. Agreement
//! between encounters is then a real test: a robot whose estimate jumped between two
//! encounters gives two disagreeing candidates. Each candidate is `a_from_b` from
//! [`mutual_sighting_candidate`] with the two observers' poses at their own stamps. Neither
//! robot stood still between `t_a` and `t_b`: with speed and turn rate bounded by
//! [`SightingConfig::max_speed_mps`] and [`SightingConfig::max_turn_rate_radps`], each
//! measurement's noise is inflated to first order by the motion the gap `g` allows,
//!
//! ```text
//! σ_r² = σ_r0² + (v g)²,    σ_φ² = σ_φ0² + (ω g)² + (v g / r)²     (r: the shorter range)
//! ```
//!
//! (the bound taken as one standard deviation), so a pair far apart in time counts for less.
//!
//! # Order independence
//! The candidates are a function of the stored set only: observers and observed robots in id
//! order, sightings in stamp order. Duplicated, reordered or repeated sighting messages give
//! the same store, hence the same candidates.

use std::collections::BTreeMap;

use fleetmap_proto::{PoseEstimate, SightingEntry};

use crate::durable::SightingRecord;
use fleetmap_slam::alignment::RelativePoseCandidate;
use fleetmap_slam::alignment::sighting::{PoseWithCovariance, SightingNoise, mutual_sighting_candidate};
use fleetmap_slam::estimator::RangeBearing;
use fleetmap_slam::geometry::Pose2;
use nalgebra::Matrix3;

/// Settings of the sighting store and pairing.
#[derive(Debug, Clone, PartialEq)]
pub struct SightingConfig {
    /// Largest time between the two sightings of a mutual pair \[s\]. Default 0.5 s.
    pub max_gap_s: f64,
    /// Noise of one robot-robot measurement. Default 0.1 m, 0.01 rad.
    pub noise: SightingNoise,
    /// Fastest a robot moves, for the gap's noise inflation \[m/s\]. Default 0.5 m/s.
    pub max_speed_mps: f64,
    /// Fastest a robot turns, for the gap's noise inflation \[rad/s\]. Default 1 rad/s.
    pub max_turn_rate_radps: f64,
    /// A mutual pair more than this after the previous one of the same robot pair begins a
    /// new encounter \[s\]. Default 10 s: MR.CLAM's robots see each other in bursts a few
    /// seconds long, with sightings about a second apart within one.
    pub encounter_gap_s: f64,
    /// An encounter longer than this is cut into pieces this long \[s\]. Default 30 s.
    pub max_encounter_s: f64,
    /// Candidates kept per robot pair, one per encounter (the newest encounters). Default 8.
    pub max_candidates_per_pair: usize,
    /// Sightings kept per observer (the newest by stamp). Default 4096.
    pub max_per_observer: usize,
}

impl Default for SightingConfig {
    fn default() -> Self {
        Self {
            max_gap_s: 0.5,
            noise: SightingNoise { range_std_m: 0.1, bearing_std_rad: 0.01 },
            max_speed_mps: 0.5,
            max_turn_rate_radps: 1.0,
            encounter_gap_s: 10.0,
            max_encounter_s: 30.0,
            max_candidates_per_pair: 8,
            max_per_observer: 4096,
        }
    }
}

/// Counters of the sighting store.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct SightingStats {
    /// Sightings held now (all observers).
    pub stored: usize,
    /// Sighting entries received in accepted messages.
    pub received: u64,
    /// Received entries that were already held (repeats, duplicates, reordered copies).
    pub duplicates: u64,
    /// Entries dropped because their observer holds [`SightingConfig::max_per_observer`]
    /// newer ones.
    pub dropped: u64,
    /// Mutual pairs found by the last pairing (before thinning).
    pub mutual_pairs: usize,
    /// Candidates built by the last pairing.
    pub candidates: usize,
    /// Held sightings of robots the server does not know, at the last pairing.
    pub unknown_observed: usize,
}

/// The identity of a held sighting within its observer's: `(stamp key, observed id)`, in the
/// store's order (by stamp, then observed robot).
pub type SightingKey = (i64, String);

/// What [`SightingStore::apply`] did with one message's entries.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Applied {
    /// Entries that changed the store (inserted, or replaced by a newer content).
    pub changed: usize,
    /// Every sighting of the observer that was inserted, replaced, evicted (by the bound) or
    /// given a larger `seq` by a repeat: what the durable store has to rewrite or delete.
    pub touched: Vec<SightingKey>,
}

/// A stamp as a totally ordered integer (finite stamps; `-0.0` is `0.0`): the first half of a
/// [`SightingKey`].
pub fn stamp_key(t_s: f64) -> i64 {
    let t = if t_s == 0.0 { 0.0 } else { t_s };
    let bits = t.to_bits() as i64;
    bits ^ (((bits >> 63) as u64) >> 1) as i64
}

#[derive(Debug, Clone, PartialEq)]
struct Stored {
    t_s: f64,
    seq: u64,
    range_m: f64,
    bearing_rad: f64,
    pose: PoseEstimate,
}

/// One mutual sighting pair turned into a candidate.
#[derive(Debug, Clone, PartialEq)]
pub struct PairCandidate {
    /// The robot whose frame the candidate maps into (the smaller id).
    pub robot_a: String,
    /// The other robot.
    pub robot_b: String,
    /// `a`'s stamp of the pair \[s\].
    pub t_s: f64,
    /// `|t_a − t_b|` \[s\].
    pub gap_s: f64,
    /// `a_from_b` with its covariance (kind `Sighting`).
    pub candidate: RelativePoseCandidate,
}

/// Every observer's sightings (see the [module docs](self)).
#[derive(Debug, Clone, Default)]
pub struct SightingStore {
    config: SightingConfig,
    /// Observer id → `(stamp key, observed id)` → the sighting.
    observers: BTreeMap<String, BTreeMap<(i64, String), Stored>>,
    /// The store changed since the last pairing.
    dirty: bool,
    stats: SightingStats,
}

impl SightingStore {
    /// An empty store.
    pub fn new(config: SightingConfig) -> Self {
        Self { config, ..Self::default() }
    }

    /// The configuration.
    pub fn config(&self) -> &SightingConfig {
        &self.config
    }

    /// Counters.
    pub fn stats(&self) -> SightingStats {
        SightingStats { stored: self.observers.values().map(BTreeMap::len).sum(), ..self.stats }
    }

    /// Whether the store changed since the last [`Self::pair`].
    pub fn is_dirty(&self) -> bool {
        self.dirty
    }

    /// Stores the (validated) entries of a message of `observer` with sequence number `seq`;
    /// returns how many changed the store and which sightings it touched.
    pub fn apply(&mut self, observer: &str, seq: u64, entries: &[SightingEntry]) -> Applied {
        let max = self.config.max_per_observer.max(1);
        let held = self.observers.entry(observer.to_owned()).or_default();
        let mut changed = 0;
        let mut touched = Vec::new();
        for e in entries {
            self.stats.received += 1;
            let key = (stamp_key(e.t_s), e.observed.clone());
            let new =
                Stored { t_s: e.t_s, seq, range_m: e.range_m, bearing_rad: e.bearing_rad, pose: e.pose };
            match held.get_mut(&key) {
                Some(old) if old.seq < seq && !same_content(old, &new) => {
                    *old = new;
                    changed += 1;
                    touched.push(key);
                }
                Some(old) => {
                    // The larger seq is the one kept (it decides a later conflict, so the
                    // durable record follows it too).
                    if old.seq < seq {
                        old.seq = seq;
                        touched.push(key);
                    }
                    self.stats.duplicates += 1;
                }
                None => {
                    if held.len() >= max && held.first_key_value().is_some_and(|(oldest, _)| key < *oldest) {
                        self.stats.dropped += 1;
                        continue;
                    }
                    held.insert(key.clone(), new);
                    changed += 1;
                    touched.push(key);
                    while held.len() > max {
                        touched.extend(held.pop_first().map(|(evicted, _)| evicted));
                        self.stats.dropped += 1;
                    }
                }
            }
        }
        self.dirty |= changed > 0;
        Applied { changed, touched }
    }

    /// `observer`'s held sighting `key`, as a durable record (`None`: not held).
    pub fn record(&self, observer: &str, key: &SightingKey) -> Option<SightingRecord> {
        Some(durable_record(key, self.observers.get(observer)?.get(key)?))
    }

    /// Every held sighting of `observer` as durable records, in the store's order.
    pub fn records(&self, observer: &str) -> Vec<SightingRecord> {
        let Some(held) = self.observers.get(observer) else { return Vec::new() };
        held.iter().map(|(key, s)| durable_record(key, s)).collect()
    }

    /// Refills `observer` from its durable records (a server restarted on its store): the
    /// same as applying them, each with its own `seq`, so the bound and the identities hold as
    /// before. Counters are left alone (they start at zero after a restart).
    pub fn restore_observer(&mut self, observer: &str, records: &[SightingRecord]) {
        let stats = self.stats;
        for r in records {
            let entry = SightingEntry {
                t_s: r.t_s,
                observed: r.observed.clone(),
                range_m: r.range_m,
                bearing_rad: r.bearing_rad,
                pose: r.pose,
            };
            self.apply(observer, r.seq, std::slice::from_ref(&entry));
        }
        self.stats = stats;
    }

    /// Drops every sighting of `observer` (its new epoch, or it was forgotten).
    pub fn reset_observer(&mut self, observer: &str) {
        if self.observers.remove(observer).is_some_and(|held| !held.is_empty()) {
            self.dirty = true;
        }
    }

    /// The candidates of every mutual pair (see the [module docs](self)), in (robot a, robot
    /// b, stamp) order; `known` tells which robot ids the caller knows (sightings of others are
    /// counted, and cannot pair anyway). Clears the dirty flag.
    pub fn pair(&mut self, known: impl Fn(&str) -> bool) -> Vec<PairCandidate> {
        self.dirty = false;
        let mut out = Vec::new();
        let (mut mutual_pairs, mut unknown) = (0, 0);
        for (a, held_a) in &self.observers {
            unknown += held_a.keys().filter(|(_, observed)| !known(observed)).count();
            // Robots b > a that a saw, each with a's sightings of it in stamp order.
            let mut by_observed: BTreeMap<&str, Vec<&Stored>> = BTreeMap::new();
            for ((_, observed), s) in held_a {
                if observed.as_str() > a.as_str() && known(observed) && known(a) {
                    by_observed.entry(observed.as_str()).or_default().push(s);
                }
            }
            for (b, seen_by_a) in by_observed {
                let Some(held_b) = self.observers.get(b) else { continue };
                let seen_by_b: Vec<&Stored> =
                    held_b.iter().filter(|((_, o), _)| o == a).map(|(_, s)| s).collect();
                if seen_by_b.is_empty() {
                    continue;
                }
                // Per encounter (module docs): the pair with the smallest gap (ties: the earlier
                // t_a, which comes first). `seen_by_a` is in stamp order.
                let mut encounters: Vec<(&Stored, &Stored, f64)> = Vec::new();
                let (mut start_s, mut last_s) = (f64::NEG_INFINITY, f64::NEG_INFINITY);
                for &sa in &seen_by_a {
                    let Some((sb, gap)) = nearest(&seen_by_b, sa.t_s, self.config.max_gap_s) else {
                        continue;
                    };
                    mutual_pairs += 1;
                    let new_encounter = sa.t_s - last_s > self.config.encounter_gap_s
                        || sa.t_s - start_s > self.config.max_encounter_s;
                    last_s = sa.t_s;
                    if new_encounter {
                        start_s = sa.t_s;
                        encounters.push((sa, sb, gap));
                    } else if let Some(best) = encounters.last_mut()
                        && gap < best.2
                    {
                        *best = (sa, sb, gap);
                    }
                }
                let skip = encounters.len().saturating_sub(self.config.max_candidates_per_pair);
                for (sa, sb, gap) in encounters.into_iter().skip(skip) {
                    if let Some(candidate) = self.candidate(sa, sb, gap) {
                        out.push(PairCandidate {
                            robot_a: a.clone(),
                            robot_b: b.to_owned(),
                            t_s: sa.t_s,
                            gap_s: gap,
                            candidate,
                        });
                    }
                }
            }
        }
        self.stats.mutual_pairs = mutual_pairs;
        self.stats.candidates = out.len();
        self.stats.unknown_observed = unknown;
        out
    }

    /// `a_from_b` of the pair `a → b` (`sa`) and `b → a` (`sb`), the noise inflated for `gap`.
    fn candidate(&self, sa: &Stored, sb: &Stored, gap: f64) -> Option<RelativePoseCandidate> {
        let c = &self.config;
        let (v, w) = (c.max_speed_mps * gap, c.max_turn_rate_radps * gap);
        let r = sa.range_m.min(sb.range_m);
        let noise = SightingNoise {
            range_std_m: (c.noise.range_std_m.powi(2) + v * v).sqrt(),
            bearing_std_rad: (c.noise.bearing_std_rad.powi(2) + w * w + (v / r).powi(2)).sqrt(),
        };
        mutual_sighting_candidate(
            &pose_with_covariance(&sa.pose),
            &pose_with_covariance(&sb.pose),
            &RangeBearing { range_m: sa.range_m, bearing_rad: sa.bearing_rad },
            &RangeBearing { range_m: sb.range_m, bearing_rad: sb.bearing_rad },
            &noise,
            0,
        )
    }
}

/// The durable record of the held sighting `s` under `key`.
fn durable_record(key: &SightingKey, s: &Stored) -> SightingRecord {
    SightingRecord {
        observed: key.1.clone(),
        t_s: s.t_s,
        seq: s.seq,
        range_m: s.range_m,
        bearing_rad: s.bearing_rad,
        pose: s.pose,
    }
}

fn same_content(a: &Stored, b: &Stored) -> bool {
    a.range_m == b.range_m && a.bearing_rad == b.bearing_rad && a.pose == b.pose
}

/// The sighting of `sorted` (by stamp) nearest to `t_s` within `max_gap_s`, ties the earlier,
/// with its gap.
fn nearest<'a>(sorted: &[&'a Stored], t_s: f64, max_gap_s: f64) -> Option<(&'a Stored, f64)> {
    let i = sorted.partition_point(|s| s.t_s < t_s);
    let before = i.checked_sub(1).map(|j| sorted[j]);
    let after = sorted.get(i).copied();
    let best = match (before, after) {
        (Some(x), Some(y)) => {
            if t_s - x.t_s <= y.t_s - t_s {
                x
            } else {
                y
            }
        }
        (Some(x), None) | (None, Some(x)) => x,
        (None, None) => return None,
    };
    let gap = (best.t_s - t_s).abs();
    (gap <= max_gap_s).then_some((best, gap))
}

/// The wire pose estimate as the alignment's pose with a full covariance matrix.
pub fn pose_with_covariance(p: &PoseEstimate) -> PoseWithCovariance {
    let [xx, xy, xt, yy, yt, tt] = p.cov;
    PoseWithCovariance {
        pose: Pose2::new(p.pose[0], p.pose[1], p.pose[2]),
        covariance: Matrix3::new(xx, xy, xt, xy, yy, yt, xt, yt, tt),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fleetmap_slam::geometry::wrap_angle;

    fn pose_estimate(p: &Pose2) -> PoseEstimate {
        PoseEstimate { pose: [p.x, p.y, p.theta], cov: [1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-5] }
    }

    /// The exact sighting of `to` from `from` (both world poses), reported with `from_in_map`.
    fn seen(t_s: f64, observed: &str, from: &Pose2, to: &Pose2, from_in_map: &Pose2) -> SightingEntry {
        let (dx, dy) = (to.x - from.x, to.y - from.y);
        SightingEntry {
            t_s,
            observed: observed.into(),
            range_m: dx.hypot(dy),
            bearing_rad: wrap_angle(dy.atan2(dx) - from.theta),
            pose: pose_estimate(from_in_map),
        }
    }

    /// Robot a's map frame is the world; b's is `world_from_b`. Both stand still.
    fn encounter(times_a: &[f64], times_b: &[f64]) -> (Vec<SightingEntry>, Vec<SightingEntry>, Pose2) {
        let world_from_b = Pose2::new(2.0, -1.0, 0.8);
        let a = Pose2::new(1.0, 1.0, 0.3);
        let b = Pose2::new(3.5, 2.0, -2.0);
        let b_in_map = world_from_b.inverse().compose(&b);
        let by_a = times_a.iter().map(|&t| seen(t, "b", &a, &b, &a)).collect();
        let by_b = times_b.iter().map(|&t| seen(t, "a", &b, &a, &b_in_map)).collect();
        (by_a, by_b, world_from_b)
    }

    fn all_known(_: &str) -> bool {
        true
    }

    #[test]
    fn mutual_pairs_within_the_gap_give_the_frames_transform() {
        let (by_a, by_b, truth) = encounter(&[10.0, 11.2, 15.0], &[10.1, 11.9, 20.0]);
        let mut store = SightingStore::new(SightingConfig::default());
        store.apply("a", 1, &by_a);
        store.apply("b", 1, &by_b);
        let pairs = store.pair(all_known);
        // 10.0 ↔ 10.1 and 11.2 ↔ 11.9 are within 0.5 s? Only the first: 0.7 s is too far.
        assert_eq!(pairs.len(), 1, "{pairs:?}");
        let p = &pairs[0];
        assert_eq!((p.robot_a.as_str(), p.robot_b.as_str(), p.t_s), ("a", "b", 10.0));
        assert!((p.gap_s - 0.1).abs() < 1e-9);
        let d = p.candidate.a_from_b.to_vector() - truth.to_vector();
        assert!(d.xy().norm() < 1e-9 && wrap_angle(d.z).abs() < 1e-9, "{:?}", p.candidate.a_from_b);
        assert_eq!(store.stats().mutual_pairs, 1);
        // A single (non-mutual) sighting pairs with nothing.
        let mut lonely = SightingStore::new(SightingConfig::default());
        lonely.apply("a", 1, &by_a);
        assert!(lonely.pair(all_known).is_empty());
    }

    #[test]
    fn the_gap_inflates_the_covariance() {
        let (by_a, by_b, _) = encounter(&[10.0, 30.0], &[10.0, 30.4]);
        let mut store = SightingStore::new(SightingConfig::default());
        store.apply("a", 1, &by_a);
        store.apply("b", 1, &by_b);
        let pairs = store.pair(all_known);
        assert_eq!(pairs.len(), 2);
        let (tight, loose) = (&pairs[0].candidate.covariance, &pairs[1].candidate.covariance);
        for i in 0..3 {
            assert!(loose[(i, i)] > 2.0 * tight[(i, i)], "{tight} vs {loose}");
        }
    }

    #[test]
    fn one_candidate_per_encounter_the_nearest_in_time() {
        // One encounter at 10.0-12.5 s (its best pair: 10.3 ↔ 10.28), a second from 40 s (more
        // than 10 s after the first's last pair; its best 41.0 ↔ 41.1), and a long third one
        // of a pair every second from 100 s to 165 s, all with the same gap, cut at 30 s:
        // pieces starting at 100, 131 and 162 s, each represented by its first pair.
        let long: Vec<f64> = (100..=165).map(f64::from).collect();
        let mut times_a = vec![10.0, 10.3, 10.6, 12.5, 40.0, 41.0];
        times_a.extend(&long);
        let mut times_b = vec![10.28, 12.6, 40.2, 41.1];
        times_b.extend(long.iter().map(|t| t + 0.125));
        let (by_a, by_b, _) = encounter(&times_a, &times_b);
        let mut store = SightingStore::new(SightingConfig::default());
        store.apply("a", 1, &by_a);
        store.apply("b", 1, &by_b);
        let pairs = store.pair(all_known);
        let stamps: Vec<f64> = pairs.iter().map(|p| p.t_s).collect();
        assert_eq!(stamps, vec![10.3, 41.0, 100.0, 131.0, 162.0]);
        assert_eq!(store.stats().mutual_pairs, 6 + long.len());
        // Only the newest encounters are kept.
        let config = SightingConfig { max_candidates_per_pair: 2, ..SightingConfig::default() };
        let mut store = SightingStore::new(config);
        store.apply("a", 1, &by_a);
        store.apply("b", 1, &by_b);
        assert_eq!(store.pair(all_known).iter().map(|p| p.t_s).collect::<Vec<_>>(), vec![131.0, 162.0]);
    }

    #[test]
    fn duplicates_and_reordering_give_the_same_candidates() {
        // Ten encounters 20 s apart, three sightings 0.37 s apart in each.
        let times: Vec<f64> =
            (0..30).map(|i| 5.0 + 20.0 * f64::from(i / 3) + 0.37 * f64::from(i % 3)).collect();
        let shifted: Vec<f64> = times.iter().map(|t| t + 0.05).collect();
        let (by_a, by_b, _) = encounter(&times, &shifted);
        let mut reference = SightingStore::new(SightingConfig::default());
        reference.apply("a", 1, &by_a);
        reference.apply("b", 1, &by_b);
        let expected = reference.pair(all_known);
        assert_eq!(expected.len(), 8);
        // Messages of 3 entries, each sent twice, in a scrambled order, with other seqs.
        let mut messages: Vec<(&str, u64, Vec<SightingEntry>)> = Vec::new();
        for (robot, entries) in [("a", &by_a), ("b", &by_b)] {
            for (k, chunk) in entries.chunks(3).enumerate() {
                for copy in 0..2u64 {
                    messages.push((robot, 10 * k as u64 + copy, chunk.to_vec()));
                }
            }
        }
        for seed in 0..5u64 {
            let mut order: Vec<usize> = (0..messages.len()).collect();
            // A deterministic shuffle (Fisher–Yates with an LCG).
            let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
            for i in (1..order.len()).rev() {
                state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                order.swap(i, (state >> 33) as usize % (i + 1));
            }
            let mut store = SightingStore::new(SightingConfig::default());
            for &m in &order {
                let (robot, seq, entries) = &messages[m];
                store.apply(robot, *seq, entries);
            }
            assert_eq!(store.pair(all_known), expected, "shuffle {seed}");
            assert_eq!(store.stats().stored, 60);
            assert_eq!(store.stats().duplicates, 60);
        }
    }

    #[test]
    fn the_bound_keeps_the_newest_whatever_the_order() {
        let config = SightingConfig { max_per_observer: 5, ..SightingConfig::default() };
        let (by_a, _, _) = encounter(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0], &[]);
        let mut forward = SightingStore::new(config.clone());
        forward.apply("a", 1, &by_a);
        let mut backward = SightingStore::new(config);
        let reversed: Vec<_> = by_a.iter().rev().cloned().collect();
        backward.apply("a", 1, &reversed);
        let stamps = |s: &SightingStore| s.observers["a"].values().map(|x| x.t_s).collect::<Vec<_>>();
        assert_eq!(stamps(&forward), vec![4.0, 5.0, 6.0, 7.0, 8.0]);
        assert_eq!(stamps(&forward), stamps(&backward));
        assert_eq!((forward.stats().dropped, backward.stats().dropped), (3, 3));
    }

    #[test]
    fn a_repeat_with_a_larger_seq_is_touched_so_the_record_follows() {
        let (by_a, _, _) = encounter(&[1.0], &[]);
        let mut store = SightingStore::new(SightingConfig::default());
        let key = (stamp_key(1.0), "b".to_owned());
        assert_eq!(store.apply("a", 5, &by_a), Applied { changed: 1, touched: vec![key.clone()] });
        assert_eq!(store.apply("a", 7, &by_a), Applied { changed: 0, touched: vec![key.clone()] });
        assert_eq!(store.apply("a", 6, &by_a), Applied { changed: 0, touched: vec![] });
        assert_eq!(store.record("a", &key).map(|r| r.seq), Some(7));
        assert_eq!(store.records("a").len(), 1);
    }

    #[test]
    fn unknown_robots_and_resets() {
        let (by_a, by_b, _) = encounter(&[10.0], &[10.0]);
        let mut store = SightingStore::new(SightingConfig::default());
        store.apply("a", 1, &by_a);
        store.apply("b", 1, &by_b);
        assert!(store.pair(|id| id == "a").is_empty());
        assert_eq!(store.stats().unknown_observed, 1);
        assert_eq!(store.pair(all_known).len(), 1);
        assert!(!store.is_dirty());
        store.reset_observer("b");
        assert!(store.is_dirty());
        assert!(store.pair(all_known).is_empty());
        assert_eq!(store.stats().stored, 1);
    }
}
