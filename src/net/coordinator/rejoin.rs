//! Restarted players coming back: each gathers its own stream and its neighbours' from whoever
//! holds them (see `roster`), in any order of kills, registrations and answers; a stream that
//! survives nowhere starts again at full precision and its fault says `state_lost`.

use std::sync::atomic::Ordering;

use tokio::time::Instant;

use super::coord::Coord;
use super::intake::Registered;
use super::record::Entry;
use super::roster::{self, Phase, Rejoin, Source};
use super::CoordError;
use crate::core::game::Game;
use crate::core::id::PlayerId;
use crate::net::checkpoint::CheckpointOutcome;
use crate::net::proto::{self, ClockMode, Refusal, ToPlayer};
use crate::net::timeouts;
use crate::player::StreamState;

impl Coord<'_> {
    /// A restarted player registers: it starts gathering its streams.
    pub(super) async fn reregistered(&mut self, mut r: Registered) -> Result<(), CoordError> {
        if let Some(c) = r.reg.continuing {
            return self.continued(r, c).await;
        }
        if !self.roster.may_rejoin(r.id) {
            self.refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(id = %r.id, "registration for a player that is not down refused");
            let _ = r.writer.send_sealed(&mut r.sealer, &ToPlayer::Refused { code: Refusal::Registered }).await;
            return Ok(());
        }
        // Its new process may register before its old connection is seen closing.
        self.roster.holder_gone(r.id);
        tracing::info!(id = %r.id, pid = r.reg.pid, checkpoint = r.reg.checkpoint.is_some(), "player re-registered after a kill");
        let (id, listen, checkpoint) = (r.id, r.reg.listen.clone(), r.reg.checkpoint.take());
        self.attach(r);
        self.roster.slot_mut(id).phase = Phase::Rejoining(Box::new(Rejoin::new(listen, checkpoint, Instant::now())));
        self.advance_rejoins().await
    }

    /// A restarted player, welcomed and not ready yet, says what became of its checkpoint: its
    /// kill's row shows it.
    pub(super) fn checkpoint_used(&mut self, id: PlayerId, outcome: CheckpointOutcome) -> Result<(), CoordError> {
        if !matches!(self.roster.slot(id).phase, Phase::Welcomed) {
            tracing::warn!(%id, "checkpoint report from a player that is not restarting ignored");
            return Ok(());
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
        self.log(&Entry::Checkpoint { id, outcome })
    }

    /// A holder's answer for a stream some rejoin asked for.
    pub(super) async fn state_share(&mut self, from: PlayerId, stream: PlayerId, state: StreamState) -> Result<(), CoordError> {
        // A position past any the run reaches would win the "furthest along" choice and end the
        // rejoin in the restarted player's refusal.
        let max_position = self.cfg.setup.sampling().max_position();
        if stream.index() >= self.sc().graph.players() || state.xhat.len() != self.sc().game.dim() || state.next_k > max_position {
            tracing::warn!(%from, %stream, "state share that fits no stream of this run ignored");
            return Ok(());
        }
        self.share_bytes += proto::encode(&state).len() as u64;
        self.roster.answer(from, stream, &state);
        self.advance_rejoins().await
    }

    /// Moves every rejoin as far as it can go, until nothing changes: asks holders, takes
    /// checkpoints, gives up waiting, restarts lost streams, and welcomes those that are complete.
    pub(super) async fn advance_rejoins(&mut self) -> Result<(), CoordError> {
        loop {
            let mut welcomed = false;
            for i in self.roster.rejoining() {
                self.plan_rejoin(i).await?;
                if self.rejoin_complete(i) {
                    self.welcome_rejoined(i).await?;
                    welcomed = true;
                }
            }
            if !welcomed {
                return Ok(());
            }
        }
    }

    /// For every stream player i still needs and nobody is asked for: where it comes from.
    async fn plan_rejoin(&mut self, i: PlayerId) -> Result<(), CoordError> {
        let graph = self.sc().graph.clone();
        let needs: Vec<PlayerId> =
            std::iter::once(i).chain(graph.neighbors(i.index()).iter().map(|&(j, _)| PlayerId::from_index(j))).collect();
        let waited = self.roster.rejoin_mut(i).map(|r| r.since.elapsed()).unwrap_or_default();
        for s in needs {
            let r = self.roster.rejoin_mut(i).expect("rejoining");
            if r.got.contains_key(&s) || r.lost.contains(&s) || r.asked.get(&s).is_some_and(|a| !a.is_empty()) {
                continue;
            }
            match self.roster.source(&graph, s, self.cfg.checkpoints) {
                Source::Ask(holders) => {
                    self.roster.rejoin_mut(i).expect("rejoining").asked.insert(s, holders.clone());
                    for h in holders {
                        self.send(h, &ToPlayer::ShareState { stream: s }).await?;
                    }
                }
                Source::Checkpoint(state) => {
                    self.roster.rejoin_mut(i).expect("rejoining").got.insert(s, state);
                }
                Source::Wait if waited < timeouts::REJOIN_WAIT => {}
                Source::Wait | Source::Lost => {
                    let state = self.restarted(s)?;
                    let r = self.roster.rejoin_mut(i).expect("rejoining");
                    r.lost.push(s);
                    r.got.insert(s, state);
                    if self.refreshing && self.cfg.params.clock == ClockMode::Lockstep {
                        let after = self.cfg.params.refresh_after;
                        self.broadcast(&ToPlayer::RefreshAfter { after }).await?;
                    }
                }
            }
        }
        Ok(())
    }

    fn rejoin_complete(&mut self, i: PlayerId) -> bool {
        let graph = &self.cfg.setup.scenario.graph;
        let needs = 1 + graph.degree(i.index());
        let r = self.roster.rejoin_mut(i).expect("rejoining");
        r.got.len() == needs && r.asked.values().all(Vec::is_empty)
    }

    /// The state a lost stream starts again from: the owner's initial estimate at full precision,
    /// at a position past any the audit saw (and the audit forgets that stream's past beyond it).
    /// Every rejoin that needs it gets this same state.
    fn restarted(&mut self, s: PlayerId) -> Result<StreamState, CoordError> {
        if let Some(st) = self.restarted.get(&s) {
            return Ok(st.clone());
        }
        let position = match self.cfg.params.clock {
            // Lockstep keeps positions on ticks, so the neighbours' gating stays aligned.
            ClockMode::Lockstep => self.next_tick,
            ClockMode::Realtime => self.telemetry.positions[s.index()] + 1,
        };
        let sc = &self.cfg.setup.scenario;
        let state = roster::restarted_stream(&sc.init[s.index()], position, sc.scale0);
        self.telemetry.auditor.forget(s, position);
        tracing::warn!(stream = %s, position, "no copy of this stream survived anywhere: it starts again at full precision");
        if let Some(r) = self.telemetry.kill_record(s) {
            r.state_lost = true;
        }
        self.restarted.insert(s, state.clone());
        self.log(&Entry::Lost { stream: s, position })?;
        self.refreshing = self.cfg.params.refresh_after > 0;
        Ok(state)
    }

    /// After a stream was lost, each player (as it comes back) refreshes on saturation: the
    /// restarted estimate is far from the others', and the zoom-in scale could not follow.
    pub(super) async fn refresh_from_now(&mut self, id: PlayerId) -> Result<(), CoordError> {
        if self.refreshing && self.cfg.params.clock == ClockMode::Lockstep {
            let after = self.cfg.params.refresh_after;
            self.send(id, &ToPlayer::RefreshAfter { after }).await?;
        }
        Ok(())
    }

    async fn welcome_rejoined(&mut self, i: PlayerId) -> Result<(), CoordError> {
        let Phase::Rejoining(r) = std::mem::replace(&mut self.roster.slot_mut(i).phase, Phase::Welcomed) else {
            unreachable!("complete rejoins are rejoining")
        };
        // Its own stream was started again while it was down (a neighbour's rejoin found it lost
        // everywhere) if the copy gathered is still that restarted state: then it starts again too.
        let lost = r.lost.contains(&i) || self.restarted.get(&i).is_some_and(|st| r.got.get(&i) == Some(st));
        let recovery = roster::recovery(i, &r.got, lost, self.cfg.params.clock, self.next_tick, &self.cfg.setup.sampling());
        let moved = std::mem::take(&mut self.share_bytes) + proto::encode(&recovery).len() as u64;
        if let Some(f) = self.telemetry.kill_record(i) {
            f.state_bytes += moved;
        }
        tracing::info!(id = %i, lost = ?r.lost, "welcoming a restarted player");
        let slot = self.roster.slot(i);
        let entry =
            Entry::Welcomed { id: i, incarnation: slot.incarnation, listen: slot.listen.clone(), pid: slot.pid, t: self.now_s(), moved };
        self.log(&entry)?;
        let w = self.welcome(i, Some(recovery));
        self.send(i, &ToPlayer::Welcome(Box::new(w))).await?;
        for m in &r.held {
            self.send(i, m).await?;
        }
        self.refresh_from_now(i).await?;
        // Its neighbours with a process learn where it listens; those still rejoining will find
        // it in their own Welcome.
        for &(j, _) in self.sc().graph.neighbors(i.index()).to_vec().iter() {
            let j = PlayerId::from_index(j);
            if self.roster.holds(j) {
                self.send(j, &ToPlayer::PeerMoved { peer: i, addr: r.listen.clone() }).await?;
            }
        }
        Ok(())
    }
}
