//! `qnash run` with the coordinator in its own child process (`qnash coordinator`), so that the
//! schedule can kill it: the launcher starts it with one end of a socket pair (its number in
//! `--launcher-fd`), spawns the players once it has an address, carries out the process faults it asks for, and
//! after its kill starts it again with `--resume` at the same address. The child writes and
//! prints the run's outputs itself.

use std::os::fd::AsRawFd;
use std::path::Path;
use std::process::{ExitStatus, Stdio};

use rustix::process::Signal;
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::flock::{io, Flock};
use super::process::Proc;
use super::side::{self, CoordinatorLink, Down, Up};
use super::supervise::{exit_meaning, Ends};
use super::{LaunchError, Ran, RunOptions, Shutdown};
use crate::core::id::PlayerId;
use crate::net::coordinator::{record, Entry, ProcFault};
use crate::net::retry::{Backoff, Policy};
use crate::net::timeouts;
use crate::scenario::Setup;

/// The coordinator's process, its pidfd and its end of the socket pair.
struct ChildCoordinator {
    child: tokio::process::Child,
    proc: Proc,
    link: CoordinatorLink,
}

impl ChildCoordinator {
    fn start(flock: &Flock, args: &[String], log: &Path) -> Result<Self, LaunchError> {
        let (mine, theirs) = side::pair()?;
        let log = std::fs::OpenOptions::new().create(true).append(true).open(log).map_err(io("coordinator log"))?;
        let mut cmd = tokio::process::Command::new(&flock.exe);
        cmd.arg("coordinator").args(args).stdin(Stdio::null()).stderr(log).kill_on_drop(true);
        // The child finds its end at the same number: fork keeps descriptors where they are.
        cmd.arg("--launcher-fd").arg(theirs.as_raw_fd().to_string());
        super::process::die_with_launcher(&mut cmd, Some(theirs));
        let child = cmd.spawn().map_err(io("spawn the coordinator"))?;
        // The command holds the launcher's copy of the child's end: closed here, so the pair
        // reads end-of-file once the child is gone.
        drop(cmd);
        let proc = Proc::new(child.id().unwrap_or(0));
        Ok(Self { child, proc, link: CoordinatorLink::new(mine)? })
    }
}

/// The flags of `qnash coordinator` for this run.
fn coordinator_args(o: &RunOptions, out: &Path, secret: &Path, quiet: bool) -> Vec<String> {
    let mut a = vec!["--out".into(), out.display().to_string(), "--secret-file".into(), secret.display().to_string()];
    if quiet {
        a.push("--quiet".into());
    }
    if o.checkpoint {
        a.push("--checkpoint-players".into());
    }
    a
}

/// Waits (bounded) for the child to write its address, or to exit.
async fn address(file: &Path, c: &mut ChildCoordinator) -> Result<String, LaunchError> {
    let deadline = Instant::now() + timeouts::ADDR_FILE;
    let mut backoff = Backoff::from_os(Policy::ADDR_FILE);
    loop {
        if let Ok(s) = std::fs::read_to_string(file) {
            if !s.trim().is_empty() {
                return Ok(s.trim().to_string());
            }
        }
        if let Ok(Some(st)) = c.child.try_wait() {
            return Err(LaunchError::Usage(format!("the coordinator exited before it listened: {st} (see logs/coordinator.log)")));
        }
        if Instant::now() > deadline {
            return Err(LaunchError::Usage(format!("the coordinator did not write {} within {:?}", file.display(), timeouts::ADDR_FILE)));
        }
        tokio::time::sleep(backoff.next_wait()).await;
    }
}

pub(super) async fn run(
    o: &RunOptions,
    setup: &Setup,
    out: &Path,
    mut flock: Flock,
    bind: &str,
    mut ends: Ends,
    shutdown: &mut Shutdown,
) -> Result<Ran, LaunchError> {
    let scenario = out.join("scenario.toml");
    std::fs::write(&scenario, &setup.scenario.text).map_err(io("write the run's scenario"))?;
    let addr_file = out.join("coordinator.addr");
    let _ = std::fs::remove_file(&addr_file);
    let log = flock.logs.join("coordinator.log");
    let mut first =
        vec![scenario.display().to_string(), "--listen".into(), bind.into(), "--addr-file".into(), addr_file.display().to_string()];
    first.extend(o.net.settings.to_args());
    first.extend(coordinator_args(o, out, &flock.secret_file, !o.progress));
    let mut coord = ChildCoordinator::start(&flock, &first, &log)?;
    flock.addr = address(&addr_file, &mut coord).await?;
    flock.spawn_all(setup.scenario.graph.players())?;
    tracing::info!(addr = %flock.addr, coordinator = coord.proc.pid, pids = ?flock.all(), "coordinator process up, players spawned");
    let resume: Vec<String> = ["--resume".to_string(), out.display().to_string()]
        .into_iter()
        .chain(coordinator_args(o, out, &flock.secret_file, !o.progress))
        .collect();
    let status = supervise(&mut flock, &mut ends, coord, &resume, &log, shutdown).await;
    if let Some(signal) = status.as_ref().ok().and_then(std::os::unix::process::ExitStatusExt::signal) {
        // Nobody resumes it: its players would only wait out their grace.
        flock.kill_all();
        return killed(o, setup, out, signal, status?).await;
    }
    // Players exit once the coordinator hangs up; give them a moment, then make sure.
    let deadline = Instant::now() + timeouts::PLAYERS_EXIT;
    while !flock.all().is_empty() {
        match tokio::time::timeout_at(deadline, ends.exits.recv()).await {
            Ok(Some((id, pid, _))) => flock.reaped(id, pid),
            _ => break,
        }
    }
    flock.kill_all();
    Ok(Ran::Child { out: out.to_path_buf(), status: status? })
}

/// The coordinator's process was killed by a signal other than its scheduled kill, so it
/// wrote no summary: what it measured is read back from its record and returned as an
/// incomplete run (which the caller writes). A run whose record says it finished is left as
/// the coordinator left it.
async fn killed(o: &RunOptions, setup: &Setup, out: &Path, signal: i32, status: ExitStatus) -> Result<Ran, LaunchError> {
    let record = match record::read(&out.join("record")) {
        Ok((_, e)) if e.iter().any(|e| matches!(e, Entry::Finished { .. })) => return Ok(Ran::Child { out: out.to_path_buf(), status }),
        Ok(r) => Some(r),
        // Killed before every player registered: nothing was measured yet.
        Err(e) => {
            tracing::warn!("the coordinator's record: {e}");
            None
        }
    };
    let cfg = o.net.coordinator(setup, Vec::new(), out, false);
    let (partial, tick) = crate::net::coordinator::measured(&cfg, record);
    let reason = format!("the coordinator's process was killed (signal {signal}) at tick {tick}");
    Err(super::incomplete(setup, out, reason, partial))
}

/// The launcher's loop with a coordinator process: until it exits other than by its own kill.
async fn supervise(
    flock: &mut Flock,
    ends: &mut Ends,
    first: ChildCoordinator,
    resume: &[String],
    log: &Path,
    shutdown: &mut Shutdown,
) -> Result<std::process::ExitStatus, LaunchError> {
    let (respawn_tx, mut respawn_rx) = mpsc::unbounded_channel::<PlayerId>();
    let mut coord = Some(first);
    let mut restart: Option<Instant> = None;
    loop {
        let restart_at = restart.unwrap_or_else(|| Instant::now() + timeouts::PLAYERS_EXIT * 1000);
        let why: Option<LaunchError> = tokio::select! {
            line = up(&mut coord) => match line {
                Some(Up::Fault(ProcFault::KillCoordinator { restart_after })) => {
                    let c = coord.take().expect("a coordinator sent it");
                    c.proc.signal(Signal::KILL);
                    let st = wait(c).await;
                    tracing::warn!(?restart_after, %st, "fault: coordinator killed; it resumes from its record");
                    restart = Some(Instant::now() + restart_after);
                    None
                }
                Some(Up::Fault(f)) => flock.execute(f, &respawn_tx).err(),
                // Its end closed: it is exiting; its status comes next.
                None => { if let Some(c) = coord.take() { return Ok(wait(c).await) } None }
            },
            _ = tokio::time::sleep_until(restart_at), if restart.is_some() => {
                restart = None;
                coord = Some(ChildCoordinator::start(flock, resume, log)?);
                None
            }
            id = respawn_rx.recv() => id.and_then(|id| flock.restart_due(id).err()),
            r = ends.resumes.recv() => { if let Some((id, pid)) = r { flock.unpause(id, pid) } None }
            Some(()) = ends.floods_done.recv() => { if let Some(c) = coord.as_mut() { c.link.send(&Down::FloodDone).await } None }
            e = ends.exits.recv() => exit_meaning(flock, e),
            stop = shutdown.recv() => Some(LaunchError::Interrupted(stop)),
        };
        if let Some(why) = why {
            tracing::error!("{why}: ending the run");
            match coord.as_mut() {
                // The coordinator writes what it measured, then exits.
                Some(c) => c.link.send(&Down::Abort(why.to_string())).await,
                None => {
                    flock.kill_all();
                    return Err(why);
                }
            }
        }
    }
}

/// The next message from the coordinator, if there is one running.
async fn up(coord: &mut Option<ChildCoordinator>) -> Option<Up> {
    let Some(c) = coord.as_mut() else { return std::future::pending().await };
    loop {
        match c.link.up.next_line().await {
            Ok(Some(l)) => match serde_json::from_str::<Up>(&l) {
                Ok(m) => return Some(m),
                Err(e) => tracing::warn!("coordinator socket: a line that is no message ({e})"),
            },
            _ => return None,
        }
    }
}

async fn wait(mut c: ChildCoordinator) -> std::process::ExitStatus {
    match tokio::time::timeout(timeouts::PLAYERS_EXIT, c.child.wait()).await {
        Ok(Ok(st)) => {
            c.proc.reaped = true;
            st
        }
        _ => {
            c.proc.signal(Signal::KILL);
            c.child.wait().await.unwrap_or_else(|_| std::os::unix::process::ExitStatusExt::from_raw(9))
        }
    }
}
