//! The paper's figures, built from run records.

use std::path::Path;

use super::plots::{color, write, Panel, Series};
use super::ReportError;
use crate::record::RunRecord;

/// Fig. 3: for each action dimension r, every player's estimate of every `x_j[r]` (colour = owner j),
/// with `x*_j[r]` dashed.
pub fn fig3(dir: &Path, rec: &RunRecord, blocks: &[usize], ne: &[f64]) -> Result<(), ReportError> {
    let n: usize = blocks.iter().sum();
    let big_n = blocks.len();
    let offsets: Vec<usize> = blocks
        .iter()
        .scan(0, |a, &b| {
            let o = *a;
            *a += b;
            Some(o)
        })
        .collect();
    let dims = blocks.iter().cloned().max().unwrap_or(0).min(6);
    let t = &rec.trajectory.times;
    let t_end = t.last().cloned().unwrap_or(1.0);
    let mut panels = Vec::new();
    for r in 0..dims {
        let mut series = Vec::new();
        for j in (0..big_n).filter(|&j| blocks[j] > r) {
            let col = offsets[j] + r;
            for i in 0..big_n {
                let pts = t.iter().zip(&rec.trajectory.estimates).map(|(tt, est)| (*tt, est[i * n + col])).collect();
                let label = (i == j).then(|| format!("x_{}[{}] (all players' estimates)", j + 1, r + 1));
                series.push(Series { label, points: pts, color: color(j), dashed: false, width: if i == j { 2 } else { 1 } });
            }
            series.push(Series { label: None, points: vec![(0.0, ne[col]), (t_end, ne[col])], color: color(j), dashed: true, width: 1 });
        }
        panels.push(Panel {
            title: format!("Fig. 3: action dimension {} (dashed: x*)", r + 1),
            x_label: "t [s]".into(),
            y_label: "estimate".into(),
            log_y: false,
            // The converged lines run along the right edge; below the lowest one there is room.
            legend_low: true,
            series,
        });
    }
    write(dir, "fig3_estimates", &panels)
}

/// Fig. 4: the tracking error |x - 1 (x) x*| on a log scale, one line per run.
pub fn fig4(dir: &Path, runs: &[(&str, &RunRecord)]) -> Result<(), ReportError> {
    let series = runs
        .iter()
        .enumerate()
        .map(|(idx, (label, rec))| Series {
            label: Some(label.to_string()),
            points: rec.trajectory.times.iter().cloned().zip(rec.trajectory.total_errors()).collect(),
            color: color(idx),
            dashed: false,
            width: 2,
        })
        .collect();
    write(
        dir,
        "fig4_error",
        &[Panel {
            title: "Fig. 4: tracking error".into(),
            x_label: "t [s]".into(),
            y_label: "|x - 1 (x) x*|".into(),
            log_y: true,
            legend_low: false,
            series,
        }],
    )
}

/// One point of the Fig. 5 sweep.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SweepPoint {
    pub gamma: f64,
    pub period: Option<f64>,
    pub levels: Option<u32>,
    pub measured_bps: Option<f64>,
    pub b0_bps: f64,
    pub b0_message_bps: f64,
    pub rate_distortion_bps: f64,
    pub fitted_rate: Option<f64>,
    pub final_error: Option<f64>,
    pub saturations: Option<u64>,
    pub runs_tried: usize,
}

/// Fig. 5: the least bandwidth that met the rate, against Theorem 3's B0 and the
/// rate-distortion floor gamma log2 e.
pub fn fig5(dir: &Path, pts: &[SweepPoint]) -> Result<(), ReportError> {
    let line = |label: &str, idx: usize, f: &dyn Fn(&SweepPoint) -> Option<f64>, dashed: bool| Series {
        label: Some(label.into()),
        points: pts.iter().filter_map(|p| f(p).map(|v| (p.gamma, v))).collect(),
        color: color(idx),
        dashed,
        width: 2,
    };
    let series = vec![
        line("measured B (least n log2(2L+1)/T that converged)", 0, &|p| p.measured_bps, false),
        line("B0 = n log2(2L0+1)/T0 (Theorem 3, per message)", 3, &|p| Some(p.b0_message_bps), false),
        line("B0 per symbol (ERRATA formula)", 1, &|p| Some(p.b0_bps), true),
        line("rate-distortion gamma log2 e", 2, &|p| Some(p.rate_distortion_bps), true),
    ];
    write(
        dir,
        "fig5_sweep",
        &[Panel {
            title: "Fig. 5: bandwidth against convergence rate".into(),
            x_label: "gamma [1/s]".into(),
            y_label: "bit/s".into(),
            log_y: true,
            legend_low: true,
            series,
        }],
    )
}
