//! The measured side of Fig. 5: for each gamma, the least bandwidth n log2(2L+1)/T over a (T, L)
//! grid at which the quantized run converges with fitted rate >= gamma and final error <= tol.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use indicatif::{ProgressBar, ProgressStyle};

use crate::core::codec::theoretical_bits;
use crate::core::design::{self, DesignInputs};
use crate::core::sampling::Sampling;
use crate::report::figures::SweepPoint;
use crate::report::summary::summarize;
use crate::scenario::{Mode, Scenario, ScenarioError, Setup};
use crate::sim::simulate;
use crate::theory;

pub mod channel;

#[derive(Debug, Clone)]
pub struct SweepConfig {
    pub gammas: Vec<f64>,
    pub periods: Vec<f64>,
    pub max_levels: u32,
    pub tolerance: f64,
    /// Longest simulated run per point; the run lasts long enough for e^{-gamma t} to reach tol.
    pub max_duration: f64,
    pub threads: usize,
    pub overrides: Vec<String>,
    pub design: DesignInputs,
    /// Accept a fitted rate >= (1 - rate_slack) gamma: the fit of a run that tracks its own
    /// zoom-in schedule scatters around gamma by a few tenths of a percent either way.
    pub rate_slack: f64,
    /// Scale epsilon and alpha with gamma (alpha/epsilon fixed), as Theorem 3's construction
    /// does: gamma_0 = eps_0 nu beta / 4.
    pub scale_gains: bool,
}

/// n log2(2L+1) / T for a candidate (T, L).
fn bound(n: usize, levels: u32, period: f64) -> f64 {
    Sampling { period, ticks: 0, message_bits: theoretical_bits(n, levels) }.bound_bps()
}

/// Duration that lets an error of e0 fall to tol at rate gamma, with 25% slack.
pub fn duration_for(base: f64, e0: f64, tol: f64, gamma: f64, cap: f64) -> f64 {
    (1.25 * (e0 / tol).ln().max(1.0) / gamma).max(base).min(cap)
}

fn point(setup: &Setup, cfg: &SweepConfig, gamma: f64) -> Result<SweepPoint, ScenarioError> {
    let (base, ne) = (&setup.scenario, &setup.ne);
    if cfg.scale_gains && base.decay <= 0.0 {
        return Err(ScenarioError::Invalid {
            file: base.source.clone(),
            key: "quantizer.decay".into(),
            line: None,
            msg: "scaling the gains with gamma needs the scenario's decay > 0".into(),
        });
    }
    let n = base.game().dim();
    let e0 = base.init.rows().map(|x| x.iter().zip(ne).map(|(a, b)| (a - b) * (a - b)).sum::<f64>()).sum::<f64>().sqrt();
    let duration = duration_for(base.duration, e0, cfg.tolerance, gamma, cfg.max_duration);
    let mut cands: Vec<(f64, f64, u32)> =
        cfg.periods.iter().flat_map(|&t| (1..=cfg.max_levels).map(move |l| (bound(n, l, t), t, l))).collect();
    cands.sort_by(|a, b| a.0.total_cmp(&b.0));
    let cx = theory::context(base, ne)?;
    let prob = theory::problem(base, &cx);
    let d = design::design(&prob, &cfg.design, &theory::user_params(base));
    let (_, _, b0) = design::b0(&prob, d.alpha_over_epsilon, d.nu, d.rho, &cfg.design, gamma);
    let mut out = SweepPoint {
        gamma,
        period: None,
        levels: None,
        measured_bps: None,
        b0_bps: b0,
        b0_message_bps: b0 * n as f64,
        rate_distortion_bps: gamma * std::f64::consts::LOG2_E,
        fitted_rate: None,
        final_error: None,
        saturations: None,
        runs_tried: 0,
    };
    for (bw, t, l) in cands {
        let mut ov = cfg.overrides.clone();
        if cfg.scale_gains {
            let f = gamma / base.decay;
            ov.push(format!("dynamics.epsilon={:?}", base.epsilon * f));
            ov.push(format!("dynamics.alpha={:?}", base.alpha * f));
        }
        ov.extend([
            format!("quantizer.decay={gamma:?}"),
            format!("quantizer.period={t:?}"),
            format!("quantizer.levels={l}"),
            format!("run.duration={duration:?}"),
            "run.mode=\"quantized\"".to_string(),
        ]);
        let run = Setup { scenario: Scenario::from_str(&base.text, &base.source, &ov)?, ne: ne.clone(), mode: Mode::Quantized };
        let rec = simulate(&run, false);
        let s = summarize(&run, &rec);
        out.runs_tried += 1;
        let rate_ok = s.convergence_rate.is_some_and(|r| r >= (1.0 - cfg.rate_slack) * gamma);
        if rate_ok && s.final_error <= cfg.tolerance {
            out.period = Some(t);
            out.levels = Some(l);
            out.measured_bps = Some(bw);
            out.fitted_rate = s.convergence_rate;
            out.final_error = Some(s.final_error);
            out.saturations = Some(s.saturations);
            break;
        }
    }
    Ok(out)
}

/// Runs every gamma on `threads` worker threads; results come back in gamma order.
pub fn sweep(setup: &Setup, cfg: &SweepConfig, show_progress: bool) -> Result<Vec<SweepPoint>, ScenarioError> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<SweepPoint, ScenarioError>>>> = Mutex::new((0..cfg.gammas.len()).map(|_| None).collect());
    let bar = if show_progress { ProgressBar::new(cfg.gammas.len() as u64) } else { ProgressBar::hidden() };
    bar.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} gamma values {elapsed}").expect("static template"));
    std::thread::scope(|s| {
        for _ in 0..cfg.threads.max(1) {
            s.spawn(|| loop {
                let idx = next.fetch_add(1, Ordering::SeqCst);
                if idx >= cfg.gammas.len() {
                    break;
                }
                let r = point(setup, cfg, cfg.gammas[idx]);
                results.lock().expect("no worker panics while holding the lock")[idx] = Some(r);
                bar.inc(1);
            });
        }
    });
    bar.finish_and_clear();
    results.into_inner().expect("workers joined").into_iter().map(|r| r.expect("every index was taken")).collect()
}

/// sweep.csv (or channel.csv): a row a point.
pub fn write_csv<T: serde::Serialize>(path: &std::path::Path, pts: &[T]) -> Result<(), crate::report::ReportError> {
    let mut w =
        csv::Writer::from_path(path).map_err(|source| crate::report::ReportError::Csv { path: path.display().to_string(), source })?;
    for p in pts {
        w.serialize(p).map_err(|source| crate::report::ReportError::Csv { path: path.display().to_string(), source })?;
    }
    w.flush().map_err(crate::report::io_err(path))
}
