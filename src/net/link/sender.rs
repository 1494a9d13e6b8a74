//! The send side of one link with no I/O: every item goes into the outbox (for replays) and,
//! while a connection is live, into that connection's queue with its tag state. A delay fault
//! holds queued bytes until their time; the shell takes what is due with `poll_transmit`.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::outbox::{Outbox, Plan};
use super::{ConnId, LinkStart, OutItem, OutKind, Shaping};
use crate::core::channel::{Channel, ChannelStats};
use crate::net::proto::auth::StreamMac;
use crate::net::proto::{LinkStats, Resume, Resync};
use crate::net::wire::{Control, Wire};

/// A catch-up plans at most this many batches; a plan that never settles is a broken resume.
const CATCH_UP_ROUNDS: usize = 4;

/// The live connection and its tag state.
struct Live {
    conn: ConnId,
    mac: StreamMac,
    /// The position of the last tag sent, and whether bytes went out since.
    last_tag: u64,
    pending: bool,
}

pub(super) struct Sender {
    wire: Wire,
    tag_every: u64,
    outbox: Outbox,
    pub(super) stats: LinkStats,
    live: Option<Live>,
    /// Bytes for the live connection, in order, each with the time it may go.
    queue: VecDeque<(Instant, Arc<[u8]>)>,
    delay: Option<(Duration, Instant)>,
    /// The stream's end was sent: nothing more is.
    pub(super) ended: bool,
    /// Real time over a channel: bytes go when the channel delivers them.
    shaper: Option<Shaper>,
}

/// Real time over a channel: the link's [`Channel`] on the wall clock, mapped to simulated time
/// from the first byte it carries (the run's start, near enough), so its figures are in the
/// same units as lockstep's. The bytes are held here until they arrive.
pub(super) struct Shaper {
    channel: Channel,
    time_scale: f64,
    period: f64,
    origin: Option<Instant>,
    last: f64,
}

impl Shaper {
    pub(super) fn new(s: &Shaping) -> Self {
        Self { channel: Channel::new(s.spec, s.seed), time_scale: s.time_scale, period: s.period, origin: None, last: 0.0 }
    }

    /// When `bytes` handed over at `now` arrive; a data frame later than a period is late.
    fn due(&mut self, now: Instant, bytes: u64, data: bool) -> Instant {
        let origin = *self.origin.get_or_insert(now);
        let sent = (now.saturating_duration_since(origin).as_secs_f64() * self.time_scale).max(self.last);
        self.last = sent;
        let t = self.channel.send(sent, bytes, data.then_some(sent + self.period));
        origin + Duration::from_secs_f64(t.arrive / self.time_scale)
    }
}

impl Sender {
    pub(super) fn new(wire: Wire, history: usize, tag_every: u64, start: &LinkStart) -> Self {
        Self {
            wire,
            tag_every,
            outbox: Outbox::new(history, start.produced, start.latest.clone()),
            stats: LinkStats { start_position: start.recv_next, ..Default::default() },
            live: None,
            queue: VecDeque::new(),
            delay: None,
            ended: false,
            shaper: None,
        }
    }

    pub(super) fn shape(&mut self, s: &Shaping) {
        self.shaper = Some(Shaper::new(s));
    }

    /// What the channel measured, busy time counted to `until` (simulated, from its first byte).
    pub(super) fn channel_stats(&self, until: f64) -> Option<ChannelStats> {
        self.shaper.as_ref().map(|s| s.channel.stats_until(until))
    }

    pub(super) fn live_conn(&self) -> Option<ConnId> {
        self.live.as_ref().map(|l| l.conn)
    }

    pub(super) fn delay(&mut self, hold: Duration, lasting: Duration, now: Instant) {
        self.delay = now.checked_add(lasting).map(|until| (hold, until));
    }

    /// Catches the peer up from where it said it stands (a replay or resyncs, never delayed),
    /// then goes live on `conn`: from here items go straight into its queue.
    pub(super) fn go_live(&mut self, conn: ConnId, mut mac: StreamMac, peer: Resume, now: Instant) -> Result<(), String> {
        let (mut want, mut sent, mut replayed) = (peer, false, false);
        for _ in 0..CATCH_UP_ROUNDS {
            let plan = match self.outbox.plan(&want)? {
                // What is owed at the peer's position went out with the replay.
                Plan::Replay(_) if replayed => Plan::Nothing,
                p => p,
            };
            let batch: Vec<Arc<[u8]>> = match plan {
                Plan::Nothing => {
                    self.live = Some(Live { conn, mac, last_tag: want.next_k, pending: sent });
                    self.tag_if_due(want.next_k, true, now);
                    // The end is owed to every connection after it: the one it went out on may
                    // have died before the peer read it. The peer takes a second end as the first.
                    if self.ended {
                        self.emit_end(now);
                    }
                    return Ok(());
                }
                Plan::Replay(from) => {
                    let b: Vec<Arc<[u8]>> = self.outbox.replay_from(from).map(|i| i.bytes.clone()).collect();
                    self.stats.frames_replayed += b.len() as u64;
                    self.stats.replay_bytes += b.iter().map(|x| x.len() as u64).sum::<u64>();
                    want.next_k = self.outbox.produced();
                    replayed = true;
                    b
                }
                Plan::Resync(states) => {
                    let mut at = want.next_k;
                    let b = states
                        .iter()
                        .map(|s| {
                            let b = self.resync_bytes(at, s);
                            at = s.next_k;
                            b
                        })
                        .collect();
                    want.next_k = at;
                    b
                }
            };
            for b in batch {
                mac.update(&b);
                let due = self.shaped(now, &b, false);
                self.queue.push_back((due, b));
            }
            sent = true;
            want.resync = false;
        }
        Err(format!("catching the peer up from k = {} did not settle", peer.next_k))
    }

    /// The connection is gone; what it did not take is in the outbox for the next one.
    pub(super) fn drop_live(&mut self) -> Option<ConnId> {
        self.queue.clear();
        self.live.take().map(|l| l.conn)
    }

    pub(super) fn send(&mut self, item: OutItem, now: Instant) {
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
            self.emit(bytes, now, data);
            // The peer applies a state only once a tag proves it: the tag goes right after.
            self.tag_if_due(after, !data, now);
        }
    }

    /// The stream ends: the end goes out now if the link is up, else when it next is.
    pub(super) fn end(&mut self, now: Instant) {
        if !self.ended {
            self.ended = true;
            self.emit_end(now);
        }
    }

    /// The last tag and the end, on the live connection; counted only when they go out.
    fn emit_end(&mut self, now: Instant) {
        if self.live.is_none() {
            return;
        }
        let at = self.outbox.produced();
        self.tag_if_due(at, true, now);
        let bytes: Arc<[u8]> = self.wire.encode_end(at).into();
        self.stats.controls_sent.end += 1;
        self.stats.control_bytes.end += bytes.len() as u64;
        self.emit(bytes, now, false);
    }

    /// A tag when `tag_every` positions passed since the last one (or, with `force`, when any
    /// byte did).
    fn tag_if_due(&mut self, position: u64, force: bool, now: Instant) {
        let (every, len) = (self.tag_every, self.wire.tag_len());
        let Some(live) = &mut self.live else { return };
        let due = live.pending && (position >= live.last_tag.saturating_add(every.max(1)) || force);
        if every == 0 || len == 0 || !due {
            return;
        }
        let tag = live.mac.tag(position, len);
        live.last_tag = position;
        live.pending = false;
        let bytes: Arc<[u8]> = self.wire.encode_tag(position, &tag).into();
        self.stats.controls_sent.tag += 1;
        self.stats.control_bytes.tag += bytes.len() as u64;
        self.emit(bytes, now, false);
    }

    /// Queues bytes for the live connection, held for a delay fault's hold while it lasts.
    fn emit(&mut self, bytes: Arc<[u8]>, now: Instant, data: bool) {
        if self.delay.is_some_and(|(_, until)| now >= until) {
            self.delay = None;
        }
        let due = self.delay.and_then(|(hold, _)| now.checked_add(hold)).unwrap_or(now);
        let due = due.max(self.shaped(now, &bytes, data));
        self.queue.push_back((due, bytes));
    }

    /// When bytes handed over now may be written: at once, or when a channel delivers them.
    fn shaped(&mut self, now: Instant, bytes: &[u8], data: bool) -> Instant {
        self.shaper.as_mut().map_or(now, |s| s.due(now, bytes.len() as u64, data))
    }

    /// A resync state at position `at`, as a control frame, counted.
    fn resync_bytes(&mut self, at: u64, s: &Resync) -> Arc<[u8]> {
        let bytes: Arc<[u8]> = self.wire.encode_state(at, Control::Resync, s).into();
        self.stats.controls_sent.resync += 1;
        self.stats.control_bytes.resync += bytes.len() as u64;
        bytes
    }

    /// The bytes due by `now` for the live connection, in one piece.
    pub(super) fn poll_transmit(&mut self, now: Instant) -> Option<(ConnId, Vec<u8>)> {
        let conn = self.live_conn()?;
        let mut out = Vec::new();
        while let Some((_, b)) = self.queue.front().filter(|(due, _)| *due <= now) {
            out.extend_from_slice(b);
            self.queue.pop_front();
        }
        (!out.is_empty()).then_some((conn, out))
    }

    /// The connection is about to close from this end: a tag over what the peer has not seen
    /// proven yet goes out first, so frames changed on the way are found now, not taken as good
    /// by the next connection's replay. Not while a delay holds bytes back: the tag must follow
    /// every byte its MAC covers. The bytes to write before the close.
    pub(super) fn seal(&mut self, now: Instant) -> Option<(ConnId, Vec<u8>)> {
        if self.queue.iter().all(|(due, _)| *due <= now) {
            let at = self.outbox.produced();
            self.tag_if_due(at, true, now);
        }
        self.poll_transmit(now)
    }

    /// When held bytes are next due.
    pub(super) fn next_due(&self) -> Option<Instant> {
        self.queue.front().map(|(due, _)| *due)
    }
}
