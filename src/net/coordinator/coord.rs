//! The coordinator's loop: registrations, player messages and the clock, with the roster and
//! the telemetry it keeps.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use indicatif::ProgressBar;
use serde::Serialize;
use tokio::sync::mpsc;
use tokio::time::Instant;

use super::faults::{self, Step};
use super::intake::{forward, Inbound, Registered};
use super::roster::{self, Phase, Refusal, Rejoin, Roster, Share};
use super::telemetry::Telemetry;
use super::{CoordError, CoordinatorConfig};
use crate::core::id::PlayerId;
use crate::net::audit::FaultRecord;
use crate::net::proto::{self, ClockMode, Nonce, PeerInfo, Recovery, ToCoordinator, ToPlayer, Welcome};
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

enum Event {
    Msg(Inbound),
    Reg(Registered),
}

fn lost(id: PlayerId, tick: u64, e: impl std::fmt::Display) -> CoordError {
    CoordError::PlayerLost { id, tick, reason: e.to_string() }
}

/// The coordinator's loop state.
pub(super) struct Coord<'a> {
    pub(super) cfg: &'a CoordinatorConfig,
    pub(super) secret: Arc<[u8]>,
    pub(super) roster: Roster,
    pub(super) telemetry: Telemetry,
    pub(super) inbox: mpsc::UnboundedReceiver<Inbound>,
    pub(super) in_tx: mpsc::UnboundedSender<Inbound>,
    pub(super) reg_rx: mpsc::Receiver<Registered>,
    /// Lockstep: the last tick each player reported done.
    pub(super) done: Vec<Option<u64>>,
    pub(super) next_tick: u64,
    pub(super) started: Instant,
    pub(super) bar: ProgressBar,
    pub(super) refused: Arc<AtomicU64>,
}

impl Coord<'_> {
    fn sc(&self) -> &Scenario {
        &self.cfg.setup.scenario
    }

    fn now_s(&self) -> f64 {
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
            clock: self.cfg.clock,
            time_scale: self.cfg.time_scale,
            telemetry_every: self.cfg.telemetry_every,
            history: self.cfg.history,
            recovery,
            refresh_after: self.cfg.refresh_after,
        }
    }

    async fn send(&mut self, id: PlayerId, msg: &ToPlayer) -> Result<(), CoordError> {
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

    async fn broadcast(&mut self, msg: &ToPlayer) -> Result<(), CoordError> {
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

    async fn next_event(&mut self) -> Result<Event, CoordError> {
        tokio::select! {
            m = self.inbox.recv() => m.map(Event::Msg).ok_or_else(|| CoordError::Timeout { what: "players".into() }),
            r = self.reg_rx.recv() => r.map(Event::Reg).ok_or_else(|| CoordError::Timeout { what: "registrations".into() }),
        }
    }

    fn show(&self, k: u64) {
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

    async fn handle(&mut self, ev: Event) -> Result<(), CoordError> {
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
            ToCoordinator::Sample(s) => self.telemetry.sample(id, *s),
            ToCoordinator::Done { k } => self.done[id.index()] = Some(k),
            ToCoordinator::Ready { .. } => {
                if let Phase::Welcomed = self.roster.slot(id).phase {
                    self.roster.slot_mut(id).phase = Phase::Live;
                    let now = self.now_s();
                    if let Some(r) = self.telemetry.kill_record(id) {
                        r.end_s = now;
                    }
                }
            }
            ToCoordinator::StateShare { of, copy, own } => self.share(id, of, copy, own).await?,
            ToCoordinator::Final(f) => self.telemetry.final_report(id, *f),
            ToCoordinator::Failed { reason } => return Err(CoordError::PlayerFailed { id, reason }),
            ToCoordinator::Register { .. } => tracing::warn!(%id, "registration on an open connection ignored"),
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
        let recovery = roster::recovery(&rejoin.shares, self.cfg.clock, self.next_tick, &self.cfg.setup.sampling());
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

    async fn start_faults(&mut self, k: u64) -> Result<(), CoordError> {
        let due: Vec<_> = self.sc().faults.iter().filter(|f| f.at() == k).cloned().collect();
        for f in due {
            let start_s = self.now_s();
            tracing::info!(kind = f.name(), target = %f.target(), k, "fault starts");
            let player = f.players()[0];
            let neighbour = PlayerId::from_index(self.sc().graph.neighbors(player.index())[0].0);
            let listen = self.roster.slot(player).listen.clone();
            for step in faults::steps(&f, self.cfg.time_scale, &listen, neighbour, &self.sc().digest()) {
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
            let lasting = faults::wall(f.lasting(), self.cfg.time_scale).as_secs_f64();
            let end_s = if matches!(f, Fault::Kill { .. }) { f64::INFINITY } else { start_s + lasting };
            self.telemetry.faults.push(FaultRecord { fault: f, start_s, end_s, state_bytes: 0 });
        }
        Ok(())
    }

    async fn resets(&mut self, k: u64) -> Result<(), CoordError> {
        for r in self.cfg.resets.iter().filter(|r| r.at == k).copied().collect::<Vec<_>>() {
            tracing::info!(player = %r.player, peer = %r.peer, k, "resetting link");
            self.send(r.player, &ToPlayer::ResetLink { peer: r.peer }).await?;
        }
        Ok(())
    }

    pub(super) async fn ticks(&mut self) -> Result<(), CoordError> {
        let ticks = self.cfg.setup.sampling().ticks;
        let start = Instant::now();
        let wall_period = self.sc().period / self.cfg.time_scale;
        for k in 0..ticks {
            self.next_tick = k;
            match self.cfg.clock {
                ClockMode::Lockstep => self.lockstep_tick(k).await?,
                ClockMode::Realtime => {
                    let due = start + Duration::from_secs_f64(k as f64 * wall_period);
                    self.wait_until(due).await?;
                    self.telemetry.coordinator_lateness_us.push((Instant::now() - due).as_micros() as i64);
                    self.start_faults(k).await?;
                    self.telemetry.tick_wall.push(self.now_s());
                    self.broadcast(&ToPlayer::Tick { k }).await?;
                    self.resets(k).await?;
                }
            }
            self.show(k);
        }
        self.next_tick = ticks;
        if self.cfg.clock == ClockMode::Realtime {
            // Let the last period run out, and any restarted player come back, before the end.
            self.wait_until(start + Duration::from_secs_f64(ticks as f64 * wall_period)).await?;
            let deadline = Instant::now() + timeouts::REJOIN_AT_END;
            while !self.roster.all_live() && Instant::now() < deadline {
                self.wait_until((Instant::now() + timeouts::POLL_REJOIN).min(deadline)).await?;
            }
        }
        self.bar.finish_and_clear();
        Ok(())
    }

    /// Lockstep: hold the clock while a player is down or rejoining, release tick k, and wait
    /// until every player applied all frames of k.
    async fn lockstep_tick(&mut self, k: u64) -> Result<(), CoordError> {
        self.start_faults(k).await?;
        while !self.roster.all_live() {
            let ev = self.next_event().await?;
            self.handle(ev).await?;
        }
        self.telemetry.tick_wall.push(self.now_s());
        self.broadcast(&ToPlayer::Tick { k }).await?;
        self.resets(k).await?;
        while self.done.iter().any(|d| *d != Some(k)) {
            let ev = self.next_event().await?;
            self.handle(ev).await?;
        }
        Ok(())
    }

    async fn wait_until(&mut self, due: Instant) -> Result<(), CoordError> {
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(due) => return Ok(()),
                ev = self.next_event() => { let ev = ev?; self.handle(ev).await?; }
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
}
