//! Property: the descriptor is invariant to yaw, i.e. to rolling the range image's columns.

mod common;
use overlapd::model::{Model, WeightsSpec, Workspace};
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
}
