//! Where the run is, and how it moves on: every player registering, their links coming up (or,
//! resumed, every running player coming back), the clock, the finish. After every input the
//! core goes as far as it can (`advance`); a stage waits on inputs or on its deadline.

use std::time::Duration;

use super::{ConnId, CoordinatorCore, Input, Output};
use crate::core::id::PlayerId;
use crate::net::coordinator::record::{Entry, Header, RECORD_VERSION};
use crate::net::coordinator::roster::Phase;
use crate::net::coordinator::CoordError;
use crate::net::proto::{ClockMode, Refusal, Registration, ToPlayer};
use crate::net::{printable, timeouts};

#[derive(Debug)]
pub(super) enum Stage {
    /// First registration of every player, within `deadline`.
    Registering {
        deadline: Duration,
        seen: Vec<bool>,
    },
    /// Welcomed; waiting for every player's Ready.
    LinksUp {
        deadline: Duration,
    },
    /// A record being fed in (a resumed coordinator, or what a dead one measured).
    Replaying,
    /// Resumed: waiting for every player the record knew to come back.
    AwaitResumed,
    Lockstep,
    /// Real time, tick `k`: held until the slowest player is within --max-lag, since `held`.
    RtLag {
        k: u64,
        held: Duration,
    },
    /// Real time: tick `k` is due at `due`; the coordinator next looks at `wake` (the players
    /// run the ticks between on their own clocks, and it walks them at once).
    RtWait {
        k: u64,
        due: Duration,
        wake: Duration,
    },
    /// Real time: the last period runs out.
    RtTail {
        until: Duration,
    },
    /// Real time: restarted players may still come back until `deadline`; looked at by `next`.
    RtRejoinEnd {
        deadline: Duration,
        next: Duration,
    },
    /// The garbage floods still running must end by `deadline`.
    Floods {
        deadline: Duration,
    },
    /// Every final report must be in by `deadline`.
    Finals {
        deadline: Duration,
    },
    /// The coordinator asked for its own kill; the launcher must carry it out by `deadline`.
    BeKilled {
        deadline: Duration,
    },
    Ended,
}

impl Stage {
    pub(super) fn registering(players: usize, now: Duration) -> Self {
        Stage::Registering { deadline: now + timeouts::REGISTRATIONS, seen: vec![false; players] }
    }

    /// Which stage, and for the real-time ones which tick: a step that changes neither moved
    /// nothing.
    fn marker(&self) -> (std::mem::Discriminant<Stage>, u64) {
        let k = match *self {
            Stage::RtLag { k, .. } | Stage::RtWait { k, .. } => k,
            _ => 0,
        };
        (std::mem::discriminant(self), k)
    }

    /// The stage's own deadline, if it has one.
    pub(super) fn deadline(&self) -> Option<Duration> {
        match *self {
            Stage::Registering { deadline, .. }
            | Stage::LinksUp { deadline }
            | Stage::Floods { deadline }
            | Stage::Finals { deadline }
            | Stage::BeKilled { deadline } => Some(deadline),
            Stage::RtWait { wake, .. } => Some(wake),
            Stage::RtTail { until } => Some(until),
            Stage::RtRejoinEnd { next, .. } => Some(next),
            Stage::Replaying | Stage::AwaitResumed | Stage::Lockstep | Stage::RtLag { .. } | Stage::Ended => None,
        }
    }
}

impl CoordinatorCore {
    pub(super) fn input(&mut self, input: Input) -> Result<(), CoordError> {
        if matches!(self.stage, Stage::Replaying) {
            return match input {
                Input::Replay(e) => self.replay(e),
                Input::Resume => self.go_live(),
                Input::Abort(why) => Err(CoordError::Aborted(why)),
                Input::Failed(e) => Err(e),
                other => {
                    tracing::warn!(?other, "input before the record was all replayed ignored");
                    Ok(())
                }
            };
        }
        self.look_at_clock();
        match input {
            Input::Registered { conn, id, .. } if id.index() >= self.sc().graph.players() => {
                self.refuse(conn, id, Refusal::UnknownId, "registration for a player this run does not have refused");
                Ok(())
            }
            Input::Registered { conn, id, reg } if matches!(self.stage, Stage::Registering { .. }) => {
                self.first_registration(conn, id, *reg)
            }
            Input::Registered { conn, id, reg } => self.reregistered(conn, id, *reg),
            i @ (Input::Message { .. } | Input::Closed { .. }) if matches!(self.stage, Stage::Registering { .. }) => {
                self.deferred.push(i);
                Ok(())
            }
            Input::Message { conn, msg } => self.on_conn(conn, Ok(msg)),
            Input::Closed { conn, reason } => self.on_conn(conn, Err(reason)),
            Input::Timeout => self.timers(),
            Input::Abort(why) => Err(CoordError::Aborted(why)),
            Input::Failed(e) => Err(e),
            Input::FloodDone => {
                self.floods = self.floods.saturating_sub(1);
                Ok(())
            }
            Input::Replay(Entry::Header(h)) if matches!(self.stage, Stage::Registering { .. }) => self.replay_header(&h),
            Input::Replay(_) | Input::Resume => {
                tracing::warn!("a record entry for a coordinator that is not replaying ignored");
                Ok(())
            }
        }
    }

    fn first_registration(&mut self, conn: ConnId, id: PlayerId, reg: Registration) -> Result<(), CoordError> {
        let Stage::Registering { seen, .. } = &mut self.stage else { return Ok(()) };
        if seen[id.index()] {
            self.refuse(conn, id, Refusal::Registered, "second registration for the same id refused");
            return Ok(());
        }
        seen[id.index()] = true;
        tracing::info!(%id, listen = %printable(&reg.listen, 64), pid = reg.pid, "player registered");
        self.attach(conn, id, reg.listen, reg.pid, reg.incarnation);
        Ok(())
    }

    /// A registration refused: counted, logged, told, and its connection closed.
    pub(super) fn refuse(&mut self, conn: ConnId, id: PlayerId, code: Refusal, why: &str) {
        self.refused += 1;
        tracing::warn!(%id, "{why}");
        self.out.push_back(Output::Send { conn, msg: ToPlayer::Refused { code } });
        self.out.push_back(Output::Close { conn });
    }

    /// Deadlines that passed, and the periodic looks.
    fn timers(&mut self) -> Result<(), CoordError> {
        let now = self.now;
        if self.stage.deadline().is_some_and(|d| now >= d) {
            self.stage_deadline()?;
        }
        if self.flush_at.is_some_and(|f| now >= f) {
            self.flush_at = Some(now + timeouts::WATCH);
            self.flush_record();
        }
        let bounds_due = [self.earliest_due_back(), self.rejoin_wait_over()].into_iter().flatten().any(|d| now >= d);
        if self.watch_at.is_some_and(|w| now >= w || bounds_due) {
            self.watch_at = Some(now + timeouts::WATCH);
            self.look_at_clock();
            self.watch()?;
        }
        Ok(())
    }

    /// The stage's deadline passed: a bound that ends the run, or the clock's next step.
    fn stage_deadline(&mut self) -> Result<(), CoordError> {
        match &self.stage {
            Stage::Registering { seen, .. } => {
                let missing: Vec<String> = seen.iter().enumerate().filter(|s| !*s.1).map(|s| (s.0 + 1).to_string()).collect();
                Err(CoordError::Timeout { what: format!("players {} to register", missing.join(", ")) })
            }
            Stage::LinksUp { .. } => {
                let missing: Vec<String> = self.roster.not_live().iter().map(|i| i.to_string()).collect();
                Err(CoordError::Timeout { what: format!("the links of players {} to come up", missing.join(", ")) })
            }
            Stage::Floods { .. } => Err(CoordError::Timeout { what: "garbage floods to finish".into() }),
            Stage::Finals { .. } => {
                Err(CoordError::Timeout { what: format!("final reports from players {}", self.telemetry.without_final()) })
            }
            Stage::BeKilled { .. } => Err(CoordError::Timeout { what: "the launcher to kill the coordinator".into() }),
            Stage::RtWait { k, wake, .. } => {
                let (k, wake) = (*k, *wake);
                self.telemetry.coordinator_lateness_us.push(self.now.saturating_sub(wake).as_micros() as i64);
                self.release(k)
            }
            Stage::RtTail { .. } => self.rejoin_at_end(self.now + timeouts::REJOIN_AT_END),
            Stage::RtRejoinEnd { deadline, .. } => {
                let deadline = *deadline;
                self.watch_bounds(false)?;
                self.rejoin_at_end(deadline)
            }
            Stage::Replaying | Stage::AwaitResumed | Stage::Lockstep | Stage::RtLag { .. } | Stage::Ended => Ok(()),
        }
    }

    /// Goes as far as the run can go without another input: a step at a time (ticks overdue
    /// go out in this loop, however many), until a step leaves the run where it was.
    pub(super) fn advance(&mut self) -> Result<(), CoordError> {
        loop {
            let before = self.stage.marker();
            self.step()?;
            if self.stage.marker() == before {
                return Ok(());
            }
        }
    }

    fn step(&mut self) -> Result<(), CoordError> {
        match &self.stage {
            Stage::Registering { seen, .. } if seen.iter().all(|&s| s) => self.welcome_all(),
            Stage::LinksUp { .. } if self.roster.all_live() => self.all_ready(),
            Stage::AwaitResumed if self.roster.resuming().is_empty() => self.start_clock(),
            Stage::Lockstep => self.lockstep(),
            Stage::RtLag { k, held } => {
                let (k, held) = (*k, *held);
                self.lagged(k, held)
            }
            Stage::RtWait { k, due, .. } if self.now >= *due => {
                let k = *k;
                self.release(k)
            }
            Stage::RtRejoinEnd { deadline, .. } if self.roster.all_live() => {
                let deadline = *deadline;
                self.rejoin_at_end(deadline)
            }
            Stage::Floods { .. } if self.floods == 0 => self.finals(),
            Stage::Finals { .. } if self.telemetry.all_final() => self.finished(),
            _ => Ok(()),
        }
    }

    fn welcome_all(&mut self) -> Result<(), CoordError> {
        for id in self.roster.ids().collect::<Vec<_>>() {
            let w = self.welcome(id, None);
            self.send(id, &ToPlayer::Welcome(Box::new(w)));
            self.roster.slot_mut(id).phase = Phase::Welcomed;
        }
        self.stage = Stage::LinksUp { deadline: self.now + timeouts::LINKS_UP };
        // What the players' connections said meanwhile, in the order it came.
        for i in std::mem::take(&mut self.deferred) {
            self.input(i)?;
        }
        Ok(())
    }

    fn all_ready(&mut self) -> Result<(), CoordError> {
        self.startup_seconds = (self.now + self.cfg.launch_lead).as_secs_f64();
        self.open_record();
        let players = self.roster.ids().map(|id| (id, self.roster.slot(id).pid, self.roster.slot(id).listen.clone())).collect();
        self.out.push_back(Output::RunInfo { players });
        tracing::info!(startup_seconds = self.startup_seconds, "all players ready");
        self.tick_started = self.now;
        self.start_clock()
    }

    /// The record's header: everything a resumed coordinator needs to set the run up again.
    fn open_record(&mut self) {
        let sc = self.sc();
        let header = Header {
            version: RECORD_VERSION,
            scenario: sc.text.clone(),
            source: sc.source.clone(),
            digest: sc.digest(),
            params: self.cfg.params,
            window: self.cfg.window,
            max_lag: self.cfg.max_lag,
            wait_bound_ms: self.cfg.wait_bound.as_millis() as u64,
            checkpoints: self.cfg.checkpoints,
            addr: self.cfg.addr.clone(),
            started_unix: self.cfg.started_unix,
            startup_seconds: self.startup_seconds,
            players: self.roster.ids().map(|i| self.roster.slot(i)).map(|s| (s.listen.clone(), s.pid, s.incarnation)).collect(),
        };
        self.log(Entry::Header(Box::new(header)));
    }

    pub(super) fn start_clock(&mut self) -> Result<(), CoordError> {
        self.stalls.arm(Some(self.now));
        self.clock_started = self.now;
        match self.cfg.params.clock {
            ClockMode::Lockstep => {
                self.stage = Stage::Lockstep;
                self.watch_at = Some(self.now + timeouts::WATCH);
                self.progress = super::watch::Progress::new(self.now);
                self.lockstep()
            }
            ClockMode::Realtime => self.start_realtime(),
        }
    }

    /// The clock is over: the finish (floods done, everyone back, final reports).
    pub(super) fn clock_over(&mut self) -> Result<(), CoordError> {
        self.clock_seconds += self.now.saturating_sub(self.clock_started).as_secs_f64();
        self.stalls.arm(None);
        self.watch_at = None;
        self.flush_at = None;
        self.stage = Stage::Floods { deadline: self.now + timeouts::FLOODS };
        Ok(())
    }

    fn finals(&mut self) -> Result<(), CoordError> {
        if !self.roster.all_live() {
            let missing: Vec<String> = self.roster.not_live().iter().map(|i| i.to_string()).collect();
            return Err(CoordError::Timeout { what: format!("players {} to rejoin before the end", missing.join(", ")) });
        }
        let ticks = self.cfg.setup.sampling().ticks;
        self.broadcast(&ToPlayer::Finish { ticks });
        // Over a channel, the players' last bytes may still be crossing it.
        let drain = crate::net::link::channel_drain(&self.cfg.setup, &self.cfg.params);
        self.stage = Stage::Finals { deadline: self.now + timeouts::FINAL_REPORTS + drain };
        Ok(())
    }

    fn finished(&mut self) -> Result<(), CoordError> {
        let ticks = self.cfg.setup.sampling().ticks;
        // Before the summary is written: a coordinator asked to resume this run refuses at once.
        let unix = self.cfg.started_unix + self.now_s();
        self.log(Entry::Finished { t: self.now_s(), unix, tick: ticks });
        self.flush_record();
        self.end(Ok(()));
        Ok(())
    }
}
