//! A relay on the path of a link, as a local process that holds no secret can place one: player 2
//! advertises the relay's address, so player 1 dials through it. The relay first alters the
//! handshake, then flips bytes in the data stream, then passes bytes unchanged. A spliced
//! handshake must be refused, altered frames detected and the copy repaired, and the run must
//! say so: never a silent corruption.

mod common;
use common::*;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Bytes of the dialer's stream the relay alters on its `n`-th connection: inside the Hello on
/// the first, in the data frames (past the ~200 bytes of handshake) on the second, none after.
fn altered(n: usize, offset: usize) -> bool {
    match n {
        0 => (20..24).contains(&offset),
        1 => (500..504).contains(&offset),
        _ => false,
    }
}

fn pump(mut from: TcpStream, mut to: TcpStream, conn: Option<usize>) {
    let mut buf = [0u8; 4096];
    let mut offset = 0;
    while let Ok(n) = from.read(&mut buf) {
        if n == 0 {
            break;
        }
        if let Some(c) = conn {
            for (i, b) in buf[..n].iter_mut().enumerate() {
                if altered(c, offset + i) {
                    *b ^= 0x5a;
                }
            }
        }
        offset += n;
        if to.write_all(&buf[..n]).is_err() {
            break;
        }
    }
    let _ = to.shutdown(std::net::Shutdown::Both);
}

/// Relays every connection to `target`, altering the dialer's bytes as [`altered`] says.
fn relay(listener: TcpListener, target: String, conns: Arc<AtomicUsize>) {
    for inbound in listener.incoming() {
        let Ok(inbound) = inbound else { return };
        let Ok(outbound) = TcpStream::connect(&target) else { continue };
        let n = conns.fetch_add(1, Ordering::SeqCst);
        let (a, b) = (inbound.try_clone().unwrap(), outbound.try_clone().unwrap());
        std::thread::spawn(move || pump(inbound, outbound, Some(n)));
        std::thread::spawn(move || pump(b, a, None));
    }
}

fn free_port() -> String {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().to_string()
}

#[test]
fn a_relay_that_alters_a_link_is_refused_or_detected_and_repaired_never_silent() {
    let d = tmpdir("relay");
    let secret = secret_file(&d);
    let (addr, out) = (d.join("addr"), d.join("out"));
    let relay_listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let relay_addr = relay_listener.local_addr().unwrap().to_string();
    let player2 = free_port();
    let conns = Arc::new(AtomicUsize::new(0));
    let c = conns.clone();
    let target = player2.clone();
    std::thread::spawn(move || relay(relay_listener, target, c));
    let mut coord = coordinator_by_hand(&addr, &secret, &out)
        .arg("--quiet")
        .stderr(std::fs::File::create(d.join("coordinator.stderr")).unwrap())
        .spawn()
        .unwrap();
    let players: Vec<std::process::Child> = (1..=5)
        .map(|i| {
            let mut cmd = qnash();
            cmd.args(["player", "--id", &i.to_string(), "--coordinator-file"]).arg(&addr).arg("--secret-file").arg(&secret);
            if i == 2 {
                cmd.args(["--listen", &player2, "--advertise", &relay_addr]);
            }
            cmd.arg("--log-file").arg(d.join(format!("player-{i}.log"))).stderr(std::process::Stdio::null()).spawn().unwrap()
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(60);
    while coord.try_wait().unwrap().is_none() {
        assert!(Instant::now() < deadline, "the run did not end");
        std::thread::sleep(Duration::from_millis(20));
    }
    for mut p in players {
        let _ = p.wait();
    }
    let s = json(&out.join("summary.json"));
    assert!(conns.load(Ordering::SeqCst) >= 3, "player 1 dialed through the relay again after each alteration");
    let r = &s["refused"];
    assert!(r["bad_handshakes"].as_u64().unwrap() + r["auth_failures"].as_u64().unwrap() >= 1, "the spliced handshake was refused: {r}");
    let edge = s["per_edge"].as_array().unwrap().iter().find(|e| e["from"] == 1 && e["to"] == 2).unwrap().clone();
    let detected = edge["tampered"].as_u64().unwrap() + r["decode_errors"].as_u64().unwrap();
    assert!(detected >= 1, "the altered frames were detected: {edge}");
    assert_ne!(s["verdict"], "clean", "the run says what happened: {}", s["verdict_reasons"]);
    assert!(s["verdict"] == "repaired", "and that it was repaired: {} {}", s["verdict"], s["verdict_reasons"]);
    let a = &s["audit"];
    assert!(a["diverged"].as_u64().unwrap() >= 1, "the audit saw the altered copy diverge: {a}");
    assert_eq!(a["final_agreed"], a["final_checks"], "every copy agrees with its owner at the end: {a}");
    let (e0, e1) = (s["initial_error"].as_f64().unwrap(), s["final_error"].as_f64().unwrap());
    assert!(e1 < 1e-4 * e0, "the run converged after the repair: {e0} -> {e1}");
}
