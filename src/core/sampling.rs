//! The sampling schedule: when tick k happens and what the bandwidth bound is. Every driver (the
//! simulator, the players, the coordinator, the reports) takes both from here, so the same tick
//! always maps to the same f64 time and the bound has one formula.

use serde::{Deserialize, Serialize};

/// A run's clock and message size: period T, tick count and the information bits a message carries.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sampling {
    /// T, in simulated seconds.
    pub period: f64,
    /// Messages k = 0..ticks-1; the run ends at time(ticks).
    pub ticks: u64,
    /// Information bits of one message: n log2(2L+1) quantized, 64 n for raw f64, 0 for none.
    pub message_bits: f64,
}

impl Sampling {
    /// t = k T. Bit-exactness between drivers rests on every one of them using this expression.
    pub fn time(&self, k: u64) -> f64 {
        k as f64 * self.period
    }

    /// The end of the run, time(ticks).
    pub fn end(&self) -> f64 {
        self.time(self.ticks)
    }

    /// The furthest stream position a run of these ticks can reach: a position per tick, one
    /// more per refresh (at most one a tick) and per restart of a lost stream. A state beyond it
    /// comes from a broken or hostile peer; taking it would push positions towards overflow.
    pub fn max_position(&self) -> u64 {
        self.ticks.saturating_mul(4).saturating_add(1024)
    }

    /// A rate in bits per simulated second from bits per message.
    pub fn per_second(&self, bits_per_message: f64) -> f64 {
        bits_per_message / self.period
    }

    /// The paper's bound on a link's bandwidth: n log2(2L+1) / T.
    pub fn bound_bps(&self) -> f64 {
        self.per_second(self.message_bits)
    }
}

/// Messages k = 0..ticks-1 for a run of `duration` at period T: round(duration / T), at least 1.
pub fn tick_count(duration: f64, period: f64) -> u64 {
    (duration / period).round().max(1.0) as u64
}
