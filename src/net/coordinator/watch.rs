//! The coordinator's bounds, looked at every `timeouts::WATCH`: a player that is gone must be
//! back by its due time (its kill's down time plus --wait-bound, or --wait-bound after its
//! connection dropped unexpectedly), and lockstep must make progress within --wait-bound of the
//! last progress or of the end of the faults that hold it. Rejoins waiting on a checkpoint are
//! moved on here too.

use tokio::time::Instant;

use super::coord::Coord;
use super::roster::Phase;
use super::CoordError;
use crate::core::id::PlayerId;
use crate::net::proto::ToPlayer;
use crate::scenario::faults::Fault;

/// What the coordinator heard from each player, and its probe of who is still there.
pub(super) struct Heard {
    /// When each player last sent anything.
    at: Vec<Instant>,
    seq: u32,
    /// When the current probe went out.
    probed: Option<Instant>,
    /// Answers to the current probe: (done, waiting on).
    answers: Vec<Option<(u64, Vec<PlayerId>)>>,
}

impl Heard {
    pub(super) fn new(players: usize) -> Self {
        Self { at: vec![Instant::now(); players], seq: 0, probed: None, answers: vec![None; players] }
    }

    /// The clock starts: silence counts from here, not from registration.
    pub(super) fn start(&mut self, now: Instant) {
        self.at.iter_mut().for_each(|a| *a = now);
    }

    pub(super) fn from(&mut self, id: PlayerId, now: Instant) {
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
    pub(super) done: u64,
    pub(super) at: Instant,
}

impl Progress {
    pub(super) fn new() -> Self {
        Self { done: 0, at: Instant::now() }
    }
}

impl Coord<'_> {
    /// Checks every bound; `progress` is Some in lockstep.
    pub(super) async fn watch(&mut self, progress: Option<&mut Progress>) -> Result<(), CoordError> {
        // A stall that came while the loop did a tick's work is seen before any bound is.
        self.look_at_clock();
        self.flush_record().await?;
        if !self.roster.rejoining().is_empty() {
            self.advance_rejoins().await?;
        }
        let now = Instant::now();
        for id in self.roster.ids().collect::<Vec<_>>() {
            if let Some((due, why)) = &self.roster.slot(id).due_back {
                if now > *due && !self.roster.is_live(id) {
                    return Err(CoordError::PlayerLost {
                        id,
                        tick: self.next_tick,
                        reason: format!("{why}, and it was not back within its bound"),
                    });
                }
            }
        }
        let held = self.held_until();
        let Some(p) = progress else { return self.silent(now, held) };
        let done = self.telemetry.min_done();
        // A player that is down within its own due time (a kill's down time and the bound)
        // explains the hold: that due time is its bound, not the stall's.
        let down_in_time = self
            .roster
            .ids()
            .any(|id| !self.roster.is_live(id) && self.roster.slot(id).due_back.as_ref().is_some_and(|(due, _)| now <= *due));
        if done > p.done || down_in_time {
            *p = Progress { done, at: now };
            self.heard.probed = None;
            return Ok(());
        }
        let since = p.at.max(held);
        // Halfway through the bound, ask everyone where they are: the answers (and the silence
        // of a stopped or unreachable process) say whom lockstep waits for.
        if now > since + self.cfg.wait_bound / 2 && self.heard.probed.is_none() {
            self.probe(now).await?;
        }
        if now > since + self.cfg.wait_bound {
            return Err(CoordError::Stalled { waited: now - p.at, tick: done, waiting: self.waiting_for(done) });
        }
        Ok(())
    }

    async fn probe(&mut self, now: Instant) -> Result<(), CoordError> {
        self.heard.seq += 1;
        self.heard.probed = Some(now);
        self.heard.answers.iter_mut().for_each(|a| *a = None);
        let seq = self.heard.seq;
        self.broadcast(&ToPlayer::Probe { seq }).await
    }

    /// Real time: a live player that sent nothing for the bound (beyond its faults and one
    /// period, in which a tick may have nothing to report) is lost.
    fn silent(&self, now: Instant, held: Instant) -> Result<(), CoordError> {
        let period = std::time::Duration::try_from_secs_f64(self.sc().period / self.cfg.params.time_scale).unwrap_or_default();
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
    fn held_until(&self) -> Instant {
        let end = self
            .telemetry
            .faults
            .iter()
            .filter(|r| !matches!(r.fault, Fault::Kill { .. }) && r.end_s.is_finite())
            .map(|r| r.end_s)
            .fold(0.0, f64::max);
        let faults = self.started + std::time::Duration::from_secs_f64(end);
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
