//! `overlapd describe`: scans to descriptors.

use super::common::PreprocessArgs;
use overlapd::model::{Precision, Workspace, DESC_DIM};
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights: a .pth/.pth.tar/.safetensors checkpoint, shipped (the trained model compiled
    /// into overlapd, models/README.md), or random:SEED (untrained, for tests).
    #[arg(long, env = "OVERLAPD_WEIGHTS", default_value = overlapd::model::shipped::SPEC)]
    pub weights: String,
    #[command(flatten)]
    pub pre: PreprocessArgs,
    /// The products' arithmetic: f32 (the reference's, the default) or bf16 (bf16 operands,
    /// f32 sums: faster on AVX512-BF16, emulated elsewhere; descriptors within 4e-3 of f32's).
    /// The fingerprint records it, so a map never mixes the two.
    #[arg(long, value_enum, env = "OVERLAPD_PRECISION", default_value_t = Precision::F32)]
    pub precision: Precision,
    /// Output `.npy`: N x 256 float32, rows in argument order.
    #[arg(long)]
    pub out: PathBuf,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Scans: KITTI .bin, .pcd, or .npy range images.
    #[arg(required = true)]
    pub scans: Vec<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    super::common::init_threads(a.threads);
    let pre = a.pre.preprocess()?;
    let limits = a.pre.limits();
    let model = super::common::load_model(Some(&a.weights), pre)?.with_precision(a.precision);
    let pb = super::common::progress(a.scans.len() as u64, "describe");
    let paths: Vec<&std::path::Path> = a.scans.iter().map(|p| p.as_path()).collect();
    let out = model.describe_files(&paths, &limits, &mut Workspace::default(), &|n| pb.inc(n as u64))?;
    pb.finish_and_clear();
    overlapd::scan::decode::write_npy_f32(&a.out, &[a.scans.len(), DESC_DIM], &out)?;
    println!(
        "wrote {} descriptors ({} x {DESC_DIM} float32 .npy, model {}, fingerprint {}) to {}",
        a.scans.len(),
        a.scans.len(),
        model.source,
        model.fingerprint.id(),
        a.out.display()
    );
    Ok(())
}
