//! [`Node`]: one player process as a sans-IO machine, the [`NodeCore`] with its [`LinkCore`]s,
//! its listening port and the control link's reliability composed. Control messages, socket
//! events per connection and the time go in; bytes to write, dials, closes, messages for the
//! coordinator, checkpoints and the end come out. The production shell (`serve`) and a
//! deterministic world drive the same machine.

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

mod lifecycle;
#[cfg(test)]
mod tests;

use super::machine::{NodeCore, Output};
use super::port::{Port, Routed};
use super::reports::Reports;
use super::NodeError;
use crate::core::id::PlayerId;
use crate::net::checkpoint::{Checkpoint, CheckpointOutcome};
use crate::net::link::{ConnId, LinkCore, LinkEvent, LinkSpec, LinkStart, Transmit};
use crate::net::proto::{self, id_bytes, ClockMode, Continuing, LinkMsg, Refusal, ToCoordinator, ToPlayer, Welcome};
use crate::net::retry::Backoff;
use crate::net::timeouts;
use crate::net::transport::UNAUTHENTICATED_SLOTS;
use crate::net::wire::Wire;
use crate::player::{Player, PlayerError};

/// What a node is built from, once its first registration was welcomed.
pub struct NodeSetup {
    pub player: Player,
    pub welcome: Welcome,
    /// Where each link's streams stand (a rejoin's).
    pub starts: BTreeMap<PlayerId, LinkStart>,
    pub secret: Arc<[u8]>,
    /// How long to wait for a coordinator after the control connection dropped (zero: end).
    pub grace: Duration,
    /// Emit a checkpoint after every tick.
    pub checkpoint: bool,
    /// A restart: what became of its checkpoint, reported first.
    pub restarted: Option<CheckpointOutcome>,
    /// Every link's nonces and redial jitter.
    pub seed: [u8; 32],
    /// The channel of each link into this player (lockstep over a `[channel]`), else empty.
    pub channels: Vec<crate::core::channel::StreamModel>,
    /// Real time over a `[channel]`: each link's channel from this player, else empty.
    pub shaping: Vec<crate::net::link::Shaping>,
    /// Added to the drain bound: what the channels into this player may still hold at the end.
    pub drain_allowance: Duration,
}

pub enum Input {
    /// An authenticated message from the coordinator.
    Control(ToPlayer),
    ControlLost {
        why: String,
    },
    /// Registered again as a continuing player; the coordinator holds batches up to `have`.
    Registered {
        have: u64,
    },
    /// `refused`: a coordinator said no, which asking again does not change.
    RegisterFailed {
        why: String,
        refused: bool,
    },
    Accepted {
        conn: ConnId,
    },
    Dialed {
        peer: PlayerId,
        conn: ConnId,
    },
    DialFailed {
        peer: PlayerId,
        why: String,
    },
    Received {
        conn: ConnId,
        bytes: Vec<u8>,
    },
    Closed {
        conn: ConnId,
    },
    Timeout,
    /// The shell carried out every output: real time notes when the tick's work was done.
    Idle,
}

#[derive(Debug)]
pub enum NodeOutput {
    Transmit(Transmit),
    Dial {
        peer: PlayerId,
        addr: String,
    },
    Close {
        conn: ConnId,
    },
    ToCoordinator(ToCoordinator),
    Register {
        continuing: Continuing,
        within: Duration,
    },
    Checkpoint(Checkpoint),
    /// The player is done; Ok once its final report went out and the coordinator hung up (or
    /// `timeouts::HANG_UP` passed).
    End(Result<(), NodeError>),
}

/// Registering again after the control connection dropped.
struct Reconnect {
    deadline: Instant,
    retry_at: Option<Instant>,
    backoff: Backoff,
}

pub struct Node {
    id: PlayerId,
    pub(super) core: NodeCore,
    pub(super) links: Vec<LinkCore>,
    pub(super) port: Port,
    reports: Reports,
    digest: String,
    grace: Duration,
    checkpoint: bool,
    seed: [u8; 32],
    /// Links that came up at least once; Ready goes out when all did.
    up: BTreeSet<usize>,
    ready: bool,
    links_by: Instant,
    drain_by: Option<Instant>,
    /// The silent links were started over once at the drain bound.
    drain_reset: bool,
    drain_allowance: Duration,
    /// The Final went out: the links only serve neighbours until the coordinator hangs up.
    hang_up_by: Option<Instant>,
    /// The run's Finish came: a lost connection now is the end, not something to wait out.
    finishing: bool,
    reconnect: Option<Reconnect>,
    ended: bool,
    out: VecDeque<NodeOutput>,
}

impl Node {
    pub fn new(setup: NodeSetup, now: Instant) -> Result<Self, NodeError> {
        let NodeSetup { player, welcome, mut starts, secret, grace, checkpoint, restarted, seed, channels, shaping, drain_allowance } =
            setup;
        let id = player.id();
        let params = welcome.params;
        let wire = Wire::new(player.config().codec.clone(), params.tag_bytes as usize);
        let mut links = Vec::new();
        for (slot, &(peer, _)) in player.config().neighbors.iter().enumerate() {
            let addr = welcome.peers.iter().find(|p| p.id == peer).map(|p| p.addr.clone());
            let addr = addr.ok_or_else(|| NodeError::Setup { id, msg: format!("no address for neighbour {peer}") })?;
            let spec = LinkSpec {
                me: id,
                peer,
                peer_addr: addr,
                secret: secret.clone(),
                digest: welcome.digest.clone(),
                wire: wire.clone(),
                history: params.history as usize,
                tag_every: if params.tag_bytes == 0 { 0 } else { params.tag_every as u64 },
                start: starts.remove(&peer).unwrap_or_default(),
                shaping: shaping.get(slot).copied(),
            };
            links.push(LinkCore::new(spec, proto::mac(&seed, "link", &[&id_bytes(peer)]), now));
        }
        let mut core = NodeCore::new(player, params, wire, welcome.recovery.is_some(), now);
        if !channels.is_empty() {
            core.set_channels(channels);
        }
        if !shaping.is_empty() {
            core.set_shaped();
        }
        if let Some(r) = &welcome.recovery {
            core.vouched(&r.peers_proven);
        }
        let mut node = Self {
            id,
            core,
            links,
            port: Port::default(),
            reports: Reports::connected(),
            digest: welcome.digest,
            grace,
            checkpoint,
            seed,
            up: BTreeSet::new(),
            ready: false,
            links_by: now + timeouts::LINKS_UP,
            drain_by: None,
            drain_reset: false,
            drain_allowance,
            hang_up_by: None,
            finishing: false,
            reconnect: None,
            ended: false,
            out: VecDeque::new(),
        };
        if let Some(checkpoint) = restarted {
            node.report(ToCoordinator::Restarted { checkpoint });
        }
        node.pump(now);
        Ok(node)
    }

    pub fn core(&self) -> &NodeCore {
        &self.core
    }

    /// The neighbour whose link owns `conn` (live or in its handshake).
    pub fn conn_peer(&self, conn: ConnId) -> Option<PlayerId> {
        self.links.iter().find(|l| l.owns(conn)).map(LinkCore::peer)
    }

    pub fn poll(&mut self) -> Option<NodeOutput> {
        self.out.pop_front()
    }

    pub fn clock(&self) -> crate::net::proto::ClockMode {
        self.core.clock()
    }

    pub fn poll_timeout(&self) -> Option<Instant> {
        if self.ended {
            return None;
        }
        let waits = [
            self.port.next_deadline(),
            (!self.ready).then_some(self.links_by),
            self.drain_by.filter(|_| self.hang_up_by.is_none()),
            self.hang_up_by,
            self.reconnect.as_ref().and_then(|r| r.retry_at),
            self.core.poll_timeout(),
        ];
        waits.into_iter().flatten().chain(self.links.iter().filter_map(LinkCore::poll_timeout)).min()
    }

    pub fn handle(&mut self, input: Input, now: Instant) {
        if self.ended {
            return;
        }
        let need = self.need();
        self.links.iter_mut().for_each(|l| l.set_need(need));
        match input {
            Input::Control(msg) => self.control(msg, now),
            Input::ControlLost { why } => self.control_lost(why, now),
            Input::Registered { have } => {
                self.reconnect = None;
                let again = self.reports.reconnected(have);
                let given_up = self.reports.given_up();
                tracing::info!(have, again = again.len(), given_up, "registered again: sending the unacknowledged batches again");
                self.out.extend(again.into_iter().map(NodeOutput::ToCoordinator));
            }
            Input::RegisterFailed { why, refused } => self.register_failed(why, refused, now),
            Input::Accepted { conn } => self.accepted(conn, now),
            Input::Dialed { peer, conn } => self.with_link(peer, |l| l.connected(conn, now)),
            Input::DialFailed { peer, why } => self.with_link(peer, |l| l.dial_failed(&why, now)),
            Input::Received { conn, bytes } => self.received(conn, &bytes, now),
            Input::Closed { conn } => match self.links.iter().position(|l| l.owns(conn)) {
                Some(i) => self.links[i].closed(conn, now),
                None => self.port.closed(conn),
            },
            Input::Timeout => self.timeout(now),
            Input::Idle => self.core.idle(now),
        }
        self.pump(now);
        self.progress(now);
    }

    /// The position a lockstep resync aims at.
    fn need(&self) -> u64 {
        match self.core.clock() {
            ClockMode::Lockstep => self.core.next_tick(),
            ClockMode::Realtime => u64::MAX,
        }
    }

    fn slot(&self, peer: PlayerId) -> Option<usize> {
        self.links.iter().position(|l| l.peer() == peer)
    }

    fn with_link(&mut self, peer: PlayerId, f: impl FnOnce(&mut LinkCore)) {
        match self.slot(peer) {
            Some(i) => f(&mut self.links[i]),
            None => tracing::warn!(%peer, "no link to this player"),
        }
    }

    fn fail(&mut self, msg: String) {
        if !self.ended {
            tracing::error!("{msg}");
            self.ended = true;
            self.out.push_back(NodeOutput::End(Err(NodeError::Setup { id: self.id, msg })));
        }
    }

    fn check(&mut self, r: Result<(), PlayerError>) {
        if let Err(e) = r {
            self.fail(e.to_string());
        }
    }

    fn control(&mut self, msg: ToPlayer, now: Instant) {
        match &msg {
            ToPlayer::Abort { reason } => {
                return self.fail(format!("the coordinator aborted the run: {}", crate::net::printable(reason, 300)))
            }
            ToPlayer::Ack { through } => return self.reports.ack(*through),
            ToPlayer::Finish { .. } => self.finishing = true,
            _ => {}
        }
        let r = self.core.control(msg, now);
        self.check(r);
    }

    fn accepted(&mut self, conn: ConnId, now: Instant) {
        let waiting = self.port.len() + self.links.iter().map(LinkCore::greeting_count).sum::<usize>();
        if waiting < UNAUTHENTICATED_SLOTS {
            return self.port.accepted(conn, now);
        }
        self.port.bad_handshakes += 1;
        tracing::warn!(%conn, reason = %Refusal::Busy, "refused data connection");
        self.refuse(conn, Refusal::Busy);
    }

    fn refuse(&mut self, conn: ConnId, code: Refusal) {
        let bytes = proto::encode(&LinkMsg::Refused { code });
        self.out.push_back(NodeOutput::Transmit(Transmit { conn, bytes }));
        self.out.push_back(NodeOutput::Close { conn });
    }

    fn received(&mut self, conn: ConnId, bytes: &[u8], now: Instant) {
        if let Some(i) = self.links.iter().position(|l| l.owns(conn)) {
            return self.links[i].received(conn, bytes, now);
        }
        let peers: Vec<PlayerId> = self.links.iter().map(LinkCore::peer).collect();
        match self.port.received(conn, bytes, self.id, &self.digest, |p| peers.contains(&p)) {
            Some(Some(Routed::To { peer, bytes })) => self.with_link(peer, |l| {
                l.connected(conn, now);
                l.received(conn, &bytes, now);
            }),
            Some(Some(Routed::Refuse(code))) => self.refuse(conn, code),
            Some(None) => {}
            None => tracing::debug!(%conn, "bytes for a connection no longer open ignored"),
        }
    }

    fn timeout(&mut self, now: Instant) {
        self.links.iter_mut().for_each(|l| l.timeout(now));
        for conn in self.port.timed_out(now) {
            self.out.push_back(NodeOutput::Close { conn });
        }
        if self.reconnect.as_ref().is_some_and(|r| r.retry_at.is_some_and(|at| at <= now)) {
            self.register(now);
        }
        if self.core.clock() == ClockMode::Realtime || self.drain_by.is_some() {
            let r = self.core.wake(now);
            self.check(r);
        }
    }

    /// Carries out what the core and the links asked of each other until nothing moves, then
    /// hands the links' bytes to the shell.
    fn pump(&mut self, now: Instant) {
        loop {
            let mut moved = false;
            while let Some(o) = self.core.pop() {
                moved = true;
                self.core_output(o, now);
            }
            for i in 0..self.links.len() {
                while let Some(ev) = self.links[i].poll_event() {
                    moved = true;
                    self.link_event(i, ev, now);
                }
            }
            if !moved {
                break;
            }
        }
        for i in 0..self.links.len() {
            self.transmits(i, now);
        }
    }

    fn transmits(&mut self, i: usize, now: Instant) {
        while let Some(t) = self.links[i].poll_transmit(now) {
            self.out.push_back(NodeOutput::Transmit(t));
        }
    }

    fn core_output(&mut self, o: Output, now: Instant) {
        match o {
            Output::Send { to: None, item } => self.links.iter_mut().for_each(|l| l.send(item.clone(), now)),
            Output::Send { to: Some(peer), item } => self.with_link(peer, |l| l.send(item, now)),
            Output::Link { peer, cmd } => self.with_link(peer, |l| l.command(cmd, now)),
            Output::EndLinks => self.links.iter_mut().for_each(|l| l.end(now)),
            Output::Ticked if self.checkpoint => {
                let p = self.core.player();
                let c = Checkpoint { id: self.id, x: p.state().to_vec(), time: p.time(), own: p.own_state() };
                self.out.push_back(NodeOutput::Checkpoint(c));
            }
            Output::Ticked => {}
            Output::Report(msg) => self.report(msg),
        }
    }

    fn link_event(&mut self, i: usize, ev: LinkEvent, now: Instant) {
        let peer = self.links[i].peer();
        match ev {
            // Only a neighbour catching up on our end reconnects now; what it sends again was
            // applied before its own end, and nothing applied now would be in the final report.
            LinkEvent::Item(_) if self.hang_up_by.is_some() => tracing::debug!(%peer, "item after the final report ignored"),
            LinkEvent::Item(item) => {
                let r = self.core.item(peer, item, now);
                self.check(r);
            }
            LinkEvent::Ended => {
                let r = self.core.ended(peer, now);
                self.check(r);
            }
            LinkEvent::Up => {
                tracing::info!(%peer, "link up");
                self.up.insert(i);
            }
            LinkEvent::Down { reason } => tracing::warn!(%peer, %reason, "link down"),
            LinkEvent::Tampered { k } => {
                tracing::error!(%peer, k, "tampered stream: link dropped, the copy will be resynchronised");
                self.core.tampered(peer);
            }
            LinkEvent::Proven { k } => self.core.proven(peer, k),
            LinkEvent::Dial { addr } => self.out.push_back(NodeOutput::Dial { peer, addr }),
            LinkEvent::Close { conn } => {
                // A refusal the link wrote goes out before the connection closes.
                self.transmits(i, now);
                self.out.push_back(NodeOutput::Close { conn });
            }
            LinkEvent::PeerRestarted => {
                let k = self.core.peer_restarted(peer);
                self.links[i].resume_peer_at(k);
            }
        }
    }
}
