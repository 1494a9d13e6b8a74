//! A player's handlers under authenticated but hostile input: any control message a coordinator
//! holding the secret could send, and any bytes on its links, in either clock. Nothing may panic
//! or run the player past the run.
#![no_main]

use std::sync::OnceLock;
use std::time::Duration;

use libfuzzer_sys::fuzz_target;
use qnash::net::node::NodeCore;
use qnash::net::proto::{decode, ClockMode, RunParams, ToPlayer};
use qnash::net::wire::{StreamReader, Wire};
use qnash::scenario::{Scenario, Setup};

fn setup() -> &'static Setup {
    static SETUP: OnceLock<Setup> = OnceLock::new();
    SETUP.get_or_init(|| Setup::new(Scenario::load(None, &["run.duration=2".to_string()]).unwrap()).unwrap())
}

fuzz_target!(|data: &[u8]| {
    let Some((&first, mut rest)) = data.split_first() else { return };
    let clock = if first & 1 == 0 { ClockMode::Lockstep } else { ClockMode::Realtime };
    let player = setup().players().into_iter().nth(1).unwrap();
    let (ticks, peers) = (player.config().sampling.ticks, player.config().neighbors.iter().map(|p| p.0).collect::<Vec<_>>());
    let params = RunParams::defaults(clock, 10.0);
    let wire = Wire::new(player.config().codec.clone(), params.tag_bytes as usize);
    let mut readers: Vec<StreamReader> = peers.iter().map(|_| StreamReader::new(wire.clone(), 0)).collect();
    let mut now = tokio::time::Instant::now();
    let mut core = NodeCore::new(player, params, wire, clock == ClockMode::Realtime, now);
    // Chunks: a length byte (high bit: link bytes for the neighbour its next bit names, else a
    // postcard control message), then that many bytes.
    while let Some((&head, tail)) = rest.split_first() {
        let (chunk, tail) = tail.split_at((head as usize & 0x3f).min(tail.len()));
        rest = tail;
        now += Duration::from_millis(1);
        if head & 0x80 == 0 {
            if let Ok(m) = decode::<ToPlayer>(chunk) {
                let _ = core.control(m, now);
            }
        } else {
            let slot = (head as usize >> 6) & 1;
            readers[slot].push(chunk);
            while let Ok(Some(item)) = readers[slot].next(|_| {}) {
                let _ = core.item(peers[slot], item, now);
            }
        }
        while core.pop().is_some() {}
        assert!(core.next_tick() <= ticks);
    }
    let _ = core.close(now);
});
