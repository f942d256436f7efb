//! gRPC `overlapd.v1`: Maps and Places over the engine.

use super::grpc_status;
use super::pb::{self, maps_server::Maps, places_server::Places};
use crate::engine::{Admitted, Engine, LocalizeOptions, Localized};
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
        keep_geometry: m.keep_geometry,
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

fn pose_check_pb(p: &crate::engine::PoseCheck) -> pb::PoseCheck {
    let r = p.registration.as_ref();
    pb::PoseCheck {
        registered: r.is_some(),
        verified: p.verified,
        reason: p.reason.clone().unwrap_or_default(),
        pose: p.map_pose.map(|m| m.to_vec()).unwrap_or_default(),
        relative_pose: r.map(|r| crate::pose::se3::to_rows(&r.relative).to_vec()).unwrap_or_default(),
        fitness: r.map_or(0.0, |r| r.fitness),
        rmse: r.map_or(0.0, |r| r.rmse),
        converged: r.is_some_and(|r| r.converged),
        iterations: r.map_or(0, |r| r.iterations),
        inliers: r.map_or(0, |r| r.inliers as u32),
        yaw_guess_deg: r.map_or(0.0, |r| r.yaw_guess_deg),
        guess_offset_m: r.map_or(0.0, |r| r.guess_offset_m),
        constraint: r.map_or(0.0, |r| r.constraint),
        information: r.map(|r| r.information.to_vec()).unwrap_or_default(),
    }
}

fn localized_pb(l: Localized) -> pb::LocalizeResponse {
    let estimate = l.estimate().and_then(|c| {
        let p = c.pose.as_ref()?;
        Some(pb::PoseEstimate {
            place_id: c.place_id,
            pose: p.map_pose?.to_vec(),
            fitness: p.registration.as_ref()?.fitness,
            verified: p.verified,
        })
    });
    pb::LocalizeResponse {
        error: None,
        estimate,
        candidates: l
            .candidates
            .into_iter()
            .map(|c| pb::Candidate {
                place_id: c.place_id,
                distance: c.distance,
                meta: Some(meta_pb(&c.meta)),
                pose: c.pose.as_ref().map(pose_check_pb),
            })
            .collect(),
    }
}

#[tonic::async_trait]
impl Maps for Service {
    async fn create_map(&self, r: Request<pb::CreateMapRequest>) -> Result<Response<pb::Map>, Status> {
        let r = r.into_inner();
        let (m, n) = self
            .engine
            .create_map(&r.name, &r.fingerprint, r.keep_geometry.unwrap_or(true))
            .await
            .map_err(|e| grpc_status(&e))?;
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
        pose: r.estimate_pose,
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
    Ok(localized_pb(c))
}

/// Closures as the gRPC reply.
pub fn closures_pb(c: Vec<crate::engine::Closure>, st: &crate::engine::ClosureStats) -> pb::ClosuresResponse {
    pb::ClosuresResponse {
        g2o: crate::engine::g2o_edges(&c),
        places: st.places as u64,
        searched: st.searched as u64,
        last_place: st.last_place,
        registered: st.registered as u64,
        without_geometry: st.without_geometry as u64,
        unsupported: st.unsupported as u64,
        inconsistent: st.inconsistent as u64,
        closures: c
            .into_iter()
            .map(|c| pb::Closure {
                from_place: c.from,
                to_place: c.to,
                relative_pose: c.relative.to_vec(),
                information: c.information.to_vec(),
                fitness: c.fitness,
                rmse: c.rmse,
                distance: c.distance,
                support: c.support as u32,
            })
            .collect(),
    }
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
            .map(|(i, e)| {
                let cloud = (!e.cloud.is_empty()).then_some(e.cloud);
                Ok((meta_from(e.meta, &format!("entry {i}"))?, e.descriptor, cloud))
            })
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
                            estimate: None,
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

    async fn closures(&self, r: Request<pb::ClosuresRequest>) -> Result<Response<pb::ClosuresResponse>, Status> {
        let r = r.into_inner();
        let p = crate::engine::ClosureParams::given(crate::engine::ClosureOptions {
            k: r.k.map(|k| k as usize),
            min_gap: r.min_gap,
            max_distance: r.max_distance,
            min_support: r.min_support.map(|s| s as usize),
            radius_m: r.radius_m,
            after: r.after,
            max_drift: r.max_drift,
        });
        let (c, st) = self.engine.closures(&r.map, &p).await.map_err(|e| grpc_status(&e))?;
        Ok(Response::new(closures_pb(c, &st)))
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
