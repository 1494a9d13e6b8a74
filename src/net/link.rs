//! One graph edge, seen from one end: connect or accept, authenticate, agree on resume points,
//! replay what the peer missed (or resync it at full precision when the history is too short),
//! then stream headerless frames both ways until the connection breaks, and start over.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::mpsc;

use super::proto::{self, LinkMsg, LinkReport, Nonce, Resync, PROTOCOL_VERSION};
use super::random_bytes;
use super::transport::{self, Listener, Reader, TcpCounters, TransportError, Writer};
use crate::player::LinkCodec;

const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(5);

/// A frame handed to every link, with the sender's x_hat after it (for a resync).
#[derive(Debug, Clone)]
pub struct OutFrame {
    pub k: u64,
    pub bytes: Arc<[u8]>,
    pub payload_bits: u64,
    pub xhat: Arc<[f64]>,
}

#[derive(Debug)]
pub enum LinkEvent {
    Frame { peer: u32, k: u64, bytes: Vec<u8> },
    Resync { peer: u32, resync: Resync },
    Up { peer: u32 },
    Down { peer: u32, reason: String },
}

#[derive(Debug, Clone, Copy)]
pub enum LinkCmd {
    /// Close the current connection (the dialer reconnects).
    Reset,
    /// The run is ending: a peer hanging up is now expected, not a fault to repair.
    Finishing,
}

/// Counters that refused connections feed, shared by a node's links and acceptor.
#[derive(Debug, Default)]
pub struct Refusals {
    pub bad_handshakes: AtomicU64,
    pub auth_failures: AtomicU64,
}

/// A connection that passed the acceptor's first checks, waiting for its link to finish it.
pub struct Accepted {
    reader: Reader,
    writer: Writer,
    nonce: Nonce,
    resume: u64,
}

pub struct LinkSpec {
    pub me: u32,
    pub peer: u32,
    /// The lower id dials.
    pub peer_addr: String,
    pub secret: Arc<[u8]>,
    pub digest: String,
    pub codec: LinkCodec,
    pub history: usize,
}

impl LinkSpec {
    fn dialer(&self) -> bool {
        self.me < self.peer
    }
}

/// Frames produced so far and the newest `cap` of them.
struct Outbox {
    history: VecDeque<OutFrame>,
    produced: u64,
    latest: Option<Arc<[f64]>>,
    cap: usize,
}

enum Plan {
    Nothing,
    Replay(u64),
    Resync(Resync),
}

impl Outbox {
    fn push(&mut self, f: OutFrame) {
        self.produced = f.k + 1;
        self.latest = Some(f.xhat.clone());
        self.history.push_back(f);
        while self.history.len() > self.cap {
            self.history.pop_front();
        }
    }

    fn plan(&self, resume: u64) -> Result<Plan, String> {
        if resume > self.produced {
            return Err(format!("peer resumes at k = {resume}, but only {} frames exist", self.produced));
        }
        if resume == self.produced {
            return Ok(Plan::Nothing);
        }
        if self.history.front().is_some_and(|f| f.k <= resume) {
            return Ok(Plan::Replay(resume));
        }
        let xhat = self.latest.as_ref().expect("frames were produced").to_vec();
        Ok(Plan::Resync(Resync { next_k: self.produced, xhat }))
    }
}

fn ids(me: u32, peer: u32, dialer: bool) -> ([u8; 4], [u8; 4]) {
    let (from, to) = if dialer { (me, peer) } else { (peer, me) };
    (from.to_be_bytes(), to.to_be_bytes())
}

/// Accepts data connections, checks version, digest and ids, and routes each to its link.
pub async fn accept_loop(
    listener: Listener,
    me: u32,
    digest: String,
    routes: HashMap<u32, mpsc::Sender<Accepted>>,
    refusals: Arc<Refusals>,
) {
    let routes = Arc::new(routes);
    loop {
        let Ok((mut r, mut w, addr)) = listener.accept().await else { continue };
        let (routes, digest, refusals) = (routes.clone(), digest.clone(), refusals.clone());
        tokio::spawn(async move {
            let refuse = |reason: String| {
                refusals.bad_handshakes.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%addr, %reason, "refused data connection");
                reason
            };
            let reason = match r.recv_timeout::<LinkMsg>(HANDSHAKE_TIMEOUT).await {
                Ok(LinkMsg::Hello { version, digest: d, from, to, nonce, resume }) => {
                    if version != PROTOCOL_VERSION {
                        refuse(format!("protocol version {version}, this player speaks {PROTOCOL_VERSION}"))
                    } else if d != digest {
                        refuse(format!("scenario digest {d} is not this run's {digest}"))
                    } else if to != me {
                        refuse(format!("hello addressed to player {to}, this is player {me}"))
                    } else if from > me && routes.contains_key(&from) {
                        refuse(format!("player {from} has the higher id and must accept, not dial, player {me}"))
                    } else if let Some(route) = routes.get(&from) {
                        let _ = route.send(Accepted { reader: r, writer: w, nonce, resume }).await;
                        return;
                    } else {
                        refuse(format!("player {from} is not a neighbour of player {me}"))
                    }
                }
                Ok(other) => refuse(format!("expected Hello, got {other:?}")),
                Err(e) => refuse(format!("bad handshake: {e}")),
            };
            let _ = w.send(&LinkMsg::Refused { reason }).await;
        });
    }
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
    report: Arc<Mutex<LinkReport>>,
    refusals: Arc<Refusals>,
    outbox: Outbox,
    /// The next k this end expects from the peer: its resume point.
    recv_next: u64,
    tcp_total: TcpCounters,
    finishing: bool,
}

pub struct LinkHandles {
    pub out: mpsc::UnboundedSender<OutFrame>,
    pub accepted: mpsc::Sender<Accepted>,
    pub cmds: mpsc::UnboundedSender<LinkCmd>,
    pub report: Arc<Mutex<LinkReport>>,
}

impl Link {
    pub fn new(spec: LinkSpec, events: mpsc::UnboundedSender<LinkEvent>, refusals: Arc<Refusals>) -> (Self, LinkHandles) {
        let (out_tx, out) = mpsc::unbounded_channel();
        let (acc_tx, accepted) = mpsc::channel(8);
        let (cmd_tx, cmds) = mpsc::unbounded_channel();
        let report = Arc::new(Mutex::new(LinkReport { peer: spec.peer, ..Default::default() }));
        let outbox = Outbox { history: VecDeque::new(), produced: 0, latest: None, cap: spec.history };
        let link = Self {
            spec,
            out,
            accepted,
            cmds,
            events,
            report: report.clone(),
            refusals,
            outbox,
            recv_next: 0,
            tcp_total: TcpCounters::default(),
            finishing: false,
        };
        (link, LinkHandles { out: out_tx, accepted: acc_tx, cmds: cmd_tx, report })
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
            let conn = if self.spec.dialer() { self.dial(&mut attempt).await } else { self.wait_accept().await };
            let Some(conn) = conn else { break };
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
        self.report.lock().expect("report lock").tcp_bytes_sent = self.tcp_total.bytes_sent;
        self.report.lock().expect("report lock").tcp_segs_out = self.tcp_total.segs_out;
    }

    /// Dials with backoff until a handshake succeeds; None when the run is over.
    async fn dial(&mut self, attempt: &mut u32) -> Option<Conn> {
        loop {
            let delay = Duration::from_millis((10u64 << (*attempt).min(6)).min(500));
            if *attempt > 0 {
                tokio::select! {
                    f = self.out.recv() => match f { Some(f) => { self.push(f); continue; } None => return None },
                    _ = tokio::time::sleep(delay) => {}
                }
            }
            *attempt += 1;
            let Ok((reader, writer)) = transport::connect(&self.spec.peer_addr).await else { continue };
            match self.dialer_handshake(reader, writer).await {
                Ok(c) => return Some(c),
                Err(e) => tracing::warn!(peer = self.spec.peer, "link handshake failed: {e}"),
            }
        }
    }

    async fn wait_accept(&mut self) -> Option<Conn> {
        loop {
            tokio::select! {
                f = self.out.recv() => match f { Some(f) => self.push(f), None => return None },
                a = self.accepted.recv() => {
                    let a = a?;
                    match self.acceptor_handshake(a).await {
                        Ok(c) => return Some(c),
                        Err(e) => tracing::warn!(peer = self.spec.peer, "link handshake failed: {e}"),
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

    fn auth_failed(&self, what: &str) -> String {
        self.refusals.auth_failures.fetch_add(1, Ordering::Relaxed);
        format!("{what} failed HMAC authentication")
    }

    async fn dialer_handshake(&mut self, mut reader: Reader, mut writer: Writer) -> Result<Conn, String> {
        let s = &self.spec;
        let nonce: Nonce = random_bytes();
        let hello =
            LinkMsg::Hello { version: PROTOCOL_VERSION, digest: s.digest.clone(), from: s.me, to: s.peer, nonce, resume: self.recv_next };
        writer.send(&hello).await.map_err(|e| e.to_string())?;
        let (nonce_a, peer_resume) = match reader.recv_timeout::<LinkMsg>(HANDSHAKE_TIMEOUT).await.map_err(|e| e.to_string())? {
            LinkMsg::Challenge { nonce: na, mac, resume } => {
                let (from, to) = ids(s.me, s.peer, true);
                if !proto::verify(&s.secret, "acceptor", &proto::link_fields(&nonce, &s.digest, &from, &to), &mac) {
                    return Err(self.auth_failed(&format!("player {}", s.peer)));
                }
                (na, resume)
            }
            LinkMsg::Refused { reason } => return Err(format!("refused by player {}: {reason}", s.peer)),
            other => return Err(format!("expected Challenge, got {other:?}")),
        };
        let (from, to) = ids(s.me, s.peer, true);
        let mac = proto::mac(&s.secret, "dialer", &proto::link_fields(&nonce_a, &s.digest, &from, &to));
        let (resync, replay) = self.resync_for(peer_resume)?;
        let sent_resync = resync.as_ref().map(|r| r.xhat.len());
        writer.send(&LinkMsg::Response { mac, resync }).await.map_err(|e| e.to_string())?;
        let incoming = match reader.recv_timeout::<LinkMsg>(HANDSHAKE_TIMEOUT).await.map_err(|e| e.to_string())? {
            LinkMsg::Accept { resync } => resync,
            LinkMsg::Refused { reason } => return Err(format!("refused by player {}: {reason}", self.spec.peer)),
            other => return Err(format!("expected Accept, got {other:?}")),
        };
        self.established(reader, writer, incoming, replay, sent_resync).await
    }

    async fn acceptor_handshake(&mut self, a: Accepted) -> Result<Conn, String> {
        let Accepted { mut reader, mut writer, nonce, resume } = a;
        let s = &self.spec;
        let (from, to) = ids(s.me, s.peer, false);
        let nonce_a: Nonce = random_bytes();
        let mac = proto::mac(&s.secret, "acceptor", &proto::link_fields(&nonce, &s.digest, &from, &to));
        writer.send(&LinkMsg::Challenge { nonce: nonce_a, mac, resume: self.recv_next }).await.map_err(|e| e.to_string())?;
        let incoming = match reader.recv_timeout::<LinkMsg>(HANDSHAKE_TIMEOUT).await.map_err(|e| e.to_string())? {
            LinkMsg::Response { mac, resync } => {
                if !proto::verify(&s.secret, "dialer", &proto::link_fields(&nonce_a, &s.digest, &from, &to), &mac) {
                    let why = self.auth_failed(&format!("connection claiming to be player {}", s.peer));
                    let _ = writer.send(&LinkMsg::Refused { reason: why.clone() }).await;
                    return Err(why);
                }
                resync
            }
            other => return Err(format!("expected Response, got {other:?}")),
        };
        let (resync, replay) = self.resync_for(resume)?;
        let sent_resync = resync.as_ref().map(|r| r.xhat.len());
        writer.send(&LinkMsg::Accept { resync }).await.map_err(|e| e.to_string())?;
        self.established(reader, writer, incoming, replay, sent_resync).await
    }

    /// After a successful handshake: apply an incoming resync, replay what the peer missed.
    async fn established(
        &mut self,
        reader: Reader,
        mut writer: Writer,
        incoming: Option<Resync>,
        replay: Option<u64>,
        sent_resync: Option<usize>,
    ) -> Result<Conn, String> {
        let handshake = writer.bytes_written();
        if let Some(r) = incoming {
            if r.next_k < self.recv_next || r.xhat.len() != self.expected_len() {
                return Err(format!(
                    "resync to k = {} with {} values is not valid here (expecting k >= {})",
                    r.next_k,
                    r.xhat.len(),
                    self.recv_next
                ));
            }
            self.recv_next = r.next_k;
            self.report.lock().expect("report lock").resyncs_received += 1;
            let _ = self.events.send(LinkEvent::Resync { peer: self.spec.peer, resync: r });
        }
        let mut replayed = (0u64, 0u64);
        if let Some(from) = replay {
            let frames: Vec<Arc<[u8]>> = self.outbox.history.iter().filter(|f| f.k >= from).map(|f| f.bytes.clone()).collect();
            for b in frames {
                writer.raw(&b).await.map_err(|e| e.to_string())?;
                replayed = (replayed.0 + 1, replayed.1 + b.len() as u64);
            }
        }
        {
            let mut rep = self.report.lock().expect("report lock");
            rep.connections += 1;
            rep.frames_replayed += replayed.0;
            rep.replay_bytes += replayed.1;
            match sent_resync {
                // A resync travels inside the handshake: count its values as resync, the rest as handshake.
                Some(n) => {
                    rep.resyncs_sent += 1;
                    rep.resync_bytes += 8 * n as u64 + 10;
                    rep.handshake_bytes += handshake.saturating_sub(8 * n as u64 + 10);
                }
                None => rep.handshake_bytes += handshake,
            }
        }
        let _ = self.events.send(LinkEvent::Up { peer: self.spec.peer });
        Ok(Conn { reader, base: self.tcp_total, writer })
    }

    fn expected_len(&self) -> usize {
        match &self.spec.codec {
            LinkCodec::Quantized { first, .. } => first.symbols(),
            LinkCodec::Float64 { n } => *n,
        }
    }

    /// Streams until the run ends (Ok) or the connection breaks (Err with the reason).
    async fn stream(&mut self, mut c: Conn) -> Result<(), String> {
        let result = loop {
            tokio::select! {
                cmd = self.cmds.recv() => match cmd {
                    Some(LinkCmd::Reset) => break Err("reset by command".to_string()),
                    Some(LinkCmd::Finishing) => self.finishing = true,
                    None => {}
                },
                a = self.accepted.recv(), if !self.spec.dialer() => {
                    // The dialer came back on a new connection: the old one is dead to it.
                    let Some(a) = a else { continue };
                    self.fold_tcp(&c);
                    match self.acceptor_handshake(a).await {
                        Ok(next) => c = next,
                        Err(e) => break Err(e),
                    }
                }
                f = self.out.recv() => {
                    let Some(f) = f else { break Ok(()) };
                    let bytes = f.bytes.clone();
                    self.push(f);
                    if let Err(e) = c.writer.raw(&bytes).await {
                        break Err(format!("write: {e}"));
                    }
                    self.report.lock().expect("report lock").wire_frame_bytes += bytes.len() as u64;
                }
                r = c.reader.frame(self.spec.codec.frame_len(self.recv_next)) => match r {
                    Ok(bytes) => {
                        let k = self.recv_next;
                        self.recv_next += 1;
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

    fn fold_tcp(&mut self, c: &Conn) {
        if let Some(t) = c.writer.tcp_counters() {
            self.tcp_total = TcpCounters { bytes_sent: c.base.bytes_sent + t.bytes_sent, segs_out: c.base.segs_out + t.segs_out };
        }
    }
}
