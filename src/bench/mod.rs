//! `qnash bench net`: lockstep ticks per second of N player processes against the in-process
//! simulation of the same scenario, in one run, with start-up time and per-player peak RSS;
//! `realtime` finds the highest real-time rate that holds; `clock` is the bare timer's floor.

pub mod realtime;

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::app::AppError;
use crate::net::launch::{self, LaunchError, NetOptions, RunOptions};
use crate::net::proto::ClockMode;
use crate::report::network::{self, Jitter};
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
    pub sim_ticks_per_second: f64,
    pub net_ticks_per_second: f64,
    /// net / sim, from the same run.
    pub ratio: f64,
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
        let t0 = Instant::now();
        let rec = simulate(&setup, false);
        let sim_tps = rec.ticks as f64 / t0.elapsed().as_secs_f64();
        let opts = RunOptions {
            net: NetOptions { out: Some(dir.join(format!("run-{players}"))), ..NetOptions::new(Some(path), ClockMode::Lockstep, 1.0) },
            resets: Vec::new(),
            progress: false,
            netns: false,
            checkpoint: false,
        };
        let l = launch::run(opts).await?;
        let x = network::figures(&l.setup, &l.net);
        let net_tps = x.ticks_per_wall_second;
        let rss: Vec<u64> = x.peak_rss_kb.iter().map(|p| p.1).collect();
        rows.push(NetBenchRow {
            players,
            ticks: rec.ticks,
            sim_ticks_per_second: sim_tps,
            net_ticks_per_second: net_tps,
            ratio: net_tps / sim_tps,
            startup_seconds: x.startup_seconds,
            peak_rss_kb_max: rss.iter().copied().max().unwrap_or(0),
            peak_rss_kb_mean: rss.iter().sum::<u64>() as f64 / rss.len().max(1) as f64,
        });
    }
    Ok(rows)
}

pub fn table(rows: &[NetBenchRow]) -> String {
    let mut s = format!(
        "{:>7} {:>6} {:>14} {:>14} {:>9} {:>10} {:>14} {:>14}\n",
        "players", "ticks", "sim ticks/s", "net ticks/s", "net/sim", "startup s", "peak RSS max", "peak RSS mean"
    );
    for r in rows {
        s += &format!(
            "{:>7} {:>6} {:>14.0} {:>14.0} {:>9.5} {:>10.3} {:>11} KiB {:>10.0} KiB\n",
            r.players,
            r.ticks,
            r.sim_ticks_per_second,
            r.net_ticks_per_second,
            r.ratio,
            r.startup_seconds,
            r.peak_rss_kb_max,
            r.peak_rss_kb_mean
        );
    }
    s
}

/// `qnash bench clock`: how late a bare tokio sleep loop wakes at the given period on this
/// machine, the floor under the real-time clock's tick jitter (same runtime, no qnash work).
pub async fn clock(period: std::time::Duration, ticks: u64) -> Jitter {
    let start = tokio::time::Instant::now();
    let mut late = Vec::with_capacity(ticks as usize);
    for k in 1..=ticks {
        let due = start + period * k as u32;
        tokio::time::sleep_until(due).await;
        late.push((tokio::time::Instant::now() - due).as_micros() as i64);
    }
    Jitter::of(&late)
}
