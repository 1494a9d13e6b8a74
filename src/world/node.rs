//! A player process in the world: before its Welcome, the registration the process shell
//! does (the world stands in for the challenge, which authenticates nothing here); after it,
//! the production sans-IO [`Node`] (its `NodeCore` and one `LinkCore` per edge), fed exactly
//! what the process shell would feed it.

use std::collections::VecDeque;
use std::sync::Arc;

use tokio::time::Instant;

use crate::core::id::PlayerId;
use crate::net::checkpoint::{self, Found};
use crate::net::link::ConnId;
use crate::net::node::{build_player, Input, Node, NodeOutput, NodeSetup};
use crate::net::proto::{self, Continuing, Registration, ToPlayer};

/// What the process asks of the world.
#[derive(Debug)]
pub(super) enum ProcOut {
    /// Open a control connection to the coordinator and register on it.
    Register(Box<Registration>),
    Node(NodeOutput),
    /// The process ended before it had a node (refused, or a bad Welcome).
    Exit(String),
}

/// Inputs the port holds for a process whose node has not started.
const EARLY_MAX: usize = 4096;

pub(super) struct Process {
    id: PlayerId,
    listen: String,
    incarnation: u64,
    secret: Arc<[u8]>,
    checkpoints: bool,
    found: Option<Found>,
    /// The control connection the current registration went on.
    pub(super) ctl: Option<ConnId>,
    pub(super) node: Option<Node>,
    out: VecDeque<ProcOut>,
    /// What the port received before the node ran (the kernel's backlog): fed to it first.
    early: Vec<Input>,
}

impl Process {
    /// A fresh process: it registers at once (with what its checkpoint holds, if it has one).
    pub(super) fn start(id: PlayerId, incarnation: u64, checkpoint: Option<&[u8]>, digest: &str, checkpoints: bool) -> Self {
        let found = checkpoint.map_or(Found::Absent, |b| checkpoint::found(b, id, digest));
        let mut p = Self {
            id,
            listen: format!("player-{id}.{incarnation}"),
            incarnation,
            secret: Arc::from(super::players::SECRET),
            checkpoints,
            found: Some(found),
            ctl: None,
            node: None,
            out: VecDeque::new(),
            early: Vec::new(),
        };
        p.register(None);
        p
    }

    /// Every process logs into one stream here: its lines name it, as a process's own log would.
    fn span(&self) -> tracing::Span {
        tracing::info_span!("player", id = %self.id, inc = self.incarnation)
    }

    pub(super) fn listen(&self) -> &str {
        &self.listen
    }

    fn register(&mut self, continuing: Option<Continuing>) {
        let checkpoint = if continuing.is_none() { self.found.as_ref().and_then(Found::own).cloned() } else { None };
        let reg = Registration {
            version: proto::PROTOCOL_VERSION,
            id: self.id,
            listen: self.listen.clone(),
            pid: 10_000 + self.id.number(),
            nonce: [0; 32],
            incarnation: self.incarnation,
            checkpoint,
            continuing,
        };
        self.out.push_back(ProcOut::Register(Box::new(reg)));
    }

    pub(super) fn pop(&mut self) -> Option<ProcOut> {
        let _player = self.span().entered();
        if let Some(o) = self.out.pop_front() {
            return Some(o);
        }
        self.node.as_mut()?.poll().map(ProcOut::Node)
    }

    pub(super) fn poll_timeout(&self) -> Option<Instant> {
        self.node.as_ref()?.poll_timeout()
    }

    /// One input to the node, then `Idle`: the world carries every output out at once.
    pub(super) fn feed(&mut self, input: Input, now: Instant) {
        let _player = self.span().entered();
        match self.node.as_mut() {
            Some(n) => n.handle(input, now),
            // The port is bound from the start: connections wait in its backlog, bounded as
            // the kernel's is.
            None if matches!(input, Input::Accepted { .. } | Input::Received { .. } | Input::Closed { .. })
                && self.early.len() < EARLY_MAX =>
            {
                self.early.push(input)
            }
            None => {}
        }
    }

    pub(super) fn idle(&mut self, now: Instant) {
        let _player = self.span().entered();
        if let Some(n) = self.node.as_mut() {
            n.handle(Input::Idle, now);
        }
    }

    /// A message on the control connection.
    pub(super) fn control(&mut self, msg: ToPlayer, now: Instant) {
        match (msg, self.node.is_some()) {
            (ToPlayer::Welcome(w), false) => self.welcome(*w, now),
            (ToPlayer::Refused { code }, false) => self.out.push_back(ProcOut::Exit(format!("coordinator refused registration: {code}"))),
            (ToPlayer::Resumed { have }, true) => self.feed(Input::Registered { have }, now),
            (ToPlayer::Refused { code }, true) => {
                self.feed(Input::RegisterFailed { why: format!("coordinator refused registration: {code}"), refused: true }, now)
            }
            (msg, true) => self.feed(Input::Control(msg), now),
            (_, false) => {}
        }
    }

    fn welcome(&mut self, w: crate::net::proto::Welcome, now: Instant) {
        let _player = self.span().entered();
        let found = self.found.take().unwrap_or(Found::Absent);
        let built = match build_player(self.id, &w, found) {
            Ok(b) => b,
            Err(e) => return self.out.push_back(ProcOut::Exit(e.to_string())),
        };
        let mut seed = [0u8; 32];
        seed[..8].copy_from_slice(&self.incarnation.to_le_bytes());
        seed[8..16].copy_from_slice(&u64::from(self.id.number()).to_le_bytes());
        let setup = NodeSetup {
            player: built.player,
            starts: built.starts.into_iter().collect(),
            welcome: w,
            secret: self.secret.clone(),
            grace: crate::net::timeouts::COORDINATOR_GRACE,
            checkpoint: self.checkpoints,
            restarted: built.checkpoint,
            seed,
            channels: built.channels,
            shaping: built.shaping,
            drain_allowance: built.drain_allowance,
        };
        match Node::new(setup, now) {
            Ok(mut n) => {
                for input in std::mem::take(&mut self.early) {
                    n.handle(input, now);
                }
                self.node = Some(n);
            }
            Err(e) => self.out.push_back(ProcOut::Exit(e.to_string())),
        }
    }

    /// The control connection closed.
    pub(super) fn control_lost(&mut self, conn: ConnId, now: Instant) {
        if self.ctl != Some(conn) {
            return;
        }
        self.ctl = None;
        match self.node.is_some() {
            true => self.feed(Input::ControlLost { why: "control connection closed".into() }, now),
            // Not welcomed yet: the process registers again when a coordinator listens.
            false => self.register(None),
        }
    }

    /// The node asked to register again (its coordinator went away).
    pub(super) fn register_again(&mut self, continuing: Continuing) {
        self.register(Some(continuing));
    }

    /// No coordinator listens: the registration failed (the node retries within its grace).
    pub(super) fn register_failed(&mut self, now: Instant) {
        if self.node.is_some() {
            self.feed(Input::RegisterFailed { why: "no coordinator listens".into(), refused: false }, now);
        }
    }

    /// A coordinator listens again: a process never welcomed, with no registration under way,
    /// registers (a welcomed node retries on its own).
    pub(super) fn coordinator_back(&mut self) {
        if self.node.is_none() && self.ctl.is_none() {
            self.register(None);
        }
    }

    pub(super) fn is_control(&self, conn: ConnId) -> bool {
        self.ctl == Some(conn)
    }
}
