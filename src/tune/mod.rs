//! `qnash tune`: the fewest payload bits per edge until error/error(0) falls below a target and
//! stays there, over alpha, epsilon, T, L, s0, gamma and L0, for a choice that also passes the
//! robustness checks. `space` is what is searched, `objective` what a point is worth, `search`
//! the parallel Nelder-Mead jobs, `robust` the checks, `outputs` tuned.toml, the Pareto table and
//! the bits plot. [`ready`] is the tune-first step of `qnash sim` and `qnash run` on a bare file.

pub mod objective;
pub mod outputs;
pub mod robust;
pub mod search;
pub mod space;

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use thiserror::Error;

use self::objective::{Outcome, Problem};
use self::robust::{Check, Margin};
use self::search::{Entry, Job};
use self::space::{Params, Space};
use crate::core::ne::NeError;
use crate::core::quantizer::Schedule;
use crate::report::ReportError;
use crate::scenario::{Scenario, ScenarioError, Setup};

#[derive(Debug, Error)]
pub enum TuneError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error("equilibrium: {0}")]
    Ne(#[from] NeError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error("{0}")]
    Usage(String),
    #[error("Nelder-Mead: {0}")]
    Optimiser(String),
    #[error("no candidate met error/error(0) <= {target:e} and kept it in {runs} runs ({}){}; {}", stop, best.as_ref().map(|b| b.to_string()).unwrap_or_default(), hint.say())]
    NotFound { target: f64, runs: usize, stop: String, best: Option<Best>, hint: Hint },
}

/// The best a failed search reached, and what the target would take at its measured rate.
#[derive(Debug, Clone)]
pub struct Best {
    pub relative_error: f64,
    pub duration: f64,
    /// Its error's rate of decay over the run's second half, 1/s.
    pub rate: Option<f64>,
    /// At that rate: the duration the target needs, and the payload bits per edge until then.
    pub needs: Option<(f64, f64)>,
}

impl std::fmt::Display for Best {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, ": the best reached error/error(0) = {:.2e} in {:.1} s", self.relative_error, self.duration)?;
        match (self.rate, self.needs) {
            (Some(r), Some((d, bits))) => {
                write!(f, ", falling at {r:.4} /s; at that rate the target needs about {d:.0} s and {bits:.3e} payload bits per edge")
            }
            _ => write!(f, ", and was not falling"),
        }
    }
}

/// Where the tuner was started from, so that what it suggests exists there.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Hint {
    /// `qnash tune`: its flags.
    #[default]
    Tune,
    /// The tune-first step of `qnash sim` and `qnash run`: their environment and the file.
    TuneFirst,
}

impl Hint {
    fn say(self) -> &'static str {
        match self {
            Hint::Tune => "give it more time (--time-limit SECONDS, 0 for none) or runs (--budget RUNS), or a looser --target",
            Hint::TuneFirst => "give the tune-first step more time (QNASH_TUNE_SECONDS, 0 for none) or runs (QNASH_TUNE_BUDGET), or give the file its own dynamics, quantizer and run keys",
        }
    }
}

// The networked run's tune-first step reports through the launcher's own error type.
impl From<TuneError> for crate::net::launch::LaunchError {
    fn from(e: TuneError) -> Self {
        match e {
            TuneError::Scenario(e) => Self::Scenario(e),
            TuneError::Ne(e) => Self::Ne(e),
            e => Self::Usage(format!("tuning first: {e}")),
        }
    }
}

/// The default budget: about 12 s for the paper game on two cores (docs/tuning.md).
pub const DEFAULT_BUDGET: usize = 3000;
/// Environment variable with the budget of the tune-first step (default [`DEFAULT_BUDGET`]).
pub const BUDGET_VAR: &str = "QNASH_TUNE_BUDGET";
/// The share of the budget the search gets; the rest is for the checks and the L0 scan.
const SEARCH_SHARE: f64 = 0.8;

#[derive(Debug, Clone)]
pub struct TuneOptions {
    /// error/error(0) to reach and keep.
    pub target: f64,
    /// Simulations in all.
    pub budget: usize,
    pub threads: usize,
    /// First seed of the redrawn initial estimates.
    pub seed: u64,
    /// Require the target with every frame one tick late too (search and checks).
    pub late_frames: bool,
    pub progress: bool,
    /// The search starts no simulation past this (None: no limit, and the search is the same on
    /// any machine); the checks of the cheapest candidate still run.
    pub time_limit: Option<std::time::Duration>,
    pub hint: Hint,
}

/// The default time limit: about two minutes (docs/tuning.md).
pub const DEFAULT_TIME_LIMIT: std::time::Duration = std::time::Duration::from_secs(120);
/// Environment variable with the tune-first step's time limit in seconds (0: none).
pub const SECONDS_VAR: &str = "QNASH_TUNE_SECONDS";

impl Default for TuneOptions {
    fn default() -> Self {
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        Self {
            target: 1e-6,
            budget: DEFAULT_BUDGET,
            threads,
            seed: 1,
            late_frames: true,
            progress: true,
            time_limit: Some(DEFAULT_TIME_LIMIT),
            hint: Hint::Tune,
        }
    }
}

/// The search's result.
#[derive(Debug, Clone)]
pub struct Tuned {
    pub params: Params,
    pub outcome: Outcome,
    pub checks: Vec<Check>,
    pub margin: Margin,
    /// Every point evaluated, in (job, sequence) order.
    pub archive: Vec<Entry>,
    pub jobs: Vec<Job>,
    pub space: Space,
    /// Simulations run, all stages.
    pub runs: usize,
    pub wall_seconds: f64,
    /// The complete scenario text, ready to run (no header).
    pub text: String,
}

impl Tuned {
    pub fn robust(&self) -> bool {
        self.margin.passed == self.margin.checks
    }
}

/// Maps `f` over `items` on `threads` scoped threads; results in item order.
pub fn parallel_map<T: Sync, R: Send>(items: &[T], threads: usize, f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads.clamp(1, items.len().max(1)) {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::SeqCst);
                if i >= items.len() {
                    break;
                }
                let r = f(&items[i]);
                out.lock().expect("no worker panics while holding the lock")[i] = Some(r);
            });
        }
    });
    out.into_inner().expect("workers joined").into_iter().map(|r| r.expect("every item was taken")).collect()
}

fn progress_bar(o: &TuneOptions) -> ProgressBar {
    let bar = if o.progress { ProgressBar::new(o.budget as u64) } else { ProgressBar::hidden() };
    bar.set_style(ProgressStyle::with_template("tune {bar:40} {pos}/{len} runs {elapsed} eta {eta} {msg}").expect("static template"));
    if let Some(l) = o.time_limit {
        bar.set_message(format!("(stops starting runs at {:.0} s)", l.as_secs_f64()));
    }
    bar
}

/// Feasible points, cheapest first, each parameter set once.
fn ranked(archive: &[Entry]) -> Vec<&Outcome> {
    let mut f: Vec<&Entry> = archive.iter().filter(|e| e.outcome.feasible()).collect();
    f.sort_by(|a, b| {
        a.outcome.bits.cmp(&b.outcome.bits).then(a.outcome.cost.total_cmp(&b.outcome.cost)).then((a.job, a.seq).cmp(&(b.job, b.seq)))
    });
    let mut seen = std::collections::HashSet::new();
    f.into_iter().filter(|e| seen.insert(e.outcome.params.key())).map(|e| &e.outcome).collect()
}

/// Checks candidates cheapest first until one passes every check or the budget is spent; the
/// cheapest one checked is kept (and flagged) when none passes.
fn choose(prob: &Problem, archive: &[Entry], o: &TuneOptions) -> Result<(Outcome, Vec<Check>), TuneError> {
    let cands = ranked(archive);
    let checks_cost = robust::variants(o.seed, o.late_frames).len();
    let mut first: Option<(Outcome, Vec<Check>)> = None;
    for c in cands {
        // The cheapest candidate is checked even past the time limit: a result needs its checks.
        if prob.runs() + checks_cost > o.budget || (first.is_some() && prob.out_of_time()) {
            break;
        }
        let checks = robust::run_checks(prob, &c.params, o.seed, o.threads)?;
        if checks.iter().all(|k| k.passed) {
            return Ok((c.clone(), checks));
        }
        first.get_or_insert((c.clone(), checks));
    }
    first.ok_or_else(|| not_found(prob, archive, o))
}

/// Why nothing was found, with the best the search reached and what the target would take.
fn not_found(prob: &Problem, archive: &[Entry], o: &TuneOptions) -> TuneError {
    let best = archive
        .iter()
        .map(|e| &e.outcome)
        .filter(|x| x.final_relative_error.is_finite())
        .min_by(|a, b| a.final_relative_error.total_cmp(&b.final_relative_error));
    let best = best.map(|b| {
        let (rate, duration) = (b.rate.filter(|r| *r > 0.0), b.params.duration);
        let needs = rate.map(|r| {
            let d = duration + (b.final_relative_error / o.target).ln().max(0.0) / r;
            (d, b.bits_per_second * d)
        });
        Best { relative_error: b.final_relative_error, duration, rate, needs }
    });
    let stop = if prob.out_of_time() {
        format!("stopped at the time limit of {:.0} s", o.time_limit.unwrap_or_default().as_secs_f64())
    } else {
        "the budget is spent".to_string()
    };
    TuneError::NotFound { target: o.target, runs: prob.runs(), stop, best, hint: o.hint }
}

/// The cheapest L0 below auto that still passes every check, if the budget allows trying.
fn scan_initial_levels(prob: &Problem, best: (Outcome, Vec<Check>), o: &TuneOptions) -> Result<(Outcome, Vec<Check>), TuneError> {
    let sc = &prob.setup.scenario;
    let p = &best.0.params;
    let auto = Schedule::auto_initial_levels(p.scale0, sc.init.max_abs());
    if !prob.space.tune_initial_levels || p.initial_levels.is_some() || auto <= 1 {
        return Ok(best);
    }
    let room = if prob.out_of_time() { 0 } else { o.budget.saturating_sub(prob.runs()) / 2 };
    let tries: Vec<Params> = (1..auto).take(room).map(|l| Params { initial_levels: Some(l), ..p.clone() }).collect();
    let outcomes: Vec<Outcome> = parallel_map(&tries, o.threads, |q| prob.evaluate(q)).into_iter().collect::<Result<_, _>>()?;
    let mut better: Vec<&Outcome> = outcomes.iter().filter(|q| q.feasible() && q.bits < best.0.bits).collect();
    better.sort_by_key(|q| q.bits);
    for q in better {
        if prob.runs() + robust::variants(o.seed, o.late_frames).len() > o.budget || prob.out_of_time() {
            break;
        }
        let checks = robust::run_checks(prob, &q.params, o.seed, o.threads)?;
        if checks.iter().all(|k| k.passed) {
            return Ok((q.clone(), checks));
        }
    }
    Ok(best)
}

/// Tunes the setup's scenario.
pub fn tune(setup: &Setup, o: &TuneOptions) -> Result<Tuned, TuneError> {
    // Over a channel, the channel decides when frames arrive: one tick late is not a variant.
    let o = &TuneOptions { late_frames: o.late_frames && setup.scenario.channel.is_none(), ..o.clone() };
    if !(o.target > 0.0 && o.target < 1.0) {
        return Err(TuneError::Usage(format!("--target must be in (0, 1), got {}", o.target)));
    }
    // The search's share must leave room for a full set of checks.
    let min_budget = 5 * robust::variants(o.seed, o.late_frames).len();
    if o.budget < min_budget {
        return Err(TuneError::Usage(format!("--budget must be at least {min_budget} runs, got {}", o.budget)));
    }
    let started = Instant::now();
    let space = Space::new(setup, o.target)?;
    let mut prob = Problem::new(setup, space, o.target, o.late_frames, progress_bar(o))?;
    prob.deadline = o.time_limit.map(|l| started + l);
    let starts = prob.space.starts(setup)?;
    for (i, s) in robust::variants(o.seed, o.late_frames).iter().enumerate().filter(|(_, v)| matches!(v, robust::Variant::Redraw(_))) {
        tracing::info!(check = i, "robustness seed: {}", s.name());
    }
    let (jobs, archive) = search::search(&prob, &starts, (o.budget as f64 * SEARCH_SHARE) as usize, o.threads)?;
    let chosen = scan_initial_levels(&prob, choose(&prob, &archive, o)?, o)?;
    prob.bar.finish_and_clear();
    let (outcome, checks) = chosen;
    let margin = robust::margin(&checks, outcome.bits.unwrap_or(0), o.target);
    let text = prob.text(&outcome.params, false, |_| ());
    Ok(Tuned {
        params: outcome.params.clone(),
        outcome,
        checks,
        margin,
        archive,
        jobs,
        runs: prob.runs(),
        wall_seconds: started.elapsed().as_secs_f64(),
        text,
        space: prob.space,
    })
}

/// The tune-first step: a complete scenario as it is, else tuned with the default options (one
/// line on stderr says so) and loaded from the complete text the tuner wrote, so a networked
/// run hands its players the tuned parameters in the scenario text itself.
pub fn ready(sc: Scenario) -> Result<Scenario, TuneError> {
    if sc.is_complete() {
        return Ok(sc);
    }
    let source = sc.source.clone();
    let keys: Vec<&str> = sc.auto.iter().map(|t| t.key()).collect();
    let setup = Setup::new(sc)?;
    // The knobs of the tune-first step are in the environment, since sim and run have no tune flags.
    let mut o = TuneOptions { hint: Hint::TuneFirst, ..Default::default() };
    if let Ok(v) = std::env::var(BUDGET_VAR) {
        o.budget = v.trim().parse().map_err(|_| TuneError::Usage(format!("{BUDGET_VAR}={v}: expected a number of runs")))?;
    }
    if let Ok(v) = std::env::var(SECONDS_VAR) {
        let s: f64 = v
            .trim()
            .parse()
            .ok()
            .filter(|s: &f64| s.is_finite() && *s >= 0.0)
            .ok_or_else(|| TuneError::Usage(format!("{SECONDS_VAR}={v}: expected seconds, 0 or more")))?;
        o.time_limit = (s > 0.0).then(|| std::time::Duration::from_secs_f64(s.min(1e9)));
    }
    let t = tune(&setup, &o)?;
    let p = &t.params;
    eprintln!(
        "{source}: {} auto, tuned first ({} runs, {:.1} s): alpha {}, epsilon {}, T {}, L {}, s0 {}, gamma {}, {} bits per edge to 1e-6{}",
        keys.join(", "),
        t.runs,
        t.wall_seconds,
        p.alpha,
        p.epsilon,
        p.period,
        p.levels,
        p.scale0,
        p.decay,
        t.outcome.bits.map_or("no".into(), |b| b.to_string()),
        if t.robust() { "" } else { " (NOT robust: see qnash tune)" }
    );
    Ok(Scenario::from_str(&t.text, &format!("{source} (tuned)"), &[])?)
}
