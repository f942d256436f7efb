//! Descriptors and activations against the reference model's outputs in ../shared/golden, with
//! random:SEED weights and with the real torch.save checkpoint.

use crate::common;
use common::*;
use overlapd::model::{weights::random_tensor, Model, Variant, Weights, WeightsSpec, Workspace, DESC_DIM};
use overlapd::scan::{Preprocess, SensorProfile};
use std::collections::HashMap;

fn pre(sensor: SensorProfile) -> Preprocess {
    Preprocess { sensor, max_range: 80.0, png8: true }
}

fn describe(model: &Model, input: &[f32], b: usize) -> Vec<f32> {
    model.describe_raw(input, b, &mut Workspace::default())
}

fn check(name: &str, got: &[f32], want: &[f32]) {
    let d = max_abs_diff(got, want);
    assert!(d <= 1e-5, "{name}: max abs difference {d:e} > 1e-5");
}

#[test]
fn random_weights_match_the_spot_values() {
    let spec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(golden_dir().join("random_weights.json")).unwrap()).unwrap();
    let seed = spec["seed"].as_u64().unwrap();
    for (name, t) in spec["tensors"].as_object().unwrap() {
        let shape: Vec<usize> = t["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        let v = random_tensor(name, &shape, seed);
        for (i, want) in t["first8"].as_array().unwrap().iter().enumerate() {
            assert_eq!(v[i], want.as_f64().unwrap() as f32, "{name}[{i}]");
        }
        let sum: f64 = v.iter().map(|&x| x as f64).sum();
        let want = t["sum"].as_f64().unwrap();
        assert!((sum - want).abs() <= 1e-9 * want.abs().max(1.0), "{name}: sum {sum} != {want}");
    }
}

fn kitti_models() -> Vec<(String, Model)> {
    let ckpt = golden_dir().join("weights").join("kitti64_seed7.pth.tar");
    vec![
        (
            "random:7".into(),
            Model::load(&WeightsSpec::parse("random:7").unwrap(), pre(SensorProfile::kitti64())).unwrap(),
        ),
        ("pth.tar".into(), Model::load(&WeightsSpec::File(ckpt), pre(SensorProfile::kitti64())).unwrap()),
    ]
}

#[test]
fn kitti64_descriptors_match_the_reference_with_random_and_checkpoint_weights() {
    let g = golden();
    for (src, model) in kitti_models() {
        for frame in FRAMES {
            let d = describe(&model, &g[&format!("png8_max80.{frame}")].1, 1);
            check(&format!("{src} desc_kitti64_seed7.{frame}"), &d, &g[&format!("desc_kitti64_seed7.{frame}")].1);
        }
        let d = describe(&model, &g["range_max50.000000"].1, 1);
        check(&format!("{src} raw50"), &d, &g["desc_kitti64_seed7_raw50.000000"].1);
        let d = describe(&model, &g["batch3_input"].1, 3);
        check(&format!("{src} batch3"), &d, &g["batch3_kitti64_seed7"].1);
        let d = describe(&model, &g["random_input_kitti64"].1, 2);
        check(&format!("{src} random_input"), &d, &g["random_desc_kitti64_seed7"].1);
    }
}

#[test]
fn checkpoint_and_random_weights_have_the_same_fingerprint() {
    let m = kitti_models();
    assert_eq!(m[0].1.fingerprint, m[1].1.fingerprint);
    assert!(m[0].1.untrained && !m[1].1.untrained);
    let other = Model::load(&WeightsSpec::parse("random:8").unwrap(), pre(SensorProfile::kitti64())).unwrap();
    assert_ne!(other.fingerprint.id(), m[0].1.fingerprint.id());
    let raw = Model::load(
        &WeightsSpec::parse("random:7").unwrap(),
        Preprocess { png8: false, ..pre(SensorProfile::kitti64()) },
    )
    .unwrap();
    assert_ne!(raw.fingerprint.id(), m[0].1.fingerprint.id());
}

#[test]
fn seed123_descriptor_matches() {
    let g = golden();
    let model = Model::load(&WeightsSpec::parse("random:123").unwrap(), pre(SensorProfile::kitti64())).unwrap();
    let d = describe(&model, &g["png8_max80.000000"].1, 1);
    check("desc_kitti64_seed123.000000", &d, &g["desc_kitti64_seed123.000000"].1);
}

#[test]
fn haomo32_descriptors_match() {
    let g = golden();
    let model = Model::load(&WeightsSpec::parse("random:7").unwrap(), pre(SensorProfile::haomo32())).unwrap();
    assert_eq!(model.network.variant, Variant::Haomo32);
    let d = describe(&model, &g["haomo_input"].1, 2);
    check("haomo_desc_seed7", &d, &g["haomo_desc_seed7"].1);
    let d = describe(&model, &g["png8_haomo32_max80.000000"].1, 1);
    check("haomo_desc_seed7.000000", &d, &g["haomo_desc_seed7.000000"].1);
}

#[test]
fn haomo32_weights_round_trip_through_safetensors() {
    let g = golden();
    let w = Weights::random(7, Variant::Haomo32);
    let dir = common::tempdir();
    let p = dir.path().join("haomo.safetensors");
    w.save_safetensors(&p).unwrap();
    let model = Model::load(&WeightsSpec::File(p), pre(SensorProfile::haomo32())).unwrap();
    assert_eq!(model.network.variant, Variant::Haomo32, "variant read from the tensor names");
    let d = describe(&model, &g["haomo_input"].1, 2);
    check("haomo_desc_seed7 via safetensors", &d, &g["haomo_desc_seed7"].1);
}

#[test]
fn activations_match_within_1e4_relative() {
    let g = golden();
    let model = Model::load(&WeightsSpec::parse("random:7").unwrap(), pre(SensorProfile::kitti64())).unwrap();
    let mut acts: HashMap<String, (Vec<usize>, Vec<f32>)> = HashMap::new();
    let mut out = vec![0f32; DESC_DIM];
    let mut tracer = |name: &str, shape: Vec<usize>, data: Vec<f32>| {
        acts.insert(name.to_string(), (shape, data));
    };
    model.network.forward(
        &g["png8_max80.000000"].1,
        1,
        64,
        900,
        &mut out,
        &mut Workspace::default(),
        Some(&mut tracer),
    );
    let mut checked = 0;
    for (name, (shape, want)) in g.iter().filter(|(k, _)| k.starts_with("act.")) {
        let (ours_shape, ours) = acts.get(name).unwrap_or_else(|| panic!("no activation {name}"));
        // golden keeps columns 0..63 of C x H x W (or C x W)
        let w_full = *ours_shape.last().unwrap();
        let cols = *shape.last().unwrap();
        let rows = want.len() / cols;
        let ours: Vec<f32> = if ours_shape.len() == 1 {
            ours.clone()
        } else {
            (0..rows).flat_map(|r| ours[r * w_full..r * w_full + cols].to_vec()).collect()
        };
        let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
        let rel = max_abs_diff(&ours, want) / scale;
        assert!(rel <= 1e-4, "{name}: relative error {rel:e}");
        checked += 1;
    }
    assert_eq!(checked, 16, "every act.* tensor was compared");
}

#[test]
fn reference_yaw_roll_gives_the_same_descriptor() {
    let g = golden();
    let model = Model::load(&WeightsSpec::parse("random:7").unwrap(), pre(SensorProfile::kitti64())).unwrap();
    let img = overlapd::scan::RangeImage { h: 64, w: 900, data: g["png8_max80.000000"].1.clone() };
    let d = describe(&model, &img.rolled(225).data, 1);
    check("rolled225", &d, &g["desc_kitti64_seed7_rolled225.000000"].1);
}

#[test]
fn mis_shaped_and_missing_tensors_are_named() {
    let dir = common::tempdir();
    let mut w = Weights::random(7, Variant::Kitti64);
    w.tensors.get_mut("convLast1.weight").unwrap().truncate(10);
    // write by hand: one tensor with the wrong shape
    let p = dir.path().join("bad.safetensors");
    let good = Weights::random(7, Variant::Kitti64);
    good.save_safetensors(&p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
    let bad_header = header.replace("\"shape\":[256,128,1,1]", "\"shape\":[128,256,1,1]");
    assert_ne!(header, bad_header);
    let mut bad = bytes[..8].to_vec();
    bad.extend_from_slice(bad_header.as_bytes());
    bad.extend_from_slice(&bytes[8 + n..]);
    std::fs::write(&p, &bad).unwrap();
    let e = Model::load(&WeightsSpec::File(p.clone()), pre(SensorProfile::kitti64())).err().unwrap().to_string();
    assert!(e.contains("convLast1.weight") && e.contains("[128, 256, 1, 1]") && e.contains("[256, 128, 1, 1]"), "{e}");
    let missing = header.replace("\"convLast2.weight\"", "\"convLastX.weight\"");
    let mut bad = bytes[..8].to_vec();
    bad.extend_from_slice(missing.as_bytes());
    bad.extend_from_slice(&bytes[8 + n..]);
    std::fs::write(&p, &bad).unwrap();
    let e = Model::load(&WeightsSpec::File(p), pre(SensorProfile::kitti64())).err().unwrap().to_string();
    assert!(e.contains("convLast2.weight is missing"), "{e}");
}

#[test]
fn sensor_that_does_not_fit_the_network_is_refused() {
    let tall = SensorProfile { name: "tall".into(), height: 64, width: 900, fov_up: 10.0, fov_down: -10.0 };
    let e = Model::load(&WeightsSpec::parse("random:1:haomo32").unwrap(), pre(tall)).err().unwrap().to_string();
    assert!(e.contains("sensor profile tall") && e.contains("haomo32"), "{e}");
}
