//! The map service over gRPC, end to end against the real `overlapd serve` binary on loopback:
//! ingest rate of descriptors and of scans, localize latency at N places (default 100 000, or
//! `OVERLAPD_BENCH_PLACES`), and how long a restart takes to reopen the store and rebuild the index.
//!
//! `cargo bench --bench service` prints one JSON object.

use overlapd::api::pb;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Instant;

struct Server {
    child: Child,
    grpc: String,
    started_s: f64,
}

fn start(data: &Path, extra: &[&str]) -> Server {
    let t = Instant::now();
    let mut child = Command::new(env!("CARGO_BIN_EXE_overlapd"))
        .args(["serve", "--grpc-listen", "127.0.0.1:0", "--http-listen", "127.0.0.1:0", "--data-dir"])
        .arg(data)
        .args(extra)
        .env("OVERLAPD_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut err = BufReader::new(child.stderr.take().unwrap());
    let mut line = String::new();
    let grpc = loop {
        line.clear();
        assert!(err.read_line(&mut line).unwrap() > 0, "server exited before listening");
        if let Some(rest) = line.strip_prefix("overlapd listening grpc=") {
            break rest.split_whitespace().next().unwrap().to_string();
        }
    };
    let started_s = t.elapsed().as_secs_f64();
    std::thread::spawn(move || std::io::copy(&mut err, &mut std::io::sink()));
    Server { child, grpc: format!("http://{grpc}"), started_s }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = Command::new("kill").arg("-TERM").arg(self.child.id().to_string()).status();
        let _ = self.child.wait();
    }
}

fn unit(i: u64) -> Vec<f32> {
    let mut z = i.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xDEAD_BEEF;
    let v: Vec<f32> = (0..256)
        .map(|_| {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((x ^ (x >> 31)) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.into_iter().map(|x| x / n).collect()
}

fn pose() -> Vec<f64> {
    (0..16).map(|i| if i % 5 == 0 { 1.0 } else { 0.0 }).collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let places: u64 = std::env::var("OVERLAPD_BENCH_PLACES").ok().and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let mut out = serde_json::json!({"places": places});

    // descriptors: batches of 1000 over AddDescriptors
    let s = start(&data, &[]);
    let (desc_per_s, latencies) = rt.block_on(async {
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc.clone()).await.unwrap();
        maps.create_map(pb::CreateMapRequest { name: "bench".into(), fingerprint: "bench".into() }).await.unwrap();
        let mut c =
            pb::places_client::PlacesClient::connect(s.grpc.clone()).await.unwrap().max_encoding_message_size(64 << 20);
        let t = Instant::now();
        for start in (0..places).step_by(1000) {
            let entries = (start..(start + 1000).min(places))
                .map(|i| pb::DescriptorEntry {
                    meta: Some(pb::PlaceMeta { session: "s".into(), sequence: i, pose: pose(), ..Default::default() }),
                    descriptor: unit(i),
                })
                .collect();
            c.add_descriptors(pb::AddDescriptorsRequest { map: "bench".into(), fingerprint: "bench".into(), entries })
                .await
                .unwrap();
        }
        let rate = places as f64 / t.elapsed().as_secs_f64();
        let mut lat = Vec::new();
        for i in 0..200u64 {
            let mut q = unit(i * 997 % places);
            q[0] += 0.01;
            let t = Instant::now();
            let r = c
                .localize(pb::LocalizeRequest {
                    map: "bench".into(),
                    k: 10,
                    query: Some(pb::localize_request::Query::Descriptor(pb::DescriptorQuery {
                        values: q,
                        fingerprint: String::new(),
                    })),
                    ..Default::default()
                })
                .await
                .unwrap()
                .into_inner();
            lat.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(r.candidates.len(), 10);
        }
        (rate, lat)
    });
    drop(s);
    out["ingest_descriptors_per_s"] = desc_per_s.into();
    out["localize_ms_median"] = median(latencies.clone()).into();
    let mut sorted = latencies;
    sorted.sort_by(|a, b| a.total_cmp(b));
    out["localize_ms_p99"] = sorted[sorted.len() * 99 / 100].into();

    // restart: open the store and rebuild the index
    let s = start(&data, &[]);
    out["reopen_s"] = s.started_s.into();
    drop(s);

    // scans end to end: one client stream of KITTI scans, described and stored
    let scan =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/golden/kitti00/velodyne/000000.bin"))
            .expect("golden kitti00 scan (../shared/golden)");
    let s = start(&tmp.path().join("scans"), &["--weights", "random:7"]);
    let scans = 64u64;
    let scan_per_s = rt.block_on(async {
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc.clone()).await.unwrap();
        maps.create_map(pb::CreateMapRequest { name: "m".into(), fingerprint: String::new() }).await.unwrap();
        let mut c = pb::places_client::PlacesClient::connect(s.grpc.clone()).await.unwrap();
        let msgs: Vec<pb::ScanUpload> = (0..scans)
            .map(|i| pb::ScanUpload {
                map: "m".into(),
                meta: Some(pb::PlaceMeta { session: "s".into(), sequence: i, pose: pose(), ..Default::default() }),
                scan: scan.clone(),
            })
            .collect();
        let t = Instant::now();
        let r = c.upload_scans(tokio_stream::iter(msgs)).await.unwrap().into_inner();
        assert_eq!(r.place_ids.len() as u64, scans);
        scans as f64 / t.elapsed().as_secs_f64()
    });
    out["ingest_scans_per_s"] = scan_per_s.into();
    println!("{out}");
}
