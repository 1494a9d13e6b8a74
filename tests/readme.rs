//! The README stays true to the tree: every source path it names exists.

mod common;
use common::*;

#[test]
fn every_path_the_readme_names_exists() {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let mut named = 0;
    for quoted in text.split('`').skip(1).step_by(2) {
        let path = quoted.split_whitespace().next().unwrap_or("");
        let known = ["src/", "bin/", "tests/", "deploy/", "scenarios/", "fuzz/"].iter().any(|p| path.starts_with(p));
        if known && !path.contains('<') && !path.contains('*') {
            named += 1;
            assert!(root().join(path).exists(), "README names {path}, which does not exist");
        }
    }
    assert!(named > 20, "the README names its layout ({named} paths found)");
}

/// The across-hosts example, run as the README gives it: a coordinator and five players started
/// by hand on 127.0.0.1. It ends clean, with the simulator's final states.
#[test]
fn the_across_hosts_example_runs_verbatim() {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let section = &text[text.find("### Across hosts and under Slurm").expect("the section")..];
    let start = section.find("```sh\n").expect("its sh block") + 6;
    let block = &section[start..start + section[start..].find("```").unwrap()];
    let dir = tmpdir("readme-across");
    std::os::unix::fs::symlink(root().join("scenarios"), dir.join("scenarios")).unwrap();
    let bin = std::path::Path::new(env!("CARGO_BIN_EXE_qnash")).parent().unwrap();
    let path = format!("{}:{}", bin.display(), std::env::var("PATH").unwrap_or_default());
    run_ok(std::process::Command::new("timeout").args(["300", "bash", "-e", "-c", block]).current_dir(&dir).env("PATH", path));
    let s = json(&dir.join("results/across/summary.json"));
    assert_eq!(s["verdict"], "clean", "{s}");
    let sim = dir.join("sim");
    run_ok(qnash().arg("sim").arg("--out").arg(&sim));
    assert_eq!(s["final_states"], json(&sim.join("summary.json"))["final_states"]);
}
