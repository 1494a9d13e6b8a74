//! A link with a capacity and a delay, as a pure model of simulated time: a frame occupies the
//! line for its bits over the capacity, queues behind the frames before it, and arrives `delay`
//! (plus seeded jitter) after it left the line, never before the frame ahead of it (the stream
//! is TCP's, in order).
//!
//! [`StreamModel`] feeds a channel the stream a link carries in steady state (data frame k at
//! time(k), with the tag that follows every `tag_every`-th frame), so the arrival of frame k is a
//! function of k and the scenario alone: the simulator and both ends of a lockstep link compute
//! the same f64 from it, which is what keeps lockstep over a channel bit-identical to `qnash sim`.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::rng::SplitMix64;
use super::sampling::Sampling;

/// One directed edge's channel, as the scenario's `[channel]` gives it (validated there).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelSpec {
    /// Bits per simulated second; every byte of the link's stream counts.
    pub capacity_bps: f64,
    /// One-way propagation, simulated seconds.
    pub delay: f64,
    /// Up to this much more delay per frame, uniform, from the channel's seed.
    pub jitter: f64,
    /// Bytes the channel holds not yet sent on the line (the frame on it included); beyond it
    /// the sender waits.
    pub buffer: u64,
}

impl ChannelSpec {
    /// Seconds the line is busy with `bytes`.
    pub fn transmit_s(&self, bytes: u64) -> f64 {
        bytes as f64 * 8.0 / self.capacity_bps
    }
}

/// When one frame crossed, in simulated seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transit {
    /// It was handed to the channel.
    pub sent: f64,
    /// It entered the channel's buffer (later than `sent` when the buffer was full).
    pub enter: f64,
    /// The line started on it.
    pub start: f64,
    /// Its last bit left the line.
    pub done: f64,
    /// It reached the far end: `done`, the delay and the jitter later, and never before the
    /// frame ahead of it.
    pub arrive: f64,
}

/// Queueing delays on a log scale (8 buckets an octave from 1 µs): bounded memory at any run
/// length (at most [`BUCKETS`], and only those a delay fell in: a few for most links, which
/// matters at a million edges), quantiles within 9%.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DelayHistogram {
    /// (bucket, count), by bucket; 0: under 1 µs; b: up to 2^(b/8) µs.
    counts: Vec<(u16, u64)>,
}

const BUCKETS_PER_OCTAVE: f64 = 8.0;
/// From 1 µs to 2^48 µs (nine years), and the zero bucket.
pub const BUCKETS: usize = 8 * 48 + 1;

impl DelayHistogram {
    /// One delay, in seconds (anything not finite or past nine years lands in the last bucket).
    pub fn record(&mut self, seconds: f64) {
        let us = seconds * 1e6;
        let b = if us <= 1.0 { 0 } else { ((us.log2() * BUCKETS_PER_OCTAVE).ceil() as usize).min(BUCKETS - 1) as u16 };
        match self.counts.binary_search_by_key(&b, |c| c.0) {
            Ok(i) => self.counts[i].1 += 1,
            Err(i) => self.counts.insert(i, (b, 1)),
        }
    }

    fn upper_s(b: u16) -> f64 {
        if b == 0 {
            0.0
        } else {
            2f64.powf(b as f64 / BUCKETS_PER_OCTAVE) * 1e-6
        }
    }

    /// The q-quantile's bucket's upper edge, seconds (None with no sample).
    pub fn quantile(&self, q: f64) -> Option<f64> {
        let total: u64 = self.counts.iter().map(|c| c.1).sum();
        if total == 0 {
            return None;
        }
        let rank = ((q * total as f64).ceil() as u64).clamp(1, total);
        let mut seen = 0;
        self.counts.iter().find_map(|&(b, c)| {
            seen += c;
            (seen >= rank).then(|| Self::upper_s(b))
        })
    }
}

/// What a channel measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ChannelStats {
    /// Data frames; `bytes` counts every byte (tags and controls too).
    pub frames: u64,
    /// Every byte handed to the channel.
    pub bytes: u64,
    /// Seconds the line was busy before `until` (see [`StreamModel::finish`]).
    pub busy_s: f64,
    /// A data frame's wait from sent to the line starting on it.
    pub queueing: DelayHistogram,
    /// The longest of those waits.
    pub max_queueing_s: f64,
    /// Frames that waited at the sender for room in the buffer, and the longest wait.
    pub sender_waits: u64,
    /// The longest wait at the sender.
    pub max_sender_wait_s: f64,
    /// Data frames that arrived after the tick following their own: they missed the sample
    /// they were meant for.
    pub frames_late: u64,
    /// The most frames sent and not yet arrived at any send.
    pub max_in_flight: u64,
    /// When the last frame arrived.
    pub last_arrival: f64,
}

/// A channel's state: when the line frees up, when the last frame arrived, what it measured.
#[derive(Debug, Clone)]
pub struct Channel {
    spec: ChannelSpec,
    rng: SplitMix64,
    busy_until: f64,
    last_arrive: f64,
    /// Arrivals after the latest send, for the count of frames in flight.
    flying: VecDeque<f64>,
    /// The line's current busy stretch; earlier ones are folded into `stats.busy_s`.
    stretch: Option<(f64, f64)>,
    stats: ChannelStats,
}

impl Channel {
    /// An idle channel; `seed` draws its jitter.
    pub fn new(spec: ChannelSpec, seed: u64) -> Self {
        Self {
            spec,
            rng: SplitMix64::new(seed),
            busy_until: 0.0,
            last_arrive: 0.0,
            flying: VecDeque::new(),
            stretch: None,
            stats: ChannelStats::default(),
        }
    }

    /// What it was built with.
    pub fn spec(&self) -> &ChannelSpec {
        &self.spec
    }

    /// `bytes` handed to the channel at `sent` (never earlier than the previous send). With
    /// `frame`, they are a data frame, late if it arrives after that time; without, control
    /// bytes (tags, states, the end), which count in bytes and busy time only.
    pub fn send(&mut self, sent: f64, bytes: u64, frame: Option<f64>) -> Transit {
        let s = &self.spec;
        let start = sent.max(self.busy_until);
        // The buffer holds what the line has not sent yet: the frame goes in once what is ahead
        // of it leaves room, the line draining at the capacity.
        let room = s.buffer.saturating_sub(bytes);
        let enter = sent.max(self.busy_until - s.transmit_s(room));
        let done = start + s.transmit_s(bytes);
        let jitter = if s.jitter > 0.0 { s.jitter * self.rng.next_f64() } else { 0.0 };
        let arrive = (done + s.delay + jitter).max(self.last_arrive);
        self.busy_until = done;
        self.last_arrive = arrive;
        self.busy(start, done);
        // Arrivals never go back, so the frames still in flight are the newest ones.
        while self.flying.front().is_some_and(|&a| a <= sent) {
            self.flying.pop_front();
        }
        self.flying.push_back(arrive);
        let st = &mut self.stats;
        st.max_in_flight = st.max_in_flight.max(self.flying.len() as u64);
        st.frames += u64::from(frame.is_some());
        st.bytes += bytes;
        // A frame's queueing: a tag waits for its own frame by design.
        if frame.is_some() {
            st.queueing.record(start - sent);
            st.max_queueing_s = st.max_queueing_s.max(start - sent);
        }
        if enter > sent {
            st.sender_waits += 1;
            st.max_sender_wait_s = st.max_sender_wait_s.max(enter - sent);
        }
        if frame.is_some_and(|d| arrive > d) {
            st.frames_late += 1;
        }
        st.last_arrival = arrive;
        Transit { sent, enter, start, done, arrive }
    }

    /// A busy line is one stretch; a stretch that ended before this one started is folded in.
    fn busy(&mut self, start: f64, done: f64) {
        match &mut self.stretch {
            Some(s) if start <= s.1 => s.1 = done,
            _ => {
                self.stats.busy_s += self.stretch.map_or(0.0, |(a, b)| b - a);
                self.stretch = Some((start, done));
            }
        }
    }

    /// What it measured, the line's busy time counted up to `until` (the run's end: every
    /// earlier stretch ended before a frame sent within the run).
    pub fn stats_until(&self, until: f64) -> ChannelStats {
        let mut st = self.stats.clone();
        st.busy_s += self.stretch.map_or(0.0, |(a, b)| b.min(until) - a.min(until));
        st
    }
}

/// What a link's stream puts on the line besides its data frames: after every `tag_every`-th
/// frame, a tag of `tag_bytes` (0: untagged).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Framing {
    /// Bytes of frame 0 and of every later frame.
    pub frame_bytes: [u64; 2],
    /// A tag after every this many frames (0: none).
    pub tag_every: u64,
    /// Bytes of a tag frame, its header included.
    pub tag_bytes: u64,
}

/// The steady stream of one link through its channel: data frame k at time(k), framed.
#[derive(Debug, Clone)]
pub struct StreamModel {
    channel: Channel,
    seed: u64,
    sampling: Sampling,
    framing: Framing,
    /// Arrivals of frames k0.. not yet asked past, oldest first: frames in flight at most.
    arrivals: VecDeque<f64>,
    k0: u64,
}

impl StreamModel {
    /// The stream of a run sampled so, framed so, through an idle channel.
    pub fn new(spec: ChannelSpec, seed: u64, sampling: Sampling, framing: Framing) -> Self {
        let channel = Channel::new(spec, seed);
        Self { channel, seed, sampling, framing, arrivals: VecDeque::new(), k0: 0 }
    }

    /// The bytes of data frame k, and of the tag that follows it (0: none).
    pub fn wire_bytes(&self, k: u64) -> (u64, u64) {
        let f = &self.framing;
        let tagged = f.tag_every > 0 && f.tag_bytes > 0 && (k + 1) % f.tag_every == 0;
        (f.frame_bytes[usize::from(k > 0)], if tagged { f.tag_bytes } else { 0 })
    }

    fn sent_up_to(&self) -> u64 {
        self.k0 + self.arrivals.len() as u64
    }

    /// Sends frames up to k (they are sent in order whether or not anyone asks for them); a
    /// frame is late where it arrives after the tick that follows its own.
    fn send_to(&mut self, k: u64) {
        while self.sent_up_to() <= k {
            let j = self.sent_up_to();
            let (sent, (data, tag)) = (self.sampling.time(j), self.wire_bytes(j));
            let t = self.channel.send(sent, data, Some(self.sampling.time(j + 1)));
            // The tag follows its frame on the line: the frame does not wait for it.
            if tag > 0 {
                self.channel.send(sent, tag, None);
            }
            self.arrivals.push_back(t.arrive);
        }
    }

    /// When data frame k arrives (never, past the run's last frame); a later ask sends the
    /// frames between. An ask below what was forgotten ([`StreamModel::forget_before`]: a
    /// stream set back to an older position) starts the model over from frame 0, which gives
    /// the same f64s and the same figures: they depend on the stream alone.
    pub fn arrival(&mut self, k: u64) -> f64 {
        if k >= self.sampling.ticks {
            return f64::INFINITY;
        }
        if k < self.k0 {
            *self = Self::new(self.channel.spec, self.seed, self.sampling, self.framing);
        }
        self.send_to(k);
        self.arrivals[(k - self.k0) as usize]
    }

    /// Positions below k will not be asked for again: their arrivals are dropped.
    pub fn forget_before(&mut self, k: u64) {
        while self.k0 < k && !self.arrivals.is_empty() {
            self.arrivals.pop_front();
            self.k0 += 1;
        }
    }

    /// The figures at the end of a run that ends at `until`: every frame of its ticks sent, busy
    /// time counted up to `until`.
    pub fn finish(&mut self, until: f64) -> ChannelStats {
        self.forget_before(u64::MAX);
        while self.sent_up_to() < self.sampling.ticks {
            self.send_to(self.sent_up_to());
            self.forget_before(u64::MAX);
        }
        self.channel.stats_until(until)
    }

    /// The channel's spec.
    pub fn spec(&self) -> &ChannelSpec {
        self.channel.spec()
    }
}

#[cfg(test)]
mod tests;
