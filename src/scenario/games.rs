//! Game kinds of one's own: a binary registers a [`Game`] under a `game.kind` name, and every
//! scenario it parses from then on may use that kind, with the rest of `[game]` as the game's
//! parameters.
//!
//! The register is the process's, not a value passed along, because every process of a run
//! rebuilds the scenario from its text: each player at its Welcome, the coordinator, the tuner for
//! each candidate, a sweep for each point. A binary's game kinds are fixed for its life: it
//! registers them first thing in `main`, and since the launcher starts every player and the
//! coordinator from the same executable, each of them knows the same kinds (see
//! `examples/custom_game.rs`).
//!
//! ```
//! use std::sync::Arc;
//! use qnash::core::game::Game;
//!
//! #[derive(Debug)]
//! struct Pull { target: Vec<f64>, blocks: Vec<usize> }
//!
//! impl Game for Pull {
//!     fn blocks(&self) -> &[usize] { &self.blocks }
//!     fn cost(&self, i: usize, x: &[f64]) -> f64 { (x[i] - self.target[i]).powi(4) + x[i] * x[i] }
//!     fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
//!         out[0] = 4.0 * (x[i] - self.target[i]).powi(3) + 2.0 * x[i];
//!     }
//! }
//!
//! #[derive(serde::Deserialize)]
//! #[serde(deny_unknown_fields)]
//! struct PullParams { target: Vec<f64> }
//!
//! qnash::scenario::games::register("pull", |p: PullParams| {
//!     let blocks = vec![1; p.target.len()];
//!     Ok(Pull { target: p.target, blocks })
//! })
//! .unwrap();
//! let sc = qnash::scenario::Scenario::from_str(
//!     "[game]\nkind = \"pull\"\ntarget = [1.0, 2.0, 3.0]\n[graph]\nkind = \"ring\"\n",
//!     "doc",
//!     &[],
//! )
//! .unwrap();
//! assert_eq!(sc.game().dim(), 3);
//! ```

use std::collections::BTreeMap;
use std::sync::{Arc, RwLock};

use serde::de::DeserializeOwned;
use thiserror::Error;

use crate::core::game::Game;

/// The kinds `qnash` itself defines; a kind of one's own cannot take these names.
pub const BUILT_IN: [&str; 3] = ["energy", "quadratic", "cournot"];

/// Why a kind could not be registered.
#[derive(Debug, Error, Clone, PartialEq, Eq)]
pub enum RegisterError {
    /// The name is one of [`BUILT_IN`].
    #[error("game kind \"{0}\" is built in")]
    BuiltIn(String),
    /// A kind of this name is registered already.
    #[error("game kind \"{0}\" is registered already")]
    Taken(String),
    /// Empty, or not made of letters, digits, '-' and '_'.
    #[error("game kind {0:?} is not a name: use letters, digits, '-' and '_'")]
    Name(String),
}

/// Builds a game from `[game]` less its `kind`, or says, in words, what is wrong with it.
type Builder = Arc<dyn Fn(toml::Table) -> Result<Arc<dyn Game>, Refusal> + Send + Sync>;

/// Why a kind refused its parameters: the key under `[game]` at fault where one is known (a
/// field the parameters do not have, a value of the wrong type), and what is wrong.
pub(super) struct Refusal {
    pub(super) key: Option<String>,
    pub(super) msg: String,
}

fn register_map() -> &'static RwLock<BTreeMap<String, Builder>> {
    static KINDS: RwLock<BTreeMap<String, Builder>> = RwLock::new(BTreeMap::new());
    &KINDS
}

/// Makes `kind` a `game.kind`: `[game]`, less its `kind`, is deserialized into `P` (so a field
/// that `P` refuses is named in the error), and `build` makes the game or says why not.
pub fn register<P, G, F>(kind: &str, build: F) -> Result<(), RegisterError>
where
    P: DeserializeOwned,
    G: Game + 'static,
    F: Fn(P) -> Result<G, String> + Send + Sync + 'static,
{
    if kind.is_empty() || !kind.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(RegisterError::Name(kind.into()));
    }
    if BUILT_IN.contains(&kind) {
        return Err(RegisterError::BuiltIn(kind.into()));
    }
    let builder: Builder = Arc::new(move |table: toml::Table| {
        // Through text, so that a value of the wrong type can be traced to its key by its span.
        let refused = |msg| Refusal { key: None, msg };
        let text = toml::to_string(&table).map_err(|e| refused(e.to_string()))?;
        let params: P = toml::from_str(&text).map_err(|e| Refusal { key: key_of(&text, &e), msg: e.message().to_string() })?;
        Ok(Arc::new(build(params).map_err(refused)?) as Arc<dyn Game>)
    });
    let mut kinds = register_map().write().unwrap_or_else(|e| e.into_inner());
    if kinds.contains_key(kind) {
        return Err(RegisterError::Taken(kind.into()));
    }
    kinds.insert(kind.into(), builder);
    Ok(())
}

/// The key of the `key = value` line the error's span lies on: a value of the wrong type, or
/// (the span on the key itself) a field the parameters do not have.
fn key_of(text: &str, e: &toml::de::Error) -> Option<String> {
    let s = e.span()?;
    let start = text[..s.start].rfind('\n').map_or(0, |i| i + 1);
    let end = text[s.start..].find('\n').map_or(text.len(), |i| s.start + i);
    if s.end > end {
        return None;
    }
    let key = text[start..end].split_once('=')?.0.trim();
    (!key.is_empty()).then(|| key.trim_matches('"').to_string())
}

/// Every kind a scenario may name in this process: the built-in ones, then the registered ones.
pub fn kinds() -> Vec<String> {
    let kinds = register_map().read().unwrap_or_else(|e| e.into_inner());
    BUILT_IN.iter().map(|s| s.to_string()).chain(kinds.keys().cloned()).collect()
}

/// The game of a registered kind from its parameters; None when no such kind is registered.
pub(super) fn build(kind: &str, params: toml::Table) -> Option<Result<Arc<dyn Game>, Refusal>> {
    let builder = register_map().read().unwrap_or_else(|e| e.into_inner()).get(kind).cloned()?;
    // Outside the lock: a builder may take a while, and may itself parse a scenario.
    Some(builder(params))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    /// A non-affine game of `n` one-action players: F_i = x_i^3 + 2 x_i - 1 + x_{i+1}/2.
    #[derive(Debug)]
    struct Cubic {
        blocks: Vec<usize>,
    }

    impl Game for Cubic {
        fn blocks(&self) -> &[usize] {
            &self.blocks
        }
        fn cost(&self, i: usize, x: &[f64]) -> f64 {
            x[i].powi(4) / 4.0 + x[i] * x[i] - x[i]
        }
        fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
            out[0] = x[i].powi(3) + 2.0 * x[i] - 1.0 + 0.5 * x[(i + 1) % x.len()];
        }
    }

    #[derive(serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Size {
        players: usize,
    }

    fn cubic(p: Size) -> Result<Cubic, String> {
        Ok(Cubic { blocks: vec![1; p.players] })
    }

    fn scenario(kind: &str, players: usize, extra: &str) -> Result<Scenario, String> {
        let text = format!("[game]\nkind = \"{kind}\"\nplayers = {players}\n[graph]\nkind = \"ring\"\n{extra}");
        Scenario::from_str(&text, "test", &[]).map_err(|e| e.to_string())
    }

    #[test]
    fn built_in_taken_and_malformed_names_are_refused() {
        assert_eq!(register("cournot", cubic), Err(RegisterError::BuiltIn("cournot".into())));
        assert_eq!(register("", cubic), Err(RegisterError::Name(String::new())));
        assert_eq!(register("a b", cubic), Err(RegisterError::Name("a b".into())));
        register("cubic-twice", cubic).unwrap();
        assert_eq!(register("cubic-twice", cubic), Err(RegisterError::Taken("cubic-twice".into())));
        assert!(kinds().iter().any(|k| k == "cubic-twice"));
    }

    #[test]
    fn a_registered_kind_meets_the_limits_and_checks_of_a_built_in_one() {
        register("cubic-limits", cubic).unwrap();
        let sc = scenario("cubic-limits", 4, "").unwrap();
        assert!(sc.game().name().contains("Cubic"));
        assert_eq!(sc.integrator, crate::core::exact::Integrator::Rk4, "not affine: RK4 by default");
        let exact = scenario("cubic-limits", 4, "[dynamics]\nintegrator = \"exact\"\n").unwrap_err();
        assert!(exact.contains("dynamics.integrator"), "{exact}");
        let big = scenario("cubic-limits", crate::scenario::limits::MAX_ESTIMATED_DIM + 1, "").unwrap_err();
        assert!(big.contains("more than the limit of 100") && big.contains("kind of one's own"), "{big}");
        let none = scenario("cubic-limits", 0, "").unwrap_err();
        assert!(none.contains("at least one action"), "{none}");
        let unknown = scenario("cubic-limits", 4, "").and_then(|_| scenario("no-such-kind", 4, "")).unwrap_err();
        assert!(unknown.contains("unknown kind \"no-such-kind\"") && unknown.contains("cubic-limits"), "{unknown}");
        let field = Scenario::from_str("[game]\nkind = \"cubic-limits\"\nplayers = \"4\"\n[graph]\nkind = \"ring\"\n", "test", &[]);
        let field = field.unwrap_err().to_string();
        assert!(field.contains("game.players"), "{field}");
        // A field the parameters do not have: its key, on its own line.
        let bogus = scenario("cubic-limits", 4, "").and_then(|_| {
            Scenario::from_str("[game]\nkind = \"cubic-limits\"\nplayers = 4\nbogus = 1\n[graph]\nkind = \"ring\"\n", "test", &[])
                .map_err(|e| e.to_string())
        });
        let bogus = bogus.unwrap_err();
        assert!(bogus.contains("game.bogus") && bogus.contains("line 4") && bogus.contains("unknown field"), "{bogus}");
    }

    #[test]
    fn a_welcome_s_solution_loads_the_same_scenario_without_solving_again() {
        use crate::scenario::Setup;
        register("cubic-welcome", cubic).unwrap();
        let sc = scenario("cubic-welcome", 4, "").unwrap();
        let setup = Setup::new(sc.clone()).unwrap();
        let s = sc.substeps().expect("RK4 resolves them at load");
        let again = Scenario::with_substeps(&sc.text, "test", s).unwrap();
        assert_eq!((again.substeps(), again.digest()), (Some(s), sc.digest()));
        assert_eq!(Setup::solved(again, setup.ne.clone()).unwrap().ne, setup.ne);
        let short = Setup::solved(sc.clone(), vec![0.0; 3]).unwrap_err();
        assert!(short.contains("3 values for a game of 4 actions"), "{short}");
        assert!(Setup::solved(sc.clone(), vec![f64::NAN; 4]).unwrap_err().contains("not finite"));
        assert!(Scenario::with_substeps(&sc.text, "test", 0).is_err());
    }

    /// F(x) = -x: affine, and pushing every player away from 0.
    #[derive(Debug)]
    struct Repelling {
        blocks: Vec<usize>,
    }

    impl Game for Repelling {
        fn blocks(&self) -> &[usize] {
            &self.blocks
        }
        fn cost(&self, i: usize, x: &[f64]) -> f64 {
            -x[i] * x[i] / 2.0
        }
        fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
            out[0] = -x[i];
        }
        fn as_affine(&self) -> Option<&dyn crate::core::game::Affine> {
            Some(self)
        }
    }

    impl crate::core::game::Affine for Repelling {
        fn own_block(&self, _: usize) -> Vec<f64> {
            vec![-1.0]
        }
        fn own_offset(&self, _: usize) -> Vec<f64> {
            vec![0.0]
        }
        fn coupling(&self, _: usize, _: &[f64], out: &mut [f64]) {
            out[0] = 0.0;
        }
        fn dense(&self) -> (nalgebra::DMatrix<f64>, nalgebra::DVector<f64>) {
            let n = self.blocks.len();
            (-nalgebra::DMatrix::identity(n, n), nalgebra::DVector::zeros(n))
        }
    }

    #[test]
    fn an_affine_kind_that_is_not_strongly_monotone_is_refused_at_load() {
        register("repelling-affine", |p: Size| Ok(Repelling { blocks: vec![1; p.players] })).unwrap();
        let err = scenario("repelling-affine", 3, "").unwrap_err();
        assert!(err.contains("key `game`") && err.contains("not strongly monotone") && err.contains("-1.000e0"), "{err}");
    }

    #[derive(Debug)]
    struct Broken {
        blocks: Vec<usize>,
    }

    impl Game for Broken {
        fn blocks(&self) -> &[usize] {
            &self.blocks
        }
        fn cost(&self, _: usize, _: &[f64]) -> f64 {
            f64::NAN
        }
        fn own_gradient(&self, _: usize, _: &[f64], out: &mut [f64]) {
            out[0] = f64::NAN;
        }
    }

    #[test]
    fn a_gradient_that_is_not_finite_refuses_the_scenario_naming_the_game() {
        register("broken", |p: Size| Ok(Broken { blocks: vec![1; p.players] })).unwrap();
        let err = scenario("broken", 3, "").unwrap_err();
        assert!(err.contains("key `game`") && err.contains("not finite"), "{err}");
        // With the sub-steps given, the scenario loads; the equilibrium refuses it.
        let sc = scenario("broken", 3, "[dynamics]\nsubsteps = 4\n").unwrap();
        let ne = crate::scenario::Setup::new(sc).unwrap_err().to_string();
        assert!(ne.contains("not finite"), "{ne}");
    }
}
