//! Attacks on a run from outside it and from inside it, over real processes on 127.0.0.1: each
//! test is named after the attack and checks that it is refused, bounded or harmless.

mod common;
use common::*;

use std::io::Write;
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// A field of /proc/PID/status in KiB (VmHWM, VmRSS, VmPeak).
fn status_kb(pid: u32, field: &str) -> u64 {
    let gone = || -> ! { panic!("process {pid} exited before it was measured: the pauses that hold the run ended before the flood did") };
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_else(|_| gone());
    let line = s.lines().find(|l| l.starts_with(field)).unwrap_or_else(|| gone());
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

/// 100 connections that announce 16 MiB and send up to 2 MiB of it (ten at a time, each write
/// bounded, so a port that refuses at once is flooded fast), closed again; then 100 that send
/// only a 4-byte prefix (half announcing 16 MiB, half just under the handshake cap) and stay.
fn flood(addr: &str) -> Vec<TcpStream> {
    let mut big = (16 * MIB as u32).to_be_bytes().to_vec();
    big.resize(4 + 2 * MIB, 0x5a);
    std::thread::scope(|s| {
        for _ in 0..10 {
            s.spawn(|| {
                for _ in 0..10 {
                    if let Ok(mut c) = TcpStream::connect(addr) {
                        c.set_write_timeout(Some(Duration::from_millis(50))).unwrap();
                        let _ = c.write_all(&big);
                    }
                }
            });
        }
    });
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
    // and players 1-4 are flooded, then player 1's, while player 5 is. The second is 20 ticks
    // later: a SIGSTOP lands a little after the tick that orders it, and a player that ran on
    // meanwhile takes the clock a tick or two further (both pauses then ran at once).
    let faults = "faults=[{at=100,kind=\"pause\",target=5,duration=6},{at=120,kind=\"pause\",target=1,duration=6}]";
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

/// `qnash` with RLIMIT_NOFILE set to (soft, hard) before it starts; hard None keeps the hard limit.
fn qnash_with_fd_limit(soft: u64, hard: Option<u64>) -> std::process::Command {
    use std::os::unix::process::CommandExt;
    let mut c = qnash();
    // SAFETY: the closure runs in the forked child before exec and only calls setrlimit, which
    // is async-signal-safe.
    unsafe {
        c.pre_exec(move || {
            let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
            libc::getrlimit(libc::RLIMIT_NOFILE, &mut r);
            r.rlim_cur = soft;
            r.rlim_max = hard.unwrap_or(r.rlim_max);
            if libc::setrlimit(libc::RLIMIT_NOFILE, &r) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    c
}

/// The soft "Max open files" of a process, from /proc/PID/limits.
fn soft_fd_limit(pid: u32) -> u64 {
    let limits = std::fs::read_to_string(format!("/proc/{pid}/limits")).unwrap();
    let line = limits.lines().find(|l| l.starts_with("Max open files")).unwrap();
    line.split_whitespace().nth(3).unwrap().parse().unwrap()
}

#[test]
fn a_low_descriptor_limit_is_raised_for_kill_restarts_and_floods_or_refused_up_front() {
    let d = tmpdir("sec-fds");
    // 24 descriptors do not hold the launcher's 5 players, a restart and a 32-wide flood.
    let faults = "faults=[{at=100,kind=\"kill\",target=5,duration=0.3},{at=150,kind=\"garbage\",target=4,connections=300}]";
    let mut child = qnash_with_fd_limit(24, None)
        .args(["run", "--quiet", "--set", faults, "--out"])
        .arg(d.join("raised"))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let info = loop {
        if let Some(v) =
            std::fs::read_to_string(d.join("raised/run.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        {
            break v;
        }
        assert!(Instant::now() < deadline, "run.json never appeared");
        std::thread::sleep(Duration::from_millis(10));
    };
    let player = info["players"][0]["pid"].as_u64().unwrap() as u32;
    let (launcher_soft, player_soft) = (soft_fd_limit(child.id()), soft_fd_limit(player));
    let status = child.wait().unwrap();
    let mut err = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert!(status.success(), "{err}");
    assert!(
        launcher_soft > 24 && player_soft == launcher_soft,
        "launcher {launcher_soft}, player {player_soft}: the players inherit the raised limit"
    );
    let s = json(&d.join("raised/summary.json"));
    common::faulted::survived(&s, &["kill", "garbage"]);
    // A hard limit that cannot hold the run is refused before anything starts, naming it.
    let err = run_err(qnash_with_fd_limit(40, Some(40)).args(["run", "--quiet", "--out"]).arg(d.join("refused")));
    assert!(err.contains("RLIMIT_NOFILE") && err.contains("hard limit is 40"), "{err}");
    assert!(!d.join("refused/run.json").exists(), "nothing was started");
}

/// Sets the soft RLIMIT_NOFILE of a running process; returns the old limits.
fn set_soft_fd_limit(pid: u32, soft: u64) -> libc::rlimit {
    let mut old = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: prlimit reads and writes one rlimit each, both ours.
    assert_eq!(unsafe { libc::prlimit(pid as i32, libc::RLIMIT_NOFILE, std::ptr::null(), &mut old) }, 0);
    let new = libc::rlimit { rlim_cur: soft, rlim_max: old.rlim_max };
    // SAFETY: as above; lowering or restoring the soft limit of our own child.
    assert_eq!(unsafe { libc::prlimit(pid as i32, libc::RLIMIT_NOFILE, &new, std::ptr::null_mut()) }, 0);
    old
}

#[test]
fn connections_past_a_players_descriptor_limit_back_off_and_the_run_ends_clean() {
    let d = tmpdir("sec-emfile");
    // Player 5's pause holds the lockstep clock while player 2 is out of descriptors.
    let set = ["--set", "faults=[{at=100,kind=\"pause\",target=5,duration=4}]"];
    run_ok(qnash().arg("sim").args(set).arg("--out").arg(d.join("sim")));
    let (child, info) = start(&d.join("run"), &set);
    wait_stopped(info["players"][4]["pid"].as_u64().unwrap() as u32);
    let (addr, pid) = (info["players"][1]["listen"].as_str().unwrap(), info["players"][1]["pid"].as_u64().unwrap() as u32);
    let open = std::fs::read_dir(format!("/proc/{pid}/fd")).unwrap().count() as u64;
    let old = set_soft_fd_limit(pid, open + 2);
    let held: Vec<TcpStream> = (0..20).filter_map(|_| TcpStream::connect(addr).ok()).collect();
    let log = d.join("run/logs/player-2.log");
    let deadline = Instant::now() + Duration::from_secs(10);
    let backed_off = loop {
        if std::fs::read_to_string(&log).unwrap_or_default().contains("Too many open files (os error 24); backing off") {
            break true;
        }
        if Instant::now() > deadline {
            break false;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    set_soft_fd_limit(pid, old.rlim_cur);
    drop(held);
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(backed_off, "player 2 did not report backing off on EMFILE");
    let r = json(&d.join("run/summary.json"));
    assert_eq!(r["verdict"], "clean", "{}", r["verdict_reasons"]);
    assert_eq!(json(&d.join("sim/summary.json"))["final_states"], r["final_states"]);
}

/// Sends one message and returns every byte the peer answered before it closed.
fn exchange(addr: &str, bytes: &[u8]) -> Vec<u8> {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = s.write_all(bytes);
    let mut reply = Vec::new();
    let _ = std::io::Read::read_to_end(&mut s, &mut reply);
    reply
}

#[test]
fn oversized_strings_from_peers_are_neither_logged_nor_echoed() {
    use qnash::core::id::PlayerId;
    use qnash::net::proto::{self, LinkMsg, Registration, Resume, ToCoordinator, ToPlayer, PROTOCOL_VERSION};
    let d = tmpdir("sec-echo");
    let marker = "<script>\u{1b}[31m".repeat(300);
    let (child, info) = start(&d.join("run"), &["--set", "faults=[{at=100,kind=\"pause\",target=5,duration=2}]"]);
    let (p1, coord) = (info["players"][0]["listen"].as_str().unwrap(), info["coordinator"].as_str().unwrap());
    let id = |n| PlayerId::from_number(n).unwrap();
    let hello = |digest: String| {
        proto::encode(&LinkMsg::Hello {
            version: PROTOCOL_VERSION,
            digest,
            from: id(2),
            to: id(1),
            nonce: [0; 32],
            resume: Resume::at(0, 0),
        })
    };
    let register = |listen: String| {
        let reg = Registration {
            version: PROTOCOL_VERSION,
            id: id(1),
            listen,
            pid: 1,
            nonce: [0; 32],
            incarnation: 1,
            checkpoint: None,
            continuing: None,
        };
        let r = ToCoordinator::Register { reg: Box::new(reg), mac: [0; 32] };
        proto::encode(&r)
    };
    let replies = [
        exchange(p1, &hello(marker.clone())),
        exchange(p1, &hello(marker.repeat(1000))),
        exchange(coord, &register(marker.clone())),
        exchange(coord, &register(marker.repeat(1000))),
    ];
    // A player whose coordinator answers its registration with a 4 MiB reason to abort.
    let fake = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let secret = d.join("secret");
    std::fs::write(&secret, "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff").unwrap();
    std::fs::set_permissions(&secret, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let player = qnash()
        .args(["player", "--id", "1", "--listen", "127.0.0.1:0", "--coordinator", &fake.local_addr().unwrap().to_string(), "--secret-file"])
        .arg(&secret)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let (mut s, _) = fake.accept().unwrap();
    s.write_all(&proto::encode(&ToPlayer::Challenge { version: PROTOCOL_VERSION, nonce: [0; 32], digest: String::new() })).unwrap();
    let mut len = [0u8; 4];
    std::io::Read::read_exact(&mut s, &mut len).unwrap();
    std::io::Read::read_exact(&mut s, &mut vec![0; proto::body_len(len).unwrap()]).unwrap();
    let _ = s.write_all(&proto::encode(&ToPlayer::Abort { reason: marker.repeat(1000) }));
    let fake_player = player.wait_with_output().unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!fake_player.status.success());
    // The replies are a Challenge (the coordinator's names the run's 64-character digest) and a
    // refusal code: nothing of the marker, and far shorter than even one of its 300 repeats.
    for (i, r) in replies.iter().enumerate() {
        assert!(r.len() < 128, "reply {i} is {} bytes: an echo", r.len());
        assert!(!r.windows(8).any(|w| w == b"<script>"), "reply {i} echoes the marker");
    }
    let mut logs = vec![String::from_utf8_lossy(&out.stderr).into_owned(), String::from_utf8_lossy(&fake_player.stderr).into_owned()];
    for e in std::fs::read_dir(d.join("run/logs")).unwrap() {
        logs.push(std::fs::read_to_string(e.unwrap().path()).unwrap());
    }
    for l in &logs {
        assert!(!l.contains("<script>"), "a peer's string reached a log: {}", &l[..l.len().min(300)]);
        assert!(l.len() < 256 << 10, "{} bytes of log", l.len());
    }
}

#[test]
fn weak_secrets_are_refused_with_how_to_fix_them() {
    let d = tmpdir("sec-weak");
    let player = |cmd: &mut std::process::Command| {
        run_err(cmd.args(["player", "--id", "1", "--listen", "127.0.0.1:0", "--coordinator", "127.0.0.1:9"]))
    };
    let short = player(qnash().env_remove("QNASH_SECRET_FILE").env("QNASH_SECRET", "00"));
    assert!(short.contains("too short") && short.contains("16"), "{short}");
    let open = write(&d, "open-secret", "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\n");
    let readable = player(qnash().env("QNASH_SECRET_FILE", &open));
    assert!(readable.contains("chmod 600"), "{readable}");
    let short_file = write(&d, "short-secret", "0011\n");
    std::fs::set_permissions(&short_file, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let e = player(qnash().env("QNASH_SECRET_FILE", &short_file));
    assert!(e.contains("too short"), "{e}");
}
