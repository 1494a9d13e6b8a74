//! The `[[faults]]` schedule of a scenario: what to break, when, and for how long.
//!
//! ```toml
//! [[faults]]
//! at = 100            # an integer is a tick; a float is a simulated time in seconds
//! kind = "partition"  # kill | pause | partition | delay | garbage | os-partition
//! target = [1, 2]     # a player id, or a link [i, j] for partition, delay and os-partition
//! duration = 0.5      # seconds of the fault (wall = duration / time-scale); not for garbage
//! ms = 20             # delay only: how long each message is held
//! connections = 30    # garbage only: how many bad connections to open (default 30)
//! seed = 7            # garbage only: the logged seed of the random bytes (default: from `at`)
//! ```

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FaultKind {
    /// SIGKILL the player, restart it after `duration`; it rebuilds its state from its neighbours.
    Kill,
    /// SIGSTOP, then SIGCONT after `duration`.
    Pause,
    /// Cut one link in the transport's fault layer (refuse and close), repaired after `duration`.
    Partition,
    /// Hold every message on one link for `ms` milliseconds, for `duration`.
    Delay,
    /// Open connections to the player's port and send random bytes, bad handshakes, wrong MACs.
    Garbage,
    /// Cut one link with an nft drop rule between network namespaces (root, `ip netns`, `nft`).
    OsPartition,
}

impl FaultKind {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Kill => "kill",
            Self::Pause => "pause",
            Self::Partition => "partition",
            Self::Delay => "delay",
            Self::Garbage => "garbage",
            Self::OsPartition => "os-partition",
        }
    }

    fn on_link(&self) -> bool {
        matches!(self, Self::Partition | Self::Delay | Self::OsPartition)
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
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawFault {
    at: RawAt,
    kind: FaultKind,
    target: RawTarget,
    duration: Option<f64>,
    ms: Option<f64>,
    connections: Option<u32>,
    seed: Option<u64>,
}

/// What a fault hits; ids are 1-based.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(untagged)]
pub enum Target {
    Player(u32),
    Link(u32, u32),
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fault {
    pub at_tick: u64,
    pub kind: FaultKind,
    pub target: Target,
    /// Simulated seconds; 0 for garbage.
    pub duration: f64,
    pub delay_ms: f64,
    pub connections: u32,
    pub seed: u64,
}

impl Fault {
    /// The players a fault touches directly.
    pub fn players(&self) -> Vec<u32> {
        match self.target {
            Target::Player(i) => vec![i],
            Target::Link(i, j) => vec![i, j],
        }
    }
}

/// Validates the schedule; errors are (key, message) for the scenario loader to place.
pub(crate) fn validate(
    raw: Vec<RawFault>,
    graph: &crate::core::graph::Graph,
    period: f64,
    ticks: u64,
) -> Result<Vec<Fault>, (String, String)> {
    let big_n = graph.players() as i64;
    let mut out = Vec::new();
    for (idx, f) in raw.into_iter().enumerate() {
        let key = |k: &str| format!("faults[{idx}].{k}");
        let at_tick = match f.at {
            RawAt::Tick(t) if t >= 0 => t as u64,
            RawAt::Time(s) if s.is_finite() && s >= 0.0 => (s / period).round() as u64,
            _ => return Err((key("at"), "must be a tick (integer >= 0) or a time in seconds (float >= 0)".into())),
        };
        if at_tick >= ticks {
            return Err((key("at"), format!("tick {at_tick} is past the run's last tick {}", ticks.saturating_sub(1))));
        }
        let target = match (f.target, f.kind.on_link()) {
            (RawTarget::Player(i), false) if (1..=big_n).contains(&i) => Target::Player(i as u32),
            (RawTarget::Player(i), false) => return Err((key("target"), format!("player {i} is outside 1..={big_n}"))),
            (RawTarget::Link([i, j]), true) => {
                let ok = (1..=big_n).contains(&i)
                    && (1..=big_n).contains(&j)
                    && graph.neighbors((i - 1) as usize).iter().any(|&(k, _)| k as i64 == j - 1);
                if !ok {
                    return Err((key("target"), format!("[{i}, {j}] is not an edge of the graph")));
                }
                Target::Link(i.min(j) as u32, i.max(j) as u32)
            }
            (_, true) => return Err((key("target"), format!("{} needs a link [i, j]", f.kind.as_str()))),
            (_, false) => return Err((key("target"), format!("{} needs a player id", f.kind.as_str()))),
        };
        let duration = match (f.kind, f.duration) {
            (FaultKind::Garbage, None) => 0.0,
            (FaultKind::Garbage, Some(_)) => return Err((key("duration"), "garbage is instantaneous; it takes no duration".into())),
            (_, Some(d)) if d.is_finite() && d > 0.0 => d,
            (_, _) => return Err((key("duration"), format!("{} needs a duration > 0 (seconds)", f.kind.as_str()))),
        };
        let delay_ms = match (f.kind, f.ms) {
            (FaultKind::Delay, Some(ms)) if ms.is_finite() && ms > 0.0 => ms,
            (FaultKind::Delay, _) => return Err((key("ms"), "delay needs ms > 0".into())),
            (_, Some(_)) => return Err((key("ms"), "ms applies only to kind = \"delay\"".into())),
            (_, None) => 0.0,
        };
        if f.kind != FaultKind::Garbage && (f.connections.is_some() || f.seed.is_some()) {
            return Err((key("connections"), "connections and seed apply only to kind = \"garbage\"".into()));
        }
        let seed = f.seed.unwrap_or(0x9a7ba9e ^ at_tick);
        out.push(Fault { at_tick, kind: f.kind, target, duration, delay_ms, connections: f.connections.unwrap_or(30), seed });
    }
    out.sort_by_key(|f| f.at_tick);
    Ok(out)
}
