//! The map page at scale in headless Chromium: a map of N places (default 1 000 000, or
//! `OVERLAPD_BENCH_PLACES`) written straight into a sled store (descriptor places along a
//! fleet's drives: 40 sessions, each a 25 000-place loop), served by the real `overlapd serve`,
//! and the page opened on it. Prints one JSON object: milliseconds from navigation to every place
//! drawn (three loads, median), the place array's bytes, and the frame times of a 2-second pan
//! (median and worst, from requestAnimationFrame) and the milliseconds from the release until
//! the places are drawn again at the new view.
//!
//! `cargo bench --bench page` (needs /usr/bin/chromium, or OVERLAPD_CHROMIUM).

#[path = "../tests/common/cdp.rs"]
mod cdp;
#[path = "../tests/common/server.rs"]
mod server;

use overlapd::store::{NewPlace, PlaceMeta, StoreSpec};
use std::time::{Duration, Instant};

fn unit(i: u64) -> Vec<f32> {
    let mut v = vec![0f32; 256];
    v[(i % 256) as usize] = 1.0;
    v
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let n: usize = std::env::var("OVERLAPD_BENCH_PLACES").ok().and_then(|v| v.parse().ok()).unwrap_or(1_000_000);
    cdp::executable();
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let t = Instant::now();
    {
        let store = StoreSpec::Sled(data.clone()).open().await.unwrap();
        let m = store.create_map("fleet", 1, "bench", "bench", false).await.unwrap();
        let per = 25_000usize;
        let mut batch = Vec::new();
        for i in 0..n {
            let (s, k) = (i / per, i % per);
            // each session a loop of radius 2-6 km around its own centre
            let a = k as f64 / per as f64 * std::f64::consts::TAU;
            let r = 2000.0 + 100.0 * s as f64;
            let (cx, cy) = ((s % 8) as f64 * 3000.0, (s / 8) as f64 * 3000.0);
            let mut pose = [0f64; 16];
            for d in 0..4 {
                pose[d * 5] = 1.0;
            }
            pose[3] = cx + r * a.cos();
            pose[7] = cy + r * a.sin();
            batch.push(NewPlace {
                meta: PlaceMeta {
                    session: format!("drive-{s:02}"),
                    vehicle: "v".into(),
                    sequence: k as u64,
                    timestamp_ms: 0,
                    pose,
                },
                descriptor: unit(i as u64),
                geometry: None,
            });
            if batch.len() == 20_000 || i + 1 == n {
                store.insert_places(&m, 1, std::mem::take(&mut batch)).await.unwrap();
            }
        }
        store.flush().await.unwrap();
    }
    let written_s = t.elapsed().as_secs_f64();
    let s = server::Server::start(&data, &[]);
    let mut page = cdp::Browser::launch(&tmp.path().join("profile"));
    let url = format!("http://{}/#map=fleet", s.http);
    let mut loads = Vec::new();
    for i in 0..3 {
        page.goto("about:blank");
        let t = Instant::now();
        // the navigation is not awaited: its load event may come after the places are drawn
        let _ = i;
        let _ = page.try_eval(&format!("location.href = {url:?}; 0"));
        loop {
            // while the page navigates its context comes and goes: an error is "not yet"
            let v = page
                .try_eval("(s => (s && s.dataset.drawn) || '')(document.getElementById('status'))")
                .ok()
                .and_then(|v| v.as_str().map(String::from))
                .unwrap_or_default();
            if v == n.to_string() {
                break;
            }
            assert!(t.elapsed() < Duration::from_secs(120), "the page did not draw {n} places in 120 s");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        loads.push(t.elapsed().as_secs_f64() * 1e3);
    }
    loads.sort_by(f64::total_cmp);
    // a pan: frame times while the mouse drags for 2 s
    page.eval("window.__frames = []; (function f(t) { window.__frames.push(t); if (window.__frames.length < 100000) requestAnimationFrame(f); })(performance.now()); 0");
    page.mouse("mousePressed", 400.0, 400.0, "left");
    let t = Instant::now();
    let mut k = 0.0;
    while t.elapsed() < Duration::from_secs(2) {
        k += 1.0;
        page.mouse("mouseMoved", 400.0 + (k * 7.0) % 300.0, 400.0 + (k * 3.0) % 200.0, "left");
        tokio::time::sleep(Duration::from_millis(16)).await;
    }
    page.mouse("mouseReleased", 400.0, 400.0, "left");
    let released = Instant::now();
    let frames: Vec<f64> = serde_json::from_value(page.eval("window.__frames")).unwrap();
    // then every place drawn again where the pan left the view
    loop {
        let settled = page
            .try_eval("(s => !document.getElementById('gl').style.transform && s.drawn && s.drawn.cx === s.cx && s.drawn.cy === s.cy)(overlapd.state)")
            .ok()
            == Some(serde_json::Value::Bool(true));
        if settled {
            break;
        }
        assert!(released.elapsed() < Duration::from_secs(120), "the view did not settle in 120 s");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let settle_ms = released.elapsed().as_secs_f64() * 1e3;
    let mut dt: Vec<f64> = frames.windows(2).map(|w| w[1] - w[0]).collect();
    dt.sort_by(f64::total_cmp);
    // the layout's size: a 32-byte header, the session names, then 20 bytes a place
    let bytes = 32 + 40 * 12 + n * 20;
    println!(
        "{}",
        serde_json::json!({
            "places": n,
            "store_written_s": written_s,
            "server_started_s": s.started_s,
            "navigation_to_drawn_ms": {"median": loads[1], "all": loads},
            "place_array_bytes_about": bytes,
            "pan_frame_ms": {"frames": dt.len(), "median": dt.get(dt.len() / 2), "p95": dt.get(dt.len() * 95 / 100), "worst": dt.last()},
            "release_to_redrawn_ms": settle_ms,
        })
    );
    page.close();
    s.stop();
}
