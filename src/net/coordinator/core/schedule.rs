//! Carrying out the fault schedule at its ticks: each fault's steps (link commands, process
//! faults for the launcher, the coordinator's own kill), its record, and the ends of faults
//! whose time is over.

use super::stage::Stage;
use super::{CoordinatorCore, Output};
use crate::core::id::PlayerId;
use crate::net::coordinator::faults::{self, Step};
use crate::net::coordinator::record::Entry;
use crate::net::coordinator::recovery::{self, FaultRecord};
use crate::net::coordinator::roster::Phase;
use crate::net::coordinator::{CoordError, ProcFault};
use crate::net::proto::ToPlayer;
use crate::net::timeouts;
use crate::scenario::faults::{Fault, Target};

impl CoordinatorCore {
    /// Faults and test resets scheduled up to tick k, each once.
    pub(super) fn tick_events(&mut self, k: u64) -> Result<(), CoordError> {
        while self.events_done_to <= k {
            let at = self.events_done_to;
            self.events_done_to += 1;
            self.start_faults(at)?;
            if matches!(self.stage, Stage::BeKilled { .. }) {
                return Ok(());
            }
            for r in self.cfg.resets.iter().filter(|r| r.at == at).copied().collect::<Vec<_>>() {
                tracing::info!(player = %r.player, peer = %r.peer, at, "resetting link");
                self.send(r.player, &ToPlayer::ResetLink { peer: r.peer });
            }
        }
        Ok(())
    }

    fn start_faults(&mut self, k: u64) -> Result<(), CoordError> {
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
                            let due = self.due_back(faults::wall(*down, self.cfg.params.time_scale));
                            self.roster.slot_mut(id).due_back = Some((due, format!("player {id} was killed at tick {k}")));
                        }
                    }
                    // A kill of a player already down has no process to kill: nothing to do.
                    Step::Process(_) if coalesced => {}
                    Step::Process(ProcFault::KillCoordinator { restart_after }) => {
                        // Recorded first, so the coordinator that resumes knows it happened;
                        // another kill of the coordinator at this tick is coalesced into it.
                        self.push_fault(index, f.clone(), start_s, false);
                        for (j, g) in due.iter().filter(|(j, g)| *j != index && matches!(g, Fault::KillCoordinator { .. })) {
                            self.push_fault(*j, g.clone(), start_s, true);
                        }
                        return self.be_killed(restart_after);
                    }
                    Step::Process(p) => {
                        if self.cfg.launcher {
                            if matches!(p, ProcFault::Garbage { .. }) {
                                // Reported done by the launcher when the flood is over.
                                self.floods += 1;
                            }
                            self.out.push_back(Output::Proc(p));
                        }
                    }
                    Step::Link { to, peer, fault } => self.send(to, &ToPlayer::LinkFault { peer, fault }),
                }
            }
            self.push_fault(index, f, start_s, coalesced);
        }
        Ok(())
    }

    /// The fault record of the scenario's fault `index`, into the telemetry and the record.
    fn push_fault(&mut self, index: usize, f: Fault, start_s: f64, coalesced: bool) {
        let tick = self.next_tick;
        self.fault_record(f, start_s, coalesced, tick);
        self.log(Entry::Fault { index: index as u32, t: start_s, tick, coalesced });
    }

    /// A fault started at `start_s`, live or in a replayed record: its end is the one
    /// `recovery::fault_end_s` computes, and one that lasts no time (a garbage flood) is over
    /// at once, at `tick`.
    pub(super) fn fault_record(&mut self, f: Fault, start_s: f64, coalesced: bool, tick: u64) {
        let end_s = recovery::fault_end_s(&f, start_s, self.cfg.params.time_scale);
        let players = f.players(self.sc().graph.players());
        let pairs: Vec<_> = recovery::touching(&self.sc().graph, &players);
        let overhead = self.telemetry.overhead_on(&self.sc().graph, &pairs);
        let mut record = FaultRecord::new(f, start_s, end_s, overhead);
        record.coalesced = coalesced;
        if start_s >= end_s {
            record.end(tick, start_s, self.recovery_pairs(&players));
        }
        self.telemetry.faults.push(record);
    }

    /// Asks the launcher for this process's own SIGKILL and holds the clock until it comes.
    fn be_killed(&mut self, restart_after: std::time::Duration) -> Result<(), CoordError> {
        if !self.cfg.launcher {
            return Err(CoordError::Fault {
                kind: "kill",
                target: Target::Coordinator,
                why: "it needs the launcher; use qnash run".into(),
            });
        }
        tracing::warn!(?restart_after, tick = self.next_tick, "fault: the coordinator asks to be killed");
        self.out.push_back(Output::Proc(ProcFault::KillCoordinator { restart_after }));
        self.stage = Stage::BeKilled { deadline: self.now + timeouts::BE_KILLED };
        // Only the record is kept going: nothing is judged while the clock is held for the kill.
        self.watch_at = None;
        self.flush_at = Some(self.now + timeouts::WATCH);
        Ok(())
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

    /// Time-bound faults whose time is over end now.
    pub(super) fn end_faults(&mut self) {
        self.end_faults_by(self.now_s());
    }

    /// The faults whose time is up by `by` (real time: the due time of the tick being walked,
    /// which a walk of overdue ticks reaches after `now`) end at the tick the clock is at.
    pub(super) fn end_faults_by(&mut self, by: f64) {
        for i in 0..self.telemetry.faults.len() {
            let r = &self.telemetry.faults[i];
            if r.ongoing() && by >= r.end_s {
                self.end_fault(i, self.next_tick);
            }
        }
    }

    /// Fault record `i` is over at `tick`, now: from here every copy touching it must agree
    /// again. Recorded, so a resumed coordinator ends it alike.
    pub(super) fn end_fault(&mut self, i: usize, tick: u64) {
        let Some(r) = self.telemetry.faults.get(i) else { return };
        let pairs = self.recovery_pairs(&r.fault.players(self.sc().graph.players()));
        let now = self.now_s();
        self.telemetry.faults[i].end(tick, now, pairs);
        self.log(Entry::FaultEnded { record: i as u32, t: now, tick });
    }
}
