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
