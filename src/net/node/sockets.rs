//! The shell's sockets: the tasks that read them, accept on the port, dial, and wait for room
//! when a socket is full. Each reports to the shell's loop as an [`Event`]; none calls into the
//! node. A write goes straight onto the socket when nothing waits ahead of it.

use std::cell::Cell;
use std::rc::Rc;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;

use super::register::{self, RegArgs, Registered};
use super::NodeError;
use crate::core::id::PlayerId;
use crate::net::link::ConnId;
use crate::net::proto::{Continuing, Opener, ToPlayer};
use crate::net::timeouts;
use crate::net::transport::{self, Gate, Incoming, Listener, Reader, SharedWriter, Writer, READ_CHUNK};

/// Which socket a writer task writes.
#[derive(Debug, Clone, Copy)]
pub(super) enum SinkId {
    Conn(ConnId),
    /// The control connection of this generation.
    Control(u32),
}

/// What the sockets tell the shell's loop.
pub(super) enum Event {
    Accepted(Reader, Writer),
    Dialed {
        peer: PlayerId,
        result: Result<(Reader, Writer), String>,
    },
    Read {
        conn: ConnId,
        bytes: Vec<u8>,
    },
    /// The peer hung up, or a read failed.
    Gone {
        conn: ConnId,
    },
    WriteFailed {
        id: SinkId,
        why: String,
    },
    Control {
        gen: u32,
        msg: ToPlayer,
    },
    ControlLost {
        gen: u32,
        why: String,
    },
    Registered(Box<Result<Registered, NodeError>>),
}

/// Events waiting for the shell's loop, at most. The readers wait when it lags, so what a peer
/// floods the port with stays in the kernel's buffers, not ours.
pub(super) const EVENTS_QUEUED: usize = 256;

pub(super) type Events = mpsc::Sender<Event>;

/// A socket's write half: bytes go straight out while nothing waits; what the socket did not
/// take goes, in order, to a task that waits for room.
pub(super) struct Sink {
    pub(super) w: Rc<SharedWriter>,
    queued: Rc<Cell<usize>>,
    tx: Option<mpsc::UnboundedSender<Vec<u8>>>,
}

impl Sink {
    pub(super) fn new(w: Writer) -> Self {
        Self { w: Rc::new(w.shared()), queued: Rc::new(Cell::new(0)), tx: None }
    }

    pub(super) fn write(&mut self, bytes: &[u8], id: SinkId, events: &Events) -> Result<(), String> {
        let mut rest = bytes;
        if self.queued.get() == 0 {
            let n = self.w.try_raw(bytes).map_err(|e| format!("write: {e}"))?;
            if n == bytes.len() {
                return Ok(());
            }
            rest = &bytes[n..];
        }
        let (w, queued, events) = (self.w.clone(), self.queued.clone(), events.clone());
        let tx = self.tx.get_or_insert_with(|| {
            let (tx, rx) = mpsc::unbounded_channel();
            tokio::task::spawn_local(write_queued(w, queued, rx, id, events));
            tx
        });
        self.queued.set(self.queued.get() + rest.len());
        tx.send(rest.to_vec()).map_err(|_| "write: the socket's writer is gone".to_string())
    }

    /// Bytes still waiting for room.
    pub(super) fn pending(&self) -> bool {
        self.queued.get() > 0
    }
}

async fn write_queued(w: Rc<SharedWriter>, queued: Rc<Cell<usize>>, mut rx: mpsc::UnboundedReceiver<Vec<u8>>, id: SinkId, events: Events) {
    while let Some(b) = rx.recv().await {
        if let Err(e) = w.write_all(&b).await {
            let _ = events.send(Event::WriteFailed { id, why: format!("write: {e}") }).await;
            return;
        }
        queued.set(queued.get().saturating_sub(b.len()));
    }
}

/// Reads a link connection until it ends.
pub(super) fn read_conn(conn: ConnId, mut r: Reader, events: Events) -> JoinHandle<()> {
    tokio::task::spawn_local(async move {
        loop {
            let mut bytes = Vec::new();
            if r.read_some(&mut bytes, READ_CHUNK).await.is_err() {
                let _ = events.send(Event::Gone { conn }).await;
                return;
            }
            if events.send(Event::Read { conn, bytes }).await.is_err() {
                return;
            }
        }
    })
}

/// Reads the coordinator's messages until the connection of generation `gen` ends.
pub(super) fn read_control(gen: u32, mut r: Reader, mut o: Opener, events: Events) -> JoinHandle<()> {
    tokio::task::spawn_local(async move {
        loop {
            match r.recv_sealed::<ToPlayer>(&mut o).await {
                Ok(msg) => {
                    if events.send(Event::Control { gen, msg }).await.is_err() {
                        return;
                    }
                }
                Err(e) => {
                    let _ = events.send(Event::ControlLost { gen, why: format!("control connection: {e}") }).await;
                    return;
                }
            }
        }
    })
}

/// Accepts on the player's port. Every connection is admitted here: the node's port counts
/// the ones that have not authenticated and refuses past its slots.
pub(super) fn accept(listener: Listener, events: Events) -> JoinHandle<()> {
    tokio::task::spawn_local(async move {
        let gate = Gate::new(1);
        loop {
            match listener.next(&gate).await {
                Incoming::Admitted { reader, writer, pass, .. } => {
                    drop(pass);
                    if events.send(Event::Accepted(reader, writer)).await.is_err() {
                        return;
                    }
                }
                Incoming::Busy { .. } => {}
            }
        }
    })
}

/// Dials a neighbour, for at most a handshake's bound.
pub(super) fn dial(peer: PlayerId, addr: String, events: Events) {
    tokio::task::spawn_local(async move {
        let result = match tokio::time::timeout(timeouts::HANDSHAKE, transport::connect(&addr)).await {
            Ok(Ok(rw)) => Ok(rw),
            Ok(Err(e)) => Err(e.to_string()),
            Err(_) => Err(format!("no connection within {:?}", timeouts::HANDSHAKE)),
        };
        let _ = events.send(Event::Dialed { peer, result }).await;
    });
}

/// Registers again as a continuing player.
pub(super) fn register(args: Rc<RegArgs>, continuing: Continuing, within: std::time::Duration, events: Events) {
    tokio::task::spawn_local(async move {
        let r = register::register(&args, Some(continuing), within).await;
        let _ = events.send(Event::Registered(Box::new(r))).await;
    });
}
