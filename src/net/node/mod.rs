//! A player process: registers with the coordinator, then runs the sans-IO [`Node`] (its
//! [`NodeCore`], one [`crate::net::link::LinkCore`] per graph edge, its port and the control
//! link's reliability) under a shell that owns every socket and the one timer.
//! `register` finds the coordinator and builds the player; `machine` is the player's logic,
//! `telemetry` its rows and digests; `process` composes the node, `port` routes accepted
//! connections to their links, `reports` numbers batches until they are acknowledged; `serve`
//! is the shell and `sockets` its tasks. Everything runs on one thread.

mod bounds;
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
mod sockets;
mod telemetry;

pub use self::inbound::lateness_bucket;
pub use self::machine::{NodeCore, Output};
pub use self::process::{Input, Node, NodeOutput, NodeSetup};
pub use register::{build_player, coordinator_address, rejoin, resolve_id, Built};

use std::path::PathBuf;
use std::rc::Rc;
use std::time::Duration;

use thiserror::Error;
use tokio::time::Instant;

use self::register::{RegArgs, Reply};
use self::serve::Shell;
use super::proto::Refusal;
use super::transport::{Listener, TransportError};
use crate::core::id::PlayerId;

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

/// How long a registration cut off by the coordinator's death waits before it is tried again.
const RETRY_REGISTER: Duration = Duration::from_millis(100);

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
    let register::Registered { reader, writer, sealer, opener, reply, found } =
        first_registration(&reg_args, args.connect_timeout, args.coordinator_grace).await?;
    let Reply::Welcome(welcome) = reply else { return Err(setup("the coordinator resumed a player it never welcomed".into())) };
    let built = register::build_player(args.id, &welcome, found)?;
    let degree = built.player.config().neighbors.len();
    super::fdlimit::ensure(super::fdlimit::player_need(degree), &format!("a player with {degree} links"))
        .map_err(|e| setup(e.to_string()))?;
    tracing::info!(%id, listen, incarnation, digest = %welcome.digest, "registered");
    let digest = welcome.digest.clone();
    let node = Node::new(
        NodeSetup {
            player: built.player,
            welcome: *welcome,
            starts: built.starts,
            secret: args.secret.clone().into(),
            grace: args.coordinator_grace,
            checkpoint: args.checkpoint.is_some(),
            restarted: built.checkpoint,
            seed: super::random_bytes(),
            channels: built.channels,
            shaping: built.shaping,
            drain_allowance: built.drain_allowance,
        },
        Instant::now(),
    )?;
    Shell::new(node, (reader, writer, sealer, opener), listener, reg_args, digest).run().await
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
