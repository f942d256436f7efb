//! What scans become: decoded points, and the range images they are projected to.

/// A decoded point cloud. Non-finite points never reach it; they are counted instead.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// Points in the sensor frame, metres.
    pub xyz: Vec<[f32; 3]>,
    /// One value per point when the input has intensity, else empty.
    pub intensity: Vec<f32>,
    /// Points dropped because a coordinate was NaN or infinite.
    pub dropped_non_finite: usize,
}

/// A range image, row-major `h x w`, empty pixels -1.
#[derive(Clone, Debug, PartialEq)]
pub struct RangeImage {
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl RangeImage {
    /// The image rolled by `shift` columns (a yaw rotation of the sensor).
    pub fn rolled(&self, shift: usize) -> RangeImage {
        let mut data = vec![0f32; self.data.len()];
        for r in 0..self.h {
            let row = &self.data[r * self.w..(r + 1) * self.w];
            for c in 0..self.w {
                data[r * self.w + (c + shift) % self.w] = row[c];
            }
        }
        RangeImage { h: self.h, w: self.w, data }
    }
}
