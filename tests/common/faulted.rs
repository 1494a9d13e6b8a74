//! Runs with a fault schedule, and the invariants every faulted run must meet.

use serde_json::Value;

use super::*;

pub fn run(dir: &std::path::Path, args: &[&str], faults: &str) -> Value {
    let set = format!("faults=[{faults}]");
    run_ok(qnash().args(["run", "--quiet"]).args(args).args(["--set", &set]).arg("--out").arg(dir));
    json(&dir.join("summary.json"))
}

pub fn sim(dir: &std::path::Path, args: &[&str]) -> Value {
    run_ok(qnash().arg("sim").args(args).arg("--out").arg(dir));
    json(&dir.join("summary.json"))
}

/// The invariants every faulted run must meet.
pub fn survived(s: &Value, kinds: &[&str]) {
    let fe = s["final_error"].as_f64().unwrap();
    assert!(fe <= 1e-4, "final error {fe}");
    assert_eq!(s["decoder_agreement"], 1.0, "audit: {}", s["audit"]);
    assert_eq!(s["audit"]["final_checks"], s["audit"]["final_agreed"]);
    assert!(s["audit"]["first_divergence"].is_null());
    assert_eq!(s["messages_lost"], 0);
    assert_eq!(s["messages_duplicated"], 0);
    // Every position of every stream is accounted for: sent = applied + refreshed + superseded + lost.
    assert_eq!(s["accounts_close"], true, "{}", s["per_edge"]);
    assert!(s["verdict"] == "clean" || s["verdict"] == "repaired", "verdict {} {}", s["verdict"], s["verdict_reasons"]);
    let faults = s["faults"].as_array().unwrap();
    assert_eq!(faults.len(), kinds.len());
    for (f, k) in faults.iter().zip(kinds) {
        assert_eq!(f["kind"], *k);
        assert!(f["recovered_after_s"].is_number(), "{k} not recovered: {f}");
        assert!(f["recovered_after_ticks"].is_u64());
        assert!(f["recovery_bits"].is_u64());
    }
}
