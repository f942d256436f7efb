//! Training data: the network inputs of every frame of the training sequences, the positives
//! of each frame from overlap ground truth, and tuples drawn from them as the reference trainer
//! draws them.

use crate::sim::rng::Rng;
use std::ops::Range;

/// Range images of every training frame with their positives (global frame ids).
pub struct TrainSet {
    pub h: usize,
    pub w: usize,
    /// `n x h x w` network inputs.
    pub images: Vec<f32>,
    /// Per frame: frames of the same sequence with overlap above the threshold.
    pub positives: Vec<Vec<usize>>,
    /// Per frame: the range of global ids of its sequence (negatives come from there).
    pub sequence: Vec<Range<usize>>,
}

/// A tuple: the query, `kp` positives, then `kn` negatives (global frame ids).
pub type Tuple = Vec<usize>;

impl TrainSet {
    pub fn len(&self) -> usize {
        self.positives.len()
    }

    pub fn is_empty(&self) -> bool {
        self.positives.is_empty()
    }

    /// Frames that can be queries: at least `kp` positives, and at least `kn` frames of their
    /// sequence that are neither the query nor a positive.
    pub fn usable_queries(&self, kp: usize, kn: usize) -> Vec<usize> {
        (0..self.len())
            .filter(|&q| self.positives[q].len() >= kp && self.sequence[q].len() >= 1 + self.positives[q].len() + kn)
            .collect()
    }

    /// The queries of one epoch in a shuffled order, deterministic in (seed, epoch).
    pub fn epoch_order(&self, queries: &[usize], seed: u64, epoch: usize) -> Vec<usize> {
        let mut order = queries.to_vec();
        let mut rng = Rng::new(seed, &[0x7475_706c, epoch as u64]);
        for i in (1..order.len()).rev() {
            let j = (rng.next_u64() % (i as u64 + 1)) as usize;
            order.swap(i, j);
        }
        order
    }

    /// The tuple of query `q` at `position` of `epoch`: `kp` distinct positives and `kn` distinct
    /// negatives (frames of its sequence with overlap below the threshold), deterministic in
    /// (seed, epoch, position).
    pub fn tuple(&self, q: usize, kp: usize, kn: usize, seed: u64, epoch: usize, position: usize) -> Tuple {
        let mut rng = Rng::new(seed, &[0x0074_7570_6c65, epoch as u64, position as u64]);
        let mut t = vec![q];
        let mut pos = self.positives[q].clone();
        for i in 0..kp {
            let j = i + (rng.next_u64() % (pos.len() - i) as u64) as usize;
            pos.swap(i, j);
            t.push(pos[i]);
        }
        let range = self.sequence[q].clone();
        let excluded = |f: usize| f == q || self.positives[q].binary_search(&f).is_ok();
        let mut negs: Vec<usize> = Vec::with_capacity(kn);
        while negs.len() < kn {
            let f = range.start + (rng.next_u64() % range.len() as u64) as usize;
            if !excluded(f) && !negs.contains(&f) {
                negs.push(f);
            }
        }
        t.extend(negs);
        t
    }

    /// The network inputs of a tuple, back to back.
    pub fn batch(&self, tuple: &[usize]) -> Vec<f32> {
        let s = self.h * self.w;
        tuple.iter().flat_map(|&f| self.images[f * s..(f + 1) * s].iter().copied()).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set() -> TrainSet {
        // 20 frames in one sequence; frame i overlaps its 4 nearest neighbours on each side
        let positives =
            (0..20usize).map(|i| (i.saturating_sub(4)..(i + 5).min(20)).filter(|&j| j != i).collect()).collect();
        TrainSet { h: 1, w: 1, images: (0..20).map(|i| i as f32).collect(), positives, sequence: vec![0..20; 20] }
    }

    #[test]
    fn tuples_are_deterministic_distinct_and_well_formed() {
        let s = set();
        let qs = s.usable_queries(6, 6);
        assert!(qs.contains(&10) && !qs.contains(&0), "frame 0 has only 4 positives");
        let t = s.tuple(10, 6, 6, 3, 0, 0);
        assert_eq!(t, s.tuple(10, 6, 6, 3, 0, 0));
        assert_ne!(t, s.tuple(10, 6, 6, 3, 1, 0), "another epoch draws another tuple");
        assert_eq!(t.len(), 13);
        assert_eq!(t[0], 10);
        let mut all = t.clone();
        all.sort();
        all.dedup();
        assert_eq!(all.len(), 13, "no frame twice: {t:?}");
        assert!(t[1..7].iter().all(|p| s.positives[10].contains(p)));
        assert!(t[7..].iter().all(|n| !s.positives[10].contains(n) && *n != 10));
        assert_eq!(s.batch(&t[..2]), vec![10.0, t[1] as f32]);
    }

    #[test]
    fn epoch_order_is_a_permutation() {
        let s = set();
        let qs = s.usable_queries(6, 6);
        let mut o = s.epoch_order(&qs, 1, 2);
        assert_ne!(o, qs);
        o.sort();
        assert_eq!(o, qs);
    }
}
