//! The exact step between two samples, for a game with an affine pseudo-gradient.
//!
//! Between samples player i's consensus drive `drive` is constant (decoders hold their
//! estimates), so its other players' components move linearly, x_j(t) = x_j(0) + drive_j t, and
//! its own block y = x_i follows the linear ODE
//!
//! y' = A y + b0 + b1 t,  A = -eps H_ii,  b0 = drive_i - eps (C_i x(0) + h_i),  b1 = -eps C_i drive,
//!
//! with C_i v = sum_{j != i} H_ij v_j. H_ii is symmetric, so A = Q diag(l) Q^T, and in Q's basis
//! each component solves in closed form: z(t) = e^{lt} z(0) + t phi1(lt) b0 + t^2 phi2(lt) b1,
//! with phi1(z) = (e^z - 1)/z and phi2(z) = (e^z - 1 - z)/z^2.
//!
//! Lockstep must be bit-identical to the simulator on every host, so nothing here calls the
//! host's libm: `exp` and `expm1` come from the pure-Rust `libm` crate, and the eigenvectors from
//! a cyclic Jacobi iteration of additions, products, quotients and square roots, all of which
//! IEEE 754 rounds the same everywhere.

use thiserror::Error;

use super::game::Affine;

/// How a player's flow is integrated between samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    /// The closed form above: affine games only.
    Exact,
    /// Fixed-step RK4 with the scenario's sub-steps: any game, and the cross-check of `exact`.
    Rk4,
}

impl Integrator {
    /// The name a scenario file uses for it.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Exact => "exact",
            Self::Rk4 => "rk4",
        }
    }

    /// The integrator a scenario file names, or None for an unknown name.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "exact" => Some(Self::Exact),
            "rk4" => Some(Self::Rk4),
            _ => None,
        }
    }
}

/// Why the exact step cannot be used.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ExactError {
    /// The game has no affine pseudo-gradient.
    #[error("the exact step needs a game with an affine pseudo-gradient, and {game} is not one; use the rk4 integrator")]
    NotAffine {
        /// The game's name.
        game: String,
    },
    /// The player's own block H_ii is not symmetric within 1e-12, so it has no orthogonal eigenbasis.
    #[error("the exact step needs player {player}'s own block H_ii to be symmetric")]
    NotSymmetric {
        /// The player (0-based).
        player: usize,
    },
}

/// Step lengths whose coefficients are kept.
const CACHED_STEPS: usize = 4;

/// The coefficients of one step length, kept because a lockstep run steps by about T every time.
#[derive(Debug, Clone)]
struct Coefficients {
    dt: f64,
    /// Per eigen-component: e^{l dt}, dt phi1(l dt), dt^2 phi2(l dt).
    terms: Vec<[f64; 3]>,
}

/// Player i's exact step: the eigen-decomposition of its A, and reusable buffers.
#[derive(Debug, Clone)]
pub struct ExactStep {
    player: usize,
    off: usize,
    /// Q row-major, n_i x n_i; None where H_ii is diagonal and Q = I.
    q: Option<Vec<f64>>,
    lambda: Vec<f64>,
    h_i: Vec<f64>,
    epsilon: f64,
    /// The last few step lengths' coefficients: k T - (k - 1) T takes a few values that differ
    /// in their last bits, so one entry would miss about every other tick.
    cache: Vec<Coefficients>,
    scratch: [Vec<f64>; 4],
}

impl ExactStep {
    /// Player `player`'s step, its block `ni` long at offset `off` in x, with gradient gain `epsilon`; refused where
    /// H_ii is not symmetric.
    pub fn new(affine: &dyn Affine, player: usize, off: usize, ni: usize, epsilon: f64) -> Result<Self, ExactError> {
        let (lambda, q) = match affine.own_diagonal(player) {
            Some(d) => (d.iter().map(|v| -epsilon * v).collect(), None),
            None => Self::decompose(affine.own_block(player), player, ni, epsilon)?,
        };
        let zeros = || vec![0.0; ni];
        Ok(Self {
            player,
            off,
            q,
            lambda,
            h_i: affine.own_offset(player),
            epsilon,
            cache: Vec::new(),
            scratch: [zeros(), zeros(), zeros(), zeros()],
        })
    }

    /// The eigen-decomposition of -eps H_ii, refused where H_ii is not symmetric; Q = None where
    /// it is diagonal.
    #[allow(clippy::type_complexity)]
    fn decompose(mut h_ii: Vec<f64>, player: usize, ni: usize, epsilon: f64) -> Result<(Vec<f64>, Option<Vec<f64>>), ExactError> {
        // The tolerance a quadratic game's file is held to; within it, the symmetric part.
        let near = |a: f64, b: f64| (a - b).abs() <= 1e-12 * (1.0 + a.abs());
        if !(0..ni).all(|r| (0..r).all(|c| near(h_ii[r * ni + c], h_ii[c * ni + r]))) {
            return Err(ExactError::NotSymmetric { player });
        }
        for r in 0..ni {
            for c in 0..r {
                let mean = 0.5 * (h_ii[r * ni + c] + h_ii[c * ni + r]);
                (h_ii[r * ni + c], h_ii[c * ni + r]) = (mean, mean);
            }
        }
        let diagonal = (0..ni).all(|r| (0..ni).all(|c| r == c || h_ii[r * ni + c] == 0.0));
        Ok(if diagonal {
            ((0..ni).map(|r| -epsilon * h_ii[r * ni + r]).collect(), None)
        } else {
            let a: Vec<f64> = h_ii.iter().map(|v| -epsilon * v).collect();
            let (l, q) = jacobi(a, ni);
            (l, Some(q))
        })
    }

    /// Advances x (all n components) by `dt` under the held `drive`.
    pub fn step(&mut self, affine: &dyn Affine, drive: &[f64], x: &mut [f64], dt: f64) {
        let (off, ni) = (self.off, self.lambda.len());
        let at = match self.cache.iter().position(|c| c.dt == dt) {
            Some(at) => at,
            None => {
                if self.cache.len() == CACHED_STEPS {
                    self.cache.remove(0);
                }
                self.cache.push(Coefficients { dt, terms: self.lambda.iter().map(|&l| terms(l, dt)).collect() });
                self.cache.len() - 1
            }
        };
        let [b0, b1, z, tmp] = &mut self.scratch;
        affine.coupling(self.player, x, b0);
        affine.coupling(self.player, drive, b1);
        for r in 0..ni {
            b0[r] = drive[off + r] - self.epsilon * (b0[r] + self.h_i[r]);
            b1[r] *= -self.epsilon;
        }
        z.copy_from_slice(&x[off..off + ni]);
        if let Some(q) = &self.q {
            for v in [&mut *z, &mut *b0, &mut *b1] {
                transform(q, ni, v, tmp, true);
            }
        }
        let terms = &self.cache[at].terms;
        for r in 0..ni {
            let [e, p1, p2] = terms[r];
            z[r] = e * z[r] + p1 * b0[r] + p2 * b1[r];
        }
        if let Some(q) = &self.q {
            transform(q, ni, z, tmp, false);
        }
        for (c, (xv, d)) in x.iter_mut().zip(drive).enumerate() {
            if c < off || c >= off + ni {
                *xv += d * dt;
            }
        }
        x[off..off + ni].copy_from_slice(z);
    }
}

/// v := Q^T v (`transpose`) or Q v.
fn transform(q: &[f64], n: usize, v: &mut [f64], tmp: &mut [f64], transpose: bool) {
    for r in 0..n {
        tmp[r] = (0..n).map(|c| if transpose { q[c * n + r] } else { q[r * n + c] } * v[c]).sum();
    }
    v.copy_from_slice(&tmp[..n]);
}

/// e^z, dt phi1(z), dt^2 phi2(z) at z = l dt.
fn terms(l: f64, dt: f64) -> [f64; 3] {
    let z = l * dt;
    let (phi1, phi2) = if z.abs() < 1.0 {
        // Series: phi1 = sum z^k/(k+1)!, phi2 = sum z^k/(k+2)!; 24 terms leave less than 1e-24.
        let (mut p1, mut p2, mut term) = (0.0, 0.0, 1.0);
        for k in 0..24 {
            // term = z^k / (k+1)!
            p1 += term;
            p2 += term / (k as f64 + 2.0);
            term *= z / (k as f64 + 2.0);
        }
        (p1, p2)
    } else {
        let em1 = libm::expm1(z);
        (em1 / z, (em1 - z) / (z * z))
    };
    [libm::exp(z), dt * phi1, dt * dt * phi2]
}

/// Eigenvalues and eigenvectors (Q's columns, row-major Q) of the symmetric n x n matrix `a`,
/// by cyclic Jacobi rotations until no off-diagonal element is left above round-off.
fn jacobi(a: Vec<f64>, n: usize) -> (Vec<f64>, Vec<f64>) {
    let (l, q, _) = jacobi_sweeps(a, n);
    (l, q)
}

/// [`jacobi`], and how many sweeps it took (at most 100).
fn jacobi_sweeps(mut a: Vec<f64>, n: usize) -> (Vec<f64>, Vec<f64>, usize) {
    let mut q: Vec<f64> = (0..n * n).map(|p| if p / n == p % n { 1.0 } else { 0.0 }).collect();
    let mut sweeps = 0;
    for _sweep in 0..100 {
        // The upper triangle: a rotation zeroes its pair, where the lower element would keep
        // a rounding leftover and the test never pass.
        let off: f64 = (0..n).flat_map(|r| (r + 1..n).map(move |c| (r, c))).map(|(r, c)| a[r * n + c].powi(2)).sum();
        let diag: f64 = (0..n).map(|r| a[r * n + r].powi(2)).sum();
        if off <= f64::EPSILON * f64::EPSILON * diag * 1e-4 || off == 0.0 {
            break;
        }
        sweeps += 1;
        for p in 0..n {
            for r in p + 1..n {
                let apr = a[p * n + r];
                if apr == 0.0 {
                    continue;
                }
                let theta = (a[r * n + r] - a[p * n + p]) / (2.0 * apr);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akr) = (a[k * n + p], a[k * n + r]);
                    a[k * n + p] = c * akp - s * akr;
                    a[k * n + r] = s * akp + c * akr;
                }
                for k in 0..n {
                    let (apk, ark) = (a[p * n + k], a[r * n + k]);
                    a[p * n + k] = c * apk - s * ark;
                    a[r * n + k] = s * apk + c * ark;
                }
                // The rotation's purpose, exactly: both halves of the pair are zero.
                (a[p * n + r], a[r * n + p]) = (0.0, 0.0);
                for k in 0..n {
                    let (qkp, qkr) = (q[k * n + p], q[k * n + r]);
                    q[k * n + p] = c * qkp - s * qkr;
                    q[k * n + r] = s * qkp + c * qkr;
                }
            }
        }
    }
    ((0..n).map(|r| a[r * n + r]).collect(), q, sweeps)
}

#[cfg(test)]
mod tests;
