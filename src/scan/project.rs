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

use super::decode::PointCloud;
use super::sensor::SensorProfile;

/// A range image, row-major `h x w`, empty pixels -1.
#[derive(Clone, Debug, PartialEq)]
pub struct RangeImage {
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl RangeImage {
    /// The image rolled by `shift` columns (a yaw rotation of the sensor).
    pub fn rolled(&self, shift: usize) -> RangeImage {
        let mut data = vec![0f32; self.data.len()];
        for r in 0..self.h {
            let row = &self.data[r * self.w..(r + 1) * self.w];
            for c in 0..self.w {
                data[r * self.w + (c + shift) % self.w] = row[c];
            }
        }
        RangeImage { h: self.h, w: self.w, data }
    }
}

/// The float type a projection runs in.
trait Real: Copy + PartialOrd + std::ops::Add<Output = Self> + std::ops::Sub<Output = Self> + std::ops::Mul<Output = Self> + std::ops::Div<Output = Self> {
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

/// The projection, generic over the float type it runs in; `out` holds the ranges.
fn project_into<T: Real>(points: impl Iterator<Item = [T; 3]>, sensor: &SensorProfile, max_range: f64, out: &mut [T]) {
    let (h, w) = (sensor.height, sensor.width);
    let fov_up = sensor.fov_up / 180.0 * std::f64::consts::PI;
    let fov_down = sensor.fov_down / 180.0 * std::f64::consts::PI;
    let fov = T::from_f64(fov_down.abs() + fov_up.abs());
    let fov_down_abs = T::from_f64(fov_down.abs());
    let pi = T::from_f64(std::f64::consts::PI);
    let max_range = T::from_f64(max_range);
    let (wf, hf) = (T::from_usize(w), T::from_usize(h));
    for p in out.iter_mut() {
        *p = T::from_f64(-1.0);
    }
    for [x, y, z] in points {
        let r = ((x * x + y * y) + z * z).sqrt();
        if !(r > T::ZERO && r < max_range) {
            continue;
        }
        let yaw = y.atan2(x).neg();
        let pitch = (z / r).asin();
        let u = (T::HALF * (yaw / pi + T::ONE)) * wf;
        let v = (T::ONE - (pitch + fov_down_abs) / fov) * hf;
        let (u, v) = (u.floor_clamped(w), v.floor_clamped(h));
        let px = &mut out[v * w + u];
        if *px < T::ZERO || r < *px {
            *px = r;
        }
    }
}

/// Projects a cloud in f32, exactly as the reference does for `.bin` scans.
pub fn project(cloud: &PointCloud, sensor: &SensorProfile, max_range: f32) -> RangeImage {
    let mut data = vec![0f32; sensor.height * sensor.width];
    project_into(cloud.xyz.iter().copied(), sensor, max_range as f64, &mut data);
    RangeImage { h: sensor.height, w: sensor.width, data }
}

/// Projects f64 points in f64, as the reference overlap computation does; ranges in f64.
pub fn project_f64(points: &[[f64; 3]], sensor: &SensorProfile, max_range: f64) -> Vec<f64> {
    let mut data = vec![0f64; sensor.height * sensor.width];
    project_into(points.iter().copied(), sensor, max_range, &mut data);
    data
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_point_wins_and_far_points_are_dropped() {
        let s = SensorProfile::kitti64();
        let cloud = PointCloud { xyz: vec![[10.0, 0.0, 0.0], [5.0, 0.0, 0.0], [100.0, 0.0, 0.0], [0.0, 0.0, 0.0]], ..Default::default() };
        let img = project(&cloud, &s, 80.0);
        let valid: Vec<f32> = img.data.iter().copied().filter(|&v| v >= 0.0).collect();
        assert_eq!(valid, vec![5.0]);
        // straight ahead: yaw 0 is the middle column
        let k = img.data.iter().position(|&v| v == 5.0).unwrap();
        assert_eq!(k % 900, 450);
    }

    #[test]
    fn roll_moves_columns() {
        let img = RangeImage { h: 1, w: 4, data: vec![1.0, 2.0, 3.0, 4.0] };
        assert_eq!(img.rolled(1).data, vec![4.0, 1.0, 2.0, 3.0]);
    }
}
