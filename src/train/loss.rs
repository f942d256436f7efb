//! The reference `triplet_loss(q, pos, neg, margin, lazy=False)`: the sum over negatives of
//! `max(0, margin + max_p |q - p|^2 - |q - n|^2)`, with its gradient; and the batch-hard triplet
//! (Hermans et al. 2017) over a batch in which every image is an anchor.

use crate::model::DESC_DIM;

/// Loss and the gradient of each descriptor of a tuple laid out `[q, p_1..p_kp, n_1..n_kn]`
/// (`(1 + kp + kn) x 256`, row-major).
pub fn triplet_loss(desc: &[f32], kp: usize, kn: usize, margin: f32) -> (f32, Vec<f32>) {
    assert!(kp >= 1 && desc.len() == (1 + kp + kn) * DESC_DIM, "tuple layout");
    let row = |i: usize| &desc[i * DESC_DIM..(i + 1) * DESC_DIM];
    let d2 = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>();
    let q = row(0);
    // the hardest positive (the first of equal maxima, as torch.max)
    let (mut best, mut pos) = (1, f32::NEG_INFINITY);
    for p in 1..=kp {
        let d = d2(q, row(p));
        if d > pos {
            pos = d;
            best = p;
        }
    }
    let mut loss = 0f32;
    let mut grad = vec![0f32; desc.len()];
    let mut active = 0usize;
    for ni in 1 + kp..1 + kp + kn {
        let l = margin + pos - d2(q, row(ni));
        if l > 0.0 {
            loss += l;
            active += 1;
            // d/dq (-|q - n|^2) = -2 (q - n); d/dn = 2 (q - n)
            for k in 0..DESC_DIM {
                let diff = q[k] - desc[ni * DESC_DIM + k];
                grad[k] -= 2.0 * diff;
                grad[ni * DESC_DIM + k] += 2.0 * diff;
            }
        }
    }
    if active > 0 {
        // each active term has + |q - p*|^2
        let a = active as f32;
        for k in 0..DESC_DIM {
            let diff = q[k] - desc[best * DESC_DIM + k];
            grad[k] += 2.0 * a * diff;
            grad[best * DESC_DIM + k] -= 2.0 * a * diff;
        }
    }
    (loss, grad)
}

/// How two images of a batch relate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Relation {
    Positive,
    Negative,
    /// Neither (too near to be a negative, too far to be a positive): not used.
    Ignore,
}

/// What a batch-hard loss reports besides the gradient.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchHard {
    /// Mean over the anchors that have a positive and a negative in the batch.
    pub loss: f32,
    /// Anchors with a positive and a negative.
    pub anchors: usize,
    /// Of those, anchors whose loss is above zero.
    pub active: usize,
}

/// Batch-hard triplet loss over `n` descriptors (`n x 256`, row-major): for each anchor `i` with a
/// positive and a negative, `max(0, margin + max_p |x_i - x_p|^2 - min_n |x_i - x_n|^2)`, the
/// mean over those anchors, and its gradient.
pub fn batch_hard_loss(
    desc: &[f32],
    n: usize,
    relation: impl Fn(usize, usize) -> Relation,
    margin: f32,
) -> (BatchHard, Vec<f32>) {
    assert_eq!(desc.len(), n * DESC_DIM, "batch layout");
    let row = |i: usize| &desc[i * DESC_DIM..(i + 1) * DESC_DIM];
    let d2 = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>();
    let mut terms = Vec::new();
    for i in 0..n {
        let (mut hp, mut hn) = (None::<(usize, f32)>, None::<(usize, f32)>);
        for j in (0..n).filter(|&j| j != i) {
            match relation(i, j) {
                Relation::Positive => {
                    let d = d2(row(i), row(j));
                    if hp.is_none_or(|(_, b)| d > b) {
                        hp = Some((j, d));
                    }
                }
                Relation::Negative => {
                    let d = d2(row(i), row(j));
                    if hn.is_none_or(|(_, b)| d < b) {
                        hn = Some((j, d));
                    }
                }
                Relation::Ignore => {}
            }
        }
        if let (Some(p), Some(q)) = (hp, hn) {
            terms.push((i, p, q));
        }
    }
    let mut grad = vec![0f32; desc.len()];
    let mut loss = 0f32;
    let mut active = 0;
    let scale = 1.0 / terms.len().max(1) as f32;
    for &(i, (p, dp), (q, dn)) in &terms {
        let l = margin + dp - dn;
        if l <= 0.0 {
            continue;
        }
        loss += l;
        active += 1;
        for k in 0..DESC_DIM {
            let (xi, xp, xn) = (desc[i * DESC_DIM + k], desc[p * DESC_DIM + k], desc[q * DESC_DIM + k]);
            // d/dx_i (|x_i - x_p|^2 - |x_i - x_n|^2) = 2 (x_n - x_p)
            grad[i * DESC_DIM + k] += scale * 2.0 * (xn - xp);
            grad[p * DESC_DIM + k] -= scale * 2.0 * (xi - xp);
            grad[q * DESC_DIM + k] += scale * 2.0 * (xi - xn);
        }
    }
    (BatchHard { loss: loss * scale, anchors: terms.len(), active }, grad)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Asserts that `g` is the gradient of `loss` at `d` on `entries`, by central differences.
    fn assert_matches_finite_differences(d: &[f32], g: &[f32], entries: &[usize], loss: impl Fn(&[f32]) -> f32) {
        for &i in entries {
            let h = 1e-3f32;
            let mut dp = d.to_vec();
            dp[i] += h;
            let mut dm = d.to_vec();
            dm[i] -= h;
            let fd = (loss(&dp) - loss(&dm)) / (2.0 * h);
            assert!((fd - g[i]).abs() < 2e-2 * (1.0 + g[i].abs()), "entry {i}: fd {fd} analytic {}", g[i]);
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let kp = 2;
        let kn = 3;
        let mut d: Vec<f32> =
            (0..(1 + kp + kn) * DESC_DIM).map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5).collect();
        for r in d.chunks_exact_mut(DESC_DIM) {
            let n = r.iter().map(|v| v * v).sum::<f32>().sqrt();
            r.iter_mut().for_each(|v| *v /= n * 1.2);
        }
        let (l0, g) = triplet_loss(&d, kp, kn, 0.5);
        assert!(l0 > 0.0);
        let entries = [0usize, 5, DESC_DIM + 3, 2 * DESC_DIM + 9, 4 * DESC_DIM + 100, 5 * DESC_DIM + 255];
        assert_matches_finite_differences(&d, &g, &entries, |d| triplet_loss(d, kp, kn, 0.5).0);
    }

    #[test]
    fn no_loss_no_gradient_beyond_the_margin() {
        let mut d = vec![0f32; 3 * DESC_DIM];
        d[0] = 1.0;
        d[DESC_DIM] = 1.0; // positive equals query
        d[2 * DESC_DIM + 1] = 1.0; // negative at distance^2 2 > margin
        let (l, g) = triplet_loss(&d, 1, 1, 0.5);
        assert_eq!(l, 0.0);
        assert!(g.iter().all(|v| *v == 0.0));
    }

    #[test]
    fn batch_hard_gradient_matches_finite_differences() {
        let n = 6;
        let mut d: Vec<f32> = (0..n * DESC_DIM).map(|i| ((i * 6151) % 997) as f32 / 997.0 - 0.5).collect();
        for r in d.chunks_exact_mut(DESC_DIM) {
            let s = r.iter().map(|v| v * v).sum::<f32>().sqrt();
            r.iter_mut().for_each(|v| *v /= s * 1.1);
        }
        // places: images 0, 1, 2 at one place, 3, 4 at another, 5 between (ignored by 0..=2)
        let place = [0, 0, 0, 1, 1, 2];
        let rel = |i: usize, j: usize| match (place[i], place[j]) {
            (a, b) if a == b => Relation::Positive,
            (2, 0) | (0, 2) => Relation::Ignore,
            _ => Relation::Negative,
        };
        let (s, g) = batch_hard_loss(&d, n, rel, 2.0);
        assert_eq!(s.anchors, 5, "image 5 has no positive");
        assert!(s.active > 0 && s.loss > 0.0);
        let entries = [0usize, 7, DESC_DIM + 1, 3 * DESC_DIM + 50, 4 * DESC_DIM + 255, 5 * DESC_DIM + 3];
        assert_matches_finite_differences(&d, &g, &entries, |d| batch_hard_loss(d, n, rel, 2.0).0.loss);
        // far apart negatives and equal positives: no loss, no gradient
        let mut e = vec![0f32; 3 * DESC_DIM];
        e[0] = 1.0;
        e[DESC_DIM] = 1.0;
        e[2 * DESC_DIM + 1] = 1.0;
        let rel2 = |i: usize, j: usize| if i < 2 && j < 2 { Relation::Positive } else { Relation::Negative };
        let (s, g) = batch_hard_loss(&e, 3, rel2, 0.5);
        assert_eq!((s.loss, s.active), (0.0, 0));
        assert!(g.iter().all(|v| *v == 0.0));
    }
}
