//! Shared helpers for the integration tests: the golden data (loaded loudly), running the
//! binary, and the server (`server.rs`).
#![allow(dead_code)]

pub mod server;

use std::collections::HashMap;
use std::path::PathBuf;
use std::process::Command;

/// The `overlapd` binary this test crate was built with.
pub fn overlapd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_overlapd"))
}

/// A temporary directory for one test, removed when dropped, under Cargo's target directory
/// (`CARGO_TARGET_TMPDIR`) rather than the system's: the end-to-end tests write hundreds of
/// megabytes of simulated scans, more than a small `/tmp` holds (a CI machine's did not).
pub fn tempdir() -> tempfile::TempDir {
    let base = std::path::Path::new(env!("CARGO_TARGET_TMPDIR"));
    std::fs::create_dir_all(base).unwrap();
    tempfile::Builder::new().prefix("overlapd-test-").tempdir_in(base).unwrap()
}

/// Runs `cmd`, asserts it succeeds (showing its stderr if not), returns its stdout.
pub fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(out.status.success(), "{cmd:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Runs `cmd`, asserts it fails, returns its stderr.
pub fn fails(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    assert!(!out.status.success(), "{cmd:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Writes a 32-beam sensor profile with 450 columns into `dir`: the haomo32 network at half the
/// tokens, so the end-to-end tests that simulate and train stay quick.
pub fn narrow32_sensor(dir: &std::path::Path) -> PathBuf {
    let p = dir.join("narrow32.toml");
    std::fs::write(&p, "name = \"narrow32\"\nbeams = 32\nwidth = 450\nfov_up = 15.0\nfov_down = -16.0\n").unwrap();
    p
}

/// `../shared/golden`, relative to the crate; panics (never skips) when it is missing.
pub fn golden_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("shared").join("golden");
    assert!(
        dir.join("golden.safetensors").is_file(),
        "golden data missing: expected {} (the tests compare against the reference outputs there and never skip)",
        dir.display()
    );
    dir
}

/// Every tensor of a golden safetensors file as (shape, f32 values).
pub fn load_safetensors(name: &str) -> HashMap<String, (Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(golden_dir().join(name)).expect("read golden safetensors");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse golden safetensors");
    st.tensors()
        .into_iter()
        .map(|(k, v)| {
            assert_eq!(v.dtype(), safetensors::Dtype::F32, "{k}");
            let data = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            (k, (v.shape().to_vec(), data))
        })
        .collect()
}

pub fn golden() -> HashMap<String, (Vec<usize>, Vec<f32>)> {
    load_safetensors("golden.safetensors")
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

pub const FRAMES: [&str; 4] = ["000000", "000001", "000005", "000015"];

pub fn scan_path(frame: &str) -> PathBuf {
    golden_dir().join("kitti00").join("velodyne").join(format!("{frame}.bin"))
}

/// The identity pose, row-major.
pub fn identity() -> Vec<f64> {
    (0..16).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }).collect()
}

/// A unit descriptor drawn from `seed` (xorshift), the same on every machine.
pub fn unit(seed: u64) -> Vec<f32> {
    let mut s = seed | 1;
    let v: Vec<f32> = (0..256)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.into_iter().map(|x| x / n).collect()
}
