//! What the server persists, sans-IO: the records of [`ServerCore`](crate::core::ServerCore)'s
//! accepted state, and the set of entities that changed since they were last persisted.
//!
//! The store ([`crate::store`], the shell side) writes and reads these records; the core
//! produces them ([`ServerCore::pending_durable`](crate::core::ServerCore::pending_durable)) and
//! rebuilds its state from them ([`ServerCore::restore`](crate::core::ServerCore::restore)).
//!
//! # Records are keyed by entity
//! A record holds one entity's *latest* state: a robot (its epoch, newest `(epoch, seq)`, pose
//! and totals), one robot's entry for one landmark (live or a retraction, with its
//! `(epoch, seq)`), one robot's copy of one grid tile (with its `(version, seq)`), or one
//! sighting of another robot, identified as in [`crate::sightings`]. Writing a
//! record overwrites the entity's previous one, so the store holds at most one record per
//! entity however many messages were applied. A robot's new epoch drops all its entries,
//! tiles and sightings: the batch then names the robot in [`DurableBatch::reset_robots`], and
//! the store deletes the robot's stored records before writing the batch's. Sightings are the
//! one kind the core also evicts (the per-observer bound): an evicted sighting is named in
//! [`RobotSnapshot::evicted_sightings`] and deleted, so the store holds what the core holds.
//!
//! # What is not persisted
//! Counters (messages, bytes, rejections, stale messages), trajectories (a restored robot's
//! trajectory starts at its stored pose), map version numbers and the frame alignment in
//! `Estimate` mode: it is re-estimated from the restored entries and sightings on the next
//! snapshots.

use std::collections::{BTreeMap, BTreeSet};

use fleetmap_proto::{IdScope, PoseEstimate, StoredSeq, TileCells};

use crate::grid::TileKey;
use crate::sightings::SightingKey;

/// The state of one robot apart from its entries and tiles.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotRecord {
    /// The robot id.
    pub robot_id: String,
    /// The order the core first saw the robot in (its index): restoring in this order keeps
    /// which robot is the `Estimate` mode's anchor.
    pub order: u32,
    /// The robot's current epoch.
    pub epoch: u64,
    /// `(epoch, seq)` of its newest accepted message of that epoch (`None`: none yet).
    pub newest: Option<(u64, u64)>,
    /// Its pose, from the newest message.
    pub pose: PoseEstimate,
    /// The newest message's robot clock \[s\].
    pub stamp_s: f64,
    /// Landmarks in its map, and the `(epoch, seq)` of the message that said so.
    pub landmarks_total: (u32, Option<(u64, u64)>),
    /// Tiles in its grid, and the `(epoch, seq)` of the message that said so.
    pub tiles_total: (u32, Option<(u64, u64)>),
    /// An admin forgot the robot's current epoch (`POST /api/v1/admin/robots/{id}/forget`):
    /// the rest of that epoch stays ignored after a restart too, until a new epoch.
    pub forgotten: bool,
}

impl RobotRecord {
    /// The newest message whose effect this record (with the robot's entries and tiles of the
    /// same batch) covers: what the server acknowledges once the record is committed.
    pub fn stored_seq(&self) -> Option<StoredSeq> {
        self.newest.map(|(epoch, seq)| StoredSeq { epoch, seq })
    }
}

/// One robot's latest entry for one landmark.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkRecord {
    /// The landmark's id space.
    pub scope: IdScope,
    /// The landmark id.
    pub landmark: u32,
    /// `(epoch, seq)` of the message the entry came from.
    pub stamp: (u64, u64),
    /// `Λ`, row-major (all zero for a retraction).
    pub information: [f64; 4],
    /// `η`.
    pub information_vector: [f64; 2],
}

/// One robot's latest copy of one grid tile.
#[derive(Debug, Clone, PartialEq)]
pub struct TileRecord {
    /// The tile's coordinates.
    pub tile: TileKey,
    /// The tile's version in the robot's epoch.
    pub version: u32,
    /// `seq` of the message the copy came from.
    pub seq: u64,
    /// The cells.
    pub cells: Box<TileCells>,
}

/// One robot's held sighting of another robot (see [`crate::sightings`]).
#[derive(Debug, Clone, PartialEq)]
pub struct SightingRecord {
    /// The robot seen.
    pub observed: String,
    /// The observer's stamp \[s\].
    pub t_s: f64,
    /// `seq` of the message the sighting came from (the larger one wins a conflict).
    pub seq: u64,
    /// Range to the robot seen \[m\].
    pub range_m: f64,
    /// Bearing to it in the observer's body frame \[rad\].
    pub bearing_rad: f64,
    /// The observer's pose estimate at `t_s`, in its map frame.
    pub pose: PoseEstimate,
}

impl SightingRecord {
    /// The sighting's identity within its observer's.
    pub fn key(&self) -> SightingKey {
        (crate::sightings::stamp_key(self.t_s), self.observed.clone())
    }
}

/// Everything stored of one robot.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotSnapshot {
    /// The robot itself.
    pub robot: RobotRecord,
    /// Its landmark entries (of its current epoch).
    pub landmarks: Vec<LandmarkRecord>,
    /// Its grid tiles (of its current epoch).
    pub tiles: Vec<TileRecord>,
    /// Its sightings of other robots (of its current epoch).
    pub sightings: Vec<SightingRecord>,
    /// In a [`DurableBatch`]: its sightings the core evicted since the last commit (the store
    /// deletes them). Empty in a [`StoredState`].
    pub evicted_sightings: Vec<SightingKey>,
}

/// What changed in the accepted state since the last commit: written by the store in one
/// transaction.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DurableBatch {
    /// The fleet's grid resolution, if it was fixed since.
    pub grid_resolution_mm: Option<u16>,
    /// Robots that started a new epoch: the store deletes their stored entries and tiles
    /// before it writes [`Self::robots`].
    pub reset_robots: Vec<String>,
    /// Each changed robot with its changed entries and tiles (their current state).
    pub robots: Vec<RobotSnapshot>,
}

impl DurableBatch {
    /// Whether there is nothing to write.
    pub fn is_empty(&self) -> bool {
        self.grid_resolution_mm.is_none() && self.reset_robots.is_empty() && self.robots.is_empty()
    }

    /// The watermark of every robot in the batch: what may be acknowledged once the batch is
    /// committed.
    pub fn stored_seqs(&self) -> impl Iterator<Item = (&str, StoredSeq)> {
        self.robots.iter().filter_map(|r| Some((r.robot.robot_id.as_str(), r.robot.stored_seq()?)))
    }
}

/// Everything a store holds: what [`ServerCore::restore`](crate::core::ServerCore::restore)
/// rebuilds the core from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StoredState {
    /// The fleet's grid resolution, once fixed.
    pub grid_resolution_mm: Option<u16>,
    /// Every robot with its entries and tiles.
    pub robots: Vec<RobotSnapshot>,
}

/// The entities of one robot that changed since the last commit.
#[derive(Debug, Clone, Default)]
pub(crate) struct PendingRobot {
    /// The robot started a new epoch: its stored entries and tiles are to be deleted.
    pub reset: bool,
    pub landmarks: BTreeSet<(IdScope, u32)>,
    pub tiles: BTreeSet<TileKey>,
    /// Sightings inserted, replaced or evicted.
    pub sightings: BTreeSet<SightingKey>,
}

/// The changed entities of every robot, by robot index, and whether the grid resolution was
/// fixed. Kept by the core until the shell reports the commit of what it took.
#[derive(Debug, Clone, Default)]
pub(crate) struct PendingChanges {
    pub robots: BTreeMap<u32, PendingRobot>,
    pub grid_resolution: bool,
}

impl PendingChanges {
    /// Robot `robot`'s pending changes (inserting an empty entry: the robot record itself
    /// changed).
    pub fn robot(&mut self, robot: u32) -> &mut PendingRobot {
        self.robots.entry(robot).or_default()
    }

    /// Robot `robot` started a new epoch: its earlier changes are moot, its stored state goes.
    pub fn reset(&mut self, robot: u32) {
        *self.robot(robot) = PendingRobot { reset: true, ..PendingRobot::default() };
    }

    pub fn is_empty(&self) -> bool {
        self.robots.is_empty() && !self.grid_resolution
    }
}
