//! The player's shell around its [`NodeCore`], on one thread: the link tasks and the control
//! reader call into it (it is their [`Host`]); it carries out what the core asks at once: items
//! onto the links' sockets, telemetry onto the control connection, all non-blocking. Only what
//! must wait (a full socket) goes to a task.

use std::collections::{HashSet, VecDeque};
use std::path::PathBuf;
use std::rc::Rc;

use tokio::sync::{mpsc, Notify};
use tokio::time::Instant;

use super::machine::{NodeCore, Output};
use super::register;
use crate::core::id::PlayerId;
use crate::net::link::{Host, LinkCmd, LinkEvent, SendSide};
use crate::net::proto::{self, Checkpoint, ClockMode, ToCoordinator, ToPlayer};
use crate::net::transport::SharedWriter;
use crate::net::wire::Item;
use crate::player::PlayerError;

pub(super) struct Shell {
    pub(super) id: PlayerId,
    pub(super) core: NodeCore,
    pub(super) sides: Vec<SendSide>,
    pub(super) links: Vec<mpsc::UnboundedSender<LinkCmd>>,
    ctl: Rc<SharedWriter>,
    /// Control bytes the socket did not take yet; `ctl_busy` while the writer task drains them.
    ctl_backlog: VecDeque<u8>,
    pub(super) ctl_busy: bool,
    pub(super) ctl_wake: Rc<Notify>,
    checkpoint: Option<PathBuf>,
    /// Links that came up at least once.
    pub(super) up: HashSet<usize>,
    /// A fatal error inside a callback, for the main task to return.
    pub(super) fatal: Option<String>,
    /// Wakes the main task: links up, finished, fatal.
    pub(super) news: Rc<Notify>,
}

impl Shell {
    pub(super) fn new(id: PlayerId, core: NodeCore, sides: Vec<SendSide>, ctl: Rc<SharedWriter>, checkpoint: Option<PathBuf>) -> Self {
        Self {
            id,
            core,
            sides,
            links: Vec::new(),
            ctl,
            ctl_backlog: VecDeque::new(),
            ctl_busy: false,
            ctl_wake: Rc::new(Notify::new()),
            checkpoint,
            up: HashSet::new(),
            fatal: None,
            news: Rc::new(Notify::new()),
        }
    }

    fn fail(&mut self, e: PlayerError) {
        tracing::error!("{e}");
        self.fatal.get_or_insert(e.to_string());
        self.news.notify_one();
    }

    pub(super) fn control(&mut self, msg: ToPlayer) {
        if let ToPlayer::Abort { reason } = &msg {
            self.fatal.get_or_insert(format!("the coordinator aborted the run: {}", crate::net::printable(reason, 300)));
            self.news.notify_one();
            return;
        }
        let now = Instant::now();
        let r = self.core.control(msg, now);
        self.after(r, now);
    }

    pub(super) fn wake(&mut self) {
        let now = Instant::now();
        let r = self.core.wake(now);
        self.after(r, now);
    }

    /// Carries out what the core asked; `now` is when the event came. The core is told it is idle
    /// at the time its work was done, which only real time reads (overruns).
    fn after(&mut self, r: Result<(), PlayerError>, now: Instant) {
        if let Err(e) = r {
            self.fail(e);
        }
        self.flush();
        self.core.idle(if self.realtime() { Instant::now() } else { now });
        if self.core.finished() {
            self.news.notify_one();
        }
    }

    /// Carries out everything the core asked for, without waiting.
    fn flush(&mut self) {
        while let Some(o) = self.core.pop() {
            match o {
                Output::Send { to: None, item } => {
                    for side in &mut self.sides {
                        side.send(item.clone());
                    }
                }
                Output::Send { to: Some(peer), item } => {
                    if let Some(i) = self.slot(peer) {
                        self.sides[i].send(item);
                    }
                }
                Output::Link { peer, cmd } => {
                    if let Some(i) = self.slot(peer) {
                        let _ = self.links[i].send(cmd);
                    }
                }
                Output::EndLinks => self.sides.iter_mut().for_each(SendSide::end),
                Output::Ticked => self.checkpoint(),
                Output::Report(mut msg) => {
                    if let ToCoordinator::Batch(b) = &mut msg {
                        b.overhead_bytes = self.overhead();
                    }
                    self.report(&msg);
                }
            }
        }
    }

    fn slot(&self, peer: PlayerId) -> Option<usize> {
        self.core.peers().iter().position(|&p| p == peer)
    }

    /// A control message: written now, or queued behind what the socket has not taken.
    pub(super) fn report(&mut self, msg: &ToCoordinator) {
        let bytes = proto::encode(msg);
        if self.ctl_backlog.is_empty() && !self.ctl_busy {
            match self.ctl.try_raw(&bytes) {
                Ok(n) if n == bytes.len() => return,
                Ok(n) => self.ctl_backlog.extend(&bytes[n..]),
                Err(e) => {
                    self.fatal.get_or_insert(format!("control connection: {e}"));
                    self.news.notify_one();
                    return;
                }
            }
        } else {
            self.ctl_backlog.extend(&bytes);
        }
        self.ctl_wake.notify_one();
    }

    /// The control bytes waiting, for the writer task (which marks itself busy meanwhile).
    pub(super) fn take_backlog(&mut self) -> Option<(Vec<u8>, Rc<SharedWriter>)> {
        if self.ctl_backlog.is_empty() {
            self.ctl_busy = false;
            return None;
        }
        self.ctl_busy = true;
        Some((self.ctl_backlog.drain(..).collect(), self.ctl.clone()))
    }

    /// Control bytes not yet on the socket.
    pub(super) fn ctl_pending(&self) -> bool {
        self.ctl_busy || !self.ctl_backlog.is_empty()
    }

    pub(super) fn ctl_bytes(&self) -> u64 {
        self.ctl.bytes_written()
    }

    /// Handshake, replay and control bytes per link so far.
    fn overhead(&self) -> Vec<u64> {
        self.sides.iter().map(|s| s.stats.handshake_bytes + s.stats.replay_bytes + s.stats.control_bytes.total()).collect()
    }

    fn checkpoint(&self) {
        if let Some(dir) = &self.checkpoint {
            let p = self.core.player();
            let c = Checkpoint { id: self.id, x: p.state().to_vec(), time: p.time(), own: p.own_state() };
            register::write_checkpoint(dir, &c);
        }
    }

    pub(super) fn realtime(&self) -> bool {
        self.core.clock() == ClockMode::Realtime
    }
}

impl Host for Shell {
    fn side(&mut self, slot: usize) -> &mut SendSide {
        &mut self.sides[slot]
    }

    fn deliver(&mut self, slot: usize, item: Item) {
        let (peer, now) = (self.core.peers()[slot], Instant::now());
        let r = self.core.item(peer, item, now);
        self.after(r, now);
    }

    fn event(&mut self, slot: usize, ev: LinkEvent) {
        let peer = self.core.peers()[slot];
        match ev {
            LinkEvent::Ended => {
                let now = Instant::now();
                let r = self.core.ended(peer, now);
                self.after(r, now);
            }
            LinkEvent::Up => {
                tracing::info!(%peer, "link up");
                self.up.insert(slot);
                self.news.notify_one();
            }
            LinkEvent::Down { reason } => tracing::warn!(%peer, %reason, "link down"),
            LinkEvent::Tampered { k } => tracing::error!(%peer, k, "tampered stream: link dropped, the copy will be resynchronised"),
        }
    }

    fn need(&self) -> u64 {
        match self.core.clock() {
            ClockMode::Lockstep => self.core.next_tick(),
            ClockMode::Realtime => u64::MAX,
        }
    }
}
