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

/// f32 and bf16 (bf16 natively where this CPU has AVX512-BF16, emulated elsewhere).
fn precisions() -> Vec<overlapd::model::Precision> {
    eprintln!("bf16 on this CPU: {}", overlapd::model::kernels::bf16::Backend::detect().name());
    vec![overlapd::model::Precision::F32, overlapd::model::Precision::Bf16]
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

/// The descriptors and every gradient of a forward and backward pass on `img`, computed with the
/// given workspace and tape.
fn pass(
    net: &Network,
    img: &[f32],
    b: usize,
    h: usize,
    w: usize,
    ws: &mut Workspace,
    tape: &mut Tape,
) -> Vec<Vec<f32>> {
    let mut out = vec![0f32; b * DESC_DIM];
    net.forward_train(img, b, h, w, &mut out, ws, tape);
    let r: Vec<f32> = out.iter().enumerate().map(|(i, v)| v - (i % 7) as f32 * 0.01).collect();
    let mut grads = net.zeros_like();
    net.backward(tape, &r, &mut grads);
    std::iter::once(out).chain(grads.tensors().iter().map(|t| t.to_vec())).collect()
}

/// The trainer keeps one workspace and tape for a whole run, and the tape takes buffers from the
/// workspace instead of copying them: passes on other batches (of other sizes) before must not
/// change a pass's descriptors or gradients by a bit, in either precision.
#[test]
fn a_reused_workspace_and_tape_give_the_gradients_of_fresh_ones() {
    let (h, w) = (64, 16);
    let mut s = 9u64;
    let mut image = |b: usize| -> Vec<f32> { (0..b * h * w).map(|_| lcg(&mut s)).collect() };
    let (first, second, third) = (image(3), image(1), image(2));
    for p in precisions() {
        let mut net = Network::new(&Weights::random(3, Variant::Kitti64));
        net.precision = p;
        let fresh = pass(&net, &third, 2, h, w, &mut Workspace::default(), &mut Tape::default());
        let (mut ws, mut tape) = (Workspace::default(), Tape::default());
        pass(&net, &first, 3, h, w, &mut ws, &mut tape);
        pass(&net, &second, 1, h, w, &mut ws, &mut tape);
        let reused = pass(&net, &third, 2, h, w, &mut ws, &mut tape);
        assert!(
            fresh == reused,
            "{p:?}: a pass after two others on the same workspace and tape differs from a fresh one"
        );
    }
}

/// `f` run in a rayon pool of `threads` threads of its own.
fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(f)
}

/// Descriptors and gradients must not depend on the machine: the same pass in pools of 1, 2
/// and 3 threads gives the same bits, in either precision. Three images of 900 columns make
/// every split real (NetVLAD's `hidden1` reduction in chunks, a convolution's kernel gradient
/// over blocks of columns, the products' tiles, the tasks of the attention).
#[test]
fn a_pass_has_the_same_bits_on_any_number_of_threads() {
    let (b, h, w) = (3, 64, 900);
    let mut s = 13u64;
    let img: Vec<f32> = (0..b * h * w).map(|_| lcg(&mut s) * 20.0).collect();
    for p in precisions() {
        let mut net = Network::new(&Weights::random(5, Variant::Kitti64));
        net.precision = p;
        let on = |threads: usize| {
            on_threads(threads, || pass(&net, &img, b, h, w, &mut Workspace::default(), &mut Tape::default()))
        };
        let one = on(1);
        for threads in [2, 3] {
            let other = on(threads);
            let names =
                std::iter::once("descriptors".to_string()).chain(Variant::Kitti64.tensors().into_iter().map(|t| t.0));
            let differ: Vec<String> =
                names.zip(one.iter().zip(&other)).filter(|(_, (a, b))| a != b).map(|(n, _)| n).collect();
            assert!(differ.is_empty(), "{p:?}: {threads} threads against 1 differ in {differ:?}");
        }
    }
}

/// A training step splits its batch into two halves that run side by side (each half's products
/// on its own thread on two cores, shared out on more): the step's loss, gradient norm and
/// updated weights have the same bits in pools of 1, 2 and 3 threads.
#[test]
fn a_training_step_has_the_same_bits_on_any_number_of_threads() {
    use overlapd::train::{Adam, Trainer};
    let (b, h, w) = (5, 64, 96);
    let mut s = 17u64;
    let img: Vec<f32> = (0..b * h * w).map(|_| lcg(&mut s) * 20.0).collect();
    for p in precisions() {
        let on = |threads: usize| {
            on_threads(threads, || {
                let mut net = Network::new(&Weights::random(7, Variant::Kitti64));
                net.precision = p;
                let adam = Adam::new(&net, 1e-4, 0.9, 0.999, 1e-8);
                let mut trainer = Trainer::new(net, adam);
                // a loss that pulls each descriptor toward a fixed direction of its own
                let stats = trainer.step_with(&img, b, h, w, Some(10.0), |d| {
                    let g: Vec<f32> = d.iter().enumerate().map(|(i, v)| v - (i % 5) as f32 * 0.02).collect();
                    (g.iter().map(|v| v * v).sum::<f32>(), g)
                });
                let weights: Vec<Vec<f32>> = trainer.net.tensors().iter().map(|t| t.to_vec()).collect();
                (stats.loss.to_bits(), stats.grad_norm.to_bits(), weights)
            })
        };
        let one = on(1);
        for threads in [2, 3] {
            assert!(one == on(threads), "{p:?}: a step on {threads} threads differs from one on 1");
        }
    }
}
