//! The coordinator: registers N authenticated players, tells each only its neighbours'
//! addresses, keeps the sampling clock (lockstep or real time), collects telemetry and the final
//! reports, and turns them into the same [`RunRecord`] the simulator produces.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use thiserror::Error;
use tokio::sync::mpsc;

use super::proto::{self, ClockMode, FinalReport, Nonce, PeerInfo, Sample, ToCoordinator, ToPlayer, Welcome, PROTOCOL_VERSION};
use super::random_bytes;
use super::transport::{Listener, Reader, TransportError, Writer};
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
}

/// Close one link mid-run (test and fault hook): at tick `at`, `player` drops its link to `peer`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkReset {
    pub at: u64,
    pub player: u32,
    pub peer: u32,
}

pub struct CoordinatorConfig {
    pub scenario: Scenario,
    pub clock: ClockMode,
    pub time_scale: f64,
    pub telemetry_every: u64,
    pub history: u32,
    pub secret: Vec<u8>,
    pub resets: Vec<LinkReset>,
    pub progress: bool,
    /// Written once every player is ready: addresses and pids, for tests and operators.
    pub run_file: Option<PathBuf>,
    /// When the launch began (before children were spawned), for the start-up time.
    pub launched: Option<Instant>,
}

/// Everything a networked run measured.
pub struct NetRun {
    pub record: RunRecord,
    pub finals: Vec<FinalReport>,
    /// [player][k] cumulative frame bytes per link, in neighbour order.
    pub wire: Vec<Vec<Vec<u64>>>,
    pub lateness_us: Vec<i64>,
    pub coordinator_lateness_us: Vec<i64>,
    pub refused_registrations: u64,
    pub startup_seconds: f64,
    pub tick_wall_seconds: f64,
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

type Inbox = mpsc::UnboundedReceiver<(u32, Result<ToCoordinator, TransportError>)>;

impl Coordinator {
    pub async fn bind(addr: &str) -> std::io::Result<Self> {
        Ok(Self { listener: Listener::bind(addr).await? })
    }

    pub fn local_addr(&self) -> std::io::Result<std::net::SocketAddr> {
        self.listener.local_addr()
    }

    pub async fn run(self, cfg: CoordinatorConfig) -> Result<NetRun, CoordError> {
        let started = Instant::now();
        let own_addr = self.listener.local_addr()?.to_string();
        let sc = &cfg.scenario;
        let big_n = sc.graph.players() as u32;
        let secret: Arc<[u8]> = cfg.secret.clone().into();
        let refused = Arc::new(AtomicU64::new(0));
        let open = Arc::new(AtomicBool::new(true));
        let (reg_tx, mut reg_rx) = mpsc::channel::<Registered>(64);
        let acceptor = tokio::spawn(accept_registrations(self.listener, big_n, secret.clone(), reg_tx, refused.clone(), open.clone()));

        let mut slots: Vec<Option<Registered>> = (0..big_n).map(|_| None).collect();
        while slots.iter().any(Option::is_none) {
            let r = tokio::time::timeout(Duration::from_secs(120), reg_rx.recv()).await.map_err(|_| CoordError::Timeout {
                what: format!(
                    "players {:?} to register",
                    slots.iter().enumerate().filter(|s| s.1.is_none()).map(|s| s.0 + 1).collect::<Vec<_>>()
                ),
            })?;
            let Some(mut r) = r else { break };
            let slot = &mut slots[(r.id - 1) as usize];
            if slot.is_some() {
                refused.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(id = r.id, "second registration for the same id refused");
                let _ = r.writer.send(&ToPlayer::Refused { reason: format!("player {} is already registered", r.id) }).await;
                continue;
            }
            tracing::info!(id = r.id, listen = %r.listen, pid = r.pid, "player registered");
            *slot = Some(r);
        }
        open.store(false, Ordering::Relaxed);
        let regs: Vec<Registered> = slots.into_iter().map(|s| s.expect("all registered")).collect();
        let addrs: Vec<String> = regs.iter().map(|r| r.listen.clone()).collect();
        let pids: Vec<u32> = regs.iter().map(|r| r.pid).collect();

        let (in_tx, mut inbox) = mpsc::unbounded_channel();
        let mut writers = Vec::new();
        for r in regs {
            let me = (r.id - 1) as usize;
            let peers = sc.graph.neighbors(me).iter().map(|&(j, _)| PeerInfo { id: j as u32 + 1, addr: addrs[j].clone() }).collect();
            let welcome = Welcome {
                mac: proto::mac(&secret, "welcome", &[&r.nonce, &r.id.to_be_bytes()]),
                scenario: sc.text.clone(),
                source: sc.source.clone(),
                digest: sc.digest(),
                peers,
                clock: cfg.clock,
                time_scale: cfg.time_scale,
                telemetry_every: cfg.telemetry_every,
                history: cfg.history,
            };
            let mut w = r.writer;
            w.send(&ToPlayer::Welcome(Box::new(welcome))).await.map_err(|e| lost(r.id, 0, e))?;
            writers.push(w);
            tokio::spawn(forward(r.id, r.reader, in_tx.clone()));
        }
        drop(in_tx);

        let mut ready = 0;
        while ready < big_n {
            match tokio::time::timeout(Duration::from_secs(120), inbox.recv()).await {
                Ok(Some((_, Ok(ToCoordinator::Ready { .. })))) => ready += 1,
                Ok(Some((id, Ok(ToCoordinator::Failed { reason })))) => return Err(CoordError::PlayerFailed { id, reason }),
                Ok(Some((id, Err(e)))) => return Err(lost(id, 0, e)),
                Ok(Some((id, Ok(other)))) => tracing::warn!(id, ?other, "unexpected message before ready"),
                _ => return Err(CoordError::Timeout { what: "every player's links to come up".into() }),
            }
        }
        let startup_seconds = cfg.launched.unwrap_or(started).elapsed().as_secs_f64();
        if let Some(path) = &cfg.run_file {
            let players: Vec<_> =
                (0..big_n as usize).map(|i| serde_json::json!({ "id": i + 1, "pid": pids[i], "listen": addrs[i] })).collect();
            let doc = serde_json::json!({ "coordinator": own_addr, "coordinator_pid": std::process::id(), "digest": sc.digest(), "players": players });
            std::fs::write(path, serde_json::to_string_pretty(&doc).expect("json") + "\n")?;
        }
        tracing::info!(startup_seconds, "all players ready");

        let mut run = Run::new(&cfg, big_n as usize);
        let tick_started = Instant::now();
        run.ticks(&mut writers, &mut inbox).await?;
        let ticks = sc.ticks();
        broadcast(&mut writers, &ToPlayer::Finish { ticks }, ticks).await?;
        let mut finals: Vec<Option<FinalReport>> = (0..big_n).map(|_| None).collect();
        while finals.iter().any(Option::is_none) {
            match tokio::time::timeout(Duration::from_secs(60), inbox.recv()).await {
                Ok(Some((id, Ok(ToCoordinator::Final(f))))) => finals[(id - 1) as usize] = Some(*f),
                Ok(Some((_, Ok(ToCoordinator::Sample(s))))) => run.sample(*s),
                Ok(Some((id, Ok(ToCoordinator::Failed { reason })))) => return Err(CoordError::PlayerFailed { id, reason }),
                Ok(Some((id, Err(e)))) => return Err(lost(id, ticks, e)),
                Ok(Some(_)) => {}
                _ => return Err(CoordError::Timeout { what: "final reports".into() }),
            }
        }
        let tick_wall_seconds = tick_started.elapsed().as_secs_f64();
        drop(writers);
        acceptor.abort();
        let finals: Vec<FinalReport> = finals.into_iter().map(|f| f.expect("all reported")).collect();
        let record = run.record(sc, &finals, started.elapsed().as_secs_f64());
        Ok(NetRun {
            record,
            finals,
            wire: run.wire,
            lateness_us: run.lateness,
            coordinator_lateness_us: run.coord_lateness,
            refused_registrations: refused.load(Ordering::Relaxed),
            startup_seconds,
            tick_wall_seconds,
            pids,
        })
    }
}

fn lost(id: u32, tick: u64, e: TransportError) -> CoordError {
    CoordError::PlayerLost { id, tick, reason: e.to_string() }
}

async fn forward(id: u32, mut r: Reader, tx: mpsc::UnboundedSender<(u32, Result<ToCoordinator, TransportError>)>) {
    loop {
        let m = r.recv::<ToCoordinator>().await;
        let end = m.is_err();
        if tx.send((id, m)).is_err() || end {
            return;
        }
    }
}

async fn broadcast(writers: &mut [Writer], msg: &ToPlayer, tick: u64) -> Result<(), CoordError> {
    for (i, w) in writers.iter_mut().enumerate() {
        w.send(msg).await.map_err(|e| lost(i as u32 + 1, tick, e))?;
    }
    Ok(())
}

/// Challenges every connection; authenticated registrations go to the coordinator, the rest are
/// refused with a log line and counted. After registration closes, everything is refused.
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
                        "registration is closed: the run has all its players".to_string()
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

/// Tick-phase state: telemetry as it arrives.
struct Run<'a> {
    cfg: &'a CoordinatorConfig,
    samples: Vec<Vec<Option<Sample>>>,
    wire: Vec<Vec<Vec<u64>>>,
    lateness: Vec<i64>,
    coord_lateness: Vec<i64>,
    bar: ProgressBar,
}

impl<'a> Run<'a> {
    fn new(cfg: &'a CoordinatorConfig, big_n: usize) -> Self {
        let ticks = cfg.scenario.ticks();
        let bar = if cfg.progress { ProgressBar::new(ticks) } else { ProgressBar::hidden() };
        bar.set_style(ProgressStyle::with_template("{bar:30} tick {pos}/{len} {msg} {elapsed}").expect("static template"));
        Self {
            cfg,
            samples: vec![vec![None; ticks as usize]; big_n],
            wire: vec![Vec::new(); big_n],
            lateness: Vec::new(),
            coord_lateness: Vec::new(),
            bar,
        }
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
        let secs = (k + 1) as f64 * self.cfg.scenario.period;
        let msg = match errs {
            Some(e) => format!("error {:.3e}, {:.1} bit/s on the wire (all links)", total_error(&e), bits as f64 * 8.0 / secs),
            None => String::new(),
        };
        self.bar.set_position(k + 1);
        self.bar.set_message(msg);
    }

    fn handle(&mut self, id: u32, m: Result<ToCoordinator, TransportError>, tick: u64) -> Result<Option<u64>, CoordError> {
        match m {
            Ok(ToCoordinator::Sample(s)) => self.sample(*s),
            Ok(ToCoordinator::Done { k }) => return Ok(Some(k)),
            Ok(ToCoordinator::Failed { reason }) => return Err(CoordError::PlayerFailed { id, reason }),
            Ok(other) => tracing::warn!(id, ?other, "unexpected message during ticks"),
            Err(e) => return Err(lost(id, tick, e)),
        }
        Ok(None)
    }

    async fn ticks(&mut self, writers: &mut [Writer], inbox: &mut Inbox) -> Result<(), CoordError> {
        let sc = &self.cfg.scenario;
        let ticks = sc.ticks();
        let big_n = writers.len();
        let start = tokio::time::Instant::now();
        let wall_period = sc.period / self.cfg.time_scale;
        for k in 0..ticks {
            match self.cfg.clock {
                ClockMode::Lockstep => {
                    broadcast(writers, &ToPlayer::Tick { k }, k).await?;
                    self.resets(writers, k).await?;
                    let mut done = 0;
                    while done < big_n {
                        let (id, m) = inbox.recv().await.ok_or_else(|| CoordError::Timeout { what: "players".into() })?;
                        if self.handle(id, m, k)? == Some(k) {
                            done += 1;
                        }
                    }
                }
                ClockMode::Realtime => {
                    let due = start + Duration::from_secs_f64(k as f64 * wall_period);
                    loop {
                        tokio::select! {
                            _ = tokio::time::sleep_until(due) => break,
                            m = inbox.recv() => {
                                let (id, m) = m.ok_or_else(|| CoordError::Timeout { what: "players".into() })?;
                                self.handle(id, m, k)?;
                            }
                        }
                    }
                    self.coord_lateness.push((tokio::time::Instant::now() - due).as_micros() as i64);
                    broadcast(writers, &ToPlayer::Tick { k }, k).await?;
                    self.resets(writers, k).await?;
                }
            }
            self.show(k);
        }
        if self.cfg.clock == ClockMode::Realtime {
            // Let the last period run out before the final sample.
            let due = start + Duration::from_secs_f64(ticks as f64 * wall_period);
            loop {
                tokio::select! {
                    _ = tokio::time::sleep_until(due) => break,
                    m = inbox.recv() => {
                        let (id, m) = m.ok_or_else(|| CoordError::Timeout { what: "players".into() })?;
                        self.handle(id, m, ticks)?;
                    }
                }
            }
        }
        self.bar.finish_and_clear();
        Ok(())
    }

    /// Link resets due at tick k, sent right behind the tick so frames are in flight when the
    /// link drops: the reconnect then has something to replay.
    async fn resets(&self, writers: &mut [Writer], k: u64) -> Result<(), CoordError> {
        for r in self.cfg.resets.iter().filter(|r| r.at == k) {
            if let Some(w) = writers.get_mut((r.player - 1) as usize) {
                tracing::info!(player = r.player, peer = r.peer, k, "resetting link");
                w.send(&ToPlayer::ResetLink { peer: r.peer }).await.map_err(|e| lost(r.player, k, e))?;
            }
        }
        Ok(())
    }

    fn record(&self, sc: &Scenario, finals: &[FinalReport], wall: f64) -> RunRecord {
        let mut traj = Trajectory::default();
        let ticks = sc.ticks();
        let every = self.cfg.telemetry_every.max(1);
        for k in (0..ticks).step_by(every as usize) {
            let row: Option<Vec<&Sample>> = self.samples.iter().map(|v| v[k as usize].as_ref()).collect();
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
        RunRecord {
            trajectory: traj,
            edges,
            saturations: finals.iter().map(|f| f.stats.saturations).sum(),
            final_states: finals.iter().map(|f| f.state.clone()).collect(),
            ticks,
            wall_seconds: wall,
            rk4_step_check: None,
        }
    }
}
