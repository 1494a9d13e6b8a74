//! Games: the trait the dynamics need, the built-in affine kinds, and their constants.
//!
//! Every built-in kind (energy, quadratic, cournot) has an affine pseudo-gradient F(x) = Hx + h, so
//! their constants are exact matrix norms. A non-affine [`Game`] gets its constants from
//! [`estimate_constants`], which samples finite-difference Jacobians (the method is stated there).

use nalgebra::{DMatrix, DVector, SymmetricEigen};
use thiserror::Error;

mod affine;
pub mod structure;

pub use affine::{offsets, AffineGame};

/// Why a built-in game could not be constructed.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum GameError {
    /// (H + H^T)/2 is not positive definite, so the game has no guaranteed unique equilibrium.
    #[error(
        "the game is not strongly monotone: (H+H^T)/2 has lambda_min = {lambda_min:.6e} <= 0, so no unique Nash equilibrium is guaranteed"
    )]
    NotStronglyMonotone {
        /// The least eigenvalue of (H + H^T)/2; NaN where the game's numbers are not finite.
        lambda_min: f64,
    },
    /// The game's parameters have the wrong sizes or an invalid value.
    #[error("{key}: {msg}")]
    Shape {
        /// The scenario key at fault, such as `game.b`.
        key: String,
        /// What is wrong with it.
        msg: String,
    },
}

/// What the dynamics and the theory need from a noncooperative game.
pub trait Game: Send + Sync + std::fmt::Debug {
    /// What the game is called in messages.
    fn name(&self) -> &str {
        std::any::type_name::<Self>()
    }
    /// Block sizes n_i; N is their count and n their sum.
    fn blocks(&self) -> &[usize];
    /// J_i(x) for the full action profile x (length n).
    fn cost(&self, i: usize, x: &[f64]) -> f64;
    /// The own-action gradient grad_i J_i(x), written into `out` (length n_i).
    fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]);
    /// The game's affine structure, when its pseudo-gradient is F(x) = H x + h: what the exact
    /// step, the closed-form constants and the direct equilibrium solve need.
    fn as_affine(&self) -> Option<&dyn Affine> {
        None
    }
    /// Numbers the game holds, for the memory estimate of a run (each player process holds
    /// the game); the default supposes a few a dimension.
    fn held_values(&self) -> usize {
        4 * self.dim()
    }
    /// N, the number of players.
    fn players(&self) -> usize {
        self.blocks().len()
    }
    /// n, the length of the stacked action profile.
    fn dim(&self) -> usize {
        self.blocks().iter().sum()
    }
    /// Offset of block i in the stacked action vector.
    fn offset(&self, i: usize) -> usize {
        self.blocks()[..i].iter().sum()
    }
    /// The pseudo-gradient F(x) = col(grad_i J_i(x)).
    fn pseudo_gradient(&self, x: &[f64], out: &mut [f64]) {
        let mut off = 0;
        for (i, &ni) in self.blocks().iter().enumerate() {
            self.own_gradient(i, x, &mut out[off..off + ni]);
            off += ni;
        }
    }
}

/// A game with an affine pseudo-gradient, F(x) = H x + h, seen block by block: player i's own
/// gradient is H_ii x_i + sum_{j != i} H_ij x_j + h_i.
pub trait Affine: Send + Sync {
    /// H_ii, row-major, n_i x n_i.
    fn own_block(&self, i: usize) -> Vec<f64>;
    /// H_ii's diagonal, where H_ii is diagonal: the exact step then needs no n_i x n_i block
    /// (20,000 actions of one player would be 3.2 GB).
    fn own_diagonal(&self, _i: usize) -> Option<Vec<f64>> {
        None
    }
    /// h_i.
    fn own_offset(&self, i: usize) -> Vec<f64>;
    /// sum_{j != i} H_ij v_j into `out` (length n_i), for any v of length n (v_i is ignored).
    fn coupling(&self, i: usize, v: &[f64], out: &mut [f64]);
    /// H and h written out: n^2 numbers, for games that have no closed forms.
    fn dense(&self) -> (DMatrix<f64>, DVector<f64>);
    /// The constants in closed form, where the structure gives them.
    fn structured_constants(&self) -> Option<Constants> {
        None
    }
    /// x* in closed form, where the structure gives it.
    fn structured_ne(&self) -> Option<Vec<f64>> {
        None
    }
}

/// lambda_min of the symmetric part (M + M^T)/2.
pub fn sym_lambda_min(m: &DMatrix<f64>) -> f64 {
    let s = (m + m.transpose()) * 0.5;
    SymmetricEigen::new(s).eigenvalues.iter().cloned().fold(f64::INFINITY, f64::min)
}

/// Largest singular value.
pub fn spectral_norm(m: &DMatrix<f64>) -> f64 {
    if m.nrows() == 0 || m.ncols() == 0 {
        return 0.0;
    }
    m.clone().singular_values().iter().cloned().fold(0.0, f64::max)
}

/// The constants of Assumption 2 and Lemma 2.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Constants {
    /// Strong-monotonicity constant of F.
    pub mu: f64,
    /// Per player: Lipschitz constant of grad_i J_i in x_i.
    pub theta_own: Vec<f64>,
    /// Per player: Lipschitz constant of grad_i J_i in x_{-i}.
    pub theta_others: Vec<f64>,
    /// max_i sqrt(theta_i^2 + theta_{-i}^2), the paper's theta.
    pub theta: f64,
    /// Lipschitz constant of the augmented mapping F(x^1..x^N) = col(grad_i J_i(x^i)).
    pub theta_f: f64,
    /// How they were obtained.
    pub method: &'static str,
}

fn constants_from_jacobian(blocks: &[usize], h: &DMatrix<f64>) -> (f64, Vec<f64>, Vec<f64>, f64) {
    let n = h.nrows();
    let mut own = Vec::new();
    let mut others = Vec::new();
    let mut theta_f: f64 = 0.0;
    let mut off = 0;
    for &ni in blocks {
        let row = h.rows(off, ni).into_owned();
        let hii = row.columns(off, ni).into_owned();
        let mut rest = DMatrix::zeros(ni, n - ni);
        for c in 0..n {
            if c < off || c >= off + ni {
                let cc = if c < off { c } else { c - ni };
                rest.set_column(cc, &row.column(c));
            }
        }
        own.push(spectral_norm(&hii));
        others.push(spectral_norm(&rest));
        theta_f = theta_f.max(spectral_norm(&row));
        off += ni;
    }
    (sym_lambda_min(h), own, others, theta_f)
}

impl Constants {
    /// Assembles the constants, with theta = max_i sqrt(theta_i^2 + theta_{-i}^2) computed from the per-player ones.
    pub fn new(mu: f64, theta_own: Vec<f64>, theta_others: Vec<f64>, theta_f: f64, method: &'static str) -> Self {
        let theta = theta_own.iter().zip(&theta_others).map(|(a, b)| (a * a + b * b).sqrt()).fold(0.0, f64::max);
        Self { mu, theta_own, theta_others, theta, theta_f, method }
    }
}

/// Exact constants for affine games (closed forms where the structure has them, else matrix
/// norms of H); for others, [`estimate_constants`] around `center`.
pub fn constants(game: &dyn Game, center: &[f64], radius: f64) -> Constants {
    if let Some(affine) = game.as_affine() {
        if let Some(k) = affine.structured_constants() {
            return k;
        }
        let (mu, own, others, tf) = constants_from_jacobian(game.blocks(), &affine.dense().0);
        return Constants::new(mu, own, others, tf, "exact (affine pseudo-gradient: matrix norms of H)");
    }
    let (mu, own, others, tf) = estimate_constants(game, center, radius, 64, 0x5eed);
    Constants::new(mu, own, others, tf, "estimated: central-difference Jacobians at 64 seeded points in a box of the given radius (min lambda_min of sym part, max of block norms)")
}

/// Central-difference Jacobian of F at x with step 1e-6 * (1 + |x|).
pub fn jacobian(game: &dyn Game, x: &[f64]) -> DMatrix<f64> {
    let n = x.len();
    let mut jac = DMatrix::zeros(n, n);
    let mut xp = x.to_vec();
    let (mut fp, mut fm) = (vec![0.0; n], vec![0.0; n]);
    for c in 0..n {
        let step = 1e-6 * (1.0 + x[c].abs());
        xp[c] = x[c] + step;
        game.pseudo_gradient(&xp, &mut fp);
        xp[c] = x[c] - step;
        game.pseudo_gradient(&xp, &mut fm);
        xp[c] = x[c];
        for r in 0..n {
            jac[(r, c)] = (fp[r] - fm[r]) / (2.0 * step);
        }
    }
    jac
}

/// Estimated constants: Jacobians at `samples` seeded points uniform in the box center +- radius.
/// mu is the least lambda_min of the symmetric part seen, the thetas the largest norms seen; the
/// estimate is only as good as the box covers the trajectories. A point where the Jacobian is not
/// finite is skipped (the box may reach past the game's domain, say x > 0, where it is not
/// played); all NaN where it is not finite at the center itself.
pub fn estimate_constants(game: &dyn Game, center: &[f64], radius: f64, samples: usize, seed: u64) -> (f64, Vec<f64>, Vec<f64>, f64) {
    let mut rng = super::rng::SplitMix64::new(seed);
    let mut mu = f64::INFINITY;
    let mut own = vec![0.0f64; game.players()];
    let mut others = vec![0.0f64; game.players()];
    let mut theta_f: f64 = 0.0;
    for s in 0..samples {
        let x: Vec<f64> = center.iter().map(|c| if s == 0 { *c } else { c + radius * (2.0 * rng.next_f64() - 1.0) }).collect();
        let jac = jacobian(game, &x);
        // NaN would pass through min and max unseen, and an infinite matrix sends the SVD into
        // a loop: not-a-number constants say the game cannot be used where it starts.
        if jac.iter().any(|v| !v.is_finite()) {
            if s == 0 {
                return (f64::NAN, vec![f64::NAN; game.players()], vec![f64::NAN; game.players()], f64::NAN);
            }
            continue;
        }
        let (m, o, r, tf) = constants_from_jacobian(game.blocks(), &jac);
        mu = mu.min(m);
        for i in 0..own.len() {
            own[i] = own[i].max(o[i]);
            others[i] = others[i].max(r[i]);
        }
        theta_f = theta_f.max(tf);
    }
    (mu, own, others, theta_f)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper() -> AffineGame {
        let a: Vec<f64> = (0..5).map(|i| 0.96 - 0.05 * i as f64).collect();
        let b = (0..5).map(|i| vec![9.0 + 4.0 * i as f64, 11.0 + 4.0 * i as f64, 13.0 + 4.0 * i as f64]).collect();
        AffineGame::energy(a, b, 0.001, vec![10.0, 12.0, 14.0]).unwrap()
    }

    #[test]
    fn energy_gradient_matches_finite_difference_of_cost() {
        let g = paper();
        let x: Vec<f64> = (0..15).map(|k| (k as f64 * 0.7).sin() * 5.0).collect();
        for i in 0..5 {
            let mut grad = vec![0.0; 3];
            g.own_gradient(i, &x, &mut grad);
            for r in 0..3 {
                let mut xp = x.clone();
                let mut xm = x.clone();
                xp[3 * i + r] += 1e-5;
                xm[3 * i + r] -= 1e-5;
                let fd = (g.cost(i, &xp) - g.cost(i, &xm)) / 2e-5;
                assert!((fd - grad[r]).abs() < 1e-6, "player {i} dim {r}: {fd} vs {}", grad[r]);
            }
        }
    }

    #[test]
    fn quadratic_and_cournot_costs_match_their_gradients() {
        let q =
            AffineGame::quadratic(vec![2, 1], vec![vec![3.0, 0.5, 0.2], vec![0.5, 2.0, -0.1], vec![0.3, 0.1, 4.0]], vec![1.0, -2.0, 0.5])
                .unwrap();
        let c = AffineGame::cournot(3, 10.0, 0.5, vec![1.0, 2.0, 1.5]).unwrap();
        let x = vec![0.3, -1.2, 2.0];
        for g in [&q as &dyn Game, &c] {
            for i in 0..g.players() {
                let off = g.offset(i);
                let mut grad = vec![0.0; g.blocks()[i]];
                g.own_gradient(i, &x, &mut grad);
                for r in 0..grad.len() {
                    let (mut xp, mut xm) = (x.clone(), x.clone());
                    xp[off + r] += 1e-5;
                    xm[off + r] -= 1e-5;
                    let fd = (g.cost(i, &xp) - g.cost(i, &xm)) / 2e-5;
                    assert!((fd - grad[r]).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn non_monotone_game_is_refused_with_lambda_min() {
        let err = AffineGame::quadratic(vec![1, 1], vec![vec![1.0, 0.0], vec![0.0, -2.0]], vec![0.0, 0.0]).unwrap_err();
        match err {
            GameError::NotStronglyMonotone { lambda_min } => assert!((lambda_min + 2.0).abs() < 1e-12),
            e => panic!("unexpected {e}"),
        }
        assert!(AffineGame::quadratic(vec![2], vec![vec![1.0, 0.5], vec![0.0, 1.0]], vec![0.0, 0.0]).is_err());
    }

    #[test]
    fn exact_constants_for_paper_game() {
        let g = paper();
        let k = constants(&g, &[0.0; 15], 1.0);
        // Own block is (2 a_i + 2c) I, so theta_i = 2 a_i + 2c.
        assert!((k.theta_own[0] - (2.0 * 0.96 + 0.002)).abs() < 1e-12);
        // Off-diagonal row block is c [I I I I] (4 copies of I): norm 2c.
        assert!((k.theta_others[0] - 0.002).abs() < 1e-12);
        assert!(k.mu > 1.5 && k.mu < 2.0 * 0.76 + 0.01);
    }

    #[test]
    fn structured_forms_agree_with_the_dense_matrix() {
        let cournot = AffineGame::cournot(6, 10.0, 0.5, vec![1.0, 2.0, 1.5, 0.5, 3.0, 2.5]).unwrap();
        let quad =
            AffineGame::quadratic(vec![2, 1], vec![vec![3.0, 0.5, 0.2], vec![0.5, 2.0, -0.1], vec![0.3, 0.1, 4.0]], vec![1.0, -2.0, 0.5])
                .unwrap();
        for g in [&paper(), &cournot, &quad] {
            let a = g.as_affine().unwrap();
            let (h, hv) = a.dense();
            let n = g.dim();
            let x: Vec<f64> = (0..n).map(|k| (k as f64 * 1.3).cos() * 4.0).collect();
            for i in 0..g.players() {
                let (off, ni) = (g.offset(i), g.blocks()[i]);
                let (mut grad, mut coupled) = (vec![0.0; ni], vec![0.0; ni]);
                g.own_gradient(i, &x, &mut grad);
                a.coupling(i, &x, &mut coupled);
                let (own, h_i) = (a.own_block(i), a.own_offset(i));
                for r in 0..ni {
                    let dense: f64 = hv[off + r] + (0..n).map(|c| h[(off + r, c)] * x[c]).sum::<f64>();
                    let split = h_i[r] + coupled[r] + (0..ni).map(|c| own[r * ni + c] * x[off + c]).sum::<f64>();
                    assert!(
                        (grad[r] - dense).abs() < 1e-12 && (split - dense).abs() < 1e-12,
                        "{}: {} {} {}",
                        g.kind(),
                        grad[r],
                        split,
                        dense
                    );
                }
            }
            let structured = constants(g, &x, 1.0);
            let (mu, own, others, tf) = constants_from_jacobian(g.blocks(), &h);
            let close = |a: f64, b: f64| (a - b).abs() <= 1e-10 * b.abs().max(1.0);
            assert!(close(structured.mu, mu) && close(structured.theta_f, tf), "{}: {structured:?}", g.kind());
            assert!(structured.theta_own.iter().zip(&own).chain(structured.theta_others.iter().zip(&others)).all(|(a, b)| close(*a, *b)));
            let lu = h.clone().lu().solve(&(-&hv)).unwrap();
            let ne = crate::core::ne::solve(g, &x).unwrap().ne;
            assert!(ne.iter().zip(lu.iter()).all(|(a, b)| close(*a, *b)), "{}", g.kind());
        }
    }

    #[test]
    fn an_energy_game_with_a_zero_in_d_is_solved_by_the_dense_system() {
        // a = [-0.5, 1], c = 1: d = 2a + c = [0, 3], D is singular but H = [[1, 1], [1, 4]] is not.
        let g = AffineGame::energy(vec![-0.5, 1.0], vec![vec![1.0], vec![2.0]], 1.0, vec![0.5]).unwrap();
        let (h, hv) = g.as_affine().unwrap().dense();
        let lu = h.lu().solve(&(-hv)).unwrap();
        let ne = crate::core::ne::solve(&g, &[0.0, 0.0]).unwrap().ne;
        assert!(ne.iter().zip(lu.iter()).all(|(a, b)| a.is_finite() && (a - b).abs() < 1e-12), "{ne:?} against {lu}");
    }

    /// A game with a cubic term, so constants must be estimated.
    #[derive(Debug)]
    struct Cubic;
    impl Game for Cubic {
        fn blocks(&self) -> &[usize] {
            &[1, 1]
        }
        fn cost(&self, i: usize, x: &[f64]) -> f64 {
            x[i].powi(4) / 12.0 + x[i] * x[i] + 0.5 * x[0] * x[1]
        }
        fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
            out[0] = x[i].powi(3) / 3.0 + 2.0 * x[i] + 0.5 * x[1 - i];
        }
    }

    #[test]
    fn estimated_constants_bracket_the_truth() {
        let k = constants(&Cubic, &[0.0, 0.0], 1.0);
        assert!(k.method.starts_with("estimated"));
        // Jacobian = [[x0^2+2, .5], [.5, x1^2+2]]: mu >= 1.5 everywhere, theta_own <= 3 on the box.
        assert!(k.mu >= 1.5 - 1e-6 && k.mu < 1.6, "mu {}", k.mu);
        assert!(k.theta_own[0] > 2.5 && k.theta_own[0] <= 3.0 + 1e-6);
        assert!((k.theta_others[1] - 0.5).abs() < 1e-6);
    }
}
