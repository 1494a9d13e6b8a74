//! The launcher's and the kernel's part, in the world: process faults the coordinator core asks
//! for, a coordinator's resume from the record its predecessor wrote, and the end of the run
//! turned into the summary `qnash run` would have written.

use std::time::Duration;

use super::pipes::Conn;
use super::run::Ran;
use super::world::{End, Ev, World};
use crate::core::id::PlayerId;
use crate::net::coordinator::{ConnId, CoordinatorCore, Input, ProcFault};
use crate::report::network;

impl World<'_> {
    pub(super) fn proc_fault(&mut self, f: ProcFault) {
        let now = self.q.now();
        match f {
            // As the launcher does: a kill of a player already down is coalesced (its restart
            // moves to the later time), and damage is done just before the one restart.
            ProcFault::Kill { id, restart_after, damage } => {
                let due = now + restart_after;
                let slot = &mut self.slots[id.index()];
                if damage.is_some() {
                    slot.damage = damage;
                }
                slot.down_until = Some(slot.down_until.map_or(due, |d| d.max(due)));
                self.kill_player(id);
                self.q.at(due, Ev::Restart(id));
            }
            ProcFault::KillCoordinator { restart_after } => {
                let me = End::Coordinator(self.coord_incarnation);
                for c in self.pipes.of(me) {
                    self.close(c, me);
                }
                self.coord = None;
                self.coord_armed.set(None);
                self.q.at(now + restart_after, Ev::ResumeCoordinator);
            }
            ProcFault::Pause { id, lasting } => {
                let s = &mut self.slots[id.index()];
                s.paused_until = s.paused_until.max(now + lasting);
            }
            ProcFault::Garbage { id, digest, connections, seed, neighbour, .. } => self.garbage(id, &digest, connections, seed, neighbour),
            ProcFault::OsCut { i, j, lasting } => {
                let until = now + lasting;
                if let (Some(a), Some(b)) = (self.player_end(i), self.player_end(j)) {
                    for (c, _) in self.pipes.between(a, b) {
                        self.pipes.hold(c, a, until);
                        self.pipes.hold(c, b, until);
                    }
                }
                self.cut_until.push((i.min(j), i.max(j), until));
            }
        }
    }

    /// A restart that is due: the checkpoint damaged as the kill said, then a fresh process.
    pub(super) fn restart(&mut self, id: PlayerId) {
        let now = self.q.now();
        let slot = &mut self.slots[id.index()];
        if slot.down_until.is_some_and(|d| d > now) || slot.node.is_some() {
            return;
        }
        slot.down_until = None;
        if let Some(how) = slot.damage.take() {
            slot.checkpoint = slot.checkpoint.take().and_then(|bytes| crate::net::checkpoint::damage(bytes, how).ok());
        }
        self.start_player(id, true);
    }

    /// The process is gone: its sockets close (its peers hear of it), its timers with it.
    pub(super) fn kill_player(&mut self, id: PlayerId) {
        let Some(me) = self.player_end(id) else { return };
        for c in self.pipes.of(me) {
            self.close(c, me);
        }
        let s = &mut self.slots[id.index()];
        s.node = None;
        s.armed.set(None);
        s.paused_until = Duration::ZERO;
    }

    /// `connections` bad connections to the player's port, each with the bytes the process
    /// fault's flood writes; done once they are all delivered.
    fn garbage(&mut self, id: PlayerId, digest: &str, connections: u32, seed: u64, neighbour: PlayerId) {
        let mut rng = crate::core::rng::SplitMix64::new(seed);
        let mut last = self.q.now();
        for i in 0..connections {
            let parts = crate::net::garbage::attempt(i, &mut rng, digest, id, neighbour);
            let Some(to) = self.player_end(id) else { break };
            let conn = self.pipes.open(End::Forger, to);
            self.accepted(id, conn);
            for p in parts {
                if let Some((at, to, bytes)) = self.pipes.send(conn, End::Forger, p, self.q.now()) {
                    last = last.max(at);
                    self.q.at(at, Ev::Chunk { conn, to, bytes });
                }
            }
            self.close(conn, End::Forger);
        }
        self.q.at(last, Ev::FloodDone);
    }

    /// A new coordinator process: the record its predecessor wrote, replayed with every output
    /// dropped, then live; players find it again through their re-registration.
    pub(super) fn resume_coordinator(&mut self) {
        self.coord_incarnation += 1;
        let now = self.q.now();
        let replayed = |record: &[crate::net::coordinator::Entry]| {
            let mut core = CoordinatorCore::new(self.core_config(), now);
            for e in record.iter().cloned() {
                core.handle(Input::Replay(e), now);
                while core.poll().is_some() {}
            }
            core.handle(Input::Resume, now);
            core.take_samples();
            core
        };
        let core = replayed(&self.record);
        if core.snapshot() != replayed(&self.whole_record).snapshot() {
            let at = now.as_secs_f64();
            self.failures
                .push(format!("at {at:.3} s a resume from the compacted record built another state than one from the whole record"));
        }
        self.coord = Some(core);
        self.drain_coordinator();
        for i in 0..self.slots.len() {
            let id = PlayerId::from_index(i);
            self.feed_node(id, |n, _| n.coordinator_back());
        }
    }

    /// The coordinator's end, as `qnash run` would have reported it.
    pub(super) fn finish(mut self) -> Ran {
        let core = self.coord.take().expect("the run ended in a live coordinator");
        let (summary, status, error) = match core.outcome() {
            Ok(net) => {
                let mut summary = crate::report::summary::summarize(self.setup, &net.record);
                let figures = network::figures(self.setup, &net);
                let status = i32::from(figures.verdict.exit_code());
                summary.net = Some(figures);
                (super::campaign::as_value(&summary), status, String::new())
            }
            Err(a) => {
                let reason = a.error.to_string();
                let v = super::campaign::as_value(&network::incomplete(self.setup, &reason, &a.partial));
                (v, 4, reason)
            }
        };
        Ran {
            summary,
            status: Some(status),
            error,
            started: self.clock_started.is_some(),
            stopped_after: self.stopped_after,
            failures: std::mem::take(&mut self.failures),
            virtual_s: self.q.now().as_secs_f64(),
            events: self.events,
        }
    }

    /// A coordinator connection the world opened for a player (its registration).
    pub(super) fn coordinator_conn(&mut self, from: End) -> Option<Conn> {
        self.coord.as_ref()?;
        Some(self.pipes.open(from, End::Coordinator(self.coord_incarnation)))
    }

    pub(super) fn registered(&mut self, conn: Conn, id: PlayerId, reg: Box<crate::net::proto::Registration>) {
        self.feed_coordinator(Input::Registered { conn: ConnId(conn.0), id, reg });
    }
}
