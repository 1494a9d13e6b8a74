//! The uniform quantizer of the paper's eq. (quanter), the zoom-in scale s(k) = s0 e^{-gamma k T},
//! and the differential encoder/decoder pair of Section 3.
//!
//! Encoder and decoder run the same floating-point operations in the same order, so a decoder's
//! x_hat is bit-identical to the sender's own copy: that is what lets neighbours rebuild a lost
//! player and lets the lockstep run equal the simulation bit for bit.

/// q(v) with 2L+1 levels: 0 on (-1/2, 1/2), i on [(2i-1)/2, (2i+1)/2), saturating at +-L, odd.
pub fn quantize(v: f64, levels: u32) -> i32 {
    let mag = v.abs();
    // floor(m + 1/2) capped at L, as a truncation: m + 1/2 >= 0, and L is an integer, so
    // min before the cast is the same as after it, and needs no call to the host's floor.
    let t = (mag + 0.5).min(levels as f64) as i32;
    // Masks, not branches: a differential symbol's sign and dead zone are close to coin tosses,
    // and the mispredicted branches cost more than the division before them. NaN compares
    // false, so it maps to 0 and a non-finite input can never leave the range.
    let live = -((mag >= 0.5) as i32);
    let neg = -((v < 0.0) as i32);
    ((t & live) ^ neg) - neg
}

/// |v| > L + 1/2: the quantizer clipped and the error is no longer bounded by s/2.
pub fn saturates(v: f64, levels: u32) -> bool {
    v.abs() > levels as f64 + 0.5
}

/// The zoom-in schedule.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Schedule {
    /// s0, the scale of the first message, in the units of the estimates.
    pub scale0: f64,
    /// gamma, the zoom-in decay, in 1/s.
    pub decay: f64,
    /// T, the sampling period, in seconds.
    pub period: f64,
    /// L for k >= 1.
    pub levels: u32,
    /// L0 for the first message.
    pub initial_levels: u32,
}

/// Where a stream's zoom-in started: s(k) = scale e^{-gamma (k - k0) T} for k >= k0. Every
/// stream starts at (0, s0), the paper's schedule; a full-precision refresh after a fault may
/// zoom back out by starting a new epoch, which decoders learn with the resync.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Epoch {
    /// The stream position the epoch starts at.
    pub k0: u64,
    /// The scale s(k0) at that position.
    pub scale: f64,
}

impl Schedule {
    /// s(k) = s0 e^{-gamma k T}. Every party computes it with this one expression.
    pub fn scale(&self, k: u64) -> f64 {
        self.scale_in(&self.origin(), k)
    }

    /// The paper's epoch: (0, s0).
    pub fn origin(&self) -> Epoch {
        Epoch { k0: 0, scale: self.scale0 }
    }

    /// s(k) within epoch `e`: e.scale e^{-gamma (k - k0) T}, and e.scale for k <= k0.
    pub fn scale_in(&self, e: &Epoch, k: u64) -> f64 {
        // The portable exp: every host's decoders must agree on s(k) to the bit.
        e.scale * libm::exp(-(self.decay * self.period) * k.saturating_sub(e.k0) as f64)
    }

    /// L0 for message 0, L for every later one.
    pub fn levels_at(&self, k: u64) -> u32 {
        if k == 0 {
            self.initial_levels
        } else {
            self.levels
        }
    }

    /// The least L0 >= 1 for which no component of any initial estimate saturates at scale s0.
    /// `largest`: max |x^i_r(0)| over every player and component.
    pub fn auto_initial_levels(scale0: f64, largest: f64) -> u32 {
        let m = largest;
        ((m / scale0 - 0.5).ceil().max(1.0)).min(u32::MAX as f64 / 4.0) as u32
    }
}

/// One copy of a stream's decoded estimate x_hat. Every receiver keeps one per neighbour, and
/// the sender keeps its own inside its [`Encoder`] and updates it through the same
/// [`Decoder::apply`]: one code path is what makes all copies bit-identical.
#[derive(Debug, Clone)]
pub struct Decoder {
    xhat: Vec<f64>,
    next_k: u64,
    epoch: Option<Epoch>,
}

impl Decoder {
    /// A fresh copy of n components, x_hat = 0, awaiting message 0 in the paper's epoch.
    pub fn new(n: usize) -> Self {
        Self { xhat: vec![0.0; n], next_k: 0, epoch: None }
    }

    /// A copy resumed from a known x_hat and epoch (after a full-precision resync or a restart).
    pub fn resumed(xhat: Vec<f64>, next_k: u64, epoch: Epoch) -> Self {
        Self { xhat, next_k, epoch: Some(epoch) }
    }

    /// The zoom-in epoch in force (the paper's unless a refresh started a new one).
    pub fn epoch(&self, sched: &Schedule) -> Epoch {
        self.epoch.unwrap_or_else(|| sched.origin())
    }

    /// The decoded estimate x_hat.
    pub fn xhat(&self) -> &[f64] {
        &self.xhat
    }

    /// The stream position of the next message to apply.
    pub fn next_k(&self) -> u64 {
        self.next_k
    }

    /// Applies message next_k; returns its k.
    pub fn apply(&mut self, symbols: &[i32], sched: &Schedule) -> u64 {
        let k = self.next_k;
        let s = sched.scale_in(&self.epoch(sched), k);
        apply(&mut self.xhat, k, symbols, s);
        self.next_k += 1;
        k
    }
}

/// Sender side: quantizes x(kT) against its own decoded copy x_hat.
#[derive(Debug, Clone)]
pub struct Encoder {
    own: Decoder,
}

/// What one encode produced.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// The message's stream position.
    pub k: u64,
    /// One symbol in -L..=L per component.
    pub symbols: Vec<i32>,
    /// How many components saturated (|v| > L + 1/2).
    pub saturations: u32,
}

impl Encoder {
    /// A fresh encoder for n components, at message 0 of the paper's epoch.
    pub fn new(n: usize) -> Self {
        Self { own: Decoder::new(n) }
    }

    /// An encoder resumed from its decoders' copy, for a player restarted after a crash.
    pub fn resumed(xhat: Vec<f64>, next_k: u64, epoch: Epoch) -> Self {
        Self { own: Decoder::resumed(xhat, next_k, epoch) }
    }

    /// The zoom-in epoch in force, as its decoders see it.
    pub fn epoch(&self, sched: &Schedule) -> Epoch {
        self.own.epoch(sched)
    }

    /// The sender's own copy of x_hat, equal to every decoder's.
    pub fn xhat(&self) -> &[f64] {
        self.own.xhat()
    }

    /// The stream position the next message will take.
    pub fn next_k(&self) -> u64 {
        self.own.next_k()
    }

    /// x_hat := x exactly, and the zoom-in restarts at `scale` from here. The refresh takes a
    /// stream position of its own, so every position still names one state (decoders must be
    /// resynchronised to it).
    pub fn refresh(&mut self, x: &[f64], scale: f64) {
        let next_k = self.own.next_k + 1;
        self.own = Decoder::resumed(x.to_vec(), next_k, Epoch { k0: next_k, scale });
    }

    /// Quantizes x against x_hat at the scale s(k) (message 0: x itself), and applies the result to
    /// the own copy as a decoder will.
    pub fn encode(&mut self, x: &[f64], sched: &Schedule) -> Encoded {
        let k = self.own.next_k;
        let s = sched.scale_in(&self.own.epoch(sched), k);
        let levels = sched.levels_at(k);
        let mut saturations = 0;
        let symbols = x
            .iter()
            .zip(&self.own.xhat)
            .map(|(xi, hi)| {
                let v = if k == 0 { xi / s } else { (xi - hi) / s };
                saturations += saturates(v, levels) as u32;
                quantize(v, levels)
            })
            .collect::<Vec<_>>();
        self.own.apply(&symbols, sched);
        Encoded { k, symbols, saturations }
    }
}

fn apply(xhat: &mut [f64], k: u64, symbols: &[i32], s: f64) {
    for (h, &q) in xhat.iter_mut().zip(symbols) {
        *h = if k == 0 { s * q as f64 } else { *h + s * q as f64 };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn quantizer_matches_the_paper_cases() {
        let l = 3;
        assert_eq!(quantize(0.0, l), 0);
        assert_eq!(quantize(0.4999, l), 0);
        assert_eq!(quantize(-0.4999, l), 0);
        assert_eq!(quantize(0.5, l), 1);
        assert_eq!(quantize(-0.5, l), -1);
        assert_eq!(quantize(1.4999, l), 1);
        assert_eq!(quantize(1.5, l), 2);
        assert_eq!(quantize(3.4999, l), 3);
        assert_eq!(quantize(3.5, l), 3);
        assert_eq!(quantize(1e9, l), 3);
        assert_eq!(quantize(-1e9, l), -3);
        assert_eq!(quantize(f64::NAN, l), 0);
        assert_eq!(quantize(-f64::NAN, l), 0);
        // 1/2 - 2^-54 + 1/2 rounds to 1: the dead zone is decided on |v|, not on the sum.
        assert_eq!(quantize(0.49999999999999994, l), 0);
        assert_eq!(quantize(-0.0, l), 0);
        assert_eq!(quantize(f64::INFINITY, l), 3);
        assert_eq!(quantize(f64::NEG_INFINITY, l), -3);
        assert_eq!(quantize(-2.5e9, 1 << 30), -(1 << 30));
        assert!(!saturates(3.5, l));
        assert!(saturates(3.5000001, l));
    }

    /// The definition, with the branches and the host's floor the fast form does without.
    fn reference(v: f64, levels: u32) -> i32 {
        if v.is_nan() || v.abs() < 0.5 {
            return 0;
        }
        let q = (v.abs() + 0.5).floor().min(levels as f64) as i32;
        if v < 0.0 {
            -q
        } else {
            q
        }
    }

    proptest! {
        #[test]
        fn quantizer_is_the_definition_for_any_f64(bits in any::<u64>(), small in -40.0f64..40.0, l in 1u32..(1 << 30)) {
            for v in [f64::from_bits(bits), small, small.round() + 0.5, small.round() - 0.5] {
                prop_assert_eq!(quantize(v, l), reference(v, l), "v = {:e}, L = {}", v, l);
            }
        }

        #[test]
        fn quantizer_is_odd_bounded_and_within_half(v in -50.0f64..50.0, l in 1u32..20) {
            let q = quantize(v, l);
            prop_assert_eq!(quantize(-v, l), -q);
            prop_assert!(q.unsigned_abs() <= l);
            if !saturates(v, l) {
                prop_assert!((v - q as f64).abs() <= 0.5);
            }
        }

        #[test]
        fn decoder_tracks_encoder_bit_for_bit(xs in proptest::collection::vec(-20.0f64..20.0, 1..40), steps in 1usize..30) {
            let sched = Schedule { scale0: 0.5, decay: 0.3, period: 0.1, levels: 2, initial_levels: Schedule::auto_initial_levels(0.5, xs.iter().fold(0.0f64, |m, v| m.max(v.abs()))) };
            let mut enc = Encoder::new(xs.len());
            let mut dec = Decoder::new(xs.len());
            let mut x = xs.clone();
            for step in 0..steps {
                let e = enc.encode(&x, &sched);
                prop_assert_eq!(dec.apply(&e.symbols, &sched), step as u64);
                for (a, b) in enc.xhat().iter().zip(dec.xhat()) {
                    prop_assert_eq!(a.to_bits(), b.to_bits());
                }
                if step == 0 {
                    prop_assert_eq!(e.saturations, 0);
                }
                for v in &mut x { *v *= 0.97; }
            }
        }
    }
}
