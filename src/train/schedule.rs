//! The learning-rate schedule: the reference trainer's step decay (`--lr-gamma` every
//! `--lr-step` epochs), a linear warm-up, and an optional decay to zero by the end of the run,
//! over the whole run or from a fraction of it on (`--lr-decay-from`: warm-up, a constant rate,
//! then a cool-down; Hägele et al., "Scaling Laws and Compute-Optimal Training Beyond Fixed
//! Training Durations", NeurIPS 2024).
//!
//! The end of a run is its planned steps or, under a time budget (`--max-minutes`), that time,
//! whichever comes first: a budgeted recipe does not know its step count on a machine it has not
//! run on, and a decay that ends with the budget anneals on a slow machine and a fast one alike
//! (Li, Yumer and Ramanan, "Budgeted Training", ICLR 2020: a linear decay to zero over the budget).

/// How the learning rate falls to zero by the end of the run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Decay {
    /// No decay (the reference trainer).
    None,
    /// `1 - p`.
    Linear,
    /// `(1 + cos(pi p)) / 2`.
    Cosine,
}

impl Decay {
    pub fn parse(s: &str) -> Option<Decay> {
        match s {
            "none" => Some(Decay::None),
            "linear" => Some(Decay::Linear),
            "cosine" => Some(Decay::Cosine),
            _ => None,
        }
    }

    /// The factor at progress `p` (0 at the start, 1 at the end; clamped).
    pub fn factor(self, p: f64) -> f64 {
        let p = p.clamp(0.0, 1.0);
        match self {
            Decay::None => 1.0,
            Decay::Linear => 1.0 - p,
            Decay::Cosine => 0.5 * (1.0 + (std::f64::consts::PI * p).cos()),
        }
    }
}

/// Where a run is between its start and its end, 0..=1: the larger of the steps done over the
/// steps planned and, with a budget, the seconds spent over the budget's seconds.
pub fn progress(step: u64, planned_steps: u64, elapsed_s: f64, budget_s: Option<f64>) -> f64 {
    let by_steps = if planned_steps == 0 { 0.0 } else { step as f64 / planned_steps as f64 };
    let by_time = budget_s.filter(|b| *b > 0.0).map_or(0.0, |b| elapsed_s / b);
    by_steps.max(by_time).clamp(0.0, 1.0)
}

/// How far into its decay a run at `progress` is, when the decay starts at `from` of the run
/// (0: the whole run decays): 0 until `from`, then rising linearly to 1 at the end.
pub fn decay_progress(progress: f64, from: f64) -> f64 {
    if from <= 0.0 {
        return progress.clamp(0.0, 1.0);
    }
    ((progress - from) / (1.0 - from)).clamp(0.0, 1.0)
}

/// The learning rate of optimizer step `step` (0-based): `base` (the epoch's, after
/// `--lr-gamma`), times the warm-up's `(step + 1) / warmup` while below 1, times the decay.
pub fn learning_rate(base: f64, step: u64, warmup: usize, decay: Decay, progress: f64) -> f64 {
    let warm = match warmup {
        0 => 1.0,
        n => ((step + 1) as f64 / n as f64).min(1.0),
    };
    base * warm * decay.factor(progress)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decays_end_at_zero_and_fall_monotonically() {
        for d in [Decay::Linear, Decay::Cosine] {
            assert_eq!(d.factor(0.0), 1.0);
            assert!(d.factor(1.0).abs() < 1e-12, "{d:?}");
            assert_eq!(d.factor(2.0), d.factor(1.0), "clamped past the end");
            let f: Vec<f64> = (0..=100).map(|i| d.factor(i as f64 / 100.0)).collect();
            assert!(f.windows(2).all(|w| w[1] <= w[0]), "{d:?} falls");
        }
        assert!((Decay::Linear.factor(0.25) - 0.75).abs() < 1e-12);
        assert!((Decay::Cosine.factor(0.5) - 0.5).abs() < 1e-12);
        assert_eq!(Decay::None.factor(0.9), 1.0);
        assert_eq!(Decay::parse("cosine"), Some(Decay::Cosine));
        assert_eq!(Decay::parse("step"), None);
    }

    #[test]
    fn progress_is_the_nearer_end() {
        assert_eq!(progress(50, 100, 10.0, Some(100.0)), 0.5, "steps first");
        assert_eq!(progress(10, 100, 80.0, Some(100.0)), 0.8, "the budget first");
        assert_eq!(progress(10, 100, 80.0, None), 0.1, "no budget");
        assert_eq!(progress(10, 0, 0.0, None), 0.0);
        assert_eq!(progress(300, 100, 0.0, None), 1.0, "clamped");
    }

    #[test]
    fn a_late_decay_holds_the_rate_then_ends_at_zero() {
        assert_eq!(decay_progress(0.3, 0.0), 0.3, "from 0: the whole run");
        assert_eq!(decay_progress(0.0, 0.8), 0.0);
        assert_eq!(decay_progress(0.8, 0.8), 0.0, "held until the decay starts");
        assert!((decay_progress(0.9, 0.8) - 0.5).abs() < 1e-12, "half way through the cool-down");
        assert_eq!(decay_progress(1.0, 0.8), 1.0);
        assert_eq!(decay_progress(1.5, 0.8), 1.0, "clamped");
        // the rate through a run with a cool-down over its last fifth
        let lr = |p: f64| learning_rate(1e-4, 1000, 100, Decay::Linear, decay_progress(p, 0.8));
        assert_eq!(lr(0.5), 1e-4);
        assert_eq!(lr(0.8), 1e-4);
        assert!((lr(0.95) - 2.5e-5).abs() < 1e-18);
        assert_eq!(lr(1.0), 0.0);
        let f: Vec<f64> = (0..=100).map(|i| lr(i as f64 / 100.0)).collect();
        assert!(f.windows(2).all(|w| w[1] <= w[0]), "never rises");
    }

    #[test]
    fn warm_up_then_decay() {
        // the reference trainer's schedule is unchanged: no warm-up, no decay
        assert_eq!(learning_rate(5e-6, 0, 0, Decay::None, 0.7), 5e-6);
        assert!((learning_rate(1e-4, 0, 100, Decay::None, 0.0) - 1e-6).abs() < 1e-18);
        assert_eq!(learning_rate(1e-4, 99, 100, Decay::None, 0.0), 1e-4);
        assert!((learning_rate(1e-4, 500, 100, Decay::Linear, 0.5) - 5e-5).abs() < 1e-18);
        assert_eq!(learning_rate(1e-4, 500, 100, Decay::Linear, 1.0), 0.0);
    }
}
