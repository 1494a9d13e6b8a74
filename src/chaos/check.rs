//! The invariants of one chaos run, from its exit status, its summary.json and its logs; and the
//! campaign's table and chaos.json.

use std::path::Path;
use std::time::Duration;

use serde::Serialize;
use serde_json::Value;

use super::schedule::Schedule;
use crate::net::checkpoint::CheckpointOutcome;
use crate::net::proto::ClockMode;
use crate::scenario::faults::CheckpointDamage;

/// One schedule in one clock, checked.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub index: u64,
    pub seed: u64,
    pub clock: ClockMode,
    pub faults: String,
    pub checkpoint: bool,
    /// Real time: the time-scale the schedule drew.
    pub time_scale: Option<f64>,
    pub wall_s: f64,
    pub verdict: Option<String>,
    /// Final states compared bit for bit with the fault-free run (lockstep, nothing lost).
    pub exact: bool,
    pub relative_error: Option<f64>,
    pub state_lost: bool,
    /// The invariants that failed, one line each; empty when the run passed.
    pub failures: Vec<String>,
    pub repro: String,
}

impl Outcome {
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }

    /// The table's line for this run.
    pub fn line(&self) -> String {
        let result = if self.passed() { "pass".to_string() } else { format!("FAIL: {}", self.failures.join("; ")) };
        let how = if self.exact {
            "bit-identical"
        } else if self.verdict.as_deref() == Some("late") {
            "late"
        } else if self.state_lost {
            "state lost"
        } else {
            "converged"
        };
        let ts = self.time_scale.map_or(String::new(), |t| format!("x{t}"));
        format!("{:>4} {:>8} {:>8} {:>6.1}s {:>13}  {}  {}", self.index, self.clock.as_str(), ts, self.wall_s, how, self.faults, result)
    }
}

fn panicked(dir: &Path) -> Option<String> {
    let mut files = vec![dir.join("run.stderr"), dir.join("logs/coordinator.log")];
    if let Ok(rd) = std::fs::read_dir(dir.join("logs")) {
        files.extend(rd.flatten().map(|e| e.path()));
    }
    files.iter().find(|f| std::fs::read_to_string(f).is_ok_and(|t| t.contains("panicked at"))).map(|f| f.display().to_string())
}

/// What the summary says of the clock: held (always in lockstep), and the coordinator's stalls.
struct Clock {
    held: bool,
    stalls: usize,
    longest_stall_s: f64,
}

impl Clock {
    fn of(v: &Value, clock: ClockMode) -> Self {
        let stalls = v["coordinator_stalls"].as_array().cloned().unwrap_or_default();
        let longest_stall_s = stalls.iter().filter_map(|s| s["seconds"].as_f64()).fold(0.0, f64::max);
        let held = clock == ClockMode::Lockstep || v["pace"]["held"] == true;
        // In lockstep a stall is only reported: the clock there is the players' progress.
        let stalls = if clock == ClockMode::Realtime { stalls.len() } else { 0 };
        Self { held, stalls, longest_stall_s }
    }

    fn kept(&self) -> bool {
        self.held && self.stalls == 0
    }
}

/// The verdict must be what the summary's own facts support, and the exit status its own.
fn verdict_is_true(v: &Value, verdict: Option<&str>, clock: &Clock, status: Option<i32>, fail: &mut Vec<String>) {
    let unverifiable = v["audit"]["unverifiable"].as_u64().unwrap_or(0);
    let divergences = v["audit"]["divergences"].as_array().map_or(0, Vec::len);
    let clean_copies = v["decoder_agreement"].as_f64() == Some(1.0) && divergences == 0 && unverifiable == 0;
    let (truth, code) = match verdict {
        Some("clean") => (clean_copies && clock.kept(), 0),
        Some("repaired") => ((divergences > 0 || v["refused"]["tampered"].as_u64() > Some(0)) && unverifiable == 0 && clock.kept(), 0),
        Some("late") => (!clock.kept() && unverifiable == 0, 5),
        // The audit could not check everything: a pass only where the clock was not kept.
        Some("incomplete") => (!clock.kept() && unverifiable > 0, 4),
        _ => (false, -1),
    };
    if !truth {
        fail.push(format!(
            "verdict {} is not what the facts say (pace held {}, {} stalls, {unverifiable} unverifiable, {divergences} divergences)",
            verdict.unwrap_or("missing"),
            clock.held,
            clock.stalls
        ));
    }
    if let Some(st) = status.filter(|st| *st != code) {
        fail.push(format!("exit status {st} for verdict {}", verdict.unwrap_or("missing")));
    }
}

/// What must hold whatever the machine: nothing lost or duplicated, every copy agreeing with its
/// owner at the end, every fault listed with its recovery.
fn guarantees(v: &Value, s: &Schedule, fail: &mut Vec<String>) {
    for key in ["messages_lost", "messages_duplicated"] {
        if v[key].as_u64() != Some(0) {
            fail.push(format!("{key} = {}", v[key]));
        }
    }
    if v["audit"]["final_checks"] != v["audit"]["final_agreed"] {
        fail.push(format!("{} of {} copies agree at the end", v["audit"]["final_agreed"], v["audit"]["final_checks"]));
    }
    let faults = v["faults"].as_array().cloned().unwrap_or_default();
    if faults.len() != s.faults.len() {
        fail.push(format!("{} faults listed of {}", faults.len(), s.faults.len()));
    }
    if let Some(f) = faults.iter().find(|f| !f["recovered_after_s"].is_number()) {
        fail.push(format!("fault {} on {} at tick {} has no recovery", f["kind"], f["target"], f["at_tick"]));
    }
}

/// A schedule with a fault past the last tick is refused before anything runs.
fn refused_up_front(f: &Facts, fail: &mut Vec<String>) {
    if f.status != Some(1) || !f.error.contains("after the run's last tick") {
        fail.push(format!("a fault that outlasts the run was not refused up front (exit {:?})", f.status));
    }
    if f.started {
        fail.push("the refused run started".into());
    }
}

/// A stop of the coordinator that began while the clock ran is its own stall, of about its length.
fn stop_seen(s: &Schedule, v: &Value, clock: &Clock, stopped_after: Option<Duration>, fail: &mut Vec<String>) {
    let (Some(stop), Some(after)) = (s.stop, stopped_after) else { return };
    // A coordinator that was killed may be between its processes when the stop comes.
    if s.faults.iter().any(|f| matches!(f, super::schedule::Nemesis::KillCoordinator { .. })) {
        return;
    }
    let ticking = v["clock_wall_seconds"].as_f64().unwrap_or(0.0) - stop.lasting.as_secs_f64();
    if after.as_secs_f64() + 0.1 < ticking && clock.longest_stall_s < 0.8 * stop.lasting.as_secs_f64() {
        fail.push(format!(
            "a {:.1} s stop of the coordinator {:.2} s into the clock was not reported as its stall",
            stop.lasting.as_secs_f64(),
            after.as_secs_f64()
        ));
    }
}

/// A damaged checkpoint is refused (or there was none to damage), never restored as checked.
/// Only a stale one (sound, a position old) may come back unchecked, and say so: where no copy
/// of the stream survived, nothing can tell it from a checkpoint whose last write was lost. The
/// rows are the schedule's faults in its order, so each kill is judged by its own row: a
/// damaging kill coalesced into an earlier one at its tick restarts nothing, and the earlier
/// kill's restart from a sound checkpoint is no failure.
fn damaged_never_restored(s: &Schedule, v: &Value, fail: &mut Vec<String>) {
    let rows = v["faults"].as_array().cloned().unwrap_or_default();
    for (i, f) in s.faults.iter().enumerate() {
        let super::schedule::Nemesis::Kill { at, player, damage: Some(how), .. } = *f else { continue };
        let own = |r: &&Value| r["kind"] == "kill" && r["at_tick"] == at && r["target"] == player.number();
        let row = if rows.len() == s.faults.len() { rows.get(i).filter(own) } else { rows.iter().find(own) };
        let said = row.and_then(|r| r["checkpoint"].as_str()).unwrap_or("");
        let unchecked = said == CheckpointOutcome::Unchecked.to_string();
        if said == CheckpointOutcome::Restored.to_string() || (unchecked && how != CheckpointDamage::Stale) {
            fail.push(format!("{} restored a damaged checkpoint ({said})", super::schedule::describe_one(f)));
        }
    }
}

/// What one run left to judge it by, wherever it ran (processes or the world).
pub(crate) struct Facts<'a> {
    /// summary.json (Null when there is none).
    pub summary: &'a Value,
    /// The exit status the run ended with; None when it did not end within its bound.
    pub status: Option<i32>,
    /// When a stop of the coordinator began after the clock started, if one was sent.
    pub stopped_after: Option<Duration>,
    /// What the run said on its way out (its stderr), for a refusal.
    pub error: String,
    /// The clock started (run.json was written).
    pub started: bool,
    /// Bytes of the data plane were changed on the way (the world's flips and forgeries): the
    /// tags catch it, but only after the frames before the tag were applied, so the run is
    /// repaired, not bit-identical.
    pub tampered: bool,
}

/// A run's judgement: the invariants that failed, and what kind of pass it was.
pub(crate) struct Judged {
    pub failures: Vec<String>,
    pub verdict: Option<String>,
    pub exact: bool,
    pub relative: Option<f64>,
    pub state_lost: bool,
}

/// Checks one run's facts against what the system promises for its schedule.
pub(crate) fn judge(s: &Schedule, clock: ClockMode, f: &Facts, base: &Value) -> Judged {
    let mut fail = Vec::new();
    let v = f.summary;
    let verdict = v["verdict"].as_str().map(String::from);
    let (mut exact, mut relative, mut state_lost) = (false, None, false);
    if s.outlasts {
        refused_up_front(f, &mut fail);
    } else {
        let c = Clock::of(v, clock);
        verdict_is_true(v, verdict.as_deref(), &c, f.status, &mut fail);
        guarantees(v, s, &mut fail);
        stop_seen(s, v, &c, f.stopped_after, &mut fail);
        state_lost = v["faults"].as_array().is_some_and(|f| f.iter().any(|f| f["state_lost"] == true));
        // x^i lives only in its process: a killed player without a checkpoint comes back close
        // to, not exactly at, where it was.
        let rebuilt = s.faults.iter().any(|f| f.is_player_kill() && (!s.checkpoint || f.damages_checkpoint()));
        exact = clock == ClockMode::Lockstep && !state_lost && !rebuilt && !f.tampered;
        damaged_never_restored(s, v, &mut fail);
        relative = match (v["final_error"].as_f64(), v["initial_error"].as_f64()) {
            (Some(f), Some(i)) if i > 0.0 => Some(f / i),
            _ => None,
        };
        // The digest covers every state at any size; summary.json leaves the states out of a
        // large game.
        if exact && (!v["final_states_sha256"].is_string() || v["final_states_sha256"] != base["final_states_sha256"]) {
            fail.push("final states differ from the fault-free run's".into());
        }
        // Convergence is promised where the clock was kept and the run had time after its
        // faults: a state lost in the last ticks starts over from its initial estimate, and a
        // player back only at the end (its links up after the last tick) ran none of the rest.
        let ticks = v["ticks"].as_f64().unwrap_or(f64::INFINITY);
        let late_recovery = v["faults"].as_array().is_some_and(|f| {
            f.iter().any(|f| {
                f["end_tick"].as_u64().zip(f["recovered_after_ticks"].as_u64()).is_some_and(|(e, r)| (e + r) as f64 > 0.75 * ticks)
            })
        });
        let lost_at_end = state_lost && s.placement == super::schedule::Placement::End;
        // A copy repaired late perturbed its holder's dynamics late, as a lost state does.
        let late_repair = v["audit"]["divergences"]
            .as_array()
            .is_some_and(|d| d.iter().any(|d| d["repaired_at"].as_f64().is_some_and(|t| t > 0.75 * ticks)));
        let time_left = !(lost_at_end || late_repair || late_recovery && clock == ClockMode::Realtime);
        if !exact && c.kept() && time_left {
            converged(v, relative, &mut fail);
        }
    }
    Judged { failures: fail, verdict, exact, relative, state_lost }
}

/// Convergence where the run had time after its faults. A forged frame is applied until the
/// tag after it (up to `tag_every` positions): its holder integrated an estimate its owner
/// never sent, off by as much as the quantizer's scale where it was forged, and the zoom-in
/// follows that only through refreshes. How far the error then falls by the end depends on
/// which symbol was forged and when, so such a run is held to a rate: over the fit window the
/// error falls at a quarter of the zoom-in rate at least, and ends below 1% of the start.
fn converged(v: &Value, relative: Option<f64>, fail: &mut Vec<String>) {
    let diverged = v["audit"]["diverged"].as_u64().is_some_and(|d| d > 0);
    if !diverged {
        if !relative.is_some_and(|r| r <= 1e-4) {
            fail.push(format!("final error relative to the start {relative:?} > 1e-4"));
        }
        return;
    }
    let (rate, decay) = (v["convergence_rate"].as_f64(), v["decay"].as_f64().unwrap_or(0.0));
    if !rate.is_some_and(|r| r >= decay / 4.0) || !relative.is_some_and(|r| r <= 1e-2) {
        fail.push(format!(
            "a copy diverged and the run did not converge again: rate {rate:?} < {:.3} (a quarter of the zoom-in's) or final error relative to the start {relative:?} > 1e-2",
            decay / 4.0
        ));
    }
}

/// Checks one process-level run from its folder.
#[allow(clippy::too_many_arguments)]
pub(super) fn outcome(
    index: u64,
    s: &Schedule,
    clock: ClockMode,
    dir: &Path,
    ended: &super::Ended,
    base: &Value,
    wall: Duration,
    repro: String,
) -> Outcome {
    let summary: Option<Value> = std::fs::read_to_string(dir.join("summary.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    let v = summary.unwrap_or(Value::Null);
    let facts = Facts {
        summary: &v,
        status: ended.status.map(|st| st.code().unwrap_or(-1)),
        stopped_after: ended.stopped_after,
        error: std::fs::read_to_string(dir.join("run.stderr")).unwrap_or_default(),
        started: dir.join("run.json").exists(),
        tampered: false,
    };
    let mut j = judge(s, clock, &facts, base);
    if ended.status.is_none() {
        j.failures.insert(0, format!("did not end within its bound ({:.0} s)", wall.as_secs_f64()));
    }
    if let Some(f) = panicked(dir) {
        j.failures.insert(0, format!("a process panicked ({f})"));
    }
    Outcome {
        index,
        seed: s.seed,
        clock,
        faults: s.describe(),
        checkpoint: s.checkpoint,
        time_scale: (clock == ClockMode::Realtime).then_some(s.time_scale),
        wall_s: wall.as_secs_f64(),
        verdict: j.verdict,
        exact: j.exact,
        relative_error: j.relative,
        state_lost: j.state_lost,
        failures: j.failures,
        repro,
    }
}

/// chaos.json.
#[derive(Debug, Serialize)]
pub struct Campaign {
    pub seed: u64,
    pub schedules: u64,
    pub clocks: Vec<ClockMode>,
    pub os_partitions: bool,
    pub runs: usize,
    pub passed: usize,
    pub failed: usize,
    pub bit_identical: usize,
    pub wall_s: f64,
    pub outcomes: Vec<Outcome>,
}

impl Campaign {
    pub(super) fn new(seed: u64, schedules: u64, clocks: &[ClockMode], outcomes: Vec<Outcome>, wall: Duration, os: bool) -> Self {
        let passed = outcomes.iter().filter(|o| o.passed()).count();
        Self {
            seed,
            schedules,
            clocks: clocks.to_vec(),
            os_partitions: os,
            runs: outcomes.len(),
            passed,
            failed: outcomes.len() - passed,
            bit_identical: outcomes.iter().filter(|o| o.exact && o.passed()).count(),
            wall_s: wall.as_secs_f64(),
            outcomes,
        }
    }

    /// The closing lines: totals per clock, then every failure with its command.
    pub fn report(&self) -> String {
        let mut s = String::new();
        for c in &self.clocks {
            let of: Vec<&Outcome> = self.outcomes.iter().filter(|o| o.clock == *c).collect();
            let ok = of.iter().filter(|o| o.passed()).count();
            let exact = of.iter().filter(|o| o.passed() && o.exact).count();
            s += &format!("{:>8}: {ok} of {} schedules passed ({exact} bit-identical to the fault-free run)\n", c.as_str(), of.len());
        }
        s += &format!(
            "seed {}, {} runs in {:.0} s; os-partition {}\n",
            self.seed,
            self.runs,
            self.wall_s,
            if self.os_partitions { "included" } else { "left out (needs root, ip, nft)" }
        );
        for o in self.outcomes.iter().filter(|o| !o.passed()) {
            s += &format!("FAILED {} {} ({}): {}\n  reproduce: {}\n", o.index, o.clock.as_str(), o.faults, o.failures.join("; "), o.repro);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::converged;
    use serde_json::json;

    fn failures(diverged: u64, rate: f64, relative: f64) -> usize {
        let v = json!({ "audit": { "diverged": diverged }, "convergence_rate": rate, "decay": 0.6 });
        let mut fail = Vec::new();
        converged(&v, Some(relative), &mut fail);
        fail.len()
    }

    #[test]
    fn a_diverged_copy_is_held_to_a_rate_and_any_other_run_to_a_level() {
        // No copy diverged: the level, whatever the rate.
        assert_eq!(failures(0, 0.6, 5e-5), 0);
        assert_eq!(failures(0, 0.6, 6.5e-4), 1);
        // A copy diverged: converging again at a quarter of the zoom-in rate, under 1% of the start.
        assert_eq!(failures(3, 0.20, 6.5e-4), 0);
        assert_eq!(failures(3, 0.10, 6.5e-4), 1, "too slow");
        assert_eq!(failures(3, 0.20, 0.05), 1, "too far from the equilibrium");
        let mut fail = Vec::new();
        converged(&json!({ "audit": { "diverged": 1 }, "decay": 0.6 }), Some(1e-6), &mut fail);
        assert_eq!(fail.len(), 1, "no fitted rate is no proof of one");
    }
}
