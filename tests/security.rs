//! Attacks on a run from outside it and from inside it, over real processes on 127.0.0.1: each
//! test is named after the attack and checks that it is refused, bounded or harmless.

mod common;
use common::*;

use std::io::Write;
use std::net::TcpStream;
use std::path::Path;
use std::time::{Duration, Instant};

/// Starts `qnash run` in the background and waits for its run.json.
#[allow(clippy::zombie_processes)] // the child is returned, and every caller waits on it
fn start(dir: &Path, extra: &[&str]) -> (std::process::Child, serde_json::Value) {
    let mut child = qnash()
        .args(["run", "--quiet"])
        .args(extra)
        .arg("--out")
        .arg(dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(v) = std::fs::read_to_string(dir.join("run.json")).ok().and_then(|t| serde_json::from_str(&t).ok()) {
            return (child, v);
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("run.json never appeared: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A field of /proc/PID/status in KiB (VmHWM, VmRSS, VmPeak).
fn status_kb(pid: u32, field: &str) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_else(|e| panic!("process {pid} is gone: {e}"));
    let line = s.lines().find(|l| l.starts_with(field)).unwrap_or_else(|| panic!("no {field} for {pid}"));
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

/// Waits until `pid` is stopped by SIGSTOP (a pause fault holds the lockstep clock meanwhile).
fn wait_stopped(pid: u32) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while Instant::now() < deadline {
        let st = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
        if st.rsplit(')').next().is_some_and(|r| r.trim_start().starts_with('T')) {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("player {pid} was never paused");
}

const MIB: usize = 1 << 20;

/// 100 connections that announce 16 MiB and send 2 MiB of it, closed again; then 100 that send
/// only a 4-byte prefix (half announcing 16 MiB, half just under the handshake cap) and stay.
fn flood(addr: &str) -> Vec<TcpStream> {
    let mut big = (16 * MIB as u32).to_be_bytes().to_vec();
    big.resize(4 + 2 * MIB, 0x5a);
    for _ in 0..100 {
        if let Ok(mut s) = TcpStream::connect(addr) {
            s.set_write_timeout(Some(Duration::from_millis(200))).unwrap();
            let _ = s.write_all(&big);
        }
    }
    let mut held = Vec::new();
    for i in 0..100u32 {
        if let Ok(mut s) = TcpStream::connect(addr) {
            let announced: u32 = if i % 2 == 0 { 16 * MIB as u32 } else { 4000 };
            let _ = s.write_all(&announced.to_be_bytes());
            held.push(s);
        }
    }
    held
}

#[test]
fn length_prefix_floods_before_authentication_leave_every_process_under_100_mb() {
    let d = tmpdir("sec-flood");
    // Two pauses hold the lockstep clock while the flood runs: player 5's, while the coordinator
    // and players 1-4 are flooded, then player 1's, while player 5 is.
    let faults = "faults=[{at=100,kind=\"pause\",target=5,duration=4},{at=101,kind=\"pause\",target=1,duration=4}]";
    let set = ["--set", faults];
    run_ok(qnash().arg("sim").args(set).arg("--out").arg(d.join("sim")));
    let (child, info) = start(&d.join("run"), &set);
    let coord = info["coordinator"].as_str().unwrap().to_string();
    let players: Vec<(String, u32)> = info["players"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["listen"].as_str().unwrap().to_string(), p["pid"].as_u64().unwrap() as u32))
        .collect();
    let mut pids = vec![("coordinator".to_string(), info["coordinator_pid"].as_u64().unwrap() as u32)];
    pids.extend(players.iter().enumerate().map(|(i, p)| (format!("player {}", i + 1), p.1)));
    let virt_before: Vec<u64> = pids.iter().map(|p| status_kb(p.1, "VmPeak")).collect();
    // (who, peak resident KiB, growth of the peak address space in KiB) while the flood is held.
    let measure =
        |i: usize| (pids[i].0.clone(), status_kb(pids[i].1, "VmHWM"), status_kb(pids[i].1, "VmPeak").saturating_sub(virt_before[i]));
    wait_stopped(players[4].1);
    let mut held = Vec::new();
    std::thread::scope(|s| {
        let targets = std::iter::once(coord.as_str()).chain(players[..4].iter().map(|p| p.0.as_str()));
        let floods: Vec<_> = targets.map(|a| s.spawn(move || flood(a))).collect();
        held.extend(floods.into_iter().flat_map(|f| f.join().unwrap()));
    });
    let mut peaks: Vec<_> = (0..5).map(measure).collect();
    drop(held);
    wait_stopped(players[0].1);
    let held5 = flood(&players[4].0);
    peaks.push(measure(5));
    drop(held5);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for (who, kb, virt) in &peaks {
        assert!(*kb < 100 * 1024, "{who} peaked at {kb} KiB resident under the flood");
        // A prefix's length is never reserved: 50 held 16 MiB announcements would be 800 MiB.
        assert!(*virt < 256 * 1024, "{who}'s address space grew by {virt} KiB");
    }
    let r = json(&d.join("run/summary.json"));
    for (id, kb) in r["peak_rss_kb"].as_array().unwrap().iter().map(|p| (p[0].clone(), p[1].as_u64().unwrap())) {
        assert!(kb < 100 * 1024, "player {id} peaked at {kb} KiB over the whole run");
    }
    assert_eq!(r["verdict"], "clean", "{}", r["verdict_reasons"]);
    assert_eq!(json(&d.join("sim/summary.json"))["final_states"], r["final_states"], "the flood changed the result");
    assert_eq!(std::fs::read(d.join("sim/trajectory.csv")).unwrap(), std::fs::read(d.join("run/trajectory.csv")).unwrap());
    let refused = &r["refused"];
    assert!(refused["coordinator_registrations"].as_u64().unwrap() >= 200, "{refused}");
    assert!(refused["bad_handshakes"].as_u64().unwrap() >= 5 * 200, "{refused}");
}
