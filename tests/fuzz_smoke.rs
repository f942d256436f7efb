//! The fuzz targets in a bounded smoke mode: every file kept in `fuzz/regressions/<target>/`
//! (inputs that once crashed, hung or exhausted memory), then seeds built from real inputs and a
//! fixed number of mutations of each, through the same entry points `cargo fuzz` runs
//! (`overlapd::fuzzing`). A panic fails the test; so does one input taking more than 2 s.

use crate::common;
use common::*;
use overlapd::fuzzing;
use std::io::{Read, Write};
use std::path::PathBuf;
use std::time::{Duration, Instant};

fn regressions(target: &str) -> Vec<(String, Vec<u8>)> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions").join(target);
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| (e.path().display().to_string(), std::fs::read(e.path()).unwrap()))
        .collect();
    out.sort();
    out
}

/// `data.pkl` of the golden kitti64 checkpoint (a real torch.save pickle).
fn golden_pickle() -> Vec<u8> {
    let f = std::fs::File::open(golden_dir().join("weights/kitti64_seed7.pth.tar")).unwrap();
    let mut zip = zip::ZipArchive::new(f).unwrap();
    let name = zip.file_names().filter_map(|n| n.ok()).find(|n| n.ends_with("data.pkl")).unwrap().to_string();
    let mut out = Vec::new();
    zip.by_name(&name).unwrap().read_to_end(&mut out).unwrap();
    out
}

/// A small torch.save-shaped zip: the golden data.pkl and a short storage for each key.
fn small_checkpoint(pkl: &[u8]) -> Vec<u8> {
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut z = zip::ZipWriter::new(&mut buf);
        let opt = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
        z.start_file("archive/data.pkl", opt).unwrap();
        z.write_all(pkl).unwrap();
        z.start_file("archive/byteorder", opt).unwrap();
        z.write_all(b"little").unwrap();
        for k in 0..4 {
            z.start_file(format!("archive/data/{k}"), opt).unwrap();
            z.write_all(&[0u8; 64]).unwrap();
        }
        z.finish().unwrap();
    }
    buf.into_inner()
}

fn small_safetensors() -> Vec<u8> {
    let header =
        br#"{"conv1.weight":{"dtype":"F32","shape":[16,1,5,1],"data_offsets":[0,320]},"__metadata__":{"format":"pt"}}"#;
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header);
    out.extend(std::iter::repeat_n(0u8, 320));
    out
}

fn seeds(target: &str) -> Vec<Vec<u8>> {
    let scan = std::fs::read(scan_path("000000")).unwrap();
    match target {
        "scan_bin" => vec![scan[..4096].to_vec(), scan[..16 * 7].to_vec(), vec![0u8; 32]],
        "scan_pcd" => vec![
            b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 0.5\n4 5 6 0.25\n".to_vec(),
            {
                let mut b = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n".to_vec();
                b.extend([1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0].iter().flat_map(|v| v.to_le_bytes()));
                b
            },
            {
                let mut b = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary_compressed\n".to_vec();
                b.extend(30u32.to_le_bytes());
                b.extend(24u32.to_le_bytes());
                b.extend([0x17u8; 30]);
                b
            },
        ],
        "scan_npy" => {
            let dir = common::tempdir();
            let p = dir.path().join("r.npy");
            overlapd::scan::decode::write_npy_f32(&p, &[4, 6], &[1.5; 24]).unwrap();
            let small = std::fs::read(&p).unwrap();
            let mut fortran = small.clone();
            if let Some(i) = fortran.windows(5).position(|w| w == b"False") {
                fortran[i..i + 5].copy_from_slice(b"True ");
            }
            vec![small, fortran, std::fs::read(golden_dir().join("overlapnet_range/000000.npy")).unwrap()]
        }
        "pickle" => vec![golden_pickle()],
        "weights" => vec![small_checkpoint(&golden_pickle()), small_safetensors()],
        "grpc_peek" => {
            use overlapd::api::pb::{self, localize_request::Query};
            use prost::Message;
            let framed = |r: pb::LocalizeRequest| {
                let m = r.encode_to_vec();
                let mut out = vec![0u8];
                out.extend_from_slice(&(m.len() as u32).to_be_bytes());
                out.extend_from_slice(&m);
                out.truncate(600);
                out
            };
            let scan = pb::LocalizeRequest {
                map: "city".into(),
                query: Some(Query::Scan(scan[..4096].to_vec())),
                k: Some(3),
                ..Default::default()
            };
            let desc = pb::LocalizeRequest {
                map: "city".into(),
                query: Some(Query::Descriptor(pb::DescriptorQuery { values: vec![0.0625; 256], fingerprint: "f".into() })),
                exclude_session: "s1".into(),
                ..Default::default()
            };
            vec![framed(scan), framed(desc)]
        }
        "geometry" => {
            use overlapd::pose::{Geometry, GeometryParams};
            let pts = overlapd::scan::decode_bin("seed", &scan, &Default::default()).unwrap().xyz;
            let small = Geometry::from_points(&pts[..3000], &GeometryParams::default());
            vec![small.encode(), scan[..1200].to_vec(), Geometry::default().encode()]
        }
        other => panic!("no seeds for {other}"),
    }
}

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// One mutation as libFuzzer would try: flip, overwrite with an edge value, insert, delete,
/// duplicate a chunk, or truncate.
fn mutate(seed: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut v = seed.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = rng.below(v.len() + 1);
        match rng.below(6) {
            0 if !v.is_empty() => {
                let i = at.min(v.len() - 1);
                v[i] ^= 1 << rng.below(8);
            }
            1 if v.len() >= at + 4 => {
                let edge = [0u32, u32::MAX, 0x7fff_ffff, 0x8000_0000, 1 << 20][rng.below(5)];
                v[at..at + 4].copy_from_slice(&edge.to_le_bytes());
            }
            2 => {
                let n = 1 + rng.below(8);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                v.splice(at..at, bytes);
            }
            3 if at < v.len() => {
                let end = (at + 1 + rng.below(16)).min(v.len());
                v.drain(at..end);
            }
            4 if at < v.len() => {
                let end = (at + 1 + rng.below(64)).min(v.len());
                let chunk = v[at..end].to_vec();
                v.splice(at..at, chunk);
            }
            _ => v.truncate(at),
        }
    }
    v
}

fn run_one(target: &str, what: &str, data: &[u8]) {
    let t = Instant::now();
    fuzzing::run(target, data);
    assert!(t.elapsed() < Duration::from_secs(2), "{target}: {what} took {:?}", t.elapsed());
}

#[test]
fn every_fuzz_target_survives_its_regressions_seeds_and_mutations() {
    let t = Instant::now();
    for &target in fuzzing::TARGETS {
        let kept = regressions(target);
        for (name, data) in &kept {
            run_one(target, name, data);
        }
        let seeds = seeds(target);
        let per_seed = if target == "weights" { 300 } else { 1500 };
        let mut rng = Rng(0x9E37_79B9_7F4A_7C15 ^ target.len() as u64);
        for (i, seed) in seeds.iter().enumerate() {
            run_one(target, &format!("seed {i}"), seed);
            for m in 0..per_seed {
                let input = mutate(seed, &mut rng);
                run_one(target, &format!("mutation {m} of seed {i}"), &input);
            }
        }
        eprintln!("{target}: {} regression files, {} seeds x {per_seed} mutations", kept.len(), seeds.len());
    }
    eprintln!("fuzz smoke: {:.1} s", t.elapsed().as_secs_f64());
}
