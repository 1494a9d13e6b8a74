//! The checks a chosen configuration must pass, so that it is a robust choice and not a lucky
//! one: the target met and kept to the end of the run when the initial estimates are redrawn,
//! when alpha or epsilon is off by 20% either way, and when every frame arrives one tick late.

use serde::Serialize;

use super::objective::Problem;
use super::space::{round6, Params};
use super::{parallel_map, TuneError};
use crate::core::rng::SplitMix64;
use crate::report::bits::bits_to;
use crate::sim::Delivery;

/// How far alpha and epsilon are moved.
pub const GAIN_ERROR: f64 = 0.2;
/// Redrawn initial estimates per choice.
pub const REDRAWS: usize = 3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Variant {
    /// Every x^i_c(0) uniform in [x*_c - R, x*_c + R], R the original spread: a start as far
    /// from the equilibrium as the original's worst component, in a fresh direction.
    Redraw(u64),
    Alpha(f64),
    Epsilon(f64),
    OneTickLate,
}

impl Variant {
    pub fn name(&self) -> String {
        match self {
            Variant::Redraw(s) => format!("initial estimates redrawn, seed {s}"),
            Variant::Alpha(f) => format!("alpha x {f}"),
            Variant::Epsilon(f) => format!("epsilon x {f}"),
            Variant::OneTickLate => "every frame one tick late".into(),
        }
    }
}

/// The checks for redraw seeds seed, seed + 1, ..., with or without the late frames.
pub fn variants(seed: u64, late: bool) -> Vec<Variant> {
    let mut v: Vec<Variant> = (0..REDRAWS as u64).map(|i| Variant::Redraw(seed + i)).collect();
    for f in [1.0 - GAIN_ERROR, 1.0 + GAIN_ERROR] {
        v.push(Variant::Alpha(f));
        v.push(Variant::Epsilon(f));
    }
    if late {
        v.push(Variant::OneTickLate);
    }
    v
}

/// Initial estimates uniform in the box of half-width `spread` around x*.
pub fn redraw(players: usize, ne: &[f64], spread: f64, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = SplitMix64::new(seed);
    (0..players).map(|_| ne.iter().map(|c| round6(c + spread * (2.0 * rng.next_f64() - 1.0))).collect()).collect()
}

#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: String,
    pub seed: Option<u64>,
    /// Bits per edge to the target, if it was met and kept to the end of the run.
    pub bits: Option<u64>,
    pub final_relative_error: f64,
    pub passed: bool,
}

fn edit_for(v: Variant, p: &Params, prob: &Problem) -> impl FnOnce(&mut toml::Table) {
    let sc = &prob.setup.scenario;
    let init = match v {
        Variant::Redraw(seed) => Some(redraw(sc.graph.players(), &prob.setup.ne, prob.space.spread, seed)),
        _ => None,
    };
    let (alpha, epsilon) = match v {
        Variant::Alpha(f) => (Some(round6(p.alpha * f)), None),
        Variant::Epsilon(f) => (None, Some(round6(p.epsilon * f))),
        _ => (None, None),
    };
    move |t: &mut toml::Table| {
        if let Some(rows) = init {
            let arr = rows.into_iter().map(|r| toml::Value::Array(r.into_iter().map(toml::Value::Float).collect())).collect();
            t.insert("init".into(), toml::Value::Table(toml::Table::from_iter([("estimates".to_string(), toml::Value::Array(arr))])));
        }
        let dynamics = t.get_mut("dynamics").and_then(|d| d.as_table_mut()).expect("write_params made [dynamics]");
        if let Some(a) = alpha {
            dynamics.insert("alpha".into(), toml::Value::Float(a));
        }
        if let Some(e) = epsilon {
            dynamics.insert("epsilon".into(), toml::Value::Float(e));
        }
    }
}

pub fn check(prob: &Problem, p: &Params, v: Variant) -> Result<Check, TuneError> {
    let setup = prob.setup_of(&prob.text(p, true, edit_for(v, p, prob)))?;
    let delivery = if v == Variant::OneTickLate { Delivery::OneTickLate } else { Delivery::OnTime };
    let (rec, traj) = prob.simulate(&setup, delivery);
    let errors = traj.total_errors();
    let bits = bits_to(&rec, &traj, p.period, prob.target);
    let seed = match v {
        Variant::Redraw(s) => Some(s),
        _ => None,
    };
    let final_relative_error = errors.last().map_or(f64::NAN, |e| e / errors[0]);
    Ok(Check { name: v.name(), seed, bits, final_relative_error, passed: bits.is_some() })
}

/// Runs every check of `p` in parallel, in [`variants`] order.
pub fn run_checks(prob: &Problem, p: &Params, seed: u64, threads: usize) -> Result<Vec<Check>, TuneError> {
    let vs = variants(seed, prob.late);
    parallel_map(&vs, threads, |v| check(prob, p, *v)).into_iter().collect()
}

/// How much room the choice passed with.
#[derive(Debug, Clone, Serialize)]
pub struct Margin {
    pub passed: usize,
    pub checks: usize,
    /// The most bits per edge any check needed (None if one never got there).
    pub worst_bits: Option<u64>,
    /// worst_bits over the on-time run's bits.
    pub worst_bits_ratio: Option<f64>,
    pub worst_final_relative_error: f64,
    /// target / worst final relative error: how many times under the target the worst check ended.
    pub final_headroom: f64,
}

pub fn margin(checks: &[Check], nominal_bits: u64, target: f64) -> Margin {
    let passed = checks.iter().filter(|c| c.passed).count();
    let worst_bits = if passed == checks.len() { checks.iter().filter_map(|c| c.bits).max() } else { None };
    let worst_rel =
        checks.iter().map(|c| if c.final_relative_error.is_finite() { c.final_relative_error } else { f64::INFINITY }).fold(0.0, f64::max);
    Margin {
        passed,
        checks: checks.len(),
        worst_bits,
        worst_bits_ratio: worst_bits.map(|w| w as f64 / nominal_bits.max(1) as f64),
        worst_final_relative_error: worst_rel,
        final_headroom: target / worst_rel,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn redraws_are_seeded_and_stay_in_the_box_around_the_equilibrium() {
        let ne = [1.0, -2.0, 3.0];
        let a = redraw(4, &ne, 5.0, 7);
        assert_eq!(a, redraw(4, &ne, 5.0, 7));
        assert_ne!(a, redraw(4, &ne, 5.0, 8));
        assert_eq!(a.len(), 4);
        assert!(a.iter().all(|row| row.iter().zip(&ne).all(|(x, c)| (x - c).abs() <= 5.0)));
        assert_eq!(variants(1, true).len(), 8);
        assert_eq!(variants(1, false).len(), 7);
    }
}
