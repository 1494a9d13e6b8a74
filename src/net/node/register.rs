//! A player's first steps: finding the coordinator, registering with it (HMAC both ways), and
//! building the sans-IO player from the Welcome, rebuilt from its neighbours after a restart.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Duration;

use tokio::time::Instant;

use super::NodeError;
use crate::core::id::PlayerId;
use crate::net::checkpoint::{self, CheckpointOutcome, Found};
use crate::net::link::LinkStart;
use crate::net::proto::{
    self, ClockMode, Continuing, ControlKeys, Opener, Recovery, Refusal, Registration, Sealer, ToCoordinator, ToPlayer, Welcome,
    PROTOCOL_VERSION,
};
use crate::net::transport::{self, Reader, Writer};
use crate::net::{random_bytes, timeouts};
use crate::player::{Player, PlayerError, Rebuild};
use crate::scenario::{Mode, Scenario, Setup};

/// The id from `--id`, else from Slurm's rank (rank 0 is the coordinator, rank r player r).
pub fn resolve_id(id: Option<u32>) -> Result<PlayerId, String> {
    let n = match id {
        Some(i) => i,
        None => {
            let rank = std::env::var("SLURM_PROCID").map_err(|_| "no --id and no SLURM_PROCID".to_string())?;
            rank.parse().map_err(|_| format!("SLURM_PROCID = {rank:?} is not a number"))?
        }
    };
    PlayerId::from_number(n).ok_or_else(|| "player ids start at 1 (rank 0 is the coordinator)".to_string())
}

/// `--coordinator ADDR`, or the address the coordinator writes to `--coordinator-file` (waited for).
pub async fn coordinator_address(addr: Option<String>, file: Option<&Path>) -> Result<String, String> {
    if let Some(a) = addr {
        return Ok(a);
    }
    let f = file.ok_or("give --coordinator ADDR or --coordinator-file FILE")?;
    let deadline = Instant::now() + timeouts::ADDR_FILE;
    loop {
        if let Ok(s) = std::fs::read_to_string(f) {
            if !s.trim().is_empty() {
                return Ok(s.trim().to_string());
            }
        }
        if Instant::now() >= deadline {
            return Err(format!("coordinator file {} did not appear within {:?}", f.display(), timeouts::ADDR_FILE));
        }
        tokio::time::sleep(timeouts::ADDR_FILE_POLL).await;
    }
}

async fn connect_retry(addr: &str, limit: Duration) -> Result<(Reader, Writer), std::io::Error> {
    let start = Instant::now();
    loop {
        match transport::connect(addr).await {
            Ok(c) => return Ok(c),
            Err(e) if start.elapsed() > limit => return Err(e),
            Err(_) => tokio::time::sleep(timeouts::COORDINATOR_REDIAL).await,
        }
    }
}

/// What a player registers with, the first time and every time after.
pub(super) struct RegArgs {
    pub(super) id: PlayerId,
    pub(super) coordinator: String,
    pub(super) secret: Vec<u8>,
    /// Where this player accepts links (its bound address).
    pub(super) listen: String,
    pub(super) checkpoint: Option<std::path::PathBuf>,
    /// Random per process.
    pub(super) incarnation: u64,
}

/// The coordinator's answer to a registration.
pub(super) enum Reply {
    Welcome(Box<Welcome>),
    /// A continuing player is taken back; the coordinator holds its batches up to `have`.
    Resumed {
        have: u64,
    },
}

/// An accepted registration: the connection, its control keys and the answer.
pub(super) struct Registered {
    pub(super) reader: Reader,
    pub(super) writer: Writer,
    pub(super) sealer: Sealer,
    pub(super) opener: Opener,
    pub(super) reply: Reply,
    /// A first registration's checkpoint, checked against the run the Challenge named.
    pub(super) found: Found,
}

/// Dials the coordinator (for at most `within`), answers its Challenge with an authenticated
/// registration, and opens its sealed answer.
pub(super) async fn register(a: &RegArgs, continuing: Option<Continuing>, within: Duration) -> Result<Registered, NodeError> {
    let id = a.id;
    let setup = |msg: String| NodeError::Setup { id, msg };
    let ctl_err = |source| NodeError::Control { id, source };
    let (mut cr, mut cw) = connect_retry(&a.coordinator, within).await.map_err(|e| setup(format!("coordinator {}: {e}", a.coordinator)))?;
    let (nonce_c, digest) = match cr.recv_timeout::<ToPlayer>(timeouts::CHALLENGE).await.map_err(ctl_err)? {
        ToPlayer::Challenge { version, nonce, digest } if version == PROTOCOL_VERSION => (nonce, digest),
        ToPlayer::Challenge { version, .. } => {
            return Err(setup(format!("coordinator speaks protocol {version}, this player {PROTOCOL_VERSION}")))
        }
        ToPlayer::Refused { code } => return Err(refused(id, code)),
        _ => return Err(setup("expected the coordinator's Challenge, got another message".into())),
    };
    // A restarted player's checkpoint is a source of its own stream when no copy survives: only
    // one that is sound, its own and this run's. A running player registering again keeps its
    // state and offers none.
    let found = match a.checkpoint.as_deref() {
        Some(dir) if continuing.is_none() => checkpoint::load(dir, id, &digest),
        _ => Found::Absent,
    };
    let checkpoint = found.own().cloned();
    let reg = Registration {
        version: PROTOCOL_VERSION,
        id,
        listen: a.listen.clone(),
        pid: std::process::id(),
        nonce: random_bytes(),
        incarnation: a.incarnation,
        checkpoint,
        continuing,
    };
    let body = postcard::to_stdvec(&reg).expect("registrations serialise");
    // The MAC covers the digest the Challenge named: the coordinator refuses a registration that
    // saw another one, so the checkpoint was checked against this run.
    let mac = proto::mac(&a.secret, "register", &[&nonce_c, digest.as_bytes(), &body]);
    cw.send(&ToCoordinator::Register { reg: Box::new(reg), mac }).await.map_err(ctl_err)?;
    let (sealer, mut opener) = ControlKeys::derive(&a.secret, &[&nonce_c[..], &body].concat()).player();
    // The Welcome carries the scenario text and a rejoin's streams.
    cr.expect(proto::caps::AUTHENTICATED);
    let answer = cr.recv_timeout_body(timeouts::CHALLENGE).await.map_err(ctl_err)?;
    let reply = match opener.open::<ToPlayer>(&answer) {
        Ok(ToPlayer::Welcome(w)) => Reply::Welcome(w),
        Ok(ToPlayer::Resumed { have }) => Reply::Resumed { have },
        Ok(ToPlayer::Refused { code }) => return Err(refused(id, code)),
        Ok(_) => return Err(setup("expected a Welcome from the coordinator".into())),
        // Only a refusal comes unsealed (the coordinator did not accept our MAC).
        Err(_) => match proto::decode::<ToPlayer>(&answer) {
            Ok(ToPlayer::Refused { code }) => return Err(refused(id, code)),
            _ => return Err(setup("the coordinator's answer failed authentication".into())),
        },
    };
    Ok(Registered { reader: cr, writer: cw, sealer, opener, reply, found })
}

fn refused(id: PlayerId, code: Refusal) -> NodeError {
    match code {
        Refusal::Busy => NodeError::Busy { id, code },
        _ => NodeError::Refused { id, code },
    }
}

/// The player and where each of its links' streams stand.
pub struct Built {
    pub player: Player,
    pub starts: BTreeMap<PlayerId, LinkStart>,
    /// A restart: what became of its checkpoint.
    pub checkpoint: Option<CheckpointOutcome>,
    /// The channel of each link into this player, in neighbour order (empty: none), framed as
    /// the Welcome's link settings frame the stream.
    pub channels: Vec<crate::core::channel::StreamModel>,
    /// Real time over a channel: each link's channel from this player, in neighbour order.
    pub shaping: Vec<crate::net::link::Shaping>,
    /// Real time over a channel: how long after the run the links into this player may take
    /// to deliver their last bytes (zero without one).
    pub drain_allowance: std::time::Duration,
}

/// Checks the scenario the coordinator sent and builds the player, rebuilt when it restarts.
pub fn build_player(id: PlayerId, welcome: &Welcome, found: Found) -> Result<Built, NodeError> {
    let setup_err = |msg: String| NodeError::Setup { id, msg };
    // The scenario's errors quote the coordinator's text: only a short escaped prefix of them.
    let source = crate::net::printable(&welcome.source, 200);
    let substeps = welcome.solved.as_ref().and_then(|s| s.substeps);
    let sc = match substeps {
        Some(s) => Scenario::with_substeps(&welcome.scenario, &source, s as usize),
        None => Scenario::from_str(&welcome.scenario, &source, &[]),
    };
    let sc = sc.map_err(|e| setup_err(crate::net::printable(&e.to_string(), 500)))?;
    if sc.digest() != welcome.digest {
        return Err(setup_err("scenario text does not match its digest".into()));
    }
    if sc.mode == Mode::Continuous {
        return Err(setup_err("mode = continuous has no messages to send; use qnash sim".into()));
    }
    if id.index() >= sc.graph.players() {
        return Err(setup_err(format!("id {id} is outside 1..={}", sc.graph.players())));
    }
    crate::scenario::limits::time_scale("the Welcome's time-scale", welcome.params.time_scale).map_err(setup_err)?;
    let setup = match &welcome.solved {
        Some(s) => Setup::solved(sc, s.ne.clone()).map_err(|e| setup_err(format!("the Welcome's solution: {e}")))?,
        None => Setup::new(sc).map_err(|e| setup_err(e.to_string()))?,
    };
    let mut cfg = setup.player_config(id);
    if welcome.params.clock == ClockMode::Realtime {
        cfg.refresh_after = Some(welcome.params.refresh_after);
    }
    let mut player = Player::new(cfg, setup.scenario.init.row(id.index()).into_owned()).map_err(|e| setup_err(e.to_string()))?;
    let (starts, outcome) = match &welcome.recovery {
        Some(r) => {
            let (starts, o) = rejoin(&mut player, r, found).map_err(|e| setup_err(e.to_string()))?;
            (starts, Some(o))
        }
        None => (BTreeMap::new(), None),
    };
    let p = &welcome.params;
    let framing = crate::net::wire::Wire::new(player.config().codec.clone(), p.tag_bytes as usize).framing(p.tag_every as u64);
    let lockstep = p.clock == ClockMode::Lockstep;
    let neighbours = || player.config().neighbors.iter().map(|&(j, _)| j);
    let channels = neighbours().filter(|_| lockstep).filter_map(|j| setup.stream_model(j, id, framing)).collect();
    let shaping = match &setup.scenario.channel {
        Some(plan) if !lockstep => neighbours()
            .map(|j| crate::net::link::Shaping {
                spec: plan.spec(id, j),
                seed: plan.edge_seed(id, j),
                time_scale: p.time_scale,
                period: setup.scenario.period,
            })
            .collect(),
        _ => Vec::new(),
    };
    let drain_allowance = crate::net::link::channel_drain(&setup, p);
    Ok(Built { player, starts, checkpoint: outcome, channels, shaping, drain_allowance })
}

/// A restarted player rebuilt from the coordinator's `Recovery`, with its on-disk checkpoint
/// when that one is sound: where each link's streams stand, and what became of the checkpoint.
/// No I/O, so a simulated restart rebuilds players with it too.
pub fn rejoin(player: &mut Player, r: &Recovery, found: Found) -> Result<(BTreeMap<PlayerId, LinkStart>, CheckpointOutcome), PlayerError> {
    let id = player.id();
    let starts = r
        .peers
        .iter()
        .map(|(peer, s)| (*peer, LinkStart { recv_next: s.next_k, produced: r.own.next_k, latest: Some(r.own.clone()) }))
        .collect();
    let (checkpoint, outcome) = found.restore(&r.own, player.state().len(), r.own_checked);
    match &outcome {
        CheckpointOutcome::Restored => tracing::warn!(%id, "restarted: x^i restored from the on-disk checkpoint"),
        CheckpointOutcome::Unchecked => {
            tracing::warn!(%id, "restarted: x^i restored from the on-disk checkpoint, which no copy was left to check")
        }
        CheckpointOutcome::Refused(e) => {
            tracing::warn!(%id, reason = %e, "restarted: the on-disk checkpoint was refused ({e}) and is not used")
        }
        CheckpointOutcome::None => {}
    }
    let rebuild =
        Rebuild { own: r.own.clone(), checkpoint, peers: r.peers.clone(), next_tick: r.next_tick, time: r.time, reinit: r.reinit };
    player.rebuild(rebuild)?;
    if r.reinit {
        tracing::warn!(%id, next_tick = r.next_tick, own_next_k = r.own.next_k, "restarted: no copy of this player's state survived; starting again from its initial estimate");
    } else {
        tracing::warn!(%id, next_tick = r.next_tick, own_next_k = r.own.next_k, "restarted: state rebuilt from the neighbours' copies");
    }
    Ok((starts, outcome))
}
