//! The shared store: one PostgreSQL database, any number of overlapd nodes in front of it.
//!
//! - Schema: the numbered SQL files in `migrations/`, applied at connect in one transaction that
//!   holds an advisory lock (two nodes starting together apply them once); a database written by
//!   a newer overlapd is refused.
//! - Writes: one transaction each, holding the write lock (`pg_advisory_xact_lock`) so place ids
//!   and event numbers commit in increasing order; batches are one multi-row `INSERT ... SELECT
//!   FROM unnest(...)`, `ON CONFLICT DO NOTHING` on (map, session, sequence). A write is
//!   acknowledged after COMMIT returns.
//! - The change feed: `NOTIFY overlapd_changes` at every commit wakes the nodes, which then read,
//!   in one REPEATABLE READ snapshot, the events after their cursor and the places with larger
//!   ids. The notification only wakes: a node also polls, so a missed one loses nothing.
//! - Connections: a bounded deadpool pool of prepared-statement clients; a database that cannot
//!   be reached makes calls fail with [`Error::Unavailable`] (retryable) and the pool reconnects.

use super::{Changes, Cursor, Event, Inserted, MapRecord, NewPlace, PlaceMeta, PlaceRecord, Snapshot, Store};
use crate::error::{Error, Result};
use crate::model::DESC_DIM;
use deadpool_postgres::{Manager, ManagerConfig, Pool, RecyclingMethod, Runtime};
use futures_util::{StreamExt, TryStreamExt};
use std::sync::Arc;
use std::time::Duration;
use tokio_postgres::error::SqlState;
use tokio_postgres::{AsyncMessage, IsolationLevel, NoTls, Row};

/// Schema version this build writes and reads.
pub const SCHEMA_VERSION: i32 = 2;

/// The numbered migrations, in order.
const MIGRATIONS: &[(i32, &str, &str)] = &[
    (1, "initial: maps, places, events", include_str!("../../migrations/0001_initial.sql")),
    (2, "geometry: places.geometry, maps.keep_geometry", include_str!("../../migrations/0002_geometry.sql")),
];

/// Advisory lock keys ("ovlp" + a number): one for migrations, one for writes.
const MIGRATION_LOCK: i64 = 0x6f76_6c70_0001;
const WRITE_LOCK: i64 = 0x6f76_6c70_0002;

/// The channel writers notify at commit.
const CHANNEL: &str = "overlapd_changes";

/// Connections in the pool; calls wait for one at most this long before UNAVAILABLE.
const POOL_SIZE: usize = 16;
const POOL_WAIT: Duration = Duration::from_secs(5);
const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);

const PLACE_COLUMNS: &str = "id, map_id, created_ms, session, vehicle, sequence, timestamp_ms, pose, descriptor";

/// A `postgres://` URL with its password replaced by `***`, for messages.
pub fn redact(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_string();
    };
    match rest.split_once('@') {
        Some((user, host)) => match user.split_once(':') {
            Some((u, _)) => format!("{scheme}://{u}:***@{host}"),
            None => url.to_string(),
        },
        None => url.to_string(),
    }
}

/// The PostgreSQL store.
pub struct PgStore {
    pool: Pool,
    /// "postgres USER@HOST:PORT/DB", no password.
    name: String,
    /// Woken by the listener at every notification.
    changed: Arc<tokio::sync::Notify>,
    listener: tokio::task::JoinHandle<()>,
}

impl Drop for PgStore {
    fn drop(&mut self) {
        self.listener.abort();
    }
}

/// A database error as the engine's: unreachable is retryable [`Error::Unavailable`].
fn pg_err(store: &str, what: &str, e: tokio_postgres::Error) -> Error {
    if let Some(db) = e.as_db_error() {
        let code = db.code();
        if *code == SqlState::ADMIN_SHUTDOWN
            || *code == SqlState::CRASH_SHUTDOWN
            || *code == SqlState::CANNOT_CONNECT_NOW
            || *code == SqlState::TOO_MANY_CONNECTIONS
        {
            return Error::Unavailable(format!("{store}: {what}: {}", db.message()));
        }
        return Error::Store(format!("{store}: {what}: {} ({})", db.message(), code.code()));
    }
    // the cause (connection refused, reset) is in the source chain
    let mut msg = e.to_string();
    let mut src = std::error::Error::source(&e);
    while let Some(s) = src {
        msg.push_str(&format!(": {s}"));
        src = s.source();
    }
    if e.is_closed() || e.code().is_none() {
        return Error::Unavailable(format!("{store}: {what}: {msg}"));
    }
    Error::Store(format!("{store}: {what}: {msg}"))
}

fn pool_err(store: &str, e: deadpool_postgres::PoolError) -> Error {
    use deadpool_postgres::PoolError as P;
    match e {
        P::Backend(e) => pg_err(store, "connecting", e),
        P::Timeout(_) => Error::Unavailable(format!("{store}: no database connection within {POOL_WAIT:?}")),
        other => Error::Unavailable(format!("{store}: {other}")),
    }
}

fn u64_to_sql(v: u64) -> i64 {
    v as i64
}

fn u64_from_sql(v: i64) -> u64 {
    v as u64
}

fn descriptor_bytes(d: &[f32]) -> Vec<u8> {
    d.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn place_from_row(r: &Row) -> Result<PlaceRecord> {
    let bytes: &[u8] = r.get(8);
    if bytes.len() != DESC_DIM * 4 {
        return Err(Error::Store(format!("place {}: descriptor of {} bytes", r.get::<_, i64>(0), bytes.len())));
    }
    let pose: Vec<f64> = r.get(7);
    let pose: [f64; 16] = pose
        .try_into()
        .map_err(|p: Vec<f64>| Error::Store(format!("place {}: pose of {} numbers", r.get::<_, i64>(0), p.len())))?;
    Ok(PlaceRecord {
        id: u64_from_sql(r.get(0)),
        map_id: r.get::<_, i32>(1) as u32,
        created_ms: r.get(2),
        meta: PlaceMeta {
            session: r.get(3),
            vehicle: r.get(4),
            sequence: u64_from_sql(r.get(5)),
            timestamp_ms: r.get(6),
            pose,
        },
        descriptor: bytes.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
    })
}

fn map_from_row(r: &Row, at: usize) -> MapRecord {
    MapRecord {
        id: r.get::<_, i32>(at) as u32,
        name: r.get(at + 1),
        created_ms: r.get(at + 2),
        fingerprint: r.get(at + 3),
        fingerprint_id: r.get(at + 4),
        keep_geometry: r.get(at + 5),
    }
}

impl PgStore {
    /// Connects, applies the migrations, and starts listening for changes.
    pub async fn connect(url: &str) -> Result<PgStore> {
        let shown = redact(url);
        let mut cfg: tokio_postgres::Config = url
            .parse()
            .map_err(|e| Error::invalid(format!("--store {shown}"), format!("not a PostgreSQL URL: {e}")))?;
        cfg.connect_timeout(CONNECT_TIMEOUT);
        cfg.application_name("overlapd");
        let host = cfg
            .get_hosts()
            .iter()
            .map(|h| match h {
                tokio_postgres::config::Host::Tcp(h) => h.clone(),
                tokio_postgres::config::Host::Unix(p) => p.display().to_string(),
            })
            .next()
            .unwrap_or_else(|| "localhost".into());
        let port = cfg.get_ports().first().copied().unwrap_or(5432);
        let name = format!(
            "postgres {}@{host}:{port}/{}",
            cfg.get_user().unwrap_or(""),
            cfg.get_dbname().unwrap_or(cfg.get_user().unwrap_or(""))
        );
        let mgr = Manager::from_config(cfg.clone(), NoTls, ManagerConfig { recycling_method: RecyclingMethod::Fast });
        let pool = Pool::builder(mgr)
            .max_size(POOL_SIZE)
            .wait_timeout(Some(POOL_WAIT))
            .create_timeout(Some(CONNECT_TIMEOUT))
            .recycle_timeout(Some(CONNECT_TIMEOUT))
            .runtime(Runtime::Tokio1)
            .build()
            .map_err(|e| Error::Internal(format!("building the connection pool: {e}")))?;
        let changed = Arc::new(tokio::sync::Notify::new());
        let listener = tokio::spawn(listen(cfg, name.clone(), changed.clone()));
        let s = PgStore { pool, name, changed, listener };
        s.migrate().await?;
        Ok(s)
    }

    async fn client(&self) -> Result<deadpool_postgres::Object> {
        self.pool.get().await.map_err(|e| pool_err(&self.name, e))
    }

    fn err(&self, what: &str) -> impl Fn(tokio_postgres::Error) -> Error + '_ {
        let what = what.to_string();
        move |e| pg_err(&self.name, &what, e)
    }

    async fn migrate(&self) -> Result<()> {
        let mut c = self.client().await?;
        let tx = c.transaction().await.map_err(self.err("migrating"))?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK]).await.map_err(self.err("migration lock"))?;
        let fresh = tx
            .query_one("SELECT to_regclass('overlapd_schema') IS NULL", &[])
            .await
            .map_err(self.err("reading the schema version"))?
            .get::<_, bool>(0);
        if fresh {
            tx.batch_execute(
                "CREATE TABLE overlapd_schema (
                     version integer PRIMARY KEY, description text NOT NULL, applied_ms bigint NOT NULL)",
            )
            .await
            .map_err(self.err("creating overlapd_schema"))?;
        }
        let current: i32 = tx
            .query_one("SELECT coalesce(max(version), 0) FROM overlapd_schema", &[])
            .await
            .map_err(self.err("reading the schema version"))?
            .get(0);
        if current > SCHEMA_VERSION {
            return Err(Error::Store(format!(
                "{} was written by a newer overlapd (schema {current}; this build reads up to {SCHEMA_VERSION}); upgrade overlapd or use another database",
                self.name
            )));
        }
        for &(n, what, sql) in MIGRATIONS.iter().filter(|(n, _, _)| *n > current) {
            tx.batch_execute(sql).await.map_err(self.err(&format!("migration {n}")))?;
            tx.execute(
                "INSERT INTO overlapd_schema (version, description, applied_ms) VALUES ($1, $2, $3)",
                &[&n, &what, &crate::clock::now_ms()],
            )
            .await
            .map_err(self.err("recording the migration"))?;
            tracing::info!(migration = n, store = %self.name, "{what}");
        }
        tx.commit().await.map_err(self.err("committing the migrations"))
    }

    /// Opens a read-only REPEATABLE READ transaction: one snapshot for a load or a catch-up.
    async fn snapshot_tx<'a>(
        &self,
        c: &'a mut deadpool_postgres::Object,
        what: &str,
    ) -> Result<deadpool_postgres::Transaction<'a>> {
        c.build_transaction()
            .isolation_level(IsolationLevel::RepeatableRead)
            .read_only(true)
            .start()
            .await
            .map_err(self.err(what))
    }

    /// Opens a write transaction holding the write lock.
    async fn write_tx<'a>(&self, c: &'a mut deadpool_postgres::Object) -> Result<deadpool_postgres::Transaction<'a>> {
        let tx = c.transaction().await.map_err(self.err("beginning a write"))?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&WRITE_LOCK]).await.map_err(self.err("write lock"))?;
        Ok(tx)
    }

    async fn event_and_commit(
        &self,
        tx: deadpool_postgres::Transaction<'_>,
        kind: Option<(&str, u32, Option<u64>)>,
    ) -> Result<()> {
        if let Some((kind, map_id, place_id)) = kind {
            tx.execute(
                "INSERT INTO events (kind, map_id, place_id) VALUES ($1, $2, $3)",
                &[&kind, &(map_id as i32), &place_id.map(u64_to_sql)],
            )
            .await
            .map_err(self.err("recording the change"))?;
        }
        tx.batch_execute(&format!("NOTIFY {CHANNEL}")).await.map_err(self.err("notifying"))?;
        tx.commit().await.map_err(self.err("committing"))
    }
}

/// Keeps one connection LISTENing and wakes `changed` at every notification; reconnects after
/// a lost connection (and wakes then too, so the follower catches up at once).
async fn listen(cfg: tokio_postgres::Config, name: String, changed: Arc<tokio::sync::Notify>) {
    let mut backoff = Duration::from_millis(100);
    loop {
        match cfg.connect(NoTls).await {
            Ok((client, mut conn)) => {
                let wake = changed.clone();
                let driver = tokio::spawn(async move {
                    let mut messages = futures_util::stream::poll_fn(move |cx| conn.poll_message(cx));
                    while let Some(m) = messages.next().await {
                        match m {
                            Ok(AsyncMessage::Notification(_)) => wake.notify_one(),
                            Ok(_) => {}
                            Err(_) => break,
                        }
                    }
                });
                if client.batch_execute(&format!("LISTEN {CHANNEL}")).await.is_ok() {
                    backoff = Duration::from_millis(100);
                    changed.notify_one();
                    let _ = driver.await;
                    tracing::warn!(store = %name, "change-feed connection lost; reconnecting");
                } else {
                    driver.abort();
                }
            }
            Err(e) => tracing::debug!(store = %name, error = %e, "change-feed connection failed"),
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(2));
    }
}

#[async_trait::async_trait]
impl Store for PgStore {
    fn describe(&self) -> String {
        self.name.clone()
    }

    fn shared(&self) -> bool {
        true
    }

    async fn load(&self) -> Result<Snapshot> {
        let mut c = self.client().await?;
        let tx = self.snapshot_tx(&mut c, "beginning the load").await?;
        let event: i64 = tx
            .query_one("SELECT coalesce(max(seq), 0) FROM events", &[])
            .await
            .map_err(self.err("reading the event log"))?
            .get(0);
        let maps = tx
            .query("SELECT id, name, created_ms, fingerprint, fingerprint_id, keep_geometry FROM maps ORDER BY id", &[])
            .await
            .map_err(self.err("loading maps"))?
            .iter()
            .map(|r| map_from_row(r, 0))
            .collect();
        // streamed: the rows are decoded as they arrive, not buffered twice
        let stmt = tx
            .prepare(&format!("SELECT {PLACE_COLUMNS} FROM places ORDER BY id"))
            .await
            .map_err(self.err("loading places"))?;
        let rows = tx.query_raw(&stmt, std::iter::empty::<i64>()).await.map_err(self.err("loading places"))?;
        let mut places = Vec::new();
        let mut rows = std::pin::pin!(rows);
        while let Some(r) = rows.try_next().await.map_err(self.err("loading places"))? {
            places.push(place_from_row(&r)?);
        }
        tx.commit().await.map_err(self.err("ending the load"))?;
        let place = places.last().map_or(0, |p: &PlaceRecord| p.id);
        Ok(Snapshot { maps, places, cursor: Cursor { event, place } })
    }

    async fn changes(&self, since: Cursor, limit: usize) -> Result<Changes> {
        let mut c = self.client().await?;
        let tx = self.snapshot_tx(&mut c, "beginning a catch-up").await?;
        let ev = tx
            .prepare_cached(
                "SELECT e.seq, e.kind, e.map_id, e.place_id, m.id, m.name, m.created_ms, m.fingerprint, m.fingerprint_id, m.keep_geometry
                 FROM events e LEFT JOIN maps m ON m.id = e.map_id AND e.kind = 'map_created'
                 WHERE e.seq > $1 ORDER BY e.seq",
            )
            .await
            .map_err(self.err("reading events"))?;
        let mut cursor = since;
        let mut events = Vec::new();
        for r in tx.query(&ev, &[&since.event]).await.map_err(self.err("reading events"))? {
            cursor.event = r.get(0);
            let kind: &str = r.get(1);
            let map_id = r.get::<_, i32>(2) as u32;
            match kind {
                // a map created and deleted since: its delete event follows
                "map_created" if r.get::<_, Option<i32>>(4).is_some() => {
                    events.push(Event::MapCreated(map_from_row(&r, 4)))
                }
                "map_created" => {}
                "map_deleted" => events.push(Event::MapDeleted { map_id }),
                "place_deleted" => events.push(Event::PlaceDeleted {
                    map_id,
                    place_id: u64_from_sql(r.get::<_, Option<i64>>(3).unwrap_or(0)),
                }),
                other => return Err(Error::Store(format!("{}: unknown event kind {other:?}", self.name))),
            }
        }
        let pl = tx
            .prepare_cached(&format!("SELECT {PLACE_COLUMNS} FROM places WHERE id > $1 ORDER BY id LIMIT $2"))
            .await
            .map_err(self.err("reading new places"))?;
        let places = tx
            .query(&pl, &[&u64_to_sql(since.place), &(limit as i64)])
            .await
            .map_err(self.err("reading new places"))?
            .iter()
            .map(place_from_row)
            .collect::<Result<Vec<_>>>()?;
        tx.commit().await.map_err(self.err("ending a catch-up"))?;
        if let Some(p) = places.last() {
            cursor.place = p.id;
        }
        let more = places.len() >= limit;
        Ok(Changes { events, places, cursor, more })
    }

    async fn wait_for_change(&self, max: Duration) {
        let _ = tokio::time::timeout(max, self.changed.notified()).await;
    }

    async fn create_map(
        &self,
        name: &str,
        created_ms: i64,
        fingerprint: &str,
        fingerprint_id: &str,
        keep_geometry: bool,
    ) -> Result<MapRecord> {
        let mut c = self.client().await?;
        let tx = self.write_tx(&mut c).await?;
        let row = tx
            .query_opt(
                "INSERT INTO maps (name, created_ms, fingerprint, fingerprint_id, keep_geometry) VALUES ($1, $2, $3, $4, $5)
                 ON CONFLICT (name) DO NOTHING RETURNING id",
                &[&name, &created_ms, &fingerprint, &fingerprint_id, &keep_geometry],
            )
            .await
            .map_err(self.err(&format!("creating map {name}")))?;
        let Some(row) = row else {
            return Err(Error::AlreadyExists { what: format!("map {name}") });
        };
        let id = row.get::<_, i32>(0) as u32;
        self.event_and_commit(tx, Some(("map_created", id, None))).await?;
        Ok(MapRecord {
            id,
            name: name.into(),
            created_ms,
            fingerprint: fingerprint.into(),
            fingerprint_id: fingerprint_id.into(),
            keep_geometry,
        })
    }

    async fn delete_map(&self, map: &MapRecord) -> Result<u64> {
        let mut c = self.client().await?;
        let tx = self.write_tx(&mut c).await?;
        let id = map.id as i32;
        let n = tx
            .execute("DELETE FROM places WHERE map_id = $1", &[&id])
            .await
            .map_err(self.err(&format!("deleting the places of map {}", map.name)))?;
        if tx.execute("DELETE FROM maps WHERE id = $1", &[&id]).await.map_err(self.err("deleting a map"))? == 0 {
            return Err(Error::NotFound { what: format!("map {}", map.name) });
        }
        self.event_and_commit(tx, Some(("map_deleted", map.id, None))).await?;
        Ok(n)
    }

    async fn insert_places(&self, map: &MapRecord, created_ms: i64, places: Vec<NewPlace>) -> Result<Inserted> {
        if places.is_empty() {
            return Ok(Inserted { ids: Vec::new(), records: Vec::new() });
        }
        let sessions: Vec<&str> = places.iter().map(|p| p.meta.session.as_str()).collect();
        let vehicles: Vec<&str> = places.iter().map(|p| p.meta.vehicle.as_str()).collect();
        let sequences: Vec<i64> = places.iter().map(|p| u64_to_sql(p.meta.sequence)).collect();
        let stamps: Vec<i64> = places.iter().map(|p| p.meta.timestamp_ms).collect();
        let poses: Vec<f64> = places.iter().flat_map(|p| p.meta.pose).collect();
        let descriptors: Vec<Vec<u8>> = places.iter().map(|p| descriptor_bytes(&p.descriptor)).collect();
        let geometry: Vec<Option<&[u8]>> = places.iter().map(|p| p.geometry.as_deref()).collect();
        let mut c = self.client().await?;
        let tx = self.write_tx(&mut c).await?;
        let stmt = tx
            .prepare_cached(
                "INSERT INTO places (map_id, session, vehicle, sequence, timestamp_ms, created_ms, pose, descriptor, geometry)
                 SELECT $1, u.session, u.vehicle, u.sequence, u.timestamp_ms, $2,
                        ($7::float8[])[(u.o - 1) * 16 + 1 : u.o * 16], u.descriptor, u.geometry
                 FROM unnest($3::text[], $4::text[], $5::int8[], $6::int8[], $8::bytea[], $9::bytea[])
                      WITH ORDINALITY AS u(session, vehicle, sequence, timestamp_ms, descriptor, geometry, o)
                 ORDER BY u.o
                 ON CONFLICT (map_id, session, sequence) DO NOTHING
                 RETURNING id, session, sequence",
            )
            .await
            .map_err(self.err("preparing the insert"))?;
        let rows = tx
            .query(
                &stmt,
                &[
                    &(map.id as i32),
                    &created_ms,
                    &sessions,
                    &vehicles,
                    &sequences,
                    &stamps,
                    &poses,
                    &descriptors,
                    &geometry,
                ],
            )
            .await
            .map_err(|e| {
                if e.code() == Some(&SqlState::FOREIGN_KEY_VIOLATION) {
                    Error::NotFound { what: format!("map {}", map.name) }
                } else {
                    pg_err(&self.name, &format!("inserting {} places into map {}", places.len(), map.name), e)
                }
            })?;
        let mut new: std::collections::HashMap<(String, i64), u64> =
            rows.iter().map(|r| ((r.get::<_, String>(1), r.get::<_, i64>(2)), u64_from_sql(r.get(0)))).collect();
        self.event_and_commit(tx, None).await?;
        let mut ids = Vec::with_capacity(places.len());
        let mut records = Vec::with_capacity(rows.len());
        for p in places {
            match new.remove(&(p.meta.session.clone(), u64_to_sql(p.meta.sequence))) {
                Some(id) => {
                    ids.push(Some(id));
                    records.push(PlaceRecord {
                        id,
                        map_id: map.id,
                        created_ms,
                        meta: p.meta,
                        descriptor: p.descriptor,
                    });
                }
                None => ids.push(None),
            }
        }
        Ok(Inserted { ids, records })
    }

    async fn has_session_sequence(&self, map: &MapRecord, session: &str, sequence: u64) -> Result<bool> {
        let c = self.client().await?;
        let stmt = c
            .prepare_cached("SELECT 1 FROM places WHERE map_id = $1 AND session = $2 AND sequence = $3")
            .await
            .map_err(self.err("preparing a lookup"))?;
        let r = c
            .query_opt(&stmt, &[&(map.id as i32), &session, &u64_to_sql(sequence)])
            .await
            .map_err(self.err("looking up a (session, sequence)"))?;
        Ok(r.is_some())
    }

    async fn place(&self, id: u64) -> Result<Option<PlaceRecord>> {
        let c = self.client().await?;
        let stmt = c
            .prepare_cached(&format!("SELECT {PLACE_COLUMNS} FROM places WHERE id = $1"))
            .await
            .map_err(self.err("preparing a lookup"))?;
        let r = c.query_opt(&stmt, &[&u64_to_sql(id)]).await.map_err(self.err(&format!("reading place {id}")))?;
        r.as_ref().map(place_from_row).transpose()
    }

    async fn geometry(&self, id: u64) -> Result<Option<Vec<u8>>> {
        let c = self.client().await?;
        let stmt = c
            .prepare_cached("SELECT geometry FROM places WHERE id = $1")
            .await
            .map_err(self.err("preparing a geometry lookup"))?;
        let r = c
            .query_opt(&stmt, &[&u64_to_sql(id)])
            .await
            .map_err(self.err(&format!("reading place {id}'s geometry")))?;
        Ok(r.and_then(|r| r.get::<_, Option<Vec<u8>>>(0)))
    }

    async fn list_places(&self, map: &MapRecord, cursor: u64, limit: usize) -> Result<Vec<PlaceRecord>> {
        let c = self.client().await?;
        let stmt = c
            .prepare_cached(&format!(
                "SELECT {PLACE_COLUMNS} FROM places WHERE map_id = $1 AND id > $2 ORDER BY id LIMIT $3"
            ))
            .await
            .map_err(self.err("preparing a listing"))?;
        let limit = i64::try_from(limit).unwrap_or(i64::MAX);
        c.query(&stmt, &[&(map.id as i32), &u64_to_sql(cursor), &limit])
            .await
            .map_err(self.err(&format!("listing map {}", map.name)))?
            .iter()
            .map(place_from_row)
            .collect()
    }

    async fn delete_place(&self, p: &PlaceRecord) -> Result<()> {
        let mut c = self.client().await?;
        let tx = self.write_tx(&mut c).await?;
        let n = tx
            .execute("DELETE FROM places WHERE id = $1", &[&u64_to_sql(p.id)])
            .await
            .map_err(self.err(&format!("deleting place {}", p.id)))?;
        if n == 0 {
            return Err(Error::NotFound { what: format!("place {}", p.id) });
        }
        self.event_and_commit(tx, Some(("place_deleted", p.map_id, Some(p.id)))).await
    }

    async fn ping(&self) -> Result<()> {
        let c = self.client().await?;
        c.simple_query("SELECT 1").await.map_err(self.err("ping"))?;
        Ok(())
    }

    async fn size_bytes(&self) -> Option<u64> {
        let c = self.client().await.ok()?;
        let r = c
            .query_one(
                "SELECT (pg_total_relation_size('places') + pg_total_relation_size('maps') + pg_total_relation_size('events'))::int8",
                &[],
            )
            .await
            .ok()?;
        Some(r.get::<_, i64>(0) as u64)
    }

    async fn flush(&self) -> Result<()> {
        // every acknowledged write has committed; nothing is buffered here
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn passwords_are_redacted() {
        assert_eq!(redact("postgres://u:secret@h:5432/db"), "postgres://u:***@h:5432/db");
        assert_eq!(redact("postgres://u@h/db"), "postgres://u@h/db");
        assert_eq!(redact("host=h"), "host=h");
    }
}
