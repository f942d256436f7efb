//! Flags shared by several subcommands, and progress bars.

use clap::Args;
use overlapd::scan::{DecodeLimits, Preprocess, SensorProfile};

/// How scans become network input.
#[derive(Args, Debug, Clone)]
pub struct PreprocessArgs {
    /// Sensor profile: kitti64, haomo32, or a TOML file (beams, width, fov_up, fov_down).
    #[arg(long, default_value_t = Preprocess::default().sensor.name, env = "OVERLAPD_SENSOR")]
    pub sensor: String,
    /// Points at or beyond this range (metres) are dropped.
    #[arg(long, default_value_t = Preprocess::default().max_range, env = "OVERLAPD_MAX_RANGE")]
    pub max_range: f32,
    /// Round-trip images through 8-bit PNG as the reference training pipeline does (default).
    #[arg(long, overrides_with = "no_png8")]
    pub png8: bool,
    /// Feed raw float ranges to the network instead.
    #[arg(long = "no-png8", overrides_with = "png8")]
    pub no_png8: bool,
    /// Refuse point clouds with more points than this.
    #[arg(long, default_value_t = DecodeLimits::default().max_points)]
    pub max_points: usize,
}

impl PreprocessArgs {
    /// Validates the flags into a [`Preprocess`].
    pub fn preprocess(&self) -> anyhow::Result<Preprocess> {
        let sensor = SensorProfile::parse(&self.sensor)?;
        if !(self.max_range.is_finite() && self.max_range > 0.0) {
            anyhow::bail!("--max-range must be a positive number of metres, got {}", self.max_range);
        }
        Ok(Preprocess { sensor, max_range: self.max_range, png8: !self.no_png8 })
    }

    pub fn limits(&self) -> DecodeLimits {
        DecodeLimits { max_points: self.max_points }
    }
}

/// A progress bar on stderr; indicatif draws nothing when stderr is not a terminal.
pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg:>10} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
            .expect("progress template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// Uses `threads` rayon threads (0: one per core) for the rest of the process.
pub fn init_threads(threads: usize) {
    if threads > 0 {
        // fails only if the pool was already built, which is fine
        let _ = rayon::ThreadPoolBuilder::new().num_threads(threads).build_global();
    }
}

/// Loads `--weights` (the shipped model when not given) for `pre`, and says which it loaded.
pub fn load_model(weights: Option<&str>, pre: Preprocess) -> anyhow::Result<overlapd::model::Model> {
    use overlapd::model::{shipped, Model, Variant, WeightsSpec};
    let spec = WeightsSpec::parse(weights.unwrap_or(shipped::SPEC))?;
    if spec == WeightsSpec::Shipped && Variant::for_sensor(&pre.sensor) != shipped::VARIANT {
        anyhow::bail!(
            "--sensor {}: {} rows, and the shipped model ({}) is the {}-row {} network: give --weights \
             trained for this sensor (docs/training.md: fine-tune with `overlapd train --init shipped`)",
            pre.sensor.name,
            pre.sensor.height,
            shipped::NAME,
            64,
            shipped::VARIANT.name()
        );
    }
    let model = Model::load(&spec, pre)?;
    if model.untrained {
        eprintln!(
            "warning: {} is UNTRAINED (deterministic random weights, for tests): its descriptors do not \
             recognize places; leave --weights out for the shipped model",
            model.source
        );
    }
    tracing::info!(model = %model.source, fingerprint = %model.fingerprint, "model loaded");
    Ok(model)
}
