//! Adam as `torch.optim.Adam` (its default for-each implementation, no weight decay): moments in
//! network-shaped buffers, one update per step.

use crate::model::Network;
use rayon::prelude::*;

/// Optimizer state: the step count and both moments, shaped like the network.
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub step: u64,
    pub m: Network,
    pub v: Network,
}

impl Adam {
    /// Fresh state for `net`.
    pub fn new(net: &Network, lr: f64, beta1: f64, beta2: f64, eps: f64) -> Adam {
        Adam { lr, beta1, beta2, eps, step: 0, m: net.zeros_like(), v: net.zeros_like() }
    }

    /// One update of `params` by `grads`:
    /// `m = lerp(m, g, 1 - b1)`, `v = b2 v + (1 - b2) g^2`,
    /// `p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.
    pub fn update(&mut self, params: &mut Network, grads: &Network) {
        self.step += 1;
        let t = self.step as i32;
        let bc1 = 1.0 - self.beta1.powi(t);
        let bc2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        let step_size = (self.lr / bc1) as f32;
        let (w1, b2, w2) = ((1.0 - self.beta1) as f32, self.beta2 as f32, (1.0 - self.beta2) as f32);
        let (bc2_sqrt, eps) = (bc2_sqrt as f32, self.eps as f32);
        let grads = grads.tensors();
        for (((p, g), m), v) in
            params.tensors_mut().into_iter().zip(grads).zip(self.m.tensors_mut()).zip(self.v.tensors_mut())
        {
            const CHUNK: usize = 1 << 14;
            p.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK))
                .zip(m.par_chunks_mut(CHUNK))
                .zip(v.par_chunks_mut(CHUNK))
                .for_each(|(((p, g), m), v)| {
                    for i in 0..p.len() {
                        m[i] += w1 * (g[i] - m[i]);
                        v[i] = v[i] * b2 + w2 * g[i] * g[i];
                        let denom = v[i].sqrt() / bc2_sqrt + eps;
                        p[i] -= step_size * m[i] / denom;
                    }
                });
        }
    }
}
