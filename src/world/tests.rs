use super::run::{run, Ctx};
use super::schedule::WorldSchedule;
use crate::chaos::schedule::{Limits, Nemesis};

#[test]
fn debug_one() {
    let ctx = Ctx::new(None, &[]).unwrap();
    let lim = Limits { ticks: ctx.ticks(), os_partitions: true, period: ctx.period(), time_scales: &[10.0, 100.0, 1000.0] };
    let mut s = WorldSchedule::generate(1, 30, ctx.graph(), lim);
    s.base.faults.retain(|f| f.is_player_kill());
    s.base.faults = vec![s.base.faults[0].clone().starting_at(1)];
    s.mischief.clear();
    s.base.stop = None;
    eprintln!("{:?} checkpoint {}", s.base.faults, s.base.checkpoint);
    let r = run(&ctx, &s);
    let v = &r.summary;
    eprintln!("status {:?} verdict {} faults {} final {}", r.status, v["verdict"], v["faults"], v["final_error"]);
    eprintln!("states {}\nbase   {}", v["final_states"], ctx.baseline()["final_states"]);
}
