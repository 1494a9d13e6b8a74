//! The edges of a run, where verdicts used to be untrue: a kill before the first frame, faults
//! at the last ticks, a clock the machine cannot hold, and a stalled coordinator. Each run ends
//! with the verdict its measured facts support.

mod common;
use common::faulted::*;
use common::*;

const KILL_AT_0: &str = "{at=0,kind=\"kill\",target=1,duration=0.3}";

#[test]
fn a_player_killed_before_its_first_frame_restarts_from_its_exact_initial_estimate() {
    let d = tmpdir("edges-tick0");
    for (tag, args) in [
        ("ring", vec!["--checkpoint"]),
        ("star", vec!["--set", "graph.kind=\"star\""]),
        ("f64", vec!["--checkpoint", "--set", "run.mode=\"sampled-f64\""]),
    ] {
        let sim_args: Vec<&str> = args.iter().copied().filter(|a| *a != "--checkpoint").collect();
        let base = sim(&d.join(format!("{tag}-sim")), &sim_args);
        let s = run(&d.join(tag), &args, KILL_AT_0);
        // The star does not converge within the paper's run; equality with qnash sim is the test.
        assert_eq!(s["verdict"], "clean", "{tag}: {}", s["verdict_reasons"]);
        assert_eq!(s["decoder_agreement"], 1.0, "{tag}");
        assert_eq!(s["initial_error"], base["initial_error"], "{tag}: the t = 0 row is the scenario's");
        assert_eq!(s["final_states"], base["final_states"], "{tag}");
        let a = std::fs::read(d.join(tag).join("trajectory.csv")).unwrap();
        let b = std::fs::read(d.join(format!("{tag}-sim")).join("trajectory.csv")).unwrap();
        assert!(a == b, "{tag}: trajectory.csv differs from qnash sim's");
    }
}
