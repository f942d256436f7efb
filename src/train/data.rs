//! Training data: the network inputs of every frame of the training sequences, the positives
//! of each frame from overlap ground truth, and tuples drawn from them as the reference trainer
//! draws them; or, for the batch-hard loss, places by pose distance and batches of anchors with
//! one positive each ([`PlaceSet`]).

use crate::sim::rng::Rng;
use crate::train::loss::Relation;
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
        rng.draw_prefix(&mut pos, kp);
        t.extend_from_slice(&pos[..kp]);
        let mut cands: Vec<usize> = self.sequence[q].clone().filter(|&f| self.is_negative(q, f)).collect();
        rng.draw_prefix(&mut cands, kn);
        t.extend_from_slice(&cands[..kn]);
        t
    }

    /// The network inputs of a tuple, back to back.
    pub fn batch(&self, tuple: &[usize]) -> Vec<f32> {
        let s = self.h * self.w;
        tuple.iter().flat_map(|&f| self.images[f * s..(f + 1) * s].iter().copied()).collect()
    }
}

/// Frames as places for the batch-hard loss: positives are frames of the same group (sequences
/// whose poses share one frame, such as the sessions of one simulated city) closer than
/// `pos_radius`, negatives are frames farther than `neg_radius` or of another group.
pub struct PlaceSet {
    pub h: usize,
    pub w: usize,
    /// `n x h x w` network inputs.
    pub images: Vec<f32>,
    /// Per frame: its group.
    pub group: Vec<usize>,
    /// Per frame: the LiDAR position, metres.
    pub position: Vec<[f64; 3]>,
    pub pos_radius: f64,
    pub neg_radius: f64,
    /// Per frame: the frames a batch may pair it with as its positive: within `pos_radius`, and
    /// of another sequence or at least `min_gap` frames away in its own (never itself or its
    /// neighbour frames).
    pub positives: Vec<Vec<usize>>,
    /// Per group: the frames with at least one positive (the anchors a batch draws from).
    pub anchors: Vec<Vec<usize>>,
}

impl PlaceSet {
    /// Indexes frames given per frame as (group, sequence, index in sequence, position).
    /// `min_gap` above 2 pairs anchors only with revisits: another sequence's frames, or frames of
    /// a later or earlier pass of the same one (the loss still counts every frame within
    /// `pos_radius` as a positive).
    pub fn new(
        h: usize,
        w: usize,
        images: Vec<f32>,
        frames: &[(usize, usize, usize, [f64; 3])],
        pos_radius: f64,
        neg_radius: f64,
        min_gap: usize,
    ) -> PlaceSet {
        let min_gap = min_gap.max(2);
        let n = frames.len();
        let groups = frames.iter().map(|f| f.0 + 1).max().unwrap_or(0);
        let mut positives = vec![Vec::new(); n];
        // a 2-D grid of pos_radius cells per group, so the pairs are found in O(n)
        let mut cells: std::collections::HashMap<(usize, i64, i64), Vec<usize>> = Default::default();
        let key = |f: &(usize, usize, usize, [f64; 3])| {
            (f.0, (f.3[0] / pos_radius).floor() as i64, (f.3[1] / pos_radius).floor() as i64)
        };
        for (i, f) in frames.iter().enumerate() {
            cells.entry(key(f)).or_default().push(i);
        }
        for (i, f) in frames.iter().enumerate() {
            let (g, cx, cy) = key(f);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for &j in cells.get(&(g, cx + dx, cy + dy)).map(Vec::as_slice).unwrap_or(&[]) {
                        let o = &frames[j];
                        let same_pass = o.1 == f.1 && o.2.abs_diff(f.2) < min_gap;
                        if !same_pass && crate::eval::dataset::distance(f.3, o.3) < pos_radius {
                            positives[i].push(j);
                        }
                    }
                }
            }
            positives[i].sort_unstable();
        }
        let mut anchors = vec![Vec::new(); groups];
        for (i, f) in frames.iter().enumerate() {
            if !positives[i].is_empty() {
                anchors[f.0].push(i);
            }
        }
        PlaceSet {
            h,
            w,
            images,
            group: frames.iter().map(|f| f.0).collect(),
            position: frames.iter().map(|f| f.3).collect(),
            pos_radius,
            neg_radius,
            positives,
            anchors,
        }
    }

    /// Pairs each anchor only with its positives at least `min_distance` metres away, when it has
    /// any (hard positives: the other lane of a street, the far end of the radius); anchors
    /// without one keep all theirs. The loss's relations are unchanged. 0 changes nothing.
    /// Returns how many frames have a far positive.
    pub fn prefer_far_positives(&mut self, min_distance: f64) -> usize {
        let mut with_far = 0;
        for (i, ps) in self.positives.iter_mut().enumerate() {
            let far: Vec<usize> = ps
                .iter()
                .copied()
                .filter(|&j| crate::eval::dataset::distance(self.position[i], self.position[j]) >= min_distance)
                .collect();
            if !far.is_empty() {
                *ps = far;
                with_far += 1;
            }
        }
        with_far
    }

    pub fn len(&self) -> usize {
        self.group.len()
    }

    pub fn is_empty(&self) -> bool {
        self.group.is_empty()
    }

    /// How frames `i` and `j` relate.
    pub fn relation(&self, i: usize, j: usize) -> Relation {
        self.relation_at(i, self.position[i], j, self.position[j])
    }

    /// How frames `i` and `j` relate when seen from positions `pi` and `pj` (views made from
    /// elsewhere than where their scans were taken, [`crate::train::augment`]).
    pub fn relation_at(&self, i: usize, pi: [f64; 3], j: usize, pj: [f64; 3]) -> Relation {
        if self.group[i] != self.group[j] {
            return Relation::Negative;
        }
        let d = crate::eval::dataset::distance(pi, pj);
        if d < self.pos_radius {
            Relation::Positive
        } else if d > self.neg_radius {
            Relation::Negative
        } else {
            Relation::Ignore
        }
    }

    /// The frames of batch `batch` of `epoch`: `places` anchors of one group (groups drawn in
    /// proportion to their anchors), each followed by one of its positives; distinct frames,
    /// deterministic in (seed, epoch, batch).
    pub fn batch(&self, places: usize, seed: u64, epoch: usize, batch: usize) -> Vec<usize> {
        self.batch_views(places, 2, seed, epoch, batch)
    }

    /// [`PlaceSet::batch`] with `views` frames per place: each anchor followed by `views - 1`
    /// distinct positives (P x K sampling, Hermans et al. 2017), so that the hardest positive
    /// of an anchor is chosen among several revisits; anchors with fewer positives are passed
    /// over. `views` 2 draws exactly the batches of [`PlaceSet::batch`].
    pub fn batch_views(&self, places: usize, views: usize, seed: u64, epoch: usize, batch: usize) -> Vec<usize> {
        assert!(views >= 2, "a place needs an anchor and a positive");
        let mut rng = Rng::new(seed, &[0x0062_6174_6368, epoch as u64, batch as u64]);
        let total: usize = self.anchors.iter().map(Vec::len).sum();
        assert!(total > 0, "a place set without anchors");
        let mut r = (rng.next_u64() % total as u64) as usize;
        let g = self.anchors.iter().position(|a| {
            if r < a.len() {
                return true;
            }
            r -= a.len();
            false
        });
        let pool = &self.anchors[g.expect("r < total")];
        let mut out: Vec<usize> = Vec::with_capacity(views * places);
        let mut tries = 0;
        while out.len() < views * places && tries < 50 * places {
            tries += 1;
            let a = pool[(rng.next_u64() % pool.len() as u64) as usize];
            let mut ps: Vec<usize> = self.positives[a].iter().copied().filter(|p| !out.contains(p)).collect();
            if out.contains(&a) || ps.len() < views - 1 {
                continue;
            }
            out.push(a);
            // views - 1 distinct positives (for views 2 one draw, the draw PlaceSet::batch made)
            rng.draw_prefix(&mut ps, views - 1);
            out.extend_from_slice(&ps[..views - 1]);
        }
        out
    }

    /// The network inputs of frames, back to back.
    pub fn inputs(&self, frames: &[usize]) -> Vec<f32> {
        let s = self.h * self.w;
        frames.iter().flat_map(|&f| self.images[f * s..(f + 1) * s].iter().copied()).collect()
    }
}

/// The columns of a random subsample: `keep` of `0..w`, distinct, in increasing order.
pub fn column_subsample(w: usize, keep: usize, rng: &mut Rng) -> Vec<usize> {
    assert!(keep >= 1 && keep <= w, "keep {keep} of {w} columns");
    let mut cols: Vec<usize> = (0..w).collect();
    rng.draw_prefix(&mut cols, keep);
    cols.truncate(keep);
    cols.sort_unstable();
    cols
}

/// Each of the `b` images of `images` (`h x w`, back to back) reduced to `keep` of its columns,
/// a subsample drawn for each image from `rng`: `b x h x keep`.
///
/// The network is a function of the set of its columns: the encoder convolves every column on
/// its own, the transformer has no positional encoding, and NetVLAD sums over columns before it
/// normalizes (`tests/invariance.rs` checks that permuting or repeating columns leaves the
/// descriptor unchanged). A subsample is therefore a smaller look at the same scan, and a step
/// on it costs about `keep / w` of a whole image's (the attention, the square of it): the idea
/// of FLIP's patch masking (Li et al., CVPR 2023), with nothing to mask.
pub fn keep_columns(images: &[f32], b: usize, h: usize, w: usize, keep: usize, rng: &mut Rng) -> Vec<f32> {
    assert_eq!(images.len(), b * h * w, "batch buffer size");
    let mut out = Vec::with_capacity(b * h * keep);
    for img in images.chunks_exact(h * w) {
        let cols = column_subsample(w, keep, rng);
        for row in img.chunks_exact(w) {
            out.extend(cols.iter().map(|&c| row[c]));
        }
    }
    out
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

    #[test]
    fn place_batches_pair_anchors_with_positives() {
        // two groups of 30 frames 1 m apart on a line (one sequence each)
        let frames: Vec<(usize, usize, usize, [f64; 3])> =
            (0..60).map(|i| (i / 30, i / 30, i % 30, [(i % 30) as f64, 0.0, 0.0])).collect();
        let s = PlaceSet::new(1, 1, (0..60).map(|i| i as f32).collect(), &frames, 3.0, 8.0, 0);
        assert_eq!(s.positives[10], vec![8, 12], "within 3 m, not itself or its neighbours");
        assert_eq!(s.relation(10, 12), Relation::Positive);
        assert_eq!(s.relation(10, 15), Relation::Ignore);
        assert_eq!(s.relation(10, 25), Relation::Negative);
        assert_eq!(s.relation(10, 40), Relation::Negative, "another group");
        let b = s.batch(4, 1, 0, 0);
        assert_eq!(b, s.batch(4, 1, 0, 0));
        assert_ne!(b, s.batch(4, 1, 0, 1));
        assert_eq!(b.len(), 8);
        for p in b.chunks(2) {
            assert_eq!(s.relation(p[0], p[1]), Relation::Positive);
            assert_eq!(s.group[p[0]], s.group[b[0]], "one group per batch");
        }
        let mut u = b.clone();
        u.sort();
        u.dedup();
        assert_eq!(u.len(), 8, "distinct frames");
        // two views draw what the batches were before there were views: the old loop, verbatim
        let old = {
            let mut rng = Rng::new(1, &[0x0062_6174_6368, 0, 0]);
            let total: usize = s.anchors.iter().map(Vec::len).sum();
            let mut r = (rng.next_u64() % total as u64) as usize;
            let g = s.anchors.iter().position(|a| {
                if r < a.len() {
                    return true;
                }
                r -= a.len();
                false
            });
            let pool = &s.anchors[g.unwrap()];
            let mut out: Vec<usize> = Vec::new();
            let mut tries = 0;
            while out.len() < 8 && tries < 200 {
                tries += 1;
                let a = pool[(rng.next_u64() % pool.len() as u64) as usize];
                let ps: Vec<usize> = s.positives[a].iter().copied().filter(|p| !out.contains(p)).collect();
                if out.contains(&a) || ps.is_empty() {
                    continue;
                }
                out.push(a);
                out.push(ps[(rng.next_u64() % ps.len() as u64) as usize]);
            }
            out
        };
        assert_eq!(b, old, "two views are the batches of before");
        // four views: each anchor and three of its positives, all distinct
        let s = PlaceSet::new(1, 1, vec![0.0; 60], &frames, 4.5, 8.0, 0);
        let b = s.batch_views(3, 4, 1, 0, 0);
        assert_eq!(b.len(), 12);
        assert_eq!(b, s.batch_views(3, 4, 1, 0, 0));
        for p in b.chunks(4) {
            assert!(p[1..].iter().all(|&q| s.positives[p[0]].contains(&q)), "views of one place: {p:?}");
        }
        let mut u = b.clone();
        u.sort();
        u.dedup();
        assert_eq!(u.len(), 12, "distinct frames: {b:?}");
    }

    #[test]
    fn a_positive_gap_pairs_anchors_with_revisits_only() {
        // one group: sequence 0 drives x = 0..30 and back (frames 0..30, then 30..60 at
        // x = 29..0), sequence 1 drives x = 0..14 once
        let mut frames: Vec<(usize, usize, usize, [f64; 3])> =
            (0..60).map(|i| (0, 0, i, [if i < 30 { i } else { 59 - i } as f64, 0.0, 0.0])).collect();
        frames.extend((0..15).map(|i| (0, 1, i, [i as f64, 0.5, 0.0])));
        let s = PlaceSet::new(1, 1, vec![0.0; 75], &frames, 1.6, 8.0, 10);
        // frame 10 (x = 10): its return pass at x = 9, 10, 11 (frames 50, 49, 48) and sequence
        // 1's x = 9, 10, 11; never frames 9 or 11 of its own pass
        assert_eq!(s.positives[10], vec![48, 49, 50, 69, 70, 71]);
        // frame 29 (the turn) and 30 (x = 29) are one pass: their only revisit is none
        assert!(s.positives[29].is_empty() && s.positives[30].is_empty());
        assert!(!s.anchors[0].contains(&29));
        assert_eq!(s.relation(10, 11), Relation::Positive, "the loss still counts the same pass");
        let b = s.batch(4, 1, 0, 0);
        for p in b.chunks(2) {
            let (a, q) = (frames[p[0]], frames[p[1]]);
            assert!(a.1 != q.1 || a.2.abs_diff(q.2) >= 10, "pair {a:?} {q:?} is one pass");
        }
        // without the gap, the same pass pairs too
        let any = PlaceSet::new(1, 1, vec![0.0; 75], &frames, 1.6, 8.0, 0);
        assert!(any.positives[29].contains(&31));
    }

    #[test]
    fn column_subsamples_keep_whole_columns_of_each_image() {
        // two 3 x 10 images; pixel value = 1000 * image + 100 * row + column
        let (b, h, w) = (2, 3, 10);
        let imgs: Vec<f32> = (0..b * h * w).map(|i| (1000 * (i / 30) + 100 * (i / 10 % 3) + i % 10) as f32).collect();
        let mut rng = Rng::new(5, &[1]);
        let out = keep_columns(&imgs, b, h, w, 4, &mut rng);
        assert_eq!(out.len(), b * h * 4);
        let again = keep_columns(&imgs, b, h, w, 4, &mut Rng::new(5, &[1]));
        assert_eq!(out, again, "deterministic in the generator");
        let mut picks = Vec::new();
        for (i, img) in out.chunks_exact(h * 4).enumerate() {
            let cols: Vec<usize> = img[..4].iter().map(|v| *v as usize % 100).collect();
            assert!(cols.windows(2).all(|c| c[0] < c[1]), "distinct, in order: {cols:?}");
            for (r, row) in img.chunks_exact(4).enumerate() {
                let want: Vec<f32> = cols.iter().map(|&c| (1000 * i + 100 * r + c) as f32).collect();
                assert_eq!(row, want.as_slice(), "image {i} row {r}: the same columns in every row");
            }
            picks.push(cols);
        }
        assert_ne!(picks[0], picks[1], "each image draws its own columns");
        let all = keep_columns(&imgs, b, h, w, w, &mut rng);
        assert_eq!(all, imgs, "keeping every column is the identity");
    }

    #[test]
    fn far_positives_are_preferred_where_there_are_any() {
        // one group, a line of frames 1 m apart: x = 0..9 in sequence 0, again in sequence 1
        let frames: Vec<(usize, usize, usize, [f64; 3])> =
            (0..20).map(|i| (0, i / 10, i % 10, [(i % 10) as f64, 0.0, 0.0])).collect();
        let mut s = PlaceSet::new(1, 1, vec![0.0; 20], &frames, 3.5, 8.0, 3);
        let before = s.positives.clone();
        assert_eq!(s.prefer_far_positives(0.0), 20);
        assert_eq!(s.positives, before, "0 changes nothing");
        s.prefer_far_positives(2.5);
        for (i, ps) in s.positives.iter().enumerate() {
            assert!(!ps.is_empty() && ps.iter().all(|j| before[i].contains(j)));
            let far = |j: &usize| (frames[i].3[0] - frames[*j].3[0]).abs() >= 2.5;
            if before[i].iter().any(far) {
                assert!(ps.iter().all(far), "frame {i}: {ps:?}");
            } else {
                assert_eq!(ps, &before[i]);
            }
        }
        // frame 0 (x = 0): of its revisits x = 0..3 (frames 10..13) and x = 3 in its own pass
        // (frame 3, 3 frames away), only those 3 m away are kept
        assert_eq!(s.positives[0], vec![3, 13]);
    }
}
