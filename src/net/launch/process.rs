//! One child process, signalled through a pidfd: a pid may be reused once its process is
//! reaped, a pidfd never names another process, so a late signal can only miss (ESRCH).

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};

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
        // SAFETY: pidfd_open(2) takes a pid and flags and returns a new fd or -1.
        let fd = unsafe { libc::syscall(libc::SYS_pidfd_open, pid as libc::pid_t, 0) };
        // SAFETY: a non-negative return is a fresh fd that nothing else owns.
        let pidfd = (fd >= 0).then(|| unsafe { OwnedFd::from_raw_fd(fd as i32) });
        Self { pid, pidfd, reaped: false }
    }

    /// Sends `sig`; false when the process is gone.
    pub(super) fn signal(&self, sig: libc::c_int) -> bool {
        if self.reaped {
            return false;
        }
        let r = match &self.pidfd {
            // SAFETY: pidfd_send_signal(2) on our own pidfd, no siginfo, no flags.
            Some(fd) => unsafe { libc::syscall(libc::SYS_pidfd_send_signal, fd.as_raw_fd(), sig, std::ptr::null::<u8>(), 0) },
            // SAFETY: kill(2) on a child not yet reaped, so the pid is still ours.
            None => unsafe { libc::kill(self.pid as libc::pid_t, sig) as libc::c_long },
        };
        r == 0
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
        assert!(p.signal(libc::SIGKILL));
        child.wait().unwrap();
        // The pid is free now; the pidfd still names the dead process and the signal misses.
        assert!(!p.signal(libc::SIGKILL));
        p.reaped = true;
        assert!(!p.signal(libc::SIGKILL));
    }
}
