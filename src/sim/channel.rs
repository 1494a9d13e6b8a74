//! Frames over channels: each directed edge's frames cross its [`StreamModel`] and take effect at
//! their arrival, the receiver's flow stepped piecewise between arrivals. A networked lockstep
//! player applies the same frames at the same f64 times (`net::node`), so the two agree bit for
//! bit.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};
use std::sync::Arc;

use crate::core::channel::StreamModel;
use crate::core::id::PlayerId;
use crate::net::proto::RunParams;
use crate::net::wire::Wire;
use crate::player::{Arrival, Outgoing, Player};
use crate::record::EdgeChannel;
use crate::scenario::Setup;

struct Link {
    from: PlayerId,
    to: PlayerId,
    model: StreamModel,
    /// Sent, not yet applied: (arrival, frame), oldest first.
    pending: VecDeque<(f64, Arc<[u8]>)>,
}

pub(super) struct Channels {
    /// Every directed edge, sender by sender, each sender's in neighbour order.
    links: Vec<Link>,
    /// Each receiver's in-links.
    into: Vec<Vec<usize>>,
    /// Kept from call to call, so that applying allocates nothing.
    heap: BinaryHeap<Reverse<(Time, usize)>>,
}

/// An arrival, ordered (arrivals are finite).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Time(f64);

impl Eq for Time {}

impl PartialOrd for Time {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Time {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

impl Channels {
    /// None without a `[channel]`. The stream is framed as `qnash run`'s default links frame it
    /// (their tags count), so that a lockstep run with the default flags carries the same bytes.
    pub(super) fn new(setup: &Setup) -> Option<Self> {
        setup.scenario.channel.as_ref()?;
        let p = RunParams::DEFAULT;
        let framing = Wire::new(setup.codec(), p.tag_bytes as usize).framing(p.tag_every as u64);
        let graph = &setup.scenario.graph;
        let mut links = Vec::new();
        let mut into = vec![Vec::new(); graph.players()];
        for i in 0..graph.players() {
            for &(j, _) in graph.neighbors(i) {
                let (from, to) = (PlayerId::from_index(i), PlayerId::from_index(j));
                let model = setup.stream_model(from, to, framing).expect("the scenario has a channel");
                into[j].push(links.len());
                links.push(Link { from, to, model, pending: VecDeque::new() });
            }
        }
        Some(Self { links, into, heap: BinaryHeap::new() })
    }

    /// Tick k's frames enter their channels.
    pub(super) fn send(&mut self, k: u64, out: &[Outgoing]) {
        let mut shared: Vec<Option<Arc<[u8]>>> = vec![None; out.len()];
        for l in &mut self.links {
            let i = l.from.index();
            let frame = shared[i].get_or_insert_with(|| out[i].frame.as_slice().into()).clone();
            let at = l.model.arrival(k);
            l.model.forget_before(k + 1);
            l.pending.push_back((at, frame));
        }
    }

    /// Every frame that arrived by `now` is applied, in order of arrival, each receiver's flow
    /// stepped to it first; with `end`, every frame left, those after the end at the end (where
    /// they move nothing).
    pub(super) fn apply_due(&mut self, players: &mut [Player], now: f64, end: bool) {
        // The in-links' fronts, earliest first: O(log d) a frame, for any degree.
        let mut heap = std::mem::take(&mut self.heap);
        for (j, ins) in self.into.iter().enumerate() {
            heap.clear();
            heap.extend(ins.iter().filter_map(|&e| self.links[e].pending.front().map(|f| Reverse((Time(f.0), e)))));
            while let Some(&Reverse((Time(at), e))) = heap.peek() {
                if !end && at > now {
                    break;
                }
                heap.pop();
                let (_, frame) = self.links[e].pending.pop_front().expect("the front was seen");
                let from = self.links[e].from;
                players[j].on_frame(from, &frame, Arrival::At(at.min(now))).expect("frames made by the same codec decode");
                if let Some(f) = self.links[e].pending.front() {
                    heap.push(Reverse((Time(f.0), e)));
                }
            }
        }
        self.heap = heap;
    }

    /// Each edge's figures, its busy time counted to the run's end.
    pub(super) fn finish(self, end: f64) -> Vec<EdgeChannel> {
        self.links
            .into_iter()
            .map(|mut l| EdgeChannel { from: l.from, to: l.to, spec: *l.model.spec(), stats: l.model.finish(end) })
            .collect()
    }
}
