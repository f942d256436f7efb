//! Decoding scans: KITTI `.bin` (little-endian f32 x, y, z, intensity), PCD (ascii, binary and
//! binary_compressed, through `pcd-rs`), and `.npy` range images (H x W float32) that skip the
//! projection. Every error names the input and says what is wrong with it.

pub use super::types::{PointCloud, RangeImage};
use crate::error::{Error, Result};
use std::path::Path;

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

    /// The format of a scan file: `.bin`, `.pcd` or `.npy` by extension; a file without an
    /// extension by its content ([`ScanFormat::of_body`]); any other extension is refused by name.
    pub fn of_file(path: &Path, bytes: &[u8]) -> Result<ScanFormat> {
        let input = path.display().to_string();
        match path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase()).as_deref() {
            Some("pcd") => Ok(ScanFormat::Pcd),
            Some("npy") => Ok(ScanFormat::Npy),
            Some("bin") => Ok(ScanFormat::Bin),
            None => Self::of_body(&input, bytes),
            Some(other) => Err(Error::invalid(
                input,
                format!("unsupported scan file extension .{other} (overlapd reads KITTI .bin, .pcd and .npy)"),
            )),
        }
    }

    /// The format of a scan sent as bytes: a NumPy or PCD header says so; PLY and text are
    /// recognised and refused by name (a 16-byte-aligned PLY or a text file would otherwise
    /// decode as KITTI `.bin` garbage); anything else is KITTI `.bin`.
    pub fn of_body(input: &str, bytes: &[u8]) -> Result<ScanFormat> {
        let head = &bytes[..bytes.len().min(256)];
        match Self::sniff(head) {
            ScanFormat::Bin => {}
            other => return Ok(other),
        }
        if head.starts_with(b"ply\n") || head.starts_with(b"ply\r\n") {
            return Err(Error::invalid(
                input,
                "this is a PLY file; send a KITTI .bin or a PCD (convert it, e.g. with pcl_ply2pcd)",
            ));
        }
        let text = |b: &u8| matches!(b, b'\t' | b'\n' | b'\r' | 0x20..=0x7e);
        if !head.is_empty() && head.iter().all(text) {
            return Err(Error::invalid(
                input,
                "this looks like text, not a KITTI .bin (little-endian f32 x, y, z, intensity) or a PCD",
            ));
        }
        Ok(ScanFormat::Bin)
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
    let format = ScanFormat::of_file(path, &bytes)?;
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
    if !bytes.len().is_multiple_of(16) {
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
    check_pcd_compressed_sizes(input, bytes, limits)?;
    // pcd-rs is third-party code on untrusted bytes: a panic inside it is a refusal, not a crash
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| decode_pcd_unchecked(input, bytes, limits))) {
        Ok(r) => r,
        Err(_) => Err(Error::invalid(input, "malformed PCD: the reader failed on its data")),
    }
}

/// A `binary_compressed` body starts with its compressed and uncompressed sizes: both must fit
/// the file and the point limit before pcd-rs sizes anything by them.
fn check_pcd_compressed_sizes(input: &str, bytes: &[u8], limits: &DecodeLimits) -> Result<()> {
    let tag = b"\nDATA binary_compressed";
    let Some(at) = bytes.windows(tag.len()).position(|w| w == tag) else { return Ok(()) };
    let Some(eol) = bytes[at + 1..].iter().position(|&b| b == b'\n').map(|p| at + 1 + p) else {
        return Err(Error::invalid(input, "malformed PCD: no data after DATA binary_compressed"));
    };
    let body = &bytes[eol + 1..];
    if body.len() < 8 {
        return Err(Error::invalid(input, "malformed PCD: binary_compressed body shorter than its 8-byte size header"));
    }
    let compressed = u32::from_le_bytes(body[..4].try_into().unwrap()) as usize;
    let raw = u32::from_le_bytes(body[4..8].try_into().unwrap()) as usize;
    // the inflated body must be exactly POINTS records of sum(SIZE x COUNT) bytes (pcd-rs
    // indexes past a shorter one)
    let header = String::from_utf8_lossy(&bytes[..at]);
    let numbers = |key: &str| -> Option<Vec<usize>> {
        let line = header.lines().find(|l| l.split_whitespace().next() == Some(key))?;
        line.split_whitespace().skip(1).map(|t| t.parse().ok()).collect()
    };
    let record = match (numbers("SIZE"), numbers("COUNT")) {
        (Some(size), Some(count)) if size.len() == count.len() => {
            size.iter().zip(&count).try_fold(0usize, |acc, (s, c)| acc.checked_add(s.checked_mul(*c)?))
        }
        (Some(size), None) => size.iter().try_fold(0usize, |acc, s| acc.checked_add(*s)),
        _ => None,
    };
    let points = numbers("POINTS").and_then(|p| p.first().copied());
    match (record, points) {
        (Some(r), Some(p)) if r.checked_mul(p) == Some(raw) => {}
        _ => {
            return Err(Error::invalid(
                input,
                format!("malformed PCD: binary_compressed body inflates to {raw} bytes, not POINTS x the record size"),
            ))
        }
    }
    if compressed > body.len() - 8 {
        return Err(Error::invalid(
            input,
            format!(
                "malformed PCD: compressed size {compressed} is larger than the {} bytes that follow",
                body.len() - 8
            ),
        ));
    }
    // 8 fields of 8 bytes per point is more than any x, y, z, intensity layout needs
    if raw > limits.max_points.saturating_mul(64) {
        return Err(Error::invalid(input, format!("PCD body inflates to {raw} bytes, past the point limit")));
    }
    Ok(())
}

fn decode_pcd_unchecked(input: &str, bytes: &[u8], limits: &DecodeLimits) -> Result<PointCloud> {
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

/// A range image's `.npy` header is a short dict of plain values (`{'descr': '<f4',
/// 'fortran_order': False, 'shape': (64, 900), }`). Anything longer or nested is refused before
/// the header parser sees it (nested brackets made it take seconds per 300-byte file).
fn check_npy_header(bytes: &[u8]) -> std::result::Result<(), String> {
    if !bytes.starts_with(b"\x93NUMPY") || bytes.len() < 10 {
        return Err("no NumPy magic".into());
    }
    let (len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize, 12),
        v => return Err(format!("format version {v} is not 1, 2 or 3")),
    };
    if len > 4096 || start + len > bytes.len() {
        return Err(format!("header of {len} bytes does not fit a {}-byte file or the 4096-byte limit", bytes.len()));
    }
    let header = &bytes[start..start + len];
    let plain = |b: &u8| b.is_ascii_alphanumeric() || b" \t\n'\"{}():,<>|=_.-".contains(b);
    let count = |c: u8| header.iter().filter(|&&b| b == c).count();
    if !header.iter().all(plain) || count(b'{') != 1 || count(b'}') != 1 || count(b'(') > 1 || count(b')') > 1 {
        return Err(
            "header is not a plain dict of descr, fortran_order and shape (structured dtypes are not range images)"
                .into(),
        );
    }
    Ok(())
}

/// The largest range image side accepted (sensor images are 32-128 x 900-2048).
pub const MAX_IMAGE_SIDE: usize = 1 << 14;

/// `.npy` range image: a 2-D float32 (or float64) array, C or Fortran order.
pub fn decode_npy(input: &str, bytes: &[u8]) -> Result<RangeImage> {
    let bad = |m: String| Error::invalid(input, m);
    check_npy_header(bytes).map_err(|m| bad(format!("malformed .npy: {m}")))?;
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
    // the shape must fit the bytes the file really has, before anything is sized by it
    let esize = if descr.ends_with('8') { 8 } else { 4 };
    let fits = h.checked_mul(w).filter(|&n| {
        h <= MAX_IMAGE_SIDE && w <= MAX_IMAGE_SIDE && n.checked_mul(esize).is_some_and(|b| b <= bytes.len())
    });
    if fits.is_none() {
        return Err(bad(format!(
            "shape {shape:?} does not fit the file's {} bytes (at most {MAX_IMAGE_SIDE} pixels a side)",
            bytes.len()
        )));
    }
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
        let e = ScanFormat::of_file(Path::new("cloud.ply"), b"ply\n").unwrap_err().to_string();
        assert!(e.contains("unsupported scan file extension .ply"), "{e}");
        let e = ScanFormat::of_body("scan", b"ply\nformat binary_little_endian 1.0\n").unwrap_err().to_string();
        assert!(e.contains("PLY"), "{e}");
        let e = ScanFormat::of_body("scan", &b"0.1 0.2 0.3 0.4\n".repeat(4)).unwrap_err().to_string();
        assert!(e.contains("looks like text"), "{e}");
        assert_eq!(ScanFormat::of_body("scan", b"VERSION 0.7\n").unwrap(), ScanFormat::Pcd);
        assert_eq!(ScanFormat::of_body("scan", &1.5f32.to_le_bytes().repeat(16)).unwrap(), ScanFormat::Bin);
    }
}
