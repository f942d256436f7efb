//! Overlap ground truth, as the reference `com_overlap` (OverlapNet): the reference scan's points
//! moved into the query's frame, both projected (kitti64, max range 50 by default), the count of
//! reference-valid pixels where the two ranges differ by less than `tau`, divided by the query's
//! valid pixel count ([`Normalization::Query`], the reference code) or by the smaller of the two
//! valid counts ([`Normalization::Min`], the paper's Eq. 7). The whole computation runs in f64,
//! as the reference's `load_vertex` yields float64 points.

use super::dataset::{apply, distance, inv_rigid, mul, Frame, Pose, Sequence};
use crate::error::Result;
use crate::scan::project::{project_f64, project_f64_points};
use crate::scan::{decode_file, DecodeLimits, Decoded, SensorProfile};
use rayon::prelude::*;

/// What the inlier count is divided by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Normalization {
    /// The query's valid pixels (the reference implementation).
    Query,
    /// The smaller of the two images' valid pixels (the paper's Eq. 7).
    Min,
}

/// Parameters of the overlap computation.
#[derive(Clone, Debug)]
pub struct OverlapParams {
    pub sensor: SensorProfile,
    pub max_range: f64,
    pub tau: f64,
    pub normalization: Normalization,
}

impl Default for OverlapParams {
    fn default() -> Self {
        OverlapParams {
            sensor: SensorProfile::kitti64(),
            max_range: 50.0,
            tau: 1.2,
            normalization: Normalization::Query,
        }
    }
}

/// Loads a scan's points as f64.
pub fn load_points(path: &std::path::Path) -> Result<Vec<[f64; 3]>> {
    match decode_file(path, &DecodeLimits { max_points: usize::MAX })? {
        Decoded::Cloud(c) => Ok(c.xyz.iter().map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect()),
        Decoded::Image(_) => {
            Err(crate::Error::invalid(path.display().to_string(), "overlap needs point clouds, not range images"))
        }
    }
}

/// The query's own range image, projected once and reused against many references.
pub struct QueryImage {
    pub range: Vec<f64>,
    pub valid: usize,
}

/// Projects the query scan.
pub fn query_image(points: &[[f64; 3]], p: &OverlapParams) -> QueryImage {
    let range = project_f64(points, &p.sensor, p.max_range);
    let valid = range.iter().filter(|&&r| r > 0.0).count();
    QueryImage { range, valid }
}

/// Overlap of a reference scan (points in its own frame, pose `ref_pose`) with a query (pose `query_pose`).
pub fn overlap(
    query: &QueryImage,
    query_pose: &Pose,
    ref_points: &[[f64; 3]],
    ref_pose: &Pose,
    p: &OverlapParams,
) -> f64 {
    overlap_points(query, query_pose, ref_points.iter().copied(), ref_pose, p)
}

/// [`overlap`] for a reference scan given as a stream of points (kept in f32 by
/// [`positives`], widened on the fly).
pub fn overlap_points(
    query: &QueryImage,
    query_pose: &Pose,
    ref_points: impl Iterator<Item = [f64; 3]>,
    ref_pose: &Pose,
    p: &OverlapParams,
) -> f64 {
    let t = mul(&inv_rigid(query_pose), ref_pose);
    let reference = project_f64_points(ref_points.map(|x| apply(&t, x)), &p.sensor, p.max_range);
    let mut inliers = 0usize;
    let mut ref_valid = 0usize;
    for (r, q) in reference.iter().zip(&query.range) {
        if *r > 0.0 {
            ref_valid += 1;
            if (r - q).abs() < p.tau {
                inliers += 1;
            }
        }
    }
    let denom = match p.normalization {
        Normalization::Query => query.valid,
        Normalization::Min => query.valid.min(ref_valid),
    };
    if denom == 0 {
        0.0
    } else {
        inliers as f64 / denom as f64
    }
}

/// Loop ground truth of a sequence: for each frame (by position in `seq.frames`), the earlier
/// frames more than `exclude_recent` back whose overlap exceeds `threshold`. Candidates farther
/// apart than `radius` metres are skipped (two scans share no point beyond 2 x max range; a
/// smaller radius is a speed-up that assumes overlap needs proximity). `progress` is called once
/// per query.
pub fn loop_ground_truth(
    seq: &Sequence,
    p: &OverlapParams,
    exclude_recent: usize,
    threshold: f64,
    radius: f64,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Vec<usize>>> {
    let n = seq.frames.len();
    let pos: Vec<[f64; 3]> = seq.frames.iter().map(Frame::position).collect();
    (0..n)
        .into_par_iter()
        .map(|i| {
            let cands: Vec<usize> =
                (0..i.saturating_sub(exclude_recent)).filter(|&j| distance(pos[i], pos[j]) <= radius).collect();
            let mut gt = Vec::new();
            if !cands.is_empty() {
                let q = query_image(&load_points(&seq.frames[i].path)?, p);
                for j in cands {
                    let pts = load_points(&seq.frames[j].path)?;
                    if overlap(&q, &seq.frames[i].pose, &pts, &seq.frames[j].pose, p) > threshold {
                        gt.push(j);
                    }
                }
            }
            progress();
            Ok(gt)
        })
        .collect()
}

/// For every frame (by position in `seq.frames`), the other frames whose overlap with it (as the
/// query) exceeds `threshold`, among those within `radius` metres: the positives of training
/// tuples. Every cloud is decoded once and kept in memory (f32) for the whole computation.
pub fn positives(
    seq: &Sequence,
    p: &OverlapParams,
    threshold: f64,
    radius: f64,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Vec<usize>>> {
    positives_between(seq, seq, p, threshold, radius, progress)
}

/// [`positives`] of the frames of `queries` among the frames of `refs` (positions in
/// `refs.frames`), for two drives whose poses share one frame. When `queries` and `refs` are one
/// reference to one sequence (as [`positives`] passes it), a frame is not its own positive. The
/// reference clouds are decoded once and kept in memory (f32); each query cloud is decoded when
/// its turn comes.
pub fn positives_between(
    queries: &Sequence,
    refs: &Sequence,
    p: &OverlapParams,
    threshold: f64,
    radius: f64,
    progress: &(dyn Fn() + Sync),
) -> Result<Vec<Vec<usize>>> {
    let same = std::ptr::eq(queries, refs);
    let clouds: Vec<Vec<[f32; 3]>> = refs
        .frames
        .par_iter()
        .map(|f| Ok(load_points(&f.path)?.into_iter().map(|q| [q[0] as f32, q[1] as f32, q[2] as f32]).collect()))
        .collect::<Result<_>>()?;
    let pos: Vec<[f64; 3]> = refs.frames.iter().map(Frame::position).collect();
    queries
        .frames
        .par_iter()
        .enumerate()
        .map(|(i, f)| {
            let at = f.position();
            let near: Vec<usize> =
                (0..refs.frames.len()).filter(|&j| !(same && j == i) && distance(at, pos[j]) <= radius).collect();
            let out = if near.is_empty() {
                near
            } else {
                let points = if same { clouds[i].iter().map(|&q| widen(q)).collect() } else { load_points(&f.path)? };
                let q = query_image(&points, p);
                near.into_iter()
                    .filter(|&j| {
                        let points = clouds[j].iter().map(|&q| widen(q));
                        overlap_points(&q, &f.pose, points, &refs.frames[j].pose, p) > threshold
                    })
                    .collect()
            };
            progress();
            Ok(out)
        })
        .collect()
}

fn widen(q: [f32; 3]) -> [f64; 3] {
    [q[0] as f64, q[1] as f64, q[2] as f64]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::dataset::PoseFrame;
    use crate::sim::{lidar::Lidar, write_sequence, SimConfig, World};

    fn drive(dir: &std::path::Path, session: u64, frames: usize) -> Sequence {
        let cfg = SimConfig::new(World::Town, 4, session, frames, 3.0, Lidar::new(SensorProfile::haomo32()));
        write_sequence(dir, &cfg, &|| ()).unwrap();
        Sequence::open(dir, PoseFrame::Absolute, None).unwrap()
    }

    #[test]
    fn positives_between_two_drives_follow_the_same_rules_as_within_one() {
        let tmp = tempfile::tempdir().unwrap();
        let one = drive(&tmp.path().join("s1"), 1, 24);
        let p = OverlapParams { sensor: SensorProfile::haomo32(), ..OverlapParams::default() };
        let within = positives(&one, &p, 0.3, 15.0, &|| ()).unwrap();
        // the same drive as a second sequence: query clouds decoded on the fly instead of
        // taken from the reference set, and a frame now finds itself (overlap 1)
        let copy = one.clone();
        let between = positives_between(&one, &copy, &p, 0.3, 15.0, &|| ()).unwrap();
        for (i, (w, b)) in within.iter().zip(&between).enumerate() {
            let mut want = w.clone();
            want.push(i);
            want.sort_unstable();
            assert_eq!(b, &want, "frame {i}");
        }
        assert!(within.iter().any(|w| w.len() >= 2), "consecutive frames 3 m apart overlap");
        // session 2 starts half a 223 m lap on and drives the other way, with its own parked
        // cars: the two 72 m drives share about 33 m of street, and positives lie within the radius
        let two = drive(&tmp.path().join("s2"), 2, 24);
        let cross = positives_between(&two, &one, &p, 0.3, 15.0, &|| ()).unwrap();
        assert_eq!(cross.len(), two.frames.len());
        let found = cross.iter().filter(|c| !c.is_empty()).count();
        assert!((5..=16).contains(&found), "{found} of 24 session-2 frames have positives in session 1: {cross:?}");
        for (f, c) in two.frames.iter().zip(&cross) {
            for &j in c {
                let d = distance(f.position(), one.frames[j].position());
                assert!(d <= 15.0, "a positive {d} m away");
            }
        }
    }
}
