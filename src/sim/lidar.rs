//! A spinning LiDAR: the profile's beams spread over its vertical field of view, at least 1 800
//! azimuth steps, range noise and dropouts, ray-cast into a [`Scene`].

use super::drive::DrivePose;
use super::rng::Rng;
use super::scene::{Object, Scene, Visited};
use crate::scan::SensorProfile;

/// Sensor model.
#[derive(Clone, Debug)]
pub struct Lidar {
    pub profile: SensorProfile,
    pub azimuth_steps: usize,
    pub max_range: f64,
    /// Sensor height above the ground, metres (KITTI: 1.73).
    pub height: f64,
    /// Range noise, standard deviation in metres.
    pub noise: f64,
    /// Fraction of returns dropped.
    pub dropout: f64,
}

impl Lidar {
    pub fn new(profile: SensorProfile) -> Lidar {
        Lidar { profile, azimuth_steps: 1800, max_range: 120.0, height: 1.73, noise: 0.02, dropout: 0.03 }
    }

    /// One sweep from `pose`: points (x, y, z, intensity) in the sensor frame.
    pub fn scan(&self, town: &Scene, pose: &DrivePose, moving: &[Object], rng: &mut Rng) -> Vec<[f32; 4]> {
        let p = &self.profile;
        let o = [pose.x, pose.y, town.ground_z(pose.x, pose.y) + self.height];
        let (ch, sh) = (pose.heading.cos(), pose.heading.sin());
        let mut out = Vec::with_capacity(p.height * self.azimuth_steps);
        let mut visited = Visited::new(town);
        for b in 0..p.height {
            // beams evenly spaced inside the field of view (half a beam from each edge)
            let frac = (b as f64 + 0.5) / p.height as f64;
            let el = (p.fov_up - frac * (p.fov_up - p.fov_down)).to_radians();
            let (ce, se) = (el.cos(), el.sin());
            for a in 0..self.azimuth_steps {
                let az = (a as f64 + rng.range(-0.1, 0.1)) / self.azimuth_steps as f64 * std::f64::consts::TAU;
                let local = [ce * az.cos(), ce * az.sin(), se];
                let d = [ch * local[0] - sh * local[1], sh * local[0] + ch * local[1], local[2]];
                let Some((t, intensity)) = town.cast(o, d, self.max_range, moving, &mut visited) else { continue };
                if rng.f64() < self.dropout {
                    continue;
                }
                let r = t + self.noise * rng.normal();
                if r <= 0.1 {
                    continue;
                }
                let i = (intensity as f64 + 0.05 * rng.normal()).clamp(0.0, 1.0);
                out.push([(local[0] * r) as f32, (local[1] * r) as f32, (local[2] * r) as f32, i as f32]);
            }
        }
        out
    }
}
