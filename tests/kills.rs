//! Kills that come together: at the same tick, of neighbours, of a player already down, of every
//! player; and a player that never comes back. Each recovers (or ends within its bound) with
//! nothing lost and every copy in agreement.

mod common;
use common::faulted::*;
use common::*;

const TWO: &str = "{at=100,kind=\"kill\",target=1,duration=0.3},{at=100,kind=\"kill\",target=2,duration=0.3}";

fn kill(at: u64, target: u32, duration: f64) -> String {
    format!("{{at={at},kind=\"kill\",target={target},duration={duration}}}")
}

fn lost(s: &serde_json::Value) -> Vec<u64> {
    s["faults"].as_array().unwrap().iter().filter(|f| f["state_lost"] == true).map(|f| f["target"].as_u64().unwrap()).collect()
}

#[test]
fn two_neighbours_killed_at_the_same_tick_recover_bit_for_bit_with_checkpoints() {
    let d = tmpdir("kills-two");
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("plain"), &[], TWO);
    survived(&s, &["kill", "kill"]);
    assert!(lost(&s).is_empty(), "each stream had a live holder: {}", s["faults"]);
    let s = run(&d.join("ckpt"), &["--checkpoint"], TWO);
    survived(&s, &["kill", "kill"]);
    assert_eq!(s["final_states"], base["final_states"]);
}

#[test]
fn a_kill_of_a_player_already_down_is_coalesced_in_both_clocks() {
    let d = tmpdir("kills-twice");
    let s = run(&d.join("lockstep"), &[], &format!("{},{}", kill(100, 5, 0.3), kill(100, 5, 0.3)));
    survived(&s, &["kill", "kill"]);
    assert_eq!(s["faults"][1]["coalesced"], true, "{}", s["faults"]);
    let rt = ["--clock", "realtime", "--time-scale", "10"];
    let s = run(&d.join("realtime"), &rt, &format!("{},{}", kill(80, 5, 0.3), kill(90, 5, 0.3)));
    survived(&s, &["kill", "kill"]);
    let log = std::fs::read_to_string(d.join("realtime/logs/player-5.log")).unwrap();
    assert!(!log.contains("refused"), "no registration of player 5 was refused");
}

#[test]
fn a_player_killed_again_right_after_it_restarts_recovers() {
    let d = tmpdir("kills-again");
    let rt = ["--clock", "realtime", "--time-scale", "10"];
    let s = run(&d.join("run"), &rt, &[kill(100, 3, 0.1), kill(103, 3, 0.1), kill(106, 3, 0.1)].join(","));
    survived(&s, &["kill", "kill", "kill"]);
}

#[test]
fn on_a_path_a_stream_lost_everywhere_starts_again_and_the_run_goes_on() {
    let d = tmpdir("kills-path");
    let s = run(&d.join("run"), &["--set", "graph={kind=\"path\"}"], TWO);
    // Player 1's only neighbour is 2: both down, its stream survives nowhere.
    assert_eq!(lost(&s), vec![1]);
    assert!(s["verdict"] == "clean" || s["verdict"] == "repaired", "{}", s["verdict_reasons"]);
    assert_eq!(s["decoder_agreement"], 1.0);
    assert_eq!(s["messages_lost"], 0);
    assert_eq!(s["accounts_close"], true);
    assert!(s["faults"].as_array().unwrap().iter().all(|f| f["recovered_after_s"].is_number()), "{}", s["faults"]);
    let log = std::fs::read_to_string(d.join("run/logs/player-1.log")).unwrap();
    assert!(log.contains("starting again"), "player 1 says its stream was re-initialised");
}

#[test]
fn every_player_killed_at_once_recovers() {
    let d = tmpdir("kills-all");
    let all: Vec<String> = (1..=5).map(|i| kill(100, i, 0.3)).collect();
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("plain"), &[], &all.join(","));
    survived(&s, &["kill"; 5]);
    assert_eq!(lost(&s), vec![1, 2, 3, 4, 5]);
    let s = run(&d.join("ckpt"), &["--checkpoint"], &all.join(","));
    survived(&s, &["kill"; 5]);
    assert!(lost(&s).is_empty(), "every owner came back with its checkpoint");
    assert_eq!(s["final_states"], base["final_states"]);
}

#[test]
fn kills_during_a_partition_and_a_pause_recover() {
    let d = tmpdir("kills-mixed");
    let f = "{at=100,kind=\"partition\",target=[1,2],duration=0.5},{at=100,kind=\"kill\",target=2,duration=0.3},\
             {at=150,kind=\"pause\",target=4,duration=0.3},{at=150,kind=\"kill\",target=4,duration=0.2}";
    let s = run(&d.join("lockstep"), &[], f);
    survived(&s, &["partition", "kill", "pause", "kill"]);
    let s = run(&d.join("realtime"), &["--clock", "realtime", "--time-scale", "10"], f);
    survived(&s, &["partition", "kill", "pause", "kill"]);
}

#[test]
fn a_link_fault_that_starts_while_a_player_rejoins_reaches_it_after_its_welcome() {
    // The pause holds player 2's rejoin open (player 3 holds a copy it needs) while the partition
    // of its link starts: the restarted process must get its Welcome first.
    let d = tmpdir("kills-link-rejoin");
    let f = "{at=100,kind=\"kill\",target=2,duration=0.2},{at=101,kind=\"pause\",target=3,duration=3.0},\
             {at=110,kind=\"partition\",target=[1,2],duration=0.5}";
    let s = run(&d.join("realtime"), &["--clock", "realtime", "--time-scale", "10"], f);
    survived(&s, &["kill", "pause", "partition"]);
}

#[test]
fn a_kill_longer_than_the_wait_bound_is_not_a_lockstep_stall() {
    let d = tmpdir("kills-long");
    let s = run(&d.join("lockstep"), &["--wait-bound", "2"], &kill(10, 2, 4.0));
    survived(&s, &["kill"]);
}

/// Starts `qnash run` with `args`, waits for run.json, and returns the child and a player's pid.
fn started(dir: &std::path::Path, args: &[&str], player: usize) -> (std::process::Child, i32) {
    let child = qnash().args(["run", "--quiet", "--wait-bound", "2"]).args(args).arg("--out").arg(dir).spawn().unwrap();
    let info = dir.join("run.json");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !info.exists() {
        assert!(std::time::Instant::now() < deadline, "run.json did not appear");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    let pid = json(&info)["players"][player - 1]["pid"].as_i64().unwrap() as i32;
    (child, pid)
}

/// The run failed within its bound, and its summary says incomplete and names `player`.
fn ended_incomplete(mut child: std::process::Child, dir: &std::path::Path, stopped: std::time::Instant, player: u32) {
    let st = child.wait().unwrap();
    let took = stopped.elapsed();
    assert!(!st.success(), "a run that lost a player fails");
    assert!(took < std::time::Duration::from_secs(20), "ended {took:?} after the player stopped, with a 2 s bound");
    let s = json(&dir.join("summary.json"));
    assert_eq!(s["verdict"], "incomplete");
    let err = s["error"].as_str().unwrap();
    assert!(err.contains(&format!("player {player}")), "{err}");
    // What it measured is written: CSV for a short run, Parquet (beyond 10^5 ticks) closed with
    // its footer although the run ended early.
    match std::fs::read(dir.join("trajectory.parquet")) {
        Ok(b) => assert!(b.starts_with(b"PAR1") && b.ends_with(b"PAR1") && b.len() > 8, "a torn Parquet file"),
        Err(_) => assert!(dir.join("trajectory.csv").exists(), "what it measured is written"),
    }
}

#[test]
fn a_player_that_stops_answering_ends_a_lockstep_run_within_its_bound() {
    let d = tmpdir("kills-stall");
    // Long enough that the stop comes mid-run.
    let (child, pid) = started(&d, &["--set", "run.duration=20000"], 3);
    // SAFETY: SIGSTOP to a child of our child; the launcher kills it at the end.
    unsafe { libc_kill(pid, 19) };
    ended_incomplete(child, &d, std::time::Instant::now(), 3);
    assert!(d.join("logs/player-3.log").exists());
    let s = json(&d.join("summary.json"));
    assert!(s["error"].as_str().unwrap().contains("did not answer a probe"), "{}", s["error"]);
}

#[test]
fn a_player_that_falls_silent_ends_a_realtime_run_within_its_bound() {
    let d = tmpdir("kills-silent");
    let (child, pid) = started(&d, &["--clock", "realtime", "--set", "run.duration=60"], 2);
    unsafe { libc_kill(pid, 19) };
    ended_incomplete(child, &d, std::time::Instant::now(), 2);
}

extern "C" {
    #[link_name = "kill"]
    fn libc_kill(pid: i32, sig: i32) -> i32;
}

#[test]
fn a_player_that_never_comes_back_ends_a_manual_run_within_its_bound() {
    let d = tmpdir("kills-manual");
    let secret = secret_file(&d);
    let addr = d.join("addr");
    let coord = coordinator_by_hand(&addr, &secret, &d.join("out"))
        .args(["--wait-bound", "2", "--set", "run.duration=20000"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut players: Vec<std::process::Child> = players_by_hand(&addr, &secret);
    let info = d.join("out/run.json");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !info.exists() {
        assert!(std::time::Instant::now() < deadline, "run.json did not appear");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    players[2].kill().unwrap();
    ended_incomplete(coord, &d.join("out"), std::time::Instant::now(), 3);
    for mut p in players {
        let st = p.wait().unwrap();
        assert!(!st.success(), "the other players stop too, told by the coordinator");
    }
}
