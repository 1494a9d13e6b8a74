//! The channel figures of a run over a `[channel]`: per directed edge, how busy the line was,
//! how long frames queued, which came late, and whether the link could carry its stream.

use serde::Serialize;

use crate::core::id::PlayerId;
use crate::record::EdgeChannel;

/// A link counts as saturated from this utilisation on: its queue never empties for long.
pub const SATURATED: f64 = 0.95;

/// One directed edge's channel, as summary.json gives it (seconds are simulated).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ChannelEdge {
    pub from: PlayerId,
    pub to: PlayerId,
    pub capacity_bps: f64,
    pub delay_s: f64,
    pub jitter_s: f64,
    pub buffer_bytes: u64,
    pub frames: u64,
    /// Every byte the stream put on the line (data and tags), per second of the run.
    pub offered_bps: f64,
    /// The line's busy time over the run's duration.
    pub channel_utilisation: f64,
    /// Offered load above the capacity, or utilisation of at least [`SATURATED`].
    pub saturated: bool,
    /// From a frame's send to the line starting on it: p50 and p99 (upper edges of 9% buckets)
    /// and the exact max.
    pub queueing_p50_s: f64,
    pub queueing_p99_s: f64,
    pub queueing_max_s: f64,
    /// Data frames that arrived after the tick following their own.
    pub frames_late: u64,
    /// Frames that waited at the sender for room in the buffer, and the longest wait.
    pub sender_waits: u64,
    pub sender_wait_max_s: f64,
    pub max_in_flight: u64,
    /// How long after the run's end the last frame arrived (0: within the run).
    pub drain_s: f64,
}

impl ChannelEdge {
    pub fn of(c: &EdgeChannel, end: f64) -> Self {
        let (s, st) = (&c.spec, &c.stats);
        let offered_bps = st.bytes as f64 * 8.0 / end;
        let channel_utilisation = (st.busy_s / end).min(1.0);
        Self {
            from: c.from,
            to: c.to,
            capacity_bps: s.capacity_bps,
            delay_s: s.delay,
            jitter_s: s.jitter,
            buffer_bytes: s.buffer,
            frames: st.frames,
            offered_bps,
            channel_utilisation,
            saturated: offered_bps > s.capacity_bps || channel_utilisation >= SATURATED,
            // A bucket's upper edge can pass the largest value in it.
            queueing_p50_s: st.queueing.quantile(0.5).unwrap_or(0.0).min(st.max_queueing_s),
            queueing_p99_s: st.queueing.quantile(0.99).unwrap_or(0.0).min(st.max_queueing_s),
            queueing_max_s: st.max_queueing_s,
            frames_late: st.frames_late,
            sender_waits: st.sender_waits,
            sender_wait_max_s: st.max_sender_wait_s,
            max_in_flight: st.max_in_flight,
            drain_s: (st.last_arrival - end).max(0.0),
        }
    }
}

/// The most edges summary.json lists one by one (a complete graph of 1,000 players has about a
/// million); the totals below cover every edge.
pub const MAX_LISTED_EDGES: usize = 10_000;

/// Every edge's figures, and the few lines a person reads.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ChannelSummary {
    /// Each directed edge, up to [`MAX_LISTED_EDGES`] (else empty).
    pub edges: Vec<ChannelEdge>,
    pub links: usize,
    /// The least and the largest capacity over the links, bit/s.
    pub capacity_bps: [f64; 2],
    pub saturated_links: usize,
    pub frames_late: u64,
    pub max_utilisation: f64,
    pub max_queueing_s: f64,
    pub max_drain_s: f64,
}

impl ChannelSummary {
    /// None for a run without channels.
    pub fn of(channels: &[EdgeChannel], end: f64) -> Option<Self> {
        if channels.is_empty() {
            return None;
        }
        let mut edges: Vec<ChannelEdge> = channels.iter().map(|c| ChannelEdge::of(c, end)).collect();
        let max = |f: fn(&ChannelEdge) -> f64| edges.iter().map(f).fold(0.0, f64::max);
        let caps = edges.iter().map(|e| e.capacity_bps).fold([f64::INFINITY, 0.0f64], |[lo, hi], c| [lo.min(c), hi.max(c)]);
        let mut s = Self {
            links: edges.len(),
            capacity_bps: caps,
            saturated_links: edges.iter().filter(|e| e.saturated).count(),
            frames_late: edges.iter().map(|e| e.frames_late).sum(),
            max_utilisation: max(|e| e.channel_utilisation),
            max_queueing_s: max(|e| e.queueing_max_s),
            max_drain_s: max(|e| e.drain_s),
            edges: Vec::new(),
        };
        if edges.len() <= MAX_LISTED_EDGES {
            s.edges = std::mem::take(&mut edges);
        }
        Some(s)
    }

    pub fn human(&self) -> String {
        let [lo, hi] = self.capacity_bps;
        let cap = if lo == hi { format!("{lo} bit/s") } else { format!("{lo}-{hi} bit/s") };
        format!(
            "  channel {cap}: utilisation up to {:.3}, {} of {} links saturated, {} frames late, queueing up to {:.4} s, last arrival {:.4} s after the end\n",
            self.max_utilisation,
            self.saturated_links,
            self.links,
            self.frames_late,
            self.max_queueing_s,
            self.max_drain_s
        )
    }
}
