//! The coordinator: registers N authenticated players, tells each only its neighbours'
//! addresses, keeps the sampling clock (lockstep or real time), executes the fault schedule,
//! rebuilds killed players from their neighbours, collects telemetry and the final reports.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use thiserror::Error;
use tokio::sync::mpsc;

use super::audit::{self, FaultRecord};
use super::proto::{
    self, ClockMode, FinalReport, LinkFault, Nonce, PeerInfo, Recovery, Sample, ToCoordinator, ToPlayer, Welcome, PROTOCOL_VERSION,
};
use super::random_bytes;
use super::transport::{Listener, Reader, TransportError, Writer};
use crate::faults::{Fault, FaultKind, Target};
use crate::player::StreamState;
use crate::record::{total_error, EdgeCount, RunRecord, Trajectory};
use crate::scenario::Scenario;

#[derive(Debug, Error)]
pub enum CoordError {
    #[error("coordinator: {0}")]
    Io(#[from] std::io::Error),
    #[error("player {id} was lost at tick {tick}: {reason}")]
    PlayerLost { id: u32, tick: u64, reason: String },
    #[error("player {id} failed: {reason}")]
    PlayerFailed { id: u32, reason: String },
    #[error("timed out waiting for {what}")]
    Timeout { what: String },
    #[error("fault {kind} on {target:?} cannot run here: {why}")]
    Fault { kind: &'static str, target: Target, why: String },
}

/// Close one link mid-run (test hook): right after releasing tick `at`, `player` drops its link to `peer`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkReset {
    pub at: u64,
    pub player: u32,
    pub peer: u32,
}

/// Faults the launcher carries out, since it owns the processes.
#[derive(Debug, Clone)]
pub enum ProcFault {
    Kill { id: u32, restart_after: Duration },
    Pause { id: u32, lasting: Duration },
    Garbage { id: u32, addr: String, digest: String, connections: u32, seed: u64, neighbour: u32 },
    OsCut { i: u32, j: u32, lasting: Duration },
}

pub struct CoordinatorConfig {
    pub scenario: Scenario,
    pub clock: ClockMode,
    pub time_scale: f64,
    pub telemetry_every: u64,
    pub history: u32,
    pub refresh_after: u32,
    pub secret: Vec<u8>,
    pub resets: Vec<LinkReset>,
    pub progress: bool,
    /// Written once every player is ready: addresses and pids, for tests and operators.
    pub run_file: Option<PathBuf>,
    /// When the launch began (before children were spawned), for the start-up time.
    pub launched: Option<Instant>,
    /// The launcher's end of process faults; None when the coordinator runs alone.
    pub proc_faults: Option<mpsc::UnboundedSender<ProcFault>>,
    /// Garbage floods still running; the run does not end before they do, so their refusals
    /// are all in the final reports.
    pub pending_floods: Arc<std::sync::atomic::AtomicUsize>,
}

/// Everything a networked run measured.
pub struct NetRun {
    pub record: RunRecord,
    pub finals: Vec<FinalReport>,
    pub samples: Vec<Vec<Option<Sample>>>,
    /// [player][k] cumulative frame bytes per link, in neighbour order.
    pub wire: Vec<Vec<Vec<u64>>>,
    pub lateness_us: Vec<i64>,
    pub coordinator_lateness_us: Vec<i64>,
    pub refused_registrations: u64,
    pub startup_seconds: f64,
    pub tick_wall_seconds: f64,
    pub tick_wall: Vec<f64>,
    pub faults: Vec<FaultRecord>,
    pub missing_samples: u64,
    pub telemetry_every: u64,
    pub pids: Vec<u32>,
}

pub struct Coordinator {
    listener: Listener,
}

struct Registered {
    id: u32,
    listen: String,
    pid: u32,
    nonce: Nonce,
    reader: Reader,
    writer: Writer,
}

enum Phase {
    Live,
    /// Killed on purpose: its connection is expected to drop.
    Dying,
    Down,
    /// Re-registered; waiting for its neighbours' state, then for Ready.
    Rejoining {
        nonce: Nonce,
        asked: Vec<u32>,
        shares: Vec<(u32, StreamState, StreamState)>,
        listen: String,
    },
    Welcomed,
}

struct Slot {
    writer: Option<Writer>,
    gen: u32,
    phase: Phase,
    listen: String,
    pid: u32,
}

enum Event {
    Msg(u32, u32, Result<ToCoordinator, TransportError>),
    Reg(Registered),
}

fn lost(id: u32, tick: u64, e: impl std::fmt::Display) -> CoordError {
    CoordError::PlayerLost { id, tick, reason: e.to_string() }
}

impl Coordinator {
    pub async fn bind(addr: &str) -> std::io::Result<Self> {
        Ok(Self { listener: Listener::bind(addr).await? })
    }

    pub fn local_addr(&self) -> std::io::Result<std::net::SocketAddr> {
        self.listener.local_addr()
    }

    pub async fn run(self, cfg: CoordinatorConfig) -> Result<NetRun, CoordError> {
        if cfg.proc_faults.is_none() {
            if let Some(f) = cfg.scenario.faults.iter().find(|f| audit::needs_launcher(f.kind)) {
                return Err(CoordError::Fault {
                    kind: f.kind.as_str(),
                    target: f.target,
                    why: "it needs the launcher; use qnash run".into(),
                });
            }
        }
        let started = Instant::now();
        let own_addr = self.listener.local_addr()?.to_string();
        let big_n = cfg.scenario.graph.players() as u32;
        let secret: Arc<[u8]> = cfg.secret.clone().into();
        let refused = Arc::new(AtomicU64::new(0));
        let (reg_tx, reg_rx) = mpsc::channel::<Registered>(64);
        let acceptor = tokio::spawn(accept_registrations(
            self.listener,
            big_n,
            secret.clone(),
            reg_tx,
            refused.clone(),
            Arc::new(AtomicBool::new(true)),
        ));
        let (in_tx, inbox) = mpsc::unbounded_channel();
        let ticks = cfg.scenario.ticks();
        let bar = if cfg.progress { ProgressBar::new(ticks) } else { ProgressBar::hidden() };
        bar.set_style(ProgressStyle::with_template("{bar:30} tick {pos}/{len} {msg} {elapsed}").expect("static template"));
        let mut c = Coord {
            cfg: &cfg,
            secret,
            slots: (0..big_n).map(|_| Slot { writer: None, gen: 0, phase: Phase::Down, listen: String::new(), pid: 0 }).collect(),
            inbox,
            in_tx,
            reg_rx,
            samples: vec![vec![None; ticks as usize]; big_n as usize],
            wire: vec![Vec::new(); big_n as usize],
            lateness: Vec::new(),
            coord_lateness: Vec::new(),
            tick_wall: Vec::new(),
            done: vec![None; big_n as usize],
            finals: (0..big_n).map(|_| None).collect(),
            records: Vec::new(),
            next_tick: 0,
            started,
            bar,
            refused: refused.clone(),
        };
        c.register_all().await?;
        let startup_seconds = cfg.launched.unwrap_or(started).elapsed().as_secs_f64();
        if let Some(path) = &cfg.run_file {
            let players: Vec<_> =
                c.slots.iter().enumerate().map(|(i, s)| serde_json::json!({ "id": i + 1, "pid": s.pid, "listen": s.listen })).collect();
            let doc = serde_json::json!({ "coordinator": own_addr, "coordinator_pid": std::process::id(), "digest": cfg.scenario.digest(), "players": players });
            std::fs::write(path, serde_json::to_string_pretty(&doc).expect("json") + "\n")?;
        }
        tracing::info!(startup_seconds, "all players ready");
        let tick_started = Instant::now();
        c.ticks().await?;
        c.finish().await?;
        let tick_wall_seconds = tick_started.elapsed().as_secs_f64();
        acceptor.abort();
        let finals: Vec<FinalReport> = c.finals.into_iter().map(|f| f.expect("all reported")).collect();
        let missing_samples = c.samples.iter().flatten().filter(|s| s.is_none()).count() as u64;
        let record = build_record(&cfg, &c.samples, &finals, started.elapsed().as_secs_f64());
        Ok(NetRun {
            record,
            finals,
            samples: c.samples,
            wire: c.wire,
            lateness_us: c.lateness,
            coordinator_lateness_us: c.coord_lateness,
            refused_registrations: refused.load(Ordering::Relaxed),
            startup_seconds,
            tick_wall_seconds,
            tick_wall: c.tick_wall,
            faults: c.records,
            missing_samples,
            telemetry_every: cfg.telemetry_every,
            pids: c.slots.iter().map(|s| s.pid).collect(),
        })
    }
}

struct Coord<'a> {
    cfg: &'a CoordinatorConfig,
    secret: Arc<[u8]>,
    slots: Vec<Slot>,
    inbox: mpsc::UnboundedReceiver<(u32, u32, Result<ToCoordinator, TransportError>)>,
    in_tx: mpsc::UnboundedSender<(u32, u32, Result<ToCoordinator, TransportError>)>,
    reg_rx: mpsc::Receiver<Registered>,
    samples: Vec<Vec<Option<Sample>>>,
    wire: Vec<Vec<Vec<u64>>>,
    lateness: Vec<i64>,
    coord_lateness: Vec<i64>,
    tick_wall: Vec<f64>,
    done: Vec<Option<u64>>,
    finals: Vec<Option<FinalReport>>,
    records: Vec<FaultRecord>,
    next_tick: u64,
    started: Instant,
    bar: ProgressBar,
    refused: Arc<AtomicU64>,
}

impl Coord<'_> {
    fn sc(&self) -> &Scenario {
        &self.cfg.scenario
    }

    fn now_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    fn welcome(&self, id: u32, nonce: &Nonce, recovery: Option<Recovery>) -> Welcome {
        let me = (id - 1) as usize;
        let peers =
            self.sc().graph.neighbors(me).iter().map(|&(j, _)| PeerInfo { id: j as u32 + 1, addr: self.slots[j].listen.clone() }).collect();
        Welcome {
            mac: proto::mac(&self.secret, "welcome", &[nonce, &id.to_be_bytes()]),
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

    async fn send(&mut self, id: u32, msg: &ToPlayer) -> Result<(), CoordError> {
        let tick = self.next_tick;
        let slot = &mut self.slots[(id - 1) as usize];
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

    fn attach(&mut self, r: Registered) -> u32 {
        let slot = &mut self.slots[(r.id - 1) as usize];
        slot.gen += 1;
        slot.writer = Some(r.writer);
        slot.listen = r.listen;
        slot.pid = r.pid;
        tokio::spawn(forward(r.id, slot.gen, r.reader, self.in_tx.clone()));
        r.id
    }

    async fn next_event(&mut self) -> Result<Event, CoordError> {
        tokio::select! {
            m = self.inbox.recv() => m.map(|(i, g, m)| Event::Msg(i, g, m)).ok_or_else(|| CoordError::Timeout { what: "players".into() }),
            r = self.reg_rx.recv() => r.map(Event::Reg).ok_or_else(|| CoordError::Timeout { what: "registrations".into() }),
        }
    }

    /// First registration of every player, Welcome, and Ready from all.
    async fn register_all(&mut self) -> Result<(), CoordError> {
        let big_n = self.slots.len();
        let mut nonces: Vec<Option<Nonce>> = vec![None; big_n];
        while nonces.iter().any(Option::is_none) {
            let r = tokio::time::timeout(Duration::from_secs(120), self.reg_rx.recv()).await.map_err(|_| CoordError::Timeout {
                what: format!(
                    "players {:?} to register",
                    nonces.iter().enumerate().filter(|s| s.1.is_none()).map(|s| s.0 + 1).collect::<Vec<_>>()
                ),
            })?;
            let Some(mut r) = r else { break };
            let i = (r.id - 1) as usize;
            if nonces[i].is_some() {
                self.refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(id = r.id, "second registration for the same id refused");
                let _ = r.writer.send(&ToPlayer::Refused { reason: format!("player {} is already registered", r.id) }).await;
                continue;
            }
            tracing::info!(id = r.id, listen = %r.listen, pid = r.pid, "player registered");
            nonces[i] = Some(r.nonce);
            self.attach(r);
        }
        for (i, nonce) in nonces.iter().enumerate() {
            let w = self.welcome(i as u32 + 1, nonce.as_ref().expect("registered"), None);
            self.send(i as u32 + 1, &ToPlayer::Welcome(Box::new(w))).await?;
            self.slots[i].phase = Phase::Welcomed;
        }
        while self.slots.iter().any(|s| !matches!(s.phase, Phase::Live)) {
            let ev = tokio::time::timeout(Duration::from_secs(120), self.next_event())
                .await
                .map_err(|_| CoordError::Timeout { what: "every player's links to come up".into() })??;
            self.handle(ev).await?;
        }
        Ok(())
    }

    fn live(&self) -> bool {
        self.slots.iter().all(|s| matches!(s.phase, Phase::Live))
    }

    async fn handle(&mut self, ev: Event) -> Result<(), CoordError> {
        match ev {
            Event::Reg(mut r) => {
                let i = (r.id - 1) as usize;
                if !matches!(self.slots[i].phase, Phase::Down) {
                    self.refused.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!(id = r.id, "registration for a player that is not down refused");
                    let _ = r.writer.send(&ToPlayer::Refused { reason: format!("player {} is already registered", r.id) }).await;
                    return Ok(());
                }
                tracing::info!(id = r.id, pid = r.pid, "player re-registered after a kill");
                let (nonce, listen) = (r.nonce, r.listen.clone());
                let id = self.attach(r);
                let asked: Vec<u32> = self
                    .sc()
                    .graph
                    .neighbors(i)
                    .iter()
                    .map(|&(j, _)| j as u32 + 1)
                    .filter(|&j| matches!(self.slots[(j - 1) as usize].phase, Phase::Live))
                    .collect();
                if asked.is_empty() {
                    return Err(CoordError::Fault {
                        kind: "kill",
                        target: Target::Player(id),
                        why: "no neighbour is alive to rebuild it from".into(),
                    });
                }
                for &j in &asked {
                    self.send(j, &ToPlayer::ShareState { of: id }).await?;
                }
                self.slots[i].phase = Phase::Rejoining { nonce, asked, shares: Vec::new(), listen };
            }
            Event::Msg(id, gen, m) => {
                let i = (id - 1) as usize;
                if gen != self.slots[i].gen {
                    return Ok(());
                }
                match m {
                    Err(e) => {
                        if matches!(self.slots[i].phase, Phase::Dying) {
                            tracing::info!(id, "killed player connection closed, as expected");
                            self.slots[i].phase = Phase::Down;
                            self.slots[i].writer = None;
                            return Ok(());
                        }
                        return Err(lost(id, self.next_tick, e));
                    }
                    Ok(ToCoordinator::Sample(s)) => self.sample(*s),
                    Ok(ToCoordinator::Done { k }) => self.done[i] = Some(k),
                    Ok(ToCoordinator::Ready { .. }) => {
                        if let Phase::Welcomed = self.slots[i].phase {
                            self.slots[i].phase = Phase::Live;
                            let now = self.now_s();
                            if let Some(r) = self
                                .records
                                .iter_mut()
                                .rev()
                                .find(|r| r.fault.kind == FaultKind::Kill && r.fault.target == Target::Player(id))
                            {
                                r.end_s = now;
                            }
                        }
                    }
                    Ok(ToCoordinator::StateShare { of, copy, own }) => self.share(id, of, copy, own).await?,
                    Ok(ToCoordinator::Final(f)) => self.finals[i] = Some(*f),
                    Ok(ToCoordinator::Failed { reason }) => return Err(CoordError::PlayerFailed { id, reason }),
                    Ok(ToCoordinator::Register { .. }) => tracing::warn!(id, "registration on an open connection ignored"),
                }
            }
        }
        Ok(())
    }

    /// A neighbour's state for a rejoining player; once all asked have answered, welcome it.
    async fn share(&mut self, from: u32, of: u32, copy: StreamState, own: StreamState) -> Result<(), CoordError> {
        let o = (of - 1) as usize;
        let bytes = proto::encode(&ToCoordinator::StateShare { of, copy: copy.clone(), own: own.clone() }).len() as u64;
        let Phase::Rejoining { asked, shares, .. } = &mut self.slots[o].phase else { return Ok(()) };
        shares.push((from, copy, own));
        if shares.len() < asked.len() {
            return Ok(());
        }
        let Phase::Rejoining { nonce, shares, listen, .. } = std::mem::replace(&mut self.slots[o].phase, Phase::Welcomed) else {
            unreachable!()
        };
        // The copy furthest along is the owner's newest x_hat; in lockstep they are all equal.
        let best = shares.iter().max_by_key(|s| s.1.next_k).expect("at least one share");
        let recovery = if best.1.next_k == 0 {
            None
        } else {
            let own_next_k = best.1.next_k;
            let time = match self.cfg.clock {
                ClockMode::Lockstep => best.1.next_k.saturating_sub(1) as f64 * self.sc().period,
                // The clock went on while it was down; it resumes at the tick to come.
                ClockMode::Realtime => self.next_tick as f64 * self.sc().period,
            };
            let _ = own_next_k;
            Some(Recovery {
                own: best.1.clone(),
                peers: shares.iter().map(|(j, _, own)| (*j, own.clone())).collect(),
                next_tick: self.next_tick,
                time,
            })
        };
        let recovery_bytes = recovery.as_ref().map_or(0, |r| proto::encode(r).len() as u64);
        if let Some(r) = self.records.iter_mut().rev().find(|r| r.fault.kind == FaultKind::Kill && r.fault.target == Target::Player(of)) {
            r.state_bytes += bytes * shares.len() as u64 + recovery_bytes;
        }
        let w = self.welcome(of, &nonce, recovery);
        self.send(of, &ToPlayer::Welcome(Box::new(w))).await?;
        for &(j, _) in self.sc().graph.neighbors(o).to_vec().iter() {
            self.send(j as u32 + 1, &ToPlayer::PeerMoved { peer: of, addr: listen.clone() }).await?;
        }
        Ok(())
    }

    fn sample(&mut self, s: Sample) {
        let i = (s.id - 1) as usize;
        if let Some(l) = s.lateness_us {
            self.lateness.push(l);
        }
        self.wire[i].push(s.wire_bytes.clone());
        if let Some(slot) = self.samples.get_mut(i).and_then(|v| v.get_mut(s.k as usize)) {
            *slot = Some(s);
        }
    }

    fn show(&self, k: u64) {
        if self.bar.is_hidden() {
            return;
        }
        let errs: Option<Vec<f64>> = self.samples.iter().map(|v| v.get(k as usize).and_then(|s| s.as_ref().map(|s| s.error))).collect();
        let bits: u64 = self.wire.iter().filter_map(|w| w.last()).flatten().sum();
        let secs = (k + 1) as f64 * self.sc().period;
        if let Some(e) = errs {
            self.bar.set_message(format!("error {:.3e}, {:.1} bit/s on the wire (all links)", total_error(&e), bits as f64 * 8.0 / secs));
        }
        self.bar.set_position(k + 1);
    }

    async fn start_faults(&mut self, k: u64) -> Result<(), CoordError> {
        let due: Vec<Fault> = self.sc().faults.iter().filter(|f| f.at_tick == k).cloned().collect();
        for f in due {
            let wall = Duration::from_secs_f64(f.duration / self.cfg.time_scale);
            let start_s = self.now_s();
            tracing::info!(kind = f.kind.as_str(), target = ?f.target, k, "fault starts");
            let proc_tx = self.cfg.proc_faults.clone();
            let to_launcher = |p: ProcFault| proc_tx.as_ref().map(|tx| tx.send(p));
            match (f.kind, f.target) {
                (FaultKind::Kill, Target::Player(id)) => {
                    self.slots[(id - 1) as usize].phase = Phase::Dying;
                    to_launcher(ProcFault::Kill { id, restart_after: wall });
                }
                (FaultKind::Pause, Target::Player(id)) => {
                    to_launcher(ProcFault::Pause { id, lasting: wall });
                }
                (FaultKind::Garbage, Target::Player(id)) => {
                    let addr = self.slots[(id - 1) as usize].listen.clone();
                    let neighbour = self.sc().graph.neighbors((id - 1) as usize)[0].0 as u32 + 1;
                    to_launcher(ProcFault::Garbage {
                        id,
                        addr,
                        digest: self.sc().digest(),
                        connections: f.connections,
                        seed: f.seed,
                        neighbour,
                    });
                }
                (FaultKind::OsPartition, Target::Link(i, j)) => {
                    to_launcher(ProcFault::OsCut { i, j, lasting: wall });
                }
                (FaultKind::Partition | FaultKind::Delay, Target::Link(i, j)) => {
                    let fault = if f.kind == FaultKind::Partition {
                        LinkFault::Cut { ms: wall.as_millis() as u64 }
                    } else {
                        LinkFault::Delay { hold_ms: f.delay_ms / self.cfg.time_scale, lasting_ms: wall.as_millis() as u64 }
                    };
                    self.send(i, &ToPlayer::LinkFault { peer: j, fault }).await?;
                    self.send(j, &ToPlayer::LinkFault { peer: i, fault }).await?;
                }
                (kind, target) => return Err(CoordError::Fault { kind: kind.as_str(), target, why: "wrong target".into() }),
            }
            let end_s = if f.kind == FaultKind::Kill { f64::INFINITY } else { start_s + wall.as_secs_f64() };
            self.records.push(FaultRecord { fault: f, start_s, end_s, state_bytes: 0 });
        }
        Ok(())
    }

    async fn broadcast(&mut self, msg: &ToPlayer) -> Result<(), CoordError> {
        for id in 1..=self.slots.len() as u32 {
            if matches!(self.slots[(id - 1) as usize].phase, Phase::Live) {
                self.send(id, msg).await?;
            }
        }
        Ok(())
    }

    async fn resets(&mut self, k: u64) -> Result<(), CoordError> {
        for r in self.cfg.resets.iter().filter(|r| r.at == k).copied().collect::<Vec<_>>() {
            tracing::info!(player = r.player, peer = r.peer, k, "resetting link");
            self.send(r.player, &ToPlayer::ResetLink { peer: r.peer }).await?;
        }
        Ok(())
    }

    async fn ticks(&mut self) -> Result<(), CoordError> {
        let ticks = self.sc().ticks();
        let start = tokio::time::Instant::now();
        let wall_period = self.sc().period / self.cfg.time_scale;
        for k in 0..ticks {
            self.next_tick = k;
            match self.cfg.clock {
                ClockMode::Lockstep => {
                    self.start_faults(k).await?;
                    // Hold the clock while a player is down or rejoining.
                    while !self.live() {
                        let ev = self.next_event().await?;
                        self.handle(ev).await?;
                    }
                    self.tick_wall.push(self.now_s());
                    self.broadcast(&ToPlayer::Tick { k }).await?;
                    self.resets(k).await?;
                    while self.done.iter().any(|d| *d != Some(k)) {
                        let ev = self.next_event().await?;
                        self.handle(ev).await?;
                    }
                }
                ClockMode::Realtime => {
                    let due = start + Duration::from_secs_f64(k as f64 * wall_period);
                    self.wait_until(due).await?;
                    self.coord_lateness.push((tokio::time::Instant::now() - due).as_micros() as i64);
                    self.start_faults(k).await?;
                    self.tick_wall.push(self.now_s());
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
            let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
            while !self.live() && tokio::time::Instant::now() < deadline {
                self.wait_until((tokio::time::Instant::now() + Duration::from_millis(50)).min(deadline)).await?;
            }
        }
        self.bar.finish_and_clear();
        Ok(())
    }

    async fn wait_until(&mut self, due: tokio::time::Instant) -> Result<(), CoordError> {
        loop {
            tokio::select! {
                _ = tokio::time::sleep_until(due) => return Ok(()),
                ev = self.next_event() => { let ev = ev?; self.handle(ev).await?; }
            }
        }
    }

    async fn finish(&mut self) -> Result<(), CoordError> {
        let ticks = self.sc().ticks();
        let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
        while self.cfg.pending_floods.load(Ordering::SeqCst) > 0 {
            if tokio::time::Instant::now() > deadline {
                return Err(CoordError::Timeout { what: "garbage floods to finish".into() });
            }
            self.wait_until(tokio::time::Instant::now() + Duration::from_millis(20)).await?;
        }
        if !self.live() {
            return Err(CoordError::Timeout { what: "a restarted player to rejoin before the end".into() });
        }
        self.broadcast(&ToPlayer::Finish { ticks }).await?;
        let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        while self.finals.iter().any(Option::is_none) {
            let ev = tokio::time::timeout_at(deadline, self.next_event())
                .await
                .map_err(|_| CoordError::Timeout { what: "final reports".into() })??;
            self.handle(ev).await?;
        }
        for s in &mut self.slots {
            s.writer = None;
        }
        Ok(())
    }
}

async fn forward(id: u32, gen: u32, mut r: Reader, tx: mpsc::UnboundedSender<(u32, u32, Result<ToCoordinator, TransportError>)>) {
    loop {
        let m = r.recv::<ToCoordinator>().await;
        let end = m.is_err();
        if tx.send((id, gen, m)).is_err() || end {
            return;
        }
    }
}

/// Challenges every connection; authenticated registrations go to the coordinator, the rest are
/// refused with a log line and counted.
async fn accept_registrations(
    listener: Listener,
    big_n: u32,
    secret: Arc<[u8]>,
    tx: mpsc::Sender<Registered>,
    refused: Arc<AtomicU64>,
    open: Arc<AtomicBool>,
) {
    loop {
        let Ok((mut reader, mut writer, addr)) = listener.accept().await else { continue };
        let (secret, tx, refused, open) = (secret.clone(), tx.clone(), refused.clone(), open.clone());
        tokio::spawn(async move {
            let nonce: Nonce = random_bytes();
            if writer.send(&ToPlayer::Challenge { version: PROTOCOL_VERSION, nonce }).await.is_err() {
                return;
            }
            let reason = match reader.recv_timeout::<ToCoordinator>(Duration::from_secs(10)).await {
                Ok(ToCoordinator::Register { version, id, listen, pid, nonce: pn, mac }) => {
                    if version != PROTOCOL_VERSION {
                        format!("protocol version {version}, the coordinator speaks {PROTOCOL_VERSION}")
                    } else if !proto::verify(&secret, "register", &[&nonce, &id.to_be_bytes(), listen.as_bytes()], &mac) {
                        format!("registration as player {id} failed HMAC authentication")
                    } else if id == 0 || id > big_n {
                        format!("player id {id} is outside 1..={big_n}")
                    } else if !open.load(Ordering::Relaxed) {
                        "registration is closed".to_string()
                    } else {
                        let _ = tx.send(Registered { id, listen, pid, nonce: pn, reader, writer }).await;
                        return;
                    }
                }
                Ok(other) => format!("expected Register, got {other:?}"),
                Err(e) => format!("bad registration: {e}"),
            };
            refused.fetch_add(1, Ordering::Relaxed);
            tracing::warn!(%addr, %reason, "refused control connection");
            let _ = writer.send(&ToPlayer::Refused { reason }).await;
        });
    }
}

fn build_record(cfg: &CoordinatorConfig, samples: &[Vec<Option<Sample>>], finals: &[FinalReport], wall: f64) -> RunRecord {
    let sc = &cfg.scenario;
    let mut traj = Trajectory::default();
    let ticks = sc.ticks();
    let every = cfg.telemetry_every.max(1);
    for k in (0..ticks).step_by(every as usize) {
        let row: Option<Vec<&Sample>> = samples.iter().map(|v| v[k as usize].as_ref()).collect();
        let Some(row) = row else { continue };
        let Some(states) = row.iter().map(|s| s.state.clone()).collect::<Option<Vec<_>>>() else { continue };
        traj.push(k as f64 * sc.period, row.iter().map(|s| s.error).collect(), states.concat());
    }
    traj.push(
        ticks as f64 * sc.period,
        finals.iter().map(|f| f.error).collect(),
        finals.iter().flat_map(|f| f.state.iter().cloned()).collect(),
    );
    let edges = finals
        .iter()
        .flat_map(|f| {
            f.links.iter().map(move |l| EdgeCount {
                from: f.id as usize,
                to: l.peer as usize,
                messages: l.frames_queued,
                payload_bits: l.payload_bits,
                steady_payload_bits: l.steady_payload_bits,
                steady_messages: l.steady_frames,
            })
        })
        .collect();
    // Saturations are cumulative per process; a restarted player's earlier count is in its samples.
    let saturations = samples
        .iter()
        .zip(finals)
        .map(|(v, f)| v.iter().flatten().map(|s| s.saturations).max().unwrap_or(0).max(f.stats.saturations))
        .sum();
    RunRecord {
        trajectory: traj,
        edges,
        saturations,
        final_states: finals.iter().map(|f| f.state.clone()).collect(),
        ticks,
        wall_seconds: wall,
        rk4_step_check: None,
    }
}

/// How many ticks the run lost telemetry for (a killed player's down time, in real time).
pub fn missing(samples: &[Vec<Option<Sample>>]) -> HashMap<u32, u64> {
    samples
        .iter()
        .enumerate()
        .map(|(i, v)| (i as u32 + 1, v.iter().filter(|s| s.is_none()).count() as u64))
        .filter(|(_, c)| *c > 0)
        .collect()
}
