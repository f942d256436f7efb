//! The evaluation report: the paper's table as text, `report.json`, and plots (plotters).

use super::metrics::LoopClosure;
use crate::error::{Error, Result};
use plotters::prelude::*;
use std::path::Path;

/// The width of [`table`]'s method column for these labels.
pub fn label_width<'a>(labels: impl Iterator<Item = &'a str>) -> usize {
    labels.map(str::len).max().unwrap_or(0).max(6)
}

/// The paper's table (AUC, F1max, Recall@1, Recall@1%), a row per (label, metrics).
pub fn table(rows: &[(&str, &LoopClosure)]) -> String {
    let n = rows.first().map_or(1, |r| r.1.recall_at_1_percent_n);
    let width = label_width(rows.iter().map(|r| r.0));
    let mut out = format!(
        "  {:<width$} {:<10} {:<10} {:<10} {:<12} {}\n",
        "method",
        "AUC",
        "F1max",
        "Recall@1",
        format!("Recall@1%({n})"),
        "queries"
    );
    for (label, m) in rows {
        out.push_str(&format!(
            "  {:<width$} {:<10.4} {:<10.4} {:<10.4} {:<12.4} {}\n",
            label, m.auc, m.f1_max, m.recall_at_1, m.recall_at_1_percent, m.num_queries
        ));
    }
    out
}

fn plot_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::invalid(path.display().to_string(), format!("writing plot: {e}"))
}

const SERIES: [RGBColor; 3] = [BLUE, RED, GREEN];

/// The legend's sample of a series drawn in `color`.
fn legend_line(color: RGBColor) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
}

/// Draws the legend of a chart of labelled series and writes the file.
fn finish<'a, CT: CoordTranslate>(
    path: &Path,
    chart: &mut ChartContext<'a, BitMapBackend<'a>, CT>,
    root: &DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>,
) -> Result<()> {
    chart
        .configure_series_labels()
        .border_style(BLACK)
        .background_style(WHITE)
        .draw()
        .map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))
}

/// `pr_curve.png`: precision against recall, one curve per (label, metrics).
pub fn plot_pr(path: &Path, series: &[(&str, &LoopClosure)], title: &str) -> Result<()> {
    let root = BitMapBackend::new(path, (800, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let caption = series
        .iter()
        .map(|(l, m)| format!("{l} AUC {:.3} F1max {:.3}", m.auc, m.f1_max))
        .collect::<Vec<_>>()
        .join("; ");
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{title}: PR curve"), ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0f64..1.0, 0f64..1.02)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc(format!("recall ({caption})"))
        .y_desc("precision")
        .draw()
        .map_err(|e| plot_err(path, e))?;
    for (i, (label, m)) in series.iter().enumerate() {
        let mut pts: Vec<(f64, f64)> = m.pr_curve.iter().map(|&(_, p, r)| (r, p)).collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
        let color = SERIES[i % SERIES.len()];
        chart
            .draw_series(LineSeries::new(pts, color.stroke_width(2)))
            .map_err(|e| plot_err(path, e))?
            .label(*label)
            .legend(legend_line(color));
    }
    finish(path, &mut chart, &root)
}

/// `recall_at_n.png`: Recall@N against N, one line per (label, metrics).
pub fn plot_recall(path: &Path, series: &[(&str, &LoopClosure)], title: &str) -> Result<()> {
    let kmax = series.iter().flat_map(|(_, m)| m.recall_at.keys().copied()).max().unwrap_or(1);
    let queries = series.first().map_or(0, |(_, m)| m.num_queries);
    let root = BitMapBackend::new(path, (800, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{title}: Recall@N ({queries} queries)"), ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(1usize..kmax.max(2), 0f64..1.02)
        .map_err(|e| plot_err(path, e))?;
    chart.configure_mesh().x_desc("N").y_desc("recall").draw().map_err(|e| plot_err(path, e))?;
    for (i, (label, m)) in series.iter().enumerate() {
        let color = SERIES[(i + 1) % SERIES.len()];
        let pts: Vec<(usize, f64)> = m.recall_at.iter().map(|(&n, &r)| (n, r)).collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(|e| plot_err(path, e))?
            .label(*label)
            .legend(legend_line(color));
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(|e| plot_err(path, e))?;
    }
    finish(path, &mut chart, &root)
}

/// `loss.png`: the loss of every training step, with each epoch's mean.
pub fn plot_loss(path: &Path, steps: &[f64], epoch_means: &[(usize, f64)]) -> Result<()> {
    let root = BitMapBackend::new(path, (800, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let ymax = steps.iter().copied().fold(0.1f64, f64::max) * 1.05;
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("triplet loss ({} steps)", steps.len()), ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0usize..steps.len().max(2), 0f64..ymax)
        .map_err(|e| plot_err(path, e))?;
    chart.configure_mesh().x_desc("step").y_desc("loss").draw().map_err(|e| plot_err(path, e))?;
    chart
        .draw_series(LineSeries::new(steps.iter().enumerate().map(|(i, &l)| (i, l)), BLUE.mix(0.35)))
        .map_err(|e| plot_err(path, e))?;
    chart
        .draw_series(LineSeries::new(epoch_means.iter().copied(), RED.stroke_width(3)))
        .map_err(|e| plot_err(path, e))?
        .label("epoch mean")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(3)));
    chart.configure_series_labels().border_style(BLACK).draw().map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))
}

/// `val.png`: validation Recall@1 against training steps.
pub fn plot_validation(path: &Path, points: &[(u64, f64)]) -> Result<()> {
    let root = BitMapBackend::new(path, (800, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let xmax = points.iter().map(|p| p.0).max().unwrap_or(1).max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("validation Recall@1 ({} checks)", points.len()), ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0u64..xmax, 0f64..1.02)
        .map_err(|e| plot_err(path, e))?;
    chart.configure_mesh().x_desc("step").y_desc("Recall@1").draw().map_err(|e| plot_err(path, e))?;
    chart.draw_series(LineSeries::new(points.iter().copied(), RED.stroke_width(2))).map_err(|e| plot_err(path, e))?;
    chart.draw_series(points.iter().map(|&p| Circle::new(p, 3, RED.filled()))).map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))
}
