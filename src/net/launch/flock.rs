//! The player processes of one `qnash run`: spawning them (each with PR_SET_PDEATHSIG), knowing
//! their pids, and carrying out the process faults (kill and restart, pause, garbage floods,
//! kernel-level cuts between namespaces).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;

use super::LaunchError;
use crate::core::id::PlayerId;
use crate::net::coordinator::ProcFault;
use crate::net::netns::Netns;

/// A child's exit: (player, pid, status).
pub(super) type Exit = (PlayerId, u32, std::io::Result<ExitStatus>);

pub(super) fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> LaunchError {
    let what = what.into();
    move |source| LaunchError::Io { what, source }
}

pub(super) fn kill_all(pids: &[u32]) {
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
    id: PlayerId,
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

/// The children of one run, by player id, and the exits faults caused on purpose.
pub(super) struct Flock {
    pub(super) exe: PathBuf,
    pub(super) addr: String,
    pub(super) secret_file: PathBuf,
    pub(super) logs: PathBuf,
    pub(super) pids: HashMap<PlayerId, u32>,
    pub(super) expected: HashSet<u32>,
    pub(super) exit_tx: mpsc::UnboundedSender<Exit>,
    pub(super) floods: Arc<AtomicUsize>,
    pub(super) netns: Option<Arc<Netns>>,
    pub(super) checkpoint: Option<PathBuf>,
}

impl Flock {
    fn place(&self, id: PlayerId) -> Place {
        let checkpoint = self.checkpoint.clone();
        match &self.netns {
            Some(ns) => Place { netns: Some(ns.name(id)), listen: format!("{}:0", ns.player_ip(id)), checkpoint },
            None => Place { netns: None, listen: "127.0.0.1:0".into(), checkpoint },
        }
    }

    pub(super) fn spawn(&mut self, id: PlayerId) -> Result<(), LaunchError> {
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

    fn signal(&self, id: PlayerId, sig: libc::c_int) -> Option<u32> {
        let pid = *self.pids.get(&id)?;
        // SAFETY: kill(2) on a child we spawned and still track.
        unsafe {
            libc::kill(pid as libc::pid_t, sig);
        }
        Some(pid)
    }

    pub(super) fn all(&self) -> Vec<u32> {
        self.pids.values().copied().collect()
    }

    /// Carries out a process fault; a kill schedules its restart on `respawn`.
    pub(super) fn execute(&mut self, f: ProcFault, respawn: &mpsc::UnboundedSender<PlayerId>) -> Result<(), LaunchError> {
        match f {
            ProcFault::Kill { id, restart_after } => {
                if let Some(pid) = self.signal(id, libc::SIGKILL) {
                    self.expected.insert(pid);
                    tracing::info!(%id, pid, ?restart_after, "fault: SIGKILL, restart scheduled");
                }
                let tx = respawn.clone();
                tokio::spawn(async move {
                    tokio::time::sleep(restart_after).await;
                    let _ = tx.send(id);
                });
            }
            ProcFault::Pause { id, lasting } => {
                if let Some(pid) = self.signal(id, libc::SIGSTOP) {
                    tracing::info!(%id, pid, ?lasting, "fault: SIGSTOP");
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
                floods.fetch_add(1, Ordering::SeqCst);
                tokio::spawn(async move {
                    let made = crate::net::garbage::flood(addr, digest, id, neighbour, connections, seed).await;
                    tracing::info!(%id, made, "garbage flood done");
                    floods.fetch_sub(1, Ordering::SeqCst);
                });
            }
            ProcFault::OsCut { i, j, lasting } => {
                let Some(ns) = self.netns.clone() else {
                    return Err(LaunchError::Usage(format!("os-partition of [{i}, {j}] needs the players in network namespaces")));
                };
                ns.cut(i, j).map_err(|e| LaunchError::Usage(e.to_string()))?;
                tracing::info!(%i, %j, ?lasting, "fault: nft drop rule between the players' namespaces");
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
