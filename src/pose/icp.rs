//! Point-to-plane ICP (Chen and Medioni 1992) of a query cloud onto a place's geometry.
//!
//! The target keeps a k-d tree (kiddo) of its points and a normal per point from its
//! [`NORMAL_NEIGHBOURS`] nearest neighbours (the smallest eigenvector of their covariance). Each
//! iteration moves the query by the current estimate `T` (query -> place), pairs every point
//! with its nearest target point within the stage's correspondence distance, and solves the
//! Gauss-Newton step of `sum w (n . (T p - q))^2` over a right perturbation `T exp(xi)` with
//! Huber weights. The correspondence distance shrinks over [`IcpParams::stages`] (coarse to fine),
//! which is what lets a guess metres and degrees off converge. The Hessian `H = sum J^T J` of
//! the last iteration, divided by the residual variance, is the estimate's information matrix.

use super::se3::{self, Iso};
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use kiddo::SquaredEuclidean;
use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};
use rayon::prelude::*;
use std::num::NonZero;

/// Neighbours a target normal is fitted to.
pub const NORMAL_NEIGHBOURS: usize = 10;
/// Neighbours further than this do not shape a normal, metres.
const NORMAL_RADIUS: f32 = 2.0;

type Tree = ImmutableKdTree<f32, u32, 3, 32>;

/// A place's geometry prepared for registration: points, their normals and a k-d tree.
pub struct Target {
    pub points: Vec<[f32; 3]>,
    /// Unit normals; `None` where the neighbourhood is too sparse or not a surface.
    pub normals: Vec<Option<[f32; 3]>>,
    tree: Tree,
}

impl Target {
    pub fn new(points: Vec<[f32; 3]>) -> Target {
        let tree = Tree::new_from_slice(&points);
        let normals = points
            .par_iter()
            .map(|p| {
                if points.len() < NORMAL_NEIGHBOURS {
                    return None;
                }
                let nn = tree.nearest_n::<SquaredEuclidean>(p, NonZero::new(NORMAL_NEIGHBOURS).unwrap());
                let near: Vec<Vector3<f64>> = nn
                    .iter()
                    .filter(|n| n.distance <= NORMAL_RADIUS * NORMAL_RADIUS)
                    .map(|n| {
                        let q = points[n.item as usize];
                        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
                    })
                    .collect();
                if near.len() < 5 {
                    return None;
                }
                let mean = near.iter().sum::<Vector3<f64>>() / near.len() as f64;
                let mut c = Matrix3::zeros();
                for q in &near {
                    let d = q - mean;
                    c += d * d.transpose();
                }
                let e = c.symmetric_eigen();
                let mut idx = [0usize, 1, 2];
                idx.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
                // a surface: the smallest spread well below the middle one
                if e.eigenvalues[idx[0]] > 0.3 * e.eigenvalues[idx[1]] {
                    return None;
                }
                let n = e.eigenvectors.column(idx[0]);
                Some([n[0] as f32, n[1] as f32, n[2] as f32])
            })
            .collect();
        Target { points, normals, tree }
    }

    /// The nearest target point to `p`: (index, squared distance).
    pub fn nearest(&self, p: &[f32; 3]) -> (usize, f32) {
        let n = self.tree.nearest_one::<SquaredEuclidean>(p);
        (n.item as usize, n.distance)
    }

    /// Bytes this target holds in memory (for the cache's bound).
    pub fn heap_bytes(&self) -> usize {
        self.points.len() * (12 + 16 + 24)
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
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams { stages: vec![3.0, 1.5, 0.75, 0.4], max_iterations: 20, rotation_eps: 1e-4, translation_eps: 1e-3 }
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
    fn add(mut self, o: Acc) -> Acc {
        self.h += o.h;
        self.b += o.b;
        self.hu += o.hu;
        self.sq += o.sq;
        self.n += o.n;
        self
    }
}

fn linearize(source: &[[f32; 3]], target: &Target, t: &Iso, max_d: f32, huber: f64) -> Acc {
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
                let (i, d2) = target.nearest(&pf);
                if d2 > max_d * max_d {
                    continue;
                }
                let Some(n) = target.normals[i] else { continue };
                let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
                let q = target.points[i];
                let res = n.dot(&(pw - Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)));
                // right perturbation: d/dw = p x (R^T n), d/dv = R^T n
                let nl = rt * n;
                let jw = pv.cross(&nl);
                let j = Vector6::new(jw[0], jw[1], jw[2], nl[0], nl[1], nl[2]);
                let w = if res.abs() <= huber { 1.0 } else { huber / res.abs() };
                let jj = j * j.transpose();
                a.h += w * jj;
                a.b += w * res * j;
                a.hu += jj;
                a.sq += res * res;
                a.n += 1;
            }
            a
        })
        .reduce(Acc::zero, Acc::add)
}

/// Aligns `source` (query points) to `target` from `init` (query -> place).
pub fn align(source: &[[f32; 3]], target: &Target, init: Iso, p: &IcpParams) -> IcpResult {
    let mut t = init;
    let mut iterations = 0;
    let mut last = Acc::zero();
    let mut converged = false;
    for (si, &d) in p.stages.iter().enumerate() {
        let huber = (d as f64 / 4.0).max(0.05);
        converged = false;
        for _ in 0..p.max_iterations {
            iterations += 1;
            last = linearize(source, target, &t, d, huber);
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
            if rot < p.rotation_eps && tr < p.translation_eps {
                converged = true;
                break;
            }
        }
        if si + 1 == p.stages.len() && converged {
            // the final linearization at the converged estimate
            last = linearize(source, target, &t, d, huber);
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
                    target.nearest(&[pw.x as f32, pw.y as f32, pw.z as f32]).1 <= d * d
                })
                .count()
        })
        .sum();
    hits as f64 / source.len() as f64
}
