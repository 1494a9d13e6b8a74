//! Real time on the player's own clock. The coordinator anchors it (`ToPlayer::Clock`: tick k is
//! due so long after the message left), and from there ticks fall a wall period apart on this
//! process's monotonic clock, with no message per tick, up to a tick the coordinator must reach
//! first (a fault's, a --max-lag hold, the run's end). No clock is shared across hosts: an
//! anchor is taken on arrival, so it is late by the message's one-way delay (a process that was
//! not scheduled reads it late). Within an epoch the player keeps the earliest schedule its
//! anchors imply, and follows a later one only by `DRIFT` of the time since the last: the
//! coordinator anchors every `timeouts::WATCH` while its clock runs ahead, so delay never moves the clock and drift never
//! adds up.

use std::time::Duration;

use tokio::time::Instant;

/// How fast a later anchor may move the clock: 1 in 5000 (200 ppm), past two crystals' drift.
const DRIFT: u32 = 5000;

#[derive(Debug)]
pub(super) struct OwnClock {
    /// Tick `.0` is due at `.1`; None until the coordinator starts the clock.
    anchor: Option<(u64, Instant)>,
    /// The epoch of the anchor, and when it was last set (None: the next anchor is taken as is).
    epoch: Option<(u32, Instant)>,
    /// No tick from this one on runs until the clock is anchored again: the next fault's tick,
    /// a --max-lag hold, the run's end, or 0 with no coordinator to anchor it.
    held_from: Option<u64>,
    wall: Duration,
    /// The coordinator's clock passed the run's end (its Finish): every tick of the run is due,
    /// as every tick message was before a Finish on the same connection.
    over: bool,
    /// Held for want of a coordinator: the first tick after the next anchor skips to the
    /// clock's, as a restarted process does (the ticks missed are not integrated late).
    skip: bool,
}

impl OwnClock {
    pub(super) fn new(wall_period_s: f64) -> Self {
        // The period comes from the coordinator's parameters: never trust it to fit a Duration.
        let wall = Duration::try_from_secs_f64(wall_period_s).unwrap_or(Duration::MAX);
        Self { anchor: None, epoch: None, held_from: None, wall, over: false, skip: false }
    }

    /// `ToPlayer::Clock { k, due_in, until, epoch }`, received `now`.
    pub(super) fn set(&mut self, k: u64, due_in: Duration, until: u64, epoch: u32, now: Instant) {
        let implied = now.checked_add(due_in).unwrap_or(now);
        let due = match (self.epoch, self.due(k)) {
            (Some((e, last)), Some(current)) if e == epoch && implied > current => {
                // Later than the schedule kept: delay, or drift, which is slow.
                let slew = now.saturating_duration_since(last) / DRIFT;
                current.checked_add(slew.min(implied - current)).unwrap_or(current)
            }
            _ => implied,
        };
        self.anchor = Some((k, due));
        self.epoch = Some((epoch, now));
        self.held_from = Some(until);
    }

    /// The coordinator's Finish: an anchor that came late (a paused process reads its messages
    /// late) may have this clock behind the coordinator's, but the run is over.
    pub(super) fn end(&mut self) {
        self.over = true;
    }

    /// The coordinator is gone: nothing runs until one anchors the clock again.
    pub(super) fn hold(&mut self) {
        self.held_from = Some(0);
        self.epoch = None;
        self.skip = true;
    }

    /// Whether the next tick skips to the clock's (once).
    pub(super) fn take_skip(&mut self) -> bool {
        std::mem::take(&mut self.skip)
    }

    /// When tick `k` is due (None: not on any clock yet). A tick before the anchor was due a
    /// whole number of periods before it.
    pub(super) fn due(&self, k: u64) -> Option<Instant> {
        let (k0, at) = self.anchor?;
        let periods = |n: u64| self.wall.checked_mul(u32::try_from(n).ok()?);
        if k >= k0 {
            at.checked_add(periods(k - k0)?)
        } else {
            Some(periods(k0 - k).and_then(|d| at.checked_sub(d)).unwrap_or(at))
        }
    }

    /// The latest tick due by `now`, below `ticks`, if any. An anchor names a tick to come,
    /// so the ticks before it may be due already.
    pub(super) fn latest_due(&self, now: Instant, ticks: u64) -> Option<u64> {
        let (k0, at) = self.anchor?;
        if self.over {
            return ticks.checked_sub(1);
        }
        let wall = self.wall.as_nanos();
        let mut k = match now.checked_duration_since(at) {
            Some(since) => k0.saturating_add(since.as_nanos().checked_div(wall).map_or(u64::MAX, |n| n.min(u64::MAX as u128) as u64)),
            None => {
                let before = at.duration_since(now).as_nanos();
                let back = if wall == 0 { u64::MAX } else { before.div_ceil(wall).min(u64::MAX as u128) as u64 };
                k0.checked_sub(back)?
            }
        };
        k = k.min(ticks.checked_sub(1)?);
        if let Some(h) = self.held_from {
            k = k.min(h.checked_sub(1)?);
        }
        Some(k)
    }

    /// When the player should next look at its clock for tick `next` (None: not before the
    /// clock is anchored again).
    pub(super) fn next_wake(&self, next: u64, ticks: u64) -> Option<Instant> {
        if next >= ticks || self.over || self.held_from.is_some_and(|h| next >= h) {
            return None;
        }
        self.due(next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn ticks_fall_a_period_apart_from_the_anchor_and_a_hold_stops_them() {
        let t0 = Instant::now();
        let mut c = OwnClock::new(0.010);
        assert_eq!(c.latest_due(t0, 100), None, "not started");
        c.set(5, 2 * MS, 100, 1, t0);
        assert_eq!(c.latest_due(t0, 100), Some(4), "tick 5 is due in 2 ms, so tick 4 was 8 ms ago");
        assert_eq!(c.due(5), Some(t0 + 2 * MS));
        assert_eq!(c.due(3), Some(t0 + 2 * MS - 20 * MS));
        assert_eq!(c.latest_due(t0 - 17 * MS, 100), Some(3), "tick 3 came 20 ms before tick 5");
        assert_eq!(c.latest_due(t0 - 18 * MS - Duration::from_nanos(1), 100), Some(2));
        assert_eq!(c.latest_due(t0 + 2 * MS, 100), Some(5));
        assert_eq!(c.latest_due(t0 + 31 * MS, 100), Some(7));
        assert_eq!(c.next_wake(6, 100), Some(t0 + 12 * MS));
        assert_eq!(c.latest_due(t0 + 10_000 * MS, 100), Some(99), "never past the run");
        c.set(6, 2 * MS, 7, 1, t0 + 10 * MS);
        assert_eq!(c.latest_due(t0 + 100 * MS, 100), Some(6), "held before 7");
        assert_eq!(c.next_wake(7, 100), None);
        c.set(7, MS, 100, 2, t0 + 100 * MS);
        assert_eq!(c.latest_due(t0 + 101 * MS, 100), Some(7), "anchored again");
        c.hold();
        assert_eq!(c.latest_due(t0 + 200 * MS, 100), None, "no coordinator");
        c.end();
        assert_eq!(c.latest_due(t0, 100), Some(99), "the run is over: every tick is due");
        assert!(c.take_skip() && !c.take_skip(), "once, after the hold");
        let mut never = OwnClock::new(0.010);
        never.end();
        assert_eq!(never.latest_due(t0, 100), None, "a clock never anchored runs nothing");
        assert_eq!(c.next_wake(50, 100), None);
    }

    #[test]
    fn within_an_epoch_a_delayed_anchor_moves_the_clock_only_by_the_drift_allowed() {
        let t0 = Instant::now();
        let mut c = OwnClock::new(0.010);
        c.set(0, MS, 100, 7, t0);
        // Tick 100 is due at t0 + 1001 ms. An anchor delayed by 3 ms says 1004 ms: 1003 ms after
        // the last, the clock may move by 1003 ms / 5000 of it.
        c.set(100, MS, 200, 7, t0 + 1003 * MS);
        assert_eq!(c.due(100), Some(t0 + 1001 * MS + Duration::from_nanos(200_600)), "{c:?}");
        let mut c = OwnClock::new(0.010);
        c.set(0, MS, 100, 7, t0);
        c.set(5, 2 * MS, 100, 7, t0 + 47 * MS);
        assert_eq!(c.due(5), Some(t0 + 49 * MS), "an earlier anchor is taken: it was delayed less");
        c.set(5, 10 * MS, 100, 8, t0 + 48 * MS);
        assert_eq!(c.due(5), Some(t0 + 58 * MS), "a new epoch is taken as it is");
        c.hold();
        c.set(9, 20 * MS, 100, 8, t0 + 60 * MS);
        assert_eq!(c.due(9), Some(t0 + 80 * MS), "after a hold for want of a coordinator, too");
    }

    #[test]
    fn a_hostile_period_or_anchor_never_overflows() {
        let t0 = Instant::now();
        let mut c = OwnClock::new(f64::MAX);
        c.set(u64::MAX - 1, Duration::MAX, u64::MAX, 0, t0);
        assert_eq!(c.due(0), Some(t0));
        assert_eq!(c.latest_due(t0 + MS, u64::MAX), Some(u64::MAX - 1), "an anchor past Instant's range is taken as now");
        let mut c = OwnClock::new(0.0);
        c.set(0, Duration::ZERO, 10, 0, t0);
        assert_eq!(c.latest_due(t0, 10), Some(9));
    }
}
