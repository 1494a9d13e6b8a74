//! Scenario files: TOML in, a validated [`Scenario`] out. Every error names the file, the key and,
//! where one can be found, the line. `raw` holds the TOML shapes, `check` the checks section by
//! section, `faults` the fault schedule, `setup` what a run builds from a scenario.

pub mod auto;
pub mod channel;
mod check;
pub mod faults;
pub mod games;
mod init;
pub mod limits;
mod raw;
mod scan;
mod setup;

pub use auto::Tunable;
pub use channel::ChannelPlan;
pub use check::{apply_override, key_line};
pub use init::Init;
pub use setup::Setup;

use std::path::Path;
use std::sync::{Arc, OnceLock};

use serde::Deserialize;
use sha2::{Digest, Sha256};
use thiserror::Error;

use self::check::Ctx;
use self::faults::Fault;
use self::limits::Footprint;
use self::raw::RawScenario;
use crate::core::codec::theoretical_bits;
use crate::core::dynamics::default_substeps;
use crate::core::exact::Integrator;
use crate::core::game::{constants, Game};
use crate::core::graph::Graph;
use crate::core::quantizer::Schedule;
use crate::core::sampling::{tick_count, Sampling};

/// The paper scenario, embedded so `qnash sim` and `qnash run` work with no file at hand.
pub const PAPER_ENERGY: &str = include_str!("../../scenarios/paper-energy.toml");
/// What messages call the embedded scenario's source, in place of a path.
pub const EMBEDDED_NAME: &str = "scenarios/paper-energy.toml (embedded)";

/// Why a scenario was refused; every variant names where it came from.
#[derive(Debug, Error)]
pub enum ScenarioError {
    /// The file could not be read.
    #[error("{file}: cannot read: {source}")]
    Io {
        /// The path as given.
        file: String,
        /// What the read failed with.
        source: std::io::Error,
    },
    /// The text is too long, or not TOML of a scenario's shape (an unknown key, a wrong type).
    #[error("{file}: {msg}")]
    Parse {
        /// The path as given, or [`EMBEDDED_NAME`].
        file: String,
        /// The size limit, or the parser's message cut at [`limits::MAX_ERROR_CHARS`] characters.
        msg: String,
    },
    /// A value the checks refused, or a limit of the pre-parse scan.
    #[error("{file}: key `{key}`{}: {msg}", line.map(|l| format!(" (line {l})")).unwrap_or_default())]
    Invalid {
        /// The path as given, or [`EMBEDDED_NAME`].
        file: String,
        /// The key as the TOML names it, e.g. `quantizer.period` or `faults[2].at`.
        key: String,
        /// The key's line in the file as written, where one can be found.
        line: Option<usize>,
        /// What is wrong with it.
        msg: String,
    },
    /// A `--set` argument that could not be applied.
    #[error("--set {arg}: {msg}")]
    Override {
        /// The argument as given, `table.key=value`.
        arg: String,
        /// What is wrong with it.
        msg: String,
    },
}

/// `run.mode`: what neighbours exchange.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// The paper's scheme: differentially encoded, zoom-in scaled symbols of 2L+1 levels every T.
    Quantized,
    /// The unquantized baseline: x(kT) as raw f64 every T, 64 bits an element.
    SampledF64,
    /// Ideal communication: all estimates as one coupled ODE with x_hat = x, integrated with RK4;
    /// no messages, so `qnash sim` only.
    Continuous,
}

impl Mode {
    /// The name as `run.mode` writes it.
    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Quantized => "quantized",
            Mode::SampledF64 => "sampled-f64",
            Mode::Continuous => "continuous",
        }
    }
}

/// A validated scenario.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// `name`, or the file's stem without one; also the folder `results/<name>/`.
    pub name: String,
    /// `description`: free text, if the file has one.
    pub description: Option<String>,
    /// Where it came from, for messages.
    pub source: String,
    /// The effective TOML (after overrides); its digest identifies the run to every process.
    pub text: String,
    /// `[game]`: the game, shared with every player built from it.
    pub game: Arc<dyn Game>,
    /// `game.kind`: a built-in kind, or one a binary registered ([`games`]).
    pub game_kind: String,
    /// `[graph]`: who talks to whom, with the edge weights a_ij.
    pub graph: Graph,
    /// x^i(0) for each player.
    pub init: Init,
    /// `dynamics.alpha`: the gain of the consensus term on the neighbours' decoded estimates.
    pub alpha: f64,
    /// `dynamics.epsilon`: the gain of the gradient step on each player's own cost.
    pub epsilon: f64,
    /// `dynamics.integrator`: how players step between samples.
    pub integrator: Integrator,
    /// RK4 sub-steps per period (see [`Scenario::substeps`]).
    substeps: OnceLock<Option<usize>>,
    /// `quantizer.period`: the sampling period T, seconds.
    pub period: f64,
    /// `quantizer.levels`: L, so messages k >= 1 have 2L+1 levels a symbol.
    pub levels: u32,
    /// None means "auto" (computed from the initial states).
    pub initial_levels: Option<u32>,
    /// `quantizer.scale0`: s0, the zoom-in's scale at k = 0.
    pub scale0: f64,
    /// `quantizer.decay`: gamma, 1/s; the scale is s(k) = s0 e^{-gamma k T}.
    pub decay: f64,
    /// `run.duration`: simulated seconds.
    pub duration: f64,
    /// `run.mode`: what neighbours exchange.
    pub mode: Mode,
    /// The `[[faults]]` schedule, sorted by tick; executed by `qnash run`, ignored by `qnash sim`.
    pub faults: Vec<Fault>,
    /// Every random seed the scenario uses (graph draw, garbage faults), for the logs and summary.
    pub seeds: Vec<(String, u64)>,
    /// `[channel]`: what every directed edge can carry (None: frames arrive at their own tick).
    pub channel: Option<ChannelPlan>,
    /// Keys the file left to `qnash tune` (absent or "auto"), in [`Tunable::ALL`] order; their
    /// fields hold placeholders (see [`auto`]).
    pub auto: Vec<Tunable>,
}

/// The run's memory estimate against [`limits::MAX_MEMORY`], charged to the key that drives
/// its largest part.
fn check_memory(footprint: Footprint, graph: &Graph, n: usize, ticks: u64, held: u64, every: u64, cx: &Ctx) -> Result<(), ScenarioError> {
    let m = limits::memory(footprint, graph.players(), (0..graph.players()).map(|i| graph.degree(i)), n, ticks, held, every);
    if m.total() <= limits::MAX_MEMORY {
        return Ok(());
    }
    // The key that drives the largest part: the run's length, the graph's degrees (the copies
    // each player keeps), or the game (its size, and its players' processes).
    let parts = [(m.telemetry, "run.duration"), (m.copies, "graph"), (m.game.max(m.base), "game")];
    let key = parts.iter().max_by_key(|p| p.0).map_or("game", |p| p.1);
    let (run, processes) = match footprint {
        Footprint::Sim => ("the run", "the process itself".to_string()),
        Footprint::Local => ("qnash run on this machine", format!("{} processes", graph.players() + 1)),
        Footprint::Coordinator => ("the coordinator", "its process".to_string()),
    };
    let hint = if footprint == Footprint::Local {
        "; qnash sim holds it in one process, and across hosts each host holds its own players"
    } else {
        ""
    };
    let msg = format!(
        "{run} would need about {} ({} of telemetry for {ticks} ticks, {} of games and initial estimates, {} of estimates, {} for {processes}), more than the limit of {}{hint}",
        limits::gib(m.total()),
        limits::gib(m.telemetry),
        limits::gib(m.game),
        limits::gib(m.copies),
        limits::gib(m.base),
        limits::gib(limits::MAX_MEMORY)
    );
    Err(cx.err(key, msg))
}

/// The most players whose Laplacian spectrum (lambda_2 for the theory's design, the tuner's
/// lambda_N) is computed: a dense eigen-decomposition, O(N^3), about 10 s at 2,000 here.
pub const SPECTRUM_LIMIT: usize = 2000;

impl Scenario {
    /// (lambda_2, lambda_N) of the graph's Laplacian, for the theory's design and the tuner;
    /// refused beyond [`SPECTRUM_LIMIT`] players, naming why, instead of computing for hours.
    pub fn spectrum(&self) -> Result<(f64, f64), ScenarioError> {
        let players = self.graph.players();
        if players > SPECTRUM_LIMIT {
            let msg = format!(
                "the theory's design and the tuner need lambda_2 of the graph's Laplacian, a dense eigen-decomposition (O(N^3)); {players} players is more than the {SPECTRUM_LIMIT} it is computed for: give dynamics, quantizer and run keys in the file"
            );
            return Err(Ctx { file: &self.source, text: &self.text }.err("graph", msg));
        }
        Ok(self.graph.lambda2_lambda_n())
    }

    /// The memory check of [`Scenario::load`] for where a run puts its processes, its players
    /// sending their states every `every` ticks: at load, one process holds every player;
    /// `qnash run` and `qnash coordinator` check their own.
    pub fn check_memory(&self, footprint: Footprint, every: u64) -> Result<(), ScenarioError> {
        let held = self.game.held_values() as u64 + self.init.held_values() as u64;
        let cx = Ctx { file: &self.source, text: &self.text };
        check_memory(footprint, &self.graph, self.game.dim(), self.ticks(), held, every, &cx)
    }
}

/// Beyond this many players the sub-steps take Gershgorin's bound on lambda_N rather than the
/// Laplacian's spectrum, whose dense eigen-decomposition costs O(N^3) (seconds at 1,000).
const SPECTRUM_PLAYERS: usize = 200;

/// The flow's largest rate: continuous couples all players, so the bound covers consensus and
/// gradient together.
fn flow_rate(game: &dyn Game, graph: &Graph, center: &[f64], alpha: f64, epsilon: f64) -> f64 {
    let k = constants(game, center, 1.0);
    let lambda_n = if graph.players() <= SPECTRUM_PLAYERS { graph.lambda2_lambda_n().1 } else { graph.lambda_n_bound() };
    alpha * lambda_n + epsilon * k.theta_f
}

/// A scenario without `name` is called after its file.
fn default_name(file: &str) -> String {
    Path::new(file).file_stem().map_or_else(|| "scenario".into(), |s| s.to_string_lossy().into_owned())
}

impl Scenario {
    /// Loads a file, or the embedded paper scenario when `path` is None.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self, ScenarioError> {
        match path {
            None => Self::from_str(PAPER_ENERGY, EMBEDDED_NAME, overrides),
            Some(p) => {
                let file = p.display().to_string();
                let text = std::fs::read_to_string(p).map_err(|source| ScenarioError::Io { file: file.clone(), source })?;
                Self::from_str(&text, &file, overrides)
            }
        }
    }

    /// Parses and validates `text`, which messages call `file`, after applying the `--set`
    /// `overrides` (each `table.key=value`).
    pub fn from_str(text: &str, file: &str, overrides: &[String]) -> Result<Self, ScenarioError> {
        Self::parse(text, file, overrides, None)
    }

    /// The text as [`Scenario::from_str`] loads it, with the RK4 sub-steps another process
    /// resolved from it (a player's Welcome): the estimate of the flow's rate is not made again.
    pub fn with_substeps(text: &str, file: &str, substeps: usize) -> Result<Self, ScenarioError> {
        if substeps == 0 || substeps > limits::MAX_SUBSTEPS {
            return Err(ScenarioError::Parse {
                file: file.into(),
                msg: format!("{substeps} sub-steps given: 1 to {}", limits::MAX_SUBSTEPS),
            });
        }
        Self::parse(text, file, &[], Some(substeps))
    }

    fn parse(text: &str, file: &str, overrides: &[String], known_substeps: Option<usize>) -> Result<Self, ScenarioError> {
        let too_long = |len: usize| ScenarioError::Parse {
            file: file.into(),
            msg: format!("{len} bytes of scenario text is more than the limit of {} bytes", limits::MAX_SCENARIO_BYTES),
        };
        if text.len() > limits::MAX_SCENARIO_BYTES {
            return Err(too_long(text.len()));
        }
        bounded(text, file, true)?;
        // The parser quotes the offending line, which may be megabytes long.
        let parse_err = |e: toml::de::Error, note: &str| ScenarioError::Parse { file: file.into(), msg: shortened(format!("{note}{e}")) };
        let (effective, note) = if overrides.is_empty() {
            (text.to_string(), "")
        } else {
            let mut table: toml::Table = toml::from_str(text).map_err(|e| parse_err(e, ""))?;
            for o in overrides {
                apply_override(&mut table, o)?;
            }
            (toml::to_string(&table).expect("a table always serialises"), "after --set overrides: ")
        };
        if effective.len() > limits::MAX_SCENARIO_BYTES {
            return Err(too_long(effective.len()));
        }
        if !overrides.is_empty() {
            bounded(&effective, file, false)?;
        }
        let raw: RawScenario = toml::from_str(&effective).map_err(|e| parse_err(e, note))?;
        // Line numbers refer to the file as the user wrote it.
        Self::validate(raw, &Ctx { file, text }, effective, known_substeps)
    }

    fn validate(raw: RawScenario, cx: &Ctx, text: String, known_substeps: Option<usize>) -> Result<Self, ScenarioError> {
        // First: a bad name is refused before the game's checks, which can take a while.
        check::name(raw.name.as_deref().unwrap_or(&default_name(cx.file)), raw.name.is_none(), cx)?;
        let (game, game_kind) = raw::build_game(raw.game, &text, cx)?;
        let (big_n, n) = (game.players(), game.dim());
        let graph = raw::build_graph(&raw.graph, big_n).map_err(|e| cx.err(raw::graph_key(&raw.graph), e.to_string()))?;
        let init = check::init(raw.init, big_n, n, cx)?;
        let mut auto = Vec::new();
        let (alpha, epsilon, substeps) = check::dynamics(&raw.dynamics, cx, &mut auto)?;
        let integrator = check::integrator(&raw.dynamics, game.as_ref(), cx)?;
        let q = check::quantizer(&raw.quantizer, cx, &mut auto)?;
        let duration = check::duration(raw.run.duration.as_ref(), q.period, cx, &mut auto)?;
        auto.sort();
        let ticks = tick_count(duration, q.period);
        let held = game.held_values() as u64 + init.held_values() as u64;
        check_memory(Footprint::Sim, &graph, n, ticks, held, 1, cx)?;
        if q.initial_levels.is_none() && !auto.contains(&Tunable::Scale0) {
            check::auto_initial_levels(&init, q.scale0, cx)?;
        }
        // The default sub-steps need the graph's spectrum, O(N^3): an exact run resolves them
        // only if the step check asks.
        let resolved = OnceLock::new();
        if let Some(s) = substeps.or(known_substeps) {
            resolved.set(Some(s)).expect("a new cell is empty");
        } else if integrator == Integrator::Rk4 || raw.run.mode == Mode::Continuous {
            resolved
                .set(Some(check::substeps(q.period, flow_rate(game.as_ref(), &graph, &init.row(0), alpha, epsilon), cx)?))
                .expect("a new cell is empty");
        }
        let faults = faults::validate(raw.faults, &graph, q.period, ticks).map_err(|(key, msg)| cx.err(&key, msg))?;
        let mut seeds: Vec<(String, u64)> =
            raw.graph.seed.filter(|_| raw.graph.kind.as_deref() == Some("random")).map(|s| ("graph".to_string(), s)).into_iter().collect();
        for (i, f) in faults.iter().enumerate() {
            if let Fault::Garbage { seed, .. } = f {
                seeds.push((format!("faults[{i}] garbage"), *seed));
            }
        }
        let channel = match raw.channel {
            None => None,
            Some(c) => {
                let l0 = q.initial_levels.unwrap_or_else(|| Schedule::auto_initial_levels(q.scale0, init.max_abs()));
                let carried = channel::Carried {
                    graph: &graph,
                    mode: raw.run.mode,
                    frames: channel::frame_bytes(raw.run.mode, n, q.levels, l0),
                    period: q.period,
                    duration,
                    faults: !faults.is_empty(),
                };
                let plan = channel::validate(c, &carried, cx)?;
                let jitter = plan.default.jitter > 0.0 || plan.overrides.iter().any(|o| o.1.jitter > 0.0);
                if jitter {
                    tracing::info!(seed = plan.seed, "channel jitter seed");
                    seeds.push(("channel jitter".to_string(), plan.seed));
                }
                Some(plan)
            }
        };
        let name = raw.name.unwrap_or_else(|| default_name(cx.file));
        Ok(Self {
            name,
            description: raw.description,
            source: cx.file.to_string(),
            text,
            game,
            game_kind,
            graph,
            init,
            alpha,
            epsilon,
            integrator,
            substeps: resolved,
            period: q.period,
            levels: q.levels,
            initial_levels: q.initial_levels,
            scale0: q.scale0,
            decay: q.decay,
            duration,
            mode: raw.run.mode,
            faults,
            seeds,
            channel,
            auto,
        })
    }

    /// RK4 sub-steps per period: `dynamics.substeps`, else [`default_substeps`] from the flow's
    /// largest rate. Resolved at load for RK4 and continuous runs, which are refused beyond
    /// [`limits::MAX_SUBSTEPS`]; an exact run needs them only for its step check and a
    /// continuous baseline, resolves them when asked, and gets None where its gains need more
    /// than the limit (its exact step does not care).
    pub fn substeps(&self) -> Option<usize> {
        *self.substeps.get_or_init(|| {
            let rate = flow_rate(self.game(), &self.graph, &self.init.row(0), self.alpha, self.epsilon);
            let s = self.period * rate / 0.05;
            (s.is_finite() && s <= limits::MAX_SUBSTEPS as f64).then(|| default_substeps(self.period, rate))
        })
    }

    /// Every tunable key was given: the scenario can run as it is.
    pub fn is_complete(&self) -> bool {
        self.auto.is_empty()
    }

    /// Ticks in the run: messages k = 0..ticks-1, then the final state at ticks * T.
    pub fn ticks(&self) -> u64 {
        tick_count(self.duration, self.period)
    }

    /// When ticks happen and the bandwidth bound, for a run in `mode`.
    pub fn sampling(&self, mode: Mode) -> Sampling {
        let n = self.game.dim();
        let message_bits = match mode {
            Mode::Quantized => theoretical_bits(n, self.levels),
            Mode::SampledF64 => 64.0 * n as f64,
            Mode::Continuous => 0.0,
        };
        Sampling { period: self.period, ticks: self.ticks(), message_bits }
    }

    /// L0, resolving "auto".
    pub fn resolved_initial_levels(&self) -> u32 {
        self.initial_levels.unwrap_or_else(|| Schedule::auto_initial_levels(self.scale0, self.init.max_abs()))
    }

    /// The zoom-in schedule every encoder and decoder uses: s0, gamma, T, L and the resolved L0.
    pub fn schedule(&self) -> Schedule {
        Schedule {
            scale0: self.scale0,
            decay: self.decay,
            period: self.period,
            levels: self.levels,
            initial_levels: self.resolved_initial_levels(),
        }
    }

    /// SHA-256 of the effective TOML, hex; every process of a run must agree on it.
    pub fn digest(&self) -> String {
        Sha256::digest(self.text.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
    }

    /// The game, borrowed from its shared handle.
    pub fn game(&self) -> &dyn Game {
        self.game.as_ref()
    }
}

/// The pre-parse scan's limits (see `scan.rs`); `lines` when the text is the file as written.
fn bounded(text: &str, file: &str, lines: bool) -> Result<(), ScenarioError> {
    scan::scan(text).map_err(|t| {
        let msg = if lines { t.msg } else { format!("after --set overrides: {}", t.msg) };
        ScenarioError::Invalid { file: file.into(), key: t.key, line: lines.then_some(t.line), msg }
    })
}

/// At most [`limits::MAX_ERROR_CHARS`] characters of a message, marked where it was cut.
fn shortened(msg: String) -> String {
    match msg.char_indices().nth(limits::MAX_ERROR_CHARS) {
        Some((cut, _)) => format!("{}... ({} more bytes)", &msg[..cut], msg.len() - cut),
        None => msg,
    }
}
