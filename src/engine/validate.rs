//! The rules for names, descriptors and poses that every operation checks.

use super::*;

/// Checks a map name: `[a-z0-9_-]{1,64}`.
pub fn validate_map_name(name: &str) -> Result<()> {
    if name.is_empty()
        || name.len() > 64
        || !name.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
    {
        return Err(Error::invalid(format!("map name {}", crate::error::shown(name)), "must match [a-z0-9_-]{1,64}"));
    }
    Ok(())
}

/// How far from 1 a descriptor's L2 norm may be (reduced-precision round trips stay far inside).
pub const DESCRIPTOR_NORM_TOLERANCE: f64 = 0.01;

/// Checks a descriptor: 256 finite values with unit L2 norm (the one rule: refused otherwise,
/// never silently normalized, so a broken on-board pipeline is noticed).
pub fn validate_descriptor(input: &str, d: &[f32]) -> Result<()> {
    if d.len() != DESC_DIM {
        return Err(Error::invalid(input, format!("descriptor has {} values, expected {DESC_DIM}", d.len())));
    }
    if let Some(i) = d.iter().position(|v| !v.is_finite()) {
        return Err(Error::invalid(input, format!("descriptor value {i} is not finite")));
    }
    if d.iter().all(|v| *v == 0.0) {
        return Err(Error::invalid(input, "descriptor is all zeros"));
    }
    let norm = d.iter().map(|v| (*v as f64) * (*v as f64)).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > DESCRIPTOR_NORM_TOLERANCE {
        return Err(Error::invalid(
            input,
            format!(
                "descriptor has L2 norm {norm:.4}; descriptors are unit vectors (the network L2-normalizes its output), so normalize it (within {DESCRIPTOR_NORM_TOLERANCE} of 1)"
            ),
        ));
    }
    Ok(())
}

/// Checks a pose: 16 finite numbers, a rigid transform (orthonormal rotation with det +1, last row 0 0 0 1).
pub fn validate_pose(input: &str, p: &[f64]) -> Result<[f64; 16]> {
    let bad = |m: String| Err(Error::invalid(input, m));
    if p.len() != 16 {
        return bad(format!("pose has {} numbers, expected 16 (4x4 row-major)", p.len()));
    }
    if p.iter().any(|v| !v.is_finite()) {
        return bad("pose has a non-finite number".into());
    }
    let r = |i: usize, j: usize| p[i * 4 + j];
    if (r(3, 0).abs() + r(3, 1).abs() + r(3, 2).abs() + (r(3, 3) - 1.0).abs()) > 1e-6 {
        return bad("pose's last row must be 0 0 0 1".into());
    }
    for i in 0..3 {
        for j in 0..3 {
            let dot: f64 = (0..3).map(|k| r(k, i) * r(k, j)).sum();
            let want = if i == j { 1.0 } else { 0.0 };
            if (dot - want).abs() > 1e-3 {
                return bad("pose is not rigid: its rotation is not orthonormal".into());
            }
        }
    }
    let det = r(0, 0) * (r(1, 1) * r(2, 2) - r(1, 2) * r(2, 1)) - r(0, 1) * (r(1, 0) * r(2, 2) - r(1, 2) * r(2, 0))
        + r(0, 2) * (r(1, 0) * r(2, 1) - r(1, 1) * r(2, 0));
    if (det - 1.0).abs() > 1e-3 {
        return bad(format!("pose is not rigid: rotation determinant {det:.4}, expected 1"));
    }
    Ok(p.try_into().unwrap())
}
