//! The agent's status file, `DIR/agent-status.json` in its state directory: what the server
//! last acknowledged and when, for health checks and for operators (`fleetmap-agent health`,
//! a container's `HEALTHCHECK`, the containerized fleet test).
//!
//! The agent rewrites it (atomically, see [`crate::state`]) whenever an answer to its ack
//! query arrives: after each (re)connection and every 2 s while connected. So "answered
//! recently" means "connected to a server that is ingesting". It is informational: nothing
//! reads it back on start, and losing it loses nothing.
//!
//! ```json
//! {"robot_id":"r1","epoch":1766400000000,"acked_max":{"epoch":1766400000000,"seq":812},
//!  "acked_latest":{"epoch":1766400000000,"seq":812},"answered_unix_ms":1766400123456,
//!  "answers":61,"last_seq_sent":815,"updated_unix_ms":1766400123456}
//! ```
//! `acked_max` is the largest `(epoch, seq)` the server ever said it durably stored during this
//! run of this epoch; `acked_latest` its last answer (`null`: it holds nothing of this robot).
//! A server that keeps its promise never answers below `acked_max` later, even after a
//! `kill -9`; the fleet tests check exactly that.

use std::path::{Path, PathBuf};

use fleetmap_proto::StoredSeq;

use crate::state::write_file_atomically;

/// The status file's name in the state directory.
pub const STATUS_FILE: &str = "agent-status.json";

/// The content of the status file.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct AgentStatus {
    /// The robot.
    pub robot_id: String,
    /// The epoch it publishes as.
    pub epoch: u64,
    /// The largest watermark the server answered during this run (in this epoch).
    pub acked_max: Option<SeqJson>,
    /// The server's last answer.
    pub acked_latest: Option<SeqJson>,
    /// When the last answer arrived \[ms since the Unix epoch\]; `None`: no answer yet.
    pub answered_unix_ms: Option<u64>,
    /// Answers received during this run.
    pub answers: u64,
    /// The seq of the last message handed to the link; `None`: none yet.
    pub last_seq_sent: Option<u64>,
    /// When the file was written \[ms since the Unix epoch\].
    pub updated_unix_ms: u64,
}

/// A `(epoch, seq)` in the status file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
pub struct SeqJson {
    /// Epoch.
    pub epoch: u64,
    /// Seq.
    pub seq: u64,
}

impl From<StoredSeq> for SeqJson {
    fn from(stored: StoredSeq) -> Self {
        Self { epoch: stored.epoch, seq: stored.seq }
    }
}

/// Errors reading or checking a status file.
#[derive(Debug, thiserror::Error)]
pub enum StatusError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not a status file.
    #[error("{path}: not an agent status file: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The server has not answered for too long.
    #[error("{path}: {reason}")]
    Unhealthy {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// The status file of a running agent, updated in memory and written on each answer.
#[derive(Debug)]
pub struct StatusFile {
    path: PathBuf,
    status: AgentStatus,
    /// Whether the last write failed (logged once until one succeeds).
    failing: bool,
}

impl StatusFile {
    /// The status of robot `robot_id` in epoch `epoch`, in state directory `dir`; written at
    /// once (no answer yet), so a health check sees a starting agent as starting.
    pub fn create(dir: &Path, robot_id: &str, epoch: u64, now_unix_ms: u64) -> std::io::Result<Self> {
        let mut file = Self {
            path: dir.join(STATUS_FILE),
            status: AgentStatus {
                robot_id: robot_id.to_owned(),
                epoch,
                acked_max: None,
                acked_latest: None,
                answered_unix_ms: None,
                answers: 0,
                last_seq_sent: None,
                updated_unix_ms: now_unix_ms,
            },
            failing: false,
        };
        file.write()?;
        Ok(file)
    }

    /// The status as last recorded.
    pub fn status(&self) -> &AgentStatus {
        &self.status
    }

    /// A message with seq `seq` went to the link (not written until the next answer).
    pub fn sent(&mut self, seq: u64) {
        self.status.last_seq_sent = Some(seq);
    }

    /// The server answered `stored` at `now_unix_ms`: records it and writes the file. A failed
    /// write is logged once (until one succeeds) and otherwise ignored: the status is
    /// informational, mapping goes on.
    pub fn answered(&mut self, stored: Option<StoredSeq>, now_unix_ms: u64) {
        let status = &mut self.status;
        status.answers += 1;
        status.answered_unix_ms = Some(now_unix_ms);
        status.updated_unix_ms = now_unix_ms;
        // Only this epoch's watermarks say anything about this run's messages.
        status.acked_latest = stored.filter(|s| s.epoch == status.epoch).map(SeqJson::from);
        status.acked_max = status.acked_max.max(status.acked_latest);
        match self.write() {
            Ok(()) => self.failing = false,
            Err(e) if !self.failing => {
                self.failing = true;
                tracing::warn!(path = %self.path.display(), error = %e, "cannot write the agent status file");
            }
            Err(_) => {}
        }
    }

    fn write(&mut self) -> std::io::Result<()> {
        let bytes = serde_json::to_vec(&self.status).expect("the status serializes");
        write_file_atomically(&self.path, &self.path.with_extension("json.tmp"), &bytes)
    }
}

/// Reads the status file in state directory `dir`.
pub fn read_status(dir: &Path) -> Result<AgentStatus, StatusError> {
    let path = dir.join(STATUS_FILE);
    let bytes = std::fs::read(&path).map_err(|source| StatusError::Io { path: path.clone(), source })?;
    serde_json::from_slice(&bytes).map_err(|e| StatusError::Invalid { path, reason: e.to_string() })
}

/// Whether the agent whose state directory is `dir` is healthy at `now_unix_ms`: the server
/// answered it within `max_age_ms`. A starting agent (no answer yet) is given `max_age_ms`
/// from its start.
pub fn check_health(dir: &Path, now_unix_ms: u64, max_age_ms: u64) -> Result<AgentStatus, StatusError> {
    let status = read_status(dir)?;
    let since = status.answered_unix_ms.unwrap_or(status.updated_unix_ms);
    let age_ms = now_unix_ms.saturating_sub(since);
    if age_ms > max_age_ms {
        let what = if status.answered_unix_ms.is_some() { "the server last answered" } else { "started" };
        return Err(StatusError::Unhealthy {
            path: dir.join(STATUS_FILE),
            reason: format!(
                "robot {}: {what} {:.1} s ago (more than {:.1} s)",
                status.robot_id,
                age_ms as f64 / 1000.0,
                max_age_ms as f64 / 1000.0
            ),
        });
    }
    Ok(status)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seq(epoch: u64, seq: u64) -> StoredSeq {
        StoredSeq { epoch, seq }
    }

    #[test]
    fn answers_are_recorded_and_the_maximum_kept() {
        let dir = tempfile::tempdir().unwrap();
        let mut file = StatusFile::create(dir.path(), "r2", 7, 1_000).unwrap();
        assert_eq!(read_status(dir.path()).unwrap().answered_unix_ms, None);
        file.sent(40);
        file.answered(Some(seq(7, 30)), 2_000);
        // A lower answer (a server that lost something) shows as the latest, not the maximum.
        file.answered(Some(seq(7, 12)), 4_000);
        // Another epoch's watermark says nothing about this run.
        file.answered(Some(seq(6, 900)), 5_000);
        let status = read_status(dir.path()).unwrap();
        assert_eq!(status.acked_max, Some(SeqJson { epoch: 7, seq: 30 }));
        assert_eq!(status.acked_latest, None);
        assert_eq!(
            (status.answers, status.answered_unix_ms, status.last_seq_sent),
            (3, Some(5_000), Some(40))
        );
        assert_eq!(&status, file.status());
    }

    #[test]
    fn health_is_a_recent_answer() {
        let dir = tempfile::tempdir().unwrap();
        let mut file = StatusFile::create(dir.path(), "r1", 1, 10_000).unwrap();
        assert!(check_health(dir.path(), 15_000, 30_000).is_ok(), "starting");
        let starting = check_health(dir.path(), 50_000, 30_000).unwrap_err().to_string();
        assert!(starting.contains("robot r1: started 40.0 s ago"), "{starting}");
        file.answered(None, 60_000);
        assert!(check_health(dir.path(), 80_000, 30_000).is_ok());
        let stale = check_health(dir.path(), 95_000, 30_000).unwrap_err().to_string();
        assert!(stale.contains("the server last answered 35.0 s ago"), "{stale}");
    }

    #[test]
    fn missing_and_foreign_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let missing = read_status(dir.path()).unwrap_err().to_string();
        assert!(missing.contains(STATUS_FILE), "{missing}");
        std::fs::write(dir.path().join(STATUS_FILE), b"{\"robot_id\": 3}").unwrap();
        let invalid = read_status(dir.path()).unwrap_err().to_string();
        assert!(invalid.contains("not an agent status file"), "{invalid}");
    }
}
