//! `qnash run`: the coordinator in this process plus N `qnash player` children on 127.0.0.1,
//! supervised: a child that dies ends the run with its exit status, and a [`Shutdown`] (the
//! binary's SIGINT/SIGTERM) stops every child (each also has PR_SET_PDEATHSIG, so none outlives
//! a killed launcher). `qnash coordinator`
//! is the coordinator alone. Both return what was measured; writing and printing it is the
//! report's job. `flock` owns the child processes.

mod alone;
mod child;
mod flock;
mod process;
mod shutdown;
mod side;
mod supervise;

pub use alone::{coordinate, resume, CoordinatorOptions, ResumeOptions};
pub use shutdown::{Interrupt, Shutdown};

use std::path::{Path, PathBuf};
use std::sync::Arc;

use thiserror::Error;
use tokio::sync::mpsc;

use self::flock::{io, Exit, Flock};
use super::coordinator::{CoordError, Coordinator, CoordinatorConfig, LinkReset, NetRun, Partial};
use super::netns::Netns;
use super::proto::{ClockMode, RunParams};
use super::settings::RunSettings;
use super::timeouts;
use crate::core::id::PlayerId;
use crate::core::ne::NeError;
use crate::report::default_out;
use crate::scenario::faults::Fault;
use crate::scenario::limits::Footprint;
use crate::scenario::{Mode, Scenario, ScenarioError, Setup};

#[derive(Debug, Error)]
pub enum LaunchError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error("equilibrium: {0}")]
    Ne(#[from] NeError),
    #[error(transparent)]
    Coordinator(#[from] CoordError),
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    #[error("player {id} (pid {pid}) exited unexpectedly: {status}")]
    PlayerDied { id: PlayerId, pid: u32, status: String },
    #[error("interrupted by {0}; every player process was stopped")]
    Interrupted(Interrupt),
    #[error("{0}")]
    Usage(String),
    #[error(transparent)]
    Fds(#[from] super::fdlimit::FdLimitError),
    #[error("{0}")]
    Incomplete(Box<Incomplete>),
    #[error(transparent)]
    Record(#[from] crate::net::coordinator::RecordError),
    #[error(
        "{dir}: the run finished at tick {tick}, {when} ({after:.1} s after it started): there is nothing to resume, and its outputs stand"
    )]
    Finished { dir: String, tick: u64, when: String, after: f64 },
}

/// A run that ended early: why, and what it measured until then.
#[derive(Debug)]
pub struct Incomplete {
    pub reason: String,
    pub setup: Setup,
    pub out: PathBuf,
    pub partial: Partial,
}

impl std::fmt::Display for Incomplete {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} (the run is incomplete; what it measured is in {})", self.reason, self.out.display())
    }
}

fn incomplete(setup: &Setup, out: &Path, reason: String, partial: Partial) -> LaunchError {
    LaunchError::Incomplete(Box::new(Incomplete { reason, setup: setup.clone(), out: out.to_path_buf(), partial }))
}

/// What `qnash run` and `qnash coordinator` share: the scenario, where the outputs go, and the
/// run's settings.
#[derive(Debug, Clone)]
pub struct NetOptions {
    pub scenario: Option<PathBuf>,
    pub overrides: Vec<String>,
    pub out: Option<PathBuf>,
    pub settings: RunSettings,
}

impl NetOptions {
    /// The defaults of `qnash run`, for a scenario and clock.
    pub fn new(scenario: Option<PathBuf>, clock: ClockMode, time_scale: f64) -> Self {
        Self { scenario, overrides: Vec::new(), out: None, settings: RunSettings::new(clock, time_scale) }
    }
}

/// A finished networked run: what it ran, where its outputs go, and what it measured.
pub struct Launched {
    pub setup: Setup,
    pub out: PathBuf,
    pub net: NetRun,
}

impl NetOptions {
    /// Loads and checks the scenario (its memory where `footprint` puts its processes), solves
    /// the equilibrium, creates the output folder.
    fn prepare(&self, footprint: Footprint) -> Result<(Setup, PathBuf), LaunchError> {
        crate::scenario::limits::time_scale("--time-scale", self.settings.params.time_scale).map_err(LaunchError::Usage)?;
        // A file with auto keys is tuned first; players get the tuned text (issue 12). Its
        // footprint is checked before the tuner's runs too: a run that cannot fit is not tuned.
        let loaded = Scenario::load(self.scenario.as_deref(), &self.overrides)?;
        loaded.check_memory(footprint, self.states_every(&loaded))?;
        let sc = crate::tune::ready(loaded)?;
        if sc.mode == Mode::Continuous {
            return Err(LaunchError::Usage("mode = continuous exchanges no messages; run it with qnash sim".into()));
        }
        let p = &self.settings.params;
        let default_tags = (p.tag_bytes, p.tag_every) == (RunParams::DEFAULT.tag_bytes, RunParams::DEFAULT.tag_every);
        if sc.channel.is_some() && p.clock == ClockMode::Lockstep && !default_tags {
            return Err(LaunchError::Usage(format!(
                "over a [channel] the tags take the line too, and qnash sim frames the stream with the default ones (--auth-tag {}, --tag-every {}): lockstep keeps them, so that it stays bit-identical to qnash sim",
                RunParams::DEFAULT.tag_bytes,
                RunParams::DEFAULT.tag_every
            )));
        }
        let every = self.states_every(&sc);
        sc.check_memory(footprint, every)?;
        let max_degree = (0..sc.graph.players()).map(|i| sc.graph.degree(i)).max().unwrap_or(0);
        crate::scenario::limits::messages(max_degree, sc.game().dim(), sc.text.len(), self.settings.params.batch, every)
            .map_err(LaunchError::Usage)?;
        let out = self.out.clone().unwrap_or_else(|| default_out(&sc));
        crate::scenario::limits::window(sc.graph.players(), self.settings.window).map_err(LaunchError::Usage)?;
        let setup = Setup::new(sc)?;
        std::fs::create_dir_all(&out).map_err(io(format!("create {}", out.display())))?;
        Ok((setup, out))
    }

    /// How often players send their states, resolved for this scenario.
    fn states_every(&self, sc: &Scenario) -> u64 {
        crate::net::settings::states_every(self.settings.params.telemetry_every, sc)
    }

    /// The coordinator's configuration for these settings: the one place a `CoordinatorConfig`
    /// is made from them (the callers fill in what only they know).
    fn coordinator(&self, setup: &Setup, secret: Vec<u8>, out: &Path, progress: bool) -> CoordinatorConfig {
        let s = &self.settings;
        CoordinatorConfig {
            setup: setup.clone(),
            params: s.params,
            window: s.window,
            max_lag: s.max_lag,
            secret,
            resets: Vec::new(),
            progress,
            run_file: Some(out.join("run.json")),
            launched: None,
            proc_faults: None,
            pending_floods: Default::default(),
            checkpoints: false,
            wait_bound: s.wait_bound(),
            record: Some(out.join("record")),
            trajectory: Some(out.to_path_buf()),
        }
    }

    fn launched(&self, setup: Setup, out: PathBuf, net: NetRun) -> Launched {
        Launched { setup, out, net }
    }
}

pub struct RunOptions {
    pub net: NetOptions,
    pub resets: Vec<LinkReset>,
    pub progress: bool,
    /// Run every player in its own network namespace (root, ip, nft); implied by os-partition faults.
    pub netns: bool,
    /// Players checkpoint to `<out>/checkpoints` after every tick and restore from it after a kill.
    pub checkpoint: bool,
}

impl RunOptions {
    /// A run with these options and nothing else: no resets, no progress bar, no namespaces,
    /// no checkpoints (what benchmarks launch).
    pub fn plain(net: NetOptions) -> Self {
        Self { net, resets: Vec::new(), progress: false, netns: false, checkpoint: false }
    }
}

/// The players' network namespaces, when the run needs them.
fn namespaces(o: &RunOptions, sc: &Scenario) -> Result<Option<Arc<Netns>>, LaunchError> {
    let want = o.netns || sc.faults.iter().any(|f| matches!(f, Fault::OsPartition { .. }));
    if !want {
        return Ok(None);
    }
    let ns = Netns::create(sc.graph.players() as u32).map_err(|e| LaunchError::Usage(format!("os-level faults: {e}")))?;
    Ok(Some(Arc::new(ns)))
}

/// What `qnash run` ran: the coordinator in this process (its measurements here), or in its
/// own child process (which wrote and printed the outputs itself, and exited with `status`).
pub enum Ran {
    Here(Box<Launched>),
    Child { out: PathBuf, status: std::process::ExitStatus },
}

impl Ran {
    /// The measurements, for callers that need them in this process (benchmarks).
    pub fn into_here(self) -> Result<Launched, LaunchError> {
        match self {
            Self::Here(l) => Ok(*l),
            Self::Child { out, .. } => {
                Err(LaunchError::Usage(format!("the coordinator ran in its own process; its outputs are in {}", out.display())))
            }
        }
    }
}

/// Raises the soft RLIMIT_NOFILE to what the launcher and every player of `g` need (players
/// inherit it), or refuses the run before anything starts.
fn fd_budget(g: &crate::core::graph::Graph) -> Result<(), LaunchError> {
    use super::fdlimit::{coordinator_need, ensure, player_need};
    let degree = (0..g.players()).map(|i| g.degree(i)).max().unwrap_or(0);
    let need = coordinator_need(g.players()).max(player_need(degree));
    Ok(ensure(need, &format!("{} players, degree up to {degree}", g.players()))?)
}

/// The players' grace for a dead coordinator: the default, or the longest scheduled coordinator
/// kill's wall down time plus the wait bound.
fn coordinator_grace(sc: &Scenario, net: &NetOptions) -> std::time::Duration {
    let down = sc.faults.iter().filter_map(|f| match f {
        Fault::KillCoordinator { down, .. } => Some(crate::net::coordinator::wall(*down, net.settings.params.time_scale)),
        _ => None,
    });
    down.map(|d| d.saturating_add(net.settings.wait_bound())).fold(timeouts::COORDINATOR_GRACE, std::time::Duration::max)
}

/// A kill that damages a checkpoint means nothing when players keep none: refused up front.
fn damage_needs_checkpoints(sc: &Scenario, checkpoints: bool) -> Result<(), LaunchError> {
    let damaging = sc.faults.iter().find_map(|f| match f {
        Fault::Kill { at, player, checkpoint: Some(how), .. } => Some((at, player, how.name())),
        _ => None,
    });
    match damaging {
        Some((at, player, how)) if !checkpoints => Err(LaunchError::Usage(format!(
            "the kill of player {player} at tick {at} damages its checkpoint (checkpoint = \"{how}\"), but the players keep none: run with --checkpoint"
        ))),
        _ => Ok(()),
    }
}

/// The test hook's resets, checked against the scenario before anything starts.
fn check_resets(o: &RunOptions, sc: &Scenario) -> Result<(), LaunchError> {
    for r in &o.resets {
        r.check(&sc.graph, sc.ticks()).map_err(LaunchError::Usage)?;
    }
    // A coordinator in its own process (for its kill) takes no --reset-link: refused, not ignored.
    if !o.resets.is_empty() && sc.faults.iter().any(|f| matches!(f, Fault::KillCoordinator { .. })) {
        return Err(LaunchError::Usage("--reset-link cannot be combined with a fault that kills the coordinator".into()));
    }
    Ok(())
}

/// `qnash run`: until the run ends, a child dies, or `shutdown` says stop.
pub async fn run(o: RunOptions, shutdown: Shutdown) -> Result<Ran, LaunchError> {
    let (setup, out) = o.net.prepare(Footprint::Local)?;
    damage_needs_checkpoints(&setup.scenario, o.checkpoint)?;
    check_resets(&o, &setup.scenario)?;
    fd_budget(&setup.scenario.graph)?;
    let secret_file = out.join(".secret");
    let ran = launch(o, setup, out, secret_file.clone(), shutdown).await;
    // The secret is this run's alone: nothing after it needs the file, and it must not travel
    // with the results.
    let _ = std::fs::remove_file(&secret_file);
    ran
}

async fn launch(o: RunOptions, setup: Setup, out: PathBuf, secret_file: PathBuf, mut shutdown: Shutdown) -> Result<Ran, LaunchError> {
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).map_err(io(format!("create {}", logs.display())))?;
    let secret = super::write_secret(&secret_file).map_err(io("run secret"))?;
    let launched = tokio::time::Instant::now();
    let netns = namespaces(&o, &setup.scenario)?;
    let bind = netns.as_ref().map_or_else(|| "127.0.0.1:0".to_string(), |ns| format!("{}:0", ns.coordinator_ip()));
    let (exit_tx, exits) = mpsc::unbounded_channel::<Exit>();
    let checkpoint = o.checkpoint.then(|| out.join("checkpoints"));
    if let Some(dir) = &checkpoint {
        std::fs::create_dir_all(dir).map_err(io("checkpoint folder"))?;
    }
    let (resume_tx, resumes) = mpsc::unbounded_channel();
    let (flood_tx, floods_done) = mpsc::unbounded_channel();
    let exe = std::env::current_exe().map_err(io("locate the qnash binary"))?;
    let mut flock = Flock {
        exe,
        addr: String::new(),
        secret_file,
        logs,
        procs: Default::default(),
        expected: Default::default(),
        down: Default::default(),
        damage: Default::default(),
        exit_tx,
        flood_done: flood_tx,
        netns,
        checkpoint,
        coordinator_grace: coordinator_grace(&setup.scenario, &o.net),
        resume: resume_tx,
    };
    let (proc_tx, proc_rx) = mpsc::unbounded_channel();
    let (abort_tx, abort_rx) = mpsc::unbounded_channel();
    let ends = supervise::Ends { proc_rx, exits, resumes, floods_done, abort: abort_tx, pending: Default::default() };
    if setup.scenario.faults.iter().any(|f| matches!(f, Fault::KillCoordinator { .. })) {
        return child::run(&o, &setup, &out, flock, &bind, ends, &mut shutdown).await;
    }
    let coord = Coordinator::bind(&bind).await.map_err(io("bind coordinator"))?;
    flock.addr = coord.local_addr().map_err(io("coordinator address"))?.to_string();
    flock.spawn_all(setup.scenario.graph.players())?;
    tracing::info!(addr = %flock.addr, pids = ?flock.all(), "coordinator up, players spawned");
    let cfg = CoordinatorConfig {
        resets: o.resets.clone(),
        launched: Some(launched),
        proc_faults: Some(proc_tx),
        pending_floods: ends.pending.clone(),
        checkpoints: o.checkpoint,
        ..o.net.coordinator(&setup, secret, &out, o.progress)
    };
    match supervise::supervise(coord.run(cfg, Some(abort_rx)), &mut flock, ends, &mut shutdown).await {
        Ok(net) => Ok(Ran::Here(Box::new(o.net.launched(setup, out, net)))),
        Err(supervise::Failed { reason, partial }) => Err(incomplete(&setup, &out, reason, *partial)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn players_wait_for_a_coordinator_as_long_as_its_scheduled_kill_lasts() {
        let kill = "faults=[{at=10,kind=\"kill\",target=\"coordinator\",duration=20.0}]".to_string();
        let sc = Scenario::load(None, &[kill]).unwrap();
        let net = NetOptions::new(None, ClockMode::Realtime, 0.5);
        // 20 s of simulated down time at half speed is 40 s of wall time, then the bound.
        assert_eq!(coordinator_grace(&sc, &net), std::time::Duration::from_secs(40) + net.settings.wait_bound());
        let plain = Scenario::load(None, &[]).unwrap();
        assert_eq!(coordinator_grace(&plain, &net), timeouts::COORDINATOR_GRACE);
    }
}
