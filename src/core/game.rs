//! Games: the trait the dynamics need, the built-in affine kinds, and their constants.
//!
//! Every built-in kind (energy, quadratic, cournot) has an affine pseudo-gradient F(x) = Hx + h, so
//! their constants are exact matrix norms. A non-affine [`Game`] gets its constants from
//! [`estimate_constants`], which samples finite-difference Jacobians (the method is stated there).

use nalgebra::{DMatrix, DVector, SymmetricEigen};
use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum GameError {
    #[error(
        "the game is not strongly monotone: (H+H^T)/2 has lambda_min = {lambda_min:.6e} <= 0, so no unique Nash equilibrium is guaranteed"
    )]
    NotStronglyMonotone { lambda_min: f64 },
    #[error("{key}: {msg}")]
    Shape { key: String, msg: String },
}

/// What the dynamics and the theory need from a noncooperative game.
pub trait Game: Send + Sync + std::fmt::Debug {
    /// Block sizes n_i; N is their count and n their sum.
    fn blocks(&self) -> &[usize];
    /// J_i(x) for the full action profile x (length n).
    fn cost(&self, i: usize, x: &[f64]) -> f64;
    /// The own-action gradient grad_i J_i(x), written into `out` (length n_i).
    fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]);
    /// F(x) = H x + h when the pseudo-gradient is affine.
    fn affine(&self) -> Option<(&DMatrix<f64>, &DVector<f64>)> {
        None
    }
    fn players(&self) -> usize {
        self.blocks().len()
    }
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

/// Which closed form a built-in affine game's costs take.
#[derive(Debug, Clone)]
enum CostForm {
    /// J_i = a_i |x_i - b_i|^2 + x_i^T (c sum_j x_j + d).
    Energy { a: Vec<f64>, b: Vec<Vec<f64>>, c: f64, d: Vec<f64> },
    /// J_i = 1/2 x_i^T H_ii x_i + x_i^T (sum_{j != i} H_ij x_j + h_i).
    Quadratic,
    /// J_i = c_i x_i - x_i (P0 - slope sum_j x_j).
    Cournot { intercept: f64, slope: f64, cost: Vec<f64> },
}

/// A game whose pseudo-gradient is F(x) = H x + h, with the cost in one of the built-in forms.
#[derive(Debug, Clone)]
pub struct AffineGame {
    kind: &'static str,
    blocks: Vec<usize>,
    offsets: Vec<usize>,
    h_mat: DMatrix<f64>,
    h_vec: DVector<f64>,
    form: CostForm,
}

fn shape(key: &str, msg: impl Into<String>) -> GameError {
    GameError::Shape { key: key.into(), msg: msg.into() }
}

impl AffineGame {
    fn build(kind: &'static str, blocks: Vec<usize>, h_mat: DMatrix<f64>, h_vec: DVector<f64>, form: CostForm) -> Result<Self, GameError> {
        let offsets = blocks
            .iter()
            .scan(0, |acc, &b| {
                let o = *acc;
                *acc += b;
                Some(o)
            })
            .collect();
        let g = Self { kind, blocks, offsets, h_mat, h_vec, form };
        let lambda_min = sym_lambda_min(&g.h_mat);
        if lambda_min.is_nan() || lambda_min <= 0.0 {
            return Err(GameError::NotStronglyMonotone { lambda_min });
        }
        Ok(g)
    }

    /// The paper's HVAC energy game (Section 5, corrected per ERRATA.md).
    pub fn energy(a: Vec<f64>, b: Vec<Vec<f64>>, c: f64, d: Vec<f64>) -> Result<Self, GameError> {
        let big_n = a.len();
        if big_n == 0 {
            return Err(shape("game.a", "needs one weight per player, got none"));
        }
        if b.len() != big_n {
            return Err(shape("game.b", format!("needs {big_n} rows (one per player, as game.a has), got {}", b.len())));
        }
        let ni = d.len();
        if ni == 0 {
            return Err(shape("game.d", "must have n_i >= 1 values"));
        }
        if let Some((i, row)) = b.iter().enumerate().find(|(_, r)| r.len() != ni) {
            return Err(shape("game.b", format!("row {} has {} values, but game.d has n_i = {ni}", i + 1, row.len())));
        }
        let n = big_n * ni;
        let mut h = DMatrix::zeros(n, n);
        let mut hv = DVector::zeros(n);
        for i in 0..big_n {
            for r in 0..ni {
                let row = i * ni + r;
                for j in 0..big_n {
                    h[(row, j * ni + r)] += c;
                }
                h[(row, row)] += 2.0 * a[i] + c;
                hv[row] = -2.0 * a[i] * b[i][r] + d[r];
            }
        }
        Self::build("energy", vec![ni; big_n], h, hv, CostForm::Energy { a, b, c, d })
    }

    /// A game given directly by its affine pseudo-gradient. Each diagonal block H_ii must be
    /// symmetric, since otherwise no cost J_i has H_i x + h_i as its own gradient.
    pub fn quadratic(blocks: Vec<usize>, h_rows: Vec<Vec<f64>>, h: Vec<f64>) -> Result<Self, GameError> {
        if blocks.is_empty() || blocks.contains(&0) {
            return Err(shape("game.blocks", "needs at least one player and every n_i >= 1"));
        }
        let n: usize = blocks.iter().sum();
        if h_rows.len() != n {
            return Err(shape("game.H", format!("needs n = {n} rows (sum of game.blocks), got {}", h_rows.len())));
        }
        if let Some((r, row)) = h_rows.iter().enumerate().find(|(_, r)| r.len() != n) {
            return Err(shape("game.H", format!("row {} has {} values, expected n = {n}", r + 1, row.len())));
        }
        if h.len() != n {
            return Err(shape("game.h", format!("needs n = {n} values, got {}", h.len())));
        }
        let hm = DMatrix::from_fn(n, n, |r, c| h_rows[r][c]);
        let mut off = 0;
        for (i, &ni) in blocks.iter().enumerate() {
            for r in off..off + ni {
                for c in off..off + ni {
                    if (hm[(r, c)] - hm[(c, r)]).abs() > 1e-12 * (1.0 + hm[(r, c)].abs()) {
                        return Err(shape(
                            "game.H",
                            format!(
                                "diagonal block of player {} is not symmetric (H[{}][{}] != H[{}][{}]), so it is no player's cost gradient",
                                i + 1,
                                r + 1,
                                c + 1,
                                c + 1,
                                r + 1
                            ),
                        ));
                    }
                }
            }
            off += ni;
        }
        Self::build("quadratic", blocks, hm, DVector::from_vec(h), CostForm::Quadratic)
    }

    /// Cournot oligopoly with linear inverse demand P = P0 - slope * sum_j x_j.
    pub fn cournot(players: usize, intercept: f64, slope: f64, cost: Vec<f64>) -> Result<Self, GameError> {
        if players == 0 {
            return Err(shape("game.players", "must be >= 1"));
        }
        if cost.len() != players {
            return Err(shape("game.marginal_cost", format!("needs {players} values (game.players), got {}", cost.len())));
        }
        let h = DMatrix::from_fn(players, players, |r, c| if r == c { 2.0 * slope } else { slope });
        let hv = DVector::from_fn(players, |i, _| cost[i] - intercept);
        Self::build("cournot", vec![1; players], h, hv, CostForm::Cournot { intercept, slope, cost })
    }

    pub fn kind(&self) -> &'static str {
        self.kind
    }
}

impl Game for AffineGame {
    fn blocks(&self) -> &[usize] {
        &self.blocks
    }

    fn offset(&self, i: usize) -> usize {
        self.offsets[i]
    }

    fn cost(&self, i: usize, x: &[f64]) -> f64 {
        let off = self.offsets[i];
        let ni = self.blocks[i];
        let xi = &x[off..off + ni];
        match &self.form {
            CostForm::Energy { a, b, c, d } => {
                let mut total = 0.0;
                for r in 0..ni {
                    let sum: f64 = (0..self.blocks.len()).map(|j| x[j * ni + r]).sum();
                    total += a[i] * (xi[r] - b[i][r]).powi(2) + xi[r] * (c * sum + d[r]);
                }
                total
            }
            CostForm::Quadratic => {
                let mut total = 0.0;
                for r in 0..ni {
                    let row = off + r;
                    let mut lin = self.h_vec[row];
                    for c in 0..x.len() {
                        let w = if (off..off + ni).contains(&c) { 0.5 } else { 1.0 };
                        lin += w * self.h_mat[(row, c)] * x[c];
                    }
                    total += xi[r] * lin;
                }
                total
            }
            CostForm::Cournot { intercept, slope, cost } => {
                let sum: f64 = x.iter().sum();
                cost[i] * xi[0] - xi[0] * (intercept - slope * sum)
            }
        }
    }

    fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
        let off = self.offsets[i];
        for (r, o) in out.iter_mut().enumerate() {
            let row = off + r;
            let mut acc = self.h_vec[row];
            for (c, xc) in x.iter().enumerate() {
                acc += self.h_mat[(row, c)] * xc;
            }
            *o = acc;
        }
    }

    fn affine(&self) -> Option<(&DMatrix<f64>, &DVector<f64>)> {
        Some((&self.h_mat, &self.h_vec))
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

/// Exact constants for affine games; for others, [`estimate_constants`] around `center`.
pub fn constants(game: &dyn Game, center: &[f64], radius: f64) -> Constants {
    let (mu, own, others, theta_f, method) = match game.affine() {
        Some((h, _)) => {
            let (mu, own, others, tf) = constants_from_jacobian(game.blocks(), h);
            (mu, own, others, tf, "exact (affine pseudo-gradient: matrix norms of H)")
        }
        None => {
            let (mu, own, others, tf) = estimate_constants(game, center, radius, 64, 0x5eed);
            (mu, own, others, tf, "estimated: central-difference Jacobians at 64 seeded points in a box of the given radius (min lambda_min of sym part, max of block norms)")
        }
    };
    let theta = own.iter().zip(&others).map(|(a, b)| (a * a + b * b).sqrt()).fold(0.0, f64::max);
    Constants { mu, theta_own: own, theta_others: others, theta, theta_f, method }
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
/// estimate is only as good as the box covers the trajectories.
pub fn estimate_constants(game: &dyn Game, center: &[f64], radius: f64, samples: usize, seed: u64) -> (f64, Vec<f64>, Vec<f64>, f64) {
    let mut rng = super::rng::SplitMix64::new(seed);
    let mut mu = f64::INFINITY;
    let mut own = vec![0.0f64; game.players()];
    let mut others = vec![0.0f64; game.players()];
    let mut theta_f: f64 = 0.0;
    for s in 0..samples {
        let x: Vec<f64> = center.iter().map(|c| if s == 0 { *c } else { c + radius * (2.0 * rng.next_f64() - 1.0) }).collect();
        let jac = jacobian(game, &x);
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
