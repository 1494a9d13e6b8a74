//! Keeping copies of x_hat in agreement through faults: full-precision resyncs, the refresh
//! (zoom-out) after sustained saturation, rebuilding a restarted player from its neighbours, and
//! the digests the audit compares.

use serde::{Deserialize, Serialize};

use super::{Arrival, LinkCodec, OwnCopy, PeerCopy, Player, PlayerError};
use crate::core::id::PlayerId;
use crate::core::quantizer::{Decoder, Encoder, Epoch};

/// One stream's decoder state, exactly: position, x_hat and zoom-in epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StreamState {
    /// The stream position of the next frame.
    pub next_k: u64,
    /// The decoded estimate x_hat at that position, length n.
    pub xhat: Vec<f64>,
    /// Where the zoom-in scale s(k) restarted ((0, 0) for raw f64 streams).
    pub epoch: Epoch,
}

/// What a restarted player rebuilds itself from: its own stream as its neighbours decoded it,
/// and each neighbour's own stream.
#[derive(Debug, Clone)]
pub struct Rebuild {
    /// This player's own stream, as its neighbours decoded it.
    pub own: StreamState,
    /// x^i from an on-disk checkpoint at the same stream position, when one was kept; without
    /// it x^i := the decoded x_hat^i.
    pub checkpoint: Option<Vec<f64>>,
    /// (neighbour, its stream).
    pub peers: Vec<(PlayerId, StreamState)>,
    /// The tick the rebuilt player runs next.
    pub next_tick: u64,
    /// Simulated time in seconds its x is taken to stand at.
    pub time: f64,
    /// The own stream was lost everywhere and starts again: x^i keeps its initial estimate.
    pub reinit: bool,
}

/// A 64-bit digest of a stream state: its position, epoch and every f64's bits, each word
/// folded in by xor and a multiply by an odd constant (a bijection, so two states that differ
/// in one word always differ in the digest), then mixed. The audit needs to see accidental
/// divergence cheaply at every position; it is not a MAC (the links' tags are).
pub fn state_digest(next_k: u64, epoch: &Epoch, xhat: &[f64]) -> u64 {
    const P: u64 = 0x0000_0100_0000_01b3; // the 64-bit FNV prime
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let words = [next_k, epoch.k0, epoch.scale.to_bits()].into_iter().chain(xhat.iter().map(|v| v.to_bits()));
    for w in words {
        h = (h ^ w).wrapping_mul(P);
    }
    // SplitMix64's finaliser: every input bit reaches every output bit.
    h = (h ^ (h >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    h = (h ^ (h >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    h ^ (h >> 31)
}

/// [`state_digest`] of a stream state.
pub fn xhat_digest(s: &StreamState) -> u64 {
    state_digest(s.next_k, &s.epoch, &s.xhat)
}

impl Player {
    fn origin(&self) -> Epoch {
        match &self.cfg.codec {
            LinkCodec::Quantized { schedule, .. } => schedule.origin(),
            LinkCodec::Float64 { .. } => Epoch { k0: 0, scale: 0.0 },
        }
    }

    /// The next k of this player's own stream.
    pub fn own_next_k(&self) -> u64 {
        match &self.own {
            OwnCopy::Quantized(e) => e.next_k(),
            OwnCopy::Float64(_) => self.stats.frames_sent + self.float_base,
        }
    }

    /// This player's own stream state, which every neighbour's decoder of it should equal.
    pub fn own_state(&self) -> StreamState {
        let epoch = match (&self.own, &self.cfg.codec) {
            (OwnCopy::Quantized(e), LinkCodec::Quantized { schedule, .. }) => e.epoch(schedule),
            _ => self.origin(),
        };
        StreamState { next_k: self.own_next_k(), xhat: self.own_xhat().to_vec(), epoch }
    }

    /// This player's copy of neighbour `j`'s stream; `None` if `j` is not a neighbour.
    pub fn peer_state(&self, j: PlayerId) -> Option<StreamState> {
        let p = &self.peers[self.peer_index(j)?];
        let epoch = match (p, &self.cfg.codec) {
            (PeerCopy::Quantized(d), LinkCodec::Quantized { schedule, .. }) => d.epoch(schedule),
            _ => self.origin(),
        };
        Some(StreamState { next_k: p.next_k(), xhat: p.xhat().to_vec(), epoch })
    }

    fn copy_from(&self, s: StreamState) -> PeerCopy {
        match self.cfg.codec {
            LinkCodec::Quantized { .. } => PeerCopy::Quantized(Decoder::resumed(s.xhat, s.next_k, s.epoch)),
            LinkCodec::Float64 { .. } => PeerCopy::Float64 { xhat: s.xhat, next_k: s.next_k },
        }
    }

    /// x_hat := x at full precision after sustained saturation, with the zoom-in restarted at a
    /// scale that covers the last tick's motion and the tracking error that was not followed.
    pub(super) fn refresh(&mut self) -> Option<StreamState> {
        let OwnCopy::Quantized(enc) = &mut self.own else { return None };
        let LinkCodec::Quantized { schedule, .. } = &self.cfg.codec else { return None };
        let inf = |a: &[f64], b: &[f64]| a.iter().zip(b).fold(0.0f64, |m, (u, v)| m.max((u - v).abs()));
        let lag = inf(&self.x, enc.xhat());
        let motion = if self.last_sample.len() == self.x.len() { inf(&self.x, &self.last_sample) } else { 0.0 };
        let now = schedule.scale_in(&enc.epoch(schedule), enc.next_k() + 1);
        let scale = now.max(2.0 * motion.max(lag) / (schedule.levels as f64 + 0.5));
        enc.refresh(&self.x, scale);
        self.sat_streak = 0;
        self.stats.refreshes += 1;
        Some(self.own_state())
    }

    /// Rebuilds a restarted player without a checkpoint: x^i := xhat^i as its neighbours decoded
    /// it (off by at most the quantization error), every decoder from the neighbour's own copy.
    pub fn rebuild(&mut self, r: Rebuild) -> Result<(), PlayerError> {
        let me = self.cfg.id;
        let n = self.x.len();
        for (j, s) in &r.peers {
            if s.xhat.len() != n {
                return Err(PlayerError::Resync { me, from: *j, got: s.xhat.len(), need: n });
            }
        }
        if r.own.xhat.len() != n {
            return Err(PlayerError::Resync { me, from: me, got: r.own.xhat.len(), need: n });
        }
        self.plausible(me, r.own.next_k)?;
        for (j, s) in &r.peers {
            self.plausible(*j, s.next_k)?;
        }
        self.x = match r.checkpoint {
            Some(x) if x.len() == n => x,
            // Before its first frame (a kill at tick 0) no copy has moved from the origin, and
            // x^i has not moved from its initial estimate, which this player still holds.
            _ if r.reinit || r.own.next_k == 0 => std::mem::take(&mut self.x),
            _ => r.own.xhat.clone(),
        };
        let own_next_k = r.own.next_k;
        self.own = match self.cfg.codec {
            LinkCodec::Quantized { .. } => OwnCopy::Quantized(Encoder::resumed(r.own.xhat, r.own.next_k, r.own.epoch)),
            LinkCodec::Float64 { .. } => OwnCopy::Float64(r.own.xhat),
        };
        for (j, s) in r.peers {
            let p = self.peer_index(j).ok_or(PlayerError::UnknownPeer { me, from: j })?;
            self.peers[p] = self.copy_from(s);
        }
        self.float_base = own_next_k.saturating_sub(self.stats.frames_sent);
        self.next_tick = r.next_tick;
        self.t = r.time;
        Ok(())
    }

    /// A stream position past any this run reaches comes from a broken or hostile peer.
    fn plausible(&self, from: PlayerId, k: u64) -> Result<(), PlayerError> {
        let max = self.cfg.sampling.max_position();
        if k > max {
            return Err(PlayerError::Position { me: self.cfg.id, from, k, max });
        }
        Ok(())
    }

    /// Whether it refreshes on saturation.
    pub fn refreshes(&self) -> bool {
        self.cfg.refresh_after.is_some()
    }

    /// Turns the zoom-out refresh on mid-run (a lockstep run after a stream was lost
    /// everywhere and started again far from where the others are: without it their encoders
    /// saturate and never catch up).
    pub fn enable_refresh(&mut self, after: u32) {
        if self.cfg.refresh_after.is_none() && after > 0 {
            self.cfg.refresh_after = Some(after);
            self.last_sample.clone_from(&self.x);
        }
    }

    /// Real time, after a restart: the clock moved on while this player was down. Jump to tick k
    /// without integrating the time it was not running; its stream keeps its own position.
    pub fn skip_to(&mut self, k: u64) {
        if k > self.next_tick {
            self.next_tick = k;
            self.t = self.t.max(self.cfg.sampling.time(k));
        }
    }

    /// Digest of this player's own stream: (next k, digest).
    pub fn own_digest(&self) -> (u64, u64) {
        let s = self.own_state();
        (s.next_k, xhat_digest(&s))
    }

    /// This player's copy of `j`'s stream: its position, and its digest computed only when
    /// `want(position)` says so (no state is cloned).
    pub fn peer_digest(&self, j: PlayerId, want: impl Fn(u64) -> bool) -> Option<(u64, Option<u64>)> {
        let p = &self.peers[self.peer_index(j)?];
        let k = p.next_k();
        if !want(k) {
            return Some((k, None));
        }
        let epoch = match (p, &self.cfg.codec) {
            (PeerCopy::Quantized(d), LinkCodec::Quantized { schedule, .. }) => d.epoch(schedule),
            _ => self.origin(),
        };
        Some((k, Some(state_digest(k, &epoch, p.xhat()))))
    }

    /// Digests of every neighbour copy: (neighbour, next k, digest).
    pub fn copy_digests(&self) -> Vec<(PlayerId, u64, u64)> {
        self.cfg.neighbors.iter().filter_map(|&(j, _)| self.peer_state(j).map(|s| (j, s.next_k, xhat_digest(&s)))).collect()
    }

    /// Test hook: nudges this player's copy of `j`'s x_hat, as a fault in memory would.
    #[cfg(test)]
    pub(crate) fn corrupt_copy(&mut self, j: PlayerId, by: f64) {
        let p = self.peer_index(j).expect("a neighbour");
        let mut s = self.peer_state(j).expect("a neighbour");
        s.xhat[0] += by;
        self.peers[p] = self.copy_from(s);
    }

    /// Restarts neighbour `from`'s decoder at full precision. In lockstep (`Arrival::Sampled`)
    /// it takes effect at the sampling instant of the frame before next_k.
    pub fn resync_peer(&mut self, from: PlayerId, s: StreamState, at: Arrival) -> Result<(), PlayerError> {
        let me = self.cfg.id;
        let p = self.peer_index(from).ok_or(PlayerError::UnknownPeer { me, from })?;
        if s.xhat.len() != self.x.len() {
            return Err(PlayerError::Resync { me, from, got: s.xhat.len(), need: self.x.len() });
        }
        self.plausible(from, s.next_k)?;
        let now = match at {
            Arrival::Sampled => self.cfg.sampling.time(s.next_k.saturating_sub(1)),
            Arrival::At(t) => t,
        };
        self.advance_to(now);
        self.peers[p] = self.copy_from(s);
        Ok(())
    }
}
