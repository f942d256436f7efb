//! The engine: maps, places and localization; the one place where the rules live. The gRPC and
//! REST adapters only validate shapes, call these methods and convert the replies.
//!
//! Writes go to the durable [`Store`] first (acknowledged once durable), then to the in-memory
//! [`Index`] of their map, which is rebuilt from the store at open. With a shared store
//! (PostgreSQL) other nodes write too: the engine then applies every change, its own included,
//! from the store's change feed ([`Engine::catch_up`]), woken by notifications and a poll, so
//! each node's index follows the database in commit order. Scans are described on a
//! bounded inference pool outside the async runtime; when its queue is full, callers get
//! [`Error::ResourceExhausted`] instead of memory growing.

mod follow;
mod infer;
mod ingest;
mod localize;
mod validate;
mod view;

use follow::{follow, push_places, FEED_PAGE};
use infer::{inference_worker, prepare_scan, Job};
pub use infer::{lower_thread_priority, MIN_RANGE_PIXELS};
pub use ingest::{ScanIngest, StreamSlot};
pub use validate::{validate_descriptor, validate_map_name, validate_pose, DESCRIPTOR_NORM_TOLERANCE};

pub use localize::{g2o_edges, Closure, ClosureOptions, ClosureParams, ClosureStats, Localized, PoseCheck};

use crate::error::{Error, Result};
use crate::index::{Filter, Index};
use crate::model::{Descriptor, Model, Workspace, DESC_DIM, MAX_BATCH};
use crate::scan::{self, DecodeLimits, RangeImage, ScanFormat};
use crate::store::{Changes, Cursor, Event, MapRecord, NewPlace, PlaceMeta, PlaceRecord, Store, StoreSpec};
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

/// Places per page when a listing does not say.
pub const DEFAULT_PAGE: usize = 100;

/// The most candidates a localize returns.
pub const MAX_K: usize = 1000;

/// How the engine is set up.
pub struct EngineConfig {
    pub store: StoreSpec,
    /// Without a model, scan endpoints answer FAILED_PRECONDITION; descriptor paths still work.
    pub model: Option<Model>,
    /// Scans admitted at once (being decoded, waiting for or in inference); a scan request
    /// beyond this is refused (RESOURCE_EXHAUSTED) before any work on it, and an upload stream
    /// waits for room.
    pub queue_capacity: usize,
    pub limits: DecodeLimits,
    /// Bytes of raw scans held at once by all requests and streams together.
    pub inflight_bytes: usize,
    /// An upload stream with no message for this long is closed.
    pub stream_idle: Duration,
    /// Upload streams open at once; one more is refused (RESOURCE_EXHAUSTED) before it is read.
    pub max_streams: usize,
    /// Threads of the search pool (0: one per core), apart from inference's.
    pub search_threads: usize,
    /// How places keep geometry and how poses are estimated and verified.
    pub pose: crate::pose::PoseParams,
    /// The best candidates (by descriptor distance) registered when a pose is asked for.
    pub pose_candidates: usize,
    /// Places whose prepared geometry (points, normals, voxel hashes; about 1 MB each) is kept in memory.
    pub geometry_cache: usize,
}

/// A candidate place of a localization.
#[derive(Clone, Debug)]
pub struct Candidate {
    pub place_id: u64,
    /// L2 distance (not squared).
    pub distance: f32,
    pub meta: PlaceMeta,
    /// The pose stage's answer for this candidate, when a pose was asked for.
    pub pose: Option<PoseCheck>,
}

/// Restrictions on the candidates.
#[derive(Clone, Debug, Default)]
pub struct LocalizeOptions {
    pub k: Option<usize>,
    pub prior: Option<Prior>,
    pub exclude_session: Option<String>,
    pub loop_exclusion: Option<LoopExclusion>,
    /// Estimate and verify the query's pose against the best candidates' geometry.
    pub pose: bool,
}

/// Only places within `radius_m` of (x, y) in the map frame (planar distance).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prior {
    pub x: f64,
    pub y: f64,
    pub radius_m: f64,
}

impl Prior {
    /// Whether a stored pose (4x4 row-major) lies within the radius, horizontally.
    pub fn admits(&self, pose: &[f64; 16]) -> bool {
        let d2 = (pose[3] - self.x).powi(2) + (pose[7] - self.y).powi(2);
        // not farther (stored poses are finite; a NaN would not be refused)
        d2.partial_cmp(&(self.radius_m * self.radius_m)) != Some(std::cmp::Ordering::Greater)
    }
}

/// Loop-closure mode: never the query's own session within `within` sequence numbers.
#[derive(Clone, Debug, PartialEq)]
pub struct LoopExclusion {
    pub session: String,
    pub sequence: u64,
    pub within: u64,
}

/// A map's in-memory state: its record, descriptors and the metadata filters need.
struct MapState {
    rec: MapRecord,
    index: Index,
    rows: Vec<(u64, PlaceMeta)>,
    row_of: HashMap<u64, usize>,
}

impl MapState {
    fn new(rec: MapRecord) -> MapState {
        MapState { rec, index: Index::new(), rows: Vec::new(), row_of: HashMap::new() }
    }

    /// Adds a place unless the map holds it already.
    fn push(&mut self, p: &PlaceRecord) {
        if self.row_of.contains_key(&p.id) {
            return;
        }
        let row = self.index.push(&p.descriptor);
        self.rows.push((p.id, p.meta.clone()));
        self.row_of.insert(p.id, row);
    }

    fn remove(&mut self, id: u64) {
        if let Some(row) = self.row_of.remove(&id) {
            self.index.swap_remove(row);
            self.rows.swap_remove(row);
            if row < self.rows.len() {
                self.row_of.insert(self.rows[row].0, row);
            }
        }
    }
}

/// The engine's own metrics (prometheus-client types; `api::metrics` registers them).
pub struct EngineStats {
    pub inference_scans: Counter,
    pub inference_seconds: Counter<f64, std::sync::atomic::AtomicU64>,
    /// Images per inference batch, and the seconds each batch took.
    pub batch_size: Histogram,
    pub batch_seconds: Histogram,
    pub rejected_busy: Counter,
    /// Catch-ups from a shared store's change feed, places they brought in, failures.
    pub feed_catch_ups: Counter,
    pub feed_places: Counter,
    pub feed_errors: Counter,
}

impl Default for EngineStats {
    fn default() -> Self {
        EngineStats {
            inference_scans: Counter::default(),
            inference_seconds: Counter::default(),
            batch_size: Histogram::new([1.0, 2.0, 4.0, 8.0, 12.0, 16.0]),
            batch_seconds: Histogram::new(exponential_buckets(0.005, 2.0, 10)),
            rejected_busy: Counter::default(),
            feed_catch_ups: Counter::default(),
            feed_places: Counter::default(),
            feed_errors: Counter::default(),
        }
    }
}

/// The engine shared by both APIs.
pub struct Engine {
    store: Arc<dyn Store>,
    /// Where this node is in the change feed of a shared store; held while applying.
    feed: tokio::sync::Mutex<Cursor>,
    /// Whether the last catch-up reached the store.
    feed_ok: AtomicBool,
    maps: RwLock<HashMap<String, MapState>>,
    model: Option<Arc<Model>>,
    queue: Option<SyncSender<Job>>,
    limits: DecodeLimits,
    pub stats: Arc<EngineStats>,
    /// Serializes writes to an owned store so store order and index order agree.
    write: tokio::sync::Mutex<()>,
    /// Admission: scans in flight, and KiB of raw scan bytes held.
    scan_slots: Arc<tokio::sync::Semaphore>,
    byte_slots: Arc<tokio::sync::Semaphore>,
    inflight_kib: u32,
    stream_idle: Duration,
    stream_slots: Arc<tokio::sync::Semaphore>,
    queue_capacity: usize,
    /// Exact search runs here, off the async runtime and apart from inference's rayon pool.
    search_pool: rayon::ThreadPool,
    pose: crate::pose::PoseParams,
    pose_candidates: usize,
    /// Prepared geometry of recently registered places, by place id.
    geometry_cache: std::sync::Mutex<lru::LruCache<u64, Arc<crate::pose::Place>>>,
}

/// A scan admitted before any work on it: a slot until it is described, and its raw bytes'
/// share of the byte budget until it is projected.
pub struct Admitted {
    _scan: tokio::sync::OwnedSemaphorePermit,
    bytes: Option<tokio::sync::OwnedSemaphorePermit>,
}

impl Engine {
    /// Opens the store, rebuilds every map's index, starts the inference worker and, for a
    /// shared store, the task that follows its change feed.
    pub async fn open(cfg: EngineConfig) -> Result<Arc<Engine>> {
        let t = Instant::now();
        let store = cfg.store.open().await?;
        let snap = store.load().await?;
        let mut maps: HashMap<String, MapState> =
            snap.maps.into_iter().map(|rec| (rec.name.clone(), MapState::new(rec))).collect();
        let places = snap.places.len();
        push_places(&mut maps, &snap.places);
        drop(snap.places);
        tracing::info!(store = %store.describe(), maps = maps.len(), places, ms = t.elapsed().as_millis() as u64, "store opened, index rebuilt");
        let stats = Arc::new(EngineStats::default());
        let model = cfg.model.map(Arc::new);
        let queue = model.as_ref().map(|m| {
            // admission keeps at most queue_capacity images in flight: the channel never fills
            let (tx, rx) = sync_channel::<Job>(cfg.queue_capacity.max(1));
            let (m, s) = (m.clone(), stats.clone());
            std::thread::Builder::new()
                .name("overlapd-inference".into())
                .spawn(move || {
                    lower_thread_priority();
                    inference_worker(m, rx, s)
                })
                .expect("spawn inference worker");
            tx
        });
        let inflight_kib = u32::try_from(cfg.inflight_bytes.div_ceil(1024).max(1)).unwrap_or(u32::MAX);
        let search_pool = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.search_threads)
            .thread_name(|i| format!("overlapd-search-{i}"))
            .build()
            .map_err(|e| Error::Internal(format!("search pool: {e}")))?;
        let engine = Arc::new(Engine {
            feed: tokio::sync::Mutex::new(snap.cursor),
            feed_ok: AtomicBool::new(true),
            store,
            maps: RwLock::new(maps),
            model,
            queue,
            limits: cfg.limits,
            stats,
            write: tokio::sync::Mutex::new(()),
            scan_slots: Arc::new(tokio::sync::Semaphore::new(cfg.queue_capacity.max(1))),
            byte_slots: Arc::new(tokio::sync::Semaphore::new(inflight_kib as usize)),
            inflight_kib,
            stream_idle: cfg.stream_idle,
            stream_slots: Arc::new(tokio::sync::Semaphore::new(cfg.max_streams.max(1))),
            queue_capacity: cfg.queue_capacity.max(1),
            search_pool,
            pose: cfg.pose,
            pose_candidates: cfg.pose_candidates.max(1),
            geometry_cache: std::sync::Mutex::new(lru::LruCache::new(
                std::num::NonZeroUsize::new(cfg.geometry_cache.max(1)).unwrap(),
            )),
        });
        if engine.store.shared() {
            tokio::spawn(follow(Arc::downgrade(&engine)));
        }
        Ok(engine)
    }

    /// The store, as logs and `/readyz` name it.
    pub fn store_name(&self) -> String {
        self.store.describe()
    }

    /// Whether the store answers (within a second); the error says why not.
    pub async fn ready(&self) -> Result<()> {
        match tokio::time::timeout(Duration::from_secs(1), self.store.ping()).await {
            Ok(r) => r,
            Err(_) => Err(Error::Unavailable(format!("{}: no answer within 1 s", self.store.describe()))),
        }
    }

    /// Applies what a shared store's change feed holds after this node's cursor. Runs after
    /// each of this node's writes (so a node reads its own writes) and whenever the store
    /// announces a change; one catch-up at a time, so changes apply in commit order.
    pub async fn catch_up(&self) -> Result<()> {
        let mut cursor = self.feed.lock().await;
        loop {
            let ch = match self.store.changes(*cursor, FEED_PAGE).await {
                Ok(ch) => ch,
                Err(e) => {
                    self.feed_ok.store(false, Ordering::Relaxed);
                    self.stats.feed_errors.inc();
                    return Err(e);
                }
            };
            self.feed_ok.store(true, Ordering::Relaxed);
            let more = ch.more;
            *cursor = ch.cursor;
            self.apply(ch);
            if !more {
                return Ok(());
            }
        }
    }

    fn apply(&self, ch: Changes) {
        if ch.events.is_empty() && ch.places.is_empty() {
            return;
        }
        self.stats.feed_catch_ups.inc();
        self.stats.feed_places.inc_by(ch.places.len() as u64);
        let mut maps = self.maps.write().unwrap();
        for ev in ch.events {
            match ev {
                Event::MapCreated(rec) => {
                    maps.entry(rec.name.clone()).or_insert_with(|| MapState::new(rec));
                }
                Event::MapDeleted { map_id } => maps.retain(|_, m| m.rec.id != map_id),
                Event::PlaceDeleted { map_id, place_id } => {
                    if let Some(st) = maps.values_mut().find(|m| m.rec.id == map_id) {
                        st.remove(place_id);
                    }
                }
            }
        }
        push_places(&mut maps, &ch.places);
    }

    /// After a committed write to a shared store: bring the index up to it. The write is
    /// acknowledged either way; if the feed fails now, the follower task applies it later.
    async fn after_shared_write(&self) {
        if let Err(e) = self.catch_up().await {
            tracing::warn!(error = %e, "a committed write is not in this node's index yet; the follower will apply it");
        }
    }

    /// The model's fingerprint, when weights are loaded.
    pub fn model_fingerprint(&self) -> Option<(String, String)> {
        self.model.as_ref().map(|m| (m.fingerprint.canonical(), m.fingerprint.id()))
    }

    /// Whether scans can be described.
    pub fn has_model(&self) -> bool {
        self.model.is_some()
    }

    fn map_record(&self, name: &str) -> Result<MapRecord> {
        self.maps
            .read()
            .unwrap()
            .get(name)
            .map(|m| m.rec.clone())
            .ok_or_else(|| Error::NotFound { what: format!("map {}", crate::error::shown(name)) })
    }

    /// Creates a map with a fingerprint (empty: the server's model's).
    pub async fn create_map(&self, name: &str, fingerprint: &str, keep_geometry: bool) -> Result<(MapRecord, u64)> {
        validate_map_name(name)?;
        let (fp, id) = if fingerprint.is_empty() {
            self.model_fingerprint().ok_or_else(|| {
                Error::FailedPrecondition(
                    "no fingerprint given and the server has no model; pass one or start the server with a model (not --weights none)"
                        .into(),
                )
            })?
        } else {
            let id = crate::model::fingerprint::id_of(fingerprint);
            (fingerprint.to_string(), id)
        };
        if self.store.shared() {
            let rec = self.store.create_map(name, crate::clock::now_ms(), &fp, &id, keep_geometry).await?;
            self.after_shared_write().await;
            return Ok((rec, 0));
        }
        let _w = self.write.lock().await;
        let rec = self.store.create_map(name, crate::clock::now_ms(), &fp, &id, keep_geometry).await?;
        self.maps.write().unwrap().insert(name.into(), MapState::new(rec.clone()));
        Ok((rec, 0))
    }

    /// A map and its place count.
    pub fn get_map(&self, name: &str) -> Result<(MapRecord, u64)> {
        let maps = self.maps.read().unwrap();
        let m = maps.get(name).ok_or_else(|| Error::NotFound { what: format!("map {}", crate::error::shown(name)) })?;
        Ok((m.rec.clone(), m.rows.len() as u64))
    }

    /// Every map with its place count, by name.
    pub fn list_maps(&self) -> Vec<(MapRecord, u64)> {
        let maps = self.maps.read().unwrap();
        let mut v: Vec<_> = maps.values().map(|m| (m.rec.clone(), m.rows.len() as u64)).collect();
        v.sort_by(|a, b| a.0.name.cmp(&b.0.name));
        v
    }

    /// Deletes a map and its places.
    pub async fn delete_map(&self, name: &str) -> Result<u64> {
        let _w = self.write.lock().await;
        let rec = self.map_record(name)?;
        let n = self.store.delete_map(&rec).await?;
        if self.store.shared() {
            drop(_w);
            self.after_shared_write().await;
        } else {
            self.maps.write().unwrap().remove(name);
        }
        Ok(n)
    }

    fn check_fingerprint(&self, map: &MapRecord, found: &str) -> Result<()> {
        if !found.is_empty() && found != map.fingerprint && found != map.fingerprint_id {
            return Err(Error::FingerprintMismatch {
                map: map.name.clone(),
                expected: map.fingerprint.clone(),
                found: found.into(),
            });
        }
        Ok(())
    }

    /// Adds places with descriptors computed elsewhere; all or nothing. Places whose (session,
    /// sequence) the map already holds are skipped (None in the result).
    pub async fn add_descriptors(
        &self,
        map: &str,
        fingerprint: &str,
        entries: Vec<(PlaceMeta, Vec<f32>, Option<Vec<u8>>)>,
    ) -> Result<Vec<Option<u64>>> {
        let rec = self.map_record(map)?;
        self.check_fingerprint(&rec, fingerprint)?;
        let (keep, params) = (rec.keep_geometry, self.pose.geometry);
        // the clouds are downsampled and their normals fitted off the async runtime
        let places = tokio::task::spawn_blocking(move || {
            let mut places = Vec::with_capacity(entries.len());
            for (i, (meta, d, cloud)) in entries.into_iter().enumerate() {
                let what = format!("entry {i}");
                validate_descriptor(&what, &d)?;
                validate_pose(&what, &meta.pose)?;
                let geometry = match cloud {
                    Some(c) if keep => Some(
                        crate::pose::Geometry::from_xyz_bytes(&format!("{what} cloud"), &c, &params)?
                            .with_normals()
                            .encode(),
                    ),
                    _ => None,
                };
                places.push(NewPlace { meta, descriptor: d, geometry });
            }
            Ok::<_, Error>(places)
        })
        .await
        .map_err(|e| Error::Internal(format!("descriptor upload task: {e}")))??;
        self.insert(&rec, places).await
    }

    async fn insert(&self, rec: &MapRecord, places: Vec<NewPlace>) -> Result<Vec<Option<u64>>> {
        if self.store.shared() {
            // the database refuses a deleted map (foreign key) and repeats (unique key)
            let ins = self.store.insert_places(rec, crate::clock::now_ms(), places).await?;
            self.after_shared_write().await;
            return Ok(ins.ids);
        }
        let _w = self.write.lock().await;
        // the map may have been deleted meanwhile
        if !self.maps.read().unwrap().contains_key(&rec.name) {
            return Err(Error::NotFound { what: format!("map {}", rec.name) });
        }
        let ins = self.store.insert_places(rec, crate::clock::now_ms(), places).await?;
        let mut maps = self.maps.write().unwrap();
        if let Some(st) = maps.get_mut(&rec.name) {
            for p in &ins.records {
                st.push(p);
            }
        }
        Ok(ins.ids)
    }

    fn require_model(&self) -> Result<&Arc<Model>> {
        self.model.as_ref().ok_or_else(|| {
            Error::FailedPrecondition("this server has no model: scans cannot be described; restart it without --weights none (the shipped model) or with --weights FILE, or send descriptors".into())
        })
    }

    /// Describes images on the inference worker (callers were admitted first).
    async fn describe(&self, images: Vec<RangeImage>) -> Result<Vec<Descriptor>> {
        self.require_model()?;
        let queue = self.queue.as_ref().expect("a model has a queue");
        let (tx, rx) = tokio::sync::oneshot::channel();
        match queue.try_send((images, tx)) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) => {
                self.stats.rejected_busy.inc();
                return Err(Error::ResourceExhausted("inference queue is full; retry later".into()));
            }
            Err(TrySendError::Disconnected(_)) => return Err(Error::Internal("inference worker stopped".into())),
        }
        rx.await.map_err(|_| Error::Internal("inference worker dropped a job".into()))?
    }

    /// Stores described scans.
    async fn add_described(
        &self,
        map: &str,
        metas: Vec<PlaceMeta>,
        descriptors: Vec<Descriptor>,
        geometry: Vec<Option<Vec<u8>>>,
    ) -> Result<Vec<Option<u64>>> {
        let rec = self.map_record(map)?;
        let (fp, _) = self.model_fingerprint().expect("described with a model");
        self.check_fingerprint(&rec, &fp)?;
        for (i, m) in metas.iter().enumerate() {
            validate_pose(&format!("scan {i}"), &m.pose)?;
        }
        self.insert(
            &rec,
            metas
                .into_iter()
                .zip(descriptors)
                .zip(geometry)
                .map(|((meta, d), geometry)| NewPlace { meta, descriptor: d.to_vec(), geometry })
                .collect(),
        )
        .await
    }

    /// Checks a map exists and would accept this server's scans (before any inference).
    pub fn check_scan_map(&self, map: &str) -> Result<()> {
        let rec = self.map_record(map)?;
        self.require_model()?;
        let (fp, _) = self.model_fingerprint().unwrap();
        self.check_fingerprint(&rec, &fp)
    }

    /// Whether the map already holds this (session, sequence): uploads skip those before inference.
    pub async fn already_stored(&self, map: &str, session: &str, sequence: u64) -> Result<bool> {
        let rec = self.map_record(map)?;
        self.store.has_session_sequence(&rec, session, sequence).await
    }

    /// Validates localize options.
    pub fn validate_options(opts: &LocalizeOptions) -> Result<usize> {
        let k = opts.k.unwrap_or(10);
        if k == 0 || k > MAX_K {
            return Err(Error::invalid("k", format!("must be 1..={MAX_K}, got {k}")));
        }
        if let Some(Prior { x, y, radius_m: r }) = opts.prior {
            if !(x.is_finite() && y.is_finite()) {
                return Err(Error::invalid(
                    "prior",
                    format!("x and y must be finite numbers of metres, got ({x}, {y})"),
                ));
            }
            if !r.is_finite() || r < 0.0 {
                return Err(Error::invalid(
                    "prior",
                    format!("radius must be a non-negative number of metres, got {r}"),
                ));
            }
        }
        Ok(k)
    }

    /// The k nearest places of a map to a descriptor, with the filters applied; the search runs
    /// on the search pool, off the async runtime.
    pub async fn localize_descriptor(
        self: &Arc<Self>,
        map: &str,
        d: Vec<f32>,
        fingerprint: String,
        opts: LocalizeOptions,
    ) -> Result<Localized> {
        if opts.pose {
            return Err(Error::invalid(
                "pose",
                "a pose is estimated from the scan's geometry: send the scan itself (a descriptor query carries none)",
            ));
        }
        Ok(Localized { candidates: self.nearest(map, d, fingerprint, opts).await?, estimate: None })
    }

    async fn nearest(
        self: &Arc<Self>,
        map: &str,
        d: Vec<f32>,
        fingerprint: String,
        opts: LocalizeOptions,
    ) -> Result<Vec<Candidate>> {
        let (e, map) = (self.clone(), map.to_string());
        tokio::task::spawn_blocking(move || e.search_pool.install(|| e.search(&map, &d, &fingerprint, &opts)))
            .await
            .map_err(|e| Error::Internal(format!("search task: {e}")))?
    }

    fn search(&self, map: &str, d: &[f32], fingerprint: &str, opts: &LocalizeOptions) -> Result<Vec<Candidate>> {
        let k = Self::validate_options(opts)?;
        validate_descriptor("query", d)?;
        let maps = self.maps.read().unwrap();
        let st = maps.get(map).ok_or_else(|| Error::NotFound { what: format!("map {}", crate::error::shown(map)) })?;
        self.check_fingerprint(&st.rec, fingerprint)?;
        let rows = &st.rows;
        let keep = |r: usize| -> bool {
            let m = &rows[r].1;
            if opts.prior.is_some_and(|p| !p.admits(&m.pose)) {
                return false;
            }
            if opts.exclude_session.as_deref().is_some_and(|s| !s.is_empty() && s == m.session) {
                return false;
            }
            if let Some(l) = &opts.loop_exclusion {
                if l.session == m.session && m.sequence.abs_diff(l.sequence) <= l.within {
                    return false;
                }
            }
            true
        };
        let filtered = opts.prior.is_some() || opts.exclude_session.is_some() || opts.loop_exclusion.is_some();
        let filter = Filter { rows: None, keep: if filtered { Some(&keep) } else { None } };
        let hits = st.index.search(d, k, &filter);
        Ok(hits
            .into_iter()
            .map(|h| Candidate {
                place_id: rows[h.row].0,
                distance: h.dist2.max(0.0).sqrt(),
                meta: rows[h.row].1.clone(),
                pose: None,
            })
            .collect())
    }

    /// Localizes a scan: admitted (or refused) before it is decoded, here or, when the
    /// transport admitted it before reading it (`pre`), there.
    pub async fn localize_scan(
        self: &Arc<Self>,
        map: &str,
        bytes: Vec<u8>,
        opts: &LocalizeOptions,
        pre: Option<Admitted>,
    ) -> Result<Localized> {
        Self::validate_options(opts)?;
        self.check_scan_map(map)?;
        let mut admitted = match pre {
            Some(a) => a,
            None => self.try_admit(bytes.len())?,
        };
        let (img, geometry) = self.prepare("scan".into(), bytes, opts.pose).await?;
        admitted.bytes = None;
        let d = self.describe(vec![img]).await?;
        drop(admitted);
        let candidates = self.nearest(map, d[0].to_vec(), String::new(), opts.clone()).await?;
        match geometry {
            Some(g) => self.estimate_poses(g, candidates).await,
            None => Ok(Localized { candidates, estimate: None }),
        }
    }

    fn kib(len: usize) -> u32 {
        u32::try_from(len.div_ceil(1024).max(1)).unwrap_or(u32::MAX)
    }

    fn busy(&self) -> Error {
        self.stats.rejected_busy.inc();
        Error::ResourceExhausted("the server is busy with other scans (inference queue full); retry later".into())
    }

    /// Admits a scan of `len` bytes now, or refuses it (RESOURCE_EXHAUSTED) before any work.
    pub fn try_admit(&self, len: usize) -> Result<Admitted> {
        let kib = Self::kib(len).min(self.inflight_kib);
        let scan = self.scan_slots.clone().try_acquire_owned().map_err(|_| self.busy())?;
        let bytes = self.byte_slots.clone().try_acquire_many_owned(kib).map_err(|_| self.busy())?;
        Ok(Admitted { _scan: scan, bytes: Some(bytes) })
    }

    /// Admits a scan, waiting for room up to the stream idle time (uploads: back-pressure).
    pub async fn admit(&self, len: usize) -> Result<Admitted> {
        let kib = Self::kib(len).min(self.inflight_kib);
        let wait = async {
            let scan = self.scan_slots.clone().acquire_owned().await;
            let bytes = self.byte_slots.clone().acquire_many_owned(kib).await;
            (scan, bytes)
        };
        match tokio::time::timeout(self.stream_idle, wait).await {
            Ok((Ok(scan), Ok(bytes))) => Ok(Admitted { _scan: scan, bytes: Some(bytes) }),
            Ok(_) => Err(Error::Internal("admission closed".into())),
            Err(_) => Err(self.busy()),
        }
    }

    /// Decodes and projects a scan on the blocking pool (the raw bytes are dropped there), and
    /// with `geometry` downsamples it for registration.
    async fn prepare(
        &self,
        name: String,
        bytes: Vec<u8>,
        geometry: bool,
    ) -> Result<(RangeImage, Option<crate::pose::Geometry>)> {
        let model = self.require_model()?.clone();
        let limits = self.limits.clone();
        let params = geometry.then_some(self.pose.geometry);
        tokio::task::spawn_blocking(move || prepare_scan(&model, &limits, &name, &bytes, params.as_ref()))
            .await
            .map_err(|e| Error::Internal(format!("scan decoding task: {e}")))?
    }

    /// A scan's geometry as the store keeps it (its normals fitted, encoded), off the async runtime.
    async fn stored_geometry(&self, g: crate::pose::Geometry) -> Result<Vec<u8>> {
        tokio::task::spawn_blocking(move || g.with_normals().encode())
            .await
            .map_err(|e| Error::Internal(format!("geometry task: {e}")))
    }

    /// Opens an upload stream, or refuses it when --max-streams are open: a stream holds up to
    /// a few times the largest message while it is read, so their number bounds memory.
    pub fn open_stream(&self) -> Result<StreamSlot> {
        self.stream_slots.clone().try_acquire_owned().map(StreamSlot).map_err(|_| {
            self.stats.rejected_busy.inc();
            Error::ResourceExhausted(
                "the server has as many upload streams open as it takes (--max-streams); retry later".into(),
            )
        })
    }

    /// Scans admitted now (decoding, waiting for or in inference), and the most there may be.
    pub fn scans_in_flight(&self) -> (usize, usize) {
        let cap = self.queue_capacity;
        (cap.saturating_sub(self.scan_slots.available_permits()), cap)
    }

    /// The store's size on disk, when it can tell.
    pub async fn store_bytes(&self) -> Option<u64> {
        self.store.size_bytes().await
    }

    /// How long an upload stream may stay silent.
    pub fn stream_idle(&self) -> Duration {
        self.stream_idle
    }

    /// Starts adding scans to a map (one map per ingest); `wait` makes a full server wait for
    /// room (streams) instead of refusing (single requests).
    pub fn begin_scans(self: &Arc<Self>, map: &str, wait: bool) -> Result<ScanIngest> {
        self.check_scan_map(map)?;
        Ok(ScanIngest {
            _stream: None,
            engine: self.clone(),
            map: map.to_string(),
            wait,
            pending: Vec::new(),
            ids: Vec::new(),
            skipped: 0,
        })
    }

    /// A place by id.
    pub async fn get_place(&self, id: u64) -> Result<(String, PlaceRecord)> {
        let p = self.store.place(id).await?.ok_or_else(|| Error::NotFound { what: format!("place {id}") })?;
        let maps = self.maps.read().unwrap();
        let name = maps.values().find(|m| m.rec.id == p.map_id).map(|m| m.rec.name.clone()).unwrap_or_default();
        Ok((name, p))
    }

    /// A page of places after `cursor`; returns the page and the next cursor (0: no more).
    pub async fn list_places(&self, map: &str, cursor: u64, limit: Option<usize>) -> Result<(Vec<PlaceRecord>, u64)> {
        let limit = limit.unwrap_or(DEFAULT_PAGE);
        if limit == 0 || limit > 1000 {
            return Err(Error::invalid("limit", format!("must be 1..=1000, got {limit}")));
        }
        let rec = self.map_record(map)?;
        let page = self.store.list_places(&rec, cursor, limit + 1).await?;
        let more = page.len() > limit;
        let page: Vec<_> = page.into_iter().take(limit).collect();
        let next = if more { page.last().map_or(0, |p| p.id) } else { 0 };
        Ok((page, next))
    }

    /// Deletes a place.
    pub async fn delete_place(&self, id: u64) -> Result<()> {
        let _w = self.write.lock().await;
        let p = self.store.place(id).await?.ok_or_else(|| Error::NotFound { what: format!("place {id}") })?;
        self.store.delete_place(&p).await?;
        self.forget_geometry(id);
        if self.store.shared() {
            drop(_w);
            self.after_shared_write().await;
            return Ok(());
        }
        let mut maps = self.maps.write().unwrap();
        if let Some(st) = maps.values_mut().find(|m| m.rec.id == p.map_id) {
            st.remove(id);
        }
        Ok(())
    }

    /// Places per map, for /metrics.
    pub fn places_per_map(&self) -> Vec<(String, u64)> {
        self.list_maps().into_iter().map(|(m, n)| (m.name, n)).collect()
    }

    /// Whether the last catch-up of a shared store's feed reached it (always true for sled);
    /// `/readyz` shows it as `following`.
    pub fn feed_ok(&self) -> bool {
        self.feed_ok.load(Ordering::Relaxed)
    }

    /// Flushes the store (shutdown).
    pub async fn flush(&self) -> Result<()> {
        self.store.flush().await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validation_messages() {
        assert!(validate_map_name("town_1-a").is_ok());
        assert!(validate_map_name("Town").unwrap_err().to_string().contains("[a-z0-9_-]"));
        assert!(validate_map_name("").is_err());
        assert!(validate_descriptor("d", &[0.0; 256]).unwrap_err().to_string().contains("all zeros"));
        assert!(validate_descriptor("d", &[1.0; 255]).unwrap_err().to_string().contains("255 values"));
        let mut nan = vec![1.0; 256];
        nan[3] = f32::NAN;
        assert!(validate_descriptor("d", &nan).unwrap_err().to_string().contains("value 3"));
        let mut id = [0f64; 16];
        for i in 0..4 {
            id[i * 5] = 1.0;
        }
        assert!(validate_pose("p", &id).is_ok());
        let mut scaled = id;
        scaled[0] = 2.0;
        assert!(validate_pose("p", &scaled).unwrap_err().to_string().contains("not rigid"));
        let mut mirror = id;
        mirror[0] = -1.0;
        assert!(validate_pose("p", &mirror).unwrap_err().to_string().contains("determinant"));
        assert!(Engine::validate_options(&LocalizeOptions { k: Some(0), ..Default::default() }).is_err());
        assert!(Engine::validate_options(&LocalizeOptions { k: Some(1001), ..Default::default() }).is_err());
        assert!(Engine::validate_options(&LocalizeOptions {
            prior: Some(Prior { x: 0.0, y: 0.0, radius_m: -1.0 }),
            ..Default::default()
        })
        .is_err());
    }
}
