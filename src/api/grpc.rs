//! gRPC `overlapd.v1`: Maps and Places over the engine.

use super::grpc_status;
use super::pb::{self, maps_server::Maps, places_server::Places};
use crate::engine::{Admitted, Candidate, Engine, LocalizeOptions};
use crate::error::Error;
use crate::store::{MapRecord, PlaceMeta, PlaceRecord};
use std::pin::Pin;
use std::sync::Arc;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

/// Both services share the engine.
#[derive(Clone)]
pub struct Service {
    pub engine: Arc<Engine>,
}

fn map_pb(m: &MapRecord, places: u64) -> pb::Map {
    pb::Map {
        name: m.name.clone(),
        created_ms: m.created_ms,
        fingerprint: m.fingerprint.clone(),
        fingerprint_id: m.fingerprint_id.clone(),
        places,
    }
}

pub fn meta_pb(m: &PlaceMeta) -> pb::PlaceMeta {
    pb::PlaceMeta {
        session: m.session.clone(),
        vehicle: m.vehicle.clone(),
        sequence: m.sequence,
        timestamp_ms: m.timestamp_ms,
        pose: m.pose.to_vec(),
    }
}

/// A request's meta as the engine's; the pose is checked by the engine.
fn meta_from(m: Option<pb::PlaceMeta>, what: &str) -> Result<PlaceMeta, Status> {
    let m = m.ok_or_else(|| Status::invalid_argument(format!("{what}: meta is required (session, sequence, pose)")))?;
    let pose = crate::engine::validate_pose(what, &m.pose).map_err(|e| grpc_status(&e))?;
    Ok(PlaceMeta { session: m.session, vehicle: m.vehicle, sequence: m.sequence, timestamp_ms: m.timestamp_ms, pose })
}

fn place_pb(map: String, p: PlaceRecord, with_descriptor: bool) -> pb::Place {
    pb::Place {
        id: p.id,
        map,
        meta: Some(meta_pb(&p.meta)),
        created_ms: p.created_ms,
        descriptor: if with_descriptor { p.descriptor } else { Vec::new() },
    }
}

fn candidates_pb(c: Vec<Candidate>) -> pb::LocalizeResponse {
    pb::LocalizeResponse {
        error: None,
        candidates: c
            .into_iter()
            .map(|c| pb::Candidate { place_id: c.place_id, distance: c.distance, meta: Some(meta_pb(&c.meta)) })
            .collect(),
    }
}

#[tonic::async_trait]
impl Maps for Service {
    async fn create_map(&self, r: Request<pb::CreateMapRequest>) -> Result<Response<pb::Map>, Status> {
        let r = r.into_inner();
        let (m, n) = self.engine.create_map(&r.name, &r.fingerprint).await.map_err(|e| grpc_status(&e))?;
        Ok(Response::new(map_pb(&m, n)))
    }

    async fn get_map(&self, r: Request<pb::GetMapRequest>) -> Result<Response<pb::Map>, Status> {
        let (m, n) = self.engine.get_map(&r.into_inner().name).map_err(|e| grpc_status(&e))?;
        Ok(Response::new(map_pb(&m, n)))
    }

    async fn list_maps(&self, _r: Request<pb::ListMapsRequest>) -> Result<Response<pb::ListMapsResponse>, Status> {
        Ok(Response::new(pb::ListMapsResponse {
            maps: self.engine.list_maps().iter().map(|(m, n)| map_pb(m, *n)).collect(),
        }))
    }

    async fn delete_map(&self, r: Request<pb::DeleteMapRequest>) -> Result<Response<pb::DeleteMapResponse>, Status> {
        let name = r.into_inner().name;
        let n = self.engine.delete_map(&name).await.map_err(|e| grpc_status(&e))?;
        Ok(Response::new(pb::DeleteMapResponse { places_deleted: n }))
    }
}

/// Options of a localize request.
fn options(r: &pb::LocalizeRequest) -> LocalizeOptions {
    LocalizeOptions {
        k: r.k.map(|k| k as usize),
        prior: r.prior.as_ref().map(|p| crate::engine::Prior { x: p.x, y: p.y, radius_m: p.radius_m }),
        exclude_session: (!r.exclude_session.is_empty()).then(|| r.exclude_session.clone()),
        loop_exclusion: r.loop_exclusion.as_ref().map(|l| crate::engine::LoopExclusion {
            session: l.session.clone(),
            sequence: l.sequence,
            within: l.within,
        }),
    }
}

async fn localize_one(
    engine: &Arc<Engine>,
    r: pb::LocalizeRequest,
    pre: Option<Admitted>,
) -> crate::Result<pb::LocalizeResponse> {
    let opts = options(&r);
    let c = match r.query {
        Some(pb::localize_request::Query::Scan(bytes)) => engine.localize_scan(&r.map, bytes, &opts, pre).await,
        Some(pb::localize_request::Query::Descriptor(d)) => {
            engine.localize_descriptor(&r.map, d.values, d.fingerprint, opts.clone()).await
        }
        None => return Err(Error::invalid("localize", "needs a scan or a descriptor")),
    }?;
    Ok(candidates_pb(c))
}

type LocalizeStream = Pin<Box<dyn Stream<Item = Result<pb::LocalizeResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Places for Service {
    async fn upload_scans(
        &self,
        r: Request<Streaming<pb::ScanUpload>>,
    ) -> Result<Response<pb::UploadScansResponse>, Status> {
        let status = |e: Error| grpc_status(&e);
        // refused before a byte of it is read when --max-streams are open
        let mut slot = Some(self.engine.open_stream().map_err(status)?);
        let mut stream = r.into_inner();
        let idle = self.engine.stream_idle();
        // each scan is checked, admitted and projected as it arrives: the stream holds one raw
        // scan at a time; described scans are stored in batches, so a crash loses at most the
        // batch in flight and every acknowledged place is durable
        let mut ingest: Option<crate::engine::ScanIngest> = None;
        let mut k = 0usize;
        loop {
            let msg = match tokio::time::timeout(idle, stream.next()).await {
                Ok(Some(m)) => m?,
                Ok(None) => break,
                Err(_) => {
                    return Err(Status::deadline_exceeded(format!(
                        "UploadScans: no message for {} s after scan {k}; idle streams are closed (the scans stored so far stay stored, a new upload skips them)",
                        idle.as_secs()
                    )))
                }
            };
            let name = format!("scan {k}");
            let ing = match &mut ingest {
                Some(ing) => {
                    if !msg.map.is_empty() && msg.map != ing.map() {
                        return Err(Status::invalid_argument(format!(
                            "{name} names map {} but this stream uploads to map {}: one stream, one map",
                            super::shown(&msg.map),
                            ing.map()
                        )));
                    }
                    ing
                }
                None => {
                    if msg.map.is_empty() {
                        return Err(Status::invalid_argument("the first ScanUpload must name the map"));
                    }
                    let ing = self.engine.begin_scans(&msg.map, true).map_err(status)?;
                    ingest.insert(ing.in_stream(slot.take().expect("one slot per stream")))
                }
            };
            let meta = meta_from(msg.meta, &name)?;
            ing.push(name, meta, msg.scan).await.map_err(status)?;
            k += 1;
        }
        let (ids, skipped) = match ingest {
            Some(ing) => ing.finish().await.map_err(status)?,
            None => (Vec::new(), 0),
        };
        Ok(Response::new(pb::UploadScansResponse { place_ids: ids, skipped }))
    }

    async fn add_descriptors(
        &self,
        r: Request<pb::AddDescriptorsRequest>,
    ) -> Result<Response<pb::AddDescriptorsResponse>, Status> {
        let r = r.into_inner();
        let entries = r
            .entries
            .into_iter()
            .enumerate()
            .map(|(i, e)| Ok((meta_from(e.meta, &format!("entry {i}"))?, e.descriptor)))
            .collect::<Result<Vec<_>, Status>>()?;
        let got = self.engine.add_descriptors(&r.map, &r.fingerprint, entries).await.map_err(|e| grpc_status(&e))?;
        let skipped = got.iter().filter(|i| i.is_none()).count() as u64;
        Ok(Response::new(pb::AddDescriptorsResponse { place_ids: got.into_iter().flatten().collect(), skipped }))
    }

    async fn localize(&self, r: Request<pb::LocalizeRequest>) -> Result<Response<pb::LocalizeResponse>, Status> {
        // a scan the admission layer let in before its body was read
        let pre = r.extensions().get::<super::admission::PreAdmitted>().and_then(|p| p.take());
        Ok(Response::new(localize_one(&self.engine, r.into_inner(), pre).await.map_err(|e| grpc_status(&e))?))
    }

    type LocalizeStreamStream = LocalizeStream;

    async fn localize_stream(
        &self,
        r: Request<Streaming<pb::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        let mut input = r.into_inner();
        let engine = self.engine.clone();
        let out = async_stream(move |tx| async move {
            // a request that fails gets an answer carrying its error, and the stream goes on;
            // only a broken stream (transport, undecodable message) ends it
            while let Some(req) = input.next().await {
                let reply = match req {
                    Ok(req) => Ok(localize_one(&engine, req, None).await.unwrap_or_else(|e| {
                        let status = grpc_status(&e);
                        pb::LocalizeResponse {
                            candidates: Vec::new(),
                            error: Some(pb::LocalizeError {
                                code: super::error_code(&e).to_string(),
                                message: status.message().to_string(),
                            }),
                        }
                    })),
                    Err(e) => Err(e),
                };
                let stop = reply.is_err();
                if tx.send(reply).await.is_err() || stop {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(out)))
    }

    async fn get_place(&self, r: Request<pb::GetPlaceRequest>) -> Result<Response<pb::Place>, Status> {
        let r = r.into_inner();
        let (map, p) = self.engine.get_place(r.id).await.map_err(|e| grpc_status(&e))?;
        Ok(Response::new(place_pb(map, p, r.include_descriptor)))
    }

    async fn list_places(&self, r: Request<pb::ListPlacesRequest>) -> Result<Response<pb::ListPlacesResponse>, Status> {
        let r = r.into_inner();
        // proto3: 0 is unset
        let limit = (r.limit != 0).then_some(r.limit as usize);
        let (page, next) = self.engine.list_places(&r.map, r.cursor, limit).await.map_err(|e| grpc_status(&e))?;
        Ok(Response::new(pb::ListPlacesResponse {
            places: page.into_iter().map(|p| place_pb(r.map.clone(), p, false)).collect(),
            next_cursor: next,
        }))
    }

    async fn delete_place(
        &self,
        r: Request<pb::DeletePlaceRequest>,
    ) -> Result<Response<pb::DeletePlaceResponse>, Status> {
        let id = r.into_inner().id;
        self.engine.delete_place(id).await.map_err(|e| grpc_status(&e))?;
        Ok(Response::new(pb::DeletePlaceResponse {}))
    }
}

/// A stream fed by a task through a bounded channel.
fn async_stream<F, Fut>(f: F) -> impl Stream<Item = Result<pb::LocalizeResponse, Status>>
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<pb::LocalizeResponse, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tokio::spawn(f(tx));
    tokio_stream::wrappers::ReceiverStream::new(rx)
}
