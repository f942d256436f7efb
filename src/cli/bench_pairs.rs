//! `overlapd bench --pairs PAIRS.json`: overlapd's registration of scan pairs from given initial
//! guesses, timed and scored as `../shared/bench/registration_anchor.py` times and scores
//! small_gicp on the same file (`overlapd eval --pose` writes one: each eligible query with its
//! nearest map place, from the yaw stage's guess).

use anyhow::Context;
use overlapd::pose::{self, se3, Geometry, Place, PoseParams, Query};
use overlapd::scan::{decode_file, DecodeLimits, Decoded};
use serde::Deserialize;
use std::path::Path;
use std::time::Instant;

#[derive(Deserialize)]
struct Pairs {
    pairs: Vec<PairSpec>,
}

#[derive(Deserialize)]
struct PairSpec {
    source: std::path::PathBuf,
    target: std::path::PathBuf,
    init: [f64; 16],
    truth: Option<[f64; 16]>,
}

fn points(path: &Path, limits: &DecodeLimits) -> anyhow::Result<Vec<[f32; 3]>> {
    match decode_file(path, limits)? {
        Decoded::Cloud(c) => Ok(c.xyz),
        Decoded::Image(_) => anyhow::bail!("{}: a range image; the pairs bench registers point clouds", path.display()),
    }
}

fn percentile(v: &[f64], p: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Runs the pairs of `file` `reps` times each (the fastest counts, as the anchor does) and prints
/// one JSON line.
pub fn run(file: &Path, reps: usize) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(file).with_context(|| format!("reading {}", file.display()))?;
    let spec: Pairs = serde_json::from_str(&text).with_context(|| format!("{}: not a pairs file", file.display()))?;
    anyhow::ensure!(!spec.pairs.is_empty(), "{}: no pairs", file.display());
    let base = file.parent().unwrap_or(Path::new("."));
    let limits = DecodeLimits::default();
    let p = PoseParams::default();
    let pb = super::common::progress(spec.pairs.len() as u64, "pairs");
    let (mut times, mut terr, mut rerr, mut ok, mut verified) = (Vec::new(), Vec::new(), Vec::new(), 0usize, 0usize);
    for pair in &spec.pairs {
        let src = points(&base.join(&pair.source), &limits)?;
        let tgt = points(&base.join(&pair.target), &limits)?;
        let init = se3::from_rows(&pair.init);
        let mut best = f64::INFINITY;
        let mut last = None;
        for _ in 0..reps.max(1) {
            let t = Instant::now();
            let place = Place::new(&Geometry::from_points(&tgt, &p.geometry));
            let query = Query::new(&Geometry::from_points(&src, &p.geometry), &p);
            let r = pose::unregistrable(&query, Some(&place), &p.rules)
                .is_none()
                .then(|| pose::register_from(&query, &place, &[init], &p));
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
            last = Some(r);
        }
        times.push(best);
        if let (Some(truth), Some(Some(r))) = (&pair.truth, &last) {
            let (te, re) = se3::errors(&se3::from_rows(truth), &r.relative);
            terr.push(te);
            rerr.push(re);
            ok += (te <= 0.5 && re <= 1.0) as usize;
            verified += r.verified as usize;
        } else if pair.truth.is_some() {
            terr.push(f64::INFINITY);
            rerr.push(f64::INFINITY);
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let mut m = serde_json::json!({"ms_median": percentile(&times, 0.5), "ms_p90": percentile(&times, 0.9)});
    if !terr.is_empty() {
        m["trans_err_median_m"] = percentile(&terr, 0.5).into();
        m["rot_err_median_deg"] = percentile(&rerr, 0.5).into();
        m["within_0.5m_1deg"] = (ok as f64 / terr.len() as f64).into();
        m["verified"] = (verified as f64 / terr.len() as f64).into();
    }
    let out = serde_json::json!({
        "pairs": spec.pairs.len(), "threads": rayon::current_num_threads(),
        "voxel_m": p.geometry.voxel, "methods": {"overlapd_point_to_plane": m},
    });
    println!("{out}");
    Ok(())
}
