//! A player process: registers with the coordinator, opens one link per graph edge and drives
//! the sans-IO [`NodeCore`] with control messages, link items and the time they arrive.
//! `register` finds the coordinator and builds the player; `machine` is the logic, `telemetry`
//! its rows and digests; `serve` is the shell that moves bytes for it. Everything runs on one
//! thread: the shell sits in a `RefCell` that the link tasks and the control reader call into.

#[cfg(test)]
mod harness;
#[cfg(test)]
mod hostile;
mod machine;
mod register;
mod serve;
mod telemetry;

pub use self::machine::{lateness_bucket, NodeCore, Output};
pub use register::{coordinator_address, resolve_id};

use std::cell::RefCell;
use std::collections::HashMap;
use std::path::PathBuf;
use std::rc::Rc;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use thiserror::Error;
use tokio::task::JoinHandle;
use tokio::time::Instant;

use self::serve::Shell;
use super::link::{accept_loop, Link, LinkSpec, LinkStart, Refusals, Route};
use super::proto::{FinalReport, LinkReport, ToCoordinator, ToPlayer, Welcome};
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

/// Real time (and while draining): wake the core this often when nothing happens, so
/// telemetry goes out on time.
const IDLE_WAKE: Duration = Duration::from_millis(20);

type Shared = Rc<RefCell<Shell>>;

/// Runs a player to the end of the run; call it inside a `LocalSet` (its tasks share a thread).
pub async fn run(args: NodeArgs) -> Result<(), NodeError> {
    let id = args.id;
    let setup = |msg: String| NodeError::Setup { id, msg };
    let listener = Listener::bind(&args.listen).await.map_err(|e| setup(format!("bind {}: {e}", args.listen)))?;
    let listen = listener.local_addr().map_err(|e| setup(e.to_string()))?.to_string();
    let (cr, cw, welcome) = register::register(&args, &listen).await?;
    let built = register::build_player(&args, &welcome)?;
    let degree = built.player.config().neighbors.len();
    super::fdlimit::ensure(super::fdlimit::player_need(degree), &format!("a player with {degree} links"))
        .map_err(|e| setup(e.to_string()))?;
    tracing::info!(%id, listen, digest = %welcome.digest, "registered");
    let wire = Wire::new(built.player.config().codec.clone(), welcome.params.tag_bytes as usize);
    let specs = link_specs(&args, &welcome, &built.player, &wire, built.starts)?;
    let sides = specs.iter().map(LinkSpec::send_side).collect();
    let core = NodeCore::new(built.player, welcome.params, wire, welcome.recovery.is_some(), Instant::now());
    let shell: Shared = Rc::new(RefCell::new(Shell::new(id, core, sides, Rc::new(cw.shared()), args.checkpoint.clone())));
    let refusals = Arc::new(Refusals::default());
    let (joins, acceptor) = spawn_links(&shell, specs, listener, &args, &welcome.digest, &refusals);
    let writer = tokio::task::spawn_local(control_writer(shell.clone()));
    // Read control from the start: while our links come up, a neighbour may move (PeerMoved)
    // and a rejoining player may need our copies (ShareState).
    let reader = tokio::task::spawn_local(control_reader(shell.clone(), cr));
    wait_links_up(&shell, id).await?;
    let peers = shell.borrow().sides.len() as u32;
    shell.borrow_mut().report(&ToCoordinator::Ready { peers });
    tracing::info!(%id, peers, "all links up");
    let served = serve(&shell, id).await;
    let report = close(&shell, joins, acceptor, &refusals);
    if let Err(e) = served {
        reader.abort();
        writer.abort();
        return Err(e);
    }
    shell.borrow_mut().report(&ToCoordinator::Final(Box::new(report)));
    let flushed = drained(&shell).await;
    // Wait for the coordinator to hang up, so our Final is read before the socket closes.
    let _ = tokio::time::timeout(timeouts::HANG_UP, reader).await;
    writer.abort();
    flushed.map_err(setup)?;
    tracing::info!(%id, "finished");
    Ok(())
}

/// One link's setup per neighbour.
fn link_specs(
    args: &NodeArgs,
    welcome: &Welcome,
    player: &Player,
    wire: &Wire,
    mut starts: HashMap<PlayerId, LinkStart>,
) -> Result<Vec<LinkSpec>, NodeError> {
    let secret: Arc<[u8]> = args.secret.clone().into();
    player
        .config()
        .neighbors
        .iter()
        .map(|&(peer, _)| {
            let addr = welcome.peers.iter().find(|p| p.id == peer).map(|p| p.addr.clone());
            let addr = addr.ok_or_else(|| NodeError::Setup { id: args.id, msg: format!("no address for neighbour {peer}") })?;
            Ok(LinkSpec {
                me: args.id,
                peer,
                peer_addr: addr,
                secret: secret.clone(),
                digest: welcome.digest.clone(),
                wire: wire.clone(),
                history: welcome.params.history as usize,
                tag_every: if welcome.params.tag_bytes == 0 { 0 } else { welcome.params.tag_every as u64 },
                start: starts.remove(&peer).unwrap_or_default(),
            })
        })
        .collect()
}

/// One task per link, and the acceptor that routes authenticated connections to them.
fn spawn_links(
    shell: &Shared,
    specs: Vec<LinkSpec>,
    listener: Listener,
    args: &NodeArgs,
    digest: &str,
    refusals: &Arc<Refusals>,
) -> (Vec<JoinHandle<()>>, JoinHandle<()>) {
    let (mut joins, mut routes, mut cmds) = (Vec::new(), HashMap::new(), Vec::new());
    for (slot, spec) in specs.into_iter().enumerate() {
        let peer = spec.peer;
        let (link, h) = Link::new(shell.clone(), slot, spec, refusals.clone());
        routes.insert(peer, Route { tx: h.accepted });
        cmds.push(h.cmds);
        joins.push(tokio::task::spawn_local(link.run()));
    }
    shell.borrow_mut().links = cmds;
    let secret: Arc<[u8]> = args.secret.clone().into();
    let acceptor = tokio::spawn(accept_loop(listener, args.id, digest.to_string(), secret, routes, refusals.clone()));
    (joins, acceptor)
}

async fn wait_links_up(shell: &Shared, id: PlayerId) -> Result<(), NodeError> {
    let deadline = Instant::now() + timeouts::LINKS_UP;
    let news = shell.borrow().news.clone();
    loop {
        let missing: Vec<String> = {
            let s = shell.borrow();
            if let Some(msg) = &s.fatal {
                return Err(NodeError::Setup { id, msg: msg.clone() });
            }
            (0..s.sides.len()).filter(|i| !s.up.contains(i)).map(|i| s.core.peers()[i].to_string()).collect()
        };
        if missing.is_empty() {
            return Ok(());
        }
        if tokio::time::timeout_at(deadline, news.notified()).await.is_err() {
            return Err(NodeError::Setup {
                id,
                msg: format!("links to {} did not come up within {:?}", missing.join(", "), timeouts::LINKS_UP),
            });
        }
    }
}

/// Waits until the core finished its run (every neighbour's stream ended and was applied), a
/// callback failed, or the drain after the last tick passed its bound.
async fn serve(shell: &Shared, id: PlayerId) -> Result<(), NodeError> {
    let news = shell.borrow().news.clone();
    let mut drain_until = None;
    loop {
        {
            let s = shell.borrow();
            if let Some(msg) = &s.fatal {
                return Err(NodeError::Setup { id, msg: msg.clone() });
            }
            if s.core.finished() {
                return Ok(());
            }
            if s.core.ending() {
                drain_until.get_or_insert(Instant::now() + timeouts::DRAIN);
            }
        }
        if drain_until.is_some_and(|d| Instant::now() > d) {
            return Err(NodeError::Setup {
                id,
                msg: format!("neighbours' streams did not end within {:?} of the run's end", timeouts::DRAIN),
            });
        }
        let periodic = shell.borrow().realtime() || drain_until.is_some();
        tokio::select! {
            _ = news.notified() => {}
            _ = tokio::time::sleep(IDLE_WAKE), if periodic => shell.borrow_mut().wake(),
        }
    }
}

/// Reads the coordinator's messages into the core; a closed connection is fatal.
async fn control_reader(shell: Shared, mut r: Reader) {
    loop {
        match r.recv::<ToPlayer>().await {
            Ok(m) => shell.borrow_mut().control(m),
            Err(e) => {
                let mut s = shell.borrow_mut();
                s.fatal.get_or_insert(format!("control connection: {e}"));
                s.news.notify_one();
                return;
            }
        }
    }
}

/// Writes the control bytes the socket did not take at once, in order.
async fn control_writer(shell: Shared) {
    let wake = shell.borrow().ctl_wake.clone();
    loop {
        wake.notified().await;
        loop {
            let Some((bytes, w)) = shell.borrow_mut().take_backlog() else { break };
            if let Err(e) = w.write_all(&bytes).await {
                let mut s = shell.borrow_mut();
                s.fatal.get_or_insert(format!("control connection: {e}"));
                s.news.notify_one();
                return;
            }
        }
    }
}

/// Waits (bounded) until every control byte went out.
async fn drained(shell: &Shared) -> Result<(), String> {
    let deadline = Instant::now() + timeouts::HANG_UP;
    while shell.borrow().ctl_pending() {
        if Instant::now() > deadline {
            return Err("the final report did not go out".into());
        }
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
    Ok(())
}

/// Ends the links and gathers the final report from the core's counts and the links'.
fn close(shell: &Shared, joins: Vec<JoinHandle<()>>, acceptor: JoinHandle<()>, refusals: &Refusals) -> FinalReport {
    for j in &joins {
        j.abort();
    }
    acceptor.abort();
    let mut s = shell.borrow_mut();
    let closing = s.core.close(Instant::now());
    if let Some(mut b) = closing.batch.clone() {
        b.overhead_bytes = s.sides.iter().map(|x| x.stats.handshake_bytes + x.stats.replay_bytes + x.stats.control_bytes.total()).collect();
        s.report(&ToCoordinator::Batch(Box::new(b)));
    }
    let peers = s.core.peers().to_vec();
    let links = s
        .sides
        .iter()
        .zip(peers)
        .zip(&closing.recv)
        .map(|((side, peer), recv)| {
            let mut l = side.final_stats();
            l.frames_applied = recv.frames_applied;
            l.states_applied = recv.states_applied;
            l.frames_duplicated = recv.frames_duplicated;
            l.frames_out_of_order = recv.frames_out_of_order;
            l.superseded_by_resync = recv.superseded_by_resync;
            l.lateness_ticks = recv.lateness_ticks;
            LinkReport { peer, stats: l }
        })
        .collect();
    let p = s.core.player();
    FinalReport {
        id: s.id,
        state: p.state().to_vec(),
        error: p.error(),
        stats: p.stats().clone(),
        links,
        peak_rss_kb: peak_rss_kb(),
        bad_handshakes: refusals.bad_handshakes.load(Ordering::Relaxed),
        auth_failures: refusals.auth_failures.load(Ordering::Relaxed),
        decode_errors: s.core.decode_errors,
        telemetry_bytes: s.ctl_bytes(),
        own: closing.own,
        copies: closing.copies,
        overruns: closing.overruns,
        tick_span_s: closing.tick_span_s,
        ticks_processed: closing.ticks_processed,
    }
}
