//! The trainer's typed configuration: every choice `overlapd train` takes, with its defaults
//! written once ([`TrainConfig::default`], which the command line's defaults are read from), read
//! from a recipe file's `[train]` table as well (unknown keys refused), and checked before any
//! work ([`TrainConfig::check`]).
//!
//! [`TrainConfig::settings`] is what a checkpoint records of it: a resumed run must agree with
//! those values (the schedule aside), so their names and the rule "recorded only when not the
//! default" stay as checkpoints written by earlier builds have them.

use super::{Distance, LateralShift, MemoryMining, MultiSimilarity};
use crate::error::{Error, Result};
use crate::model::Precision;
use serde::{Deserialize, Serialize};

/// Which loss a run trains with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Loss {
    /// The reference trainer: a query, positives by overlap, negatives, its triplet loss.
    Triplet,
    /// Batches of places with positives, every image an anchor, the hardest positive against the
    /// hardest negative of the batch (Hermans et al. 2017); poses, no overlap.
    BatchHard,
    /// The same batches, every mined pair weighed by the multi-similarity loss (Wang et al. 2019).
    MultiSimilarity,
}

/// The learning rate's decay to zero by the end of the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum LrDecay {
    None,
    Linear,
    Cosine,
}

impl LrDecay {
    pub fn schedule(self) -> super::schedule::Decay {
        match self {
            LrDecay::None => super::schedule::Decay::None,
            LrDecay::Linear => super::schedule::Decay::Linear,
            LrDecay::Cosine => super::schedule::Decay::Cosine,
        }
    }
}

/// Where NetVLAD's clusters start.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum VladInit {
    /// As the initial weights have them.
    None,
    /// k-means over the NetVLAD input features of 100 training images (the NetVLAD paper's).
    Kmeans,
}

/// The products' arithmetic while training.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum TrainPrecision {
    /// f32 operands and sums (faer): the reference's arithmetic, and every parity test's
    F32,
    /// bf16 operands, f32 sums (native on AVX512-BF16, emulated elsewhere), as PyTorch's bf16
    /// autocast computes its products; everything else in f32
    Bf16,
    /// bf16 where this CPU has AVX512-BF16 (and AVX512F, BW, DQ), f32 elsewhere
    Auto,
}

impl TrainPrecision {
    pub fn resolve(self) -> Precision {
        match self {
            TrainPrecision::F32 => Precision::F32,
            TrainPrecision::Bf16 => Precision::Bf16,
            TrainPrecision::Auto => Precision::fastest(),
        }
    }
}

/// Every setting of a training run but its data and output folders. The field docs are in
/// `overlapd train --help` (each is the flag of the same name) and docs/training.md.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub loss: Loss,
    pub init: String,
    pub sensor: String,
    pub max_range: f32,
    pub png8: bool,
    pub max_points: usize,
    pub epochs: usize,
    pub max_tuples: usize,
    pub max_minutes: f64,
    pub lr: f64,
    pub lr_step: usize,
    pub lr_gamma: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub warmup: usize,
    pub lr_decay: LrDecay,
    pub lr_decay_from: f64,
    pub clip_grad: f32,
    pub margin: f32,
    pub seed: u64,
    pub precision: TrainPrecision,
    // the triplet loss
    pub positives: usize,
    pub negatives: usize,
    pub overlap_threshold: f64,
    pub tau: f64,
    pub overlap_max_range: f64,
    pub gt_radius: f64,
    pub negative_distance: Option<f64>,
    pub shared_frame: bool,
    // the batch losses
    pub batch_places: usize,
    pub place_views: usize,
    pub pos_radius: f64,
    pub positive_gap: usize,
    pub positive_min_distance: f64,
    pub neg_radius: f64,
    pub distance: Option<Distance>,
    pub memory: usize,
    pub memory_from: u64,
    pub memory_mining: Option<MemoryMining>,
    pub ms_alpha: f32,
    pub ms_beta: f32,
    pub ms_base: f32,
    pub ms_epsilon: f32,
    pub lateral_shift: f64,
    pub lateral_shift_probability: f64,
    // the network and its inputs
    pub vlad_init: VladInit,
    pub keep_columns: f64,
    pub keep_columns_until: f64,
    // validation
    pub val_distance: f64,
    pub val_every: usize,
}

impl Default for TrainConfig {
    /// The reference trainer's settings (OverlapTransformer's `train.py` and its config), where
    /// it has one; the recipe files in `models/` set what they change.
    fn default() -> TrainConfig {
        let pre = crate::scan::Preprocess::default();
        TrainConfig {
            loss: Loss::Triplet,
            init: "random:7".into(),
            sensor: pre.sensor.name.clone(),
            max_range: pre.max_range,
            png8: pre.png8,
            max_points: crate::scan::DecodeLimits::default().max_points,
            epochs: 10,
            max_tuples: 0,
            max_minutes: 0.0,
            lr: 5e-6,
            lr_step: 5,
            lr_gamma: 0.9,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            warmup: 0,
            lr_decay: LrDecay::None,
            lr_decay_from: 0.0,
            clip_grad: 0.0,
            margin: 0.5,
            seed: 1,
            precision: TrainPrecision::F32,
            positives: 6,
            negatives: 6,
            overlap_threshold: 0.3,
            tau: 1.2,
            overlap_max_range: 50.0,
            gt_radius: 30.0,
            negative_distance: None,
            shared_frame: false,
            batch_places: 16,
            place_views: 2,
            pos_radius: 7.0,
            positive_gap: 0,
            positive_min_distance: 0.0,
            neg_radius: 20.0,
            distance: None,
            memory: 0,
            memory_from: 200,
            memory_mining: None,
            ms_alpha: 1.0,
            ms_beta: 50.0,
            ms_base: 0.0,
            ms_epsilon: 0.1,
            lateral_shift: 0.0,
            lateral_shift_probability: 0.5,
            vlad_init: VladInit::None,
            keep_columns: 1.0,
            keep_columns_until: 1.0,
            val_distance: 10.0,
            val_every: 0,
        }
    }
}

/// An `Err` unless `ok`: the problem, which names the setting by its flag (a recipe's key of
/// `[train]` is the same name).
fn ensure(ok: bool, problem: impl FnOnce() -> String) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(Error::invalid("training settings", problem()))
    }
}

/// A value's name as the command line and `train.json` spell it (kebab case).
pub fn value_name(v: impl clap::ValueEnum) -> String {
    v.to_possible_value().expect("no skipped values").get_name().to_owned()
}

impl TrainConfig {
    /// How scans become the network's input under these settings (the sensor profile parsed,
    /// the max range checked).
    pub fn preprocess(&self) -> Result<crate::scan::Preprocess> {
        ensure(self.max_range.is_finite() && self.max_range > 0.0, || {
            format!("--max-range must be a positive number of metres, got {}", self.max_range)
        })?;
        Ok(crate::scan::Preprocess {
            sensor: crate::scan::SensorProfile::parse(&self.sensor)?,
            max_range: self.max_range,
            png8: self.png8,
        })
    }

    /// The decoder's limits under these settings.
    pub fn limits(&self) -> crate::scan::DecodeLimits {
        crate::scan::DecodeLimits { max_points: self.max_points }
    }

    /// Whether the run trains on batches of places (batch-hard or multi-similarity).
    pub fn batch_loss(&self) -> bool {
        self.loss != Loss::Triplet
    }

    /// multi-similarity's constants, with that loss.
    pub fn multi_similarity(&self) -> Option<MultiSimilarity> {
        (self.loss == Loss::MultiSimilarity).then_some(MultiSimilarity {
            alpha: self.ms_alpha,
            beta: self.ms_beta,
            base: self.ms_base,
            epsilon: self.ms_epsilon,
        })
    }

    /// --lateral-shift, when on.
    pub fn lateral(&self) -> Option<LateralShift> {
        (self.lateral_shift > 0.0)
            .then_some(LateralShift { max: self.lateral_shift, probability: self.lateral_shift_probability })
    }

    /// The distance beyond which frames are negatives unchecked: `negative_distance`, by default
    /// twice `gt_radius`, and never inside the radius (where overlap is known).
    pub fn negative_distance(&self) -> f64 {
        self.negative_distance.unwrap_or(2.0 * self.gt_radius).max(self.gt_radius)
    }

    /// The columns a training image keeps for a sensor `width` columns wide.
    pub fn kept_columns(&self, width: usize) -> usize {
        ((self.keep_columns * width as f64).round() as usize).clamp(1, width)
    }

    /// Checks every setting and their combinations, naming the flag at fault.
    pub fn check(&self) -> Result<()> {
        ensure(self.positives >= 1 && self.negatives >= 1, || "--positives and --negatives must be at least 1".into())?;
        ensure(self.lr > 0.0 && self.lr.is_finite(), || format!("--lr must be a positive number, got {}", self.lr))?;
        ensure(self.lr_step >= 1, || "--lr-step must be at least 1".into())?;
        ensure(self.epochs >= 1, || "--epochs must be at least 1".into())?;
        ensure(self.max_minutes >= 0.0 && self.max_minutes.is_finite(), || {
            format!("--max-minutes must be 0 (no limit) or a number of minutes, got {}", self.max_minutes)
        })?;
        if let Some(m) = self.multi_similarity() {
            ensure(m.alpha > 0.0 && m.beta > 0.0 && m.epsilon >= 0.0 && m.base.is_finite(), || {
                format!(
                    "--ms-alpha ({}) and --ms-beta ({}) must be positive, --ms-epsilon ({}) at least 0",
                    m.alpha, m.beta, m.epsilon
                )
            })?;
        }
        if self.batch_loss() {
            ensure(self.positive_min_distance >= 0.0 && self.positive_min_distance < self.pos_radius, || {
                format!(
                    "--positive-min-distance ({}) must be at least 0 and below --pos-radius ({})",
                    self.positive_min_distance, self.pos_radius
                )
            })?;
            ensure(self.batch_places >= 2, || format!("--batch-places must be at least 2, got {}", self.batch_places))?;
            ensure(self.place_views >= 2, || {
                format!("--place-views must be at least 2 (an anchor and a positive), got {}", self.place_views)
            })?;
            ensure(self.pos_radius > 0.0 && self.neg_radius >= self.pos_radius, || {
                format!(
                    "--pos-radius ({}) must be positive and at most --neg-radius ({})",
                    self.pos_radius, self.neg_radius
                )
            })?;
        }
        ensure(self.clip_grad >= 0.0 && self.clip_grad.is_finite(), || {
            "--clip-grad must be 0 or a positive norm".into()
        })?;
        ensure((0.0..1.0).contains(&self.lr_decay_from), || {
            format!("--lr-decay-from must be a fraction of the run in [0, 1), got {}", self.lr_decay_from)
        })?;
        ensure(self.lr_decay_from == 0.0 || self.lr_decay != LrDecay::None, || {
            format!(
                "--lr-decay-from {} is where --lr-decay starts, and --lr-decay is none: give --lr-decay linear or cosine",
                self.lr_decay_from
            )
        })?;
        ensure(self.keep_columns > 0.0 && self.keep_columns <= 1.0, || {
            format!("--keep-columns must be a fraction of the columns in (0, 1], got {}", self.keep_columns)
        })?;
        ensure(self.keep_columns_until > 0.0 && self.keep_columns_until <= 1.0, || {
            format!("--keep-columns-until must be a fraction of the run in (0, 1], got {}", self.keep_columns_until)
        })?;
        ensure(self.lateral_shift >= 0.0 && self.lateral_shift.is_finite(), || {
            format!("--lateral-shift must be 0 or a distance in metres, got {}", self.lateral_shift)
        })?;
        ensure(self.lateral_shift_probability > 0.0 && self.lateral_shift_probability <= 1.0, || {
            format!("--lateral-shift-probability must be in (0, 1], got {}", self.lateral_shift_probability)
        })?;
        ensure(self.lateral().is_none() || self.batch_loss(), || {
            "--lateral-shift is for --loss batch-hard or multi-similarity (the triplet loss's overlap ground truth \
             is of the scans as taken)"
                .into()
        })?;
        ensure(self.memory == 0 || self.batch_loss(), || {
            "--memory is for --loss batch-hard or multi-similarity (the triplet loss's tuples come from the overlap \
             ground truth, not from a batch of places)"
                .into()
        })?;
        if let Some(m) = self.memory_mining {
            let m = value_name(m);
            ensure(self.memory > 0 && self.loss == Loss::BatchHard, || {
                format!(
                    "--memory-mining {m} chooses batch-hard's memory negatives: give it with --loss batch-hard and \
                     --memory N (multi-similarity mines the memory's rows with the batch's)"
                )
            })?;
        }
        if let Some(d) = self.distance {
            let d = value_name(d);
            ensure(self.loss == Loss::BatchHard, || {
                format!(
                    "--distance {d} is batch-hard's: give it with --loss batch-hard (the triplet loss is the reference \
                     trainer's, squared; multi-similarity's are cosine similarities)"
                )
            })?;
        }
        ensure(self.val_distance > 0.0 && self.val_distance.is_finite(), || {
            format!("--val-distance must be a positive number of metres, got {}", self.val_distance)
        })?;
        Ok(())
    }

    /// What a checkpoint records of the run: the data (`train`, as groups of sequence paths with
    /// a batch loss), the preprocessing (`sensor` as its profile's description) and every setting
    /// a resumed run must share, each recorded only when a checkpoint of an earlier build would
    /// have it, so that those still resume.
    pub fn settings(
        &self,
        groups: &[Vec<std::path::PathBuf>],
        pre: &crate::scan::Preprocess,
        precision: Precision,
    ) -> serde_json::Value {
        let shown = |g: &Vec<std::path::PathBuf>| g.iter().map(|p| p.display().to_string()).collect::<Vec<_>>();
        let mut settings = serde_json::json!({
            "train": groups.iter().flatten().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "sensor": pre.sensor.describe(), "max_range": pre.max_range, "png8": pre.png8,
            "seed": self.seed, "positives": self.positives, "negatives": self.negatives, "margin": self.margin,
            "lr": self.lr, "lr_step": self.lr_step, "lr_gamma": self.lr_gamma,
            "overlap_threshold": self.overlap_threshold, "tau": self.tau, "gt_radius": self.gt_radius,
            "negative_distance": self.negative_distance(),
        });
        if self.shared_frame {
            settings["shared_frame"] = true.into();
        }
        if self.batch_loss() {
            let o = settings.as_object_mut().unwrap();
            o.insert("train".into(), groups.iter().map(shown).collect::<Vec<_>>().into());
            for k in ["positives", "negatives", "overlap_threshold", "tau", "gt_radius", "negative_distance"] {
                o.remove(k);
            }
            o.insert("loss".into(), value_name(self.loss).into());
            if let Some(m) = self.multi_similarity() {
                o.remove("margin");
                o.insert(
                    "multi_similarity".into(),
                    serde_json::json!({"alpha": m.alpha, "beta": m.beta, "base": m.base, "epsilon": m.epsilon}),
                );
            }
            o.insert("batch_places".into(), self.batch_places.into());
            o.insert("pos_radius".into(), self.pos_radius.into());
            o.insert("neg_radius".into(), self.neg_radius.into());
            if self.positive_gap > 0 {
                o.insert("positive_gap".into(), self.positive_gap.into());
            }
            if self.positive_min_distance > 0.0 {
                o.insert("positive_min_distance".into(), self.positive_min_distance.into());
            }
            if self.place_views != 2 {
                o.insert("place_views".into(), self.place_views.into());
            }
            if let Some(l) = self.lateral() {
                o.insert("lateral_shift".into(), serde_json::json!({"max": l.max, "probability": l.probability}));
            }
            if self.memory > 0 {
                o.insert("memory".into(), serde_json::json!({"size": self.memory, "from_step": self.memory_from}));
                if self.multi_similarity().is_none() {
                    o["memory"]["mining"] = value_name(self.memory_mining.unwrap_or(MemoryMining::SemiHard)).into();
                }
            }
            let distance = self.distance.unwrap_or(Distance::Squared);
            if distance != Distance::Squared {
                o.insert("distance".into(), value_name(distance).into());
            }
        }
        if self.warmup > 0 {
            settings["warmup"] = self.warmup.into();
        }
        if self.clip_grad > 0.0 {
            settings["clip_grad"] = (self.clip_grad as f64).into();
        }
        if self.lr_decay != LrDecay::None {
            settings["lr_decay"] = value_name(self.lr_decay).into();
        }
        if self.lr_decay_from > 0.0 {
            settings["lr_decay_from"] = self.lr_decay_from.into();
        }
        if self.vlad_init != VladInit::None {
            settings["vlad_init"] = value_name(self.vlad_init).into();
        }
        if precision != Precision::F32 {
            settings["precision"] = precision.name().into();
        }
        let width = pre.sensor.width;
        let keep = self.kept_columns(width);
        if keep < width {
            settings["keep_columns"] = keep.into();
            if self.keep_columns_until < 1.0 {
                settings["keep_columns_until"] = self.keep_columns_until.into();
            }
        }
        settings
    }

    /// The settings a resumed run may change: the schedule's.
    pub const SCHEDULE: [&'static str; 7] =
        ["lr", "lr_step", "lr_gamma", "warmup", "clip_grad", "lr_decay", "lr_decay_from"];
}
