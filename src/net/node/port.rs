//! A player's listening port with no I/O: accepted connections wait here until their Hello
//! names which link they are for (checked before any MAC), then go to that link, which runs the
//! rest of the handshake. At most `UNAUTHENTICATED_SLOTS` wait at once (counting the links'
//! handshakes), each for at most `timeouts::UNAUTHENTICATED`.

use tokio::time::Instant;

use crate::core::id::PlayerId;
use crate::net::link::{check_hello, ConnId};
use crate::net::proto::{self, caps, LinkMsg, Refusal};
use crate::net::timeouts;

struct Waiting {
    conn: ConnId,
    inbox: Vec<u8>,
    deadline: Instant,
}

/// Where a waiting connection goes.
pub(super) enum Routed {
    /// To the link with `peer`, with every byte read so far (its Hello first).
    To {
        peer: PlayerId,
        bytes: Vec<u8>,
    },
    Refuse(Refusal),
}

#[derive(Default)]
pub(super) struct Port {
    waiting: Vec<Waiting>,
    pub(super) bad_handshakes: u64,
}

impl Port {
    pub(super) fn len(&self) -> usize {
        self.waiting.len()
    }

    pub(super) fn accepted(&mut self, conn: ConnId, now: Instant) {
        self.waiting.push(Waiting { conn, inbox: Vec::new(), deadline: now + timeouts::UNAUTHENTICATED });
    }

    /// Bytes on a waiting connection (None: not one of the port's): where it goes once its Hello
    /// is whole. `neighbour` says whether an id has a link here.
    pub(super) fn received(
        &mut self,
        conn: ConnId,
        bytes: &[u8],
        me: PlayerId,
        digest: &str,
        neighbour: impl Fn(PlayerId) -> bool,
    ) -> Option<Option<Routed>> {
        let i = self.waiting.iter().position(|w| w.conn == conn)?;
        let w = &mut self.waiting[i];
        w.inbox.extend_from_slice(bytes);
        let Some(prefix) = w.inbox.get(..4) else { return Some(None) };
        let routed = match proto::body_len_within(prefix.try_into().unwrap_or([0xff; 4]), caps::HANDSHAKE) {
            Err(_) => Routed::Refuse(Refusal::Malformed),
            Ok(len) if w.inbox.len() < 4 + len => return Some(None),
            Ok(len) => match proto::decode::<LinkMsg>(&w.inbox[4..4 + len]) {
                Ok(LinkMsg::Hello { version, digest: d, from, to, .. }) => {
                    match check_hello(version, &d, from, to, me, digest, neighbour) {
                        Ok(()) => Routed::To { peer: from, bytes: std::mem::take(&mut w.inbox) },
                        Err(code) => Routed::Refuse(code),
                    }
                }
                Ok(_) | Err(_) => Routed::Refuse(Refusal::Malformed),
            },
        };
        self.waiting.remove(i);
        if let Routed::Refuse(code) = &routed {
            self.bad_handshakes += 1;
            tracing::warn!(%conn, reason = %code, "refused data connection");
        }
        Some(Some(routed))
    }

    /// The peer left before its Hello was whole: a failed handshake, counted.
    pub(super) fn closed(&mut self, conn: ConnId) {
        let before = self.waiting.len();
        self.waiting.retain(|w| w.conn != conn);
        if before != self.waiting.len() {
            self.bad_handshakes += 1;
            tracing::warn!(%conn, reason = %Refusal::Malformed, "data connection closed before its handshake");
        }
    }

    /// The connections past their deadline, forgotten and counted.
    pub(super) fn timed_out(&mut self, now: Instant) -> Vec<ConnId> {
        let (gone, kept): (Vec<Waiting>, Vec<Waiting>) = std::mem::take(&mut self.waiting).into_iter().partition(|w| w.deadline <= now);
        self.waiting = kept;
        for w in &gone {
            self.bad_handshakes += 1;
            tracing::warn!(conn = %w.conn, reason = %Refusal::Timeout, "refused data connection");
        }
        gone.into_iter().map(|w| w.conn).collect()
    }

    pub(super) fn next_deadline(&self) -> Option<Instant> {
        self.waiting.iter().map(|w| w.deadline).min()
    }
}
