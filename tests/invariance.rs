//! Property: the descriptor is invariant to yaw, i.e. to rolling the range image's columns; and
//! more: it is a function of the set of columns (permuting them, or repeating every one, leaves
//! it unchanged), which is what lets training look at a subset of them (`train --keep-columns`).

use crate::common;
use overlapd::model::{Model, Network, Variant, Weights, WeightsSpec, Workspace, DESC_DIM};
use overlapd::scan::{Preprocess, RangeImage, SensorProfile};
use proptest::prelude::*;
use std::sync::OnceLock;

fn model() -> &'static Model {
    static M: OnceLock<Model> = OnceLock::new();
    M.get_or_init(|| {
        let pre = Preprocess { sensor: SensorProfile::kitti64(), max_range: 80.0, png8: true };
        Model::load(&WeightsSpec::parse("random:7").unwrap(), pre).unwrap()
    })
}

fn golden_image() -> &'static RangeImage {
    static I: OnceLock<RangeImage> = OnceLock::new();
    I.get_or_init(|| {
        let g = common::golden();
        RangeImage { h: 64, w: 900, data: g["png8_max80.000001"].1.clone() }
    })
}

fn network() -> &'static Network {
    static N: OnceLock<Network> = OnceLock::new();
    N.get_or_init(|| Network::new(&Weights::random(7, Variant::Kitti64)))
}

/// The network's descriptor of one `64 x w` image (any width).
fn describe_width(data: &[f32], w: usize) -> Vec<f32> {
    let mut out = vec![0f32; DESC_DIM];
    network().forward(data, 1, 64, w, &mut out, &mut Workspace::default(), None);
    out
}

/// The image with its columns in the order `cols` (any length, repeats allowed).
fn columns(img: &RangeImage, cols: &[usize]) -> Vec<f32> {
    img.data.chunks_exact(img.w).flat_map(|row| cols.iter().map(|&c| row[c])).collect()
}

#[test]
fn repeating_every_column_gives_the_same_descriptor() {
    let img = golden_image();
    let a = describe_width(&img.data, 900);
    let twice: Vec<usize> = (0..900).flat_map(|c| [c, c]).collect();
    let b = describe_width(&columns(img, &twice), 1800);
    let d = common::max_abs_diff(&a, &b);
    assert!(d <= 1e-5, "every column twice: max abs difference {d:e}");
    // and the test can tell: a different set of columns (the first half twice) is another scan
    let half: Vec<usize> = (0..450).flat_map(|c| [c, c]).collect();
    let c = describe_width(&columns(img, &half), 900);
    assert!(common::max_abs_diff(&a, &c) > 1e-3, "half the scan gave the whole scan's descriptor");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 12, ..ProptestConfig::default() })]

    #[test]
    fn rolled_scan_gives_the_same_descriptor(shift in 0usize..900) {
        let img = golden_image();
        let mut ws = Workspace::default();
        let a = model().describe_raw(&img.data, 1, &mut ws);
        let b = model().describe_raw(&img.rolled(shift).data, 1, &mut ws);
        let d = common::max_abs_diff(&a, &b);
        prop_assert!(d <= 1e-5, "shift {}: max abs difference {:e}", shift, d);
    }

    #[test]
    fn rolled_random_image_gives_the_same_descriptor(shift in 1usize..900, seed in any::<u64>()) {
        let mut state = seed | 1;
        let data: Vec<f32> = (0..64 * 900).map(|_| {
            state ^= state << 13; state ^= state >> 7; state ^= state << 17;
            ((state >> 40) % 256) as f32
        }).collect();
        let img = RangeImage { h: 64, w: 900, data };
        let mut ws = Workspace::default();
        let a = model().describe_raw(&img.data, 1, &mut ws);
        let b = model().describe_raw(&img.rolled(shift).data, 1, &mut ws);
        let d = common::max_abs_diff(&a, &b);
        prop_assert!(d <= 1e-5, "shift {}: max abs difference {:e}", shift, d);
    }

    #[test]
    fn permuted_columns_give_the_same_descriptor(seed in any::<u64>()) {
        let img = golden_image();
        let mut state = seed | 1;
        let mut perm: Vec<usize> = (0..900).collect();
        for i in (1..900).rev() {
            state ^= state << 13; state ^= state >> 7; state ^= state << 17;
            perm.swap(i, (state % (i as u64 + 1)) as usize);
        }
        let a = describe_width(&img.data, 900);
        let b = describe_width(&columns(img, &perm), 900);
        let d = common::max_abs_diff(&a, &b);
        prop_assert!(d <= 1e-5, "seed {}: max abs difference {:e}", seed, d);
    }
}
