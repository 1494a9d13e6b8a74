//! Carrying out the fault schedule at its ticks: each fault's steps (link commands, process
//! faults for the launcher, the coordinator's own kill), its record, and the ends of faults
//! whose time is over.

use std::sync::atomic::Ordering;

use tokio::time::Instant;

use super::coord::Coord;
use super::faults::{self, Step};
use super::record::Entry;
use super::recovery::{self, FaultRecord};
use super::roster::Phase;
use super::{CoordError, ProcFault};
use crate::core::id::PlayerId;
use crate::net::proto::ToPlayer;
use crate::net::timeouts;
use crate::scenario::faults::{Fault, Target};

impl Coord<'_> {
    /// Faults and test resets scheduled at tick k, each once.
    pub(super) async fn tick_events(&mut self, k: u64) -> Result<(), CoordError> {
        while self.events_done_to <= k {
            let at = self.events_done_to;
            self.events_done_to += 1;
            self.start_faults(at).await?;
            for r in self.cfg.resets.iter().filter(|r| r.at == at).copied().collect::<Vec<_>>() {
                tracing::info!(player = %r.player, peer = %r.peer, at, "resetting link");
                self.send(r.player, &ToPlayer::ResetLink { peer: r.peer }).await?;
            }
        }
        Ok(())
    }

    async fn start_faults(&mut self, k: u64) -> Result<(), CoordError> {
        let mut due: Vec<(usize, Fault)> = self.sc().faults.iter().cloned().enumerate().filter(|(_, f)| f.at() == k).collect();
        // The coordinator's own kill comes last: the others of its tick are carried out first.
        due.sort_by_key(|(_, f)| matches!(f, Fault::KillCoordinator { .. }));
        for (index, f) in due.clone() {
            let start_s = self.now_s();
            tracing::info!(kind = f.name(), target = %f.target(), k, "fault starts");
            let player = f.players(self.sc().graph.players())[0];
            let neighbour = PlayerId::from_index(self.sc().graph.neighbors(player.index())[0].0);
            let listen = self.roster.slot(player).listen.clone();
            let mut coalesced = false;
            for step in faults::steps(&f, self.cfg.params.time_scale, &listen, neighbour, &self.sc().digest()) {
                match step {
                    Step::Dying(id) => {
                        coalesced = !self.dying(id);
                        if let (false, Fault::Kill { down, .. }) = (coalesced, &f) {
                            let due = Instant::now() + faults::wall(*down, self.cfg.params.time_scale) + self.cfg.wait_bound;
                            self.roster.slot_mut(id).due_back = Some((due, format!("player {id} was killed at tick {k}")));
                        }
                    }
                    // A kill of a player already down has no process to kill: nothing to do.
                    Step::Process(_) if coalesced => {}
                    Step::Process(ProcFault::KillCoordinator { restart_after }) => {
                        // Recorded first, so the coordinator that resumes knows it happened;
                        // another kill of the coordinator at this tick is coalesced into it.
                        self.push_fault(index, f.clone(), start_s, false)?;
                        for (j, g) in due.iter().filter(|(j, g)| *j != index && matches!(g, Fault::KillCoordinator { .. })) {
                            self.push_fault(*j, g.clone(), start_s, true)?;
                        }
                        self.flush_record().await?;
                        return self.be_killed(restart_after).await;
                    }
                    Step::Process(p) => {
                        if let Some(tx) = &self.cfg.proc_faults {
                            if matches!(p, ProcFault::Garbage { .. }) {
                                // Counted down by the launcher when the flood is over.
                                self.cfg.pending_floods.fetch_add(1, Ordering::SeqCst);
                            }
                            let _ = tx.send(p);
                        }
                    }
                    Step::Link { to, peer, fault } => self.send(to, &ToPlayer::LinkFault { peer, fault }).await?,
                }
            }
            self.push_fault(index, f, start_s, coalesced)?;
        }
        Ok(())
    }

    /// The fault record of the scenario's fault `index`, into the telemetry and the record.
    fn push_fault(&mut self, index: usize, f: Fault, start_s: f64, coalesced: bool) -> Result<(), CoordError> {
        let lasting = faults::wall(f.lasting(), self.cfg.params.time_scale).as_secs_f64();
        let end_s = if matches!(f, Fault::Kill { .. } | Fault::KillCoordinator { .. }) { f64::INFINITY } else { start_s + lasting };
        let pairs: Vec<_> = recovery::touching(&self.sc().graph, &f.players(self.sc().graph.players()));
        let overhead = self.telemetry.overhead_on(&self.sc().graph, &pairs);
        let mut record = FaultRecord::new(f, start_s, end_s, overhead);
        record.coalesced = coalesced;
        self.telemetry.faults.push(record);
        self.log(&Entry::Fault { index: index as u32, t: start_s, coalesced })
    }

    /// Asks the launcher for this process's own SIGKILL and holds the clock until it comes.
    async fn be_killed(&mut self, restart_after: std::time::Duration) -> Result<(), CoordError> {
        let Some(tx) = &self.cfg.proc_faults else {
            return Err(CoordError::Fault {
                kind: "kill",
                target: Target::Coordinator,
                why: "it needs the launcher; use qnash run".into(),
            });
        };
        tracing::warn!(?restart_after, tick = self.next_tick, "fault: the coordinator asks to be killed");
        let _ = tx.send(ProcFault::KillCoordinator { restart_after });
        self.wait_until(Instant::now() + timeouts::BE_KILLED).await?;
        Err(CoordError::Timeout { what: "the launcher to kill the coordinator".into() })
    }

    /// A kill: a player with a process (live, or still rejoining) is about to lose it; a player
    /// already down or dying stays so, and the kill is coalesced into the earlier one (false).
    fn dying(&mut self, id: PlayerId) -> bool {
        let slot = self.roster.slot_mut(id);
        if matches!(slot.phase, Phase::Down | Phase::Dying) {
            tracing::warn!(%id, "kill of a player that is already down: coalesced into the earlier kill");
            return false;
        }
        slot.phase = Phase::Dying;
        self.roster.holder_gone(id);
        true
    }

    /// Time-bound faults whose wall time is over end now.
    pub(super) fn end_faults(&mut self) {
        let (now, tick) = (self.now_s(), self.next_tick);
        for i in 0..self.telemetry.faults.len() {
            let r = &self.telemetry.faults[i];
            if r.ongoing() && now >= r.end_s {
                let pairs = self.recovery_pairs(&r.fault.players(self.sc().graph.players()));
                self.telemetry.faults[i].end(tick, now, pairs);
            }
        }
    }
}
