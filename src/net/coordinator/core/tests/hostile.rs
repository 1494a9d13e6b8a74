//! The core fed anything registered peers can send, in any order and at any times: it never
//! panics, never moves the clock past the run, and once it ended it stays ended.

use proptest::prelude::*;

use super::*;
use crate::core::quantizer::Epoch;
use crate::net::coordinator::hostile::{batch, final_report, id as any_id, tick};
use crate::player::StreamState;

#[derive(Debug, Clone)]
enum Act {
    Register {
        conn: u64,
        id: PlayerId,
        incarnation: u64,
        continuing: Option<(u64, u64)>,
    },
    Say {
        conn: u64,
        msg: ToCoordinator,
    },
    Close {
        conn: u64,
    },
    /// Time goes on by this many ms, then the timer fires.
    Wait {
        ms: u64,
    },
    /// To the core's own next deadline.
    Fire,
}

fn message() -> impl Strategy<Value = ToCoordinator> {
    let state = (tick(), proptest::collection::vec(any::<f64>(), 0..17)).prop_map(|(next_k, xhat)| StreamState {
        next_k,
        xhat,
        epoch: Epoch { k0: 0, scale: 1.0 },
    });
    prop_oneof![
        3 => Just(ToCoordinator::Ready { peers: 2 }),
        4 => batch().prop_map(|b| ToCoordinator::Batch(Box::new(b))),
        2 => (any_id(), state).prop_map(|(stream, state)| ToCoordinator::StateShare { stream, state, proven: true, proven_to: u64::MAX }),
        1 => final_report().prop_map(|f| ToCoordinator::Final(Box::new(f))),
        1 => (any::<u32>(), tick(), proptest::collection::vec(any_id(), 0..4))
            .prop_map(|(seq, done, waiting_on)| ToCoordinator::Alive { seq, done, waiting_on }),
        1 => (any_id(), tick()).prop_map(|(owner, from)| ToCoordinator::CopyReset { owner, from }),
    ]
}

fn act() -> impl Strategy<Value = Act> {
    prop_oneof![
        3 => (0u64..12, any_id(), 0u64..3, proptest::option::of((tick(), tick())))
            .prop_map(|(conn, id, incarnation, continuing)| Act::Register { conn, id, incarnation, continuing }),
        6 => (0u64..12, message()).prop_map(|(conn, msg)| Act::Say { conn, msg }),
        1 => (0u64..12).prop_map(|conn| Act::Close { conn }),
        2 => (0u64..3000).prop_map(|ms| Act::Wait { ms }),
        2 => Just(Act::Fire),
    ]
}

fn input(a: Act) -> Input {
    match a {
        Act::Register { conn, id, incarnation, continuing } => {
            let continuing = continuing.map(|(done, own_next_k)| crate::net::proto::Continuing { done, grant: 0, own_next_k, acked: 0 });
            let reg = Registration {
                version: PROTOCOL_VERSION,
                id,
                listen: "127.0.0.1:9".into(),
                pid: 1,
                nonce: [0; 32],
                incarnation,
                checkpoint: None,
                continuing,
            };
            Input::Registered { conn: ConnId(conn), id, reg: Box::new(reg) }
        }
        Act::Say { conn, msg } => Input::Message { conn: ConnId(conn), msg },
        Act::Close { conn } => Input::Closed { conn: ConnId(conn), reason: "gone".into() },
        Act::Wait { .. } | Act::Fire => Input::Timeout,
    }
}

const FAULTS: &str = "[[faults]]\nat = 3\nkind = \"kill\"\ntarget = 2\nduration = 0.3\n\
                      [[faults]]\nat = 5\nkind = \"partition\"\ntarget = [3, 4]\nduration = 0.3\n";

proptest! {
    #![proptest_config(ProptestConfig::with_cases(160))]

    #[test]
    fn anything_registered_peers_send_never_panics_the_core(
        realtime in any::<bool>(),
        acts in proptest::collection::vec(act(), 0..80),
    ) {
        let clock = if realtime { ClockMode::Realtime } else { ClockMode::Lockstep };
        let mut run = Run::new(config(setup(FAULTS), clock));
        // Mostly a run that got going: every player registered and ready first.
        run.start();
        let ticks = run.core.cfg.setup.sampling().ticks;
        for a in acts {
            match a {
                Act::Wait { ms } => run.now += Duration::from_millis(ms),
                Act::Fire => run.now = run.now.max(run.core.poll_timeout().unwrap_or(run.now)),
                _ => {}
            }
            let ended_before = run.core.is_ended();
            let out = run.feed(input(a));
            prop_assert!(run.core.next_tick <= ticks);
            prop_assert!(run.core.telemetry.done.iter().all(|&d| d <= ticks));
            if ended_before {
                prop_assert!(out.is_empty(), "an ended core does nothing: {:?}", out);
            }
            if run.core.is_ended() {
                prop_assert!(run.core.poll_timeout().is_none());
            }
        }
    }
}
