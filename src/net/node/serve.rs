//! The player's shell around its sans-IO [`Node`], on one thread: it owns every socket (the
//! port, each link connection, the control connection), the clock and the one timer, and its
//! loop only waits for a socket event or the node's `poll_timeout()`, feeds the node, and
//! carries out what it asked.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::rc::Rc;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use super::process::{Input, Node, NodeOutput};
use super::register::{RegArgs, Registered, Reply};
use super::sockets::{self, Event, Events, Sink, SinkId};
use super::NodeError;
use crate::core::id::PlayerId;
use crate::net::checkpoint;
use crate::net::link::ConnId;
use crate::net::proto::ClockMode;
use crate::net::proto::{Opener, Sealer, ToCoordinator};
use crate::net::timeouts;
use crate::net::timer::Deadline;
use crate::net::transport::{Listener, Reader, TcpCounters, Writer};

struct Conn {
    sink: Sink,
    reader: JoinHandle<()>,
    /// The link it belongs to, once the node said.
    peer: Option<PlayerId>,
}

struct Control {
    sink: Sink,
    sealer: Sealer,
    reader: JoinHandle<()>,
}

pub(super) struct Shell {
    id: PlayerId,
    node: Node,
    conns: BTreeMap<ConnId, Conn>,
    next_conn: u64,
    ctl: Option<Control>,
    /// Bumped at every control connection, so a task of an old one cannot end the new one.
    gen: u32,
    /// Control bytes written on earlier connections, and TCP_INFO of closed link connections.
    ctl_bytes_before: u64,
    tcp_before: BTreeMap<PlayerId, TcpCounters>,
    events: mpsc::Receiver<Event>,
    tx: Events,
    acceptor: JoinHandle<()>,
    reg_args: Rc<RegArgs>,
    checkpoint: Option<PathBuf>,
    digest: String,
    /// Real time: the timerfd the player's ticks wake on (tokio's wheel has 1 ms steps), and
    /// the deadline it is armed for.
    precise: Option<(Deadline, Option<Instant>)>,
}

impl Drop for Shell {
    fn drop(&mut self) {
        self.acceptor.abort();
        self.conns.values().for_each(|c| c.reader.abort());
        if let Some(c) = &self.ctl {
            c.reader.abort();
        }
    }
}

impl Shell {
    /// Around `node`, with the first registration's control connection and the player's port.
    pub(super) fn new(
        node: Node,
        (reader, writer, sealer, opener): (Reader, Writer, Sealer, Opener),
        listener: Listener,
        reg_args: Rc<RegArgs>,
        digest: String,
    ) -> Self {
        let (tx, events) = mpsc::channel(sockets::EVENTS_QUEUED);
        let acceptor = sockets::accept(listener, tx.clone());
        let reader = sockets::read_control(0, reader, opener, tx.clone());
        let ctl = Some(Control { sink: Sink::new(writer), sealer, reader });
        let precise = (node.clock() == ClockMode::Realtime).then(Deadline::new).and_then(|d| match d {
            Ok(d) => Some((d, None)),
            Err(e) => {
                tracing::warn!("no timerfd ({e}): real-time ticks wake on tokio's 1 ms timer");
                None
            }
        });
        Self {
            id: reg_args.id,
            node,
            conns: BTreeMap::new(),
            next_conn: 0,
            ctl,
            gen: 0,
            ctl_bytes_before: 0,
            tcp_before: BTreeMap::new(),
            events,
            tx,
            acceptor,
            checkpoint: reg_args.checkpoint.clone(),
            reg_args,
            digest,
            precise,
        }
    }

    /// Runs the player to its end.
    pub(super) async fn run(mut self) -> Result<(), NodeError> {
        loop {
            if let Some(end) = self.carry_out() {
                return self.finish(end).await;
            }
            self.node.handle(Input::Idle, Instant::now());
            if let Some(end) = self.carry_out() {
                return self.finish(end).await;
            }
            // The one timer: the node says when it next needs the time (select! builds the
            // sleep even when its branch is off, hence a stand-in deadline).
            let wake = self.node.poll_timeout();
            let until = wake.unwrap_or_else(|| Instant::now() + timeouts::HANG_UP);
            let precise = match (&mut self.precise, wake) {
                (Some((timer, armed)), Some(w)) => {
                    if *armed != Some(w) && timer.arm(w).is_ok() {
                        *armed = Some(w);
                    }
                    (*armed == Some(w)).then_some(&*timer)
                }
                _ => None,
            };
            let (input, fired) = tokio::select! {
                ev = self.events.recv() => (ev.map(Ok), false),
                _ = tokio::time::sleep_until(until), if wake.is_some() && precise.is_none() => (Some(Err(())), false),
                _ = async { precise.expect("on").expired().await }, if precise.is_some() => (Some(Err(())), true),
            };
            if fired {
                // Its expiry is read: the same deadline again needs the timer armed again.
                self.precise.as_mut().expect("fired").1 = None;
            }
            let input = match input {
                Some(Ok(ev)) => self.event(ev),
                Some(Err(())) => {
                    self.take_arrived().await;
                    Some(Input::Timeout)
                }
                None => None,
            };
            if let Some(input) = input {
                self.node.handle(input, Instant::now());
            }
        }
    }

    /// A tick is due: what reached the sockets before it goes in first. The wake-up raced the
    /// reader tasks, and a frame in the kernel on time is not late (yield_now lets the runtime
    /// poll its sockets before this task runs again).
    /// At most what is queued once the runtime looked: a flood cannot hold the tick back.
    async fn take_arrived(&mut self) {
        tokio::task::yield_now().await;
        for _ in 0..self.events.len() {
            let Ok(ev) = self.events.try_recv() else { break };
            if let Some(input) = self.event(ev) {
                self.node.handle(input, Instant::now());
            }
        }
    }

    /// The node ended: a good end waits (bounded) for the control bytes to go out.
    async fn finish(&mut self, end: Result<(), NodeError>) -> Result<(), NodeError> {
        end?;
        let deadline = Instant::now() + timeouts::HANG_UP;
        while self.ctl.as_ref().is_some_and(|c| c.sink.pending()) {
            if Instant::now() > deadline {
                return Err(NodeError::Setup { id: self.id, msg: "the final report did not go out".into() });
            }
            tokio::time::sleep(std::time::Duration::from_millis(2)).await;
        }
        tracing::info!(id = %self.id, "finished");
        Ok(())
    }

    /// Carries out everything the node asked for, without waiting; its end if it ended.
    fn carry_out(&mut self) -> Option<Result<(), NodeError>> {
        while let Some(o) = self.node.poll() {
            match o {
                NodeOutput::Transmit(t) => self.write(t.conn, &t.bytes),
                NodeOutput::Dial { peer, addr } => sockets::dial(peer, addr, self.tx.clone()),
                NodeOutput::Close { conn } => self.close(conn),
                NodeOutput::ToCoordinator(msg) => self.tell_coordinator(msg),
                NodeOutput::Register { continuing, within } => {
                    sockets::register(self.reg_args.clone(), continuing, within, self.tx.clone())
                }
                NodeOutput::Checkpoint(c) => {
                    if let Some(dir) = &self.checkpoint {
                        checkpoint::store(dir, &c, &self.digest);
                    }
                }
                NodeOutput::End(r) => return Some(r),
            }
        }
        None
    }

    fn open(&mut self, r: Reader, w: Writer) -> ConnId {
        self.next_conn += 1;
        let conn = ConnId(self.next_conn);
        let reader = sockets::read_conn(conn, r, self.tx.clone());
        self.conns.insert(conn, Conn { sink: Sink::new(w), reader, peer: None });
        conn
    }

    fn write(&mut self, conn: ConnId, bytes: &[u8]) {
        let Some(c) = self.conns.get_mut(&conn) else { return };
        if c.peer.is_none() {
            c.peer = self.node.conn_peer(conn);
        }
        if let Err(why) = c.sink.write(bytes, SinkId::Conn(conn), &self.tx) {
            tracing::debug!(%conn, "{why}");
            self.close(conn);
            self.node.handle(Input::Closed { conn }, Instant::now());
        }
    }

    /// Forgets a connection: what its writer holds still goes out, then the socket closes.
    fn close(&mut self, conn: ConnId) {
        let Some(c) = self.conns.remove(&conn) else { return };
        c.reader.abort();
        if let (Some(peer), Some(t)) = (c.peer, c.sink.w.tcp_counters()) {
            let sum = self.tcp_before.entry(peer).or_default();
            sum.bytes_sent += t.bytes_sent;
            sum.segs_out += t.segs_out;
        }
    }

    /// TCP_INFO of every connection of `peer`'s link so far.
    fn tcp(&self, peer: PlayerId) -> TcpCounters {
        let live = self.conns.values().filter(|c| c.peer == Some(peer)).filter_map(|c| c.sink.w.tcp_counters());
        live.fold(self.tcp_before.get(&peer).copied().unwrap_or_default(), |a, t| TcpCounters {
            bytes_sent: a.bytes_sent + t.bytes_sent,
            segs_out: a.segs_out + t.segs_out,
        })
    }

    fn tell_coordinator(&mut self, mut msg: ToCoordinator) {
        if let ToCoordinator::Final(r) = &mut msg {
            // What only the OS knows.
            r.peak_rss_kb = crate::net::peak_rss_kb();
            r.telemetry_bytes = self.ctl_bytes_before + self.ctl.as_ref().map_or(0, |c| c.sink.w.bytes_written());
            for l in &mut r.links {
                let t = self.tcp(l.peer);
                l.stats.tcp_bytes_sent = t.bytes_sent;
                l.stats.tcp_segs_out = t.segs_out;
            }
        }
        let Some(c) = &mut self.ctl else { return };
        let bytes = c.sealer.seal(&msg);
        if let Err(why) = c.sink.write(&bytes, SinkId::Control(self.gen), &self.tx) {
            self.control_lost(self.gen, format!("control connection: {why}"));
        }
    }

    /// The control connection of generation `gen` is gone (a stale one's news is ignored).
    fn control_lost(&mut self, gen: u32, why: String) {
        if gen != self.gen {
            return;
        }
        let Some(c) = self.ctl.take() else { return };
        c.reader.abort();
        self.ctl_bytes_before += c.sink.w.bytes_written();
        self.node.handle(Input::ControlLost { why }, Instant::now());
    }

    /// A socket event, as the node's input (None: nothing for the node).
    fn event(&mut self, ev: Event) -> Option<Input> {
        match ev {
            Event::Accepted(r, w) => Some(Input::Accepted { conn: self.open(r, w) }),
            Event::Dialed { peer, result: Ok((r, w)) } => Some(Input::Dialed { peer, conn: self.open(r, w) }),
            Event::Dialed { peer, result: Err(why) } => Some(Input::DialFailed { peer, why }),
            Event::Read { conn, bytes } => self.conns.contains_key(&conn).then_some(Input::Received { conn, bytes }),
            Event::Gone { conn } | Event::WriteFailed { id: SinkId::Conn(conn), .. } => {
                let open = self.conns.contains_key(&conn);
                self.close(conn);
                open.then_some(Input::Closed { conn })
            }
            Event::WriteFailed { id: SinkId::Control(gen), why } | Event::ControlLost { gen, why } => {
                self.control_lost(gen, why);
                None
            }
            Event::Control { gen, msg } => (gen == self.gen && self.ctl.is_some()).then_some(Input::Control(msg)),
            Event::Registered(r) => Some(self.registered(*r)),
        }
    }

    fn registered(&mut self, r: Result<Registered, NodeError>) -> Input {
        match r {
            Ok(Registered { reply: Reply::Resumed { have }, reader, writer, sealer, opener, .. }) => {
                self.gen += 1;
                let reader = sockets::read_control(self.gen, reader, opener, self.tx.clone());
                self.ctl = Some(Control { sink: Sink::new(writer), sealer, reader });
                tracing::info!(have, "registered again with the coordinator");
                Input::Registered { have }
            }
            Ok(_) => Input::RegisterFailed { why: "the coordinator welcomed this continuing player as a new one".into(), refused: true },
            Err(e @ NodeError::Refused { .. }) => Input::RegisterFailed { why: e.to_string(), refused: true },
            Err(e) => Input::RegisterFailed { why: e.to_string(), refused: false },
        }
    }
}
