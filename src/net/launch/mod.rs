//! `qnash run`: the coordinator in this process plus N `qnash player` children on 127.0.0.1,
//! supervised: a child that dies ends the run with its exit status, and SIGINT/SIGTERM stop every
//! child (each also has PR_SET_PDEATHSIG, so none outlives a killed launcher). `qnash coordinator`
//! is the coordinator alone. Both return what was measured; writing and printing it is the
//! report's job. `flock` owns the child processes.

mod flock;

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;

use thiserror::Error;
use tokio::sync::mpsc;

use self::flock::{io, kill_all, Exit, Flock};
use super::coordinator::{CoordError, Coordinator, CoordinatorConfig, LinkReset, NetRun};
use super::netns::Netns;
use super::proto::ClockMode;
use super::timeouts;
use crate::core::id::PlayerId;
use crate::core::ne::NeError;
use crate::report::default_out;
use crate::scenario::faults::Fault;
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
    Interrupted(&'static str),
    #[error("{0}")]
    Usage(String),
}

/// What `qnash run` and `qnash coordinator` share: the scenario, the clock and the run's knobs.
#[derive(Debug, Clone)]
pub struct NetOptions {
    pub scenario: Option<PathBuf>,
    pub overrides: Vec<String>,
    pub clock: ClockMode,
    pub time_scale: f64,
    pub out: Option<PathBuf>,
    pub telemetry_every: u64,
    pub history: u32,
    pub refresh_after: u32,
}

/// A finished networked run: what it ran, where its outputs go, and what it measured.
pub struct Launched {
    pub setup: Setup,
    pub out: PathBuf,
    pub clock: ClockMode,
    pub time_scale: f64,
    pub net: NetRun,
}

impl NetOptions {
    /// Loads and checks the scenario, solves the equilibrium, creates the output folder.
    fn prepare(&self) -> Result<(Setup, PathBuf), LaunchError> {
        if !(self.time_scale.is_finite() && self.time_scale > 0.0) {
            return Err(LaunchError::Usage(format!("--time-scale must be > 0, got {}", self.time_scale)));
        }
        // A file with auto keys is tuned first; players get the tuned text (issue 12).
        let sc = crate::tune::ready(Scenario::load(self.scenario.as_deref(), &self.overrides)?)?;
        if sc.mode == Mode::Continuous {
            return Err(LaunchError::Usage("mode = continuous exchanges no messages; run it with qnash sim".into()));
        }
        let out = self.out.clone().unwrap_or_else(|| default_out(&sc));
        let setup = Setup::new(sc)?;
        std::fs::create_dir_all(&out).map_err(io(format!("create {}", out.display())))?;
        Ok((setup, out))
    }

    fn coordinator(&self, setup: &Setup, secret: Vec<u8>, out: &Path, progress: bool) -> CoordinatorConfig {
        CoordinatorConfig {
            setup: setup.clone(),
            clock: self.clock,
            time_scale: self.time_scale,
            telemetry_every: self.telemetry_every,
            history: self.history,
            refresh_after: self.refresh_after,
            secret,
            resets: Vec::new(),
            progress,
            run_file: Some(out.join("run.json")),
            launched: None,
            proc_faults: None,
            pending_floods: Default::default(),
        }
    }

    fn launched(&self, setup: Setup, out: PathBuf, net: NetRun) -> Launched {
        Launched { setup, out, clock: self.clock, time_scale: self.time_scale, net }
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

/// The players' network namespaces, when the run needs them.
fn namespaces(o: &RunOptions, sc: &Scenario) -> Result<Option<Arc<Netns>>, LaunchError> {
    let want = o.netns || sc.faults.iter().any(|f| matches!(f, Fault::OsPartition { .. }));
    if !want {
        return Ok(None);
    }
    let ns = Netns::create(sc.graph.players() as u32).map_err(|e| LaunchError::Usage(format!("os-level faults: {e}")))?;
    Ok(Some(Arc::new(ns)))
}

pub async fn run(o: RunOptions) -> Result<Launched, LaunchError> {
    let (setup, out) = o.net.prepare()?;
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).map_err(io(format!("create {}", logs.display())))?;
    let secret_file = out.join(".secret");
    let secret = super::write_secret(&secret_file).map_err(io("run secret"))?;
    let launched = tokio::time::Instant::now();
    let netns = namespaces(&o, &setup.scenario)?;
    let bind = netns.as_ref().map_or_else(|| "127.0.0.1:0".to_string(), |ns| format!("{}:0", ns.coordinator_ip()));
    let coord = Coordinator::bind(&bind).await.map_err(io("bind coordinator"))?;
    let addr = coord.local_addr().map_err(io("coordinator address"))?.to_string();
    let (exit_tx, exits) = mpsc::unbounded_channel::<Exit>();
    let floods = Arc::new(AtomicUsize::new(0));
    let checkpoint = o.checkpoint.then(|| out.join("checkpoints"));
    if let Some(dir) = &checkpoint {
        std::fs::create_dir_all(dir).map_err(io("checkpoint folder"))?;
    }
    let exe = std::env::current_exe().map_err(io("locate the qnash binary"))?;
    let mut flock = Flock {
        exe,
        addr: addr.clone(),
        secret_file,
        logs,
        pids: Default::default(),
        expected: Default::default(),
        exit_tx,
        floods: floods.clone(),
        netns,
        checkpoint,
    };
    for id in PlayerId::all(setup.scenario.graph.players()) {
        if let Err(e) = flock.spawn(id) {
            kill_all(&flock.all());
            return Err(e);
        }
    }
    tracing::info!(%addr, pids = ?flock.all(), "coordinator up, players spawned");
    let (proc_tx, proc_rx) = mpsc::unbounded_channel();
    let cfg = CoordinatorConfig {
        resets: o.resets.clone(),
        launched: Some(launched),
        proc_faults: Some(proc_tx),
        pending_floods: floods,
        ..o.net.coordinator(&setup, secret, &out, o.progress)
    };
    let net = supervise(coord.run(cfg), &mut flock, proc_rx, exits).await?;
    Ok(o.net.launched(setup, out, net))
}

/// Runs the coordinator while carrying out process faults and watching the children; at the
/// end every child has exited or is killed.
async fn supervise(
    coordinated: impl std::future::Future<Output = Result<NetRun, CoordError>>,
    flock: &mut Flock,
    mut proc_rx: mpsc::UnboundedReceiver<super::coordinator::ProcFault>,
    mut exits: mpsc::UnboundedReceiver<Exit>,
) -> Result<NetRun, LaunchError> {
    let (respawn_tx, mut respawn_rx) = mpsc::unbounded_channel::<PlayerId>();
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).map_err(io("SIGTERM handler"))?;
    tokio::pin!(coordinated);
    let result = loop {
        tokio::select! {
            r = &mut coordinated => break r.map_err(LaunchError::from),
            f = proc_rx.recv() => if let Some(f) = f {
                if let Err(e) = flock.execute(f, &respawn_tx) { break Err(e); }
            },
            id = respawn_rx.recv() => if let Some(id) = id {
                tracing::info!(%id, "fault: restarting player");
                if let Err(e) = flock.spawn(id) { break Err(e); }
            },
            e = exits.recv() => match e {
                Some((_, pid, _)) if flock.expected.remove(&pid) => {}
                Some((id, pid, Ok(st))) if !st.success() => break Err(LaunchError::PlayerDied { id, pid, status: st.to_string() }),
                Some((id, pid, Err(err))) => break Err(LaunchError::PlayerDied { id, pid, status: err.to_string() }),
                // A clean exit is a player that already sent its final report.
                Some(_) | None => {}
            },
            _ = tokio::signal::ctrl_c() => break Err(LaunchError::Interrupted("SIGINT")),
            _ = term.recv() => break Err(LaunchError::Interrupted("SIGTERM")),
        }
    };
    let result = match result {
        Err(LaunchError::Coordinator(CoordError::PlayerLost { id, tick, reason })) => {
            Err(exit_status(flock, &mut exits, id, tick, reason).await)
        }
        other => other,
    };
    let net = match result {
        Ok(net) => net,
        Err(e) => {
            kill_all(&flock.all());
            tracing::error!("{e}");
            return Err(e);
        }
    };
    // Players exit once the coordinator hangs up; give them a moment, then make sure.
    let deadline = tokio::time::Instant::now() + timeouts::PLAYERS_EXIT;
    let mut running = flock.all();
    while !running.is_empty() {
        match tokio::time::timeout_at(deadline, exits.recv()).await {
            Ok(Some((_, pid, _))) => running.retain(|p| *p != pid),
            _ => break,
        }
    }
    kill_all(&running);
    Ok(net)
}

/// The coordinator often sees a dead player's socket close before its exit status is in: wait a
/// moment for the status, which says more (signal, exit code).
async fn exit_status(flock: &Flock, exits: &mut mpsc::UnboundedReceiver<Exit>, id: PlayerId, tick: u64, reason: String) -> LaunchError {
    let deadline = tokio::time::Instant::now() + timeouts::EXIT_STATUS;
    while let Ok(Some((eid, pid, st))) = tokio::time::timeout_at(deadline, exits.recv()).await {
        if eid == id && !flock.expected.contains(&pid) {
            return LaunchError::PlayerDied { id, pid, status: st.map_or_else(|e| e.to_string(), |s| s.to_string()) };
        }
    }
    LaunchError::Coordinator(CoordError::PlayerLost { id, tick, reason })
}

pub struct CoordinatorOptions {
    pub net: NetOptions,
    pub listen: String,
    pub addr_file: Option<PathBuf>,
    pub secret_file: Option<PathBuf>,
}

/// `qnash coordinator`: the coordinator alone, for players launched by hand, on other hosts or by
/// srun. It prints its address and, with `addr_file`, writes it there (atomically) for players
/// started with `--coordinator-file`.
pub async fn coordinate(o: CoordinatorOptions) -> Result<Launched, LaunchError> {
    let (setup, out) = o.net.prepare()?;
    let secret = super::load_secret(o.secret_file.as_deref()).map_err(LaunchError::Usage)?;
    let coord = Coordinator::bind(&o.listen).await.map_err(io(format!("bind {}", o.listen)))?;
    let addr = coord.local_addr().map_err(io("coordinator address"))?.to_string();
    println!("coordinator listening on {addr} for {} players", setup.scenario.graph.players());
    if let Some(f) = &o.addr_file {
        let tmp = f.with_extension("tmp");
        std::fs::write(&tmp, &addr).map_err(io(format!("write {}", tmp.display())))?;
        std::fs::rename(&tmp, f).map_err(io(format!("rename to {}", f.display())))?;
    }
    let net = coord.run(o.net.coordinator(&setup, secret, &out, true)).await?;
    Ok(o.net.launched(setup, out, net))
}
