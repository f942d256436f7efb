//! The backward pass of the OverlapTransformer network, on the same layer structs as the forward
//! pass (`forward.rs`): each layer gets a `backward` that takes the activations the forward pass
//! kept on a [`Tape`] and the gradient of its output, accumulates its parameter gradients into a
//! network-shaped gradient ([`Network::zeros_like`]) and returns the gradient of its input.
//!
//! Gradients are kept in the layers' own layouts (a convolution's `cout x (k * cin)` kernel-row
//! order); [`Network::to_weights`] turns any network-shaped set of tensors (weights, gradients,
//! Adam moments) back into the reference `state_dict` layout and names.
//!
//! The encoder's dead-row elimination carries over: only the rows the forward pass computed
//! reach the output, so only they carry gradient. The attention probabilities are the forward
//! pass's, kept on the tape (`B x 4 x 900 x 900` floats: 207 MB for the 16 images of half a
//! training batch), rather than recomputed.

use super::forward::{
    Conv, EncoderLayer, LayerNorm, Linear, NetVlad, Network, Workspace, CLUSTERS, DESC_DIM, D_MODEL, HEADS, HEAD_DIM,
    LN_EPS, VLAD_FEATURES,
};
use super::kernels::{self, matmul, par, rm, rm_mut, Precision, SendPtr};
use super::scratch::Scratch;
use super::tape::Tape;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

fn mm(p: Precision, dst: MatMut<'_, f32>, acc: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    matmul(p, dst, acc, a, b, 1.0, par());
}

/// `d *= (y > 0)`: ReLU's backward from its output.
fn relu_back(d: &mut [f32], y: &[f32]) {
    d.par_chunks_mut(1 << 14).zip(y.par_chunks(1 << 14)).for_each(|(d, y)| {
        for (d, &y) in d.iter_mut().zip(y) {
            if y <= 0.0 {
                *d = 0.0;
            }
        }
    });
}

/// Backward of `y = x / |x|` per row of `width`: `dx = (dy - y (y . dy)) / |x|`.
fn l2_back_rows(y: &[f32], norms: &[f32], dy: &[f32], dx: &mut [f32], width: usize) {
    dx.par_chunks_mut(width).zip(y.par_chunks(width)).zip(dy.par_chunks(width)).zip(norms.par_iter()).for_each(
        |(((dx, y), dy), &n)| {
            let dot: f32 = y.iter().zip(dy).map(|(a, b)| a * b).sum();
            for ((dx, &y), &dy) in dx.iter_mut().zip(y).zip(dy) {
                *dx = (dy - y * dot) / n;
            }
        },
    );
}

fn row_norms(x: &[f32], width: usize) -> Vec<f32> {
    x.par_chunks(width).map(|r| r.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12)).collect()
}

/// The sum of per-block partial sums, added in block order. Parallel partial sums are collected
/// and added here rather than with rayon's `reduce`, whose grouping follows the work that was
/// stolen: a gradient must not depend on the threads' timing.
fn sum_in_order<T: Copy + std::ops::AddAssign>(parts: Vec<Vec<T>>, len: usize, zero: T) -> Vec<T> {
    let mut total = vec![zero; len];
    for part in parts {
        total.iter_mut().zip(&part).for_each(|(t, p)| *t += *p);
    }
    total
}

/// Column sums of a row-major `rows x cols` matrix, added into `acc`.
fn add_col_sums(acc: &mut [f32], x: &[f32], cols: usize) {
    let parts = x
        .par_chunks(cols * 256)
        .map(|block| {
            let mut s = vec![0f64; cols];
            for row in block.chunks_exact(cols) {
                for (a, v) in s.iter_mut().zip(row) {
                    *a += *v as f64;
                }
            }
            s
        })
        .collect();
    for (a, s) in acc.iter_mut().zip(sum_in_order(parts, cols, 0f64)) {
        *a += s as f32;
    }
}

/// Output columns per task of a convolution's backward: fixed, so that the kernel gradient's
/// partial sums (one per block, added in order) are the same on every machine.
const CONV_GRAD_COLUMNS: usize = 2048;

impl Conv {
    /// Backward of `y = relu(conv(x))` for the `rows` computed output rows. `dy`
    /// (`rows x cout x n`) is turned into the pre-ReLU gradient in place; the kernel gradient
    /// is added to `g`; with `dx` (`rows_needed(rows) x cin x n`), the input gradient is added to it
    /// (zeros from the caller: `Scratch::zeroed`).
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        p: Precision,
        x: &[f32],
        y: &[f32],
        dy: &mut [f32],
        n: usize,
        rows: usize,
        g: &mut Conv,
        dx: Option<&mut [f32]>,
    ) {
        let (cin, cout, k, stride) = (self.spec.cin, self.spec.cout, self.spec.k, self.spec.stride);
        let kc = k * cin;
        relu_back(&mut dy[..rows * cout * n], &y[..rows * cout * n]);
        // tasks over column blocks (the products are small: cout x kc outputs reduced over N)
        let block = CONV_GRAD_COLUMNS.min(n);
        let blocks = n.div_ceil(block);
        let dy = &*dy;
        let parts = (0..blocks)
            .into_par_iter()
            .map(|bi| {
                let mut acc = vec![0f32; cout * kc];
                let (c0, cols) = (bi * block, block.min(n - bi * block));
                for r in 0..rows {
                    let xin = rm(&x[r * stride * cin * n..(r * stride + k) * cin * n], kc, n).subcols(c0, cols);
                    let dyr = rm(&dy[r * cout * n..(r + 1) * cout * n], cout, n).subcols(c0, cols);
                    matmul(p, rm_mut(&mut acc, cout, kc), Accum::Add, dyr, xin.transpose(), 1.0, Par::Seq);
                }
                acc
            })
            .collect();
        let gw = sum_in_order(parts, cout * kc, 0f32);
        g.w.iter_mut().zip(&gw).for_each(|(a, b)| *a += b);
        if let Some(dx) = dx {
            let hin = self.rows_needed(rows);
            assert!(dx.len() >= hin * cin * n);
            let wt = rm(&self.w, cout, kc).transpose();
            let dp = SendPtr(dx.as_mut_ptr());
            (0..blocks).into_par_iter().for_each(|bi| {
                let (c0, cols) = (bi * block, block.min(n - bi * block));
                for r in 0..rows {
                    let dyr = rm(&dy[r * cout * n..(r + 1) * cout * n], cout, n).subcols(c0, cols);
                    // SAFETY: each task writes only its own columns c0..c0+cols of dx.
                    let dst = unsafe {
                        MatMut::from_raw_parts_mut(dp.at(r * stride * cin * n + c0), kc, cols, n as isize, 1)
                    };
                    matmul(p, dst, Accum::Add, wt, dyr, 1.0, Par::Seq);
                }
            });
        }
    }
}

impl Linear {
    /// Backward of `y = x W^T + b`: adds `dy^T x` to `g.w` and the column sums of `dy` to `g.b`;
    /// with `dx`, writes (or adds, by its `Accum`) `dy W`.
    pub fn backward(
        &self,
        p: Precision,
        x: MatRef<'_, f32>,
        dy: &[f32],
        g: &mut Linear,
        dx: Option<(MatMut<'_, f32>, Accum)>,
    ) {
        let n = x.nrows();
        let dym = rm(dy, n, self.out);
        mm(p, rm_mut(&mut g.w, self.out, self.inp), Accum::Add, dym.transpose(), x);
        if let Some(gb) = g.b.as_mut() {
            add_col_sums(gb, &dy[..n * self.out], self.out);
        }
        if let Some((dst, acc)) = dx {
            mm(p, dst, acc, dym, rm(&self.w, self.out, self.inp));
        }
    }
}

impl LayerNorm {
    /// Backward of LayerNorm over rows of `x` (its input): writes `dx`, adds the gain and bias
    /// gradients to `g`.
    pub fn backward(&self, x: &[f32], dy: &[f32], dx: &mut [f32], g: &mut LayerNorm) {
        let d = self.g.len();
        let parts: Vec<(Vec<f64>, Vec<f64>)> = dx
            .par_chunks_mut(d * 64)
            .zip(x.par_chunks(d * 64))
            .zip(dy.par_chunks(d * 64))
            .map(|((dx, x), dy)| {
                let mut dg = vec![0f64; d];
                let mut db = vec![0f64; d];
                let mut xhat = vec![0f32; d];
                let mut dxhat = vec![0f32; d];
                for ((dx, x), dy) in dx.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(dy.chunks_exact(d)) {
                    let mean = x.iter().sum::<f32>() / d as f32;
                    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
                    let rstd = 1.0 / (var + LN_EPS).sqrt();
                    let (mut m1, mut m2) = (0f32, 0f32);
                    for i in 0..d {
                        xhat[i] = (x[i] - mean) * rstd;
                        dxhat[i] = dy[i] * self.g[i];
                        dg[i] += (dy[i] * xhat[i]) as f64;
                        db[i] += dy[i] as f64;
                        m1 += dxhat[i];
                        m2 += dxhat[i] * xhat[i];
                    }
                    let (m1, m2) = (m1 / d as f32, m2 / d as f32);
                    for i in 0..d {
                        dx[i] = rstd * (dxhat[i] - m1 - xhat[i] * m2);
                    }
                }
                (dg, db)
            })
            .collect();
        let (dg, db): (Vec<_>, Vec<_>) = parts.into_iter().unzip();
        let (dg, db) = (sum_in_order(dg, d, 0f64), sum_in_order(db, d, 0f64));
        g.g.iter_mut().zip(dg).for_each(|(a, v)| *a += v as f32);
        g.b.iter_mut().zip(db).for_each(|(a, v)| *a += v as f32);
    }
}

thread_local! {
    static ATT_BUF: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

impl EncoderLayer {
    /// Backward of the attention block: `dattn` (`N x 256`, heads side by side) to `dqkv`
    /// (`N x 768`), with the probabilities the forward pass kept (`probs`: `w x w` per sequence
    /// and head).
    #[allow(clippy::too_many_arguments)]
    pub fn attention_backward(
        &self,
        prec: Precision,
        qkv: &[f32],
        probs: &[f32],
        dattn: &[f32],
        b: usize,
        w: usize,
        dqkv: &mut [f32],
    ) {
        let n = b * w;
        let qkv = rm(qkv, n, 3 * D_MODEL);
        let dout = rm(dattn, n, D_MODEL);
        let scale = 1.0 / (HEAD_DIM as f32).sqrt();
        assert!(dqkv.len() >= n * 3 * D_MODEL);
        assert!(probs.len() >= b * HEADS * w * w, "the tape holds no attention probabilities");
        let dp = SendPtr(dqkv.as_mut_ptr());
        (0..b * HEADS).into_par_iter().for_each(|t| {
            let (s, h) = (t / HEADS, t % HEADS);
            let q = qkv.submatrix(s * w, h * HEAD_DIM, w, HEAD_DIM);
            let k = qkv.submatrix(s * w, D_MODEL + h * HEAD_DIM, w, HEAD_DIM);
            let v = qkv.submatrix(s * w, 2 * D_MODEL + h * HEAD_DIM, w, HEAD_DIM);
            let d_o = dout.submatrix(s * w, h * HEAD_DIM, w, HEAD_DIM);
            let p = &probs[t * w * w..(t + 1) * w * w];
            // SAFETY: each task writes the disjoint blocks (rows of sequence s; head h's columns
            // of q, k and v) of dqkv.
            let block = |off: usize| unsafe {
                MatMut::from_raw_parts_mut(
                    dp.at(s * w * 3 * D_MODEL + off + h * HEAD_DIM),
                    w,
                    HEAD_DIM,
                    3 * D_MODEL as isize,
                    1,
                )
            };
            ATT_BUF.with(|dpm| {
                let dpm = &mut *dpm.borrow_mut();
                dpm.resize(w * w, 0.0);
                // dV = P^T dO, dP = dO V^T
                matmul(prec, block(2 * D_MODEL), Accum::Replace, rm(p, w, w).transpose(), d_o, 1.0, Par::Seq);
                matmul(prec, rm_mut(dpm, w, w), Accum::Replace, d_o, v.transpose(), 1.0, Par::Seq);
                // dS = P * (dP - rowsum(dP * P)), in place in dpm
                for (pr, dr) in p.chunks_exact(w).zip(dpm.chunks_exact_mut(w)) {
                    let dot: f32 = pr.iter().zip(dr.iter()).map(|(a, b)| a * b).sum();
                    for (d, &pv) in dr.iter_mut().zip(pr) {
                        *d = pv * (*d - dot);
                    }
                }
                let ds = rm(dpm, w, w);
                // dQ = dS K, dK = dS^T Q
                matmul(prec, block(0), Accum::Replace, ds, k, scale, Par::Seq);
                matmul(prec, block(D_MODEL), Accum::Replace, ds.transpose(), q, scale, Par::Seq);
            });
        });
    }

    /// Backward of the post-norm encoder layer: `dy` (`N x 256`) to `dx` (written).
    pub fn backward(&self, p: Precision, x: &[f32], tape: &Tape, dy: &[f32], g: &mut EncoderLayer, dx: &mut [f32]) {
        let (b, w) = (tape.b, tape.w);
        let n = b * w;
        // y = norm2(u2), u2 = x1 + linear2(hidden)
        // every buffer below is written in full before it is read
        let mut du2 = Scratch::overwritten(n * D_MODEL);
        self.norm2.backward(&tape.u2, dy, &mut du2, &mut g.norm2);
        let mut dh = Scratch::overwritten(n * self.linear1.out);
        self.linear2.backward(
            p,
            rm(&tape.hidden, n, self.linear2.inp),
            &du2,
            &mut g.linear2,
            Some((rm_mut(&mut dh, n, self.linear2.inp), Accum::Replace)),
        );
        relu_back(&mut dh, &tape.hidden);
        // dx1 = du2 + dh W1
        let mut dx1 = du2;
        self.linear1.backward(
            p,
            rm(&tape.x1, n, D_MODEL),
            &dh,
            &mut g.linear1,
            Some((rm_mut(&mut dx1, n, D_MODEL), Accum::Add)),
        );
        drop(dh);
        // x1 = norm1(u1), u1 = x + out_proj(attn)
        let mut du1 = Scratch::overwritten(n * D_MODEL);
        self.norm1.backward(&tape.u1, &dx1, &mut du1, &mut g.norm1);
        let mut dattn = dx1;
        self.out_proj.backward(
            p,
            rm(&tape.attn, n, D_MODEL),
            &du1,
            &mut g.out_proj,
            Some((rm_mut(&mut dattn, n, D_MODEL), Accum::Replace)),
        );
        let mut dqkv = Scratch::overwritten(n * 3 * D_MODEL);
        self.attention_backward(p, &tape.qkv, &tape.probs, &dattn, b, w, &mut dqkv);
        // dx = du1 + dqkv W_in
        dx[..n * D_MODEL].copy_from_slice(&du1);
        self.in_proj.backward(p, rm(x, n, D_MODEL), &dqkv, &mut g.in_proj, Some((rm_mut(dx, n, D_MODEL), Accum::Add)));
    }
}

impl NetVlad {
    /// Backward of NetVLAD and context gating: `dout` (`B x 256`, the gradient of the gated
    /// output before the final L2) to `dx` (`N x 1024`, the gradient of the normalized features).
    pub fn backward(&self, p: Precision, tape: &Tape, dout: &[f32], g: &mut NetVlad, dx: &mut [f32]) {
        let (b, w) = (tape.b, tape.w);
        let flat = VLAD_FEATURES * CLUSTERS;
        // out = o * sigmoid(gates), gates = o G + g_b
        let mut dgates = vec![0f32; b * DESC_DIM];
        let mut d_o = vec![0f32; b * DESC_DIM];
        for i in 0..b * DESC_DIM {
            let s = 1.0 / (1.0 + (-tape.gates[i]).exp());
            d_o[i] = dout[i] * s;
            dgates[i] = dout[i] * tape.o[i] * s * (1.0 - s);
        }
        matmul(
            p,
            rm_mut(&mut g.gating_w, DESC_DIM, DESC_DIM),
            Accum::Add,
            rm(&tape.o, b, DESC_DIM).transpose(),
            rm(&dgates, b, DESC_DIM),
            1.0,
            Par::Seq,
        );
        add_col_sums(&mut g.gating_b, &dgates, DESC_DIM);
        matmul(
            p,
            rm_mut(&mut d_o, b, DESC_DIM),
            Accum::Add,
            rm(&dgates, b, DESC_DIM),
            rm(&self.gating_w, DESC_DIM, DESC_DIM).transpose(),
            1.0,
            Par::Seq,
        );
        // o = v2 H
        mm(
            p,
            rm_mut(&mut g.hidden1, flat, DESC_DIM),
            Accum::Add,
            rm(&tape.v2, b, flat).transpose(),
            rm(&d_o, b, DESC_DIM),
        );
        let mut dv2 = vec![0f32; b * flat];
        mm(
            p,
            rm_mut(&mut dv2, b, flat),
            Accum::Replace,
            rm(&d_o, b, DESC_DIM),
            rm(&self.hidden1, flat, DESC_DIM).transpose(),
        );
        let mut dvlad = vec![0f32; flat];
        let mut da = vec![0f32; w * CLUSTERS];
        for s in 0..b {
            let v2 = &tape.v2[s * flat..(s + 1) * flat];
            let dv2 = &dv2[s * flat..(s + 1) * flat];
            // global L2: v2 = v1 / |v1|
            let vn = tape.vnorm[s];
            // long sums in f64: the gradients below are differences of nearly equal terms
            let dot = v2.iter().zip(dv2).map(|(&a, &b)| a as f64 * b as f64).sum::<f64>() as f32;
            for i in 0..flat {
                dvlad[i] = (dv2[i] - v2[i] * dot) / vn;
            }
            // intra-normalization: each cluster's column c over the features, against the VLAD
            // exactly as the forward pass computed it. Further down, the cluster-bias gradient
            // sums terms whose total is raw_c . draw_c, which is zero by construction; draw_c must
            // be orthogonal to that very column (norm and dot in f64), or the zero comes back as
            // rounding noise as large as the gradient's smaller entries (3e-3 relative to PyTorch
            // in f64 when this projected against the normalized VLAD times its norm).
            let raw = &tape.vlad_raw[s * flat..(s + 1) * flat];
            let mut norm2 = [0f64; CLUSTERS];
            let mut cdot = [0f64; CLUSTERS];
            for (vr, dr) in raw.chunks_exact(CLUSTERS).zip(dvlad.chunks_exact(CLUSTERS)) {
                for c in 0..CLUSTERS {
                    norm2[c] += vr[c] as f64 * vr[c] as f64;
                    cdot[c] += vr[c] as f64 * dr[c] as f64;
                }
            }
            // F.normalize divides by max(|raw|, 1e-12), as the forward pass does
            let norm = norm2.map(|n| n.sqrt().max(1e-12));
            let proj: [f64; CLUSTERS] = std::array::from_fn(|c| cdot[c] / (norm[c] * norm[c]));
            for (vr, dr) in raw.chunks_exact(CLUSTERS).zip(dvlad.chunks_exact_mut(CLUSTERS)) {
                for c in 0..CLUSTERS {
                    dr[c] = ((dr[c] as f64 - vr[c] as f64 * proj[c]) / norm[c]) as f32;
                }
            }
            // vlad = x^T a - asum * W2
            let asum = &tape.asum[s * CLUSTERS..(s + 1) * CLUSTERS];
            let mut dasum = [0f64; CLUSTERS];
            for ((dr, w2r), gw2) in dvlad
                .chunks_exact(CLUSTERS)
                .zip(self.cluster_w2.chunks_exact(CLUSTERS))
                .zip(g.cluster_w2.chunks_exact_mut(CLUSTERS))
            {
                for c in 0..CLUSTERS {
                    gw2[c] -= dr[c] * asum[c];
                    dasum[c] -= dr[c] as f64 * w2r[c] as f64;
                }
            }
            let xs = rm(&tape.gn[s * w * VLAD_FEATURES..(s + 1) * w * VLAD_FEATURES], w, VLAD_FEATURES);
            let a = &tape.act[s * w * CLUSTERS..(s + 1) * w * CLUSTERS];
            let dvm = rm(&dvlad, VLAD_FEATURES, CLUSTERS);
            let dxs = &mut dx[s * w * VLAD_FEATURES..(s + 1) * w * VLAD_FEATURES];
            mm(p, rm_mut(dxs, w, VLAD_FEATURES), Accum::Replace, rm(a, w, CLUSTERS), dvm.transpose());
            // da = x dvlad + dasum, then the softmax backward
            mm(p, rm_mut(&mut da, w, CLUSTERS), Accum::Replace, xs, dvm);
            for (dr, ar) in da.chunks_exact_mut(CLUSTERS).zip(a.chunks_exact(CLUSTERS)) {
                for c in 0..CLUSTERS {
                    dr[c] += dasum[c] as f32;
                }
                let dot: f32 = dr.iter().zip(ar).map(|(x, y)| x * y).sum();
                for c in 0..CLUSTERS {
                    dr[c] = ar[c] * (dr[c] - dot);
                }
            }
            add_col_sums(&mut g.cluster_b, &da, CLUSTERS);
            mm(p, rm_mut(&mut g.cluster_w, VLAD_FEATURES, CLUSTERS), Accum::Add, xs.transpose(), rm(&da, w, CLUSTERS));
            mm(
                p,
                rm_mut(dxs, w, VLAD_FEATURES),
                Accum::Add,
                rm(&da, w, CLUSTERS),
                rm(&self.cluster_w, VLAD_FEATURES, CLUSTERS).transpose(),
            );
        }
    }
}

impl Network {
    /// One forward pass that keeps its activations on `tape` for [`Network::backward`].
    #[allow(clippy::too_many_arguments)]
    pub fn forward_train(
        &self,
        images: &[f32],
        b: usize,
        h: usize,
        w: usize,
        out: &mut [f32],
        ws: &mut Workspace,
        tape: &mut Tape,
    ) {
        self.forward_keep(images, b, h, w, out, ws, None, Some(tape));
    }

    /// Gradients of every tensor for the descriptor gradient `d_desc` (`B x 256`) of the forward
    /// pass recorded on `tape`, written into `grads` (a [`Network::zeros_like`]; it is zeroed first).
    pub fn backward(&self, tape: &Tape, d_desc: &[f32], grads: &mut Network) {
        for t in grads.tensors_mut() {
            kernels::zero_par(t);
        }
        let p = self.precision;
        let (b, w) = (tape.b, tape.w);
        let n = b * w;
        // descriptor = out / |out|
        let mut dout = vec![0f32; b * DESC_DIM];
        {
            let norms = row_norms(&tape.out, DESC_DIM);
            let mut desc = tape.out.clone();
            for (row, n) in desc.chunks_exact_mut(DESC_DIM).zip(&norms) {
                row.iter_mut().for_each(|v| *v /= n);
            }
            l2_back_rows(&desc, &norms, d_desc, &mut dout, DESC_DIM);
        }
        // written in full before read, as every gradient buffer below
        let mut dgn = Scratch::overwritten(n * VLAD_FEATURES);
        self.net_vlad.backward(p, tape, &dout, &mut grads.net_vlad, &mut dgn);
        // gn = g / |g|, g = relu(concat(f, t) W2^T)
        let mut dg = Scratch::overwritten(n * VLAD_FEATURES);
        l2_back_rows(&tape.gn, &row_norms(&tape.g, VLAD_FEATURES), &dgn, &mut dg, VLAD_FEATURES);
        drop(dgn);
        relu_back(&mut dg, &tape.g);
        let dgm = rm(&dg, n, VLAD_FEATURES);
        {
            let gw = rm_mut(&mut grads.conv_last2.w, VLAD_FEATURES, 2 * D_MODEL);
            let (left, right) = gw.split_at_col_mut(D_MODEL);
            mm(p, left, Accum::Add, dgm.transpose(), rm(&tape.f, n, D_MODEL));
            mm(p, right, Accum::Add, dgm.transpose(), rm(&tape.t, n, D_MODEL));
        }
        let wl = rm(&self.conv_last2.w, VLAD_FEATURES, 2 * D_MODEL);
        let mut df = Scratch::overwritten(n * D_MODEL);
        let mut dt = Scratch::overwritten(n * D_MODEL);
        mm(p, rm_mut(&mut df, n, D_MODEL), Accum::Replace, dgm, wl.subcols(0, D_MODEL));
        mm(p, rm_mut(&mut dt, n, D_MODEL), Accum::Replace, dgm, wl.subcols(D_MODEL, D_MODEL));
        drop(dg);
        // the transformer's input gradient joins convLast1's output gradient
        let mut dft = Scratch::overwritten(n * D_MODEL);
        self.transformer.backward(p, &tape.f, tape, &dt, &mut grads.transformer, &mut dft);
        df.par_chunks_mut(kernels::ELEMENTWISE_CHUNK).zip(dft.par_chunks(kernels::ELEMENTWISE_CHUNK)).for_each(
            |(a, b)| {
                for (a, b) in a.iter_mut().zip(b) {
                    *a += b;
                }
            },
        );
        // f = relu(tokens W1^T), tokens the encoder's 128 x N output seen as N x 128
        relu_back(&mut df, &tape.f);
        let last = tape.enc.last().expect("encoder activations on the tape");
        let mut denc = Scratch::overwritten(128 * n);
        self.conv_last1.backward(
            p,
            rm(last, 128, n).transpose(),
            &df,
            &mut grads.conv_last1,
            Some((rm_mut(&mut denc, 128, n).transpose_mut(), Accum::Replace)),
        );
        drop(df);
        // the encoder, last layer first
        let mut dy = denc;
        for i in (0..self.encoder.len()).rev() {
            let conv = &self.encoder[i];
            let rows = tape.enc_rows[i];
            let (gl, _) = grads.encoder.split_at_mut(i + 1);
            if i > 0 {
                // zeros: the layer's backward adds into it
                let mut dx = Scratch::zeroed(conv.rows_needed(rows) * conv.spec.cin * n);
                conv.backward(p, &tape.enc[i], &tape.enc[i + 1], &mut dy, n, rows, &mut gl[i], Some(&mut dx));
                dy = dx;
            } else {
                conv.backward(p, &tape.enc[i], &tape.enc[i + 1], &mut dy, n, rows, &mut gl[i], None);
            }
        }
    }
}
