//! `qnash chaos`: a seeded campaign of random fault schedules (`schedule`), each run as a real
//! `qnash run` in both clocks and checked against the invariants the system promises (`check`):
//! it ends within a bound, nothing panics, nothing is lost or duplicated, every copy agrees (or
//! every divergence was repaired), every fault is listed with its recovery, and the final
//! states equal the fault-free run's bit for bit in lockstep wherever no state was lost.

mod check;
pub mod schedule;

pub use check::{Campaign, Outcome};

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use thiserror::Error;

use crate::net::proto::ClockMode;
use crate::scenario::{Scenario, ScenarioError};
use schedule::{Limits, Schedule};

#[derive(Debug, Error)]
pub enum ChaosError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    #[error("the fault-free run failed: {0}")]
    Baseline(String),
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> ChaosError {
    let what = what.into();
    move |source| ChaosError::Io { what, source }
}

pub struct ChaosOptions {
    pub scenario: Option<PathBuf>,
    pub overrides: Vec<String>,
    pub schedules: u64,
    pub seed: u64,
    pub clocks: Vec<ClockMode>,
    /// Real time runs at this time-scale.
    pub time_scale: f64,
    pub out: PathBuf,
    /// A run that has not ended after this long fails "ends within a bound" and is killed.
    pub bound: Duration,
    pub progress: bool,
}

impl ChaosOptions {
    /// The `qnash run` arguments of one schedule in one clock, without the output folder.
    fn run_args(&self, s: &Schedule, clock: ClockMode) -> Vec<String> {
        let mut a: Vec<String> = self.scenario.iter().map(|p| p.display().to_string()).collect();
        for o in &self.overrides {
            a.extend(["--set".into(), o.clone()]);
        }
        a.extend(["--set".into(), s.set()]);
        if s.checkpoint {
            a.push("--checkpoint".into());
        }
        if clock == ClockMode::Realtime {
            a.extend(["--clock".into(), "realtime".into(), "--time-scale".into(), format!("{:?}", self.time_scale)]);
        }
        a
    }
}

/// Runs the campaign; every run's outputs stay in `<out>/<index>-<clock>/`.
pub fn campaign(o: &ChaosOptions) -> Result<Campaign, ChaosError> {
    let started = Instant::now();
    let sc = Scenario::load(o.scenario.as_deref(), &o.overrides)?;
    let lim = Limits { ticks: sc.ticks(), os_partitions: crate::net::netns::unavailable().is_none(), period: sc.period };
    std::fs::create_dir_all(&o.out).map_err(io(format!("create {}", o.out.display())))?;
    let exe = std::env::current_exe().map_err(io("locate the qnash binary"))?;
    let base = baseline(&exe, o)?;
    let mut outcomes = Vec::new();
    for i in 0..o.schedules {
        let s = schedule::generate(o.seed, i, &sc.graph, lim);
        for &clock in &o.clocks {
            let dir = o.out.join(format!("{i:04}-{}", clock.as_str()));
            let args = o.run_args(&s, clock);
            let t = Instant::now();
            let ended = run_bounded(&exe, &args, &dir, o.bound)?;
            let out = check::outcome(i, &s, clock, &dir, ended, &base, t.elapsed(), repro(&args));
            if o.progress {
                println!("{}", out.line());
            }
            outcomes.push(out);
        }
    }
    let c = Campaign::new(o.seed, o.schedules, &o.clocks, outcomes, started.elapsed(), lim.os_partitions);
    crate::report::write_json(&o.out.join("chaos.json"), &c)
        .map_err(|e| ChaosError::Io { what: e.to_string(), source: std::io::Error::other("chaos.json") })?;
    Ok(c)
}

/// The fault-free run's summary: `qnash sim` on the same scenario.
fn baseline(exe: &Path, o: &ChaosOptions) -> Result<serde_json::Value, ChaosError> {
    let dir = o.out.join("fault-free");
    let mut cmd = Command::new(exe);
    cmd.arg("sim").args(o.scenario.iter()).arg("--out").arg(&dir).stdout(Stdio::null());
    for s in &o.overrides {
        cmd.args(["--set", s]);
    }
    let st = cmd.stderr(Stdio::piped()).output().map_err(io("run qnash sim"))?;
    if !st.status.success() {
        return Err(ChaosError::Baseline(String::from_utf8_lossy(&st.stderr).chars().take(500).collect()));
    }
    let text = std::fs::read_to_string(dir.join("summary.json")).map_err(io("read the fault-free summary"))?;
    serde_json::from_str(&text).map_err(|e| ChaosError::Baseline(e.to_string()))
}

/// Runs `qnash run ARGS --out DIR`, killing it if it outlives `bound`. Returns its exit status,
/// or None when it had to be killed.
fn run_bounded(exe: &Path, args: &[String], dir: &Path, bound: Duration) -> Result<Option<std::process::ExitStatus>, ChaosError> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).map_err(io(format!("create {}", dir.display())))?;
    let stderr = std::fs::File::create(dir.join("run.stderr")).map_err(io("run.stderr"))?;
    let mut child = Command::new(exe)
        .args(["run", "--quiet"])
        .args(args)
        .arg("--out")
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .map_err(io("spawn qnash run"))?;
    let deadline = Instant::now() + bound;
    loop {
        if let Some(st) = child.try_wait().map_err(io("wait for qnash run"))? {
            return Ok(Some(st));
        }
        if Instant::now() > deadline {
            // The launcher's children die with it (PR_SET_PDEATHSIG).
            let _ = child.kill();
            let _ = child.wait();
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The command a user types to run this schedule again.
fn repro(args: &[String]) -> String {
    let quoted: Vec<String> = args.iter().map(|a| if a.contains(['{', '"', ' ', '[']) { format!("'{a}'") } else { a.clone() }).collect();
    format!("qnash run {}", quoted.join(" "))
}
