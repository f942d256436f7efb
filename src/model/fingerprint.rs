//! The fingerprint of a descriptor: everything it depends on. Two descriptors are comparable
//! only when their fingerprints are equal; maps store theirs and refuse others.

use super::kernels::Precision;
use super::variant::Variant;
use super::weights::Weights;
use crate::scan::Preprocess;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// What a descriptor depends on: the weights' bytes, the variant, the preprocessing and the
/// arithmetic of the products.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Fingerprint {
    /// SHA-256 (hex) over the used tensors' names, shapes and f32 little-endian bytes.
    pub weights_sha256: String,
    pub variant: Variant,
    /// The sensor profile, as [`crate::scan::SensorProfile::describe`] writes it.
    pub sensor: String,
    /// Maximum range in metres, formatted as written (`80`, `50.5`).
    pub max_range: String,
    pub png8: bool,
    /// The products' arithmetic. f32 is left out of the canonical form, so every fingerprint of
    /// an f32 model (every map made before bf16 existed) keeps its id.
    #[serde(default, skip_serializing_if = "is_f32")]
    pub precision: Precision,
}

fn is_f32(p: &Precision) -> bool {
    *p == Precision::F32
}

impl Fingerprint {
    /// The fingerprint of these weights under this preprocessing.
    pub fn new(weights: &Weights, pre: &Preprocess) -> Fingerprint {
        let mut h = Sha256::new();
        for (name, shape) in weights.variant.tensors() {
            h.update((name.len() as u64).to_le_bytes());
            h.update(name.as_bytes());
            h.update((shape.len() as u64).to_le_bytes());
            for s in &shape {
                h.update((*s as u64).to_le_bytes());
            }
            let data = weights.get(&name);
            let mut bytes = Vec::with_capacity(data.len() * 4);
            for v in data {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            h.update(&bytes);
        }
        let digest = h.finalize();
        Fingerprint {
            weights_sha256: digest.iter().map(|b| format!("{b:02x}")).collect(),
            variant: weights.variant,
            sensor: pre.sensor.describe(),
            max_range: format!("{}", pre.max_range),
            png8: pre.png8,
            precision: Precision::F32,
        }
    }

    /// A short stable id over all fields: 16 hex digits.
    pub fn id(&self) -> String {
        id_of(&self.canonical())
    }

    /// The canonical text form, which [`Fingerprint::id`] hashes.
    pub fn canonical(&self) -> String {
        let mut s = format!(
            "weights={} variant={} sensor={} max_range={} png8={}",
            self.weights_sha256,
            self.variant.name(),
            self.sensor,
            self.max_range,
            if self.png8 { "on" } else { "off" }
        );
        if self.precision != Precision::F32 {
            s.push_str(&format!(" precision={}", self.precision));
        }
        s
    }
}

impl std::fmt::Display for Fingerprint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} (weights {}, {}, sensor {}, max range {} m, png8 {}, {})",
            self.id(),
            &self.weights_sha256[..12],
            self.variant.name(),
            self.sensor,
            self.max_range,
            if self.png8 { "on" } else { "off" },
            self.precision
        )
    }
}

/// The short id of a fingerprint's canonical text (the first 8 bytes of its sha256, hex): what
/// maps list beside the fingerprint, and what a client may give in its place.
pub fn id_of(canonical: &str) -> String {
    let mut h = Sha256::new();
    h.update(canonical.as_bytes());
    h.finalize()[..8].iter().map(|b| format!("{b:02x}")).collect()
}
