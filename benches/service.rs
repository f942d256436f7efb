//! The map service over gRPC, end to end against the real `overlapd serve` binary on loopback:
//! ingest rate of descriptors and of scans, localize latency at N places (default 100 000, or
//! `OVERLAPD_BENCH_PLACES`), and how long a restart takes to reopen the store and rebuild the index.
//!
//! `cargo bench --bench service` prints one JSON object.

#[path = "../tests/common/server.rs"]
mod server;

use overlapd::api::pb;
use server::Server;
use std::path::Path;
use std::time::Instant;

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
    let s = Server::start(&data, &[]);
    let (desc_per_s, latencies) = rt.block_on(async {
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc_url()).await.unwrap();
        maps.create_map(pb::CreateMapRequest { name: "bench".into(), fingerprint: "bench".into() }).await.unwrap();
        let mut c =
            pb::places_client::PlacesClient::connect(s.grpc_url()).await.unwrap().max_encoding_message_size(64 << 20);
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
    s.stop();
    out["ingest_descriptors_per_s"] = desc_per_s.into();
    out["localize_ms_median"] = median(latencies.clone()).into();
    let mut sorted = latencies;
    sorted.sort_by(|a, b| a.total_cmp(b));
    out["localize_ms_p99"] = sorted[sorted.len() * 99 / 100].into();

    // restart: open the store and rebuild the index
    let s = Server::start(&data, &[]);
    out["reopen_s"] = s.started_s.into();
    s.stop();

    // scans end to end: one client stream of KITTI scans, described and stored
    let scan =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/golden/kitti00/velodyne/000000.bin"))
            .expect("golden kitti00 scan (../shared/golden)");
    let s = Server::start(&tmp.path().join("scans"), &["--weights", "random:7"]);
    let scans = 64u64;
    let scan_per_s = rt.block_on(async {
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc_url()).await.unwrap();
        maps.create_map(pb::CreateMapRequest { name: "m".into(), fingerprint: String::new() }).await.unwrap();
        let mut c = pb::places_client::PlacesClient::connect(s.grpc_url()).await.unwrap();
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
