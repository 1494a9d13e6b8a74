//! The launcher's loop: runs the coordinator while carrying out process faults and watching the
//! children. A child that dies unexpectedly, or a stop from outside, asks the coordinator to end the run,
//! which then hands back what it measured; at the end every child has exited or is killed.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;

use super::flock::{Exit, Flock};
use super::{LaunchError, Shutdown};
use crate::core::id::PlayerId;
use crate::net::coordinator::{Aborted, CoordError, NetRun, Partial, ProcFault};
use crate::net::timeouts;

/// The launcher's inputs besides the coordinator, and its way to stop it.
pub(super) struct Ends {
    pub(super) proc_rx: mpsc::UnboundedReceiver<ProcFault>,
    pub(super) exits: mpsc::UnboundedReceiver<Exit>,
    pub(super) resumes: mpsc::UnboundedReceiver<(PlayerId, u32)>,
    pub(super) floods_done: mpsc::UnboundedReceiver<()>,
    pub(super) abort: mpsc::UnboundedSender<String>,
    /// The coordinator's count of garbage floods still running (it counts them up).
    pub(super) pending: Arc<AtomicUsize>,
}

/// A run that ended early, with what it measured.
pub(super) struct Failed {
    pub(super) reason: String,
    pub(super) partial: Box<Partial>,
}

/// What a child's exit means: expected (a kill fault, a clean finish) or the reason to end the
/// run. Shared with the launcher of a coordinator in its own process.
pub(super) fn exit_meaning(flock: &mut Flock, e: Option<Exit>) -> Option<LaunchError> {
    unexpected_exit(flock, e)
}

pub(super) async fn supervise(
    coordinated: impl std::future::Future<Output = Result<NetRun, Box<Aborted>>>,
    flock: &mut Flock,
    mut ends: Ends,
    shutdown: &mut Shutdown,
) -> Result<NetRun, Failed> {
    let (respawn_tx, mut respawn_rx) = mpsc::unbounded_channel::<PlayerId>();
    tokio::pin!(coordinated);
    // Why the launcher asked the coordinator to stop, if it did.
    let mut asked: Option<LaunchError> = None;
    let result = loop {
        let why = tokio::select! {
            r = &mut coordinated => break r,
            f = ends.proc_rx.recv() => match f {
                Some(f) => flock.execute(f, &respawn_tx).err(),
                None => None,
            },
            id = respawn_rx.recv() => id.and_then(|id| flock.restart_due(id).err()),
            r = ends.resumes.recv() => { if let Some((id, pid)) = r { flock.unpause(id, pid) } None }
            Some(()) = ends.floods_done.recv() => {
                let _ = ends.pending.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1));
                None
            }
            e = ends.exits.recv() => unexpected_exit(flock, e),
            stop = shutdown.recv() => Some(LaunchError::Interrupted(stop)),
        };
        if let Some(why) = why {
            if asked.is_none() {
                tracing::error!("{why}: ending the run");
                let _ = ends.abort.send(why.to_string());
                asked = Some(why);
            }
        }
    };
    let result = match result {
        Ok(net) => Ok(net),
        Err(a) => {
            let Aborted { error, partial } = *a;
            let reason = match (asked, error) {
                (Some(why), _) => why.to_string(),
                (None, CoordError::PlayerLost { id, tick, reason }) => {
                    exit_status(flock, &mut ends.exits, id, tick, reason).await.to_string()
                }
                (None, e) => e.to_string(),
            };
            Err(Failed { reason, partial: Box::new(partial) })
        }
    };
    if result.is_err() {
        flock.kill_all();
        return result;
    }
    // Players exit once the coordinator hangs up; give them a moment, then make sure.
    let deadline = tokio::time::Instant::now() + timeouts::PLAYERS_EXIT;
    while !flock.all().is_empty() {
        match tokio::time::timeout_at(deadline, ends.exits.recv()).await {
            Ok(Some((id, pid, _))) => flock.reaped(id, pid),
            _ => break,
        }
    }
    flock.kill_all();
    result
}

/// A child's exit: expected (a kill fault, a clean finish) or the reason to end the run.
fn unexpected_exit(flock: &mut Flock, e: Option<Exit>) -> Option<LaunchError> {
    let (id, pid, st) = e?;
    flock.reaped(id, pid);
    if flock.expected.remove(&pid) {
        return None;
    }
    match st {
        Ok(st) if !st.success() => Some(LaunchError::PlayerDied { id, pid, status: st.to_string() }),
        Err(err) => Some(LaunchError::PlayerDied { id, pid, status: err.to_string() }),
        // A clean exit is a player that already sent its final report.
        Ok(_) => None,
    }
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
