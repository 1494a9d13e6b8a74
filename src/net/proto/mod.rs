//! The control-plane and link-handshake messages (postcard), their length-prefixed framing, and
//! authentication. Pure bytes in and out: no sockets here. `control` holds the coordinator's
//! messages, `link` the link handshake, `auth` the MACs and session keys.

pub mod auth;
mod control;
mod link;
mod seal;

pub use auth::{id_bytes, mac, verify, Tag};
pub use control::*;
pub use link::*;
pub use seal::{ControlKeys, Opener, Sealer};

use serde::{de::DeserializeOwned, Deserialize, Serialize};
use thiserror::Error;

use crate::player::StreamState;

/// 3: control messages after registration are sealed, and a registration is one MACed
/// [`Registration`]; refusals on the coordinator's port are codes ([`Refusal`]), not strings.
/// 4: the coordinator's Challenge names the run (its scenario digest, which the registration's
/// MAC covers), so a restarted player checks its checkpoint before it offers it; and a
/// restarted player reports what became of its checkpoint ([`ToCoordinator::Restarted`]).
/// 5: a telemetry row says whether its tick overran, so the pace can leave out what faults explain.
/// 6: a telemetry row counts the frames applied late since the previous one; a state share says
///    whether the copy is proven.
/// 7: the run's parameters name the trajectory file's format.
/// 8: a state share says how far a tag proved the copy.
/// 9: real time runs on each player's own clock (`ToPlayer::Clock`), not a message every tick.
/// 10: a player's final report carries what the channel into it measured.
/// 11: a Welcome to a game kind of one's own carries its equilibrium and sub-steps ([`Solved`]).
pub const PROTOCOL_VERSION: u32 = 11;
/// Largest message body of any kind; anything longer is garbage or an attack. What a reader
/// accepts at a given moment is usually far less: see [`caps`].
pub const MAX_MESSAGE: usize = 16 << 20;

/// The longest body a reader accepts, by what it expects next. The transport checks a length
/// prefix against it before it buffers a byte of the body, so a peer that has not
/// authenticated costs at most [`caps::HANDSHAKE`] bytes of buffer, whatever it announces.
pub mod caps {
    use super::MAX_MESSAGE;

    /// Everything before authentication: the link handshake (Hello with the scenario digest,
    /// Challenge, Response, Accept), the coordinator's Challenge, and refusals.
    pub const HANDSHAKE: usize = 4 << 10;

    /// A Register: a handshake message plus a restarted player's checkpoint of its stream,
    /// n values of x_hat (postcard: at most 48 bytes of position, length and epoch, then 8 per
    /// value).
    pub fn register(n: usize) -> usize {
        HANDSHAKE.saturating_add(64 + n.saturating_mul(8)).min(MAX_MESSAGE)
    }

    /// A Welcome (the scenario text, itself capped by the scenario loader, and a rejoin's
    /// streams) and the control messages of a registered connection (telemetry batches, final
    /// reports). Only a peer that proved the secret gets this far.
    pub const AUTHENTICATED: usize = MAX_MESSAGE;
}
pub type Nonce = [u8; 32];

#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum ProtoError {
    /// The one "ran out of bytes" error.
    #[error("message truncated: need {need} bytes, got {got}")]
    Short { need: usize, got: usize },
    #[error("message length {len} exceeds the {cap}-byte limit for what was expected")]
    TooLong { len: usize, cap: usize },
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("control message {0} failed authentication")]
    Unauthenticated(u64),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ClockMode {
    /// Ticks are granted in windows and a player computes tick k+1 once it holds its
    /// neighbours' frames of tick k: bit-exact with `qnash sim`.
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

/// Full-precision restart of a decoder: the sender's stream state (position, x_hat, epoch).
pub type Resync = StreamState;

/// Length-prefixed (u32 big-endian) postcard encoding.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let body = postcard::to_stdvec(msg).expect("protocol messages always serialise");
    let mut out = Vec::with_capacity(4 + body.len());
    out.extend_from_slice(&(body.len() as u32).to_be_bytes());
    out.extend_from_slice(&body);
    out
}

/// The body length a 4-byte prefix announces, checked against [`MAX_MESSAGE`].
pub fn body_len(prefix: [u8; 4]) -> Result<usize, ProtoError> {
    body_len_within(prefix, MAX_MESSAGE)
}

/// The body length a 4-byte prefix announces, checked against `cap` (one of [`caps`]).
pub fn body_len_within(prefix: [u8; 4], cap: usize) -> Result<usize, ProtoError> {
    let len = u32::from_be_bytes(prefix) as usize;
    if len > cap.min(MAX_MESSAGE) {
        return Err(ProtoError::TooLong { len, cap: cap.min(MAX_MESSAGE) });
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::id::PlayerId;
    use proptest::prelude::*;

    #[test]
    fn round_trip_and_prefix() {
        let (from, to) = (PlayerId::from_index(0), PlayerId::from_index(1));
        let m = LinkMsg::Hello { version: 1, digest: "ab".into(), from, to, nonce: [7; 32], resume: Resume::at(9, 9) };
        let buf = encode(&m);
        assert_eq!(decode_prefixed::<LinkMsg>(&buf).unwrap(), m);
        assert!(matches!(decode_prefixed::<LinkMsg>(&buf[..buf.len() - 1]), Err(ProtoError::Short { .. })));
        let mut long = buf.clone();
        long.push(0);
        assert!(matches!(decode_prefixed::<LinkMsg>(&long), Err(ProtoError::Malformed(_))));
        assert!(matches!(body_len([0xff; 4]), Err(ProtoError::TooLong { .. })));
        assert_eq!(body_len_within([0, 0, 0x10, 0x01], caps::HANDSHAKE), Err(ProtoError::TooLong { len: 4097, cap: caps::HANDSHAKE }));
        assert_eq!(body_len_within([0, 0, 0x10, 0x00], caps::HANDSHAKE), Ok(4096));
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
