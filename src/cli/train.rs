//! `overlapd train`: fine-tunes OverlapTransformer on drives in the KITTI layout with the paper's
//! overlap-supervised triplet loss, writing checkpoints every other command loads as weights.

use super::common::PreprocessArgs;
use anyhow::Context;
use overlapd::eval::dataset::{PoseFrame, Sequence};
use overlapd::eval::overlap::{self, Normalization, OverlapParams};
use overlapd::eval::{metrics, report};
use overlapd::index::Index;
use overlapd::model::{Model, Network, Weights, WeightsSpec, Workspace, DESC_DIM};
use overlapd::scan::{DecodeLimits, Decoded, Preprocess};
use overlapd::sim::rng::Rng;
use overlapd::train::{self, schedule, Adam, PlaceSet, Position, TrainSet, Trainer};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Training sequences (KITTI layout: velodyne/, poses.txt, calib.txt). With --loss
    /// batch-hard, a comma-separated value is one group of sequences whose poses share a frame
    /// (the sessions of one simulated city): `--train c1s1,c1s2 c2s1,c2s2`.
    #[arg(long = "train", required = true, num_args = 1..)]
    pub train: Vec<PathBuf>,
    /// A validation sequence: loop-closure Recall@1 after every epoch (with --val-query: the
    /// database of place recognition).
    #[arg(long)]
    pub val: Option<PathBuf>,
    /// Validation across drives: every 10th scan of this sequence queries --val (poses in one
    /// frame); Recall@1 with a true match within --val-distance metres.
    #[arg(long, requires = "val")]
    pub val_query: Option<PathBuf>,
    #[arg(long, default_value_t = 10.0)]
    pub val_distance: f64,
    /// Also validate every this many steps (0: after every epoch only).
    #[arg(long, default_value_t = 0)]
    pub val_every: usize,
    /// triplet: the reference trainer (a query, --positives by overlap, --negatives, its
    /// triplet loss). batch-hard: batches of --batch-places anchors with one positive each (or
    /// more: --place-views), every image an anchor, the hardest positive (within --pos-radius)
    /// against the hardest negative (beyond --neg-radius, or another group) in the batch;
    /// poses, no overlap. multi-similarity: the same batches, every mined pair of the batch
    /// weighed by the multi-similarity loss (Wang et al. 2019; --ms-alpha, --ms-beta, --ms-base,
    /// --ms-epsilon). The options marked batch-hard apply to both batch losses.
    #[arg(long, default_value = "triplet", value_parser = ["triplet", "batch-hard", "multi-similarity"])]
    pub loss: String,
    /// multi-similarity: weight of the positive pairs (alpha). The defaults are GSV-Cities' (Ali-bey
    /// et al. 2022), the constants it found best for place recognition.
    #[arg(long, default_value_t = 1.0)]
    pub ms_alpha: f32,
    /// multi-similarity: weight of the negative pairs (beta).
    #[arg(long, default_value_t = 50.0)]
    pub ms_beta: f32,
    /// multi-similarity: the cosine similarity both terms are measured from (lambda).
    #[arg(long, default_value_t = 0.0)]
    pub ms_base: f32,
    /// multi-similarity: pair mining; a negative counts when its similarity is above the least
    /// similar positive less this, a positive when below the most similar negative plus this.
    #[arg(long, default_value_t = 0.1)]
    pub ms_epsilon: f32,
    /// batch-hard: places per batch (a batch holds --place-views images of each).
    #[arg(long, default_value_t = 16)]
    pub batch_places: usize,
    /// batch-hard: images per place in a batch: its anchor and this many less one of its
    /// positives, distinct (P x K sampling, Hermans et al. 2017; anchors with fewer are passed
    /// over). A batch holds --batch-places x this many images.
    #[arg(long, default_value_t = 2)]
    pub place_views: usize,
    /// batch-hard: frames of a group closer than this (metres) are positives.
    #[arg(long, default_value_t = 7.0)]
    pub pos_radius: f64,
    /// batch-hard: pair each anchor with a revisit of its place: a frame of another sequence of
    /// its group, or at least this many frames away in its own (0: any frame within
    /// --pos-radius but its neighbours). The loss still takes every frame within --pos-radius as
    /// a positive.
    #[arg(long, default_value_t = 0)]
    pub positive_gap: usize,
    /// batch-hard: pair each anchor with a positive at least this many metres away when it has
    /// one (hard positives: the other lane of a street, the far end of --pos-radius); 0: any.
    #[arg(long, default_value_t = 0.0)]
    pub positive_min_distance: f64,
    /// batch-hard: frames of a group farther than this (metres) are negatives.
    #[arg(long, default_value_t = 20.0)]
    pub neg_radius: f64,
    /// batch-hard and multi-similarity: a cross-batch memory (Wang et al. 2020) of the last this
    /// many descriptors (about this / (--batch-places x --place-views) steps), whose rows are
    /// extra negatives, constants of earlier steps (no forward pass, no gradient), related to
    /// the batch by the same radii: batch-hard takes each anchor's hardest negative from its
    /// batch and the memory (see --memory-mining), multi-similarity mines and weighs them with
    /// the batch's (0: none). Not kept in checkpoints: a resumed run fills it again.
    #[arg(long, default_value_t = 0)]
    pub memory: usize,
    /// --memory: the optimizer step from which memory rows are negatives (it fills from the
    /// start); early descriptors change too fast to stand in for fresh ones.
    #[arg(long, default_value_t = 200)]
    pub memory_from: u64,
    /// --memory with batch-hard: which rows may be an anchor's hardest negative: those farther
    /// than its hardest positive (semi-hard, the default), or any (hardest). Both collapsed the
    /// recipe within 10 steps of the memory's first use (the README has the runs). Refused
    /// without --memory and with multi-similarity, which mines its own.
    #[arg(long, value_enum)]
    pub memory_mining: Option<train::MemoryMining>,
    /// batch-hard: the distance its margin is measured in: squared (|x - y|^2, the default) or
    /// euclidean (|x - y|, as Hermans et al. 2017 train; its gradient does not shrink with the
    /// distances, so a network that maps every scan near one point still gets one of full size).
    /// Refused with the other losses (the triplet loss is the reference's, multi-similarity's are
    /// cosine similarities).
    #[arg(long, value_enum)]
    pub distance: Option<train::Distance>,
    /// Initial NetVLAD clusters: from --init as given (none), or k-means over the NetVLAD input
    /// features of 100 training images spread over every --train sequence, as the NetVLAD paper
    /// does (kmeans; the other layers stay as --init has them). Not redone on --resume.
    #[arg(long, default_value = "none", value_parser = ["none", "kmeans"])]
    pub vlad_init: String,
    /// The products' arithmetic, forward and backward: f32 (the reference's, the default), bf16
    /// (bf16 operands, f32 sums, native on AVX512-BF16 and emulated elsewhere, slower than
    /// f32 there; the weights, gradients, Adam and every elementwise step stay f32, as
    /// PyTorch's bf16 autocast trains), or auto (bf16 where this CPU has AVX512-BF16, else
    /// f32). The validation runs in it too. Part of a checkpoint's settings (the one chosen,
    /// under auto): a resumed run keeps it.
    #[arg(long, value_enum, default_value_t = TrainPrecision::F32)]
    pub precision: TrainPrecision,
    /// Linear learning-rate warm-up over this many steps (0: none).
    #[arg(long, default_value_t = 0)]
    pub warmup: usize,
    /// Decay the learning rate to zero by the end of the run (none, linear or cosine): the
    /// planned steps (--epochs x batches per epoch) or, with --max-minutes, that time, whichever
    /// comes first. Under a time budget the schedule follows the clock, so it anneals on a slow
    /// machine and a fast one alike; a resumed run's clock starts again.
    #[arg(long, default_value = "none", value_parser = ["none", "linear", "cosine"])]
    pub lr_decay: String,
    /// --lr-decay: hold the learning rate until this fraction of the run (measured as --lr-decay
    /// measures it), then decay it to zero over the rest (0: decay over the whole run). A
    /// warm-up, a constant rate and a cool-down at the end (Hägele et al., "Scaling Laws and
    /// Compute-Optimal Training Beyond Fixed Training Durations", NeurIPS 2024: a cool-down over
    /// the last 20% of a run matches a cosine schedule over all of it).
    #[arg(long, default_value_t = 0.0)]
    pub lr_decay_from: f64,
    /// Clip the gradient to this global L2 norm (0: no clipping).
    #[arg(long, default_value_t = 0.0)]
    pub clip_grad: f32,
    /// Train on a random subset of this fraction of each image's columns, drawn afresh for every
    /// image of every step (1: whole images). The network is a function of the set of its
    /// columns (per-column encoder, attention without positions, NetVLAD's normalized sums), so
    /// a subsample is a smaller view of the same scan, and a step costs about this fraction of a
    /// whole one (the attention, its square). Validation, eval and serve always see whole images.
    #[arg(long, default_value_t = 1.0)]
    pub keep_columns: f64,
    /// --keep-columns: subsample only until this fraction of the run (its planned steps or, with
    /// --max-minutes, its time, as --lr-decay measures it), then train on whole images (1: the
    /// whole run). FLIP's unmasked tuning: the last steps see what validation, eval and serve see.
    #[arg(long, default_value_t = 1.0)]
    pub keep_columns_until: f64,
    /// batch-hard: train on views of scans from beside where they were taken: each image of a
    /// batch is, with probability --lateral-shift-probability, its point cloud as a sensor moved
    /// sideways by a uniform offset of up to this many metres (left or right, along its own y
    /// axis) sees it, projected again; its position for the loss moves with it (0: scans as
    /// taken). Revisits from another lane are what trained weights miss. Each moved view reads
    /// its scan file again.
    #[arg(long, default_value_t = 0.0)]
    pub lateral_shift: f64,
    /// The share of images --lateral-shift moves.
    #[arg(long, default_value_t = 0.5)]
    pub lateral_shift_probability: f64,
    /// Output directory: epoch-NNN.safetensors, last, train.json, loss.png (and val.png).
    #[arg(long)]
    pub out: PathBuf,
    /// Initial weights: a checkpoint or random:SEED.
    #[arg(long, default_value = "random:7")]
    pub init: String,
    #[command(flatten)]
    pub pre: PreprocessArgs,
    /// Epochs to train (in total, counting those a resumed run already did).
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// At most this many tuples per epoch (0: every usable query); with --loss batch-hard, the
    /// batches per epoch (0: as many as cover the frames once).
    #[arg(long, default_value_t = 0)]
    pub max_tuples: usize,
    /// Learning rate (the reference trainer: 5e-6).
    #[arg(long, default_value_t = 5e-6)]
    pub lr: f64,
    /// Multiply the learning rate by --lr-gamma every this many epochs.
    #[arg(long, default_value_t = 5)]
    pub lr_step: usize,
    #[arg(long, default_value_t = 0.9)]
    pub lr_gamma: f64,
    #[arg(long, default_value_t = 0.9)]
    pub beta1: f64,
    #[arg(long, default_value_t = 0.999)]
    pub beta2: f64,
    #[arg(long, default_value_t = 1e-8)]
    pub eps: f64,
    /// Triplet margin (batch-hard: in the units of --distance, squared distances by default).
    #[arg(long, default_value_t = 0.5)]
    pub margin: f32,
    /// Positives per tuple (overlap above --overlap-threshold).
    #[arg(long, default_value_t = 6)]
    pub positives: usize,
    /// Negatives per tuple (overlap below it).
    #[arg(long, default_value_t = 6)]
    pub negatives: usize,
    /// Seed of the tuple order and draws.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Continue from a checkpoint (DIR/last) exactly where it stopped.
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Overlap above this makes a positive.
    #[arg(long, default_value_t = 0.3)]
    pub overlap_threshold: f64,
    /// Overlap inlier threshold, metres.
    #[arg(long, default_value_t = 1.2)]
    pub tau: f64,
    /// Max range of the overlap projection, metres.
    #[arg(long, default_value_t = 50.0)]
    pub overlap_max_range: f64,
    /// Only frames closer than this (metres) are checked for overlap.
    #[arg(long, default_value_t = 30.0)]
    pub gt_radius: f64,
    /// Frames farther than this (metres) are negatives without an overlap check; frames between
    /// --gt-radius and this are never negatives (their overlap is unknown) [default: 2 x --gt-radius].
    #[arg(long)]
    pub negative_distance: Option<f64>,
    /// The --train sequences' poses are in one frame (sessions of one `overlapd simulate` town,
    /// or drives registered to one map): positives and negatives are drawn from all of them, so a
    /// query's positives include the other drives' scans of its place. Without it, each
    /// sequence's poses are its own and tuples stay within a sequence.
    #[arg(long)]
    pub shared_frame: bool,
    /// Stop after this many minutes of training (a checkpoint and final weights are written,
    /// as at the end of an epoch); 0: no limit.
    #[arg(long, default_value_t = 0.0)]
    pub max_minutes: f64,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

/// One row of train.json's step log.
#[derive(serde::Serialize, serde::Deserialize, Clone)]
struct StepLog {
    epoch: usize,
    tuple: usize,
    loss: f64,
    grad_norm: f64,
    lr: f64,
    /// Seconds since the run (or the resumed part of it) started.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    elapsed_s: Option<f64>,
    /// batch losses: anchors with a loss above zero (batch-hard) or a pair kept by mining
    /// (multi-similarity), of those with a positive and a negative.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    active: Option<(usize, usize)>,
    /// --memory: active anchors whose hardest negative came from the memory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    memory_negatives: Option<usize>,
    /// --keep-columns: the columns each image of the step kept (the width after
    /// --keep-columns-until).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    columns: Option<usize>,
}

/// A validation during an epoch (--val-every).
#[derive(serde::Serialize, serde::Deserialize, Clone)]
struct ValLog {
    step: u64,
    epoch: usize,
    tuple: usize,
    recall_at_1: f64,
    elapsed_s: f64,
}

impl ValLog {
    /// Validates the network as it is now, at `tuple` of `epoch`.
    fn now(v: &Validation, trainer: &Trainer, epoch: usize, tuple: usize, started: Instant) -> ValLog {
        ValLog {
            step: trainer.adam.step,
            epoch,
            tuple,
            recall_at_1: v.recall_at_1(&trainer.net),
            elapsed_s: started.elapsed().as_secs_f64(),
        }
    }

    /// The progress line.
    fn line(&self) -> String {
        format!("step {}: validation Recall@1 {:.4}", self.step, self.recall_at_1)
    }
}

#[derive(serde::Serialize, serde::Deserialize, Clone)]
struct EpochLog {
    epoch: usize,
    mean_loss: f64,
    tuples: usize,
    seconds: f64,
    lr: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    val_recall_at_1: Option<f64>,
}

#[derive(serde::Serialize, serde::Deserialize, Default)]
struct TrainLog {
    settings: serde_json::Value,
    queries: usize,
    skipped_queries: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    val_recall_at_1_initial: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    val: Vec<ValLog>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    vlad_init: Option<train::vlad_init::VladInit>,
    epochs: Vec<EpochLog>,
    steps: Vec<StepLog>,
}

fn overlap_params(a: &Args, pre: &Preprocess) -> OverlapParams {
    OverlapParams {
        sensor: pre.sensor.clone(),
        max_range: a.overlap_max_range,
        tau: a.tau,
        normalization: Normalization::Query,
    }
}

/// Network inputs of every frame of `seq`, back to back.
fn images(seq: &Sequence, pre: &Preprocess, limits: &DecodeLimits, label: &str) -> anyhow::Result<Vec<f32>> {
    let pb = super::common::progress(seq.frames.len() as u64, label);
    let imgs = seq
        .frames
        .par_iter()
        .map(|f| {
            let img = pre.image_from_file(&f.path, limits);
            pb.inc(1);
            img.map(|i| i.data)
        })
        .collect::<overlapd::Result<Vec<_>>>()?;
    pb.finish_and_clear();
    Ok(imgs.concat())
}

/// Loads the training sequences: images and cached overlap positives.
/// The distance beyond which frames are negatives unchecked: `--negative-distance`, by default
/// twice `--gt-radius`, and never inside the radius (where overlap is known).
fn negative_distance(a: &Args) -> f64 {
    a.negative_distance.unwrap_or(2.0 * a.gt_radius).max(a.gt_radius)
}

fn train_set(a: &Args, seqs: &[Sequence], pre: &Preprocess, limits: &DecodeLimits) -> anyhow::Result<TrainSet> {
    let params = overlap_params(a, pre);
    let (h, w) = (pre.sensor.height, pre.sensor.width);
    let mut set = TrainSet {
        h,
        w,
        images: Vec::new(),
        positives: Vec::new(),
        sequence: Vec::new(),
        position: Vec::new(),
        radius: a.gt_radius,
        negative_distance: negative_distance(a),
    };
    let starts: Vec<usize> = seqs.iter().scan(0, |n, s| Some(std::mem::replace(n, *n + s.frames.len()))).collect();
    let total: usize = seqs.iter().map(|s| s.frames.len()).sum();
    let settings = format!(
        "tau{}_max{}_thr{}_r{}_{}",
        a.tau,
        a.overlap_max_range,
        a.overlap_threshold,
        a.gt_radius,
        pre.sensor.describe().replace(':', "_")
    );
    for (i, (dir, seq)) in a.train.iter().zip(seqs).enumerate() {
        let n = seq.frames.len();
        let mut pos = vec![Vec::new(); n];
        // positives within the sequence, then (shared frame) in each other sequence, each
        // cached beside the query sequence; the other sequence is in the key by its path
        let others: Vec<usize> = if a.shared_frame { (0..seqs.len()).collect() } else { vec![i] };
        for j in others {
            let key = match j == i {
                true => format!("positives_{settings}"),
                false => {
                    let other = a.train[j].canonicalize().unwrap_or(a.train[j].clone()).display().to_string();
                    format!("positives_in_{:016x}_{settings}", overlapd::model::weights::fnv1a64(other.as_bytes()))
                }
            };
            let cache = overlapd::eval::cache_path(dir, &a.out, &key);
            let name = |k: usize| a.train[k].file_name().unwrap_or_default().to_string_lossy().into_owned();
            let label = if j == i { "overlap".to_string() } else { format!("overlap {} in {}", name(i), name(j)) };
            let found = overlapd::eval::cached_gt(&cache, n, || {
                let pb = super::common::progress(n as u64, &label);
                let p =
                    overlap::positives_between(seq, &seqs[j], &params, a.overlap_threshold, a.gt_radius, &|| pb.inc(1));
                pb.finish_and_clear();
                p
            })?;
            for (p, f) in pos.iter_mut().zip(found) {
                p.extend(f.into_iter().map(|k| k + starts[j]));
            }
        }
        pos.iter_mut().for_each(|p| p.sort_unstable());
        set.positives.extend(pos);
        let pool = if a.shared_frame { 0..total } else { starts[i]..starts[i] + n };
        set.sequence.extend(std::iter::repeat_n(pool, n));
        set.position.extend(seq.frames.iter().map(|f| f.position()));
        set.images.extend(images(seq, pre, limits, "images")?);
    }
    Ok(set)
}

/// Validation: loop-closure Recall@1 of `net` on a sequence (frames more than 100 back), or
/// place-recognition Recall@1 of every 10th scan of a query sequence against it.
struct Validation {
    images: Vec<f32>,
    /// Loop closure: true loops per frame. Place recognition: true references per query.
    gt: Vec<Vec<usize>>,
    /// Place recognition: the query images (the database is `images`).
    queries: Option<Vec<f32>>,
    h: usize,
    w: usize,
}

impl Validation {
    fn open(a: &Args, dir: &Path, pre: &Preprocess, limits: &DecodeLimits) -> anyhow::Result<Validation> {
        if let Some(qdir) = &a.val_query {
            let db = Sequence::open(dir, PoseFrame::Absolute, None)?;
            let mut q = Sequence::open(qdir, PoseFrame::Absolute, None)?;
            q.frames = q.frames.iter().step_by(10).cloned().collect();
            let gt: Vec<Vec<usize>> = q
                .frames
                .iter()
                .map(|f| {
                    (0..db.frames.len())
                        .filter(|&j| {
                            overlapd::eval::dataset::planar_distance(f.position(), db.frames[j].position())
                                < a.val_distance
                        })
                        .collect()
                })
                .collect();
            anyhow::ensure!(
                gt.iter().any(|g| !g.is_empty()),
                "--val-query {}: no query scan is within {} m of a --val scan, so Recall@1 is undefined",
                qdir.display(),
                a.val_distance
            );
            return Ok(Validation {
                images: images(&db, pre, limits, "val images")?,
                queries: Some(images(&q, pre, limits, "val queries")?),
                gt,
                h: pre.sensor.height,
                w: pre.sensor.width,
            });
        }
        let seq = Sequence::open(dir, PoseFrame::FirstFrame, None)?;
        let params = overlap_params(a, pre);
        let n = seq.frames.len();
        let key = overlapd::eval::loop_gt_key(&params, a.overlap_threshold, 100, a.gt_radius);
        let cache = overlapd::eval::cache_path(dir, &a.out, &key);
        let gt = overlapd::eval::cached_gt(&cache, n, || {
            let pb = super::common::progress(n as u64, "val overlap");
            let g = overlap::loop_ground_truth(&seq, &params, 100, a.overlap_threshold, a.gt_radius, &|| pb.inc(1));
            pb.finish_and_clear();
            g
        })?;
        anyhow::ensure!(
            gt.iter().any(|g| !g.is_empty()),
            "--val {}: no frame revisits a place more than 100 frames back, so Recall@1 is undefined",
            dir.display()
        );
        Ok(Validation {
            images: images(&seq, pre, limits, "val images")?,
            queries: None,
            gt,
            h: pre.sensor.height,
            w: pre.sensor.width,
        })
    }

    fn describe(&self, net: &Network, images: &[f32]) -> Vec<f32> {
        let s = self.h * self.w;
        let n = images.len() / s;
        let mut ws = Workspace::default();
        let mut desc = vec![0f32; n * DESC_DIM];
        for start in (0..n).step_by(16) {
            let b = 16.min(n - start);
            net.forward(
                &images[start * s..(start + b) * s],
                b,
                self.h,
                self.w,
                &mut desc[start * DESC_DIM..(start + b) * DESC_DIM],
                &mut ws,
                None,
            );
        }
        desc
    }

    fn recall_at_1(&self, net: &Network) -> f64 {
        let index = Index::from_rows(self.describe(net, &self.images));
        match &self.queries {
            Some(q) => {
                let qd = self.describe(net, q);
                let hits = index.search_batch(&qd, 1, &overlapd::index::Filter::all());
                let cands: Vec<metrics::Candidates> =
                    hits.into_iter().map(|h| h.into_iter().map(|h| (h.row, h.dist2)).collect()).collect();
                metrics::place_recognition(index.len(), &self.gt, &cands, 1).recall_at_1
            }
            None => {
                let cands = overlapd::eval::loop_candidates(&index, 100, 1);
                metrics::loop_closure(index.len(), &self.gt, &cands, 1).recall_at_1
            }
        }
    }
}

/// Splits the --train values: each value is a group, its comma-separated parts the sequences.
fn train_groups(a: &Args) -> anyhow::Result<Vec<Vec<PathBuf>>> {
    let groups: Vec<Vec<PathBuf>> = a
        .train
        .iter()
        .map(|v| v.to_string_lossy().split(',').filter(|p| !p.is_empty()).map(PathBuf::from).collect())
        .collect();
    if a.loss == "triplet" && groups.iter().any(|g| g.len() > 1) {
        anyhow::bail!(
            "--train {}: comma-separated groups are for --loss batch-hard or multi-similarity; the triplet loss \
             takes sequences one per value (with --shared-frame when their poses share a frame)",
            a.train.iter().find(|v| v.to_string_lossy().contains(',')).unwrap().display()
        );
    }
    let mut seen = std::collections::BTreeMap::new();
    for d in groups.iter().flatten() {
        let c = d.canonicalize().unwrap_or(d.clone());
        if let Some(first) = seen.insert(c, d) {
            anyhow::bail!(
                "--train {} and {} are one sequence; its scans would be their own positives",
                first.display(),
                d.display()
            );
        }
    }
    Ok(groups)
}

/// --lateral-shift: each place-set frame's scan file and its sensor's left in the map frame.
struct SideViews {
    shift: train::LateralShift,
    paths: Vec<PathBuf>,
    y_axis: Vec<[f64; 3]>,
}

impl SideViews {
    /// For the frames of `seqs`, in the place set's order; refused when a frame is a range
    /// image (`simulate --scans range-images`): the views are made from point clouds.
    fn new(shift: train::LateralShift, seqs: &[Sequence]) -> anyhow::Result<SideViews> {
        let frames = || seqs.iter().flat_map(|s| s.frames.iter());
        if let Some(f) = frames().find(|f| f.path.extension().is_some_and(|e| e.eq_ignore_ascii_case("npy"))) {
            anyhow::bail!(
                "{}: a range image: --lateral-shift makes its views from point clouds (simulate with --scans points)",
                f.path.display()
            );
        }
        Ok(SideViews {
            shift,
            paths: frames().map(|f| f.path.clone()).collect(),
            y_axis: frames().map(|f| f.y_axis()).collect(),
        })
    }

    /// The network inputs of `frames`, each as seen from its drawn offset (a scan read and
    /// projected again, or the cached image for offset 0), and the positions they are seen from.
    fn views(
        &self,
        p: &PlaceSet,
        frames: &[usize],
        pre: &Preprocess,
        limits: &DecodeLimits,
        rng: &mut Rng,
    ) -> anyhow::Result<(Vec<f32>, Vec<[f64; 3]>)> {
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
                match overlapd::scan::decode_file(path, limits)? {
                    Decoded::Cloud(mut c) => {
                        train::augment::move_sensor_sideways(&mut c, dy as f32);
                        Ok(pre.image(&input, Decoded::Cloud(c))?.data)
                    }
                    // SideViews::new refused .npy frames, and a .bin decodes to a cloud
                    Decoded::Image(_) => Err(overlapd::Error::invalid(
                        &input,
                        "a range image: --lateral-shift makes its views from point clouds".to_string(),
                    )),
                }
            })
            .collect::<overlapd::Result<Vec<Vec<f32>>>>()?
            .concat();
        let at = frames
            .iter()
            .zip(&offsets)
            .map(|(&f, &dy)| train::augment::moved_position(p.position[f], self.y_axis[f], dy))
            .collect();
        Ok((images, at))
    }
}

/// The batch-hard place set: images and poses of every sequence, grouped as given.
fn place_set(
    a: &Args,
    groups: &[Vec<PathBuf>],
    seqs: &[Sequence],
    pre: &Preprocess,
    limits: &DecodeLimits,
) -> anyhow::Result<PlaceSet> {
    let mut frames = Vec::new();
    let mut imgs = Vec::new();
    let mut k = 0;
    for (g, members) in groups.iter().enumerate() {
        for dir in members {
            let seq = &seqs[k];
            let label = format!("images {}", dir.file_name().unwrap_or_default().to_string_lossy());
            imgs.extend(images(seq, pre, limits, &label)?);
            frames.extend(seq.frames.iter().enumerate().map(|(i, f)| (g, k, i, f.position())));
            k += 1;
        }
    }
    let mut set =
        PlaceSet::new(pre.sensor.height, pre.sensor.width, imgs, &frames, a.pos_radius, a.neg_radius, a.positive_gap);
    if a.positive_min_distance > 0.0 {
        let far = set.prefer_far_positives(a.positive_min_distance);
        eprintln!(
            "{far} of {} anchors have a positive at least {} m away (--positive-min-distance): paired only with those",
            set.anchors.iter().map(Vec::len).sum::<usize>(),
            a.positive_min_distance
        );
    }
    Ok(set)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    super::common::init_threads(a.threads);
    train::keep_freed_memory();
    let pre = a.pre.preprocess()?;
    let limits = a.pre.limits();
    anyhow::ensure!(a.positives >= 1 && a.negatives >= 1, "--positives and --negatives must be at least 1");
    anyhow::ensure!(a.lr > 0.0 && a.lr.is_finite(), "--lr must be a positive number, got {}", a.lr);
    anyhow::ensure!(a.lr_step >= 1, "--lr-step must be at least 1");
    // batch-hard and multi-similarity: batches of places from poses (no overlap ground truth)
    let batch_hard = a.loss != "triplet";
    let ms = (a.loss == "multi-similarity").then_some(train::MultiSimilarity {
        alpha: a.ms_alpha,
        beta: a.ms_beta,
        base: a.ms_base,
        epsilon: a.ms_epsilon,
    });
    if let Some(m) = ms {
        anyhow::ensure!(
            m.alpha > 0.0 && m.beta > 0.0 && m.epsilon >= 0.0 && m.base.is_finite(),
            "--ms-alpha ({}) and --ms-beta ({}) must be positive, --ms-epsilon ({}) at least 0",
            m.alpha,
            m.beta,
            m.epsilon
        );
    }
    if batch_hard {
        anyhow::ensure!(
            a.positive_min_distance >= 0.0 && a.positive_min_distance < a.pos_radius,
            "--positive-min-distance ({}) must be at least 0 and below --pos-radius ({})",
            a.positive_min_distance,
            a.pos_radius
        );
        anyhow::ensure!(a.batch_places >= 2, "--batch-places must be at least 2, got {}", a.batch_places);
        anyhow::ensure!(
            a.place_views >= 2,
            "--place-views must be at least 2 (an anchor and a positive), got {}",
            a.place_views
        );
        anyhow::ensure!(
            a.pos_radius > 0.0 && a.neg_radius >= a.pos_radius,
            "--pos-radius ({}) must be positive and at most --neg-radius ({})",
            a.pos_radius,
            a.neg_radius
        );
    }
    anyhow::ensure!(a.clip_grad >= 0.0 && a.clip_grad.is_finite(), "--clip-grad must be 0 or a positive norm");
    anyhow::ensure!(
        (0.0..1.0).contains(&a.lr_decay_from),
        "--lr-decay-from must be a fraction of the run in [0, 1), got {}",
        a.lr_decay_from
    );
    anyhow::ensure!(
        a.lr_decay_from == 0.0 || a.lr_decay != "none",
        "--lr-decay-from {} is where --lr-decay starts, and --lr-decay is none: give --lr-decay linear or cosine",
        a.lr_decay_from
    );
    anyhow::ensure!(
        a.keep_columns > 0.0 && a.keep_columns <= 1.0,
        "--keep-columns must be a fraction of the columns in (0, 1], got {}",
        a.keep_columns
    );
    let keep = ((a.keep_columns * pre.sensor.width as f64).round() as usize).clamp(1, pre.sensor.width);
    anyhow::ensure!(
        a.keep_columns_until > 0.0 && a.keep_columns_until <= 1.0,
        "--keep-columns-until must be a fraction of the run in (0, 1], got {}",
        a.keep_columns_until
    );
    anyhow::ensure!(
        a.lateral_shift >= 0.0 && a.lateral_shift.is_finite(),
        "--lateral-shift must be 0 or a distance in metres, got {}",
        a.lateral_shift
    );
    anyhow::ensure!(
        a.lateral_shift_probability > 0.0 && a.lateral_shift_probability <= 1.0,
        "--lateral-shift-probability must be in (0, 1], got {}",
        a.lateral_shift_probability
    );
    let lateral = (a.lateral_shift > 0.0)
        .then_some(train::LateralShift { max: a.lateral_shift, probability: a.lateral_shift_probability });
    anyhow::ensure!(
        lateral.is_none() || batch_hard,
        "--lateral-shift is for --loss batch-hard or multi-similarity (the triplet loss's overlap ground truth \
         is of the scans as taken)"
    );
    anyhow::ensure!(
        a.memory == 0 || batch_hard,
        "--memory is for --loss batch-hard or multi-similarity (the triplet loss's tuples come from the overlap \
         ground truth, not from a batch of places)"
    );
    if let Some(m) = a.memory_mining {
        let m = value_name(m);
        anyhow::ensure!(
            a.memory > 0 && a.loss == "batch-hard",
            "--memory-mining {m} chooses batch-hard's memory negatives: give it with --loss batch-hard and \
             --memory N (multi-similarity mines the memory's rows with the batch's)"
        );
    }
    let mining = a.memory_mining.unwrap_or(train::MemoryMining::SemiHard);
    if let Some(d) = a.distance {
        let d = value_name(d);
        anyhow::ensure!(
            a.loss == "batch-hard",
            "--distance {d} is batch-hard's: give it with --loss batch-hard (the triplet loss is the reference \
             trainer's, squared; multi-similarity's are cosine similarities)"
        );
    }
    let distance = a.distance.unwrap_or(train::Distance::Squared);
    // everything that can be checked before any work
    let groups = train_groups(&a)?;
    let seqs: Vec<Sequence> = groups
        .iter()
        .flatten()
        .map(|d| {
            let frame = if a.shared_frame || batch_hard { PoseFrame::Absolute } else { PoseFrame::FirstFrame };
            let s = Sequence::open(d, frame, None)?;
            anyhow::ensure!(!s.frames.is_empty(), "--train {}: no scans in velodyne/", d.display());
            Ok(s)
        })
        .collect::<anyhow::Result<_>>()?;
    if let Some(v) = &a.val {
        Sequence::open(v, PoseFrame::FirstFrame, None)?;
    }
    if let Some(v) = &a.val_query {
        Sequence::open(v, PoseFrame::Absolute, None)?;
    }
    let mut settings = serde_json::json!({
        "train": a.train.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "sensor": pre.sensor.describe(), "max_range": pre.max_range, "png8": pre.png8,
        "seed": a.seed, "positives": a.positives, "negatives": a.negatives, "margin": a.margin,
        "lr": a.lr, "lr_step": a.lr_step, "lr_gamma": a.lr_gamma,
        "overlap_threshold": a.overlap_threshold, "tau": a.tau, "gt_radius": a.gt_radius,
        "negative_distance": negative_distance(&a),
    });
    // only when set, so that checkpoints written before the flag existed still resume
    if a.shared_frame {
        settings["shared_frame"] = true.into();
    }
    if batch_hard {
        let o = settings.as_object_mut().unwrap();
        o.insert(
            "train".into(),
            groups
                .iter()
                .map(|g| g.iter().map(|p| p.display().to_string()).collect::<Vec<_>>())
                .collect::<Vec<_>>()
                .into(),
        );
        for k in ["positives", "negatives", "overlap_threshold", "tau", "gt_radius", "negative_distance"] {
            o.remove(k);
        }
        o.insert("loss".into(), a.loss.clone().into());
        if let Some(m) = ms {
            o.remove("margin");
            o.insert(
                "multi_similarity".into(),
                serde_json::json!({"alpha": m.alpha, "beta": m.beta, "base": m.base, "epsilon": m.epsilon}),
            );
        }
        o.insert("batch_places".into(), a.batch_places.into());
        o.insert("pos_radius".into(), a.pos_radius.into());
        o.insert("neg_radius".into(), a.neg_radius.into());
        if a.positive_gap > 0 {
            o.insert("positive_gap".into(), a.positive_gap.into());
        }
        if a.positive_min_distance > 0.0 {
            o.insert("positive_min_distance".into(), a.positive_min_distance.into());
        }
        if a.place_views != 2 {
            o.insert("place_views".into(), a.place_views.into());
        }
        if let Some(l) = lateral {
            o.insert("lateral_shift".into(), serde_json::json!({"max": l.max, "probability": l.probability}));
        }
        if a.memory > 0 {
            o.insert("memory".into(), serde_json::json!({"size": a.memory, "from_step": a.memory_from}));
            if ms.is_none() {
                o["memory"]["mining"] = value_name(mining).into();
            }
        }
        // only when not the default, so that earlier checkpoints resume unchanged
        if distance != train::Distance::Squared {
            o.insert("distance".into(), value_name(distance).into());
        }
    }
    // schedule settings, recorded only when used (older checkpoints resume unchanged)
    if a.warmup > 0 {
        settings["warmup"] = a.warmup.into();
    }
    if a.clip_grad > 0.0 {
        settings["clip_grad"] = (a.clip_grad as f64).into();
    }
    if a.lr_decay != "none" {
        settings["lr_decay"] = a.lr_decay.clone().into();
    }
    if a.lr_decay_from > 0.0 {
        settings["lr_decay_from"] = a.lr_decay_from.into();
    }
    if a.vlad_init != "none" {
        settings["vlad_init"] = a.vlad_init.clone().into();
    }
    let precision = a.precision.resolve();
    if a.precision == TrainPrecision::Auto {
        eprintln!("--precision auto: training in {precision} on this CPU");
    }
    // only when not f32, so that earlier checkpoints resume unchanged
    if precision != overlapd::model::Precision::F32 {
        if let Some(warning) = precision.emulation_warning() {
            eprintln!("--precision {precision}: {warning}");
        }
        settings["precision"] = precision.name().into();
    }
    // the columns a step sees are part of the draws: a resumed run keeps them
    if keep < pre.sensor.width {
        settings["keep_columns"] = keep.into();
        if a.keep_columns_until < 1.0 {
            settings["keep_columns_until"] = a.keep_columns_until.into();
        }
    }
    let (mut trainer, mut pos) = match &a.resume {
        Some(p) => {
            let (t, pos) = train::load_checkpoint(p)?;
            let mut old = pos.settings.clone();
            let mut new = settings.clone();
            // the schedule may change on resume; the data and tuple draws may not
            for k in ["lr", "lr_step", "lr_gamma", "warmup", "clip_grad", "lr_decay", "lr_decay_from"] {
                old.as_object_mut().map(|o| o.remove(k));
                new.as_object_mut().map(|o| o.remove(k));
            }
            anyhow::ensure!(
                old == new,
                "--resume {}: it was trained with other settings\n  then: {old}\n  now:  {new}",
                p.display()
            );
            (t, pos)
        }
        None => {
            let spec = WeightsSpec::parse(&a.init)?;
            let want = overlapd::model::Variant::for_sensor(&pre.sensor);
            let weights = Weights::load(&spec, want)?;
            anyhow::ensure!(
                weights.variant == want,
                "--init {}: {} weights, but --sensor {} has {} rows, which the {} network takes; \
                 give weights trained for this sensor, or random:SEED",
                a.init,
                weights.variant.name(),
                a.pre.sensor,
                pre.sensor.height,
                want.name()
            );
            // the model builder refuses a sensor the weights' encoder cannot take
            Model::from_weights(&weights, pre.clone())
                .with_context(|| format!("--init {} with --sensor {}", a.init, a.pre.sensor))?;
            let net = Network::new(&weights);
            let adam = Adam::new(&net, a.lr, a.beta1, a.beta2, a.eps);
            (Trainer::new(net, adam), Position { epoch: 0, tuple: 0, settings: settings.clone() })
        }
    };
    trainer.net.precision = precision;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let log_path = a.out.join("train.json");
    let mut log: TrainLog = match &a.resume {
        Some(_) => {
            std::fs::read_to_string(&log_path).ok().and_then(|t| serde_json::from_str(&t).ok()).unwrap_or_default()
        }
        None => TrainLog::default(),
    };
    log.settings = settings.clone();
    // drop log rows past the checkpoint (a run stopped after its last checkpoint)
    log.steps.retain(|s| (s.epoch, s.tuple) < (pos.epoch, pos.tuple));
    log.epochs.retain(|e| e.epoch < pos.epoch);

    // the reference tuples (overlap ground truth), or the batch-hard place set (poses)
    // PlaceSet::new pairs only revisits above a gap of 2 (the neighbour frames are always excluded)
    let revisits_only = a.positive_gap > 2;
    let (set, places, queries) = if batch_hard {
        let p = place_set(&a, &groups, &seqs, &pre, &limits)?;
        let anchors: usize = p.anchors.iter().map(Vec::len).sum();
        anyhow::ensure!(
            anchors > 0,
            "no usable anchors: none of the {} frames has another frame of its group within --pos-radius {} m \
             (its neighbour frames aside{}); denser frames, revisits, or sessions of one city in one group",
            p.len(),
            a.pos_radius,
            if revisits_only {
                format!(", and frames fewer than --positive-gap {} away", a.positive_gap)
            } else {
                String::new()
            }
        );
        log.queries = anchors;
        log.skipped_queries = p.len() - anchors;
        eprintln!(
            "{} frames in {} groups, {} anchors ({} without a {} within {} m)",
            p.len(),
            groups.len(),
            anchors,
            log.skipped_queries,
            if revisits_only { "revisit" } else { "positive" },
            a.pos_radius
        );
        (None, Some(p), Vec::new())
    } else {
        let set = train_set(&a, &seqs, &pre, &limits)?;
        let queries = set.usable_queries(a.positives, a.negatives);
        log.queries = queries.len();
        log.skipped_queries = set.len() - queries.len();
        anyhow::ensure!(
            !queries.is_empty(),
            "no usable tuples: none of the {} frames has {} positives (overlap > {}) and {} negatives \
             (within --gt-radius with low overlap, or beyond --negative-distance); denser frames, more or \
             longer sequences, or fewer --positives / --negatives",
            set.len(),
            a.positives,
            a.overlap_threshold,
            a.negatives
        );
        tracing::info!(queries = queries.len(), skipped = log.skipped_queries, "training tuples");
        eprintln!(
            "{} frames, {} usable queries ({} skipped: fewer than {} positives)",
            set.len(),
            queries.len(),
            log.skipped_queries,
            a.positives
        );
        (Some(set), None, queries)
    };
    if a.vlad_init == "kmeans" && a.resume.is_none() {
        const IMAGES: usize = 100;
        let n = set.as_ref().map_or_else(|| places.as_ref().map_or(0, PlaceSet::len), TrainSet::len);
        let m = IMAGES.min(n);
        // evenly spaced over all frames, so every sequence contributes
        let picks: Vec<usize> = (0..m).map(|i| i * n / m).collect();
        let imgs = match (&set, &places) {
            (Some(s), _) => s.batch(&picks),
            (None, Some(p)) => p.inputs(&picks),
            (None, None) => unreachable!("one kind of training data"),
        };
        let t = Instant::now();
        let (h, w) = (pre.sensor.height, pre.sensor.width);
        let info =
            train::vlad_init::kmeans_init(&mut trainer.net, &imgs, m, h, w, a.seed).context("--vlad-init kmeans")?;
        eprintln!(
            "NetVLAD clusters from k-means over {} features of {} images: {} rounds, alpha {:.1}, {:.1} s",
            info.features,
            info.images,
            info.iterations,
            info.alpha,
            t.elapsed().as_secs_f64()
        );
        log.vlad_init = Some(info);
    }
    let side = lateral.map(|l| SideViews::new(l, &seqs)).transpose()?;
    // --memory: descriptors of earlier batches, each with its frame and where it was seen from
    let mut memory = train::Memory::<(usize, [f64; 3])>::new(if batch_hard { a.memory } else { 0 });
    let bh = train::BatchHard { margin: a.margin, distance, mining };
    let val = a.val.as_ref().map(|d| Validation::open(&a, d, &pre, &limits)).transpose()?;
    if let (Some(v), None) = (&val, log.val_recall_at_1_initial) {
        let r = v.recall_at_1(&trainer.net);
        log.val_recall_at_1_initial = Some(r);
        eprintln!("validation Recall@1 before training: {r:.4}");
    }

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)).context("installing the Ctrl-C handler")?;
    }
    let last = a.out.join("last");
    let per_epoch = match &places {
        Some(p) => match a.max_tuples {
            0 => p.len().div_ceil(a.place_views * a.batch_places),
            n => n,
        },
        None if a.max_tuples > 0 => a.max_tuples.min(queries.len()),
        None => queries.len(),
    };
    let (h, w) = (pre.sensor.height, pre.sensor.width);
    let clip = (a.clip_grad > 0.0).then_some(a.clip_grad);
    let decay = schedule::Decay::parse(&a.lr_decay).expect("clap checks --lr-decay");
    let planned_steps = (a.epochs * per_epoch) as u64;
    let started = Instant::now();
    while pos.epoch < a.epochs {
        let epoch = pos.epoch;
        let lr = a.lr * a.lr_gamma.powi((epoch / a.lr_step) as i32);
        let order = set.as_ref().map(|s| s.epoch_order(&queries, a.seed, epoch)).unwrap_or_default();
        let pb = super::common::progress(per_epoch as u64, &format!("epoch {}", epoch + 1));
        pb.set_position(pos.tuple as u64);
        let t0 = Instant::now();
        let mut out_of_time = false;
        while pos.tuple < per_epoch {
            if a.max_minutes > 0.0 && started.elapsed().as_secs_f64() > a.max_minutes * 60.0 {
                out_of_time = true;
                break;
            }
            if stop.load(Ordering::SeqCst) {
                pb.finish_and_clear();
                train::save_checkpoint(&last, &trainer, &pos)?;
                write_log(&a.out, &log)?;
                eprintln!(
                    "interrupted: checkpoint at epoch {} tuple {} in {}; continue with --resume {}",
                    epoch + 1,
                    pos.tuple,
                    last.display(),
                    last.display()
                );
                // the conventional status of a run stopped by SIGINT
                std::process::exit(130);
            }
            // linear warm-up over the first --warmup optimizer steps, then --lr-decay (from
            // --lr-decay-from of the run on)
            let progress = schedule::progress(
                trainer.adam.step,
                planned_steps,
                started.elapsed().as_secs_f64(),
                (a.max_minutes > 0.0).then_some(a.max_minutes * 60.0),
            );
            let in_decay = schedule::decay_progress(progress, a.lr_decay_from);
            let step_lr = schedule::learning_rate(lr, trainer.adam.step, a.warmup, decay, in_decay);
            trainer.adam.lr = step_lr;
            // whole images, or each reduced to `keep` random columns (deterministic per step)
            let columns = if progress < a.keep_columns_until { keep } else { w };
            let inputs = |images: Vec<f32>, b: usize| -> (Vec<f32>, usize) {
                if columns == w {
                    return (images, w);
                }
                let mut rng = Rng::new(a.seed, &[0x636f_6c75_6d6e, epoch as u64, pos.tuple as u64]);
                (train::data::keep_columns(&images, b, h, w, keep, &mut rng), keep)
            };
            let (s, batch) = match (&set, &places) {
                (Some(set), _) => {
                    let tuple = set.tuple(order[pos.tuple], a.positives, a.negatives, a.seed, epoch, pos.tuple);
                    let b = 1 + a.positives + a.negatives;
                    let (kp, kn, m) = (a.positives, a.negatives, a.margin);
                    let (images, w) = inputs(set.batch(&tuple), b);
                    (trainer.step_with(&images, b, h, w, clip, |d| train::triplet_loss(d, kp, kn, m)), None)
                }
                (None, Some(p)) => {
                    let frames = p.batch_views(a.batch_places, a.place_views, a.seed, epoch, pos.tuple);
                    let mut stats = None;
                    // the images and where they are seen from: the scans as taken, or with
                    // --lateral-shift views from beside them
                    let (raw, at) = match &side {
                        Some(sv) => {
                            let mut rng = Rng::new(a.seed, &[0x006c_6174_6572_616c, epoch as u64, pos.tuple as u64]);
                            sv.views(p, &frames, &pre, &limits, &mut rng)?
                        }
                        None => (p.inputs(&frames), frames.iter().map(|&f| p.position[f]).collect()),
                    };
                    let (images, w) = inputs(raw, frames.len());
                    let rel = |i: usize, j: usize| p.relation_at(frames[i], at[i], frames[j], at[j]);
                    // the memory's rows are negatives from --memory-from on
                    let rows: &[f32] = if trainer.adam.step >= a.memory_from { memory.descriptors() } else { &[] };
                    let mrel = |i: usize, k: usize| {
                        let (f, pos) = *memory.key(k);
                        p.relation_at(frames[i], at[i], f, pos)
                    };
                    let s = trainer.step_with(&images, frames.len(), h, w, clip, |d| {
                        let (bh, g) = match ms {
                            Some(ms) => train::multi_similarity_loss_with_memory(d, frames.len(), rel, rows, mrel, ms),
                            None => train::batch_hard_loss_with_memory(d, frames.len(), rel, rows, mrel, bh),
                        };
                        stats = Some(bh);
                        (bh.loss, g)
                    });
                    if a.memory > 0 {
                        let keys: Vec<(usize, [f64; 3])> = frames.iter().copied().zip(at.iter().copied()).collect();
                        memory.push(trainer.descriptors(), &keys);
                    }
                    (s, stats.map(|b| ((b.active, b.anchors), b.memory_negatives)))
                }
                (None, None) => unreachable!("one kind of training data"),
            };
            log.steps.push(StepLog {
                epoch,
                tuple: pos.tuple,
                loss: s.loss as f64,
                grad_norm: s.grad_norm as f64,
                lr: step_lr,
                elapsed_s: Some(started.elapsed().as_secs_f64()),
                active: batch.map(|b| b.0),
                memory_negatives: batch.filter(|_| a.memory > 0).map(|b| b.1),
                columns: (keep < w).then_some(columns),
            });
            pos.tuple += 1;
            let recent = &log.steps[log.steps.len().saturating_sub(50)..];
            pb.set_message(format!(
                "epoch {} loss {:.4}",
                epoch + 1,
                recent.iter().map(|s| s.loss).sum::<f64>() / recent.len() as f64
            ));
            pb.inc(1);
            if let Some(v) = val.as_ref().filter(|_| a.val_every > 0 && trainer.adam.step % a.val_every as u64 == 0) {
                let row = ValLog::now(v, &trainer, epoch, pos.tuple, started);
                // above the bar on a terminal; in a log (no terminal, so no bar) as a line of its own
                if pb.is_hidden() {
                    eprintln!("{}", row.line());
                } else {
                    pb.println(row.line());
                }
                log.val.push(row);
                // a checkpoint at every validation, so the best one can be kept
                let weights = trainer.net.to_weights("train", false);
                weights.save_safetensors(&a.out.join(format!("step-{:06}.safetensors", trainer.adam.step)))?;
                train::save_checkpoint(&last, &trainer, &pos)?;
                write_log(&a.out, &log)?;
            }
        }
        pb.finish_and_clear();
        if out_of_time {
            // the last weights are validated too (with --lr-decay they are the most annealed), so
            // a recipe choosing the best validated checkpoint can choose them
            if let Some(v) = val.as_ref().filter(|_| log.val.last().is_none_or(|l| l.step != trainer.adam.step)) {
                let row = ValLog::now(v, &trainer, epoch, pos.tuple, started);
                eprintln!("{}", row.line());
                log.val.push(row);
            }
            let weights = trainer.net.to_weights("train", false);
            let path = a.out.join(format!("step-{:06}.safetensors", trainer.adam.step));
            weights.save_safetensors(&path)?;
            train::save_checkpoint(&last, &trainer, &pos)?;
            write_log(&a.out, &log)?;
            eprintln!(
                "--max-minutes {} reached at epoch {} tuple {} (step {}): weights in {}, resumable from {}",
                a.max_minutes,
                epoch + 1,
                pos.tuple,
                trainer.adam.step,
                path.display(),
                last.display()
            );
            return Ok(());
        }
        let losses: Vec<f64> = log.steps.iter().filter(|s| s.epoch == epoch).map(|s| s.loss).collect();
        let mean_loss = losses.iter().sum::<f64>() / losses.len().max(1) as f64;
        let val_recall_at_1 = val.as_ref().map(|v| v.recall_at_1(&trainer.net));
        let e = EpochLog {
            epoch,
            mean_loss,
            tuples: losses.len(),
            seconds: t0.elapsed().as_secs_f64(),
            lr,
            val_recall_at_1,
        };
        eprintln!(
            "epoch {:>3}: mean loss {:.4} over {} tuples in {:.0} s{}",
            epoch + 1,
            mean_loss,
            e.tuples,
            e.seconds,
            val_recall_at_1.map(|r| format!(", validation Recall@1 {r:.4}")).unwrap_or_default()
        );
        log.epochs.push(e);
        pos = Position { epoch: epoch + 1, tuple: 0, settings: settings.clone() };
        let weights = trainer.net.to_weights("train", false);
        weights.save_safetensors(&a.out.join(format!("epoch-{:03}.safetensors", epoch + 1)))?;
        train::save_checkpoint(&last, &trainer, &pos)?;
        write_log(&a.out, &log)?;
    }
    println!("trained {} epochs; weights in {}", pos.epoch, last.display());
    Ok(())
}

fn write_log(out: &Path, log: &TrainLog) -> anyhow::Result<()> {
    let p = out.join("train.json");
    std::fs::write(&p, serde_json::to_vec_pretty(log)?).with_context(|| format!("writing {}", p.display()))?;
    let steps: Vec<f64> = log.steps.iter().map(|s| s.loss).collect();
    let mut means = Vec::new();
    let mut i = 0;
    for e in &log.epochs {
        i += e.tuples;
        means.push((i.saturating_sub(e.tuples / 2), e.mean_loss));
    }
    report::plot_loss(&out.join("loss.png"), &steps, &means)?;
    // Recall@1 against steps: before training, at each --val-every, after each epoch
    let mut points: Vec<(u64, f64)> = log.val_recall_at_1_initial.map(|r| (0, r)).into_iter().collect();
    points.extend(log.val.iter().map(|v| (v.step, v.recall_at_1)));
    let mut step = 0;
    for e in &log.epochs {
        step += e.tuples as u64;
        if let Some(r) = e.val_recall_at_1 {
            points.push((step, r));
        }
    }
    points.sort_by_key(|p| p.0);
    points.dedup_by_key(|p| p.0);
    if points.len() >= 2 {
        report::plot_validation(&out.join("val.png"), &points)?;
    }
    Ok(())
}

/// `--precision`: the model's precisions, or the fastest one this CPU has.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TrainPrecision {
    /// f32 operands and sums (faer): the reference's arithmetic, and every parity test's
    F32,
    /// bf16 operands, f32 sums (native on AVX512-BF16, emulated elsewhere), as PyTorch's bf16
    /// autocast computes its products; everything else (softmax, LayerNorm, the normalizations,
    /// NetVLAD's last product) in f32
    Bf16,
    /// bf16 where this CPU has AVX512-BF16 (and AVX512F, BW, DQ), f32 elsewhere
    Auto,
}

impl TrainPrecision {
    fn resolve(self) -> overlapd::model::Precision {
        use overlapd::model::Precision;
        match self {
            TrainPrecision::F32 => Precision::F32,
            TrainPrecision::Bf16 => Precision::Bf16,
            TrainPrecision::Auto => Precision::fastest(),
        }
    }
}

/// An option value's name on the command line, which is also how `train.json` records it.
fn value_name(v: impl clap::ValueEnum) -> String {
    v.to_possible_value().expect("no skipped values").get_name().to_owned()
}
