//! End to end on simulated cities: two sessions of one city (deterministic, exactly spaced,
//! sharing streets), place recognition with the Scan Context baseline beside the model, and
//! batch-hard training on the two sessions as one group, resumed exactly.

mod common;
use common::*;
use overlapd::eval::dataset::{planar_distance, PoseFrame, Sequence};
use std::path::{Path, PathBuf};

fn simulate(sensor: &Path, seed: &str, session: &str, frames: &str, out: &Path) {
    run(overlapd()
        .args(["simulate", "--seed", seed, "--session", session, "--frames", frames, "--step", "2", "--sensor"])
        .arg(sensor)
        .arg("--out")
        .arg(out));
}

/// Sessions 1 and 2 of city `seed` (`frames` at 2 m, the narrow sensor) in a temporary directory:
/// the directory, the sensor profile, and both sequences.
fn two_sessions(seed: &str, frames: &str) -> (tempfile::TempDir, PathBuf, PathBuf, PathBuf) {
    common::golden_dir();
    let tmp = tempfile::tempdir().unwrap();
    let sensor = narrow32_sensor(tmp.path());
    let (s1, s2) = (tmp.path().join("s1"), tmp.path().join("s2"));
    simulate(&sensor, seed, "1", frames, &s1);
    simulate(&sensor, seed, "2", frames, &s2);
    (tmp, sensor, s1, s2)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

#[test]
fn city_sessions_meet_and_the_baseline_is_scored_beside_the_model() {
    let (tmp, sensor, s1, s2) = two_sessions("3", "400");
    // deterministic: the same seed and session write the same bytes
    let again = tmp.path().join("again");
    simulate(&sensor, "3", "1", "3", &again);
    assert_eq!(
        std::fs::read(s1.join("velodyne/000002.bin")).unwrap(),
        std::fs::read(again.join("velodyne/000002.bin")).unwrap()
    );
    assert_eq!(json(&s1.join("simulation.json"))["world"], "city");
    let (a, b) = (
        Sequence::open(&s1, PoseFrame::Absolute, None).unwrap(),
        Sequence::open(&s2, PoseFrame::Absolute, None).unwrap(),
    );
    for w in a.frames.windows(2) {
        let d = planar_distance(w[0].position(), w[1].position());
        assert!((d - 2.0).abs() < 1e-3, "frames {} m apart", d);
    }
    let shared = b
        .frames
        .iter()
        .step_by(10)
        .filter(|q| a.frames.iter().any(|f| planar_distance(f.position(), q.position()) < 10.0));
    assert!(shared.count() >= 5, "session 2 drives streets of session 1");

    // place recognition: the model and Scan Context on the same queries and ground truth
    let out = tmp.path().join("pr");
    let table = run(overlapd()
        .args(["eval", "--weights", "random:7", "--sensor"])
        .arg(&sensor)
        .arg(&s1)
        .arg("--query-seq")
        .arg(&s2)
        .args(["--distance-threshold", "10", "--baseline", "scan-context", "--out"])
        .arg(&out));
    assert!(table.contains("Scan Context") && table.contains("reverse"), "{table}");
    let r = json(&out.join("report.json"));
    let base = &r["baseline"];
    assert_eq!(base["method"], "Scan Context");
    for k in ["auc", "f1_max", "recall_at_1", "recall_at_1_percent", "recall_at", "num_queries", "by_direction"] {
        assert!(!r[k].is_null() && !base[k].is_null(), "report.json and its baseline have {k}: {r}");
    }
    assert_eq!(r["num_queries"], base["num_queries"], "the same queries");
    for m in [&r, base] {
        let d = &m["by_direction"];
        let n = d["same_direction_queries"].as_u64().unwrap() + d["reverse_queries"].as_u64().unwrap();
        assert_eq!(n, m["num_queries"].as_u64().unwrap(), "every query is a same or a reverse revisit");
        for (count, recall) in
            [("same_direction_queries", "recall_at_1_same_direction"), ("reverse_queries", "recall_at_1_reverse")]
        {
            let none = d[count].as_u64() == Some(0);
            assert_eq!(d[recall].is_null(), none, "{recall} is null exactly when there are no {count}: {d}");
            assert!(none || (0.0..=1.0).contains(&d[recall].as_f64().unwrap()), "{d}");
        }
        let r1 = m["recall_at_1"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&r1));
    }
    for f in ["pr_curve.png", "recall_at_n.png"] {
        assert!(out.join(f).is_file(), "{f}");
    }

    // loop closure within session 1, with the baseline too
    let out = tmp.path().join("loop");
    let table = run(overlapd()
        .args(["eval", "--weights", "random:7", "--sensor"])
        .arg(&sensor)
        .arg(&s1)
        .args(["--gt-radius", "15", "--baseline", "scan-context", "--out"])
        .arg(&out));
    assert!(table.contains("loop closure") && table.contains("Scan Context"), "{table}");
    assert!(json(&out.join("report.json"))["baseline"]["auc"].as_f64().is_some());

    // the town is still there for what needs its fixed laps
    let town = tmp.path().join("town");
    run(overlapd()
        .args(["simulate", "--world", "town", "--frames", "2", "--sensor"])
        .arg(&sensor)
        .arg("--out")
        .arg(&town));
    assert_eq!(json(&town.join("simulation.json"))["world"], "town");
    let e = fails(overlapd().args(["simulate", "--world", "moon", "--out"]).arg(tmp.path().join("x")));
    assert!(e.contains("moon"), "{e}");
}

#[test]
fn batch_hard_training_on_a_city_group_resumes_exactly() {
    let (tmp, sensor, s1, s2) = two_sessions("4", "150");
    let group = format!("{},{}", s1.display(), s2.display());
    let train_with = |loss: &str, epochs: &str, out: &Path| {
        let mut c = overlapd();
        c.args(["train", "--loss", loss, "--train", &group, "--sensor"]).arg(&sensor);
        c.args(["--batch-places", "4", "--max-tuples", "3", "--lr", "1e-4", "--warmup", "2", "--clip-grad", "10"]);
        c.args(["--epochs", epochs, "--val-every", "3", "--val-query"]).arg(&s2).arg("--val").arg(&s1);
        c.arg("--out").arg(out);
        c
    };
    let train = |epochs: &str, out: &Path| train_with("batch-hard", epochs, out);
    let full = tmp.path().join("full");
    run(&mut train("2", &full));
    let l = json(&full.join("train.json"));
    assert_eq!(l["settings"]["loss"], "batch-hard");
    assert_eq!(l["settings"]["warmup"], 2);
    let steps = l["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 6);
    assert!(steps[0]["lr"].as_f64().unwrap() < steps[2]["lr"].as_f64().unwrap(), "the warm-up raises the rate");
    let active = steps[0]["active"].as_array().unwrap();
    assert_eq!(active[1], 8, "every image of a batch of 4 places is an anchor");
    assert_eq!(l["val"].as_array().unwrap().len(), 2, "validated every 3 steps");
    assert!(full.join("step-000003.safetensors").is_file() && full.join("epoch-002.safetensors").is_file());

    // one epoch, then a resumed second: the same batches and losses
    let part = tmp.path().join("part");
    run(&mut train("1", &part));
    run(train("2", &part).arg("--resume").arg(part.join("last")));
    let losses = |v: &serde_json::Value| -> Vec<f64> {
        v["steps"].as_array().unwrap().iter().map(|s| s["loss"].as_f64().unwrap()).collect()
    };
    let (a, b) = (losses(&l), losses(&json(&part.join("train.json"))));
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "step {i}: {x} straight, {y} resumed");
    }

    // P x K batches on column subsamples: recorded in the settings, and kept by a resume
    let pk = tmp.path().join("pk");
    let out = train("1", &pk)
        .args(["--place-views", "3", "--keep-columns", "0.5", "--positive-min-distance", "3"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    // no terminal, so no progress bar: the validation every 3 steps is a line of the log
    assert!(err.contains("step 3: validation Recall@1"), "{err}");
    let l = json(&pk.join("train.json"));
    assert_eq!(l["settings"]["place_views"], 3);
    assert_eq!(l["settings"]["keep_columns"], 225, "half of the narrow sensor's 450 columns");
    assert_eq!(l["settings"]["positive_min_distance"], 3.0);
    assert!(err.contains("have a positive at least 3 m away"), "{err}");
    let active = l["steps"][0]["active"].as_array().unwrap();
    assert_eq!(active[1], 12, "4 places x 3 views, every image an anchor");
    let e = fails(train("2", &pk).args(["--place-views", "3"]).arg("--resume").arg(pk.join("last")));
    assert!(e.contains("other settings") && e.contains("keep_columns"), "{e}");
    for (flag, v) in
        [("--keep-columns", "0"), ("--keep-columns", "1.5"), ("--place-views", "1"), ("--positive-min-distance", "7")]
    {
        let e = fails(train("1", &tmp.path().join("x")).args([flag, v]));
        assert!(e.contains(flag), "{flag} {v}: {e}");
    }

    // the multi-similarity loss on the same batches: its constants in the settings, not the margin
    let ms = tmp.path().join("ms");
    run(&mut train_with("multi-similarity", "1", &ms));
    let l = json(&ms.join("train.json"));
    assert_eq!(l["settings"]["loss"], "multi-similarity");
    assert_eq!(l["settings"]["multi_similarity"]["beta"], 50.0);
    assert!(l["settings"].get("margin").is_none());
    for s in l["steps"].as_array().unwrap() {
        let loss = s["loss"].as_f64().unwrap();
        assert!(loss.is_finite() && loss > 0.0, "{s}");
        assert_eq!(s["active"][1], 8, "every image of a batch of 4 places is an anchor");
    }
    let e = fails(train_with("multi-similarity", "2", &ms).args(["--ms-beta", "20", "--resume"]).arg(ms.join("last")));
    assert!(e.contains("other settings") && e.contains("multi_similarity"), "{e}");
    for (flag, v) in [("--ms-beta", "0"), ("--ms-alpha", "-1"), ("--ms-epsilon", "-0.1")] {
        let e = fails(train_with("multi-similarity", "1", &tmp.path().join("x")).arg(format!("{flag}={v}")));
        assert!(e.contains(flag), "{flag} {v}: {e}");
    }

    // groups are for the batch losses
    let e = fails(
        overlapd().args(["train", "--train", &group, "--sensor"]).arg(&sensor).arg("--out").arg(tmp.path().join("x")),
    );
    assert!(e.contains("batch-hard"), "{e}");
}
