//! The ack queryable: a robot asks `fleetmap/<fleet>/robots/<id>/ack`
//! ([`robot_ack_key`](proto::keys::robot_ack_key)) how far the server has *durably stored* its
//! messages, and gets an [`Ack`](proto::Ack) with that `(epoch, seq)`.
//!
//! [`AckTable`] holds each robot's watermark. The fusion task advances it only after the
//! store's commit of a batch has returned ([`crate::ingest`]), to the newest `(epoch, seq)` that
//! batch covers, and the server fills it from the store at start; without a store nothing is
//! durable and the table stays empty, so every query is answered with `stored: None`.
//!
//! The queryable is declared on [`acks_wildcard`](proto::keys::acks_wildcard)`(fleet)`; its
//! callback runs on a zenoh thread, reads the table under a short lock and replies at once. A
//! query whose key does not name one valid robot (another shape, a wildcard, an invalid id)
//! gets an error reply and is counted.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};

use fleetmap_proto::{self as proto, StoredSeq};
use zenoh::Wait;

/// Each robot's durably stored watermark, shared between the fusion task (writer) and the
/// queryable (reader).
#[derive(Debug, Default)]
pub struct AckTable {
    stored: RwLock<HashMap<String, StoredSeq>>,
    /// Queries answered with an ack.
    answered: AtomicU64,
    /// Queries refused (key not naming one valid robot).
    refused: AtomicU64,
}

impl AckTable {
    /// Raises robot `robot_id`'s watermark to `stored` (a smaller one changes nothing).
    pub fn advance(&self, robot_id: &str, stored: StoredSeq) {
        let mut table = self.stored.write().unwrap_or_else(std::sync::PoisonError::into_inner);
        match table.get_mut(robot_id) {
            Some(current) => *current = (*current).max(stored),
            None => {
                table.insert(robot_id.to_owned(), stored);
            }
        }
    }

    /// Robot `robot_id`'s watermark, `None` if nothing of it is stored.
    pub fn stored(&self, robot_id: &str) -> Option<StoredSeq> {
        self.stored.read().unwrap_or_else(std::sync::PoisonError::into_inner).get(robot_id).copied()
    }

    /// Queries answered so far.
    pub fn answered(&self) -> u64 {
        self.answered.load(Ordering::Relaxed)
    }

    /// Queries refused so far.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    /// The encoded reply to a query on `key` of `fleet`, or why it is refused.
    pub fn reply(&self, fleet: &str, key: &str) -> Result<Vec<u8>, String> {
        let Some(robot_id) = proto::keys::parse_ack_key(fleet, key) else {
            self.refused.fetch_add(1, Ordering::Relaxed);
            return Err(format!("{key:?} is not the ack key of one robot of fleet {fleet:?}"));
        };
        let ack = proto::Ack::new(robot_id.to_owned(), self.stored(robot_id));
        let bytes = proto::encode_ack(&ack).map_err(|e| e.to_string())?;
        self.answered.fetch_add(1, Ordering::Relaxed);
        Ok(bytes)
    }
}

/// Declares the ack queryable of `fleet` on `session`, answering from `table`.
pub async fn declare_queryable(
    session: &zenoh::Session,
    fleet: &str,
    table: Arc<AckTable>,
) -> Result<zenoh::query::Queryable<()>, String> {
    let key = proto::keys::acks_wildcard(fleet);
    let fleet = fleet.to_owned();
    session
        .declare_queryable(key.clone())
        .callback(move |query: zenoh::query::Query| {
            let result = match table.reply(&fleet, query.key_expr().as_str()) {
                Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
                Err(reason) => {
                    tracing::debug!("refused an ack query: {reason}");
                    query.reply_err(reason).wait()
                }
            };
            if let Err(e) = result {
                tracing::debug!("replying to an ack query: {e}");
            }
        })
        .await
        .map_err(|e| format!("declaring the ack queryable on {key}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_watermark_only_rises_and_replies_name_the_robot() {
        let table = AckTable::default();
        assert_eq!(table.stored("r1"), None);
        table.advance("r1", StoredSeq { epoch: 2, seq: 10 });
        table.advance("r1", StoredSeq { epoch: 2, seq: 4 });
        table.advance("r1", StoredSeq { epoch: 1, seq: 99 });
        assert_eq!(table.stored("r1"), Some(StoredSeq { epoch: 2, seq: 10 }));
        table.advance("r1", StoredSeq { epoch: 3, seq: 0 });
        assert_eq!(table.stored("r1"), Some(StoredSeq { epoch: 3, seq: 0 }));

        let bytes = table.reply("lab", "fleetmap/lab/robots/r1/ack").unwrap();
        let ack = proto::decode_ack(&bytes).unwrap();
        assert_eq!(ack, proto::Ack::new("r1".into(), Some(StoredSeq { epoch: 3, seq: 0 })));
        let unknown = proto::decode_ack(&table.reply("lab", "fleetmap/lab/robots/r2/ack").unwrap()).unwrap();
        assert_eq!(unknown.stored, None);
        assert_eq!(table.answered(), 2);

        for bad in
            ["fleetmap/lab/robots/*/ack", "fleetmap/lab/robots/r.1/ack", "fleetmap/other/robots/r1/ack"]
        {
            assert!(table.reply("lab", bad).is_err(), "{bad}");
        }
        assert_eq!(table.refused(), 3);
    }
}
