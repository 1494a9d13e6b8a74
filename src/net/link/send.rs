//! The send side of one link, driven synchronously by the node on its one thread: every item
//! goes into the outbox (for replays) and, while a connection is live, straight onto its socket
//! with a non-blocking write. The link's task only steps in for what must wait: bytes the socket
//! did not take, bytes a delay fault holds, and connections coming and going.

use std::collections::VecDeque;
use std::rc::Rc;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::Notify;
use tokio::time::Instant;

use super::outbox::{Outbox, Plan};
use super::{OutItem, OutKind};
use crate::net::proto::auth::StreamMac;
use crate::net::proto::{LinkStats, Resume, Resync};
use crate::net::transport::{SharedWriter, TcpCounters};
use crate::net::wire::{Control, Wire};

/// The live connection's writer and its tag state.
pub(super) struct Live {
    pub(super) writer: Rc<SharedWriter>,
    mac: StreamMac,
    /// The position of the last tag sent, and whether bytes went out since.
    last_tag: u64,
    pending: bool,
    /// The socket failed on a write: the link's task ends the connection.
    pub(super) broken: Option<String>,
}

pub struct SendSide {
    wire: Wire,
    tag_every: u64,
    outbox: Outbox,
    pub stats: LinkStats,
    pub(super) live: Option<Live>,
    /// Bytes still to write, in order: held by a delay fault until their time, or left over
    /// when the socket was full (due now).
    pub(super) held: VecDeque<(Instant, Arc<[u8]>)>,
    delay: Option<(Duration, Instant)>,
    /// Wakes the link's task: held bytes, a broken socket.
    pub(super) wake: Rc<Notify>,
    /// The stream's end went out: the peer hanging up is now expected.
    pub(super) ended: bool,
    /// TCP_INFO of this link's closed connections.
    tcp_base: TcpCounters,
    /// A time already past, for held bytes due at once.
    held_epoch: Instant,
}

impl SendSide {
    pub(super) fn new(wire: Wire, history: usize, tag_every: u64, produced: u64, latest: Option<Resync>, start_position: u64) -> Self {
        Self {
            wire,
            tag_every,
            outbox: Outbox::new(history, produced, latest),
            stats: LinkStats { start_position, ..Default::default() },
            live: None,
            held: VecDeque::new(),
            delay: None,
            wake: Rc::new(Notify::new()),
            ended: false,
            tcp_base: TcpCounters::default(),
            held_epoch: Instant::now(),
        }
    }

    /// The counters, with the kernel's view of every connection so far.
    pub fn final_stats(&self) -> LinkStats {
        let live = self.live.as_ref().and_then(|l| l.writer.tcp_counters()).unwrap_or_default();
        LinkStats {
            tcp_bytes_sent: self.tcp_base.bytes_sent + live.bytes_sent,
            tcp_segs_out: self.tcp_base.segs_out + live.segs_out,
            ..self.stats.clone()
        }
    }

    pub(super) fn plan(&self, resume: &Resume) -> Result<Plan, String> {
        self.outbox.plan(resume)
    }

    pub(super) fn outbox(&self) -> &Outbox {
        &self.outbox
    }

    pub(super) fn delay(&mut self, hold: Duration, lasting: Duration) {
        self.delay = Some((hold, Instant::now() + lasting));
    }

    /// The connection is caught up: from here items go straight onto it. `caught_up` says
    /// whether replayed or resynchronised bytes went out first; they get a tag at once.
    pub(super) fn go_live(&mut self, writer: Rc<SharedWriter>, mac: StreamMac, position: u64, caught_up: bool) {
        self.live = Some(Live { writer, mac, last_tag: position, pending: caught_up, broken: None });
        self.tag_if_due(position, true);
        // The end is the stream's last item and, like the others, owed to every connection
        // after it: there was none when it was sent, or the one it went out on may have died
        // before the peer read it. The peer takes a second end as the first.
        if self.ended {
            self.emit_end();
        }
    }

    /// The connection is gone; what it did not take is in the outbox for the next one.
    pub(super) fn drop_live(&mut self) {
        self.held.clear();
        if let Some(l) = self.live.take() {
            let t = l.writer.tcp_counters().unwrap_or_default();
            self.tcp_base =
                TcpCounters { bytes_sent: self.tcp_base.bytes_sent + t.bytes_sent, segs_out: self.tcp_base.segs_out + t.segs_out };
        }
    }

    pub fn send(&mut self, item: OutItem) {
        match item.kind {
            OutKind::Data { payload_bits } => {
                let s = &mut self.stats;
                s.frames_queued += 1;
                s.payload_bits += payload_bits;
                if item.k > 0 {
                    s.steady_frames += 1;
                    s.steady_payload_bits += payload_bits;
                }
            }
            OutKind::State(kind) => {
                *self.stats.controls_sent.of(kind) += 1;
                *self.stats.control_bytes.of(kind) += item.bytes.len() as u64;
            }
        }
        let (bytes, after, data) = (item.bytes.clone(), item.state.next_k, matches!(item.kind, OutKind::Data { .. }));
        self.outbox.push(item);
        if let Some(live) = &mut self.live {
            live.mac.update(&bytes);
            live.pending = true;
            if data {
                self.stats.wire_frame_bytes += bytes.len() as u64;
            }
            self.emit(bytes);
            self.tag_if_due(after, false);
        }
    }

    /// The stream ends: nothing more is sent on it. The end goes out now if the link is up,
    /// else when it next is.
    pub fn end(&mut self) {
        if self.ended {
            return;
        }
        self.ended = true;
        self.emit_end();
    }

    /// The last tag and the end, on the live connection; counted only when they go out.
    fn emit_end(&mut self) {
        if self.live.is_none() {
            return;
        }
        let at = self.outbox.produced();
        self.tag_if_due(at, true);
        let bytes: Arc<[u8]> = self.wire.encode_end(at).into();
        self.stats.controls_sent.end += 1;
        self.stats.control_bytes.end += bytes.len() as u64;
        self.emit(bytes);
    }

    /// A tag when `tag_every` positions passed since the last one (or, with `force`, when any
    /// byte did).
    fn tag_if_due(&mut self, position: u64, force: bool) {
        let (every, len) = (self.tag_every, self.wire.tag_len());
        let Some(live) = &mut self.live else { return };
        let due = live.pending && (position >= live.last_tag + every.max(1) || force);
        if every == 0 || len == 0 || !due {
            return;
        }
        let tag = live.mac.tag(position, len);
        live.last_tag = position;
        live.pending = false;
        let bytes: Arc<[u8]> = self.wire.encode_tag(position, &tag).into();
        self.stats.controls_sent.tag += 1;
        self.stats.control_bytes.tag += bytes.len() as u64;
        self.emit(bytes);
    }

    /// Writes now if nothing waits ahead and no delay holds; else queues for the link's task.
    fn emit(&mut self, bytes: Arc<[u8]>) {
        let Some(live) = &mut self.live else { return };
        // The clock is read only when something waits: the common path is one write.
        let now = if self.delay.is_some() || !self.held.is_empty() { Instant::now() } else { self.held_epoch };
        if self.delay.is_some_and(|(_, until)| now >= until) {
            self.delay = None;
        }
        match self.delay {
            Some((hold, _)) => self.held.push_back((now + hold, bytes)),
            _ if !self.held.is_empty() => self.held.push_back((now, bytes)),
            _ => match live.writer.try_raw(&bytes) {
                Ok(n) if n == bytes.len() => return,
                Ok(n) => self.held.push_back((Instant::now(), bytes[n..].into())),
                Err(e) => live.broken = Some(format!("write: {e}")),
            },
        }
        self.wake.notify_one();
    }

    /// A resync state at position `at`, as a control frame, counted.
    pub(super) fn resync_bytes(&mut self, at: u64, s: &Resync) -> Arc<[u8]> {
        let bytes: Arc<[u8]> = self.wire.encode_state(at, Control::Resync, s).into();
        self.stats.controls_sent.resync += 1;
        self.stats.control_bytes.resync += bytes.len() as u64;
        bytes
    }
}
