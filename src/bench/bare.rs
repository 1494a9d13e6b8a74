//! `qnash bench bare`: a campaign of bare scenario files (only `[game]` and `[graph]`), each run by
//! `qnash sim` as a user would run it, so tuned first. Each should converge to the tune-first
//! target or say why; the row says which, and how long it took against the tuner's time limit. The games are drawn from a seed: Cournot
//! markets, energy games of the paper's shape, and diagonally dominant quadratic games.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use serde::Serialize;

use crate::app::AppError;
use crate::bench::long::io;
use crate::core::rng::SplitMix64;
use crate::scenario::games::BUILT_IN;
use crate::scenario::Scenario;
use crate::tune::{TuneOptions, SECONDS_VAR};

/// The graph kinds a bare file can name without edges.
pub const GRAPHS: [&str; 4] = ["ring", "path", "star", "random"];

/// How long a run may take with no tuner time limit (`--time-limit 0`) before it is stuck.
const UNLIMITED_CAP: Duration = Duration::from_secs(3600);

/// What became of one bare file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Outcome {
    /// `qnash sim` exited 0 with error/error(0) at most the target.
    Converged,
    /// It stopped with the tuner's account: the best accuracy, the rate, what the target needs.
    Explained,
    /// Anything else: a run that ended above the target, or an error without that account.
    Failed,
}

/// One bare file's run.
#[derive(Debug, Clone, Serialize)]
pub struct BareRow {
    pub kind: String,
    pub graph: String,
    pub players: usize,
    /// All actions, n.
    pub n: usize,
    pub outcome: Outcome,
    /// Wall seconds of the whole `qnash sim`, tuning included.
    pub seconds: f64,
    /// `seconds` over the tuner's time limit: past 1 the tuner's checks and the final run
    /// outlasted it.
    pub over_limit: f64,
    /// error/error(0) at the end, for a run that finished.
    pub relative_error: Option<f64>,
    /// Payload bits per edge to error/error(0) 1e-6, for a run that got there.
    pub bits_to_target: Option<u64>,
    /// The explanation, or the error, as `qnash sim` printed it (its last line).
    pub message: String,
}

/// The campaign: every kind x graph x size, `time_limit` seconds for each tuner. bare.json is
/// written after every row, so an interrupted campaign keeps what it measured.
pub fn campaign(
    kinds: &[String],
    graphs: &[String],
    players: &[usize],
    time_limit: f64,
    seed: u64,
    dir: &Path,
) -> Result<Vec<BareRow>, AppError> {
    // Every name checked before the first run: a typo in the last kind must not wait for hours.
    if let Some(k) = kinds.iter().find(|k| !BUILT_IN.contains(&k.as_str())) {
        return Err(AppError::Usage(format!("--kinds: unknown game kind \"{k}\" ({})", BUILT_IN.join(", "))));
    }
    if let Some(g) = graphs.iter().find(|g| !GRAPHS.contains(&g.as_str())) {
        return Err(AppError::Usage(format!("--graphs: unknown graph kind \"{g}\" ({})", GRAPHS.join(", "))));
    }
    let exe = std::env::current_exe().map_err(io("locate the qnash binary".into()))?;
    let mut rows = Vec::new();
    for kind in kinds {
        for graph in graphs {
            for &n in players {
                let (file, text) = write_bare(dir, kind, graph, n, seed)?;
                let blank = BareRow::new(kind, graph, n);
                let row = match Scenario::from_str(&text, &file.display().to_string(), &[]) {
                    Ok(sc) => BareRow { n: sc.game().dim(), ..run_one(&exe, &file, dir, time_limit, blank)? },
                    Err(e) => BareRow { message: format!("the generated file was refused: {e}"), ..blank },
                };
                eprintln!("{}", line(&row));
                rows.push(row);
                let json = serde_json::to_string_pretty(&rows).expect("rows serialise");
                std::fs::write(dir.join("bare.json"), json + "\n").map_err(crate::report::io_err(&dir.join("bare.json")))?;
            }
        }
    }
    Ok(rows)
}

impl BareRow {
    /// A row that has not run: failed until it says otherwise.
    fn new(kind: &str, graph: &str, players: usize) -> Self {
        Self {
            kind: kind.into(),
            graph: graph.into(),
            players,
            n: 0,
            outcome: Outcome::Failed,
            seconds: 0.0,
            over_limit: 0.0,
            relative_error: None,
            bits_to_target: None,
            message: String::new(),
        }
    }
}

/// One row as the campaign prints it.
pub fn line(r: &BareRow) -> String {
    let err = r.relative_error.map_or("-".into(), |e| format!("{e:.2e}"));
    let bits = r.bits_to_target.map_or("-".into(), |b| b.to_string());
    format!(
        "{:>9} {:>6} N={:<3} {:>10} {:>7.1} s ({:.2} of the limit)  error {err:>8}  bits {bits:>7}  {}",
        r.kind,
        r.graph,
        r.players,
        format!("{:?}", r.outcome).to_lowercase(),
        r.seconds,
        r.over_limit,
        if r.outcome == Outcome::Converged { "" } else { r.message.as_str() }
    )
}

fn run_one(exe: &Path, file: &Path, dir: &Path, time_limit: f64, row: BareRow) -> Result<BareRow, AppError> {
    let stem = file.file_stem().unwrap_or_default().to_string_lossy().into_owned();
    let out = dir.join("runs").join(&stem);
    // A summary left by an earlier campaign in the same folder must not be read as this run's.
    let _ = std::fs::remove_dir_all(&out);
    let log = dir.join("runs").join(format!("{stem}.stderr"));
    std::fs::create_dir_all(dir.join("runs")).map_err(io("create the runs folder".into()))?;
    let stderr = std::fs::File::create(&log).map_err(io("create the run's stderr file".into()))?;
    let started = Instant::now();
    let mut child = Command::new(exe)
        .arg("sim")
        .arg(file)
        .arg("--out")
        .arg(&out)
        .env(SECONDS_VAR, time_limit.to_string())
        .envs([("RUST_BACKTRACE", "0"), ("RUST_LIB_BACKTRACE", "0")])
        .stdout(Stdio::null())
        .stderr(stderr)
        .spawn()
        .map_err(io("run qnash sim".into()))?;
    // The tuner stops starting runs at the limit; its checks and the tuned run come after. A
    // run four times as long and five minutes more is stuck.
    let allowed = if time_limit > 0.0 { Duration::from_secs_f64(4.0 * time_limit + 300.0) } else { UNLIMITED_CAP };
    let status = loop {
        if let Some(status) = child.try_wait().map_err(io("wait for qnash sim".into()))? {
            break Some(status);
        }
        if started.elapsed() > allowed {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let seconds = started.elapsed().as_secs_f64();
    let over_limit = if time_limit > 0.0 { seconds / time_limit } else { 0.0 };
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    let summary = std::fs::read_to_string(out.join("summary.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
    let row = BareRow { seconds, over_limit, ..row };
    Ok(match status {
        None => BareRow { message: format!("did not end within {:.0} s, and was killed", allowed.as_secs_f64()), ..row },
        Some(status) => classify(status.success(), &text, summary.as_ref(), row),
    })
}

/// A finished run's outcome from its exit, its stderr and its summary.json.
fn classify(ok: bool, stderr: &str, summary: Option<&serde_json::Value>, row: BareRow) -> BareRow {
    let relative_error = summary.and_then(|s| Some(s["final_error"].as_f64()? / s["initial_error"].as_f64()?));
    let bits_to_target = summary.and_then(|s| s["bits_per_edge_to"]["1e-6"].as_u64());
    let account = stderr.lines().find(|l| l.contains("no candidate met")).map(str::trim);
    let last = stderr.lines().rev().find(|l| !l.trim().is_empty()).unwrap_or("").trim();
    let outcome = match (ok, account) {
        (true, _) if relative_error.is_some_and(|e| e <= TuneOptions::default().target) => Outcome::Converged,
        (false, Some(a)) if a.contains("the best reached") => Outcome::Explained,
        _ => Outcome::Failed,
    };
    BareRow { outcome, relative_error, bits_to_target, message: account.unwrap_or(last).to_string(), ..row }
}

/// Writes the bare file of `kind` on `graph` with `n` players, drawn from `seed`.
fn write_bare(dir: &Path, kind: &str, graph: &str, n: usize, seed: u64) -> Result<(PathBuf, String), AppError> {
    let name = format!("bare-{kind}-{graph}-{n}");
    let mut rng = SplitMix64::new(seed ^ (n as u64).wrapping_mul(0x9e37_79b9) ^ hash(kind) ^ hash(graph).rotate_left(17));
    let game = match kind {
        "cournot" => cournot(n, &mut rng),
        "energy" => energy(n, &mut rng),
        "quadratic" => quadratic(n, &mut rng),
        other => return Err(AppError::Usage(format!("--kinds: unknown game kind \"{other}\""))),
    };
    let graph_text = match graph {
        "random" => format!("kind = \"random\"\nseed = {}\np = {}\n", rng.next_u64() % 1_000_000, random_p(n)),
        g if GRAPHS.contains(&g) => format!("kind = \"{g}\"\n"),
        other => return Err(AppError::Usage(format!("--graphs: unknown graph kind \"{other}\""))),
    };
    let text = format!("name = \"{name}\"\n[game]\n{game}[graph]\n{graph_text}");
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, &text).map_err(crate::report::io_err(&file))?;
    Ok((file, text))
}

/// Edge probability of a random graph that is connected with high probability (a drawn graph
/// that is not is refused by the scenario, naming its components).
fn random_p(n: usize) -> f64 {
    (3.0 * (n as f64).ln() / n as f64).min(1.0)
}

fn hash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3))
}

fn uniform(rng: &mut SplitMix64, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * rng.next_f64()
}

fn list(v: impl IntoIterator<Item = f64>) -> String {
    let items: Vec<String> = v.into_iter().map(|x| format!("{x:.3}")).collect();
    format!("[{}]", items.join(", "))
}

fn cournot(n: usize, rng: &mut SplitMix64) -> String {
    let costs = list((0..n).map(|_| uniform(rng, 1.0, 3.0)));
    format!("kind = \"cournot\"\nplayers = {n}\nintercept = 20.0\nslope = {:.3}\nmarginal_cost = {costs}\n", uniform(rng, 0.3, 1.0))
}

/// The paper's energy game with N players of 2 actions each: a_i in (0.5, 1), rising b rows.
fn energy(n: usize, rng: &mut SplitMix64) -> String {
    let a = list((0..n).map(|_| uniform(rng, 0.5, 1.0)));
    let rows: Vec<String> = (0..n)
        .map(|_| {
            let b0 = uniform(rng, 8.0, 30.0);
            list([b0, b0 + uniform(rng, 0.5, 4.0)])
        })
        .collect();
    format!("kind = \"energy\"\na = {a}\nb = [{}]\nc = 0.001\nd = [10.0, 12.0]\n", rows.join(", "))
}

/// One action a player; H diagonally dominant (diagonal in (1, 3), each row's other entries
/// summing below 0.5 in magnitude), so (H+H^T)/2 is positive definite.
fn quadratic(n: usize, rng: &mut SplitMix64) -> String {
    let rows: Vec<String> =
        (0..n).map(|i| list((0..n).map(|j| if i == j { uniform(rng, 1.0, 3.0) } else { uniform(rng, -0.5, 0.5) / n as f64 }))).collect();
    let h = list((0..n).map(|_| uniform(rng, -5.0, 5.0)));
    format!("kind = \"quadratic\"\nblocks = {}\nH = [{}]\nh = {h}\n", list((0..n).map(|_| 1.0)).replace(".000", ""), rows.join(", "))
}
