//! `overlapd serve`: the map service, gRPC and REST on their own ports over one engine.
//! Settings come from flags, then `OVERLAPD_*` environment variables, then `--config FILE`
//! (TOML with the same names, dashes as underscores), then defaults.

use anyhow::Context;
use overlapd::api::{grpc, pb, rest};
use overlapd::engine::{Engine, EngineConfig};
use overlapd::scan::{DecodeLimits, Preprocess, SensorProfile};
use overlapd::store::StoreSpec;
use serde::Deserialize;
use std::path::PathBuf;
use std::sync::Arc;
use tonic::codec::CompressionEncoding;

/// `--weights none`: no model, descriptor endpoints only.
const NO_WEIGHTS: &str = "none";

/// The largest gRPC answer the server sends, bytes.
const MAX_ANSWER: usize = 1 << 30;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A shared PostgreSQL place store, postgres://USER[:PASSWORD]@HOST:PORT/DB; without it,
    /// sled at --data-dir. Many nodes can serve one database.
    #[arg(long, env = "OVERLAPD_STORE")]
    pub store: Option<String>,
    /// Store directory of the embedded sled store [default: ./overlapd-data].
    #[arg(long, env = "OVERLAPD_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// gRPC address [default: 127.0.0.1:50051].
    #[arg(long, env = "OVERLAPD_GRPC_LISTEN")]
    pub grpc_listen: Option<String>,
    /// REST address [default: 127.0.0.1:8080].
    #[arg(long, env = "OVERLAPD_HTTP_LISTEN")]
    pub http_listen: Option<String>,
    /// Weights: a checkpoint, shipped (the trained model compiled into overlapd) or random:SEED
    /// (untrained, for tests); none: no model, only descriptor endpoints work [default: shipped].
    #[arg(long, env = "OVERLAPD_WEIGHTS")]
    pub weights: Option<String>,
    /// The products' arithmetic: f32 (the reference's) or bf16 (bf16 operands,
    /// f32 sums: faster on AVX512-BF16, emulated elsewhere; descriptors within 4e-3 of f32's).
    /// The fingerprint records it, so a map never mixes the two.
    /// [default: f32]
    #[arg(long, value_enum, env = "OVERLAPD_PRECISION")]
    pub precision: Option<overlapd::model::Precision>,
    /// Sensor profile: kitti64, haomo32 or a TOML file [default: kitti64].
    #[arg(long, env = "OVERLAPD_SENSOR")]
    pub sensor: Option<String>,
    /// Max range in metres [default: 80].
    #[arg(long, env = "OVERLAPD_MAX_RANGE")]
    pub max_range: Option<f32>,
    /// png8 preprocessing on (default).
    #[arg(long, overrides_with = "no_png8")]
    pub png8: bool,
    /// png8 preprocessing off.
    #[arg(long = "no-png8", overrides_with = "png8")]
    pub no_png8: bool,
    /// Largest gRPC message a client may send, MiB [default: 64] (answers may be up to 1 GiB).
    #[arg(long, env = "OVERLAPD_MAX_MESSAGE_MIB")]
    pub max_message_mib: Option<usize>,
    /// Largest REST body, MiB [default: 64].
    #[arg(long, env = "OVERLAPD_BODY_LIMIT_MIB")]
    pub body_limit_mib: Option<usize>,
    /// Scans in flight (decoding, waiting for or in inference) before scan requests get
    /// RESOURCE_EXHAUSTED / 429 and upload streams wait [default: 32].
    #[arg(long, env = "OVERLAPD_QUEUE")]
    pub queue: Option<usize>,
    /// MiB of raw scan bytes all requests and streams together may hold while they are decoded
    /// and projected (at least one message of --max-message-mib) [default: 128].
    #[arg(long, env = "OVERLAPD_INFLIGHT_MIB")]
    pub inflight_mib: Option<usize>,
    /// Seconds an upload stream may stay silent before it is closed [default: 30].
    #[arg(long, env = "OVERLAPD_STREAM_IDLE_S")]
    pub stream_idle_s: Option<u64>,
    /// The most points a scan may have [default: 4000000].
    #[arg(long, env = "OVERLAPD_MAX_POINTS")]
    pub max_points: Option<usize>,
    /// Upload streams open at once; one more gets RESOURCE_EXHAUSTED [default: 4].
    #[arg(long, env = "OVERLAPD_MAX_STREAMS")]
    pub max_streams: Option<usize>,
    /// Worker threads for inference and search (0: one per core) [default: 0].
    #[arg(long, env = "OVERLAPD_THREADS")]
    pub threads: Option<usize>,
    /// Candidates (best by descriptor distance) registered against their stored geometry when
    /// a localize asks for a pose [default: 5].
    #[arg(long, env = "OVERLAPD_POSE_CANDIDATES")]
    pub pose_candidates: Option<usize>,
    /// When no candidate verifies, register each once more from guesses 5 and 10 m ahead of and
    /// behind the place (a revisit in the other lane and direction), at some three times the
    /// cost of such a query [default: false].
    #[arg(long, env = "OVERLAPD_POSE_RETRY", num_args = 0..=1, default_missing_value = "true")]
    pub pose_retry: Option<bool>,
    /// Places whose prepared geometry (points, normals, voxel hashes; about 1 MB each) stays in
    /// memory for registration [default: 256].
    #[arg(long, env = "OVERLAPD_GEOMETRY_CACHE")]
    pub geometry_cache: Option<usize>,
    /// A TOML file with any of the settings above.
    #[arg(long, env = "OVERLAPD_CONFIG")]
    pub config: Option<PathBuf>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    store: Option<String>,
    data_dir: Option<PathBuf>,
    grpc_listen: Option<String>,
    http_listen: Option<String>,
    weights: Option<String>,
    precision: Option<overlapd::model::Precision>,
    sensor: Option<String>,
    max_range: Option<f32>,
    png8: Option<bool>,
    max_message_mib: Option<usize>,
    body_limit_mib: Option<usize>,
    queue: Option<usize>,
    inflight_mib: Option<usize>,
    stream_idle_s: Option<u64>,
    max_streams: Option<usize>,
    max_points: Option<usize>,
    threads: Option<usize>,
    pose_candidates: Option<usize>,
    pose_retry: Option<bool>,
    geometry_cache: Option<usize>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let f: FileConfig = match &a.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("reading config {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("config {}", p.display()))?
        }
        None => FileConfig::default(),
    };
    let threads = a.threads.or(f.threads).unwrap_or(0);
    // the global pool runs inference (and the projection of big clouds) at a lower priority
    // than the search pool, so descriptor searches stay fast while scans saturate the cores
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("overlapd-infer-{i}"))
        .start_handler(|_| overlapd::engine::lower_thread_priority())
        .build_global();
    let sensor =
        SensorProfile::parse(&a.sensor.clone().or(f.sensor).unwrap_or_else(|| Preprocess::default().sensor.name))?;
    let png8 = if a.no_png8 {
        false
    } else if a.png8 {
        true
    } else {
        f.png8.unwrap_or(true)
    };
    let pre =
        Preprocess { sensor, max_range: a.max_range.or(f.max_range).unwrap_or(Preprocess::default().max_range), png8 };
    // the shipped model unless told otherwise (an empty OVERLAPD_WEIGHTS, as compose passes by
    // default, is not telling); `none`: no model, descriptor endpoints only
    let weights = a.weights.clone().or(f.weights).filter(|w| !w.trim().is_empty());
    let model = match weights.as_deref() {
        Some(NO_WEIGHTS) => {
            tracing::warn!("--weights none: scan endpoints answer FAILED_PRECONDITION; descriptor endpoints work");
            if let Some(p) = a.precision.or(f.precision).filter(|p| *p != overlapd::model::Precision::F32) {
                tracing::warn!("--precision {p} has no effect with --weights none: no model runs here");
            }
            None
        }
        w => Some(super::common::load_model(w, pre)?.with_precision(a.precision.or(f.precision).unwrap_or_default())),
    };
    let data_dir = a.data_dir.clone().or(f.data_dir).unwrap_or_else(|| PathBuf::from("overlapd-data"));
    let grpc_addr = a.grpc_listen.clone().or(f.grpc_listen).unwrap_or_else(|| "127.0.0.1:50051".into());
    let http_addr = a.http_listen.clone().or(f.http_listen).unwrap_or_else(|| "127.0.0.1:8080".into());
    let max_message = a.max_message_mib.or(f.max_message_mib).unwrap_or(64) << 20;
    let body_limit = a.body_limit_mib.or(f.body_limit_mib).unwrap_or(64) << 20;
    let queue = a.queue.or(f.queue).unwrap_or(32);
    // the budget holds at least one message of the largest size accepted
    let inflight_bytes = (a.inflight_mib.or(f.inflight_mib).unwrap_or(128) << 20).max(max_message).max(body_limit);
    let stream_idle = std::time::Duration::from_secs(a.stream_idle_s.or(f.stream_idle_s).unwrap_or(30).max(1));
    let store = StoreSpec::parse(a.store.as_deref().or(f.store.as_deref()), data_dir)?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let engine = Engine::open(EngineConfig {
            store,
            model,
            queue_capacity: queue,
            limits: DecodeLimits {
                max_points: a.max_points.or(f.max_points).unwrap_or(DecodeLimits::default().max_points),
            },
            inflight_bytes,
            stream_idle,
            max_streams: a.max_streams.or(f.max_streams).unwrap_or(4),
            search_threads: threads,
            pose: overlapd::pose::PoseParams::default().with_retry(a.pose_retry.or(f.pose_retry).unwrap_or(false)),
            pose_candidates: a.pose_candidates.or(f.pose_candidates).unwrap_or(5).max(1),
            geometry_cache: a.geometry_cache.or(f.geometry_cache).unwrap_or(256).max(1),
        })
        .await?;
        serve(engine, grpc_addr, http_addr, max_message, body_limit).await
    })
}

async fn shutdown_signal(mut rx: tokio::sync::watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

async fn serve(
    engine: Arc<Engine>,
    grpc_addr: String,
    http_addr: String,
    max_message: usize,
    body_limit: usize,
) -> anyhow::Result<()> {
    let grpc_listener =
        tokio::net::TcpListener::bind(&grpc_addr).await.with_context(|| format!("binding gRPC address {grpc_addr}"))?;
    let http_listener =
        tokio::net::TcpListener::bind(&http_addr).await.with_context(|| format!("binding HTTP address {http_addr}"))?;
    let (g, h) = (grpc_listener.local_addr()?, http_listener.local_addr()?);
    let (tx, rx) = tokio::sync::watch::channel(false);
    tokio::spawn(async move {
        let ctrl_c = tokio::signal::ctrl_c();
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("SIGTERM handler");
        tokio::select! { _ = ctrl_c => {}, _ = term.recv() => {} }
        tracing::info!("shutting down: finishing in-flight requests");
        let _ = tx.send(true);
    });

    let metrics = Arc::new(overlapd::api::metrics::Metrics::new(&engine));
    let svc = grpc::Service { engine: engine.clone() };
    let (reporter, health) = tonic_health::server::health_reporter();
    reporter.set_serving::<pb::maps_server::MapsServer<grpc::Service>>().await;
    reporter.set_serving::<pb::places_server::PlacesServer<grpc::Service>>().await;
    let reflection_v1 = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_v1a = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    // --max-message-mib bounds what a client sends; an answer is bounded by the map (a fleet
    // map's closures take about 800 bytes each: 78 MB for 78 400 places)
    let maps = pb::maps_server::MapsServer::new(svc.clone())
        .accept_compressed(CompressionEncoding::Gzip)
        .send_compressed(CompressionEncoding::Gzip)
        .max_decoding_message_size(max_message)
        .max_encoding_message_size(MAX_ANSWER);
    let places = pb::places_server::PlacesServer::new(svc)
        .accept_compressed(CompressionEncoding::Gzip)
        .send_compressed(CompressionEncoding::Gzip)
        .max_decoding_message_size(max_message)
        .max_encoding_message_size(MAX_ANSWER);
    // one log line per call with its status and latency
    let trace = tower_http::trace::TraceLayer::new_for_grpc()
        .make_span_with(tower_http::trace::DefaultMakeSpan::new().level(tracing::Level::INFO))
        .on_request(())
        .on_response(
            tower_http::trace::DefaultOnResponse::new()
                .level(tracing::Level::INFO)
                .latency_unit(tower_http::LatencyUnit::Millis),
        );
    let grpc = tonic::transport::Server::builder()
        .layer(trace)
        .layer(overlapd::api::metrics::GrpcMetricsLayer(metrics.clone()))
        // a scan is admitted or refused from its first bytes, before the rest is read
        .layer(overlapd::api::admission::ScanAdmissionLayer(engine.clone()))
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1a)
        .add_service(maps)
        .add_service(places)
        .serve_with_incoming_shutdown(
            // small request/response exchanges must not wait for delayed ACKs (Nagle)
            tokio_stream::StreamExt::map(tokio_stream::wrappers::TcpListenerStream::new(grpc_listener), |s| {
                s.and_then(|s| s.set_nodelay(true).map(|_| s))
            }),
            shutdown_signal(rx.clone()),
        );
    let state = rest::AppState { engine: engine.clone(), metrics, body_limit };
    let http_listener = axum::serve::ListenerExt::tap_io(http_listener, |tcp| {
        let _ = tcp.set_nodelay(true);
    });
    let http = axum::serve(http_listener, rest::app(state)).with_graceful_shutdown(shutdown_signal(rx.clone()));
    tracing::info!(grpc = %g, http = %h, "listening");
    eprintln!("overlapd listening grpc={g} http={h}");
    let (a, b) = tokio::join!(grpc, http);
    a.context("gRPC server")?;
    b.context("HTTP server")?;
    engine.flush().await?;
    tracing::info!("store flushed, bye");
    Ok(())
}
