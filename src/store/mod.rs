//! The durable place store behind one trait, with two implementations:
//!
//! - [`sled::SledStore`] (the default): embedded, in `--data-dir`, owned by one process.
//! - [`postgres::PgStore`] (`--store postgres://...`): one PostgreSQL database shared by any
//!   number of overlapd nodes; each node follows the database's change feed.
//!
//! The engine keeps an in-memory index per map and talks to the store only through [`Store`]:
//! a full [`Store::load`] at start, writes that are acknowledged only once durable, and, for a
//! shared store, [`Store::changes`] to catch up with what other nodes wrote.

pub mod postgres;
pub mod record;
pub mod sled;

pub use record::{MapRecord, PlaceMeta, PlaceRecord};

use crate::error::{Error, Result};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// A place to insert (the id is assigned by the store).
pub struct NewPlace {
    pub meta: PlaceMeta,
    pub descriptor: Vec<f32>,
    /// The encoded geometry (`pose::Geometry::encode`), written in the same durable write.
    pub geometry: Option<Vec<u8>>,
}

/// What a batch insert did: new ids in request order (None where the map already held the
/// place's (session, sequence), or an earlier entry of the same batch did).
pub struct Inserted {
    pub ids: Vec<Option<u64>>,
    pub records: Vec<PlaceRecord>,
}

/// How far a node has followed a shared store: the last event and the last place id applied.
/// Place ids are assigned in commit order, so "every place with a larger id" is exactly what
/// the node has not seen yet.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cursor {
    pub event: i64,
    pub place: u64,
}

/// Everything a store holds, read in one consistent snapshot.
pub struct Snapshot {
    pub maps: Vec<MapRecord>,
    /// Every place of every map, in id order.
    pub places: Vec<PlaceRecord>,
    pub cursor: Cursor,
}

/// A change other than a new place (new places come as records, in id order).
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    MapCreated(MapRecord),
    /// A map and every place in it went.
    MapDeleted {
        map_id: u32,
    },
    PlaceDeleted {
        map_id: u32,
        place_id: u64,
    },
}

/// What changed after a cursor, read in one snapshot: apply `events` first, then `places`.
pub struct Changes {
    pub events: Vec<Event>,
    pub places: Vec<PlaceRecord>,
    pub cursor: Cursor,
    /// More places are waiting (the page was full).
    pub more: bool,
}

/// The durable store the engine uses.
#[async_trait::async_trait]
pub trait Store: Send + Sync + 'static {
    /// What and where, for logs and `/readyz` (never a password).
    fn describe(&self) -> String;
    /// Whether other processes write to this store too: the engine then follows
    /// [`Store::changes`] instead of applying its own writes directly.
    fn shared(&self) -> bool;
    /// Every map and place, and the cursor to follow changes from.
    async fn load(&self) -> Result<Snapshot>;
    /// What changed after `since`: every event, and up to `limit` new places.
    async fn changes(&self, since: Cursor, limit: usize) -> Result<Changes>;
    /// Returns when the store may have changed, or after `max` at the latest.
    async fn wait_for_change(&self, max: Duration) {
        tokio::time::sleep(max).await
    }
    /// Creates a map; [`Error::AlreadyExists`] if the name is taken.
    async fn create_map(
        &self,
        name: &str,
        created_ms: i64,
        fingerprint: &str,
        fingerprint_id: &str,
        keep_geometry: bool,
    ) -> Result<MapRecord>;
    /// Deletes a map and its places at once; returns how many places went.
    async fn delete_map(&self, map: &MapRecord) -> Result<u64>;
    /// Inserts places into a map, all or nothing; a (session, sequence) the map holds is skipped.
    async fn insert_places(&self, map: &MapRecord, created_ms: i64, places: Vec<NewPlace>) -> Result<Inserted>;
    /// Whether a map already holds a place of this (session, sequence).
    async fn has_session_sequence(&self, map: &MapRecord, session: &str, sequence: u64) -> Result<bool>;
    /// A place by id.
    async fn place(&self, id: u64) -> Result<Option<PlaceRecord>>;
    /// A place's encoded geometry (None when it has none or is gone).
    async fn geometry(&self, id: u64) -> Result<Option<Vec<u8>>>;
    /// A page of a map's places with ids after `cursor`, in id order.
    async fn list_places(&self, map: &MapRecord, cursor: u64, limit: usize) -> Result<Vec<PlaceRecord>>;
    /// Deletes one place; [`Error::NotFound`] if it is gone already.
    async fn delete_place(&self, p: &PlaceRecord) -> Result<()>;
    /// Whether the store answers now.
    async fn ping(&self) -> Result<()>;
    /// Bytes the store takes on disk, when it can tell (for /metrics).
    async fn size_bytes(&self) -> Option<u64> {
        None
    }
    /// Makes every acknowledged write durable (shutdown).
    async fn flush(&self) -> Result<()>;
}

/// Where the places live, as `--store` / `--data-dir` give it.
#[derive(Clone, Debug)]
pub enum StoreSpec {
    Sled(PathBuf),
    /// A `postgres://USER[:PASSWORD]@HOST:PORT/DB` URL (or a libpq key=value string).
    Postgres(String),
}

impl StoreSpec {
    /// `postgres://...` / `postgresql://...` selects PostgreSQL; anything else is refused by name.
    pub fn parse(store: Option<&str>, data_dir: PathBuf) -> Result<StoreSpec> {
        match store.map(str::trim).filter(|s| !s.is_empty()) {
            None => Ok(StoreSpec::Sled(data_dir)),
            Some(s) if s.starts_with("postgres://") || s.starts_with("postgresql://") => {
                Ok(StoreSpec::Postgres(s.to_string()))
            }
            Some(s) => Err(Error::invalid(
                format!("--store {}", postgres::redact(s)),
                "expected a postgres://USER@HOST:PORT/DB URL (without --store, sled at --data-dir is used)",
            )),
        }
    }

    /// Opens the store, bringing its schema up to date.
    pub async fn open(&self) -> Result<Arc<dyn Store>> {
        Ok(match self {
            StoreSpec::Sled(dir) => {
                let dir = dir.clone();
                let s = tokio::task::spawn_blocking(move || sled::SledStore::open(&dir))
                    .await
                    .map_err(|e| Error::Internal(e.to_string()))??;
                Arc::new(s)
            }
            StoreSpec::Postgres(url) => Arc::new(postgres::PgStore::connect(url).await?),
        })
    }
}
