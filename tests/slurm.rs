//! The Slurm self-tests. deploy/slurm/selftest.sh: a single-node Slurm brought up under a
//! temporary folder runs the paper scenario through sbatch and srun, and the result must equal
//! `qnash sim` bit for bit. deploy/slurm/multinode-selftest.sh: three slurmd nodes in network
//! namespaces run it with neighbours on different nodes, survive an nft partition between two
//! nodes, and match a single machine's per-edge bandwidth. Both run when Slurm and munge are
//! installed and we are root (.ci/run installs them), and SKIP with a message otherwise.

mod common;
use common::*;

use std::process::Command;

fn have(tool: &str) -> bool {
    Command::new("sh").arg("-c").arg(format!("command -v {tool}")).output().is_ok_and(|o| o.status.success())
}

/// The first of `tools` that is missing, or "root" when we are not root.
fn missing(tools: &[&str]) -> Option<String> {
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("root".into());
    }
    tools.iter().find(|t| !have(t)).map(|t| t.to_string())
}

/// Runs a script of deploy/slurm with our binary; returns its success and its whole output.
fn script(name: &str) -> (bool, String) {
    let out = Command::new("bash").arg(root().join("deploy/slurm").join(name)).env("QNASH", env!("CARGO_BIN_EXE_qnash")).output().unwrap();
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

fn stdout_of(args: &[&str]) -> String {
    String::from_utf8_lossy(&Command::new(args[0]).args(&args[1..]).output().unwrap().stdout).into_owned()
}

#[test]
fn slurm_selftest_runs_the_paper_scenario_through_srun() {
    if let Some(m) = missing(&["slurmctld", "slurmd", "munged"]) {
        eprintln!("SKIP slurm selftest: needs {m} (it runs as root with slurm-wlm and munge installed)");
        return;
    }
    let (ok, text) = script("selftest.sh");
    assert!(ok, "selftest failed:\n{text}");
    assert!(text.contains("equals qnash sim bit for bit"), "{text}");
}

#[test]
fn slurm_multinode_selftest_spreads_the_ring_over_three_namespaced_nodes() {
    if let Some(m) = missing(&["slurmctld", "slurmd", "munged", "ip", "nft", "nsenter"]) {
        eprintln!("SKIP slurm multi-node selftest: needs {m} (it runs as root with slurm-wlm, munge, iproute2 and nftables installed)");
        return;
    }
    let (ok, text) = script("multinode-selftest.sh");
    assert!(ok, "multi-node selftest failed:\n{text}");
    for line in [
        "equals qnash sim bit for bit",
        "trajectory.csv identical to qnash sim",
        "no two neighbours on one node",
        "lost 0, duplicated 0, decoder agreement 1.0",
        "equal a single-machine qnash run on all 10 directed edges",
        "multinode: passed",
    ] {
        assert!(text.contains(line), "missing {line:?} in:\n{text}");
    }
    // The script names its objects after a tag it prints; none may outlive it.
    let tag = text.split("bridge qsmbr").nth(1).and_then(|r| r.split(',').next()).expect("the script prints its bridge").to_string();
    let netns = stdout_of(&["ip", "netns", "list"]);
    assert!(!netns.contains(&format!("qsm{tag}-")), "namespaces of tag {tag} left behind:\n{netns}");
    let links = stdout_of(&["ip", "-o", "link", "show"]);
    assert!(!links.contains(&format!("qsmbr{tag}")) && !links.contains(&format!("qsmv{tag}-")), "links of tag {tag} left behind:\n{links}");
}
