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
//! With AVX-512 VNNI, `vpdpbusd` does a slice's unsigned-by-signed products and their sum in one
//! instruction, and a 512-bit one does two slices: 32 instructions per query and group, 4 queries
//! against 4 groups at a time (the `vnni` module). The kernel is chosen at run time ([`kernel`]).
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

/// The scan's instruction set: the best the CPU has, or the one `OVERLAPD_SEARCH_KERNEL` names
/// (`vnni`, `avx2` or `portable`, for comparing them; a kernel the CPU lacks is refused with a
/// warning and the best one used).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelChoice {
    Vnni,
    Avx2,
    Portable,
}

impl KernelChoice {
    pub fn name(self) -> &'static str {
        match self {
            KernelChoice::Vnni => "avx512-vnni",
            KernelChoice::Avx2 => "avx2",
            KernelChoice::Portable => "portable",
        }
    }

    /// Whether this CPU can run it.
    pub fn available(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let avx2 = has!("avx2") && has!("fma");
            match self {
                KernelChoice::Vnni => {
                    avx2 && has!("avx512f") && has!("avx512bw") && has!("avx512vl") && has!("avx512vnni")
                }
                KernelChoice::Avx2 => avx2,
                KernelChoice::Portable => true,
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == KernelChoice::Portable
        }
    }
}

/// The kernel scans use, chosen once.
pub fn kernel() -> KernelChoice {
    static CHOICE: std::sync::OnceLock<KernelChoice> = std::sync::OnceLock::new();
    *CHOICE.get_or_init(|| {
        let (k, warning) = choose(std::env::var("OVERLAPD_SEARCH_KERNEL").ok().as_deref());
        if let Some(w) = warning {
            tracing::warn!("{w}");
        }
        k
    })
}

/// The kernel `want` names (`vnni` or `avx512-vnni`, `avx2`, `portable`), or the best this CPU
/// has, with a warning where `want` names none or one the CPU cannot run.
fn choose(want: Option<&str>) -> (KernelChoice, Option<String>) {
    let all = [KernelChoice::Vnni, KernelChoice::Avx2, KernelChoice::Portable];
    let best = all.into_iter().find(|k| k.available()).unwrap_or(KernelChoice::Portable);
    let Some(want) = want else { return (best, None) };
    match all.into_iter().find(|k| k.name() == want || (want == "vnni" && *k == KernelChoice::Vnni)) {
        Some(k) if k.available() => (k, None),
        Some(k) => (
            best,
            Some(format!("OVERLAPD_SEARCH_KERNEL={want}: this CPU cannot run {}; using {}", k.name(), best.name())),
        ),
        None => (
            best,
            Some(format!(
                "OVERLAPD_SEARCH_KERNEL={want} is not a kernel (vnni, avx2 or portable); using {}",
                best.name()
            )),
        ),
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
        self.scan_using(kernel(), qs, rows, sink)
    }

    /// [`Reduced::scan`] with a given kernel (the portable one where the CPU cannot run it).
    pub fn scan_using(&self, k: KernelChoice, qs: &[Query], rows: Range<usize>, sink: &mut impl Sink) {
        let k = if k.available() { k } else { KernelChoice::Portable };
        match k {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `available` found AVX-512 F, BW, VL and VNNI, AVX2 and FMA on this CPU.
            KernelChoice::Vnni => unsafe { self.scan_vnni(qs, rows, sink) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: `available` found AVX2 and FMA on this CPU.
            KernelChoice::Avx2 => unsafe { self.scan_avx2(qs, rows, sink) },
            _ => self.scan_with::<Portable>(qs, rows, sink),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn scan_avx2(&self, qs: &[Query], rows: Range<usize>, sink: &mut impl Sink) {
        self.scan_with::<avx2::Avx2>(qs, rows, sink)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,avx512f,avx512bw,avx512vl,avx512vnni")]
    unsafe fn scan_vnni(&self, qs: &[Query], rows: Range<usize>, sink: &mut impl Sink) {
        self.scan_with::<vnni::Vnni>(qs, rows, sink)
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
            // as many groups as the kernel's tile takes share each query's broadcasts; a lone
            // query reads one group at a time (one stream)
            let groups = [4, 2, 1]
                .into_iter()
                .find(|&t| t <= K::GROUPS && g + t <= end && (t == 1 || qs.len() > 1))
                .unwrap_or(1);
            // the tile's lanes (bit 8 h + r for row r of its h-th group) inside the scanned
            // rows, which also leaves out the padding of the last group
            let (lo, hi) = (rows.start.saturating_sub(g * GROUP), (rows.end - g * GROUP).min(groups * GROUP));
            let inside = (u32::MAX >> (32 - hi)) & (u32::MAX << lo);
            let mut a = 0;
            while a < qs.len() {
                // as many queries as the kernel's tile takes (a power of two)
                let take = [4, 2, 1].into_iter().find(|&t| t <= K::QUERIES && a + t <= qs.len()).unwrap_or(1);
                let mut dots: Dots = [[[0i32; GROUP]; 4]; 4];
                let (q, t) = (&qs[a..a + take], &tau[a..a + take]);
                let lanes = match (take, groups) {
                    (4, 4) => K::screen::<4, 4>(self, q, g, t, &mut dots),
                    (4, 2) => K::screen::<4, 2>(self, q, g, t, &mut dots),
                    (4, _) => K::screen::<4, 1>(self, q, g, t, &mut dots),
                    (2, 4) => K::screen::<2, 4>(self, q, g, t, &mut dots),
                    (2, 2) => K::screen::<2, 2>(self, q, g, t, &mut dots),
                    (2, _) => K::screen::<2, 1>(self, q, g, t, &mut dots),
                    (_, 4) => K::screen::<1, 4>(self, q, g, t, &mut dots),
                    (_, 2) => K::screen::<1, 2>(self, q, g, t, &mut dots),
                    (_, _) => K::screen::<1, 1>(self, q, g, t, &mut dots),
                };
                for (j, &l) in lanes.iter().enumerate().take(take) {
                    if l & inside != 0 {
                        let qi = a + j;
                        self.admit(&qs[qi], qi, g, &dots[j], l & inside, &mut tau[qi], sink);
                    }
                }
                a += take;
            }
            g += groups;
        }
    }

    /// Offers the rows of the tile at group `g` whose `lanes` (bit 8 h + r) passed the
    /// prefilter and pass the `f64` bound.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn admit(
        &self,
        q: &Query,
        qi: usize,
        g: usize,
        dots: &[[i32; GROUP]; 4],
        mut lanes: u32,
        tau: &mut f32,
        sink: &mut impl Sink,
    ) {
        while lanes != 0 {
            let l = lanes.trailing_zeros() as usize;
            lanes &= lanes - 1;
            let row = g * GROUP + l;
            let (lower, upper) = self.bounds(q, row, dots[l / GROUP][l % GROUP] - q.offset);
            // a NaN bound (huge vectors) is offered, as the pruner keeps it
            if not_above(lower, sink.threshold(qi)) {
                sink.offer(qi, row, lower, upper);
                *tau = up(sink.threshold(qi));
            }
        }
    }
}

/// The products and the prefilter, for one instruction set. Every kernel computes the same
/// integers; prefilters may differ in rounding, all within the margin.
trait Kernel {
    /// The most queries and groups its tile takes at a time (1, 2 or 4 each).
    const QUERIES: usize;
    const GROUPS: usize;
    /// `dots[j][h][r]`: the raw product (offset included) of query `qs[j]` with row `r` of the
    /// `h`-th of the `R` groups in `x`, for the first `Q` queries of `qs`.
    fn products<const Q: usize, const R: usize>(qs: &[Query], x: &[u8], dots: &mut Dots);
    /// The lanes of the group at row `base` whose `f32` lower bound may be within `tau`.
    fn prefilter(red: &Reduced, f: &QueryFilter, offset: i32, base: usize, dots: &[i32; GROUP], tau: f32) -> u32;

    /// The products of the first `Q` queries of `qs` with the `R` groups from group `g` into
    /// `dots`, and for each query the lanes (bit `8 h + r` for row `r` of the `h`-th group) whose
    /// `f32` lower bound may be within its `tau` (all for a query without a prefilter).
    #[inline(always)]
    fn screen<const Q: usize, const R: usize>(
        red: &Reduced,
        qs: &[Query],
        g: usize,
        tau: &[f32],
        dots: &mut Dots,
    ) -> [u32; 4] {
        Self::products::<Q, R>(qs, &red.codes[g * GROUP_BYTES..(g + R) * GROUP_BYTES], dots);
        let mut lanes = [0u32; 4];
        for (j, (q, l)) in qs.iter().zip(&mut lanes).enumerate().take(Q) {
            for (h, d) in dots[j].iter().enumerate().take(R) {
                let m = match &q.filt {
                    Some(f) => Self::prefilter(red, f, q.offset, (g + h) * GROUP, d, tau[j]),
                    None => 0xff,
                };
                *l |= m << (GROUP * h);
            }
        }
        lanes
    }
}

/// A tile's products: up to 4 queries against up to 4 groups.
type Dots = [[[i32; GROUP]; 4]; 4];

struct Portable;

impl Kernel for Portable {
    const QUERIES: usize = 2;
    const GROUPS: usize = 2;

    fn products<const Q: usize, const R: usize>(qs: &[Query], x: &[u8], dots: &mut Dots) {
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
    use super::{Dots, Kernel, Query, QueryFilter, Reduced, GROUP, GROUP_BYTES, SLICES};
    use std::arch::x86_64::*;

    pub struct Avx2;

    impl Kernel for Avx2 {
        const QUERIES: usize = 2;
        const GROUPS: usize = 2;

        #[inline(always)]
        fn products<const Q: usize, const R: usize>(qs: &[Query], x: &[u8], dots: &mut Dots) {
            assert!(qs.len() >= Q && x.len() >= R * GROUP_BYTES);
            // SAFETY: only reached from `Reduced::scan_avx2`, on a CPU with AVX2; the query and
            // row pointers hold DESC_DIM and R * GROUP_BYTES bytes (asserted).
            unsafe {
                let acc = tile::<Q, R>(std::array::from_fn(|j| qs[j].codes.as_ptr()), x.as_ptr());
                store(acc, dots);
            }
        }

        #[inline(always)]
        fn prefilter(red: &Reduced, f: &QueryFilter, offset: i32, base: usize, dots: &[i32; GROUP], tau: f32) -> u32 {
            prefilter(red, f, offset, base, dots, tau)
        }
    }

    /// A tile's products (query j, group h) into `dots`; the VNNI kernel shares it. Only called
    /// from code compiled for (at least) AVX2, on a CPU that has it.
    #[inline(always)]
    pub unsafe fn store<const Q: usize, const R: usize>(acc: [[__m256i; R]; Q], dots: &mut Dots) {
        for j in 0..Q {
            for h in 0..R {
                // SAFETY: `dots[j][h]` holds 8 lanes; the caller runs on a CPU with AVX2
                unsafe { _mm256_storeu_si256(dots[j][h].as_mut_ptr() as *mut __m256i, acc[j][h]) };
            }
        }
    }

    /// The prefilter in AVX2 and FMA, which the VNNI kernel shares. Only called from code
    /// compiled for (at least) AVX2 and FMA, on a CPU that has them.
    #[inline(always)]
    pub fn prefilter(red: &Reduced, f: &QueryFilter, offset: i32, base: usize, dots: &[i32; GROUP], tau: f32) -> u32 {
        assert!(base + GROUP <= red.scale.len());
        // SAFETY: the callers are the AVX2 and VNNI kernels, reached only from `scan_avx2` and
        // `scan_vnni` on a CPU with AVX2 and FMA (or from tests that check for them); the
        // per-row vectors hold whole groups, so base .. base + 8 is in bounds of each (asserted
        // for the scale, and all have the same length).
        unsafe {
            let ld = |v: &Vec<f32>| _mm256_loadu_ps(v.as_ptr().add(base));
            let d = _mm256_sub_epi32(_mm256_loadu_si256(dots.as_ptr() as *const __m256i), _mm256_set1_epi32(offset));
            let si = _mm256_mul_ps(ld(&red.scale), _mm256_cvtepi32_ps(d));
            let l = _mm256_add_ps(_mm256_set1_ps(f.c0), ld(&red.filt));
            let l = _mm256_fnmadd_ps(_mm256_set1_ps(f.two_t), si, l);
            let l = _mm256_fnmadd_ps(_mm256_set1_ps(f.two_norm), ld(&red.resid), l);
            let l = _mm256_fnmadd_ps(_mm256_set1_ps(f.two_resid), ld(&red.hat_norm), l);
            // not greater, unordered: a NaN passes
            _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_NGT_UQ>(l, _mm256_set1_ps(tau))) as u32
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

/// AVX-512 VNNI: `vpdpbusd` multiplies 4 unsigned row codes by 4 signed query codes and adds
/// the sum to a 32-bit lane, so that one 512-bit instruction does two slices of a group, where
/// AVX2 takes three for one. With the 32 vector registers of AVX-512, a tile is 4 queries against
/// 4 groups.
#[cfg(target_arch = "x86_64")]
mod vnni {
    use super::{Dots, Kernel, Query, QueryFilter, Reduced, GROUP, GROUP_BYTES, SLICES};
    use std::arch::x86_64::*;

    pub struct Vnni;

    impl Kernel for Vnni {
        const QUERIES: usize = 4;
        const GROUPS: usize = 4;

        #[inline(always)]
        fn products<const Q: usize, const R: usize>(qs: &[Query], x: &[u8], dots: &mut Dots) {
            assert!(qs.len() >= Q && x.len() >= R * GROUP_BYTES);
            // SAFETY: only reached from `Reduced::scan_vnni`, on a CPU with AVX-512 VNNI and VL;
            // the query and row pointers hold DESC_DIM and R * GROUP_BYTES bytes (asserted).
            unsafe {
                let acc = tile::<Q, R>(std::array::from_fn(|j| qs[j].codes.as_ptr()), x.as_ptr());
                super::avx2::store(acc, dots);
            }
        }

        #[inline(always)]
        fn prefilter(red: &Reduced, f: &QueryFilter, offset: i32, base: usize, dots: &[i32; GROUP], tau: f32) -> u32 {
            super::avx2::prefilter(red, f, offset, base, dots, tau)
        }

        /// The prefilter of two groups at a time in 16 lanes, from the products in registers.
        #[inline(always)]
        fn screen<const Q: usize, const R: usize>(
            red: &Reduced,
            qs: &[Query],
            g: usize,
            tau: &[f32],
            dots: &mut Dots,
        ) -> [u32; 4] {
            let x = &red.codes[g * GROUP_BYTES..(g + R) * GROUP_BYTES];
            assert!(qs.len() >= Q && tau.len() >= Q && (g + R) * GROUP <= red.scale.len());
            let mut lanes = [0u32; 4];
            // SAFETY: only reached from `Reduced::scan_vnni`, on a CPU with AVX-512 F, BW, VL and
            // VNNI; the query and row pointers hold DESC_DIM and R * GROUP_BYTES bytes, and the
            // per-row vectors (all of one length) R * GROUP values from row g * GROUP (asserted).
            unsafe {
                let acc = tile::<Q, R>(std::array::from_fn(|j| qs[j].codes.as_ptr()), x.as_ptr());
                super::avx2::store(acc, dots);
                if R == 1 {
                    for j in 0..Q {
                        lanes[j] = match &qs[j].filt {
                            Some(f) => super::avx2::prefilter(red, f, qs[j].offset, g * GROUP, &dots[j][0], tau[j]),
                            None => 0xff,
                        };
                    }
                    return lanes;
                }
                let ld = |v: &Vec<f32>, h: usize| _mm512_loadu_ps(v.as_ptr().add((g + h) * GROUP));
                for p in (0..R).step_by(2) {
                    let (scale, filt, resid, hat) =
                        (ld(&red.scale, p), ld(&red.filt, p), ld(&red.resid, p), ld(&red.hat_norm, p));
                    for j in 0..Q {
                        let Some(f) = &qs[j].filt else {
                            lanes[j] |= 0xffff << (GROUP * p);
                            continue;
                        };
                        let d = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(acc[j][p]), acc[j][p + 1]);
                        let d = _mm512_sub_epi32(d, _mm512_set1_epi32(qs[j].offset));
                        let si = _mm512_mul_ps(scale, _mm512_cvtepi32_ps(d));
                        let l = _mm512_add_ps(_mm512_set1_ps(f.c0), filt);
                        let l = _mm512_fnmadd_ps(_mm512_set1_ps(f.two_t), si, l);
                        let l = _mm512_fnmadd_ps(_mm512_set1_ps(f.two_norm), resid, l);
                        let l = _mm512_fnmadd_ps(_mm512_set1_ps(f.two_resid), hat, l);
                        // not greater, unordered: a NaN passes (as the AVX2 prefilter)
                        let m = _mm512_cmp_ps_mask::<_CMP_NGT_UQ>(l, _mm512_set1_ps(tau[j]));
                        lanes[j] |= (m as u32) << (GROUP * p);
                    }
                }
            }
            lanes
        }
    }

    /// Queries `q` (4-code slices) against `R` consecutive groups at `x`.
    ///
    /// One 512-bit `vpdpbusd` takes two slices of a group (64 contiguous bytes): its low half
    /// against the query's codes of the first slice broadcast, its high half against those of
    /// the second, which `vpermd` places from a register holding 16 slices of the query. Each
    /// row's sum is then its lane in the low half plus its lane in the high half.
    ///
    /// # Safety
    /// The CPU has AVX-512 F, BW, VL and VNNI; each `q[j]` holds `DESC_DIM` codes and `x`
    /// `R * GROUP_BYTES` bytes.
    #[target_feature(enable = "avx2,avx512f,avx512bw,avx512vl,avx512vnni")]
    #[inline]
    unsafe fn tile<const Q: usize, const R: usize>(q: [*const i8; Q], x: *const u8) -> [[__m256i; R]; Q] {
        // a small tile alternates two accumulators, so that no chain waits on the latency
        let chains = if Q * R < 8 { 2 } else { 1 };
        let mut acc = [[[_mm512_setzero_si512(); 2]; R]; Q];
        // lanes 0-7 from dword 2t of the register, lanes 8-15 from dword 2t + 1
        let pick: [__m512i; 8] = std::array::from_fn(|t| {
            let (e, o) = (2 * t as i32, 2 * t as i32 + 1);
            _mm512_setr_epi32(e, e, e, e, e, e, e, e, o, o, o, o, o, o, o, o)
        });
        for block in (0..SLICES).step_by(16) {
            // SAFETY (all loads): block + 15 < SLICES, so the 64 query codes read are inside
            // the query and every slice pair read inside its row group.
            let qr: [__m512i; Q] = std::array::from_fn(|j| _mm512_loadu_si512(q[j].add(block * 4) as *const __m512i));
            for (t, pick) in pick.iter().enumerate() {
                let s = block + 2 * t;
                let xs: [__m512i; R] =
                    std::array::from_fn(|h| _mm512_loadu_si512(x.add(h * GROUP_BYTES + s * 32) as *const __m512i));
                let c = t % chains;
                for j in 0..Q {
                    let qv = _mm512_permutexvar_epi32(*pick, qr[j]);
                    for h in 0..R {
                        // the sums stay far inside i32: 256 * 127 * 63 < 2^22
                        acc[j][h][c] = _mm512_dpbusd_epi32(acc[j][h][c], xs[h], qv);
                    }
                }
            }
        }
        acc.map(|r| {
            r.map(|[a, b]| {
                let v = _mm512_add_epi32(a, b);
                _mm256_add_epi32(_mm512_castsi512_si256(v), _mm512_extracti64x4_epi64::<1>(v))
            })
        })
    }

    #[cfg(test)]
    pub fn tile_for_test<const Q: usize, const R: usize>(
        q: [&[i8; super::DESC_DIM]; Q],
        x: &[u8],
    ) -> [[[i32; 8]; R]; Q] {
        assert!(super::KernelChoice::Vnni.available() && x.len() >= R * GROUP_BYTES);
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
            ([63; DESC_DIM], vec![127; 4 * GROUP_BYTES]),
            ([-63; DESC_DIM], vec![127; 4 * GROUP_BYTES]),
            ([-63; DESC_DIM], vec![1; 4 * GROUP_BYTES]),
        ];
        for _ in 0..30 {
            let q = std::array::from_fn(|_| (next() % 127 - 63) as i8);
            cases.push((q, (0..4 * GROUP_BYTES).map(|_| (next() % 127 + 1) as u8).collect()));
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
            let mut dots: Dots = [[[0i32; GROUP]; 4]; 4];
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
            #[cfg(target_arch = "x86_64")]
            if KernelChoice::Vnni.available() {
                // four queries: both, then both reversed in the other order
                let q3: [i8; DESC_DIM] = std::array::from_fn(|i| q[(i * 37) % DESC_DIM]);
                let q4: [i8; DESC_DIM] = std::array::from_fn(|i| q2[(i * 91) % DESC_DIM].saturating_neg());
                let all = [q, &q2, &q3, &q4];
                // every tile shape, each against the exact products of its queries and groups
                macro_rules! check {
                    ($q:literal, $r:literal, $first:literal) => {{
                        let qs: [&[i8; DESC_DIM]; $q] = std::array::from_fn(|j| all[$first + j]);
                        let got = vnni::tile_for_test::<$q, $r>(qs, x);
                        for (j, c) in qs.iter().enumerate() {
                            for h in 0..$r {
                                let w: [i32; GROUP] = std::array::from_fn(|r| want(c, h, r));
                                assert_eq!(got[j][h], w, "tile {}x{}, query {j}, group {h}", $q, $r);
                            }
                        }
                    }};
                }
                check!(4, 4, 0);
                check!(4, 2, 0);
                check!(4, 1, 0);
                check!(2, 4, 2);
                check!(2, 2, 1);
                check!(2, 1, 0);
                check!(1, 4, 3);
                check!(1, 2, 2);
                check!(1, 1, 0);
            } else {
                eprintln!("this CPU has no AVX-512 VNNI: its kernel is not tested here");
            }
        }
        assert_eq!(cases[0].1.len(), 4 * GROUP_BYTES);
    }

    /// A fixed threshold per query, recording what is offered.
    struct Fixed(Vec<f64>, Vec<(usize, usize, f64, f64)>);
    impl Sink for Fixed {
        fn threshold(&self, q: usize) -> f64 {
            self.0[q]
        }
        fn offer(&mut self, q: usize, row: usize, lower: f64, upper: f64) {
            self.1.push((q, row, lower, upper));
        }
    }

    #[test]
    fn every_kernel_offers_the_same_rows() {
        // query counts that take every tile shape, ranges that start and end inside groups
        let n = 357;
        let data = rows(n, 21);
        let red = Reduced::from_rows(&data);
        for nq in [1usize, 2, 3, 5, 7, 9] {
            let raw = rows(nq, 40 + nq as u64);
            let qs: Vec<Query> = raw.chunks_exact(DESC_DIM).map(Query::new).collect();
            // thresholds near each query's 10th-smallest distance, so that most rows are pruned
            let tau: Vec<f64> = raw
                .chunks_exact(DESC_DIM)
                .map(|q| {
                    let mut d: Vec<f64> =
                        data.chunks_exact(DESC_DIM).map(|x| crate::index::dist2(q, x) as f64).collect();
                    d.sort_by(f64::total_cmp);
                    d[10]
                })
                .collect();
            for range in [0..n, 5..350, 13..14, 8..24] {
                let run = |choice: KernelChoice| {
                    let mut sink = Fixed(tau.clone(), Vec::new());
                    match choice {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: the CPU has what the kernel needs (checked by the caller).
                        KernelChoice::Vnni => unsafe { red.scan_vnni(&qs, range.clone(), &mut sink) },
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: as above.
                        KernelChoice::Avx2 => unsafe { red.scan_avx2(&qs, range.clone(), &mut sink) },
                        _ => red.scan_with::<Portable>(&qs, range.clone(), &mut sink),
                    }
                    sink.1.sort_by_key(|a| (a.0, a.1));
                    sink.1
                };
                let want = run(KernelChoice::Portable);
                if range == (0..n) {
                    // every row within the threshold, and far from every row
                    assert!(want.len() >= 11 * nq && want.len() < nq * n / 2, "{} offered", want.len());
                }
                for k in [KernelChoice::Avx2, KernelChoice::Vnni] {
                    if k.available() {
                        assert_eq!(run(k), want, "{} kernel, {nq} queries, rows {range:?}", k.name());
                    }
                }
            }
        }
    }

    #[test]
    fn the_kernel_named_is_used_where_the_cpu_has_it() {
        let best = choose(None).0;
        assert!(best.available());
        assert_eq!(choose(Some("portable")), (KernelChoice::Portable, None));
        for (name, k) in
            [("vnni", KernelChoice::Vnni), ("avx512-vnni", KernelChoice::Vnni), ("avx2", KernelChoice::Avx2)]
        {
            let (got, warning) = choose(Some(name));
            if k.available() {
                assert_eq!((got, warning), (k, None));
            } else {
                assert_eq!(got, best);
                assert!(warning.unwrap().contains("this CPU cannot run"));
            }
        }
        let (got, warning) = choose(Some("sse9"));
        assert_eq!(got, best);
        assert!(warning.unwrap().contains("OVERLAPD_SEARCH_KERNEL=sse9 is not a kernel"));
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
                        #[cfg(target_arch = "x86_64")]
                        if KernelChoice::Vnni.available() {
                            kernels.push(<vnni::Vnni as Kernel>::prefilter(&red, f, qq.offset, g * GROUP, &dots, tau));
                            // its 16-lane screen of the pair and the quad of groups holding g
                            let one = std::slice::from_ref(&qq);
                            let mut d: Dots = [[[0; GROUP]; 4]; 4];
                            let (g2, g4) = (g & !1, g & !3);
                            let two = <vnni::Vnni as Kernel>::screen::<1, 2>(&red, one, g2, &[tau], &mut d)[0];
                            let four = <vnni::Vnni as Kernel>::screen::<1, 4>(&red, one, g4, &[tau], &mut d)[0];
                            assert_eq!(d[0][g - g4], dots, "the screen's products");
                            kernels.push(two >> (GROUP * (g - g2)) & 0xff);
                            kernels.push(four >> (GROUP * (g - g4)) & 0xff);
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
