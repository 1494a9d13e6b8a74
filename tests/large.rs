//! Large games: what holds at thousands of players, and what is refused at once, naming why.

mod common;
use common::*;

/// A Cournot ring of `n` firms, written out as a user would.
fn ring(dir: &std::path::Path, n: usize, duration: f64) -> std::path::PathBuf {
    let costs: Vec<String> = (0..n).map(|i| (1 + i % 3).to_string()).collect();
    let text = format!(
        "name = \"ring-{n}\"\n[game]\nkind = \"cournot\"\nplayers = {n}\nintercept = 20.0\nslope = 0.5\nmarginal_cost = [{}]\n\
         [graph]\nkind = \"ring\"\n[init]\nactions = [{}]\n[dynamics]\nalpha = 2.0\nepsilon = 2.0\n\
         [quantizer]\nperiod = 0.1\nlevels = 2\nscale0 = 5.0\ndecay = 0.05\n[run]\nduration = {duration}\n",
        costs.join(", "),
        vec!["0"; n].join(", ")
    );
    write(dir, &format!("ring-{n}.toml"), &text)
}

/// 1,100 firms: every estimate would be 1.2 million columns a row and numbers in summary.json,
/// so the trajectory keeps each firm's own estimate and the summary a digest of the states.
#[test]
fn a_game_too_wide_for_every_estimate_keeps_each_players_own_and_a_digest() {
    let dir = tmpdir("large-wide");
    let file = ring(&dir, 1100, 0.2);
    let (a, b) = (dir.join("a"), dir.join("b"));
    for out in [&a, &b] {
        run_ok(qnash().arg("sim").arg(&file).arg("--out").arg(out));
    }
    let (sa, sb) = (json(&a.join("summary.json")), json(&b.join("summary.json")));
    assert_eq!(sa["final_states"].as_array().map(Vec::len), Some(0), "1.2 million values are left out");
    let digest = sa["final_states_sha256"].as_str().unwrap();
    assert!(digest.len() == 64 && digest.chars().all(|c| c.is_ascii_hexdigit()), "{digest}");
    assert_eq!(sa["final_states_sha256"], sb["final_states_sha256"], "the same run, the same digest");
    assert_eq!(sa["trajectory"]["estimates"], "own");
    let text = std::fs::read_to_string(a.join("trajectory.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(header.len(), 2 + 1100 + 1100, "t, error, 1,100 errors, 1,100 own estimates");
    assert_eq!((header[1102], header[2201]), ("x1_1_1", "x1100_1100_1"));
    let first: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert!(first[1102..].iter().all(|v| v.parse::<f64>() == Ok(0.0)), "every firm starts at 0");
    // Another step: another digest (the digest sees the states).
    run_ok(qnash().arg("sim").arg(&file).args(["--set", "run.duration=0.3", "--out"]).arg(&b));
    assert_ne!(json(&b.join("summary.json"))["final_states_sha256"], sa["final_states_sha256"]);
    // A small game keeps every estimate and every state, and a digest beside them.
    let small = dir.join("paper");
    run_ok(qnash().arg("sim").arg("--out").arg(&small));
    let s = json(&small.join("summary.json"));
    assert_eq!((s["trajectory"]["estimates"].as_str(), s["final_states"].as_array().map(Vec::len)), (Some("all"), Some(5)));
}

/// 10,000 players load (one process holds them), but not as 10,001 processes on this machine,
/// and not where the theory's design would need the Laplacian's dense spectrum.
#[test]
fn ten_thousand_players_are_refused_at_once_where_they_do_not_fit_naming_why() {
    let dir = tmpdir("large-refused");
    let file = ring(&dir, 10_000, 0.5);
    let err = run_err(qnash().arg("run").arg(&file).arg("--out").arg(dir.join("run")));
    assert!(
        err.contains("qnash run on this machine") && err.contains("10001 processes") && err.contains("qnash sim holds it in one process"),
        "{err}"
    );
    assert!(!dir.join("run").exists(), "refused before its folder was made");
    for args in [&["design"][..], &["sim", "--design", "theory"]] {
        let err = run_err(qnash().args(args).arg(&file));
        assert!(err.contains("`graph`") && err.contains("lambda_2") && err.contains("more than the 2000"), "{args:?}: {err}");
    }
    let err = run_err(qnash().arg("sim").arg(ring(&dir, 10_001, 0.5)));
    assert!(err.contains("game.players") && err.contains("limit of 10000"), "{err}");
}
