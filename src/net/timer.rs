//! Waking at an absolute deadline with the OS's own precision. tokio's timer wheel has a 1 ms
//! granularity; a real-time tick at T = 10 ms wall must be released within a fraction of that.
//! [`Deadline`] arms a timerfd on CLOCK_MONOTONIC (the clock `Instant` reads) with an absolute
//! expiry and waits for it through the reactor, so other events are served meanwhile.
//! [`os_floor`] measures the same machine's floor: a thread looping on `clock_nanosleep` with
//! `TIMER_ABSTIME`, nothing else.

use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::io::unix::AsyncFd;
use tokio::time::Instant;

fn monotonic_now() -> libc::timespec {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec into the live struct.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts
}

fn add(ts: libc::timespec, d: Duration) -> libc::timespec {
    let nanos = ts.tv_nsec as u64 + d.subsec_nanos() as u64;
    libc::timespec {
        tv_sec: ts.tv_sec + d.as_secs() as libc::time_t + (nanos / 1_000_000_000) as libc::time_t,
        tv_nsec: (nanos % 1_000_000_000) as _,
    }
}

/// `deadline` on CLOCK_MONOTONIC, through the offset to now (both clocks are the same one).
fn absolute(deadline: Instant) -> libc::timespec {
    let (now, ts) = (Instant::now(), monotonic_now());
    // A deadline already past fires at once; zero would disarm the timer, so one nanosecond.
    add(ts, deadline.saturating_duration_since(now).max(Duration::from_nanos(1)))
}

/// A timerfd armed with absolute deadlines.
pub struct Deadline {
    fd: AsyncFd<OwnedFd>,
}

impl Deadline {
    pub fn new() -> io::Result<Self> {
        // SAFETY: timerfd_create has no preconditions; a non-negative result is a new fd we own.
        let raw = unsafe { libc::timerfd_create(libc::CLOCK_MONOTONIC, libc::TFD_NONBLOCK | libc::TFD_CLOEXEC) };
        if raw < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `raw` is a valid fd nobody else owns; the OwnedFd keeps it open, and returns
        // the same fd, for as long as the AsyncFd that owns it lives.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let fd = unsafe { AsyncFd::register_with_interest(fd, tokio::io::Interest::READABLE) }.map_err(|e| e.into_parts().1)?;
        Ok(Self { fd })
    }

    /// Waits until `deadline`. Cancel-safe: a later call re-arms the timer.
    pub async fn sleep_until(&self, deadline: Instant) -> io::Result<()> {
        let spec = libc::itimerspec { it_interval: libc::timespec { tv_sec: 0, tv_nsec: 0 }, it_value: absolute(deadline) };
        // SAFETY: the fd is a timerfd we own; settime reads one itimerspec.
        let rc = unsafe { libc::timerfd_settime(self.fd.as_raw_fd(), libc::TFD_TIMER_ABSTIME, &spec, std::ptr::null_mut()) };
        if rc < 0 {
            return Err(io::Error::last_os_error());
        }
        loop {
            let mut guard = self.fd.readable().await?;
            let mut expirations = [0u8; 8];
            // SAFETY: reading 8 bytes (the expiration count) into a live buffer.
            let n = unsafe { libc::read(self.fd.as_raw_fd(), expirations.as_mut_ptr() as *mut libc::c_void, 8) };
            if n == 8 {
                return Ok(());
            }
            let e = io::Error::last_os_error();
            if e.kind() != io::ErrorKind::WouldBlock {
                return Err(e);
            }
            guard.clear_ready();
        }
    }
}

/// The OS floor under a real-time clock: a thread sleeps to absolute deadlines `period` apart
/// with `clock_nanosleep`, until `stop`, and returns how late each wake-up was, in µs.
pub fn os_floor(period: Duration, stop: Arc<AtomicBool>, max: usize) -> std::thread::JoinHandle<Vec<i64>> {
    std::thread::spawn(move || {
        let start = monotonic_now();
        let mut late = Vec::new();
        let mut k = 1u32;
        while !stop.load(Ordering::Relaxed) && late.len() < max {
            let due = add(start, period * k);
            // SAFETY: clock_nanosleep reads the deadline; no remainder is asked for with TIMER_ABSTIME.
            unsafe { libc::clock_nanosleep(libc::CLOCK_MONOTONIC, libc::TIMER_ABSTIME, &due, std::ptr::null_mut()) };
            let now = monotonic_now();
            // time_t and c_long are i64 here, not everywhere.
            #[allow(clippy::unnecessary_cast)]
            let us = (now.tv_sec - due.tv_sec) as i64 * 1_000_000 + (now.tv_nsec - due.tv_nsec) as i64 / 1000;
            late.push(us);
            k += 1;
        }
        late
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_deadline_is_never_early_and_a_past_one_fires_at_once() {
        let d = Deadline::new().unwrap();
        let due = Instant::now() + Duration::from_millis(3);
        d.sleep_until(due).await.unwrap();
        assert!(Instant::now() >= due);
        let past = Instant::now() - Duration::from_millis(5);
        tokio::time::timeout(Duration::from_secs(1), d.sleep_until(past)).await.unwrap().unwrap();
    }
}
