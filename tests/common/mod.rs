//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod faulted;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

pub fn qnash() -> Command {
    Command::new(env!("CARGO_BIN_EXE_qnash"))
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn scenario(name: &str) -> PathBuf {
    root().join("scenarios").join(name)
}

/// A fresh, empty temporary folder unique to this test.
pub fn tmpdir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("qnash-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub fn run_ok(cmd: &mut Command) -> Output {
    let out = cmd.output().expect("spawn qnash");
    assert!(
        out.status.success(),
        "qnash failed: {}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

pub fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn qnash");
    assert!(!out.status.success(), "expected failure, got success:\n{}", String::from_utf8_lossy(&out.stdout));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

pub fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// A run secret file as qnash accepts it: 32 bytes of hex, mode 0600.
pub fn secret_file(dir: &Path) -> PathBuf {
    let p = write(dir, "secret", "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\n");
    std::fs::set_permissions(&p, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    p
}

/// Starts `qnash run` in the background and waits for its run.json.
#[allow(clippy::zombie_processes)] // the child is returned, and every caller waits on it
pub fn start(dir: &Path, extra: &[&str]) -> (std::process::Child, serde_json::Value) {
    let mut child = qnash()
        .args(["run", "--quiet"])
        .args(extra)
        .arg("--out")
        .arg(dir)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        if let Some(v) = std::fs::read_to_string(dir.join("run.json")).ok().and_then(|t| serde_json::from_str(&t).ok()) {
            return (child, v);
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!("run.json never appeared: {}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// Players 1 to 5 started by hand, finding the coordinator through its address file.
pub fn players_by_hand(addr: &Path, secret: &Path) -> Vec<std::process::Child> {
    (1..=5)
        .map(|i| {
            qnash()
                .args(["player", "--id", &i.to_string()])
                .arg("--coordinator-file")
                .arg(addr)
                .arg("--secret-file")
                .arg(secret)
                .stderr(std::process::Stdio::null())
                .spawn()
                .unwrap()
        })
        .collect()
}

/// `qnash coordinator` for players started by hand: it listens on 127.0.0.1, writes its address
/// to `addr` and its outputs to `out`; callers add their flags and where its output goes.
pub fn coordinator_by_hand(addr: &Path, secret: &Path, out: &Path) -> Command {
    let mut c = qnash();
    c.args(["coordinator", "--listen", "127.0.0.1:0"]).arg("--addr-file").arg(addr).arg("--secret-file").arg(secret).arg("--out").arg(out);
    c
}

/// `qnash sim` with `extra` into `dir`, and its summary.json.
pub fn sim_summary(dir: &Path, extra: &[&str]) -> serde_json::Value {
    run_ok(qnash().arg("sim").args(extra).arg("--out").arg(dir));
    json(&dir.join("summary.json"))
}

/// `qnash run --quiet` with `extra` into `dir`, and its summary.json.
pub fn run_summary(dir: &Path, extra: &[&str]) -> serde_json::Value {
    run_ok(qnash().args(["run", "--quiet"]).args(extra).arg("--out").arg(dir));
    json(&dir.join("summary.json"))
}
