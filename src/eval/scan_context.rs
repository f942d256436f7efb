//! Scan Context (Kim and Kim, "Scan Context: Egocentric Spatial Descriptor for Place Recognition
//! within 3D Point Cloud Map", IROS 2018), the classic baseline `overlapd eval --baseline
//! scan-context` puts beside the learned descriptor.
//!
//! As the authors' code: the ground plane around the sensor split into 20 rings (up to 80 m) and
//! 60 sectors, each bin the maximum of `z + 2` (the sensor height the code assumes) over its
//! points, empty bins 0. The ring key (each ring's mean) finds the 10 nearest candidates; each is
//! then compared at every column shift by the mean over columns (both non-empty) of their cosine
//! distance, and the smallest wins. Sectors are counted from the +x axis counter-clockwise, so a
//! scan rotated by `k` sectors about z has its columns shifted by `k`.

use crate::eval::metrics::Candidates;

pub const RINGS: usize = 20;
pub const SECTORS: usize = 60;
pub const MAX_RADIUS: f64 = 80.0;
/// Added to z so that the ground (about 1.7 m below a car's LiDAR) is above 0.
pub const LIDAR_HEIGHT: f64 = 2.0;
/// Ring-key candidates re-ranked by the full distance.
pub const CANDIDATES: usize = 10;

/// One scan's descriptor: `RINGS x SECTORS` maximum heights and the ring key.
#[derive(Clone, Debug, PartialEq)]
pub struct ScanContext {
    pub bins: Vec<f32>,
    pub ring_key: Vec<f32>,
}

impl ScanContext {
    /// The descriptor of points in the sensor frame.
    pub fn new(points: &[[f64; 3]]) -> ScanContext {
        const EMPTY: f32 = -1000.0;
        let mut bins = vec![EMPTY; RINGS * SECTORS];
        for p in points {
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
            if !r.is_finite() || r >= MAX_RADIUS || !p[2].is_finite() {
                continue;
            }
            let ring = (((r / MAX_RADIUS) * RINGS as f64).ceil() as usize).clamp(1, RINGS) - 1;
            let deg = p[1].atan2(p[0]).to_degrees().rem_euclid(360.0);
            let sector = (((deg / 360.0) * SECTORS as f64).ceil() as usize).clamp(1, SECTORS) - 1;
            let b = &mut bins[ring * SECTORS + sector];
            *b = b.max((p[2] + LIDAR_HEIGHT) as f32);
        }
        bins.iter_mut().filter(|b| **b == EMPTY).for_each(|b| *b = 0.0);
        let ring_key = bins.chunks_exact(SECTORS).map(|r| r.iter().sum::<f32>() / SECTORS as f32).collect();
        ScanContext { bins, ring_key }
    }

    fn column(&self, c: usize) -> impl Iterator<Item = f32> + '_ {
        (0..RINGS).map(move |r| self.bins[r * SECTORS + c])
    }

    /// The Scan Context distance to `other` and the column shift that gives it: `other`'s
    /// column `(c + shift) % SECTORS` is compared with this one's column `c`.
    pub fn distance(&self, other: &ScanContext) -> (f32, usize) {
        let norms = |s: &ScanContext| -> Vec<f32> {
            (0..SECTORS).map(|c| s.column(c).map(|v| v * v).sum::<f32>().sqrt()).collect()
        };
        let (na, nb) = (norms(self), norms(other));
        let mut best = (f32::INFINITY, 0);
        for shift in 0..SECTORS {
            let (mut sum, mut count) = (0f32, 0usize);
            for (c, &nc) in na.iter().enumerate() {
                let o = (c + shift) % SECTORS;
                if nc == 0.0 || nb[o] == 0.0 {
                    continue;
                }
                let dot: f32 = self.column(c).zip(other.column(o)).map(|(a, b)| a * b).sum();
                sum += dot / (nc * nb[o]);
                count += 1;
            }
            let d = if count == 0 { 1.0 } else { 1.0 - sum / count as f32 };
            if d < best.0 {
                best = (d, shift);
            }
        }
        best
    }
}

fn ring_key_distance(a: &ScanContext, b: &ScanContext) -> f32 {
    a.ring_key.iter().zip(&b.ring_key).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Ranked candidates of `query` among `db[..limit]`: the [`CANDIDATES`] nearest ring keys by
/// Scan Context distance, then further ring-key neighbours (up to `k` in all) in ring-key order,
/// each with its Scan Context distance.
pub fn search(query: &ScanContext, db: &[ScanContext], limit: usize, k: usize) -> Candidates {
    let mut by_key: Vec<(usize, f32)> =
        db[..limit].iter().enumerate().map(|(j, d)| (j, ring_key_distance(query, d))).collect();
    by_key.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    by_key.truncate(k.max(CANDIDATES));
    let mut ranked: Candidates = by_key.iter().map(|&(j, _)| (j, query.distance(&db[j]).0)).collect();
    let head = CANDIDATES.min(ranked.len());
    ranked[..head].sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    ranked.truncate(k.max(1));
    ranked
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A scan with structure at every azimuth and range: walls, posts and a ground ring.
    fn cloud() -> Vec<[f64; 3]> {
        let mut pts = Vec::new();
        for i in 0..3600 {
            let a = (i as f64 + 0.5) / 3600.0 * std::f64::consts::TAU;
            let r = 6.0 + 40.0 * (0.5 + 0.5 * a.sin()) + 8.0 * (2.0 * a).cos().abs();
            for k in 0..6 {
                let z = -1.7 + k as f64 * (1.0 + (2.0 * a).sin().abs() * 3.0);
                pts.push([r * a.cos(), r * a.sin(), z]);
            }
            pts.push([3.0 * a.cos(), 3.0 * a.sin(), -1.7]);
        }
        pts
    }

    fn rotate(pts: &[[f64; 3]], yaw: f64) -> Vec<[f64; 3]> {
        let (c, s) = (yaw.cos(), yaw.sin());
        pts.iter().map(|p| [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]).collect()
    }

    #[test]
    fn a_rotated_scan_matches_at_the_shift_of_its_rotation() {
        let pts = cloud();
        let a = ScanContext::new(&pts);
        assert_eq!(a.distance(&a), (0.0, 0));
        for k in [1usize, 7, 30, 59] {
            // a rotation by k sectors, plus a little less than half a sector
            let yaw = (k as f64 + 0.3) * std::f64::consts::TAU / SECTORS as f64;
            let b = ScanContext::new(&rotate(&pts, yaw));
            let (d, shift) = a.distance(&b);
            assert_eq!(shift, k, "rotation by {k} sectors");
            assert!(d < 0.15, "distance {d} after a rotation by {k} sectors and 0.3 of one");
            let other = ScanContext::new(&pts.iter().map(|p| [p[0] * 0.6, p[1] * 1.3, p[2] * 0.5]).collect::<Vec<_>>());
            assert!(a.distance(&other).0 > 3.0 * d, "another place is farther");
            // the ring key hardly sees rotation
            assert!(ring_key_distance(&a, &b) < ring_key_distance(&a, &other) / 4.0);
        }
        // an exact multiple of the sector size: distance 0
        let b = ScanContext::new(&rotate(&pts, 12.0 * std::f64::consts::TAU / SECTORS as f64));
        let (d, shift) = a.distance(&b);
        assert_eq!(shift, 12);
        assert!(d < 1e-3, "{d}");
    }

    #[test]
    fn bins_hold_the_highest_point_and_empty_bins_are_zero() {
        let sc = ScanContext::new(&[[10.0, 0.5, -1.0], [10.5, 0.6, 3.0], [100.0, 0.0, 5.0], [-5.0, -0.01, 0.0]]);
        // 10 m is ring 2 (4 m rings), 2.9 degrees is sector 0
        assert_eq!(sc.bins[2 * SECTORS], 5.0);
        // (-5, -0.01): ring 1, 180.1 degrees is sector 30
        assert_eq!(sc.bins[SECTORS + 30], 2.0);
        assert_eq!(sc.bins.iter().filter(|b| **b != 0.0).count(), 2, "beyond 80 m is dropped");
    }

    #[test]
    fn search_finds_the_rotated_copy_first() {
        let pts = cloud();
        let db: Vec<ScanContext> = (0..15)
            .map(|i| {
                ScanContext::new(
                    &pts.iter()
                        .map(|p| [p[0] * (1.0 + 0.1 * i as f64), p[1], p[2] + 0.2 * i as f64])
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        let q = ScanContext::new(&rotate(&pts.iter().map(|p| [p[0] * 1.5, p[1], p[2] + 1.0]).collect::<Vec<_>>(), 2.0));
        let c = search(&q, &db, db.len(), 12);
        assert_eq!(c.len(), 12);
        assert_eq!(c[0].0, 5, "{c:?}");
        assert!(c[..CANDIDATES].windows(2).all(|w| w[0].1 <= w[1].1), "the candidates ranked by distance");
        assert_eq!(search(&q, &db, 3, 12).len(), 3, "only the database prefix");
    }
}
