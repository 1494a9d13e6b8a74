//! The coordinator's port: every connection is challenged, authenticated registrations go to the
//! coordinator's loop, the rest are refused with a log line and counted; and each registered
//! player's messages are forwarded to the loop, tagged with the connection they came on.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use tokio::sync::mpsc;

use crate::core::id::PlayerId;
use crate::net::proto::{self, Nonce, ToCoordinator, ToPlayer, PROTOCOL_VERSION};
use crate::net::transport::{Listener, Reader, TransportError, Writer};
use crate::net::{random_bytes, timeouts};

/// An authenticated registration, with its connection.
pub(super) struct Registered {
    pub(super) id: PlayerId,
    pub(super) listen: String,
    pub(super) pid: u32,
    pub(super) nonce: Nonce,
    pub(super) reader: Reader,
    pub(super) writer: Writer,
    pub(super) checkpoint: Option<crate::player::StreamState>,
}

/// A message from player `id`'s connection of generation `gen`.
pub(super) type Inbound = (PlayerId, u32, Result<ToCoordinator, TransportError>);

pub(super) async fn forward(id: PlayerId, gen: u32, mut r: Reader, tx: mpsc::UnboundedSender<Inbound>) {
    loop {
        let m = r.recv::<ToCoordinator>().await;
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
        Ok(ToCoordinator::Register { version, id, listen, pid, nonce: pn, mac, checkpoint }) => {
            if version != PROTOCOL_VERSION {
                format!("protocol version {version}, the coordinator speaks {PROTOCOL_VERSION}")
            } else if !proto::verify(secret, "register", &[&nonce, &proto::id_bytes(id), listen.as_bytes()], &mac) {
                format!("registration as player {id} failed HMAC authentication")
            } else if id.index() >= players {
                format!("player id {id} is outside 1..={players}")
            } else {
                let _ = tx.send(Registered { id, listen, pid, nonce: pn, reader, writer, checkpoint }).await;
                return Ok(());
            }
        }
        Ok(other) => format!("expected Register, got {other:?}"),
        Err(e) => format!("bad registration: {e}"),
    };
    Err((writer, reason))
}
