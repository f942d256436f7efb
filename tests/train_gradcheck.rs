//! Finite differences against the backward pass, a few entries per layer, on a small input
//! (8 columns, so a perturbation moves the loss measurably in f32).

use overlapd::model::tape::Tape;
use overlapd::model::{Network, Variant, Weights, Workspace, DESC_DIM};

/// `L = sum(desc . r)`, a fixed random functional of the descriptors: its gradient is `r`.
fn loss(net: &Network, img: &[f32], b: usize, h: usize, w: usize, r: &[f32]) -> f64 {
    let mut out = vec![0f32; b * DESC_DIM];
    net.forward(img, b, h, w, &mut out, &mut Workspace::default(), None);
    out.iter().zip(r).map(|(a, b)| *a as f64 * *b as f64).sum()
}

fn lcg(seed: &mut u64) -> f32 {
    *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    (*seed >> 40) as f32 / (1u64 << 24) as f32
}

fn check(variant: Variant, h: usize) {
    let (b, w) = (2, 8);
    let weights = Weights::random(11, variant);
    let mut net = Network::new(&weights);
    let mut s = 5u64;
    let img: Vec<f32> = (0..b * h * w).map(|_| lcg(&mut s)).collect();
    let r: Vec<f32> = (0..b * DESC_DIM).map(|_| lcg(&mut s) - 0.5).collect();
    let mut tape = Tape::default();
    let mut out = vec![0f32; b * DESC_DIM];
    net.forward_train(&img, b, h, w, &mut out, &mut Workspace::default(), &mut tape);
    let mut grads = net.zeros_like();
    net.backward(&tape, &r, &mut grads);
    let names = variant.tensors();
    let analytic: Vec<Vec<f32>> = grads.tensors().iter().map(|t| t.to_vec()).collect();
    let mut failures = Vec::new();
    for (ti, (name, _)) in names.iter().enumerate() {
        let g = &analytic[ti];
        // the eight entries with the largest gradient, moved together along it: a directional
        // derivative strong enough to stand above f32 rounding
        let mut idx: Vec<usize> = (0..g.len()).collect();
        idx.sort_by(|&a, &b| g[b].abs().total_cmp(&g[a].abs()));
        idx.truncate(8);
        let gn = idx.iter().map(|&i| (g[i] as f64).powi(2)).sum::<f64>().sqrt();
        if gn < 1e-6 {
            failures.push(format!("{name}: no gradient at all"));
            continue;
        }
        let orig: Vec<f32> = idx.iter().map(|&i| net.tensors()[ti][i]).collect();
        let scale = orig.iter().fold(0.05f32, |m, v| m.max(v.abs())) as f64;
        // a step that moves the loss by about 2e-4 where the gradient allows, within half the
        // entries' scale; the loss resolves to about NOISE in f32
        const NOISE: f64 = 2e-6;
        let step = (2e-4 / gn).clamp(2e-3 * scale, 0.5 * scale);
        let set = |net: &mut Network, sign: f64| {
            for (k, &i) in idx.iter().enumerate() {
                net.tensors_mut()[ti][i] = (orig[k] as f64 + sign * step * g[i] as f64 / gn) as f32;
            }
        };
        set(&mut net, 1.0);
        let lp = loss(&net, &img, b, h, w, &r);
        set(&mut net, -1.0);
        let lm = loss(&net, &img, b, h, w, &r);
        set(&mut net, 0.0);
        let fd = (lp - lm) / (2.0 * step);
        if (fd - gn).abs() > 0.03 * gn + NOISE / step {
            failures.push(format!("{name}: finite difference {fd:.6e}, backward {gn:.6e}"));
        }
    }
    assert!(failures.is_empty(), "{}: {failures:#?}", variant.name());
}

#[test]
fn kitti64_gradients_match_finite_differences() {
    check(Variant::Kitti64, 64);
}

#[test]
fn haomo32_gradients_match_finite_differences() {
    check(Variant::Haomo32, 32);
}
