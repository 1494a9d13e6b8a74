//! A player process: registers with the coordinator, opens one link per graph edge and drives
//! the sans-IO [`NodeCore`] with control messages, link items and the time they arrive.
//! `register` finds the coordinator and builds the player; `machine` is the logic, `telemetry` its
//! rows and digests; `serve` is the event loop that moves bytes for it.

#[cfg(test)]
mod harness;
mod machine;
mod register;
mod serve;
mod telemetry;

pub use self::machine::{lateness_bucket, NodeCore, Output};
pub use register::{coordinator_address, resolve_id};

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use thiserror::Error;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use super::link::{accept_loop, Link, LinkEvent, LinkHandles, LinkSpec, LinkStart, Refusals, Route};
use super::proto::{ClockMode, FinalReport, LinkReport, ToCoordinator, ToPlayer, Welcome};
use super::transport::{Listener, Reader, TransportError};
use super::wire::Wire;
use super::{peak_rss_kb, timeouts};
use crate::core::id::PlayerId;
use crate::player::Player;

#[derive(Debug, Error)]
pub enum NodeError {
    #[error("player {id}: {msg}")]
    Setup { id: PlayerId, msg: String },
    #[error("player {id}: control connection: {source}")]
    Control { id: PlayerId, source: TransportError },
}

pub struct NodeArgs {
    pub id: PlayerId,
    pub coordinator: String,
    pub listen: String,
    pub secret: Vec<u8>,
    /// How long to keep trying the coordinator (it may start after us under Slurm).
    pub connect_timeout: Duration,
    /// Write a checkpoint here after every tick, and restore x^i from it after a restart.
    pub checkpoint: Option<PathBuf>,
}

/// The tasks that run a node's links, and what they report through.
struct Links {
    handles: Vec<(PlayerId, LinkHandles)>,
    joins: Vec<JoinHandle<()>>,
    acceptor: JoinHandle<()>,
    refusals: Arc<Refusals>,
    events: mpsc::UnboundedReceiver<LinkEvent>,
    /// The node's next tick, for lockstep resyncs.
    need: Arc<AtomicU64>,
}

pub async fn run(args: NodeArgs) -> Result<(), NodeError> {
    let id = args.id;
    let setup = |msg: String| NodeError::Setup { id, msg };
    let listener = Listener::bind(&args.listen).await.map_err(|e| setup(format!("bind {}: {e}", args.listen)))?;
    let listen = listener.local_addr().map_err(|e| setup(e.to_string()))?.to_string();
    let (cr, mut cw, welcome) = register::register(&args, &listen).await?;
    let built = register::build_player(&args, &welcome)?;
    tracing::info!(%id, listen, digest = %welcome.digest, "registered");
    let wire = Wire::new(built.player.config().codec.clone(), welcome.params.tag_bytes as usize);
    let mut links = open_links(&args, &welcome, &built.player, &wire, built.starts, listener)?;
    let early = links_up(id, &links.handles, &mut links.events).await?;
    let restarted = welcome.recovery.is_some();
    let mut core = NodeCore::new(built.player, welcome.params, wire, restarted, Instant::now());
    cw.send(&ToCoordinator::Ready { peers: links.handles.len() as u32 }).await.map_err(|source| NodeError::Control { id, source })?;
    tracing::info!(%id, peers = links.handles.len(), "all links up");
    let ctl = spawn_control_reader(cr);
    let mut shell = serve::Shell { id, ctl_out: cw, links, checkpoint: args.checkpoint.clone(), params: welcome.params };
    for ev in early {
        shell.on_link(&mut core, ev).map_err(|e| setup(e.to_string()))?;
    }
    let mut ctl = ctl;
    shell.serve(&mut core, &mut ctl).await?;
    let (report, mut cw) = shell.close(&mut core).await?;
    cw.send(&ToCoordinator::Final(Box::new(report))).await.map_err(|source| NodeError::Control { id, source })?;
    // Wait for the coordinator to hang up, so our Final is read before the socket closes.
    let _ = tokio::time::timeout(timeouts::HANG_UP, ctl.recv()).await;
    tracing::info!(%id, "finished");
    Ok(())
}

/// Reads the coordinator's messages into a channel, so the event loop can wait on them with
/// everything else; the channel closes with the connection's error.
fn spawn_control_reader(mut r: Reader) -> mpsc::UnboundedReceiver<Result<ToPlayer, TransportError>> {
    let (tx, rx) = mpsc::unbounded_channel();
    tokio::spawn(async move {
        loop {
            let m = r.recv::<ToPlayer>().await;
            let end = m.is_err();
            if tx.send(m).is_err() || end {
                return;
            }
        }
    });
    rx
}

/// One link task per neighbour, and the acceptor that routes authenticated connections to them.
fn open_links(
    args: &NodeArgs,
    welcome: &Welcome,
    player: &Player,
    wire: &Wire,
    mut starts: HashMap<PlayerId, LinkStart>,
    listener: Listener,
) -> Result<Links, NodeError> {
    let id = args.id;
    let (ev_tx, events) = mpsc::unbounded_channel();
    let refusals = Arc::new(Refusals::default());
    let secret: Arc<[u8]> = args.secret.clone().into();
    let need = Arc::new(AtomicU64::new(match welcome.params.clock {
        ClockMode::Lockstep => player.next_tick(),
        ClockMode::Realtime => u64::MAX,
    }));
    let (mut handles, mut joins, mut routes) = (Vec::new(), Vec::new(), HashMap::new());
    for &(peer, _) in &player.config().neighbors {
        let addr = welcome
            .peers
            .iter()
            .find(|p| p.id == peer)
            .map(|p| p.addr.clone())
            .ok_or_else(|| NodeError::Setup { id, msg: format!("no address for neighbour {peer}") })?;
        let spec = LinkSpec {
            me: id,
            peer,
            peer_addr: addr,
            secret: secret.clone(),
            digest: welcome.digest.clone(),
            wire: wire.clone(),
            history: welcome.params.history as usize,
            tag_every: if welcome.params.tag_bytes == 0 { 0 } else { welcome.params.tag_every as u64 },
            start: starts.remove(&peer).unwrap_or_default(),
            need: need.clone(),
        };
        let (link, h) = Link::new(spec, ev_tx.clone(), refusals.clone());
        routes.insert(peer, Route { tx: h.accepted.clone() });
        handles.push((peer, h));
        joins.push(tokio::spawn(link.run()));
    }
    let acceptor = tokio::spawn(accept_loop(listener, id, welcome.digest.clone(), secret, routes, refusals.clone()));
    Ok(Links { handles, joins, acceptor, refusals, events, need })
}

/// Waits until every link is up; items that come first (a restarted player in real time) are kept.
async fn links_up(
    id: PlayerId,
    handles: &[(PlayerId, LinkHandles)],
    events: &mut mpsc::UnboundedReceiver<LinkEvent>,
) -> Result<Vec<LinkEvent>, NodeError> {
    let mut up = HashSet::new();
    let mut early = Vec::new();
    let deadline = Instant::now() + timeouts::LINKS_UP;
    while up.len() < handles.len() {
        match tokio::time::timeout_at(deadline, events.recv()).await {
            Ok(Some(LinkEvent::Up { peer })) => {
                up.insert(peer);
            }
            Ok(Some(other)) => early.push(other),
            _ => {
                let missing: Vec<String> = handles.iter().map(|l| l.0).filter(|p| !up.contains(p)).map(|p| p.to_string()).collect();
                return Err(NodeError::Setup {
                    id,
                    msg: format!("links to {} did not come up within {:?}", missing.join(", "), timeouts::LINKS_UP),
                });
            }
        }
    }
    Ok(early)
}

impl Links {
    /// Ends every link task and merges their send-side counters with the core's receive side.
    async fn close(self, recv: Vec<crate::net::proto::LinkStats>) -> (Vec<LinkReport>, Arc<Refusals>) {
        let reports: Vec<(PlayerId, _)> = self.handles.iter().map(|(p, h)| (*p, h.report.clone())).collect();
        drop(self.handles);
        for j in self.joins {
            let _ = tokio::time::timeout(timeouts::LINK_CLOSE, j).await;
        }
        self.acceptor.abort();
        let merged = reports
            .into_iter()
            .zip(recv)
            .map(|((peer, r), recv)| {
                let mut l = r.lock().expect("link stats lock").clone();
                l.frames_applied = recv.frames_applied;
                l.states_applied = recv.states_applied;
                l.frames_duplicated = recv.frames_duplicated;
                l.frames_out_of_order = recv.frames_out_of_order;
                l.superseded_by_resync = recv.superseded_by_resync;
                l.lateness_ticks = recv.lateness_ticks;
                LinkReport { peer, stats: l }
            })
            .collect();
        (merged, self.refusals)
    }
}

/// The final report, from the core's counts and the links'.
fn final_report(
    id: PlayerId,
    core: &NodeCore,
    closing: machine::Closing,
    links: Vec<LinkReport>,
    refusals: &Refusals,
    telemetry_bytes: u64,
) -> FinalReport {
    FinalReport {
        id,
        state: core.player().state().to_vec(),
        error: core.player().error(),
        stats: core.player().stats().clone(),
        links,
        peak_rss_kb: peak_rss_kb(),
        bad_handshakes: refusals.bad_handshakes.load(Ordering::Relaxed),
        auth_failures: refusals.auth_failures.load(Ordering::Relaxed),
        decode_errors: core.decode_errors,
        telemetry_bytes,
        own: closing.own,
        copies: closing.copies,
        overruns: closing.overruns,
        tick_span_s: closing.tick_span_s,
        ticks_processed: closing.ticks_processed,
    }
}
