//! The deterministic in-process run: N sans-IO players exchanging the very bytes the network
//! carries, in a fixed order, plus the continuous (ideal-communication) baseline.

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::core::dynamics::Continuous;
use crate::core::id::PlayerId;
use crate::player::{Arrival, Outgoing, Player, Stepping};
use crate::record::{Discard, EdgeCount, Estimates, RunRecord, Sample, Series, Sink};
use crate::scenario::{Mode, Setup};

mod channel;

fn progress(total: u64, started: Instant, bar: &mut Option<ProgressBar>, k: u64, show: bool) {
    if !show {
        return;
    }
    if bar.is_none() && started.elapsed() > Duration::from_secs(1) {
        let pb = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
        pb.set_style(ProgressStyle::with_template("{bar:40} {pos}/{len} ticks {elapsed} eta {eta}").expect("static template"));
        *bar = Some(pb);
    }
    if let Some(pb) = bar {
        pb.set_position(k);
    }
}

/// Sample k of every player into the run's series and the caller's sink, through buffers kept
/// from tick to tick (N n estimates a tick).
#[derive(Default)]
struct Sampler {
    errors: Vec<f64>,
}

impl Sampler {
    fn sample(&mut self, players: &[Player], k: u64, t: f64, series: &mut Series, sink: &mut dyn Sink) {
        self.errors.clear();
        self.errors.extend(players.iter().map(Player::error));
        let rows: Vec<&[f64]> = players.iter().map(Player::state).collect();
        let s = Sample { k, t, player_errors: &self.errors, estimates: Some(Estimates::Rows(&rows)) };
        series.push(&s);
        sink.sample(&s);
    }
}

/// A sink that counts the time its writes take, so that `wall_seconds` is the simulation's
/// alone, not the writing of its outputs.
struct Timed<'a> {
    inner: &'a mut dyn Sink,
    spent: Duration,
}

impl Sink for Timed<'_> {
    fn sample(&mut self, s: &Sample) {
        let t0 = Instant::now();
        self.inner.sample(s);
        self.spent += t0.elapsed();
    }
}

/// When a frame takes effect in the simulator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Delivery {
    /// At its own sampling instant kT: the zero-delay model, bit-identical to lockstep.
    #[default]
    OnTime,
    /// Frame k is applied after tick k+1, at (k+1)T: real time under load, where frames miss
    /// their tick. A player's own estimate is current; its neighbours' are one message behind.
    OneTickLate,
}

/// Runs the scenario in memory in the setup's mode.
pub fn simulate(setup: &Setup, show_progress: bool) -> RunRecord {
    simulate_with(setup, Delivery::OnTime, show_progress)
}

/// [`simulate`] with a choice of frame delivery (continuous mode exchanges no frames).
pub fn simulate_with(setup: &Setup, delivery: Delivery, show_progress: bool) -> RunRecord {
    simulate_into(setup, delivery, show_progress, &mut Discard)
}

/// A run whose every sample also goes to `sink` as it is made (a trajectory file, or a
/// [`crate::record::Trajectory`] kept in memory).
/// Its `wall_seconds` leave out the time the sink took.
pub fn simulate_into(setup: &Setup, delivery: Delivery, show_progress: bool, sink: &mut dyn Sink) -> RunRecord {
    let mut timed = Timed { inner: sink, spent: Duration::ZERO };
    let mut rec = match setup.mode {
        Mode::Continuous => simulate_continuous(setup, show_progress, &mut timed),
        _ => simulate_sampled(setup, delivery, show_progress, &mut timed),
    };
    rec.wall_seconds = (rec.wall_seconds - timed.spent.as_secs_f64()).max(0.0);
    rec
}

/// Hands every player's frame to each of its neighbours, in player then neighbour order.
fn deliver(players: &mut [Player], sc: &crate::scenario::Scenario, out: &[Outgoing], at: Arrival) {
    for (i, msg) in out.iter().enumerate() {
        for &(j, _) in sc.graph.neighbors(i) {
            players[j].on_frame(PlayerId::from_index(i), &msg.frame, at).expect("frames made by the same codec decode");
        }
    }
}

fn simulate_sampled(setup: &Setup, delivery: Delivery, show_progress: bool, sink: &mut dyn Sink) -> RunRecord {
    let started = Instant::now();
    let sc = &setup.scenario;
    let sampling = setup.sampling();
    let mut players = setup.players();
    let big_n = players.len();
    let ticks = sampling.ticks;
    let mut series = Series::new(crate::report::summary::plan(setup));
    let mut edges: Vec<EdgeCount> = Vec::new();
    let mut edge_index = vec![Vec::new(); big_n];
    for i in 0..big_n {
        for &(j, _) in sc.graph.neighbors(i) {
            edge_index[i].push(edges.len());
            edges.push(EdgeCount::new(PlayerId::from_index(i), PlayerId::from_index(j)));
        }
    }
    let mut bar = None;
    let mut rk4_check = None;
    let mut late: Vec<Outgoing> = Vec::new();
    let mut sampler = Sampler::default();
    // Over a channel, frames take effect where they arrive (the one-tick-late model is refused
    // with a channel before a run starts).
    let mut channels = channel::Channels::new(setup);
    for k in 0..ticks {
        let now = sampling.time(k);
        if let Some(c) = &mut channels {
            c.apply_due(&mut players, now, false);
        }
        let mut out = Vec::with_capacity(big_n);
        for p in players.iter_mut() {
            out.push(p.on_tick(k, now).expect("ticks are issued in order"));
        }
        sampler.sample(&players, k, now, &mut series, sink);
        match delivery {
            _ if channels.is_some() => channels.as_mut().expect("checked").send(k, &out),
            Delivery::OnTime => deliver(&mut players, sc, &out, Arrival::Sampled),
            Delivery::OneTickLate => deliver(&mut players, sc, &std::mem::replace(&mut late, out.clone()), Arrival::At(now)),
        }
        for (i, msg) in out.iter().enumerate() {
            for slot in 0..sc.graph.neighbors(i).len() {
                let e = &mut edges[edge_index[i][slot]];
                e.messages += 1;
                e.payload_bits += msg.payload_bits as u64;
                if k > 0 {
                    e.steady_messages += 1;
                    e.steady_payload_bits += msg.payload_bits as u64;
                }
            }
        }
        if k == 0 {
            // None where RK4 could not follow the flow within the sub-step limit.
            rk4_check = sc.substeps().map(|s| step_check(&players, sampling.period, s));
        }
        progress(ticks, started, &mut bar, k + 1, show_progress);
    }
    let end = sampling.end();
    if let Some(c) = &mut channels {
        c.apply_due(&mut players, end, true);
    }
    for p in players.iter_mut() {
        p.advance_to(end);
    }
    // The last late frames land at the end, where they no longer move anything.
    deliver(&mut players, sc, &late, Arrival::At(end));
    sampler.sample(&players, ticks, end, &mut series, sink);
    if let Some(pb) = bar {
        pb.finish_and_clear();
    }
    RunRecord {
        series,
        edges,
        channels: channels.map_or_else(Vec::new, |c| c.finish(end)),
        saturations: players.iter().map(|p| p.stats().saturations).sum(),
        final_states: players.iter().map(|p| p.state().to_vec()).collect(),
        ticks,
        wall_seconds: started.elapsed().as_secs_f64(),
        step_check: rk4_check,
    }
}

/// Integrates the first period on copies, as the run does and with RK4 at twice the sub-steps,
/// and returns the largest difference relative to the largest motion over that period: the
/// measured form of the "step error is negligible" claim. The first period moves fastest, so it
/// bounds the later ones. For RK4 this is n against 2n sub-steps; for the exact step, the
/// closed form against an independent integrator.
fn step_check(players: &[Player], period: f64, substeps: usize) -> f64 {
    let (mut diff, mut motion): (f64, f64) = (0.0, 0.0);
    let fine = Stepping::Rk4 { substeps: 2 * substeps };
    // At most 32 players, spread over the ids: RK4 at twice the sub-steps costs a thousand
    // players more than their whole exact run of 50 ticks.
    let every = players.len().div_ceil(32);
    for p in players.iter().step_by(every) {
        let a = p.probe(p.config().stepping, period).expect("the player was built with its own stepping");
        let b = p.probe(fine, period).expect("RK4 steps any game");
        for ((u, v), x0) in a.iter().zip(&b).zip(p.state()) {
            diff = diff.max((u - v).abs());
            motion = motion.max((v - x0).abs());
        }
    }
    diff / motion.max(f64::MIN_POSITIVE)
}

fn simulate_continuous(setup: &Setup, show_progress: bool, sink: &mut dyn Sink) -> RunRecord {
    let started = Instant::now();
    let (sc, ne, sampling) = (&setup.scenario, &setup.ne, setup.sampling());
    let sys = Continuous {
        game: sc.game(),
        neighbors: (0..sc.graph.players()).map(|i| sc.graph.neighbors(i).to_vec()).collect(),
        alpha: sc.alpha,
        epsilon: sc.epsilon,
    };
    let mut xs: Vec<Vec<f64>> = sc.init.rows().map(|r| r.into_owned()).collect();
    let steps = sc.substeps().expect("a continuous run is started only with its sub-steps within the limit");
    let ticks = sampling.ticks;
    let err = |xs: &[Vec<f64>]| xs.iter().map(|x| x.iter().zip(ne).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt()).collect::<Vec<_>>();
    let mut series = Series::new(crate::report::summary::plan(setup));
    let mut put = |k: u64, xs: &[Vec<f64>], series: &mut Series| {
        let (errors, flat): (Vec<f64>, Vec<f64>) = (err(xs), xs.iter().flatten().cloned().collect());
        let s = Sample { k, t: sampling.time(k), player_errors: &errors, estimates: Some((&flat[..]).into()) };
        series.push(&s);
        sink.sample(&s);
    };
    let mut bar = None;
    let mut check = None;
    for k in 0..ticks {
        put(k, &xs, &mut series);
        if k == 0 {
            let mut a = xs.clone();
            let mut b = xs.clone();
            sys.integrate(&mut a, sampling.period, steps);
            sys.integrate(&mut b, sampling.period, 2 * steps);
            let flat = |v: &[Vec<f64>]| v.iter().flatten().cloned().collect::<Vec<_>>();
            let (a, b, x0) = (flat(&a), flat(&b), flat(&xs));
            let diff = a.iter().zip(&b).map(|(u, v)| (u - v).abs()).fold(0.0, f64::max);
            let motion = b.iter().zip(&x0).map(|(u, v)| (u - v).abs()).fold(0.0, f64::max);
            check = Some(diff / motion.max(f64::MIN_POSITIVE));
        }
        sys.integrate(&mut xs, sampling.period, steps);
        progress(ticks, started, &mut bar, k + 1, show_progress);
    }
    put(ticks, &xs, &mut series);
    if let Some(pb) = bar {
        pb.finish_and_clear();
    }
    RunRecord {
        series,
        edges: Vec::new(),
        channels: Vec::new(),
        saturations: 0,
        final_states: xs,
        ticks,
        wall_seconds: started.elapsed().as_secs_f64(),
        step_check: check,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::{Scenario, PAPER_ENERGY};

    #[test]
    fn one_tick_late_frames_change_the_run_from_the_first_period_on() {
        let sc = Scenario::from_str(PAPER_ENERGY, "paper", &["run.duration=4.0".into()]).unwrap();
        let setup = Setup::new(sc).unwrap();
        let (mut ta, mut tb) = (crate::record::Trajectory::default(), crate::record::Trajectory::default());
        let on = simulate_into(&setup, Delivery::OnTime, false, &mut ta);
        let late = simulate_into(&setup, Delivery::OneTickLate, false, &mut tb);
        let (a, b) = (ta.total_errors(), tb.total_errors());
        assert_eq!(a.len(), b.len());
        assert_eq!(a[0], b[0]);
        // On time, frame 0 drives [0, T); late, nobody has heard a neighbour before T.
        assert_ne!(a[1], b[1]);
        assert_eq!(on.edges, late.edges, "lateness changes when frames apply, not what is sent");
    }
}
