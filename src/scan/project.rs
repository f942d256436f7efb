//! The spherical range projection of the reference implementation (`range_projection` of
//! OverlapNet / OverlapTransformer), reproduced bit for bit.
//!
//! For each point: `r = |p|`, kept when `0 < r < max_range`; `yaw = -atan2(y, x)`,
//! `pitch = asin(z / r)`; `u = floor(0.5 * (yaw / pi + 1) * W)`,
//! `v = floor((1 - (pitch + |fov_down|) / fov) * H)`, both clamped to the image. The nearest point
//! wins a pixel; empty pixels are -1.
//!
//! Precision matters for parity. For `.bin` scans the reference runs in f32 as numpy does: the
//! norm as `sqrt((x*x + y*y) + z*z)`, the angles in f32 and the constants computed in f64 and
//! rounded to f32 where they meet f32 values. The angles here are computed in f64 and rounded
//! once, which is a correctly rounded f32 atan2/asin. The overlap ground truth projects in f64
//! (the reference's `load_vertex` yields float64), which [`project_f64`] does.

use super::sensor::SensorProfile;
pub use super::types::{PointCloud, RangeImage};

/// The float type a projection runs in.
trait Real:
    Copy
    + PartialOrd
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
{
    const ZERO: Self;
    const ONE: Self;
    const HALF: Self;
    fn from_f64(v: f64) -> Self;
    fn from_usize(v: usize) -> Self;
    fn sqrt(self) -> Self;
    fn atan2(self, x: Self) -> Self;
    fn asin(self) -> Self;
    fn floor_clamped(self, hi: usize) -> usize;
    fn neg(self) -> Self;
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const HALF: Self = 0.5;
    fn from_f64(v: f64) -> Self {
        v as f32
    }
    fn from_usize(v: usize) -> Self {
        v as f32
    }
    fn sqrt(self) -> Self {
        f32::sqrt(self)
    }
    fn atan2(self, x: Self) -> Self {
        (self as f64).atan2(x as f64) as f32
    }
    fn asin(self) -> Self {
        (self as f64).asin() as f32
    }
    fn floor_clamped(self, hi: usize) -> usize {
        let f = self.floor().min((hi - 1) as f32).max(0.0);
        f as usize
    }
    fn neg(self) -> Self {
        -self
    }
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const HALF: Self = 0.5;
    fn from_f64(v: f64) -> Self {
        v
    }
    fn from_usize(v: usize) -> Self {
        v as f64
    }
    fn sqrt(self) -> Self {
        f64::sqrt(self)
    }
    fn atan2(self, x: Self) -> Self {
        f64::atan2(self, x)
    }
    fn asin(self) -> Self {
        f64::asin(self)
    }
    fn floor_clamped(self, hi: usize) -> usize {
        let f = self.floor().min((hi - 1) as f64).max(0.0);
        f as usize
    }
    fn neg(self) -> Self {
        -self
    }
}

/// The reference's pixel of a point, evaluated literally in `T` with correctly rounded angles:
/// the one definition [`project_into`] and the boundary points of the fast paths both use.
#[derive(Clone, Copy)]
struct Literal<T> {
    pi: T,
    wf: T,
    hf: T,
    fov: T,
    fov_down_abs: T,
    w: usize,
    h: usize,
}

impl<T: Real> Literal<T> {
    fn new(sensor: &SensorProfile) -> Self {
        let fov_up = sensor.fov_up / 180.0 * std::f64::consts::PI;
        let fov_down = sensor.fov_down / 180.0 * std::f64::consts::PI;
        Literal {
            pi: T::from_f64(std::f64::consts::PI),
            wf: T::from_usize(sensor.width),
            hf: T::from_usize(sensor.height),
            fov: T::from_f64(fov_down.abs() + fov_up.abs()),
            fov_down_abs: T::from_f64(fov_down.abs()),
            w: sensor.width,
            h: sensor.height,
        }
    }

    /// Pixel index of a point of range `r` (in range, checked by the caller).
    #[inline]
    fn pixel(&self, x: T, y: T, z: T, r: T) -> usize {
        let yaw = y.atan2(x).neg();
        let pitch = (z / r).asin();
        let u = (T::HALF * (yaw / self.pi + T::ONE)) * self.wf;
        let v = (T::ONE - (pitch + self.fov_down_abs) / self.fov) * self.hf;
        v.floor_clamped(self.h) * self.w + u.floor_clamped(self.w)
    }
}

/// Nearest wins: `r` into pixel `idx` of `data` (empty pixels are negative).
#[inline]
fn keep_nearest<T: Real>(data: &mut [T], idx: usize, r: T) {
    let px = &mut data[idx];
    if *px < T::ZERO || r < *px {
        *px = r;
    }
}

/// The projection, generic over the float type it runs in; `out` holds the ranges.
fn project_into<T: Real>(points: impl Iterator<Item = [T; 3]>, sensor: &SensorProfile, max_range: f64, out: &mut [T]) {
    let lit = Literal::<T>::new(sensor);
    let max_range = T::from_f64(max_range);
    for p in out.iter_mut() {
        *p = T::from_f64(-1.0);
    }
    for [x, y, z] in points {
        let r = ((x * x + y * y) + z * z).sqrt();
        if !(r > T::ZERO && r < max_range) {
            continue;
        }
        keep_nearest(out, lit.pixel(x, y, z, r), r);
    }
}

/// Pass 2 of the fast projections: scatters a block of points by their pass-1 codes, sending
/// [`EXACT`] ones through the literal expression.
fn scatter<T: Real>(pts: &[[T; 3]], code: &[u32], range: &[T], lit: &Literal<T>, data: &mut [T]) {
    for ((&[x, y, z], &c), &r) in pts.iter().zip(code).zip(range) {
        let idx = match c {
            SKIP => continue,
            EXACT => lit.pixel(x, y, z, r),
            idx => idx as usize,
        };
        keep_nearest(data, idx, r);
    }
}

/// Projects a cloud in f32, exactly as the reference does for `.bin` scans.
///
/// The reference's pixel is `floor` of an f32 expression of correctly rounded angles. Most
/// points are far from a pixel boundary, so a fast f64 evaluation of the same real quantity
/// (error below 1e-9 rad) decides their pixel; a point whose coordinate lands within a safe
/// margin of an integer (a few hundred times the reference's own f32 rounding error) is
/// recomputed through the exact f32 expression. The result is identical to [`project_exact`].
pub fn project(cloud: &PointCloud, sensor: &SensorProfile, max_range: f32) -> RangeImage {
    let (h, w) = (sensor.height, sensor.width);
    let mut data = vec![-1f32; h * w];
    let consts = PixelConsts::new(sensor, max_range as f64);
    let exact = Literal::<f32>::new(sensor);
    // large clouds are split across threads, each with its own image, merged nearest-wins
    let parts = if cloud.xyz.len() >= 50_000 { rayon::current_num_threads().clamp(1, 8) } else { 1 };
    if parts == 1 {
        project_part(&cloud.xyz, &mut data, consts, exact);
    } else {
        use rayon::prelude::*;
        let chunk = cloud.xyz.len().div_ceil(parts);
        let images: Vec<Vec<f32>> = cloud
            .xyz
            .par_chunks(chunk)
            .map(|pts| {
                let mut img = vec![-1f32; h * w];
                project_part(pts, &mut img, consts, exact);
                img
            })
            .collect();
        for img in images {
            for (d, v) in data.iter_mut().zip(img) {
                if v >= 0.0 && (*d < 0.0 || v < *d) {
                    *d = v;
                }
            }
        }
    }
    RangeImage { h, w, data }
}

/// Projects points into `data` (nearest wins), in blocks: pass 1 computes codes and ranges
/// vectorized, pass 2 scatters, sending rare boundary points through the literal f32 path.
fn project_part(points: &[[f32; 3]], data: &mut [f32], consts: PixelConsts, e: Literal<f32>) {
    const BLOCK: usize = 4096;
    let n = BLOCK.min(points.len());
    let (mut code, mut range) = (vec![0u32; n], vec![0f32; n]);
    for pts in points.chunks(BLOCK) {
        let (code, range) = (&mut code[..pts.len()], &mut range[..pts.len()]);
        pixel_codes(pts, code, range, consts);
        scatter(pts, code, range, &e, data);
    }
}

/// Pass-1 code: the point is out of range.
const SKIP: u32 = u32::MAX;
/// Pass-1 code: the point lies too close to a pixel boundary (or on an axis) to trust the fast
/// angles; it goes through the literal f32 expression.
const EXACT: u32 = u32::MAX - 1;

#[derive(Clone, Copy)]
struct PixelConsts {
    w: f64,
    h: f64,
    fov_down: f64,
    fov: f64,
    max_range: f32,
    /// The same bound for f64 points ([`project_f64_points`]).
    max_range_f64: f64,
    margin_u: f64,
    margin_v: f64,
}

impl PixelConsts {
    fn new(sensor: &SensorProfile, max_range: f64) -> PixelConsts {
        let fov_up = sensor.fov_up / 180.0 * std::f64::consts::PI;
        let fov_down = sensor.fov_down / 180.0 * std::f64::consts::PI;
        let fov = fov_down.abs() + fov_up.abs();
        let (w, h) = (sensor.width as f64, sensor.height as f64);
        PixelConsts {
            w,
            h,
            fov_down: fov_down.abs(),
            fov,
            max_range: max_range as f32,
            max_range_f64: max_range,
            // margins in pixel units: the f32 expression's rounding error grows with the image size
            margin_u: 1e-6 * w + 1e-4,
            margin_v: 1e-6 * h / fov.min(1.0) + 1e-4,
        }
    }
}

/// Pixel index (or [`SKIP`] / [`EXACT`]) and f32 range of each point: explicit AVX2 when the
/// CPU has it (LLVM does not vectorize the selects reliably), the scalar loop otherwise.
fn pixel_codes(pts: &[[f32; 3]], code: &mut [u32], range: &mut [f32], c: PixelConsts) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        let done = unsafe { avx2::pixel_codes(pts, code, range, c) };
        return pixel_codes_scalar(&pts[done..], &mut code[done..], &mut range[done..], c);
    }
    pixel_codes_scalar(pts, code, range, c)
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{PixelConsts, EXACT, SKIP};
    use std::arch::x86_64::*;

    /// `atan(n / d)` four lanes at a time, as [`super::fast_atan_ratio`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn atan_ratio(n: __m256d, d: __m256d) -> __m256d {
        let small = _mm256_cmp_pd::<_CMP_LE_OQ>(n, _mm256_mul_pd(_mm256_set1_pd(super::TAN_PI_8), d));
        let large = _mm256_cmp_pd::<_CMP_GT_OQ>(n, _mm256_mul_pd(_mm256_set1_pd(super::TAN_3PI_8), d));
        let zero = _mm256_setzero_pd();
        let num = _mm256_blendv_pd(_mm256_sub_pd(n, d), _mm256_sub_pd(zero, d), large);
        let num = _mm256_blendv_pd(num, n, small);
        let den = _mm256_blendv_pd(_mm256_add_pd(n, d), n, large);
        let den = _mm256_blendv_pd(den, d, small);
        let off = _mm256_blendv_pd(
            _mm256_set1_pd(std::f64::consts::FRAC_PI_4),
            _mm256_set1_pd(std::f64::consts::FRAC_PI_2),
            large,
        );
        let off = _mm256_blendv_pd(off, zero, small);
        let t = _mm256_div_pd(num, den);
        let t2 = _mm256_mul_pd(t, t);
        let mut p = _mm256_set1_pd(super::ATAN_C[11]);
        for k in (0..11).rev() {
            p = _mm256_fmadd_pd(t2, p, _mm256_set1_pd(super::ATAN_C[k]));
        }
        _mm256_fmadd_pd(t, p, off)
    }

    /// Pixel index and "far from every boundary" mask (bits 0..3) of four points, the lanes of
    /// the scalar fast path.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn pixel_lanes(x: __m256d, y: __m256d, z: __m256d, c: &PixelConsts) -> (__m128i, i32) {
        let sign = _mm256_set1_pd(-0.0);
        let pi = _mm256_set1_pd(std::f64::consts::PI);
        let (w, h) = (_mm256_set1_pd(c.w), _mm256_set1_pd(c.h));
        let (lo, one) = (_mm256_set1_pd(-1.0), _mm256_set1_pd(1.0));
        let (mu, mv) = (_mm256_set1_pd(c.margin_u), _mm256_set1_pd(c.margin_v));
        let (mu1, mv1) = (_mm256_set1_pd(1.0 - c.margin_u), _mm256_set1_pd(1.0 - c.margin_v));
        let (wi, hi) = (c.w as i32, c.h as i32);
        // yaw = -atan2(y, x)
        let base = atan_ratio(_mm256_andnot_pd(sign, y), _mm256_andnot_pd(sign, x));
        let xneg = _mm256_cmp_pd::<_CMP_LT_OQ>(x, _mm256_setzero_pd());
        let base = _mm256_blendv_pd(base, _mm256_sub_pd(pi, base), xneg);
        let atan2 = _mm256_or_pd(base, _mm256_and_pd(sign, y));
        let yaw = _mm256_xor_pd(atan2, sign);
        // pitch = atan2(z, hypot(x, y))
        let rho = _mm256_sqrt_pd(_mm256_fmadd_pd(x, x, _mm256_mul_pd(y, y)));
        let pb = atan_ratio(_mm256_andnot_pd(sign, z), rho);
        let pitch = _mm256_or_pd(pb, _mm256_and_pd(sign, z));
        let u = _mm256_mul_pd(_mm256_fmadd_pd(yaw, _mm256_set1_pd(0.5 / std::f64::consts::PI), _mm256_set1_pd(0.5)), w);
        let q = _mm256_div_pd(_mm256_add_pd(pitch, _mm256_set1_pd(c.fov_down)), _mm256_set1_pd(c.fov));
        let v = _mm256_mul_pd(_mm256_sub_pd(one, q), h);
        let ut = _mm256_cvttpd_epi32(_mm256_min_pd(_mm256_max_pd(u, lo), w));
        let vt = _mm256_cvttpd_epi32(_mm256_min_pd(_mm256_max_pd(v, lo), h));
        let du = _mm256_andnot_pd(sign, _mm256_sub_pd(u, _mm256_cvtepi32_pd(ut)));
        let dv = _mm256_andnot_pd(sign, _mm256_sub_pd(v, _mm256_cvtepi32_pd(vt)));
        let ok = _mm256_and_pd(
            _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(du, mu), _mm256_cmp_pd::<_CMP_LE_OQ>(du, mu1)),
            _mm256_and_pd(_mm256_cmp_pd::<_CMP_GE_OQ>(dv, mv), _mm256_cmp_pd::<_CMP_LE_OQ>(dv, mv1)),
        );
        let ok = _mm256_and_pd(ok, _mm256_cmp_pd::<_CMP_NEQ_OQ>(x, _mm256_setzero_pd()));
        let ok = _mm256_movemask_pd(ok);
        let uc = _mm_min_epi32(_mm_max_epi32(ut, _mm_setzero_si128()), _mm_set1_epi32(wi - 1));
        let vc = _mm_min_epi32(_mm_max_epi32(vt, _mm_setzero_si128()), _mm_set1_epi32(hi - 1));
        let idx = _mm_add_epi32(_mm_mullo_epi32(vc, _mm_set1_epi32(wi)), uc);
        (idx, ok)
    }

    /// The codes of four points: [`SKIP`] out of range, [`EXACT`] near a boundary, else the pixel.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn store_codes(code: &mut [u32], idx: __m128i, valid: i32, ok: i32) {
        let mut lanes = [0u32; 4];
        _mm_storeu_si128(lanes.as_mut_ptr() as *mut __m128i, idx);
        for (l, &ix) in lanes.iter().enumerate() {
            code[l] = if valid & (1 << l) == 0 {
                SKIP
            } else if ok & (1 << l) == 0 {
                EXACT
            } else {
                ix
            };
        }
    }

    /// [`pixel_codes`] for f64 points with f64 ranges (the overlap ground truth).
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn pixel_codes_f64(pts: &[[f64; 3]], code: &mut [u32], range: &mut [f64], c: PixelConsts) -> usize {
        let n4 = pts.len() / 4 * 4;
        for i in (0..n4).step_by(4) {
            let p = &pts[i..i + 4];
            let x = _mm256_set_pd(p[3][0], p[2][0], p[1][0], p[0][0]);
            let y = _mm256_set_pd(p[3][1], p[2][1], p[1][1], p[0][1]);
            let z = _mm256_set_pd(p[3][2], p[2][2], p[1][2], p[0][2]);
            // sqrt((x*x + y*y) + z*z), unfused, as the scalar expression
            let r = _mm256_sqrt_pd(_mm256_add_pd(
                _mm256_add_pd(_mm256_mul_pd(x, x), _mm256_mul_pd(y, y)),
                _mm256_mul_pd(z, z),
            ));
            _mm256_storeu_pd(range.as_mut_ptr().add(i), r);
            let valid = _mm256_movemask_pd(_mm256_and_pd(
                _mm256_cmp_pd::<_CMP_GT_OQ>(r, _mm256_setzero_pd()),
                _mm256_cmp_pd::<_CMP_LT_OQ>(r, _mm256_set1_pd(c.max_range_f64)),
            ));
            let (idx, ok) = pixel_lanes(x, y, z, &c);
            store_codes(&mut code[i..i + 4], idx, valid, ok);
        }
        n4
    }

    /// Processes the largest multiple of 4 points; returns how many.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn pixel_codes(pts: &[[f32; 3]], code: &mut [u32], range: &mut [f32], c: PixelConsts) -> usize {
        let n4 = pts.len() / 4 * 4;
        for i in (0..n4).step_by(4) {
            let p = &pts[i..i + 4];
            let xs = _mm_set_ps(p[3][0], p[2][0], p[1][0], p[0][0]);
            let ys = _mm_set_ps(p[3][1], p[2][1], p[1][1], p[0][1]);
            let zs = _mm_set_ps(p[3][2], p[2][2], p[1][2], p[0][2]);
            // the range exactly as the scalar f32 expression: sqrt((x*x + y*y) + z*z)
            let r = _mm_sqrt_ps(_mm_add_ps(_mm_add_ps(_mm_mul_ps(xs, xs), _mm_mul_ps(ys, ys)), _mm_mul_ps(zs, zs)));
            _mm_storeu_ps(range.as_mut_ptr().add(i), r);
            let valid = _mm_movemask_ps(_mm_and_ps(
                _mm_cmpgt_ps(r, _mm_setzero_ps()),
                _mm_cmplt_ps(r, _mm_set1_ps(c.max_range)),
            ));
            let (x, y, z) = (_mm256_cvtps_pd(xs), _mm256_cvtps_pd(ys), _mm256_cvtps_pd(zs));
            let (idx, ok) = pixel_lanes(x, y, z, &c);
            store_codes(&mut code[i..i + 4], idx, valid, ok);
        }
        n4
    }
}

fn pixel_codes_scalar(pts: &[[f32; 3]], code: &mut [u32], range: &mut [f32], c: PixelConsts) {
    for ((p, code), range) in pts.iter().zip(code.iter_mut()).zip(range.iter_mut()) {
        let (x, y, z) = (p[0], p[1], p[2]);
        let r = ((x * x + y * y) + z * z).sqrt();
        *code = fast_code(x as f64, y as f64, z as f64, r > 0.0 && r < c.max_range, &c);
        *range = r;
    }
}

/// The pass-1 code of one point from the fast angles: [`SKIP`] unless `valid` (in range),
/// [`EXACT`] near a pixel boundary or on the x = 0 plane, else the pixel.
#[inline]
fn fast_code(x: f64, y: f64, z: f64, valid: bool, c: &PixelConsts) -> u32 {
    let (wi, hi) = (c.w as i32, c.h as i32);
    let yaw = -fast_atan2(y, x);
    // asin(z / r) = atan2(z, hypot(x, y)); the reference's f32 rounding of z / r moves the
    // pitch by ~1e-8 rad, far inside the margin
    let pitch = fast_atan_ratio(z.abs(), (x * x + y * y).sqrt()).copysign(z);
    let u = 0.5 * (yaw / std::f64::consts::PI + 1.0) * c.w;
    let v = (1.0 - (pitch + c.fov_down) / c.fov) * c.h;
    // truncation agrees with floor wherever the clamp to the image does not apply
    let (ut, vt) = (u.clamp(-1.0, c.w) as i32, v.clamp(-1.0, c.h) as i32);
    let (du, dv) = ((u - ut as f64).abs(), (v - vt as f64).abs());
    let safe = x != 0.0 && du >= c.margin_u && du <= 1.0 - c.margin_u && dv >= c.margin_v && dv <= 1.0 - c.margin_v;
    if !valid {
        SKIP
    } else if !safe {
        EXACT
    } else {
        (vt.clamp(0, hi - 1) * wi + ut.clamp(0, wi - 1)) as u32
    }
}

/// The reference projection evaluated literally in f32 (correctly rounded angles), for tests.
pub fn project_exact(cloud: &PointCloud, sensor: &SensorProfile, max_range: f32) -> RangeImage {
    let mut data = vec![0f32; sensor.height * sensor.width];
    project_into(cloud.xyz.iter().copied(), sensor, max_range as f64, &mut data);
    RangeImage { h: sensor.height, w: sensor.width, data }
}

/// Projects f64 points in f64, as the reference overlap computation does; ranges in f64.
pub fn project_f64(points: &[[f64; 3]], sensor: &SensorProfile, max_range: f64) -> Vec<f64> {
    project_f64_points(points.iter().copied(), sensor, max_range)
}

/// [`project_f64`] over any stream of points (the overlap ground truth moves a reference scan
/// into the query's frame on the fly, without a copy).
///
/// As [`project`] does in f32: the fast angles (error below 1e-9 rad, four points at a time on
/// AVX2) decide the pixel of a point outside a small margin around every pixel boundary, and the
/// rest take the literal f64 path (libm `atan2` and `asin`), so the image equals
/// [`project_f64_exact`]'s. This is most of the overlap ground truth's time: the literal path
/// would make two libm calls per point, for every pair of scans.
pub fn project_f64_points(points: impl Iterator<Item = [f64; 3]>, sensor: &SensorProfile, max_range: f64) -> Vec<f64> {
    const BLOCK: usize = 4096;
    let mut data = vec![-1f64; sensor.height * sensor.width];
    let c = PixelConsts::new(sensor, max_range);
    let lit = Literal::<f64>::new(sensor);
    let mut points = points.peekable();
    let (mut block, mut code, mut range) = (Vec::with_capacity(BLOCK), vec![0u32; BLOCK], vec![0f64; BLOCK]);
    while points.peek().is_some() {
        block.clear();
        block.extend(points.by_ref().take(BLOCK));
        let n = block.len();
        pixel_codes_f64(&block, &mut code[..n], &mut range[..n], c);
        scatter(&block, &code[..n], &range[..n], &lit, &mut data);
    }
    data
}

/// [`pixel_codes`] for f64 points and f64 ranges.
fn pixel_codes_f64(pts: &[[f64; 3]], code: &mut [u32], range: &mut [f64], c: PixelConsts) {
    let mut done = 0;
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: the CPU has the features the function is compiled for.
        done = unsafe { avx2::pixel_codes_f64(pts, code, range, c) };
    }
    for ((&[x, y, z], code), range) in pts[done..].iter().zip(&mut code[done..]).zip(&mut range[done..]) {
        let r = ((x * x + y * y) + z * z).sqrt();
        *code = fast_code(x, y, z, r > 0.0 && r < c.max_range_f64, &c);
        *range = r;
    }
}

/// The reference's f64 projection evaluated literally (libm angles), for tests.
pub fn project_f64_exact(points: &[[f64; 3]], sensor: &SensorProfile, max_range: f64) -> Vec<f64> {
    let mut data = vec![0f64; sensor.height * sensor.width];
    project_into(points.iter().copied(), sensor, max_range, &mut data);
    data
}

const TAN_PI_8: f64 = 0.414_213_562_373_095_03;
const TAN_3PI_8: f64 = 2.414_213_562_373_095;
/// `(-1)^k / (2k + 1)`: the Taylor coefficients of atan.
const ATAN_C: [f64; 12] = [
    1.0,
    -1.0 / 3.0,
    1.0 / 5.0,
    -1.0 / 7.0,
    1.0 / 9.0,
    -1.0 / 11.0,
    1.0 / 13.0,
    -1.0 / 15.0,
    1.0 / 17.0,
    -1.0 / 19.0,
    1.0 / 21.0,
    -1.0 / 23.0,
];

/// `atan(n / d)` for `n, d >= 0` (not both zero), to about 1e-10 rad, with one division: the
/// ratio is reduced to |t| <= tan(pi/8) (`t = n/d`, `(n-d)/(n+d)` with offset pi/4, or `-d/n`
/// with offset pi/2), then the Taylor series to t^23, whose alternating tail bounds the error
/// by |t|^25 / 25 < 4e-11. Branch-free (selects only) so that [`pixel_codes`] vectorizes.
#[inline(always)]
fn fast_atan_ratio(n: f64, d: f64) -> f64 {
    use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};
    const C: [f64; 12] = ATAN_C;
    let small = n <= TAN_PI_8 * d;
    let large = n > TAN_3PI_8 * d;
    let num = if large { -d } else { n - d };
    let num = if small { n } else { num };
    let den = if large { n } else { n + d };
    let den = if small { d } else { den };
    let off = if large { FRAC_PI_2 } else { FRAC_PI_4 };
    let off = if small { 0.0 } else { off };
    let t = num / den;
    let t2 = t * t;
    // Horner over c_k = (-1)^k / (2k + 1), k = 11 down to 0
    let mut p = C[11];
    for k in (0..11).rev() {
        p = C[k] + t2 * p;
    }
    off + t * p
}

/// `atan2(y, x)` for `x != 0` (other points take the exact path).
#[inline(always)]
fn fast_atan2(y: f64, x: f64) -> f64 {
    let base = fast_atan_ratio(y.abs(), x.abs());
    let base = if x < 0.0 { std::f64::consts::PI - base } else { base };
    base.copysign(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_point_wins_and_far_points_are_dropped() {
        let s = SensorProfile::kitti64();
        let cloud = PointCloud {
            xyz: vec![[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
            ..Default::default()
        };
        let img = project(&cloud, &s, 80.0);
        let valid: Vec<f32> = img.data.iter().copied().filter(|&v| v >= 0.0).collect();
        assert_eq!(valid, vec![5.0]);
        // straight ahead: yaw 0 is the middle column
        let k = img.data.iter().position(|&v| v == 5.0).unwrap();
        assert_eq!(k % 900, 450);
    }

    #[test]
    fn fast_atan_is_accurate() {
        let mut worst = 0f64;
        for i in -20000..20000 {
            let x = (i as f64) * 0.00731 + 1e-9;
            worst = worst.max((fast_atan_ratio(x.abs(), 1.0).copysign(x) - x.atan()).abs());
            worst = worst.max((fast_atan_ratio(1.0, x.abs()) - (1.0 / x.abs()).atan()).abs());
            let y = (i as f64 * 0.37).sin() * 3.0;
            for xx in [x, -x] {
                if xx != 0.0 {
                    worst = worst.max((fast_atan2(y, xx) - y.atan2(xx)).abs());
                }
            }
        }
        assert!(worst < 1e-9, "worst error {worst:e}");
    }

    /// A dense random cloud (`n` points in a box of half-width `half` metres), plus points on
    /// the axes and exactly on pixel boundaries of the "wide" profile.
    fn test_points(seed: u64, n: usize, half: f64) -> Vec<[f64; 3]> {
        let mut state = seed;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut pts: Vec<[f64; 3]> =
            (0..n).map(|_| [(next() * 2.0 - 1.0) * half, (next() * 2.0 - 1.0) * half, next() * 20.0 - 12.0]).collect();
        pts.extend([
            [5.0, 0.0, 0.0],
            [-5.0, 0.0, 0.0],
            [-5.0, -0.0, 0.0],
            [0.0, 5.0, 0.0],
            [0.0, -5.0, 1.0],
            [0.0, 0.0, 3.0],
            [1.0, 1.0, 0.0],
            [-1.0, 1.0, 0.0],
            [-1.0, -1.0, 0.0],
            [1.0, 0.0, 1.0],
        ]);
        pts
    }

    fn test_profiles() -> [SensorProfile; 3] {
        [
            SensorProfile::kitti64(),
            SensorProfile::haomo32(),
            SensorProfile { name: "wide".into(), height: 128, width: 2048, fov_up: 22.5, fov_down: -22.5 },
        ]
    }

    #[test]
    fn fast_projection_equals_the_literal_f32_projection() {
        let xyz = test_points(0x1234_5678_9abc_def0, 200_000, 80.0)
            .into_iter()
            .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
            .collect();
        let cloud = PointCloud { xyz, ..Default::default() };
        for s in test_profiles() {
            assert_eq!(project(&cloud, &s, 80.0), project_exact(&cloud, &s, 80.0), "{}", s.name);
        }
    }

    #[test]
    fn fast_f64_projection_equals_the_literal_one() {
        // 200 010 points: the AVX2 blocks of four and the scalar tail both run
        let pts = test_points(0x0bad_cafe_1234_5678, 200_000, 60.0);
        for s in test_profiles() {
            let fast = project_f64(&pts, &s, 50.0);
            let exact = project_f64_exact(&pts, &s, 50.0);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert!(bits(&fast) == bits(&exact), "{}", s.name);
        }
    }

    #[test]
    fn roll_moves_columns() {
        let img = RangeImage { h: 1, w: 4, data: vec![1.0, 2.0, 3.0, 4.0] };
        assert_eq!(img.rolled(1).data, vec![4.0, 1.0, 2.0, 3.0]);
    }
}
