//! `qnash bench net`: lockstep ticks per second of N player processes against the in-process
//! simulation of the same scenario, in one run, with start-up time and per-player peak RSS;
//! `realtime` finds the highest real-time rate that holds; `clock` is the bare timer's floor;
//! `long` what a run costs in memory and output as it gets longer; `scale` how it grows with the
//! number of players; `bare` whether bare files of every kind, graph and size converge or say why.

pub mod bare;
pub mod floor;
pub mod long;
pub mod realtime;
pub mod scale;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::app::AppError;
use crate::net::launch::{self, LaunchError, NetOptions, RunOptions};
use crate::net::proto::ClockMode;
use crate::report::network::{self, Jitter, Lateness};
use crate::scenario::{Scenario, Setup};
use crate::sim::simulate;

/// A Cournot game of `players` firms on the ring: n = N, so a message has N symbols.
pub fn ring_scenario(players: usize, ticks: u64) -> String {
    let costs: Vec<String> = (0..players).map(|i| format!("{}", 1 + i % 3)).collect();
    let zeros = vec!["0"; players].join(", ");
    format!(
        "name = \"bench-ring-{players}\"\n[game]\nkind = \"cournot\"\nplayers = {players}\nintercept = 20.0\nslope = 0.5\nmarginal_cost = [{}]\n\
         [graph]\nkind = \"ring\"\n[init]\nactions = [{zeros}]\n[dynamics]\nalpha = 2.0\nepsilon = 2.0\n\
         [quantizer]\nperiod = 0.1\nlevels = 2\nscale0 = 5.0\ndecay = 0.05\n[run]\nduration = {}\n",
        costs.join(", "),
        ticks as f64 * 0.1
    )
}

#[derive(Debug, Clone, Serialize)]
pub struct NetBenchRow {
    pub players: usize,
    pub ticks: u64,
    pub frame_bytes: usize,
    /// The floor: the same graph and frame size over TCP loopback, no computation.
    pub floor_ticks_per_second: f64,
    /// The compute floor: the same run in one process.
    pub sim_ticks_per_second: f64,
    pub net_ticks_per_second: f64,
    /// net / floor and net / sim, all from the same run.
    pub net_over_floor: f64,
    pub net_over_sim: f64,
    /// net / min(floor, sim): the target is 0.5.
    pub net_over_min: f64,
    pub startup_seconds: f64,
    pub peak_rss_kb_max: u64,
    pub peak_rss_kb_mean: f64,
}

/// The folder a bench writes to: `out`, or a fresh one under the system's temporary folder.
pub fn bench_dir(out: Option<PathBuf>) -> Result<PathBuf, AppError> {
    let dir = out.unwrap_or_else(|| std::env::temp_dir().join(format!("qnash-bench-{}", std::process::id())));
    std::fs::create_dir_all(&dir).map_err(|source| LaunchError::Io { what: format!("create {}", dir.display()), source })?;
    Ok(dir)
}

pub async fn net(sizes: &[usize], ticks: u64, dir: &Path) -> Result<Vec<NetBenchRow>, AppError> {
    let mut rows = Vec::new();
    for &players in sizes {
        let text = ring_scenario(players, ticks);
        let path: PathBuf = dir.join(format!("ring-{players}.toml"));
        std::fs::write(&path, &text).map_err(|source| LaunchError::Io { what: format!("write {}", path.display()), source })?;
        let setup = Setup::new(Scenario::from_str(&text, &path.display().to_string(), &[])?)?;
        let frame = setup.codec().frame_len(1);
        let io = |what: &str| {
            let what = what.to_string();
            move |source| LaunchError::Io { what, source }
        };
        let floor_tps = floor::floor(&setup.scenario.graph, ticks, frame).map_err(io("the TCP floor"))?;
        let t0 = Instant::now();
        let rec = simulate(&setup, false);
        let sim_tps = rec.ticks as f64 / t0.elapsed().as_secs_f64();
        let opts = RunOptions::plain(NetOptions {
            out: Some(dir.join(format!("run-{players}"))),
            ..NetOptions::new(Some(path), ClockMode::Lockstep, 1.0)
        });
        let l = launch::run(opts, launch::Shutdown::never()).await?.into_here()?;
        let x = network::figures(&l.setup, &l.net);
        let net_tps = x.ticks_per_wall_second;
        let rss: Vec<u64> = x.peak_rss_kb.iter().map(|p| p.1).collect();
        rows.push(NetBenchRow {
            players,
            ticks: rec.ticks,
            frame_bytes: frame,
            floor_ticks_per_second: floor_tps,
            sim_ticks_per_second: sim_tps,
            net_ticks_per_second: net_tps,
            net_over_floor: net_tps / floor_tps,
            net_over_sim: net_tps / sim_tps,
            net_over_min: net_tps / floor_tps.min(sim_tps),
            startup_seconds: x.startup_seconds,
            peak_rss_kb_max: rss.iter().copied().max().unwrap_or(0),
            peak_rss_kb_mean: rss.iter().sum::<u64>() as f64 / rss.len().max(1) as f64,
        });
    }
    Ok(rows)
}

pub fn table(rows: &[NetBenchRow]) -> String {
    let mut s = format!(
        "{:>7} {:>6} {:>6} {:>12} {:>12} {:>12} {:>10} {:>8} {:>10} {:>10} {:>14} {:>14}\n",
        "players",
        "ticks",
        "frame",
        "floor t/s",
        "sim t/s",
        "qnash t/s",
        "qn/floor",
        "qn/sim",
        "qn/min",
        "startup s",
        "peak RSS max",
        "peak RSS mean"
    );
    for r in rows {
        s += &format!(
            "{:>7} {:>6} {:>5}B {:>12.0} {:>12.0} {:>12.0} {:>10.3} {:>8.3} {:>10.3} {:>10.3} {:>11} KiB {:>10.0} KiB\n",
            r.players,
            r.ticks,
            r.frame_bytes,
            r.floor_ticks_per_second,
            r.sim_ticks_per_second,
            r.net_ticks_per_second,
            r.net_over_floor,
            r.net_over_sim,
            r.net_over_min,
            r.startup_seconds,
            r.peak_rss_kb_max,
            r.peak_rss_kb_mean
        );
    }
    s
}

/// `qnash bench clock`: how late three loops wake at the given period on this machine, one
/// after the other: tokio's sleep (its 1 ms wheel), the timerfd deadline the real-time clock
/// uses, and a bare `clock_nanosleep(TIMER_ABSTIME)` thread (the OS floor).
#[derive(Debug, Clone, Serialize)]
pub struct ClockBench {
    pub tokio_sleep: Jitter,
    pub timerfd: Jitter,
    pub os_floor: Jitter,
}

pub async fn clock(period: std::time::Duration, ticks: u64) -> std::io::Result<ClockBench> {
    let start = tokio::time::Instant::now();
    let mut late = Vec::with_capacity(ticks as usize);
    for k in 1..=ticks {
        let due = start + period * k as u32;
        tokio::time::sleep_until(due).await;
        late.push((tokio::time::Instant::now() - due).as_micros() as i64);
    }
    let tokio_sleep = Jitter::of(&Lateness::of(&late));
    let timer = crate::net::timer::Deadline::new()?;
    let start = tokio::time::Instant::now();
    late.clear();
    for k in 1..=ticks {
        let due = start + period * k as u32;
        timer.sleep_until(due).await?;
        late.push((tokio::time::Instant::now() - due).as_micros() as i64);
    }
    let timerfd = Jitter::of(&Lateness::of(&late));
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let floor = crate::net::timer::os_floor(period, stop, ticks as usize).join().unwrap_or_default();
    Ok(ClockBench { tokio_sleep, timerfd, os_floor: Jitter::of(&floor) })
}
