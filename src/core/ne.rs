//! The Nash equilibrium, computed centrally: the reference every run is measured against.

use nalgebra::DVector;
use thiserror::Error;

use super::game::{constants, jacobian, Game};

/// Why no equilibrium could be computed.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum NeError {
    /// An affine game's H has no LU solve.
    #[error("the linear system H x = -h is singular")]
    Singular,
    /// Gradient play ran out of iterations before |F| fell below the tolerance.
    #[error("gradient play did not reach residual {tol:e} in {iters} iterations (residual {residual:e})")]
    NoConvergence {
        /// The iterations gradient play ran.
        iters: usize,
        /// |F(x)| at the last iterate.
        residual: f64,
        /// The |F| it aimed at.
        tol: f64,
    },
    /// A non-affine game's estimated mu near the start is not positive (or theta_F is not finite).
    #[error("the game's estimated strong monotonicity near x(0) is mu = {mu:e} (mu must be > 0): gradient play has no step that converges, and the dynamics no unique equilibrium to seek")]
    NotMonotone {
        /// The estimated strong-monotonicity constant.
        mu: f64,
    },
    /// The game's gradient returned NaN or infinity where the solve needed it.
    #[error("the game's pseudo-gradient is not finite {at}: its own_gradient returned NaN or infinity there")]
    NotFinite {
        /// Where: at the start, at the sample points of the estimated Jacobians, at an iterate.
        at: &'static str,
    },
}

/// A computed Nash equilibrium and how well and how it was obtained.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Equilibrium {
    /// x*, the stacked action profile (length n).
    pub ne: Vec<f64>,
    /// |F(x*)|.
    pub residual: f64,
    /// How x* was computed, for reports.
    pub method: &'static str,
}

/// |F(x)|, the Euclidean norm of the pseudo-gradient at x: zero exactly at the equilibrium.
pub fn residual(game: &dyn Game, x: &[f64]) -> f64 {
    let mut f = vec![0.0; x.len()];
    game.pseudo_gradient(x, &mut f);
    f.iter().map(|v| v * v).sum::<f64>().sqrt()
}

/// Affine games: LU solve of H x = -h. Otherwise, from `start`: damped Newton, then gradient
/// play from where Newton stopped if it did not reach the tolerance.
pub fn solve(game: &dyn Game, start: &[f64]) -> Result<Equilibrium, NeError> {
    if let Some(affine) = game.as_affine() {
        if let Some(ne) = affine.structured_ne() {
            return Ok(Equilibrium {
                residual: residual(game, &ne),
                ne,
                method: "closed form (aggregative game: Sherman-Morrison per component)",
            });
        }
        let (h, hv) = affine.dense();
        let x = h.lu().solve(&(-hv)).ok_or(NeError::Singular)?;
        let ne: Vec<f64> = x.iter().cloned().collect();
        return Ok(Equilibrium { residual: residual(game, &ne), ne, method: "LU solve of H x = -h" });
    }
    // Checked first: Newton finds stationary points of games that have no equilibrium to seek.
    let k = constants(game, start, 10.0);
    if !(k.mu.is_finite() && k.theta_f.is_finite()) {
        return Err(NeError::NotFinite { at: "near the start, where its Jacobians were sampled" });
    }
    if k.mu <= 0.0 {
        return Err(NeError::NotMonotone { mu: k.mu });
    }
    let mut f = vec![0.0; start.len()];
    game.pseudo_gradient(start, &mut f);
    let r0 = norm(&f).ok_or(NeError::NotFinite { at: "at the start" })?;
    // Relative to the gradient's own scale: with terms of 1e6, rounding alone leaves |F| ~ 1e-10.
    let tol = TOL * r0.max(1.0);
    let newton = damped_newton(game, start, f, r0, tol);
    if newton.residual <= tol || (newton.stalled && newton.residual <= ROUNDING * r0.max(1.0)) {
        return Ok(newton.eq());
    }
    gradient_play(game, &newton.x, k.mu / (k.theta_f * k.theta_f).max(f64::MIN_POSITIVE), tol)
}

/// The residual every iterative solve aims at, relative to |F(start)| where that is above 1.
const TOL: f64 = 1e-12;
/// A Newton step that can no longer lower |F| has met rounding: accepted below this (relative).
const ROUNDING: f64 = 1e-9;

/// Where Newton stopped.
struct Newton {
    x: Vec<f64>,
    residual: f64,
    /// No step along the Newton direction lowered |F|: rounding, or a singular Jacobian.
    stalled: bool,
}

impl Newton {
    fn eq(self) -> Equilibrium {
        Equilibrium { ne: self.x, residual: self.residual, method: "Newton's method, central-difference Jacobians, damped" }
    }
}

/// Newton's method on F with central-difference Jacobians, each step halved until |F| falls
/// (Armijo). For a strongly monotone F the Jacobian is nonsingular and -J^-1 F descends |F|^2,
/// so it converges from anywhere, quadratically near x*, where gradient play's step (mu/theta_F^2,
/// from a box's worst case) can need millions of iterations. Returns the best point it reached.
fn damped_newton(game: &dyn Game, start: &[f64], f0: Vec<f64>, r0: f64, tol: f64) -> Newton {
    let mut x = DVector::from_column_slice(start);
    let (mut f, mut trial_f) = (f0, vec![0.0; start.len()]);
    let mut r = r0;
    let mut stalled = false;
    for _ in 0..100 {
        if r <= tol {
            break;
        }
        let step = jacobian(game, x.as_slice()).lu().solve(&(-DVector::from_column_slice(&f)));
        let Some((next, nr)) = step.and_then(|d| line_search(game, &x, &d, r, &mut trial_f)) else {
            stalled = true;
            break;
        };
        x = next;
        r = nr;
        std::mem::swap(&mut f, &mut trial_f);
    }
    Newton { x: x.iter().cloned().collect(), residual: r, stalled }
}

/// The longest of x + d, x + d/2, ... that lowers |F| from `r` enough (Armijo), with its |F|
/// (and F in `trial_f`); None below a step of 1e-12.
fn line_search(game: &dyn Game, x: &DVector<f64>, d: &DVector<f64>, r: f64, trial_f: &mut [f64]) -> Option<(DVector<f64>, f64)> {
    let mut t = 1.0;
    while t >= 1e-12 {
        let trial = x + d * t;
        game.pseudo_gradient(trial.as_slice(), trial_f);
        // A step out of the gradient's domain (NaN, infinity) is a step too long.
        match norm(trial_f) {
            Some(tr) if tr <= (1.0 - 1e-4 * t) * r => return Some((trial, tr)),
            _ => t *= 0.5,
        }
    }
    None
}

/// |v|, where it is finite.
fn norm(v: &[f64]) -> Option<f64> {
    let r = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    r.is_finite().then_some(r)
}

/// The projection-free gradient play x <- x - (mu / theta_F^2) F(x), a contraction with factor
/// sqrt(1 - mu^2/theta_F^2) for a mu-strongly monotone, theta_F-Lipschitz F: where Newton stalls.
fn gradient_play(game: &dyn Game, start: &[f64], step: f64, tol: f64) -> Result<Equilibrium, NeError> {
    let mut x = DVector::from_column_slice(start);
    let mut f = vec![0.0; start.len()];
    let iters = 100_000;
    for _ in 0..iters {
        game.pseudo_gradient(x.as_slice(), &mut f);
        let r = norm(&f).ok_or(NeError::NotFinite { at: "at an iterate of gradient play" })?;
        if r <= tol {
            return Ok(Equilibrium { ne: x.iter().cloned().collect(), residual: r, method: "gradient play, step mu/theta_F^2" });
        }
        for (xi, fi) in x.iter_mut().zip(&f) {
            *xi -= step * fi;
        }
    }
    Err(NeError::NoConvergence { iters, residual: residual(game, x.as_slice()), tol })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::game::AffineGame;

    #[test]
    fn paper_equilibrium_matches_the_printed_table() {
        let a: Vec<f64> = (0..5).map(|i| 0.96 - 0.05 * i as f64).collect();
        let b = (0..5).map(|i| (0..3).map(|r| 9.0 + 2.0 * r as f64 + 4.0 * i as f64).collect()).collect();
        let g = AffineGame::energy(a, b, 0.001, vec![10.0, 12.0, 14.0]).unwrap();
        let printed = [
            3.7608, 4.7165, 5.6722, 7.4709, 8.3692, 9.2675, 11.1473, 11.9816, 12.8159, 14.7838, 15.5462, 16.3086, 18.3724, 19.0535, 19.7345,
        ];
        let eq = solve(&g, &[0.0; 15]).unwrap();
        for (x, p) in eq.ne.iter().zip(printed) {
            assert!((x - p).abs() < 1e-4, "{x} vs {p}");
        }
        assert!(eq.residual < 1e-10);
    }

    #[derive(Debug)]
    struct Cubic;
    impl Game for Cubic {
        fn blocks(&self) -> &[usize] {
            &[1, 1]
        }
        fn cost(&self, i: usize, x: &[f64]) -> f64 {
            x[i].powi(4) / 12.0 + x[i] * x[i] - x[i] + 0.5 * x[0] * x[1]
        }
        fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
            out[0] = x[i].powi(3) / 3.0 + 2.0 * x[i] - 1.0 + 0.5 * x[1 - i];
        }
    }

    #[test]
    fn newton_solves_a_nonaffine_game() {
        let eq = solve(&Cubic, &[3.0, -2.0]).unwrap();
        assert!(eq.method.starts_with("Newton"), "{eq:?}");
        assert!(eq.residual < 1e-12);
        assert!((eq.ne[0] - eq.ne[1]).abs() < 1e-9, "symmetric game, symmetric NE");
    }

    #[test]
    fn gradient_play_converges_stops_at_its_cap_and_names_a_gradient_that_is_not_finite() {
        let newton = solve(&Cubic, &[3.0, -2.0]).unwrap();
        let eq = gradient_play(&Cubic, &[3.0, -2.0], 0.1, 1e-12).unwrap();
        assert!(eq.method.starts_with("gradient play") && eq.residual <= 1e-12, "{eq:?}");
        assert!((eq.ne[0] - newton.ne[0]).abs() < 1e-9, "{eq:?} vs {newton:?}");
        match gradient_play(&Cubic, &[3.0, -2.0], 1e-9, 1e-12) {
            Err(NeError::NoConvergence { iters, .. }) => assert_eq!(iters, 100_000),
            other => panic!("{other:?}"),
        }
        assert!(matches!(gradient_play(&Logarithmic, &[-1.0], 0.1, 1e-12), Err(NeError::NotFinite { .. })));
    }

    #[derive(Debug)]
    struct Repelling;
    impl Game for Repelling {
        fn blocks(&self) -> &[usize] {
            &[1, 1]
        }
        fn cost(&self, i: usize, x: &[f64]) -> f64 {
            -x[i] * x[i]
        }
        fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
            out[0] = -2.0 * x[i];
        }
    }

    #[test]
    fn a_game_that_is_not_monotone_is_refused_at_once() {
        match solve(&Repelling, &[1.0, 1.0]) {
            Err(NeError::NotMonotone { mu }) => assert!(mu <= 0.0, "{mu}"),
            other => panic!("{other:?}"),
        }
    }

    /// F(x) = ln x + x - 2, defined only for x > 0: a full Newton step from 30 leaves the domain.
    #[derive(Debug)]
    struct Logarithmic;
    impl Game for Logarithmic {
        fn blocks(&self) -> &[usize] {
            &[1]
        }
        fn cost(&self, _: usize, x: &[f64]) -> f64 {
            x[0] * x[0].ln() + x[0] * x[0] / 2.0 - 3.0 * x[0]
        }
        fn own_gradient(&self, _: usize, x: &[f64], out: &mut [f64]) {
            out[0] = x[0].ln() + x[0] - 2.0;
        }
    }

    #[test]
    fn a_newton_step_out_of_the_domain_is_halved_not_refused() {
        // From 1, the box its constants are sampled in reaches far past x = 0: those points
        // are skipped, not a reason to refuse.
        for start in [30.0, 1.0] {
            let eq = solve(&Logarithmic, &[start]).unwrap();
            assert!(eq.residual < 1e-12, "{eq:?}");
            assert!((eq.ne[0] - 1.5571455989976).abs() < 1e-9, "{eq:?}");
        }
    }

    /// The cubic game with every gradient a million times larger: rounding alone leaves |F|
    /// far above an absolute 1e-12.
    #[derive(Debug)]
    struct Scaled;
    impl Game for Scaled {
        fn blocks(&self) -> &[usize] {
            &[1, 1]
        }
        fn cost(&self, i: usize, x: &[f64]) -> f64 {
            1e6 * Cubic.cost(i, x)
        }
        fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
            Cubic.own_gradient(i, x, out);
            out[0] *= 1e6;
        }
    }

    #[test]
    fn the_tolerance_follows_the_gradient_s_scale() {
        let (big, small) = (solve(&Scaled, &[3.0, -2.0]).unwrap(), solve(&Cubic, &[3.0, -2.0]).unwrap());
        assert!(big.method.starts_with("Newton"), "{big:?}");
        assert!((big.ne[0] - small.ne[0]).abs() < 1e-9, "{big:?} vs {small:?}");
    }
}
