//! The command line: parse the arguments, set up tracing, call [`crate::app`]. `bin/qnash.rs` is
//! this with the built-in game kinds; a binary of one's own registers its kinds
//! ([`crate::scenario::games`]) and calls [`main`] too, so that it is a whole qnash for them: the
//! launcher starts the coordinator and every player from the running executable, and those parse
//! the same flags here. Errors at this outermost layer are `anyhow`'s, and carry the library's
//! typed errors for the exit status.

use crate::app;
use crate::net::launch::{CoordinatorOptions, ResumeOptions, RunOptions};
use crate::net::node::{self, NodeArgs};
use crate::net::proto::ClockMode;
use crate::net::timeouts;
use crate::sweep::SweepConfig;
use anyhow::Context;
use clap::Parser;

mod args;
mod signals;
use args::*;
pub use signals::shutdown as shutdown_on_signals;

fn init_tracing(log_file: Option<&std::path::Path>, default: &str) -> anyhow::Result<()> {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default.into());
    // A binary of one's own may have installed its own subscriber before calling main: it is kept.
    match log_file {
        Some(p) => {
            let f = std::fs::OpenOptions::new().create(true).append(true).open(p).with_context(|| format!("log file {}", p.display()))?;
            tracing_subscriber::fmt().with_env_filter(filter).with_ansi(false).with_writer(std::sync::Mutex::new(f)).try_init().ok();
        }
        // Colour only for a person at a terminal: a redirected stderr is a log file.
        None => {
            let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
            tracing_subscriber::fmt().with_env_filter(filter).with_ansi(ansi).with_writer(std::io::stderr).try_init().ok();
        }
    }
    Ok(())
}

/// Every process is one event loop (a player, the launcher, the coordinator): its tasks share
/// one thread, and on two cores shared with N players a wake-up that crosses threads costs more
/// than it buys.
fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread().enable_all().build()?)
}

/// Parses the process's arguments and runs the subcommand. Errors print as anyhow prints them;
/// the exit status says which kind of failure it was.
pub fn main() -> std::process::ExitCode {
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("Error: {e:?}");
            let code = e.chain().find_map(|c| c.downcast_ref::<app::AppError>()).map_or(1, app::AppError::exit_code);
            std::process::ExitCode::from(code)
        }
    }
}

fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match &cli.cmd {
        Cmd::Player(p) => init_tracing(p.log_file.as_deref(), "info")?,
        // The world's faults are meant: their warnings, thousands a campaign, are no news.
        Cmd::Chaos(c) if c.world => init_tracing(None, "off")?,
        _ => init_tracing(None, "warn")?,
    }
    match cli.cmd {
        Cmd::Run { common, net, reset_link, quiet, netns, checkpoint } => {
            let opts = RunOptions { net: net.options(common), resets: reset_link, progress: !quiet, netns, checkpoint };
            runtime()?.block_on(app::run(opts, signals::shutdown())).context("qnash run")?;
        }
        Cmd::Player(p) => player(p)?,
        Cmd::Bench { which } => bench(which)?,
        Cmd::Chaos(c) => chaos(c)?,
        Cmd::Coordinator { common, net, listen, addr_file, secret_file, resume, quiet, checkpoint_players, launcher_fd } => {
            let wait_bound = net.settings.wait_bound;
            let resume =
                resume.map(|dir| ResumeOptions { dir, secret_file: secret_file.clone(), progress: !quiet, launcher_fd, wait_bound });
            let opts = CoordinatorOptions {
                net: net.options(common),
                listen,
                addr_file,
                secret_file,
                progress: !quiet,
                checkpoints: checkpoint_players,
                launcher_fd,
            };
            runtime()?.block_on(app::coordinate(opts, resume)).context("qnash coordinator")?;
        }
        Cmd::Sim { common, out, compare, design, theory, one_tick_late, telemetry_every, trajectory } => {
            let opts = app::SimOptions {
                scenario: common.scenario.as_deref(),
                overrides: &common.overrides(),
                out,
                compare,
                design,
                design_inputs: theory.inputs()?,
                progress: true,
                delivery: if one_tick_late { crate::sim::Delivery::OneTickLate } else { crate::sim::Delivery::OnTime },
                estimates_every: (telemetry_every > 0).then_some(telemetry_every),
                trajectory,
            };
            app::sim(&opts).context("qnash sim")?;
        }
        Cmd::Design { common, json, theory } => {
            let d = app::design(common.scenario.as_deref(), &common.overrides(), &theory.inputs()?).context("qnash design")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&d)?);
            } else {
                print!("{}", app::design_human(&d));
            }
        }
        Cmd::Ne { common, json } => {
            let eq = app::ne(common.scenario.as_deref(), &common.overrides()).context("qnash ne")?;
            if json {
                println!("{}", serde_json::json!({ "ne": eq.ne, "residual": eq.residual, "method": eq.method }));
            } else {
                println!("x* = {:?}\nresidual |F(x*)| = {:e} ({})", eq.ne, eq.residual, eq.method);
            }
        }
        Cmd::Tune { common, target, budget, out, threads, seed, no_late_check, time_limit } => {
            let time_limit = (time_limit > 0.0).then(|| std::time::Duration::from_secs_f64(time_limit));
            let mut o = crate::tune::TuneOptions { target, budget, seed, late_frames: !no_late_check, time_limit, ..Default::default() };
            o.threads = threads.unwrap_or(o.threads);
            app::tune(common.scenario.as_deref(), &common.overrides(), out, &o).context("qnash tune")?;
        }
        Cmd::Sweep {
            common,
            gamma,
            capacity,
            delay,
            periods,
            max_levels,
            tol,
            max_duration,
            rate_slack,
            fixed_gains,
            threads,
            out,
            theory,
        } => {
            let threads = threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            if !capacity.is_empty() {
                let cfg = crate::sweep::channel::ChannelSweepConfig {
                    capacities: capacity,
                    delays: delay,
                    tolerance: tol,
                    threads,
                    overrides: common.overrides(),
                    design: theory.inputs()?,
                };
                app::run_channel_sweep(common.scenario.as_deref(), &cfg, out).context("qnash sweep")?;
                return Ok(());
            }
            let cfg = SweepConfig {
                gammas: gamma,
                periods,
                max_levels,
                tolerance: tol,
                max_duration,
                threads,
                overrides: common.overrides(),
                design: theory.inputs()?,
                rate_slack,
                scale_gains: !fixed_gains,
            };
            app::run_sweep(common.scenario.as_deref(), &cfg, out, true).context("qnash sweep")?;
        }
    }
    Ok(())
}

fn player(p: PlayerArgs) -> anyhow::Result<()> {
    let id = node::resolve_id(p.id).map_err(anyhow::Error::msg)?;
    let secret = crate::net::load_secret(p.secret_file.as_deref()).map_err(anyhow::Error::msg)?;
    let rt = runtime()?;
    let coordinator = rt.block_on(node::coordinator_address(p.coordinator, p.coordinator_file.as_deref())).map_err(anyhow::Error::msg)?;
    let args = NodeArgs {
        id,
        coordinator,
        listen: p.listen,
        advertise: p.advertise,
        secret,
        connect_timeout: timeouts::COORDINATOR_CONNECT,
        checkpoint: p.checkpoint,
        coordinator_grace: std::time::Duration::from_secs_f64(p.coordinator_grace),
    };
    if let Err(e) = rt.block_on(tokio::task::LocalSet::new().run_until(node::run(args))) {
        tracing::error!("{e}");
        return Err(e).context("qnash player");
    }
    Ok(())
}

fn bench(which: BenchCmd) -> anyhow::Result<()> {
    match which {
        BenchCmd::FloorNode { args } => {
            crate::bench::floor::node(&crate::bench::floor::FloorNode::parse(&args).map_err(anyhow::Error::msg)?)?;
        }
        BenchCmd::Clock { period_ms, ticks } => {
            let c = runtime()?.block_on(crate::bench::clock(std::time::Duration::from_secs_f64(period_ms / 1e3), ticks))?;
            for (name, j) in [("tokio sleep", c.tokio_sleep), ("timerfd deadline", c.timerfd), ("clock_nanosleep (OS floor)", c.os_floor)] {
                println!("{name:>28}, {ticks} x {period_ms} ms: p50 {} ms, p99 {} ms, max {} ms", j.p50_ms, j.p99_ms, j.max_ms);
            }
        }
        BenchCmd::Long { ticks, out, json } => {
            let dir = crate::bench::bench_dir(out)?;
            let b = crate::bench::long::long(&ticks, &dir).context("qnash bench long")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                print!("{}", crate::bench::long::table(&b));
            }
        }
        BenchCmd::Bare { players, graphs, kinds, time_limit, seed, out, json } => {
            let dir = crate::bench::bench_dir(out)?;
            let players: Vec<usize> = players.into_iter().map(|p| p as usize).collect();
            let rows = crate::bench::bare::campaign(&kinds, &graphs, &players, time_limit, seed, &dir).context("qnash bench bare")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                rows.iter().for_each(|r| println!("{}", crate::bench::bare::line(r)));
                println!("wrote {}", dir.join("bare.json").display());
            }
        }
        BenchCmd::Scale { players, ticks, out, json } => {
            let dir = crate::bench::bench_dir(out)?;
            let players: Vec<usize> = players.into_iter().map(|p| p as usize).collect();
            let b = crate::bench::scale::scale(&players, ticks, &dir).context("qnash bench scale")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&b)?);
            } else {
                print!("{}", crate::bench::scale::table(&b));
            }
        }
        BenchCmd::Net { clock: ClockMode::Realtime, ticks, out, json, .. } => {
            let dir = crate::bench::bench_dir(out)?;
            let r = runtime()?.block_on(crate::bench::realtime::realtime_limit(&dir, ticks)).context("qnash bench net --clock realtime")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", crate::bench::realtime::table(&r));
            }
        }
        BenchCmd::Net { players, ticks, out, json, .. } => {
            let dir = crate::bench::bench_dir(out)?;
            let players: Vec<usize> = players.into_iter().map(|p| p as usize).collect();
            let rows = runtime()?.block_on(crate::bench::net(&players, ticks, &dir)).context("qnash bench net")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", crate::bench::table(&rows));
            }
        }
    }
    Ok(())
}

fn chaos(c: ChaosArgs) -> anyhow::Result<()> {
    if c.world {
        return world(c);
    }
    let ChaosArgs { common, schedules, seed, clock, time_scale, bound, out, .. } = c;
    let clocks = match clock {
        ChaosClock::Lockstep => vec![ClockMode::Lockstep],
        ChaosClock::Realtime => vec![ClockMode::Realtime],
        ChaosClock::Both => vec![ClockMode::Lockstep, ClockMode::Realtime],
    };
    let o = crate::chaos::ChaosOptions {
        overrides: common.overrides(),
        scenario: common.scenario,
        schedules,
        seed,
        clocks,
        time_scales: time_scale,
        out,
        bound: std::time::Duration::from_secs_f64(bound.clamp(1.0, 86400.0)),
        progress: true,
    };
    println!("seed {seed}: {schedules} schedules; outputs in {}", o.out.display());
    let c = crate::chaos::campaign(&o).context("qnash chaos")?;
    print!("{}", c.report());
    println!("wrote {}", o.out.join("chaos.json").display());
    if c.failed > 0 {
        anyhow::bail!("{} of {} chaos runs failed", c.failed, c.runs);
    }
    Ok(())
}

fn world(c: ChaosArgs) -> anyhow::Result<()> {
    let threads = c.workers.map_or_else(|| std::thread::available_parallelism().map_or(1, usize::from), |w| w as usize);
    let o = crate::world::WorldOptions {
        overrides: c.common.overrides(),
        scenario: c.common.scenario,
        schedules: c.schedules,
        seed: c.seed,
        only: c.only,
        time_scales: c.time_scale,
        out: c.out,
        threads,
        progress: c.only.is_some(),
    };
    let started = std::time::Instant::now();
    let w = crate::world::campaign(&o).context("qnash chaos --world")?;
    print!("{}", w.report());
    println!(
        "{} schedules in {:.1} s on {threads} threads; wrote {}",
        w.schedules,
        started.elapsed().as_secs_f64(),
        o.out.join("chaos.json").display()
    );
    if w.failed > 0 {
        anyhow::bail!("{} of {} world schedules failed", w.failed, w.schedules);
    }
    Ok(())
}
