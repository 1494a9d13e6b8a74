//! One candidate's worth: build its scenario as text (so what is scored is exactly what
//! tuned.toml will run), simulate it on time and with every frame a tick late, and turn the
//! trajectories into bits per edge and a cost for the search.

use std::sync::atomic::{AtomicUsize, Ordering};

use indicatif::ProgressBar;
use serde::Serialize;

use super::robust::{self, Variant};
use super::space::{Params, Space};
use super::TuneError;
use crate::record::RunRecord;
use crate::record::Trajectory;
use crate::report::bits::{bits_to, edge_bits, settle_point, BitsTo};
use crate::scenario::{Mode, Scenario, Setup};
use crate::sim::{simulate_into, Delivery};

/// Every failure costs more than any success: runs are at most MAX_TICKS messages of at most a
/// few kbit, far below this.
const FAIL: f64 = 1e9;

/// What a candidate's runs measured.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub params: Params,
    /// Bits per edge to the target on time, if the error settled there early enough to show it
    /// stays there (see [`Space::horizon`]).
    pub bits: Option<u64>,
    /// The most bits any screen variant needed (see [`Problem::screen`]); None when one failed
    /// or none ran.
    pub screen_bits: Option<u64>,
    /// On time, for the Pareto table.
    pub bits_to: BitsTo,
    pub final_relative_error: f64,
    /// What the search minimises: fractional bits on time when every run settled, else FAIL plus
    /// how many decades the failing run ended above the target.
    pub cost: f64,
    /// Every screen variant met the target and kept it.
    pub screen_ok: bool,
    /// The on-time error's rate of decay over the run's second half, 1/s (None: not falling).
    pub rate: Option<f64>,
    /// The busiest edge's payload bits per simulated second.
    pub bits_per_second: f64,
    /// Simulations the evaluation took (1, or 2 with the late run).
    #[serde(skip)]
    pub runs: usize,
}

impl Outcome {
    pub fn feasible(&self) -> bool {
        self.bits.is_some() && self.screen_ok
    }
}

/// Everything an evaluation needs, shared by the worker threads.
pub struct Problem<'a> {
    pub setup: &'a Setup,
    /// The scenario's effective TOML, the base every candidate's text is made from.
    pub table: toml::Table,
    pub space: Space,
    pub target: f64,
    /// Whether the checks include every frame one tick late.
    pub late: bool,
    /// The checks every searched point must pass besides the on-time run: the late frames when
    /// they are checked, which also leave the gains room; else the four gain errors.
    pub screen: Vec<Variant>,
    pub bar: ProgressBar,
    runs: AtomicUsize,
    /// No simulation starts past this (see [`super::TuneOptions::time_limit`]).
    pub deadline: Option<std::time::Instant>,
}

fn set(table: &mut toml::Table, section: &str, key: &str, v: toml::Value) {
    let sec = table.entry(section).or_insert_with(|| toml::Value::Table(Default::default()));
    sec.as_table_mut().expect("scenario sections are tables, checked at load").insert(key.into(), v);
}

/// Writes a parameter set into a scenario table.
pub fn write_params(table: &mut toml::Table, p: &Params) {
    use toml::Value::{Float, Integer, String as Str};
    set(table, "dynamics", "alpha", Float(p.alpha));
    set(table, "dynamics", "epsilon", Float(p.epsilon));
    set(table, "quantizer", "period", Float(p.period));
    set(table, "quantizer", "levels", Integer(p.levels as i64));
    set(table, "quantizer", "initial_levels", p.initial_levels.map_or_else(|| Str("auto".into()), |l| Integer(l as i64)));
    set(table, "quantizer", "scale0", Float(p.scale0));
    set(table, "quantizer", "decay", Float(p.decay));
    set(table, "run", "duration", Float(p.duration));
}

impl<'a> Problem<'a> {
    pub fn new(setup: &'a Setup, space: Space, target: f64, late: bool, bar: ProgressBar) -> Result<Self, TuneError> {
        let table: toml::Table =
            toml::from_str(&setup.scenario.text).map_err(|e| TuneError::Usage(format!("{}: {e}", setup.scenario.source)))?;
        let screen = if late {
            vec![Variant::OneTickLate]
        } else {
            robust::variants(0, false).into_iter().filter(|v| !matches!(v, Variant::Redraw(_))).collect()
        };
        Ok(Self { setup, table, space, target, late, screen, bar, runs: AtomicUsize::new(0), deadline: None })
    }

    /// The time limit passed: the search stops where it is.
    pub fn out_of_time(&self) -> bool {
        self.deadline.is_some_and(|d| std::time::Instant::now() >= d)
    }

    /// The most simulations one evaluation takes: a run that did not settle, its longer run, and
    /// the screen.
    pub fn evaluation_runs(&self) -> usize {
        2 + self.screen.len()
    }

    /// Simulations run so far.
    pub fn runs(&self) -> usize {
        self.runs.load(Ordering::SeqCst)
    }

    /// The complete scenario text for `p`, after `edit` (a robustness variant) had its say.
    pub fn text(&self, p: &Params, quantized: bool, edit: impl FnOnce(&mut toml::Table)) -> String {
        let mut t = self.table.clone();
        write_params(&mut t, p);
        if quantized {
            set(&mut t, "run", "mode", toml::Value::String("quantized".into()));
        }
        edit(&mut t);
        toml::to_string(&t).expect("a table always serialises")
    }

    /// Loads a candidate text exactly as `qnash sim` would, measured against the scenario's x*.
    pub fn setup_of(&self, text: &str) -> Result<Setup, TuneError> {
        let sc = Scenario::from_str(text, &format!("{} (candidate)", self.setup.scenario.source), &[])?;
        Ok(Setup { scenario: sc, ne: self.setup.ne.clone(), mode: Mode::Quantized })
    }

    /// A candidate's run, with every sample kept: the search reads its errors at any target.
    pub fn simulate(&self, setup: &Setup, delivery: Delivery) -> (RunRecord, Trajectory) {
        let started = std::time::Instant::now();
        let mut traj = Trajectory::default();
        let rec = simulate_into(setup, delivery, false, &mut traj);
        let sc = &setup.scenario;
        tracing::debug!(
            ticks = rec.ticks,
            integrator = sc.integrator.as_str(),
            wall = started.elapsed().as_secs_f64(),
            alpha = sc.alpha,
            epsilon = sc.epsilon,
            decay = sc.decay,
            scale0 = sc.scale0,
            levels = sc.levels,
            ?delivery,
            "tune run"
        );
        self.runs.fetch_add(1, Ordering::SeqCst);
        self.bar.inc(1);
        (rec, traj)
    }

    /// Runs `p` on time, once more for longer where its error was still falling at a rate that
    /// reaches the target within the scenario's limits, and, if that settled early enough, each
    /// screen variant in turn until one fails.
    pub fn evaluate(&self, p: &Params) -> Result<Outcome, TuneError> {
        let first = self.evaluate_on_time(p)?;
        match self.extended(&first) {
            Some(q) if !self.out_of_time() => {
                let mut again = self.evaluate_on_time(&q)?;
                again.runs += first.runs;
                Ok(if again.cost <= first.cost { again } else { Outcome { runs: again.runs, ..first } })
            }
            _ => Ok(first),
        }
    }

    /// A run that missed the target but whose error was falling: the duration its measured rate
    /// needs to reach the target and show it stays there, with a quarter more (at most 8 times
    /// the run, and the scenario's tick limit).
    fn extended(&self, o: &Outcome) -> Option<Params> {
        let free = self.space.free().contains(&crate::scenario::Tunable::Duration);
        if o.bits.is_some() || !free || o.final_relative_error <= self.target {
            return None;
        }
        let rate = o.rate?;
        let p = &o.params;
        let needed = (o.final_relative_error / self.target).ln() / rate + self.space.stay(p.decay * p.period) as f64 * p.period;
        let max = (crate::scenario::limits::MAX_TICKS as f64 * p.period).min(8.0 * p.duration);
        let duration = super::space::round6((p.duration + 1.25 * needed).min(max));
        (duration > p.duration * 1.05).then(|| Params { duration, ..p.clone() })
    }

    /// One on-time run of `p`, and its screen variants if it settled early enough.
    fn evaluate_on_time(&self, p: &Params) -> Result<Outcome, TuneError> {
        let setup = self.setup_of(&self.text(p, true, |_| ()))?;
        let (rec, traj) = self.simulate(&setup, Delivery::OnTime);
        let errors = traj.total_errors();
        let final_rel = errors.last().map_or(f64::NAN, |e| e / errors[0]);
        let by = rec.ticks.saturating_sub(self.space.stay(p.decay * p.period)) as f64;
        let settled = settle_point(&errors, self.target).filter(|&k| k <= by);
        let bits = settled.and_then(|_| bits_to(&rec, &traj, p.period, self.target));
        let bits_to_all = BitsTo::of(&rec, p.period);
        let mut out = Outcome {
            params: p.clone(),
            bits,
            screen_bits: None,
            bits_to: bits_to_all,
            final_relative_error: final_rel,
            cost: 0.0,
            screen_ok: false,
            runs: 1,
            rate: decay_rate(&errors, p.period),
            bits_per_second: rec.edges.iter().map(|e| e.payload_bits as f64).fold(0.0, f64::max) / (rec.ticks as f64 * p.period),
        };
        let smooth = |k: f64| rec.edges.iter().map(|e| edge_bits(e, k)).fold(0.0, f64::max);
        let Some(k) = settled else {
            out.cost = match settle_point(&errors, self.target) {
                // Settled, but too late to show it stays: better than never, worse than any success.
                Some(k) => FAIL / 2.0 + smooth(k),
                None => fail_cost(final_rel, self.target),
            };
            return Ok(out);
        };
        out.cost = smooth(k);
        for v in &self.screen {
            let c = robust::check(self, p, *v)?;
            out.runs += 1;
            if !c.passed {
                out.cost = fail_cost(c.final_relative_error, self.target);
                return Ok(out);
            }
            out.screen_bits = out.screen_bits.max(c.bits);
        }
        out.screen_ok = true;
        Ok(out)
    }
}

/// The error's rate of decay over the second half of the samples (one a tick), 1/s: None where it
/// did not fall, or fell to round-off.
fn decay_rate(errors: &[f64], period: f64) -> Option<f64> {
    let (mid, end) = (errors.len() / 2, errors.len().checked_sub(1)?);
    let (a, b) = (errors[mid], errors[end]);
    let ok = |e: f64| e.is_finite() && e > 1e-300;
    let r = (a.ln() - b.ln()) / ((end - mid) as f64 * period);
    (end > mid && ok(a) && ok(b) && r.is_finite() && r > 0.0).then_some(r)
}

/// FAIL plus the decades a failed run ended above the target, so the search feels its way back.
pub fn fail_cost(final_rel: f64, target: f64) -> f64 {
    let decades = if final_rel.is_finite() { (final_rel.max(target) / target).log10().min(300.0) } else { 300.0 };
    FAIL * (1.0 + decades)
}
