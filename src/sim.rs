//! The deterministic in-process run: N sans-IO players exchanging the very bytes the network
//! carries, in a fixed order, plus the continuous (ideal-communication) baseline.

use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use crate::core::dynamics::Continuous;
use crate::core::id::PlayerId;
use crate::player::{Arrival, Player};
use crate::record::{EdgeCount, RunRecord, Trajectory};
use crate::scenario::{Mode, Setup};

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

fn sample(players: &[Player], t: f64, traj: &mut Trajectory) {
    traj.push(t, players.iter().map(Player::error).collect(), players.iter().flat_map(|p| p.state().iter().cloned()).collect());
}

/// Runs the scenario in memory in the setup's mode.
pub fn simulate(setup: &Setup, show_progress: bool) -> RunRecord {
    match setup.mode {
        Mode::Continuous => simulate_continuous(setup, show_progress),
        _ => simulate_sampled(setup, show_progress),
    }
}

fn simulate_sampled(setup: &Setup, show_progress: bool) -> RunRecord {
    let started = Instant::now();
    let sc = &setup.scenario;
    let sampling = setup.sampling();
    let mut players = setup.players();
    let big_n = players.len();
    let ticks = sampling.ticks;
    let mut traj = Trajectory::default();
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
    for k in 0..ticks {
        let now = sampling.time(k);
        let mut out = Vec::with_capacity(big_n);
        for p in players.iter_mut() {
            out.push(p.on_tick(k, now).expect("ticks are issued in order"));
        }
        sample(&players, now, &mut traj);
        for (i, msg) in out.iter().enumerate() {
            for (slot, &(j, _)) in sc.graph.neighbors(i).iter().enumerate() {
                players[j].on_frame(PlayerId::from_index(i), &msg.frame, Arrival::Sampled).expect("frames made by the same codec decode");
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
            rk4_check = Some(step_check(&players, sampling.period));
        }
        progress(ticks, started, &mut bar, k + 1, show_progress);
    }
    let end = sampling.end();
    for p in players.iter_mut() {
        p.advance_to(end);
    }
    sample(&players, end, &mut traj);
    if let Some(pb) = bar {
        pb.finish_and_clear();
    }
    RunRecord {
        trajectory: traj,
        edges,
        saturations: players.iter().map(|p| p.stats().saturations).sum(),
        final_states: players.iter().map(|p| p.state().to_vec()).collect(),
        ticks,
        wall_seconds: started.elapsed().as_secs_f64(),
        rk4_step_check: rk4_check,
    }
}

/// Integrates the first period with n and with 2n sub-steps on copies and returns the largest
/// difference relative to the largest motion over that period: the measured form of the "step
/// error is negligible" claim. The first period moves fastest, so it bounds the later ones.
fn step_check(players: &[Player], period: f64) -> f64 {
    let (mut diff, mut motion): (f64, f64) = (0.0, 0.0);
    for p in players {
        let (mut a, mut b) = (p.clone(), p.clone());
        b.set_substeps(2 * p.config().substeps);
        a.advance_to(period);
        b.advance_to(period);
        for ((u, v), x0) in a.state().iter().zip(b.state()).zip(p.state()) {
            diff = diff.max((u - v).abs());
            motion = motion.max((v - x0).abs());
        }
    }
    diff / motion.max(f64::MIN_POSITIVE)
}

fn simulate_continuous(setup: &Setup, show_progress: bool) -> RunRecord {
    let started = Instant::now();
    let (sc, ne, sampling) = (&setup.scenario, &setup.ne, setup.sampling());
    let sys = Continuous {
        game: sc.game(),
        neighbors: (0..sc.graph.players()).map(|i| sc.graph.neighbors(i).to_vec()).collect(),
        alpha: sc.alpha,
        epsilon: sc.epsilon,
    };
    let mut xs = sc.init.clone();
    let steps = sc.substeps;
    let ticks = sampling.ticks;
    let err = |xs: &[Vec<f64>]| xs.iter().map(|x| x.iter().zip(ne).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt()).collect::<Vec<_>>();
    let mut traj = Trajectory::default();
    let mut bar = None;
    let mut check = None;
    for k in 0..ticks {
        traj.push(sampling.time(k), err(&xs), xs.iter().flatten().cloned().collect());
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
    traj.push(sampling.end(), err(&xs), xs.iter().flatten().cloned().collect());
    if let Some(pb) = bar {
        pb.finish_and_clear();
    }
    RunRecord {
        trajectory: traj,
        edges: Vec::new(),
        saturations: 0,
        final_states: xs,
        ticks,
        wall_seconds: started.elapsed().as_secs_f64(),
        rk4_step_check: check,
    }
}
