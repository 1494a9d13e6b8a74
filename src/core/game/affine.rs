//! The built-in games, held by their structure rather than as a dense n x n matrix.
//!
//! Energy and Cournot are aggregative: every block has the same size m, and component r of
//! player i's own gradient is d_i x_i^r + c sum_j x_j^r + e_i^r. They hold O(n) numbers, a
//! gradient costs O(n), and their equilibrium and constants have closed forms
//! ([`super::structure`]). A quadratic game holds the nonzeros of H by rows.

use nalgebra::{DMatrix, DVector};

use super::structure::{self, DiagPlusOnes};
use super::{Affine, Game, GameError};

/// What a cost J_i needs beyond the gradient's structure.
#[derive(Debug, Clone)]
enum CostForm {
    /// J_i = a_i |x_i - b_i|^2 + x_i^T (c sum_j x_j + d).
    Energy { a: Vec<f64>, b: Vec<Vec<f64>>, d: Vec<f64> },
    /// J_i = c_i x_i - x_i (P0 - slope sum_j x_j).
    Cournot { intercept: f64, cost: Vec<f64> },
}

/// H's nonzeros by rows: row r's are `cols[start[r]..start[r + 1]]`, in column order.
#[derive(Debug, Clone)]
struct Rows {
    start: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<f64>,
}

impl Rows {
    fn row(&self, r: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let span = self.start[r]..self.start[r + 1];
        self.cols[span.clone()].iter().copied().zip(self.vals[span].iter().copied())
    }

    fn get(&self, r: usize, c: usize) -> f64 {
        self.row(r).find(|&(cc, _)| cc == c).map_or(0.0, |(_, v)| v)
    }
}

#[derive(Debug, Clone)]
enum Form {
    Aggregative { agg: DiagPlusOnes, e: Vec<f64>, m: usize, cost: CostForm },
    Quadratic { rows: Rows, h: Vec<f64> },
}

/// A game whose pseudo-gradient is F(x) = H x + h, with the cost in one of the built-in forms.
#[derive(Debug, Clone)]
pub struct AffineGame {
    kind: &'static str,
    blocks: Vec<usize>,
    offsets: Vec<usize>,
    form: Form,
}

fn shape(key: &str, msg: impl Into<String>) -> GameError {
    GameError::Shape { key: key.into(), msg: msg.into() }
}

/// Where each player's block starts in x: the running sums of `blocks`.
pub fn offsets(blocks: &[usize]) -> Vec<usize> {
    blocks.iter().scan(0, |acc, &b| Some(std::mem::replace(acc, *acc + b))).collect()
}

impl AffineGame {
    fn aggregative(kind: &'static str, agg: DiagPlusOnes, e: Vec<f64>, m: usize, cost: CostForm) -> Result<Self, GameError> {
        let lambda_min = agg.lambda_min();
        if lambda_min.is_nan() || lambda_min <= 0.0 {
            return Err(GameError::NotStronglyMonotone { lambda_min });
        }
        let blocks = vec![m; agg.d.len()];
        Ok(Self { kind, offsets: offsets(&blocks), blocks, form: Form::Aggregative { agg, e, m, cost } })
    }

    /// The paper's HVAC energy game (Section 5, corrected per docs/errata.md).
    pub fn energy(a: Vec<f64>, b: Vec<Vec<f64>>, c: f64, d: Vec<f64>) -> Result<Self, GameError> {
        let big_n = a.len();
        if big_n == 0 {
            return Err(shape("game.a", "needs one weight per player, got none"));
        }
        if b.len() != big_n {
            return Err(shape("game.b", format!("needs {big_n} rows (one per player, as game.a has), got {}", b.len())));
        }
        let m = d.len();
        if m == 0 {
            return Err(shape("game.d", "must have n_i >= 1 values"));
        }
        if let Some((i, row)) = b.iter().enumerate().find(|(_, r)| r.len() != m) {
            return Err(shape("game.b", format!("row {} has {} values, but game.d has n_i = {m}", i + 1, row.len())));
        }
        // grad_i^r = 2 a_i (x_i^r - b_i^r) + c x_i^r + c sum_j x_j^r + d_r.
        let e = (0..big_n).flat_map(|i| (0..m).map(move |r| (i, r))).map(|(i, r)| -2.0 * a[i] * b[i][r] + d[r]).collect();
        let agg = DiagPlusOnes { d: a.iter().map(|ai| 2.0 * ai + c).collect(), c };
        Self::aggregative("energy", agg, e, m, CostForm::Energy { a, b, d })
    }

    /// Cournot oligopoly with linear inverse demand P = P0 - slope * sum_j x_j.
    pub fn cournot(players: usize, intercept: f64, slope: f64, cost: Vec<f64>) -> Result<Self, GameError> {
        if players == 0 {
            return Err(shape("game.players", "must be >= 1"));
        }
        if cost.len() != players {
            return Err(shape("game.marginal_cost", format!("needs {players} values (game.players), got {}", cost.len())));
        }
        // grad_i = slope x_i + slope sum_j x_j + c_i - P0.
        let e = cost.iter().map(|c| c - intercept).collect();
        let agg = DiagPlusOnes { d: vec![slope; players], c: slope };
        Self::aggregative("cournot", agg, e, 1, CostForm::Cournot { intercept, cost })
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
        let offs = offsets(&blocks);
        for (i, (&off, &ni)) in offs.iter().zip(&blocks).enumerate() {
            for r in off..off + ni {
                for c in off..off + ni {
                    if (h_rows[r][c] - h_rows[c][r]).abs() > 1e-12 * (1.0 + h_rows[r][c].abs()) {
                        let msg = format!(
                            "diagonal block of player {} is not symmetric (H[{}][{}] != H[{}][{}]), so it is no player's cost gradient",
                            i + 1,
                            r + 1,
                            c + 1,
                            c + 1,
                            r + 1
                        );
                        return Err(shape("game.H", msg));
                    }
                }
            }
        }
        let mut rows = Rows { start: vec![0], cols: Vec::new(), vals: Vec::new() };
        for row in &h_rows {
            for (c, &v) in row.iter().enumerate().filter(|(_, v)| **v != 0.0) {
                rows.cols.push(c);
                rows.vals.push(v);
            }
            rows.start.push(rows.cols.len());
        }
        let g = Self { kind: "quadratic", blocks, offsets: offs, form: Form::Quadratic { rows, h } };
        let lambda_min = super::sym_lambda_min(&g.dense().0);
        if lambda_min.is_nan() || lambda_min <= 0.0 {
            return Err(GameError::NotStronglyMonotone { lambda_min });
        }
        Ok(g)
    }

    /// The built-in form: "energy", "cournot" or "quadratic".
    pub fn kind(&self) -> &'static str {
        self.kind
    }
}

/// sum_j x_j^r over every player, each block of size m.
fn aggregate(x: &[f64], m: usize, r: usize) -> f64 {
    x.iter().skip(r).step_by(m).sum()
}

impl Game for AffineGame {
    fn name(&self) -> &str {
        self.kind
    }

    fn held_values(&self) -> usize {
        match &self.form {
            Form::Aggregative { agg, e, .. } => agg.d.len() + 2 * e.len(),
            Form::Quadratic { rows, h } => 2 * rows.vals.len() + h.len(),
        }
    }

    fn blocks(&self) -> &[usize] {
        &self.blocks
    }

    fn offset(&self, i: usize) -> usize {
        self.offsets[i]
    }

    fn cost(&self, i: usize, x: &[f64]) -> f64 {
        let (off, ni) = (self.offsets[i], self.blocks[i]);
        let xi = &x[off..off + ni];
        match &self.form {
            Form::Aggregative { agg, m, cost: CostForm::Energy { a, b, d }, .. } => {
                (0..ni).map(|r| a[i] * (xi[r] - b[i][r]).powi(2) + xi[r] * (agg.c * aggregate(x, *m, r) + d[r])).sum()
            }
            Form::Aggregative { agg, m, cost: CostForm::Cournot { intercept, cost }, .. } => {
                cost[i] * xi[0] - xi[0] * (intercept - agg.c * aggregate(x, *m, 0))
            }
            Form::Quadratic { rows, h } => (0..ni)
                .map(|r| {
                    let row = off + r;
                    let own = off..off + ni;
                    let lin: f64 = rows.row(row).map(|(c, v)| if own.contains(&c) { 0.5 } else { 1.0 } * v * x[c]).sum();
                    xi[r] * (h[row] + lin)
                })
                .sum(),
        }
    }

    fn own_gradient(&self, i: usize, x: &[f64], out: &mut [f64]) {
        let off = self.offsets[i];
        match &self.form {
            Form::Aggregative { agg, e, m, .. } => {
                for (r, o) in out.iter_mut().enumerate() {
                    *o = agg.d[i] * x[off + r] + agg.c * aggregate(x, *m, r) + e[off + r];
                }
            }
            Form::Quadratic { rows, h } => {
                for (r, o) in out.iter_mut().enumerate() {
                    *o = h[off + r] + rows.row(off + r).map(|(c, v)| v * x[c]).sum::<f64>();
                }
            }
        }
    }

    fn as_affine(&self) -> Option<&dyn Affine> {
        Some(self)
    }
}

impl Affine for AffineGame {
    fn own_block(&self, i: usize) -> Vec<f64> {
        let (off, ni) = (self.offsets[i], self.blocks[i]);
        match &self.form {
            Form::Aggregative { agg, .. } => (0..ni * ni).map(|p| if p / ni == p % ni { agg.d[i] + agg.c } else { 0.0 }).collect(),
            Form::Quadratic { rows, .. } => (0..ni * ni).map(|p| rows.get(off + p / ni, off + p % ni)).collect(),
        }
    }

    fn own_diagonal(&self, i: usize) -> Option<Vec<f64>> {
        match &self.form {
            Form::Aggregative { agg, .. } => Some(vec![agg.d[i] + agg.c; self.blocks[i]]),
            Form::Quadratic { .. } => None,
        }
    }

    fn own_offset(&self, i: usize) -> Vec<f64> {
        let (off, ni) = (self.offsets[i], self.blocks[i]);
        match &self.form {
            Form::Aggregative { e, .. } => e[off..off + ni].to_vec(),
            Form::Quadratic { h, .. } => h[off..off + ni].to_vec(),
        }
    }

    fn coupling(&self, i: usize, v: &[f64], out: &mut [f64]) {
        let (off, ni) = (self.offsets[i], self.blocks[i]);
        match &self.form {
            Form::Aggregative { agg, m, .. } => {
                for (r, o) in out.iter_mut().enumerate() {
                    *o = agg.c * (aggregate(v, *m, r) - v[off + r]);
                }
            }
            Form::Quadratic { rows, .. } => {
                let own = off..off + ni;
                for (r, o) in out.iter_mut().enumerate() {
                    *o = rows.row(off + r).filter(|(c, _)| !own.contains(c)).map(|(c, w)| w * v[c]).sum();
                }
            }
        }
    }

    fn dense(&self) -> (DMatrix<f64>, DVector<f64>) {
        let n = self.dim();
        match &self.form {
            Form::Aggregative { agg, e, m, .. } => {
                let h = DMatrix::from_fn(n, n, |r, c| {
                    let same = if r % m == c % m { agg.c } else { 0.0 };
                    same + if r == c { agg.d[r / m] } else { 0.0 }
                });
                (h, DVector::from_column_slice(e))
            }
            Form::Quadratic { rows, h } => {
                let mut hm = DMatrix::zeros(n, n);
                for r in 0..n {
                    rows.row(r).for_each(|(c, v)| hm[(r, c)] = v);
                }
                (hm, DVector::from_column_slice(h))
            }
        }
    }

    fn structured_constants(&self) -> Option<super::Constants> {
        match &self.form {
            Form::Aggregative { agg, .. } => {
                Some(structure::constants(agg, "exact (aggregative game: closed forms of H = D + c 11^T per component)"))
            }
            Form::Quadratic { .. } => None,
        }
    }

    fn structured_ne(&self) -> Option<Vec<f64>> {
        match &self.form {
            // A d_i of zero (energy's 2 a_i + c, with a_i < 0 allowed) leaves H positive
            // definite but D singular: then the dense solve.
            Form::Aggregative { agg, e, m, .. } => Some(structure::solve(agg, e, *m)).filter(|x| x.iter().all(|v| v.is_finite())),
            Form::Quadratic { .. } => None,
        }
    }
}
