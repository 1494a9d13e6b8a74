//! Handshake nonces and backoff seeds for a sans-IO link, drawn from a seed the shell gives it
//! (the OS's randomness in production, the world's RNG in a simulation). Each draw is an HMAC of
//! a counter under the seed, so nonces are unpredictable to anyone without the seed, never
//! repeat within a link, and one seed replays the same link exactly.

use crate::net::proto::{mac, Nonce};

pub struct Nonces {
    seed: [u8; 32],
    drawn: u64,
}

impl Nonces {
    pub fn new(seed: [u8; 32]) -> Self {
        Self { seed, drawn: 0 }
    }

    pub fn nonce(&mut self) -> Nonce {
        self.drawn += 1;
        mac(&self.seed, "link nonce", &[&self.drawn.to_be_bytes()])
    }

    /// A seed for something else the link draws (its redial jitter), apart from the nonces.
    pub fn seed_u64(&self, label: &str) -> u64 {
        let t = mac(&self.seed, label, &[]);
        u64::from_be_bytes(t[..8].try_into().expect("8 of 32 bytes"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nonces_never_repeat_and_one_seed_replays_them() {
        let (mut a, mut b, mut c) = (Nonces::new([1; 32]), Nonces::new([1; 32]), Nonces::new([2; 32]));
        let xs: Vec<Nonce> = (0..4).map(|_| a.nonce()).collect();
        assert_eq!(xs, (0..4).map(|_| b.nonce()).collect::<Vec<_>>());
        assert!(xs.windows(2).all(|w| w[0] != w[1]));
        assert_ne!(xs[0], c.nonce());
        assert_ne!(a.seed_u64("backoff"), c.seed_u64("backoff"));
    }
}
