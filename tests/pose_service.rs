//! The pose stage through the real server: places uploaded as scans keep their geometry (and
//! survive a kill -9 right after the acknowledgement), `POST /v1/maps/{map}/localize?pose=true`
//! answers the REST contract with a verified estimate near the query's true pose, a map that
//! keeps no geometry says so per candidate, descriptors uploaded with a cloud give loop
//! closures (JSON and g2o) over REST and the CLI, also when the answer is larger than the
//! server's request limit, and `overlapd localize --pose` prints the estimate.

use crate::common;

use common::server::Server;
use common::{fails, golden_dir, overlapd, run, scan_path};
use overlapd::eval::dataset::{PoseFrame, Sequence};
use serde_json::{json, Value};
use std::path::Path;

fn simulate(seed: &str, session: &str, frames: &str, out: &Path) {
    run(overlapd()
        .args(["simulate", "--seed", seed, "--session", session, "--frames", frames, "--step", "2", "--out"])
        .arg(out));
}

fn pose_param(p: &[f64]) -> String {
    p.iter().map(|v| format!("{v}")).collect::<Vec<_>>().join(",")
}

fn rows(p: &[[f64; 4]; 4]) -> Vec<f64> {
    p.iter().flatten().copied().collect()
}

/// Translation (m) and yaw-ish rotation (deg) between two row-major rigid transforms.
fn pose_error(a: &[f64], b: &[f64]) -> (f64, f64) {
    let t = ((a[3] - b[3]).powi(2) + (a[7] - b[7]).powi(2) + (a[11] - b[11]).powi(2)).sqrt();
    // trace of a_R^T b_R
    let tr: f64 = (0..3).map(|i| (0..3).map(|k| a[k * 4 + i] * b[k * 4 + i]).sum::<f64>()).sum();
    (t, ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees())
}

fn upload(s: &Server, map: &str, seq: &Sequence, frames: impl Iterator<Item = usize>, session: &str) {
    for i in frames {
        let f = &seq.frames[i];
        let body = std::fs::read(&f.path).unwrap();
        let path =
            format!("/v1/maps/{map}/scans?session={session}&sequence={}&pose={}", f.index, pose_param(&rows(&f.pose)));
        let (st, b) = s.http("POST", &path, "application/octet-stream", &body);
        assert_eq!(st, 201, "{b}");
    }
}

#[test]
fn a_localize_with_pose_is_verified_near_the_truth_and_survives_a_kill() {
    let tmp = common::tempdir();
    let (s1, s2) = (tmp.path().join("s1"), tmp.path().join("s2"));
    simulate("7", "1", "60", &s1);
    simulate("7", "2", "60", &s2);
    let a = Sequence::open(&s1, PoseFrame::Absolute, None).unwrap();
    let b = Sequence::open(&s2, PoseFrame::Absolute, None).unwrap();
    let data = tmp.path().join("data");
    let s = Server::start(&data, &["--weights", "random:7"]);
    let (st, m) = s.json("POST", "/v1/maps", &json!({"name": "city"}));
    assert_eq!(st, 201, "{m}");
    assert_eq!(m["keep_geometry"], true);
    let (st, m) = s.json("POST", "/v1/maps", &json!({"name": "bare", "keep_geometry": false}));
    assert_eq!((st, &m["keep_geometry"]), (201, &json!(false)), "{m}");
    upload(&s, "city", &a, 0..a.frames.len(), "one");
    upload(&s, "bare", &a, 0..10, "one");
    // acknowledged, then killed: the geometry of the last upload is durable with its place
    s.kill9();
    let s = Server::start(&data, &["--weights", "random:7"]);

    // the queries of session 2 that have a session-1 place within 2 m
    let near: Vec<usize> = (0..b.frames.len())
        .filter(|&i| {
            a.frames.iter().any(|f| {
                let (p, q) = (f.position(), b.frames[i].position());
                ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() < 2.0
            })
        })
        .step_by(4)
        .collect();
    assert!(near.len() >= 3, "the sessions of city 7 meet: {near:?}");
    let mut good = 0;
    for &i in &near {
        let f = &b.frames[i];
        let scan = std::fs::read(&f.path).unwrap();
        let (st, body) = s.http("POST", "/v1/maps/city/localize?pose=true&k=10", "application/octet-stream", &scan);
        assert_eq!(st, 200, "{body}");
        let r: Value = serde_json::from_str(&body).unwrap();
        let cands = r["candidates"].as_array().unwrap();
        assert_eq!(cands.len(), 10);
        // verified candidates first; every candidate says whether it is and why not
        let v: Vec<bool> = cands.iter().map(|c| c["verified"].as_bool().unwrap()).collect();
        assert!(v.windows(2).all(|w| w[0] >= w[1]), "verified first: {v:?}");
        for c in cands {
            assert!(c.get("registration").is_some() && c.get("reason").is_some(), "{c}");
            if c["verified"] == false {
                assert!(c["reason"].is_string(), "{c}");
            }
            // without --pose-retry every registration starts at the place's own position
            if c["registration"].is_object() {
                assert_eq!(c["registration"]["guess_offset_m"], 0.0, "{c}");
            }
        }
        // candidates beyond --pose-candidates (5) are not registered and say so
        assert!(cands[5..]
            .iter()
            .all(|c| c["registration"].is_null() && c["reason"].as_str().unwrap().contains("pose-candidates")));
        let e = &r["estimate"];
        assert!(e.is_object(), "some candidate of a map of scans is registered: {body}");
        let pose: Vec<f64> = e["pose"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(pose.len(), 16);
        assert!(e["place_id"].is_u64() && e["fitness"].is_f64());
        if e["verified"] == true {
            let (dt, dr) = pose_error(&pose, &rows(&f.pose));
            assert!(dt < 0.5 && dr < 1.0, "query {i}: a verified estimate {dt:.3} m {dr:.3} deg from the truth");
            good += 1;
        }
    }
    assert!(good * 2 >= near.len(), "{good} of {} queries near the map verified", near.len());

    // without ?pose the answer is as before: no estimate, no registration fields
    let scan = std::fs::read(&b.frames[near[0]].path).unwrap();
    let (_, body) = s.http("POST", "/v1/maps/city/localize?k=3", "application/octet-stream", &scan);
    let r: Value = serde_json::from_str(&body).unwrap();
    assert!(r.get("estimate").is_none() && r["candidates"][0].get("registration").is_none(), "{body}");
    // a map that keeps no geometry: nothing to register against, each candidate says why
    let (_, body) = s.http("POST", "/v1/maps/bare/localize?pose=true&k=3", "application/octet-stream", &scan);
    let r: Value = serde_json::from_str(&body).unwrap();
    assert!(r["estimate"].is_null(), "{body}");
    assert!(r["candidates"][0]["reason"].as_str().unwrap().contains("no stored geometry"), "{body}");
    // a descriptor query cannot ask for a pose, and a bad flag is named
    let (st, body) = s.http("POST", "/v1/maps/city/localize?pose=maybe", "application/octet-stream", &scan);
    assert_eq!(st, 400, "{body}");
    // the contract is in the OpenAPI document
    let (_, doc) = s.json("GET", "/openapi.json", &Value::Null);
    let text = doc.to_string();
    assert!(
        text.contains("EstimateOut") && text.contains("RegistrationOut") && text.contains("/v1/maps/{map}/closures")
    );

    // the CLI over gRPC: the estimate and each candidate's verdict
    let out = run(overlapd()
        .args(["localize", "--server", &s.grpc_url(), "--map", "city", "--k", "5", "--pose", "--json"])
        .arg(&b.frames[near[0]].path));
    let j: Value = serde_json::from_str(&out).unwrap();
    assert!(j["estimate"].is_object() && j["candidates"][0]["registration"].is_object(), "{out}");
    assert!(j["candidates"][0]["registration"]["guess_offset_m"].is_f64(), "{out}");
    let table = run(overlapd()
        .args(["localize", "--server", &s.grpc_url(), "--map", "city", "--k", "3", "--pose"])
        .arg(&b.frames[near[0]].path));
    assert!(table.starts_with("estimate: place "), "{table}");
    s.stop();

    // each place's record holds its points' normals: a candidate is prepared without fitting them
    tokio::runtime::Runtime::new().unwrap().block_on(async {
        let store = overlapd::store::StoreSpec::Sled(data.clone()).open().await.unwrap();
        let snap = store.load().await.unwrap();
        let city = snap.maps.iter().find(|m| m.name == "city").unwrap().id;
        let first = snap.places.iter().find(|p| p.map_id == city).unwrap().id;
        let record = store.geometry(first).await.unwrap().expect("a scan keeps its geometry");
        let g = overlapd::pose::Geometry::decode("place", &record).unwrap();
        assert_eq!(record[0], overlapd::pose::geometry::GEOMETRY_VERSION);
        assert_eq!(g.normals.len(), g.points.len());
        assert!(g.normals.iter().filter(|n| n.is_some()).count() * 2 > g.points.len(), "most points are on a surface");
    });
}

fn xyz_bytes(frame: &str) -> Vec<[f32; 3]> {
    let bytes = std::fs::read(scan_path(frame)).unwrap();
    overlapd::scan::decode_bin(frame, &bytes, &Default::default()).unwrap().xyz
}

/// The next of a run of nearby unit descriptors: `d` moved a little along its first axis, normalized.
fn nudged(d: &mut [f32]) -> Vec<f32> {
    d[0] += 0.01;
    let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    d.iter().map(|v| v / n).collect()
}

/// A map `fleet` of places uploaded as nearby descriptors, each with a KITTI frame's cloud:
/// (session, sequence, frame, stored pose) each.
fn fleet_of_clouds(s: &Server, places: &[(&str, u64, &str, Vec<f64>)]) {
    let (st, _) = s.json("POST", "/v1/maps", &json!({"name": "fleet", "fingerprint": "onboard"}));
    assert_eq!(st, 201);
    let mut d = common::unit(1);
    let e: Vec<Value> = places
        .iter()
        .map(|(session, seq, f, pose)| {
            json!({"session": session, "sequence": seq, "pose": pose, "descriptor": nudged(&mut d), "cloud": xyz_bytes(f)})
        })
        .collect();
    let (st, r) = s.json("POST", "/v1/maps/fleet/descriptors", &json!({"fingerprint": "onboard", "entries": e}));
    assert_eq!(st, 201, "{r}");
}

/// `overlapd closures --server URL --map MAP ARGS...`'s JSON.
fn closures_cli(url: &str, map: &str, args: &[&str]) -> Value {
    serde_json::from_str(&run(overlapd().args(["closures", "--server", url, "--map", map]).args(args))).unwrap()
}

/// KITTI frame 0 at 1 m voxels: a small cloud that registers onto itself.
fn small_cloud() -> Vec<[f32; 3]> {
    let p = overlapd::pose::GeometryParams { voxel: 1.0, ..Default::default() };
    overlapd::pose::Geometry::from_points(&xyz_bytes("000000"), &p).points
}

/// A unit descriptor at angle `t` on an arc of the first two axes: places nearer on the arc are
/// nearer descriptors.
fn on_arc(t: f32) -> Vec<f32> {
    let mut d = vec![0.0f32; 256];
    (d[0], d[1]) = (t.cos(), t.sin());
    d
}

#[test]
fn descriptors_with_clouds_give_loop_closures_as_json_and_g2o() {
    let _ = golden_dir();
    let tmp = common::tempdir();
    let s = Server::start(&tmp.path().join("data"), &[]);
    let (st, _) = s.json("POST", "/v1/maps", &json!({"name": "fleet", "fingerprint": "onboard"}));
    assert_eq!(st, 201);
    let mut d = common::unit(1);
    let e: Vec<Value> = ["000000", "000001", "000015"]
        .iter()
        .enumerate()
        .map(|(i, f)| {
            // two sessions see frames 0 and 1 (a loop); frame 15 has no cloud
            let desc = nudged(&mut d);
            let cloud = (i < 2).then(|| xyz_bytes(f));
            json!({"session": if i == 1 { "b" } else { "a" }, "sequence": i, "pose": common::identity(), "descriptor": desc, "cloud": cloud})
        })
        .collect();
    let (st, r) = s.json("POST", "/v1/maps/fleet/descriptors", &json!({"fingerprint": "onboard", "entries": e}));
    assert_eq!(st, 201, "{r}");
    let ids: Vec<u64> = r["place_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    // a cloud that is not whole points is refused, naming the entry
    let (st, r) = s.json(
        "POST",
        "/v1/maps/fleet/descriptors",
        &json!({"fingerprint": "onboard", "entries": [{"session": "c", "sequence": 1, "pose": common::identity(), "descriptor": common::unit(9), "cloud": [[1.0, f64::NAN, 0.0]]}]}),
    );
    assert_eq!(st, 400, "{r}");

    // one closure has no neighbouring closure to agree with it: by default it is left out
    let (st, c) = s.json("GET", "/v1/maps/fleet/closures?min_gap=0", &Value::Null);
    assert_eq!(st, 200, "{c}");
    assert_eq!((c["closures"].as_array().unwrap().len(), c["unsupported"].as_u64()), (0, Some(1)), "{c}");
    let (st, c) = s.json("GET", "/v1/maps/fleet/closures?min_gap=0&min_support=0", &Value::Null);
    assert_eq!(st, 200, "{c}");
    let closures = c["closures"].as_array().unwrap();
    assert_eq!(closures.len(), 1, "{c}");
    assert_eq!((closures[0]["support"].as_u64(), c["unsupported"].as_u64()), (Some(0), Some(0)), "{c}");
    assert_eq!((closures[0]["from"].as_u64(), closures[0]["to"].as_u64()), (Some(ids[0]), Some(ids[1])));
    // frame 1 is 0.69 m ahead of frame 0 (small_gicp's GICP of the same pair, tests/pose.rs)
    let t = closures[0]["relative_pose"].as_array().unwrap();
    assert!((t[3].as_f64().unwrap() - 0.689).abs() < 0.05, "{t:?}");
    assert_eq!(closures[0]["information"].as_array().unwrap().len(), 36);
    assert!(c["without_geometry"].as_u64().unwrap() >= 1, "the place without a cloud is counted: {c}");
    let g2o = c["g2o"].as_str().unwrap();
    let f: Vec<&str> = g2o.split_whitespace().collect();
    assert_eq!(f[0], "EDGE_SE3:QUAT");
    assert_eq!(f.len(), 1 + 2 + 7 + 21, "{g2o}");
    let (st, e) = s.json("GET", "/v1/maps/fleet/closures?k=0", &Value::Null);
    assert_eq!(st, 400, "{e}");
    let (st, e) = s.json("GET", "/v1/maps/fleet/closures?min_support=101", &Value::Null);
    assert_eq!(st, 400, "{e}");
    assert!(e.to_string().contains("min_support"), "{e}");
    let (st, _) = s.json("GET", "/v1/maps/nope/closures", &Value::Null);
    assert_eq!(st, 404);

    // the CLI, over gRPC
    let out = run(overlapd().args([
        "closures",
        "--server",
        &s.grpc_url(),
        "--map",
        "fleet",
        "--min-gap",
        "0",
        "--min-support",
        "0",
        "--g2o",
    ]));
    assert!(out.starts_with(&format!("EDGE_SE3:QUAT {} {} ", ids[0], ids[1])), "{out}");
    let j = closures_cli(&s.grpc_url(), "fleet", &["--min-gap", "0", "--min-support", "0"]);
    assert_eq!(j["closures"].as_array().unwrap().len(), 1);
    assert_eq!(j["closures"][0]["support"], 0);
    let j = closures_cli(&s.grpc_url(), "fleet", &["--min-gap", "0"]);
    assert_eq!((j["closures"].as_array().unwrap().len(), j["unsupported"].as_u64()), (0, Some(1)), "{j}");
    let err = fails(overlapd().args(["closures", "--server", &s.grpc_url(), "--map", "nope"]));
    assert!(err.contains("map nope"), "{err}");
    s.stop();
}

/// `radius_m` keeps a closure search to places whose stored positions are near each other: a scan
/// seen again by a drive whose pose puts it 120 m away registers without it and is not a pair with it.
#[test]
fn a_closure_search_radius_leaves_out_places_stored_far_apart() {
    let _ = golden_dir();
    let tmp = common::tempdir();
    let s = Server::start(&tmp.path().join("data"), &[]);
    let mut far = common::identity();
    far[3] = 120.0;
    fleet_of_clouds(&s, &[("a", 0, "000000", common::identity()), ("b", 0, "000001", far)]);
    let (st, c) = s.json("GET", "/v1/maps/fleet/closures?min_support=0", &Value::Null);
    assert_eq!((st, c["registered"].as_u64(), c["closures"].as_array().unwrap().len()), (200, Some(1), 1), "{c}");
    for radius in ["119.9", "50"] {
        let (st, c) = s.json("GET", &format!("/v1/maps/fleet/closures?min_support=0&radius_m={radius}"), &Value::Null);
        assert_eq!((st, c["registered"].as_u64(), c["closures"].as_array().unwrap().len()), (200, Some(0), 0), "{c}");
    }
    let (_, c) = s.json("GET", "/v1/maps/fleet/closures?min_support=0&radius_m=120.1", &Value::Null);
    assert_eq!(c["registered"].as_u64(), Some(1), "{c}");
    for bad in ["0", "-3", "nan"] {
        let (st, e) = s.json("GET", &format!("/v1/maps/fleet/closures?radius_m={bad}"), &Value::Null);
        assert_eq!(st, 400, "{bad}: {e}");
        assert!(e.to_string().contains("radius_m"), "{e}");
    }
    // the CLI, over gRPC
    let url = s.grpc_url();
    let cli = |extra: &[&str]| closures_cli(&url, "fleet", &[&["--min-support", "0"], extra].concat());
    assert_eq!(cli(&[])["registered"], 1);
    assert_eq!(cli(&["--radius-m", "50"])["registered"], 0);
    let err = fails(overlapd().args(["closures", "--server", &s.grpc_url(), "--map", "fleet", "--radius-m", "0"]));
    assert!(err.contains("radius_m"), "{err}");
    s.stop();
}

/// A closure within one drive must agree with the drive's own motion: a spot seen again by the
/// same drive whose stored poses put the two places 100 m apart (a repeated street) registers,
/// and is left out unless `max_drift` allows 100 m of drift over the 100 m driven.
#[test]
fn a_closure_within_a_drive_that_its_own_motion_contradicts_is_left_out() {
    let _ = golden_dir();
    let tmp = common::tempdir();
    let s = Server::start(&tmp.path().join("data"), &[]);
    let mut far = common::identity();
    far[3] = 100.0;
    fleet_of_clouds(&s, &[("a", 0, "000000", common::identity()), ("a", 60, "000001", far)]);
    let q = "/v1/maps/fleet/closures?min_support=0";
    let (st, c) = s.json("GET", q, &Value::Null);
    assert_eq!(st, 200, "{c}");
    let listed = |c: &Value| c["closures"].as_array().unwrap().len();
    assert_eq!((c["registered"].as_u64(), c["inconsistent"].as_u64(), listed(&c)), (Some(1), Some(1), 0), "{c}");
    // 1 m + 0.95 x 100 m is short of the 99.3 m the loop is off, 1 m + 1.0 x 100 m is not; inf does
    // not check
    let (_, c) = s.json("GET", &format!("{q}&max_drift=0.95"), &Value::Null);
    assert_eq!((c["inconsistent"].as_u64(), listed(&c)), (Some(1), 0), "{c}");
    for drift in ["1.0", "inf"] {
        let (st, c) = s.json("GET", &format!("{q}&max_drift={drift}"), &Value::Null);
        assert_eq!((st, c["inconsistent"].as_u64(), listed(&c)), (200, Some(0), 1), "{drift}: {c}");
    }
    for bad in ["-0.1", "nan"] {
        let (st, e) = s.json("GET", &format!("{q}&max_drift={bad}"), &Value::Null);
        assert_eq!(st, 400, "{bad}: {e}");
        assert!(e.to_string().contains("max_drift"), "{e}");
    }
    // the CLI, over gRPC
    let url = s.grpc_url();
    let cli = |extra: &[&str]| closures_cli(&url, "fleet", &[&["--min-support", "0"], extra].concat());
    assert_eq!((cli(&[])["inconsistent"].as_u64(), listed(&cli(&[]))), (Some(1), 0));
    assert_eq!(listed(&cli(&["--max-drift", "inf"])), 1);
    s.stop();
}

/// `after` lists only the closures of places stored after a place id: those of a map's newest
/// drive, the same closures with the same support as the whole map's answer gives them, and
/// nothing once no place is newer.
#[test]
fn closures_after_a_place_are_those_the_newer_drives_add() {
    let _ = golden_dir();
    let tmp = common::tempdir();
    let s = Server::start(&tmp.path().join("data"), &[]);
    let (st, _) = s.json("POST", "/v1/maps", &json!({"name": "loop", "fingerprint": "onboard"}));
    assert_eq!(st, 201);
    // three drives past the same spot, 12 places each, interleaved on one arc of descriptors so
    // that each place's nearest are of every drive (frame 0 at 1 m voxels, every pose the identity)
    let cloud = small_cloud();
    let mut ids = Vec::new();
    for (s_i, session) in ["a", "b", "c"].into_iter().enumerate() {
        let e: Vec<Value> = (0..12)
            .map(|i| {
                let d = on_arc(0.004 * (3 * i + s_i) as f32);
                json!({"session": session, "sequence": i, "pose": common::identity(), "descriptor": d, "cloud": cloud})
            })
            .collect();
        let (st, r) = s.json("POST", "/v1/maps/loop/descriptors", &json!({"fingerprint": "onboard", "entries": e}));
        assert_eq!(st, 201, "{r}");
        ids.push(r["place_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect::<Vec<_>>());
    }
    let (last_b, last) = (*ids[1].iter().max().unwrap(), *ids[2].iter().max().unwrap());
    let q = "/v1/maps/loop/closures?k=4&min_gap=2";
    let (st, all) = s.json("GET", q, &Value::Null);
    assert_eq!(st, 200, "{all}");
    assert_eq!(
        (all["places"].as_u64(), all["searched"].as_u64(), all["last_place"].as_u64()),
        (Some(36), Some(36), Some(last))
    );
    let key = |c: &Value| (c["from"].as_u64().unwrap(), c["to"].as_u64().unwrap(), c["support"].as_u64().unwrap());
    let whole: Vec<_> = all["closures"].as_array().unwrap().iter().map(key).collect();
    // drive c's closures, onto drives a and b; drive b's onto a are left out
    let newer: Vec<_> = whole.iter().copied().filter(|c| c.1 > last_b).collect();
    assert!(newer.len() >= 24 && newer.len() < whole.len(), "{whole:?}");
    assert!(newer.iter().any(|c| c.0 < ids[1][0]) && newer.iter().any(|c| c.0 > ids[0][11]), "{newer:?}");
    assert!(newer.iter().all(|c| c.2 > 0), "{newer:?}");
    let (st, b) = s.json("GET", &format!("{q}&after={last_b}"), &Value::Null);
    assert_eq!(st, 200, "{b}");
    assert_eq!(
        (b["places"].as_u64(), b["searched"].as_u64(), b["last_place"].as_u64()),
        (Some(36), Some(12), Some(last))
    );
    let got: Vec<_> = b["closures"].as_array().unwrap().iter().map(key).collect();
    assert_eq!(got, newer, "drive c's closures, with the support they have in the whole answer");
    assert!(b["registered"].as_u64() < all["registered"].as_u64(), "{b}");
    let (st, none) = s.json("GET", &format!("{q}&after={last}"), &Value::Null);
    assert_eq!(st, 200, "{none}");
    assert_eq!(
        (none["searched"].as_u64(), none["registered"].as_u64(), none["closures"].as_array().map(Vec::len)),
        (Some(0), Some(0), Some(0))
    );
    let (st, e) = s.json("GET", &format!("{q}&after=-1"), &Value::Null);
    assert_eq!(st, 400, "{e}");
    // both parameters and the answer's new counts are in the OpenAPI document
    let (_, api) = s.json("GET", "/openapi.json", &Value::Null);
    let params: Vec<&str> = api["paths"]["/v1/maps/{map}/closures"]["get"]["parameters"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p["name"].as_str())
        .collect();
    assert!(params.contains(&"after") && params.contains(&"max_drift"), "{params:?}");
    let out = &api["components"]["schemas"]["ClosuresOut"]["properties"];
    assert!(["searched", "last_place", "inconsistent"].iter().all(|f| out[f].is_object()), "{out}");
    // the CLI, over gRPC
    let url = s.grpc_url();
    let cli = |extra: &[&str]| closures_cli(&url, "loop", &[&["--k", "4", "--min-gap", "2"], extra].concat());
    let j = cli(&["--after", &last_b.to_string()]);
    assert_eq!(j["closures"].as_array().unwrap().iter().map(key).collect::<Vec<_>>(), newer);
    assert_eq!((j["searched"].as_u64(), j["last_place"].as_u64()), (Some(12), Some(last)));
    assert_eq!(cli(&[])["closures"].as_array().unwrap().len(), whole.len());
    s.stop();
}

/// A closures answer is bounded apart from `--max-message-mib` (which bounds what clients send): a
/// map whose closures encode to more than the 1 MiB the server accepts still gets them, over gRPC
/// and through the CLI.
#[test]
fn a_closures_answer_larger_than_the_request_limit_is_sent() {
    let _ = golden_dir();
    let tmp = common::tempdir();
    let s = Server::start(&tmp.path().join("data"), &["--max-message-mib", "1"]);
    let (st, _) = s.json("POST", "/v1/maps", &json!({"name": "loop", "fingerprint": "onboard"}));
    assert_eq!(st, 201);
    // one drive past the same spot 120 times (frame 0, at 1 m voxels, every pose the identity);
    // its descriptors lie on an arc, so each place's nearest are its neighbours in the drive
    let cloud = small_cloud();
    for batch in 0..12 {
        let e: Vec<Value> = (0..10)
            .map(|j| {
                let i = batch * 10 + j;
                let d = on_arc(0.004 * i as f32);
                json!({"session": "a", "sequence": i, "pose": common::identity(), "descriptor": d, "cloud": cloud})
            })
            .collect();
        let (st, r) = s.json("POST", "/v1/maps/loop/descriptors", &json!({"fingerprint": "onboard", "entries": e}));
        assert_eq!(st, 201, "{r}");
    }
    let rt = tokio::runtime::Runtime::new().unwrap();
    let r = rt.block_on(async {
        let mut places = overlapd::api::pb::places_client::PlacesClient::connect(s.grpc_url())
            .await
            .unwrap()
            .max_decoding_message_size(64 << 20);
        let q = overlapd::api::pb::ClosuresRequest {
            map: "loop".into(),
            k: Some(40),
            min_gap: Some(0),
            ..Default::default()
        };
        places.closures(q).await.unwrap().into_inner()
    });
    let len = prost::Message::encoded_len(&r);
    assert!(
        len > 1 << 20,
        "the answer ({len} bytes, {} closures) should pass the 1 MiB request limit",
        r.closures.len()
    );
    assert!(
        r.closures.iter().all(|c| c.relative_pose[3].abs() < 0.01 && c.fitness > 0.99),
        "the same cloud everywhere"
    );
    let j = closures_cli(&s.grpc_url(), "loop", &["--k", "40", "--min-gap", "0"]);
    assert_eq!(j["closures"].as_array().unwrap().len(), r.closures.len());
    s.stop();
}

#[test]
fn eval_pose_scores_a_small_city_and_gives_another_city_no_verified_answer() {
    let tmp = common::tempdir();
    let (s1, s2, other) = (tmp.path().join("s1"), tmp.path().join("s2"), tmp.path().join("other"));
    simulate("7", "1", "60", &s1);
    simulate("7", "2", "60", &s2);
    simulate("3", "1", "25", &other);
    let out = tmp.path().join("report");
    let printed = run(overlapd()
        .arg("eval")
        .arg(&s1)
        .arg("--query-seq")
        .arg(&s2)
        .args(["--weights", "random:7", "--distance-threshold", "10", "--pose", "--pose-candidates", "10"])
        .arg("--foreign-seq")
        .arg(&other)
        .arg("--out")
        .arg(&out));
    assert!(printed.contains("pose: localized") && printed.contains("another city: 0 verified"), "{printed}");
    let r: Value = serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let p = &r["pose"];
    // every 5th scan of session 2: 12 queries, those within 5 m of a session-1 place eligible
    assert_eq!(p["queries"], 12, "{p}");
    assert!(p["eligible"].as_u64().unwrap() >= 3, "{p}");
    assert_eq!(p["foreign_queries"], 5);
    assert_eq!(p["foreign_verified"], 0, "no verified answer in another city: {p}");
    assert_eq!(p["wrong_verified"], 0, "{p}");
    assert!(p["localized"].as_u64().unwrap() >= 1, "{p}");
    let t = p["translation_error_m"].as_array().unwrap();
    assert!(t[0].as_f64().unwrap() < 0.1, "median error {t:?}");
    assert_eq!(p["protocol"]["localized_m"], 0.5);
    for f in ["poses.csv", "registrations.csv"] {
        let text = std::fs::read_to_string(out.join(f)).unwrap();
        assert!(text.lines().count() > 12, "{f}: {text}");
    }
    // --pose needs the query drives
    let e = fails(overlapd().arg("eval").arg(&s1).args(["--weights", "random:7", "--pose"]));
    assert!(e.contains("--query-seq"), "{e}");
}
