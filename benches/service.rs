//! The map service over gRPC, end to end against the real `overlapd serve` binary on loopback,
//! on the sled store and on PostgreSQL in the same run: ingest rate of descriptors (batches of
//! 1000) and of scans (one UploadScans stream), localize latency at N places (default 100 000, or
//! `OVERLAPD_BENCH_PLACES`), how long a restart takes to reopen the store and rebuild the index,
//! and, for PostgreSQL, the catch-up lag of a second node (from node A's acknowledgement to node B
//! returning the place).
//!
//! `cargo bench --bench service` prints one JSON object with a `sled` and a `postgres` part. The
//! PostgreSQL part runs on a throw-away cluster (tests/common/pg.rs), or on an empty database given
//! with `cargo bench --bench service -- --store postgres://USER@HOST:PORT/DB`.
//! `OVERLAPD_SERVER_BIN=PATH` runs the suites against another build of `overlapd` (to compare two
//! builds in one session); the clients are this build's.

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

fn descriptor_query(q: Vec<f32>) -> pb::LocalizeRequest {
    pb::LocalizeRequest {
        map: "bench".into(),
        k: Some(10),
        query: Some(pb::localize_request::Query::Descriptor(pb::DescriptorQuery {
            values: q,
            fingerprint: String::new(),
        })),
        ..Default::default()
    }
}

fn entries(range: std::ops::Range<u64>) -> Vec<pb::DescriptorEntry> {
    range
        .map(|i| pb::DescriptorEntry {
            meta: Some(pb::PlaceMeta { session: "s".into(), sequence: i, pose: pose(), ..Default::default() }),
            descriptor: unit(i),
            ..Default::default()
        })
        .collect()
}

/// The figures of one store: `store` are the serve flags that select it (`scans` a second,
/// empty one for the scan stream).
fn suite(
    rt: &tokio::runtime::Runtime,
    places: u64,
    store: &[String],
    scans_store: &[String],
    shared: bool,
) -> serde_json::Value {
    let mut out = serde_json::json!({});
    let flags = |extra: &[&str]| -> Vec<String> {
        let mut v = store.to_vec();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    // descriptors: batches of 1000 over AddDescriptors
    let s = Server::with_args(&flags(&[]));
    let (desc_per_s, latencies) = rt.block_on(async {
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc_url()).await.unwrap();
        maps.create_map(pb::CreateMapRequest {
            name: "bench".into(),
            fingerprint: "bench".into(),
            ..Default::default()
        })
        .await
        .unwrap();
        let mut c =
            pb::places_client::PlacesClient::connect(s.grpc_url()).await.unwrap().max_encoding_message_size(64 << 20);
        let t = Instant::now();
        for start in (0..places).step_by(1000) {
            let entries = entries(start..(start + 1000).min(places));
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
            let r = c.localize(descriptor_query(q)).await.unwrap().into_inner();
            lat.push(t.elapsed().as_secs_f64() * 1e3);
            assert_eq!(r.candidates.len(), 10);
        }
        (rate, lat)
    });
    out["ingest_descriptors_per_s"] = desc_per_s.into();
    out["localize_ms_median"] = median(latencies.clone()).into();
    let mut sorted = latencies;
    sorted.sort_by(|a, b| a.total_cmp(b));
    out["localize_ms_p99"] = sorted[sorted.len() * 99 / 100].into();

    if shared {
        // a second node: its start is the index rebuild; then the lag of each batch A acknowledges
        let b = Server::with_args(&flags(&[]));
        out["reopen_s"] = b.started_s.into();
        let lags = rt.block_on(async {
            let mut a = pb::places_client::PlacesClient::connect(s.grpc_url()).await.unwrap();
            let mut c = pb::places_client::PlacesClient::connect(b.grpc_url()).await.unwrap();
            let mut lags = Vec::new();
            for round in 0..30u64 {
                let start = places + round * 100;
                let r = a
                    .add_descriptors(pb::AddDescriptorsRequest {
                        map: "bench".into(),
                        fingerprint: "bench".into(),
                        entries: entries(start..start + 100),
                    })
                    .await
                    .unwrap()
                    .into_inner();
                let want = *r.place_ids.last().unwrap();
                let t = Instant::now();
                loop {
                    let got = c.localize(descriptor_query(unit(start + 99))).await.unwrap().into_inner();
                    if got.candidates[0].place_id == want {
                        break;
                    }
                    assert!(t.elapsed().as_secs() < 5, "node B never caught up");
                }
                lags.push(t.elapsed().as_secs_f64() * 1e3);
            }
            lags
        });
        out["catch_up_lag_ms_median"] = median(lags.clone()).into();
        out["catch_up_lag_ms_max"] = lags.iter().cloned().fold(0.0, f64::max).into();
        b.stop();
        s.stop();
    } else {
        s.stop();
        // restart: open the store and rebuild the index
        let s = Server::with_args(&flags(&[]));
        out["reopen_s"] = s.started_s.into();
        s.stop();
    }

    // scans end to end: one client stream of KITTI scans, described and stored
    let scan =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/golden/kitti00/velodyne/000000.bin"))
            .expect("golden kitti00 scan (../shared/golden)");
    let mut f = scans_store.to_vec();
    f.extend(["--weights", "random:7", "--queue", "4"].map(String::from));
    let s = Server::with_args(&f);
    let scans = 64u64;
    let scan_per_s = rt.block_on(async {
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc_url()).await.unwrap();
        maps.create_map(pb::CreateMapRequest {
            name: "scans".into(),
            fingerprint: String::new(),
            ..Default::default()
        })
        .await
        .unwrap();
        let mut c = pb::places_client::PlacesClient::connect(s.grpc_url()).await.unwrap();
        let msgs: Vec<pb::ScanUpload> = (0..scans)
            .map(|i| pb::ScanUpload {
                map: "scans".into(),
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
    if !shared {
        out["overload"] = overload(rt, &s);
    }
    s.stop();
    out
}

/// 200 descriptor localizes to the big map, 10 ms apart: (median, p99) ms.
async fn descriptor_probe(url: String) -> (f64, f64) {
    let mut c = pb::places_client::PlacesClient::connect(url).await.unwrap();
    let mut lat = Vec::new();
    for i in 0..200u64 {
        let t = Instant::now();
        c.localize(descriptor_query(unit(i * 31 % 100_000))).await.unwrap();
        lat.push(t.elapsed().as_secs_f64() * 1e3);
        tokio::time::sleep(std::time::Duration::from_millis(10)).await;
    }
    lat.sort_by(|a, b| a.total_cmp(b));
    (lat[lat.len() / 2], lat[lat.len() * 99 / 100])
}

/// CPU seconds (user + system) a process has used so far, from /proc.
fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // the fields after the command name, which is in parentheses and may hold spaces
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of stat(5), 12 and 13 after the name and state
    let ticks: f64 = f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap();
    // SAFETY: sysconf has no preconditions
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

/// Scans localized by 1 client, then by 2 clients back to back (inference saturated), then by 50
/// clients that retry on RESOURCE_EXHAUSTED as fast as they can, while descriptor localizes to the
/// big map measure their latency; and the server's
/// resident memory before, at the peak of, and 3 s after the overload.
fn overload(rt: &tokio::runtime::Runtime, s: &Server) -> serde_json::Value {
    let scan =
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/golden/kitti00/velodyne/000000.bin"))
            .unwrap();
    let rss = |key: &str| -> f64 {
        let st = std::fs::read_to_string(format!("/proc/{}/status", s.child.id())).unwrap();
        st.lines().find(|l| l.starts_with(key)).unwrap().split_whitespace().nth(1).unwrap().parse::<f64>().unwrap()
            / 1024.0
    };
    let rss_before = rss("VmRSS:");
    let url = s.grpc_url();
    let scan_query = |scan: Vec<u8>| pb::LocalizeRequest {
        map: "scans".into(),
        k: Some(10),
        query: Some(pb::localize_request::Query::Scan(scan)),
        ..Default::default()
    };
    // timed from a client of its own, on its own thread and runtime, so that it does not queue
    // behind the flooding clients' tasks in this process
    let descriptor_latencies = |url: String| async move {
        let probe = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            rt.block_on(descriptor_probe(url))
        });
        tokio::task::spawn_blocking(move || probe.join().unwrap()).await.unwrap()
    };
    rt.block_on(async {
        let c = pb::places_client::PlacesClient::connect(url.clone()).await.unwrap();
        let quiet = descriptor_latencies(url.clone()).await;
        // one client, back to back
        let t = Instant::now();
        let mut one = c.clone();
        for _ in 0..20 {
            one.localize(scan_query(scan.clone())).await.unwrap();
        }
        let one_per_s = 20.0 / t.elapsed().as_secs_f64();
        // inference saturated but not flooded: 2 clients back to back keep the scan queue busy
        // (within its bound, so nothing is refused) while descriptor localizes are timed
        let stop_sat = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let busy: Vec<_> = (0..2)
            .map(|_| {
                let (mut c, scan, stop) = (c.clone(), scan.clone(), stop_sat.clone());
                tokio::spawn(async move {
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        c.localize(scan_query(scan.clone())).await.unwrap();
                    }
                })
            })
            .collect();
        tokio::time::sleep(std::time::Duration::from_millis(500)).await;
        let saturated = descriptor_latencies(url.clone()).await;
        stop_sat.store(true, std::sync::atomic::Ordering::Relaxed);
        for h in busy {
            h.await.unwrap();
        }
        // 50 clients retrying at once
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (done, refused) = (
            std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0)),
            std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0)),
        );
        let clients: Vec<_> = (0..50)
            .map(|_| {
                let (mut c, scan, stop, done, refused) =
                    (c.clone(), scan.clone(), stop.clone(), done.clone(), refused.clone());
                tokio::spawn(async move {
                    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                        match c.localize(scan_query(scan.clone())).await {
                            Ok(_) => done.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
                            Err(e) if e.code() == tonic::Code::ResourceExhausted => {
                                refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
                            }
                            Err(e) => panic!("{e:?}"),
                        };
                    }
                })
            })
            .collect();
        tokio::time::sleep(std::time::Duration::from_secs(1)).await;
        let (d0, t0) = (done.load(std::sync::atomic::Ordering::Relaxed), Instant::now());
        let r0 = refused.load(std::sync::atomic::Ordering::Relaxed);
        let (server_cpu0, clients_cpu0) = (cpu_s(s.child.id()), cpu_s(std::process::id()));
        let loaded = descriptor_latencies(url.clone()).await;
        let flood_s = t0.elapsed().as_secs_f64();
        let overloaded_per_s = (done.load(std::sync::atomic::Ordering::Relaxed) - d0) as f64 / flood_s;
        // who spends the two cores while the descriptor localizes are timed
        let server_cpu = cpu_s(s.child.id()) - server_cpu0;
        let clients_cpu = cpu_s(std::process::id()) - clients_cpu0;
        let refused_timed = refused.load(std::sync::atomic::Ordering::Relaxed) - r0;
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for h in clients {
            h.await.unwrap();
        }
        let peak = rss("VmHWM:");
        tokio::time::sleep(std::time::Duration::from_secs(3)).await;
        serde_json::json!({
            "queue": 4,
            "scans_per_s_one_client": one_per_s,
            "scans_per_s_50_retrying_clients": overloaded_per_s,
            "refused": refused.load(std::sync::atomic::Ordering::Relaxed),
            "timed_flood": {"seconds": flood_s, "refused": refused_timed,
                "server_cpu_s": server_cpu, "bench_clients_cpu_s": clients_cpu},
            "descriptor_localize_ms_quiet": {"median": quiet.0, "p99": quiet.1},
            "descriptor_localize_ms_inference_saturated": {"median": saturated.0, "p99": saturated.1},
            "descriptor_localize_ms_under_scan_overload": {"median": loaded.0, "p99": loaded.1},
            "rss_mib": {"before": rss_before, "peak": peak, "3_s_after": rss("VmRSS:")},
        })
    })
}

fn main() {
    let places: u64 = std::env::var("OVERLAPD_BENCH_PLACES").ok().and_then(|s| s.parse().ok()).unwrap_or(100_000);
    let args: Vec<String> = std::env::args().collect();
    let url = args.iter().position(|a| a == "--store").and_then(|i| args.get(i + 1)).cloned();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let dir = |n: &str| vec!["--data-dir".to_string(), tmp.path().join(n).display().to_string()];
    // the scan server opens the descriptor map's store too: the overload figures query both
    let sled = suite(&rt, places, &dir("data"), &dir("data"), false);
    let cluster = if url.is_none() { Some(server::pg::Postgres::start()) } else { None };
    let url = url.unwrap_or_else(|| cluster.as_ref().unwrap().url());
    let store = vec!["--store".to_string(), url];
    // the scan stream goes to another map of the same database
    let postgres = suite(&rt, places, &store, &store, true);
    println!("{}", serde_json::json!({"places": places, "sled": sled, "postgres": postgres}));
}
