//! [`LinkCore`]: one graph edge seen from one end, as a sans-IO machine. Socket events and the
//! time come in; bytes for a connection, dials, closes and delivered items come out. It holds
//! the connection's life (dial with backoff, handshake, catch-up, live stream), the stream
//! positions on both sides, the tags, and the fault layer (cut, delay, reset, redirect). It
//! never touches a socket, a clock or the OS's randomness: the shell owns those.

use std::collections::VecDeque;

use tokio::time::Instant;

use super::greet::{Greeting, Step};
use super::nonce::Nonces;
use super::sender::Sender;
use super::{ConnId, LinkCmd, LinkEvent, LinkSpec, OutItem, Transmit};
use crate::net::proto::auth::StreamMac;
use crate::net::proto::{LinkFault, LinkStats, Resume};
use crate::net::retry::{Backoff, Policy};
use crate::net::wire::{Control, Item, StreamReader};

/// The receive side of the live connection.
struct Receiving {
    conn: ConnId,
    reader: StreamReader,
    mac: StreamMac,
    /// The position up to which this connection's items are proven by a tag (its start, until
    /// the first tag verifies): a stream found bad resumes from here, not from what it claimed.
    verified: u64,
    /// A full-precision state and every item after it, until the tag after them verifies. A
    /// forged data frame moves a copy by at most L levels of the scale, but a forged state sets
    /// it anywhere (random bytes are f64s up to 1e308): a state is applied only once proven. The
    /// sender tags right after each state, so in an honest stream nothing waits.
    held: Vec<Item>,
    /// Items since the last tag that verified (or the connection's start).
    untagged: u64,
    /// The connection started past the last position a tag proved (the one before it closed
    /// with frames delivered and not proven): its tags prove the stream only from a
    /// full-precision state on, which replaces what came before.
    gap: bool,
}

/// Connections this link refused or whose peer failed to authenticate.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct LinkRefusals {
    pub bad_handshakes: u64,
    pub auth_failures: u64,
}

pub struct LinkCore {
    pub(super) spec: LinkSpec,
    pub(super) sender: Sender,
    pub(super) nonces: Nonces,
    backoff: Backoff,
    /// Handshakes in progress: a dialer's one, or an acceptor's (which do not disturb the live
    /// connection until the dialer proved the secret).
    pub(super) greetings: Vec<Greeting>,
    live: Option<Receiving>,
    /// The next stream position expected from the peer: every item before it was delivered.
    recv_next: u64,
    /// How far a tag proved the peer's stream, across connections (told to the node).
    proven: u64,
    /// The copy cannot be trusted (a tag failed): the next connection asks for a resync.
    resync_needed: bool,
    /// The peer's stream ended: once ours did too, a hang-up is most likely the run's end.
    peer_ended: bool,
    /// The position a lockstep resync aims at (u64::MAX in real time), from the node.
    need: u64,
    cut_until: Option<Instant>,
    /// Dialer: the earliest time of the next dial, and the address of a dial in flight.
    next_dial: Instant,
    dialing: Option<String>,
    pub(super) transmits: VecDeque<Transmit>,
    pub(super) events: VecDeque<LinkEvent>,
    pub(super) refusals: LinkRefusals,
}

impl LinkCore {
    /// A link at the stream positions `spec.start` gives; `seed` draws its nonces and jitter.
    pub fn new(spec: LinkSpec, seed: [u8; 32], now: Instant) -> Self {
        let nonces = Nonces::new(seed);
        let backoff = Backoff::new(Policy::REDIAL, nonces.seed_u64("redial"));
        let mut sender = Sender::new(spec.wire.clone(), spec.history, spec.tag_every, &spec.start);
        if let Some(s) = &spec.shaping {
            sender.shape(s);
        }
        let recv_next = spec.start.recv_next;
        let mut link = Self {
            spec,
            sender,
            nonces,
            backoff,
            greetings: Vec::new(),
            live: None,
            recv_next,
            proven: recv_next,
            resync_needed: false,
            peer_ended: false,
            need: u64::MAX,
            cut_until: None,
            next_dial: now,
            dialing: None,
            transmits: VecDeque::new(),
            events: VecDeque::new(),
            refusals: LinkRefusals::default(),
        };
        link.drive(now);
        link
    }

    pub fn peer(&self) -> crate::core::id::PlayerId {
        self.spec.peer
    }

    pub fn peer_addr(&self) -> &str {
        &self.spec.peer_addr
    }

    pub fn dialer(&self) -> bool {
        self.spec.dialer()
    }

    pub fn stats(&self) -> &LinkStats {
        &self.sender.stats
    }

    /// Real time over a channel: what this end's channel measured, busy time counted to `until`.
    pub fn channel_stats(&self, until: f64) -> Option<crate::core::channel::ChannelStats> {
        self.sender.channel_stats(until)
    }

    pub fn refusals(&self) -> LinkRefusals {
        self.refusals
    }

    /// Handshake, replay and control bytes so far.
    pub fn overhead(&self) -> u64 {
        let s = &self.sender.stats;
        s.handshake_bytes + s.replay_bytes + s.control_bytes.total()
    }

    /// The connection streaming now, if any.
    pub fn live_conn(&self) -> Option<ConnId> {
        self.live.as_ref().map(|l| l.conn)
    }

    /// Whether `conn` is this link's (live or in its handshake).
    pub fn owns(&self, conn: ConnId) -> bool {
        self.live_conn() == Some(conn) || self.greetings.iter().any(|g| g.conn == conn)
    }

    /// Acceptor handshakes in progress (they hold a slot of the node's port).
    pub fn greeting_count(&self) -> usize {
        self.greetings.iter().filter(|g| !g.dialer()).count()
    }

    /// The position a lockstep resync should aim at: the node's next tick (u64::MAX in real time).
    pub fn set_need(&mut self, need: u64) {
        self.need = need;
    }

    /// The peer restarted and its stream goes on from `k` (after [`LinkEvent::PeerRestarted`]).
    pub fn resume_peer_at(&mut self, k: u64) {
        self.recv_next = k;
        // Its dead process's tags proved nothing past where the new one goes on.
        self.proven = self.proven.min(k);
    }

    /// Where this end resumes the peer's stream.
    pub(super) fn resume(&self) -> Resume {
        Resume { next_k: self.recv_next, need: self.need, resync: self.resync_needed }
    }

    /// Both streams ended: a connection lost now is no news (the run is ending), but the link
    /// still comes up when it can, since the peer may not have read our end.
    fn both_ended(&self) -> bool {
        self.peer_ended && self.sender.ended
    }

    pub(super) fn cut(&self) -> bool {
        self.cut_until.is_some()
    }

    /// A socket is open: the dial this link asked for, or a connection the node routed here by
    /// its Hello (whose bytes follow in [`LinkCore::received`]).
    pub fn connected(&mut self, conn: ConnId, now: Instant) {
        if !self.dialer() {
            self.greetings.push(Greeting::new(conn, Step::Hello, now));
            return self.drive(now);
        }
        match self.dialing.take() {
            Some(addr) if addr == self.spec.peer_addr && !self.cut() && self.live.is_none() => self.hello(conn, now),
            // Dialled before a redirect or a cut, or not asked for: not this link's now.
            stale => {
                if stale.is_some_and(|a| a != self.spec.peer_addr) {
                    self.next_dial = now;
                }
                self.events.push_back(LinkEvent::Close { conn });
            }
        }
        self.drive(now);
    }

    /// The dial this link asked for failed.
    pub fn dial_failed(&mut self, reason: &str, now: Instant) {
        if self.dialing.take().is_some() {
            self.log_attempt_failed(&format!("connect {}: {reason}", self.spec.peer_addr));
            self.next_dial = now + self.backoff.next_wait();
        }
        self.drive(now);
    }

    pub fn received(&mut self, conn: ConnId, bytes: &[u8], now: Instant) {
        if self.live_conn() == Some(conn) {
            self.stream_bytes(bytes, now);
        } else if let Some(i) = self.greetings.iter().position(|g| g.conn == conn) {
            self.greeting_bytes(i, bytes, now);
        }
        self.drive(now);
    }

    /// The shell's socket closed (the peer hung up, or a read or write failed).
    pub fn closed(&mut self, conn: ConnId, now: Instant) {
        if self.live_conn() == Some(conn) {
            self.lose_live("closed by peer".into(), false, now);
        } else if let Some(i) = self.greetings.iter().position(|g| g.conn == conn) {
            let g = self.greetings.remove(i);
            if g.dialer() {
                self.dial_attempt_failed("the connection closed during the handshake", now);
            } else {
                // The dialer left before it proved the secret: a failed handshake.
                self.refusals.bad_handshakes += 1;
            }
        }
        self.drive(now);
    }

    pub fn send(&mut self, item: OutItem, now: Instant) {
        self.sender.send(item, now);
    }

    /// The stream ends: nothing more is sent on it.
    pub fn end(&mut self, now: Instant) {
        self.sender.end(now);
    }

    /// A command from the node. A redirect to a new address is followed by
    /// [`LinkEvent::PeerRestarted`], which the node answers with [`LinkCore::resume_peer_at`].
    pub fn command(&mut self, cmd: LinkCmd, now: Instant) {
        match cmd {
            LinkCmd::Distrust => {
                self.distrust(None, "its end never came: resuming from the last verified tag".into(), now);
            }
            LinkCmd::Reset => {
                if self.live.is_some() {
                    self.lose_live("closed by command or fault layer".into(), true, now);
                }
            }
            LinkCmd::Fault(LinkFault::Cut { lasting }) => {
                tracing::warn!(peer = %self.spec.peer, ?lasting, "fault layer: link cut");
                self.cut_until = Some(now.checked_add(lasting).unwrap_or(now));
                if self.live.is_some() {
                    self.lose_live("closed by command or fault layer".into(), true, now);
                }
                for g in std::mem::take(&mut self.greetings) {
                    self.events.push_back(LinkEvent::Close { conn: g.conn });
                }
            }
            LinkCmd::Fault(LinkFault::Delay { hold, lasting }) => {
                tracing::warn!(peer = %self.spec.peer, ?hold, ?lasting, "fault layer: delaying every frame");
                self.sender.delay(hold, lasting, now);
            }
            // Told again where the peer already is (a resumed coordinator's reminder): nothing.
            LinkCmd::Redirect(addr) if addr == self.spec.peer_addr => {}
            LinkCmd::Redirect(addr) => self.redirect(addr, now),
        }
        self.drive(now);
    }

    fn redirect(&mut self, addr: String, now: Instant) {
        tracing::info!(peer = %self.spec.peer, addr = %crate::net::printable(&addr, 64), "peer moved");
        self.spec.peer_addr = addr;
        self.events.push_back(LinkEvent::PeerRestarted);
        // The peer restarted: a dialer's connection is dead to it, and it dials the new address
        // now; an acceptor waits for the peer's new connection. An acceptor's live connection
        // may already be the new process's, whose items the node drops with the old one's (it
        // cannot tell them apart): it goes too, and the next one resumes where the copy stands.
        if self.live.is_some() {
            self.lose_live("the peer restarted: its stream resumes where this copy stands".into(), true, now);
        }
        if self.dialer() {
            for g in std::mem::take(&mut self.greetings) {
                self.events.push_back(LinkEvent::Close { conn: g.conn });
            }
            self.next_dial = now;
        }
    }

    /// Time passed: handshakes past their deadline fail, a cut ends, a redial is due.
    pub fn timeout(&mut self, now: Instant) {
        self.drive(now);
    }

    /// Bytes to write on a connection: handshake messages first, then the live stream's due bytes.
    pub fn poll_transmit(&mut self, now: Instant) -> Option<Transmit> {
        if let Some(t) = self.transmits.pop_front() {
            return Some(t);
        }
        self.sender.poll_transmit(now).map(|(conn, bytes)| Transmit { conn, bytes })
    }

    pub fn poll_event(&mut self) -> Option<LinkEvent> {
        self.events.pop_front()
    }

    /// When this link next needs [`LinkCore::timeout`] (or has held bytes due).
    pub fn poll_timeout(&self) -> Option<Instant> {
        let dial = self.wants_dial().then_some(self.next_dial);
        let greetings = self.greetings.iter().map(|g| g.deadline);
        [self.cut_until, dial, self.sender.next_due()].into_iter().flatten().chain(greetings).min()
    }

    fn wants_dial(&self) -> bool {
        self.dialer() && self.live.is_none() && self.greetings.is_empty() && self.dialing.is_none() && !self.cut()
    }

    /// Everything time decides, after every input.
    fn drive(&mut self, now: Instant) {
        if self.cut_until.is_some_and(|until| now >= until) {
            self.cut_until = None;
            tracing::info!(peer = %self.spec.peer, "fault layer: link repaired");
        }
        while let Some(i) = self.greetings.iter().position(|g| g.deadline <= now) {
            self.greeting_timed_out(i, now);
        }
        if self.wants_dial() && now >= self.next_dial {
            self.dialing = Some(self.spec.peer_addr.clone());
            self.events.push_back(LinkEvent::Dial { addr: self.spec.peer_addr.clone() });
        }
    }

    pub(super) fn log_attempt_failed(&self, e: &str) {
        if self.both_ended() {
            tracing::debug!(peer = %self.spec.peer, "link handshake after both streams ended failed: {e}");
        } else {
            tracing::warn!(peer = %self.spec.peer, "link handshake failed: {e}");
        }
    }

    /// A dial or a dialer's handshake failed: the next one waits out the backoff.
    pub(super) fn dial_attempt_failed(&mut self, e: &str, now: Instant) {
        self.log_attempt_failed(e);
        self.next_dial = now + self.backoff.next_wait();
    }

    /// The handshake on `conn` is done: catch the peer up and go live.
    pub(super) fn establish(&mut self, conn: ConnId, macs: (StreamMac, StreamMac), peer: Resume, handshake: u64, now: Instant) {
        self.sender.stats.connections += 1;
        self.sender.stats.handshake_bytes += handshake;
        if let Some(old) = self.live_conn() {
            // The dialer came back on a new connection: the old one is dead to it.
            self.sender.drop_live();
            self.live = None;
            self.events.push_back(LinkEvent::Close { conn: old });
        }
        if self.sender.ended {
            tracing::info!(peer = %self.spec.peer, at = peer.next_k, "this stream ended before the connection: its end goes out on it");
        }
        let (send_mac, recv_mac) = macs;
        if let Err(e) = self.sender.go_live(conn, send_mac, peer, now) {
            self.events.push_back(LinkEvent::Close { conn });
            self.log_attempt_failed(&e);
            if self.dialer() {
                self.dial_attempt_failed(&e, now);
            }
            return;
        }
        let reader = StreamReader::new(self.spec.wire.clone(), self.recv_next);
        let gap = self.recv_next != self.proven;
        self.live = Some(Receiving { conn, reader, mac: recv_mac, verified: self.recv_next, held: Vec::new(), untagged: 0, gap });
        self.backoff.reset();
        self.events.push_back(LinkEvent::Up);
    }

    /// The live connection is gone: told to the node unless both streams ended; a dialer
    /// redials at once.
    pub(super) fn lose_live(&mut self, reason: String, close: bool, now: Instant) {
        let Some(live) = self.live.take() else { return };
        if close {
            if let Some((conn, bytes)) = self.sender.seal(now) {
                self.transmits.push_back(Transmit { conn, bytes });
            }
        }
        self.sender.drop_live();
        if close {
            self.events.push_back(LinkEvent::Close { conn: live.conn });
        }
        if self.both_ended() {
            tracing::debug!(peer = %self.spec.peer, %reason, "link closed after both streams ended");
        } else {
            self.events.push_back(LinkEvent::Down { reason });
        }
        self.next_dial = now;
    }

    /// The live stream cannot be trusted from its last tag on: forged bytes may have moved its
    /// position past the sender's, where no resync could reach it. The connection closes and
    /// the next one starts over from the last proven position, with a resync; bytes found
    /// changed at position k are told to the node as tampering.
    fn distrust(&mut self, tampered_at: Option<u64>, reason: String, now: Instant) {
        let Some(live) = &self.live else { return };
        self.recv_next = live.verified;
        self.resync_needed = true;
        if let Some(k) = tampered_at {
            self.events.push_back(LinkEvent::Tampered { k });
        }
        self.lose_live(reason, true, now);
    }

    /// An item proven (or not needing proof) goes to the node; the stream resumes after it.
    fn deliver(&mut self, item: Item) {
        self.recv_next = match &item {
            Item::Data { k, .. } => k + 1,
            Item::State { state, .. } => state.next_k,
            Item::Tag { .. } | Item::End { .. } => self.recv_next,
        };
        match &item {
            Item::Data { .. } => self.sender.stats.frames_received += 1,
            Item::State { kind: Control::Resync, .. } => self.resync_needed = false,
            _ => {}
        }
        self.events.push_back(LinkEvent::Item(item));
    }

    /// Bytes on the live connection: every whole item delivered in order, tags checked.
    pub(super) fn stream_bytes(&mut self, bytes: &[u8], now: Instant) {
        let Some(live) = &mut self.live else { return };
        live.reader.push(bytes);
        loop {
            let Some(live) = &mut self.live else { return };
            let mac = &mut live.mac;
            let item = match live.reader.next(|raw| mac.update(raw)) {
                Ok(Some(item)) => item,
                Ok(None) => return,
                Err(e) => {
                    let k = live.reader.position();
                    return self.distrust(Some(k), format!("bad stream from player {}: {e}", self.spec.peer), now);
                }
            };
            match item {
                Item::Tag { k, tag } => {
                    if !live.mac.check(k, &tag, self.spec.wire.tag_len()) {
                        self.sender.stats.tampered += 1;
                        tracing::error!(peer = %self.spec.peer, k, "stream tag failed: the link was tampered with");
                        return self.distrust(Some(k), format!("tag at k = {k} failed"), now);
                    }
                    self.sender.stats.tags_verified += 1;
                    live.verified = live.reader.position();
                    live.untagged = 0;
                    let (held, k) = (std::mem::take(&mut live.held), live.verified);
                    live.gap &= !held.iter().any(|i| matches!(i, Item::State { .. }));
                    let proves = !live.gap;
                    for item in held {
                        self.deliver(item);
                    }
                    if proves {
                        self.proven = k;
                        self.events.push_back(LinkEvent::Proven { k });
                    }
                }
                // An honest sender tags right before its end: items no tag proved before it are
                // bytes changed on the way (a flipped tag read as frames, say).
                Item::End { k } if self.spec.tags() && live.untagged > 0 => {
                    let reason =
                        format!("the end of player {}'s stream at k = {k} came with {} items no tag proved", self.spec.peer, live.untagged);
                    return self.distrust(Some(k), reason, now);
                }
                Item::End { .. } => {
                    self.peer_ended = true;
                    self.events.push_back(LinkEvent::Ended);
                }
                // An honest sender tags within a catch-up (at most its history) and a tag period:
                // a longer stretch without one is bytes forged in or tags taken out, and what
                // waits for a tag stays bounded.
                _ if self.spec.tags() && live.untagged >= self.spec.untagged_bound() => {
                    let k = live.reader.position();
                    let reason = format!("no tag from player {} in the {} items before k = {k}", self.spec.peer, live.untagged);
                    return self.distrust(Some(k), reason, now);
                }
                item if self.spec.tags() && (matches!(item, Item::State { .. }) || !live.held.is_empty()) => {
                    live.untagged += 1;
                    live.held.push(item);
                }
                item => {
                    live.untagged += 1;
                    self.deliver(item);
                }
            }
        }
    }
}
