//! The coordinator's port: every connection is challenged, authenticated registrations go to the
//! coordinator's loop, the rest are refused with a code, a log line and a count; and each
//! registered player's messages are forwarded to the loop, tagged with the connection they came
//! on. Nothing a peer sent before it authenticated is logged or echoed.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;

use super::core::ConnId;
use crate::core::id::PlayerId;
use crate::net::proto::{self, caps, ControlKeys, Nonce, Opener, Refusal, Registration, Sealer, ToCoordinator, ToPlayer, PROTOCOL_VERSION};
use crate::net::transport::{Gate, Incoming, Listener, Reader, TransportError, Writer, UNAUTHENTICATED_SLOTS};
use crate::net::{random_bytes, timeouts};

/// An authenticated registration, with its connection and the connection's control keys.
pub(super) struct Registered {
    pub(super) id: PlayerId,
    pub(super) reg: Registration,
    pub(super) reader: Reader,
    pub(super) writer: Writer,
    pub(super) sealer: Sealer,
    pub(super) opener: Opener,
}

/// A message from a registered connection, or its end.
pub(super) type Inbound = (ConnId, Result<ToCoordinator, TransportError>);

pub(super) async fn forward(conn: ConnId, mut r: Reader, mut o: Opener, tx: mpsc::UnboundedSender<Inbound>) {
    // The connection proved the secret: its messages may be as long as telemetry needs.
    r.expect(caps::AUTHENTICATED);
    loop {
        let m = r.recv_sealed::<ToCoordinator>(&mut o).await;
        let end = m.is_err();
        if tx.send((conn, m)).is_err() || end {
            return;
        }
    }
}

/// Challenges every connection; at most `UNAUTHENTICATED_SLOTS` more than the run's players wait
/// to register at once, each for at most `timeouts::UNAUTHENTICATED`. Refusals are codes, counted
/// and logged.
pub(super) async fn accept_registrations(
    listener: Listener,
    run: RunShape,
    secret: Arc<[u8]>,
    tx: mpsc::Sender<Registered>,
    refused: Arc<AtomicU64>,
) {
    // Every player of the run may register at once; a flood holds at most the rest.
    let gate = Gate::new(UNAUTHENTICATED_SLOTS + run.players);
    loop {
        let (reader, writer, addr, pass) = match listener.next(&gate).await {
            Incoming::Admitted { reader, writer, addr, pass } => (reader, writer, addr, pass),
            Incoming::Busy { mut writer, addr } => {
                refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%addr, reason = %Refusal::Busy, "refused control connection");
                writer.try_send(&ToPlayer::Refused { code: Refusal::Busy });
                continue;
            }
        };
        let (secret, tx, refused, run) = (secret.clone(), tx.clone(), refused.clone(), run.clone());
        tokio::spawn(async move {
            let outcome = tokio::time::timeout(timeouts::UNAUTHENTICATED, challenge(reader, writer, &run, &secret)).await;
            drop(pass);
            let (mut writer, code) = match outcome {
                Ok(Ok(Some(r))) => {
                    let _ = tx.send(r).await;
                    return;
                }
                Ok(Ok(None)) => return,
                Ok(Err(refusal)) => refusal,
                Err(_) => {
                    refused.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(%addr, reason = %Refusal::Timeout, "refused control connection");
                    return;
                }
            };
            refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(%addr, reason = %code, "refused control connection");
            writer.try_send(&ToPlayer::Refused { code });
        });
    }
}

/// What the port checks a registration against: the number of players, the dimension a
/// checkpoint in a Register has, and the run's scenario digest (the Challenge names it).
#[derive(Debug, Clone)]
pub(super) struct RunShape {
    pub(super) players: usize,
    pub(super) dim: usize,
    pub(super) digest: Arc<str>,
}

async fn challenge(mut reader: Reader, mut writer: Writer, run: &RunShape, secret: &[u8]) -> Result<Option<Registered>, (Writer, Refusal)> {
    let nonce: Nonce = random_bytes();
    if writer.send(&ToPlayer::Challenge { version: PROTOCOL_VERSION, nonce, digest: run.digest.to_string() }).await.is_err() {
        return Ok(None);
    }
    reader.expect(caps::register(run.dim));
    let code = match reader.recv_timeout::<ToCoordinator>(timeouts::REGISTER).await {
        Ok(ToCoordinator::Register { reg, mac }) => {
            let body = postcard::to_stdvec(&*reg).expect("registrations serialise");
            let id = reg.id;
            if reg.version != PROTOCOL_VERSION {
                tracing::debug!(version = reg.version, "registration in another protocol version");
                Refusal::Version
            } else if !proto::verify(secret, "register", &[&nonce, run.digest.as_bytes(), &body], &mac) {
                Refusal::Auth
            } else if id.index() >= run.players {
                Refusal::UnknownId
            } else if reg.checkpoint.as_ref().is_some_and(|c| c.xhat.len() != run.dim) {
                tracing::warn!(%id, "registration with a checkpoint of another dimension");
                Refusal::Malformed
            } else {
                let (sealer, opener) = ControlKeys::derive(secret, &[&nonce[..], &body].concat()).coordinator();
                return Ok(Some(Registered { id, reg: *reg, reader, writer, sealer, opener }));
            }
        }
        Ok(_) => Refusal::Malformed,
        Err(TransportError::Timeout(_)) => Refusal::Timeout,
        Err(_) => Refusal::Malformed,
    };
    Err((writer, code))
}
