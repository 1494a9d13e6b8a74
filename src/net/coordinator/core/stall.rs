//! Stalls of the coordinator's own process. The shell wakes the core at least every
//! `timeouts::WATCH` while the clock runs, and the core compares the times of its inputs; a gap of more than `timeouts::COORDINATOR_STALL`
//! between two looks means the process was stopped (SIGSTOP) or starved, and the players were
//! not. The stall is reported as the coordinator's, every bound that counts silence moves on by
//! its length (so no player is blamed for it), and in real time it makes the run late: the
//! players' clocks went on, but the faults, anchors and bounds of that time came late.

use std::time::Duration;

use serde::Serialize;

use super::CoordinatorCore;
use crate::net::timeouts;

/// One stall: when it was seen, and how long the loop did not run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stall {
    /// The clock's tick when the loop ran again.
    pub tick: u64,
    /// Seconds since the run began at which the loop ran again.
    pub at_s: f64,
    pub seconds: f64,
}

/// The last look at the clock, and the stalls seen.
#[derive(Debug, Default)]
pub(super) struct StallWatch {
    last: Option<Duration>,
    /// When the latest stall ended: the bounds count silence from there.
    pub(super) ended: Option<Duration>,
    pub(super) stalls: Vec<Stall>,
}

impl StallWatch {
    /// Looks start at `now` (the clock runs), or stop (None).
    pub(super) fn arm(&mut self, now: Option<Duration>) {
        self.last = now;
    }

    /// The gap since the last look, if it was a stall. A disarmed watch stays disarmed: after
    /// the clock, nothing wakes the core on schedule, and a quiet wait is no stall.
    fn look(&mut self, now: Duration) -> Option<Duration> {
        let last = self.last.as_mut()?;
        let gap = now.saturating_sub(std::mem::replace(last, now));
        (gap > timeouts::COORDINATOR_STALL).then_some(gap)
    }
}

impl CoordinatorCore {
    /// Called on every input: counts only while the clock runs.
    pub(super) fn look_at_clock(&mut self) {
        let now = self.now;
        let Some(gap) = self.stalls.look(now) else { return };
        let stall = Stall { tick: self.next_tick, at_s: self.now_s(), seconds: gap.as_secs_f64() };
        tracing::warn!(tick = stall.tick, seconds = stall.seconds, "the coordinator's process stalled (its monotonic clock jumped)");
        self.stalls.stalls.push(stall);
        self.stalls.ended = Some(now);
        // A player due back was due on a clock that did not run here either.
        for id in self.roster.ids().collect::<Vec<_>>() {
            if let Some((due, _)) = &mut self.roster.slot_mut(id).due_back {
                *due = due.saturating_add(gap);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gap_longer_than_the_bound_is_a_stall_and_a_disarmed_watch_sees_none() {
        let mut w = StallWatch::default();
        let t0 = Duration::from_secs(3);
        assert_eq!(w.look(t0), None, "not armed");
        assert_eq!(w.look(t0 + Duration::from_secs(60)), None, "still not armed");
        let t1 = t0 + Duration::from_millis(1);
        w.arm(Some(t1));
        assert_eq!(w.look(t1 + timeouts::WATCH), None);
        let late = t1 + timeouts::WATCH + timeouts::COORDINATOR_STALL * 2;
        assert_eq!(w.look(late), Some(timeouts::COORDINATOR_STALL * 2));
        w.arm(None);
        assert_eq!(w.look(late + Duration::from_secs(60)), None);
        // Looks after the clock do not arm it again (they did: a long wait for the players'
        // last bytes over a slow channel was then taken for a stall).
        assert_eq!(w.look(late + Duration::from_secs(120)), None);
    }
}
