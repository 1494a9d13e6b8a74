//! Links with a capacity and a delay: lockstep over a channel against `qnash sim` over the same
//! channel, a link slower than its stream, and what a channel refuses.

mod common;
use common::*;

use common::{run_summary as net, sim_summary as sim};

fn edges(s: &serde_json::Value) -> &Vec<serde_json::Value> {
    s["channel"]["edges"].as_array().expect("a run over a channel reports its edges")
}

#[test]
fn lockstep_over_a_2400_bit_s_10_ms_channel_equals_the_simulation_bit_for_bit() {
    let d = tmpdir("channel-2400");
    let set = ["--set", "channel.capacity_bps=2400", "--set", "channel.delay=0.01"];
    let s = sim(&d.join("sim"), &set);
    let r = net(&d.join("run"), &set);
    assert_eq!(
        std::fs::read_to_string(d.join("sim/trajectory.csv")).unwrap(),
        std::fs::read_to_string(d.join("run/trajectory.csv")).unwrap(),
        "every error and estimate, as the exact f64s"
    );
    assert_eq!(s["final_states_sha256"], r["final_states_sha256"]);
    assert_eq!(s["channel"], r["channel"], "the receivers measured what the simulator's channels did");
    assert_eq!(r["verdict"], "clean");
    assert_eq!(r["messages_lost"], 0);
    // The delay changes the run: not the zero-delay one.
    let plain = sim(&d.join("plain"), &[]);
    assert_ne!(plain["final_states_sha256"], s["final_states_sha256"]);
    assert!(s["final_error"].as_f64().unwrap() < 1e-6, "it still converges: {}", s["final_error"]);
    assert_eq!(edges(&r).len(), 10);
    for e in edges(&r) {
        let u = e["channel_utilisation"].as_f64().unwrap();
        assert!(u > 0.0 && u <= 1.0, "{e}");
        assert_eq!(e["saturated"], false, "{e}");
        assert_eq!(e["frames_late"], 0, "a 3-byte frame crosses in 20 ms of a 100 ms period: {e}");
    }
}

#[test]
fn a_200_bit_s_channel_under_the_payload_saturates_every_link_and_still_ends_clean() {
    let d = tmpdir("channel-200");
    let set = ["--set", "channel.capacity_bps=200", "--set", "run.duration=10"];
    let s = sim(&d.join("sim"), &set);
    let r = net(&d.join("run"), &set);
    assert_eq!(s["final_states_sha256"], r["final_states_sha256"]);
    assert_eq!(s["channel"], r["channel"]);
    assert_eq!(r["verdict"], "clean", "nothing was lost; lateness is the channel's");
    assert_eq!(r["messages_lost"], 0);
    assert_eq!(r["channel"]["saturated_links"], 10);
    for e in edges(&r) {
        assert!(e["channel_utilisation"].as_f64().unwrap() >= 0.95, "{e}");
        assert!(e["offered_bps"].as_f64().unwrap() > 200.0, "{e}");
        // The backlog drains after the end: about a third of the run's frames behind, at 250
        // bit/s offered over 200.
        let drain = e["drain_s"].as_f64().unwrap();
        assert!(drain > 1.0 && drain < 10.0, "{e}");
    }
}

#[test]
fn real_time_over_a_2400_bit_s_channel_ends_clean_and_near_the_simulation() {
    let d = tmpdir("channel-rt-2400");
    let set = ["--set", "channel.capacity_bps=2400", "--set", "channel.delay=0.01"];
    let s = sim(&d.join("sim"), &set);
    let r = net(&d.join("run"), &[&set[..], &["--clock", "realtime", "--time-scale", "10"]].concat());
    assert_eq!(r["verdict"], "clean", "{}", r["verdict_reasons"]);
    assert_eq!(r["messages_lost"], 0);
    for e in edges(&r) {
        let u = e["channel_utilisation"].as_f64().unwrap();
        assert!(u > 0.0 && u <= 1.0, "{e}");
    }
    let (fs, fr) = (s["final_error"].as_f64().unwrap(), r["final_error"].as_f64().unwrap());
    assert!((fr / fs).log10().abs() <= 1.0, "real time {fr:e} against the simulator's {fs:e}");
}

#[test]
fn real_time_over_200_bit_s_saturates_every_link_loses_nothing_and_ends_clean() {
    let d = tmpdir("channel-rt-200");
    let set = ["--set", "channel.capacity_bps=200", "--set", "run.duration=10", "--clock", "realtime", "--time-scale", "10"];
    let r = net(&d.join("run"), &set);
    assert_eq!(r["verdict"], "clean", "{}", r["verdict_reasons"]);
    assert_eq!(r["messages_lost"], 0);
    assert_eq!(r["coordinator_stalls"].as_array().unwrap().len(), 0, "waiting for the backlog is no stall");
    assert_eq!(r["channel"]["saturated_links"], 10);
    for e in edges(&r) {
        assert!(e["channel_utilisation"].as_f64().unwrap() >= 0.95, "{e}");
        assert!(e["drain_s"].as_f64().unwrap() > 0.0, "the backlog crossed after the end: {e}");
    }
}

#[test]
fn a_channel_is_refused_with_one_tick_late_frames_a_zero_capacity_and_other_tags_in_lockstep() {
    let d = tmpdir("channel-refused");
    let err = run_err(qnash().args(["sim", "--one-tick-late", "--set", "channel.capacity_bps=2400", "--out"]).arg(d.join("late")));
    assert!(err.contains("--one-tick-late") && err.contains("[channel]"), "{err}");
    let err = run_err(qnash().args(["run", "--quiet", "--set", "channel.capacity_bps=0", "--out"]).arg(d.join("zero")));
    assert!(err.contains("channel.capacity_bps") && err.contains("positive"), "{err}");
    // Lockstep over a channel keeps the simulator's framing: other tags would move every arrival.
    let err =
        run_err(qnash().args(["run", "--quiet", "--tag-every", "16", "--set", "channel.capacity_bps=2400", "--out"]).arg(d.join("tags")));
    assert!(err.contains("--tag-every 64") && err.contains("bit-identical"), "{err}");
}

#[test]
fn the_capacity_delay_sweep_finds_where_the_paper_scenario_stops_converging() {
    let d = tmpdir("channel-sweep");
    let out = run_ok(qnash().args(["sweep", "--capacity", "1,4,16", "--delay", "0,0.2", "--tol", "1e-6", "--out"]).arg(&d));
    let text = String::from_utf8_lossy(&out.stdout);
    for f in ["channel.csv", "channel.json", "channel.png", "channel.svg"] {
        assert!(d.join(f).exists(), "missing {f}");
    }
    let j = json(&d.join("channel.json"));
    assert_eq!(j["points"].as_array().unwrap().len(), 6);
    // At the bound a frame takes a whole period to cross, as late as --one-tick-late: no
    // convergence; four times the bound does, without delay; a delay of two periods never.
    let least = j["least"].as_array().unwrap();
    let (bps, ratio) = (least[0][1][0].as_f64().unwrap(), least[0][1][1].as_f64().unwrap());
    assert!(ratio > 1.0 && ratio <= 4.0, "{text}");
    assert!((bps / j["bound_bps"].as_f64().unwrap() - ratio).abs() < 1e-9);
    assert!(least[1][1].is_null(), "{text}");
    assert!(text.contains("delay 0.2 s: no capacity of the grid converged"), "{text}");
}

#[test]
fn the_tuner_tunes_for_the_channel_it_is_given() {
    let d = tmpdir("channel-tune");
    run_ok(qnash().args(["tune", "--set", "channel.capacity_bps=300", "--set", "channel.delay=0.01", "--budget", "300", "--out"]).arg(&d));
    let j = json(&d.join("tune.json"));
    // Over a channel T decides how late a frame comes, so it is searched; and the channel, not a
    // one-tick-late variant, decides lateness.
    assert_eq!(j["period_searched"], true);
    let checks: Vec<String> = j["checks"].as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap().to_string()).collect();
    assert!(!checks.iter().any(|c| c.contains("one tick late")), "{checks:?}");
    let tuned = std::fs::read_to_string(d.join("tuned.toml")).unwrap();
    assert!(tuned.contains("[channel]") && tuned.contains("capacity_bps = 300"), "the tuned file keeps its channel: {tuned}");
}
