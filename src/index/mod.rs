//! Exact top-k search by L2 distance over a map's descriptors, with filters.
//!
//! One contiguous row-major `f32` matrix of descriptors, and beside it a reduced copy (seven bits
//! per value and a per-row scale, `reduced.rs`) that the searches scan instead: a quarter of the
//! memory traffic and integer products, with a proven bound on each approximate distance. A
//! search keeps the k smallest upper bounds and every row whose lower bound is within the k-th of
//! them, then ranks those rows by their exact `f32` distance, so every path returns exactly what
//! [`naive_search`] returns. A single query splits the rows across threads; a batch of queries
//! splits them likewise and scans each part for every query of the batch at once. Ties are broken
//! by row, lower first. Distances are squared L2 inside; the APIs report L2.

mod reduced;
pub use reduced::{kernel as search_kernel, KernelChoice};

use reduced::{Query, Reduced};

use crate::model::DESC_DIM;
use rayon::prelude::*;
use std::ops::Range;
use std::sync::atomic::{AtomicU64, Ordering};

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
    /// The reduced copy the searches scan.
    reduced: Reduced,
}

/// Orders f64 bounds (never NaN) for the heap of upper bounds.
#[derive(Clone, Copy)]
struct Bound(f64);
impl PartialEq for Bound {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == std::cmp::Ordering::Equal
    }
}
impl Eq for Bound {}
impl PartialOrd for Bound {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Bound {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

/// One pass of the reduced scan: the k smallest upper bounds of admitted rows, and the admitted
/// rows whose lower bound did not exceed the k-th of them when they were seen.
struct Pruner {
    k: usize,
    uppers: std::collections::BinaryHeap<Bound>,
    cands: Vec<(usize, f64)>,
    /// Candidates held before the next pruning; doubles when pruning keeps most of them (many
    /// near-duplicates), so a pass stays linear.
    prune_at: usize,
}

impl Pruner {
    fn new(k: usize) -> Pruner {
        Pruner {
            k,
            uppers: std::collections::BinaryHeap::with_capacity(k + 1),
            cands: Vec::new(),
            prune_at: 2 * k + 4096,
        }
    }

    /// The k-th smallest upper bound so far (infinite until k rows are held).
    #[inline]
    fn threshold(&self) -> f64 {
        if self.uppers.len() < self.k {
            f64::INFINITY
        } else {
            self.uppers.peek().map_or(f64::INFINITY, |b| b.0)
        }
    }

    /// Takes one row with its bounds.
    #[inline]
    fn offer(&mut self, row: usize, lo: f64, hi: f64, filter: &Filter<'_>) {
        let t = self.threshold();
        if lo > t || !filter.admits(row) {
            return;
        }
        self.cands.push((row, lo));
        if self.uppers.len() < self.k {
            self.uppers.push(Bound(hi));
        } else if hi < t {
            self.uppers.pop();
            self.uppers.push(Bound(hi));
        }
        if self.cands.len() >= self.prune_at {
            let t = self.threshold();
            self.cands.retain(|c| c.1 <= t);
            self.prune_at = (2 * self.cands.len()).max(2 * self.k + 4096);
        }
    }
}

/// One scan's pruners, one per query, behind the reduced copy's [`reduced::Sink`]. Each query may
/// also have a ceiling shared by the scans of other rows: the least k-th upper bound any of them
/// holds, which bounds the final top-k as well (it is held by k rows).
struct Pruners<'a, 'f> {
    ps: &'a mut [Pruner],
    filter: &'a Filter<'f>,
    /// f64 bits of each query's shared ceiling (non-negative, so ordered as integers).
    ceilings: Option<&'a [AtomicU64]>,
}

impl reduced::Sink for Pruners<'_, '_> {
    #[inline]
    fn threshold(&self, q: usize) -> f64 {
        let own = self.ps[q].threshold();
        match self.ceilings {
            Some(c) => own.min(f64::from_bits(c[q].load(Ordering::Relaxed))),
            None => own,
        }
    }

    #[inline]
    fn offer(&mut self, q: usize, row: usize, lower: f64, upper: f64) {
        let p = &mut self.ps[q];
        let before = p.threshold();
        p.offer(row, lower, upper, self.filter);
        let after = p.threshold();
        // a locked update only when it lowers the shared ceiling (which other threads read)
        if let Some(c) = self.ceilings {
            if after < before && after >= 0.0 && after < f64::from_bits(c[q].load(Ordering::Relaxed)) {
                c[q].fetch_min(after.to_bits(), Ordering::Relaxed);
            }
        }
    }
}

impl Pruner {
    /// Joins the passes over disjoint rows, ranks the surviving candidates exactly.
    fn finish(parts: Vec<Pruner>, k: usize, q: &[f32], index: &Index) -> Vec<Hit> {
        let mut uppers: Vec<f64> = parts.iter().flat_map(|p| p.uppers.iter().map(|b| b.0)).collect();
        uppers.sort_by(|a, b| a.total_cmp(b));
        let t = uppers.get(k.wrapping_sub(1)).copied().unwrap_or(f64::INFINITY);
        let mut top = TopK::new(k);
        for p in &parts {
            for &(row, lower) in &p.cands {
                if lower <= t {
                    top.push(Hit { row, dist2: dist2(q, index.row(row)) });
                }
            }
        }
        top.hits
    }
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
        let reduced = Reduced::from_rows(&data);
        Index { data, reduced }
    }

    /// Appends one descriptor; returns its row.
    pub fn push(&mut self, d: &[f32]) -> usize {
        assert_eq!(d.len(), DESC_DIM);
        self.data.extend_from_slice(d);
        self.reduced.push(d);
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
        self.reduced.swap_remove(i);
    }

    /// Bytes held: the `f32` rows and the reduced copy.
    pub fn resident_bytes(&self) -> usize {
        4 * self.data.len() + self.reduced.resident_bytes()
    }

    /// `range` split into one part per thread of the current rayon pool (parts of at least 4096
    /// rows, so a small range stays one part).
    fn thread_parts(range: Range<usize>) -> Vec<Range<usize>> {
        let threads = rayon::current_num_threads().max(1);
        let chunk = range.len().div_ceil(threads).max(4096);
        range.clone().step_by(chunk).map(|start| start..(start + chunk).min(range.end)).collect()
    }

    /// The `k` nearest admitted rows to `q`, nearest first, split across the current rayon pool.
    pub fn search(&self, q: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Hit> {
        assert_eq!(q.len(), DESC_DIM);
        let range = self.range_of(filter);
        let parts = Self::thread_parts(range.clone());
        if parts.len() <= 1 || k == 0 {
            return self.search_range(q, k, filter, range);
        }
        let query = [Query::new(q)];
        let ceiling = [AtomicU64::new(f64::INFINITY.to_bits())];
        let parts: Vec<Pruner> = parts
            .into_par_iter()
            .map(|rows| {
                let mut p = [Pruner::new(k)];
                self.reduced.scan(&query, rows, &mut Pruners { ps: &mut p, filter, ceilings: Some(&ceiling) });
                let [p] = p;
                p
            })
            .collect();
        Pruner::finish(parts, k, q, self)
    }

    /// [`Index::search`] on the calling thread only (for callers that parallelize over queries).
    pub fn search_seq(&self, q: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Hit> {
        self.search_range(q, k, filter, self.range_of(filter))
    }

    fn range_of(&self, filter: &Filter<'_>) -> Range<usize> {
        filter.range(self.len())
    }

    fn search_range(&self, q: &[f32], k: usize, filter: &Filter<'_>, range: Range<usize>) -> Vec<Hit> {
        assert_eq!(q.len(), DESC_DIM);
        if k == 0 {
            return Vec::new();
        }
        let mut p = [Pruner::new(k)];
        self.reduced.scan(&[Query::new(q)], range, &mut Pruners { ps: &mut p, filter, ceilings: None });
        Pruner::finish(Vec::from(p), k, q, self)
    }

    /// The `k` nearest admitted rows to `q` by a plain scan of the `f32` rows (the path the
    /// reduced copy replaced; kept for comparison in benchmarks).
    pub fn search_f32(&self, q: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Hit> {
        assert_eq!(q.len(), DESC_DIM);
        let parts: Vec<TopK> = Self::thread_parts(self.range_of(filter))
            .into_par_iter()
            .map(|Range { start, end }| {
                let mut top = TopK::new(k);
                scan_rows(q, &self.data[start * DESC_DIM..end * DESC_DIM], start, filter, &mut top);
                top
            })
            .collect();
        parts.into_iter().fold(TopK::new(k), TopK::merge).hits
    }

    /// The `k` nearest admitted rows for each of `nq` queries (row-major `nq x 256`): the rows
    /// split into a few parts per thread, each part scanned for every query at once (two rows'
    /// groups against two queries at a time, so each group is read once per batch), then an exact
    /// re-rank of each query's candidates.
    pub fn search_batch(&self, queries: &[f32], k: usize, filter: &Filter<'_>) -> Vec<Vec<Hit>> {
        self.search_batch_using(reduced::kernel(), queries, k, filter)
    }

    /// [`Index::search_batch`] with a given scan kernel, for comparing them.
    pub fn search_batch_using(
        &self,
        kernel: KernelChoice,
        queries: &[f32],
        k: usize,
        filter: &Filter<'_>,
    ) -> Vec<Vec<Hit>> {
        assert_eq!(queries.len() % DESC_DIM, 0);
        let nq = queries.len() / DESC_DIM;
        let range = self.range_of(filter);
        if nq == 0 || k == 0 || range.is_empty() {
            return vec![Vec::new(); nq];
        }
        let prepared: Vec<Query> = queries.chunks_exact(DESC_DIM).map(Query::new).collect();
        // a few parts per thread, so that a slow thread does not hold the batch; each part keeps
        // its queries' thresholds from its first rows to its last
        let threads = rayon::current_num_threads().max(1);
        let chunk = range.len().div_ceil(4 * threads).max(4096).next_multiple_of(reduced::GROUP);
        let parts: Vec<Range<usize>> =
            (range.start..range.end).step_by(chunk).map(|s| s..(s + chunk).min(range.end)).collect();
        let ceilings: Vec<AtomicU64> = (0..nq).map(|_| AtomicU64::new(f64::INFINITY.to_bits())).collect();
        let mut per_part: Vec<Vec<Pruner>> = parts
            .into_par_iter()
            .map(|rows| {
                let mut ps: Vec<Pruner> = (0..nq).map(|_| Pruner::new(k)).collect();
                self.reduced.scan_using(
                    kernel,
                    &prepared,
                    rows,
                    &mut Pruners { ps: &mut ps, filter, ceilings: Some(&ceilings) },
                );
                ps
            })
            .collect();
        // regroup by query: each query's passes over every part
        let mut by_query: Vec<Vec<Pruner>> = (0..nq).map(|_| Vec::with_capacity(per_part.len())).collect();
        for ps in per_part.iter_mut() {
            for (qi, p) in ps.drain(..).enumerate() {
                by_query[qi].push(p);
            }
        }
        by_query
            .into_par_iter()
            .enumerate()
            .map(|(qi, parts)| Pruner::finish(parts, k, &queries[qi * DESC_DIM..(qi + 1) * DESC_DIM], self))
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

    /// `clusters` random unit centres, each row a centre plus noise of about `noise` per value
    /// (near-duplicates for a small `noise`), renormalised.
    fn clustered_rows(n: usize, seed: u64, clusters: usize, noise: f32) -> Vec<f32> {
        let centres = random_rows(clusters.max(1), seed, clusters.max(1));
        let jitter = random_rows(n, seed ^ 0x5eed, n.max(1));
        let mut out = Vec::with_capacity(n * DESC_DIM);
        for i in 0..n {
            let c = &centres[(i % clusters.max(1)) * DESC_DIM..][..DESC_DIM];
            let j = &jitter[i * DESC_DIM..(i + 1) * DESC_DIM];
            let v: Vec<f32> = c.iter().zip(j).map(|(a, b)| a + noise * b).collect();
            let m = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            out.extend(v.iter().map(|x| x / m));
        }
        out
    }

    fn check_against_naive(
        data: &[f32],
        queries: &[f32],
        k: usize,
        start: usize,
        every: usize,
    ) -> Result<(), TestCaseError> {
        let n = data.len() / DESC_DIM;
        let idx = Index::from_rows(data.to_vec());
        let keep = move |r: usize| r.is_multiple_of(every);
        let filters = [Filter::all(), Filter::prefix(n / 2), Filter { rows: Some(start..n), keep: Some(&keep) }];
        for f in &filters {
            let batch = idx.search_batch(queries, k, f);
            // and every other kernel this CPU has
            let others: Vec<Vec<Vec<Hit>>> = [KernelChoice::Vnni, KernelChoice::Avx2, KernelChoice::Portable]
                .into_iter()
                .filter(|c| c.available())
                .map(|c| idx.search_batch_using(c, queries, k, f))
                .collect();
            for (qi, q) in queries.chunks_exact(DESC_DIM).enumerate() {
                for other in &others {
                    prop_assert_eq!(&other[qi], &batch[qi]);
                }
                let want = naive_search(data, q, k, f);
                prop_assert_eq!(&idx.search(q, k, f), &want);
                prop_assert_eq!(&idx.search_seq(q, k, f), &want);
                prop_assert_eq!(&idx.search_f32(q, k, f), &want);
                prop_assert_eq!(&batch[qi], &want);
            }
            // a stored row queried exactly: distance 0 and all its duplicates tie, by row
            let q = idx.row(n - 1).to_vec();
            prop_assert_eq!(idx.search(&q, k, f), naive_search(data, &q, k, f));
        }
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]
        #[test]
        fn single_and_batch_equal_the_naive_reference(n in 1usize..20000, distinct in 1usize..500, k in 1usize..40, seed in any::<u64>(), start in 0usize..100, every in 1usize..4) {
            let data = random_rows(n, seed, distinct);
            let queries = random_rows(5, seed ^ 0xabc, 5);
            check_against_naive(&data, &queries, k, start, every)?;
        }

        #[test]
        fn clustered_and_near_duplicate_rows_equal_the_naive_reference(n in 1usize..12000, clusters in 1usize..50, noise_exp in 1i32..7, k in 1usize..40, seed in any::<u64>(), start in 0usize..100, every in 1usize..4) {
            // noise 1e-1 .. 1e-6 per value: clusters down to rows equal but for rounding
            let noise = 10f32.powi(-noise_exp);
            let data = clustered_rows(n, seed, clusters, noise);
            // queries: near a centre, and halfway between two stored rows
            let mut queries = clustered_rows(3, seed, clusters, noise * 0.5);
            let (a, b) = (&data[..DESC_DIM], &data[(n - 1) * DESC_DIM..]);
            queries.extend(a.iter().zip(b).map(|(x, y)| 0.5 * (x + y)));
            check_against_naive(&data, &queries, k, start, every)?;
        }

        #[test]
        fn rows_of_any_scale_equal_the_naive_reference(n in 1usize..3000, exp in -30i32..30, k in 1usize..20, seed in any::<u64>()) {
            let s = 2f32.powi(exp);
            let data: Vec<f32> = random_rows(n, seed, n).iter().map(|v| v * s).collect();
            let queries: Vec<f32> = random_rows(3, seed ^ 7, 3).iter().map(|v| v * s).collect();
            check_against_naive(&data, &queries, k, 0, 1)?;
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
