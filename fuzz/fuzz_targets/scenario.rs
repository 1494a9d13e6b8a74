//! Scenario parsing and validation: any text must give a scenario or an error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use qnash::scenario::Scenario;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    let _ = Scenario::from_str(&text, "fuzz.toml", &[]);
});
