//! `qnash sweep --capacity … --delay …`: the quantized run over channels of each capacity (a
//! multiple of the bound n log2(2L+1)/T) and delay, in the simulator; the final error and the
//! rate of each, and per delay the least capacity that still converges, found by bisection
//! between the grid's points.

use serde::Serialize;

use crate::core::design::{self, DesignInputs};
use crate::report::summary::summarize;
use crate::scenario::{Mode, Scenario, ScenarioError, Setup};
use crate::sim::simulate;
use crate::theory;

#[derive(Debug, Clone)]
pub struct ChannelSweepConfig {
    /// Capacities as multiples of the scenario's bound.
    pub capacities: Vec<f64>,
    /// One-way delays, simulated seconds.
    pub delays: Vec<f64>,
    /// A run converged where its final error is at or below this (`--tol`, as Fig. 5's).
    pub tolerance: f64,
    pub threads: usize,
    pub overrides: Vec<String>,
    pub design: DesignInputs,
}

/// One run of the grid (or of a bisection).
#[derive(Debug, Clone, Serialize)]
pub struct ChannelPoint {
    pub capacity_over_bound: f64,
    pub capacity_bps: f64,
    pub delay_s: f64,
    /// The final error |x - 1 (x) x*| (None: the scenario refused this channel, see `refused`).
    pub final_error: Option<f64>,
    pub convergence_rate: Option<f64>,
    pub converged: bool,
    pub max_utilisation: Option<f64>,
    pub saturated_links: Option<usize>,
    pub frames_late: Option<u64>,
    pub max_queueing_s: Option<f64>,
    pub refused: Option<String>,
}

/// The sweep: the grid, the least converging capacity per delay, and the lines to draw.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelSweep {
    pub bound_bps: f64,
    /// Theorem 3's B0 per message at the scenario's gamma.
    pub b0_message_bps: f64,
    pub tolerance: f64,
    pub points: Vec<ChannelPoint>,
    /// Per delay: the least capacity (bit/s, and over the bound) whose run converged, to within
    /// 1% by bisection; None where no capacity of the grid did.
    pub least: Vec<(f64, Option<(f64, f64)>)>,
}

fn run(base: &Setup, cfg: &ChannelSweepConfig, ratio: f64, delay: f64) -> ChannelPoint {
    let bound = base.sampling().bound_bps();
    let capacity = ratio * bound;
    let mut ov = cfg.overrides.clone();
    ov.extend([format!("channel.capacity_bps={capacity:?}"), format!("channel.delay={delay:?}"), "run.mode=\"quantized\"".into()]);
    let mut p = ChannelPoint {
        capacity_over_bound: ratio,
        capacity_bps: capacity,
        delay_s: delay,
        final_error: None,
        convergence_rate: None,
        converged: false,
        max_utilisation: None,
        saturated_links: None,
        frames_late: None,
        max_queueing_s: None,
        refused: None,
    };
    let sc = match Scenario::from_str(&base.scenario.text, &base.scenario.source, &ov) {
        Ok(sc) => sc,
        Err(e) => {
            p.refused = Some(e.to_string());
            return p;
        }
    };
    let setup = Setup { scenario: sc, ne: base.ne.clone(), mode: Mode::Quantized };
    let s = summarize(&setup, &simulate(&setup, false));
    p.final_error = Some(s.final_error);
    p.convergence_rate = s.convergence_rate;
    p.converged = s.final_error.is_finite() && s.final_error <= cfg.tolerance;
    if let Some(c) = &s.channel {
        p.max_utilisation = Some(c.max_utilisation);
        p.saturated_links = Some(c.saturated_links);
        p.frames_late = Some(c.frames_late);
        p.max_queueing_s = Some(c.max_queueing_s);
    }
    p
}

/// Every (capacity, delay) of the grid on `threads` threads, in grid order.
fn grid(base: &Setup, cfg: &ChannelSweepConfig) -> Vec<ChannelPoint> {
    let jobs: Vec<(f64, f64)> = cfg.delays.iter().flat_map(|&d| cfg.capacities.iter().map(move |&c| (c, d))).collect();
    crate::tune::parallel_map(&jobs, cfg.threads, |&(c, d)| run(base, cfg, c, d))
}

/// The least converging capacity at `delay`: bisection (on a log scale) between the largest
/// grid capacity below the least converging one and that one. Convergence need not be monotone
/// in the capacity; this finds an edge of the grid's least converging point.
fn least(base: &Setup, cfg: &ChannelSweepConfig, pts: &[ChannelPoint], delay: f64) -> Option<(f64, f64)> {
    let at: Vec<&ChannelPoint> = pts.iter().filter(|p| p.delay_s == delay).collect();
    let ok = at.iter().filter(|p| p.converged).map(|p| p.capacity_over_bound).fold(f64::INFINITY, f64::min);
    if !ok.is_finite() {
        return None;
    }
    let below =
        at.iter().map(|p| p.capacity_over_bound).filter(|&c| c < ok).fold(None, |m: Option<f64>, c| Some(m.map_or(c, |m| m.max(c))));
    let (mut lo, mut hi) = match below {
        Some(lo) => (lo, ok),
        None => return Some((ok * base.sampling().bound_bps(), ok)),
    };
    while hi / lo > 1.01 {
        let mid = (lo * hi).sqrt();
        if run(base, cfg, mid, delay).converged {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Some((hi * base.sampling().bound_bps(), hi))
}

pub fn sweep(base: &Setup, cfg: &ChannelSweepConfig) -> Result<ChannelSweep, ScenarioError> {
    let sc = &base.scenario;
    let cx = theory::context(sc, &base.ne)?;
    let prob = theory::problem(sc, &cx);
    let d = design::design(&prob, &cfg.design, &theory::user_params(sc));
    let (_, _, b0) = design::b0(&prob, d.alpha_over_epsilon, d.nu, d.rho, &cfg.design, sc.decay);
    let points = grid(base, cfg);
    let least = cfg.delays.iter().map(|&dl| (dl, least(base, cfg, &points, dl))).collect();
    Ok(ChannelSweep {
        bound_bps: base.sampling().bound_bps(),
        b0_message_bps: b0 * sc.game().dim() as f64,
        tolerance: cfg.tolerance,
        points,
        least,
    })
}
