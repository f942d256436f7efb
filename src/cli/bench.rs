//! `overlapd bench`: medians on this machine, as a table or one JSON object.

use overlapd::index::{search_kernel, Filter, Index, KernelChoice};
use overlapd::model::{Model, Precision, WeightsSpec, Workspace, DESC_DIM};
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
    /// Also time exact top-10 search over this many random unit descriptors (one query, and
    /// batches of 64), as `../shared/bench/anchors.py` times FAISS IndexFlatL2. Batches are timed
    /// with every scan kernel the CPU has (AVX-512 VNNI, AVX2), interleaved.
    #[arg(long)]
    pub places: Option<usize>,
    /// Also time one training step (13 images: forward, backward, Adam), as anchors.py times PyTorch's.
    #[arg(long)]
    pub train: bool,
    /// The products' arithmetic: f32 (the reference's) or bf16 (bf16 operands, f32 sums; native
    /// on AVX512-BF16, emulated elsewhere).
    #[arg(long, value_enum, default_value_t = Precision::F32)]
    pub precision: Precision,
    /// Instead: register the scan pairs of this file from their initial guesses and print one
    /// JSON line, as `../shared/bench/registration_anchor.py` does for small_gicp on the same
    /// file (`overlapd eval --pose` writes one, `pairs.json`). The fastest of --reps runs of a
    /// pair counts.
    #[arg(long, value_name = "PAIRS.json")]
    pub pairs: Option<std::path::PathBuf>,
}

/// Median ms of one training step on 13 copies of `img`, the step's phases (ms), and the median
/// of a step on half of each image's columns (`train --keep-columns 0.5`).
fn bench_train(
    img: &[f32],
    h: usize,
    w: usize,
    reps: usize,
    precision: Precision,
) -> (f64, Vec<(&'static str, f64)>, f64) {
    use overlapd::model::{Network, Variant, Weights};
    use overlapd::train::{Adam, Trainer};
    let mut net = Network::new(&Weights::random(7, Variant::Kitti64));
    net.precision = precision;
    let adam = Adam::new(&net, 5e-6, 0.9, 0.999, 1e-8);
    let mut trainer = Trainer::new(net, adam);
    let batch: Vec<f32> = (0..13).flat_map(|_| img.iter().copied()).collect();
    let step = median_ms(reps.clamp(2, 5), || {
        std::hint::black_box(trainer.step(&batch, h, w, 6, 6, 0.5));
    });
    // the phases of one more (warm) step, for the table
    let (_, phases) = overlapd::profile::span_times(overlapd::profile::PHASE, || trainer.step(&batch, h, w, 6, 6, 0.5));
    let mut rng = overlapd::sim::rng::Rng::new(1, &[]);
    let half = overlapd::train::data::keep_columns(&batch, 13, h, w, w / 2, &mut rng);
    let half_ms = median_ms(reps.clamp(2, 5), || {
        std::hint::black_box(trainer.step(&half, h, w / 2, 6, 6, 0.5));
    });
    (step, phases, half_ms)
}

/// `n` random unit descriptors (row-major), deterministic in `seed`.
pub fn random_unit_descriptors(n: usize, seed: u64) -> Vec<f32> {
    use rayon::prelude::*;
    let mut data = vec![0f32; n * DESC_DIM];
    data.par_chunks_exact_mut(DESC_DIM).enumerate().for_each(|(i, row)| {
        let mut z = seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        for v in row.iter_mut() {
            // splitmix64, uniform in [-1, 1)
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            x ^= x >> 31;
            *v = (x >> 40) as f32 / (1u64 << 23) as f32 - 1.0;
        }
        let n = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        row.iter_mut().for_each(|v| *v /= n);
    });
    data
}

/// Search figures over `n` places.
struct SearchFigures {
    single_ms: f64,
    batch64_ms_per_query: f64,
    /// The same, with each scan kernel the CPU has.
    batch64_by_kernel: Vec<(&'static str, f64)>,
    /// One query by a plain scan of the f32 rows (what the reduced copy replaced).
    f32_single_ms: f64,
    resident_mb: f64,
}

/// Search figures over `n` places.
fn bench_search(n: usize, reps: usize) -> SearchFigures {
    let index = Index::from_rows(random_unit_descriptors(n, 7));
    // queries near stored places, as the FAISS anchor builds them
    let queries: Vec<f32> = (0..64.min(n)).flat_map(|r| index.row(r).iter().map(|v| v + 0.01)).collect();
    let single = median_ms(reps.clamp(3, 10), || {
        std::hint::black_box(index.search(&queries[..DESC_DIM], 10, &Filter::all()));
    });
    let f32_single = median_ms(reps.clamp(3, 10), || {
        std::hint::black_box(index.search_f32(&queries[..DESC_DIM], 10, &Filter::all()));
    });
    let nq = queries.len() / DESC_DIM;
    // every kernel this CPU has, interleaved round by round so that they share the machine's
    // moods; the batch figure is the default kernel's
    // (the portable kernel, some 40 times slower, only where it is the one there is)
    let mut kernels: Vec<KernelChoice> =
        [KernelChoice::Vnni, KernelChoice::Avx2].into_iter().filter(|k| k.available()).collect();
    if kernels.is_empty() {
        kernels.push(KernelChoice::Portable);
    }
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); kernels.len()];
    for round in 0..=reps.clamp(3, 5) {
        for (t, &k) in times.iter_mut().zip(&kernels) {
            let start = Instant::now();
            std::hint::black_box(index.search_batch_using(k, &queries, 10, &Filter::all()));
            // the first round warms up
            if round > 0 {
                t.push(start.elapsed().as_secs_f64() * 1e3 / nq as f64);
            }
        }
    }
    let by_kernel: Vec<(&'static str, f64)> = kernels.iter().zip(times).map(|(k, t)| (k.name(), median(t))).collect();
    let batch = by_kernel.iter().find(|(n, _)| *n == search_kernel().name()).map_or(f64::NAN, |b| b.1);
    SearchFigures {
        single_ms: single,
        batch64_ms_per_query: batch,
        batch64_by_kernel: by_kernel,
        f32_single_ms: f32_single,
        resident_mb: index.resident_bytes() as f64 / 1e6,
    }
}

/// Median wall time of `f` in milliseconds over `reps` runs after one warm-up.
pub fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps.max(1))
            .map(|_| {
                let s = Instant::now();
                f();
                s.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// The median of `t` (the upper one of an even count).
fn median(mut t: Vec<f64>) -> f64 {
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
    if let Some(p) = &a.pairs {
        return super::bench_pairs::run(p, a.reps.min(5));
    }
    let threads = rayon::current_num_threads();
    let pre = Preprocess::default();
    let model = Model::load(&WeightsSpec::Random { seed: 7, variant: None }, pre.clone())?.with_precision(a.precision);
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
            let (_, t) = overlapd::profile::span_times(overlapd::profile::STAGE, || {
                std::hint::black_box(model.describe_raw(input, b, &mut ws));
            });
            runs.push(t);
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
    let mut obj = serde_json::json!({
        "threads": threads,
        "precision": a.precision.name(),
        "projection_ms": projection_ms,
        "inference_ms_b1": inference_ms_b1,
        "inference_ms_b8": inference_ms_b8,
        "model_resident_mb": model_resident_mb,
        "stages_ms_b1": stages_b1.iter().map(|(n, t)| (n.to_string(), serde_json::Value::from(*t))).collect::<serde_json::Map<String, serde_json::Value>>(),
        "stages_ms_b8": stages_b8.iter().map(|(n, t)| (n.to_string(), serde_json::Value::from(*t))).collect::<serde_json::Map<String, serde_json::Value>>(),
    });
    let search = a.places.filter(|&n| n > 0).map(|n| (n, bench_search(n, a.reps)));
    if let Some((n, f)) = &search {
        obj["search_places"] = (*n).into();
        obj["search_kernel"] = search_kernel().name().into();
        obj["search_batch64_ms_per_query_by_kernel"] =
            f.batch64_by_kernel.iter().map(|(k, t)| (k.to_string(), serde_json::Value::from(*t))).collect();
        obj["search_single_ms"] = f.single_ms.into();
        obj["search_batch64_ms_per_query"] = f.batch64_ms_per_query.into();
        obj["search_f32_single_ms"] = f.f32_single_ms.into();
        obj["search_resident_mb"] = f.resident_mb.into();
    }
    let train = a.train.then(|| bench_train(&img.data, img.h, img.w, a.reps, a.precision));
    if let Some((ms, _, half_ms)) = &train {
        obj["train_step_ms"] = (*ms).into();
        obj["train_step_half_columns_ms"] = (*half_ms).into();
    }
    if a.json {
        println!("{obj}");
    } else {
        println!("threads               {threads}");
        println!("precision             {}", a.precision);
        println!("projection            {projection_ms:8.2} ms per scan ({} points)", bytes.len() / 16);
        println!("inference, batch 1    {inference_ms_b1:8.2} ms per scan");
        println!("inference, batch 8    {inference_ms_b8:8.2} ms per scan");
        println!("model resident        {model_resident_mb:8.1} MB");
        println!("stages (ms per scan)  {:>10} {:>10}", "batch 1", "batch 8");
        for ((name, t1), (_, t8)) in stages_b1.iter().zip(&stages_b8) {
            println!("  {name:<19} {t1:10.2} {t8:10.2}");
        }
        if let Some((n, f)) = &search {
            println!("search, {n} places, top-10 (exact; {} kernel)", search_kernel().name());
            println!("  one query           {:8.2} ms", f.single_ms);
            println!("  batches of 64       {:8.3} ms per query", f.batch64_ms_per_query);
            for (k, t) in &f.batch64_by_kernel {
                println!("    {k:<17} {t:8.3} ms per query");
            }
            println!("  one query, f32 scan {:8.2} ms", f.f32_single_ms);
            println!("  index resident      {:8.1} MB", f.resident_mb);
        }
        if let Some((ms, phases, half_ms)) = &train {
            println!("training step (13)    {ms:8.1} ms");
            for (name, t) in phases {
                println!("  {name:<19} {t:8.1} ms");
            }
            println!("  half the columns    {half_ms:8.1} ms (train --keep-columns 0.5)");
        }
    }
    Ok(())
}
