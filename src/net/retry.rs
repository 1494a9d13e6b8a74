//! The one retry policy of the networked layer: exponential backoff with jitter, seeded.
//!
//! Peers that fail together (a partition heals, a coordinator restarts) would retry together
//! with a fixed schedule, so each wait is drawn from its doubling window: at least half of it,
//! so a retry never comes at once, and at most all of it. The RNG is an input, so a core that
//! retries stays deterministic under a seed, and a shell seeds it from the OS.

use std::time::Duration;

use crate::core::rng::SplitMix64;

/// A backoff policy: the first window and the largest.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Policy {
    pub first: Duration,
    pub cap: Duration,
}

impl Policy {
    /// A link's dialer redialling its peer.
    pub const REDIAL: Policy = Policy { first: Duration::from_millis(10), cap: Duration::from_millis(500) };
    /// A player dialling the coordinator (which may start after the players under Slurm).
    pub const COORDINATOR: Policy = Policy { first: Duration::from_millis(50), cap: Duration::from_millis(400) };
    /// A player registering again after its coordinator went away.
    pub const REGISTER: Policy = Policy { first: Duration::from_millis(100), cap: Duration::from_millis(800) };
    /// Accepting while the process is out of file descriptors.
    pub const ACCEPT: Policy = Policy { first: Duration::from_millis(100), cap: Duration::from_millis(100) };
    /// The launcher looking for the address its coordinator child writes once it listens.
    pub const ADDR_FILE: Policy = Policy { first: Duration::from_millis(5), cap: Duration::from_millis(100) };

    /// The window of attempt `n` (0-based): `first` doubling to at most `cap`.
    pub fn window(&self, n: u32) -> Duration {
        self.first.checked_mul(1u32 << n.min(20)).map_or(self.cap, |w| w.min(self.cap))
    }
}

/// Successive waits under one policy.
#[derive(Debug, Clone)]
pub struct Backoff {
    policy: Policy,
    attempt: u32,
    rng: SplitMix64,
}

impl Backoff {
    pub fn new(policy: Policy, seed: u64) -> Self {
        Self { policy, attempt: 0, rng: SplitMix64::new(seed) }
    }

    /// A shell's backoff, seeded from the OS: peers that fail together draw apart.
    pub fn from_os(policy: Policy) -> Self {
        Self::new(policy, u64::from_le_bytes(crate::net::random_bytes()))
    }

    /// The wait before the next attempt: uniform in [w/2, w] for this attempt's window w.
    pub fn next_wait(&mut self) -> Duration {
        let w = self.policy.window(self.attempt);
        self.attempt = self.attempt.saturating_add(1);
        let half = w / 2;
        half + half.mul_f64(self.rng.next_f64())
    }

    /// A success: the next failure starts from the first window again.
    pub fn reset(&mut self) {
        self.attempt = 0;
    }

    /// Failures since the last success.
    pub fn attempts(&self) -> u32 {
        self.attempt
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn waits_double_to_the_cap_each_jittered_within_its_window_and_reset_starts_over() {
        let p = Policy::REDIAL;
        let mut b = Backoff::new(p, 7);
        for n in 0..12 {
            let w = p.window(n);
            let d = b.next_wait();
            assert!(d >= w / 2 && d <= w, "attempt {n}: {d:?} outside [{:?}, {w:?}]", w / 2);
        }
        assert_eq!(p.window(0), Duration::from_millis(10));
        assert_eq!(p.window(3), Duration::from_millis(80));
        assert_eq!(p.window(40), p.cap);
        b.reset();
        assert_eq!(b.attempts(), 0);
        assert!(b.next_wait() <= p.first);
    }

    #[test]
    fn two_peers_seeded_apart_do_not_retry_in_step_and_one_seed_repeats() {
        let (mut a, mut b, mut a2) = (Backoff::new(Policy::REDIAL, 1), Backoff::new(Policy::REDIAL, 2), Backoff::new(Policy::REDIAL, 1));
        let wa: Vec<_> = (0..8).map(|_| a.next_wait()).collect();
        let wb: Vec<_> = (0..8).map(|_| b.next_wait()).collect();
        let wa2: Vec<_> = (0..8).map(|_| a2.next_wait()).collect();
        assert_ne!(wa, wb);
        assert_eq!(wa, wa2);
    }
}
