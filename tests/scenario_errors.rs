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

/// `qnash ARGS` under a 4 GB address-space limit (as the review ran it): a refusal must come
/// before any large allocation. Returns stderr.
fn refused_within_4gb(args: &[&str]) -> String {
    refused_within(4_000_000_000, args)
}

/// `qnash ARGS` under an address-space limit of `bytes`, refused with an error (not killed).
fn refused_within(bytes: u64, args: &[&str]) -> String {
    use std::os::unix::process::CommandExt;
    let mut c = qnash();
    // An error's backtrace, symbolised from the debug binary, needs more than a tight limit.
    c.args(args).env("RUST_BACKTRACE", "0").env("RUST_LIB_BACKTRACE", "0");
    // SAFETY: the closure runs in the forked child before exec and only calls setrlimit.
    unsafe {
        c.pre_exec(move || {
            let r = libc::rlimit { rlim_cur: bytes, rlim_max: bytes };
            libc::setrlimit(libc::RLIMIT_AS, &r);
            Ok(())
        });
    }
    let out = c.output().unwrap();
    assert!(!out.status.success(), "accepted: {args:?}");
    assert!(out.status.code().is_some(), "{args:?} did not end with an error but {}", out.status);
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A paper-scenario run with one fault, through `qnash run`, refused before any process starts.
fn fault_refused(fault: &str, extra: &[&str]) -> String {
    let set = format!("faults=[{fault}]");
    let mut args = vec!["run", "--quiet", "--set", &set];
    args.extend(extra);
    refused_within_4gb(&args)
}

#[test]
fn hostile_sizes_are_refused_naming_the_key_and_the_limit() {
    let costs: String = (0..100_000).map(|_| "1.0").collect::<Vec<_>>().join(", ");
    let cournot = format!("[game]\nkind = \"cournot\"\nplayers = 100000\nintercept = 10.0\nslope = 1.0\nmarginal_cost = [{costs}]\n[graph]\nkind = \"ring\"\n");
    let dir = tmpdir("hostile-sizes");
    let p = write(&dir, "cournot.toml", &cournot);
    let err = refused_within_4gb(&["sim", p.to_str().unwrap()]);
    assert!(err.contains("game.players") && err.contains("100000 players") && err.contains("limit of 10000"), "{err}");
    let err = refused_within_4gb(&["sim", "--set", "run.duration=1e7"]);
    assert!(err.contains("run.duration") && err.contains("limit of 10000000 ticks"), "{err}");
    // 1,000 Cournot players on the complete graph: 8 GB of copies (999 of 1,000 values each).
    // (The run's length costs no memory: its samples stream to the trajectory file.)
    let costs: String = (0..1000).map(|_| "1.0").collect::<Vec<_>>().join(", ");
    let dense = format!("[game]\nkind = \"cournot\"\nplayers = 1000\nintercept = 10.0\nslope = 1.0\nmarginal_cost = [{costs}]\n[graph]\nkind = \"complete\"\n");
    // One process holds them (`qnash sim`, 7.5 GiB), 1,001 processes do not (`qnash run`).
    let dense = write(&dir, "dense.toml", &dense);
    let err = refused_within_4gb(&["run", "--quiet", dense.to_str().unwrap(), "--out", dir.join("dense").to_str().unwrap()]);
    assert!(err.contains("7.5 GiB of estimates") && err.contains("1001 processes") && err.contains("limit of 16.0 GiB"), "{err}");
    // 2,000 on the complete graph: 1,999,000 edges, refused before a list of them is built.
    let denser = std::fs::read_to_string(&dense)
        .unwrap()
        .replace("players = 1000", "players = 2000")
        .replace(&format!("[{costs}]"), &format!("[{}]", (0..2000).map(|_| "1.0").collect::<Vec<_>>().join(", ")));
    let err = refused_within_4gb(&["sim", write(&dir, "denser.toml", &denser).to_str().unwrap()]);
    assert!(err.contains("graph.kind") && err.contains("1999000 edges") && err.contains("limit of 1000000"), "{err}");
    // 5 players of 4,001 actions each: n = 20,005.
    let d = format!("game.d=[{}]", (1..=4001).map(|v| format!("{v}.0")).collect::<Vec<_>>().join(", "));
    let err = refused_within_4gb(&["sim", "--set", &d]);
    assert!(err.contains("game.d") && err.contains("n = 20005") && err.contains("limit of 20000"), "{err}");
    let blocks = format!("[game]\nkind = \"quadratic\"\nblocks = [{0}, {0}, {0}]\nH = []\nh = []\n[graph]\nkind = \"ring\"\n", i64::MAX);
    let err = refused_within_4gb(&["sim", write(&dir, "blocks.toml", &blocks).to_str().unwrap()]);
    assert!(err.contains("game.blocks"), "{err}");
    let big = format!("{}\n# {}\n", base(), "x".repeat(5 << 20));
    let err = refused_within_4gb(&["sim", write(&dir, "big.toml", &big).to_str().unwrap()]);
    assert!(err.contains("more than the limit of 4194304 bytes"), "{err}");
    // RK4's sub-steps have a limit; the exact step needs none.
    let err = refused_within_4gb(&["sim", "--integrator", "rk4", "--set", "dynamics.alpha=1e12"]);
    assert!(err.contains("dynamics.alpha") && err.contains("limit of 100000"), "{err}");
    // The exact run of those gains loads; what would step RK4 is refused up front or left out.
    let err = refused_within_4gb(&["sim", "--compare", "--set", "dynamics.alpha=1e12"]);
    assert!(err.contains("--compare") && err.contains("dynamics.alpha") && err.contains("100000 sub-steps"), "{err}");
    let out = tmpdir("huge-gains");
    run_ok(qnash().args(["sim", "--set", "dynamics.alpha=1e12", "--out"]).arg(&out));
    let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!((s["integrator"].as_str(), s["substeps"].is_null(), s["step_check"].is_null()), (Some("exact"), true, true), "{s}");
    let err = refused_within_4gb(&["sim", "--set", "dynamics.integrator=euler"]);
    assert!(err.contains("dynamics.integrator") && err.contains("\"exact\" or \"rk4\"") && err.contains("euler"), "{err}");
    let err = refused_within_4gb(&["sim", "--set", "quantizer.period=1e300"]);
    assert!(err.contains("quantizer.period") && err.contains("limit of 3600 s"), "{err}");
}

/// The parser's memory grows with what it holds, about 200 bytes a value and 1 KB a key, so
/// each of these 4 MiB texts took it 110 to 520 MB before it could be refused; under a 256 MB
/// address space the first two aborted. The scan refuses them before the parser starts.
#[test]
fn texts_the_parser_would_swell_on_are_refused_before_it_starts() {
    let dir = tmpdir("pre-parse");
    let head = "[game]\nkind = \"cournot\"\nplayers = 2\nintercept = 10.0\nslope = 1.0\n";
    let ones = vec!["1"; 2_000_000].join(",");
    let long = format!("{head}marginal_cost = [{ones}]\n[graph]\nkind = \"ring\"\n");
    let keys: Vec<String> = (0..400_000).map(|i| format!("k{i}=1")).collect();
    let inline = format!("{head}marginal_cost = [1, 2]\nx = {{{}}}\n[graph]\nkind = \"ring\"\n", keys.join(","));
    let headers = format!("{head}marginal_cost = [1, 2]\n[graph]\nkind = \"ring\"\n{}", "[[faults]]\n".repeat(350_000));
    let deep = format!("{head}marginal_cost = {}1, 2{}\n[graph]\nkind = \"ring\"\n", "[".repeat(100), "]".repeat(100));
    for (name, text, key, limit) in [
        ("long", long, "game.marginal_cost", "more than 499500 elements, the limit"),
        ("inline", inline, "game.x", "more than 65536 keys and table headers, the limit"),
        ("headers", headers, "faults", "more than 65536 keys and table headers, the limit"),
        ("deep", deep, "game.marginal_cost", "nested more than 8 deep, the limit"),
    ] {
        assert!(text.len() <= 4 << 20, "{name} is within the size limit");
        let p = write(&dir, &format!("{name}.toml"), &text);
        let err = refused_within(256 << 20, &["sim", p.to_str().unwrap()]);
        assert!(err.contains(&format!("key `{key}`")) && err.contains(limit), "{name}: {err}");
    }
    // An override's value is scanned before it is parsed too (one argument holds at most 128 KiB).
    let set = format!("game.d={}10{}", "[".repeat(9), "]".repeat(9));
    let err = refused_within(256 << 20, &["sim", "--set", &set]);
    assert!(err.contains(&format!("--set {set}")) && err.contains("nested more than 8 deep"), "{err}");
}

#[test]
fn huge_initial_estimates_are_refused_before_the_automatic_l0_passes_its_limit() {
    let err = refused_within_4gb(&[
        "sim",
        "--set",
        "init.actions=[1e308, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]",
        "--set",
        "init.offset_step=0.0",
    ]);
    assert!(err.contains("`init`") && err.contains("L0") && err.contains("limit of 1048576"), "{err}");
}

#[test]
fn hostile_fault_durations_are_refused_naming_the_fault_and_the_limit() {
    let err = fault_refused("{at=10,kind=\"pause\",target=2,duration=1e300}", &[]);
    assert!(err.contains("faults[0].duration") && err.contains("longer than the run (40 s)"), "{err}");
    let err = fault_refused("{at=10,kind=\"delay\",target=[1,2],duration=1.0,ms=1e300}", &[]);
    assert!(err.contains("faults[0].ms") && err.contains("longer than the run (40 s)"), "{err}");
    let err = fault_refused("{at=10,kind=\"kill\",target=2,duration=1e9}", &[]);
    assert!(err.contains("faults[0].duration") && err.contains("longer than the run"), "{err}");
    let err = fault_refused("{at=390,kind=\"kill\",target=2,duration=2.0}", &[]);
    assert!(err.contains("faults[0].duration") && err.contains("after the run's last tick at 39.900 s"), "{err}");
    let err = fault_refused("{at=10,kind=\"garbage\",target=2,connections=4000000000}", &[]);
    assert!(err.contains("faults[0].connections") && err.contains("limit of 100000"), "{err}");
    let err = fault_refused("{at=10,kind=\"partition\",target=[1,2],duration=1.0}", &["--time-scale", "1e-300"]);
    assert!(err.contains("--time-scale") && err.contains("[0.001, 1000000]"), "{err}");
    for flag in [["--time-scale", "nan"], ["--time-scale=-1", ""], ["--wait-bound", "1e300"], ["--tag-every", "0"]] {
        let args: Vec<&str> = ["run", "--quiet"].into_iter().chain(flag.into_iter().filter(|a| !a.is_empty())).collect();
        let err = refused_within_4gb(&args);
        assert!(err.contains(flag[0].split('=').next().unwrap()), "{err}");
    }
    let err = refused_within_4gb(&["bench", "clock", "--period-ms", "1e300"]);
    assert!(err.contains("--period-ms") && err.contains("60000"), "{err}");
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

#[test]
fn huge_game_parameters_are_refused_before_they_overflow_the_game() {
    for set in ["game.c=1e308", "game.c=-1e308", "game.a=[1e308,0.91,0.86,0.81,0.76]"] {
        let err = refused_within_4gb(&["ne", "--set", set]);
        assert!(err.contains("larger in magnitude than the limit"), "{set}: {err}");
    }
}

#[test]
fn a_parse_error_on_a_huge_line_is_a_short_message() {
    let line = format!("[extra]\nx = \"{}\" oops\n", "a".repeat(3 << 20));
    let (err, _) = refused("huge-line", &(base() + &line));
    assert!(err.len() < 8000, "{} bytes of error", err.len());
    assert!(err.contains("more bytes"), "the message says it was cut: {}", &err[..err.len().min(500)]);
}

#[test]
fn a_name_that_is_not_one_plain_folder_name_is_refused_and_nothing_is_written_outside() {
    let dir = tmpdir("names");
    let work = dir.join("work");
    std::fs::create_dir_all(&work).unwrap();
    let named = |name: &str| base().replace("name = \"paper-energy\"", &format!("name = {name}"));
    for (name, why) in [
        ("\"../../escape\"", "path separator"),
        ("\"/tmp/escape\"", "path separator"),
        ("\"a\\\\b\"", "path separator"),
        ("\"..\"", "starts with a dot"),
        ("\".hidden\"", "starts with a dot"),
        ("\"\"", "must not be empty"),
        ("\"a\\u0000b\"", "control character"),
        ("\"tab\\there\"", "control character"),
    ] {
        let p = write(&dir, "s.toml", &named(name));
        // Without --out: the name alone decides where the outputs go.
        let err = run_err(qnash().arg("sim").arg(&p).current_dir(&work));
        assert!(err.contains("key `name`") && err.contains(why), "{name}: {err}");
    }
    assert!(!dir.join("escape").exists(), "nothing written outside results/");
    assert!(!work.join("results").exists(), "a refused scenario writes nothing");
    let long = format!("\"{}\"", "n".repeat(256));
    let err = run_err(qnash().arg("sim").arg(write(&dir, "s.toml", &named(&long))).current_dir(&work));
    assert!(err.contains("key `name`") && err.contains("limit of 255 bytes"), "{err}");
    // A name taken from the file's name obeys the same rule, and says where it came from.
    let unnamed = base().replace("name = \"paper-energy\"\n", "");
    let err = run_err(qnash().arg("sim").arg(write(&dir, ".hidden.toml", &unnamed)).current_dir(&work));
    assert!(err.contains("key `name`") && err.contains("the file's name"), "{err}");
    run_ok(qnash().arg("sim").arg(write(&dir, "fine.toml", &named("\"plain-name_1.0\""))).current_dir(&work));
    assert!(work.join("results/plain-name_1.0/summary.json").exists());
}
