//! Versioned binary records: a version byte, then little-endian fields. Keys are big-endian so
//! prefix scans list places in id order.

use crate::error::{Error, Result};
use crate::model::DESC_DIM;
use serde::{Deserialize, Serialize};

/// Record format version written by this build.
pub const RECORD_VERSION: u8 = 1;

/// Where and when a place was observed.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
pub struct PlaceMeta {
    pub session: String,
    pub vehicle: String,
    pub sequence: u64,
    pub timestamp_ms: i64,
    /// 4x4 rigid transform, row-major.
    pub pose: [f64; 16],
}

/// A stored place.
#[derive(Clone, Debug, PartialEq)]
pub struct PlaceRecord {
    pub id: u64,
    pub map_id: u32,
    pub created_ms: i64,
    pub meta: PlaceMeta,
    pub descriptor: Vec<f32>,
}

/// A stored map.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MapRecord {
    pub id: u32,
    pub name: String,
    pub created_ms: i64,
    pub fingerprint: String,
    pub fingerprint_id: String,
    /// Whether the map stores its places' geometry (records before schema 2: true).
    #[serde(default = "yes")]
    pub keep_geometry: bool,
}

fn yes() -> bool {
    true
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let s = self.b.get(self.pos..self.pos + n).ok_or_else(|| Error::Store("truncated record".into()))?;
        self.pos += n;
        Ok(s)
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn i64(&mut self) -> Result<i64> {
        Ok(i64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn str(&mut self) -> Result<String> {
        let n = self.u32()? as usize;
        String::from_utf8(self.take(n)?.to_vec()).map_err(|_| Error::Store("record string is not UTF-8".into()))
    }
}

impl PlaceRecord {
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(1 + 4 + 8 + 8 + 8 + 128 + DESC_DIM * 4 + 32);
        out.push(RECORD_VERSION);
        out.extend_from_slice(&self.id.to_le_bytes());
        out.extend_from_slice(&self.map_id.to_le_bytes());
        out.extend_from_slice(&self.created_ms.to_le_bytes());
        out.extend_from_slice(&self.meta.sequence.to_le_bytes());
        out.extend_from_slice(&self.meta.timestamp_ms.to_le_bytes());
        for v in &self.meta.pose {
            out.extend_from_slice(&v.to_le_bytes());
        }
        put_str(&mut out, &self.meta.session);
        put_str(&mut out, &self.meta.vehicle);
        out.extend_from_slice(&(self.descriptor.len() as u32).to_le_bytes());
        for v in &self.descriptor {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<PlaceRecord> {
        match bytes.first() {
            Some(&RECORD_VERSION) => {}
            Some(v) => {
                return Err(Error::Store(format!(
                    "place record version {v} is newer than this build reads ({RECORD_VERSION})"
                )))
            }
            None => return Err(Error::Store("empty place record".into())),
        }
        let mut r = Reader { b: bytes, pos: 1 };
        let id = r.u64()?;
        let map_id = r.u32()?;
        let created_ms = r.i64()?;
        let sequence = r.u64()?;
        let timestamp_ms = r.i64()?;
        let mut pose = [0f64; 16];
        for p in pose.iter_mut() {
            *p = r.f64()?;
        }
        let session = r.str()?;
        let vehicle = r.str()?;
        let n = r.u32()? as usize;
        let descriptor = r.take(n * 4)?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        Ok(PlaceRecord {
            id,
            map_id,
            created_ms,
            meta: PlaceMeta { session, vehicle, sequence, timestamp_ms, pose },
            descriptor,
        })
    }
}

impl MapRecord {
    pub fn encode(&self) -> Vec<u8> {
        let mut out = vec![RECORD_VERSION];
        out.extend_from_slice(&serde_json::to_vec(self).expect("map record serializes"));
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<MapRecord> {
        match bytes.first() {
            Some(&RECORD_VERSION) => {
                serde_json::from_slice(&bytes[1..]).map_err(|e| Error::Store(format!("map record: {e}")))
            }
            Some(v) => {
                Err(Error::Store(format!("map record version {v} is newer than this build reads ({RECORD_VERSION})")))
            }
            None => Err(Error::Store("empty map record".into())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn place_round_trip_and_version_check() {
        let mut pose = [0f64; 16];
        pose[0] = 1.0;
        pose[3] = -2.5;
        let p = PlaceRecord {
            id: 42,
            map_id: 7,
            created_ms: 1_700_000_000_000,
            meta: PlaceMeta {
                session: "drive-1".into(), vehicle: "car-ä".into(), sequence: 9, timestamp_ms: -5, pose
            },
            descriptor: (0..256).map(|i| i as f32 * 0.5).collect(),
        };
        let b = p.encode();
        assert_eq!(PlaceRecord::decode(&b).unwrap(), p);
        let mut newer = b.clone();
        newer[0] = 2;
        assert!(PlaceRecord::decode(&newer).unwrap_err().to_string().contains("newer"));
        assert!(PlaceRecord::decode(&b[..b.len() - 1]).is_err());
    }
}
