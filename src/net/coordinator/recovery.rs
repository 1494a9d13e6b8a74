//! Following each executed fault until it is over and every copy touching its players agreed
//! with its owner again, at a position past the fault's end; and the bits it cost.

use serde::{Deserialize, Serialize};

use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::net::audit::{Checked, Outcome};
use crate::net::checkpoint::CheckpointOutcome;
use crate::scenario::faults::{Fault, Target};

/// What the coordinator knows of one executed fault.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FaultRecord {
    pub fault: Fault,
    /// Wall seconds since the run began.
    pub start_s: f64,
    pub end_s: f64,
    /// The tick the run was at when the fault ended (None while it lasts).
    pub end_tick: Option<u64>,
    /// Bytes of state moved to rebuild a killed player.
    pub state_bytes: u64,
    /// Copies (holder, owner) still to agree, each at a position at least this.
    waiting: Vec<(PlayerId, PlayerId, u64)>,
    pub recovered: Option<(u64, f64)>,
    /// Handshake, replay and control bytes on the links touching the fault, at its start and at
    /// its recovery.
    overhead_start: u64,
    overhead_end: u64,
    /// The fault found a player's state lost everywhere, and it was re-initialised.
    pub state_lost: bool,
    /// A kill of a player already down, merged into the kill that took it down.
    pub coalesced: bool,
    /// A kill: what the restarted player did with its checkpoint, as it reported (None until it
    /// did, and for every other fault).
    pub checkpoint: Option<CheckpointOutcome>,
}

#[derive(Debug, Clone, Serialize)]
pub struct FaultReport {
    pub kind: &'static str,
    pub target: Target,
    pub at_tick: u64,
    pub start_s: f64,
    pub end_s: f64,
    pub end_tick: Option<u64>,
    /// Ticks from the fault's end until every copy touching its players agreed again.
    pub recovered_after_ticks: Option<u64>,
    /// Wall seconds from the fault's end to that check.
    pub recovered_after_s: Option<f64>,
    /// Handshake, replay and control bits on the links touching the fault, from its start until
    /// recovery, plus any state moved to rebuild a killed player.
    pub recovery_bits: u64,
    pub state_lost: bool,
    pub coalesced: bool,
    /// A kill's checkpoint: `restored`, `refused: <reason>` or `none` (it keeps none); null for
    /// other faults, a coalesced kill, or a restart whose report never came.
    #[serde(serialize_with = "crate::net::checkpoint::outcome_text")]
    pub checkpoint: Option<CheckpointOutcome>,
}

impl FaultReport {
    /// Whether the fault touched player `id` directly (a coordinator's kill touches every one).
    pub fn touches(&self, id: PlayerId) -> bool {
        match self.target {
            Target::Player(p) => p == id,
            Target::Link(a, b) => a == id || b == id,
            Target::Coordinator => true,
        }
    }
}

/// Every directed link (holder, owner) with an end among `players`.
pub(super) fn touching(graph: &Graph, players: &[PlayerId]) -> Vec<(PlayerId, PlayerId)> {
    let mut out = Vec::new();
    for h in PlayerId::all(graph.players()) {
        for &(o, _) in graph.neighbors(h.index()) {
            let o = PlayerId::from_index(o);
            if players.contains(&h) || players.contains(&o) {
                out.push((h, o));
            }
        }
    }
    out
}

/// When a fault that started at `start_s` (seconds of run time) ends by itself: a kill ends when
/// its player is back (never by the clock), any other fault after its wall-time length, so one
/// that lasts no time (a garbage flood) ends as it starts. Live and replayed records use this.
pub fn fault_end_s(f: &Fault, start_s: f64, time_scale: f64) -> f64 {
    if matches!(f, Fault::Kill { .. } | Fault::KillCoordinator { .. }) {
        return f64::INFINITY;
    }
    start_s + super::faults::wall(f.lasting(), time_scale).as_secs_f64()
}

impl FaultRecord {
    pub(super) fn new(fault: Fault, start_s: f64, end_s: f64, overhead_start: u64) -> Self {
        Self {
            fault,
            start_s,
            end_s,
            end_tick: None,
            state_bytes: 0,
            waiting: Vec::new(),
            recovered: None,
            overhead_start,
            overhead_end: 0,
            state_lost: false,
            coalesced: false,
            checkpoint: None,
        }
    }

    /// The fault is over at `tick`; from here each touching copy must agree at a position at
    /// least its owner's position now.
    pub(super) fn end(&mut self, tick: u64, now_s: f64, pairs: Vec<(PlayerId, PlayerId, u64)>) {
        if self.end_tick.is_none() {
            self.end_tick = Some(tick);
            self.end_s = self.end_s.min(now_s).max(self.start_s);
            self.waiting = pairs;
        }
    }

    pub(super) fn ongoing(&self) -> bool {
        self.end_tick.is_none()
    }

    /// A resolved check; true when it completed the recovery.
    pub(super) fn checked(&mut self, c: &Checked, now_s: f64, overhead: u64) -> bool {
        let Some(end) = self.end_tick else { return false };
        if self.recovered.is_some() || c.outcome != Outcome::Agreed || c.tick < end {
            return false;
        }
        self.waiting.retain(|&(h, o, min)| !(h == c.holder && o == c.owner && c.next_k >= min));
        if self.waiting.is_empty() {
            self.recovered = Some((c.tick, now_s));
            self.overhead_end = overhead;
            return true;
        }
        false
    }

    /// The end of the run: final checks that all agreed complete a recovery still open.
    pub(super) fn at_end(&mut self, all_agreed: bool, tick: u64, now_s: f64, overhead: u64) {
        if self.recovered.is_none() && all_agreed {
            self.end_tick.get_or_insert(tick);
            self.recovered = Some((tick, now_s));
            self.overhead_end = overhead;
        }
    }

    pub fn report(&self) -> FaultReport {
        let moved = if self.overhead_end >= self.overhead_start { self.overhead_end - self.overhead_start } else { self.overhead_end };
        FaultReport {
            kind: self.fault.name(),
            target: self.fault.target(),
            at_tick: self.fault.at(),
            start_s: self.start_s,
            end_s: self.end_s,
            end_tick: self.end_tick,
            recovered_after_ticks: self.recovered.zip(self.end_tick).map(|((t, _), e)| t.saturating_sub(e)),
            recovered_after_s: self.recovered.map(|(_, w)| (w - self.end_s).max(0.0)),
            recovery_bits: self.recovered.map_or(0, |_| 8 * (moved + self.state_bytes)),
            state_lost: self.state_lost,
            coalesced: self.coalesced,
            checkpoint: self.checkpoint.clone(),
        }
    }
}
