//! The deterministic world: the production cores (coordinator, nodes, links) under hundreds of
//! seeded fault schedules in seconds, each replayable from (seed, index), one seed's campaign
//! byte-identical twice; and the two bugs it found, each as a schedule that failed before its fix.

use qnash::chaos::schedule::Limits;
use qnash::net::proto::ClockMode;
use qnash::world::run::{run, Ctx};
use qnash::world::schedule::{Mischief, WorldSchedule};
use qnash::world::{campaign, WorldOptions};

fn options(schedules: u64, seed: u64, out: &std::path::Path) -> WorldOptions {
    WorldOptions {
        scenario: None,
        overrides: vec![],
        schedules,
        seed,
        only: None,
        time_scales: vec![10.0, 100.0, 1000.0],
        out: out.to_path_buf(),
        threads: 2,
        progress: false,
    }
}

fn tempdir(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("qnash-test-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// What every schedule must do whatever else it finds: end within its bound, without a panic in
/// any core, in both clocks, with the lockstep runs that lost nothing equal to `qnash sim`.
#[test]
fn five_hundred_world_schedules_end_without_a_panic_and_most_hold_every_invariant() {
    let dir = tempdir("world-500");
    let c = campaign(&options(500, 11, &dir)).expect("the campaign runs");
    assert_eq!(c.schedules, 500);
    assert!(c.lockstep > 150 && c.realtime > 150, "both clocks drawn: {} lockstep, {} real time", c.lockstep, c.realtime);
    assert!(c.bit_identical > 30, "lockstep runs that lost no state match qnash sim bit for bit: {}", c.bit_identical);
    for o in &c.outcomes {
        let fatal = o.failures.iter().find(|f| f.starts_with("a core panicked") || f.starts_with("no end"));
        assert!(fatal.is_none(), "schedule {} ({}): {fatal:?}", o.index, o.faults);
        assert!(o.passed() || o.shrunk.is_some(), "schedule {} failed without a shrunk schedule", o.index);
    }
    // The world is deterministic: these 500 all passed when this was written, and any failure
    // now is a change that broke one.
    assert_eq!(c.failed, 0, "{}", c.report());
}

#[test]
fn one_seed_writes_one_chaos_json_byte_for_byte_and_a_replay_repeats_its_schedule() {
    let (a, b) = (tempdir("world-a"), tempdir("world-b"));
    let ca = campaign(&options(40, 5, &a)).expect("first");
    campaign(&WorldOptions { threads: 1, ..options(40, 5, &b) }).expect("second, on one thread");
    let read = |d: &std::path::Path| std::fs::read(d.join("chaos.json")).expect("chaos.json");
    assert_eq!(read(&a), read(&b));
    let one = tempdir("world-one");
    let replay = campaign(&WorldOptions { only: Some(17), ..options(40, 5, &one) }).expect("replay");
    let (x, y) = (&ca.outcomes[17], &replay.outcomes[0]);
    assert_eq!((x.index, &x.faults, &x.verdict, x.events), (y.index, &y.faults, &y.verdict, y.events));
    assert!(one.join("summary-17.json").exists(), "a replay keeps the run's summary");
}

/// A schedule with only `m` on it, in `clock`.
fn only(ctx: &Ctx, clock: ClockMode, m: Mischief) -> WorldSchedule {
    let lim = Limits { ticks: ctx.ticks(), os_partitions: true, period: ctx.period(), time_scales: &[10.0] };
    let mut s = WorldSchedule::generate(1, 0, ctx.graph(), lim);
    s.clock = clock;
    s.base.faults.clear();
    s.base.stop = None;
    s.base.outlasts = false;
    s.mischief = vec![m];
    s
}

fn id(n: u32) -> qnash::core::id::PlayerId {
    qnash::core::id::PlayerId::from_number(n).expect("ids from 1")
}

/// Forged bytes that parse as frames moved the receiver's stream past the sender's, where the
/// sender's resync could not reach it: the link reconnected forever and lockstep stalled until
/// its wait bound (world schedule 104 of seed 1). A bad stream now resumes from its last tag.
#[test]
fn a_forged_stream_resumes_from_its_last_proven_position_and_the_run_ends() {
    let ctx = Ctx::new(None, &[]).expect("the default scenario");
    let lim = Limits { ticks: ctx.ticks(), os_partitions: true, period: ctx.period(), time_scales: &[10.0, 100.0, 1000.0] };
    // The campaign's schedule 104 of seed 1, shrunk: its forgery alone, at tick 0.
    let s = WorldSchedule::generate(1, 104, ctx.graph(), lim);
    let forged = s.mischief.iter().find_map(|m| match *m {
        Mischief::Forge { from, to, bytes, seed, .. } => Some(Mischief::Forge { at: 0, from, to, bytes, seed }),
        _ => None,
    });
    let mut shrunk = s.clone();
    shrunk.base.faults.clear();
    shrunk.base.stop = None;
    shrunk.mischief = vec![forged.expect("schedule 104 forges")];
    assert_eq!(shrunk.clock, ClockMode::Lockstep);
    let r = run(&ctx, &shrunk);
    assert_eq!(r.status, Some(0), "{} {}", r.error, r.summary["verdict_reasons"]);
}

/// A flipped bit is caught by its tag only after the frames before the tag were applied; the
/// holder's copy diverges and is repaired, but in lockstep the perturbed players saturated and
/// never converged again (final error 0.29 of the initial, world schedule 133 of seed 1). A
/// divergence now turns on the refresh on saturation, as a lost stream does.
#[test]
fn a_flipped_bit_in_lockstep_is_repaired_and_the_run_still_converges() {
    let ctx = Ctx::new(None, &[]).expect("the default scenario");
    for seed in 0..6 {
        let s = only(&ctx, ClockMode::Lockstep, Mischief::Flip { at: 0, from: id(3), to: id(2), seed });
        let r = run(&ctx, &s);
        let (f, i) = (r.summary["final_error"].as_f64().unwrap_or(f64::NAN), r.summary["initial_error"].as_f64().unwrap_or(f64::NAN));
        assert!(f / i <= 1e-4, "flip seed {seed}: final/initial {} ({})", f / i, r.summary["verdict_reasons"]);
    }
}

/// A bit flipped in a stream's last bytes made the receiver parse its end as frames: no tag
/// failed, the end never came, and the player failed at the drain bound without its final report
/// (world schedule 689 of seed 7, shrunk to a kill and a flip at the end). At the drain bound a
/// silent link now resumes from its last verified tag, and its end comes again.
#[test]
fn an_end_lost_to_a_flip_in_the_last_bytes_comes_again_and_the_run_ends_clean() {
    let ctx = Ctx::new(None, &[]).expect("the default scenario");
    let lim = Limits { ticks: ctx.ticks(), os_partitions: true, period: ctx.period(), time_scales: &[10.0, 100.0, 1000.0] };
    let mut s = WorldSchedule::generate(7, 689, ctx.graph(), lim);
    s.base.faults.retain(|f| f.is_player_kill());
    s.base.faults = vec![s.base.faults[0].clone().starting_at(368)];
    let r = run(&ctx, &s);
    assert_eq!(r.status, Some(0), "{} {}", r.error, r.summary["verdict_reasons"]);
}

/// Forged bytes that framed as a data frame but did not decode left the copy behind the link's
/// position: every later frame on that connection was dropped as out of order, and the run's
/// verdict was `diverged` with every copy agreeing (world schedule 815 of seed 7, shrunk to its
/// forgery at tick 0, real time). A frame that does not decode now distrusts the link.
#[test]
fn a_frame_that_does_not_decode_distrusts_its_link_and_nothing_counts_as_lost() {
    let ctx = Ctx::new(None, &[]).expect("the default scenario");
    let lim = Limits { ticks: ctx.ticks(), os_partitions: true, period: ctx.period(), time_scales: &[10.0, 100.0, 1000.0] };
    let mut s = WorldSchedule::generate(7, 815, ctx.graph(), lim);
    assert_eq!(s.clock, ClockMode::Realtime);
    s.base.faults.clear();
    s.base.stop = None;
    s.mischief.retain(|m| matches!(m, Mischief::Forge { .. }));
    s.mischief = s
        .mischief
        .iter()
        .map(|m| match *m {
            Mischief::Forge { from, to, bytes, seed, .. } => Mischief::Forge { at: 0, from, to, bytes, seed },
            ref other => other.clone(),
        })
        .collect();
    let r = run(&ctx, &s);
    assert_eq!(r.summary["messages_duplicated"], 0, "{}", r.summary["verdict_reasons"]);
    assert_ne!(r.status, Some(3), "{}", r.summary["verdict_reasons"]);
}

/// Schedules of seed 1 that failed, each for a reason now fixed:
/// - 409, 1662: a real-time coordinator killed in the first ticks resumed its clock behind the
///   kills it had seen start, and players whose first grant came late skipped tick 0, so their
///   t = 0 row was missing (verdict incomplete with nothing unverifiable);
/// - 517, 1878: the world dropped the bytes a killed player had already written, which TCP
///   delivers before its FIN: a neighbour had a frame whose owner's digest never came;
/// - 732: forged bytes parsed as a full-precision state set a copy to about 1e142 before the tag
///   after it failed, and the run never came back (a state now waits for its tag);
/// - 1707: at time-scale 1000 the links were slower than a tick, frames applied late kept the
///   run from converging, and the verdict was clean (late frames now count against the pace,
///   and the world's real-time links keep up with the clock);
/// - 119, 962: in lockstep a tampered stream's holder saturated and never converged while the
///   coordinator, stopped, could not order the refresh (the holder now turns it on itself);
/// - 394: a divergence in the last ticks had no later check to repair it, though the copies
///   agreed at the end (the final agreement now repairs it);
/// - 985: digests of forged positions reached the coordinator after the copy's reset had, and
///   stayed unverifiable (the node drops those it had not sent);
/// - 613: a rebuild took a copy forged frames had moved furthest along (copies whose link was
///   found tampered with are now unproven), and a distrusted link deadlocked lockstep;
/// - 1717: a flipped frame was taken as good by the next connection's replay when the
///   connection closed for a fault on the other direction (a closing link tags first);
/// - 189, and 242 of seed 7: a repair ordered of a player killed before it carried it out was
///   never ordered again, and a copy disagreed at the end;
/// - 477 of seed 7: two checkpoint flips undid each other, and the campaign took the sound
///   checkpoint restored for a damaged one;
/// - 1496 of seed 3 and 120 of seed 2: forged frames moved a copy past its sender's stream, and
///   the resync that sets such a copy back was refused by the reader as moving the stream the
///   wrong way; the link redialled forever and lockstep stalled;
/// - 1492 of seed 1 and 1940 of seed 2: bytes forged into a stream just before its owner was
///   killed, where no tag could catch them, became the rebuilt stream (a copy now wins over one
///   behind it only where a tag proved its lead, and the owner's checkpoint over copies all found
///   tampered with);
/// - 214 and 929 of seed 2: a stale checkpoint, the only source of its stream left, was restored
///   and reported as checked (it is now `restored unchecked`, also when a neighbour's copy of it,
///   handed out from that same checkpoint, is all there is to compare it with);
/// - 494 of seed 11: a flip turned the tag before a stream's end into frames, and the end was
///   taken with them unproven (an end after untagged items is now tampering);
/// - 700 and 797 of seed 4: a repair queued while its link was down was never sent to a peer
///   with every frame (a repair takes no position), and a copy the audit saw diverge was taken
///   for a rebuild and never repaired after it; an acceptor's live connection to a restarted
///   peer's new process had its items dropped as the old one's, and lockstep stalled;
/// - 1894 and 1185 of seed 9: a copy handed to a restarted player from one found tampered with
///   was shared on as proven and won a later rebuild; and a copy set back below where a restarted
///   player's started left its edge's accounts open.
#[test]
fn schedules_that_failed_for_a_reason_now_fixed_pass() {
    let dir = tempdir("world-fixed");
    let fixed: [(u64, &[u64]); 7] = [
        (1, &[119, 189, 394, 409, 517, 613, 732, 962, 985, 1492, 1662, 1707, 1717, 1878]),
        (7, &[242, 477]),
        (3, &[1496]),
        (2, &[120, 214, 929, 1940]),
        (11, &[494]),
        (4, &[700, 797]),
        (9, &[1185, 1894]),
    ];
    for (seed, indices) in fixed {
        for &index in indices {
            let c = campaign(&WorldOptions { only: Some(index), ..options(2000, seed, &dir) }).expect("replay");
            assert_eq!(c.failed, 0, "seed {seed}: {}", c.report());
        }
    }
}
