//! The sans-IO player: inputs are a tick, a received frame and the time they happen at; outputs
//! are the frame to broadcast and plain counters. No sockets, no clock: the in-process simulator
//! and the networked player drive this same machine, which is why they agree bit for bit.

use std::sync::Arc;

use crate::core::codec::{decode_f64, encode_f64, Packer};
use crate::core::dynamics::{consensus_drive, HeldFlow, Rk4};
use crate::core::exact::{ExactError, ExactStep};
use crate::core::game::Game;
use crate::core::id::PlayerId;
use crate::core::quantizer::{Decoder, Encoder, Schedule};
use crate::core::sampling::Sampling;

mod error;
mod recovery;
pub use error::PlayerError;
pub use recovery::{state_digest, xhat_digest, Rebuild, StreamState};

/// How a player integrates its flow between samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stepping {
    /// The closed form of [`crate::core::exact`]: affine games.
    Exact,
    /// RK4 with this many sub-steps a period: any game.
    Rk4 {
        /// RK4 steps per sampling period T (0 counts as 1).
        substeps: usize,
    },
}

#[derive(Debug, Clone)]
enum Stepper {
    Exact(ExactStep),
    Rk4 { rk: Rk4, substeps: usize },
}

/// How a link's messages are formed.
// One per player, built once and never moved on a hot path: boxing would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum LinkCodec {
    /// The paper's scheme: differential, zoom-in, 2L+1 levels, mixed-radix packed.
    Quantized {
        /// The zoom-in scale s(k) and the levels L0 and L.
        schedule: Schedule,
        /// Packing of frame 0, in 2 L0 + 1 levels.
        first: Packer,
        /// Packing of every later frame, in 2L + 1 levels.
        rest: Packer,
    },
    /// Baseline: x(kT) as raw f64, 64 bits an element.
    Float64 {
        /// Elements per frame: the length of x.
        n: usize,
    },
}

impl LinkCodec {
    /// The paper's scheme for messages of `n` elements, with both packers built from `schedule`.
    pub fn quantized(schedule: Schedule, n: usize) -> Self {
        Self::Quantized { schedule, first: Packer::new(n, schedule.initial_levels), rest: Packer::new(n, schedule.levels) }
    }

    /// Bytes of frame k; fixed by the scenario, so the stream needs no header.
    pub fn frame_len(&self, k: u64) -> usize {
        match self {
            Self::Quantized { first, rest, .. } => if k == 0 { first } else { rest }.frame_len(),
            Self::Float64 { n } => 8 * n,
        }
    }

    /// Information bits of frame k, before padding to whole bytes.
    pub fn payload_bits(&self, k: u64) -> usize {
        match self {
            Self::Quantized { first, rest, .. } => if k == 0 { first } else { rest }.payload_bits(),
            Self::Float64 { n } => 64 * n,
        }
    }
}

/// Everything a player knows before the run starts.
#[derive(Debug, Clone)]
pub struct PlayerConfig {
    /// This player.
    pub id: PlayerId,
    /// The game; the player descends the gradient of its own cost in it.
    pub game: Arc<dyn Game>,
    /// Sorted (neighbour id, a_ij).
    pub neighbors: Vec<(PlayerId, f64)>,
    /// Consensus gain on sum_j a_ij (xhat^j - xhat^i).
    pub alpha: f64,
    /// Gradient gain on grad_i J_i(x^i).
    pub epsilon: f64,
    /// The sampling instants kT.
    pub sampling: Sampling,
    /// How x is integrated between samples.
    pub stepping: Stepping,
    /// How frames are formed, on this player's stream and every neighbour's.
    pub codec: LinkCodec,
    /// x*, for reporting the player's own error only.
    pub ne: Vec<f64>,
    /// Refresh x_hat := x at full precision after this many consecutive saturated messages.
    /// The zoom-in scale only shrinks, so a fault that pushes x away from x_hat by more than
    /// (L + 1/2) s(k) is never tracked again; the refresh is the zoom-out the scheme lacks. Real
    /// time only: in lockstep (and the simulator) faults hold the clock and cannot cause it, and
    /// the run must stay bit-exact.
    pub refresh_after: Option<u32>,
}

/// When a frame takes effect.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Arrival {
    /// At its own sampling instant kT (the zero-delay model: simulation and lockstep).
    Sampled,
    /// At this simulated time (real time: a late frame is applied when it arrives).
    At(f64),
}

/// A player's counters since it was built; a rebuild keeps them.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlayerStats {
    /// Frames broadcast, one a tick.
    pub frames_sent: u64,
    /// Their information bits, before byte padding (a broadcast counts once, not per neighbour).
    pub payload_bits_sent: u64,
    /// Elements that saturated the quantizer in them (|v| > L + 1/2).
    pub saturations: u64,
    /// Neighbours' frames decoded and applied.
    pub frames_applied: u64,
    /// Full-precision refreshes after sustained saturation.
    pub refreshes: u64,
}

#[derive(Debug, Clone)]
enum OwnCopy {
    Quantized(Encoder),
    Float64(Vec<f64>),
}

#[derive(Debug, Clone)]
enum PeerCopy {
    Quantized(Decoder),
    Float64 { xhat: Vec<f64>, next_k: u64 },
}

impl PeerCopy {
    fn next_k(&self) -> u64 {
        match self {
            Self::Quantized(d) => d.next_k(),
            Self::Float64 { next_k, .. } => *next_k,
        }
    }

    fn xhat(&self) -> &[f64] {
        match self {
            Self::Quantized(d) => d.xhat(),
            Self::Float64 { xhat, .. } => xhat,
        }
    }
}

/// One outgoing broadcast.
#[derive(Debug, Clone)]
pub struct Outgoing {
    /// The tick.
    pub k: u64,
    /// This frame's position in the player's stream; equal to the tick unless a restart in real
    /// time or a refresh moved the stream.
    pub stream_k: u64,
    /// The stream position after this frame (one more, or two after a refresh).
    pub next_stream_k: u64,
    /// The encoded frame, [`LinkCodec::frame_len`] of stream_k bytes.
    pub frame: Vec<u8>,
    /// Its information bits, before byte padding.
    pub payload_bits: usize,
    /// Elements that saturated the quantizer in it (|v| > L + 1/2); 0 for raw f64.
    pub saturations: u32,
    /// After this frame the encoder refreshed x_hat := x at full precision and zoomed out (see
    /// [`PlayerConfig::refresh_after`]); every neighbour's decoder must be resynchronised to it.
    pub refresh: Option<StreamState>,
    /// With a refresh: the stream state after the frame and before the refresh (the state at
    /// position stream_k + 1, which decoders pass through too).
    pub before_refresh: Option<StreamState>,
}

/// One player's state machine: x^i, its own encoder, a decoder per neighbour and its counters.
#[derive(Debug, Clone)]
pub struct Player {
    cfg: PlayerConfig,
    x: Vec<f64>,
    /// Simulated time x is integrated to.
    t: f64,
    next_tick: u64,
    own: OwnCopy,
    peers: Vec<PeerCopy>,
    stepper: Stepper,
    drive: Vec<f64>,
    /// A received frame's symbols, decoded here so that a frame allocates nothing.
    symbols: Vec<i32>,
    stats: PlayerStats,
    /// Float64 streams count frames; a rebuilt player starts from its neighbours' count.
    float_base: u64,
    sat_streak: u32,
    /// x at the previous tick, for the zoom-out scale of a refresh.
    last_sample: Vec<f64>,
}

impl Player {
    /// A player at x0; refused where the exact step cannot integrate its game.
    pub fn new(cfg: PlayerConfig, x0: Vec<f64>) -> Result<Self, PlayerError> {
        let n = x0.len();
        let stepper = Self::stepper(&cfg, cfg.stepping, n)?;
        let own = match cfg.codec {
            LinkCodec::Quantized { .. } => OwnCopy::Quantized(Encoder::new(n)),
            LinkCodec::Float64 { .. } => OwnCopy::Float64(vec![0.0; n]),
        };
        let peers = cfg
            .neighbors
            .iter()
            .map(|_| match cfg.codec {
                LinkCodec::Quantized { .. } => PeerCopy::Quantized(Decoder::new(n)),
                LinkCodec::Float64 { .. } => PeerCopy::Float64 { xhat: vec![0.0; n], next_k: 0 },
            })
            .collect();
        Ok(Self {
            stepper,
            drive: vec![0.0; n],
            symbols: Vec::new(),
            x: x0,
            t: 0.0,
            next_tick: 0,
            own,
            peers,
            cfg,
            stats: PlayerStats::default(),
            float_base: 0,
            sat_streak: 0,
            last_sample: Vec::new(),
        })
    }

    fn stepper(cfg: &PlayerConfig, stepping: Stepping, n: usize) -> Result<Stepper, PlayerError> {
        let me = cfg.id;
        match stepping {
            Stepping::Rk4 { substeps } => Ok(Stepper::Rk4 { rk: Rk4::new(n), substeps: substeps.max(1) }),
            Stepping::Exact => {
                let game = cfg.game.as_ref();
                let affine = game
                    .as_affine()
                    .ok_or_else(|| PlayerError::Stepping { me, source: ExactError::NotAffine { game: game.name().to_string() } })?;
                let i = me.index();
                let step = ExactStep::new(affine, i, game.offset(i), game.blocks()[i], cfg.epsilon)
                    .map_err(|source| PlayerError::Stepping { me, source })?;
                Ok(Stepper::Exact(step))
            }
        }
    }

    /// This player's id.
    pub fn id(&self) -> PlayerId {
        self.cfg.id
    }

    /// Its configuration (`refresh_after` as [`Player::enable_refresh`] may have set it).
    pub fn config(&self) -> &PlayerConfig {
        &self.cfg
    }

    /// x^i, this player's estimate of every player's action, at [`Player::time`].
    pub fn state(&self) -> &[f64] {
        &self.x
    }

    /// Simulated time x is integrated to.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// Only for the step check: where this player's state would be `dt` from now under
    /// `stepping`, with what it has received held. Steps a copy of the state alone: a clone of
    /// the player would copy every decoder too, most of the check's cost at 100 players.
    pub fn probe(&self, stepping: Stepping, dt: f64) -> Result<Vec<f64>, PlayerError> {
        let n = self.x.len();
        let mut stepper = if stepping == self.cfg.stepping { self.stepper.clone() } else { Self::stepper(&self.cfg, stepping, n)? };
        let mut drive = vec![0.0; n];
        let mut x = self.x.clone();
        self.drive_into(&mut drive);
        flow(&mut stepper, &self.cfg, &drive, &mut x, dt);
        Ok(x)
    }

    /// Its counters so far.
    pub fn stats(&self) -> &PlayerStats {
        &self.stats
    }

    /// The tick [`Player::on_tick`] runs next.
    pub fn next_tick(&self) -> u64 {
        self.next_tick
    }

    /// |x^i - x*|.
    pub fn error(&self) -> f64 {
        self.x.iter().zip(&self.cfg.ne).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt()
    }

    /// This player's own decoded estimate xhat^i, identical to every neighbour's copy of it.
    pub fn own_xhat(&self) -> &[f64] {
        match &self.own {
            OwnCopy::Quantized(e) => e.xhat(),
            OwnCopy::Float64(v) => v,
        }
    }

    /// The next k expected from neighbour `j` (the resume point of that link).
    pub fn peer_next_k(&self, j: PlayerId) -> Option<u64> {
        self.peer_index(j).map(|p| self.peers[p].next_k())
    }

    fn peer_index(&self, j: PlayerId) -> Option<usize> {
        self.cfg.neighbors.iter().position(|&(id, _)| id == j)
    }

    /// Tick t can run: it is the next one, and every neighbour's frame t-1 was applied.
    pub fn ready_for(&self, t: u64) -> bool {
        self.next_tick == t && (t == 0 || self.peers.iter().all(|p| p.next_k() >= t))
    }

    /// Tick k is complete once frame k went out and every neighbour's frame k was applied.
    pub fn tick_complete(&self, k: u64) -> bool {
        self.next_tick > k && self.peers.iter().all(|p| p.next_k() > k)
    }

    /// Integrates x from its current time to `now` with the current decoded estimates. A neighbour
    /// not yet heard from (real time only) contributes nothing rather than a zero estimate.
    pub fn advance_to(&mut self, now: f64) {
        let dt = now - self.t;
        if dt <= 0.0 {
            return;
        }
        let mut drive = std::mem::take(&mut self.drive);
        self.drive_into(&mut drive);
        flow(&mut self.stepper, &self.cfg, &drive, &mut self.x, dt);
        self.drive = drive;
        self.t = now;
    }

    /// The consensus drive of what this player holds: constant until its next frame.
    fn drive_into(&self, drive: &mut [f64]) {
        let own = match &self.own {
            OwnCopy::Quantized(e) => e.xhat(),
            OwnCopy::Float64(v) => v.as_slice(),
        };
        let heard = self.cfg.neighbors.iter().zip(&self.peers).filter(|(_, p)| p.next_k() > 0);
        consensus_drive(self.cfg.alpha, own, heard.map(|(&(_, w), p)| (w, p.xhat())), drive);
    }

    /// Samples x(kT), encodes frame k and returns it for broadcast to every neighbour.
    pub fn on_tick(&mut self, k: u64, now: f64) -> Result<Outgoing, PlayerError> {
        if k != self.next_tick {
            return Err(PlayerError::TickOrder { me: self.cfg.id, expected: self.next_tick, got: k });
        }
        self.advance_to(now);
        let stream_k = self.own_next_k();
        let (frame, saturations) = match (&mut self.own, &self.cfg.codec) {
            (OwnCopy::Quantized(enc), LinkCodec::Quantized { schedule, first, rest }) => {
                let e = enc.encode(&self.x, schedule);
                (if e.k == 0 { first } else { rest }.encode(&e.symbols), e.saturations)
            }
            (OwnCopy::Float64(v), LinkCodec::Float64 { .. }) => {
                v.copy_from_slice(&self.x);
                (encode_f64(&self.x), 0)
            }
            _ => unreachable!("own copy and codec are built together"),
        };
        self.sat_streak = if saturations > 0 { self.sat_streak + 1 } else { 0 };
        let (refresh, before_refresh) = match self.cfg.refresh_after {
            Some(r) if r > 0 && self.sat_streak >= r => {
                let before = self.own_state();
                match self.refresh() {
                    Some(after) => (Some(after), Some(before)),
                    None => (None, None),
                }
            }
            _ => (None, None),
        };
        if self.cfg.refresh_after.is_some() {
            self.last_sample.clone_from(&self.x);
        }
        let payload_bits = self.cfg.codec.payload_bits(stream_k);
        self.next_tick += 1;
        self.stats.frames_sent += 1;
        self.stats.payload_bits_sent += payload_bits as u64;
        self.stats.saturations += saturations as u64;
        Ok(Outgoing { k, stream_k, next_stream_k: self.own_next_k(), frame, payload_bits, saturations, refresh, before_refresh })
    }

    /// Applies the next frame of neighbour `from`'s stream; returns its k.
    pub fn on_frame(&mut self, from: PlayerId, frame: &[u8], at: Arrival) -> Result<u64, PlayerError> {
        let me = self.cfg.id;
        let p = self.peer_index(from).ok_or(PlayerError::UnknownPeer { me, from })?;
        let k = self.peers[p].next_k();
        // Decode before touching any state, so a bad frame changes nothing.
        let decode = |e| PlayerError::Decode { me, from, k, source: e };
        let values = match &self.cfg.codec {
            LinkCodec::Quantized { first, rest, .. } => {
                self.symbols.resize(self.x.len(), 0);
                if k == 0 { first } else { rest }.decode_into(frame, &mut self.symbols).map_err(decode)?;
                None
            }
            LinkCodec::Float64 { n } => Some(decode_f64(frame, *n).map_err(decode)?),
        };
        let now = match at {
            Arrival::Sampled => self.cfg.sampling.time(k),
            Arrival::At(t) => t,
        };
        self.advance_to(now);
        match (&mut self.peers[p], values, &self.cfg.codec) {
            (PeerCopy::Quantized(d), None, LinkCodec::Quantized { schedule, .. }) => {
                d.apply(&self.symbols, schedule);
            }
            (PeerCopy::Float64 { xhat, next_k }, Some(v), _) => {
                *xhat = v;
                *next_k += 1;
            }
            _ => unreachable!("peer copy and codec are built together"),
        }
        self.stats.frames_applied += 1;
        Ok(k)
    }
}

/// x moved `dt` along the player's flow under a constant drive.
fn flow(stepper: &mut Stepper, cfg: &PlayerConfig, drive: &[f64], x: &mut [f64], dt: f64) {
    let game = cfg.game.as_ref();
    match stepper {
        Stepper::Rk4 { rk, substeps } => {
            let h = cfg.sampling.period / *substeps as f64;
            let ratio = dt / h;
            let steps = if (ratio - ratio.round()).abs() < 1e-6 { ratio.round() } else { ratio.ceil() }.max(1.0) as usize;
            let flow = HeldFlow { game, player: cfg.id.index(), epsilon: cfg.epsilon, drive };
            rk.player(&flow, x, dt, steps);
        }
        Stepper::Exact(step) => {
            let affine = game.as_affine().expect("Player::new built the exact step from this game's affine form");
            step.step(affine, drive, x, dt);
        }
    }
}
