//! `--precision bf16`'s accuracy contract against the reference's f32 outputs in ../shared/golden:
//! every golden descriptor within 4e-3 max abs of the f32 one and at cosine >= 0.9999, for random
//! and checkpoint weights, both variants and batches; and the fingerprint keeps the two apart.
//! On every CPU: natively where it has AVX512-BF16, emulated elsewhere (the same sums).

use crate::common;
use common::*;
use overlapd::model::{Model, Precision, WeightsSpec, Workspace};
use overlapd::scan::{Preprocess, SensorProfile};

fn pre(sensor: SensorProfile) -> Preprocess {
    Preprocess { sensor, max_range: 80.0, png8: true }
}

fn bf16_model(weights: &str, sensor: SensorProfile) -> Model {
    let m = Model::load(&WeightsSpec::parse(weights).unwrap(), pre(sensor)).unwrap();
    m.with_precision(Precision::Bf16)
}

/// Max abs difference and the smallest cosine over the descriptors (rows of 256).
fn compare(got: &[f32], want: &[f32]) -> (f32, f64) {
    assert_eq!(got.len(), want.len());
    let mut cos = 1f64;
    for (g, w) in got.chunks_exact(256).zip(want.chunks_exact(256)) {
        let dot: f64 = g.iter().zip(w).map(|(a, b)| *a as f64 * *b as f64).sum();
        let ng: f64 = g.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
        let nw: f64 = w.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
        cos = cos.min(dot / (ng * nw));
    }
    (max_abs_diff(got, want), cos)
}

fn check(name: &str, model: &Model, input: &[f32], b: usize, want: &[f32]) -> (f32, f64) {
    let got = model.describe_raw(input, b, &mut Workspace::default());
    let (d, cos) = compare(&got, want);
    assert!(d <= 4e-3, "{name}: bf16 max abs difference {d:e} > 4e-3");
    assert!(cos >= 0.9999, "{name}: bf16 cosine {cos} < 0.9999");
    (d, cos)
}

#[test]
fn bf16_descriptors_are_within_the_contract_of_the_reference() {
    let g = golden();
    let ckpt = golden_dir().join("weights").join("kitti64_seed7.pth.tar");
    let ckpt = ckpt.to_str().unwrap().to_string();
    let mut worst = (0f32, 1f64);
    for weights in ["random:7", ckpt.as_str()] {
        let m = bf16_model(weights, SensorProfile::kitti64());
        let mut cases = vec![
            ("raw50".to_string(), "range_max50.000000".to_string(), 1, "desc_kitti64_seed7_raw50.000000".to_string()),
            ("batch3".into(), "batch3_input".into(), 3, "batch3_kitti64_seed7".into()),
            ("random_input".into(), "random_input_kitti64".into(), 2, "random_desc_kitti64_seed7".into()),
        ];
        for f in FRAMES {
            cases.push((f.to_string(), format!("png8_max80.{f}"), 1, format!("desc_kitti64_seed7.{f}")));
        }
        for (name, input, b, want) in cases {
            let (d, c) = check(&format!("{weights} {name}"), &m, &g[&input].1, b, &g[&want].1);
            worst = (worst.0.max(d), worst.1.min(c));
        }
    }
    let m = bf16_model("random:7", SensorProfile::haomo32());
    check("haomo32 batch2", &m, &g["haomo_input"].1, 2, &g["haomo_desc_seed7"].1);
    eprintln!("kitti64 bf16 against the reference: max abs {:e}, min cosine {}", worst.0, worst.1);
    // bf16 is not f32: a contract that the products really are reduced
    assert!(worst.0 > 1e-6, "bf16 descriptors equal f32's to {:e}: are the products bf16?", worst.0);
}

#[test]
fn the_fingerprint_keeps_bf16_and_f32_descriptors_apart() {
    let f32m = Model::load(&WeightsSpec::parse("random:7").unwrap(), pre(SensorProfile::kitti64())).unwrap();
    let id = f32m.fingerprint.id();
    let canonical = f32m.fingerprint.canonical();
    assert!(!canonical.contains("precision"), "f32 fingerprints keep the form they had: {canonical}");
    let b = bf16_model("random:7", SensorProfile::kitti64());
    assert_ne!(b.fingerprint.id(), id);
    assert!(b.fingerprint.canonical().ends_with(" precision=bf16"));
    // the stored form round-trips, and a stored f32 fingerprint (no precision key) reads as f32
    let json = serde_json::to_string(&b.fingerprint).unwrap();
    let back: overlapd::model::Fingerprint = serde_json::from_str(&json).unwrap();
    assert_eq!(back, b.fingerprint);
    let old = serde_json::to_string(&f32m.fingerprint).unwrap();
    assert!(!old.contains("precision"));
    let back: overlapd::model::Fingerprint = serde_json::from_str(&old).unwrap();
    assert_eq!(back.precision, Precision::F32);
}
