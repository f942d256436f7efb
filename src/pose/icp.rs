//! Point-to-plane ICP (Chen and Medioni 1992) of a query cloud onto a place's geometry.
//!
//! The target keeps its points in a voxel hash ([`VoxelGrid`]) with a normal per point from its
//! [`NORMAL_NEIGHBOURS`] nearest neighbours (the smallest eigenvector of their covariance), and a
//! coarse level ([`COARSE_VOXEL`] centroids) for the stages with long correspondences. Each
//! iteration moves the query by the current estimate `T` (query -> place), pairs every point
//! with its nearest target point within the stage's correspondence distance, and solves the
//! Gauss-Newton step of `sum w (n . (T p - q))^2` over a right perturbation `T exp(xi)` with
//! Huber weights. The correspondence distance shrinks over [`IcpParams::stages`] (coarse to fine),
//! which is what lets a guess metres and degrees off converge. The Hessian `H = sum J^T J` of
//! the last iteration, divided by the residual variance, is the estimate's information matrix.

use super::grid::VoxelGrid;
use super::se3::{self, Iso};
use nalgebra::{Matrix6, Vector3, Vector6};
use rayon::prelude::*;

/// Neighbours a target normal is fitted to.
pub const NORMAL_NEIGHBOURS: usize = 10;
/// Neighbours further than this do not shape a normal, metres.
const NORMAL_RADIUS: f32 = 2.0;
/// The fine level's cell edge: stages with a correspondence distance up to this search the
/// place's own points (a search's cube touches at most 27 cells).
pub const FINE_CELL: f32 = 0.8;
/// The coarse level: the place's points averaged over voxels of this edge (metres), with normals
/// from the fine points within it, in cells of [`COARSE_CELL`]; the stages beyond [`FINE_CELL`]
/// search it.
pub const COARSE_VOXEL: f32 = 1.2;
pub const COARSE_CELL: f32 = 3.0;

/// Points with their normals and a voxel hash of them.
pub struct Level {
    pub points: Vec<[f32; 3]>,
    /// Unit normals; `None` where the neighbourhood is too sparse or not a surface.
    pub normals: Vec<Option<[f32; 3]>>,
    grid: VoxelGrid,
}

/// Each point's surface normal: the normal of its [`NORMAL_NEIGHBOURS`] nearest points within
/// 2 m (none where there are fewer points, or they are not a surface). What a target's fine level
/// holds.
pub fn surface_normals(points: &[[f32; 3]]) -> Vec<Option<[f32; 3]>> {
    normals_in(points, &VoxelGrid::new(points, FINE_CELL))
}

fn normals_in(points: &[[f32; 3]], grid: &VoxelGrid) -> Vec<Option<[f32; 3]>> {
    points
        .par_iter()
        .map_init(Vec::new, |near, p| {
            if points.len() < NORMAL_NEIGHBOURS {
                return None;
            }
            grid.k_nearest(p, NORMAL_NEIGHBOURS, NORMAL_RADIUS, near);
            normal_of(near)
        })
        .collect()
}

/// A place's geometry prepared for registration: its points with normals (the fine level) and a
/// coarser copy for the first stages.
pub struct Target {
    pub fine: Level,
    pub coarse: Level,
}

/// The normal of a neighbourhood (the smallest eigenvector of its covariance), if it is a
/// surface: the smallest spread well below the middle one.
fn normal_of(near: &[(f32, [f32; 3])]) -> Option<[f32; 3]> {
    if near.len() < 5 {
        return None;
    }
    let n = near.len() as f64;
    let mut mean = [0f64; 3];
    for (_, q) in near {
        for a in 0..3 {
            mean[a] += q[a] as f64 / n;
        }
    }
    let mut c = [[0f64; 3]; 3];
    for (_, q) in near {
        let d = [q[0] as f64 - mean[0], q[1] as f64 - mean[1], q[2] as f64 - mean[2]];
        for r in 0..3 {
            for k in r..3 {
                c[r][k] += d[r] * d[k];
            }
        }
    }
    let (l0, l1) = smallest_eigenvalues(&c);
    if l0.is_nan() || l0 > 0.3 * l1 || l1 <= 0.0 {
        return None;
    }
    // the null direction of C - l0 I: the longest cross product of two of its rows
    let m = |r: usize, k: usize| {
        let v = if r <= k { c[r][k] } else { c[k][r] };
        if r == k {
            v - l0
        } else {
            v
        }
    };
    let rows: [[f64; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|k| m(r, k)));
    let cross =
        |a: &[f64; 3], b: &[f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let norm2 = |v: &[f64; 3]| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    let best = [cross(&rows[0], &rows[1]), cross(&rows[0], &rows[2]), cross(&rows[1], &rows[2])]
        .into_iter()
        .max_by(|a, b| norm2(a).total_cmp(&norm2(b)))?;
    let len = norm2(&best).sqrt();
    (len > 0.0 && len.is_finite()).then(|| [(best[0] / len) as f32, (best[1] / len) as f32, (best[2] / len) as f32])
}

/// The two smallest eigenvalues of a symmetric 3 x 3 matrix (upper triangle given), ascending,
/// in closed form (the trigonometric solution of the characteristic cubic).
fn smallest_eigenvalues(c: &[[f64; 3]; 3]) -> (f64, f64) {
    let q = (c[0][0] + c[1][1] + c[2][2]) / 3.0;
    let p1 = c[0][1] * c[0][1] + c[0][2] * c[0][2] + c[1][2] * c[1][2];
    let p2 = (c[0][0] - q).powi(2) + (c[1][1] - q).powi(2) + (c[2][2] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if p == 0.0 || !p.is_finite() {
        return (q, q);
    }
    let b = |r: usize, k: usize| {
        let v = if r <= k { c[r][k] } else { c[k][r] };
        (if r == k { v - q } else { v }) / p
    };
    let det = b(0, 0) * (b(1, 1) * b(2, 2) - b(1, 2) * b(2, 1)) - b(0, 1) * (b(1, 0) * b(2, 2) - b(1, 2) * b(2, 0))
        + b(0, 2) * (b(1, 0) * b(2, 1) - b(1, 1) * b(2, 0));
    let phi = (det / 2.0).clamp(-1.0, 1.0).acos() / 3.0;
    let largest = q + 2.0 * p * phi.cos();
    let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
    (smallest, 3.0 * q - largest - smallest)
}

impl Level {
    fn new(points: Vec<[f32; 3]>, normals: Vec<Option<[f32; 3]>>, cell: f32) -> Level {
        Level { grid: VoxelGrid::new(&points, cell), points, normals }
    }

    /// The nearest point within `d` of `p`: (index, squared distance).
    #[inline]
    fn nearest(&self, p: &[f32; 3], d: f32) -> Option<(usize, f32)> {
        self.grid.nearest(p, d)
    }
}

impl Target {
    /// The target of these points, their normals fitted ([`surface_normals`]).
    pub fn new(points: Vec<[f32; 3]>) -> Target {
        let grid = VoxelGrid::new(&points, FINE_CELL);
        let normals = normals_in(&points, &grid);
        Target::of(Level { points, normals, grid })
    }

    /// The target of these points with their normals given (a stored geometry's, fitted by
    /// [`surface_normals`]); one normal per point.
    pub fn with_normals(points: Vec<[f32; 3]>, normals: Vec<Option<[f32; 3]>>) -> Target {
        assert_eq!(points.len(), normals.len(), "one normal per point");
        Target::of(Level { grid: VoxelGrid::new(&points, FINE_CELL), points, normals })
    }

    fn of(fine: Level) -> Target {
        // the coarse level: voxel centroids, each with the normal of the fine points around it
        let centroids = super::geometry::voxel_centroids(&fine.points, COARSE_VOXEL);
        let coarse_normals: Vec<Option<[f32; 3]>> = centroids
            .par_iter()
            .map_init(Vec::new, |near, c| {
                fine.grid.k_nearest(c, usize::MAX, COARSE_VOXEL, near);
                normal_of(near)
            })
            .collect();
        let coarse = Level::new(centroids, coarse_normals, COARSE_CELL);
        Target { fine, coarse }
    }

    /// The place's points (the fine level).
    pub fn points(&self) -> &[[f32; 3]] {
        &self.fine.points
    }

    /// Bytes this target holds in memory (for the cache's bound).
    pub fn heap_bytes(&self) -> usize {
        let level = |l: &Level| l.points.len() * (12 + 16) + l.grid.heap_bytes();
        level(&self.fine) + level(&self.coarse)
    }

    /// The level a stage with correspondence distance `d` searches.
    fn level(&self, d: f32) -> &Level {
        if d > FINE_CELL {
            &self.coarse
        } else {
            &self.fine
        }
    }
}

/// How ICP runs.
#[derive(Clone, Debug, PartialEq)]
pub struct IcpParams {
    /// Correspondence distances of the stages, metres, coarse to fine.
    pub stages: Vec<f32>,
    /// Iterations at most per stage.
    pub max_iterations: u32,
    /// A stage ends when a step rotates less than this (radians) and moves less than
    /// `translation_eps` metres.
    pub rotation_eps: f64,
    pub translation_eps: f64,
    /// The stages before the last end on steps this many times larger (the next stage refines).
    pub coarse_eps_scale: f64,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            stages: vec![3.0, 1.5, 0.75, 0.4],
            max_iterations: 10,
            rotation_eps: 1e-4,
            translation_eps: 1e-3,
            coarse_eps_scale: 10.0,
        }
    }
}

/// What one ICP run found.
#[derive(Clone, Debug)]
pub struct IcpResult {
    /// Query -> place.
    pub transform: Iso,
    /// The last stage ended on a small step (not on its iteration limit).
    pub converged: bool,
    pub iterations: u32,
    /// Correspondences of the last iteration.
    pub inliers: usize,
    /// Root mean square point-to-plane residual of those, metres.
    pub rmse: f64,
    /// `sum J^T J` over them, twist order (rotation, translation), right perturbation.
    pub hessian: Matrix6<f64>,
}

#[derive(Clone, Copy)]
struct Acc {
    h: Matrix6<f64>,
    b: Vector6<f64>,
    hu: Matrix6<f64>,
    sq: f64,
    n: usize,
}

impl Acc {
    fn zero() -> Acc {
        Acc { h: Matrix6::zeros(), b: Vector6::zeros(), hu: Matrix6::zeros(), sq: 0.0, n: 0 }
    }
    /// The full matrices from the lower triangles the rank-one updates keep.
    fn mirrored(mut self) -> Acc {
        self.h.fill_upper_triangle_with_lower_triangle();
        self.hu.fill_upper_triangle_with_lower_triangle();
        self
    }
    fn add(mut self, o: Acc) -> Acc {
        self.h += o.h;
        self.b += o.b;
        self.hu += o.hu;
        self.sq += o.sq;
        self.n += o.n;
        self
    }
}

fn linearize(source: &[[f32; 3]], target: &Level, t: &Iso, max_d: f32, huber: f64) -> Acc {
    let r = t.rotation.to_rotation_matrix();
    let rt = r.transpose();
    let tv = t.translation.vector;
    source
        .par_chunks(256)
        .map(|chunk| {
            let mut a = Acc::zero();
            for p in chunk {
                let pv = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                let pw = r * pv + tv;
                let pf = [pw[0] as f32, pw[1] as f32, pw[2] as f32];
                let Some((i, _)) = target.nearest(&pf, max_d) else { continue };
                let Some(n) = target.normals[i] else { continue };
                let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
                let q = target.points[i];
                let res = n.dot(&(pw - Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)));
                // right perturbation: d/dw = p x (R^T n), d/dv = R^T n
                let nl = rt * n;
                let jw = pv.cross(&nl);
                let j = Vector6::new(jw[0], jw[1], jw[2], nl[0], nl[1], nl[2]);
                let w = if res.abs() <= huber { 1.0 } else { huber / res.abs() };
                // symmetric rank-one updates of the lower triangles (mirrored once per sum)
                a.h.syger(w, &j, &j, 1.0);
                a.b += w * res * j;
                a.hu.syger(1.0, &j, &j, 1.0);
                a.sq += res * res;
                a.n += 1;
            }
            a
        })
        .reduce(Acc::zero, Acc::add)
        .mirrored()
}

/// Aligns `source` (query points) to `target` from `init` (query -> place).
pub fn align(source: &[[f32; 3]], target: &Target, init: Iso, p: &IcpParams) -> IcpResult {
    let mut t = init;
    let mut iterations = 0;
    let mut last = Acc::zero();
    let mut converged = false;
    for (si, &d) in p.stages.iter().enumerate() {
        let huber = (d as f64 / 4.0).max(0.05);
        let scale = if si + 1 == p.stages.len() { 1.0 } else { p.coarse_eps_scale };
        converged = false;
        for _ in 0..p.max_iterations {
            iterations += 1;
            last = linearize(source, target.level(d), &t, d, huber);
            if last.n < 6 {
                return IcpResult {
                    transform: t,
                    converged: false,
                    iterations,
                    inliers: last.n,
                    rmse: f64::INFINITY,
                    hessian: last.hu,
                };
            }
            // a little damping keeps a step finite along a direction nothing constrains
            let damp = Matrix6::identity() * (1e-6 * last.h.trace().max(1e-9));
            let Some(ch) = (last.h + damp).cholesky() else { break };
            let xi = -ch.solve(&last.b);
            t *= se3::exp(&xi);
            let (rot, tr) = (Vector3::new(xi[0], xi[1], xi[2]).norm(), Vector3::new(xi[3], xi[4], xi[5]).norm());
            if rot < p.rotation_eps * scale && tr < p.translation_eps * scale {
                converged = true;
                break;
            }
        }
        if !converged && si + 1 < p.stages.len() {
            // a coarse stage that does not settle in its iterations: the finer ones will not
            // rescue it (not converged)
            break;
        }
        if si + 1 == p.stages.len() && converged {
            // the final linearization at the converged estimate
            last = linearize(source, target.level(d), &t, d, huber);
        }
    }
    let rmse = if last.n > 0 { (last.sq / last.n as f64).sqrt() } else { f64::INFINITY };
    IcpResult { transform: t, converged, iterations, inliers: last.n, rmse, hessian: last.hu }
}

/// The fraction of `source` points (moved by `t`) with a target point within `d` metres.
pub fn fitness(source: &[[f32; 3]], target: &Target, t: &Iso, d: f32) -> f64 {
    if source.is_empty() {
        return 0.0;
    }
    let hits: usize = source
        .par_chunks(512)
        .map(|chunk| {
            chunk
                .iter()
                .filter(|p| {
                    let pw = t * nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
                    target.fine.grid.any_within(&[pw.x as f32, pw.y as f32, pw.z as f32], d)
                })
                .count()
        })
        .sum();
    hits as f64 / source.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    #[test]
    fn closed_form_eigenvalues_and_normals_match_nalgebra() {
        let mut next = crate::pose::test_uniform(11);
        for trial in 0..500 {
            // a noisy plane of random orientation, or a random blob
            let n = Vector3::new(next(), next(), next()).normalize();
            let u = n.cross(&Vector3::new(next(), next(), next())).normalize();
            let v = n.cross(&u);
            let flat = if trial % 3 == 0 { 1.0 } else { 0.02 };
            let near: Vec<(f32, [f32; 3])> = (0..12)
                .map(|_| {
                    let p = u * next() * 2.0 + v * next() * 2.0 + n * next() * flat + Vector3::new(30.0, -4.0, 1.0);
                    (0.0, [p[0] as f32, p[1] as f32, p[2] as f32])
                })
                .collect();
            let pts: Vec<Vector3<f64>> =
                near.iter().map(|q| Vector3::new(q.1[0] as f64, q.1[1] as f64, q.1[2] as f64)).collect();
            let mean = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
            let mut c = Matrix3::zeros();
            for q in &pts {
                c += (q - mean) * (q - mean).transpose();
            }
            let e = c.symmetric_eigen();
            let mut ev: Vec<(f64, usize)> = e.eigenvalues.iter().copied().zip(0..3).collect();
            ev.sort_by(|a, b| a.0.total_cmp(&b.0));
            let upper = [[c[(0, 0)], c[(0, 1)], c[(0, 2)]], [0.0, c[(1, 1)], c[(1, 2)]], [0.0, 0.0, c[(2, 2)]]];
            let (l0, l1) = smallest_eigenvalues(&upper);
            let scale = ev[2].0;
            assert!(
                (l0 - ev[0].0).abs() <= 1e-9 * scale && (l1 - ev[1].0).abs() <= 1e-9 * scale,
                "{l0} {l1} vs {ev:?}"
            );
            let want = e.eigenvectors.column(ev[0].1);
            match normal_of(&near) {
                Some(got) => {
                    assert!(ev[0].0 <= 0.3 * ev[1].0);
                    let dot = (got[0] as f64 * want[0] + got[1] as f64 * want[1] + got[2] as f64 * want[2]).abs();
                    assert!(dot > 1.0 - 1e-5, "normal {got:?} against {want:?}");
                }
                None => assert!(ev[0].0 > 0.3 * ev[1].0, "a surface refused: {ev:?}"),
            }
        }
    }
}
