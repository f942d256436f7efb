//! Many nodes on one PostgreSQL place store: real `overlapd serve` processes on a throw-away
//! PostgreSQL cluster (tests/common/pg.rs), with kill -9 of a node and a database restart in the
//! middle of ingest. Every acknowledged place must be present once, with its exact descriptor,
//! on every node.

mod common;
use common::server::{Backend, Server};
use common::*;
use overlapd::api::pb;
use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

const FP: &str = "weights=test variant=kitti64 sensor=kitti64 max_range=80 png8=on";

fn null() -> Value {
    Value::Null
}

/// Two nodes started together on one fresh database.
fn two_nodes(b: &Backend) -> (Server, Server) {
    std::thread::scope(|sc| {
        let a = sc.spawn(|| Server::on(b, &[]));
        let c = sc.spawn(|| Server::on(b, &[]));
        (a.join().unwrap(), c.join().unwrap())
    })
}

fn entry(seq: u64) -> Value {
    json!({"session": "drive", "sequence": seq, "pose": identity(), "descriptor": unit(seq + 1)})
}

fn add(s: &Server, map: &str, seqs: impl Iterator<Item = u64>) -> (u16, Value) {
    let entries: Vec<Value> = seqs.map(entry).collect();
    s.json("POST", &format!("/v1/maps/{map}/descriptors"), &json!({"fingerprint": FP, "entries": entries}))
}

/// Polls `f` until it holds; returns the seconds it took, or panics after `limit`.
fn within(limit: Duration, what: &str, mut f: impl FnMut() -> bool) -> f64 {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(5));
    }
    t.elapsed().as_secs_f64()
}

fn top1(s: &Server, map: &str, d: &[f32]) -> Option<u64> {
    let (st, r) = s.json("POST", &format!("/v1/maps/{map}/localize"), &json!({"descriptor": d, "k": 1}));
    (st == 200).then(|| r["candidates"][0]["place_id"].as_u64()).flatten()
}

fn places_in(s: &Server, map: &str) -> u64 {
    s.json("GET", &format!("/v1/maps/{map}"), &null()).1["places"].as_u64().unwrap_or(0)
}

/// Every place of `map` as a node lists it: id -> (sequence, descriptor).
fn stored(s: &Server, map: &str) -> BTreeMap<u64, (u64, Vec<f32>)> {
    let mut out = BTreeMap::new();
    let mut cursor = 0;
    loop {
        let (st, page) = s.json("GET", &format!("/v1/maps/{map}/places?limit=1000&cursor={cursor}"), &null());
        assert_eq!(st, 200, "{page}");
        for p in page["places"].as_array().unwrap() {
            let id = p["id"].as_u64().unwrap();
            let (st, full) = s.json("GET", &format!("/v1/places/{id}?include=descriptor"), &null());
            assert_eq!(st, 200, "{full}");
            let d = full["descriptor"]
                .as_array()
                .unwrap_or_else(|| panic!("place {id}: no descriptor in {full}"))
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect();
            out.insert(id, (full["sequence"].as_u64().unwrap(), d));
        }
        cursor = page["next_cursor"].as_u64().unwrap();
        if cursor == 0 {
            return out;
        }
    }
}

/// Each stored place once per sequence, with the exact descriptor it was sent with.
fn assert_exact(all: &BTreeMap<u64, (u64, Vec<f32>)>) {
    let mut seen = BTreeSet::new();
    for (id, (seq, d)) in all {
        assert!(seen.insert(*seq), "sequence {seq} stored twice (place {id})");
        assert_eq!(d, &unit(seq + 1), "place {id} (sequence {seq}) has another descriptor than it was sent with");
    }
}

#[test]
fn two_nodes_see_each_others_writes_within_a_second() {
    let b = Backend::postgres();
    let pg = b.pg().unwrap();
    let (a, c) = two_nodes(&b);
    // one row per migration: applied once, not once per node
    assert_eq!(
        pg.sql("SELECT count(*) FROM overlapd_schema"),
        overlapd::store::postgres::SCHEMA_VERSION.to_string(),
        "two nodes starting together migrate once"
    );
    let (st, m) = a.json("POST", "/v1/maps", &json!({"name": "m", "fingerprint": FP}));
    assert_eq!(st, 201, "{m}");
    within(Duration::from_secs(1), "map created on A visible on B", || c.json("GET", "/v1/maps/m", &null()).0 == 200);
    // places acknowledged by A are localized by B within 1 s (and by A at once)
    let mut lags = Vec::new();
    for round in 0..10u64 {
        let seqs = round * 20..round * 20 + 20;
        let (st, r) = add(&a, "m", seqs.clone());
        assert_eq!(st, 201, "{r}");
        let ids: Vec<u64> = r["place_ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let last = seqs.end - 1;
        assert_eq!(top1(&a, "m", &unit(last + 1)), Some(*ids.last().unwrap()), "a node reads its own writes");
        lags.push(within(Duration::from_secs(1), "A's places localized by B", || {
            top1(&c, "m", &unit(last + 1)) == Some(*ids.last().unwrap())
        }));
    }
    lags.sort_by(f64::total_cmp);
    eprintln!("catch-up lag A -> B: median {:.1} ms, max {:.1} ms", lags[5] * 1e3, lags[9] * 1e3);
    assert_eq!(places_in(&c, "m"), 200);
    // a delete through B leaves A's index within 1 s
    let victim = top1(&a, "m", &unit(8)).unwrap();
    let (st, _) = c.http("DELETE", &format!("/v1/places/{victim}"), "text/plain", b"");
    assert_eq!(st, 204);
    within(Duration::from_secs(1), "deleted place gone from A", || top1(&a, "m", &unit(8)) != Some(victim));
    assert_eq!(places_in(&a, "m"), 199);
    // the database enforces map names: the same map created on both nodes at once exists once
    let (r1, r2) = std::thread::scope(|sc| {
        let x = sc.spawn(|| a.json("POST", "/v1/maps", &json!({"name": "dup", "fingerprint": FP})));
        let y = sc.spawn(|| c.json("POST", "/v1/maps", &json!({"name": "dup", "fingerprint": FP})));
        (x.join().unwrap(), y.join().unwrap())
    });
    let mut codes = vec![r1.0, r2.0];
    codes.sort();
    assert_eq!(codes, vec![201, 409], "{r1:?} {r2:?}");
    let loser = if r1.0 == 409 { r1.1 } else { r2.1 };
    assert_eq!(loser["error"]["code"], "already_exists", "{loser}");
    // a map deleted through A is gone from B
    let (st, r) = a.json("DELETE", "/v1/maps/m", &null());
    assert_eq!((st, r["places_deleted"].as_u64()), (200, Some(199)));
    within(Duration::from_secs(1), "deleted map gone from B", || c.json("GET", "/v1/maps/m", &null()).0 == 404);
    let (st, r) = c.json("POST", "/v1/maps/m/localize", &json!({"descriptor": unit(3)}));
    assert_eq!(st, 404, "{r}");
    a.stop();
    c.stop();
}

#[test]
fn concurrent_ingest_of_one_drive_through_both_nodes_stores_each_scan_once() {
    let b = Backend::postgres();
    let (a, c) = two_nodes(&b);
    let (st, _) = a.json("POST", "/v1/maps", &json!({"name": "m", "fingerprint": FP}));
    assert_eq!(st, 201);
    within(Duration::from_secs(1), "map on B", || c.json("GET", "/v1/maps/m", &null()).0 == 200);
    // the same 600 scans, A in order and B in reverse, in batches of 30
    let batches: Vec<std::ops::Range<u64>> = (0..20).map(|i| i * 30..i * 30 + 30).collect();
    let (ra, rc) = std::thread::scope(|sc| {
        let x = sc.spawn(|| batches.iter().map(|r| add(&a, "m", r.clone())).collect::<Vec<_>>());
        let y = sc.spawn(|| batches.iter().rev().map(|r| add(&c, "m", r.clone())).collect::<Vec<_>>());
        (x.join().unwrap(), y.join().unwrap())
    });
    let mut new = 0;
    let mut skipped = 0;
    for (st, r) in ra.iter().chain(&rc) {
        assert_eq!(*st, 201, "{r}");
        new += r["place_ids"].as_array().unwrap().len();
        skipped += r["skipped"].as_u64().unwrap() as usize;
    }
    assert_eq!((new, skipped), (600, 600), "each scan stored by exactly one node, skipped by the other");
    let pg = b.pg().unwrap();
    assert_eq!(pg.sql("SELECT count(*), count(DISTINCT (session, sequence)) FROM places"), "600|600");
    within(Duration::from_secs(1), "both nodes hold 600", || places_in(&a, "m") == 600 && places_in(&c, "m") == 600);
    let all = stored(&c, "m");
    assert_eq!(all.len(), 600);
    assert_exact(&all);
    // both indexes answer with the same place
    for seq in [0u64, 299, 599] {
        assert_eq!(top1(&a, "m", &unit(seq + 1)), top1(&c, "m", &unit(seq + 1)));
    }
    a.stop();
    c.stop();
}

#[test]
fn kill9_of_a_node_mid_ingest_loses_nothing_it_acknowledged() {
    let b = Backend::postgres();
    let (a, c) = two_nodes(&b);
    let (st, _) = a.json("POST", "/v1/maps", &json!({"name": "m", "fingerprint": FP}));
    assert_eq!(st, 201);
    // a client ingests through A in batches until A dies
    let (tx, rx) = std::sync::mpsc::channel::<usize>();
    let http = a.http.clone();
    let client = std::thread::spawn(move || {
        let mut acked: BTreeMap<u64, u64> = BTreeMap::new();
        for batch in 0..1000u64 {
            let entries: Vec<Value> = (batch * 25..batch * 25 + 25).map(entry).collect();
            let body = json!({"fingerprint": FP, "entries": entries}).to_string();
            let Some((st, r)) = post_raw(&http, "/v1/maps/m/descriptors", &body) else { break };
            if st != 201 {
                break;
            }
            let r: Value = serde_json::from_str(&r).unwrap();
            for (i, id) in r["place_ids"].as_array().unwrap().iter().enumerate() {
                acked.insert(id.as_u64().unwrap(), batch * 25 + i as u64);
            }
            let _ = tx.send(acked.len());
        }
        acked
    });
    // kill -9 once a few hundred places are acknowledged
    while rx.recv_timeout(Duration::from_secs(30)).expect("ingest stalled") < 300 {}
    a.kill9();
    let acked = client.join().unwrap();
    assert!(acked.len() >= 300);
    // B holds every acknowledged place (and perhaps the batch in flight), each once and exact
    std::thread::sleep(Duration::from_millis(500));
    let all = stored(&c, "m");
    for (id, seq) in &acked {
        assert_eq!(all.get(id).map(|p| p.0), Some(*seq), "acknowledged place {id} (sequence {seq}) lost");
    }
    assert!(all.len() - acked.len() <= 25, "at most the batch in flight is stored unacknowledged");
    assert_exact(&all);
    assert_eq!(places_in(&c, "m") as usize, all.len(), "B's index agrees with the database");
    // A restarts on the same database and agrees
    let a = Server::on(&b, &[]);
    assert_eq!(places_in(&a, "m") as usize, all.len());
    a.stop();
    c.stop();
}

/// One POST over plain HTTP; None when the connection fails (the server is gone).
fn post_raw(addr: &str, path: &str, body: &str) -> Option<(u16, String)> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    write!(
        s,
        "POST {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )
    .ok()?;
    let mut resp = String::new();
    s.read_to_string(&mut resp).ok()?;
    let (head, rest) = resp.split_once("\r\n\r\n")?;
    let status = head.split_whitespace().nth(1)?.parse().ok()?;
    Some((status, rest.to_string()))
}

#[test]
fn database_restart_mid_ingest_fails_retryably_and_the_nodes_catch_up() {
    let b = Backend::postgres();
    let pg = b.pg().unwrap();
    let (a, c) = two_nodes(&b);
    let (st, _) = a.json("POST", "/v1/maps", &json!({"name": "m", "fingerprint": FP}));
    assert_eq!(st, 201);
    const BATCHES: u64 = 60;
    let (tx, rx) = std::sync::mpsc::channel::<u64>();
    let http = a.http.clone();
    // the client retries a batch on 503 "unavailable", as the error says it may
    let client = std::thread::spawn(move || {
        let (mut acked, mut unavailable) = (0usize, 0usize);
        for batch in 0..BATCHES {
            let entries: Vec<Value> = (batch * 20..batch * 20 + 20).map(entry).collect();
            let body = json!({"fingerprint": FP, "entries": entries}).to_string();
            let t = Instant::now();
            loop {
                let (st, r) = post_raw(&http, "/v1/maps/m/descriptors", &body).expect("node A answers");
                if st == 201 {
                    acked += serde_json::from_str::<Value>(&r).unwrap()["place_ids"].as_array().unwrap().len();
                    break;
                }
                let r: Value = serde_json::from_str(&r).unwrap();
                assert_eq!((st, r["error"]["code"].as_str()), (503, Some("unavailable")), "{r}");
                unavailable += 1;
                assert!(t.elapsed() < Duration::from_secs(60), "the database never came back");
                std::thread::sleep(Duration::from_millis(100));
            }
            let _ = tx.send(batch);
            std::thread::sleep(Duration::from_millis(20));
        }
        (acked, unavailable)
    });
    while rx.recv_timeout(Duration::from_secs(30)).expect("ingest stalled") < 5 {}
    pg.stop("immediate");
    // while it is down: /readyz says so, gRPC says UNAVAILABLE, descriptor search still answers
    let (st, r) = c.json("GET", "/readyz", &null());
    assert_eq!((st, &r["ready"]), (503, &json!(false)), "{r}");
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut places = pb::places_client::PlacesClient::connect(c.grpc_url()).await.unwrap();
        let e = places
            .add_descriptors(pb::AddDescriptorsRequest {
                map: "m".into(),
                fingerprint: FP.into(),
                entries: vec![pb::DescriptorEntry {
                    meta: Some(pb::PlaceMeta {
                        session: "grpc".into(),
                        sequence: 1,
                        pose: identity(),
                        ..Default::default()
                    }),
                    descriptor: unit(1),
                    ..Default::default()
                }],
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unavailable, "{e:?}");
        assert!(e.message().contains("retry"), "{}", e.message());
    });
    assert!(top1(&c, "m", &unit(1)).is_some(), "the in-memory index keeps answering");
    std::thread::sleep(Duration::from_millis(1500));
    pg.start_again();
    let (acked, unavailable) = client.join().unwrap();
    assert!(unavailable >= 1, "the client saw the outage");
    // every scan stored once, exact; both nodes caught up by themselves
    assert_eq!(pg.sql("SELECT count(*), count(DISTINCT sequence) FROM places"), "1200|1200");
    assert!(acked <= 1200);
    within(Duration::from_secs(3), "both nodes caught up", || places_in(&a, "m") == 1200 && places_in(&c, "m") == 1200);
    for s in [&a, &c] {
        let (st, r) = s.json("GET", "/readyz", &null());
        assert_eq!(st, 200, "{r}");
    }
    assert_exact(&stored(&a, "m"));
    a.stop();
    c.stop();
}

#[test]
fn a_database_from_a_newer_overlapd_is_refused_and_a_bad_store_url_named() {
    let b = Backend::postgres();
    let pg = b.pg().unwrap();
    // the store named in the config file, as `store = "postgres://..."`
    let config = b.scratch().join("overlapd.toml");
    std::fs::write(&config, format!("store = \"{}\"\n", pg.url())).unwrap();
    let s = Server::with_args(&["--config".to_string(), config.display().to_string()]);
    let (st, r) = s.json("GET", "/readyz", &null());
    assert_eq!(st, 200, "{r}");
    assert!(r["store"].as_str().unwrap().starts_with("postgres overlapd@127.0.0.1"), "{r}");
    s.stop();
    pg.sql("INSERT INTO overlapd_schema (version, description, applied_ms) VALUES (99, 'from the future', 0)");
    let out = overlapd()
        .args(["serve", "--grpc-listen", "127.0.0.1:0", "--http-listen", "127.0.0.1:0", "--store", &pg.url()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("newer overlapd") && err.contains("schema 99"), "{err}");
    let out = overlapd()
        .args(["serve", "--grpc-listen", "127.0.0.1:0", "--http-listen", "127.0.0.1:0"])
        .args(["--store", "mysql://root:hunter2@db/x"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("postgres://") && !err.contains("hunter2"), "{err}");
}
