//! `overlapd average`: the mean of several checkpoints of one training run.

use anyhow::Context;
use overlapd::model::{Variant, Weights, WeightsSpec};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Where to write the mean (`.safetensors`).
    #[arg(long)]
    pub out: PathBuf,
    /// Checkpoints of one run (`.safetensors` or torch.save), at least two, of one model.
    #[arg(required = true, num_args = 2..)]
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
    mean.save_safetensors(&a.out)?;
    println!("wrote the mean of {} {} checkpoints to {}", all.len(), mean.variant.name(), a.out.display());
    Ok(())
}
