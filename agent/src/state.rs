//! The agent's persisted identity: `(robot id, epoch, sequence)` in a small JSON file, so a
//! restarted agent never goes back in `(epoch, seq)` (`fleetmap-agent run --state-dir DIR`).
//!
//! # What a restart continues
//! The file is `DIR/agent-state.json`: `{"robot_id": "r1", "epoch": 7, "next_seq": 2048}`.
//! `next_seq` is a *reservation*: the agent may use every seq below it, and writes a new one
//! [`SEQ_BLOCK`] further on before it uses the first seq at or past it. A crash therefore
//! never reuses a seq (the restarted agent starts at the reservation, skipping at most one
//! block), and the file is written once per [`SEQ_BLOCK`] messages, not per message.
//!
//! The epoch is continued only when the agent's new map can share the server's entries of
//! the old run: landmarks with fleet-wide (`Global`) ids in the world frame. An agent whose
//! ids are its own (`Local`) or that maps a grid (per-tile versions restart) takes the next
//! epoch instead — `max(stored + 1, fresh)` with `fresh` from the wall clock — so it is still
//! strictly newer than the old run even if the clock went backwards; the server then drops
//! the old run's entries, as for any new epoch. Either way seqs continue from the reservation.
//!
//! A state file of another robot is refused (one state directory per robot).
//!
//! # Atomic writes
//! The new content goes to `agent-state.json.tmp`, is fsync'd, and is renamed over the file
//! (then the directory is fsync'd), so a crash leaves the old or the new file, never a torn one.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Seqs reserved per write of the state file.
pub const SEQ_BLOCK: u64 = 1024;

/// The state file's name in its directory.
pub const STATE_FILE: &str = "agent-state.json";

/// Why the state file could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StateError {
    /// Reading, writing or renaming failed.
    #[error("agent state {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not a state file.
    #[error("agent state {path} is not a valid state file: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The file belongs to another robot.
    #[error(
        "agent state {path} belongs to robot {stored:?}, not {requested:?}: use one state directory per robot"
    )]
    OtherRobot {
        /// The file.
        path: PathBuf,
        /// Its robot.
        stored: String,
        /// The robot this agent runs.
        requested: String,
    },
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct StateContent {
    robot_id: String,
    epoch: u64,
    next_seq: u64,
}

/// How this run starts, decided from the state file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Start {
    /// The epoch to publish as.
    pub epoch: u64,
    /// The first seq to use.
    pub first_seq: u64,
    /// Whether this continues the stored epoch.
    pub continued: bool,
}

/// An open state file, keeping the seq reservation ahead of the agent's messages.
#[derive(Debug)]
pub struct AgentState {
    path: PathBuf,
    content: StateContent,
}

impl AgentState {
    /// Opens (or creates) the state of robot `robot_id` in `dir`. `continue_epoch`: whether
    /// this agent may continue a stored epoch (see the [module docs](self)); `fresh_epoch`: the
    /// epoch of a first run. Writes the first reservation before returning.
    pub fn open(
        dir: &Path,
        robot_id: &str,
        continue_epoch: bool,
        fresh_epoch: u64,
    ) -> Result<(Self, Start), StateError> {
        let path = dir.join(STATE_FILE);
        let io = |source| StateError::Io { path: path.clone(), source };
        std::fs::create_dir_all(dir).map_err(io)?;
        let stored = match std::fs::read(&path) {
            Ok(bytes) => Some(
                serde_json::from_slice::<StateContent>(&bytes)
                    .map_err(|e| StateError::Invalid { path: path.clone(), reason: e.to_string() })?,
            ),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io(e)),
        };
        let start = match &stored {
            Some(s) if s.robot_id != robot_id => {
                return Err(StateError::OtherRobot {
                    path,
                    stored: s.robot_id.clone(),
                    requested: robot_id.to_owned(),
                });
            }
            Some(s) if continue_epoch => Start { epoch: s.epoch, first_seq: s.next_seq, continued: true },
            Some(s) => Start {
                epoch: s.epoch.saturating_add(1).max(fresh_epoch),
                first_seq: s.next_seq,
                continued: false,
            },
            None => Start { epoch: fresh_epoch, first_seq: 0, continued: false },
        };
        let mut state = Self {
            path,
            content: StateContent {
                robot_id: robot_id.to_owned(),
                epoch: start.epoch,
                next_seq: start.first_seq,
            },
        };
        state.reserve(start.first_seq)?;
        Ok((state, start))
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The first seq not covered by the written reservation.
    pub fn reserved_until(&self) -> u64 {
        self.content.next_seq
    }

    /// Makes sure seq `seq` is covered by a written reservation before it is used: when it is
    /// not, writes one [`SEQ_BLOCK`] past it (atomically). Cheap otherwise.
    pub fn reserve(&mut self, seq: u64) -> Result<(), StateError> {
        if seq < self.content.next_seq {
            return Ok(());
        }
        let content = StateContent { next_seq: seq.saturating_add(SEQ_BLOCK), ..self.content.clone() };
        write_atomically(&self.path, &content)?;
        self.content = content;
        Ok(())
    }
}

fn write_atomically(path: &Path, content: &StateContent) -> Result<(), StateError> {
    let bytes = serde_json::to_vec(content).expect("the state serializes");
    write_file_atomically(path, &path.with_extension("json.tmp"), &bytes)
        .map_err(|source| StateError::Io { path: path.to_owned(), source })
}

/// Replaces `path` with `bytes` so that a crash leaves the old or the new content, never a
/// torn file: write `temporary`, fsync it, rename it over `path`, fsync the directory. Shared
/// with the outbox (`outbox.rs`).
pub(crate) fn write_file_atomically(path: &Path, temporary: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut file = std::fs::File::create(temporary)?;
    file.write_all(bytes)?;
    file.sync_all()?;
    drop(file);
    std::fs::rename(temporary, path)?;
    if let Some(dir) = path.parent() {
        // The rename is durable once the directory is.
        std::fs::File::open(dir).and_then(|d| d.sync_all())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restart_continues_after_the_reservation_and_never_reuses_a_seq() {
        let dir = tempfile::tempdir().unwrap();
        let (mut state, start) = AgentState::open(dir.path(), "r1", true, 500).unwrap();
        assert_eq!(start, Start { epoch: 500, first_seq: 0, continued: false });
        assert_eq!(state.reserved_until(), SEQ_BLOCK);
        // Used up to seq 1500: the reservation moved once, past it.
        for seq in 0..=1500 {
            state.reserve(seq).unwrap();
        }
        assert_eq!(state.reserved_until(), 1024 + SEQ_BLOCK);
        drop(state); // a crash: nothing else is written

        let (state, start) = AgentState::open(dir.path(), "r1", true, 9).unwrap();
        assert_eq!(start, Start { epoch: 500, first_seq: 1024 + SEQ_BLOCK, continued: true });
        assert!(start.first_seq > 1500);
        assert_eq!(state.reserved_until(), start.first_seq + SEQ_BLOCK);

        // An agent that may not continue takes a newer epoch, even with a clock gone back.
        let (_, start) = AgentState::open(dir.path(), "r1", false, 9).unwrap();
        assert_eq!(start.epoch, 501);
        assert!(!start.continued);
        let (_, start) = AgentState::open(dir.path(), "r1", false, 10_000).unwrap();
        assert_eq!(start.epoch, 10_000);
        assert!(!dir.path().join("agent-state.json.tmp").exists());
    }

    #[test]
    fn another_robots_or_a_broken_file_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        AgentState::open(dir.path(), "r1", true, 1).unwrap();
        let error = AgentState::open(dir.path(), "r2", true, 1).unwrap_err();
        assert!(matches!(error, StateError::OtherRobot { .. }), "{error}");
        assert!(error.to_string().contains(STATE_FILE), "{error}");
        std::fs::write(dir.path().join(STATE_FILE), b"{\"robot_id\": 5}").unwrap();
        let error = AgentState::open(dir.path(), "r1", true, 1).unwrap_err();
        assert!(matches!(error, StateError::Invalid { .. }), "{error}");
        assert!(error.to_string().contains(STATE_FILE), "{error}");
    }
}
