//! The model that ships with overlapd: `models/city-kitti64.safetensors` (f16), compiled into
//! the binary, so that `describe`, `eval` and `serve` have a trained network wherever the binary
//! is copied. `models/README.md` is its card: the recipe and commit that made it, its training,
//! its held-out results and its limits.

use super::{Variant, Weights};
use crate::error::Result;

/// How commands name it: `--weights shipped`, and the default.
pub const SPEC: &str = "shipped";

/// The model's name, as logs and reports show it.
pub const NAME: &str = "city-kitti64";

/// The network it is: the 64-beam, 900-column one.
pub const VARIANT: Variant = Variant::Kitti64;

static BYTES: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/models/city-kitti64.safetensors"));

/// The shipped weights (their source reads `shipped:city-kitti64`).
pub fn weights() -> Result<Weights> {
    Weights::from_bytes(&format!("{SPEC}:{NAME}"), BYTES.to_vec())
}

/// The file's size in bytes.
pub fn size() -> usize {
    BYTES.len()
}
