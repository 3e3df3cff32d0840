//! The server's durable store: a [redb](https://www.redb.org) file holding the records of
//! [`crate::durable`], so a restarted server rebuilds the same map. This is the shell side
//! (file I/O); the core only produces and consumes records.
//!
//! # Layout
//! One redb database per server, five tables:
//!
//! | table | key | value |
//! |---|---|---|
//! | `meta` | `"format"`, `"fleet"`, `"grid_resolution_mm"` | [`FORMAT`], the fleet name, `u16` LE |
//! | `robots` | robot id | [`RobotRecord`], [`ROBOT_VALUE_BYTES`] |
//! | `landmarks` | (robot id, scope 0 = global / 1 = local, landmark id) | [`LandmarkRecord`], [`LANDMARK_VALUE_BYTES`] |
//! | `tiles` | (robot id, tile x, tile y) | [`TileRecord`], [`TILE_VALUE_BYTES`] |
//! | `sightings` | (observer id, stamp key, observed id) | [`SightingRecord`], [`SIGHTING_VALUE_BYTES`] |
//!
//! Values are fixed-size little-endian layouts (floats as their IEEE-754 bits, so a restored
//! value is bit-identical); a value of another length, or with an invalid flag byte, is
//! reported as corrupt with its table and key. `Option`s are a flag byte (0 = none, 1 = some)
//! followed by the value (zeros when none).
//!
//! # Writes
//! [`Store::commit`] writes one [`DurableBatch`] in one write transaction with redb's default
//! durability (the commit returns after the data is fsync'd): first it deletes the entries,
//! tiles and sightings of the batch's reset robots (their new epoch), then it overwrites the
//! records of the batch's entities and deletes its evicted sightings. Records are keyed by
//! entity, so the number of records is bounded by the number of live entities, not of messages.
//! redb reuses freed pages; the file is also compacted when it is opened and whenever it has
//! grown to twice its size after the last compaction (at least [`COMPACT_MIN_BYTES`]), so it
//! stays within a small factor of the live data.
//!
//! # Errors
//! Every error names the store's path: a file that is not a redb database, a redb database
//! that is not a fleetmap store (no `format`, or another one), a store of another fleet, or a
//! corrupt record.

use std::path::{Path, PathBuf};

use fleetmap_proto::{IdScope, PoseEstimate, TileCells};
use redb::{CompactionMode, Database, ReadableDatabase, ReadableTable, TableDefinition, TableHandle};

use crate::durable::{
    DurableBatch, LandmarkRecord, RobotRecord, RobotSnapshot, SightingRecord, StoredState, TileRecord,
};

/// Value of the `format` meta key: what kind of file this is, and the layout version.
pub const FORMAT: &[u8] = b"fleetmap-server-store/3";

/// The layout before the `sightings` table, which this build still opens (the table is
/// created, empty: such a store held no sightings). Opening marks the store [`FORMAT`], so a
/// build that would not keep the table up to date refuses it from then on.
pub const FORMAT_V2: &[u8] = b"fleetmap-server-store/2";

/// The first layout, which this build still opens: [`FORMAT_V2`] with robot records without
/// the `forgotten` byte ([`ROBOT_VALUE_BYTES_V1`]), read as not forgotten.
pub const FORMAT_V1: &[u8] = b"fleetmap-server-store/1";

/// Encoded size of a [`RobotRecord`] value \[bytes\].
pub const ROBOT_VALUE_BYTES: usize = ROBOT_VALUE_BYTES_V1 + 1;

/// Encoded size of a robot record of [`FORMAT_V1`] \[bytes\].
pub const ROBOT_VALUE_BYTES_V1: usize = 4 + 8 + STAMP_OPTION + 9 * 8 + 8 + 2 * (4 + STAMP_OPTION);

/// Encoded size of a [`LandmarkRecord`] value \[bytes\].
pub const LANDMARK_VALUE_BYTES: usize = 2 * 8 + 6 * 8;

/// Encoded size of a [`TileRecord`] value \[bytes\].
pub const TILE_VALUE_BYTES: usize = 4 + 8 + fleetmap_proto::GRID_TILE_CELL_COUNT;

/// Encoded size of a [`SightingRecord`] value: `seq`, `t_s`, range, bearing, pose and
/// covariance \[bytes\].
pub const SIGHTING_VALUE_BYTES: usize = 8 + 3 * 8 + 9 * 8;

/// The file is compacted when it grows past twice its size after the last compaction, but
/// never below this size \[bytes\].
pub const COMPACT_MIN_BYTES: u64 = 4 << 20;

/// Memory redb may use to cache pages \[bytes\]. redb's default is 1 GiB: a server that runs
/// for weeks next to a growing grid store would hold up to that in copies of its pages. 8 MiB
/// holds every page of a landmark fleet's store (about a megabyte for 100 robots) and the
/// B-tree's inner pages of a large grid store, whose leaves a commit then reads from the file.
pub const CACHE_BYTES: usize = 8 << 20;

/// A flag byte and an `(epoch, seq)`.
const STAMP_OPTION: usize = 1 + 2 * 8;

const META: TableDefinition<&str, &[u8]> = TableDefinition::new("meta");
const ROBOTS: TableDefinition<&str, &[u8]> = TableDefinition::new("robots");
const LANDMARKS: TableDefinition<(&str, u8, u32), &[u8]> = TableDefinition::new("landmarks");
const TILES: TableDefinition<(&str, i32, i32), &[u8]> = TableDefinition::new("tiles");
const SIGHTINGS: TableDefinition<(&str, i64, &str), &[u8]> = TableDefinition::new("sightings");

const META_FORMAT: &str = "format";
const META_FLEET: &str = "fleet";
const META_GRID_RESOLUTION: &str = "grid_resolution_mm";

/// Why the store failed. Every variant names the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StoreError {
    /// redb could not open or create the file (it is not a redb database, it is damaged, or
    /// another process has it open).
    #[error("store {path}: cannot open it as a redb database: {message}")]
    Open {
        /// The file.
        path: PathBuf,
        /// redb's error.
        message: String,
    },
    /// The file is a redb database, but not a fleetmap server store.
    #[error("store {path} is not a fleetmap server store: {reason}")]
    Foreign {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The store belongs to another fleet.
    #[error("store {path} holds fleet {stored:?}, but this server serves fleet {configured:?}")]
    OtherFleet {
        /// The file.
        path: PathBuf,
        /// The store's fleet.
        stored: String,
        /// The configured fleet.
        configured: String,
    },
    /// A stored record does not decode.
    #[error("store {path}: corrupt record in table {table}, key {key}: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// The table.
        table: &'static str,
        /// The record's key.
        key: String,
        /// What is wrong.
        reason: String,
    },
    /// A redb operation failed.
    #[error("store {path}: {operation}: {message}")]
    Redb {
        /// The file.
        path: PathBuf,
        /// What was being done.
        operation: &'static str,
        /// redb's error.
        message: String,
    },
}

/// An open store. See the [module docs](self).
pub struct Store {
    db: Database,
    path: PathBuf,
    /// File size after the last compaction \[bytes\].
    compacted_bytes: u64,
    compactions: u64,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("path", &self.path).field("compactions", &self.compactions).finish()
    }
}

impl Store {
    /// Opens the store at `path` for fleet `fleet`, creating it if the file does not exist or
    /// is empty, and compacts it. Refuses a file that is not a redb database, a redb database
    /// that is not a fleetmap store, and a store of another fleet.
    pub fn open(path: &Path, fleet: &str) -> Result<Self, StoreError> {
        let db = Database::builder()
            .set_check_integrity_on_open(true)
            .set_cache_size(CACHE_BYTES)
            .create(path)
            .map_err(|e| StoreError::Open { path: path.to_owned(), message: e.to_string() })?;
        let mut store = Self { db, path: path.to_owned(), compacted_bytes: 0, compactions: 0 };
        store.check_or_initialize(fleet)?;
        store.compact()?;
        Ok(store)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Compactions run since the store was opened (including the one at opening).
    pub fn compactions(&self) -> u64 {
        self.compactions
    }

    /// The file's size \[bytes\] (0 if it cannot be read).
    pub fn file_bytes(&self) -> u64 {
        std::fs::metadata(&self.path).map_or(0, |m| m.len())
    }

    fn redb_error(&self, operation: &'static str) -> impl FnOnce(redb::Error) -> StoreError + '_ {
        move |e| StoreError::Redb { path: self.path.clone(), operation, message: e.to_string() }
    }

    fn corrupt(&self, table: &'static str, key: impl std::fmt::Display, reason: &str) -> StoreError {
        StoreError::Corrupt {
            path: self.path.clone(),
            table,
            key: key.to_string(),
            reason: reason.to_owned(),
        }
    }

    /// A new file gets the format and fleet; an existing one must have them.
    fn check_or_initialize(&self, fleet: &str) -> Result<(), StoreError> {
        let read = self.db.begin_read().map_err(|e| self.redb_error("beginning a read")(e.into()))?;
        let tables: Vec<String> = read
            .list_tables()
            .map_err(|e| self.redb_error("listing tables")(e.into()))?
            .map(|t| t.name().to_owned())
            .collect();
        if tables.is_empty() {
            drop(read);
            let write = self.db.begin_write().map_err(|e| self.redb_error("beginning a write")(e.into()))?;
            {
                let mut meta =
                    write.open_table(META).map_err(|e| self.redb_error("creating tables")(e.into()))?;
                for (key, value) in [(META_FORMAT, FORMAT), (META_FLEET, fleet.as_bytes())] {
                    meta.insert(key, value).map_err(|e| self.redb_error("writing the format")(e.into()))?;
                }
                for result in [
                    write.open_table(ROBOTS).map(drop),
                    write.open_table(LANDMARKS).map(drop),
                    write.open_table(TILES).map(drop),
                    write.open_table(SIGHTINGS).map(drop),
                ] {
                    result.map_err(|e| self.redb_error("creating tables")(e.into()))?;
                }
            }
            write.commit().map_err(|e| self.redb_error("committing the new store")(e.into()))?;
            return Ok(());
        }
        let foreign = |reason: String| StoreError::Foreign { path: self.path.clone(), reason };
        if !tables.iter().any(|t| t == META.name()) {
            return Err(foreign(format!("it has tables {tables:?} but no {:?} table", META.name())));
        }
        let meta = read.open_table(META).map_err(|e| foreign(format!("its meta table: {e}")))?;
        let format = meta.get(META_FORMAT).map_err(|e| self.redb_error("reading the format")(e.into()))?;
        let upgrade_from = match format.as_ref().map(|v| v.value()) {
            Some(value) if value == FORMAT => None,
            Some(value) if value == FORMAT_V2 || value == FORMAT_V1 => {
                Some(String::from_utf8_lossy(value).into_owned())
            }
            Some(value) => {
                return Err(foreign(format!(
                    "its format is {:?}, this build reads {:?}, {:?} and {:?}",
                    String::from_utf8_lossy(value),
                    String::from_utf8_lossy(FORMAT),
                    String::from_utf8_lossy(FORMAT_V2),
                    String::from_utf8_lossy(FORMAT_V1)
                )));
            }
            None => return Err(foreign("it has no format entry".to_owned())),
        };
        drop(format);
        let stored = meta
            .get(META_FLEET)
            .map_err(|e| self.redb_error("reading the fleet")(e.into()))?
            .map(|v| String::from_utf8_lossy(v.value()).into_owned())
            .unwrap_or_default();
        if stored != fleet {
            return Err(StoreError::OtherFleet {
                path: self.path.clone(),
                stored,
                configured: fleet.to_owned(),
            });
        }
        drop(meta);
        drop(read);
        if let Some(from) = upgrade_from {
            let write = self.db.begin_write().map_err(|e| self.redb_error("beginning a write")(e.into()))?;
            {
                let mut meta =
                    write.open_table(META).map_err(|e| self.redb_error("opening meta")(e.into()))?;
                meta.insert(META_FORMAT, FORMAT)
                    .map_err(|e| self.redb_error("writing the format")(e.into()))?;
                write.open_table(SIGHTINGS).map_err(|e| self.redb_error("creating tables")(e.into()))?;
            }
            write.commit().map_err(|e| self.redb_error("committing the format upgrade")(e.into()))?;
            tracing::info!(path = %self.path.display(), "store upgraded from {from:?}");
        }
        Ok(())
    }

    /// Everything the store holds.
    pub fn load(&self) -> Result<StoredState, StoreError> {
        let read = self.db.begin_read().map_err(|e| self.redb_error("beginning a read")(e.into()))?;
        let open = |e: redb::TableError| self.redb_error("opening a table")(e.into());
        let meta = read.open_table(META).map_err(open)?;
        let grid_resolution_mm = match meta
            .get(META_GRID_RESOLUTION)
            .map_err(|e| self.redb_error("reading the grid resolution")(e.into()))?
        {
            Some(value) => Some(u16::from_le_bytes(
                value
                    .value()
                    .try_into()
                    .map_err(|_| self.corrupt(META.name(), META_GRID_RESOLUTION, "expected 2 bytes"))?,
            )),
            None => None,
        };
        let read_error = |e: redb::StorageError| self.redb_error("reading records")(e.into());

        let mut robots = Vec::new();
        let robot_table = read.open_table(ROBOTS).map_err(open)?;
        for entry in robot_table.iter().map_err(read_error)? {
            let (key, value) = entry.map_err(read_error)?;
            let record = decode_robot(key.value(), value.value())
                .map_err(|reason| self.corrupt(ROBOTS.name(), key.value(), reason))?;
            robots.push(RobotSnapshot {
                robot: record,
                landmarks: Vec::new(),
                tiles: Vec::new(),
                sightings: Vec::new(),
                evicted_sightings: Vec::new(),
            });
        }
        let index_of =
            |robots: &[RobotSnapshot], id: &str| robots.iter().position(|r| r.robot.robot_id == id);

        let landmark_table = read.open_table(LANDMARKS).map_err(open)?;
        for entry in landmark_table.iter().map_err(read_error)? {
            let (key, value) = entry.map_err(read_error)?;
            let (robot_id, scope, landmark) = key.value();
            let show = || format!("({robot_id:?}, {scope}, {landmark})");
            let record = decode_landmark(scope, landmark, value.value())
                .map_err(|reason| self.corrupt(LANDMARKS.name(), show(), reason))?;
            let index = index_of(&robots, robot_id)
                .ok_or_else(|| self.corrupt(LANDMARKS.name(), show(), "no such robot in the robots table"))?;
            robots[index].landmarks.push(record);
        }
        let tile_table = read.open_table(TILES).map_err(open)?;
        for entry in tile_table.iter().map_err(read_error)? {
            let (key, value) = entry.map_err(read_error)?;
            let (robot_id, x, y) = key.value();
            let show = || format!("({robot_id:?}, {x}, {y})");
            let record = decode_tile((x, y), value.value())
                .map_err(|reason| self.corrupt(TILES.name(), show(), reason))?;
            let index = index_of(&robots, robot_id)
                .ok_or_else(|| self.corrupt(TILES.name(), show(), "no such robot in the robots table"))?;
            robots[index].tiles.push(record);
        }
        let sighting_table = read.open_table(SIGHTINGS).map_err(open)?;
        for entry in sighting_table.iter().map_err(read_error)? {
            let (key, value) = entry.map_err(read_error)?;
            let (robot_id, stamp, observed) = key.value();
            let show = || format!("({robot_id:?}, {stamp}, {observed:?})");
            let record = decode_sighting(stamp, observed, value.value())
                .map_err(|reason| self.corrupt(SIGHTINGS.name(), show(), reason))?;
            let index = index_of(&robots, robot_id)
                .ok_or_else(|| self.corrupt(SIGHTINGS.name(), show(), "no such robot in the robots table"))?;
            robots[index].sightings.push(record);
        }
        Ok(StoredState { grid_resolution_mm, robots })
    }

    /// Writes `batch` in one durable transaction (see the [module docs](self)); compacts the
    /// file afterwards if it has grown to twice its compacted size.
    pub fn commit(&mut self, batch: &DurableBatch) -> Result<(), StoreError> {
        if batch.is_empty() {
            return Ok(());
        }
        let write = self.db.begin_write().map_err(|e| self.redb_error("beginning a write")(e.into()))?;
        {
            let open = |e: redb::TableError| self.redb_error("opening a table")(e.into());
            let write_error = |e: redb::StorageError| self.redb_error("writing records")(e.into());
            let mut meta = write.open_table(META).map_err(open)?;
            let mut robots = write.open_table(ROBOTS).map_err(open)?;
            let mut landmarks = write.open_table(LANDMARKS).map_err(open)?;
            let mut tiles = write.open_table(TILES).map_err(open)?;
            let mut sightings = write.open_table(SIGHTINGS).map_err(open)?;
            if let Some(mm) = batch.grid_resolution_mm {
                meta.insert(META_GRID_RESOLUTION, mm.to_le_bytes().as_slice()).map_err(write_error)?;
            }
            for robot in &batch.reset_robots {
                let robot = robot.as_str();
                landmarks
                    .retain_in((robot, 0u8, 0u32)..=(robot, u8::MAX, u32::MAX), |_, _| false)
                    .map_err(write_error)?;
                tiles
                    .retain_in((robot, i32::MIN, i32::MIN)..=(robot, i32::MAX, i32::MAX), |_, _| false)
                    .map_err(write_error)?;
                // Every key of `robot`, and none of another robot: ids compare as strings, and
                // the first string after `robot` is `robot` + NUL.
                let after = format!("{robot}\0");
                sightings
                    .retain_in((robot, i64::MIN, "")..(after.as_str(), i64::MIN, ""), |_, _| false)
                    .map_err(write_error)?;
            }
            for snapshot in &batch.robots {
                let id = snapshot.robot.robot_id.as_str();
                robots.insert(id, encode_robot(&snapshot.robot).as_slice()).map_err(write_error)?;
                for l in &snapshot.landmarks {
                    let key = (id, scope_byte(l.scope), l.landmark);
                    landmarks.insert(key, encode_landmark(l).as_slice()).map_err(write_error)?;
                }
                for t in &snapshot.tiles {
                    let key = (id, t.tile.0, t.tile.1);
                    tiles.insert(key, encode_tile(t).as_slice()).map_err(write_error)?;
                }
                for r in &snapshot.sightings {
                    let (stamp, observed) = r.key();
                    sightings
                        .insert((id, stamp, observed.as_str()), encode_sighting(r).as_slice())
                        .map_err(write_error)?;
                }
                for (stamp, observed) in &snapshot.evicted_sightings {
                    sightings.remove((id, *stamp, observed.as_str())).map_err(write_error)?;
                }
            }
        }
        write.commit().map_err(|e| self.redb_error("committing")(e.into()))?;
        if self.file_bytes() > COMPACT_MIN_BYTES.max(2 * self.compacted_bytes) {
            self.compact()?;
        }
        Ok(())
    }

    /// Compacts the file (redb's balanced mode); returns whether anything was moved.
    pub fn compact(&mut self) -> Result<bool, StoreError> {
        let moved =
            self.db.compact(CompactionMode::Balanced).map_err(|e| self.redb_error("compacting")(e.into()))?;
        self.compactions += 1;
        self.compacted_bytes = self.file_bytes();
        tracing::debug!(path = %self.path.display(), bytes = self.compacted_bytes, "store compacted");
        Ok(moved)
    }
}

fn scope_byte(scope: IdScope) -> u8 {
    match scope {
        IdScope::Global => 0,
        IdScope::Local => 1,
    }
}

/// Appends little-endian fields to a fixed-size value.
struct ValueWriter(Vec<u8>);

impl ValueWriter {
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn stamp_option(&mut self, stamp: Option<(u64, u64)>) {
        self.0.push(u8::from(stamp.is_some()));
        let (epoch, seq) = stamp.unwrap_or((0, 0));
        self.u64(epoch);
        self.u64(seq);
    }
}

/// Reads the fields [`ValueWriter`] wrote; the caller has checked the length.
struct ValueReader<'a>(&'a [u8]);

impl ValueReader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let (head, rest) = self.0.split_at(N);
        self.0 = rest;
        head.try_into().expect("split at N")
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_bits(self.u64())
    }
    fn stamp_option(&mut self) -> Result<Option<(u64, u64)>, &'static str> {
        let [flag] = self.take();
        let stamp = (self.u64(), self.u64());
        match flag {
            0 => Ok(None),
            1 => Ok(Some(stamp)),
            _ => Err("invalid option flag"),
        }
    }
}

fn checked_len(value: &[u8], expected: usize) -> Result<ValueReader<'_>, &'static str> {
    if value.len() == expected { Ok(ValueReader(value)) } else { Err("value has the wrong length") }
}

fn encode_robot(r: &RobotRecord) -> Vec<u8> {
    let mut w = ValueWriter(Vec::with_capacity(ROBOT_VALUE_BYTES));
    w.u32(r.order);
    w.u64(r.epoch);
    w.stamp_option(r.newest);
    for &v in r.pose.pose.iter().chain(&r.pose.cov) {
        w.f64(v);
    }
    w.f64(r.stamp_s);
    for (total, stamp) in [r.landmarks_total, r.tiles_total] {
        w.u32(total);
        w.stamp_option(stamp);
    }
    w.0.push(u8::from(r.forgotten));
    w.0
}

fn decode_robot(robot_id: &str, value: &[u8]) -> Result<RobotRecord, &'static str> {
    // A record of a store of format 1 has no `forgotten` byte.
    let v1 = value.len() == ROBOT_VALUE_BYTES_V1;
    let mut r = checked_len(value, if v1 { ROBOT_VALUE_BYTES_V1 } else { ROBOT_VALUE_BYTES })?;
    let order = r.u32();
    let epoch = r.u64();
    let newest = r.stamp_option()?;
    let pose = PoseEstimate { pose: std::array::from_fn(|_| r.f64()), cov: std::array::from_fn(|_| r.f64()) };
    let stamp_s = r.f64();
    let landmarks_total = (r.u32(), r.stamp_option()?);
    let tiles_total = (r.u32(), r.stamp_option()?);
    let forgotten = match if v1 { 0 } else { r.take::<1>()[0] } {
        0 => false,
        1 => true,
        _ => return Err("invalid forgotten flag"),
    };
    Ok(RobotRecord {
        robot_id: robot_id.to_owned(),
        order,
        epoch,
        newest,
        pose,
        stamp_s,
        landmarks_total,
        tiles_total,
        forgotten,
    })
}

fn encode_landmark(l: &LandmarkRecord) -> Vec<u8> {
    let mut w = ValueWriter(Vec::with_capacity(LANDMARK_VALUE_BYTES));
    w.u64(l.stamp.0);
    w.u64(l.stamp.1);
    for &v in l.information.iter().chain(&l.information_vector) {
        w.f64(v);
    }
    w.0
}

fn decode_landmark(scope: u8, landmark: u32, value: &[u8]) -> Result<LandmarkRecord, &'static str> {
    let scope = match scope {
        0 => IdScope::Global,
        1 => IdScope::Local,
        _ => return Err("invalid scope in the key"),
    };
    let mut r = checked_len(value, LANDMARK_VALUE_BYTES)?;
    let stamp = (r.u64(), r.u64());
    let information = std::array::from_fn(|_| r.f64());
    let information_vector = std::array::from_fn(|_| r.f64());
    if !information.iter().chain(&information_vector).all(|v| v.is_finite()) {
        return Err("non-finite information");
    }
    Ok(LandmarkRecord { scope, landmark, stamp, information, information_vector })
}

fn encode_tile(t: &TileRecord) -> Vec<u8> {
    let mut w = ValueWriter(Vec::with_capacity(TILE_VALUE_BYTES));
    w.u32(t.version);
    w.u64(t.seq);
    w.0.extend(t.cells.iter().map(|&q| q as u8));
    w.0
}

fn decode_tile(tile: (i32, i32), value: &[u8]) -> Result<TileRecord, &'static str> {
    let mut r = checked_len(value, TILE_VALUE_BYTES)?;
    let version = r.u32();
    let seq = r.u64();
    let cells: Box<TileCells> = Box::new(std::array::from_fn(|i| r.0[i] as i8));
    Ok(TileRecord { tile, version, seq, cells })
}

fn encode_sighting(r: &SightingRecord) -> Vec<u8> {
    let mut w = ValueWriter(Vec::with_capacity(SIGHTING_VALUE_BYTES));
    w.u64(r.seq);
    for &v in [r.t_s, r.range_m, r.bearing_rad].iter().chain(&r.pose.pose).chain(&r.pose.cov) {
        w.f64(v);
    }
    w.0
}

fn decode_sighting(stamp: i64, observed: &str, value: &[u8]) -> Result<SightingRecord, &'static str> {
    let mut r = checked_len(value, SIGHTING_VALUE_BYTES)?;
    let seq = r.u64();
    let [t_s, range_m, bearing_rad] = std::array::from_fn(|_| r.f64());
    let pose = PoseEstimate { pose: std::array::from_fn(|_| r.f64()), cov: std::array::from_fn(|_| r.f64()) };
    let record = SightingRecord { observed: observed.to_owned(), t_s, seq, range_m, bearing_rad, pose };
    if !fleetmap_proto::keys::valid_robot_id(observed) {
        return Err("invalid observed robot id in the key");
    }
    if ![t_s, range_m, bearing_rad].iter().chain(&pose.pose).chain(&pose.cov).all(|v| v.is_finite()) {
        return Err("non-finite value");
    }
    if record.key().0 != stamp {
        return Err("the stamp does not match the key");
    }
    Ok(record)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn robot(id: &str, order: u32) -> RobotRecord {
        RobotRecord {
            robot_id: id.to_owned(),
            order,
            epoch: 7,
            newest: Some((7, 1_000_000_007)),
            pose: PoseEstimate { pose: [1.5, -0.0, f64::MIN_POSITIVE], cov: [0.1, 0.0, 0.0, 0.2, 0.0, 0.3] },
            stamp_s: 12.25,
            landmarks_total: (3, Some((7, 5))),
            tiles_total: (0, None),
            forgotten: false,
        }
    }

    fn snapshot(
        robot: RobotRecord,
        sightings: Vec<SightingRecord>,
        evicted_sightings: Vec<crate::sightings::SightingKey>,
    ) -> RobotSnapshot {
        RobotSnapshot { robot, landmarks: Vec::new(), tiles: Vec::new(), sightings, evicted_sightings }
    }

    fn sighting(observed: &str, t_s: f64) -> SightingRecord {
        SightingRecord {
            observed: observed.to_owned(),
            t_s,
            seq: 41,
            range_m: 2.5,
            bearing_rad: -0.25,
            pose: PoseEstimate { pose: [1.0, 2.0, 3.0], cov: [1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-5] },
        }
    }

    #[test]
    fn values_round_trip_bit_for_bit() {
        let r = robot("r1", 4);
        let bytes = encode_robot(&r);
        assert_eq!(bytes.len(), ROBOT_VALUE_BYTES);
        let back = decode_robot("r1", &bytes).unwrap();
        assert_eq!(back, r);
        assert_eq!(back.pose.pose[1].to_bits(), (-0.0f64).to_bits());
        let forgotten = RobotRecord { forgotten: true, ..r.clone() };
        assert_eq!(decode_robot("r1", &encode_robot(&forgotten)), Ok(forgotten));
        // A format-1 record (no flag byte) reads as not forgotten.
        assert_eq!(decode_robot("r1", &bytes[..ROBOT_VALUE_BYTES_V1]), Ok(r.clone()));

        let l = LandmarkRecord {
            scope: IdScope::Local,
            landmark: u32::MAX,
            stamp: (u64::MAX, 3),
            information: [1.0 / 3.0, 1e-300, 1e-300, 7.0],
            information_vector: [0.0, -2.5],
        };
        let bytes = encode_landmark(&l);
        assert_eq!(bytes.len(), LANDMARK_VALUE_BYTES);
        assert_eq!(decode_landmark(1, u32::MAX, &bytes), Ok(l));

        let t = TileRecord {
            tile: (-3, 9),
            version: 11,
            seq: 12,
            cells: Box::new(std::array::from_fn(|i| (i % 256) as u8 as i8)),
        };
        let bytes = encode_tile(&t);
        assert_eq!(bytes.len(), TILE_VALUE_BYTES);
        assert_eq!(decode_tile((-3, 9), &bytes), Ok(t));

        let g = SightingRecord { t_s: -0.0, ..sighting("r-2_b", 0.0) };
        let bytes = encode_sighting(&g);
        assert_eq!(bytes.len(), SIGHTING_VALUE_BYTES);
        assert_eq!(decode_sighting(g.key().0, "r-2_b", &bytes), Ok(g));
    }

    #[test]
    fn sightings_are_written_evicted_and_reset() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.redb");
        let mut store = Store::open(&path, "lab").unwrap();
        let (r1, r2) = (robot("r1", 0), robot("r2", 1));
        let (a, b, c) = (sighting("r2", 10.0), sighting("r2", 11.0), sighting("r1", 12.0));
        store
            .commit(&DurableBatch {
                robots: vec![
                    snapshot(r1.clone(), vec![a.clone(), b.clone()], Vec::new()),
                    snapshot(r2.clone(), vec![c.clone()], Vec::new()),
                ],
                ..DurableBatch::default()
            })
            .unwrap();
        let held = |store: &Store| {
            let mut robots = store.load().unwrap().robots;
            robots.sort_by_key(|r| r.robot.order);
            robots.into_iter().map(|r| r.sightings).collect::<Vec<_>>()
        };
        assert_eq!(held(&store), vec![vec![a.clone(), b.clone()], vec![c.clone()]]);

        // r1 evicts `a`; a prefix of r2's id ("r1" < "r1x") is not r1's either.
        let r1x = robot("r1x", 2);
        store
            .commit(&DurableBatch {
                robots: vec![
                    snapshot(r1.clone(), Vec::new(), vec![a.key()]),
                    snapshot(r1x.clone(), vec![c.clone()], Vec::new()),
                ],
                ..DurableBatch::default()
            })
            .unwrap();
        assert_eq!(held(&store), vec![vec![b.clone()], vec![c.clone()], vec![c.clone()]]);

        // A new epoch of r1 deletes its sightings, not r1x's.
        store
            .commit(&DurableBatch {
                reset_robots: vec!["r1".to_owned()],
                robots: vec![snapshot(r1, Vec::new(), Vec::new())],
                ..DurableBatch::default()
            })
            .unwrap();
        drop(store);
        let store = Store::open(&path, "lab").unwrap();
        assert_eq!(held(&store), vec![vec![], vec![c.clone()], vec![c]]);
    }

    #[test]
    fn a_format_2_store_opens_and_gets_the_sightings_table() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v2.redb");
        let mut store = Store::open(&path, "lab").unwrap();
        let record = robot("r1", 0);
        store
            .commit(&DurableBatch {
                robots: vec![snapshot(record.clone(), Vec::new(), Vec::new())],
                ..DurableBatch::default()
            })
            .unwrap();
        // What a build of format 2 wrote: no sightings table.
        let write = store.db.begin_write().unwrap();
        write.open_table(META).unwrap().insert(META_FORMAT, FORMAT_V2).unwrap();
        assert!(write.delete_table(SIGHTINGS).unwrap());
        write.commit().unwrap();
        drop(store);

        let mut store = Store::open(&path, "lab").unwrap();
        let loaded = store.load().unwrap();
        assert_eq!((loaded.robots[0].robot.clone(), loaded.robots[0].sightings.len()), (record.clone(), 0));
        let read = store.db.begin_read().unwrap();
        let format = read.open_table(META).unwrap().get(META_FORMAT).unwrap().unwrap().value().to_vec();
        assert_eq!(format, FORMAT, "marked as the current format");
        drop(read);
        let s = sighting("r2", 1.0);
        store
            .commit(&DurableBatch {
                robots: vec![snapshot(record, vec![s.clone()], Vec::new())],
                ..DurableBatch::default()
            })
            .unwrap();
        assert_eq!(store.load().unwrap().robots[0].sightings, vec![s]);
    }

    #[test]
    fn a_format_1_store_opens_and_is_upgraded() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v1.redb");
        let mut store = Store::open(&path, "lab").unwrap();
        let record = robot("r1", 0);
        let batch = DurableBatch {
            robots: vec![snapshot(record.clone(), Vec::new(), Vec::new())],
            ..DurableBatch::default()
        };
        store.commit(&batch).unwrap();
        // Make it what a build of format 1 wrote: the old format entry, a record without the
        // `forgotten` byte.
        let write = store.db.begin_write().unwrap();
        {
            write.open_table(META).unwrap().insert(META_FORMAT, FORMAT_V1).unwrap();
            let short = encode_robot(&record)[..ROBOT_VALUE_BYTES_V1].to_vec();
            write.open_table(ROBOTS).unwrap().insert("r1", short.as_slice()).unwrap();
        }
        write.commit().unwrap();
        drop(store);

        let store = Store::open(&path, "lab").unwrap();
        assert_eq!(store.load().unwrap().robots[0].robot, record);
        let read = store.db.begin_read().unwrap();
        let format = read.open_table(META).unwrap().get(META_FORMAT).unwrap().unwrap().value().to_vec();
        assert_eq!(format, FORMAT, "marked as the current format");
    }

    #[test]
    fn malformed_values_are_refused() {
        let mut bytes = encode_robot(&robot("r1", 0));
        assert!(decode_robot("r1", &bytes[1..]).is_err());
        bytes[12] = 2; // the `newest` flag
        assert_eq!(decode_robot("r1", &bytes), Err("invalid option flag"));
        let mut bytes = encode_robot(&robot("r1", 0));
        bytes[ROBOT_VALUE_BYTES - 1] = 2;
        assert_eq!(decode_robot("r1", &bytes), Err("invalid forgotten flag"));
        let l = LandmarkRecord {
            scope: IdScope::Global,
            landmark: 1,
            stamp: (0, 0),
            information: [f64::NAN, 0.0, 0.0, 1.0],
            information_vector: [0.0; 2],
        };
        assert_eq!(decode_landmark(0, 1, &encode_landmark(&l)), Err("non-finite information"));
        assert_eq!(decode_landmark(2, 1, &[0; LANDMARK_VALUE_BYTES]), Err("invalid scope in the key"));
        assert!(decode_tile((0, 0), &[0; TILE_VALUE_BYTES - 1]).is_err());
        let g = sighting("r2", 5.0);
        let bytes = encode_sighting(&g);
        assert_eq!(decode_sighting(g.key().0 + 1, "r2", &bytes), Err("the stamp does not match the key"));
        assert_eq!(decode_sighting(g.key().0, "r 2", &bytes), Err("invalid observed robot id in the key"));
        let nan = encode_sighting(&SightingRecord { range_m: f64::NAN, ..g.clone() });
        assert_eq!(decode_sighting(g.key().0, "r2", &nan), Err("non-finite value"));
        assert!(decode_sighting(g.key().0, "r2", &bytes[1..]).is_err());
    }
}
