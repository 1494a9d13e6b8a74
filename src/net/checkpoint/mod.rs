//! A player's on-disk checkpoint (`--checkpoint`): its exact x^i, time and own stream after
//! every tick, in a versioned file with a checksum and the run's scenario digest (`format`).
//! A restarted player trusts it only when it is sound, its own, this run's and at the stream
//! position its rejoin has; otherwise it is refused with a [`CheckpointError`], not used at all,
//! and the player is rebuilt from its neighbours' copies. What became of it
//! ([`CheckpointOutcome`]) goes to the coordinator and into the kill's fault row.

mod format;
#[cfg(test)]
mod tests;

pub use format::{decode, encode, MAX_FILE, VERSION};

use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::core::id::PlayerId;
use crate::player::StreamState;
use crate::scenario::faults::CheckpointDamage;

/// What a player writes after every tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub id: PlayerId,
    pub x: Vec<f64>,
    pub time: f64,
    pub own: StreamState,
}

/// Why a checkpoint was refused. It travels to the coordinator (a restarted player reports it),
/// so it holds numbers, and at most a short escaped prefix of what the file said.
#[derive(Debug, Clone, PartialEq, Eq, Error, Serialize, Deserialize)]
pub enum CheckpointError {
    #[error("unreadable: {why}")]
    Unreadable { why: String },
    #[error("{len} bytes, more than any checkpoint ({cap})")]
    TooLarge { len: u64, cap: u64 },
    #[error("truncated: {len} bytes of {need}")]
    Truncated { len: u64, need: u64 },
    #[error("{len} bytes where its header says {expect}")]
    Trailing { len: u64, expect: u64 },
    #[error("not a checkpoint (no QNCK magic)")]
    NotACheckpoint,
    #[error("format version {found}, this qnash reads {expect}")]
    Version { found: u32, expect: u32 },
    #[error("checksum mismatch")]
    Checksum,
    #[error("another player's (player {found})")]
    AnotherPlayer { found: u32 },
    #[error("another run's (scenario digest {found})")]
    AnotherRun { found: String },
    #[error("dimension {found}, this scenario's is {expect}")]
    Dimension { found: u64, expect: u64 },
    #[error("stale: {}", stale(*have, *want))]
    Stale { have: u64, want: u64 },
}

fn stale(have: u64, want: u64) -> String {
    if have == want {
        format!("its stream state at position {have} is not the one the rejoin has")
    } else {
        format!("its stream is at position {have}, the rejoin's at {want}")
    }
}

impl CheckpointError {
    /// The same refusal with any text cut to a short escaped prefix (it came from a peer).
    pub fn bounded(self) -> Self {
        match self {
            Self::Unreadable { why } => Self::Unreadable { why: crate::net::printable(&why, 80) },
            Self::AnotherRun { found } => Self::AnotherRun { found: crate::net::printable(&found, 16) },
            e => e,
        }
    }
}

/// What a restarted player did with its checkpoint; a fault row shows it as `none`, `restored`,
/// `restored unchecked: …` or `refused: <reason>`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum CheckpointOutcome {
    /// It keeps none (no `--checkpoint`), or found no file.
    None,
    /// x^i came back exactly from it, its stream state equal to a copy a neighbour held.
    Restored,
    /// x^i came back from it, but no sound copy of its stream was left to check it against
    /// (every holder died with it, or every copy left was found tampered with): a checkpoint a
    /// tick old (its last write lost) would have been taken too.
    Unchecked,
    Refused(CheckpointError),
}

impl std::fmt::Display for CheckpointOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::None => write!(f, "none"),
            Self::Restored => write!(f, "restored"),
            Self::Unchecked => write!(f, "restored unchecked: no sound copy of its stream was left to check it against"),
            Self::Refused(e) => write!(f, "refused: {e}"),
        }
    }
}

/// For reports: a fault row's outcome as its short text, null where there is none.
pub fn outcome_text<S: serde::Serializer>(o: &Option<CheckpointOutcome>, s: S) -> Result<S::Ok, S::Error> {
    match o {
        Some(o) => s.serialize_some(&o.to_string()),
        None => s.serialize_none(),
    }
}

/// What a player found in its checkpoint folder, checked against its id and its run.
#[derive(Debug, Clone, PartialEq)]
pub enum Found {
    Absent,
    Valid(Checkpoint),
    Refused(CheckpointError),
}

impl Found {
    /// The own stream it offers as a source when the player registers.
    pub fn own(&self) -> Option<&StreamState> {
        match self {
            Self::Valid(c) => Some(&c.own),
            _ => None,
        }
    }

    /// A restart whose rejoin has the player's own stream at `own` (`checked` against a copy, or
    /// the checkpoint's own with nothing to check it): x^i from the checkpoint when it is of
    /// dimension `dim` and at that same stream state, and what became of it.
    pub fn restore(self, own: &StreamState, dim: usize, checked: bool) -> (Option<Vec<f64>>, CheckpointOutcome) {
        let refused = |e| (None, CheckpointOutcome::Refused(e));
        match self {
            Self::Absent => (None, CheckpointOutcome::None),
            Self::Refused(e) => refused(e),
            Self::Valid(c) if c.x.len() != dim => refused(CheckpointError::Dimension { found: c.x.len() as u64, expect: dim as u64 }),
            Self::Valid(c) if c.own != *own => refused(CheckpointError::Stale { have: c.own.next_k, want: own.next_k }),
            Self::Valid(c) if checked => (Some(c.x), CheckpointOutcome::Restored),
            Self::Valid(c) => (Some(c.x), CheckpointOutcome::Unchecked),
        }
    }
}

pub fn path(dir: &Path, id: PlayerId) -> PathBuf {
    dir.join(format!("player-{id}.ckpt"))
}

/// Reads player `id`'s checkpoint in `dir` (at most one byte more than [`MAX_FILE`]) and checks
/// it against the run whose scenario digest is `digest`.
pub fn load(dir: &Path, id: PlayerId, digest: &str) -> Found {
    let mut bytes = Vec::new();
    let read = std::fs::File::open(path(dir, id)).and_then(|f| f.take(MAX_FILE as u64 + 1).read_to_end(&mut bytes));
    match read {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Found::Absent,
        Err(e) => Found::Refused(CheckpointError::Unreadable { why: e.to_string() }.bounded()),
        Ok(_) => found(&bytes, id, digest),
    }
}

/// What a checkpoint's bytes are worth to player `id` of the run with `digest`.
pub fn found(bytes: &[u8], id: PlayerId, digest: &str) -> Found {
    decode(bytes, id, digest).map_or_else(Found::Refused, Found::Valid)
}

/// Written after the tick's frame left, atomically (rename), not fsynced: it survives the
/// process, not the machine.
pub fn store(dir: &Path, c: &Checkpoint, digest: &str) {
    let path = path(dir, c.id);
    let tmp = path.with_extension("tmp");
    if let Err(e) = std::fs::write(&tmp, encode(c, digest)).and_then(|_| std::fs::rename(&tmp, &path)) {
        tracing::error!("checkpoint {}: {e}", path.display());
    }
}

/// A file damaged on purpose, as the `checkpoint` option of a kill fault asks: one byte
/// changed in the middle (by an addition, not an XOR, so a second damage of a file nobody
/// rewrote damages it again instead of undoing the first), cut to half its length, one stream position back (a checkpoint a
/// tick older would say so; checksum valid), or another run's (checksum valid). Stale and
/// foreign need a sound file to rewrite.
pub fn damage(mut bytes: Vec<u8>, how: CheckpointDamage) -> Result<Vec<u8>, CheckpointError> {
    let middle = bytes.len() / 2;
    match how {
        CheckpointDamage::Flip => {
            if let Some(b) = bytes.get_mut(middle) {
                *b = b.wrapping_add(0x55);
            }
            Ok(bytes)
        }
        CheckpointDamage::Truncate => {
            bytes.truncate(middle);
            Ok(bytes)
        }
        CheckpointDamage::Stale | CheckpointDamage::Foreign => {
            let (u, digest) = format::unseal(&bytes)?;
            let id = u.id.ok_or(CheckpointError::AnotherPlayer { found: u.number })?;
            let mut c = Checkpoint { id, x: u.x, time: u.time, own: u.own };
            let mut digest = String::from_utf8_lossy(&digest).into_owned();
            if how == CheckpointDamage::Stale {
                c.own.next_k = c.own.next_k.checked_sub(1).unwrap_or(1);
            } else {
                digest = Sha256::digest(digest.as_bytes()).iter().map(|b| format!("{b:02x}")).collect();
            }
            Ok(encode(&c, &digest))
        }
    }
}
