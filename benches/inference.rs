//! Criterion benchmarks of the inference path: projection of a real KITTI scan, and the
//! forward pass at batch 1 and 8 with random:7 weights. `overlapd bench --json` reports the same
//! figures for other tools; run with `cargo bench`.

use criterion::{criterion_group, criterion_main, Criterion};
use overlapd::model::{Model, WeightsSpec, Workspace};
use overlapd::scan::{self, DecodeLimits, Preprocess, ScanFormat};

fn scan_bytes() -> Vec<u8> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/golden/kitti00/velodyne/000000.bin");
    std::fs::read(&p).unwrap_or_else(|e| panic!("golden scan {} missing: {e}", p.display()))
}

fn benches(c: &mut Criterion) {
    let bytes = scan_bytes();
    let pre = Preprocess::default();
    let limits = DecodeLimits::default();
    c.bench_function("decode+project+png8 kitti64", |b| {
        b.iter(|| {
            let d = scan::decode("000000.bin", &bytes, ScanFormat::Bin, &limits).unwrap();
            pre.image("000000.bin", d).unwrap()
        })
    });
    let model = Model::load(&WeightsSpec::parse("random:7").unwrap(), pre.clone()).unwrap();
    let img = pre.image("000000.bin", scan::decode("000000.bin", &bytes, ScanFormat::Bin, &limits).unwrap()).unwrap();
    let mut ws = Workspace::default();
    let mut g = c.benchmark_group("forward");
    g.sample_size(10);
    g.bench_function("batch 1", |b| b.iter(|| model.describe_raw(&img.data, 1, &mut ws)));
    let b8: Vec<f32> = (0..8).flat_map(|_| img.data.iter().copied()).collect();
    g.bench_function("batch 8", |b| b.iter(|| model.describe_raw(&b8, 8, &mut ws)));
    g.finish();
}

criterion_group!(inference, benches);
criterion_main!(inference);
