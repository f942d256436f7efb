//! A run's data: the training sequences as network inputs (the triplet loss's tuples from
//! overlap ground truth, or the batch losses' places by pose), and views from beside the scans.

use super::config::TrainConfig;
use super::run::Progress;
use super::{LateralShift, PlaceSet, TrainSet};
use crate::error::{Error, Result};
use crate::eval::dataset::{PoseFrame, Sequence};
use crate::eval::overlap::{self, Normalization, OverlapParams};
use crate::scan::{DecodeLimits, Decoded, Preprocess};
use crate::sim::rng::Rng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// What a run trains and validates on.
#[derive(Clone, Debug, Default)]
pub struct Data {
    /// Training sequences (KITTI layout). With a batch loss each inner list is a group whose
    /// poses share a frame (the sessions of one simulated city); the triplet loss takes one
    /// sequence per group.
    pub groups: Vec<Vec<PathBuf>>,
    /// A validation sequence: loop-closure Recall@1 (with `val_query`: the database of place
    /// recognition across drives).
    pub val: Option<PathBuf>,
    /// Every 10th scan of this sequence queries `val`.
    pub val_query: Option<PathBuf>,
}

impl Data {
    /// Checks the groups (the triplet loss takes single sequences; no sequence twice) and opens
    /// every sequence, so that a bad folder is refused before any work.
    pub fn open(&self, cfg: &TrainConfig) -> Result<Vec<Sequence>> {
        if self.groups.is_empty() {
            return Err(Error::invalid("--train", "no training sequences"));
        }
        if !cfg.batch_loss() {
            if let Some(g) = self.groups.iter().find(|g| g.len() > 1) {
                let shown: Vec<String> = g.iter().map(|p| p.display().to_string()).collect();
                return Err(Error::invalid(
                    format!("--train {}", shown.join(",")),
                    "comma-separated groups are for --loss batch-hard or multi-similarity; the triplet loss takes \
                     sequences one per value (with --shared-frame when their poses share a frame)",
                ));
            }
        }
        let mut seen = std::collections::BTreeMap::new();
        for d in self.groups.iter().flatten() {
            let c = d.canonicalize().unwrap_or(d.clone());
            if let Some(first) = seen.insert(c, d) {
                return Err(Error::invalid(
                    format!("--train {} and {}", first.display(), d.display()),
                    "are one sequence; its scans would be their own positives",
                ));
            }
        }
        let frame = if cfg.shared_frame || cfg.batch_loss() { PoseFrame::Absolute } else { PoseFrame::FirstFrame };
        let seqs = self
            .groups
            .iter()
            .flatten()
            .map(|d| {
                let s = Sequence::open(d, frame, None)?;
                if s.frames.is_empty() {
                    return Err(Error::invalid(format!("--train {}", d.display()), "no scans in velodyne/"));
                }
                Ok(s)
            })
            .collect::<Result<Vec<_>>>()?;
        if let Some(v) = &self.val {
            Sequence::open(v, PoseFrame::FirstFrame, None)?;
        }
        if let Some(v) = &self.val_query {
            if self.val.is_none() {
                return Err(Error::invalid("--val-query", "needs --val (the database it queries)"));
            }
            Sequence::open(v, PoseFrame::Absolute, None)?;
        }
        Ok(seqs)
    }
}

pub(crate) fn overlap_params(cfg: &TrainConfig, pre: &Preprocess) -> OverlapParams {
    OverlapParams {
        sensor: pre.sensor.clone(),
        max_range: cfg.overlap_max_range,
        tau: cfg.tau,
        normalization: Normalization::Query,
    }
}

/// Network inputs of every frame of `seq`, back to back.
pub(crate) fn images(
    seq: &Sequence,
    pre: &Preprocess,
    limits: &DecodeLimits,
    label: &str,
    progress: &dyn Progress,
) -> Result<Vec<f32>> {
    progress.start(label, seq.frames.len() as u64, 0);
    let imgs = seq
        .frames
        .par_iter()
        .map(|f| {
            let img = pre.image_from_file(&f.path, limits);
            progress.inc(1);
            img.map(|i| i.data)
        })
        .collect::<Result<Vec<_>>>()?;
    progress.finish();
    Ok(imgs.concat())
}

/// The triplet loss's data: images and cached overlap positives.
pub(crate) fn train_set(
    cfg: &TrainConfig,
    dirs: &[PathBuf],
    seqs: &[Sequence],
    pre: &Preprocess,
    limits: &DecodeLimits,
    out: &Path,
    progress: &dyn Progress,
) -> Result<TrainSet> {
    let params = overlap_params(cfg, pre);
    let (h, w) = (pre.sensor.height, pre.sensor.width);
    let mut set = TrainSet {
        h,
        w,
        images: Vec::new(),
        positives: Vec::new(),
        sequence: Vec::new(),
        position: Vec::new(),
        radius: cfg.gt_radius,
        negative_distance: cfg.negative_distance(),
    };
    let starts: Vec<usize> = seqs.iter().scan(0, |n, s| Some(std::mem::replace(n, *n + s.frames.len()))).collect();
    let total: usize = seqs.iter().map(|s| s.frames.len()).sum();
    let settings = format!(
        "tau{}_max{}_thr{}_r{}_{}",
        cfg.tau,
        cfg.overlap_max_range,
        cfg.overlap_threshold,
        cfg.gt_radius,
        pre.sensor.describe().replace(':', "_")
    );
    for (i, (dir, seq)) in dirs.iter().zip(seqs).enumerate() {
        let n = seq.frames.len();
        let mut pos = vec![Vec::new(); n];
        // positives within the sequence, then (shared frame) in each other sequence, each
        // cached beside the query sequence; the other sequence is in the key by its path
        let others: Vec<usize> = if cfg.shared_frame { (0..seqs.len()).collect() } else { vec![i] };
        for j in others {
            let key = match j == i {
                true => format!("positives_{settings}"),
                false => {
                    let other = dirs[j].canonicalize().unwrap_or(dirs[j].clone()).display().to_string();
                    format!("positives_in_{:016x}_{settings}", crate::model::weights::fnv1a64(other.as_bytes()))
                }
            };
            let cache = crate::eval::cache_path(dir, out, &key);
            let name = |k: usize| dirs[k].file_name().unwrap_or_default().to_string_lossy().into_owned();
            let label = if j == i { "overlap".to_string() } else { format!("overlap {} in {}", name(i), name(j)) };
            let found = crate::eval::cached_gt(&cache, n, || {
                progress.start(&label, n as u64, 0);
                let p =
                    overlap::positives_between(seq, &seqs[j], &params, cfg.overlap_threshold, cfg.gt_radius, &|| {
                        progress.inc(1)
                    });
                progress.finish();
                p
            })?;
            for (p, f) in pos.iter_mut().zip(found) {
                p.extend(f.into_iter().map(|k| k + starts[j]));
            }
        }
        pos.iter_mut().for_each(|p| p.sort_unstable());
        set.positives.extend(pos);
        let pool = if cfg.shared_frame { 0..total } else { starts[i]..starts[i] + n };
        set.sequence.extend(std::iter::repeat_n(pool, n));
        set.position.extend(seq.frames.iter().map(|f| f.position()));
        set.images.extend(images(seq, pre, limits, "images", progress)?);
    }
    Ok(set)
}

/// The batch losses' place set: images and poses of every sequence, grouped as given.
pub(crate) fn place_set(
    cfg: &TrainConfig,
    groups: &[Vec<PathBuf>],
    seqs: &[Sequence],
    pre: &Preprocess,
    limits: &DecodeLimits,
    progress: &dyn Progress,
) -> Result<PlaceSet> {
    let mut frames = Vec::new();
    let mut imgs = Vec::new();
    let mut k = 0;
    for (g, members) in groups.iter().enumerate() {
        for dir in members {
            let seq = &seqs[k];
            let label = format!("images {}", dir.file_name().unwrap_or_default().to_string_lossy());
            imgs.extend(images(seq, pre, limits, &label, progress)?);
            frames.extend(seq.frames.iter().enumerate().map(|(i, f)| (g, k, i, f.position())));
            k += 1;
        }
    }
    let mut set = PlaceSet::new(
        pre.sensor.height,
        pre.sensor.width,
        imgs,
        &frames,
        cfg.pos_radius,
        cfg.neg_radius,
        cfg.positive_gap,
    );
    if cfg.positive_min_distance > 0.0 {
        let far = set.prefer_far_positives(cfg.positive_min_distance);
        progress.line(&format!(
            "{far} of {} anchors have a positive at least {} m away (--positive-min-distance): paired only with those",
            set.anchors.iter().map(Vec::len).sum::<usize>(),
            cfg.positive_min_distance
        ));
    }
    Ok(set)
}

/// --lateral-shift: each place-set frame's scan file and its sensor's left in the map frame.
pub(crate) struct SideViews {
    shift: LateralShift,
    paths: Vec<PathBuf>,
    y_axis: Vec<[f64; 3]>,
}

impl SideViews {
    /// For the frames of `seqs`, in the place set's order; refused when a frame is a range
    /// image (`simulate --scans range-images`): the views are made from point clouds.
    pub(crate) fn new(shift: LateralShift, seqs: &[Sequence]) -> Result<SideViews> {
        let frames = || seqs.iter().flat_map(|s| s.frames.iter());
        if let Some(f) = frames().find(|f| f.path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy"))) {
            return Err(Error::invalid(
                f.path.display().to_string(),
                "a range image: --lateral-shift makes its views from point clouds (simulate with --scans points)",
            ));
        }
        Ok(SideViews {
            shift,
            paths: frames().map(|f| f.path.clone()).collect(),
            y_axis: frames().map(|f| f.y_axis()).collect(),
        })
    }

    /// The network inputs of `frames`, each as seen from its drawn offset (a scan read and
    /// projected again, or the cached image for offset 0), and the positions they are seen from.
    pub(crate) fn views(
        &self,
        p: &PlaceSet,
        frames: &[usize],
        pre: &Preprocess,
        limits: &DecodeLimits,
        rng: &mut Rng,
    ) -> Result<(Vec<f32>, Vec<[f64; 3]>)> {
        let offsets = self.shift.offsets(frames.len(), rng);
        let images = frames
            .par_iter()
            .zip(&offsets)
            .map(|(&f, &dy)| {
                if dy == 0.0 {
                    return Ok(p.inputs(&[f]));
                }
                let path = &self.paths[f];
                let input = path.display().to_string();
                match crate::scan::decode_file(path, limits)? {
                    Decoded::Cloud(mut c) => {
                        super::augment::move_sensor_sideways(&mut c, dy as f32);
                        Ok(pre.image(&input, Decoded::Cloud(c))?.data)
                    }
                    // SideViews::new refused .npy frames, and a .bin decodes to a cloud
                    Decoded::Image(_) => {
                        Err(Error::invalid(&input, "a range image: --lateral-shift makes its views from point clouds"))
                    }
                }
            })
            .collect::<Result<Vec<Vec<f32>>>>()?
            .concat();
        let at = frames
            .iter()
            .zip(&offsets)
            .map(|(&f, &dy)| super::augment::moved_position(p.position[f], self.y_axis[f], dy))
            .collect();
        Ok((images, at))
    }
}
