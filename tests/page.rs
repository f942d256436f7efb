//! The map page in a real browser: headless Chromium (Debian's `/usr/bin/chromium`, or
//! `OVERLAPD_CHROMIUM`) driven over the DevTools protocol (`common/cdp.rs`, on a pipe) against the real
//! server on loopback, with a simulated map of two sessions. It asserts what a person sees: as
//! many places drawn as the map holds, a click on a place opening its panel with the right id, a
//! hovered place named, a scan given to the page showing its candidates and estimate, a bad file
//! shown as the API's error message, a place uploaded meanwhile appearing without a reload.
//! Screenshots go to `target/page/`.

#[path = "common/cdp.rs"]
mod cdp;
use crate::common;

use cdp::Browser;
use common::server::Server;
use common::{overlapd, run};
use serde_json::Value;
use std::path::Path;

fn simulate(seed: &str, session: &str, frames: &str, out: &Path) {
    run(overlapd()
        .args(["simulate", "--seed", seed, "--session", session, "--frames", frames, "--step", "2", "--out"])
        .arg(out));
}

fn shot(page: &mut Browser, name: &str) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target").join("page");
    std::fs::create_dir_all(&dir).unwrap();
    page.screenshot(&dir.join(name));
}

#[test]
fn the_map_page_draws_every_place_opens_one_and_localizes_a_scan() {
    cdp::executable();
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

    let mut page = Browser::launch(&tmp.path().join("chromium-profile"));
    page.goto(&format!("http://{}/", s.http));

    // every place of the map is drawn
    let (_, m) = s.json("GET", "/v1/maps/city", &Value::Null);
    let places = m["places"].as_u64().unwrap();
    assert_eq!(places, 60);
    let drawn = page.wait_for("document.getElementById('status').dataset.drawn", 30);
    assert_eq!(drawn, Value::from(places.to_string()), "places drawn");
    let legend = page.eval("document.getElementById('legend').textContent");
    assert_eq!(legend, "onetwo");
    shot(&mut page, "map.png");

    // hover names a place; a click opens its panel with that id
    let (_, list) = s.json("GET", "/v1/maps/city/places?limit=40", &Value::Null);
    let id = list["places"][35]["id"].as_u64().unwrap();
    let at = page.eval(&format!("overlapd.screenOf({id})"));
    let (x0, y0) = (at["x"].as_f64().unwrap(), at["y"].as_f64().unwrap());
    page.mouse("mouseMoved", x0, y0, "none");
    let tip = page.wait_for(
        "(t => !t.hidden && t.textContent.includes('sequence') && t.textContent)(document.getElementById('tip'))",
        10,
    );
    let seq = list["places"][35]["sequence"].as_u64().unwrap();
    assert!(tip.as_str().unwrap().contains(&format!("place {id} · session two · sequence {seq}")), "{tip}");
    page.click(x0, y0);
    let shown = page.wait_for("(h => h && h.dataset.id)(document.getElementById('place-title'))", 10);
    assert_eq!(shown, Value::from(id.to_string()), "the panel names the clicked place");
    page.wait_for("[...document.querySelectorAll('#panel img')].every(i => i.complete && i.naturalWidth > 0)", 10);
    shot(&mut page, "place.png");

    // a drag pans the map: the drawn places follow the mouse (a CSS transform while it moves),
    // then are drawn again where they were dragged to
    assert_eq!(page.eval("document.getElementById('tip').hidden"), Value::Bool(false), "the place's label");
    page.mouse("mousePressed", x0, y0, "left");
    for k in 1..=5 {
        let f = k as f64 / 5.0;
        page.mouse("mouseMoved", x0 - 100.0 * f, y0 + 60.0 * f, "left");
    }
    let moving = page.eval("document.getElementById('gl').style.transform");
    assert!(moving.as_str().unwrap_or("").starts_with("translate("), "during a drag the drawing moves: {moving}");
    assert_eq!(
        page.eval("document.getElementById('tip').hidden"),
        Value::Bool(true),
        "the hover label does not stay behind while the places move"
    );
    page.mouse("mouseReleased", x0 - 100.0, y0 + 60.0, "left");
    page.wait_for(
        "document.getElementById('gl').style.transform === '' && overlapd.state.drawn.cx === overlapd.state.cx",
        30,
    );
    let moved = page.eval(&format!("overlapd.screenOf({id})"));
    let (dx, dy) = (moved["x"].as_f64().unwrap() - x0, moved["y"].as_f64().unwrap() - y0);
    assert!(
        (dx + 100.0).abs() < 1.0 && (dy - 60.0).abs() < 1.0,
        "the place moved by ({dx}, {dy}), dragged by (-100, 60)"
    );
    assert_eq!(page.eval("document.getElementById('panel').hidden"), Value::Bool(false), "a drag is no click");

    // a scan given to the page: its candidates and the estimate
    let scan = s2.join("velodyne").join("000010.bin");
    page.set_file("#scan", &scan);
    let rows = page.wait_for("document.querySelectorAll('#candidates tr[data-place]').length", 60);
    assert_eq!(rows, Value::from(10), "k=10 candidates listed");
    let title = page.eval("document.getElementById('answer-title').textContent");
    assert!(title.as_str().unwrap().starts_with("estimate: "), "{title}");
    let drawn_answer = page.eval("overlapd.state.answer.candidates.length");
    assert_eq!(drawn_answer, Value::from(10));
    shot(&mut page, "localize.png");

    // a file that is no scan: the API's error as a message, not a blank page
    let bad = tmp.path().join("bad.bin");
    std::fs::write(&bad, b"not a scan").unwrap();
    page.set_file("#scan", &bad);
    let msg = page.wait_for("(m => !m.hidden && m.textContent)(document.getElementById('message'))", 20);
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
    let drawn = page.wait_for("document.getElementById('status').dataset.drawn === '61' && 61", 15);
    assert_eq!(drawn, Value::from(61));
    assert_eq!(page.eval("document.getElementById('legend').textContent"), "onetwothree");

    page.close();
    s.stop();
}
