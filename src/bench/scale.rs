//! `qnash bench scale`: how a Cournot ring's run grows with its number of players. For each N,
//! in one run of the bench: the in-process simulation with the exact step and with RK4, and
//! `qnash run` (lockstep) as a child process, whose start-up, ticks per second and players' peak
//! RSS its summary reports, and whose own peak RSS (the coordinator's process) `wait4` reports;
//! then the growth exponents fitted over the sizes.

use std::path::Path;
use std::process::{Command, Stdio};

use serde::Serialize;

use super::long::{exponent, io, run_measured};
use super::ring_scenario;
use crate::app::AppError;
use crate::net::launch::LaunchError;
use crate::scenario::{Scenario, Setup};
use crate::sim::simulate;

#[derive(Debug, Clone, Serialize)]
pub struct ScaleRow {
    pub players: usize,
    pub ticks: u64,
    /// `qnash sim`'s ticks per second (its `wall_seconds`), with the exact step and with RK4.
    pub sim_exact_ticks_per_second: f64,
    pub sim_rk4_ticks_per_second: f64,
    pub startup_seconds: f64,
    pub net_ticks_per_second: f64,
    pub player_rss_kb_max: u64,
    pub player_rss_kb_mean: f64,
    /// `qnash run`'s own process: the coordinator and the launcher (`wait4`: the largest of it
    /// and the players it waited for).
    pub run_rss_kb: u64,
}

/// Least-squares slopes of log(figure) on log(N): 1 is linear in the number of players.
#[derive(Debug, Clone, Serialize)]
pub struct Exponents {
    pub startup: Option<f64>,
    pub sim_seconds_per_tick: Option<f64>,
    pub net_seconds_per_tick: Option<f64>,
    pub player_rss: Option<f64>,
    pub run_rss: Option<f64>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ScaleBench {
    pub rows: Vec<ScaleRow>,
    pub exponents: Exponents,
}

/// The simulator's best ticks/s with the exact step and with RK4, alternating, each run up to
/// 3 times until it has taken a second: a short run on a noisy machine varies by half from
/// one run to the next, and the best one is the machine's, not its neighbours'.
fn sim_tps(text: &str) -> Result<(f64, f64), AppError> {
    let setup = |integrator: &str| -> Result<Setup, AppError> {
        let over = [format!("dynamics.integrator=\"{integrator}\"")];
        Ok(Setup::new(Scenario::from_str(text, "bench-scale", &over)?)?)
    };
    let both = [setup("exact")?, setup("rk4")?];
    let (mut best, mut spent) = ([0.0f64; 2], [0.0f64; 2]);
    for _ in 0..3 {
        for (i, s) in both.iter().enumerate() {
            if spent[i] < 1.0 {
                let rec = simulate(s, false);
                spent[i] += rec.wall_seconds;
                best[i] = best[i].max(rec.ticks as f64 / rec.wall_seconds.max(1e-9));
            }
        }
    }
    Ok((best[0], best[1]))
}

fn row(players: usize, ticks: u64, dir: &Path, exe: &Path) -> Result<ScaleRow, AppError> {
    let text = ring_scenario(players, ticks);
    let path = dir.join(format!("ring-{players}.toml"));
    std::fs::write(&path, &text).map_err(io(format!("write {}", path.display())))?;
    let (exact, rk4) = sim_tps(&text)?;
    let out = dir.join(format!("run-{players}"));
    let _ = std::fs::remove_dir_all(&out);
    let mut cmd = Command::new(exe);
    cmd.args(["run", "--quiet"]).arg(&path).arg("--out").arg(&out).stdout(Stdio::null());
    let (code, run_rss) = run_measured(&mut cmd).map_err(io(format!("run {players} players")))?;
    let summary = out.join("summary.json");
    let s: serde_json::Value = std::fs::read_to_string(&summary)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .filter(|_| code == 0)
        .ok_or_else(|| LaunchError::Usage(format!("the {players}-player run exited with status {code} (see {})", out.display())))?;
    let rss: Vec<u64> = s["peak_rss_kb"].as_array().into_iter().flatten().filter_map(|p| p[1].as_u64()).collect();
    Ok(ScaleRow {
        players,
        ticks,
        sim_exact_ticks_per_second: exact,
        sim_rk4_ticks_per_second: rk4,
        startup_seconds: s["startup_seconds"].as_f64().unwrap_or(f64::NAN),
        net_ticks_per_second: s["ticks_per_wall_second"].as_f64().unwrap_or(f64::NAN),
        player_rss_kb_max: rss.iter().copied().max().unwrap_or(0),
        player_rss_kb_mean: rss.iter().sum::<u64>() as f64 / rss.len().max(1) as f64,
        run_rss_kb: run_rss,
    })
}

pub fn scale(sizes: &[usize], ticks: u64, dir: &Path) -> Result<ScaleBench, AppError> {
    let exe = std::env::current_exe().map_err(io("find the qnash binary".into()))?;
    let rows = sizes.iter().map(|&n| row(n, ticks, dir, &exe)).collect::<Result<Vec<_>, _>>()?;
    let fit = |f: fn(&ScaleRow) -> f64| exponent(&rows.iter().map(|r| (r.players as f64, f(r))).collect::<Vec<_>>());
    let exponents = Exponents {
        startup: fit(|r| r.startup_seconds),
        sim_seconds_per_tick: fit(|r| 1.0 / r.sim_exact_ticks_per_second),
        net_seconds_per_tick: fit(|r| 1.0 / r.net_ticks_per_second),
        player_rss: fit(|r| r.player_rss_kb_max as f64),
        run_rss: fit(|r| r.run_rss_kb as f64),
    };
    Ok(ScaleBench { rows, exponents })
}

pub fn table(b: &ScaleBench) -> String {
    let mut s = format!(
        "{:>7} {:>6} {:>14} {:>12} {:>10} {:>10} {:>10} {:>16} {:>16} {:>14}\n",
        "players",
        "ticks",
        "sim exact t/s",
        "sim rk4 t/s",
        "exact/rk4",
        "startup s",
        "run t/s",
        "player RSS max",
        "player RSS mean",
        "run RSS"
    );
    for r in &b.rows {
        s += &format!(
            "{:>7} {:>6} {:>14.1} {:>12.1} {:>10.1} {:>10.2} {:>10.1} {:>12} KiB {:>12.0} KiB {:>10} KiB\n",
            r.players,
            r.ticks,
            r.sim_exact_ticks_per_second,
            r.sim_rk4_ticks_per_second,
            r.sim_exact_ticks_per_second / r.sim_rk4_ticks_per_second,
            r.startup_seconds,
            r.net_ticks_per_second,
            r.player_rss_kb_max,
            r.player_rss_kb_mean,
            r.run_rss_kb
        );
    }
    let e = &b.exponents;
    let f = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.2}"));
    s += &format!(
        "growth in N (slope of log-log): start-up {}, sim s/tick {}, run s/tick {}, player RSS {}, run RSS {}\n",
        f(e.startup),
        f(e.sim_seconds_per_tick),
        f(e.net_seconds_per_tick),
        f(e.player_rss),
        f(e.run_rss)
    );
    s
}
