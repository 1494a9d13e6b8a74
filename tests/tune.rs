//! Bare scenario files (only `[game]` and `[graph]`) and `qnash tune`, through the real binary.

mod common;
use common::*;

const BARE_COURNOT: &str = r#"
[game]
kind = "cournot"
players = 4
intercept = 20.0
slope = 0.5
marginal_cost = [1, 2, 3, 1]
[graph]
kind = "path"
"#;

#[test]
fn ne_and_design_need_only_the_game_and_the_graph() {
    let dir = tmpdir("bare-ne");
    let p = write(&dir, "cournot.toml", BARE_COURNOT);
    let out = run_ok(qnash().arg("ne").arg(&p).arg("--json"));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ne: Vec<f64> = serde_json::from_value(v["ne"].clone()).unwrap();
    assert_eq!(ne.len(), 4);
    assert!(v["residual"].as_f64().unwrap() < 1e-9);
    let out = run_ok(qnash().arg("design").arg(&p).arg("--json"));
    let d: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(d["period"].as_f64().unwrap() > 0.0 && d["levels"].as_u64().unwrap() >= 1);
    assert_eq!(d["conditions"], serde_json::json!([]), "auto keys have no values to check");
    let out = run_ok(qnash().arg("design").arg(&p));
    assert!(String::from_utf8_lossy(&out.stdout).contains("auto: `qnash tune` chooses them"));
}

const BARE_QUADRATIC: &str = r#"
[game]
kind = "quadratic"
blocks = [1, 2]
H = [[2.0, 0.3, 0.0], [0.3, 3.0, 0.5], [0.1, 0.5, 2.5]]
h = [1.0, -1.0, 0.5]
[graph]
edges = [[1, 2]]
"#;

/// Tunes a bare file with a small budget and checks what it wrote against a fresh `qnash sim`.
fn tune_then_sim(tag: &str, text: &str) -> (serde_json::Value, serde_json::Value) {
    let dir = tmpdir(tag);
    let p = write(&dir, "bare.toml", text);
    let out = run_ok(
        qnash().arg("tune").arg(&p).args(["--budget", "150", "--threads", "2", "--target", "1e-6"]).arg("--out").arg(dir.join("tune")),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("Pareto front") && stdout.contains("robustness"), "{stdout}");
    let report = json(&dir.join("tune/tune.json"));
    for f in ["tuned.toml", "pareto.csv", "bits.png", "bits.svg"] {
        assert!(dir.join("tune").join(f).exists(), "tune wrote no {f}");
    }
    let csv = std::fs::read_to_string(dir.join("tune/pareto.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "header and the three targets:\n{csv}");
    run_ok(qnash().arg("sim").arg(dir.join("tune/tuned.toml")).arg("--out").arg(dir.join("sim")));
    (report, json(&dir.join("sim/summary.json")))
}

fn check_tuned(report: &serde_json::Value, sim: &serde_json::Value) {
    let bits = sim["bits_per_edge_to"]["1e-6"].as_u64().expect("the tuned scenario reaches 1e-6 in qnash sim");
    assert_eq!(Some(bits), report["bits"].as_u64(), "qnash sim runs exactly what tune scored");
    assert!(sim["final_error"].as_f64().unwrap() <= 1e-6 * sim["initial_error"].as_f64().unwrap());
    assert_eq!(report["robust"], true, "checks: {}", report["checks"]);
    assert_eq!(report["checks"].as_array().unwrap().len(), 8);
    assert!(report["checks"].as_array().unwrap().iter().all(|c| c["passed"] == true && c["bits"].is_u64()));
    let seeds: Vec<u64> = serde_json::from_value(report["redraw_seeds"].clone()).unwrap();
    assert_eq!(seeds, vec![1, 2, 3]);
    assert!(report["runs"].as_u64().unwrap() <= 150, "the budget caps the runs");
    // No scheme beats the floor n log2(1/target).
    let n = sim["n"].as_f64().unwrap();
    assert!(bits as f64 > n * 1e6f64.log2());
}

#[test]
fn tune_a_bare_quadratic_game_and_the_result_reaches_its_target_in_sim() {
    let (report, sim) = tune_then_sim("tune-quad", BARE_QUADRATIC);
    check_tuned(&report, &sim);
    assert_eq!(sim["game"], "quadratic");
}

#[test]
fn tune_a_bare_cournot_game_on_a_path_and_the_result_reaches_its_target_in_sim() {
    let (report, sim) = tune_then_sim("tune-cournot", BARE_COURNOT);
    check_tuned(&report, &sim);
    assert_eq!((sim["game"].as_str(), sim["players"].as_u64()), (Some("cournot"), Some(4)));
}

#[test]
fn sim_on_a_bare_file_tunes_first_and_says_so() {
    let dir = tmpdir("bare-sim");
    let p = write(&dir, "quad.toml", &format!("{BARE_QUADRATIC}[quantizer]\nlevels = 2\n"));
    let out = run_ok(qnash().env("QNASH_TUNE_BUDGET", "300").arg("sim").arg(&p).arg("--out").arg(dir.join("sim")));
    let err = String::from_utf8_lossy(&out.stderr);
    let said: Vec<&str> = err.lines().filter(|l| l.contains("tuned first")).collect();
    assert_eq!(said.len(), 1, "one line says it tuned first:\n{err}");
    assert!(said[0].contains("dynamics.alpha") && !said[0].contains("quantizer.levels"), "{}", said[0]);
    assert!(said[0].contains("runs") && !said[0].contains("NOT robust"), "{}", said[0]);
    let s = json(&dir.join("sim/summary.json"));
    assert_eq!(s["levels"], 2, "a key the file gives is kept");
    assert!(s["source"].as_str().unwrap().ends_with("(tuned)"));
    assert!(s["bits_per_edge_to"]["1e-6"].is_u64(), "{}", s["bits_per_edge_to"]);
}

#[test]
fn run_on_a_bare_file_tunes_first_and_the_players_get_the_tuned_text() {
    let dir = tmpdir("bare-run");
    let p = write(&dir, "quad.toml", BARE_QUADRATIC);
    let out = run_ok(qnash().env("QNASH_TUNE_BUDGET", "300").arg("run").arg(&p).arg("--quiet").arg("--out").arg(dir.join("run")));
    assert!(String::from_utf8_lossy(&out.stderr).contains("tuned first"));
    let s = json(&dir.join("run/summary.json"));
    assert!(s["source"].as_str().unwrap().ends_with("(tuned)"));
    // Lockstep equals the simulator bit for bit, so the tuned target is met over TCP too.
    assert!(s["bits_per_edge_to"]["1e-6"].is_u64(), "{}", s["bits_per_edge_to"]);
    assert_eq!(s["decoder_agreement"], 1.0);
}

/// Ten firms on a path: the consensus is slow (lambda_2 / lambda_N about 0.025), and the target
/// takes runs of thousands of simulated seconds.
const SLOW_COURNOT: &str = r#"
[game]
kind = "cournot"
players = 10
intercept = 20.0
slope = 0.5
marginal_cost = [1, 2, 3, 1, 2, 3, 1, 2, 3, 1]
[graph]
kind = "path"
"#;

/// Every `--flag` in `text` is a flag of `qnash <cmd>`.
fn flags_exist(text: &str, cmd: &str) {
    let help = String::from_utf8_lossy(&run_ok(qnash().args([cmd, "--help"])).stdout).to_string();
    for w in text.split(|c: char| !(c.is_ascii_alphanumeric() || c == '-')).filter(|w| w.starts_with("--")) {
        assert!(help.contains(w), "`{w}` is suggested but `qnash {cmd}` has no such flag:\n{text}");
    }
}

#[test]
fn a_tuner_out_of_time_says_what_it_reached_and_suggests_only_flags_that_exist() {
    let dir = tmpdir("tune-slow");
    let p = write(&dir, "slow.toml", SLOW_COURNOT);
    // A second is not enough for this game, whatever the machine.
    let err = run_err(qnash().arg("tune").arg(&p).args(["--time-limit", "1", "--target", "1e-12", "--out"]).arg(dir.join("tune")));
    assert!(err.contains("stopped at the time limit of 1 s"), "{err}");
    assert!(err.contains("the best reached error/error(0) = "), "{err}");
    assert!(err.contains("falling at") || err.contains("was not falling"), "{err}");
    flags_exist(&err, "tune");
    // The tune-first step of qnash sim names its own knobs, none of them a flag sim lacks.
    let err = run_err(qnash().env("QNASH_TUNE_SECONDS", "1").arg("sim").arg(&p).arg("--out").arg(dir.join("sim")));
    assert!(err.contains("QNASH_TUNE_SECONDS") && err.contains("stopped at the time limit"), "{err}");
    flags_exist(&err, "sim");
}

/// Small bare files of two kinds on a star and a path, as `qnash bench bare` runs them (each a
/// `qnash sim` that tunes first): each converges to the target or says why. The whole campaign,
/// 4 to 50 players over every kind and graph, is `qnash bench bare` (docs/tuning.md).
#[test]
fn bare_files_on_a_star_and_a_path_converge_in_sim_or_say_why() {
    let dir = tmpdir("bare-campaign");
    let out = run_ok(
        qnash()
            .args(["bench", "bare", "--players", "4", "--graphs", "star,path", "--kinds", "quadratic,energy"])
            .args(["--time-limit", "15", "--json", "--out"])
            .arg(&dir),
    );
    let rows: Vec<serde_json::Value> = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(rows.len(), 4, "{rows:?}");
    for r in &rows {
        match r["outcome"].as_str().unwrap() {
            "converged" => assert!(r["relative_error"].as_f64().unwrap() <= 1e-6, "{r}"),
            "explained" => {
                let m = r["message"].as_str().unwrap();
                assert!(m.contains("the best reached") && m.contains("QNASH_TUNE_SECONDS"), "{r}");
            }
            _ => panic!("neither converged nor explained: {r}"),
        }
        assert!(dir.join(format!("bare-{}-{}-4.toml", r["kind"].as_str().unwrap(), r["graph"].as_str().unwrap())).exists());
    }
}
