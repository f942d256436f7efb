//! REST errors in-process (`Router::oneshot`, no socket): every refusal is the JSON error format
//! with a code from the error, axum's own rejections included (bad path and query values,
//! unknown parameters, 405, 413), and names stay short in messages.

use axum::body::Body;
use axum::http::{Request, StatusCode};
use overlapd::api::rest::{app, AppState};
use overlapd::engine::{Engine, EngineConfig};
use overlapd::scan::DecodeLimits;
use overlapd::store::StoreSpec;
use serde_json::{json, Value};
use std::time::Duration;
use tower::ServiceExt;

async fn call(router: &axum::Router, method: &str, uri: &str, ctype: &str, body: Vec<u8>) -> (StatusCode, Value) {
    let req = Request::builder().method(method).uri(uri).header("content-type", ctype).body(Body::from(body)).unwrap();
    let resp = router.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let bytes = axum::body::to_bytes(resp.into_body(), 1 << 20).await.unwrap();
    (status, serde_json::from_slice(&bytes).unwrap_or_else(|_| Value::String(String::from_utf8_lossy(&bytes).into())))
}

/// The REST router over a fresh sled store without a model, with a 64 KiB body limit.
async fn router(dir: &std::path::Path) -> axum::Router {
    let engine = Engine::open(EngineConfig {
        store: StoreSpec::Sled(dir.join("data")),
        model: None,
        queue_capacity: 4,
        limits: DecodeLimits::default(),
        inflight_bytes: 1 << 20,
        stream_idle: Duration::from_secs(30),
        max_streams: 4,
        search_threads: 1,
        pose: overlapd::pose::PoseParams::default(),
        pose_candidates: 5,
        geometry_cache: 16,
    })
    .await
    .unwrap();
    let metrics = std::sync::Arc::new(overlapd::api::metrics::Metrics::new(&engine));
    app(AppState { engine, metrics, body_limit: 1 << 16 })
}

fn unit(i: usize) -> Vec<f32> {
    let mut v = vec![0.0f32; 256];
    v[i] = 1.0;
    v
}

/// (method, uri, content type, body, status, code, a piece of the message)
type Case = (&'static str, String, &'static str, Vec<u8>, StatusCode, &'static str, &'static str);

#[test]
fn rest_errors_are_json_with_the_error_code() {
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let r = router(dir.path()).await;
        let j = |v: Value| v.to_string().into_bytes();
        let (st, _) = call(&r, "POST", "/v1/maps", "application/json", j(json!({"name": "m", "fingerprint": "fp"}))).await;
        assert_eq!(st, StatusCode::CREATED);
        let entries = json!({"fingerprint": "fp", "entries": [{"pose": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1], "descriptor": unit(3)}]});
        let (st, _) = call(&r, "POST", "/v1/maps/m/descriptors", "application/json", j(entries)).await;
        assert_eq!(st, StatusCode::CREATED);
        let long = "x".repeat(20_000);
        let big = vec![0u8; 1 << 17];
        let cases: Vec<Case> = vec![
            ("GET", "/v1/places/abc".into(), "text/plain", vec![], StatusCode::BAD_REQUEST, "invalid_argument", "path"),
            ("GET", "/v1/maps/m/places?limit=abc".into(), "text/plain", vec![], StatusCode::BAD_REQUEST, "invalid_argument", "limit"),
            ("GET", "/v1/maps/m/places?bogus=1".into(), "text/plain", vec![], StatusCode::BAD_REQUEST, "invalid_argument", "unknown field `bogus`"),
            ("GET", "/v1/places/1?include=descriptor&x=1".into(), "text/plain", vec![], StatusCode::BAD_REQUEST, "invalid_argument", "unknown field `x`"),
            ("POST", "/v1/maps/m/localize?radius=5".into(), "application/octet-stream", vec![0; 32], StatusCode::BAD_REQUEST, "invalid_argument", "unknown field `radius`"),
            ("POST", "/v1/maps/m/localize?k=3".into(), "application/json", j(json!({"descriptor": unit(3)})), StatusCode::BAD_REQUEST, "invalid_argument", "in the body"),
            ("POST", "/v1/maps/m/localize?x=NaN&y=0&radius_m=5".into(), "application/octet-stream", vec![0; 32], StatusCode::BAD_REQUEST, "invalid_argument", "x and y must be finite"),
            ("PUT", "/v1/maps".into(), "application/json", vec![], StatusCode::METHOD_NOT_ALLOWED, "method_not_allowed", "method"),
            ("POST", "/v1/maps/m/scans?pose=1".into(), "application/octet-stream", big, StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large", "limit"),
            ("POST", "/v1/maps".into(), "application/json", j(json!({"name": "m", "fingerprint": "fp"})), StatusCode::CONFLICT, "already_exists", "map m already exists"),
            ("POST", "/v1/maps/m/localize".into(), "application/json", j(json!({"descriptor": vec![0.125f32; 256]})), StatusCode::BAD_REQUEST, "invalid_argument", "L2 norm 2.0000"),
            ("POST", "/v1/maps/m/localize".into(), "application/json", j(json!({"descriptor": unit(3), "k": 0})), StatusCode::BAD_REQUEST, "invalid_argument", "k"),
            ("GET", format!("/v1/maps/{long}"), "text/plain", vec![], StatusCode::NOT_FOUND, "not_found", "(20000 bytes)"),
            ("GET", "/v1/nothing".into(), "text/plain", vec![], StatusCode::NOT_FOUND, "not_found", "no such route"),
        ];
        for (method, uri, ctype, body, want, code, msg) in cases {
            let (st, v) = call(&r, method, &uri, ctype, body).await;
            let shown = &uri[..uri.len().min(60)];
            assert_eq!(st, want, "{method} {shown}: {v}");
            assert_eq!(v["error"]["code"], code, "{method} {shown}: {v}");
            let m = v["error"]["message"].as_str().unwrap_or_default();
            assert!(m.contains(msg), "{method} {shown}: {m}");
            assert!(m.len() < 400, "{method} {shown}: a {} byte message", m.len());
        }
        // and nothing changed
        let (_, m) = call(&r, "GET", "/v1/maps/m", "text/plain", vec![]).await;
        assert_eq!(m["places"], 1);
    });
}

/// The document and the router come from one list: every documented operation is routed (no
/// "no such route", no 405), each with its responses, and the typed schemas are there.
#[test]
fn every_documented_route_is_routed_and_typed() {
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let r = router(dir.path()).await;
        let doc = serde_json::to_value(overlapd::api::rest::openapi_document()).unwrap();
        let (st, served) = call(&r, "GET", "/openapi.json", "text/plain", vec![]).await;
        assert_eq!(st, StatusCode::OK);
        assert_eq!(served, doc, "/openapi.json serves the generated document");
        let paths = doc["paths"].as_object().unwrap();
        let mut ops = 0;
        for (path, item) in paths {
            for (method, op) in item.as_object().unwrap() {
                ops += 1;
                assert!(op["responses"].as_object().is_some_and(|r| !r.is_empty()), "{method} {path}");
                let uri = path.replace("{map}", "m").replace("{id}", "1");
                let (st, v) = call(&r, &method.to_uppercase(), &uri, "application/json", vec![]).await;
                assert_ne!(st, StatusCode::METHOD_NOT_ALLOWED, "{method} {path}: {v}");
                assert!(!v.to_string().contains("no such route"), "{method} {path} is documented but not routed: {v}");
            }
        }
        assert_eq!(ops, 18, "{:?}", paths.keys().collect::<Vec<_>>());
        for schema in [
            "MapOut",
            "PlaceOut",
            "PlacesPage",
            "LocalizeOut",
            "LocalizeJson",
            "AddDescriptors",
            "ErrorOut",
            "EstimateOut",
            "RegistrationOut",
            "ClosuresOut",
        ] {
            assert!(doc["components"]["schemas"][schema].is_object(), "schema {schema}");
        }
        let localize = &doc["paths"]["/v1/maps/{map}/localize"]["post"];
        for code in ["200", "400", "404", "429"] {
            assert!(localize["responses"][code].is_object(), "localize documents {code}");
        }
        assert!(localize["requestBody"]["content"]["application/octet-stream"].is_object());
    });
}
