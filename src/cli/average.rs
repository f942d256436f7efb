//! `overlapd average`: the mean of several checkpoints of one training run, or one checkpoint
//! stored in another element type.

use anyhow::Context;
use overlapd::model::weights::StorageType;
use overlapd::model::{Variant, Weights, WeightsSpec};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where to write the mean (`.safetensors`).
    #[arg(long)]
    pub out: PathBuf,
    /// The element type to write: f32 (as trained), f16 (half the bytes; the shipped model's)
    /// or bf16.
    #[arg(long, value_enum, default_value_t = StorageType::F32)]
    pub dtype: StorageType,
    /// Checkpoints of one run (`.safetensors` or torch.save) of one model; one alone is written
    /// as it is, in --dtype.
    #[arg(required = true, num_args = 1..)]
    pub weights: Vec<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let all = a
        .weights
        .iter()
        .map(|p| {
            if p.to_string_lossy().starts_with("random:") {
                anyhow::bail!("{}: average reads checkpoint files, not random:SEED", p.display());
            }
            Ok(Weights::load(&WeightsSpec::File(p.clone()), Variant::Kitti64)?)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let mean = Weights::mean(&all)?;
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    mean.save_safetensors_as(&a.out, a.dtype)?;
    let dtype = overlapd::train::config::value_name(a.dtype);
    match all.len() {
        1 => println!("wrote the {} checkpoint as {dtype} to {}", mean.variant.name(), a.out.display()),
        n => println!("wrote the mean of {n} {} checkpoints as {dtype} to {}", mean.variant.name(), a.out.display()),
    }
    Ok(())
}
