//! The world proper: one queue of (virtual time, event), the coordinator core, the player shells
//! and the pipes between them. Each event goes to the core it is for; the core's outputs become
//! future events (bytes arrive after a drawn latency, a timer fires at its deadline). Process
//! faults are carried out here, as the launcher would: a kill drops a core (its checkpoint
//! stays, damaged if the fault says so) and a restart builds a fresh one; a coordinator's kill
//! drops it, and its successor replays the record the dead one wrote.

use std::time::Duration;

use super::node::Process;
use super::pipes::{Conn, Pipes};
use super::queue::{Armed, Queue};
use super::run::Ran;
use super::schedule::{Mischief, WorldSchedule};
use crate::core::id::PlayerId;
use crate::net::coordinator::{ConnId, CoordinatorCore, CoreConfig, Entry, Input, Output};
use crate::net::proto::{Registration, ToCoordinator, ToPlayer};
use crate::net::settings::RunSettings;
use crate::scenario::Setup;

/// One end of a connection.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum End {
    /// The coordinator's process, by incarnation.
    Coordinator(u32),
    /// A player's process, by incarnation.
    Player(PlayerId, u32),
    /// The garbage fault's connections.
    Forger,
}

#[derive(Debug)]
pub(super) enum Ev {
    CoordTimer(u64),
    NodeTimer(PlayerId, u32, u64),
    Chunk {
        conn: Conn,
        to: End,
        bytes: Vec<u8>,
    },
    /// A connection's far end learns it closed.
    Closed {
        conn: Conn,
        to: End,
    },
    /// A dial reached its listener (or found none).
    Dialled {
        from: End,
        link: usize,
        addr: String,
    },
    /// A registration reached the coordinator (the intake authenticated it).
    Register {
        conn: Conn,
        id: PlayerId,
        reg: Box<Registration>,
    },
    Restart(PlayerId),
    ResumeCoordinator,
    FloodDone,
}

/// A player's place in the world: its current process, if it runs.
pub(super) struct Slot {
    pub(super) node: Option<Process>,
    pub(super) incarnation: u32,
    pub(super) armed: Armed,
    pub(super) paused_until: Duration,
    /// Its last checkpoint (with --checkpoint), which outlives the process.
    pub(super) checkpoint: Option<Vec<u8>>,
    /// Killed: when it restarts, and what its checkpoint suffers first.
    pub(super) down_until: Option<Duration>,
    pub(super) damage: Option<crate::scenario::faults::CheckpointDamage>,
}

pub(super) struct World<'a> {
    pub(super) setup: &'a Setup,
    pub(super) s: &'a WorldSchedule,
    pub(super) q: Queue<Ev>,
    pub(super) pipes: Pipes<End>,
    pub(super) coord: Option<CoordinatorCore>,
    pub(super) coord_incarnation: u32,
    pub(super) coord_armed: Armed,
    pub(super) coord_paused_until: Duration,
    /// The record as the shell keeps it: started again from a snapshot every
    /// [`COMPACT_ENTRIES`] entries.
    pub(super) record: Vec<Entry>,
    /// The same record never compacted: a resume from either must build the same state.
    pub(super) whole_record: Vec<Entry>,
    /// Broken invariants the world saw as it ran (the run's judge adds its own).
    pub(super) failures: Vec<String>,
    pub(super) slots: Vec<Slot>,
    /// The coordinator's stop from outside: when it came, once the clock started.
    pub(super) clock_started: Option<Duration>,
    pub(super) stopped_after: Option<Duration>,
    pub(super) mischief_done: usize,
    pub(super) events: u64,
    pub(super) ended: bool,
    /// Virtual time zero on the cores' clock.
    pub(super) base: tokio::time::Instant,
    /// Kernel-level cuts: (lower id, higher id, until).
    pub(super) cut_until: Vec<(PlayerId, PlayerId, Duration)>,
}

/// A run that has not ended after this many events, or this much virtual time past its own
/// length at its time-scale, did not end within its bound.
const MAX_EVENTS: u64 = 20_000_000;
const BOUND_BEYOND_RUN: Duration = Duration::from_secs(600);

/// The world compacts its record far more often than a shell does (by bytes, every MiB), so
/// that every resume it runs starts from a snapshot taken mid-run.
const COMPACT_ENTRIES: usize = 256;

impl<'a> World<'a> {
    pub(super) fn new(setup: &'a Setup, s: &'a WorldSchedule) -> Self {
        let slots = (0..setup.scenario.graph.players())
            .map(|_| Slot {
                node: None,
                incarnation: 0,
                armed: Armed::default(),
                paused_until: Duration::ZERO,
                checkpoint: None,
                down_until: None,
                damage: None,
            })
            .collect();
        Self {
            setup,
            s,
            q: Queue::default(),
            pipes: Pipes::new(s.pipe_latency(setup.scenario.period), s.world_seed),
            coord: None,
            coord_incarnation: 0,
            coord_armed: Armed::default(),
            coord_paused_until: Duration::ZERO,
            record: Vec::new(),
            whole_record: Vec::new(),
            failures: Vec::new(),
            slots,
            clock_started: None,
            stopped_after: None,
            mischief_done: 0,
            events: 0,
            ended: false,
            base: tokio::time::Instant::now(),
            cut_until: Vec::new(),
        }
    }

    pub(super) fn core_config(&self) -> CoreConfig {
        // `qnash run`'s defaults for the schedule's clock.
        let o = RunSettings::new(self.s.clock, self.s.base.time_scale);
        CoreConfig {
            setup: self.setup.clone(),
            params: o.params,
            window: o.window,
            max_lag: o.max_lag,
            resets: Vec::new(),
            checkpoints: self.s.base.checkpoint,
            wait_bound: o.wait_bound(),
            record: true,
            launcher: true,
            progress: true,
            addr: "coordinator".into(),
            started_unix: 0.0,
            launch_lead: Duration::ZERO,
        }
    }

    /// Runs to the coordinator's end, or to the bound.
    pub(super) fn run(mut self) -> Ran {
        let now = self.q.now();
        self.coord = Some(CoordinatorCore::new(self.core_config(), now));
        self.drain_coordinator();
        for i in 0..self.slots.len() {
            self.start_player(PlayerId::from_index(i), false);
        }
        let run_s = self.setup.scenario.ticks() as f64 * self.setup.scenario.period / self.s.base.time_scale;
        let bound = Duration::from_secs_f64(run_s) + BOUND_BEYOND_RUN;
        while !self.ended {
            let Some((t, ev)) = self.q.pop() else { break };
            self.events += 1;
            if t > bound || self.events > MAX_EVENTS {
                return self.unended();
            }
            self.event(ev);
        }
        if !self.ended {
            return self.unended();
        }
        self.finish()
    }

    pub(super) fn unended(&self) -> Ran {
        Ran {
            summary: serde_json::Value::Null,
            status: None,
            error: String::new(),
            started: self.clock_started.is_some(),
            stopped_after: self.stopped_after,
            failures: [format!("no end: {} events, {:.1} virtual s, {} queued", self.events, self.q.now().as_secs_f64(), self.q.len())]
                .into_iter()
                .chain(self.failures.iter().cloned())
                .collect(),
            virtual_s: self.q.now().as_secs_f64(),
            events: self.events,
        }
    }

    pub(super) fn event(&mut self, ev: Ev) {
        let now = self.q.now();
        match ev {
            Ev::CoordTimer(g) => {
                if now < self.coord_paused_until {
                    return self.q.at(self.coord_paused_until, Ev::CoordTimer(g));
                }
                if self.coord_armed.fire(g) {
                    self.feed_coordinator(Input::Timeout);
                }
            }
            Ev::NodeTimer(id, inc, g) => {
                let slot = &mut self.slots[id.index()];
                if slot.incarnation != inc || slot.node.is_none() {
                    return;
                }
                if now < slot.paused_until {
                    let until = slot.paused_until;
                    return self.q.at(until, Ev::NodeTimer(id, inc, g));
                }
                if slot.armed.fire(g) {
                    self.feed_node(id, |n, now| n.feed(crate::net::node::Input::Timeout, now));
                }
            }
            Ev::Chunk { conn, to, bytes } => self.chunk(conn, to, bytes),
            Ev::Closed { conn, to } => self.closed(conn, to),
            Ev::Dialled { from, link, addr } => self.dialled(from, link, addr),
            Ev::Register { conn, id, reg } => {
                if self.pipes.is_open(conn) {
                    self.registered(conn, id, reg);
                }
            }
            Ev::Restart(id) => self.restart(id),
            Ev::ResumeCoordinator => self.resume_coordinator(),
            Ev::FloodDone => self.feed_coordinator(Input::FloodDone),
        }
    }

    /// Whether `to` is paused now: then `ev` comes back when it wakes (a stopped process's
    /// sockets queue in the kernel).
    pub(super) fn paused(&mut self, to: End, ev: Ev) -> Option<Ev> {
        let until = match to {
            End::Coordinator(_) => self.coord_paused_until,
            End::Player(id, _) => self.slots[id.index()].paused_until,
            End::Forger => Duration::ZERO,
        };
        if self.q.now() < until {
            self.q.at(until, ev);
            return None;
        }
        Some(ev)
    }

    pub(super) fn chunk(&mut self, conn: Conn, to: End, bytes: Vec<u8>) {
        let Some(Ev::Chunk { conn, to, bytes }) = self.paused(to, Ev::Chunk { conn, to, bytes }) else { return };
        if !self.pipes.delivers(conn, to) {
            return;
        }
        match to {
            End::Coordinator(inc) if inc == self.coord_incarnation => {
                let input = match postcard::from_bytes::<ToCoordinator>(&bytes) {
                    Ok(msg) => Input::Message { conn: ConnId(conn.0), msg },
                    Err(e) => Input::Closed { conn: ConnId(conn.0), reason: format!("undecodable control message: {e}") },
                };
                self.feed_coordinator(input);
            }
            End::Player(id, inc) if self.live(id, inc) => {
                let c = crate::net::link::ConnId(conn.0);
                if self.slots[id.index()].node.as_ref().is_some_and(|n| n.is_control(c)) {
                    match postcard::from_bytes::<ToPlayer>(&bytes) {
                        Ok(msg) => self.feed_node(id, |n, now| n.control(msg, now)),
                        Err(_) => self.feed_node(id, |n, now| n.control_lost(c, now)),
                    }
                } else {
                    self.feed_node(id, |n, now| n.feed(crate::net::node::Input::Received { conn: c, bytes }, now));
                }
            }
            _ => {}
        }
    }

    pub(super) fn closed(&mut self, conn: Conn, to: End) {
        let Some(Ev::Closed { conn, to }) = self.paused(to, Ev::Closed { conn, to }) else { return };
        self.pipes.close_arrived(conn);
        match to {
            End::Coordinator(inc) if inc == self.coord_incarnation => {
                self.feed_coordinator(Input::Closed { conn: ConnId(conn.0), reason: "connection closed".into() })
            }
            End::Player(id, inc) if self.live(id, inc) => {
                let c = crate::net::link::ConnId(conn.0);
                if self.slots[id.index()].node.as_ref().is_some_and(|n| n.is_control(c)) {
                    self.feed_node(id, |n, now| n.control_lost(c, now));
                } else {
                    self.feed_node(id, |n, now| n.feed(crate::net::node::Input::Closed { conn: c }, now));
                }
            }
            _ => {}
        }
    }

    pub(super) fn live(&self, id: PlayerId, inc: u32) -> bool {
        let s = &self.slots[id.index()];
        s.incarnation == inc && s.node.is_some()
    }

    /// Closes `conn` from `from`'s side: the far end hears of it after the pipe's latency.
    pub(super) fn close(&mut self, conn: Conn, from: End) {
        let Some((_, to)) = self.pipes.direction(conn, from) else { return };
        // The close travels behind the bytes already written.
        if let Some((at, _, _)) = self.pipes.send(conn, from, Vec::new(), self.q.now()) {
            self.q.at(at, Ev::Closed { conn, to });
        }
        self.pipes.close(conn, from);
    }

    pub(super) fn write(&mut self, conn: Conn, from: End, bytes: Vec<u8>) {
        if let Some((at, to, bytes)) = self.pipes.send(conn, from, bytes, self.q.now()) {
            self.q.at(at, Ev::Chunk { conn, to, bytes });
        }
    }

    pub(super) fn feed_coordinator(&mut self, input: Input) {
        let now = self.q.now();
        if let Some(c) = self.coord.as_mut() {
            c.handle(input, now);
            self.drain_coordinator();
        }
    }

    /// The record starts again from a snapshot, as the shell's does, once it holds
    /// [`COMPACT_ENTRIES`] entries (and the core can take one).
    fn compact(&mut self) {
        if self.record.len() <= COMPACT_ENTRIES {
            return;
        }
        let Some(state) = self.coord.as_ref().and_then(CoordinatorCore::snapshot) else { return };
        let header = self.record[0].clone();
        self.record = vec![header, Entry::Snapshot { t: self.q.now().as_secs_f64(), trajectory: None, state }];
    }

    pub(super) fn drain_coordinator(&mut self) {
        let me = End::Coordinator(self.coord_incarnation);
        // The world writes no trajectory file; its runs are judged from the summary.
        if let Some(c) = self.coord.as_mut() {
            c.take_samples();
        }
        while let Some(out) = self.coord.as_mut().and_then(CoordinatorCore::poll) {
            match out {
                Output::Send { conn, msg } => {
                    let bytes = postcard::to_allocvec(&msg).expect("control messages serialise");
                    self.write(Conn(conn.0), me, bytes);
                }
                Output::Close { conn } => self.close(Conn(conn.0), me),
                // As the shell does: a header starts the record afresh; nothing is kept before it.
                Output::Record(e @ Entry::Header(_)) => {
                    self.whole_record = vec![e.clone()];
                    self.record = vec![e];
                }
                Output::Record(e) if !self.record.is_empty() => {
                    self.whole_record.push(e.clone());
                    self.record.push(e);
                }
                Output::Record(_) => {}
                Output::Proc(f) => self.proc_fault(f),
                Output::Progress { tick, .. } => self.progress(tick),
                Output::RunInfo { .. } => {
                    self.clock_started.get_or_insert(self.q.now());
                }
                Output::Ended => self.ended = true,
            }
        }
        self.compact();
        let deadline = self.coord.as_ref().and_then(CoordinatorCore::poll_timeout);
        if let (Some(g), Some(d)) = (self.coord_armed.set(deadline), deadline) {
            self.q.at(d, Ev::CoordTimer(g));
        }
        self.stop_from_outside();
    }

    /// The schedule's stop of the coordinator's process, once the clock has run `after`.
    pub(super) fn stop_from_outside(&mut self) {
        let (Some(stop), Some(started), None) = (self.s.base.stop, self.clock_started, self.stopped_after) else { return };
        let now = self.q.now();
        if now >= started + stop.after {
            self.stopped_after = Some(now - started);
            self.coord_paused_until = self.coord_paused_until.max(now + stop.lasting);
        }
    }

    /// Mischief due at the coordinator's tick.
    pub(super) fn progress(&mut self, tick: u64) {
        while let Some(m) = self.s.mischief.get(self.mischief_done).filter(|m| m.at() <= tick).cloned() {
            self.mischief_done += 1;
            let now = self.q.now();
            let (from, to) = match m {
                Mischief::Flip { from, to, .. } | Mischief::Forge { from, to, .. } | Mischief::Hold { from, to, .. } => (from, to),
            };
            let (Some(a), Some(b)) = (self.player_end(from), self.player_end(to)) else { continue };
            for (conn, _) in self.pipes.between(a, b) {
                match m {
                    Mischief::Flip { seed, .. } => self.pipes.flip_next(conn, a, seed),
                    Mischief::Forge { bytes, seed, .. } => {
                        let mut rng = crate::core::rng::SplitMix64::new(seed);
                        let mut forged = vec![0u8; bytes as usize];
                        rng.fill_bytes(&mut forged);
                        self.pipes.forge_next(conn, a, forged);
                    }
                    Mischief::Hold { lasting, .. } => {
                        let wall = crate::net::coordinator::wall(Duration::from_secs_f64(lasting), self.s.base.time_scale);
                        self.pipes.hold(conn, a, now + wall)
                    }
                }
            }
        }
    }

    pub(super) fn player_end(&self, id: PlayerId) -> Option<End> {
        let s = &self.slots[id.index()];
        s.node.as_ref().map(|_| End::Player(id, s.incarnation))
    }
}
