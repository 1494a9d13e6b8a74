//! The data plane's stream format, with no I/O: headerless data frames, and control frames that
//! start with a spare codeword.
//!
//! A data frame at stream position k is exactly `frame_len(k)` bytes, as the scenario fixes it,
//! and its first chunk holds a value below the chunk's range B^m. Values from B^m to 2^bits - 1
//! are never produced by the encoder (B^m is odd, so there is at least one), so a frame-sized
//! header whose first chunk holds one of them announces a control frame; the rest of the header
//! is zero. With enough spare values the value names the kind (B^m + kind); with fewer, B^m is
//! followed by one byte that names it. Every control's body has a fixed size given the run
//! (n values for a stream state, the tag length for a tag), so no length travels and nothing
//! from the peer sizes a buffer. Data frames keep exactly the size they had before controls
//! existed: the paper's 24 bits.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::core::codec::F64_ESCAPE;
use crate::core::quantizer::Epoch;
use crate::player::{LinkCodec, StreamState};

/// What a control frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Control {
    /// A truncated MAC over the stream since the previous tag.
    Tag,
    /// The sender refreshed x_hat at full precision and started a new zoom-in epoch.
    Refresh,
    /// A full-precision restart of the receiver's copy after a gap the history cannot replay.
    Resync,
    /// A full-precision copy of the sender's state, ordered after a divergence was seen.
    Repair,
    /// The sender's last item: the run is over and the stream ends here.
    End,
}

const KINDS: [Control; 5] = [Control::Tag, Control::Refresh, Control::Resync, Control::Repair, Control::End];

impl Control {
    fn code(self) -> u8 {
        KINDS.iter().position(|&c| c == self).expect("every kind is listed") as u8
    }

    fn from_code(c: u128) -> Option<Self> {
        usize::try_from(c).ok().and_then(|c| KINDS.get(c).copied())
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Tag => "tag",
            Self::Refresh => "refresh",
            Self::Resync => "resync",
            Self::Repair => "repair",
            Self::End => "end",
        }
    }
}

/// One item of a link's stream.
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    Data {
        k: u64,
        bytes: Vec<u8>,
    },
    /// A stream state (refresh, resync or repair); the stream continues at `state.next_k`.
    State {
        kind: Control,
        state: StreamState,
    },
    /// A tag at stream position k (it takes no position).
    Tag {
        k: u64,
        tag: Vec<u8>,
    },
    /// The end of the sender's stream, at position k.
    End {
        k: u64,
    },
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum WireError {
    #[error("stream ended {got} bytes into a {need}-byte item at k = {k}")]
    Truncated { k: u64, need: usize, got: usize },
    #[error("control code {code} at k = {k} names no control kind")]
    UnknownControl { k: u64, code: u128 },
    #[error("control header at k = {k} has bits set after its first chunk")]
    Padding { k: u64 },
    #[error("{kind} state at k = {k} is not valid here: {why}")]
    BadState { kind: &'static str, k: u64, why: String },
}

/// The stream format of one run: data frame sizes by position, control headers and bodies.
#[derive(Debug, Clone)]
pub struct Wire {
    codec: LinkCodec,
    n: usize,
    tag_len: usize,
}

impl Wire {
    pub fn new(codec: LinkCodec, tag_len: usize) -> Self {
        let n = match &codec {
            LinkCodec::Quantized { first, .. } => first.symbols(),
            LinkCodec::Float64 { n } => *n,
        };
        Self { codec, n, tag_len }
    }

    pub fn codec(&self) -> &LinkCodec {
        &self.codec
    }

    pub fn tag_len(&self) -> usize {
        self.tag_len
    }

    /// Bytes of a data frame, and of a control header, at position k.
    pub fn frame_len(&self, k: u64) -> usize {
        self.codec.frame_len(k)
    }

    /// The largest item this stream can carry: what a reader must be able to hold.
    pub fn max_item(&self) -> usize {
        self.frame_len(0).max(self.frame_len(1)) + 1 + self.state_len().max(self.tag_len)
    }

    fn state_len(&self) -> usize {
        24 + 8 * self.n
    }

    fn body_len(&self, kind: Control) -> usize {
        match kind {
            Control::Tag => self.tag_len,
            Control::End => 0,
            _ => self.state_len(),
        }
    }

    /// Whether the first chunk's spare values can name every kind directly.
    fn compact(&self, k: u64) -> bool {
        match &self.codec {
            LinkCodec::Quantized { first, rest, .. } => if k == 0 { first } else { rest }.spare_codes() >= KINDS.len() as u128,
            LinkCodec::Float64 { .. } => true,
        }
    }

    fn header(&self, k: u64, kind: Control) -> Vec<u8> {
        let code = if self.compact(k) { kind.code() } else { 0 };
        let mut h = match &self.codec {
            LinkCodec::Quantized { first, rest, .. } => if k == 0 { first } else { rest }.escape_header(code as u128),
            LinkCodec::Float64 { n } => {
                let mut h = vec![0u8; 8 * n];
                h[..8].copy_from_slice(&(F64_ESCAPE | code as u64).to_be_bytes());
                h
            }
        };
        if !self.compact(k) {
            h.push(kind.code());
        }
        h
    }

    /// A stream state as a control frame at position k.
    pub fn encode_state(&self, k: u64, kind: Control, s: &StreamState) -> Vec<u8> {
        assert_eq!(s.xhat.len(), self.n, "a stream state has n values");
        let mut out = self.header(k, kind);
        out.extend_from_slice(&s.next_k.to_be_bytes());
        out.extend_from_slice(&s.epoch.k0.to_be_bytes());
        out.extend_from_slice(&s.epoch.scale.to_bits().to_be_bytes());
        for v in &s.xhat {
            out.extend_from_slice(&v.to_bits().to_be_bytes());
        }
        out
    }

    /// The end of the stream at position k.
    pub fn encode_end(&self, k: u64) -> Vec<u8> {
        self.header(k, Control::End)
    }

    /// What the stream puts on the line beside its data frames in steady state, for a channel's
    /// model: its tags, every `tag_every` positions (0: untagged).
    pub fn framing(&self, tag_every: u64) -> crate::core::channel::Framing {
        let tagged = tag_every > 0 && self.tag_len > 0;
        crate::core::channel::Framing {
            frame_bytes: [self.frame_len(0) as u64, self.frame_len(1) as u64],
            tag_every: if tagged { tag_every } else { 0 },
            tag_bytes: if tagged { (self.header(1, Control::Tag).len() + self.tag_len) as u64 } else { 0 },
        }
    }

    /// A tag as a control frame at position k.
    pub fn encode_tag(&self, k: u64, tag: &[u8]) -> Vec<u8> {
        assert_eq!(tag.len(), self.tag_len, "tags have the run's tag length");
        let mut out = self.header(k, Control::Tag);
        out.extend_from_slice(tag);
        out
    }

    /// None for a data frame; the control kind and the header's length for a control frame.
    fn classify(&self, k: u64, bytes: &[u8]) -> Result<Option<(Control, usize)>, WireError> {
        let len = self.frame_len(k);
        let code = match &self.codec {
            LinkCodec::Quantized { first, rest, .. } => {
                let p = if k == 0 { first } else { rest };
                let (v, range) = p.first_chunk(&bytes[..len]);
                if v < range {
                    return Ok(None);
                }
                v - range
            }
            LinkCodec::Float64 { .. } => {
                let first = u64::from_be_bytes(bytes[..8].try_into().expect("8 bytes"));
                if first & !0xFFFF_FFFF != F64_ESCAPE {
                    return Ok(None);
                }
                (first & 0xFFFF_FFFF) as u128
            }
        };
        if !self.padding_is_zero(k, &bytes[..len]) {
            return Err(WireError::Padding { k });
        }
        if self.compact(k) {
            let kind = Control::from_code(code).ok_or(WireError::UnknownControl { k, code })?;
            return Ok(Some((kind, len)));
        }
        if code != 0 {
            return Err(WireError::UnknownControl { k, code });
        }
        match bytes.get(len) {
            None => Err(WireError::Truncated { k, need: len + 1, got: bytes.len() }),
            Some(&b) => Control::from_code(b as u128).map(|c| Some((c, len + 1))).ok_or(WireError::UnknownControl { k, code: b as u128 }),
        }
    }

    /// A control header carries nothing but its code: every bit after the first chunk is zero.
    fn padding_is_zero(&self, k: u64, header: &[u8]) -> bool {
        match &self.codec {
            LinkCodec::Quantized { first, rest, .. } => {
                let p = if k == 0 { first } else { rest };
                let (v, range) = p.first_chunk(header);
                p.escape_header(v - range) == header
            }
            LinkCodec::Float64 { .. } => header[8..].iter().all(|&b| b == 0),
        }
    }

    fn decode_state(&self, k: u64, kind: Control, body: &[u8]) -> Result<StreamState, WireError> {
        let word = |i: usize| u64::from_be_bytes(body[8 * i..8 * i + 8].try_into().expect("8 bytes"));
        let s = StreamState {
            next_k: word(0),
            epoch: Epoch { k0: word(1), scale: f64::from_bits(word(2)) },
            xhat: (0..self.n).map(|i| f64::from_bits(word(3 + i))).collect(),
        };
        let bad = |why: String| Err(WireError::BadState { kind: kind.name(), k, why });
        let want = match kind {
            Control::Refresh => s.next_k == k + 1,
            Control::Repair => s.next_k == k,
            // Also backwards: a reader whose copy ran ahead of the sender's stream (frames forged
            // in and never proven, or a dead process's last frames its rebuilt owner does not
            // have) is set back to it. The tag right after the state proves it.
            _ => true,
        };
        // A position with no next one (a forged u64::MAX) would overflow the reader's count.
        if !want || s.next_k >= u64::MAX / 2 {
            return bad(format!("it moves the stream to k = {}", s.next_k));
        }
        if !(s.epoch.scale.is_finite() && s.epoch.scale >= 0.0) || s.epoch.k0 > s.next_k {
            return bad(format!("epoch ({}, {}) is not a zoom-in start", s.epoch.k0, s.epoch.scale));
        }
        if s.xhat.iter().any(|v| !v.is_finite()) {
            return bad("x_hat has a value that is not finite".into());
        }
        Ok(s)
    }
}

/// Reads a stream item by item, tracking its position. Bytes go in as they arrive; the buffer
/// never needs more than [`Wire::max_item`] bytes.
#[derive(Debug)]
pub struct StreamReader {
    wire: Wire,
    k: u64,
    /// Bytes read, of which the first `start` are consumed (compacted only when it pays).
    buf: Vec<u8>,
    start: usize,
}

impl StreamReader {
    /// A reader for a stream whose next item is at position `k`.
    pub fn new(wire: Wire, k: u64) -> Self {
        let cap = 2 * wire.max_item();
        Self { wire, k, buf: Vec::with_capacity(cap), start: 0 }
    }

    pub fn position(&self) -> u64 {
        self.k
    }

    /// How many more bytes it may take now: reads never grow the buffer past one item.
    pub fn room(&self) -> usize {
        self.wire.max_item().saturating_sub(self.buf.len() - self.start).max(1)
    }

    pub fn push(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > self.wire.max_item() {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next whole item, if buffered. `covered` sees the raw bytes of every item but tags and
    /// the end, for the tag's MAC.
    pub fn next(&mut self, mut covered: impl FnMut(&[u8])) -> Result<Option<Item>, WireError> {
        let k = self.k;
        let len = self.wire.frame_len(k);
        let buf = &self.buf[self.start..];
        if buf.len() < len {
            return Ok(None);
        }
        let (item, used) = match self.wire.classify(k, buf) {
            Err(WireError::Truncated { .. }) => return Ok(None),
            Err(e) => return Err(e),
            Ok(None) => {
                self.k += 1;
                (Item::Data { k, bytes: buf[..len].to_vec() }, len)
            }
            Ok(Some((kind, header))) => {
                let need = header + self.wire.body_len(kind);
                if buf.len() < need {
                    return Ok(None);
                }
                let body = &buf[header..need];
                let item = match kind {
                    Control::Tag => Item::Tag { k, tag: body.to_vec() },
                    Control::End => Item::End { k },
                    _ => {
                        let state = self.wire.decode_state(k, kind, body)?;
                        self.k = state.next_k;
                        Item::State { kind, state }
                    }
                };
                (item, need)
            }
        };
        if !matches!(item, Item::Tag { .. } | Item::End { .. }) {
            covered(&buf[..used]);
        }
        self.start += used;
        Ok(Some(item))
    }

    /// Bytes held that are not a whole item yet.
    pub fn pending(&self) -> usize {
        self.buf.len() - self.start
    }

    /// At the end of the stream: a partial item left over is a truncation.
    pub fn finish(&self) -> Result<(), WireError> {
        let got = self.pending();
        if got == 0 {
            Ok(())
        } else {
            Err(WireError::Truncated { k: self.k, need: self.wire.frame_len(self.k).max(got + 1), got })
        }
    }
}

#[cfg(test)]
mod tests;
