//! End to end: simulate a drive with a reverse revisit, evaluate loop closure with random
//! weights, and compare with a control whose descriptors are shuffled (what chance gives).

use crate::common;
use common::*;
use std::path::Path;

fn report(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap()
}

#[test]
fn simulated_loop_closure_beats_a_shuffled_control() {
    common::golden_dir();
    let tmp = common::tempdir();
    let seq = tmp.path().join("town");
    // 3 laps of 2 m steps: forward, a lane over, then reverse
    run(overlapd()
        .args([
            "simulate", "--world", "town", "--frames", "330", "--step", "2", "--sensor", "haomo32", "--seed", "3",
            "--out",
        ])
        .arg(&seq));
    // deterministic: the same seed writes the same bytes
    let again = tmp.path().join("again");
    run(overlapd()
        .args([
            "simulate", "--world", "town", "--frames", "3", "--step", "2", "--sensor", "haomo32", "--seed", "3",
            "--out",
        ])
        .arg(&again));
    assert_eq!(
        std::fs::read(seq.join("velodyne/000002.bin")).unwrap(),
        std::fs::read(again.join("velodyne/000002.bin")).unwrap()
    );

    let scans: Vec<_> = (0..330).map(|k| seq.join(format!("velodyne/{k:06}.bin"))).collect();
    let desc = tmp.path().join("desc.npy");
    run(overlapd().args(["describe", "--weights", "random:7", "--sensor", "haomo32", "--out"]).arg(&desc).args(&scans));
    let real = tmp.path().join("real");
    let table = run(overlapd()
        .args(["eval", "--sensor", "haomo32", "--descriptors"])
        .arg(&desc)
        .arg("--out")
        .arg(&real)
        .arg(&seq));
    assert!(table.contains("Recall@1"), "{table}");
    for f in ["report.json", "pr_curve.png", "recall_at_n.png"] {
        assert!(real.join(f).is_file(), "{f}");
    }
    let r = report(&real);
    for k in ["auc", "f1_max", "recall_at_1", "recall_at_1_percent", "recall_at", "num_queries"] {
        assert!(!r[k].is_null(), "report.json has {k}");
    }
    assert!(r["num_queries"].as_u64().unwrap() > 50, "the revisits give true loops: {r}");

    // control: the same descriptors, rows shuffled
    let bytes = std::fs::read(&desc).unwrap();
    let rows: Vec<f32> = npyz::NpyFile::new(&bytes[..]).unwrap().into_vec().unwrap();
    let mut order: Vec<usize> = (0..330).collect();
    let mut s = 12345u64;
    for i in (1..order.len()).rev() {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        order.swap(i, (s >> 33) as usize % (i + 1));
    }
    let shuffled: Vec<f32> = order.iter().flat_map(|&i| rows[i * 256..(i + 1) * 256].to_vec()).collect();
    let sdesc = tmp.path().join("shuffled.npy");
    overlapd::scan::decode::write_npy_f32(&sdesc, &[330, 256], &shuffled).unwrap();
    let control = tmp.path().join("control");
    run(overlapd()
        .args(["eval", "--sensor", "haomo32", "--descriptors"])
        .arg(&sdesc)
        .arg("--out")
        .arg(&control)
        .arg(&seq));
    let c = report(&control);
    let (r1, c1) = (r["recall_at_1"].as_f64().unwrap(), c["recall_at_1"].as_f64().unwrap());
    assert!(r1 >= 0.5 && r1 > c1 + 0.3, "Recall@1 {r1} vs shuffled control {c1}");
    // the ground truth was cached next to the sequence by the first run
    assert!(seq.join("overlapd-gt").read_dir().unwrap().count() >= 1);
}
