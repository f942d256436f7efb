//! A streamed scan upload: its slot, and scans described and stored as they arrive.

use super::*;

/// An open upload stream's place among --max-streams.
pub struct StreamSlot(pub(super) tokio::sync::OwnedSemaphorePermit);

/// Scans on their way into one map: each is checked, admitted and projected as it arrives (so a
/// stream holds one raw scan at a time), then described and stored in batches of [`MAX_BATCH`].
pub struct ScanIngest {
    pub(super) _stream: Option<tokio::sync::OwnedSemaphorePermit>,
    pub(super) engine: Arc<Engine>,
    pub(super) map: String,
    pub(super) wait: bool,
    pub(super) pending: Vec<(PlaceMeta, RangeImage, Option<Vec<u8>>, Admitted)>,
    pub(super) ids: Vec<u64>,
    pub(super) skipped: u64,
}

impl ScanIngest {
    /// Ties the ingest to an upload stream's slot (released when the ingest ends).
    pub fn in_stream(mut self, slot: StreamSlot) -> ScanIngest {
        self._stream = Some(slot.0);
        self
    }

    /// The map this ingest writes to.
    pub fn map(&self) -> &str {
        &self.map
    }

    /// One scan (`name` names it in errors). A (session, sequence) the map holds is skipped
    /// before any work.
    pub async fn push(&mut self, name: String, meta: PlaceMeta, bytes: Vec<u8>) -> Result<()> {
        validate_pose(&name, &meta.pose)?;
        if self.engine.already_stored(&self.map, &meta.session, meta.sequence).await? {
            self.skipped += 1;
            return Ok(());
        }
        let mut admitted = match self.engine.try_admit(bytes.len()) {
            Ok(a) => a,
            Err(e) if !self.wait => return Err(e),
            Err(_) => {
                // our own batch may hold the room we wait for: store it first
                self.flush().await?;
                self.engine.admit(bytes.len()).await?
            }
        };
        let keep = self.engine.map_record(&self.map)?.keep_geometry;
        let (img, geometry) = self.engine.prepare(name, bytes, keep).await?;
        let geometry = match geometry {
            Some(g) => Some(self.engine.stored_geometry(g).await?),
            None => None,
        };
        admitted.bytes = None;
        self.pending.push((meta, img, geometry, admitted));
        if self.pending.len() >= MAX_BATCH {
            self.flush().await?;
        }
        Ok(())
    }

    /// Describes and stores what is pending (acknowledged once durable).
    pub async fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let batch = std::mem::take(&mut self.pending);
        let mut metas = Vec::with_capacity(batch.len());
        let mut images = Vec::with_capacity(batch.len());
        let mut geometry = Vec::with_capacity(batch.len());
        let mut admitted = Vec::with_capacity(batch.len());
        for (m, i, g, a) in batch {
            metas.push(m);
            images.push(i);
            geometry.push(g);
            admitted.push(a);
        }
        let descs = self.engine.describe(images).await?;
        drop(admitted);
        for id in self.engine.add_described(&self.map, metas, descs, geometry).await? {
            match id {
                Some(id) => self.ids.push(id),
                None => self.skipped += 1,
            }
        }
        Ok(())
    }

    /// Stores the rest; the new place ids in order and how many scans were skipped.
    pub async fn finish(mut self) -> Result<(Vec<u64>, u64)> {
        self.flush().await?;
        Ok((std::mem::take(&mut self.ids), self.skipped))
    }
}
