//! The lockstep grant and the real-time release of ticks.

use std::time::Duration;

use super::*;

fn ticks(out: &[Output]) -> Vec<u64> {
    let mut k: Vec<u64> =
        out.iter().filter_map(|o| if let Output::Send { msg: ToPlayer::Tick { k }, .. } = o { Some(*k) } else { None }).collect();
    k.dedup();
    k
}

#[test]
fn lockstep_grants_a_window_past_the_slowest_player_and_never_past_the_next_fault() {
    let faults = "[[faults]]\nat = 20\nkind = \"partition\"\ntarget = [1, 2]\nduration = 0.3\n";
    let mut run = Run::new(config(setup(faults), ClockMode::Lockstep));
    assert_eq!(grants(&run.start()), vec![8], "the first window");
    // The grant moves only when the slowest player does.
    for n in 1..=4 {
        assert_eq!(grants(&run.done(n, 4)), Vec::<u64>::new());
    }
    assert_eq!(grants(&run.done(5, 4)), vec![12]);
    assert_eq!(grants(&run.all_done(15)), vec![20], "held at the partition's tick");
    let out = run.all_done(20);
    let to_link = |p: PlayerId| sent(&run, &out).iter().any(|(to, m)| *to == p && matches!(m, ToPlayer::LinkFault { .. }));
    assert!(to_link(id(1)) && to_link(id(2)), "the partition starts once every player reached its tick");
    assert_eq!(grants(&out), vec![28], "then the window goes on past it");
    assert_eq!(run.core.next_tick, 20);
}

#[test]
fn real_time_releases_tick_k_at_k_periods_and_max_lag_holds_it_for_the_slowest_player() {
    let mut cfg = config(setup(""), ClockMode::Realtime);
    cfg.max_lag = Some(2);
    let mut run = Run::new(cfg);
    // period 0.1 s at time-scale 10: a tick every 10 ms of run time.
    assert_eq!(ticks(&run.start()), vec![0]);
    assert_eq!(run.core.poll_timeout(), Some(Duration::from_millis(10)));
    assert_eq!(ticks(&run.fire()), vec![1]);
    assert_eq!(ticks(&run.fire()), vec![2]);
    assert_eq!(run.now, Duration::from_millis(20));
    // Tick 3 is three ahead of players that did nothing: held, with no tick deadline.
    assert!(matches!(run.core.stage, Stage::RtLag { k: 3, .. }));
    run.now = Duration::from_millis(100);
    assert!(ticks(&run.feed(Input::Timeout)).is_empty(), "a look at the bounds releases nothing");
    let out = run.all_done(1);
    assert!(ticks(&out).is_empty());
    // Held for 80 ms, so the clock's origin moved by as much: tick 3 is due at 80 + 30 ms.
    assert_eq!(run.core.poll_timeout(), Some(Duration::from_millis(110)));
    assert_eq!(ticks(&run.fire()), vec![3]);
    let j = crate::report::network::Jitter::of(&run.core.telemetry.coordinator_lateness_us);
    assert_eq!((j.samples, j.max_ms), (4, 0.0));
}

#[test]
fn a_stalled_coordinator_sends_every_overdue_tick_at_once_and_reports_its_stall() {
    let mut run = Run::new(config(setup(""), ClockMode::Realtime));
    run.start();
    // No input for a second: 100 ticks of 10 ms are overdue, and the gap is the core's own stall.
    run.now = Duration::from_secs(1);
    let out = run.feed(Input::Timeout);
    assert_eq!(ticks(&out), (1..=100).collect::<Vec<u64>>());
    let stalls = &run.core.stalls.stalls;
    assert_eq!(stalls.len(), 1, "{stalls:?}");
    assert_eq!(stalls[0].seconds, 1.0);
    assert_eq!(run.core.poll_timeout(), Some(Duration::from_millis(1010)));
}
