//! Decoding scans: KITTI `.bin` (little-endian f32 x, y, z, intensity), PCD (ascii, binary and
//! binary_compressed, through `pcd-rs`), and `.npy` range images (H x W float32) that skip the
//! projection. Every error names the input and says what is wrong with it.

use super::project::RangeImage;
use crate::error::{Error, Result};
use std::path::Path;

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

/// What an input decodes to: points to project, or a range image that is already projected.
#[derive(Clone, Debug)]
pub enum Decoded {
    Cloud(PointCloud),
    Image(RangeImage),
}

/// The input formats overlapd reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScanFormat {
    /// KITTI velodyne `.bin`.
    Bin,
    /// Point Cloud Library `.pcd`.
    Pcd,
    /// NumPy `.npy` range image.
    Npy,
}

impl ScanFormat {
    /// The format of a file, by extension, falling back to the content's magic bytes.
    pub fn detect(path: &Path, head: &[u8]) -> ScanFormat {
        match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
            Some("pcd") => ScanFormat::Pcd,
            Some("npy") => ScanFormat::Npy,
            Some("bin") => ScanFormat::Bin,
            _ => Self::sniff(head),
        }
    }

    /// The format of bytes by their magic: NumPy's `\x93NUMPY`, a PCD header, else KITTI `.bin`.
    pub fn sniff(head: &[u8]) -> ScanFormat {
        if head.starts_with(b"\x93NUMPY") {
            ScanFormat::Npy
        } else if head.starts_with(b"# .PCD") || head.starts_with(b"VERSION") || head.starts_with(b"FIELDS") {
            ScanFormat::Pcd
        } else {
            ScanFormat::Bin
        }
    }
}

/// Limits that protect the server and the CLI from absurd inputs.
#[derive(Clone, Debug)]
pub struct DecodeLimits {
    /// The most points a cloud may have.
    pub max_points: usize,
}

impl Default for DecodeLimits {
    fn default() -> Self {
        DecodeLimits { max_points: 4_000_000 }
    }
}

/// Reads and decodes a scan file.
pub fn decode_file(path: &Path, limits: &DecodeLimits) -> Result<Decoded> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let format = ScanFormat::detect(path, &bytes);
    decode(&path.display().to_string(), &bytes, format, limits)
}

/// Decodes bytes of a known format; `input` names them in errors.
pub fn decode(input: &str, bytes: &[u8], format: ScanFormat, limits: &DecodeLimits) -> Result<Decoded> {
    match format {
        ScanFormat::Bin => decode_bin(input, bytes, limits).map(Decoded::Cloud),
        ScanFormat::Pcd => decode_pcd(input, bytes, limits).map(Decoded::Cloud),
        ScanFormat::Npy => decode_npy(input, bytes).map(Decoded::Image),
    }
}

/// Adds a point unless a coordinate is not finite.
fn push_point(cloud: &mut PointCloud, p: [f32; 3], intensity: Option<f32>) {
    if p.iter().all(|c| c.is_finite()) {
        cloud.xyz.push(p);
        if let Some(i) = intensity {
            cloud.intensity.push(i);
        }
    } else {
        cloud.dropped_non_finite += 1;
    }
}

fn check_count(input: &str, n: usize, limits: &DecodeLimits) -> Result<()> {
    if n == 0 {
        return Err(Error::invalid(input, "empty scan: no points"));
    }
    if n > limits.max_points {
        return Err(Error::invalid(
            input,
            format!("{n} points is more than the limit of {} (raise it with --max-points)", limits.max_points),
        ));
    }
    Ok(())
}

fn check_not_all_dropped(input: &str, cloud: &PointCloud) -> Result<()> {
    if cloud.xyz.is_empty() {
        return Err(Error::invalid(
            input,
            format!("no finite points ({} non-finite dropped)", cloud.dropped_non_finite),
        ));
    }
    Ok(())
}

/// KITTI `.bin`: records of four little-endian f32 (x, y, z, intensity).
pub fn decode_bin(input: &str, bytes: &[u8], limits: &DecodeLimits) -> Result<PointCloud> {
    if bytes.len() % 16 != 0 {
        return Err(Error::invalid(
            input,
            format!(
                "KITTI .bin length {} is not a multiple of 16 bytes (4 little-endian f32 per point: x, y, z, intensity)",
                bytes.len()
            ),
        ));
    }
    let n = bytes.len() / 16;
    check_count(input, n, limits)?;
    let mut cloud = PointCloud { xyz: Vec::with_capacity(n), intensity: Vec::with_capacity(n), dropped_non_finite: 0 };
    for rec in bytes.chunks_exact(16) {
        let f = |i: usize| f32::from_le_bytes([rec[i], rec[i + 1], rec[i + 2], rec[i + 3]]);
        push_point(&mut cloud, [f(0), f(4), f(8)], Some(f(12)));
    }
    check_not_all_dropped(input, &cloud)?;
    Ok(cloud)
}

/// PCD, ascii or binary; fields x, y, z and an optional intensity in any order, others skipped.
pub fn decode_pcd(input: &str, bytes: &[u8], limits: &DecodeLimits) -> Result<PointCloud> {
    use pcd_rs::{DynReader, Field};
    let bad = |m: String| Error::invalid(input, m);
    let reader = DynReader::from_bytes(bytes).map_err(|e| bad(format!("malformed PCD header: {e}")))?;
    let meta = reader.meta().clone();
    let names: Vec<&str> = meta.field_defs.fields.iter().map(|f| f.name.as_str()).collect();
    let find = |name: &str| names.iter().position(|n| n.eq_ignore_ascii_case(name));
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err(bad(format!("PCD has fields [{}]; x, y and z are required", names.join(", "))));
    };
    let ii = find("intensity").or_else(|| find("i"));
    for &k in [Some(ix), Some(iy), Some(iz), ii].iter().flatten() {
        if meta.field_defs.fields[k].count != 1 {
            return Err(bad(format!(
                "PCD field {} has COUNT {}, expected 1",
                names[k], meta.field_defs.fields[k].count
            )));
        }
    }
    check_count(input, meta.num_points as usize, limits)?;
    let value = |f: &Field| -> f64 {
        match f {
            Field::I8(v) => v[0] as f64,
            Field::I16(v) => v[0] as f64,
            Field::I32(v) => v[0] as f64,
            Field::I64(v) => v[0] as f64,
            Field::U8(v) => v[0] as f64,
            Field::U16(v) => v[0] as f64,
            Field::U32(v) => v[0] as f64,
            Field::U64(v) => v[0] as f64,
            Field::F32(v) => v[0] as f64,
            Field::F64(v) => v[0],
        }
    };
    let n = meta.num_points as usize;
    let mut cloud = PointCloud { xyz: Vec::with_capacity(n), intensity: Vec::new(), dropped_non_finite: 0 };
    let mut read = 0usize;
    for (k, rec) in reader.enumerate() {
        let rec = rec.map_err(|e| bad(format!("malformed PCD data at point {k}: {e}")))?;
        let f = &rec.0;
        if f.len() != names.len() {
            return Err(bad(format!("PCD point {k} has {} fields, header declares {}", f.len(), names.len())));
        }
        let p = [value(&f[ix]) as f32, value(&f[iy]) as f32, value(&f[iz]) as f32];
        push_point(&mut cloud, p, ii.map(|i| value(&f[i]) as f32));
        read += 1;
        if read > limits.max_points {
            return Err(bad(format!("more than the limit of {} points", limits.max_points)));
        }
    }
    if read != n {
        return Err(bad(format!("PCD header declares {n} points, data holds {read}")));
    }
    check_not_all_dropped(input, &cloud)?;
    Ok(cloud)
}

/// `.npy` range image: a 2-D float32 (or float64) array, C or Fortran order.
pub fn decode_npy(input: &str, bytes: &[u8]) -> Result<RangeImage> {
    let bad = |m: String| Error::invalid(input, m);
    let npy = npyz::NpyFile::new(bytes).map_err(|e| bad(format!("malformed .npy: {e}")))?;
    let shape: Vec<u64> = npy.shape().to_vec();
    let order = npy.order();
    let (h, w) = match shape.as_slice() {
        [h, w] => (*h as usize, *w as usize),
        [1, h, w] => (*h as usize, *w as usize),
        _ => return Err(bad(format!("range image must be 2-D (H x W), got shape {shape:?}"))),
    };
    if h == 0 || w == 0 {
        return Err(bad(format!("range image is empty (shape {shape:?})")));
    }
    let dtype = npy.dtype();
    let descr = dtype.descr().trim_matches(|c| c == '\'' || c == '"').to_string();
    let mut data: Vec<f32> = match descr.as_str() {
        "<f4" | "|f4" => npy.into_vec::<f32>().map_err(|e| bad(format!("reading .npy data: {e}")))?,
        "<f8" => npy
            .into_vec::<f64>()
            .map_err(|e| bad(format!("reading .npy data: {e}")))?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        other => return Err(bad(format!("range image dtype {other} is not supported; expected float32 (<f4)"))),
    };
    if data.len() != h * w {
        return Err(bad(format!("shape {shape:?} needs {} values, file holds {}", h * w, data.len())));
    }
    if order == npyz::Order::Fortran {
        let mut c = vec![0f32; h * w];
        for r in 0..h {
            for col in 0..w {
                c[r * w + col] = data[col * h + r];
            }
        }
        data = c;
    }
    if let Some(k) = data.iter().position(|v| !v.is_finite()) {
        return Err(bad(format!("range image has a non-finite value at row {}, column {}", k / w, k % w)));
    }
    Ok(RangeImage { h, w, data })
}

/// Writes a float32 C-order `.npy` of the given shape.
pub fn write_npy_f32(path: &Path, shape: &[usize], data: &[f32]) -> Result<()> {
    use npyz::WriterBuilder;
    assert_eq!(shape.iter().product::<usize>(), data.len(), "npy shape and data disagree");
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
    let mut w = npyz::WriteOptions::new()
        .default_dtype()
        .shape(&shape)
        .writer(std::io::BufWriter::new(file))
        .begin_nd()
        .map_err(|e| Error::io(path, e))?;
    w.extend(data.iter().copied()).map_err(|e| Error::io(path, e))?;
    w.finish().map_err(|e| Error::io(path, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bin(points: &[[f32; 4]]) -> Vec<u8> {
        points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect()
    }

    #[test]
    fn bin_length_not_multiple_of_16_is_named() {
        let e = decode_bin("scan.bin", &[0u8; 17], &DecodeLimits::default()).unwrap_err().to_string();
        assert!(e.starts_with("scan.bin: KITTI .bin length 17 is not a multiple of 16"), "{e}");
    }

    #[test]
    fn empty_and_oversize_clouds_are_refused() {
        let e = decode_bin("a.bin", &[], &DecodeLimits::default()).unwrap_err().to_string();
        assert!(e.contains("empty scan"), "{e}");
        let b = bin(&[[1.0, 2.0, 3.0, 0.0]; 5]);
        let e = decode_bin("a.bin", &b, &DecodeLimits { max_points: 4 }).unwrap_err().to_string();
        assert!(e.contains("more than the limit of 4"), "{e}");
    }

    #[test]
    fn non_finite_points_are_dropped_and_counted() {
        let b = bin(&[
            [1.0, 2.0, 3.0, 0.5],
            [f32::NAN, 0.0, 0.0, 0.0],
            [0.0, f32::INFINITY, 1.0, 0.0],
            [4.0, 5.0, 6.0, 0.25],
        ]);
        let c = decode_bin("a.bin", &b, &DecodeLimits::default()).unwrap();
        assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(c.intensity, vec![0.5, 0.25]);
        assert_eq!(c.dropped_non_finite, 2);
        let all_bad = bin(&[[f32::NAN, 0.0, 0.0, 0.0]]);
        assert!(decode_bin("a.bin", &all_bad, &DecodeLimits::default()).is_err());
    }

    #[test]
    fn pcd_ascii_fields_in_any_order() {
        let text = "# .PCD v0.7\nVERSION 0.7\nFIELDS intensity z rgb y x\nSIZE 4 4 4 4 4\nTYPE F F U F F\nCOUNT 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n0.5 3 7 2 1\n0.25 6 7 5 4\n";
        let c = decode_pcd("a.pcd", text.as_bytes(), &DecodeLimits::default()).unwrap();
        assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(c.intensity, vec![0.5, 0.25]);
    }

    #[test]
    fn pcd_binary_without_intensity() {
        let mut b = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n".to_vec();
        for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        let c = decode_pcd("b.pcd", &b, &DecodeLimits::default()).unwrap();
        assert_eq!(c.xyz, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert!(c.intensity.is_empty());
    }

    #[test]
    fn malformed_pcd_header_is_named() {
        let e = decode_pcd("c.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\n", &DecodeLimits::default())
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("c.pcd: malformed PCD header"), "{e}");
        let no_z = "VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nWIDTH 1\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1\nDATA ascii\n1 2\n";
        let e = decode_pcd("d.pcd", no_z.as_bytes(), &DecodeLimits::default()).unwrap_err().to_string();
        assert!(e.contains("x, y and z are required"), "{e}");
    }

    #[test]
    fn npy_round_trip_and_bad_shapes() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.npy");
        let data: Vec<f32> = (0..12).map(|v| v as f32).collect();
        write_npy_f32(&p, &[3, 4], &data).unwrap();
        let img = decode_npy("r.npy", &std::fs::read(&p).unwrap()).unwrap();
        assert_eq!((img.h, img.w), (3, 4));
        assert_eq!(img.data, data);
        write_npy_f32(&p, &[12], &data).unwrap();
        let e = decode_npy("r.npy", &std::fs::read(&p).unwrap()).unwrap_err().to_string();
        assert!(e.contains("must be 2-D"), "{e}");
        assert!(decode_npy("x.npy", b"\x93NUMPY garbage").is_err());
    }

    #[test]
    fn format_detection() {
        assert_eq!(ScanFormat::detect(Path::new("a.PCD"), b""), ScanFormat::Pcd);
        assert_eq!(ScanFormat::detect(Path::new("a.scan"), b"\x93NUMPY"), ScanFormat::Npy);
        assert_eq!(ScanFormat::detect(Path::new("a"), b"# .PCD v0.7"), ScanFormat::Pcd);
        assert_eq!(ScanFormat::detect(Path::new("000001"), &[0u8; 16]), ScanFormat::Bin);
    }
}
