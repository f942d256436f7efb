//! Procedural drives: cities (a street network with a random-walk drive per session, the
//! default) or the small town of the first tests (one block circled in three lanes), and a
//! spinning LiDAR ray-cast with the sensor profile's beams. Output is the KITTI odometry layout,
//! deterministic in the seed.

pub mod city;
pub mod drive;
pub mod lidar;
pub mod rng;
pub mod scene;
pub mod town;

pub use city::City;
pub use drive::{Drive, DrivePose};
pub use lidar::Lidar;
pub use scene::Scene;

use crate::error::{Error, Result};
use crate::eval::dataset::{inv4, mul, Pose, IDENTITY};
use crate::scan::decode::write_npy_f32;
use crate::scan::{decode_bin, project, DecodeLimits};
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

/// The largest `--lane-offset`: from a city's outer lane to the other direction's outer lane
/// (further, the sensor would stand among the parked cars or on the sidewalk).
pub const LANE_OFFSET_MAX: f64 = 2.0 * city::LANES[1];

/// Which world to simulate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum World {
    /// A city of at least 16 blocks; each session a random walk over its streets.
    City,
    /// The town: one block circled in three lanes (fixed revisits, for small tests).
    Town,
}

impl World {
    pub fn parse(s: &str) -> Result<World> {
        match s {
            "city" => Ok(World::City),
            "town" => Ok(World::Town),
            _ => Err(Error::invalid("--world", format!("expected city or town, got {s:?}"))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            World::City => "city",
            World::Town => "town",
        }
    }
}

/// What each frame is written as.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ScanOutput {
    /// `velodyne/NNNNNN.bin`: KITTI points (x, y, z, intensity as little-endian f32).
    Points,
    /// `velodyne/NNNNNN.npy`: the range image overlapd's readers make of that `.bin` (decoded
    /// the same way, then the sensor profile's projection at `max_range`, before the png8 round
    /// trip, which the readers apply), float32 H x W, -1 where no point falls: about a seventh
    /// of the bytes, for training, which needs nothing else of a scan. What needs the points
    /// (overlap ground truth, Scan Context, `train --lateral-shift`) refuses such frames by name.
    RangeImages { max_range: f32 },
}

impl ScanOutput {
    /// `--scans`: points, or range-images at `max_range` (the readers' default, 80 m, when not
    /// given); a `max_range` for points is refused, as points are written as cast.
    pub fn parse(s: &str, max_range: Option<f32>) -> Result<ScanOutput> {
        match (s, max_range) {
            ("points", None) => Ok(ScanOutput::Points),
            ("points", Some(_)) => {
                Err(Error::invalid("--max-range", "is for --scans range-images (points are written as cast)"))
            }
            ("range-images", m) => match m.unwrap_or(crate::scan::Preprocess::default().max_range) {
                m if m.is_finite() && m > 0.0 => Ok(ScanOutput::RangeImages { max_range: m }),
                m => Err(Error::invalid("--max-range", format!("must be a positive number of metres, got {m}"))),
            },
            _ => Err(Error::invalid("--scans", format!("expected points or range-images, got {s:?}"))),
        }
    }
}

/// What to simulate.
#[derive(Clone, Debug)]
pub struct SimConfig {
    pub world: World,
    pub seed: u64,
    /// 1 or 2 (or more): same town, own drive and parked cars.
    pub session: u64,
    pub frames: usize,
    /// Metres between frames.
    pub step: f64,
    pub lidar: Lidar,
    /// Write the poses (and calibration and times) only, no scans: plans a drive in milliseconds.
    pub poses_only: bool,
    /// Whose drive to take: this session's (`None`), or another session's route through the
    /// same streets, in this session's world (its parked and moving cars, its sensor noise).
    pub route_session: Option<u64>,
    /// Metres to the left of travel (negative: right) that every pose of the drive is moved,
    /// heading kept: the same drive in the next lane. 0: the drive as planned.
    pub lane_offset: f64,
    /// Points, or their range images.
    pub output: ScanOutput,
}

impl SimConfig {
    /// A session's own drive, as planned.
    pub fn new(world: World, seed: u64, session: u64, frames: usize, step: f64, lidar: Lidar) -> SimConfig {
        SimConfig {
            world,
            seed,
            session,
            frames,
            step,
            lidar,
            poses_only: false,
            route_session: None,
            lane_offset: 0.0,
            output: ScanOutput::Points,
        }
    }

    /// The drive's poses: the route's (this session's or `route_session`'s), moved by
    /// `lane_offset` to the left of each pose's heading.
    pub fn poses(&self, city: Option<&City>) -> Vec<DrivePose> {
        let session = self.route_session.unwrap_or(self.session);
        let planned = match city {
            Some(c) if session == c.session => c.route(self.frames, self.step),
            Some(_) => City::generate(self.seed, session).route(self.frames, self.step),
            None => Drive::plan(self.seed, session, self.frames, self.step).poses,
        };
        planned.into_iter().map(|p| beside(&p, self.lane_offset)).collect()
    }

    /// Whether this is a session's own drive as planned (the scans' noise is then keyed as it
    /// always was, so that such sequences stay what they were).
    fn as_planned(&self) -> bool {
        self.route_session.is_none_or(|s| s == self.session) && self.lane_offset == 0.0
    }
}

/// `p` moved `offset` metres to its left (negative: right), heading kept.
pub fn beside(p: &DrivePose, offset: f64) -> DrivePose {
    DrivePose { x: p.x - p.heading.sin() * offset, y: p.y + p.heading.cos() * offset, heading: p.heading }
}

/// The LiDAR's world pose for a drive pose.
pub fn lidar_pose(town: &Scene, p: &DrivePose, height: f64) -> Pose {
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
    let city = (cfg.world == World::City).then(|| City::generate(cfg.seed, cfg.session));
    let town = (cfg.world == World::Town).then(|| town::generate(cfg.seed, cfg.session));
    let scene = city.as_ref().map(|c| &c.scene).or(town.as_ref()).expect("one world");
    if !cfg.lane_offset.is_finite() || cfg.lane_offset.abs() > LANE_OFFSET_MAX {
        return Err(Error::invalid(
            "--lane-offset",
            format!("must be a distance of at most {LANE_OFFSET_MAX} m either way, got {}", cfg.lane_offset),
        ));
    }
    if cfg.route_session == Some(0) {
        return Err(Error::invalid("--route-session", "sessions are numbered from 1"));
    }
    let poses = cfg.poses(city.as_ref());
    // a drive other than the session's own has its own noise: another pass, not a copy
    let noise_key = |k: usize| match cfg.as_planned() {
        true => vec![4, cfg.session, k as u64],
        false => vec![4, cfg.session, k as u64, cfg.route_session.unwrap_or(cfg.session), cfg.lane_offset.to_bits()],
    };
    (0..if cfg.poses_only { 0 } else { cfg.frames }).into_par_iter().try_for_each(|k| -> Result<()> {
        let mut rng = rng::Rng::new(cfg.seed, &noise_key(k));
        let p = &poses[k];
        let moving = city.as_ref().map(|c| c.moving_objects(k as f64 * 0.1, [p.x, p.y])).unwrap_or_default();
        let pts = cfg.lidar.scan(scene, p, &moving, &mut rng);
        let mut bytes = Vec::with_capacity(pts.len() * 16);
        for v in pts.iter().flatten() {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        match cfg.output {
            ScanOutput::Points => {
                let path = velo.join(format!("{k:06}.bin"));
                std::fs::write(&path, bytes).map_err(|e| Error::io(&path, e))?;
            }
            ScanOutput::RangeImages { max_range } => {
                // through the reader's own decoding, so the image is the one the .bin would give
                let path = velo.join(format!("{k:06}.npy"));
                let cloud = decode_bin(&path.display().to_string(), &bytes, &DecodeLimits::default())?;
                let img = project(&cloud, &cfg.lidar.profile, max_range);
                write_npy_f32(&path, &[img.h, img.w], &img.data)?;
            }
        }
        progress();
        Ok(())
    })?;
    let tr = KITTI_TR;
    let tr_inv = inv4(&tr).expect("KITTI Tr is invertible");
    let mut pose_text = String::new();
    for p in &poses {
        let cam = mul(&mul(&tr, &lidar_pose(scene, p, cfg.lidar.height)), &tr_inv);
        pose_text.push_str(&pose_line(&cam));
        pose_text.push('\n');
    }
    let write = |name: &str, text: &str| -> Result<()> {
        let p = dir.join(name);
        let mut f = std::fs::File::create(&p).map_err(|e| Error::io(&p, e))?;
        f.write_all(text.as_bytes()).map_err(|e| Error::io(&p, e))
    };
    write("poses.txt", &pose_text)?;
    let p_line = "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00";
    let calib = format!("P0: {p_line}\nP1: {p_line}\nP2: {p_line}\nP3: {p_line}\nTr: {}\n", pose_line(&tr));
    write("calib.txt", &calib)?;
    let times: String = (0..cfg.frames).map(|k| format!("{:.6e}\n", k as f64 * 0.1)).collect();
    write("times.txt", &times)?;
    let meta = serde_json::json!({
        "generator": "overlapd simulate",
        "world": cfg.world.name(),
        "seed": cfg.seed,
        "session": cfg.session,
        "frames": cfg.frames,
        "step_m": cfg.step,
        "sensor": cfg.lidar.profile,
        "azimuth_steps": cfg.lidar.azimuth_steps,
        "route_session": cfg.route_session.unwrap_or(cfg.session),
        "lane_offset_m": cfg.lane_offset,
        "scans": match cfg.output {
            ScanOutput::Points => serde_json::json!("points (velodyne/NNNNNN.bin)"),
            ScanOutput::RangeImages { max_range } => serde_json::json!({
                "range_images": "velodyne/NNNNNN.npy, float32 H x W, before png8, -1 where empty",
                "max_range_m": max_range,
            }),
        },
        "poses": "KITTI camera poses; LiDAR poses are inv(Tr) * P_k * Tr in the world frame (shared by the sessions of a seed)",
    });
    write("simulation.json", &serde_json::to_string_pretty(&meta).unwrap())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scan::SensorProfile;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn beside_moves_a_pose_to_its_left_and_keeps_its_heading() {
        let east = DrivePose { x: 10.0, y: 5.0, heading: 0.0 };
        let p = beside(&east, 3.5);
        assert!((p.x - 10.0).abs() < 1e-12 && (p.y - 8.5).abs() < 1e-12 && p.heading == 0.0, "{p:?}");
        let north = DrivePose { x: 10.0, y: 5.0, heading: FRAC_PI_2 };
        let p = beside(&north, -2.0);
        assert!((p.x - 12.0).abs() < 1e-12 && (p.y - 5.0).abs() < 1e-12, "right of north is east: {p:?}");
        assert_eq!(beside(&north, 0.0), north);
    }

    #[test]
    fn range_images_are_the_images_of_the_points() {
        use crate::eval::dataset::{PoseFrame, Sequence};
        use crate::scan::{decode_file, Decoded, Preprocess};
        let dir = tempfile::tempdir().unwrap();
        let (pts, imgs) = (dir.path().join("points"), dir.path().join("images"));
        let cfg = SimConfig::new(World::City, 7, 1, 3, 2.0, Lidar::new(SensorProfile::haomo32()));
        write_sequence(&pts, &cfg, &|| ()).unwrap();
        let images = SimConfig { output: ScanOutput::RangeImages { max_range: 50.0 }, ..cfg };
        write_sequence(&imgs, &images, &|| ()).unwrap();
        let (a, b) = (
            Sequence::open(&pts, PoseFrame::FirstFrame, None).unwrap(),
            Sequence::open(&imgs, PoseFrame::FirstFrame, None).unwrap(),
        );
        assert_eq!(a.frames.len(), 3);
        assert_eq!(b.frames.len(), 3);
        let pre = Preprocess { sensor: SensorProfile::haomo32(), max_range: 50.0, png8: true };
        for (fa, fb) in a.frames.iter().zip(&b.frames) {
            assert_eq!((fa.index, fa.pose), (fb.index, fb.pose));
            assert_eq!(fb.path.extension().unwrap(), "npy");
            let Decoded::Cloud(cloud) = decode_file(&fa.path, &DecodeLimits::default()).unwrap() else {
                panic!("a .bin is a cloud")
            };
            let Decoded::Image(img) = decode_file(&fb.path, &DecodeLimits::default()).unwrap() else {
                panic!("a .npy is an image")
            };
            // before png8 exactly the projection, and the reader's network input the same
            let want = project(&cloud, &SensorProfile::haomo32(), 50.0);
            assert_eq!((img.h, img.w), (want.h, want.w));
            assert!(img.data.iter().zip(&want.data).all(|(x, y)| x.to_bits() == y.to_bits()));
            assert!(img.data.iter().any(|&v| v > 0.0) && img.data.contains(&-1.0));
            assert_eq!(
                pre.image_from_file(&fa.path, &DecodeLimits::default()).unwrap().data,
                pre.image_from_file(&fb.path, &DecodeLimits::default()).unwrap().data
            );
        }
        let meta = std::fs::read_to_string(imgs.join("simulation.json")).unwrap();
        assert!(meta.contains("range_images") && meta.contains("\"max_range_m\": 50.0"), "{meta}");
        // one scan per frame: a .bin beside a .npy of the same frame is refused by name
        std::fs::copy(a.frames[0].path.clone(), imgs.join("velodyne/000000.bin")).unwrap();
        let e = Sequence::open(&imgs, PoseFrame::FirstFrame, None).unwrap_err().to_string();
        assert!(e.contains("frame 0 is there twice") && e.contains("000000.npy"), "{e}");
        assert!(ScanOutput::parse("range-images", Some(0.0)).unwrap_err().to_string().contains("--max-range"));
        assert!(ScanOutput::parse("voxels", None).unwrap_err().to_string().contains("voxels"));
        assert!(ScanOutput::parse("points", Some(50.0)).unwrap_err().to_string().contains("--scans range-images"));
        assert_eq!(ScanOutput::parse("range-images", None).unwrap(), ScanOutput::RangeImages { max_range: 80.0 });
    }

    #[test]
    fn another_sessions_route_is_that_sessions_drive() {
        let lidar = Lidar::new(SensorProfile::haomo32());
        let own = SimConfig::new(World::City, 5, 2, 40, 2.0, lidar.clone());
        let city = City::generate(5, 3);
        let borrowed = SimConfig {
            route_session: Some(2),
            lane_offset: 3.0,
            ..SimConfig::new(World::City, 5, 3, 40, 2.0, lidar.clone())
        };
        let (a, b) = (own.poses(Some(&City::generate(5, 2))), borrowed.poses(Some(&city)));
        assert_eq!(b, a.iter().map(|p| beside(p, 3.0)).collect::<Vec<_>>());
        assert_ne!(
            SimConfig::new(World::City, 5, 3, 40, 2.0, lidar.clone()).poses(Some(&city)),
            a,
            "session 3 drives elsewhere"
        );
        // the town's laps too
        let town = SimConfig { route_session: Some(1), ..SimConfig::new(World::Town, 5, 2, 40, 2.0, lidar) };
        assert_eq!(town.poses(None), Drive::plan(5, 1, 40, 2.0).poses);
        assert!(!town.as_planned() && own.as_planned());
    }
}
