use proptest::prelude::*;

use super::*;
use crate::core::codec::Packer;
use crate::core::quantizer::Schedule;
use crate::core::rng::SplitMix64;

fn quantized(n: usize, levels: u32, l0: u32) -> LinkCodec {
    let schedule = Schedule { scale0: 1.0, decay: 0.1, period: 0.1, levels, initial_levels: l0 };
    LinkCodec::Quantized { schedule, first: Packer::new(n, l0), rest: Packer::new(n, levels) }
}

fn state(next_k: u64, n: usize, rng: &mut SplitMix64) -> StreamState {
    StreamState { next_k, xhat: (0..n).map(|_| rng.next_f64() * 40.0 - 20.0).collect(), epoch: Epoch { k0: next_k / 2, scale: 0.5 } }
}

/// A random stream of `len` items that a sender could produce, and its bytes.
fn stream(wire: &Wire, len: usize, seed: u64) -> (Vec<Item>, Vec<u8>) {
    let mut rng = SplitMix64::new(seed);
    let (mut items, mut bytes, mut k) = (Vec::new(), Vec::new(), 0u64);
    for _ in 0..len {
        let item = match rng.next_u64() % 7 {
            6 => Item::End { k },
            0 => Item::Tag { k, tag: (0..wire.tag_len()).map(|_| rng.next_u64() as u8).collect() },
            1 => Item::State { kind: Control::Refresh, state: state(k + 1, wire.n, &mut rng) },
            2 => Item::State { kind: Control::Resync, state: state(k + rng.next_u64() % 5, wire.n, &mut rng) },
            3 => Item::State { kind: Control::Repair, state: state(k, wire.n, &mut rng) },
            _ => {
                let frame = match wire.codec() {
                    LinkCodec::Quantized { first, rest, .. } => {
                        let p = if k == 0 { first } else { rest };
                        let l = p.levels() as i64;
                        p.encode(&(0..p.symbols()).map(|_| ((rng.next_u64() % (2 * l as u64 + 1)) as i64 - l) as i32).collect::<Vec<_>>())
                    }
                    LinkCodec::Float64 { n } => crate::core::codec::encode_f64(&(0..*n).map(|_| rng.next_f64()).collect::<Vec<_>>()),
                };
                Item::Data { k, bytes: frame }
            }
        };
        bytes.extend(match &item {
            Item::Data { bytes, .. } => bytes.clone(),
            Item::Tag { k, tag } => wire.encode_tag(*k, tag),
            Item::End { k } => wire.encode_end(*k),
            Item::State { kind, state } => wire.encode_state(k, *kind, state),
        });
        k = match &item {
            Item::Data { .. } => k + 1,
            Item::State { state, .. } => state.next_k,
            Item::Tag { .. } | Item::End { .. } => k,
        };
        items.push(item);
    }
    (items, bytes)
}

/// Feeds `bytes` in chunks of the given sizes (cycled) and collects every item.
fn read_all(wire: &Wire, bytes: &[u8], chunks: &[usize]) -> (Result<Vec<Item>, WireError>, StreamReader) {
    let mut r = StreamReader::new(wire.clone(), 0);
    let mut out = Vec::new();
    let mut at = 0;
    for c in chunks.iter().cycle() {
        if at >= bytes.len() {
            break;
        }
        let end = (at + c.max(&1)).min(bytes.len());
        r.push(&bytes[at..end]);
        at = end;
        loop {
            match r.next(|_| {}) {
                Ok(Some(i)) => out.push(i),
                Ok(None) => break,
                Err(e) => return (Err(e), r),
            }
        }
    }
    (Ok(out), r)
}

fn wires() -> Vec<Wire> {
    vec![
        Wire::new(quantized(15, 1, 2), 4),
        Wire::new(quantized(1, 1, 1), 4),  // one spare value: the kind travels in a byte
        Wire::new(quantized(3, 2, 3), 2),  // 125 of 128: three spare values, fewer than the kinds
        Wire::new(quantized(40, 7, 9), 8), // several chunks
        Wire::new(LinkCodec::Float64 { n: 3 }, 4),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(300))]

    #[test]
    fn any_interleaving_decodes_to_the_same_sequence(w in 0usize..5, len in 0usize..60, seed in any::<u64>(), chunks in proptest::collection::vec(1usize..40, 1..8)) {
        let wire = &wires()[w];
        let (items, bytes) = stream(wire, len, seed);
        let (got, r) = read_all(wire, &bytes, &chunks);
        prop_assert_eq!(got.unwrap(), items);
        prop_assert!(r.finish().is_ok());
    }

    #[test]
    fn truncation_at_any_byte_is_detected(w in 0usize..5, len in 1usize..30, seed in any::<u64>(), cut in any::<u64>()) {
        let wire = &wires()[w];
        let (items, bytes) = stream(wire, len, seed);
        let cut = (cut % bytes.len() as u64) as usize;
        let (got, r) = read_all(wire, &bytes[..cut], &[7]);
        let got = got.unwrap();
        prop_assert!(got.len() < items.len() || cut == bytes.len());
        prop_assert_eq!(&items[..got.len()], &got[..]);
        // The bytes of the cut item are held, and reported as a truncation at the end.
        let boundary = got.len() < items.len() && r.pending() == 0;
        let truncated = matches!(r.finish(), Err(WireError::Truncated { .. }));
        prop_assert!(boundary || truncated, "a cut inside an item is reported");
    }

    #[test]
    fn arbitrary_bytes_never_panic_and_never_overfill(w in 0usize..5, bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        let wire = &wires()[w];
        let mut r = StreamReader::new(wire.clone(), 0);
        'feed: for b in bytes.chunks(13) {
            r.push(b);
            loop {
                match r.next(|_| {}) {
                    Ok(Some(_)) => {}
                    Ok(None) => break,
                    // A bad stream is closed by its reader; nothing more is fed.
                    Err(_) => break 'feed,
                }
            }
            prop_assert!(r.pending() < wire.max_item() + 13, "buffer grew past one item");
        }
    }
}

#[test]
fn a_spare_value_that_names_no_kind_is_refused() {
    let wire = Wire::new(quantized(15, 1, 2), 4);
    let LinkCodec::Quantized { rest, .. } = wire.codec() else { unreachable!() };
    let mut r = StreamReader::new(wire.clone(), 1);
    r.push(&rest.escape_header(9));
    assert_eq!(r.next(|_| {}), Err(WireError::UnknownControl { k: 1, code: 9 }));
    // Extended form: the byte after the one escape value names the kind.
    let tiny = Wire::new(quantized(1, 1, 1), 4);
    let mut r = StreamReader::new(tiny, 3);
    r.push(&[0b1100_0000, 17]);
    assert_eq!(r.next(|_| {}), Err(WireError::UnknownControl { k: 3, code: 17 }));
}

#[test]
fn a_control_header_with_other_bits_set_is_refused() {
    // 27 values in 5 bits of one byte: three bits of padding after the chunk.
    let wire = Wire::new(quantized(3, 1, 2), 4);
    let mut h = wire.encode_tag(5, &[1, 2, 3, 4]);
    h[0] |= 1;
    let mut r = StreamReader::new(wire, 5);
    r.push(&h);
    assert_eq!(r.next(|_| {}), Err(WireError::Padding { k: 5 }));
}

#[test]
fn states_that_move_the_stream_the_wrong_way_are_refused() {
    let wire = Wire::new(quantized(15, 1, 2), 4);
    let mut rng = SplitMix64::new(1);
    for (kind, next_k) in [(Control::Refresh, 5), (Control::Repair, 6), (Control::Resync, u64::MAX - 1)] {
        let mut r = StreamReader::new(wire.clone(), 5);
        r.push(&wire.encode_state(5, kind, &state(next_k, 15, &mut rng)));
        assert!(matches!(r.next(|_| {}), Err(WireError::BadState { .. })), "{kind:?} to {next_k}");
    }
    // A resync may set a copy that ran ahead of its sender back: the reader goes back with it.
    let mut r = StreamReader::new(wire.clone(), 5);
    r.push(&wire.encode_state(5, Control::Resync, &state(3, 15, &mut rng)));
    assert!(matches!(r.next(|_| {}), Ok(Some(Item::State { kind: Control::Resync, ref state })) if state.next_k == 3));
    assert_eq!(r.position(), 3);
    let mut nan = state(5, 15, &mut rng);
    nan.xhat[3] = f64::NAN;
    let mut r = StreamReader::new(wire.clone(), 5);
    r.push(&wire.encode_state(5, Control::Repair, &nan));
    assert!(matches!(r.next(|_| {}), Err(WireError::BadState { .. })));
}

#[test]
fn data_frames_keep_their_size_and_tags_cost_a_header_plus_the_tag() {
    let wire = Wire::new(quantized(15, 1, 2), 4);
    assert_eq!(wire.frame_len(1), 3, "the paper's 24 bits");
    assert_eq!(wire.encode_tag(1, &[0; 4]).len(), 3 + 4);
    let mut covered = Vec::new();
    let mut r = StreamReader::new(wire.clone(), 1);
    r.push(&[0, 0, 1]);
    r.push(&wire.encode_tag(2, &[9; 4]));
    while r.next(|b| covered.extend_from_slice(b)).unwrap().is_some() {}
    assert_eq!(covered, vec![0, 0, 1], "a tag covers the items before it, not itself");
}
