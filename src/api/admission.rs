//! Scan admission at the gRPC door: a `Localize` carrying a scan is admitted (or refused with
//! RESOURCE_EXHAUSTED) from the first bytes of its body, before the megabytes of the scan are
//! read, so a client retrying refused scans costs the server a few bytes per refusal rather than
//! a whole message read and decoded on the async runtime's workers.
//!
//! The layer peeks at the gRPC frame header and the leading protobuf fields of
//! `LocalizeRequest` (`map = 1`, then the `scan = 2` bytes field's tag and length). When it finds
//! a scan, it takes an engine admission for the scan's size and hands it to the handler in the
//! request's extensions ([`PreAdmitted`]); everything else (descriptor queries, compressed
//! messages, fields in another order) passes through untouched and is admitted by the engine as
//! before. A scan admitted here holds its slot while its body arrives, so a body that stops (nothing
//! of it for the stream idle time) fails the call, freeing the slot.

use crate::engine::{Admitted, Engine};
use bytes::{Bytes, BytesMut};
use http_body::{Body, Frame};
use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};

/// The one unary method whose request can carry a scan.
const LOCALIZE: &str = "/overlapd.v1.Places/Localize";

/// Bytes of the body read before deciding: the frame header, a valid map name (at most 64
/// bytes) and the scan field's tag and length fit well inside.
const PEEK: usize = 256;

/// What the first bytes of a `Localize` request body say.
#[derive(Debug, PartialEq, Eq)]
pub enum Peek {
    /// A scan of this many bytes.
    Scan(usize),
    /// Not a scan (a descriptor query), or cannot tell from a prefix (compressed, another field
    /// order, malformed): the handler decides, as without the layer.
    Other,
    /// More bytes are needed.
    More,
}

/// A protobuf varint at the start of a slice.
enum Varint {
    /// (value, bytes used)
    Done(u64, usize),
    /// The slice ends first.
    Short,
    /// Longer than 10 bytes: malformed.
    Bad,
}

fn varint(b: &[u8]) -> Varint {
    let mut v = 0u64;
    for (i, byte) in b.iter().enumerate().take(10) {
        v |= u64::from(byte & 0x7f) << (7 * i);
        if byte & 0x80 == 0 {
            return Varint::Done(v, i + 1);
        }
    }
    if b.len() >= 10 {
        Varint::Bad
    } else {
        Varint::Short
    }
}

/// Classifies a `Localize` body from its first bytes (`complete`: the body has no more).
pub fn peek(b: &[u8], complete: bool) -> Peek {
    let more = if complete || b.len() >= PEEK { Peek::Other } else { Peek::More };
    if b.len() < 5 {
        return more;
    }
    if b[0] != 0 {
        return Peek::Other; // compressed: its fields cannot be read from a prefix
    }
    let len = u32::from_be_bytes([b[1], b[2], b[3], b[4]]) as usize;
    let msg = &b[5..b.len().min(5 + len)];
    let mut at = 0;
    while at < msg.len() {
        let tag = match varint(&msg[at..]) {
            Varint::Done(v, n) => {
                at += n;
                v
            }
            Varint::Short => return more,
            Varint::Bad => return Peek::Other,
        };
        let (field, wire) = (tag >> 3, tag & 7);
        if field == 3 {
            return Peek::Other; // a descriptor query
        }
        match wire {
            0 | 2 => {
                let v = match varint(&msg[at..]) {
                    Varint::Done(v, n) => {
                        at += n;
                        v
                    }
                    Varint::Short => return more,
                    Varint::Bad => return Peek::Other,
                };
                if wire == 2 {
                    let Ok(v) = usize::try_from(v) else { return Peek::Other };
                    if field == 2 {
                        return Peek::Scan(v);
                    }
                    at = at.saturating_add(v);
                }
            }
            1 => at += 8,
            5 => at += 4,
            _ => return Peek::Other, // malformed: tonic's decoder says so
        }
    }
    if msg.len() == len {
        Peek::Other // the whole message and no scan field
    } else {
        more
    }
}

/// An admission taken at the door, for the handler to take over.
#[derive(Clone)]
pub struct PreAdmitted(Arc<Mutex<Option<Admitted>>>);

impl PreAdmitted {
    /// The admission, once (a second call gets None).
    pub fn take(&self) -> Option<Admitted> {
        self.0.lock().unwrap().take()
    }
}

/// The layer, on the gRPC server.
#[derive(Clone)]
pub struct ScanAdmissionLayer(pub Arc<Engine>);

impl<S> tower::Layer<S> for ScanAdmissionLayer {
    type Service = ScanAdmission<S>;
    fn layer(&self, inner: S) -> ScanAdmission<S> {
        ScanAdmission { inner, engine: self.0.clone() }
    }
}

#[derive(Clone)]
pub struct ScanAdmission<S> {
    inner: S,
    engine: Arc<Engine>,
}

type BoxError = Box<dyn std::error::Error + Send + Sync>;

impl<S, RB> tower::Service<http::Request<tonic::body::Body>> for ScanAdmission<S>
where
    S: tower::Service<http::Request<tonic::body::Body>, Response = http::Response<RB>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send,
    RB: Default + Send + 'static,
{
    type Response = http::Response<RB>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<tonic::body::Body>) -> Self::Future {
        // the service that was made ready serves this call (tower's clone-and-swap)
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        if req.uri().path() != LOCALIZE {
            return Box::pin(inner.call(req));
        }
        let engine = self.engine.clone();
        Box::pin(async move {
            let (mut parts, mut body) = req.into_parts();
            let mut head = BytesMut::new();
            let mut held: VecDeque<Result<Frame<Bytes>, tonic::Status>> = VecDeque::new();
            let mut ended = false;
            let verdict = loop {
                match peek(&head, ended) {
                    Peek::More => {}
                    v => break v,
                }
                match std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await {
                    Some(Ok(f)) => match f.into_data() {
                        Ok(d) => {
                            head.extend_from_slice(&d);
                            held.push_back(Ok(Frame::data(d)));
                        }
                        Err(trailers) => {
                            held.push_back(Ok(trailers));
                            ended = true;
                        }
                    },
                    Some(Err(e)) => {
                        held.push_back(Err(e));
                        ended = true;
                    }
                    None => ended = true,
                }
            };
            let mut deadline = None;
            if let Peek::Scan(len) = verdict {
                match engine.try_admit(len) {
                    Ok(a) => {
                        parts.extensions.insert(PreAdmitted(Arc::new(Mutex::new(Some(a)))));
                        deadline = Some(engine.stream_idle());
                    }
                    // refused: the rest of the body is never read
                    Err(e) => return Ok(super::grpc_status(&e).into_http()),
                }
            }
            let body = Replay { held, rest: body, ended, idle: deadline.map(|d| (d, Box::pin(tokio::time::sleep(d)))) };
            inner.call(http::Request::from_parts(parts, tonic::body::Body::new(body))).await
        })
    }
}

/// The body again: the frames read while peeking, then the rest; with `idle`, the rest fails
/// when nothing of it arrives for that long.
struct Replay {
    held: VecDeque<Result<Frame<Bytes>, tonic::Status>>,
    rest: tonic::body::Body,
    ended: bool,
    idle: Option<(std::time::Duration, Pin<Box<tokio::time::Sleep>>)>,
}

impl Body for Replay {
    type Data = Bytes;
    type Error = BoxError;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, BoxError>>> {
        let this = &mut *self;
        if let Some(f) = this.held.pop_front() {
            return Poll::Ready(Some(f.map_err(Into::into)));
        }
        if this.ended {
            return Poll::Ready(None);
        }
        let r = Pin::new(&mut this.rest).poll_frame(cx);
        match &r {
            Poll::Ready(None) | Poll::Ready(Some(Err(_))) => this.ended = true,
            Poll::Ready(Some(Ok(_))) => {
                if let Some((idle, sleep)) = this.idle.as_mut() {
                    sleep.as_mut().reset(tokio::time::Instant::now() + *idle);
                }
            }
            Poll::Pending => {
                if let Some((idle, sleep)) = this.idle.as_mut() {
                    if sleep.as_mut().poll(cx).is_ready() {
                        this.ended = true;
                        return Poll::Ready(Some(Err(tonic::Status::deadline_exceeded(format!(
                            "the scan was admitted but its body stopped: nothing of it arrived for {} s \
                             (--stream-idle-s)",
                            idle.as_secs()
                        ))
                        .into())));
                    }
                }
            }
        }
        r.map(|o| o.map(|f| f.map_err(Into::into)))
    }

    fn is_end_stream(&self) -> bool {
        self.held.is_empty() && (self.ended || self.rest.is_end_stream())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A gRPC frame of a `LocalizeRequest` built by prost.
    fn framed(r: &crate::api::pb::LocalizeRequest) -> Vec<u8> {
        use prost::Message;
        let m = r.encode_to_vec();
        let mut out = vec![0u8];
        out.extend_from_slice(&(m.len() as u32).to_be_bytes());
        out.extend_from_slice(&m);
        out
    }

    #[test]
    fn a_scan_is_found_from_a_prefix_and_a_descriptor_is_not_one() {
        use crate::api::pb::{self, localize_request::Query};
        let scan = pb::LocalizeRequest {
            map: "city".into(),
            query: Some(Query::Scan(vec![7u8; 100_000])),
            k: Some(5),
            ..Default::default()
        };
        let b = framed(&scan);
        for cut in [0, 3, 5, 8, 11, 12, 14] {
            assert_eq!(peek(&b[..cut], false), Peek::More, "cut at {cut}");
        }
        assert_eq!(peek(&b[..15], false), Peek::Scan(100_000));
        assert_eq!(peek(&b[..300], false), Peek::Scan(100_000));
        let desc = pb::LocalizeRequest {
            map: "city".into(),
            query: Some(Query::Descriptor(pb::DescriptorQuery { values: vec![0.0625; 256], fingerprint: "f".into() })),
            ..Default::default()
        };
        let b = framed(&desc);
        assert_eq!(peek(&b[..12], false), Peek::Other);
        // no query at all, complete: not a scan
        let none = framed(&pb::LocalizeRequest { map: "m".into(), k: Some(3), ..Default::default() });
        assert_eq!(peek(&none, true), Peek::Other);
        assert_eq!(peek(&none, false), Peek::Other, "the whole message is there");
    }

    #[test]
    fn compressed_malformed_and_hostile_prefixes_pass_to_the_handler() {
        // compressed flag
        assert_eq!(peek(&[1, 0, 0, 0, 9, 0x12, 0x05], false), Peek::Other);
        // wire type 7 does not exist
        assert_eq!(peek(&[0, 0, 0, 0, 9, 0x0f, 0x05], false), Peek::Other);
        // a 20 KB map name: the scan field is past the peek window
        let long = crate::api::pb::LocalizeRequest {
            map: "x".repeat(20_000),
            query: Some(crate::api::pb::localize_request::Query::Scan(vec![1; 10])),
            ..Default::default()
        };
        let b = framed(&long);
        assert_eq!(peek(&b[..PEEK], false), Peek::Other);
        // a varint that never ends
        assert_eq!(
            peek(&[0, 0, 0, 1, 0, 0x12, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff], false),
            Peek::Other
        );
        // an empty body
        assert_eq!(peek(&[], true), Peek::Other);
        // a scan length beyond any message: still a scan, of that size (the engine's byte budget
        // and tonic's message limit refuse it)
        assert_eq!(
            peek(&[0, 0xff, 0xff, 0xff, 0xff, 0x12, 0xff, 0xff, 0xff, 0xff, 0x0f], false),
            Peek::Scan(0xffff_ffff)
        );
    }
}
