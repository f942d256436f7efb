//! REST/JSON under `/v1/...` for curl users, plus `/healthz`, `/readyz`, `/metrics` and
//! `/openapi.json`. `app(state)` builds the router so tests can call it without a socket.

use super::{error_code, http_status};
use crate::engine::{self, Candidate, Engine, LocalizeOptions};
use crate::error::Error;
use crate::store::{MapRecord, PlaceMeta, PlaceRecord};
use axum::body::Bytes;
use axum::extract::{
    rejection::JsonRejection, FromRequest, FromRequestParts, MatchedPath, Path, Query, Request, State,
};
use axum::http::request::Parts;
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Instant;

/// What the handlers share.
#[derive(Clone)]
pub struct AppState {
    pub engine: Arc<Engine>,
    pub metrics: Arc<super::metrics::Metrics>,
    pub body_limit: usize,
}

/// The one error response: `{"error": {"code", "message"}}` with the mapped status; engine
/// errors carry the code of their variant ([`error_code`]), axum's rejections one from their status.
pub struct ApiError(StatusCode, String, Option<&'static str>);

impl From<Error> for ApiError {
    fn from(e: Error) -> Self {
        let status = http_status(&e);
        let code = Some(error_code(&e));
        if status == StatusCode::INTERNAL_SERVER_ERROR {
            tracing::error!(error = %e, "internal error");
            return ApiError(status, "internal error (see the server log)".into(), code);
        }
        ApiError(status, e.to_string(), code)
    }
}

fn rejection(status: StatusCode, message: String) -> ApiError {
    ApiError(status, message, None)
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let code = self.2.unwrap_or(match self.0 {
            StatusCode::BAD_REQUEST => "invalid_argument",
            StatusCode::NOT_FOUND => "not_found",
            StatusCode::CONFLICT => "failed_precondition",
            StatusCode::TOO_MANY_REQUESTS => "resource_exhausted",
            StatusCode::SERVICE_UNAVAILABLE => "unavailable",
            StatusCode::PAYLOAD_TOO_LARGE => "payload_too_large",
            StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
            StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
            _ => "internal",
        });
        let mut r = (self.0, Json(json!({"error": {"code": code, "message": self.1}}))).into_response();
        if code == "unavailable" || code == "resource_exhausted" {
            // both are retryable: say when
            r.headers_mut().insert(header::RETRY_AFTER, header::HeaderValue::from_static("1"));
        }
        r
    }
}

/// `Json` whose rejections (malformed JSON, wrong content type, oversize) use [`ApiError`].
pub struct ApiJson<T>(pub T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = ApiError;
    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Json::<T>::from_request(req, state).await {
            Ok(Json(v)) => Ok(ApiJson(v)),
            Err(r) => Err(match r {
                JsonRejection::JsonDataError(e) => {
                    rejection(StatusCode::BAD_REQUEST, format!("request body: {}", e.body_text()))
                }
                JsonRejection::JsonSyntaxError(e) => {
                    rejection(StatusCode::BAD_REQUEST, format!("malformed JSON: {}", e.body_text()))
                }
                JsonRejection::MissingJsonContentType(_) => {
                    rejection(StatusCode::UNSUPPORTED_MEDIA_TYPE, "expected Content-Type: application/json".into())
                }
                other => rejection(other.status(), other.body_text()),
            }),
        }
    }
}

/// `Path` whose rejections (`/v1/places/abc`) use [`ApiError`].
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Path::<T>::from_request_parts(parts, state)
            .await
            .map(|Path(v)| ApiPath(v))
            .map_err(|r| rejection(r.status(), format!("path: {}", r.body_text())))
    }
}

/// `Query` whose rejections (`?k=abc`, an unknown parameter) use [`ApiError`].
pub struct ApiQuery<T>(pub T);

impl<S: Send + Sync, T: serde::de::DeserializeOwned> FromRequestParts<S> for ApiQuery<T> {
    type Rejection = ApiError;
    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        Query::<T>::from_request_parts(parts, state)
            .await
            .map(|Query(v)| ApiQuery(v))
            .map_err(|r| rejection(StatusCode::BAD_REQUEST, format!("query parameters: {}", r.body_text())))
    }
}

/// The raw body, whose rejection (over the body limit) is a JSON 413.
pub struct ApiBytes(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for ApiBytes {
    type Rejection = ApiError;
    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        Bytes::from_request(req, state).await.map(ApiBytes).map_err(|r| rejection(r.status(), r.body_text()))
    }
}

type ApiResult<T> = Result<T, ApiError>;

fn map_json(m: &MapRecord, places: u64) -> Value {
    json!({"name": m.name, "created_ms": m.created_ms, "fingerprint": m.fingerprint, "fingerprint_id": m.fingerprint_id, "places": places})
}

fn meta_json(m: &PlaceMeta) -> Value {
    json!({"session": m.session, "vehicle": m.vehicle, "sequence": m.sequence, "timestamp_ms": m.timestamp_ms, "pose": m.pose.to_vec()})
}

fn place_json(map: &str, p: &PlaceRecord, with_descriptor: bool) -> Value {
    let mut v = json!({"id": p.id, "map": map, "created_ms": p.created_ms});
    if let (Value::Object(o), Value::Object(m)) = (&mut v, meta_json(&p.meta)) {
        o.extend(m);
        if with_descriptor {
            o.insert("descriptor".into(), json!(p.descriptor));
        }
    }
    v
}

fn candidates_json(c: &[Candidate]) -> Value {
    json!({"distance": "L2", "candidates": c.iter().map(|c| {
        let mut v = json!({"place_id": c.place_id, "distance": c.distance});
        if let (Value::Object(o), Value::Object(m)) = (&mut v, meta_json(&c.meta)) { o.extend(m); }
        v
    }).collect::<Vec<_>>()})
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateMap {
    name: String,
    #[serde(default)]
    fingerprint: String,
}

async fn create_map(State(s): State<AppState>, ApiJson(r): ApiJson<CreateMap>) -> ApiResult<(StatusCode, Json<Value>)> {
    let (m, n) = s.engine.create_map(&r.name, &r.fingerprint).await?;
    Ok((StatusCode::CREATED, Json(map_json(&m, n))))
}

async fn list_maps(State(s): State<AppState>) -> Json<Value> {
    Json(json!({"maps": s.engine.list_maps().iter().map(|(m, n)| map_json(m, *n)).collect::<Vec<_>>()}))
}

async fn get_map(State(s): State<AppState>, ApiPath(map): ApiPath<String>) -> ApiResult<Json<Value>> {
    let (m, n) = s.engine.get_map(&map)?;
    Ok(Json(map_json(&m, n)))
}

async fn delete_map(State(s): State<AppState>, ApiPath(map): ApiPath<String>) -> ApiResult<Json<Value>> {
    let n = s.engine.delete_map(&map).await?;
    Ok(Json(json!({"places_deleted": n})))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Page {
    cursor: Option<u64>,
    limit: Option<usize>,
}

async fn list_places(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(p): ApiQuery<Page>,
) -> ApiResult<Json<Value>> {
    let (page, next) = s.engine.list_places(&map, p.cursor.unwrap_or(0), p.limit).await?;
    Ok(Json(
        json!({"places": page.iter().map(|p| place_json(&map, p, false)).collect::<Vec<_>>(), "next_cursor": next}),
    ))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Include {
    include: Option<String>,
}

async fn get_place(
    State(s): State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiQuery(q): ApiQuery<Include>,
) -> ApiResult<Json<Value>> {
    let (map, p) = s.engine.get_place(id).await?;
    Ok(Json(place_json(&map, &p, q.include.as_deref() == Some("descriptor"))))
}

async fn delete_place(State(s): State<AppState>, ApiPath(id): ApiPath<u64>) -> ApiResult<StatusCode> {
    s.engine.delete_place(id).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Place metadata as JSON fields (flattened into each descriptor entry).
#[derive(Deserialize, Serialize, Clone)]
pub struct MetaJson {
    #[serde(default)]
    pub session: String,
    #[serde(default)]
    pub vehicle: String,
    #[serde(default)]
    pub sequence: u64,
    #[serde(default)]
    pub timestamp_ms: i64,
    pub pose: Vec<f64>,
}

impl MetaJson {
    fn into_meta(self, what: &str) -> crate::Result<PlaceMeta> {
        let pose = crate::engine::validate_pose(what, &self.pose)?;
        Ok(PlaceMeta {
            session: self.session,
            vehicle: self.vehicle,
            sequence: self.sequence,
            timestamp_ms: self.timestamp_ms,
            pose,
        })
    }
}

#[derive(Deserialize)]
struct Entry {
    #[serde(flatten)]
    meta: MetaJson,
    descriptor: Vec<f32>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AddDescriptors {
    #[serde(default)]
    fingerprint: String,
    entries: Vec<Entry>,
}

async fn add_descriptors(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiJson(r): ApiJson<AddDescriptors>,
) -> ApiResult<(StatusCode, Json<Value>)> {
    let entries = r
        .entries
        .into_iter()
        .enumerate()
        .map(|(i, e)| Ok((e.meta.into_meta(&format!("entry {i}"))?, e.descriptor)))
        .collect::<crate::Result<Vec<_>>>()?;
    let got = s.engine.add_descriptors(&map, &r.fingerprint, entries).await?;
    let skipped = got.iter().filter(|i| i.is_none()).count();
    Ok((
        StatusCode::CREATED,
        Json(json!({"place_ids": got.into_iter().flatten().collect::<Vec<_>>(), "skipped": skipped})),
    ))
}

/// Query parameters that carry a scan's metadata (`pose` as 16 comma-separated numbers);
/// any other parameter is refused.
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ScanParams {
    session: Option<String>,
    vehicle: Option<String>,
    sequence: Option<u64>,
    timestamp_ms: Option<i64>,
    pose: Option<String>,
}

/// Query parameters of a localize by scan; any other parameter is refused (`?radius=5` is not
/// `radius_m` and must not return unfiltered results).
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct LocalizeParams {
    k: Option<usize>,
    x: Option<f64>,
    y: Option<f64>,
    radius_m: Option<f64>,
    exclude_session: Option<String>,
}

impl LocalizeParams {
    fn is_empty(&self) -> bool {
        self.k.is_none()
            && self.x.is_none()
            && self.y.is_none()
            && self.radius_m.is_none()
            && self.exclude_session.is_none()
    }
}

fn parse_pose(s: &str) -> crate::Result<Vec<f64>> {
    s.split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|_| Error::invalid("pose", format!("{t:?} is not a number"))))
        .collect()
}

fn require_octet(h: &HeaderMap) -> ApiResult<()> {
    let ct = h.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("");
    if !ct.starts_with("application/octet-stream") {
        return Err(rejection(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "expected Content-Type: application/octet-stream (a KITTI .bin scan)".into(),
        ));
    }
    Ok(())
}

async fn add_scan(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(q): ApiQuery<ScanParams>,
    headers: HeaderMap,
    ApiBytes(body): ApiBytes,
) -> ApiResult<(StatusCode, Json<Value>)> {
    require_octet(&headers)?;
    let pose = parse_pose(
        q.pose
            .as_deref()
            .ok_or_else(|| Error::invalid("pose", "query parameter pose (16 comma-separated numbers) is required"))?,
    )?;
    let meta = MetaJson {
        session: q.session.unwrap_or_default(),
        vehicle: q.vehicle.unwrap_or_default(),
        sequence: q.sequence.unwrap_or(0),
        timestamp_ms: q.timestamp_ms.unwrap_or(0),
        pose,
    }
    .into_meta("scan")?;
    let mut ingest = s.engine.begin_scans(&map, false)?;
    ingest.push("scan".into(), meta, body.to_vec()).await?;
    let (ids, skipped) = ingest.finish().await?;
    Ok((StatusCode::CREATED, Json(json!({"place_ids": ids, "skipped": skipped}))))
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Prior {
    x: f64,
    y: f64,
    radius_m: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LoopExclusion {
    session: String,
    sequence: u64,
    within: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LocalizeJson {
    descriptor: Vec<f32>,
    #[serde(default)]
    fingerprint: String,
    k: Option<usize>,
    prior: Option<Prior>,
    exclude_session: Option<String>,
    loop_exclusion: Option<LoopExclusion>,
}

async fn localize(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(q): ApiQuery<LocalizeParams>,
    headers: HeaderMap,
    req: Request,
) -> ApiResult<Json<Value>> {
    let ct = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    if ct.starts_with("application/octet-stream") {
        let body = axum::body::to_bytes(req.into_body(), s.body_limit).await.map_err(|_| {
            rejection(StatusCode::PAYLOAD_TOO_LARGE, format!("body larger than the limit of {} bytes", s.body_limit))
        })?;
        let prior = match (q.x, q.y, q.radius_m) {
            (Some(x), Some(y), Some(r)) => Some(engine::Prior { x, y, radius_m: r }),
            (None, None, None) => None,
            _ => return Err(Error::invalid("prior", "give x, y and radius_m together").into()),
        };
        let opts = LocalizeOptions { k: q.k, prior, exclude_session: q.exclude_session, loop_exclusion: None };
        let c = s.engine.localize_scan(&map, body.to_vec(), &opts).await?;
        return Ok(Json(candidates_json(&c)));
    }
    if !q.is_empty() {
        return Err(Error::invalid(
            "query parameters",
            "a JSON localize takes its options (k, prior, exclude_session, loop_exclusion) in the body",
        )
        .into());
    }
    let ApiJson(r) = ApiJson::<LocalizeJson>::from_request(req, &s).await?;
    let opts = LocalizeOptions {
        k: r.k,
        prior: r.prior.map(|p| engine::Prior { x: p.x, y: p.y, radius_m: p.radius_m }),
        exclude_session: r.exclude_session,
        loop_exclusion: r.loop_exclusion.map(|l| engine::LoopExclusion {
            session: l.session,
            sequence: l.sequence,
            within: l.within,
        }),
    };
    let c = s.engine.localize_descriptor(&map, r.descriptor, r.fingerprint, opts).await?;
    Ok(Json(candidates_json(&c)))
}

async fn healthz() -> &'static str {
    "ok\n"
}

/// Ready when the store answers: 503 with the reason while a database is unreachable.
async fn readyz(State(s): State<AppState>) -> Response {
    let (model, maps, store) = (s.engine.has_model(), s.engine.list_maps().len(), s.engine.store_name());
    match s.engine.ready().await {
        Ok(()) => {
            Json(json!({"ready": true, "model": model, "maps": maps, "store": store, "following": s.engine.feed_ok()}))
                .into_response()
        }
        Err(e) => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"ready": false, "model": model, "maps": maps, "store": store, "reason": e.to_string()})),
        )
            .into_response(),
    }
}

async fn metrics(State(s): State<AppState>) -> Response {
    let out = s.metrics.render(&s.engine).await;
    ([(header::CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")], out).into_response()
}

/// Every route: method, path, summary, request body. The router below and `/openapi.json` are
/// both built from this table, so the document cannot drift from the handlers.
pub const ROUTES: &[(&str, &str, &str, &str)] = &[
    ("get", "/v1/maps", "List maps", ""),
    ("post", "/v1/maps", "Create a map {name, fingerprint?}", "application/json"),
    ("get", "/v1/maps/{map}", "Get a map", ""),
    ("delete", "/v1/maps/{map}", "Delete a map and its places", ""),
    ("get", "/v1/maps/{map}/places", "List places (?cursor=&limit=)", ""),
    ("post", "/v1/maps/{map}/descriptors", "Add places with descriptors {fingerprint, entries: [{session, vehicle, sequence, timestamp_ms, pose[16], descriptor[256]}]}", "application/json"),
    ("post", "/v1/maps/{map}/scans", "Add a scan (KITTI .bin body; ?session=&vehicle=&sequence=&timestamp_ms=&pose=16 comma-separated numbers)", "application/octet-stream"),
    ("post", "/v1/maps/{map}/localize", "Localize: JSON {descriptor[256], k?, prior?{x,y,radius_m}, exclude_session?, loop_exclusion?} or a KITTI .bin body with ?k=&x=&y=&radius_m=", "application/json | application/octet-stream"),
    ("get", "/v1/places/{id}", "Get a place (?include=descriptor)", ""),
    ("delete", "/v1/places/{id}", "Delete a place", ""),
    ("get", "/healthz", "Liveness", ""),
    ("get", "/readyz", "Readiness", ""),
    ("get", "/metrics", "Prometheus metrics", ""),
    ("get", "/openapi.json", "This document", ""),
];

async fn openapi() -> Json<Value> {
    let mut paths = serde_json::Map::new();
    for (method, path, summary, body) in ROUTES {
        let entry = paths.entry(path.to_string()).or_insert_with(|| json!({}));
        let mut op = json!({"summary": summary, "responses": {"200": {"description": "success"}, "4XX": {"description": "error: {\"error\": {\"code\", \"message\"}}"}}});
        let params: Vec<Value> = path
            .split('/')
            .filter(|s| s.starts_with('{'))
            .map(|s| json!({"name": s.trim_matches(|c| c == '{' || c == '}'), "in": "path", "required": true, "schema": {"type": "string"}}))
            .collect();
        if !params.is_empty() {
            op["parameters"] = json!(params);
        }
        if !body.is_empty() {
            let content: serde_json::Map<String, Value> =
                body.split(" | ").map(|ct| (ct.to_string(), json!({"schema": {}}))).collect();
            op["requestBody"] = json!({"required": true, "content": content});
        }
        entry[*method] = op;
    }
    Json(
        json!({"openapi": "3.0.3", "info": {"title": "overlapd", "version": env!("CARGO_PKG_VERSION")}, "paths": paths}),
    )
}

async fn record(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let t = Instant::now();
    let method = req.method().to_string();
    let route =
        req.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let res = next.run(req).await;
    let secs = t.elapsed().as_secs_f64();
    let status = res.status().as_u16();
    tracing::info!(%method, %route, status, ms = format!("{:.2}", secs * 1e3), "http");
    s.metrics.observe(
        "http",
        &format!("{method} {route}"),
        &status.to_string(),
        std::time::Duration::from_secs_f64(secs),
    );
    res
}

async fn method_not_allowed() -> ApiError {
    rejection(StatusCode::METHOD_NOT_ALLOWED, "this route does not take that method (see /openapi.json)".into())
}

async fn not_found() -> ApiError {
    rejection(StatusCode::NOT_FOUND, "no such route (see /openapi.json)".into())
}

/// The REST router.
pub fn app(state: AppState) -> Router {
    let limit = state.body_limit;
    Router::new()
        .route("/v1/maps", get(list_maps).post(create_map))
        .route("/v1/maps/{map}", get(get_map).delete(delete_map))
        .route("/v1/maps/{map}/places", get(list_places))
        .route("/v1/maps/{map}/descriptors", post(add_descriptors))
        .route("/v1/maps/{map}/scans", post(add_scan))
        .route("/v1/maps/{map}/localize", post(localize))
        .route("/v1/places/{id}", get(get_place).delete(delete_place))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics))
        .route("/openapi.json", get(openapi))
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), record))
        .layer(axum::extract::DefaultBodyLimit::max(limit))
        .with_state(state)
}
