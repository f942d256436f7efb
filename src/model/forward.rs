//! The OverlapTransformer forward pass (Ma et al., RA-L 2022), one struct per layer, keyed by the
//! reference `state_dict` names and shape-checked at load (see `variant.rs`).
//!
//! ```text
//! range image B x 1 x H x W
//!   -> encoder: (k x 1) convs + ReLU, vertical axis only      -> 128 x 1 x W   (per image)
//!   -> convLast1 (1x1, 128->256) + ReLU                         = F  (W tokens x 256)
//!   -> one post-norm transformer encoder layer over the W tokens = A
//!   -> convLast2 on concat(F, A) (512->1024) + ReLU, L2 over channels
//!   -> NetVLAD (64 clusters) -> 256, context gating, L2        = descriptor
//! ```
//!
//! Layouts. The encoder keeps activations as `H x C x N` row-major, with `N = B * W` columns (all
//! images side by side): a `(k x 1)` convolution's output row `ho` is then one matrix product
//! `W (cout x k*cin) @ X[ho*s .. ho*s+k] (k*cin x N)` over a contiguous block, with no im2col.
//! After the encoder every activation is token-major (`N x C` row-major), so per-image work
//! (attention, NetVLAD) is a block of rows. Products run on faer, parallel work on rayon.
//!
//! Each layer's `forward` is a pure function of its inputs into a caller-owned buffer, so a
//! training tape can keep the inputs it needs for the backward pass.

use super::kernels::{self, matmul, par, rm, rm_mut, row_blocks_matmul, Precision, SendPtr};
use super::tape::Tape;
use super::variant::{ConvSpec, Variant};
use crate::profile::STAGE;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Descriptor length.
pub const DESC_DIM: usize = 256;
pub(crate) const D_MODEL: usize = 256;
pub(crate) const HEADS: usize = 4;
pub(crate) const HEAD_DIM: usize = D_MODEL / HEADS;
pub(crate) const D_FF: usize = 1024;
pub(crate) const VLAD_FEATURES: usize = 1024;
pub(crate) const CLUSTERS: usize = 64;
pub(crate) const LN_EPS: f32 = 1e-5;
/// Chunks of NetVLAD's 65 536-long `hidden1` reduction: a fixed number, whatever the threads.
const HIDDEN1_CHUNKS: usize = 8;

/// A `(k x 1)` convolution without bias, followed by ReLU; weights stored `cout x (k * cin)`
/// with the kernel row outermost, matching the `H x C x N` activation layout.
pub struct Conv {
    pub spec: ConvSpec,
    pub(crate) w: Vec<f32>,
}

impl Conv {
    /// Output height for an input of `h` rows.
    pub fn out_height(&self, h: usize) -> usize {
        (h - self.spec.k) / self.spec.stride + 1
    }

    /// Input rows that output rows `0..rows` read.
    pub fn rows_needed(&self, rows: usize) -> usize {
        (rows - 1) * self.spec.stride + self.spec.k
    }

    /// `x`: `h x cin x n`; `y`: the first `rows` output rows, `rows x cout x n`, ReLU applied.
    pub fn forward(&self, p: Precision, x: &[f32], h: usize, n: usize, rows: usize, y: &mut [f32]) {
        let ConvSpec { cin, cout, k, stride, .. } = self.spec;
        assert!(rows >= 1 && rows <= self.out_height(h) && self.rows_needed(rows) <= h);
        let ho = rows;
        let kc = k * cin;
        let wmat = rm(&self.w, cout, kc);
        // split the work into (output row, column block) tasks, enough to keep every thread busy
        let threads = rayon::current_num_threads().max(1);
        let want = (4 * threads).div_ceil(ho);
        let block = n.div_ceil(want).max(64).min(n);
        let blocks = n.div_ceil(block);
        let yp = SendPtr(y.as_mut_ptr());
        assert!(y.len() >= ho * cout * n);
        (0..ho * blocks).into_par_iter().for_each(|t| {
            let (r, b) = (t / blocks, t % blocks);
            let c0 = b * block;
            let cols = block.min(n - c0);
            let xin = rm(&x[r * stride * cin * n..(r * stride + k) * cin * n], kc, n).subcols(c0, cols);
            // SAFETY: each task writes the disjoint block (row r, columns c0..c0+cols) of y.
            let dst = unsafe { MatMut::from_raw_parts_mut(yp.at(r * cout * n + c0), cout, cols, n as isize, 1) };
            matmul(p, dst, Accum::Replace, wmat, xin, 1.0, Par::Seq);
            for i in 0..cout {
                // SAFETY: as above, row i of this task's block.
                let row = unsafe { std::slice::from_raw_parts_mut(yp.at(r * cout * n + i * n + c0), cols) };
                kernels::relu(row);
            }
        });
    }
}

/// A dense layer `y = x W^T (+ b)`, `W` stored `out x in` as in PyTorch (also 1x1 convolutions).
pub struct Linear {
    pub w: Vec<f32>,
    pub b: Option<Vec<f32>>,
    pub out: usize,
    pub inp: usize,
}

impl Linear {
    /// `x`: `n x inp` row-major (or any view); `y`: `n x out` row-major. `accum` adds into `y`.
    pub fn forward_view(&self, p: Precision, x: MatRef<'_, f32>, y: &mut [f32], accum: bool) {
        let wt = rm(&self.w, self.out, self.inp).transpose();
        match &self.b {
            Some(b) => row_blocks_matmul(p, y, accum, x, wt, |rows| kernels::add_bias_rows(rows, b)),
            None => row_blocks_matmul(p, y, accum, x, wt, |_| {}),
        }
    }

    /// `x`: `n x inp` row-major; `y`: `n x out` row-major.
    pub fn forward(&self, p: Precision, x: &[f32], n: usize, y: &mut [f32]) {
        self.forward_view(p, rm(x, n, self.inp), y, false)
    }
}

/// LayerNorm over the last dimension.
pub struct LayerNorm {
    pub g: Vec<f32>,
    pub b: Vec<f32>,
}

impl LayerNorm {
    pub fn forward(&self, x: &mut [f32]) {
        kernels::layer_norm_rows(x, &self.g, &self.b, LN_EPS);
    }
}

/// `nn.TransformerEncoderLayer(256, 4, 1024, dropout=0, activation="relu")`, post-norm:
/// `x = norm1(x + attn(x)); x = norm2(x + ffn(x))`.
pub struct EncoderLayer {
    pub in_proj: Linear,
    pub out_proj: Linear,
    pub linear1: Linear,
    pub linear2: Linear,
    pub norm1: LayerNorm,
    pub norm2: LayerNorm,
}

/// Buffers of the transformer layer, reused across calls.
#[derive(Default)]
pub struct EncoderBuffers {
    qkv: Vec<f32>,
    attn: Vec<f32>,
    proj: Vec<f32>,
    hidden: Vec<f32>,
}

thread_local! {
    static SCORES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl EncoderLayer {
    /// `x`: `B*W x 256` token-major, the sequences are consecutive blocks of `w` rows.
    /// Writes the layer's output to `y` (same shape).
    pub fn forward(&self, p: Precision, x: &[f32], b: usize, w: usize, y: &mut [f32], bufs: &mut EncoderBuffers) {
        self.forward_keep(p, x, b, w, y, bufs, None)
    }

    /// [`EncoderLayer::forward`]; with a tape, keeps what the backward pass needs.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_keep(
        &self,
        p: Precision,
        x: &[f32],
        b: usize,
        w: usize,
        y: &mut [f32],
        bufs: &mut EncoderBuffers,
        mut tape: Option<&mut Tape>,
    ) {
        let n = b * w;
        bufs.qkv.resize(n * 3 * D_MODEL, 0.0);
        bufs.attn.resize(n * D_MODEL, 0.0);
        bufs.proj.resize(n * D_MODEL, 0.0);
        bufs.hidden.resize(n * D_FF, 0.0);
        self.in_proj.forward(p, x, n, &mut bufs.qkv);
        let probs = tape.as_mut().map(|t| {
            t.probs.resize(b * HEADS * w * w, 0.0);
            &mut t.probs[..]
        });
        self.attention(p, &bufs.qkv, b, w, &mut bufs.attn, probs);
        // x1 = norm1(x + out_proj(attn)), kept in proj
        self.out_proj.forward(p, &bufs.attn, n, &mut bufs.proj);
        for (p, xi) in bufs.proj.iter_mut().zip(&x[..n * D_MODEL]) {
            *p += xi;
        }
        if let Some(t) = tape.as_mut() {
            // qkv and attn are not read again here: the tape takes them (and the next forward
            // pass overwrites what it gets back); proj goes on through norm1, so it is copied
            keep_copy(&mut t.u1, &bufs.proj);
            std::mem::swap(&mut t.qkv, &mut bufs.qkv);
            std::mem::swap(&mut t.attn, &mut bufs.attn);
        }
        self.norm1.forward(&mut bufs.proj);
        // y = norm2(x1 + linear2(relu(linear1(x1))))
        let b1 = self.linear1.b.as_ref().unwrap();
        row_blocks_matmul(
            p,
            &mut bufs.hidden,
            false,
            rm(&bufs.proj, n, D_MODEL),
            rm(&self.linear1.w, D_FF, D_MODEL).transpose(),
            |rows| kernels::add_bias_relu_rows(rows, b1),
        );
        self.linear2.forward(p, &bufs.hidden, n, y);
        for (yi, p) in y[..n * D_MODEL].iter_mut().zip(&bufs.proj) {
            *yi += p;
        }
        if let Some(t) = tape {
            keep_copy(&mut t.u2, &y[..n * D_MODEL]);
            std::mem::swap(&mut t.x1, &mut bufs.proj);
            std::mem::swap(&mut t.hidden, &mut bufs.hidden);
        }
        self.norm2.forward(&mut y[..n * D_MODEL]);
    }

    /// Scaled dot-product attention per (sequence, head); `qkv` is `N x 768` (q | k | v).
    ///
    /// Tasks are (sequence, head, block of query rows): a block's `QUERY_BLOCK x w` scores stay
    /// in L2 from the `q k^T` product through the softmax to the product with `v`, where a whole
    /// head's `w x w` scores (3.2 MB at w = 900) would not; and there are enough tasks to keep
    /// every thread busy at batch 1. With `probs` (`b x 4 x w x w`), the probabilities are
    /// written there, each (sequence, head) a `w x w` block, for the backward pass.
    pub fn attention(&self, p: Precision, qkv: &[f32], b: usize, w: usize, out: &mut [f32], probs: Option<&mut [f32]>) {
        const QUERY_BLOCK: usize = 128;
        let n = b * w;
        let qkv = rm(qkv, n, 3 * D_MODEL);
        let scale = 1.0 / (HEAD_DIM as f32).sqrt();
        let op = SendPtr(out.as_mut_ptr());
        assert!(out.len() >= n * D_MODEL);
        let kept = probs.map(|pr| {
            assert!(pr.len() >= b * HEADS * w * w);
            SendPtr(pr.as_mut_ptr())
        });
        let blocks = w.div_ceil(QUERY_BLOCK);
        let head = |s: usize, h: usize| {
            let k = qkv.submatrix(s * w, D_MODEL + h * HEAD_DIM, w, HEAD_DIM);
            let v = qkv.submatrix(s * w, 2 * D_MODEL + h * HEAD_DIM, w, HEAD_DIM);
            (k, v)
        };
        // bf16: each head's k^T and v packed once for all its query blocks
        let packed: Vec<(kernels::bf16::PackedB, kernels::bf16::PackedB)> = match p {
            Precision::F32 => Vec::new(),
            Precision::Bf16 => (0..b * HEADS)
                .into_par_iter()
                .map(|t| {
                    let (k, v) = head(t / HEADS, t % HEADS);
                    (kernels::bf16::PackedB::new(k.transpose()), kernels::bf16::PackedB::new(v))
                })
                .collect(),
        };
        (0..b * HEADS * blocks).into_par_iter().for_each(|t| {
            let (s, h, blk) = (t / (HEADS * blocks), t / blocks % HEADS, t % blocks);
            let (r0, rows) = (blk * QUERY_BLOCK, QUERY_BLOCK.min(w - blk * QUERY_BLOCK));
            let q = qkv.submatrix(s * w + r0, h * HEAD_DIM, rows, HEAD_DIM);
            let (k, v) = head(s, h);
            SCORES.with(|buf| {
                let mut buf = buf.borrow_mut();
                let sc: &mut [f32] = match kept {
                    // SAFETY: each task writes the disjoint rows r0 .. r0 + rows of the block of
                    // (sequence s, head h) in probs, which holds b x HEADS such blocks.
                    Some(pp) => unsafe {
                        std::slice::from_raw_parts_mut(pp.at(((s * HEADS + h) * w + r0) * w), rows * w)
                    },
                    None => {
                        buf.resize(rows * w, 0.0);
                        &mut buf[..]
                    }
                };
                match packed.get(s * HEADS + h) {
                    Some((kt, _)) => kt.matmul(rm_mut(sc, rows, w), Accum::Replace, q, scale, Par::Seq),
                    None => matmul(p, rm_mut(sc, rows, w), Accum::Replace, q, k.transpose(), scale, Par::Seq),
                }
                kernels::softmax_rows(sc, w, 1.0);
                // SAFETY: each task writes the disjoint block (its query rows of sequence s,
                // the columns of head h).
                let dst = unsafe {
                    MatMut::from_raw_parts_mut(
                        op.at((s * w + r0) * D_MODEL + h * HEAD_DIM),
                        rows,
                        HEAD_DIM,
                        D_MODEL as isize,
                        1,
                    )
                };
                match packed.get(s * HEADS + h) {
                    Some((_, vp)) => vp.matmul(dst, Accum::Replace, rm(sc, rows, w), 1.0, Par::Seq),
                    None => matmul(p, dst, Accum::Replace, rm(sc, rows, w), v, 1.0, Par::Seq),
                }
            });
        });
    }
}

/// NetVLAD with context gating, as the reference `NetVLADLoupe` (no batch norm).
pub struct NetVlad {
    pub cluster_w: Vec<f32>,
    pub cluster_b: Vec<f32>,
    pub cluster_w2: Vec<f32>,
    pub hidden1: Vec<f32>,
    pub gating_w: Vec<f32>,
    pub gating_b: Vec<f32>,
}

/// Buffers of NetVLAD, reused across calls.
#[derive(Default)]
pub struct VladBuffers {
    act: Vec<f32>,
    vlad: Vec<f32>,
    out: Vec<f32>,
    gates: Vec<f32>,
}

impl NetVlad {
    /// `x`: `B*W x 1024` token-major, L2-normalized rows. Writes `B x 256` descriptors.
    pub fn forward(&self, p: Precision, x: &[f32], b: usize, w: usize, out: &mut [f32], bufs: &mut VladBuffers) {
        self.forward_keep(p, x, b, w, out, bufs, None)
    }

    /// [`NetVlad::forward`]; with a tape, keeps what the backward pass needs.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_keep(
        &self,
        p: Precision,
        x: &[f32],
        b: usize,
        w: usize,
        out: &mut [f32],
        bufs: &mut VladBuffers,
        mut tape: Option<&mut Tape>,
    ) {
        let flat = VLAD_FEATURES * CLUSTERS;
        if let Some(t) = tape.as_mut() {
            t.act.resize(b * w * CLUSTERS, 0.0);
            t.asum.resize(b * CLUSTERS, 0.0);
            t.vlad_raw.resize(b * flat, 0.0);
            t.vnorm.resize(b, 0.0);
        }
        bufs.act.resize(b * w * CLUSTERS, 0.0);
        bufs.vlad.resize(b * flat, 0.0);
        // soft assignment of every token: softmax(x W + b) over clusters, per block of rows
        row_blocks_matmul(
            p,
            &mut bufs.act,
            false,
            rm(&x[..b * w * VLAD_FEATURES], b * w, VLAD_FEATURES),
            rm(&self.cluster_w, VLAD_FEATURES, CLUSTERS),
            |rows| {
                kernels::add_bias_rows(rows, &self.cluster_b);
                kernels::softmax_rows(rows, CLUSTERS, 1.0);
            },
        );
        // per image, vlad (features x clusters) = x^T a - sum(a) * W2: images in parallel, each
        // a sequential product (one image: a parallel product)
        let inner = if b > 1 { Par::Seq } else { par() };
        let sums: Vec<[f32; CLUSTERS]> = bufs
            .vlad
            .par_chunks_mut(flat)
            .zip(bufs.act.par_chunks(w * CLUSTERS))
            .enumerate()
            .map(|(s, (vlad, act))| {
                let xs = rm(&x[s * w * VLAD_FEATURES..(s + 1) * w * VLAD_FEATURES], w, VLAD_FEATURES);
                matmul(
                    p,
                    rm_mut(vlad, VLAD_FEATURES, CLUSTERS),
                    Accum::Replace,
                    xs.transpose(),
                    rm(act, w, CLUSTERS),
                    1.0,
                    inner,
                );
                let mut asum = [0f32; CLUSTERS];
                for row in act.chunks_exact(CLUSTERS) {
                    for (a, r) in asum.iter_mut().zip(row) {
                        *a += r;
                    }
                }
                for (vrow, w2row) in vlad.chunks_exact_mut(CLUSTERS).zip(self.cluster_w2.chunks_exact(CLUSTERS)) {
                    for ((v, a), w2) in vrow.iter_mut().zip(&asum).zip(w2row) {
                        *v -= a * w2;
                    }
                }
                asum
            })
            .collect();
        if let Some(t) = tape.as_mut() {
            t.act.copy_from_slice(&bufs.act);
            t.vlad_raw.copy_from_slice(&bufs.vlad);
            for (dst, a) in t.asum.chunks_exact_mut(CLUSTERS).zip(&sums) {
                dst.copy_from_slice(a);
            }
        }
        // normalize each cluster's column over the features, then the flattened whole (its norm
        // kept for training only)
        let keep = tape.is_some();
        let vnorm: Vec<f32> = bufs
            .vlad
            .par_chunks_mut(flat)
            .map(|vlad| {
                let mut norms = [0f32; CLUSTERS];
                for vrow in vlad.chunks_exact(CLUSTERS) {
                    for (nrm, v) in norms.iter_mut().zip(vrow) {
                        *nrm += v * v;
                    }
                }
                let inv: Vec<f32> = norms.iter().map(|n| 1.0 / n.sqrt().max(1e-12)).collect();
                for vrow in vlad.chunks_exact_mut(CLUSTERS) {
                    for (v, i) in vrow.iter_mut().zip(&inv) {
                        *v *= i;
                    }
                }
                let n = if keep { vlad.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12) } else { 0.0 };
                kernels::l2_normalize_rows(vlad, flat);
                n
            })
            .collect();
        if let Some(t) = tape.as_mut() {
            t.vnorm.copy_from_slice(&vnorm);
        }
        // hidden1: B x 65536 @ 65536 x 256. The 67 MB matrix is read once for the whole batch;
        // the reduction dimension is split into a fixed number of chunks that the threads stream
        // in parallel, their sums added in chunk order (so a descriptor has the same bits
        // whatever the number of threads).
        bufs.out.resize(b * DESC_DIM, 0.0);
        let chunk = flat.div_ceil(HIDDEN1_CHUNKS);
        let partials: Vec<Vec<f32>> = (0..HIDDEN1_CHUNKS)
            .into_par_iter()
            .map(|t| {
                let k0 = (t * chunk).min(flat);
                let k1 = ((t + 1) * chunk).min(flat);
                let mut part = vec![0f32; b * DESC_DIM];
                kernels::vec_mat_rows(&bufs.vlad, flat, b, &self.hidden1, k0, k1, &mut part);
                part
            })
            .collect();
        bufs.out.iter_mut().for_each(|v| *v = 0.0);
        for p in &partials {
            for (o, v) in bufs.out.iter_mut().zip(p) {
                *o += v;
            }
        }
        // context gating: v * sigmoid(v G + g)
        bufs.gates.resize(b * DESC_DIM, 0.0);
        matmul(
            p,
            rm_mut(&mut bufs.gates, b, DESC_DIM),
            Accum::Replace,
            rm(&bufs.out, b, DESC_DIM),
            rm(&self.gating_w, DESC_DIM, DESC_DIM),
            1.0,
            Par::Seq,
        );
        kernels::add_bias_rows(&mut bufs.gates, &self.gating_b);
        if let Some(t) = tape {
            t.v2.clone_from(&bufs.vlad);
            t.o.clone_from(&bufs.out);
            t.gates.clone_from(&bufs.gates);
        }
        for ((o, g), v) in out[..b * DESC_DIM].iter_mut().zip(&bufs.gates).zip(&bufs.out) {
            *o = v * (1.0 / (1.0 + (-g).exp()));
        }
    }
}

/// The whole network.
pub struct Network {
    pub variant: Variant,
    /// The arithmetic of the products (f32 unless set; the weights stay f32 either way).
    pub precision: Precision,
    pub encoder: Vec<Conv>,
    pub conv_last1: Linear,
    pub transformer: EncoderLayer,
    pub conv_last2: Linear,
    pub net_vlad: NetVlad,
}

/// All buffers one forward pass needs; keep one per worker and reuse it.
#[derive(Default)]
pub struct Workspace {
    a: Vec<f32>,
    b: Vec<f32>,
    f: Vec<f32>,
    t: Vec<f32>,
    g: Vec<f32>,
    enc: EncoderBuffers,
    vlad: VladBuffers,
}

/// Receives intermediate activations in the reference layout (`C x H x W` or `C x W`, first
/// image of the batch), for parity tests against the reference's own activations.
pub type Tracer<'a> = &'a mut dyn FnMut(&str, Vec<usize>, Vec<f32>);

impl Network {
    /// Bytes of weights held in memory.
    pub fn resident_bytes(&self) -> usize {
        4 * self.tensors().iter().map(|t| t.len()).sum::<usize>()
    }

    /// Descriptors of `b` images of `h x w` stored back to back in `images`; writes `b x 256`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        images: &[f32],
        b: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        ws: &mut Workspace,
        tracer: Option<Tracer<'_>>,
    ) {
        self.forward_keep(images, b, h, w, out, ws, tracer, None)
    }

    /// [`Network::forward`]; with a tape, keeps every activation the backward pass needs.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn forward_keep(
        &self,
        images: &[f32],
        b: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        ws: &mut Workspace,
        mut tracer: Option<Tracer<'_>>,
        mut tape: Option<&mut Tape>,
    ) {
        let p = self.precision;
        let n = b * w;
        assert_eq!(images.len(), b * h * w, "batch buffer size");
        let stage = tracing::trace_span!(target: STAGE, "encoder").entered();
        // H x 1 x N: row r of every image side by side
        ws.a.resize(h * n, 0.0);
        for s in 0..b {
            for r in 0..h {
                ws.a[r * n + s * w..r * n + (s + 1) * w].copy_from_slice(&images[(s * h + r) * w..(s * h + r + 1) * w]);
            }
        }
        // Output row 0 of the encoder depends only on a prefix of each layer's rows (strided
        // 1x1 convolutions skip rows: the kitti64 encoder reads only the top 27 of 64 image
        // rows). Compute just those, unless tracing asks for every activation.
        let mut rows = vec![0usize; self.encoder.len()];
        let mut need = 1;
        for (i, conv) in self.encoder.iter().enumerate().rev() {
            rows[i] = need;
            need = conv.rows_needed(need);
        }
        let mut height = h;
        if let Some(t) = tape.as_mut() {
            t.b = b;
            t.w = w;
            // the tape's buffers are reused from step to step (a fresh one would be faulted in)
            t.enc.resize_with(self.encoder.len() + 1, Vec::new);
            t.enc_rows.clear();
            keep_copy(&mut t.enc[0], &ws.a[..need.min(h) * n]);
        }
        for (i, conv) in self.encoder.iter().enumerate() {
            let ho = if tracer.is_some() { conv.out_height(height) } else { rows[i] };
            ws.b.resize(ho * conv.spec.cout * n, 0.0);
            conv.forward(p, &ws.a, height, n, ho, &mut ws.b);
            std::mem::swap(&mut ws.a, &mut ws.b);
            height = ho;
            if let Some(t) = tape.as_mut() {
                keep_copy(&mut t.enc[i + 1], &ws.a[..ho * conv.spec.cout * n]);
                t.enc_rows.push(ho);
            }
            if let Some(t) = tracer.as_mut() {
                let c = conv.spec.cout;
                let mut v = vec![0f32; c * ho * w];
                for ch in 0..c {
                    for r in 0..ho {
                        v[(ch * ho + r) * w..(ch * ho + r + 1) * w]
                            .copy_from_slice(&ws.a[(r * c + ch) * n..(r * c + ch) * n + w]);
                    }
                }
                t(&format!("act.{}", conv.spec.name), vec![c, ho, w], v);
            }
        }
        assert_eq!(height, 1, "encoder output height (checked when the model was built)");
        drop(stage);
        let stage = tracing::trace_span!(target: STAGE, "convLast1").entered();
        // encoder output: 128 x N channel-major = N x 128 token-major view
        let tokens = rm(&ws.a, 128, n).transpose();
        ws.f.resize(n * D_MODEL, 0.0);
        self.conv_last1.forward_view(p, tokens, &mut ws.f, false);
        relu_par(&mut ws.f);
        trace_tokens(&mut tracer, "act.convLast1", &ws.f, D_MODEL, w);
        drop(stage);
        let stage = tracing::trace_span!(target: STAGE, "transformer").entered();
        ws.t.resize(n * D_MODEL, 0.0);
        self.transformer.forward_keep(p, &ws.f, b, w, &mut ws.t, &mut ws.enc, tape.as_deref_mut());
        trace_tokens(&mut tracer, "act.transformer", &ws.t, D_MODEL, w);
        drop(stage);
        let stage = tracing::trace_span!(target: STAGE, "convLast2").entered();
        // convLast2 on concat(F, A) as two products into one buffer
        ws.g.resize(n * VLAD_FEATURES, 0.0);
        let wl = rm(&self.conv_last2.w, VLAD_FEATURES, 2 * D_MODEL);
        matmul(
            p,
            rm_mut(&mut ws.g, n, VLAD_FEATURES),
            Accum::Replace,
            rm(&ws.f, n, D_MODEL),
            wl.subcols(0, D_MODEL).transpose(),
            1.0,
            par(),
        );
        matmul(
            p,
            rm_mut(&mut ws.g, n, VLAD_FEATURES),
            Accum::Add,
            rm(&ws.t, n, D_MODEL),
            wl.subcols(D_MODEL, D_MODEL).transpose(),
            1.0,
            par(),
        );
        relu_par(&mut ws.g);
        trace_tokens(&mut tracer, "act.convLast2", &ws.g, VLAD_FEATURES, w);
        if let Some(t) = tape.as_mut() {
            // f and t are not read again in this pass: the tape takes them
            std::mem::swap(&mut t.f, &mut ws.f);
            std::mem::swap(&mut t.t, &mut ws.t);
            keep_copy(&mut t.g, &ws.g);
        }
        kernels::l2_normalize_rows(&mut ws.g, VLAD_FEATURES);
        trace_tokens(&mut tracer, "act.netvlad_in", &ws.g, VLAD_FEATURES, w);
        drop(stage);
        let stage = tracing::trace_span!(target: STAGE, "netvlad").entered();
        self.net_vlad.forward_keep(p, &ws.g, b, w, out, &mut ws.vlad, tape.as_deref_mut());
        if let Some(t) = tape.as_mut() {
            std::mem::swap(&mut t.gn, &mut ws.g);
            t.out.clear();
            t.out.extend_from_slice(&out[..b * DESC_DIM]);
        }
        kernels::l2_normalize_rows(&mut out[..b * DESC_DIM], DESC_DIM);
        drop(stage);
        if let Some(t) = tracer.as_mut() {
            t("act.descriptor", vec![DESC_DIM], out[..DESC_DIM].to_vec());
        }
    }
}

/// Hands the first image's token-major activation to the tracer as `C x W`.
fn trace_tokens(tracer: &mut Option<Tracer<'_>>, name: &str, x: &[f32], c: usize, w: usize) {
    if let Some(t) = tracer.as_mut() {
        let mut v = vec![0f32; c * w];
        for tok in 0..w {
            for ch in 0..c {
                v[ch * w + tok] = x[tok * c + ch];
            }
        }
        t(name, vec![c, w], v);
    }
}

/// `dst = src` for the training tape, in parallel (a sequential copy of the hundreds of megabytes
/// a batch keeps leaves the other core idle), reusing `dst`'s allocation.
fn keep_copy(dst: &mut Vec<f32>, src: &[f32]) {
    dst.resize(src.len(), 0.0);
    dst.par_chunks_mut(kernels::ELEMENTWISE_CHUNK)
        .zip(src.par_chunks(kernels::ELEMENTWISE_CHUNK))
        .for_each(|(d, s)| d.copy_from_slice(s));
}

/// ReLU over a whole activation, in parallel.
fn relu_par(x: &mut [f32]) {
    x.par_chunks_mut(kernels::ELEMENTWISE_CHUNK).for_each(kernels::relu);
}
