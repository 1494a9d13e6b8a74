//! Lockstep over a channel: a neighbour's frame k takes effect at the arrival its link's
//! [`StreamModel`] computes, not at kT. Tick t runs once every frame due by time(t) is applied
//! (frames of ticks before t only), and frames are applied in order of arrival across links, the
//! flow stepped to each: the simulator's order, so the run stays bit-identical to `qnash sim`.

use crate::core::channel::StreamModel;
use crate::net::wire::Item;
use crate::player::Arrival;

use super::NodeCore;

impl NodeCore {
    /// Each link's channel, in neighbour order (lockstep only: real time refuses channels before
    /// a run starts).
    pub fn set_channels(&mut self, models: Vec<StreamModel>) {
        assert_eq!(models.len(), self.inbound.len(), "one channel a link");
        for (i, m) in models.into_iter().enumerate() {
            self.inbound[i].channel = Some(m);
            self.refresh_due(i);
        }
    }

    /// Real time over a channel: every link's sender holds its frames until they arrive.
    pub fn set_shaped(&mut self) {
        self.inbound.iter_mut().for_each(|l| l.shaped = true);
    }

    pub(super) fn over_channels(&self) -> bool {
        self.inbound.first().is_some_and(|l| l.channel.is_some())
    }

    /// Link i's next position and when its frame arrives, kept for the checks that cannot
    /// advance a model (`done` takes `&self`).
    pub(super) fn refresh_due(&mut self, i: usize) {
        let next = self.player.peer_next_k(self.peers[i]).unwrap_or(0);
        let l = &mut self.inbound[i];
        if let Some(m) = &mut l.channel {
            m.forget_before(next);
            l.due = Some((next, m.arrival(next)));
        }
    }

    /// Link i's next frame is due before tick t and not applied: tick t waits for it.
    pub(super) fn frame_due(&self, i: usize, t: u64) -> bool {
        let time = self.player.config().sampling.time(t);
        self.inbound[i].due.is_some_and(|(k, at)| k < t && at <= time)
    }

    /// When the front item of link i may be applied, over a channel: a frame at its arrival,
    /// anything else at once (None: not yet).
    fn front_time(&self, i: usize) -> Option<f64> {
        let l = &self.inbound[i];
        let item = l.queue.front()?;
        let t = self.player.next_tick();
        let drained = t >= self.run_ticks();
        match item {
            Item::Data { k, .. } if !l.distrusted => match l.due {
                Some((next, at)) if next == *k => (drained || self.frame_due(i, t)).then_some(at),
                // Out of order: dropped and counted at once.
                _ => Some(f64::NEG_INFINITY),
            },
            Item::State { state, .. } => (l.distrusted || drained || state.next_k <= t).then_some(f64::NEG_INFINITY),
            _ => Some(f64::NEG_INFINITY),
        }
    }

    /// The earliest arrival of a frame that must be applied before the next tick (or, the ticks
    /// done, at all) and has not been received: nothing later may be applied before it.
    fn awaited(&self) -> f64 {
        let t = self.player.next_tick();
        let drained = t >= self.run_ticks();
        let waiting = |i: &usize| self.inbound[*i].queue.is_empty() && !self.inbound[*i].distrusted;
        let due = |i: usize| self.inbound[i].due.filter(|&(k, _)| drained || k < t).map(|d| d.1);
        (0..self.inbound.len()).filter(waiting).filter_map(due).fold(f64::INFINITY, f64::min)
    }

    /// Applies every item that may be applied now, earliest first across links; whether any was.
    pub(super) fn apply_over_channels(&mut self, now: tokio::time::Instant) -> bool {
        let mut moved = false;
        loop {
            let next = (0..self.inbound.len()).filter_map(|i| self.front_time(i).map(|at| (at, i))).min_by(|a, b| a.0.total_cmp(&b.0));
            let Some((_, i)) = next.filter(|&(at, _)| at <= self.awaited()) else { return moved };
            let item = self.inbound[i].queue.pop_front().expect("front exists");
            self.apply(i, item, now);
            self.refresh_due(i);
            moved = true;
        }
    }

    /// Over a channel, when link i's frame takes effect: its arrival, the run's end at the latest
    /// (where it moves nothing); a state at once.
    pub(super) fn channel_arrival(&self, i: usize, item: &Item) -> Option<Arrival> {
        self.inbound[i].channel.as_ref()?;
        let end = self.player.config().sampling.end();
        Some(match (item, self.inbound[i].due) {
            (Item::Data { k, .. }, Some((next, at))) if next == *k => Arrival::At(at.min(end)),
            _ => Arrival::At(self.player.time()),
        })
    }
}
