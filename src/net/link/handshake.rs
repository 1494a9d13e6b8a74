//! The link handshake: Hello, Challenge, Response, Accept, with HMAC-SHA256 both ways and the
//! resume points (and any resync) agreed on the way.

use super::*;

/// Where the acceptor routes an authenticated connection, and the resume point it announces.
pub struct Route {
    pub tx: mpsc::Sender<Accepted>,
    pub recv_next: Arc<AtomicU64>,
}

/// Accepts data connections and runs the acceptor's side of the handshake up to and including
/// the MAC check, so that nothing unauthenticated ever reaches (or stalls) a link: version,
/// digest, ids and the dialer's HMAC are checked here, and failures are refused and counted.
pub async fn accept_loop(
    listener: Listener,
    me: PlayerId,
    digest: String,
    secret: Arc<[u8]>,
    routes: HashMap<PlayerId, Route>,
    refusals: Arc<Refusals>,
) {
    let routes = Arc::new(routes);
    loop {
        let Ok((r, w, addr)) = listener.accept().await else { continue };
        let (routes, digest, refusals, secret) = (routes.clone(), digest.clone(), refusals.clone(), secret.clone());
        tokio::spawn(async move {
            if let Err((mut w, reason, auth)) = authenticate(r, w, me, &digest, &secret, &routes).await {
                let counter = if auth { &refusals.auth_failures } else { &refusals.bad_handshakes };
                counter.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%addr, %reason, "refused data connection");
                let _ = w.send(&LinkMsg::Refused { reason }).await;
            }
        });
    }
}

type Refusal = (Writer, String, bool);

/// The acceptor's checks of a Hello before any MAC: protocol, run, addressee, neighbour, and
/// that the lower id dials.
fn check_hello(
    version: u32,
    digest: &str,
    from: PlayerId,
    to: PlayerId,
    me: PlayerId,
    ours: &str,
    neighbour: impl Fn(PlayerId) -> bool,
) -> Result<(), String> {
    if version != PROTOCOL_VERSION {
        Err(format!("protocol version {version}, this player speaks {PROTOCOL_VERSION}"))
    } else if digest != ours {
        Err(format!("scenario digest {digest} is not this run's {ours}"))
    } else if to != me {
        Err(format!("hello addressed to player {to}, this is player {me}"))
    } else if !neighbour(from) {
        Err(format!("player {from} is not a neighbour of player {me}"))
    } else if from > me {
        Err(format!("player {from} has the higher id and must accept, not dial, player {me}"))
    } else {
        Ok(())
    }
}

async fn authenticate(
    mut r: Reader,
    mut w: Writer,
    me: PlayerId,
    digest: &str,
    secret: &[u8],
    routes: &HashMap<PlayerId, Route>,
) -> Result<(), Refusal> {
    let (from, nonce, resume) = match r.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await {
        Ok(LinkMsg::Hello { version, digest: d, from, to, nonce, resume }) => {
            if let Err(why) = check_hello(version, &d, from, to, me, digest, |p| routes.contains_key(&p)) {
                return Err((w, why, false));
            }
            (from, nonce, resume)
        }
        Ok(other) => return Err((w, format!("expected Hello, got {other:?}"), false)),
        Err(e) => return Err((w, format!("bad handshake: {e}"), false)),
    };
    let route = &routes[&from];
    let (f, t) = ids(me, from, false);
    let nonce_a: Nonce = random_bytes();
    let mac = proto::mac(secret, "acceptor", &proto::link_fields(&nonce, digest, &f, &t));
    let announced = route.recv_next.load(Ordering::SeqCst);
    if w.send(&LinkMsg::Challenge { nonce: nonce_a, mac, resume: announced }).await.is_err() {
        return Ok(());
    }
    match r.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await {
        Ok(LinkMsg::Response { mac, resync }) => {
            if !proto::verify(secret, "dialer", &proto::link_fields(&nonce_a, digest, &f, &t), &mac) {
                return Err((w, format!("connection claiming to be player {from} failed HMAC authentication"), true));
            }
            let _ = route.tx.send(Accepted { reader: r, writer: w, resume, announced, incoming: resync }).await;
            Ok(())
        }
        Ok(other) => Err((w, format!("expected Response, got {other:?}"), false)),
        Err(e) => Err((w, format!("bad handshake: {e}"), false)),
    }
}

impl Link {
    pub(super) fn auth_failed(&self, what: &str) -> String {
        self.refusals.auth_failures.fetch_add(1, Ordering::Relaxed);
        format!("{what} failed HMAC authentication")
    }

    pub(super) async fn dialer_handshake(&mut self, mut reader: Reader, mut writer: Writer) -> Result<Conn, String> {
        let s = &self.spec;
        let nonce: Nonce = random_bytes();
        let hello =
            LinkMsg::Hello { version: PROTOCOL_VERSION, digest: s.digest.clone(), from: s.me, to: s.peer, nonce, resume: self.recv_next };
        writer.send(&hello).await.map_err(|e| e.to_string())?;
        let (nonce_a, peer_resume) = match reader.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await.map_err(|e| e.to_string())? {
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
        let incoming = match reader.recv_timeout::<LinkMsg>(timeouts::HANDSHAKE).await.map_err(|e| e.to_string())? {
            LinkMsg::Accept { resync } => resync,
            LinkMsg::Refused { reason } => return Err(format!("refused by player {}: {reason}", self.spec.peer)),
            other => return Err(format!("expected Accept, got {other:?}")),
        };
        self.established(reader, writer, incoming, replay, sent_resync).await
    }

    pub(super) async fn acceptor_handshake(&mut self, a: Accepted) -> Result<Conn, String> {
        let Accepted { reader, mut writer, resume, announced, incoming } = a;
        let (resync, replay) = self.resync_for(resume)?;
        let sent_resync = resync.as_ref().map(|r| r.xhat.len());
        writer.send(&LinkMsg::Accept { resync }).await.map_err(|e| e.to_string())?;
        // Frames read from the old connection after the Challenge went out start the new stream
        // too: read past them, so each frame is applied once.
        let dup = if incoming.is_none() { self.recv_next.saturating_sub(announced) } else { 0 };
        let mut c = self.established(reader, writer, incoming, replay, sent_resync).await?;
        for i in 0..dup {
            let len = self.spec.codec.frame_len(announced + i);
            tokio::time::timeout(timeouts::HANDSHAKE, c.reader.frame(len))
                .await
                .map_err(|_| "replayed frame did not come".to_string())?
                .map_err(|e| e.to_string())?;
        }
        self.report.lock().expect("report lock").frames_received_twice += dup;
        Ok(c)
    }

    /// After a successful handshake: apply an incoming resync, replay what the peer missed.
    pub(super) async fn established(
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
            self.shared_next.store(r.next_k, Ordering::SeqCst);
            self.report.lock().expect("report lock").resyncs_received += 1;
            let _ = self.events.send(LinkEvent::Resync { peer: self.spec.peer, resync: r });
        }
        let mut replayed = (0u64, 0u64);
        if let Some(from) = replay {
            let frames: Vec<Arc<[u8]>> = self.outbox.replay_from(from).map(|f| f.bytes.clone()).collect();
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
                    self.outbox.resync_sent();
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
        assert!(ok(PROTOCOL_VERSION + 1, "run", 2, 3).unwrap_err().contains("protocol version"));
        assert!(ok(PROTOCOL_VERSION, "other", 2, 3).unwrap_err().contains("digest"));
        assert!(ok(PROTOCOL_VERSION, "run", 2, 4).unwrap_err().contains("addressed to player 4"));
        assert!(ok(PROTOCOL_VERSION, "run", 1, 3).unwrap_err().contains("not a neighbour"));
        assert!(ok(PROTOCOL_VERSION, "run", 4, 3).unwrap_err().contains("must accept"));
    }
}
