//! Validation during training: loop-closure Recall@1 on a sequence (frames more than 100 back),
//! or place-recognition Recall@1 across drives with `eval`'s protocol (every 10th scan of a
//! query drive, a true match within a distance on the ground plane).

use super::config::TrainConfig;
use super::inputs::{images, overlap_params};
use super::run::Progress;
use crate::error::{Error, Result};
use crate::eval::dataset::{PoseFrame, Sequence};
use crate::eval::{metrics, overlap, protocol};
use crate::index::Index;
use crate::model::{Network, Workspace, DESC_DIM};
use crate::scan::{DecodeLimits, Preprocess};
use std::path::Path;

/// The query drive's stride: `eval --query-seq`'s default.
pub const QUERY_STEP: usize = 10;

pub struct Validation {
    images: Vec<f32>,
    /// Loop closure: true loops per frame. Place recognition: true references per query.
    gt: Vec<Vec<usize>>,
    /// Place recognition: the query images (the database is `images`).
    queries: Option<Vec<f32>>,
    h: usize,
    w: usize,
}

impl Validation {
    /// Loads the validation images and their ground truth (`query`: across drives; without:
    /// loop closure within `dir`, overlap ground truth cached beside it or in `out`).
    pub fn open(
        cfg: &TrainConfig,
        dir: &Path,
        query: Option<&Path>,
        pre: &Preprocess,
        limits: &DecodeLimits,
        out: &Path,
        progress: &dyn Progress,
    ) -> Result<Validation> {
        let (h, w) = (pre.sensor.height, pre.sensor.width);
        if let Some(qdir) = query {
            let db = Sequence::open(dir, PoseFrame::Absolute, None)?;
            let q = protocol::every_nth(&Sequence::open(qdir, PoseFrame::Absolute, None)?, QUERY_STEP);
            let gt = protocol::truth_within(&db, &q, cfg.val_distance);
            if !gt.iter().any(|g| !g.is_empty()) {
                return Err(Error::invalid(
                    format!("--val-query {}", qdir.display()),
                    format!("no query scan is within {} m of a --val scan, so Recall@1 is undefined", cfg.val_distance),
                ));
            }
            return Ok(Validation {
                images: images(&db, pre, limits, "val images", progress)?,
                queries: Some(images(&q, pre, limits, "val queries", progress)?),
                gt,
                h,
                w,
            });
        }
        let seq = Sequence::open(dir, PoseFrame::FirstFrame, None)?;
        let params = overlap_params(cfg, pre);
        let n = seq.frames.len();
        let key = crate::eval::loop_gt_key(&params, cfg.overlap_threshold, 100, cfg.gt_radius);
        let cache = crate::eval::cache_path(dir, out, &key);
        let gt = crate::eval::cached_gt(&cache, n, || {
            progress.start("val overlap", n as u64, 0);
            let g = overlap::loop_ground_truth(&seq, &params, 100, cfg.overlap_threshold, cfg.gt_radius, &|| {
                progress.inc(1)
            });
            progress.finish();
            g
        })?;
        if !gt.iter().any(|g| !g.is_empty()) {
            return Err(Error::invalid(
                format!("--val {}", dir.display()),
                "no frame revisits a place more than 100 frames back, so Recall@1 is undefined",
            ));
        }
        Ok(Validation { images: images(&seq, pre, limits, "val images", progress)?, queries: None, gt, h, w })
    }

    fn describe(&self, net: &Network, images: &[f32]) -> Vec<f32> {
        let s = self.h * self.w;
        let n = images.len() / s;
        let mut ws = Workspace::default();
        let mut desc = vec![0f32; n * DESC_DIM];
        for start in (0..n).step_by(16) {
            let b = 16.min(n - start);
            net.forward(
                &images[start * s..(start + b) * s],
                b,
                self.h,
                self.w,
                &mut desc[start * DESC_DIM..(start + b) * DESC_DIM],
                &mut ws,
                None,
            );
        }
        desc
    }

    /// Recall@1 of the network as it is now.
    pub fn recall_at_1(&self, net: &Network) -> f64 {
        let index = Index::from_rows(self.describe(net, &self.images));
        match &self.queries {
            Some(q) => {
                let qd = self.describe(net, q);
                let hits = index.search_batch(&qd, 1, &crate::index::Filter::all());
                let cands: Vec<metrics::Candidates> =
                    hits.into_iter().map(|h| h.into_iter().map(|h| (h.row, h.dist2)).collect()).collect();
                metrics::place_recognition(index.len(), &self.gt, &cands, 1).recall_at_1
            }
            None => {
                let cands = crate::eval::loop_candidates(&index, 100, 1);
                metrics::loop_closure(index.len(), &self.gt, &cands, 1).recall_at_1
            }
        }
    }
}
