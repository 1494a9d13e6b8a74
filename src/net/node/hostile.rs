//! An authenticated but hostile coordinator and neighbours: arbitrary control messages and link
//! items, as a peer holding the secret can send them, fed to one player's sans-IO [`NodeCore`]
//! in both clocks. Nothing may panic or run past the run (a tick, an end or a state far in the
//! future would integrate for as long as it says).

use std::time::Duration;

use proptest::prelude::*;
use tokio::time::Instant;

use super::machine::NodeCore;
use crate::core::id::PlayerId;
use crate::core::quantizer::Epoch;
use crate::net::proto::{ClockMode, LinkFault, Refusal, RunParams, ToPlayer};
use crate::net::wire::{Control, Item, Wire};
use crate::player::StreamState;
use crate::scenario::{Scenario, Setup};

const TICKS: u64 = 20;

fn id() -> impl Strategy<Value = PlayerId> {
    prop_oneof![4 => 1u32..=6, 1 => 1u32..].prop_map(|n| PlayerId::from_number(n).expect("ids from 1"))
}

fn tick() -> impl Strategy<Value = u64> {
    prop_oneof![4 => 0..TICKS + 3, 1 => any::<u64>()]
}

fn duration() -> impl Strategy<Value = Duration> {
    prop_oneof![3 => (0u64..3, 0u32..1_000_000_000), 1 => (any::<u64>(), 0u32..1_000_000_000)].prop_map(|(s, n)| Duration::new(s, n))
}

fn control() -> impl Strategy<Value = ToPlayer> {
    prop_oneof![
        tick().prop_map(|until| ToPlayer::Grant { until }),
        (tick(), duration(), tick(), any::<u32>()).prop_map(|(k, due_in, until, epoch)| ToPlayer::Clock { k, due_in, until, epoch }),
        tick().prop_map(|ticks| ToPlayer::Finish { ticks }),
        id().prop_map(|peer| ToPlayer::ResetLink { peer }),
        (id(), duration()).prop_map(|(peer, lasting)| ToPlayer::LinkFault { peer, fault: LinkFault::Cut { lasting } }),
        (id(), duration(), duration())
            .prop_map(|(peer, hold, lasting)| ToPlayer::LinkFault { peer, fault: LinkFault::Delay { hold, lasting } }),
        id().prop_map(|stream| ToPlayer::ShareState { stream }),
        (id(), ".{0,300}").prop_map(|(peer, addr)| ToPlayer::PeerMoved { peer, addr }),
        id().prop_map(|peer| ToPlayer::Repair { peer }),
        any::<u32>().prop_map(|seq| ToPlayer::Probe { seq }),
        Just(ToPlayer::Refused { code: Refusal::Busy }),
        (any::<[u8; 32]>(), ".{0,80}").prop_map(|(nonce, digest)| ToPlayer::Challenge { version: 4, nonce, digest }),
    ]
}

fn item() -> impl Strategy<Value = Item> {
    let kind = prop_oneof![Just(Control::Refresh), Just(Control::Resync), Just(Control::Repair), Just(Control::Tag), Just(Control::End)];
    let xhat = prop_oneof![4 => Just(15usize), 1 => 0usize..30].prop_flat_map(|n| proptest::collection::vec(any::<f64>(), n));
    let state =
        (tick(), xhat, tick(), any::<f64>()).prop_map(|(next_k, xhat, k0, scale)| StreamState { next_k, xhat, epoch: Epoch { k0, scale } });
    prop_oneof![
        (tick(), proptest::collection::vec(any::<u8>(), 0..8)).prop_map(|(k, bytes)| Item::Data { k, bytes }),
        (kind, state).prop_map(|(kind, state)| Item::State { kind, state }),
        (tick(), proptest::collection::vec(any::<u8>(), 0..8)).prop_map(|(k, tag)| Item::Tag { k, tag }),
        tick().prop_map(|k| Item::End { k }),
    ]
}

/// Player 2 of the paper ring (neighbours 1 and 3), for a run of `TICKS` ticks.
fn core(clock: ClockMode, now: Instant) -> NodeCore {
    let setup = Setup::new(Scenario::load(None, &["run.duration=2".to_string()]).unwrap()).unwrap();
    let player = setup.players().into_iter().nth(1).unwrap();
    let params = RunParams { batch: 4, ..RunParams::defaults(clock, 10.0) };
    let wire = Wire::new(player.config().codec.clone(), params.tag_bytes as usize);
    NodeCore::new(player, params, wire, clock == ClockMode::Realtime, now)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(150))]

    #[test]
    fn hostile_control_and_items_never_panic_a_player_or_run_it_past_the_run(
        realtime in any::<bool>(),
        events in proptest::collection::vec(prop_oneof![control().prop_map(Ok), (id(), item()).prop_map(Err)], 0..40),
    ) {
        let mut now = Instant::now();
        let mut c = core(if realtime { ClockMode::Realtime } else { ClockMode::Lockstep }, now);
        for e in events {
            now += Duration::from_millis(3);
            // Errors are the refusals: the shell ends the player with them.
            let _ = match e {
                Ok(msg) => c.control(msg, now),
                Err((peer, item)) => c.item(peer, item, now),
            };
            while c.pop().is_some() {}
            prop_assert!(c.next_tick() <= TICKS, "ran to tick {}", c.next_tick());
        }
        let closing = c.close(now);
        prop_assert!(closing.own.next_k <= c.player().config().sampling.max_position());
    }
}
