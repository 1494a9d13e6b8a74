//! The control plane: what the coordinator and a player say to each other.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{ClockMode, Nonce, Refusal, Tag};
use crate::core::id::PlayerId;
use crate::net::checkpoint::CheckpointOutcome;
use crate::net::settings;
use crate::net::wire::Control;
use crate::player::{PlayerStats, StreamState};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PeerInfo {
    pub id: PlayerId,
    pub addr: String,
}

/// Coordinator -> player.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ToPlayer {
    Challenge {
        version: u32,
        nonce: Nonce,
        /// The run's scenario digest (not secret: every link's Hello carries it too).
        digest: String,
    },
    Welcome(Box<Welcome>),
    Refused {
        code: Refusal,
    },
    /// Lockstep: ticks below `until` may run, each once the neighbours' frames of the tick before
    /// are in.
    Grant {
        until: u64,
    },
    /// Real time: the player's own clock. Tick `k` is due `due_in` after this message left the
    /// coordinator, each later one a wall period after the one before, up to `until` (the next
    /// fault's tick, a --max-lag hold, or the run's end), which waits for the next `Clock`. The
    /// player takes `due_in` from the message's arrival (no clock is shared). Sent when the
    /// clock starts, after a fault's tick, at a hold and its end, to a player welcomed while it
    /// runs, early in an epoch and then every `timeouts::WATCH` against drift: never once a
    /// tick. A --max-lag hold is sent once the coordinator sees the lag, so players may run past
    /// it by as long as the coordinator is late. Within one
    /// `epoch` the schedule does not move, so a player keeps the earliest anchor (the one that
    /// was delayed least on its way); the epoch changes where the coordinator moved it (a hold).
    Clock {
        k: u64,
        due_in: std::time::Duration,
        until: u64,
        epoch: u32,
    },
    /// The run is over after `ticks` ticks: drain the links, then send the final report.
    Finish {
        ticks: u64,
    },
    /// Close the link to `peer` now; the dialer reconnects and replays.
    ResetLink {
        peer: PlayerId,
    },
    /// The transport's fault layer, on the link to `peer`.
    LinkFault {
        peer: PlayerId,
        fault: LinkFault,
    },
    /// Report your state of `stream`'s stream (your own, or your copy of a neighbour's), so a
    /// restarted player can be rebuilt.
    ShareState {
        stream: PlayerId,
    },
    /// `peer` restarted and now listens at `addr`.
    PeerMoved {
        peer: PlayerId,
        addr: String,
    },
    /// `peer`'s copy of your stream diverged: send it your state at full precision.
    Repair {
        peer: PlayerId,
    },
    /// Your batches up to `through` are on the coordinator's disk: forget them.
    Ack {
        through: u64,
    },
    /// A continuing player is registered again: the coordinator holds its batches up to
    /// `have`; send the ones after it that you still hold.
    Resumed {
        have: u64,
    },
    /// From now on refresh at full precision after this many saturated messages in a row (a
    /// stream started again far from the others; lockstep has it off until then).
    RefreshAfter {
        after: u32,
    },
    /// Are you there? Answer with Alive.
    Probe {
        seq: u32,
    },
    /// The run ended early (the coordinator's reason): exit now, do not wait for it.
    Abort {
        reason: String,
    },
}

/// The transport's fault layer on one link; durations are wall time.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum LinkFault {
    /// Close the link and refuse it for `lasting`, then repair it.
    Cut { lasting: Duration },
    /// Hold every outgoing frame for `hold`, during `lasting`.
    Delay { hold: Duration, lasting: Duration },
}

/// A restarted player's state, gathered from its neighbours.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recovery {
    pub own: StreamState,
    /// (neighbour id, its own stream).
    pub peers: Vec<(PlayerId, StreamState)>,
    pub next_tick: u64,
    pub time: f64,
    /// Its own stream was lost everywhere and starts again: x^i stays at its initial estimate.
    pub reinit: bool,
    /// Its own stream was checked against a copy a neighbour held; false where it is the one
    /// its checkpoint offered and no copy was left to check it against (or every copy left was
    /// found tampered with).
    pub own_checked: bool,
    /// Neighbours' streams taken from a copy a tag proved only this far, and whether that
    /// copy's link was trusted (the rest of the copy, or a copy found tampered with, is no more
    /// proven for being handed on).
    pub peers_proven: Vec<(PlayerId, u64, bool)>,
}

/// How a run's links and telemetry are set up; the same for every player. The flags of
/// `qnash run` and `qnash coordinator` parse into it (inside [`crate::net::settings::RunSettings`]),
/// with [`RunParams::DEFAULT`] as their defaults.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, clap::Args)]
pub struct RunParams {
    /// lockstep: bit-exact and as fast as possible; realtime: ticks at k T / time-scale.
    #[arg(long, value_enum, default_value_t = RunParams::DEFAULT.clock)]
    pub clock: ClockMode,
    /// Real time runs this many times faster than simulated time.
    #[arg(long, default_value_t = RunParams::DEFAULT.time_scale, value_parser = settings::parse_time_scale)]
    pub time_scale: f64,
    /// Send each player's full state every M ticks, and keep every estimate in the trajectory
    /// file at those ticks (errors go every tick). auto (0 here): every tick for a short run, and
    /// so that the estimates take about 30 MB of the file for a long one.
    #[arg(long, default_value = "auto", value_parser = settings::parse_every)]
    pub telemetry_every: u64,
    /// Report copy digests for the audit at stream positions that are multiples of this.
    #[arg(long, default_value_t = RunParams::DEFAULT.audit_every)]
    pub audit_every: u64,
    /// Send telemetry after at most this many ticks.
    #[arg(long, default_value_t = RunParams::DEFAULT.batch)]
    pub batch: u64,
    /// Frames each link keeps for replay after a reconnect; older gaps are resynchronised.
    #[arg(long, default_value_t = RunParams::DEFAULT.history)]
    pub history: u32,
    /// Real time: refresh every decoder at full precision after this many consecutive saturated
    /// messages from a player (0: never). The zoom-in scale cannot recover from faults without it.
    #[arg(long, default_value_t = RunParams::DEFAULT.refresh_after)]
    pub refresh_after: u32,
    /// Stream integrity: bytes of truncated HMAC in each tag, or off (a trusted cluster).
    #[arg(long = "auth-tag", value_name = "BYTES", default_value_t = RunParams::DEFAULT.tag_bytes, value_parser = settings::parse_tag)]
    pub tag_bytes: u8,
    /// Stream positions between two tags (the detection delay in ticks).
    #[arg(long, default_value_t = RunParams::DEFAULT.tag_every, value_parser = clap::value_parser!(u32).range(1..))]
    pub tag_every: u32,
    /// The trajectory file's format: csv, parquet, or auto (csv up to 10^5 ticks).
    #[arg(long, value_enum, default_value_t = RunParams::DEFAULT.trajectory)]
    pub trajectory: crate::record::TrajectoryFormat,
}

impl RunParams {
    /// `qnash run`'s defaults, the one place they are written: the lockstep clock at time-scale
    /// 1, states as often as the trajectory file keeps them (auto) and a digest every 4 stream positions, in batches of 64 ticks,
    /// 256 items of replay history, a real-time refresh after 3 saturated messages, and a
    /// 4-byte tag every 64 positions (7 bytes every 64 x 24 bits: 3.6% of the paper's payload).
    pub const DEFAULT: RunParams = RunParams {
        clock: ClockMode::Lockstep,
        time_scale: 1.0,
        telemetry_every: 0,
        audit_every: 4,
        batch: 64,
        history: 256,
        refresh_after: 3,
        tag_bytes: 4,
        tag_every: 64,
        trajectory: crate::record::TrajectoryFormat::Auto,
    };

    /// The defaults for a clock at a time-scale.
    pub fn defaults(clock: ClockMode, time_scale: f64) -> Self {
        Self { clock, time_scale, ..Self::DEFAULT }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    pub scenario: String,
    pub source: String,
    pub digest: String,
    pub peers: Vec<PeerInfo>,
    pub params: RunParams,
    /// Present when this player restarts after a kill.
    pub recovery: Option<Recovery>,
    /// For a game kind of one's own: what the coordinator estimated and solved from the
    /// scenario, which every player would otherwise do again at a cost that grows as n^3.
    pub solved: Option<Solved>,
}

/// The coordinator's equilibrium and RK4 sub-steps of the scenario it welcomes a player to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Solved {
    pub ne: Vec<f64>,
    /// None for a scenario that resolves them only when asked (the exact step).
    pub substeps: Option<u32>,
}

/// What a player registers with: all of it is under the registration's MAC, and salts the
/// control connection's keys.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Registration {
    pub version: u32,
    pub id: PlayerId,
    pub listen: String,
    pub pid: u32,
    pub nonce: Nonce,
    /// Random per process: batches are numbered within it.
    pub incarnation: u64,
    /// A restarted player's own stream as its on-disk checkpoint holds it.
    pub checkpoint: Option<StreamState>,
    /// A running player re-registering with its state (its coordinator died, or its control
    /// connection dropped).
    pub continuing: Option<Continuing>,
}

/// Where a running player stands when it registers again.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Continuing {
    /// Ticks done (lockstep: with the neighbours' frames applied) below this.
    pub done: u64,
    /// The highest grant it holds (lockstep).
    pub grant: u64,
    /// Its own stream's next position.
    pub own_next_k: u64,
    /// Batches it sent that no coordinator acknowledged yet begin after this one.
    pub acked: u64,
}

/// Player -> coordinator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ToCoordinator {
    /// Authenticated by `mac` = HMAC(secret, challenge nonce, the encoded registration).
    Register {
        reg: Box<Registration>,
        mac: Tag,
    },
    Ready {
        peers: u32,
    },
    /// A restarted player, right after its Welcome: what became of its on-disk checkpoint (the
    /// coordinator cannot see the player's disk).
    Restarted {
        checkpoint: CheckpointOutcome,
    },
    Batch(Box<Batch>),
    Final(Box<FinalReport>),
    Failed {
        reason: String,
    },
    /// Reply to ShareState. Unproven: the holder's link from the stream's owner was found
    /// tampered with and its resync has not come, so the copy may hold forged frames.
    StateShare {
        stream: PlayerId,
        state: StreamState,
        proven: bool,
        /// The position up to which a tag proved the copy (its owner's own: all of it). Frames
        /// past it were forged in if bytes changed on the way since, which the owner, dead,
        /// can no longer tell.
        proven_to: u64,
    },
    /// This player set its copy of `owner` back to `from` (it had applied frames of the
    /// owner's dead process that its rebuilt stream does not have): its digests of that copy at
    /// `from` and after, sent before this, named a stream that no longer exists.
    CopyReset {
        owner: PlayerId,
        from: u64,
    },
    /// Reply to Probe: where this player is and what it waits for.
    Alive {
        seq: u32,
        /// Ticks run (and, in lockstep, neighbours' frames applied) below this.
        done: u64,
        /// Lockstep: the neighbours whose frame for the tick before the next is not in.
        waiting_on: Vec<PlayerId>,
    },
}

/// A digest of one x_hat copy at a stream position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CopyDigest {
    pub next_k: u64,
    pub digest: u64,
}

/// A digest of `owner`'s stream as the reporting player holds it at a position (its own stream
/// when `owner` is the reporter).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct PositionDigest {
    pub owner: PlayerId,
    pub at: CopyDigest,
}

/// Telemetry of one tick, taken right after the player sampled x(kT).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Row {
    pub k: u64,
    pub error: f64,
    /// x^i(kT), every `telemetry_every` ticks.
    pub state: Option<Vec<f64>>,
    pub saturations: u64,
    /// Data frame bytes handed to each link (they all carry the same frames) before this tick's.
    pub frame_bytes: u64,
    /// Real time only: how late this tick was processed against the player's own schedule, µs.
    pub lateness_us: Option<i64>,
    /// Real time only: this tick was due before the previous tick's work was done.
    pub overran: bool,
    /// Frames this player applied a tick or more late since its previous row: the link did not
    /// bring them before the tick after theirs (never in lockstep, whose grant waits for them).
    /// Counted on a link while its positions run with its sender's ticks (until its first state
    /// item or a restart), where a position says which tick a frame was due for.
    pub late_frames: u32,
}

/// Telemetry since the last batch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Batch {
    /// Numbered from 1 within the sender's process (its incarnation): a batch sent again after
    /// the coordinator restarted is recognised.
    pub seq: u64,
    /// Lockstep: every tick below `done` ran and every frame below it was applied. Real time:
    /// the ticks processed.
    pub done: u64,
    pub rows: Vec<Row>,
    pub digests: Vec<PositionDigest>,
    /// Cumulative handshake + replay + control bytes per link, in neighbour order.
    pub overhead_bytes: Vec<u64>,
}

/// Per directed link i -> peer, from i's side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkReport {
    pub peer: PlayerId,
    pub stats: LinkStats,
}

/// Bytes and counts of control frames, by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ControlCounts {
    pub refresh: u64,
    pub resync: u64,
    pub repair: u64,
    pub tag: u64,
    pub end: u64,
}

impl ControlCounts {
    pub fn total(&self) -> u64 {
        self.refresh + self.resync + self.repair + self.tag + self.end
    }

    /// The counter of one kind.
    pub fn of(&mut self, kind: Control) -> &mut u64 {
        match kind {
            Control::Refresh => &mut self.refresh,
            Control::Resync => &mut self.resync,
            Control::Repair => &mut self.repair,
            Control::Tag => &mut self.tag,
            Control::End => &mut self.end,
        }
    }
}

/// A link's counters, send side (i -> peer) and receive side (peer -> i).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkStats {
    pub frames_queued: u64,
    pub payload_bits: u64,
    pub steady_frames: u64,
    pub steady_payload_bits: u64,
    /// Data frame bytes written the first time.
    pub wire_frame_bytes: u64,
    pub frames_replayed: u64,
    /// Bytes of every item written again after a reconnect.
    pub replay_bytes: u64,
    /// Control frames sent, and their bytes, by kind (first sending).
    pub controls_sent: ControlCounts,
    pub control_bytes: ControlCounts,
    pub handshake_bytes: u64,
    pub connections: u64,
    /// From the kernel's TCP_INFO, summed over this link's connections.
    pub tcp_bytes_sent: u64,
    pub tcp_segs_out: u64,
    /// Receive side of peer -> i.
    pub frames_received: u64,
    pub frames_applied: u64,
    /// Stream states applied, by kind.
    pub states_applied: ControlCounts,
    pub frames_duplicated: u64,
    pub frames_out_of_order: u64,
    /// Stream positions a resync jumped past (their frames were superseded, not lost).
    pub superseded_by_resync: u64,
    /// The copy's stream position when this process started (0, or where a rebuild put it).
    pub start_position: u64,
    pub tags_verified: u64,
    /// Tags that did not verify: the stream was tampered with, and the link was dropped.
    pub tampered: u64,
    /// Frames applied this many ticks after their own tick: [0 or early, 1, 2, 3, 4-7, 8-15, 16+].
    pub lateness_ticks: [u64; 7],
    /// Lockstep over a channel: what the channel into this player measured.
    pub channel: Option<crate::core::channel::ChannelStats>,
    /// Real time over a channel: what this player's channel to the peer measured.
    pub send_channel: Option<crate::core::channel::ChannelStats>,
}

impl LinkStats {
    /// The one definition of a link's overhead: every byte it sent beyond its data frames' first
    /// sending (handshakes, replays after reconnects, control frames, tags included).
    pub fn overhead_bytes(&self) -> u64 {
        self.handshake_bytes + self.replay_bytes + self.control_bytes.total()
    }

    /// The part of [`Self::overhead_bytes`] that authenticates the stream (its tags), which
    /// the report counts apart from what faults and recovery cost.
    pub fn auth_bytes(&self) -> u64 {
        self.control_bytes.tag
    }

    /// [`Self::overhead_bytes`] without the tags.
    pub fn overhead_bytes_besides_auth(&self) -> u64 {
        self.overhead_bytes() - self.auth_bytes()
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FinalReport {
    pub id: PlayerId,
    pub state: Vec<f64>,
    pub error: f64,
    pub stats: PlayerStats,
    pub links: Vec<LinkReport>,
    pub peak_rss_kb: u64,
    pub bad_handshakes: u64,
    pub auth_failures: u64,
    pub decode_errors: u64,
    pub telemetry_bytes: u64,
    pub own: CopyDigest,
    pub copies: Vec<(PlayerId, CopyDigest)>,
    /// Real time: ticks that came before the previous tick's work was done.
    pub overruns: u64,
    /// Wall seconds between processing the first and the last tick.
    pub tick_span_s: f64,
    pub ticks_processed: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_links_overhead_is_everything_but_its_first_data_frames_and_auth_is_its_tags() {
        let control_bytes = ControlCounts { refresh: 2, resync: 3, repair: 5, tag: 7, end: 11 };
        let s = LinkStats { handshake_bytes: 100, replay_bytes: 40, wire_frame_bytes: 9999, control_bytes, ..Default::default() };
        assert_eq!(s.overhead_bytes(), 100 + 40 + 2 + 3 + 5 + 7 + 11);
        assert_eq!(s.auth_bytes(), 7);
        assert_eq!(s.overhead_bytes_besides_auth(), s.overhead_bytes() - 7);
    }
}
