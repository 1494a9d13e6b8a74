//! A link's connected phase: catch the peer up (replay or resync), hand the connection to the
//! send side, then read the peer's items, check its tags, and write whatever the send side could
//! not write at once.

use std::rc::Rc;
use std::sync::Arc;

use tokio::time::Instant;

use super::outbox::Plan;
use super::{Host, Link, LinkEvent};
use crate::net::proto::auth::StreamMac;
use crate::net::proto::{LinkSession, Resume};
use crate::net::transport::{Reader, SharedWriter, TransportError, Writer};
use crate::net::wire::{Item, StreamReader};

/// Bytes to catch a peer up with, and whether they are a replayed item (else a resync).
type Chunk = (Arc<[u8]>, bool);

/// One connection, live.
pub(super) struct Conn {
    reader: Reader,
    writer: Rc<SharedWriter>,
    recv_mac: StreamMac,
}

impl<H: Host + 'static> Link<H> {
    fn macs(&self, session: &LinkSession) -> (StreamMac, StreamMac) {
        let (mine, theirs) = if self.spec.dialer() {
            (session.keys.dialer_tags, session.keys.acceptor_tags)
        } else {
            (session.keys.acceptor_tags, session.keys.dialer_tags)
        };
        (StreamMac::new(mine), StreamMac::new(theirs))
    }

    /// After a successful handshake: catch the peer up from where it said it stands, then go
    /// live. Items the node sends meanwhile land in the outbox and are caught up too, so the
    /// connection goes live only when nothing is left to catch up.
    pub(super) async fn established(
        &mut self,
        reader: Reader,
        mut writer: Writer,
        session: LinkSession,
        peer: Resume,
    ) -> Result<Conn, String> {
        let handshake = writer.bytes_written();
        {
            let mut h = self.host.borrow_mut();
            let s = &mut h.side(self.slot).stats;
            s.connections += 1;
            s.handshake_bytes += handshake;
        }
        let (mut send_mac, recv_mac) = self.macs(&session);
        let (mut want, mut sent) = (peer, false);
        loop {
            let (batch, after): (Vec<Chunk>, u64) = {
                let mut h = self.host.borrow_mut();
                let side = h.side(self.slot);
                match side.plan(&want)? {
                    Plan::Nothing => {
                        if side.ended {
                            tracing::info!(peer = %self.spec.peer, at = want.next_k, "this stream ended before the connection: its end goes out on it");
                        }
                        let shared = Rc::new(writer.shared());
                        side.go_live(shared.clone(), send_mac, want.next_k, sent);
                        drop(h);
                        self.event(LinkEvent::Up);
                        return Ok(Conn { reader, writer: shared, recv_mac });
                    }
                    Plan::Replay(from) => {
                        (side.outbox().replay_from(from).map(|i| (i.bytes.clone(), true)).collect(), side.outbox().produced())
                    }
                    Plan::Resync(states) => {
                        let mut at = want.next_k;
                        let b = states
                            .into_iter()
                            .map(|s| {
                                let b = side.resync_bytes(at, &s);
                                at = s.next_k;
                                (b, false)
                            })
                            .collect();
                        (b, at)
                    }
                }
            };
            let (replayed, bytes) =
                (batch.iter().filter(|b| b.1).count() as u64, batch.iter().filter(|b| b.1).map(|b| b.0.len() as u64).sum::<u64>());
            for (b, _) in &batch {
                send_mac.update(b);
                writer.raw(b).await.map_err(|e| e.to_string())?;
            }
            sent |= !batch.is_empty();
            let mut h = self.host.borrow_mut();
            let side = h.side(self.slot);
            side.stats.frames_replayed += replayed;
            side.stats.replay_bytes += bytes;
            // The peer now stands where the stream stood when this batch was planned.
            want = Resume { next_k: after, need: want.need, resync: false };
        }
    }

    /// Streams until the run ends (Ok) or the connection breaks (Err with the reason).
    pub(super) async fn stream(&mut self, mut c: Conn) -> Result<(), String> {
        let mut reader = StreamReader::new(self.spec.wire.clone(), self.recv_next);
        let mut scratch = Vec::with_capacity(4096);
        let wake = self.host.borrow_mut().side(self.slot).wake.clone();
        let result = loop {
            if let Some(e) = self.host.borrow_mut().side(self.slot).live.as_mut().and_then(|l| l.broken.take()) {
                break Err(e);
            }
            let next_due = self.host.borrow_mut().side(self.slot).held.front().map(|h| h.0);
            let room = reader.room();
            tokio::select! {
                cmd = self.cmds.recv() => match cmd {
                    None => break Ok(()),
                    Some(cmd) => if self.command(cmd) { break Err("closed by command or fault layer".to_string()); },
                },
                a = self.accepted.recv(), if !self.spec.dialer() => {
                    // The dialer came back on a new connection: the old one is dead to it.
                    let Some(a) = a else { continue };
                    self.close_conn();
                    match self.acceptor_handshake(a).await {
                        Ok(next) => {
                            c = next;
                            reader = StreamReader::new(self.spec.wire.clone(), self.recv_next);
                        }
                        Err(e) => break Err(format!("reconnection failed: {e}")),
                    }
                }
                _ = tokio::time::sleep_until(next_due.unwrap_or_else(Instant::now)), if next_due.is_some() => {
                    if let Err(e) = self.write_held(&c.writer).await { break Err(e); }
                }
                _ = wake.notified() => {}
                r = c.reader.read_some(&mut scratch, room) => match r {
                    Ok(_) => {
                        reader.push(&scratch);
                        scratch.clear();
                        if let Err(e) = self.take_items(&mut reader, &mut c.recv_mac) { break Err(e); }
                    }
                    Err(TransportError::Closed) => break Err("closed by peer".to_string()),
                    Err(e) => break Err(format!("read: {e}")),
                },
            }
        };
        self.close_conn();
        result
    }

    /// Writes the held bytes that are due, in order, waiting for room when the socket is full.
    async fn write_held(&mut self, writer: &Rc<SharedWriter>) -> Result<(), String> {
        loop {
            let bytes = {
                let mut h = self.host.borrow_mut();
                let side = h.side(self.slot);
                match side.held.front() {
                    Some((due, _)) if *due <= Instant::now() => side.held.pop_front().expect("a front").1,
                    _ => return Ok(()),
                }
            };
            writer.write_all(&bytes).await.map_err(|e| format!("write: {e}"))?;
        }
    }

    fn close_conn(&mut self) {
        self.host.borrow_mut().side(self.slot).drop_live();
    }

    /// Every whole item read so far: delivered in order, tags checked.
    fn take_items(&mut self, reader: &mut StreamReader, mac: &mut StreamMac) -> Result<(), String> {
        loop {
            let item = match reader.next(|raw| mac.update(raw)) {
                Ok(Some(item)) => item,
                Ok(None) => return Ok(()),
                Err(e) => {
                    // The stream cannot be trusted from here on: start over with a resync.
                    self.resync_needed = true;
                    return Err(format!("bad stream from player {}: {e}", self.spec.peer));
                }
            };
            match item {
                Item::Tag { k, tag } => {
                    if !mac.check(k, &tag, self.spec.wire.tag_len()) {
                        self.resync_needed = true;
                        self.host.borrow_mut().side(self.slot).stats.tampered += 1;
                        tracing::error!(peer = %self.spec.peer, k, "stream tag failed: the link was tampered with");
                        self.event(LinkEvent::Tampered { k });
                        return Err(format!("tag at k = {k} failed"));
                    }
                    self.host.borrow_mut().side(self.slot).stats.tags_verified += 1;
                }
                Item::End { .. } => {
                    self.peer_ended = true;
                    self.event(LinkEvent::Ended);
                }
                item => {
                    self.recv_next = reader.position();
                    let mut h = self.host.borrow_mut();
                    match &item {
                        Item::Data { .. } => h.side(self.slot).stats.frames_received += 1,
                        Item::State { kind: crate::net::wire::Control::Resync, .. } => self.resync_needed = false,
                        _ => {}
                    }
                    h.deliver(self.slot, item);
                }
            }
        }
    }
}
