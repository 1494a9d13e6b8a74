//! The numeric-core commands end to end, through the real binary.

mod common;
use common::*;

const PRINTED_NE: [f64; 15] =
    [3.7608, 4.7165, 5.6722, 7.4709, 8.3692, 9.2675, 11.1473, 11.9816, 12.8159, 14.7838, 15.5462, 16.3086, 18.3724, 19.0535, 19.7345];

#[test]
fn ne_json_reproduces_the_papers_equilibrium() {
    let out = run_ok(qnash().args(["ne"]).arg(scenario("paper-energy.toml")).arg("--json"));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let ne: Vec<f64> = serde_json::from_value(v["ne"].clone()).unwrap();
    assert_eq!(ne.len(), 15);
    for (x, p) in ne.iter().zip(PRINTED_NE) {
        assert!((x - p).abs() < 1e-4, "{x} vs printed {p}");
    }
    assert!(v["residual"].as_f64().unwrap() < 1e-9);
}

#[test]
fn sim_on_the_paper_scenario_meets_the_bar_and_writes_everything() {
    let dir = tmpdir("sim-paper");
    run_ok(qnash().arg("sim").arg(scenario("paper-energy.toml")).arg("--out").arg(&dir));
    let s = json(&dir.join("summary.json"));
    for key in [
        "scenario",
        "mode",
        "players",
        "n",
        "ne",
        "initial_error",
        "final_error",
        "convergence_rate",
        "ticks",
        "period",
        "levels",
        "initial_levels",
        "payload_bits_per_message",
        "theoretical_bits_per_message",
        "bandwidth_bound_bps",
        "measured_bandwidth_bps",
        "saturations",
        "final_states",
        "wall_seconds",
    ] {
        assert!(s.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(s["levels"], 1);
    assert_eq!(s["period"], 0.1);
    assert!(s["ticks"].as_u64().unwrap() as f64 * 0.1 <= 40.0 + 1e-9);
    assert_eq!(s["payload_bits_per_message"], 24);
    assert!((s["theoretical_bits_per_message"].as_f64().unwrap() - 15.0 * 3f64.log2()).abs() < 1e-9);
    assert!((s["measured_bandwidth_bps"].as_f64().unwrap() - 240.0).abs() < 1e-9);
    assert!(s["final_error"].as_f64().unwrap() <= 1e-4, "final error {}", s["final_error"]);
    assert!(s["saturations"].is_u64());
    assert!(s["step_check"].as_f64().unwrap() < 1e-6, "RK4 sub-steps not negligible: {}", s["step_check"]);
    // Trajectory: header t, error, 5 per-player errors, 5 x 15 estimates; ticks + 1 rows.
    let traj = std::fs::read_to_string(dir.join("trajectory.csv")).unwrap();
    let mut lines = traj.lines();
    assert_eq!(lines.next().unwrap().split(',').count(), 2 + 5 + 75);
    assert_eq!(lines.count() as u64, s["ticks"].as_u64().unwrap() + 1);
    let edges = std::fs::read_to_string(dir.join("edges.csv")).unwrap();
    assert_eq!(edges.lines().count(), 1 + 10, "ring of 5: 10 directed edges");
    for f in ["fig3_estimates.png", "fig3_estimates.svg", "fig4_error.png", "fig4_error.svg"] {
        let bytes = std::fs::read(dir.join(f)).unwrap();
        assert!(bytes.len() > 1000, "{f} is too small to be a plot");
    }
    assert_eq!(&std::fs::read(dir.join("fig4_error.png")).unwrap()[..4], b"\x89PNG");
}

#[test]
fn a_long_run_keeps_every_tick_s_errors_estimates_every_m_ticks_and_figures_of_a_bounded_size() {
    let dir = tmpdir("sim-long");
    // 2 x 10^4 ticks, estimates every 7: 2858 rows keep them (k = 0, 7, ... and the end).
    run_ok(qnash().arg("sim").args(["--set", "run.duration=2000", "--telemetry-every", "7", "--out"]).arg(&dir));
    let s = json(&dir.join("summary.json"));
    let t = &s["trajectory"];
    assert_eq!((t["rows"].as_u64(), t["estimates_every"].as_u64(), t["format"].as_str()), (Some(20_001), Some(7), Some("csv")));
    let text = std::fs::read_to_string(dir.join("trajectory.csv")).unwrap();
    let rows: Vec<Vec<&str>> = text.lines().skip(1).map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 20_001);
    let with = rows.iter().filter(|r| !r[7].is_empty()).count();
    assert_eq!((with as u64, t["estimate_rows"].as_u64().unwrap()), (20_000 / 7 + 2, with as u64));
    assert!(rows.iter().all(|r| r.len() == 82 && !r[1].is_empty()), "every row has its t and errors");
    // The figures are reduced to 600 columns: the same size whatever the length.
    let short = tmpdir("sim-short");
    run_ok(qnash().arg("sim").arg("--out").arg(&short));
    for f in ["fig3_estimates.svg", "fig4_error.svg"] {
        let (long, base) = (std::fs::metadata(dir.join(f)).unwrap().len(), std::fs::metadata(short.join(f)).unwrap().len());
        assert!(long < 2 * base + 100_000, "{f}: {long} bytes against {base} for 400 ticks");
    }
    assert_eq!(s["plot_columns"], 600);
    // Nothing else is a number of ticks.
    let bad = qnash().args(["sim", "--telemetry-every", "0"]).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("--telemetry-every") && err.contains("at least 1"), "{err}");
    // A lockstep window wider than the rows the coordinator holds would lose honest rows.
    let bad = qnash().args(["run", "--quiet", "--window", "1000000"]).arg("--out").arg(tmpdir("wide-window")).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success() && err.contains("--window 1000000") && err.contains("26214"), "{err}");
}

#[test]
fn sim_is_deterministic_and_overrides_take_effect() {
    let (a, b, c) = (tmpdir("det-a"), tmpdir("det-b"), tmpdir("det-c"));
    run_ok(qnash().arg("sim").arg("--out").arg(&a));
    run_ok(qnash().arg("sim").arg("--out").arg(&b));
    run_ok(qnash().args(["sim", "--set", "quantizer.levels=2", "--set", "run.duration=10"]).arg("--out").arg(&c));
    let (sa, sb, sc) = (json(&a.join("summary.json")), json(&b.join("summary.json")), json(&c.join("summary.json")));
    assert_eq!(sa["final_states"], sb["final_states"]);
    assert_eq!(std::fs::read(a.join("trajectory.csv")).unwrap(), std::fs::read(b.join("trajectory.csv")).unwrap());
    assert_eq!(sc["levels"], 2);
    assert_eq!(sc["ticks"], 100);
    assert_eq!(sc["payload_bits_per_message"], 35); // ceil(15 log2 5) = ceil(34.83)
}

#[test]
fn compare_runs_all_three_modes() {
    let dir = tmpdir("compare");
    run_ok(qnash().args(["sim", "--compare", "--set", "run.duration=20"]).arg("--out").arg(&dir));
    let f64s = json(&dir.join("summary-sampled-f64.json"));
    let cont = json(&dir.join("summary-continuous.json"));
    assert_eq!(f64s["payload_bits_per_message"], 64 * 15);
    assert!(cont["payload_bits_per_message"].is_null());
    // Ideal communication converges at least as well as 3-level quantization.
    let q = json(&dir.join("summary.json"));
    assert!(cont["final_error"].as_f64().unwrap() <= q["final_error"].as_f64().unwrap());
    assert!(f64s["final_error"].as_f64().unwrap() < 1e-3);
}

#[test]
fn design_json_has_every_key_and_the_ring_spectrum() {
    let out = run_ok(qnash().args(["design", "--json"]).arg(scenario("paper-energy.toml")));
    let d: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in [
        "mu",
        "theta",
        "theta_f",
        "lambda2",
        "lambda_n",
        "nu",
        "gamma",
        "rho",
        "period",
        "scale0",
        "levels",
        "initial_levels",
        "bits_per_message",
        "bandwidth_bound_bps",
        "b0_bps",
        "c1",
        "c2",
        "rate_distortion_bound_bps",
        "conditions",
    ] {
        assert!(d.get(key).is_some(), "design lacks {key}");
    }
    assert!((d["lambda2"].as_f64().unwrap() - 1.381966).abs() < 1e-6);
    assert!((d["lambda_n"].as_f64().unwrap() - 3.618034).abs() < 1e-6);
    let conds = d["conditions"].as_array().unwrap();
    assert!(conds.iter().all(|c| c["name"].is_string() && c["holds"].is_boolean() && c["detail"].is_string()));
    // The shipped paper parameters are practical, not the theory's: the gain condition fails.
    assert_eq!(conds.iter().find(|c| c["name"] == "gain").unwrap()["holds"], false);
    assert!(d["b0_bps"].as_f64().unwrap() > d["rate_distortion_bound_bps"].as_f64().unwrap());
}

#[test]
fn the_theory_scenario_satisfies_every_condition_and_converges() {
    let out = run_ok(qnash().args(["design", "--json"]).arg(scenario("paper-theory.toml")));
    let d: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for c in d["conditions"].as_array().unwrap() {
        assert_eq!(c["holds"], true, "condition {} fails: {}", c["name"], c["detail"]);
    }
    let dir = tmpdir("theory");
    run_ok(qnash().arg("sim").arg(scenario("paper-theory.toml")).arg("--out").arg(&dir));
    let s = json(&dir.join("summary.json"));
    assert_eq!(s["saturations"], 0, "the theory guarantees an unsaturated quantizer");
    let bound = d["gamma"].as_f64().unwrap();
    let (e0, e1) = (s["initial_error"].as_f64().unwrap(), s["final_error"].as_f64().unwrap());
    // Theorem 1: the error decays at least at rate gamma (V <= a(t) bound, so |x~| <= sqrt(Nn) M0 e^{-gamma t}).
    assert!(e1 < e0 * (-bound * 60.0).exp() * 10.0, "final {e1} vs initial {e0}");
}

#[test]
fn logs_to_a_redirected_stderr_carry_no_colour_codes() {
    let dir = tmpdir("sim-log-colour");
    let out = run_ok(qnash().env("RUST_LOG", "info").args(["sim", "--design", "theory", "--out"]).arg(&dir));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("theory design overrides"), "the log line is there: {err}");
    assert!(!err.contains('\u{1b}'), "an escape code in a log that is not a terminal: {err:?}");
}

#[test]
fn sim_design_theory_uses_the_design() {
    let dir = tmpdir("design-theory");
    run_ok(qnash().args(["sim", "--design", "theory", "--set", "run.duration=2"]).arg("--out").arg(&dir));
    let s = json(&dir.join("summary.json"));
    let out = run_ok(qnash().args(["design", "--json"]));
    let d: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["levels"], d["levels"]);
    assert_eq!(s["period"], d["period"]);
    assert_eq!(s["saturations"], 0);
}

#[test]
fn sweep_writes_csv_and_plot_and_finds_a_bandwidth() {
    let dir = tmpdir("sweep");
    run_ok(
        qnash().args(["sweep", "--gamma", "0.4,0.8", "--periods", "0.1,0.2", "--max-levels", "2", "--threads", "2"]).arg("--out").arg(&dir),
    );
    let csv = std::fs::read_to_string(dir.join("sweep.csv")).unwrap();
    let mut rows = csv.lines();
    let header: Vec<&str> = rows.next().unwrap().split(',').collect();
    for col in ["gamma", "period", "levels", "measured_bps", "b0_bps", "rate_distortion_bps", "saturations"] {
        assert!(header.contains(&col), "sweep.csv lacks {col}");
    }
    let first: Vec<&str> = rows.next().unwrap().split(',').collect();
    let idx = |c: &str| header.iter().position(|h| *h == c).unwrap();
    assert_eq!(first[idx("gamma")], "0.4");
    let b: f64 = first[idx("measured_bps")].parse().expect("gamma 0.4 converges within the grid");
    let rd: f64 = first[idx("rate_distortion_bps")].parse().unwrap();
    assert!(b > rd, "no scheme beats the rate-distortion bound: {b} vs {rd}");
    assert!(dir.join("fig5_sweep.png").exists() && dir.join("fig5_sweep.svg").exists());
}

#[test]
fn other_game_kinds_and_graphs_run() {
    let dir = tmpdir("kinds");
    let cournot = write(
        &dir,
        "cournot.toml",
        r#"
name = "cournot"
[game]
kind = "cournot"
players = 6
intercept = 20.0
slope = 0.5
marginal_cost = [1, 2, 3, 1, 2, 3]
[graph]
kind = "grid"
[init]
actions = [0, 0, 0, 0, 0, 0]
[dynamics]
alpha = 8.0
epsilon = 8.0
[quantizer]
period = 0.1
levels = 2
scale0 = 5.0
decay = 0.3
[run]
duration = 60.0
"#,
    );
    run_ok(qnash().arg("sim").arg(&cournot).arg("--out").arg(dir.join("c")));
    let s = json(&dir.join("c/summary.json"));
    assert!(s["final_error"].as_f64().unwrap() < 1e-4, "cournot final error {}", s["final_error"]);
    assert_eq!(s["payload_bits_per_message"], 14); // ceil(6 log2 5) = ceil(13.93)
    let quad = write(
        &dir,
        "quad.toml",
        r#"
name = "quad"
[game]
kind = "quadratic"
blocks = [1, 2]
H = [[2.0, 0.3, 0.0], [0.3, 3.0, 0.5], [0.1, 0.5, 2.5]]
h = [1.0, -1.0, 0.5]
[graph]
edges = [[1, 2]]
weights = [1.5]
[init]
estimates = [[1, 1, 1], [-1, 0, 2]]
[dynamics]
alpha = 2.0
epsilon = 1.0
[quantizer]
period = 0.05
levels = 3
initial_levels = 4
scale0 = 1.0
decay = 0.3
[run]
duration = 30.0
"#,
    );
    run_ok(qnash().arg("sim").arg(&quad).arg("--out").arg(dir.join("q")));
    let s = json(&dir.join("q/summary.json"));
    assert!(s["final_error"].as_f64().unwrap() < 1e-3);
    assert_eq!(s["initial_levels"], 4);
}

#[test]
fn random_graph_seed_is_logged_and_reproducible() {
    let (a, b) = (tmpdir("seed-a"), tmpdir("seed-b"));
    let set = ["--set", "graph.kind=\"random\"", "--set", "graph.seed=3", "--set", "graph.p=0.7", "--set", "run.duration=5"];
    let out = run_ok(qnash().arg("sim").args(set).arg("--out").arg(&a));
    assert!(String::from_utf8_lossy(&out.stdout).contains("seed graph: 3"));
    run_ok(qnash().arg("sim").args(set).arg("--out").arg(&b));
    let (sa, sb) = (json(&a.join("summary.json")), json(&b.join("summary.json")));
    assert_eq!(sa["seeds"], serde_json::json!([["graph", 3]]));
    assert_eq!(sa["final_states"], sb["final_states"]);
    assert_eq!(std::fs::read(a.join("edges.csv")).unwrap(), std::fs::read(b.join("edges.csv")).unwrap());
}
