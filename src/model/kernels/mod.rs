//! The model's kernels, in one place: the matrix products (`matmul.rs`: row-major views, the
//! parallel split, the row-blocked product with a fused epilogue, and the batch-1..16 product
//! with NetVLAD's `hidden1_weights`), and the small numeric kernels the products leave over:
//! softmax, layer norm, L2 normalization, ReLU. The elementwise kernels are fixed-width lane
//! loops the compiler vectorizes, compiled twice (baseline and AVX2+FMA) and picked at run time,
//! the way faer picks its own kernels.

pub mod bf16;
mod matmul;

/// Values per task of the parallel element-wise passes over whole activations and gradients
/// (the tape's copies, ReLU, zeroing, clipping): large enough that a task is not all scheduling,
/// small enough that both threads share a buffer of a few megabytes.
pub(crate) const ELEMENTWISE_CHUNK: usize = 1 << 16;

/// `x` set to zeros, in tasks of [`ELEMENTWISE_CHUNK`] values.
pub(crate) fn zero_par(x: &mut [f32]) {
    use rayon::prelude::*;
    x.par_chunks_mut(ELEMENTWISE_CHUNK).for_each(|c| c.fill(0.0));
}

pub use matmul::{matmul, par, rm, rm_mut, row_blocks_matmul, sequential_products, SendPtr};

/// The arithmetic of the network's matrix products.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 operands and sums (faer): the reference's arithmetic, and every parity test's.
    #[default]
    F32,
    /// bf16 operands, f32 sums, as PyTorch's bf16 autocast computes its products; everything
    /// else (softmax, LayerNorm, the normalizations, NetVLAD's last product) in f32. Native on
    /// AVX512-BF16, emulated elsewhere with the same sums.
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

    /// The fastest precision this CPU runs: bf16 where it has AVX512-BF16 ([`bf16::native`]),
    /// f32 elsewhere (bf16's emulation is slower than f32).
    pub fn fastest() -> Precision {
        match bf16::native() {
            Ok(()) => Precision::Bf16,
            Err(_) => Precision::F32,
        }
    }

    /// What a user should hear when this precision runs emulated on this CPU (bf16 without
    /// AVX512-BF16), or `None`.
    pub fn emulation_warning(self) -> Option<String> {
        match self {
            Precision::F32 => None,
            Precision::Bf16 => bf16::native().err().map(|why| {
                format!(
                    "bf16 products emulated in f32 arithmetic: {why}; the same results as on a CPU that has them, slower than f32"
                )
            }),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `exp(x)` for f32 to about 1 ulp on the range softmax uses (Cephes' `expf` polynomial),
/// branch-free so it vectorizes. Inputs below -87.3 give 0.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.3, 88.3);
    // floor without a libm call: truncate, then step down for negative non-integers
    let v = x * LOG2E + 0.5;
    let t = (v as i32) as f32;
    let n = if t > v { t - 1.0 } else { t };
    let r = x - n * C1 - n * C2;
    let z = r * r;
    let mut y = 1.987_569_1e-4f32;
    y = y * r + 1.398_199_9e-3;
    y = y * r + 8.333_452e-3;
    y = y * r + 4.166_579_6e-2;
    y = y * r + 1.666_666_5e-1;
    y = y * r + 0.5;
    let p = y * z + r + 1.0;
    p * f32::from_bits(((n as i32 + 127) << 23) as u32)
}

#[inline(always)]
fn max_lanes(x: &[f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            m[i] = if c[i] > m[i] { c[i] } else { m[i] };
        }
    }
    let mut r = m.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for &v in rest {
        r = r.max(v);
    }
    r
}

#[inline(always)]
fn sum_lanes(x: &[f32]) -> f32 {
    let mut s = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            s[i] += c[i];
        }
    }
    s.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

#[inline(always)]
fn sumsq_lanes(x: &[f32]) -> f32 {
    let mut s = [0f32; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            s[i] += c[i] * c[i];
        }
    }
    s.iter().sum::<f32>() + rest.iter().map(|v| v * v).sum::<f32>()
}

#[inline(always)]
fn softmax_row_impl(row: &mut [f32], scale: f32) {
    let m = max_lanes(row);
    for v in row.iter_mut() {
        *v = exp_f32((*v - m) * scale);
    }
    let inv = 1.0 / sum_lanes(row);
    for v in row.iter_mut() {
        *v *= inv;
    }
}

#[inline(always)]
fn layer_norm_row_impl(row: &mut [f32], g: &[f32], b: &[f32], eps: f32) {
    let n = row.len() as f32;
    let mean = sum_lanes(row) / n;
    let mut s = [0f32; 8];
    let chunks = row.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            let d = c[i] - mean;
            s[i] += d * d;
        }
    }
    let var = (s.iter().sum::<f32>() + rest.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>()) / n;
    let inv = 1.0 / (var + eps).sqrt();
    for ((v, &g), &b) in row.iter_mut().zip(g).zip(b) {
        *v = (*v - mean) * inv * g + b;
    }
}

#[inline(always)]
fn l2_normalize_impl(row: &mut [f32]) {
    // torch.nn.functional.normalize: x / max(||x||, 1e-12)
    let inv = 1.0 / sumsq_lanes(row).sqrt().max(1e-12);
    for v in row.iter_mut() {
        *v *= inv;
    }
}

#[inline(always)]
fn relu_impl(x: &mut [f32]) {
    for v in x.iter_mut() {
        *v = if *v > 0.0 { *v } else { 0.0 };
    }
}

#[inline(always)]
fn softmax_rows_impl(data: &mut [f32], width: usize, scale: f32) {
    for row in data.chunks_exact_mut(width) {
        softmax_row_impl(row, scale);
    }
}

#[inline(always)]
fn layer_norm_rows_impl(data: &mut [f32], g: &[f32], b: &[f32], eps: f32) {
    for row in data.chunks_exact_mut(g.len()) {
        layer_norm_row_impl(row, g, b, eps);
    }
}

#[inline(always)]
fn l2_normalize_rows_impl(data: &mut [f32], width: usize) {
    for row in data.chunks_exact_mut(width) {
        l2_normalize_impl(row);
    }
}

#[inline(always)]
fn add_bias_rows_impl(data: &mut [f32], bias: &[f32]) {
    for row in data.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
}

#[inline(always)]
fn add_bias_relu_rows_impl(data: &mut [f32], bias: &[f32]) {
    for row in data.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            let x = *v + b;
            *v = if x > 0.0 { x } else { 0.0 };
        }
    }
}

/// Row-wise `softmax(scale * x)` over rows of `width`: explicit AVX2 when available (the
/// compiler leaves exp's float-to-int step scalar), else the portable loop.
pub fn softmax_rows(data: &mut [f32], width: usize, scale: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        for row in data.chunks_exact_mut(width) {
            // SAFETY: the CPU has the features the function is compiled for.
            unsafe { avx2::softmax_row(row, scale) };
        }
        return;
    }
    softmax_rows_impl(data, width, scale)
}

/// `out (b x 256) += x[:, k0..k1] @ m[k0..k1, :]` for `x` of `b` rows of `stride` and `m` with
/// 256 columns: the batch-1..16 product with NetVLAD's 67 MB `hidden1_weights`, which is
/// memory-bound. Each block of `m` rows is read from memory once and reused from L2 for every
/// batch row; accumulators live in registers.
pub fn vec_mat_rows(x: &[f32], stride: usize, b: usize, m: &[f32], k0: usize, k1: usize, out: &mut [f32]) {
    const N: usize = 256;
    assert!(x.len() >= b * stride && m.len() >= k1 * N && out.len() >= b * N && k1 <= stride);
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features; the bounds are asserted above.
        unsafe { avx2::vec_mat_rows(x, stride, b, m, k0, k1, out) };
        return;
    }
    for r in 0..b {
        let o = &mut out[r * N..(r + 1) * N];
        for k in k0..k1 {
            let a = x[r * stride + k];
            for (ov, mv) in o.iter_mut().zip(&m[k * N..(k + 1) * N]) {
                *ov += a * mv;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// Eight lanes of [`super::exp_f32`], same polynomial and reduction.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub unsafe fn exp8(x: __m256) -> __m256 {
        let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.3)), _mm256_set1_ps(88.3));
        let n = _mm256_floor_ps(_mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), _mm256_set1_ps(0.5)));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
        let z = _mm256_mul_ps(r, r);
        let mut y = _mm256_set1_ps(1.987_569_1e-4);
        for c in [1.398_199_9e-3f32, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5] {
            y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(c));
        }
        let p = _mm256_add_ps(_mm256_fmadd_ps(y, z, r), _mm256_set1_ps(1.0));
        let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
        _mm256_mul_ps(p, _mm256_castsi256_ps(e))
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn hmax(v: __m256) -> f32 {
        let m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
        let m = _mm_max_ss(m, _mm_shuffle_ps::<1>(m, m));
        _mm_cvtss_f32(m)
    }

    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps::<1>(s, s));
        _mm_cvtss_f32(s)
    }

    /// See [`super::vec_mat_rows`]; bounds checked by the caller.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn vec_mat_rows(x: &[f32], stride: usize, b: usize, m: &[f32], k0: usize, k1: usize, out: &mut [f32]) {
        const N: usize = 256;
        const HALF: usize = 128;
        const KB: usize = 256; // 256 rows of m = 256 KB, kept in L2 across the batch rows
        let mut kb = k0;
        while kb < k1 {
            let ke = (kb + KB).min(k1);
            for r in 0..b {
                let xr = x.as_ptr().add(r * stride);
                for half in 0..2 {
                    let op = out.as_mut_ptr().add(r * N + half * HALF);
                    let mut acc = [_mm256_setzero_ps(); 16];
                    for (j, a) in acc.iter_mut().enumerate() {
                        *a = _mm256_loadu_ps(op.add(8 * j));
                    }
                    for k in kb..ke {
                        let a = _mm256_set1_ps(*xr.add(k));
                        let mp = m.as_ptr().add(k * N + half * HALF);
                        for (j, acc) in acc.iter_mut().enumerate() {
                            *acc = _mm256_fmadd_ps(a, _mm256_loadu_ps(mp.add(8 * j)), *acc);
                        }
                    }
                    for (j, a) in acc.iter().enumerate() {
                        _mm256_storeu_ps(op.add(8 * j), *a);
                    }
                }
            }
            kb = ke;
        }
    }

    /// `softmax(scale * row)` in place.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn softmax_row(row: &mut [f32], scale: f32) {
        let n8 = row.len() / 8 * 8;
        let p = row.as_mut_ptr();
        // the maximum is exact in any order: four chains, so that it runs at load speed
        let mut m = [_mm256_set1_ps(f32::NEG_INFINITY); 4];
        let n32 = n8 / 32 * 32;
        for i in (0..n32).step_by(32) {
            for (j, mj) in m.iter_mut().enumerate() {
                *mj = _mm256_max_ps(*mj, _mm256_loadu_ps(p.add(i + 8 * j)));
            }
        }
        for i in (n32..n8).step_by(8) {
            m[0] = _mm256_max_ps(m[0], _mm256_loadu_ps(p.add(i)));
        }
        let mut mx = hmax(_mm256_max_ps(_mm256_max_ps(m[0], m[1]), _mm256_max_ps(m[2], m[3])));
        for &v in &row[n8..] {
            mx = mx.max(v);
        }
        let (mv, sv) = (_mm256_set1_ps(mx), _mm256_set1_ps(scale));
        let mut acc = _mm256_setzero_ps();
        for i in (0..n8).step_by(8) {
            let e = exp8(_mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(p.add(i)), mv), sv));
            _mm256_storeu_ps(p.add(i), e);
            acc = _mm256_add_ps(acc, e);
        }
        let mut sum = hsum(acc);
        for v in &mut row[n8..] {
            *v = super::exp_f32((*v - mx) * scale);
            sum += *v;
        }
        let inv = _mm256_set1_ps(1.0 / sum);
        for i in (0..n8).step_by(8) {
            _mm256_storeu_ps(p.add(i), _mm256_mul_ps(_mm256_loadu_ps(p.add(i)), inv));
        }
        let inv = 1.0 / sum;
        for v in &mut row[n8..] {
            *v *= inv;
        }
    }
}
crate::simd_dispatch!(
    /// Row-wise LayerNorm (biased variance) with gain `g` and bias `b`; rows are `g.len()` wide.
    pub fn layer_norm_rows(data: &mut [f32], g: &[f32], b: &[f32], eps: f32) => layer_norm_rows_impl
);
crate::simd_dispatch!(
    /// Row-wise L2 normalization as `F.normalize` (eps 1e-12).
    pub fn l2_normalize_rows(data: &mut [f32], width: usize) => l2_normalize_rows_impl
);
crate::simd_dispatch!(
    /// In-place ReLU.
    pub fn relu(data: &mut [f32]) => relu_impl
);
crate::simd_dispatch!(
    /// Adds `bias` to every row.
    pub fn add_bias_rows(data: &mut [f32], bias: &[f32]) => add_bias_rows_impl
);
crate::simd_dispatch!(
    /// Adds `bias` to every row, then ReLU.
    pub fn add_bias_relu_rows(data: &mut [f32], bias: &[f32]) => add_bias_relu_rows_impl
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_std_closely() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 20.0 {
            let a = exp_f32(x) as f64;
            let b = (x as f64).exp();
            worst = worst.max(((a - b) / b).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_f32(-1000.0), exp_f32(-87.3));
    }

    #[test]
    fn softmax_paths_agree() {
        // every width class: below one vector, a tail, exact multiples of 8 and 16
        for width in [1usize, 5, 8, 13, 16, 17, 64, 900, 901] {
            let orig: Vec<f32> = (0..2 * width).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.21).collect();
            let mut want = orig.clone();
            softmax_rows_impl(&mut want, width, 0.7);
            let mut got = orig.clone();
            softmax_rows(&mut got, width, 0.7);
            for (a, b) in got.iter().zip(&want) {
                assert!((a - b).abs() <= 2e-7 + 2e-6 * b.abs(), "width {width}: {a} vs {b}");
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                let mut got = orig.clone();
                for row in got.chunks_exact_mut(width) {
                    unsafe { avx2::softmax_row(row, 0.7) };
                }
                for (a, b) in got.iter().zip(&want) {
                    assert!((a - b).abs() <= 2e-7 + 2e-6 * b.abs(), "avx2, width {width}: {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn softmax_and_norms() {
        let mut d: Vec<f32> = (0..20).map(|i| i as f32 * 0.3 - 2.0).collect();
        let orig = d.clone();
        softmax_rows(&mut d, 10, 1.0);
        for (r, o) in d.chunks(10).zip(orig.chunks(10)) {
            let m = o.iter().cloned().fold(f32::MIN, f32::max);
            let s: f64 = o.iter().map(|v| ((v - m) as f64).exp()).sum();
            for (a, b) in r.iter().zip(o) {
                assert!((*a as f64 - ((b - m) as f64).exp() / s).abs() < 1e-7);
            }
        }
        let mut v = vec![3.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        l2_normalize_rows(&mut v, 10);
        assert!((v[0] - 0.6).abs() < 1e-7 && (v[1] - 0.8).abs() < 1e-7);
        let mut z = vec![0.0; 4];
        l2_normalize_rows(&mut z, 4);
        assert_eq!(z, vec![0.0; 4]);
        let mut ln = vec![1.0, 2.0, 3.0, 4.0];
        layer_norm_rows(&mut ln, &[1.0; 4], &[0.5; 4], 1e-5);
        let mean: f32 = ln.iter().sum::<f32>() / 4.0;
        assert!((mean - 0.5).abs() < 1e-6);
    }
}
