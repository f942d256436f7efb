//! Weights: `torch.save` checkpoints (`.pth`, `.pth.tar`), `.safetensors`, and the deterministic
//! `random:SEED` weights of docs/model.md. Only the tensors the forward pass uses are read; unused
//! ones (`linear*`, every `bn*`) and optimizer state never leave the file.

use super::pickle::{unpickle, TensorRef, Value};
use super::variant::Variant;
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

/// Where weights come from, as given on the command line.
#[derive(Clone, Debug, PartialEq)]
pub enum WeightsSpec {
    /// `random:SEED` or `random:SEED:VARIANT`: untrained, deterministic weights.
    Random { seed: u64, variant: Option<Variant> },
    /// A checkpoint file.
    File(PathBuf),
    /// The model compiled into the binary ([`super::shipped`]): `shipped`, the default.
    Shipped,
}

impl WeightsSpec {
    /// Parses `random:SEED[:kitti64|haomo32]` or a path.
    pub fn parse(s: &str) -> Result<Self> {
        if s.trim().is_empty() {
            return Err(Error::weights(s, "empty: expected a checkpoint path, shipped or random:SEED"));
        }
        if s == super::shipped::SPEC {
            return Ok(WeightsSpec::Shipped);
        }
        if s == "random" || s == "random:" {
            return Err(Error::weights(s, "random weights need a seed: random:SEED (for example random:7)"));
        }
        if let Some(rest) = s.strip_prefix("random:") {
            let mut parts = rest.splitn(2, ':');
            let seed_s = parts.next().unwrap_or("");
            let seed = seed_s
                .parse::<u64>()
                .map_err(|_| Error::weights(s, format!("seed {seed_s:?} is not an unsigned integer (random:SEED)")))?;
            let variant =
                match parts.next() {
                    None => None,
                    Some(v) => Some(Variant::parse(v).ok_or_else(|| {
                        Error::weights(s, format!("unknown variant {v:?}: expected kitti64 or haomo32"))
                    })?),
                };
            Ok(WeightsSpec::Random { seed, variant })
        } else {
            Ok(WeightsSpec::File(PathBuf::from(s)))
        }
    }

    /// How the spec reads in logs.
    pub fn display(&self) -> String {
        match self {
            WeightsSpec::Random { seed, variant: None } => format!("random:{seed}"),
            WeightsSpec::Random { seed, variant: Some(v) } => format!("random:{seed}:{}", v.name()),
            WeightsSpec::File(p) => p.display().to_string(),
            WeightsSpec::Shipped => format!("{}:{}", super::shipped::SPEC, super::shipped::NAME),
        }
    }
}

/// The tensors the forward pass uses, by reference name, as f32 in row-major order.
/// How a checkpoint file stores its elements.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum StorageType {
    /// 4 bytes an element: the weights as trained
    F32,
    /// 2 bytes: 11 significant bits (relative error at most 2^-11), up to 65504
    F16,
    /// 2 bytes: 8 significant bits, f32's range
    Bf16,
}

#[derive(Clone, Debug)]
pub struct Weights {
    pub variant: Variant,
    /// The spec the weights came from, for logs.
    pub source: String,
    /// True for `random:SEED`.
    pub untrained: bool,
    pub tensors: HashMap<String, Vec<f32>>,
}

impl Weights {
    /// Loads weights; for `random:SEED` without a variant, `default_variant` is used.
    pub fn load(spec: &WeightsSpec, default_variant: Variant) -> Result<Weights> {
        match spec {
            WeightsSpec::Random { seed, variant } => Ok(Self::random(*seed, variant.unwrap_or(default_variant))),
            WeightsSpec::File(path) => Self::from_file(path),
            WeightsSpec::Shipped => super::shipped::weights(),
        }
    }

    /// `random:SEED` weights for a variant (docs/model.md).
    pub fn random(seed: u64, variant: Variant) -> Weights {
        let tensors = variant
            .tensors()
            .into_iter()
            .map(|(name, shape)| {
                let v = random_tensor(&name, &shape, seed);
                (name, v)
            })
            .collect();
        Weights { variant, source: format!("random:{seed}"), untrained: true, tensors }
    }

    /// Reads a `torch.save` zip checkpoint or a `.safetensors` file, by content.
    pub fn from_file(path: &Path) -> Result<Weights> {
        if !path.exists() && path.extension().is_none() && path.to_string_lossy().starts_with("random") {
            return Err(Error::weights(
                path.display().to_string(),
                "no such file; deterministic untrained weights are random:SEED (for example random:7)",
            ));
        }
        let f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        Self::from_source(&path.display().to_string(), Box::new(f)).map_err(|e| {
            if let Error::Io { cause: source, .. } = e {
                Error::io(path, source)
            } else {
                e
            }
        })
    }

    /// Reads weights from bytes in memory (the same formats as [`Weights::from_file`]).
    pub fn from_bytes(name: &str, bytes: Vec<u8>) -> Result<Weights> {
        Self::from_source(name, Box::new(std::io::Cursor::new(bytes)))
    }

    fn from_source(name: &str, mut f: Box<dyn Source>) -> Result<Weights> {
        let name = name.to_string();
        let io = |e: std::io::Error| Error::io(&name, e);
        let mut head = [0u8; 8];
        let n = read_up_to(&mut f, &mut head).map_err(io)?;
        f.seek(SeekFrom::Start(0)).map_err(io)?;
        let mut reader: Box<dyn TensorReader> = if n >= 4 && &head[..4] == b"PK\x03\x04" {
            Box::new(PthReader::open(&name, f)?)
        } else if n == 8 && u64::from_le_bytes(head) < 100_000_000 {
            Box::new(SafetensorsReader::open(&name, f)?)
        } else if n >= 2 && head[0] == 0x80 {
            return Err(Error::weights(
                &name,
                "legacy (pre-1.6) torch.save format is not supported; re-save it with a current PyTorch or as .safetensors",
            ));
        } else {
            return Err(Error::weights(&name, "neither a torch.save zip checkpoint nor a .safetensors file"));
        };
        let names = reader.names();
        let variant = Variant::detect(names.iter().map(|s| s.as_str())).ok_or_else(|| {
            Error::weights(&name, "no conv1.weight tensor: not an OverlapTransformer checkpoint (kitti64 or haomo32)")
        })?;
        let mut tensors = HashMap::new();
        for (tname, shape) in variant.tensors() {
            let data = reader.read(&tname, &shape)?.ok_or_else(|| {
                Error::weights(
                    &name,
                    format!("tensor {tname} is missing (expected shape {shape:?} for the {} model)", variant.name()),
                )
            })?;
            if let Some(k) = data.iter().position(|v| !v.is_finite()) {
                return Err(Error::weights(&name, format!("tensor {tname} holds a non-finite value at index {k}")));
            }
            tensors.insert(tname, data);
        }
        Ok(Weights { variant, source: name, untrained: false, tensors })
    }

    /// The elementwise mean of several checkpoints of one variant (summed in f64): stochastic
    /// weight averaging (Izmailov et al., "Averaging Weights Leads to Wider Optima and Better
    /// Generalization", UAI 2018) of checkpoints taken along one run. Averaging checkpoints of
    /// different runs is allowed but meaningless; nothing here can tell them apart.
    pub fn mean(all: &[Weights]) -> Result<Weights> {
        let first = all.first().ok_or_else(|| Error::weights("average", "no checkpoints to average"))?;
        if let Some(other) = all.iter().find(|w| w.variant != first.variant) {
            return Err(Error::weights(
                &other.source,
                format!(
                    "is a {} model and {} a {} one: only checkpoints of one model average",
                    other.variant.name(),
                    first.source,
                    first.variant.name()
                ),
            ));
        }
        let n = all.len() as f64;
        let tensors = first
            .variant
            .tensors()
            .into_iter()
            .map(|(name, _)| {
                let mut acc = vec![0f64; first.get(&name).len()];
                for w in all {
                    acc.iter_mut().zip(w.get(&name)).for_each(|(a, &v)| *a += v as f64);
                }
                (name, acc.into_iter().map(|a| (a / n) as f32).collect())
            })
            .collect();
        let untrained = all.iter().all(|w| w.untrained);
        let names: Vec<&str> = all.iter().map(|w| w.source.as_str()).collect();
        Ok(Weights { variant: first.variant, source: format!("mean of {}", names.join(", ")), untrained, tensors })
    }

    /// A tensor the forward pass uses (its presence and shape were checked at load).
    pub fn get(&self, name: &str) -> &[f32] {
        self.tensors.get(name).unwrap_or_else(|| panic!("tensor {name} was not loaded"))
    }

    /// Writes the used tensors as f32 `.safetensors` with the reference names.
    pub fn save_safetensors(&self, path: &Path) -> Result<()> {
        self.save_safetensors_as(path, StorageType::F32)
    }

    /// Writes the used tensors as `.safetensors` with the reference names, each element rounded
    /// to `dtype` (to nearest, ties to even). A value that does not fit (beyond f16's 65504) is
    /// refused by tensor name rather than written as infinity.
    pub fn save_safetensors_as(&self, path: &Path, dtype: StorageType) -> Result<()> {
        let name = path.display().to_string();
        let mut bytes: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
        for (n, s) in self.variant.tensors() {
            let v = self.get(&n);
            let b: Vec<u8> = match dtype {
                StorageType::F32 => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                StorageType::F16 => {
                    if let Some(x) = v.iter().find(|x| !half::f16::from_f32(**x).is_finite()) {
                        return Err(Error::weights(&name, format!("tensor {n} holds {x}, beyond f16's range")));
                    }
                    v.iter().flat_map(|x| half::f16::from_f32(*x).to_le_bytes()).collect()
                }
                StorageType::Bf16 => v.iter().flat_map(|x| half::bf16::from_f32(*x).to_le_bytes()).collect(),
            };
            bytes.push((n, s, b));
        }
        let st = match dtype {
            StorageType::F32 => safetensors::Dtype::F32,
            StorageType::F16 => safetensors::Dtype::F16,
            StorageType::Bf16 => safetensors::Dtype::BF16,
        };
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = bytes
            .iter()
            .map(|(n, s, b)| (n.clone(), safetensors::tensor::TensorView::new(st, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize_to_file(views, None, path).map_err(|e| Error::weights(&name, e.to_string()))
    }
}

fn read_up_to(f: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        let k = f.read(&mut buf[n..])?;
        if k == 0 {
            break;
        }
        n += k;
    }
    Ok(n)
}

/// fnv1a64 of a tensor name.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

fn splitmix64_mix(mut z: u64) -> u64 {
    z ^= z >> 30;
    z = z.wrapping_mul(0xBF58476D1CE4E5B9);
    z ^= z >> 27;
    z = z.wrapping_mul(0x94D049BB133111EB);
    z ^ (z >> 31)
}

/// One `random:SEED` tensor, bit for bit as docs/model.md defines it.
pub fn random_tensor(name: &str, shape: &[usize], seed: u64) -> Vec<f32> {
    let n: usize = shape.iter().product();
    if name.ends_with("norm1.weight") || name.ends_with("norm2.weight") {
        return vec![1.0; n];
    }
    if name.ends_with("norm1.bias") || name.ends_with("norm2.bias") {
        return vec![0.0; n];
    }
    let base = fnv1a64(name.as_bytes()) ^ seed;
    let b = if shape.len() >= 2 { (3.0 / (n / shape[0]) as f64).sqrt() } else { 1.0 / (shape[0] as f64).sqrt() };
    (0..n)
        .map(|i| {
            let z = splitmix64_mix(base.wrapping_add((i as u64 + 1).wrapping_mul(0x9E3779B97F4A7C15)));
            let u = (z >> 40) as f64 / (1u64 << 24) as f64;
            ((2.0 * u - 1.0) * b) as f32
        })
        .collect()
}

/// A checkpoint format: the names it holds, and one tensor as f32 on request. The declared
/// shape is checked against the model's before any data is read, so a hostile shape never
/// sizes an allocation.
trait TensorReader {
    fn names(&self) -> Vec<String>;
    fn read(&mut self, name: &str, expected: &[usize]) -> Result<Option<Vec<f32>>>;
}

/// The most bytes `data.pkl` may inflate to (a state_dict's is a few KB).
const MAX_PICKLE_BYTES: u64 = 64 << 20;

fn shape_error(name: &str, found: &[usize], expected: &[usize]) -> String {
    format!("tensor {name} has shape {found:?}, expected {expected:?}")
}

fn decode_elements(src: &str, tname: &str, dtype: &str, bytes: &[u8]) -> Result<Vec<f32>> {
    let bad = |m: String| Error::weights(src, format!("tensor {tname}: {m}"));
    Ok(match dtype {
        "F32" | "Float" => bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        "F16" | "Half" => bytes.chunks_exact(2).map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
        "BF16" | "BFloat16" => {
            bytes.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect()
        }
        "F64" | "Double" => bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
        other => return Err(bad(format!("dtype {other} is not a float type (f32, f16, bf16, f64)"))),
    })
}

fn element_size(dtype: &str) -> usize {
    match dtype {
        "F16" | "Half" | "BF16" | "BFloat16" | "Short" | "I16" => 2,
        "F64" | "Double" | "Long" | "I64" => 8,
        "Char" | "Byte" | "Bool" | "U8" | "I8" | "BOOL" => 1,
        _ => 4,
    }
}

/// Where checkpoint bytes come from: a file, or memory.
trait Source: Read + Seek {}
impl<T: Read + Seek> Source for T {}

/// `torch.save`'s zip layout: `<prefix>/data.pkl` and one `<prefix>/data/<key>` per storage.
struct PthReader {
    src: String,
    zip: zip::ZipArchive<Box<dyn Source>>,
    prefix: String,
    tensors: Vec<(String, TensorRef)>,
}

impl PthReader {
    fn open(src: &str, f: Box<dyn Source>) -> Result<Self> {
        let bad = |m: String| Error::weights(src, m);
        let mut zip = zip::ZipArchive::new(f).map_err(|e| bad(format!("not a readable zip archive: {e}")))?;
        let pkl = zip
            .file_names()
            .filter_map(|s| s.ok().map(|s| s.to_string()))
            .filter(|n| n.ends_with("data.pkl") && n.matches('/').count() <= 1)
            .min_by_key(|n| n.len())
            .ok_or_else(|| bad("zip archive has no data.pkl: not a torch.save checkpoint".into()))?;
        let prefix = pkl.trim_end_matches("data.pkl").to_string();
        if let Ok(mut bo) = zip.by_name(&format!("{prefix}byteorder")) {
            let mut s = String::new();
            bo.read_to_string(&mut s).map_err(|e| bad(format!("reading byteorder: {e}")))?;
            if s.trim() != "little" {
                return Err(bad(format!("checkpoint byte order is {:?}; only little-endian is supported", s.trim())));
            }
        }
        // read at most the limit (a deflate bomb inflates without end), whatever the zip claims
        let mut bytes = Vec::new();
        zip.by_name(&pkl)
            .map_err(|e| bad(format!("reading {pkl}: {e}")))?
            .take(MAX_PICKLE_BYTES + 1)
            .read_to_end(&mut bytes)
            .map_err(|e| bad(format!("reading {pkl}: {e}")))?;
        if bytes.len() as u64 > MAX_PICKLE_BYTES {
            return Err(bad(format!("{pkl} inflates past {} MiB: not a state_dict", MAX_PICKLE_BYTES >> 20)));
        }
        let root = unpickle(&bytes).map_err(|e| bad(format!("{pkl}: {e}")))?;
        let sd = ["state_dict", "model_state_dict", "model"]
            .iter()
            .find_map(|k| root.get(k).filter(|v| matches!(v, Value::Dict(_))))
            .unwrap_or(&root);
        let Value::Dict(items) = sd else {
            return Err(bad("checkpoint holds no state_dict (expected a dict of tensors)".into()));
        };
        let mut tensors: Vec<(String, TensorRef)> = items
            .iter()
            .filter_map(|(k, v)| match (k, v) {
                (Value::Str(k), Value::Tensor(t)) => Some((k.clone(), t.clone())),
                _ => None,
            })
            .collect();
        if tensors.iter().all(|(k, _)| k.starts_with("module.")) {
            for (k, _) in tensors.iter_mut() {
                *k = k["module.".len()..].to_string();
            }
        }
        Ok(PthReader { src: src.to_string(), zip, prefix, tensors })
    }
}

impl TensorReader for PthReader {
    fn names(&self) -> Vec<String> {
        self.tensors.iter().map(|(k, _)| k.clone()).collect()
    }

    fn read(&mut self, name: &str, expected: &[usize]) -> Result<Option<Vec<f32>>> {
        let Some((_, t)) = self.tensors.iter().find(|(k, _)| k == name) else { return Ok(None) };
        let t = t.clone();
        if t.shape != expected {
            return Err(Error::weights(&self.src, shape_error(name, &t.shape, expected)));
        }
        let bad = |m: String| Error::weights(&self.src, format!("tensor {name}: {m}"));
        if t.stride.len() != t.shape.len() {
            return Err(bad("stride and shape ranks differ".into()));
        }
        // the elements the view reaches: offset + sum((size - 1) * stride) + 1, checked
        let n: usize = t.shape.iter().product();
        let mut extent = Some(t.offset);
        for (&size, &stride) in t.shape.iter().zip(&t.stride) {
            extent = extent.and_then(|e| e.checked_add(size.saturating_sub(1).checked_mul(stride)?));
        }
        let extent = extent
            .and_then(|e| e.checked_add(1))
            // a storage shared far beyond its tensor is not what torch.save writes for a
            // state_dict; refusing it bounds what a hostile view can make us inflate
            .filter(|&e| e <= n.saturating_mul(4).max(1 << 18))
            .ok_or_else(|| {
                bad(format!("view (offset {}, strides {:?}) reaches far past its {n} elements", t.offset, t.stride))
            })?;
        let want = (extent as u64).saturating_mul(element_size(&t.dtype) as u64);
        let entry = format!("{}data/{}", self.prefix, t.key);
        let mut bytes = Vec::new();
        self.zip
            .by_name(&entry)
            .map_err(|e| bad(format!("storage {entry}: {e}")))?
            .take(want)
            .read_to_end(&mut bytes)
            .map_err(|e| bad(format!("storage {entry}: {e}")))?;
        let storage = decode_elements(&self.src, name, &t.dtype, &bytes)?;
        // gather the view (offset + strides) into row-major order
        let mut out = Vec::with_capacity(n);
        let mut idx = vec![0usize; t.shape.len()];
        for _ in 0..n {
            let off = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
            out.push(
                *storage
                    .get(off)
                    .ok_or_else(|| bad(format!("view reaches element {off}, storage holds {}", storage.len())))?,
            );
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < t.shape[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        Ok(Some(out))
    }
}

/// `.safetensors`: an 8-byte header length, a JSON header, then the data; tensors are read by
/// seeking to their byte ranges, so unused ones stay on disk.
struct SafetensorsReader {
    src: String,
    f: Box<dyn Source>,
    data_start: u64,
    file_len: u64,
    header: HashMap<String, (String, Vec<usize>, [u64; 2])>,
}

impl SafetensorsReader {
    fn open(src: &str, mut f: Box<dyn Source>) -> Result<Self> {
        let bad = |m: String| Error::weights(src, m);
        let mut len = [0u8; 8];
        f.read_exact(&mut len).map_err(|e| bad(format!("reading safetensors header: {e}")))?;
        let n = u64::from_le_bytes(len);
        let file_len = f.seek(SeekFrom::End(0)).map_err(|e| bad(format!("reading safetensors header: {e}")))?;
        f.seek(SeekFrom::Start(8)).map_err(|e| bad(format!("reading safetensors header: {e}")))?;
        if n > file_len.saturating_sub(8) {
            return Err(bad(format!("safetensors header of {n} bytes is longer than the file ({file_len} bytes)")));
        }
        let mut h = vec![0u8; n as usize];
        f.read_exact(&mut h).map_err(|e| bad(format!("reading safetensors header ({n} bytes): {e}")))?;
        let json: serde_json::Value =
            serde_json::from_slice(&h).map_err(|e| bad(format!("safetensors header is not JSON: {e}")))?;
        let obj = json.as_object().ok_or_else(|| bad("safetensors header is not an object".into()))?;
        let mut header = HashMap::new();
        for (k, v) in obj {
            if k == "__metadata__" {
                continue;
            }
            let dtype = v["dtype"].as_str().ok_or_else(|| bad(format!("tensor {k}: no dtype")))?.to_string();
            let shape: Vec<usize> = v["shape"]
                .as_array()
                .ok_or_else(|| bad(format!("tensor {k}: no shape")))?
                .iter()
                .map(|x| x.as_u64().map(|x| x as usize).ok_or_else(|| bad(format!("tensor {k}: bad shape"))))
                .collect::<Result<_>>()?;
            let off = v["data_offsets"].as_array().ok_or_else(|| bad(format!("tensor {k}: no data_offsets")))?;
            let (Some(a), Some(b)) = (off.first().and_then(|x| x.as_u64()), off.get(1).and_then(|x| x.as_u64())) else {
                return Err(bad(format!("tensor {k}: bad data_offsets")));
            };
            header.insert(k.clone(), (dtype, shape, [a, b]));
        }
        Ok(SafetensorsReader { src: src.to_string(), f, data_start: 8 + n, file_len, header })
    }
}

impl TensorReader for SafetensorsReader {
    fn names(&self) -> Vec<String> {
        self.header.keys().cloned().collect()
    }

    fn read(&mut self, name: &str, expected: &[usize]) -> Result<Option<Vec<f32>>> {
        let Some((dtype, shape, [a, b])) = self.header.get(name).cloned() else { return Ok(None) };
        if shape != expected {
            return Err(Error::weights(&self.src, shape_error(name, &shape, expected)));
        }
        let bad = |m: String| Error::weights(&self.src, format!("tensor {name}: {m}"));
        let n: usize = shape.iter().product();
        if b < a || (b - a) as usize != n * element_size(&dtype) {
            return Err(bad(format!("data_offsets [{a}, {b}] do not fit shape {shape:?} of {dtype}")));
        }
        if self.data_start.saturating_add(b) > self.file_len {
            return Err(bad(format!("data_offsets [{a}, {b}] run past the end of the file")));
        }
        let mut bytes = vec![0u8; (b - a) as usize];
        self.f.seek(SeekFrom::Start(self.data_start + a)).map_err(|e| bad(e.to_string()))?;
        self.f.read_exact(&mut bytes).map_err(|e| bad(format!("reading data: {e}")))?;
        Ok(Some(decode_elements(&self.src, name, &dtype, &bytes)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_parsing() {
        assert_eq!(WeightsSpec::parse("random:7").unwrap(), WeightsSpec::Random { seed: 7, variant: None });
        assert_eq!(
            WeightsSpec::parse("random:7:haomo32").unwrap(),
            WeightsSpec::Random { seed: 7, variant: Some(Variant::Haomo32) }
        );
        assert!(WeightsSpec::parse("random:x").unwrap_err().to_string().contains("not an unsigned integer"));
        assert!(WeightsSpec::parse("random:1:foo").is_err());
        assert_eq!(WeightsSpec::parse("w.pth").unwrap(), WeightsSpec::File("w.pth".into()));
    }

    #[test]
    fn not_a_checkpoint_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.pth");
        std::fs::write(&p, b"hello world, not weights").unwrap();
        let e = Weights::from_file(&p).unwrap_err().to_string();
        assert!(e.contains("w.pth") && e.contains("neither"), "{e}");
        let e = Weights::from_file(&dir.path().join("nope.pth")).unwrap_err().to_string();
        assert!(e.contains("nope.pth"), "{e}");
    }

    #[test]
    fn the_mean_of_checkpoints_is_elementwise_and_of_one_model() {
        let (a, b) = (Weights::random(1, Variant::Kitti64), Weights::random(2, Variant::Kitti64));
        let m = Weights::mean(&[a.clone(), b.clone(), b.clone()]).unwrap();
        for (name, _) in Variant::Kitti64.tensors() {
            for ((&x, &y), &z) in a.get(&name).iter().zip(b.get(&name)).zip(m.get(&name)) {
                let want = ((x as f64 + 2.0 * y as f64) / 3.0) as f32;
                assert!((z - want).abs() <= 1e-7 * want.abs().max(1.0), "{name}: {z} for {want}");
            }
        }
        assert!(m.untrained && m.source.contains("random:1") && m.source.contains("random:2"));
        // the mean of one checkpoint is that checkpoint, bit for bit
        assert_eq!(Weights::mean(std::slice::from_ref(&a)).unwrap().tensors, a.tensors);
        let e = Weights::mean(&[a, Weights::random(3, Variant::Haomo32)]).unwrap_err().to_string();
        assert!(e.contains("random:3") && e.contains("haomo32") && e.contains("kitti64"), "{e}");
        assert!(Weights::mean(&[]).unwrap_err().to_string().contains("no checkpoints"));
    }
}
