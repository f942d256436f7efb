//! The inference pool: scans decoded and checked, gathered into batches, described off the
//! async runtime at a lower priority, its workspace freed when idle.

use super::*;

/// Gives memory freed by the allocator back to the system (glibc keeps freed heap pages
/// otherwise, so the process stays at its overload size).
pub(super) fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free pages of the allocator's own heaps to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Lowers the calling thread's scheduling priority (Linux: nice is per thread): inference is
/// batch work, and a descriptor search should not wait behind it for a core.
pub fn lower_thread_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: setpriority on the calling thread (who = 0) changes only its nice value.
    unsafe {
        libc::setpriority(libc::PRIO_PROCESS, 0, 10);
    }
}

/// The inference worker frees its workspace after this long without a job.
pub(super) const WORKSPACE_IDLE: Duration = Duration::from_secs(1);

pub(super) type Job = (Vec<RangeImage>, tokio::sync::oneshot::Sender<Result<Vec<Descriptor>>>);

/// The fewest pixels a scan must fill within max range (the rule is the scan module's).
pub const MIN_RANGE_PIXELS: usize = scan::MIN_RANGE_PIXELS;

/// A scan's bytes (KITTI .bin, PCD or a .npy range image, by content) decoded and turned into the
/// model's input; refused when it fills fewer than [`MIN_RANGE_PIXELS`] pixels.
pub(super) fn prepare_scan(
    model: &Model,
    limits: &scan::DecodeLimits,
    name: &str,
    bytes: &[u8],
    geometry: Option<&crate::pose::GeometryParams>,
) -> Result<(RangeImage, Option<crate::pose::Geometry>)> {
    use crate::pose::Geometry;
    let format = ScanFormat::of_body(name, bytes)?;
    let decoded = scan::decode(name, bytes, format, limits)?;
    let geometry = geometry.map(|p| {
        let p = crate::pose::GeometryParams { max_range: p.max_range.min(model.preprocess.max_range), ..*p };
        match &decoded {
            scan::Decoded::Cloud(c) => Geometry::from_cloud(c, &p),
            scan::Decoded::Image(img) => Geometry::from_range_image(img, &model.preprocess.sensor, &p),
        }
    });
    let img = model.preprocess.image(name, decoded)?;
    model.preprocess.check_usable(name, &img)?;
    Ok((img, geometry))
}

/// Takes jobs, gathers concurrent ones into batches of up to [`MAX_BATCH`] images, describes them.
///
/// The workspace of a batch of 16 kitti64 images is several hundred MB; it is kept while jobs
/// keep coming and released after [`WORKSPACE_IDLE`] without one, so the process returns to its
/// idle size after an overload.
pub(super) fn inference_worker(model: Arc<Model>, rx: Receiver<Job>, stats: Arc<EngineStats>) {
    use std::sync::mpsc::RecvTimeoutError;
    let mut ws = Workspace::default();
    loop {
        let first = match rx.recv_timeout(WORKSPACE_IDLE) {
            Ok(j) => j,
            Err(RecvTimeoutError::Timeout) => {
                ws = Workspace::default();
                release_freed_memory();
                match rx.recv() {
                    Ok(j) => j,
                    Err(_) => return,
                }
            }
            Err(RecvTimeoutError::Disconnected) => return,
        };
        let mut jobs = vec![first];
        let mut n = jobs[0].0.len();
        while n < MAX_BATCH {
            match rx.try_recv() {
                Ok(j) => {
                    n += j.0.len();
                    jobs.push(j);
                }
                Err(_) => break,
            }
        }
        let t = Instant::now();
        let images: Vec<&RangeImage> = jobs.iter().flat_map(|j| j.0.iter()).collect();
        let result = model.describe(&images, &mut ws);
        stats.inference_scans.inc_by(images.len() as u64);
        stats.inference_seconds.inc_by(t.elapsed().as_secs_f64());
        stats.batch_size.observe(images.len() as f64);
        stats.batch_seconds.observe(t.elapsed().as_secs_f64());
        match result {
            Ok(all) => {
                let mut it = all.into_iter();
                for (imgs, reply) in jobs {
                    let mine: Vec<Descriptor> = it.by_ref().take(imgs.len()).collect();
                    let _ = reply.send(Ok(mine));
                }
            }
            Err(e) => {
                let msg = e.to_string();
                for (_, reply) in jobs {
                    let _ = reply.send(Err(Error::Internal(msg.clone())));
                }
            }
        }
    }
}
