//! A coordinator that died, rebuilt: the record replayed through the same code that built the
//! view the first time (batches into the telemetry and the audit, faults, rejoins, lost
//! streams, with the entries' times and nothing sent), then every running player registering
//! again with its state (a continuing registration). The players never lost anything, so a
//! lockstep run goes on bit for bit.

use std::sync::atomic::Ordering;

use tokio::time::Instant;

use super::coord::Coord;
use super::intake::Registered;
use super::record::{Entry, Header};
use super::recovery::{self, FaultRecord};
use super::roster::{self, Phase};
use super::watch::Progress;
use super::CoordError;
use crate::core::id::PlayerId;
use crate::net::proto::{ClockMode, Continuing, Refusal, ToPlayer};
use crate::scenario::faults::Fault;

impl Coord<'_> {
    /// A running player registers again with its state: after its connection dropped, or after
    /// this coordinator resumed. It is taken back as it is, never rebuilt.
    pub(super) async fn continued(&mut self, mut r: Registered, c: Continuing) -> Result<(), CoordError> {
        let id = r.id;
        if !self.roster.may_continue(id, r.reg.incarnation) {
            self.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(%id, "continuing registration from a process this coordinator does not know: refused");
            let _ = r.writer.send_sealed(&mut r.sealer, &ToPlayer::Refused { code: Refusal::NotContinuing }).await;
            return Ok(());
        }
        let was_resuming = matches!(self.roster.slot(id).phase, Phase::Resuming);
        let i = id.index();
        self.telemetry.done[i] = self.telemetry.done[i].max(c.done);
        self.telemetry.positions[i] = self.telemetry.positions[i].max(c.own_next_k);
        self.attach(r);
        let slot = self.roster.slot_mut(id);
        slot.phase = Phase::Live;
        slot.due_back = None;
        let have = slot.batches_seen;
        slot.acked_sent = have;
        tracing::info!(%id, done = c.done, have, "player continues with its state");
        self.send(id, &ToPlayer::Resumed { have }).await?;
        self.refresh_from_now(id).await?;
        // Welcomed back just before this coordinator's restart, and never seen ready: it is now.
        let open_kill = |r: &FaultRecord| r.ongoing() && !r.coalesced && matches!(r.fault, Fault::Kill { player, .. } if player == id);
        if self.telemetry.faults.iter().any(open_kill) {
            self.rejoined(id)?;
        }
        // A neighbour may have moved while no coordinator could tell it.
        for &(j, _) in self.sc().graph.neighbors(id.index()).to_vec().iter() {
            let addr = self.roster.slot(PlayerId::from_index(j)).listen.clone();
            if !addr.is_empty() {
                self.send(id, &ToPlayer::PeerMoved { peer: PlayerId::from_index(j), addr }).await?;
            }
        }
        if self.granted > 0 {
            let until = self.granted;
            self.send(id, &ToPlayer::Grant { until }).await?;
        }
        if was_resuming && self.roster.resuming().is_empty() {
            self.resumed_all();
        }
        self.advance_rejoins().await
    }

    /// Every player the record knew is back: the coordinator's kills are over.
    fn resumed_all(&mut self) {
        let (now, tick) = (self.now_s(), self.next_tick);
        let all: Vec<PlayerId> = self.roster.ids().collect();
        let pairs: Vec<_> =
            recovery::touching(&self.sc().graph, &all).into_iter().map(|(h, o)| (h, o, self.telemetry.done[o.index()])).collect();
        for r in self.telemetry.faults.iter_mut().filter(|r| r.ongoing() && matches!(r.fault, Fault::KillCoordinator { .. })) {
            r.end(tick, now, pairs.clone());
        }
        tracing::info!(tick, "every player is back with the resumed coordinator");
    }

    /// Rebuilds the view from the record, as it was when the coordinator died.
    pub(super) async fn replay(&mut self, header: &Header, entries: Vec<Entry>) -> Result<(), CoordError> {
        for (i, (listen, pid, incarnation)) in header.players.iter().enumerate() {
            let slot = self.roster.slot_mut(PlayerId::from_index(i));
            (slot.listen, slot.pid, slot.incarnation, slot.phase) = (listen.clone(), *pid, *incarnation, Phase::Resuming);
        }
        self.replaying = true;
        let n = entries.len();
        for e in entries {
            self.apply(e).await?;
        }
        self.replaying = false;
        let now = Instant::now();
        for id in self.roster.ids().collect::<Vec<_>>() {
            // A pause or a kill still running when the coordinator died explains its silence.
            let explained = self
                .telemetry
                .faults
                .iter()
                .filter(|r| r.ongoing() && matches!(r.fault, Fault::Pause { player, .. } | Fault::Kill { player, .. } if player == id))
                .map(|r| super::faults::wall(r.fault.lasting(), self.cfg.params.time_scale))
                .max()
                .unwrap_or_default();
            let bound = explained.saturating_add(self.cfg.wait_bound);
            // Read once the bound has passed, so "ago" names the bound this coordinator used.
            let ago = format!("{:.1} s ago", bound.as_secs_f64());
            let why = match self.roster.slot(id).phase {
                Phase::Resuming => format!("player {id} was running when the coordinator restarted {ago}"),
                _ => format!("player {id} was down when the coordinator restarted {ago}"),
            };
            let due = now.checked_add(bound).unwrap_or(now + std::time::Duration::from_secs(86_400));
            self.roster.slot_mut(id).due_back = Some((due, why));
        }
        self.next_tick = match self.cfg.params.clock {
            ClockMode::Lockstep => self.telemetry.min_done(),
            ClockMode::Realtime => self.telemetry.done.iter().copied().max().unwrap_or(0),
        };
        tracing::info!(entries = n, tick = self.next_tick, down = ?self.roster.not_live(), "record replayed");
        Ok(())
    }

    async fn apply(&mut self, e: Entry) -> Result<(), CoordError> {
        match e {
            // A finished record is refused before it is replayed (`launch::resume`).
            Entry::Header(_) | Entry::Resumed { .. } | Entry::Finished { .. } => {}
            Entry::Batch { from, incarnation, t, batch } => {
                self.replay_now = t;
                if from.index() < self.sc().graph.players() {
                    self.roster.slot_mut(from).incarnation = incarnation;
                    self.batch(from, batch).await?;
                }
            }
            Entry::Fault { index, t, coalesced } => {
                self.replay_now = t;
                let Some(f) = self.sc().faults.get(index as usize).cloned() else { return Ok(()) };
                self.events_done_to = self.events_done_to.max(f.at() + 1);
                if let (Fault::Kill { player, .. }, false) = (&f, coalesced) {
                    self.roster.slot_mut(*player).phase = Phase::Down;
                }
                let end_s = if f.lasting().is_zero() || matches!(f, Fault::Kill { .. } | Fault::KillCoordinator { .. }) {
                    f64::INFINITY
                } else {
                    t + super::faults::wall(f.lasting(), self.cfg.params.time_scale).as_secs_f64()
                };
                let pairs = super::recovery::touching(&self.sc().graph, &f.players(self.sc().graph.players()));
                let overhead = self.telemetry.overhead_on(&self.sc().graph, &pairs);
                let mut r = FaultRecord::new(f, t, end_s, overhead);
                r.coalesced = coalesced;
                self.telemetry.faults.push(r);
            }
            // Its new process holds its streams from its Welcome on: it comes back continuing.
            Entry::Welcomed { id, incarnation, listen, pid, t, moved } => {
                self.replay_now = t;
                if let Some(f) = self.telemetry.kill_record(id) {
                    f.state_bytes += moved;
                }
                let slot = self.roster.slot_mut(id);
                (slot.listen, slot.pid, slot.phase) = (listen, pid, Phase::Resuming);
                if slot.incarnation != incarnation {
                    (slot.incarnation, slot.batches_seen, slot.acked_sent) = (incarnation, 0, 0);
                }
            }
            Entry::Checkpoint { id, outcome } => {
                if let Some(f) = self.telemetry.kill_record(id) {
                    f.checkpoint = Some(outcome);
                }
            }
            Entry::Rejoined { id, t, tick } => {
                self.replay_now = t;
                self.rejoined_at(id, tick)?;
            }
            Entry::Lost { stream, position } => {
                let sc = self.sc();
                let state = roster::restarted_stream(&sc.init[stream.index()], position, sc.scale0);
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

    /// Waits until every player the record knew as running is back (or a bound passes).
    pub(super) async fn await_resumed(&mut self) -> Result<(), CoordError> {
        let mut watch = super::clock::watcher();
        while !self.roster.resuming().is_empty() {
            self.next_watched(&mut watch, None::<&mut Progress>).await?;
        }
        Ok(())
    }
}
