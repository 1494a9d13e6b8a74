//! Restarted players coming back: each gathers its own stream and its neighbours' from whoever
//! holds them (see `roster`), in any order of kills, registrations and answers; a stream that
//! survives nowhere starts again at full precision and its fault says `state_lost`.

use super::{ConnId, CoordinatorCore};
use crate::core::id::PlayerId;
use crate::net::checkpoint::CheckpointOutcome;
use crate::net::coordinator::record::Entry;
use crate::net::coordinator::roster::{self, Offer, Phase, Rejoin, Source};
use crate::net::coordinator::CoordError;
use crate::net::proto::{self, ClockMode, Refusal, Registration, ToPlayer};
use crate::net::timeouts;
use crate::player::StreamState;

impl CoordinatorCore {
    /// A restarted player registers: it starts gathering its streams.
    pub(super) fn reregistered(&mut self, conn: ConnId, id: PlayerId, mut reg: Registration) -> Result<(), CoordError> {
        if let Some(c) = reg.continuing {
            return self.continued(conn, id, reg, c);
        }
        if !self.roster.may_rejoin(id) {
            self.refuse(conn, id, Refusal::Registered, "registration for a player that is not down refused");
            return Ok(());
        }
        // Its new process may register before its old connection is seen closing.
        self.roster.holder_gone(id);
        tracing::info!(%id, pid = reg.pid, checkpoint = reg.checkpoint.is_some(), "player re-registered after a kill");
        let (listen, checkpoint) = (reg.listen.clone(), reg.checkpoint.take());
        self.attach(conn, id, reg.listen, reg.pid, reg.incarnation);
        self.roster.slot_mut(id).phase = Phase::Rejoining(Box::new(Rejoin::new(listen, checkpoint, self.now)));
        self.advance_rejoins();
        Ok(())
    }

    /// A restarted player, welcomed and not ready yet, says what became of its checkpoint: its
    /// kill's row shows it.
    pub(super) fn checkpoint_used(&mut self, id: PlayerId, outcome: CheckpointOutcome) {
        if !matches!(self.roster.slot(id).phase, Phase::Welcomed) {
            tracing::warn!(%id, "checkpoint report from a player that is not restarting ignored");
            return;
        }
        let outcome = match outcome {
            CheckpointOutcome::Refused(e) => CheckpointOutcome::Refused(e.bounded()),
            o => o,
        };
        if let CheckpointOutcome::Refused(e) = &outcome {
            tracing::warn!(%id, reason = %e, "the restarted player refused its checkpoint: rebuilt from its neighbours' copies");
        }
        if let Some(r) = self.telemetry.kill_record(id) {
            r.checkpoint = Some(outcome.clone());
        }
        self.log(Entry::Checkpoint { id, outcome });
    }

    /// A holder's answer for a stream some rejoin asked for.
    pub(super) fn state_share(&mut self, from: PlayerId, stream: PlayerId, state: StreamState, proven: bool, proven_to: u64) {
        // A position past any the run reaches would win the "furthest along" choice and end the
        // rejoin in the restarted player's refusal.
        let max_position = self.cfg.setup.sampling().max_position();
        if stream.index() >= self.sc().graph.players() || state.xhat.len() != self.sc().game.dim() || state.next_k > max_position {
            tracing::warn!(%from, %stream, "state share that fits no stream of this run ignored");
            return;
        }
        self.share_bytes += proto::encode(&state).len() as u64;
        let proven_to = proven_to.min(state.next_k);
        // The audit saw this copy diverge, and nothing agreed since: forged or flipped frames
        // the tags had not caught yet.
        let proven = proven && !self.telemetry.auditor.unrepaired(from, stream);
        self.roster.answer(&Offer { holder: from, state, proven, proven_to }, stream);
        self.advance_rejoins();
    }

    /// Moves every rejoin as far as it can go, until nothing changes: asks holders, takes
    /// checkpoints, gives up waiting, restarts lost streams, and welcomes those that are complete.
    pub(super) fn advance_rejoins(&mut self) {
        loop {
            let mut welcomed = false;
            for i in self.roster.rejoining() {
                self.plan_rejoin(i);
                if self.rejoin_complete(i) {
                    self.welcome_rejoined(i);
                    welcomed = true;
                }
            }
            if !welcomed {
                return;
            }
        }
    }

    /// For every stream player i still needs and nobody is asked for: where it comes from.
    fn plan_rejoin(&mut self, i: PlayerId) {
        let graph = self.sc().graph.clone();
        let needs: Vec<PlayerId> =
            std::iter::once(i).chain(graph.neighbors(i.index()).iter().map(|&(j, _)| PlayerId::from_index(j))).collect();
        let now = self.now;
        let waited = self.roster.rejoin_mut(i).map(|r| now.saturating_sub(r.since)).unwrap_or_default();
        for s in needs {
            let Some(r) = self.roster.rejoin_mut(i) else { return };
            if r.got.contains_key(&s) || r.lost.contains(&s) || r.asked.get(&s).is_some_and(|a| !a.is_empty()) {
                continue;
            }
            let source = self.roster.source(&graph, s, self.cfg.checkpoints);
            let Some(r) = self.roster.rejoin_mut(i) else { return };
            match source {
                Source::Ask(holders) => {
                    r.asked.insert(s, holders.clone());
                    for h in holders {
                        self.send(h, &ToPlayer::ShareState { stream: s });
                    }
                }
                Source::Checkpoint(state) => {
                    r.own_unchecked |= s == i;
                    r.from_checkpoint.push(s);
                    r.got.insert(s, state);
                }
                Source::Wait if waited < timeouts::REJOIN_WAIT => {}
                Source::Wait | Source::Lost => {
                    let state = self.restarted(s);
                    let Some(r) = self.roster.rejoin_mut(i) else { return };
                    r.lost.push(s);
                    r.got.insert(s, state);
                    if self.refreshing && self.cfg.params.clock == ClockMode::Lockstep {
                        let after = self.cfg.params.refresh_after;
                        self.broadcast(&ToPlayer::RefreshAfter { after });
                    }
                }
            }
        }
    }

    fn rejoin_complete(&mut self, i: PlayerId) -> bool {
        let graph = &self.cfg.setup.scenario.graph;
        let needs = 1 + graph.degree(i.index());
        self.roster.rejoin_mut(i).is_some_and(|r| r.got.len() == needs && r.asked.values().all(Vec::is_empty))
    }

    /// The state a lost stream starts again from: the owner's initial estimate at full precision,
    /// at a position past any the audit saw (and the audit forgets that stream's past beyond it).
    /// Every rejoin that needs it gets this same state.
    fn restarted(&mut self, s: PlayerId) -> StreamState {
        if let Some(st) = self.restarted.get(&s) {
            return st.clone();
        }
        let position = match self.cfg.params.clock {
            // Lockstep keeps positions on ticks, so the neighbours' gating stays aligned.
            ClockMode::Lockstep => self.next_tick,
            ClockMode::Realtime => self.telemetry.positions[s.index()] + 1,
        };
        let sc = &self.cfg.setup.scenario;
        let state = roster::restarted_stream(&sc.init.row(s.index()), position, sc.scale0);
        self.telemetry.auditor.forget(s, position);
        tracing::warn!(stream = %s, position, "no copy of this stream survived anywhere: it starts again at full precision");
        if let Some(r) = self.telemetry.kill_record(s) {
            r.state_lost = true;
        }
        self.restarted.insert(s, state.clone());
        self.log(Entry::Lost { stream: s, position });
        self.refreshing = self.cfg.params.refresh_after > 0;
        state
    }

    /// A copy diverged (a tampered frame was applied before its tag, say): its holder integrated
    /// estimates its owner never sent, so in lockstep, as after a lost stream, every player
    /// refreshes on saturation from now on; the zoom-in scale could not follow the perturbation.
    /// A replayed record finds the same divergences, so a resumed coordinator knows it too.
    pub(super) fn refresh_after_divergence(&mut self) {
        if self.refreshing || self.cfg.params.refresh_after == 0 || self.cfg.params.clock != ClockMode::Lockstep {
            return;
        }
        self.refreshing = true;
        let after = self.cfg.params.refresh_after;
        self.broadcast(&ToPlayer::RefreshAfter { after });
    }

    /// After a stream was lost, each player (as it comes back) refreshes on saturation: the
    /// restarted estimate is far from the others', and the zoom-in scale could not follow.
    pub(super) fn refresh_from_now(&mut self, id: PlayerId) {
        if self.refreshing && self.cfg.params.clock == ClockMode::Lockstep {
            let after = self.cfg.params.refresh_after;
            self.send(id, &ToPlayer::RefreshAfter { after });
        }
    }

    /// A repair ordered of `i`'s dead process, or with it as the holder, died with it. A
    /// neighbour's copy of its stream that the audit saw diverge, with nothing agreeing since,
    /// is repaired by its new process now: the next check that would order it may never come
    /// (the run can end first). Its own copies are new.
    pub(super) fn repairs_after_restart(&mut self, i: PlayerId) {
        self.repairing.retain(|&(h, o)| h != i && o != i);
        for &(j, _) in self.sc().graph.neighbors(i.index()).to_vec().iter() {
            let j = PlayerId::from_index(j);
            if self.telemetry.auditor.unrepaired(j, i) {
                tracing::warn!(holder = %j, owner = %i, "a copy of a restarted player's stream diverged before: ordering its repair");
                self.repairing.push((j, i));
                self.send(i, &ToPlayer::Repair { peer: j });
            }
        }
    }

    /// Player `i` is welcomed with `handed`, streams from their owners' checkpoints: they stay
    /// unchecked until their owners are welcomed, and its own is checked from now on.
    pub(super) fn handed_out(&mut self, i: PlayerId, handed: &[(PlayerId, StreamState)]) {
        self.unchecked.remove(&i);
        self.unchecked.extend(handed.iter().cloned());
    }

    fn welcome_rejoined(&mut self, i: PlayerId) {
        let Phase::Rejoining(r) = std::mem::replace(&mut self.roster.slot_mut(i).phase, Phase::Welcomed) else { return };
        // Its own stream was started again while it was down (a neighbour's rejoin found it lost
        // everywhere) if the copy gathered is still that restarted state: then it starts again too.
        let lost = r.lost.contains(&i) || self.restarted.get(&i).is_some_and(|st| r.got.get(&i) == Some(st));
        // A neighbour's copy equal to its own checkpoint came from that checkpoint if the stream
        // was handed out from it since: it vouches for nothing.
        let unchecked = r.own_unchecked || self.unchecked.get(&i).is_some_and(|st| r.got.get(&i) == Some(st));
        let recovery = roster::recovery(i, &r, lost, !unchecked, self.cfg.params.clock, self.next_tick, &self.cfg.setup.sampling());
        let handed: Vec<(PlayerId, StreamState)> = r.from_checkpoint.iter().filter(|&&s| s != i).map(|&s| (s, r.got[&s].clone())).collect();
        self.handed_out(i, &handed);
        let moved = std::mem::take(&mut self.share_bytes) + proto::encode(&recovery).len() as u64;
        if let Some(f) = self.telemetry.kill_record(i) {
            f.state_bytes += moved;
        }
        tracing::info!(id = %i, lost = ?r.lost, "welcoming a restarted player");
        let slot = self.roster.slot(i);
        let (incarnation, listen, pid, t) = (slot.incarnation, slot.listen.clone(), slot.pid, self.now_s());
        let entry = Entry::Welcomed { id: i, incarnation, listen, pid, t, moved, unchecked: handed };
        self.log(entry);
        let w = self.welcome(i, Some(recovery));
        self.send(i, &ToPlayer::Welcome(Box::new(w)));
        for m in &r.held {
            self.send(i, m);
        }
        if let Some(clock) = self.clock_msg() {
            self.send(i, &clock);
        }
        self.repairs_after_restart(i);
        self.refresh_from_now(i);
        // Its neighbours with a process learn where it listens; those still rejoining will find
        // it in their own Welcome.
        for &(j, _) in self.sc().graph.neighbors(i.index()).to_vec().iter() {
            let j = PlayerId::from_index(j);
            if self.roster.holds(j) {
                self.send(j, &ToPlayer::PeerMoved { peer: i, addr: r.listen.clone() });
            }
        }
    }
}
