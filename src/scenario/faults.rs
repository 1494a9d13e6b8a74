//! The `[[faults]]` schedule of a scenario: what to break, when, and for how long. Parsed and
//! checked once here into [`Fault`], one variant per kind with typed durations, so the code that
//! carries faults out never meets a wrong target or a unit to convert.
//!
//! ```toml
//! [[faults]]
//! at = 100            # an integer is a tick; a float is a simulated time in seconds
//! kind = "partition"  # kill | pause | partition | delay | garbage | os-partition
//! target = [1, 2]     # a player id, or a link [i, j] for partition, delay and os-partition,
//!                     # or "coordinator" for a kill
//! duration = 0.5      # simulated seconds of the fault (wall = duration / time-scale); not for garbage
//! ms = 20             # delay only: how long each message is held, simulated milliseconds
//! connections = 30    # garbage only: how many bad connections to open (default 30)
//! seed = 7            # garbage only: the logged seed of the random bytes (default: from `at`)
//! checkpoint = "flip" # a player's kill only, under `qnash run --checkpoint` (refused without):
//!                     # the launcher damages its checkpoint between the kill and the restart:
//!                     # flip (one byte in the middle) | truncate (to half) | stale (one stream
//!                     # position back) | foreign (another run's); the restart refuses it and the
//!                     # fault's row says why
//! ```
//!
//! Every fault is over by the run's last tick, t = (ticks - 1) T: its start plus its duration
//! (plus a delay's hold) may reach that tick and no further. One that would outlast it is
//! refused up front, whatever its kind, since nothing would repair it before the drain.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::limits::MAX_GARBAGE;
use crate::core::graph::Graph;
use crate::core::id::PlayerId;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum RawKind {
    Kill,
    Pause,
    Partition,
    Delay,
    Garbage,
    OsPartition,
}

impl RawKind {
    fn name(self) -> &'static str {
        match self {
            Self::Kill => "kill",
            Self::Pause => "pause",
            Self::Partition => "partition",
            Self::Delay => "delay",
            Self::Garbage => "garbage",
            Self::OsPartition => "os-partition",
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub(crate) enum RawAt {
    Tick(i64),
    Time(f64),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub(crate) enum RawTarget {
    Player(i64),
    Link([i64; 2]),
    /// "coordinator", for a kill.
    Name(String),
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawFault {
    at: RawAt,
    kind: RawKind,
    target: RawTarget,
    duration: Option<f64>,
    ms: Option<f64>,
    connections: Option<u32>,
    seed: Option<u64>,
    checkpoint: Option<String>,
}

/// How a kill fault damages the killed player's checkpoint before its restart, to show that the
/// restart refuses it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CheckpointDamage {
    /// One byte in the middle of the file flipped.
    Flip,
    /// The file cut to half its length.
    Truncate,
    /// A sound file one stream position behind, as a checkpoint written earlier would be.
    Stale,
    /// A sound file of another run (another scenario digest).
    Foreign,
}

impl CheckpointDamage {
    /// Every damage, in the order error messages list them.
    pub const ALL: [Self; 4] = [Self::Flip, Self::Truncate, Self::Stale, Self::Foreign];

    /// The damage as `checkpoint` names it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Flip => "flip",
            Self::Truncate => "truncate",
            Self::Stale => "stale",
            Self::Foreign => "foreign",
        }
    }

    fn parse(key: &str, s: &str) -> Result<Self, (String, String)> {
        Self::ALL.into_iter().find(|d| d.name() == s).ok_or_else(|| {
            let allowed: Vec<String> = Self::ALL.iter().map(|d| format!("\"{}\"", d.name())).collect();
            (key.to_string(), format!("\"{}\" is no checkpoint damage: one of {}", crate::net::printable(s, 40), allowed.join(", ")))
        })
    }
}

/// A graph edge, the lower id first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Edge(pub PlayerId, pub PlayerId);

/// What a fault hits, as reports show it: a player id, or a link `[i, j]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Target {
    /// A player: a kill, pause or garbage.
    Player(PlayerId),
    /// A link, the lower id first: a partition, delay or os-partition.
    Link(PlayerId, PlayerId),
    /// The coordinator: a kill with `target = "coordinator"`.
    Coordinator,
}

impl Serialize for Target {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match *self {
            Self::Player(p) => p.serialize(s),
            Self::Link(i, j) => [i, j].serialize(s),
            Self::Coordinator => s.serialize_str("coordinator"),
        }
    }
}

impl std::fmt::Display for Target {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Player(p) => write!(f, "{p}"),
            Self::Link(i, j) => write!(f, "{i}-{j}"),
            Self::Coordinator => write!(f, "coordinator"),
        }
    }
}

/// One scheduled fault. Durations are simulated time; the wall time is that over the time-scale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Fault {
    /// SIGKILL the player, restart it after `down`; it rebuilds its state from its neighbours
    /// (or its checkpoint, which `checkpoint` damages in between).
    Kill {
        /// The tick it happens at (`at`).
        at: u64,
        /// The player killed (`target`).
        player: PlayerId,
        /// How long it stays down before the restart (`duration`), simulated time.
        down: Duration,
        /// `checkpoint`: how its checkpoint is damaged before the restart, if at all.
        checkpoint: Option<CheckpointDamage>,
    },
    /// SIGKILL the coordinator, start it again after `down` from its record (`--resume`); the
    /// players keep their state and register again.
    KillCoordinator {
        /// The tick it happens at (`at`).
        at: u64,
        /// How long it stays down before it is started again (`duration`), simulated time.
        down: Duration,
    },
    /// SIGSTOP, then SIGCONT after `lasting`.
    Pause {
        /// The tick it starts at (`at`).
        at: u64,
        /// The player stopped (`target`).
        player: PlayerId,
        /// How long it stays stopped (`duration`), simulated time.
        lasting: Duration,
    },
    /// Cut one link in the transport's fault layer (refuse and close), repaired after `lasting`.
    Partition {
        /// The tick it starts at (`at`).
        at: u64,
        /// The link cut (`target`).
        link: Edge,
        /// How long it stays cut (`duration`), simulated time.
        lasting: Duration,
    },
    /// Hold every message on one link for `hold`, for `lasting`.
    Delay {
        /// The tick it starts at (`at`).
        at: u64,
        /// The link whose messages are held (`target`).
        link: Edge,
        /// How long messages are held for (`duration`), simulated time.
        lasting: Duration,
        /// How long each message is held (`ms`), simulated time.
        hold: Duration,
    },
    /// Open connections to the player's port and send random bytes, bad handshakes, wrong MACs.
    Garbage {
        /// The tick it happens at (`at`).
        at: u64,
        /// The player whose port is flooded (`target`).
        player: PlayerId,
        /// How many bad connections are opened (`connections`, 30 by default).
        connections: u32,
        /// The seed of the random bytes (`seed`, by default derived from `at`), logged.
        seed: u64,
    },
    /// Cut one link with an nft drop rule between network namespaces (root, `ip netns`, `nft`).
    OsPartition {
        /// The tick it starts at (`at`).
        at: u64,
        /// The link cut (`target`).
        link: Edge,
        /// How long the drop rule stays (`duration`), simulated time.
        lasting: Duration,
    },
}

impl Fault {
    /// The tick it starts at.
    pub fn at(&self) -> u64 {
        match *self {
            Self::Kill { at, .. }
            | Self::KillCoordinator { at, .. }
            | Self::Pause { at, .. }
            | Self::Partition { at, .. }
            | Self::Delay { at, .. }
            | Self::Garbage { at, .. }
            | Self::OsPartition { at, .. } => at,
        }
    }

    /// The kind as `kind` and docs/faults.md name it; a coordinator's kill is a `kill` too.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Kill { .. } | Self::KillCoordinator { .. } => "kill",
            Self::Pause { .. } => "pause",
            Self::Partition { .. } => "partition",
            Self::Delay { .. } => "delay",
            Self::Garbage { .. } => "garbage",
            Self::OsPartition { .. } => "os-partition",
        }
    }

    /// What it hits, as reports show it.
    pub fn target(&self) -> Target {
        match *self {
            Self::Kill { player, .. } | Self::Pause { player, .. } | Self::Garbage { player, .. } => Target::Player(player),
            Self::Partition { link, .. } | Self::Delay { link, .. } | Self::OsPartition { link, .. } => Target::Link(link.0, link.1),
            Self::KillCoordinator { .. } => Target::Coordinator,
        }
    }

    /// The players a fault touches directly; a coordinator's kill touches every one of the
    /// `players`.
    pub fn players(&self, players: usize) -> Vec<PlayerId> {
        match self.target() {
            Target::Player(i) => vec![i],
            Target::Link(i, j) => vec![i, j],
            Target::Coordinator => PlayerId::all(players).collect(),
        }
    }

    /// How long it lasts in simulated time (zero for garbage, which is instantaneous).
    pub fn lasting(&self) -> Duration {
        match *self {
            Self::Kill { down, .. } | Self::KillCoordinator { down, .. } => down,
            Self::Pause { lasting, .. }
            | Self::Partition { lasting, .. }
            | Self::Delay { lasting, .. }
            | Self::OsPartition { lasting, .. } => lasting,
            Self::Garbage { .. } => Duration::ZERO,
        }
    }

    /// Whether it needs the launcher (processes, sockets from outside, namespaces).
    pub fn needs_launcher(&self) -> bool {
        !matches!(self, Self::Partition { .. } | Self::Delay { .. })
    }
}

/// Seconds in (0, `max`], checked before the conversion to a Duration (which panics on values
/// too large for it).
fn seconds(key: &str, what: &str, v: f64, max: f64) -> Result<Duration, (String, String)> {
    if !(v.is_finite() && v > 0.0) {
        return Err((key.to_string(), format!("{what} must be a finite number of seconds > 0, got {v:?}")));
    }
    if v > max {
        return Err((key.to_string(), format!("{what} of {v:?} s is longer than the run ({max} s)")));
    }
    Duration::try_from_secs_f64(v).map_err(|_| (key.to_string(), format!("{what} of {v:?} s does not fit a duration")))
}

fn player(key: &str, i: i64, players: usize) -> Result<PlayerId, (String, String)> {
    u32::try_from(i)
        .ok()
        .and_then(|n| PlayerId::checked(n, players))
        .ok_or_else(|| (key.to_string(), format!("player {i} is outside 1..={players}")))
}

fn edge(key: &str, [i, j]: [i64; 2], graph: &Graph) -> Result<Edge, (String, String)> {
    let not_edge = || (key.to_string(), format!("[{i}, {j}] is not an edge of the graph"));
    let (a, b) = (player(key, i, graph.players()).map_err(|_| not_edge())?, player(key, j, graph.players()).map_err(|_| not_edge())?);
    if !graph.neighbors(a.index()).iter().any(|&(k, _)| k == b.index()) {
        return Err(not_edge());
    }
    Ok(Edge(a.min(b), a.max(b)))
}

fn at_tick(key: &str, at: &RawAt, period: f64, ticks: u64) -> Result<u64, (String, String)> {
    let tick = match *at {
        RawAt::Tick(t) if t >= 0 => t as u64,
        RawAt::Time(s) if s.is_finite() && s >= 0.0 && s / period < 1e18 => (s / period).round() as u64,
        _ => return Err((key.into(), "must be a tick (integer >= 0) or a time in seconds (float >= 0)".into())),
    };
    if tick >= ticks {
        return Err((key.into(), format!("tick {tick} is past the run's last tick {}", ticks.saturating_sub(1))));
    }
    Ok(tick)
}

/// Checks one entry; errors are (key, message) for the scenario loader to place.
fn one(idx: usize, f: RawFault, graph: &Graph, period: f64, ticks: u64) -> Result<Fault, (String, String)> {
    let key = |k: &str| format!("faults[{idx}].{k}");
    let at = at_tick(&key("at"), &f.at, period, ticks)?;
    let name = f.kind.name();
    let on_player = || match &f.target {
        RawTarget::Player(i) => player(&key("target"), *i, graph.players()),
        _ => Err((key("target"), format!("{name} needs a player id"))),
    };
    let on_link = || match &f.target {
        RawTarget::Link(l) => edge(&key("target"), *l, graph),
        _ => Err((key("target"), format!("{name} needs a link [i, j]"))),
    };
    let run_s = ticks as f64 * period;
    let lasting = || match f.duration {
        Some(d) => seconds(&key("duration"), "duration", d, run_s),
        None => Err((key("duration"), format!("{name} needs a duration > 0 (seconds)"))),
    };
    if f.kind != RawKind::Garbage && (f.connections.is_some() || f.seed.is_some()) {
        return Err((key("connections"), "connections and seed apply only to kind = \"garbage\"".into()));
    }
    if f.kind != RawKind::Delay && f.ms.is_some() {
        return Err((key("ms"), "ms applies only to kind = \"delay\"".into()));
    }
    let checkpoint = f.checkpoint.as_deref().map(|c| CheckpointDamage::parse(&key("checkpoint"), c)).transpose()?;
    let a_player_s_kill = f.kind == RawKind::Kill && matches!(f.target, RawTarget::Player(_));
    if checkpoint.is_some() && !a_player_s_kill {
        return Err((key("checkpoint"), "checkpoint applies only to kind = \"kill\" of a player".into()));
    }
    Ok(match f.kind {
        RawKind::Kill => {
            let down = lasting()?;
            match &f.target {
                RawTarget::Name(n) if n == "coordinator" => Fault::KillCoordinator { at, down },
                RawTarget::Name(n) => {
                    let n = crate::net::printable(n, 40);
                    return Err((key("target"), format!("\"{n}\" names nothing: a kill takes a player id or \"coordinator\"")));
                }
                _ => Fault::Kill { at, player: on_player()?, down, checkpoint },
            }
        }
        RawKind::Pause => Fault::Pause { at, player: on_player()?, lasting: lasting()? },
        RawKind::Partition => Fault::Partition { at, link: on_link()?, lasting: lasting()? },
        RawKind::OsPartition => Fault::OsPartition { at, link: on_link()?, lasting: lasting()? },
        RawKind::Delay => {
            let (link, lasting) = (on_link()?, lasting()?);
            let ms = f.ms.filter(|ms| ms.is_finite() && *ms > 0.0).ok_or_else(|| (key("ms"), "delay needs a finite ms > 0".to_string()))?;
            if ms / 1e3 > run_s {
                return Err((key("ms"), format!("a hold of {ms:?} ms is longer than the run ({run_s} s)")));
            }
            let hold = seconds(&key("ms"), "the hold", ms / 1e3, run_s)?;
            Fault::Delay { at, link, lasting, hold }
        }
        RawKind::Garbage => {
            let player = on_player()?;
            if f.duration.is_some() {
                return Err((key("duration"), "garbage is instantaneous; it takes no duration".into()));
            }
            let connections = f.connections.unwrap_or(30);
            if connections > MAX_GARBAGE {
                return Err((key("connections"), format!("{connections} is more than the limit of {MAX_GARBAGE}")));
            }
            Fault::Garbage { at, player, connections, seed: f.seed.unwrap_or(0x9a7ba9e ^ at) }
        }
    })
}

/// The one rule for the run's end, for every kind: a fault is over by the run's last tick. One
/// that outlasted it would leave a link cut, a process stopped or a message held while the run
/// drains its streams, which then waits on what no tick will ever repair.
fn within_the_run(idx: usize, f: &Fault, period: f64, ticks: u64) -> Result<(), (String, String)> {
    let reach = match f {
        // The last message a delay holds is let go `hold` after the delay ends.
        Fault::Delay { lasting, hold, .. } => *lasting + *hold,
        _ => f.lasting(),
    };
    let (start, last) = (f.at() as f64 * period, ticks.saturating_sub(1) as f64 * period);
    let end = start + reach.as_secs_f64();
    // A fault that ends exactly at the last tick fits: allow for the rounding of at × T.
    if end > last * (1.0 + 1e-12) + 1e-12 {
        // Name the key that pushed it past the end: a delay's own length, or its hold after.
        let key = if matches!(f, Fault::Delay { .. }) && start + f.lasting().as_secs_f64() <= last { "ms" } else { "duration" };
        let msg = format!(
            "a {} at {start:.3} s that lasts {:.3} s ends at {end:.3} s, after the run's last tick at {last:.3} s; faults must be over by then",
            f.name(),
            reach.as_secs_f64()
        );
        return Err((format!("faults[{idx}].{key}"), msg));
    }
    Ok(())
}

/// Validates the schedule and sorts it by tick.
pub(crate) fn validate(raw: Vec<RawFault>, graph: &Graph, period: f64, ticks: u64) -> Result<Vec<Fault>, (String, String)> {
    // Every fault acts through or recovers by a neighbour (its links, the copies a kill is
    // rebuilt from, the handshakes a flood forges), and a lone player has none.
    if graph.players() == 1 && !raw.is_empty() {
        return Err(("faults".into(), "a one-player scenario has no neighbour or link for a fault to act on or recover through".into()));
    }
    let mut out = raw
        .into_iter()
        .enumerate()
        .map(|(i, f)| one(i, f, graph, period, ticks).and_then(|g| within_the_run(i, &g, period, ticks).map(|_| g)))
        .collect::<Result<Vec<_>, _>>()?;
    out.sort_by_key(Fault::at);
    Ok(out)
}
