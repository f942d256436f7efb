//! The index's reduced copy: every row as 256 signed bytes with a per-row scale, scanned in place
//! of the `f32` rows (a quarter of the memory traffic), with a proven bound on the error of each
//! approximate distance, so that a search re-ranks only the rows that could still be in the exact
//! `f32` top-k.
//!
//! A row `x` is stored as `x8 = round(x / s)` with `s = max|x_i| / 127`, and a query `q` as
//! `q16 = round(q / t)` with `t = max|q_i| / 32767`. The integer product `I = q16 . x8` is exact
//! (int16 x int8 pairs summed in i32: `|I| <= 256 * 32767 * 127 < 2^31`). With
//! `x^ = s x8` and `q^ = t q16`:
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

use crate::model::DESC_DIM;

/// Largest stored code magnitude.
const CODE_MAX: f32 = 127.0;
/// Largest query code magnitude.
const QUERY_MAX: f32 = 32767.0;
/// Relative slack for the rounding of the exact path's `f32` distance (its error is below
/// `4e-6 * (|q|^2 + |x|^2)`), and an absolute one for its subnormal results.
const REL_SLACK: f64 = 2e-5;
const ABS_SLACK: f64 = 1e-36;
/// Rows or queries with a squared norm past this (or not finite) are never pruned: their `f32`
/// distances may overflow, and only the exact path knows how.
const HUGE: f64 = 1e30;

/// Rounds a non-negative f64 up to an f32 that is not smaller.
fn up(v: f64) -> f32 {
    let f = v as f32;
    if (f as f64) < v {
        f32::from_bits(f.to_bits() + 1)
    } else {
        f
    }
}

/// The rows' codes and what the bound needs of each row.
#[derive(Clone, Debug, Default)]
pub struct Reduced {
    codes: Vec<i8>,
    /// `s` per row.
    scale: Vec<f32>,
    /// `|x|^2` per row, from an f64 sum.
    norm2: Vec<f32>,
    /// `|x - x^|` per row, rounded up.
    resid: Vec<f32>,
    /// `|x^|` per row, rounded up.
    hat_norm: Vec<f32>,
}

/// A query prepared for the scan.
pub struct Query {
    codes: [i16; DESC_DIM],
    /// `t`.
    scale: f32,
    /// `|q|^2` (f64 sum) and `|q|` and `|q - q^|` (rounded up).
    norm2: f32,
    norm: f32,
    resid: f32,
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
    /// Quantizes `x`, handing each code to `code` in order.
    fn new(x: &[f32], max: f32, mut code: impl FnMut(f32)) -> Quantized {
        assert_eq!(x.len(), DESC_DIM);
        let m = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        let scale = if m > 0.0 && m.is_finite() { m / max } else { 0.0 };
        let (mut norm2, mut resid2, mut hat2) = (0f64, 0f64, 0f64);
        for &v in x {
            let c = if scale > 0.0 { (v / scale).round().clamp(-max, max) } else { 0.0 };
            code(c);
            let hat = scale as f64 * c as f64;
            let e = v as f64 - hat;
            norm2 += v as f64 * v as f64;
            resid2 += e * e;
            hat2 += hat * hat;
        }
        Quantized { scale, norm2, resid2, hat2 }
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
        let mut codes = [0i16; DESC_DIM];
        let mut i = 0;
        let z = Quantized::new(q, QUERY_MAX, |c| {
            codes[i] = c as i16;
            i += 1;
        });
        Query { codes, scale: z.scale, norm2: z.norm2 as f32, norm: up(z.norm2.sqrt()), resid: z.resid() }
    }
}

impl Reduced {
    /// Appends one row.
    pub fn push(&mut self, x: &[f32]) {
        let z = Quantized::new(x, CODE_MAX, |c| self.codes.push(c as i8));
        self.scale.push(z.scale);
        self.norm2.push(z.norm2 as f32);
        self.resid.push(z.resid());
        self.hat_norm.push(up(z.hat2.sqrt() * (1.0 + 1e-9)));
    }

    /// Builds the copy of row-major rows.
    pub fn from_rows(data: &[f32]) -> Reduced {
        use rayon::prelude::*;
        let n = data.len() / DESC_DIM;
        let parts: Vec<Reduced> = data
            .par_chunks(DESC_DIM * 4096)
            .map(|c| {
                let mut r = Reduced::with_capacity(c.len() / DESC_DIM);
                c.chunks_exact(DESC_DIM).for_each(|x| r.push(x));
                r
            })
            .collect();
        let mut out = Reduced::with_capacity(n);
        for p in parts {
            out.codes.extend_from_slice(&p.codes);
            out.scale.extend_from_slice(&p.scale);
            out.norm2.extend_from_slice(&p.norm2);
            out.resid.extend_from_slice(&p.resid);
            out.hat_norm.extend_from_slice(&p.hat_norm);
        }
        out
    }

    fn with_capacity(n: usize) -> Reduced {
        Reduced {
            codes: Vec::with_capacity(n * DESC_DIM),
            scale: Vec::with_capacity(n),
            norm2: Vec::with_capacity(n),
            resid: Vec::with_capacity(n),
            hat_norm: Vec::with_capacity(n),
        }
    }

    /// Removes row `i` by moving the last row into its place, as the index does.
    pub fn swap_remove(&mut self, i: usize) {
        let last = self.scale.len() - 1;
        if i != last {
            let (head, tail) = self.codes.split_at_mut(last * DESC_DIM);
            head[i * DESC_DIM..(i + 1) * DESC_DIM].copy_from_slice(&tail[..DESC_DIM]);
        }
        self.codes.truncate(last * DESC_DIM);
        self.scale.swap_remove(i);
        self.norm2.swap_remove(i);
        self.resid.swap_remove(i);
        self.hat_norm.swap_remove(i);
    }

    /// Bytes held.
    pub fn resident_bytes(&self) -> usize {
        self.codes.len() + 16 * self.scale.len()
    }

    /// Rows per block of a scan.
    pub const BLOCK: usize = 128;

    /// Bounds on the exact `f32` distance from `q` to each row in `rows`: calls
    /// `f(first_row, lower, upper)` for consecutive blocks of at most [`Reduced::BLOCK`] rows.
    pub fn scan(&self, q: &Query, rows: std::ops::Range<usize>, mut f: impl FnMut(usize, &[f64], &[f64])) {
        let mut dots = [0i32; Self::BLOCK];
        let (mut lower, mut upper) = ([0f64; Self::BLOCK], [0f64; Self::BLOCK]);
        let mut start = rows.start;
        while start < rows.end {
            let n = (rows.end - start).min(Self::BLOCK);
            dots_one(&q.codes, &self.codes[start * DESC_DIM..(start + n) * DESC_DIM], &mut dots[..n]);
            bounds(q, self, start, &dots[..n], &mut lower[..n], &mut upper[..n]);
            f(start, &lower[..n], &upper[..n]);
            start += n;
        }
    }

    /// [`Reduced::scan`] for several queries at once: each block of rows is read once for every
    /// query; calls `f(query, first_row, lower, upper)`.
    pub fn scan_batch(
        &self,
        qs: &[Query],
        rows: std::ops::Range<usize>,
        mut f: impl FnMut(usize, usize, &[f64], &[f64]),
    ) {
        let mut dots = vec![0i32; Self::BLOCK * 4];
        let mut one = [0i32; Self::BLOCK];
        let (mut lower, mut upper) = ([0f64; Self::BLOCK], [0f64; Self::BLOCK]);
        let codes: Vec<Vec<&[i16; DESC_DIM]>> =
            qs.chunks(4).map(|group| group.iter().map(|q| &q.codes).collect()).collect();
        let mut start = rows.start;
        while start < rows.end {
            let n = (rows.end - start).min(Self::BLOCK);
            let x = &self.codes[start * DESC_DIM..(start + n) * DESC_DIM];
            for (g, (group, qc)) in qs.chunks(4).zip(&codes).enumerate() {
                dots_block(qc, x, &mut dots);
                for (j, q) in group.iter().enumerate() {
                    for (o, d) in one[..n].iter_mut().zip(dots.chunks_exact(4)) {
                        *o = d[j];
                    }
                    bounds(q, self, start, &one[..n], &mut lower[..n], &mut upper[..n]);
                    f(g * 4 + j, start, &lower[..n], &upper[..n]);
                }
            }
            start += n;
        }
    }
}

crate::simd_dispatch!(
    /// Lower and upper bounds on the exact `f32` distance for rows `start..` given their
    /// integer products (a lane loop, f64 so that tiny vectors do not underflow).
    fn bounds(q: &Query, red: &Reduced, start: usize, dots: &[i32], lower: &mut [f64], upper: &mut [f64]) => bounds_impl
);

#[inline(always)]
fn bounds_impl(q: &Query, red: &Reduced, start: usize, dots: &[i32], lower: &mut [f64], upper: &mut [f64]) {
    let n = dots.len();
    let (qn2, qn, qr, t) = (q.norm2 as f64, q.norm as f64, q.resid as f64, q.scale as f64);
    let xn2 = &red.norm2[start..start + n];
    let sc = &red.scale[start..start + n];
    let rs = &red.resid[start..start + n];
    let hn = &red.hat_norm[start..start + n];
    for i in 0..n {
        let x2 = xn2[i] as f64;
        let a = qn2 + x2 - 2.0 * (t * sc[i] as f64) * dots[i] as f64;
        let e = 2.0 * (qn * rs[i] as f64 + qr * hn[i] as f64) + REL_SLACK * (qn2 + x2) + ABS_SLACK;
        // inf * 0 for a huge vector against a zero one: never prune it
        let e = if e.is_nan() { f64::INFINITY } else { e };
        lower[i] = a - e;
        upper[i] = a + e;
    }
}

/// `dots[r] = q . x[r]` for each row of `x`.
fn dots_one(q: &[i16; DESC_DIM], x: &[i8], dots: &mut [i32]) {
    assert_eq!(x.len(), dots.len() * DESC_DIM);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2; every row holds DESC_DIM codes (asserted).
        unsafe { avx2::dots_one(q, x, dots) };
        return;
    }
    for (d, xr) in dots.iter_mut().zip(x.chunks_exact(DESC_DIM)) {
        *d = q.iter().zip(xr).map(|(&a, &b)| a as i32 * b as i32).sum();
    }
}

/// `sum q[i] * x[i]` exactly.
pub fn dot_i16_i8(q: &[i16; DESC_DIM], x: &[i8]) -> i32 {
    assert_eq!(x.len(), DESC_DIM);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2; both slices hold DESC_DIM elements (asserted).
        return unsafe { avx2::dot(q, x) };
    }
    q.iter().zip(x).map(|(&a, &b)| a as i32 * b as i32).sum()
}

/// The products of up to 4 queries with each row of `x` (rows of `DESC_DIM` codes), into
/// `dots[row * 4 + query]`.
fn dots_block(qs: &[&[i16; DESC_DIM]], x: &[i8], dots: &mut [i32]) {
    let rows = x.len() / DESC_DIM;
    assert!(qs.len() <= 4 && dots.len() >= rows * 4);
    #[cfg(target_arch = "x86_64")]
    if qs.len() == 4 && std::arch::is_x86_feature_detected!("avx2") {
        let q4 = [qs[0], qs[1], qs[2], qs[3]];
        let pairs = x.chunks_exact(2 * DESC_DIM);
        let rest = pairs.remainder();
        for (p, xr) in pairs.enumerate() {
            // SAFETY: the CPU has AVX2; each query holds DESC_DIM codes and xr two rows of them.
            let d = unsafe { avx2::dot2x4(&q4, xr) };
            dots[p * 8..p * 8 + 8].copy_from_slice(&d);
        }
        if !rest.is_empty() {
            // SAFETY: as above, one row.
            let d = unsafe { avx2::dot4(&q4, rest) };
            dots[(rows - 1) * 4..rows * 4].copy_from_slice(&d);
        }
        return;
    }
    for (r, xr) in x.chunks_exact(DESC_DIM).enumerate() {
        for (j, q) in qs.iter().enumerate() {
            dots[r * 4 + j] = dot_i16_i8(q, xr);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::DESC_DIM;
    use std::arch::x86_64::*;

    #[inline(always)]
    unsafe fn hsum(v: __m256i) -> i32 {
        let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b01_00_11_10>(s));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b10_11_00_01>(s));
        _mm_cvtsi128_si32(s)
    }

    /// # Safety
    /// The CPU has AVX2; `x` holds `dots.len()` rows of `DESC_DIM` codes.
    #[target_feature(enable = "avx2")]
    pub unsafe fn dots_one(q: &[i16; DESC_DIM], x: &[i8], dots: &mut [i32]) {
        for (d, xr) in dots.iter_mut().zip(x.chunks_exact(DESC_DIM)) {
            *d = dot(q, xr);
        }
    }

    /// # Safety
    /// The CPU has AVX2; `x` holds `DESC_DIM` codes.
    #[target_feature(enable = "avx2")]
    #[inline]
    pub unsafe fn dot(q: &[i16; DESC_DIM], x: &[i8]) -> i32 {
        let (qp, xp) = (q.as_ptr(), x.as_ptr());
        let (mut a0, mut a1) = (_mm256_setzero_si256(), _mm256_setzero_si256());
        for c in (0..DESC_DIM).step_by(32) {
            // SAFETY: c + 32 <= DESC_DIM elements of both; unaligned loads.
            let x0 = _mm256_cvtepi8_epi16(_mm_loadu_si128(xp.add(c) as *const __m128i));
            let x1 = _mm256_cvtepi8_epi16(_mm_loadu_si128(xp.add(c + 16) as *const __m128i));
            let q0 = _mm256_loadu_si256(qp.add(c) as *const __m256i);
            let q1 = _mm256_loadu_si256(qp.add(c + 16) as *const __m256i);
            a0 = _mm256_add_epi32(a0, _mm256_madd_epi16(x0, q0));
            a1 = _mm256_add_epi32(a1, _mm256_madd_epi16(x1, q1));
        }
        hsum(_mm256_add_epi32(a0, a1))
    }

    /// Four queries against one row: the row's codes are widened once for all four.
    ///
    /// # Safety
    /// The CPU has AVX2; `x` holds `DESC_DIM` codes.
    #[target_feature(enable = "avx2")]
    pub unsafe fn dot4(q: &[&[i16; DESC_DIM]; 4], x: &[i8]) -> [i32; 4] {
        let xp = x.as_ptr();
        let qp = [q[0].as_ptr(), q[1].as_ptr(), q[2].as_ptr(), q[3].as_ptr()];
        let mut acc = [_mm256_setzero_si256(); 4];
        for c in (0..DESC_DIM).step_by(16) {
            // SAFETY: c + 16 <= DESC_DIM elements of the row and of each query.
            let xw = _mm256_cvtepi8_epi16(_mm_loadu_si128(xp.add(c) as *const __m128i));
            for j in 0..4 {
                let qv = _mm256_loadu_si256(qp[j].add(c) as *const __m256i);
                acc[j] = _mm256_add_epi32(acc[j], _mm256_madd_epi16(xw, qv));
            }
        }
        [hsum(acc[0]), hsum(acc[1]), hsum(acc[2]), hsum(acc[3])]
    }

    /// Four queries against two rows (`x` holds both, back to back): each query's codes are
    /// loaded once for both rows. Returns row 0's four products, then row 1's.
    ///
    /// # Safety
    /// The CPU has AVX2; `x` holds `2 * DESC_DIM` codes.
    #[target_feature(enable = "avx2")]
    pub unsafe fn dot2x4(q: &[&[i16; DESC_DIM]; 4], x: &[i8]) -> [i32; 8] {
        let (x0p, x1p) = (x.as_ptr(), x.as_ptr().add(DESC_DIM));
        let qp = [q[0].as_ptr(), q[1].as_ptr(), q[2].as_ptr(), q[3].as_ptr()];
        let mut a = [_mm256_setzero_si256(); 8];
        for c in (0..DESC_DIM).step_by(16) {
            // SAFETY: c + 16 <= DESC_DIM elements of both rows and of each query.
            let x0 = _mm256_cvtepi8_epi16(_mm_loadu_si128(x0p.add(c) as *const __m128i));
            let x1 = _mm256_cvtepi8_epi16(_mm_loadu_si128(x1p.add(c) as *const __m128i));
            for j in 0..4 {
                let qv = _mm256_loadu_si256(qp[j].add(c) as *const __m256i);
                a[j] = _mm256_add_epi32(a[j], _mm256_madd_epi16(x0, qv));
                a[4 + j] = _mm256_add_epi32(a[4 + j], _mm256_madd_epi16(x1, qv));
            }
        }
        std::array::from_fn(|i| hsum(a[i]))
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

    #[test]
    fn the_kernels_are_exact() {
        let mut s = 7u64;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 33) as i64
        };
        for _ in 0..50 {
            let q: [i16; DESC_DIM] = std::array::from_fn(|_| (next() % 65535 - 32767) as i16);
            let x: Vec<i8> = (0..DESC_DIM).map(|_| (next() % 255 - 127) as i8).collect();
            let want: i64 = q.iter().zip(&x).map(|(&a, &b)| a as i64 * b as i64).sum();
            assert_eq!(dot_i16_i8(&q, &x) as i64, want);
            // one, two and three rows through the 4-query kernels (pairs and the odd row)
            let q2: [i16; DESC_DIM] = std::array::from_fn(|i| q[DESC_DIM - 1 - i]);
            let want2: i64 = q2.iter().zip(&x).map(|(&a, &b)| a as i64 * b as i64).sum();
            for rows in 1..=3 {
                let xs: Vec<i8> = (0..rows).flat_map(|_| x.iter().copied()).collect();
                let mut d = vec![0i32; rows * 4];
                dots_block(&[&q, &q2, &q, &q2], &xs, &mut d);
                for r in 0..rows {
                    assert_eq!(d[r * 4..r * 4 + 4], [want as i32, want2 as i32, want as i32, want2 as i32]);
                }
            }
        }
        // the extremes do not overflow
        let q = [i16::MAX; DESC_DIM];
        let x = vec![127i8; DESC_DIM];
        assert_eq!(dot_i16_i8(&q, &x) as i64, 256 * 32767 * 127);
    }

    #[test]
    fn the_bound_holds_on_random_and_scaled_rows() {
        for (seed, scale) in [(1u64, 1.0f32), (2, 1e-3), (3, 40.0), (4, 1e-20)] {
            let data: Vec<f32> = rows(200, seed).iter().map(|v| v * scale).collect();
            let red = Reduced::from_rows(&data);
            for q in rows(5, seed ^ 99).chunks_exact(DESC_DIM) {
                let qq = Query::new(q);
                let mut seen = 0;
                red.scan(&qq, 0..200, |start, lower, upper| {
                    for (i, (&lo, &hi)) in lower.iter().zip(upper).enumerate() {
                        let r = start + i;
                        let d = crate::index::dist2(q, &data[r * DESC_DIM..(r + 1) * DESC_DIM]) as f64;
                        assert!(lo <= d && d <= hi, "row {r}: exact {d}, bounds {lo} .. {hi}");
                        // and the bound is useful: a small fraction of the distance
                        assert!(hi - lo <= 0.1 * d || scale < 1e-10, "row {r}: bounds {lo} .. {hi}, exact {d}");
                        seen += 1;
                    }
                });
                assert_eq!(seen, 200);
            }
        }
    }
}
