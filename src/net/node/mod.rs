//! A player process: registers with the coordinator, opens one link per graph edge and drives the
//! sans-IO [`Player`] from ticks and frames. Everything the player computes comes from those two
//! inputs and their times, so in lockstep the result is the simulator's, bit for bit.
//! `register` finds the coordinator and builds the player; `serve` is the event loop.

mod register;
mod serve;

pub use register::{coordinator_address, resolve_id};

use std::collections::{HashMap, HashSet};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use thiserror::Error;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use super::link::{accept_loop, Link, LinkEvent, LinkHandles, LinkSpec, LinkStart, Refusals, Route};
use super::proto::{CopyDigest, FinalReport, LinkReport, LinkStats, ToCoordinator, ToPlayer, Welcome};
use super::transport::{Listener, TransportError, Writer};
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

/// The running player: its state machine, its control connection and its links.
struct Node {
    id: PlayerId,
    player: Player,
    welcome: Welcome,
    ctl: Writer,
    /// Neighbours in the player's (sorted) order, with their link handles.
    links: Vec<(PlayerId, LinkHandles)>,
    index: HashMap<PlayerId, usize>,
    /// Receive-side audit per link, merged into the link's report at the end.
    recv: Vec<LinkStats>,
    decode_errors: u64,
    current: Option<u64>,
    done_sent: Option<u64>,
    tick_at: Option<Instant>,
    schedule_start: Option<Instant>,
    checkpoint: Option<PathBuf>,
    /// The tick at which each link's previous frame was applied.
    last_arrival: Vec<Option<u64>>,
}

/// The tasks that run a node's links, and what they report through.
struct Links {
    joins: Vec<JoinHandle<()>>,
    acceptor: JoinHandle<()>,
    refusals: Arc<Refusals>,
    events: mpsc::UnboundedReceiver<LinkEvent>,
}

pub async fn run(args: NodeArgs) -> Result<(), NodeError> {
    let id = args.id;
    let setup = |msg: String| NodeError::Setup { id, msg };
    let listener = Listener::bind(&args.listen).await.map_err(|e| setup(format!("bind {}: {e}", args.listen)))?;
    let listen = listener.local_addr().map_err(|e| setup(e.to_string()))?.to_string();
    let (mut cr, cw, welcome) = register::register(&args, &listen).await?;
    let built = register::build_player(&args, &welcome)?;
    tracing::info!(%id, listen, digest = %welcome.digest, "registered");
    let (handles, mut links) = open_links(&args, &welcome, &built.player, built.starts, listener)?;
    let early = links_up(id, &handles, &mut links.events).await?;
    let mut node = Node::new(id, built.player, welcome, cw, handles, args.checkpoint.clone());
    node.send(&ToCoordinator::Ready { peers: node.links.len() as u32 }).await?;
    tracing::info!(%id, peers = node.links.len(), "all links up");
    for ev in early {
        node.on_link(ev);
    }
    let finish = node.serve(&mut cr, &mut links.events).await?;
    node.drain(finish, &mut links.events).await;
    let report = node.close(links).await;
    node.send(&ToCoordinator::Final(Box::new(report))).await?;
    // Wait for the coordinator to hang up, so our Final is read before the socket closes.
    let _ = tokio::time::timeout(timeouts::HANG_UP, cr.recv::<ToPlayer>()).await;
    tracing::info!(%id, "finished");
    Ok(())
}

/// One link task per neighbour, and the acceptor that routes authenticated connections to them.
fn open_links(
    args: &NodeArgs,
    welcome: &Welcome,
    player: &Player,
    mut starts: HashMap<PlayerId, LinkStart>,
    listener: Listener,
) -> Result<(Vec<(PlayerId, LinkHandles)>, Links), NodeError> {
    let id = args.id;
    let (ev_tx, events) = mpsc::unbounded_channel();
    let refusals = Arc::new(Refusals::default());
    let secret: Arc<[u8]> = args.secret.clone().into();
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
            codec: player.config().codec.clone(),
            history: welcome.history as usize,
            start: starts.remove(&peer).unwrap_or_default(),
        };
        let (link, h) = Link::new(spec, ev_tx.clone(), refusals.clone());
        routes.insert(peer, Route { tx: h.accepted.clone(), recv_next: h.recv_next.clone() });
        handles.push((peer, h));
        joins.push(tokio::spawn(link.run()));
    }
    let acceptor = tokio::spawn(accept_loop(listener, id, welcome.digest.clone(), secret, routes, refusals.clone()));
    Ok((handles, Links { joins, acceptor, refusals, events }))
}

/// Waits until every link is up; frames that come first (a restarted player in real time) are kept.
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

impl Node {
    fn new(
        id: PlayerId,
        player: Player,
        welcome: Welcome,
        ctl: Writer,
        links: Vec<(PlayerId, LinkHandles)>,
        checkpoint: Option<PathBuf>,
    ) -> Self {
        let index = links.iter().enumerate().map(|(i, l)| (l.0, i)).collect();
        let n = links.len();
        Self {
            id,
            player,
            welcome,
            ctl,
            links,
            index,
            recv: vec![LinkStats::default(); n],
            decode_errors: 0,
            current: None,
            done_sent: None,
            tick_at: None,
            schedule_start: None,
            checkpoint,
            last_arrival: vec![None; n],
        }
    }

    async fn send(&mut self, msg: &ToCoordinator) -> Result<(), NodeError> {
        self.ctl.send(msg).await.map(|_| ()).map_err(|source| NodeError::Control { id: self.id, source })
    }

    fn own_digest(&self) -> CopyDigest {
        let (next_k, digest) = self.player.own_digest();
        CopyDigest { next_k, digest }
    }

    fn copy_digests(&self) -> Vec<(PlayerId, CopyDigest)> {
        self.player.copy_digests().into_iter().map(|(j, next_k, digest)| (j, CopyDigest { next_k, digest })).collect()
    }

    fn all_received(&self, ticks: u64) -> bool {
        self.links.iter().all(|(p, _)| self.player.peer_next_k(*p).is_some_and(|k| k >= ticks))
    }

    /// Real time: frames of the last ticks may still be in flight; apply them before reporting.
    async fn drain(&mut self, finish: u64, events: &mut mpsc::UnboundedReceiver<LinkEvent>) {
        let until = Instant::now() + timeouts::DRAIN;
        while !self.all_received(finish) && Instant::now() < until {
            match tokio::time::timeout_at(until, events.recv()).await {
                Ok(Some(ev)) => self.on_link(ev),
                _ => break,
            }
        }
        self.player.advance_to(self.player.config().sampling.time(finish));
    }

    /// Ends the links and gathers the final report.
    async fn close(&mut self, links: Links) -> FinalReport {
        let reports: Vec<(PlayerId, Arc<Mutex<LinkStats>>)> = self.links.iter().map(|l| (l.0, l.1.report.clone())).collect();
        self.links.clear();
        for j in links.joins {
            let _ = tokio::time::timeout(timeouts::LINK_CLOSE, j).await;
        }
        links.acceptor.abort();
        let merged = reports
            .iter()
            .zip(&self.recv)
            .map(|((peer, r), recv)| {
                let mut l = r.lock().expect("report lock").clone();
                l.frames_applied = recv.frames_applied;
                l.frames_duplicated = recv.frames_duplicated;
                l.frames_out_of_order = recv.frames_out_of_order;
                l.late_frames = recv.late_frames;
                l.frames_skipped_by_resync = recv.frames_skipped_by_resync;
                LinkReport { peer: *peer, stats: l }
            })
            .collect();
        FinalReport {
            id: self.id,
            state: self.player.state().to_vec(),
            error: self.player.error(),
            stats: self.player.stats().clone(),
            links: merged,
            peak_rss_kb: peak_rss_kb(),
            bad_handshakes: links.refusals.bad_handshakes.load(Ordering::Relaxed),
            auth_failures: links.refusals.auth_failures.load(Ordering::Relaxed),
            decode_errors: self.decode_errors,
            telemetry_bytes: self.ctl.bytes_written(),
            own: self.own_digest(),
            copies: self.copy_digests(),
        }
    }
}
