//! Checkpoints damaged on purpose between a kill and the restart: the restarted player refuses
//! each kind of damage by name, is rebuilt from its neighbours' copies (so the run is no longer
//! bit-identical), and the kill's fault row says why. The undamaged case is in tests/faults.rs.

mod common;
use common::faulted::*;
use common::*;

fn kill_with(how: &str) -> String {
    format!("{{at=100,kind=\"kill\",target=5,duration=0.3,checkpoint=\"{how}\"}}")
}

/// A lockstep run whose kill of player 5 damages its checkpoint `how`, refused for `reason`.
fn refused_for(how: &str, reason: &str) {
    let d = tmpdir(&format!("ckpt-{how}"));
    let base = sim(&d.join("sim"), &[]);
    let s = run(&d.join("run"), &["--checkpoint"], &kill_with(how));
    survived(&s, &["kill"]);
    let row = s["faults"][0]["checkpoint"].as_str().unwrap_or_else(|| panic!("no checkpoint in {}", s["faults"][0]));
    assert!(row.starts_with("refused: ") && row.contains(reason), "{how}: row says {row:?}");
    let log = std::fs::read_to_string(d.join("run/logs/player-5.log")).unwrap();
    assert!(log.contains("checkpoint was refused") && log.contains(reason), "{how}: {log}");
    assert!(!log.contains("restored from the on-disk checkpoint"), "{how}: {log}");
    assert!(log.contains("state rebuilt from the neighbours' copies"), "{how}: {log}");
    // x^i came from the neighbours' x_hat^i, not from the damaged file.
    assert_ne!(s["final_states"], base["final_states"], "{how}: bit-identical, so x^i came from the file");
}

#[test]
fn a_flipped_byte_is_refused_as_a_checksum_mismatch() {
    refused_for("flip", "checksum mismatch");
}

#[test]
fn a_truncated_checkpoint_is_refused() {
    refused_for("truncate", "truncated");
}

#[test]
fn a_checkpoint_behind_the_rejoin_s_stream_position_is_refused_as_stale() {
    refused_for("stale", "stale: its stream is at position");
}

#[test]
fn another_run_s_checkpoint_is_refused() {
    refused_for("foreign", "another run's");
}

#[test]
fn damage_to_checkpoints_nobody_keeps_is_refused_before_the_run() {
    let d = tmpdir("ckpt-without");
    let set = format!("faults=[{}]", kill_with("flip"));
    let err = run_err(qnash().args(["run", "--quiet", "--set", &set]).arg("--out").arg(&d));
    assert!(err.contains("damages its checkpoint") && err.contains("--checkpoint"), "{err}");
    assert!(!d.join("summary.json").exists(), "nothing ran");
}

#[test]
fn checkpoint_damage_is_only_for_a_player_s_kill_and_names_its_values() {
    let refused = |fault: &str| run_err(qnash().args(["sim", "--set", &format!("faults=[{fault}]")]));
    let err = refused("{at=10,kind=\"pause\",target=2,duration=1.0,checkpoint=\"flip\"}");
    assert!(err.contains("faults[0].checkpoint") && err.contains("only to kind = \"kill\" of a player"), "{err}");
    let err = refused("{at=10,kind=\"kill\",target=\"coordinator\",duration=1.0,checkpoint=\"flip\"}");
    assert!(err.contains("faults[0].checkpoint") && err.contains("of a player"), "{err}");
    let err = refused("{at=10,kind=\"kill\",target=2,duration=1.0,checkpoint=\"scramble\"}");
    assert!(err.contains("faults[0].checkpoint") && err.contains("\"flip\", \"truncate\", \"stale\", \"foreign\""), "{err}");
}
