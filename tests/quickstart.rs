//! The README's quick start as a user runs it: two simulated drives through one city, a server
//! with no flag naming weights (the shipped model), the first drive ingested, scans of the second
//! localized: the right place comes back, and with `--pose` a verified pose where the scan was;
//! then the second drive too, and the loop closures between the two where their poses put them.

use crate::common;
use common::server::Server;
use common::*;
use overlapd::eval::dataset::{planar_distance, PoseFrame, Sequence};

#[test]
fn the_quick_start_localizes_scans_of_another_drive_with_the_shipped_model() {
    let tmp = common::tempdir();
    let (d1, d2) = (tmp.path().join("drive1"), tmp.path().join("drive2"));
    for (dir, session) in [(&d1, "1"), (&d2, "2")] {
        run(overlapd()
            .args(["simulate", "--seed", "7", "--session", session, "--frames", "150", "--step", "2", "--out"])
            .arg(dir));
    }
    let s = Server::exactly(&["--data-dir".into(), tmp.path().join("data").display().to_string()]);
    let said =
        run(overlapd().args(["ingest", "--server", &s.grpc_url(), "--map", "city7", "--session", "drive1"]).arg(&d1));
    assert!(said.contains("stored 150 places"), "{said}");
    let (_, map) = s.json("GET", "/v1/maps/city7", &serde_json::json!(null));
    assert!(map["fingerprint"].as_str().is_some(), "{map}");

    let db = Sequence::open(&d1, PoseFrame::Absolute, None).unwrap();
    let q = Sequence::open(&d2, PoseFrame::Absolute, None).unwrap();
    // the second drive's scans within 2 m of a stored place (it follows the first for a while)
    let near: Vec<usize> = (0..q.frames.len())
        .step_by(5)
        .filter(|&i| db.frames.iter().any(|f| planar_distance(f.position(), q.frames[i].position()) < 2.0))
        .collect();
    assert!(near.len() >= 8, "the drives meet: {near:?}");
    let mut right = 0;
    for &i in &near {
        let out = run(overlapd()
            .args(["localize", "--server", &s.grpc_url(), "--map", "city7", "--k", "3", "--json"])
            .arg(&q.frames[i].path));
        let j: serde_json::Value = serde_json::from_str(&out).unwrap();
        let top = j["candidates"][0]["sequence"].as_u64().unwrap() as usize;
        if planar_distance(db.frames[top].position(), q.frames[i].position()) < 10.0 {
            right += 1;
        }
    }
    assert!(right * 10 >= near.len() * 8, "{right} of {} queries found their place", near.len());

    // where am I: the pose of one such scan, verified, where the simulation put it
    let i = near[near.len() / 2];
    let out = run(overlapd()
        .args(["localize", "--server", &s.grpc_url(), "--map", "city7", "--pose", "--json"])
        .arg(&q.frames[i].path));
    let j: serde_json::Value = serde_json::from_str(&out).unwrap();
    let e = &j["estimate"];
    assert_eq!(e["verified"], true, "{j}");
    let pose: Vec<f64> = e["pose"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let truth = q.frames[i].position();
    let off = ((pose[3] - truth[0]).powi(2) + (pose[7] - truth[1]).powi(2) + (pose[11] - truth[2]).powi(2)).sqrt();
    assert!(off < 0.5, "the estimate is {off} m from where the scan was taken: {e}");

    // the second drive into the same map, then the loop closures between the two: where the
    // drives share streets, runs of closures that agree with each other, each where the two
    // drives' poses put it
    let said =
        run(overlapd().args(["ingest", "--server", &s.grpc_url(), "--map", "city7", "--session", "drive2"]).arg(&d2));
    assert!(said.contains("stored 150 places"), "{said}");
    let out = run(overlapd().args(["closures", "--server", &s.grpc_url(), "--map", "city7"]));
    let j: serde_json::Value = serde_json::from_str(&out).unwrap();
    let closures = j["closures"].as_array().unwrap();
    let pose_of = |id: u64| {
        let (st, p) = s.json("GET", &format!("/v1/places/{id}"), &serde_json::json!(null));
        assert_eq!(st, 200, "{p}");
        let v: Vec<f64> = p["pose"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        (p["session"].as_str().unwrap().to_string(), overlapd::pose::se3::from_rows(&v.try_into().unwrap()))
    };
    let mut between = 0;
    for c in closures {
        let ((sa, a), (sb, b)) = (pose_of(c["from"].as_u64().unwrap()), pose_of(c["to"].as_u64().unwrap()));
        between += (sa != sb) as usize;
        let rel: Vec<f64> = c["relative_pose"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let (t, r) =
            overlapd::pose::se3::errors(&(a.inverse() * b), &overlapd::pose::se3::from_rows(&rel.try_into().unwrap()));
        assert!(t < 0.5 && r < 1.0, "a closure {t} m and {r} degrees off: {c}");
        assert!(c["support"].as_u64().unwrap() >= 1, "{c}");
    }
    assert!(between >= 8, "{between} closures between the drives of {}: {}", closures.len(), j["registered"]);
    s.stop();
}
