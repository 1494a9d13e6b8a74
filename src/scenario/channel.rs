//! The `[channel]` section: every directed edge's capacity, delay, jitter and buffer, with
//! per-edge overrides (`[[channel.edges]]`), checked against the run it must carry.

use serde::Deserialize;

use super::check::Ctx;
use super::{Mode, ScenarioError};
use crate::core::channel::ChannelSpec;
use crate::core::codec::Packer;
use crate::core::graph::Graph;
use crate::core::id::PlayerId;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawChannel {
    capacity_bps: f64,
    delay: Option<f64>,
    jitter: Option<f64>,
    buffer: Option<u64>,
    seed: Option<u64>,
    #[serde(default)]
    edges: Vec<RawEdgeChannel>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEdgeChannel {
    from: usize,
    to: usize,
    capacity_bps: Option<f64>,
    delay: Option<f64>,
    jitter: Option<f64>,
    buffer: Option<u64>,
}

/// Every directed edge's channel: one spec, and the edges that override it.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelPlan {
    /// `[channel]` itself: every edge no override names.
    pub default: ChannelSpec,
    /// (from, to) in id order, each once.
    pub overrides: Vec<((PlayerId, PlayerId), ChannelSpec)>,
    /// The jitter's seed; each edge draws from its own stream of it.
    pub seed: u64,
}

impl ChannelPlan {
    /// Edge (from, to)'s channel.
    pub fn spec(&self, from: PlayerId, to: PlayerId) -> ChannelSpec {
        self.overrides.binary_search_by_key(&(from, to), |o| o.0).map_or(self.default, |i| self.overrides[i].1)
    }

    /// Edge (from, to)'s jitter seed: the plan's, mixed with the edge, so no two edges share a
    /// stream.
    pub fn edge_seed(&self, from: PlayerId, to: PlayerId) -> u64 {
        let mut r = crate::core::rng::SplitMix64::new(self.seed ^ ((from.index() as u64) << 32 | to.index() as u64));
        r.next_u64()
    }
}

/// The bytes of frame 0 and of a later frame, as the run's codec makes them.
pub(super) fn frame_bytes(mode: Mode, n: usize, levels: u32, initial_levels: u32) -> [u64; 2] {
    match mode {
        Mode::SampledF64 => [8 * n as u64; 2],
        _ => [Packer::new(n, initial_levels).frame_len() as u64, Packer::new(n, levels).frame_len() as u64],
    }
}

/// What a channel is checked against.
pub(super) struct Carried<'a> {
    pub(super) graph: &'a Graph,
    pub(super) mode: Mode,
    pub(super) frames: [u64; 2],
    pub(super) period: f64,
    pub(super) duration: f64,
    pub(super) faults: bool,
}

/// Bytes of a tag frame beyond its header (the size of a frame, and a byte): the longest tag.
const TAG_SLACK: u64 = 33;

/// The least buffer: a whole frame and the tag that may follow it.
fn least_buffer(largest: u64) -> u64 {
    2 * largest + TAG_SLACK
}

pub(super) fn validate(raw: RawChannel, run: &Carried, cx: &Ctx) -> Result<ChannelPlan, ScenarioError> {
    if run.mode == Mode::Continuous {
        return Err(cx.err("channel", "run.mode = \"continuous\" sends no frames: a channel has nothing to carry"));
    }
    if run.faults {
        return Err(cx.err("channel", "[[faults]] over a channel are not supported yet: give one or the other"));
    }
    let largest = run.frames[0].max(run.frames[1]);
    let base =
        RawEdgeChannel { from: 0, to: 0, capacity_bps: Some(raw.capacity_bps), delay: raw.delay, jitter: raw.jitter, buffer: raw.buffer };
    let default = spec(&base, None, largest, run, cx, "channel")?;
    let mut overrides = Vec::with_capacity(raw.edges.len());
    for (i, e) in raw.edges.iter().enumerate() {
        let key = format!("channel.edges[{i}]");
        let (from, to) = edge(e, run.graph, cx, &key)?;
        overrides.push(((from, to), spec(e, Some(&default), largest, run, cx, &key)?));
    }
    overrides.sort_by_key(|o| o.0);
    if let Some(w) = overrides.windows(2).find(|w| w[0].0 == w[1].0) {
        let ((f, t), _) = w[0];
        return Err(cx.err("channel.edges", format!("edge {f} -> {t} is given twice")));
    }
    let plan = ChannelPlan { default, overrides, seed: raw.seed.unwrap_or(0) };
    check_backlog(&plan, run, cx)?;
    Ok(plan)
}

fn edge(e: &RawEdgeChannel, graph: &Graph, cx: &Ctx, key: &str) -> Result<(PlayerId, PlayerId), ScenarioError> {
    let big_n = graph.players();
    if e.from == 0 || e.to == 0 || e.from > big_n || e.to > big_n {
        return Err(cx.err(key, format!("edge {} -> {}: player ids run from 1 to {big_n}", e.from, e.to)));
    }
    let (i, j) = (e.from - 1, e.to - 1);
    if !graph.neighbors(i).iter().any(|&(n, _)| n == j) {
        return Err(cx.err(key, format!("{} -> {} is not an edge of the graph", e.from, e.to)));
    }
    Ok((PlayerId::from_index(i), PlayerId::from_index(j)))
}

/// One edge's spec (`base` fills what an override leaves out), checked.
fn spec(
    e: &RawEdgeChannel,
    base: Option<&ChannelSpec>,
    largest: u64,
    run: &Carried,
    cx: &Ctx,
    key: &str,
) -> Result<ChannelSpec, ScenarioError> {
    let k = |leaf: &str| format!("{key}.{leaf}");
    let capacity_bps = e.capacity_bps.or(base.map(|b| b.capacity_bps)).expect("the section's capacity is required");
    if !capacity_bps.is_finite() || capacity_bps <= 0.0 {
        return Err(cx.err(&k("capacity_bps"), format!("must be a positive number of bits per second, got {capacity_bps}")));
    }
    let seconds = |leaf: &str, v: Option<f64>, dflt: f64| -> Result<f64, ScenarioError> {
        let v = v.unwrap_or(dflt);
        if !v.is_finite() || v < 0.0 {
            return Err(cx.err(&k(leaf), format!("must be a finite number of seconds, 0 or more, got {v}")));
        }
        if v > run.duration {
            return Err(cx.err(&k(leaf), format!("{v} s is longer than the run ({} s)", run.duration)));
        }
        Ok(v)
    };
    let delay = seconds("delay", e.delay, base.map_or(0.0, |b| b.delay))?;
    let jitter = seconds("jitter", e.jitter, base.map_or(0.0, |b| b.jitter))?;
    let buffer = e.buffer.or(base.map(|b| b.buffer)).unwrap_or(4 * least_buffer(largest));
    if buffer < least_buffer(largest) || buffer > 1 << 30 {
        let msg =
            format!("{buffer} bytes: the buffer must hold a whole frame and its tag ({} bytes) and at most 1 GiB", least_buffer(largest));
        return Err(cx.err(&k("buffer"), msg));
    }
    let s = ChannelSpec { capacity_bps, delay, jitter, buffer };
    let transmit = s.transmit_s(run.frames[0]);
    if transmit + delay >= run.duration {
        let msg = format!(
            "the first frame ({} bytes) takes {:.4e} s to cross at {capacity_bps} bit/s with a {delay} s delay, not within the run ({} s)",
            run.frames[0],
            transmit + delay,
            run.duration
        );
        return Err(cx.err(&k(if delay > transmit { "delay" } else { "capacity_bps" }), msg));
    }
    Ok(s)
}

/// The most bytes all links together may hold in flight: a receiver (lockstep) or a sender (real
/// time) keeps each frame, with about 64 bytes of bookkeeping, until it arrives.
pub const MAX_IN_FLIGHT_BYTES: f64 = (1u64 << 30) as f64;
const FRAME_BOOKKEEPING: u64 = 64;

/// A link slower than its stream falls behind for the whole run, and every frame sent and not
/// yet arrived is held: refused where all links together would hold more than
/// [`MAX_IN_FLIGHT_BYTES`], naming the slowest link's capacity and what would keep up.
fn check_backlog(plan: &ChannelPlan, run: &Carried, cx: &Ctx) -> Result<(), ScenarioError> {
    // A frame and its share of the tags, which in the worst case come with every eighth frame.
    let on_line = run.frames[1] + (run.frames[1] + TAG_SLACK) / 8;
    let estimate = |s: &ChannelSpec| {
        let behind = (s.transmit_s(on_line) - run.period).max(0.0) * run.duration / run.period;
        let frames = (1.0 + (behind + s.transmit_s(on_line) + s.delay + s.jitter) / run.period).min(run.duration / run.period);
        (behind, frames * (run.frames[1] + FRAME_BOOKKEEPING) as f64)
    };
    let edges = (0..run.graph.players()).map(|i| run.graph.degree(i)).sum::<usize>();
    let plain = edges.saturating_sub(plan.overrides.len()) as f64;
    let total = plain * estimate(&plan.default).1 + plan.overrides.iter().map(|o| estimate(&o.1).1).sum::<f64>();
    if total <= MAX_IN_FLIGHT_BYTES {
        return Ok(());
    }
    let (key, slowest) = std::iter::once(("channel.capacity_bps".to_string(), plan.default))
        .chain(plan.overrides.iter().map(|o| (format!("channel.edges ({} -> {})", o.0 .0, o.0 .1), o.1)))
        .min_by(|a, b| a.1.capacity_bps.total_cmp(&b.1.capacity_bps))
        .expect("the default is there");
    let keeps_up = on_line as f64 * 8.0 / run.period;
    let msg = format!(
        "at {} bit/s a link falls {:.3e} s behind over the run; its {edges} links would hold about {total:.3e} bytes of frames in flight at once, more than the limit of 1 GiB: about {keeps_up:.0} bit/s keeps up with the stream",
        slowest.capacity_bps,
        estimate(&slowest).0
    );
    Err(cx.err(&key, msg))
}

#[cfg(test)]
mod tests;
