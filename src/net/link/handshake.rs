//! The link handshake on both sides. The acceptor's port checks a Hello and both proofs before
//! a connection reaches its link, so nothing unauthenticated can stall or reset a live link;
//! the link then takes the connection, and only then says where it resumes (Accept, under the
//! session key), so no frame of an old connection can arrive twice.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use tokio::sync::mpsc;

use super::stream::Conn;
use super::{Host, Link, Refusals};
use crate::core::id::PlayerId;
use crate::net::proto::{LinkMsg, LinkSession, Nonce, Refusal, Resume, PROTOCOL_VERSION};
use crate::net::transport::{self, Gate, Incoming, Listener, Reader, Writer, UNAUTHENTICATED_SLOTS};
use crate::net::{random_bytes, timeouts};

/// A connection that passed both proofs, handed to its link to finish.
pub struct Accepted {
    reader: Reader,
    writer: Writer,
    session: LinkSession,
    /// Where the dialer resumes this end's stream.
    resume: Resume,
}

impl Accepted {
    pub(super) async fn refuse(mut self, code: Refusal) {
        let _ = self.writer.send(&LinkMsg::Refused { code }).await;
    }
}

/// Where the acceptor routes an authenticated connection.
pub struct Route {
    pub tx: mpsc::Sender<Accepted>,
}

/// Accepts data connections and runs the acceptor's side of the handshake up to and including
/// the dialer's proof; failures are refused with a code and counted. At most
/// `UNAUTHENTICATED_SLOTS` connections are in the handshake at once, each for at most
/// `timeouts::UNAUTHENTICATED`.
pub async fn accept_loop(
    listener: Listener,
    me: PlayerId,
    digest: String,
    secret: Arc<[u8]>,
    routes: HashMap<PlayerId, Route>,
    refusals: Arc<Refusals>,
) {
    let routes = Arc::new(routes);
    let gate = Gate::new(UNAUTHENTICATED_SLOTS);
    loop {
        let (r, w, addr, pass) = match listener.next(&gate).await {
            Incoming::Admitted { reader, writer, addr, pass } => (reader, writer, addr, pass),
            Incoming::Busy { mut writer, addr } => {
                refusals.bad_handshakes.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%addr, reason = %Refusal::Busy, "refused data connection");
                writer.try_send(&LinkMsg::Refused { code: Refusal::Busy });
                continue;
            }
        };
        let (routes, digest, refusals, secret) = (routes.clone(), digest.clone(), refusals.clone(), secret.clone());
        tokio::spawn(async move {
            let outcome = tokio::time::timeout(timeouts::UNAUTHENTICATED, authenticate(r, w, me, &digest, &secret, &routes)).await;
            drop(pass);
            let (mut w, code) = match outcome {
                Ok(Ok(Some((from, a)))) => {
                    let _ = routes[&from].tx.send(a).await;
                    return;
                }
                Ok(Ok(None)) => return,
                Ok(Err(refused)) => refused,
                Err(_) => {
                    refusals.bad_handshakes.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(%addr, reason = %Refusal::Timeout, "refused data connection");
                    return;
                }
            };
            let counter = if code == Refusal::Auth { &refusals.auth_failures } else { &refusals.bad_handshakes };
            counter.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(%addr, reason = %code, "refused data connection");
            w.try_send(&LinkMsg::Refused { code });
        });
    }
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

/// The acceptor's handshake up to the dialer's proof: the connection and who it is from, or
/// None when the peer left before it was done.
async fn authenticate(
    mut r: Reader,
    mut w: Writer,
    me: PlayerId,
    digest: &str,
    secret: &[u8],
    routes: &HashMap<PlayerId, Route>,
) -> Result<Option<(PlayerId, Accepted)>, (Writer, Refusal)> {
    let (from, nonce_d, resume) = match r.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await {
        Ok(LinkMsg::Hello { version, digest: d, from, to, nonce, resume }) => {
            if let Err(code) = check_hello(version, &d, from, to, me, digest, |p| routes.contains_key(&p)) {
                return Err((w, code));
            }
            (from, nonce, resume)
        }
        Ok(_) => return Err((w, Refusal::Malformed)),
        Err(crate::net::transport::TransportError::Timeout(_)) => return Err((w, Refusal::Timeout)),
        Err(_) => return Err((w, Refusal::Malformed)),
    };
    let nonce_a: Nonce = random_bytes();
    let session = LinkSession::new(secret, digest, from, me, &nonce_d, &resume, &nonce_a);
    if w.send(&LinkMsg::Challenge { nonce: nonce_a, mac: session.proof(secret, false) }).await.is_err() {
        return Ok(None);
    }
    match r.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await {
        Ok(LinkMsg::Response { mac }) if session.check_proof(secret, true, &mac) => {
            Ok(Some((from, Accepted { reader: r, writer: w, session, resume })))
        }
        Ok(LinkMsg::Response { .. }) => Err((w, Refusal::Auth)),
        Ok(_) | Err(_) => Err((w, Refusal::Malformed)),
    }
}

impl<H: Host + 'static> Link<H> {
    fn auth_failed(&self) -> String {
        self.refusals.auth_failures.fetch_add(1, Ordering::Relaxed);
        format!("player {} failed HMAC authentication", self.spec.peer)
    }

    pub(super) async fn dialer_handshake(&mut self) -> Result<Conn, String> {
        let (mut reader, mut writer) =
            transport::connect(&self.spec.peer_addr).await.map_err(|e| format!("connect {}: {e}", self.spec.peer_addr))?;
        let s = &self.spec;
        let nonce: Nonce = random_bytes();
        let resume = self.resume();
        let hello = LinkMsg::Hello { version: PROTOCOL_VERSION, digest: s.digest.clone(), from: s.me, to: s.peer, nonce, resume };
        writer.send(&hello).await.map_err(|e| e.to_string())?;
        let session = match reader.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await.map_err(|e| e.to_string())? {
            LinkMsg::Challenge { nonce: nonce_a, mac } => {
                let session = LinkSession::new(&s.secret, &s.digest, s.me, s.peer, &nonce, &resume, &nonce_a);
                if !session.check_proof(&s.secret, false, &mac) {
                    return Err(self.auth_failed());
                }
                session
            }
            LinkMsg::Refused { code } => return Err(format!("refused by player {}: {code}", s.peer)),
            _ => return Err("expected Challenge".into()),
        };
        writer.send(&LinkMsg::Response { mac: session.proof(&s.secret, true) }).await.map_err(|e| e.to_string())?;
        let peer_resume = match reader.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await.map_err(|e| e.to_string())? {
            LinkMsg::Accept { resume, mac } if session.check_accept(&resume, &mac) => resume,
            LinkMsg::Accept { .. } => return Err(self.auth_failed()),
            LinkMsg::Refused { code } => return Err(format!("refused by player {}: {code}", self.spec.peer)),
            _ => return Err("expected Accept".into()),
        };
        self.established(reader, writer, session, peer_resume).await
    }

    /// Finishes an authenticated connection: this link now owns it, so where it resumes is final.
    pub(super) async fn acceptor_handshake(&mut self, a: Accepted) -> Result<Conn, String> {
        let Accepted { reader, mut writer, session, resume: peer_resume } = a;
        let resume = self.resume();
        writer.send(&LinkMsg::Accept { resume, mac: session.accept_mac(&resume) }).await.map_err(|e| e.to_string())?;
        self.established(reader, writer, session, peer_resume).await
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
