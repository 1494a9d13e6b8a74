//! Waking at an absolute deadline with the OS's own precision. tokio's timer wheel has a 1 ms
//! granularity; a real-time tick at T = 10 ms wall must be released within a fraction of that.
//! [`Deadline`] arms a timerfd on CLOCK_MONOTONIC (the clock `Instant` reads) with an absolute
//! expiry and waits for it through the reactor, so other events are served meanwhile.
//! [`os_floor`] measures the same machine's floor: a thread looping on `clock_nanosleep` with
//! `TIMER_ABSTIME`, nothing else.

use std::io;
use std::os::fd::OwnedFd;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use rustix::thread::{clock_nanosleep_absolute, ClockId};
use rustix::time::{timerfd_create, timerfd_settime, Itimerspec, TimerfdClockId, TimerfdFlags, TimerfdTimerFlags, Timespec};
use tokio::io::unix::AsyncFd;
use tokio::time::Instant;

fn monotonic_now() -> Timespec {
    rustix::time::clock_gettime(ClockId::Monotonic)
}

fn add(ts: Timespec, d: Duration) -> Timespec {
    let nanos = ts.tv_nsec as u64 + d.subsec_nanos() as u64;
    Timespec { tv_sec: ts.tv_sec + d.as_secs() as i64 + (nanos / 1_000_000_000) as i64, tv_nsec: (nanos % 1_000_000_000) as _ }
}

/// `deadline` on CLOCK_MONOTONIC, through the offset to now (both clocks are the same one).
fn absolute(deadline: Instant) -> Timespec {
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
        let fd = timerfd_create(TimerfdClockId::Monotonic, TimerfdFlags::NONBLOCK | TimerfdFlags::CLOEXEC)?;
        // SAFETY: tokio's registration, not a system call rustix could make: it is unsafe because
        // the fd must stay open and the same for the AsyncFd's life. An OwnedFd moved into the
        // AsyncFd is exactly that: nothing else can close it, and it returns the same fd.
        let fd = unsafe { AsyncFd::register_with_interest(fd, tokio::io::Interest::READABLE) }.map_err(|e| e.into_parts().1)?;
        Ok(Self { fd })
    }

    /// Waits until `deadline`. Cancel-safe: a later call re-arms the timer.
    pub async fn sleep_until(&self, deadline: Instant) -> io::Result<()> {
        self.arm(deadline)?;
        self.expired().await
    }

    /// Sets the timer to fire at `deadline`, replacing what it was set to.
    pub fn arm(&self, deadline: Instant) -> io::Result<()> {
        let spec = Itimerspec { it_interval: Timespec { tv_sec: 0, tv_nsec: 0 }, it_value: absolute(deadline) };
        timerfd_settime(self.fd.get_ref(), TimerfdTimerFlags::ABSTIME, &spec)?;
        Ok(())
    }

    /// Waits until the deadline last armed passes. Cancel-safe.
    pub async fn expired(&self) -> io::Result<()> {
        loop {
            let mut guard = self.fd.readable().await?;
            // The expiration count: 8 bytes, read whole or not at all.
            let mut expirations = [0u8; 8];
            match rustix::io::read(self.fd.get_ref(), &mut expirations) {
                Ok(8) => return Ok(()),
                Ok(n) => return Err(io::Error::other(format!("timerfd: read {n} bytes of an 8-byte count"))),
                Err(rustix::io::Errno::AGAIN) => guard.clear_ready(),
                Err(e) => return Err(e.into()),
            }
        }
    }
}

/// The OS floor under a real-time clock: a thread sleeps to absolute deadlines `period` apart
/// with `clock_nanosleep`, until `stop`, and returns how late each wake-up was, in µs.
pub fn os_floor(period: Duration, stop: Arc<AtomicBool>, max: usize) -> std::thread::JoinHandle<crate::report::network::Lateness> {
    std::thread::spawn(move || {
        let start = monotonic_now();
        let mut late = crate::report::network::Lateness::default();
        let mut k = 1u32;
        while !stop.load(Ordering::Relaxed) && late.len() < max as u64 {
            let due = add(start, period * k);
            // An interrupted sleep wakes early, and its lateness (negative) is measured as is.
            let _ = clock_nanosleep_absolute(ClockId::Monotonic, &due);
            let now = monotonic_now();
            // Nanoseconds are a c_long, i64 here but not on every target.
            #[allow(clippy::unnecessary_cast)]
            let us = (now.tv_sec - due.tv_sec) * 1_000_000 + (now.tv_nsec - due.tv_nsec) as i64 / 1000;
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
