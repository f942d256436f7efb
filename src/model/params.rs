//! The network's parameters as one list: name in the reference `state_dict`, shape there, and the
//! tensor in the layer's own layout. Loading ([`Network::new`]), the tensor lists the trainer and
//! Adam walk ([`Network::tensors`], [`Network::tensors_mut`]), gradient-shaped copies
//! ([`Network::zeros_like`]), saving ([`Network::to_weights`]) and the variant's tensor table
//! ([`Variant::tensors`]) all read this list, so they cannot drift apart.

use super::forward::{
    Conv, EncoderLayer, LayerNorm, Linear, NetVlad, Network, CLUSTERS, DESC_DIM, D_FF, D_MODEL, VLAD_FEATURES,
};
use super::kernels::Precision;
use super::variant::{ConvSpec, Variant, TRANSFORMER};
use super::weights::Weights;
use std::collections::HashMap;

/// How a tensor is laid out in its layer, against the reference layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Layout {
    /// As in the reference.
    Plain,
    /// A `(k x 1)` convolution kernel stored `cout x (k * cin)`, kernel row outermost (the
    /// reference is `cout x cin x k x 1`).
    ConvRows(ConvSpec),
}

impl Layout {
    /// The reference layout of `data`.
    fn to_reference(self, data: &[f32]) -> Vec<f32> {
        match self {
            Layout::Plain => data.to_vec(),
            Layout::ConvRows(s) => {
                let mut r = vec![0f32; data.len()];
                for o in 0..s.cout {
                    for c in 0..s.cin {
                        for kk in 0..s.k {
                            r[(o * s.cin + c) * s.k + kk] = data[o * s.k * s.cin + kk * s.cin + c];
                        }
                    }
                }
                r
            }
        }
    }

    /// The layer layout of reference-layout `src`, into `dst`.
    fn load_into(self, src: &[f32], dst: &mut [f32]) {
        match self {
            Layout::Plain => dst.copy_from_slice(src),
            Layout::ConvRows(s) => {
                for o in 0..s.cout {
                    for c in 0..s.cin {
                        for kk in 0..s.k {
                            dst[o * s.k * s.cin + kk * s.cin + c] = src[(o * s.cin + c) * s.k + kk];
                        }
                    }
                }
            }
        }
    }
}

/// One parameter; `T` is `&[f32]` or `&mut [f32]`.
pub struct Param<T> {
    pub name: String,
    pub shape: Vec<usize>,
    pub layout: Layout,
    pub data: T,
}

/// The one list. `$net` is a `&Network` or `&mut Network`, `$m` nothing or `mut`.
macro_rules! param_list {
    ($net:expr, $($m:tt)?) => {{
        let net = $net;
        let p = TRANSFORMER;
        let mut out = Vec::new();
        let mut push = |name: String, shape: Vec<usize>, layout: Layout, data| {
            out.push(Param { name, shape, layout, data });
        };
        for c in & $($m)? net.encoder {
            let s = c.spec;
            push(format!("{}.weight", s.name), vec![s.cout, s.cin, s.k, 1], Layout::ConvRows(s), & $($m)? c.w[..]);
        }
        push("convLast1.weight".into(), vec![D_MODEL, 128, 1, 1], Layout::Plain, & $($m)? net.conv_last1.w[..]);
        let t = & $($m)? net.transformer;
        for (name, l) in [
            ("self_attn.in_proj", & $($m)? t.in_proj),
            ("self_attn.out_proj", & $($m)? t.out_proj),
            ("linear1", & $($m)? t.linear1),
            ("linear2", & $($m)? t.linear2),
        ] {
            // PyTorch names the fused projection `in_proj_weight`, the others `NAME.weight`
            let sep = if name == "self_attn.in_proj" { "_" } else { "." };
            let (o, i) = (l.out, l.inp);
            push(format!("{p}.{name}{sep}weight"), vec![o, i], Layout::Plain, & $($m)? l.w[..]);
            let b = l.b.as_ref().map(|b| b.len()).expect("transformer linears have biases");
            debug_assert_eq!(b, o);
            push(format!("{p}.{name}{sep}bias"), vec![o], Layout::Plain, &$($m)? (&$($m)? l.b).bias_slice()[..]);
        }
        for (name, n) in [("norm1", & $($m)? t.norm1), ("norm2", & $($m)? t.norm2)] {
            push(format!("{p}.{name}.weight"), vec![D_MODEL], Layout::Plain, & $($m)? n.g[..]);
            push(format!("{p}.{name}.bias"), vec![D_MODEL], Layout::Plain, & $($m)? n.b[..]);
        }
        push("convLast2.weight".into(), vec![VLAD_FEATURES, 2 * D_MODEL, 1, 1], Layout::Plain, & $($m)? net.conv_last2.w[..]);
        let v = & $($m)? net.net_vlad;
        let f = |n: &str| format!("net_vlad.{n}");
        push(f("cluster_weights"), vec![VLAD_FEATURES, CLUSTERS], Layout::Plain, & $($m)? v.cluster_w[..]);
        push(f("cluster_biases"), vec![CLUSTERS], Layout::Plain, & $($m)? v.cluster_b[..]);
        push(f("cluster_weights2"), vec![1, VLAD_FEATURES, CLUSTERS], Layout::Plain, & $($m)? v.cluster_w2[..]);
        push(f("hidden1_weights"), vec![VLAD_FEATURES * CLUSTERS, DESC_DIM], Layout::Plain, & $($m)? v.hidden1[..]);
        push(f("context_gating.gating_weights"), vec![DESC_DIM, DESC_DIM], Layout::Plain, & $($m)? v.gating_w[..]);
        push(f("context_gating.gating_biases"), vec![DESC_DIM], Layout::Plain, & $($m)? v.gating_b[..]);
        out
    }};
}

/// `Option<Vec<f32>>` as the bias slice, through a shared or a mutable reference alike.
trait BiasSlice {
    type Out;
    fn bias_slice(self) -> Self::Out;
}
impl<'a> BiasSlice for &'a Option<Vec<f32>> {
    type Out = &'a Vec<f32>;
    fn bias_slice(self) -> &'a Vec<f32> {
        self.as_ref().expect("transformer linears have biases")
    }
}
impl<'a> BiasSlice for &'a mut Option<Vec<f32>> {
    type Out = &'a mut Vec<f32>;
    fn bias_slice(self) -> &'a mut Vec<f32> {
        self.as_mut().expect("transformer linears have biases")
    }
}

impl Network {
    /// A network of `variant` with every tensor zero.
    pub fn zeros(variant: Variant) -> Network {
        let z = |n: usize| vec![0f32; n];
        let lin = |out: usize, inp: usize, bias: bool| Linear { w: z(out * inp), b: bias.then(|| z(out)), out, inp };
        let norm = || LayerNorm { g: z(D_MODEL), b: z(D_MODEL) };
        Network {
            variant,
            precision: Precision::F32,
            encoder: variant.encoder().iter().map(|&s| Conv { spec: s, w: z(s.cout * s.k * s.cin) }).collect(),
            conv_last1: lin(D_MODEL, 128, false),
            transformer: EncoderLayer {
                in_proj: lin(3 * D_MODEL, D_MODEL, true),
                out_proj: lin(D_MODEL, D_MODEL, true),
                linear1: lin(D_FF, D_MODEL, true),
                linear2: lin(D_MODEL, D_FF, true),
                norm1: norm(),
                norm2: norm(),
            },
            conv_last2: lin(VLAD_FEATURES, 2 * D_MODEL, false),
            net_vlad: NetVlad {
                cluster_w: z(VLAD_FEATURES * CLUSTERS),
                cluster_b: z(CLUSTERS),
                cluster_w2: z(VLAD_FEATURES * CLUSTERS),
                hidden1: z(VLAD_FEATURES * CLUSTERS * DESC_DIM),
                gating_w: z(DESC_DIM * DESC_DIM),
                gating_b: z(DESC_DIM),
            },
        }
    }

    /// Builds the network from loaded (and shape-checked) weights.
    pub fn new(weights: &Weights) -> Network {
        let mut net = Network::zeros(weights.variant);
        for p in net.params_mut() {
            p.layout.load_into(weights.get(&p.name), p.data);
        }
        net
    }

    /// Every parameter, in the reference order.
    pub fn params(&self) -> Vec<Param<&[f32]>> {
        param_list!(self,)
    }

    /// [`Network::params`], mutable.
    pub fn params_mut(&mut self) -> Vec<Param<&mut [f32]>> {
        param_list!(self, mut)
    }

    /// Every tensor, in [`Variant::tensors`] order, in the layers' layouts.
    pub fn tensors(&self) -> Vec<&[f32]> {
        self.params().into_iter().map(|p| p.data).collect()
    }

    /// [`Network::tensors`], mutable.
    pub fn tensors_mut(&mut self) -> Vec<&mut [f32]> {
        self.params_mut().into_iter().map(|p| p.data).collect()
    }

    /// A network of the same shapes with every tensor zero: the shape of gradients and moments.
    pub fn zeros_like(&self) -> Network {
        Network::zeros(self.variant)
    }

    /// The tensors in the reference layout, by reference name.
    pub fn to_weights(&self, source: &str, untrained: bool) -> Weights {
        let tensors: HashMap<String, Vec<f32>> =
            self.params().into_iter().map(|p| (p.name, p.layout.to_reference(p.data))).collect();
        Weights { variant: self.variant, source: source.to_string(), untrained, tensors }
    }
}

impl Variant {
    /// Every tensor the forward pass reads, with its shape in the reference `state_dict`, in
    /// order (from the network's parameter list).
    pub fn tensors(self) -> Vec<(String, Vec<usize>)> {
        Network::zeros(self).params().into_iter().map(|p| (p.name, p.shape)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loading_and_saving_are_inverse_and_the_list_covers_every_tensor_once() {
        for variant in [Variant::Kitti64, Variant::Haomo32] {
            let w = Weights::random(3, variant);
            let net = Network::new(&w);
            let back = net.to_weights("x", true);
            assert_eq!(back.tensors.len(), w.tensors.len(), "{variant:?}: tensor count");
            for (name, data) in &w.tensors {
                assert_eq!(&back.tensors[name], data, "{variant:?}: {name}");
            }
            let table = variant.tensors();
            let mut names: Vec<_> = table.iter().map(|t| &t.0).collect();
            names.sort();
            names.dedup();
            assert_eq!(names.len(), table.len(), "{variant:?}: unique names");
            for (p, (name, shape)) in net.params().iter().zip(&table) {
                assert_eq!((&p.name, &p.shape), (name, shape));
                assert_eq!(p.data.len(), shape.iter().product::<usize>(), "{name}");
            }
            assert!(net.zeros_like().tensors().iter().all(|t| t.iter().all(|&v| v == 0.0)));
        }
    }
}
