//! The one binary: parse arguments, set up tracing, call the library.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use qnash::app::{self, DesignChoice};
use qnash::core::design::DesignInputs;
use qnash::sweep::SweepConfig;

#[derive(Parser)]
#[command(name = "qnash", version, about = "Distributed Nash equilibrium seeking under quantized communication")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Clone)]
struct Common {
    /// Scenario TOML; the embedded scenarios/paper-energy.toml when omitted.
    scenario: Option<PathBuf>,
    /// Override a scenario key, e.g. --set quantizer.levels=2 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

#[derive(Args, Clone)]
struct Theory {
    /// alpha/epsilon for the theory (default: twice the least admissible ratio).
    #[arg(long)]
    ratio: Option<f64>,
    #[arg(long, default_value_t = 0.5)]
    beta: f64,
    #[arg(long, default_value_t = 0.5)]
    a1: f64,
    #[arg(long, default_value_t = 0.25)]
    a2: f64,
    /// rho_0 > 1 in Theorem 3's construction.
    #[arg(long, default_value_t = std::f64::consts::E)]
    rho0: f64,
}

impl Theory {
    fn inputs(&self) -> anyhow::Result<DesignInputs> {
        anyhow::ensure!(self.beta > 0.0 && self.beta < 1.0, "--beta must be in (0, 1)");
        anyhow::ensure!(self.a1 > 0.0 && self.a1 < 1.0, "--a1 must be in (0, 1)");
        anyhow::ensure!(self.a2 > 0.0, "--a2 must be > 0");
        anyhow::ensure!(self.rho0 > 1.0, "--rho0 must be > 1");
        anyhow::ensure!(self.ratio.is_none_or(|r| r > 0.0), "--ratio must be > 0");
        Ok(DesignInputs { ratio: self.ratio, beta: self.beta, a1: self.a1, a2: self.a2, rho0: self.rho0 })
    }
}

#[derive(Subcommand)]
enum Cmd {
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
    },
    /// Theory of Section 3 and Theorems 1-3 for the scenario.
    Design {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        theory: Theory,
    },
    /// The Nash equilibrium, computed centrally.
    Ne {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        json: bool,
    },
    /// Least bandwidth per convergence rate (Fig. 5).
    Sweep {
        #[command(flatten)]
        common: Common,
        /// Comma-separated gamma values.
        #[arg(long, value_delimiter = ',', required = true)]
        gamma: Vec<f64>,
        /// Candidate periods T.
        #[arg(long, value_delimiter = ',', default_value = "0.01,0.02,0.03,0.05,0.07,0.1,0.14,0.2,0.3,0.5,0.7,1.0")]
        periods: Vec<f64>,
        #[arg(long, default_value_t = 6)]
        max_levels: u32,
        /// Final error every accepted run must reach.
        #[arg(long, default_value_t = 1e-4)]
        tol: f64,
        #[arg(long, default_value_t = 400.0)]
        max_duration: f64,
        /// Accept fitted rates down to (1 - slack) gamma.
        #[arg(long, default_value_t = 0.02)]
        rate_slack: f64,
        /// Keep the scenario's alpha and epsilon instead of scaling them with gamma.
        #[arg(long)]
        fixed_gains: bool,
        #[arg(long)]
        threads: Option<usize>,
        #[arg(long)]
        out: Option<PathBuf>,
        #[command(flatten)]
        theory: Theory,
    },
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "warn".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Sim { common, out, compare, design, theory } => {
            let opts = app::SimOptions {
                scenario: common.scenario.as_deref(),
                overrides: &common.set,
                out,
                compare,
                design,
                design_inputs: theory.inputs()?,
                progress: true,
            };
            app::sim(&opts).context("qnash sim")?;
        }
        Cmd::Design { common, json, theory } => {
            let d = app::design(common.scenario.as_deref(), &common.set, &theory.inputs()?).context("qnash design")?;
            if json {
                println!("{}", serde_json::to_string_pretty(&d)?);
            } else {
                print!("{}", app::design_human(&d));
            }
        }
        Cmd::Ne { common, json } => {
            let (_, eq) =
                app::load(common.scenario.as_deref(), &common.set, DesignChoice::Scenario, &DesignInputs::default()).context("qnash ne")?;
            if json {
                println!("{}", serde_json::json!({ "ne": eq.ne, "residual": eq.residual, "method": eq.method }));
            } else {
                println!("x* = {:?}\nresidual |F(x*)| = {:e} ({})", eq.ne, eq.residual, eq.method);
            }
        }
        Cmd::Sweep { common, gamma, periods, max_levels, tol, max_duration, rate_slack, fixed_gains, threads, out, theory } => {
            let threads = threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let cfg = SweepConfig {
                gammas: gamma,
                periods,
                max_levels,
                tolerance: tol,
                max_duration,
                threads,
                overrides: common.set.clone(),
                design: theory.inputs()?,
                rate_slack,
                scale_gains: !fixed_gains,
            };
            app::run_sweep(common.scenario.as_deref(), &common.set, &cfg, out, true).context("qnash sweep")?;
        }
    }
    Ok(())
}
