//! The fault schedule at its ticks, and a killed player's rejoin.

use super::*;
use crate::core::quantizer::Epoch;
use crate::net::coordinator::ProcFault;
use crate::player::StreamState;

fn state(next_k: u64) -> StreamState {
    StreamState { next_k, xhat: vec![0.5; 15], epoch: Epoch { k0: 0, scale: 1.0 } }
}

const KILL: &str = "[[faults]]\nat = 10\nkind = \"kill\"\ntarget = 3\nduration = 0.3\n";

#[test]
fn a_kill_goes_to_the_launcher_marks_the_player_dying_and_holds_lockstep() {
    let mut run = Run::new(config(setup(KILL), ClockMode::Lockstep));
    run.start();
    let out = run.all_done(10);
    let kill = ProcFault::Kill { id: id(3), restart_after: Duration::from_millis(30), damage: None };
    assert!(out.contains(&Output::Proc(kill)), "{out:?}");
    assert!(out.contains(&Output::Record(Entry::Fault { index: 0, t: 0.0, tick: 10, coalesced: false })));
    assert_eq!(run.phases()[2], "dying");
    // Its due time is its down time and the wait bound.
    let due = run.core.roster.slot(id(3)).due_back.as_ref().map(|d| d.0);
    assert_eq!(due, Some(Duration::from_millis(30) + Duration::from_secs(5)));
    assert_eq!(grants(&run.all_done(12)), Vec::<u64>::new(), "no grant while a player is down");
}

#[test]
fn a_restarted_player_gathers_its_streams_from_its_neighbours_and_its_kill_ends_when_it_is_back() {
    let mut run = Run::new(config(setup(KILL), ClockMode::Lockstep));
    run.start();
    run.all_done(10);
    let old = run.conns[2];
    run.feed(Input::Closed { conn: old, reason: "killed".into() });
    assert_eq!(run.phases()[2], "down");
    let out = run.register(3, 33);
    let asked: Vec<(PlayerId, PlayerId)> = sent(&run, &out)
        .into_iter()
        .filter_map(|(to, m)| if let ToPlayer::ShareState { stream } = m { Some((to, stream)) } else { None })
        .collect();
    // Its own stream from both neighbours that hold a copy; each neighbour's from its owner.
    assert_eq!(asked, vec![(id(2), id(3)), (id(4), id(3)), (id(2), id(2)), (id(4), id(4))]);
    assert_eq!(run.phases()[2], "rejoining");
    run.say(2, ToCoordinator::StateShare { stream: id(3), state: state(9), proven: true, proven_to: u64::MAX });
    run.say(2, ToCoordinator::StateShare { stream: id(2), state: state(10), proven: true, proven_to: u64::MAX });
    run.say(4, ToCoordinator::StateShare { stream: id(4), state: state(10), proven: true, proven_to: u64::MAX });
    let out = run.say(4, ToCoordinator::StateShare { stream: id(3), state: state(10), proven: true, proven_to: u64::MAX });
    let welcome = sent(&run, &out).into_iter().find_map(|(to, m)| match m {
        ToPlayer::Welcome(w) if to == id(3) => w.recovery,
        _ => None,
    });
    let recovery = welcome.expect("welcomed once every stream is in");
    assert_eq!(recovery.own.next_k, 10, "the copy furthest along wins");
    assert_eq!(recovery.peers.iter().map(|p| p.0).collect::<Vec<_>>(), vec![id(2), id(4)]);
    assert!(sent(&run, &out).iter().any(|(to, m)| *to == id(2) && matches!(m, ToPlayer::PeerMoved { .. })));
    assert!(run.core.telemetry.faults[0].ongoing());
    run.say(3, ToCoordinator::Ready { peers: 2 });
    assert_eq!(run.phases(), vec!["live"; 5]);
    assert_eq!(run.core.telemetry.faults[0].end_tick, Some(10));
    assert!(run.records().iter().any(|e| matches!(e, Entry::Rejoined { tick: 10, .. })));
}
