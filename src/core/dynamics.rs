//! Player i's flow, eq. (algorithm): x_dot^i = alpha sum_j a_ij (xhat^j - xhat^i) - R_i grad_i J_i(x^i),
//! integrated between sampling instants with fixed-step RK4, plus the coupled continuous baseline.

use super::game::Game;

/// Default RK4 sub-steps per period: enough that h times the flow's largest rate is at most 0.05,
/// where RK4's local error factor (h lambda)^5 / 120 is about 3e-9. `qnash sim` reports the measured
/// difference against twice as many steps (`step_check`) so the claim is checked per run.
pub fn default_substeps(period: f64, rate_bound: f64) -> usize {
    ((period * rate_bound / 0.05).ceil() as usize).max(4)
}

/// Player i's flow between two samples: the consensus drive
/// alpha sum_j a_ij (xhat^j - xhat^i) is constant there, because decoders hold their estimates.
#[derive(Clone, Copy)]
pub struct HeldFlow<'a> {
    /// The game whose own gradient drives the player's block.
    pub game: &'a dyn Game,
    /// The player i (0-based) whose estimate this is.
    pub player: usize,
    /// The gradient gain multiplying grad_i J_i(x^i).
    pub epsilon: f64,
    /// The held consensus drive alpha sum_j a_ij (xhat^j - xhat^i), length n.
    pub drive: &'a [f64],
}

/// Reusable buffers so a step allocates nothing.
#[derive(Debug, Clone)]
pub struct Rk4 {
    k: [Vec<f64>; 4],
    tmp: Vec<f64>,
    grad: Vec<f64>,
}

impl Rk4 {
    /// Buffers for estimates of length n (the full action profile).
    pub fn new(n: usize) -> Self {
        Self { k: [vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]], tmp: vec![0.0; n], grad: Vec::new() }
    }

    /// Integrates one player's estimate `x` over `dt` in `steps` equal steps of `flow`.
    pub fn player(&mut self, flow: &HeldFlow, x: &mut [f64], dt: f64, steps: usize) {
        let HeldFlow { game, player: i, epsilon, drive } = *flow;
        let off = game.offset(i);
        let ni = game.blocks()[i];
        self.grad.resize(ni, 0.0);
        let h = dt / steps as f64;
        for _ in 0..steps {
            for stage in 0..4 {
                let (a, rest) = self.k.split_at_mut(stage);
                let src: &[f64] = if stage == 0 {
                    x
                } else {
                    let c = if stage == 3 { h } else { 0.5 * h };
                    for ((t, xv), kv) in self.tmp.iter_mut().zip(x.iter()).zip(&a[stage - 1]) {
                        *t = xv + c * kv;
                    }
                    &self.tmp
                };
                game.own_gradient(i, src, &mut self.grad);
                let out = &mut rest[0];
                out.copy_from_slice(drive);
                for r in 0..ni {
                    out[off + r] -= epsilon * self.grad[r];
                }
            }
            let [k1, k2, k3, k4] = &self.k;
            for idx in 0..x.len() {
                x[idx] += h / 6.0 * (k1[idx] + 2.0 * k2[idx] + 2.0 * k3[idx] + k4[idx]);
            }
        }
    }
}

/// alpha sum_j a_ij (xhat^j - xhat^i), summed over `neighbors` in the given (sorted) order.
pub fn consensus_drive<'a>(alpha: f64, own: &[f64], neighbors: impl Iterator<Item = (f64, &'a [f64])>, out: &mut [f64]) {
    out.iter_mut().for_each(|v| *v = 0.0);
    for (w, xj) in neighbors {
        for ((o, a), b) in out.iter_mut().zip(xj).zip(own) {
            *o += w * (a - b);
        }
    }
    out.iter_mut().for_each(|v| *v *= alpha);
}

/// The ideal-communication baseline: all N estimates as one coupled ODE with xhat = x.
pub struct Continuous<'g> {
    /// The game whose own gradients drive each player's block.
    pub game: &'g dyn Game,
    /// Per player i: its (j, a_ij) neighbour and weight pairs, in the order they are summed.
    pub neighbors: Vec<Vec<(usize, f64)>>,
    /// The consensus gain.
    pub alpha: f64,
    /// The gradient gain.
    pub epsilon: f64,
}

impl Continuous<'_> {
    fn rhs(&self, xs: &[Vec<f64>], out: &mut [Vec<f64>], grad: &mut Vec<f64>) {
        for (i, o) in out.iter_mut().enumerate() {
            consensus_drive(self.alpha, &xs[i], self.neighbors[i].iter().map(|&(j, w)| (w, xs[j].as_slice())), o);
            let off = self.game.offset(i);
            grad.resize(self.game.blocks()[i], 0.0);
            self.game.own_gradient(i, &xs[i], grad);
            for (r, g) in grad.iter().enumerate() {
                o[off + r] -= self.epsilon * g;
            }
        }
    }

    /// Integrates all N estimates `xs` together over `dt` in `steps` equal RK4 steps.
    pub fn integrate(&self, xs: &mut [Vec<f64>], dt: f64, steps: usize) {
        let zero = || xs.iter().map(|x| vec![0.0; x.len()]).collect::<Vec<_>>();
        let (mut k1, mut k2, mut k3, mut k4, mut tmp) = (zero(), zero(), zero(), zero(), zero());
        let mut grad = Vec::new();
        let h = dt / steps as f64;
        let axpy = |dst: &mut [Vec<f64>], x: &[Vec<f64>], c: f64, k: &[Vec<f64>]| {
            for ((d, xv), kv) in dst.iter_mut().zip(x).zip(k) {
                for ((dd, a), b) in d.iter_mut().zip(xv).zip(kv) {
                    *dd = a + c * b;
                }
            }
        };
        for _ in 0..steps {
            self.rhs(xs, &mut k1, &mut grad);
            axpy(&mut tmp, xs, 0.5 * h, &k1);
            self.rhs(&tmp, &mut k2, &mut grad);
            axpy(&mut tmp, xs, 0.5 * h, &k2);
            self.rhs(&tmp, &mut k3, &mut grad);
            axpy(&mut tmp, xs, h, &k3);
            self.rhs(&tmp, &mut k4, &mut grad);
            for p in 0..xs.len() {
                for idx in 0..xs[p].len() {
                    xs[p][idx] += h / 6.0 * (k1[p][idx] + 2.0 * k2[p][idx] + 2.0 * k3[p][idx] + k4[p][idx]);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::game::AffineGame;

    #[test]
    fn rk4_is_fourth_order_against_the_closed_form() {
        // One player, n = 1: x_dot = -eps (2 s x + c - P0), exponential to x* at rate 2 eps s.
        let g = AffineGame::cournot(1, 10.0, 0.5, vec![2.0]).unwrap();
        let eps = 0.8;
        let xstar = (10.0 - 2.0) / (2.0 * 0.5);
        let exact = xstar * (1.0 - (-2.0 * eps * 0.5f64).exp());
        let err = |steps| {
            let mut x = vec![0.0];
            Rk4::new(1).player(&HeldFlow { game: &g, player: 0, epsilon: eps, drive: &[0.0] }, &mut x, 1.0, steps);
            (x[0] - exact).abs()
        };
        let (coarse, fine) = (err(10), err(20));
        assert!(fine < 1e-7, "{fine}");
        let order = (coarse / fine).log2();
        assert!((order - 4.0).abs() < 0.2, "observed order {order}");
    }

    #[test]
    fn consensus_drive_sums_weighted_differences() {
        let own = [1.0, 2.0];
        let a = [2.0, 2.0];
        let b = [0.0, 5.0];
        let mut out = [0.0; 2];
        consensus_drive(0.5, &own, [(1.0, &a[..]), (2.0, &b[..])].into_iter(), &mut out);
        assert_eq!(out, [0.5 * (1.0 - 2.0), 0.5 * (0.0 + 6.0)]);
    }
}
