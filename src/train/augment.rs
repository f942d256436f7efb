//! Training views of a scan from beside where it was taken: the point cloud as a sensor moved
//! sideways (into the next lane) would see it, projected again. Revisits from the other lane or
//! the other direction of a street are where trained weights miss; these views show the network
//! its training scans from the next lane.

use crate::scan::PointCloud;
use crate::sim::rng::Rng;

/// Sideways views for training: each image of a batch is, with probability `probability`, its
/// scan seen from a sensor moved by a uniform offset in `[-max, max]` metres along its own y axis
/// (left and right; same height and heading).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LateralShift {
    pub max: f64,
    pub probability: f64,
}

impl LateralShift {
    /// The sideways offset of each of `n` images, metres (0: the scan as taken). Two draws per
    /// image whatever is taken, so the offsets of one image do not depend on the others'.
    pub fn offsets(&self, n: usize, rng: &mut Rng) -> Vec<f64> {
        (0..n)
            .map(|_| {
                let take = rng.f64() < self.probability;
                let d = rng.range(-self.max, self.max);
                if take {
                    d
                } else {
                    0.0
                }
            })
            .collect()
    }
}

/// The cloud as a sensor `dy` metres along its own y axis (to its left for positive `dy`) sees
/// it: every point moves by `-dy` along y. What the original sensor could not see stays unseen
/// (its shadows move with the points); the projection's nearest point wins, so what the moved
/// sensor would see in front of it hides what is behind.
pub fn move_sensor_sideways(cloud: &mut PointCloud, dy: f32) {
    for p in &mut cloud.xyz {
        p[1] -= dy;
    }
}

/// Where the moved sensor stands, from its position and its y axis in the map frame (the second
/// column of the pose's rotation): `position + dy * y_axis`.
pub fn moved_position(position: [f64; 3], y_axis: [f64; 3], dy: f64) -> [f64; 3] {
    [position[0] + dy * y_axis[0], position[1] + dy * y_axis[1], position[2] + dy * y_axis[2]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scan::{project, SensorProfile};

    #[test]
    fn offsets_are_deterministic_bounded_and_taken_at_the_probability() {
        let s = LateralShift { max: 4.0, probability: 0.5 };
        let a = s.offsets(4000, &mut Rng::new(3, &[1]));
        assert_eq!(a, s.offsets(4000, &mut Rng::new(3, &[1])));
        assert_ne!(a, s.offsets(4000, &mut Rng::new(3, &[2])));
        assert!(a.iter().all(|d| d.abs() <= 4.0));
        let taken = a.iter().filter(|&&d| d != 0.0).count();
        assert!((1800..2200).contains(&taken), "{taken} of 4000 shifted at probability 0.5");
        assert!(a.iter().any(|&d| d > 3.5) && a.iter().any(|&d| d < -3.5), "both sides, up to the bound");
        // the first images' offsets do not change with the batch size
        assert_eq!(&a[..10], &s.offsets(10, &mut Rng::new(3, &[1]))[..]);
        let all = LateralShift { max: 2.0, probability: 1.0 }.offsets(100, &mut Rng::new(0, &[]));
        assert!(all.iter().all(|&d| d != 0.0 && d.abs() <= 2.0));
    }

    #[test]
    fn a_sensor_moved_sideways_sees_a_wall_nearer_and_its_position_moves_with_it() {
        // a wall 10 m to the sensor's left (y = 10), 20 m long, from 1 m below to 2 m above it
        let mut xyz = Vec::new();
        for i in 0..=200 {
            for k in 0..=30 {
                xyz.push([-10.0 + 0.1 * i as f32, 10.0, -1.0 + 0.1 * k as f32]);
            }
        }
        let mut cloud = PointCloud { xyz, intensity: Vec::new(), dropped_non_finite: 0 };
        let sensor = SensorProfile::kitti64();
        let left_range = |c: &PointCloud| {
            // the column looking along +y: yaw = -atan2(y, x) = -pi/2, u = floor(0.25 W)
            let img = project(c, &sensor, 80.0);
            let u = img.w / 4;
            (0..img.h).map(|v| img.data[v * img.w + u]).filter(|&r| r > 0.0).fold(f32::INFINITY, f32::min)
        };
        let before = left_range(&cloud);
        assert!((before - 10.0).abs() < 0.1, "{before}");
        move_sensor_sideways(&mut cloud, 3.5);
        let after = left_range(&cloud);
        assert!((after - 6.5).abs() < 0.1, "a sensor 3.5 m to the left sees the wall at 6.5 m, got {after}");
        // a sensor heading along the map's x axis has its y axis along the map's y
        assert_eq!(moved_position([5.0, 1.0, 2.0], [0.0, 1.0, 0.0], 3.5), [5.0, 4.5, 2.0]);
        // heading along the map's -y: its left is the map's +x
        assert_eq!(moved_position([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], -2.0), [-2.0, 0.0, 0.0]);
    }
}
