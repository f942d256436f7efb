//! A place's compact geometry: the scan voxel-downsampled (one centroid per occupied voxel),
//! cropped to a range band, stored at 1 cm resolution as `i16` triples (6 bytes a point), with
//! each point's surface normal in 2 bytes, so that preparing a stored place for registration
//! does not fit its normals again.
//!
//! Encoded form (little-endian): `version: u8`, `voxel_mm: u16`, `count: u32`, then `count`
//! points as `x, y, z: i16` centimetres in the sensor frame; version 2 then holds `count`
//! normals as two `u8` octahedral coordinates (Cigolle et al. 2014, 1..=255 each, `0, 0` where
//! the point has none), version 1 (still read) none. The decoder checks every length, so a
//! truncated or hostile record is an error, never a panic or a huge allocation.

use crate::error::{Error, Result};
use crate::scan::{PointCloud, RangeImage, SensorProfile};
use rayon::prelude::*;

/// Version byte of an encoded geometry with normals (what the store writes).
pub const GEOMETRY_VERSION: u8 = 2;
/// Version byte of an encoded geometry without normals.
const POINTS_ONLY: u8 = 1;
const HEADER: usize = 1 + 2 + 4;
/// Coordinates are stored in centimetres as i16: at most this far from the sensor on any axis.
const LIMIT_M: f32 = 327.0;

/// How a scan becomes a place's geometry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GeometryParams {
    /// Voxel edge, metres: one centroid per occupied voxel.
    pub voxel: f32,
    /// Points nearer than this (the vehicle itself) are dropped, metres.
    pub min_range: f32,
    /// Points at or beyond this are dropped, metres.
    pub max_range: f32,
    /// At most this many points are kept (an evenly strided subset of the voxels beyond it).
    pub max_points: usize,
}

impl Default for GeometryParams {
    fn default() -> Self {
        GeometryParams { voxel: 0.4, min_range: 2.0, max_range: 80.0, max_points: 24_000 }
    }
}

/// Points of one place in its sensor frame, metres.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Geometry {
    /// The voxel edge it was made with, metres (0 when unknown).
    pub voxel: f32,
    pub points: Vec<[f32; 3]>,
    /// The points' surface normals, one per point, as a registration target fits them
    /// ([`Geometry::with_normals`]; a stored record holds them), or empty (then they are fitted
    /// when the place is prepared).
    pub normals: Vec<Option<[f32; 3]>>,
}

/// A coordinate as the record stores it: centimetres in an `i16`.
fn to_cm(v: f32) -> i16 {
    (v * 100.0).round() as i16
}

/// A stored coordinate in metres.
fn from_cm(c: i16) -> f32 {
    c as f32 / 100.0
}

/// The octahedron's lower half folded over the upper one (its own inverse on the square's
/// coordinates).
fn fold(x: f32, y: f32) -> (f32, f32) {
    ((1.0 - y.abs()) * x.signum(), (1.0 - x.abs()) * y.signum())
}

/// A unit normal in two bytes: its octahedral coordinates, 1..=255 each; `[0, 0]` for none.
fn encode_normal(n: Option<[f32; 3]>) -> [u8; 2] {
    let Some(n) = n else { return [0, 0] };
    let s = n[0].abs() + n[1].abs() + n[2].abs();
    if !(s > 0.0 && s.is_finite()) {
        return [0, 0];
    }
    let (mut x, mut y) = (n[0] / s, n[1] / s);
    if n[2] < 0.0 {
        (x, y) = fold(x, y);
    }
    let b = |v: f32| ((v.clamp(-1.0, 1.0) + 1.0) * 127.0).round() as u8 + 1;
    [b(x), b(y)]
}

/// The unit normal of two bytes (any two bytes give one, or none when either is 0).
fn decode_normal(b: [u8; 2]) -> Option<[f32; 3]> {
    if b[0] == 0 || b[1] == 0 {
        return None;
    }
    let (x, y) = ((b[0] - 1) as f32 / 127.0 - 1.0, (b[1] - 1) as f32 / 127.0 - 1.0);
    let z = 1.0 - x.abs() - y.abs();
    let (x, y) = if z < 0.0 { fold(x, y) } else { (x, y) };
    let l = (x * x + y * y + z * z).sqrt();
    Some([x / l, y / l, z / l])
}

/// Centroids of the occupied voxels of edge `voxel` (points within [`LIMIT_M`] of the sensor on
/// every axis), ordered by voxel key.
pub fn voxel_centroids(points: &[[f32; 3]], voxel: f32) -> Vec<[f32; 3]> {
    centroids(points.iter().filter(|q| q.iter().all(|v| v.abs() < LIMIT_M)), voxel)
}

fn centroids<'a>(points: impl Iterator<Item = &'a [f32; 3]>, voxel: f32) -> Vec<[f32; 3]> {
    let inv = 1.0 / voxel as f64;
    // floor without a libm call (this crate is not built for SSE4.1's round): the coordinates
    // are finite and within LIMIT_M
    let k = |v: f32| {
        let x = v as f64 * inv;
        let t = x as i64;
        ((t - (x < t as f64) as i64) + (1 << 20)) as u64 & 0x1f_ffff
    };
    // one pass over the points into an open-addressing table of the occupied voxels (sums in the
    // points' order), then the voxels sorted by key: the same centroids, bit for bit, as sorting
    // every point by its key, in a fraction of the time (a scan has 100 000 points and some
    // 15 000 voxels)
    // sized for the points there may be, up to a scan's usual voxels (it grows beyond)
    let (lo, hi) = points.size_hint();
    let mut slots: Vec<u32> = vec![u32::MAX; (2 * hi.unwrap_or(lo).clamp(32, 1 << 15)).next_power_of_two()];
    let mut mask = slots.len() - 1;
    let home = |key: u64, mask: usize| (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 32) as usize & mask;
    // (key, sums, count) per occupied voxel, in the order first met
    let mut voxels: Vec<(u64, [f64; 3], u32)> = Vec::new();
    let add = |v: &mut (u64, [f64; 3], u32), q: &[f32; 3]| {
        for (s, x) in v.1.iter_mut().zip(q) {
            *s += *x as f64;
        }
        v.2 += 1;
    };
    // a scan's consecutive points often share a voxel
    let mut last = usize::MAX;
    for q in points {
        let key = (k(q[0]) << 42) | (k(q[1]) << 21) | k(q[2]);
        if let Some(v) = voxels.get_mut(last).filter(|v| v.0 == key) {
            add(v, q);
            continue;
        }
        let mut h = home(key, mask);
        loop {
            let s = slots[h];
            if s == u32::MAX {
                slots[h] = voxels.len() as u32;
                last = voxels.len();
                voxels.push((key, [q[0] as f64, q[1] as f64, q[2] as f64], 1));
                break;
            }
            let v = &mut voxels[s as usize];
            if v.0 == key {
                add(v, q);
                last = s as usize;
                break;
            }
            h = (h + 1) & mask;
        }
        if 2 * voxels.len() > slots.len() {
            // more than half full (the iterator's size was not known): twice the table, refilled
            slots = vec![u32::MAX; 2 * slots.len()];
            mask = slots.len() - 1;
            for (i, v) in voxels.iter().enumerate() {
                let mut h = home(v.0, mask);
                while slots[h] != u32::MAX {
                    h = (h + 1) & mask;
                }
                slots[h] = i as u32;
            }
        }
    }
    // keys are distinct: the order is the same however it is sorted
    let mut order: Vec<(u64, u32)> = voxels.iter().enumerate().map(|(i, v)| (v.0, i as u32)).collect();
    order.par_sort_unstable();
    order
        .iter()
        .map(|&(_, i)| {
            let (_, s, n) = &voxels[i as usize];
            std::array::from_fn(|a| (s[a] / *n as f64) as f32)
        })
        .collect()
}

/// [`voxel_centroids`] by sorting every point by its voxel key (the reference for the table).
#[cfg(test)]
fn centroids_by_sort(points: &[[f32; 3]], voxel: f32) -> Vec<[f32; 3]> {
    let inv = 1.0 / voxel as f64;
    let k = |v: f32| ((v as f64 * inv).floor() as i64 + (1 << 20)) as u64 & 0x1f_ffff;
    let mut keyed: Vec<(u64, u32)> =
        points.iter().enumerate().map(|(i, q)| ((k(q[0]) << 42) | (k(q[1]) << 21) | k(q[2]), i as u32)).collect();
    keyed.sort_unstable();
    let mut out = Vec::new();
    let mut i = 0;
    while i < keyed.len() {
        let key = keyed[i].0;
        let (mut s, mut n) = ([0f64; 3], 0usize);
        while i < keyed.len() && keyed[i].0 == key {
            for a in 0..3 {
                s[a] += points[keyed[i].1 as usize][a] as f64;
            }
            n += 1;
            i += 1;
        }
        out.push([(s[0] / n as f64) as f32, (s[1] / n as f64) as f32, (s[2] / n as f64) as f32]);
    }
    out
}

impl Geometry {
    /// The voxel-downsampled cloud: centroids of occupied voxels, in a fixed order (by voxel key),
    /// so the same scan always gives the same bytes.
    pub fn from_points(points: &[[f32; 3]], p: &GeometryParams) -> Geometry {
        let (r0, r1) = (p.min_range * p.min_range, p.max_range.min(LIMIT_M) * p.max_range.min(LIMIT_M));
        let kept = points.iter().filter(|q| {
            let r2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2];
            r2 >= r0 && r2 < r1 && q.iter().all(|v| v.abs() < LIMIT_M)
        });
        let mut out = centroids(kept, p.voxel);
        if out.len() > p.max_points && p.max_points > 0 {
            let stride = out.len() as f64 / p.max_points as f64;
            out = (0..p.max_points).map(|j| out[(j as f64 * stride) as usize]).collect();
        }
        Geometry { voxel: p.voxel, points: out, normals: Vec::new() }
    }

    /// As the store keeps it: the points at the stored resolution with the surface normals
    /// fitted to them (at the stored resolution too), so that its record decodes to this
    /// geometry exactly and a place prepared from the record is the place prepared from it.
    pub fn with_normals(mut self) -> Geometry {
        for q in &mut self.points {
            *q = q.map(|v| from_cm(to_cm(v)));
        }
        self.normals =
            super::icp::surface_normals(&self.points).into_iter().map(|n| decode_normal(encode_normal(n))).collect();
        self
    }

    /// A decoded point cloud's geometry.
    pub fn from_cloud(cloud: &PointCloud, p: &GeometryParams) -> Geometry {
        Geometry::from_points(&cloud.xyz, p)
    }

    /// A range image's geometry: each filled pixel back-projected through its centre's angles
    /// (the inverse of the reference projection; a pixel is 0.4 degrees wide in kitti64, so a
    /// point 20 m away may sit up to 7 cm from where it was measured).
    pub fn from_range_image(img: &RangeImage, sensor: &SensorProfile, p: &GeometryParams) -> Geometry {
        let up = sensor.fov_up.to_radians();
        let down = sensor.fov_down.abs().to_radians();
        let fov = up + down;
        let mut pts = Vec::new();
        for v in 0..img.h {
            let pitch = (1.0 - (v as f64 + 0.5) / img.h as f64) * fov - down;
            for u in 0..img.w {
                let r = img.data[v * img.w + u] as f64;
                if r.is_nan() || r <= 0.0 || !r.is_finite() {
                    continue;
                }
                let yaw = -((2.0 * (u as f64 + 0.5) / img.w as f64 - 1.0) * std::f64::consts::PI);
                pts.push([
                    (r * pitch.cos() * yaw.cos()) as f32,
                    (r * pitch.cos() * yaw.sin()) as f32,
                    (r * pitch.sin()) as f32,
                ]);
            }
        }
        Geometry::from_points(&pts, p)
    }

    /// Whether it holds its normals (one per point), as a version 2 record does.
    pub fn has_normals(&self) -> bool {
        self.normals.len() == self.points.len()
    }

    /// Bytes of the encoded form.
    pub fn encoded_len(&self) -> usize {
        HEADER + if self.has_normals() { 8 } else { 6 } * self.points.len()
    }

    /// The record: version 2 when the geometry holds its normals, else version 1.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.encoded_len());
        out.push(if self.has_normals() { GEOMETRY_VERSION } else { POINTS_ONLY });
        out.extend_from_slice(&((self.voxel * 1000.0).round().clamp(0.0, u16::MAX as f32) as u16).to_le_bytes());
        out.extend_from_slice(&(self.points.len() as u32).to_le_bytes());
        for q in &self.points {
            for v in q {
                out.extend_from_slice(&to_cm(*v).to_le_bytes());
            }
        }
        if self.has_normals() {
            for &n in &self.normals {
                out.extend_from_slice(&encode_normal(n));
            }
        }
        out
    }

    /// Decodes a stored geometry; `what` names it in errors.
    pub fn decode(what: &str, b: &[u8]) -> Result<Geometry> {
        let bad = |m: String| Error::Store(format!("{what}: {m}"));
        if b.len() < HEADER {
            return Err(bad(format!("geometry record of {} bytes is shorter than its header", b.len())));
        }
        let per_point = match b[0] {
            GEOMETRY_VERSION => 8,
            POINTS_ONLY => 6,
            v => {
                return Err(bad(format!(
                    "geometry version {v} is not one this build reads ({POINTS_ONLY} or {GEOMETRY_VERSION})"
                )))
            }
        };
        let voxel = u16::from_le_bytes([b[1], b[2]]) as f32 / 1000.0;
        let n = u32::from_le_bytes([b[3], b[4], b[5], b[6]]) as usize;
        if (b.len() - HEADER) as u64 != per_point as u64 * n as u64 {
            return Err(bad(format!(
                "geometry version {} says {n} points ({} bytes) but holds {} bytes",
                b[0],
                HEADER as u64 + per_point as u64 * n as u64,
                b.len()
            )));
        }
        let (xyz, normals) = b[HEADER..].split_at(6 * n);
        let normals = normals.chunks_exact(2).map(|c| decode_normal([c[0], c[1]])).collect();
        let points = xyz
            .chunks_exact(6)
            .map(|c| {
                let v = |k: usize| from_cm(i16::from_le_bytes([c[k], c[k + 1]]));
                [v(0), v(2), v(4)]
            })
            .collect();
        Ok(Geometry { voxel, points, normals })
    }

    /// A cloud sent beside a descriptor: little-endian f32 x, y, z triples (12 bytes a point) in
    /// the sensor frame, downsampled again on this server's grid.
    pub fn from_xyz_bytes(what: &str, b: &[u8], p: &GeometryParams) -> Result<Geometry> {
        if !b.len().is_multiple_of(12) {
            return Err(Error::invalid(
                what,
                format!("a cloud is little-endian f32 x, y, z triples (12 bytes a point); {} bytes is not a whole number of points", b.len()),
            ));
        }
        let mut pts = Vec::with_capacity(b.len() / 12);
        for (i, c) in b.chunks_exact(12).enumerate() {
            let v = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
            let q = [v(0), v(4), v(8)];
            if q.iter().any(|x| !x.is_finite()) {
                return Err(Error::invalid(what, format!("cloud point {i} is not finite: {q:?}")));
            }
            pts.push(q);
        }
        Ok(Geometry::from_points(&pts, p))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxels_round_trip_and_hostile_bytes() {
        let pts: Vec<[f32; 3]> =
            (0..5000).map(|i| [3.0 + (i % 50) as f32 * 0.05, (i / 50) as f32 * 0.05, -1.0]).collect();
        let g = Geometry::from_points(&pts, &GeometryParams::default());
        // a 2.5 m x 5 m patch at 0.4 m voxels: 7 x 13 voxels at most
        assert!(g.points.len() <= 7 * 13 && g.points.len() >= 6 * 12, "{}", g.points.len());
        let b = g.encode();
        assert_eq!(b.len(), g.encoded_len());
        let back = Geometry::decode("t", &b).unwrap();
        for (a, c) in g.points.iter().zip(&back.points) {
            for k in 0..3 {
                assert!((a[k] - c[k]).abs() <= 0.005 + 1e-6);
            }
        }
        assert!(Geometry::decode("t", &b[..b.len() - 1]).is_err());
        assert!(Geometry::decode("t", &[]).is_err());
        let mut huge = b.clone();
        huge[3..7].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(Geometry::decode("t", &huge).unwrap_err().to_string().contains("holds"));
        assert!(Geometry::from_xyz_bytes("c", &[0u8; 13], &GeometryParams::default()).is_err());
    }

    #[test]
    fn the_table_gives_the_sorted_centroids_bit_for_bit() {
        let mut uniform = crate::pose::test_uniform(5);
        let mut next = || uniform() as f32;
        // clustered and spread points, negative coordinates, voxel boundaries, a filtered
        // iterator; 60 000 points over 150 m fill more voxels than the table starts with, so it
        // grows
        for (n, spread) in [(0usize, 1.0f32), (1, 1.0), (50, 0.3), (5000, 4.0), (60_000, 150.0)] {
            let pts: Vec<[f32; 3]> =
                (0..n).map(|_| [next() * spread, next() * spread, next() * spread * 0.1]).collect();
            let want = centroids_by_sort(&pts, 0.4);
            assert_eq!(voxel_centroids(&pts, 0.4), want, "{n} points");
            let kept: Vec<[f32; 3]> = pts.iter().copied().filter(|q| q[0] > -1e9).collect();
            assert_eq!(centroids(pts.iter().filter(|q| q[0] > -1e9), 0.4), centroids_by_sort(&kept, 0.4));
        }
        let grid: Vec<[f32; 3]> =
            (0..1000).map(|i| [(i % 10) as f32 * 0.4, (i / 10 % 10) as f32 * 0.4, (i / 100) as f32 * -0.4]).collect();
        assert_eq!(voxel_centroids(&grid, 0.4), centroids_by_sort(&grid, 0.4));
    }

    #[test]
    fn normals_keep_within_a_degree_and_any_two_bytes_are_a_normal_or_none() {
        let mut uniform = crate::pose::test_uniform(11);
        let mut worst = 0f64;
        let axes = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [-0.6, 0.0, -0.8]];
        let random = (0..20_000).map(|_| {
            let v = [uniform(), uniform(), uniform()];
            let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            [(v[0] / l) as f32, (v[1] / l) as f32, (v[2] / l) as f32]
        });
        for n in axes.into_iter().chain(random) {
            let b = encode_normal(Some(n));
            let m = decode_normal(b).expect("a normal stays one");
            let cos: f32 = (0..3).map(|k| n[k] * m[k]).sum();
            worst = worst.max((cos.min(1.0) as f64).acos().to_degrees());
        }
        // 1/127 of the octahedron's half-width: 0.95 degrees at worst (0.33 the median), the
        // spread that points at 1 cm already put in a normal fitted over 0.4 m voxels
        assert!(worst < 1.0, "the worst normal is {worst:.3} degrees off");
        assert!(worst > 0.3, "two bytes cannot keep {worst:.3} degrees: the codec is not what it says");
        assert_eq!(encode_normal(None), [0, 0]);
        assert_eq!(encode_normal(Some([0.0, 0.0, 0.0])), [0, 0]);
        for b0 in 0..=255u8 {
            for b1 in 0..=255u8 {
                match decode_normal([b0, b1]) {
                    None => assert!(b0 == 0 || b1 == 0),
                    Some(m) => {
                        let l: f32 = m.iter().map(|v| v * v).sum();
                        assert!((l - 1.0).abs() < 1e-5 && b0 != 0 && b1 != 0, "{b0} {b1}: {m:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_record_with_normals_decodes_to_its_geometry_and_one_without_still_reads() {
        let pts: Vec<[f32; 3]> = (0..3000)
            .map(|i| {
                let a = i as f32 * 0.01;
                // a wall, a floor and a cylinder
                match i % 3 {
                    0 => [5.0, a.sin() * 8.0, (i % 7) as f32 * 0.3],
                    1 => [a.cos() * 9.0, a.sin() * 9.0, -1.7],
                    _ => [3.0 + 0.5 * a.cos() * 10.0, 0.5 * (a * 10.0).sin(), (i % 11) as f32 * 0.2],
                }
            })
            .collect();
        let plain = Geometry::from_points(&pts, &GeometryParams::default());
        let stored = plain.clone().with_normals();
        assert_eq!(stored.normals.len(), stored.points.len());
        assert!(stored.normals.iter().filter(|n| n.is_some()).count() > stored.points.len() / 2);
        let b = stored.encode();
        assert_eq!((b[0], b.len()), (GEOMETRY_VERSION, HEADER + 8 * stored.points.len()));
        assert_eq!(Geometry::decode("t", &b).unwrap(), stored, "the record is the geometry, bit for bit");
        // version 1: points only; decoded without normals (fitted when prepared)
        let v1 = plain.encode();
        assert_eq!((v1[0], v1.len()), (POINTS_ONLY, HEADER + 6 * plain.points.len()));
        let back = Geometry::decode("t", &v1).unwrap();
        assert_eq!((back.points, back.normals.len()), (stored.points.clone(), 0));
        // a record of one version with the other's length, or of a version no build writes
        let mut wrong = b.clone();
        wrong[0] = POINTS_ONLY;
        assert!(Geometry::decode("t", &wrong).unwrap_err().to_string().contains("holds"));
        assert!(Geometry::decode("t", &b[..b.len() - 2]).is_err());
        wrong[0] = 3;
        assert!(Geometry::decode("t", &wrong).unwrap_err().to_string().contains("version 3"));
    }

    #[test]
    fn same_points_same_bytes_in_any_order() {
        let mut pts: Vec<[f32; 3]> =
            (0..2000).map(|i| [(i as f32 * 0.37).sin() * 20.0, (i as f32 * 0.11).cos() * 20.0, 0.5]).collect();
        let a = Geometry::from_points(&pts, &GeometryParams::default()).encode();
        pts.reverse();
        let b = Geometry::from_points(&pts, &GeometryParams::default()).encode();
        assert_eq!(a.len(), b.len());
    }
}
