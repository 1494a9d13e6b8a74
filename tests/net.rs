//! The networked system over real processes and real TCP on 127.0.0.1.

mod common;
use common::*;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use qnash::core::id::PlayerId;
use qnash::net::proto::{self, LinkMsg, ToCoordinator, ToPlayer, PROTOCOL_VERSION};

use common::{run_summary as net, sim_summary as sim};

#[test]
fn lockstep_run_equals_the_simulation_bit_for_bit() {
    let d = tmpdir("net-lockstep");
    let s = sim(&d.join("sim"), &[]);
    let r = net(&d.join("run"), &[]);
    assert_eq!(s["final_states"], r["final_states"], "final states differ");
    // The error series and every estimate, as text of the exact f64s.
    assert_eq!(
        std::fs::read_to_string(d.join("sim/trajectory.csv")).unwrap(),
        std::fs::read_to_string(d.join("run/trajectory.csv")).unwrap()
    );
    assert_eq!(r["clock"], "lockstep");
    assert_eq!((&s["integrator"], &r["integrator"]), (&"exact".into(), &"exact".into()), "the exact step is the default");
    assert_eq!(r["payload_bits_per_message"], 24);
    assert_eq!(r["messages_lost"], 0);
    assert_eq!(r["messages_duplicated"], 0);
    assert_eq!(r["messages_sent"], 400 * 10);
    let edges = r["per_edge"].as_array().unwrap();
    assert_eq!(edges.len(), 10);
    for e in edges {
        assert!(e["tcp_bytes_sent"].as_u64().unwrap() >= e["wire_bytes"].as_u64().unwrap(), "the kernel sent at least the frames: {e}");
        assert!(e["tcp_segs_out"].as_u64().unwrap() > 0);
        assert_eq!(e["wire_bytes"], 5 + 399 * 3, "k = 0 frame of 35 bits then 399 frames of 24 bits, no header");
    }
    for f in ["bitrate.png", "bitrate.svg", "fig3_estimates.png", "fig4_error.png", "edges.csv", "logs/player-1.log"] {
        assert!(d.join("run").join(f).exists(), "missing {f}");
    }
    // The run's secret does not travel with its results.
    assert!(!d.join("run/.secret").exists(), "the secret stayed in the results folder");
}

#[test]
fn rk4_lockstep_also_matches_and_stays_close_to_the_exact_step() {
    let d = tmpdir("net-rk4");
    let set = ["--integrator", "rk4", "--set", "run.duration=5"];
    let s = sim(&d.join("sim"), &set);
    let r = net(&d.join("run"), &set);
    assert_eq!(s["final_states"], r["final_states"]);
    assert_eq!(r["integrator"], "rk4");
    let exact = sim(&d.join("exact"), &["--set", "run.duration=5"]);
    let flat = |v: &serde_json::Value| {
        v.as_array()
            .unwrap()
            .iter()
            .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>())
            .collect::<Vec<_>>()
    };
    let (a, b) = (flat(&exact["final_states"]), flat(&s["final_states"]));
    assert_ne!(a, b, "two integrators that agree to the bit are one integrator");
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 1e-8 * x.abs().max(1.0), "exact {x} against rk4 {y}");
    }
}

#[test]
fn sampled_f64_mode_also_matches() {
    let d = tmpdir("net-f64");
    let set = ["--set", "run.mode=\"sampled-f64\"", "--set", "run.duration=5"];
    let s = sim(&d.join("sim"), &set);
    let r = net(&d.join("run"), &set);
    assert_eq!(s["final_states"], r["final_states"]);
    assert_eq!(r["payload_bits_per_message"], 64 * 15);
}

#[test]
fn a_parquet_trajectory_is_byte_identical_to_the_simulation_s() {
    let d = tmpdir("net-parquet");
    let set = ["--trajectory", "parquet", "--telemetry-every", "3"];
    let s = sim(&d.join("sim"), &set);
    let r = net(&d.join("run"), &set);
    assert_eq!(s["final_states"], r["final_states"]);
    assert_eq!((r["trajectory"]["format"].as_str(), r["trajectory"]["rows"].as_u64()), (Some("parquet"), Some(401)));
    assert_eq!(r["trajectory"]["estimate_rows"], 400 / 3 + 2, "k = 0, 3, ..., 399 and the end");
    let (a, b) = (std::fs::read(d.join("sim/trajectory.parquet")).unwrap(), std::fs::read(d.join("run/trajectory.parquet")).unwrap());
    assert!(a == b && &a[..4] == b"PAR1", "{} and {} bytes", a.len(), b.len());
    assert!(!d.join("run/trajectory.csv").exists());
}

/// A one-player game: the lone player's own gradient play, with no link and nothing to audit.
const LONE: &str = "name = \"lone\"\n[game]\nkind = \"cournot\"\nplayers = 1\nintercept = 10.0\nslope = 1.0\nmarginal_cost = [1.0]\n\
[graph]\nkind = \"complete\"\n[dynamics]\nalpha = 1.0\nepsilon = 1.0\n[quantizer]\nperiod = 0.1\nlevels = 1\nscale0 = 10.0\ndecay = 0.5\n\
[run]\nduration = 5.0\n";

#[test]
fn a_one_player_run_is_clean_and_equals_the_simulation() {
    let d = tmpdir("net-lone");
    let p = write(&d, "lone.toml", LONE);
    let s = sim(&d.join("sim"), &[p.to_str().unwrap()]);
    let r = net(&d.join("run"), &[p.to_str().unwrap()]);
    assert_eq!(r["verdict"], "clean", "{}", r["verdict_reasons"]);
    assert_eq!(r["audit"]["checks"], 0, "a lone player holds no copy");
    assert_eq!(r["per_edge"].as_array().map(Vec::len), Some(0));
    assert_eq!(s["final_states"], r["final_states"]);
    assert!(r["final_error"].as_f64().unwrap() < s["initial_error"].as_f64().unwrap(), "it moved towards the equilibrium");
    // A fault needs a neighbour to act through; refused, where it used to panic the coordinator.
    let pause = "faults=[{at=10,kind=\"pause\",target=1,duration=0.5}]";
    let err = run_err(qnash().args(["run", "--quiet"]).arg(&p).args(["--set", pause]).arg("--out").arg(d.join("fault")));
    assert!(err.contains("key `faults`") && err.contains("one-player scenario"), "{err}");
}

fn resets() -> Vec<String> {
    (1..40).flat_map(|i| ["--reset-link".to_string(), format!("{}:{}:{}", i * 10, i % 5 + 1, (i + 1) % 5 + 1)]).collect()
}

#[test]
fn link_resets_replay_or_resync_and_change_nothing() {
    let d = tmpdir("net-reset");
    let s = sim(&d.join("sim"), &[]);
    let args = resets();
    let mut a: Vec<&str> = args.iter().map(String::as_str).collect();
    let r = net(&d.join("replay"), &a);
    assert_eq!(s["final_states"], r["final_states"]);
    assert!(r["reconnects"].as_u64().unwrap() >= 39, "{}", r["reconnects"]);
    assert!(r["messages_replayed"].as_u64().unwrap() > 0, "frames were in flight at some of 39 resets");
    assert_eq!(r["resyncs"], 0);
    assert!(r["overhead_bits"]["replay"].as_u64().unwrap() > 0);
    // The acceptor says where it resumes only once its link owns the new connection, so no frame
    // can come twice; and every position of every stream is accounted for.
    assert_eq!(r["messages_lost"], 0);
    assert_eq!(r["messages_duplicated"], 0);
    assert_eq!(r["accounts_close"], true);
    assert_eq!(r["verdict"], "clean");
    // With no history every gap is resynchronised at full precision: still bit-identical.
    a.extend(["--history", "0"]);
    let z = net(&d.join("resync"), &a);
    assert_eq!(s["final_states"], z["final_states"]);
    assert!(z["resyncs"].as_u64().unwrap() > 0);
    assert_eq!(z["messages_replayed"], 0);
    assert!(z["overhead_bits"]["resync"].as_u64().unwrap() >= 8 * 8 * 15);
    assert_eq!(z["messages_lost"], 0);
    assert!(z["messages_superseded"].as_u64().unwrap() > 0, "resynced positions are superseded, not lost");
    assert_eq!(z["accounts_close"], true);
}

#[test]
fn a_reset_of_a_link_the_run_does_not_have_is_refused_before_anything_starts() {
    let d = tmpdir("net-reset-bad");
    for (reset, why) in [
        ("10:9:1", "player 9 is outside 1..=5"),
        ("10:1:3", "player 3 is not a neighbour of player 1"),
        ("10:2:2", "player 2 is not a neighbour of player 2"),
        ("400:1:2", "tick 400 is past the run's last tick 399"),
    ] {
        let out = d.join(reset.replace(':', "-"));
        let err = run_err(qnash().args(["run", "--quiet", "--reset-link", reset]).arg("--out").arg(&out));
        assert!(err.contains(&format!("--reset-link {reset}")) && err.contains(why), "{reset}: {err}");
        assert!(!out.join("logs").exists() && !out.join("run.json").exists(), "{reset}: nothing started");
    }
    let kill = "faults=[{at=100,kind=\"kill\",target=\"coordinator\",duration=0.5}]";
    let err = run_err(qnash().args(["run", "--quiet", "--reset-link", "10:1:2", "--set", kill]).arg("--out").arg(d.join("kill")));
    assert!(err.contains("--reset-link cannot be combined with a fault that kills the coordinator"), "{err}");
}

#[test]
fn realtime_meets_the_bound_and_reports_jitter() {
    let d = tmpdir("net-realtime");
    let r = net(&d, &["--clock", "realtime", "--time-scale", "10"]);
    let ideal = 24.0 / (15.0 * 3f64.log2());
    let ratio = r["bound_ratio"].as_f64().unwrap();
    assert!((ratio / ideal - 1.0).abs() < 0.01, "bound ratio {ratio} vs ceil(bits)/bits {ideal}");
    for k in ["p50_ms", "p99_ms", "max_ms"] {
        assert!(r["tick_jitter"][k].is_number(), "jitter lacks {k}");
    }
    assert_eq!(r["tick_jitter"]["samples"], 400 * 5);
    assert!(r["late_messages"].is_u64());
    // Per wall second at time-scale 10: ten times the per-simulated-second figures.
    let (wall, sim) = (r["measured_bandwidth_bps_wall"].as_f64().unwrap(), r["measured_bandwidth_bps"].as_f64().unwrap());
    assert!(wall > 5.0 * sim && wall < 11.0 * sim, "{wall} vs {sim}");
    assert!(r["tcp_bytes_sent_bps_wall"].as_f64().unwrap() > r["wire_bandwidth_bps_wall"].as_f64().unwrap());
    assert!(r["final_error"].as_f64().unwrap() < 1e-3, "real-time run did not converge: {}", r["final_error"]);
    assert_eq!(r["messages_lost"], 0);
}

#[test]
fn realtime_at_any_speed_is_late_never_lost() {
    let d = tmpdir("net-realtime-speeds");
    // From a tenth of the wall clock to a clock far faster than this machine can hold.
    for ts in ["10", "100", "200", "1000"] {
        let out =
            qnash().args(["run", "--quiet", "--clock", "realtime", "--time-scale", ts]).arg("--out").arg(d.join(ts)).output().unwrap();
        let r = json(&d.join(ts).join("summary.json"));
        let why = format!("time-scale {ts}: {}", r["verdict_reasons"]);
        // The verdict is the pace's: clean (exit 0) where the clock was held, late (exit 5) not.
        let held = r["pace"]["held"] == true;
        assert_eq!(r["verdict"], if held { "clean" } else { "late" }, "{why}");
        assert_eq!(out.status.code(), Some(if held { 0 } else { 5 }), "{why}");
        assert_eq!(r["reconnects"], 0, "{why}");
        assert_eq!(r["resyncs"], 0, "{why}");
        assert_eq!(r["messages_lost"], 0, "{why}");
        assert_eq!(r["messages_duplicated"], 0, "{why}");
        assert_eq!(r["decoder_agreement"], 1.0, "{why}: {}", r["audit"]);
        assert_eq!(r["audit"]["unverifiable"], 0, "{why}");
        assert_eq!(r["accounts_close"], true, "{why}");
        assert!(r["per_edge"].as_array().unwrap().iter().all(|e| e["out_of_order"] == 0), "frames applied in stream order");
        let pace = &r["pace"];
        assert!(pace["overruns"].as_array().unwrap().len() == 5 && pace["achieved_ticks_per_s"].is_number(), "{pace}");
        assert_eq!(r["lateness_ticks"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).sum::<u64>(), r["messages_applied"]);
        // A refresh is an in-band control frame now: it costs its bits, never a handshake.
        if r["refreshes"].as_u64().unwrap() > 0 {
            assert!(r["overhead_bits"]["refresh"].as_u64().unwrap() > 0, "{why}");
        }
        if pace["held"] == true {
            assert!(r["final_error"].as_f64().unwrap() <= 1e-4, "{why}: held the clock but final error {}", r["final_error"]);
        }
    }
}

fn send_raw(addr: &str, bytes: &[u8]) {
    if let Ok(mut s) = TcpStream::connect(addr) {
        let _ = s.set_read_timeout(Some(Duration::from_millis(500)));
        let _ = s.write_all(bytes);
        let mut sink = [0u8; 256];
        let _ = s.read(&mut sink);
    }
}

#[test]
fn garbage_and_impostors_are_refused_and_the_run_is_unchanged() {
    let d = tmpdir("net-garbage");
    let set = ["--set", "run.duration=1500"];
    let s = sim(&d.join("sim"), &set);
    let (child, info) = start(&d.join("run"), &set);
    let digest = info["digest"].as_str().unwrap().to_string();
    let players = info["players"].as_array().unwrap().clone();
    let coord = info["coordinator"].as_str().unwrap().to_string();
    let mut rng = qnash::core::rng::SplitMix64::new(0x6a7ba6e);
    for p in &players {
        let addr = p["listen"].as_str().unwrap();
        let id = p["id"].as_u64().unwrap() as u32;
        let mut junk = vec![0u8; 64];
        rng.fill_bytes(&mut junk);
        send_raw(addr, &junk);
        let hello = |version, digest: &str, from: u32, to: u32| {
            let (from, to) = (PlayerId::from_number(from).unwrap(), PlayerId::from_number(to).unwrap());
            proto::encode(&LinkMsg::Hello { version, digest: digest.into(), from, to, nonce: [1; 32], resume: proto::Resume::at(0, 0) })
        };
        // Links are dialed by the lower id; player 1 has none below it, so its impostor dials the
        // wrong way and is refused before any MAC.
        let neighbour = if id == 1 { 2 } else { id - 1 };
        send_raw(addr, &hello(PROTOCOL_VERSION + 1, &digest, neighbour, id));
        send_raw(addr, &hello(PROTOCOL_VERSION, "not-the-digest", neighbour, id));
        send_raw(addr, &hello(PROTOCOL_VERSION, &digest, neighbour, id % 5 + 1));
        // A well-formed impostor: right version, digest and ids, but no secret for the MAC.
        if let Ok(mut sck) = TcpStream::connect(addr) {
            sck.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
            sck.write_all(&hello(PROTOCOL_VERSION, &digest, neighbour, id)).unwrap();
            let mut len = [0u8; 4];
            if sck.read_exact(&mut len).is_ok() {
                let mut body = vec![0u8; proto::body_len(len).unwrap()];
                sck.read_exact(&mut body).unwrap();
                let _ = sck.write_all(&proto::encode(&LinkMsg::Response { mac: [0; 32] }));
                let _ = sck.read(&mut body);
            }
        }
    }
    let mut junk = vec![0u8; 100];
    rng.fill_bytes(&mut junk);
    send_raw(&coord, &junk);
    if let Ok(mut sck) = TcpStream::connect(&coord) {
        sck.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut len = [0u8; 4];
        sck.read_exact(&mut len).unwrap();
        let mut body = vec![0u8; proto::body_len(len).unwrap()];
        sck.read_exact(&mut body).unwrap();
        assert!(matches!(proto::decode::<ToPlayer>(&body).unwrap(), ToPlayer::Challenge { .. }));
        let reg = ToCoordinator::Register {
            reg: Box::new(proto::Registration {
                version: PROTOCOL_VERSION,
                id: PlayerId::from_number(1).unwrap(),
                listen: "127.0.0.1:1".into(),
                pid: 1,
                nonce: [0; 32],
                incarnation: 1,
                checkpoint: None,
                continuing: None,
            }),
            mac: [0; 32],
        };
        sck.write_all(&proto::encode(&reg)).unwrap();
        let _ = sck.read(&mut body);
    }
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r = json(&d.join("run/summary.json"));
    assert_eq!(s["final_states"], r["final_states"], "garbage changed the result");
    let refused = &r["refused"];
    assert!(refused["bad_handshakes"].as_u64().unwrap() > 4 * 5, "{refused}");
    assert!(refused["auth_failures"].as_u64().unwrap() >= 4, "{refused}");
    assert!(refused["coordinator_registrations"].as_u64().unwrap() >= 2, "{refused}");
    let log = std::fs::read_to_string(d.join("run/logs/player-1.log")).unwrap();
    assert!(log.contains("refused data connection") && log.contains("digest"), "refusals are logged");
}

/// Established TCP connections of `pid` whose far end is not `exclude_port`, from /proc.
fn established_peers(pid: u32, exclude_port: u16) -> usize {
    let inodes: std::collections::HashSet<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter_map(|l| l.to_str()?.strip_prefix("socket:[")?.strip_suffix(']').map(String::from))
        .collect();
    let tcp = std::fs::read_to_string(format!("/proc/{pid}/net/tcp")).unwrap();
    tcp.lines()
        .skip(1)
        .filter(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            let remote_port = u16::from_str_radix(f[2].rsplit(':').next().unwrap(), 16).unwrap();
            f[3] == "01" && inodes.contains(f[9]) && remote_port != exclude_port
        })
        .count()
}

fn alive(pid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| !s.contains(") Z "))
}

#[test]
fn peer_connections_follow_the_graph_and_sigterm_leaves_no_orphans() {
    let d = tmpdir("net-sigterm");
    // A star: the hub has degree 4, the leaves 1. Real time at 1x keeps it running.
    let (child, info) = start(&d, &["--clock", "realtime", "--set", "graph.kind=\"star\""]);
    let coord_port: u16 = info["coordinator"].as_str().unwrap().rsplit(':').next().unwrap().parse().unwrap();
    let pids: Vec<u32> = info["players"].as_array().unwrap().iter().map(|p| p["pid"].as_u64().unwrap() as u32).collect();
    for (i, &pid) in pids.iter().enumerate() {
        let degree = if i == 0 { 4 } else { 1 };
        assert_eq!(established_peers(pid, coord_port), degree, "player {} peer connections", i + 1);
    }
    // SAFETY: signalling the child we spawned.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let out = child.wait_with_output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("SIGTERM"), "{}", String::from_utf8_lossy(&out.stderr));
    let deadline = Instant::now() + Duration::from_secs(5);
    while pids.iter().any(|&p| alive(p)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    let left: Vec<u32> = pids.iter().copied().filter(|&p| alive(p)).collect();
    assert!(left.is_empty(), "orphaned players: {left:?}");
}

#[test]
fn a_killed_player_is_reported_with_its_exit_status() {
    let d = tmpdir("net-kill");
    let (child, info) = start(&d, &["--clock", "realtime"]);
    let victim = info["players"][2]["pid"].as_u64().unwrap() as i32;
    // SAFETY: signalling a player process of the run we spawned.
    unsafe { libc::kill(victim, libc::SIGKILL) };
    let started = Instant::now();
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(started.elapsed() < Duration::from_secs(20), "the run hung after a player died");
    assert!(err.contains("player 3"), "{err}");
    assert!(err.contains("signal: 9"), "{err}");
}
