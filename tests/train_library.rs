//! Training as a library, in-process: a recipe file runs end to end (simulations cached, training,
//! the kept weights, the log with the recipe's hash and overrides), resumes, stops on its flag,
//! and refuses bad recipes by name.

use crate::common;
use overlapd::model::{Variant, Weights, WeightsSpec};
use overlapd::train::recipe::{self, Loaded};
use overlapd::train::{self, Ending, Silent};
use std::path::Path;
use std::sync::atomic::AtomicBool;

/// A recipe small enough for a test: two training cities and a validation city of 60 frames, the
/// narrow 32-beam sensor, one epoch of 4 batches, a validation every 2 steps, the best kept.
fn small_recipe(dir: &Path) -> std::path::PathBuf {
    let sensor = common::narrow32_sensor(dir);
    let p = dir.join("small.toml");
    let text = format!(
        r#"version = 1
budget_minutes = 0
keep = "best"
[cities]
seeds = [7, 11]
frames = 60
step = 2.0
[validation]
seed = 7
frames = 60
step = 2.0
[train]
sensor = "{}"
loss = "batch-hard"
distance = "euclidean"
batch_places = 4
pos_radius = 10.0
lr = 1e-4
epochs = 1
max_tuples = 4
val_every = 2
"#,
        sensor.display()
    );
    std::fs::write(&p, text).unwrap();
    p
}

fn log(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("train.json")).unwrap()).unwrap()
}

#[test]
fn a_recipe_runs_end_to_end_caches_its_cities_resumes_and_records_itself() {
    let tmp = common::tempdir();
    let file = small_recipe(tmp.path());
    let out = tmp.path().join("run");
    let stop = AtomicBool::new(false);
    let loaded = Loaded::read(&file, &[]).unwrap();
    let done = recipe::run(&loaded, &out, false, &stop, &Silent).unwrap();
    assert_eq!(done.outcome.ending, Ending::Finished);
    assert_eq!(done.outcome.step, 4);
    let w = Weights::load(&WeightsSpec::File(out.join("weights.safetensors")), Variant::Kitti64).unwrap();
    assert_eq!(w.variant, Variant::Haomo32, "32 beams: the haomo32 network");
    let l = log(&out);
    assert_eq!(l["steps"].as_array().unwrap().len(), 4);
    assert_eq!(l["val"].as_array().unwrap().len(), 2, "validations at steps 2 and 4");
    let r = &l["recipe"];
    assert_eq!(r["sha256"].as_str().unwrap().len(), 64);
    assert_eq!(r["sha256"], loaded.sha256);
    let best = l["val"].as_array().unwrap().iter().map(|v| v["recall_at_1"].as_f64().unwrap()).fold(0.0, f64::max);
    assert_eq!(r["val_recall_at_1"].as_f64().unwrap(), best, "{r}");
    // the training groups are the cities' two sessions, as simulated into OUT/data
    let groups = l["settings"]["train"].as_array().unwrap();
    assert_eq!(groups.len(), 2);
    assert!(groups[0][1].as_str().unwrap().contains("city7-s2-narrow32-range"), "{}", groups[0]);
    let sim = out.join("data/city11-s1-narrow32-range/simulation.json");
    let made = std::fs::metadata(&sim).unwrap().modified().unwrap();

    // a second epoch: resumed, the simulations kept, the override recorded
    let set = vec!["train.epochs=2".to_string()];
    let again = Loaded::read(&file, &set).unwrap();
    assert_eq!(again.recipe.train.epochs, 2);
    let done = recipe::run(&again, &out, true, &stop, &Silent).unwrap();
    assert_eq!(done.outcome.step, 8, "four more steps after the checkpoint");
    assert_eq!(std::fs::metadata(&sim).unwrap().modified().unwrap(), made, "the simulation was made again");
    assert_eq!(log(&out)["recipe"]["overrides"][0], "train.epochs=2");
    assert_eq!(log(&out)["steps"].as_array().unwrap().len(), 8);

    // a raised stop flag: a checkpoint, no weights
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    let more = Loaded::read(&file, &["train.epochs=3".to_string()]).unwrap();
    let done = recipe::run(&more, &out, true, &stop, &Silent).unwrap();
    assert_eq!(done.outcome.ending, Ending::Stopped);
    assert!(done.weights.is_none());
    assert!(done.outcome.checkpoint.exists());

    // a resume with nothing left to train says so (keeping the last weights: best and average
    // choose among the run's validated checkpoints, which are there)
    let done_already = Loaded::read(&file, &["train.epochs=2".to_string(), "keep=\"last\"".to_string()]).unwrap();
    let e = recipe::run(&done_already, &out, true, &AtomicBool::new(false), &Silent).unwrap_err().to_string();
    assert!(e.contains("train.epochs 2") && e.contains("raise train.epochs"), "{e}");

    // another setting than the checkpoint's is refused, naming both
    let other = Loaded::read(&file, &["train.seed=9".to_string()]).unwrap();
    let e = recipe::run(&other, &out, true, &AtomicBool::new(false), &Silent).unwrap_err().to_string();
    assert!(e.contains("--resume") && e.contains("other settings"), "{e}");
}

#[test]
fn the_trainer_runs_in_process_from_its_config() {
    let tmp = common::tempdir();
    let file = small_recipe(tmp.path());
    let loaded = Loaded::read(&file, &["cities.seeds=[11]".to_string()]).unwrap();
    let data = recipe::simulate(&loaded.recipe, &tmp.path().join("data"), &Silent).unwrap();
    let mut cfg = loaded.recipe.train.clone();
    cfg.max_tuples = 3;
    let out = tmp.path().join("direct");
    let o = train::train(&cfg, &data, &out, None, &AtomicBool::new(false), &Silent).unwrap();
    assert_eq!((o.ending, o.step, o.epoch), (Ending::Finished, 3, 1));
    assert!(o.weights.unwrap().ends_with("epoch-001.safetensors"));
    assert!(o.log.steps.iter().all(|s| s.loss.is_finite()));
    // checks come before any work, naming the setting
    cfg.batch_places = 1;
    let e = train::train(&cfg, &data, &out, None, &AtomicBool::new(false), &Silent).unwrap_err().to_string();
    assert!(e.contains("--batch-places") && e.contains("at least 2"), "{e}");
}

#[test]
fn bad_recipes_are_refused_by_name() {
    let tmp = common::tempdir();
    let file = small_recipe(tmp.path());
    let read = |set: &[&str]| {
        Loaded::read(&file, &set.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap_err().to_string()
    };
    let e = read(&["train.learning_rate=1e-3"]);
    assert!(e.contains("small.toml") && e.contains("learning_rate"), "{e}");
    let e = read(&["train.lr=fast"]);
    assert!(e.contains("lr") || e.contains("float"), "{e}");
    let e = read(&["cities.seeds=[2001]"]);
    assert!(e.contains("2001") && e.contains("held-out"), "{e}");
    let e = read(&["version=2"]);
    assert!(e.contains("version 2"), "{e}");
    let e = read(&["train.loss=\"contrastive\""]);
    assert!(e.contains("contrastive"), "{e}");
    let e = read(&["keep=\"best\"", "train.val_every=0"]);
    assert!(e.contains("val_every"), "{e}");
    let e = read(&["no-equals-sign"]);
    assert!(e.contains("KEY=VALUE"), "{e}");
    let e = read(&["train.lateral_shift=1.0"]);
    assert!(e.contains("points"), "{e}");
    std::fs::write(&file, "version = 1\nbudget_minutes = [").unwrap();
    let e = Loaded::read(&file, &[]).unwrap_err().to_string();
    assert!(e.contains("small.toml"), "{e}");
}

#[test]
fn the_shipped_recipe_reads_and_its_settings_are_its_checkpoints() {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/city-kitti64.toml");
    let loaded = Loaded::read(&file, &[]).unwrap();
    let r = &loaded.recipe;
    assert_eq!(r.cities.seeds.len(), 40);
    // what a checkpoint of this recipe records, as checkpoints of the script it replaced did
    let groups: Vec<Vec<std::path::PathBuf>> = vec![vec!["d/city101-s1-range".into(), "d/city101-s2-range".into()]];
    let pre = overlapd::scan::Preprocess::default();
    let s = r.train.settings(&groups, &pre, overlapd::model::Precision::F32);
    let want = serde_json::json!({
        "batch_places": 16, "clip_grad": 10.0, "distance": "euclidean", "keep_columns": 450,
        "keep_columns_until": 0.8, "loss": "batch-hard", "lr": 0.0001, "lr_decay": "linear",
        "lr_decay_from": 0.8, "lr_gamma": 1.0, "lr_step": 5, "margin": 0.5, "max_range": 80.0,
        "neg_radius": 20.0, "png8": true, "pos_radius": 10.0, "positive_gap": 20, "seed": 1,
        "sensor": "kitti64:64x900:up3:down-25", "train": [["d/city101-s1-range", "d/city101-s2-range"]],
        "vlad_init": "kmeans", "warmup": 100
    });
    assert_eq!(s, want);
}
