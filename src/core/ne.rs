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
    /// The game's gradient returned NaN or infinity during Newton or gradient play.
    #[error(
        "the pseudo-gradient is not finite at an iterate of gradient play ({residual}): the game's own_gradient returned NaN or infinity"
    )]
    NotFinite {
        /// The norm |F| that was not finite.
        residual: f64,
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
    if !(k.mu > 0.0 && k.theta_f.is_finite()) {
        return Err(NeError::NotMonotone { mu: k.mu });
    }
    let newton = damped_newton(game, start)?;
    if newton.residual < TOL {
        return Ok(newton);
    }
    gradient_play(game, &newton.ne, k.mu / (k.theta_f * k.theta_f).max(f64::MIN_POSITIVE))
}

/// The residual every iterative solve aims at.
const TOL: f64 = 1e-12;

/// Newton's method on F with central-difference Jacobians, each step halved until |F| falls
/// (Armijo). For a strongly monotone F the Jacobian is nonsingular and -J^-1 F descends |F|^2,
/// so it converges from anywhere, quadratically near x*, where gradient play's step (mu/theta_F^2,
/// from a box's worst case) can need millions of iterations. Returns the best point it reached.
fn damped_newton(game: &dyn Game, start: &[f64]) -> Result<Equilibrium, NeError> {
    let n = start.len();
    let mut x = DVector::from_column_slice(start);
    let (mut f, mut trial_f) = (vec![0.0; n], vec![0.0; n]);
    game.pseudo_gradient(x.as_slice(), &mut f);
    let mut r = norm(&f)?;
    for _ in 0..100 {
        if r < TOL {
            break;
        }
        let Some(d) = jacobian(game, x.as_slice()).lu().solve(&(-DVector::from_column_slice(&f))) else { break };
        let mut t = 1.0;
        let found = loop {
            let trial = &x + &d * t;
            game.pseudo_gradient(trial.as_slice(), &mut trial_f);
            let tr = norm(&trial_f)?;
            if tr <= (1.0 - 1e-4 * t) * r {
                break Some((trial, tr));
            }
            t *= 0.5;
            if t < 1e-12 {
                break None;
            }
        };
        let Some((next, nr)) = found else { break };
        x = next;
        r = nr;
        std::mem::swap(&mut f, &mut trial_f);
    }
    Ok(Equilibrium { ne: x.iter().cloned().collect(), residual: r, method: "Newton's method, central-difference Jacobians, damped" })
}

/// |v|, or why the game's gradient cannot be used.
fn norm(v: &[f64]) -> Result<f64, NeError> {
    let r = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    if r.is_finite() {
        Ok(r)
    } else {
        Err(NeError::NotFinite { residual: r })
    }
}

/// The projection-free gradient play x <- x - (mu / theta_F^2) F(x), a contraction with factor
/// sqrt(1 - mu^2/theta_F^2) for a mu-strongly monotone, theta_F-Lipschitz F: where Newton stalls.
fn gradient_play(game: &dyn Game, start: &[f64], step: f64) -> Result<Equilibrium, NeError> {
    let mut x = DVector::from_column_slice(start);
    let mut f = vec![0.0; start.len()];
    let iters = 1_000_000;
    for _ in 0..iters {
        game.pseudo_gradient(x.as_slice(), &mut f);
        let r = norm(&f)?;
        if r < TOL {
            return Ok(Equilibrium { ne: x.iter().cloned().collect(), residual: r, method: "gradient play, step mu/theta_F^2" });
        }
        for (xi, fi) in x.iter_mut().zip(&f) {
            *xi -= step * fi;
        }
    }
    Err(NeError::NoConvergence { iters, residual: residual(game, x.as_slice()), tol: TOL })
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
    fn gradient_play_solves_a_nonaffine_game() {
        let eq = solve(&Cubic, &[3.0, -2.0]).unwrap();
        assert!(eq.residual < 1e-12);
        assert!((eq.ne[0] - eq.ne[1]).abs() < 1e-9, "symmetric game, symmetric NE");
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
}
