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
