//! Scans: decoding point clouds (`.bin`, `.pcd`) and range images (`.npy`), the spherical range
//! projection of the reference implementation, sensor profiles and the png8 preprocessing.

pub mod decode;
pub mod png8;
pub mod project;
pub mod sensor;

pub use decode::{decode, decode_bin, decode_file, DecodeLimits, Decoded, PointCloud, ScanFormat};
pub use png8::png8;
pub use project::{project, RangeImage};
pub use sensor::SensorProfile;

use crate::error::Result;

/// How a scan becomes the network's input image.
#[derive(Clone, Debug, PartialEq)]
pub struct Preprocess {
    /// The sensor profile: image size and vertical field of view.
    pub sensor: SensorProfile,
    /// Points at or beyond this range (metres) are dropped.
    pub max_range: f32,
    /// Round-trip the image through 8-bit PNG as the reference training pipeline does.
    pub png8: bool,
}

impl Default for Preprocess {
    fn default() -> Self {
        Preprocess { sensor: SensorProfile::kitti64(), max_range: 80.0, png8: true }
    }
}

impl Preprocess {
    /// Turns decoded input into the image the network reads: projection for point clouds (a
    /// range image passes through after a size check), then png8 when enabled.
    pub fn image(&self, input: &str, decoded: Decoded) -> Result<RangeImage> {
        let mut img = match decoded {
            Decoded::Cloud(cloud) => project(&cloud, &self.sensor, self.max_range),
            Decoded::Image(img) => {
                if img.h != self.sensor.height || img.w != self.sensor.width {
                    return Err(crate::Error::invalid(
                        input,
                        format!(
                            "range image is {} x {}, sensor profile {} needs {} x {}",
                            img.h, img.w, self.sensor.name, self.sensor.height, self.sensor.width
                        ),
                    ));
                }
                img
            }
        };
        if self.png8 {
            png8(&mut img.data);
        }
        Ok(img)
    }

    /// Decodes and preprocesses a file in one step.
    pub fn image_from_file(&self, path: &std::path::Path, limits: &DecodeLimits) -> Result<RangeImage> {
        let decoded = decode_file(path, limits)?;
        self.image(&path.display().to_string(), decoded)
    }
}
