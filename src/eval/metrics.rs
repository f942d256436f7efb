//! The paper's metrics, computed exactly as the reference evaluation does (see the `protocol`
//! of `../shared/golden/metrics_loop_closure.json`).
//!
//! Loop closure over frames `0..N`: a query `i` searches the frames more than 100 back; its
//! top-1 candidate `(j, d)` (squared L2) is accepted at threshold `t` when `d <= t`. The PR curve
//! sweeps `t = 0, 0.0001, .., 0.9999` over queries `150..=N-2`; precision is 1 when there is no
//! false positive, recall 1 when there is no false negative. AUC integrates the (recall,
//! precision) points sorted by recall descending (ties by precision descending) with the
//! trapezoidal rule. F1max = max `2pr / (p + r + 1e-10)`. Recall@N over queries `0..=N-2` with a
//! non-empty ground truth: the fraction whose top N contain a true loop. Recall@1% is Recall@N
//! with N = max(1, floor(N_frames / 100)).

use serde::Serialize;
use std::collections::{BTreeMap, HashSet};

/// One query's ranked candidates: (frame, squared L2 distance), nearest first.
pub type Candidates = Vec<(usize, f32)>;

/// The loop-closure figures of the paper's table.
#[derive(Clone, Debug, Serialize)]
pub struct LoopClosure {
    pub auc: f64,
    pub f1_max: f64,
    pub recall_at_1: f64,
    pub recall_at_1_percent: f64,
    pub recall_at_1_percent_n: usize,
    /// Recall@N for N = 1..=K.
    pub recall_at: BTreeMap<usize, f64>,
    /// Queries with at least one true loop.
    pub num_queries: usize,
    /// (threshold, precision, recall) at every threshold.
    pub pr_curve: Vec<(f64, f64, f64)>,
}

/// Number of PR thresholds, `t = k * 0.0001`.
pub const THRESHOLDS: usize = 10_000;

/// Loop-closure metrics from ground truth and candidates (by query frame; missing = no database).
pub fn loop_closure(
    num_frames: usize,
    gt: &[Vec<usize>],
    candidates: &BTreeMap<usize, Candidates>,
    k: usize,
) -> LoopClosure {
    let gts: Vec<HashSet<usize>> = gt.iter().map(|g| g.iter().copied().collect()).collect();
    let last = num_frames.saturating_sub(2);
    let (pr_curve, auc, f1_max) =
        precision_recall((150..=last).filter(|&i| i < gts.len()), &gts, |i| candidates.get(&i));
    let queries: Vec<usize> = (0..=last).filter(|&i| i < gts.len() && !gts[i].is_empty()).collect();
    let n_percent = ((num_frames as f64 * 0.01).floor() as usize).max(1);
    summarize(&queries, &gts, |i| candidates.get(&i), k, n_percent, (pr_curve, auc, f1_max))
}

/// Recall@N over `queries` (those with a true match) for N = 1..=k and N = `n_percent`, with
/// the PR figures, as one [`LoopClosure`].
fn summarize<'a>(
    queries: &[usize],
    gts: &[HashSet<usize>],
    candidates: impl Fn(usize) -> Option<&'a Candidates>,
    k: usize,
    n_percent: usize,
    (pr_curve, auc, f1_max): (Vec<(f64, f64, f64)>, f64, f64),
) -> LoopClosure {
    let recall_n = |n: usize| -> f64 {
        if queries.is_empty() {
            return 0.0;
        }
        let hits = queries
            .iter()
            .filter(|&&i| candidates(i).is_some_and(|c| c.iter().take(n).any(|(j, _)| gts[i].contains(j))))
            .count();
        hits as f64 / queries.len() as f64
    };
    LoopClosure {
        auc,
        f1_max,
        recall_at_1: recall_n(1),
        recall_at_1_percent: recall_n(n_percent),
        recall_at_1_percent_n: n_percent,
        recall_at: (1..=k).map(|n| (n, recall_n(n))).collect(),
        num_queries: queries.len(),
        pr_curve,
    }
}

/// The PR curve over `queries` (each judged by its top-1 candidate), its AUC and F1max.
pub fn precision_recall<'a>(
    queries: impl Iterator<Item = usize>,
    gts: &[HashSet<usize>],
    candidates: impl Fn(usize) -> Option<&'a Candidates>,
) -> (Vec<(f64, f64, f64)>, f64, f64) {
    // (top-1 distance, whether it is a true loop, whether the query has any) per query
    let tops: Vec<(Option<f32>, bool, bool)> = queries
        .map(|i| {
            let top = candidates(i).and_then(|c| c.first());
            (top.map(|t| t.1), top.is_some_and(|t| gts[i].contains(&t.0)), !gts[i].is_empty())
        })
        .collect();
    let mut pr_curve = Vec::with_capacity(THRESHOLDS);
    for step in 0..THRESHOLDS {
        let t = step as f64 * 0.0001;
        let (mut tp, mut fp, mut fneg) = (0usize, 0usize, 0usize);
        for &(d, correct, has_loop) in &tops {
            match d {
                // rejected (or no database at all): a miss if there was a loop
                Some(d) if (d as f64) <= t => {
                    if correct {
                        tp += 1
                    } else {
                        fp += 1
                    }
                }
                _ => fneg += has_loop as usize,
            }
        }
        let precision = if fp == 0 { 1.0 } else { tp as f64 / (tp + fp) as f64 };
        let recall = if fneg == 0 { 1.0 } else { tp as f64 / (tp + fneg) as f64 };
        pr_curve.push((t, precision, recall));
    }
    let f1_max = pr_curve.iter().map(|&(_, p, r)| 2.0 * p * r / (p + r + 1e-10)).fold(0.0, f64::max);
    let mut pts: Vec<(f64, f64)> = pr_curve.iter().map(|&(_, p, r)| (r, p)).collect();
    pts.sort_by(|a, b| b.0.total_cmp(&a.0).then(b.1.total_cmp(&a.1)));
    let auc: f64 = pts.windows(2).map(|w| (w[0].0 - w[1].0) * (w[0].1 + w[1].1) / 2.0).sum();
    (pr_curve, auc, f1_max)
}

/// Place recognition between a database and a query sequence (the paper's Haomo protocol):
/// Recall@N over queries with at least one true reference, Recall@1% of the database size, and
/// the PR curve of the top-1 candidates over all queries.
pub fn place_recognition(db_size: usize, truth: &[Vec<usize>], candidates: &[Candidates], k: usize) -> LoopClosure {
    let gts: Vec<HashSet<usize>> = truth.iter().map(|g| g.iter().copied().collect()).collect();
    let (pr_curve, auc, f1_max) = precision_recall(0..truth.len(), &gts, |q| candidates.get(q));
    let qs: Vec<usize> = (0..truth.len()).filter(|&q| !truth[q].is_empty()).collect();
    let n_percent = ((db_size as f64 * 0.01).floor() as usize).max(1);
    summarize(&qs, &gts, |q| candidates.get(q), k, n_percent, (pr_curve, auc, f1_max))
}
