//! The command line: every subcommand and flag, with the range checks done where a value is
//! parsed. [`super::main`] dispatches.

use std::path::PathBuf;

use crate::app::DesignChoice;
use crate::core::design::DesignInputs;
use crate::core::id::PlayerId;
use crate::net::coordinator::LinkReset;
use crate::net::launch::NetOptions;
use crate::net::proto::ClockMode;
use crate::net::settings::{parse_time_scale, RunSettings};
use crate::scenario::limits::{MAX_PERIOD, MAX_PLAYERS, MAX_TICKS};
use clap::{Args, Parser, Subcommand};

#[derive(Parser)]
#[command(name = "qnash", version, about = "Distributed Nash equilibrium seeking under quantized communication")]
pub struct Cli {
    #[command(subcommand)]
    pub cmd: Cmd,
}

#[derive(Args, Clone)]
pub struct Common {
    /// Scenario TOML; the embedded scenarios/paper-energy.toml when omitted.
    pub scenario: Option<PathBuf>,
    /// Override a scenario key, e.g. --set quantizer.levels=2 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// How players step between samples: exact (the closed form, the default for the built-in
    /// affine games) or rk4 (any game, and the cross-check); the same as
    /// --set dynamics.integrator=...
    #[arg(long, value_parser = ["exact", "rk4"])]
    integrator: Option<String>,
}

impl Common {
    /// The --set overrides, with --integrator last so that it wins.
    pub fn overrides(&self) -> Vec<String> {
        let mut all = self.set.clone();
        all.extend(self.integrator.iter().map(|i| format!("dynamics.integrator=\"{i}\"")));
        all
    }
}

#[derive(Args, Clone)]
pub struct Theory {
    /// alpha/epsilon for the theory (default: twice the least admissible ratio).
    #[arg(long)]
    pub ratio: Option<f64>,
    /// beta in (0, 1) of Section 3: rho and the rate gamma = nu beta epsilon / 4 take it.
    #[arg(long, default_value_t = 0.5)]
    pub beta: f64,
    /// a1 in (0, 1), condition (a1)'s bound, which sets the largest T:
    /// (e^(alpha lambda_N T) - 1)(e^(gamma T) - 1) rho / epsilon <= a1.
    #[arg(long, default_value_t = 0.5)]
    a1: f64,
    /// a2 > 0, condition (a2)'s, which sets the least L:
    /// L >= sqrt(N n) e^((gamma + alpha lambda_N) T) / (2 a2) - 1/2.
    #[arg(long, default_value_t = 0.25)]
    a2: f64,
    /// rho_0 > 1 in Theorem 3's construction.
    #[arg(long, default_value_t = std::f64::consts::E)]
    rho0: f64,
}

impl NetFlags {
    pub fn options(self, common: Common) -> NetOptions {
        NetOptions { overrides: common.overrides(), scenario: common.scenario, out: self.out, settings: self.settings }
    }
}

impl Theory {
    pub fn inputs(&self) -> anyhow::Result<DesignInputs> {
        DesignInputs { ratio: self.ratio, beta: self.beta, a1: self.a1, a2: self.a2, rho0: self.rho0 }
            .validate()
            .map_err(anyhow::Error::msg)
    }
}

/// The flags of a networked run: its settings (defaults and checks in the library) and where
/// its outputs go.
#[derive(Args, Clone)]
pub struct NetFlags {
    #[command(flatten)]
    pub settings: RunSettings,
    /// Output folder (default results/<name>/).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// A finite number in [lo, hi], checked where it is parsed: durations, scales and fractions
/// never reach a conversion or an allocation unchecked.
pub fn within(lo: f64, hi: f64) -> impl Fn(&str) -> Result<f64, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        s.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && (lo..=hi).contains(v))
            .ok_or_else(|| format!("{s}: expected a number in [{lo}, {hi}]"))
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum ChaosClock {
    Lockstep,
    Realtime,
    Both,
}

#[derive(Subcommand)]
pub enum BenchCmd {
    /// One process of the TCP floor (started by `qnash bench net`).
    #[command(hide = true)]
    FloorNode { args: Vec<String> },
    /// Wake-up lateness of tokio's sleep, the timerfd deadline and a bare clock_nanosleep loop.
    Clock {
        /// The period between deadlines, in milliseconds.
        #[arg(long, default_value_t = 10.0, value_parser = within(0.01, 60_000.0))]
        period_ms: f64,
        /// Deadlines each clock waits for.
        #[arg(long, default_value_t = 400, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
        ticks: u64,
    },
    /// Peak RSS, wall time and output size of `qnash run` at each length (lockstep, the
    /// embedded paper scenario), each in its own process, with the growth fitted over them.
    Long {
        /// Run lengths in ticks, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "10000,100000,1000000", value_parser = clap::value_parser!(u64).range(1..=MAX_TICKS))]
        ticks: Vec<u64>,
        /// Where the runs write (default: a fresh folder under the system's temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the rows as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Bare files (only [game] and [graph]) of each kind, graph and size, each run by `qnash sim`
    /// (so tuned first): converged, explained (the tuner's account of why not) or failed, and how
    /// long each took against the time limit. Writes the files, their runs and bare.json.
    Bare {
        /// Numbers of players, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "4,10,20,50", value_parser = clap::value_parser!(u64).range(2..=200))]
        players: Vec<u64>,
        /// Graph kinds, comma-separated: ring, path, star, random.
        #[arg(long, value_delimiter = ',', default_value = "ring,path,star,random")]
        graphs: Vec<String>,
        /// Game kinds, comma-separated: energy, quadratic, cournot.
        #[arg(long, value_delimiter = ',', default_value = "energy,quadratic,cournot")]
        kinds: Vec<String>,
        /// Each tuner's time limit in seconds (QNASH_TUNE_SECONDS of each `qnash sim`).
        #[arg(long, default_value_t = crate::tune::DEFAULT_TIME_LIMIT.as_secs_f64(), value_parser = within(0.0, 1e9))]
        time_limit: f64,
        /// The seed the games (and random graphs) are drawn from.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Where the files and runs go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the rows as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Start-up, simulator (exact and RK4) and lockstep ticks/s, players' and the run's peak RSS
    /// of Cournot rings of each size, with the growth in N fitted over them.
    Scale {
        /// Ring sizes, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "5,20,100,300,1000", value_parser = clap::value_parser!(u64).range(2..=MAX_PLAYERS as u64))]
        players: Vec<u64>,
        /// Ticks of each run (the simulator's fixed costs weigh on small rings in short runs).
        #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u64).range(1..=MAX_TICKS))]
        ticks: u64,
        /// Where the generated scenarios and run outputs go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the rows as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Lockstep ticks/s of N player processes on a ring against the in-process simulation.
    Net {
        /// Ring sizes to measure, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "5,20,100,300", value_parser = clap::value_parser!(u64).range(2..=MAX_PLAYERS as u64))]
        players: Vec<u64>,
        /// Ticks of each run (and of the floor's rounds).
        #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(1..=MAX_TICKS))]
        ticks: u64,
        /// realtime: find the highest time-scale at which the paper scenario, run for --ticks ticks, holds its clock and
        /// converges to 1e-4, next to its lockstep ticks/s.
        #[arg(long, value_enum, default_value = "lockstep")]
        clock: ClockMode,
        /// Where the generated scenarios and run outputs go (default: a temporary folder).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Print the rows as JSON.
        #[arg(long)]
        json: bool,
    },
}

pub fn parse_reset(s: &str) -> Result<LinkReset, String> {
    let bad = || format!("{s}: expected TICK:PLAYER:PEER with player ids from 1");
    let p: Vec<&str> = s.split(':').collect();
    let id = |v: &str| v.parse::<u32>().ok().and_then(PlayerId::from_number).ok_or_else(bad);
    match p.as_slice() {
        [k, i, j] => Ok(LinkReset { at: k.parse().map_err(|_| bad())?, player: id(i)?, peer: id(j)? }),
        _ => Err(bad()),
    }
}

#[derive(Subcommand)]
pub enum Cmd {
    /// Launch the coordinator and N player processes on 127.0.0.1 and run the scenario over TCP.
    Run {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        net: NetFlags,
        /// Test hook: at tick K player I closes its link to J (repeatable), e.g. 100:1:2.
        #[arg(long = "reset-link", value_name = "K:I:J", value_parser = parse_reset)]
        reset_link: Vec<LinkReset>,
        /// No progress bar or table.
        #[arg(long)]
        quiet: bool,
        /// Run each player in its own network namespace (needs root, ip, nft); os-partition
        /// faults turn this on.
        #[arg(long)]
        netns: bool,
        /// Players write an on-disk checkpoint every tick and a killed player restores x^i from
        /// it (exact) instead of from its neighbours' copies (off by the quantization error).
        #[arg(long)]
        checkpoint: bool,
    },
    /// One player process (started by `qnash run`, srun, or by hand).
    Player(PlayerArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
    /// The coordinator alone, for players launched elsewhere.
    Coordinator {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        net: NetFlags,
        /// Where players register (host:port; port 0 picks a free one).
        #[arg(long, default_value = "127.0.0.1:0")]
        listen: String,
        /// Write the bound address here for `qnash player --coordinator-file`.
        #[arg(long)]
        addr_file: Option<PathBuf>,
        /// File holding the hex run secret (else QNASH_SECRET_FILE or QNASH_SECRET); every
        /// player must be given the same one.
        #[arg(long)]
        secret_file: Option<PathBuf>,
        /// Go on with the run in DIR whose coordinator died, from DIR/record, at the address it
        /// had (the scenario and flags come from the record).
        #[arg(long, value_name = "DIR")]
        resume: Option<PathBuf>,
        /// Print nothing but errors.
        #[arg(long)]
        quiet: bool,
        /// The players keep checkpoints (as under `qnash run --checkpoint`).
        #[arg(long)]
        checkpoint_players: bool,
        /// The launcher's socket, when `qnash run` started this coordinator as its child.
        #[arg(long, hide = true)]
        launcher_fd: Option<i32>,
    },
    /// A seeded campaign of random overlapping fault schedules, each run over the network and
    /// checked: ends within a bound, no panic, nothing lost or duplicated, every copy agrees or
    /// was repaired, every fault recovered, lockstep bit-identical to the fault-free run where no
    /// state was lost. Prints the command that reproduces each failure.
    Chaos(ChaosArgs),
    /// Deterministic in-process run of N sans-IO players.
    Sim {
        #[command(flatten)]
        common: Common,
        /// Output folder (default results/<name>/).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Also run sampled-f64 and continuous, for Fig. 4.
        #[arg(long)]
        compare: bool,
        /// Use the scenario's parameters or the theory design.
        #[arg(long, value_enum, default_value = "scenario")]
        design: DesignChoice,
        #[command(flatten)]
        theory: Theory,
        /// Apply every frame one tick late, at (k+1)T, as in real time under load.
        #[arg(long)]
        one_tick_late: bool,
        /// Keep every estimate in trajectory.csv every M ticks (errors every tick); auto: every
        /// tick for a short run, and so that the estimates take about 30 MB for a long one.
        #[arg(long, default_value = "auto", value_parser = crate::net::settings::parse_every)]
        telemetry_every: u64,
        /// The trajectory file's format: csv, parquet, or auto (csv up to 10^5 ticks).
        #[arg(long, value_enum, default_value = "auto")]
        trajectory: crate::record::TrajectoryFormat,
    },
    /// Theory of Section 3 and Theorems 1-3 for the scenario.
    Design {
        #[command(flatten)]
        common: Common,
        /// Print the design as JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        theory: Theory,
    },
    /// The Nash equilibrium, computed centrally.
    Ne {
        #[command(flatten)]
        common: Common,
        /// Print {"ne": [...], "residual": ...} as JSON.
        #[arg(long)]
        json: bool,
    },
    /// The fewest payload bits per edge to reach and keep an accuracy: searches alpha, epsilon,
    /// T, L, s0, gamma and L0, and checks the choice for robustness.
    Tune {
        #[command(flatten)]
        common: Common,
        /// error/error(0) to reach and keep to the end of the run.
        #[arg(long, default_value_t = 1e-6, value_parser = within(1e-15, 0.5))]
        target: f64,
        /// Simulations in all: the search, the robustness checks and the L0 scan.
        #[arg(long, default_value_t = crate::tune::DEFAULT_BUDGET)]
        budget: usize,
        /// Output folder (default results/<name>/tune/).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Simulations run at once (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Seeds of the redrawn initial estimates: SEED, SEED + 1, SEED + 2.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Drop the one-tick-late requirement (search and checks): cheaper where delay-tolerant
        /// consensus is the bottleneck, at the price of that robustness.
        #[arg(long)]
        no_late_check: bool,
        /// Start no simulation after this many seconds (0: no limit, and the search is the same
        /// on any machine); the cheapest candidate's checks still run.
        #[arg(long, default_value_t = crate::tune::DEFAULT_TIME_LIMIT.as_secs_f64(), value_parser = within(0.0, 1e9))]
        time_limit: f64,
    },
    /// Least bandwidth per convergence rate (Fig. 5); with --capacity, the final error over
    /// channels of each capacity and delay.
    Sweep {
        #[command(flatten)]
        common: Common,
        /// Comma-separated gamma values.
        #[arg(long, value_delimiter = ',', required_unless_present = "capacity", value_parser = within(1e-6, 1e6))]
        gamma: Vec<f64>,
        /// Channel capacities as multiples of the bound n log2(2L+1)/T: runs the scenario over a
        /// [channel] of each capacity and --delay, instead of Fig. 5's sweep.
        #[arg(long, value_delimiter = ',', conflicts_with = "gamma", value_parser = within(1e-6, 1e6))]
        capacity: Vec<f64>,
        /// With --capacity: one-way channel delays, simulated seconds.
        #[arg(long, value_delimiter = ',', default_value = "0,0.01,0.05,0.1,0.2", requires = "capacity", value_parser = within(0.0, 1e7))]
        delay: Vec<f64>,
        /// Candidate periods T.
        #[arg(long, value_delimiter = ',', default_value = "0.01,0.02,0.03,0.05,0.07,0.1,0.14,0.2,0.3,0.5,0.7,1.0", value_parser = within(1e-6, MAX_PERIOD))]
        periods: Vec<f64>,
        /// The largest L of the (T, L) grid.
        #[arg(long, default_value_t = 6)]
        max_levels: u32,
        /// Final error every accepted run must reach (with --capacity: what counts as converged).
        #[arg(long, default_value_t = 1e-4, value_parser = within(f64::MIN_POSITIVE, f64::MAX))]
        tol: f64,
        /// The longest run a gamma may take, in simulated seconds (each run lasts long enough for
        /// the error to fall by the tolerance at rate gamma, up to this).
        #[arg(long, default_value_t = 400.0, value_parser = within(1e-6, 1e7))]
        max_duration: f64,
        /// Accept fitted rates down to (1 - slack) gamma.
        #[arg(long, default_value_t = 0.02, value_parser = within(0.0, 0.99))]
        rate_slack: f64,
        /// Keep the scenario's alpha and epsilon instead of scaling them with gamma.
        #[arg(long)]
        fixed_gains: bool,
        /// Simulations run at once (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
        /// Output folder (default results/<name>/sweep/).
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        theory: Theory,
    },
}

/// `qnash player`.
#[derive(Args)]
pub struct PlayerArgs {
    /// 1-based player id; defaults to SLURM_PROCID (rank 0 is the coordinator).
    #[arg(long)]
    pub id: Option<u32>,
    /// Coordinator address host:port.
    #[arg(long, conflicts_with = "coordinator_file")]
    pub coordinator: Option<String>,
    /// A file the coordinator writes its address to (waited for).
    #[arg(long)]
    pub coordinator_file: Option<PathBuf>,
    /// Where to accept neighbour links.
    #[arg(long, default_value = "127.0.0.1:0")]
    pub listen: String,
    /// The address neighbours dial, when it is not the one bound (NAT, a forwarded port, a
    /// proxy); default: the bound address.
    #[arg(long)]
    pub advertise: Option<String>,
    /// File holding the hex run secret (else QNASH_SECRET_FILE or QNASH_SECRET).
    #[arg(long)]
    pub secret_file: Option<PathBuf>,
    /// Log here instead of stderr.
    #[arg(long)]
    pub log_file: Option<PathBuf>,
    /// Checkpoint folder (see `qnash run --checkpoint`).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Seconds to keep the state and wait for a coordinator at the same address after the
    /// control connection drops (0: end at once).
    #[arg(long, default_value_t = 30.0, value_parser = within(0.0, 86400.0))]
    pub coordinator_grace: f64,
}

/// `qnash chaos`.
#[derive(Args)]
pub struct ChaosArgs {
    #[command(flatten)]
    pub common: Common,
    /// Schedules to draw and run (each in both clocks with --clock both).
    #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
    pub schedules: u64,
    /// The campaign's seed: schedule I of seed S is the same on every machine.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The clock each schedule runs in: lockstep, realtime, or both (each schedule twice).
    #[arg(long, value_enum, default_value = "both")]
    pub clock: ChaosClock,
    /// Each real-time run draws its time-scale (how many times faster than simulated time) from
    /// this list; include rates the machine cannot hold, where `late` is the true verdict.
    #[arg(long, value_delimiter = ',', default_values_t = [10.0, 100.0, 1000.0], value_parser = parse_time_scale)]
    pub time_scale: Vec<f64>,
    /// Seconds after which a run that has not ended fails and is killed.
    #[arg(long, default_value_t = 120.0, value_parser = within(1.0, 86400.0))]
    pub bound: f64,
    /// Where chaos.json and each run's folder go.
    #[arg(long, default_value = "results/chaos")]
    pub out: PathBuf,
    /// Run the schedules in the deterministic world (the real cores in one process, on a
    /// virtual clock) instead of as processes; each schedule draws its own clock.
    #[arg(long)]
    pub world: bool,
    /// With --world: run only this schedule (a replay), and shrink it if it fails.
    #[arg(long, requires = "world")]
    pub only: Option<u64>,
    /// With --world: worker threads (default: one per core).
    #[arg(long, requires = "world", value_parser = clap::value_parser!(u64).range(1..=64))]
    pub workers: Option<u64>,
}

#[cfg(test)]
mod tests {
    use clap::CommandFactory;

    /// Every command says what it does and every flag has a help line: `--help` is the first
    /// documentation a user reads.
    #[test]
    fn every_command_and_flag_has_a_help_line() {
        fn walk(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
            let here = format!("{path} {}", cmd.get_name()).trim().to_string();
            if cmd.get_about().is_none() && path.contains(' ') {
                missing.push(format!("{here}: no about"));
            }
            for a in cmd.get_arguments().filter(|a| !a.is_hide_set() && !matches!(a.get_id().as_str(), "help" | "version")) {
                if a.get_help().is_none_or(|h| h.to_string().trim().is_empty()) {
                    missing.push(format!("{here} {}", a.get_long().map_or(a.get_id().to_string(), |l| format!("--{l}"))));
                }
            }
            for sub in cmd.get_subcommands().filter(|c| !c.is_hide_set()) {
                walk(sub, &here, missing);
            }
        }
        let mut missing = Vec::new();
        walk(&super::Cli::command(), "", &mut missing);
        assert!(missing.is_empty(), "without a help line:\n{}", missing.join("\n"));
    }
}
