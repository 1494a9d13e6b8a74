//! The paper's figures, built from run records.

use std::path::Path;

use super::plots::{color, write, Panel, Series};
use super::ReportError;
use crate::record::RunRecord;

/// The most players Fig. 3's legend names.
const LEGEND_PLAYERS: usize = 10;

/// Fig. 3: for each action dimension r, every player's estimate of every `x_j[r]` (colour = owner j),
/// with `x*_j[r]` dashed; the lines the run's plan kept (see [`super::summary::plan`]).
pub fn fig3(dir: &Path, rec: &RunRecord, blocks: &[usize], ne: &[f64]) -> Result<(), ReportError> {
    let offsets = crate::core::game::offsets(blocks);
    let dims = blocks.iter().cloned().max().unwrap_or(0).min(6);
    let t_end = rec.series.t_end();
    let mut panels: Vec<Panel> = (0..dims)
        .map(|r| Panel {
            title: format!("Fig. 3: action dimension {} (dashed: x*)", r + 1),
            x_label: "t [s]".into(),
            y_label: "estimate".into(),
            log_y: false,
            // The converged lines run along the right edge; below the lowest one there is room.
            legend_low: true,
            series: Vec::new(),
        })
        .collect();
    // x* is drawn for the players whose estimates are plotted, and the legend names at most
    // LEGEND_PLAYERS of them: a thousand entries would hide the figure.
    let (mut plotted, mut named) = (std::collections::BTreeSet::new(), std::collections::BTreeSet::new());
    for ((i, j, r), points) in rec.series.estimates() {
        let name = i == j && (named.contains(&j) || named.len() < LEGEND_PLAYERS);
        let label = name.then(|| format!("x_{}[{}] (all players' estimates)", j + 1, r + 1));
        if name {
            named.insert(j);
        }
        plotted.insert(j);
        panels[r].series.push(Series { label, points, color: color(j), dashed: false, width: if i == j { 2 } else { 1 } });
    }
    for &j in &plotted {
        for (r, panel) in panels.iter_mut().enumerate().take(blocks[j]) {
            let x = ne[offsets[j] + r];
            panel.series.push(Series { label: None, points: vec![(0.0, x), (t_end, x)], color: color(j), dashed: true, width: 1 });
        }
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
            points: rec.series.total(),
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
        line("B0 per symbol (docs/errata.md, item 5)", 1, &|p| Some(p.b0_bps), true),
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

/// A run's relative error error(kT)/error(0) against the payload bits per edge sent before kT
/// (the most over edges); sample 0 is left out, no bits having been sent.
pub fn error_by_bits(rec: &RunRecord, period: f64) -> Vec<(f64, f64)> {
    let e0 = rec.series.initial_error().unwrap_or(f64::NAN);
    rec.series
        .total()
        .into_iter()
        .filter(|(t, _)| *t > 0.0)
        .map(|(t, e)| {
            let m = (t / period).round();
            (rec.edges.iter().map(|edge| super::bits::edge_bits(edge, m)).fold(0.0, f64::max), e / e0)
        })
        .collect()
}

/// Relative error against cumulative payload bits per edge, log-log, one line per run, with the
/// rate-distortion floor error/error(0) = 2^(-bits/n) (n real numbers, each to a relative
/// accuracy r, need at least n log2(1/r) bits).
pub fn fig_bits(dir: &Path, runs: &[(&str, &RunRecord, f64)], n: usize) -> Result<(), ReportError> {
    let mut series: Vec<Series> = runs
        .iter()
        .enumerate()
        .map(|(idx, (label, rec, period))| Series {
            label: Some(label.to_string()),
            points: error_by_bits(rec, *period),
            color: color(idx),
            dashed: false,
            width: 2,
        })
        .collect();
    let most = series.iter().flat_map(|s| s.points.iter().map(|p| p.0)).fold(1.0, f64::max);
    // Down to 1e-16, the double-precision round-off every run ends at.
    let floor = (0..=200)
        .map(|i| n as f64 * (most / n as f64).powf(i as f64 / 200.0))
        .map(|b| (b, (-b / n as f64).exp2()))
        .take_while(|&(_, r)| r >= 1e-16)
        .collect();
    series.push(Series {
        label: Some(format!("rate-distortion floor 2^(-bits/{n})")),
        points: floor,
        color: BLACK_RGB,
        dashed: true,
        width: 1,
    });
    let panel = Panel {
        title: "error against payload bits per edge".into(),
        x_label: "cumulative payload bits per edge".into(),
        y_label: "error(t) / error(0)".into(),
        log_y: true,
        legend_low: false,
        series,
    };
    super::plots::write_log_log(dir, "bits", &panel)
}

const BLACK_RGB: plotters::style::RGBColor = plotters::style::RGBColor(0, 0, 0);

/// The capacity-delay figure: the final error against the channel's capacity, one
/// line per delay, with the bound n log2(2L+1)/T and Theorem 3's B0 drawn upright.
pub fn fig_channel(dir: &Path, sw: &crate::sweep::channel::ChannelSweep) -> Result<(), ReportError> {
    let delays: Vec<f64> = sw.least.iter().map(|l| l.0).collect();
    let mut series: Vec<Series> = delays
        .iter()
        .enumerate()
        .map(|(idx, &d)| Series {
            label: Some(format!("delay {d} s")),
            points: sw.points.iter().filter(|p| p.delay_s == d).filter_map(|p| p.final_error.map(|e| (p.capacity_bps, e))).collect(),
            color: color(idx),
            dashed: false,
            width: 2,
        })
        .collect();
    let errs = sw.points.iter().filter_map(|p| p.final_error).filter(|e| e.is_finite() && *e > 1e-300);
    let (lo, hi) = errs.fold((f64::INFINITY, 0.0f64), |(a, b), e| (a.min(e), b.max(e)));
    if lo <= hi {
        let upright = |x: f64| vec![(x, lo), (x, hi)];
        series.push(Series {
            label: Some("bound n log2(2L+1)/T".into()),
            points: upright(sw.bound_bps),
            color: BLACK_RGB,
            dashed: true,
            width: 1,
        });
        series.push(Series {
            label: Some("B0 (Theorem 3, per message)".into()),
            points: upright(sw.b0_message_bps),
            color: color(delays.len() + 1),
            dashed: true,
            width: 1,
        });
        series.push(Series {
            label: Some(format!("target {:e}", sw.tolerance)),
            points: sw
                .points
                .iter()
                .map(|p| p.capacity_bps)
                .fold(None, |m: Option<(f64, f64)>, c| Some(m.map_or((c, c), |(a, b)| (a.min(c), b.max(c)))))
                .map_or_else(Vec::new, |(a, b)| vec![(a, sw.tolerance), (b, sw.tolerance)]),
            color: BLACK_RGB,
            dashed: true,
            width: 1,
        });
    }
    let panel = Panel {
        title: "final error against channel capacity, by delay".into(),
        x_label: "capacity [bit/s]".into(),
        y_label: "final error |x - 1 (x) x*|".into(),
        log_y: true,
        legend_low: false,
        series,
    };
    super::plots::write_log_log(dir, "channel", &panel)
}
