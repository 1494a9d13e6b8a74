//! Bad scenarios are refused with an error that names the file, the key and the line.

mod common;
use common::*;

fn base() -> String {
    std::fs::read_to_string(scenario("paper-energy.toml")).unwrap()
}

/// Writes `text`, runs `qnash sim` on it and returns stderr.
fn refused(tag: &str, text: &str) -> (String, String) {
    let dir = tmpdir(tag);
    let p = write(&dir, "s.toml", text);
    let err = run_err(qnash().arg("sim").arg(&p).arg("--out").arg(dir.join("out")));
    (err, p.display().to_string())
}

#[test]
fn unknown_key_is_named_with_its_line() {
    let text = base().replace("levels = 1\n", "levels = 1\nlevles = 2\n");
    let line = text.lines().position(|l| l.starts_with("levles")).unwrap() + 1;
    let (err, file) = refused("unknown", &text);
    assert!(err.contains(&file), "{err}");
    assert!(err.contains("levles"), "{err}");
    assert!(err.contains(&format!("line {line}")), "{err}");
}

#[test]
fn nonpositive_period_names_key_and_line() {
    let text = base().replace("period = 0.1", "period = 0.0");
    let line = text.lines().position(|l| l.starts_with("period")).unwrap() + 1;
    let (err, file) = refused("period", &text);
    assert!(err.contains(&file) && err.contains("quantizer.period") && err.contains(&format!("line {line}")), "{err}");
}

#[test]
fn levels_below_one_are_refused() {
    let (err, _) = refused("levels", &base().replace("levels = 1\n", "levels = 0\n"));
    assert!(err.contains("quantizer.levels") && err.contains("L must be"), "{err}");
}

#[test]
fn dimension_mismatch_is_refused() {
    let (err, _) = refused("dims", &base().replace("actions = [-7, -7, 8,", "actions = [-7, 8,"));
    assert!(err.contains("init.actions") && err.contains("n = 15"), "{err}");
    let (err, _) = refused("dims-d", &base().replace("d = [10, 12, 14]", "d = [10, 12]"));
    assert!(err.contains("game.b"), "{err}");
}

#[test]
fn non_finite_numbers_are_refused() {
    let (err, _) = refused("nan", &base().replace("scale0 = 10.0", "scale0 = nan"));
    assert!(err.contains("quantizer.scale0") && err.contains("finite"), "{err}");
    let (err, _) = refused("inf", &base().replace("c = 0.001", "c = inf"));
    assert!(err.contains("game.c"), "{err}");
}

#[test]
fn disconnected_graph_names_its_components() {
    let (err, _) = refused("graph", &base().replace("kind = \"ring\"", "edges = [[1, 2], [2, 3], [4, 5]]"));
    assert!(err.contains("{1, 2, 3}, {4, 5}"), "{err}");
    assert!(err.contains("graph.edges"), "{err}");
}

#[test]
fn non_monotone_game_gives_lambda_min() {
    let (err, _) = refused("monotone", &base().replace("a = [0.96, 0.91, 0.86, 0.81, 0.76]", "a = [0.96, -0.54, -1.04, -1.54, -2.04]"));
    assert!(err.contains("lambda_min") && err.contains("not strongly monotone"), "{err}");
}

#[test]
fn bad_override_is_refused() {
    let err = run_err(qnash().args(["sim", "--set", "quantizer.nosuch=1"]));
    assert!(err.contains("nosuch"), "{err}");
    let err = run_err(qnash().args(["sim", "--set", "quantizer.levels"]));
    assert!(err.contains("key.path=value"), "{err}");
}

#[test]
fn a_tunable_key_takes_a_number_or_auto_and_nothing_else() {
    let text = base().replace("alpha = 3.0", "alpha = \"fast\"");
    let line = text.lines().position(|l| l.starts_with("alpha")).unwrap() + 1;
    let (err, file) = refused("auto-word", &text);
    assert!(err.contains(&file) && err.contains("dynamics.alpha") && err.contains(&format!("line {line}")), "{err}");
    assert!(err.contains("\"auto\""), "{err}");
    let (err, _) = refused("levels-frac", &base().replace("levels = 1\n", "levels = 1.5\n"));
    assert!(err.contains("quantizer.levels") && err.contains("integer"), "{err}");
    let (err, _) = refused("auto-bool", &base().replace("scale0 = 10.0", "scale0 = true"));
    assert!(err.contains("a number or \"auto\""), "{err}");
}

#[test]
fn syntax_error_gives_a_line() {
    let (err, file) = refused("syntax", "name = \"x\"\n[game\nkind = 1\n");
    assert!(err.contains(&file) && err.contains("line 2"), "{err}");
}

mod fuzzlike {
    //! Proptest equivalents of the cargo-fuzz scenario target, in the normal suite.
    use proptest::prelude::*;
    use qnash::scenario::Scenario;

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]
        #[test]
        fn arbitrary_text_never_panics(text in ".{0,400}") {
            let _ = Scenario::from_str(&text, "p.toml", &[]);
        }

        #[test]
        fn mutated_paper_scenarios_never_panic(pos in 0usize..2000, len in 0usize..40, insert in "[\\[\\]=.,0-9a-z\" \n-]{0,20}") {
            let base = qnash::scenario::PAPER_ENERGY;
            let start = pos.min(base.len());
            let end = (start + len).min(base.len());
            let (start, end) = (base.floor_char_boundary(start), base.floor_char_boundary(end));
            let text = format!("{}{}{}", &base[..start], insert, &base[end..]);
            let _ = Scenario::from_str(&text, "p.toml", &[]);
        }

        #[test]
        fn overrides_never_panic(key in "[a-z_.]{0,20}", value in ".{0,20}") {
            let _ = Scenario::from_str(qnash::scenario::PAPER_ENERGY, "p.toml", &[format!("{key}={value}")]);
        }
    }
}
