//! `overlapd project`: scans to range images.

use super::common::PreprocessArgs;
use anyhow::Context;
use rayon::prelude::*;
use std::path::PathBuf;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub pre: PreprocessArgs,
    /// Output directory; one `<stem>.npy` per scan.
    #[arg(long)]
    pub out: PathBuf,
    /// Scans: KITTI .bin, .pcd, or .npy range images.
    #[arg(required = true)]
    pub scans: Vec<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let pre = a.pre.preprocess()?;
    let limits = a.pre.limits();
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut stems = std::collections::HashMap::new();
    for s in &a.scans {
        let stem = s.file_stem().map(|x| x.to_string_lossy().into_owned()).unwrap_or_default();
        if let Some(prev) = stems.insert(stem.clone(), s) {
            anyhow::bail!("{} and {} would both write {stem}.npy", prev.display(), s.display());
        }
    }
    let pb = super::common::progress(a.scans.len() as u64, "project");
    a.scans.par_iter().try_for_each(|scan| -> anyhow::Result<()> {
        let img = pre.image_from_file(scan, &limits)?;
        let stem = scan.file_stem().unwrap_or_default().to_string_lossy();
        let out = a.out.join(format!("{stem}.npy"));
        overlapd::scan::decode::write_npy_f32(&out, &[img.h, img.w], &img.data)?;
        pb.inc(1);
        Ok(())
    })?;
    pb.finish_and_clear();
    let (h, w) = (pre.sensor.height, pre.sensor.width);
    println!("wrote {} range images ({h} x {w} float32 .npy) to {}", a.scans.len(), a.out.display());
    Ok(())
}
