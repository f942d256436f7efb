//! The relative yaw between a query and a place before registration, from their polar height
//! grids: as Scan Context does (Kim and Kim 2018), each cell of `RINGS` rings by `SECTORS`
//! sectors holds the highest point above the ground (z + 2 m), and the column shift with the
//! smallest mean cosine distance between non-empty columns is the yaw. The sectors here are 3
//! degrees (Scan Context's are 6), and the few best shifts that are local minima are all
//! returned: registration tries each and keeps the one that fits.

/// Rings of the grid, out to [`MAX_RADIUS`].
pub const RINGS: usize = 20;
/// Sectors over 360 degrees.
pub const SECTORS: usize = 120;
pub const MAX_RADIUS: f32 = 80.0;
const LIDAR_HEIGHT: f32 = 2.0;

/// A polar max-height grid, by sector (a sector's rings contiguous).
pub struct PolarGrid {
    bins: Vec<f32>,
    norms: Vec<f32>,
}

impl PolarGrid {
    /// The grid of points in the sensor frame.
    pub fn new(points: &[[f32; 3]]) -> PolarGrid {
        let mut bins = vec![0f32; RINGS * SECTORS];
        for p in points {
            let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
            if r.is_nan() || r >= MAX_RADIUS {
                continue;
            }
            let ring = ((r / MAX_RADIUS * RINGS as f32) as usize).min(RINGS - 1);
            let az = p[1].atan2(p[0]).rem_euclid(std::f32::consts::TAU);
            let sector = ((az / std::f32::consts::TAU * SECTORS as f32) as usize).min(SECTORS - 1);
            let b = &mut bins[sector * RINGS + ring];
            *b = b.max(p[2] + LIDAR_HEIGHT);
        }
        let norms = bins.chunks_exact(RINGS).map(|col| col.iter().map(|b| b * b).sum::<f32>().sqrt()).collect();
        PolarGrid { bins, norms }
    }

    /// The mean cosine distance between this grid's column `c` and `other`'s column `c + shift`.
    fn distance(&self, other: &PolarGrid, shift: usize) -> f32 {
        let (mut sum, mut n) = (0f32, 0usize);
        for c in 0..SECTORS {
            let o = (c + shift) % SECTORS;
            let (na, nb) = (self.norms[c], other.norms[o]);
            if na == 0.0 || nb == 0.0 {
                continue;
            }
            let (a, b) = (&self.bins[c * RINGS..(c + 1) * RINGS], &other.bins[o * RINGS..(o + 1) * RINGS]);
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            sum += dot / (na * nb);
            n += 1;
        }
        if n == 0 {
            1.0
        } else {
            1.0 - sum / n as f32
        }
    }
}

/// Up to `n` yaw hypotheses (radians, the rotation that takes query directions to place
/// directions), best first: the shifts that are local minima of the grid distance.
pub fn hypotheses(query: &PolarGrid, place: &PolarGrid, n: usize) -> Vec<(f64, f32)> {
    let d: Vec<f32> = (0..SECTORS).map(|s| query.distance(place, s)).collect();
    let mut minima: Vec<(usize, f32)> = (0..SECTORS)
        .filter(|&s| {
            let (l, r) = (d[(s + SECTORS - 1) % SECTORS], d[(s + 1) % SECTORS]);
            d[s] <= l && d[s] <= r
        })
        .map(|s| (s, d[s]))
        .collect();
    minima.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
    minima.truncate(n.max(1));
    minima
        .into_iter()
        .map(|(s, dist)| {
            let mut a = s as f64 / SECTORS as f64 * std::f64::consts::TAU;
            if a > std::f64::consts::PI {
                a -= std::f64::consts::TAU;
            }
            (a, dist)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_rotated_scene_gives_its_yaw() {
        // an irregular ring of posts
        let mut pts = Vec::new();
        for i in 0..360 {
            let a = (i as f32).to_radians();
            let r = 10.0 + 8.0 * ((a * 3.0).sin() * (a * 0.5).cos()).abs();
            let h = 1.0 + 3.0 * ((a * 7.0).cos() * 0.5 + 0.5);
            for z in 0..4 {
                pts.push([r * a.cos(), r * a.sin(), -1.7 + h * z as f32 / 3.0]);
            }
        }
        for deg in [-170.0f64, -45.0, 0.0, 33.0, 120.0] {
            let th = deg.to_radians() as f32;
            let rot: Vec<[f32; 3]> = pts
                .iter()
                .map(|p| [th.cos() * p[0] - th.sin() * p[1], th.sin() * p[0] + th.cos() * p[1], p[2]])
                .collect();
            // the place is the rotated scene; the query the original: query -> place is +deg
            let h = hypotheses(&PolarGrid::new(&pts), &PolarGrid::new(&rot), 3);
            let err = (h[0].0.to_degrees() - deg + 540.0).rem_euclid(360.0) - 180.0;
            assert!(err.abs() <= 3.0, "yaw {deg}: got {:?}", h);
        }
    }
}
