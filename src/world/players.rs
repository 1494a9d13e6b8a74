//! The players' side of the world: starting a process, feeding it, and carrying out what its
//! node asks of the sockets (a dial goes to whoever listens at the address now).

use std::time::Duration;

use tokio::time::Instant;

use super::node::{ProcOut, Process};
use super::pipes::Conn;
use super::world::{End, Ev, World};
use crate::core::id::PlayerId;
use crate::net::link::ConnId;
use crate::net::node::{Input, NodeOutput};

/// The secret every world player and its peers share (the world has no other party).
pub(super) const SECRET: &[u8] = b"world run secret";

impl World<'_> {
    /// The virtual time `d` on the cores' clock.
    pub(super) fn instant(&self, d: Duration) -> Instant {
        self.base + d
    }

    pub(super) fn start_player(&mut self, id: PlayerId, restart: bool) {
        let digest = self.setup.scenario.digest();
        let slot = &mut self.slots[id.index()];
        slot.incarnation += 1;
        slot.armed.set(None);
        let checkpoint = if restart && self.s.base.checkpoint { slot.checkpoint.as_deref() } else { None };
        slot.node = Some(Process::start(id, u64::from(slot.incarnation), checkpoint, &digest, self.s.base.checkpoint));
        self.drain_node(id);
    }

    /// Feeds the player's process one input at the current time, then carries out its outputs.
    pub(super) fn feed_node(&mut self, id: PlayerId, f: impl FnOnce(&mut Process, Instant)) {
        let now = self.instant(self.q.now());
        let Some(n) = self.slots[id.index()].node.as_mut() else { return };
        f(n, now);
        self.drain_node(id);
    }

    pub(super) fn drain_node(&mut self, id: PlayerId) {
        let now = self.instant(self.q.now());
        loop {
            let Some(me) = self.player_end(id) else { return };
            let Some(out) = self.slots[id.index()].node.as_mut().and_then(Process::pop) else {
                // Every output carried out: the shell says so, which may make more.
                let n = self.slots[id.index()].node.as_mut().expect("player_end found it");
                n.idle(now);
                match n.pop() {
                    Some(out) => self.carry_out(id, me, out),
                    None => break,
                }
                continue;
            };
            self.carry_out(id, me, out);
        }
        let deadline = self.slots[id.index()].node.as_ref().and_then(Process::poll_timeout);
        let deadline = deadline.map(|t| t.saturating_duration_since(self.base).max(self.q.now() + Duration::from_micros(1)));
        let slot = &mut self.slots[id.index()];
        if let (Some(g), Some(d)) = (slot.armed.set(deadline), deadline) {
            let inc = slot.incarnation;
            self.q.at(d, Ev::NodeTimer(id, inc, g));
        }
    }

    fn carry_out(&mut self, id: PlayerId, me: End, out: ProcOut) {
        match out {
            ProcOut::Register(reg) => self.register(id, me, reg),
            ProcOut::Exit(why) => {
                tracing::debug!(%id, %why, "world: the process ended before its node started");
                self.kill_player(id)
            }
            ProcOut::Node(o) => match o {
                NodeOutput::Transmit(t) => self.write(Conn(t.conn.0), me, t.bytes),
                NodeOutput::Dial { peer, addr } => {
                    let at = self.q.now() + self.s.latency.0;
                    self.q.at(at, Ev::Dialled { from: me, link: peer.index(), addr });
                }
                NodeOutput::Close { conn } => self.close(Conn(conn.0), me),
                NodeOutput::ToCoordinator(msg) => {
                    let ctl = self.slots[id.index()].node.as_ref().and_then(|n| n.ctl);
                    if let Some(c) = ctl {
                        let bytes = postcard::to_allocvec(&msg).expect("control messages serialise");
                        self.write(Conn(c.0), me, bytes);
                    }
                }
                NodeOutput::Register { continuing, .. } => {
                    if let Some(n) = self.slots[id.index()].node.as_mut() {
                        n.register_again(continuing);
                    }
                }
                NodeOutput::Checkpoint(c) => {
                    self.slots[id.index()].checkpoint = Some(crate::net::checkpoint::encode(&c, &self.setup.scenario.digest()));
                }
                NodeOutput::End(_) => self.kill_player(id),
            },
        }
    }

    /// A registration on a new control connection; with no coordinator listening it fails.
    fn register(&mut self, id: PlayerId, me: End, reg: Box<crate::net::proto::Registration>) {
        let Some(conn) = self.coordinator_conn(me) else {
            let now = self.instant(self.q.now());
            if let Some(n) = self.slots[id.index()].node.as_mut() {
                n.register_failed(now);
            }
            return;
        };
        if let Some(n) = self.slots[id.index()].node.as_mut() {
            n.ctl = Some(ConnId(conn.0));
        }
        let at = self.q.now() + self.s.latency.0;
        self.q.at(at, Ev::Register { conn, id, reg });
    }

    /// A dial reached the address: a connection to whoever listens there now, unless the
    /// kernel cuts the pair; otherwise the dial fails.
    pub(super) fn dialled(&mut self, from: End, peer_index: usize, addr: String) {
        let End::Player(id, inc) = from else { return };
        if !self.live(id, inc) {
            return;
        }
        let peer = PlayerId::from_index(peer_index);
        let listening = (0..self.slots.len())
            .map(PlayerId::from_index)
            .find(|&p| self.slots[p.index()].node.as_ref().is_some_and(|n| n.listen() == addr) && !self.os_cut(id, p));
        let Some((target, to)) = listening.and_then(|p| self.player_end(p).map(|e| (p, e))) else {
            return self.feed_node(id, |n, now| n.feed(Input::DialFailed { peer, why: "connection refused".into() }, now));
        };
        let conn = self.pipes.open(from, to);
        self.feed_node(target, |n, now| n.feed(Input::Accepted { conn: ConnId(conn.0) }, now));
        self.feed_node(id, |n, now| n.feed(Input::Dialed { peer, conn: ConnId(conn.0) }, now));
    }

    pub(super) fn accepted(&mut self, id: PlayerId, conn: Conn) {
        self.feed_node(id, |n, now| n.feed(Input::Accepted { conn: ConnId(conn.0) }, now));
    }

    fn os_cut(&self, a: PlayerId, b: PlayerId) -> bool {
        let now = self.q.now();
        self.cut_until.iter().any(|&(i, j, until)| (i, j) == (a.min(b), a.max(b)) && now < until)
    }
}
