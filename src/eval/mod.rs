//! Evaluation with the paper's protocol: KITTI-layout sequences, overlap ground truth, loop
//! closure and place-recognition metrics, and the report (JSON and plots).

pub mod dataset;
pub mod metrics;
pub mod overlap;
pub mod pose;
pub mod protocol;
pub mod report;
pub mod scan_context;

use crate::index::{Filter, Index};
use metrics::Candidates;
use rayon::prelude::*;
use std::collections::BTreeMap;

/// Loop-closure candidates as the paper's protocol searches them: each frame against the frames
/// more than `exclude_recent` before it, top `k` (frames with no database yet are left out).
pub fn loop_candidates(index: &Index, exclude_recent: usize, k: usize) -> BTreeMap<usize, Candidates> {
    loop_queries(index.len(), exclude_recent, |i, db| {
        let q = index.row(i).to_vec();
        index.search_seq(&q, k, &Filter::prefix(db)).into_iter().map(|h| (h.row, h.dist2)).collect()
    })
}

/// The loop-closure protocol over `n` frames for any descriptor: `search(i, db)` ranks frame
/// `i` against frames `0..db`, `db = i - exclude_recent`, for every frame that has a database.
pub fn loop_queries(
    n: usize,
    exclude_recent: usize,
    search: impl Fn(usize, usize) -> Candidates + Sync,
) -> BTreeMap<usize, Candidates> {
    (0..n)
        .into_par_iter()
        .filter_map(|i| {
            let db = i.checked_sub(exclude_recent).filter(|&db| db > 0)?;
            Some((i, search(i, db)))
        })
        .collect()
}

/// Where computed ground truth is cached: `SEQ_DIR/overlapd-gt/KEY.json` when the sequence is
/// writable, else `FALLBACK/KEY.json`.
pub fn cache_path(seq_dir: &std::path::Path, fallback: &std::path::Path, key: &str) -> std::path::PathBuf {
    let dir = seq_dir.join("overlapd-gt");
    if std::fs::create_dir_all(&dir).is_ok() {
        let probe = dir.join(".probe");
        if std::fs::write(&probe, b"").is_ok() {
            let _ = std::fs::remove_file(probe);
            return dir.join(format!("{key}.json"));
        }
    }
    fallback.join(format!("{key}.json"))
}

/// Ground truth (one list per frame) from `path` when it holds `n` entries, else computed and
/// written there.
pub fn cached_gt(
    path: &std::path::Path,
    n: usize,
    compute: impl FnOnce() -> crate::Result<Vec<Vec<usize>>>,
) -> crate::Result<Vec<Vec<usize>>> {
    if let Some(g) = std::fs::read_to_string(path)
        .ok()
        .and_then(|t| serde_json::from_str::<Vec<Vec<usize>>>(&t).ok())
        .filter(|g| g.len() == n)
    {
        tracing::info!(cache = %path.display(), "ground truth from cache");
        return Ok(g);
    }
    let g = compute()?;
    std::fs::write(path, serde_json::to_vec(&g).expect("serializable")).map_err(|e| crate::Error::io(path, e))?;
    Ok(g)
}

/// The cache key of loop ground truth with these settings.
pub fn loop_gt_key(p: &overlap::OverlapParams, threshold: f64, exclude_recent: usize, radius: f64) -> String {
    let norm = match p.normalization {
        overlap::Normalization::Query => "query",
        overlap::Normalization::Min => "min",
    };
    format!(
        "loop_tau{}_{}_max{}_thr{}_excl{}_r{}_{}",
        p.tau,
        norm,
        p.max_range,
        threshold,
        exclude_recent,
        radius,
        p.sensor.describe().replace(':', "_")
    )
}
