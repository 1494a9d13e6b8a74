//! The coordinator's bounds, looked at every `timeouts::WATCH` (and when one is due): a player
//! that is gone must be back by its due time (`due_back`), and lockstep must make progress
//! within --wait-bound of the last progress or of the end of the faults that hold it. Rejoins
//! waiting on a checkpoint are moved on here too.

use std::time::Duration;

use super::stage::Stage;
use super::CoordinatorCore;
use crate::core::id::PlayerId;
use crate::net::coordinator::roster::Phase;
use crate::net::coordinator::CoordError;
use crate::net::proto::ToPlayer;
use crate::net::timeouts;
use crate::scenario::faults::Fault;

/// What the coordinator heard from each player, and its probe of who is still there.
pub(super) struct Heard {
    /// When each player last sent anything.
    at: Vec<Duration>,
    seq: u32,
    /// When the current probe went out.
    probed: Option<Duration>,
    /// Answers to the current probe: (done, waiting on).
    answers: Vec<Option<(u64, Vec<PlayerId>)>>,
}

impl Heard {
    pub(super) fn new(players: usize, now: Duration) -> Self {
        Self { at: vec![now; players], seq: 0, probed: None, answers: vec![None; players] }
    }

    /// The clock starts: silence counts from here, not from registration.
    pub(super) fn start(&mut self, now: Duration) {
        self.at.iter_mut().for_each(|a| *a = now);
    }

    pub(super) fn from(&mut self, id: PlayerId, now: Duration) {
        self.at[id.index()] = now;
    }

    pub(super) fn alive(&mut self, id: PlayerId, seq: u32, done: u64, waiting_on: Vec<PlayerId>) {
        if seq == self.seq && id.index() < self.answers.len() {
            self.answers[id.index()] = Some((done, waiting_on));
        }
    }
}

/// Lockstep progress: the slowest player's tick and when it last moved.
#[derive(Debug, Clone, Copy)]
pub(super) struct Progress {
    done: u64,
    at: Duration,
}

impl Progress {
    pub(super) fn new(now: Duration) -> Self {
        Self { done: 0, at: now }
    }
}

impl CoordinatorCore {
    /// The one home of a gone player's due time: back within what its fault explains (a kill's
    /// down time, a pause) and --wait-bound, counted from now.
    pub(super) fn due_back(&self, explained: Duration) -> Duration {
        self.now.saturating_add(explained).saturating_add(self.cfg.wait_bound)
    }

    /// The earliest due time of a player that is not live.
    pub(super) fn earliest_due_back(&self) -> Option<Duration> {
        let gone = self.roster.ids().filter(|&i| !self.roster.is_live(i));
        gone.filter_map(|i| self.roster.slot(i).due_back.as_ref().map(|d| d.0)).min()
    }

    /// When the earliest rejoin stops waiting for a checkpoint that may still come.
    pub(super) fn rejoin_wait_over(&self) -> Option<Duration> {
        let rejoins = self.roster.rejoining().into_iter();
        rejoins
            .filter_map(|i| match &self.roster.slot(i).phase {
                Phase::Rejoining(r) => Some(r.since.saturating_add(timeouts::REJOIN_WAIT)),
                _ => None,
            })
            .min()
    }

    /// The periodic look: lockstep progress counts while the clock is held for it.
    pub(super) fn watch(&mut self) -> Result<(), CoordError> {
        let lockstep = matches!(self.stage, Stage::Lockstep | Stage::RtLag { .. });
        self.watch_bounds(lockstep)
    }

    /// Checks every bound; `lockstep` says whether progress is watched.
    pub(super) fn watch_bounds(&mut self, lockstep: bool) -> Result<(), CoordError> {
        self.flush_record();
        if !self.roster.rejoining().is_empty() {
            self.advance_rejoins();
        }
        let now = self.now;
        for id in self.roster.ids().collect::<Vec<_>>() {
            if let Some((due, why)) = &self.roster.slot(id).due_back {
                if now >= *due && !self.roster.is_live(id) {
                    let reason = format!("{why}, and it was not back within its bound");
                    return Err(CoordError::PlayerLost { id, tick: self.next_tick, reason });
                }
            }
        }
        let held = self.held_until();
        if !lockstep {
            return self.silent(now, held);
        }
        let done = self.telemetry.min_done();
        // A player that is down within its own due time (a kill's down time and the bound)
        // explains the hold: that due time is its bound, not the stall's.
        let down_in_time = self
            .roster
            .ids()
            .any(|id| !self.roster.is_live(id) && self.roster.slot(id).due_back.as_ref().is_some_and(|(due, _)| now <= *due));
        if done > self.progress.done || down_in_time {
            self.progress = Progress { done, at: now };
            self.heard.probed = None;
            return Ok(());
        }
        let since = self.progress.at.max(held);
        // Halfway through the bound, ask everyone where they are: the answers (and the silence
        // of a stopped or unreachable process) say whom lockstep waits for.
        if now > since + self.cfg.wait_bound / 2 && self.heard.probed.is_none() {
            self.probe(now);
        }
        if now > since + self.cfg.wait_bound {
            return Err(CoordError::Stalled { waited: now - self.progress.at, tick: done, waiting: self.waiting_for(done) });
        }
        Ok(())
    }

    fn probe(&mut self, now: Duration) {
        self.heard.seq += 1;
        self.heard.probed = Some(now);
        self.heard.answers.iter_mut().for_each(|a| *a = None);
        let seq = self.heard.seq;
        self.broadcast(&ToPlayer::Probe { seq });
    }

    /// Real time: a live player that sent nothing for the bound (beyond its faults and one
    /// period, in which a tick may have nothing to report) is lost.
    fn silent(&self, now: Duration, held: Duration) -> Result<(), CoordError> {
        let period = Duration::try_from_secs_f64(self.sc().period / self.cfg.params.time_scale).unwrap_or_default();
        for id in self.roster.ids().filter(|&i| self.roster.is_live(i)) {
            let at = self.heard.at[id.index()].max(held);
            if now > at + self.cfg.wait_bound + period && self.telemetry.finals[id.index()].is_none() {
                let reason = format!("it sent nothing for {:?} (stopped, hung or unreachable)", now - self.heard.at[id.index()]);
                return Err(CoordError::PlayerLost { id, tick: self.next_tick, reason });
            }
        }
        Ok(())
    }

    /// When the faults that hold lockstep (pauses, partitions, delays) are over, or the
    /// coordinator's own last stall (see `stall`); kills have their own due time.
    fn held_until(&self) -> Duration {
        let end = self
            .telemetry
            .faults
            .iter()
            .filter(|r| !matches!(r.fault, Fault::Kill { .. }) && r.end_s.is_finite())
            .map(|r| r.end_s)
            .fold(0.0, f64::max);
        let faults = Duration::try_from_secs_f64(end).unwrap_or(Duration::MAX);
        self.stalls.ended.map_or(faults, |s| s.max(faults))
    }

    /// The players lockstep waits for at tick `done`, each with what it is doing.
    fn waiting_for(&self, done: u64) -> String {
        let slow: Vec<String> = self
            .roster
            .ids()
            .filter(|&i| self.telemetry.done[i.index()] <= done || !self.roster.is_live(i))
            // Those that answered and wait on others are not the cause: name the silent first.
            .filter(|&i| self.heard.answers[i.index()].is_none() || self.heard.answers.iter().all(Option::is_some))
            .map(|i| format!("player {i} ({})", self.doing(i, done)))
            .collect();
        format!("waiting for {}", slow.join(", "))
    }

    fn doing(&self, i: PlayerId, done: u64) -> String {
        match &self.roster.slot(i).phase {
            Phase::Live => match &self.heard.answers[i.index()] {
                Some((d, w)) if w.is_empty() => format!("answers, done to tick {d}, waits for a grant"),
                Some((d, w)) => {
                    let w: Vec<String> = w.iter().map(|j| j.to_string()).collect();
                    format!("answers, done to tick {d}, waits for frames from {}", w.join(", "))
                }
                None => format!("did not answer a probe: stopped, hung or unreachable; reported tick {done} last"),
            },
            Phase::Dying | Phase::Down => "down".into(),
            Phase::Rejoining(r) => format!("rejoining, gathered {} of its streams", r.got.len()),
            Phase::Welcomed => "welcomed back, its links are not up".into(),
            Phase::Resuming => "not back since the coordinator restarted".into(),
        }
    }
}
