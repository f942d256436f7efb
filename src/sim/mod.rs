//! Procedural drives for tests and demos: a town, a drive through it that revisits places (same
//! direction, a lane over, reverse), and a spinning LiDAR ray-cast with the sensor profile's beams.
//! Output is the KITTI odometry layout, deterministic in the seed.

pub mod drive;
pub mod lidar;
pub mod rng;
pub mod town;

pub use drive::{Drive, DrivePose};
pub use lidar::Lidar;
pub use town::Town;

use crate::error::{Error, Result};
use crate::eval::dataset::{inv4, mul, Pose, IDENTITY};
use rayon::prelude::*;
use std::io::Write;
use std::path::Path;

/// KITTI sequence 00's velodyne-to-camera calibration, so simulated sequences read like real ones.
pub const KITTI_TR: Pose = [
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0],
];

/// What to simulate.
#[derive(Clone, Debug)]
pub struct SimConfig {
    pub seed: u64,
    /// 1 or 2 (or more): same town, own drive and parked cars.
    pub session: u64,
    pub frames: usize,
    /// Metres between frames.
    pub step: f64,
    pub lidar: Lidar,
}

/// The LiDAR's world pose for a drive pose.
pub fn lidar_pose(town: &Town, p: &DrivePose, height: f64) -> Pose {
    let (c, s) = (p.heading.cos(), p.heading.sin());
    let mut t = IDENTITY;
    t[0] = [c, -s, 0.0, p.x];
    t[1] = [s, c, 0.0, p.y];
    t[2] = [0.0, 0.0, 1.0, town.ground_z(p.x, p.y) + height];
    t
}

fn pose_line(p: &Pose) -> String {
    let v: Vec<String> =
        (0..3).flat_map(|r| (0..4).map(move |c| (r, c))).map(|(r, c)| format!("{:.12e}", p[r][c])).collect();
    v.join(" ")
}

/// Writes a simulated sequence in the KITTI layout under `dir`; `progress` is called per frame.
pub fn write_sequence(dir: &Path, cfg: &SimConfig, progress: &(dyn Fn() + Sync)) -> Result<()> {
    if cfg.frames == 0 {
        return Err(Error::invalid("--frames", "must be at least 1"));
    }
    if !(cfg.step > 0.0 && cfg.step.is_finite()) {
        return Err(Error::invalid("--step", format!("must be a positive distance, got {}", cfg.step)));
    }
    if cfg.lidar.azimuth_steps < 1800 {
        return Err(Error::invalid(
            "--azimuth-steps",
            format!("must be at least 1800, got {}", cfg.lidar.azimuth_steps),
        ));
    }
    let velo = dir.join("velodyne");
    std::fs::create_dir_all(&velo).map_err(|e| Error::io(&velo, e))?;
    let town = Town::generate(cfg.seed, cfg.session);
    let drive = Drive::plan(cfg.seed, cfg.session, cfg.frames, cfg.step);
    (0..cfg.frames).into_par_iter().try_for_each(|k| -> Result<()> {
        let mut rng = rng::Rng::new(cfg.seed, &[4, cfg.session, k as u64]);
        let pts = cfg.lidar.scan(&town, &drive.poses[k], &mut rng);
        let bytes: Vec<u8> = pts.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
        let path = velo.join(format!("{k:06}.bin"));
        std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))?;
        progress();
        Ok(())
    })?;
    let tr = KITTI_TR;
    let tr_inv = inv4(&tr).expect("KITTI Tr is invertible");
    let mut poses = String::new();
    for p in &drive.poses {
        let cam = mul(&mul(&tr, &lidar_pose(&town, p, cfg.lidar.height)), &tr_inv);
        poses.push_str(&pose_line(&cam));
        poses.push('\n');
    }
    let write = |name: &str, text: &str| -> Result<()> {
        let p = dir.join(name);
        let mut f = std::fs::File::create(&p).map_err(|e| Error::io(&p, e))?;
        f.write_all(text.as_bytes()).map_err(|e| Error::io(&p, e))
    };
    write("poses.txt", &poses)?;
    let p_line = "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00";
    let calib = format!("P0: {p_line}\nP1: {p_line}\nP2: {p_line}\nP3: {p_line}\nTr: {}\n", pose_line(&tr));
    write("calib.txt", &calib)?;
    let times: String = (0..cfg.frames).map(|k| format!("{:.6e}\n", k as f64 * 0.1)).collect();
    write("times.txt", &times)?;
    let meta = serde_json::json!({
        "generator": "overlapd simulate",
        "seed": cfg.seed,
        "session": cfg.session,
        "frames": cfg.frames,
        "step_m": cfg.step,
        "sensor": cfg.lidar.profile,
        "azimuth_steps": cfg.lidar.azimuth_steps,
        "poses": "KITTI camera poses; LiDAR poses are inv(Tr) * P_k * Tr in the town frame (shared by sessions)",
    });
    write("simulation.json", &serde_json::to_string_pretty(&meta).unwrap())?;
    Ok(())
}
