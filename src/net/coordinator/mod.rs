//! The coordinator: registers N authenticated players, tells each only its neighbours'
//! addresses, keeps the sampling clock (lockstep or real time), executes the fault schedule,
//! rebuilds killed players from their neighbours, collects telemetry and the final reports.
//! `roster` keeps who is registered, down or rejoining; `faults` starts scheduled faults;
//! `intake` authenticates registrations and turns telemetry into a run record.

mod faults;
mod intake;
mod roster;

use intake::{accept_registrations, build_record, forward};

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

    fn sample(&mut self, s: Sample) {
        let i = (s.id - 1) as usize;
        if let Some(l) = s.lateness_us {
            self.lateness.push(l);
        }
        if let Some(slot) = self.samples.get_mut(i).and_then(|v| v.get_mut(s.k as usize)) {
            *slot = Some(s);
        }
    }

    fn show(&self, k: u64) {
        if self.bar.is_hidden() {
            return;
        }
        let errs: Option<Vec<f64>> = self.samples.iter().map(|v| v.get(k as usize).and_then(|s| s.as_ref().map(|s| s.error))).collect();
        let bits: u64 = self.samples.iter().filter_map(|v| v.get(k as usize)?.as_ref()).flat_map(|s| s.wire_bytes.iter()).sum();
        let secs = (k + 1) as f64 * self.sc().period;
        if let Some(e) = errs {
            self.bar.set_message(format!("error {:.3e}, {:.1} bit/s on the wire (all links)", total_error(&e), bits as f64 * 8.0 / secs));
        }
        self.bar.set_position(k + 1);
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
