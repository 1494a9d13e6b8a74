use proptest::prelude::*;
use sha2::{Digest, Sha256};

use super::*;
use crate::core::quantizer::Epoch;
use crate::scenario::faults::CheckpointDamage;

const DIGEST: &str = "3f1c0e5b9a7d2c4e6f8091a2b3c4d5e6f708192a3b4c5d6e7f8091a2b3c4d5e6";

fn id(n: u32) -> PlayerId {
    PlayerId::from_number(n).unwrap()
}

fn sample(n: usize) -> Checkpoint {
    let x: Vec<f64> = (0..n).map(|i| 0.25 + i as f64 / 7.0).collect();
    let xhat = x.iter().map(|v| v - 1e-3).collect();
    Checkpoint { id: id(2), x, time: 10.1, own: StreamState { next_k: 101, xhat, epoch: Epoch { k0: 0, scale: 0.8 } } }
}

/// The checksum of a file whose content was changed on purpose, made valid again.
fn reseal(mut bytes: Vec<u8>) -> Vec<u8> {
    let body = bytes.len() - 32;
    let sum = Sha256::digest(&bytes[..body]);
    bytes[body..].copy_from_slice(&sum);
    bytes
}

#[test]
fn a_checkpoint_reads_back_exactly_and_its_length_follows_from_its_dimension() {
    for n in [0, 1, 15] {
        let c = sample(n);
        let bytes = encode(&c, DIGEST);
        assert_eq!(bytes.len(), 17 + DIGEST.len() + 32 + 16 * n + 32);
        assert_eq!(decode(&bytes, id(2), DIGEST), Ok(c));
    }
}

#[test]
fn every_single_byte_flip_is_refused_and_outside_the_framing_it_is_the_checksum() {
    let bytes = encode(&sample(15), DIGEST);
    for i in 0..bytes.len() {
        for mask in [0x01u8, 0x80, 0xff] {
            let mut b = bytes.clone();
            b[i] ^= mask;
            let e = decode(&b, id(2), DIGEST).expect_err("a flipped byte is refused");
            // Magic, version, dimension and the digest's length frame the file; the rest is sealed.
            if i >= 12 && i != 16 {
                assert_eq!(e, CheckpointError::Checksum, "byte {i}");
            }
        }
    }
}

#[test]
fn another_version_player_or_run_is_refused_by_name() {
    let bytes = encode(&sample(3), DIGEST);
    let mut v2 = bytes.clone();
    v2[4..8].copy_from_slice(&2u32.to_be_bytes());
    assert_eq!(decode(&reseal(v2), id(2), DIGEST), Err(CheckpointError::Version { found: 2, expect: VERSION }));
    assert_eq!(decode(&bytes, id(3), DIGEST), Err(CheckpointError::AnotherPlayer { found: 2 }));
    let e = decode(&bytes, id(2), "another digest").unwrap_err();
    assert_eq!(e, CheckpointError::AnotherRun { found: "3f1c0e5b9a7d2c4e…".into() });
    assert!(e.to_string().starts_with("another run's"), "{e}");
    // The files of the format before this one: postcard, no magic.
    assert_eq!(decode(&[0, 0, 0, 9, 1, 2, 3, 4, 5, 6, 7, 8, 9], id(2), DIGEST), Err(CheckpointError::NotACheckpoint));
}

#[test]
fn every_truncation_is_refused_as_truncated_and_a_longer_file_too() {
    let bytes = encode(&sample(15), DIGEST);
    for len in 0..bytes.len() {
        let e = decode(&bytes[..len], id(2), DIGEST).unwrap_err();
        assert!(matches!(e, CheckpointError::Truncated { len: l, .. } if l == len as u64), "at {len}: {e}");
    }
    let mut longer = bytes.clone();
    longer.push(0);
    assert!(matches!(decode(&longer, id(2), DIGEST), Err(CheckpointError::Trailing { .. })));
}

#[test]
fn a_header_claiming_a_huge_dimension_or_a_huge_file_is_refused_before_reading_values() {
    let mut bytes = encode(&sample(1), DIGEST);
    bytes[8..12].copy_from_slice(&u32::MAX.to_be_bytes());
    let need = 17 + DIGEST.len() as u64 + 64 + 16 * u32::MAX as u64;
    assert_eq!(decode(&bytes, id(2), DIGEST), Err(CheckpointError::Truncated { len: bytes.len() as u64, need }));
    let huge = vec![0u8; MAX_FILE + 1];
    assert_eq!(decode(&huge, id(2), DIGEST), Err(CheckpointError::TooLarge { len: MAX_FILE as u64 + 1, cap: MAX_FILE as u64 }));
}

#[test]
fn a_restart_takes_x_only_from_a_checkpoint_at_its_rejoin_s_stream_state() {
    let c = sample(4);
    let own = c.own.clone();
    assert_eq!(Found::Valid(c.clone()).restore(&own, 4, true), (Some(c.x.clone()), CheckpointOutcome::Restored));
    // No copy was left to check it: restored, and said so.
    assert_eq!(Found::Valid(c.clone()).restore(&own, 4, false), (Some(c.x.clone()), CheckpointOutcome::Unchecked));
    let mut later = own.clone();
    later.next_k += 1;
    let stale = CheckpointError::Stale { have: 101, want: 102 };
    assert_eq!(Found::Valid(c.clone()).restore(&later, 4, true), (None, CheckpointOutcome::Refused(stale)));
    let mut moved = own.clone();
    moved.xhat[0] += 1.0;
    let (x, o) = Found::Valid(c.clone()).restore(&moved, 4, true);
    assert!(x.is_none() && o.to_string() == "refused: stale: its stream state at position 101 is not the one the rejoin has", "{o}");
    let (x, o) = Found::Valid(c).restore(&own, 5, true);
    assert_eq!((x, o), (None, CheckpointOutcome::Refused(CheckpointError::Dimension { found: 4, expect: 5 })));
    assert_eq!(Found::Absent.restore(&own, 4, true), (None, CheckpointOutcome::None));
    let (x, o) = Found::Refused(CheckpointError::Checksum).restore(&own, 4, true);
    assert!(x.is_none() && o.to_string() == "refused: checksum mismatch", "{o}");
}

#[test]
fn load_reads_what_store_wrote_and_refuses_what_is_not_a_sound_file() {
    let dir = std::env::temp_dir().join(format!("qnash-ckpt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    assert_eq!(load(&dir, id(2), DIGEST), Found::Absent);
    store(&dir, &sample(15), DIGEST);
    assert_eq!(load(&dir, id(2), DIGEST), Found::Valid(sample(15)));
    assert_eq!(load(&dir, id(2), "other"), Found::Refused(CheckpointError::AnotherRun { found: "3f1c0e5b9a7d2c4e…".into() }));
    // Only one byte past the cap is read.
    std::fs::write(path(&dir, id(2)), vec![7u8; 3 * MAX_FILE]).unwrap();
    let too_large = CheckpointError::TooLarge { len: MAX_FILE as u64 + 1, cap: MAX_FILE as u64 };
    assert_eq!(load(&dir, id(2), DIGEST), Found::Refused(too_large));
    std::fs::remove_file(path(&dir, id(2))).unwrap();
    std::fs::create_dir(path(&dir, id(2))).unwrap();
    assert!(matches!(load(&dir, id(2), DIGEST), Found::Refused(CheckpointError::Unreadable { .. })));
    std::fs::remove_dir_all(&dir).unwrap();
}

fn checkpoint() -> impl Strategy<Value = Checkpoint> {
    (1u32..2000, proptest::collection::vec(any::<f64>(), 0..20), any::<f64>(), any::<u64>(), any::<u64>(), any::<f64>()).prop_map(
        |(n, x, time, next_k, k0, scale)| {
            let xhat = x.iter().rev().copied().collect();
            Checkpoint { id: id(n), x, time, own: StreamState { next_k, xhat, epoch: Epoch { k0, scale } } }
        },
    )
}

proptest! {
    #[test]
    fn any_checkpoint_round_trips_and_any_flip_of_it_is_refused(c in checkpoint(), at in any::<usize>(), mask in 1u8..) {
        let bytes = encode(&c, DIGEST);
        let back = decode(&bytes, c.id, DIGEST).unwrap();
        // Bit for bit, NaNs included.
        prop_assert_eq!(encode(&back, DIGEST), bytes.clone());
        let mut b = bytes.clone();
        let at = at % b.len();
        b[at] ^= mask;
        prop_assert!(decode(&b, c.id, DIGEST).is_err(), "flip at {} by {:#x} accepted", at, mask);
    }

    #[test]
    fn arbitrary_bytes_after_a_valid_header_never_panic_the_decoder(tail in proptest::collection::vec(any::<u8>(), 0..700)) {
        let mut bytes = b"QNCK".to_vec();
        bytes.extend_from_slice(&VERSION.to_be_bytes());
        bytes.extend_from_slice(&tail);
        let _ = decode(&bytes, id(1), DIGEST);
        let _ = decode(&tail, id(1), DIGEST);
    }
}

#[test]
fn each_damage_on_purpose_is_refused_for_the_reason_it_names() {
    let c = sample(15);
    let bytes = encode(&c, DIGEST);
    let refusal = |how| {
        let damaged = damage(bytes.clone(), how).unwrap();
        let found = decode(&damaged, id(2), DIGEST).map_or_else(Found::Refused, Found::Valid);
        found.restore(&c.own, 15, true).1
    };
    let refused = CheckpointOutcome::Refused;
    assert_eq!(refusal(CheckpointDamage::Flip), refused(CheckpointError::Checksum));
    // Two kills that each damage a file nobody rewrote between them leave it damaged (a flip
    // by XOR undid itself, and the second restart restored a sound checkpoint).
    let twice = damage(damage(bytes.clone(), CheckpointDamage::Flip).unwrap(), CheckpointDamage::Flip).unwrap();
    assert_eq!(decode(&twice, id(2), DIGEST).map(|_| ()), Err(CheckpointError::Checksum));
    assert_eq!(
        refusal(CheckpointDamage::Truncate),
        refused(CheckpointError::Truncated { len: bytes.len() as u64 / 2, need: bytes.len() as u64 })
    );
    assert_eq!(refusal(CheckpointDamage::Stale), refused(CheckpointError::Stale { have: 100, want: 101 }));
    assert!(matches!(refusal(CheckpointDamage::Foreign), CheckpointOutcome::Refused(CheckpointError::AnotherRun { .. })));
    // Rewriting needs a sound file.
    assert_eq!(
        damage(bytes[..40].to_vec(), CheckpointDamage::Stale),
        Err(CheckpointError::Truncated { len: 40, need: bytes.len() as u64 })
    );
}
