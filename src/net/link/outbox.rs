//! The sender's side of a link's stream, with no I/O: every item produced so far (data frames
//! and stream-state controls), the newest `cap` of them kept for replay, the stream states of
//! the last few positions, and the decision a reconnect needs: nothing, a replay from where the
//! peer stands, or full-precision resyncs.

use std::collections::VecDeque;

use super::OutItem;
use crate::net::proto::{Resume, Resync};

/// Stream states kept whatever the history: enough to resync a lockstep peer to exactly the
/// position it needs and then each position after it (a peer is at most one tick behind).
const STATES: usize = 4;

#[derive(Debug)]
pub(super) struct Outbox {
    items: VecDeque<OutItem>,
    states: VecDeque<std::sync::Arc<Resync>>,
    /// The next stream position.
    produced: u64,
    cap: usize,
}

/// What a reconnect sends the peer, given where the peer says it stands.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Plan {
    Nothing,
    /// Every kept item from this index of the history on.
    Replay(usize),
    /// These states, in order, each a full-precision resync.
    Resync(Vec<Resync>),
}

impl Outbox {
    /// `produced` positions exist already (by an earlier incarnation), `latest` is the stream
    /// state there.
    pub(super) fn new(cap: usize, produced: u64, latest: Option<Resync>) -> Self {
        Self { items: VecDeque::new(), states: latest.map(std::sync::Arc::new).into_iter().collect(), produced, cap }
    }

    pub(super) fn produced(&self) -> u64 {
        self.produced
    }

    pub(super) fn push(&mut self, item: OutItem) {
        self.produced = item.state.next_k;
        if self.states.back().is_some_and(|s| s.next_k == item.state.next_k) {
            self.states.pop_back();
        }
        self.states.push_back(item.state.clone());
        while self.states.len() > STATES {
            self.states.pop_front();
        }
        self.items.push_back(item);
        while self.items.len() > self.cap {
            self.items.pop_front();
        }
    }

    pub(super) fn plan(&self, resume: &Resume) -> Result<Plan, String> {
        if resume.next_k > self.produced {
            // The peer applied frames this stream does not have: this player was rebuilt from
            // copies taken before the last frames of its dead process arrived there. The peer
            // is set back to this stream, at full precision.
            return match self.states.back() {
                Some(newest) => Ok(Plan::Resync(vec![(**newest).clone()])),
                None => Err(format!("peer resumes at k = {}, but only {} positions exist", resume.next_k, self.produced)),
            };
        }
        if !resume.resync {
            if resume.next_k == self.produced {
                // A repair takes no position of its own: one queued while the link was down is
                // still owed to a peer that has every frame.
                let owed = self.items.iter().position(|it| it.k >= resume.next_k);
                return Ok(owed.map_or(Plan::Nothing, Plan::Replay));
            }
            // Replay from the first kept item at the peer's position: the stream from there on
            // is exactly what it missed.
            if let Some(i) = self.items.iter().position(|it| it.k >= resume.next_k) {
                if self.items[i].k == resume.next_k {
                    return Ok(Plan::Replay(i));
                }
            }
        }
        if self.states.is_empty() {
            // Nothing was ever produced, so there is nothing to resynchronise a distrustful
            // peer to: it is where the stream is.
            return Ok(Plan::Nothing);
        }
        Ok(Plan::Resync(self.resyncs(resume)))
    }

    /// The kept states that bring the peer forward: from the one at the position it needs (or
    /// the oldest past it) to the newest; just the newest when it needs no particular one.
    fn resyncs(&self, resume: &Resume) -> Vec<Resync> {
        let Some(newest) = self.states.back() else { return Vec::new() };
        if resume.need == u64::MAX || resume.need >= newest.next_k {
            return vec![(**newest).clone()];
        }
        let floor = resume.need.max(resume.next_k + if resume.resync { 0 } else { 1 });
        let from = self.states.iter().position(|s| s.next_k >= floor).unwrap_or(self.states.len() - 1);
        self.states.iter().skip(from).map(|s| (**s).clone()).collect()
    }

    /// The kept items from history index `from` on.
    pub(super) fn replay_from(&self, from: usize) -> impl Iterator<Item = &OutItem> {
        self.items.iter().skip(from)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::core::quantizer::Epoch;
    use crate::net::link::OutKind;
    use crate::net::wire::Control;

    fn state(next_k: u64) -> Resync {
        Resync { next_k, xhat: vec![next_k as f64], epoch: Epoch { k0: 0, scale: 1.0 } }
    }

    fn data(k: u64) -> OutItem {
        OutItem { k, kind: OutKind::Data { payload_bits: 8 }, bytes: vec![k as u8].into(), state: Arc::new(state(k + 1)) }
    }

    fn refresh(k: u64) -> OutItem {
        OutItem { k, kind: OutKind::State(Control::Refresh), bytes: vec![0xff].into(), state: Arc::new(state(k + 1)) }
    }

    fn outbox(cap: usize, frames: u64) -> Outbox {
        let mut o = Outbox::new(cap, 0, None);
        (0..frames).for_each(|k| o.push(data(k)));
        o
    }

    fn realtime(k: u64) -> Resume {
        Resume::at(k, u64::MAX)
    }

    #[test]
    fn a_peer_ahead_of_a_rebuilt_stream_is_set_back_to_it_and_a_fresh_one_is_refused() {
        let mut o = Outbox::new(4, 7, Some(state(7)));
        assert_eq!(o.plan(&realtime(9)), Ok(Plan::Resync(vec![state(7)])));
        o.push(data(7));
        assert_eq!(o.plan(&realtime(9)), Ok(Plan::Resync(vec![state(8)])));
        assert!(outbox(4, 0).plan(&realtime(3)).is_err(), "nothing was produced: a lie, not a rebuild");
    }

    #[test]
    fn a_peer_that_is_caught_up_needs_nothing() {
        assert_eq!(outbox(4, 10).plan(&realtime(10)), Ok(Plan::Nothing));
        assert_eq!(outbox(4, 0).plan(&realtime(0)), Ok(Plan::Nothing));
    }

    #[test]
    fn a_gap_inside_the_history_is_replayed_exactly() {
        let o = outbox(4, 10);
        assert_eq!(o.plan(&realtime(6)), Ok(Plan::Replay(0)));
        assert_eq!(o.replay_from(0).map(|f| f.k).collect::<Vec<_>>(), vec![6, 7, 8, 9]);
        assert_eq!(o.plan(&realtime(9)), Ok(Plan::Replay(3)));
    }

    #[test]
    fn a_gap_older_than_the_history_is_resynchronised() {
        let o = outbox(4, 10);
        assert_eq!(o.plan(&realtime(5)), Ok(Plan::Resync(vec![state(10)])), "real time: the newest state");
        // Lockstep: exactly the position the peer needs, then each one after.
        assert_eq!(o.plan(&Resume::at(5, 9)), Ok(Plan::Resync(vec![state(9), state(10)])));
        // With no history at all every gap is a resync, still exact.
        let z = outbox(0, 3);
        assert_eq!(z.plan(&Resume::at(1, 2)), Ok(Plan::Resync(vec![state(2), state(3)])));
        assert_eq!(z.plan(&Resume::at(2, 2)), Ok(Plan::Resync(vec![state(3)])));
    }

    #[test]
    fn a_refresh_in_the_history_is_replayed_in_place() {
        let mut o = outbox(8, 3);
        o.push(refresh(3));
        o.push(data(4));
        assert_eq!(o.produced(), 5);
        assert_eq!(o.plan(&realtime(2)), Ok(Plan::Replay(2)));
        assert_eq!(o.replay_from(2).map(|f| f.k).collect::<Vec<_>>(), vec![2, 3, 4]);
    }

    #[test]
    fn a_repair_queued_while_the_link_was_down_is_owed_to_a_peer_that_has_every_frame() {
        let mut o = outbox(16, 10);
        // A repair takes no position: at 10, the stream still at 10.
        let mut repair = data(10);
        repair.kind = OutKind::State(Control::Repair);
        repair.state = Arc::new(state(10));
        o.push(repair);
        assert_eq!(o.produced(), 10);
        assert_eq!(o.plan(&realtime(10)), Ok(Plan::Replay(10)));
        assert_eq!(o.replay_from(10).map(|f| f.k).collect::<Vec<_>>(), vec![10]);
    }

    #[test]
    fn a_copy_that_cannot_be_trusted_is_resynchronised_even_when_caught_up() {
        let o = outbox(4, 10);
        let resume = Resume { next_k: 10, need: u64::MAX, resync: true };
        assert_eq!(o.plan(&resume), Ok(Plan::Resync(vec![state(10)])));
    }

    #[test]
    fn a_distrustful_peer_of_a_stream_with_no_positions_needs_nothing() {
        let resume = Resume { next_k: 0, need: u64::MAX, resync: true };
        assert_eq!(outbox(4, 0).plan(&resume), Ok(Plan::Nothing));
    }

    #[test]
    fn a_restarted_sender_continues_its_stream_position() {
        let o = Outbox::new(4, 7, Some(state(7)));
        assert_eq!(o.plan(&realtime(7)), Ok(Plan::Nothing));
        assert_eq!(o.plan(&realtime(3)), Ok(Plan::Resync(vec![state(7)])));
    }
}
