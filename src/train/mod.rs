//! Training: the paper's overlap-supervised triplet recipe on the inference engine's own layers
//! (`model::backward`), Adam, tuples drawn from overlap ground truth, and checkpoints that
//! `describe`, `eval` and `serve` load as weights.
//!
//! A checkpoint is one `.safetensors` file: the network's tensors under the reference names and
//! layouts (so it loads anywhere weights load), Adam's moments as `adam.m.<name>` and
//! `adam.v.<name>`, and the position in training (epoch, tuple, step) in its metadata.

pub mod adam;
pub mod augment;
pub mod config;
pub mod data;
pub mod inputs;
pub mod log;
pub mod loss;
pub mod memory;
pub mod recipe;
pub mod run;
pub mod schedule;
pub mod validate;
pub mod vlad_init;

pub use adam::Adam;
pub use augment::LateralShift;
pub use config::TrainConfig;
pub use data::{PlaceSet, TrainSet};
pub use inputs::Data;
pub use loss::{
    batch_hard_loss, batch_hard_loss_with_memory, multi_similarity_loss, multi_similarity_loss_with_memory,
    triplet_loss, BatchHard, BatchLoss, Distance, MemoryMining, MultiSimilarity, Relation,
};
pub use memory::Memory;
pub use run::{train, Ending, Outcome, Progress, Silent};

use crate::error::{Error, Result};
use crate::model::tape::Tape;
use crate::model::{Network, Variant, Weights, Workspace, DESC_DIM};
use rayon::prelude::*;
use std::collections::HashMap;
use std::path::Path;

/// One optimization step's worth of state and buffers, reused across steps.
pub struct Trainer {
    pub net: Network,
    pub adam: Adam,
    /// The batch's two halves, each with its own activations and gradients; the step's
    /// gradient is the first half's after the second's is added to it.
    halves: [Half; 2],
    desc: Vec<f32>,
}

/// One half of a batch: its workspace, tape and gradient.
struct Half {
    ws: Workspace,
    tape: Tape,
    grads: Network,
}

/// How many of a batch of `b` images go to the first half: a fixed rule, so that a step's
/// result does not depend on the machine (the halves' weight gradients are summed in this
/// order whatever the thread count).
fn first_half(b: usize) -> usize {
    b.div_ceil(2)
}

/// What one step reports.
#[derive(Clone, Copy, Debug)]
pub struct StepStats {
    pub loss: f32,
    pub grad_norm: f32,
}

impl Trainer {
    pub fn new(net: Network, adam: Adam) -> Trainer {
        let half = || Half { ws: Workspace::default(), tape: Tape::default(), grads: net.zeros_like() };
        Trainer { halves: [half(), half()], net, adam, desc: Vec::new() }
    }

    /// The descriptors of the last step's images (before its update), back to back.
    pub fn descriptors(&self) -> &[f32] {
        &self.desc
    }

    /// Forward, triplet loss, backward and one Adam update on a tuple's `1 + kp + kn` images
    /// (`h x w` each, back to back): the reference trainer's step.
    pub fn step(&mut self, images: &[f32], h: usize, w: usize, kp: usize, kn: usize, margin: f32) -> StepStats {
        self.step_with(images, 1 + kp + kn, h, w, None, |d| triplet_loss(d, kp, kn, margin))
    }

    /// Forward on `b` images, `loss` on their descriptors (loss and gradient), backward, the
    /// gradient clipped to a global L2 norm of `clip` when given, and one Adam update.
    /// `grad_norm` is the norm before clipping.
    pub fn step_with(
        &mut self,
        images: &[f32],
        b: usize,
        h: usize,
        w: usize,
        clip: Option<f32>,
        loss: impl FnOnce(&[f32]) -> (f32, Vec<f32>),
    ) -> StepStats {
        use crate::model::kernels::{self, ELEMENTWISE_CHUNK};
        use crate::profile::PHASE;
        // The two halves of the batch go through the network side by side (rayon::join), each
        // on its own tape. On two cores each half's products run on its own thread
        // (`sequential_products`: no fork and join per product, which left a tenth of the
        // step's thread time idle), the layers' parallel loops on either; on more, the products
        // are split as before and the halves share the threads. The descriptors and the input
        // gradients are per image, so they are the ones one pass over the batch computes; the
        // weight gradients are the halves' sums added (in this order whatever the threads).
        let b1 = first_half(b);
        let split = b > b1;
        let own_thread = split && rayon::current_num_threads() <= 2;
        let run = |f: &mut dyn FnMut()| if own_thread { kernels::sequential_products(f) } else { f() };
        let net = &self.net;
        let [h1, h2] = &mut self.halves;
        let phase = tracing::trace_span!(target: PHASE, "forward").entered();
        self.desc.resize(b * DESC_DIM, 0.0);
        let (d1, d2) = self.desc.split_at_mut(b1 * DESC_DIM);
        let (x1, x2) = images.split_at(b1 * h * w);
        rayon::join(
            || run(&mut || net.forward_train(x1, b1, h, w, d1, &mut h1.ws, &mut h1.tape)),
            || {
                if split {
                    run(&mut || net.forward_train(x2, b - b1, h, w, d2, &mut h2.ws, &mut h2.tape))
                }
            },
        );
        drop(phase);
        let phase = tracing::trace_span!(target: PHASE, "backward").entered();
        let (loss, d_desc) = loss(&self.desc);
        let (g1, g2) = d_desc.split_at(b1 * DESC_DIM);
        rayon::join(
            || run(&mut || net.backward(&h1.tape, g1, &mut h1.grads)),
            || {
                if split {
                    run(&mut || net.backward(&h2.tape, g2, &mut h2.grads))
                }
            },
        );
        let grads = &mut h1.grads;
        if split {
            for (a, o) in grads.tensors_mut().into_iter().zip(h2.grads.tensors()) {
                a.par_chunks_mut(ELEMENTWISE_CHUNK).zip(o.par_chunks(ELEMENTWISE_CHUNK)).for_each(|(a, o)| {
                    a.iter_mut().zip(o).for_each(|(a, o)| *a += o);
                });
            }
        }
        drop(phase);
        let phase = tracing::trace_span!(target: PHASE, "adam").entered();
        let grad_norm =
            grads.tensors().iter().flat_map(|t| t.iter()).map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt() as f32;
        if let Some(c) = clip.filter(|&c| grad_norm > c && grad_norm.is_finite()) {
            let s = c / grad_norm;
            for t in grads.tensors_mut() {
                t.par_chunks_mut(ELEMENTWISE_CHUNK).for_each(|c| c.iter_mut().for_each(|v| *v *= s));
            }
        }
        self.adam.update(&mut self.net, &self.halves[0].grads);
        drop(phase);
        StepStats { loss, grad_norm }
    }
}

/// Makes the allocator keep the memory a training step frees for the next step (glibc on Linux;
/// elsewhere nothing). A step allocates and frees the same few gigabytes of activations and
/// gradients; by default glibc maps every block above its dynamic threshold afresh and unmaps it
/// on free, so each step page-faults and zeroes it all again (a sixth of a step's time, measured:
/// docs/experiments.md). Blocks up to 32 MiB (glibc's largest threshold) then come from the
/// heap, and freed heap is kept up to 1 GiB above what is in use; larger blocks are still mapped
/// (`GLIBC_TUNABLES=glibc.malloc.hugetlb=1` makes those transparent huge pages, as the recipe
/// does). Only for batch work such as training: the map service returns freed memory instead.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes the allocator's thresholds; it is called before the
    // training threads allocate, and a refused value leaves glibc's default in place.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// Where training stands, stored in a checkpoint's metadata.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Position {
    /// The epoch in progress (0-based).
    pub epoch: usize,
    /// Tuples of that epoch already trained on.
    pub tuple: usize,
    /// The settings a resumed run must share (seed, sensor, ...), as given at the start.
    pub settings: serde_json::Value,
}

/// Writes a checkpoint (weights, Adam state, position) to `path`, atomically (temp + rename).
pub fn save_checkpoint(path: &Path, trainer: &Trainer, pos: &Position) -> Result<()> {
    let weights = trainer.net.to_weights("train", false);
    let m = trainer.adam.m.to_weights("adam.m", false);
    let v = trainer.adam.v.to_weights("adam.v", false);
    let shapes: HashMap<String, Vec<usize>> = trainer.net.variant.tensors().into_iter().collect();
    let mut entries: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (prefix, w) in [("", &weights), ("adam.m.", &m), ("adam.v.", &v)] {
        for (name, shape) in &shapes {
            let bytes = w.get(name).iter().flat_map(|x| x.to_le_bytes()).collect();
            entries.push((format!("{prefix}{name}"), shape.clone(), bytes));
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = entries
        .iter()
        .map(|(n, s, b)| {
            (n.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b).unwrap())
        })
        .collect();
    let a = &trainer.adam;
    let meta: HashMap<String, String> = [
        ("format", "overlapd-train-1".to_string()),
        ("variant", trainer.net.variant.name().to_string()),
        ("position", serde_json::to_string(pos).unwrap()),
        (
            "adam",
            serde_json::json!({"step": a.step, "lr": a.lr, "beta1": a.beta1, "beta2": a.beta2, "eps": a.eps})
                .to_string(),
        ),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let tmp = path.with_extension("partial");
    safetensors::serialize_to_file(views, Some(meta), &tmp)
        .map_err(|e| Error::weights(tmp.display().to_string(), e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Reads a checkpoint written by [`save_checkpoint`]: the trainer state and the position.
pub fn load_checkpoint(path: &Path) -> Result<(Trainer, Position)> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let (_, header) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| Error::weights(&name, e.to_string()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some("overlapd-train-1") {
        return Err(Error::weights(&name, "not an overlapd training checkpoint (DIR/last from `overlapd train`)"));
    }
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| Error::weights(&name, e.to_string()))?;
    let variant =
        meta.get("variant").and_then(|v| Variant::parse(v)).ok_or_else(|| Error::weights(&name, "no variant"))?;
    let read = |prefix: &str| -> Result<Weights> {
        let mut tensors = HashMap::new();
        for (t, shape) in variant.tensors() {
            let v =
                st.tensor(&format!("{prefix}{t}")).map_err(|e| Error::weights(&name, format!("{prefix}{t}: {e}")))?;
            if v.shape() != shape.as_slice() || v.dtype() != safetensors::Dtype::F32 {
                return Err(Error::weights(
                    &name,
                    format!("{prefix}{t}: expected f32 {shape:?}, found {:?} {:?}", v.dtype(), v.shape()),
                ));
            }
            tensors.insert(t, v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect());
        }
        Ok(Weights { variant, source: name.clone(), untrained: false, tensors })
    };
    let net = Network::new(&read("")?);
    let adam_meta: serde_json::Value = meta
        .get("adam")
        .and_then(|a| serde_json::from_str(a).ok())
        .ok_or_else(|| Error::weights(&name, "no optimizer state in the metadata"))?;
    let f = |k: &str| adam_meta[k].as_f64().ok_or_else(|| Error::weights(&name, format!("optimizer {k} missing")));
    let mut adam = Adam::new(&net, f("lr")?, f("beta1")?, f("beta2")?, f("eps")?);
    adam.step = adam_meta["step"].as_u64().unwrap_or(0);
    adam.m = Network::new(&read("adam.m.")?);
    adam.v = Network::new(&read("adam.v.")?);
    let pos: Position = meta
        .get("position")
        .and_then(|p| serde_json::from_str(p).ok())
        .ok_or_else(|| Error::weights(&name, "no training position in the metadata"))?;
    Ok((Trainer::new(net, adam), pos))
}
