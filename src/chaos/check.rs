//! The invariants of one chaos run, from its exit status, its summary.json and its logs; and the
//! campaign's table and chaos.json.

use std::path::Path;
use std::time::Duration;

use serde::Serialize;
use serde_json::Value;

use super::schedule::Schedule;
use crate::net::proto::ClockMode;

/// One schedule in one clock, checked.
#[derive(Debug, Clone, Serialize)]
pub struct Outcome {
    pub index: u64,
    pub seed: u64,
    pub clock: ClockMode,
    pub faults: String,
    pub checkpoint: bool,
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
        } else if self.state_lost {
            "state lost"
        } else {
            "converged"
        };
        format!("{:>4} {:>8} {:>6.1}s {:>13}  {}  {}", self.index, self.clock.as_str(), self.wall_s, how, self.faults, result)
    }
}

fn panicked(dir: &Path) -> Option<String> {
    let mut files = vec![dir.join("run.stderr"), dir.join("logs/coordinator.log")];
    if let Ok(rd) = std::fs::read_dir(dir.join("logs")) {
        files.extend(rd.flatten().map(|e| e.path()));
    }
    files.iter().find(|f| std::fs::read_to_string(f).is_ok_and(|t| t.contains("panicked at"))).map(|f| f.display().to_string())
}

/// Checks one run. `ended` is its exit status, None when it outlived its bound.
#[allow(clippy::too_many_arguments)]
pub(super) fn outcome(
    index: u64,
    s: &Schedule,
    clock: ClockMode,
    dir: &Path,
    ended: Option<std::process::ExitStatus>,
    base: &Value,
    wall: Duration,
    repro: String,
) -> Outcome {
    let mut fail = Vec::new();
    let summary: Option<Value> = std::fs::read_to_string(dir.join("summary.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    match ended {
        None => fail.push(format!("did not end within its bound ({:.0} s)", wall.as_secs_f64())),
        Some(st) if !st.success() => fail.push(format!("exit status {st}")),
        _ => {}
    }
    if let Some(f) = panicked(dir) {
        fail.push(format!("a process panicked ({f})"));
    }
    let s_json = summary.unwrap_or(Value::Null);
    let verdict = s_json["verdict"].as_str().map(String::from);
    if !matches!(verdict.as_deref(), Some("clean" | "repaired")) {
        fail.push(format!("verdict {}", verdict.as_deref().unwrap_or("missing")));
    }
    for key in ["messages_lost", "messages_duplicated"] {
        if s_json[key].as_u64() != Some(0) {
            fail.push(format!("{key} = {}", s_json[key]));
        }
    }
    let unrepaired = s_json["audit"]["divergences"].as_array().map_or(0, |d| d.iter().filter(|x| x["repaired_at"].is_null()).count());
    if s_json["decoder_agreement"].as_f64() != Some(1.0) && unrepaired > 0 {
        fail.push(format!("agreement {} with {unrepaired} divergences not repaired", s_json["decoder_agreement"]));
    }
    let faults = s_json["faults"].as_array().cloned().unwrap_or_default();
    if faults.len() != s.faults.len() {
        fail.push(format!("{} faults listed of {}", faults.len(), s.faults.len()));
    }
    if let Some(f) = faults.iter().find(|f| !f["recovered_after_s"].is_number()) {
        fail.push(format!("fault {} on {} at tick {} has no recovery", f["kind"], f["target"], f["at_tick"]));
    }
    let state_lost = faults.iter().any(|f| f["state_lost"] == true);
    // x^i lives only in its process: a killed player without a checkpoint comes back close to,
    // not exactly at, where it was.
    let exact = clock == ClockMode::Lockstep && !state_lost && (s.checkpoint || !s.faults.iter().any(|f| f.is_player_kill()));
    let relative = match (s_json["final_error"].as_f64(), s_json["initial_error"].as_f64()) {
        (Some(f), Some(i)) if i > 0.0 => Some(f / i),
        _ => None,
    };
    if exact && s_json["final_states"] != base["final_states"] {
        fail.push("final states differ from the fault-free run's".into());
    }
    if !exact && !relative.is_some_and(|r| r <= 1e-4) {
        fail.push(format!("final error relative to the start {relative:?} > 1e-4"));
    }
    Outcome {
        index,
        seed: s.seed,
        clock,
        faults: s.describe(),
        checkpoint: s.checkpoint,
        wall_s: wall.as_secs_f64(),
        verdict,
        exact,
        relative_error: relative,
        state_lost,
        failures: fail,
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
