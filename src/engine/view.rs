//! What the map page draws: a map's places as one binary array, and a place's stored geometry
//! as images (its range image through the map's sensor profile, and its cloud from above).

use super::Engine;
use crate::error::{Error, Result};
use crate::pose::Geometry;
use crate::scan::{PointCloud, SensorProfile};

/// Magic and version of the binary place array.
pub const POINTS_MAGIC: &[u8; 4] = b"OVPT";
pub const POINTS_VERSION: u32 = 1;

impl Engine {
    /// A map's places with ids above `after`, in id order, as the page reads them
    /// (little-endian): `"OVPT"`, version `u32`, count `u32`, sessions `u32`, the origin `f64 x,
    /// y` (the first place's position; positions are relative to it, so f32 keeps centimetres
    /// over hundreds of kilometres), then per session `u32` byte length and UTF-8 name, padding to
    /// 8 bytes, then `count` ids as `f64` (exact below 2^53), `count` x and `count` y as `f32`,
    /// `count` session indices as `u32`.
    pub fn map_points(&self, map: &str, after: u64) -> Result<Vec<u8>> {
        let maps = self.maps.read().unwrap();
        let st = maps.get(map).ok_or_else(|| Error::NotFound { what: format!("map {}", crate::error::shown(map)) })?;
        let mut rows: Vec<usize> = (0..st.rows.len()).filter(|&r| st.rows[r].0 > after).collect();
        rows.sort_unstable_by_key(|&r| st.rows[r].0);
        let mut sessions: Vec<&str> = Vec::new();
        let mut index: std::collections::HashMap<&str, u32> = std::collections::HashMap::new();
        let session_of: Vec<u32> = rows
            .iter()
            .map(|&r| {
                let s = st.rows[r].1.session.as_str();
                *index.entry(s).or_insert_with(|| {
                    sessions.push(s);
                    sessions.len() as u32 - 1
                })
            })
            .collect();
        let origin = rows.first().map_or([0.0, 0.0], |&r| [st.rows[r].1.pose[3], st.rows[r].1.pose[7]]);
        let mut out = Vec::with_capacity(32 + rows.len() * 20);
        out.extend_from_slice(POINTS_MAGIC);
        out.extend_from_slice(&POINTS_VERSION.to_le_bytes());
        out.extend_from_slice(&(rows.len() as u32).to_le_bytes());
        out.extend_from_slice(&(sessions.len() as u32).to_le_bytes());
        out.extend_from_slice(&origin[0].to_le_bytes());
        out.extend_from_slice(&origin[1].to_le_bytes());
        for s in &sessions {
            out.extend_from_slice(&(s.len() as u32).to_le_bytes());
            out.extend_from_slice(s.as_bytes());
        }
        while out.len() % 8 != 0 {
            out.push(0);
        }
        for &r in &rows {
            out.extend_from_slice(&(st.rows[r].0 as f64).to_le_bytes());
        }
        for k in [3usize, 7] {
            for &r in &rows {
                out.extend_from_slice(
                    &((st.rows[r].1.pose[k] - origin[if k == 3 { 0 } else { 1 }]) as f32).to_le_bytes(),
                );
            }
        }
        for s in session_of {
            out.extend_from_slice(&s.to_le_bytes());
        }
        Ok(out)
    }

    /// A place's stored geometry, decoded (NotFound when the place or its geometry is missing).
    async fn geometry_of(&self, id: u64) -> Result<Geometry> {
        let bytes = self.store.geometry(id).await?.ok_or_else(|| Error::NotFound {
            what: format!("geometry of place {id} (uploaded without a cloud, or its map keeps none)"),
        })?;
        Geometry::decode(&format!("place {id}"), &bytes)
    }

    /// A place's geometry projected through the server's sensor profile (kitti64 without a
    /// model) as a grayscale PNG: near is bright, empty black. The geometry is voxel-downsampled,
    /// so the image is sparser than the scan's own.
    pub async fn range_png(&self, id: u64) -> Result<Vec<u8>> {
        let g = self.geometry_of(id).await?;
        let (sensor, max_range) = match &self.model {
            Some(m) => (m.preprocess.sensor.clone(), m.preprocess.max_range),
            None => (SensorProfile::kitti64(), 80.0),
        };
        let img = crate::scan::project(&PointCloud { xyz: g.points, ..Default::default() }, &sensor, max_range);
        let px: Vec<u8> = img
            .data
            .iter()
            .map(|&r| if r > 0.0 { (255.0 * (1.0 - (r / max_range).min(1.0)).powf(0.7)).max(40.0) as u8 } else { 0 })
            .collect();
        encode_png(img.w as u32, img.h as u32, png::ColorType::Grayscale, &px)
    }

    /// A place's geometry from above: `size` x `size` pixels over +-`half` metres around the
    /// sensor (x to the right, y up), each pixel coloured by its highest point.
    pub async fn cloud_png(&self, id: u64, size: u32, half: f32) -> Result<Vec<u8>> {
        let g = self.geometry_of(id).await?;
        let n = size as usize;
        let mut top = vec![f32::NEG_INFINITY; n * n];
        for p in &g.points {
            let u = ((p[0] + half) / (2.0 * half) * size as f32).floor();
            let v = ((half - p[1]) / (2.0 * half) * size as f32).floor();
            if u >= 0.0 && v >= 0.0 && (u as usize) < n && (v as usize) < n {
                let c = &mut top[v as usize * n + u as usize];
                *c = c.max(p[2]);
            }
        }
        let mut rgb = vec![16u8; n * n * 3];
        for (i, &z) in top.iter().enumerate() {
            if z.is_finite() {
                // ground (about -1.7 m) blue-grey, up to 4 m above it yellow
                let t = ((z + 1.9) / 4.0).clamp(0.0, 1.0);
                rgb[i * 3] = (80.0 + 175.0 * t) as u8;
                rgb[i * 3 + 1] = (110.0 + 120.0 * t) as u8;
                rgb[i * 3 + 2] = (200.0 - 160.0 * t) as u8;
            }
        }
        // the sensor
        let c = n / 2;
        for d in 0..3usize {
            for (dx, dy) in [(d, 0), (0, d)] {
                for (x, y) in [(c + dx, c + dy), (c - dx, c - dy)] {
                    let i = (y * n + x) * 3;
                    rgb[i..i + 3].copy_from_slice(&[255, 60, 60]);
                }
            }
        }
        encode_png(size, size, png::ColorType::Rgb, &rgb)
    }
}

fn encode_png(w: u32, h: u32, color: png::ColorType, data: &[u8]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut e = png::Encoder::new(&mut out, w, h);
    e.set_color(color);
    e.set_depth(png::BitDepth::Eight);
    let mut wr = e.write_header().map_err(|e| Error::Internal(format!("png: {e}")))?;
    wr.write_image_data(data).map_err(|e| Error::Internal(format!("png: {e}")))?;
    wr.finish().map_err(|e| Error::Internal(format!("png: {e}")))?;
    Ok(out)
}
