//! The map page in a real browser: headless Chromium (Debian's `/usr/bin/chromium`, or
//! `OVERLAPD_CHROMIUM`) driven over the DevTools protocol (chromiumoxide) against the real
//! server on loopback, with a simulated map of two sessions. It asserts what a person sees: as
//! many places drawn as the map holds, a click on a place opening its panel with the right id, a
//! hovered place named, a scan given to the page showing its candidates and estimate, a bad file
//! shown as the API's error message, a place uploaded meanwhile appearing without a reload.
//! Screenshots go to `target/page/`.

mod common;

use chromiumoxide::browser::{Browser, BrowserConfig};
use chromiumoxide::cdp::browser_protocol::dom::SetFileInputFilesParams;
use chromiumoxide::cdp::browser_protocol::input::{DispatchMouseEventParams, DispatchMouseEventType, MouseButton};
use chromiumoxide::layout::Point;
use chromiumoxide::page::ScreenshotParams;
use common::server::Server;
use common::{overlapd, run};
use futures_util::StreamExt;
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn chromium() -> PathBuf {
    let p = std::env::var_os("OVERLAPD_CHROMIUM").map(PathBuf::from).unwrap_or_else(|| "/usr/bin/chromium".into());
    assert!(
        p.is_file(),
        "{} is missing: the page tests need Debian's chromium (`apt-get install chromium`; .ci/run installs it) or OVERLAPD_CHROMIUM",
        p.display()
    );
    p
}

fn simulate(seed: &str, session: &str, frames: &str, out: &Path) {
    run(overlapd()
        .args(["simulate", "--seed", seed, "--session", session, "--frames", frames, "--step", "2", "--out"])
        .arg(out));
}

async fn eval(page: &chromiumoxide::Page, js: &str) -> Value {
    page.evaluate(js).await.unwrap_or_else(|e| panic!("{js}: {e}")).into_value::<Value>().unwrap_or(Value::Null)
}

/// Polls `js` until it is truthy, or fails after `secs` naming what it waited for.
async fn wait_for(page: &chromiumoxide::Page, js: &str, secs: u64) -> Value {
    let t = Instant::now();
    loop {
        let v = eval(page, js).await;
        if !(v.is_null() || v == false || v == 0 || v == "") {
            return v;
        }
        assert!(t.elapsed() < Duration::from_secs(secs), "waited {secs} s for {js}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn shot(page: &chromiumoxide::Page, name: &str) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target").join("page");
    std::fs::create_dir_all(&dir).unwrap();
    page.save_screenshot(ScreenshotParams::builder().build(), dir.join(name)).await.unwrap();
}

async fn set_file(page: &chromiumoxide::Page, path: &Path) {
    let input = page.find_element("#scan").await.unwrap();
    page.execute(
        SetFileInputFilesParams::builder()
            .files(vec![path.display().to_string()])
            .backend_node_id(input.backend_node_id)
            .build()
            .unwrap(),
    )
    .await
    .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_page_draws_every_place_opens_one_and_localizes_a_scan() {
    let exe = chromium();
    let tmp = common::tempdir();
    let (s1, s2) = (tmp.path().join("one"), tmp.path().join("two"));
    simulate("7", "1", "30", &s1);
    simulate("7", "2", "30", &s2);
    let s = Server::start(&tmp.path().join("data"), &["--weights", "random:7"]);
    for (dir, session) in [(&s1, "one"), (&s2, "two")] {
        run(overlapd().args(["ingest", "--server", &s.grpc_url(), "--map", "city", "--session", session]).arg(dir));
    }
    // the page's own headers: a policy that forbids inline scripts and other origins
    let (st, html) = s.http("GET", "/", "text/plain", b"");
    assert_eq!(st, 200);
    assert!(html.contains("<script src=\"/app.js\" defer></script>") && !html.contains("<script>"), "{html}");
    let head = {
        use std::io::{Read, Write};
        let mut c = std::net::TcpStream::connect(&s.http).unwrap();
        write!(c, "GET / HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").unwrap();
        let mut b = String::new();
        c.read_to_string(&mut b).unwrap();
        b.to_ascii_lowercase()
    };
    assert!(head.contains("content-security-policy: default-src 'none'; script-src 'self'"), "{head}");

    let profile = tmp.path().join("chromium-profile");
    let cfg = BrowserConfig::builder()
        .chrome_executable(exe)
        .no_sandbox()
        .user_data_dir(&profile)
        .new_headless_mode()
        .window_size(1280, 800)
        .viewport(None)
        .args([
            "--disable-gpu",
            "--enable-unsafe-swiftshader",
            "--use-angle=swiftshader",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
        ])
        .build()
        .unwrap();
    let limit = Duration::from_secs(60);
    let (mut browser, mut handler) = tokio::time::timeout(limit, Browser::launch(cfg))
        .await
        .expect("chromium did not start within 60 s")
        .expect("headless chromium starts");
    let events = tokio::spawn(async move { while handler.next().await.is_some() {} });
    let page = tokio::time::timeout(limit, browser.new_page("about:blank"))
        .await
        .expect("chromium did not open a tab within 60 s")
        .unwrap();
    tokio::time::timeout(limit, page.goto(format!("http://{}/", s.http)))
        .await
        .expect("chromium did not load the page within 60 s")
        .unwrap();

    // every place of the map is drawn
    let (_, m) = s.json("GET", "/v1/maps/city", &Value::Null);
    let places = m["places"].as_u64().unwrap();
    assert_eq!(places, 60);
    let drawn = wait_for(&page, "document.getElementById('status').dataset.drawn", 30).await;
    assert_eq!(drawn, Value::from(places.to_string()), "places drawn");
    let legend = eval(&page, "document.getElementById('legend').textContent").await;
    assert_eq!(legend, "onetwo");
    shot(&page, "map.png").await;

    // hover names a place; a click opens its panel with that id
    let (_, list) = s.json("GET", "/v1/maps/city/places?limit=40", &Value::Null);
    let id = list["places"][35]["id"].as_u64().unwrap();
    let at = eval(&page, &format!("overlapd.screenOf({id})")).await;
    let point = Point { x: at["x"].as_f64().unwrap(), y: at["y"].as_f64().unwrap() };
    page.move_mouse(point).await.unwrap();
    let tip = wait_for(
        &page,
        "(t => !t.hidden && t.textContent.includes('sequence') && t.textContent)(document.getElementById('tip'))",
        10,
    )
    .await;
    let seq = list["places"][35]["sequence"].as_u64().unwrap();
    assert!(tip.as_str().unwrap().contains(&format!("place {id} · session two · sequence {seq}")), "{tip}");
    page.click(point).await.unwrap();
    let shown = wait_for(&page, "(h => h && h.dataset.id)(document.getElementById('place-title'))", 10).await;
    assert_eq!(shown, Value::from(id.to_string()), "the panel names the clicked place");
    wait_for(&page, "[...document.querySelectorAll('#panel img')].every(i => i.complete && i.naturalWidth > 0)", 10)
        .await;
    shot(&page, "place.png").await;

    // a drag pans the map: the drawn places follow the mouse (a CSS transform while it moves),
    // then are drawn again where they were dragged to
    let mouse = |kind: DispatchMouseEventType, x: f64, y: f64| {
        DispatchMouseEventParams::builder()
            .r#type(kind)
            .x(x)
            .y(y)
            .button(MouseButton::Left)
            .click_count(1)
            .build()
            .unwrap()
    };
    let (x0, y0) = (point.x, point.y);
    assert_eq!(eval(&page, "document.getElementById('tip').hidden").await, Value::Bool(false), "the place's label");
    page.execute(mouse(DispatchMouseEventType::MousePressed, x0, y0)).await.unwrap();
    for k in 1..=5 {
        let f = k as f64 / 5.0;
        page.execute(mouse(DispatchMouseEventType::MouseMoved, x0 - 100.0 * f, y0 + 60.0 * f)).await.unwrap();
    }
    let moving = eval(&page, "document.getElementById('gl').style.transform").await;
    assert!(moving.as_str().unwrap_or("").starts_with("translate("), "during a drag the drawing moves: {moving}");
    assert_eq!(
        eval(&page, "document.getElementById('tip').hidden").await,
        Value::Bool(true),
        "the hover label does not stay behind while the places move"
    );
    page.execute(mouse(DispatchMouseEventType::MouseReleased, x0 - 100.0, y0 + 60.0)).await.unwrap();
    wait_for(
        &page,
        "document.getElementById('gl').style.transform === '' && overlapd.state.drawn.cx === overlapd.state.cx",
        30,
    )
    .await;
    let moved = eval(&page, &format!("overlapd.screenOf({id})")).await;
    let (dx, dy) = (moved["x"].as_f64().unwrap() - x0, moved["y"].as_f64().unwrap() - y0);
    assert!(
        (dx + 100.0).abs() < 1.0 && (dy - 60.0).abs() < 1.0,
        "the place moved by ({dx}, {dy}), dragged by (-100, 60)"
    );
    assert_eq!(eval(&page, "document.getElementById('panel').hidden").await, Value::Bool(false), "a drag is no click");

    // a scan given to the page: its candidates and the estimate
    let scan = s2.join("velodyne").join("000010.bin");
    set_file(&page, &scan).await;
    let rows = wait_for(&page, "document.querySelectorAll('#candidates tr[data-place]').length", 60).await;
    assert_eq!(rows, Value::from(10), "k=10 candidates listed");
    let title = eval(&page, "document.getElementById('answer-title').textContent").await;
    assert!(title.as_str().unwrap().starts_with("estimate: "), "{title}");
    let drawn_answer = eval(&page, "overlapd.state.answer.candidates.length").await;
    assert_eq!(drawn_answer, Value::from(10));
    shot(&page, "localize.png").await;

    // a file that is no scan: the API's error as a message, not a blank page
    let bad = tmp.path().join("bad.bin");
    std::fs::write(&bad, b"not a scan").unwrap();
    set_file(&page, &bad).await;
    let msg = wait_for(&page, "(m => !m.hidden && m.textContent)(document.getElementById('message'))", 20).await;
    assert!(msg.as_str().unwrap().contains("bad.bin: invalid_argument"), "{msg}");

    // live: a place uploaded now appears without a reload
    let f = std::fs::read(s1.join("velodyne").join("000003.bin")).unwrap();
    let pose = "1,0,0,500,0,1,0,500,0,0,1,0,0,0,0,1";
    let (st, b) = s.http(
        "POST",
        &format!("/v1/maps/city/scans?session=three&sequence=1&pose={pose}"),
        "application/octet-stream",
        &f,
    );
    assert_eq!(st, 201, "{b}");
    let drawn = wait_for(&page, "document.getElementById('status').dataset.drawn === '61' && 61", 15).await;
    assert_eq!(drawn, Value::from(61));
    assert_eq!(eval(&page, "document.getElementById('legend').textContent").await, "onetwothree");

    browser.close().await.unwrap();
    let _ = browser.wait().await;
    events.abort();
    s.stop();
}
