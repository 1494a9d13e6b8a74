//! The launcher and a coordinator it started as its own child process, over a socket pair the
//! launcher made (inherited by the child, its number in `--launcher-fd`): process faults go up to the launcher, which owns the
//! processes; the ends of garbage floods and requests to abort come down. One JSON line each.

use std::os::fd::{FromRawFd, OwnedFd};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader};
use tokio::net::UnixStream;
use tokio::sync::mpsc;

use super::flock::io;
use super::LaunchError;
use crate::net::coordinator::ProcFault;

#[derive(Debug, Serialize, Deserialize)]
pub(super) enum Up {
    Fault(ProcFault),
}

#[derive(Debug, Serialize, Deserialize)]
pub(super) enum Down {
    FloodDone,
    Abort(String),
}

/// The coordinator's end: where its process faults go, its count of floods still running,
/// and the launcher's aborts.
pub(super) struct LauncherSide {
    pub(super) faults: mpsc::UnboundedSender<ProcFault>,
    pub(super) floods: Arc<AtomicUsize>,
    pub(super) abort: mpsc::UnboundedReceiver<String>,
}

fn stream(fd: OwnedFd) -> Result<UnixStream, LaunchError> {
    let s = std::os::unix::net::UnixStream::from(fd);
    s.set_nonblocking(true).map_err(io("launcher socket"))?;
    UnixStream::from_std(s).map_err(io("launcher socket"))
}

/// The inherited descriptor `fd`, checked to be an open socket other than the standard streams
/// (the number comes from argv).
fn inherited(fd: i32) -> Result<OwnedFd, LaunchError> {
    let link = std::fs::read_link(format!("/proc/self/fd/{fd}")).ok();
    let socket = link.as_ref().is_some_and(|l| l.to_string_lossy().starts_with("socket:"));
    if fd <= 2 || !socket {
        return Err(LaunchError::Usage(format!("--launcher-fd {fd}: not an inherited socket (it is for `qnash run` alone)")));
    }
    // SAFETY: adopting a descriptor inherited by number is what from_raw_fd is for, and no safe
    // API (rustix's included) can vouch for a number from argv. It was just seen open and a
    // socket, and the launcher passed it to this process alone; it is adopted once, here.
    Ok(unsafe { OwnedFd::from_raw_fd(fd) })
}

/// In the child coordinator: its end of the pair, at `fd`.
pub(super) fn coordinator_end(fd: i32) -> Result<LauncherSide, LaunchError> {
    let s = stream(inherited(fd)?)?;
    let (r, mut w) = s.into_split();
    let (faults, mut rx) = mpsc::unbounded_channel::<ProcFault>();
    let (abort_tx, abort) = mpsc::unbounded_channel();
    let floods = Arc::new(AtomicUsize::new(0));
    tokio::spawn(async move {
        while let Some(f) = rx.recv().await {
            let line = serde_json::to_string(&Up::Fault(f)).expect("faults serialise") + "\n";
            if w.write_all(line.as_bytes()).await.is_err() {
                return;
            }
        }
    });
    let counted = floods.clone();
    tokio::spawn(async move {
        let mut lines = BufReader::new(r).lines();
        loop {
            match lines.next_line().await {
                Ok(Some(l)) => match serde_json::from_str::<Down>(&l) {
                    Ok(Down::FloodDone) => {
                        let _ = counted.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1));
                    }
                    Ok(Down::Abort(why)) => {
                        let _ = abort_tx.send(why);
                    }
                    Err(e) => tracing::warn!("launcher socket: a line that is no message ({e})"),
                },
                _ => {
                    let _ = abort_tx.send("the launcher is gone".into());
                    return;
                }
            }
        }
    });
    Ok(LauncherSide { faults, floods, abort })
}

/// In the launcher: its end of one child coordinator's pair.
pub(super) struct CoordinatorLink {
    pub(super) up: tokio::io::Lines<BufReader<tokio::net::unix::OwnedReadHalf>>,
    down: tokio::net::unix::OwnedWriteHalf,
}

impl CoordinatorLink {
    pub(super) fn new(fd: OwnedFd) -> Result<Self, LaunchError> {
        let (r, down) = stream(fd)?.into_split();
        Ok(Self { up: BufReader::new(r).lines(), down })
    }

    pub(super) async fn send(&mut self, m: &Down) {
        let line = serde_json::to_string(m).expect("messages serialise") + "\n";
        let _ = self.down.write_all(line.as_bytes()).await;
    }
}

/// A socket pair: (the launcher's end, the child's end), both close-on-exec.
pub(super) fn pair() -> Result<(OwnedFd, OwnedFd), LaunchError> {
    let (a, b) = std::os::unix::net::UnixStream::pair().map_err(io("socket pair"))?;
    Ok((a.into(), b.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_launcher_fd_that_is_no_inherited_socket_is_refused_by_number() {
        let file = std::fs::File::open("/proc/self/status").unwrap();
        let file_fd = std::os::fd::AsRawFd::as_raw_fd(&file);
        for fd in [0, 2, file_fd, 1 << 20] {
            let e = inherited(fd).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(e.contains(&format!("--launcher-fd {fd}")), "{fd}: {e}");
        }
    }
}
