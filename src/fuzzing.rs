//! Entry points of the fuzz targets (`fuzz/`, run with `cargo fuzz`) and of their bounded smoke
//! test (`tests/fuzz_smoke.rs`): each takes untrusted bytes as one format and must return, never
//! panic, overflow the stack or allocate past the limits. Errors are the expected outcome.

use crate::model::{pickle, Weights};
use crate::scan::{decode, project, DecodeLimits, Decoded, Preprocess, ScanFormat};

/// The formats the fuzzers cover, by target name.
pub const TARGETS: &[&str] = &["scan_bin", "scan_pcd", "scan_npy", "pickle", "weights", "grpc_peek", "geometry"];

/// Limits small enough that a fuzzer iterates quickly, large enough for real inputs.
fn limits() -> DecodeLimits {
    DecodeLimits { max_points: 1 << 20 }
}

/// A scan in `format`, decoded and, when it decodes, turned into the network's input.
pub fn scan(format: ScanFormat, data: &[u8]) {
    let pre = Preprocess::default();
    match decode("fuzz", data, format, &limits()) {
        Ok(Decoded::Cloud(c)) => {
            let _ = project(&c, &pre.sensor, pre.max_range);
        }
        Ok(d @ Decoded::Image(_)) => {
            let _ = pre.image("fuzz", d);
        }
        Err(_) => {}
    }
}

/// A `data.pkl` through the restricted unpickler.
pub fn unpickle(data: &[u8]) {
    let _ = pickle::unpickle(data);
}

/// A checkpoint (`torch.save` zip or `.safetensors`) through the weights loader.
pub fn weights(data: &[u8]) {
    let _ = Weights::from_bytes("fuzz", data.to_vec());
}

/// The first bytes of a gRPC `Localize` body through the admission layer's reader, as a prefix
/// and as the whole body; a scan it finds in a prefix it also finds with more bytes.
pub fn grpc_peek(data: &[u8]) {
    use crate::api::admission::{peek, Peek};
    let whole = peek(data, true);
    assert_ne!(whole, Peek::More, "a complete body needs no more bytes");
    for cut in [data.len() / 2, data.len().saturating_sub(1)] {
        if let Peek::Scan(n) = peek(&data[..cut], false) {
            assert_eq!(whole, Peek::Scan(n), "prefix of {cut} bytes");
        }
    }
}

/// A stored place geometry through its decoder and, when it decodes, registration preparation;
/// the same bytes as an uploaded cloud (f32 x, y, z triples).
pub fn geometry(data: &[u8]) {
    use crate::pose::{Geometry, GeometryParams, Place, PoseParams, Query};
    if let Ok(g) = Geometry::decode("fuzz", data) {
        let back = Geometry::decode("fuzz", &g.encode()).expect("a decoded geometry encodes to one that decodes");
        assert_eq!(back.points.len(), g.points.len());
        if g.points.len() <= 4096 {
            let _ = Place::new(&g);
            let _ = Query::new(&g, &PoseParams::default());
        }
    }
    let _ = Geometry::from_xyz_bytes("fuzz", data, &GeometryParams::default());
}

/// Runs target `name` on `data` (the smoke test's dispatch).
pub fn run(name: &str, data: &[u8]) {
    match name {
        "scan_bin" => scan(ScanFormat::Bin, data),
        "scan_pcd" => scan(ScanFormat::Pcd, data),
        "scan_npy" => scan(ScanFormat::Npy, data),
        "pickle" => unpickle(data),
        "weights" => weights(data),
        "grpc_peek" => grpc_peek(data),
        "geometry" => geometry(data),
        other => panic!("no fuzz target {other}"),
    }
}
