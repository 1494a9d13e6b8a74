//! One graph edge, seen from one end: connect or accept, authenticate, agree on resume points,
//! replay what the peer missed (or resync it at full precision when the history is too short),
//! then stream headerless frames both ways until the connection breaks, and start over.
//! `handshake` holds the authentication on both sides.

mod handshake;
mod outbox;
pub use handshake::{accept_loop, Route};

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::mpsc;
use tokio::time::Instant;

use self::outbox::{Outbox, Plan};
use super::proto::{self, LinkFault, LinkMsg, LinkStats, Nonce, Resync, PROTOCOL_VERSION};
use super::transport::{self, Listener, Reader, TcpCounters, TransportError, Writer};
use super::{random_bytes, timeouts};
use crate::core::id::PlayerId;
use crate::player::LinkCodec;

/// A frame handed to every link, with the sender's x_hat after it (for a resync).
#[derive(Debug, Clone)]
pub struct OutFrame {
    /// Stream position of this frame.
    pub k: u64,
    /// Stream position after it: k + 1, or k + 2 when the sender refreshed x_hat at full
    /// precision after it (the peer must then be resynchronised).
    pub next_k: u64,
    pub bytes: Arc<[u8]>,
    pub payload_bits: u64,
    /// The sender's stream state after this frame, for resyncing a peer.
    pub state: Arc<Resync>,
}

impl OutFrame {
    fn refresh(&self) -> bool {
        self.next_k > self.k + 1
    }
}

#[derive(Debug)]
pub enum LinkEvent {
    Frame { peer: PlayerId, k: u64, bytes: Vec<u8> },
    Resync { peer: PlayerId, resync: Resync },
    Up { peer: PlayerId },
    Down { peer: PlayerId, reason: String },
}

/// Commands from the node, including the transport's fault layer.
#[derive(Debug, Clone)]
pub enum LinkCmd {
    /// Close the current connection (the dialer reconnects).
    Reset,
    /// The transport's fault layer: cut the link, or delay its frames.
    Fault(LinkFault),
    /// The peer restarted and listens here now.
    Redirect(String),
    /// The run is ending: a peer hanging up is now expected, not a fault to repair.
    Finishing,
}

/// Counters that refused connections feed, shared by a node's links and acceptor.
#[derive(Debug, Default)]
pub struct Refusals {
    pub bad_handshakes: AtomicU64,
    pub auth_failures: AtomicU64,
}

/// An authenticated connection, handed to its link to finish.
pub struct Accepted {
    reader: Reader,
    writer: Writer,
    /// The next k the dialer expects from us.
    resume: u64,
    /// The resume point we announced in the Challenge.
    announced: u64,
    incoming: Option<Resync>,
}

pub struct LinkSpec {
    pub me: PlayerId,
    pub peer: PlayerId,
    /// The lower id dials.
    pub peer_addr: String,
    pub secret: Arc<[u8]>,
    pub digest: String,
    pub codec: LinkCodec,
    pub history: usize,
    /// Where the streams stand when the link starts: zero for a fresh run, the neighbours'
    /// state for a player restarted after a kill.
    pub start: LinkStart,
}

#[derive(Debug, Clone, Default)]
pub struct LinkStart {
    /// The next k this end expects from the peer.
    pub recv_next: u64,
    /// Frames this end's stream already holds (sent by an earlier incarnation).
    pub produced: u64,
    /// The stream state after frame produced - 1, for resyncing a peer that lags.
    pub latest: Option<Resync>,
}

impl LinkSpec {
    fn dialer(&self) -> bool {
        self.me < self.peer
    }
}

/// (dialer, acceptor) ids as MAC input.
fn ids(me: PlayerId, peer: PlayerId, dialer: bool) -> ([u8; 4], [u8; 4]) {
    let (from, to) = if dialer { (me, peer) } else { (peer, me) };
    (proto::id_bytes(from), proto::id_bytes(to))
}

enum Attempt {
    Connected(Conn),
    /// A command (reset, cut) ended the attempt; go round again.
    Interrupted,
    /// The run is over.
    Over,
}

struct Conn {
    reader: Reader,
    writer: Writer,
    /// TCP_INFO already counted for this link's earlier connections.
    base: TcpCounters,
}

pub struct Link {
    spec: LinkSpec,
    out: mpsc::UnboundedReceiver<OutFrame>,
    accepted: mpsc::Receiver<Accepted>,
    cmds: mpsc::UnboundedReceiver<LinkCmd>,
    events: mpsc::UnboundedSender<LinkEvent>,
    report: Arc<Mutex<LinkStats>>,
    refusals: Arc<Refusals>,
    outbox: Outbox,
    /// The next k this end expects from the peer: its resume point (shared with the acceptor).
    recv_next: u64,
    shared_next: Arc<AtomicU64>,
    tcp_total: TcpCounters,
    finishing: bool,
    cut_until: Option<Instant>,
    delay: Option<(Duration, Instant)>,
    /// Frames held by the delay fault: (due, bytes), in order.
    held: VecDeque<(Instant, Arc<[u8]>)>,
}

pub struct LinkHandles {
    pub out: mpsc::UnboundedSender<OutFrame>,
    pub accepted: mpsc::Sender<Accepted>,
    pub recv_next: Arc<AtomicU64>,
    pub cmds: mpsc::UnboundedSender<LinkCmd>,
    pub report: Arc<Mutex<LinkStats>>,
}

impl Link {
    pub fn new(spec: LinkSpec, events: mpsc::UnboundedSender<LinkEvent>, refusals: Arc<Refusals>) -> (Self, LinkHandles) {
        let (out_tx, out) = mpsc::unbounded_channel();
        let (acc_tx, accepted) = mpsc::channel(8);
        let (cmd_tx, cmds) = mpsc::unbounded_channel();
        let report = Arc::new(Mutex::new(LinkStats::default()));
        let outbox = Outbox::new(spec.history, spec.start.produced, spec.start.latest.clone());
        let recv_next = spec.start.recv_next;
        let shared_next = Arc::new(AtomicU64::new(recv_next));
        let link = Self {
            spec,
            out,
            accepted,
            cmds,
            events,
            report: report.clone(),
            refusals,
            outbox,
            recv_next,
            shared_next: shared_next.clone(),
            tcp_total: TcpCounters::default(),
            finishing: false,
            cut_until: None,
            delay: None,
            held: VecDeque::new(),
        };
        (link, LinkHandles { out: out_tx, accepted: acc_tx, recv_next: shared_next, cmds: cmd_tx, report })
    }

    fn push(&mut self, f: OutFrame) {
        let mut r = self.report.lock().expect("report lock");
        r.frames_queued += 1;
        r.payload_bits += f.payload_bits;
        if f.k > 0 {
            r.steady_frames += 1;
            r.steady_payload_bits += f.payload_bits;
        }
        drop(r);
        self.outbox.push(f);
    }

    /// Runs until the node drops its sender (end of run).
    pub async fn run(mut self) {
        let mut attempt = 0u32;
        loop {
            if !self.sit_out_cut().await {
                break;
            }
            let conn = if self.spec.dialer() { self.dial(&mut attempt).await } else { self.wait_accept().await };
            let conn = match conn {
                Attempt::Connected(c) => c,
                Attempt::Interrupted => continue,
                Attempt::Over => break,
            };
            attempt = 0;
            let end = self.stream(conn).await;
            match end {
                Ok(()) => break,
                Err(_) if self.finishing => break,
                Err(reason) => {
                    let _ = self.events.send(LinkEvent::Down { peer: self.spec.peer, reason });
                }
            }
        }
        let mut r = self.report.lock().expect("report lock");
        r.tcp_bytes_sent = self.tcp_total.bytes_sent;
        r.tcp_segs_out = self.tcp_total.segs_out;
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
                self.delay = Some((hold, Instant::now() + lasting));
                false
            }
            LinkCmd::Redirect(addr) => {
                tracing::info!(peer = %self.spec.peer, %addr, "peer moved");
                self.spec.peer_addr = addr;
                false
            }
            LinkCmd::Finishing => {
                self.finishing = true;
                false
            }
        }
    }

    /// While the link is cut: keep collecting frames, refuse the peer, obey commands. False when
    /// the run ended meanwhile.
    async fn sit_out_cut(&mut self) -> bool {
        while let Some(until) = self.cut_until {
            if Instant::now() >= until {
                self.cut_until = None;
                tracing::info!(peer = %self.spec.peer, "fault layer: link repaired");
                break;
            }
            tokio::select! {
                f = self.out.recv() => match f { Some(f) => self.push(f), None => return false },
                c = self.cmds.recv() => if let Some(c) = c { self.command(c); },
                a = self.accepted.recv() => if let Some(mut a) = a {
                    let _ = a.writer.send(&LinkMsg::Refused { reason: "link partitioned (fault layer)".into() }).await;
                },
                _ = tokio::time::sleep_until(until) => {}
            }
        }
        true
    }

    /// Dials with backoff until a handshake succeeds. Frames and commands that arrive while it
    /// waits are handled without restarting the wait (frames come every tick, faster than the
    /// backoff, and must not postpone the dial forever).
    async fn dial(&mut self, attempt: &mut u32) -> Attempt {
        loop {
            if *attempt > 0 {
                let until = Instant::now() + timeouts::redial_backoff(*attempt);
                loop {
                    tokio::select! {
                        f = self.out.recv() => match f { Some(f) => self.push(f), None => return Attempt::Over },
                        c = self.cmds.recv() => if let Some(c) = c {
                            let redirect = matches!(c, LinkCmd::Redirect(_));
                            if self.command(c) {
                                return Attempt::Interrupted;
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
            let Ok((reader, writer)) = transport::connect(&self.spec.peer_addr).await else { continue };
            match self.dialer_handshake(reader, writer).await {
                Ok(c) => return Attempt::Connected(c),
                Err(e) => tracing::warn!(peer = %self.spec.peer, "link handshake failed: {e}"),
            }
        }
    }

    async fn wait_accept(&mut self) -> Attempt {
        loop {
            tokio::select! {
                f = self.out.recv() => match f { Some(f) => self.push(f), None => return Attempt::Over },
                c = self.cmds.recv() => if let Some(c) = c { if self.command(c) { return Attempt::Interrupted; } },
                a = self.accepted.recv() => {
                    let Some(a) = a else { return Attempt::Over };
                    match self.acceptor_handshake(a).await {
                        Ok(c) => return Attempt::Connected(c),
                        Err(e) => tracing::warn!(peer = %self.spec.peer, "link handshake failed: {e}"),
                    }
                }
            }
        }
    }

    fn drain(&mut self) {
        while let Ok(f) = self.out.try_recv() {
            self.push(f);
        }
    }

    fn resync_for(&mut self, resume: u64) -> Result<(Option<Resync>, Option<u64>), String> {
        self.drain();
        Ok(match self.outbox.plan(resume)? {
            Plan::Nothing => (None, None),
            Plan::Replay(from) => (None, Some(from)),
            Plan::Resync(r) => (Some(r), None),
        })
    }

    fn expected_len(&self) -> usize {
        match &self.spec.codec {
            LinkCodec::Quantized { first, .. } => first.symbols(),
            LinkCodec::Float64 { n } => *n,
        }
    }

    /// Streams until the run ends (Ok) or the connection breaks (Err with the reason).
    async fn stream(&mut self, mut c: Conn) -> Result<(), String> {
        // Frames still held by a delay belong to the old connection; replay covers them.
        self.held.clear();
        let result = loop {
            let next_due = self.held.front().map(|h| h.0);
            tokio::select! {
                cmd = self.cmds.recv() => {
                    if let Some(cmd) = cmd {
                        if self.command(cmd) {
                            break Err("closed by command or fault layer".to_string());
                        }
                    }
                }
                a = self.accepted.recv(), if !self.spec.dialer() => {
                    // The dialer came back on a new connection: the old one is dead to it.
                    let Some(a) = a else { continue };
                    self.fold_tcp(&c);
                    self.held.clear();
                    match self.acceptor_handshake(a).await {
                        Ok(next) => c = next,
                        Err(e) => break Err(format!("reconnection failed: {e}")),
                    }
                }
                _ = tokio::time::sleep_until(next_due.unwrap_or_else(Instant::now)), if next_due.is_some() => {
                    let (_, bytes) = self.held.pop_front().expect("a held frame is due");
                    if let Err(e) = self.write_frame(&mut c, &bytes).await {
                        break Err(e);
                    }
                }
                f = self.out.recv() => {
                    let Some(f) = f else { break Ok(()) };
                    let bytes = f.bytes.clone();
                    let refresh = f.refresh();
                    self.push(f);
                    if refresh {
                        // Reconnect so the handshake carries the full-precision state.
                        break Err("refreshing the peer's decoder at full precision".to_string());
                    }
                    let now = Instant::now();
                    match self.delay {
                        Some((hold, until)) if now < until => self.held.push_back((now + hold, bytes)),
                        // Order is kept: nothing overtakes a frame still held.
                        _ if !self.held.is_empty() => self.held.push_back((now, bytes)),
                        _ => {
                            if let Err(e) = self.write_frame(&mut c, &bytes).await {
                                break Err(e);
                            }
                        }
                    }
                }
                r = c.reader.frame(self.spec.codec.frame_len(self.recv_next)) => match r {
                    Ok(bytes) => {
                        let k = self.recv_next;
                        self.recv_next += 1;
                        self.shared_next.store(self.recv_next, Ordering::SeqCst);
                        self.report.lock().expect("report lock").frames_received += 1;
                        let _ = self.events.send(LinkEvent::Frame { peer: self.spec.peer, k, bytes });
                    }
                    Err(TransportError::Closed) => break Err("closed by peer".to_string()),
                    Err(e) => break Err(format!("read: {e}")),
                },
            }
        };
        self.fold_tcp(&c);
        c.writer.shutdown().await;
        result
    }

    async fn write_frame(&mut self, c: &mut Conn, bytes: &[u8]) -> Result<(), String> {
        c.writer.raw(bytes).await.map_err(|e| format!("write: {e}"))?;
        self.report.lock().expect("report lock").wire_frame_bytes += bytes.len() as u64;
        Ok(())
    }

    fn fold_tcp(&mut self, c: &Conn) {
        if let Some(t) = c.writer.tcp_counters() {
            self.tcp_total = TcpCounters { bytes_sent: c.base.bytes_sent + t.bytes_sent, segs_out: c.base.segs_out + t.segs_out };
        }
    }
}
