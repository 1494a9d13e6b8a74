//! What the core does when a stream goes wrong: a copy tampered with, a neighbour restarted, a
//! rebuild asking for a copy.

use crate::core::id::PlayerId;
use crate::net::proto::{ClockMode, ToCoordinator};
use crate::net::wire::Item;
use crate::player::StreamState;

use super::{NodeCore, Output};

impl NodeCore {
    /// This player's copy of `peer`'s stream, or the last full-precision state waiting in its
    /// queue: lockstep holds a refresh or resync until its tick (one that sets the copy back,
    /// too), but the link already counts it as received, and a rebuilt owner must resume after
    /// it.
    pub(super) fn copy_with_queued(&self, peer: PlayerId) -> Option<StreamState> {
        let copy = self.player.peer_state(peer)?;
        let queued = self.slot(peer).and_then(|i| {
            self.inbound[i].queue.iter().rev().find_map(|it| match it {
                Item::State { state, .. } => Some(state.clone()),
                _ => None,
            })
        });
        Some(queued.unwrap_or(copy))
    }

    /// A link from `peer` was found changed on the way (a tag failed, its bytes did not parse or
    /// a frame did not decode): this player's copy held estimates its owner never sent, so its
    /// own state moved off the fault-free path by more than the zoom-in scale may follow.
    /// Its copy is not proven until the resync the link gets sets it again.
    /// What it holds back from that link (lockstep) is dropped: a state there, proven before,
    /// would end the distrust with forged frames behind it, and the resync supersedes it all.
    pub fn tampered(&mut self, peer: PlayerId) {
        if let Some(i) = self.slot(peer) {
            self.inbound[i].distrusted = true;
            self.inbound[i].queue.clear();
        }
        self.refresh_from_now(peer, "its stream was tampered with");
    }

    /// The coordinator asks for its copy of `stream` (its own, or a neighbour's) for a rebuild:
    /// proven if its link was never found tampered with, and as far as the last tag.
    pub(super) fn share_state(&mut self, stream: PlayerId) {
        let state = if stream == self.id { Some(self.player.own_state()) } else { self.copy_with_queued(stream) };
        let Some(state) = state else {
            return tracing::warn!(%stream, "asked to share the state of a stream this player does not hold");
        };
        let (proven, proven_to) = match self.slot(stream) {
            Some(i) => (!self.inbound[i].distrusted && !self.inbound[i].handed_unproven, self.inbound[i].proven_to.min(state.next_k)),
            None => (true, state.next_k),
        };
        self.out.push_back(Output::Report(ToCoordinator::StateShare { stream, state, proven, proven_to }));
    }

    /// A tag proved `peer`'s stream up to position k.
    pub fn proven(&mut self, peer: PlayerId, k: u64) {
        if let Some(i) = self.slot(peer) {
            self.inbound[i].proven_to = k;
        }
    }

    /// A restarted player's copies, as the coordinator took them: proven only as far as the
    /// copy each came from was, and shared as unproven until a state sets them where that copy
    /// was found tampered with (neither is more proven for being handed on).
    pub fn vouched(&mut self, proven: &[(PlayerId, u64, bool)]) {
        for &(peer, k, trusted) in proven {
            if let Some(i) = self.slot(peer) {
                self.inbound[i].proven_to = self.inbound[i].proven_to.min(k);
                self.inbound[i].handed_unproven = !trusted;
            }
        }
    }

    /// In lockstep, refresh on saturation from now on, as the coordinator orders when it sees a
    /// divergence; its order can come late (a stopped coordinator) or never. A neighbour's
    /// refresh spreads it: this player follows the estimate that jumped.
    pub(super) fn refresh_from_now(&mut self, peer: PlayerId, why: &str) {
        if self.params.clock == ClockMode::Lockstep && self.params.refresh_after > 0 && !self.player.refreshes() {
            tracing::info!(%peer, why, "refreshing on saturation from now on");
            self.player.enable_refresh(self.params.refresh_after);
        }
    }

    /// `peer` restarted and was rebuilt from the copies as applied: items its dead process sent
    /// that lockstep still held back are superseded. Returns where its stream goes on.
    pub fn peer_restarted(&mut self, peer: PlayerId) -> u64 {
        let next = self.player.peer_next_k(peer).unwrap_or(0);
        if let Some(i) = self.slot(peer) {
            // Its dead process's tags proved nothing of what its new one sends.
            self.inbound[i].proven_to = self.inbound[i].proven_to.min(next);
            // Its new process went on from the clock's tick, its stream from where it stood.
            self.inbound[i].unaligned = true;
            let held = self.inbound[i].queue.drain(..).filter(|it| matches!(it, Item::Data { .. } | Item::State { .. })).count();
            // Not counted: the accounts follow the stream's positions, and the rebuilt process
            // sends these positions again.
            if held > 0 {
                tracing::warn!(%peer, held, next, "peer restarted: items of its old process not applied yet are dropped; it sends them again");
            }
        }
        next
    }
}
