//! One graph edge, seen from one end, as a sans-IO machine ([`LinkCore`]): connect or accept,
//! authenticate (a session bound to the whole handshake), agree on where each side resumes,
//! replay what the peer missed (or resync it at full precision), then stream items both ways:
//! data frames, in-band controls, and tags that prove the stream was not changed on the way. A
//! connection closes only when its socket fails, a tag fails, or a fault cuts it; then a new
//! one starts over. The node's shell owns the sockets and moves bytes for it.
//!
//! `machine` is the connection's life and the receive side, `greet` the handshake, `sender` the
//! send side, `outbox` the replay decision, `nonce` the seeded nonces; `pair` drives two links
//! in memory.

mod greet;
mod machine;
mod nonce;
mod outbox;
#[cfg(test)]
mod pair;
mod sender;

pub use greet::check_hello;
pub use machine::{LinkCore, LinkRefusals};

use std::sync::Arc;

use super::proto::{LinkFault, Resync};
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
    /// Bytes changed on the way at stream position k (a tag did not verify, or they did not
    /// parse as an item): the link was dropped and the copy will be resynchronised.
    Tampered {
        k: u64,
    },
    /// A tag proved the peer's stream up to position k (the items before it are delivered).
    Proven {
        k: u64,
    },
    /// Open a connection to `addr` and hand it to `connected` (or report
    /// `dial_failed`).
    Dial {
        addr: String,
    },
    /// Close this connection; nothing more is read from or written to it.
    Close {
        conn: ConnId,
    },
    /// The peer restarted at a new address; the node answers with
    /// [`LinkCore::resume_peer_at`], where the peer's rebuilt stream goes on.
    PeerRestarted,
}

/// Commands from the node that change a link's connection.
#[derive(Debug, Clone)]
pub enum LinkCmd {
    /// Close the current connection (the dialer reconnects).
    Reset,
    /// The same, distrusting what arrived since the last verified tag: the stream resumes from
    /// there with a resync (an end that never came may hide bytes changed on the way).
    Distrust,
    /// The transport's fault layer: cut the link, or delay its frames.
    Fault(LinkFault),
    /// The peer restarted and listens here now (the dialer dials it there).
    Redirect(String),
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
    /// Real time over a `[channel]`: this end's channel to the peer.
    pub shaping: Option<Shaping>,
}

impl Shaping {
    /// How long after the run's end, at most, the last byte of a stream crosses this channel
    /// (wall time): every byte the sender can put on it in the run (a frame, its tag share and,
    /// in real time, a full-precision refresh every `refresh_after` ticks), at the capacity,
    /// less the run, plus the delay and the jitter.
    pub fn drain_bound(&self, wire: &crate::net::wire::Wire, ticks: u64, tag_every: u64, refresh_after: u32) -> std::time::Duration {
        let f = wire.framing(tag_every);
        let per_tick = f.frame_bytes[1] as f64 + f.tag_bytes as f64 / f.tag_every.max(1) as f64;
        let refreshes = if refresh_after == 0 { 0 } else { ticks / refresh_after as u64 + 1 };
        let bytes = ticks as f64 * per_tick + (refreshes * wire.max_item() as u64) as f64;
        let s = &self.spec;
        let sim = (bytes * 8.0 / s.capacity_bps - ticks as f64 * self.period).max(0.0) + s.delay + s.jitter;
        std::time::Duration::from_secs_f64((sim / self.time_scale).min(1e6))
    }
}

/// Real time over a `[channel]`: the longest any link's last bytes may take to cross after the
/// run's end (see [`Shaping::drain_bound`]); zero in lockstep or without a channel. The
/// players' drain bound and the coordinator's wait for final reports add it.
pub fn channel_drain(setup: &crate::scenario::Setup, p: &crate::net::proto::RunParams) -> std::time::Duration {
    let Some(plan) = setup.scenario.channel.as_ref().filter(|_| p.clock == crate::net::proto::ClockMode::Realtime) else {
        return std::time::Duration::ZERO;
    };
    let wire = Wire::new(setup.codec(), p.tag_bytes as usize);
    let g = &setup.scenario.graph;
    let edges = (0..g.players()).flat_map(|i| g.neighbors(i).iter().map(move |&(j, _)| (PlayerId::from_index(i), PlayerId::from_index(j))));
    edges
        .map(|(i, j)| {
            let s = Shaping { spec: plan.spec(i, j), seed: 0, time_scale: p.time_scale, period: setup.scenario.period };
            s.drain_bound(&wire, setup.sampling().ticks, p.tag_every as u64, p.refresh_after)
        })
        .max()
        .unwrap_or_default()
}

/// A link's channel on the wall clock: the scenario's spec in simulated units, and how they map
/// to wall time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shaping {
    pub spec: crate::core::channel::ChannelSpec,
    pub seed: u64,
    pub time_scale: f64,
    /// T: a data frame that takes longer to arrive counts late.
    pub period: f64,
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

/// The most items an honest sender puts between two tags on a link of this history and tag
/// period: a catch-up of its history (and its resync states), then a tag period.
pub fn untagged_bound(history: u64, tag_every: u64) -> u64 {
    history + 2 * tag_every + 4
}

impl LinkSpec {
    /// Whether the streams carry tags (the sender's `tag_if_due` makes none otherwise).
    pub fn tags(&self) -> bool {
        self.tag_every > 0 && self.wire.tag_len() > 0
    }

    /// The most items an honest sender puts between two tags: a catch-up of its history (and
    /// its resync states), then a tag period.
    pub fn untagged_bound(&self) -> u64 {
        untagged_bound(self.history as u64, self.tag_every)
    }

    pub(super) fn dialer(&self) -> bool {
        self.me < self.peer
    }
}
