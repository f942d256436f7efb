//! A run's log, `train.json`: its settings, a row per step, per validation and per epoch; and
//! its plots (loss.png, val.png).

use crate::error::{Error, Result};
use crate::eval::report;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// One row of the step log.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct StepLog {
    pub epoch: usize,
    pub tuple: usize,
    pub loss: f64,
    pub grad_norm: f64,
    pub lr: f64,
    /// Seconds since the run (or the resumed part of it) started.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub elapsed_s: Option<f64>,
    /// batch losses: anchors with a loss above zero (batch-hard) or a pair kept by mining
    /// (multi-similarity), of those with a positive and a negative.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub active: Option<(usize, usize)>,
    /// --memory: active anchors whose hardest negative came from the memory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory_negatives: Option<usize>,
    /// --keep-columns: the columns each image of the step kept (the width after
    /// --keep-columns-until).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub columns: Option<usize>,
}

/// A validation during an epoch (--val-every) or at the end of the time budget.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct ValLog {
    pub step: u64,
    pub epoch: usize,
    pub tuple: usize,
    pub recall_at_1: f64,
    pub elapsed_s: f64,
}

impl ValLog {
    /// The progress line.
    pub fn line(&self) -> String {
        format!("step {}: validation Recall@1 {:.4}", self.step, self.recall_at_1)
    }
}

#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct EpochLog {
    pub epoch: usize,
    pub mean_loss: f64,
    pub tuples: usize,
    pub seconds: f64,
    pub lr: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub val_recall_at_1: Option<f64>,
}

#[derive(Serialize, Deserialize, Default, Clone, Debug)]
pub struct TrainLog {
    pub settings: serde_json::Value,
    pub queries: usize,
    pub skipped_queries: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub val_recall_at_1_initial: Option<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub val: Vec<ValLog>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vlad_init: Option<super::vlad_init::VladInit>,
    pub epochs: Vec<EpochLog>,
    pub steps: Vec<StepLog>,
    /// Written by a recipe run: the recipe file, its hash, the overrides and the kept weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recipe: Option<serde_json::Value>,
}

impl TrainLog {
    /// The validation Recall@1 of optimizer step `step`, when the last validation was of it.
    pub fn validated_at(&self, step: u64) -> Option<f64> {
        self.val.last().filter(|l| l.step == step).map(|l| l.recall_at_1)
    }

    /// Reads `dir/train.json` (none or unreadable: an empty log).
    pub fn read(dir: &Path) -> TrainLog {
        std::fs::read_to_string(dir.join("train.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok())
            .unwrap_or_default()
    }

    /// Writes `dir/train.json` and the plots.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let p = dir.join("train.json");
        let text = serde_json::to_vec_pretty(self).map_err(|e| Error::Internal(e.to_string()))?;
        std::fs::write(&p, text).map_err(|e| Error::io(&p, e))?;
        let steps: Vec<f64> = self.steps.iter().map(|s| s.loss).collect();
        let mut means = Vec::new();
        let mut i = 0;
        for e in &self.epochs {
            i += e.tuples;
            means.push((i.saturating_sub(e.tuples / 2), e.mean_loss));
        }
        report::plot_loss(&dir.join("loss.png"), &steps, &means)?;
        // Recall@1 against steps: before training, at each --val-every, after each epoch
        let mut points: Vec<(u64, f64)> = self.val_recall_at_1_initial.map(|r| (0, r)).into_iter().collect();
        points.extend(self.val.iter().map(|v| (v.step, v.recall_at_1)));
        let mut step = 0;
        for e in &self.epochs {
            step += e.tuples as u64;
            if let Some(r) = e.val_recall_at_1 {
                points.push((step, r));
            }
        }
        points.sort_by_key(|p| p.0);
        points.dedup_by_key(|p| p.0);
        if points.len() >= 2 {
            report::plot_validation(&dir.join("val.png"), &points)?;
        }
        Ok(())
    }
}
