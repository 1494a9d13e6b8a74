//! deploy/slurm/selftest.sh: a single-node Slurm brought up under a temporary folder runs the
//! paper scenario through sbatch and srun, and the result must equal `qnash sim` bit for bit.
//! Runs when Slurm and munge are installed and we are root (.ci/run installs them).

mod common;
use common::*;

#[test]
fn slurm_selftest_runs_the_paper_scenario_through_srun() {
    let have = |tool: &str| {
        std::process::Command::new("sh").arg("-c").arg(format!("command -v {tool}")).output().is_ok_and(|o| o.status.success())
    };
    // SAFETY: geteuid has no preconditions.
    let is_root = unsafe { libc::geteuid() } == 0;
    if !(is_root && have("slurmctld") && have("slurmd") && have("munged")) {
        eprintln!("SKIP slurm selftest: needs root, slurm-wlm and munge (apt-get install slurm-wlm munge)");
        return;
    }
    let out = std::process::Command::new("bash")
        .arg(root().join("deploy/slurm/selftest.sh"))
        .env("QNASH", env!("CARGO_BIN_EXE_qnash"))
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "selftest failed:\n{text}");
    assert!(text.contains("equals qnash sim bit for bit"), "{text}");
}
