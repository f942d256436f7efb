//! `overlapd eval`: the paper's evaluation on a sequence (loop closure) or between two
//! sequences (place recognition), with the same index the server uses.

use super::common::PreprocessArgs;
use anyhow::Context;
use overlapd::eval::dataset::{planar_distance, PoseFrame, Sequence};
use overlapd::eval::metrics::{self, Candidates, LoopClosure};
use overlapd::eval::overlap::{self, Normalization, OverlapParams};
use overlapd::eval::pose::{localize_queries, PoseDatabase, PoseEvalParams, PoseReport};
use overlapd::eval::report;
use overlapd::eval::scan_context::{self, ScanContext};
use overlapd::index::{Filter, Index};
use overlapd::model::{Model, Workspace, DESC_DIM};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Weights: a checkpoint, shipped or random:SEED [default: shipped, the trained model
    /// compiled into overlapd; none with --descriptors].
    #[arg(long, env = "OVERLAPD_WEIGHTS")]
    pub weights: Option<String>,
    #[command(flatten)]
    pub pre: PreprocessArgs,
    /// The products' arithmetic: f32 (the reference's, the default) or bf16 (bf16 operands,
    /// f32 sums: faster on AVX512-BF16, emulated elsewhere; descriptors within 4e-3 of f32's).
    /// The fingerprint records it, so a map never mixes the two.
    #[arg(long, value_enum, env = "OVERLAPD_PRECISION", default_value_t = overlapd::model::Precision::F32)]
    pub precision: overlapd::model::Precision,
    /// The sequence (KITTI layout). Alone: loop closure within it. With --query-seq: the database.
    pub seq_dir: PathBuf,
    /// A second sequence whose every 10th scan is a query (place recognition across drives).
    #[arg(long)]
    pub query_seq: Option<PathBuf>,
    /// LiDAR-frame poses of SEQ_DIR (12 numbers a line, by file number), instead of poses.txt + calib.txt.
    #[arg(long)]
    pub lidar_poses: Option<PathBuf>,
    /// LiDAR-frame poses of --query-seq, likewise.
    #[arg(long)]
    pub query_lidar_poses: Option<PathBuf>,
    /// Descriptors of SEQ_DIR's scans from `overlapd describe` (N x 256 .npy), instead of --weights.
    #[arg(long)]
    pub descriptors: Option<PathBuf>,
    /// Ground truth JSON (a list per query of true frame positions) instead of computing overlaps.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Output directory for report.json, pr_curve.png, recall_at_n.png (and for place
    /// recognition queries.csv: each query's nearest true reference and each method's first
    /// candidate).
    #[arg(long, default_value = "eval-report")]
    pub out: PathBuf,
    /// Overlap inlier threshold in metres (the reference code uses 1.2; the paper's text says 1).
    #[arg(long, default_value_t = 1.2)]
    pub tau: f64,
    /// Overlap normalization: query (the reference code) or min (the paper's Eq. 7).
    #[arg(long, default_value = "query", value_parser = ["query", "min"])]
    pub normalization: String,
    /// A true loop / reference has overlap above this.
    #[arg(long, default_value_t = 0.3)]
    pub overlap_threshold: f64,
    /// Max range of the overlap projection, metres.
    #[arg(long, default_value_t = 50.0)]
    pub overlap_max_range: f64,
    /// Only pairs closer than this (metres) are checked for overlap (100 = 2 x max range is exact).
    #[arg(long, default_value_t = 30.0)]
    pub gt_radius: f64,
    /// Place recognition: true references by pose distance under this many metres instead of overlap.
    #[arg(long)]
    pub distance_threshold: Option<f64>,
    /// Frames excluded before a loop-closure query (the paper: the 100 most recent).
    #[arg(long, default_value_t = 100)]
    pub exclude_recent: usize,
    /// Largest N of Recall@N (at least 1% of the database is always computed).
    #[arg(long, default_value_t = 25)]
    pub k: usize,
    /// A classic baseline evaluated beside the model on the same queries, ground truth and
    /// metrics: scan-context (Kim and Kim 2018; 20 rings x 60 sectors to 80 m, ring-key
    /// candidates, column-shift cosine distance). Needs the point clouds.
    #[arg(long, value_parser = ["scan-context"])]
    pub baseline: Option<String>,
    /// Worker threads (0: one per core).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Every Nth scan of --query-seq is a query [default: 10; 5 with --pose].
    #[arg(long)]
    pub query_step: Option<usize>,
    /// Pose evaluation (needs --query-seq): each query registered against its best candidates'
    /// geometry as the server's `localize --pose` does; the fraction localized (a verified pose
    /// within 0.5 m and 1 degree) among queries with a map place within 5 m, error percentiles,
    /// wrong verified answers (more than 2 m or 5 degrees off). Writes poses.csv and
    /// registrations.csv (every registered candidate, for measuring the thresholds).
    #[arg(long, requires = "query_seq")]
    pub pose: bool,
    /// With --pose: a drive of another city whose queries must get no verified answer (repeatable).
    #[arg(long, requires = "pose")]
    pub foreign_seq: Vec<PathBuf>,
    /// With --pose: candidates registered per query (the server's --pose-candidates).
    #[arg(long, default_value_t = 5)]
    pub pose_candidates: usize,
    /// With --pose: when no candidate verifies, register each once more from guesses ahead of
    /// and behind the place (the server's --pose-retry).
    #[arg(long, requires = "pose")]
    pub pose_retry: bool,
    /// With --pose: run each query's pose stage this many times and time it by the fastest run
    /// (for benchmarks on a busy machine; the answers are the same every run).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100), requires = "pose")]
    pub pose_timing_runs: u32,
}

/// Scan Context descriptors of a sequence's scans.
fn scan_contexts(seq: &Sequence, label: &str) -> anyhow::Result<Vec<ScanContext>> {
    let pb = super::common::progress(seq.frames.len() as u64, label);
    let out = seq
        .frames
        .par_iter()
        .map(|f| {
            let pts = overlap::load_points(&f.path)?;
            pb.inc(1);
            Ok(ScanContext::new(&pts))
        })
        .collect::<overlapd::Result<Vec<_>>>()
        .context("--baseline scan-context reads the point clouds")?;
    pb.finish_and_clear();
    Ok(out)
}

/// The heading of a LiDAR pose (its x axis in the world), radians.
fn heading(p: &overlapd::eval::dataset::Pose) -> f64 {
    p[1][0].atan2(p[0][0])
}

/// Recall@1 split by revisit direction: a query is a same-direction revisit when its nearest
/// true reference (planar distance) faces within 90 degrees of it, else a reverse revisit.
/// A direction without queries has no Recall@1 (`null` in report.json).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
struct DirectionSplit {
    same_direction_queries: usize,
    recall_at_1_same_direction: Option<f64>,
    reverse_queries: usize,
    recall_at_1_reverse: Option<f64>,
}

/// A query's nearest true reference (planar distance; the first of equals in `truth`'s order)
/// and whether it is a reverse revisit: headings more than 90 degrees apart.
#[derive(Clone, Copy, Debug)]
struct NearestTruth {
    reference: usize,
    metres: f64,
    reverse: bool,
}

/// Per query, its nearest true reference (`None` for a query without one): the one rule for
/// "nearest" that the direction split and `queries.csv` both read.
fn nearest_truths(q: &Sequence, db: &Sequence, truth: &[Vec<usize>]) -> Vec<Option<NearestTruth>> {
    q.frames
        .iter()
        .zip(truth)
        .map(|(f, t)| {
            let d = |j: usize| planar_distance(f.position(), db.frames[j].position());
            let reference = t.iter().copied().min_by(|&a, &b| d(a).total_cmp(&d(b)))?;
            let mut dh = (heading(&f.pose) - heading(&db.frames[reference].pose)).rem_euclid(std::f64::consts::TAU);
            if dh > std::f64::consts::PI {
                dh = std::f64::consts::TAU - dh;
            }
            Some(NearestTruth { reference, metres: d(reference), reverse: dh > std::f64::consts::FRAC_PI_2 })
        })
        .collect()
}

fn direction_split(nearest: &[Option<NearestTruth>], truth: &[Vec<usize>], cands: &[Candidates]) -> DirectionSplit {
    let recall = |want: bool| {
        let qs: Vec<usize> = (0..nearest.len()).filter(|&i| nearest[i].is_some_and(|n| n.reverse == want)).collect();
        let hits = qs.iter().filter(|&&i| cands[i].first().is_some_and(|c| truth[i].contains(&c.0))).count();
        (qs.len(), (!qs.is_empty()).then(|| hits as f64 / qs.len() as f64))
    };
    let ((sn, sr), (rn, rr)) = (recall(false), recall(true));
    DirectionSplit {
        same_direction_queries: sn,
        recall_at_1_same_direction: sr,
        reverse_queries: rn,
        recall_at_1_reverse: rr,
    }
}

/// Place recognition query by query, `queries.csv`: each query's frame number in the query
/// sequence and planar position, its revisit direction (`same`, `reverse`, or empty without a
/// true reference), its nearest true reference (database frame number) and how far that is, then
/// for each method (`model_`, and `scan_context_` with the baseline) its first candidate, how far
/// that is from the query, its descriptor distance (squared L2 for the model, Scan Context's
/// column-shift cosine distance), whether it is a true reference, and the rank of the first true
/// reference among the candidates (empty when none is).
fn write_queries(
    path: &Path,
    q: &Sequence,
    db: &Sequence,
    truth: &[Vec<usize>],
    nearest: &[Option<NearestTruth>],
    methods: &[(&str, Vec<Candidates>)],
) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut out = String::from("query_frame,x,y,direction,nearest_reference,nearest_reference_m");
    for (m, _) in methods {
        write!(out, ",{m}_top1,{m}_top1_m,{m}_top1_distance,{m}_correct,{m}_first_true_rank")?;
    }
    out.push('\n');
    let far = |i: usize, j: usize| planar_distance(q.frames[i].position(), db.frames[j].position());
    for (i, f) in q.frames.iter().enumerate() {
        let [x, y, _] = f.position();
        match nearest[i] {
            Some(n) => {
                let direction = if n.reverse { "reverse" } else { "same" };
                write!(out, "{},{x:.3},{y:.3},{direction},{},{:.3}", f.index, db.frames[n.reference].index, n.metres)?
            }
            None => write!(out, "{},{x:.3},{y:.3},,,", f.index)?,
        }
        for (_, cands) in methods {
            match cands[i].first() {
                Some(&(j, d)) => {
                    let rank = cands[i].iter().position(|c| truth[i].contains(&c.0)).map(|r| (r + 1).to_string());
                    write!(
                        out,
                        ",{},{:.3},{d:.6},{},{}",
                        db.frames[j].index,
                        far(i, j),
                        truth[i].contains(&j),
                        rank.unwrap_or_default()
                    )?;
                }
                None => out.push_str(",,,,,"),
            }
        }
        out.push('\n');
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

/// What one method (the model or the baseline) scored.
struct Scored {
    label: String,
    metrics: LoopClosure,
    directions: Option<DirectionSplit>,
}

fn describe_sequence(
    model: &Model,
    seq: &Sequence,
    limits: &overlapd::scan::DecodeLimits,
    label: &str,
) -> anyhow::Result<Vec<f32>> {
    let pb = super::common::progress(seq.frames.len() as u64, label);
    let paths: Vec<&Path> = seq.frames.iter().map(|f| f.path.as_path()).collect();
    let out = model.describe_files(&paths, limits, &mut Workspace::default(), &|n| pb.inc(n as u64))?;
    pb.finish_and_clear();
    Ok(out)
}

fn read_descriptors(path: &Path, n: usize) -> anyhow::Result<Vec<f32>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..]).with_context(|| format!("{}: not a .npy file", path.display()))?;
    let shape = npy.shape().to_vec();
    anyhow::ensure!(
        shape == [n as u64, DESC_DIM as u64],
        "{}: shape {shape:?}, expected [{n}, 256] (one row per scan)",
        path.display()
    );
    npy.into_vec::<f32>().with_context(|| format!("{}: expected float32", path.display()))
}

fn read_gt(path: &Path, n: usize) -> anyhow::Result<Vec<Vec<usize>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let gt: Vec<Vec<usize>> = serde_json::from_str(&text)
        .with_context(|| format!("{}: expected a JSON list of lists of frame positions", path.display()))?;
    anyhow::ensure!(gt.len() == n, "{}: {} entries, the sequence has {n} scans", path.display(), gt.len());
    Ok(gt)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    super::common::init_threads(a.threads);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let pre = a.pre.preprocess()?;
    let limits = a.pre.limits();
    let frame = if a.query_seq.is_some() { PoseFrame::Absolute } else { PoseFrame::FirstFrame };
    let seq = Sequence::open(&a.seq_dir, frame, a.lidar_poses.as_deref())?;
    let params = OverlapParams {
        sensor: pre.sensor.clone(),
        max_range: a.overlap_max_range,
        tau: a.tau,
        normalization: if a.normalization == "min" { Normalization::Min } else { Normalization::Query },
    };
    let mut timings = BTreeMap::new();
    // the shipped model unless descriptors come from a file (and no query scans need describing)
    let model = match (&a.weights, &a.descriptors) {
        (_, Some(_)) if a.query_seq.is_some() && a.weights.is_none() => {
            anyhow::bail!("--query-seq needs --weights to describe the query scans as --descriptors were")
        }
        (None, Some(_)) => None,
        (w, _) => Some(super::common::load_model(w.as_deref(), pre.clone())?.with_precision(a.precision)),
    };
    let t = Instant::now();
    let db = match &a.descriptors {
        Some(p) => read_descriptors(p, seq.frames.len())?,
        None => describe_sequence(model.as_ref().unwrap(), &seq, &limits, "describe")?,
    };
    timings.insert("describe_s", t.elapsed().as_secs_f64());
    let index = Index::from_rows(db);
    let mut pose_report: Option<PoseReport> = None;
    let (title, scored) = if let Some(qdir) = &a.query_seq {
        let qseq = Sequence::open(qdir, PoseFrame::Absolute, a.query_lidar_poses.as_deref())?;
        let step = a.query_step.unwrap_or(if a.pose { 5 } else { 10 });
        anyhow::ensure!(step > 0, "--query-step: must be at least 1");
        let q = overlapd::eval::protocol::every_nth(&qseq, step);
        let t = Instant::now();
        let qd = describe_sequence(model.as_ref().unwrap(), &q, &limits, "queries")?;
        *timings.get_mut("describe_s").unwrap() += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let truth: Vec<Vec<usize>> = match (&a.gt, a.distance_threshold) {
            (Some(p), _) => read_gt(p, q.frames.len())?,
            (None, Some(d)) => overlapd::eval::protocol::truth_within(&seq, &q, d),
            (None, None) => {
                // cached beside the database sequence, keyed by the query sequence too
                let qname = qdir.canonicalize().unwrap_or(qdir.clone()).display().to_string();
                let key = format!(
                    "place_{:016x}_{}",
                    overlapd::model::weights::fnv1a64(qname.as_bytes()),
                    overlapd::eval::loop_gt_key(&params, a.overlap_threshold, 0, a.gt_radius)
                        .trim_start_matches("loop_")
                );
                let cache = overlapd::eval::cache_path(&a.seq_dir, &a.out, &key);
                overlapd::eval::cached_gt(&cache, q.frames.len(), || {
                    let pb = super::common::progress(q.frames.len() as u64, "overlap");
                    let truth = q
                        .frames
                        .par_iter()
                        .map(|f| -> overlapd::Result<Vec<usize>> {
                            let qi = overlap::query_image(&overlap::load_points(&f.path)?, &params);
                            let mut out = Vec::new();
                            for (j, r) in seq.frames.iter().enumerate() {
                                if planar_distance(r.position(), f.position()) <= a.gt_radius
                                    && overlap::overlap(&qi, &f.pose, &overlap::load_points(&r.path)?, &r.pose, &params)
                                        > a.overlap_threshold
                                {
                                    out.push(j);
                                }
                            }
                            pb.inc(1);
                            Ok(out)
                        })
                        .collect::<overlapd::Result<Vec<_>>>()?;
                    pb.finish_and_clear();
                    Ok(truth)
                })?
            }
        };
        timings.insert("ground_truth_s", t.elapsed().as_secs_f64());
        let k = a.k.max(((seq.frames.len() as f64 * 0.01) as usize).max(1));
        let t = Instant::now();
        let hits = index.search_batch(&qd, k, &Filter::all());
        let cands: Vec<Candidates> =
            hits.into_iter().map(|h| h.into_iter().map(|h| (h.row, h.dist2)).collect()).collect();
        timings.insert("search_s", t.elapsed().as_secs_f64());
        let nearest = nearest_truths(&q, &seq, &truth);
        let mut scored = vec![Scored {
            label: model_label(model.as_ref()),
            metrics: metrics::place_recognition(seq.frames.len(), &truth, &cands, k),
            directions: Some(direction_split(&nearest, &truth, &cands)),
        }];
        let mut per_method = vec![("model", cands)];
        if a.baseline.is_some() {
            let t = Instant::now();
            let db_sc = scan_contexts(&seq, "scan context")?;
            let q_sc = scan_contexts(&q, "scan context queries")?;
            let cands: Vec<Candidates> =
                q_sc.par_iter().map(|s| scan_context::search(s, &db_sc, db_sc.len(), k)).collect();
            timings.insert("baseline_s", t.elapsed().as_secs_f64());
            scored.push(Scored {
                label: "Scan Context".into(),
                metrics: metrics::place_recognition(seq.frames.len(), &truth, &cands, k),
                directions: Some(direction_split(&nearest, &truth, &cands)),
            });
            per_method.push(("scan_context", cands));
        }
        write_queries(&a.out.join("queries.csv"), &q, &seq, &truth, &nearest, &per_method)?;
        if a.pose {
            let t = Instant::now();
            let ranked: Vec<Vec<usize>> = per_method[0].1.iter().map(|c| c.iter().map(|h| h.0).collect()).collect();
            pose_report = Some(pose_eval(&a, model.as_ref().unwrap(), &seq, &q, &ranked, &index, &limits, step)?);
            timings.insert("pose_s", t.elapsed().as_secs_f64());
        }
        ("place recognition".to_string(), scored)
    } else {
        let n = seq.frames.len();
        let t = Instant::now();
        let gt = match &a.gt {
            Some(p) => read_gt(p, n)?,
            None => {
                let key = overlapd::eval::loop_gt_key(&params, a.overlap_threshold, a.exclude_recent, a.gt_radius);
                let cache = overlapd::eval::cache_path(&a.seq_dir, &a.out, &key);
                overlapd::eval::cached_gt(&cache, n, || {
                    let pb = super::common::progress(n as u64, "overlap");
                    let g = overlap::loop_ground_truth(
                        &seq,
                        &params,
                        a.exclude_recent,
                        a.overlap_threshold,
                        a.gt_radius,
                        &|| pb.inc(1),
                    );
                    pb.finish_and_clear();
                    g
                })?
            }
        };
        timings.insert("ground_truth_s", t.elapsed().as_secs_f64());
        let k = a.k.max(((n as f64 * 0.01) as usize).max(1));
        let t = Instant::now();
        let cands = overlapd::eval::loop_candidates(&index, a.exclude_recent, k);
        timings.insert("search_s", t.elapsed().as_secs_f64());
        let mut scored = vec![Scored {
            label: model_label(model.as_ref()),
            metrics: metrics::loop_closure(n, &gt, &cands, k),
            directions: None,
        }];
        if a.baseline.is_some() {
            let t = Instant::now();
            let sc = scan_contexts(&seq, "scan context")?;
            let cands =
                overlapd::eval::loop_queries(n, a.exclude_recent, |i, db| scan_context::search(&sc[i], &sc, db, k));
            timings.insert("baseline_s", t.elapsed().as_secs_f64());
            scored.push(Scored {
                label: "Scan Context".into(),
                metrics: metrics::loop_closure(n, &gt, &cands, k),
                directions: None,
            });
        }
        ("loop closure".to_string(), scored)
    };
    let name = a.seq_dir.file_name().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    println!("{title} on {name} ({} scans)", seq.frames.len());
    print!("{}", report::table(&scored.iter().map(|s| (s.label.as_str(), &s.metrics)).collect::<Vec<_>>()));
    // the same label column as the table
    let width = report::label_width(scored.iter().map(|s| s.label.as_str()));
    for s in scored.iter().filter(|s| s.directions.is_some()) {
        let d = s.directions.unwrap();
        let r = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.4}"));
        println!(
            "  {:<width$} Recall@1 same direction {} ({} queries), reverse {} ({} queries)",
            s.label,
            r(d.recall_at_1_same_direction),
            d.same_direction_queries,
            r(d.recall_at_1_reverse),
            d.reverse_queries
        );
    }
    if let Some(r) = &pose_report {
        print_pose(r, a.pose_timing_runs);
    }
    for (k, v) in &timings {
        println!("  {k:<16} {v:.2}");
    }
    write_report(&a, &scored, &title, &timings, model.as_ref(), pose_report.as_ref())?;
    Ok(())
}

/// The pose stage of `eval --pose`: the model's ranked candidates registered, scored, and the
/// foreign drives' queries tried against the same map.
#[allow(clippy::too_many_arguments)]
fn pose_eval(
    a: &Args,
    model: &Model,
    db: &Sequence,
    q: &Sequence,
    ranked: &[Vec<usize>],
    index: &Index,
    limits: &overlapd::scan::DecodeLimits,
    step: usize,
) -> anyhow::Result<PoseReport> {
    let params = overlapd::pose::PoseParams::default().with_retry(a.pose_retry);
    let ep = PoseEvalParams {
        candidates: a.pose_candidates.max(1),
        timing_runs: a.pose_timing_runs as usize,
        ..Default::default()
    };
    let pdb = PoseDatabase::new(db, &params, limits, model.preprocess.max_range);
    let sensor = &model.preprocess.sensor;
    let pb = super::common::progress(q.frames.len() as u64, "pose");
    let (own, records, pairs) = localize_queries(&pdb, q, ranked, sensor, &ep, false, &|| pb.inc(1))?;
    pb.finish_and_clear();
    let mut foreign = Vec::new();
    let mut foreign_records = Vec::new();
    for dir in &a.foreign_seq {
        let fs = Sequence::open(dir, PoseFrame::Absolute, None)?;
        let mut fq = fs.clone();
        fq.frames = fs.frames.iter().step_by(step).cloned().collect();
        let fd = describe_sequence(model, &fq, limits, "foreign")?;
        let ranked: Vec<Vec<usize>> = index
            .search_batch(&fd, ep.candidates, &Filter::all())
            .into_iter()
            .map(|h| h.into_iter().map(|h| h.row).collect())
            .collect();
        let pb = super::common::progress(fq.frames.len() as u64, "foreign");
        let (f, r, _) = localize_queries(&pdb, &fq, &ranked, sensor, &ep, true, &|| pb.inc(1))?;
        pb.finish_and_clear();
        foreign.extend(f);
        foreign_records.extend(r);
    }
    let mut csv = String::from("query_frame,foreign,nearest_place_m,eligible,place_frame,verified,translation_error_m,rotation_error_deg,fitness,pose_ms,reason\n");
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.4}"));
    for (qp, is_foreign) in own.iter().map(|q| (q, false)).chain(foreign.iter().map(|q| (q, true))) {
        csv.push_str(&format!(
            "{},{},{:.3},{},{},{},{},{},{},{:.3},\"{}\"\n",
            qp.frame,
            is_foreign,
            qp.nearest_place_m,
            qp.eligible,
            qp.place_frame.map_or(String::new(), |f| f.to_string()),
            qp.verified,
            opt(qp.translation_error_m),
            opt(qp.rotation_error_deg),
            opt(qp.fitness),
            qp.pose_ms,
            qp.reason.clone().unwrap_or_default().replace('"', "'")
        ));
    }
    let p = a.out.join("poses.csv");
    std::fs::write(&p, csv).with_context(|| format!("writing {}", p.display()))?;
    let mut csv = String::from("query_frame,foreign,place_frame,rank,guess_fitness,guess_offset_m,coarse_fitness,fitness,rmse,constraint,inliers,converged,verified,translation_error_m,rotation_error_deg,reason\n");
    for (r, is_foreign) in records.iter().map(|r| (r, false)).chain(foreign_records.iter().map(|r| (r, true))) {
        csv.push_str(&format!(
            "{},{},{},{},{:.4},{},{},{:.4},{:.4},{:.5},{},{},{},{:.4},{:.4},\"{}\"\n",
            r.query_frame,
            is_foreign,
            r.place_frame,
            r.rank,
            r.guess_fitness,
            r.guess_offset_m,
            opt(r.coarse_fitness),
            r.fitness,
            r.rmse,
            r.constraint,
            r.inliers,
            r.converged,
            r.verified,
            r.translation_error_m,
            r.rotation_error_deg,
            r.reason.clone().unwrap_or_default().replace('"', "'")
        ));
    }
    let p = a.out.join("registrations.csv");
    std::fs::write(&p, csv).with_context(|| format!("writing {}", p.display()))?;
    // the eligible queries with their nearest place, in registration_anchor.py's format (absolute
    // paths, which it joins to the file's folder unchanged)
    let abs = |p: &std::path::Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let pairs: Vec<serde_json::Value> = pairs
        .iter()
        .map(|x| {
            serde_json::json!({"source": abs(&x.source), "target": abs(&x.target), "init": x.init, "truth": x.truth})
        })
        .collect();
    let p = a.out.join("pairs.json");
    std::fs::write(&p, serde_json::to_vec(&serde_json::json!({ "pairs": pairs }))?)
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(overlapd::eval::pose::report(&own, &foreign, &ep))
}

fn print_pose(r: &PoseReport, timing_runs: u32) {
    let f = |v: Option<f64>| v.map_or("n/a".to_string(), |v| format!("{v:.3}"));
    let p = |v: &[f64], unit: &str| {
        if v.is_empty() {
            "n/a".to_string()
        } else {
            format!("{:.3} / {:.3} / {:.3} {unit}", v[0], v[1], v[2])
        }
    };
    println!(
        "pose: localized {} ({} of {} queries with a map place within 5 m; {} queries in all)",
        f(r.localized_fraction),
        r.localized,
        r.eligible,
        r.queries
    );
    println!(
        "  verified errors p50 / p90 / p99: {}, {}",
        p(&r.translation_error_m, "m"),
        p(&r.rotation_error_deg, "deg")
    );
    println!("  wrong verified answers: {} of {} ({})", r.wrong_verified, r.verified, f(r.wrong_verified_fraction));
    if r.foreign_queries > 0 {
        println!(
            "  another city: {} verified answers to {} queries (must be 0)",
            r.foreign_verified, r.foreign_queries
        );
    }
    let runs = if timing_runs > 1 { format!(" (each the fastest of {timing_runs} runs)") } else { String::new() };
    println!("  pose stage per query (all candidates): median {} ms{runs}", f(r.pose_ms_median));
    if r.foreign_queries > 0 {
        println!("  pose stage per query from another city: median {} ms", f(r.foreign_pose_ms_median));
    }
}

fn model_label(model: Option<&Model>) -> String {
    match model {
        Some(m) if m.untrained => format!("overlapd {} (untrained)", m.source),
        Some(_) => "overlapd".to_string(),
        None => "overlapd (descriptors)".to_string(),
    }
}

/// The figures of one method, as `report.json` holds them.
fn metrics_json(s: &Scored) -> serde_json::Value {
    let m = &s.metrics;
    let recall_at: serde_json::Map<String, serde_json::Value> =
        m.recall_at.iter().map(|(n, r)| (n.to_string(), (*r).into())).collect();
    let mut v = serde_json::json!({
        "method": s.label,
        "auc": m.auc,
        "f1_max": m.f1_max,
        "recall_at_1": m.recall_at_1,
        "recall_at_1_percent": m.recall_at_1_percent,
        "recall_at_1_percent_n": m.recall_at_1_percent_n,
        "recall_at": recall_at,
        "num_queries": m.num_queries,
    });
    if let Some(d) = s.directions {
        v["by_direction"] = serde_json::to_value(d).expect("serializable");
    }
    v
}

fn write_report(
    a: &Args,
    scored: &[Scored],
    title: &str,
    timings: &BTreeMap<&str, f64>,
    model: Option<&Model>,
    pose: Option<&PoseReport>,
) -> anyhow::Result<()> {
    let mut report = metrics_json(&scored[0]);
    let extra = serde_json::json!({
        "protocol": title,
        "sequence": a.seq_dir.display().to_string(),
        "query_sequence": a.query_seq.as_ref().map(|p| p.display().to_string()),
        "distance_threshold": a.distance_threshold,
        "weights": model.map(|m| m.source.clone()),
        "untrained": model.map(|m| m.untrained),
        "fingerprint": model.map(|m| m.fingerprint.canonical()),
        "overlap": {"tau": a.tau, "normalization": a.normalization, "threshold": a.overlap_threshold, "max_range": a.overlap_max_range, "radius": a.gt_radius},
        "timings_s": timings,
    });
    for (k, v) in extra.as_object().unwrap() {
        report[k] = v.clone();
    }
    if let Some(b) = scored.get(1) {
        report["baseline"] = metrics_json(b);
    }
    if let Some(p) = pose {
        report["pose"] = serde_json::to_value(p)?;
        report["pose"]["protocol"] = serde_json::to_value(PoseEvalParams {
            candidates: a.pose_candidates,
            timing_runs: a.pose_timing_runs as usize,
            ..Default::default()
        })?;
        report["pose"]["protocol"]["retry"] = a.pose_retry.into();
    }
    let p = a.out.join("report.json");
    std::fs::write(&p, serde_json::to_string_pretty(&report)?).with_context(|| format!("writing {}", p.display()))?;
    let series: Vec<(&str, &LoopClosure)> = scored.iter().map(|s| (s.label.as_str(), &s.metrics)).collect();
    report::plot_pr(&a.out.join("pr_curve.png"), &series, title)?;
    report::plot_recall(&a.out.join("recall_at_n.png"), &series, title)?;
    Ok(())
}
