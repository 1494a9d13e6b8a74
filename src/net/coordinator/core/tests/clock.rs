//! The lockstep grant, and the real-time clock the players keep from the coordinator's anchors.

use std::time::Duration;

use super::*;

/// The clock anchors sent, one per broadcast: (tick, due in, until).
fn clocks(out: &[Output]) -> Vec<(u64, Duration, u64)> {
    let mut c: Vec<_> = out
        .iter()
        .filter_map(|o| {
            if let Output::Send { msg: ToPlayer::Clock { k, due_in, until, .. }, .. } = o {
                Some((*k, *due_in, *until))
            } else {
                None
            }
        })
        .collect();
    c.dedup();
    c
}

const MS: Duration = Duration::from_millis(1);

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
fn real_time_anchors_the_players_clocks_and_max_lag_holds_them_for_the_slowest_player() {
    let mut cfg = config(setup(""), ClockMode::Realtime);
    cfg.max_lag = Some(2);
    let mut run = Run::new(cfg);
    // period 0.1 s at time-scale 10: a tick every 10 ms of run time. Tick 0 is due now.
    let ticks = run.core.cfg.setup.sampling().ticks;
    assert_eq!(clocks(&run.start()), vec![(0, Duration::ZERO, ticks)]);
    // --max-lag is looked at every tick, so the coordinator wakes at each.
    assert_eq!(run.core.poll_timeout(), Some(10 * MS));
    run.fire();
    assert_eq!(run.core.next_tick, 2);
    run.fire();
    assert_eq!(run.now, 20 * MS);
    // Tick 3 is three ahead of players that did nothing: the clocks hold before it.
    assert!(matches!(run.core.stage, Stage::RtLag { k: 3, .. }));
    assert_eq!(clocks(&run.outputs).last(), Some(&(3, 10 * MS, 3)), "on the schedule: tick 3 is due at 30 ms");
    run.now = 100 * MS;
    assert!(clocks(&run.feed(Input::Timeout)).is_empty(), "a look at the bounds releases nothing");
    // Held for 80 ms, so the clock's origin moved by as much: tick 3 is due at 80 + 30 ms.
    assert_eq!(clocks(&run.all_done(1)), vec![(3, 10 * MS, ticks)]);
    assert_eq!(run.core.poll_timeout(), Some(110 * MS));
    run.fire();
    assert_eq!(run.core.next_tick, 4);
    // One sample a wake at its deadline (10, 20 and 110 ms), each on time.
    let j = crate::report::network::Jitter::of(&run.core.telemetry.coordinator_lateness_us);
    assert_eq!((j.samples, j.max_ms), (3, 0.0));
}

#[test]
fn the_coordinator_wakes_for_anchors_and_looks_not_for_every_tick() {
    let mut run = Run::new(config(setup(""), ClockMode::Realtime));
    let ticks = run.core.cfg.setup.sampling().ticks;
    run.start();
    let (mut anchors, mut wakes) = (vec![(Duration::ZERO, 0)], 0);
    while run.now < Duration::from_secs(1) {
        let out = run.fire();
        wakes += 1;
        for (k, due_in, until) in clocks(&out) {
            // Every anchor names the next tick and its due time on the one schedule.
            assert_eq!((run.now + due_in, until), (k as u32 * 10 * MS, ticks), "{k}");
            assert_eq!(k, run.core.next_tick);
            anchors.push((run.now, k));
        }
    }
    // The first anchors of the epoch come close together (the gaps double from 1 ms, each
    // rounded up to a tick), then one every look at the bounds.
    let times: Vec<u64> = anchors.iter().map(|a| a.0.as_millis() as u64).collect();
    assert_eq!(&times[..9], &[0, 10, 20, 30, 50, 90, 140, 190, 240], "{times:?}");
    assert!(times.windows(2).skip(5).all(|w| w[1] - w[0] == 50), "{times:?}");
    // Anchors and looks at the bounds, the record's flushes and the watch: about 40 a second.
    assert!(wakes <= 50, "100 ticks went by in {wakes} wakes");
    assert_eq!(run.core.next_tick, 101, "and every one was walked");
    let mut late = Run::new(config(setup(""), ClockMode::Realtime));
    late.start();
    while late.now < 30 * MS {
        late.fire();
    }
    // Woken 3 ms late (its wake was at 50 ms), it walks ticks 4 and 5, and the anchor of tick 6
    // still says it is due at 60 ms.
    late.now = 53 * MS;
    assert_eq!(clocks(&late.feed(Input::Timeout)), vec![(6, 7 * MS, ticks)]);
}

#[test]
fn a_stalled_coordinator_walks_every_overdue_tick_at_once_and_reports_its_stall() {
    let mut run = Run::new(config(setup(""), ClockMode::Realtime));
    let ticks = run.core.cfg.setup.sampling().ticks;
    run.start();
    // No input for a second: 100 ticks of 10 ms are overdue, and the gap is the core's own stall.
    run.now = Duration::from_secs(1);
    let out = run.feed(Input::Timeout);
    assert_eq!(run.core.next_tick, 101);
    assert_eq!(clocks(&out), vec![(101, 10 * MS, ticks)], "the players' clocks never stopped: anchored from the next tick");
    let stalls = &run.core.stalls.stalls;
    assert_eq!(stalls.len(), 1, "{stalls:?}");
    assert_eq!(stalls[0].seconds, 1.0);
    // Its next look is the next tick's: only the second anchor of the epoch went out, and the
    // third follows it closely.
    assert_eq!(run.core.poll_timeout(), Some(Duration::from_millis(1010)));
}

#[test]
fn the_players_clocks_wait_at_a_faults_tick_until_the_coordinator_started_it() {
    let faults = "[[faults]]\nat = 3\nkind = \"partition\"\ntarget = [1, 2]\nduration = 0.3\n";
    let mut run = Run::new(config(setup(faults), ClockMode::Realtime));
    let ticks = run.core.cfg.setup.sampling().ticks;
    assert_eq!(clocks(&run.start()), vec![(0, Duration::ZERO, 3)], "up to the partition's tick");
    run.fire();
    run.fire();
    assert!(clocks(&run.outputs).iter().all(|c| c.2 == 3), "{:?}", clocks(&run.outputs));
    let out = run.fire();
    let sent = sent(&run, &out);
    let fault = sent.iter().position(|(_, m)| matches!(m, ToPlayer::LinkFault { .. })).expect("the partition starts");
    let clock = sent.iter().position(|(_, m)| matches!(m, ToPlayer::Clock { .. })).expect("then the clocks go on");
    assert!(fault < clock, "the fault reaches a player before its clock may run the tick");
    // Past it, up to the next fault's tick or the run's end.
    let ToPlayer::Clock { k, due_in, until, .. } = &sent[clock].1 else { unreachable!() };
    assert_eq!((*k, *due_in), (4, 10 * MS));
    assert!(*until > 3 && *until <= ticks, "{until}");
}

#[test]
fn a_walk_of_overdue_ticks_ends_a_fault_at_the_first_tick_due_once_its_time_is_up() {
    // 0.3 s of simulated time at time-scale 10: 30 ms of wall time from tick 3, so it ends at
    // tick 6 (due at 60 ms).
    let faults = "[[faults]]\nat = 3\nkind = \"partition\"\ntarget = [1, 2]\nduration = 0.3\n";
    let mut run = Run::new(config(setup(faults), ClockMode::Realtime));
    run.start();
    while run.core.next_tick <= 3 {
        run.fire();
    }
    // Asleep until 95 ms: ticks 4 to 9 are walked at once.
    run.now = 95 * MS;
    run.feed(Input::Timeout);
    assert_eq!(run.core.next_tick, 10);
    assert_eq!(run.core.telemetry.faults[0].end_tick, Some(6), "{:?}", run.core.telemetry.faults[0]);
}

#[test]
fn a_clock_sent_before_the_overdue_ticks_are_walked_names_the_first_tick_to_come() {
    let mut run = Run::new(config(setup(""), ClockMode::Realtime));
    let ticks = run.core.cfg.setup.sampling().ticks;
    run.start();
    // Tick 1 was due at 10 ms; at 34 ms, before any walk, ticks 1 to 3 are past.
    run.core.now = 34 * MS;
    let ToPlayer::Clock { k, due_in, until, .. } = run.core.clock_msg().expect("real time") else { unreachable!() };
    assert_eq!((k, due_in, until), (4, 6 * MS, ticks));
}
