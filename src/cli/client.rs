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
    /// A sequence in the KITTI odometry layout (velodyne/, poses.txt, calib.txt, times.txt).
    pub seq_dir: PathBuf,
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
    /// The scan: KITTI .bin or .pcd.
    pub scan: PathBuf,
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
    anyhow::anyhow!("{:?}: {}", e.code(), e.message())
}

pub fn ingest(a: IngestArgs) -> anyhow::Result<()> {
    let seq = Sequence::open(&a.seq_dir, PoseFrame::FirstFrame, None)?;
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
                    .create_map(pb::CreateMapRequest { name: a.map.clone(), fingerprint: String::new() })
                    .await
                    .map_err(status)?
                    .into_inner();
                tracing::info!(map = %m.name, fingerprint = %m.fingerprint_id, "created map");
            }
            Err(s) => return Err(status(s)),
        }
        let mut places = pb::places_client::PlacesClient::new(ch)
            .send_compressed(CompressionEncoding::Gzip)
            .max_encoding_message_size(64 << 20);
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
        println!("stored {} places, skipped {} already stored", r.place_ids.len(), r.skipped);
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
        let mut places = pb::places_client::PlacesClient::new(ch).send_compressed(CompressionEncoding::Gzip).max_encoding_message_size(64 << 20);
        let r = places
            .localize(pb::LocalizeRequest { map: a.map.clone(), query: Some(pb::localize_request::Query::Scan(bytes)), k: Some(a.k), ..Default::default() })
            .await
            .map_err(status)?
            .into_inner();
        if a.json {
            let c: Vec<serde_json::Value> = r
                .candidates
                .iter()
                .map(|c| {
                    let m = c.meta.clone().unwrap_or_default();
                    serde_json::json!({"place_id": c.place_id, "distance": c.distance, "session": m.session, "vehicle": m.vehicle, "sequence": m.sequence, "timestamp": m.timestamp_ms, "pose": m.pose})
                })
                .collect();
            println!("{}", serde_json::json!({ "candidates": c }));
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
