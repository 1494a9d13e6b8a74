//! The edges of a run, where verdicts used to be untrue: a kill before the first frame, faults
//! at the last ticks, a clock the machine cannot hold, and a stalled coordinator. Each run ends
//! with the verdict its measured facts support.

mod common;
use common::faulted::*;
use common::*;

const KILL_AT_0: &str = "{at=0,kind=\"kill\",target=1,duration=0.3}";

#[test]
fn a_player_killed_before_its_first_frame_restarts_from_its_exact_initial_estimate() {
    let d = tmpdir("edges-tick0");
    for (tag, args) in [
        ("ring", vec!["--checkpoint"]),
        ("star", vec!["--set", "graph.kind=\"star\""]),
        ("f64", vec!["--checkpoint", "--set", "run.mode=\"sampled-f64\""]),
    ] {
        let sim_args: Vec<&str> = args.iter().copied().filter(|a| *a != "--checkpoint").collect();
        let base = sim(&d.join(format!("{tag}-sim")), &sim_args);
        let s = run(&d.join(tag), &args, KILL_AT_0);
        // The star does not converge within the paper's run; equality with qnash sim is the test.
        assert_eq!(s["verdict"], "clean", "{tag}: {}", s["verdict_reasons"]);
        assert_eq!(s["decoder_agreement"], 1.0, "{tag}");
        assert_eq!(s["initial_error"], base["initial_error"], "{tag}: the t = 0 row is the scenario's");
        assert_eq!(s["final_states"], base["final_states"], "{tag}");
        let a = std::fs::read(d.join(tag).join("trajectory.csv")).unwrap();
        let b = std::fs::read(d.join(format!("{tag}-sim")).join("trajectory.csv")).unwrap();
        assert!(a == b, "{tag}: trajectory.csv differs from qnash sim's");
    }
}

/// One fault of every kind that takes a duration, each running to the run's last tick (39.9 s).
const TO_THE_LAST_TICK: &str = "{at=390,kind=\"partition\",target=[1,2],duration=0.9},\
{at=390,kind=\"delay\",target=[2,3],duration=0.5,ms=400},\
{at=391,kind=\"pause\",target=3,duration=0.8},\
{at=392,kind=\"kill\",target=4,duration=0.7}";

#[test]
fn faults_that_end_at_the_last_tick_are_waited_out_in_both_clocks() {
    let d = tmpdir("edges-last-tick");
    for (tag, args) in [("lockstep", vec![]), ("realtime", vec!["--clock", "realtime", "--time-scale", "10"])] {
        let s = run(&d.join(tag), &args, TO_THE_LAST_TICK);
        survived(&s, &["partition", "delay", "pause", "kill"]);
    }
}

#[test]
fn a_fault_of_any_kind_that_outlasts_the_last_tick_is_refused_up_front() {
    let d = tmpdir("edges-outlast");
    for (fault, key) in [
        ("{at=390,kind=\"partition\",target=[1,2],duration=1.0}", "faults[0].duration"),
        ("{at=390,kind=\"delay\",target=[2,3],duration=0.5,ms=500}", "faults[0].ms"),
        ("{at=399,kind=\"delay\",target=[2,3],duration=0.1,ms=1}", "faults[0].duration"),
        ("{at=391,kind=\"pause\",target=3,duration=0.9}", "faults[0].duration"),
        ("{at=392,kind=\"kill\",target=4,duration=0.8}", "faults[0].duration"),
        ("{at=395,kind=\"kill\",target=\"coordinator\",duration=0.5}", "faults[0].duration"),
    ] {
        let out = d.join("never-written");
        let err = run_err(qnash().args(["run", "--quiet", "--set", &format!("faults=[{fault}]")]).arg("--out").arg(&out));
        assert!(err.contains(key) && err.contains("after the run's last tick at 39.900 s"), "{fault}: {err}");
        assert!(!out.exists(), "{fault}: refused before anything started");
    }
}
