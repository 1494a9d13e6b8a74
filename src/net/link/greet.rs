//! A [`LinkCore`]'s handshakes, one step per message: the dialer's Hello, Challenge, Response
//! and Accept, and the acceptor's side of them. An acceptor's connection replaces the live one
//! only once the dialer proved the secret, so nothing unauthenticated can stall or reset a live
//! link; and the acceptor says where it resumes (Accept, under the session key) only then, so
//! no frame of an old connection can arrive twice.

use tokio::time::Instant;

use super::machine::LinkCore;
use super::{ConnId, LinkEvent, Transmit};
use crate::core::id::PlayerId;
use crate::net::proto::auth::StreamMac;
use crate::net::proto::{self, caps, LinkMsg, LinkSession, Nonce, Refusal, Resume, PROTOCOL_VERSION};
use crate::net::timeouts;

pub(super) enum Step {
    /// Dialer: Hello sent with this nonce and resume point, the Challenge awaited.
    Challenge { nonce: Nonce, resume: Resume },
    /// Dialer: Response sent, the acceptor's Accept awaited.
    Accept { session: Box<LinkSession> },
    /// Acceptor: the dialer's Hello awaited (the node routed the connection here by it).
    Hello,
    /// Acceptor: Challenge sent, the dialer's proof awaited.
    Response { session: Box<LinkSession>, resume: Resume },
}

/// The acceptor's checks of a Hello before any MAC: protocol, run, addressee, neighbour, and
/// that the lower id dials.
pub fn check_hello(
    version: u32,
    digest: &str,
    from: PlayerId,
    to: PlayerId,
    me: PlayerId,
    ours: &str,
    neighbour: impl Fn(PlayerId) -> bool,
) -> Result<(), Refusal> {
    if version != PROTOCOL_VERSION {
        Err(Refusal::Version)
    } else if digest != ours {
        Err(Refusal::Digest)
    } else if to != me {
        Err(Refusal::Addressee)
    } else if !neighbour(from) {
        Err(Refusal::NotNeighbour)
    } else if from > me {
        Err(Refusal::Direction)
    } else {
        Ok(())
    }
}

/// One connection in its handshake.
pub(super) struct Greeting {
    pub(super) conn: ConnId,
    step: Step,
    /// Bytes read and not yet a whole message.
    inbox: Vec<u8>,
    pub(super) deadline: Instant,
    /// Handshake bytes this end wrote.
    written: u64,
}

impl Greeting {
    pub(super) fn new(conn: ConnId, step: Step, now: Instant) -> Self {
        Self { conn, step, inbox: Vec::new(), deadline: now + timeouts::HANDSHAKE, written: 0 }
    }

    pub(super) fn dialer(&self) -> bool {
        matches!(self.step, Step::Challenge { .. } | Step::Accept { .. })
    }

    /// The next whole message in the inbox, if any.
    fn message(&mut self) -> Result<Option<LinkMsg>, Refusal> {
        let Some(prefix) = self.inbox.get(..4) else { return Ok(None) };
        let len =
            proto::body_len_within(prefix.try_into().map_err(|_| Refusal::Malformed)?, caps::HANDSHAKE).map_err(|_| Refusal::Malformed)?;
        if self.inbox.len() < 4 + len {
            return Ok(None);
        }
        let msg = proto::decode::<LinkMsg>(&self.inbox[4..4 + len]).map_err(|_| Refusal::Malformed)?;
        self.inbox.drain(..4 + len);
        Ok(Some(msg))
    }
}

/// What one handshake message led to.
enum Next {
    Wait,
    Established {
        macs: Box<(StreamMac, StreamMac)>,
        peer: Resume,
    },
    /// The dialer's attempt failed (backoff follows).
    Failed(String),
    /// The acceptor refuses the connection with this code.
    Refuse(Refusal),
}

impl LinkCore {
    /// Dialer: the socket is open; say who we are and where we resume.
    pub(super) fn hello(&mut self, conn: ConnId, now: Instant) {
        let nonce = self.nonces.nonce();
        let resume = self.resume();
        let s = &self.spec;
        let hello = LinkMsg::Hello { version: PROTOCOL_VERSION, digest: s.digest.clone(), from: s.me, to: s.peer, nonce, resume };
        let mut g = Greeting::new(conn, Step::Challenge { nonce, resume }, now);
        self.write(&mut g, &hello);
        self.greetings.push(g);
    }

    fn write(&mut self, g: &mut Greeting, msg: &LinkMsg) {
        let bytes = proto::encode(msg);
        g.written += bytes.len() as u64;
        self.transmits.push_back(Transmit { conn: g.conn, bytes });
    }

    fn macs(&self, session: &LinkSession) -> (StreamMac, StreamMac) {
        let k = &session.keys;
        let (mine, theirs) = if self.dialer() { (k.dialer_tags, k.acceptor_tags) } else { (k.acceptor_tags, k.dialer_tags) };
        (StreamMac::new(mine), StreamMac::new(theirs))
    }

    fn auth_failed(&mut self) -> String {
        self.refusals.auth_failures += 1;
        format!("player {} failed HMAC authentication", self.spec.peer)
    }

    /// Bytes on a connection in its handshake: each whole message moves it a step.
    pub(super) fn greeting_bytes(&mut self, i: usize, bytes: &[u8], now: Instant) {
        let mut g = self.greetings.remove(i);
        g.inbox.extend_from_slice(bytes);
        loop {
            let next = match g.message() {
                Ok(None) => return self.greetings.push(g),
                Ok(Some(msg)) => self.step(&mut g, msg, now),
                Err(code) if g.dialer() => Next::Failed(format!("player {} sent a malformed handshake ({code})", self.spec.peer)),
                Err(code) => Next::Refuse(code),
            };
            match next {
                Next::Wait => {}
                Next::Established { macs, peer } => {
                    let (conn, rest, written) = (g.conn, std::mem::take(&mut g.inbox), g.written);
                    self.establish(conn, *macs, peer, written, now);
                    if !rest.is_empty() && self.live_conn() == Some(conn) {
                        self.stream_bytes(&rest, now);
                    }
                    return;
                }
                Next::Failed(e) => {
                    self.events.push_back(LinkEvent::Close { conn: g.conn });
                    return self.dial_attempt_failed(&e, now);
                }
                Next::Refuse(code) => return self.refuse(&mut g, code),
            }
        }
    }

    /// The acceptor refuses a connection with a code (never an echo of what the peer sent).
    fn refuse(&mut self, g: &mut Greeting, code: Refusal) {
        // An auth failure is counted where it is found; a partition is the fault layer's doing.
        if !matches!(code, Refusal::Auth | Refusal::Partitioned) {
            self.refusals.bad_handshakes += 1;
        }
        tracing::warn!(peer = %self.spec.peer, reason = %code, "refused data connection");
        self.write(g, &LinkMsg::Refused { code });
        self.events.push_back(LinkEvent::Close { conn: g.conn });
    }

    fn step(&mut self, g: &mut Greeting, msg: LinkMsg, now: Instant) -> Next {
        let peer = self.spec.peer;
        let step = std::mem::replace(&mut g.step, Step::Hello);
        match (step, msg) {
            (Step::Challenge { nonce, resume }, LinkMsg::Challenge { nonce: nonce_a, mac }) => {
                let s = &self.spec;
                let session = LinkSession::new(&s.secret, &s.digest, s.me, s.peer, &nonce, &resume, &nonce_a);
                if !session.check_proof(&s.secret, false, &mac) {
                    return Next::Failed(self.auth_failed());
                }
                let response = LinkMsg::Response { mac: session.proof(&self.spec.secret, true) };
                self.write(g, &response);
                g.step = Step::Accept { session: Box::new(session) };
                g.deadline = now + timeouts::HANDSHAKE;
                Next::Wait
            }
            (Step::Accept { session }, LinkMsg::Accept { resume, mac }) if session.check_accept(&resume, &mac) => {
                Next::Established { macs: Box::new(self.macs(&session)), peer: resume }
            }
            (Step::Accept { .. }, LinkMsg::Accept { .. }) => Next::Failed(self.auth_failed()),
            (Step::Challenge { .. } | Step::Accept { .. }, LinkMsg::Refused { code }) => {
                Next::Failed(format!("refused by player {peer}: {code}"))
            }
            (Step::Challenge { .. }, _) => Next::Failed("expected Challenge".into()),
            (Step::Accept { .. }, _) => Next::Failed("expected Accept".into()),
            (Step::Hello, LinkMsg::Hello { version, digest, from, to, nonce, resume }) => {
                let s = &self.spec;
                if let Err(code) = check_hello(version, &digest, from, to, s.me, &s.digest, |p| p == s.peer) {
                    return Next::Refuse(code);
                }
                let nonce_a = self.nonces.nonce();
                let s = &self.spec;
                let session = LinkSession::new(&s.secret, &s.digest, from, s.me, &nonce, &resume, &nonce_a);
                let challenge = LinkMsg::Challenge { nonce: nonce_a, mac: session.proof(&s.secret, false) };
                self.write(g, &challenge);
                g.step = Step::Response { session: Box::new(session), resume };
                g.deadline = now + timeouts::HANDSHAKE;
                Next::Wait
            }
            (Step::Response { session, resume }, LinkMsg::Response { mac }) => {
                if !session.check_proof(&self.spec.secret, true, &mac) {
                    self.auth_failed();
                    return Next::Refuse(Refusal::Auth);
                }
                if self.cut() {
                    return Next::Refuse(Refusal::Partitioned);
                }
                // This link owns the connection now, so where it resumes is final.
                let mine = self.resume();
                let accept = LinkMsg::Accept { resume: mine, mac: session.accept_mac(&mine) };
                self.write(g, &accept);
                Next::Established { macs: Box::new(self.macs(&session)), peer: resume }
            }
            (Step::Hello | Step::Response { .. }, _) => Next::Refuse(Refusal::Malformed),
        }
    }

    /// A handshake passed its deadline.
    pub(super) fn greeting_timed_out(&mut self, i: usize, now: Instant) {
        let g = self.greetings.remove(i);
        self.events.push_back(LinkEvent::Close { conn: g.conn });
        if g.dialer() {
            self.dial_attempt_failed("handshake timed out", now);
        } else {
            self.refusals.bad_handshakes += 1;
            tracing::warn!(peer = %self.spec.peer, reason = %Refusal::Timeout, "refused data connection");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_hello_is_checked_before_any_mac() {
        let id = |n| PlayerId::from_number(n).unwrap();
        let ring5 = |p: PlayerId| p == id(2) || p == id(4);
        let ok = |v, d: &str, from, to| check_hello(v, d, id(from), id(to), id(3), "run", ring5);
        assert_eq!(ok(PROTOCOL_VERSION, "run", 2, 3), Ok(()));
        assert_eq!(ok(PROTOCOL_VERSION + 1, "run", 2, 3), Err(Refusal::Version));
        assert_eq!(ok(PROTOCOL_VERSION, "other", 2, 3), Err(Refusal::Digest));
        assert_eq!(ok(PROTOCOL_VERSION, "run", 2, 4), Err(Refusal::Addressee));
        assert_eq!(ok(PROTOCOL_VERSION, "run", 1, 3), Err(Refusal::NotNeighbour));
        assert_eq!(ok(PROTOCOL_VERSION, "run", 4, 3), Err(Refusal::Direction));
    }
}
