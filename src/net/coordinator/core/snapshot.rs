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
use crate::net::coordinator::record::{Entry, Header};
use crate::net::coordinator::roster::Phase;
use crate::net::coordinator::telemetry::Telemetry;
use crate::net::coordinator::CoordError;
use crate::player::StreamState;
use crate::scenario::faults::Fault;

/// One player as the record knows it: what a replay of the entries so far sets its slot to,
/// kept as the entries are made (a live slot may know more: a rejoining player's new process,
/// a connection that dropped).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub(super) struct Recorded {
    listen: String,
    pid: u32,
    incarnation: u64,
    batches_seen: u64,
    /// Killed and not welcomed back since: a replay leaves it down, expected back fresh.
    killed: bool,
}

/// Field for field the same as [`Snapshot`], borrowed, so that taking one copies nothing.
#[derive(Serialize)]
struct SnapshotRef<'a> {
    telemetry: &'a Telemetry,
    players: &'a [Recorded],
    restarted: &'a BTreeMap<PlayerId, StreamState>,
    unchecked: &'a BTreeMap<PlayerId, StreamState>,
    refreshing: bool,
    repairing: &'a [(PlayerId, PlayerId)],
    startup_seconds: f64,
}

#[derive(Deserialize)]
struct Snapshot {
    telemetry: Telemetry,
    players: Vec<Recorded>,
    restarted: BTreeMap<PlayerId, StreamState>,
    unchecked: BTreeMap<PlayerId, StreamState>,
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
        let snap = SnapshotRef {
            telemetry: &self.telemetry,
            players: &self.recorded,
            restarted: &self.restarted,
            unchecked: &self.unchecked,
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
        for (id, p) in PlayerId::all(players).zip(&s.players) {
            let slot = self.roster.slot_mut(id);
            (slot.listen, slot.pid, slot.incarnation) = (p.listen.clone(), p.pid, p.incarnation);
            slot.batches_seen = p.batches_seen;
            slot.phase = if p.killed { Phase::Down } else { Phase::Resuming };
        }
        self.recorded = s.players;
        self.telemetry = s.telemetry;
        // As a replay leaves it: past every fault the record saw start (live, the real-time clock
        // moves it on every tick).
        self.events_done_to = self.telemetry.faults.iter().map(|r| r.fault.at() + 1).max().unwrap_or(0);
        self.refreshing = s.refreshing;
        (self.restarted, self.unchecked) = (s.restarted, s.unchecked);
        (self.repairing, self.startup_seconds) = (s.repairing, s.startup_seconds);
        Ok(())
    }

    /// The players as they registered.
    pub(super) fn note_header(&mut self, h: &Header) {
        for (r, (listen, pid, incarnation)) in self.recorded.iter_mut().zip(&h.players) {
            *r = Recorded { listen: listen.clone(), pid: *pid, incarnation: *incarnation, ..Recorded::default() };
        }
    }

    /// What an entry made (live) or replayed does to the record's view of its player, as
    /// `replay` does it to the slot.
    pub(super) fn note(&mut self, e: &Entry) {
        match e {
            Entry::Header(h) => self.note_header(h),
            Entry::Batch { from, incarnation, batch, .. } => {
                let Some(r) = self.recorded.get_mut(from.index()) else { return };
                r.incarnation = *incarnation;
                if batch.seq == 0 || batch.seq > r.batches_seen {
                    r.batches_seen = r.batches_seen.max(batch.seq);
                }
            }
            Entry::Fault { index, coalesced: false, .. } => {
                if let Some(Fault::Kill { player, .. }) = self.sc().faults.get(*index as usize) {
                    let p = *player;
                    if let Some(r) = self.recorded.get_mut(p.index()) {
                        r.killed = true;
                    }
                }
            }
            Entry::Welcomed { id, incarnation, listen, pid, .. } => {
                let Some(r) = self.recorded.get_mut(id.index()) else { return };
                (r.listen, r.pid, r.killed) = (listen.clone(), *pid, false);
                if r.incarnation != *incarnation {
                    (r.incarnation, r.batches_seen) = (*incarnation, 0);
                }
            }
            _ => {}
        }
    }
}
