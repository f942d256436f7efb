//! A training run: data loaded, the network initialized (or a checkpoint resumed), then steps,
//! validations and checkpoints until the planned epochs are done, the time budget is spent or
//! the stop flag is raised. [`train`] is the one entry; `overlapd train` wraps it with flags,
//! progress bars and Ctrl-C.

use super::config::{TrainConfig, VladInit};
use super::inputs::{self, Data, SideViews};
use super::log::{EpochLog, StepLog, TrainLog, ValLog};
use super::validate::Validation;
use super::{schedule, Adam, PlaceSet, Position, TrainSet, Trainer};
use crate::error::{Error, Result};
use crate::model::{Model, Network, Weights, WeightsSpec};
use crate::sim::rng::Rng;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// What a run tells as it goes: tasks with a length (loading images, overlap ground truth, an
/// epoch's steps), a message on the task (the recent loss), and lines (validations, what was
/// loaded). Every method has a silent default.
pub trait Progress: Sync {
    /// A task of `len` units begins, `done` of them already done (a resumed epoch).
    fn start(&self, _label: &str, _len: u64, _done: u64) {}
    fn inc(&self, _n: u64) {}
    fn message(&self, _message: &str) {}
    fn finish(&self) {}
    fn line(&self, _line: &str) {}
}

/// A run that tells nothing.
pub struct Silent;
impl Progress for Silent {}

/// How a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Ending {
    /// Every planned epoch trained.
    Finished,
    /// `max_minutes` spent; resumable.
    OutOfTime,
    /// The stop flag was raised; resumable.
    Stopped,
}

/// What a run left.
#[derive(Clone, Debug)]
pub struct Outcome {
    pub ending: Ending,
    /// Optimizer steps in total (a resumed run's included).
    pub step: u64,
    /// Where it stood: the epoch in progress (0-based) and its tuples done.
    pub epoch: usize,
    pub tuple: usize,
    /// The last weights written (none when stopped before any).
    pub weights: Option<PathBuf>,
    /// The checkpoint to resume from.
    pub checkpoint: PathBuf,
    pub log: TrainLog,
}

/// The weights of `trainer`'s network as `name` in `out`.
fn save_weights(trainer: &Trainer, out: &Path, name: &str) -> Result<PathBuf> {
    let path = out.join(name);
    trainer.net.to_weights("train", false).save_safetensors(&path)?;
    Ok(path)
}

/// The run's state as a checkpoint (`out/last`) and its log.
fn checkpoint(trainer: &Trainer, pos: &Position, log: &TrainLog, out: &Path) -> Result<PathBuf> {
    let last = out.join("last");
    super::save_checkpoint(&last, trainer, pos)?;
    log.write(out)?;
    Ok(last)
}

/// Trains with `cfg` on `data`, writing into `out` (created): `step-NNNNNN.safetensors` at each
/// validation and at the end of the budget, `epoch-NNN.safetensors` after each epoch, `last`
/// (the checkpoint), `train.json`, `loss.png`, `val.png`. `resume` continues a checkpoint whose
/// settings agree with `cfg` (the schedule may differ).
pub fn train(
    cfg: &TrainConfig,
    data: &Data,
    out: &Path,
    resume: Option<&Path>,
    stop: &AtomicBool,
    progress: &dyn Progress,
) -> Result<Outcome> {
    cfg.check()?;
    let pre = cfg.preprocess()?;
    let limits = cfg.limits();
    let (h, w) = (pre.sensor.height, pre.sensor.width);
    let keep = cfg.kept_columns(w);
    let seqs = data.open(cfg)?;
    let dirs: Vec<PathBuf> = data.groups.iter().flatten().cloned().collect();
    let precision = cfg.precision.resolve();
    if cfg.precision == super::config::TrainPrecision::Auto {
        progress.line(&format!("--precision auto: training in {precision} on this CPU"));
    }
    if let Some(warning) = precision.emulation_warning().filter(|_| precision != crate::model::Precision::F32) {
        progress.line(&format!("--precision {precision}: {warning}"));
    }
    let settings = cfg.settings(&data.groups, &pre, precision);
    let (mut trainer, mut pos) = match resume {
        Some(p) => {
            let (t, pos) = super::load_checkpoint(p)?;
            let mut old = pos.settings.clone();
            let mut new = settings.clone();
            // the schedule may change on resume; the data and tuple draws may not
            for k in TrainConfig::SCHEDULE {
                old.as_object_mut().map(|o| o.remove(k));
                new.as_object_mut().map(|o| o.remove(k));
            }
            if old != new {
                return Err(Error::invalid(
                    format!("--resume {}", p.display()),
                    format!("it was trained with other settings\n  then: {old}\n  now:  {new}"),
                ));
            }
            (t, pos)
        }
        None => {
            let spec = WeightsSpec::parse(&cfg.init)?;
            let want = crate::model::Variant::for_sensor(&pre.sensor);
            let weights = Weights::load(&spec, want)?;
            if weights.variant != want {
                return Err(Error::invalid(
                    format!("--init {}", cfg.init),
                    format!(
                        "{} weights, but --sensor {} has {} rows, which the {} network takes; give weights trained \
                         for this sensor, or random:SEED",
                        weights.variant.name(),
                        cfg.sensor,
                        pre.sensor.height,
                        want.name()
                    ),
                ));
            }
            // the model builder refuses a sensor the weights' encoder cannot take
            Model::from_weights(&weights, pre.clone())?;
            let net = Network::new(&weights);
            let adam = Adam::new(&net, cfg.lr, cfg.beta1, cfg.beta2, cfg.eps);
            (Trainer::new(net, adam), Position { epoch: 0, tuple: 0, settings: settings.clone() })
        }
    };
    trainer.net.precision = precision;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut log = match resume {
        Some(_) => TrainLog::read(out),
        None => TrainLog::default(),
    };
    log.settings = settings.clone();
    // drop log rows past the checkpoint (a run stopped after its last checkpoint)
    log.steps.retain(|s| (s.epoch, s.tuple) < (pos.epoch, pos.tuple));
    log.epochs.retain(|e| e.epoch < pos.epoch);

    // the reference tuples (overlap ground truth), or the batch losses' place set (poses);
    // PlaceSet::new pairs only revisits above a gap of 2 (the neighbour frames are always excluded)
    let revisits_only = cfg.positive_gap > 2;
    let (set, places, queries): (Option<TrainSet>, Option<PlaceSet>, Vec<usize>) = if cfg.batch_loss() {
        let p = inputs::place_set(cfg, &data.groups, &seqs, &pre, &limits, progress)?;
        let anchors: usize = p.anchors.iter().map(Vec::len).sum();
        if anchors == 0 {
            return Err(Error::invalid(
                "--train",
                format!(
                    "no usable anchors: none of the {} frames has another frame of its group within --pos-radius {} m \
                     (its neighbour frames aside{}); denser frames, revisits, or sessions of one city in one group",
                    p.len(),
                    cfg.pos_radius,
                    if revisits_only {
                        format!(", and frames fewer than --positive-gap {} away", cfg.positive_gap)
                    } else {
                        String::new()
                    }
                ),
            ));
        }
        log.queries = anchors;
        log.skipped_queries = p.len() - anchors;
        progress.line(&format!(
            "{} frames in {} groups, {} anchors ({} without a {} within {} m)",
            p.len(),
            data.groups.len(),
            anchors,
            log.skipped_queries,
            if revisits_only { "revisit" } else { "positive" },
            cfg.pos_radius
        ));
        (None, Some(p), Vec::new())
    } else {
        let set = inputs::train_set(cfg, &dirs, &seqs, &pre, &limits, out, progress)?;
        let queries = set.usable_queries(cfg.positives, cfg.negatives);
        log.queries = queries.len();
        log.skipped_queries = set.len() - queries.len();
        if queries.is_empty() {
            return Err(Error::invalid(
                "--train",
                format!(
                    "no usable tuples: none of the {} frames has {} positives (overlap > {}) and {} negatives \
                     (within --gt-radius with low overlap, or beyond --negative-distance); denser frames, more or \
                     longer sequences, or fewer --positives / --negatives",
                    set.len(),
                    cfg.positives,
                    cfg.overlap_threshold,
                    cfg.negatives
                ),
            ));
        }
        tracing::info!(queries = queries.len(), skipped = log.skipped_queries, "training tuples");
        progress.line(&format!(
            "{} frames, {} usable queries ({} skipped: fewer than {} positives)",
            set.len(),
            queries.len(),
            log.skipped_queries,
            cfg.positives
        ));
        (Some(set), None, queries)
    };
    if cfg.vlad_init == VladInit::Kmeans && resume.is_none() {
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
        let info = super::vlad_init::kmeans_init(&mut trainer.net, &imgs, m, h, w, cfg.seed)?;
        progress.line(&format!(
            "NetVLAD clusters from k-means over {} features of {} images: {} rounds, alpha {:.1}, {:.1} s",
            info.features,
            info.images,
            info.iterations,
            info.alpha,
            t.elapsed().as_secs_f64()
        ));
        log.vlad_init = Some(info);
    }
    let side = cfg.lateral().map(|l| SideViews::new(l, &seqs)).transpose()?;
    // --memory: descriptors of earlier batches, each with its frame and where it was seen from
    let mut memory = super::Memory::<(usize, [f64; 3])>::new(if cfg.batch_loss() { cfg.memory } else { 0 });
    let ms = cfg.multi_similarity();
    let bh = super::BatchHard {
        margin: cfg.margin,
        distance: cfg.distance.unwrap_or(super::Distance::Squared),
        mining: cfg.memory_mining.unwrap_or(super::MemoryMining::SemiHard),
    };
    let val = data
        .val
        .as_ref()
        .map(|d| Validation::open(cfg, d, data.val_query.as_deref(), &pre, &limits, out, progress))
        .transpose()?;
    if let (Some(v), None) = (&val, log.val_recall_at_1_initial) {
        let r = v.recall_at_1(&trainer.net);
        log.val_recall_at_1_initial = Some(r);
        progress.line(&format!("validation Recall@1 before training: {r:.4}"));
    }

    let per_epoch = match &places {
        Some(p) => match cfg.max_tuples {
            0 => p.len().div_ceil(cfg.place_views * cfg.batch_places),
            n => n,
        },
        None if cfg.max_tuples > 0 => cfg.max_tuples.min(queries.len()),
        None => queries.len(),
    };
    let clip = (cfg.clip_grad > 0.0).then_some(cfg.clip_grad);
    let decay = cfg.lr_decay.schedule();
    let planned_steps = (cfg.epochs * per_epoch) as u64;
    let budget_s = (cfg.max_minutes > 0.0).then_some(cfg.max_minutes * 60.0);
    let started = Instant::now();
    let validate = |trainer: &Trainer, v: &Validation, epoch: usize, tuple: usize| ValLog {
        step: trainer.adam.step,
        epoch,
        tuple,
        recall_at_1: v.recall_at_1(&trainer.net),
        elapsed_s: started.elapsed().as_secs_f64(),
    };
    let mut last_weights = None;
    while pos.epoch < cfg.epochs {
        let epoch = pos.epoch;
        let lr = cfg.lr * cfg.lr_gamma.powi((epoch / cfg.lr_step) as i32);
        let order = set.as_ref().map(|s| s.epoch_order(&queries, cfg.seed, epoch)).unwrap_or_default();
        progress.start(&format!("epoch {}", epoch + 1), per_epoch as u64, pos.tuple as u64);
        let t0 = Instant::now();
        let mut ending = None;
        while pos.tuple < per_epoch {
            if budget_s.is_some_and(|b| started.elapsed().as_secs_f64() > b) {
                ending = Some(Ending::OutOfTime);
                break;
            }
            if stop.load(Ordering::SeqCst) {
                ending = Some(Ending::Stopped);
                break;
            }
            // linear warm-up over the first --warmup optimizer steps, then --lr-decay (from
            // --lr-decay-from of the run on)
            let run_progress =
                schedule::progress(trainer.adam.step, planned_steps, started.elapsed().as_secs_f64(), budget_s);
            let in_decay = schedule::decay_progress(run_progress, cfg.lr_decay_from);
            let step_lr = schedule::learning_rate(lr, trainer.adam.step, cfg.warmup, decay, in_decay);
            trainer.adam.lr = step_lr;
            // whole images, or each reduced to `keep` random columns (deterministic per step)
            let columns = if run_progress < cfg.keep_columns_until { keep } else { w };
            let inputs = |images: Vec<f32>, b: usize| -> (Vec<f32>, usize) {
                if columns == w {
                    return (images, w);
                }
                let mut rng = Rng::new(cfg.seed, &[0x636f_6c75_6d6e, epoch as u64, pos.tuple as u64]);
                (super::data::keep_columns(&images, b, h, w, keep, &mut rng), keep)
            };
            let (s, batch) = match (&set, &places) {
                (Some(set), _) => {
                    let tuple = set.tuple(order[pos.tuple], cfg.positives, cfg.negatives, cfg.seed, epoch, pos.tuple);
                    let b = 1 + cfg.positives + cfg.negatives;
                    let (kp, kn, m) = (cfg.positives, cfg.negatives, cfg.margin);
                    let (images, w) = inputs(set.batch(&tuple), b);
                    (trainer.step_with(&images, b, h, w, clip, |d| super::triplet_loss(d, kp, kn, m)), None)
                }
                (None, Some(p)) => {
                    let frames = p.batch_views(cfg.batch_places, cfg.place_views, cfg.seed, epoch, pos.tuple);
                    let mut stats = None;
                    // the images and where they are seen from: the scans as taken, or with
                    // --lateral-shift views from beside them
                    let (raw, at) = match &side {
                        Some(sv) => {
                            let mut rng = Rng::new(cfg.seed, &[0x006c_6174_6572_616c, epoch as u64, pos.tuple as u64]);
                            sv.views(p, &frames, &pre, &limits, &mut rng)?
                        }
                        None => (p.inputs(&frames), frames.iter().map(|&f| p.position[f]).collect()),
                    };
                    let (images, w) = inputs(raw, frames.len());
                    let rel = |i: usize, j: usize| p.relation_at(frames[i], at[i], frames[j], at[j]);
                    // the memory's rows are negatives from --memory-from on
                    let rows: &[f32] = if trainer.adam.step >= cfg.memory_from { memory.descriptors() } else { &[] };
                    let mrel = |i: usize, k: usize| {
                        let (f, pos) = *memory.key(k);
                        p.relation_at(frames[i], at[i], f, pos)
                    };
                    let s = trainer.step_with(&images, frames.len(), h, w, clip, |d| {
                        let (b, g) = match ms {
                            Some(ms) => super::multi_similarity_loss_with_memory(d, frames.len(), rel, rows, mrel, ms),
                            None => super::batch_hard_loss_with_memory(d, frames.len(), rel, rows, mrel, bh),
                        };
                        stats = Some(b);
                        (b.loss, g)
                    });
                    if cfg.memory > 0 {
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
                memory_negatives: batch.filter(|_| cfg.memory > 0).map(|b| b.1),
                columns: (keep < w).then_some(columns),
            });
            pos.tuple += 1;
            let recent = &log.steps[log.steps.len().saturating_sub(50)..];
            progress.message(&format!(
                "epoch {} loss {:.4}",
                epoch + 1,
                recent.iter().map(|s| s.loss).sum::<f64>() / recent.len() as f64
            ));
            progress.inc(1);
            if let Some(v) = val.as_ref().filter(|_| cfg.val_every > 0 && trainer.adam.step % cfg.val_every as u64 == 0)
            {
                let row = validate(&trainer, v, epoch, pos.tuple);
                progress.line(&row.line());
                log.val.push(row);
                // a checkpoint at every validation, so the best one can be kept
                last_weights =
                    Some(save_weights(&trainer, out, &format!("step-{:06}.safetensors", trainer.adam.step))?);
                checkpoint(&trainer, &pos, &log, out)?;
            }
        }
        progress.finish();
        let done = |ending: Ending, weights: Option<PathBuf>, checkpoint: PathBuf, log: TrainLog, pos: &Position| {
            Outcome { ending, step: trainer.adam.step, epoch: pos.epoch, tuple: pos.tuple, weights, checkpoint, log }
        };
        match ending {
            Some(Ending::Stopped) => {
                let last = checkpoint(&trainer, &pos, &log, out)?;
                return Ok(done(Ending::Stopped, last_weights, last, log, &pos));
            }
            Some(_) => {
                // the last weights are validated too (with --lr-decay they are the most annealed),
                // so a recipe choosing the best validated checkpoint can choose them
                if let Some(v) = val.as_ref().filter(|_| log.validated_at(trainer.adam.step).is_none()) {
                    let row = validate(&trainer, v, epoch, pos.tuple);
                    progress.line(&row.line());
                    log.val.push(row);
                }
                let weights = save_weights(&trainer, out, &format!("step-{:06}.safetensors", trainer.adam.step))?;
                let last = checkpoint(&trainer, &pos, &log, out)?;
                return Ok(done(Ending::OutOfTime, Some(weights), last, log, &pos));
            }
            None => {}
        }
        let losses: Vec<f64> = log.steps.iter().filter(|s| s.epoch == epoch).map(|s| s.loss).collect();
        let mean_loss = losses.iter().sum::<f64>() / losses.len().max(1) as f64;
        // the epoch's last step may just have been validated (--val-every): the same weights
        let val_recall_at_1 =
            val.as_ref().map(|v| log.validated_at(trainer.adam.step).unwrap_or_else(|| v.recall_at_1(&trainer.net)));
        let e = EpochLog {
            epoch,
            mean_loss,
            tuples: losses.len(),
            seconds: t0.elapsed().as_secs_f64(),
            lr,
            val_recall_at_1,
        };
        progress.line(&format!(
            "epoch {:>3}: mean loss {:.4} over {} tuples in {:.0} s{}",
            epoch + 1,
            mean_loss,
            e.tuples,
            e.seconds,
            val_recall_at_1.map(|r| format!(", validation Recall@1 {r:.4}")).unwrap_or_default()
        ));
        log.epochs.push(e);
        pos = Position { epoch: epoch + 1, tuple: 0, settings: settings.clone() };
        last_weights = Some(save_weights(&trainer, out, &format!("epoch-{:03}.safetensors", epoch + 1))?);
        checkpoint(&trainer, &pos, &log, out)?;
    }
    Ok(Outcome {
        ending: Ending::Finished,
        step: trainer.adam.step,
        epoch: pos.epoch,
        tuple: pos.tuple,
        weights: last_weights,
        checkpoint: out.join("last"),
        log,
    })
}
