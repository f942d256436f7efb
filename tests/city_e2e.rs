//! End to end on simulated cities: two sessions of one city (deterministic, exactly spaced,
//! sharing streets) and a third driving the first's route in the next lane, place recognition with the Scan Context baseline beside the model, and
//! batch-hard training on the two sessions as one group, resumed exactly; and the training recipe
//! (`overlapd train --recipe models/city-kitti64.toml`) at a smoke test's size.

use crate::common;
use common::*;
use overlapd::eval::dataset::{planar_distance, PoseFrame, Sequence};
use std::path::{Path, PathBuf};

fn simulate(sensor: &Path, seed: &str, session: &str, frames: &str, out: &Path) {
    simulate_with(sensor, seed, session, frames, out, &[]);
}

/// [`simulate`] with further `overlapd simulate` arguments.
fn simulate_with(sensor: &Path, seed: &str, session: &str, frames: &str, out: &Path, extra: &[&str]) {
    run(overlapd()
        .args(["simulate", "--seed", seed, "--session", session, "--frames", frames, "--step", "2", "--sensor"])
        .arg(sensor)
        .args(extra)
        .arg("--out")
        .arg(out));
}

/// Sessions 1 and 2 of city `seed` (`frames` at 2 m, the narrow sensor) in a temporary directory:
/// the directory, the sensor profile, and both sequences.
fn two_sessions(seed: &str, frames: &str) -> (tempfile::TempDir, PathBuf, PathBuf, PathBuf) {
    common::golden_dir();
    let tmp = common::tempdir();
    let sensor = narrow32_sensor(tmp.path());
    let (s1, s2) = (tmp.path().join("s1"), tmp.path().join("s2"));
    simulate(&sensor, seed, "1", frames, &s1);
    simulate(&sensor, seed, "2", frames, &s2);
    (tmp, sensor, s1, s2)
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// `train --lateral-shift`'s views: a scan whose sensor is moved sideways by the offset to a scan
/// of a later pass in the next lane (within 1 m along the street), heading the same way or the
/// opposite (that scan's image rolled by their yaw difference), looks like that scan (mean range
/// difference over the pixels both see) more than unmoved or moved the other way.
fn moved_views_look_like_the_next_lane(sensor: &Path, a: &Sequence, b: &Sequence) {
    use overlapd::scan::{decode_file, DecodeLimits, Decoded, Preprocess, SensorProfile};
    let pre = Preprocess { sensor: SensorProfile::from_toml_file(sensor).unwrap(), ..Preprocess::default() };
    let image = |path: &Path, dy: f64| {
        let Decoded::Cloud(mut c) = decode_file(path, &DecodeLimits::default()).unwrap() else {
            panic!("{} is not a point cloud", path.display())
        };
        overlapd::train::augment::move_sensor_sideways(&mut c, dy as f32);
        pre.image("moved", Decoded::Cloud(c)).unwrap()
    };
    let difference = |x: &[f32], y: &[f32]| {
        let both: Vec<f64> =
            x.iter().zip(y).filter(|(p, q)| **p > 0.0 && **q > 0.0).map(|(p, q)| (p - q).abs() as f64).collect();
        both.iter().sum::<f64>() / both.len() as f64
    };
    let dot = |u: [f64; 3], v: [f64; 3]| (0..3).map(|k| u[k] * v[k]).sum::<f64>();
    let x_axis = |f: &overlapd::eval::dataset::Frame| [f.pose[0][0], f.pose[1][0], f.pose[2][0]];
    let mut pairs = 0;
    for fa in &a.frames {
        // a later pass of session 1 (a U-turn, a loop) or session 2
        let next_lane = a.frames.iter().filter(|f| f.index > fa.index + 10).chain(&b.frames).find_map(|fb| {
            let d = [0, 1, 2].map(|k| fb.position()[k] - fa.position()[k]);
            let (lateral, along) = (dot(d, fa.y_axis()), dot(d, x_axis(fa)));
            let heading = dot(x_axis(fa), x_axis(fb));
            (lateral.abs() > 2.5 && lateral.abs() < 5.0 && along.abs() < 1.0 && heading.abs() > 0.98).then_some((
                fb,
                lateral,
                heading < 0.0,
            ))
        });
        let Some((fb, lateral, reverse)) = next_lane else { continue };
        // the other scan in this one's heading: rolled by their yaw difference
        let target = image(&fb.path, 0.0);
        let yaw = dot(x_axis(fb), fa.y_axis()).atan2(dot(x_axis(fb), x_axis(fa)));
        let roll = (-yaw / std::f64::consts::TAU * target.w as f64).round() as i64;
        let target = target.rolled(roll.rem_euclid(target.w as i64) as usize).data;
        let moved = difference(&image(&fa.path, lateral).data, &target);
        let unmoved = difference(&image(&fa.path, 0.0).data, &target);
        let wrong_way = difference(&image(&fa.path, -lateral).data, &target);
        assert!(
            moved < 0.7 * unmoved && moved < 0.7 * wrong_way,
            "frame {} moved {lateral:.2} m to {} (reverse: {reverse}): {moved:.3} m per pixel, \
             unmoved {unmoved:.3}, the other way {wrong_way:.3}",
            fa.index,
            fb.path.display()
        );
        pairs += 1;
        if pairs == 5 {
            break;
        }
    }
    assert!(pairs > 0, "no scans of the two sessions in neighbouring lanes");
}

/// `simulate --route-session 1 --lane-offset 3.5` in session 3's world: session 1's drive one lane
/// to its left, pose for pose (3.5 m along each pose's left axis, the same heading), another
/// session's cars and noise, and scans that look like session 1's moved by the offset; the
/// option's bad values named.
fn the_next_lane_is_the_same_drive_moved_left(sensor: &Path, s1: &Path, a: &Sequence, dir: &Path) {
    use overlapd::scan::{decode_file, DecodeLimits, Decoded, Preprocess, SensorProfile};
    let lane = dir.join("s3-route1-left3.5");
    let next_lane = |out: &Path| {
        let mut c = overlapd();
        c.args(["simulate", "--seed", "3", "--session", "3", "--route-session", "1", "--lane-offset", "3.5"]);
        c.args(["--frames", "30", "--step", "2", "--sensor"]).arg(sensor).arg("--out").arg(out);
        c
    };
    run(&mut next_lane(&lane));
    let meta = json(&lane.join("simulation.json"));
    assert_eq!((meta["session"].as_u64(), meta["route_session"].as_u64()), (Some(3), Some(1)));
    assert_eq!(meta["lane_offset_m"], 3.5);
    let again = dir.join("s3-again");
    run(&mut next_lane(&again));
    assert_eq!(
        std::fs::read(lane.join("velodyne/000007.bin")).unwrap(),
        std::fs::read(again.join("velodyne/000007.bin")).unwrap(),
        "deterministic"
    );
    let c = Sequence::open(&lane, PoseFrame::Absolute, None).unwrap();
    assert_eq!(c.frames.len(), 30);
    let dot = |u: [f64; 3], v: [f64; 3]| (0..3).map(|k| u[k] * v[k]).sum::<f64>();
    let pre = Preprocess { sensor: SensorProfile::from_toml_file(sensor).unwrap(), ..Preprocess::default() };
    let image = |path: &Path, dy: f32| {
        let Decoded::Cloud(mut cloud) = decode_file(path, &DecodeLimits::default()).unwrap() else {
            panic!("{} is not a point cloud", path.display())
        };
        overlapd::train::augment::move_sensor_sideways(&mut cloud, dy);
        pre.image("view", Decoded::Cloud(cloud)).unwrap().data
    };
    let difference = |x: &[f32], y: &[f32]| {
        let both: Vec<f64> =
            x.iter().zip(y).filter(|(p, q)| **p > 0.0 && **q > 0.0).map(|(p, q)| (p - q).abs() as f64).collect();
        both.iter().sum::<f64>() / both.len() as f64
    };
    for (fa, fc) in a.frames.iter().zip(&c.frames) {
        let d = [0, 1, 2].map(|k| fc.position()[k] - fa.position()[k]);
        assert!((dot(d, fa.y_axis()) - 3.5).abs() < 1e-3, "frame {}: {d:?} is not 3.5 m to the left", fa.index);
        assert!((planar_distance(fc.position(), fa.position()) - 3.5).abs() < 1e-3, "frame {}", fa.index);
        assert!(dot(fa.y_axis(), fc.y_axis()) > 1.0 - 1e-9, "frame {}: the heading is kept", fa.index);
    }
    assert_ne!(
        std::fs::read(lane.join("velodyne/000007.bin")).unwrap(),
        std::fs::read(s1.join("velodyne/000007.bin")).unwrap()
    );
    for k in [3, 12, 21] {
        let rendered = image(&c.frames[k].path, 0.0);
        let moved = difference(&image(&a.frames[k].path, 3.5), &rendered);
        let unmoved = difference(&image(&a.frames[k].path, 0.0), &rendered);
        assert!(moved < 0.7 * unmoved, "frame {k}: moved {moved:.3} m per pixel, unmoved {unmoved:.3}");
    }
    for (flag, value, want) in [
        ("--lane-offset", "11", "at most 10.4 m"),
        ("--lane-offset", "NaN", "--lane-offset"),
        ("--route-session", "0", "numbered from 1"),
        ("--max-range", "50", "--scans range-images"),
        ("--scans", "voxels", "range-images"),
    ] {
        let e = fails(
            overlapd().args(["simulate", "--frames", "2", &format!("{flag}={value}"), "--out"]).arg(dir.join("bad")),
        );
        assert!(e.contains(flag) && e.contains(want), "{flag} {value}: {e}");
    }
    let e = fails(
        overlapd()
            .args(["simulate", "--frames", "2", "--scans", "range-images", "--max-range=-1", "--out"])
            .arg(dir.join("bad")),
    );
    assert!(e.contains("--max-range") && e.contains("positive"), "{e}");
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
    moved_views_look_like_the_next_lane(&sensor, &a, &b);
    the_next_lane_is_the_same_drive_moved_left(&sensor, &s1, &a, tmp.path());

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
    // query by query: every 10th scan of session 2, each method's first candidate, and Recall@1
    // again from the rows (a true reference is one within 10 m, so exactly the near first ones)
    let csv = std::fs::read_to_string(out.join("queries.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 40, "400 scans, every 10th a query");
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r.len(), header.len(), "row {i}: {r:?}");
        assert_eq!(r[0], (10 * i).to_string(), "the query's frame number");
    }
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("{name}: {header:?}"));
    for (m, report) in [("model", &r), ("scan_context", base)] {
        let (ok, near, dir) = (col(&format!("{m}_correct")), col(&format!("{m}_top1_m")), col("direction"));
        let answered: Vec<&Vec<&str>> = rows.iter().filter(|r| !r[dir].is_empty()).collect();
        assert_eq!(answered.len() as u64, report["num_queries"].as_u64().unwrap(), "{m}");
        let hits = answered.iter().filter(|r| r[ok] == "true").count();
        let r1 = report["recall_at_1"].as_f64().unwrap();
        assert!((hits as f64 / answered.len() as f64 - r1).abs() < 1e-9, "{m}: {hits} rows right, Recall@1 {r1}");
        for row in &answered {
            let m_away: f64 = row[near].parse().unwrap();
            // (metres are written to the millimetre)
            assert!((m_away - 10.0).abs() < 1e-3 || (row[ok] == "true") == (m_away < 10.0), "{m}: {row:?}");
        }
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
    // validation takes most of a run this small, so only the runs that check it validate
    let train_with = |loss: &str, epochs: &str, out: &Path| {
        let mut c = overlapd();
        c.args(["train", "--loss", loss, "--train", &group, "--sensor"]).arg(&sensor);
        c.args(["--batch-places", "4", "--max-tuples", "3", "--lr", "1e-4", "--warmup", "2", "--clip-grad", "10"]);
        c.args(["--epochs", epochs]).arg("--out").arg(out);
        c
    };
    let train = |epochs: &str, out: &Path| train_with("batch-hard", epochs, out);
    let validated = |epochs: &str, out: &Path| {
        let mut c = train(epochs, out);
        c.args(["--val-every", "3", "--val-query"]).arg(&s2).arg("--val").arg(&s1);
        c
    };
    let full = tmp.path().join("full");
    run(&mut validated("2", &full));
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

    // one epoch, then a resumed second, neither validated: the same batches and losses (so
    // validating does not touch the run either)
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

    // the same sessions simulated as range images (what the recipe trains on): the same run,
    // bit for bit; what needs the points refuses them by name
    let ranged = |s: &str| {
        let dir = tmp.path().join(format!("s{s}-range"));
        simulate_with(&sensor, "4", s, "150", &dir, &["--scans", "range-images"]);
        dir
    };
    let (r1, r2) = (ranged("1"), ranged("2"));
    assert!(r1.join("velodyne/000149.npy").is_file() && !r1.join("velodyne/000149.bin").exists());
    let train_images = |out: &Path| {
        let mut c = overlapd();
        c.args(["train", "--loss", "batch-hard", "--train", &format!("{},{}", r1.display(), r2.display()), "--sensor"]);
        c.arg(&sensor).args(["--batch-places", "4", "--max-tuples", "3", "--lr", "1e-4", "--warmup", "2"]);
        c.args(["--clip-grad", "10", "--epochs", "2", "--out"]).arg(out);
        c
    };
    let images = tmp.path().join("images");
    run(&mut train_images(&images));
    let r = losses(&json(&images.join("train.json")));
    assert_eq!(r.len(), a.len());
    for (i, (x, y)) in a.iter().zip(&r).enumerate() {
        assert_eq!(x.to_bits(), y.to_bits(), "step {i}: {x} on points, {y} on range images");
    }
    let e = fails(train_images(&tmp.path().join("shifted")).args(["--lateral-shift", "3"]));
    assert!(e.contains("000000.npy") && e.contains("--lateral-shift") && e.contains("--scans points"), "{e}");
    let e = fails(
        overlapd()
            .args(["eval", "--weights", "random:7", "--sensor"])
            .arg(&sensor)
            .arg(&r1)
            .arg("--out")
            .arg(tmp.path().join("gt")),
    );
    assert!(e.contains(".npy") && e.contains("range images"), "{e}");

    // a cross-batch memory: the same first step (the memory is empty), then negatives at least
    // as hard as the batch's alone, some of them from the memory
    let mem = tmp.path().join("mem");
    run(train("1", &mem).args(["--memory", "16", "--memory-from", "1", "--memory-mining", "hardest"]));
    let m = json(&mem.join("train.json"));
    assert_eq!(m["settings"]["memory"], serde_json::json!({"size": 16, "from_step": 1, "mining": "hardest"}));
    let ml = losses(&m);
    assert!((ml[0] - a[0]).abs() <= 1e-6 * a[0].abs().max(1.0), "step 0: {} with memory, {} without", ml[0], a[0]);
    assert!(ml[1] >= a[1] - 1e-6, "step 1: the memory's negatives only add candidates: {} < {}", ml[1], a[1]);
    let from_memory: Vec<u64> =
        m["steps"].as_array().unwrap().iter().map(|s| s["memory_negatives"].as_u64().unwrap()).collect();
    assert_eq!(from_memory[0], 0, "nothing in memory at step 0");
    assert!(from_memory[1..].iter().sum::<u64>() > 0, "no hardest negative from the memory: {from_memory:?}");
    assert!(json(&full.join("train.json"))["steps"][0].get("memory_negatives").is_none());

    // P x K batches on column subsamples: recorded in the settings, and kept by a resume
    let pk = tmp.path().join("pk");
    let out = validated("1", &pk)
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
    // subsampled columns for the first half of the run (3 of 6 planned steps), then whole images
    let tail = tmp.path().join("tail");
    run(train("2", &tail).args(["--keep-columns", "0.5", "--keep-columns-until", "0.5"]));
    let l = json(&tail.join("train.json"));
    assert_eq!(l["settings"]["keep_columns_until"], 0.5);
    let columns: Vec<u64> = l["steps"].as_array().unwrap().iter().map(|s| s["columns"].as_u64().unwrap()).collect();
    assert_eq!(columns, [225, 225, 225, 450, 450, 450]);
    assert!(json(&full.join("train.json"))["steps"][0].get("columns").is_none(), "whole images: not logged");
    // a cool-down over the second half of the run (3 of 6 planned steps): the rate holds after
    // the warm-up, then falls linearly; until it falls, the run's steps are the constant rate's
    let cool = tmp.path().join("cool");
    run(train("2", &cool).args(["--lr-decay", "linear", "--lr-decay-from", "0.5"]));
    let l = json(&cool.join("train.json"));
    assert_eq!(l["settings"]["lr_decay_from"], 0.5);
    let lrs: Vec<f64> = l["steps"].as_array().unwrap().iter().map(|s| s["lr"].as_f64().unwrap()).collect();
    let want = [0.5e-4, 1e-4, 1e-4, 1e-4, 1e-4 * 2.0 / 3.0, 1e-4 / 3.0];
    assert!(lrs.iter().zip(want).all(|(x, y)| (x - y).abs() < 1e-12), "{lrs:?}");
    assert_eq!(losses(&l)[..5], losses(&json(&full.join("train.json")))[..5], "the same steps until the decay's first");
    // no decay to start, or one that starts at the end
    for (decay, from) in [("none", "0.5"), ("linear", "1")] {
        let e = fails(train("1", &tmp.path().join("x")).args(["--lr-decay", decay, "--lr-decay-from", from]));
        assert!(e.contains("--lr-decay-from"), "--lr-decay {decay} --lr-decay-from {from}: {e}");
    }
    for (flag, v) in [
        ("--keep-columns", "0"),
        ("--keep-columns", "1.5"),
        ("--keep-columns-until", "0"),
        ("--keep-columns-until", "1.2"),
        ("--place-views", "1"),
        ("--positive-min-distance", "7"),
    ] {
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
    // with a memory: the same first step, then its rows weigh in as negatives
    let msm = tmp.path().join("ms-memory");
    run(train_with("multi-similarity", "1", &msm).args(["--memory", "16", "--memory-from", "1"]));
    let m = json(&msm.join("train.json"));
    assert_eq!(m["settings"]["memory"], serde_json::json!({"size": 16, "from_step": 1}));
    let (x, y) = (losses(&l), losses(&m));
    assert!((x[0] - y[0]).abs() <= 1e-6 * x[0].abs().max(1.0), "step 0: {} without, {} with", x[0], y[0]);
    assert!(y[1] > x[1], "step 1: more negatives, more loss: {} without, {} with", x[1], y[1]);
    assert!(m["steps"][1]["memory_negatives"].as_u64().unwrap() > 0, "{}", m["steps"][1]);
    let e = fails(train_with("multi-similarity", "2", &ms).args(["--ms-beta", "20", "--resume"]).arg(ms.join("last")));
    assert!(e.contains("other settings") && e.contains("multi_similarity"), "{e}");
    for (flag, v) in [("--ms-beta", "0"), ("--ms-alpha", "-1"), ("--ms-epsilon", "-0.1")] {
        let e = fails(train_with("multi-similarity", "1", &tmp.path().join("x")).arg(format!("{flag}={v}")));
        assert!(e.contains(flag), "{flag} {v}: {e}");
    }

    // batch-hard on Euclidean distances: recorded (only when not squared), another loss on the
    // same first batch, kept by a resume, refused with the losses it is not a setting of
    let eu = tmp.path().join("euclidean");
    run(train("1", &eu).args(["--distance", "euclidean"]));
    let l = json(&eu.join("train.json"));
    assert_eq!(l["settings"]["distance"], "euclidean");
    assert!(json(&full.join("train.json"))["settings"].get("distance").is_none());
    let x = losses(&l);
    assert_eq!(x.len(), 3);
    // the same first batch and hardest pairs, measured otherwise
    assert!((x[0] - a[0]).abs() > 1e-4, "step 0: {} on distances, {} on squared ones", x[0], a[0]);
    assert!(x.iter().all(|v| v.is_finite() && *v >= 0.0), "{x:?}");
    let e = fails(train("2", &eu).arg("--resume").arg(eu.join("last")));
    assert!(e.contains("other settings") && e.contains("distance"), "{e}");
    let e = fails(train_with("multi-similarity", "1", &tmp.path().join("x")).args(["--distance", "euclidean"]));
    assert!(e.contains("--distance euclidean") && e.contains("--loss batch-hard"), "{e}");

    // views from beside the scans: recorded in the settings, the same views on every run, and
    // not the scans as taken
    let side = |out: &Path| {
        let mut c = train("1", out);
        c.args(["--lateral-shift", "3.5", "--lateral-shift-probability", "1"]);
        c
    };
    let (sa, sb) = (tmp.path().join("side-a"), tmp.path().join("side-b"));
    run(&mut side(&sa));
    run(&mut side(&sb));
    let l = json(&sa.join("train.json"));
    assert_eq!(l["settings"]["lateral_shift"], serde_json::json!({"max": 3.5, "probability": 1.0}));
    let (x, y) = (losses(&l), losses(&json(&sb.join("train.json"))));
    assert_eq!(x.len(), 3);
    for (i, (x, y)) in x.iter().zip(&y).enumerate() {
        assert!((x - y).abs() <= 1e-4 * x.abs().max(1.0), "step {i}: {x}, then {y}");
    }
    assert!((x[0] - a[0]).abs() > 1e-3, "moved views give another first loss than the scans: {} and {}", x[0], a[0]);
    let bad: [(&[&str], &str); 3] = [
        (&["--lateral-shift=-1"], "--lateral-shift"),
        (&["--lateral-shift=2", "--lateral-shift-probability=0"], "--lateral-shift-probability"),
        (&["--lateral-shift=2", "--lateral-shift-probability=1.5"], "--lateral-shift-probability"),
    ];
    for (args, flag) in bad {
        let e = fails(train("1", &tmp.path().join("x")).args(args));
        assert!(e.contains(&format!("{flag} must be")), "{args:?}: {e}");
    }
    // the triplet loss (the default) on one sequence, refusing a batch loss's flag
    let triplet_fails = |flag: &str, value: &str| {
        fails(
            overlapd()
                .args(["train", "--train"])
                .arg(&s1)
                .args([flag, value, "--sensor"])
                .arg(&sensor)
                .arg("--out")
                .arg(tmp.path().join("x")),
        )
    };
    let e = triplet_fails("--distance", "euclidean");
    assert!(e.contains("--distance euclidean") && e.contains("batch-hard"), "{e}");
    let e = triplet_fails("--lateral-shift", "2");
    assert!(e.contains("--lateral-shift") && e.contains("batch-hard"), "{e}");
    // the memory is for the batch losses, its mining for batch-hard's memory
    let e = triplet_fails("--memory", "16");
    assert!(e.contains("--memory is for") && e.contains("batch-hard"), "{e}");
    let e = fails(train("1", &tmp.path().join("x")).args(["--memory-mining", "hardest"]));
    assert!(e.contains("--memory-mining hardest") && e.contains("--memory N"), "{e}");
    let e = fails(train_with("multi-similarity", "1", &tmp.path().join("x")).args([
        "--memory",
        "16",
        "--memory-mining",
        "semi-hard",
    ]));
    assert!(e.contains("--memory-mining semi-hard"), "{e}");

    // groups are for the batch losses
    let e = fails(
        overlapd().args(["train", "--train", &group, "--sensor"]).arg(&sensor).arg("--out").arg(tmp.path().join("x")),
    );
    assert!(e.contains("batch-hard"), "{e}");
}

/// The shipped recipe (`models/city-kitti64.toml`) through `overlapd train --recipe`, end to end
/// at a smoke test's size (`--set`: two cities of 150 frames of the narrow sensor, three steps of
/// 8 images, a training city as the validation city): it simulates, trains, keeps and validates
/// its weights, and records the file and the overrides; and it refuses what it cannot use,
/// naming it. (The narrow sensor keeps the test's files to about a tenth of kitti64's: CI
/// machines may have a small temporary directory.)
#[test]
fn the_training_recipe_runs_end_to_end_at_a_small_size() {
    common::golden_dir();
    let tmp = common::tempdir();
    let sensor = narrow32_sensor(tmp.path());
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/city-kitti64.toml");
    let small = [
        "cities.seeds=[101, 102]".to_string(),
        "validation.seed=101".into(),
        "validation.frames=150".into(),
        "validation.step=4.0".into(),
        "cities.frames=150".into(),
        "train.epochs=1".into(),
        "train.max_tuples=3".into(),
        "train.batch_places=4".into(),
        "budget_minutes=30".into(),
        format!("train.sensor=\"{}\"", sensor.display()),
    ];
    let recipe = |out: &Path, more: &[&str]| {
        let mut c = overlapd();
        c.args(["train", "--recipe"]).arg(&file).arg("--out").arg(out);
        for s in small.iter().map(String::as_str).chain(more.iter().copied()) {
            c.args(["--set", s]);
        }
        c
    };
    let out = tmp.path().join("recipe");
    let printed = run(&mut recipe(&out, &[]));
    assert!(printed.contains("weights.safetensors") && printed.contains("step 3"), "{printed}");
    let log = json(&out.join("train.json"));
    assert_eq!(log["settings"]["loss"], "batch-hard");
    assert_eq!(log["settings"]["batch_places"], 4);
    assert_eq!(log["settings"]["pos_radius"], 10.0);
    assert_eq!(log["settings"]["positive_gap"], 20, "80 m of frames 4 m apart");
    assert_eq!(log["settings"]["vlad_init"], "kmeans");
    assert_eq!(log["settings"]["lr_decay"], "linear", "a cool-down over the last fifth");
    assert_eq!(log["settings"]["lr_decay_from"], 0.8);
    // half of each image's columns for the first 80% of the time, on euclidean distances
    assert_eq!(log["settings"]["distance"], "euclidean");
    assert_eq!(log["settings"]["keep_columns"], 225, "half of the narrow sensor's 450 columns");
    assert_eq!(log["settings"]["keep_columns_until"], 0.8);
    // precision auto: bf16 products where the CPU has AVX512-BF16 (and BW, DQ), else f32 (recorded
    // only when not f32)
    let cpu = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let flag = |f: &str| cpu.split_whitespace().any(|w| w == f);
    let bf16 = flag("avx512_bf16") && flag("avx512bw") && flag("avx512dq");
    assert_eq!(
        log["settings"].get("precision").and_then(|p| p.as_str()),
        bf16.then_some("bf16"),
        "{}",
        log["settings"]
    );
    assert_eq!(log["vlad_init"]["images"], 100, "k-means over 100 training images: {}", log["vlad_init"]);
    assert_eq!(log["steps"].as_array().unwrap().len(), 3);
    assert_eq!(log["recipe"]["keep"], "last");
    assert_eq!(log["recipe"]["overrides"].as_array().unwrap().len(), small.len());
    let sha = log["recipe"]["sha256"].as_str().unwrap();
    assert_eq!(sha.len(), 64);
    let r = log["recipe"]["val_recall_at_1"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&r), "{r}");
    assert!(log["recipe"]["wall_s"].as_f64().unwrap() > 0.0);
    // the weights load and describe a scan of the cities they were trained on
    // (the recipe simulates range images)
    let scan = out.join("data/city101-s1-narrow32-range/velodyne/000000.npy");
    let npy = tmp.path().join("d.npy");
    run(overlapd()
        .args(["describe", "--weights"])
        .arg(out.join("weights.safetensors"))
        .arg("--sensor")
        .arg(&sensor)
        .arg("--out")
        .arg(&npy)
        .arg(&scan));
    assert!(std::fs::metadata(&npy).unwrap().len() > 256 * 4);

    // (the validation city is a training city here: another frame count or step is refused)
    let bad: [(&str, &str); 11] = [
        ("train.loss=\"contrastive\"", "contrastive"),
        ("keep=\"best\"", "val_every"),
        ("train.distance=\"cosine\"", "cosine"),
        ("train.vlad_init=\"random\"", "random"),
        ("cities.seeds=[101, 1001]", "1001"),
        ("keep=\"median\"", "median"),
        ("train.sensor=\"velodyne128\"", "velodyne128"),
        ("validation.frames=100", "validation.seed"),
        ("cities.step=0", "cities.step"),
        ("cities.scans=\"voxels\"", "voxels"),
        ("train.lateral_shift=4.0", "points"),
    ];
    for (set, named) in bad {
        let extra = if set.starts_with("keep=\"best") { vec![set, "train.val_every=0"] } else { vec![set] };
        let e = fails(&mut recipe(&tmp.path().join("x"), &extra));
        assert!(e.contains(named), "{set}: {e}");
    }
    // a flag beside --recipe is refused: the file holds the settings
    let e = fails(recipe(&tmp.path().join("x"), &[]).args(["--lr", "0.1"]));
    assert!(e.contains("--set train."), "{e}");
}

/// `scripts/lib.sh`'s `simulate_cached`, which the recipe and the held-out script simulate
/// through: a folder holding a finished simulation of the same seed, session, frames and step is
/// reused as it is; one of another step (or session, or frame count) is simulated again, never
/// taken for the one asked for.
#[test]
fn a_cached_simulation_is_reused_only_for_the_same_drive() {
    common::golden_dir();
    let tmp = common::tempdir();
    let sensor = narrow32_sensor(tmp.path());
    let lib = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/lib.sh");
    let dir = tmp.path().join("city");
    let cached = |session: &str, frames: &str, step: &str| {
        run(std::process::Command::new("bash")
            .arg("-c")
            .arg(r#". "$0"; simulate_cached "$1" 5 "$2" "$3" "$4" "$5" --sensor "$6" --scans range-images"#)
            .arg(&lib)
            .arg(env!("CARGO_BIN_EXE_overlapd"))
            .args([session, frames, step])
            .arg(&dir)
            .arg(&sensor));
        let sim = json(&dir.join("simulation.json"));
        let poses = std::fs::read_to_string(dir.join("poses.txt")).unwrap();
        let modified = std::fs::metadata(dir.join("velodyne/000000.npy")).unwrap().modified().unwrap();
        (sim, poses, modified)
    };
    let (sim, poses, first) = cached("1", "3", "2");
    assert_eq!(
        (sim["session"].as_u64(), sim["frames"].as_u64(), sim["step_m"].as_f64()),
        (Some(1), Some(3), Some(2.0))
    );
    // the same drive again: the same files, not written again
    let (_, again, modified) = cached("1", "3", "2");
    assert_eq!((again, modified), (poses.clone(), first));
    // another step, session or frame count: simulated again, as asked
    for (session, frames, step) in [("1", "3", "4"), ("2", "3", "4"), ("2", "4", "4")] {
        let (sim, other, _) = cached(session, frames, step);
        let want = (session.parse::<u64>().ok(), frames.parse::<u64>().ok(), step.parse::<f64>().ok());
        assert_eq!((sim["session"].as_u64(), sim["frames"].as_u64(), sim["step_m"].as_f64()), want);
        assert_ne!(other, poses, "{session} {frames} {step}");
        assert_eq!(std::fs::read_dir(dir.join("velodyne")).unwrap().count().to_string(), frames);
    }
}

/// `scripts/eval-heldout.sh`, the held-out check, on one small city of the narrow sensor: its
/// tables (place recognition beside Scan Context, the failures by direction and lane, loop
/// closure within session 1, the recognition targets) agree with the evaluations' report.json
/// files; a rerun reuses them; and it refuses settings it cannot use, naming them.
#[test]
fn the_held_out_check_tables_every_target_from_its_reports() {
    common::golden_dir();
    let tmp = common::tempdir();
    let sensor = narrow32_sensor(tmp.path());
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/eval-heldout.sh");
    let out = tmp.path().join("heldout");
    let check = |env: &[(&str, &str)], weights: &[&str]| {
        let mut c = std::process::Command::new("bash");
        c.arg(&script).arg(&out).args(weights).env("OVERLAPD", env!("CARGO_BIN_EXE_overlapd")).env("SENSOR", &sensor);
        for (k, v) in [("CITIES", "1001"), ("FRAMES", "200")].iter().chain(env) {
            c.env(k, v);
        }
        c
    };
    let weights = ["r7=random:7", "r8=random:8"];
    let first = check(&[], &weights).output().unwrap();
    let stderr = String::from_utf8_lossy(&first.stderr);
    assert!(first.status.success(), "{stderr}");
    let table = String::from_utf8_lossy(&first.stdout).into_owned();
    assert!(stderr.contains("== r8 on city 1001: loop closure within session 1"), "{stderr}");

    // every number in the tables is a report's, read back here
    let report = |label: &str, what: &str| json(&out.join(format!("eval/{label}/city1001-narrow32{what}/report.json")));
    let (r7, r8) = (report("r7", ""), report("r8", ""));
    let (l7, l8) = (report("r7", "-loop"), report("r8", "-loop"));
    assert_eq!(r7["protocol"], "place recognition");
    assert_eq!(l7["protocol"], "loop closure");
    assert_eq!(r7["baseline"]["recall_at_1"], r8["baseline"]["recall_at_1"], "one Scan Context for both");
    let rows: Vec<Vec<&str>> = table
        .lines()
        .filter(|l| l.starts_with("| "))
        .map(|l| l.trim_matches('|').split(" | ").map(str::trim).collect())
        .collect();
    let row = |first: &str, after: &str| {
        let at = rows.iter().position(|r| r[0].starts_with(after)).unwrap_or_else(|| panic!("{after}: {table}"));
        rows[at..].iter().find(|r| r[0].starts_with(first)).unwrap_or_else(|| panic!("{first}: {table}")).clone()
    };
    let f = |v: &serde_json::Value| format!("{:.3}", v.as_f64().unwrap());
    let city = row("1001 (", "city");
    assert_eq!(city[1], f(&r7["baseline"]["recall_at_1"]), "{table}");
    for (cell, r) in [(&city[2], &r7), (&city[3], &r8)] {
        let d = &r["by_direction"];
        assert_eq!(*cell, format!("{} ({}, {})", f(&r["recall_at_1"]), f(&d["recall_at_1_reverse"]), f(&r["auc"])));
    }
    let lc = row("1001 (", "loop closure");
    assert_eq!(lc[0], format!("1001 ({})", l7["num_queries"]));
    assert_eq!(lc[1], format!("AUC {}, Recall@1 {}", f(&l7["auc"]), f(&l7["recall_at_1"])));
    assert_eq!(lc[2], format!("AUC {}, Recall@1 {}", f(&l8["auc"]), f(&l8["recall_at_1"])));
    let header = row("targets", "targets");
    assert_eq!(
        header[1..6],
        [
            "Recall@1 >= Scan Context",
            "Recall@1 >= 0.90",
            "Recall@1 >= random:7 + 0.15",
            "reverse Recall@1 >= 0.80",
            "loop closure AUC >= 0.90"
        ]
    );
    let x = |v: &serde_json::Value| v.as_f64().unwrap();
    for (label, r, l) in [("r7", &r7, &l7), ("r8", &r8, &l8)] {
        let held = [
            x(&r["recall_at_1"]) >= x(&r["baseline"]["recall_at_1"]),
            x(&r["recall_at_1"]) >= 0.90,
            x(&r["recall_at_1"]) >= x(&r7["recall_at_1"]) + 0.15,
            x(&r["by_direction"]["recall_at_1_reverse"]) >= 0.80,
            x(&l["auc"]) >= 0.90,
        ];
        let want: Vec<String> = held.iter().map(|h| format!("{} / 1", *h as u8)).collect();
        let got = row(label, "targets");
        assert_eq!(got[1..6], want[..], "{label}: {table}");
        assert_eq!(got[6], if held.iter().all(|h| *h) { "1001" } else { "none" }, "{label}: {table}");
    }

    // a rerun evaluates nothing again and prints the same tables
    let again = check(&[], &weights).output().unwrap();
    assert!(again.status.success());
    assert!(!String::from_utf8_lossy(&again.stderr).contains("=="), "{}", String::from_utf8_lossy(&again.stderr));
    assert_eq!(String::from_utf8_lossy(&again.stdout), table);

    let bad: [(&str, &str); 6] = [
        ("CITIES", "1001 999"),
        ("FRAMES", "0"),
        ("STEP", "-2"),
        ("SENSOR", "velodyne128"),
        ("LOOP_CLOSURE", "yes"),
        ("CITIES", "2001x"),
    ];
    for (k, v) in bad {
        let e = fails(&mut check(&[(k, v)], &weights));
        assert!(e.contains(k) && e.contains(v.split(' ').next_back().unwrap()), "{k}={v}: {e}");
    }
    let e = fails(&mut check(&[], &["r7=random:7", "r7=random:8"]));
    assert!(e.contains("r7") && e.contains("twice"), "{e}");
    let e = fails(&mut check(&[], &["gone=no-such.safetensors"]));
    assert!(e.contains("no-such.safetensors"), "{e}");
}
