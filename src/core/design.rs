//! The theory of Section 3 and Theorems 1-3: the parameters that the proofs guarantee, Theorem
//! 3's bandwidth bound B0(gamma) from the proof's construction (docs/errata.md, item 5), and a check of
//! a user's own parameters against each condition.

use nalgebra::Matrix2;
use serde::Serialize;

use super::codec::Packer;
use super::game::Constants;
use super::quantizer::Schedule;
use super::sampling::Sampling;

/// The free choices of the theory.
#[derive(Debug, Clone, Copy)]
pub struct DesignInputs {
    /// alpha / epsilon; None = twice the least admissible ratio.
    pub ratio: Option<f64>,
    /// beta in (0, 1): the share of nu the decay takes, gamma = epsilon nu beta / 4.
    pub beta: f64,
    /// a1 in (0, 1): the bound of condition (a1), which caps the period T.
    pub a1: f64,
    /// a2 in (0, 1 - a1): the margin in the level bound sqrt(N n) e^((gamma + alpha lambda_N) T) / (2 a2) - 1/2.
    pub a2: f64,
    /// rho_0 > 1 of Theorem 3's proof.
    pub rho0: f64,
}

impl DesignInputs {
    /// Refuses inputs outside the theory's ranges, naming the flag.
    pub fn validate(self) -> Result<Self, String> {
        let check = |ok: bool, msg: &str| if ok { Ok(()) } else { Err(msg.to_string()) };
        check(self.beta > 0.0 && self.beta < 1.0, "--beta must be in (0, 1)")?;
        check(self.a1 > 0.0 && self.a1 < 1.0, "--a1 must be in (0, 1)")?;
        check(self.a2 > 0.0 && self.a2.is_finite(), "--a2 must be > 0")?;
        check(self.rho0 > 1.0 && self.rho0.is_finite(), "--rho0 must be > 1")?;
        check(self.ratio.is_none_or(|r| r > 0.0 && r.is_finite()), "--ratio must be > 0")?;
        Ok(self)
    }
}

impl Default for DesignInputs {
    fn default() -> Self {
        Self { ratio: None, beta: 0.5, a1: 0.5, a2: 0.25, rho0: std::f64::consts::E }
    }
}

/// The problem the theory is applied to.
#[derive(Debug, Clone)]
pub struct Problem<'a> {
    /// The game's mu, theta and theta_F (Assumption 2 and Lemma 2).
    pub constants: &'a Constants,
    /// N, the number of players.
    pub players: usize,
    /// n, the length of the whole action vector: the symbols in one message.
    pub n: usize,
    /// lambda_2 of the graph's Laplacian, its algebraic connectivity.
    pub lambda2: f64,
    /// lambda_N, the Laplacian's largest eigenvalue.
    pub lambda_n: f64,
    /// The gradient gain epsilon, which the design keeps; alpha = (alpha / epsilon) epsilon.
    pub epsilon: f64,
    /// M = max_i |x^i(0)|_inf and M' = |x*|_inf.
    pub m: f64,
    /// M' = |x*|_inf; M0 = M + M' is the spread that s0 and L must cover.
    pub m_prime: f64,
}

/// The user's own parameters, to be checked.
#[derive(Debug, Clone, Copy)]
pub struct UserParams {
    /// The consensus gain alpha.
    pub alpha: f64,
    /// The gradient gain epsilon.
    pub epsilon: f64,
    /// The sampling period T, in seconds.
    pub period: f64,
    /// L, the quantizer's levels either side of 0 for messages k >= 1.
    pub levels: u32,
    /// L0, the levels of the first message (k = 0).
    pub initial_levels: u32,
    /// s0, the zoom-in scale of the first message, in the units of the actions.
    pub scale0: f64,
    /// The zoom-in decay gamma of s(k) = s0 e^{-gamma k T}, in 1/s.
    pub decay: f64,
}

/// One condition of Section 3, evaluated at the user's own parameters.
#[derive(Debug, Clone, Serialize)]
pub struct Condition {
    /// Which condition: gain, nu_positive, beta, a1, scale0, levels, a2 or initial_levels.
    pub name: String,
    /// Whether the user's parameters meet it.
    pub holds: bool,
    /// The values compared, for a person to read.
    pub detail: String,
}

/// What `qnash design` reports: the constants of the game and the graph, the parameters the
/// theory guarantees, Theorem 3's bound B0 and its fit, and the user's parameters checked.
#[derive(Debug, Clone, Serialize)]
pub struct Design {
    /// mu, the strong-monotonicity constant of F.
    pub mu: f64,
    /// The paper's theta, max_i sqrt(theta_i^2 + theta_{-i}^2).
    pub theta: f64,
    /// theta_F, the Lipschitz constant of the augmented mapping F(x^1..x^N).
    pub theta_f: f64,
    /// lambda_2 of the graph's Laplacian.
    pub lambda2: f64,
    /// lambda_N, the Laplacian's largest eigenvalue.
    pub lambda_n: f64,
    /// The ratio alpha / epsilon the design uses: `--ratio`, or twice the least admissible.
    pub alpha_over_epsilon: f64,
    /// The least admissible ratio, (theta^2/mu + theta) / lambda2; the gain condition needs more.
    pub alpha_over_epsilon_min: f64,
    /// The consensus gain, alpha = (alpha / epsilon) epsilon.
    pub alpha: f64,
    /// The gradient gain epsilon, the problem's own.
    pub epsilon: f64,
    /// The input beta.
    pub beta: f64,
    /// The input a1.
    pub a1: f64,
    /// The input a2.
    pub a2: f64,
    /// nu at the design's ratio (see [`nu`]); positive when the gain condition holds.
    pub nu: f64,
    /// gamma = epsilon nu beta / 4, in 1/s: the guaranteed rate, and the design's zoom-in decay.
    pub gamma: f64,
    /// rho of condition (a1) (see [`rho`]).
    pub rho: f64,
    /// T, the largest period that meets condition (a1), in seconds.
    pub period: f64,
    /// s0 = epsilon nu M0 / (alpha lambda_N) sqrt(1 - beta) e^{-(gamma + alpha lambda_N) T}, M0 = M + M'.
    pub scale0: f64,
    /// L = max(ceil(M0 / s0), the level bound), at least 1.
    pub levels: u32,
    /// L0, the least that leaves no component of the first message saturated at s0.
    pub initial_levels: u32,
    /// Payload bits of one packed message of n symbols in 2L+1 levels.
    pub bits_per_message: usize,
    /// The paper's bound on a link, n log2(2L+1) / T, in bit/s.
    pub bandwidth_bound_bps: f64,
    /// Theorem 3 at gamma_0 = gamma, as in docs/errata.md (item 5): log2(2 L0 + 1) / T0 (one symbol).
    pub b0_bps: f64,
    /// The same construction for a whole message of n symbols: n log2(2 L0 + 1) / T0.
    pub b0_message_bps: f64,
    /// T0 = 1 / (b1 gamma + b2) of the construction, in seconds.
    pub b0_period: f64,
    /// The construction's L0 (its levels, not the first message's L0).
    pub b0_levels: u64,
    /// Least-squares fit B0(gamma) ~ c1 gamma + c2 over `fit_gamma_range`.
    pub c1: f64,
    /// The fit's intercept, in bit/s.
    pub c2: f64,
    /// [gamma / 10, 10 gamma], the range of gamma (1/s) the fit samples at 60 points.
    pub fit_gamma_range: [f64; 2],
    /// The slope the paper's derivation gives, log2(e) (1 + 4 c0 lambda_N / (nu beta)).
    pub c1_paper: f64,
    /// gamma log2 e, in bit/s: the rate-distortion floor for a decay gamma.
    pub rate_distortion_bound_bps: f64,
    /// Each condition, evaluated by [`check`] at the user's own parameters.
    pub conditions: Vec<Condition>,
}

/// nu = 2 lambda_min([[mu/N, -theta/sqrt N], [-theta/sqrt N, c lambda2 - theta]]).
pub fn nu(k: &Constants, players: usize, lambda2: f64, ratio: f64) -> f64 {
    let sn = (players as f64).sqrt();
    let m = Matrix2::new(k.mu / players as f64, -k.theta / sn, -k.theta / sn, ratio * lambda2 - k.theta);
    2.0 * m.symmetric_eigenvalues().min()
}

/// rho = (theta_F eps/(alpha lambda_N) + 1) 8 alpha lambda_N / (nu^2 beta eps sqrt(1-beta)).
pub fn rho(k: &Constants, lambda_n: f64, ratio: f64, nu: f64, beta: f64) -> f64 {
    (k.theta_f / (ratio * lambda_n) + 1.0) * 8.0 * ratio * lambda_n / (nu * nu * beta * (1.0 - beta).sqrt())
}

/// Left side of condition (a1).
pub fn a1_lhs(t: f64, alpha: f64, lambda_n: f64, gamma: f64, rho: f64, epsilon: f64) -> f64 {
    ((alpha * lambda_n * t).exp() - 1.0) * ((gamma * t).exp() - 1.0) * rho / epsilon
}

/// The largest T with a1_lhs(T) <= a1, by bisection (the left side grows with T).
pub fn max_period(alpha: f64, lambda_n: f64, gamma: f64, rho: f64, epsilon: f64, a1: f64) -> f64 {
    let f = |t: f64| a1_lhs(t, alpha, lambda_n, gamma, rho, epsilon);
    let mut hi = 1e-9;
    while f(hi) <= a1 && hi < 1e6 {
        hi *= 2.0;
    }
    let mut lo = 0.0;
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if f(mid) <= a1 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    lo
}

fn level_bound(players: usize, n: usize, gamma: f64, alpha_lambda_n: f64, t: f64, a2: f64) -> f64 {
    ((players * n) as f64).sqrt() * ((gamma + alpha_lambda_n) * t).exp() / (2.0 * a2) - 0.5
}

/// Theorem 3's construction at gamma_0: returns (T0, L0, B0 per symbol).
pub fn b0(p: &Problem, ratio: f64, nu: f64, rho: f64, inp: &DesignInputs, gamma0: f64) -> (f64, u64, f64) {
    let b1 = (4.0 * ratio * p.lambda_n / (nu * inp.beta) + 1.0) / inp.rho0.ln();
    let b2 = inp.rho0 * rho * nu * inp.beta / (4.0 * inp.a1);
    let t0 = 1.0 / (b1 * gamma0 + b2);
    let eps0 = 4.0 * gamma0 / (nu * inp.beta);
    let alpha0 = ratio * eps0;
    let l0 = level_bound(p.players, p.n, gamma0, alpha0 * p.lambda_n, t0, inp.a2).ceil().max(1.0) as u64;
    (t0, l0, ((2 * l0 + 1) as f64).log2() / t0)
}

/// The theory's design for `p`: the ratio, nu, gamma and rho, the largest T meeting (a1), s0, L and
/// L0, Theorem 3's B0 at gamma with its affine fit, and [`check`] of the user's parameters.
pub fn design(p: &Problem, inp: &DesignInputs, user: &UserParams) -> Design {
    let k = p.constants;
    let min_ratio = (k.theta * k.theta / k.mu + k.theta) / p.lambda2;
    let ratio = inp.ratio.unwrap_or(2.0 * min_ratio);
    let eps = p.epsilon;
    let alpha = ratio * eps;
    let nu_v = nu(k, p.players, p.lambda2, ratio);
    let gamma = eps * nu_v * inp.beta / 4.0;
    let rho_v = rho(k, p.lambda_n, ratio, nu_v, inp.beta);
    let period = max_period(alpha, p.lambda_n, gamma, rho_v, eps, inp.a1);
    let m0 = p.m + p.m_prime;
    let al = alpha * p.lambda_n;
    let scale0 = eps * nu_v * m0 / al * (1.0 - inp.beta).sqrt() * (-(gamma + al) * period).exp();
    let levels = (m0 / scale0).ceil().max(level_bound(p.players, p.n, gamma, al, period, inp.a2).ceil()).max(1.0) as u32;
    let initial_levels = Schedule::auto_initial_levels(scale0, p.m);
    let packer = Packer::new(p.n, levels);
    let (b0_period, b0_levels, b0_bps) = b0(p, ratio, nu_v, rho_v, inp, gamma);

    // Fit B0(gamma) over a decade either side of the design's gamma, as Fig. 5 sweeps.
    let (g_lo, g_hi) = (gamma / 10.0, gamma * 10.0);
    let pts: Vec<(f64, f64)> =
        (0..60).map(|i| g_lo + (g_hi - g_lo) * i as f64 / 59.0).map(|g| (g, b0(p, ratio, nu_v, rho_v, inp, g).2)).collect();
    let (c1, c2) = affine_fit(&pts);

    Design {
        mu: k.mu,
        theta: k.theta,
        theta_f: k.theta_f,
        lambda2: p.lambda2,
        lambda_n: p.lambda_n,
        alpha_over_epsilon: ratio,
        alpha_over_epsilon_min: min_ratio,
        alpha,
        epsilon: eps,
        beta: inp.beta,
        a1: inp.a1,
        a2: inp.a2,
        nu: nu_v,
        gamma,
        rho: rho_v,
        period,
        scale0,
        levels,
        initial_levels,
        bits_per_message: packer.payload_bits(),
        bandwidth_bound_bps: Sampling { period, ticks: 0, message_bits: packer.theoretical_bits() }.bound_bps(),
        b0_bps,
        b0_message_bps: b0_bps * p.n as f64,
        b0_period,
        b0_levels,
        c1,
        c2,
        fit_gamma_range: [g_lo, g_hi],
        c1_paper: std::f64::consts::LOG2_E * (1.0 + 4.0 * ratio * p.lambda_n / (nu_v * inp.beta)),
        rate_distortion_bound_bps: gamma * std::f64::consts::LOG2_E,
        conditions: check(p, inp, user, min_ratio),
    }
}

fn affine_fit(pts: &[(f64, f64)]) -> (f64, f64) {
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let c1 = sxy / sxx;
    (c1, my - c1 * mx)
}

/// Each condition of Section 3, evaluated at the user's own parameters. beta is the one implied by
/// the user's decay, gamma = eps nu beta / 4.
pub fn check(p: &Problem, inp: &DesignInputs, u: &UserParams, min_ratio: f64) -> Vec<Condition> {
    let k = p.constants;
    let c = |name: &str, holds: bool, detail: String| Condition { name: name.into(), holds, detail };
    let ratio = u.alpha / u.epsilon;
    let mut out =
        vec![c("gain", ratio > min_ratio, format!("alpha/epsilon = {ratio:.6} vs (theta^2/mu + theta)/lambda2 = {min_ratio:.6}"))];
    let nu_u = nu(k, p.players, p.lambda2, ratio);
    out.push(c("nu_positive", nu_u > 0.0, format!("nu = {nu_u:.6e} at alpha/epsilon = {ratio:.6}")));
    let beta = 4.0 * u.decay / (u.epsilon * nu_u);
    let beta_ok = nu_u > 0.0 && beta > 0.0 && beta < 1.0;
    out.push(c("beta", beta_ok, format!("decay gamma = {} implies beta = 4 gamma/(eps nu) = {beta:.6}, needs 0 < beta < 1", u.decay)));
    let al = u.alpha * p.lambda_n;
    if beta_ok {
        let rho_u = rho(k, p.lambda_n, ratio, nu_u, beta);
        let lhs = a1_lhs(u.period, u.alpha, p.lambda_n, u.decay, rho_u, u.epsilon);
        out.push(c(
            "a1",
            lhs <= inp.a1 && inp.a1 < 1.0,
            format!("(e^(alpha lambda_N T)-1)(e^(gamma T)-1) rho/eps = {lhs:.6e} vs a1 = {}", inp.a1),
        ));
        let m0 = p.m + p.m_prime;
        let s0 = u.epsilon * nu_u * m0 / al * (1.0 - beta).sqrt() * (-(u.decay + al) * u.period).exp();
        out.push(c("scale0", u.scale0 <= s0, format!("s0 = {} vs the theory's s0 = {s0:.6e} at this T and beta", u.scale0)));
        let need = (m0 / u.scale0).max(level_bound(p.players, p.n, u.decay, al, u.period, inp.a2).ceil());
        out.push(c(
            "levels",
            u.levels as f64 >= need,
            format!("L = {} vs max(M0/s0, ceil(sqrt(Nn) e^((gamma + alpha lambda_N) T)/(2 a2) - 1/2)) = {need:.3}", u.levels),
        ));
    } else {
        for name in ["a1", "scale0", "levels"] {
            out.push(c(name, false, "not evaluated: needs a beta in (0, 1)".into()));
        }
    }
    out.push(c("a2", inp.a2 > 0.0 && inp.a2 < 1.0 - inp.a1, format!("0 < a2 = {} < 1 - a1 = {}", inp.a2, 1.0 - inp.a1)));
    let first = p.m / u.scale0 - 0.5;
    out.push(c(
        "initial_levels",
        u.initial_levels as f64 >= first,
        format!("L0 = {} vs M/s0 - 1/2 = {first:.3} (first message unsaturated)", u.initial_levels),
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn max_period_is_the_boundary_of_condition_a1() {
        let t = max_period(2.0, 3.6, 0.05, 500.0, 1.0, 0.5);
        assert!((a1_lhs(t, 2.0, 3.6, 0.05, 500.0, 1.0) - 0.5).abs() < 1e-9);
    }

    #[test]
    fn affine_fit_is_exact_on_a_line() {
        let (a, b) = affine_fit(&[(0.0, 1.0), (1.0, 3.0), (2.0, 5.0)]);
        assert!((a - 2.0).abs() < 1e-12 && (b - 1.0).abs() < 1e-12);
    }
}
