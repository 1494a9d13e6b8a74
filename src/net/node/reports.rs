//! The control link's reliability with no I/O: batches numbered within this process, kept until
//! the coordinator says they are on its disk, and sent again, in order, to a coordinator that
//! comes back; while no connection is up, only the batches wait (anything else is moot by then).

use std::collections::VecDeque;

use crate::net::proto::{Batch, ToCoordinator};

/// Batches kept for a coordinator that may restart: about ten seconds of telemetry at the
/// default batch size even at 100,000 ticks per second; older ones are given up, counted.
pub(super) const UNACKED_MAX: usize = 16_384;

#[derive(Debug, Default)]
pub struct Reports {
    connected: bool,
    /// Batches numbered in this process, and those not acknowledged yet.
    seq: u64,
    acked: u64,
    unacked: VecDeque<Box<Batch>>,
    given_up: u64,
}

impl Reports {
    /// With the first registration's connection up.
    pub fn connected() -> Self {
        Self { connected: true, ..Self::default() }
    }

    pub fn is_connected(&self) -> bool {
        self.connected
    }

    /// `msg` as it goes out now, if a connection is up. A batch is numbered and kept until
    /// acknowledged; without a connection it only waits.
    pub fn report(&mut self, mut msg: ToCoordinator) -> Option<ToCoordinator> {
        if let ToCoordinator::Batch(b) = &mut msg {
            self.seq += 1;
            b.seq = self.seq;
            if self.unacked.len() >= UNACKED_MAX {
                self.unacked.pop_front();
                self.given_up += 1;
            }
            self.unacked.push_back(b.clone());
        }
        self.connected.then_some(msg)
    }

    /// The coordinator has batches up to `through` on disk.
    pub fn ack(&mut self, through: u64) {
        self.acked = self.acked.max(through);
        while self.unacked.front().is_some_and(|b| b.seq <= self.acked) {
            self.unacked.pop_front();
        }
    }

    pub fn acked(&self) -> u64 {
        self.acked
    }

    /// Batches given up unacknowledged because too many waited.
    pub fn given_up(&self) -> u64 {
        self.given_up
    }

    /// The connection is gone: nothing more goes out until another is up.
    pub fn lost(&mut self) {
        self.connected = false;
    }

    /// A new connection to a coordinator holding batches up to `have`: the ones after it go
    /// again, in order.
    pub fn reconnected(&mut self, have: u64) -> Vec<ToCoordinator> {
        self.connected = true;
        self.ack(have);
        self.unacked.iter().cloned().map(ToCoordinator::Batch).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(done: u64) -> ToCoordinator {
        ToCoordinator::Batch(Box::new(Batch { seq: 0, done, rows: vec![], digests: vec![], overhead_bytes: vec![] }))
    }

    fn seqs(msgs: &[ToCoordinator]) -> Vec<(u64, u64)> {
        msgs.iter().filter_map(|m| if let ToCoordinator::Batch(b) = m { Some((b.seq, b.done)) } else { None }).collect()
    }

    #[test]
    fn batches_are_numbered_and_only_the_unacknowledged_go_again_in_order() {
        let mut r = Reports::connected();
        let sent: Vec<_> = (10..14).filter_map(|d| r.report(batch(d))).collect();
        assert_eq!(seqs(&sent), vec![(1, 10), (2, 11), (3, 12), (4, 13)]);
        r.ack(2);
        r.lost();
        assert!(r.report(batch(14)).is_none(), "no connection: it waits");
        assert!(r.report(ToCoordinator::Ready { peers: 2 }).is_none(), "and anything else is dropped");
        // The new coordinator has batch 3 on disk already.
        let again = r.reconnected(3);
        assert_eq!(seqs(&again), vec![(4, 13), (5, 14)]);
        assert_eq!(r.acked(), 3);
        assert!(r.report(ToCoordinator::Ready { peers: 2 }).is_some());
    }

    #[test]
    fn an_old_ack_never_moves_the_acknowledgement_back() {
        let mut r = Reports::connected();
        (0..3).for_each(|d| drop(r.report(batch(d))));
        r.ack(3);
        r.ack(1);
        assert_eq!(r.acked(), 3);
        assert!(r.reconnected(0).is_empty(), "everything was acknowledged once");
    }

    #[test]
    fn past_the_cap_the_oldest_batches_are_given_up_and_counted() {
        let mut r = Reports::default();
        for d in 0..UNACKED_MAX as u64 + 2 {
            r.report(batch(d));
        }
        assert_eq!(r.given_up(), 2);
        let again = r.reconnected(0);
        assert_eq!(again.len(), UNACKED_MAX);
        assert_eq!(seqs(&again[..1]), vec![(3, 2)]);
    }
}
