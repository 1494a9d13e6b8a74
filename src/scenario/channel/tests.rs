use crate::scenario::{Scenario, ScenarioError, PAPER_ENERGY};

fn load(sets: &[&str]) -> Result<Scenario, ScenarioError> {
    let ov: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Scenario::from_str(PAPER_ENERGY, "paper.toml", &ov)
}

/// The error of a refused channel, checked to name `key`.
fn refused(sets: &[&str], key: &str, says: &str) {
    let err = load(sets).expect_err("refused").to_string();
    assert!(err.contains(&format!("key `{key}`")) && err.contains(says), "{sets:?}: {err}");
}

#[test]
fn a_channel_loads_with_its_defaults_and_overrides() {
    let sc = load(&["channel.capacity_bps=2400", "channel.delay=0.01"]).unwrap();
    let plan = sc.channel.unwrap();
    assert_eq!((plan.default.capacity_bps, plan.default.delay, plan.default.jitter), (2400.0, 0.01, 0.0));
    // Four times a frame and its tag, for the largest frame (the first, at L0 = 2: 5 bytes).
    assert_eq!(plan.default.buffer, 4 * (2 * 5 + 33));
    assert!(load(&[]).unwrap().channel.is_none());
    let text = format!("{PAPER_ENERGY}\n[channel]\ncapacity_bps = 2400\n[[channel.edges]]\nfrom = 2\nto = 1\ndelay = 0.5\n");
    let sc = Scenario::from_str(&text, "x.toml", &[]).unwrap();
    let plan = sc.channel.unwrap();
    use crate::core::id::PlayerId;
    let (p1, p2) = (PlayerId::from_index(0), PlayerId::from_index(1));
    assert_eq!(plan.spec(p2, p1).delay, 0.5);
    assert_eq!(plan.spec(p2, p1).capacity_bps, 2400.0);
    assert_eq!(plan.spec(p1, p2).delay, 0.0);
    assert_ne!(plan.edge_seed(p1, p2), plan.edge_seed(p2, p1));
}

#[test]
fn bad_capacities_delays_and_buffers_are_refused_naming_the_key() {
    refused(&["channel.capacity_bps=0"], "channel.capacity_bps", "positive");
    refused(&["channel.capacity_bps=-5"], "channel.capacity_bps", "positive");
    refused(&["channel.capacity_bps=nan"], "channel.capacity_bps", "positive");
    refused(&["channel.capacity_bps=inf"], "channel.capacity_bps", "positive");
    refused(&["channel.capacity_bps=2400", "channel.delay=inf"], "channel.delay", "finite");
    refused(&["channel.capacity_bps=2400", "channel.delay=-0.1"], "channel.delay", "finite");
    refused(&["channel.capacity_bps=2400", "channel.delay=41"], "channel.delay", "longer than the run");
    refused(&["channel.capacity_bps=2400", "channel.jitter=nan"], "channel.jitter", "finite");
    refused(&["channel.capacity_bps=2400", "channel.buffer=3"], "channel.buffer", "whole frame");
}

#[test]
fn a_channel_too_slow_for_one_frame_within_the_run_is_refused_with_the_figure() {
    // The first frame's 5 bytes at 0.5 bit/s: 80 s, the run is 40 s.
    refused(&["channel.capacity_bps=0.5"], "channel.capacity_bps", "takes 8.0000e1 s to cross");
    // And a delay that leaves no time for it.
    refused(&["channel.capacity_bps=24", "channel.delay=39.5"], "channel.delay", "not within the run");
}

#[test]
fn a_link_that_falls_behind_too_far_is_refused_naming_what_keeps_up() {
    // 10^7 ticks at a twentieth of the stream's rate: nearly every frame still in flight at the
    // end, 67 bytes each on 10 links.
    refused(&["channel.capacity_bps=12", "run.duration=1000000"], "channel.capacity_bps", "keeps up with the stream");
    // The same capacity over the paper's 400 ticks is only slow.
    assert!(load(&["channel.capacity_bps=12"]).is_ok());
}

#[test]
fn overrides_must_name_an_edge_of_the_graph_once() {
    let with = |edges: &str| format!("{PAPER_ENERGY}\n[channel]\ncapacity_bps = 2400\n{edges}");
    let err = |edges: &str| Scenario::from_str(&with(edges), "x.toml", &[]).expect_err("refused").to_string();
    let e = err("[[channel.edges]]\nfrom = 1\nto = 3\n");
    assert!(e.contains("channel.edges[0]") && e.contains("not an edge"), "{e}");
    let e = err("[[channel.edges]]\nfrom = 0\nto = 1\n");
    assert!(e.contains("player ids run from 1 to 5"), "{e}");
    let e = err("[[channel.edges]]\nfrom = 1\nto = 2\n[[channel.edges]]\nfrom = 1\nto = 2\ndelay = 1\n");
    assert!(e.contains("given twice"), "{e}");
    let e = err("[[channel.edges]]\nfrom = 1\nto = 2\ncapacity_bps = 0\n");
    assert!(e.contains("channel.edges[0].capacity_bps"), "{e}");
}

#[test]
fn a_channel_is_refused_where_it_has_nothing_to_carry_or_meets_faults() {
    refused(&["channel.capacity_bps=2400", "run.mode=continuous"], "channel", "nothing to carry");
    let text = format!(
        "{PAPER_ENERGY}\n[channel]\ncapacity_bps = 2400\n[[faults]]\nat = 10\nkind = \"partition\"\ntarget = [1, 2]\nduration = 1.0\n"
    );
    let e = Scenario::from_str(&text, "x.toml", &[]).expect_err("refused").to_string();
    assert!(e.contains("not supported yet"), "{e}");
}
