//! One child process, signalled through a pidfd: a pid may be reused once its process is
//! reaped, a pidfd never names another process, so a late signal can only miss (ESRCH).

use std::os::fd::OwnedFd;

use rustix::process::{kill_process, pidfd_open, pidfd_send_signal, Pid, PidfdFlags, Signal};

#[derive(Debug)]
pub(super) struct Proc {
    pub(super) pid: u32,
    /// None where the kernel has no pidfds (before Linux 5.3): then this child is only ever
    /// signalled before the launcher has seen it exit, which is the best a pid allows.
    pidfd: Option<OwnedFd>,
    /// The launcher saw its exit status: it is reaped, and its pid may already be someone else's.
    pub(super) reaped: bool,
}

impl Proc {
    /// Call before anything can reap the child (right after spawn).
    pub(super) fn new(pid: u32) -> Self {
        let pidfd = Self::pid(pid).and_then(|p| pidfd_open(p, PidfdFlags::empty()).ok());
        Self { pid, pidfd, reaped: false }
    }

    /// A pid the kernel can name (0 is "no pid": a child spawned without one).
    fn pid(pid: u32) -> Option<Pid> {
        i32::try_from(pid).ok().and_then(Pid::from_raw)
    }

    /// Sends `sig`; false when the process is gone.
    pub(super) fn signal(&self, sig: Signal) -> bool {
        if self.reaped {
            return false;
        }
        match (&self.pidfd, Self::pid(self.pid)) {
            (Some(fd), _) => pidfd_send_signal(fd, sig).is_ok(),
            // A child not yet reaped: its pid is still ours.
            (None, Some(pid)) => kill_process(pid, sig).is_ok(),
            (None, None) => false,
        }
    }
}

/// Makes the child die with SIGKILL when the launcher does (PR_SET_PDEATHSIG), so none outlives
/// a killed launcher, and keeps `inherit` open across its exec: the launcher's copy is
/// close-on-exec, so no other child gets it, and the flag is cleared in this child alone.
pub(super) fn die_with_launcher(cmd: &mut tokio::process::Command, inherit: Option<OwnedFd>) {
    // SAFETY: std's pre_exec is unsafe because the closure runs in the forked child, where only
    // async-signal-safe calls are sound; rustix covers the calls but has no hook into std's
    // fork. The closure makes two raw syscalls (fcntl, prctl) through rustix, which neither
    // allocate nor take a lock.
    unsafe {
        cmd.pre_exec(move || {
            if let Some(fd) = &inherit {
                rustix::io::fcntl_setfd(fd, rustix::io::FdFlags::empty())?;
            }
            rustix::process::set_parent_process_death_signal(Some(Signal::KILL))?;
            Ok(())
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reaped_child_is_never_signalled() {
        let mut child = std::process::Command::new("sleep").arg("5").spawn().unwrap();
        let mut p = Proc::new(child.id());
        assert!(p.pidfd.is_some(), "this kernel has pidfds");
        assert!(p.signal(Signal::KILL));
        child.wait().unwrap();
        // The pid is free now; the pidfd still names the dead process and the signal misses.
        assert!(!p.signal(Signal::KILL));
        p.reaped = true;
        assert!(!p.signal(Signal::KILL));
    }
}
