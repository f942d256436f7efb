//! `overlapd ingest` and `overlapd localize`: gRPC clients of a running `overlapd serve`.

use anyhow::Context;
use overlapd::api::pb;
use overlapd::eval::dataset::{PoseFrame, Sequence};
use overlapd::scan::{decode_file, DecodeLimits, Decoded};
use std::path::PathBuf;
use tonic::codec::CompressionEncoding;
use tonic::transport::Channel;

#[derive(clap::Args, Debug)]
pub struct IngestArgs {
    /// The server's gRPC address, e.g. http://127.0.0.1:50051.
    #[arg(long, env = "OVERLAPD_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// Map to add to; created with the server's fingerprint when it does not exist.
    #[arg(long)]
    pub map: String,
    /// Session (a drive) [default: the directory's name].
    #[arg(long)]
    pub session: Option<String>,
    /// Vehicle id.
    #[arg(long, default_value = "")]
    pub vehicle: String,
    /// LiDAR poses in the map frame (12 numbers per line, KITTI's layout, one per scan) instead
    /// of poses.txt and calib.txt.
    #[arg(long)]
    pub lidar_poses: Option<PathBuf>,
    /// The drive's frame in the map frame: 16 comma-separated numbers (a rigid 4x4, row-major)
    /// applied to every pose, for a drive whose poses are in its own frame.
    #[arg(long, value_name = "T")]
    pub drive_to_map: Option<String>,
    /// Store poses relative to the drive's first frame (the reference's convention; only for a
    /// map of one drive: every drive would start at the origin).
    #[arg(long, conflicts_with_all = ["drive_to_map"])]
    pub first_frame: bool,
    #[command(flatten)]
    pub compress: Compress,
    /// A sequence in the KITTI odometry layout (velodyne/, poses.txt, calib.txt, times.txt).
    pub seq_dir: PathBuf,
}

/// How scans travel to the server.
#[derive(clap::Args, Debug, Clone, Copy)]
pub struct Compress {
    /// Compress each scan message: gzip sends a KITTI scan in about three quarters of its bytes
    /// (a simulated one in 0.92) for about 0.1 CPU-seconds per scan, so it pays only on a slow
    /// link; on a LAN or loopback it is what limits the upload rate.
    #[arg(long = "compress", value_enum, default_value_t = Compression::None)]
    pub how: Compression,
}

#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    Gzip,
}

impl Compress {
    fn places(self, ch: Channel) -> pb::places_client::PlacesClient<Channel> {
        let c = pb::places_client::PlacesClient::new(ch).max_encoding_message_size(64 << 20);
        match self.how {
            Compression::None => c,
            Compression::Gzip => c.send_compressed(CompressionEncoding::Gzip),
        }
    }
}

/// The rigid transform `--drive-to-map` gives.
fn drive_to_map(text: &str) -> anyhow::Result<[[f64; 4]; 4]> {
    let v: Vec<f64> = text
        .split(|c: char| c == ',' || c.is_whitespace())
        .filter(|t| !t.is_empty())
        .map(|t| t.parse::<f64>().with_context(|| format!("--drive-to-map: {t:?} is not a number")))
        .collect::<anyhow::Result<_>>()?;
    let p = overlapd::engine::validate_pose("--drive-to-map", &v)?;
    Ok(std::array::from_fn(|i| std::array::from_fn(|j| p[i * 4 + j])))
}

fn mul4(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..4).map(|k| a[i][k] * b[k][j]).sum()))
}

#[derive(clap::Args, Debug)]
pub struct LocalizeArgs {
    #[arg(long, env = "OVERLAPD_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    #[arg(long)]
    pub map: String,
    /// Candidates to return (1..=1000).
    #[arg(long, default_value_t = 10)]
    pub k: u32,
    /// One JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Estimate and verify the scan's 6-DoF pose against the best candidates' stored geometry.
    #[arg(long)]
    pub pose: bool,
    #[command(flatten)]
    pub compress: Compress,
    /// The scan: KITTI .bin or .pcd.
    pub scan: PathBuf,
}

/// `overlapd closures`: verified loop closures of a map, for a pose-graph optimizer.
#[derive(clap::Args, Debug)]
pub struct ClosuresArgs {
    /// The server's gRPC address.
    #[arg(long, env = "OVERLAPD_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    #[arg(long)]
    pub map: String,
    /// Descriptor neighbours of each place that are registered.
    #[arg(long, default_value_t = 3)]
    pub k: u32,
    /// Within one session, places at most this many sequence numbers apart are not a loop.
    #[arg(long, default_value_t = 50)]
    pub min_gap: u64,
    /// Only neighbours within this descriptor (L2) distance are registered.
    #[arg(long, default_value_t = 1.0)]
    pub max_distance: f32,
    /// List a verified registration when at least this many neighbouring closures between the
    /// same two drives (both ends within 10 sequence numbers) agree with it; 0 lists them all.
    #[arg(long, default_value_t = 1)]
    pub min_support: u32,
    /// Only places whose stored positions (map frame, horizontal) are within this many metres of
    /// each other are registered, as a localize prior bounds its candidates (default: any
    /// distance, for drives whose frames are not tied to one another).
    #[arg(long, value_name = "METRES")]
    pub radius_m: Option<f64>,
    /// Only closures whose later place has a larger id than this: the places stored after it.
    /// Every answer's `last_place` is the `--after` of the next, so that a fleet asks only for
    /// what its newest drives add.
    #[arg(long, value_name = "PLACE_ID")]
    pub after: Option<u64>,
    /// List a closure within one drive only when it agrees with the drive's own stored motion
    /// within 1 m plus this fraction of the path driven between its two places (inf: do not
    /// check).
    #[arg(long, default_value_t = 0.05)]
    pub max_drift: f64,
    /// Print g2o EDGE_SE3:QUAT lines (vertex ids are place ids) instead of JSON.
    #[arg(long)]
    pub g2o: bool,
}

async fn connect(server: &str) -> anyhow::Result<Channel> {
    let url = if server.contains("://") { server.to_string() } else { format!("http://{server}") };
    tonic::transport::Endpoint::from_shared(url.clone())
        .with_context(|| format!("bad server address {server}"))?
        .connect()
        .await
        .with_context(|| format!("connecting to {url}"))
}

fn rt() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

fn status(e: tonic::Status) -> anyhow::Error {
    // an HTTP/1 server (the REST port) answers a gRPC call with a protocol error
    let text = format!("{e:?}");
    let transport = matches!(e.code(), tonic::Code::Unknown | tonic::Code::Internal | tonic::Code::Unavailable);
    let not_grpc = [
        "h2 protocol error",
        "frame with invalid size",
        "HTTP/1",
        "invalid compression flag",
        "while receiving response with status",
    ];
    if transport && not_grpc.iter().any(|p| text.contains(p)) {
        return anyhow::anyhow!(
            "{:?}: {} (is --server the gRPC port? overlapd serve listens for gRPC on 50051 and REST on 8080 by default)",
            e.code(),
            e.message()
        );
    }
    anyhow::anyhow!("{:?}: {}", e.code(), e.message())
}

pub fn ingest(a: IngestArgs) -> anyhow::Result<()> {
    // poses go into the map in one frame for every drive: the poses file's (or --lidar-poses),
    // moved by --drive-to-map; --first-frame keeps the reference's per-drive origin
    let frame = if a.first_frame { PoseFrame::FirstFrame } else { PoseFrame::Absolute };
    let mut seq = Sequence::open(&a.seq_dir, frame, a.lidar_poses.as_deref())?;
    let moved = a.drive_to_map.as_deref().map(drive_to_map).transpose()?;
    if let Some(t) = &moved {
        for f in &mut seq.frames {
            f.pose = mul4(t, &f.pose);
        }
    }
    let frame_note = match (a.first_frame, &a.lidar_poses, moved.is_some()) {
        (true, _, _) => "LiDAR poses relative to the drive's first frame".to_string(),
        (false, Some(p), m) => {
            format!(
                "LiDAR poses from {} in the map frame{}",
                p.display(),
                if m { ", moved by --drive-to-map" } else { "" }
            )
        }
        (false, None, m) => format!(
            "LiDAR poses (poses.txt through calib Tr) in the poses file's frame{}",
            if m { ", moved by --drive-to-map into the map frame" } else { ", taken as the map frame" }
        ),
    };
    let session = a.session.clone().unwrap_or_else(|| {
        std::fs::canonicalize(&a.seq_dir)
            .ok()
            .and_then(|p| p.file_name().map(|s| s.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "session".into())
    });
    rt()?.block_on(async move {
        let ch = connect(&a.server).await?;
        let mut maps = pb::maps_client::MapsClient::new(ch.clone());
        match maps.get_map(pb::GetMapRequest { name: a.map.clone() }).await {
            Ok(_) => {}
            Err(s) if s.code() == tonic::Code::NotFound => {
                let m = maps
                    .create_map(pb::CreateMapRequest { name: a.map.clone(), ..Default::default() })
                    .await
                    .map_err(status)?
                    .into_inner();
                tracing::info!(map = %m.name, fingerprint = %m.fingerprint_id, "created map");
            }
            Err(s) => return Err(status(s)),
        }
        let mut places = a.compress.places(ch);
        let pb_bar = super::common::progress(seq.frames.len() as u64, "ingest");
        let (tx, rx) = tokio::sync::mpsc::channel::<pb::ScanUpload>(8);
        let frames = seq.frames.clone();
        let (map, vehicle, bar) = (a.map.clone(), a.vehicle.clone(), pb_bar.clone());
        let reader = tokio::spawn(async move {
            for f in frames {
                let bytes = tokio::fs::read(&f.path).await.with_context(|| format!("reading {}", f.path.display()))?;
                let pose: Vec<f64> = f.pose.iter().flatten().copied().collect();
                let msg = pb::ScanUpload {
                    map: map.clone(),
                    meta: Some(pb::PlaceMeta {
                        session: session.clone(),
                        vehicle: vehicle.clone(),
                        sequence: f.index as u64,
                        timestamp_ms: f.time.map_or(0, |t| (t * 1000.0).round() as i64),
                        pose,
                    }),
                    scan: bytes,
                };
                if tx.send(msg).await.is_err() {
                    break;
                }
                bar.inc(1);
            }
            anyhow::Ok(())
        });
        let reply = places.upload_scans(tokio_stream::wrappers::ReceiverStream::new(rx)).await;
        reader.await??;
        pb_bar.finish_and_clear();
        let r = reply.map_err(status)?.into_inner();
        println!("stored {} places, skipped {} already stored; poses: {frame_note}", r.place_ids.len(), r.skipped);
        Ok(())
    })
}

/// The scan as KITTI .bin bytes (PCD is converted on the client).
fn scan_bytes(path: &PathBuf) -> anyhow::Result<Vec<u8>> {
    if path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("bin")) {
        return std::fs::read(path).with_context(|| format!("reading {}", path.display()));
    }
    match decode_file(path, &DecodeLimits::default())? {
        Decoded::Cloud(c) => Ok(c
            .xyz
            .iter()
            .enumerate()
            .flat_map(|(i, p)| [p[0], p[1], p[2], c.intensity.get(i).copied().unwrap_or(0.0)])
            .flat_map(|v| v.to_le_bytes())
            .collect()),
        Decoded::Image(_) => {
            anyhow::bail!("{}: localize needs a point cloud (.bin or .pcd), not a range image", path.display())
        }
    }
}

pub fn localize(a: LocalizeArgs) -> anyhow::Result<()> {
    let bytes = scan_bytes(&a.scan)?;
    rt()?.block_on(async move {
        let ch = connect(&a.server).await?;
        let mut places = a.compress.places(ch);
        let r = places
            .localize(pb::LocalizeRequest { map: a.map.clone(), query: Some(pb::localize_request::Query::Scan(bytes)), k: Some(a.k), estimate_pose: a.pose, ..Default::default() })
            .await
            .map_err(status)?
            .into_inner();
        if a.json {
            let c: Vec<serde_json::Value> = r
                .candidates
                .iter()
                .map(|c| {
                    let m = c.meta.clone().unwrap_or_default();
                    let mut j = serde_json::json!({"place_id": c.place_id, "distance": c.distance, "session": m.session, "vehicle": m.vehicle, "sequence": m.sequence, "timestamp": m.timestamp_ms, "pose": m.pose});
                    if let Some(p) = &c.pose {
                        j["verified"] = p.verified.into();
                        j["reason"] = if p.reason.is_empty() { serde_json::Value::Null } else { p.reason.clone().into() };
                        j["registration"] = if p.registered {
                            serde_json::json!({"estimated_pose": p.pose, "relative_pose": p.relative_pose, "fitness": p.fitness, "rmse": p.rmse, "converged": p.converged, "iterations": p.iterations, "inliers": p.inliers, "yaw_guess_deg": p.yaw_guess_deg, "guess_offset_m": p.guess_offset_m, "constraint": p.constraint, "information": p.information})
                        } else {
                            serde_json::Value::Null
                        };
                    }
                    j
                })
                .collect();
            let mut out = serde_json::json!({ "candidates": c });
            if a.pose {
                out["estimate"] = match &r.estimate {
                    Some(e) => serde_json::json!({"place_id": e.place_id, "pose": e.pose, "fitness": e.fitness, "verified": e.verified}),
                    None => serde_json::Value::Null,
                };
            }
            println!("{out}");
        } else if a.pose {
            match &r.estimate {
                Some(e) => {
                    let p = &e.pose;
                    let yaw = p[4].atan2(p[0]).to_degrees();
                    println!(
                        "estimate: place {} {}: x {:.3} y {:.3} z {:.3} yaw {:.2} deg, fitness {:.3}",
                        e.place_id,
                        if e.verified { "verified" } else { "NOT verified" },
                        p[3], p[7], p[11], yaw, e.fitness
                    );
                }
                None => println!("estimate: none (no candidate could be registered)"),
            }
            println!("{:>4} {:>10} {:>12} {:<16} {:>10} {:>9} {:>8} {:>9}  reason", "rank", "place", "L2 distance", "session", "sequence", "verified", "fitness", "rmse (m)");
            for (i, c) in r.candidates.iter().enumerate() {
                let m = c.meta.clone().unwrap_or_default();
                let p = c.pose.clone().unwrap_or_default();
                let (fit, rmse) = if p.registered { (format!("{:.3}", p.fitness), format!("{:.3}", p.rmse)) } else { ("-".into(), "-".into()) };
                println!("{:>4} {:>10} {:>12.6} {:<16} {:>10} {:>9} {:>8} {:>9}  {}", i + 1, c.place_id, c.distance, m.session, m.sequence, if p.verified { "yes" } else { "no" }, fit, rmse, p.reason);
            }
        } else {
            println!("{:>4} {:>10} {:>12} {:<16} {:<10} {:>10} {:>10} {:>10}", "rank", "place", "L2 distance", "session", "vehicle", "sequence", "x", "y");
            for (i, c) in r.candidates.iter().enumerate() {
                let m = c.meta.clone().unwrap_or_default();
                let (x, y) = (m.pose.get(3).copied().unwrap_or(0.0), m.pose.get(7).copied().unwrap_or(0.0));
                println!("{:>4} {:>10} {:>12.6} {:<16} {:<10} {:>10} {:>10.2} {:>10.2}", i + 1, c.place_id, c.distance, m.session, m.vehicle, m.sequence, x, y);
            }
        }
        Ok(())
    })
}

pub fn closures(a: ClosuresArgs) -> anyhow::Result<()> {
    rt()?.block_on(async move {
        let ch = connect(&a.server).await?;
        // a fleet map's closures take about 800 bytes each (78 MB for 78 400 places)
        let mut places = pb::places_client::PlacesClient::new(ch).max_decoding_message_size(1 << 30);
        let r = places
            .closures(pb::ClosuresRequest {
                map: a.map.clone(),
                k: Some(a.k),
                min_gap: Some(a.min_gap),
                max_distance: Some(a.max_distance),
                min_support: Some(a.min_support),
                radius_m: a.radius_m,
                after: a.after,
                max_drift: Some(a.max_drift),
            })
            .await
            .map_err(status)?
            .into_inner();
        let among = match a.after {
            Some(after) => format!("the {} of {} places after place {after}", r.searched, r.places),
            None => format!("{} places", r.places),
        };
        eprintln!(
            "{} verified closures among {among} ({} neighbour pairs registered, {} without geometry, {} verified but without support, {} within one drive but off its own motion); the map's last place is {} (--after {} lists what later drives add)",
            r.closures.len(),
            r.registered,
            r.without_geometry,
            r.unsupported,
            r.inconsistent,
            r.last_place,
            r.last_place
        );
        if a.g2o {
            print!("{}", r.g2o);
        } else {
            let c: Vec<serde_json::Value> = r
                .closures
                .iter()
                .map(|c| serde_json::json!({"from": c.from_place, "to": c.to_place, "relative_pose": c.relative_pose, "information": c.information, "fitness": c.fitness, "rmse": c.rmse, "distance": c.distance, "support": c.support}))
                .collect();
            println!("{}", serde_json::json!({"closures": c, "places": r.places, "searched": r.searched, "last_place": r.last_place, "registered": r.registered, "without_geometry": r.without_geometry, "unsupported": r.unsupported, "inconsistent": r.inconsistent}));
        }
        Ok(())
    })
}
