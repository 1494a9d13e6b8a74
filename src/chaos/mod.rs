//! `qnash chaos`: a seeded campaign of random fault schedules (`schedule`), each run as a real
//! `qnash run` in both clocks and checked against the invariants the system promises (`check`):
//! it ends within a bound, nothing panics, nothing is lost or duplicated, every copy agrees (or
//! every divergence was repaired), every fault is listed with its recovery, the final states
//! equal the fault-free run's bit for bit in lockstep wherever no state was lost, and above all
//! the verdict is true: `late` where the clock was not held is a pass, `clean` there a failure.

pub(crate) mod check;
pub mod schedule;

pub use check::{Campaign, Outcome};

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use thiserror::Error;

use crate::net::proto::ClockMode;
use crate::scenario::{Scenario, ScenarioError};
use schedule::{Limits, Schedule, Stop};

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
    /// Each real-time run draws its time-scale from these.
    pub time_scales: Vec<f64>,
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
            a.extend(["--clock".into(), "realtime".into(), "--time-scale".into(), format!("{:?}", s.time_scale)]);
        }
        a
    }
}

/// Runs the campaign; every run's outputs stay in `<out>/<index>-<clock>/`.
pub fn campaign(o: &ChaosOptions) -> Result<Campaign, ChaosError> {
    let started = Instant::now();
    let sc = Scenario::load(o.scenario.as_deref(), &o.overrides)?;
    let os_partitions = crate::net::netns::unavailable().is_none();
    let lim = Limits { ticks: sc.ticks(), os_partitions, period: sc.period, time_scales: &o.time_scales };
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
            let ended = run_bounded(&exe, &args, &dir, o.bound, s.stop)?;
            let out = check::outcome(i, &s, clock, &dir, &ended, &base, t.elapsed(), repro(&args));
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

/// How a run ended: its exit status (None when it outlived its bound and was killed), and when
/// a stop of the coordinator began after the clock started, if one was sent.
pub(crate) struct Ended {
    pub status: Option<std::process::ExitStatus>,
    pub stopped_after: Option<Duration>,
}

/// Runs `qnash run ARGS --out DIR`, killing it if it outlives `bound`, and stopping its
/// coordinator as `stop` says once its run.json (written as the clock starts) is there.
fn run_bounded(exe: &Path, args: &[String], dir: &Path, bound: Duration, stop: Option<Stop>) -> Result<Ended, ChaosError> {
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
    let (mut clock_started, mut stopped_after) = (None, None);
    loop {
        if let Some(st) = child.try_wait().map_err(io("wait for qnash run"))? {
            return Ok(Ended { status: Some(st), stopped_after });
        }
        if Instant::now() > deadline {
            // The launcher's children die with it (PR_SET_PDEATHSIG).
            let _ = child.kill();
            let _ = child.wait();
            return Ok(Ended { status: None, stopped_after });
        }
        if let (Some(s), None) = (stop, stopped_after) {
            let started = *clock_started.get_or_insert_with(|| coordinator_pid(dir).map(|_| Instant::now()));
            match (started, coordinator_pid(dir)) {
                // The pid is read again at the stop: a resumed coordinator is another process.
                (Some(at), Some(pid)) if at.elapsed() >= s.after => {
                    stopped_after = Some(at.elapsed());
                    signal(pid, "STOP");
                    std::thread::sleep(s.lasting);
                    signal(pid, "CONT");
                }
                (None, _) => clock_started = None,
                _ => {}
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The coordinator's pid from run.json, once it is there.
fn coordinator_pid(dir: &Path) -> Option<u32> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).ok()?).ok()?;
    v["coordinator_pid"].as_u64().and_then(|p| u32::try_from(p).ok())
}

/// kill(1) rather than a raw syscall: a stop from outside, as an operator would send it.
fn signal(pid: u32, sig: &str) {
    let _ = Command::new("kill").arg(format!("-{sig}")).arg(pid.to_string()).stdout(Stdio::null()).stderr(Stdio::null()).status();
}

/// The command a user types to run this schedule again.
fn repro(args: &[String]) -> String {
    let quoted: Vec<String> = args.iter().map(|a| if a.contains(['{', '"', ' ', '[']) { format!("'{a}'") } else { a.clone() }).collect();
    format!("qnash run {}", quoted.join(" "))
}
