//! Who is registered, live, down or rejoining, and the decisions a restart needs: which
//! neighbours to ask for the restarted player's state, and the recovery built from their answers.
//! No I/O here; the coordinator's loop carries the decisions out.

use crate::core::graph::Graph;
use crate::core::id::PlayerId;
use crate::core::sampling::Sampling;
use crate::net::proto::{ClockMode, Nonce, Recovery};
use crate::net::transport::Writer;
use crate::player::StreamState;

#[derive(Debug)]
pub(super) enum Phase {
    Live,
    /// Killed on purpose: its connection is expected to drop.
    Dying,
    Down,
    /// Re-registered; waiting for its neighbours' state, then for Ready.
    Rejoining(Rejoin),
    /// Sent its Welcome; waiting for Ready.
    Welcomed,
}

#[derive(Debug)]
pub(super) struct Rejoin {
    pub(super) nonce: Nonce,
    pub(super) asked: Vec<PlayerId>,
    pub(super) shares: Vec<Share>,
    pub(super) listen: String,
}

/// A neighbour's answer to ShareState: its copy of the restarted player's stream, and its own.
#[derive(Debug, Clone)]
pub(super) struct Share {
    pub(super) from: PlayerId,
    pub(super) copy: StreamState,
    pub(super) own: StreamState,
}

pub(super) struct Slot {
    pub(super) writer: Option<Writer>,
    /// Bumped at every registration, so messages of a dead connection are told apart.
    pub(super) gen: u32,
    pub(super) phase: Phase,
    pub(super) listen: String,
    pub(super) pid: u32,
}

pub(super) struct Roster {
    slots: Vec<Slot>,
}

/// Why a registration is refused.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Refusal {
    /// The id is registered and not down.
    NotDown,
    /// A restarted player with no live neighbour to rebuild it from.
    NoHolder,
}

impl Roster {
    pub(super) fn new(players: usize) -> Self {
        Self { slots: (0..players).map(|_| Slot { writer: None, gen: 0, phase: Phase::Down, listen: String::new(), pid: 0 }).collect() }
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

    pub(super) fn pids(&self) -> Vec<u32> {
        self.slots.iter().map(|s| s.pid).collect()
    }

    /// A new connection for `id`; returns its generation.
    pub(super) fn attach(&mut self, id: PlayerId, writer: Writer, listen: String, pid: u32) -> u32 {
        let slot = self.slot_mut(id);
        slot.gen += 1;
        slot.writer = Some(writer);
        slot.listen = listen;
        slot.pid = pid;
        slot.gen
    }

    /// A killed player registers again: the live neighbours to ask for its state.
    pub(super) fn rejoin_holders(&self, id: PlayerId, graph: &Graph) -> Result<Vec<PlayerId>, Refusal> {
        if !matches!(self.slot(id).phase, Phase::Down) {
            return Err(Refusal::NotDown);
        }
        let asked: Vec<PlayerId> =
            graph.neighbors(id.index()).iter().map(|&(j, _)| PlayerId::from_index(j)).filter(|&j| self.is_live(j)).collect();
        if asked.is_empty() {
            return Err(Refusal::NoHolder);
        }
        Ok(asked)
    }

    /// Records a share for rejoining player `of`; once every asked neighbour answered, the slot
    /// moves to Welcomed and the completed rejoin is returned.
    pub(super) fn add_share(&mut self, of: PlayerId, share: Share) -> Option<Rejoin> {
        let slot = self.slot_mut(of);
        let Phase::Rejoining(r) = &mut slot.phase else { return None };
        if !r.asked.contains(&share.from) || r.shares.iter().any(|s| s.from == share.from) {
            return None;
        }
        r.shares.push(share);
        if r.shares.len() < r.asked.len() {
            return None;
        }
        match std::mem::replace(&mut slot.phase, Phase::Welcomed) {
            Phase::Rejoining(r) => Some(r),
            _ => unreachable!("matched above"),
        }
    }
}

/// The recovery a restarted player is welcomed with: the copy of its stream furthest along (the
/// owner's newest x_hat; in lockstep all copies are equal) and each neighbour's own stream.
pub(super) fn recovery(shares: &[Share], clock: ClockMode, next_tick: u64, sampling: &Sampling) -> Option<Recovery> {
    let best = shares.iter().max_by_key(|s| s.copy.next_k)?;
    if best.copy.next_k == 0 {
        return None;
    }
    let time = match clock {
        ClockMode::Lockstep => sampling.time(best.copy.next_k.saturating_sub(1)),
        // The clock went on while it was down; it resumes at the tick to come.
        ClockMode::Realtime => sampling.time(next_tick),
    };
    Some(Recovery { own: best.copy.clone(), peers: shares.iter().map(|s| (s.from, s.own.clone())).collect(), next_tick, time })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::quantizer::Epoch;

    fn state(next_k: u64) -> StreamState {
        StreamState { next_k, xhat: vec![next_k as f64], epoch: Epoch { k0: 0, scale: 1.0 } }
    }

    fn id(n: u32) -> PlayerId {
        PlayerId::from_number(n).unwrap()
    }

    fn live(n: usize) -> Roster {
        let mut r = Roster::new(n);
        for s in &mut r.slots {
            s.phase = Phase::Live;
        }
        r
    }

    #[test]
    fn a_restart_asks_only_live_neighbours() {
        let g = Graph::ring(5).unwrap();
        let mut r = live(5);
        assert_eq!(r.rejoin_holders(id(5), &g), Err(Refusal::NotDown));
        r.slot_mut(id(5)).phase = Phase::Down;
        assert_eq!(r.rejoin_holders(id(5), &g), Ok(vec![id(1), id(4)]));
        r.slot_mut(id(4)).phase = Phase::Down;
        assert_eq!(r.rejoin_holders(id(5), &g), Ok(vec![id(1)]));
        r.slot_mut(id(1)).phase = Phase::Dying;
        assert_eq!(r.rejoin_holders(id(5), &g), Err(Refusal::NoHolder));
    }

    #[test]
    fn a_rejoin_completes_once_every_asked_neighbour_answered_once() {
        let mut r = live(5);
        let rejoin = Rejoin { nonce: [0; 32], asked: vec![id(1), id(4)], shares: Vec::new(), listen: "x".into() };
        r.slot_mut(id(5)).phase = Phase::Rejoining(rejoin);
        let share = |from| Share { from: id(from), copy: state(7), own: state(9) };
        assert!(r.add_share(id(5), share(1)).is_none());
        assert!(r.add_share(id(5), share(1)).is_none(), "a second answer from the same neighbour is ignored");
        assert!(r.add_share(id(5), share(3)).is_none(), "an answer nobody asked for is ignored");
        let done = r.add_share(id(5), share(4)).expect("both answered");
        assert_eq!(done.shares.len(), 2);
        assert!(matches!(r.slot(id(5)).phase, Phase::Welcomed));
        assert!(r.add_share(id(5), share(4)).is_none());
    }

    #[test]
    fn recovery_takes_the_copy_furthest_along() {
        let s = Sampling { period: 0.1, ticks: 400, message_bits: 24.0 };
        let shares = vec![Share { from: id(1), copy: state(7), own: state(9) }, Share { from: id(4), copy: state(8), own: state(8) }];
        let r = recovery(&shares, ClockMode::Lockstep, 8, &s).unwrap();
        assert_eq!(r.own.next_k, 8);
        assert_eq!(r.time.to_bits(), s.time(7).to_bits());
        assert_eq!(r.peers.len(), 2);
        assert_eq!(recovery(&shares, ClockMode::Realtime, 12, &s).unwrap().time.to_bits(), s.time(12).to_bits());
        let fresh = vec![Share { from: id(1), copy: state(0), own: state(0) }];
        assert!(recovery(&fresh, ClockMode::Lockstep, 0, &s).is_none(), "nothing sent yet: start from the scenario");
    }
}
