//! `qnash bench net --clock realtime`: the highest time-scale at which the paper scenario holds
//! its real-time clock and still converges, next to its lockstep ticks per second. The scenario
//! runs for `--ticks` ticks: its own 400 last a few tens of milliseconds at the rates sought,
//! where one slow start decides the trial.

use std::path::Path;

use serde::Serialize;

use crate::app::AppError;
use crate::net::launch::{self, NetOptions, RunOptions};
use crate::net::proto::ClockMode;
use crate::report::network;

/// One real-time run of the search.
#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    pub time_scale: f64,
    pub requested_ticks_per_s: f64,
    pub achieved_ticks_per_s: f64,
    pub overruns: u64,
    pub final_error: f64,
    /// The clock held, the run converged to <= 1e-4 and its verdict is clean.
    pub held: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct RealtimeLimit {
    /// The highest time-scale that held, and its ticks per wall second.
    pub time_scale: f64,
    pub ticks_per_s: f64,
    pub lockstep_ticks_per_s: f64,
    /// The real-time rate over the lockstep rate, both measured here.
    pub ratio: f64,
    pub trials: Vec<Trial>,
}

async fn trial(dir: &Path, duration: &str, clock: ClockMode, time_scale: f64) -> Result<(Trial, f64), AppError> {
    let opts = RunOptions::plain(NetOptions {
        out: Some(dir.join(format!("{}-{time_scale}", clock.as_str()))),
        overrides: vec![duration.to_string()],
        ..NetOptions::new(None, clock, time_scale)
    });
    let l = launch::run(opts, launch::Shutdown::never()).await?.into_here()?;
    let x = network::figures(&l.setup, &l.net);
    let final_error = l.net.record.series.final_error().unwrap_or(f64::INFINITY);
    let pace = x.pace.clone();
    let requested = pace.as_ref().map_or(0.0, |p| p.requested_ticks_per_s);
    let t = Trial {
        time_scale,
        requested_ticks_per_s: requested,
        achieved_ticks_per_s: pace.as_ref().map_or(x.ticks_per_wall_second, |p| p.achieved_ticks_per_s),
        overruns: pace.as_ref().map_or(0, |p| p.overruns.iter().map(|o| o.1).sum()),
        final_error,
        held: pace.is_some_and(|p| p.held) && final_error <= 1e-4 && x.verdict == network::Verdict::Clean,
    };
    Ok((t, x.ticks_per_wall_second))
}

/// Doubles the time-scale from 40 while the clock holds, then bisects (geometrically) between
/// the last that held and the first that did not; every run lasts `ticks` ticks.
pub async fn realtime_limit(dir: &Path, ticks: u64) -> Result<RealtimeLimit, AppError> {
    let period = crate::scenario::Scenario::load(None, &[])?.period;
    let duration = format!("run.duration={}", ticks as f64 * period);
    let (_, lockstep) = trial(dir, &duration, ClockMode::Lockstep, 1.0).await?;
    let mut trials = Vec::new();
    let (mut lo, mut hi) = (0.0f64, f64::INFINITY);
    let mut ts = 40.0;
    while hi.is_infinite() && ts <= 1e6 {
        let (t, _) = trial(dir, &duration, ClockMode::Realtime, ts).await?;
        if t.held {
            lo = ts
        } else {
            hi = ts
        }
        trials.push(t);
        ts *= 2.0;
    }
    for _ in 0..4 {
        if lo == 0.0 || hi.is_infinite() {
            break;
        }
        let mid = (lo * hi).sqrt().round();
        let (t, _) = trial(dir, &duration, ClockMode::Realtime, mid).await?;
        if t.held {
            lo = mid
        } else {
            hi = mid
        }
        trials.push(t);
    }
    let best = trials.iter().filter(|t| t.held && t.time_scale == lo).map(|t| t.achieved_ticks_per_s).next().unwrap_or(0.0);
    Ok(RealtimeLimit { time_scale: lo, ticks_per_s: best, lockstep_ticks_per_s: lockstep, ratio: best / lockstep.max(1e-9), trials })
}

pub fn table(r: &RealtimeLimit) -> String {
    let mut s = format!(
        "{:>11} {:>14} {:>14} {:>9} {:>12} {:>5}\n",
        "time-scale", "requested t/s", "achieved t/s", "overruns", "final error", "held"
    );
    for t in &r.trials {
        s += &format!(
            "{:>11} {:>14.0} {:>14.0} {:>9} {:>12.3e} {:>5}\n",
            t.time_scale,
            t.requested_ticks_per_s,
            t.achieved_ticks_per_s,
            t.overruns,
            t.final_error,
            if t.held { "yes" } else { "no" }
        );
    }
    s += &format!(
        "highest held: time-scale {} ({:.0} ticks/s); lockstep {:.0} ticks/s; real time / lockstep {:.3}\n",
        r.time_scale, r.ticks_per_s, r.lockstep_ticks_per_s, r.ratio
    );
    s
}
