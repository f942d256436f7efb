//! Sequences in the KITTI odometry layout: `velodyne/NNNNNN.bin` (or `.npy` range images, as
//! `overlapd simulate --scans range-images` writes), `poses.txt` (camera poses,
//! 12 numbers a line, 3x4 row-major), `calib.txt` (`Tr`: velodyne to camera), optional
//! `times.txt`. Frames may be missing from `velodyne/`; poses are indexed by the file number.
//!
//! LiDAR poses as the reference computes them: `inv(Tr) * inv(P_0) * P_k * Tr`, i.e. relative to
//! the first frame. [`PoseFrame::Absolute`] skips the `inv(P_0)` so that two sequences recorded
//! in one map frame (sessions of a town) stay comparable.

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// A 4x4 rigid transform, row-major, f64.
pub type Pose = [[f64; 4]; 4];

/// Identity.
pub const IDENTITY: Pose = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]];

/// `a * b`.
pub fn mul(a: &Pose, b: &Pose) -> Pose {
    let mut c = [[0.0; 4]; 4];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// The inverse of a rigid transform (`[R t; 0 1]` -> `[R^T -R^T t; 0 1]`).
pub fn inv_rigid(p: &Pose) -> Pose {
    let mut r = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = p[j][i];
        }
    }
    for row in r.iter_mut().take(3) {
        row[3] = -(0..3).map(|k| row[k] * p[k][3]).sum::<f64>();
    }
    r
}

/// The general inverse of a 4x4 matrix (calibration `Tr` need not be exactly rigid).
pub fn inv4(m: &Pose) -> Option<Pose> {
    let mut a = *m;
    let mut inv = IDENTITY;
    for col in 0..4 {
        let piv = (col..4).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs()))?;
        if a[piv][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, piv);
        inv.swap(col, piv);
        let d = a[col][col];
        for j in 0..4 {
            a[col][j] /= d;
            inv[col][j] /= d;
        }
        for r in 0..4 {
            if r != col {
                let f = a[r][col];
                for j in 0..4 {
                    a[r][j] -= f * a[col][j];
                    inv[r][j] -= f * inv[col][j];
                }
            }
        }
    }
    Some(inv)
}

/// Applies a pose to a point.
pub fn apply(p: &Pose, x: [f64; 3]) -> [f64; 3] {
    [
        p[0][0] * x[0] + p[0][1] * x[1] + p[0][2] * x[2] + p[0][3],
        p[1][0] * x[0] + p[1][1] * x[1] + p[1][2] * x[2] + p[1][3],
        p[2][0] * x[0] + p[2][1] * x[1] + p[2][2] * x[2] + p[2][3],
    ]
}

/// Parses lines of 12 numbers (3x4 row-major) into poses.
pub fn parse_poses(input: &str, text: &str) -> Result<Vec<Pose>> {
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| Error::invalid(input, format!("line {}: {e}", ln + 1)))?;
        if v.len() != 12 {
            return Err(Error::invalid(
                input,
                format!("line {}: {} numbers, expected 12 (a 3x4 pose)", ln + 1, v.len()),
            ));
        }
        let mut p = IDENTITY;
        for r in 0..3 {
            p[r].copy_from_slice(&v[r * 4..r * 4 + 4]);
        }
        out.push(p);
    }
    Ok(out)
}

/// Reads `Tr` (and checks the file) from a KITTI `calib.txt`.
pub fn parse_calib_tr(input: &str, text: &str) -> Result<Pose> {
    for line in text.lines() {
        let Some((key, rest)) = line.split_once(':') else { continue };
        if key.trim() == "Tr" || key.trim() == "Tr_velo_to_cam" {
            let v: Vec<f64> = rest
                .split_whitespace()
                .map(|t| t.parse::<f64>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|e| Error::invalid(input, format!("Tr: {e}")))?;
            if v.len() != 12 {
                return Err(Error::invalid(input, format!("Tr has {} numbers, expected 12", v.len())));
            }
            let mut p = IDENTITY;
            for r in 0..3 {
                p[r].copy_from_slice(&v[r * 4..r * 4 + 4]);
            }
            return Ok(p);
        }
    }
    Err(Error::invalid(input, "no Tr line (velodyne to camera)"))
}

/// Whether LiDAR poses are relative to the first frame (the reference) or in the file's frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseFrame {
    /// `inv(Tr) * inv(P_0) * P_k * Tr`, as the reference.
    FirstFrame,
    /// `inv(Tr) * P_k * Tr`: keeps a frame shared between sequences.
    Absolute,
}

/// One frame of a sequence that has a scan.
#[derive(Clone, Debug)]
pub struct Frame {
    /// The file number, which indexes poses and times.
    pub index: usize,
    pub path: PathBuf,
    /// LiDAR pose.
    pub pose: Pose,
    /// Seconds, when `times.txt` is present.
    pub time: Option<f64>,
}

impl Frame {
    /// The LiDAR's position, metres.
    pub fn position(&self) -> [f64; 3] {
        [self.pose[0][3], self.pose[1][3], self.pose[2][3]]
    }

    /// The LiDAR's y axis (its left) in the poses' frame: the second column of the rotation.
    pub fn y_axis(&self) -> [f64; 3] {
        [self.pose[0][1], self.pose[1][1], self.pose[2][1]]
    }
}

/// Euclidean distance between two positions, metres.
pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// Distance in the ground plane (x, y), metres: the place-recognition protocol's.
pub fn planar_distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A sequence in the KITTI layout.
#[derive(Clone, Debug)]
pub struct Sequence {
    pub dir: PathBuf,
    /// Frames with a scan, by file number.
    pub frames: Vec<Frame>,
    /// Number of poses in the poses file.
    pub num_poses: usize,
}

impl Sequence {
    /// Opens `dir`: scans in `velodyne/`, poses from `lidar_poses` (already LiDAR-frame poses)
    /// or from `poses.txt` + `calib.txt`.
    pub fn open(dir: &Path, frame: PoseFrame, lidar_poses: Option<&Path>) -> Result<Sequence> {
        let read = |p: &Path| std::fs::read_to_string(p).map_err(|e| Error::io(p, e));
        let velo = dir.join("velodyne");
        let poses: Vec<Pose> = if let Some(lp) = lidar_poses {
            parse_poses(&lp.display().to_string(), &read(lp)?)?
        } else {
            let pp = dir.join("poses.txt");
            if !pp.is_file() {
                return Err(Error::invalid(
                    dir.display().to_string(),
                    "no poses.txt: a sequence needs poses (KITTI layout: velodyne/, poses.txt, calib.txt)",
                ));
            }
            let cam = parse_poses(&pp.display().to_string(), &read(&pp)?)?;
            let cp = dir.join("calib.txt");
            let tr = parse_calib_tr(&cp.display().to_string(), &read(&cp)?)?;
            let tr_inv = inv4(&tr).ok_or_else(|| Error::invalid(cp.display().to_string(), "Tr is singular"))?;
            let p0_inv = match (frame, cam.first()) {
                (PoseFrame::FirstFrame, Some(p0)) => {
                    inv4(p0).ok_or_else(|| Error::invalid(pp.display().to_string(), "pose 0 is singular"))?
                }
                _ => IDENTITY,
            };
            cam.iter().map(|p| mul(&mul(&mul(&tr_inv, &p0_inv), p), &tr)).collect()
        };
        let times: Option<Vec<f64>> = {
            let tp = dir.join("times.txt");
            if tp.is_file() {
                let text = read(&tp)?;
                Some(
                    text.split_whitespace()
                        .map(|t| t.parse::<f64>().map_err(|e| Error::invalid(tp.display().to_string(), e.to_string())))
                        .collect::<Result<_>>()?,
                )
            } else {
                None
            }
        };
        let entries = std::fs::read_dir(&velo).map_err(|e| Error::io(&velo, e))?;
        let mut frames = Vec::new();
        for e in entries {
            let e = e.map_err(|e| Error::io(&velo, e))?;
            let path = e.path();
            // points, or range images (`overlapd simulate --scans range-images`)
            if !matches!(path.extension().and_then(|x| x.to_str()), Some("bin" | "npy")) {
                continue;
            }
            let Some(index) = path.file_stem().and_then(|s| s.to_str()).and_then(|s| s.parse::<usize>().ok()) else {
                continue;
            };
            let pose = *poses.get(index).ok_or_else(|| {
                Error::invalid(
                    path.display().to_string(),
                    format!("frame {index} has no pose (the poses file has {})", poses.len()),
                )
            })?;
            frames.push(Frame { index, path, pose, time: times.as_ref().and_then(|t| t.get(index).copied()) });
        }
        if frames.is_empty() {
            return Err(Error::invalid(velo.display().to_string(), "no NNNNNN.bin scans (or NNNNNN.npy range images)"));
        }
        frames.sort_by_key(|f| f.index);
        if let Some(w) = frames.windows(2).find(|w| w[0].index == w[1].index) {
            return Err(Error::invalid(
                velo.display().to_string(),
                format!(
                    "frame {} is there twice ({} and {}): one scan per frame",
                    w[0].index,
                    w[0].path.display(),
                    w[1].path.display()
                ),
            ));
        }
        Ok(Sequence { dir: dir.to_path_buf(), frames, num_poses: poses.len() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rigid_inverse_and_general_inverse_agree() {
        let c = 0.3f64.cos();
        let s = 0.3f64.sin();
        let p: Pose = [[c, -s, 0.0, 1.0], [s, c, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]];
        let a = inv_rigid(&p);
        let b = inv4(&p).unwrap();
        for i in 0..4 {
            for j in 0..4 {
                assert!((a[i][j] - b[i][j]).abs() < 1e-12);
            }
        }
        let id = mul(&p, &a);
        assert!((id[0][3]).abs() < 1e-12 && (id[1][1] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn bad_pose_lines_are_named() {
        let e = parse_poses("poses.txt", "1 0 0 0 0 1 0 0 0 0 1\n").unwrap_err().to_string();
        assert!(e.contains("poses.txt: line 1: 11 numbers"), "{e}");
    }
}
