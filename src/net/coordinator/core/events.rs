//! What a player's connection brings: its messages (batches, readiness, state shares, final
//! reports), its closing; and the core's ways of answering (sends, the record, the audit's repairs).

use super::{ConnId, CoordinatorCore, Output};
use crate::core::id::PlayerId;
use crate::net::audit::{Checked, Outcome};
use crate::net::coordinator::record::Entry;
use crate::net::coordinator::recovery;
use crate::net::coordinator::roster::{Phase, HELD_MAX};
use crate::net::coordinator::telemetry::Repair;
use crate::net::coordinator::CoordError;
use crate::net::printable;
use crate::net::proto::{PeerInfo, Recovery, Solved, ToCoordinator, ToPlayer, Welcome};
use crate::scenario::faults::Fault;

impl CoordinatorCore {
    pub(super) fn welcome(&self, id: PlayerId, recovery: Option<Recovery>) -> Welcome {
        let peers = self
            .sc()
            .graph
            .neighbors(id.index())
            .iter()
            .map(|&(j, _)| {
                let j = PlayerId::from_index(j);
                PeerInfo { id: j, addr: self.roster.slot(j).listen.clone() }
            })
            .collect();
        Welcome {
            scenario: self.sc().text.clone(),
            source: self.sc().source.clone(),
            digest: self.sc().digest(),
            peers,
            params: self.cfg.params,
            recovery,
            solved: self.solved(),
        }
    }

    /// A kind of one's own has its constants estimated and its equilibrium solved (n^3): each
    /// player takes the coordinator's rather than doing it again. The built-in kinds' are closed
    /// forms, and a Welcome does not grow with n for them.
    fn solved(&self) -> Option<Solved> {
        let setup = &self.cfg.setup;
        let kind = setup.scenario.game_kind.as_str();
        (!crate::scenario::games::BUILT_IN.contains(&kind))
            .then(|| Solved { ne: setup.ne.clone(), substeps: setup.scenario.substeps().and_then(|s| u32::try_from(s).ok()) })
    }

    /// To `id`'s connection, if it has one; a rejoining player gets its control messages right
    /// after its Welcome, since its process reads nothing else first.
    pub(super) fn send(&mut self, id: PlayerId, msg: &ToPlayer) {
        let slot = self.roster.slot_mut(id);
        if let Phase::Rejoining(r) = &mut slot.phase {
            // A clock's anchor is relative to when it is sent: its Welcome brings a fresh one.
            if matches!(msg, ToPlayer::Clock { .. }) {
                return;
            }
            if !matches!(msg, ToPlayer::Welcome(_) | ToPlayer::Refused { .. } | ToPlayer::Resumed { .. }) {
                if r.held.len() < HELD_MAX {
                    r.held.push(msg.clone());
                }
                return;
            }
        }
        if let Some(conn) = slot.conn {
            self.out.push_back(Output::Send { conn, msg: msg.clone() });
        }
    }

    pub(super) fn broadcast(&mut self, msg: &ToPlayer) {
        for id in self.roster.ids().collect::<Vec<_>>() {
            if self.roster.is_live(id) {
                self.send(id, msg);
            }
        }
    }

    /// `conn` is `id`'s connection from now on; the one it replaces is closed.
    pub(super) fn attach(&mut self, conn: ConnId, id: PlayerId, listen: String, pid: u32, incarnation: u64) {
        if let Some(old) = self.roster.attach(id, conn, listen, pid, incarnation).filter(|&old| old != conn) {
            self.out.push_back(Output::Close { conn: old });
        }
    }

    /// Into the record, when one is kept. A decision goes to the kernel before the coordinator
    /// acts on it (the shell flushes before any later output): one killed right after a Welcome
    /// still knows the process it welcomed, and where that process listens.
    pub(super) fn log(&mut self, e: Entry) {
        self.note(&e);
        if self.cfg.record {
            self.out.push_back(Output::Record(e));
        }
    }

    /// A message, or the end (`Err`), of connection `conn`: only the player's latest counts.
    pub(super) fn on_conn(&mut self, conn: ConnId, m: Result<ToCoordinator, String>) -> Result<(), CoordError> {
        let Some(id) = self.roster.ids().find(|&i| self.roster.slot(i).gen == Some(conn)) else { return Ok(()) };
        match m {
            Err(reason) => {
                self.connection_closed(id, &reason);
                Ok(())
            }
            Ok(m) => {
                self.heard.from(id, self.now);
                self.message(id, m)
            }
        }
    }

    /// A player's connection closed: expected after a kill; otherwise it is down until it comes
    /// back (a restart, or the same process re-registering) within --wait-bound.
    fn connection_closed(&mut self, id: PlayerId, e: &str) {
        if let Some(conn) = self.roster.slot_mut(id).conn.take() {
            self.out.push_back(Output::Close { conn });
        }
        if self.telemetry.finals[id.index()].is_some() {
            return;
        }
        let (tick, bound) = (self.next_tick, self.cfg.wait_bound);
        let due = self.due_back(std::time::Duration::ZERO);
        let slot = self.roster.slot_mut(id);
        if matches!(slot.phase, Phase::Dying) {
            tracing::info!(%id, "killed player connection closed, as expected");
        } else {
            tracing::warn!(%id, tick, ?bound, "player connection closed unexpectedly ({e}): waiting for it to come back");
            slot.due_back = Some((due, format!("player {id}'s connection closed unexpectedly at tick {tick} ({e})")));
        }
        slot.phase = Phase::Down;
        self.roster.holder_gone(id);
    }

    fn message(&mut self, id: PlayerId, m: ToCoordinator) -> Result<(), CoordError> {
        match m {
            ToCoordinator::Batch(b) => self.batch(id, b),
            ToCoordinator::Ready { .. } => {
                if let Phase::Welcomed = self.roster.slot(id).phase {
                    self.roster.slot_mut(id).phase = Phase::Live;
                    self.roster.slot_mut(id).due_back = None;
                    self.rejoined_at(id, self.next_tick);
                    self.advance_rejoins();
                }
            }
            ToCoordinator::StateShare { stream, state, proven, proven_to } => self.state_share(id, stream, state, proven, proven_to),
            ToCoordinator::Restarted { checkpoint } => self.checkpoint_used(id, checkpoint),
            ToCoordinator::Final(f) => self
                .telemetry
                .final_report(id, *f)
                .map_err(|reason| CoordError::PlayerFailed { id, reason: format!("bad final report: {reason}") })?,
            ToCoordinator::Failed { reason } => return Err(CoordError::PlayerFailed { id, reason: printable(&reason, 300) }),
            ToCoordinator::Alive { seq, done, mut waiting_on } => {
                // Only its neighbours can hold it up; anything else is not worth a log line.
                let g = &self.sc().graph;
                waiting_on.retain(|j| g.neighbors(id.index()).iter().any(|&(k, _)| k == j.index()));
                waiting_on.truncate(g.degree(id.index()));
                self.heard.alive(id, seq, done, waiting_on)
            }
            ToCoordinator::CopyReset { owner, from } => {
                self.log(Entry::CopyReset { holder: id, owner, from });
                self.telemetry.auditor.forget_copies(id, owner, from);
            }
            ToCoordinator::Register { .. } => tracing::warn!(%id, "registration on an open connection ignored"),
        }
        Ok(())
    }

    /// A batch from `id`'s process: once (a batch sent again after a restart is known by its
    /// number), into the record, then into the telemetry and the audit. A replayed batch comes
    /// here too, at its recorded time.
    pub(super) fn batch(&mut self, id: PlayerId, b: Box<crate::net::proto::Batch>) {
        let slot = self.roster.slot_mut(id);
        if b.seq != 0 && b.seq <= slot.batches_seen {
            return;
        }
        slot.batches_seen = slot.batches_seen.max(b.seq);
        let incarnation = slot.incarnation;
        let t = self.now_s();
        let checks = if self.cfg.record {
            let checks = self.telemetry.batch(id, (*b).clone());
            let e = Entry::Batch { from: id, incarnation, t, batch: b };
            self.note(&e);
            self.out.push_back(Output::Record(e));
            checks
        } else {
            self.telemetry.batch(id, *b)
        };
        self.checked(checks);
    }

    /// A restarted player is back at `tick`: its kills (with any coalesced into them) are over.
    pub(super) fn rejoined_at(&mut self, id: PlayerId, tick: u64) {
        let now = self.now_s();
        self.log(Entry::Rejoined { id, t: now, tick });
        let pairs = self.recovery_pairs(&[id]);
        for r in self.telemetry.faults.iter_mut().filter(|r| r.ongoing() && matches!(r.fault, Fault::Kill { player, .. } if player == id)) {
            r.end(tick, now, pairs.clone());
        }
    }

    /// The copies touching `players`, each with the position its owner's stream is at now.
    pub(super) fn recovery_pairs(&self, players: &[PlayerId]) -> Vec<(PlayerId, PlayerId, u64)> {
        let g = &self.sc().graph;
        recovery::touching(g, players).into_iter().map(|(h, o)| (h, o, self.telemetry.done[o.index()])).collect()
    }

    /// The audit's resolved checks: order a repair for a diverged copy, follow recoveries.
    fn checked(&mut self, checks: Vec<Checked>) {
        let now = self.now_s();
        for c in checks {
            let pair = (c.holder, c.owner);
            match c.outcome {
                Outcome::Agreed => self.repairing.retain(|p| *p != pair),
                Outcome::Diverged if !self.repairing.contains(&pair) => {
                    tracing::warn!(holder = %c.holder, owner = %c.owner, next_k = c.next_k, "copy diverged from its owner: ordering a repair");
                    self.repairing.push(pair);
                    self.telemetry.repairs.push(Repair { tick: c.tick, holder: c.holder, owner: c.owner });
                    self.send(c.owner, &ToPlayer::Repair { peer: c.holder });
                    self.refresh_after_divergence();
                }
                Outcome::Diverged => {}
            }
            let g = &self.cfg.setup.scenario.graph;
            for i in 0..self.telemetry.faults.len() {
                let pairs = recovery::touching(g, &self.telemetry.faults[i].fault.players(g.players()));
                let overhead = self.telemetry.overhead_on(g, &pairs);
                self.telemetry.faults[i].checked(&c, now, overhead);
            }
        }
    }
}
