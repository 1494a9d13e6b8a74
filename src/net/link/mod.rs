//! One graph edge, seen from one end: connect or accept, authenticate (a session bound to the
//! whole handshake), agree on where each side resumes, replay what the peer missed (or resync it
//! at full precision), then stream items both ways: data frames, in-band controls, and tags
//! that prove the stream was not changed on the way. A link closes only when its socket fails,
//! a tag fails, or a fault cuts it; then it starts over. `outbox` is the replay decision,
//! `handshake` the authentication on both sides, `stream` the connected phase.

mod handshake;
mod outbox;
mod stream;

pub use handshake::{accept_loop, Route};

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::time::Instant;

use self::handshake::Accepted;
use self::outbox::Outbox;
use super::proto::{LinkFault, LinkStats, Resume, Resync};
use super::timeouts;
use super::transport::{Reader, TcpCounters, Writer};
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

#[derive(Debug)]
pub enum LinkEvent {
    /// A data frame or a stream state from the peer, in stream order.
    Item {
        peer: PlayerId,
        item: Item,
    },
    /// The peer's stream ended: everything it will ever send has arrived.
    Ended {
        peer: PlayerId,
    },
    Up {
        peer: PlayerId,
    },
    Down {
        peer: PlayerId,
        reason: String,
    },
    /// A tag did not verify at stream position k: the link was dropped and the copy will be
    /// resynchronised.
    Tampered {
        peer: PlayerId,
        k: u64,
    },
}

/// Commands from the node, in one queue so items and the end keep their order.
#[derive(Debug, Clone)]
pub enum LinkCmd {
    Send(OutItem),
    /// Close the current connection (the dialer reconnects).
    Reset,
    /// The transport's fault layer: cut the link, or delay its frames.
    Fault(LinkFault),
    /// The peer restarted and listens here now.
    Redirect(String),
    /// The run is over: end the stream; a peer hanging up is now expected.
    Finish,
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
    /// The node's next tick, which a lockstep resync aims at (u64::MAX in real time).
    pub need: Arc<AtomicU64>,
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
    fn dialer(&self) -> bool {
        self.me < self.peer
    }
}

enum Attempt {
    Connected(Box<Conn>),
    /// A command (reset, cut) ended the attempt; go round again.
    Interrupted,
    /// The run is over.
    Over,
}

/// One authenticated connection.
struct Conn {
    reader: Reader,
    writer: Writer,
    /// TCP_INFO already counted for this link's earlier connections.
    base: TcpCounters,
    tags: stream::Tags,
}

pub struct Link {
    spec: LinkSpec,
    cmds: mpsc::UnboundedReceiver<LinkCmd>,
    accepted: mpsc::Receiver<Accepted>,
    events: mpsc::UnboundedSender<LinkEvent>,
    report: Arc<Mutex<LinkStats>>,
    refusals: Arc<Refusals>,
    outbox: Outbox,
    /// The next stream position expected from the peer: every item before it was delivered.
    recv_next: u64,
    /// The copy cannot be trusted (a tag failed): the next connection asks for a resync.
    resync_needed: bool,
    tcp_total: TcpCounters,
    finishing: bool,
    cut_until: Option<Instant>,
    delay: Option<(Duration, Instant)>,
    /// Bytes held by the delay fault: (due, bytes), in order.
    held: VecDeque<(Instant, Arc<[u8]>)>,
}

pub struct LinkHandles {
    pub cmds: mpsc::UnboundedSender<LinkCmd>,
    pub accepted: mpsc::Sender<Accepted>,
    pub report: Arc<Mutex<LinkStats>>,
}

impl Link {
    pub fn new(spec: LinkSpec, events: mpsc::UnboundedSender<LinkEvent>, refusals: Arc<Refusals>) -> (Self, LinkHandles) {
        let (cmd_tx, cmds) = mpsc::unbounded_channel();
        let (acc_tx, accepted) = mpsc::channel(4);
        let start = spec.start.clone();
        let report = Arc::new(Mutex::new(LinkStats { start_position: start.recv_next, ..Default::default() }));
        let link = Self {
            outbox: Outbox::new(spec.history, start.produced, start.latest),
            recv_next: start.recv_next,
            spec,
            cmds,
            accepted,
            events,
            report: report.clone(),
            refusals,
            resync_needed: false,
            tcp_total: TcpCounters::default(),
            finishing: false,
            cut_until: None,
            delay: None,
            held: VecDeque::new(),
        };
        (link, LinkHandles { cmds: cmd_tx, accepted: acc_tx, report })
    }

    fn stats(&self) -> std::sync::MutexGuard<'_, LinkStats> {
        self.report.lock().expect("link stats lock")
    }

    /// Where this end resumes the peer's stream.
    fn resume(&self) -> Resume {
        Resume { next_k: self.recv_next, need: self.spec.need.load(Ordering::Relaxed), resync: self.resync_needed }
    }

    fn queue(&mut self, item: OutItem) {
        let mut r = self.stats();
        match item.kind {
            OutKind::Data { payload_bits } => {
                r.frames_queued += 1;
                r.payload_bits += payload_bits;
                if item.k > 0 {
                    r.steady_frames += 1;
                    r.steady_payload_bits += payload_bits;
                }
            }
            OutKind::State(kind) => {
                *r.controls_sent.of(kind) += 1;
                *r.control_bytes.of(kind) += item.bytes.len() as u64;
            }
        }
        drop(r);
        self.outbox.push(item);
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
                Attempt::Connected(c) => *c,
                Attempt::Interrupted => continue,
                Attempt::Over => break,
            };
            attempt = 0;
            match self.stream(conn).await {
                Ok(()) => break,
                Err(_) if self.finishing => break,
                Err(reason) => {
                    let _ = self.events.send(LinkEvent::Down { peer: self.spec.peer, reason });
                }
            }
        }
        let mut r = self.stats();
        r.tcp_bytes_sent = self.tcp_total.bytes_sent;
        r.tcp_segs_out = self.tcp_total.segs_out;
    }

    /// Applies a command while no connection is up; true when it interrupts the attempt.
    fn offline(&mut self, cmd: LinkCmd) -> bool {
        match cmd {
            LinkCmd::Send(item) => {
                self.queue(item);
                false
            }
            LinkCmd::Finish => {
                self.finishing = true;
                false
            }
            other => self.command(other),
        }
    }

    /// Applies a command that is not an item; true when it interrupts the connection or attempt.
    fn command(&mut self, cmd: LinkCmd) -> bool {
        match cmd {
            LinkCmd::Send(_) | LinkCmd::Finish => unreachable!("items and the end are streamed or queued by the caller"),
            LinkCmd::Reset => true,
            LinkCmd::Fault(LinkFault::Cut { lasting }) => {
                tracing::warn!(peer = %self.spec.peer, ?lasting, "fault layer: link cut");
                self.cut_until = Some(Instant::now() + lasting);
                true
            }
            LinkCmd::Fault(LinkFault::Delay { hold, lasting }) => {
                tracing::warn!(peer = %self.spec.peer, ?hold, ?lasting, "fault layer: delaying every frame");
                self.delay = Some((hold, Instant::now() + lasting));
                false
            }
            LinkCmd::Redirect(addr) => {
                tracing::info!(peer = %self.spec.peer, %addr, "peer moved");
                self.spec.peer_addr = addr;
                // The peer restarted: a dialer's connection is dead to it; an acceptor waits
                // for the peer's new one.
                self.spec.dialer()
            }
        }
    }

    /// While the link is cut: keep collecting items, refuse the peer, obey commands. False when
    /// the run ended meanwhile.
    async fn sit_out_cut(&mut self) -> bool {
        while let Some(until) = self.cut_until {
            if Instant::now() >= until {
                self.cut_until = None;
                tracing::info!(peer = %self.spec.peer, "fault layer: link repaired");
                break;
            }
            tokio::select! {
                c = self.cmds.recv() => match c { Some(c) => { self.offline(c); } None => return false },
                a = self.accepted.recv() => if let Some(a) = a { a.refuse(crate::net::proto::Refusal::Partitioned).await; },
                _ = tokio::time::sleep_until(until) => {}
            }
        }
        true
    }

    /// Dials with backoff until a handshake succeeds. Items and commands that arrive while it
    /// waits are handled without restarting the wait (items come every tick, faster than the
    /// backoff, and must not postpone the dial forever).
    async fn dial(&mut self, attempt: &mut u32) -> Attempt {
        loop {
            if *attempt > 0 {
                let until = Instant::now() + timeouts::redial_backoff(*attempt);
                loop {
                    tokio::select! {
                        c = self.cmds.recv() => match c {
                            None => return Attempt::Over,
                            Some(c) => {
                                let redirect = matches!(c, LinkCmd::Redirect(_));
                                if self.offline(c) && !redirect {
                                    return Attempt::Interrupted;
                                }
                                // The peer is back at a new address: dial it now.
                                if redirect {
                                    break;
                                }
                            }
                        },
                        _ = tokio::time::sleep_until(until) => break,
                    }
                }
            }
            *attempt += 1;
            match self.dialer_handshake().await {
                Ok(c) => return Attempt::Connected(Box::new(c)),
                Err(e) => tracing::warn!(peer = %self.spec.peer, "link handshake failed: {e}"),
            }
        }
    }

    async fn wait_accept(&mut self) -> Attempt {
        loop {
            tokio::select! {
                c = self.cmds.recv() => match c {
                    None => return Attempt::Over,
                    Some(c) => if self.offline(c) { return Attempt::Interrupted; },
                },
                a = self.accepted.recv() => {
                    let Some(a) = a else { return Attempt::Over };
                    match self.acceptor_handshake(a).await {
                        Ok(c) => return Attempt::Connected(Box::new(c)),
                        Err(e) => tracing::warn!(peer = %self.spec.peer, "link handshake failed: {e}"),
                    }
                }
            }
        }
    }

    /// Delivers an item from the peer to the node.
    fn deliver(&mut self, item: Item) {
        let peer = self.spec.peer;
        match &item {
            Item::Data { .. } => self.stats().frames_received += 1,
            Item::State { kind: Control::Resync, .. } => self.resync_needed = false,
            _ => {}
        }
        let _ = self.events.send(LinkEvent::Item { peer, item });
    }
}
