//! Scenario files: TOML in, a validated [`Scenario`] out. Every error names the file, the key and,
//! where one can be found, the line.

use std::path::Path;
use std::sync::Arc;

use serde::Deserialize;
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::core::dynamics::default_substeps;
use crate::core::game::{constants, AffineGame, Game, GameError};
use crate::core::graph::{Graph, GraphError};

/// The paper scenario, embedded so `qnash sim` and `qnash run` work with no file at hand.
pub const PAPER_ENERGY: &str = include_str!("../scenarios/paper-energy.toml");
pub const EMBEDDED_NAME: &str = "scenarios/paper-energy.toml (embedded)";

#[derive(Debug, Error)]
pub enum ScenarioError {
    #[error("{file}: cannot read: {source}")]
    Io { file: String, source: std::io::Error },
    #[error("{file}: {msg}")]
    Parse { file: String, msg: String },
    #[error("{file}: key `{key}`{}: {msg}", line.map(|l| format!(" (line {l})")).unwrap_or_default())]
    Invalid { file: String, key: String, line: Option<usize>, msg: String },
    #[error("--set {arg}: {msg}")]
    Override { arg: String, msg: String },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    Quantized,
    SampledF64,
    Continuous,
}

impl Mode {
    pub fn as_str(&self) -> &'static str {
        match self {
            Mode::Quantized => "quantized",
            Mode::SampledF64 => "sampled-f64",
            Mode::Continuous => "continuous",
        }
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    name: String,
    #[serde(default)]
    description: Option<String>,
    game: RawGame,
    graph: RawGraph,
    init: RawInit,
    dynamics: RawDynamics,
    quantizer: RawQuantizer,
    run: RawRun,
    #[serde(default)]
    faults: Vec<crate::faults::RawFault>,
}

#[derive(Debug, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
enum RawGame {
    #[serde(rename = "energy")]
    Energy(RawEnergy),
    #[serde(rename = "quadratic")]
    Quadratic(RawQuadratic),
    #[serde(rename = "cournot")]
    Cournot(RawCournot),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEnergy {
    a: Vec<f64>,
    b: Vec<Vec<f64>>,
    c: f64,
    d: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawQuadratic {
    blocks: Vec<usize>,
    #[serde(rename = "H")]
    h_mat: Vec<Vec<f64>>,
    h: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCournot {
    players: usize,
    intercept: f64,
    slope: f64,
    marginal_cost: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGraph {
    kind: Option<String>,
    edges: Option<Vec<[usize; 2]>>,
    weights: Option<Vec<f64>>,
    seed: Option<u64>,
    p: Option<f64>,
    rows: Option<usize>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawInit {
    estimates: Option<Vec<Vec<f64>>>,
    actions: Option<Vec<f64>>,
    offset_step: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawDynamics {
    alpha: f64,
    epsilon: f64,
    substeps: Option<usize>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum LevelsSpec {
    Fixed(i64),
    Word(String),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawQuantizer {
    period: f64,
    levels: i64,
    #[serde(default)]
    initial_levels: Option<LevelsSpec>,
    scale0: f64,
    decay: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRun {
    duration: f64,
    #[serde(default = "default_mode")]
    mode: Mode,
}

fn default_mode() -> Mode {
    Mode::Quantized
}

/// A validated scenario.
#[derive(Debug, Clone)]
pub struct Scenario {
    pub name: String,
    pub description: Option<String>,
    /// Where it came from, for messages.
    pub source: String,
    /// The effective TOML (after overrides); its digest identifies the run to every process.
    pub text: String,
    pub game: Arc<AffineGame>,
    pub graph: Graph,
    /// x^i(0) for each player, N rows of n.
    pub init: Vec<Vec<f64>>,
    pub alpha: f64,
    pub epsilon: f64,
    /// RK4 sub-steps per period: `dynamics.substeps`, else [`default_substeps`] from the flow's
    /// largest rate, resolved once here.
    pub substeps: usize,
    pub period: f64,
    pub levels: u32,
    /// None means "auto" (computed from the initial states).
    pub initial_levels: Option<u32>,
    pub scale0: f64,
    pub decay: f64,
    pub duration: f64,
    pub mode: Mode,
    /// The `[[faults]]` schedule, sorted by tick; executed by `qnash run`, ignored by `qnash sim`.
    pub faults: Vec<crate::faults::Fault>,
    /// Every random seed the scenario uses (graph draw, garbage faults), for the logs and summary.
    pub seeds: Vec<(String, u64)>,
}

/// Messages k = 0..ticks-1, then the final state at ticks * T.
fn tick_count(duration: f64, period: f64) -> u64 {
    (duration / period).round().max(1.0) as u64
}

/// The line of `key` ("table.key") in a TOML text, by a scan of table headers and assignments.
pub fn key_line(text: &str, key: &str) -> Option<usize> {
    let (table, leaf) = key.rsplit_once('.').unwrap_or(("", key));
    let mut current = String::new();
    for (idx, line) in text.lines().enumerate() {
        let t = line.trim();
        if let Some(h) = t.strip_prefix('[') {
            current = h.trim_start_matches('[').split(']').next().unwrap_or("").trim().to_string();
            continue;
        }
        if current == table {
            if let Some((k, _)) = t.split_once('=') {
                if k.trim().trim_matches('"') == leaf {
                    return Some(idx + 1);
                }
            }
        }
    }
    None
}

struct Ctx<'a> {
    file: &'a str,
    text: &'a str,
}

impl Ctx<'_> {
    fn err(&self, key: &str, msg: impl Into<String>) -> ScenarioError {
        ScenarioError::Invalid { file: self.file.into(), key: key.into(), line: key_line(self.text, key), msg: msg.into() }
    }

    fn finite(&self, key: &str, v: f64) -> Result<f64, ScenarioError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be a finite number, got {v}")))
        }
    }

    fn positive(&self, key: &str, v: f64) -> Result<f64, ScenarioError> {
        if self.finite(key, v)? > 0.0 {
            Ok(v)
        } else {
            Err(self.err(key, format!("must be > 0, got {v}")))
        }
    }

    fn all_finite<'v>(&self, key: &str, vs: impl IntoIterator<Item = &'v f64>) -> Result<(), ScenarioError> {
        for v in vs {
            self.finite(key, *v)?;
        }
        Ok(())
    }
}

/// Applies one `table.key=value` override; the value is parsed as TOML, else taken as a string.
pub fn apply_override(table: &mut toml::Table, arg: &str) -> Result<(), ScenarioError> {
    let bad = |msg: &str| ScenarioError::Override { arg: arg.into(), msg: msg.into() };
    let (path, raw) = arg.split_once('=').ok_or_else(|| bad("expected key.path=value"))?;
    let value = match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").expect("parsed table has v"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = path.trim().split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(bad("empty key segment"));
    }
    let mut cur = table;
    for p in &parts[..parts.len() - 1] {
        let entry = cur.entry(p.to_string()).or_insert_with(|| toml::Value::Table(Default::default()));
        cur = entry.as_table_mut().ok_or_else(|| bad(&format!("`{p}` is not a table")))?;
    }
    cur.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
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

    pub fn from_str(text: &str, file: &str, overrides: &[String]) -> Result<Self, ScenarioError> {
        let parse_err = |e: toml::de::Error, note: &str| ScenarioError::Parse { file: file.into(), msg: format!("{note}{e}") };
        let (effective, note) = if overrides.is_empty() {
            (text.to_string(), "")
        } else {
            let mut table: toml::Table = toml::from_str(text).map_err(|e| parse_err(e, ""))?;
            for o in overrides {
                apply_override(&mut table, o)?;
            }
            (toml::to_string(&table).expect("a table always serialises"), "after --set overrides: ")
        };
        let raw: RawScenario = toml::from_str(&effective).map_err(|e| parse_err(e, note))?;
        // Line numbers refer to the file as the user wrote it.
        Self::validate(raw, &Ctx { file, text }, effective)
    }

    fn validate(raw: RawScenario, cx: &Ctx, text: String) -> Result<Self, ScenarioError> {
        let game = build_game(raw.game, cx)?;
        let big_n = game.players();
        let n = game.dim();
        let graph = build_graph(&raw.graph, big_n).map_err(|e| cx.err(graph_key(&raw.graph), e.to_string()))?;

        let init = match (raw.init.estimates, raw.init.actions) {
            (Some(_), Some(_)) => return Err(cx.err("init.actions", "give either init.estimates or init.actions, not both")),
            (None, None) => return Err(cx.err("init", "needs init.estimates (N rows of n) or init.actions (n values)")),
            (Some(rows), None) => {
                if raw.init.offset_step.is_some() {
                    return Err(cx.err("init.offset_step", "only applies with init.actions"));
                }
                if rows.len() != big_n {
                    return Err(cx.err("init.estimates", format!("needs N = {big_n} rows, got {}", rows.len())));
                }
                if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| r.len() != n) {
                    return Err(cx.err("init.estimates", format!("row {} has {} values, expected n = {n}", i + 1, r.len())));
                }
                rows
            }
            (None, Some(actions)) => {
                if actions.len() != n {
                    return Err(cx.err("init.actions", format!("needs n = {n} values, got {}", actions.len())));
                }
                let step = cx.finite("init.offset_step", raw.init.offset_step.unwrap_or(0.0))?;
                (0..big_n).map(|i| actions.iter().map(|a| a + step * i as f64).collect()).collect()
            }
        };
        for row in &init {
            cx.all_finite("init", row)?;
        }

        let d = &raw.dynamics;
        let alpha = cx.positive("dynamics.alpha", d.alpha)?;
        let epsilon = cx.positive("dynamics.epsilon", d.epsilon)?;
        if d.substeps == Some(0) {
            return Err(cx.err("dynamics.substeps", "must be >= 1"));
        }

        let q = &raw.quantizer;
        let period = cx.positive("quantizer.period", q.period)?;
        if q.levels < 1 || q.levels > 1 << 20 {
            return Err(cx.err("quantizer.levels", format!("L must be in 1..=1048576, got {}", q.levels)));
        }
        let initial_levels = match &q.initial_levels {
            None => None,
            Some(LevelsSpec::Word(w)) if w == "auto" => None,
            Some(LevelsSpec::Word(w)) => {
                return Err(cx.err("quantizer.initial_levels", format!("must be an integer >= 1 or \"auto\", got \"{w}\"")))
            }
            Some(LevelsSpec::Fixed(l)) if (1..=1 << 20).contains(l) => Some(*l as u32),
            Some(LevelsSpec::Fixed(l)) => return Err(cx.err("quantizer.initial_levels", format!("L0 must be in 1..=1048576, got {l}"))),
        };
        let scale0 = cx.positive("quantizer.scale0", q.scale0)?;
        let decay = cx.finite("quantizer.decay", q.decay)?;
        if decay < 0.0 {
            return Err(cx.err("quantizer.decay", format!("gamma must be >= 0, got {decay}")));
        }
        let duration = cx.positive("run.duration", raw.run.duration)?;
        if duration / period > 1e8 {
            return Err(cx.err("run.duration", format!("{} ticks of T = {period} is more than 1e8", duration / period)));
        }
        let ticks = tick_count(duration, period);
        // Continuous couples all players, so the bound covers consensus and gradient together.
        let substeps = d.substeps.unwrap_or_else(|| {
            let k = constants(&game, &init[0], 1.0);
            let (_, lambda_n) = graph.lambda2_lambda_n();
            default_substeps(period, alpha * lambda_n + epsilon * k.theta_f)
        });
        let faults = crate::faults::validate(raw.faults, &graph, period, ticks).map_err(|(key, msg)| cx.err(&key, msg))?;
        let mut seeds: Vec<(String, u64)> =
            raw.graph.seed.filter(|_| raw.graph.kind.as_deref() == Some("random")).map(|s| ("graph".to_string(), s)).into_iter().collect();
        for (i, f) in faults.iter().enumerate().filter(|(_, f)| f.kind == crate::faults::FaultKind::Garbage) {
            seeds.push((format!("faults[{i}] garbage"), f.seed));
        }
        Ok(Self {
            name: raw.name,
            description: raw.description,
            source: cx.file.to_string(),
            text,
            game: Arc::new(game),
            graph,
            init,
            alpha,
            epsilon,
            substeps,
            period,
            levels: q.levels as u32,
            initial_levels,
            scale0,
            decay,
            duration,
            mode: raw.run.mode,
            faults,
            seeds,
        })
    }

    /// Ticks in the run: messages k = 0..ticks-1, then the final state at ticks * T.
    pub fn ticks(&self) -> u64 {
        tick_count(self.duration, self.period)
    }

    /// L0, resolving "auto".
    pub fn resolved_initial_levels(&self) -> u32 {
        self.initial_levels.unwrap_or_else(|| crate::core::quantizer::Schedule::auto_initial_levels(self.scale0, &self.init))
    }

    pub fn schedule(&self) -> crate::core::quantizer::Schedule {
        crate::core::quantizer::Schedule {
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

    pub fn game(&self) -> &dyn Game {
        self.game.as_ref()
    }
}

fn graph_key(g: &RawGraph) -> &'static str {
    if g.edges.is_some() {
        "graph.edges"
    } else {
        "graph.kind"
    }
}

fn build_graph(g: &RawGraph, big_n: usize) -> Result<Graph, GraphError> {
    if let Some(edges) = &g.edges {
        if g.kind.is_some() {
            return Err(GraphError::Spec("give either graph.kind or graph.edges, not both".into()));
        }
        let mut zero = Vec::with_capacity(edges.len());
        for &[i, j] in edges {
            if i == 0 || j == 0 {
                return Err(GraphError::Spec(format!("edge [{i}, {j}]: player ids start at 1")));
            }
            zero.push((i - 1, j - 1));
        }
        return Graph::from_edges(big_n, &zero, g.weights.as_deref());
    }
    if g.weights.is_some() {
        return Err(GraphError::Spec("graph.weights needs graph.edges".into()));
    }
    let kind = g.kind.as_deref().ok_or_else(|| GraphError::Spec("needs graph.kind or graph.edges".into()))?;
    if kind != "random" && (g.seed.is_some() || g.p.is_some()) {
        return Err(GraphError::Spec(format!("graph.seed and graph.p apply only to kind = \"random\", not \"{kind}\"")));
    }
    if kind != "grid" && g.rows.is_some() {
        return Err(GraphError::Spec("graph.rows applies only to kind = \"grid\"".into()));
    }
    match kind {
        "ring" => Graph::ring(big_n),
        "path" => Graph::path(big_n),
        "star" => Graph::star(big_n),
        "complete" => Graph::complete(big_n),
        "grid" => Graph::grid(big_n, g.rows),
        "random" => {
            let seed = g.seed.ok_or_else(|| GraphError::Spec("kind = \"random\" needs graph.seed".into()))?;
            let p = g.p.ok_or_else(|| GraphError::Spec("kind = \"random\" needs graph.p".into()))?;
            tracing::info!(seed, p, "random graph seed");
            Graph::random(big_n, p, seed)
        }
        other => Err(GraphError::Spec(format!("unknown graph.kind \"{other}\" (ring, path, star, complete, grid, random)"))),
    }
}

fn build_game(g: RawGame, cx: &Ctx) -> Result<AffineGame, ScenarioError> {
    let map = |e: GameError| match e {
        GameError::Shape { key, msg } => cx.err(&key, msg),
        e @ GameError::NotStronglyMonotone { .. } => cx.err("game", e.to_string()),
    };
    match g {
        RawGame::Energy(e) => {
            cx.all_finite("game.a", &e.a)?;
            cx.all_finite("game.b", e.b.iter().flatten())?;
            cx.finite("game.c", e.c)?;
            cx.all_finite("game.d", &e.d)?;
            AffineGame::energy(e.a, e.b, e.c, e.d).map_err(map)
        }
        RawGame::Quadratic(q) => {
            cx.all_finite("game.H", q.h_mat.iter().flatten())?;
            cx.all_finite("game.h", &q.h)?;
            AffineGame::quadratic(q.blocks, q.h_mat, q.h).map_err(map)
        }
        RawGame::Cournot(c) => {
            cx.finite("game.intercept", c.intercept)?;
            cx.finite("game.slope", c.slope)?;
            cx.all_finite("game.marginal_cost", &c.marginal_cost)?;
            AffineGame::cournot(c.players, c.intercept, c.slope, c.marginal_cost).map_err(map)
        }
    }
}
