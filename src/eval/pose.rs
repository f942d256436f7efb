//! The pose evaluation (`overlapd eval --pose`): a database drive's scans as map places, every
//! Nth scan of query drives localized against them the way the server answers `localize
//! ?pose=true` (the model's best candidates registered on their geometry, verified ones first,
//! [`crate::pose::choose`] for the estimate), scored against the drives' poses.
//!
//! - `localized`: the fraction of eligible queries (a map place within [`PoseEvalParams::eligible_m`]
//!   of the query's true position, planar) whose estimate is verified and within
//!   `localized_m` / `localized_deg` of the truth.
//! - error percentiles of the verified estimates of eligible queries,
//! - `wrong_verified`: the fraction of verified estimates more than `wrong_m` or `wrong_deg` off,
//! - `foreign_verified`: verified estimates for queries of another city (there is no right
//!   answer, so each is wrong).

use crate::eval::dataset::{planar_distance, Pose, Sequence};
use crate::pose::{self, se3, Geometry, Place, PoseParams, Query, Registration};
use crate::scan::{decode_file, DecodeLimits, Decoded};
use crate::{Error, Result};
use serde::Serialize;
use std::sync::{Arc, OnceLock};

/// The protocol's thresholds.
#[derive(Clone, Debug, Serialize)]
pub struct PoseEvalParams {
    pub eligible_m: f64,
    pub localized_m: f64,
    pub localized_deg: f64,
    pub wrong_m: f64,
    pub wrong_deg: f64,
    /// Candidates registered per query (the server's --pose-candidates).
    pub candidates: usize,
    /// Times each query's pose stage runs; the fastest run is its time (the registrations are
    /// the same every time).
    pub timing_runs: usize,
}

impl Default for PoseEvalParams {
    fn default() -> Self {
        PoseEvalParams {
            eligible_m: 5.0,
            localized_m: 0.5,
            localized_deg: 1.0,
            wrong_m: 2.0,
            wrong_deg: 5.0,
            candidates: 5,
            timing_runs: 1,
        }
    }
}

/// One query's outcome.
#[derive(Clone, Debug, Serialize)]
pub struct QueryPose {
    pub frame: usize,
    /// Planar distance to the nearest map place, metres.
    pub nearest_place_m: f64,
    pub eligible: bool,
    /// The estimate's database frame, whether it is verified, its errors against the truth.
    pub place_frame: Option<usize>,
    pub verified: bool,
    pub translation_error_m: Option<f64>,
    pub rotation_error_deg: Option<f64>,
    pub fitness: Option<f64>,
    pub reason: Option<String>,
    /// The pose stage's milliseconds (the fastest of the timing runs).
    pub pose_ms: f64,
}

/// One registration of one candidate, for measuring the verification thresholds.
#[derive(Clone, Debug, Serialize)]
pub struct CandidateRecord {
    pub query_frame: usize,
    pub place_frame: usize,
    pub rank: usize,
    /// The kept yaw guess's trial fitness ([`Registration::guess_fitness`]).
    pub guess_fitness: f64,
    /// The kept guess's offset along the place's heading ([`Registration::guess_offset_m`]).
    pub guess_offset_m: f64,
    pub coarse_fitness: Option<f64>,
    pub fitness: f64,
    pub rmse: f64,
    pub constraint: f64,
    pub inliers: usize,
    pub converged: bool,
    pub verified: bool,
    pub translation_error_m: f64,
    pub rotation_error_deg: f64,
    pub reason: Option<String>,
}

/// The pose evaluation's figures.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PoseReport {
    pub queries: usize,
    pub eligible: usize,
    pub localized: usize,
    pub localized_fraction: Option<f64>,
    pub verified: usize,
    pub wrong_verified: usize,
    pub wrong_verified_fraction: Option<f64>,
    /// Percentiles 50, 90, 99 of the verified estimates' errors (eligible queries).
    pub translation_error_m: Vec<f64>,
    pub rotation_error_deg: Vec<f64>,
    pub foreign_queries: usize,
    pub foreign_verified: usize,
    /// Median milliseconds per query of the pose stage as the server runs it: the decoded scan's
    /// geometry and every candidate's registration, with the places already prepared (cached).
    /// The map's own queries.
    pub pose_ms_median: Option<f64>,
    /// The same for the queries from another city (none should verify: with the second pass
    /// each takes it).
    pub foreign_pose_ms_median: Option<f64>,
}

/// An eligible query and its nearest map place, for registering the pair outside the pose stage
/// (`overlapd bench --pairs`, `registration_anchor.py`): the scans, the yaw stage's best guess and
/// the true relative pose, both `T_place_query`, row-major.
#[derive(Clone, Debug, Serialize)]
pub struct Pair {
    pub source: std::path::PathBuf,
    pub target: std::path::PathBuf,
    pub init: [f64; 16],
    pub truth: [f64; 16],
}

/// A database: each frame's pose and (on demand, once) its prepared geometry.
pub struct PoseDatabase<'a> {
    seq: &'a Sequence,
    places: Vec<OnceLock<Option<Arc<Place>>>>,
    params: &'a PoseParams,
    limits: &'a DecodeLimits,
    max_range: f32,
}

/// A scan file's geometry (a range image is back-projected through the sensor profile).
pub fn file_geometry(
    path: &std::path::Path,
    p: &PoseParams,
    limits: &DecodeLimits,
    max_range: f32,
    sensor: &crate::scan::SensorProfile,
) -> Result<Geometry> {
    Ok(scan_geometry(&decode_file(path, limits)?, p, max_range, sensor))
}

/// A decoded scan's geometry.
fn scan_geometry(scan: &Decoded, p: &PoseParams, max_range: f32, sensor: &crate::scan::SensorProfile) -> Geometry {
    let gp = pose::GeometryParams { max_range: p.geometry.max_range.min(max_range), ..p.geometry };
    match scan {
        Decoded::Cloud(c) => Geometry::from_cloud(c, &gp),
        Decoded::Image(img) => Geometry::from_range_image(img, sensor, &gp),
    }
}

fn rows(p: &Pose) -> [f64; 16] {
    std::array::from_fn(|i| p[i / 4][i % 4])
}

impl<'a> PoseDatabase<'a> {
    pub fn new(seq: &'a Sequence, params: &'a PoseParams, limits: &'a DecodeLimits, max_range: f32) -> Self {
        PoseDatabase {
            seq,
            places: (0..seq.frames.len()).map(|_| OnceLock::new()).collect(),
            params,
            limits,
            max_range,
        }
    }

    fn place(&self, j: usize, sensor: &crate::scan::SensorProfile) -> Result<Option<Arc<Place>>> {
        if let Some(p) = self.places[j].get() {
            return Ok(p.clone());
        }
        let g = file_geometry(&self.seq.frames[j].path, self.params, self.limits, self.max_range, sensor)?;
        // as the server stores it (at 1 cm, with its normals)
        let p = (g.points.len() >= self.params.rules.min_points).then(|| Arc::new(Place::new(&g.with_normals())));
        Ok(self.places[j].get_or_init(|| p).clone())
    }
}

/// Per-query outcomes (with their pose-stage milliseconds), per-candidate registrations, and
/// the eligible queries' pairs with their nearest places.
pub type Localized = (Vec<QueryPose>, Vec<CandidateRecord>, Vec<Pair>);

/// Localizes each query (`frames` of `queries`, with its ranked database candidates) and scores
/// it; `foreign` marks queries from another city. Returns per-query outcomes and per-candidate
/// registrations.
#[allow(clippy::too_many_arguments)]
pub fn localize_queries(
    db: &PoseDatabase,
    queries: &Sequence,
    ranked: &[Vec<usize>],
    sensor: &crate::scan::SensorProfile,
    ep: &PoseEvalParams,
    foreign: bool,
    progress: &(dyn Fn() + Sync),
) -> Result<Localized> {
    if ranked.len() != queries.frames.len() {
        return Err(Error::Internal(format!("{} rankings for {} queries", ranked.len(), queries.frames.len())));
    }
    let out: Vec<(QueryPose, Vec<CandidateRecord>, Option<Pair>)> = queries
        .frames
        .iter()
        .zip(ranked)
        .map(|(f, cands)| -> Result<_> {
            let cands: Vec<usize> = cands.iter().copied().take(ep.candidates).collect();
            let places: Vec<Option<Arc<Place>>> = cands.iter().map(|&j| db.place(j, sensor)).collect::<Result<_>>()?;
            let scan = decode_file(&f.path, db.limits)?;
            let stage = || {
                let t = std::time::Instant::now();
                let qg = scan_geometry(&scan, db.params, db.max_range, sensor);
                let q = Query::new(&qg, db.params);
                let refs: Vec<Option<&Place>> = places.iter().map(|p| p.as_deref()).collect();
                let regs: Vec<Option<Registration>> =
                    pose::register_candidates(&q, &refs, db.params).into_iter().map(|r| r.ok()).collect();
                (q, regs, t.elapsed().as_secs_f64() * 1e3)
            };
            let (q, regs, mut ms) = stage();
            for _ in 1..ep.timing_runs {
                ms = ms.min(stage().2);
            }
            let truth = se3::from_rows(&rows(&f.pose));
            let err = |j: usize, r: &Registration| {
                let est = se3::from_rows(&rows(&db.seq.frames[j].pose)) * r.relative;
                se3::errors(&truth, &est)
            };
            let records: Vec<CandidateRecord> = cands
                .iter()
                .zip(&regs)
                .enumerate()
                .filter_map(|(rank, (&j, r))| {
                    let r = r.as_ref()?;
                    let (te, re) = err(j, r);
                    Some(CandidateRecord {
                        query_frame: f.index,
                        place_frame: db.seq.frames[j].index,
                        rank,
                        guess_fitness: r.guess_fitness,
                        guess_offset_m: r.guess_offset_m,
                        coarse_fitness: r.coarse_fitness,
                        reason: r.reason.clone(),
                        fitness: r.fitness,
                        rmse: r.rmse,
                        constraint: r.constraint,
                        inliers: r.inliers,
                        converged: r.converged,
                        verified: r.verified,
                        translation_error_m: te,
                        rotation_error_deg: re,
                    })
                })
                .collect();
            // verified first, in rank order, as the server ranks them
            let mut order: Vec<usize> = (0..cands.len()).collect();
            order.sort_by_key(|&i| !regs[i].as_ref().is_some_and(|r| r.verified));
            let ordered: Vec<Option<&Registration>> = order.iter().map(|&i| regs[i].as_ref()).collect();
            let chosen = pose::choose(&ordered).map(|k| order[k]);
            let (nearest_j, nearest) = db
                .seq
                .frames
                .iter()
                .map(|r| planar_distance(r.position(), f.position()))
                .enumerate()
                .fold((0, f64::INFINITY), |b, (j, d)| if d < b.1 { (j, d) } else { b });
            let mut qp = QueryPose {
                frame: f.index,
                nearest_place_m: nearest,
                eligible: !foreign && nearest <= ep.eligible_m,
                place_frame: None,
                verified: false,
                translation_error_m: None,
                rotation_error_deg: None,
                fitness: None,
                reason: None,
                pose_ms: ms,
            };
            if let Some(i) = chosen {
                let r = regs[i].as_ref().unwrap();
                let (te, re) = err(cands[i], r);
                qp.place_frame = Some(db.seq.frames[cands[i]].index);
                qp.verified = r.verified;
                qp.translation_error_m = Some(te);
                qp.rotation_error_deg = Some(re);
                qp.fitness = Some(r.fitness);
                qp.reason = r.reason.clone();
            } else {
                qp.reason = Some("no candidate could be registered".into());
            }
            let pair = match qp.eligible.then(|| db.place(nearest_j, sensor)).transpose()? {
                Some(Some(place)) => {
                    let yaw = pose::yaw_guesses(&q, &place, 1)[0];
                    let at = &db.seq.frames[nearest_j];
                    let rel = se3::from_rows(&rows(&at.pose)).inverse() * truth;
                    Some(Pair {
                        source: f.path.clone(),
                        target: at.path.clone(),
                        init: se3::to_rows(&se3::yaw(yaw)),
                        truth: se3::to_rows(&rel),
                    })
                }
                _ => None,
            };
            progress();
            Ok((qp, records, pair))
        })
        .collect::<Result<_>>()?;
    let mut qs = Vec::new();
    let mut recs = Vec::new();
    let mut pairs = Vec::new();
    for (q, r, p) in out {
        qs.push(q);
        recs.extend(r);
        pairs.extend(p);
    }
    Ok((qs, recs, pairs))
}

fn percentiles(mut v: Vec<f64>) -> Vec<f64> {
    if v.is_empty() {
        return Vec::new();
    }
    v.sort_by(f64::total_cmp);
    [0.5, 0.9, 0.99].iter().map(|p| v[((v.len() - 1) as f64 * p).round() as usize]).collect()
}

/// The figures of a pose evaluation.
pub fn report(own: &[QueryPose], foreign: &[QueryPose], ep: &PoseEvalParams) -> PoseReport {
    let median_ms = |qs: &[QueryPose]| percentiles(qs.iter().map(|q| q.pose_ms).collect()).first().copied();
    let eligible: Vec<&QueryPose> = own.iter().filter(|q| q.eligible).collect();
    let ok = |q: &QueryPose| {
        q.verified
            && q.translation_error_m.is_some_and(|t| t <= ep.localized_m)
            && q.rotation_error_deg.is_some_and(|r| r <= ep.localized_deg)
    };
    let localized = eligible.iter().filter(|q| ok(q)).count();
    let verified: Vec<&QueryPose> = own.iter().filter(|q| q.verified).collect();
    let wrong = verified
        .iter()
        .filter(|q| q.translation_error_m.unwrap() > ep.wrong_m || q.rotation_error_deg.unwrap() > ep.wrong_deg)
        .count();
    let frac = |a: usize, b: usize| (b > 0).then(|| a as f64 / b as f64);
    let ve: Vec<&&QueryPose> = eligible.iter().filter(|q| q.verified).collect();
    PoseReport {
        queries: own.len(),
        eligible: eligible.len(),
        localized,
        localized_fraction: frac(localized, eligible.len()),
        verified: verified.len(),
        wrong_verified: wrong,
        wrong_verified_fraction: frac(wrong, verified.len()),
        translation_error_m: percentiles(ve.iter().map(|q| q.translation_error_m.unwrap()).collect()),
        rotation_error_deg: percentiles(ve.iter().map(|q| q.rotation_error_deg.unwrap()).collect()),
        foreign_queries: foreign.len(),
        foreign_verified: foreign.iter().filter(|q| q.verified).count(),
        pose_ms_median: median_ms(own),
        foreign_pose_ms_median: median_ms(foreign),
    }
}
