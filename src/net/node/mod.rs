//! A player process: registers with the coordinator, opens one link per graph edge and drives
//! the sans-IO [`NodeCore`] with control messages, link items and the time they arrive.
//! `register` finds the coordinator and builds the player; `machine` is the logic, `telemetry`
//! its rows and digests; `serve` is the shell that moves bytes for it. Everything runs on one
//! thread: the shell sits in a `RefCell` that the link tasks and the control reader call into.

mod bounds;
mod control;
#[cfg(test)]
mod harness;
#[cfg(test)]
mod hostile;
mod inbound;
mod machine;
mod port;
mod process;
mod register;
mod reports;
mod serve;
mod telemetry;

pub use self::machine::{lateness_bucket, NodeCore, Output};
pub use self::process::{Input, Node, NodeOutput, NodeSetup};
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

use self::control::CtlLink;
use self::register::{RegArgs, Reply};
use self::serve::Shell;
use super::link::{accept_loop, Link, LinkSpec, LinkStart, Refusals, Route};
use super::proto::{FinalReport, LinkReport, Refusal, ToCoordinator, Welcome};
use super::transport::{Listener, TransportError};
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
    /// The coordinator's port had no room for one more connection waiting to authenticate (a
    /// flood holds it): worth trying again.
    #[error("player {id}: the coordinator's port is busy: {code}")]
    Busy { id: PlayerId, code: super::proto::Refusal },
    /// A coordinator that read the registration said no: asking again gets the same answer.
    #[error("player {id}: coordinator refused registration: {code}")]
    Refused { id: PlayerId, code: super::proto::Refusal },
}

pub struct NodeArgs {
    pub id: PlayerId,
    pub coordinator: String,
    pub listen: String,
    /// The address neighbours dial, if not the bound one.
    pub advertise: Option<String>,
    pub secret: Vec<u8>,
    /// How long to keep trying the coordinator (it may start after us under Slurm).
    pub connect_timeout: Duration,
    /// Write a checkpoint here after every tick, and restore x^i from it after a restart.
    pub checkpoint: Option<PathBuf>,
    /// How long to keep the state and wait for a coordinator at the same address after the
    /// control connection dropped (zero: end at once).
    pub coordinator_grace: Duration,
}

/// Real time (and while draining): wake the core this often when nothing happens, so
/// telemetry goes out on time.
const IDLE_WAKE: Duration = Duration::from_millis(20);

/// How long a registration cut off by the coordinator's death waits before it is tried again.
const RETRY_REGISTER: Duration = Duration::from_millis(100);

type Shared = Rc<RefCell<Shell>>;

/// Runs a player to the end of the run; call it inside a `LocalSet` (its tasks share a thread).
pub async fn run(args: NodeArgs) -> Result<(), NodeError> {
    let id = args.id;
    let setup = |msg: String| NodeError::Setup { id, msg };
    let listener = Listener::bind(&args.listen).await.map_err(|e| setup(format!("bind {}: {e}", args.listen)))?;
    let bound = listener.local_addr().map_err(|e| setup(e.to_string()))?.to_string();
    let listen = match &args.advertise {
        Some(a) if a.len() > bounds::MAX_ADDR => {
            return Err(setup(format!("--advertise of {} bytes: at most {}", a.len(), bounds::MAX_ADDR)))
        }
        Some(a) => a.clone(),
        None => bound,
    };
    let incarnation = u64::from_le_bytes(super::random_bytes());
    let reg_args = Rc::new(RegArgs {
        id,
        coordinator: args.coordinator.clone(),
        secret: args.secret.clone(),
        listen: listen.clone(),
        checkpoint: args.checkpoint.clone(),
        incarnation,
    });
    let reg = first_registration(&reg_args, args.connect_timeout, args.coordinator_grace).await?;
    let Reply::Welcome(welcome) = reg.reply else { return Err(setup("the coordinator resumed a player it never welcomed".into())) };
    let built = register::build_player(&args, &welcome, reg.found)?;
    let degree = built.player.config().neighbors.len();
    super::fdlimit::ensure(super::fdlimit::player_need(degree), &format!("a player with {degree} links"))
        .map_err(|e| setup(e.to_string()))?;
    tracing::info!(%id, listen, incarnation, digest = %welcome.digest, "registered");
    let wire = Wire::new(built.player.config().codec.clone(), welcome.params.tag_bytes as usize);
    let specs = link_specs(&args, &welcome, &built.player, &wire, built.starts)?;
    let sides = specs.iter().map(LinkSpec::send_side).collect();
    let core = NodeCore::new(built.player, welcome.params, wire, welcome.recovery.is_some(), Instant::now());
    let ctl = CtlLink::new(reg.writer.shared(), reg.sealer);
    let shell: Shared = Rc::new(RefCell::new(Shell::new(core, sides, ctl, args.coordinator_grace, reg_args, welcome.digest.clone())));
    if let Some(checkpoint) = built.checkpoint {
        shell.borrow_mut().report(ToCoordinator::Restarted { checkpoint });
    }
    let refusals = Arc::new(Refusals::default());
    let (joins, acceptor) = spawn_links(&shell, specs, listener, &args, &welcome.digest, &refusals);
    let writer = tokio::task::spawn_local(control::writer(shell.clone()));
    // Read control from the start: while our links come up, a neighbour may move (PeerMoved)
    // and a rejoining player may need our copies (ShareState).
    let reader = tokio::task::spawn_local(control::reader(shell.clone(), reg.reader, reg.opener, 0));
    wait_links_up(&shell, id).await?;
    let peers = shell.borrow().sides.len() as u32;
    shell.borrow_mut().report(ToCoordinator::Ready { peers });
    tracing::info!(%id, peers, "all links up");
    let served = serve(&shell, id).await;
    let report = close(&shell, &refusals);
    if let Err(e) = served {
        stop_links(joins, acceptor);
        reader.abort();
        writer.abort();
        return Err(e);
    }
    shell.borrow_mut().report(ToCoordinator::Final(Box::new(report)));
    let flushed = control::drained(&shell, timeouts::HANG_UP).await;
    // Wait for the coordinator to hang up, so our Final is read before the socket closes. It
    // hangs up once every player reported, and the links serve until then: a neighbour whose
    // connection broke before our stream's end reached it comes back for it. The connection
    // waited on is the current one: after a coordinator's restart the first reader is long gone.
    control::hung_up(&shell, timeouts::HANG_UP).await;
    reader.abort();
    stop_links(joins, acceptor);
    writer.abort();
    flushed.map_err(setup)?;
    tracing::info!(%id, "finished");
    Ok(())
}

/// Registers this process. A registration that a dying coordinator cut off (a restarted player
/// waits for its state while the coordinator gathers it), that found the port busy, or that came
/// before the coordinator saw this player's previous process go, is tried again within the grace
/// time: a resumed coordinator answers at the same address.
async fn first_registration(a: &RegArgs, connect: Duration, grace: Duration) -> Result<register::Registered, NodeError> {
    let deadline = Instant::now() + connect.max(grace);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match register::register(a, None, left).await {
            // The coordinator may not yet have seen this player's previous process close.
            Err(e @ (NodeError::Control { .. } | NodeError::Busy { .. } | NodeError::Refused { code: Refusal::Registered, .. }))
                if !grace.is_zero() && Instant::now() + RETRY_REGISTER < deadline =>
            {
                tracing::warn!("{e}: registering again");
                tokio::time::sleep(RETRY_REGISTER).await;
            }
            r => return r,
        }
    }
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

fn stop_links(joins: Vec<JoinHandle<()>>, acceptor: JoinHandle<()>) {
    for j in &joins {
        j.abort();
    }
    acceptor.abort();
}

/// Closes the core and gathers the final report from its counts and the links'.
fn close(shell: &Shared, refusals: &Refusals) -> FinalReport {
    let mut s = shell.borrow_mut();
    s.closed = true;
    let closing = s.core.close(Instant::now());
    if let Some(mut b) = closing.batch.clone() {
        b.overhead_bytes = s.sides.iter().map(|x| x.stats.handshake_bytes + x.stats.replay_bytes + x.stats.control_bytes.total()).collect();
        s.report(ToCoordinator::Batch(Box::new(b)));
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
        telemetry_bytes: s.ctl.bytes(),
        own: closing.own,
        copies: closing.copies,
        overruns: closing.overruns,
        tick_span_s: closing.tick_span_s,
        ticks_processed: closing.ticks_processed,
    }
}
