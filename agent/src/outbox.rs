//! The agent's on-disk outbox (`run --state-dir DIR`): the landmark entries this agent built
//! into messages that the server has not acknowledged yet, so that a restarted agent (after a
//! crash, `kill -9`, a power cut) sends them again instead of losing them.
//!
//! # What it holds
//! *State, not messages*: per landmark `(scope, id)` the latest entry the agent built (a live
//! marginal or a zero-information retraction, the tombstone), with the seq of the last message
//! that carried it to the link. A newer entry for the same landmark replaces the older one
//! (counted as *coalesced*: the server keeps only the newest anyway), so however long an outage
//! lasts the outbox holds at most one entry per landmark. It is bounded by
//! [`MAX_OUTBOX_ENTRIES`]: a new landmark arriving at a full outbox evicts the entry recorded
//! longest ago (counted and logged), never the new one.
//!
//! # When entries leave
//! [`Outbox::acknowledged`] takes the server's ack (its largest durably stored `(epoch, seq)`
//! of this robot, asked on every (re)connection and refreshed periodically by the link) and
//! drops every entry whose last send is at or below it. An entry whose message the link
//! refused (queue full) is marked unsent ([`Outbox::refused`]) and no ack removes it until a
//! later message carries it. The ack is a watermark, not a set: a copy lost *silently* below a
//! later stored message (a congestion drop, a full server queue) is trimmed too; the live core's
//! round-robin sends that landmark again within one cycle, which records it again, so only a
//! crash inside that window can lose it (and the server then still holds its previous entry).
//!
//! # The epoch rule
//! Entries are only worth replaying into the epoch they were built in: a new epoch makes the
//! server drop every entry of the old one on its first message, and its ids (local ids) or
//! versions (grid tiles) start again, so an old entry replayed into it would be a ghost or
//! would shadow newer state. [`Outbox::open`] therefore loads the entries only when the
//! file's epoch is the run's epoch (a restart that continues its epoch, `state.rs`), and
//! otherwise discards them (reported in [`Opened::discarded`]). The shell keeps an outbox only
//! for robots that may continue their epoch (known-id landmarks); others take a new epoch on
//! every restart, for which there would never be anything to replay.
//!
//! # File format and writes
//! `DIR/agent-outbox.bin`, little-endian, fixed layout:
//!
//! | bytes | field |
//! |---|---|
//! | 24 | [`FORMAT`] |
//! | 1 + n | robot id length `n` (1..=64), its UTF-8 bytes |
//! | 8 | epoch |
//! | 4 | entry count (≤ [`MAX_OUTBOX_ENTRIES`]) |
//! | count × [`RECORD_BYTES`] | landmark id `u32`, scope `u8` (0 global, 1 local), `Λ` 4 × `f64`, `η` 2 × `f64` (IEEE-754 bits, so a replayed entry is bit-identical) |
//! | 8 | FNV-1a 64 of everything before |
//!
//! The length must match the count exactly and the checksum must hold, otherwise the file is
//! reported as corrupt with its path (the agent refuses to start rather than silently forget
//! what it holds; move the file away to start without it). The outbox is small (it is trimmed
//! at every ack, about every two seconds), so [`Outbox::save`] rewrites it whole, as `state.rs`
//! writes its file: to `agent-outbox.bin.tmp`, fsync, rename over the file, fsync the
//! directory — a crash leaves the old or the new file, never a torn one. The largest file
//! (a full outbox) is about 212 KiB. The shell saves it before it hands a message to the link,
//! so nothing leaves the agent that a crash could lose. (A redb table would write only the
//! changed entries, but a whole rewrite of a few KiB costs about the same fsync, and one plain
//! file needs no database engine, lock or compaction on the robot.)
//!
//! A file of another robot is refused, like the state file (one state directory per robot).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use fleetmap_proto as proto;

/// The outbox file's name in the state directory.
pub const OUTBOX_FILE: &str = "agent-outbox.bin";

/// The first bytes of an outbox file: what kind of file it is, and the layout version.
pub const FORMAT: &[u8; 24] = b"fleetmap-agent-outbox/1\n";

/// Most entries an outbox keeps (see the [module docs](self)).
pub const MAX_OUTBOX_ENTRIES: usize = 4096;

/// Encoded size of one entry \[bytes\].
pub const RECORD_BYTES: usize = 4 + 1 + 6 * 8;

/// Largest possible outbox file \[bytes\].
pub const MAX_OUTBOX_FILE_BYTES: usize =
    FORMAT.len() + 1 + proto::MAX_ROBOT_ID_LEN + 8 + 4 + MAX_OUTBOX_ENTRIES * RECORD_BYTES + 8;

/// Why the outbox could not be used. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum OutboxError {
    /// Reading, writing or renaming failed.
    #[error("agent outbox {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a valid outbox file.
    #[error("agent outbox {path} is corrupt: {reason} (move it away to start without it)")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The file belongs to another robot.
    #[error(
        "agent outbox {path} belongs to robot {stored:?}, not {requested:?}: use one state directory per robot"
    )]
    OtherRobot {
        /// The file.
        path: PathBuf,
        /// Its robot.
        stored: String,
        /// The robot this agent runs.
        requested: String,
    },
    /// The outbox is configured with fewer entries than one message carries.
    #[error("agent outbox {path}: a bound of {max_entries} entries is below one message's {per_message}")]
    Bound {
        /// The file.
        path: PathBuf,
        /// The requested bound.
        max_entries: usize,
        /// Entries one message may carry.
        per_message: usize,
    },
}

/// An older epoch's outbox that [`Outbox::open`] did not load.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Discarded {
    /// The file's epoch.
    pub epoch: u64,
    /// Its entries.
    pub entries: usize,
}

/// What [`Outbox::open`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Opened {
    /// Entries loaded, to be sent again before anything else.
    pub loaded: usize,
    /// A file of another epoch, not loaded (see the [module docs](self)).
    pub discarded: Option<Discarded>,
}

/// Counters of an outbox since it was opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize)]
pub struct OutboxStats {
    /// Entries recorded from messages.
    pub recorded: u64,
    /// Recorded entries that replaced a pending entry of the same landmark.
    pub coalesced: u64,
    /// Pending entries dropped because the outbox was full (the oldest recorded first).
    pub evicted: u64,
    /// Entries removed because an ack covered them.
    pub trimmed: u64,
    /// Files written.
    pub writes: u64,
    /// Size of the last file written \[bytes\].
    pub last_write_bytes: usize,
}

#[derive(Debug, Clone)]
struct Pending {
    entry: proto::LandmarkEntry,
    /// Seq of the last message that carried it to the link; `None`: loaded from the file, or
    /// its last message was refused by the link (no ack may remove it).
    sent: Option<u64>,
    /// When it was recorded (a counter): the outbox evicts the smallest when full.
    recorded: u64,
}

/// One robot's outbox: pending entries in memory, saved to its file. See the
/// [module docs](self).
#[derive(Debug)]
pub struct Outbox {
    path: PathBuf,
    robot_id: String,
    epoch: u64,
    max_entries: usize,
    pending: BTreeMap<(proto::IdScope, u32), Pending>,
    next_record: u64,
    /// Whether memory differs from the file.
    unsaved: bool,
    stats: OutboxStats,
}

impl Outbox {
    /// Opens (or starts) the outbox of robot `robot_id` running epoch `epoch` in `dir`, with
    /// the default bound [`MAX_OUTBOX_ENTRIES`]. Entries of another epoch are not loaded.
    pub fn open(dir: &Path, robot_id: &str, epoch: u64) -> Result<(Self, Opened), OutboxError> {
        Self::open_bounded(dir, robot_id, epoch, MAX_OUTBOX_ENTRIES)
    }

    /// [`Outbox::open`] keeping at most `max_entries` (at least one message's
    /// [`proto::MAX_LANDMARK_ENTRIES`], at most [`MAX_OUTBOX_ENTRIES`], which the file format
    /// allows).
    pub fn open_bounded(
        dir: &Path,
        robot_id: &str,
        epoch: u64,
        max_entries: usize,
    ) -> Result<(Self, Opened), OutboxError> {
        let path = dir.join(OUTBOX_FILE);
        if !(proto::MAX_LANDMARK_ENTRIES..=MAX_OUTBOX_ENTRIES).contains(&max_entries) {
            return Err(OutboxError::Bound { path, max_entries, per_message: proto::MAX_LANDMARK_ENTRIES });
        }
        let mut outbox = Self {
            path,
            robot_id: robot_id.to_owned(),
            epoch,
            max_entries,
            pending: BTreeMap::new(),
            next_record: 0,
            unsaved: false,
            stats: OutboxStats::default(),
        };
        let Some(file) = outbox.read()? else { return Ok((outbox, Opened::default())) };
        if file.robot_id != robot_id {
            return Err(OutboxError::OtherRobot {
                path: outbox.path,
                stored: file.robot_id,
                requested: robot_id.to_owned(),
            });
        }
        if file.epoch != epoch {
            // Rewritten (empty, this epoch) by the next save.
            outbox.unsaved = true;
            let discarded = Discarded { epoch: file.epoch, entries: file.entries.len() };
            return Ok((outbox, Opened { loaded: 0, discarded: Some(discarded) }));
        }
        let loaded = file.entries.len();
        for entry in file.entries {
            // A file of a larger bound (an older build) keeps its first entries.
            if outbox.pending.len() == max_entries {
                outbox.stats.evicted += 1;
                continue;
            }
            outbox.insert(entry, None);
        }
        // Memory is what the file holds (but for entries over a smaller bound).
        outbox.unsaved = loaded > max_entries;
        Ok((outbox, Opened { loaded: loaded.min(max_entries), discarded: None }))
    }

    /// Removes the outbox file in `dir`, if there is one (a robot that takes a new epoch on
    /// every start keeps none, see the [module docs](self)). `true` if one was removed.
    pub fn discard(dir: &Path) -> Result<bool, OutboxError> {
        let path = dir.join(OUTBOX_FILE);
        match std::fs::remove_file(&path) {
            Ok(()) => Ok(true),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(false),
            Err(source) => Err(OutboxError::Io { path, source }),
        }
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The epoch its entries belong to.
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Pending entries.
    pub fn len(&self) -> usize {
        self.pending.len()
    }

    /// Whether nothing is pending.
    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// The counters.
    pub fn stats(&self) -> OutboxStats {
        self.stats
    }

    /// The pending entries, in landmark order.
    pub fn entries(&self) -> Vec<proto::LandmarkEntry> {
        self.pending.values().map(|p| p.entry).collect()
    }

    /// Whether the pending entry of landmark `id` in `scope` (if any) waits for a send that
    /// an ack could cover: `Some(seq)` once a message carried it to the link.
    pub fn sent_seq(&self, scope: proto::IdScope, id: u32) -> Option<Option<u64>> {
        self.pending.get(&(scope, id)).map(|p| p.sent)
    }

    fn insert(&mut self, entry: proto::LandmarkEntry, sent: Option<u64>) {
        let recorded = self.next_record;
        self.next_record += 1;
        self.pending.insert((entry.scope, entry.landmark), Pending { entry, sent, recorded });
        self.unsaved = true;
    }

    /// Records the entries of `envelope`, a message about to be handed to the link: each
    /// replaces its landmark's pending entry. Returns the entries recorded; a message of
    /// another robot or epoch, or without landmark entries, records nothing.
    pub fn record(&mut self, envelope: &proto::Envelope) -> usize {
        let Some(info) = envelope.body.as_landmark_info() else { return 0 };
        if envelope.robot_id != self.robot_id || envelope.epoch != self.epoch {
            return 0;
        }
        for entry in &info.entries {
            let key = (entry.scope, entry.landmark);
            if self.pending.contains_key(&key) {
                self.stats.coalesced += 1;
            } else if self.pending.len() >= self.max_entries {
                self.evict_oldest();
            }
            self.insert(*entry, Some(envelope.seq));
            self.stats.recorded += 1;
        }
        info.entries.len()
    }

    /// Drops the entry recorded longest ago to make room for a new landmark. A linear scan:
    /// it runs only when the outbox is full.
    fn evict_oldest(&mut self) {
        let Some(key) = self.pending.iter().min_by_key(|(_, p)| p.recorded).map(|(k, _)| *k) else {
            return;
        };
        self.pending.remove(&key);
        self.stats.evicted += 1;
        if self.stats.evicted.is_power_of_two() {
            tracing::warn!(
                path = %self.path.display(),
                evicted = self.stats.evicted,
                max_entries = self.max_entries,
                "agent outbox full: dropped the oldest pending entries for newer ones"
            );
        }
    }

    /// The link refused the message with seq `seq`: its entries (those it was the last send
    /// of) are pending as never sent, so no ack removes them before a later message carries
    /// them.
    pub fn refused(&mut self, seq: u64) {
        for p in self.pending.values_mut() {
            if p.sent == Some(seq) {
                p.sent = None;
                self.unsaved = true;
            }
        }
    }

    /// Takes the server's ack (`stored`: its largest durably stored `(epoch, seq)` of this
    /// robot) and drops every entry of this epoch last sent at or below it. Returns how many.
    /// An ack of another epoch covers nothing.
    pub fn acknowledged(&mut self, stored: Option<proto::StoredSeq>) -> usize {
        let Some(acked) = stored.filter(|s| s.epoch == self.epoch).map(|s| s.seq) else { return 0 };
        let before = self.pending.len();
        self.pending.retain(|_, p| p.sent.is_none_or(|sent| sent > acked));
        let trimmed = before - self.pending.len();
        if trimmed > 0 {
            self.stats.trimmed += trimmed as u64;
            self.unsaved = true;
        }
        trimmed
    }

    /// Writes the file if memory differs from it (atomically, see the [module docs](self)).
    /// `true` if it wrote.
    pub fn save(&mut self) -> Result<bool, OutboxError> {
        if !self.unsaved {
            return Ok(false);
        }
        let bytes = self.encode();
        let temporary = self.path.with_extension("bin.tmp");
        crate::state::write_file_atomically(&self.path, &temporary, &bytes)
            .map_err(|source| OutboxError::Io { path: self.path.clone(), source })?;
        self.unsaved = false;
        self.stats.writes += 1;
        self.stats.last_write_bytes = bytes.len();
        Ok(true)
    }

    fn encode(&self) -> Vec<u8> {
        let mut bytes = Vec::with_capacity(
            FORMAT.len() + 1 + self.robot_id.len() + 12 + self.pending.len() * RECORD_BYTES + 8,
        );
        bytes.extend_from_slice(FORMAT);
        // Robot ids are 1..=64 bytes (`keys::valid_robot_id`, checked by the core's config).
        bytes.push(u8::try_from(self.robot_id.len()).unwrap_or(u8::MAX));
        bytes.extend_from_slice(self.robot_id.as_bytes());
        bytes.extend_from_slice(&self.epoch.to_le_bytes());
        bytes.extend_from_slice(&(self.pending.len() as u32).to_le_bytes());
        for p in self.pending.values() {
            let e = &p.entry;
            bytes.extend_from_slice(&e.landmark.to_le_bytes());
            bytes.push(match e.scope {
                proto::IdScope::Global => 0,
                proto::IdScope::Local => 1,
            });
            for v in e.information.iter().chain(&e.information_vector) {
                bytes.extend_from_slice(&v.to_bits().to_le_bytes());
            }
        }
        let checksum = fnv1a64(&bytes);
        bytes.extend_from_slice(&checksum.to_le_bytes());
        bytes
    }

    /// The file's content, `None` if there is none.
    fn read(&self) -> Result<Option<OutboxFile>, OutboxError> {
        let io = |source| OutboxError::Io { path: self.path.clone(), source };
        let invalid = |reason: String| OutboxError::Invalid { path: self.path.clone(), reason };
        let mut file = match std::fs::File::open(&self.path) {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io(e)),
        };
        // Never read (or allocate) more than the largest valid file.
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(
            &mut std::io::Read::take(&mut file, MAX_OUTBOX_FILE_BYTES as u64 + 1),
            &mut bytes,
        )
        .map_err(io)?;
        if bytes.len() > MAX_OUTBOX_FILE_BYTES {
            return Err(invalid(format!("longer than the largest outbox ({MAX_OUTBOX_FILE_BYTES} bytes)")));
        }
        decode(&bytes).map(Some).map_err(invalid)
    }
}

struct OutboxFile {
    robot_id: String,
    epoch: u64,
    entries: Vec<proto::LandmarkEntry>,
}

/// FNV-1a, 64 bits: detects a damaged file (not an adversary; the file is the agent's own).
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |hash, &b| (hash ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3))
}

/// Reads a fixed-size field at the front of `rest`.
fn take<'a>(rest: &mut &'a [u8], len: usize, what: &str) -> Result<&'a [u8], String> {
    if rest.len() < len {
        return Err(format!("truncated in the {what}"));
    }
    let (field, tail) = rest.split_at(len);
    *rest = tail;
    Ok(field)
}

fn decode(bytes: &[u8]) -> Result<OutboxFile, String> {
    let mut rest = bytes;
    if take(&mut rest, FORMAT.len(), "format")? != FORMAT {
        return Err("not an outbox file (wrong format bytes)".into());
    }
    let id_len = usize::from(take(&mut rest, 1, "robot id")?[0]);
    if id_len == 0 || id_len > proto::MAX_ROBOT_ID_LEN {
        return Err(format!("robot id length {id_len}"));
    }
    let robot_id = std::str::from_utf8(take(&mut rest, id_len, "robot id")?)
        .map_err(|_| "the robot id is not UTF-8".to_owned())?
        .to_owned();
    let u64_at = |field: &[u8]| u64::from_le_bytes(field.try_into().expect("8 bytes"));
    let epoch = u64_at(take(&mut rest, 8, "epoch")?);
    let count = u32::from_le_bytes(take(&mut rest, 4, "entry count")?.try_into().expect("4 bytes")) as usize;
    if count > MAX_OUTBOX_ENTRIES {
        return Err(format!("{count} entries, more than {MAX_OUTBOX_ENTRIES}"));
    }
    if rest.len() != count * RECORD_BYTES + 8 {
        return Err(format!(
            "{} bytes after the header for {count} entries (want {})",
            rest.len(),
            count * RECORD_BYTES + 8
        ));
    }
    let body_len = bytes.len() - 8;
    if fnv1a64(&bytes[..body_len]) != u64_at(&bytes[body_len..]) {
        return Err("checksum mismatch".into());
    }
    let mut entries = Vec::with_capacity(count);
    let mut seen = std::collections::BTreeSet::new();
    for index in 0..count {
        let record = take(&mut rest, RECORD_BYTES, "entries")?;
        let landmark = u32::from_le_bytes(record[..4].try_into().expect("4 bytes"));
        let scope = match record[4] {
            0 => proto::IdScope::Global,
            1 => proto::IdScope::Local,
            other => return Err(format!("entry {index}: scope byte {other}")),
        };
        let mut values = [0.0; 6];
        for (k, v) in values.iter_mut().enumerate() {
            *v = f64::from_bits(u64_at(&record[5 + 8 * k..13 + 8 * k]));
        }
        if !values.iter().all(|v| v.is_finite()) {
            return Err(format!("entry {index} (landmark {landmark}): a non-finite value"));
        }
        if !seen.insert((scope, landmark)) {
            return Err(format!("entry {index}: landmark {landmark} ({scope:?}) twice"));
        }
        entries.push(proto::LandmarkEntry {
            landmark,
            scope,
            information: [values[0], values[1], values[2], values[3]],
            information_vector: [values[4], values[5]],
        });
    }
    Ok(OutboxFile { robot_id, epoch, entries })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(landmark: u32, value: f64) -> proto::LandmarkEntry {
        proto::LandmarkEntry {
            landmark,
            scope: proto::IdScope::Global,
            information: [value, 0.1, 0.1, value],
            information_vector: [value * 2.0, -value],
        }
    }

    fn message(seq: u64, entries: Vec<proto::LandmarkEntry>) -> proto::Envelope {
        proto::Envelope::new(
            "r1".into(),
            7,
            seq,
            seq as f64,
            proto::Body::LandmarkInfo(proto::LandmarkInfo {
                pose: proto::PoseEstimate { pose: [0.0; 3], cov: [1.0, 0.0, 0.0, 1.0, 0.0, 1.0] },
                landmarks_total: entries.len() as u32,
                entries,
            }),
        )
    }

    #[test]
    fn latest_state_per_landmark_survives_a_reopen_and_acks_trim_it() {
        let dir = tempfile::tempdir().unwrap();
        let (mut outbox, opened) = Outbox::open(dir.path(), "r1", 7).unwrap();
        assert_eq!(opened, Opened::default());
        assert_eq!(outbox.record(&message(0, vec![entry(1, 1.0), entry(2, 1.0)])), 2);
        assert_eq!(outbox.record(&message(1, vec![entry(2, 2.0), entry(3, 1.0)])), 2);
        // A retraction (zero information) is state like any other: the tombstone replaces 3.
        let tombstone =
            proto::LandmarkEntry { information: [0.0; 4], information_vector: [0.0; 2], ..entry(3, 0.0) };
        outbox.record(&message(2, vec![tombstone]));
        assert_eq!(outbox.entries(), vec![entry(1, 1.0), entry(2, 2.0), tombstone]);
        assert_eq!(outbox.stats().coalesced, 2);
        // Other robots' and epochs' messages, and grid messages, are not this outbox's.
        let mut foreign = message(3, vec![entry(9, 1.0)]);
        foreign.epoch = 6;
        assert_eq!(outbox.record(&foreign), 0);
        assert!(outbox.save().unwrap());
        assert!(!outbox.save().unwrap(), "nothing changed, nothing written");

        // The server stored up to seq 0: entry 1 (last sent in 0) goes, 2 and 3 stay.
        assert_eq!(outbox.acknowledged(Some(proto::StoredSeq { epoch: 7, seq: 0 })), 1);
        assert_eq!(outbox.acknowledged(Some(proto::StoredSeq { epoch: 6, seq: 99 })), 0, "another epoch");
        assert_eq!(outbox.acknowledged(None), 0);
        assert_eq!(outbox.entries(), vec![entry(2, 2.0), tombstone]);
        outbox.save().unwrap();
        drop(outbox); // a crash

        let (mut outbox, opened) = Outbox::open(dir.path(), "r1", 7).unwrap();
        assert_eq!(opened, Opened { loaded: 2, discarded: None });
        assert_eq!(outbox.entries(), vec![entry(2, 2.0), tombstone], "bit for bit");
        // Loaded entries were not sent by this run: no ack removes them before they are.
        assert_eq!(outbox.acknowledged(Some(proto::StoredSeq { epoch: 7, seq: u64::MAX })), 0);
        outbox.record(&message(2048, vec![entry(2, 2.0), tombstone]));
        assert_eq!(outbox.acknowledged(Some(proto::StoredSeq { epoch: 7, seq: 2048 })), 2);
        assert!(outbox.is_empty());
        assert_eq!(outbox.stats().trimmed, 2);
    }

    #[test]
    fn a_full_outbox_keeps_the_newest_and_counts_what_it_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let max = proto::MAX_LANDMARK_ENTRIES;
        let (mut outbox, _) = Outbox::open_bounded(dir.path(), "r1", 7, max).unwrap();
        for seq in 0..4u64 {
            let entries = (0..8).map(|k| entry(seq as u32 * 8 + k, seq as f64 + 1.0)).collect();
            outbox.record(&message(seq, entries));
        }
        // 32 landmarks through a 16-entry outbox: the 16 newest are kept.
        assert_eq!(outbox.len(), max);
        assert_eq!(outbox.stats().evicted, 16);
        let kept: Vec<u32> = outbox.entries().iter().map(|e| e.landmark).collect();
        assert_eq!(kept, (16..32).collect::<Vec<_>>());
        // A newer state of a kept landmark coalesces: nothing is evicted for it.
        outbox.record(&message(4, vec![entry(16, 9.0)]));
        assert_eq!(outbox.stats().evicted, 16);
        assert_eq!(outbox.entries()[0], entry(16, 9.0));
        // The newest entry is never the one dropped, even when it refreshes the oldest slot.
        outbox.record(&message(5, vec![entry(100, 1.0)]));
        assert!(outbox.entries().contains(&entry(100, 1.0)));
        assert!(!outbox.entries().iter().any(|e| e.landmark == 17), "the oldest recorded went");

        assert!(matches!(Outbox::open_bounded(dir.path(), "r1", 7, max - 1), Err(OutboxError::Bound { .. })));
    }

    #[test]
    fn a_refused_message_is_not_trimmed_by_a_later_ack() {
        let dir = tempfile::tempdir().unwrap();
        let (mut outbox, _) = Outbox::open(dir.path(), "r1", 7).unwrap();
        outbox.record(&message(0, vec![entry(1, 1.0), entry(2, 1.0)]));
        outbox.record(&message(1, vec![entry(2, 2.0)]));
        // The link's queue was full for message 0: its last copy of landmark 1 never left.
        outbox.refused(0);
        outbox.record(&message(2, vec![entry(3, 1.0)]));
        assert_eq!(outbox.sent_seq(proto::IdScope::Global, 1), Some(None));
        assert_eq!(outbox.acknowledged(Some(proto::StoredSeq { epoch: 7, seq: 2 })), 2);
        assert_eq!(outbox.entries(), vec![entry(1, 1.0)]);
    }

    #[test]
    fn a_torn_temporary_file_leaves_the_last_saved_outbox() {
        let dir = tempfile::tempdir().unwrap();
        let (mut outbox, _) = Outbox::open(dir.path(), "r1", 7).unwrap();
        outbox.record(&message(0, vec![entry(1, 1.0), entry(2, 1.0)]));
        outbox.save().unwrap();
        // A crash in the middle of the next save: the temporary file is half written and
        // never renamed.
        outbox.record(&message(1, vec![entry(3, 1.0)]));
        let full = outbox.encode();
        std::fs::write(dir.path().join("agent-outbox.bin.tmp"), &full[..full.len() / 2]).unwrap();
        drop(outbox);
        let (mut outbox, opened) = Outbox::open(dir.path(), "r1", 7).unwrap();
        assert_eq!(opened.loaded, 2);
        assert_eq!(outbox.entries(), vec![entry(1, 1.0), entry(2, 1.0)]);
        // The next save replaces the leftover.
        outbox.record(&message(2, vec![entry(3, 1.0)]));
        outbox.save().unwrap();
        assert!(!dir.path().join("agent-outbox.bin.tmp").exists());
        assert_eq!(Outbox::open(dir.path(), "r1", 7).unwrap().1.loaded, 3);
    }

    #[test]
    fn another_robots_another_epochs_or_a_corrupt_file_is_refused_or_discarded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(OUTBOX_FILE);
        let (mut outbox, _) = Outbox::open(dir.path(), "r1", 7).unwrap();
        outbox.record(&message(0, vec![entry(1, 1.0), entry(2, 1.0)]));
        outbox.save().unwrap();
        let good = std::fs::read(&path).unwrap();
        assert_eq!(good.len(), FORMAT.len() + 1 + 2 + 8 + 4 + 2 * RECORD_BYTES + 8);

        let error = Outbox::open(dir.path(), "r2", 7).unwrap_err();
        assert!(matches!(error, OutboxError::OtherRobot { .. }), "{error}");
        assert!(error.to_string().contains(&path.display().to_string()), "{error}");

        // Another epoch (a restart that moved on): not loaded, and rewritten by the next save.
        let (mut outbox, opened) = Outbox::open(dir.path(), "r1", 8).unwrap();
        assert_eq!(opened, Opened { loaded: 0, discarded: Some(Discarded { epoch: 7, entries: 2 }) });
        assert!(outbox.is_empty());
        outbox.save().unwrap();
        assert_eq!(Outbox::open(dir.path(), "r1", 8).unwrap().1, Opened::default());

        let mut flipped = good.clone();
        flipped[FORMAT.len() + 20] ^= 0x40;
        let truncated = good[..good.len() - 3].to_vec();
        let mut too_many = good.clone();
        too_many[FORMAT.len() + 3 + 8..FORMAT.len() + 3 + 12].copy_from_slice(&u32::MAX.to_le_bytes());
        let huge = vec![0u8; MAX_OUTBOX_FILE_BYTES + 10];
        for (bytes, want) in [
            (&flipped, "checksum"),
            (&truncated, "bytes after the header"),
            (&too_many, "entries, more than"),
            (&huge, "longer than"),
            (&b"{\"robot_id\": \"r1\"}".to_vec(), "format"),
            (&Vec::new(), "truncated"),
        ] {
            std::fs::write(&path, bytes).unwrap();
            let error = Outbox::open(dir.path(), "r1", 7).unwrap_err();
            assert!(matches!(error, OutboxError::Invalid { .. }), "{error}");
            let message = error.to_string();
            assert!(message.contains(&path.display().to_string()) && message.contains(want), "{message}");
        }

        assert!(Outbox::discard(dir.path()).unwrap());
        assert!(!Outbox::discard(dir.path()).unwrap());
        assert_eq!(Outbox::open(dir.path(), "r1", 7).unwrap().1, Opened::default());
    }

    #[test]
    fn the_largest_outbox_fits_its_bound() {
        let dir = tempfile::tempdir().unwrap();
        let (mut outbox, _) = Outbox::open(dir.path(), &"x".repeat(proto::MAX_ROBOT_ID_LEN), 7).unwrap();
        let mut first = message(0, Vec::new());
        first.robot_id = "x".repeat(proto::MAX_ROBOT_ID_LEN);
        for chunk in 0..(MAX_OUTBOX_ENTRIES / 16) as u32 {
            let mut m = first.clone();
            m.seq = u64::from(chunk);
            if let proto::Body::LandmarkInfo(info) = &mut m.body {
                info.entries = (0..16).map(|k| entry(u32::MAX - chunk * 16 - k, 1.0)).collect();
            }
            outbox.record(&m);
        }
        assert_eq!(outbox.len(), MAX_OUTBOX_ENTRIES);
        outbox.save().unwrap();
        assert_eq!(outbox.stats().last_write_bytes, MAX_OUTBOX_FILE_BYTES);
        let (reopened, opened) = Outbox::open(dir.path(), &"x".repeat(proto::MAX_ROBOT_ID_LEN), 7).unwrap();
        assert_eq!(opened.loaded, MAX_OUTBOX_ENTRIES);
        assert_eq!(reopened.entries(), outbox.entries());
    }
}
