//! The wire form of one quantized message: n symbols in 2L+1 levels, packed mixed-radix.
//!
//! Symbols become digits 0..=2L in base B = 2L+1. Digits are grouped into chunks of the most digits
//! whose value range B^m fits a u128; each chunk is written in exactly bitlen(B^m - 1) bits,
//! MSB first, with bitvec. So a message costs at most one bit over n log2 B per chunk, and exactly
//! ceil(n log2 B) bits whenever that is at most 64 (one chunk). The last byte is zero-padded.

use bitvec::prelude::*;
use thiserror::Error;

/// Why a frame does not decode: the checks [`Packer::decode_into`] and [`decode_f64`] make before trusting its bytes.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum DecodeError {
    /// The one "ran out of bytes" error: the buffer is shorter than a message.
    #[error("frame too short: need {need} bytes, got {got}")]
    Short {
        /// Bytes a message takes.
        need: usize,
        /// Bytes the frame has.
        got: usize,
    },
    /// The buffer is longer than a message: frames have one fixed size.
    #[error("frame too long: expected {need} bytes, got {got}")]
    Oversized {
        /// Bytes a message takes.
        need: usize,
        /// Bytes the frame has.
        got: usize,
    },
    /// A chunk's value is at or above B^digits, which no symbols encode (in the first chunk, an escape code).
    #[error("chunk {chunk} holds {value}, outside the {digits}-digit range of base {base}")]
    OutOfRange {
        /// The chunk's index in the frame, from 0.
        chunk: usize,
        /// The value read.
        value: u128,
        /// The digits (symbols) the chunk holds.
        digits: usize,
        /// B = 2L+1.
        base: u64,
    },
    /// A bit after the payload is set: the last byte's padding must be zero.
    #[error("padding bits after the payload are not zero")]
    Padding,
}

/// Packing layout for one (n, L) pair.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Packer {
    n: usize,
    levels: u32,
    base: u128,
    /// (digits, bits, base^digits) for each chunk, in order.
    chunks: Vec<(usize, usize, u128)>,
    payload_bits: usize,
    group: Groups,
}

fn bitlen(v: u128) -> usize {
    128 - v.leading_zeros() as usize
}

/// n log2(2L+1): the bits a message of n symbols carries, without building its packer.
pub fn theoretical_bits(n: usize, levels: u32) -> f64 {
    n as f64 * ((2 * levels as u128 + 1) as f64).log2()
}

impl Packer {
    /// The layout for n symbols in 2L+1 levels; L >= 1.
    pub fn new(n: usize, levels: u32) -> Self {
        assert!(levels >= 1, "L >= 1 is validated before a packer is built");
        let base = 2 * levels as u128 + 1;
        let mut full = 1usize;
        let mut range = base;
        while let Some(next) = range.checked_mul(base) {
            range = next;
            full += 1;
        }
        let mut chunks = Vec::new();
        let mut left = n;
        while left > 0 {
            let m = left.min(full);
            let r = base.pow(m as u32);
            chunks.push((m, bitlen(r - 1), r));
            left -= m;
        }
        let payload_bits = chunks.iter().map(|c| c.1).sum();
        Self { n, levels, base, chunks, payload_bits, group: Groups::new(base as u64, levels) }
    }

    /// n, the symbols of a message.
    pub fn symbols(&self) -> usize {
        self.n
    }

    /// L, the levels either side of 0.
    pub fn levels(&self) -> u32 {
        self.levels
    }

    /// Bits that carry information (before byte padding).
    pub fn payload_bits(&self) -> usize {
        self.payload_bits
    }

    /// Bytes of the frame: ceil(payload_bits / 8).
    pub fn frame_len(&self) -> usize {
        self.payload_bits.div_ceil(8)
    }

    /// n log2(2L+1), the information content of a message.
    pub fn theoretical_bits(&self) -> f64 {
        theoretical_bits(self.n, self.levels)
    }

    /// How many values the first chunk can hold that the encoder never produces:
    /// 2^bits - B^m, at least one because B^m is odd. They are the data plane's escape codes.
    pub fn spare_codes(&self) -> u128 {
        let (_, bits, range) = self.chunks[0];
        let cap = if bits == 128 { u128::MAX } else { (1u128 << bits) - 1 };
        cap - range + 1
    }

    /// The value in the first chunk of a frame (which must hold at least `frame_len` bytes);
    /// a value at or above the chunk's range is an escape.
    pub fn first_chunk(&self, frame: &[u8]) -> (u128, u128) {
        let (_, bits, range) = self.chunks[0];
        (frame.view_bits::<Msb0>()[..bits].load_be::<u128>(), range)
    }

    /// A frame-sized header whose first chunk holds spare code `c` (range + c) and every other
    /// bit zero: the first bytes of a control frame.
    pub fn escape_header(&self, c: u128) -> Vec<u8> {
        assert!(c < self.spare_codes(), "escape code {c} outside the {} spare values", self.spare_codes());
        let (_, bits, range) = self.chunks[0];
        let mut v: BitVec<u8, Msb0> = BitVec::repeat(false, self.frame_len() * 8);
        v[..bits].store_be::<u128>(range + c);
        v.into_vec()
    }

    /// Symbols in -L..=L are packed; a symbol outside that range is a caller bug.
    pub fn encode(&self, symbols: &[i32]) -> Vec<u8> {
        assert_eq!(symbols.len(), self.n, "one symbol per component");
        let mut bits: BitVec<u8, Msb0> = BitVec::with_capacity(self.frame_len() * 8);
        let mut idx = 0;
        // Digits gather in a u64 word, and a full word joins the chunk's value with one u128
        // product, where a product a digit would cost as many.
        let (base, (per_word, word)) = (self.base as u64, word_digits(self.base as u64));
        for &(m, nbits, _) in &self.chunks {
            let (mut v, mut acc, mut held): (u128, u64, usize) = (0, 0, 0);
            for &s in &symbols[idx..idx + m] {
                let d = (s as i64 + self.levels as i64) as u64;
                assert!(d < base, "symbol {s} outside -L..=L for L = {}", self.levels);
                acc = acc * base + d;
                held += 1;
                if held == per_word {
                    v = v * word as u128 + acc as u128;
                    (acc, held) = (0, 0);
                }
            }
            v = v * (base as u128).pow(held as u32) + acc as u128;
            idx += m;
            let start = bits.len();
            bits.resize(start + nbits, false);
            bits[start..].store_be::<u128>(v);
        }
        bits.resize(self.frame_len() * 8, false);
        bits.into_vec()
    }

    /// The n symbols of a frame of exactly `frame_len` bytes, each in -L..=L.
    pub fn decode(&self, frame: &[u8]) -> Result<Vec<i32>, DecodeError> {
        let mut out = vec![0i32; self.n];
        self.decode_into(frame, &mut out)?;
        Ok(out)
    }

    /// [`Packer::decode`] into `out` (length n), which is left unspecified on an error.
    pub fn decode_into(&self, frame: &[u8], out: &mut [i32]) -> Result<(), DecodeError> {
        assert_eq!(out.len(), self.n, "one symbol per component");
        let need = self.frame_len();
        if frame.len() < need {
            return Err(DecodeError::Short { need, got: frame.len() });
        }
        if frame.len() > need {
            return Err(DecodeError::Oversized { need, got: frame.len() });
        }
        let bits = frame.view_bits::<Msb0>();
        if bits[self.payload_bits..].any() {
            return Err(DecodeError::Padding);
        }
        let mut pos = 0;
        let mut idx = 0;
        for (c, &(m, nbits, range)) in self.chunks.iter().enumerate() {
            let v: u128 = bits[pos..pos + nbits].load_be::<u128>();
            pos += nbits;
            if v >= range {
                return Err(DecodeError::OutOfRange { chunk: c, value: v, digits: m, base: self.base as u64 });
            }
            self.digits(v, &mut out[idx..idx + m]);
            idx += m;
        }
        Ok(())
    }
}

impl Packer {
    /// The base-B digits of a chunk's value, as symbols, least significant last. A u128
    /// division costs several times a u64 one, so the value is split into u64 pieces of as many
    /// digits as a u64 holds, with one u128 division each; each piece gives up `group` digits
    /// at a time, read from a table, so a division yields several symbols.
    fn digits(&self, mut v: u128, out: &mut [i32]) {
        let (per_word, word) = word_digits(self.base as u64);
        let mut end = out.len();
        while v > u64::MAX as u128 {
            let piece = (v % word as u128) as u64;
            v /= word as u128;
            let start = end.saturating_sub(per_word);
            self.emit(piece, &mut out[start..end]);
            end = start;
        }
        // What is left fits a u64, and holds every remaining digit (leading zeros included).
        self.emit(v as u64, &mut out[..end]);
    }

    /// The last `out.len()` digits of `piece`, least significant in the last slot.
    fn emit(&self, mut piece: u64, out: &mut [i32]) {
        let (k, span, table) = (self.group.digits, self.group.span, &self.group.table);
        if table.is_empty() {
            let (base, levels) = (self.base as u64, self.levels as i32);
            for slot in out.iter_mut().rev() {
                *slot = (piece % base) as i32 - levels;
                piece /= base;
            }
            return;
        }
        let mut end = out.len();
        while end > 0 {
            let g = (piece % span) as usize;
            piece /= span;
            let take = end.min(k);
            // A few symbols: a loop, where copy_from_slice would call memcpy.
            for (o, &d) in out[end - take..end].iter_mut().zip(&table[(g + 1) * k - take..(g + 1) * k]) {
                *o = d;
            }
            end -= take;
        }
    }
}

/// Groups of base-B digits as symbols: entry g holds the `digits` symbols of g < span = B^digits,
/// most significant first. At most 1024 entries (one digit a group when B is larger).
#[derive(Debug, Clone, PartialEq, Eq)]
struct Groups {
    digits: usize,
    span: u64,
    /// Shared by the clones of a packer: the simulator's players take one codec's.
    table: std::sync::Arc<[i32]>,
}

impl Groups {
    fn new(base: u64, levels: u32) -> Self {
        let mut digits = 1;
        while base.checked_pow(digits as u32 + 1).is_some_and(|s| s <= 1024) {
            digits += 1;
        }
        let span = base.pow(digits as u32);
        // One digit a group for a large base: the table would be the size of the base itself.
        let table = if span <= 1024 {
            (0..span).flat_map(|g| (0..digits).rev().map(move |p| (g / base.pow(p as u32) % base) as i32 - levels as i32)).collect()
        } else {
            std::sync::Arc::from([])
        };
        Self { digits, span, table }
    }
}

/// The most base-B digits a u64 holds, and B to that power.
fn word_digits(base: u64) -> (usize, u64) {
    let (mut digits, mut word) = (0, 1u64);
    while let Some(next) = word.checked_mul(base) {
        word = next;
        digits += 1;
    }
    (digits, word)
}

/// The sampled-f64 baseline's wire form: each element as 64 big-endian bits. Every NaN is sent as
/// the one quiet NaN, so the signalling NaNs of [`F64_ESCAPE`] are never data.
pub fn encode_f64(values: &[f64]) -> Vec<u8> {
    values.iter().flat_map(|v| if v.is_nan() { f64::NAN.to_bits() } else { v.to_bits() }.to_be_bytes()).collect()
}

/// The f64 stream's escape: a first element with these high 32 bits (a signalling NaN) and the
/// control code in the low 32.
pub const F64_ESCAPE: u64 = 0x7FF4_0000_0000_0000;

/// The n elements of a sampled-f64 frame of exactly 8 n bytes.
pub fn decode_f64(frame: &[u8], n: usize) -> Result<Vec<f64>, DecodeError> {
    let need = 8 * n;
    match frame.len().cmp(&need) {
        std::cmp::Ordering::Less => Err(DecodeError::Short { need, got: frame.len() }),
        std::cmp::Ordering::Greater => Err(DecodeError::Oversized { need, got: frame.len() }),
        std::cmp::Ordering::Equal => Ok(frame.chunks_exact(8).map(|c| f64::from_be_bytes(c.try_into().unwrap())).collect()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn paper_message_is_24_bits() {
        let p = Packer::new(15, 1);
        assert_eq!(p.payload_bits(), 24); // ceil(15 log2 3) = ceil(23.77)
        assert_eq!(p.frame_len(), 3);
        assert!((p.theoretical_bits() - 23.774).abs() < 1e-3);
    }

    #[test]
    fn short_long_padding_and_range_errors() {
        let p = Packer::new(15, 1);
        assert_eq!(p.decode(&[0, 0]), Err(DecodeError::Short { need: 3, got: 2 }));
        assert_eq!(p.decode(&[0, 0, 0, 0]), Err(DecodeError::Oversized { need: 3, got: 4 }));
        // 24 bits all set: 2^24-1 > 3^15-1, an out-of-range chunk value.
        assert!(matches!(p.decode(&[0xff, 0xff, 0xff]), Err(DecodeError::OutOfRange { .. })));
        let q = Packer::new(3, 1); // 27 values -> 5 bits, 3 bits of padding
        assert_eq!(q.decode(&[0b0000_0001]), Err(DecodeError::Padding));
        assert_eq!(decode_f64(&[0; 7], 1), Err(DecodeError::Short { need: 8, got: 7 }));
    }

    #[test]
    fn spare_values_are_escapes_the_encoder_never_makes() {
        let p = Packer::new(15, 1);
        assert_eq!(p.spare_codes(), (1 << 24) - 3u128.pow(15)); // 2,428,309 for the paper
        let h = p.escape_header(7);
        assert_eq!(h.len(), 3);
        assert_eq!(p.first_chunk(&h), (3u128.pow(15) + 7, 3u128.pow(15)));
        // One spare value at least, even when the chunk is tiny: base 3, one digit, 2 bits.
        assert_eq!(Packer::new(1, 1).spare_codes(), 1);
        assert!(matches!(p.decode(&h), Err(DecodeError::OutOfRange { .. })), "data decoding refuses it");
        assert_ne!(encode_f64(&[f64::from_bits(F64_ESCAPE | 3)])[..8], (F64_ESCAPE | 3).to_be_bytes());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(400))]
        #[test]
        fn round_trip_and_bit_budget(levels in prop_oneof![1u32..=1000, (1u32 << 19)..=(1u32 << 20)], n in 1usize..=2000, seed in any::<u64>()) {
            let p = Packer::new(n, levels);
            let mut rng = crate::core::rng::SplitMix64::new(seed);
            let syms: Vec<i32> = (0..n).map(|_| (rng.next_u64() % (2 * levels as u64 + 1)) as i32 - levels as i32).collect();
            let frame = p.encode(&syms);
            prop_assert_eq!(frame.len(), p.frame_len());
            prop_assert!(p.first_chunk(&frame).0 < p.first_chunk(&frame).1, "data is never an escape");
            prop_assert_eq!(p.decode(&frame).unwrap(), syms);
            let theory = p.theoretical_bits();
            if theory.ceil() <= 64.0 {
                prop_assert!(p.payload_bits() as f64 <= theory.ceil());
            }
            prop_assert!((p.payload_bits() as f64) <= theory + p.chunks.len() as f64 + 1e-9);
        }

        #[test]
        fn decoding_arbitrary_bytes_never_yields_an_out_of_range_symbol(levels in 1u32..50, n in 1usize..60, bytes in proptest::collection::vec(any::<u8>(), 0..64)) {
            let p = Packer::new(n, levels);
            if let Ok(syms) = p.decode(&bytes) {
                prop_assert_eq!(syms.len(), n);
                prop_assert!(syms.iter().all(|s| s.unsigned_abs() <= levels));
            }
        }
    }
}
