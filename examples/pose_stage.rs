//! Times the pose stage on real scans, per pair as small_gicp's anchor times it (preprocessing
//! included): both scans downsampled, the place prepared (normals, k-d tree), the query
//! prepared, the yaw guesses and the registration. `cargo run --release --example pose_stage`
//! prints one JSON line: per pair (KITTI frames 1 and 5 onto frame 0, from no initial guess)
//! the median milliseconds of each part over 7 repetitions and the registration's translation.
//! The anchor on the same pairs: `../shared/bench/registration_anchor.py` (docs/pose.md).

use overlapd::pose::{self, Geometry, Place, PoseParams, Query};
use overlapd::scan::{decode_bin, DecodeLimits};
use std::time::Instant;

fn points(frame: &str) -> Vec<[f32; 3]> {
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../shared/golden/kitti00/velodyne/{frame}.bin"));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e} (the golden data)", path.display()));
    decode_bin(frame, &bytes, &DecodeLimits::default()).unwrap().xyz
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let p = PoseParams::default();
    let target = points("000000");
    let mut out = Vec::new();
    for frame in ["000001", "000005"] {
        let source = points(frame);
        let (mut down, mut prep, mut reg, mut total) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut last = None;
        for _ in 0..7 {
            let t0 = Instant::now();
            let gt = Geometry::from_points(&target, &p.geometry);
            let gs = Geometry::from_points(&source, &p.geometry);
            let t1 = Instant::now();
            let place = Place::new(&gt);
            let query = Query::new(&gs, &p);
            let t2 = Instant::now();
            let r = pose::register(&query, &place, &p);
            let t3 = Instant::now();
            let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
            down.push(ms(t0, t1));
            prep.push(ms(t1, t2));
            reg.push(ms(t2, t3));
            total.push(ms(t0, t3));
            last = Some((gt.points.len(), gs.points.len(), r));
        }
        let (nt, ns, r) = last.unwrap();
        out.push(serde_json::json!({
            "pair": format!("{frame} -> 000000"),
            "target_points": nt, "source_points": ns,
            "ms_median": {"downsample_both": median(down), "prepare": median(prep), "register": median(reg), "total": median(total)},
            "translation": r.relative.translation.vector.as_slice(),
            "iterations": r.iterations, "fitness": r.fitness, "verified": r.verified,
        }));
    }
    println!("{}", serde_json::json!({"threads": rayon::current_num_threads(), "pairs": out}));
}
