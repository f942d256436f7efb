//! Sensor profiles: the range image size and the vertical field of view of a spinning LiDAR.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// A spinning LiDAR as the range projection sees it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorProfile {
    /// A short name, used in logs and the fingerprint.
    pub name: String,
    /// Image rows (laser beams).
    pub height: usize,
    /// Image columns (azimuth bins over 360 degrees).
    pub width: usize,
    /// Upper edge of the vertical field of view, degrees (positive up).
    pub fov_up: f64,
    /// Lower edge of the vertical field of view, degrees (negative down).
    pub fov_down: f64,
}

/// The TOML form of a user-defined profile.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ProfileFile {
    name: Option<String>,
    beams: usize,
    width: usize,
    fov_up: f64,
    fov_down: f64,
}

impl SensorProfile {
    /// Velodyne HDL-64E as in KITTI: 64 x 900, +3 / -25 degrees.
    pub fn kitti64() -> Self {
        SensorProfile { name: "kitti64".into(), height: 64, width: 900, fov_up: 3.0, fov_down: -25.0 }
    }

    /// The 32-beam sensor of the Haomo robot: 32 x 900, +15 / -16 degrees.
    pub fn haomo32() -> Self {
        SensorProfile { name: "haomo32".into(), height: 32, width: 900, fov_up: 15.0, fov_down: -16.0 }
    }

    /// `kitti64`, `haomo32`, or the path of a TOML file with `beams`, `width`, `fov_up`,
    /// `fov_down` (degrees) and an optional `name`.
    pub fn parse(spec: &str) -> Result<Self> {
        match spec {
            "kitti64" => Ok(Self::kitti64()),
            "haomo32" => Ok(Self::haomo32()),
            path => Self::from_toml_file(Path::new(path)),
        }
    }

    /// Reads a user-defined profile from a TOML file.
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                Error::invalid(
                    path.display().to_string(),
                    "no such sensor profile: expected kitti64, haomo32 or a TOML file",
                )
            } else {
                Error::io(path, e)
            }
        })?;
        Self::from_toml_str(&path.display().to_string(), &text)
    }

    /// Parses a user-defined profile; `input` names it in errors.
    pub fn from_toml_str(input: &str, text: &str) -> Result<Self> {
        let f: ProfileFile =
            toml::from_str(text).map_err(|e| Error::invalid(input, format!("bad sensor profile: {e}")))?;
        let name = f.name.unwrap_or_else(|| {
            Path::new(input).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "custom".into())
        });
        let p = SensorProfile { name, height: f.beams, width: f.width, fov_up: f.fov_up, fov_down: f.fov_down };
        p.validate(input)?;
        Ok(p)
    }

    /// Checks that the numbers describe a usable image.
    pub fn validate(&self, input: &str) -> Result<()> {
        let bad = |m: String| Err(Error::invalid(input, m));
        if self.height == 0 || self.height > 1024 {
            return bad(format!("beams must be 1..=1024, got {}", self.height));
        }
        if self.width == 0 || self.width > 16384 {
            return bad(format!("width must be 1..=16384, got {}", self.width));
        }
        if !self.fov_up.is_finite()
            || !self.fov_down.is_finite()
            || self.fov_up.abs() > 90.0
            || self.fov_down.abs() > 90.0
        {
            return bad(format!(
                "fov_up and fov_down must be finite degrees in -90..=90, got {} and {}",
                self.fov_up, self.fov_down
            ));
        }
        if self.fov_up <= self.fov_down {
            return bad(format!("fov_up ({}) must be above fov_down ({})", self.fov_up, self.fov_down));
        }
        Ok(())
    }

    /// A canonical one-line description, for the fingerprint and logs.
    pub fn describe(&self) -> String {
        format!("{}:{}x{}:up{}:down{}", self.name, self.height, self.width, self.fov_up, self.fov_down)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn toml_profile_parses_and_validates() {
        let p =
            SensorProfile::from_toml_str("os1.toml", "beams = 128\nwidth = 1024\nfov_up = 22.5\nfov_down = -22.5\n")
                .unwrap();
        assert_eq!((p.height, p.width, p.name.as_str()), (128, 1024, "os1"));
        let e =
            SensorProfile::from_toml_str("x.toml", "beams = 0\nwidth = 900\nfov_up = 3\nfov_down = -25\n").unwrap_err();
        assert!(e.to_string().contains("beams"), "{e}");
        let e = SensorProfile::from_toml_str("x.toml", "beams = 64\nwidth = 900\nfov_up = -30\nfov_down = -25\n")
            .unwrap_err();
        assert!(e.to_string().contains("above"), "{e}");
        let e = SensorProfile::from_toml_str("x.toml", "beams = 64\n").unwrap_err();
        assert!(e.to_string().starts_with("x.toml: bad sensor profile"), "{e}");
    }

    #[test]
    fn unknown_profile_names_the_choices() {
        let e = SensorProfile::parse("velodyne128").unwrap_err().to_string();
        assert!(e.contains("kitti64, haomo32 or a TOML file"), "{e}");
    }
}
