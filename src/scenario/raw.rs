//! The raw TOML shapes of a scenario file, and building the game and graph from them.

use serde::Deserialize;

use super::auto::Param;
use super::check::Ctx;
use super::limits::{MAX_DIM, MAX_ESTIMATED_DIM, MAX_PLAYERS};
use super::{Mode, ScenarioError};
use std::sync::Arc;

use crate::core::game::{AffineGame, Game, GameError};
use crate::core::graph::{Graph, GraphError};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawScenario {
    /// Defaults to the file's stem.
    #[serde(default)]
    pub(super) name: Option<String>,
    #[serde(default)]
    pub(super) description: Option<String>,
    pub(super) game: RawGame,
    pub(super) graph: RawGraph,
    // Only the game and the graph are required: the rest defaults (init to zeros) or is auto.
    #[serde(default)]
    pub(super) init: RawInit,
    #[serde(default)]
    pub(super) dynamics: RawDynamics,
    #[serde(default)]
    pub(super) quantizer: RawQuantizer,
    #[serde(default)]
    pub(super) run: RawRun,
    #[serde(default)]
    pub(super) faults: Vec<super::faults::RawFault>,
    #[serde(default)]
    pub(super) channel: Option<super::channel::RawChannel>,
}

#[derive(Debug, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub(super) enum RawGame {
    #[serde(rename = "energy")]
    Energy(RawEnergy),
    #[serde(rename = "quadratic")]
    Quadratic(RawQuadratic),
    #[serde(rename = "cournot")]
    Cournot(RawCournot),
    /// A kind of one's own ([`super::games`]): its parameters are the rest of `[game]`.
    #[serde(other)]
    Registered,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawEnergy {
    pub(super) a: Vec<f64>,
    pub(super) b: Vec<Vec<f64>>,
    pub(super) c: f64,
    pub(super) d: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawQuadratic {
    pub(super) blocks: Vec<usize>,
    #[serde(rename = "H")]
    pub(super) h_mat: Vec<Vec<f64>>,
    pub(super) h: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawCournot {
    pub(super) players: usize,
    pub(super) intercept: f64,
    pub(super) slope: f64,
    pub(super) marginal_cost: Vec<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawGraph {
    pub(super) kind: Option<String>,
    pub(super) edges: Option<Vec<[usize; 2]>>,
    pub(super) weights: Option<Vec<f64>>,
    pub(super) seed: Option<u64>,
    pub(super) p: Option<f64>,
    pub(super) rows: Option<usize>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawInit {
    pub(super) estimates: Option<Vec<Vec<f64>>>,
    pub(super) actions: Option<Vec<f64>>,
    pub(super) offset_step: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawDynamics {
    pub(super) alpha: Option<Param>,
    pub(super) epsilon: Option<Param>,
    pub(super) substeps: Option<usize>,
    pub(super) integrator: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
pub(super) enum LevelsSpec {
    Fixed(i64),
    Word(String),
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawQuantizer {
    pub(super) period: Option<Param>,
    pub(super) levels: Option<Param>,
    #[serde(default)]
    pub(super) initial_levels: Option<LevelsSpec>,
    pub(super) scale0: Option<Param>,
    pub(super) decay: Option<Param>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawRun {
    pub(super) duration: Option<Param>,
    #[serde(default = "default_mode")]
    pub(super) mode: Mode,
}

impl Default for RawRun {
    fn default() -> Self {
        Self { duration: None, mode: default_mode() }
    }
}

fn default_mode() -> Mode {
    Mode::Quantized
}

pub(super) fn graph_key(g: &RawGraph) -> &'static str {
    if g.edges.is_some() {
        "graph.edges"
    } else {
        "graph.kind"
    }
}

pub(super) fn build_graph(g: &RawGraph, big_n: usize) -> Result<Graph, GraphError> {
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

/// N and n as the file gives them, and the keys that set each; None where n overflows.
fn shape(g: &RawGame) -> ((usize, &'static str), (Option<usize>, &'static str)) {
    match g {
        RawGame::Energy(e) => ((e.a.len(), "game.a"), (e.a.len().checked_mul(e.d.len()), "game.d")),
        RawGame::Quadratic(q) => {
            ((q.blocks.len(), "game.blocks"), (q.blocks.iter().try_fold(0usize, |s, &b| s.checked_add(b)), "game.blocks"))
        }
        RawGame::Cournot(c) => ((c.players, "game.players"), (Some(c.players), "game.players")),
        RawGame::Registered => ((0, "game"), (Some(0), "game")),
    }
}

/// The limits on N and n, before the n x n matrix is allocated.
fn check_shape(g: &RawGame, cx: &Ctx) -> Result<(), ScenarioError> {
    let ((big_n, n_key), (n, d_key)) = shape(g);
    if big_n > MAX_PLAYERS {
        return Err(cx.err(n_key, format!("{big_n} players is more than the limit of {MAX_PLAYERS}")));
    }
    match n {
        Some(n) if n <= MAX_DIM => Ok(()),
        Some(n) => Err(cx.err(d_key, format!("dimension n = {n} (all players' actions) is more than the limit of {MAX_DIM}"))),
        None => Err(cx.err(d_key, format!("the dimension overflows; the limit is {MAX_DIM}"))),
    }
}

/// The game `[game]` describes; `effective` is the scenario's text after overrides, where a kind
/// of one's own finds its parameters.
/// Returns the game and its `game.kind`.
pub(super) fn build_game(g: RawGame, effective: &str, cx: &Ctx) -> Result<(Arc<dyn Game>, String), ScenarioError> {
    if let RawGame::Registered = g {
        return registered_game(effective, cx);
    }
    let game = built_in_game(g, cx)?;
    let kind = game.kind().to_string();
    Ok((Arc::new(game), kind))
}

fn built_in_game(g: RawGame, cx: &Ctx) -> Result<AffineGame, ScenarioError> {
    check_shape(&g, cx)?;
    let map = |e: GameError| match e {
        GameError::Shape { key, msg } => cx.err(&key, msg),
        e @ GameError::NotStronglyMonotone { .. } => cx.err("game", e.to_string()),
    };
    match g {
        RawGame::Energy(e) => {
            cx.game_params("game.a", &e.a)?;
            cx.game_params("game.b", e.b.iter().flatten())?;
            cx.game_param("game.c", e.c)?;
            cx.game_params("game.d", &e.d)?;
            AffineGame::energy(e.a, e.b, e.c, e.d).map_err(map)
        }
        RawGame::Quadratic(q) => {
            cx.game_params("game.H", q.h_mat.iter().flatten())?;
            cx.game_params("game.h", &q.h)?;
            AffineGame::quadratic(q.blocks, q.h_mat, q.h).map_err(map)
        }
        RawGame::Cournot(c) => {
            cx.game_param("game.intercept", c.intercept)?;
            cx.game_param("game.slope", c.slope)?;
            cx.game_params("game.marginal_cost", &c.marginal_cost)?;
            AffineGame::cournot(c.players, c.intercept, c.slope, c.marginal_cost).map_err(map)
        }
        RawGame::Registered => unreachable!("build_game hands registered kinds to registered_game"),
    }
}

/// A registered kind's game, at most [`MAX_ESTIMATED_DIM`] actions in all (so N is too).
fn registered_game(effective: &str, cx: &Ctx) -> Result<(Arc<dyn Game>, String), ScenarioError> {
    let mut doc: toml::Table = toml::from_str(effective).map_err(|e| cx.err("game", e.message().to_string()))?;
    let Some(toml::Value::Table(mut table)) = doc.remove("game") else { return Err(cx.err("game", "must be a table")) };
    let kind = match table.remove("kind") {
        Some(toml::Value::String(k)) => k,
        _ => return Err(cx.err("game.kind", "must be a string")),
    };
    let game = match super::games::build(&kind, table) {
        None => {
            let known = super::games::kinds().join(", ");
            return Err(cx.err("game.kind", format!("unknown kind \"{}\" (known here: {known})", kind.escape_debug())));
        }
        Some(built) => built.map_err(|r| match r.key {
            Some(key) => cx.err(&format!("game.{key}"), format!("kind \"{kind}\": {}", r.msg)),
            None => cx.err("game", format!("kind \"{kind}\": {}", r.msg)),
        })?,
    };
    let blocks = game.blocks();
    if blocks.is_empty() || blocks.contains(&0) {
        return Err(cx.err("game", format!("kind \"{kind}\": every player needs at least one action, and there must be a player")));
    }
    // Every process of a run estimates a registered game's constants from n x n Jacobians (and
    // an affine one's, unless its structure gives closed forms, from its dense H).
    let n = match blocks.iter().try_fold(0usize, |s, &b| s.checked_add(b)) {
        Some(n) if n <= MAX_ESTIMATED_DIM => n,
        n => {
            let n = n.map_or("overflow".to_string(), |n| n.to_string());
            return Err(cx.err("game", format!("kind \"{kind}\": dimension n = {n} (all players' actions) is more than the limit of {MAX_ESTIMATED_DIM} for a kind of one's own: every process of a run estimates its constants from n x n Jacobians")));
        }
    };
    // An affine game's equilibrium is one solve, with no sampled mu to check first (see ne).
    if game.as_affine().is_some() {
        let mu = crate::core::game::constants(&*game, &vec![0.0; n], 1.0).mu;
        if mu.is_nan() || mu <= 0.0 {
            return Err(cx.err(
                "game",
                format!("kind \"{kind}\": not strongly monotone (mu = {mu:.3e} from its H): it has no unique equilibrium to seek"),
            ));
        }
    }
    Ok((game, kind))
}
