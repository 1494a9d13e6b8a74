//! The coordinator's port: every connection is challenged, authenticated registrations go to the
//! coordinator's loop, the rest are refused with a log line and counted; and each registered
//! player's messages are forwarded to the loop, tagged with the connection they came on.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;

use crate::core::id::PlayerId;
use crate::net::proto::{self, ControlKeys, Nonce, Opener, Registration, Sealer, ToCoordinator, ToPlayer, PROTOCOL_VERSION};
use crate::net::transport::{Listener, Reader, TransportError, Writer};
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

/// A message from player `id`'s connection of generation `gen`.
pub(super) type Inbound = (PlayerId, u32, Result<ToCoordinator, TransportError>);

pub(super) async fn forward(id: PlayerId, gen: u32, mut r: Reader, mut o: Opener, tx: mpsc::UnboundedSender<Inbound>) {
    loop {
        let m = r.recv_sealed::<ToCoordinator>(&mut o).await;
        let end = m.is_err();
        if tx.send((id, gen, m)).is_err() || end {
            return;
        }
    }
}

pub(super) async fn accept_registrations(
    listener: Listener,
    players: usize,
    secret: Arc<[u8]>,
    tx: mpsc::Sender<Registered>,
    refused: Arc<AtomicU64>,
) {
    loop {
        let Ok((reader, writer, addr)) = listener.accept().await else { continue };
        let (secret, tx, refused) = (secret.clone(), tx.clone(), refused.clone());
        tokio::spawn(async move {
            if let Err((mut writer, reason)) = challenge(reader, writer, players, &secret, &tx).await {
                refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(%addr, %reason, "refused control connection");
                let _ = writer.send(&ToPlayer::Refused { reason }).await;
            }
        });
    }
}

async fn challenge(
    mut reader: Reader,
    mut writer: Writer,
    players: usize,
    secret: &[u8],
    tx: &mpsc::Sender<Registered>,
) -> Result<(), (Writer, String)> {
    let nonce: Nonce = random_bytes();
    if writer.send(&ToPlayer::Challenge { version: PROTOCOL_VERSION, nonce }).await.is_err() {
        return Ok(());
    }
    let reason = match reader.recv_timeout::<ToCoordinator>(timeouts::REGISTER).await {
        Ok(ToCoordinator::Register { reg, mac }) => {
            let body = postcard::to_stdvec(&*reg).expect("registrations serialise");
            let id = reg.id;
            if reg.version != PROTOCOL_VERSION {
                format!("protocol version {}, the coordinator speaks {PROTOCOL_VERSION}", reg.version)
            } else if !proto::verify(secret, "register", &[&nonce, &body], &mac) {
                format!("registration as player {id} failed HMAC authentication")
            } else if id.index() >= players {
                format!("player id {id} is outside 1..={players}")
            } else {
                let keys = ControlKeys::derive(secret, &[&nonce[..], &body].concat());
                let (sealer, opener) = keys.coordinator();
                let _ = tx.send(Registered { id, reg: *reg, reader, writer, sealer, opener }).await;
                return Ok(());
            }
        }
        Ok(_) => "expected Register".to_string(),
        Err(e) => format!("bad registration: {e}"),
    };
    Err((writer, reason))
}
