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
    /// Per frame: the LiDAR position, metres.
    pub position: Vec<[f64; 3]>,
    /// Overlap was computed for frames within this distance of each other; a frame that is not a
    /// positive is a negative if it is within it (its overlap is known to be low) or farther than
    /// `negative_distance` (too far to overlap). Frames in between are never drawn: their overlap
    /// is unknown, and near a revisited street it is often above the threshold.
    pub radius: f64,
    pub negative_distance: f64,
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

    fn is_negative(&self, q: usize, f: usize) -> bool {
        if f == q || self.positives[q].binary_search(&f).is_ok() {
            return false;
        }
        let d = crate::eval::dataset::distance(self.position[q], self.position[f]);
        d <= self.radius || d > self.negative_distance
    }

    /// Frames that can be queries: at least `kp` positives and `kn` negatives.
    pub fn usable_queries(&self, kp: usize, kn: usize) -> Vec<usize> {
        (0..self.len())
            .filter(|&q| {
                self.positives[q].len() >= kp
                    && self.sequence[q].clone().filter(|&f| self.is_negative(q, f)).count() >= kn
            })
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
        let mut cands: Vec<usize> = self.sequence[q].clone().filter(|&f| self.is_negative(q, f)).collect();
        for i in 0..kn {
            let j = i + (rng.next_u64() % (cands.len() - i) as u64) as usize;
            cands.swap(i, j);
        }
        let negs = &cands[..kn];
        t.extend_from_slice(negs);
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
        TrainSet {
            h: 1,
            w: 1,
            images: (0..20).map(|i| i as f32).collect(),
            positives,
            sequence: vec![0..20; 20],
            // frames 1 m apart on a line; overlap computed within 5 m, negatives beyond 6 m
            position: (0..20).map(|i| [i as f64, 0.0, 0.0]).collect(),
            radius: 5.0,
            negative_distance: 6.0,
        }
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
        assert!(
            t[7..].iter().all(|&n| n.abs_diff(10) > 6 || n.abs_diff(10) <= 5),
            "no frame of unknown overlap: {t:?}"
        );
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
