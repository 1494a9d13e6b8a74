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

/// `qnash run` with `args`, its exit status and summary.json.
fn status_and_summary(dir: &std::path::Path, args: &[&str]) -> (Option<i32>, serde_json::Value) {
    let out = qnash().args(["run", "--quiet"]).args(args).arg("--out").arg(dir).output().unwrap();
    (out.status.code(), json(&dir.join("summary.json")))
}

#[test]
fn a_clock_no_machine_holds_ends_late_with_its_own_exit_status_never_clean() {
    let d = tmpdir("edges-late");
    // 10^7 ticks a second: whatever the machine, the players cannot keep it.
    let (code, s) = status_and_summary(&d.join("fast"), &["--clock", "realtime", "--time-scale", "1000000"]);
    assert_eq!(s["pace"]["held"], false, "{}", s["pace"]);
    assert_ne!(s["verdict"], "clean");
    if s["verdict"] == "late" {
        assert_eq!(code, Some(5), "late exits 5");
        let why = s["verdict_reasons"].to_string();
        assert!(why.contains("the clock was not held") && why.contains("achieved"), "{why}");
    } else {
        // Copies the audit could not check, or that diverged, come first: never clean either.
        assert!(matches!(code, Some(3 | 4)), "{code:?} {}", s["verdict"]);
    }
    assert_eq!(s["audit"]["unverifiable"].as_u64().unwrap() > 0, s["verdict_reasons"].to_string().contains("unverifiable"));
}

/// Stops `pid` for `seconds` of wall time.
fn stop_for(pid: i32, seconds: f64) {
    // SAFETY: signals to the run's own launcher process, which this test started.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    std::thread::sleep(std::time::Duration::from_secs_f64(seconds));
    unsafe { libc::kill(pid, libc::SIGCONT) };
}

#[test]
fn a_stopped_coordinator_is_reported_as_its_own_stall_late_in_real_time_and_never_blamed_on_a_player() {
    let d = tmpdir("edges-stall");
    // Real time: 3 s of a 4 s run without ticks is a clock not held.
    let (child, info) = start(&d.join("realtime"), &["--clock", "realtime", "--time-scale", "10", "--wait-bound", "2"]);
    std::thread::sleep(std::time::Duration::from_millis(300));
    stop_for(info["coordinator_pid"].as_i64().unwrap() as i32, 3.0);
    let out = child.wait_with_output().unwrap();
    let s = json(&d.join("realtime/summary.json"));
    assert_eq!(s["verdict"], "late", "{}", s["verdict_reasons"]);
    assert_eq!(out.status.code(), Some(5));
    let stall = &s["coordinator_stalls"][0];
    assert!(stall["seconds"].as_f64().unwrap() >= 2.5, "{}", s["coordinator_stalls"]);
    assert!(s["verdict_reasons"].to_string().contains("the coordinator's process stalled"), "{}", s["verdict_reasons"]);
    // Lockstep: a stop longer than --wait-bound blames nobody, and the run stays bit-identical.
    let (child, info) = start(&d.join("lockstep"), &["--wait-bound", "1", "--set", "run.duration=4000"]);
    std::thread::sleep(std::time::Duration::from_millis(300));
    stop_for(info["coordinator_pid"].as_i64().unwrap() as i32, 2.5);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let s = json(&d.join("lockstep/summary.json"));
    assert_eq!(s["verdict"], "clean", "{}", s["verdict_reasons"]);
    assert!(s["coordinator_stalls"][0]["seconds"].as_f64().unwrap() >= 2.0, "{}", s["coordinator_stalls"]);
    let base = sim(&d.join("sim"), &["--set", "run.duration=4000"]);
    assert_eq!(s["final_states"], base["final_states"]);
}
