//! The reference `triplet_loss(q, pos, neg, margin, lazy=False)`: the sum over negatives of
//! `max(0, margin + max_p |q - p|^2 - |q - n|^2)`, with its gradient.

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

#[cfg(test)]
mod tests {
    use super::*;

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
        for &i in &[0usize, 5, DESC_DIM + 3, 2 * DESC_DIM + 9, 4 * DESC_DIM + 100, 5 * DESC_DIM + 255] {
            let h = 1e-3f32;
            let mut dp = d.clone();
            dp[i] += h;
            let mut dm = d.clone();
            dm[i] -= h;
            let fd = (triplet_loss(&dp, kp, kn, 0.5).0 - triplet_loss(&dm, kp, kn, 0.5).0) / (2.0 * h);
            assert!((fd - g[i]).abs() < 2e-2 * (1.0 + g[i].abs()), "entry {i}: fd {fd} analytic {}", g[i]);
        }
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
}
