//! A resumed core: a live core's records fed into a fresh one arrive at the same state.

use super::*;
use crate::net::coordinator::recovery::FaultRecord;

fn reports(core: &CoordinatorCore) -> String {
    let r: Vec<_> = core.telemetry.faults.iter().map(FaultRecord::report).collect();
    serde_json::to_string(&r).expect("fault reports serialise")
}

/// A fresh core fed `records` as a resumed coordinator is.
fn replayed(run: &Run) -> CoordinatorCore {
    let mut fresh = Run::new(config(run.core.cfg.setup.clone(), run.core.cfg.params.clock));
    for e in run.records() {
        fresh.feed(Input::Replay(e));
    }
    fresh.core
}

#[test]
fn a_garbage_fault_lasts_no_time_live_and_after_a_replay_alike() {
    let faults = "[[faults]]\nat = 5\nkind = \"garbage\"\ntarget = 4\nconnections = 3\nseed = 7\n";
    let mut run = Run::new(config(setup(faults), ClockMode::Lockstep));
    run.start();
    run.now = Duration::from_millis(40);
    run.all_done(5);
    let live = &run.core.telemetry.faults[0];
    assert_eq!((live.end_tick, live.end_s), (Some(5), 0.04), "over as it starts");
    let replayed = replayed(&run);
    assert_eq!(reports(&replayed), reports(&run.core), "the same fault report after a resume");
}

#[test]
fn a_replayed_record_arrives_at_the_live_cores_tick_phases_and_fault_records() {
    let faults = "[[faults]]\nat = 5\nkind = \"partition\"\ntarget = [1, 2]\nduration = 0.3\n\
                  [[faults]]\nat = 10\nkind = \"kill\"\ntarget = 3\nduration = 0.3\n";
    let mut run = Run::new(config(setup(faults), ClockMode::Lockstep));
    run.start();
    run.all_done(5);
    run.now = Duration::from_millis(100);
    run.all_done(10);
    let conn = run.conns[2];
    run.feed(Input::Closed { conn, reason: "killed".into() });
    let state =
        |k| crate::player::StreamState { next_k: k, xhat: vec![0.0; 15], epoch: crate::core::quantizer::Epoch { k0: 0, scale: 1.0 } };
    run.register(3, 33);
    for (from, stream) in [(2, 3), (2, 2), (4, 4), (4, 3)] {
        run.say(from, ToCoordinator::StateShare { stream: id(stream), state: state(10), proven: true, proven_to: u64::MAX });
    }
    run.now = Duration::from_millis(200);
    run.say(3, ToCoordinator::Ready { peers: 2 });
    run.all_done(14);
    let mut fresh = replayed(&run);
    assert!(matches!(fresh.stage, Stage::Replaying));
    assert_eq!(fresh.tick(), run.core.next_tick);
    assert_eq!(fresh.tick(), 14);
    assert_eq!(reports(&fresh), reports(&run.core));
    assert_eq!(fresh.telemetry.done, run.core.telemetry.done);
    // Every player is expected back with its state, the restarted one as its new process.
    let phases: Vec<_> = fresh.roster.ids().map(|i| phase_name(&fresh.roster.slot(i).phase)).collect();
    assert_eq!(phases, vec!["resuming"; 5]);
    assert_eq!(fresh.roster.slot(id(3)).incarnation, 33);
    fresh.handle(Input::Resume, Duration::from_millis(300));
    assert!(matches!(fresh.stage, Stage::AwaitResumed));
    assert!(std::iter::from_fn(|| fresh.poll()).any(|o| matches!(o, Output::Record(Entry::Resumed { .. }))));
}
