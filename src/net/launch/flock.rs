//! The player processes of one `qnash run`: spawning them (each with PR_SET_PDEATHSIG), knowing
//! their pids, and carrying out the process faults (kill and restart, pause, garbage floods,
//! kernel-level cuts between namespaces).

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::Arc;
use std::time::Duration;

use rustix::process::Signal;
use tokio::sync::mpsc;

use super::process::Proc;
use super::LaunchError;
use crate::core::id::PlayerId;
use crate::net::checkpoint;
use crate::net::coordinator::ProcFault;
use crate::net::netns::Netns;
use crate::scenario::faults::CheckpointDamage;

/// A child's exit: (player, pid, status).
pub(super) type Exit = (PlayerId, u32, std::io::Result<ExitStatus>);

pub(super) fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> LaunchError {
    let what = what.into();
    move |source| LaunchError::Io { what, source }
}

/// Where a player runs: on loopback, or inside its network namespace at its own address.
#[derive(Clone)]
struct Place {
    netns: Option<String>,
    listen: String,
    checkpoint: Option<PathBuf>,
    coordinator_grace: std::time::Duration,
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
        .args(["--coordinator-grace", &format!("{:?}", place.coordinator_grace.as_secs_f64())])
        .env("QNASH_SECRET_FILE", secret_file)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(stderr)
        .kill_on_drop(true);
    super::process::die_with_launcher(&mut cmd, None);
    cmd.spawn().map_err(io(format!("spawn player {id}")))
}

/// The children of one run, by player id, and the exits faults caused on purpose.
pub(super) struct Flock {
    pub(super) exe: PathBuf,
    pub(super) addr: String,
    pub(super) secret_file: PathBuf,
    pub(super) logs: PathBuf,
    pub(super) procs: HashMap<PlayerId, Proc>,
    pub(super) expected: HashSet<u32>,
    /// Killed players not yet restarted, with when their restart is due: a kill while down
    /// moves the restart later, never spawns a second process.
    pub(super) down: HashMap<PlayerId, tokio::time::Instant>,
    /// Killed players whose checkpoint is to be damaged before their restart.
    pub(super) damage: HashMap<PlayerId, CheckpointDamage>,
    pub(super) exit_tx: mpsc::UnboundedSender<Exit>,
    /// One message per garbage flood that finished (the coordinator counts them down).
    pub(super) flood_done: mpsc::UnboundedSender<()>,
    pub(super) netns: Option<Arc<Netns>>,
    pub(super) checkpoint: Option<PathBuf>,
    /// How long players keep their state for a coordinator that died: long enough for the
    /// longest scheduled coordinator kill.
    pub(super) coordinator_grace: std::time::Duration,
    /// Pauses that are over: (player, pid) to SIGCONT, through its pidfd, from the launcher loop.
    pub(super) resume: mpsc::UnboundedSender<(PlayerId, u32)>,
}

impl Flock {
    fn place(&self, id: PlayerId) -> Place {
        let (checkpoint, coordinator_grace) = (self.checkpoint.clone(), self.coordinator_grace);
        match &self.netns {
            Some(ns) => Place { netns: Some(ns.name(id)), listen: format!("{}:0", ns.player_ip(id)), checkpoint, coordinator_grace },
            None => Place { netns: None, listen: "127.0.0.1:0".into(), checkpoint, coordinator_grace },
        }
    }

    pub(super) fn spawn(&mut self, id: PlayerId) -> Result<(), LaunchError> {
        let mut child = spawn_player(&self.exe, id, &self.addr, &self.secret_file, &self.logs, &self.place(id))?;
        let pid = child.id().unwrap_or(0);
        self.procs.insert(id, Proc::new(pid));
        let tx = self.exit_tx.clone();
        tokio::spawn(async move {
            let st = child.wait().await;
            let _ = tx.send((id, pid, st));
        });
        Ok(())
    }

    /// Every player's first process; on a failure the ones started are killed.
    pub(super) fn spawn_all(&mut self, players: usize) -> Result<(), LaunchError> {
        for id in PlayerId::all(players) {
            if let Err(e) = self.spawn(id) {
                self.kill_all();
                return Err(e);
            }
        }
        Ok(())
    }

    /// The launcher saw `pid` exit: it is never signalled again.
    pub(super) fn reaped(&mut self, id: PlayerId, pid: u32) {
        if let Some(p) = self.procs.get_mut(&id).filter(|p| p.pid == pid) {
            p.reaped = true;
        }
    }

    /// The running process of `id`, if it has one.
    fn running(&self, id: PlayerId) -> Option<&Proc> {
        self.procs.get(&id).filter(|p| !p.reaped && !self.down.contains_key(&id))
    }

    /// The restart of `id` is due (its latest kill's delay has passed): spawn it.
    pub(super) fn restart_due(&mut self, id: PlayerId) -> Result<(), LaunchError> {
        match self.down.get(&id) {
            Some(&at) if at <= tokio::time::Instant::now() => {
                self.down.remove(&id);
                self.damage_checkpoint(id);
                tracing::info!(%id, "fault: restarting player");
                self.spawn(id)
            }
            // A later kill moved the restart; its own timer will come.
            _ => Ok(()),
        }
    }

    /// Pids not yet seen exiting.
    pub(super) fn all(&self) -> Vec<u32> {
        self.procs.values().filter(|p| !p.reaped).map(|p| p.pid).collect()
    }

    pub(super) fn kill_all(&self) {
        for p in self.procs.values() {
            p.signal(Signal::KILL);
        }
    }

    /// A kill fault's damage to the player's checkpoint, done while no process of it runs (its
    /// killed process is long dead, the next not started).
    fn damage_checkpoint(&mut self, id: PlayerId) {
        let Some(how) = self.damage.remove(&id) else { return };
        let Some(dir) = &self.checkpoint else {
            return tracing::warn!(%id, damage = how.name(), "fault: no checkpoints kept, nothing to damage");
        };
        let path = checkpoint::path(dir, id);
        let damaged = std::fs::read(&path)
            .map_err(|e| e.to_string())
            .and_then(|b| checkpoint::damage(b, how).map_err(|e| e.to_string()))
            .and_then(|b| std::fs::write(&path, b).map_err(|e| e.to_string()));
        match damaged {
            Ok(()) => tracing::info!(%id, damage = how.name(), "fault: checkpoint damaged before the restart"),
            Err(e) => tracing::warn!(%id, damage = how.name(), "fault: checkpoint {} could not be damaged: {e}", path.display()),
        }
    }

    fn kill(&mut self, id: PlayerId, restart_after: Duration, damage: Option<CheckpointDamage>, respawn: &mpsc::UnboundedSender<PlayerId>) {
        if let Some(how) = damage {
            self.damage.insert(id, how);
        }
        let due = tokio::time::Instant::now() + restart_after;
        if let Some(pid) = self.running(id).map(|p| p.pid) {
            self.procs[&id].signal(Signal::KILL);
            self.expected.insert(pid);
            tracing::info!(%id, pid, ?restart_after, "fault: SIGKILL, restart scheduled");
            self.down.insert(id, due);
        } else {
            let at = self.down.entry(id).or_insert(due);
            *at = (*at).max(due);
            tracing::warn!(%id, ?restart_after, "fault: kill of a player that is already down: coalesced, restart moved");
        }
        let tx = respawn.clone();
        tokio::spawn(async move {
            tokio::time::sleep_until(due).await;
            let _ = tx.send(id);
        });
    }

    /// A pause is over: continue that same process, if it still runs.
    pub(super) fn unpause(&self, id: PlayerId, pid: u32) {
        if let Some(p) = self.procs.get(&id).filter(|p| p.pid == pid) {
            p.signal(Signal::CONT);
        }
    }

    /// Carries out a process fault; a kill schedules its restart on `respawn`.
    pub(super) fn execute(&mut self, f: ProcFault, respawn: &mpsc::UnboundedSender<PlayerId>) -> Result<(), LaunchError> {
        match f {
            ProcFault::Kill { id, restart_after, damage } => self.kill(id, restart_after, damage, respawn),
            // The launcher of a coordinator in its own process carries this one out.
            ProcFault::KillCoordinator { .. } => {
                return Err(LaunchError::Usage("a coordinator kill needs the coordinator in its own process".into()))
            }
            ProcFault::Pause { id, lasting } => {
                let Some(p) = self.running(id) else {
                    tracing::warn!(%id, "fault: pause of a player that is down: nothing to pause");
                    return Ok(());
                };
                p.signal(Signal::STOP);
                tracing::info!(%id, pid = p.pid, ?lasting, "fault: SIGSTOP");
                let resume = self.resume.clone();
                let pid = p.pid;
                tokio::spawn(async move {
                    tokio::time::sleep(lasting).await;
                    let _ = resume.send((id, pid));
                });
            }
            ProcFault::Garbage { id, addr, digest, connections, seed, neighbour } => {
                let done = self.flood_done.clone();
                tokio::spawn(async move {
                    let made = crate::net::garbage::flood(addr, digest, id, neighbour, connections, seed).await;
                    tracing::info!(%id, made, "garbage flood done");
                    let _ = done.send(());
                });
            }
            ProcFault::OsCut { i, j, lasting } => {
                let Some(ns) = self.netns.clone() else {
                    return Err(LaunchError::Usage(format!("os-partition of [{i}, {j}] needs the players in network namespaces")));
                };
                let cut = ns.cut(i, j).map_err(|e| LaunchError::Usage(e.to_string()))?;
                tracing::info!(%i, %j, ?lasting, "fault: nft drop rule between the players' namespaces");
                tokio::spawn(async move {
                    tokio::time::sleep(lasting).await;
                    let r = tokio::task::spawn_blocking(move || ns.repair(&cut)).await;
                    if let Ok(Err(e)) = r {
                        tracing::error!("os-partition repair: {e}");
                    }
                });
            }
        }
        Ok(())
    }
}
