//! The control plane after registration, authenticated per message. The registration's
//! transcript (the coordinator's challenge nonce and everything the player registered with)
//! salts two keys from the run secret, one per direction; each message then carries a 16-byte
//! truncated HMAC-SHA256 over its sequence number and bytes. A message spliced in from another
//! connection, replayed, dropped or reordered fails the next check. Control messages are not
//! bandwidth-critical, so the cost (16 bytes a message) is of no concern here.

use hkdf::Hkdf;
use hmac::{Hmac, Mac};
use serde::{de::DeserializeOwned, Serialize};
use sha2::Sha256;

use super::{ProtoError, MAX_MESSAGE};

const TAG: usize = 16;

/// The two keys of one control connection.
#[derive(Clone)]
pub struct ControlKeys {
    to_player: [u8; 32],
    to_coordinator: [u8; 32],
}

impl ControlKeys {
    /// `transcript`: the challenge nonce and the encoded registration, as both sides saw them.
    pub fn derive(secret: &[u8], transcript: &[u8]) -> Self {
        let hk = Hkdf::<Sha256>::new(Some(transcript), secret);
        let key = |info: &[u8]| {
            let mut k = [0u8; 32];
            hk.expand(info, &mut k).expect("32 bytes is a valid HKDF-SHA256 length");
            k
        };
        Self { to_player: key(b"qnash control to player"), to_coordinator: key(b"qnash control to coordinator") }
    }

    /// The coordinator's ends: it seals what goes to the player and opens what comes back.
    pub fn coordinator(&self) -> (Sealer, Opener) {
        (Sealer { key: self.to_player, seq: 0 }, Opener { key: self.to_coordinator, seq: 0 })
    }

    pub fn player(&self) -> (Sealer, Opener) {
        (Sealer { key: self.to_coordinator, seq: 0 }, Opener { key: self.to_player, seq: 0 })
    }
}

fn tag(key: &[u8; 32], seq: u64, body: &[u8]) -> [u8; TAG] {
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes keys of any length");
    m.update(&seq.to_be_bytes());
    m.update(body);
    let full = m.finalize().into_bytes();
    full[..TAG].try_into().expect("SHA-256 is longer than the tag")
}

/// One direction's sending end.
pub struct Sealer {
    key: [u8; 32],
    seq: u64,
}

impl Sealer {
    /// `msg` as one length-prefixed frame: postcard bytes, then the tag.
    pub fn seal<T: Serialize>(&mut self, msg: &T) -> Vec<u8> {
        let mut body = postcard::to_stdvec(msg).expect("protocol messages always serialise");
        let t = tag(&self.key, self.seq, &body);
        self.seq += 1;
        body.extend_from_slice(&t);
        let mut out = Vec::with_capacity(4 + body.len());
        out.extend_from_slice(&(body.len() as u32).to_be_bytes());
        out.extend_from_slice(&body);
        out
    }
}

/// One direction's receiving end.
pub struct Opener {
    key: [u8; 32],
    seq: u64,
}

impl Opener {
    /// Checks and decodes one frame's body (the bytes after the length prefix).
    pub fn open<T: DeserializeOwned>(&mut self, body: &[u8]) -> Result<T, ProtoError> {
        if body.len() < TAG || body.len() > MAX_MESSAGE {
            return Err(ProtoError::Short { need: TAG, got: body.len() });
        }
        let (msg, t) = body.split_at(body.len() - TAG);
        let want = tag(&self.key, self.seq, msg);
        // Constant time: a forger learns nothing from how long the check took.
        let diff = want.iter().zip(t).fold(0u8, |d, (a, b)| d | (a ^ b));
        if diff != 0 {
            return Err(ProtoError::Unauthenticated(self.seq));
        }
        self.seq += 1;
        postcard::from_bytes(msg).map_err(|e| ProtoError::Malformed(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair() -> ((Sealer, Opener), (Sealer, Opener)) {
        let k = ControlKeys::derive(b"a run secret of 16+ bytes", b"transcript");
        (k.coordinator(), k.player())
    }

    #[test]
    fn each_direction_opens_only_its_own_messages_in_order() {
        let ((mut cs, _co), (_ps, mut po)) = pair();
        let a = cs.seal(&7u32);
        let b = cs.seal(&8u32);
        assert_eq!(po.open::<u32>(&a[4..]), Ok(7));
        assert_eq!(po.open::<u32>(&b[4..]), Ok(8));
        // Replayed, it is out of sequence.
        assert!(matches!(po.open::<u32>(&b[4..]), Err(ProtoError::Unauthenticated(2))));
        let ((_, mut co), (mut ps, _)) = pair();
        let c = ps.seal(&9u32);
        assert_eq!(co.open::<u32>(&c[4..]), Ok(9));
    }

    #[test]
    fn a_reordered_flipped_or_foreign_message_is_refused() {
        let ((mut cs, _), (_, mut po)) = pair();
        let _skipped = cs.seal(&1u32);
        let second = cs.seal(&2u32);
        assert!(po.open::<u32>(&second[4..]).is_err(), "a dropped message breaks the sequence");
        let ((mut cs, _), (_, mut po)) = pair();
        let mut m = cs.seal(&1u32);
        m[4] ^= 1;
        assert!(po.open::<u32>(&m[4..]).is_err());
        let other = ControlKeys::derive(b"a run secret of 16+ bytes", b"another transcript");
        let (mut os, _) = other.coordinator();
        let ((_, _), (_, mut po)) = pair();
        assert!(po.open::<u32>(&os.seal(&1u32)[4..]).is_err(), "a message from another connection");
        assert!(po.open::<u32>(&[0u8; 3]).is_err());
    }
}
