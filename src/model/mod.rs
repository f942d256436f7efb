//! The OverlapTransformer model: weights, the two reference variants, the batched forward pass
//! and the fingerprint of what a descriptor depends on.

pub mod backward;
pub mod fingerprint;
pub mod forward;
pub mod kernels;
pub mod params;
pub mod pickle;
pub mod scratch;
pub mod shipped;
pub mod tape;
pub mod variant;
pub mod weights;

pub use fingerprint::Fingerprint;
pub use forward::{Network, Workspace, DESC_DIM};
pub use kernels::Precision;
pub use variant::Variant;
pub use weights::{Weights, WeightsSpec};

use crate::error::{Error, Result};
use crate::scan::{Preprocess, RangeImage};

/// A 256-float, unit-norm place descriptor.
pub type Descriptor = [f32; DESC_DIM];

/// The largest batch one forward pass takes; larger requests are split.
pub const MAX_BATCH: usize = 16;

/// A loaded network together with the preprocessing its descriptors assume.
pub struct Model {
    pub network: Network,
    pub preprocess: Preprocess,
    pub fingerprint: Fingerprint,
    /// Where the weights came from.
    pub source: String,
    /// True for `random:SEED` weights.
    pub untrained: bool,
}

impl Model {
    /// Loads weights and checks that the network fits the sensor profile. For `random:SEED`
    /// without an explicit variant, 32-beam profiles get the haomo32 network, others kitti64.
    pub fn load(spec: &WeightsSpec, preprocess: Preprocess) -> Result<Model> {
        let weights = Weights::load(spec, Variant::for_sensor(&preprocess.sensor))?;
        Self::from_weights(&weights, preprocess)
    }

    /// Builds the model from loaded weights.
    pub fn from_weights(weights: &Weights, preprocess: Preprocess) -> Result<Model> {
        let s = &preprocess.sensor;
        match weights.variant.encoder_output_height(s.height) {
            Some(1) => {}
            got => {
                return Err(Error::invalid(
                    format!("sensor profile {}", s.name),
                    format!(
                        "{} rows do not fit the {} network (its encoder needs to reduce them to 1, got {}); use weights for this sensor",
                        s.height,
                        weights.variant.name(),
                        got.map_or("none".to_string(), |h| h.to_string())
                    ),
                ))
            }
        }
        if weights.untrained {
            tracing::warn!(
                weights = %weights.source,
                "UNTRAINED random weights: descriptors are deterministic but do not recognize places; load a trained checkpoint for real use"
            );
        }
        Ok(Model {
            network: Network::new(weights),
            fingerprint: Fingerprint::new(weights, &preprocess),
            preprocess,
            source: weights.source.clone(),
            untrained: weights.untrained,
        })
    }

    /// The model computing its products in `precision`: its fingerprint records it, so maps
    /// never mix descriptors of two precisions. bf16 runs on every CPU, with the same
    /// descriptors; where the CPU lacks AVX512-BF16 it is emulated, slower than f32, and a
    /// warning says so.
    pub fn with_precision(mut self, precision: Precision) -> Model {
        if let Some(warning) = precision.emulation_warning() {
            tracing::warn!("{warning}");
        }
        self.network.precision = precision;
        self.fingerprint.precision = precision;
        self
    }

    /// Descriptors of preprocessed images (each `sensor.height x sensor.width`), in order,
    /// batched by [`MAX_BATCH`].
    pub fn describe(&self, images: &[&RangeImage], ws: &mut Workspace) -> Result<Vec<Descriptor>> {
        let (h, w) = (self.preprocess.sensor.height, self.preprocess.sensor.width);
        for img in images {
            if img.h != h || img.w != w {
                return Err(Error::invalid(
                    "range image",
                    format!("is {} x {}, the model expects {h} x {w}", img.h, img.w),
                ));
            }
        }
        let mut out = Vec::with_capacity(images.len());
        let mut batch = Vec::new();
        let mut desc = Vec::new();
        for chunk in images.chunks(MAX_BATCH) {
            batch.clear();
            for img in chunk {
                batch.extend_from_slice(&img.data);
            }
            desc.resize(chunk.len() * DESC_DIM, 0.0);
            self.network.forward(&batch, chunk.len(), h, w, &mut desc, ws, None);
            for d in desc.chunks_exact(DESC_DIM) {
                out.push(d.try_into().unwrap());
            }
        }
        Ok(out)
    }

    /// Descriptors of scan files (`N x 256`, in order): each batch is decoded and projected in
    /// parallel, then run through the network; `progress` gets the size of each finished batch.
    pub fn describe_files(
        &self,
        paths: &[&std::path::Path],
        limits: &crate::scan::DecodeLimits,
        ws: &mut Workspace,
        progress: &dyn Fn(usize),
    ) -> Result<Vec<f32>> {
        use rayon::prelude::*;
        let mut out = Vec::with_capacity(paths.len() * DESC_DIM);
        for chunk in paths.chunks(MAX_BATCH) {
            let images = chunk
                .par_iter()
                .map(|p| {
                    let img = self.preprocess.image_from_file(p, limits)?;
                    self.preprocess.check_usable(&p.display().to_string(), &img)?;
                    Ok(img)
                })
                .collect::<Result<Vec<_>>>()?;
            let refs: Vec<_> = images.iter().collect();
            for d in self.describe(&refs, ws)? {
                out.extend_from_slice(&d);
            }
            progress(chunk.len());
        }
        Ok(out)
    }

    /// Descriptors of raw network inputs (`b` images of `h x w`, already preprocessed).
    pub fn describe_raw(&self, images: &[f32], b: usize, ws: &mut Workspace) -> Vec<f32> {
        let (h, w) = (self.preprocess.sensor.height, self.preprocess.sensor.width);
        let mut out = vec![0f32; b * DESC_DIM];
        self.network.forward(images, b, h, w, &mut out, ws, None);
        out
    }
}
