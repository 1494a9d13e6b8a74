//! File descriptors: what a run's processes need, and the soft `RLIMIT_NOFILE` raised to it. A
//! process that runs out mid-run cannot accept a restarted player or spawn one, so the launcher
//! raises its limit before it starts anything (children inherit it), or refuses up front and
//! names the limit.

use rustix::process::{getrlimit, setrlimit, Resource, Rlimit};
use thiserror::Error;

use super::transport::UNAUTHENTICATED_SLOTS;

/// Descriptors a process holds whatever the run: the runtime's epoll and wakers, timers,
/// signal pipes, log files, standard streams, and room for the kernel's and libraries' own.
const BASE: u64 = 64;

#[derive(Debug, Error, Clone, PartialEq, Eq)]
#[error(
    "this run needs {need} file descriptors per process ({what}), but RLIMIT_NOFILE's hard limit is {hard}: \
     raise it (ulimit -Hn, /etc/security/limits.conf or systemd's LimitNOFILE) or run fewer players"
)]
pub struct FdLimitError {
    pub need: u64,
    pub hard: u64,
    pub what: String,
}

/// The launcher and coordinator of `players` players: each player's control connection, the
/// child's pidfds and a restart's pipes, the port's unauthenticated slots, and a garbage flood's
/// connections (32 at a time).
pub fn coordinator_need(players: usize) -> u64 {
    BASE + UNAUTHENTICATED_SLOTS as u64 + 32 + 4 * players as u64
}

/// A player with `degree` links: each link's connection and a redial in progress, the
/// coordinator's connection, and the port's unauthenticated slots.
pub fn player_need(degree: usize) -> u64 {
    BASE + UNAUTHENTICATED_SLOTS as u64 + 1 + 2 * degree as u64
}

/// (soft, hard) RLIMIT_NOFILE of this process; unlimited is u64::MAX.
fn current() -> (u64, u64) {
    let r = getrlimit(Resource::Nofile);
    (r.current.unwrap_or(u64::MAX), r.maximum.unwrap_or(u64::MAX))
}

/// What to set the soft limit to for `need`: None when it is already enough, an error when
/// even the hard limit is not.
pub fn plan(need: u64, soft: u64, hard: u64, what: &str) -> Result<Option<u64>, FdLimitError> {
    if soft >= need {
        Ok(None)
    } else if hard >= need {
        Ok(Some(need))
    } else {
        Err(FdLimitError { need, hard, what: what.to_string() })
    }
}

/// Raises this process's soft RLIMIT_NOFILE to `need` (children inherit it), or says why not.
pub fn ensure(need: u64, what: &str) -> Result<(), FdLimitError> {
    let (soft, hard) = current();
    let Some(to) = plan(need, soft, hard, what)? else { return Ok(()) };
    let limit = Rlimit { current: Some(to), maximum: (hard != u64::MAX).then_some(hard) };
    // Raising the soft limit up to the hard one needs no privilege.
    if let Err(e) = setrlimit(Resource::Nofile, limit) {
        return Err(FdLimitError { need, hard: soft, what: format!("{what}; setrlimit failed: {e}") });
    }
    tracing::info!(from = soft, to, "raised the soft RLIMIT_NOFILE");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_soft_limit_is_raised_within_the_hard_one_or_the_run_is_refused() {
        let need = coordinator_need(5).max(player_need(2));
        assert_eq!(plan(need, 1 << 20, 1 << 20, "x"), Ok(None));
        assert_eq!(plan(need, 64, 1 << 20, "x"), Ok(Some(need)));
        let e = plan(need, 64, 100, "5 players").unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("RLIMIT_NOFILE") && msg.contains(&need.to_string()) && msg.contains("100"), "{msg}");
        assert!(coordinator_need(1000) > coordinator_need(5) && player_need(999) > player_need(2));
    }
}
