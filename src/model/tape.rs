//! What a training forward pass keeps for the backward pass. Its own module, so that the forward
//! pass (which fills it) and the backward pass (which reads it) both depend on it and not on each
//! other.

/// Activations of one forward pass that the backward pass reads.
#[derive(Default)]
pub struct Tape {
    pub(crate) b: usize,
    pub(crate) w: usize,
    /// `enc[0]`: the image rows the encoder reads (`rows x 1 x N`); `enc[i + 1]`: conv `i`'s
    /// output after ReLU (`enc_rows[i] x cout x N`).
    pub(crate) enc: Vec<Vec<f32>>,
    pub(crate) enc_rows: Vec<usize>,
    /// convLast1 output after ReLU, `N x 256`.
    pub(crate) f: Vec<f32>,
    pub(crate) qkv: Vec<f32>,
    /// The attention's probabilities, `w x w` per (sequence, head): `B x 4 x w x w`.
    pub(crate) probs: Vec<f32>,
    pub(crate) attn: Vec<f32>,
    /// `f + out_proj(attn)`, before norm1.
    pub(crate) u1: Vec<f32>,
    /// norm1's output.
    pub(crate) x1: Vec<f32>,
    /// `relu(linear1(x1))`.
    pub(crate) hidden: Vec<f32>,
    /// `x1 + linear2(hidden)`, before norm2.
    pub(crate) u2: Vec<f32>,
    /// The transformer's output, `N x 256`.
    pub(crate) t: Vec<f32>,
    /// convLast2 after ReLU, before the L2 normalization (`N x 1024`), and after it.
    pub(crate) g: Vec<f32>,
    pub(crate) gn: Vec<f32>,
    /// NetVLAD: soft assignments (`N x 64`), their per-image sums, the VLAD before
    /// intra-normalization (`B x 65536`), the norm before the global normalization, the
    /// normalized VLAD (`B x 65536`), hidden1's output, the gate logits and the gated output
    /// before the final L2.
    pub(crate) act: Vec<f32>,
    pub(crate) asum: Vec<f32>,
    pub(crate) vlad_raw: Vec<f32>,
    pub(crate) vnorm: Vec<f32>,
    pub(crate) v2: Vec<f32>,
    pub(crate) o: Vec<f32>,
    pub(crate) gates: Vec<f32>,
    pub(crate) out: Vec<f32>,
}
