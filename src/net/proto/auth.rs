//! Authentication: HMAC-SHA256 tags over labelled, length-prefixed fields, handshake
//! transcripts, and the per-link session keys derived from the run secret and a transcript.

use hkdf::Hkdf;
use hmac::{Hmac, Mac};
use sha2::{Digest, Sha256};

use crate::core::id::PlayerId;

pub type Tag = [u8; 32];

fn keyed(key: &[u8], label: &str, fields: &[&[u8]]) -> Hmac<Sha256> {
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes keys of any length");
    for f in std::iter::once(label.as_bytes()).chain(fields.iter().copied()) {
        m.update(&(f.len() as u32).to_be_bytes());
        m.update(f);
    }
    m
}

/// HMAC-SHA256 over a domain label and the fields, each length-prefixed so no two field lists collide.
pub fn mac(key: &[u8], label: &str, fields: &[&[u8]]) -> Tag {
    keyed(key, label, fields).finalize().into_bytes().into()
}

/// Constant-time check of a tag.
pub fn verify(key: &[u8], label: &str, fields: &[&[u8]], tag: &Tag) -> bool {
    keyed(key, label, fields).verify_slice(tag).is_ok()
}

/// A player id as MAC input.
pub fn id_bytes(id: PlayerId) -> [u8; 4] {
    id.number().to_be_bytes()
}

/// SHA-256 over length-prefixed fields: what a handshake said, in order.
#[derive(Clone, Default)]
pub struct Transcript(Sha256);

impl Transcript {
    pub fn field(mut self, field: &[u8]) -> Self {
        self.0.update((field.len() as u32).to_be_bytes());
        self.0.update(field);
        self
    }

    pub fn hash(&self) -> [u8; 32] {
        self.0.clone().finalize().into()
    }
}

/// The keys of one link connection, derived from the run secret with the transcript as salt:
/// a relay that forwards the handshake learns nothing it can use.
#[derive(Clone)]
pub struct SessionKeys {
    /// MACs of handshake messages after authentication (the acceptor's Accept).
    pub handshake: [u8; 32],
    /// Stream tags, dialer to acceptor and acceptor to dialer.
    pub dialer_tags: [u8; 32],
    pub acceptor_tags: [u8; 32],
}

impl SessionKeys {
    pub fn derive(secret: &[u8], transcript: &[u8; 32]) -> Self {
        let hk = Hkdf::<Sha256>::new(Some(transcript), secret);
        let key = |info: &[u8]| {
            let mut k = [0u8; 32];
            hk.expand(info, &mut k).expect("32 bytes is a valid HKDF-SHA256 length");
            k
        };
        Self { handshake: key(b"qnash link handshake"), dialer_tags: key(b"qnash tags dialer"), acceptor_tags: key(b"qnash tags acceptor") }
    }
}

/// An incremental MAC over a stream's bytes between tags.
#[derive(Clone)]
pub struct StreamMac {
    key: [u8; 32],
    state: Hmac<Sha256>,
}

impl StreamMac {
    pub fn new(key: [u8; 32]) -> Self {
        let state = <Hmac<Sha256> as Mac>::new_from_slice(&key).expect("32-byte key");
        Self { key, state }
    }

    pub fn update(&mut self, bytes: &[u8]) {
        self.state.update(bytes);
    }

    /// The tag at stream position k over everything since the last tag, truncated to `len`
    /// bytes; the MAC starts over.
    pub fn tag(&mut self, k: u64, len: usize) -> Vec<u8> {
        self.state.update(&k.to_be_bytes());
        let fresh = <Hmac<Sha256> as Mac>::new_from_slice(&self.key).expect("32-byte key");
        let full = std::mem::replace(&mut self.state, fresh).finalize().into_bytes();
        full[..len].to_vec()
    }

    /// Whether `tag` is the tag at stream position k over everything since the last tag, of
    /// `len` bytes, compared in constant time; the MAC starts over either way. With tags off
    /// (`len` 0) only an empty tag passes, as [`StreamMac::tag`] would make it.
    pub fn check(&mut self, k: u64, tag: &[u8], len: usize) -> bool {
        self.state.update(&k.to_be_bytes());
        let fresh = <Hmac<Sha256> as Mac>::new_from_slice(&self.key).expect("32-byte key");
        let full = std::mem::replace(&mut self.state, fresh);
        match len {
            0 => tag.is_empty(),
            _ => tag.len() == len && full.verify_truncated_left(tag).is_ok(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn macs_bind_every_field() {
        let s = b"secret";
        let t = mac(s, "link", &[b"n", b"d"]);
        assert!(verify(s, "link", &[b"n", b"d"], &t));
        assert!(!verify(b"other", "link", &[b"n", b"d"], &t));
        assert!(!verify(s, "link", &[b"nd", b""], &t), "field boundaries are part of the MAC");
        assert!(!verify(s, "ctl", &[b"n", b"d"], &t));
    }

    #[test]
    fn session_keys_depend_on_the_whole_transcript() {
        let a = Transcript::default().field(b"hello").field(b"nonce").hash();
        let b = Transcript::default().field(b"hello").field(b"nonc").hash();
        assert_ne!(SessionKeys::derive(b"s", &a).handshake, SessionKeys::derive(b"s", &b).handshake);
        assert_ne!(SessionKeys::derive(b"s", &a).handshake, SessionKeys::derive(b"t", &a).handshake);
        let k = SessionKeys::derive(b"s", &a);
        assert_ne!(k.dialer_tags, k.acceptor_tags);
    }

    #[test]
    fn stream_tags_cover_bytes_and_position_and_start_over() {
        let (mut a, mut b) = (StreamMac::new([1; 32]), StreamMac::new([1; 32]));
        a.update(b"abc");
        b.update(b"abc");
        assert_eq!(a.tag(7, 4), b.tag(7, 4));
        a.update(b"x");
        b.update(b"x");
        assert_ne!(a.tag(8, 4), b.tag(9, 4), "the position is covered");
        a.update(b"y");
        b.update(b"z");
        assert_ne!(a.tag(10, 4), b.tag(10, 4));
    }

    #[test]
    fn a_stream_tag_is_checked_whole_and_the_mac_starts_over() {
        let (mut a, mut b) = (StreamMac::new([1; 32]), StreamMac::new([1; 32]));
        a.update(b"abc");
        b.update(b"abc");
        let t = a.tag(7, 4);
        assert!(b.check(7, &t, 4));
        a.update(b"d");
        b.update(b"d");
        let mut bad = a.tag(8, 4);
        bad[3] ^= 1;
        assert!(!b.check(8, &bad, 4), "a flipped bit");
        a.update(b"e");
        b.update(b"e");
        let t = a.tag(9, 4);
        assert!(!b.check(9, &t[..3], 4), "a short tag is not a prefix match");
        assert!(!b.check(10, &[], 4), "an empty tag proves nothing");
    }
}
