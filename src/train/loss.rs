//! The reference `triplet_loss(q, pos, neg, margin, lazy=False)`: the sum over negatives of
//! `max(0, margin + max_p |q - p|^2 - |q - n|^2)`, with its gradient; and the batch-hard triplet
//! (Hermans et al. 2017) and the multi-similarity loss (Wang et al. 2019) over a batch in which
//! every image is an anchor.

use crate::model::DESC_DIM;

/// `|a - b|^2`.
fn d2(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Loss and the gradient of each descriptor of a tuple laid out `[q, p_1..p_kp, n_1..n_kn]`
/// (`(1 + kp + kn) x 256`, row-major).
pub fn triplet_loss(desc: &[f32], kp: usize, kn: usize, margin: f32) -> (f32, Vec<f32>) {
    assert!(kp >= 1 && desc.len() == (1 + kp + kn) * DESC_DIM, "tuple layout");
    let row = |i: usize| &desc[i * DESC_DIM..(i + 1) * DESC_DIM];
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

/// What a batch loss reports besides the gradient.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchLoss {
    /// Mean over the anchors that have a positive and a negative in the batch.
    pub loss: f32,
    /// Anchors with a positive and a negative.
    pub anchors: usize,
    /// Of those, anchors whose loss is above zero (batch-hard) or that kept a pair after mining
    /// (multi-similarity).
    pub active: usize,
    /// Of the active anchors, those whose hardest negative came from a cross-batch memory
    /// ([`batch_hard_loss_with_memory`]; 0 otherwise).
    pub memory_negatives: usize,
}

/// Batch-hard triplet loss over `n` descriptors (`n x 256`, row-major): for each anchor `i` with a
/// positive and a negative, `max(0, margin + max_p |x_i - x_p|^2 - min_n |x_i - x_n|^2)`, the
/// mean over those anchors, and its gradient.
pub fn batch_hard_loss(
    desc: &[f32],
    n: usize,
    relation: impl Fn(usize, usize) -> Relation,
    margin: f32,
) -> (BatchLoss, Vec<f32>) {
    let b = BatchHard { margin, distance: Distance::Squared, mining: MemoryMining::Hardest };
    batch_hard_loss_with_memory(desc, n, relation, &[], |_, _| Relation::Ignore, b)
}

/// The distance between descriptors that batch-hard's margin is measured in (`overlapd train
/// --distance`, whose values are these names in kebab case, as are `train.json`'s).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Distance {
    /// `|x_i - x_j|^2`, FaceNet's (Schroff et al. 2015): its gradient, `2 (x_i - x_j)`, shrinks
    /// with the distances, so a network that maps every scan near one point (as `random:7` does)
    /// gets a gradient as small as its descriptors' spread, and the loss sits at the margin.
    #[value(help = "|x - y|^2, FaceNet's (the default)")]
    Squared,
    /// `|x_i - x_j|`, as Hermans et al. ("In Defense of the Triplet Loss", 2017) train: its
    /// gradient, `(x_i - x_j) / |x_i - x_j|`, is a unit vector however close the descriptors are.
    /// The hardest pairs are the same (the order of distances is); the loss and its gradient are
    /// not.
    #[value(help = "|x - y|, Hermans et al.'s")]
    Euclidean,
}

/// Batch-hard's constants ([`batch_hard_loss_with_memory`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BatchHard {
    /// In the units of `distance`: squared distances or distances.
    pub margin: f32,
    /// What the margin compares.
    pub distance: Distance,
    /// Which memory rows may be an anchor's hardest negative.
    pub mining: MemoryMining,
}

/// Which memory rows may be an anchor's hardest negative ([`batch_hard_loss_with_memory`];
/// `overlapd train --memory-mining`, whose values are these names in kebab case, as are
/// `train.json`'s).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MemoryMining {
    /// Any negative row: the nearest of about a thousand is nearly always nearer than the
    /// anchor's positive, and the loss sits at the margin (measured: the recipe collapsed within
    /// 10 steps of the memory's first use).
    #[value(help = "any negative row")]
    Hardest,
    /// Only rows farther than the anchor's hardest positive (the semi-hard negatives of Schroff
    /// et al., "FaceNet", CVPR 2015, the remedy for that collapse): the memory makes more anchors
    /// active, never an anchor's loss larger than the margin.
    #[value(help = "rows farther than the anchor's hardest positive (the default)")]
    SemiHard,
}

/// [`batch_hard_loss`] whose negatives are also drawn from `memory` (`m x 256` descriptors of
/// earlier batches, constants: no gradient flows into them; see [`super::memory`]):
/// `memory_relation(i, k)` relates image `i` of the batch to memory row `k`, and only its
/// negatives are used (a memory row's positives are stale views of a place the batch holds
/// fresh), as `mining` allows. An anchor still needs a positive and a negative in the batch
/// itself, so a memory changes which negative is the hardest, never which anchors count.
/// `memory_negatives` counts the active anchors whose hardest negative came from the memory.
pub fn batch_hard_loss_with_memory(
    desc: &[f32],
    n: usize,
    relation: impl Fn(usize, usize) -> Relation,
    memory: &[f32],
    memory_relation: impl Fn(usize, usize) -> Relation,
    b: BatchHard,
) -> (BatchLoss, Vec<f32>) {
    let BatchHard { margin, distance, mining } = b;
    assert_eq!(desc.len(), n * DESC_DIM, "batch layout");
    assert_eq!(memory.len() % DESC_DIM, 0, "memory layout");
    let row = |i: usize| &desc[i * DESC_DIM..(i + 1) * DESC_DIM];
    // the hardest negative: a batch image (gets a gradient) or a memory row (a constant)
    #[derive(Clone, Copy)]
    enum Neg {
        Batch(usize),
        Memory(usize),
    }
    let mut terms = Vec::new();
    for i in 0..n {
        let (mut hp, mut hn) = (None::<(usize, f32)>, None::<(Neg, f32)>);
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
                        hn = Some((Neg::Batch(j), d));
                    }
                }
                Relation::Ignore => {}
            }
        }
        let (Some(p), Some(mut q)) = (hp, hn) else { continue };
        for (k, m) in memory.chunks_exact(DESC_DIM).enumerate() {
            if memory_relation(i, k) == Relation::Negative {
                let d = d2(row(i), m);
                if d < q.1 && (mining == MemoryMining::Hardest || d > p.1) {
                    q = (Neg::Memory(k), d);
                }
            }
        }
        terms.push((i, p, q));
    }
    let mut grad = vec![0f32; desc.len()];
    let (mut loss, mut active, mut from_memory) = (0f32, 0, 0);
    let scale = 1.0 / terms.len().max(1) as f32;
    for &(i, (p, dp2), (q, dn2)) in &terms {
        // the pairs were mined on squared distances, whose order is the distances'
        let (dp, dn) = match distance {
            Distance::Squared => (dp2, dn2),
            // (at a distance of 0 the gradient below is 0: the difference is)
            Distance::Euclidean => (dp2.max(1e-12).sqrt(), dn2.max(1e-12).sqrt()),
        };
        let l = margin + dp - dn;
        if l <= 0.0 {
            continue;
        }
        loss += l;
        active += 1;
        let xn = match q {
            Neg::Batch(j) => row(j),
            Neg::Memory(k) => {
                from_memory += 1;
                &memory[k * DESC_DIM..(k + 1) * DESC_DIM]
            }
        };
        match distance {
            Distance::Squared => {
                for k in 0..DESC_DIM {
                    let (xi, xp) = (desc[i * DESC_DIM + k], desc[p * DESC_DIM + k]);
                    // d/dx_i (|x_i - x_p|^2 - |x_i - x_n|^2) = 2 (x_n - x_p)
                    grad[i * DESC_DIM + k] += scale * 2.0 * (xn[k] - xp);
                    grad[p * DESC_DIM + k] -= scale * 2.0 * (xi - xp);
                    if let Neg::Batch(j) = q {
                        grad[j * DESC_DIM + k] += scale * 2.0 * (xi - xn[k]);
                    }
                }
            }
            Distance::Euclidean => {
                let (wp, wn) = (scale / dp, scale / dn);
                for k in 0..DESC_DIM {
                    let (xi, xp) = (desc[i * DESC_DIM + k], desc[p * DESC_DIM + k]);
                    // d/dx_i (|x_i - x_p| - |x_i - x_n|) = (x_i - x_p) / d_p - (x_i - x_n) / d_n
                    grad[i * DESC_DIM + k] += wp * (xi - xp) - wn * (xi - xn[k]);
                    grad[p * DESC_DIM + k] -= wp * (xi - xp);
                    if let Neg::Batch(j) = q {
                        grad[j * DESC_DIM + k] += wn * (xi - xn[k]);
                    }
                }
            }
        }
    }
    (BatchLoss { loss: loss * scale, anchors: terms.len(), active, memory_negatives: from_memory }, grad)
}

/// The multi-similarity loss's constants (Wang et al., "Multi-Similarity Loss with General Pair
/// Weighting for Deep Metric Learning", CVPR 2019).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MultiSimilarity {
    /// Weight of the positive pairs' log-sum-exp.
    pub alpha: f32,
    /// Weight of the negative pairs' log-sum-exp.
    pub beta: f32,
    /// The similarity the two terms pull towards and push from (lambda).
    pub base: f32,
    /// Pair mining: a negative is kept when its similarity is above the anchor's least similar
    /// positive less this, a positive when its similarity is below the most similar negative
    /// plus this.
    pub epsilon: f32,
}

impl Default for MultiSimilarity {
    /// The constants GSV-Cities (Ali-bey et al. 2022) found best for place recognition:
    /// alpha 1, beta 50, base 0, epsilon 0.1.
    fn default() -> Self {
        MultiSimilarity { alpha: 1.0, beta: 50.0, base: 0.0, epsilon: 0.1 }
    }
}

/// Multi-similarity loss over `n` L2-normalized descriptors (`n x 256`, row-major), on cosine
/// similarities `S_ij = x_i . x_j`: for each anchor `i` with a positive and a negative, its pairs
/// are mined (see [`MultiSimilarity::epsilon`]) and its loss is
/// `1/alpha log(1 + sum_p exp(-alpha (S_ip - base))) + 1/beta log(1 + sum_n exp(beta (S_in - base)))`
/// over the kept positives `p` and negatives `n`; the mean over those anchors, and its gradient.
/// Unlike the batch-hard triplet, every kept pair of the batch weighs in (by its softmax weight
/// within its term), not only the hardest positive and negative.
pub fn multi_similarity_loss(
    desc: &[f32],
    n: usize,
    relation: impl Fn(usize, usize) -> Relation,
    ms: MultiSimilarity,
) -> (BatchLoss, Vec<f32>) {
    multi_similarity_loss_with_memory(desc, n, relation, &[], |_, _| Relation::Ignore, ms)
}

/// [`multi_similarity_loss`] whose negatives also include `memory`'s rows (`m x 256`
/// descriptors of earlier batches, constants; see [`super::memory`]) that `memory_relation(i, k)`
/// calls negatives of image `i`: mined as the batch's are (against the anchor's least similar
/// positive; a positive is kept against the most similar negative of batch and memory), weighed
/// in the same log-sum-exp, with a gradient on the anchor only. As with
/// [`batch_hard_loss_with_memory`], an anchor needs a positive and a negative in its batch, and
/// the memory's positives are not used. `memory_negatives` counts the active anchors that kept
/// a memory row. Unlike the hardest negative of a triplet, every kept negative weighs by its
/// softmax share, so a thousand more candidates make the term larger, not the pull to one point
/// (Wang et al. pair a cross-batch memory with this loss and the contrastive one).
pub fn multi_similarity_loss_with_memory(
    desc: &[f32],
    n: usize,
    relation: impl Fn(usize, usize) -> Relation,
    memory: &[f32],
    memory_relation: impl Fn(usize, usize) -> Relation,
    ms: MultiSimilarity,
) -> (BatchLoss, Vec<f32>) {
    assert_eq!(desc.len(), n * DESC_DIM, "batch layout");
    assert_eq!(memory.len() % DESC_DIM, 0, "memory layout");
    let row = |i: usize| &desc[i * DESC_DIM..(i + 1) * DESC_DIM];
    let mem = |k: usize| &memory[k * DESC_DIM..(k + 1) * DESC_DIM];
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum::<f64>();
    let (alpha, beta, base, eps) = (ms.alpha as f64, ms.beta as f64, ms.base as f64, ms.epsilon as f64);
    // dL/dS for every (anchor, other) pair that weighs in, before the mean over anchors; the
    // other is a batch image, or a memory row (a constant)
    #[derive(Clone, Copy)]
    enum Other {
        Batch(usize),
        Memory(usize),
    }
    let mut pairs: Vec<(usize, Other, f64)> = Vec::new();
    let (mut loss, mut anchors, mut active, mut from_memory) = (0f64, 0usize, 0usize, 0usize);
    for i in 0..n {
        let (mut pos, mut neg) = (Vec::new(), Vec::new());
        for j in (0..n).filter(|&j| j != i) {
            match relation(i, j) {
                Relation::Positive => pos.push((j, dot(row(i), row(j)))),
                Relation::Negative => neg.push((Other::Batch(j), dot(row(i), row(j)))),
                Relation::Ignore => {}
            }
        }
        if pos.is_empty() || neg.is_empty() {
            continue;
        }
        for k in 0..memory.len() / DESC_DIM {
            if memory_relation(i, k) == Relation::Negative {
                neg.push((Other::Memory(k), dot(row(i), mem(k))));
            }
        }
        anchors += 1;
        let least_pos = pos.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let most_neg = neg.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        pos.retain(|p| p.1 - eps < most_neg);
        neg.retain(|p| p.1 + eps > least_pos);
        if pos.is_empty() && neg.is_empty() {
            continue;
        }
        active += 1;
        if neg.iter().any(|q| matches!(q.0, Other::Memory(_))) {
            from_memory += 1;
        }
        // log(1 + sum exp(z)), stably, with the softmax weights (including the 1) of each term
        let term = |zs: &[f64]| -> (f64, Vec<f64>) {
            let m = zs.iter().copied().fold(0f64, f64::max);
            let e: Vec<f64> = zs.iter().map(|z| (z - m).exp()).collect();
            let total = (-m).exp() + e.iter().sum::<f64>();
            (m + total.ln(), e.iter().map(|v| v / total).collect())
        };
        let zp: Vec<f64> = pos.iter().map(|p| -alpha * (p.1 - base)).collect();
        let (lp, wp) = term(&zp);
        let zn: Vec<f64> = neg.iter().map(|p| beta * (p.1 - base)).collect();
        let (ln, wn) = term(&zn);
        loss += lp / alpha + ln / beta;
        // d/dS_ip (1/alpha lse) = -w_p; d/dS_in (1/beta lse) = w_n
        pairs.extend(pos.iter().zip(&wp).map(|(p, w)| (i, Other::Batch(p.0), -w)));
        pairs.extend(neg.iter().zip(&wn).map(|(q, w)| (i, q.0, *w)));
    }
    let scale = 1.0 / anchors.max(1) as f64;
    let mut grad = vec![0f32; desc.len()];
    for &(i, other, g) in &pairs {
        let g = (g * scale) as f32;
        // dS_ij/dx_i = x_j, dS_ij/dx_j = x_i (a memory row is a constant)
        match other {
            Other::Batch(j) => {
                for k in 0..DESC_DIM {
                    let (xi, xj) = (desc[i * DESC_DIM + k], desc[j * DESC_DIM + k]);
                    grad[i * DESC_DIM + k] += g * xj;
                    grad[j * DESC_DIM + k] += g * xi;
                }
            }
            Other::Memory(m) => {
                for k in 0..DESC_DIM {
                    grad[i * DESC_DIM + k] += g * memory[m * DESC_DIM + k];
                }
            }
        }
    }
    (BatchLoss { loss: (loss * scale) as f32, anchors, active, memory_negatives: from_memory }, grad)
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
        let rel = six_image_relation;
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

    /// Batch-hard with margin 2 and squared distances, mining memory rows as given.
    fn bh(mining: MemoryMining) -> BatchHard {
        BatchHard { margin: 2.0, distance: Distance::Squared, mining }
    }

    fn euclidean(margin: f32) -> BatchHard {
        BatchHard { margin, distance: Distance::Euclidean, mining: MemoryMining::Hardest }
    }

    #[test]
    fn euclidean_batch_hard_matches_its_formula_and_finite_differences() {
        let n = 6;
        let d = batch(n, 6151);
        let rel = six_image_relation;
        let none = |_: usize, _: usize| Relation::Ignore;
        // each anchor's hardest pair by hand, distances not squared
        let dist =
            |i: usize, j: usize| d2(&d[i * DESC_DIM..(i + 1) * DESC_DIM], &d[j * DESC_DIM..(j + 1) * DESC_DIM]).sqrt();
        let gaps: Vec<f32> = (0..n)
            .filter_map(|i| {
                let of = |r: Relation| (0..n).filter(move |&j| j != i && rel(i, j) == r);
                let dp = of(Relation::Positive).map(|j| dist(i, j)).reduce(f32::max)?;
                let dn = of(Relation::Negative).map(|j| dist(i, j)).reduce(f32::min)?;
                Some(dn - dp)
            })
            .collect();
        assert_eq!(gaps.len(), 5);
        // a margin between the second and third smallest gaps: two anchors in, three out
        let mut sorted = gaps.clone();
        sorted.sort_by(f32::total_cmp);
        let margin = (sorted[1] + sorted[2]) / 2.0;
        let want = gaps.iter().map(|g| (margin - g).max(0.0)).sum::<f32>() / 5.0;
        let (s, g) = batch_hard_loss_with_memory(&d, n, rel, &[], none, euclidean(margin));
        assert_eq!((s.anchors, s.active), (5, 2), "{gaps:?}, margin {margin}");
        assert!((s.loss - want).abs() < 1e-5, "{} against {want}", s.loss);
        let entries = [0usize, 7, DESC_DIM + 1, 3 * DESC_DIM + 50, 4 * DESC_DIM + 255, 5 * DESC_DIM + 3];
        assert_matches_finite_differences(&d, &g, &entries, |x| {
            batch_hard_loss_with_memory(x, n, rel, &[], none, euclidean(margin)).0.loss
        });
        // memory rows are constants here too: stale copies of images 3 and 4 as their negatives
        let mut memory = batch(4, 7919);
        memory[..2 * DESC_DIM].copy_from_slice(&d[3 * DESC_DIM..5 * DESC_DIM]);
        let mrel = |i: usize, k: usize| if PLACE[i] == 1 && k == i - 3 { Relation::Negative } else { Relation::Ignore };
        let (m, g) = batch_hard_loss_with_memory(&d, n, rel, &memory, mrel, euclidean(1.0));
        assert_eq!(m.memory_negatives, 2);
        assert_matches_finite_differences(&d, &g, &entries, |x| {
            batch_hard_loss_with_memory(x, n, rel, &memory, mrel, euclidean(1.0)).0.loss
        });
    }

    #[test]
    fn euclidean_gradient_does_not_vanish_as_descriptors_collapse() {
        // the batch drawn towards one point by a factor s: the squared loss's gradient shrinks
        // with s, the Euclidean one's does not (the collapse the recipe sits at from random:7)
        let n = 6;
        let d = batch(n, 6151);
        let centre: Vec<f32> =
            (0..DESC_DIM).map(|k| (0..n).map(|i| d[i * DESC_DIM + k]).sum::<f32>() / n as f32).collect();
        let rel = six_image_relation;
        let none = |_: usize, _: usize| Relation::Ignore;
        let norm = |g: &[f32]| g.iter().map(|v| v * v).sum::<f32>().sqrt();
        let squared = BatchHard { margin: 0.5, distance: Distance::Squared, mining: MemoryMining::Hardest };
        let mut norms = Vec::new();
        for s in [0.1f32, 0.01, 0.001] {
            let x: Vec<f32> =
                d.iter().enumerate().map(|(i, v)| centre[i % DESC_DIM] + s * (v - centre[i % DESC_DIM])).collect();
            let (ls, gs) = batch_hard_loss_with_memory(&x, n, rel, &[], none, squared);
            let (le, ge) = batch_hard_loss_with_memory(&x, n, rel, &[], none, euclidean(0.5));
            norms.push((s, ls.active, le.active, norm(&gs), norm(&ge)));
        }
        let (s0, _, _, sq0, eu0) = norms[0];
        assert!(eu0 > 0.1, "{norms:?}");
        for &(s, sa, ea, sq, eu) in &norms {
            assert_eq!((sa, ea), (5, 5), "every anchor is within the margin at scale {s}");
            let r = s / s0;
            assert!((sq / sq0 - r).abs() < 1e-3 * r, "squared: gradient norm {sq} at scale {s}, {sq0} at {s0}");
            assert!((eu / eu0 - 1.0).abs() < 1e-3, "euclidean: gradient norm {eu} at scale {s}, {eu0} at {s0}");
        }
    }

    #[test]
    fn memory_negatives_are_constants_that_can_be_the_hardest() {
        let n = 6;
        let d = batch(n, 6151);
        let rel = six_image_relation;
        // a memory of rows that relate to nothing changes nothing
        let memory = batch(4, 7919);
        let (plain, g0) = batch_hard_loss(&d, n, rel, 2.0);
        let (same, g1) =
            batch_hard_loss_with_memory(&d, n, rel, &memory, |_, _| Relation::Ignore, bh(MemoryMining::Hardest));
        assert_eq!((plain, &g0), (same, &g1));
        assert_eq!(same.memory_negatives, 0);
        // memory rows 0 and 1 are stale copies of images 3 and 4, negatives of theirs (as if
        // another city's): at distance 0, the hardest negative of each
        let mut memory = memory;
        memory[..2 * DESC_DIM].copy_from_slice(&d[3 * DESC_DIM..5 * DESC_DIM]);
        let mrel = |i: usize, k: usize| if PLACE[i] == 1 && k == i - 3 { Relation::Negative } else { Relation::Ignore };
        let (s, g) = batch_hard_loss_with_memory(&d, n, rel, &memory, mrel, bh(MemoryMining::Hardest));
        assert_eq!(s.anchors, plain.anchors, "a memory never adds anchors");
        assert_eq!(s.memory_negatives, 2, "anchors 3 and 4");
        assert!(s.loss > plain.loss);
        // anchor 3's term is margin + |x3 - x4|^2 - |x3 - m0|^2 with m0 a constant, which the
        // finite differences hold fixed as they move x3
        let entries = [0usize, 7, DESC_DIM + 1, 3 * DESC_DIM + 50, 4 * DESC_DIM + 255, 5 * DESC_DIM + 3];
        assert_matches_finite_differences(&d, &g, &entries, |x| {
            batch_hard_loss_with_memory(x, n, rel, &memory, mrel, bh(MemoryMining::Hardest)).0.loss
        });
        // semi-hard: a row nearer than the anchor's positive is passed over; one farther and
        // nearer than the batch's negatives is taken, and the loss stays below the margin
        let (semi, _) = batch_hard_loss_with_memory(&d, n, rel, &memory, mrel, bh(MemoryMining::SemiHard));
        assert_eq!((semi.loss, semi.memory_negatives), (plain.loss, 0), "copies at distance 0 are not semi-hard");
        // a batch in which anchor 3's positive (image 4) is nearer than its batch negatives, and
        // memory row 0 halfway between the two: a semi-hard negative, the hardest
        let mut d = d;
        let moved: Vec<f32> = (0..DESC_DIM).map(|k| d[3 * DESC_DIM + k] + 0.5 * d[4 * DESC_DIM + k]).collect();
        let norm = moved.iter().map(|v| v * v).sum::<f32>().sqrt();
        d[4 * DESC_DIM..5 * DESC_DIM].iter_mut().zip(&moved).for_each(|(x, m)| *x = m / norm);
        let r = |i: usize| &d[i * DESC_DIM..(i + 1) * DESC_DIM];
        let p3 = d2(r(3), r(4));
        let nearest_batch_negative = [0, 1, 2, 5].map(|j| d2(r(3), r(j))).into_iter().fold(f32::MAX, f32::min);
        assert!(p3 < nearest_batch_negative, "the case needs room between them: {p3} {nearest_batch_negative}");
        let target = (p3 + nearest_batch_negative) / 2.0;
        let dir: Vec<f32> = r(4).iter().zip(r(3)).map(|(a, b)| a - b).collect();
        let len = dir.iter().map(|v| v * v).sum::<f32>().sqrt();
        let mut far = memory.clone();
        for k in 0..DESC_DIM {
            far[k] = r(3)[k] + dir[k] / len * target.sqrt();
        }
        assert!((d2(r(3), &far[..DESC_DIM]) - target).abs() < 1e-4);
        let only3 = |i: usize, k: usize| if i == 3 && k == 0 { Relation::Negative } else { Relation::Ignore };
        let (plain, _) = batch_hard_loss(&d, n, rel, 2.0);
        let (semi, g) = batch_hard_loss_with_memory(&d, n, rel, &far, only3, bh(MemoryMining::SemiHard));
        assert_eq!(semi.memory_negatives, 1, "row 0 is anchor 3's hardest negative");
        assert!(semi.loss > plain.loss);
        assert_matches_finite_differences(&d, &g, &entries, |x| {
            batch_hard_loss_with_memory(x, n, rel, &far, only3, bh(MemoryMining::SemiHard)).0.loss
        });
    }

    #[test]
    fn multi_similarity_memory_rows_are_constant_negatives() {
        let n = 6;
        let d = batch(n, 6151);
        let rel = six_image_relation;
        let wide = MultiSimilarity { epsilon: 1.0, ..MultiSimilarity::default() };
        let memory = batch(3, 7919);
        let (plain, g0) = multi_similarity_loss(&d, n, rel, wide);
        let (same, g1) = multi_similarity_loss_with_memory(&d, n, rel, &memory, |_, _| Relation::Ignore, wide);
        assert_eq!((plain, &g0), (same, &g1), "unrelated rows change nothing");
        // every row a negative of images 3 and 4: more loss, the same anchors
        let mrel = |i: usize, _k: usize| if PLACE[i] == 1 { Relation::Negative } else { Relation::Ignore };
        let (s, g) = multi_similarity_loss_with_memory(&d, n, rel, &memory, mrel, wide);
        assert_eq!(s.anchors, plain.anchors);
        assert_eq!(s.memory_negatives, 2);
        assert!(s.loss > plain.loss);
        let entries = [0usize, 7, DESC_DIM + 1, 3 * DESC_DIM + 50, 4 * DESC_DIM + 255, 5 * DESC_DIM + 3];
        assert_matches_finite_differences(&d, &g, &entries, |x| {
            multi_similarity_loss_with_memory(x, n, rel, &memory, mrel, wide).0.loss
        });
    }

    /// The six-image batch of the batch-loss tests: images 0, 1, 2 at one place, 3, 4 at
    /// another, 5 between (neither a positive nor a negative of 0..=2).
    const PLACE: [usize; 6] = [0, 0, 0, 1, 1, 2];

    fn six_image_relation(i: usize, j: usize) -> Relation {
        match (PLACE[i], PLACE[j]) {
            (a, b) if a == b => Relation::Positive,
            (2, 0) | (0, 2) => Relation::Ignore,
            _ => Relation::Negative,
        }
    }

    fn batch(n: usize, seed: usize) -> Vec<f32> {
        let mut d: Vec<f32> = (0..n * DESC_DIM).map(|i| ((i * seed) % 997) as f32 / 997.0 - 0.5).collect();
        for r in d.chunks_exact_mut(DESC_DIM) {
            let s = r.iter().map(|v| v * v).sum::<f32>().sqrt();
            r.iter_mut().for_each(|v| *v /= s);
        }
        d
    }

    #[test]
    fn multi_similarity_gradient_matches_finite_differences() {
        let n = 6;
        let rel = six_image_relation;
        // no mining (epsilon large), then the default mining; beta small enough for f32 differences
        for epsilon in [10.0, 0.1] {
            let ms = MultiSimilarity { alpha: 2.0, beta: 10.0, base: 0.3, epsilon };
            let d = batch(n, 6151);
            let (s, g) = multi_similarity_loss(&d, n, rel, ms);
            assert_eq!(s.anchors, 5, "image 5 has no positive");
            assert!(s.active > 0 && s.loss > 0.0);
            let entries = [0usize, 7, DESC_DIM + 1, 3 * DESC_DIM + 50, 4 * DESC_DIM + 255, 5 * DESC_DIM + 3];
            assert_matches_finite_differences(&d, &g, &entries, |d| multi_similarity_loss(d, n, rel, ms).0.loss);
        }
    }

    #[test]
    fn multi_similarity_matches_its_formula_and_mines_pairs() {
        // anchor 0: positive 1 at S = 0.8, negatives 2 at S = 0.75 and 3 at S = 0
        let mut d = vec![0f32; 4 * DESC_DIM];
        d[0] = 1.0;
        let (s1, s2) = (0.8f32, 0.75f32);
        d[DESC_DIM] = s1;
        d[DESC_DIM + 1] = (1.0 - s1 * s1).sqrt();
        d[2 * DESC_DIM] = s2;
        d[2 * DESC_DIM + 2] = (1.0 - s2 * s2).sqrt();
        d[3 * DESC_DIM + 3] = 1.0;
        let rel = |i: usize, j: usize| match (i.min(j), i.max(j)) {
            (0, 1) => Relation::Positive,
            (0, _) => Relation::Negative,
            _ => Relation::Ignore,
        };
        let ms = MultiSimilarity::default();
        let (s, g) = multi_similarity_loss(&d, 4, rel, ms);
        // only image 0 has both a positive and a negative
        assert_eq!((s.anchors, s.active), (1, 1));
        // negative 3 (S = 0) is not within epsilon of the positive (0.8): mined away
        let (a, b) = (ms.alpha as f64, ms.beta as f64);
        let want = (1.0 + (-a * s1 as f64).exp()).ln() / a + (1.0 + (b * s2 as f64).exp()).ln() / b;
        assert!((s.loss as f64 - want).abs() < 1e-5, "loss {} want {want}", s.loss);
        assert!(g[3 * DESC_DIM..].iter().all(|v| *v == 0.0), "a mined-away negative has no gradient");
        // with a wider epsilon both negatives are kept and both are pushed; batch-hard pushes
        // only the hardest (image 2)
        let wide = MultiSimilarity { epsilon: 1.0, ..ms };
        let (s, g) = multi_similarity_loss(&d, 4, rel, wide);
        assert_eq!(s.active, 1);
        assert!(g[3 * DESC_DIM..].iter().any(|v| *v != 0.0) && g[2 * DESC_DIM..3 * DESC_DIM].iter().any(|v| *v != 0.0));
        let (_, g) = batch_hard_loss(&d, 4, rel, 0.5);
        assert!(g[3 * DESC_DIM..].iter().all(|v| *v == 0.0));
    }
}
