//! The coordinator's loop state and its events: registrations, player messages, faults and
//! resets at their tick, the audit's verdicts (repairs, recoveries) and the end of the run.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use indicatif::ProgressBar;
use serde::Serialize;
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::intake::{forward, Inbound, Registered};
use super::record::{Entry, RecordWriter};
use super::recovery;
use super::roster::{Conn, Phase, Roster, HELD_MAX};
use super::telemetry::{Repair, Telemetry};
use super::watch::Heard;
use super::{CoordError, CoordinatorConfig};
use crate::core::id::PlayerId;
use crate::net::audit::{Checked, Outcome};
use crate::net::proto::{PeerInfo, Recovery, Refusal, ToCoordinator, ToPlayer, Welcome};
use crate::net::transport::TransportError;
use crate::net::{printable, timeouts};
use crate::player::StreamState;
use crate::scenario::faults::Fault;
use crate::scenario::Scenario;

/// run.json: where everything listens, for tests and operators.
#[derive(Debug, Serialize)]
struct RunInfo<'a> {
    coordinator: &'a str,
    coordinator_pid: u32,
    digest: String,
    players: Vec<PlayerInfo<'a>>,
}

#[derive(Debug, Serialize)]
struct PlayerInfo<'a> {
    id: PlayerId,
    pid: u32,
    listen: &'a str,
}

pub(super) enum Event {
    Msg(Inbound),
    Reg(Box<Registered>),
}

fn lost(id: PlayerId, tick: u64, e: impl std::fmt::Display) -> CoordError {
    CoordError::PlayerLost { id, tick, reason: e.to_string() }
}

/// The coordinator's loop state.
pub(super) struct Coord<'a> {
    pub(super) cfg: &'a CoordinatorConfig,
    pub(super) roster: Roster,
    pub(super) telemetry: Telemetry,
    ch: Channels,
    /// The tick the clock is at: released (real time) or reached by every player (lockstep).
    pub(super) next_tick: u64,
    /// Faults and resets are carried out at their tick, once: the next tick still to visit.
    pub(super) events_done_to: u64,
    pub(super) started: Instant,
    pub(super) bar: ProgressBar,
    pub(super) refused: Arc<AtomicU64>,
    /// Control bytes of state shares since the last welcome, charged to the next kill record.
    pub(super) share_bytes: u64,
    /// Streams lost everywhere and started again, by owner: every rejoin gets the same state.
    pub(super) restarted: HashMap<PlayerId, StreamState>,
    pub(super) heard: Heard,
    /// The append-only record of the run, and whether it is being replayed (a resumed
    /// coordinator): then nothing is recorded or sent, and the clock reads the entries' times.
    pub(super) record: Option<RecordWriter>,
    pub(super) replaying: bool,
    pub(super) replay_now: f64,
    /// Lockstep: the highest grant sent.
    pub(super) granted: u64,
    /// A stream was lost and started again: every player refreshes on saturation from now on.
    pub(super) refreshing: bool,
    /// Copies (holder, owner) with a repair ordered and no agreeing check since.
    repairing: Vec<(PlayerId, PlayerId)>,
    pub(super) achieved_period_s: Option<f64>,
    pub(super) timer: std::rc::Rc<crate::net::timer::Deadline>,
    pub(super) stalls: super::stall::StallWatch,
    /// Wall seconds this process's clock ran (its stalls are looked for only then).
    pub(super) clock_seconds: f64,
}

/// Where the coordinator's events come from.
pub(super) struct Channels {
    pub(super) inbox: mpsc::UnboundedReceiver<Inbound>,
    pub(super) in_tx: mpsc::UnboundedSender<Inbound>,
    pub(super) reg_rx: mpsc::Receiver<Registered>,
    /// The launcher asking the run to end (a child died, a signal came).
    pub(super) abort: Option<mpsc::UnboundedReceiver<String>>,
}

impl<'a> Coord<'a> {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        cfg: &'a CoordinatorConfig,
        roster: Roster,
        telemetry: Telemetry,
        ch: Channels,
        started: Instant,
        bar: ProgressBar,
        refused: Arc<AtomicU64>,
    ) -> Self {
        Self {
            cfg,
            roster,
            telemetry,
            ch,
            next_tick: 0,
            events_done_to: 0,
            started,
            bar,
            refused,
            repairing: Vec::new(),
            share_bytes: 0,
            restarted: HashMap::new(),
            heard: Heard::new(cfg.setup.scenario.graph.players()),
            record: None,
            replaying: false,
            replay_now: 0.0,
            granted: 0,
            refreshing: false,
            achieved_period_s: None,
            timer: std::rc::Rc::new(crate::net::timer::Deadline::new().expect("a timerfd (Linux)")),
            stalls: Default::default(),
            clock_seconds: 0.0,
        }
    }

    pub(super) fn sc(&self) -> &Scenario {
        &self.cfg.setup.scenario
    }

    pub(super) fn now_s(&self) -> f64 {
        if self.replaying {
            return self.replay_now;
        }
        self.started.elapsed().as_secs_f64()
    }

    pub(super) fn write_run_info(&self, path: &std::path::Path, own_addr: &str) -> Result<(), CoordError> {
        let players =
            self.roster.ids().map(|id| PlayerInfo { id, pid: self.roster.slot(id).pid, listen: &self.roster.slot(id).listen }).collect();
        let info = RunInfo { coordinator: own_addr, coordinator_pid: std::process::id(), digest: self.sc().digest(), players };
        std::fs::write(path, serde_json::to_string_pretty(&info).expect("run info serialises") + "\n")?;
        Ok(())
    }

    pub(super) fn welcome(&self, id: PlayerId, recovery: Option<Recovery>) -> Welcome {
        let peers = self
            .sc()
            .graph
            .neighbors(id.index())
            .iter()
            .map(|&(j, _)| {
                let j = PlayerId::from_index(j);
                PeerInfo { id: j, addr: self.roster.slot(j).listen.clone() }
            })
            .collect();
        Welcome {
            scenario: self.sc().text.clone(),
            source: self.sc().source.clone(),
            digest: self.sc().digest(),
            peers,
            params: self.cfg.params,
            recovery,
        }
    }

    pub(super) async fn send(&mut self, id: PlayerId, msg: &ToPlayer) -> Result<(), CoordError> {
        if self.replaying {
            return Ok(());
        }
        let tick = self.next_tick;
        let slot = self.roster.slot_mut(id);
        if let Phase::Rejoining(r) = &mut slot.phase {
            if !matches!(msg, ToPlayer::Welcome(_) | ToPlayer::Refused { .. } | ToPlayer::Resumed { .. }) {
                if r.held.len() < HELD_MAX {
                    r.held.push(msg.clone());
                }
                return Ok(());
            }
        }
        if let Some(w) = slot.conn.as_mut() {
            if let Err(e) = w.send(msg).await {
                if matches!(slot.phase, Phase::Dying) {
                    return Ok(());
                }
                return Err(lost(id, tick, e));
            }
        }
        Ok(())
    }

    pub(super) async fn broadcast(&mut self, msg: &ToPlayer) -> Result<(), CoordError> {
        for id in self.roster.ids().collect::<Vec<_>>() {
            if self.roster.is_live(id) {
                self.send(id, msg).await?;
            }
        }
        Ok(())
    }

    pub(super) fn attach(&mut self, r: Registered) {
        let conn = Conn { writer: r.writer, sealer: r.sealer };
        let gen = self.roster.attach(r.id, conn, r.reg.listen, r.reg.pid, r.reg.incarnation);
        tokio::spawn(forward(r.id, gen, r.reader, r.opener, self.ch.in_tx.clone()));
    }

    pub(super) async fn next_event(&mut self) -> Result<Event, CoordError> {
        let abort = async {
            match self.ch.abort.as_mut() {
                Some(rx) => rx.recv().await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            m = self.ch.inbox.recv() => m.map(Event::Msg).ok_or_else(|| CoordError::Timeout { what: "players".into() }),
            r = self.ch.reg_rx.recv() => r.map(|r| Event::Reg(Box::new(r))).ok_or_else(|| CoordError::Timeout { what: "registrations".into() }),
            Some(why) = abort => Err(CoordError::Aborted(why)),
        }
    }

    pub(super) fn show(&self, k: u64) {
        if self.bar.is_hidden() {
            return;
        }
        if let Some((error, bps)) = self.telemetry.progress(k, &self.cfg.setup.sampling()) {
            self.bar.set_message(format!("error {error:.3e}, {bps:.1} bit/s on the wire (all links)"));
        }
        self.bar.set_position(k + 1);
    }

    /// First registration of every player, Welcome, and Ready from all.
    pub(super) async fn register_all(&mut self) -> Result<(), CoordError> {
        let players = self.sc().graph.players();
        let mut nonces: Vec<Option<()>> = vec![None; players];
        let deadline = Instant::now() + timeouts::REGISTRATIONS;
        while nonces.iter().any(Option::is_none) {
            let missing =
                || nonces.iter().enumerate().filter(|s| s.1.is_none()).map(|s| (s.0 + 1).to_string()).collect::<Vec<_>>().join(", ");
            let r = tokio::time::timeout_at(deadline, self.ch.reg_rx.recv())
                .await
                .map_err(|_| CoordError::Timeout { what: format!("players {} to register", missing()) })?;
            let Some(mut r) = r else { break };
            if nonces[r.id.index()].is_some() {
                self.refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(id = %r.id, "second registration for the same id refused");
                let _ = r.writer.send_sealed(&mut r.sealer, &ToPlayer::Refused { code: Refusal::Registered }).await;
                continue;
            }
            tracing::info!(id = %r.id, listen = %printable(&r.reg.listen, 64), pid = r.reg.pid, "player registered");
            nonces[r.id.index()] = Some(());
            self.attach(r);
        }
        for id in self.roster.ids().collect::<Vec<_>>() {
            let w = self.welcome(id, None);
            self.send(id, &ToPlayer::Welcome(Box::new(w))).await?;
            self.roster.slot_mut(id).phase = Phase::Welcomed;
        }
        let deadline = Instant::now() + timeouts::LINKS_UP;
        while !self.roster.all_live() {
            let ev = tokio::time::timeout_at(deadline, self.next_event()).await.map_err(|_| {
                let missing: Vec<String> = self.roster.not_live().iter().map(|i| i.to_string()).collect();
                CoordError::Timeout { what: format!("the links of players {} to come up", missing.join(", ")) }
            })??;
            self.handle(ev).await?;
        }
        Ok(())
    }

    pub(super) async fn handle(&mut self, ev: Event) -> Result<(), CoordError> {
        match ev {
            Event::Reg(r) => self.reregistered(*r).await,
            Event::Msg((id, gen, m)) => {
                if gen != self.roster.slot(id).gen {
                    return Ok(());
                }
                match m {
                    Err(e) => self.connection_closed(id, e),
                    Ok(m) => {
                        self.heard.from(id, Instant::now());
                        self.message(id, m).await
                    }
                }
            }
        }
    }

    /// A player's connection closed: expected after a kill; otherwise it is down until it comes
    /// back (a restart, or the same process re-registering) within --wait-bound.
    fn connection_closed(&mut self, id: PlayerId, e: TransportError) -> Result<(), CoordError> {
        if self.telemetry.finals[id.index()].is_some() {
            return Ok(());
        }
        let (tick, bound) = (self.next_tick, self.cfg.wait_bound);
        let slot = self.roster.slot_mut(id);
        if matches!(slot.phase, Phase::Dying) {
            tracing::info!(%id, "killed player connection closed, as expected");
        } else {
            tracing::warn!(%id, tick, ?bound, "player connection closed unexpectedly ({e}): waiting for it to come back");
            slot.due_back = Some((Instant::now() + bound, format!("player {id}'s connection closed unexpectedly at tick {tick} ({e})")));
        }
        slot.phase = Phase::Down;
        slot.conn = None;
        self.roster.holder_gone(id);
        Ok(())
    }

    async fn message(&mut self, id: PlayerId, m: ToCoordinator) -> Result<(), CoordError> {
        match m {
            ToCoordinator::Batch(b) => self.batch(id, b).await?,
            ToCoordinator::Ready { .. } => {
                if let Phase::Welcomed = self.roster.slot(id).phase {
                    self.roster.slot_mut(id).phase = Phase::Live;
                    self.roster.slot_mut(id).due_back = None;
                    self.rejoined(id)?;
                    self.advance_rejoins().await?;
                }
            }
            ToCoordinator::StateShare { stream, state } => self.state_share(id, stream, state).await?,
            ToCoordinator::Restarted { checkpoint } => self.checkpoint_used(id, checkpoint)?,
            ToCoordinator::Final(f) => self
                .telemetry
                .final_report(id, *f)
                .map_err(|reason| CoordError::PlayerFailed { id, reason: format!("bad final report: {reason}") })?,
            ToCoordinator::Failed { reason } => return Err(CoordError::PlayerFailed { id, reason: printable(&reason, 300) }),
            ToCoordinator::Alive { seq, done, mut waiting_on } => {
                // Only its neighbours can hold it up; anything else is not worth a log line.
                let g = &self.sc().graph;
                waiting_on.retain(|j| g.neighbors(id.index()).iter().any(|&(k, _)| k == j.index()));
                waiting_on.truncate(g.degree(id.index()));
                self.heard.alive(id, seq, done, waiting_on)
            }
            ToCoordinator::CopyReset { owner, from } => self.telemetry.auditor.forget_copies(id, owner, from),
            ToCoordinator::Register { .. } => tracing::warn!(%id, "registration on an open connection ignored"),
        }
        Ok(())
    }

    /// A batch from `id`'s process: once (a batch sent again after a restart is known by its
    /// number), into the record, then into the telemetry and the audit.
    pub(super) async fn batch(&mut self, id: PlayerId, b: Box<crate::net::proto::Batch>) -> Result<(), CoordError> {
        let slot = self.roster.slot_mut(id);
        if b.seq != 0 && b.seq <= slot.batches_seen {
            return Ok(());
        }
        slot.batches_seen = slot.batches_seen.max(b.seq);
        let incarnation = slot.incarnation;
        let t = self.now_s();
        if let Some(r) = self.record.as_mut().filter(|_| !self.replaying) {
            r.batch(id, incarnation, t, &b)?;
        }
        let checks = self.telemetry.batch(id, *b);
        self.checked(checks).await
    }

    /// A restarted player is back: its kills (with any coalesced into them) are over.
    pub(super) fn rejoined(&mut self, id: PlayerId) -> Result<(), CoordError> {
        let tick = self.next_tick;
        self.rejoined_at(id, tick)
    }

    /// The same at a given tick (a record being replayed says which).
    pub(super) fn rejoined_at(&mut self, id: PlayerId, tick: u64) -> Result<(), CoordError> {
        let now = self.now_s();
        self.log(&Entry::Rejoined { id, t: now, tick })?;
        let pairs = self.recovery_pairs(&[id]);
        for r in self.telemetry.faults.iter_mut().filter(|r| r.ongoing() && matches!(r.fault, Fault::Kill { player, .. } if player == id)) {
            r.end(tick, now, pairs.clone());
        }
        Ok(())
    }

    /// Into the record, unless this is the record being replayed. A decision goes to the kernel
    /// before the coordinator acts on it (write-ahead): one killed right after a Welcome still
    /// knows the process it welcomed, and where that process listens.
    pub(super) fn log(&mut self, e: &Entry) -> Result<(), CoordError> {
        match self.record.as_mut().filter(|_| !self.replaying) {
            Some(r) => {
                r.append(e)?;
                Ok(r.flush()?)
            }
            None => Ok(()),
        }
    }

    /// The copies touching `players`, each with the position its owner's stream is at now.
    pub(super) fn recovery_pairs(&self, players: &[PlayerId]) -> Vec<(PlayerId, PlayerId, u64)> {
        let g = &self.sc().graph;
        recovery::touching(g, players).into_iter().map(|(h, o)| (h, o, self.telemetry.done[o.index()])).collect()
    }

    /// The audit's resolved checks: order a repair for a diverged copy, follow recoveries.
    async fn checked(&mut self, checks: Vec<Checked>) -> Result<(), CoordError> {
        let now = self.now_s();
        for c in checks {
            let pair = (c.holder, c.owner);
            match c.outcome {
                Outcome::Agreed => self.repairing.retain(|p| *p != pair),
                Outcome::Diverged if !self.repairing.contains(&pair) => {
                    tracing::warn!(holder = %c.holder, owner = %c.owner, next_k = c.next_k, "copy diverged from its owner: ordering a repair");
                    self.repairing.push(pair);
                    self.telemetry.repairs.push(Repair { tick: c.tick, holder: c.holder, owner: c.owner });
                    self.send(c.owner, &ToPlayer::Repair { peer: c.holder }).await?;
                }
                Outcome::Diverged => {}
            }
            let g = &self.cfg.setup.scenario.graph;
            for i in 0..self.telemetry.faults.len() {
                let pairs = recovery::touching(g, &self.telemetry.faults[i].fault.players(g.players()));
                let overhead = self.telemetry.overhead_on(g, &pairs);
                self.telemetry.faults[i].checked(&c, now, overhead);
            }
        }
        Ok(())
    }
}
