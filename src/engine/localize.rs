//! The pose stage of a localize (registration of the query against its best candidates' stored
//! geometry), and loop-closure constraints between a map's places, from the same machinery.

use super::{Candidate, Engine};
use crate::error::{Error, Result};
use crate::index::Filter;
use crate::model::DESC_DIM;
use crate::pose::{self, Geometry, Place, Query, Registration};
use rayon::prelude::*;
use std::sync::Arc;

/// The pose stage's answer for one candidate.
#[derive(Clone, Debug)]
pub struct PoseCheck {
    /// The query's sensor pose in the map frame (the place's pose times the relative pose),
    /// when the candidate was registered.
    pub map_pose: Option<[f64; 16]>,
    pub registration: Option<Registration>,
    pub verified: bool,
    /// Why the candidate is not verified, or was not registered.
    pub reason: Option<String>,
}

impl PoseCheck {
    fn not_registered(reason: String) -> PoseCheck {
        PoseCheck { map_pose: None, registration: None, verified: false, reason: Some(reason) }
    }
}

/// A localize's answer: candidates (verified ones first when a pose was asked for) and, among
/// them, the pose estimate.
#[derive(Clone, Debug)]
pub struct Localized {
    pub candidates: Vec<Candidate>,
    /// Index into `candidates` of the estimate: the first verified candidate, else the
    /// registered one that fits best; None when none could be registered.
    pub estimate: Option<usize>,
}

impl Localized {
    pub fn estimate(&self) -> Option<&Candidate> {
        self.estimate.map(|i| &self.candidates[i])
    }
}

/// Neighbour pairs a closure search loads and registers at once.
const CLOSURE_CHUNK: usize = 16;

/// Memory a closure pass may hold in prepared places (about 1 MB each for a 0.4 m kitti64 scan).
const CLOSURE_PASS_BYTES: usize = 1 << 30;

/// The prepared places of one closure pass. Every pair is known before the first is registered,
/// so when the pass holds more than its budget the places whose next use is furthest away go
/// first (Belady's rule), and a place no later chunk needs goes at once: each place is prepared
/// once when the pass's working set fits in the budget.
struct PassPlaces {
    /// The chunks (ascending) that still need each place.
    uses: std::collections::HashMap<u64, std::collections::VecDeque<usize>>,
    held: std::collections::HashMap<u64, (Option<Arc<Place>>, usize)>,
    bytes: usize,
    budget: usize,
    prepared: usize,
}

impl PassPlaces {
    fn new(chunks: &[Vec<u64>], budget: usize) -> PassPlaces {
        let mut uses: std::collections::HashMap<u64, std::collections::VecDeque<usize>> = Default::default();
        for (c, ids) in chunks.iter().enumerate() {
            for &id in ids {
                let u = uses.entry(id).or_default();
                if u.back() != Some(&c) {
                    u.push_back(c);
                }
            }
        }
        PassPlaces { uses, held: Default::default(), bytes: 0, budget, prepared: 0 }
    }

    fn get(&self, id: u64) -> Option<Arc<Place>> {
        self.held.get(&id).and_then(|(p, _)| p.clone())
    }

    fn missing<'a>(&'a self, ids: &'a [u64]) -> impl Iterator<Item = u64> + 'a {
        ids.iter().copied().filter(|id| !self.held.contains_key(id))
    }

    fn hold(&mut self, id: u64, place: Option<Arc<Place>>) {
        let bytes = place.as_ref().map_or(0, |p| p.heap_bytes());
        self.bytes += bytes;
        self.prepared += place.is_some() as usize;
        self.held.insert(id, (place, bytes));
    }

    /// After chunk `c`: forgets the places no later chunk needs, then the furthest-needed ones
    /// while over the budget. Only the places held are looked at (a few thousand at most, where
    /// the map may hold millions).
    fn done(&mut self, c: usize) {
        let mut next: Vec<(usize, u64)> = Vec::with_capacity(self.held.len());
        for &id in self.held.keys() {
            let u = self.uses.get_mut(&id).expect("a held place has uses");
            while u.front().is_some_and(|&k| k <= c) {
                u.pop_front();
            }
            next.push((u.front().copied().unwrap_or(usize::MAX), id));
        }
        next.sort_unstable_by(|a, b| b.cmp(a));
        for (at, id) in next {
            if at != usize::MAX && self.bytes <= self.budget {
                break;
            }
            if let Some((_, b)) = self.held.remove(&id) {
                self.bytes -= b;
            }
            if at == usize::MAX {
                self.uses.remove(&id);
            }
        }
    }
}

/// How loop closures are searched.
#[derive(Clone, Debug, PartialEq)]
pub struct ClosureParams {
    /// Descriptor neighbours of each place that are registered.
    pub k: usize,
    /// Within one session, places at most this many sequence numbers apart are not a loop.
    pub min_gap: u64,
    /// Only neighbours within this descriptor distance are registered.
    pub max_distance: f32,
    /// Verified closures are listed when at least this many neighbouring closures agree with
    /// them ([`pose::support`]; 0 lists every verified registration).
    pub min_support: usize,
    /// Only places whose stored positions (map frame, horizontal) are within this many metres of
    /// each other are a pair, as a localize prior bounds its candidates; `None`: any distance
    /// (drives whose frames are not tied to one another).
    pub radius_m: Option<f64>,
    /// Only closures whose later place has a larger id than this (the places stored after it),
    /// so that a fleet asks for what its newest drives add, passing the `last_place` of its last
    /// answer; `None`: every place.
    pub after: Option<u64>,
    /// A closure within one drive is listed only when it agrees with the drive's own stored
    /// motion within 1 m plus this fraction of the path driven between its two places
    /// ([`pose::support::DrivePaths::consistent`]); infinite: not checked.
    pub max_drift: f64,
}

impl Default for ClosureParams {
    fn default() -> Self {
        ClosureParams {
            k: 3,
            min_gap: 50,
            max_distance: 1.0,
            min_support: 1,
            radius_m: None,
            after: None,
            max_drift: pose::support::SAME_DRIVE_DRIFT,
        }
    }
}

/// What a closures request gives (either transport): [`ClosureParams`]'s fields, each optional.
#[derive(Clone, Debug, Default)]
pub struct ClosureOptions {
    pub k: Option<usize>,
    pub min_gap: Option<u64>,
    pub max_distance: Option<f32>,
    pub min_support: Option<usize>,
    pub radius_m: Option<f64>,
    pub after: Option<u64>,
    pub max_drift: Option<f64>,
}

impl ClosureParams {
    /// What a request gives, the defaults for what it leaves out.
    pub fn given(o: ClosureOptions) -> ClosureParams {
        let d = ClosureParams::default();
        ClosureParams {
            k: o.k.unwrap_or(d.k),
            min_gap: o.min_gap.unwrap_or(d.min_gap),
            max_distance: o.max_distance.unwrap_or(d.max_distance),
            min_support: o.min_support.unwrap_or(d.min_support),
            radius_m: o.radius_m,
            after: o.after,
            max_drift: o.max_drift.unwrap_or(d.max_drift),
        }
    }
}

/// A verified match between two places of a map: a pose-graph edge.
#[derive(Clone, Debug)]
pub struct Closure {
    /// The earlier place (the edge's start) and the later one.
    pub from: u64,
    pub to: u64,
    /// `to`'s sensor pose in `from`'s sensor frame.
    pub relative: [f64; 16],
    /// 6 x 6, row-major, g2o's order (translation, then rotation).
    pub information: [f64; 36],
    pub fitness: f64,
    pub rmse: f64,
    /// Descriptor distance between the two.
    pub distance: f32,
    /// Neighbouring closures that agree with this one ([`pose::support`]).
    pub support: usize,
}

/// How a closure search went.
#[derive(Clone, Debug, Default)]
pub struct ClosureStats {
    pub places: usize,
    /// Places whose earlier neighbours were searched: all, or those after `after`.
    pub searched: usize,
    /// The largest place id of the map when the search began (0 for an empty map): the `after`
    /// of the next request, which then lists only what later drives add.
    pub last_place: u64,
    pub without_geometry: usize,
    pub registered: usize,
    pub verified: usize,
    /// Verified registrations left out with fewer than `min_support` agreeing neighbours.
    pub unsupported: usize,
    /// Verified registrations within one drive left out because the drive's own motion
    /// contradicts them (`max_drift`).
    pub inconsistent: usize,
}

/// A registration (or why there is none) as a candidate's answer.
fn check(r: std::result::Result<Registration, String>, place_pose: &[f64; 16]) -> PoseCheck {
    match r {
        Err(why) => PoseCheck::not_registered(why),
        Ok(r) => PoseCheck {
            map_pose: Some(pose::map_pose(place_pose, &r.relative)),
            verified: r.verified,
            reason: r.reason.clone(),
            registration: Some(r),
        },
    }
}

impl Engine {
    /// Registers the query against the best candidates, ranks verified ones first and picks the
    /// estimate.
    pub(super) async fn estimate_poses(
        self: &Arc<Self>,
        query: Geometry,
        mut candidates: Vec<Candidate>,
    ) -> Result<Localized> {
        let n = self.pose_candidates.min(candidates.len());
        // the candidates' geometry at once (a cache miss reads the store and fits normals)
        let places: Vec<Option<Arc<Place>>> =
            futures_util::future::try_join_all(candidates[..n].iter().map(|c| self.place_geometry(c.place_id))).await?;
        let poses: Vec<[f64; 16]> = candidates[..n].iter().map(|c| c.meta.pose).collect();
        let e = self.clone();
        let checks: Vec<PoseCheck> = tokio::task::spawn_blocking(move || {
            e.search_pool.install(|| {
                let q = Query::new(&query, &e.pose);
                let places: Vec<Option<&Place>> = places.iter().map(|p| p.as_deref()).collect();
                pose::register_candidates(&q, &places, &e.pose)
                    .into_iter()
                    .zip(&poses)
                    .map(|(r, pp)| check(r, pp))
                    .collect()
            })
        })
        .await
        .map_err(|e| Error::Internal(format!("registration task: {e}")))?;
        for (c, k) in candidates.iter_mut().zip(checks) {
            c.pose = Some(k);
        }
        for c in candidates.iter_mut().skip(n) {
            c.pose = Some(PoseCheck::not_registered(format!(
                "not registered: only the best {n} candidates by descriptor distance are (serve --pose-candidates)"
            )));
        }
        let verified = |c: &Candidate| c.pose.as_ref().is_some_and(|p| p.verified);
        candidates.sort_by_key(|c| !verified(c));
        let regs: Vec<Option<&Registration>> =
            candidates.iter().map(|c| c.pose.as_ref().and_then(|p| p.registration.as_ref())).collect();
        let estimate = pose::choose(&regs);
        Ok(Localized { candidates, estimate })
    }

    /// A place's prepared geometry, from the cache or the store (None: it has none).
    async fn place_geometry(self: &Arc<Self>, id: u64) -> Result<Option<Arc<Place>>> {
        if let Some(p) = self.geometry_cache.lock().unwrap().get(&id) {
            return Ok(Some(p.clone()));
        }
        let place = self.prepare_geometry(id).await?;
        if let Some(p) = &place {
            self.geometry_cache.lock().unwrap().put(id, p.clone());
        }
        Ok(place)
    }

    /// A place's geometry read from the store and prepared, not cached.
    async fn prepare_geometry(self: &Arc<Self>, id: u64) -> Result<Option<Arc<Place>>> {
        let Some(bytes) = self.store.geometry(id).await? else { return Ok(None) };
        let g = Geometry::decode(&format!("place {id}"), &bytes)?;
        let e = self.clone();
        let place = tokio::task::spawn_blocking(move || Arc::new(e.search_pool.install(|| Place::new(&g))))
            .await
            .map_err(|e| Error::Internal(format!("geometry task: {e}")))?;
        Ok(Some(place))
    }

    /// Forgets a deleted place's prepared geometry.
    pub(super) fn forget_geometry(&self, id: u64) {
        self.geometry_cache.lock().unwrap().pop(&id);
    }

    /// Encoded bytes of a place's stored geometry, if it has one.
    pub async fn geometry_bytes(&self, id: u64) -> Result<Option<Vec<u8>>> {
        self.store.geometry(id).await
    }

    /// Verified loop closures between a map's places: each place's `k` nearest descriptors
    /// among earlier places (another session, or its own beyond `min_gap`), registered
    /// place-to-place on their stored geometry, and kept when `min_support` neighbouring
    /// closures agree with them.
    pub async fn closures(self: &Arc<Self>, map: &str, p: &ClosureParams) -> Result<(Vec<Closure>, ClosureStats)> {
        if p.k == 0 || p.k > 100 {
            return Err(Error::invalid("k", format!("must be 1..=100, got {}", p.k)));
        }
        if !(p.max_distance.is_finite() && p.max_distance > 0.0) {
            return Err(Error::invalid("max_distance", format!("must be a positive distance, got {}", p.max_distance)));
        }
        if p.min_support > 100 {
            return Err(Error::invalid("min_support", format!("must be 0..=100, got {}", p.min_support)));
        }
        if let Some(r) = p.radius_m.filter(|r| !(r.is_finite() && *r > 0.0)) {
            return Err(Error::invalid("radius_m", format!("must be a positive distance in metres, got {r}")));
        }
        if p.max_drift.is_nan() || p.max_drift < 0.0 {
            return Err(Error::invalid(
                "max_drift",
                format!("must be a fraction of the path driven, 0 or more (inf: not checked), got {}", p.max_drift),
            ));
        }
        // one snapshot of the map's rows: ids, metas and descriptors
        let (rows, data) = {
            let maps = self.maps.read().unwrap();
            let st =
                maps.get(map).ok_or_else(|| Error::NotFound { what: format!("map {}", crate::error::shown(map)) })?;
            let data: Vec<f32> = (0..st.index.len()).flat_map(|r| st.index.row(r).to_vec()).collect();
            (st.rows.clone(), data)
        };
        let started = std::time::Instant::now();
        // the places whose earlier neighbours are searched (rows of the snapshot)
        let searched: Vec<usize> = (0..rows.len()).filter(|&i| p.after.is_none_or(|a| rows[i].0 > a)).collect();
        let queries: Vec<f32> = if searched.len() == rows.len() {
            data.clone()
        } else {
            searched.iter().flat_map(|&i| data[i * DESC_DIM..(i + 1) * DESC_DIM].iter().copied()).collect()
        };
        let index = crate::index::Index::from_rows(data);
        // the nearest rows of every searched place at once (the batched search), filtered per
        // place after
        let wide = (p.k + 2 * p.min_gap as usize + 1).min(rows.len().max(1)).min(256);
        let e = self.clone();
        let hits = tokio::task::spawn_blocking(move || {
            e.search_pool.install(|| {
                queries
                    .par_chunks(64 * DESC_DIM)
                    .flat_map_iter(|q| index.search_batch(q, wide, &Filter::all()))
                    .collect::<Vec<_>>()
            })
        })
        .await
        .map_err(|e| Error::Internal(format!("closure search task: {e}")))?;
        let mut pairs: Vec<(usize, usize, f32)> = Vec::new();
        for (&i, hs) in searched.iter().zip(&hits) {
            let (id_i, mi) = (&rows[i].0, &rows[i].1);
            let mut taken = 0;
            for h in hs {
                let (id_j, mj) = (&rows[h.row].0, &rows[h.row].1);
                if id_j >= id_i || (mj.session == mi.session && mj.sequence.abs_diff(mi.sequence) <= p.min_gap) {
                    continue;
                }
                // as a localize prior around the later place bounds its candidates
                if p.radius_m
                    .is_some_and(|r| !super::Prior { x: mi.pose[3], y: mi.pose[7], radius_m: r }.admits(&mj.pose))
                {
                    continue;
                }
                let d = h.dist2.max(0.0).sqrt();
                if d > p.max_distance || taken == p.k {
                    break;
                }
                pairs.push((i, h.row, d));
                taken += 1;
            }
        }
        let mut stats = ClosureStats {
            places: rows.len(),
            searched: searched.len(),
            last_place: rows.iter().map(|r| r.0).max().unwrap_or(0),
            ..Default::default()
        };
        // (later row, earlier row, closure)
        let mut out: Vec<(usize, usize, Closure)> = Vec::new();
        let search_s = started.elapsed().as_secs_f64();
        let end = |r: usize| {
            let m = &rows[r].1;
            pose::support::End { drive: (m.vehicle.as_str(), m.session.as_str()), sequence: m.sequence, pose: &m.pose }
        };
        let paths = pose::support::DrivePaths::new((0..rows.len()).map(end));
        let (mut load_s, mut register_s) = (0f64, 0f64);
        // a chunk of pairs at a time: their geometry loaded at once, then registered in parallel
        let chunks: Vec<&[(usize, usize, f32)]> = pairs.chunks(CLOSURE_CHUNK).collect();
        let chunk_ids: Vec<Vec<u64>> =
            chunks.iter().map(|ch| ch.iter().flat_map(|&(i, j, _)| [rows[i].0, rows[j].0]).collect()).collect();
        let mut held = PassPlaces::new(&chunk_ids, CLOSURE_PASS_BYTES);
        for (c, chunk) in chunks.iter().enumerate() {
            let t = std::time::Instant::now();
            let mut want: Vec<u64> = held.missing(&chunk_ids[c]).collect();
            want.sort_unstable();
            want.dedup();
            let got = futures_util::future::try_join_all(want.iter().map(|&id| async move {
                // a place a localize prepared lately is not prepared again
                let cached = self.geometry_cache.lock().unwrap().peek(&id).cloned();
                match cached {
                    Some(p) => Ok(Some(p)),
                    None => self.prepare_geometry(id).await,
                }
            }))
            .await?;
            for (id, p) in want.into_iter().zip(got) {
                held.hold(id, p);
            }
            load_s += t.elapsed().as_secs_f64();
            let t = std::time::Instant::now();
            // (position in the chunk, earlier place, later place)
            let jobs: Vec<(usize, Arc<Place>, Arc<Place>)> = chunk
                .iter()
                .enumerate()
                .filter_map(|(k, &(i, j, _))| Some((k, held.get(rows[j].0)?, held.get(rows[i].0)?)))
                .collect();
            stats.without_geometry += chunk.len() - jobs.len();
            let e = self.clone();
            let regs: Vec<(usize, Option<Registration>)> = tokio::task::spawn_blocking(move || {
                e.search_pool.install(|| {
                    jobs.par_iter()
                        .map(|(k, a, b)| {
                            let q = Query::new(
                                &Geometry { points: b.target.points().to_vec(), ..Default::default() },
                                &e.pose,
                            );
                            let r = pose::unregistrable(&q, Some(a), &e.pose.rules)
                                .is_none()
                                .then(|| pose::register(&q, a, &e.pose));
                            (*k, r)
                        })
                        .collect()
                })
            })
            .await
            .map_err(|e| Error::Internal(format!("registration task: {e}")))?;
            register_s += t.elapsed().as_secs_f64();
            held.done(c);
            for (k, r) in regs {
                let Some(r) = r else { continue };
                let (i, j, d) = chunk[k];
                stats.registered += 1;
                if r.verified {
                    stats.verified += 1;
                    let relative = pose::se3::to_rows(&r.relative);
                    let e = pose::support::Edge { from: end(j), to: end(i), relative: &relative };
                    if !paths.consistent(&e, p.max_drift) {
                        stats.inconsistent += 1;
                        continue;
                    }
                    let c = Closure {
                        from: rows[j].0,
                        to: rows[i].0,
                        relative,
                        information: r.information,
                        fitness: r.fitness,
                        rmse: r.rmse,
                        distance: d,
                        support: 0,
                    };
                    out.push((i, j, c));
                }
            }
        }
        let edges: Vec<pose::support::Edge> = out
            .iter()
            .map(|(i, j, c)| pose::support::Edge { from: end(*j), to: end(*i), relative: &c.relative })
            .collect();
        let support = pose::support::support(&edges);
        let out: Vec<Closure> = out
            .into_iter()
            .zip(support)
            .filter_map(|((_, _, c), s)| (s >= p.min_support).then_some(Closure { support: s, ..c }))
            .collect();
        stats.unsupported = stats.verified - stats.inconsistent - out.len();
        tracing::info!(
            map,
            places = stats.places,
            searched = stats.searched,
            pairs = pairs.len(),
            registered = stats.registered,
            verified = stats.verified,
            unsupported = stats.unsupported,
            inconsistent = stats.inconsistent,
            prepared = held.prepared,
            search_s,
            load_s,
            register_s,
            "closures"
        );
        Ok((out, stats))
    }
}

/// Closures as g2o `EDGE_SE3:QUAT` lines: ids, `x y z qx qy qz qw`, then the upper triangle of
/// the information matrix row by row (21 numbers).
pub fn g2o_edges(closures: &[Closure]) -> String {
    let mut s = String::new();
    for c in closures {
        let t = pose::se3::from_rows(&c.relative);
        let (v, q) = (t.translation.vector, t.rotation.quaternion());
        s.push_str(&format!(
            "EDGE_SE3:QUAT {} {} {:.6} {:.6} {:.6} {:.9} {:.9} {:.9} {:.9}",
            c.from, c.to, v.x, v.y, v.z, q.i, q.j, q.k, q.w
        ));
        for r in 0..6 {
            for col in r..6 {
                s.push_str(&format!(" {:.6e}", c.information[r * 6 + col]));
            }
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn place(seed: u32) -> Arc<Place> {
        let points = (0..200u32)
            .map(|k| {
                let a = (k * 37 + seed) as f32 * 0.1;
                [10.0 * a.cos(), 10.0 * a.sin(), (k % 7) as f32 * 0.3]
            })
            .collect();
        Arc::new(Place::new(&Geometry { voxel: 0.4, points, normals: Vec::new() }))
    }

    #[test]
    fn a_pass_keeps_a_place_until_its_last_use_when_it_fits() {
        let chunks = vec![vec![1, 2], vec![2, 3], vec![1, 3]];
        let mut h = PassPlaces::new(&chunks, usize::MAX);
        for id in [1, 2] {
            h.hold(id, Some(place(id as u32)));
        }
        h.done(0);
        assert!(h.get(1).is_some() && h.get(2).is_some());
        assert_eq!(h.missing(&chunks[1]).collect::<Vec<_>>(), vec![3]);
        h.hold(3, Some(place(3)));
        h.done(1);
        // 2 is not needed again
        assert!(h.get(2).is_none() && h.get(1).is_some() && h.get(3).is_some());
        assert_eq!(h.missing(&chunks[2]).count(), 0);
        h.done(2);
        assert!(h.held.is_empty() && h.bytes == 0);
        assert_eq!(h.prepared, 3);
    }

    #[test]
    fn over_its_budget_a_pass_forgets_the_place_needed_last() {
        let chunks = vec![vec![1, 2], vec![2], vec![1]];
        let one = place(1).heap_bytes();
        let mut h = PassPlaces::new(&chunks, one);
        h.hold(1, Some(place(1)));
        h.hold(2, Some(place(2)));
        h.done(0);
        // 1 is needed in chunk 2, 2 in chunk 1: 1 goes
        assert!(h.get(1).is_none() && h.get(2).is_some());
        assert!(h.bytes <= one);
        // a place without geometry is remembered as such, at no cost
        let mut h = PassPlaces::new(&[vec![5], vec![5]], 0);
        h.hold(5, None);
        h.done(0);
        assert_eq!(h.missing(&[5]).count(), 0);
        assert_eq!(h.prepared, 0);
    }
}
