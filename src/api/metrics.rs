//! `/metrics` in the Prometheus text format, through `prometheus-client`: requests and their
//! latency for gRPC and REST alike (by transport, route and code), scans in flight, inference
//! batch sizes and times, the change feed of a shared store, places per map and the store's size.

use crate::engine::Engine;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    /// grpc or http
    pub transport: String,
    /// The gRPC method path, or the REST method and matched route.
    pub route: String,
    /// The gRPC code name or the HTTP status.
    pub code: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MapLabels {
    pub map: String,
}

type LatencyFamily = Family<RequestLabels, Histogram, fn() -> Histogram>;

fn latency_histogram() -> Histogram {
    // 0.25 ms to about 8 s
    Histogram::new(exponential_buckets(0.00025, 2.0, 16))
}

/// Every metric, registered once; both transports record into it.
pub struct Metrics {
    registry: Mutex<Registry>,
    requests: Family<RequestLabels, Counter>,
    latency: LatencyFamily,
    places: Family<MapLabels, Gauge>,
    scans_in_flight: Gauge,
    scan_capacity: Gauge,
    store_bytes: Gauge,
}

impl Metrics {
    pub fn new(engine: &Engine) -> Metrics {
        let mut r = Registry::with_prefix("overlapd");
        let requests = Family::<RequestLabels, Counter>::default();
        let latency: LatencyFamily = Family::new_with_constructor(latency_histogram);
        let places = Family::<MapLabels, Gauge>::default();
        let (scans_in_flight, scan_capacity, store_bytes) = (Gauge::default(), Gauge::default(), Gauge::default());
        r.register("requests", "Requests by transport, route and code", requests.clone());
        r.register("request_seconds", "Request latency by transport, route and code", latency.clone());
        r.register("places", "Places per map", places.clone());
        r.register("scans_in_flight", "Scans admitted: decoding, waiting for or in inference", scans_in_flight.clone());
        r.register("scan_capacity", "Scans that may be in flight (--queue)", scan_capacity.clone());
        r.register("store_bytes", "Bytes the store takes on disk", store_bytes.clone());
        let st = &engine.stats;
        r.register("inference_scans", "Scans described", st.inference_scans.clone());
        r.register("inference_seconds", "Time spent in the network", st.inference_seconds.clone());
        r.register("inference_batch_size", "Images per inference batch", st.batch_size.clone());
        r.register("inference_batch_seconds", "Seconds per inference batch", st.batch_seconds.clone());
        r.register("inference_rejected", "Scan requests and streams turned away when full", st.rejected_busy.clone());
        r.register("feed_catch_ups", "Catch-ups that applied changes of a shared store", st.feed_catch_ups.clone());
        r.register("feed_places", "Places a catch-up brought in", st.feed_places.clone());
        r.register("feed_errors", "Catch-ups that could not reach the store", st.feed_errors.clone());
        Metrics { registry: Mutex::new(r), requests, latency, places, scans_in_flight, scan_capacity, store_bytes }
    }

    /// One request done.
    pub fn observe(&self, transport: &str, route: &str, code: &str, took: Duration) {
        let l = RequestLabels { transport: transport.into(), route: route.into(), code: code.into() };
        self.requests.get_or_create(&l).inc();
        self.latency.get_or_create(&l).observe(took.as_secs_f64());
    }

    /// The text exposition, with the gauges read now.
    pub async fn render(&self, engine: &Engine) -> String {
        self.places.clear();
        for (name, n) in engine.places_per_map() {
            self.places.get_or_create(&MapLabels { map: name }).set(n as i64);
        }
        let (inflight, cap) = engine.scans_in_flight();
        self.scans_in_flight.set(inflight as i64);
        self.scan_capacity.set(cap as i64);
        if let Some(b) = engine.store_bytes().await {
            self.store_bytes.set(b as i64);
        }
        let mut out = String::new();
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry.lock().unwrap());
        out
    }
}

/// The gRPC code name of the `grpc-status` in headers or trailers, if they carry one.
fn status_of(h: &http::HeaderMap) -> Option<&'static str> {
    h.get("grpc-status").and_then(|v| v.to_str().ok()).map(code_name)
}

/// The gRPC code name of a `grpc-status` header value.
fn code_name(v: &str) -> &'static str {
    match v.parse::<i32>().map(tonic::Code::from_i32) {
        Ok(tonic::Code::Ok) => "ok",
        Ok(tonic::Code::Cancelled) => "cancelled",
        Ok(tonic::Code::InvalidArgument) => "invalid_argument",
        Ok(tonic::Code::DeadlineExceeded) => "deadline_exceeded",
        Ok(tonic::Code::NotFound) => "not_found",
        Ok(tonic::Code::AlreadyExists) => "already_exists",
        Ok(tonic::Code::ResourceExhausted) => "resource_exhausted",
        Ok(tonic::Code::FailedPrecondition) => "failed_precondition",
        Ok(tonic::Code::OutOfRange) => "out_of_range",
        Ok(tonic::Code::Unavailable) => "unavailable",
        Ok(tonic::Code::Internal) => "internal",
        _ => "other",
    }
}

/// A tower layer on the gRPC server that records each call: its method (known services only, so
/// a client cannot grow the label set), its code and how long it took. A call answered with an
/// error at once carries `grpc-status` in its headers; every other call ends with trailers (a
/// stream that fails after some answers, or a unary answer), so the response body is watched
/// until they arrive, and a body dropped before its end (the client went away) is `cancelled`.
#[derive(Clone)]
pub struct GrpcMetricsLayer(pub Arc<Metrics>);

impl<S> tower::Layer<S> for GrpcMetricsLayer {
    type Service = GrpcMetrics<S>;
    fn layer(&self, inner: S) -> GrpcMetrics<S> {
        GrpcMetrics { inner, metrics: self.0.clone() }
    }
}

#[derive(Clone)]
pub struct GrpcMetrics<S> {
    inner: S,
    metrics: Arc<Metrics>,
}

/// One call waiting for its code.
struct Pending {
    metrics: Arc<Metrics>,
    route: String,
    started: Instant,
}

impl Pending {
    fn finish(self, code: &str) {
        self.metrics.observe("grpc", &self.route, code, self.started.elapsed());
    }
}

/// A response body that records its call when its trailers (or its end) arrive.
pub struct MeteredBody<B> {
    inner: B,
    pending: Option<Pending>,
}

impl<B> http_body::Body for MeteredBody<B>
where
    B: http_body::Body + Unpin,
{
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Self::Data>, Self::Error>>> {
        let this = &mut *self;
        let r = Pin::new(&mut this.inner).poll_frame(cx);
        let code = match &r {
            Poll::Ready(Some(Ok(frame))) => frame.trailers_ref().map(|t| status_of(t).unwrap_or("ok")),
            Poll::Ready(Some(Err(_))) => Some("transport"),
            Poll::Ready(None) => Some("ok"),
            Poll::Pending => None,
        };
        // (take the pending call only once its code is known)
        if let Some(p) = code.and_then(|c| this.pending.take().map(|p| (p, c))) {
            p.0.finish(p.1);
        }
        r
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

impl<B> Drop for MeteredBody<B> {
    fn drop(&mut self) {
        if let Some(p) = self.pending.take() {
            p.finish("cancelled");
        }
    }
}

impl<S, B, RB> tower::Service<http::Request<B>> for GrpcMetrics<S>
where
    S: tower::Service<http::Request<B>, Response = http::Response<RB>>,
    S::Future: Send + 'static,
    RB: http_body::Body + Unpin,
{
    type Response = http::Response<MeteredBody<RB>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        let path = req.uri().path();
        let known = ["/overlapd.v1.", "/grpc.health.v1.", "/grpc.reflection."];
        let route = if known.iter().any(|k| path.starts_with(k)) { path.to_string() } else { "other".into() };
        let pending = Pending { metrics: self.metrics.clone(), route, started: Instant::now() };
        let fut = self.inner.call(req);
        Box::pin(async move {
            match fut.await {
                Ok(resp) => {
                    let at_once = status_of(resp.headers());
                    let pending = match at_once {
                        Some(code) => {
                            pending.finish(code);
                            None
                        }
                        None => Some(pending),
                    };
                    Ok(resp.map(|inner| MeteredBody { inner, pending }))
                }
                Err(e) => {
                    pending.finish("transport");
                    Err(e)
                }
            }
        })
    }
}
