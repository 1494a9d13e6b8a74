//! The coordinator can die: killed by the schedule (`qnash run` then runs it as its own process)
//! or by hand, it is resumed from its record, the players keep their state and register again,
//! and the run goes on. In lockstep nothing changes by a bit.

mod common;
use common::faulted::*;
use common::*;
use qnash::net::coordinator::Entry;

const KILL: &str = "{at=100,kind=\"kill\",target=\"coordinator\",duration=0.5}";

#[test]
fn a_coordinator_killed_in_lockstep_resumes_and_changes_no_bit() {
    let d = tmpdir("coord-lockstep");
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("run"), &[], KILL);
    survived(&s, &["kill"]);
    assert_eq!(s["faults"][0]["target"], "coordinator");
    assert_eq!(s["final_states"], base["final_states"]);
    assert_eq!(s["missing_samples"], 0, "the batches in flight were sent again");
    let a = std::fs::read(d.join("sim/trajectory.csv")).unwrap();
    let b = std::fs::read(d.join("run/trajectory.csv")).unwrap();
    assert!(a == b, "trajectory.csv is byte-identical to qnash sim's");
    let info = json(&d.join("run/run.json"));
    assert!(info["coordinator_pid"].as_u64().unwrap() != 0);
    let log = std::fs::read_to_string(d.join("run/logs/player-3.log")).unwrap();
    assert!(log.contains("registered again with the coordinator"));
}

/// The long-run case at a length the suite affords: killed at 90% of 2 x 10^4 ticks, after the
/// record started again from a snapshot more than once (its size stays bounded), the resumed
/// coordinator cuts the trajectory back to what its last snapshot vouches for and writes on
/// from the record's tail: every tick exactly once, in either format.
#[test]
fn a_coordinator_killed_late_in_a_long_run_leaves_every_tick_in_the_trajectory_once() {
    let d = tmpdir("coord-long");
    for format in ["csv", "parquet"] {
        let long = ["--set", "run.duration=2000", "--trajectory", format];
        let base = sim(&d.join(format!("sim-{format}")), &long);
        let out = d.join(format!("run-{format}"));
        let s = run(&out, &long, "{at=18000,kind=\"kill\",target=\"coordinator\",duration=0.5}");
        survived(&s, &["kill"]);
        assert_eq!(s["final_states"], base["final_states"]);
        assert_eq!((s["trajectory"]["rows"].as_u64(), s["missing_samples"].as_u64()), (Some(20_001), Some(0)));
        let file = format!("trajectory.{format}");
        let a = std::fs::read(d.join(format!("sim-{format}")).join(&file)).unwrap();
        let b = std::fs::read(out.join(&file)).unwrap();
        assert!(a == b, "{file} is byte-identical to qnash sim's ({} and {} bytes)", a.len(), b.len());
        assert!(!out.join("trajectory.spool").exists(), "the spool became the Parquet file");
        // The coordinator died after its record had started again from a snapshot: only the
        // snapshot and the tail after it were left to resume from.
        let (_, entries) = qnash::net::coordinator::record::read(&out.join("record")).unwrap();
        assert!(matches!(entries.first(), Some(Entry::Snapshot { .. })), "the record starts from a snapshot");
        let rows: usize = entries.iter().map(|e| if let Entry::Batch { batch, .. } = e { batch.rows.len() } else { 0 }).sum();
        assert!(rows < 5 * 20_001 / 2, "{rows} rows are left in the record, of the run's 100,005");
    }
}

#[test]
fn a_coordinator_killed_in_real_time_resumes_with_players_and_kills_around_it() {
    let d = tmpdir("coord-realtime");
    let f = format!("{KILL},{{at=90,kind=\"kill\",target=2,duration=0.2}},{{at=100,kind=\"kill\",target=\"coordinator\",duration=0.2}}");
    let s = run(&d.join("run"), &["--clock", "realtime", "--time-scale", "10"], &f);
    survived(&s, &["kill", "kill", "kill"]);
    let coalesced = s["faults"].as_array().unwrap().iter().filter(|f| f["coalesced"] == true).count();
    assert_eq!(coalesced, 1, "two kills of the coordinator at one tick are one kill: {}", s["faults"]);
}

#[test]
fn a_coordinator_killed_by_hand_is_resumed_by_hand() {
    let d = tmpdir("coord-manual");
    let secret = secret_file(&d);
    let addr = d.join("addr");
    let out = d.join("out");
    let mut coord = coordinator_by_hand(&addr, &secret, &out)
        .args(["--quiet", "--clock", "realtime", "--time-scale", "4"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let players: Vec<std::process::Child> = players_by_hand(&addr, &secret);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !out.join("run.json").exists() {
        assert!(std::time::Instant::now() < deadline, "run.json did not appear");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    coord.kill().unwrap();
    coord.wait().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(300));
    let resumed = qnash().args(["coordinator", "--quiet", "--resume"]).arg(&out).arg("--secret-file").arg(&secret).output().unwrap();
    for mut p in players {
        assert!(p.wait().unwrap().success(), "every player finished with the resumed coordinator");
    }
    let s = json(&out.join("summary.json"));
    // No scheduled fault explains the real-time clock's hold while no coordinator ran: unless
    // the players caught up within the pace's allowance, the true verdict is late (exit 5).
    match s["verdict"].as_str() {
        Some("clean") => assert!(resumed.status.success()),
        Some("late") => {
            assert_eq!(resumed.status.code(), Some(5));
            assert_eq!(s["pace"]["held"], false, "{}", s["verdict_reasons"]);
        }
        v => panic!("verdict {v:?}: {}", s["verdict_reasons"]),
    }
    assert_eq!(s["decoder_agreement"], 1.0);
    assert_eq!(s["messages_lost"], 0);
    assert_eq!(s["missing_samples"], 0);
    assert!(s["final_error"].as_f64().unwrap() < 1e-4);
}

#[test]
fn a_pause_or_a_kill_still_running_when_the_coordinator_died_is_waited_for() {
    let d = tmpdir("coord-ongoing");
    // Each fault outlasts the bound, which must count from its end.
    let args = ["--wait-bound", "3", "--window", "4"];
    let pause = "{at=100,kind=\"pause\",target=3,duration=4.0},{at=100,kind=\"kill\",target=\"coordinator\",duration=0.1}";
    let s = run(&d.join("pause"), &args, pause);
    survived(&s, &["pause", "kill"]);
    let kill = "{at=100,kind=\"kill\",target=2,duration=4.0},{at=101,kind=\"kill\",target=\"coordinator\",duration=0.1}";
    let s = run(&d.join("kill"), &args, kill);
    survived(&s, &["kill", "kill"]);
}

#[test]
fn a_kill_recovered_before_the_coordinator_died_reports_the_same_figures_after_the_resume() {
    let d = tmpdir("coord-report");
    let kill = "{at=100,kind=\"kill\",target=2,duration=0.3}";
    let alone = run(&d.join("alone"), &[], kill);
    let resumed = run(&d.join("resumed"), &[], &format!("{kill},{{at=101,kind=\"kill\",target=\"coordinator\",duration=0.2}}"));
    survived(&resumed, &["kill", "kill"]);
    let (a, b) = (&alone["faults"][0], &resumed["faults"][0]);
    assert_eq!(a["end_tick"], b["end_tick"], "the replayed rejoin keeps its tick: {a} / {b}");
    assert_eq!(a["recovery_bits"], b["recovery_bits"], "and the state it moved: {a} / {b}");
}

#[test]
fn a_finished_run_is_not_resumed_and_its_summary_stands() {
    let d = tmpdir("coord-finished");
    let out = d.join("run");
    run_ok(qnash().args(["run", "--quiet"]).arg("--out").arg(&out));
    let summary = std::fs::read(out.join("summary.json")).unwrap();
    let secret = secret_file(&d);
    let err =
        run_err(qnash().args(["coordinator", "--quiet", "--wait-bound", "60", "--resume"]).arg(&out).arg("--secret-file").arg(&secret));
    assert!(err.contains("the run finished at tick 400") && err.contains(" UTC (") && err.contains("nothing to resume"), "{err}");
    assert!(std::fs::read(out.join("summary.json")).unwrap() == summary, "summary.json is untouched");
}

#[test]
fn a_resumed_coordinator_waits_for_its_players_as_long_as_its_own_wait_bound() {
    let d = tmpdir("coord-resume-bound");
    let (secret, addr, out) = (secret_file(&d), d.join("addr"), d.join("out"));
    // Real time at the scenario's pace: 40 s, long enough to be killed mid-run.
    let mut coord = coordinator_by_hand(&addr, &secret, &out)
        .args(["--quiet", "--clock", "realtime"])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut players = players_by_hand(&addr, &secret);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !out.join("run.json").exists() {
        assert!(std::time::Instant::now() < deadline, "run.json did not appear");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // Everything dies: no player comes back to the resumed coordinator.
    for c in std::iter::once(&mut coord).chain(players.iter_mut()) {
        c.kill().unwrap();
        c.wait().unwrap();
    }
    let err =
        run_err(qnash().args(["coordinator", "--quiet", "--wait-bound", "1", "--resume"]).arg(&out).arg("--secret-file").arg(&secret));
    let s = json(&out.join("summary.json"));
    assert_eq!(s["verdict"], "incomplete", "{err}");
    let reasons = s["verdict_reasons"].to_string();
    assert!(reasons.contains("when the coordinator restarted 1.0 s ago"), "the --wait-bound given, not the record's 30 s: {reasons}");
}

#[test]
fn a_coordinator_process_killed_by_hand_leaves_an_incomplete_summary_from_its_record() {
    let d = tmpdir("coord-hand-kill");
    // A scheduled coordinator kill near the end runs the coordinator as its own process; in
    // real time at the scenario's pace the run lasts 40 s, so the hand kill comes first.
    let late = "faults=[{at=390,kind=\"kill\",target=\"coordinator\",duration=0.5}]";
    let (mut run, info) = start(&d, &["--clock", "realtime", "--batch", "2", "--set", late]);
    let pid = info["coordinator_pid"].as_i64().unwrap() as i32;
    assert!(pid != 0 && pid as u32 != run.id(), "the coordinator is the launcher's child: {info}");
    // Killed once its record holds telemetry beyond the header, which the summary must show.
    let header = std::fs::metadata(d.join("record")).unwrap().len();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while std::fs::metadata(d.join("record")).unwrap().len() < header + 1000 {
        assert!(std::time::Instant::now() < deadline, "the record did not grow");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    // SAFETY: kill(2) on the pid run.json names, the coordinator child of our own `qnash run`.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let status = loop {
        if let Some(st) = run.try_wait().unwrap() {
            break st;
        }
        if std::time::Instant::now() > deadline {
            let _ = run.kill();
            panic!("qnash run did not end after its coordinator was killed");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    assert!(!status.success() && status.code().is_some(), "it fails with an error: {status}");
    let s = json(&d.join("summary.json"));
    assert_eq!(s["verdict"], "incomplete");
    let reasons = s["verdict_reasons"].to_string();
    assert!(reasons.contains("the coordinator's process was killed (signal 9) at tick "), "{reasons}");
    assert!(s["trajectory_samples"].as_u64().unwrap() > 0, "the record's telemetry: {s}");
    assert!(s["reached"].as_array().unwrap().iter().all(|r| r[1].as_u64().unwrap() > 0), "{}", s["reached"]);
    assert!(d.join("trajectory.csv").exists());
}
