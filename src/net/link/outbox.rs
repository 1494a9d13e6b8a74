//! The sender's side of a link's stream, with no I/O: every frame produced so far, the newest
//! `cap` of them kept for replay, and the decision a reconnect needs (nothing, replay from k, or
//! a full-precision resync).

use std::collections::VecDeque;
use std::sync::Arc;

use super::OutFrame;
use crate::net::proto::Resync;

#[derive(Debug)]
pub(super) struct Outbox {
    pub(super) history: VecDeque<OutFrame>,
    produced: u64,
    latest: Option<Arc<Resync>>,
    cap: usize,
    /// A refresh the peer has not been given yet: its decoder state cannot follow from frames.
    refresh_pending: bool,
}

/// What a reconnect sends the peer, given where the peer says it stands.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Plan {
    Nothing,
    /// Every kept frame from this stream position on.
    Replay(u64),
    Resync(Resync),
}

impl Outbox {
    /// `produced` frames exist already (by an earlier incarnation), `latest` is the stream state
    /// after the last of them.
    pub(super) fn new(cap: usize, produced: u64, latest: Option<Resync>) -> Self {
        Self { history: VecDeque::new(), produced, latest: latest.map(Arc::new), cap, refresh_pending: false }
    }

    pub(super) fn push(&mut self, f: OutFrame) {
        self.produced = f.next_k;
        self.latest = Some(f.state.clone());
        if f.refresh() {
            // Frames before a refresh cannot rebuild the refreshed state: only a resync can.
            self.history.clear();
            self.refresh_pending = true;
            return;
        }
        self.history.push_back(f);
        while self.history.len() > self.cap {
            self.history.pop_front();
        }
    }

    pub(super) fn plan(&self, resume: u64) -> Result<Plan, String> {
        if resume > self.produced {
            return Err(format!("peer resumes at k = {resume}, but only {} frames exist", self.produced));
        }
        if self.refresh_pending {
            return Ok(Plan::Resync(self.latest.as_deref().expect("a refresh follows a frame").clone()));
        }
        if resume == self.produced {
            return Ok(Plan::Nothing);
        }
        if self.history.front().is_some_and(|f| f.k <= resume) {
            return Ok(Plan::Replay(resume));
        }
        Ok(Plan::Resync(self.latest.as_deref().expect("frames were produced").clone()))
    }

    /// The peer now holds the newest state.
    pub(super) fn resync_sent(&mut self) {
        self.refresh_pending = false;
    }

    /// The kept frames from stream position `from` on.
    pub(super) fn replay_from(&self, from: u64) -> impl Iterator<Item = &OutFrame> {
        self.history.iter().filter(move |f| f.k >= from)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::quantizer::Epoch;

    fn frame(k: u64, refresh: bool) -> OutFrame {
        let next_k = if refresh { k + 2 } else { k + 1 };
        let state = Resync { next_k, xhat: vec![k as f64], epoch: Epoch { k0: 0, scale: 1.0 } };
        OutFrame { k, next_k, bytes: vec![k as u8].into(), payload_bits: 8, state: Arc::new(state) }
    }

    fn outbox(cap: usize, frames: u64) -> Outbox {
        let mut o = Outbox::new(cap, 0, None);
        (0..frames).for_each(|k| o.push(frame(k, false)));
        o
    }

    #[test]
    fn a_peer_that_is_caught_up_needs_nothing() {
        assert_eq!(outbox(4, 10).plan(10), Ok(Plan::Nothing));
        assert_eq!(outbox(4, 0).plan(0), Ok(Plan::Nothing));
    }

    #[test]
    fn a_gap_inside_the_history_is_replayed_exactly() {
        let o = outbox(4, 10);
        assert_eq!(o.plan(6), Ok(Plan::Replay(6)));
        assert_eq!(o.replay_from(6).map(|f| f.k).collect::<Vec<_>>(), vec![6, 7, 8, 9]);
        assert_eq!(o.plan(9), Ok(Plan::Replay(9)));
    }

    #[test]
    fn a_gap_older_than_the_history_is_resynchronised_to_the_newest_state() {
        let o = outbox(4, 10);
        match o.plan(5) {
            Ok(Plan::Resync(r)) => assert_eq!(r.next_k, 10),
            other => panic!("{other:?}"),
        }
        // With no history at all every gap is a resync.
        assert!(matches!(outbox(0, 3).plan(1), Ok(Plan::Resync(_))));
    }

    #[test]
    fn a_peer_ahead_of_the_stream_is_an_error() {
        assert!(outbox(4, 3).plan(4).is_err());
    }

    #[test]
    fn a_refresh_clears_the_history_and_forces_one_resync() {
        let mut o = outbox(8, 3);
        o.push(frame(3, true));
        assert!(o.history.is_empty());
        match o.plan(5) {
            Ok(Plan::Resync(r)) => assert_eq!(r.next_k, 5),
            other => panic!("{other:?}"),
        }
        o.resync_sent();
        assert_eq!(o.plan(5), Ok(Plan::Nothing));
        o.push(frame(5, false));
        assert_eq!(o.plan(5), Ok(Plan::Replay(5)));
    }

    #[test]
    fn a_restarted_sender_continues_its_stream_position() {
        let latest = Resync { next_k: 7, xhat: vec![1.0], epoch: Epoch { k0: 0, scale: 1.0 } };
        let o = Outbox::new(4, 7, Some(latest));
        assert_eq!(o.plan(7), Ok(Plan::Nothing));
        assert!(matches!(o.plan(3), Ok(Plan::Resync(r)) if r.next_k == 7));
    }
}
