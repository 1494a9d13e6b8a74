//! The README and docs/ stay true to the tree and to the commands: every source path they name
//! exists, the across-hosts example runs as written, and the README's scenario converges.

mod common;
use common::*;

/// The first block opened by `fence` whose text starts with `first`, without its fences.
fn fenced<'a>(text: &'a str, fence: &str, first: &str) -> &'a str {
    let start = text.find(&format!("{fence}{first}")).unwrap_or_else(|| panic!("no {fence:?} block starting {first:?}")) + fence.len();
    &text[start..start + text[start..].find("```").expect("its closing fence")]
}

/// README.md and every page of docs/.
fn pages() -> Vec<(String, String)> {
    let mut v = vec![("README.md".to_string(), std::fs::read_to_string(root().join("README.md")).unwrap())];
    let mut docs: Vec<_> = std::fs::read_dir(root().join("docs")).unwrap().map(|e| e.unwrap().path()).collect();
    docs.sort();
    for d in docs.into_iter().filter(|d| d.extension().is_some_and(|e| e == "md")) {
        v.push((d.display().to_string(), std::fs::read_to_string(&d).unwrap()));
    }
    v
}

#[test]
fn every_path_the_readme_and_the_docs_name_exists() {
    let mut named = 0;
    for (page, text) in pages() {
        for quoted in text.split('`').skip(1).step_by(2) {
            let path = quoted.split_whitespace().next().unwrap_or("");
            let known = ["src/", "bin/", "tests/", "deploy/", "scenarios/", "fuzz/"].iter().any(|p| path.starts_with(p));
            if known && !path.contains('<') && !path.contains('*') && !path.contains("...") {
                named += 1;
                assert!(root().join(path).exists(), "{page} names {path}, which does not exist");
            }
        }
        // A link to another page resolves from the page's own folder.
        let dir = std::path::Path::new(&page).parent().map(|p| p.to_path_buf()).unwrap_or_default();
        for link in text.split("](").skip(1).filter_map(|l| l.split(')').next()) {
            if link.starts_with("http") || link.starts_with('#') {
                continue;
            }
            let target = link.split('#').next().unwrap_or("");
            let base = if dir.is_absolute() { dir.clone() } else { root().join(&dir) };
            assert!(base.join(target).exists(), "{page} links to {link}, which does not exist");
        }
    }
    assert!(named > 20, "the README names its layout ({named} paths found)");
}

/// The README's own scenario, as a user would save it: it converges in `qnash sim`.
#[test]
fn the_readmes_scenario_converges() {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let toml = fenced(&text, "```toml\n", "");
    let dir = tmpdir("readme-scenario");
    std::fs::write(dir.join("my.toml"), toml).unwrap();
    run_ok(qnash().arg("sim").arg(dir.join("my.toml")).arg("--out").arg(dir.join("out")));
    let s = json(&dir.join("out/summary.json"));
    assert_eq!(s["schema_version"], 1, "docs/outputs.md documents this version");
    let (e0, e) = (s["initial_error"].as_f64().unwrap(), s["final_error"].as_f64().unwrap());
    assert!(e / e0 < 1e-6, "{e} from {e0}");
}

/// The across-hosts example, run as docs/across-hosts.md gives it: a coordinator and five players started
/// by hand on 127.0.0.1. It ends clean, with the simulator's final states.
#[test]
fn the_across_hosts_example_runs_verbatim() {
    let text = std::fs::read_to_string(root().join("docs/across-hosts.md")).unwrap();
    let block = fenced(&text, "```sh\n", "");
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

/// A line with its numbers and its run folder masked and its spacing collapsed: what stays
/// when a run on another day prints other figures.
fn shape(line: &str) -> String {
    if line.starts_with("wrote ") {
        return "wrote DIR".into();
    }
    let numeric = |c: char| c.is_ascii_digit() || ".e-+".contains(c);
    let mut out = String::new();
    let mut token = String::new();
    let flush = |token: &mut String, out: &mut String| {
        out.push_str(if token.chars().any(|c| c.is_ascii_digit()) { "#" } else { token });
        token.clear();
    };
    for c in line.chars() {
        if numeric(c) {
            token.push(c);
        } else {
            flush(&mut token, &mut out);
            out.push(c);
        }
    }
    flush(&mut token, &mut out);
    out.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// Every line of the README's `qnash run` sample has the shape of the line `qnash run` prints
/// now, in the same order.
#[test]
fn the_readmes_sample_is_what_qnash_run_prints_numbers_aside() {
    let text = std::fs::read_to_string(root().join("README.md")).unwrap();
    let sample = fenced(&text, "```\n", "scenario paper-energy");
    let dir = tmpdir("readme-sample");
    std::os::unix::fs::symlink(root().join("scenarios"), dir.join("scenarios")).unwrap();
    let out = qnash().args(["run", "scenarios/paper-energy.toml", "--out"]).arg(dir.join("run")).current_dir(&dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let printed = String::from_utf8(out.stdout).unwrap();
    let want: Vec<String> = sample.lines().map(shape).collect();
    let got: Vec<String> = printed.lines().map(shape).collect();
    assert_eq!(want, got, "the README's sample against what qnash run printed:\n{printed}");
}
