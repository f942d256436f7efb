//! `overlapd simulate`: a procedural drive through a city (or the small town) in the KITTI layout
//! (scans as points, or as their range images).

use overlapd::scan::SensorProfile;
use overlapd::sim::{write_sequence, Lidar, ScanOutput, SimConfig, World};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Output directory (velodyne/, poses.txt, calib.txt, times.txt).
    #[arg(long)]
    pub out: PathBuf,
    /// World seed: the same seed gives the same city (or town), and with the same session the
    /// same drive and scans.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// city: at least 16 blocks over at least 500 x 500 m, each session a random walk over its
    /// streets; town: one block circled in three lanes (the small world of the first tests).
    #[arg(long, default_value = "city", value_parser = ["city", "town"])]
    pub world: String,
    #[arg(long, default_value_t = 1000)]
    pub frames: usize,
    /// Sensor profile: kitti64, haomo32, or a TOML file.
    #[arg(long, default_value = "kitti64")]
    pub sensor: String,
    /// Session: another drive and other parked and moving cars in the same world.
    #[arg(long, default_value_t = 1)]
    pub session: u64,
    /// Metres between frames.
    #[arg(long, default_value_t = 1.0)]
    pub step: f64,
    /// Azimuth steps per revolution (at least 1800).
    #[arg(long, default_value_t = 1800)]
    pub azimuth_steps: usize,
    /// Write poses.txt, calib.txt and times.txt only (no scans): to look at a route quickly.
    #[arg(long)]
    pub poses_only: bool,
    /// Drive another session's route (through the same streets) in this session's world: its
    /// parked and moving cars and its own sensor noise. Default: this session's own route.
    #[arg(long, value_name = "SESSION")]
    pub route_session: Option<u64>,
    /// Move every pose of the drive this many metres to the left of its heading (negative:
    /// right), at most 10.4 either way: the same drive in the next lane (3.4-3.6 m is one lane
    /// over, or the other direction's near lane). Frames stay `--step` apart on straights;
    /// on curves the offset path is longer or shorter by the offset times the turn.
    #[arg(long, default_value_t = 0.0, value_name = "METRES")]
    pub lane_offset: f64,
    /// points: KITTI `velodyne/NNNNNN.bin`; range-images: `velodyne/NNNNNN.npy`, each the range
    /// image overlapd's readers make of that `.bin` (before png8), about a seventh of the bytes:
    /// enough to train and to describe; overlap ground truth, Scan Context and
    /// `train --lateral-shift` need the points.
    #[arg(long, default_value = "points", value_parser = ["points", "range-images"])]
    pub scans: String,
    /// With `--scans range-images`: points at or beyond this range (metres) are left out of the
    /// images, as the readers' `--max-range` does [default: 80].
    #[arg(long, value_name = "METRES")]
    pub max_range: Option<f32>,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    super::common::init_threads(a.threads);
    let mut lidar = Lidar::new(SensorProfile::parse(&a.sensor)?);
    lidar.azimuth_steps = a.azimuth_steps;
    let cfg = SimConfig {
        world: World::parse(&a.world)?,
        seed: a.seed,
        session: a.session,
        frames: a.frames,
        step: a.step,
        lidar,
        poses_only: a.poses_only,
        route_session: a.route_session,
        lane_offset: a.lane_offset,
        output: ScanOutput::parse(&a.scans, a.max_range)?,
    };
    let pb = super::common::progress(a.frames as u64, "simulate");
    let t = Instant::now();
    write_sequence(&a.out, &cfg, &|| pb.inc(1))?;
    pb.finish_and_clear();
    let s = t.elapsed().as_secs_f64();
    tracing::info!(frames = a.frames, seconds = format!("{s:.1}"), fps = format!("{:.1}", a.frames as f64 / s), out = %a.out.display(), "simulated");
    Ok(())
}
