//! A snapshot of what the record has built so far, so that the record can start again from it
//! (`Entry::Snapshot`) and stay bounded at any run length. It holds exactly what a replay of the
//! entries before it builds: the telemetry whole (the assembler, the series, the audit, the fault
//! records), each player's registration and the last batch taken of it, and the few counters the entries
//! move. Everything else (connections, deadlines, the stage) a resumed coordinator sets up live,
//! with or without a snapshot.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::stage::Stage;
use super::CoordinatorCore;
use crate::core::id::PlayerId;
use crate::net::coordinator::roster::Phase;
use crate::net::coordinator::telemetry::Telemetry;
use crate::net::coordinator::CoordError;
use crate::player::StreamState;

/// One player as the record knows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Registered {
    listen: String,
    pid: u32,
    incarnation: u64,
    batches_seen: u64,
    /// Killed and not welcomed back since: a replay leaves it down, expected back fresh.
    down: bool,
}

/// Field for field the same as [`Snapshot`], borrowed, so that taking one copies nothing.
#[derive(Serialize)]
struct SnapshotRef<'a> {
    telemetry: &'a Telemetry,
    players: Vec<Registered>,
    events_done_to: u64,
    restarted: &'a BTreeMap<PlayerId, StreamState>,
    refreshing: bool,
    repairing: &'a [(PlayerId, PlayerId)],
    startup_seconds: f64,
}

#[derive(Deserialize)]
struct Snapshot {
    telemetry: Telemetry,
    players: Vec<Registered>,
    events_done_to: u64,
    restarted: BTreeMap<PlayerId, StreamState>,
    refreshing: bool,
    repairing: Vec<(PlayerId, PlayerId)>,
    startup_seconds: f64,
}

impl CoordinatorCore {
    /// The state the record built, as bytes for `Entry::Snapshot`: only once the record has its
    /// header and before the run's end, while no replay is under way, and once the shell took
    /// every released sample (a snapshot says the trajectory file holds them). None otherwise,
    /// or without a record.
    pub fn snapshot(&self) -> Option<Vec<u8>> {
        // From the end's floods on, final reports come in, which no entry records.
        let before_end = matches!(self.stage, Stage::Registering { .. } | Stage::LinksUp { .. } | Stage::Replaying);
        let live = !before_end && !matches!(self.stage, Stage::Floods { .. } | Stage::Finals { .. } | Stage::Ended);
        if !(self.cfg.record && live && self.telemetry.samples.out.is_empty()) {
            return None;
        }
        let players = self
            .roster
            .ids()
            .map(|id| {
                let s = self.roster.slot(id);
                let down = matches!(s.phase, Phase::Dying | Phase::Down | Phase::Rejoining(_));
                Registered { listen: s.listen.clone(), pid: s.pid, incarnation: s.incarnation, batches_seen: s.batches_seen, down }
            })
            .collect();
        let snap = SnapshotRef {
            telemetry: &self.telemetry,
            players,
            events_done_to: self.events_done_to,
            restarted: &self.restarted,
            refreshing: self.refreshing,
            repairing: &self.repairing,
            startup_seconds: self.startup_seconds,
        };
        Some(postcard::to_stdvec(&snap).expect("a snapshot serialises"))
    }

    /// A replay starts from a snapshot: everything the entries before it built, at once.
    pub(super) fn restore(&mut self, state: &[u8]) -> Result<(), CoordError> {
        let bad = |why: String| CoordError::Aborted(format!("the record's snapshot cannot be read: {why}"));
        let s: Snapshot = postcard::from_bytes(state).map_err(|e| bad(e.to_string()))?;
        let players = self.sc().graph.players();
        if s.players.len() != players || !s.telemetry.fits(&self.sc().graph, self.sc().game().dim()) {
            return Err(bad(format!("it is of a run of {} players, or of another game, and this run has {players}", s.players.len())));
        }
        for (id, p) in PlayerId::all(players).zip(s.players) {
            let slot = self.roster.slot_mut(id);
            (slot.listen, slot.pid, slot.incarnation) = (p.listen, p.pid, p.incarnation);
            slot.batches_seen = p.batches_seen;
            slot.phase = if p.down { Phase::Down } else { Phase::Resuming };
        }
        self.telemetry = s.telemetry;
        (self.events_done_to, self.refreshing) = (s.events_done_to, s.refreshing);
        (self.restarted, self.repairing, self.startup_seconds) = (s.restarted, s.repairing, s.startup_seconds);
        Ok(())
    }
}
