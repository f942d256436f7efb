//! The embedded store: sled (the stable 0.34 line) in `--data-dir`. Every write is one sled
//! transaction and is acknowledged only after `flush` (durable on disk); a batch is all or
//! nothing. A schema version lives in the `meta` tree; the numbered migrations in
//! `migrations/` run at open, and a store written by a newer overlapd is refused. One process
//! owns the directory (sled locks it), so the engine applies its own writes and follows no feed.
//! sled calls block (a write waits for fsync), so the [`Store`] methods run them on tokio's
//! blocking pool.

use super::{Changes, Cursor, Inserted, MapRecord, NewPlace, PlaceRecord, Snapshot, Store};
use crate::error::{Error, Result};
use sled::transaction::{ConflictableTransactionError, TransactionError};
use sled::Transactional;
use std::path::{Path, PathBuf};

/// Schema version this build writes and reads.
pub const SCHEMA_VERSION: u32 = 2;

/// The numbered migrations, in order; `migrations/NNNN_*.md` describes each.
const MIGRATIONS: &[(u32, &str)] =
    &[(1, include_str!("../../migrations/0001_initial.md")), (2, include_str!("../../migrations/0002_geometry.md"))];

/// The sled database and its trees.
#[derive(Clone)]
pub struct SledStore {
    dir: PathBuf,
    db: sled::Db,
    meta: sled::Tree,
    maps: sled::Tree,
    places: sled::Tree,
    map_places: sled::Tree,
    sessions: sled::Tree,
    /// place id (u64 BE) -> encoded geometry (`pose::Geometry`), for places that have one.
    geometry: sled::Tree,
}

fn st<E: std::fmt::Display>(e: E) -> Error {
    Error::Store(e.to_string())
}

fn session_key(map_id: u32, session: &str, sequence: u64) -> Vec<u8> {
    let mut k = map_id.to_be_bytes().to_vec();
    k.extend_from_slice(session.as_bytes());
    k.push(0);
    k.extend_from_slice(&sequence.to_be_bytes());
    k
}

fn map_place_key(map_id: u32, id: u64) -> [u8; 12] {
    let mut k = [0u8; 12];
    k[..4].copy_from_slice(&map_id.to_be_bytes());
    k[4..].copy_from_slice(&id.to_be_bytes());
    k
}

impl SledStore {
    /// Opens (or creates) the store in `dir` and brings its schema up to date.
    pub fn open(dir: &Path) -> Result<SledStore> {
        // sled's lock is released when its last thread lets go of a dropped store: a reopen in
        // the same process may need a moment; another process holding it is named
        let mut tries = 0;
        let db = loop {
            match sled::Config::new().path(dir).open() {
                Ok(db) => break db,
                Err(e) if e.to_string().contains("lock") && tries < 40 => {
                    tries += 1;
                    std::thread::sleep(std::time::Duration::from_millis(50));
                }
                Err(e) if e.to_string().contains("lock") => {
                    let holder = lock_holder(&dir.join("db"))
                        .map(|(pid, cmd)| format!("process {pid} ({cmd}) holds it"))
                        .unwrap_or_else(|| "another process holds it".into());
                    return Err(Error::Store(format!(
                        "{} is in use: {holder}; one overlapd serve owns a --data-dir (for many nodes, use --store postgres://...)",
                        dir.display()
                    )));
                }
                Err(e) => return Err(Error::Store(format!("opening {}: {e}", dir.display()))),
            }
        };
        let t = |n: &str| db.open_tree(n).map_err(st);
        let s = SledStore {
            dir: dir.to_path_buf(),
            meta: t("meta")?,
            maps: t("maps")?,
            places: t("places")?,
            map_places: t("map_places")?,
            sessions: t("sessions")?,
            geometry: t("geometry")?,
            db,
        };
        s.migrate(dir)?;
        Ok(s)
    }

    fn migrate(&self, dir: &Path) -> Result<()> {
        let current = match self.meta.get("schema_version").map_err(st)? {
            Some(v) => {
                u32::from_be_bytes(v.as_ref().try_into().map_err(|_| Error::Store("bad schema_version".into()))?)
            }
            None => 0,
        };
        if current > SCHEMA_VERSION {
            return Err(Error::Store(format!(
                "{} was written by a newer overlapd (schema {current}; this build reads up to {SCHEMA_VERSION}); upgrade overlapd or use another --data-dir",
                dir.display()
            )));
        }
        for &(n, what) in MIGRATIONS.iter().filter(|(n, _)| *n > current) {
            match n {
                1 => {
                    self.meta.insert("next_place_id", &1u64.to_be_bytes()).map_err(st)?;
                    self.meta.insert("next_map_id", &1u32.to_be_bytes()).map_err(st)?;
                }
                // the geometry tree, opened above, is all schema 2 adds: places of schema 1 have none
                2 => {}
                _ => unreachable!("migration {n} has no code"),
            }
            self.meta.insert("schema_version", &n.to_be_bytes()).map_err(st)?;
            tracing::info!(migration = n, "{}", what.lines().next().unwrap_or(""));
        }
        self.flush()
    }

    /// Makes every acknowledged write durable.
    pub fn flush(&self) -> Result<()> {
        self.db.flush().map_err(st).map(|_| ())
    }

    /// Creates a map; fails if the name is taken.
    pub fn create_map(
        &self,
        name: &str,
        created_ms: i64,
        fingerprint: &str,
        fingerprint_id: &str,
        keep_geometry: bool,
    ) -> Result<MapRecord> {
        let r = (&self.meta, &self.maps).transaction(|(meta, maps)| {
            if maps.get(name)?.is_some() {
                return Err(ConflictableTransactionError::Abort(Error::AlreadyExists { what: format!("map {name}") }));
            }
            let id = u32::from_be_bytes(
                meta.get("next_map_id")?.map(|v| v.as_ref().try_into().unwrap()).unwrap_or([0, 0, 0, 1]),
            );
            meta.insert("next_map_id", &(id + 1).to_be_bytes())?;
            let rec = MapRecord {
                id,
                name: name.into(),
                created_ms,
                fingerprint: fingerprint.into(),
                fingerprint_id: fingerprint_id.into(),
                keep_geometry,
            };
            maps.insert(name, rec.encode())?;
            Ok(rec)
        });
        let rec = tx(r)?;
        self.flush()?;
        Ok(rec)
    }

    /// Every map.
    pub fn maps(&self) -> Result<Vec<MapRecord>> {
        self.maps.iter().map(|kv| MapRecord::decode(&kv.map_err(st)?.1)).collect()
    }

    /// Deletes a map and its places in one transaction; returns how many places went.
    pub fn delete_map(&self, map: &MapRecord) -> Result<u64> {
        let prefix = map.id.to_be_bytes();
        let ids: Vec<u64> = self
            .map_places
            .scan_prefix(prefix)
            .keys()
            .map(|k| k.map(|k| u64::from_be_bytes(k[4..12].try_into().unwrap())).map_err(st))
            .collect::<Result<_>>()?;
        let session_keys: Vec<sled::IVec> =
            self.sessions.scan_prefix(prefix).keys().collect::<std::result::Result<_, _>>().map_err(st)?;
        let r = (&self.maps, &self.places, &self.map_places, &self.sessions, &self.geometry).transaction(
            |(maps, places, mp, sessions, geo)| {
                if maps.remove(map.name.as_bytes())?.is_none() {
                    return Err(ConflictableTransactionError::Abort(Error::NotFound {
                        what: format!("map {}", map.name),
                    }));
                }
                for id in &ids {
                    places.remove(&id.to_be_bytes())?;
                    geo.remove(&id.to_be_bytes())?;
                    mp.remove(&map_place_key(map.id, *id))?;
                }
                for k in &session_keys {
                    sessions.remove(k)?;
                }
                Ok(())
            },
        );
        tx::<(), Error>(r)?;
        self.flush()?;
        Ok(ids.len() as u64)
    }

    /// Inserts places into a map, all or nothing. A place whose (session, sequence) the map
    /// already holds (or an earlier entry of the batch) is skipped.
    pub fn insert_places(&self, map: &MapRecord, created_ms: i64, places: Vec<NewPlace>) -> Result<Inserted> {
        let r = (&self.meta, &self.maps, &self.places, &self.map_places, &self.sessions, &self.geometry).transaction(
            |(meta, maps, pt, mp, sessions, geo)| {
                // the map may have been deleted (or deleted and created again) meanwhile
                let current = maps.get(map.name.as_bytes())?.map(|v| MapRecord::decode(&v));
                if !matches!(current, Some(Ok(ref m)) if m.id == map.id) {
                    return Err(ConflictableTransactionError::Abort(Error::NotFound {
                        what: format!("map {}", map.name),
                    }));
                }
                let mut next = u64::from_be_bytes(
                    meta.get("next_place_id")?
                        .map(|v| v.as_ref().try_into().unwrap())
                        .unwrap_or([0, 0, 0, 0, 0, 0, 0, 1]),
                );
                let mut ids = Vec::with_capacity(places.len());
                let mut records = Vec::new();
                for p in &places {
                    let sk = session_key(map.id, &p.meta.session, p.meta.sequence);
                    if sessions.get(&sk)?.is_some() {
                        ids.push(None);
                        continue;
                    }
                    let rec = PlaceRecord {
                        id: next,
                        map_id: map.id,
                        created_ms,
                        meta: p.meta.clone(),
                        descriptor: p.descriptor.clone(),
                    };
                    pt.insert(&next.to_be_bytes(), rec.encode())?;
                    if let Some(g) = &p.geometry {
                        geo.insert(&next.to_be_bytes(), g.as_slice())?;
                    }
                    mp.insert(&map_place_key(map.id, next), &[])?;
                    sessions.insert(sk, &next.to_be_bytes())?;
                    ids.push(Some(next));
                    records.push(rec);
                    next += 1;
                }
                meta.insert("next_place_id", &next.to_be_bytes())?;
                Ok(Inserted { ids, records })
            },
        );
        let ins = tx::<Inserted, Error>(r)?;
        self.flush()?;
        Ok(ins)
    }

    /// Whether a map already holds a place of this (session, sequence).
    pub fn has_session_sequence(&self, map: &MapRecord, session: &str, sequence: u64) -> Result<bool> {
        self.sessions.contains_key(session_key(map.id, session, sequence)).map_err(st)
    }

    /// A place by id.
    pub fn place(&self, id: u64) -> Result<Option<PlaceRecord>> {
        self.places.get(id.to_be_bytes()).map_err(st)?.map(|v| PlaceRecord::decode(&v)).transpose()
    }

    /// A place's encoded geometry, if it has one.
    pub fn geometry(&self, id: u64) -> Result<Option<Vec<u8>>> {
        Ok(self.geometry.get(id.to_be_bytes()).map_err(st)?.map(|v| v.to_vec()))
    }

    /// A page of a map's places with ids after `cursor`, in id order.
    pub fn list_places(&self, map: &MapRecord, cursor: u64, limit: usize) -> Result<Vec<PlaceRecord>> {
        let start = map_place_key(map.id, cursor.saturating_add(1));
        let end = map_place_key(map.id, u64::MAX);
        let mut out = Vec::new();
        for k in self.map_places.range(start..=end).keys().take(limit) {
            let k = k.map_err(st)?;
            let id = u64::from_be_bytes(k[4..12].try_into().unwrap());
            if let Some(p) = self.place(id)? {
                out.push(p);
            }
        }
        Ok(out)
    }

    /// Every place of a map, in id order (for rebuilding the index at open).
    pub fn all_places(&self, map: &MapRecord) -> Result<Vec<PlaceRecord>> {
        self.list_places(map, 0, usize::MAX)
    }

    /// Deletes one place.
    pub fn delete_place(&self, p: &PlaceRecord) -> Result<()> {
        let r =
            (&self.places, &self.map_places, &self.sessions, &self.geometry).transaction(|(pt, mp, sessions, geo)| {
                if pt.remove(&p.id.to_be_bytes())?.is_none() {
                    return Err(ConflictableTransactionError::Abort(Error::NotFound {
                        what: format!("place {}", p.id),
                    }));
                }
                geo.remove(&p.id.to_be_bytes())?;
                mp.remove(&map_place_key(p.map_id, p.id))?;
                sessions.remove(session_key(p.map_id, &p.meta.session, p.meta.sequence))?;
                Ok(())
            });
        tx::<(), Error>(r)?;
        self.flush()
    }
}

/// The process holding a POSIX lock on `file`, from /proc/locks (Linux), with its command line.
fn lock_holder(file: &Path) -> Option<(u32, String)> {
    use std::os::unix::fs::MetadataExt;
    let inode = std::fs::metadata(file).ok()?.ino();
    let locks = std::fs::read_to_string("/proc/locks").ok()?;
    let pid: u32 = locks.lines().find_map(|l| {
        let f: Vec<&str> = l.split_whitespace().collect();
        // "1: POSIX  ADVISORY  WRITE 12345 08:01:123456 0 EOF"
        let dev_inode = f.get(5)?;
        (dev_inode.rsplit(':').next()? == inode.to_string()).then(|| f.get(4)?.parse().ok())?
    })?;
    let cmd = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    let cmd: Vec<String> =
        cmd.split(|b| *b == 0).filter(|a| !a.is_empty()).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
    Some((pid, cmd.join(" ")))
}

/// Runs a blocking sled call on tokio's blocking pool.
async fn blocking<T: Send + 'static>(
    s: &SledStore,
    f: impl FnOnce(&SledStore) -> Result<T> + Send + 'static,
) -> Result<T> {
    let s = s.clone();
    tokio::task::spawn_blocking(move || f(&s)).await.map_err(|e| Error::Internal(format!("store task: {e}")))?
}

#[async_trait::async_trait]
impl Store for SledStore {
    fn describe(&self) -> String {
        format!("sled at {}", self.dir.display())
    }

    fn shared(&self) -> bool {
        false
    }

    async fn load(&self) -> Result<Snapshot> {
        blocking(self, |s| {
            let maps = s.maps()?;
            let mut places = Vec::new();
            for m in &maps {
                places.extend(s.all_places(m)?);
            }
            places.sort_by_key(|p| p.id);
            Ok(Snapshot { maps, places, cursor: Cursor::default() })
        })
        .await
    }

    async fn changes(&self, since: Cursor, _limit: usize) -> Result<Changes> {
        // one process owns the directory: nothing changes behind the engine's back
        Ok(Changes { events: Vec::new(), places: Vec::new(), cursor: since, more: false })
    }

    async fn create_map(
        &self,
        name: &str,
        created_ms: i64,
        fingerprint: &str,
        fingerprint_id: &str,
        keep_geometry: bool,
    ) -> Result<MapRecord> {
        let (name, fp, id) = (name.to_string(), fingerprint.to_string(), fingerprint_id.to_string());
        blocking(self, move |s| s.create_map(&name, created_ms, &fp, &id, keep_geometry)).await
    }

    async fn delete_map(&self, map: &MapRecord) -> Result<u64> {
        let map = map.clone();
        blocking(self, move |s| s.delete_map(&map)).await
    }

    async fn insert_places(&self, map: &MapRecord, created_ms: i64, places: Vec<NewPlace>) -> Result<Inserted> {
        let map = map.clone();
        blocking(self, move |s| s.insert_places(&map, created_ms, places)).await
    }

    async fn has_session_sequence(&self, map: &MapRecord, session: &str, sequence: u64) -> Result<bool> {
        let (map, session) = (map.clone(), session.to_string());
        blocking(self, move |s| s.has_session_sequence(&map, &session, sequence)).await
    }

    async fn place(&self, id: u64) -> Result<Option<PlaceRecord>> {
        blocking(self, move |s| s.place(id)).await
    }

    async fn geometry(&self, id: u64) -> Result<Option<Vec<u8>>> {
        blocking(self, move |s| s.geometry(id)).await
    }

    async fn list_places(&self, map: &MapRecord, cursor: u64, limit: usize) -> Result<Vec<PlaceRecord>> {
        let map = map.clone();
        blocking(self, move |s| s.list_places(&map, cursor, limit)).await
    }

    async fn delete_place(&self, p: &PlaceRecord) -> Result<()> {
        let p = p.clone();
        blocking(self, move |s| s.delete_place(&p)).await
    }

    async fn ping(&self) -> Result<()> {
        Ok(())
    }

    async fn size_bytes(&self) -> Option<u64> {
        blocking(self, |s| s.db.size_on_disk().map_err(st)).await.ok()
    }

    async fn flush(&self) -> Result<()> {
        blocking(self, |s| s.flush()).await
    }
}

fn tx<T, E: Into<Error>>(r: std::result::Result<T, TransactionError<E>>) -> Result<T> {
    match r {
        Ok(v) => Ok(v),
        Err(TransactionError::Abort(e)) => Err(e.into()),
        Err(TransactionError::Storage(e)) => Err(st(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::PlaceMeta;

    fn place(session: &str, seq: u64) -> NewPlace {
        let mut pose = [0f64; 16];
        for i in 0..4 {
            pose[i * 5] = 1.0;
        }
        NewPlace {
            meta: PlaceMeta { session: session.into(), vehicle: "v".into(), sequence: seq, timestamp_ms: 0, pose },
            descriptor: vec![0.5; 256],
            geometry: None,
        }
    }

    #[test]
    fn insert_list_delete_and_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let s = SledStore::open(dir.path()).unwrap();
        let m = s.create_map("town", 1, "fp", "id", true).unwrap();
        assert!(matches!(s.create_map("town", 1, "fp", "id", true), Err(Error::AlreadyExists { .. })));
        let ins = s.insert_places(&m, 5, (0..10).map(|i| place("a", i)).collect()).unwrap();
        assert_eq!(ins.ids.iter().flatten().count(), 10);
        let again = s.insert_places(&m, 5, vec![place("a", 3), place("b", 3), place("b", 3)]).unwrap();
        assert_eq!(again.ids[0], None);
        assert!(again.ids[1].is_some());
        assert_eq!(again.ids[2], None, "a repeat within one batch is stored once");
        let page = s.list_places(&m, 0, 4).unwrap();
        assert_eq!(page.iter().map(|p| p.id).collect::<Vec<_>>(), vec![1, 2, 3, 4]);
        let next = s.list_places(&m, 4, 100).unwrap();
        assert_eq!(next.len(), 7);
        s.delete_place(&page[0]).unwrap();
        drop(s);
        let s = SledStore::open(dir.path()).unwrap();
        let m = s.maps().unwrap().pop().unwrap();
        assert_eq!(s.all_places(&m).unwrap().len(), 10);
        assert_eq!(s.delete_map(&m).unwrap(), 10);
        assert!(s.maps().unwrap().is_empty());
    }

    #[test]
    fn newer_schema_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        {
            let s = SledStore::open(dir.path()).unwrap();
            s.meta.insert("schema_version", &99u32.to_be_bytes()).unwrap();
            s.flush().unwrap();
        }
        let e = SledStore::open(dir.path()).err().unwrap().to_string();
        assert!(e.contains("newer overlapd") && e.contains("schema 99"), "{e}");
    }
}
