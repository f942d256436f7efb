//! Training parity with the reference (`../shared/golden/train.safetensors`): the loss, every
//! gradient, and one Adam step.

use crate::common;
use common::*;
use overlapd::model::tape::Tape;
use overlapd::model::{Network, Variant, Weights, Workspace, DESC_DIM};
use overlapd::train::{triplet_loss, Adam};

fn rel_err(got: &[f32], want: &[f32]) -> f32 {
    let scale = want.iter().fold(0f32, |m, v| m.max(v.abs()));
    max_abs_diff(got, want) / scale.max(1e-30)
}

#[test]
fn loss_and_every_gradient_match_pytorch() {
    let g = load_safetensors("train.safetensors");
    let (shape, input) = &g["train_input"];
    let (b, h, w) = (shape[0], shape[1], shape[2]);
    let weights = Weights::random(7, Variant::Kitti64);
    let net = Network::new(&weights);
    let mut ws = Workspace::default();
    let mut tape = Tape::default();
    let mut desc = vec![0f32; b * DESC_DIM];
    net.forward_train(input, b, h, w, &mut desc, &mut ws, &mut tape);
    let d = max_abs_diff(&desc, &g["train_descriptors"].1);
    assert!(d < 1e-5, "train descriptors differ by {d}");
    let (loss, d_desc) = triplet_loss(&desc, 2, 2, 0.5);
    let want = g["train_loss"].1[0];
    assert!(((loss - want) / want).abs() < 1e-5, "loss {loss}, reference {want}");
    let mut grads = net.zeros_like();
    net.backward(&tape, &d_desc, &mut grads);
    let gw = grads.to_weights("grads", false);
    let mut checked = 0;
    let mut report = Vec::new();
    for (name, (_, want)) in g.iter().filter(|(k, _)| k.starts_with("grad.")) {
        let tensor = name.trim_start_matches("grad.");
        let (tensor, got) = match tensor.strip_suffix(".rows0_255") {
            Some(t) => (t, &gw.get(t)[..want.len()]),
            None => (tensor, gw.get(tensor)),
        };
        let e = rel_err(got, want);
        report.push(format!("{tensor}: {e:.2e}"));
        assert!(e < 1e-3, "gradient of {tensor}: relative error {e} (all: {report:?})");
        checked += 1;
    }
    assert_eq!(checked, Variant::Kitti64.tensors().len(), "every used tensor has a golden gradient");
    let norm = gw.get("net_vlad.hidden1_weights").iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt() as f32;
    let want = g["grad_norm.net_vlad.hidden1_weights"].1[0];
    assert!(((norm - want) / want).abs() < 1e-3, "hidden1 gradient norm {norm}, reference {want}");
}

#[test]
fn one_adam_step_from_the_reference_gradients_matches_pytorch() {
    let g = load_safetensors("train.safetensors");
    let weights = Weights::random(7, Variant::Kitti64);
    let mut net = Network::new(&weights);
    // the golden gradients as a network-shaped tensor set (hidden1: rows 0..255 only, zeros after)
    let mut gt = weights.clone();
    for (name, v) in gt.tensors.iter_mut() {
        let full = g.get(&format!("grad.{name}")).or_else(|| g.get(&format!("grad.{name}.rows0_255"))).unwrap();
        v.iter_mut().for_each(|x| *x = 0.0);
        v[..full.1.len()].copy_from_slice(&full.1);
    }
    let grads = Network::new(&gt);
    let mut adam = Adam::new(&net, 5e-6, 0.9, 0.999, 1e-8);
    adam.update(&mut net, &grads);
    let after = net.to_weights("adam1", false);
    let mut checked = 0;
    for (name, (_, want)) in g.iter().filter(|(k, _)| k.starts_with("adam1.")) {
        let t = name.trim_start_matches("adam1.");
        let d = max_abs_diff(after.get(t), want);
        assert!(d < 1e-6, "{t} after one Adam step differs by {d}");
        checked += 1;
    }
    assert!(checked >= 3);
}
