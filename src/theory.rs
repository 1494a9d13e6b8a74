//! Applies the core design calculator to a scenario.

use crate::core::design::{self, Design, DesignInputs, Problem, UserParams};
use crate::core::game::{constants, Constants};
use crate::scenario::{Scenario, ScenarioError, Setup};

fn inf_norm<'a>(v: impl IntoIterator<Item = &'a f64>) -> f64 {
    v.into_iter().fold(0.0, |a, x| a.max(x.abs()))
}

pub struct Context {
    pub constants: Constants,
    pub lambda2: f64,
    pub lambda_n: f64,
    pub m: f64,
    pub m_prime: f64,
}

pub fn context(sc: &Scenario, ne: &[f64]) -> Result<Context, ScenarioError> {
    let (lambda2, lambda_n) = sc.spectrum()?;
    Ok(Context { constants: constants(sc.game(), ne, 1.0), lambda2, lambda_n, m: sc.init.max_abs(), m_prime: inf_norm(ne) })
}

pub fn problem<'a>(sc: &'a Scenario, cx: &'a Context) -> Problem<'a> {
    Problem {
        constants: &cx.constants,
        players: sc.graph.players(),
        n: sc.game().dim(),
        lambda2: cx.lambda2,
        lambda_n: cx.lambda_n,
        epsilon: sc.epsilon,
        m: cx.m,
        m_prime: cx.m_prime,
    }
}

pub fn user_params(sc: &Scenario) -> UserParams {
    UserParams {
        alpha: sc.alpha,
        epsilon: sc.epsilon,
        period: sc.period,
        levels: sc.levels,
        initial_levels: sc.resolved_initial_levels(),
        scale0: sc.scale0,
        decay: sc.decay,
    }
}

pub fn design_for(setup: &Setup, inputs: &DesignInputs) -> Result<Design, ScenarioError> {
    let sc = &setup.scenario;
    let cx = context(sc, &setup.ne)?;
    Ok(design::design(&problem(sc, &cx), inputs, &user_params(sc)))
}

/// The `--set` overrides that turn a scenario into its theory design.
pub fn theory_overrides(d: &Design) -> Vec<String> {
    vec![
        format!("dynamics.alpha={:?}", d.alpha),
        format!("dynamics.epsilon={:?}", d.epsilon),
        format!("quantizer.period={:?}", d.period),
        format!("quantizer.levels={}", d.levels),
        format!("quantizer.initial_levels={}", d.initial_levels),
        format!("quantizer.scale0={:?}", d.scale0),
        format!("quantizer.decay={:?}", d.gamma),
    ]
}
