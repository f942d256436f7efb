//! The index's reduced copy: every row as 256 seven-bit codes with a per-row scale, scanned in
//! place of the `f32` rows, with a proven bound on the error of each approximate distance, so that
//! a search re-ranks only the rows that could still be in the exact `f32` top-k.
//!
//! A row `x` is stored as `x7 = round(x / s)` in `[-63, 63]` with `s = max|x_i| / 63`, and a
//! query `q` as `q7 = round(q / t)` in `[-63, 63]` with `t = max|q_i| / 63`. The integer product
//! `I = q7 . x7` is exact. With `x^ = s x7` and `q^ = t q7`:
//!
//! ```text
//! |q.x - q^.x^| = |q.(x - x^) + (q - q^).x^| <= |q| |x - x^| + |q - q^| |x^|
//! ```
//!
//! so `|q|^2 + |x|^2 - 2 s t I` is within `2 (|q| r_x + r_q |x^|)` of the exact squared distance,
//! where `r_x = |x - x^|` and `|x^|` are stored per row (rounded up) and `r_q = |q - q^|` is
//! computed per query; a relative slack covers the rounding of the `f32` distance the exact path
//! computes. The caller keeps the k smallest upper bounds and every row whose lower bound does
//! not exceed the k-th of them, then ranks those rows by their exact `f32` distance.
//!
//! **Layout and arithmetic.** Rows are stored in groups of 8, dimension-major in slices of 4:
//! one 32-byte vector holds 4 codes of each of the group's rows, as `x7 + 64` in `[1, 127]`. The
//! product of a query with a group is then 64 `vpmaddubsw` of such vectors against the query's 4
//! codes broadcast, and every lane stays one row's sum: no horizontal sums. A `vpmaddubsw` pair
//! is at most `2 * 127 * 63 = 16 002` in magnitude, so two slices are summed in 16-bit lanes
//! (32 004 < 2^15) before one `vpmaddwd` widens them: 96 multiply instructions per query and
//! group, where int16 queries against int8 rows took 128. The stored offset adds `64 * sum(q7)`,
//! which is subtracted. A scan takes two queries against two groups at a time. (Six-bit queries
//! would let four slices share a widening, 80 instructions, but their coarser bound let 3-4 times
//! as many rows through to the exact bound and the re-rank, which cost more than it saved.)
//!
//! **Prefilter.** Most rows are far from the k-th bound, so each group's 8 lower bounds are first
//! computed in `f32` with a margin of `1e-5 (|q|^2 + |x|^2)` below the `f64` bound (its rounding is
//! below `3e-6` of that), and only the lanes that can pass go through the `f64` bound and the
//! caller. Vectors whose squared norm is outside `[1e-30, 1e30]` (where `f32` could underflow or
//! overflow) skip the prefilter.

use crate::model::DESC_DIM;
use std::ops::Range;

/// Rows per group.
pub const GROUP: usize = 8;
/// Slices of 4 dimensions per row.
const SLICES: usize = DESC_DIM / 4;
/// Bytes of one group's codes.
const GROUP_BYTES: usize = GROUP * DESC_DIM;
/// Largest stored code magnitude, and the offset that makes a stored code unsigned.
const CODE_MAX: f32 = 63.0;
const CODE_OFFSET: i32 = 64;
/// Largest query code magnitude.
const QUERY_MAX: f32 = 63.0;
// two slices of `vpmaddubsw` pairs fit a 16-bit lane, and a whole product is exact in an f32
const _: () = assert!(2 * 2 * 127 * 63 <= i16::MAX as i32);
const _: () = assert!((DESC_DIM * 127 * 63) < 1 << 24);
/// Relative slack for the rounding of the exact path's `f32` distance (its error is below
/// `4e-6 * (|q|^2 + |x|^2)`), and an absolute one for its subnormal results.
const REL_SLACK: f64 = 2e-5;
const ABS_SLACK: f64 = 1e-36;
/// Rows or queries with a squared norm past this (or not finite) are never pruned: their `f32`
/// distances may overflow, and only the exact path knows how.
const HUGE: f64 = 1e30;
/// The prefilter's margin, relative to `|q|^2 + |x|^2`, and the squared norms it is used within.
const FILTER_MARGIN: f64 = 1e-5;
const FILTER_RANGE: Range<f64> = 1e-30..1e30;

/// Rounds a non-negative f64 up to an f32 that is not smaller.
fn up(v: f64) -> f32 {
    let f = v as f32;
    if (f as f64) < v {
        f32::from_bits(f.to_bits() + 1)
    } else {
        f
    }
}

/// Rounds a positive finite f64 down to an f32 that is not larger.
fn down(v: f64) -> f32 {
    let f = v as f32;
    if (f as f64) > v {
        f32::from_bits(f.to_bits() - 1)
    } else {
        f
    }
}

/// `a <= b`, or either is NaN: a NaN bound never prunes.
#[inline(always)]
fn not_above<T: PartialOrd>(a: T, b: T) -> bool {
    a.partial_cmp(&b) != Some(std::cmp::Ordering::Greater)
}

/// The rows' codes and what the bound needs of each row. The per-row vectors are padded to whole
/// groups with zeros.
#[derive(Clone, Debug, Default)]
pub struct Reduced {
    len: usize,
    codes: Vec<u8>,
    /// `s` per row.
    scale: Vec<f32>,
    /// `|x|^2` per row, from an f64 sum.
    norm2: Vec<f32>,
    /// `|x - x^|` per row, rounded up.
    resid: Vec<f32>,
    /// `|x^|` per row, rounded up.
    hat_norm: Vec<f32>,
    /// `|x|^2 (1 - REL_SLACK - FILTER_MARGIN)` rounded down, or minus infinity where the
    /// prefilter must pass the row.
    filt: Vec<f32>,
}

/// A query prepared for the scan.
pub struct Query {
    codes: [i8; DESC_DIM],
    /// `64 * sum(q7)`: what the stored codes' offset adds to every product.
    offset: i32,
    /// `t`.
    scale: f32,
    /// `|q|^2` (f64 sum) and `|q|` and `|q - q^|` (rounded up).
    norm2: f32,
    norm: f32,
    resid: f32,
    /// The prefilter's coefficients (none outside its range).
    filt: Option<QueryFilter>,
}

/// `L = c0 + filt_x - two_t (s_x I) - two_norm r_x - two_resid |x^|`.
#[derive(Clone, Copy)]
struct QueryFilter {
    c0: f32,
    two_t: f32,
    two_norm: f32,
    two_resid: f32,
}

/// What a scan reports to: each query's pruning threshold, and the rows within it.
pub trait Sink {
    /// The k-th smallest upper bound held for query `q` (infinite until k rows are held).
    fn threshold(&self, q: usize) -> f64;
    /// A row whose lower bound does not exceed the threshold.
    fn offer(&mut self, q: usize, row: usize, lower: f64, upper: f64);
}

/// What the bound needs of a vector quantized to codes in `[-max, max]` with the scale
/// `max|x_i| / max` (0 for a zero or non-finite vector): f64 sums of `|x|^2`, `|x - x^|^2` and
/// `|x^|^2`.
struct Quantized {
    scale: f32,
    norm2: f64,
    resid2: f64,
    hat2: f64,
}

impl Quantized {
    /// Quantizes `x`, handing each code to `code` with its dimension.
    fn new(x: &[f32], max: f32, mut code: impl FnMut(usize, i32)) -> Quantized {
        assert_eq!(x.len(), DESC_DIM);
        let m = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        let scale = if m > 0.0 && m.is_finite() { m / max } else { 0.0 };
        let (mut norm2, mut resid2, mut hat2) = (0f64, 0f64, 0f64);
        for (i, &v) in x.iter().enumerate() {
            let c = if scale > 0.0 { (v / scale).round().clamp(-max, max) } else { 0.0 };
            code(i, c as i32);
            let hat = scale as f64 * c as f64;
            let e = v as f64 - hat;
            norm2 += v as f64 * v as f64;
            resid2 += e * e;
            hat2 += hat * hat;
        }
        Quantized { scale, norm2, resid2, hat2 }
    }

    /// The prefilter's squared-norm term, `|x|^2 (1 - REL_SLACK - FILTER_MARGIN)` rounded down,
    /// for a vector inside its range (outside, `resid` may be infinite and `f32` may underflow).
    fn filter_norm2(&self) -> Option<f32> {
        FILTER_RANGE.contains(&self.norm2).then(|| down(self.norm2 * (1.0 - REL_SLACK - FILTER_MARGIN)))
    }

    /// `|x - x^|` rounded up; infinite for a huge vector, which is never pruned.
    fn resid(&self) -> f32 {
        if self.norm2 < HUGE {
            up(self.resid2.sqrt() * (1.0 + 1e-9))
        } else {
            f32::INFINITY
        }
    }
}

impl Query {
    pub fn new(q: &[f32]) -> Query {
        let mut codes = [0i8; DESC_DIM];
        let z = Quantized::new(q, QUERY_MAX, |i, c| codes[i] = c as i8);
        let sum: i32 = codes.iter().map(|&c| c as i32).sum();
        let (norm2, norm, resid) = (z.norm2 as f32, up(z.norm2.sqrt()), z.resid());
        let filt = z.filter_norm2().map(|c0| QueryFilter {
            c0,
            two_t: 2.0 * z.scale,
            two_norm: 2.0 * norm,
            two_resid: 2.0 * resid,
        });
        Query { codes, offset: CODE_OFFSET * sum, scale: z.scale, norm2, norm, resid, filt }
    }
}

impl Reduced {
    /// Appends one row.
    pub fn push(&mut self, x: &[f32]) {
        if self.len.is_multiple_of(GROUP) {
            self.codes.resize(self.codes.len() + GROUP_BYTES, 0);
            for v in self.per_row() {
                v.resize(v.len() + GROUP, 0.0);
            }
        }
        let (i, base) = (self.len, (self.len / GROUP) * GROUP_BYTES + (self.len % GROUP) * 4);
        let codes = &mut self.codes;
        let z = Quantized::new(x, CODE_MAX, |d, c| codes[base + (d / 4) * 32 + d % 4] = (c + CODE_OFFSET) as u8);
        self.scale[i] = z.scale;
        self.norm2[i] = z.norm2 as f32;
        self.resid[i] = z.resid();
        self.hat_norm[i] = up(z.hat2.sqrt() * (1.0 + 1e-9));
        self.filt[i] = z.filter_norm2().unwrap_or(f32::NEG_INFINITY);
        self.len += 1;
    }

    /// Builds the copy of row-major rows.
    pub fn from_rows(data: &[f32]) -> Reduced {
        use rayon::prelude::*;
        let n = data.len() / DESC_DIM;
        // parts of whole groups, so that they concatenate
        let parts: Vec<Reduced> = data
            .par_chunks(DESC_DIM * 4096)
            .map(|c| {
                let mut r = Reduced::with_capacity(c.len() / DESC_DIM);
                c.chunks_exact(DESC_DIM).for_each(|x| r.push(x));
                r
            })
            .collect();
        let mut out = Reduced::with_capacity(n);
        for mut p in parts {
            out.len += p.len;
            out.codes.extend_from_slice(&p.codes);
            for (o, v) in out.per_row().into_iter().zip(p.per_row()) {
                o.extend_from_slice(v);
            }
        }
        out
    }

    fn with_capacity(n: usize) -> Reduced {
        let rows = n.next_multiple_of(GROUP);
        let mut r = Reduced { codes: Vec::with_capacity(rows * DESC_DIM), ..Reduced::default() };
        for v in r.per_row() {
            v.reserve_exact(rows);
        }
        r
    }

    /// The per-row vectors, each padded to whole groups.
    fn per_row(&mut self) -> [&mut Vec<f32>; 5] {
        [&mut self.scale, &mut self.norm2, &mut self.resid, &mut self.hat_norm, &mut self.filt]
    }

    /// Removes row `i` by moving the last row into its place, as the index does.
    pub fn swap_remove(&mut self, i: usize) {
        assert!(i < self.len, "row {i} of {}", self.len);
        let last = self.len - 1;
        let lane = |r: usize| (r / GROUP) * GROUP_BYTES + (r % GROUP) * 4;
        if i != last {
            let (to, from) = (lane(i), lane(last));
            for s in 0..SLICES {
                self.codes.copy_within(from + s * 32..from + s * 32 + 4, to + s * 32);
            }
        }
        for v in self.per_row() {
            v[i] = v[last];
            v[last] = 0.0;
        }
        self.len = last;
        if last.is_multiple_of(GROUP) {
            let groups = last / GROUP;
            self.codes.truncate(groups * GROUP_BYTES);
            for v in self.per_row() {
                v.truncate(groups * GROUP);
            }
        } else {
            let from = lane(last);
            for s in 0..SLICES {
                self.codes[from + s * 32..from + s * 32 + 4].fill(0);
            }
        }
    }

    /// Bytes held.
    pub fn resident_bytes(&self) -> usize {
        self.codes.len() + 20 * self.scale.len()
    }

    /// The `f64` bounds on the exact `f32` distance from `q` to row `i`, given their integer
    /// product.
    #[inline]
    fn bounds(&self, q: &Query, i: usize, dot: i32) -> (f64, f64) {
        let (qn2, qn, qr, t) = (q.norm2 as f64, q.norm as f64, q.resid as f64, q.scale as f64);
        let x2 = self.norm2[i] as f64;
        let a = qn2 + x2 - 2.0 * (t * self.scale[i] as f64) * dot as f64;
        let e = 2.0 * (qn * self.resid[i] as f64 + qr * self.hat_norm[i] as f64) + REL_SLACK * (qn2 + x2) + ABS_SLACK;
        // inf * 0 for a huge vector against a zero one: never prune it
        let e = if e.is_nan() { f64::INFINITY } else { e };
        (a - e, a + e)
    }

    /// Scans `rows` for every query of `qs`: each row whose lower bound does not exceed its
    /// query's threshold is offered to `sink` (`q` being the query's place in `qs`).
    pub fn scan(&self, qs: &[Query], rows: Range<usize>, sink: &mut impl Sink) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU has AVX2 and FMA.
            return unsafe { self.scan_avx2(qs, rows, sink) };
        }
        self.scan_with::<Portable>(qs, rows, sink)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn scan_avx2(&self, qs: &[Query], rows: Range<usize>, sink: &mut impl Sink) {
        self.scan_with::<avx2::Avx2>(qs, rows, sink)
    }

    #[inline(always)]
    fn scan_with<K: Kernel>(&self, qs: &[Query], rows: Range<usize>, sink: &mut impl Sink) {
        let rows = rows.start..rows.end.min(self.len);
        if rows.is_empty() || qs.is_empty() {
            return;
        }
        let mut tau: Vec<f32> = (0..qs.len()).map(|q| up(sink.threshold(q))).collect();
        let (first, end) = (rows.start / GROUP, rows.end.div_ceil(GROUP));
        let mut g = first;
        while g < end {
            // two groups at a time share each query's broadcasts; a lone query reads one group at
            // a time (one stream)
            let two = g + 1 < end && qs.len() > 1;
            let x = &self.codes[g * GROUP_BYTES..(g + 1 + two as usize) * GROUP_BYTES];
            let mut a = 0;
            while a < qs.len() {
                let pair = a + 1 < qs.len();
                let mut dots = [[[0i32; GROUP]; 2]; 2];
                match (pair, two) {
                    (true, true) => K::products::<2, 2>(&qs[a..a + 2], x, &mut dots),
                    (true, false) => K::products::<2, 1>(&qs[a..a + 2], x, &mut dots),
                    (false, true) => K::products::<1, 2>(&qs[a..a + 1], x, &mut dots),
                    (false, false) => K::products::<1, 1>(&qs[a..a + 1], x, &mut dots),
                }
                for (j, dq) in dots.iter().enumerate().take(1 + pair as usize) {
                    for (h, d) in dq.iter().enumerate().take(1 + two as usize) {
                        let qi = a + j;
                        self.admit::<K>(&qs[qi], qi, g + h, d, &rows, &mut tau[qi], sink);
                    }
                }
                a += 1 + pair as usize;
            }
            g += 1 + two as usize;
        }
    }

    /// Offers the rows of group `g` that pass the prefilter and the `f64` bound.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn admit<K: Kernel>(
        &self,
        q: &Query,
        qi: usize,
        g: usize,
        dots: &[i32; GROUP],
        rows: &Range<usize>,
        tau: &mut f32,
        sink: &mut impl Sink,
    ) {
        let base = g * GROUP;
        let mut lanes: u32 = match &q.filt {
            Some(f) => K::prefilter(self, f, q.offset, base, dots, *tau),
            None => 0xff,
        };
        // lanes outside the scanned rows (and the padding of the last group)
        if base < rows.start {
            lanes &= 0xff << (rows.start - base);
        }
        if base + GROUP > rows.end {
            lanes &= 0xff >> (base + GROUP - rows.end);
        }
        while lanes != 0 {
            let j = lanes.trailing_zeros() as usize;
            lanes &= lanes - 1;
            let (lower, upper) = self.bounds(q, base + j, dots[j] - q.offset);
            // a NaN bound (huge vectors) is offered, as the pruner keeps it
            if not_above(lower, sink.threshold(qi)) {
                sink.offer(qi, base + j, lower, upper);
                *tau = up(sink.threshold(qi));
            }
        }
    }
}

/// The products and the prefilter, for one instruction set. Every kernel computes the same
/// integers; prefilters may differ in rounding, all within the margin.
trait Kernel {
    /// `dots[j][h][r]`: the raw product (offset included) of query `qs[j]` with row `r` of the
    /// `h`-th of the `R` groups in `x`.
    fn products<const Q: usize, const R: usize>(qs: &[Query], x: &[u8], dots: &mut [[[i32; GROUP]; 2]; 2]);
    /// The lanes of the group at row `base` whose `f32` lower bound may be within `tau`.
    fn prefilter(red: &Reduced, f: &QueryFilter, offset: i32, base: usize, dots: &[i32; GROUP], tau: f32) -> u32;
}

struct Portable;

impl Kernel for Portable {
    fn products<const Q: usize, const R: usize>(qs: &[Query], x: &[u8], dots: &mut [[[i32; GROUP]; 2]; 2]) {
        for (j, q) in qs.iter().enumerate().take(Q) {
            for (h, xg) in x.chunks_exact(GROUP_BYTES).enumerate().take(R) {
                for (r, d) in dots[j][h].iter_mut().enumerate() {
                    *d = (0..DESC_DIM).map(|i| q.codes[i] as i32 * xg[(i / 4) * 32 + r * 4 + i % 4] as i32).sum();
                }
            }
        }
    }

    fn prefilter(red: &Reduced, f: &QueryFilter, offset: i32, base: usize, dots: &[i32; GROUP], tau: f32) -> u32 {
        let mut lanes = 0;
        for (j, &d) in dots.iter().enumerate() {
            let i = base + j;
            let si = red.scale[i] * (d - offset) as f32;
            let l = f.c0 + red.filt[i] - f.two_t * si - f.two_norm * red.resid[i] - f.two_resid * red.hat_norm[i];
            if not_above(l, tau) {
                lanes |= 1 << j;
            }
        }
        lanes
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Kernel, Query, QueryFilter, Reduced, GROUP, GROUP_BYTES, SLICES};
    use std::arch::x86_64::*;

    pub struct Avx2;

    impl Kernel for Avx2 {
        #[inline(always)]
        fn products<const Q: usize, const R: usize>(qs: &[Query], x: &[u8], dots: &mut [[[i32; GROUP]; 2]; 2]) {
            assert!(qs.len() >= Q && x.len() >= R * GROUP_BYTES);
            // SAFETY: only reached from `Reduced::scan_avx2`, on a CPU with AVX2; the query and
            // row pointers hold DESC_DIM and R * GROUP_BYTES bytes (asserted).
            unsafe {
                let acc = tile::<Q, R>(std::array::from_fn(|j| qs[j].codes.as_ptr()), x.as_ptr());
                for j in 0..Q {
                    for h in 0..R {
                        _mm256_storeu_si256(dots[j][h].as_mut_ptr() as *mut __m256i, acc[j][h]);
                    }
                }
            }
        }

        #[inline(always)]
        fn prefilter(red: &Reduced, f: &QueryFilter, offset: i32, base: usize, dots: &[i32; GROUP], tau: f32) -> u32 {
            assert!(base + GROUP <= red.scale.len());
            // SAFETY: as above; the per-row vectors hold whole groups, so base .. base + 8 is
            // in bounds of each (asserted for the scale, and all have the same length).
            unsafe {
                let ld = |v: &Vec<f32>| _mm256_loadu_ps(v.as_ptr().add(base));
                let d =
                    _mm256_sub_epi32(_mm256_loadu_si256(dots.as_ptr() as *const __m256i), _mm256_set1_epi32(offset));
                let si = _mm256_mul_ps(ld(&red.scale), _mm256_cvtepi32_ps(d));
                let l = _mm256_add_ps(_mm256_set1_ps(f.c0), ld(&red.filt));
                let l = _mm256_fnmadd_ps(_mm256_set1_ps(f.two_t), si, l);
                let l = _mm256_fnmadd_ps(_mm256_set1_ps(f.two_norm), ld(&red.resid), l);
                let l = _mm256_fnmadd_ps(_mm256_set1_ps(f.two_resid), ld(&red.hat_norm), l);
                // not greater, unordered: a NaN passes
                _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_NGT_UQ>(l, _mm256_set1_ps(tau))) as u32
            }
        }
    }

    /// Queries `q` (4-code slices) against `R` consecutive groups at `x`.
    ///
    /// # Safety
    /// The CPU has AVX2; each `q[j]` holds `DESC_DIM` codes and `x` `R * GROUP_BYTES` bytes.
    #[target_feature(enable = "avx2")]
    #[inline]
    unsafe fn tile<const Q: usize, const R: usize>(q: [*const i8; Q], x: *const u8) -> [[__m256i; R]; Q] {
        let ones = _mm256_set1_epi16(1);
        let mut acc = [[_mm256_setzero_si256(); R]; Q];
        for b in (0..SLICES).step_by(4) {
            // SAFETY (all loads): b + 3 < SLICES, so every slice read is inside its row group
            // and every 4-code read inside its query.
            let xs: [[__m256i; 4]; R] = std::array::from_fn(|h| {
                std::array::from_fn(|s| _mm256_loadu_si256(x.add(h * GROUP_BYTES + (b + s) * 32) as *const __m256i))
            });
            for j in 0..Q {
                let qv: [__m256i; 4] =
                    std::array::from_fn(|s| _mm256_set1_epi32((q[j].add((b + s) * 4) as *const i32).read_unaligned()));
                for h in 0..R {
                    let t0 = _mm256_maddubs_epi16(xs[h][0], qv[0]);
                    let t1 = _mm256_maddubs_epi16(xs[h][1], qv[1]);
                    let t2 = _mm256_maddubs_epi16(xs[h][2], qv[2]);
                    let t3 = _mm256_maddubs_epi16(xs[h][3], qv[3]);
                    let s01 = _mm256_madd_epi16(_mm256_add_epi16(t0, t1), ones);
                    let s23 = _mm256_madd_epi16(_mm256_add_epi16(t2, t3), ones);
                    acc[j][h] = _mm256_add_epi32(acc[j][h], _mm256_add_epi32(s01, s23));
                }
            }
        }
        acc
    }

    #[cfg(test)]
    pub fn tile_for_test<const Q: usize, const R: usize>(
        q: [&[i8; super::DESC_DIM]; Q],
        x: &[u8],
    ) -> [[[i32; 8]; R]; Q] {
        assert!(std::arch::is_x86_feature_detected!("avx2") && x.len() >= R * GROUP_BYTES);
        // SAFETY: checked above.
        unsafe {
            let acc = tile::<Q, R>(q.map(|c| c.as_ptr()), x.as_ptr());
            acc.map(|r| r.map(|v| std::mem::transmute::<__m256i, [i32; 8]>(v)))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed | 1;
        (0..n * DESC_DIM)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// Offers everything (threshold infinite) and records it.
    struct All(Vec<(usize, usize, f64, f64)>);
    impl Sink for All {
        fn threshold(&self, _: usize) -> f64 {
            f64::INFINITY
        }
        fn offer(&mut self, q: usize, row: usize, lower: f64, upper: f64) {
            self.0.push((q, row, lower, upper));
        }
    }

    /// The exact integer product of query codes with row `r`'s stored codes.
    fn naive(q: &[i8; DESC_DIM], red: &Reduced, r: usize) -> i32 {
        let base = (r / GROUP) * GROUP_BYTES + (r % GROUP) * 4;
        (0..DESC_DIM).map(|i| q[i] as i32 * red.codes[base + (i / 4) * 32 + i % 4] as i32).sum()
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn the_kernels_are_exact_at_the_extremes() {
        // the largest products of both signs, and random codes, through every tile shape
        let mut s = 7u64;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 33) as i64
        };
        let mut cases: Vec<([i8; DESC_DIM], Vec<u8>)> = vec![
            ([63; DESC_DIM], vec![127; 2 * GROUP_BYTES]),
            ([-63; DESC_DIM], vec![127; 2 * GROUP_BYTES]),
            ([-63; DESC_DIM], vec![1; 2 * GROUP_BYTES]),
        ];
        for _ in 0..30 {
            let q = std::array::from_fn(|_| (next() % 127 - 63) as i8);
            cases.push((q, (0..2 * GROUP_BYTES).map(|_| (next() % 127 + 1) as u8).collect()));
        }
        for (q, x) in &cases {
            let q2: [i8; DESC_DIM] = std::array::from_fn(|i| q[DESC_DIM - 1 - i]);
            let want = |q: &[i8; DESC_DIM], h: usize, r: usize| -> i32 {
                (0..DESC_DIM).map(|i| q[i] as i32 * x[h * GROUP_BYTES + (i / 4) * 32 + r * 4 + i % 4] as i32).sum()
            };
            let qs = [q, &q2];
            let mk = |c: &[i8; DESC_DIM]| {
                let mut qq = Query::new(&[1.0; DESC_DIM]);
                qq.codes = *c;
                qq
            };
            let queries = [mk(q), mk(&q2)];
            let mut dots = [[[0i32; GROUP]; 2]; 2];
            Portable::products::<2, 2>(&queries, x, &mut dots);
            for j in 0..2 {
                for h in 0..2 {
                    for r in 0..GROUP {
                        assert_eq!(dots[j][h][r], want(qs[j], h, r));
                    }
                }
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                assert_eq!(
                    avx2::tile_for_test::<2, 2>([q, &q2], x),
                    [[dots[0][0], dots[0][1]], [dots[1][0], dots[1][1]]]
                );
                assert_eq!(avx2::tile_for_test::<1, 2>([q], x), [[dots[0][0], dots[0][1]]]);
                assert_eq!(avx2::tile_for_test::<2, 1>([q, &q2], x), [[dots[0][0]], [dots[1][0]]]);
                assert_eq!(avx2::tile_for_test::<1, 1>([&q2], x), [[dots[1][0]]]);
            }
        }
        assert_eq!(cases[0].1.len(), 2 * GROUP_BYTES);
    }

    #[test]
    fn the_bound_holds_on_random_and_scaled_rows() {
        for (seed, scale) in [(1u64, 1.0f32), (2, 1e-3), (3, 40.0), (4, 1e-20), (5, 1e20)] {
            let n = 203;
            let data: Vec<f32> = rows(n, seed).iter().map(|v| v * scale).collect();
            let red = Reduced::from_rows(&data);
            let qs: Vec<Query> = rows(5, seed ^ 99).chunks_exact(DESC_DIM).map(Query::new).collect();
            let raw = rows(5, seed ^ 99);
            for range in [0..n, 3..n, 5..200, 17..18] {
                let mut all = All(Vec::new());
                red.scan(&qs, range.clone(), &mut all);
                assert_eq!(all.0.len(), 5 * range.len(), "every row of {range:?} offered once per query");
                for &(qi, r, lo, hi) in &all.0 {
                    assert!(range.contains(&r));
                    let q = &raw[qi * DESC_DIM..(qi + 1) * DESC_DIM];
                    let d = crate::index::dist2(q, &data[r * DESC_DIM..(r + 1) * DESC_DIM]) as f64;
                    // (a huge row's lower bound is NaN, which never prunes)
                    assert!(not_above(lo, d) && d <= hi, "row {r}: exact {d}, bounds {lo} .. {hi}");
                    // and the bound is useful: a small fraction of the distance
                    assert!(
                        hi - lo <= 0.1 * d || !(1e-10..1e10).contains(&scale),
                        "row {r}: bounds {lo} .. {hi}, exact {d}"
                    );
                }
            }
        }
    }

    #[test]
    #[allow(clippy::needless_range_loop)]
    fn the_prefilter_passes_every_row_the_f64_bound_passes() {
        // the threshold at each row's own f64 lower bound, the tightest that must pass it
        for (seed, scale) in [(11u64, 1.0f32), (12, 3e-12), (13, 7e11), (14, 1e-14), (15, 1e14)] {
            let n = 64;
            let mut data: Vec<f32> = rows(n, seed).iter().map(|v| v * scale).collect();
            // rows of mixed scale, and one with a single large component
            for (r, f) in [(3usize, 1e3f32), (9, 1e-3)] {
                data[r * DESC_DIM..(r + 1) * DESC_DIM].iter_mut().for_each(|v| *v *= f);
            }
            data[20 * DESC_DIM + 5] *= 300.0;
            let red = Reduced::from_rows(&data);
            for q in rows(4, seed ^ 5).chunks_exact(DESC_DIM) {
                let q: Vec<f32> = q.iter().map(|v| v * scale).collect();
                let qq = Query::new(&q);
                let Some(f) = &qq.filt else { panic!("a query of scale {scale} is outside the prefilter's range") };
                for g in 0..n / GROUP {
                    let mut dots = [0i32; GROUP];
                    for (j, d) in dots.iter_mut().enumerate() {
                        *d = naive(&qq.codes, &red, g * GROUP + j);
                    }
                    for j in 0..GROUP {
                        let (lo, _) = red.bounds(&qq, g * GROUP + j, dots[j] - qq.offset);
                        let tau = up(lo);
                        let mut kernels = vec![Portable::prefilter(&red, f, qq.offset, g * GROUP, &dots, tau)];
                        #[cfg(target_arch = "x86_64")]
                        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                            kernels.push(<avx2::Avx2 as Kernel>::prefilter(&red, f, qq.offset, g * GROUP, &dots, tau));
                        }
                        for lanes in kernels {
                            assert!(lanes & (1 << j) != 0, "scale {scale}, row {}: lower {lo} refused", g * GROUP + j);
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn vectors_outside_the_prefilters_range_skip_it() {
        for scale in [1e-17f32, 1e17, 0.0] {
            let q: Vec<f32> = rows(1, 3).iter().map(|v| v * scale).collect();
            assert!(Query::new(&q).filt.is_none(), "query of scale {scale}");
            let red = Reduced::from_rows(&q);
            assert_eq!(red.filt[0], f32::NEG_INFINITY, "row of scale {scale}");
        }
        let mut q = rows(1, 3);
        q[7] = f32::NAN;
        assert!(Query::new(&q).filt.is_none());
        assert!(Query::new(&rows(1, 3)).filt.is_some());
    }

    #[test]
    fn push_and_swap_remove_keep_the_copy_of_the_rows() {
        let data = rows(21, 8);
        let mut red = Reduced::default();
        let mut live: Vec<usize> = Vec::new();
        for (i, x) in data.chunks_exact(DESC_DIM).enumerate() {
            red.push(x);
            live.push(i);
        }
        for i in [3usize, 19, 0, 7, 16, 5] {
            let i = i.min(live.len() - 1);
            red.swap_remove(i);
            live.swap_remove(i);
        }
        let kept: Vec<f32> = live.iter().flat_map(|&i| data[i * DESC_DIM..(i + 1) * DESC_DIM].to_vec()).collect();
        let fresh = Reduced::from_rows(&kept);
        assert_eq!(red.len, 15);
        assert_eq!(red.codes, fresh.codes);
        assert_eq!(red.scale, fresh.scale);
        assert_eq!(red.filt, fresh.filt);
        for _ in 0..15 {
            red.swap_remove(0);
        }
        assert_eq!((red.len, red.codes.len(), red.scale.len()), (0, 0, 0));
    }
}
