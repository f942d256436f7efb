//! NetVLAD clusters initialised from the features they will pool, as the NetVLAD paper does
//! (Arandjelovic et al., CVPR 2016, section 3.2 and its code): k-means over local features of
//! training images gives the centroids `c_k`; the soft assignment becomes
//! `softmax_k(alpha * c^_k . x)` with `c^_k = c_k / |c_k|` and no bias, with `alpha` chosen so that
//! a feature's nearest centroid gets about 100 times the weight of its second nearest on average
//! (`alpha = -ln(0.01) / mean(c^_1 . x - c^_2 . x)`). Without it, the network's random assignment
//! weights spread every feature almost evenly over the 64 clusters, so every scan pools to nearly
//! the same VLAD.

use crate::error::{Error, Result};
use crate::model::forward::{CLUSTERS, VLAD_FEATURES};
use crate::model::kernels::{par, rm, rm_mut};
use crate::model::tape::Tape;
use crate::model::{Network, Workspace, DESC_DIM};
use crate::sim::rng::Rng;
use faer::linalg::matmul::matmul;
use faer::Accum;

/// What the initialisation did, for the training log.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct VladInit {
    pub images: usize,
    pub features: usize,
    pub iterations: usize,
    /// Mean squared distance of a feature to its centroid after the last iteration.
    pub inertia: f64,
    pub alpha: f64,
}

/// Local features (NetVLAD's inputs, L2-normalized, `VLAD_FEATURES` each) sampled from `n`
/// images of `h x w` back to back: `per_image` distinct columns of each, drawn from `seed`.
pub fn sample_features(
    net: &Network,
    images: &[f32],
    n: usize,
    h: usize,
    w: usize,
    per_image: usize,
    seed: u64,
) -> Vec<f32> {
    assert_eq!(images.len(), n * h * w, "image buffer size");
    let per_image = per_image.min(w);
    let mut ws = Workspace::default();
    let mut tape = Tape::default();
    let mut out = Vec::with_capacity(n * per_image * VLAD_FEATURES);
    let mut rng = Rng::new(seed, &[0x766c_6164]);
    const BATCH: usize = 8;
    for start in (0..n).step_by(BATCH) {
        let b = BATCH.min(n - start);
        let mut desc = vec![0f32; b * DESC_DIM];
        net.forward_train(&images[start * h * w..(start + b) * h * w], b, h, w, &mut desc, &mut ws, &mut tape);
        for s in 0..b {
            // distinct columns
            let mut cols: Vec<usize> = (0..w).collect();
            rng.draw_prefix(&mut cols, per_image);
            for &c in &cols[..per_image] {
                let t = s * w + c;
                out.extend_from_slice(&tape.gn[t * VLAD_FEATURES..(t + 1) * VLAD_FEATURES]);
            }
        }
    }
    out
}

/// Lloyd's k-means on row-major `n x d` points: `k` centroids seeded by k-means++ from `seed`,
/// at most `iterations` rounds (fewer when no assignment changes); a cluster left empty takes the
/// point farthest from its centroid. Returns the `k x d` centroids, the rounds run and the mean
/// squared distance to the nearest centroid.
pub fn kmeans(points: &[f32], d: usize, k: usize, iterations: usize, seed: u64) -> (Vec<f32>, usize, f64) {
    let n = points.len() / d;
    assert!(n >= k && k > 0, "k-means of {n} points into {k} clusters");
    let row = |i: usize| &points[i * d..(i + 1) * d];
    let dist2 = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>();
    let mut rng = Rng::new(seed, &[0x6b6d_6561_6e73]);
    // k-means++: each next seed drawn in proportion to the squared distance to the nearest one
    let mut c = Vec::with_capacity(k * d);
    c.extend_from_slice(row((rng.next_u64() % n as u64) as usize));
    let mut near: Vec<f64> = (0..n).map(|i| dist2(row(i), &c[..d])).collect();
    for j in 1..k {
        let total: f64 = near.iter().sum();
        let mut r = rng.f64() * total;
        let mut pick = n - 1;
        for (i, &v) in near.iter().enumerate() {
            if r < v {
                pick = i;
                break;
            }
            r -= v;
        }
        c.extend_from_slice(row(pick));
        for (i, v) in near.iter_mut().enumerate() {
            *v = v.min(dist2(row(i), &c[j * d..(j + 1) * d]));
        }
    }
    let mut assign = vec![usize::MAX; n];
    let mut dots = vec![0f32; n * k];
    let mut rounds = 0;
    let mut inertia = 0.0;
    for _ in 0..iterations {
        rounds += 1;
        // nearest centroid: argmax x.c - |c|^2 / 2, the products in one matrix product
        matmul(rm_mut(&mut dots, n, k), Accum::Replace, rm(points, n, d), rm(&c, k, d).transpose(), 1.0, par());
        let half: Vec<f32> = c.chunks_exact(d).map(|v| 0.5 * v.iter().map(|x| x * x).sum::<f32>()).collect();
        let mut changed = 0;
        for (i, drow) in dots.chunks_exact(k).enumerate() {
            let best = (0..k).max_by(|&a, &b| (drow[a] - half[a]).total_cmp(&(drow[b] - half[b])).then(b.cmp(&a)));
            let best = best.expect("k > 0");
            if assign[i] != best {
                assign[i] = best;
                changed += 1;
            }
        }
        // new centroids: the means of their points
        let mut sum = vec![0f64; k * d];
        let mut count = vec![0usize; k];
        for (i, &a) in assign.iter().enumerate() {
            count[a] += 1;
            for (s, &x) in sum[a * d..(a + 1) * d].iter_mut().zip(row(i)) {
                *s += x as f64;
            }
        }
        for j in 0..k {
            if count[j] > 0 {
                for (cv, s) in c[j * d..(j + 1) * d].iter_mut().zip(&sum[j * d..(j + 1) * d]) {
                    *cv = (s / count[j] as f64) as f32;
                }
            }
        }
        let dist: Vec<f64> = (0..n).map(|i| dist2(row(i), &c[assign[i] * d..(assign[i] + 1) * d])).collect();
        inertia = dist.iter().sum::<f64>() / n as f64;
        // an empty cluster takes the worst-served point
        let mut taken = vec![false; n];
        for j in (0..k).filter(|&j| count[j] == 0) {
            let far = (0..n).filter(|&i| !taken[i]).max_by(|&a, &b| dist[a].total_cmp(&dist[b]));
            let far = far.expect("n >= k");
            taken[far] = true;
            c[j * d..(j + 1) * d].copy_from_slice(row(far));
            changed += 1;
        }
        if changed == 0 {
            break;
        }
    }
    (c, rounds, inertia)
}

/// The assignment sharpness of the NetVLAD code: `-ln(0.01)` over the mean gap between each
/// feature's two largest products with the normalized centroids (`k x d`).
pub fn alpha(features: &[f32], d: usize, unit_centroids: &[f32], k: usize) -> f64 {
    let n = features.len() / d;
    let mut dots = vec![0f32; n * k];
    matmul(
        rm_mut(&mut dots, n, k),
        Accum::Replace,
        rm(features, n, d),
        rm(unit_centroids, k, d).transpose(),
        1.0,
        par(),
    );
    let gap: f64 = dots
        .chunks_exact(k)
        .map(|r| {
            let (mut a, mut b) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
            for &v in r {
                if v > a {
                    b = a;
                    a = v;
                } else if v > b {
                    b = v;
                }
            }
            (a - b) as f64
        })
        .sum::<f64>()
        / n as f64;
    -(0.01f64.ln()) / gap.max(1e-6)
}

/// Sets `net`'s NetVLAD clusters from k-means over features of the `n` images (`h x w`, back to
/// back): `cluster_weights` = alpha x the unit centroids, `cluster_biases` = 0,
/// `cluster_weights2` = the centroids. The rest of the network is left as it is.
pub fn kmeans_init(net: &mut Network, images: &[f32], n: usize, h: usize, w: usize, seed: u64) -> Result<VladInit> {
    const PER_IMAGE: usize = 200;
    const ITERATIONS: usize = 30;
    let features = sample_features(net, images, n, h, w, PER_IMAGE, seed);
    let m = features.len() / VLAD_FEATURES;
    if m < 4 * CLUSTERS {
        return Err(Error::InvalidInput {
            input: "NetVLAD k-means".into(),
            problem: format!("needs at least {} features, got {m} from {n} images", 4 * CLUSTERS),
        });
    }
    let (c, iterations, inertia) = kmeans(&features, VLAD_FEATURES, CLUSTERS, ITERATIONS, seed);
    let unit: Vec<f32> = c
        .chunks_exact(VLAD_FEATURES)
        .flat_map(|v| {
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            v.iter().map(move |x| x / norm)
        })
        .collect();
    let alpha = alpha(&features, VLAD_FEATURES, &unit, CLUSTERS);
    let v = &mut net.net_vlad;
    // both weights are features x clusters, row-major
    for f in 0..VLAD_FEATURES {
        for k in 0..CLUSTERS {
            v.cluster_w[f * CLUSTERS + k] = (alpha * unit[k * VLAD_FEATURES + f] as f64) as f32;
            v.cluster_w2[f * CLUSTERS + k] = c[k * VLAD_FEATURES + f];
        }
    }
    v.cluster_b.iter_mut().for_each(|b| *b = 0.0);
    Ok(VladInit { images: n, features: m, iterations, inertia, alpha })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `k` well-separated blobs in `d` dimensions, `per` points each (row-major), and their centres.
    fn blobs(k: usize, d: usize, per: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
        let mut rng = Rng::new(seed, &[1]);
        let centres: Vec<f32> = (0..k * d).map(|_| rng.range(-10.0, 10.0) as f32).collect();
        let mut pts = Vec::new();
        for i in 0..k * per {
            let c = &centres[(i % k) * d..(i % k + 1) * d];
            pts.extend(c.iter().map(|&x| x + 0.1 * rng.normal() as f32));
        }
        (pts, centres)
    }

    #[test]
    fn kmeans_finds_separated_clusters() {
        let (k, d) = (8, 16);
        let (pts, centres) = blobs(k, d, 50, 3);
        let (c, rounds, inertia) = kmeans(&pts, d, k, 50, 1);
        assert!(rounds < 50, "converged: {rounds} rounds");
        // every true centre has a found centroid within the noise
        for t in centres.chunks_exact(d) {
            let best = c
                .chunks_exact(d)
                .map(|f| f.iter().zip(t).map(|(a, b)| (a - b).powi(2)).sum::<f32>())
                .fold(f32::INFINITY, f32::min);
            assert!(best < 0.01 * d as f32, "a centre {t:?} not found (nearest {best})");
        }
        assert!((inertia - 0.01 * d as f64).abs() < 0.005 * d as f64, "inertia {inertia}");
        assert_eq!(kmeans(&pts, d, k, 50, 1).0, c, "deterministic");
    }

    #[test]
    fn an_empty_cluster_is_refilled() {
        // 20 copies of one point and 2 others: 3 clusters must take the 3 distinct points
        let d = 4;
        let mut pts: Vec<f32> = (0..20).flat_map(|_| [1.0, 0.0, 0.0, 0.0]).collect();
        pts.extend([0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 9.0, 0.0]);
        let (c, _, inertia) = kmeans(&pts, d, 3, 20, 7);
        let mut found: Vec<[f32; 4]> = c.chunks_exact(d).map(|v| [v[0], v[1], v[2], v[3]]).collect();
        found.sort_by(|a, b| a.partial_cmp(b).unwrap());
        assert_eq!(found, vec![[0.0, 0.0, 9.0, 0.0], [0.0, 5.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]);
        assert_eq!(inertia, 0.0);
    }

    #[test]
    fn alpha_makes_the_nearest_centroid_100_times_the_second() {
        // features at a fixed gap between their two nearest unit centroids: alpha = ln(100) / gap
        let d = 2;
        let unit = [1.0f32, 0.0, 0.0, 1.0];
        let (a, b) = (0.8f32, 0.6f32);
        let feats = [a, b, b, a];
        let al = alpha(&feats, d, &unit, 2);
        assert!((al - 100f64.ln() / 0.2).abs() < 1e-3, "{al}");
        assert!(((al * 0.2).exp() - 100.0).abs() < 1e-2);
    }

    #[test]
    fn the_init_sharpens_random_weights_assignments() {
        use crate::model::{Variant, Weights, WeightsSpec};
        let weights = Weights::load(&WeightsSpec::parse("random:7").unwrap(), Variant::Kitti64).unwrap();
        let (h, w, n) = (64, 900, 3);
        // images with structure: column-varying ranges
        let mut rng = Rng::new(5, &[2]);
        let images: Vec<f32> = (0..n * h * w)
            .map(|i| {
                let c = i % w;
                ((c as f64 / 37.0).sin() * 0.4 + 0.5 + 0.05 * rng.normal()) as f32
            })
            .collect();
        let mut net = Network::new(&weights);
        let mean_max_assignment = |net: &Network| {
            let f = sample_features(net, &images, n, h, w, 300, 1);
            let mut a = vec![0f32; (f.len() / VLAD_FEATURES) * CLUSTERS];
            let m = f.len() / VLAD_FEATURES;
            matmul(
                rm_mut(&mut a, m, CLUSTERS),
                Accum::Replace,
                rm(&f, m, VLAD_FEATURES),
                rm(&net.net_vlad.cluster_w, VLAD_FEATURES, CLUSTERS),
                1.0,
                par(),
            );
            a.chunks_exact_mut(CLUSTERS)
                .map(|r| {
                    for (v, b) in r.iter_mut().zip(&net.net_vlad.cluster_b) {
                        *v += b;
                    }
                    let mx = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let s: f32 = r.iter().map(|v| (v - mx).exp()).sum();
                    1.0 / s
                })
                .sum::<f32>()
                / m as f32
        };
        let before = mean_max_assignment(&net);
        let info = kmeans_init(&mut net, &images, n, h, w, 1).unwrap();
        let after = mean_max_assignment(&net);
        assert_eq!(info.features, n * 200);
        assert!(info.alpha.is_finite() && info.alpha > 0.0);
        assert!(after > 0.3 && after > 3.0 * before, "largest soft assignment {before} -> {after}");
        // the descriptor is still a unit vector
        let mut d = vec![0f32; DESC_DIM];
        net.forward(&images[..h * w], 1, h, w, &mut d, &mut Workspace::default(), None);
        let norm: f32 = d.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-4, "{norm}");
    }
}
