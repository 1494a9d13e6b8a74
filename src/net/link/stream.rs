//! A link's connected phase: catch the peer up (replay or resync), then stream items both ways,
//! with a tag every `tag_every` positions and a check of every tag that comes in.

use std::sync::Arc;

use tokio::time::Instant;

use super::outbox::Plan;
use super::{Conn, Link, LinkCmd, LinkEvent};
use crate::net::proto::auth::StreamMac;
use crate::net::proto::{LinkSession, Resume};
use crate::net::transport::{Reader, TransportError, Writer};
use crate::net::wire::{Control, Item, StreamReader};

/// The tag state of one connection, each direction.
pub(super) struct Tags {
    send: StreamMac,
    recv: StreamMac,
    /// The position of the last tag sent.
    last: u64,
    /// Bytes sent since it.
    pending: bool,
}

impl Link {
    fn tags_for(&self, session: &LinkSession, position: u64) -> Tags {
        let (mine, theirs) = if self.spec.dialer() {
            (session.keys.dialer_tags, session.keys.acceptor_tags)
        } else {
            (session.keys.acceptor_tags, session.keys.dialer_tags)
        };
        Tags { send: StreamMac::new(mine), recv: StreamMac::new(theirs), last: position, pending: false }
    }

    /// After a successful handshake: catch the peer up from where it said it stands.
    pub(super) async fn established(&mut self, reader: Reader, writer: Writer, session: LinkSession, peer: Resume) -> Result<Conn, String> {
        let handshake = writer.bytes_written();
        {
            let mut r = self.stats();
            r.connections += 1;
            r.handshake_bytes += handshake;
        }
        let tags = self.tags_for(&session, peer.next_k);
        let mut c = Conn { reader, writer, base: self.tcp_total, tags };
        match self.outbox.plan(&peer)? {
            Plan::Nothing => {}
            Plan::Replay(from) => {
                let items: Vec<Arc<[u8]>> = self.outbox.replay_from(from).map(|i| i.bytes.clone()).collect();
                let (n, bytes) = (items.len() as u64, items.iter().map(|b| b.len() as u64).sum::<u64>());
                for b in &items {
                    self.write(&mut c, b).await?;
                }
                let mut r = self.stats();
                r.frames_replayed += n;
                r.replay_bytes += bytes;
            }
            Plan::Resync(states) => {
                let mut at = peer.next_k;
                for s in states {
                    let bytes: Arc<[u8]> = self.spec.wire.encode_state(at, Control::Resync, &s).into();
                    at = s.next_k;
                    self.write(&mut c, &bytes).await?;
                    let mut r = self.stats();
                    r.controls_sent.resync += 1;
                    r.control_bytes.resync += bytes.len() as u64;
                }
            }
        }
        let at = self.outbox.produced();
        self.tag_if_due(&mut c, at, true).await?;
        let _ = self.events.send(LinkEvent::Up { peer: self.spec.peer });
        Ok(c)
    }

    /// Writes bytes now, in order, feeding the tag.
    async fn write(&mut self, c: &mut Conn, bytes: &[u8]) -> Result<(), String> {
        c.tags.send.update(bytes);
        c.tags.pending = true;
        c.writer.raw(bytes).await.map_err(|e| format!("write: {e}"))
    }

    /// A tag when `tag_every` positions passed since the last one (or, with `force`, when any
    /// byte did).
    async fn tag_if_due(&mut self, c: &mut Conn, position: u64, force: bool) -> Result<(), String> {
        let every = self.spec.tag_every;
        let due = c.tags.pending && (position >= c.tags.last + every.max(1) || force);
        if every == 0 || self.spec.wire.tag_len() == 0 || !due {
            return Ok(());
        }
        let tag = c.tags.send.tag(position, self.spec.wire.tag_len());
        let bytes: Arc<[u8]> = self.spec.wire.encode_tag(position, &tag).into();
        c.tags.last = position;
        c.tags.pending = false;
        self.emit(c, bytes.clone()).await?;
        let mut r = self.stats();
        r.controls_sent.tag += 1;
        r.control_bytes.tag += bytes.len() as u64;
        Ok(())
    }

    /// Sends bytes, or holds them while a delay fault lasts (in order: nothing overtakes a held item).
    async fn emit(&mut self, c: &mut Conn, bytes: Arc<[u8]>) -> Result<(), String> {
        let now = Instant::now();
        match self.delay {
            Some((hold, until)) if now < until => self.held.push_back((now + hold, bytes)),
            _ if !self.held.is_empty() => self.held.push_back((now, bytes)),
            _ => c.writer.raw(&bytes).await.map_err(|e| format!("write: {e}"))?,
        }
        Ok(())
    }

    /// Streams until the run ends (Ok) or the connection breaks (Err with the reason).
    pub(super) async fn stream(&mut self, mut c: Conn) -> Result<(), String> {
        let mut reader = StreamReader::new(self.spec.wire.clone(), self.recv_next);
        let mut scratch = Vec::with_capacity(4096);
        // Bytes held by a delay belong to the old connection; replay covers them.
        self.held.clear();
        let result = loop {
            let next_due = self.held.front().map(|h| h.0);
            let room = reader.room();
            tokio::select! {
                cmd = self.cmds.recv() => match cmd {
                    None => break Ok(()),
                    Some(LinkCmd::Send(item)) => {
                        let (bytes, after, data) = (item.bytes.clone(), item.state.next_k, matches!(item.kind, super::OutKind::Data { .. }));
                        self.queue(item);
                        c.tags.send.update(&bytes);
                        c.tags.pending = true;
                        if data {
                            self.stats().wire_frame_bytes += bytes.len() as u64;
                        }
                        if let Err(e) = self.emit(&mut c, bytes).await { break Err(e); }
                        if let Err(e) = self.tag_if_due(&mut c, after, false).await { break Err(e); }
                    }
                    Some(LinkCmd::Finish) => {
                        self.finishing = true;
                        if let Err(e) = self.end(&mut c).await { break Err(e); }
                    }
                    Some(other) => if self.command(other) { break Err("closed by command or fault layer".to_string()); },
                },
                a = self.accepted.recv(), if !self.spec.dialer() => {
                    // The dialer came back on a new connection: the old one is dead to it.
                    let Some(a) = a else { continue };
                    self.fold_tcp(&c);
                    self.held.clear();
                    match self.acceptor_handshake(a).await {
                        Ok(next) => {
                            c = next;
                            reader = StreamReader::new(self.spec.wire.clone(), self.recv_next);
                        }
                        Err(e) => break Err(format!("reconnection failed: {e}")),
                    }
                }
                _ = tokio::time::sleep_until(next_due.unwrap_or_else(Instant::now)), if next_due.is_some() => {
                    let (_, bytes) = self.held.pop_front().expect("a held item is due");
                    if let Err(e) = c.writer.raw(&bytes).await { break Err(format!("write: {e}")); }
                }
                r = c.reader.read_some(&mut scratch, room) => match r {
                    Ok(_) => {
                        reader.push(&scratch);
                        scratch.clear();
                        if let Err(e) = self.take_items(&mut reader, &mut c.tags) { break Err(e); }
                    }
                    Err(TransportError::Closed) => break Err("closed by peer".to_string()),
                    Err(e) => break Err(format!("read: {e}")),
                },
            }
        };
        self.fold_tcp(&c);
        c.writer.shutdown().await;
        result
    }

    /// The last tag and the end of the stream.
    async fn end(&mut self, c: &mut Conn) -> Result<(), String> {
        let at = self.outbox.produced();
        self.tag_if_due(c, at, true).await?;
        let bytes: Arc<[u8]> = self.spec.wire.encode_end(at).into();
        self.emit(c, bytes.clone()).await?;
        let mut r = self.stats();
        r.controls_sent.end += 1;
        r.control_bytes.end += bytes.len() as u64;
        Ok(())
    }

    /// Every whole item read so far: delivered in order, tags checked.
    fn take_items(&mut self, reader: &mut StreamReader, tags: &mut Tags) -> Result<(), String> {
        loop {
            let item = match reader.next(|raw| tags.recv.update(raw)) {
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
                    if tags.recv.tag(k, self.spec.wire.tag_len()) != tag {
                        self.resync_needed = true;
                        self.stats().tampered += 1;
                        tracing::error!(peer = %self.spec.peer, k, "stream tag failed: the link was tampered with");
                        let _ = self.events.send(LinkEvent::Tampered { peer: self.spec.peer, k });
                        return Err(format!("tag at k = {k} failed"));
                    }
                    self.stats().tags_verified += 1;
                }
                Item::End { .. } => {
                    let _ = self.events.send(LinkEvent::Ended { peer: self.spec.peer });
                }
                item => {
                    self.recv_next = reader.position();
                    self.deliver(item);
                }
            }
        }
    }

    fn fold_tcp(&mut self, c: &Conn) {
        if let Some(t) = c.writer.tcp_counters() {
            self.tcp_total =
                crate::net::transport::TcpCounters { bytes_sent: c.base.bytes_sent + t.bytes_sent, segs_out: c.base.segs_out + t.segs_out };
        }
    }
}
