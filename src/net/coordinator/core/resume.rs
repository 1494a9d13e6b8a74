//! A coordinator that died, rebuilt: its record fed back through the same code that built the
//! view the first time (batches into the telemetry and the audit, faults, rejoins, lost
//! streams), each entry at its own time, with every output dropped by the shell; then every
//! running player registering again with its state (a continuing registration). The players
//! never lost anything, so a lockstep run goes on bit for bit.

use std::time::Duration;

use super::stage::Stage;
use super::{ConnId, CoordinatorCore};
use crate::core::id::PlayerId;
use crate::net::coordinator::faults::wall;
use crate::net::coordinator::record::{Entry, Header};
use crate::net::coordinator::recovery::FaultRecord;
use crate::net::coordinator::roster::{self, Phase};
use crate::net::coordinator::CoordError;
use crate::net::proto::{ClockMode, Continuing, Refusal, Registration, ToPlayer};
use crate::net::timeouts;
use crate::player::StreamState;
use crate::scenario::faults::Fault;

impl CoordinatorCore {
    /// A running player registers again with its state: after its connection dropped, or after
    /// this coordinator resumed. It is taken back as it is, never rebuilt.
    pub(super) fn continued(&mut self, conn: ConnId, id: PlayerId, reg: Registration, c: Continuing) -> Result<(), CoordError> {
        if !self.roster.may_continue(id, reg.incarnation) {
            self.refuse(conn, id, Refusal::NotContinuing, "continuing registration from a process this coordinator does not know: refused");
            return Ok(());
        }
        let was_resuming = matches!(self.roster.slot(id).phase, Phase::Resuming);
        // Its word, bounded by the run: progress past the end would end the clock at once.
        let sampling = self.cfg.setup.sampling();
        let (done, position) = (c.done.min(sampling.ticks), c.own_next_k.min(sampling.max_position()));
        self.log(Entry::Continued { id, done, position });
        self.progress_of(id, done, position);
        self.attach(conn, id, reg.listen, reg.pid, reg.incarnation);
        let slot = self.roster.slot_mut(id);
        slot.phase = Phase::Live;
        slot.due_back = None;
        let have = slot.batches_seen;
        slot.acked_sent = have;
        tracing::info!(%id, done = c.done, have, "player continues with its state");
        self.send(id, &ToPlayer::Resumed { have });
        self.refresh_from_now(id);
        // Welcomed back just before this coordinator's restart, and never seen ready: it is now.
        let open_kill = |r: &FaultRecord| r.ongoing() && !r.coalesced && matches!(r.fault, Fault::Kill { player, .. } if player == id);
        if self.telemetry.faults.iter().any(open_kill) {
            self.rejoined_at(id, self.next_tick);
        }
        // A neighbour may have moved while no coordinator could tell it.
        for &(j, _) in self.sc().graph.neighbors(id.index()).to_vec().iter() {
            let addr = self.roster.slot(PlayerId::from_index(j)).listen.clone();
            if !addr.is_empty() {
                self.send(id, &ToPlayer::PeerMoved { peer: PlayerId::from_index(j), addr });
            }
        }
        if self.granted > 0 {
            let until = self.granted;
            self.send(id, &ToPlayer::Grant { until });
        }
        if let Some(clock) = self.clock_msg() {
            self.send(id, &clock);
        }
        if was_resuming && self.roster.resuming().is_empty() {
            self.resumed_all();
        }
        self.advance_rejoins();
        Ok(())
    }

    /// How far a continuing player says it got.
    fn progress_of(&mut self, id: PlayerId, done: u64, position: u64) {
        let i = id.index();
        self.telemetry.done[i] = self.telemetry.done[i].max(done);
        self.telemetry.positions[i] = self.telemetry.positions[i].max(position);
    }

    /// Every player the record knew is back: the coordinator's kills are over.
    fn resumed_all(&mut self) {
        let tick = self.next_tick;
        for i in 0..self.telemetry.faults.len() {
            let r = &self.telemetry.faults[i];
            if r.ongoing() && matches!(r.fault, Fault::KillCoordinator { .. }) {
                self.end_fault(i, tick);
            }
        }
        tracing::info!(tick, "every player is back with the resumed coordinator");
    }

    /// The record's header: the players as they registered, each expected back.
    pub(super) fn replay_header(&mut self, header: &Header) -> Result<(), CoordError> {
        self.note_header(header);
        for (i, (listen, pid, incarnation)) in header.players.iter().enumerate().take(self.sc().graph.players()) {
            let slot = self.roster.slot_mut(PlayerId::from_index(i));
            (slot.listen, slot.pid, slot.incarnation, slot.phase) = (listen.clone(), *pid, *incarnation, Phase::Resuming);
        }
        self.startup_seconds = header.startup_seconds;
        self.stage = Stage::Replaying;
        Ok(())
    }

    /// The tick a replayed run goes on from. Real time never goes back: past every player's
    /// progress, and past every fault the record saw start (a player killed before its first row
    /// reported nothing, but its kill's tick was reached).
    pub(super) fn replayed_tick(&self) -> u64 {
        match self.cfg.params.clock {
            ClockMode::Lockstep => self.telemetry.min_done(),
            ClockMode::Realtime => self.telemetry.done.iter().copied().max().unwrap_or(0).max(self.events_done_to),
        }
    }

    /// The record is all in: the resumed coordinator goes on live, waiting (bounded) for every
    /// player it knew.
    pub(super) fn go_live(&mut self) -> Result<(), CoordError> {
        self.log(Entry::Resumed { t: self.now_s() });
        for id in self.roster.ids().collect::<Vec<_>>() {
            // A pause or a kill still running when the coordinator died explains its silence.
            let explained = self
                .telemetry
                .faults
                .iter()
                .filter(|r| r.ongoing() && matches!(r.fault, Fault::Pause { player, .. } | Fault::Kill { player, .. } if player == id))
                .map(|r| wall(r.fault.lasting(), self.cfg.params.time_scale))
                .max()
                .unwrap_or_default();
            let bound = explained.saturating_add(self.cfg.wait_bound);
            let ago = format!("{:.1} s ago", bound.as_secs_f64());
            let why = match self.roster.slot(id).phase {
                Phase::Resuming => format!("player {id} was running when the coordinator restarted {ago}"),
                _ => format!("player {id} was down when the coordinator restarted {ago}"),
            };
            let due = self.due_back(explained);
            self.roster.slot_mut(id).due_back = Some((due, why));
        }
        self.next_tick = self.replayed_tick();
        tracing::info!(tick = self.next_tick, down = ?self.roster.not_live(), "record replayed");
        self.tick_started = self.now;
        self.stage = Stage::AwaitResumed;
        self.watch_at = Some(self.now + timeouts::WATCH);
        Ok(())
    }

    /// One entry of the record, at its own time.
    pub(super) fn replay(&mut self, e: Entry) -> Result<(), CoordError> {
        if let Some(t) = e.t() {
            self.now = Duration::try_from_secs_f64(t.max(0.0)).unwrap_or(self.now);
        }
        if let Some(id) = e.player().filter(|id| id.index() >= self.sc().graph.players()) {
            tracing::warn!(%id, "record entry for a player this run does not have ignored");
            return Ok(());
        }
        // A batch notes itself as it is taken (`batch`), as it does live.
        if !matches!(e, Entry::Batch { .. }) {
            self.note(&e);
        }
        match e {
            // A finished record is refused before it is replayed (`launch::resume`).
            Entry::Header(_) | Entry::Resumed { .. } | Entry::Finished { .. } => {}
            Entry::Batch { from, incarnation, batch, .. } => {
                if from.index() < self.sc().graph.players() {
                    self.roster.slot_mut(from).incarnation = incarnation;
                    self.batch(from, batch);
                }
            }
            Entry::Fault { index, t, tick, coalesced } => {
                let Some(f) = self.sc().faults.get(index as usize).cloned() else { return Ok(()) };
                self.events_done_to = self.events_done_to.max(f.at() + 1);
                if let (Fault::Kill { player, .. }, false) = (&f, coalesced) {
                    self.roster.slot_mut(*player).phase = Phase::Down;
                }
                self.fault_record(f, t, coalesced, tick);
            }
            // Its new process holds its streams from its Welcome on: it comes back continuing.
            Entry::Welcomed { id, incarnation, listen, pid, moved, unchecked, .. } => {
                if let Some(f) = self.telemetry.kill_record(id) {
                    f.state_bytes += moved;
                }
                let fits =
                    |(s, st): &(PlayerId, StreamState)| s.index() < self.sc().graph.players() && st.xhat.len() == self.sc().game().dim();
                let unchecked: Vec<_> = unchecked.into_iter().filter(fits).collect();
                self.handed_out(id, &unchecked);
                let slot = self.roster.slot_mut(id);
                (slot.listen, slot.pid, slot.phase) = (listen, pid, Phase::Resuming);
                if slot.incarnation != incarnation {
                    (slot.incarnation, slot.batches_seen, slot.acked_sent) = (incarnation, 0, 0);
                }
                // As its welcome did.
                self.repairs_after_restart(id);
            }
            Entry::Checkpoint { id, outcome } => {
                if let Some(f) = self.telemetry.kill_record(id) {
                    f.checkpoint = Some(outcome);
                }
            }
            Entry::Snapshot { state, .. } => self.restore(&state)?,
            Entry::Continued { id, done, position } => self.progress_of(id, done, position),
            Entry::CopyReset { holder, owner, from } if owner.index() < self.sc().graph.players() => {
                self.telemetry.auditor.forget_copies(holder, owner, from)
            }
            Entry::CopyReset { .. } => {}
            Entry::Rejoined { id, tick, .. } => self.rejoined_at(id, tick),
            Entry::FaultEnded { record, tick, .. } => self.end_fault(record as usize, tick),
            Entry::Lost { stream, position } => {
                let sc = self.sc();
                let state = roster::restarted_stream(&sc.init.row(stream.index()), position, sc.scale0);
                self.telemetry.auditor.forget(stream, position);
                if let Some(r) = self.telemetry.kill_record(stream) {
                    r.state_lost = true;
                }
                self.restarted.insert(stream, state);
                self.refreshing = self.cfg.params.refresh_after > 0;
            }
        }
        Ok(())
    }
}
