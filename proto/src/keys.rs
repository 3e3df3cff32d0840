//! The Zenoh key-expression layout. Everything fleetmap publishes lives under one prefix:
//!
//! ```text
//! fleetmap/<fleet>/robots/<robot_id>/<kind>
//!
//! fleetmap/<fleet>/robots/<robot_id>/landmarks   Envelope with Body::LandmarkInfo
//! fleetmap/<fleet>/robots/<robot_id>/grid        Envelope with Body::GridTiles
//! fleetmap/<fleet>/robots/<robot_id>/sightings   Envelope with Body::RobotSightings
//! fleetmap/<fleet>/robots/<robot_id>/ack         the server's queryable: an Ack reply
//! ```
//!
//! - `<fleet>` separates independent fleets sharing one Zenoh network; [`DEFAULT_FLEET`]
//!   unless configured.
//! - `<robot_id>` is the sender's [`Envelope::robot_id`](crate::Envelope::robot_id); a server
//!   drops a message whose envelope names another robot than its key.
//! - `<kind>` is a [`TopicKind`], one chunk per kind of message.
//!
//! Fleet names and robot ids are restricted to 1..=[`MAX_ROBOT_ID_LEN`] bytes of
//! `[A-Za-z0-9_-]` ([`valid_fleet`], [`valid_robot_id`]), so they are single key chunks
//! without wildcard or reserved characters (`/ * $ ? #`) and are also safe in URLs and file
//! names.
//!
//! A server subscribes to [`robots_wildcard`], `fleetmap/<fleet>/robots/*/*`: one robot-id
//! chunk and one kind chunk. `*` (exactly one chunk), not `**`, so every key it receives has
//! the shape [`parse_robot_key`] parses; kinds added later are still matched.
//!
//! The server also declares a *queryable* on [`acks_wildcard`], `fleetmap/<fleet>/robots/*/ack`:
//! a robot queries [`robot_ack_key`] and gets an [`Ack`](crate::Ack) with what the server has
//! durably stored of its messages. `ack` is not a [`TopicKind`]: nothing is published there
//! (a put on it is rejected like any unknown kind), and [`parse_ack_key`] parses its keys.

use std::fmt;

use crate::types::{Body, MAX_ROBOT_ID_LEN};

/// First chunk of every fleetmap key expression.
pub const KEY_PREFIX: &str = "fleetmap";

/// Fleet name used when none is configured.
pub const DEFAULT_FLEET: &str = "default";

/// The kinds of per-robot topics (the last key chunk). Variants are only ever appended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum TopicKind {
    /// Landmark info messages: [`Body::LandmarkInfo`].
    Landmarks,
    /// Occupancy-grid tiles: [`Body::GridTiles`].
    Grid,
    /// Robot-robot sightings: [`Body::RobotSightings`]. A kind of its own (not the landmark
    /// key): the server keeps one rule, one key per body kind, and a publisher can give these
    /// small, short-lived events their own priority.
    Sightings,
}

impl TopicKind {
    /// Every kind.
    pub const ALL: &[TopicKind] = &[TopicKind::Landmarks, TopicKind::Grid, TopicKind::Sightings];

    /// The key chunk of this kind.
    pub const fn as_str(self) -> &'static str {
        match self {
            TopicKind::Landmarks => "landmarks",
            TopicKind::Grid => "grid",
            TopicKind::Sightings => "sightings",
        }
    }

    /// The kind of topic a message with `body` is published on.
    pub const fn of_body(body: &Body) -> Self {
        match body {
            Body::LandmarkInfo(_) => TopicKind::Landmarks,
            Body::GridTiles(_) => TopicKind::Grid,
            Body::RobotSightings(_) => TopicKind::Sightings,
        }
    }

    /// The kind whose key chunk is `chunk`.
    pub fn from_chunk(chunk: &str) -> Option<Self> {
        Self::ALL.iter().copied().find(|kind| kind.as_str() == chunk)
    }
}

impl fmt::Display for TopicKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// `fleetmap/<fleet>/robots/<robot_id>/<kind>`.
///
/// `fleet` and `robot_id` should pass [`valid_fleet`] / [`valid_robot_id`]; other strings are
/// inserted verbatim and may not form a valid (or the intended) key expression.
pub fn robot_topic(fleet: &str, robot_id: &str, kind: TopicKind) -> String {
    format!("{KEY_PREFIX}/{fleet}/robots/{robot_id}/{kind}")
}

/// `fleetmap/<fleet>/robots/*/*`: every robot's topics of every kind in `fleet`.
pub fn robots_wildcard(fleet: &str) -> String {
    format!("{KEY_PREFIX}/{fleet}/robots/*/*")
}

/// Splits a key of `fleet` into its robot id and kind. `None` if the key belongs to another
/// fleet, has another shape, an invalid robot id or an unknown kind.
pub fn parse_robot_key<'k>(fleet: &str, key: &'k str) -> Option<(&'k str, TopicKind)> {
    let rest =
        key.strip_prefix(KEY_PREFIX)?.strip_prefix('/')?.strip_prefix(fleet)?.strip_prefix("/robots/")?;
    let (robot_id, kind) = rest.split_once('/')?;
    if !valid_robot_id(robot_id) {
        return None;
    }
    Some((robot_id, TopicKind::from_chunk(kind)?))
}

/// Last chunk of the ack queryable's keys.
pub const ACK_CHUNK: &str = "ack";

/// `fleetmap/<fleet>/robots/<robot_id>/ack`: the key robot `robot_id` queries for its
/// [`Ack`](crate::Ack). `fleet` and `robot_id` as in [`robot_topic`].
pub fn robot_ack_key(fleet: &str, robot_id: &str) -> String {
    format!("{KEY_PREFIX}/{fleet}/robots/{robot_id}/{ACK_CHUNK}")
}

/// `fleetmap/<fleet>/robots/*/ack`: the server's ack queryable, for every robot of `fleet`.
pub fn acks_wildcard(fleet: &str) -> String {
    format!("{KEY_PREFIX}/{fleet}/robots/*/{ACK_CHUNK}")
}

/// The robot id of an ack key of `fleet`; `None` if the key belongs to another fleet, has
/// another shape or an invalid robot id.
pub fn parse_ack_key<'k>(fleet: &str, key: &'k str) -> Option<&'k str> {
    let rest =
        key.strip_prefix(KEY_PREFIX)?.strip_prefix('/')?.strip_prefix(fleet)?.strip_prefix("/robots/")?;
    let robot_id = rest.strip_suffix(ACK_CHUNK)?.strip_suffix('/')?;
    valid_robot_id(robot_id).then_some(robot_id)
}

/// Whether `id` is 1..=[`MAX_ROBOT_ID_LEN`] bytes of `[A-Za-z0-9_-]`.
pub fn valid_robot_id(id: &str) -> bool {
    (1..=MAX_ROBOT_ID_LEN).contains(&id.len())
        && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// Whether `fleet` is a valid fleet name: the same rule as [`valid_robot_id`].
pub fn valid_fleet(fleet: &str) -> bool {
    valid_robot_id(fleet)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topic_layout() {
        assert_eq!(
            robot_topic(DEFAULT_FLEET, "r-1", TopicKind::Landmarks),
            "fleetmap/default/robots/r-1/landmarks"
        );
        assert_eq!(robot_topic("lab", "r-1", TopicKind::Grid), "fleetmap/lab/robots/r-1/grid");
        assert_eq!(robot_topic("lab", "r-1", TopicKind::Sightings), "fleetmap/lab/robots/r-1/sightings");
        assert_eq!(robots_wildcard("lab"), "fleetmap/lab/robots/*/*");
    }

    #[test]
    fn parse_round_trips_every_kind() {
        for &kind in TopicKind::ALL {
            let key = robot_topic("lab", "Robot_07", kind);
            assert_eq!(parse_robot_key("lab", &key), Some(("Robot_07", kind)));
            assert_eq!(TopicKind::from_chunk(kind.as_str()), Some(kind));
        }
    }

    #[test]
    fn parse_rejects_foreign_and_malformed_keys() {
        for key in [
            "",
            "fleetmap",
            "fleetmap/lab",
            "fleetmap/lab/robots",
            "fleetmap/lab/robots/r1",
            "fleetmap/lab/robots/r1/",
            "fleetmap/lab/robots//landmarks",
            "fleetmap/lab/robots/r1/unknown",
            "fleetmap/lab/robots/r1/grids",
            "fleetmap/lab/robots/r1/grid/extra",
            "fleetmap/lab/robots/r1/landmarks/extra",
            "fleetmap/lab/robots/r*/landmarks",
            "fleetmap/lab/robots/r.1/landmarks",
            "fleetmap/lab2/robots/r1/landmarks",
            "fleetmap/la/robots/r1/landmarks",
            "fleetmap/other/robots/r1/landmarks",
            "fleetmaps/lab/robots/r1/landmarks",
            "fleetmap/lab/robot/r1/landmarks",
            "/fleetmap/lab/robots/r1/landmarks",
        ] {
            assert_eq!(parse_robot_key("lab", key), None, "{key:?}");
        }
        let long = format!("fleetmap/lab/robots/{}/landmarks", "a".repeat(65));
        assert_eq!(parse_robot_key("lab", &long), None);
    }

    #[test]
    fn ack_keys() {
        let key = robot_ack_key("lab", "r-1");
        assert_eq!(key, "fleetmap/lab/robots/r-1/ack");
        assert_eq!(acks_wildcard("lab"), "fleetmap/lab/robots/*/ack");
        assert_eq!(parse_ack_key("lab", &key), Some("r-1"));
        // Not a topic: a put on it is no robot message.
        assert_eq!(parse_robot_key("lab", &key), None);
        for bad in [
            "fleetmap/lab/robots/ack",
            "fleetmap/lab/robots//ack",
            "fleetmap/lab/robots/r*/ack",
            "fleetmap/lab/robots/a/b/ack",
            "fleetmap/lab/robots/r1/acks",
            "fleetmap/lab/robots/r1/landmarks",
            "fleetmap/other/robots/r1/ack",
            "fleetmap/lab/robots/r1ack",
        ] {
            assert_eq!(parse_ack_key("lab", bad), None, "{bad:?}");
        }
    }

    #[test]
    fn robot_id_rule() {
        for ok in ["a", "R2-D2", "robot_01", "0", "-", "_", &"x".repeat(MAX_ROBOT_ID_LEN)] {
            assert!(valid_robot_id(ok), "{ok:?}");
        }
        for bad in [
            "",
            &"x".repeat(MAX_ROBOT_ID_LEN + 1),
            "a/b",
            "a*",
            "**",
            "$x",
            "a?b",
            "a#b",
            "a b",
            "a.b",
            "é",
            "a\0",
            "a\n",
        ] {
            assert!(!valid_robot_id(bad), "{bad:?}");
        }
        assert!(valid_fleet(DEFAULT_FLEET));
        assert!(!valid_fleet("a/b"));
    }
}
