//! REST/JSON under `/v1/...` for curl users, plus `/healthz`, `/readyz`, `/metrics` and
//! `/openapi.json`. `app(state)` builds the router so tests can call it without a socket.

use super::{error_code, http_status};
use crate::engine::{self, Engine, LocalizeOptions};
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
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;
use utoipa::{IntoParams, OpenApi, ToSchema};
use utoipa_axum::{router::OpenApiRouter, routes};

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
            StatusCode::REQUEST_TIMEOUT => "deadline_exceeded",
            _ => "internal",
        });
        let body = ErrorOut { error: ErrorDetail { code: code.into(), message: self.1 } };
        let mut r = (self.0, Json(body)).into_response();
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

/// A map.
#[derive(Serialize, ToSchema)]
pub struct MapOut {
    pub name: String,
    pub created_ms: i64,
    /// The model and preprocessing its descriptors come from.
    pub fingerprint: String,
    pub fingerprint_id: String,
    pub places: u64,
    /// Whether places keep a compact geometry for pose estimation.
    pub keep_geometry: bool,
}

impl MapOut {
    fn new(m: &MapRecord, places: u64) -> MapOut {
        MapOut {
            name: m.name.clone(),
            created_ms: m.created_ms,
            fingerprint: m.fingerprint.clone(),
            fingerprint_id: m.fingerprint_id.clone(),
            places,
            keep_geometry: m.keep_geometry,
        }
    }
}

#[derive(Serialize, ToSchema)]
pub struct MapsOut {
    pub maps: Vec<MapOut>,
}

/// A stored place; `pose` is the 4x4 LiDAR pose in the map frame, row-major.
#[derive(Serialize, ToSchema)]
pub struct PlaceOut {
    pub id: u64,
    pub map: String,
    pub created_ms: i64,
    pub session: String,
    pub vehicle: String,
    pub sequence: u64,
    pub timestamp_ms: i64,
    pub pose: Vec<f64>,
    /// With `?include=descriptor`: the 256 floats.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub descriptor: Option<Vec<f32>>,
}

impl PlaceOut {
    fn new(map: &str, p: PlaceRecord, with_descriptor: bool) -> PlaceOut {
        PlaceOut {
            id: p.id,
            map: map.to_string(),
            created_ms: p.created_ms,
            session: p.meta.session,
            vehicle: p.meta.vehicle,
            sequence: p.meta.sequence,
            timestamp_ms: p.meta.timestamp_ms,
            pose: p.meta.pose.to_vec(),
            descriptor: with_descriptor.then_some(p.descriptor),
        }
    }
}

#[derive(Serialize, ToSchema)]
pub struct PlacesPage {
    pub places: Vec<PlaceOut>,
    /// Pass as `cursor` for the next page; 0: no more.
    pub next_cursor: u64,
}

/// A candidate place, nearest first (with `pose=true`: verified candidates first).
#[derive(Serialize, ToSchema)]
pub struct CandidateOut {
    pub place_id: u64,
    /// L2 distance between the descriptors.
    pub distance: f32,
    pub session: String,
    pub vehicle: String,
    pub sequence: u64,
    pub timestamp_ms: i64,
    /// The place's own pose, 4x4 row-major.
    pub pose: Vec<f64>,
    /// With `pose=true`: whether the registration against this place is verified.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub verified: Option<bool>,
    /// With `pose=true`: why it is not verified or was not registered (null when verified).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<String>)]
    pub reason: Option<Option<String>>,
    /// With `pose=true`: the registration, null when the candidate was not registered.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<RegistrationOut>)]
    pub registration: Option<Option<RegistrationOut>>,
}

/// The registration of the query onto one candidate's stored geometry.
#[derive(Serialize, ToSchema)]
pub struct RegistrationOut {
    /// The query's LiDAR pose in the map frame: the place's pose times `relative_pose`, 4x4 row-major.
    pub estimated_pose: Vec<f64>,
    /// The query's pose in the place's sensor frame, 4x4 row-major.
    pub relative_pose: Vec<f64>,
    /// Fraction of the query's points with a place point within the fitness distance after alignment.
    pub fitness: f64,
    /// Point-to-plane RMSE of the correspondences, metres.
    pub rmse: f64,
    pub converged: bool,
    pub iterations: u32,
    pub inliers: usize,
    /// The relative yaw guess registration started from, degrees.
    pub yaw_guess_deg: f64,
    /// The guess's translation along the place's heading, metres: 0 unless the second pass
    /// (`serve --pose-retry`) registered from a guess moved along the road.
    pub guess_offset_m: f64,
    /// The weakest translation direction's share of the constraint (0 in a corridor, 1/3 at best).
    pub constraint: f64,
    /// 6 x 6 information matrix of `relative_pose`, row-major, order x y z rx ry rz.
    pub information: Vec<f64>,
}

/// The pose estimate: the first verified candidate, else the best registered one.
#[derive(Serialize, ToSchema)]
pub struct EstimateOut {
    /// The query's LiDAR pose in the map frame, 4x4 row-major.
    pub pose: Vec<f64>,
    pub place_id: u64,
    pub fitness: f64,
    pub rmse: f64,
    pub verified: bool,
    /// Why it is not verified (null when it is).
    pub reason: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct LocalizeOut {
    /// Always "L2".
    pub distance: &'static str,
    /// With `pose=true`: the pose estimate, null when no candidate could be registered.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<EstimateOut>)]
    pub estimate: Option<Option<EstimateOut>>,
    pub candidates: Vec<CandidateOut>,
}

fn registration_out(p: &engine::PoseCheck) -> Option<RegistrationOut> {
    let r = p.registration.as_ref()?;
    Some(RegistrationOut {
        estimated_pose: p.map_pose?.to_vec(),
        relative_pose: crate::pose::se3::to_rows(&r.relative).to_vec(),
        fitness: r.fitness,
        rmse: r.rmse,
        converged: r.converged,
        iterations: r.iterations,
        inliers: r.inliers,
        yaw_guess_deg: r.yaw_guess_deg,
        guess_offset_m: r.guess_offset_m,
        constraint: r.constraint,
        information: r.information.to_vec(),
    })
}

impl LocalizeOut {
    fn new(l: engine::Localized, pose: bool) -> LocalizeOut {
        let estimate = pose.then(|| {
            let c = l.estimate()?;
            let p = c.pose.as_ref()?;
            let r = p.registration.as_ref()?;
            Some(EstimateOut {
                pose: p.map_pose?.to_vec(),
                place_id: c.place_id,
                fitness: r.fitness,
                rmse: r.rmse,
                verified: p.verified,
                reason: p.reason.clone(),
            })
        });
        LocalizeOut {
            distance: "L2",
            estimate,
            candidates: l
                .candidates
                .into_iter()
                .map(|c| CandidateOut {
                    place_id: c.place_id,
                    distance: c.distance,
                    verified: c.pose.as_ref().map(|p| p.verified),
                    reason: c.pose.as_ref().map(|p| p.reason.clone()),
                    registration: c.pose.as_ref().map(registration_out),
                    session: c.meta.session,
                    vehicle: c.meta.vehicle,
                    sequence: c.meta.sequence,
                    timestamp_ms: c.meta.timestamp_ms,
                    pose: c.meta.pose.to_vec(),
                })
                .collect(),
        }
    }
}

/// New place ids in order, and how many entries the map already held.
#[derive(Serialize, ToSchema)]
pub struct AddedOut {
    pub place_ids: Vec<u64>,
    pub skipped: u64,
}

#[derive(Serialize, ToSchema)]
pub struct DeletedOut {
    pub places_deleted: u64,
}

/// Every error: `{"error": {"code", "message"}}`.
#[derive(Serialize, ToSchema)]
pub struct ErrorOut {
    pub error: ErrorDetail,
}

#[derive(Serialize, ToSchema)]
pub struct ErrorDetail {
    /// invalid_argument, not_found, already_exists, failed_precondition, resource_exhausted,
    /// unavailable, payload_too_large, unsupported_media_type, method_not_allowed, internal
    pub code: String,
    pub message: String,
}

#[derive(Serialize, ToSchema)]
pub struct ReadyOut {
    pub ready: bool,
    pub model: bool,
    pub maps: usize,
    pub store: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub following: Option<bool>,
    /// Why not ready.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct CreateMap {
    name: String,
    #[serde(default)]
    fingerprint: String,
    /// Keep each place's compact geometry for pose estimation (default true).
    #[serde(default)]
    keep_geometry: Option<bool>,
}

#[utoipa::path(post, path = "/v1/maps", request_body = CreateMap, responses(
    (status = 201, body = MapOut), (status = 400, body = ErrorOut), (status = 409, body = ErrorOut)))]
async fn create_map(
    State(s): State<AppState>,
    ApiJson(r): ApiJson<CreateMap>,
) -> ApiResult<(StatusCode, Json<MapOut>)> {
    let (m, n) = s.engine.create_map(&r.name, &r.fingerprint, r.keep_geometry.unwrap_or(true)).await?;
    Ok((StatusCode::CREATED, Json(MapOut::new(&m, n))))
}

#[utoipa::path(get, path = "/v1/maps", responses((status = 200, body = MapsOut)))]
async fn list_maps(State(s): State<AppState>) -> Json<MapsOut> {
    Json(MapsOut { maps: s.engine.list_maps().iter().map(|(m, n)| MapOut::new(m, *n)).collect() })
}

#[utoipa::path(get, path = "/v1/maps/{map}", params(("map" = String, Path)), responses(
    (status = 200, body = MapOut), (status = 404, body = ErrorOut)))]
async fn get_map(State(s): State<AppState>, ApiPath(map): ApiPath<String>) -> ApiResult<Json<MapOut>> {
    let (m, n) = s.engine.get_map(&map)?;
    Ok(Json(MapOut::new(&m, n)))
}

#[utoipa::path(delete, path = "/v1/maps/{map}", params(("map" = String, Path)), responses(
    (status = 200, body = DeletedOut), (status = 404, body = ErrorOut), (status = 503, body = ErrorOut)))]
async fn delete_map(State(s): State<AppState>, ApiPath(map): ApiPath<String>) -> ApiResult<Json<DeletedOut>> {
    let n = s.engine.delete_map(&map).await?;
    Ok(Json(DeletedOut { places_deleted: n }))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct Page {
    /// The last place id of the previous page (0: from the start).
    cursor: Option<u64>,
    /// 1..=1000, default 100.
    limit: Option<usize>,
}

#[utoipa::path(get, path = "/v1/maps/{map}/places", params(("map" = String, Path), Page), responses(
    (status = 200, body = PlacesPage), (status = 400, body = ErrorOut), (status = 404, body = ErrorOut)))]
async fn list_places(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(p): ApiQuery<Page>,
) -> ApiResult<Json<PlacesPage>> {
    let (page, next) = s.engine.list_places(&map, p.cursor.unwrap_or(0), p.limit).await?;
    Ok(Json(PlacesPage {
        places: page.into_iter().map(|p| PlaceOut::new(&map, p, false)).collect(),
        next_cursor: next,
    }))
}

#[derive(Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct Include {
    /// `descriptor` adds the 256 floats.
    include: Option<String>,
}

#[utoipa::path(get, path = "/v1/places/{id}", params(("id" = u64, Path), Include), responses(
    (status = 200, body = PlaceOut), (status = 400, body = ErrorOut), (status = 404, body = ErrorOut)))]
async fn get_place(
    State(s): State<AppState>,
    ApiPath(id): ApiPath<u64>,
    ApiQuery(q): ApiQuery<Include>,
) -> ApiResult<Json<PlaceOut>> {
    let (map, p) = s.engine.get_place(id).await?;
    Ok(Json(PlaceOut::new(&map, p, q.include.as_deref() == Some("descriptor"))))
}

#[utoipa::path(delete, path = "/v1/places/{id}", params(("id" = u64, Path)), responses(
    (status = 204), (status = 404, body = ErrorOut), (status = 503, body = ErrorOut)))]
async fn delete_place(State(s): State<AppState>, ApiPath(id): ApiPath<u64>) -> ApiResult<StatusCode> {
    s.engine.delete_place(id).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Place metadata as JSON fields (flattened into each descriptor entry).
#[derive(Deserialize, Serialize, Clone, ToSchema)]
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

#[derive(Deserialize, ToSchema)]
struct Entry {
    #[serde(flatten)]
    meta: MetaJson,
    descriptor: Vec<f32>,
    /// Optional: the vehicle's own downsampled cloud, `[x, y, z]` points in the sensor frame
    /// (metres); kept as the place's geometry for pose estimation.
    #[serde(default)]
    cloud: Option<Vec<[f32; 3]>>,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct AddDescriptors {
    #[serde(default)]
    fingerprint: String,
    entries: Vec<Entry>,
}

#[utoipa::path(post, path = "/v1/maps/{map}/descriptors", params(("map" = String, Path)), request_body = AddDescriptors,
    responses((status = 201, body = AddedOut), (status = 400, body = ErrorOut), (status = 404, body = ErrorOut),
        (status = 409, body = ErrorOut), (status = 413, body = ErrorOut), (status = 503, body = ErrorOut)))]
async fn add_descriptors(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiJson(r): ApiJson<AddDescriptors>,
) -> ApiResult<(StatusCode, Json<AddedOut>)> {
    let entries = r
        .entries
        .into_iter()
        .enumerate()
        .map(|(i, e)| {
            let cloud = e.cloud.map(|c| c.iter().flatten().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>());
            Ok((e.meta.into_meta(&format!("entry {i}"))?, e.descriptor, cloud))
        })
        .collect::<crate::Result<Vec<_>>>()?;
    let got = s.engine.add_descriptors(&map, &r.fingerprint, entries).await?;
    let skipped = got.iter().filter(|i| i.is_none()).count() as u64;
    Ok((StatusCode::CREATED, Json(AddedOut { place_ids: got.into_iter().flatten().collect(), skipped })))
}

/// Query parameters that carry a scan's metadata (`pose` as 16 comma-separated numbers);
/// any other parameter is refused.
#[derive(Deserialize, Default, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ScanParams {
    session: Option<String>,
    vehicle: Option<String>,
    sequence: Option<u64>,
    timestamp_ms: Option<i64>,
    pose: Option<String>,
}

/// Query parameters of a localize by scan; any other parameter is refused (`?radius=5` is not
/// `radius_m` and must not return unfiltered results).
#[derive(Deserialize, Default, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct LocalizeParams {
    k: Option<usize>,
    x: Option<f64>,
    y: Option<f64>,
    radius_m: Option<f64>,
    exclude_session: Option<String>,
    /// Estimate and verify the query's 6-DoF pose against the best candidates' geometry.
    pose: Option<bool>,
}

impl LocalizeParams {
    fn is_empty(&self) -> bool {
        self.k.is_none()
            && self.x.is_none()
            && self.y.is_none()
            && self.radius_m.is_none()
            && self.exclude_session.is_none()
            && self.pose.is_none()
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

#[utoipa::path(post, path = "/v1/maps/{map}/scans", params(("map" = String, Path), ScanParams),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "KITTI .bin, PCD or a .npy range image"),
    responses((status = 201, body = AddedOut), (status = 400, body = ErrorOut), (status = 404, body = ErrorOut),
        (status = 409, body = ErrorOut), (status = 413, body = ErrorOut), (status = 415, body = ErrorOut),
        (status = 429, body = ErrorOut), (status = 503, body = ErrorOut)))]
async fn add_scan(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(q): ApiQuery<ScanParams>,
    headers: HeaderMap,
    ApiBytes(body): ApiBytes,
) -> ApiResult<(StatusCode, Json<AddedOut>)> {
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
    Ok((StatusCode::CREATED, Json(AddedOut { place_ids: ids, skipped })))
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct Prior {
    x: f64,
    y: f64,
    radius_m: f64,
}

#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
struct LoopExclusion {
    session: String,
    sequence: u64,
    within: u64,
}

#[derive(Deserialize, ToSchema)]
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

/// Reads a body of at most `limit` bytes (413 beyond); with `idle`, 408 when nothing of it
/// arrives for that long.
async fn read_body(body: axum::body::Body, limit: usize, idle: Option<std::time::Duration>) -> ApiResult<Vec<u8>> {
    use http_body::Body as _;
    let too_large = || rejection(StatusCode::PAYLOAD_TOO_LARGE, format!("body larger than the limit of {limit} bytes"));
    let mut body = std::pin::pin!(body);
    let mut out = Vec::new();
    loop {
        let next = std::future::poll_fn(|cx| body.as_mut().poll_frame(cx));
        let frame = match idle {
            None => next.await,
            Some(idle) => tokio::time::timeout(idle, next).await.map_err(|_| {
                rejection(
                    StatusCode::REQUEST_TIMEOUT,
                    format!(
                        "the scan's body stopped: nothing of it arrived for {} s (--stream-idle-s)",
                        idle.as_secs()
                    ),
                )
            })?,
        };
        match frame {
            None => return Ok(out),
            // the server's body limit ends the body with an error
            Some(Err(_)) => return Err(too_large()),
            Some(Ok(f)) => {
                if let Ok(d) = f.into_data() {
                    if out.len() + d.len() > limit {
                        return Err(too_large());
                    }
                    out.extend_from_slice(&d);
                }
            }
        }
    }
}

#[utoipa::path(post, path = "/v1/maps/{map}/localize", params(("map" = String, Path), LocalizeParams),
    request_body(content(
        (LocalizeJson = "application/json"),
        (Vec<u8> = "application/octet-stream")),
        description = "a descriptor query as JSON (options in the body), or a scan (options as query parameters)"),
    responses((status = 200, body = LocalizeOut), (status = 400, body = ErrorOut), (status = 404, body = ErrorOut),
        (status = 408, body = ErrorOut), (status = 409, body = ErrorOut), (status = 413, body = ErrorOut),
        (status = 429, body = ErrorOut)))]
async fn localize(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(q): ApiQuery<LocalizeParams>,
    headers: HeaderMap,
    req: Request,
) -> ApiResult<Json<LocalizeOut>> {
    let ct = headers.get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    if ct.starts_with("application/octet-stream") {
        let prior = match (q.x, q.y, q.radius_m) {
            (Some(x), Some(y), Some(r)) => Some(engine::Prior { x, y, radius_m: r }),
            (None, None, None) => None,
            _ => return Err(Error::invalid("prior", "give x, y and radius_m together").into()),
        };
        // a scan that says its size is admitted (or refused, 429) before its body is read; it
        // then holds its slot while the body arrives, until nothing of it comes for the stream
        // idle time
        let declared = headers.get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()?.parse::<usize>().ok());
        let pre = declared.filter(|n| *n <= s.body_limit).map(|n| s.engine.try_admit(n)).transpose()?;
        let idle = pre.as_ref().map(|_| s.engine.stream_idle());
        let body = read_body(req.into_body(), s.body_limit, idle).await?;
        let pose = q.pose.unwrap_or(false);
        let opts = LocalizeOptions { k: q.k, prior, exclude_session: q.exclude_session, loop_exclusion: None, pose };
        let c = s.engine.localize_scan(&map, body, &opts, pre).await?;
        return Ok(Json(LocalizeOut::new(c, pose)));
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
        pose: false,
    };
    let c = s.engine.localize_descriptor(&map, r.descriptor, r.fingerprint, opts).await?;
    Ok(Json(LocalizeOut::new(c, false)))
}

/// Options of a closure search; any other parameter is refused.
#[derive(Deserialize, Default, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct ClosureQuery {
    /// Descriptor neighbours of each place that are registered (default 3).
    k: Option<usize>,
    /// Within one session, places at most this many sequence numbers apart are not a loop (default 50).
    min_gap: Option<u64>,
    /// Only neighbours within this descriptor distance are registered (default 1.0).
    max_distance: Option<f32>,
    /// A verified registration is listed when at least this many neighbouring closures between
    /// the same two drives agree with it (default 1; 0 lists every verified registration).
    min_support: Option<usize>,
    /// Only places whose stored positions (map frame, horizontal) are within this many metres of
    /// each other are registered (default: any distance).
    radius_m: Option<f64>,
    /// Only closures whose later place has a larger id than this: the places stored after it,
    /// such as the `last_place` of an earlier answer (default: every place).
    after: Option<u64>,
    /// A closure within one drive is listed only when it agrees with the drive's own stored
    /// motion within 1 m plus this fraction of the path driven between its places (default
    /// 0.05; `inf`: not checked).
    max_drift: Option<f64>,
}

/// A verified loop closure: a pose-graph edge between two places.
#[derive(Serialize, ToSchema)]
pub struct ClosureOut {
    pub from: u64,
    pub to: u64,
    /// `to`'s LiDAR pose in `from`'s LiDAR frame, 4x4 row-major.
    pub relative_pose: Vec<f64>,
    /// 6 x 6 information matrix, row-major, order x y z rx ry rz (g2o's).
    pub information: Vec<f64>,
    pub fitness: f64,
    pub rmse: f64,
    /// Descriptor distance between the two places.
    pub distance: f32,
    /// Closures between the same two drives, both ends within 10 sequence numbers, whose loop
    /// through the drives' stored poses closes with this one.
    pub support: usize,
}

#[derive(Serialize, ToSchema)]
pub struct ClosuresOut {
    pub closures: Vec<ClosureOut>,
    pub places: usize,
    /// Places whose earlier neighbours were searched: all, or those after `after`.
    pub searched: usize,
    /// The map's largest place id when the search began (0 for an empty map): pass it as `after`
    /// to list only what later drives add.
    pub last_place: u64,
    /// Neighbour pairs registered, and pairs skipped because a place has no geometry.
    pub registered: usize,
    pub without_geometry: usize,
    /// Verified registrations left out for lack of support (`min_support`).
    pub unsupported: usize,
    /// Verified registrations within one drive left out because the drive's own motion
    /// contradicts them (`max_drift`).
    pub inconsistent: usize,
    /// The closures as g2o `EDGE_SE3:QUAT` lines (vertex ids are place ids).
    pub g2o: String,
}

#[utoipa::path(get, path = "/v1/maps/{map}/closures", params(("map" = String, Path), ClosureQuery),
    responses((status = 200, body = ClosuresOut), (status = 400, body = ErrorOut), (status = 404, body = ErrorOut)))]
async fn closures(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(q): ApiQuery<ClosureQuery>,
) -> ApiResult<Json<ClosuresOut>> {
    let p = engine::ClosureParams::given(engine::ClosureOptions {
        k: q.k,
        min_gap: q.min_gap,
        max_distance: q.max_distance,
        min_support: q.min_support,
        radius_m: q.radius_m,
        after: q.after,
        max_drift: q.max_drift,
    });
    let (c, st) = s.engine.closures(&map, &p).await?;
    Ok(Json(ClosuresOut {
        g2o: engine::g2o_edges(&c),
        places: st.places,
        searched: st.searched,
        last_place: st.last_place,
        registered: st.registered,
        without_geometry: st.without_geometry,
        unsupported: st.unsupported,
        inconsistent: st.inconsistent,
        closures: c
            .into_iter()
            .map(|c| ClosureOut {
                from: c.from,
                to: c.to,
                relative_pose: c.relative.to_vec(),
                information: c.information.to_vec(),
                fitness: c.fitness,
                rmse: c.rmse,
                distance: c.distance,
                support: c.support,
            })
            .collect(),
    }))
}

/// Options of the binary place array.
#[derive(Deserialize, Default, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
struct PointsQuery {
    /// Only places with a larger id (the page's live updates; 0: all).
    after: Option<u64>,
}

#[utoipa::path(get, path = "/v1/maps/{map}/points", params(("map" = String, Path), PointsQuery),
    responses((status = 200, content_type = "application/octet-stream", body = Vec<u8>,
        description = "the map's places as one binary array (layout in docs/page.md: ids, x, y, session indices)"),
        (status = 404, body = ErrorOut)))]
async fn map_points(
    State(s): State<AppState>,
    ApiPath(map): ApiPath<String>,
    ApiQuery(q): ApiQuery<PointsQuery>,
) -> ApiResult<Response> {
    let e = s.engine.clone();
    let bytes = tokio::task::spawn_blocking(move || e.map_points(&map, q.after.unwrap_or(0)))
        .await
        .map_err(|e| Error::Internal(format!("points task: {e}")))??;
    Ok(([(header::CONTENT_TYPE, "application/octet-stream"), (header::CACHE_CONTROL, "no-store")], bytes)
        .into_response())
}

fn png(bytes: Vec<u8>) -> Response {
    ([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "max-age=3600")], bytes).into_response()
}

#[utoipa::path(get, path = "/v1/places/{id}/range.png", params(("id" = u64, Path)),
    responses((status = 200, content_type = "image/png", body = Vec<u8>,
        description = "the place's stored geometry projected through the server's sensor profile"),
        (status = 404, body = ErrorOut)))]
async fn place_range_png(State(s): State<AppState>, ApiPath(id): ApiPath<u64>) -> ApiResult<Response> {
    Ok(png(s.engine.range_png(id).await?))
}

#[utoipa::path(get, path = "/v1/places/{id}/cloud.png", params(("id" = u64, Path)),
    responses((status = 200, content_type = "image/png", body = Vec<u8>,
        description = "the place's stored geometry from above, 100 m across, coloured by height"),
        (status = 404, body = ErrorOut)))]
async fn place_cloud_png(State(s): State<AppState>, ApiPath(id): ApiPath<u64>) -> ApiResult<Response> {
    Ok(png(s.engine.cloud_png(id, 400, 50.0).await?))
}

#[utoipa::path(get, path = "/healthz", responses((status = 200, body = String, description = "the process is up")))]
async fn healthz() -> &'static str {
    "ok\n"
}

/// Ready when the store answers: 503 with the reason while a database is unreachable.
#[utoipa::path(get, path = "/readyz", responses((status = 200, body = ReadyOut), (status = 503, body = ReadyOut)))]
async fn readyz(State(s): State<AppState>) -> Response {
    let mut r = ReadyOut {
        ready: true,
        model: s.engine.has_model(),
        maps: s.engine.list_maps().len(),
        store: s.engine.store_name(),
        following: Some(s.engine.feed_ok()),
        reason: None,
    };
    match s.engine.ready().await {
        Ok(()) => Json(r).into_response(),
        Err(e) => {
            (r.ready, r.following, r.reason) = (false, None, Some(e.to_string()));
            (StatusCode::SERVICE_UNAVAILABLE, Json(r)).into_response()
        }
    }
}

#[utoipa::path(get, path = "/metrics", responses((status = 200, body = String, content_type = "application/openmetrics-text",
    description = "Prometheus / OpenMetrics text")))]
async fn metrics(State(s): State<AppState>) -> Response {
    let out = s.metrics.render(&s.engine).await;
    ([(header::CONTENT_TYPE, "application/openmetrics-text; version=1.0.0; charset=utf-8")], out).into_response()
}

#[derive(OpenApi)]
#[openapi(info(
    title = "overlapd",
    description = "LiDAR place recognition: maps of places and localization (REST beside gRPC overlapd.v1)"
))]
struct ApiDoc;

/// The routes with their documentation: the router and `/openapi.json` come from this one
/// list (utoipa-axum), so neither can name a route the other lacks.
fn routes() -> OpenApiRouter<AppState> {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(list_maps, create_map))
        .routes(routes!(get_map, delete_map))
        .routes(routes!(list_places))
        .routes(routes!(add_descriptors))
        .routes(routes!(add_scan))
        .routes(routes!(localize))
        .routes(routes!(closures))
        .routes(routes!(map_points))
        .routes(routes!(place_range_png))
        .routes(routes!(place_cloud_png))
        .routes(routes!(get_place, delete_place))
        .routes(routes!(healthz))
        .routes(routes!(readyz))
        .routes(routes!(metrics))
        .routes(routes!(openapi))
}

/// The OpenAPI document of every route, generated from the handlers' request and response types.
pub fn openapi_document() -> utoipa::openapi::OpenApi {
    routes().split_for_parts().1
}

/// The document, generated once.
static OPENAPI: std::sync::LazyLock<utoipa::openapi::OpenApi> = std::sync::LazyLock::new(openapi_document);

#[utoipa::path(get, path = "/openapi.json", responses((status = 200, body = Object, description = "this document")))]
async fn openapi() -> Json<&'static utoipa::openapi::OpenApi> {
    Json(&OPENAPI)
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
    let (router, _) = routes().split_for_parts();
    super::page::routes(router)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), record))
        .layer(axum::extract::DefaultBodyLimit::max(limit))
        .with_state(state)
}
