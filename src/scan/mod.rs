//! Scans: decoding point clouds (`.bin`, `.pcd`) and range images (`.npy`), the spherical range
//! projection of the reference implementation, sensor profiles and the png8 preprocessing.

pub mod decode;
pub mod png8;
pub mod project;
pub mod sensor;
pub mod types;

pub use decode::{decode, decode_bin, decode_file, DecodeLimits, Decoded, PointCloud, ScanFormat};
pub use png8::png8;
pub use project::{project, RangeImage};
pub use sensor::SensorProfile;

use crate::error::{Error, Result};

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

/// The fewest pixels a scan must fill within max range to be described: an empty image (no
/// point in range) gives one descriptor that every garbage query would match. The service, the
/// CLI's `describe` and `eval` refuse such scans alike.
pub const MIN_RANGE_PIXELS: usize = 100;

impl Preprocess {
    /// Refuses an image (of the scan `name`) that fills fewer than [`MIN_RANGE_PIXELS`] pixels.
    pub fn check_usable(&self, name: &str, img: &RangeImage) -> Result<()> {
        let filled = img.data.iter().filter(|v| **v > 0.0).count();
        if filled < MIN_RANGE_PIXELS {
            return Err(Error::invalid(
                name,
                format!(
                    "only {filled} of {} pixels hold a point within {} m (at least {MIN_RANGE_PIXELS} needed): no usable scan",
                    img.data.len(),
                    self.max_range
                ),
            ));
        }
        Ok(())
    }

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
