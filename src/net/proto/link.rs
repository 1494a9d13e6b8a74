//! The link handshake: Hello, Challenge, Response (both ends prove the secret over the whole
//! transcript), then the acceptor's Accept under the session key, with where it resumes.

use serde::{Deserialize, Serialize};

use super::auth::{self, id_bytes, SessionKeys, Tag, Transcript};
use super::Nonce;
use crate::core::id::PlayerId;

/// Where a receiver stands on a link's stream, sent when a connection starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Resume {
    /// The next stream position it expects.
    pub next_k: u64,
    /// The position it would rather be resynchronised to, when a gap needs a resync: in lockstep
    /// its own tick, so the resync is bit-exact; in real time the newest.
    pub need: u64,
    /// Its copy cannot be trusted (a tag failed): resynchronise it, replay nothing.
    pub resync: bool,
}

impl Resume {
    pub fn at(next_k: u64, need: u64) -> Self {
        Self { next_k, need, resync: false }
    }

    fn bytes(&self) -> [u8; 17] {
        let mut b = [0u8; 17];
        b[..8].copy_from_slice(&self.next_k.to_be_bytes());
        b[8..16].copy_from_slice(&self.need.to_be_bytes());
        b[16] = self.resync as u8;
        b
    }
}

/// Why a connection is refused, on a player's port or the coordinator's: a code, never an echo
/// of what the peer sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Refusal {
    Version,
    Digest,
    Addressee,
    NotNeighbour,
    Direction,
    Auth,
    Partitioned,
    Malformed,
    Timeout,
    Busy,
    Registered,
    Closed,
    UnknownId,
    NotContinuing,
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Version => "protocol version differs",
            Self::Digest => "scenario digest differs from this run's",
            Self::Addressee => "addressed to another player",
            Self::NotNeighbour => "not a neighbour of this player",
            Self::Direction => "the higher id must accept, not dial",
            Self::Auth => "failed HMAC authentication",
            Self::Partitioned => "link partitioned (fault layer)",
            Self::Malformed => "malformed or unexpected message",
            Self::Timeout => "handshake timed out",
            Self::Busy => "too many connections waiting to authenticate",
            Self::Registered => "that player is registered and not down",
            Self::Closed => "registration is closed",
            Self::NotContinuing => "cannot continue: not the process this coordinator knows, or not down",
            Self::UnknownId => "no player of this run has that id",
        })
    }
}

/// Link handshake, dialer (lower id) and acceptor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LinkMsg {
    /// Dialer: who it is, and where it resumes the acceptor's stream.
    Hello {
        version: u32,
        digest: String,
        from: PlayerId,
        to: PlayerId,
        nonce: Nonce,
        resume: Resume,
    },
    /// Acceptor: its nonce and its proof over the transcript so far.
    Challenge {
        nonce: Nonce,
        mac: Tag,
    },
    /// Dialer: its proof over the same transcript.
    Response {
        mac: Tag,
    },
    /// Acceptor, once its link took the connection: where it resumes the dialer's stream, under
    /// the session key.
    Accept {
        resume: Resume,
        mac: Tag,
    },
    Refused {
        code: Refusal,
    },
}

/// What both ends of one connection's handshake agree on: the transcript of Hello and the
/// acceptor's nonce, and the keys derived from it.
#[derive(Clone)]
pub struct LinkSession {
    transcript: [u8; 32],
    pub keys: SessionKeys,
}

impl LinkSession {
    /// From the Hello's fields and the acceptor's nonce.
    pub fn new(secret: &[u8], digest: &str, from: PlayerId, to: PlayerId, nonce_d: &Nonce, resume: &Resume, nonce_a: &Nonce) -> Self {
        let transcript = Transcript::default()
            .field(b"qnash link v2")
            .field(digest.as_bytes())
            .field(&id_bytes(from))
            .field(&id_bytes(to))
            .field(nonce_d)
            .field(&resume.bytes())
            .field(nonce_a)
            .hash();
        Self { transcript, keys: SessionKeys::derive(secret, &transcript) }
    }

    /// The acceptor's proof (Challenge) and the dialer's (Response), under the run secret.
    pub fn proof(&self, secret: &[u8], dialer: bool) -> Tag {
        auth::mac(secret, if dialer { "dialer" } else { "acceptor" }, &[&self.transcript])
    }

    pub fn check_proof(&self, secret: &[u8], dialer: bool, tag: &Tag) -> bool {
        auth::verify(secret, if dialer { "dialer" } else { "acceptor" }, &[&self.transcript], tag)
    }

    /// The Accept's MAC under the session key.
    pub fn accept_mac(&self, resume: &Resume) -> Tag {
        auth::mac(&self.keys.handshake, "accept", &[&resume.bytes()])
    }

    pub fn check_accept(&self, resume: &Resume, tag: &Tag) -> bool {
        auth::verify(&self.keys.handshake, "accept", &[&resume.bytes()], tag)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_relayed_or_spliced_handshake_yields_other_keys() {
        let (a, b) = (PlayerId::from_index(0), PlayerId::from_index(1));
        let r = Resume::at(4, 4);
        let s = LinkSession::new(b"secret", "d", a, b, &[1; 32], &r, &[2; 32]);
        // Both ends of an honest handshake agree.
        let t = LinkSession::new(b"secret", "d", a, b, &[1; 32], &r, &[2; 32]);
        assert_eq!(s.keys.handshake, t.keys.handshake);
        assert!(t.check_proof(b"secret", true, &s.proof(b"secret", true)));
        assert!(!t.check_proof(b"secret", false, &s.proof(b"secret", true)), "the roles are bound");
        // Splicing another run's nonce, resume point or ids changes everything.
        for other in [
            LinkSession::new(b"secret", "d", a, b, &[1; 32], &r, &[3; 32]),
            LinkSession::new(b"secret", "d", a, b, &[1; 32], &Resume::at(5, 4), &[2; 32]),
            LinkSession::new(b"secret", "d", b, a, &[1; 32], &r, &[2; 32]),
            LinkSession::new(b"secret", "e", a, b, &[1; 32], &r, &[2; 32]),
        ] {
            assert_ne!(other.keys.handshake, s.keys.handshake);
            assert!(!other.check_proof(b"secret", true, &s.proof(b"secret", true)));
        }
        assert!(s.check_accept(&r, &s.accept_mac(&r)));
        assert!(!s.check_accept(&Resume::at(3, 4), &s.accept_mac(&r)));
    }
}
