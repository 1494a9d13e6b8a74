//! Who is registered, live, down or rejoining, and the decisions restarts need, with no I/O.
//!
//! A restarted player needs its own stream and each neighbour's. Any live holder will do: the
//! stream's owner, or any of the owner's neighbours (each keeps a copy). Where no live holder is
//! left, the owner's own on-disk checkpoint will do; where that may still come (the owner is down
//! and checkpoints are kept), the rejoin waits for it; where nothing survives anywhere, the
//! stream is lost and starts again at full precision. Kills can come in any number and order:
//! the plan is made again whenever anyone's phase changes.

use std::collections::BTreeMap;
use std::time::Duration;

use super::core::ConnId;
use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::core::quantizer::Epoch;
use crate::core::sampling::Sampling;
use crate::net::proto::{ClockMode, Recovery, ToPlayer};
use crate::player::StreamState;

mod choice;
use choice::Choice;
pub(super) use choice::Offer;

#[derive(Debug)]
pub(super) enum Phase {
    Live,
    /// Killed on purpose: its connection is expected to drop.
    Dying,
    Down,
    /// Re-registered; gathering the streams it needs, then its Welcome.
    Rejoining(Box<Rejoin>),
    /// Sent its Welcome (so it holds its streams again); waiting for Ready.
    Welcomed,
    /// A resumed coordinator expects it back with its state (a continuing registration).
    Resuming,
}

/// A restarted player's rejoin: where each stream it needs comes from.
#[derive(Debug)]
pub(super) struct Rejoin {
    pub(super) listen: String,
    /// Its own stream as its checkpoint on disk holds it, if it kept one.
    pub(super) checkpoint: Option<StreamState>,
    /// Streams asked for: stream -> holders asked and not answered yet.
    pub(super) asked: BTreeMap<PlayerId, Vec<PlayerId>>,
    /// Streams gathered (from the offers, see [`choice`]), and those found lost.
    pub(super) got: BTreeMap<PlayerId, StreamState>,
    /// Every holder's answer so far, per stream.
    pub(super) offers: BTreeMap<PlayerId, Vec<Offer>>,
    /// Its own stream is the one its checkpoint offered, and no copy a tag proved was left to
    /// check it against: the restore is reported as unchecked.
    pub(super) own_unchecked: bool,
    /// The streams taken from their owners' checkpoints.
    pub(super) from_checkpoint: Vec<PlayerId>,
    /// Streams taken from a copy a tag proved only this far, and whether that copy's link was
    /// trusted (not found tampered with).
    pub(super) proven: BTreeMap<PlayerId, (u64, bool)>,
    pub(super) lost: Vec<PlayerId>,
    pub(super) since: Duration,
    /// Control messages for it (link faults, repairs) that came before its Welcome: its process
    /// reads nothing else first, so they go right after it.
    pub(super) held: Vec<ToPlayer>,
}

/// Messages held for one rejoining player; a rejoin is bounded in time, and so is this.
pub(super) const HELD_MAX: usize = 256;

impl Rejoin {
    pub(super) fn new(listen: String, checkpoint: Option<StreamState>, now: Duration) -> Self {
        Self {
            listen,
            checkpoint,
            asked: BTreeMap::new(),
            got: BTreeMap::new(),
            offers: BTreeMap::new(),
            own_unchecked: false,
            from_checkpoint: Vec::new(),
            proven: BTreeMap::new(),
            lost: Vec::new(),
            since: now,
            held: Vec::new(),
        }
    }
}

pub(super) struct Slot {
    /// The connection the coordinator sends on, while it has one.
    pub(super) conn: Option<ConnId>,
    /// The latest connection registered: messages of any other are a dead connection's.
    pub(super) gen: Option<ConnId>,
    pub(super) phase: Phase,
    pub(super) listen: String,
    pub(super) pid: u32,
    /// Down or rejoining: when it must be live again, and why it is gone.
    pub(super) due_back: Option<(Duration, String)>,
    /// The player's process (random per process), and the last of its batches taken and
    /// acknowledged: a batch sent again after a coordinator restart is recognised.
    pub(super) incarnation: u64,
    pub(super) batches_seen: u64,
    pub(super) acked_sent: u64,
}

pub(super) struct Roster {
    slots: Vec<Slot>,
}

/// Where a rejoining player's copy of one stream comes from.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Source {
    /// Ask these players (the owner, or else its neighbours that hold a copy).
    Ask(Vec<PlayerId>),
    /// The owner is rejoining with a checkpoint of its own stream.
    Checkpoint(StreamState),
    /// The owner is down and may come back with a checkpoint: wait for it.
    Wait,
    /// No copy survives anywhere.
    Lost,
}

impl Roster {
    pub(super) fn new(players: usize) -> Self {
        Self {
            slots: (0..players)
                .map(|_| Slot {
                    conn: None,
                    gen: None,
                    phase: Phase::Down,
                    listen: String::new(),
                    pid: 0,
                    due_back: None,
                    incarnation: 0,
                    batches_seen: 0,
                    acked_sent: 0,
                })
                .collect(),
        }
    }

    pub(super) fn slot(&self, id: PlayerId) -> &Slot {
        &self.slots[id.index()]
    }

    pub(super) fn slot_mut(&mut self, id: PlayerId) -> &mut Slot {
        &mut self.slots[id.index()]
    }

    pub(super) fn ids(&self) -> impl Iterator<Item = PlayerId> {
        PlayerId::all(self.slots.len())
    }

    pub(super) fn all_live(&self) -> bool {
        self.slots.iter().all(|s| matches!(s.phase, Phase::Live))
    }

    pub(super) fn is_live(&self, id: PlayerId) -> bool {
        matches!(self.slot(id).phase, Phase::Live)
    }

    /// Live or welcomed: it holds its own stream and its copies, and answers for them.
    pub(super) fn holds(&self, id: PlayerId) -> bool {
        matches!(self.slot(id).phase, Phase::Live | Phase::Welcomed)
    }

    pub(super) fn pids(&self) -> Vec<u32> {
        self.slots.iter().map(|s| s.pid).collect()
    }

    pub(super) fn not_live(&self) -> Vec<PlayerId> {
        self.ids().filter(|&i| !self.is_live(i)).collect()
    }

    /// A new connection for `id`; returns the one it replaces, which is to be closed.
    pub(super) fn attach(&mut self, id: PlayerId, conn: ConnId, listen: String, pid: u32, incarnation: u64) -> Option<ConnId> {
        let slot = self.slot_mut(id);
        slot.gen = Some(conn);
        let old = slot.conn.replace(conn);
        if slot.incarnation != incarnation {
            (slot.incarnation, slot.batches_seen, slot.acked_sent) = (incarnation, 0, 0);
        }
        slot.listen = listen;
        slot.pid = pid;
        old
    }

    /// Whether a registration for `id` may start a rejoin: only a player that is down, or that
    /// is dying (its new process may register before its old connection is seen closing), or
    /// one a resumed coordinator waited for that comes back as a new process.
    pub(super) fn may_rejoin(&self, id: PlayerId) -> bool {
        matches!(self.slot(id).phase, Phase::Down | Phase::Dying | Phase::Resuming)
    }

    /// Whether a continuing registration (same process, state kept) may take `id` back: after
    /// its connection dropped, or a coordinator restart; or at once, over a connection the
    /// coordinator has not yet seen close.
    pub(super) fn may_continue(&self, id: PlayerId, incarnation: u64) -> bool {
        let slot = self.slot(id);
        slot.incarnation == incarnation && matches!(slot.phase, Phase::Down | Phase::Resuming | Phase::Live)
    }

    pub(super) fn resuming(&self) -> Vec<PlayerId> {
        self.ids().filter(|&i| matches!(self.slot(i).phase, Phase::Resuming)).collect()
    }

    /// Where stream `s` can come from now; `checkpoints` says whether players keep them.
    pub(super) fn source(&self, graph: &Graph, s: PlayerId, checkpoints: bool) -> Source {
        if self.holds(s) {
            return Source::Ask(vec![s]);
        }
        let holders: Vec<PlayerId> =
            graph.neighbors(s.index()).iter().map(|&(j, _)| PlayerId::from_index(j)).filter(|&j| self.holds(j)).collect();
        if !holders.is_empty() {
            return Source::Ask(holders);
        }
        let resuming = |i: PlayerId| matches!(self.slot(i).phase, Phase::Resuming);
        if resuming(s) || graph.neighbors(s.index()).iter().any(|&(j, _)| resuming(PlayerId::from_index(j))) {
            // A holder is coming back with its state after the coordinator restarted.
            return Source::Wait;
        }
        match &self.slot(s).phase {
            Phase::Rejoining(r) => match &r.checkpoint {
                Some(c) => Source::Checkpoint(c.clone()),
                None => Source::Lost,
            },
            Phase::Down | Phase::Dying if checkpoints => Source::Wait,
            _ => Source::Lost,
        }
    }

    /// The rejoining players, in id order.
    pub(super) fn rejoining(&self) -> Vec<PlayerId> {
        self.ids().filter(|&i| matches!(self.slot(i).phase, Phase::Rejoining(_))).collect()
    }

    pub(super) fn rejoin_mut(&mut self, id: PlayerId) -> Option<&mut Rejoin> {
        match &mut self.slot_mut(id).phase {
            Phase::Rejoining(r) => Some(r),
            _ => None,
        }
    }

    /// A holder answered for `stream`: every rejoin that asked it takes the answer, and gathers
    /// the copy [`choice::choose`] picks of all it got.
    pub(super) fn answer(&mut self, offer: &Offer, stream: PlayerId) {
        for (i, slot) in self.slots.iter_mut().enumerate() {
            let Phase::Rejoining(r) = &mut slot.phase else { continue };
            let Some(asked) = r.asked.get_mut(&stream) else { continue };
            let Some(at) = asked.iter().position(|&h| h == offer.holder) else { continue };
            asked.remove(at);
            let offers = r.offers.entry(stream).or_default();
            offers.push(offer.clone());
            let own = (stream == PlayerId::from_index(i)).then_some(r.checkpoint.as_ref()).flatten();
            match choice::choose(offers, own) {
                Some(Choice::Copy(o)) => {
                    r.got.insert(stream, o.state.clone());
                    r.own_unchecked &= stream != PlayerId::from_index(i);
                    r.proven.insert(stream, (o.proven_to, o.proven));
                }
                Some(Choice::Checkpoint(c)) => {
                    r.got.insert(stream, c.clone());
                    r.own_unchecked = true;
                    r.proven.remove(&stream);
                }
                None => {}
            }
        }
    }

    /// A holder is gone: nobody waits for its answers any more.
    pub(super) fn holder_gone(&mut self, h: PlayerId) {
        for slot in &mut self.slots {
            if let Phase::Rejoining(r) = &mut slot.phase {
                for asked in r.asked.values_mut() {
                    asked.retain(|&x| x != h);
                }
            }
        }
    }
}

/// A stream started again at full precision after it was lost everywhere: its owner's initial
/// estimate, at a position past any it held, with the zoom-in restarted at s0.
pub(super) fn restarted_stream(init: &[f64], position: u64, scale0: f64) -> StreamState {
    StreamState { next_k: position, xhat: init.to_vec(), epoch: Epoch { k0: position, scale: scale0 } }
}

/// The recovery a restarted player is welcomed with.
pub(super) fn recovery(
    me: PlayerId,
    r: &Rejoin,
    lost: bool,
    own_checked: bool,
    clock: ClockMode,
    next_tick: u64,
    sampling: &Sampling,
) -> Recovery {
    let (got, proven) = (&r.got, &r.proven);
    let own = got[&me].clone();
    let time = match clock {
        ClockMode::Lockstep => sampling.time(own.next_k.saturating_sub(1).min(next_tick.saturating_sub(1))),
        // The clock went on while it was down; it resumes at the tick to come.
        ClockMode::Realtime => sampling.time(next_tick),
    };
    let mut peers: Vec<(PlayerId, StreamState)> = got.iter().filter(|(s, _)| **s != me).map(|(s, st)| (*s, st.clone())).collect();
    peers.sort_by_key(|p| p.0);
    let peers_proven = proven.iter().filter(|(s, _)| **s != me).map(|(s, &(k, trusted))| (*s, k, trusted)).collect();
    Recovery { own, peers, next_tick, time, reinit: lost, own_checked, peers_proven }
}

#[cfg(test)]
mod tests;
