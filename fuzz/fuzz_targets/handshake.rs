//! Handshake and control-plane parsing: any bytes, with or without a length prefix.
#![no_main]

use libfuzzer_sys::fuzz_target;
use qnash::net::proto::{decode, decode_prefixed, encode, LinkMsg, ToCoordinator, ToPlayer};

fuzz_target!(|data: &[u8]| {
    if let Ok(m) = decode_prefixed::<LinkMsg>(data) {
        // What parses re-encodes to something that parses to the same message.
        assert_eq!(decode_prefixed::<LinkMsg>(&encode(&m)).unwrap(), m);
    }
    let _ = decode_prefixed::<ToPlayer>(data);
    let _ = decode_prefixed::<ToCoordinator>(data);
    let _ = decode::<LinkMsg>(data);
    let _ = decode::<ToCoordinator>(data);
});
