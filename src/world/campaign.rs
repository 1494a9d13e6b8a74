//! `qnash chaos --world`: N schedules, each one world run checked against the process
//! campaign's invariants (`chaos::check::judge`), a failing one shrunk to the smallest schedule
//! that still fails. chaos.json holds no wall-clock figure, so one seed writes one file, byte for
//! byte; the schedules run on every core, each from (seed, index) alone.

use std::path::PathBuf;

use serde::Serialize;
use serde_json::Value;

use super::run::{self, Ctx};
use super::schedule::WorldSchedule;
use super::WorldError;
use crate::chaos::check::{judge, Facts, Judged};
use crate::chaos::schedule::Limits;
use crate::net::proto::ClockMode;

pub struct WorldOptions {
    pub scenario: Option<PathBuf>,
    pub overrides: Vec<String>,
    pub schedules: u64,
    pub seed: u64,
    /// Only this schedule (a replay), shrunk if it fails.
    pub only: Option<u64>,
    pub time_scales: Vec<f64>,
    pub out: PathBuf,
    pub threads: usize,
    pub progress: bool,
}

/// One world run, judged.
#[derive(Debug, Clone, Serialize)]
pub struct WorldOutcome {
    pub index: u64,
    pub clock: ClockMode,
    pub time_scale: Option<f64>,
    pub faults: String,
    pub checkpoint: bool,
    pub verdict: Option<String>,
    pub exact: bool,
    pub relative_error: Option<f64>,
    pub state_lost: bool,
    /// Virtual seconds the run took, and the events the world popped.
    pub virtual_s: f64,
    pub events: u64,
    pub failures: Vec<String>,
    /// The smallest schedule that still fails, when this one failed.
    pub shrunk: Option<Shrunk>,
    pub repro: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct Shrunk {
    pub faults: String,
    pub failures: Vec<String>,
    pub steps: usize,
}

impl WorldOutcome {
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }

    pub fn line(&self) -> String {
        let result = if self.passed() { "pass".to_string() } else { format!("FAIL: {}", self.failures.join("; ")) };
        let how = if self.exact { "bit-identical" } else { self.verdict.as_deref().unwrap_or("-") };
        let ts = self.time_scale.map_or(String::new(), |t| format!("x{t}"));
        format!("{:>5} {:>8} {:>6} {:>13}  {}  {}", self.index, self.clock.as_str(), ts, how, self.faults, result)
    }
}

/// chaos.json of a world campaign.
#[derive(Debug, Serialize)]
pub struct WorldCampaign {
    pub world: bool,
    pub seed: u64,
    pub schedules: u64,
    pub passed: usize,
    pub failed: usize,
    pub bit_identical: usize,
    pub lockstep: usize,
    pub realtime: usize,
    pub outcomes: Vec<WorldOutcome>,
}

impl WorldCampaign {
    pub fn report(&self) -> String {
        let mut s = format!(
            "world: {} of {} schedules passed ({} lockstep, {} real time; {} bit-identical to the fault-free run), seed {}\n",
            self.passed, self.schedules, self.lockstep, self.realtime, self.bit_identical, self.seed
        );
        for o in self.outcomes.iter().filter(|o| !o.passed()) {
            s += &format!("FAILED {} {} ({}): {}\n", o.index, o.clock.as_str(), o.faults, o.failures.join("; "));
            if let Some(m) = &o.shrunk {
                s += &format!("  shrunk in {} steps to: {} ({})\n", m.steps, m.faults, m.failures.join("; "));
            }
            s += &format!("  reproduce: {}\n", o.repro);
        }
        s
    }
}

/// Runs the campaign and writes `<out>/chaos.json`.
pub fn campaign(o: &WorldOptions) -> Result<WorldCampaign, WorldError> {
    let ctx = Ctx::new(o.scenario.as_deref(), &o.overrides)?;
    let lim = Limits { ticks: ctx.ticks(), os_partitions: true, period: ctx.period(), time_scales: &o.time_scales };
    let indices: Vec<u64> = match o.only {
        Some(i) => vec![i],
        None => (0..o.schedules).collect(),
    };
    let threads = o.threads.clamp(1, 64);
    let mut outcomes: Vec<WorldOutcome> = Vec::with_capacity(indices.len());
    std::thread::scope(|scope| {
        let parts: Vec<_> = (0..threads)
            .map(|t| {
                let (ctx, indices) = (&ctx, &indices);
                scope.spawn(move || {
                    let mine = indices.iter().skip(t).step_by(threads);
                    mine.map(|&i| one(ctx, o, WorldSchedule::generate(o.seed, i, ctx.graph(), lim))).collect::<Vec<_>>()
                })
            })
            .collect();
        for p in parts {
            outcomes.extend(p.join().unwrap_or_default());
        }
    });
    outcomes.sort_by_key(|x| x.index);
    if outcomes.len() != indices.len() {
        return Err(WorldError::Lost(indices.len() - outcomes.len()));
    }
    if o.progress {
        for x in &outcomes {
            println!("{}", x.line());
        }
    }
    let passed = outcomes.iter().filter(|x| x.passed()).count();
    let c = WorldCampaign {
        world: true,
        seed: o.seed,
        schedules: indices.len() as u64,
        passed,
        failed: outcomes.len() - passed,
        bit_identical: outcomes.iter().filter(|x| x.exact && x.passed()).count(),
        lockstep: outcomes.iter().filter(|x| x.clock == ClockMode::Lockstep).count(),
        realtime: outcomes.iter().filter(|x| x.clock == ClockMode::Realtime).count(),
        outcomes,
    };
    std::fs::create_dir_all(&o.out).map_err(|e| WorldError::Io(format!("create {}: {e}", o.out.display())))?;
    crate::report::write_json(&o.out.join("chaos.json"), &c).map_err(|e| WorldError::Io(e.to_string()))?;
    Ok(c)
}

fn judged(ctx: &Ctx, s: &WorldSchedule) -> (Judged, run::Ran) {
    let ran = run::run(ctx, s);
    let facts = Facts {
        summary: &ran.summary,
        status: ran.status,
        stopped_after: ran.stopped_after,
        error: ran.error.clone(),
        started: ran.started,
        tampered: s.tampers(),
    };
    let mut j = judge(&s.base, s.clock, &facts, ctx.baseline());
    j.failures.splice(0..0, ran.failures.iter().cloned());
    (j, ran)
}

fn one(ctx: &Ctx, o: &WorldOptions, s: WorldSchedule) -> WorldOutcome {
    let (j, ran) = judged(ctx, &s);
    let shrunk = (!j.failures.is_empty()).then(|| shrink(ctx, &s));
    if o.only.is_some() {
        // A replay keeps what the run would have written, and the smallest failing run's, for a
        // closer look.
        let _ = std::fs::create_dir_all(&o.out);
        let _ = crate::report::write_json(&o.out.join(format!("summary-{}.json", s.index)), &ran.summary);
        if let Some((small, _)) = &shrunk {
            let _ = crate::report::write_json(&o.out.join(format!("summary-{}-shrunk.json", s.index)), &run::run(ctx, small).summary);
        }
    }
    let shrunk = shrunk.map(|(_, m)| m);
    WorldOutcome {
        index: s.index,
        clock: s.clock,
        time_scale: (s.clock == ClockMode::Realtime).then_some(s.base.time_scale),
        faults: s.describe(),
        checkpoint: s.base.checkpoint,
        verdict: j.verdict,
        exact: j.exact,
        relative_error: j.relative,
        state_lost: j.state_lost,
        virtual_s: ran.virtual_s,
        events: ran.events,
        failures: j.failures,
        shrunk,
        repro: repro(o, s.index),
    }
}

/// The smallest schedule that still fails, by delta debugging over world runs.
pub fn shrink(ctx: &Ctx, s: &WorldSchedule) -> (WorldSchedule, Shrunk) {
    let (at, failures, steps) = super::schedule::shrink(s, |c| Some(judged(ctx, c).0.failures).filter(|f| !f.is_empty()));
    let m = Shrunk { faults: at.describe(), failures, steps };
    (at, m)
}

fn repro(o: &WorldOptions, index: u64) -> String {
    let mut a = vec!["qnash chaos --world".to_string()];
    a.extend(o.scenario.iter().map(|p| p.display().to_string()));
    for s in &o.overrides {
        a.push(format!("--set '{s}'"));
    }
    let ts: Vec<String> = o.time_scales.iter().map(|t| format!("{t}")).collect();
    a.push(format!("--time-scale {} --seed {} --only {index}", ts.join(","), o.seed));
    a.join(" ")
}

/// A summary as the checks read it.
pub(super) fn as_value(s: &impl Serialize) -> Value {
    serde_json::to_value(s).unwrap_or(Value::Null)
}
