//! Exact top-k search by L2 distance over a map's descriptors, with filters.
//!
//! One contiguous row-major `f32` matrix of descriptors. A single query is one pass over the
//! rows (a lane loop the compiler vectorizes, AVX2 when present), split across threads, each
//! keeping its own top-k; a batch of queries goes through one faer product per block of rows
//! (`|q|^2 + |x|^2 - 2 q.x`), keeps a slightly larger candidate set and re-ranks it with the
//! exact difference formula, so both paths return exactly what [`naive_search`] returns. Ties are
//! broken by row, lower first. Distances are squared L2 inside; the APIs report L2.

use crate::model::DESC_DIM;
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;
use std::ops::Range;

/// One search hit: the row in the index and the squared L2 distance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub row: usize,
    pub dist2: f32,
}

/// Which rows a search may return.
#[derive(Clone, Default)]
pub struct Filter<'a> {
    /// Only rows in this range (`None`: all rows). Loop closure uses a prefix.
    pub rows: Option<Range<usize>>,
    /// A predicate on the row, for metadata filters (session, pose prior).
    pub keep: Option<&'a (dyn Fn(usize) -> bool + Sync)>,
}

impl Filter<'_> {
    /// No restriction.
    pub fn all() -> Filter<'static> {
        Filter::default()
    }

    /// Rows `0..n` only.
    pub fn prefix(n: usize) -> Filter<'static> {
        Filter { rows: Some(0..n), keep: None }
    }

    fn range(&self, len: usize) -> Range<usize> {
        match &self.rows {
            Some(r) => r.start.min(len)..r.end.min(len),
            None => 0..len,
        }
    }

    fn admits(&self, row: usize) -> bool {
        self.keep.is_none_or(|f| f(row))
    }
}

/// Descriptors as one row-major matrix; rows are appended in insertion order.
#[derive(Clone, Debug, Default)]
pub struct Index {
    data: Vec<f32>,
    /// `|x|^2` per row, for the batch path's product formula.
    norms: Vec<f32>,
}

fn norm2(x: &[f32]) -> f32 {
    x.iter().map(|v| v * v).sum()
}

/// Orders hits by distance, then row.
fn better(a: &Hit, b: &Hit) -> bool {
    a.dist2 < b.dist2 || (a.dist2 == b.dist2 && a.row < b.row)
}

/// A bounded top-k: the k best hits seen, kept sorted (k is small).
struct TopK {
    k: usize,
    hits: Vec<Hit>,
}

impl TopK {
    fn new(k: usize) -> Self {
        TopK { k, hits: Vec::with_capacity(k + 1) }
    }

    /// The distance a new hit must beat (infinite until k hits are held).
    #[inline]
    fn bound(&self) -> f32 {
        if self.hits.len() < self.k {
            f32::INFINITY
        } else {
            self.hits[self.k - 1].dist2
        }
    }

    #[inline]
    fn push(&mut self, h: Hit) {
        if self.k == 0 || (self.hits.len() == self.k && !better(&h, &self.hits[self.k - 1])) {
            return;
        }
        let pos = self.hits.partition_point(|x| better(x, &h));
        self.hits.insert(pos, h);
        self.hits.truncate(self.k);
    }

    fn merge(mut self, other: TopK) -> TopK {
        for h in other.hits {
            self.push(h);
        }
        self
    }
}

#[inline(always)]
fn dist2_impl(a: &[f32], b: &[f32]) -> f32 {
    let mut s = [0f32; 8];
    for (ca, cb) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for i in 0..8 {
            let d = ca[i] - cb[i];
            s[i] += d * d;
        }
    }
    let tail: f32 =
        a.chunks_exact(8).remainder().iter().zip(b.chunks_exact(8).remainder()).map(|(x, y)| (x - y) * (x - y)).sum();
    ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7])) + tail
}

#[inline(always)]
fn scan_rows_impl(q: &[f32], data: &[f32], first_row: usize, filter: &Filter<'_>, top: &mut TopK) {
    for (i, x) in data.chunks_exact(DESC_DIM).enumerate() {
        let d = dist2_impl(q, x);
        if d <= top.bound() && filter.admits(first_row + i) {
            top.push(Hit { row: first_row + i, dist2: d });
        }
    }
}

crate::simd_dispatch!(
    /// The squared L2 distance used everywhere (a fixed summation order, so every path agrees).
    pub fn dist2_into(a: &[f32], b: &[f32], out: &mut f32) => dist2_into_impl
);

#[inline(always)]
fn dist2_into_impl(a: &[f32], b: &[f32], out: &mut f32) {
    *out = dist2_impl(a, b);
}

/// Squared L2 distance with the index's summation order.
pub fn dist2(a: &[f32], b: &[f32]) -> f32 {
    let mut d = 0.0;
    dist2_into(a, b, &mut d);
    d
}

fn scan_rows(q: &[f32], data: &[f32], first_row: usize, filter: &Filter<'_>, top: &mut TopK) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn avx2(q: &[f32], data: &[f32], first_row: usize, filter: &Filter<'_>, top: &mut TopK) {
            scan_rows_impl(q, data, first_row, filter, top)
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has the features the copy is compiled for.
            return unsafe { avx2(q, data, first_row, filter, top) };
        }
    }
    scan_rows_impl(q, data, first_row, filter, top)
}

impl Index {
    /// An empty index.
    pub fn new() -> Index {
        Index::default()
    }

    /// Builds an index from row-major descriptors.
    pub fn from_rows(data: Vec<f32>) -> Index {
        assert_eq!(data.len() % DESC_DIM, 0, "descriptor matrix width");
        let norms = data.par_chunks_exact(DESC_DIM).map(norm2).collect();
        Index { data, norms }
    }

    /// Appends one descriptor; returns its row.
    pub fn push(&mut self, d: &[f32]) -> usize {
        assert_eq!(d.len(), DESC_DIM);
        self.data.extend_from_slice(d);
        self.norms.push(norm2(d));
        self.len() - 1
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.data.len() / DESC_DIM
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * DESC_DIM..(i + 1) * DESC_DIM]
    }

    /// Removes row `i` by moving the last row into its place (the caller remaps ids).
    pub fn swap_remove(&mut self, i: usize) {
        let last = self.len() - 1;
        if i != last {
            let (head, tail) = self.data.split_at_mut(last * DESC_DIM);
            head[i * DESC_DIM..(i + 1) * DESC_DIM].copy_from_slice(&tail[..DESC_DIM]);
        }
        self.data.truncate(last * DESC_DIM);
        self.norms.swap_remove(i);
    }

    /// The `k` nearest admitted rows to `q`, nearest first, split across the current rayon pool.
    pub fn search(&self, q: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Hit> {
        assert_eq!(q.len(), DESC_DIM);
        let range = self.range_of(filter);
        let rows = range.len();
        let threads = rayon::current_num_threads().max(1);
        let chunk = rows.div_ceil(threads).max(4096);
        if rows <= chunk {
            return self.search_range(q, k, filter, range);
        }
        let parts: Vec<TopK> = (0..rows.div_ceil(chunk))
            .into_par_iter()
            .map(|c| {
                let start = range.start + c * chunk;
                let end = (start + chunk).min(range.end);
                let mut top = TopK::new(k);
                scan_rows(q, &self.data[start * DESC_DIM..end * DESC_DIM], start, filter, &mut top);
                top
            })
            .collect();
        parts.into_iter().fold(TopK::new(k), TopK::merge).hits
    }

    /// [`Index::search`] on the calling thread only (for callers that parallelize over queries).
    pub fn search_seq(&self, q: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Hit> {
        self.search_range(q, k, filter, self.range_of(filter))
    }

    fn range_of(&self, filter: &Filter<'_>) -> Range<usize> {
        filter.range(self.len())
    }

    fn search_range(&self, q: &[f32], k: usize, filter: &Filter<'_>, range: Range<usize>) -> Vec<Hit> {
        let mut top = TopK::new(k);
        scan_rows(q, &self.data[range.start * DESC_DIM..range.end * DESC_DIM], range.start, filter, &mut top);
        top.hits
    }

    /// The `k` nearest admitted rows for each of `nq` queries (row-major `nq x 256`): faer
    /// products over blocks of rows, then an exact re-rank of the candidates.
    pub fn search_batch(&self, queries: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Vec<Hit>> {
        assert_eq!(queries.len() % DESC_DIM, 0);
        let nq = queries.len() / DESC_DIM;
        let range = self.range_of(filter);
        if nq == 0 || k == 0 || range.is_empty() {
            return vec![Vec::new(); nq];
        }
        let qn: Vec<f32> = queries.chunks_exact(DESC_DIM).map(norm2).collect();
        // candidates by the product formula: a generous count, re-ranked exactly below
        let kc = k + 8;
        const BLOCK: usize = 8192;
        let blocks: Vec<Range<usize>> =
            (range.start..range.end).step_by(BLOCK).map(|s| s..(s + BLOCK).min(range.end)).collect();
        let qmat = MatRef::from_row_major_slice(queries, nq, DESC_DIM);
        let per_block: Vec<Vec<TopK>> = blocks
            .par_iter()
            .map(|b| {
                let rows = b.len();
                let x = MatRef::from_row_major_slice(&self.data[b.start * DESC_DIM..b.end * DESC_DIM], rows, DESC_DIM);
                let mut dots = vec![0f32; nq * rows];
                matmul(
                    MatMut::from_row_major_slice_mut(&mut dots, nq, rows),
                    Accum::Replace,
                    qmat,
                    x.transpose(),
                    1.0,
                    Par::Seq,
                );
                let xn = &self.norms[b.start..b.end];
                (0..nq)
                    .map(|qi| {
                        let mut top = TopK::new(kc);
                        for (j, (&dot, &xnj)) in dots[qi * rows..(qi + 1) * rows].iter().zip(xn).enumerate() {
                            let d = qn[qi] + xnj - 2.0 * dot;
                            if d <= top.bound() && filter.admits(b.start + j) {
                                top.push(Hit { row: b.start + j, dist2: d });
                            }
                        }
                        top
                    })
                    .collect()
            })
            .collect();
        (0..nq)
            .into_par_iter()
            .map(|qi| {
                let q = &queries[qi * DESC_DIM..(qi + 1) * DESC_DIM];
                let mut cand: Vec<Hit> = Vec::new();
                let mut merged = TopK::new(kc);
                for b in &per_block {
                    for h in &b[qi].hits {
                        merged.push(*h);
                    }
                }
                // the product formula errs by at most ~1e-5 on unit-scale vectors; anything within
                // that slack of the k-th candidate is re-ranked exactly
                let kth =
                    merged.hits.get(k.min(merged.hits.len()).saturating_sub(1)).map_or(f32::INFINITY, |h| h.dist2);
                let slack = 1e-4 * (1.0 + qn[qi]);
                let complete = merged.hits.len() < kc || merged.hits[kc - 1].dist2 > kth + slack;
                if complete {
                    cand.extend(merged.hits.iter().filter(|h| h.dist2 <= kth + slack));
                    let mut top = TopK::new(k);
                    for h in cand {
                        top.push(Hit { row: h.row, dist2: dist2(q, self.row(h.row)) });
                    }
                    top.hits
                } else {
                    // too many near-ties for the candidate set: answer this query exactly
                    self.search_seq(q, k, filter)
                }
            })
            .collect()
    }
}

/// The reference: every admitted row's distance, sorted by (distance, row). For tests.
pub fn naive_search(data: &[f32], q: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Hit> {
    let n = data.len() / DESC_DIM;
    let mut all: Vec<Hit> = filter
        .range(n)
        .filter(|&r| filter.admits(r))
        .map(|r| Hit { row: r, dist2: dist2(q, &data[r * DESC_DIM..(r + 1) * DESC_DIM]) })
        .collect();
    all.sort_by(|a, b| a.dist2.total_cmp(&b.dist2).then(a.row.cmp(&b.row)));
    all.truncate(k);
    all
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn random_rows(n: usize, seed: u64, distinct: usize) -> Vec<f32> {
        // `distinct` different rows repeated, so ties are common
        let mut s = seed | 1;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        let base: Vec<Vec<f32>> = (0..distinct.max(1))
            .map(|_| {
                let v: Vec<f32> = (0..DESC_DIM).map(|_| next()).collect();
                let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                v.into_iter().map(|x| x / n).collect()
            })
            .collect();
        (0..n).flat_map(|i| base[(i * 7919) % base.len()].clone()).collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
        #[test]
        fn single_and_batch_equal_the_naive_reference(n in 1usize..20000, distinct in 1usize..500, k in 1usize..40, seed in any::<u64>(), start in 0usize..100, every in 1usize..4) {
            let data = random_rows(n, seed, distinct);
            let idx = Index::from_rows(data.clone());
            let keep = move |r: usize| r % every == 0;
            let filters = [Filter::all(), Filter::prefix(n / 2), Filter { rows: Some(start..n), keep: Some(&keep) }];
            let queries = random_rows(5, seed ^ 0xabc, 5);
            for f in &filters {
                let batch = idx.search_batch(&queries, k, f);
                for (qi, q) in queries.chunks_exact(DESC_DIM).enumerate() {
                    let want = naive_search(&data, q, k, f);
                    prop_assert_eq!(&idx.search(q, k, f), &want);
                    prop_assert_eq!(&idx.search_seq(q, k, f), &want);
                    prop_assert_eq!(&batch[qi], &want);
                }
                // a stored row queried exactly: distance 0 and all its duplicates tie, by row
                let q = idx.row(n - 1).to_vec();
                prop_assert_eq!(idx.search(&q, k, f), naive_search(&data, &q, k, f));
            }
        }
    }

    #[test]
    fn swap_remove_moves_the_last_row() {
        let mut idx = Index::from_rows(random_rows(3, 1, 3));
        let last = idx.row(2).to_vec();
        idx.swap_remove(0);
        assert_eq!(idx.len(), 2);
        assert_eq!(idx.row(0), &last[..]);
    }
}
