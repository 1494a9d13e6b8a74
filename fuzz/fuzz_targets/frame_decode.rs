//! Frame decoding: any bytes, any (n, L). Decoding must not panic, must never yield a symbol
//! outside -L..=L, and whatever decodes must re-encode to the same bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use qnash::core::codec::Packer;

fuzz_target!(|data: &[u8]| {
    if data.len() < 4 {
        return;
    }
    let levels = 1 + u16::from_le_bytes([data[0], data[1]]) as u32 % 1000;
    let n = 1 + u16::from_le_bytes([data[2], data[3]]) as usize % 300;
    let p = Packer::new(n, levels);
    if let Ok(symbols) = p.decode(&data[4..]) {
        assert!(symbols.iter().all(|s| s.unsigned_abs() <= levels));
        assert_eq!(p.encode(&symbols), &data[4..]);
    }
});
