//! A player process: registers with the coordinator, opens one link per graph edge and drives the
//! sans-IO [`Player`] from ticks and frames. Everything the player computes comes from those two
//! inputs and their times, so in lockstep the result is the simulator's, bit for bit.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use thiserror::Error;
use tokio::sync::mpsc;

use super::link::{accept_loop, Link, LinkCmd, LinkEvent, LinkHandles, LinkSpec, LinkStart, OutFrame, Refusals, Route};
use super::proto::{
    self, Checkpoint, ClockMode, CopyDigest, FinalReport, LinkFault, LinkReport, Nonce, Sample, ToCoordinator, ToPlayer, Welcome,
    PROTOCOL_VERSION,
};
use super::transport::{self, Listener, Reader, TransportError, Writer};
use super::{peak_rss_kb, random_bytes};
use crate::core::ne;
use crate::player::{Arrival, Player, Rebuild};
use crate::scenario::{Mode, Scenario};
use crate::sim::player_config;

#[derive(Debug, Error)]
pub enum NodeError {
    #[error("player {id}: {msg}")]
    Setup { id: u32, msg: String },
    #[error("player {id}: control connection: {source}")]
    Control { id: u32, source: TransportError },
}

pub struct NodeArgs {
    pub id: u32,
    pub coordinator: String,
    pub listen: String,
    pub secret: Vec<u8>,
    /// How long to keep trying the coordinator (it may start after us under Slurm).
    pub connect_timeout: Duration,
    /// Write a checkpoint here after every tick, and restore x^i from it after a restart.
    pub checkpoint: Option<std::path::PathBuf>,
}

struct Node {
    id: u32,
    player: Player,
    welcome: Welcome,
    ctl: Writer,
    /// Neighbours in the player's (sorted) order, 1-based, with their link handles.
    links: Vec<(u32, LinkHandles)>,
    index: HashMap<u32, usize>,
    /// Receive-side audit per link, merged into the link's report at the end.
    recv: Vec<LinkReport>,
    decode_errors: u64,
    current: Option<u64>,
    done_sent: Option<u64>,
    tick_at: Option<Instant>,
    schedule_start: Option<Instant>,
    ticks: u64,
    checkpoint: Option<std::path::PathBuf>,
    /// The tick at which each link's previous frame was applied.
    last_arrival: Vec<Option<u64>>,
}

fn checkpoint_path(dir: &std::path::Path, id: u32) -> std::path::PathBuf {
    dir.join(format!("player-{id}.ckpt"))
}

fn read_checkpoint(dir: &std::path::Path, id: u32) -> Option<Checkpoint> {
    let bytes = std::fs::read(checkpoint_path(dir, id)).ok()?;
    proto::decode_prefixed::<Checkpoint>(&bytes).ok().filter(|c| c.id == id)
}

async fn connect_retry(addr: &str, limit: Duration) -> Result<(Reader, Writer), std::io::Error> {
    let start = Instant::now();
    loop {
        match transport::connect(addr).await {
            Ok(c) => return Ok(c),
            Err(e) if start.elapsed() > limit => return Err(e),
            Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
}

pub async fn run(args: NodeArgs) -> Result<(), NodeError> {
    let id = args.id;
    let setup = |msg: String| NodeError::Setup { id, msg };
    let ctl_err = |source| NodeError::Control { id, source };
    let listener = Listener::bind(&args.listen).await.map_err(|e| setup(format!("bind {}: {e}", args.listen)))?;
    let listen = listener.local_addr().map_err(|e| setup(e.to_string()))?.to_string();
    let (mut cr, mut cw) = connect_retry(&args.coordinator, args.connect_timeout)
        .await
        .map_err(|e| setup(format!("coordinator {}: {e}", args.coordinator)))?;

    let nonce_c = match cr.recv_timeout::<ToPlayer>(Duration::from_secs(30)).await.map_err(ctl_err)? {
        ToPlayer::Challenge { version, nonce } if version == PROTOCOL_VERSION => nonce,
        ToPlayer::Challenge { version, .. } => {
            return Err(setup(format!("coordinator speaks protocol {version}, this player {PROTOCOL_VERSION}")))
        }
        other => return Err(setup(format!("expected Challenge, got {other:?}"))),
    };
    let nonce_p: Nonce = random_bytes();
    let mac = proto::mac(&args.secret, "register", &[&nonce_c, &id.to_be_bytes(), listen.as_bytes()]);
    cw.send(&ToCoordinator::Register {
        version: PROTOCOL_VERSION,
        id,
        listen: listen.clone(),
        pid: std::process::id(),
        nonce: nonce_p,
        mac,
    })
    .await
    .map_err(ctl_err)?;
    let welcome = match cr.recv().await.map_err(ctl_err)? {
        ToPlayer::Welcome(w) => *w,
        ToPlayer::Refused { reason } => return Err(setup(format!("coordinator refused registration: {reason}"))),
        other => return Err(setup(format!("expected Welcome, got {other:?}"))),
    };
    if !proto::verify(&args.secret, "welcome", &[&nonce_p, &id.to_be_bytes()], &welcome.mac) {
        return Err(setup("the coordinator failed HMAC authentication".into()));
    }
    let sc = Scenario::from_str(&welcome.scenario, &welcome.source, &[]).map_err(|e| setup(e.to_string()))?;
    if sc.digest() != welcome.digest {
        return Err(setup("scenario text does not match its digest".into()));
    }
    if sc.mode == Mode::Continuous {
        return Err(setup("mode = continuous has no messages to send; use qnash sim".into()));
    }
    let me = (id - 1) as usize;
    if me >= sc.graph.players() {
        return Err(setup(format!("id {id} is outside 1..={}", sc.graph.players())));
    }
    let eq = ne::solve(sc.game(), &sc.init[0]).map_err(|e| setup(e.to_string()))?;
    let mut cfg = player_config(&sc, me, &eq.ne, sc.mode);
    if welcome.clock == ClockMode::Realtime {
        cfg.refresh_after = Some(welcome.refresh_after);
    }
    let codec = cfg.codec.clone();
    let mut player = Player::new(cfg, sc.init[me].clone());
    let mut starts: HashMap<u32, LinkStart> = HashMap::new();
    if let Some(r) = &welcome.recovery {
        for (peer, s) in &r.peers {
            starts.insert(*peer, LinkStart { recv_next: s.next_k, produced: r.own.next_k, latest: Some(r.own.clone()) });
        }
        let checkpoint = args.checkpoint.as_deref().and_then(|p| read_checkpoint(p, id)).filter(|c| c.own == r.own).map(|c| c.x);
        if checkpoint.is_some() {
            tracing::warn!(id, "restarted: x^i restored from the on-disk checkpoint");
        }
        let rebuild = Rebuild {
            own: r.own.clone(),
            checkpoint,
            peers: r.peers.iter().map(|(p, s)| ((*p - 1) as usize, s.clone())).collect(),
            next_tick: r.next_tick,
            time: r.time,
        };
        player.rebuild(rebuild).map_err(|e| setup(e.to_string()))?;
        tracing::warn!(id, next_tick = r.next_tick, own_next_k = r.own.next_k, "restarted: state rebuilt from the neighbours' copies");
    }
    tracing::info!(id, listen, digest = %sc.digest(), "registered");

    let (ev_tx, mut events) = mpsc::unbounded_channel();
    let refusals = Arc::new(Refusals::default());
    let secret: Arc<[u8]> = args.secret.into();
    let mut links = Vec::new();
    let mut routes = HashMap::new();
    for &(j, _) in sc.graph.neighbors(me) {
        let peer = j as u32 + 1;
        let addr = welcome
            .peers
            .iter()
            .find(|p| p.id == peer)
            .map(|p| p.addr.clone())
            .ok_or_else(|| setup(format!("no address for neighbour {peer}")))?;
        let spec = LinkSpec {
            me: id,
            peer,
            peer_addr: addr,
            secret: secret.clone(),
            digest: welcome.digest.clone(),
            codec: codec.clone(),
            history: welcome.history as usize,
            start: starts.remove(&peer).unwrap_or_default(),
        };
        let (link, handles) = Link::new(spec, ev_tx.clone(), refusals.clone());
        routes.insert(peer, Route { tx: handles.accepted.clone(), recv_next: handles.recv_next.clone() });
        links.push((peer, handles, tokio::spawn(link.run())));
    }
    drop(ev_tx);
    let acceptor = tokio::spawn(accept_loop(listener, id, welcome.digest.clone(), secret.clone(), routes, refusals.clone()));

    let mut up = std::collections::HashSet::new();
    // A restarted player in real time gets frames before all its links are up: keep them.
    let mut early = Vec::new();
    while up.len() < links.len() {
        match tokio::time::timeout(Duration::from_secs(60), events.recv()).await {
            Ok(Some(LinkEvent::Up { peer })) => {
                up.insert(peer);
            }
            Ok(Some(other)) => early.push(other),
            _ => {
                return Err(setup(format!(
                    "links to {:?} did not come up",
                    links.iter().map(|l| l.0).filter(|p| !up.contains(p)).collect::<Vec<_>>()
                )))
            }
        }
    }
    cw.send(&ToCoordinator::Ready { peers: up.len() as u32 }).await.map_err(ctl_err)?;
    tracing::info!(id, peers = up.len(), "all links up");

    let index = links.iter().enumerate().map(|(i, l)| (l.0, i)).collect();
    let recv = links.iter().map(|l| LinkReport { peer: l.0, ..Default::default() }).collect();
    let mut joins = Vec::new();
    let mut node = Node {
        id,
        player,
        welcome,
        ctl: cw,
        links: links
            .into_iter()
            .map(|(p, h, j)| {
                joins.push(j);
                (p, h)
            })
            .collect(),
        index,
        recv,
        decode_errors: 0,
        current: None,
        done_sent: None,
        tick_at: None,
        schedule_start: None,
        ticks: 0,
        checkpoint: args.checkpoint.clone(),
        last_arrival: Vec::new(),
    };
    node.last_arrival = vec![None; node.links.len()];
    for ev in early {
        node.on_link(ev);
    }
    let finish = node.event_loop(&mut cr, &mut events).await?;
    // Realtime: frames of the last ticks may still be in flight; apply them before reporting.
    let drain_until = Instant::now() + Duration::from_secs(5);
    while !node.all_received(finish) && Instant::now() < drain_until {
        match tokio::time::timeout_at(drain_until.into(), events.recv()).await {
            Ok(Some(ev)) => node.on_link(ev),
            _ => break,
        }
    }
    node.player.advance_to(finish as f64 * node.player.config().period);
    let reports: Vec<Arc<Mutex<LinkReport>>> = node.links.iter().map(|l| l.1.report.clone()).collect();
    node.links.clear();
    for j in joins {
        let _ = tokio::time::timeout(Duration::from_secs(2), j).await;
    }
    acceptor.abort();
    let links = reports
        .iter()
        .zip(&node.recv)
        .map(|(r, recv)| {
            let mut l = r.lock().expect("report lock").clone();
            l.frames_applied = recv.frames_applied;
            l.frames_duplicated = recv.frames_duplicated;
            l.frames_out_of_order = recv.frames_out_of_order;
            l.late_frames = recv.late_frames;
            l.frames_skipped_by_resync = recv.frames_skipped_by_resync;
            l
        })
        .collect();
    let report = FinalReport {
        id,
        state: node.player.state().to_vec(),
        error: node.player.error(),
        stats: node.player.stats().clone(),
        links,
        peak_rss_kb: peak_rss_kb(),
        bad_handshakes: refusals.bad_handshakes.load(Ordering::Relaxed),
        auth_failures: refusals.auth_failures.load(Ordering::Relaxed),
        decode_errors: node.decode_errors,
        telemetry_bytes: node.ctl.bytes_written(),
        own: node.own_digest(),
        copies: node.copy_digests(),
    };
    node.ctl.send(&ToCoordinator::Final(Box::new(report))).await.map_err(ctl_err)?;
    // Wait for the coordinator to hang up, so our Final is read before the socket closes.
    let _ = tokio::time::timeout(Duration::from_secs(10), cr.recv::<ToPlayer>()).await;
    tracing::info!(id, "finished");
    Ok(())
}

impl Node {
    fn own_digest(&self) -> CopyDigest {
        let (next_k, digest) = self.player.own_digest();
        CopyDigest { next_k, digest }
    }

    fn copy_digests(&self) -> Vec<(u32, CopyDigest)> {
        self.player.copy_digests().into_iter().map(|(j, next_k, digest)| (j as u32 + 1, CopyDigest { next_k, digest })).collect()
    }

    fn period(&self) -> f64 {
        self.player.config().period
    }

    /// Simulated time now: the sampling instant of the last tick plus the wall time since,
    /// scaled, and never past the next sampling instant (whose tick has not been processed).
    fn sim_now(&self) -> f64 {
        match (self.current, self.tick_at) {
            (Some(k), Some(at)) => {
                let t = k as f64 * self.period() + at.elapsed().as_secs_f64() * self.welcome.time_scale;
                t.min((k + 1) as f64 * self.period())
            }
            _ => 0.0,
        }
    }

    fn all_received(&self, ticks: u64) -> bool {
        self.links.iter().all(|(p, _)| self.player.peer_next_k((*p - 1) as usize).is_some_and(|k| k >= ticks))
    }

    async fn event_loop(&mut self, cr: &mut Reader, events: &mut mpsc::UnboundedReceiver<LinkEvent>) -> Result<u64, NodeError> {
        let id = self.id;
        loop {
            tokio::select! {
                msg = cr.recv::<ToPlayer>() => {
                    let msg = msg.map_err(|source| NodeError::Control { id, source })?;
                    match msg {
                        ToPlayer::Tick { k } => self.on_tick(k).await?,
                        ToPlayer::Finish { ticks } => {
                            for (_, h) in &self.links {
                                let _ = h.cmds.send(LinkCmd::Finishing);
                            }
                            return Ok(ticks);
                        }
                        ToPlayer::ResetLink { peer } => match self.index.get(&peer) {
                            Some(&i) => {
                                tracing::info!(peer, "resetting link on request");
                                let _ = self.links[i].1.cmds.send(LinkCmd::Reset);
                            }
                            None => tracing::warn!(peer, "reset asked for a link this player does not have"),
                        },
                        ToPlayer::LinkFault { peer, fault } => match self.index.get(&peer) {
                            Some(&i) => {
                                let cmd = match fault {
                                    LinkFault::Cut { ms } => LinkCmd::Cut(Duration::from_millis(ms)),
                                    LinkFault::Delay { hold_ms, lasting_ms } => {
                                        LinkCmd::Delay { hold: Duration::from_secs_f64(hold_ms / 1e3), lasting: Duration::from_millis(lasting_ms) }
                                    }
                                };
                                let _ = self.links[i].1.cmds.send(cmd);
                            }
                            None => tracing::warn!(peer, "fault asked for a link this player does not have"),
                        },
                        ToPlayer::ShareState { of } => {
                            let Some(copy) = self.player.peer_state((of - 1) as usize) else {
                                tracing::warn!(of, "asked to share the state of a non-neighbour");
                                continue;
                            };
                            let own = self.player.own_state();
                            self.ctl.send(&ToCoordinator::StateShare { of, copy, own }).await.map_err(|source| NodeError::Control { id, source })?;
                        }
                        ToPlayer::PeerMoved { peer, addr } => {
                            if let Some(&i) = self.index.get(&peer) {
                                let _ = self.links[i].1.cmds.send(LinkCmd::Redirect(addr));
                            }
                        }
                        other => tracing::warn!(?other, "unexpected control message"),
                    }
                }
                ev = events.recv() => match ev {
                    Some(ev) => self.on_link(ev),
                    None => return Err(NodeError::Setup { id, msg: "all links ended".into() }),
                },
            }
            self.maybe_done().await?;
        }
    }

    async fn on_tick(&mut self, k: u64) -> Result<(), NodeError> {
        let now = Instant::now();
        let lateness_us = match self.welcome.clock {
            ClockMode::Realtime => {
                let start = *self.schedule_start.get_or_insert(now);
                let due = start + Duration::from_secs_f64(k as f64 * self.period() / self.welcome.time_scale);
                Some(if now >= due { (now - due).as_micros() as i64 } else { -((due - now).as_micros() as i64) })
            }
            ClockMode::Lockstep => None,
        };
        if self.welcome.clock == ClockMode::Realtime && k > self.player.next_tick() && self.welcome.recovery.is_some() {
            tracing::warn!(k, expected = self.player.next_tick(), "restarted in real time: skipping the ticks missed while down");
            self.player.skip_to(k);
        }
        let out = self.player.on_tick(k, k as f64 * self.period()).map_err(|e| NodeError::Setup { id: self.id, msg: e.to_string() })?;
        self.current = Some(k);
        self.tick_at = Some(now);
        self.ticks = k + 1;
        if out.refresh.is_some() {
            tracing::warn!(k, "sustained saturation: refreshing every decoder at full precision");
        }
        // Snapshot before this tick's frame is handed over, so the count is every frame before k
        // (in lockstep all of them are written by now) and does not race the link's write of k.
        let wire_bytes: Vec<u64> = self.links.iter().map(|(_, h)| h.report.lock().expect("report lock").wire_frame_bytes).collect();
        let frame = OutFrame {
            k: out.stream_k,
            next_k: out.next_stream_k,
            bytes: out.frame.into(),
            payload_bits: out.payload_bits as u64,
            state: Arc::new(self.player.own_state()),
        };
        for (_, h) in &self.links {
            let _ = h.out.send(frame.clone());
        }
        let every = self.welcome.telemetry_every.max(1);
        let sample = Sample {
            id: self.id,
            k,
            error: self.player.error(),
            state: (k % every == 0).then(|| self.player.state().to_vec()),
            saturations: self.player.stats().saturations,
            wire_bytes,
            lateness_us,
            own: self.own_digest(),
            copies: self.copy_digests(),
            overhead_bytes: self
                .links
                .iter()
                .map(|(_, h)| {
                    let r = h.report.lock().expect("report lock");
                    r.handshake_bytes + r.replay_bytes + r.resync_bytes
                })
                .collect(),
        };
        self.ctl.send(&ToCoordinator::Sample(Box::new(sample))).await.map_err(|source| NodeError::Control { id: self.id, source })?;
        if let Some(dir) = &self.checkpoint {
            // Written after the tick's frame left, atomically (rename), not fsynced: it survives
            // the process, not the machine.
            let c = Checkpoint { id: self.id, x: self.player.state().to_vec(), time: self.player.time(), own: self.player.own_state() };
            let (path, tmp) = (checkpoint_path(dir, self.id), checkpoint_path(dir, self.id).with_extension("tmp"));
            if let Err(e) = std::fs::write(&tmp, proto::encode(&c)).and_then(|_| std::fs::rename(&tmp, &path)) {
                tracing::error!("checkpoint {}: {e}", path.display());
            }
        }
        Ok(())
    }

    async fn maybe_done(&mut self) -> Result<(), NodeError> {
        if self.welcome.clock != ClockMode::Lockstep {
            return Ok(());
        }
        if let Some(k) = self.current {
            if self.done_sent != Some(k) && self.player.tick_complete(k) {
                self.done_sent = Some(k);
                self.ctl.send(&ToCoordinator::Done { k }).await.map_err(|source| NodeError::Control { id: self.id, source })?;
            }
        }
        Ok(())
    }

    fn arrival(&self) -> Arrival {
        match self.welcome.clock {
            ClockMode::Lockstep => Arrival::Sampled,
            ClockMode::Realtime => Arrival::At(self.sim_now()),
        }
    }

    fn on_link(&mut self, ev: LinkEvent) {
        match ev {
            LinkEvent::Frame { peer, k, bytes } => {
                let Some(&i) = self.index.get(&peer) else { return };
                let from = (peer - 1) as usize;
                let expected = self.player.peer_next_k(from).unwrap_or(0);
                if k < expected {
                    self.recv[i].frames_duplicated += 1;
                    tracing::error!(peer, k, expected, "duplicate frame dropped");
                    return;
                }
                if k > expected {
                    self.recv[i].frames_out_of_order += 1;
                    tracing::error!(peer, k, expected, "frame beyond the expected k: frames were lost");
                    return;
                }
                let at = self.arrival();
                match self.player.on_frame(from, &bytes, at) {
                    Ok(_) => {
                        self.recv[i].frames_applied += 1;
                        // One frame per peer per tick: a frame that comes more than a tick after the
                        // previous one was late (stream positions may be offset from ticks after a
                        // restart or refresh, so compare arrivals, not k).
                        let tick = self.player.next_tick();
                        if self.last_arrival[i].is_some_and(|t| tick > t + 1) {
                            self.recv[i].late_frames += 1;
                        }
                        self.last_arrival[i] = Some(tick);
                    }
                    Err(e) => {
                        self.decode_errors += 1;
                        tracing::error!("{e}");
                    }
                }
            }
            LinkEvent::Resync { peer, resync } => {
                let at = self.arrival();
                if let Some(&i) = self.index.get(&peer) {
                    let expected = self.player.peer_next_k((peer - 1) as usize).unwrap_or(0);
                    self.recv[i].frames_skipped_by_resync += resync.next_k.saturating_sub(expected);
                }
                let next_k = resync.next_k;
                if let Err(e) = self.player.resync_peer((peer - 1) as usize, resync, at) {
                    tracing::error!("{e}");
                } else {
                    tracing::info!(peer, next_k, "decoder resynchronised at full precision");
                }
            }
            LinkEvent::Up { peer } => tracing::info!(peer, "link up"),
            LinkEvent::Down { peer, reason } => tracing::warn!(peer, %reason, "link down"),
        }
    }
}
