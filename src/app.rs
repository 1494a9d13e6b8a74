//! The subcommands, as library functions the thin binary calls: each loads what it needs, runs,
//! writes its outputs and prints what a person reads.

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::core::design::{Design, DesignInputs};
use crate::core::ne::NeError;
use crate::net::launch::{self, CoordinatorOptions, LaunchError, Launched, Ran, ResumeOptions, RunOptions, Shutdown};
use crate::record::RunRecord;
use crate::report::figures::{self, SweepPoint};
use crate::report::network::{self, NetFigures};
use crate::report::summary::{summarize, Summary};
use crate::report::{default_out, io_err, trajectory, write_json, write_run, ReportError};
use crate::scenario::{Mode, Scenario, ScenarioError, Setup, Tunable};
use crate::sim::{simulate_into, simulate_with, Delivery};
use crate::sweep::{self, SweepConfig};
use crate::theory;
use crate::tune::outputs::{self, TuneReport};
use crate::tune::{self, TuneError, TuneOptions};

#[derive(Debug, Error)]
pub enum AppError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error("equilibrium: {0}")]
    Ne(#[from] NeError),
    #[error(transparent)]
    Launch(#[from] LaunchError),
    #[error("the run's verdict is {}: {reasons} (outputs in {out})", verdict.as_str())]
    Verdict { verdict: network::Verdict, reasons: String, out: String },
    #[error(transparent)]
    Tune(#[from] TuneError),
    #[error("{0}")]
    Usage(String),
}

impl AppError {
    /// The process's exit status: a verdict's own (see [`network::Verdict::exit_code`]), the
    /// incomplete verdict's for a run that ended early, 1 for anything else.
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Verdict { verdict, .. } => verdict.exit_code(),
            Self::Launch(LaunchError::Incomplete(_)) => network::Verdict::Incomplete.exit_code(),
            _ => 1,
        }
    }
}

/// Which parameters a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DesignChoice {
    /// The scenario's own parameters.
    Scenario,
    /// The parameters Section 3's theory guarantees (see `qnash design`).
    Theory,
}

/// Loads the scenario, applying the theory design on top when asked, and solves its equilibrium.
/// A scenario with auto keys is tuned first (see [`tune::ready`]).
pub fn load(path: Option<&Path>, overrides: &[String], design: DesignChoice, inputs: &DesignInputs) -> Result<Setup, AppError> {
    let sc = Scenario::load(path, overrides)?;
    if design == DesignChoice::Scenario {
        return Ok(Setup::new(tune::ready(sc)?)?);
    }
    let setup = Setup::new(sc)?;
    let d = theory::design_for(&setup, inputs)?;
    let mut ov = overrides.to_vec();
    ov.extend(theory::theory_overrides(&d));
    if setup.scenario.auto.contains(&Tunable::Duration) {
        // Long enough for the theory's guaranteed rate to bring the error down by 1e6.
        ov.push(format!("run.duration={:?}", sweep::duration_for(0.0, 1.0, 1e-6, d.gamma, f64::INFINITY)));
    }
    tracing::info!(?ov, "theory design overrides");
    Ok(Setup { scenario: Scenario::load(path, &ov)?, ..setup })
}

pub struct SimOptions<'a> {
    pub scenario: Option<&'a Path>,
    pub overrides: &'a [String],
    pub out: Option<PathBuf>,
    pub compare: bool,
    pub design: DesignChoice,
    pub design_inputs: DesignInputs,
    pub progress: bool,
    /// When frames take effect (every baseline of --compare too).
    pub delivery: Delivery,
    /// Keep every estimate in the trajectory file every this many ticks (None: so that the
    /// file stays small, [`trajectory::auto_every`]).
    pub estimates_every: Option<u64>,
    pub trajectory: crate::record::TrajectoryFormat,
}

impl<'a> SimOptions<'a> {
    /// `qnash sim`'s defaults for a scenario (None: the embedded one), writing to `out` (None:
    /// `results/<name>`), with no progress bar.
    pub fn new(scenario: Option<&'a Path>, out: Option<PathBuf>) -> Self {
        Self {
            scenario,
            overrides: &[],
            out,
            compare: false,
            design: DesignChoice::Scenario,
            design_inputs: DesignInputs::default(),
            progress: false,
            delivery: Delivery::OnTime,
            estimates_every: None,
            trajectory: crate::record::TrajectoryFormat::Auto,
        }
    }
}

/// `qnash sim`: returns the summary of the scenario's own mode.
pub fn sim(o: &SimOptions) -> Result<Summary, AppError> {
    let setup = load(o.scenario, o.overrides, o.design, &o.design_inputs)?;
    if o.compare && setup.scenario.substeps().is_none() {
        return Err(AppError::Usage(format!(
            "--compare: the continuous baseline steps RK4, and this scenario's gains (dynamics.alpha, dynamics.epsilon) need more than {} sub-steps a period: lower them or run.period, or leave out --compare",
            crate::scenario::limits::MAX_SUBSTEPS
        )));
    }
    if o.delivery == Delivery::OneTickLate && setup.scenario.channel.is_some() {
        return Err(AppError::Usage("--one-tick-late: the scenario's [channel] decides when frames arrive; give one or the other".into()));
    }
    let out = o.out.clone().unwrap_or_else(|| default_out(&setup.scenario));
    std::fs::create_dir_all(&out).map_err(crate::report::io_err(&out))?;
    let ticks = setup.sampling().ticks;
    let blocks = setup.scenario.game().blocks();
    let every = o.estimates_every.unwrap_or_else(|| trajectory::auto_every(ticks, blocks));
    let mut file = trajectory::TrajectoryWriter::create(&out, o.trajectory, blocks, every, ticks)?;
    let rec = simulate_into(&setup, o.delivery, o.progress, &mut file);
    let mut summary = summarize(&setup, &rec);
    summary.trajectory = Some(file.finish()?);
    write_run(&out, &setup, &rec, &summary)?;
    let mut runs = vec![(setup.mode, rec)];
    if o.compare {
        for m in [Mode::Quantized, Mode::SampledF64, Mode::Continuous] {
            if m != setup.mode {
                let other = setup.in_mode(m);
                let r = simulate_with(&other, o.delivery, o.progress);
                write_json(&out.join(format!("summary-{}.json", m.as_str())), &summarize(&other, &r))?;
                runs.push((m, r));
            }
        }
    }
    let labelled: Vec<(&str, &RunRecord)> = runs.iter().map(|(m, r)| (m.as_str(), r)).collect();
    figures::fig4(&out, &labelled)?;
    println!("{}", summary.human());
    println!("wrote {}", out.display());
    Ok(summary)
}

/// The summary of a networked run with its network figures, and every output written.
pub fn net_outputs(l: &Launched) -> Result<Summary, AppError> {
    let mut summary = summarize(&l.setup, &l.net.record);
    summary.net = Some(network::figures(&l.setup, &l.net));
    summary.trajectory = l.net.trajectory.clone();
    write_run(&l.out, &l.setup, &l.net.record, &summary)?;
    figures::fig4(&l.out, &[(l.setup.mode.as_str(), &l.net.record)])?;
    if l.setup.mode == Mode::Quantized {
        network::bitrate_plot(&l.out, &l.setup, &l.net)?;
    }
    Ok(summary)
}

/// The warning a real-time run that did not hold its clock starts with.
pub fn pace_warning(x: &NetFigures) -> Option<String> {
    let p = x.pace.as_ref().filter(|p| !p.held)?;
    let overruns: u64 = p.overruns.iter().map(|o| o.1).sum();
    Some(format!(
        "WARNING: the clock was not held: requested {:.0} ticks/s, achieved {:.0} ticks/s, {overruns} overruns (ticks due before the previous tick's work was done)",
        p.requested_ticks_per_s, p.achieved_ticks_per_s
    ))
}

/// The lines `qnash run` prints under the summary; the verdict is the last.
pub fn net_human(x: &NetFigures) -> String {
    let clock = x.clock.as_str();
    let mut s = format!(
        "  clock {clock}, wire {:.2} bit/s, kernel {:.2} bit/s, payload/bound {:.5}, startup {:.3} s, {:.0} ticks/s\n",
        x.wire_bandwidth_bps, x.tcp_bytes_sent_bps, x.bound_ratio, x.startup_seconds, x.ticks_per_wall_second,
    );
    if let Some(j) = &x.tick_jitter {
        s += &format!("  tick jitter p50 {} ms, p99 {} ms, max {} ms; late messages {}\n", j.p50_ms, j.p99_ms, j.max_ms, x.late_messages);
    }
    if let Some(p) = &x.pace {
        let overruns: u64 = p.overruns.iter().map(|o| o.1).sum();
        s += &format!(
            "  pace: requested {:.0} ticks/s, achieved {:.0} ticks/s, overruns {overruns}; frames late by 0/1/2/3/4-7/8-15/16+ ticks: {:?}\n",
            p.requested_ticks_per_s, p.achieved_ticks_per_s, x.lateness_ticks
        );
    }
    for st in &x.coordinator_stalls {
        s += &format!("  the coordinator's process stalled for {:.3} s at tick {} (its monotonic clock jumped)\n", st.seconds, st.tick);
    }
    s += &network::table(&x.per_edge);
    s += &network::fault_table(&x.faults);
    s += &format!(
        "  decoder agreement {}, lost {}, duplicated {}, superseded {}, reconnects {}, resyncs {}, refreshes {}, repairs {}\n",
        x.decoder_agreement,
        x.messages_lost,
        x.messages_duplicated,
        x.messages_superseded,
        x.reconnects,
        x.resyncs,
        x.refreshes,
        x.repairs.len()
    );
    s += &network::verdict_line(x);
    s + "\n"
}

fn print_net(summary: &Summary, out: &Path) {
    if let Some(w) = summary.net.as_ref().and_then(pace_warning) {
        println!("{w}");
    }
    println!("{}", summary.human());
    println!("wrote {}", out.display());
    if let Some(x) = &summary.net {
        print!("{}", net_human(x));
    }
}

/// A verdict scripts and CI can rely on: late, diverged and incomplete runs fail (after writing).
fn checked(summary: Summary, out: &Path) -> Result<Summary, AppError> {
    match &summary.net {
        Some(x) if !x.verdict.ok() => {
            Err(AppError::Verdict { verdict: x.verdict, reasons: x.verdict_reasons.join("; "), out: out.display().to_string() })
        }
        _ => Ok(summary),
    }
}

/// A run that ended early still writes what it has: summary.json (verdict incomplete) and the
/// trajectory of the ticks every player reported; the logs are already in place.
fn write_incomplete(e: LaunchError) -> AppError {
    if let LaunchError::Incomplete(i) = &e {
        let reason = i.reason.clone();
        let s = network::incomplete(&i.setup, &reason, &i.partial);
        // The trajectory file holds what was released before the end: the coordinator wrote it.
        if let Err(w) = crate::report::write_json(&i.out.join("summary.json"), &s) {
            tracing::error!("writing what the incomplete run measured: {w}");
        }
    }
    AppError::Launch(e)
}

/// `qnash run`, stopped early (with what it measured) when `shutdown` says so.
pub async fn run(o: RunOptions, shutdown: Shutdown) -> Result<(), AppError> {
    let print = o.progress;
    match launch::run(o, shutdown).await.map_err(write_incomplete)? {
        Ran::Here(l) => {
            let summary = net_outputs(&l)?;
            if print {
                print_net(&summary, &l.out);
            }
            checked(summary, &l.out).map(|_| ())
        }
        Ran::Child { out, status } => child_verdict(&out, status),
    }
}

/// A coordinator in its own process wrote (and printed) the outputs; its verdict is the run's.
fn child_verdict(out: &Path, status: std::process::ExitStatus) -> Result<(), AppError> {
    if status.success() {
        return Ok(());
    }
    let summary: Option<serde_json::Value> =
        std::fs::read_to_string(out.join("summary.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    let reasons = summary.as_ref().and_then(|s| s["verdict_reasons"].as_array().cloned()).unwrap_or_default();
    let reasons: Vec<String> = reasons.iter().filter_map(|r| r.as_str().map(String::from)).collect();
    match summary.as_ref().and_then(|s| s["verdict"].as_str()).and_then(network::Verdict::parse) {
        Some(verdict) if !verdict.ok() => Err(AppError::Verdict { verdict, reasons: reasons.join("; "), out: out.display().to_string() }),
        _ => Err(AppError::Usage(format!("the coordinator exited with {status} (see {}/logs/coordinator.log)", out.display()))),
    }
}

/// `qnash coordinator`, and `qnash coordinator --resume DIR`.
pub async fn coordinate(o: CoordinatorOptions, resume: Option<ResumeOptions>) -> Result<Summary, AppError> {
    let print = o.progress;
    let l = match resume {
        Some(r) => launch::resume(r).await,
        None => launch::coordinate(o).await,
    }
    .map_err(write_incomplete)?;
    let summary = net_outputs(&l)?;
    if print {
        print_net(&summary, &l.out);
    }
    checked(summary, &l.out)
}

/// `qnash ne`.
pub fn ne(scenario: Option<&Path>, overrides: &[String]) -> Result<crate::core::ne::Equilibrium, AppError> {
    let sc = Scenario::load(scenario, overrides)?;
    Ok(crate::core::ne::solve(sc.game(), &sc.init.row(0))?)
}

/// `qnash design`: needs only the game and the graph, so a bare file is not tuned first.
pub fn design(scenario: Option<&Path>, overrides: &[String], inputs: &DesignInputs) -> Result<Design, AppError> {
    let setup = Setup::new(Scenario::load(scenario, overrides)?)?;
    let mut d = theory::design_for(&setup, inputs)?;
    // Placeholders are no parameters to check; an empty list says so (see design_human).
    if !setup.scenario.is_complete() {
        d.conditions.clear();
    }
    Ok(d)
}

pub fn design_human(d: &Design) -> String {
    let mut s = String::new();
    let row = |s: &mut String, k: &str, v: String| *s += &format!("  {k:<34} {v}\n");
    s += "constants\n";
    row(&mut s, "mu, theta, theta_F", format!("{:.6}, {:.6}, {:.6}", d.mu, d.theta, d.theta_f));
    row(&mut s, "lambda2, lambda_N", format!("{:.6}, {:.6}", d.lambda2, d.lambda_n));
    s += "theory design\n";
    row(&mut s, "alpha/epsilon (min)", format!("{:.6} ({:.6})", d.alpha_over_epsilon, d.alpha_over_epsilon_min));
    row(&mut s, "alpha, epsilon, beta, a1, a2", format!("{:.6}, {}, {}, {}, {}", d.alpha, d.epsilon, d.beta, d.a1, d.a2));
    row(&mut s, "nu, gamma, rho", format!("{:.6e}, {:.6e}, {:.6e}", d.nu, d.gamma, d.rho));
    row(&mut s, "T (largest meeting a1)", format!("{:.6e} s", d.period));
    row(&mut s, "s0, L, L0", format!("{:.6e}, {}, {}", d.scale0, d.levels, d.initial_levels));
    row(&mut s, "bits/message, bound", format!("{}, {:.6e} bit/s", d.bits_per_message, d.bandwidth_bound_bps));
    row(
        &mut s,
        "Theorem 3 B0 (symbol, message)",
        format!("{:.6e}, {:.6e} bit/s (T0 {:.3e}, L0 {})", d.b0_bps, d.b0_message_bps, d.b0_period, d.b0_levels),
    );
    row(
        &mut s,
        "fit B0 ~ c1 gamma + c2",
        format!(
            "c1 {:.6e}, c2 {:.6e} on gamma in [{:.3e}, {:.3e}] (paper c1 {:.6e})",
            d.c1, d.c2, d.fit_gamma_range[0], d.fit_gamma_range[1], d.c1_paper
        ),
    );
    row(&mut s, "rate-distortion gamma log2 e", format!("{:.6e} bit/s", d.rate_distortion_bound_bps));
    s += "the scenario's own parameters\n";
    if d.conditions.is_empty() {
        s += "  auto: `qnash tune` chooses them (`qnash sim` and `qnash run` tune first)\n";
    }
    for c in &d.conditions {
        s += &format!("  [{}] {:<14} {}\n", if c.holds { "holds" } else { "FAILS" }, c.name, c.detail);
    }
    s
}

/// `qnash sweep`: writes sweep.csv and Fig. 5 and returns the points.
pub fn run_sweep(scenario: Option<&Path>, cfg: &SweepConfig, out: Option<PathBuf>, progress: bool) -> Result<Vec<SweepPoint>, AppError> {
    if cfg.gammas.is_empty() || cfg.gammas.iter().any(|g| !(g.is_finite() && *g > 0.0)) {
        return Err(AppError::Usage("--gamma needs a list of positive numbers".into()));
    }
    if cfg.periods.iter().any(|t| !(t.is_finite() && *t > 0.0)) || cfg.periods.is_empty() || cfg.max_levels < 1 {
        return Err(AppError::Usage("--periods needs positive numbers and --max-levels >= 1".into()));
    }
    let setup = load(scenario, &cfg.overrides, DesignChoice::Scenario, &cfg.design)?;
    let out = out.unwrap_or_else(|| default_out(&setup.scenario).join("sweep"));
    std::fs::create_dir_all(&out).map_err(io_err(&out))?;
    let pts = sweep::sweep(&setup, cfg, progress)?;
    sweep::write_csv(&out.join("sweep.csv"), &pts)?;
    figures::fig5(&out, &pts)?;
    println!("{:>8} {:>7} {:>4} {:>12} {:>12} {:>12} {:>10} {:>6}", "gamma", "T", "L", "B [bit/s]", "B0 msg", "R-D", "rate", "tried");
    for p in &pts {
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.4}"));
        println!(
            "{:>8.4} {:>7} {:>4} {:>12} {:>12.4} {:>12.4} {:>10} {:>6}",
            p.gamma,
            f(p.period),
            p.levels.map_or("-".into(), |l| l.to_string()),
            f(p.measured_bps),
            p.b0_message_bps,
            p.rate_distortion_bps,
            f(p.fitted_rate),
            p.runs_tried
        );
    }
    println!("wrote {}", out.display());
    Ok(pts)
}

/// `qnash sweep --capacity … --delay …`: channel.csv, channel.json and channel.png/svg.
pub fn run_channel_sweep(
    scenario: Option<&Path>,
    cfg: &sweep::channel::ChannelSweepConfig,
    out: Option<PathBuf>,
) -> Result<sweep::channel::ChannelSweep, AppError> {
    let positive = |v: &[f64]| !v.is_empty() && v.iter().all(|x| x.is_finite() && *x > 0.0);
    if !positive(&cfg.capacities) || cfg.delays.is_empty() || cfg.delays.iter().any(|d| !(d.is_finite() && *d >= 0.0)) {
        return Err(AppError::Usage("--capacity needs positive multiples of the bound, --delay seconds of 0 or more".into()));
    }
    let setup = load(scenario, &cfg.overrides, DesignChoice::Scenario, &cfg.design)?;
    let out = out.unwrap_or_else(|| default_out(&setup.scenario).join("sweep"));
    std::fs::create_dir_all(&out).map_err(io_err(&out))?;
    let sw = sweep::channel::sweep(&setup, cfg)?;
    sweep::write_csv(&out.join("channel.csv"), &sw.points)?;
    write_json(&out.join("channel.json"), &sw)?;
    figures::fig_channel(&out, &sw)?;
    println!("bound {:.2} bit/s, B0 {:.2} bit/s; converged: final error <= {:e}", sw.bound_bps, sw.b0_message_bps, sw.tolerance);
    println!(
        "{:>9} {:>11} {:>8} {:>11} {:>8} {:>6} {:>6} {:>9}",
        "cap/bound", "cap bit/s", "delay s", "error", "rate", "util", "sat", "late"
    );
    for p in &sw.points {
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.3}"));
        let e = p.final_error.map_or_else(|| "refused".into(), |e| format!("{e:.2e}"));
        let (sat, late) = (p.saturated_links.map_or("-".into(), |v| v.to_string()), p.frames_late.map_or("-".into(), |v| v.to_string()));
        println!(
            "{:>9.3} {:>11.1} {:>8} {:>11} {:>8} {:>6} {:>6} {:>9}",
            p.capacity_over_bound,
            p.capacity_bps,
            p.delay_s,
            e,
            f(p.convergence_rate),
            f(p.max_utilisation),
            sat,
            late
        );
    }
    for (d, l) in &sw.least {
        match l {
            Some((bps, r)) => println!("delay {d} s: converges from {bps:.1} bit/s ({r:.3} x the bound)"),
            None => println!("delay {d} s: no capacity of the grid converged"),
        }
    }
    println!("wrote {}", out.display());
    Ok(sw)
}

/// `qnash tune`: writes tuned.toml, pareto.csv, bits.png/svg and tune.json and returns the report.
pub fn tune(scenario: Option<&Path>, overrides: &[String], out: Option<PathBuf>, o: &TuneOptions) -> Result<TuneReport, AppError> {
    let setup = Setup::new(Scenario::load(scenario, overrides)?)?;
    let out = out.unwrap_or_else(|| default_out(&setup.scenario).join("tune"));
    let n = setup.scenario.game().dim();
    if o.progress {
        eprintln!("tune {}: target {:e}, budget {} runs on {} threads", setup.scenario.name, o.target, o.budget, o.threads);
    }
    let t = tune::tune(&setup, o)?;
    let cmp = outputs::compare(&setup, &t)?;
    let rows = outputs::pareto(&t, &cmp, n);
    let report = outputs::report(&setup, &t, rows, o.threads, o.budget, o.seed);
    outputs::write(&out, &report, &t, &cmp, n)?;
    println!("{}", report.human());
    println!("wrote {}", out.display());
    Ok(report)
}
