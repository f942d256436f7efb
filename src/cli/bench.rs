//! `overlapd bench`: medians on this machine, as a table or one JSON object.

use overlapd::model::{Model, WeightsSpec, Workspace};
use overlapd::scan::{self, Preprocess};
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Threads for inference (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Repetitions per figure (medians are reported).
    #[arg(long, default_value_t = 15)]
    pub reps: usize,
}

/// Median wall time of `f` in milliseconds over `reps` runs after one warm-up.
pub fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..reps.max(1))
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[t.len() / 2]
}

/// A KITTI-like scan as `.bin` bytes: 64 beams x 2000 azimuth steps over a ground plane and walls.
pub fn synthetic_scan_bytes() -> Vec<u8> {
    let mut out = Vec::with_capacity(64 * 2000 * 16);
    for beam in 0..64 {
        let pitch = (3.0f64 - 28.0 * beam as f64 / 63.0).to_radians();
        for step in 0..2000 {
            let yaw = step as f64 / 2000.0 * std::f64::consts::TAU;
            // ground at -1.73 m below the sensor, walls on a 30 m square
            let dir = [pitch.cos() * yaw.cos(), pitch.cos() * yaw.sin(), pitch.sin()];
            let t_ground = if dir[2] < 0.0 { -1.73 / dir[2] } else { f64::INFINITY };
            let t_wall = 30.0 / dir[0].abs().max(dir[1].abs());
            let t = t_ground.min(t_wall) * (1.0 + 0.002 * ((beam * 31 + step * 17) % 7) as f64);
            for v in [dir[0] * t, dir[1] * t, dir[2] * t, 0.3] {
                out.extend_from_slice(&(v as f32).to_le_bytes());
            }
        }
    }
    out
}

pub fn run(a: Args) -> anyhow::Result<()> {
    super::common::init_threads(a.threads);
    let threads = rayon::current_num_threads();
    let pre = Preprocess::default();
    let model = Model::load(&WeightsSpec::Random { seed: 7, variant: None }, pre.clone())?;
    let bytes = synthetic_scan_bytes();
    let limits = scan::DecodeLimits::default();
    let projection_ms = median_ms(a.reps * 2, || {
        let c = scan::decode("bench.bin", &bytes, scan::ScanFormat::Bin, &limits).unwrap();
        std::hint::black_box(pre.image("bench.bin", c).unwrap());
    });
    let img = pre.image("bench.bin", scan::decode("bench.bin", &bytes, scan::ScanFormat::Bin, &limits)?)?;
    let mut ws = Workspace::default();
    let b1 = img.data.clone();
    let inference_ms_b1 = median_ms(a.reps, || {
        std::hint::black_box(model.describe_raw(&b1, 1, &mut ws));
    });
    let b8: Vec<f32> = (0..8).flat_map(|_| img.data.iter().copied()).collect();
    let inference_ms_b8 = median_ms(a.reps.div_ceil(2), || {
        std::hint::black_box(model.describe_raw(&b8, 8, &mut ws));
    }) / 8.0;
    let model_resident_mb = model.network.resident_bytes() as f64 / 1e6;
    // one profiled pass per batch size: where the time goes, stage by stage
    let mut stages = |b: usize, input: &[f32]| {
        let mut runs: Vec<Vec<(&'static str, f64)>> = Vec::new();
        for _ in 0..a.reps.clamp(1, 5) {
            ws.profile = Some(Vec::new());
            std::hint::black_box(model.describe_raw(input, b, &mut ws));
            runs.push(ws.profile.take().unwrap());
        }
        // per-stage median, ms per scan
        (0..runs[0].len())
            .map(|i| {
                let mut v: Vec<f64> = runs.iter().map(|r| r[i].1).collect();
                v.sort_by(|x, y| x.total_cmp(y));
                (runs[0][i].0, v[v.len() / 2] / b as f64)
            })
            .collect::<Vec<_>>()
    };
    let stages_b1 = stages(1, &b1);
    let stages_b8 = stages(8, &b8);
    let obj = serde_json::json!({
        "threads": threads,
        "projection_ms": projection_ms,
        "inference_ms_b1": inference_ms_b1,
        "inference_ms_b8": inference_ms_b8,
        "model_resident_mb": model_resident_mb,
        "stages_ms_b1": stages_b1.iter().map(|(n, t)| (n.to_string(), serde_json::Value::from(*t))).collect::<serde_json::Map<String, serde_json::Value>>(),
        "stages_ms_b8": stages_b8.iter().map(|(n, t)| (n.to_string(), serde_json::Value::from(*t))).collect::<serde_json::Map<String, serde_json::Value>>(),
    });
    if a.json {
        println!("{obj}");
    } else {
        println!("threads               {threads}");
        println!("projection            {projection_ms:8.2} ms per scan ({} points)", bytes.len() / 16);
        println!("inference, batch 1    {inference_ms_b1:8.2} ms per scan");
        println!("inference, batch 8    {inference_ms_b8:8.2} ms per scan");
        println!("model resident        {model_resident_mb:8.1} MB");
        println!("stages (ms per scan)  {:>10} {:>10}", "batch 1", "batch 8");
        for ((name, t1), (_, t8)) in stages_b1.iter().zip(&stages_b8) {
            println!("  {name:<19} {t1:10.2} {t8:10.2}");
        }
    }
    Ok(())
}
