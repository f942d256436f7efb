//! The service under load and abuse, against the real binary: what one upload stream and all
//! streams together may hold, gzip that inflates, stalled streams, streams that switch maps.
//! Peak memory is the server's own `VmHWM` from /proc.

use crate::common;
use common::server::{Backend, Server};
use common::*;
use overlapd::api::pb;
use std::time::{Duration, Instant};
use tonic::codec::CompressionEncoding;

/// The server's peak and current resident memory, MiB.
fn memory_mib(s: &Server) -> (f64, f64) {
    let status = std::fs::read_to_string(format!("/proc/{}/status", s.child.id())).unwrap();
    let kib = |key: &str| -> f64 {
        status.lines().find(|l| l.starts_with(key)).unwrap().split_whitespace().nth(1).unwrap().parse::<f64>().unwrap()
            / 1024.0
    };
    (kib("VmHWM:"), kib("VmRSS:"))
}

/// A KITTI .bin of `n` points, the same point over and over (gzip shrinks it ~1000 times).
fn repeated_point_scan(n: usize) -> Vec<u8> {
    let p: Vec<u8> = [10.0f32, 5.0, 0.5, 0.3].iter().flat_map(|v| v.to_le_bytes()).collect();
    p.repeat(n)
}

/// A KITTI .bin of `n` points: the golden scan's first 2000 points over and over, so it fills
/// enough pixels to be described, and repeats within gzip's 32 KiB window.
fn repeated_block_scan(n: usize) -> Vec<u8> {
    let block = std::fs::read(scan_path("000000")).unwrap()[..2000 * 16].to_vec();
    let mut out = block.repeat(n.div_ceil(2000));
    out.truncate(n * 16);
    out
}

fn upload(map: &str, seq: u64, scan: &[u8]) -> pb::ScanUpload {
    pb::ScanUpload {
        map: map.into(),
        meta: Some(pb::PlaceMeta { session: "s".into(), sequence: seq, pose: identity(), ..Default::default() }),
        scan: scan.to_vec(),
    }
}

async fn places_client(s: &Server, gzip: bool) -> pb::places_client::PlacesClient<tonic::transport::Channel> {
    let c = pb::places_client::PlacesClient::connect(s.grpc_url())
        .await
        .unwrap()
        .max_encoding_message_size(256 << 20)
        .max_decoding_message_size(256 << 20);
    if gzip {
        c.send_compressed(CompressionEncoding::Gzip)
    } else {
        c
    }
}

async fn create_map(s: &Server, name: &str) {
    let mut maps = pb::maps_client::MapsClient::connect(s.grpc_url()).await.unwrap();
    maps.create_map(pb::CreateMapRequest { name: name.into(), fingerprint: String::new(), ..Default::default() })
        .await
        .unwrap();
}

/// Streams of 12 scans of 50 MB (plain and gzip) are held one scan at a time: peak memory stays
/// far below what buffering them would take (1.8 GB for three streams, beyond the bound).
#[test]
fn upload_streams_hold_one_scan_at_a_time_plain_or_gzip() {
    let b = Backend::sled();
    let s = Server::on(&b, &["--weights", "random:7", "--max-message-mib", "64"]);
    let (_, idle) = memory_mib(&s);
    let (n, per_stream, mib) = (3u64, 12u64, 50usize);
    let big = repeated_block_scan(mib << 20 >> 4); // 3.3 M points
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        create_map(&s, "m").await;
        // three concurrent streams, one of them gzip
        let streams: Vec<_> = (0..n)
            .map(|k| {
                let big = big.clone();
                let s_url = s.grpc_url();
                tokio::spawn(async move {
                    let c = pb::places_client::PlacesClient::connect(s_url)
                        .await
                        .unwrap()
                        .max_encoding_message_size(256 << 20);
                    let mut c = if k == 2 { c.send_compressed(CompressionEncoding::Gzip) } else { c };
                    let msgs: Vec<_> = (0..per_stream).map(|i| upload("m", k * 100 + i, &big)).collect();
                    c.upload_scans(tokio_stream::iter(msgs)).await
                })
            })
            .collect();
        for h in streams {
            let r = h.await.unwrap().expect("upload");
            assert_eq!(r.into_inner().place_ids.len() as u64, per_stream);
        }
    });
    let (peak, _) = memory_mib(&s);
    eprintln!("idle {idle:.0} MiB, peak over {n} streams of {per_stream} x {mib} MiB scans: {peak:.0} MiB");
    // the inference workspace of a batch of 16 (about 300 MiB) plus, per open stream, a few
    // times its largest message (tonic's buffer, the message, the decoded cloud)
    let bound = idle + 350.0 + n as f64 * 5.0 * mib as f64;
    assert!(peak < bound, "peak {peak:.0} MiB, bound {bound:.0} MiB (idle {idle:.0} MiB)");
    // with nothing to do, the inference worker lets its workspace go
    std::thread::sleep(Duration::from_millis(2500));
    let (_, now) = memory_mib(&s);
    eprintln!("resident 2.5 s after the last upload: {now:.0} MiB");
    assert!(now < idle + 150.0, "resident {now:.0} MiB after the overload, idle was {idle:.0} MiB");
    s.stop();
}

/// A stalled stream is closed after --stream-idle-s; a stream that switches maps is refused
/// (nothing of it lands in the second map); a gzip message inflating past --max-message-mib is
/// refused as it inflates.
#[test]
fn stalled_streams_close_and_a_stream_keeps_to_one_map() {
    let b = Backend::sled();
    let s = Server::on(&b, &["--weights", "random:7", "--stream-idle-s", "2", "--max-message-mib", "8"]);
    let scan = std::fs::read(scan_path("000000")).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        create_map(&s, "a").await;
        create_map(&s, "b").await;
        let mut c = places_client(&s, false).await;
        // stalled after one message
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tx.send(upload("a", 1, &scan)).await.unwrap();
        let t = Instant::now();
        let e = c.upload_scans(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap_err();
        let waited = t.elapsed();
        assert_eq!(e.code(), tonic::Code::DeadlineExceeded, "{e:?}");
        assert!(e.message().contains("no message for 2 s"), "{}", e.message());
        assert!(waited >= Duration::from_secs(2) && waited < Duration::from_secs(10), "{waited:?}");
        drop(tx);
        // one stream, one map
        let msgs = vec![upload("a", 10, &scan), upload("b", 11, &scan)];
        let e = c.upload_scans(tokio_stream::iter(msgs)).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains("one stream, one map"), "{}", e.message());
        let long = "x".repeat(20_000);
        let msgs = vec![upload("a", 12, &scan), upload(&long, 13, &scan)];
        let e = c.upload_scans(tokio_stream::iter(msgs)).await.unwrap_err();
        assert!(e.message().len() < 400, "a 20 KB map name is not echoed whole: {} bytes", e.message().len());
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc_url()).await.unwrap();
        let b = maps.get_map(pb::GetMapRequest { name: "b".into() }).await.unwrap().into_inner();
        assert_eq!(b.places, 0, "nothing of a refused stream lands in the other map");
        // gzip that inflates past the message limit
        let mut gz = places_client(&s, true).await;
        let bomb = repeated_point_scan(9 << 20 >> 4);
        let e = gz.upload_scans(tokio_stream::iter(vec![upload("a", 20, &bomb)])).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
        assert!(e.message().contains("size limit"), "{}", e.message());
    });
    // and it keeps serving
    let (st, _) = s.http("GET", "/healthz", "text/plain", b"");
    assert_eq!(st, 200);
    s.stop();
}

/// One upload stream more than --max-streams is refused before it is read.
#[test]
fn upload_streams_beyond_the_limit_are_refused() {
    let b = Backend::sled();
    let s = Server::on(&b, &["--weights", "random:7", "--max-streams", "1"]);
    let scan = std::fs::read(scan_path("000000")).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        create_map(&s, "a").await;
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tx.send(upload("a", 1, &scan)).await.unwrap();
        let mut c1 = places_client(&s, false).await;
        let open = tokio::spawn(async move { c1.upload_scans(tokio_stream::wrappers::ReceiverStream::new(rx)).await });
        tokio::time::sleep(Duration::from_millis(500)).await;
        let mut c2 = places_client(&s, false).await;
        let e = c2.upload_scans(tokio_stream::iter(vec![upload("a", 2, &scan)])).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted, "{e:?}");
        assert!(e.message().contains("--max-streams"), "{}", e.message());
        drop(tx);
        assert_eq!(open.await.unwrap().unwrap().into_inner().place_ids.len(), 1);
        // the slot is free again
        let r = c2.upload_scans(tokio_stream::iter(vec![upload("a", 2, &scan)])).await.unwrap();
        assert_eq!(r.into_inner().place_ids.len(), 1);
    });
    s.stop();
}

/// Raw bytes as a gRPC request body, for messages that do not decode.
#[derive(Clone, Default)]
struct RawCodec;
struct RawEncoder;
struct RawDecoder;

impl tonic::codec::Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

impl tonic::codec::Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut tonic::codec::EncodeBuf<'_>) -> Result<(), tonic::Status> {
        use bytes_put::BufMut;
        dst.put_slice(&item);
        Ok(())
    }
}

impl tonic::codec::Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut tonic::codec::DecodeBuf<'_>) -> Result<Option<Vec<u8>>, tonic::Status> {
        use bytes_put::Buf;
        let n = src.remaining();
        let mut v = vec![0u8; n];
        src.copy_to_slice(&mut v);
        Ok(Some(v))
    }
}

mod bytes_put {
    pub use prost::bytes::{Buf, BufMut};
}

/// Malformed protobuf is INVALID_ARGUMENT; k = 0 is refused as over REST; a LocalizeStream
/// answers a bad request with an error in its answer and goes on.
#[test]
fn grpc_bad_requests_get_invalid_argument_and_streams_go_on() {
    let b = Backend::sled();
    let s = Server::on(&b, &[]);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let mut maps = pb::maps_client::MapsClient::connect(s.grpc_url()).await.unwrap();
        maps.create_map(pb::CreateMapRequest { name: "m".into(), fingerprint: "fp".into(), ..Default::default() })
            .await
            .unwrap();
        let mut c = places_client(&s, false).await;
        let d = unit(5);
        c.add_descriptors(pb::AddDescriptorsRequest {
            map: "m".into(),
            fingerprint: "fp".into(),
            entries: vec![pb::DescriptorEntry {
                meta: Some(pb::PlaceMeta { session: "s".into(), sequence: 1, pose: identity(), ..Default::default() }),
                descriptor: d.clone(),
                ..Default::default()
            }],
        })
        .await
        .unwrap();
        // a field 1 of wire type 2 whose length runs past the message
        let channel = tonic::transport::Endpoint::from_shared(s.grpc_url()).unwrap().connect().await.unwrap();
        let mut raw = tonic::client::Grpc::new(channel);
        raw.ready().await.unwrap();
        let path = axum::http::uri::PathAndQuery::from_static("/overlapd.v1.Places/Localize");
        let e = raw
            .unary(tonic::Request::new(vec![0x0a, 0x7f, 0x01]), path, RawCodec)
            .await
            .map(|r: tonic::Response<Vec<u8>>| r.into_inner())
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert!(e.message().contains("malformed protobuf"), "{}", e.message());
        let q = |k: Option<u32>, values: Vec<f32>| pb::LocalizeRequest {
            map: "m".into(),
            k,
            query: Some(pb::localize_request::Query::Descriptor(pb::DescriptorQuery {
                values,
                fingerprint: String::new(),
            })),
            ..Default::default()
        };
        let e = c.localize(q(Some(0), d.clone())).await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
        assert_eq!(c.localize(q(None, d.clone())).await.unwrap().into_inner().candidates.len(), 1);
        let reqs = vec![q(Some(1), d.clone()), q(Some(1), vec![1.0; 3]), q(Some(1), d.clone())];
        let mut stream = c.localize_stream(tokio_stream::iter(reqs)).await.unwrap().into_inner();
        let mut answers = Vec::new();
        while let Some(r) = stream.message().await.unwrap() {
            answers.push(r);
        }
        assert_eq!(answers.len(), 3, "one answer per request");
        assert!(answers[0].error.is_none() && answers[2].error.is_none());
        let err = answers[1].error.as_ref().unwrap();
        assert_eq!(err.code, "invalid_argument");
        assert!(err.message.contains("3 values"), "{}", err.message);
        assert_eq!(answers[2].candidates[0].place_id, answers[0].candidates[0].place_id);
        // a stream that breaks after an answer (its second message does not decode) ends with
        // INVALID_ARGUMENT in its trailers, and the metrics count it so
        let mut raw = tonic::client::Grpc::new(
            tonic::transport::Endpoint::from_shared(s.grpc_url()).unwrap().connect().await.unwrap(),
        );
        raw.ready().await.unwrap();
        let path = axum::http::uri::PathAndQuery::from_static("/overlapd.v1.Places/LocalizeStream");
        let msgs = vec![prost::Message::encode_to_vec(&q(Some(1), d.clone())), vec![0x0a, 0x7f, 0x01]];
        let mut out =
            raw.streaming(tonic::Request::new(tokio_stream::iter(msgs)), path, RawCodec).await.unwrap().into_inner();
        assert!(out.message().await.unwrap().is_some(), "the first request is answered");
        let e = out.message().await.unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument, "{e:?}");
    });
    let (_, metrics) = s.http("GET", "/metrics", "text/plain", b"");
    let line = |code: &str| {
        format!("overlapd_requests_total{{transport=\"grpc\",route=\"/overlapd.v1.Places/LocalizeStream\",code=\"{code}\"}} 1")
    };
    assert!(metrics.contains(&line("ok")), "the stream that ended well: {metrics}");
    assert!(metrics.contains(&line("invalid_argument")), "the stream that broke: {metrics}");
    assert!(
        metrics.contains("overlapd_requests_total{transport=\"grpc\",route=\"/overlapd.v1.Places/Localize\",code=\"invalid_argument\"} 2"),
        "{metrics}"
    );
    s.stop();
}

/// The first bytes of a gRPC `Localize` carrying a scan of `scan_len` bytes: the frame header,
/// the map field and the scan field's tag and length, then 1 KiB of the scan.
fn localize_prefix(map: &str, scan_len: usize) -> Vec<u8> {
    fn varint(mut v: usize, out: &mut Vec<u8>) {
        while v >= 0x80 {
            out.push((v as u8 & 0x7f) | 0x80);
            v >>= 7;
        }
        out.push(v as u8);
    }
    let mut msg = vec![0x0a];
    varint(map.len(), &mut msg);
    msg.extend_from_slice(map.as_bytes());
    msg.push(0x12);
    varint(scan_len, &mut msg);
    let len = msg.len() + scan_len;
    msg.extend(std::iter::repeat_n(0u8, 1024));
    let mut out = vec![0u8];
    out.extend_from_slice(&(len as u32).to_be_bytes());
    out.extend_from_slice(&msg);
    out
}

/// A gRPC `Localize` whose body is sent only in part: the response future (grpc-status is in its
/// headers or, for a full answer, trailers) and the sender that keeps the stream open.
async fn partial_localize(
    s: &Server,
    map: &str,
    scan_len: usize,
) -> (h2::client::ResponseFuture, h2::SendStream<bytes::Bytes>, h2::client::SendRequest<bytes::Bytes>) {
    let tcp = tokio::net::TcpStream::connect(&s.grpc).await.unwrap();
    let (client, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(conn);
    let mut client = client.ready().await.unwrap();
    let req = http::Request::post(format!("http://{}/overlapd.v1.Places/Localize", s.grpc))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap();
    let (resp, mut send) = client.send_request(req, false).unwrap();
    send.send_data(localize_prefix(map, scan_len).into(), false).unwrap();
    (resp, send, client)
}

/// The gRPC status of a response: in its headers (an answer at once) or its trailers (tonic
/// reads `grpc-status` and decodes the percent-encoded `grpc-message`).
async fn grpc_status_of(resp: http::Response<h2::RecvStream>) -> tonic::Status {
    if let Some(s) = tonic::Status::from_header_map(resp.headers()) {
        return s;
    }
    let mut body = resp.into_body();
    while let Some(d) = body.data().await {
        d.unwrap();
    }
    tonic::Status::from_header_map(&body.trailers().await.unwrap().expect("trailers")).expect("a grpc-status")
}

/// With the scan queue full, a scan Localize is refused from its first bytes: 1 KiB of a
/// declared 40 MB scan is enough for RESOURCE_EXHAUSTED, at once. A scan admitted that way holds
/// its slot only while its body keeps coming (here it stops: DEADLINE_EXCEEDED after the idle
/// time), and REST does the same from Content-Length.
#[test]
fn a_scan_is_refused_before_its_body_is_read_when_the_queue_is_full() {
    let b = Backend::sled();
    let s = Server::on(&b, &["--weights", "random:7", "--queue", "1", "--stream-idle-s", "2"]);
    let scan = std::fs::read(scan_path("000000")).unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        create_map(&s, "a").await;
        // the one slot: a scan whose body never finishes
        let (held, _keep, _c1) = partial_localize(&s, "a", 40 << 20).await;
        tokio::time::sleep(Duration::from_millis(300)).await;
        let t = Instant::now();
        let (refused, _keep2, _c2) = partial_localize(&s, "a", 40 << 20).await;
        let resp = tokio::time::timeout(Duration::from_secs(1), refused)
            .await
            .expect("refused without waiting for the rest of the body")
            .unwrap();
        let st = grpc_status_of(resp).await;
        assert_eq!(st.code(), tonic::Code::ResourceExhausted, "{st:?}");
        assert!(st.message().contains("retry"), "{st:?}");
        assert!(t.elapsed() < Duration::from_secs(1));
        // REST, from Content-Length, while the slot is still held
        let http_addr = s.http.clone();
        let rest = tokio::task::spawn_blocking(move || {
            use std::io::{Read, Write};
            let mut tcp = std::net::TcpStream::connect(&http_addr).unwrap();
            tcp.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
            write!(
                tcp,
                "POST /v1/maps/a/localize HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n\
                 Content-Length: {}\r\n\r\n",
                40 << 20
            )
            .unwrap();
            tcp.write_all(&[0u8; 1024]).unwrap();
            let mut buf = vec![0u8; 4096];
            let n = tcp.read(&mut buf).expect("an answer before the body is sent");
            String::from_utf8_lossy(&buf[..n]).to_string()
        })
        .await
        .unwrap();
        assert!(rest.starts_with("HTTP/1.1 429"), "{rest}");
        assert!(rest.contains("resource_exhausted"), "{rest}");
        // the held scan's body stopped: the call ends after the idle time and frees the slot
        let resp = tokio::time::timeout(Duration::from_secs(5), held).await.expect("the held call ends").unwrap();
        let st = grpc_status_of(resp).await;
        assert_eq!(st.code(), tonic::Code::DeadlineExceeded, "{st:?}");
        assert!(st.message().contains("body stopped"), "{st:?}");
        let mut c = places_client(&s, false).await;
        let r = c
            .localize(pb::LocalizeRequest {
                map: "a".into(),
                query: Some(pb::localize_request::Query::Scan(scan.clone())),
                k: Some(1),
                ..Default::default()
            })
            .await;
        assert!(r.is_ok(), "the slot is free again: {r:?}");
    });
    s.stop();
}
