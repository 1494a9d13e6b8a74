//! The control-plane and link-handshake messages (postcard), their length-prefixed framing, and
//! the HMAC-SHA256 challenge-response. Pure bytes in and out: no sockets here.

use hmac::{Hmac, Mac};
use serde::{de::DeserializeOwned, Deserialize, Serialize};
use sha2::Sha256;
use thiserror::Error;

use std::time::Duration;

use crate::core::id::PlayerId;
use crate::player::{PlayerStats, StreamState};

pub const PROTOCOL_VERSION: u32 = 1;
/// Largest control or handshake message accepted; anything longer is garbage or an attack.
pub const MAX_MESSAGE: usize = 16 << 20;
pub type Nonce = [u8; 32];
pub type Tag = [u8; 32];

#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum ProtoError {
    /// The one "ran out of bytes" error.
    #[error("message truncated: need {need} bytes, got {got}")]
    Short { need: usize, got: usize },
    #[error("message length {0} exceeds the {MAX_MESSAGE}-byte limit")]
    TooLong(usize),
    #[error("malformed message: {0}")]
    Malformed(String),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// Tick k is released when every player finished k-1; bit-exact with `qnash sim`.
    Lockstep,
    /// Ticks fall at wall-clock k T / time-scale.
    Realtime,
}

impl ClockMode {
    pub fn as_str(&self) -> &'static str {
        match self {
            Self::Lockstep => "lockstep",
            Self::Realtime => "realtime",
        }
    }
}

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
    },
    Welcome(Box<Welcome>),
    Refused {
        reason: String,
    },
    Tick {
        k: u64,
    },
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
    /// Report your own x_hat and your copy of player `of`'s, so `of` can be rebuilt.
    ShareState {
        of: PlayerId,
    },
    /// `peer` restarted and now listens at `addr`.
    PeerMoved {
        peer: PlayerId,
        addr: String,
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
}

/// A digest of one x_hat copy at a stream position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct CopyDigest {
    pub next_k: u64,
    pub digest: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Welcome {
    /// The coordinator's proof of the secret, over the player's nonce.
    pub mac: Tag,
    pub scenario: String,
    pub source: String,
    pub digest: String,
    pub peers: Vec<PeerInfo>,
    pub clock: ClockMode,
    pub time_scale: f64,
    pub telemetry_every: u64,
    pub history: u32,
    /// Present when this player restarts after a kill.
    pub recovery: Option<Recovery>,
    /// Real time: consecutive saturated messages before a full-precision refresh (0: never).
    pub refresh_after: u32,
}

/// Player -> coordinator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum ToCoordinator {
    Register {
        version: u32,
        id: PlayerId,
        listen: String,
        pid: u32,
        nonce: Nonce,
        mac: Tag,
    },
    Ready {
        peers: u32,
    },
    Sample(Box<Sample>),
    Done {
        k: u64,
    },
    Final(Box<FinalReport>),
    Failed {
        reason: String,
    },
    /// Reply to ShareState.
    StateShare {
        of: PlayerId,
        copy: StreamState,
        own: StreamState,
    },
}

/// Telemetry for tick k, taken right after the player sampled x(kT).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub id: PlayerId,
    pub k: u64,
    pub error: f64,
    /// x^i(kT), every `telemetry_every` ticks.
    pub state: Option<Vec<f64>>,
    pub saturations: u64,
    /// Cumulative frame bytes written per link, in neighbour order.
    pub wire_bytes: Vec<u64>,
    /// Real time only: how late this tick was processed, in microseconds, against the player's
    /// own schedule start + k T / scale (monotonic clock, so no cross-host clock sync is needed).
    pub lateness_us: Option<i64>,
    /// Audit: this player's own x_hat and its copy of each neighbour's, as digests.
    pub own: CopyDigest,
    pub copies: Vec<(PlayerId, CopyDigest)>,
    /// Cumulative handshake + replay + resync bytes per link, in neighbour order.
    pub overhead_bytes: Vec<u64>,
}

/// Per directed link i -> peer, from i's side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinkReport {
    pub peer: PlayerId,
    pub stats: LinkStats,
}

/// A link's counters, send side (i -> peer) and receive side (peer -> i).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkStats {
    pub frames_queued: u64,
    pub payload_bits: u64,
    pub steady_frames: u64,
    pub steady_payload_bits: u64,
    /// Frame bytes written the first time.
    pub wire_frame_bytes: u64,
    pub frames_replayed: u64,
    pub replay_bytes: u64,
    pub resyncs_sent: u64,
    pub resync_bytes: u64,
    pub handshake_bytes: u64,
    pub connections: u64,
    /// From the kernel's TCP_INFO, summed over this link's connections.
    pub tcp_bytes_sent: u64,
    pub tcp_segs_out: u64,
    /// Receive side of peer -> i.
    pub frames_received: u64,
    /// Frames a reconnect delivered again and the link read past (never applied).
    pub frames_received_twice: u64,
    pub frames_applied: u64,
    pub frames_duplicated: u64,
    pub frames_out_of_order: u64,
    pub resyncs_received: u64,
    /// Frames a resync made unnecessary (the receiver jumped past them).
    pub frames_skipped_by_resync: u64,
    pub late_frames: u64,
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
}

/// Link handshake, dialer (lower id) and acceptor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum LinkMsg {
    /// Dialer: who it is and the next k it expects from the acceptor.
    Hello {
        version: u32,
        digest: String,
        from: PlayerId,
        to: PlayerId,
        nonce: Nonce,
        resume: u64,
    },
    /// Acceptor: its proof over the dialer's nonce and the next k it expects from the dialer.
    Challenge {
        nonce: Nonce,
        mac: Tag,
        resume: u64,
    },
    /// Dialer: its proof over the acceptor's nonce, and a resync if the acceptor's gap is too old.
    Response {
        mac: Tag,
        resync: Option<Resync>,
    },
    Accept {
        resync: Option<Resync>,
    },
    Refused {
        reason: String,
    },
}

/// Full-precision restart of a decoder: the sender's stream state (position, x_hat, epoch).
pub type Resync = crate::player::StreamState;

/// Length-prefixed (u32 big-endian) postcard encoding.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let body = postcard::to_stdvec(msg).expect("protocol messages always serialise");
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&(body.len() as u32).to_be_bytes());
    out.extend_from_slice(&body);
    out
}

/// The body length a 4-byte prefix announces, checked against the limit.
pub fn body_len(prefix: [u8; 4]) -> Result<usize, ProtoError> {
    let len = u32::from_be_bytes(prefix) as usize;
    if len > MAX_MESSAGE {
        return Err(ProtoError::TooLong(len));
    }
    Ok(len)
}

/// Decodes one whole body (without its prefix); trailing bytes are an error.
pub fn decode<T: DeserializeOwned>(body: &[u8]) -> Result<T, ProtoError> {
    match postcard::take_from_bytes::<T>(body) {
        Ok((v, [])) => Ok(v),
        Ok((_, rest)) => Err(ProtoError::Malformed(format!("{} trailing bytes", rest.len()))),
        Err(postcard::Error::DeserializeUnexpectedEnd) => Err(ProtoError::Short { need: body.len() + 1, got: body.len() }),
        Err(e) => Err(ProtoError::Malformed(e.to_string())),
    }
}

/// Decodes a prefixed buffer holding exactly one message.
pub fn decode_prefixed<T: DeserializeOwned>(buf: &[u8]) -> Result<T, ProtoError> {
    if buf.len() < 4 {
        return Err(ProtoError::Short { need: 4, got: buf.len() });
    }
    let len = body_len(buf[..4].try_into().expect("4 bytes"))?;
    let body = &buf[4..];
    if body.len() < len {
        return Err(ProtoError::Short { need: 4 + len, got: buf.len() });
    }
    if body.len() > len {
        return Err(ProtoError::Malformed(format!("{} bytes after the message", body.len() - len)));
    }
    decode(body)
}

/// HMAC-SHA256 over a domain label and the fields, each length-prefixed so no two field lists collide.
pub fn mac(secret: &[u8], label: &str, fields: &[&[u8]]) -> Tag {
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(secret).expect("HMAC takes keys of any length");
    for f in std::iter::once(label.as_bytes()).chain(fields.iter().copied()) {
        m.update(&(f.len() as u32).to_be_bytes());
        m.update(f);
    }
    m.finalize().into_bytes().into()
}

/// Constant-time check of a tag.
pub fn verify(secret: &[u8], label: &str, fields: &[&[u8]], tag: &Tag) -> bool {
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(secret).expect("HMAC takes keys of any length");
    for f in std::iter::once(label.as_bytes()).chain(fields.iter().copied()) {
        m.update(&(f.len() as u32).to_be_bytes());
        m.update(f);
    }
    m.verify_slice(tag).is_ok()
}

/// The MAC fields binding a link handshake to its run and its two ends.
pub fn link_fields<'a>(nonce: &'a [u8], digest: &'a str, from: &'a [u8; 4], to: &'a [u8; 4]) -> [&'a [u8]; 4] {
    [nonce, digest.as_bytes(), from, to]
}

/// A player id as MAC input.
pub fn id_bytes(id: PlayerId) -> [u8; 4] {
    id.number().to_be_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn round_trip_and_prefix() {
        let (from, to) = (PlayerId::from_index(0), PlayerId::from_index(1));
        let m = LinkMsg::Hello { version: 1, digest: "ab".into(), from, to, nonce: [7; 32], resume: 9 };
        let buf = encode(&m);
        assert_eq!(decode_prefixed::<LinkMsg>(&buf).unwrap(), m);
        assert!(matches!(decode_prefixed::<LinkMsg>(&buf[..buf.len() - 1]), Err(ProtoError::Short { .. })));
        let mut long = buf.clone();
        long.push(0);
        assert!(matches!(decode_prefixed::<LinkMsg>(&long), Err(ProtoError::Malformed(_))));
        assert!(matches!(body_len([0xff; 4]), Err(ProtoError::TooLong(_))));
    }

    #[test]
    fn macs_bind_every_field() {
        let s = b"secret";
        let t = mac(s, "link", &[b"n", b"d"]);
        assert!(verify(s, "link", &[b"n", b"d"], &t));
        assert!(!verify(b"other", "link", &[b"n", b"d"], &t));
        assert!(!verify(s, "link", &[b"nd", b""], &t), "field boundaries are part of the MAC");
        assert!(!verify(s, "ctl", &[b"n", b"d"], &t));
    }

    proptest! {
        #[test]
        fn arbitrary_bytes_never_panic_the_decoders(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
            let _ = decode_prefixed::<LinkMsg>(&bytes);
            let _ = decode_prefixed::<ToPlayer>(&bytes);
            let _ = decode_prefixed::<ToCoordinator>(&bytes);
            let _ = decode::<LinkMsg>(&bytes);
        }
    }
}

/// A player's on-disk checkpoint, written after every tick with `--checkpoint`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub id: PlayerId,
    pub x: Vec<f64>,
    pub time: f64,
    pub own: StreamState,
}
