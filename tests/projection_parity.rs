//! Range projection and png8 against the reference's own images in ../shared/golden.

use crate::common;
use common::*;
use overlapd::scan::{self, DecodeLimits, Decoded, Preprocess, SensorProfile};

/// Pixels that may differ from a reference image: numpy's SIMD f32 `atan2`/`asin` are an ulp off
/// the correctly rounded ones at rare pixel boundaries (docs/model.md), which moves one pixel of one
/// golden image (`range_max50.000015`); every other image matches in every pixel.
const NUMPY_ULP_PIXELS: usize = 1;

fn differing(a: &[f32], b: &[f32]) -> usize {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).filter(|(x, y)| x != y).count()
}

fn cloud(frame: &str) -> scan::PointCloud {
    match scan::decode_file(&scan_path(frame), &DecodeLimits::default()).unwrap() {
        Decoded::Cloud(c) => c,
        Decoded::Image(_) => panic!("a .bin decodes to a cloud"),
    }
}

#[test]
fn kitti64_range_and_png8_images_match_the_reference() {
    let g = golden();
    for frame in FRAMES {
        let c = cloud(frame);
        for max in [50.0f32, 80.0] {
            let img = scan::project(&c, &SensorProfile::kitti64(), max);
            let (shape, want) = &g[&format!("range_max{max}.{frame}")];
            assert_eq!(shape, &vec![64, 900]);
            let d = differing(&img.data, want);
            assert!(d <= NUMPY_ULP_PIXELS, "range_max{max}.{frame}: {d} pixels differ");
            let pre = Preprocess { sensor: SensorProfile::kitti64(), max_range: max, png8: true };
            let png = pre.image(frame, Decoded::Cloud(c.clone())).unwrap();
            let (_, want) = &g[&format!("png8_max{max}.{frame}")];
            let d = differing(&png.data, want);
            assert!(d <= NUMPY_ULP_PIXELS, "png8_max{max}.{frame}: {d} pixels differ");
        }
    }
}

#[test]
fn haomo32_range_and_png8_images_match_the_reference() {
    let g = golden();
    let c = cloud("000000");
    let img = scan::project(&c, &SensorProfile::haomo32(), 80.0);
    let (shape, want) = &g["range_haomo32_max80.000000"];
    assert_eq!(shape, &vec![32, 900]);
    assert_eq!(differing(&img.data, want), 0);
    let pre = Preprocess { sensor: SensorProfile::haomo32(), max_range: 80.0, png8: true };
    let png = pre.image("000000", Decoded::Cloud(c)).unwrap();
    assert_eq!(differing(&png.data, &g["png8_haomo32_max80.000000"].1), 0);
}

#[test]
fn overlapnet_published_range_images_are_reproduced() {
    for frame in ["000000", "000001"] {
        let path = golden_dir().join("overlapnet_range").join(format!("{frame}.npy"));
        let Decoded::Image(theirs) = scan::decode_file(&path, &DecodeLimits::default()).unwrap() else {
            panic!("npy decodes to an image")
        };
        let ours = scan::project(&cloud(frame), &SensorProfile::kitti64(), 50.0);
        assert_eq!((theirs.h, theirs.w), (64, 900));
        let d = differing(&ours.data, &theirs.data);
        assert_eq!(d, 0, "{frame}: {d} pixels differ from OverlapNet's image");
    }
}

#[test]
fn npy_range_image_passes_through_preprocessing_unprojected() {
    let path = golden_dir().join("overlapnet_range").join("000000.npy");
    let pre = Preprocess { sensor: SensorProfile::kitti64(), max_range: 50.0, png8: true };
    let img = pre.image_from_file(&path, &DecodeLimits::default()).unwrap();
    let g = golden();
    assert_eq!(differing(&img.data, &g["png8_max50.000000"].1), 0);
    // a 64-row image does not fit the 32-beam profile
    let pre = Preprocess { sensor: SensorProfile::haomo32(), ..pre };
    let e = pre.image_from_file(&path, &DecodeLimits::default()).unwrap_err().to_string();
    assert!(e.contains("64 x 900") && e.contains("haomo32"), "{e}");
}
