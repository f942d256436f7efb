//! `overlapd train`: flags (or a recipe file) into the trainer's configuration, progress bars
//! and messages around `overlapd::train::train`, which runs the loop.

use super::common::PreprocessArgs;
use anyhow::Context;
use overlapd::train::config::TrainConfig;
use overlapd::train::recipe::{self, Loaded};
use overlapd::train::{self, Data, Ending, Progress};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

/// The trainer's defaults, which the flags' are.
fn d() -> TrainConfig {
    TrainConfig::default()
}

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Training sequences (KITTI layout: velodyne/, poses.txt, calib.txt). With --loss
    /// batch-hard, a comma-separated value is one group of sequences whose poses share a frame
    /// (the sessions of one simulated city): `--train c1s1,c1s2 c2s1,c2s2`.
    #[arg(long = "train", required_unless_present = "recipe", num_args = 1..)]
    pub train: Vec<PathBuf>,
    /// Run a recipe file end to end instead (models/*.toml: the cities it simulates into
    /// OUT/data, the validation city, the budget, the weights it keeps, and its `[train]`
    /// settings, each named as the flag of the same name): OUT/weights.safetensors and
    /// OUT/train.json, which records the file's sha256 and the --set overrides. The other
    /// settings come from the file: give them as --set.
    #[arg(long, conflicts_with_all = ["train", "val", "val_query"])]
    pub recipe: Option<PathBuf>,
    /// --recipe: override one of its values, KEY=VALUE with a dotted key (train.lr=2e-4,
    /// cities.frames=200, budget_minutes=120); repeatable, recorded in train.json.
    #[arg(long = "set", value_name = "KEY=VALUE", requires = "recipe")]
    pub set: Vec<String>,
    /// A validation sequence: loop-closure Recall@1 after every epoch (with --val-query: the
    /// database of place recognition).
    #[arg(long)]
    pub val: Option<PathBuf>,
    /// Validation across drives: every 10th scan of this sequence queries --val (poses in one
    /// frame); Recall@1 with a true match within --val-distance metres.
    #[arg(long, requires = "val")]
    pub val_query: Option<PathBuf>,
    #[arg(long, default_value_t = d().val_distance)]
    pub val_distance: f64,
    /// Also validate every this many steps (0: after every epoch only).
    #[arg(long, default_value_t = d().val_every)]
    pub val_every: usize,
    /// triplet: the reference trainer (a query, --positives by overlap, --negatives, its
    /// triplet loss). batch-hard: batches of --batch-places anchors with one positive each (or
    /// more: --place-views), every image an anchor, the hardest positive (within --pos-radius)
    /// against the hardest negative (beyond --neg-radius, or another group) in the batch;
    /// poses, no overlap. multi-similarity: the same batches, every mined pair of the batch
    /// weighed by the multi-similarity loss (Wang et al. 2019; --ms-alpha, --ms-beta, --ms-base,
    /// --ms-epsilon). The options marked batch-hard apply to both batch losses.
    #[arg(long, value_enum, default_value_t = d().loss)]
    pub loss: train::config::Loss,
    /// multi-similarity: weight of the positive pairs (alpha). The defaults are GSV-Cities' (Ali-bey
    /// et al. 2022), the constants it found best for place recognition.
    #[arg(long, default_value_t = d().ms_alpha)]
    pub ms_alpha: f32,
    /// multi-similarity: weight of the negative pairs (beta).
    #[arg(long, default_value_t = d().ms_beta)]
    pub ms_beta: f32,
    /// multi-similarity: the cosine similarity both terms are measured from (lambda).
    #[arg(long, default_value_t = d().ms_base)]
    pub ms_base: f32,
    /// multi-similarity: pair mining; a negative counts when its similarity is above the least
    /// similar positive less this, a positive when below the most similar negative plus this.
    #[arg(long, default_value_t = d().ms_epsilon)]
    pub ms_epsilon: f32,
    /// batch-hard: places per batch (a batch holds --place-views images of each).
    #[arg(long, default_value_t = d().batch_places)]
    pub batch_places: usize,
    /// batch-hard: images per place in a batch: its anchor and this many less one of its
    /// positives, distinct (P x K sampling, Hermans et al. 2017; anchors with fewer are passed
    /// over). A batch holds --batch-places x this many images.
    #[arg(long, default_value_t = d().place_views)]
    pub place_views: usize,
    /// batch-hard: frames of a group closer than this (metres) are positives.
    #[arg(long, default_value_t = d().pos_radius)]
    pub pos_radius: f64,
    /// batch-hard: pair each anchor with a revisit of its place: a frame of another sequence of
    /// its group, or at least this many frames away in its own (0: any frame within
    /// --pos-radius but its neighbours). The loss still takes every frame within --pos-radius as
    /// a positive.
    #[arg(long, default_value_t = d().positive_gap)]
    pub positive_gap: usize,
    /// batch-hard: pair each anchor with a positive at least this many metres away when it has
    /// one (hard positives: the other lane of a street, the far end of --pos-radius); 0: any.
    #[arg(long, default_value_t = d().positive_min_distance)]
    pub positive_min_distance: f64,
    /// batch-hard: frames of a group farther than this (metres) are negatives.
    #[arg(long, default_value_t = d().neg_radius)]
    pub neg_radius: f64,
    /// batch-hard and multi-similarity: a cross-batch memory (Wang et al. 2020) of the last this
    /// many descriptors (about this / (--batch-places x --place-views) steps), whose rows are
    /// extra negatives, constants of earlier steps (no forward pass, no gradient), related to
    /// the batch by the same radii: batch-hard takes each anchor's hardest negative from its
    /// batch and the memory (see --memory-mining), multi-similarity mines and weighs them with
    /// the batch's (0: none). Not kept in checkpoints: a resumed run fills it again.
    #[arg(long, default_value_t = d().memory)]
    pub memory: usize,
    /// --memory: the optimizer step from which memory rows are negatives (it fills from the
    /// start); early descriptors change too fast to stand in for fresh ones.
    #[arg(long, default_value_t = d().memory_from)]
    pub memory_from: u64,
    /// --memory with batch-hard: which rows may be an anchor's hardest negative: those farther
    /// than its hardest positive (semi-hard, the default), or any (hardest). Both collapsed the
    /// recipe within 10 steps of the memory's first use (docs/experiments.md has the runs). Refused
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
    #[arg(long, value_enum, default_value_t = d().vlad_init)]
    pub vlad_init: train::config::VladInit,
    /// The products' arithmetic, forward and backward: f32 (the reference's, the default), bf16
    /// (bf16 operands, f32 sums, native on AVX512-BF16 and emulated elsewhere, slower than
    /// f32 there; the weights, gradients, Adam and every elementwise step stay f32, as
    /// PyTorch's bf16 autocast trains), or auto (bf16 where this CPU has AVX512-BF16, else
    /// f32). The validation runs in it too. Part of a checkpoint's settings (the one chosen,
    /// under auto): a resumed run keeps it.
    #[arg(long, value_enum, default_value_t = d().precision)]
    pub precision: train::config::TrainPrecision,
    /// Linear learning-rate warm-up over this many steps (0: none).
    #[arg(long, default_value_t = d().warmup)]
    pub warmup: usize,
    /// Decay the learning rate to zero by the end of the run (none, linear or cosine): the
    /// planned steps (--epochs x batches per epoch) or, with --max-minutes, that time, whichever
    /// comes first. Under a time budget the schedule follows the clock, so it anneals on a slow
    /// machine and a fast one alike; a resumed run's clock starts again.
    #[arg(long, value_enum, default_value_t = d().lr_decay)]
    pub lr_decay: train::config::LrDecay,
    /// --lr-decay: hold the learning rate until this fraction of the run (measured as --lr-decay
    /// measures it), then decay it to zero over the rest (0: decay over the whole run). A
    /// warm-up, a constant rate and a cool-down at the end (Hägele et al., "Scaling Laws and
    /// Compute-Optimal Training Beyond Fixed Training Durations", NeurIPS 2024: a cool-down over
    /// the last 20% of a run matches a cosine schedule over all of it).
    #[arg(long, default_value_t = d().lr_decay_from)]
    pub lr_decay_from: f64,
    /// Clip the gradient to this global L2 norm (0: no clipping).
    #[arg(long, default_value_t = d().clip_grad)]
    pub clip_grad: f32,
    /// Train on a random subset of this fraction of each image's columns, drawn afresh for every
    /// image of every step (1: whole images). The network is a function of the set of its
    /// columns (per-column encoder, attention without positions, NetVLAD's normalized sums), so
    /// a subsample is a smaller view of the same scan, and a step costs about this fraction of a
    /// whole one (the attention, its square). Validation, eval and serve always see whole images.
    #[arg(long, default_value_t = d().keep_columns)]
    pub keep_columns: f64,
    /// --keep-columns: subsample only until this fraction of the run (its planned steps or, with
    /// --max-minutes, its time, as --lr-decay measures it), then train on whole images (1: the
    /// whole run). FLIP's unmasked tuning: the last steps see what validation, eval and serve see.
    #[arg(long, default_value_t = d().keep_columns_until)]
    pub keep_columns_until: f64,
    /// batch-hard: train on views of scans from beside where they were taken: each image of a
    /// batch is, with probability --lateral-shift-probability, its point cloud as a sensor moved
    /// sideways by a uniform offset of up to this many metres (left or right, along its own y
    /// axis) sees it, projected again; its position for the loss moves with it (0: scans as
    /// taken). Revisits from another lane are what trained weights miss. Each moved view reads
    /// its scan file again.
    #[arg(long, default_value_t = d().lateral_shift)]
    pub lateral_shift: f64,
    /// The share of images --lateral-shift moves.
    #[arg(long, default_value_t = d().lateral_shift_probability)]
    pub lateral_shift_probability: f64,
    /// Output directory: epoch-NNN.safetensors, last, train.json, loss.png (and val.png).
    #[arg(long)]
    pub out: PathBuf,
    /// Initial weights: a checkpoint or random:SEED.
    #[arg(long, default_value_t = d().init)]
    pub init: String,
    #[command(flatten)]
    pub pre: PreprocessArgs,
    /// Epochs to train (in total, counting those a resumed run already did).
    #[arg(long, default_value_t = d().epochs)]
    pub epochs: usize,
    /// At most this many tuples per epoch (0: every usable query); with --loss batch-hard, the
    /// batches per epoch (0: as many as cover the frames once).
    #[arg(long, default_value_t = d().max_tuples)]
    pub max_tuples: usize,
    /// Learning rate (the reference trainer: 5e-6).
    #[arg(long, default_value_t = d().lr)]
    pub lr: f64,
    /// Multiply the learning rate by --lr-gamma every this many epochs.
    #[arg(long, default_value_t = d().lr_step)]
    pub lr_step: usize,
    #[arg(long, default_value_t = d().lr_gamma)]
    pub lr_gamma: f64,
    #[arg(long, default_value_t = d().beta1)]
    pub beta1: f64,
    #[arg(long, default_value_t = d().beta2)]
    pub beta2: f64,
    #[arg(long, default_value_t = d().eps)]
    pub eps: f64,
    /// Triplet margin (batch-hard: in the units of --distance, squared distances by default).
    #[arg(long, default_value_t = d().margin)]
    pub margin: f32,
    /// Positives per tuple (overlap above --overlap-threshold).
    #[arg(long, default_value_t = d().positives)]
    pub positives: usize,
    /// Negatives per tuple (overlap below it).
    #[arg(long, default_value_t = d().negatives)]
    pub negatives: usize,
    /// Seed of the tuple order and draws.
    #[arg(long, default_value_t = d().seed)]
    pub seed: u64,
    /// Continue from a checkpoint (DIR/last) exactly where it stopped (with --recipe:
    /// OUT/run/last, whatever path is given).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Overlap above this makes a positive.
    #[arg(long, default_value_t = d().overlap_threshold)]
    pub overlap_threshold: f64,
    /// Overlap inlier threshold, metres.
    #[arg(long, default_value_t = d().tau)]
    pub tau: f64,
    /// Max range of the overlap projection, metres.
    #[arg(long, default_value_t = d().overlap_max_range)]
    pub overlap_max_range: f64,
    /// Only frames closer than this (metres) are checked for overlap.
    #[arg(long, default_value_t = d().gt_radius)]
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
    #[arg(long, default_value_t = d().max_minutes)]
    pub max_minutes: f64,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

impl Args {
    /// The flags as the trainer's configuration.
    fn config(&self) -> TrainConfig {
        TrainConfig {
            loss: self.loss,
            init: self.init.clone(),
            sensor: self.pre.sensor.clone(),
            max_range: self.pre.max_range,
            png8: !self.pre.no_png8,
            max_points: self.pre.max_points,
            epochs: self.epochs,
            max_tuples: self.max_tuples,
            max_minutes: self.max_minutes,
            lr: self.lr,
            lr_step: self.lr_step,
            lr_gamma: self.lr_gamma,
            beta1: self.beta1,
            beta2: self.beta2,
            eps: self.eps,
            warmup: self.warmup,
            lr_decay: self.lr_decay,
            lr_decay_from: self.lr_decay_from,
            clip_grad: self.clip_grad,
            margin: self.margin,
            seed: self.seed,
            precision: self.precision,
            positives: self.positives,
            negatives: self.negatives,
            overlap_threshold: self.overlap_threshold,
            tau: self.tau,
            overlap_max_range: self.overlap_max_range,
            gt_radius: self.gt_radius,
            negative_distance: self.negative_distance,
            shared_frame: self.shared_frame,
            batch_places: self.batch_places,
            place_views: self.place_views,
            pos_radius: self.pos_radius,
            positive_gap: self.positive_gap,
            positive_min_distance: self.positive_min_distance,
            neg_radius: self.neg_radius,
            distance: self.distance,
            memory: self.memory,
            memory_from: self.memory_from,
            memory_mining: self.memory_mining,
            ms_alpha: self.ms_alpha,
            ms_beta: self.ms_beta,
            ms_base: self.ms_base,
            ms_epsilon: self.ms_epsilon,
            lateral_shift: self.lateral_shift,
            lateral_shift_probability: self.lateral_shift_probability,
            vlad_init: self.vlad_init,
            keep_columns: self.keep_columns,
            keep_columns_until: self.keep_columns_until,
            val_distance: self.val_distance,
            val_every: self.val_every,
        }
    }
}

/// Progress bars on stderr (indicatif draws none without a terminal; lines are printed either way).
#[derive(Default)]
struct Bars {
    bar: Mutex<Option<indicatif::ProgressBar>>,
}

impl Bars {
    fn current(&self) -> Option<indicatif::ProgressBar> {
        self.bar.lock().unwrap().clone()
    }
}

impl Progress for Bars {
    fn start(&self, label: &str, len: u64, done: u64) {
        let pb = super::common::progress(len, label);
        pb.set_position(done);
        *self.bar.lock().unwrap() = Some(pb);
    }
    fn inc(&self, n: u64) {
        if let Some(pb) = self.current() {
            pb.inc(n);
        }
    }
    fn message(&self, message: &str) {
        if let Some(pb) = self.current() {
            pb.set_message(message.to_string());
        }
    }
    fn finish(&self) {
        if let Some(pb) = self.bar.lock().unwrap().take() {
            pb.finish_and_clear();
        }
    }
    fn line(&self, line: &str) {
        // above the bar on a terminal; in a log (no terminal, so no bar) as a line of its own
        match self.current().filter(|pb| !pb.is_hidden()) {
            Some(pb) => pb.println(line),
            None => eprintln!("{line}"),
        }
    }
}

pub fn run(a: Args) -> anyhow::Result<()> {
    super::common::init_threads(a.threads);
    train::keep_freed_memory();
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)).context("installing the Ctrl-C handler")?;
    }
    let bars = Bars::default();
    let cfg = a.config();
    if let Some(file) = &a.recipe {
        if cfg != TrainConfig::default() {
            anyhow::bail!(
                "--recipe {}: the training settings come from the file; give changes as --set train.KEY=VALUE",
                file.display()
            );
        }
        let loaded = Loaded::read(file, &a.set)?;
        let done = recipe::run(&loaded, &a.out, a.resume.is_some(), &stop, &bars)?;
        return match (done.outcome.ending, &done.weights) {
            (Ending::Stopped, _) | (_, None) => interrupted(&done.outcome),
            (_, Some(w)) => {
                let recall = done.val_recall_at_1.map(|r| format!(", validation Recall@1 {r:.4}")).unwrap_or_default();
                println!(
                    "weights: {} (step {}{recall}), log: {}",
                    w.display(),
                    done.outcome.step,
                    a.out.join("train.json").display()
                );
                Ok(())
            }
        };
    }
    let data = Data {
        groups: a
            .train
            .iter()
            .map(|v| v.to_string_lossy().split(',').filter(|p| !p.is_empty()).map(PathBuf::from).collect())
            .collect(),
        val: a.val.clone(),
        val_query: a.val_query.clone(),
    };
    let outcome = train::train(&cfg, &data, &a.out, a.resume.as_deref(), &stop, &bars)?;
    match outcome.ending {
        Ending::Stopped => interrupted(&outcome),
        Ending::OutOfTime => {
            eprintln!(
                "--max-minutes {} reached at epoch {} tuple {} (step {}): weights in {}, resumable from {}",
                cfg.max_minutes,
                outcome.epoch + 1,
                outcome.tuple,
                outcome.step,
                outcome.weights.as_ref().map(|w| w.display().to_string()).unwrap_or_default(),
                outcome.checkpoint.display()
            );
            Ok(())
        }
        Ending::Finished => {
            println!("trained {} epochs; weights in {}", outcome.epoch, outcome.checkpoint.display());
            Ok(())
        }
    }
}

/// A run stopped by Ctrl-C: where its checkpoint is, and the conventional status.
fn interrupted(o: &train::Outcome) -> anyhow::Result<()> {
    eprintln!(
        "interrupted: checkpoint at epoch {} tuple {} in {}; continue with --resume {}",
        o.epoch + 1,
        o.tuple,
        o.checkpoint.display(),
        o.checkpoint.display()
    );
    std::process::exit(130);
}
