//! A cross-batch memory (Wang et al., "Cross-Batch Memory for Embedding Learning", CVPR 2020):
//! the descriptors of the last few batches, each with what the loss needs to relate it to a new
//! image (its frame and where it was seen from). Descriptors change slowly once training is
//! under way, so those of recent steps stand in for fresh ones as extra negatives at no cost of
//! forward passes; no gradient flows into them.

use crate::model::DESC_DIM;

/// A ring of at most `capacity` descriptors (`256` floats each) with a key per descriptor; once
/// full, each push overwrites the oldest.
pub struct Memory<K> {
    capacity: usize,
    desc: Vec<f32>,
    keys: Vec<K>,
    next: usize,
}

impl<K: Clone> Memory<K> {
    pub fn new(capacity: usize) -> Memory<K> {
        Memory { capacity, desc: Vec::with_capacity(capacity * DESC_DIM), keys: Vec::with_capacity(capacity), next: 0 }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// Adds a batch: `desc` holds `keys.len()` descriptors back to back.
    pub fn push(&mut self, desc: &[f32], keys: &[K]) {
        assert_eq!(desc.len(), keys.len() * DESC_DIM, "one descriptor per key");
        if self.capacity == 0 {
            return;
        }
        for (d, k) in desc.chunks_exact(DESC_DIM).zip(keys) {
            if self.keys.len() < self.capacity {
                self.desc.extend_from_slice(d);
                self.keys.push(k.clone());
            } else {
                self.desc[self.next * DESC_DIM..(self.next + 1) * DESC_DIM].copy_from_slice(d);
                self.keys[self.next] = k.clone();
            }
            self.next = (self.next + 1) % self.capacity;
        }
    }

    /// Every stored descriptor, back to back (in slot order, not age order).
    pub fn descriptors(&self) -> &[f32] {
        &self.desc
    }

    /// The key of slot `i` (the descriptor at `descriptors()[i * 256..]`).
    pub fn key(&self, i: usize) -> &K {
        &self.keys[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(values: &[f32]) -> Vec<f32> {
        values.iter().flat_map(|v| std::iter::repeat_n(*v, DESC_DIM)).collect()
    }

    #[test]
    fn keeps_the_latest_capacity_descriptors() {
        let mut m = Memory::new(3);
        assert!(m.is_empty());
        m.push(&rows(&[1.0, 2.0]), &[1, 2]);
        assert_eq!(m.len(), 2);
        m.push(&rows(&[3.0, 4.0]), &[3, 4]);
        assert_eq!(m.len(), 3);
        // 1 was the oldest and went; each key stays with its descriptor
        let mut kept: Vec<(i32, f32)> = (0..m.len()).map(|i| (*m.key(i), m.descriptors()[i * DESC_DIM])).collect();
        kept.sort_by_key(|k| k.0);
        assert_eq!(kept, vec![(2, 2.0), (3, 3.0), (4, 4.0)]);
        assert!(m.descriptors().chunks_exact(DESC_DIM).all(|r| r.iter().all(|v| *v == r[0])));
        m.push(&rows(&[5.0, 6.0, 7.0, 8.0]), &[5, 6, 7, 8]);
        let mut keys: Vec<i32> = (0..m.len()).map(|i| *m.key(i)).collect();
        keys.sort();
        assert_eq!(keys, vec![6, 7, 8]);
    }

    #[test]
    fn a_memory_of_nothing_stays_empty() {
        let mut m = Memory::new(0);
        m.push(&rows(&[1.0]), &[1]);
        assert!(m.is_empty() && m.descriptors().is_empty());
    }
}
