//! The coordinator's loop state and its events: registrations, player messages, faults and
//! resets at their tick, the audit's verdicts (repairs, recoveries) and the end of the run.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use indicatif::ProgressBar;
use serde::Serialize;
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::faults::{self, Step};
use super::intake::{forward, Inbound, Registered};
use super::recovery::{self, FaultRecord};
use super::roster::{self, Phase, Refusal, Rejoin, Roster, Share};
use super::telemetry::{Repair, Telemetry};
use super::{CoordError, CoordinatorConfig, NetRun};
use crate::core::id::PlayerId;
use crate::net::audit::{Checked, Outcome};
use crate::net::proto::{self, Nonce, PeerInfo, Recovery, ToCoordinator, ToPlayer, Welcome};
use crate::net::timeouts;
use crate::net::transport::TransportError;
use crate::scenario::faults::{Fault, Target};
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
    Reg(Registered),
}

fn lost(id: PlayerId, tick: u64, e: impl std::fmt::Display) -> CoordError {
    CoordError::PlayerLost { id, tick, reason: e.to_string() }
}

/// The coordinator's loop state.
pub(super) struct Coord<'a> {
    pub(super) cfg: &'a CoordinatorConfig,
    secret: Arc<[u8]>,
    pub(super) roster: Roster,
    pub(super) telemetry: Telemetry,
    inbox: mpsc::UnboundedReceiver<Inbound>,
    in_tx: mpsc::UnboundedSender<Inbound>,
    reg_rx: mpsc::Receiver<Registered>,
    /// The tick the clock is at: released (real time) or reached by every player (lockstep).
    pub(super) next_tick: u64,
    /// Faults and resets are carried out at their tick, once: the next tick still to visit.
    pub(super) events_done_to: u64,
    started: Instant,
    pub(super) bar: ProgressBar,
    refused: Arc<AtomicU64>,
    /// Copies (holder, owner) with a repair ordered and no agreeing check since.
    repairing: Vec<(PlayerId, PlayerId)>,
    pub(super) achieved_period_s: Option<f64>,
    pub(super) timer: std::rc::Rc<crate::net::timer::Deadline>,
}

impl<'a> Coord<'a> {
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        cfg: &'a CoordinatorConfig,
        secret: Arc<[u8]>,
        roster: Roster,
        telemetry: Telemetry,
        inbox: mpsc::UnboundedReceiver<Inbound>,
        in_tx: mpsc::UnboundedSender<Inbound>,
        reg_rx: mpsc::Receiver<Registered>,
        started: Instant,
        bar: ProgressBar,
        refused: Arc<AtomicU64>,
    ) -> Self {
        Self {
            cfg,
            secret,
            roster,
            telemetry,
            inbox,
            in_tx,
            reg_rx,
            next_tick: 0,
            events_done_to: 0,
            started,
            bar,
            refused,
            repairing: Vec::new(),
            achieved_period_s: None,
            timer: std::rc::Rc::new(crate::net::timer::Deadline::new().expect("a timerfd (Linux)")),
        }
    }

    pub(super) fn sc(&self) -> &Scenario {
        &self.cfg.setup.scenario
    }

    pub(super) fn now_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    pub(super) fn write_run_info(&self, path: &std::path::Path, own_addr: &str) -> Result<(), CoordError> {
        let players =
            self.roster.ids().map(|id| PlayerInfo { id, pid: self.roster.slot(id).pid, listen: &self.roster.slot(id).listen }).collect();
        let info = RunInfo { coordinator: own_addr, coordinator_pid: std::process::id(), digest: self.sc().digest(), players };
        std::fs::write(path, serde_json::to_string_pretty(&info).expect("run info serialises") + "\n")?;
        Ok(())
    }

    fn welcome(&self, id: PlayerId, nonce: &Nonce, recovery: Option<Recovery>) -> Welcome {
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
            mac: proto::mac(&self.secret, "welcome", &[nonce, &proto::id_bytes(id)]),
            scenario: self.sc().text.clone(),
            source: self.sc().source.clone(),
            digest: self.sc().digest(),
            peers,
            params: self.cfg.params,
            recovery,
        }
    }

    pub(super) async fn send(&mut self, id: PlayerId, msg: &ToPlayer) -> Result<(), CoordError> {
        let tick = self.next_tick;
        let slot = self.roster.slot_mut(id);
        if let Some(w) = slot.writer.as_mut() {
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

    fn attach(&mut self, r: Registered) {
        let gen = self.roster.attach(r.id, r.writer, r.listen, r.pid);
        tokio::spawn(forward(r.id, gen, r.reader, self.in_tx.clone()));
    }

    pub(super) async fn next_event(&mut self) -> Result<Event, CoordError> {
        tokio::select! {
            m = self.inbox.recv() => m.map(Event::Msg).ok_or_else(|| CoordError::Timeout { what: "players".into() }),
            r = self.reg_rx.recv() => r.map(Event::Reg).ok_or_else(|| CoordError::Timeout { what: "registrations".into() }),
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
        let mut nonces: Vec<Option<Nonce>> = vec![None; players];
        let deadline = Instant::now() + timeouts::REGISTRATIONS;
        while nonces.iter().any(Option::is_none) {
            let missing =
                || nonces.iter().enumerate().filter(|s| s.1.is_none()).map(|s| (s.0 + 1).to_string()).collect::<Vec<_>>().join(", ");
            let r = tokio::time::timeout_at(deadline, self.reg_rx.recv())
                .await
                .map_err(|_| CoordError::Timeout { what: format!("players {} to register", missing()) })?;
            let Some(mut r) = r else { break };
            if nonces[r.id.index()].is_some() {
                self.refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(id = %r.id, "second registration for the same id refused");
                let _ = r.writer.send(&ToPlayer::Refused { reason: format!("player {} is already registered", r.id) }).await;
                continue;
            }
            tracing::info!(id = %r.id, listen = %r.listen, pid = r.pid, "player registered");
            nonces[r.id.index()] = Some(r.nonce);
            self.attach(r);
        }
        for (i, nonce) in nonces.iter().enumerate() {
            let id = PlayerId::from_index(i);
            let w = self.welcome(id, nonce.as_ref().expect("registered"), None);
            self.send(id, &ToPlayer::Welcome(Box::new(w))).await?;
            self.roster.slot_mut(id).phase = Phase::Welcomed;
        }
        let deadline = Instant::now() + timeouts::LINKS_UP;
        while !self.roster.all_live() {
            let ev = tokio::time::timeout_at(deadline, self.next_event())
                .await
                .map_err(|_| CoordError::Timeout { what: "every player's links to come up".into() })??;
            self.handle(ev).await?;
        }
        Ok(())
    }

    pub(super) async fn handle(&mut self, ev: Event) -> Result<(), CoordError> {
        match ev {
            Event::Reg(r) => self.reregistered(r).await,
            Event::Msg((id, gen, m)) => {
                if gen != self.roster.slot(id).gen {
                    return Ok(());
                }
                match m {
                    Err(e) => self.connection_closed(id, e),
                    Ok(m) => self.message(id, m).await,
                }
            }
        }
    }

    /// A killed player registers again: ask its live neighbours for its state.
    async fn reregistered(&mut self, mut r: Registered) -> Result<(), CoordError> {
        let asked = match self.roster.rejoin_holders(r.id, &self.sc().graph) {
            Ok(asked) => asked,
            Err(Refusal::NotDown) => {
                self.refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(id = %r.id, "registration for a player that is not down refused");
                let _ = r.writer.send(&ToPlayer::Refused { reason: format!("player {} is already registered", r.id) }).await;
                return Ok(());
            }
            Err(Refusal::NoHolder) => {
                return Err(CoordError::Fault {
                    kind: "kill",
                    target: Target::Player(r.id),
                    why: "no neighbour is alive to rebuild it from".into(),
                })
            }
        };
        tracing::info!(id = %r.id, pid = r.pid, "player re-registered after a kill");
        let (id, nonce, listen) = (r.id, r.nonce, r.listen.clone());
        self.attach(r);
        for &j in &asked {
            self.send(j, &ToPlayer::ShareState { of: id }).await?;
        }
        self.roster.slot_mut(id).phase = Phase::Rejoining(Rejoin { nonce, asked, shares: Vec::new(), listen });
        Ok(())
    }

    fn connection_closed(&mut self, id: PlayerId, e: TransportError) -> Result<(), CoordError> {
        let slot = self.roster.slot_mut(id);
        if matches!(slot.phase, Phase::Dying) {
            tracing::info!(%id, "killed player connection closed, as expected");
            slot.phase = Phase::Down;
            slot.writer = None;
            return Ok(());
        }
        Err(lost(id, self.next_tick, e))
    }

    async fn message(&mut self, id: PlayerId, m: ToCoordinator) -> Result<(), CoordError> {
        match m {
            ToCoordinator::Batch(b) => {
                let checks = self.telemetry.batch(id, *b);
                self.checked(checks).await?;
            }
            ToCoordinator::Ready { .. } => {
                if let Phase::Welcomed = self.roster.slot(id).phase {
                    self.roster.slot_mut(id).phase = Phase::Live;
                    self.rejoined(id);
                }
            }
            ToCoordinator::StateShare { of, copy, own } => self.share(id, of, copy, own).await?,
            ToCoordinator::Final(f) => self.telemetry.final_report(id, *f),
            ToCoordinator::Failed { reason } => return Err(CoordError::PlayerFailed { id, reason }),
            ToCoordinator::Register { .. } => tracing::warn!(%id, "registration on an open connection ignored"),
        }
        Ok(())
    }

    /// A restarted player is back: its kill is over.
    fn rejoined(&mut self, id: PlayerId) {
        let (now, tick) = (self.now_s(), self.next_tick);
        let pairs = self.recovery_pairs(&[id]);
        if let Some(r) = self.telemetry.kill_record(id) {
            r.end(tick, now, pairs);
        }
    }

    /// The copies touching `players`, each with the position its owner's stream is at now.
    fn recovery_pairs(&self, players: &[PlayerId]) -> Vec<(PlayerId, PlayerId, u64)> {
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
                let pairs = recovery::touching(g, &self.telemetry.faults[i].fault.players());
                let overhead = self.telemetry.overhead_on(g, &pairs);
                self.telemetry.faults[i].checked(&c, now, overhead);
            }
        }
        Ok(())
    }

    /// A neighbour's state for a rejoining player; once all asked have answered, welcome it.
    async fn share(&mut self, from: PlayerId, of: PlayerId, copy: proto::Resync, own: proto::Resync) -> Result<(), CoordError> {
        if of.index() >= self.sc().graph.players() {
            tracing::warn!(%from, %of, "state share for a player outside the run ignored");
            return Ok(());
        }
        let bytes = proto::encode(&ToCoordinator::StateShare { of, copy: copy.clone(), own: own.clone() }).len() as u64;
        let Some(rejoin) = self.roster.add_share(of, Share { from, copy, own }) else { return Ok(()) };
        let recovery = roster::recovery(&rejoin.shares, self.cfg.params.clock, self.next_tick, &self.cfg.setup.sampling());
        let recovery_bytes = recovery.as_ref().map_or(0, |r| proto::encode(r).len() as u64);
        let shares = rejoin.shares.len() as u64;
        if let Some(r) = self.telemetry.kill_record(of) {
            r.state_bytes += bytes * shares + recovery_bytes;
        }
        let w = self.welcome(of, &rejoin.nonce, recovery);
        self.send(of, &ToPlayer::Welcome(Box::new(w))).await?;
        for &(j, _) in self.sc().graph.neighbors(of.index()).to_vec().iter() {
            self.send(PlayerId::from_index(j), &ToPlayer::PeerMoved { peer: of, addr: rejoin.listen.clone() }).await?;
        }
        Ok(())
    }

    /// Faults and test resets scheduled at tick k, each once.
    pub(super) async fn tick_events(&mut self, k: u64) -> Result<(), CoordError> {
        while self.events_done_to <= k {
            let at = self.events_done_to;
            self.events_done_to += 1;
            self.start_faults(at).await?;
            for r in self.cfg.resets.iter().filter(|r| r.at == at).copied().collect::<Vec<_>>() {
                tracing::info!(player = %r.player, peer = %r.peer, at, "resetting link");
                self.send(r.player, &ToPlayer::ResetLink { peer: r.peer }).await?;
            }
        }
        Ok(())
    }

    async fn start_faults(&mut self, k: u64) -> Result<(), CoordError> {
        let due: Vec<_> = self.sc().faults.iter().filter(|f| f.at() == k).cloned().collect();
        for f in due {
            let start_s = self.now_s();
            tracing::info!(kind = f.name(), target = %f.target(), k, "fault starts");
            let player = f.players()[0];
            let neighbour = PlayerId::from_index(self.sc().graph.neighbors(player.index())[0].0);
            let listen = self.roster.slot(player).listen.clone();
            for step in faults::steps(&f, self.cfg.params.time_scale, &listen, neighbour, &self.sc().digest()) {
                match step {
                    Step::Dying(id) => self.roster.slot_mut(id).phase = Phase::Dying,
                    Step::Process(p) => {
                        if let Some(tx) = &self.cfg.proc_faults {
                            let _ = tx.send(p);
                        }
                    }
                    Step::Link { to, peer, fault } => self.send(to, &ToPlayer::LinkFault { peer, fault }).await?,
                }
            }
            let lasting = faults::wall(f.lasting(), self.cfg.params.time_scale).as_secs_f64();
            let end_s = if matches!(f, Fault::Kill { .. }) { f64::INFINITY } else { start_s + lasting };
            let pairs: Vec<_> = recovery::touching(&self.sc().graph, &f.players());
            let overhead = self.telemetry.overhead_on(&self.sc().graph, &pairs);
            self.telemetry.faults.push(FaultRecord::new(f, start_s, end_s, overhead));
        }
        Ok(())
    }

    /// Time-bound faults whose wall time is over end now.
    pub(super) fn end_faults(&mut self) {
        let (now, tick) = (self.now_s(), self.next_tick);
        for i in 0..self.telemetry.faults.len() {
            let r = &self.telemetry.faults[i];
            if r.ongoing() && now >= r.end_s {
                let pairs = self.recovery_pairs(&r.fault.players());
                self.telemetry.faults[i].end(tick, now, pairs);
            }
        }
    }

    pub(super) async fn finish(&mut self) -> Result<(), CoordError> {
        let deadline = Instant::now() + timeouts::FLOODS;
        while self.cfg.pending_floods.load(Ordering::SeqCst) > 0 {
            if Instant::now() > deadline {
                return Err(CoordError::Timeout { what: "garbage floods to finish".into() });
            }
            self.wait_until(Instant::now() + timeouts::POLL_FLOODS).await?;
        }
        if !self.roster.all_live() {
            return Err(CoordError::Timeout { what: "a restarted player to rejoin before the end".into() });
        }
        let ticks = self.cfg.setup.sampling().ticks;
        self.broadcast(&ToPlayer::Finish { ticks }).await?;
        let deadline = Instant::now() + timeouts::FINAL_REPORTS;
        while !self.telemetry.all_final() {
            let ev = tokio::time::timeout_at(deadline, self.next_event())
                .await
                .map_err(|_| CoordError::Timeout { what: "final reports".into() })??;
            self.handle(ev).await?;
        }
        for id in self.roster.ids().collect::<Vec<_>>() {
            self.roster.slot_mut(id).writer = None;
        }
        Ok(())
    }

    pub(super) fn into_run(mut self, startup_seconds: f64, tick_wall_seconds: f64, refused_registrations: u64) -> NetRun {
        let sampling = self.cfg.setup.sampling();
        let finals: Vec<_> = self.telemetry.finals.drain(..).map(|f| f.expect("all reported")).collect();
        self.telemetry.auditor.finish(&finals);
        let agreement = self.telemetry.auditor.report();
        let all_agreed = agreement.final_agreed == agreement.final_checks;
        let (now, g) = (self.now_s(), &self.cfg.setup.scenario.graph);
        for r in &mut self.telemetry.faults {
            let overhead = overhead_at_end(&finals, &recovery::touching(g, &r.fault.players()));
            r.at_end(all_agreed, sampling.ticks, now, overhead);
        }
        let record = self.telemetry.record(&sampling, self.cfg.params.telemetry_every, &finals, self.started.elapsed().as_secs_f64());
        let t = self.telemetry;
        NetRun {
            params: self.cfg.params,
            record,
            missing_samples: t.missing_samples(),
            finals,
            rows: t.rows,
            lateness_us: t.lateness_us,
            coordinator_lateness_us: t.coordinator_lateness_us,
            clock_floor_us: t.clock_floor_us,
            refused_registrations,
            startup_seconds,
            tick_wall_seconds,
            faults: t.faults.iter().map(FaultRecord::report).collect(),
            repairs: t.repairs,
            agreement,
            pids: self.roster.pids(),
            achieved_period_s: self.achieved_period_s,
        }
    }
}

/// Handshake, replay and control bytes on the links (holder side) of `pairs`, from the finals.
fn overhead_at_end(finals: &[crate::net::proto::FinalReport], pairs: &[(PlayerId, PlayerId)]) -> u64 {
    pairs
        .iter()
        .filter_map(|&(h, o)| {
            let l = finals.iter().find(|f| f.id == h)?.links.iter().find(|l| l.peer == o)?;
            Some(l.stats.handshake_bytes + l.stats.replay_bytes + l.stats.control_bytes.total())
        })
        .sum()
}
