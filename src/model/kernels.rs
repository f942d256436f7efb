//! Small numeric kernels the matrix products leave over: softmax, layer norm, L2 normalization,
//! ReLU. Written as fixed-width lane loops the compiler vectorizes, compiled twice (baseline and
//! AVX2+FMA) and picked at run time, the way faer picks its own kernels.

/// `exp(x)` for f32 to about 1 ulp on the range softmax uses (Cephes' `expf` polynomial),
/// branch-free so it vectorizes. Inputs below -87.3 give 0.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let x = x.clamp(-87.3, 88.3);
    let n = (x * LOG2E + 0.5).floor();
    let r = x - n * C1 - n * C2;
    let z = r * r;
    let mut y = 1.987_569_1e-4f32;
    y = y * r + 1.398_199_9e-3;
    y = y * r + 8.333_452e-3;
    y = y * r + 4.166_579_6e-2;
    y = y * r + 1.666_666_5e-1;
    y = y * r + 5.000_000_1e-1;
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

macro_rules! dispatch {
    ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),*) => $imp:ident) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    $imp($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features this copy was compiled for.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $imp($($arg),*)
        }
    };
}

fn softmax_rows_impl(data: &mut [f32], width: usize, scale: f32) {
    for row in data.chunks_exact_mut(width) {
        softmax_row_impl(row, scale);
    }
}

fn layer_norm_rows_impl(data: &mut [f32], g: &[f32], b: &[f32], eps: f32) {
    for row in data.chunks_exact_mut(g.len()) {
        layer_norm_row_impl(row, g, b, eps);
    }
}

fn l2_normalize_rows_impl(data: &mut [f32], width: usize) {
    for row in data.chunks_exact_mut(width) {
        l2_normalize_impl(row);
    }
}

fn add_bias_rows_impl(data: &mut [f32], bias: &[f32]) {
    for row in data.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            *v += b;
        }
    }
}

fn add_bias_relu_rows_impl(data: &mut [f32], bias: &[f32]) {
    for row in data.chunks_exact_mut(bias.len()) {
        for (v, b) in row.iter_mut().zip(bias) {
            let x = *v + b;
            *v = if x > 0.0 { x } else { 0.0 };
        }
    }
}

dispatch!(
    /// Row-wise `softmax(scale * x)` over rows of `width`.
    pub fn softmax_rows(data: &mut [f32], width: usize, scale: f32) => softmax_rows_impl
);
dispatch!(
    /// Row-wise LayerNorm (biased variance) with gain `g` and bias `b`; rows are `g.len()` wide.
    pub fn layer_norm_rows(data: &mut [f32], g: &[f32], b: &[f32], eps: f32) => layer_norm_rows_impl
);
dispatch!(
    /// Row-wise L2 normalization as `F.normalize` (eps 1e-12).
    pub fn l2_normalize_rows(data: &mut [f32], width: usize) => l2_normalize_rows_impl
);
dispatch!(
    /// In-place ReLU.
    pub fn relu(data: &mut [f32]) => relu_impl
);
dispatch!(
    /// Adds `bias` to every row.
    pub fn add_bias_rows(data: &mut [f32], bias: &[f32]) => add_bias_rows_impl
);
dispatch!(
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
