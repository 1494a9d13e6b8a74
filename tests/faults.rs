//! Fault injection over real processes: every fault kind on the paper scenario, alone and together.
//! Each run must complete, converge, end with every decoder copy in agreement, lose and duplicate
//! nothing, and list the fault with a recovery time.

mod common;
use common::faulted::*;
use common::*;

#[test]
fn partition_in_lockstep_is_repaired_and_changes_no_bit() {
    let d = tmpdir("fault-partition");
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("run"), &[], "{at=100,kind=\"partition\",target=[1,2],duration=0.3}");
    survived(&s, &["partition"]);
    assert_eq!(s["final_states"], base["final_states"]);
    assert!(s["faults"][0]["recovery_bits"].as_u64().unwrap() > 0, "a repaired link re-handshakes");
    assert!(s["reconnects"].as_u64().unwrap() >= 1);
    let log = std::fs::read_to_string(d.join("run/logs/player-1.log")).unwrap();
    assert!(log.contains("fault layer: link cut") && log.contains("fault layer: link repaired"));
}

#[test]
fn delay_in_lockstep_changes_no_bit() {
    let d = tmpdir("fault-delay");
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("run"), &[], "{at=50,kind=\"delay\",target=[2,3],duration=0.3,ms=15}");
    survived(&s, &["delay"]);
    assert_eq!(s["final_states"], base["final_states"]);
}

#[test]
fn pause_in_lockstep_holds_the_clock_and_changes_no_bit() {
    let d = tmpdir("fault-pause");
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("run"), &[], "{at=200,kind=\"pause\",target=3,duration=0.4}");
    survived(&s, &["pause"]);
    assert_eq!(s["final_states"], base["final_states"]);
    assert!(s["tick_wall_seconds"].as_f64().unwrap() >= 0.4, "the clock waited for the paused player");
}

#[test]
fn ten_thousand_garbage_connections_are_refused_and_change_no_bit() {
    let d = tmpdir("fault-garbage");
    let args = ["--set", "run.duration=100"];
    let base = sim(&d.join("sim"), &args);
    let s = run(&d.join("run"), &args, "{at=100,kind=\"garbage\",target=4,connections=10000,seed=42}");
    survived(&s, &["garbage"]);
    assert_eq!(s["final_states"], base["final_states"], "garbage changed the result");
    let r = &s["refused"];
    assert_eq!(r["bad_handshakes"].as_u64().unwrap() + r["auth_failures"].as_u64().unwrap(), 10000, "{r}");
    assert!(r["auth_failures"].as_u64().unwrap() > 0, "forged MACs reach the MAC check: {r}");
    assert!(std::fs::read_to_string(d.join("run/logs/player-4.log")).unwrap().contains("refused data connection"));
}

#[test]
fn killed_player_is_rebuilt_from_its_neighbours_in_lockstep() {
    let d = tmpdir("fault-kill");
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("run"), &[], "{at=100,kind=\"kill\",target=5,duration=0.3}");
    survived(&s, &["kill"]);
    let f = &s["faults"][0];
    assert!(f["recovery_bits"].as_u64().unwrap() > 64 * 15, "the rebuilt state crossed the control plane: {f}");
    assert!(f["end_s"].as_f64().unwrap() - f["start_s"].as_f64().unwrap() >= 0.3, "restart after the duration");
    assert_eq!(f["checkpoint"], "none", "it keeps no checkpoint: {f}");
    // The rebuilt x^i is off by at most the quantization error, so the run differs slightly.
    assert_ne!(s["final_states"], base["final_states"]);
    let log = std::fs::read_to_string(d.join("run/logs/player-5.log")).unwrap();
    assert!(log.contains("state rebuilt from the neighbours' copies"), "{log}");
}

#[test]
fn killed_player_rejoins_a_realtime_run() {
    let d = tmpdir("fault-kill-rt");
    let s = run(&d, &["--clock", "realtime", "--time-scale", "10"], "{at=100,kind=\"kill\",target=2,duration=1.0}");
    survived(&s, &["kill"]);
    assert!(s["missing_samples"].as_u64().unwrap() > 0, "the down time is reported, not hidden");
}

#[test]
fn long_realtime_partition_replays_or_resyncs() {
    let d = tmpdir("fault-partition-rt");
    let s = run(&d.join("replay"), &["--clock", "realtime", "--time-scale", "10"], "{at=100,kind=\"partition\",target=[3,4],duration=2.0}");
    survived(&s, &["partition"]);
    assert!(s["messages_replayed"].as_u64().unwrap() > 0);
    let r = run(
        &d.join("resync"),
        &["--clock", "realtime", "--time-scale", "10", "--history", "4"],
        "{at=100,kind=\"partition\",target=[3,4],duration=2.0}",
    );
    survived(&r, &["partition"]);
    assert!(r["resyncs"].as_u64().unwrap() > 0, "a gap longer than the history is resynchronised");
    assert!(r["overhead_bits"]["resync"].as_u64().unwrap() > 0);
}

#[test]
fn several_faults_at_once_in_real_time() {
    let d = tmpdir("fault-combined");
    let faults = "{at=80,kind=\"kill\",target=5,duration=1.0},\
                  {at=90,kind=\"partition\",target=[1,2],duration=1.5},\
                  {at=100,kind=\"delay\",target=[2,3],duration=1.5,ms=150},\
                  {at=110,kind=\"pause\",target=3,duration=1.0},\
                  {at=120,kind=\"garbage\",target=4,connections=300}";
    let s = run(&d, &["--clock", "realtime", "--time-scale", "10"], faults);
    survived(&s, &["kill", "partition", "delay", "pause", "garbage"]);
    assert!(s["refused"]["bad_handshakes"].as_u64().unwrap() > 0);
}

#[test]
fn a_bad_fault_schedule_is_refused_with_its_key() {
    let err = run_err(qnash().args(["run", "--set", "faults=[{at=10,kind=\"partition\",target=[1,3],duration=1.0}]"]));
    assert!(err.contains("faults[0].target") && err.contains("not an edge"), "{err}");
    let err = run_err(qnash().args(["run", "--set", "faults=[{at=10,kind=\"kill\",target=2}]"]));
    assert!(err.contains("faults[0].duration"), "{err}");
    let err = run_err(qnash().args(["run", "--set", "faults=[{at=99999,kind=\"pause\",target=2,duration=1.0}]"]));
    assert!(err.contains("faults[0].at") && err.contains("past"), "{err}");
}

#[test]
fn with_a_checkpoint_a_killed_player_resumes_bit_for_bit() {
    let d = tmpdir("fault-checkpoint");
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("run"), &["--checkpoint"], "{at=100,kind=\"kill\",target=5,duration=0.3}");
    survived(&s, &["kill"]);
    assert_eq!(s["final_states"], base["final_states"], "an exact x^i from disk loses nothing");
    assert_eq!(s["faults"][0]["checkpoint"], "restored", "{}", s["faults"][0]);
    assert!(std::fs::read_to_string(d.join("run/logs/player-5.log")).unwrap().contains("restored from the on-disk checkpoint"));
}
