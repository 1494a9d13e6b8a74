//! The OS-level partition: players in network namespaces, a link cut by an nft drop rule.
//! Needs root, iproute2 and nftables (.ci/run installs them); skipped with a message otherwise.

mod common;
use common::*;

#[test]
fn os_partition_between_namespaces_is_survived_bit_for_bit() {
    if let Some(missing) = qnash::net::netns::unavailable() {
        eprintln!("SKIP os-level partition test: needs {missing}");
        return;
    }
    let d = tmpdir("netns");
    run_ok(qnash().arg("sim").arg("--out").arg(d.join("sim")));
    let set = "faults=[{at=100,kind=\"os-partition\",target=[2,3],duration=0.5}]";
    run_ok(qnash().args(["run", "--quiet", "--set", set]).arg("--out").arg(d.join("run")));
    let (s, r) = (json(&d.join("sim/summary.json")), json(&d.join("run/summary.json")));
    assert_eq!(s["final_states"], r["final_states"], "a kernel-level cut in lockstep changes no bit");
    assert_eq!(r["decoder_agreement"], 1.0);
    assert_eq!(r["messages_lost"], 0);
    assert_eq!(r["messages_duplicated"], 0);
    let f = &r["faults"][0];
    assert_eq!(f["kind"], "os-partition");
    assert!(f["recovered_after_s"].is_number(), "{f}");
    let run = json(&d.join("run/run.json"));
    let listen = run["players"][0]["listen"].as_str().unwrap();
    assert!(listen.starts_with("10.201."), "players ran in their namespaces: {listen}");
    let left = std::process::Command::new("ip").args(["netns", "list"]).output().unwrap();
    let tag = format!("qn{}-", run["coordinator_pid"].as_u64().unwrap() % 100_000);
    assert!(!String::from_utf8_lossy(&left.stdout).contains(&tag), "namespaces were removed");
}
