//! Closed forms for aggregative games, whose H is, for every component r, the N x N matrix
//! D + c 11^T (D diagonal): its least eigenvalue by the secular equation, its norms, and x* by
//! Sherman-Morrison. O(N) numbers and O(N) work where the dense forms hold n^2 and cost n^3.

use super::Constants;

/// D + c 11^T, with D = diag(d).
#[derive(Debug, Clone)]
pub struct DiagPlusOnes {
    /// D's diagonal, one entry per player.
    pub d: Vec<f64>,
    /// The weight c of the all-ones part.
    pub c: f64,
}

impl DiagPlusOnes {
    /// The least eigenvalue. It is a root of the secular equation 1 + c sum_i 1/(d_i - l) = 0,
    /// bracketed by interlacing (between the two least d_i when c > 0) and by Weyl's bounds
    /// (within c N of the least d_i), and found by bisection to the last bit.
    pub fn lambda_min(&self) -> f64 {
        let (d, c) = (&self.d, self.c);
        if d.iter().any(|v| !v.is_finite()) || !c.is_finite() {
            return f64::NAN;
        }
        let mut sorted = d.clone();
        sorted.sort_by(f64::total_cmp);
        let d1 = sorted[0];
        let weyl = d1 + c * d.len() as f64;
        let (lo, hi) = match c {
            0.0 => return d1,
            c if c > 0.0 => match sorted.get(1) {
                Some(&d2) if d2 == d1 => return d1,
                Some(&d2) => (d1, d2.min(weyl)),
                None => return d1 + c,
            },
            _ => (weyl, d1),
        };
        let secular = |l: f64| 1.0 + c * d.iter().map(|di| 1.0 / (di - l)).sum::<f64>();
        // f rises through its root for c > 0 and falls through it for c < 0.
        let rising = c > 0.0;
        let (mut lo, mut hi) = (lo, hi);
        for _ in 0..2000 {
            let mid = 0.5 * (lo + hi);
            if mid <= lo || mid >= hi {
                break;
            }
            if (secular(mid) < 0.0) == rising {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    }
}

/// The constants of an aggregative game whose blocks all have size m: its own block is
/// (d_i + c) I, its coupling rows hold c once for each other player, and H is symmetric.
pub fn constants(agg: &DiagPlusOnes, method: &'static str) -> Constants {
    let others = agg.c.abs() * ((agg.d.len() - 1) as f64).sqrt();
    let own: Vec<f64> = agg.d.iter().map(|d| (d + agg.c).abs()).collect();
    // sqrt is correctly rounded on every host, so the substeps resolved from this agree everywhere.
    let theta_f = own.iter().map(|o| (o * o + others * others).sqrt()).fold(0.0, f64::max);
    Constants::new(agg.lambda_min(), own, vec![others; agg.d.len()], theta_f, method)
}

/// x* with H x* = -e: for each component r, (D + c 11^T) x^r = -e^r by Sherman-Morrison, which
/// needs every d_i != 0 (else the values are not finite, and the caller solves otherwise).
pub fn solve(agg: &DiagPlusOnes, e: &[f64], m: usize) -> Vec<f64> {
    let big_n = agg.d.len();
    let mut x = vec![0.0; big_n * m];
    let u: Vec<f64> = agg.d.iter().map(|d| 1.0 / d).collect();
    let su: f64 = u.iter().sum();
    for r in 0..m {
        let y: Vec<f64> = (0..big_n).map(|i| -e[i * m + r] * u[i]).collect();
        let shift = agg.c * y.iter().sum::<f64>() / (1.0 + agg.c * su);
        for i in 0..big_n {
            x[i * m + r] = y[i] - shift * u[i];
        }
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, SymmetricEigen};

    fn dense_min(agg: &DiagPlusOnes) -> f64 {
        let n = agg.d.len();
        let m = DMatrix::from_fn(n, n, |r, c| agg.c + if r == c { agg.d[r] } else { 0.0 });
        SymmetricEigen::new(m).eigenvalues.iter().cloned().fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn least_eigenvalue_matches_the_dense_one_for_either_sign_of_c_and_repeated_d() {
        let cases = [
            DiagPlusOnes { d: vec![1.9, 1.8, 1.7, 1.6, 1.5], c: 0.001 },
            DiagPlusOnes { d: vec![3.0, 1.0, 2.0, 5.0], c: -0.2 },
            DiagPlusOnes { d: vec![0.5; 7], c: 0.5 },
            DiagPlusOnes { d: vec![2.0, 2.0, 3.0], c: -0.3 },
            DiagPlusOnes { d: vec![4.0], c: 1.5 },
            DiagPlusOnes { d: vec![1.0, 4.0, 9.0], c: 0.0 },
        ];
        for agg in cases {
            let (got, want) = (agg.lambda_min(), dense_min(&agg));
            assert!((got - want).abs() <= 1e-12 * want.abs().max(1.0), "{agg:?}: {got} against {want}");
        }
    }

    #[test]
    fn sherman_morrison_solves_the_system() {
        let agg = DiagPlusOnes { d: vec![1.3, 0.7, 2.1], c: 0.4 };
        let e = vec![1.0, -2.0, 0.5, 3.0, -1.0, 0.25];
        let x = solve(&agg, &e, 2);
        for r in 0..2 {
            let sum: f64 = (0..3).map(|j| x[j * 2 + r]).sum();
            for i in 0..3 {
                let residual = agg.d[i] * x[i * 2 + r] + agg.c * sum + e[i * 2 + r];
                assert!(residual.abs() < 1e-13, "row {i} component {r}: {residual}");
            }
        }
    }
}
