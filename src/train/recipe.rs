//! A training recipe as a file: the cities it simulates, the city it validates on, its wall-time
//! budget, which weights it keeps, and the trainer's settings (`[train]`, a [`TrainConfig`]).
//! [`run`] runs one end to end: simulations (cached: a folder that already holds the same
//! simulation is kept), training, the kept weights as `OUT/weights.safetensors`, and
//! `OUT/train.json` with the recipe's file, hash and overrides.
//!
//! ```toml
//! version = 1
//! budget_minutes = 75
//! keep = "last"
//! [cities]
//! seeds = [101, 102]
//! frames = 300
//! step = 4.0
//! [validation]
//! seed = 900
//! [train]
//! loss = "batch-hard"
//! lr = 1e-4
//! ```

use super::config::TrainConfig;
use super::run::{self, Ending, Outcome, Progress};
use super::Data;
use crate::error::{Error, Result};
use crate::model::{Weights, WeightsSpec};
use crate::scan::SensorProfile;
use crate::sim::{write_sequence, Lidar, ScanOutput, SimConfig, World};
use serde::{Deserialize, Serialize};
use sha2::Digest;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Which weights a recipe keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Keep {
    /// The run's last weights.
    Last,
    /// The checkpoint with the best validation Recall@1 (the latest of equals).
    Best,
    /// The mean of the validated checkpoints at or after half the last step (`overlapd average`).
    Average,
}

/// The training cities: `overlapd simulate --world city` drives, sessions 1 and 2 of each seed
/// (one group per city: their poses share the city's frame).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cities {
    /// City seeds, below 1000 (seeds from 1000 on are the held-out checks').
    pub seeds: Vec<u64>,
    /// Frames per session.
    pub frames: usize,
    /// Metres between frames.
    pub step: f64,
    /// points (KITTI .bin; `lateral_shift` needs them) or range-images (a seventh of the disk).
    #[serde(default = "range_images")]
    pub scans: String,
    /// Metres: each city also gets session 1's route driven this far to its left in session 3's
    /// world, a third member of its group (0: none).
    #[serde(default)]
    pub lane_offset: f64,
    /// Simulations run at a time (one keeps about 1.3 of two cores busy).
    #[serde(default = "two")]
    pub jobs: usize,
}

fn range_images() -> String {
    "range-images".into()
}
fn two() -> usize {
    2
}

/// The validation city: session 1 the database, every 10th scan of session 2 the queries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationCity {
    pub seed: u64,
    #[serde(default = "val_frames")]
    pub frames: usize,
    #[serde(default = "val_step")]
    pub step: f64,
}

fn val_frames() -> usize {
    800
}
fn val_step() -> f64 {
    2.0
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// The recipe format: 1.
    pub version: u32,
    /// The whole recipe's wall-time budget in minutes, simulation included (0: none; the
    /// training then ends with `train.epochs`).
    pub budget_minutes: f64,
    pub keep: Keep,
    pub cities: Cities,
    pub validation: ValidationCity,
    #[serde(default)]
    pub train: TrainConfig,
}

/// A recipe read from its file, with the overrides applied.
#[derive(Clone, Debug)]
pub struct Loaded {
    pub recipe: Recipe,
    pub path: PathBuf,
    /// sha256 of the file's bytes, hex.
    pub sha256: String,
    pub overrides: Vec<String>,
}

/// Minutes the recipe leaves for loading the images, the first and last validations and saving.
const RESERVE_MIN: f64 = 5.0;

/// Sets `key` (dotted: `train.lr`, `cities.frames`) to `value` (a TOML value; a bare word is a
/// string) in `doc`.
fn set(doc: &mut toml::Table, key: &str, value: &str) -> std::result::Result<(), String> {
    let parsed: toml::Value = match format!("v = {value}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").expect("parsed one key"),
        Err(_) => toml::Value::String(value.to_string()),
    };
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().filter(|k| !k.is_empty()).ok_or("an empty key")?;
    let mut table = doc;
    for p in parts {
        table = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| format!("{p} is not a table"))?;
    }
    table.insert(last.to_string(), parsed);
    Ok(())
}

impl Loaded {
    /// Reads a recipe file and applies `KEY=VALUE` overrides; unknown keys, wrong types and a
    /// version other than 1 are refused with the file's name.
    pub fn read(path: &Path, overrides: &[String]) -> Result<Loaded> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        let name = path.display().to_string();
        let text = std::str::from_utf8(&bytes).map_err(|_| Error::invalid(&name, "not UTF-8 text"))?;
        let mut doc: toml::Table = text.parse().map_err(|e: toml::de::Error| Error::invalid(&name, e.to_string()))?;
        for o in overrides {
            let (k, v) = o.split_once('=').ok_or_else(|| {
                Error::invalid(format!("--set {o}"), "expected KEY=VALUE (for example train.lr=2e-4)")
            })?;
            set(&mut doc, k.trim(), v.trim()).map_err(|e| Error::invalid(format!("--set {o}"), e))?;
        }
        let recipe: Recipe = toml::Value::Table(doc)
            .try_into()
            .map_err(|e: toml::de::Error| Error::invalid(&name, e.to_string().trim_end().to_string()))?;
        let r = &recipe;
        let bad = |what: &str| Err(Error::invalid(&name, what.to_string()));
        if r.version != 1 {
            return bad(&format!("version {}: this build reads recipe version 1", r.version));
        }
        if r.cities.seeds.is_empty() {
            return bad("cities.seeds: no training cities");
        }
        if let Some(s) = r.cities.seeds.iter().find(|&&s| s >= 1000) {
            return bad(&format!("cities.seeds: {s} is a held-out seed (1000 or more); train on seeds below 1000"));
        }
        if r.cities.frames < 2 || r.validation.frames < 2 {
            return bad("cities.frames and validation.frames must be at least 2");
        }
        if !(r.cities.step > 0.0 && r.validation.step > 0.0) {
            return bad("cities.step and validation.step must be positive numbers of metres");
        }
        let v = &r.validation;
        if r.cities.seeds.contains(&v.seed) && (v.frames != r.cities.frames || v.step != r.cities.step) {
            return bad(&format!(
                "validation.seed {} is a training city: give it the cities' frames ({}) and step ({}), whose \
                 sessions it then validates on",
                v.seed, r.cities.frames, r.cities.step
            ));
        }
        if !(r.budget_minutes >= 0.0 && r.budget_minutes.is_finite()) {
            return bad("budget_minutes must be 0 (none) or a number of minutes");
        }
        if r.budget_minutes > 0.0 && r.budget_minutes <= RESERVE_MIN {
            return bad(&format!("budget_minutes must be above {RESERVE_MIN} (the time loading and saving take)"));
        }
        if r.keep != Keep::Last && (r.train.val_every == 0) {
            return bad("keep best or average chooses among validated checkpoints: set train.val_every");
        }
        ScanOutput::parse(&r.cities.scans, None).map_err(|e| Error::invalid(&name, format!("cities.scans: {e}")))?;
        if r.train.lateral_shift > 0.0 && r.cities.scans != "points" {
            return bad("train.lateral_shift makes its views from point clouds: set cities.scans = \"points\"");
        }
        r.train.check().map_err(|e| match e {
            Error::InvalidInput { problem, .. } => Error::invalid(&name, format!("[train]: {problem}")),
            e => e,
        })?;
        Ok(Loaded {
            recipe,
            path: path.to_path_buf(),
            sha256: hex(&sha2::Sha256::digest(&bytes)),
            overrides: overrides.to_vec(),
        })
    }
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// The folder name's suffix for the sensor and the scans, as the held-out script names them.
fn tag(r: &Recipe) -> String {
    let sensor = &r.train.sensor;
    let mut t = match sensor.as_str() {
        "kitti64" => String::new(),
        s => format!("-{}", Path::new(s).file_stem().map(|x| x.to_string_lossy().into_owned()).unwrap_or(s.into())),
    };
    if r.cities.scans == "range-images" {
        t.push_str("-range");
    }
    t
}

/// One simulation to make.
struct Sim {
    dir: PathBuf,
    cfg: SimConfig,
}

/// Whether `dir` already holds this simulation (its simulation.json and every frame).
fn simulated(dir: &Path, cfg: &SimConfig) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join("simulation.json")) else { return false };
    let Ok(v) = serde_json::from_str::<serde_json::Value>(&text) else { return false };
    let same = v["seed"] == cfg.seed
        && v["session"] == cfg.session
        && v["frames"] == cfg.frames
        && v["step_m"].as_f64().is_some_and(|s| (s - cfg.step).abs() < 1e-9)
        && v["lane_offset_m"].as_f64().is_some_and(|s| (s - cfg.lane_offset).abs() < 1e-9)
        && v["sensor"] == serde_json::to_value(&cfg.lidar.profile).unwrap_or_default();
    same && std::fs::read_dir(dir.join("velodyne")).map(|d| d.count()).unwrap_or(0) == cfg.frames
}

/// The recipe's simulations under `data`, made where missing, and the training data they form.
pub fn simulate(r: &Recipe, data: &Path, progress: &dyn Progress) -> Result<Data> {
    let profile = SensorProfile::parse(&r.train.sensor)?;
    let output = ScanOutput::parse(&r.cities.scans, None)?;
    let tag = tag(r);
    let sim = |seed: u64, session: u64, frames: usize, step: f64, name: String| {
        let mut cfg = SimConfig::new(World::City, seed, session, frames, step, Lidar::new(profile.clone()));
        cfg.output = output;
        Sim { dir: data.join(name), cfg }
    };
    let mut sims = Vec::new();
    let mut groups = Vec::new();
    for &s in &r.cities.seeds {
        let mut group = Vec::new();
        for k in [1, 2] {
            let x = sim(s, k, r.cities.frames, r.cities.step, format!("city{s}-s{k}{tag}"));
            group.push(x.dir.clone());
            sims.push(x);
        }
        if r.cities.lane_offset != 0.0 {
            let mut x = sim(
                s,
                3,
                r.cities.frames,
                r.cities.step,
                format!("city{s}-s3-route1-left{}{tag}", r.cities.lane_offset),
            );
            x.cfg.route_session = Some(1);
            x.cfg.lane_offset = r.cities.lane_offset;
            group.push(x.dir.clone());
            sims.push(x);
        }
        groups.push(group);
    }
    let v = &r.validation;
    let val: Vec<PathBuf> = [1, 2]
        .into_iter()
        .map(|k| {
            let x = sim(v.seed, k, v.frames, v.step, format!("city{}-s{k}{tag}", v.seed));
            let d = x.dir.clone();
            if !sims.iter().any(|s| s.dir == d) {
                sims.push(x);
            }
            d
        })
        .collect();
    let todo: Vec<&Sim> = sims.iter().filter(|s| !simulated(&s.dir, &s.cfg)).collect();
    if !todo.is_empty() {
        std::fs::create_dir_all(data).map_err(|e| Error::io(data, e))?;
        let frames: usize = todo.iter().map(|s| s.cfg.frames).sum();
        progress.line(&format!("simulating {} drives ({} kept from before)", todo.len(), sims.len() - todo.len()));
        progress.start("simulate", frames as u64, 0);
        let next = std::sync::atomic::AtomicUsize::new(0);
        let failed = std::sync::Mutex::new(None);
        std::thread::scope(|scope| {
            for _ in 0..r.cities.jobs.max(1) {
                scope.spawn(|| loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some(s) = todo.get(i) else { break };
                    if failed.lock().unwrap().is_some() {
                        break;
                    }
                    let _ = std::fs::remove_dir_all(&s.dir);
                    if let Err(e) = write_sequence(&s.dir, &s.cfg, &|| progress.inc(1)) {
                        *failed.lock().unwrap() = Some(e);
                    }
                });
            }
        });
        progress.finish();
        if let Some(e) = failed.into_inner().unwrap() {
            return Err(e);
        }
    }
    Ok(Data { groups, val: Some(val[0].clone()), val_query: Some(val[1].clone()) })
}

/// What a recipe run left.
#[derive(Clone, Debug)]
pub struct Finished {
    pub outcome: Outcome,
    /// `OUT/weights.safetensors`, or none when the run was stopped.
    pub weights: Option<PathBuf>,
    pub val_recall_at_1: Option<f64>,
}

/// Runs a recipe into `out`: simulations in `out/data`, the run in `out/run`, the kept weights
/// as `out/weights.safetensors` and the log with the recipe in `out/train.json`. `resume`
/// continues `out/run/last`.
pub fn run(loaded: &Loaded, out: &Path, resume: bool, stop: &AtomicBool, progress: &dyn Progress) -> Result<Finished> {
    let start = Instant::now();
    let r = &loaded.recipe;
    let data = simulate(r, &out.join("data"), progress)?;
    let mut cfg = r.train.clone();
    if r.budget_minutes > 0.0 {
        let left = (r.budget_minutes - (start.elapsed().as_secs_f64() / 60.0).ceil() - RESERVE_MIN).floor();
        if left < 1.0 {
            return Err(Error::invalid(
                loaded.path.display().to_string(),
                format!("budget_minutes {}: the simulations left no time to train", r.budget_minutes),
            ));
        }
        cfg.max_minutes = if cfg.max_minutes > 0.0 { cfg.max_minutes.min(left) } else { left };
        progress.line(&format!("training for at most {} minutes", cfg.max_minutes));
    }
    let dir = out.join("run");
    let last = dir.join("last");
    let resume_from = resume.then_some(last.as_path());
    if resume && !last.exists() {
        return Err(Error::invalid(format!("--resume {}", last.display()), "no checkpoint there to resume"));
    }
    let outcome = run::train(&cfg, &data, &dir, resume_from, stop, progress)?;
    if outcome.ending == Ending::Stopped {
        return Ok(Finished { outcome, weights: None, val_recall_at_1: None });
    }
    let log = &outcome.log;
    let name = |step: u64| format!("step-{step:06}.safetensors");
    let vals: Vec<_> = log.val.iter().filter(|v| dir.join(name(v.step)).exists()).collect();
    let (files, mut recall): (Vec<String>, Option<f64>) = match r.keep {
        Keep::Last => {
            let file = outcome
                .weights
                .as_ref()
                .and_then(|w| w.file_name())
                .map(|f| f.to_string_lossy().into_owned())
                .ok_or_else(|| {
                Error::invalid(
                    format!("train.epochs {}", cfg.epochs),
                    format!(
                        "{} holds a run that has trained them all, so nothing was trained: raise train.epochs",
                        last.display()
                    ),
                )
            })?;
            let recall = vals.iter().find(|v| name(v.step) == file).map(|v| v.recall_at_1);
            (vec![file], recall)
        }
        Keep::Best => {
            let b = vals
                .iter()
                .max_by(|a, b| (a.recall_at_1, a.step).partial_cmp(&(b.recall_at_1, b.step)).unwrap())
                .ok_or_else(|| Error::invalid("keep = \"best\"", "the run ended before its first validation"))?;
            progress.line(&format!("best validation Recall@1 {:.4} at step {}", b.recall_at_1, b.step));
            (vec![name(b.step)], Some(b.recall_at_1))
        }
        Keep::Average => {
            let last = vals
                .iter()
                .map(|v| v.step)
                .max()
                .ok_or_else(|| Error::invalid("keep = \"average\"", "the run ended before its first validation"))?;
            let tail: Vec<String> = vals.iter().filter(|v| 2 * v.step >= last).map(|v| name(v.step)).collect();
            progress.line(&format!("averaging {}", tail.join(", ")));
            (tail, None)
        }
    };
    let weights = out.join("weights.safetensors");
    let all = files
        .iter()
        .map(|f| Weights::load(&WeightsSpec::File(dir.join(f)), crate::model::Variant::Kitti64))
        .collect::<Result<Vec<_>>>()?;
    let kept = Weights::mean(&all)?;
    kept.save_safetensors(&weights)?;
    if recall.is_none() {
        // weights the trainer did not validate (a mean) are validated with its protocol
        let (pre, limits) = (cfg.preprocess()?, cfg.limits());
        let v = super::validate::Validation::open(
            &cfg,
            data.val.as_deref().expect("a recipe validates"),
            data.val_query.as_deref(),
            &pre,
            &limits,
            &dir,
            progress,
        )?;
        let net = crate::model::Network::new(&kept);
        recall = Some(v.recall_at_1(&net));
    }
    let mut log = outcome.log.clone();
    log.recipe = Some(serde_json::json!({
        "file": loaded.path.display().to_string(),
        "sha256": loaded.sha256,
        "overrides": loaded.overrides,
        "keep": r.keep,
        "weights": files,
        "val_recall_at_1": recall,
        "wall_s": (start.elapsed().as_secs_f64() * 10.0).round() / 10.0,
        "recipe": r,
    }));
    let p = out.join("train.json");
    std::fs::write(&p, serde_json::to_vec_pretty(&log).map_err(|e| Error::Internal(e.to_string()))?)
        .map_err(|e| Error::io(&p, e))?;
    Ok(Finished { outcome, weights: Some(weights), val_recall_at_1: recall })
}
