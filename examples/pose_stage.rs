//! Times the pose stage's parts on real scans (`cargo run --release --example pose_stage`):
//! preparing a place's geometry (normals, k-d tree), the yaw guesses and the registration of a
//! query onto it, medians over repetitions. Reads the golden KITTI scans from ../shared/golden.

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
    let (a, b) = (points("000000"), points("000005"));
    let reps = 7;
    let mut t_geo = Vec::new();
    let mut t_place = Vec::new();
    let mut t_reg = Vec::new();
    let mut last = None;
    for _ in 0..reps {
        let t = Instant::now();
        let ga = Geometry::from_points(&a, &p.geometry);
        let gb = Geometry::from_points(&b, &p.geometry);
        t_geo.push(t.elapsed().as_secs_f64() * 500.0);
        let t = Instant::now();
        let place = Place::new(&ga);
        t_place.push(t.elapsed().as_secs_f64() * 1e3);
        let q = Query::new(&gb, &p);
        let t = Instant::now();
        let r = pose::register(&q, &place, &p);
        t_reg.push(t.elapsed().as_secs_f64() * 1e3);
        last = Some((ga.points.len(), gb.points.len(), r));
    }
    let (na, nb, r) = last.unwrap();
    println!("place {na} points, query {nb} points; {} iterations, fitness {:.3}", r.iterations, r.fitness);
    println!("downsample one scan   {:8.2} ms", median(t_geo));
    println!("prepare a place       {:8.2} ms", median(t_place));
    println!("register (all yaws)   {:8.2} ms", median(t_reg));
    let place = Place::new(&Geometry::from_points(&a, &p.geometry));
    let gb = Geometry::from_points(&b, &p.geometry);
    for stages in [vec![3.0f32], vec![0.4], vec![3.0, 1.5, 0.75, 0.4]] {
        for (name, pts) in [
            ("coarse", gb.points.iter().step_by(gb.points.len() / 3000).copied().collect::<Vec<_>>()),
            ("all", gb.points.clone()),
        ] {
            let ip = pose::IcpParams { stages: stages.clone(), ..Default::default() };
            let t = Instant::now();
            let r = pose::icp::align(&pts, &place.target, pose::Iso::identity(), &ip);
            let ms = t.elapsed().as_secs_f64() * 1e3;
            println!(
                "align {name:>6} {:>5} pts stages {stages:?}: {ms:8.2} ms, {} iterations ({:.2} ms each), converged {}",
                pts.len(),
                r.iterations,
                ms / r.iterations as f64,
                r.converged
            );
        }
    }
    let t = Instant::now();
    let f = pose::icp::fitness(&gb.points, &place.target, &pose::Iso::identity(), 0.5);
    println!("fitness on all: {:.2} ms ({f:.3})", t.elapsed().as_secs_f64() * 1e3);
}

#[allow(dead_code)]
fn probe() {}
