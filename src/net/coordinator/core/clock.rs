//! The two clocks. Lockstep grants windows of ticks and holds them at every fault's tick and
//! while a player is down. Real time has tick k due at start + k T / time-scale, stretched only
//! when --max-lag asks: each player keeps that clock itself from an anchor (`ToPlayer::Clock`)
//! sent when it starts, at a hold and its end, to a player welcomed while it runs, and every
//! `timeouts::WATCH`. The coordinator walks the same ticks for their faults and its bounds.

use std::time::Duration;

use super::stage::Stage;
use super::CoordinatorCore;
use crate::net::coordinator::CoordError;
use crate::net::proto::ToPlayer;
use crate::net::timeouts;

/// The real-time clock's origin and what it counts.
#[derive(Debug, Default)]
pub(super) struct Realtime {
    /// Run seconds at which tick 0 is (or would have been) due; later by every --max-lag hold.
    start: f64,
    /// The tick this core's clock began at, and when.
    k0: u64,
    first: Duration,
    /// When the bounds were last looked at from a tick.
    last_watch: Duration,
    /// When the players' clocks were last anchored, and the tick they run up to.
    anchored: Duration,
    until: u64,
    /// Bumped wherever the schedule moves (a start, a resume, a hold's end).
    epoch: u32,
    /// Anchors sent in this epoch: the first come close together (see `anchor_gap`).
    anchors: u32,
}

/// The first gap between anchors of an epoch; each next gap doubles, up to `timeouts::WATCH`.
/// A player keeps the least delayed of its anchors, so a few early ones soon undo a first one
/// read late (a busy machine delays a message by hundreds of microseconds).
const FIRST_GAP: Duration = Duration::from_millis(1);

fn anchor_gap(sent: u32) -> Duration {
    FIRST_GAP.saturating_mul(1u32 << sent.min(16)).min(timeouts::WATCH)
}

/// The run time of `s` seconds, which may be before the run began (then zero).
fn at(s: f64) -> Duration {
    Duration::try_from_secs_f64(s.max(0.0)).unwrap_or(Duration::MAX)
}

impl CoordinatorCore {
    /// The next tick with a fault or a reset not yet carried out, if any.
    fn next_event_tick(&self) -> Option<u64> {
        let faults = self.sc().faults.iter().map(|f| f.at());
        let resets = self.cfg.resets.iter().map(|r| r.at);
        faults.chain(resets).filter(|&t| t >= self.events_done_to).min()
    }

    /// Lockstep, after every input: the ticks every player has done are over; grants go up to
    /// `window` ticks past the slowest player, never past the next fault (which is started once
    /// every player reached it) and never while a player is down or rejoining.
    pub(super) fn lockstep(&mut self) -> Result<(), CoordError> {
        let ticks = self.cfg.setup.sampling().ticks;
        let done = self.telemetry.min_done();
        while self.next_tick < done {
            self.show(self.next_tick);
            self.next_tick += 1;
        }
        if done >= ticks {
            return self.clock_over();
        }
        if self.next_event_tick().is_some_and(|t| t <= done) {
            self.tick_events(done)?;
            if matches!(self.stage, Stage::BeKilled { .. }) {
                return Ok(());
            }
        }
        self.end_faults();
        if self.roster.all_live() {
            let mut until = (done + self.cfg.window.max(1)).min(ticks);
            if let Some(t) = self.next_event_tick() {
                until = until.min(t);
            }
            // Grants are sent when they move by a good part of the window, not every batch.
            let granted = self.granted;
            if until > granted && (until >= granted + self.cfg.window / 4 || until == ticks || Some(until) == self.next_event_tick()) {
                self.granted = until;
                self.broadcast(&ToPlayer::Grant { until });
            }
        }
        Ok(())
    }

    fn wall_period(&self) -> f64 {
        self.sc().period / self.cfg.params.time_scale
    }

    /// Real time starts (or goes on, resumed, from the tick it was at, as if that tick were due now).
    pub(super) fn start_realtime(&mut self) -> Result<(), CoordError> {
        let k0 = self.next_tick;
        self.rt.start = self.now_s() - self.wall_period() * k0 as f64;
        self.rt.k0 = k0;
        self.rt.first = self.now;
        self.new_epoch();
        self.rt.last_watch = at(self.rt.start);
        self.watch_at = Some(self.now + timeouts::WATCH);
        self.heard.start(self.now);
        self.next_rt_tick(k0)?;
        self.anchor_all();
        Ok(())
    }

    /// The players' clock as it stands, for one player (None: not running in real time):
    /// tick k is due so long after now, and ticks run up to the next fault's tick (which waits
    /// for this clock to reach it), a --max-lag hold, or the run's end. Once every tick is out,
    /// the last is due now (a player welcomed in the last period runs it).
    pub(super) fn clock_msg(&self) -> Option<ToPlayer> {
        let ticks = self.cfg.setup.sampling().ticks;
        let (k, due, until) = match self.stage {
            Stage::RtWait { k, due, .. } => {
                let until = self.next_event_tick().unwrap_or(ticks).clamp(k, ticks);
                // Sent from an input before the overdue ticks are walked (a Welcome, a
                // continuing player), "k is due now" would be late by the walk: the first tick
                // still to come is named, on the schedule.
                let ahead = self.first_after(self.now).clamp(k, until.saturating_sub(1).max(k));
                (ahead, self.tick_due(ahead).max(due), until)
            }
            Stage::RtLag { k, .. } => (k, self.tick_due(k), k),
            Stage::RtTail { .. } | Stage::RtRejoinEnd { .. } => (ticks.checked_sub(1)?, self.now, ticks),
            _ => return None,
        };
        Some(ToPlayer::Clock { k, due_in: due.saturating_sub(self.now), until, epoch: self.rt.epoch })
    }

    fn new_epoch(&mut self) {
        self.rt.epoch = self.rt.epoch.wrapping_add(1);
        self.rt.anchors = 0;
    }

    /// Every player's clock is set from this one's: a restarted player welcomed but not yet
    /// live too (its Welcome's anchor may name an `until` this one moves past, and it would
    /// hold there until the next).
    fn anchor_all(&mut self) {
        self.rt.anchored = self.now;
        self.rt.anchors = self.rt.anchors.saturating_add(1);
        if let Some(msg) = self.clock_msg() {
            if let ToPlayer::Clock { until, .. } = msg {
                self.rt.until = until;
            }
            for id in self.roster.ids().collect::<Vec<_>>() {
                if self.roster.holds(id) {
                    self.send(id, &msg);
                }
            }
        }
    }

    fn next_rt_tick(&mut self, k: u64) -> Result<(), CoordError> {
        let ticks = self.cfg.setup.sampling().ticks;
        if k >= ticks {
            return self.rt_over();
        }
        self.next_tick = k;
        match self.cfg.max_lag {
            Some(lag) if k.saturating_sub(self.telemetry.min_done()) > lag => {
                self.progress = super::watch::Progress::new(self.now);
                self.stage = Stage::RtLag { k, held: self.now };
                self.anchor_all();
                Ok(())
            }
            _ => self.wait_for(k),
        }
    }

    /// Held for --max-lag: once the slowest player is within it, the clock goes on, later by
    /// as long as it was held.
    pub(super) fn lagged(&mut self, k: u64, held: Duration) -> Result<(), CoordError> {
        let lag = self.cfg.max_lag.unwrap_or(u64::MAX);
        if k.saturating_sub(self.telemetry.min_done()) > lag {
            return Ok(());
        }
        self.rt.start += self.now.saturating_sub(held).as_secs_f64();
        self.new_epoch();
        self.wait_for(k)?;
        self.anchor_all();
        Ok(())
    }

    /// The one home of a real-time tick's due time (tick `ticks` is the end of the last period).
    fn tick_due(&self, k: u64) -> Duration {
        at(self.rt.start + self.wall_period() * k as f64)
    }

    fn wait_for(&mut self, k: u64) -> Result<(), CoordError> {
        let due = self.tick_due(k);
        // Released by `advance` once due (at once if it is already).
        self.stage = Stage::RtWait { k, due, wake: self.wake(k, due) };
        self.flush_at = Some(self.now + timeouts::WATCH);
        Ok(())
    }

    /// When the coordinator must look at the clock next, waiting for tick `k`: at the next tick
    /// where something happens (a fault starts, --max-lag may hold, the run ends), or the first
    /// due at or after a look at the bounds, an anchor or a fault's end; never before `k`.
    fn wake(&self, k: u64, due: Duration) -> Duration {
        let ticks = self.cfg.setup.sampling().ticks;
        let event = match self.cfg.max_lag {
            Some(_) => k,
            None => self.next_event_tick().unwrap_or(ticks).min(ticks.saturating_sub(1)),
        };
        let ends = self.telemetry.faults.iter().filter(|r| r.ongoing()).map(|r| at(r.end_s));
        let looks = [self.rt.last_watch + timeouts::WATCH, self.rt.anchored + anchor_gap(self.rt.anchors)];
        let w = looks.into_iter().chain(ends).map(|t| self.first_after(t)).chain([event]).min().unwrap_or(k).max(k);
        if w == k {
            due
        } else {
            self.tick_due(w)
        }
    }

    /// The first tick due at or after `t` (the float estimate corrected against `tick_due`, the
    /// one home of a tick's due time).
    fn first_after(&self, t: Duration) -> u64 {
        let mut k = ((t.as_secs_f64() - self.rt.start) / self.wall_period()).ceil().max(0.0) as u64;
        while k > 0 && self.tick_due(k - 1) >= t {
            k -= 1;
        }
        while self.tick_due(k) < t && k < u64::MAX {
            k += 1;
        }
        k
    }

    /// Tick `k` is due: its faults start (the players run it on their own clocks).
    pub(super) fn release(&mut self, k: u64) -> Result<(), CoordError> {
        self.tick_events(k)?;
        if matches!(self.stage, Stage::BeKilled { .. }) {
            return Ok(());
        }
        // A walk of overdue ticks ends a fault at the first tick due once its time is up, as a
        // release on time would.
        self.end_faults_by(self.tick_due(k).as_secs_f64().min(self.now_s()));
        if self.now.saturating_sub(self.rt.last_watch) >= timeouts::WATCH {
            self.rt.last_watch = self.now;
            self.watch_bounds(false)?;
        }
        self.show(k);
        self.next_rt_tick(k + 1)?;
        // Past a fault's tick the players may go on; against drift, from the next tick's due
        // time (which a late release does not move) once any overdue ticks are walked.
        let until = match self.clock_msg() {
            Some(ToPlayer::Clock { until, .. }) => until,
            _ => self.rt.until,
        };
        let ahead = matches!(self.stage, Stage::RtWait { due, .. } if due > self.now);
        if until != self.rt.until || ahead && self.now.saturating_sub(self.rt.anchored) >= anchor_gap(self.rt.anchors) {
            self.anchor_all();
            // The next wake counts from this anchor.
            if let Stage::RtWait { k, due, .. } = self.stage {
                self.stage = Stage::RtWait { k, due, wake: self.wake(k, due) };
            }
        }
        Ok(())
    }

    /// Every tick is out: the last period runs out, then restarted players may come back.
    fn rt_over(&mut self) -> Result<(), CoordError> {
        let ticks = self.cfg.setup.sampling().ticks;
        self.next_tick = ticks;
        let released = (ticks - self.rt.k0.min(ticks)).max(1) as f64;
        self.achieved_period_s = Some(self.now.saturating_sub(self.rt.first).as_secs_f64() / released);
        let until = self.tick_due(ticks);
        self.stage = Stage::RtTail { until };
        // The last period runs out with only the record kept going, as between ticks.
        self.watch_at = None;
        if self.now >= until {
            return self.rejoin_at_end(self.now + timeouts::REJOIN_AT_END);
        }
        Ok(())
    }

    /// Waits (bounded) for every player to be live before the finish, looking at the bounds
    /// every `timeouts::WATCH`.
    pub(super) fn rejoin_at_end(&mut self, deadline: Duration) -> Result<(), CoordError> {
        if self.roster.all_live() || self.now >= deadline {
            self.end_faults();
            return self.clock_over();
        }
        self.stage = Stage::RtRejoinEnd { deadline, next: (self.now + timeouts::WATCH).min(deadline) };
        // Its own look at the bounds comes at `next`.
        self.watch_at = None;
        Ok(())
    }

    pub(super) fn show(&mut self, k: u64) {
        if !self.cfg.progress {
            return;
        }
        // The latest tick every player reported, which trails the clock by a batch or so.
        let (error, bps) = self.telemetry.samples.latest.unzip();
        self.out.push_back(super::Output::Progress { tick: k, error, bps });
    }
}
