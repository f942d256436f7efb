//! End to end: simulate two sessions of a town, train on the first with validation on the
//! second, check that the loss falls and validation Recall@1 rises above the untrained weights',
//! that a resumed run continues where the first stopped, and that bad input is refused early.

use crate::common;
use common::*;
use std::path::Path;
use std::process::Command;

fn log(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("train.json")).unwrap()).unwrap()
}

/// `overlapd train` on `train` with the test's settings, validated on `val` when given.
fn train(args: &[&str], sensor: &Path, train: &Path, val: Option<&Path>, out: &Path) -> Command {
    let mut c = overlapd();
    c.arg("train").arg("--train").arg(train).arg("--sensor").arg(sensor).arg("--out").arg(out);
    if let Some(val) = val {
        c.arg("--val").arg(val);
    }
    c.args(["--max-tuples", "8", "--lr", "1e-4", "--seed", "2"]).args(args);
    c
}

#[test]
fn training_lowers_the_loss_raises_recall_and_resumes_exactly() {
    common::golden_dir();
    let tmp = common::tempdir();
    let sensor = narrow32_sensor(tmp.path());
    let (s1, s2) = (tmp.path().join("s1"), tmp.path().join("s2"));
    for (dir, session) in [(&s1, "1"), (&s2, "2")] {
        run(overlapd()
            .args([
                "simulate",
                "--world",
                "town",
                "--frames",
                "240",
                "--step",
                "2",
                "--seed",
                "5",
                "--session",
                session,
                "--sensor",
            ])
            .arg(&sensor)
            .arg("--out")
            .arg(dir));
    }

    // bad input, refused before any work
    let no_poses = tmp.path().join("no-poses");
    std::fs::create_dir_all(no_poses.join("velodyne")).unwrap();
    let e = fails(train(&[], &sensor, &no_poses, Some(&s2), &tmp.path().join("x")).args(["--epochs", "1"]));
    assert!(e.contains("poses"), "{e}");
    let e = fails(&mut train(
        &["--init", "random:7:kitti64", "--epochs", "1"],
        &sensor,
        &s1,
        Some(&s2),
        &tmp.path().join("x"),
    ));
    assert!(e.contains("kitti64") && e.contains("32 rows"), "{e}");
    let e = fails(
        overlapd()
            .arg("train")
            .arg("--train")
            .arg(&s1)
            .arg(&s1)
            .arg("--shared-frame")
            .arg("--out")
            .arg(tmp.path().join("x")),
    );
    assert!(e.contains("one sequence") && e.contains("s1"), "{e}");

    let full = tmp.path().join("full");
    run(&mut train(&["--epochs", "2"], &sensor, &s1, Some(&s2), &full));
    let l = log(&full);
    let epochs = l["epochs"].as_array().unwrap();
    assert_eq!(epochs.len(), 2);
    assert_eq!(l["steps"].as_array().unwrap().len(), 16);
    let loss = |e: &serde_json::Value| e["mean_loss"].as_f64().unwrap();
    assert!(loss(&epochs[1]) < loss(&epochs[0]), "the loss falls: {epochs:?}");
    let before = l["val_recall_at_1_initial"].as_f64().unwrap();
    let after = epochs[1]["val_recall_at_1"].as_f64().unwrap();
    assert!(after > before, "validation Recall@1 rises above the untrained weights': {before} -> {after}");
    for f in ["epoch-001.safetensors", "epoch-002.safetensors", "last", "train.json", "loss.png"] {
        assert!(full.join(f).is_file(), "{f}");
    }
    // bf16 products (--precision bf16): an epoch of the same run follows the f32 one step by
    // step within bf16's rounding (but not at f32's first loss exactly) and raises validation
    // Recall@1 as it does, records the precision in its settings (f32 runs record none) and
    // refuses a resume in f32
    let bf = tmp.path().join("bf16");
    run(&mut train(&["--epochs", "1", "--precision", "bf16"], &sensor, &s1, Some(&s2), &bf));
    let lb = log(&bf);
    assert_eq!(lb["settings"]["precision"], "bf16");
    assert!(l["settings"].get("precision").is_none(), "{}", l["settings"]);
    let step_losses = |v: &serde_json::Value| -> Vec<f64> {
        v["steps"].as_array().unwrap().iter().map(|s| s["loss"].as_f64().unwrap()).collect()
    };
    let (f, b) = (step_losses(&l), step_losses(&lb));
    assert_eq!(b.len(), 8);
    for (i, (x, y)) in f.iter().zip(&b).enumerate() {
        assert!((x - y).abs() <= 0.01 * x.abs().max(0.1), "step {i}: f32 {x}, bf16 {y}");
    }
    assert_ne!(f[0], b[0], "bf16 products round: not f32's first loss");
    let bf_after = lb["epochs"][0]["val_recall_at_1"].as_f64().unwrap();
    assert!(bf_after > before, "bf16 raises validation Recall@1 too: {before} -> {bf_after}");
    let e = fails(train(&["--epochs", "2"], &sensor, &s1, Some(&s2), &bf).arg("--resume").arg(bf.join("last")));
    assert!(e.contains("other settings") && e.contains("precision"), "{e}");

    // the positives are cached next to the sequence
    assert!(std::fs::read_dir(s1.join("overlapd-gt")).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .starts_with("positives")));

    // one epoch, then a resumed second, neither validated: the same steps as the straight
    // run's two (so validating does not touch the run either)
    let part = tmp.path().join("part");
    run(&mut train(&["--epochs", "1"], &sensor, &s1, None, &part));
    run(train(&["--epochs", "2"], &sensor, &s1, None, &part).arg("--resume").arg(part.join("last")));
    let (a, b) = (step_losses(&log(&full)), step_losses(&log(&part)));
    assert_eq!(b.len(), 16);
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "step {i}: {x} straight, {y} resumed");
    }
    // other settings cannot resume this run
    let e = fails(
        train(&["--epochs", "3", "--positives", "5"], &sensor, &s1, None, &part).arg("--resume").arg(part.join("last")),
    );
    assert!(e.contains("other settings"), "{e}");

    // the weights load wherever weights load
    let desc = tmp.path().join("d.npy");
    run(overlapd()
        .args(["describe", "--sensor"])
        .arg(&sensor)
        .arg("--weights")
        .arg(full.join("last"))
        .arg("--out")
        .arg(&desc)
        .arg(s2.join("velodyne/000000.bin")));
    assert!(desc.is_file());

    // two sessions of the town in one frame: each session's frames also get positives among the
    // other's scans of the same place (cached per pair of sequences), which tuples then draw from
    let shared = tmp.path().join("shared");
    let mut c = overlapd();
    c.arg("train").arg("--train").arg(&s1).arg(&s2).arg("--shared-frame").arg("--sensor").arg(&sensor);
    // (positives within 10 m, not the default 30: a third of the overlaps to compute)
    run(c.arg("--out").arg(&shared).args(["--max-tuples", "2", "--epochs", "1", "--gt-radius", "10"]));
    assert_eq!(log(&shared)["settings"]["shared_frame"], true);
    for dir in [&s1, &s2] {
        let cache = std::fs::read_dir(dir.join("overlapd-gt"))
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("positives_in_"))
            .expect("cross-session positives cached");
        let cross: Vec<Vec<usize>> = serde_json::from_slice(&std::fs::read(&cache).unwrap()).unwrap();
        let with = cross.iter().filter(|c| !c.is_empty()).count();
        assert!(with >= cross.len() / 4, "{with} of {} frames have positives in the other session", cross.len());
        assert!(cross.iter().flatten().all(|&j| j < 240), "positions within the other session");
    }
}
