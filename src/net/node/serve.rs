//! The player's shell around its [`NodeCore`], on one thread: the link tasks and the control
//! reader call into it (it is their [`Host`]); it carries out what the core asks at once: items
//! onto the links' sockets, telemetry onto the control connection, all non-blocking. Only what
//! must wait (a full socket) goes to a task.

use std::collections::HashSet;
use std::path::PathBuf;
use std::rc::Rc;
use std::time::Duration;

use tokio::sync::{mpsc, Notify};
use tokio::time::Instant;

use super::control::{self, CtlLink};
use super::machine::{NodeCore, Output};
use super::register::RegArgs;
use crate::core::id::PlayerId;
use crate::net::checkpoint::{self, Checkpoint};
use crate::net::link::{Host, LinkCmd, LinkEvent, SendSide};
use crate::net::proto::{ClockMode, Continuing, ToCoordinator, ToPlayer};
use crate::net::wire::Item;
use crate::player::PlayerError;

pub(super) struct Shell {
    pub(super) id: PlayerId,
    pub(super) core: NodeCore,
    pub(super) sides: Vec<SendSide>,
    pub(super) links: Vec<mpsc::UnboundedSender<LinkCmd>>,
    pub(super) ctl: CtlLink,
    /// A write to the control connection failed inside a callback: the writer task, which can
    /// reconnect, takes it from here.
    pub(super) ctl_error: Option<String>,
    /// How long to wait for a coordinator after the connection dropped, and how to register.
    pub(super) grace: Duration,
    pub(super) reg_args: Rc<RegArgs>,
    checkpoint: Option<PathBuf>,
    /// The run's scenario digest, which every checkpoint names.
    digest: String,
    /// Links that came up at least once.
    pub(super) up: HashSet<usize>,
    /// A fatal error inside a callback, for the main task to return.
    pub(super) fatal: Option<String>,
    /// The final report is made: the links only serve the neighbours from here on.
    pub(super) closed: bool,
    /// Wakes the main task: links up, finished, fatal.
    pub(super) news: Rc<Notify>,
}

impl Shell {
    pub(super) fn new(core: NodeCore, sides: Vec<SendSide>, ctl: CtlLink, grace: Duration, reg_args: Rc<RegArgs>, digest: String) -> Self {
        Self {
            id: reg_args.id,
            core,
            sides,
            links: Vec::new(),
            ctl,
            ctl_error: None,
            grace,
            checkpoint: reg_args.checkpoint.clone(),
            digest,
            reg_args,
            up: HashSet::new(),
            fatal: None,
            closed: false,
            news: Rc::new(Notify::new()),
        }
    }

    /// Where this player stands, to register again as a continuing player.
    pub(super) fn continuing(&self) -> Continuing {
        control::continuing(&self.core, &self.ctl)
    }

    fn fail(&mut self, e: PlayerError) {
        tracing::error!("{e}");
        self.fatal.get_or_insert(e.to_string());
        self.news.notify_one();
    }

    pub(super) fn control(&mut self, msg: ToPlayer) {
        match &msg {
            ToPlayer::Abort { reason } => {
                self.fatal.get_or_insert(format!("the coordinator aborted the run: {}", crate::net::printable(reason, 300)));
                self.news.notify_one();
                return;
            }
            ToPlayer::Ack { through } => return self.ctl.ack(*through),
            ToPlayer::Finish { .. } => self.ctl.finishing = true,
            _ => {}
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
                    self.report(msg);
                }
            }
        }
    }

    fn slot(&self, peer: PlayerId) -> Option<usize> {
        self.core.peers().iter().position(|&p| p == peer)
    }

    /// A message to the coordinator; a failed write is handed to the writer task.
    pub(super) fn report(&mut self, msg: ToCoordinator) {
        if let Err(e) = self.ctl.report(msg) {
            self.ctl_error.get_or_insert(e);
            self.ctl.wake.notify_one();
        }
    }

    /// Handshake, replay and control bytes per link so far.
    fn overhead(&self) -> Vec<u64> {
        self.sides.iter().map(|s| s.stats.handshake_bytes + s.stats.replay_bytes + s.stats.control_bytes.total()).collect()
    }

    fn checkpoint(&self) {
        if let Some(dir) = &self.checkpoint {
            let p = self.core.player();
            let c = Checkpoint { id: self.id, x: p.state().to_vec(), time: p.time(), own: p.own_state() };
            checkpoint::store(dir, &c, &self.digest);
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
        // Only a neighbour catching up on our end reconnects now; what it sends again was
        // applied before its own end, and nothing applied now would be in the final report.
        if self.closed {
            tracing::debug!(%peer, "item after the final report ignored");
            return;
        }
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
            // Only a LinkCore's; these links deliver and dial themselves.
            LinkEvent::Item(_) | LinkEvent::Dial { .. } | LinkEvent::Close { .. } | LinkEvent::PeerRestarted => {}
        }
    }

    fn need(&self) -> u64 {
        match self.core.clock() {
            ClockMode::Lockstep => self.core.next_tick(),
            ClockMode::Realtime => u64::MAX,
        }
    }

    fn peer_restarted(&mut self, slot: usize) -> u64 {
        let peer = self.core.peers()[slot];
        self.core.peer_restarted(peer)
    }
}
