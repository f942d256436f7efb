//! The cross-drive protocol that `overlapd eval --query-seq` and the trainer's validation share:
//! every Nth scan of a query drive looks for the database drive's scans within a distance, on
//! the ground plane (x and y of the poses, which share a frame).

use crate::eval::dataset::{planar_distance, Sequence};

/// The query drive's every `step`th frame (from its first).
pub fn every_nth(q: &Sequence, step: usize) -> Sequence {
    let mut out = q.clone();
    out.frames = q.frames.iter().step_by(step.max(1)).cloned().collect();
    out
}

/// For each query frame, the database frames within `distance` metres on the ground plane.
pub fn truth_within(db: &Sequence, queries: &Sequence, distance: f64) -> Vec<Vec<usize>> {
    queries
        .frames
        .iter()
        .map(|f| {
            (0..db.frames.len())
                .filter(|&j| planar_distance(db.frames[j].position(), f.position()) < distance)
                .collect()
        })
        .collect()
}
