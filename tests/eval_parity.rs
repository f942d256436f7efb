//! Overlap ground truth and the paper's metrics against the reference's own outputs.

use crate::common;
use common::*;
use overlapd::eval::dataset::{PoseFrame, Sequence};
use overlapd::eval::metrics::{loop_closure, Candidates};
use overlapd::eval::overlap::{load_points, overlap, query_image, Normalization, OverlapParams};
use std::collections::BTreeMap;

#[test]
fn overlaps_match_the_reference_com_overlap() {
    let dir = golden_dir();
    let spec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("overlap_kitti00.json")).unwrap()).unwrap();
    let seq = Sequence::open(&dir.join("kitti00"), PoseFrame::FirstFrame, None).unwrap();
    let frame = |i: u64| seq.frames.iter().find(|f| f.index == i as usize).unwrap();
    let pairs = spec["pairs"].as_array().unwrap();
    assert!(pairs.len() >= 16);
    for p in pairs {
        let params = OverlapParams {
            tau: p["tau"].as_f64().unwrap(),
            max_range: p["max_range"].as_f64().unwrap(),
            normalization: match p["normalization"].as_str().unwrap() {
                "query" => Normalization::Query,
                "min" => Normalization::Min,
                other => panic!("normalization {other}"),
            },
            ..OverlapParams::default()
        };
        let (qf, rf) = (frame(p["query"].as_u64().unwrap()), frame(p["reference"].as_u64().unwrap()));
        let q = query_image(&load_points(&qf.path).unwrap(), &params);
        let got = overlap(&q, &qf.pose, &load_points(&rf.path).unwrap(), &rf.pose, &params);
        let want = p["overlap"].as_f64().unwrap();
        assert!((got - want).abs() <= 1e-6, "{p}: got {got}");
    }
}

#[test]
fn plain_lidar_poses_file_gives_the_same_poses() {
    let dir = golden_dir().join("kitti00");
    let seq = Sequence::open(&dir, PoseFrame::FirstFrame, None).unwrap();
    let tmp = common::tempdir();
    let p = tmp.path().join("lidar_poses.txt");
    // write every LiDAR pose the KITTI conversion gives, then read them back as a plain file
    let mut text = String::new();
    let mut by_index = std::collections::BTreeMap::new();
    for f in &seq.frames {
        by_index.insert(f.index, f.pose);
    }
    for i in 0..seq.num_poses {
        let pose = by_index.get(&i).copied().unwrap_or(overlapd::eval::dataset::IDENTITY);
        let v: Vec<String> =
            (0..3).flat_map(|r| (0..4).map(move |c| (r, c))).map(|(r, c)| format!("{:.17e}", pose[r][c])).collect();
        text.push_str(&v.join(" "));
        text.push('\n');
    }
    std::fs::write(&p, text).unwrap();
    let plain = Sequence::open(&dir, PoseFrame::FirstFrame, Some(&p)).unwrap();
    for (a, b) in seq.frames.iter().zip(&plain.frames) {
        assert_eq!(a.index, b.index);
        for r in 0..4 {
            for c in 0..4 {
                assert!((a.pose[r][c] - b.pose[r][c]).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn loop_closure_metrics_match_the_reference_evaluation() {
    let spec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(golden_dir().join("metrics_loop_closure.json")).unwrap()).unwrap();
    let n = spec["num_frames"].as_u64().unwrap() as usize;
    let k = spec["k"].as_u64().unwrap() as usize;
    let gt: Vec<Vec<usize>> = spec["gt"]
        .as_array()
        .unwrap()
        .iter()
        .map(|g| g.as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect())
        .collect();
    let mut cands: BTreeMap<usize, Candidates> = BTreeMap::new();
    for (q, c) in spec["candidates"].as_object().unwrap() {
        let list = c
            .as_array()
            .unwrap()
            .iter()
            .map(|e| (e[0].as_u64().unwrap() as usize, e[1].as_f64().unwrap() as f32))
            .collect();
        cands.insert(q.parse().unwrap(), list);
    }
    let m = loop_closure(n, &gt, &cands, k);
    let e = &spec["expected"];
    let close = |a: f64, b: &serde_json::Value, what: &str| {
        assert!((a - b.as_f64().unwrap()).abs() <= 1e-9, "{what}: {a} vs {b}")
    };
    close(m.auc, &e["auc"], "auc");
    close(m.f1_max, &e["f1_max"], "f1_max");
    close(m.recall_at_1_percent, &e["recall_at_1_percent"], "recall@1%");
    assert_eq!(m.recall_at_1_percent_n as u64, e["recall_at_1_percent_n"].as_u64().unwrap());
    assert_eq!(m.num_queries as u64, e["num_queries"].as_u64().unwrap());
    for (nn, v) in e["recall_at"].as_object().unwrap() {
        close(m.recall_at[&nn.parse::<usize>().unwrap()], v, &format!("recall@{nn}"));
    }
    for (t, v) in e["precision_at_threshold"].as_object().unwrap() {
        close(m.pr_curve[t.parse::<usize>().unwrap()].1, v, &format!("precision@{t}"));
    }
    for (t, v) in e["recall_at_threshold"].as_object().unwrap() {
        close(m.pr_curve[t.parse::<usize>().unwrap()].2, v, &format!("recall@{t}"));
    }
}
