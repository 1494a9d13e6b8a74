//! A game of one's own through the library: `examples/custom_game.rs` registers a non-affine
//! kind and runs it as `qnash sim` and as `qnash run` does, its own binary re-executed as the
//! coordinator and as every player.

mod common;

use std::path::PathBuf;
use std::process::{Command, Output};

use common::{qnash, tmpdir};

/// The example's binary, beside the qnash binary. `cargo test` builds every example before it
/// runs a test; `cargo test --test custom_game` alone does not (nor can a test build it: cargo
/// holds the build folder's lock while tests run), so build it first there.
fn example() -> Command {
    let bin = PathBuf::from(env!("CARGO_BIN_EXE_qnash"));
    let exe = bin.parent().expect("the binary's folder").join("examples").join("custom_game");
    assert!(exe.exists(), "{} is not built: run the whole `cargo test`, or `cargo build --example custom_game` first", exe.display());
    Command::new(exe)
}

fn text(o: &Output) -> (String, String) {
    (String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned())
}

fn summary(path: PathBuf) -> serde_json::Value {
    let t = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&t).unwrap()
}

#[test]
fn the_example_runs_its_game_in_sim_and_as_player_processes_to_a_clean_verdict() {
    let dir = tmpdir("custom-game");
    let out = example().current_dir(&dir).env("RUST_BACKTRACE", "0").output().expect("spawn the example");
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "exit {}\n{stdout}\n{stderr}", out.status);
    assert!(stdout.contains("Nash equilibrium (Newton"), "{stdout}");
    assert!(stdout.lines().any(|l| l == "verdict: clean"), "{stdout}");
    let results = dir.join("results/custom-game");
    let (sim, run) = (summary(results.join("sim/summary.json")), summary(results.join("run/summary.json")));
    assert_eq!(sim["game"], "convex-cournot");
    assert_eq!(run["verdict"], "clean", "{}", run["verdict_reasons"]);
    // Each player process rebuilt the game from the scenario's text, through the kind the binary
    // registered: lockstep is the simulator bit for bit.
    assert_eq!(sim["final_states_sha256"], run["final_states_sha256"]);
    assert_eq!(sim["digest"], run["digest"]);
    let (e0, e) = (sim["initial_error"].as_f64().unwrap(), sim["final_error"].as_f64().unwrap());
    assert!(e / e0 < 1e-9, "the game converges: {e0} -> {e}");
    assert_eq!(sim["integrator"], "rk4", "a game that is not affine steps RK4");
}

#[test]
fn the_kind_is_known_only_where_it_is_registered_and_its_parameters_are_checked_by_name() {
    let dir = tmpdir("custom-game-errors");
    // The plain qnash binary does not know the kind, and says which kinds it knows.
    let file = dir.join("market.toml");
    std::fs::write(
        &file,
        "[game]\nkind = \"convex-cournot\"\nintercept = 10.0\nslope = 1.0\ncurvature = 0.5\nmarginal_cost = [1.0, 2.0, 3.0]\n[graph]\nkind = \"path\"\n",
    )
    .unwrap();
    let plain = qnash().arg("ne").arg(&file).output().unwrap();
    let (_, err) = text(&plain);
    assert!(!plain.status.success());
    assert!(err.contains("game.kind") && err.contains("unknown kind \"convex-cournot\" (known here: energy, quadratic, cournot)"), "{err}");

    let ne = example().arg("ne").arg(&file).output().unwrap();
    assert!(ne.status.success(), "{:?}", text(&ne));

    for (set, names) in [("game.bogus=1", "game.bogus"), ("game.slope=-1", "slope"), ("game.curvature=\"x\"", "game.curvature")] {
        let o = example().arg("ne").arg(&file).args(["--set", set]).output().unwrap();
        let (_, err) = text(&o);
        assert!(!o.status.success(), "{set} was accepted");
        assert!(err.contains(names) && err.contains("convex-cournot"), "{set}: {err}");
    }
}
