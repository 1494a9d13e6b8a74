//! The bytes of a checkpoint file, pure. A fixed layout (big-endian), so a reader checks the
//! file's length against the dimension its header states before it reads a value, then the
//! checksum, and only then what the content says:
//!
//! | bytes | field |
//! |---|---|
//! | 4 | magic `QNCK` |
//! | 4 | format version ([`VERSION`]) |
//! | 4 | n, the player's dimension |
//! | 4 | the player's id |
//! | 1 + d | the run's scenario digest, its length first |
//! | 8 | time (f64) |
//! | 8 + 8 + 8 | its own stream: position, epoch start, epoch scale (f64) |
//! | 8 n + 8 n | x^i, then x_hat^i |
//! | 32 | SHA-256 of everything before it |

use sha2::{Digest, Sha256};

use super::{Checkpoint, CheckpointError};
use crate::core::id::PlayerId;
use crate::core::quantizer::Epoch;
use crate::player::StreamState;

/// 1: the first format with a version (the files before it were bare postcard, and are refused
/// as not checkpoints).
pub const VERSION: u32 = 1;
const MAGIC: &[u8; 4] = b"QNCK";
/// Magic, version, dimension, id and the digest's length.
const HEADER: usize = 17;
/// Time, stream position and epoch.
const SCALARS: usize = 32;
const CHECKSUM: usize = 32;
/// The largest file of a scenario qnash accepts (n at most `MAX_DIM`, a digest of at most 255
/// bytes): anything longer is refused before it is read whole.
pub const MAX_FILE: usize = HEADER + 255 + SCALARS + 16 * crate::scenario::limits::MAX_DIM + CHECKSUM;

/// The file's bytes for `c`, written by the run whose scenario digest is `digest` (64 hex
/// characters; a longer one is cut at 255 bytes, and then matches no run).
pub fn encode(c: &Checkpoint, digest: &str) -> Vec<u8> {
    let digest = &digest.as_bytes()[..digest.len().min(255)];
    let mut out = Vec::with_capacity(HEADER + digest.len() + SCALARS + 16 * c.x.len() + CHECKSUM);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_be_bytes());
    out.extend_from_slice(&(c.x.len() as u32).to_be_bytes());
    out.extend_from_slice(&c.id.number().to_be_bytes());
    out.push(digest.len() as u8);
    out.extend_from_slice(digest);
    let words = [c.time.to_bits(), c.own.next_k, c.own.epoch.k0, c.own.epoch.scale.to_bits()];
    let values = c.x.iter().chain(&c.own.xhat).map(|v| v.to_bits());
    for w in words.into_iter().chain(values) {
        out.extend_from_slice(&w.to_be_bytes());
    }
    let sum = Sha256::digest(&out);
    out.extend_from_slice(&sum);
    out
}

/// Decodes player `id`'s checkpoint of the run whose scenario digest is `digest`; anything
/// else, or anything damaged, is refused with the reason.
pub fn decode(bytes: &[u8], id: PlayerId, digest: &str) -> Result<Checkpoint, CheckpointError> {
    let (c, found) = unseal(bytes)?;
    if c.id != Some(id) {
        return Err(CheckpointError::AnotherPlayer { found: c.number });
    }
    if found != digest.as_bytes() {
        let found = crate::net::printable(&String::from_utf8_lossy(&found), 16);
        return Err(CheckpointError::AnotherRun { found });
    }
    Ok(Checkpoint { id, x: c.x, time: c.time, own: c.own })
}

/// What a sound file holds, whoever it belongs to.
pub(super) struct Unsealed {
    /// The id it names, if it is a valid one, and the number as written.
    pub(super) id: Option<PlayerId>,
    pub(super) number: u32,
    pub(super) x: Vec<f64>,
    pub(super) time: f64,
    pub(super) own: StreamState,
}

/// Checks a file's framing, version, length and checksum, and reads it, without asking whose
/// it is: the content and the scenario digest it names.
pub(super) fn unseal(bytes: &[u8]) -> Result<(Unsealed, Vec<u8>), CheckpointError> {
    let len = bytes.len();
    if len > MAX_FILE {
        return Err(CheckpointError::TooLarge { len: len as u64, cap: MAX_FILE as u64 });
    }
    let need = |n: usize| if len < n { Err(CheckpointError::Truncated { len: len as u64, need: n as u64 }) } else { Ok(()) };
    need(MAGIC.len())?;
    if &bytes[..4] != MAGIC {
        return Err(CheckpointError::NotACheckpoint);
    }
    need(8)?;
    let version = word32(bytes, 4);
    if version != VERSION {
        return Err(CheckpointError::Version { found: version, expect: VERSION });
    }
    need(HEADER)?;
    let (n, number, d) = (word32(bytes, 8) as usize, word32(bytes, 12), bytes[16] as usize);
    // At most 2^32 values: the sum fits a u64, and a huge n only makes the file too short.
    let expect = (HEADER + d + SCALARS + CHECKSUM) as u64 + 16 * n as u64;
    if (len as u64) < expect {
        return Err(CheckpointError::Truncated { len: len as u64, need: expect });
    }
    if len as u64 > expect {
        return Err(CheckpointError::Trailing { len: len as u64, expect });
    }
    let body = len - CHECKSUM;
    if Sha256::digest(&bytes[..body]).as_slice() != &bytes[body..] {
        return Err(CheckpointError::Checksum);
    }
    let digest = bytes[HEADER..HEADER + d].to_vec();
    let mut words = bytes[HEADER + d..body].chunks_exact(8).map(|w| u64::from_be_bytes(w.try_into().expect("8 bytes")));
    let mut next = || words.next().expect("the length was checked");
    let (time, next_k, k0, scale) = (f64::from_bits(next()), next(), next(), f64::from_bits(next()));
    let x: Vec<f64> = (0..n).map(|_| f64::from_bits(next())).collect();
    let xhat: Vec<f64> = (0..n).map(|_| f64::from_bits(next())).collect();
    let own = StreamState { next_k, xhat, epoch: Epoch { k0, scale } };
    Ok((Unsealed { id: PlayerId::from_number(number), number, x, time, own }, digest))
}

fn word32(bytes: &[u8], at: usize) -> u32 {
    u32::from_be_bytes(bytes[at..at + 4].try_into().expect("4 bytes"))
}
