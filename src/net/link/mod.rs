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
