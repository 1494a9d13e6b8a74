//! The world's one event queue and its virtual clock: events pop in (time, insertion) order, so
//! two events at one instant run in the order they were scheduled, and a run is a function of its
//! seed alone.

use std::collections::BTreeMap;
use std::time::Duration;

/// Events of type `E` at virtual times.
#[derive(Debug)]
pub struct Queue<E> {
    events: BTreeMap<(Duration, u64), E>,
    seq: u64,
    now: Duration,
}

impl<E> Default for Queue<E> {
    fn default() -> Self {
        Self { events: BTreeMap::new(), seq: 0, now: Duration::ZERO }
    }
}

impl<E> Queue<E> {
    /// The virtual time: that of the last event popped.
    pub fn now(&self) -> Duration {
        self.now
    }

    /// Schedules `e` at `at`; a time in the past means now (the clock never runs backwards).
    pub fn at(&mut self, at: Duration, e: E) {
        self.seq += 1;
        self.events.insert((at.max(self.now), self.seq), e);
    }

    pub fn after(&mut self, d: Duration, e: E) {
        self.at(self.now + d, e);
    }

    /// The earliest event, with the clock moved to it.
    pub fn pop(&mut self) -> Option<(Duration, E)> {
        let ((t, _), e) = self.events.pop_first()?;
        self.now = t;
        Some((t, e))
    }

    pub fn len(&self) -> usize {
        self.events.len()
    }

    pub fn is_empty(&self) -> bool {
        self.events.is_empty()
    }
}

/// A timer a core arms through `poll_timeout`: the world keeps one event per change of deadline
/// and ignores the stale ones when they pop.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Armed {
    deadline: Option<Duration>,
    generation: u64,
}

impl Armed {
    /// The core now wants waking at `deadline`: Some(generation) when the queue needs a new event.
    pub fn set(&mut self, deadline: Option<Duration>) -> Option<u64> {
        if deadline == self.deadline {
            return None;
        }
        self.deadline = deadline;
        self.generation += 1;
        deadline.map(|_| self.generation)
    }

    /// A timer event of `generation` popped: whether it is the one armed now (then disarmed).
    pub fn fire(&mut self, generation: u64) -> bool {
        if generation != self.generation || self.deadline.is_none() {
            return false;
        }
        self.deadline = None;
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn events_pop_in_time_then_insertion_order_and_the_past_is_now() {
        let mut q = Queue::default();
        let ms = Duration::from_millis;
        q.at(ms(5), "b");
        q.at(ms(1), "a");
        q.at(ms(5), "c");
        assert_eq!(q.pop(), Some((ms(1), "a")));
        q.at(ms(0), "now");
        assert_eq!(q.pop(), Some((ms(1), "now")));
        assert_eq!(q.pop(), Some((ms(5), "b")));
        assert_eq!(q.pop(), Some((ms(5), "c")));
        assert!(q.pop().is_none());
    }

    #[test]
    fn only_the_latest_armed_timer_fires_and_an_unchanged_deadline_adds_no_event() {
        let mut a = Armed::default();
        let g1 = a.set(Some(Duration::from_millis(3))).unwrap();
        assert_eq!(a.set(Some(Duration::from_millis(3))), None);
        let g2 = a.set(Some(Duration::from_millis(7))).unwrap();
        assert!(!a.fire(g1));
        assert!(a.fire(g2));
        assert!(!a.fire(g2));
        assert_eq!(a.set(None), None);
    }
}
