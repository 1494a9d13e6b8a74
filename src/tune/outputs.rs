//! What `qnash tune` writes: tuned.toml (complete, ready to run), the Pareto table (pareto.csv),
//! the bits plot (bits.png/svg) and tune.json, plus the comparison runs they need: the tuned
//! configuration with exact float64 messages, and a complete file's own configuration.

use std::path::Path;

use serde::Serialize;

use super::robust::{Check, Margin};
use super::search::Job;
use super::space::Params;
use super::{TuneError, Tuned};
use crate::record::RunRecord;
use crate::report::bits::{BitsTo, TARGETS};
use crate::report::{figures, io_err, write_json, ReportError};
use crate::scenario::{Mode, Scenario, Setup};
use crate::sim::simulate;

/// Bits per edge to each target, for every configuration compared.
#[derive(Debug, Clone, Serialize)]
pub struct ParetoRow {
    pub target: f64,
    /// The chosen, robustness-checked configuration.
    pub tuned: Option<u64>,
    /// The cheapest configuration the search evaluated for this target (not checked for robustness).
    pub best_seen: Option<u64>,
    /// A complete file's own parameters (the shipped ones for the paper scenario).
    pub given: Option<u64>,
    /// The tuned gains and T, exchanging raw float64 every T.
    pub sampled_f64: Option<u64>,
    pub given_sampled_f64: Option<u64>,
    /// n log2(1/target): n numbers each to relative accuracy `target`.
    pub floor: f64,
}

fn pick(b: &BitsTo, t: f64) -> Option<u64> {
    TARGETS.iter().position(|x| *x == t).and_then(|i| [b.e3, b.e6, b.e9][i])
}

/// The per-tick numbers the run depends on.
#[derive(Debug, Clone, Serialize)]
pub struct PerTick {
    pub consensus_step: f64,
    pub gradient_step: f64,
    pub zoom: f64,
    pub scale_over_spread: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct JobSummary {
    pub levels: u32,
    pub start: &'static str,
    pub budget: usize,
    pub evaluated: usize,
    pub best_bits: Option<u64>,
}

/// tune.json.
#[derive(Debug, Clone, Serialize)]
pub struct TuneReport {
    pub scenario: String,
    pub source: String,
    pub target: f64,
    pub budget: usize,
    pub runs: usize,
    pub threads: usize,
    pub wall_seconds: f64,
    pub free: Vec<&'static str>,
    /// T was searched (else it was kept: the bits do not depend on it).
    pub period_searched: bool,
    pub redraw_seeds: Vec<u64>,
    pub params: Params,
    pub per_tick: PerTick,
    pub bits: Option<u64>,
    /// The most bits a search screen variant needed.
    pub screen_bits: Option<u64>,
    pub bits_per_edge_to: BitsTo,
    pub final_relative_error: f64,
    pub robust: bool,
    pub checks: Vec<Check>,
    pub margin: Margin,
    pub pareto: Vec<ParetoRow>,
    pub jobs: Vec<JobSummary>,
}

/// The comparison runs: tuned, tuned with float64, and a complete file's own (both modes).
pub struct Comparison {
    pub tuned: RunRecord,
    pub tuned_f64: RunRecord,
    pub given: Option<(RunRecord, RunRecord)>,
    /// The given configuration's T.
    pub given_period: f64,
}

pub fn compare(setup: &Setup, t: &Tuned) -> Result<Comparison, TuneError> {
    let sc = Scenario::from_str(&t.text, &setup.scenario.source, &[])?;
    let tuned = Setup { scenario: sc, ne: setup.ne.clone(), mode: Mode::Quantized };
    let given = setup.scenario.is_complete().then(|| {
        let q = setup.in_mode(Mode::Quantized);
        (simulate(&q, false), simulate(&q.in_mode(Mode::SampledF64), false))
    });
    Ok(Comparison {
        tuned: simulate(&tuned, false),
        tuned_f64: simulate(&tuned.in_mode(Mode::SampledF64), false),
        given,
        given_period: setup.scenario.period,
    })
}

pub fn pareto(t: &Tuned, c: &Comparison, n: usize) -> Vec<ParetoRow> {
    let of = |rec: &RunRecord, period: f64| BitsTo::of(rec, period);
    let (tq, tf) = (of(&c.tuned, t.params.period), of(&c.tuned_f64, t.params.period));
    let given = c.given.as_ref().map(|(q, f)| (of(q, c.given_period), of(f, c.given_period)));
    TARGETS
        .iter()
        .map(|&target| ParetoRow {
            target,
            tuned: pick(&tq, target),
            best_seen: t.archive.iter().filter_map(|e| pick(&e.outcome.bits_to, target)).min(),
            given: given.as_ref().and_then(|g| pick(&g.0, target)),
            sampled_f64: pick(&tf, target),
            given_sampled_f64: given.as_ref().and_then(|g| pick(&g.1, target)),
            floor: n as f64 * (1.0 / target).log2(),
        })
        .collect()
}

pub fn report(setup: &Setup, t: &Tuned, pareto: Vec<ParetoRow>, threads: usize, budget: usize, seed: u64) -> TuneReport {
    let (p, s) = (&t.params, &t.space);
    let jobs = t
        .jobs
        .iter()
        .enumerate()
        .map(|(i, j): (usize, &Job)| {
            let mine = t.archive.iter().filter(|e| e.job == i);
            JobSummary {
                levels: j.levels,
                start: j.start_name,
                budget: j.budget,
                evaluated: mine.clone().count(),
                best_bits: mine.filter(|e| e.outcome.feasible()).filter_map(|e| e.outcome.bits).min(),
            }
        })
        .collect();
    TuneReport {
        scenario: setup.scenario.name.clone(),
        source: setup.scenario.source.clone(),
        target: s.target,
        budget,
        runs: t.runs,
        threads,
        wall_seconds: t.wall_seconds,
        free: s.free().iter().map(|k| k.key()).collect(),
        period_searched: s.searches_period(),
        redraw_seeds: (0..super::robust::REDRAWS as u64).map(|i| seed + i).collect(),
        params: p.clone(),
        per_tick: PerTick {
            consensus_step: p.alpha * p.period * s.lambda_n,
            gradient_step: p.epsilon * p.period * s.theta_f,
            zoom: p.decay * p.period,
            scale_over_spread: p.scale0 / s.spread,
        },
        bits: t.outcome.bits,
        screen_bits: t.outcome.screen_bits,
        bits_per_edge_to: t.outcome.bits_to,
        final_relative_error: t.outcome.final_relative_error,
        robust: t.robust(),
        checks: t.checks.clone(),
        margin: t.margin.clone(),
        pareto,
        jobs,
    }
}

/// tuned.toml: a comment header saying how it was made, then the complete scenario.
pub fn tuned_file(r: &TuneReport, text: &str) -> String {
    let f = |v: Option<u64>| v.map_or_else(|| "never".to_string(), |v| v.to_string());
    let m = &r.margin;
    let mut h = format!("# Tuned by `qnash tune` from {} in {:.1} s ({} runs).\n", r.source, r.wall_seconds, r.runs);
    h += &format!("# Least payload bits per edge until error/error(0) <= {:e} and stays there: {}.\n", r.target, f(r.bits));
    h += &format!("# Robustness: {} of {} checks passed, each to reach the target and keep it to the end:\n", m.passed, m.checks);
    for c in &r.checks {
        h += &format!(
            "#   {}: {} bits, final relative error {:.2e}{}\n",
            c.name,
            f(c.bits),
            c.final_relative_error,
            if c.passed { "" } else { " (FAILED)" }
        );
    }
    let k = &r.per_tick;
    h += &format!(
        "# Per tick: alpha T lambda_N = {:.4}, epsilon T theta_F = {:.4}, gamma T = {:.4}, s0 / spread = {:.4}.\n",
        k.consensus_step, k.gradient_step, k.zoom, k.scale_over_spread
    );
    h += "# The bits depend on alpha, epsilon and gamma only through alpha T, epsilon T and gamma T: T sets the time axis.\n\n";
    h + text
}

fn write_csv(path: &Path, rows: &[ParetoRow]) -> Result<(), ReportError> {
    let csv_err = |source| ReportError::Csv { path: path.display().to_string(), source };
    let mut w = csv::Writer::from_path(path).map_err(csv_err)?;
    for r in rows {
        w.serialize(r).map_err(csv_err)?;
    }
    w.flush().map_err(io_err(path))
}

/// Writes tuned.toml, pareto.csv, bits.png/svg and tune.json into `out`.
pub fn write(out: &Path, r: &TuneReport, t: &Tuned, c: &Comparison, n: usize) -> Result<(), TuneError> {
    std::fs::create_dir_all(out).map_err(io_err(out))?;
    let toml_path = out.join("tuned.toml");
    std::fs::write(&toml_path, tuned_file(r, &t.text)).map_err(io_err(&toml_path))?;
    write_csv(&out.join("pareto.csv"), &r.pareto)?;
    write_json(&out.join("tune.json"), r)?;
    let period = t.params.period;
    let mut runs: Vec<(&str, &RunRecord, f64)> = vec![("tuned, quantized", &c.tuned, period)];
    if let Some((q, _)) = &c.given {
        runs.push(("as given, quantized", q, c.given_period));
    }
    runs.push(("tuned gains, sampled float64", &c.tuned_f64, period));
    figures::fig_bits(out, &runs, n)?;
    Ok(())
}

fn bits(v: Option<u64>) -> String {
    v.map_or_else(|| "never".to_string(), |v| v.to_string())
}

impl TuneReport {
    /// What `qnash tune` prints.
    pub fn human(&self) -> String {
        let p = &self.params;
        let mut s = format!(
            "tune {}: error/error(0) <= {:e}, kept to the end; {} runs in {:.1} s on {} threads\n",
            self.scenario, self.target, self.runs, self.wall_seconds, self.threads
        );
        s += &format!(
            "  searched: {}{}\n",
            self.free.join(", "),
            if self.period_searched { "" } else { " (T only sets the time axis: kept)" }
        );
        let l0 = p.initial_levels.map_or_else(|| "auto".to_string(), |l| l.to_string());
        s += &format!(
            "  chosen: alpha {}, epsilon {}, T {} s, L {}, L0 {}, s0 {}, gamma {} 1/s, duration {} s\n",
            p.alpha, p.epsilon, p.period, p.levels, l0, p.scale0, p.decay, p.duration
        );
        let k = &self.per_tick;
        s += &format!(
            "  per tick: alpha T lambda_N {:.4}, epsilon T theta_F {:.4}, gamma T {:.4}, s0/spread {:.4}\n",
            k.consensus_step, k.gradient_step, k.zoom, k.scale_over_spread
        );
        s += &format!(
            "  bits per edge to {:e}: {} on time, at most {} in the search's screen\n",
            self.target,
            bits(self.bits),
            bits(self.screen_bits)
        );
        let m = &self.margin;
        s += &format!(
            "  robustness: {} of {} checks passed{}; worst {} bits ({}), worst final error/error(0) {:.2e} ({:.3e} x the target)\n",
            m.passed,
            m.checks,
            if self.robust { "" } else { " -- NOT ROBUST" },
            bits(m.worst_bits),
            m.worst_bits_ratio.map_or("-".into(), |r| format!("{r:.2} x on time")),
            m.worst_final_relative_error,
            1.0 / m.final_headroom
        );
        for c in &self.checks {
            s += &format!(
                "    {:<40} {:>8} bits  final {:.2e}  {}\n",
                c.name,
                bits(c.bits),
                c.final_relative_error,
                if c.passed { "pass" } else { "FAIL" }
            );
        }
        s + &pareto_table(&self.pareto)
    }
}

/// The Pareto front as `qnash tune` prints it.
pub fn pareto_table(rows: &[ParetoRow]) -> String {
    let mut s = String::new();
    s += "  bits per edge to error/error(0) <= target (Pareto front):\n";
    s += &format!(
        "    {:>6} {:>8} {:>10} {:>8} {:>14} {:>14} {:>7}\n",
        "target", "tuned", "best seen", "given", "f64 tuned", "f64 given", "floor"
    );
    let o = |v: Option<u64>| v.map_or("-".into(), |v| v.to_string());
    for r in rows {
        s += &format!(
            "    {:>6.0e} {:>8} {:>10} {:>8} {:>14} {:>14} {:>7.0}\n",
            r.target,
            o(r.tuned),
            o(r.best_seen),
            o(r.given),
            o(r.sampled_f64),
            o(r.given_sampled_f64),
            r.floor
        );
    }
    s
}
