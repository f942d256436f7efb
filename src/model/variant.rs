//! The two reference networks. They differ only in the encoder, a stack of `(k x 1)` convolutions
//! that compresses the vertical axis of the range image to a single row while keeping every
//! column (which is what makes the network yaw-equivariant up to NetVLAD).

use serde::{Deserialize, Serialize};

/// Which reference network a set of weights belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// `OverlapTransformer` for 64-beam KITTI scans (64 x 900).
    Kitti64,
    /// The Haomo model for 32-beam scans (32 x 900).
    Haomo32,
}

/// One encoder convolution: name in the reference `state_dict`, channels, kernel height, stride.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvSpec {
    pub name: &'static str,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
}

const fn c(name: &'static str, cin: usize, cout: usize, k: usize, stride: usize) -> ConvSpec {
    ConvSpec { name, cin, cout, k, stride }
}

const KITTI64: &[ConvSpec] = &[
    c("conv1", 1, 16, 5, 1),
    c("conv2", 16, 32, 3, 2),
    c("conv3", 32, 64, 3, 2),
    c("conv4", 64, 64, 3, 2),
    c("conv5", 64, 128, 2, 2),
    c("conv6", 128, 128, 1, 2),
    c("conv7", 128, 128, 1, 2),
    c("conv8", 128, 128, 1, 2),
    c("conv9", 128, 128, 1, 2),
    c("conv10", 128, 128, 1, 2),
    c("conv11", 128, 128, 1, 2),
];

const HAOMO32: &[ConvSpec] = &[
    c("conv1", 1, 16, 2, 2),
    c("conv1_add", 16, 16, 5, 1),
    c("conv2", 16, 32, 3, 1),
    c("conv3", 32, 64, 3, 1),
    c("conv4", 64, 64, 3, 1),
    c("conv5", 64, 128, 3, 1),
    c("conv6", 128, 128, 3, 1),
    c("conv7", 128, 128, 1, 2),
];

/// Prefix of the transformer encoder layer's tensors.
pub const TRANSFORMER: &str = "transformer_encoder.layers.0";

impl Variant {
    /// The encoder convolutions in order.
    pub fn encoder(self) -> &'static [ConvSpec] {
        match self {
            Variant::Kitti64 => KITTI64,
            Variant::Haomo32 => HAOMO32,
        }
    }

    /// The name used in flags, logs and the fingerprint.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Kitti64 => "kitti64",
            Variant::Haomo32 => "haomo32",
        }
    }

    /// Parses `kitti64` or `haomo32`.
    pub fn parse(s: &str) -> Option<Variant> {
        match s {
            "kitti64" => Some(Variant::Kitti64),
            "haomo32" => Some(Variant::Haomo32),
            _ => None,
        }
    }

    /// Reads the variant from a checkpoint's tensor names: only the Haomo model has `conv1_add`.
    pub fn detect<'a>(mut names: impl Iterator<Item = &'a str>) -> Option<Variant> {
        let mut has_conv1 = false;
        for n in names.by_ref() {
            if n == "conv1_add.weight" {
                return Some(Variant::Haomo32);
            }
            has_conv1 |= n == "conv1.weight";
        }
        has_conv1.then_some(Variant::Kitti64)
    }

    /// The network `random:SEED` builds for a sensor: haomo32 for 32 beams, else kitti64.
    pub fn for_sensor(sensor: &crate::scan::SensorProfile) -> Variant {
        if sensor.height == 32 {
            Variant::Haomo32
        } else {
            Variant::Kitti64
        }
    }

    /// Height of the encoder's output for an input of `h` rows, or `None` if a layer has no room.
    pub fn encoder_output_height(self, h: usize) -> Option<usize> {
        self.encoder().iter().try_fold(h, |h, s| (h >= s.k).then(|| (h - s.k) / s.stride + 1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoders_reduce_their_sensors_to_one_row() {
        assert_eq!(Variant::Kitti64.encoder_output_height(64), Some(1));
        assert_eq!(Variant::Haomo32.encoder_output_height(32), Some(1));
        assert_eq!(Variant::Haomo32.encoder_output_height(64), Some(9));
        assert_eq!(Variant::Kitti64.encoder_output_height(4), None);
    }

    #[test]
    fn detects_variant_from_names() {
        assert_eq!(Variant::detect(["conv1.weight", "conv1_add.weight"].into_iter()), Some(Variant::Haomo32));
        assert_eq!(Variant::detect(["bn1.weight", "conv1.weight"].into_iter()), Some(Variant::Kitti64));
        assert_eq!(Variant::detect(["foo"].into_iter()), None);
    }
}
