//! `qnash run`: the coordinator in this process plus N `qnash player` children on 127.0.0.1,
//! supervised: a child that dies ends the run with its exit status, and SIGINT/SIGTERM stop every
//! child (each also has PR_SET_PDEATHSIG, so none outlives a killed launcher).

use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};

use thiserror::Error;
use tokio::sync::mpsc;

use super::coordinator::{CoordError, Coordinator, CoordinatorConfig, LinkReset, NetRun, ProcFault};
use super::netns::Netns;
use super::netreport;
use super::proto::ClockMode;
use crate::app::{default_out, write_run, AppError};
use crate::core::ne;
use crate::report::figures;
use crate::report::summary::{summarize, Summary};
use crate::report::{io_err, ReportError};
use crate::scenario::{Mode, Scenario};

#[derive(Debug, Error)]
pub enum LaunchError {
    #[error(transparent)]
    App(#[from] AppError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error(transparent)]
    Coordinator(#[from] CoordError),
    #[error("{what}: {source}")]
    Io { what: String, source: std::io::Error },
    #[error("player {id} (pid {pid}) exited unexpectedly: {status}")]
    PlayerDied { id: u32, pid: u32, status: String },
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

impl NetOptions {
    /// Loads and checks the scenario, solves the equilibrium, creates the output folder.
    fn prepare(&self) -> Result<(Scenario, Vec<f64>, PathBuf), LaunchError> {
        if !(self.time_scale.is_finite() && self.time_scale > 0.0) {
            return Err(LaunchError::Usage(format!("--time-scale must be > 0, got {}", self.time_scale)));
        }
        let sc = Scenario::load(self.scenario.as_deref(), &self.overrides).map_err(AppError::from)?;
        if sc.mode == Mode::Continuous {
            return Err(LaunchError::Usage("mode = continuous exchanges no messages; run it with qnash sim".into()));
        }
        let eq = ne::solve(sc.game(), &sc.init[0]).map_err(AppError::from)?;
        let out = self.out.clone().unwrap_or_else(|| default_out(&sc));
        std::fs::create_dir_all(&out).map_err(io_err(&out)).map_err(LaunchError::from)?;
        Ok((sc, eq.ne, out))
    }

    fn coordinator(&self, sc: &Scenario, secret: Vec<u8>, out: &Path, progress: bool) -> CoordinatorConfig {
        CoordinatorConfig {
            scenario: sc.clone(),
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

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> LaunchError {
    let what = what.into();
    move |source| LaunchError::Io { what, source }
}

fn kill_all(pids: &[u32]) {
    for &pid in pids {
        // SAFETY: kill(2) with a pid we spawned; a stale pid at worst yields ESRCH.
        unsafe {
            libc::kill(pid as libc::pid_t, libc::SIGKILL);
        }
    }
}

/// Where a player runs: on loopback, or inside its network namespace at its own address.
#[derive(Clone)]
struct Place {
    netns: Option<String>,
    listen: String,
    checkpoint: Option<PathBuf>,
}

fn spawn_player(
    exe: &Path,
    id: u32,
    coordinator: &str,
    secret_file: &Path,
    logs: &Path,
    place: &Place,
) -> Result<tokio::process::Child, LaunchError> {
    let stderr = std::fs::File::create(logs.join(format!("player-{id}.stderr"))).map_err(io("player stderr file"))?;
    let mut cmd = match &place.netns {
        // `ip netns exec` execs the player in place, so the pid and PDEATHSIG carry over.
        Some(ns) => {
            let mut c = tokio::process::Command::new("ip");
            c.args(["netns", "exec", ns]).arg(exe);
            c
        }
        None => tokio::process::Command::new(exe),
    };
    cmd.arg("player")
        .args(["--id", &id.to_string(), "--coordinator", coordinator, "--listen", &place.listen])
        .arg("--log-file")
        .arg(logs.join(format!("player-{id}.log")))
        .args(place.checkpoint.iter().flat_map(|c| [std::ffi::OsStr::new("--checkpoint"), c.as_os_str()]))
        .env("QNASH_SECRET_FILE", secret_file)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .kill_on_drop(true);
    // SAFETY: the closure runs in the forked child before exec and only calls prctl, which is
    // async-signal-safe.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0);
            Ok(())
        });
    }
    cmd.spawn().map_err(io(format!("spawn player {id}")))
}

/// Everything after the ticks: summary.json with the network figures, CSVs, plots, the table.
pub fn write_outputs(
    out: &Path,
    sc: &Scenario,
    ne: &[f64],
    net: &NetRun,
    clock: ClockMode,
    time_scale: f64,
    print: bool,
) -> Result<Summary, LaunchError> {
    let mut summary = summarize(sc, ne, sc.mode, &net.record, sc.substeps);
    let fig = netreport::figures(sc, net, clock);
    summary.extra = netreport::fields(sc, net, &fig, clock, time_scale);
    write_run(out, sc, ne, &net.record, &summary)?;
    figures::fig4(out, &[(sc.mode.as_str(), &net.record)])?;
    if sc.mode == Mode::Quantized {
        netreport::bitrate_plot(out, sc, net, 10.min(sc.ticks() as usize / 2).max(1))?;
    }
    if print {
        println!("{}", summary.human());
        let x = &summary.extra;
        println!(
            "  clock {}, wire {:.2} bit/s, kernel {:.2} bit/s, payload/bound {:.5}, startup {:.3} s, {:.0} ticks/s",
            x["clock"].as_str().unwrap_or("?"),
            x["wire_bandwidth_bps"].as_f64().unwrap_or(0.0),
            x["tcp_bytes_sent_bps"].as_f64().unwrap_or(0.0),
            x["bound_ratio"].as_f64().unwrap_or(0.0),
            x["startup_seconds"].as_f64().unwrap_or(0.0),
            x["ticks_per_wall_second"].as_f64().unwrap_or(0.0),
        );
        if let Some(j) = x.get("tick_jitter") {
            println!(
                "  tick jitter p50 {} ms, p99 {} ms, max {} ms; late messages {}",
                j["p50_ms"], j["p99_ms"], j["max_ms"], x["late_messages"]
            );
        }
        print!("{}", netreport::table(&fig.edges));
        print!("{}", netreport::fault_table(&fig.faults));
        println!("  decoder agreement {}, lost {}, duplicated {}", x["decoder_agreement"], x["messages_lost"], x["messages_duplicated"]);
        println!("wrote {}", out.display());
    }
    Ok(summary)
}

type Exit = (u32, u32, std::io::Result<ExitStatus>);

/// The children of one run, by player id, and the exits faults caused on purpose.
struct Flock {
    exe: PathBuf,
    addr: String,
    secret_file: PathBuf,
    logs: PathBuf,
    pids: std::collections::HashMap<u32, u32>,
    expected: std::collections::HashSet<u32>,
    exit_tx: mpsc::UnboundedSender<Exit>,
    floods: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    netns: Option<std::sync::Arc<Netns>>,
    checkpoint: Option<PathBuf>,
}

impl Flock {
    fn place(&self, id: u32) -> Place {
        let checkpoint = self.checkpoint.clone();
        match &self.netns {
            Some(ns) => Place { netns: Some(ns.name(id)), listen: format!("{}:0", ns.player_ip(id)), checkpoint },
            None => Place { netns: None, listen: "127.0.0.1:0".into(), checkpoint },
        }
    }

    fn spawn(&mut self, id: u32) -> Result<(), LaunchError> {
        let mut child = spawn_player(&self.exe, id, &self.addr, &self.secret_file, &self.logs, &self.place(id))?;
        let pid = child.id().unwrap_or(0);
        self.pids.insert(id, pid);
        let tx = self.exit_tx.clone();
        tokio::spawn(async move {
            let st = child.wait().await;
            let _ = tx.send((id, pid, st));
        });
        Ok(())
    }

    fn signal(&self, id: u32, sig: libc::c_int) -> Option<u32> {
        let pid = *self.pids.get(&id)?;
        // SAFETY: kill(2) on a child we spawned and still track.
        unsafe {
            libc::kill(pid as libc::pid_t, sig);
        }
        Some(pid)
    }

    fn all(&self) -> Vec<u32> {
        self.pids.values().copied().collect()
    }

    /// Carries out a process fault; a kill schedules its restart on `respawn`.
    fn execute(&mut self, f: ProcFault, respawn: &mpsc::UnboundedSender<u32>) -> Result<(), LaunchError> {
        match f {
            ProcFault::Kill { id, restart_after } => {
                if let Some(pid) = self.signal(id, libc::SIGKILL) {
                    self.expected.insert(pid);
                    tracing::info!(id, pid, ?restart_after, "fault: SIGKILL, restart scheduled");
                }
                let tx = respawn.clone();
                tokio::spawn(async move {
                    tokio::time::sleep(restart_after).await;
                    let _ = tx.send(id);
                });
            }
            ProcFault::Pause { id, lasting } => {
                if let Some(pid) = self.signal(id, libc::SIGSTOP) {
                    tracing::info!(id, pid, ?lasting, "fault: SIGSTOP");
                    tokio::spawn(async move {
                        tokio::time::sleep(lasting).await;
                        // SAFETY: SIGCONT to the child we stopped; ESRCH at worst.
                        unsafe {
                            libc::kill(pid as libc::pid_t, libc::SIGCONT);
                        }
                    });
                }
            }
            ProcFault::Garbage { id, addr, digest, connections, seed, neighbour } => {
                let floods = self.floods.clone();
                floods.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                tokio::spawn(async move {
                    let made = super::garbage::flood(addr, digest, id, neighbour, connections, seed).await;
                    tracing::info!(id, made, "garbage flood done");
                    floods.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
                });
            }
            ProcFault::OsCut { i, j, lasting } => {
                let Some(ns) = self.netns.clone() else {
                    return Err(LaunchError::Usage(format!("os-partition of [{i}, {j}] needs the players in network namespaces")));
                };
                ns.cut(i, j).map_err(|e| LaunchError::Usage(e.to_string()))?;
                tracing::info!(i, j, ?lasting, "fault: nft drop rule between the players' namespaces");
                tokio::spawn(async move {
                    tokio::time::sleep(lasting).await;
                    let r = tokio::task::spawn_blocking(move || ns.repair(i)).await;
                    if let Ok(Err(e)) = r {
                        tracing::error!("os-partition repair: {e}");
                    }
                });
            }
        }
        Ok(())
    }
}

pub async fn run(o: RunOptions) -> Result<Summary, LaunchError> {
    let (sc, ne, out) = o.net.prepare()?;
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs).map_err(io_err(&logs)).map_err(LaunchError::from)?;
    let secret_file = out.join(".secret");
    let secret = super::write_secret(&secret_file).map_err(io("run secret"))?;

    let launched = std::time::Instant::now();
    let want_netns = o.netns || sc.faults.iter().any(|f| f.kind == crate::faults::FaultKind::OsPartition);
    let netns = if want_netns {
        Some(std::sync::Arc::new(
            Netns::create(sc.graph.players() as u32).map_err(|e| LaunchError::Usage(format!("os-level faults: {e}")))?,
        ))
    } else {
        None
    };
    let bind = netns.as_ref().map_or_else(|| "127.0.0.1:0".to_string(), |ns| format!("{}:0", ns.coordinator_ip()));
    let coord = Coordinator::bind(&bind).await.map_err(io("bind coordinator"))?;
    let addr = coord.local_addr().map_err(io("coordinator address"))?.to_string();
    let exe = std::env::current_exe().map_err(io("locate the qnash binary"))?;
    let big_n = sc.graph.players() as u32;
    let (exit_tx, mut exits) = mpsc::unbounded_channel::<Exit>();
    let floods = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let mut flock = Flock {
        exe,
        addr: addr.clone(),
        secret_file,
        logs,
        pids: Default::default(),
        expected: Default::default(),
        exit_tx,
        floods: floods.clone(),
        netns: netns.clone(),
        checkpoint: None,
    };
    if o.checkpoint {
        let dir = out.join("checkpoints");
        std::fs::create_dir_all(&dir).map_err(io("checkpoint folder"))?;
        flock.checkpoint = Some(dir);
    }
    for id in 1..=big_n {
        if let Err(e) = flock.spawn(id) {
            kill_all(&flock.all());
            return Err(e);
        }
    }
    tracing::info!(%addr, pids = ?flock.all(), "coordinator up, players spawned");

    let (proc_tx, mut proc_rx) = mpsc::unbounded_channel();
    let (respawn_tx, mut respawn_rx) = mpsc::unbounded_channel::<u32>();
    let cfg = CoordinatorConfig {
        resets: o.resets.clone(),
        launched: Some(launched),
        proc_faults: Some(proc_tx),
        pending_floods: floods,
        ..o.net.coordinator(&sc, secret, &out, o.progress)
    };
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).map_err(io("SIGTERM handler"))?;
    let coordinated = coord.run(cfg);
    tokio::pin!(coordinated);
    let result = loop {
        tokio::select! {
            r = &mut coordinated => break r.map_err(LaunchError::from),
            f = proc_rx.recv() => if let Some(f) = f {
                if let Err(e) = flock.execute(f, &respawn_tx) { break Err(e); }
            },
            id = respawn_rx.recv() => if let Some(id) = id {
                tracing::info!(id, "fault: restarting player");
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
    // The coordinator often sees a dead player's socket close before its exit status is in:
    // wait a moment for the status, which says more (signal, exit code).
    let result = match result {
        Err(LaunchError::Coordinator(CoordError::PlayerLost { id, tick, reason })) => {
            let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(2);
            let mut died = None;
            while let Ok(Some((eid, pid, st))) = tokio::time::timeout_at(deadline, exits.recv()).await {
                if eid == id && !flock.expected.contains(&pid) {
                    died = Some(LaunchError::PlayerDied { id, pid, status: st.map_or_else(|e| e.to_string(), |s| s.to_string()) });
                    break;
                }
            }
            Err(died.unwrap_or(LaunchError::Coordinator(CoordError::PlayerLost { id, tick, reason })))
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
    let deadline = tokio::time::Instant::now() + std::time::Duration::from_secs(10);
    let mut running = flock.all();
    while !running.is_empty() {
        match tokio::time::timeout_at(deadline, exits.recv()).await {
            Ok(Some((_, pid, _))) => running.retain(|p| *p != pid),
            _ => break,
        }
    }
    kill_all(&running);
    write_outputs(&out, &sc, &ne, &net, o.net.clock, o.net.time_scale, o.progress)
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
pub async fn coordinate(o: CoordinatorOptions) -> Result<Summary, LaunchError> {
    let (sc, ne, out) = o.net.prepare()?;
    let secret = super::load_secret(o.secret_file.as_deref()).map_err(LaunchError::Usage)?;
    let coord = Coordinator::bind(&o.listen).await.map_err(io(format!("bind {}", o.listen)))?;
    let addr = coord.local_addr().map_err(io("coordinator address"))?.to_string();
    println!("coordinator listening on {addr} for {} players", sc.graph.players());
    if let Some(f) = &o.addr_file {
        let tmp = f.with_extension("tmp");
        std::fs::write(&tmp, &addr).map_err(io(format!("write {}", tmp.display())))?;
        std::fs::rename(&tmp, f).map_err(io(format!("rename to {}", f.display())))?;
    }
    let net = coord.run(o.net.coordinator(&sc, secret, &out, true)).await?;
    write_outputs(&out, &sc, &ne, &net, o.net.clock, o.net.time_scale, true)
}
