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

pub const PROTOCOL_VERSION: u32 = 2;
/// Largest control or handshake message accepted; anything longer is garbage or an attack.
pub const MAX_MESSAGE: usize = 16 << 20;
pub type Nonce = [u8; 32];

#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum ProtoError {
    /// The one "ran out of bytes" error.
    #[error("message truncated: need {need} bytes, got {got}")]
    Short { need: usize, got: usize },
    #[error("message length {0} exceeds the {MAX_MESSAGE}-byte limit")]
    TooLong(usize),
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

/// A player's on-disk checkpoint, written after every tick with `--checkpoint`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub id: crate::core::id::PlayerId,
    pub x: Vec<f64>,
    pub time: f64,
    pub own: StreamState,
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
        assert!(matches!(body_len([0xff; 4]), Err(ProtoError::TooLong(_))));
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
