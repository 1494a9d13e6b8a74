//! One graph edge, seen from one end: connect or accept, authenticate (a session bound to the
//! whole handshake), agree on where each side resumes, replay what the peer missed (or resync it
//! at full precision), then stream items both ways: data frames, in-band controls, and tags
//! that prove the stream was not changed on the way. A link closes only when its socket fails,
//! a tag fails, or a fault cuts it; then it starts over.
//!
//! The node and its links share one thread. Sending is synchronous ([`SendSide`], a
//! non-blocking write straight from the node); receiving hands each item to the node's
//! [`Host::deliver`] from the link's task. No channel sits between a frame and the socket.
//! `outbox` is the replay decision, `handshake` the authentication, `stream` the connected phase.

mod greet;
mod handshake;
mod machine;
mod nonce;
mod outbox;
#[cfg(test)]
mod pair;
mod send;
mod sender;
mod stream;
#[cfg(test)]
mod tests;

pub use handshake::{accept_loop, check_hello, Accepted, Route};
pub use machine::{LinkCore, LinkRefusals};
pub use send::SendSide;

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio::time::Instant;

use super::proto::{LinkFault, Resume, Resync};
use super::timeouts;
use super::wire::{Control, Item, Wire};
use crate::core::id::PlayerId;

/// What an outgoing item is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum OutKind {
    Data { payload_bits: u64 },
    State(Control),
}

/// An item handed to a link, with the sender's stream state after it (for resyncs).
#[derive(Debug, Clone)]
pub struct OutItem {
    /// Stream position at which the item is sent (a data frame's own k).
    pub k: u64,
    pub kind: OutKind,
    pub bytes: Arc<[u8]>,
    pub state: Arc<Resync>,
}

/// One socket, as the shell that owns it names it to the cores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ConnId(pub u64);

impl std::fmt::Display for ConnId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "conn {}", self.0)
    }
}

/// Bytes to write, in order, on one connection.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Transmit {
    pub conn: ConnId,
    pub bytes: Vec<u8>,
}

#[derive(Debug)]
pub enum LinkEvent {
    /// An item of the peer's stream, in order (tags and the end are the link's own business).
    Item(Item),
    /// The peer's stream ended: everything it will ever send has arrived.
    Ended,
    Up,
    Down {
        reason: String,
    },
    /// A tag did not verify at stream position k: the link was dropped and the copy will be
    /// resynchronised.
    Tampered {
        k: u64,
    },
    /// [`LinkCore`] only: open a connection to `addr` and hand it to `connected` (or report
    /// `dial_failed`).
    Dial {
        addr: String,
    },
    /// [`LinkCore`] only: close this connection; nothing more is read from or written to it.
    Close {
        conn: ConnId,
    },
    /// [`LinkCore`] only: the peer restarted at a new address; the node answers with
    /// [`LinkCore::resume_peer_at`], where the peer's rebuilt stream goes on.
    PeerRestarted,
}

/// Commands from the node that change a link's connection.
#[derive(Debug, Clone)]
pub enum LinkCmd {
    /// Close the current connection (the dialer reconnects).
    Reset,
    /// The transport's fault layer: cut the link, or delay its frames.
    Fault(LinkFault),
    /// The peer restarted and listens here now.
    Redirect(String),
}

/// The node, as its links see it.
pub trait Host {
    /// The send side of link `slot`.
    fn side(&mut self, slot: usize) -> &mut SendSide;
    /// An item from link `slot`'s peer: apply it, and do what follows (sends, reports).
    fn deliver(&mut self, slot: usize, item: Item);
    fn event(&mut self, slot: usize, ev: LinkEvent);
    /// The position a lockstep resync aims at (u64::MAX in real time).
    fn need(&self) -> u64;
    /// Link `slot`'s peer is a new process, rebuilt from the copies as they were applied: what
    /// its old process sent and this side has not applied yet is dropped. Returns the position
    /// its stream goes on from.
    fn peer_restarted(&mut self, slot: usize) -> u64;
}

/// Counters that refused connections feed, shared by a node's links and acceptor.
#[derive(Debug, Default)]
pub struct Refusals {
    pub bad_handshakes: AtomicU64,
    pub auth_failures: AtomicU64,
}

pub struct LinkSpec {
    pub me: PlayerId,
    pub peer: PlayerId,
    /// The lower id dials.
    pub peer_addr: String,
    pub secret: Arc<[u8]>,
    pub digest: String,
    pub wire: Wire,
    pub history: usize,
    /// A tag every this many stream positions (0: no tags).
    pub tag_every: u64,
    /// Where the streams stand when the link starts.
    pub start: LinkStart,
}

#[derive(Debug, Clone, Default)]
pub struct LinkStart {
    /// The next stream position this end expects from the peer.
    pub recv_next: u64,
    /// Positions this end's stream already holds (sent by an earlier incarnation).
    pub produced: u64,
    /// The stream state at `produced`, for resyncing a peer that lags.
    pub latest: Option<Resync>,
}

impl LinkSpec {
    pub(super) fn dialer(&self) -> bool {
        self.me < self.peer
    }

    /// The send side this link starts with.
    pub fn send_side(&self) -> SendSide {
        let s = &self.start;
        SendSide::new(self.wire.clone(), self.history, self.tag_every, s.produced, s.latest.clone(), s.recv_next)
    }
}

enum Attempt {
    Connected(Box<stream::Conn>),
    /// A command (reset, cut) ended the attempt; go round again.
    Interrupted,
}

/// A link's task: its connection's life, and the receive side.
pub struct Link<H: Host> {
    host: Rc<RefCell<H>>,
    slot: usize,
    spec: LinkSpec,
    cmds: mpsc::UnboundedReceiver<LinkCmd>,
    accepted: mpsc::Receiver<Accepted>,
    refusals: Arc<Refusals>,
    /// The next stream position expected from the peer: every item before it was delivered.
    recv_next: u64,
    /// The copy cannot be trusted (a tag failed): the next connection asks for a resync.
    resync_needed: bool,
    /// The peer's stream ended: once ours did too, a hang-up is most likely the run's end.
    peer_ended: bool,
    cut_until: Option<Instant>,
}

pub struct LinkHandles {
    pub cmds: mpsc::UnboundedSender<LinkCmd>,
    pub accepted: mpsc::Sender<Accepted>,
}

impl<H: Host + 'static> Link<H> {
    pub fn new(host: Rc<RefCell<H>>, slot: usize, spec: LinkSpec, refusals: Arc<Refusals>) -> (Self, LinkHandles) {
        let (cmd_tx, cmds) = mpsc::unbounded_channel();
        let (acc_tx, accepted) = mpsc::channel(4);
        let recv_next = spec.start.recv_next;
        let link = Self { host, slot, spec, cmds, accepted, refusals, recv_next, resync_needed: false, peer_ended: false, cut_until: None };
        (link, LinkHandles { cmds: cmd_tx, accepted: acc_tx })
    }

    /// Where this end resumes the peer's stream.
    fn resume(&self) -> Resume {
        Resume { next_k: self.recv_next, need: self.host.borrow().need(), resync: self.resync_needed }
    }

    /// Both streams ended: a connection lost now is no news (the run is ending), but the link
    /// still comes up when it can, since the peer may not have read our end.
    fn both_ended(&self) -> bool {
        self.peer_ended && self.host.borrow_mut().side(self.slot).ended
    }

    fn event(&self, ev: LinkEvent) {
        self.host.borrow_mut().event(self.slot, ev);
    }

    /// Runs until the node drops its command sender (end of run).
    pub async fn run(mut self) {
        let mut attempt = 0u32;
        loop {
            if !self.sit_out_cut().await {
                break;
            }
            let conn = if self.spec.dialer() { self.dial(&mut attempt).await } else { self.wait_accept().await };
            let conn = match conn {
                Some(Attempt::Connected(c)) => *c,
                Some(Attempt::Interrupted) => continue,
                None => break,
            };
            attempt = 0;
            match self.stream(conn).await {
                Ok(()) => break,
                // The peer's process may be gone, or a fault cut the connection before our end
                // reached it: only a new connection can bring it, so the link does not stop.
                Err(reason) if self.both_ended() => {
                    tracing::debug!(peer = %self.spec.peer, %reason, "link closed after both streams ended")
                }
                Err(reason) => self.event(LinkEvent::Down { reason }),
            }
        }
    }

    /// Applies a command; true when it interrupts the current connection or attempt.
    fn command(&mut self, cmd: LinkCmd) -> bool {
        match cmd {
            LinkCmd::Reset => true,
            LinkCmd::Fault(LinkFault::Cut { lasting }) => {
                tracing::warn!(peer = %self.spec.peer, ?lasting, "fault layer: link cut");
                self.cut_until = Some(Instant::now() + lasting);
                true
            }
            LinkCmd::Fault(LinkFault::Delay { hold, lasting }) => {
                tracing::warn!(peer = %self.spec.peer, ?hold, ?lasting, "fault layer: delaying every frame");
                self.host.borrow_mut().side(self.slot).delay(hold, lasting);
                false
            }
            // Told again where the peer already is (a resumed coordinator's reminder): nothing.
            LinkCmd::Redirect(addr) if addr == self.spec.peer_addr => false,
            LinkCmd::Redirect(addr) => {
                tracing::info!(peer = %self.spec.peer, addr = %crate::net::printable(&addr, 64), "peer moved");
                self.spec.peer_addr = addr;
                self.recv_next = self.host.borrow_mut().peer_restarted(self.slot);
                // The peer restarted: a dialer's connection is dead to it; an acceptor waits
                // for the peer's new one.
                self.spec.dialer()
            }
        }
    }

    /// While the link is cut: refuse the peer, obey commands. False when the run ended meanwhile.
    async fn sit_out_cut(&mut self) -> bool {
        while let Some(until) = self.cut_until {
            if Instant::now() >= until {
                self.cut_until = None;
                tracing::info!(peer = %self.spec.peer, "fault layer: link repaired");
                break;
            }
            tokio::select! {
                c = self.cmds.recv() => match c { Some(c) => { self.command(c); } None => return false },
                a = self.accepted.recv() => if let Some(a) = a { a.refuse(crate::net::proto::Refusal::Partitioned).await; },
                _ = tokio::time::sleep_until(until) => {}
            }
        }
        true
    }

    /// Dials with backoff until a handshake succeeds; None when the run is over.
    async fn dial(&mut self, attempt: &mut u32) -> Option<Attempt> {
        loop {
            if *attempt > 0 {
                let until = Instant::now() + timeouts::redial_backoff(*attempt);
                loop {
                    tokio::select! {
                        c = self.cmds.recv() => {
                            let c = c?;
                            let redirect = matches!(c, LinkCmd::Redirect(_));
                            if self.command(c) && !redirect {
                                return Some(Attempt::Interrupted);
                            }
                            // The peer is back at a new address: dial it now.
                            if redirect {
                                break;
                            }
                        },
                        _ = tokio::time::sleep_until(until) => break,
                    }
                }
            }
            *attempt += 1;
            match self.dialer_handshake().await {
                Ok(c) => return Some(Attempt::Connected(Box::new(c))),
                Err(e) if self.both_ended() => {
                    tracing::debug!(peer = %self.spec.peer, "link handshake after both streams ended failed: {e}")
                }
                Err(e) => tracing::warn!(peer = %self.spec.peer, "link handshake failed: {e}"),
            }
        }
    }

    async fn wait_accept(&mut self) -> Option<Attempt> {
        loop {
            tokio::select! {
                c = self.cmds.recv() => if self.command(c?) { return Some(Attempt::Interrupted); },
                a = self.accepted.recv() => match self.acceptor_handshake(a?).await {
                    Ok(c) => return Some(Attempt::Connected(Box::new(c))),
                    Err(e) => tracing::warn!(peer = %self.spec.peer, "link handshake failed: {e}"),
                },
            }
        }
    }
}
