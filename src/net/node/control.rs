//! A player's control connection, which may come and go while the player keeps its state: the
//! sealed writer and its backlog, the batches no coordinator has acknowledged yet (sent again
//! to a coordinator that restarted), and the tasks that read, write and reconnect.
//!
//! When the connection drops before the run's Finish, the player keeps running (lockstep stops
//! at its grant, real time waits for ticks) and registers again, as a continuing player, with
//! whatever coordinator answers at the same address within its grace time.

use std::collections::VecDeque;
use std::rc::Rc;
use std::time::Duration;

use tokio::sync::Notify;
use tokio::time::Instant;

use super::register::{self, Reply};
use super::reports::Reports;
use super::{NodeError, Shared};
use crate::net::proto::{Continuing, Opener, Sealer, ToCoordinator, ToPlayer};
use crate::net::transport::{Reader, SharedWriter};

pub(super) struct CtlLink {
    out: Option<(Rc<SharedWriter>, Sealer)>,
    /// Bumped at every (re)connection, so a task of an old connection cannot end the new one.
    pub(super) gen: u32,
    /// Control bytes the socket did not take yet; `busy` while the writer task drains them.
    backlog: VecDeque<u8>,
    pub(super) busy: bool,
    pub(super) wake: Rc<Notify>,
    /// Batches numbered and kept until acknowledged.
    reports: Reports,
    /// The run's Finish came: a lost connection now is the end, not something to wait out.
    pub(super) finishing: bool,
    /// Written on earlier connections (the telemetry bytes of the final report).
    bytes_before: u64,
}

impl CtlLink {
    pub(super) fn new(writer: SharedWriter, sealer: Sealer) -> Self {
        Self {
            out: Some((Rc::new(writer), sealer)),
            gen: 0,
            backlog: VecDeque::new(),
            busy: false,
            wake: Rc::new(Notify::new()),
            reports: Reports::connected(),
            finishing: false,
            bytes_before: 0,
        }
    }

    pub(super) fn connected(&self) -> bool {
        self.out.is_some()
    }

    /// Sends `msg` now, or queues its bytes behind what the socket has not taken. A batch is
    /// numbered and kept until acknowledged; without a connection it only waits.
    pub(super) fn report(&mut self, msg: ToCoordinator) -> Result<(), String> {
        match self.reports.report(msg) {
            Some(msg) => self.write(&msg),
            None => Ok(()),
        }
    }

    /// Seals `msg` and writes what the socket takes now; the rest waits for the writer task,
    /// behind anything already waiting.
    fn write(&mut self, msg: &ToCoordinator) -> Result<(), String> {
        let Some((w, sealer)) = self.out.as_mut() else { return Ok(()) };
        let bytes = sealer.seal(msg);
        if self.backlog.is_empty() && !self.busy {
            match w.try_raw(&bytes) {
                Ok(n) if n == bytes.len() => return Ok(()),
                Ok(n) => self.backlog.extend(&bytes[n..]),
                Err(e) => return Err(format!("control connection: {e}")),
            }
        } else {
            self.backlog.extend(&bytes);
        }
        self.wake.notify_one();
        Ok(())
    }

    /// The coordinator has batches up to `through` on disk.
    pub(super) fn ack(&mut self, through: u64) {
        self.reports.ack(through);
    }

    /// The connection is gone: nothing more goes to it, and what it did not take is dropped
    /// (a half-written message must not start the next connection).
    pub(super) fn lost(&mut self) {
        if let Some((w, _)) = self.out.take() {
            self.bytes_before += w.bytes_written();
        }
        self.reports.lost();
        self.backlog.clear();
        self.busy = false;
    }

    /// A new connection: batches after `have` go again, in order.
    pub(super) fn reconnected(&mut self, writer: SharedWriter, sealer: Sealer, have: u64) -> Result<(), String> {
        self.out = Some((Rc::new(writer), sealer));
        self.gen += 1;
        let again = self.reports.reconnected(have);
        tracing::info!(have, again = again.len(), "control connection back: sending the unacknowledged batches again");
        for msg in again {
            self.write(&msg)?;
        }
        Ok(())
    }

    pub(super) fn acked(&self) -> u64 {
        self.reports.acked()
    }

    /// The bytes waiting, for the writer task (which marks itself busy meanwhile).
    pub(super) fn take_backlog(&mut self) -> Option<(Vec<u8>, Rc<SharedWriter>, u32)> {
        let w = match &self.out {
            Some((w, _)) if !self.backlog.is_empty() => w.clone(),
            _ => {
                self.busy = false;
                return None;
            }
        };
        self.busy = true;
        Some((self.backlog.drain(..).collect(), w, self.gen))
    }

    pub(super) fn pending(&self) -> bool {
        self.busy || !self.backlog.is_empty()
    }

    pub(super) fn bytes(&self) -> u64 {
        self.bytes_before + self.out.as_ref().map_or(0, |(w, _)| w.bytes_written())
    }
}

/// Reads the coordinator's messages into the core until the connection of generation `gen`
/// ends.
pub(super) async fn reader(shell: Shared, mut r: Reader, mut o: Opener, gen: u32) {
    loop {
        match r.recv_sealed::<ToPlayer>(&mut o).await {
            Ok(m) => shell.borrow_mut().control(m),
            Err(e) => return lost(&shell, gen, format!("control connection: {e}")),
        }
    }
}

/// Writes the control bytes the socket did not take at once, in order.
pub(super) async fn writer(shell: Shared) {
    let wake = shell.borrow().ctl.wake.clone();
    loop {
        wake.notified().await;
        let failed = shell.borrow_mut().ctl_error.take();
        if let Some(why) = failed {
            let gen = shell.borrow().ctl.gen;
            lost(&shell, gen, why);
            continue;
        }
        loop {
            let Some((bytes, w, gen)) = shell.borrow_mut().ctl.take_backlog() else { break };
            if let Err(e) = w.write_all(&bytes).await {
                lost(&shell, gen, format!("control connection: {e}"));
                break;
            }
        }
    }
}

/// The connection of generation `gen` is gone: after the Finish (or with no grace) that ends
/// the player; before it, the player registers again.
pub(super) fn lost(shell: &Shared, gen: u32, why: String) {
    let mut s = shell.borrow_mut();
    if gen != s.ctl.gen || !s.ctl.connected() {
        return;
    }
    s.ctl.lost();
    if s.ctl.finishing || s.grace.is_zero() {
        s.fatal.get_or_insert(why);
        s.news.notify_one();
        return;
    }
    tracing::warn!(grace = ?s.grace, "{why}: keeping the state and waiting for a coordinator at the same address");
    drop(s);
    tokio::task::spawn_local(reconnect(shell.clone()));
}

/// Registers again as a continuing player, within the grace time.
async fn reconnect(shell: Shared) {
    let (args, grace) = {
        let s = shell.borrow();
        (s.reg_args.clone(), s.grace)
    };
    let deadline = Instant::now() + grace;
    let outcome = loop {
        let continuing = shell.borrow().continuing();
        let left = deadline.saturating_duration_since(Instant::now());
        match register::register(&args, Some(continuing), left).await {
            Ok(reg) => break Ok(reg),
            Err(e @ NodeError::Refused { .. }) => break Err(e.to_string()),
            Err(e) if Instant::now() + Duration::from_millis(100) < deadline => {
                tracing::debug!("no coordinator yet: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            Err(e) => break Err(format!("no coordinator came back within the grace time {grace:?}: {e}")),
        }
    };
    let mut s = shell.borrow_mut();
    let reg = match outcome {
        Ok(r) => r,
        Err(e) => {
            s.fatal.get_or_insert(e);
            s.news.notify_one();
            return;
        }
    };
    let Reply::Resumed { have } = reg.reply else {
        s.fatal.get_or_insert("the coordinator welcomed this continuing player as a new one".into());
        s.news.notify_one();
        return;
    };
    if let Err(e) = s.ctl.reconnected(reg.writer.shared(), reg.sealer, have) {
        s.fatal.get_or_insert(e);
        s.news.notify_one();
        return;
    }
    let gen = s.ctl.gen;
    tracing::info!(have, "registered again with the coordinator");
    drop(s);
    tokio::task::spawn_local(reader(shell.clone(), reg.reader, reg.opener, gen));
}

/// Where this player stands, for a registration as a continuing player.
pub(super) fn continuing(core: &super::NodeCore, ctl: &CtlLink) -> Continuing {
    Continuing { done: core.done(), grant: core.grant(), own_next_k: core.player().own_next_k(), acked: ctl.acked() }
}

/// Waits (bounded) until the coordinator hangs up the current control connection, whichever
/// registration opened it.
pub(super) async fn hung_up(shell: &Shared, limit: Duration) {
    let deadline = Instant::now() + limit;
    while shell.borrow().ctl.connected() && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// Waits (bounded) until every control byte went out.
pub(super) async fn drained(shell: &Shared, limit: Duration) -> Result<(), String> {
    let deadline = Instant::now() + limit;
    while shell.borrow().ctl.pending() {
        if Instant::now() > deadline {
            return Err("the final report did not go out".into());
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    Ok(())
}
